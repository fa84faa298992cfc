"""Plain (covariance-form) unscented Kalman filter in NumPy, an oracle for the SR-UKF.

Independent of ``tetherocp.estimation``: the weights are recomputed here from the
formulas, the sigma points use ``numpy.linalg.cholesky`` of P (the lower Cholesky factor
is unique, so these are the points the square-root filter draws from S), and all moments
are explicit weighted sums over all 2L + 1 points, with no QR and no Cholesky updates.

The augmented variant draws the full 2L + 1 points of z = [x; v; w] (Eq. 22), including
those along noise directions a model does not take.
"""

from __future__ import annotations

import numpy as np


def ut_weights(L, alpha=0.5, beta=2.0, kappa=None):
    """Scaled-UT weights ``(Wm, Wc, gamma)`` for dimension ``L`` (kappa None -> 3 - L)."""
    kappa = 3.0 - L if kappa is None else kappa
    lam = alpha**2 * (L + kappa) - L
    Wm = np.r_[lam / (L + lam), np.full(2 * L, 0.5 / (L + lam))]
    Wc = Wm.copy()
    Wc[0] += 1.0 - alpha**2 + beta
    return Wm, Wc, np.sqrt(L + lam)


def sigma_points(z, P, gamma):
    """Columns ``[z, z + gamma C, z - gamma C]`` with ``C = chol(P)`` (lower)."""
    C = np.linalg.cholesky(P)
    return np.column_stack([z, z[:, None] + gamma * C, z[:, None] - gamma * C])


def _moments(Y, Wm, Wc):
    ym = Y @ Wm
    dY = Y - ym[:, None]
    return ym, dY, (dY * Wc) @ dY.T


def ut_predict(f, x, P, Q, weights, drop_negative_center=False):
    """Additive-noise UKF prediction.

    ``drop_negative_center=True`` evaluates the covariance with ``Wc[0]`` replaced by
    ``max(Wc[0], 0)`` (the square-root filter's conservative fallback).
    """
    Wm, Wc, gamma = weights
    if drop_negative_center:
        Wc = Wc.copy()
        Wc[0] = max(Wc[0], 0.0)
    X = sigma_points(x, P, gamma)
    Xp = np.column_stack([f(X[:, i]) for i in range(X.shape[1])])
    xm, _, Pp = _moments(Xp, Wm, Wc)
    return xm, Pp + Q


def ut_update(h, x, P, y, R, weights, drop_negative_center=False):
    """Additive-noise UKF update with sigma points redrawn from ``(x, P)``.

    Returns
    -------
    x_new, P_new, innovation, Py
    """
    Wm, Wc, gamma = weights
    if drop_negative_center:
        Wc = Wc.copy()
        Wc[0] = max(Wc[0], 0.0)
    X = sigma_points(x, P, gamma)
    Y = np.column_stack([h(X[:, i]) for i in range(X.shape[1])])
    ym, dY, Py = _moments(Y, Wm, Wc)
    Py = Py + R
    dX = X - x[:, None]
    Pxy = (dX * Wc) @ dY.T
    K = Pxy @ np.linalg.inv(Py)
    nu = y - ym
    return x + K @ nu, P - K @ Py @ K.T, nu, Py


def ut_predict_augmented(f, x, P, Q, nw, weights):
    """Augmented prediction: points over z = [x; v; w], ``x_next = f(x, v)``."""
    Wm, Wc, gamma = weights
    nx, nv = len(x), Q.shape[0]
    Pz = np.zeros((nx + nv + nw, nx + nv + nw))
    Pz[:nx, :nx], Pz[nx : nx + nv, nx : nx + nv] = P, Q
    Pz[nx + nv :, nx + nv :] = np.eye(nw)  # irrelevant to f; only the point count matters
    Z = sigma_points(np.r_[x, np.zeros(nv + nw)], Pz, gamma)
    Xp = np.column_stack([f(Z[:nx, i], Z[nx : nx + nv, i]) for i in range(Z.shape[1])])
    xm, _, Pp = _moments(Xp, Wm, Wc)
    return xm, Pp


def ut_update_augmented(h, x, P, y, R, nv, weights):
    """Augmented update: points over z = [x; v; w] drawn from the prediction, ``y = h(x, w)``."""
    Wm, Wc, gamma = weights
    nx, nw = len(x), R.shape[0]
    Pz = np.zeros((nx + nv + nw, nx + nv + nw))
    Pz[:nx, :nx], Pz[nx + nv :, nx + nv :] = P, R
    Pz[nx : nx + nv, nx : nx + nv] = np.eye(nv)  # irrelevant to h
    Z = sigma_points(np.r_[x, np.zeros(nv + nw)], Pz, gamma)
    Y = np.column_stack([h(Z[:nx, i], Z[nx + nv :, i]) for i in range(Z.shape[1])])
    ym, dY, Py = _moments(Y, Wm, Wc)
    dX = Z[:nx] - x[:, None]
    Pxy = (dX * Wc) @ dY.T
    K = Pxy @ np.linalg.inv(Py)
    nu = y - ym
    return x + K @ nu, P - K @ Py @ K.T, nu, Py
