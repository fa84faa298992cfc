"""Legendre–Gauss–Lobatto collocation of forced periodic orbits, and their monodromy.

Transcription
-------------
The system ``x' = f(x, nu, p)`` (``' = d/dnu``) is forced with a fixed period ``T`` in the
independent variable ``nu`` (for the tethers, the true anomaly and ``T = 2 pi``). On the LGL
nodes ``tau_0 = -1 < ... < tau_N = 1`` with ``nu = (T/2)(tau + 1)`` and differentiation
matrix ``D``, the collocation conditions are::

    sum_j D[k, j] X_j = (T/2) f(X_k, nu_k, p)        (rows of node k)
    X_0 = X_N                                         (periodicity)

Periodicity is imposed by identifying ``X_0`` with ``X_N`` (eliminating ``X_0``), which is
the same as the explicit constraint but saves ``nx`` unknowns. The ``N + 1`` nodes then
carry ``N * nx`` unknowns and ``(N + 1) * nx`` collocation rows: one node's rows must go.

**The rows of node 0 (``tau = -1``, ``nu = 0``) are dropped.** Reasons:

* With ``X_0 = X_N`` and ``f`` being ``T``-periodic in ``nu``, the rows of nodes ``0`` and
  ``N`` constrain the same state with the same forcing; for the exact solution they are
  the same statement ``x'(0) = x'(T)``, so one of the two endpoint row blocks is redundant
  (dropping an interior node would instead lose information at that node).
* Dropping node 0 (rather than node ``N``) makes the orbit equations and the
  initial-value transcription on the same nodes (``Phi' = A(nu) Phi`` collocated at
  nodes ``1..N`` with ``Phi_0 = I`` given: the ``"global"`` monodromy below) the *same*
  discretisation. Then the linearisation of the periodic collocation system is singular
  exactly when that monodromy has a multiplier 1, and Newton on the orbit is
  shooting-consistent. (The monodromy that is *reported* is computed on a finer,
  segmented grid along the same orbit polynomial; see "Monodromy".)

The node-0 residual is still computed after a solve as a diagnostic
(:attr:`CollocationResult.node0_defect`): it is not imposed, so it measures the
discretisation error and falls spectrally with ``N``.

The problem is forced (non-autonomous) with a fixed period: there is no phase condition.

Numerics
--------
Unknowns are ordered node-major, ``z[(k - 1) nx + i] = X_k[i]`` for ``k = 1..N``. The
Jacobian of the collocation residual is ``kron(D_eff, I_nx) - (T/2) blockdiag(A_k)`` with
``A_k = df/dx(X_k, nu_k, p)``: the dense ``D`` couples all nodes of one state, ``A_k``
couples the states at one node. CasADi's AD would recover this Jacobian only through
``~N nx`` directional derivatives (no two columns can share a colour), so the Jacobian is
*assembled* from that formula instead: ``A_k`` comes from the per-node Jacobian Function
mapped over the nodes (``Function.map``, one copy of the expression graph), the
``kron(D, I)`` part is a constant.

Two back ends solve the square system:

``"ipopt"``
    IPOPT with exact derivatives (CasADi ``nlpsol``): zero objective, the collocation
    equations as equality constraints. The residual Function carries the assembled
    Jacobian via CasADi's ``custom_jacobian`` option; the Lagrangian Hessian (block
    diagonal, second derivatives of ``f`` only) comes from CasADi's AD of that Jacobian.
    A zero objective is the right choice for a square system: the feasible set is
    isolated points, the multipliers stay at 0, so IPOPT performs a Newton iteration on
    the constraints with its filter line search and the KKT matrix has the correct
    inertia without regularisation. A regulariser would add nothing but nonzero
    multipliers (and hence Hessian work). Gradient-based NLP scaling is switched off so
    that ``tol`` means the max-norm collocation residual, as for the Newton back end.
``"newton"``
    A damped Newton iteration (Armijo backtracking on ``||r||_2``) on the same residual
    with the same assembled Jacobian. The Newton systems are solved either by dense
    LAPACK LU (``scipy.linalg.lu_factor``; ``O((N nx)^3)``: about 1 s per step for
    ``N nx = 4800``) or by right-preconditioned GMRES whose preconditioner is the exact
    inverse of the Jacobian with every ``A_k`` replaced by their node average ``A_bar``:
    ``kron(D, I) - (T/2) kron(I, A_bar)`` is a Kronecker sum, inverted by one Sylvester
    solve on precomputed Schur forms (``O(nx N (nx + N))``). The remainder
    ``(T/2) blockdiag(A_k - A_bar)`` is a compact (smoothing) perturbation after
    preconditioning, so GMRES needs few iterations (observed 2–10 per Newton step)
    independent of ``N``. If GMRES does not converge the step falls back to LU.
    Option ``linear_solver``: ``"auto"`` (LU for ``N nx <= 500``, else GMRES),
    ``"dense"``, ``"gmres"``.

Monodromy
---------
:meth:`PeriodicCollocation.monodromy` collocates the variational equation
``Phi' = A(x(nu), nu) Phi``, ``Phi(0) = I``, along the orbit's polynomial ``x(nu)`` (the
barycentric interpolant of the nodal states). Two discretisations:

``"segmented"`` (default)
    ``[0, T]`` is split into ``K`` equal sub-intervals; on each, ``Phi`` is collocated
    on its own LGL nodes of degree ``m`` (:data:`SEGMENT_DEGREE`) in the Lobatto IIIA
    form (a polynomial of degree ``m + 1`` satisfying the equation at *all* ``m + 1``
    nodes, node 0 included, with the initial value given), and the sub-interval
    transition matrices are multiplied. Each sub-problem is a dense ``m nx`` solve.
    ``K`` comes from the resolution requirement (below), and the result is checked
    against the same computation on ``K / 2`` sub-intervals (Richardson estimate of the
    error; ``K`` is doubled until it meets ``tol``).
``"global"``
    The orbit's own nodes with node 0's rows dropped (the same rows as the orbit
    equations): one linear solve of size ``N nx`` with ``nx`` right-hand sides on the
    Newton Jacobian's blocks (dense LU or GMRES). Its determinant is tied to the Newton
    matrix's (test
    ``test_dropping_node0_rows_makes_newton_and_monodromy_consistent``), but it is *not* a reliable
    monodromy when the model has modes that the orbit's grid does not resolve.

Why the global scheme fails, and why the segmented one does not. Applied to
``y' = lambda y`` the global scheme returns ``R_N(z) y(0)`` with ``z = (T/2) lambda``
and ``R_N(z) = -e_N^T (D_ivp - z I)^{-1} D[1:, 0]``, ``D_ivp = D[1:, 1:]``: a rational
function whose poles are the eigenvalues of ``D_ivp``. These all have positive real
part, but those with ``|Im| > ~0.76 N`` lie within ``1e-3 .. 1e-1`` of the imaginary
axis (``N = 150``: 0.07 at ``|Im| = 61 pi``). An oscillatory mode ``lambda = i w``
that the grid does not resolve (``w pi / N > ~0.76``, i.e. ``w > 36`` at ``N = 150``)
therefore gets an amplification ``|R_N(i w pi)|`` that swings between about 0.02 and
30 as ``w`` or ``N`` changes, instead of the exact 1 (the scheme is collocation at
``N`` points without the left end point: order ``N`` only, not symmetric, not
A-stable on the imaginary axis). The flexible tether's lateral modes reach
``|Im eig A| = 65`` (8 segments, Fig. 9 case) and 125 (case 4): at ``N = 150`` most of
them are under-resolved, and spurious multipliers of modulus up to 3.8 appear at some
``N`` (145 .. 160) and not at others, where the fast multipliers are merely wrong with
modulus below the true maximum. Resolving them globally (scalar oracle accurate to
1e-8 up to ``w_max``) would need ``N >= 250`` (Fig. 9) or ``N >= 460`` (case 4) and a
dense ``(N nx)^3`` solve.

The Lobatto IIIA collocation on ``m + 1`` LGL nodes has order ``2m`` and the
diagonal Pade approximant ``R_{m,m}`` as its stability function: ``|R(i y)| = 1``
exactly, so no spurious growth is possible for any ``w``, and the error per
sub-interval is ``c_m z^(2m+1)``, ``c_m = (m!)^2 / ((2m)! (2m+1)!)``, with
``z = rho T / K`` and ``rho`` the largest ``|eig A|`` at the orbit's nodes. ``K`` is
the smallest even number with ``K c_m z^(2m+1) <= tol``; the observed errors of the
flexible orbits follow this model within a factor of a few (pessimistic). On the
dumbbell, whose ``A`` varies by O(1) along the orbit, the model is optimistic and the
check refines ``K`` (cheap there). ``m = 10`` (:data:`SEGMENT_DEGREE`): the work is
flat within ~25 % over ``m = 8 .. 16``; larger ``m`` needs fewer Jacobian evaluations,
smaller ``m`` makes the K/2 check closer to the result (``check_difference`` is the
K/2 result's error, about ``4^m`` times that of the K result). For second-order
systems ``x = [q; q']`` (``A = [[0, I], [G, H]]``, detected from the symbolic
Jacobian's constant top half) the ``q`` stages are eliminated exactly
(``q_i = q_0 + h sum_j Q_ij v_j``), which halves the size of each dense solve (8x
fewer flops) and gives the same solution to round-off.

Measured on the Fig. 9 orbit (8 segments, 32 states, ``rho = 64.6``, N = 150):
``K = 124`` sub-intervals (1241 Jacobian evaluations, 620 more for the check), 0.33 s
including the K/2 check (estimated error 2e-13; the global scheme took 3–6 s). The
matrix agrees with DOP853 at 1e-13 to 7e-12 relative (multipliers 9e-12) and with the
default 1e-12 integration to 7e-11 (multipliers 1e-10), at every ``N`` from 80 to 200
(the global scheme's max ``|mu|``: 1.47 at ``N = 150``, 3.8 at ``N = 160``).
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
import scipy.linalg as sla
import scipy.sparse as sps

from tetherocp.codegen.kernel import Kernel
from tetherocp.collocation.lgl import barycentric_interpolate, interpolation_matrix, lgl

__all__ = ["CollocationResult", "PeriodicCollocation", "lobatto_integration_matrix"]

#: IPOPT options used unless overridden (see the module docstring for the reasons).
IPOPT_DEFAULTS: dict = {
    "print_level": 0,
    "sb": "yes",
    "tol": 1e-10,
    "constr_viol_tol": 1e-10,
    "max_iter": 100,
    # tol is meant as the unscaled max-norm residual, the same as in the Newton back end.
    "nlp_scaling_method": "none",
    # Zero objective: the least-squares multiplier estimate is 0 anyway, skip its KKT solve.
    "constr_mult_init_max": 0.0,
    # METIS ordering was the fastest MUMPS ordering on these KKT matrices (measured).
    "mumps_pivot_order": 5,
}

#: Newton options and their defaults.
NEWTON_DEFAULTS: dict = {
    "tol": 1e-10,  # max-norm collocation residual at which the iteration stops
    "max_iter": 100,  # Newton steps (Jacobian factorisations)
    # A full step this small relative to max|x| means round-off is reached: accept if the
    # residual is below acceptable_tol (the analogue of IPOPT's acceptable level).
    "step_tol": 1e-14,
    "acceptable_tol": 1e-7,
    "armijo": 1e-4,  # sufficient-decrease constant of the backtracking line search
    "min_step": 2.0**-20,  # smallest line-search step before giving up
    # "dense" (LAPACK LU of the N nx square Jacobian), "gmres" (Kronecker-sum
    # preconditioned GMRES, LU fallback) or "auto" (dense up to N nx = 500).
    "linear_solver": "auto",
    "verbose": False,
}

#: Largest N nx for which "auto" uses a dense LU (measured crossover, see the report).
DENSE_MAX = 500

#: LGL degree m of the sub-intervals of the segmented monodromy (Lobatto IIIA, order 2m).
SEGMENT_DEGREE = 10

#: Most sub-intervals the segmented monodromy uses (a model this stiff should be
#: integrated instead; with 32 states this is ~10 s).
MAX_SEGMENTS = 8192

#: Default relative accuracy target of the segmented monodromy (max-norm, relative to
#: max |Phi|): far below what the multipliers are compared at, far above round-off.
MONODROMY_TOL = 1e-12

#: Matrix entries per block of the batched dense solves (~32 MB).
_SOLVE_BLOCK = 4_000_000

#: Points per call of the mapped Jacobian Function in the segmented monodromy.
_A_CHUNK = 128


def _pade_error_constant(m: int) -> float:
    """``(m!)^2 / ((2m)! (2m + 1)!)``: leading error constant of ``R_{m,m}(z) - e^z``."""
    return math.exp(2.0 * math.lgamma(m + 1) - math.lgamma(2 * m + 1) - math.lgamma(2 * m + 2))


def lobatto_integration_matrix(m: int) -> tuple[np.ndarray, np.ndarray]:
    """LGL nodes of degree ``m`` and the Lobatto IIIA integration matrix on them.

    Parameters
    ----------
    m : int
        Degree; ``m + 1`` nodes.

    Returns
    -------
    tau : numpy.ndarray, shape (m + 1,)
        LGL nodes on ``[-1, 1]``.
    q : numpy.ndarray, shape (m + 1, m + 1)
        ``q[k, j] = int_{-1}^{tau_k} l_j(s) ds`` with ``l_j`` the Lagrange polynomials of
        the nodes (row 0 is zero), computed with an ``m + 1``-point Gauss–Legendre rule on
        each ``[-1, tau_k]`` (exact: the integrands have degree ``m``).
    """
    grid = lgl(m)
    xg, wg = np.polynomial.legendre.leggauss(m + 1)
    q = np.zeros((m + 1, m + 1))
    for k in range(1, m + 1):
        half = 0.5 * (grid.tau[k] + 1.0)
        pts = half * (xg + 1.0) - 1.0
        q[k] = (half * wg) @ interpolation_matrix(grid.tau, pts, grid.bary)
    return grid.tau, q


def _gmres(matvec, psolve, b, tol, maxiter=80, restarts=2):
    """Right-preconditioned GMRES for several right-hand sides at once.

    The columns are independent systems run in lock-step so that every operation is
    one BLAS call over all columns (the monodromy needs ``nx`` of them).

    Parameters
    ----------
    matvec : callable
        ``(n, nb) -> (n, nb)``, the operator.
    psolve : callable
        ``(n, nb) -> (n, nb)``, a fixed approximate inverse (right preconditioner).
    b : numpy.ndarray, shape (n, nb)
        Right-hand sides.
    tol : numpy.ndarray, shape (nb,)
        Absolute 2-norm residual tolerance per column.
    maxiter : int
        Krylov dimension per cycle.
    restarts : int
        Restarts after the first cycle.

    Returns
    -------
    x : numpy.ndarray, shape (n, nb)
    converged : bool
        Whether every column met its tolerance (by the Arnoldi residual estimate,
        confirmed by a true residual at the start of the next cycle).
    iterations : int
        Total Krylov iterations.
    """
    n, nb = b.shape
    x = np.zeros((n, nb))
    total = 0
    tiny = np.finfo(float).tiny
    for cycle in range(restarts + 1):
        r = b - matvec(x) if cycle else b.copy()
        beta = np.linalg.norm(r, axis=0)
        if np.all(beta <= tol):
            return x, True, total
        basis = np.empty((maxiter + 1, n, nb))
        hess = np.zeros((maxiter + 1, maxiter, nb))
        cs = np.zeros((maxiter, nb))
        sn = np.zeros((maxiter, nb))
        g = np.zeros((maxiter + 1, nb))
        g[0] = beta
        basis[0] = r / np.where(beta > tiny, beta, 1.0)
        # Krylov dimension at which each column converged: its solution uses only that
        # many vectors, so iterating on in lock-step for the other columns (possibly into
        # a breakdown with a tiny subdiagonal) cannot pollute it.
        done_at = np.where(beta <= tol, 0, -1)
        k = 0
        for j in range(maxiter):
            w = matvec(psolve(basis[j]))
            # Classical Gram-Schmidt twice (CGS2): as stable as modified GS, but BLAS-2.
            for _ in range(2):
                h = np.einsum("inb,nb->ib", basis[: j + 1], w)
                w -= np.einsum("inb,ib->nb", basis[: j + 1], h)
                hess[: j + 1, j] += h
            hn = np.linalg.norm(w, axis=0)
            hess[j + 1, j] = hn
            basis[j + 1] = w / np.where(hn > tiny, hn, 1.0)
            for i in range(j):  # previous Givens rotations
                t = cs[i] * hess[i, j] + sn[i] * hess[i + 1, j]
                hess[i + 1, j] = -sn[i] * hess[i, j] + cs[i] * hess[i + 1, j]
                hess[i, j] = t
            den = np.hypot(hess[j, j], hess[j + 1, j])
            den = np.where(den > tiny, den, 1.0)
            cs[j] = hess[j, j] / den
            sn[j] = hess[j + 1, j] / den
            hess[j, j] = cs[j] * hess[j, j] + sn[j] * hess[j + 1, j]
            hess[j + 1, j] = 0.0
            g[j + 1] = -sn[j] * g[j]
            g[j] = cs[j] * g[j]
            k = j + 1
            total += 1
            done_at[(done_at < 0) & (np.abs(g[j + 1]) <= tol)] = k
            if np.all(done_at >= 0):
                break
        u = np.zeros((n, nb))
        for c in range(nb):
            kc = done_at[c] if done_at[c] >= 0 else k
            if kc > 0:
                y = sla.solve_triangular(hess[:kc, :kc, c], g[:kc, c], check_finite=False)
                u[:, c] = basis[:kc, :, c].T @ y
        x += psolve(u)
    r = b - matvec(x)
    return x, bool(np.all(np.linalg.norm(r, axis=0) <= tol)), total


class _KronSumPreconditioner:
    """Exact inverse of ``kron(dmat, I) - kron(I, hA)`` (node-major), a Sylvester solve.

    With ``Z`` the ``nx x N`` matrix of a node-major vector, the operator is
    ``Z -> Z dmat^T - hA Z``. The real Schur form of ``dmat^T`` is computed once; that of
    the ``nx x nx`` matrix ``hA`` per update; each application is then a triangular
    Sylvester solve (LAPACK ``dtrsyl``), ``O(nx N (nx + N))`` flops. Used with ``hA`` the
    node average of ``(T/2) A_k``: the rest of the Jacobian is then a compact
    (smoothing) perturbation, and GMRES converges in a number of iterations that does
    not grow with ``N``.
    """

    def __init__(self, dmat: np.ndarray, nx: int):
        self.n = dmat.shape[0]
        self.nx = nx
        self.t, self.u = sla.schur(dmat.T, output="real")
        self.s = self.q = None

    def update(self, ha: np.ndarray):
        self.s, self.q = sla.schur(ha, output="real")

    def __call__(self, b: np.ndarray) -> np.ndarray:
        nb = b.shape[1]
        rmat = b.T.reshape(nb, self.n, self.nx).transpose(0, 2, 1)  # (nb, nx, N)
        c = -(self.q.T @ rmat @ self.u)
        out = np.empty_like(c)
        for i in range(nb):
            y, scale, _ = sla.lapack.dtrsyl(self.s, self.t, c[i], isgn=-1)
            out[i] = y / scale
        z = self.q @ out @ self.u.T  # (nb, nx, N)
        return z.transpose(0, 2, 1).reshape(nb, -1).T


@dataclass
class CollocationResult:
    """Outcome of :meth:`PeriodicCollocation.solve`.

    Attributes
    ----------
    x : numpy.ndarray, shape (N + 1, nx)
        State at the LGL nodes; ``x[0] == x[N]`` (periodicity).
    nu : numpy.ndarray, shape (N + 1,)
        Independent variable at the nodes, ``(T/2)(tau + 1)`` (rad for the tethers).
    tau : numpy.ndarray, shape (N + 1,)
        LGL nodes on ``[-1, 1]``.
    p : numpy.ndarray, shape (n_param,)
        Parameters the orbit was solved for.
    status : str
        Solver status (IPOPT's return status, or the Newton back end's analogue:
        ``Solve_Succeeded``, ``Solved_To_Acceptable_Level``,
        ``Maximum_Iterations_Exceeded``, ``Line_Search_Failed``, ``Singular_Jacobian``,
        ``Invalid_Number_Detected``, ``Invalid_Guess``).
    success : bool
        Whether the solver reports convergence.
    iterations : int
        Solver iterations (Newton steps / IPOPT iterations).
    solve_seconds : float
        Wall time of the whole :meth:`~PeriodicCollocation.solve` call, s.
    max_residual : float
        Max-norm of the imposed collocation residual ``D X - (T/2) f`` (nodes ``1..N``).
    node0_defect : float
        Max-norm of the (not imposed) collocation residual at node 0: a
        discretisation-error indicator, falls spectrally with ``N``.
    solver : str
        ``"ipopt"`` or ``"newton"``.
    period : float
        Forcing period ``T`` in ``nu``.
    stats : dict
        Linear-algebra counters of the Newton back end (``gmres_iterations``,
        ``dense_factorizations``, ``gmres_fallbacks``); empty for IPOPT.
    """

    x: np.ndarray
    nu: np.ndarray
    tau: np.ndarray
    p: np.ndarray
    status: str
    success: bool
    iterations: int
    solve_seconds: float
    max_residual: float
    node0_defect: float
    solver: str
    period: float = 2.0 * np.pi
    stats: dict = field(default_factory=dict)

    def interpolate(self, nu_eval: np.ndarray) -> np.ndarray:
        """Evaluate the collocation polynomial at arbitrary ``nu``.

        Parameters
        ----------
        nu_eval : numpy.ndarray, shape (K,)
            Points in ``[0, period]``; other values are wrapped periodically.

        Returns
        -------
        numpy.ndarray, shape (K, nx)
        """
        nu_eval = np.mod(np.atleast_1d(np.asarray(nu_eval, dtype=float)), self.period)
        tau_eval = 2.0 * nu_eval / self.period - 1.0
        return barycentric_interpolate(self.tau, self.x, tau_eval)


def _is_second_order(jac_x, nx: int) -> bool:
    """Whether ``A = df/dx`` has the constant top half ``[0, I]`` (``x = [q; q']``).

    Decided on the symbolic Jacobian, so it holds at every point, not just where tested.
    """
    if nx % 2:
        return False
    n2 = nx // 2
    try:
        top = jac_x[:n2, :]
        if not top.is_constant():
            return False
        val = np.array(ca.evalf(top)) if isinstance(top, ca.SX) else np.array(ca.DM(top))
    except Exception:  # MX expressions that cannot be decided: use the general path
        return False
    return bool(np.array_equal(val, np.hstack([np.zeros((n2, n2)), np.eye(n2)])))


def _as_param(p, n_param: int) -> np.ndarray:
    p = np.atleast_1d(np.asarray(p if p is not None else [], dtype=float)).ravel()
    if p.size != n_param:
        raise ValueError(f"expected {n_param} parameters, got {p.size}")
    return p


class PeriodicCollocation:
    """Periodic orbits of a forced system by LGL collocation, with their monodromy.

    Built once per ``(rhs, nodes)``; the parameters ``p`` are an input of the built
    Functions and of the NLP, so a continuation re-solves without rebuilding.

    Parameters
    ----------
    rhs : casadi.Function
        ``(x[nx], nu[1], p[n_param]) -> xdot[nx]``, the derivative with respect to
        ``nu``. It is re-evaluated on SX symbols when possible (faster virtual machine);
        MX-only Functions are used as MX.
    nx : int
        State dimension.
    nodes : int, optional
        Polynomial degree ``N``; there are ``N + 1`` LGL nodes and ``N nx`` unknowns.
    period : float, optional
        Forcing period ``T`` in ``nu`` (``2 pi`` for the tethers).
    n_param : int, optional
        Number of parameters ``p``.
    solver : {"newton", "ipopt"}, optional
        Back end for :meth:`solve` (see the module docstring for the choice of default).
    options : dict, optional
        Solver options. For ``"ipopt"``: IPOPT option names without prefix (e.g.
        ``{"max_iter": 5, "print_level": 5}``) override :data:`IPOPT_DEFAULTS`; a key
        containing a dot (e.g. ``"ipopt.linear_solver"``) is passed to ``casadi.nlpsol``
        verbatim. For ``"newton"``: keys of :data:`NEWTON_DEFAULTS`.

    Attributes
    ----------
    n : int
        Polynomial degree ``N``.
    grid : LGLGrid
        Nodes, weights, barycentric weights and ``D``.
    nu : numpy.ndarray, shape (N + 1,)
        Node values of ``nu``.
    n_builds : int
        Number of times the CasADi Functions/solver were built (1 after construction).
    nlpsol : casadi.Function or None
        The IPOPT solver object (``solver="ipopt"`` only).
    """

    def __init__(
        self,
        rhs: ca.Function,
        nx: int,
        nodes: int = 150,
        period: float = 2.0 * np.pi,
        n_param: int = 0,
        solver: str = "newton",
        options: dict | None = None,
    ):
        if solver not in ("ipopt", "newton"):
            raise ValueError(f"solver must be 'ipopt' or 'newton', got {solver!r}")
        self.nx = int(nx)
        self.n = int(nodes)
        if self.n < 2:
            raise ValueError(f"nodes (polynomial degree N) must be >= 2, got {nodes}")
        self.period = float(period)
        self.n_param = int(n_param)
        self.solver = solver
        self.rhs = self._check_rhs(rhs)
        options = dict(options or {})
        if solver == "newton":
            unknown = set(options) - set(NEWTON_DEFAULTS)
            if unknown:
                raise ValueError(f"unknown Newton options {sorted(unknown)}")
            self.options = {**NEWTON_DEFAULTS, **options}
        else:
            self.options = {**IPOPT_DEFAULTS, **options}
        self.grid = lgl(self.n)
        self.nu = 0.5 * self.period * (self.grid.tau + 1.0)
        self._h = 0.5 * self.period  # dnu/dtau
        d = self.grid.D
        # Rows of nodes 1..N; the column of X_0 is folded into that of X_N (X_0 == X_N).
        self._d_ivp = np.ascontiguousarray(d[1:, 1:])
        self._d_per = self._d_ivp.copy()
        self._d_per[:, -1] += d[1:, 0]
        self._d_col0 = np.ascontiguousarray(d[1:, 0])
        self._precond = {
            "per": _KronSumPreconditioner(self._d_per, self.nx),
            "ivp": _KronSumPreconditioner(self._d_ivp, self.nx),
        }
        self._dense_max = DENSE_MAX
        self._gmres_maxiter = 60  # Krylov dimension per cycle (observed need: 2-25)
        self._last_stats: dict = {}
        self.last_monodromy_stats: dict = {}
        self._a_kernel: Kernel | None = None  # A at _A_CHUNK points (built on first use)
        self._segment_scheme = lobatto_integration_matrix(SEGMENT_DEGREE)
        self.n_builds = 0
        self.nlpsol = None
        self._build()

    # ------------------------------------------------------------------ construction
    def _check_rhs(self, rhs: ca.Function) -> ca.Function:
        if not isinstance(rhs, ca.Function):
            raise TypeError("rhs must be a casadi.Function (x, nu, p) -> xdot")
        if rhs.n_in() == 2 and self.n_param == 0:
            # Convenience: (x, nu) -> xdot without parameters.
            x = ca.MX.sym("x", self.nx)
            nu = ca.MX.sym("nu")
            p = ca.MX.sym("p", 0)
            rhs = ca.Function("rhs_p", [x, nu, p], [rhs(x, nu)])
        if rhs.n_in() != 3 or rhs.n_out() < 1:
            raise ValueError("rhs must have inputs (x, nu, p) and output xdot")
        if rhs.nnz_in(0) != self.nx or rhs.nnz_out(0) != self.nx:
            raise ValueError(
                f"rhs state size {rhs.nnz_in(0)} -> {rhs.nnz_out(0)} does not match nx={self.nx}"
            )
        if rhs.nnz_in(1) != 1:
            raise ValueError("rhs input 1 (nu) must be a scalar")
        if rhs.nnz_in(2) != self.n_param:
            raise ValueError(f"rhs input 2 (p) has {rhs.nnz_in(2)} entries, n_param={self.n_param}")
        return rhs

    def _node_functions(self):
        """Per-node f and its Jacobians, on SX symbols if the rhs allows it."""
        for sym in (ca.SX, ca.MX):
            x = sym.sym("x", self.nx)
            nu = sym.sym("nu")
            p = sym.sym("p", self.n_param)
            try:
                f = self.rhs.call([x, nu, p])[0]
            except Exception:  # MX-only operations cannot be evaluated on SX
                if sym is ca.MX:
                    raise
                continue
            f = ca.vec(f)
            f_node = ca.Function("f_node", [x, nu, p], [f])
            jac_x = ca.jacobian(f, x)
            jac_node = ca.Function("jac_node", [x, nu, p], [jac_x, ca.jacobian(f, p)])
            # A alone (dense) for the segmented monodromy's many evaluation points.
            self._a_node = ca.Function("a_node", [x, nu, p], [ca.densify(jac_x)])
            self._second_order = _is_second_order(jac_x, self.nx)
            return f_node, jac_node
        raise RuntimeError("unreachable")

    def _build(self):
        """Build the residual/Jacobian Functions (and IPOPT) once."""
        nx, n, h = self.nx, self.n, self._h
        f_node, jac_node = self._node_functions()
        # One copy of the node graph, evaluated at all N nodes; p is shared (reduce_in).
        f_map = f_node.map("f_map", "serial", n, [2], [])
        jac_map = jac_node.map("jac_map", "serial", n, [2], [])
        nu_row = ca.DM(self.nu[1:]).T

        z = ca.MX.sym("X", nx, n)  # columns: nodes 1..N
        p = ca.MX.sym("p", self.n_param)
        fz = f_map(z, nu_row, p)
        r = ca.mtimes(z, ca.DM(self._d_per.T)) - h * fz
        # Node-0 row (not imposed): X_0 = X_N, nu_0 = 0.
        d0 = self.grid.D[0]
        d0_eff = d0[1:].copy()
        d0_eff[-1] += d0[0]
        r0 = ca.mtimes(z, ca.DM(d0_eff)) - h * f_node(z[:, -1], self.nu[0], p)
        self._f_res = ca.Function("colloc_res", [z, p], [r, r0], ["X", "p"], ["r", "r0"])

        a_map, ap_map = jac_map(z, nu_row, p)
        self._f_jac = ca.Function(
            "colloc_jac_blocks", [z, p], [r, ca.densify(a_map)], ["X", "p"], ["r", "A"]
        )
        self._f_node = f_node
        self._jac_node = jac_node
        if self.solver == "ipopt":
            self._build_ipopt(z, p, r, a_map, ap_map, jac_node)
        self.n_builds += 1

    def _build_ipopt(self, z, p, r, a_map, ap_map, jac_node):
        nx, n, h = self.nx, self.n, self._h
        # Assembled exact Jacobian: constant kron(D_eff, I) plus the mapped node blocks
        # placed on the block diagonal (their nonzeros are already in the right order).
        sp_a = jac_node.sparsity_out(0)
        k_lin = ca.DM(sps.kron(sps.csc_matrix(self._d_per), sps.identity(nx), format="csc"))
        blockdiag = ca.MX(ca.diagcat(*([sp_a] * n)), ca.vec(a_map.nz[:]))
        jac_z = k_lin - h * blockdiag
        if self.n_param > 0:
            jac_p = -h * ca.vertcat(*ca.horzsplit(ca.densify(ap_map), self.n_param))
        else:
            jac_p = ca.MX(nx * n, 0)
        r_out = ca.MX.sym("r_out", nx, n)
        jac_fun = ca.Function("jac_colloc_g", [z, p, r_out], [jac_z, jac_p])
        # 'jac_penalty': 0 makes CasADi use the full (custom) Jacobian also for directional
        # derivatives, so the Hessian is built by differentiating jac_fun (as documented
        # for 'custom_jacobian').
        g_fun = ca.Function(
            "colloc_g", [z, p], [r], {"custom_jacobian": jac_fun, "jac_penalty": 0}
        )
        zz = ca.MX.sym("z", nx * n)
        pp = ca.MX.sym("p", self.n_param)
        g = ca.vec(g_fun(ca.reshape(zz, nx, n), pp))
        nlp = {"x": zz, "p": pp, "f": ca.MX(0), "g": g}
        opts = {"print_time": False, "error_on_fail": False}
        for key, val in self.options.items():
            opts[key if "." in key else "ipopt." + key] = val
        self.nlpsol = ca.nlpsol("periodic_colloc", "ipopt", nlp, opts)

    # ------------------------------------------------------------------ helpers
    def _check_x(self, x_nodes, name="guess_x") -> np.ndarray:
        x = np.asarray(x_nodes, dtype=float)
        if x.shape == (self.nx,):
            x = np.tile(x, (self.n + 1, 1))
        if x.shape != (self.n + 1, self.nx):
            raise ValueError(
                f"{name} must have shape (N + 1, nx) = ({self.n + 1}, {self.nx}), got {x.shape}"
            )
        return x

    def _unknowns(self, x: np.ndarray) -> np.ndarray:
        """Node-major unknowns from nodal states; X_N := mean(X_0, X_N) for the wrap."""
        zmat = x[1:].copy()
        zmat[-1] = 0.5 * (x[0] + x[-1])
        return zmat  # (N, nx); z = zmat.ravel()

    def _nodes_from(self, zmat: np.ndarray) -> np.ndarray:
        return np.vstack([zmat[-1:], zmat])

    def _assemble(self, dmat: np.ndarray, a_dense: np.ndarray) -> np.ndarray:
        """Dense ``kron(dmat, I_nx) - (T/2) blockdiag(A_k)``, shape (N nx, N nx)."""
        nx, n = self.nx, self.n
        jac = np.zeros((n * nx, n * nx))
        j4 = jac.reshape(n, nx, n, nx)
        ix = np.arange(nx)
        j4[:, ix, :, ix] = dmat  # advanced indices first: (nx, N, N) <- D broadcast
        ik = np.arange(n)
        blocks = a_dense.reshape(nx, n, nx).transpose(1, 0, 2)  # (N, nx, nx), A_k
        j4[ik, :, ik, :] -= self._h * blocks
        return jac

    def unknowns_from(self, x_nodes: np.ndarray) -> np.ndarray:
        """The solver's unknowns (nodes 1..N, shape (N, nx)) from nodal states (N+1, nx)."""
        return self._unknowns(self._check_x(x_nodes, "x_nodes"))

    def nodes_from(self, z: np.ndarray) -> np.ndarray:
        """Nodal states (N+1, nx) from the unknowns (N, nx); node 0 repeats node N."""
        return self._nodes_from(np.asarray(z, dtype=float).reshape(self.n, self.nx))

    def linearization(self, x_nodes: np.ndarray, p=None):
        """Imposed residual and its exact Jacobians at ``x_nodes``, for bordered solvers.

        Parameters
        ----------
        x_nodes : numpy.ndarray, shape (N + 1, nx)
            Nodal states (X_0 is taken equal to X_N).
        p : array_like, shape (n_param,)
            Parameters.

        Returns
        -------
        r : numpy.ndarray, shape (N nx,)
            Residual of nodes 1..N, node-major (the unknowns' order).
        jac_z : numpy.ndarray, shape (N nx, N nx)
            Dense ∂r/∂z.
        jac_p : numpy.ndarray, shape (N nx, n_param)
            ∂r/∂p.
        """
        p = _as_param(p, self.n_param)
        zmat = self.unknowns_from(x_nodes)
        if not hasattr(self, "_f_jac_p"):
            args = self._jac_node.mx_in()
            jac_p_map = ca.Function("jac_p_node", args,
                                    [self._jac_node(*args)[1]]).map(self.n, "serial")
            z = ca.MX.sym("X", self.nx, self.n)
            pp = ca.MX.sym("p", self.n_param)
            nu_row = ca.DM(self.nu[1:]).T
            self._f_jac_p = ca.Function(
                "colloc_jac_p", [z, pp],
                [ca.densify(jac_p_map(z, nu_row, ca.repmat(pp, 1, self.n)))])
        r_dm, a_dm = self._f_jac(zmat.T, p)
        jac_z = self._assemble(self._d_per, np.asarray(a_dm))
        ap = np.asarray(self._f_jac_p(zmat.T, p))  # (nx, N·n_param): node k's block
        jac_p = -self._h * ap.reshape(self.nx, self.n, self.n_param).transpose(1, 0, 2)
        return (np.asarray(r_dm).T.ravel(), jac_z,
                jac_p.reshape(self.n * self.nx, self.n_param))

    def residual(self, x_nodes: np.ndarray, p=None) -> np.ndarray:
        """Collocation residual ``D X - (T/2) f(X, nu)`` at all nodes.

        Parameters
        ----------
        x_nodes : numpy.ndarray, shape (N + 1, nx)
            Nodal states; ``x_nodes[N]`` is used for the identified end point.
        p : array_like, shape (n_param,)
            Parameters.

        Returns
        -------
        numpy.ndarray, shape (N + 1, nx)
            Row 0 is the (not imposed) node-0 defect, rows ``1..N`` the imposed rows.
        """
        x = self._check_x(x_nodes, "x_nodes")
        p = _as_param(p, self.n_param)
        r, r0 = self._f_res(x[1:].T, p)
        return np.vstack([np.asarray(r0).ravel(), np.asarray(r).T])

    # ------------------------------------------------------------------ solve
    def solve(self, guess_x: np.ndarray, p=None) -> CollocationResult:
        """Solve the collocation equations for the periodic orbit.

        Parameters
        ----------
        guess_x : numpy.ndarray, shape (N + 1, nx) or (nx,)
            Initial guess at the nodes (a constant state is broadcast). A guess that is
            not periodic is made so by averaging its end points.
        p : array_like, shape (n_param,)
            Parameters.

        Returns
        -------
        CollocationResult
            Never raises on solver failure: ``success`` is False and ``status`` says why.
        """
        t0 = time.perf_counter()
        self._last_stats = {}
        x = self._check_x(guess_x)
        p = _as_param(p, self.n_param)
        zmat = self._unknowns(x)
        if not (np.all(np.isfinite(zmat)) and np.all(np.isfinite(p))):
            return self._result(zmat, p, "Invalid_Guess", False, 0, t0, evaluate=False)
        if self.solver == "newton":
            zmat, status, success, iters = self._solve_newton(zmat, p)
        else:
            zmat, status, success, iters = self._solve_ipopt(zmat, p)
        return self._result(zmat, p, status, success, iters, t0)

    def _result(self, zmat, p, status, success, iters, t0, evaluate=True):
        max_res = node0 = np.nan
        if evaluate and np.all(np.isfinite(zmat)):
            r, r0 = self._f_res(zmat.T, p)
            max_res = float(np.max(np.abs(np.asarray(r))))
            node0 = float(np.max(np.abs(np.asarray(r0))))
            if not np.isfinite(max_res):
                success = False
        return CollocationResult(
            x=self._nodes_from(zmat), nu=self.nu.copy(), tau=self.grid.tau.copy(),
            p=p.copy(), status=status, success=bool(success), iterations=int(iters),
            solve_seconds=time.perf_counter() - t0, max_residual=max_res,
            node0_defect=node0, solver=self.solver, period=self.period,
            stats=dict(self._last_stats),
        )

    def _solve_ipopt(self, zmat, p):
        try:
            sol = self.nlpsol(x0=zmat.ravel(), p=p, lbg=0.0, ubg=0.0)
        except RuntimeError as err:  # evaluation errors that CasADi still raises
            msg = str(err).strip().splitlines()
            return zmat, "CasADi_Error: " + (msg[-1] if msg else "unknown"), False, 0
        stats = self.nlpsol.stats()
        z = np.asarray(sol["x"]).reshape(self.n, self.nx)
        return (z, str(stats.get("return_status", "unknown")), bool(stats.get("success", False)),
                int(stats.get("iter_count", 0)))

    def _newton_residual(self, zmat, p):
        r, _ = self._f_res(zmat.T, p)
        return np.asarray(r).T.ravel()

    def _linear_solve(self, which: str, a_dense: np.ndarray, b: np.ndarray, tol: np.ndarray,
                      method: str, stats: dict) -> np.ndarray:
        """Solve ``(kron(dmat, I) - (T/2) blockdiag(A_k)) x = b`` for ``b`` (N nx, nb).

        ``which`` is ``"per"`` (periodic, the Newton matrix) or ``"ivp"`` (the monodromy
        matrix). ``method`` is ``"dense"`` (LAPACK LU) or ``"gmres"`` (Kronecker-sum
        preconditioned GMRES, falling back to LU if it does not converge).
        """
        nx, n, h = self.nx, self.n, self._h
        dmat = self._d_per if which == "per" else self._d_ivp
        if method == "gmres":
            blocks = a_dense.reshape(nx, n, nx).transpose(1, 0, 2)  # (N, nx, nx)
            prec = self._precond[which]
            prec.update(h * blocks.mean(axis=0))

            def matvec(v):
                nb = v.shape[1]
                vv = v.T.reshape(nb, n, nx)
                out = dmat @ vv - h * (blocks @ vv[..., None])[..., 0]
                return out.reshape(nb, -1).T

            x, ok, its = _gmres(matvec, prec, b, tol, maxiter=self._gmres_maxiter)
            stats["gmres_iterations"] = stats.get("gmres_iterations", 0) + its
            if ok:
                return x
            stats["gmres_fallbacks"] = stats.get("gmres_fallbacks", 0) + 1
        jac = self._assemble(dmat, a_dense)
        stats["dense_factorizations"] = stats.get("dense_factorizations", 0) + 1
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", sla.LinAlgWarning)
            try:
                lu = sla.lu_factor(jac, overwrite_a=True, check_finite=False)
                return sla.lu_solve(lu, b, check_finite=False)
            except (sla.LinAlgError, ValueError):
                return np.full_like(b, np.nan)

    def _method(self, method: str) -> str:
        if method == "auto":
            # Dense LU is exact and cheap for small systems; for large ones (e.g. 32 states
            # at N = 150: LU of 4800^2 ~ 1 s) preconditioned GMRES is far cheaper.
            return "dense" if self.n * self.nx <= self._dense_max else "gmres"
        if method not in ("dense", "gmres"):
            raise ValueError(f"linear solver must be 'auto', 'dense' or 'gmres', got {method!r}")
        return method

    def _solve_newton(self, zmat, p):
        opt = self.options
        method = self._method(opt["linear_solver"])
        z = zmat.ravel().copy()
        shape = (self.n, self.nx)
        iters = 0
        stats = self._last_stats
        while True:
            r_dm, a_dm = self._f_jac(z.reshape(shape).T, p)
            r = np.asarray(r_dm).T.ravel()
            rmax = np.max(np.abs(r))
            if not np.isfinite(rmax):
                return z.reshape(shape), "Invalid_Number_Detected", False, iters
            if opt["verbose"]:
                print(f"newton {iters:3d}  max|r| = {rmax:.3e}")
            if rmax <= opt["tol"]:
                return z.reshape(shape), "Solve_Succeeded", True, iters
            if iters >= opt["max_iter"]:
                return z.reshape(shape), "Maximum_Iterations_Exceeded", False, iters
            a = np.asarray(a_dm)
            if not np.all(np.isfinite(a)):
                return z.reshape(shape), "Invalid_Number_Detected", False, iters
            norm0 = np.linalg.norm(r)
            # Inexact Newton forcing term min(1e-4, ||r||) keeps quadratic convergence;
            # the floor is far below tol so the last step is as good as an exact one.
            ltol = np.array([max(min(1e-4, norm0) * norm0, 1e-3 * opt["tol"])])
            dz = self._linear_solve("per", a, -r[:, None], ltol, method, stats)[:, 0]
            if not np.all(np.isfinite(dz)):
                return z.reshape(shape), "Singular_Jacobian", False, iters
            iters += 1
            # Backtracking on ||r||_2 (Armijo): the Newton direction is a descent direction.
            alpha = 1.0
            while True:
                z_try = z + alpha * dz
                r_try = self._newton_residual(z_try.reshape(shape), p)
                norm_try = np.linalg.norm(r_try)
                if np.isfinite(norm_try) and norm_try <= (1.0 - opt["armijo"] * alpha) * norm0:
                    break
                alpha *= 0.5
                if alpha < opt["min_step"]:
                    break
            if alpha < opt["min_step"]:
                # No decrease along the Newton direction: converged to round-off if the
                # residual is already small, else a genuine failure.
                if rmax <= opt["acceptable_tol"]:
                    return z.reshape(shape), "Solved_To_Acceptable_Level", True, iters
                return z.reshape(shape), "Line_Search_Failed", False, iters
            z = z_try
            if alpha == 1.0 and np.max(np.abs(dz)) <= opt["step_tol"] * (1 + np.max(np.abs(z))):
                rmax = np.max(np.abs(r_try))
                if rmax <= opt["tol"]:
                    return z.reshape(shape), "Solve_Succeeded", True, iters
                if rmax <= opt["acceptable_tol"]:
                    return z.reshape(shape), "Solved_To_Acceptable_Level", True, iters

    # ------------------------------------------------------------------ monodromy
    def monodromy(self, x_nodes: np.ndarray, p=None, method: str = "auto",
                  tol: float = MONODROMY_TOL) -> np.ndarray:
        """Monodromy matrix from the collocated variational equation along the orbit.

        Collocates ``Phi' = A(x(nu), nu, p) Phi``, ``Phi(0) = I`` with ``x(nu)`` the
        orbit's polynomial (barycentric interpolant of ``x_nodes``), and returns
        ``Phi(T)``. See the module docstring ("Monodromy") for the two discretisations
        and why the segmented one is the default.

        Parameters
        ----------
        x_nodes : numpy.ndarray, shape (N + 1, nx)
            Orbit at the nodes (e.g. :attr:`CollocationResult.x`).
        p : array_like, shape (n_param,)
            Parameters.
        method : {"auto", "segmented", "global", "dense", "gmres"}, optional
            ``"auto"`` and ``"segmented"``: Lobatto IIIA collocation on sub-intervals
            sized from the largest ``|eig A|`` along the orbit, checked against half as
            many sub-intervals. ``"global"``: the orbit's own nodes with node 0's rows
            dropped (the Newton matrix's blocks), solved by dense LU for
            ``N nx <= 500`` and by Kronecker-sum preconditioned GMRES otherwise;
            ``"dense"`` / ``"gmres"``: the same with that linear solver (GMRES falls
            back to LU if it does not converge). The global scheme is wrong for modes
            the orbit's grid does not resolve.
        tol : float, optional
            Segmented only: target relative error of ``Phi(T)`` (max-norm, relative to
            ``max |Phi(T)|``), used to choose the number of sub-intervals and to accept
            the check.

        Returns
        -------
        numpy.ndarray, shape (nx, nx)
            ``Phi(T)``, the state transition matrix over one period.

        Notes
        -----
        :attr:`last_monodromy_stats` records what was done: for the segmented method
        ``segments`` (K), ``degree`` (m), ``spectral_radius`` (max ``|eig A|`` at the
        nodes), ``check_difference`` (max-norm difference of the K and K/2 results,
        relative to ``max |Phi|``), ``error_estimate`` (its Richardson estimate of the
        error of the returned K result, ``check_difference / (2^(2m) - 1)``),
        ``refinements`` and ``seconds``; for the global method the linear-solver
        counters.
        """
        x = self._check_x(x_nodes, "x_nodes")
        p = _as_param(p, self.n_param)
        if method in ("auto", "segmented"):
            return self._monodromy_segmented(x, p, float(tol))
        if method not in ("global", "dense", "gmres"):
            raise ValueError("monodromy method must be 'auto', 'segmented', 'global', 'dense' "
                             f"or 'gmres', got {method!r}")
        return self._monodromy_global(x, p, self._method("auto" if method == "global" else method))

    def _monodromy_global(self, x: np.ndarray, p: np.ndarray, method: str) -> np.ndarray:
        """``D Phi = (T/2) A(X_k) Phi`` at nodes ``1..N``, ``Phi_0 = I``; returns ``Phi_N``."""
        _, a_dm = self._f_jac(x[1:].T, p)
        a = np.asarray(a_dm)
        nx, n = self.nx, self.n
        # Right-hand side: -kron(D[1:, 0], I) Phi_0 with Phi_0 = I.
        rhs = np.zeros((n, nx, nx))
        rhs[:, np.arange(nx), np.arange(nx)] = -self._d_col0[:, None]
        rhs = rhs.reshape(n * nx, nx)
        # Per column: residual 1e-14 relative to the right-hand side (|D[k, 0]| ~ N^2),
        # i.e. Phi to about 1e-14 relative: far below the discretisation error.
        tol = 1e-14 * np.linalg.norm(rhs, axis=0)
        stats: dict = {"method": "global"}
        phi = self._linear_solve("ivp", a, rhs, tol, method, stats)
        self.last_monodromy_stats = stats
        return phi[-nx:, :].copy()

    def _a_values(self, x_pts: np.ndarray, nu_pts: np.ndarray, p: np.ndarray) -> np.ndarray:
        """``A(x_k, nu_k, p)`` at ``K`` points, shape (K, nx, nx)."""
        k = nu_pts.size
        if self._a_kernel is None:
            # A buffer-bound map over a fixed number of points, called in chunks: one
            # build per instance, and no element-wise DM -> NumPy conversion (which
            # would cost more than the evaluation for ~10^6 entries).
            self._a_kernel = Kernel(self._a_node.map("a_map", "serial", _A_CHUNK, [2], []))
        nch = -(-k // _A_CHUNK)
        pad = nch * _A_CHUNK - k
        xp = np.vstack([x_pts, np.repeat(x_pts[-1:], pad, axis=0)]).T
        nup = np.append(nu_pts, np.repeat(nu_pts[-1], pad))
        a = np.hstack([self._a_kernel(xp[:, c * _A_CHUNK:(c + 1) * _A_CHUNK],
                                      nup[None, c * _A_CHUNK:(c + 1) * _A_CHUNK], p)
                       for c in range(nch)])[:, : k * self.nx]  # (nx, k nx)
        return a.reshape(self.nx, k, self.nx).transpose(1, 0, 2)

    def _segments_needed(self, rho: float, tol: float) -> int:
        """Smallest even K with K c_m (rho T / K)^(2m + 1) <= tol (module docstring)."""
        m = SEGMENT_DEGREE
        zt = max(rho * self.period, 1e-300)
        log_k = (math.log(_pade_error_constant(m)) + (2 * m + 1) * math.log(zt)
                 - math.log(tol)) / (2 * m)
        k = math.ceil(math.exp(min(log_k, math.log(MAX_SEGMENTS))))
        return min(max(2, k + (k % 2)), MAX_SEGMENTS)

    def _monodromy_segmented(self, x: np.ndarray, p: np.ndarray, tol: float) -> np.ndarray:
        if not tol > 0:
            raise ValueError(f"tol must be positive, got {tol}")
        t0 = time.perf_counter()
        nan = np.full((self.nx, self.nx), np.nan)
        # Resolution requirement from the frozen spectra at the orbit's nodes.
        a_nodes = self._a_values(x[1:], self.nu[1:], p)
        if not np.all(np.isfinite(a_nodes)):
            # As the global scheme does: a NaN matrix rather than an exception, so that
            # callers scanning a family (continuation) can skip the point.
            self.last_monodromy_stats = {"method": "segmented", "status": "non-finite Jacobian"}
            return nan
        rho = float(np.max(np.abs(np.linalg.eigvals(a_nodes))))
        k = self._segments_needed(rho, tol)
        m = SEGMENT_DEGREE
        coarse = self._segmented_product(x, p, k // 2)
        refinements = 0
        while True:
            fine = self._segmented_product(x, p, k)
            if not (np.all(np.isfinite(fine)) and np.all(np.isfinite(coarse))):
                self.last_monodromy_stats = {"method": "segmented",
                                             "status": "non-finite Jacobian"}
                return nan
            scale = max(float(np.max(np.abs(fine))), np.finfo(float).tiny)
            diff = float(np.max(np.abs(fine - coarse))) / scale
            estimate = diff / (4.0**m - 1.0)
            if estimate <= tol or refinements >= 3 or 2 * k > MAX_SEGMENTS:
                break
            # The a-priori model was too optimistic (e.g. strongly non-normal A):
            # double K, the old fine result becomes the new coarse one.
            coarse, k, refinements = fine, 2 * k, refinements + 1
        if estimate > tol:
            warnings.warn(
                f"segmented monodromy: estimated relative error {estimate:.1e} > tol = "
                f"{tol:.1e} with {k} sub-intervals", RuntimeWarning, stacklevel=3,
            )
        self.last_monodromy_stats = {
            "method": "segmented", "segments": k, "degree": m, "spectral_radius": rho,
            "check_difference": diff, "error_estimate": estimate,
            "refinements": refinements, "seconds": time.perf_counter() - t0,
        }
        return fine

    def _segmented_product(self, x: np.ndarray, p: np.ndarray, k: int) -> np.ndarray:
        """``Phi(T) = S_K ... S_1`` from Lobatto IIIA collocation on K sub-intervals."""
        tau_s, q = self._segment_scheme
        m, nx = tau_s.size - 1, self.nx
        h = 0.5 * self.period / k  # dnu/dtau on a sub-interval
        starts = np.arange(k) * (2.0 * h)
        # Nodes of all sub-intervals, the shared end points once: k m + 1 points.
        nu_pts = np.append((starts[:, None] + h * (tau_s[:-1] + 1.0)).ravel(), self.period)
        x_pts = barycentric_interpolate(self.grid.tau, x, 2.0 * nu_pts / self.period - 1.0,
                                        self.grid.bary)
        a_pts = self._a_values(x_pts, nu_pts, p)
        if not np.all(np.isfinite(a_pts)):
            return np.full((nx, nx), np.nan)
        idx = np.arange(k)[:, None] * m + np.arange(m + 1)[None, :]
        size = m * (nx // 2 if self._second_order else nx)
        chunk = max(1, _SOLVE_BLOCK // size**2)
        phi = np.eye(nx)
        for c0 in range(0, k, chunk):
            trans = self._segment_transitions(a_pts[idx[c0:c0 + chunk]], q, h)
            for s_mat in trans:
                phi = s_mat @ phi
        return phi

    def _segment_transitions(self, a: np.ndarray, q: np.ndarray, h: float) -> np.ndarray:
        """Transition matrices of sub-intervals from A at their nodes, a: (k, m+1, nx, nx).

        Lobatto IIIA stages ``U_i = I + h sum_{j=0}^{m} q_ij A_j U_j`` (``U_0 = I``) for
        ``i = 1..m``, one dense solve of size ``m nx`` per sub-interval (batched); the
        transition matrix is ``U_m``.
        """
        kc, m1, nx, _ = a.shape
        m = m1 - 1
        qi = q[1:, 1:]
        eye = np.eye(nx)
        # Right-hand sides I + h q_i0 A_0, shape (kc, m, nx, nx).
        rhs = eye + h * q[1:, 0][None, :, None, None] * a[:, :1]
        if not self._second_order:
            # M[k, i, a, j, b] = delta - h q_ij A_j[a, b]
            mat = -h * qi[None, :, None, :, None] * a[:, None, 1:].transpose(0, 1, 3, 2, 4)
            mat = mat.reshape(kc, m * nx, m * nx)
            mat[:, np.arange(m * nx), np.arange(m * nx)] += 1.0
            u = np.linalg.solve(mat, rhs.reshape(kc, m * nx, nx)).reshape(kc, m, nx, nx)
            return u[:, -1]
        # x = [q; v] with A = [[0, I], [G, H]]: the q rows read U^q_i = R^q_i + h sum_j
        # q_ij U^v_j. Substituting them into the v rows leaves m (nx/2) unknowns:
        # U^v_i - h sum_l q_il H_l U^v_l - h^2 sum_l (sum_j q_ij q_jl G_j) U^v_l
        #     = R^v_i + h sum_j q_ij G_j R^q_j.
        n2 = nx // 2
        g = a[:, 1:, n2:, :n2]  # (kc, m, n2, n2)
        hh = a[:, 1:, n2:, n2:]
        rq, rv = rhs[:, :, :n2], rhs[:, :, n2:]
        w = (qi[:, None, :] * qi.T[None, :, :]).reshape(m * m, m)  # w[(i,l), j] = q_ij q_jl
        qgq = (w @ g.reshape(kc, m, n2 * n2)).reshape(kc, m, m, n2, n2)
        mat = (-h * qi[None, :, :, None, None] * hh[:, None]) - h * h * qgq  # (k, i, l, a, b)
        mat = mat.transpose(0, 1, 3, 2, 4).reshape(kc, m * n2, m * n2)
        mat[:, np.arange(m * n2), np.arange(m * n2)] += 1.0
        b = rv + h * np.einsum("ij,kjab->kiab", qi, g @ rq)
        uv = np.linalg.solve(mat, b.reshape(kc, m * n2, nx)).reshape(kc, m, n2, nx)
        uq_end = rq[:, -1] + h * np.einsum("j,kjab->kab", qi[-1], uv)
        return np.concatenate([uq_end, uv[:, -1]], axis=1)
