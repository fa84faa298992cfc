"""Monodromy of a collocated periodic orbit: the variational equation collocated along it.

The methods here are those of :class:`~tetherocp.collocation.PeriodicCollocation` behind
its :meth:`~tetherocp.collocation.PeriodicCollocation.monodromy` (mixed in by
:class:`CollocatedMonodromy`); the transcription is in
:mod:`tetherocp.collocation.transcription`, the linear solvers of its matrices in
:mod:`tetherocp.collocation.newton`.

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
``K = 124`` sub-intervals (1241 Jacobian evaluations, 620 more for the check), 0.15 s
including the K/2 check (estimated error 2e-13; the global scheme took 3–6 s). The
matrix agrees with DOP853 at 1e-13 to 7e-12 relative (multipliers 9e-12) and with the
default 1e-12 integration to 7e-11 (multipliers 1e-10), at every ``N`` from 80 to 200
(the global scheme's max ``|mu|``: 1.47 at ``N = 150``, 3.8 at ``N = 160``).
"""

from __future__ import annotations

import math
import time
import warnings

import casadi as ca
import numpy as np

from tetherocp.codegen.kernel import kernel_for
from tetherocp.collocation.floquet import variational_function
from tetherocp.collocation.lgl import barycentric_interpolate, interpolation_matrix, lgl

__all__ = ["CollocatedMonodromy", "is_second_order", "lobatto_integration_matrix"]

#: LGL degree m of the sub-intervals of the segmented monodromy (Lobatto IIIA, order 2m).
SEGMENT_DEGREE = 10

#: Most sub-intervals the segmented monodromy uses (a model this stiff should be
#: integrated instead; with 32 states this is ~10 s).
MAX_SEGMENTS = 8192

#: Default relative accuracy target of the segmented monodromy (max-norm, relative to
#: max |Phi|): far below what the multipliers are compared at, far above round-off.
MONODROMY_TOL = 1e-12

#: Matrix entries per block of the batched dense solves (2 MB). Blocks of 32 MB took
#: five times longer on the first call of a process (page faults on every fresh
#: allocation of the temporaries: 1.35 s against 0.24 s for the Fig. 9 orbit, the same
#: afterwards); smaller blocks keep the temporaries in cache and the results identical
#: (each sub-interval's solve is independent of the batch it is in).
_SOLVE_BLOCK = 250_000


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


def is_second_order(jac_x: ca.SX | ca.MX, nx: int) -> bool:
    """Whether ``A = df/dx`` has the constant top half ``[0, I]`` (``x = [q; q']``).

    Decided on the symbolic Jacobian, so it holds at every point, not just where tested.
    The Newton matrix's and the segmented monodromy's dense solves then eliminate the
    ``q`` unknowns exactly (half the order, 8x fewer flops).

    Parameters
    ----------
    jac_x : casadi.SX or casadi.MX
        The symbolic Jacobian ``df/dx``, shape (nx, nx).
    nx : int
        State dimension.

    Returns
    -------
    bool
        True when the first ``nx / 2`` rows are exactly ``[0, I]``; False for odd ``nx``
        and for MX expressions whose constancy cannot be decided.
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


class CollocatedMonodromy:
    """The monodromy methods of :class:`~tetherocp.collocation.PeriodicCollocation`.

    A mixin: the methods read the host's grid (``grid``, ``nu``, ``period``, ``nx``,
    ``n``), its model and per-node Jacobian Functions (``rhs``, ``n_param``, ``_f_jac``),
    the linear solver of the collocation matrices (``_linear_solve``, from
    :mod:`tetherocp.collocation.newton`) and the state set up in its constructor
    (``_a_kernel``, ``_segment_scheme``, ``_second_order``, ``last_monodromy_stats``).
    """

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
        if self._a_kernel is None:
            # The integrated monodromy's Function (compiled once per model structure and
            # cached), point by point: 1861 points of the Fig. 9 orbit in 20-30 ms, where
            # a virtual-machine map over the points took 95 ms.
            self._a_kernel = kernel_for(variational_function(self.rhs, self.nx, self.n_param))
        a = np.empty((nu_pts.size, self.nx, self.nx))
        for i, (x_i, nu_i) in enumerate(zip(x_pts, nu_pts, strict=True)):
            a[i] = self._a_kernel(x_i, nu_i, p)[1]
        return a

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
        if self.grid is None:  # segmented: the orbit's piecewise polynomial
            x_pts = self.layout.interpolate(x, nu_pts)
        else:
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
