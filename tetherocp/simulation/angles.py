"""Angle branches: wrapping, and the alias e(θ + π, π − φ) = e(θ, φ) of a segment."""

from __future__ import annotations

import numpy as np


def wrap(angle):
    """Angles wrapped into (−π, π].

    Parameters
    ----------
    angle : float or array_like
        Angles, rad.

    Returns
    -------
    numpy.ndarray
        The same angles in (−π, π], rad.
    """
    return -np.mod(-np.asarray(angle) + np.pi, 2 * np.pi) + np.pi


def align_aliases(x_est: np.ndarray, x_true: np.ndarray, n: int) -> np.ndarray:
    """Estimate states moved, segment by segment, to the angle branch nearest the truth.

    e(θ + π, π − φ) = e(θ, φ): the two branches are the same tether, so a filter that
    converged on the other branch has not erred. Angles are also wrapped to within π of
    the truth.

    Parameters
    ----------
    x_est : numpy.ndarray, shape (K, 4 n)
        Estimated states (rad, rad per unit ν).
    x_true : numpy.ndarray, shape (K, 4 n)
        True states at the same instants, on the filter's n segments.
    n : int
        Number of segments.

    Returns
    -------
    numpy.ndarray, shape (K, 4 n)
        The estimates on the branch nearest the truth, angles within π of it.
    """
    est = np.array(x_est, dtype=float)
    th, ph = slice(0, n), slice(n, 2 * n)
    dth, dph = slice(2 * n, 3 * n), slice(3 * n, 4 * n)
    alt = est.copy()
    alt[:, th] += np.pi
    alt[:, ph] = np.pi - alt[:, ph]
    alt[:, dph] = -alt[:, dph]
    for cand in (est, alt):
        cand[:, : 2 * n] = x_true[:, : 2 * n] + wrap(cand[:, : 2 * n] - x_true[:, : 2 * n])
    d_est = np.abs(est[:, th] - x_true[:, th]) + np.abs(est[:, ph] - x_true[:, ph])
    d_alt = np.abs(alt[:, th] - x_true[:, th]) + np.abs(alt[:, ph] - x_true[:, ph])
    use_alt = d_alt < d_est
    for block in (th, ph, dth, dph):
        est[:, block] = np.where(use_alt, alt[:, block], est[:, block])
    return est
