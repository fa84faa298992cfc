"""The optimal-current problem as one NLP on the orbit solver's LGL transcription.

:class:`Transcription` builds, once per structure of the problem (:func:`transcription`
keeps the last two), the NLP whose unknowns are the states at the nodes, the current's
parameters and, for the libration objective, an epigraph variable; the values of the
bounds enter only ``lbg``/``ubg`` and change without a rebuild (:meth:`Transcription.rebound`).
The electrodynamic force it optimises is that of :mod:`tetherocp.periodic.optimal.force`.

Objectives (``[optimize] objective``)
-------------------------------------
``"drag"``
    maximise the mean deorbit force −F̄_y (N);
``"thrust"``
    maximise F̄_y;
``"libration"``
    minimise the tip-line amplitude s = max_k max(|θ_k|, |φ_k|) over the nodes (an
    epigraph variable), subject to a mean drag −F̄_y ≥ ``min_drag_N``.

Constraints
-----------
Collocation of the dynamics at nodes 1..N with X_0 ≡ X_N (node 0's rows dropped, exactly
as the orbit solver: see :mod:`tetherocp.collocation.transcription`); I_min ≤ I(ν_k) ≤
I_max at the nodes (the ``[current]`` limits; a Fourier law may exceed them slightly
between nodes); optionally the mean current (1/2π) ∫ I dν ≤ or = a budget; |θ_k| ≤ θ_max
and |φ_k| ≤ φ_max on the tip line; and for the flexible model the midpoint's distance from
the tip line, |r_mid × r_tip| / |r_tip| ≤ d_max (imposed squared, in m², which is how
its value, bound and multiplier are stored).

Parametrisation (``[optimize] parametrization``)
-----------------------------------------------
``"fourier"``: c = (a_0, a_1 … a_K, b_1 … b_K), I(ν) = a_0 + Σ a_k cos kν + b_k sin kν,
``harmonics`` = K: the stored law is exactly the optimised one. ``"nodes"``: the current
at every node is free (the polynomial through them is the law); the stored Fourier law is a
least-squares fit of order ``harmonics`` (or 40) to it, and a bang-bang optimum is then
approximated with Gibbs ripples. From Python, ``optimize(..., terms=("sin2",))`` keeps only
the mean and the named terms: the paper's family mean + amplitude sin 2ν.

Transcription (``[optimize] segments``)
--------------------------------------
``segments = 1`` (the default) collocates on the orbit solver's own N + 1 global LGL
nodes: its differentiation matrix is dense, so IPOPT's KKT matrix is dense within each
state's N nodes and its factorisation grows like (N nx)³. ``segments = K`` collocates on K
segments of degree P = N/K (:mod:`tetherocp.collocation.segmented`: continuity at the
joints, periodicity across the last one), whose block-banded matrix makes the KKT matrix
banded. The optimum is then a piecewise polynomial; the returned orbit is it evaluated at
the N + 1 global LGL nodes, so its interpolant, both Floquet methods and the orbit file
are those of every other orbit. Its ``max_residual`` is the global collocation's residual
at those nodes (what the interpolation loses), ``optimum.nlp_residual`` the NLP's own, and
``optimum.nlp_nu`` the NLP's nodes, which the constraint rows' ``node`` counts. The angle
and current bounds hold at the NLP's nodes, so K = 1 and K > 1 bound slightly different
orbits: with active bounds their optima differ by the node placement (about 1e-4 of the
objective at N = 150), without them by the discretisation error only. P must resolve the
orbit over one segment (about P ≥ 20 for the 40° swings of the dumbbell, P ≥ 10 for the
flexible examples; see the README's benchmark).

Numerics
--------
The dynamics rows carry an assembled exact Jacobian, ``kron(D_per, I) − (dν/dτ)
blockdiag(A_k)`` for the states and ``−(dν/dτ) diag(∂f/∂u) kron(B, 1)`` for the current
parameters (B: the basis at the nodes), through CasADi's ``custom_jacobian`` like the orbit
solver's IPOPT back end: the dense (or block-banded) D would otherwise cost one AD sweep
per unknown. The Lagrangian Hessian is assembled too (IPOPT's ``hess_lag``): its
second-order terms are node-separable, so it is one SX Hessian per node of the dynamics and
path terms, chained through u = B c (``Transcription._hessian``). It equals CasADi's AD
of the whole NLP (tested), which cost about two thirds of the n = 8 optimum's time.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import scipy.sparse as sps

from tetherocp.collocation.segmented import segmented_lgl
from tetherocp.periodic.optimal.force import amperes_per_unit, force_expression
from tetherocp.periodic.orbit import PERIOD
from tetherocp.problem import OptimizeSettings, Problem, ProblemError

__all__ = ["IPOPT_OPTIONS", "Transcription", "basis_columns", "budget", "node_count",
           "optimize_table", "transcription"]

#: IPOPT options unless the [optimize] table overrides tol / max_iter.
IPOPT_OPTIONS = {
    "print_level": 0,
    "sb": "yes",
    "mu_strategy": "adaptive",
    # METIS ordering was the fastest MUMPS ordering on the collocation KKT matrices.
    "mumps_pivot_order": 5,
}


def optimize_table(problem: Problem) -> OptimizeSettings:
    """The problem's ``[optimize]`` table; a problem without one cannot be optimised.

    Parameters
    ----------
    problem : Problem
        The problem.

    Returns
    -------
    OptimizeSettings
        Its ``[optimize]`` table.

    Raises
    ------
    ProblemError
        If the problem has none.
    """
    if problem.optimize is None:
        raise ProblemError(f"{problem.source}: no [optimize] table; 'tetherocp optimize' needs "
                           "one (see problems/optimize_*.toml)")
    return problem.optimize


def node_count(problem: Problem, nodes: int | None) -> int:
    """N: ``nodes``, else the table's; a multiple of its segments, at least 2 per segment.

    Parameters
    ----------
    problem : Problem
        A problem with an ``[optimize]`` table.
    nodes : int or None
        The degree asked for; None (or 0) for the table's ``nodes``.

    Returns
    -------
    int
        N.

    Raises
    ------
    ProblemError
        If N is no multiple of ``[optimize] segments``, or gives a segment fewer than 2.
    """
    opt = optimize_table(problem)
    n, segments = int(nodes or opt.nodes), opt.segments
    if n % segments or n // segments < 2:
        raise ProblemError(f"{problem.source}: nodes = {n} is not allowed with [optimize] "
                           f"segments = {segments}; expected a multiple of segments, at "
                           "least 2 per segment")
    return n


def basis_columns(opt: OptimizeSettings, terms) -> tuple[int, ...] | None:
    """Columns of the Fourier basis (1, cos ν … cos Kν, sin ν … sin Kν) that ``terms`` keep.

    Parameters
    ----------
    opt : OptimizeSettings
        The ``[optimize]`` table: its parametrization and its harmonics K.
    terms : sequence of str or None
        ``"cos<k>"`` and ``"sin<k>"`` (1 ≤ k ≤ K) kept beside the mean; None keeps all.

    Returns
    -------
    tuple of int or None
        The columns kept in increasing order, 0 (the mean) first; None for every column.

    Raises
    ------
    ValueError
        For a term that names no column, or for terms with ``parametrization = "nodes"``.
    """
    if terms is None:
        return None
    if opt.parametrization != "fourier":
        raise ValueError("terms restrict a Fourier law: they need parametrization = 'fourier'")
    harmonics = opt.harmonics
    cols = [0]
    for term in terms:
        kind, k = str(term)[:3], str(term)[3:]
        if kind not in ("cos", "sin") or not k.isdigit() or not 1 <= int(k) <= harmonics:
            raise ValueError(f"term {term!r}: expected 'cos<k>' or 'sin<k>' with 1 <= k <= "
                             f"harmonics = {harmonics}")
        cols.append(int(k) if kind == "cos" else harmonics + int(k))
    return tuple(sorted(set(cols)))


def budget(problem: Problem, stem: str) -> float | None:
    """The ``[optimize]`` mean-current budget ``stem`` in the law's unit, or None.

    The table gives it in the unit of ``[current]`` (the problem refuses the other one):
    the dumbbell's amperes become ε̄.

    Parameters
    ----------
    problem : Problem
        A problem with an ``[optimize]`` table.
    stem : str
        ``"mean_current_max"`` (the budget) or ``"mean_current"`` (the required mean).

    Returns
    -------
    float or None
        The value in the model's control unit (ε̄ or A); None when the table has none.
    """
    law = problem.current
    value = getattr(problem.optimize, f"{stem}_{law.file_unit}")
    return None if value is None else value * (1.0 / law.file_units_per_unit)


def _group_bounds(problem: Problem) -> dict[str, tuple[float, float]]:
    """(lower, upper) of every constraint group the problem may have, in the group's unit.

    Angles in rad, currents and budgets in the law's unit, the midpoint deflection squared
    (m²), the drag in N; the amplitude groups hold the epigraph s of the libration
    objective.
    """
    opt = problem.optimize
    mean_eq = budget(problem, "mean_current")
    bounds = {
        "dynamics": (0.0, 0.0),
        "current_limits": problem.current.limits,
        "mean_current_max": (-np.inf, budget(problem, "mean_current_max")),
        "mean_current": (mean_eq, mean_eq),
        "min_drag": (opt.min_drag_N, np.inf),
        "amplitude_theta_upper": (-np.inf, 0.0),
        "amplitude_theta_lower": (0.0, np.inf),
        "amplitude_phi_upper": (-np.inf, 0.0),
        "amplitude_phi_lower": (0.0, np.inf),
    }
    for group, deg in (("theta_max", opt.theta_max_deg), ("phi_max", opt.phi_max_deg)):
        if deg is not None:
            bounds[group] = (-math.radians(deg), math.radians(deg))
    if opt.midpoint_deflection_max_m is not None:
        bounds["midpoint_deflection_max"] = (0.0, opt.midpoint_deflection_max_m ** 2)
    return bounds


def _basis(harmonics: int, nu: np.ndarray) -> np.ndarray:
    """Values of the current's basis functions at ``nu``: shape (len(nu), n_c)."""
    k = np.arange(1, harmonics + 1)
    return np.hstack([np.ones((nu.size, 1)), np.cos(np.outer(nu, k)), np.sin(np.outer(nu, k))])


class _Iterations(ca.Callback):
    """IPOPT's iteration callback: counts iterations and reports the iterate on the
    progress line (:mod:`tetherocp.progress`), objective in its physical unit and the
    largest constraint violation. Costs one pass over the constraints an iteration.

    Parameters
    ----------
    nw, ng : int
        Sizes of the NLP's unknowns and constraints.
    tr : Transcription
        Whose bounds and objective scale the report reads.
    """

    def __init__(self, nw: int, ng: int, tr: Transcription) -> None:
        ca.Callback.__init__(self)
        self.nw, self.ng, self.tr = nw, ng, tr
        self.task = None  # the progress task of the solve in progress, if any
        self.construct("optimal_current_iterations", {})

    def get_n_in(self):
        return ca.nlpsol_n_out()

    def get_n_out(self):
        return 1

    def get_name_in(self, i):
        return ca.nlpsol_out(i)

    def get_name_out(self, i):
        return "ret"

    def get_sparsity_in(self, i):
        name = ca.nlpsol_out(i)
        if name == "f":
            return ca.Sparsity.scalar()
        if name in ("x", "lam_x"):
            return ca.Sparsity.dense(self.nw)
        if name in ("g", "lam_g"):
            return ca.Sparsity.dense(self.ng)
        return ca.Sparsity(0, 0)

    def eval(self, arg):
        if self.task is not None:
            tr = self.tr
            f = float(arg[ca.nlpsol_out().index("f")])
            g = np.asarray(arg[ca.nlpsol_out().index("g")]).ravel()
            excess = np.maximum(tr.lbg - g, 0.0) + np.maximum(g - tr.ubg, 0.0)
            if tr.opt.objective == "libration":
                what = f"amplitude {math.degrees(f):.5g} deg"
            else:  # the objective is -F_y (drag) or F_y (thrust) over force_ref
                what = f"{tr.opt.objective} {-f * tr.force_ref:.6g} N"
            self.task.update(1, note=f"{what}, constraint violation "
                             f"{float(np.max(excess, initial=0.0)):.1e}")
        return [0]


class Transcription:
    """The NLP of one problem and node count (built once, solved from any start).

    Parameters
    ----------
    problem : Problem
        With an ``[optimize]`` table; its bound values may change later (:meth:`rebound`).
    nodes : int
        N.
    terms : tuple of int or None
        Columns of the full Fourier basis kept (0 first), None for all (:func:`basis_columns`).
    ipopt : tuple of (str, object)
        IPOPT options over :data:`IPOPT_OPTIONS` and the table's tol and max_iter.
    """

    def __init__(self, problem: Problem, nodes: int, terms: tuple[int, ...] | None,
                 ipopt: tuple):
        self.problem = problem
        opt = problem.optimize
        model = problem.model
        nx, n = model.nx, nodes
        self.nx, self.n = nx, n
        # K segments of degree N/K (K = 1: the global LGL polynomial of the orbit solver).
        grid = segmented_lgl(n, opt.segments, PERIOD)
        self.grid = grid
        self.nu = grid.nu
        h = grid.scale  # dν/dτ
        # d/dτ at nodes 1..N with X_0 ≡ X_N: dense for K = 1, block-banded for K > 1.
        d_per = grid.periodic_differentiation()
        # Quadrature of a periodic function on nodes 1..N: node 0's weight joins node N's.
        self.mean_weights = grid.mean_weights()
        nu_k = self.nu[1:]
        if opt.parametrization == "fourier":
            basis = _basis(opt.harmonics, nu_k)
            # c_full = expand @ c: the law's full coefficient vector from the free ones.
            cols = terms or tuple(range(basis.shape[1]))
            self.expand = np.eye(basis.shape[1])[:, cols]
            basis = basis[:, cols]
        else:
            basis = np.eye(n)
        self.basis = basis
        nc = basis.shape[1]
        self.nc = nc
        libration = opt.objective == "libration"

        xs, ns, us = ca.SX.sym("x", nx), ca.SX.sym("nu"), ca.SX.sym("u")
        f = model.rhs(xs, ns, us)
        node = ca.Function("opt_node", [xs, ns, us],
                           [f, ca.densify(ca.jacobian(f, xs)), ca.densify(ca.jacobian(f, us))])
        f_map = node.map("opt_node_map", "serial", n, [], [])
        lib = model.libration(xs)
        force = force_expression(problem, xs, ns, us)
        outputs = [lib[0], lib[1], force[1]]
        if opt.midpoint_deflection_max_m is not None:
            r_mid, r_tip = model.midpoint(xs), model.tip(xs)[0]
            # Squared: the distance itself has no derivative at a straight chain (the start
            # from a dumbbell orbit), its square is smooth.
            outputs.append(ca.sumsqr(ca.cross(r_mid, r_tip)) / ca.sumsqr(r_tip))
        path = ca.Function("opt_path", [xs, ns, us], [ca.vertcat(*outputs)]).map(n, "serial")

        z = ca.MX.sym("X", nx, n)
        c = ca.MX.sym("c", nc)
        bm = ca.DM(sps.csc_matrix(basis)) if opt.parametrization == "nodes" else ca.DM(basis)
        u_row = ca.mtimes(bm, c).T
        nu_row = ca.DM(nu_k).T
        fz, a_map, b_map = f_map(z, nu_row, u_row)
        r = ca.mtimes(z, ca.DM(d_per.T.tocsc())) - h * fz
        # Exact Jacobian assembled (see the module docstring).
        k_lin = ca.DM(sps.kron(d_per.tocsc(), sps.identity(nx), format="csc"))
        sp_a = ca.Sparsity.dense(nx, nx)
        blockdiag = ca.MX(ca.diagcat(*([sp_a] * n)), ca.vec(a_map))
        jac_z = k_lin - h * blockdiag
        spread = ca.DM(sps.csc_matrix(np.kron(basis, np.ones((nx, 1)))))
        jac_c = -h * ca.mtimes(ca.diag(ca.vec(b_map)), spread)
        r_out = ca.MX.sym("r_out", nx, n)
        jac_fun = ca.Function("jac_opt_g", [z, c, r_out], [jac_z, jac_c])
        g_fun = ca.Function("opt_g", [z, c], [r], {"custom_jacobian": jac_fun, "jac_penalty": 0})

        zz = ca.MX.sym("z", nx * n)
        extra = ca.MX.sym("s", 1 if libration else 0)
        zc = ca.vertcat(zz, c, extra)
        zmat = ca.reshape(zz, nx, n)
        u_nodes = ca.mtimes(bm, c)
        # The path outputs as symbols: every other constraint and the objective are linear
        # in them, which the Hessian below uses.
        out = ca.MX.sym("path", len(outputs), n)
        theta, phi, fy = out[0, :].T, out[1, :].T, out[2, :].T
        mean_fy = ca.dot(ca.DM(self.mean_weights), fy)
        mean_u = ca.dot(ca.DM(self.mean_weights), u_nodes)

        # Which groups exist is the NLP's structure; their bound values are set by rebound.
        groups: list[tuple[str, ca.MX]] = []
        dyn = ca.vec(g_fun(zmat, c))
        groups.append(("dynamics", dyn))
        if opt.parametrization == "fourier":
            groups.append(("current_limits", u_nodes))
        if opt.theta_max_deg is not None:
            groups.append(("theta_max", theta))
        if opt.phi_max_deg is not None:
            groups.append(("phi_max", phi))
        if opt.midpoint_deflection_max_m is not None:
            groups.append(("midpoint_deflection_max", out[3, :].T))
        if budget(problem, "mean_current_max") is not None:
            groups.append(("mean_current_max", mean_u))
        if budget(problem, "mean_current") is not None:
            groups.append(("mean_current", mean_u))
        if opt.min_drag_N is not None:
            groups.append(("min_drag", -mean_fy))
        if libration:
            groups.append(("amplitude_theta_upper", theta - extra))
            groups.append(("amplitude_theta_lower", theta + extra))
            groups.append(("amplitude_phi_upper", phi - extra))
            groups.append(("amplitude_phi_lower", phi + extra))
        self.groups = [(name, expr.size1()) for name, expr in groups]
        rows = sum(size for _, size in self.groups)
        self.lbg, self.ubg = np.empty(rows), np.empty(rows)
        self.rebound(problem)
        g_path = ca.vertcat(*[expr for _, expr in groups[1:]])

        # The force objective in units of the vertical tether's force at I_max, so that
        # IPOPT's tolerances mean the same for a 1 A and a 30 A tether.
        p = problem.params
        self.force_ref = max(self.limits[1] * amperes_per_unit(problem) * p.field_scale_T
                             * p.length_m, 1e-12)
        if opt.objective == "drag":
            obj = mean_fy / self.force_ref
        elif opt.objective == "thrust":
            obj = -mean_fy / self.force_ref
        else:
            obj = extra
        path_terms = ca.Function("opt_path_terms", [zc, out], [g_path, obj, mean_fy])
        g_path_z, obj_z, mean_fy = path_terms(zc, path(zmat, nu_row, u_row))
        g = ca.vertcat(dyn, g_path_z)
        nlp = {"x": zc, "f": obj_z, "g": g}
        self.nlp = nlp  # the NLP as CasADi takes it (its own AD Hessian checks ours)
        opts = {"print_time": False, "error_on_fail": False,
                "hess_lag": self._hessian(f, outputs, (xs, ns, us), path_terms, g.size1(),
                                          zc.size1(), bm, nu_row, h)}
        for key, val in {**IPOPT_OPTIONS, "tol": opt.tol, "max_iter": opt.max_iter,
                         **dict(ipopt)}.items():
            opts["ipopt." + key] = val
        # IPOPT calls it once per iteration: the progress line's count and objective.
        self.iterations = _Iterations(zc.size1(), g.size1(), self)
        opts["iteration_callback"] = self.iterations
        self.solver = ca.nlpsol("optimal_current", "ipopt", nlp, opts)
        self.diag = ca.Function("opt_diag", [zc], [mean_fy, mean_u, u_nodes, g])
        self.lbx = np.full(zc.size1(), -np.inf)
        self.ubx = np.full(zc.size1(), np.inf)
        if opt.parametrization == "nodes":
            self.lbx[nx * n: nx * n + nc], self.ubx[nx * n: nx * n + nc] = self.limits
        if libration:
            self.lbx[-1] = 0.0

    def _hessian(self, f, outputs, node_syms, path_terms, ng, nw, bm, nu_row, h):
        """The Lagrangian's Hessian, assembled from one SX Hessian per node.

        Its second-order terms are node-separable: the dynamics rows −h f(x_k, ν_k, u_k)
        and the path outputs (θ, φ, F_y, deflection) of node k depend on (x_k, u_k) only,
        and every other constraint and the objective are linear in the path outputs and
        in (z, c, s). So with μ_k = ∂(σ f_obj + λᵀ g)/∂path_k (constant) and
        ℓ_k = −h λ_dyn,kᵀ f_k + μ_kᵀ path_k, the Hessian is blockdiag_k ∇²_xx ℓ_k for
        the states, and ∇²_xu ℓ_k, ∇²_uu ℓ_k chained through u = B c for the current
        parameters; the epigraph variable s enters linearly. CasADi's own AD of the
        NLP gives the same matrix (tested).
        """
        nx, n, nc = self.nx, self.n, self.nc
        xs, ns, us = node_syms
        lam = ca.SX.sym("lam", nx)
        mu = ca.SX.sym("mu", len(outputs))
        ell = -h * ca.dot(lam, f) + ca.dot(mu, ca.vertcat(*outputs))
        hs = ca.hessian(ell, ca.vertcat(xs, us))[0]
        # The structural zeros of the node Hessian stay out of the KKT matrix (a denser
        # pattern only adds fill to its factorisation).
        blocks = (hs[:nx, :nx], hs[:nx, nx], ca.densify(hs[nx, nx]))
        node = ca.Function("opt_hess_node", [xs, ns, us, lam, mu], list(blocks))
        node_map = node.map("opt_hess_map", "serial", n, [], [])

        w = ca.MX.sym("w", nw)
        lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", ng)
        paths = ca.MX.sym("path", len(outputs), n)
        g_path, obj, _ = path_terms(w, paths)
        # Linear in the path outputs: the gradient does not depend on where it is taken.
        mu_fun = ca.Function("opt_path_mu", [w, paths, lam_f, lam_g], [ca.gradient(
            lam_f * obj + ca.dot(lam_g[nx * n:], g_path), paths)])
        mu_w = mu_fun(w, ca.DM.zeros(len(outputs), n), lam_f, lam_g)
        wc = w[nx * n: nx * n + nc]
        hxx, hxu, huu = node_map(ca.reshape(w[: nx * n], nx, n), nu_row, ca.mtimes(bm, wc).T,
                                 ca.reshape(lam_g[: nx * n], nx, n), mu_w)
        # A mapped output is the node blocks side by side: its nonzeros, block after block,
        # are those of the block diagonal.
        h_zz = ca.MX(ca.diagcat(*([blocks[0].sparsity()] * n)), hxx.nz[:])
        h_zu = ca.MX(ca.diagcat(*([blocks[1].sparsity()] * n)), hxu.nz[:])
        h_zc = ca.mtimes(h_zu, bm)
        h_cc = ca.mtimes(bm.T, ca.mtimes(ca.diag(huu.T), bm))
        ne = nw - nx * n - nc
        hess = ca.blockcat([[h_zz, h_zc, ca.MX(nx * n, ne)],
                            [h_zc.T, h_cc, ca.MX(nc, ne)],
                            [ca.MX(ne, nx * n), ca.MX(ne, nc), ca.MX(ne, ne)]])
        return ca.Function("opt_hess_l", [w, ca.MX.sym("p", 0), lam_f, lam_g],
                           [ca.triu(hess)], ["x", "p", "lam_f", "lam_g"], ["hess"])

    @property
    def opt(self) -> OptimizeSettings:
        """The ``[optimize]`` table of the problem the NLP was last bounded from."""
        return self.problem.optimize

    @property
    def limits(self) -> tuple[float, float]:
        """(u_min, u_max), the current limits in the law's unit."""
        return self.problem.current.limits

    def rebound(self, problem: Problem) -> None:
        """Take the bound values of ``problem`` (same structure): only lbg/ubg change.

        Parameters
        ----------
        problem : Problem
            A problem of the same structure (:func:`_structure`).
        """
        self.problem = problem
        bounds = _group_bounds(problem)
        i = 0
        for name, size in self.groups:
            self.lbg[i: i + size], self.ubg[i: i + size] = bounds[name]
            i += size

    def coefficients_from(self, u_values: np.ndarray) -> np.ndarray:
        """Least-squares current parameters c from the current at nodes 1..N.

        Parameters
        ----------
        u_values : numpy.ndarray, shape (N,)
            The current at nodes 1..N, in the model's control unit (ε̄ or A).

        Returns
        -------
        numpy.ndarray, shape (nc,)
            The free Fourier coefficients, or the node values, in the same unit.
        """
        c, *_ = np.linalg.lstsq(self.basis, u_values, rcond=None)
        return c

    def g_names(self) -> list[str]:
        """The group name of every constraint row.

        Returns
        -------
        list of str
            One name per row of ``g`` (``"dynamics"``, ``"theta_max"`` …), in row order.
        """
        return [name for name, size in self.groups for _ in range(size)]


#: Keys of [optimize] whose values enter only the constraint bounds (lbg/ubg), not the NLP.
_BOUND_KEYS = ("theta_max_deg", "phi_max_deg", "midpoint_deflection_max_m", "mean_current_max_A",
               "mean_current_max_eps", "mean_current_A", "mean_current_eps", "min_drag_N")
#: Transcriptions built, by structure (most recent last): a continuation or a grid of bounds
#: builds the NLP and its derivatives once.
_CACHE: dict = {}
_CACHE_SIZE = 2


def _structure(problem: Problem) -> tuple:
    """What the NLP is built from: the values of the tether, orbit and current tables and of
    ``[optimize]``, whose bounds count by their presence only (which groups exist is
    structure, their values are not)."""
    s = problem.settings
    opt = tuple((key, value is not None) if key in _BOUND_KEYS else (key, value)
                for key, value in s.optimize.frozen_items())
    return (s.tether.frozen_items(), s.orbit.frozen_items(), s.current.frozen_items(), opt)


def transcription(problem: Problem, nodes: int, terms: tuple[int, ...] | None,
                  ipopt: tuple) -> Transcription:
    """The NLP for this problem's structure, built once; its bounds set from ``problem``.

    Parameters
    ----------
    problem : Problem
        A problem with an ``[optimize]`` table.
    nodes : int
        N (:func:`node_count`).
    terms : tuple of int or None
        The Fourier columns kept (:func:`basis_columns`).
    ipopt : tuple of (str, object)
        IPOPT options over :data:`IPOPT_OPTIONS`, sorted (they are part of the cache key).

    Returns
    -------
    Transcription
        The cached NLP, rebounded to ``problem``, or a new one (the oldest of more than
        two is dropped).
    """
    key = (_structure(problem), nodes, terms, ipopt)
    tr = _CACHE.pop(key, None)
    if tr is None:
        tr = Transcription(problem, nodes, terms, ipopt)
    else:
        tr.rebound(problem)
    _CACHE[key] = tr
    while len(_CACHE) > _CACHE_SIZE:
        _CACHE.pop(next(iter(_CACHE)))
    return tr
