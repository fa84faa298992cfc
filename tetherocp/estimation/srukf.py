"""Model-agnostic square-root unscented Kalman filter as CasADi Functions.

Williams, "Electrodynamic Tethers Under Forced-Current Variations Part 2", Eqs. 20-39,
after van der Merwe & Wan (2001). The filter is split into two Functions so that a
multi-rate driver can predict every step and update only when a measurement arrives:

``predict(x[nx], S[nx,nx], p[np_f], sqrtQ) -> (x_pred, S_pred, ok)``
``update(x_pred, S_pred, y[ny], p[np_h], sqrtR) -> (x, S, ok, innovation[ny], Sy[ny,ny])``

Design choices (see also the class docstring):

* Eq. 31 -- the update REDRAWS its sigma points from the predicted (x_pred, S_pred)
  (van der Merwe's additive-noise variant) instead of extending the propagated set with
  +-gamma sqrt(Q). The split predict/update interface needs it (update does not see the
  propagated points, and several predicts may come between two updates), and it makes the
  filter exactly the Kalman filter on a linear-Gaussian model.
* W0_cov < 0 (with kappa = 3 - L, W0_cov = 2 - alpha^2 + beta - L / (3 alpha^2), which for
  alpha = 0.5, beta = 2 is 3.75 - 4L/3 < 0 as soon as L >= 3) turns the central
  Cholupdate of Eqs. 29/35 into a downdate with sqrt(|W0_cov|).
  The sign is a build-time constant, so the matching algorithm is chosen when the Function
  is built.
* Fallback -- a downdate that would lose positive definiteness (a pivot with
  r_kk^2 - |w| x_k^2 <= rtol r_kk^2) is detected and ``ok = 0`` is returned; the factor
  then comes, through ``if_else``, from
  (1) the same covariance formed explicitly and symmetrised -- predict:
  P = sum_i Wc_i dX_i dX_i^T + Q, evaluated as S_qr S_qr^T + W0_cov d0 d0^T where S_qr
  is the QR factor of the non-central points and Q; update: Py likewise, then
  P = P_pred - K Py K^T (as Z^T Z, Z = Sy^-1 Pxy^T) -- refactored by symbolic Cholesky,
  if that is positive definite (all pivots > rtol P_jj); otherwise
  (2) (only when W0_cov < 0) the covariance with the negative central weight dropped:
  predict returns S_qr, i.e. P + |W0_cov| d0 d0^T (conservative); update uses
  Py + |W0_cov| e0 e0^T for the gain and P_pred - K Py K^T, which is then a Schur
  complement of a positive-weight sum and so positive semidefinite by construction; it
  is factored with a pivot floor (tiny diagonal jitter only where needed).
  All branches are guarded (floored square roots and divisors, identity rotations for
  failed pivots) so the untaken one is finite too.
* Augmented noise (Eq. 22): points along noise directions a model does not take
  (measurement noise in predict, process noise in update) coincide with the central
  point; they are merged into the central weight instead of being evaluated.
"""

from __future__ import annotations

from collections.abc import Sequence

import casadi as ca
import numpy as np

from tetherocp.estimation.cholesky import (
    DEFAULT_RTOL,
    chol,
    cholupdate,
    cholupdate_columns,
    solve_lower,
    solve_lower_t,
    tria,
)
from tetherocp.estimation.sigma import SigmaPoints, SigmaWeights

__all__ = ["SquareRootUKF"]


# --------------------------------------------------------------------------- helpers
def _center_weights(w: SigmaWeights, n_inactive: int) -> tuple[float, float, float]:
    """Central weights after merging points that perturb only inactive noise dimensions.

    In the augmented filter the points along a noise direction the model does not take
    (the measurement noise in predict, the process noise in update) map exactly onto the
    central point. Their ``2 n_inactive`` weights are merged into the centre, which gives
    the same mean and covariance as evaluating those copies.

    Returns
    -------
    (W0_mean, W0_cov, Wi) : tuple of float
    """
    extra = 2 * n_inactive * w.Wi
    return w.W0_mean + extra, w.W0_cov + extra, w.Wi


def _sigma_set(x, S, noise_factor, gamma: float):
    """Sigma points around ``[x; 0]`` with factor ``blockdiag(S, noise_factor)``.

    Returns
    -------
    X : casadi.SX, shape (nx, 2 n_a + 1)
        State part, columns ``[x, x + gamma S, x (nn times), x - gamma S, x (nn times)]``.
    N : casadi.SX or None, shape (nn, 2 n_a + 1)
        Noise part (None if ``noise_factor`` is None).
    """
    nx = S.shape[0]
    nn = 0 if noise_factor is None else noise_factor.shape[0]
    na = nx + nn
    center = ca.vertcat(x, ca.SX.zeros(nn, 1))
    D = S if noise_factor is None else ca.diagcat(S, noise_factor)
    C = ca.repmat(center, 1, na)
    pts = ca.horzcat(center, C + gamma * D, C - gamma * D)
    if noise_factor is None:
        return pts, None
    return pts[:nx, :], pts[nx:, :]


def _mean(Y, Wi: float):
    """Weighted mean ``W0m Y_0 + Wi sum_{i>0} Y_i`` (Eqs. 26, 33).

    Evaluated as ``Y_0 + Wi sum_{i>0} (Y_i - Y_0)`` (the weights sum to one): the large
    negative W0m of alpha = 0.5 (-41.7 for L = 32) would otherwise multiply the rounding
    of ``Y_0`` by ``|W0m|``.
    """
    y0 = Y[:, 0]
    return y0 + Wi * ca.sum2(Y[:, 1:] - ca.repmat(y0, 1, Y.shape[1] - 1))


def _sqrt_cov(dY, W0c: float, Wi: float, sqrt_noise, rtol: float):
    """Square-root covariance of deviations ``dY`` (Eqs. 28-29 / 34-35).

    Returns
    -------
    S_sr : SX
        ``Cholupdate(qr([sqrt(Wi) dY_1:, sqrt_noise]), dY_0, W0c)``.
    ok : SX
        Downdate flag (1 if ``W0c >= 0``).
    S_qr : SX
        The QR factor before the central update (the covariance without the centre).
    """
    cols = [np.sqrt(Wi) * dY[:, 1:]]
    if sqrt_noise is not None:
        cols.append(ca.tril(sqrt_noise))
    S_qr = tria(ca.horzcat(*cols))
    S_sr, ok = cholupdate(S_qr, dY[:, 0], W0c, rtol)
    return S_sr, ok, S_qr


def _gain(Pxy, Sy):
    """Gain ``K = (Pxy / Sy^T) / Sy`` (Eq. 37) and ``U = K Sy`` by triangular solves.

    With ``Z = Sy^{-1} Pxy^T``: ``K^T = Sy^{-T} Z`` and ``K Sy = Z^T``, and
    ``K Py K^T = Z^T Z`` is symmetric by construction.

    Returns
    -------
    K : SX, shape (nx, ny)
    Z : SX, shape (ny, nx)
    """
    Z = solve_lower(Sy, Pxy.T)
    K = solve_lower_t(Sy, Z).T
    return K, Z


def _predict_moments(Xp, sqrtQ, W0c: float, Wi: float, rtol: float):
    """Predicted mean and factor from propagated points (Eqs. 26, 28, 29 + fallback).

    Parameters
    ----------
    Xp : SX, shape (nx, N)
        Propagated sigma points, centre first.
    sqrtQ : SX or None
        Additive process-noise root (None in the augmented filter).
    W0c, Wi : float
        Central (merged) and non-central covariance weights.
    rtol : float
        Positive-definiteness margin.

    Returns
    -------
    x_pred : SX (nx, 1); S_pred : SX (nx, nx); ok : SX scalar
    """
    npts = Xp.shape[1]
    xm = _mean(Xp, Wi)
    dX = Xp - ca.repmat(xm, 1, npts)
    S_sr, ok_sr, S_qr = _sqrt_cov(dX, W0c, Wi, sqrtQ, rtol)
    if W0c >= 0:
        return xm, ca.densify(S_sr), ca.SX(ok_sr)  # an update cannot fail
    # fallback (1): the same covariance formed explicitly,
    # S_qr S_qr^T = sum_{i>0} Wc_i dX_i dX_i^T + Q, plus the negative centre term
    d0 = dX[:, 0]
    S1, ok1 = chol(S_qr @ S_qr.T + W0c * (d0 @ d0.T), rtol)
    # fallback (2): drop the negative centre term, conservative and PSD
    S_fb = ca.if_else(ok1, S1, S_qr)
    return xm, ca.densify(ca.if_else(ok_sr, S_sr, S_fb)), ca.SX(ok_sr)


def _update_moments(x, S, Y, y, sqrtR, W0c: float, Wi: float, gamma: float, rtol: float):
    """Measurement update from the redrawn points (Eqs. 33-39 + fallback).

    Parameters
    ----------
    x : SX, shape (nx, 1)
        Predicted mean (centre of the redrawn points).
    S : SX, shape (nx, nx)
        Lower-triangular predicted factor the points were drawn from.
    Y : SX, shape (ny, N)
        Measurement sigma points, ordered ``[centre, +gamma S, +noise, -gamma S, -noise]``.
    y : SX, shape (ny, 1)
        Measurement.
    sqrtR : SX or None
        Additive measurement-noise root (None in the augmented filter).
    W0c, Wi, gamma : float
        Central (merged) and non-central covariance weights, spread.
    rtol : float
        Positive-definiteness margin.

    Returns
    -------
    x_new, S_new, ok, innovation, Sy : SX
    """
    nx, npts = S.shape[0], Y.shape[1]
    na = (npts - 1) // 2
    yhat = _mean(Y, Wi)
    nu = y - yhat
    dY = Y - ca.repmat(yhat, 1, npts)
    Sy_sr, oky, Sy_qr = _sqrt_cov(dY, W0c, Wi, sqrtR, rtol)
    # Eq. 36 with the redrawn points: dX_0 = 0, dX_j = +-gamma S_j, dX = 0 along noise
    Pxy = (Wi * gamma) * (S @ (dY[:, 1 : nx + 1] - dY[:, na + 1 : na + nx + 1]).T)
    Ppred = S @ S.T

    K, Z = _gain(Pxy, Sy_sr)
    S_sr, okd = cholupdate_columns(S, Z.T, -1.0, rtol)  # Eq. 39, U = K Sy = Z^T
    ok_sr = ca.logic_and(oky, okd)
    sr = (x + K @ nu, S_sr, Sy_sr)

    # fallback (1): Py formed explicitly, P = P_pred - K Py K^T, refactored
    e0 = dY[:, 0]
    Sy1, okA = chol(Sy_qr @ Sy_qr.T + W0c * (e0 @ e0.T), rtol) if W0c < 0 else (Sy_sr, 1)
    K1, Z1 = _gain(Pxy, Sy1)
    S1, okB = chol(Ppred - Z1.T @ Z1, rtol)
    fb = (x + K1 @ nu, S1, Sy1)
    if W0c < 0:
        # fallback (2): negative centre weight dropped from Py; then [P, Pxy; Pxy^T, Py]
        # is a positive-weight sum plus R, so the Schur complement P - Pxy Py^-1 Pxy^T is
        # PSD by construction
        K2, Z2 = _gain(Pxy, Sy_qr)
        S2, _ = chol(Ppred - Z2.T @ Z2, rtol)
        fb = _select(ca.logic_and(okA, okB), fb, (x + K2 @ nu, S2, Sy_qr))
    x_out, S_out, Sy_out = _select(ok_sr, sr, fb)
    return x_out, ca.densify(S_out), ca.SX(ok_sr), nu, ca.densify(Sy_out)


def _select(cond, a, b):
    """Elementwise ``if_else`` for a tuple of equally shaped SX expressions."""
    return tuple(ca.if_else(cond, ai, bi) for ai, bi in zip(a, b, strict=True))


def _check_function(fun, name: str, n_in: int) -> None:
    """Raise a clear error unless ``fun`` is a Function of ``n_in`` column vectors."""
    if not isinstance(fun, ca.Function):
        raise TypeError(f"SquareRootUKF: {name} must be a casadi.Function, got {type(fun).__name__}")
    if fun.n_in() != n_in or fun.n_out() != 1:
        raise ValueError(
            f"SquareRootUKF: {name} must have {n_in} inputs and 1 output, "
            f"has {fun.n_in()} inputs and {fun.n_out()} outputs"
        )
    for i in range(n_in):
        if fun.size2_in(i) != 1 and fun.numel_in(i) != 0:
            raise ValueError(f"SquareRootUKF: input {i} of {name} must be a column vector, "
                             f"got shape {fun.size_in(i)}")
    if fun.size2_out(0) != 1:
        raise ValueError(f"SquareRootUKF: the output of {name} must be a column vector, "
                         f"got shape {fun.size_out(0)}")


# ----------------------------------------------------------------------------- filter
class SquareRootUKF:
    """Square-root unscented Kalman filter built as CasADi Functions.

    Parameters
    ----------
    f : casadi.Function
        Discrete process model. Additive noise (``augmented=False``):
        ``f(x[nx], p[np_f]) -> x_next[nx]``, with ``x_next + v``, ``v ~ N(0, Q)``.
        Augmented (``augmented=True``): ``f(x[nx], v[nv], p[np_f]) -> x_next[nx]``.
        ``p`` packs whatever the step needs (true anomaly, control, step size).
    h : casadi.Function
        Measurement model. Additive: ``h(x[nx], p[np_h]) -> y[ny]`` with ``y + w``,
        ``w ~ N(0, R)``. Augmented: ``h(x[nx], w[nw], p[np_h]) -> y[ny]``.
    sigma : SigmaPoints, optional
        Sigma-point scheme (default ``SigmaPoints()``: alpha 0.5, beta 2, kappa 3 - L).
    augmented : bool, default False
        Use the augmented state of Eq. 22, L = nx + nv + nw (weights and spread are those
        of L in both predict and update); otherwise L = nx and the noise is additive.
    name : str, default "ukf"
        Prefix of the Function names (``<name>_predict``, ``<name>_update``, ...).
    expand : bool, default True
        Expand the Functions to SX (fastest in the VM, one flat instruction list). Set to
        False if ``f`` or ``h`` contain MX-only operations (e.g. an integrator); the
        linear algebra is SX either way.
    rtol : float, default 1e-12
        Positive-definiteness margin of downdates and Cholesky pivots (see
        :data:`tetherocp.estimation.cholesky.DEFAULT_RTOL`). Raising it (e.g. to 0.5)
        forces the fallback path, which tests use.

    Attributes
    ----------
    predict : casadi.Function
        ``(x[nx], S[nx,nx], p[np_f], sqrtQ) -> (x_pred[nx], S_pred[nx,nx], ok)``;
        ``sqrtQ`` is ``[nx,nx]`` (additive) or ``[nv,nv]`` (augmented).
    update : casadi.Function
        ``(x_pred[nx], S_pred[nx,nx], y[ny], p[np_h], sqrtR) -> (x, S, ok,
        innovation[ny], Sy[ny,ny])``; ``sqrtR`` is ``[ny,ny]`` (additive) or
        ``[nw,nw]`` (augmented).
    nx, ny, nv, nw, np_f, np_h, L : int
        Dimensions (``nv = nw = 0`` for additive noise).
    weights : SigmaWeights
        Weights for dimension ``L``.

    Notes
    -----
    * ``S``, ``sqrtQ`` and ``sqrtR`` are LOWER-triangular square roots (P = S S^T);
      only their lower triangles are read. ``ok`` is 1.0, or 0.0 when the fallback of
      the module docstring was taken.
    * The update redraws its sigma points from ``(x_pred, S_pred)`` (see module notes).
    * The filter does not wrap angles: residuals are plain differences; compare angle
      states in Cartesian coordinates.
    * Cost: the fallback branches are evaluated every call (SX has no lazy branch); they
      are O(nx^3) and small next to 2L + 1 model evaluations for the tether models.
    """

    def __init__(
        self,
        f: ca.Function,
        h: ca.Function,
        sigma: SigmaPoints | None = None,
        augmented: bool = False,
        name: str = "ukf",
        expand: bool = True,
        rtol: float = DEFAULT_RTOL,
    ) -> None:
        self.sigma = SigmaPoints() if sigma is None else sigma
        self.augmented = bool(augmented)
        self.name = str(name)
        self.expand = bool(expand)
        self.rtol = float(rtol)
        n_in = 3 if self.augmented else 2
        _check_function(f, "f", n_in)
        _check_function(h, "h", n_in)
        self.f, self.h = f, h
        self.nx = f.size1_in(0)
        if f.size1_out(0) != self.nx:
            raise ValueError(f"SquareRootUKF: f maps x[{self.nx}] to {f.size1_out(0)} values")
        if h.size1_in(0) != self.nx:
            raise ValueError(f"SquareRootUKF: h takes x[{h.size1_in(0)}], f has nx={self.nx}")
        self.nv = f.size1_in(1) if self.augmented else 0
        self.nw = h.size1_in(1) if self.augmented else 0
        self.np_f = f.size1_in(n_in - 1)
        self.np_h = h.size1_in(n_in - 1)
        self.ny = h.size1_out(0)
        self.L = self.nx + self.nv + self.nw
        self.weights = self.sigma.weights(self.L)
        wc = self.weights.W_cov
        wm = self.weights.W_mean
        if not (np.all(wc[1:] == wc[1]) and wc[1] > 0 and np.all(wm[1:] == wc[1])):
            raise ValueError("SquareRootUKF: the non-central mean and covariance weights must "
                             "be equal and positive (one QR factors them)")
        if abs(wm.sum() - 1.0) > 1e-12:
            raise ValueError("SquareRootUKF: the mean weights must sum to one")
        self.predict = self._build_predict()
        self.update = self._build_update(h, self.name + "_update")
        self._update_cache: dict[tuple[int, ...], ca.Function] = {
            tuple(range(self.ny)): self.update
        }

    # ----------------------------------------------------------------- public
    def update_for(self, rows: Sequence[int]) -> ca.Function:
        """Update Function for a subset of the measurement rows (cached per subset).

        Parameters
        ----------
        rows : sequence of int
            Distinct indices into ``y`` (order kept: ``y`` and ``sqrtR`` follow it).

        Returns
        -------
        casadi.Function
            Same signature as :attr:`update` with ``y[len(rows)]``. Additive noise:
            ``sqrtR`` is the ``[len(rows), len(rows)]`` lower factor of ``R[rows][:, rows]``
            (for a non-diagonal R that is not ``sqrtR[rows][:, rows]``). Augmented: the
            noise vector is unchanged, ``sqrtR`` stays ``[nw, nw]``; ``innovation`` and
            ``Sy`` refer to the selected rows.
        """
        key = tuple(int(r) for r in rows)
        if not key:
            raise ValueError("SquareRootUKF.update_for: rows must not be empty")
        if len(set(key)) != len(key) or min(key) < 0 or max(key) >= self.ny:
            raise ValueError(
                f"SquareRootUKF.update_for: rows must be distinct indices in [0, {self.ny}), "
                f"got {key}"
            )
        if key not in self._update_cache:
            suffix = "_".join(str(r) for r in key)
            hsub = self._restrict_h(key, f"{self.name}_h_{suffix}")
            self._update_cache[key] = self._build_update(hsub, f"{self.name}_update_{suffix}")
        return self._update_cache[key]

    # ----------------------------------------------------------------- build
    def _restrict_h(self, rows: tuple[int, ...], name: str) -> ca.Function:
        """``h`` with only the output rows ``rows``."""
        args = self.h.mx_in()
        y = self.h.call(args)[0]
        return ca.Function(name, args, [y[list(rows)]], self.h.name_in(), ["y"])

    def _finish(self, F: ca.Function) -> ca.Function:
        return F.expand() if self.expand else F

    def _build_predict(self) -> ca.Function:
        nx, nq = self.nx, (self.nv if self.augmented else self.nx)
        gamma = self.weights.gamma
        _, W0c, Wi = _center_weights(self.weights, self.nw)
        rtol = self.rtol

        # 1) sigma points (SX): state part and, if augmented, process-noise part
        xs, Ss, Qs = ca.SX.sym("x", nx), ca.SX.sym("S", nx, nx), ca.SX.sym("sqrtQ", nq, nq)
        X, V = _sigma_set(xs, ca.tril(Ss), ca.tril(Qs) if self.augmented else None, gamma)
        npts = X.shape[1]
        draw = ca.Function(f"{self.name}_predict_draw", [xs, Ss, Qs],
                           [X, V if V is not None else ca.SX(0, npts)])

        # 2) moments of the propagated points (SX), Eqs. 26, 28, 29
        Xp = ca.SX.sym("Xp", nx, npts)
        outs = _predict_moments(Xp, None if self.augmented else Qs, W0c, Wi, rtol)
        core = ca.Function(f"{self.name}_predict_core", [Xp, Qs], list(outs))

        # 3) assemble in MX: draw -> f.map -> moments
        x, S = ca.MX.sym("x", nx), ca.MX.sym("S", nx, nx)
        p, sq = ca.MX.sym("p", self.np_f), ca.MX.sym("sqrtQ", nq, nq)
        Xd, Vd = draw(x, S, sq)
        fmap = self.f.map(npts)
        P = ca.repmat(p, 1, npts)
        Xn = fmap(Xd, Vd, P) if self.augmented else fmap(Xd, P)
        x_pred, S_pred, ok = core(Xn, sq)
        F = ca.Function(f"{self.name}_predict", [x, S, p, sq], [x_pred, S_pred, ok],
                        ["x", "S", "p", "sqrtQ"], ["x_pred", "S_pred", "ok"])
        return self._finish(F)

    def _build_update(self, h: ca.Function, fname: str) -> ca.Function:
        nx, ny = self.nx, h.size1_out(0)
        nr = self.nw if self.augmented else ny
        gamma = self.weights.gamma
        _, W0c, Wi = _center_weights(self.weights, self.nv)
        rtol = self.rtol

        # 1) redraw sigma points from the prediction (Eq. 31, redraw variant)
        xs, Ss, Rs = ca.SX.sym("x", nx), ca.SX.sym("S", nx, nx), ca.SX.sym("sqrtR", nr, nr)
        X, Wn = _sigma_set(xs, ca.tril(Ss), ca.tril(Rs) if self.augmented else None, gamma)
        npts = X.shape[1]
        draw = ca.Function(f"{fname}_draw", [xs, Ss, Rs],
                           [X, Wn if Wn is not None else ca.SX(0, npts)])

        # 2) moments and gain (SX), Eqs. 33-39
        Y, yv = ca.SX.sym("Y", ny, npts), ca.SX.sym("y", ny)
        outs = _update_moments(xs, ca.tril(Ss), Y, yv, None if self.augmented else Rs,
                               W0c, Wi, gamma, rtol)
        core = ca.Function(f"{fname}_core", [xs, Ss, Y, yv, Rs], list(outs))

        # 3) assemble in MX: draw -> h.map -> moments and gain
        x, S = ca.MX.sym("x_pred", nx), ca.MX.sym("S_pred", nx, nx)
        y, p = ca.MX.sym("y", ny), ca.MX.sym("p", self.np_h)
        sr_ = ca.MX.sym("sqrtR", nr, nr)
        Xd, Wd = draw(x, S, sr_)
        hmap = h.map(npts)
        P = ca.repmat(p, 1, npts)
        Yd = hmap(Xd, Wd, P) if self.augmented else hmap(Xd, P)
        outs = core(x, S, Yd, y, sr_)
        F = ca.Function(fname, [x, S, y, p, sr_], list(outs),
                        ["x_pred", "S_pred", "y", "p", "sqrtR"],
                        ["x", "S", "ok", "innovation", "Sy"])
        return self._finish(F)
