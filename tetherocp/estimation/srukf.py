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
* Sigma points: the paper's scaled symmetric set by default; the spherical simplex and
  the cubature sets are options (:mod:`tetherocp.estimation.sigma`). Each is a
  :class:`~tetherocp.estimation.sigma.SigmaSet`: at most one central point, one common
  weight for the others (one QR), the centre a rank-1 update, downdate or nothing.
* Augmented noise (Eq. 22): points along noise directions a model does not take
  (measurement noise in predict, process noise in update) coincide with the central
  point; they are merged into the central weight instead of being evaluated.
* Shared work: all points share the model's parameters, and in the augmented filter the
  centre and the points along the noise directions share the centre's state. What the
  model computes from shared inputs alone (functions of the true anomaly; in the
  augmented predict, the first RK4 stage's dynamics at the centre) is evaluated once per
  call and passed to the per-point part: the same operations on the same values.

Structure (for C): each Function is built as an MX graph -- the model mapped over the
sigma points (a loop in C), the QR and rank-1 up/downdates as small SX kernels applied
column by column (:mod:`tetherocp.estimation.factorizations`), the fallback as a lazy
branch (a ``Function.if_else``: evaluated only when taken). With ``expand=True`` the public Function
is that graph's exact SX expansion (the VM's fastest form), carrying a form to generate C
from (:class:`tetherocp.codegen.StructuredFunction`): the graph itself for large filters,
for small ones the flat arithmetic with the lazy fallback. All forms perform the same
floating-point operations, so the VM and C agree to the last bit.
"""

from __future__ import annotations

from collections.abc import Sequence

import casadi as ca

from tetherocp.codegen.forms import StructuredFunction, expand_exactly
from tetherocp.codegen.lanes import lane_map
from tetherocp.estimation.factorizations import (
    DEFAULT_RTOL,
    chol,
    cholupdate_columns,
    kalman_gain,
)
from tetherocp.estimation.sigma import SigmaPoints, SigmaSet

__all__ = ["SquareRootUKF"]


#: Up to this many SX instructions the expanded Function is also the one generated to C:
#: a few thousand statements compile in well under a second and run faster than the
#: structured graph, whose copies and calls cost more than they save at that size (the
#: dumbbell filter: ~3,000; the flexible n = 8 filter: ~500,000).
_FLAT_CODEGEN_LIMIT = 20_000


# --------------------------------------------------------------------------- helpers
def _sigma_set(x, S, noise_factor, sset: SigmaSet):
    """Sigma points around ``[x; 0]`` with factor ``blockdiag(S, noise_factor)``.

    Returns
    -------
    X : casadi.MX, shape (nx, sset.count)
        State part, in the set's point order (for the scaled set ``[x, x + gamma S,
        x (nn times), x - gamma S, x (nn times)]``).
    N : casadi.MX or None, shape (nn, sset.count)
        Noise part (None if ``noise_factor`` is None).
    """
    nn = 0 if noise_factor is None else noise_factor.shape[0]
    center = ca.vertcat(x, ca.MX.zeros(nn, 1))
    D = S if noise_factor is None else ca.diagcat(S, noise_factor)
    pts = sset.draw(center, D)
    if noise_factor is None:
        return pts, None
    nx = S.shape[0]
    return pts[:nx, :], pts[nx:, :]


def _split_shared(fun: ca.Function, shared: Sequence[int]) -> tuple[ca.Function, ca.Function]:
    """Split an SX Function into the part that depends only on some inputs and the rest.

    Returns ``pre`` and ``body`` with ``fun(*a) == body(*a, pre(*a[shared]))``: ``pre``
    computes every subexpression of ``fun`` that depends on the inputs ``shared`` alone
    (``casadi.extract_parametric``), ``body`` the rest from them. Both perform exactly
    ``fun``'s operations (simplification stays off), so values are unchanged.

    Parameters
    ----------
    fun : casadi.Function
        An SXFunction.
    shared : sequence of int
        Indices of the inputs that are the same wherever the split Function is mapped.

    Returns
    -------
    pre : casadi.Function
        ``(*a[shared]) -> e`` (a column of the shared subexpressions, possibly empty).
    body : casadi.Function
        ``(*a, e) -> fun(*a)``.
    """
    args = fun.sx_in()
    previous = ca.GlobalOptions.getSimplificationOnTheFly()
    ca.GlobalOptions.setSimplificationOnTheFly(False)
    try:
        par = ca.vertcat(*[ca.vec(args[i]) for i in shared])
        outs, syms, vals = ca.extract_parametric(fun.call(args), par, {})
        e_sym = ca.vertcat(*syms) if syms else ca.SX(0, 1)
        e_val = ca.vertcat(*vals) if vals else ca.SX(0, 1)
        pre = ca.Function(f"{fun.name()}_shared", [args[i] for i in shared], [e_val])
        body = ca.Function(f"{fun.name()}_body", [*args, e_sym], outs,
                           [*fun.name_in(), f"shared{len(args)}"], fun.name_out())
    finally:
        ca.GlobalOptions.setSimplificationOnTheFly(previous)
    return pre, body


def _mapped(fun: ca.Function, inputs: list, shared: Sequence[int], columns):
    """``fun`` at the columns ``columns`` of the inputs, the ``shared`` inputs given once.

    Returns
    -------
    MX
        The outputs side by side, one column per entry of ``columns``: a map, which the
        generated C runs two points at a time (:func:`tetherocp.codegen.lanes.lane_map`).
    """
    columns = list(columns)
    args = []
    for i, a in enumerate(inputs):
        if i in shared or columns == list(range(a.shape[1])):
            args.append(a)
        else:
            args.append(ca.horzcat(*[a[:, j] for j in columns]))
    n = len(columns)
    return lane_map(fun, n, shared)(*args)


class _LazyGraph:
    """An MX graph whose fallback branches are evaluated only when taken.

    :meth:`lazy` stands for ``main if ok else fallback(*args)``: it returns placeholder
    symbols and records the branch. :meth:`finish` turns the graph into a Function in
    which each branch is a ``casadi.Function.if_else`` (a Switch): generated C and the MX
    virtual machine run only the branch selected, so the O(nx^3) refactorisation costs
    nothing on the normal path (an expanded SX Function evaluates both and selects).
    """

    def __init__(self) -> None:
        self._lazies: list = []

    def lazy(self, name: str, ok, main: list, args: list, fallback) -> list:
        """Placeholders for ``main if ok else fallback(*args)`` (dense, shaped like main)."""
        main = [ca.densify(m) for m in main]
        args = [ca.densify(a) for a in args]
        ms = [ca.MX.sym(f"main{i}", m.sparsity()) for i, m in enumerate(main)]
        as_ = [ca.MX.sym(f"arg{i}", a.sparsity()) for i, a in enumerate(args)]
        fb = [ca.densify(o) for o in fallback(*as_)]
        keep = ca.Function(f"{name}_keep", ms + as_, ms)
        refactor = ca.Function(f"{name}_fallback", ms + as_, fb)
        holders = [ca.MX.sym(f"{name}_out{i}", m.sparsity()) for i, m in enumerate(main)]
        self._lazies.append((name, [ok, *main, *args], keep, refactor, holders))
        return holders

    def finish(self, fname: str, inputs: list, outputs: list, names_in: list,
               names_out: list, pieces: bool = False) -> ca.Function:
        """The Function ``inputs -> outputs``.

        Every output must be a placeholder of :meth:`lazy` or free of them.

        Parameters
        ----------
        pieces : bool, default False
            Expand the part before the branches and each branch to SX, keeping only the
            Switches in MX (for small filters: flat C with a lazy fallback). Otherwise the
            structured MX graph is kept as built.
        """
        feeds = [e for lz in self._lazies for e in lz[1]]
        holders = [h for lz in self._lazies for h in lz[4]]

        def holder_index(o):
            for i, h in enumerate(holders):
                if ca.is_equal(o, h):
                    return i
            return None

        where = [holder_index(o) for o in outputs]
        plain = [o for o, w in zip(outputs, where, strict=True) if w is None]
        main = ca.Function(f"{fname}_main", inputs, feeds + plain)
        branches = [(lz[0], lz[2], lz[3], len(lz[1])) for lz in self._lazies]
        if pieces:
            # merging common subexpressions shares, e.g., the field's sin/cos of nu among
            # the sigma points (the same values: simplification stays off)
            main = expand_exactly(main, cse=True)
        syms = [ca.MX.sym(n, i.sparsity()) for n, i in zip(names_in, inputs, strict=True)]
        vals = main.call(syms)
        chosen, pos = [], 0
        for name, keep, refactor, n in branches:
            if pieces:
                keep, refactor = expand_exactly(keep), expand_exactly(refactor, cse=True)
            chosen += ca.Function.if_else(name, keep, refactor).call(vals[pos:pos + n])
            pos += n
        rest = iter(vals[pos:])
        final = [chosen[w] if w is not None else next(rest) for w in where]
        return ca.Function(fname, syms, final, names_in, names_out)


def _predict_moments(graph: _LazyGraph, Xp, sqrtQ, sset: SigmaSet, rtol: float, name: str):
    """Predicted mean and factor from propagated points (Eqs. 26, 28, 29 + fallback).

    Parameters
    ----------
    graph : _LazyGraph
        Receives the fallback branch.
    Xp : MX, shape (nx, N)
        Propagated sigma points, in the set's order.
    sqrtQ : MX or None
        Additive process-noise root (None in the augmented filter).
    sset : SigmaSet
        The points' set (central weights merged).
    rtol : float
        Positive-definiteness margin.
    name : str
        Prefix of the fallback Functions.

    Returns
    -------
    x_pred : MX (nx, 1); S_pred : MX (nx, nx); ok : MX scalar
    """
    xm, dX = sset.mean(Xp)
    S_sr, ok_sr, S_qr = sset.sqrt_cov(dX, sqrtQ, rtol)
    S_sr = ca.densify(S_sr)
    W0c = sset.W0_cov
    if W0c >= 0:
        return xm, S_sr, ok_sr  # an update cannot fail

    def fallback(S_qr, d0):
        # (1): the same covariance formed explicitly,
        # S_qr S_qr^T = sum_{i>0} Wc_i dX_i dX_i^T + Q, plus the negative centre term
        S1, ok1 = chol(S_qr @ S_qr.T + W0c * (d0 @ d0.T), rtol)
        # (2): drop the negative centre term, conservative and PSD
        return [ca.if_else(ok1, S1, S_qr)]

    (S_pred,) = graph.lazy(f"{name}_refactor", ok_sr, [S_sr], [S_qr, dX[:, 0]], fallback)
    return xm, S_pred, ok_sr


def _update_moments(graph: _LazyGraph, x, S, Y, y, sqrtR, sset: SigmaSet, rtol: float,
                    name: str):
    """Measurement update from the redrawn points (Eqs. 33-39 + fallback).

    Parameters
    ----------
    graph : _LazyGraph
        Receives the fallback branch.
    x : MX, shape (nx, 1)
        Predicted mean (centre of the redrawn points).
    S : MX, shape (nx, nx)
        Lower-triangular predicted factor the points were drawn from.
    Y : MX, shape (ny, N)
        Measurement sigma points, in the set's order.
    y : MX, shape (ny, 1)
        Measurement.
    sqrtR : MX or None
        Additive measurement-noise root (None in the augmented filter).
    sset : SigmaSet
        The points' set (central weights merged).
    rtol : float
        Positive-definiteness margin.
    name : str
        Prefix of the fallback Functions.

    Returns
    -------
    x_new, S_new, ok, innovation, Sy : MX
    """
    W0c = sset.W0_cov
    yhat, dY = sset.mean(Y)
    nu = y - yhat
    Sy_sr, oky, Sy_qr = sset.sqrt_cov(dY, sqrtR, rtol)
    Sy_sr, Sy_qr = ca.densify(Sy_sr), ca.densify(Sy_qr)
    Pxy = sset.cross(S, dY)  # Eq. 36 with the redrawn points

    K, Z = kalman_gain(Pxy, Sy_sr)
    S_sr, okd = cholupdate_columns(S, Z.T, -1.0, rtol)  # Eq. 39, U = K Sy = Z^T
    ok_sr = ca.logic_and(oky, okd)
    main = [x + K @ nu, S_sr, Sy_sr]

    def fallback(S, Pxy, Sy_sr, Sy_qr, e0, x, nu):
        # (1): Py formed explicitly, P = P_pred - K Py K^T, refactored
        Ppred = S @ S.T
        if W0c < 0:
            Sy1, okA = chol(Sy_qr @ Sy_qr.T + W0c * (e0 @ e0.T), rtol)
        else:
            Sy1, okA = Sy_sr, 1
        K1, Z1 = kalman_gain(Pxy, Sy1)
        S1, okB = chol(Ppred - Z1.T @ Z1, rtol)
        fb = (x + K1 @ nu, S1, Sy1)
        if W0c < 0:
            # (2): negative centre weight dropped from Py; then [P, Pxy; Pxy^T, Py] is a
            # positive-weight sum plus R, so the Schur complement P - Pxy Py^-1 Pxy^T is
            # PSD by construction
            K2, Z2 = kalman_gain(Pxy, Sy_qr)
            S2, _ = chol(Ppred - Z2.T @ Z2, rtol)
            fb = _select(ca.logic_and(okA, okB), fb, (x + K2 @ nu, S2, Sy_qr))
        return list(fb)

    x_out, S_out, Sy_out = graph.lazy(f"{name}_refactor", ok_sr, main,
                                      [S, Pxy, Sy_sr, Sy_qr, dY[:, 0], x, nu], fallback)
    return x_out, S_out, ok_sr, nu, Sy_out


def _select(cond, a, b):
    """Elementwise ``if_else`` for a tuple of equally shaped expressions."""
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
    sigma : SigmaPoints, SimplexSigmaPoints or CubatureSigmaPoints, optional
        Sigma-point scheme (default ``SigmaPoints()``: the scaled set of 2L + 1 points,
        alpha 0.5, beta 2, kappa 3 - L); any object whose ``sigma_set(L, n)`` returns a
        :class:`~tetherocp.estimation.sigma.SigmaSet` works.
    augmented : bool, default False
        Use the augmented state of Eq. 22, L = nx + nv + nw (weights and spread are those
        of L in both predict and update); otherwise L = nx and the noise is additive.
    name : str, default "ukf"
        Prefix of the Function names (``<name>_predict``, ``<name>_update``, ...).
    expand : bool, default True
        Expand the Functions to SX (fastest in the VM, one flat instruction list; C is
        still generated from the structured graph, see the module notes). False keeps the
        MX graph (lazy fallback in the VM too), and is needed if ``f`` or ``h`` contain
        MX-only operations (e.g. an integrator); the kernels are SX either way.
    rtol : float, default 1e-12
        Positive-definiteness margin of downdates and Cholesky pivots (see
        :data:`tetherocp.estimation.factorizations.DEFAULT_RTOL`). Raising it (e.g. to 0.5)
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
    weights : SigmaSet
        The set of dimension ``L`` along all ``L`` coordinates (its weights, spread and
        point count; predict and update merge the points along the noise they do not
        take).

    Notes
    -----
    * ``S``, ``sqrtQ`` and ``sqrtR`` are LOWER-triangular square roots (P = S S^T);
      only their lower triangles are read. ``ok`` is 1.0, or 0.0 when the fallback of
      the module docstring was taken.
    * The update redraws its sigma points from ``(x_pred, S_pred)`` (see module notes).
    * The filter does not wrap angles: residuals are plain differences; compare angle
      states in Cartesian coordinates.
    * Cost: the O(nx^3) fallback runs only when taken in the MX graph and in C; the
      expanded (SX) Functions evaluate it every call (SX has no lazy branch).
    """

    def __init__(
        self,
        f: ca.Function,
        h: ca.Function,
        sigma=None,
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
        self.weights = self.sigma.sigma_set(self.L)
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

    def _finish(self, build, fname: str, names_in: list, names_out: list) -> ca.Function:
        """The public Function, and the form C is generated from.

        ``build(cse)`` returns ``(graph, inputs, outputs)`` of the MX graph, with the model
        rebuilt with common-subexpression elimination if ``cse``. ``expand=False``: the
        structured MX graph (lazy fallback, small kernels in loops). ``expand=True``: an
        SX expansion, one flat instruction list, the fastest in CasADi's virtual machine;
        as C, though, the flexible filters' expansion is hundreds of thousands of
        statements in one function, which compilers take minutes over. So the expansion
        carries an equivalent form to generate C from
        (:class:`~tetherocp.codegen.StructuredFunction`): for small filters the flat
        arithmetic with the fallback kept lazy, for large ones the structured graph. All
        forms perform the same operations, so they agree to the last bit.
        """
        graph, inputs, outputs = build(False)
        F = graph.finish(fname, inputs, outputs, names_in, names_out)
        if not self.expand:
            return F
        # the VM's expansion uses the CSE'd model (an RK4 step of the flexible n = 8
        # model: 4525 -> 4043 instructions): merged nodes compute identical values; in C
        # the merging lengthens live ranges and costs more than it saves
        vgraph, vin, vout = build(True)
        vF = vgraph.finish(fname, vin, vout, names_in, names_out)
        flat = expand_exactly(vF)
        if flat.n_instructions() <= _FLAT_CODEGEN_LIMIT:
            flat = expand_exactly(vF, cse=True)  # cheap at this size, shares work between points
            F = graph.finish(fname, inputs, outputs, names_in, names_out, pieces=True)
        return StructuredFunction(flat, F)

    def _at_points(self, fun: ca.Function, X, N, p, cse: bool, sset: SigmaSet):
        """``fun`` at every sigma point (Eqs. 25, 32), shared work done once.

        The points share the parameters ``p``; in the augmented filter the centre and the
        points along the noise directions also share the state (the centre's). What
        depends only on shared inputs (the field's and the current law's functions of
        nu; in the augmented predict the first RK4 stage at the centre) is evaluated once
        and passed to the per-point part (:func:`_split_shared`): the same operations on
        the same values, so the same bits as evaluating ``fun`` at every point.

        Parameters
        ----------
        fun : casadi.Function
            ``fun(x, p)`` or, with noise ``N``, ``fun(x, n, p)``.
        X : MX, shape (nx, npts)
            State part of the points, ordered as :func:`_sigma_set` returns them.
        N : MX or None, shape (nn, npts)
            Noise part (None for additive noise).
        p : MX, shape (np, 1)
            Parameters.
        cse : bool
            Merge common subexpressions of ``fun`` first (simplification off: same values).
        sset : SigmaSet
            The points' set (which of them keep the centre's state).

        Returns
        -------
        MX, shape (ny, npts)
            ``fun`` at each point, in the points' order (a loop over the points in C).
        """
        if self.expand and not fun.is_a("SXFunction"):
            fun = expand_exactly(fun)
        if cse and fun.is_a("SXFunction"):
            fun = expand_exactly(fun, cse=True)
        npts = X.shape[1]
        inputs = [X, p] if N is None else [X, N, p]
        if not fun.is_a("SXFunction"):  # an MX model (expand=False): no splitting
            return _mapped(fun, inputs, [len(inputs) - 1], range(npts))
        ip = len(inputs) - 1
        pre, body = _split_shared(fun, [ip])
        inputs.append(pre(p))
        shared = [ip, ip + 1]
        nn = 0 if N is None else N.shape[0]
        if nn == 0:
            return _mapped(body, inputs, shared, range(npts))
        # the centre and the points along the noise directions alone share the centre's
        # state
        centred = sset.state_free(X.shape[0])
        state = [i for i in range(npts) if i not in centred]
        pre_c, body_c = _split_shared(body, [0, *shared])
        x0 = X[:, centred[0]]
        Yc = _mapped(body_c, [x0, N, p, inputs[-1], pre_c(x0, p, inputs[-1])],
                     [0, *shared, ip + 2], centred)
        Ys = _mapped(body, inputs, shared, state)
        # back to the points' order, a block for each run of points from one part
        blocks, i = [], 0
        while i < npts:
            part, index = (Yc, centred) if i in centred else (Ys, state)
            j = i
            while j + 1 < npts and (j + 1 in centred) == (i in centred):
                j += 1
            start = index.index(i)
            blocks.append(part[:, start:start + j - i + 1])
            i = j + 1
        return ca.horzcat(*blocks)

    def _build_predict(self) -> ca.Function:
        nx, nq = self.nx, (self.nv if self.augmented else self.nx)
        # the measurement noise is the last of the augmented coordinates (predict: [x; v])
        sset = self.sigma.sigma_set(self.L, self.L - self.nw)

        def build(cse: bool):
            x, S = ca.MX.sym("x", nx), ca.MX.sym("S", nx, nx)
            p, sq = ca.MX.sym("p", self.np_f), ca.MX.sym("sqrtQ", nq, nq)
            # 1) sigma points: state part and, if augmented, process-noise part (Eqs. 22-24)
            X, V = _sigma_set(x, ca.tril(S), ca.tril(sq) if self.augmented else None, sset)
            # 2) the process model at every point (Eq. 25)
            Xn = self._at_points(self.f, X, V, p, cse, sset)
            # 3) moments of the propagated points (Eqs. 26, 28, 29)
            graph = _LazyGraph()
            outs = _predict_moments(graph, Xn, None if self.augmented else sq, sset,
                                    self.rtol, f"{self.name}_predict")
            return graph, [x, S, p, sq], list(outs)

        return self._finish(build, f"{self.name}_predict", ["x", "S", "p", "sqrtQ"],
                            ["x_pred", "S_pred", "ok"])

    def _build_update(self, h: ca.Function, fname: str) -> ca.Function:
        nx, ny = self.nx, h.size1_out(0)
        nr = self.nw if self.augmented else ny
        # the process noise is ordered last (update: [x; w])
        sset = self.sigma.sigma_set(self.L, self.L - self.nv)

        def build(cse: bool):
            x, S = ca.MX.sym("x_pred", nx), ca.MX.sym("S_pred", nx, nx)
            y, p = ca.MX.sym("y", ny), ca.MX.sym("p", self.np_h)
            sr = ca.MX.sym("sqrtR", nr, nr)
            # 1) redraw sigma points from the prediction (Eq. 31, redraw variant)
            Sl = ca.tril(S)
            X, Wn = _sigma_set(x, Sl, ca.tril(sr) if self.augmented else None, sset)
            # 2) the measurement model at every point (Eq. 32)
            Y = self._at_points(h, X, Wn, p, cse, sset)
            # 3) moments, gain and factor update (Eqs. 33-39)
            graph = _LazyGraph()
            outs = _update_moments(graph, x, Sl, Y, y, None if self.augmented else sr, sset,
                                   self.rtol, fname)
            return graph, [x, S, y, p, sr], list(outs)

        return self._finish(build, fname, ["x_pred", "S_pred", "y", "p", "sqrtR"],
                            ["x", "S", "ok", "innovation", "Sy"])
