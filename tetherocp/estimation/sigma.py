"""Scaled symmetric sigma-point scheme (Julier 2002; Williams Part 2, Eqs. 23-30).

The scheme is a small immutable object so that a filter can be built with another
scheme without touching the filter: anything with a ``weights(L)`` method returning a
:class:`SigmaWeights` works, provided the points are the symmetric set
``[x, x + gamma S, x - gamma S]`` and all non-central covariance weights are equal and
positive (the square-root filter factors them with a single QR).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["SigmaPoints", "SigmaWeights"]


@dataclass(frozen=True)
class SigmaWeights:
    """Weights of a symmetric sigma-point set of dimension ``L`` (``2L + 1`` points).

    Attributes
    ----------
    L : int
        Dimension of the (possibly augmented) vector the points are drawn for.
    lam : float
        Scaling parameter lambda = alpha^2 (L + kappa) - L (dimensionless).
    gamma : float
        Spread factor sqrt(L + lambda); the points are x +- gamma * S[:, j] (Eq. 24).
    W_mean : numpy.ndarray, shape (2L + 1,)
        Mean weights (Eq. 27); they sum to one.
    W_cov : numpy.ndarray, shape (2L + 1,)
        Covariance weights (Eq. 30). ``W_cov[0]`` may be negative (for alpha = 0.5 and
        kappa = 3 - L it is negative as soon as L >= 3).
    """

    L: int
    lam: float
    gamma: float
    W_mean: np.ndarray
    W_cov: np.ndarray

    @property
    def W0_mean(self) -> float:
        """Central mean weight (may be negative)."""
        return float(self.W_mean[0])

    @property
    def W0_cov(self) -> float:
        """Central covariance weight (may be negative)."""
        return float(self.W_cov[0])

    @property
    def Wi(self) -> float:
        """Common weight of the ``2L`` non-central points (mean and covariance)."""
        return float(self.W_mean[1]) if self.L > 0 else 0.0


@dataclass(frozen=True)
class SigmaPoints:
    """Scaled unscented transform parameters (van der Merwe & Wan 2001).

    Parameters
    ----------
    alpha : float, default 0.5
        Spread of the points around the mean, 0 < alpha (the paper uses 0.5).
    beta : float, default 2.0
        Prior-knowledge term added to the central covariance weight (2 is optimal for a
        Gaussian prior).
    kappa : float or None, default None
        Secondary scaling. ``None`` means ``3 - L`` (the paper's choice, which makes
        ``L + kappa = 3`` for every dimension).

    Notes
    -----
    With ``lambda = alpha^2 (L + kappa) - L``::

        gamma   = sqrt(L + lambda)
        W0_mean = lambda / (L + lambda)
        W0_cov  = lambda / (L + lambda) + 1 - alpha^2 + beta
        Wi      = 1 / (2 (L + lambda)),  i = 1 ... 2L

    For the defaults and L = 4: lambda = -3.25, W0_mean = -13/3, W0_cov = -19/12.
    """

    alpha: float = 0.5
    beta: float = 2.0
    kappa: float | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.alpha) and self.alpha > 0.0):
            raise ValueError(f"SigmaPoints: alpha must be a positive finite number, got {self.alpha!r}")
        if not math.isfinite(self.beta):
            raise ValueError(f"SigmaPoints: beta must be finite, got {self.beta!r}")
        if self.kappa is not None and not math.isfinite(self.kappa):
            raise ValueError(f"SigmaPoints: kappa must be finite or None, got {self.kappa!r}")

    def kappa_for(self, L: int) -> float:
        """Return kappa for dimension ``L`` (``3 - L`` when ``kappa`` is None).

        Parameters
        ----------
        L : int
            The dimension of the (possibly augmented) state.

        Returns
        -------
        float
            The scaling parameter κ (nondimensional).
        """
        return 3.0 - L if self.kappa is None else float(self.kappa)

    def weights(self, L: int) -> SigmaWeights:
        """Weights and spread for a set of ``2L + 1`` points.

        Parameters
        ----------
        L : int
            Dimension of the vector the points are drawn for (L >= 1).

        Returns
        -------
        SigmaWeights

        Raises
        ------
        ValueError
            If ``L < 1`` or ``L + lambda <= 0`` (the spread would be imaginary).
        """
        L = int(L)
        if L < 1:
            raise ValueError(f"SigmaPoints.weights: L must be >= 1, got {L}")
        kappa = self.kappa_for(L)
        lam = self.alpha**2 * (L + kappa) - L
        if not L + lam > 0.0:
            raise ValueError(
                f"SigmaPoints.weights: L + lambda = alpha^2 (L + kappa) = {L + lam!r} must be > 0 "
                f"(L={L}, alpha={self.alpha}, kappa={kappa})"
            )
        wi = 1.0 / (2.0 * (L + lam))
        W_mean = np.full(2 * L + 1, wi)
        W_cov = np.full(2 * L + 1, wi)
        W_mean[0] = lam / (L + lam)
        W_cov[0] = lam / (L + lam) + 1.0 - self.alpha**2 + self.beta
        W_mean.setflags(write=False)
        W_cov.setflags(write=False)
        return SigmaWeights(L=L, lam=lam, gamma=math.sqrt(L + lam), W_mean=W_mean, W_cov=W_cov)
