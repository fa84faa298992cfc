"""Sigma-point schemes of the square-root UKF: the paper's scaled set and two options.

* :class:`SigmaPoints` -- the scaled symmetric set of ``2L + 1`` points (Julier 2002;
  Williams Part 2, Eqs. 23-30), the default;
* :class:`SimplexSigmaPoints` -- the spherical simplex set of ``L + 2`` points (Julier
  2003), its central weight ``W0`` in [0, 1) a parameter;
* :class:`CubatureSigmaPoints` -- the third-degree spherical-radial cubature rule of ``2L``
  points (Arasaratnam & Haykin 2009), equal positive weights and no central point.

A scheme is a small immutable object. For the filter's dimension ``L`` and the leading
coordinates a model takes it gives a :class:`SigmaSet`: the points, their weights, and the
symbolic steps the filter takes with them (drawing the points, the weighted mean, the
square-root covariance, the cross covariance). Every set here has at most one central
point and one common weight for all the others, so a single QR factors the others and the
centre, when its covariance weight is not zero, is one rank-1 Cholesky update (weight > 0)
or downdate (weight < 0, the scaled set's for L >= 3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from tetherocp.estimation.factorizations import cholupdate, tria

__all__ = ["CubatureSigmaPoints", "SigmaPoints", "SigmaSet", "SigmaWeights",
           "SimplexSigmaPoints"]

#: How far the weights of a set may sum from one (a few roundings of O(1) terms; the
#: scaled set's weights of L = 70 sum to one within 3e-15).
_WEIGHT_SUM_TOL = 1e-12


def _constant(A: np.ndarray) -> ca.DM:
    """``A`` as a constant whose zero entries are structural (products skip them)."""
    return ca.sparsify(ca.DM(A))


@dataclass(frozen=True, eq=False)
class SigmaSet:
    """Sigma points of dimension ``L`` along its first ``n`` coordinates, with their weights.

    The filter draws the points around ``[x; 0]`` with ``D = blockdiag(S, noise factor)``
    (``P = D D^T``): point ``i`` is the centre plus ``D offsets[:, i]``. Points of the
    ``L``-dimensional set that differ from the centre only in the coordinates after the
    first ``n`` (noise a model does not take) give the model's value at the centre, so
    they are merged into the central weights; a centre whose weights are both zero is
    not evaluated.

    Parameters
    ----------
    L : int
        Dimension the weights belong to (the filter's, augmented or not).
    offsets : numpy.ndarray, shape (n, m)
        Unit offsets of the non-central points (dimensionless: multiples of the factor's
        columns).
    Wi : float
        Common mean and covariance weight of the ``m`` non-central points.
    W0_mean, W0_cov : float, default 0.0
        Mean and covariance weights of the central point (both zero: no central point).
    gamma : float or None, default None
        Spread of a symmetric set, whose offsets are ``[gamma I, -gamma I]``; None for a
        set that is not symmetric.

    Attributes
    ----------
    centre : bool
        Whether the set has a central point (first in the point order).
    count : int
        Number of points evaluated, ``m + centre``.
    W_mean, W_cov : numpy.ndarray, shape (count,)
        Mean and covariance weights in the point order.

    Raises
    ------
    ValueError
        If the mean weights do not sum to one or ``Wi`` is not positive.
    """

    L: int
    offsets: np.ndarray
    Wi: float
    W0_mean: float = 0.0
    W0_cov: float = 0.0
    gamma: float | None = None
    centre: bool = field(init=False)

    def __post_init__(self) -> None:
        offsets = np.array(self.offsets, dtype=float)
        offsets.setflags(write=False)
        object.__setattr__(self, "offsets", offsets)
        object.__setattr__(self, "centre", not (self.W0_mean == 0 and self.W0_cov == 0))
        if not self.Wi > 0:
            raise ValueError(f"SigmaSet: the common weight must be positive, got {self.Wi!r}")
        total = self.W0_mean + offsets.shape[1] * self.Wi
        if abs(total - 1.0) > _WEIGHT_SUM_TOL:
            raise ValueError(f"SigmaSet: the mean weights sum to {total!r}, not one")

    @property
    def n(self) -> int:
        """Coordinates the points are drawn along."""
        return self.offsets.shape[0]

    @property
    def count(self) -> int:
        """Number of points evaluated."""
        return self.offsets.shape[1] + int(self.centre)

    @property
    def W_mean(self) -> np.ndarray:
        """Mean weights in the point order (centre first, if any)."""
        return np.r_[[self.W0_mean] * self.centre, np.full(self.offsets.shape[1], self.Wi)]

    @property
    def W_cov(self) -> np.ndarray:
        """Covariance weights in the point order (centre first, if any)."""
        return np.r_[[self.W0_cov] * self.centre, np.full(self.offsets.shape[1], self.Wi)]

    def draw(self, center, D):
        """The points around ``center`` (Eq. 24 for the scaled set).

        Parameters
        ----------
        center : casadi.MX, casadi.DM or casadi.SX, shape (n, 1)
            The mean (state, then zeros for the noise).
        D : same kind, shape (n, n)
            Factor of the covariance, ``P = D D^T``.

        Returns
        -------
        same kind, shape (n, count)
            The points, the centre first if the set has one.
        """
        if self.gamma is not None:
            C = ca.repmat(center, 1, self.n)
            points = [C + self.gamma * D, C - self.gamma * D]
        else:
            points = [ca.repmat(center, 1, self.offsets.shape[1]) + D @ _constant(self.offsets)]
        return ca.horzcat(*([center] * self.centre), *points)

    def state_free(self, nx: int) -> list[int]:
        """Points whose first ``nx`` coordinates are the centre's (the centre included).

        Parameters
        ----------
        nx : int
            Number of state coordinates (the rest are noise).

        Returns
        -------
        list of int
            Their indices in the point order.
        """
        c = int(self.centre)
        moved = np.any(self.offsets[:nx] != 0, axis=0)
        return [0] * self.centre + [c + i for i in np.flatnonzero(~moved)]

    def mean(self, Y):
        """Weighted mean of the images ``Y`` (Eqs. 26, 33) and their deviations from it.

        With a centre it is evaluated as ``Y_0 + t`` with ``t = Wi sum_{i>0} (Y_i - Y_0)``
        (the weights sum to one): the large negative W0 of the scaled set (-41.7 for
        L = 32) would otherwise multiply the rounding of ``Y_0`` by ``|W0|``. The central
        deviation is ``-t`` itself, which is what ``Y_0 - (Y_0 + t)`` is exactly; written
        so, it has no cancellation, and CasADi's SX simplification (which rewrites
        ``a - (a + b)`` to ``-b``) gives the expanded and the MX forms the same
        operations. Without a centre all weights are equal and positive: a plain sum.

        Parameters
        ----------
        Y : casadi.MX, shape (ny, count)
            The model at the points, in the point order.

        Returns
        -------
        mean : casadi.MX, shape (ny, 1)
        dY : casadi.MX, shape (ny, count)
            ``Y - mean``.
        """
        m = Y.shape[1]
        if not self.centre:
            mean = self.Wi * ca.sum2(Y)
            return mean, Y - ca.repmat(mean, 1, m)
        y0 = Y[:, 0]
        t = self.Wi * ca.sum2(Y[:, 1:] - ca.repmat(y0, 1, m - 1))
        mean = y0 + t
        return mean, ca.horzcat(-t, Y[:, 1:] - ca.repmat(mean, 1, m - 1))

    def sqrt_cov(self, dY, sqrt_noise, rtol: float):
        """Square-root covariance of the deviations ``dY`` (Eqs. 28-29 / 34-35).

        ``qr([sqrt(Wi) dY_i (non-central), sqrt_noise])``, then the centre's rank-1
        update or downdate with ``W0_cov`` (none without a centre or for a zero weight).

        Parameters
        ----------
        dY : casadi.MX, shape (ny, count)
            Deviations from :meth:`mean`.
        sqrt_noise : casadi.MX or None, shape (ny, ny)
            Lower factor of additive noise (None: no additive noise).
        rtol : float
            Positive-definiteness margin of the downdate.

        Returns
        -------
        S_sr : casadi.MX, shape (ny, ny)
            Lower-triangular factor.
        ok : casadi.MX
            Downdate flag (1 unless a downdate lost positive definiteness).
        S_qr : casadi.MX, shape (ny, ny)
            The QR factor before the central update (the covariance without the centre).
        """
        c = int(self.centre)
        cols = [np.sqrt(self.Wi) * dY[:, c:]]
        if sqrt_noise is not None:
            cols.append(ca.tril(sqrt_noise))
        S_qr = tria(ca.horzcat(*cols))
        # a zero weight returns the factor unchanged, which is also the centre-less case
        S_sr, ok = cholupdate(S_qr, dY[:, 0], self.W0_cov if self.centre else 0.0, rtol)
        return S_sr, ok, S_qr

    def cross(self, S, dY):
        """Cross covariance ``sum_i Wc_i dX_i dY_i^T`` of points drawn with factor ``S``.

        The state deviations of points drawn around the mean are exactly ``S`` times their
        offsets' state rows (the weighted offsets average to zero, the centre's deviation
        is zero): Eq. 36 with the redrawn points.

        Parameters
        ----------
        S : casadi.MX, shape (nx, nx)
            Lower factor the points' state part was drawn with.
        dY : casadi.MX, shape (ny, count)
            Deviations of the images, from :meth:`mean`.

        Returns
        -------
        casadi.MX, shape (nx, ny)
        """
        nx, c, n = S.shape[0], int(self.centre), self.n
        if self.gamma is not None:
            return (self.Wi * self.gamma) * (S @ (dY[:, c:c + nx] - dY[:, c + n:c + n + nx]).T)
        return self.Wi * (S @ (_constant(self.offsets[:nx]) @ dY[:, c:].T))


def _active(L: int, n: int | None) -> int:
    """The number of coordinates points are drawn along, checked (``None``: all ``L``)."""
    L = int(L)
    if L < 1:
        raise ValueError(f"sigma points: L must be >= 1, got {L}")
    n = L if n is None else int(n)
    if not 1 <= n <= L:
        raise ValueError(f"sigma points: the coordinates drawn along must be 1 ... L = {L}, "
                         f"got {n}")
    return n


def _symmetric(L: int, n: int, gamma: float, Wi: float, W0_mean: float,
               W0_cov: float) -> SigmaSet:
    """The symmetric set ``[centre, +gamma e_j, -gamma e_j]`` along ``n`` of ``L`` coordinates.

    The ``2 (L - n)`` points along the other coordinates are merged into the centre.
    """
    extra = 2 * (L - n) * Wi
    eye = np.eye(n)
    return SigmaSet(L=L, offsets=np.hstack([gamma * eye, -gamma * eye]), Wi=Wi,
                    W0_mean=W0_mean + extra, W0_cov=W0_cov + extra, gamma=gamma)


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

    #: The name of the set in a scenario's ``[filter] sigma_points``.
    name = "scaled"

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

    def sigma_set(self, L: int, n: int | None = None) -> SigmaSet:
        """The ``2L + 1`` points drawn along the first ``n`` of ``L`` coordinates.

        Parameters
        ----------
        L : int
            Dimension the weights belong to.
        n : int, optional
            Coordinates a model takes (default ``L``); the ``2 (L - n)`` points along the
            others are merged into the centre, leaving ``2n + 1``.

        Returns
        -------
        SigmaSet
            Symmetric, spread ``gamma``, the centre's covariance weight negative for the
            defaults and ``L >= 3``.
        """
        n = _active(L, n)
        w = self.weights(L)
        return _symmetric(L, n, w.gamma, w.Wi, w.W0_mean, w.W0_cov)


@dataclass(frozen=True)
class SimplexSigmaPoints:
    """Spherical simplex set of ``L + 2`` points (Julier 2003).

    A central point of weight ``W0`` and ``L + 1`` points of weight
    ``W1 = (1 - W0) / (L + 1)``, built one dimension at a time: in dimension ``j`` the
    ``j`` points so far move by ``-1 / sqrt(j (j + 1) W1)`` and a new one is placed at
    ``j / sqrt(j (j + 1) W1)``, so that the weighted points have mean zero and covariance
    ``I``. They lie on a sphere of radius ``sqrt(L / (1 - W0))`` (in units of the
    covariance's factor; the cubature set's is ``sqrt(L)``, the scaled set's
    ``alpha sqrt(3)``). The covariance weights are the mean weights: all non-negative, so
    the square-root covariance needs no downdate.

    Parameters
    ----------
    w0 : float, default 0.0
        Weight of the central point, in [0, 1). With 0 the centre carries no weight and is
        not evaluated (``L + 1`` points); a larger ``w0`` pushes the others further out.

    Notes
    -----
    The points are not symmetric about the mean, so unlike the scaled and cubature sets
    the set does not match the (zero) third moments of a Gaussian.
    """

    w0: float = 0.0

    #: The name of the set in a scenario's ``[filter] sigma_points``.
    name = "simplex"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.w0) and 0.0 <= self.w0 < 1.0):
            raise ValueError(f"SimplexSigmaPoints: w0 must be in [0, 1), got {self.w0!r}")

    def sigma_set(self, L: int, n: int | None = None) -> SigmaSet:
        """The ``L + 2`` points drawn along the first ``n`` of ``L`` coordinates.

        Parameters
        ----------
        L : int
            Dimension the weights belong to.
        n : int, optional
            Coordinates a model takes (default ``L``). The simplex built in the order of
            the coordinates places its last ``L - n`` points along the others alone: they
            are merged into the centre, leaving ``n + 2`` (``n + 1`` for ``w0 = 0`` and
            ``n = L``).

        Returns
        -------
        SigmaSet
        """
        n = _active(L, n)
        L = int(L)
        W1 = (1.0 - self.w0) / (L + 1)
        offsets = np.zeros((n, n + 1))
        for j in range(n):
            d = 1.0 / math.sqrt((j + 1) * (j + 2) * W1)
            offsets[j, :j + 1] = -d
            offsets[j, j + 1] = (j + 1) * d
        W0 = self.w0 + (L - n) * W1
        return SigmaSet(L=L, offsets=offsets, Wi=W1, W0_mean=W0, W0_cov=W0)


@dataclass(frozen=True)
class CubatureSigmaPoints:
    """Third-degree spherical-radial cubature rule: ``2L`` points (Arasaratnam & Haykin 2009).

    The points ``x +- sqrt(L) S e_j``, each of weight ``1 / (2L)``; no central point and no
    negative weight, so the square-root covariance is one QR without a Cholesky downdate.
    It is the scaled set with alpha = 1, beta = 0, kappa = 0, whose central weights are
    then zero.
    """

    #: The name of the set in a scenario's ``[filter] sigma_points``.
    name = "cubature"

    def sigma_set(self, L: int, n: int | None = None) -> SigmaSet:
        """The ``2L`` points drawn along the first ``n`` of ``L`` coordinates.

        Parameters
        ----------
        L : int
            Dimension the weights belong to.
        n : int, optional
            Coordinates a model takes (default ``L``); the ``2 (L - n)`` points along the
            others form a central point of weight ``(L - n) / L``.

        Returns
        -------
        SigmaSet
            Symmetric, spread ``sqrt(L)``.
        """
        n = _active(L, n)
        L = int(L)
        return _symmetric(L, n, math.sqrt(L), 0.5 / L, 0.0, 0.0)
