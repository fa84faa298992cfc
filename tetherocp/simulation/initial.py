"""Initial states: perturbations, and the map of a state between chain resolutions."""

from __future__ import annotations

import numpy as np

from tetherocp.models import TetherModel


def offset_state(model: TetherModel, x, in_plane_rad: float = 0.0,
                 out_of_plane_rad: float = 0.0) -> np.ndarray:
    """Add a rigid rotation of the tether: ``in_plane_rad`` to every θ_j, ``out_of_plane_rad``
    to every φ_j.

    Parameters
    ----------
    model : TetherModel
        The model of ``x``.
    x : array_like, shape (4 n,)
        A state.
    in_plane_rad, out_of_plane_rad : float
        The rotation's angles, rad.

    Returns
    -------
    numpy.ndarray, shape (4 n,)
        The rotated state (a copy).
    """
    x = np.array(x, dtype=float)
    n = model.n
    x[:n] += in_plane_rad
    x[n : 2 * n] += out_of_plane_rad
    return x


def bow_state(model: TetherModel, x, bow_m: float) -> np.ndarray:
    """Bow the tether sideways without moving its ends' rates.

    The masses are displaced along-track by ``bow_m`` · sin(π s) (s the arc length from the
    main satellite over L, so zero at both ends and ``bow_m`` at the midpoint) and the
    segment angles are recomputed from the displaced chain; the rates are kept. The links
    stay at their fixed lengths, so the tip moves by O(bow²/L).

    Parameters
    ----------
    model : TetherModel
        The model of ``x``.
    x : array_like, shape (4 n,)
        A state.
    bow_m : float
        Along-track displacement of the midpoint, m.

    Returns
    -------
    numpy.ndarray, shape (4 n,)
        The bowed state (a copy; ``x`` itself for the dumbbell or no bow).
    """
    x = np.array(x, dtype=float)
    n = model.n
    if bow_m == 0.0 or n == 1:
        return x
    r, _ = _chain_kinematics(model, x)
    s = np.linspace(1.0, 0.0, n + 1)
    r[:, 1] += bow_m / model.params.length_m * np.sin(np.pi * s)
    for j in range(n):
        p = r[j] - r[j + 1]
        x[j] = np.arctan2(p[1], p[0])
        x[n + j] = np.arctan2(p[2], np.hypot(p[0], p[1]))
    return x


def resample_state(source: TetherModel, x, target: TetherModel) -> np.ndarray:
    """The target chain's state that passes through the source chain's shape.

    The target's masses are placed on the source chain at the same arc lengths (linear
    between the source's masses, where the links are straight) and moved with the source's
    velocity there; the target's segment angles and rates follow from its segment vectors.

    Parameters
    ----------
    source, target : TetherModel
        Models with the same total length (any n; the dumbbell counts as n = 1).
    x : array_like
        Source state.

    Returns
    -------
    numpy.ndarray
        Target state, length ``target.nx``.
    """
    if source.n == target.n:
        return np.array(x, dtype=float)
    r_src, v_src = _chain_kinematics(source, np.asarray(x, dtype=float))
    s_src = np.linspace(1.0, 0.0, source.n + 1)  # arc length of mass k from the main satellite
    s_tgt = np.linspace(1.0, 0.0, target.n + 1)
    r = np.column_stack([np.interp(s_tgt, s_src[::-1], r_src[::-1, i]) for i in range(3)])
    v = np.column_stack([np.interp(s_tgt, s_src[::-1], v_src[::-1, i]) for i in range(3)])
    n = target.n
    out = np.zeros(4 * n)
    for j in range(n):  # segment j joins mass j+1 (index j+1) to mass j (index j)
        p = r[j] - r[j + 1]
        dp = v[j] - v[j + 1]
        rho2 = p[0] ** 2 + p[1] ** 2
        rho = np.sqrt(rho2)
        out[j] = np.arctan2(p[1], p[0])
        out[n + j] = np.arctan2(p[2], rho)
        out[2 * n + j] = (p[0] * dp[1] - p[1] * dp[0]) / rho2
        out[3 * n + j] = (rho * dp[2] - p[2] * (p[0] * dp[0] + p[1] * dp[1]) / rho) / (
            rho2 + p[2] ** 2
        )
    return out


def _chain_kinematics(model: TetherModel, x: np.ndarray):
    """Positions and ν-rates of masses 1 … n+1 in units of L (rows)."""
    length = model.params.length_m
    r = np.asarray(model.positions(x)).T / length
    v = np.asarray(model.velocities(x)).T / length
    return r, v
