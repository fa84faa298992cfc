"""Textbook linear Kalman filter in NumPy: the oracle for the SR-UKF on linear models.

Written independently of ``tetherocp.estimation``: covariance form, explicit inverse of
the (small) innovation covariance, Joseph-form covariance update for symmetry.
"""

from __future__ import annotations

import numpy as np


def kf_predict(x, P, A, Q):
    """``x <- A x``, ``P <- A P A^T + Q``."""
    return A @ x, A @ P @ A.T + Q


def kf_update(x, P, y, C, R):
    """Measurement update with ``y = C x + w``, ``w ~ N(0, R)``.

    Returns
    -------
    x_new, P_new, innovation, Py
    """
    nu = y - C @ x
    Py = C @ P @ C.T + R
    K = P @ C.T @ np.linalg.inv(Py)
    IKC = np.eye(len(x)) - K @ C
    P_new = IKC @ P @ IKC.T + K @ R @ K.T  # Joseph form
    return x + K @ nu, 0.5 * (P_new + P_new.T), nu, Py
