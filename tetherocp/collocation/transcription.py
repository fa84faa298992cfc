"""Legendre–Gauss–Lobatto collocation of forced periodic orbits, and its solvers.

The Newton back end and the linear solves of the collocation matrices are in
:mod:`tetherocp.collocation.newton` (with the Krylov solver of
:mod:`tetherocp.collocation.krylov`), the monodromy along a solved orbit in
:mod:`tetherocp.collocation.monodromy`.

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
  nodes ``1..N`` with ``Phi_0 = I`` given: the ``"global"`` monodromy of
  :mod:`tetherocp.collocation.monodromy`) the *same*
  discretisation. Then the linearisation of the periodic collocation system is singular
  exactly when that monodromy has a multiplier 1, and Newton on the orbit is
  shooting-consistent. (The monodromy that is *reported* is computed on a finer,
  segmented grid along the same orbit polynomial; see
  :mod:`tetherocp.collocation.monodromy`.)

The node-0 residual is still computed after a solve as a diagnostic
(:attr:`CollocationResult.node0_defect`): it is not imposed, so it measures the
discretisation error and falls spectrally with ``N``.

The problem is forced (non-autonomous) with a fixed period: there is no phase condition.

**On K segments** (``segments=K``, :mod:`tetherocp.collocation.segmented`) each of K equal
sub-intervals carries its own LGL polynomial of degree ``P = N / K``; adjacent segments
share their joint node, each segment's rows drop its first node, and the equations keep
the form above with ``D`` block-banded and ``T/2`` replaced by ``T/(2K)``. For K = 1 it is
the same matrix. The Newton systems are then solved by condensation onto the joints
(:mod:`tetherocp.collocation.condensed`), and the not-imposed rows, the diagnostic, are
those of the K joints.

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
    A damped Newton iteration on the same residual with the same assembled Jacobian,
    its systems solved by dense LU (with the exact elimination of the ``q`` rows of a
    second-order model) or by Kronecker-sum preconditioned GMRES, with chord steps once
    the iteration contracts fast: :mod:`tetherocp.collocation.newton`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
import scipy.sparse as sps

from tetherocp.codegen.compile import select
from tetherocp.codegen.kernel import Kernel
from tetherocp.collocation.lgl import barycentric_interpolate, lgl
from tetherocp.collocation.monodromy import (
    MONODROMY_TOL,
    SEGMENT_DEGREE,
    CollocatedMonodromy,
    is_second_order,
    lobatto_integration_matrix,
)
from tetherocp.collocation.newton import NEWTON_DEFAULTS, CollocationNewton
from tetherocp.collocation.segmented import segmented_lgl

__all__ = ["CollocationResult", "PeriodicCollocation"]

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

#: Largest per-node Jacobian Function (instructions) whose Newton kernels are compiled
#: (``backend``): the compile time grows with it, the saving only with the calls. The
#: dumbbell's has 147 (0.3 s to compile, then cached; 0.3 ms saved per N = 150 solve),
#: the flexible n = 8 tether's 13803 (3.7 s; its solves take GMRES and the VM anyway).
COMPILE_MAX_INSTRUCTIONS = 2000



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
        The nodes mapped onto ``[-1, 1]``: the LGL nodes of degree N for the global
        transcription.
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
        ``dense_factorizations``, ``gmres_fallbacks``, ``chord_steps`` taken and
        ``chord_rejections``: chord steps discarded for too little contraction); empty
        for IPOPT.
    segments : int
        K of the transcription (1: the global polynomial; else K piecewise polynomials of
        degree N / K, joined at the K joints, and ``node0_defect`` is the largest residual
        of the joints' rows that are not imposed).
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
    segments: int = 1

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
        if self.segments > 1:
            layout = segmented_lgl(self.x.shape[0] - 1, self.segments, self.period)
            return layout.interpolate(self.x, nu_eval)
        tau_eval = 2.0 * nu_eval / self.period - 1.0
        return barycentric_interpolate(self.tau, self.x, tau_eval)



def _as_param(p, n_param: int) -> np.ndarray:
    p = np.atleast_1d(np.asarray(p if p is not None else [], dtype=float)).ravel()
    if p.size != n_param:
        raise ValueError(f"expected {n_param} parameters, got {p.size}")
    return p


class PeriodicCollocation(CollocationNewton, CollocatedMonodromy):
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
        verbatim. For ``"newton"``: keys of :data:`~tetherocp.collocation.newton.NEWTON_DEFAULTS`.
    backend : {"auto", "c", "vm"}, optional
        Where the Newton iteration's residual and Jacobian-block Functions run when its
        linear solves are dense and the model is small (per-node Jacobian of at most
        :data:`COMPILE_MAX_INSTRUCTIONS` instructions): compiled to C through the kernel
        cache (``"auto"``: when a compiler is found) or in CasADi's VM. There the two
        evaluations cost a sizeable part of a step (dumbbell, N = 60, VM: 0.05 ms of a
        0.19 ms step; C: 0.01 ms). Otherwise (GMRES, large models, IPOPT) they run in the
        VM.
    segments : int, optional
        K, the number of equal segments the period is cut into, each with its own LGL
        polynomial of degree ``P = N / K`` (:mod:`tetherocp.collocation.segmented`; K must
        divide N, P >= 2). 1 (default) is the single global polynomial of degree N. With
        K > 1 the Newton matrix is block-banded and its linear solves go by condensation
        onto the K joints (:mod:`tetherocp.collocation.condensed`), the global
        monodromy (``method="global"``) is not available, and results interpolate
        piecewise.

    Attributes
    ----------
    n : int
        Polynomial degree ``N`` (the number of intervals: N + 1 nodes).
    segments : int
        K (1: the global polynomial).
    grid : LGLGrid or None
        Nodes, weights, barycentric weights and ``D`` of the global polynomial; None
        when K > 1.
    layout : SegmentedLGL or None
        The segments (K > 1), or None.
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
        backend: str = "auto",
        segments: int = 1,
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
        # Raises for a K that does not divide N or leaves a segment without interior node.
        self.layout = None if segments == 1 else segmented_lgl(self.n, segments, self.period)
        self.segments = 1 if self.layout is None else self.layout.segments
        if self.segments == 1:
            self.grid = lgl(self.n)
            self.nu = 0.5 * self.period * (self.grid.tau + 1.0)
            self._h = 0.5 * self.period  # dnu/dtau
            d = self.grid.D
            # Rows of nodes 1..N; the column of X_0 is folded into that of X_N (X_0 == X_N).
            self._d_ivp = np.ascontiguousarray(d[1:, 1:])
            self._d_per = self._d_ivp.copy()
            self._d_per[:, -1] += d[1:, 0]
            self._d_col0 = np.ascontiguousarray(d[1:, 0])
        else:
            # No global polynomial: the initial-value matrix of the global monodromy and
            # its node-0 column do not exist.
            self.grid = None
            self.nu = self.layout.nu.copy()
            self._h = self.layout.scale
            self._d_per = self.layout.periodic_differentiation().toarray()
            self._d_ivp = self._d_col0 = None
        self._init_linear_solvers(self._d_per, self._d_ivp)
        self._last_stats: dict = {}
        self.last_monodromy_stats: dict = {}
        self._a_kernel: Kernel | None = None  # f and A at one point (built on first use)
        self._segment_scheme = lobatto_integration_matrix(SEGMENT_DEGREE)
        self.backend = backend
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
            self._second_order = is_second_order(jac_x, self.nx)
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
        r0 = self._dropped_rows(z, p, f_node)
        self._f_res = ca.Function("colloc_res", [z, p], [r, r0], ["X", "p"], ["r", "r0"])
        # The node-0 defect alone, for a result whose imposed residual the Newton
        # iteration has already evaluated.
        self._node0_kernel = Kernel(ca.Function("colloc_r0", [z, p], [r0]))

        a_map, ap_map = jac_map(z, nu_row, p)
        self._f_jac = ca.Function(
            "colloc_jac_blocks", [z, p], [r, ca.densify(a_map)], ["X", "p"], ["r", "A"]
        )
        # The Newton loop evaluates through bound buffers: a plain call converts its
        # 600 + 2400 (dumbbell, N = 150) entries DM <-> NumPy element by element, which
        # costs about as much as the evaluation itself. It takes f at the nodes alone and
        # forms D X with BLAS: the virtual machine's dense product with the constant D
        # (N^2 nx multiply-adds) took 3/4 of the residual's time at N = 150.
        self._res_kernel = Kernel(self._f_res)
        newton = {"f": ca.Function("colloc_f_nodes", [z, p], [fz]),
                  "a": ca.Function("colloc_a_blocks", [z, p], [ca.densify(a_map)])}
        if (self.solver == "newton" and self.backend != "vm"
                and self._method(self.options["linear_solver"]) in ("dense", "condensed")
                and jac_node.n_instructions() <= COMPILE_MAX_INSTRUCTIONS):
            newton = select(newton, self.backend, name="colloc_newton")
        self._f_nodes_kernel = Kernel(newton["f"])
        self._a_blocks_kernel = Kernel(newton["a"])
        self._f_node = f_node
        self._jac_node = jac_node
        if self.solver == "ipopt":
            self._build_ipopt(z, p, r, a_map, ap_map, jac_node)
        self.n_builds += 1

    def _dropped_rows(self, z: ca.MX, p: ca.MX, f_node: ca.Function) -> ca.MX:
        """The collocation rows that are not imposed, as a discretisation-error indicator.

        Globally that is node 0's row (X_0 = X_N, nu_0 = 0). On K segments it is the row
        of every segment's first node, the joints: they hold the left segment's slope
        there, so their residual is the jump of the derivative at the joint.
        """
        h = self._h
        if self.segments == 1:
            d0 = self.grid.D[0]
            d0_eff = d0[1:].copy()
            d0_eff[-1] += d0[0]
            return ca.mtimes(z, ca.DM(d0_eff)) - h * f_node(z[:, -1], self.nu[0], p)
        k, deg, n = self.segments, self.layout.degree, self.n
        rows = np.zeros((k, n))
        for s in range(k):
            np.add.at(rows[s], np.mod(s * deg + np.arange(deg + 1) - 1, n),
                      self.layout.local.D[0])
        joints = np.mod(np.arange(k) * deg - 1, n)  # node s P is unknown s P - 1 (X_0 = X_N)
        z_joints = ca.horzcat(*[z[:, int(j)] for j in joints])
        f_joints = f_node.map(k, "serial")(z_joints, ca.DM(self.nu[np.arange(k) * deg]).T,
                                            ca.repmat(p, 1, k))
        return ca.mtimes(z, ca.DM(rows.T)) - h * f_joints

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
        """The solver's unknowns (nodes 1..N, shape (N, nx)) from nodal states (N+1, nx).

        Parameters
        ----------
        x_nodes : numpy.ndarray, shape (N + 1, nx) or (nx,)
            Nodal states (a constant state is broadcast).

        Returns
        -------
        numpy.ndarray, shape (N, nx)
            The unknowns of nodes 1..N; node N is the mean of nodes 0 and N (the wrap).
        """
        return self._unknowns(self._check_x(x_nodes, "x_nodes"))

    def nodes_from(self, z: np.ndarray) -> np.ndarray:
        """Nodal states (N+1, nx) from the unknowns (N, nx); node 0 repeats node N.

        Parameters
        ----------
        z : numpy.ndarray, shape (N, nx) or (N nx,)
            The solver's unknowns, node-major.

        Returns
        -------
        numpy.ndarray, shape (N + 1, nx)
            Nodal states; row 0 repeats row N.
        """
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
    def solve(self, guess_x: np.ndarray, p=None, tol: float | None = None) -> CollocationResult:
        """Solve the collocation equations for the periodic orbit.

        Parameters
        ----------
        guess_x : numpy.ndarray, shape (N + 1, nx) or (nx,)
            Initial guess at the nodes (a constant state is broadcast). A guess that is
            not periodic is made so by averaging its end points.
        p : array_like, shape (n_param,)
            Parameters.
        tol : float, optional
            Newton back end: the max-norm residual to stop at in this call, instead of
            the ``tol`` option (e.g. looser for a coarse start that a finer grid
            finishes). Ignored by IPOPT.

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
        r = None
        if self.solver == "newton":
            zmat, r, status, success, iters = self._solve_newton(
                zmat, p, self.options["tol"] if tol is None else float(tol))
        else:
            zmat, status, success, iters = self._solve_ipopt(zmat, p)
        return self._result(zmat, p, status, success, iters, t0, r=r)

    def _result(self, zmat, p, status, success, iters, t0, evaluate=True, r=None):
        """The result at ``zmat``; ``r``: its imposed residual if already known (Newton)."""
        max_res = node0 = np.nan
        if evaluate and np.all(np.isfinite(zmat)):
            if r is None:
                r, r0 = self._res_kernel(zmat.T, p)
            else:
                r0 = self._node0_kernel(zmat.T, p)
            max_res = float(np.max(np.abs(r)))
            node0 = float(np.max(np.abs(r0)))
            if not np.isfinite(max_res):
                success = False
        return CollocationResult(
            x=self._nodes_from(zmat), nu=self.nu.copy(), tau=2.0 * self.nu / self.period - 1.0
            if self.grid is None else self.grid.tau.copy(), segments=self.segments,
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

    @property
    def last_solve_stats(self) -> dict:
        """Linear-algebra counters of the last :meth:`solve` (its result's ``stats``)."""
        return dict(self._last_stats)

    # ------------------------------------------------------------------ monodromy
    def monodromy(self, x_nodes: np.ndarray, p=None, method: str = "auto",
                  tol: float = MONODROMY_TOL) -> np.ndarray:
        """Monodromy matrix from the collocated variational equation along the orbit.

        Collocates ``Phi' = A(x(nu), nu, p) Phi``, ``Phi(0) = I`` with ``x(nu)`` the
        orbit's polynomial (barycentric interpolant of ``x_nodes``), and returns
        ``Phi(T)``. See :mod:`tetherocp.collocation.monodromy` for the two
        discretisations and why the segmented one is the default.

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
            dropped (the Newton matrix's blocks), solved by dense LU up to
            :data:`~tetherocp.collocation.newton.DENSE_MAX` and by Kronecker-sum
            preconditioned GMRES otherwise;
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
        if self.segments > 1:
            raise ValueError(f"monodromy method {method!r} needs the global transcription; a "
                             "segmented one has the segmented monodromy only")
        return self._monodromy_global(x, p, self._method("auto" if method == "global" else method))
