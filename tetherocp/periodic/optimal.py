"""Optimal periodic current: the LGL transcription as an optimal-control problem.

``optimize(problem)`` finds the current law I(ν) and the 2π-periodic libration orbit
together, on the same LGL nodes, models and differentiation matrix as
:func:`tetherocp.periodic.solve`, as one NLP solved by IPOPT with exact CasADi derivatives.
The problem file's ``[optimize]`` table (:class:`tetherocp.problem.OptimizeSettings`) states
the objective and the constraints.

Electrodynamic force on the system
----------------------------------
A tether element dl carrying the current I (flowing along dl, i.e. away from the main
satellite, the sign of the models' electrodynamic force) feels dF = I dl × B. The
models take the dipole field uniform over the tether (L ≪ R) and equal to its value at the main satellite,
B = (μ_m / R³) b(ν), b = (−2 sin(ϖ+ν) sin i, cos(ϖ+ν) sin i, cos i) in the orbital frame
(x radial, y along-track, z orbit normal; :func:`tetherocp.models.geometry.dipole_direction`).
With a uniform current the integral over the tether is that of dl alone:

* flexible chain: dl runs along the straight links, ∫ dl = Σ_j l_j e_j = r_tip, so
  F = I (μ_m/R³) r_tip × b — the force depends on the chain only through the tip vector;
* dumbbell: the same with r_tip = L e(θ, φ), and I = ε̄ / (f_e μ_m / (μ (m_s + m_t/3)))
  (the problem file's conversion).

This is the force on the whole system (main satellite, tether and subsatellite): the
flexible model hands each lumped mass half of each adjacent link's force, and the half of
link n at the main satellite acts on the main satellite. Its along-track component
F_y = I (μ_m/R³) (r_z b_x − r_x b_z) changes the semimajor axis (Gauss: da/dt = 2 F_y /
(m n_orbit) for a circular orbit). For the vertical tether (r = L x̂) F_y = −I (μ_m/R³) L
cos i: a positive current gives **F_y < 0, drag: deorbit** on a prograde orbit (the
passive bare tether's mode, since the motional EMF v × B drives the current upward); F_y >
0 is thrust (boost). The orbit average is F̄_y = (1/2π) ∫ F_y dν, by the LGL quadrature.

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

Trade-off
---------
:func:`bound_continuation` solves a sequence of tip-line bounds, each optimum started from
the previous one (continuation), and returns the mean force of each.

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
path terms, chained through u = B c (``_Transcription._hessian``). It equals CasADi's AD
of the whole NLP (tested), which cost about two thirds of the n = 8 optimum's time.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import casadi as ca
import numpy as np
import scipy.sparse as sps

from tetherocp import progress
from tetherocp.collocation.lgl import lgl
from tetherocp.collocation.segmented import segmented_lgl
from tetherocp.data import resolve
from tetherocp.fourier import FourierSeries
from tetherocp.h5attrs import COUNT, TEXT, label
from tetherocp.io import FileFormatError, open_h5, read_array
from tetherocp.models.geometry import dipole_direction
from tetherocp.periodic.orbit import (
    PERIOD,
    PeriodicOrbit,
    compute_stability,
    load,
    orbit_file,
)
from tetherocp.problem import OptimizeSettings, Problem, ProblemError, parse_problem, to_toml

__all__ = ["OptimalOrbit", "OptimizeError", "Optimum", "along_track_force", "amperes_per_unit",
           "bound_continuation", "load_optimum", "mean_force", "optimize", "with_bounds"]

#: IPOPT options unless the [optimize] table overrides tol / max_iter.
IPOPT_OPTIONS = {
    "print_level": 0,
    "sb": "yes",
    "mu_strategy": "adaptive",
    # METIS ordering was the fastest MUMPS ordering on the collocation KKT matrices.
    "mumps_pivot_order": 5,
}

#: A constraint counts as active when within this of its bound (in its own unit, relative
#: to max(1, |bound|)).
ACTIVE_TOL = 1e-6

#: Order of the Fourier fit stored for the free-node parametrisation without ``harmonics``.
NODES_FIT_HARMONICS = 40


class OptimizeError(RuntimeError):
    """IPOPT found no optimum; the message names the constraint it could not satisfy."""


def amperes_per_unit(problem: Problem) -> float:
    """Amperes per unit of the model's control (1 for the flexible tether).

    Parameters
    ----------
    problem : Problem
        The problem; the dumbbell's ε̄ = f_e I μ_m / (μ (m_s + m_t/3)).

    Returns
    -------
    float
        I / u, A (:attr:`tetherocp.problem.CurrentLaw.amperes_per_unit`).
    """
    return problem.current.amperes_per_unit


def _force_expression(problem: Problem, x, nu, u):
    """F = I (μ_m/R³) r_tip × b, N, as a CasADi expression (see the module docstring)."""
    p = problem.params
    r_tip = problem.model.tip(x)[0]
    b = dipole_direction(nu, p.inclination_rad, p.perigee_rad)
    return u * amperes_per_unit(problem) * p.field_scale_T * ca.cross(r_tip, b)


def along_track_force(problem: Problem, x, nu, u) -> np.ndarray:
    """The electrodynamic force on the system at states ``x``, N (orbital frame).

    Parameters
    ----------
    problem : Problem
        The problem (model and field geometry).
    x : array_like, shape (K, nx)
        States.
    nu : array_like, shape (K,)
        True anomaly, rad.
    u : array_like, shape (K,)
        Control in the model's unit (ε̄ or A).

    Returns
    -------
    numpy.ndarray, shape (K, 3)
        F = I (μ_m/R³) r_tip × b; column 1 (y) is the along-track force, negative = drag.
    """
    xs = ca.SX.sym("x", problem.model.nx)
    ns, us = ca.SX.sym("nu"), ca.SX.sym("u")
    fn = ca.Function("force", [xs, ns, us], [_force_expression(problem, xs, ns, us)])
    x = np.atleast_2d(np.asarray(x, dtype=float))
    nu = np.atleast_1d(np.asarray(nu, dtype=float))
    u = np.broadcast_to(np.asarray(u, dtype=float), nu.shape)
    return np.asarray(fn.map(nu.size)(x.T, nu[None, :], u[None, :])).T


@dataclass
class Optimum:
    """What the optimiser found, beside the orbit.

    Attributes
    ----------
    objective : str
        ``"drag"``, ``"thrust"`` or ``"libration"``.
    objective_value : float
        Mean drag −F̄_y (N), mean thrust F̄_y (N) or the amplitude (deg), by objective.
    mean_force_N : float
        F̄_y, the orbit-averaged along-track force, N (negative: deorbit).
    mean_current_A : float
        (1/2π) ∫ I dν, A.
    parametrization : str
        ``"fourier"`` or ``"nodes"``.
    harmonics : int
        K of the stored law.
    current_table : str
        The optimal law as a problem file's ``[current]`` table (TOML).
    force_N : numpy.ndarray, shape (N + 1, 3)
        Electrodynamic force on the system at the nodes, N.
    constraints : list of dict
        The active constraints: ``name``, ``node`` (the NLP's node, of ``nlp_nu``; −1 for a
        scalar one), ``bound``
        (``"lower"``/``"upper"``/``"equality"``), ``value``, ``limit`` and ``multiplier``
        (the KKT multiplier in the sign convention that makes an inequality's ≥ 0).
    lam_g : numpy.ndarray
        IPOPT's constraint multipliers (CasADi's sign: > 0 at an upper bound).
    lam_x : numpy.ndarray
        Multipliers of the unknowns' simple bounds.
    g_names : list of str
        The constraint group of each entry of ``lam_g``.
    status : str
        IPOPT's return status.
    iterations : int
        IPOPT iterations.
    solve_seconds : float
        Wall time of the NLP (build and solve), s.
    source_text : str
        The problem text as given (with the law it started from).
    segments : int
        K, the LGL segments of the NLP's transcription (1: the orbit's own global nodes).
    nlp_nu : numpy.ndarray, shape (N + 1,)
        The NLP's nodes, rad: the orbit's nodes for K = 1, the segments' nodes otherwise.
        The ``node`` of a constraint row counts these.
    nlp_residual : float
        Largest dynamics residual of the NLP at its own nodes (per unit of the segments'
        τ, i.e. of the orbit's for K = 1).
    """

    objective: str
    objective_value: float
    mean_force_N: float
    mean_current_A: float
    parametrization: str
    harmonics: int
    current_table: str
    force_N: np.ndarray
    constraints: list = field(default_factory=list)
    lam_g: np.ndarray = field(default_factory=lambda: np.zeros(0))
    lam_x: np.ndarray = field(default_factory=lambda: np.zeros(0))
    g_names: list = field(default_factory=list)
    status: str = ""
    iterations: int = 0
    solve_seconds: float = 0.0
    source_text: str = ""
    segments: int = 1
    nlp_nu: np.ndarray = field(default_factory=lambda: np.zeros(0))
    nlp_residual: float = 0.0


@dataclass
class OptimalOrbit(PeriodicOrbit):
    """A periodic orbit whose problem carries the optimal ``fourier`` law, with the optimum.

    The fields of :class:`~tetherocp.periodic.orbit.PeriodicOrbit`, then ``optimum``.

    Attributes
    ----------
    problem : Problem
        The problem with the optimal law as its ``[current]`` table.
    nu : numpy.ndarray, shape (N + 1,)
        True anomaly at the orbit's global LGL nodes, rad (also for ``segments`` > 1,
        whose optimum is evaluated there).
    tau : numpy.ndarray, shape (N + 1,)
        Those LGL nodes on [−1, 1] (nondimensional), ν = π (τ + 1).
    x : numpy.ndarray, shape (N + 1, nx)
        States at the nodes in the models' order ``[q; q']``: angles in rad, their rates
        in rad per unit ν; x[0] = x[N].
    current : numpy.ndarray, shape (N + 1,)
        Optimal control at the nodes, in the model's unit (the dimensionless ε̄ for the
        dumbbell, A for the flexible tether).
    status : str
        IPOPT's return status (e.g. ``"Solve_Succeeded"``).
    iterations : int
        IPOPT iterations.
    solve_seconds : float
        Wall time of the NLP (build and solve), s.
    max_residual : float
        Largest residual of the global collocation at the nodes, in state units per unit
        τ; for ``segments`` > 1 what interpolating the segments' optimum there loses (the
        NLP's own residual is ``optimum.nlp_residual``).
    solver : str
        ``"ipopt"``.
    stability : dict of str to Stability
        Floquet stability by method (the ``stability`` methods of :func:`optimize`,
        ``"collocation"`` first when present); empty when none was asked for.
    optimum : Optimum or None
        The objective, active constraints and multipliers.
    """

    optimum: Optimum | None = None

    def save(self, path: str | Path) -> Path:
        """Write the orbit and its optimum to ``path`` atomically.

        Parameters
        ----------
        path : str or pathlib.Path
            Output HDF5 file (:func:`save_optimum`).

        Returns
        -------
        pathlib.Path
            The file written.
        """
        return save_optimum(self, path)


# --------------------------------------------------------------------------- settings
def _optimize_table(problem: Problem) -> OptimizeSettings:
    """The problem's ``[optimize]`` table; a problem without one cannot be optimised."""
    if problem.optimize is None:
        raise ProblemError(f"{problem.source}: no [optimize] table; 'tetherocp optimize' needs "
                           "one (see problems/optimize_*.toml)")
    return problem.optimize


def _nodes(problem: Problem, nodes: int | None) -> int:
    """N: ``nodes``, else the table's; a multiple of its segments, at least 2 per segment."""
    opt = _optimize_table(problem)
    n, segments = int(nodes or opt.nodes), opt.segments
    if n % segments or n // segments < 2:
        raise ProblemError(f"{problem.source}: nodes = {n} is not allowed with [optimize] "
                           f"segments = {segments}; expected a multiple of segments, at "
                           "least 2 per segment")
    return n


def _terms(terms, harmonics: int) -> tuple[int, ...] | None:
    """Columns of the basis (1, cos ν … cos Kν, sin ν … sin Kν) that ``terms`` keeps."""
    if terms is None:
        return None
    cols = [0]
    for term in terms:
        kind, k = str(term)[:3], str(term)[3:]
        if kind not in ("cos", "sin") or not k.isdigit() or not 1 <= int(k) <= harmonics:
            raise ValueError(f"term {term!r}: expected 'cos<k>' or 'sin<k>' with 1 <= k <= "
                             f"harmonics = {harmonics}")
        cols.append(int(k) if kind == "cos" else harmonics + int(k))
    return tuple(sorted(set(cols)))


def _no_terms(terms):
    if terms is not None:
        raise ValueError("terms restrict a Fourier law: they need parametrization = 'fourier'")
    return None


def _budget(problem: Problem, stem: str) -> float | None:
    """The ``[optimize]`` mean-current budget ``stem`` in the law's unit, or None.

    The table gives it in the unit of ``[current]`` (the problem refuses the other one):
    the dumbbell's amperes become ε̄.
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
    mean_eq = _budget(problem, "mean_current")
    bounds = {
        "dynamics": (0.0, 0.0),
        "current_limits": problem.current.limits,
        "mean_current_max": (-np.inf, _budget(problem, "mean_current_max")),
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


def _check_consistent(problem: Problem) -> None:
    """Contradictions visible without solving: they exit 1 like an infeasible NLP."""
    unit = "A" if problem.kind == "flexible" else "eps"
    u_min, u_max = problem.current.limits
    for what, value in (("mean current", _budget(problem, "mean_current")),
                        ("mean-current budget", _budget(problem, "mean_current_max"))):
        if value is None:
            continue
        if value > u_max * (1 + 1e-12) or (what == "mean current" and value < u_min):
            raise OptimizeError(
                f"{problem.name}: infeasible: the {what} {value:.6g} {unit} is outside the "
                f"current limits [{u_min:.6g}, {u_max:.6g}] {unit} (constraint "
                f"'{'mean_current' if what == 'mean current' else 'mean_current_max'}' with "
                "'current_limits')")


# --------------------------------------------------------------------------- the NLP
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
    tr : _Transcription
        Whose bounds and objective scale the report reads.
    """

    def __init__(self, nw: int, ng: int, tr: _Transcription) -> None:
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


class _Transcription:
    """The NLP of one problem and node count (built once, solved from any start).

    Parameters
    ----------
    problem : Problem
        With an ``[optimize]`` table; its bound values may change later (:meth:`rebound`).
    nodes : int
        N.
    terms : tuple of int or None
        Columns of the full Fourier basis kept (0 first), None for all (:func:`_terms`).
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
        force = _force_expression(problem, xs, ns, us)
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
        if _budget(problem, "mean_current_max") is not None:
            groups.append(("mean_current_max", mean_u))
        if _budget(problem, "mean_current") is not None:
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
        """Least-squares current parameters c from the current at nodes 1..N."""
        c, *_ = np.linalg.lstsq(self.basis, u_values, rcond=None)
        return c

    def g_names(self) -> list[str]:
        """The group name of every constraint row."""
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


def _transcription(problem: Problem, nodes: int, terms: tuple[int, ...] | None,
                   ipopt: tuple) -> _Transcription:
    """The NLP for this problem's structure, built once; its bounds set from ``problem``."""
    key = (_structure(problem), nodes, terms, ipopt)
    tr = _CACHE.pop(key, None)
    if tr is None:
        tr = _Transcription(problem, nodes, terms, ipopt)
    else:
        tr.rebound(problem)
    _CACHE[key] = tr
    while len(_CACHE) > _CACHE_SIZE:
        _CACHE.pop(next(iter(_CACHE)))
    return tr


# --------------------------------------------------------------------------- start
def _start(problem: Problem, tr: _Transcription, guess):
    """States (N + 1, nx) and node currents (N,) to start from."""
    nx, nu = tr.nx, tr.nu
    mid = 0.5 * (tr.limits[0] + tr.limits[1])
    if guess is None and problem.kind == "dumbbell":
        # Cold start: the equilibrium (the exact orbit at zero current) and a constant
        # current in mid-range; IPOPT finds the orbit and the law together.
        return np.zeros((nu.size, nx)), np.full(tr.n, mid)
    if guess is None:
        # The flexible model: the fixed-law orbit of the problem's own law (Newton-GMRES,
        # well under a second), whose current is then the start of the law.
        from tetherocp.periodic.orbit import solve

        guess = solve(problem, nodes=tr.n, stability=())
    if isinstance(guess, str | Path):
        # An optimum's file is an orbit file: its orbit and law are all a start needs.
        guess = load(guess)
    if not isinstance(guess, PeriodicOrbit):
        raise ValueError("guess must be None, a PeriodicOrbit or an orbit file")
    x = guess.interpolate(nu)
    u = guess.problem.current.values(nu[1:]) * amperes_per_unit(guess.problem) \
        / amperes_per_unit(problem)
    if guess.x.shape[1] == nx:
        return x, u
    if guess.problem.kind == "dumbbell" or guess.x.shape[1] == 4:
        # A dumbbell orbit starts a flexible chain straight along the rod: every segment at
        # the rod's angles and rates.
        n = nx // 4
        return np.repeat(x, n, axis=1).reshape(nu.size, 4, n).reshape(nu.size, nx), u
    raise ProblemError(f"guess orbit has {guess.x.shape[1]} states; this problem needs {nx}")


# --------------------------------------------------------------------------- solve
def optimize(problem: Problem, nodes: int | None = None, guess=None,
             stability: tuple[str, ...] = ("collocation", "integration"),
             terms=None, ipopt_options: dict | None = None) -> OptimalOrbit:
    """Optimal periodic current and its orbit for a problem with an ``[optimize]`` table.

    Parameters
    ----------
    problem : Problem
        Dumbbell or flexible problem with ``[optimize]`` and ``[current] max_A``/``max_eps``.
    nodes : int, optional
        N (default: ``[optimize] nodes``, 150); a multiple of ``[optimize] segments``.
    guess : None, PeriodicOrbit, OptimalOrbit or path, optional
        Start: None is a cold start for the dumbbell and the fixed-law orbit for the
        flexible model; an orbit (file) of the same model, or a dumbbell orbit for a
        flexible problem (the chain starts straight along the rod, the law is converted to
        amperes).
    stability : tuple of str
        Monodromy methods for the Floquet multipliers (as :func:`tetherocp.periodic.solve`).
    terms : sequence of str, optional
        Restrict the Fourier law to the mean and these terms, ``"cos<k>"`` or ``"sin<k>"``
        (k ≤ ``harmonics``): ``("sin2",)`` is the paper's family mean + amplitude sin 2ν.
        Default: every term up to ``harmonics``.
    ipopt_options : dict, optional
        IPOPT options over :data:`IPOPT_OPTIONS` and the table's ``tol``/``max_iter``, e.g.
        ``{"hessian_approximation": "limited-memory"}`` (see the README's benchmark).

    Returns
    -------
    OptimalOrbit
        Its ``problem`` carries the optimal ``fourier`` law (``problem.text`` is a problem
        file with it), its ``optimum`` the objective, active constraints and multipliers.

    Raises
    ------
    OptimizeError
        If IPOPT does not converge; the message names the constraint group with the largest
        violation at its last iterate.
    ProblemError
        If the problem has no ``[optimize]`` table, or ``[optimize] segments`` does not
        divide N.
    """
    opt = _optimize_table(problem)
    n = _nodes(problem, nodes)
    cols = _terms(terms, opt.harmonics) if opt.parametrization == "fourier" else _no_terms(terms)
    _check_consistent(problem)
    start = time.perf_counter()
    with progress.task(f"{problem.name}: building the NLP and its derivatives (N = {n})"):
        tr = _transcription(problem, n, cols, tuple(sorted((ipopt_options or {}).items())))
    x0, u0 = _start(problem, tr, guess)
    z0 = x0[1:].copy()
    z0[-1] = 0.5 * (x0[0] + x0[-1])
    c0 = tr.coefficients_from(np.clip(u0, *tr.limits))
    w0 = [z0.ravel(), c0]
    if opt.objective == "libration":
        lib = np.asarray(problem.model.libration.map(tr.n + 1)(x0.T))
        w0.append([max(float(np.max(np.abs(lib[:2]))), 1e-3)])
    with progress.task(f"{problem.name}: IPOPT (N = {tr.n}, {tr.nx * tr.n + tr.nc} "
                       "unknowns)", unit="iteration", delay=0.0) as task:
        tr.iterations.task = task
        try:
            sol = tr.solver(x0=np.concatenate(w0), lbg=tr.lbg, ubg=tr.ubg, lbx=tr.lbx,
                            ubx=tr.ubx)
        finally:
            tr.iterations.task = None
    stats = tr.solver.stats()
    status = str(stats.get("return_status", "unknown"))
    w = np.asarray(sol["x"]).ravel()
    seconds = time.perf_counter() - start
    if not stats.get("success", False):
        raise OptimizeError(_failure(problem, tr, w, status))
    return _optimal_orbit(problem, tr, w, sol, status, int(stats.get("iter_count", 0)),
                          seconds, stability)


def _violations(tr: _Transcription, g: np.ndarray) -> dict[str, float]:
    """Largest violation of each constraint group (in the group's unit)."""
    excess = np.maximum(tr.lbg - g, 0.0) + np.maximum(g - tr.ubg, 0.0)
    out, i = {}, 0
    for name, size in tr.groups:
        out[name] = out.get(name, 0.0)
        out[name] = max(out[name], float(np.max(excess[i: i + size]))) if size else out[name]
        i += size
    return out


def _failure(problem: Problem, tr: _Transcription, w: np.ndarray, status: str) -> str:
    g = np.asarray(tr.diag(w)[3]).ravel()
    viol = _violations(tr, g)
    # Bounds on the unknowns (the free node currents) are kept by IPOPT; the groups are
    # what it may fail to satisfy. The dynamics residual is in rad per unit ν, the others
    # in their own units: report the group that is violated, dynamics last (a failed
    # bound drags the orbit off its dynamics, not the other way round).
    bad = [name for name, v in viol.items() if v > 1e-6 and name != "dynamics"]
    if not bad and viol.get("dynamics", 0.0) > 1e-6:
        bad = ["dynamics"]
    words = {"dynamics": "the periodic dynamics (collocation)", "current_limits":
             "the current limits", "theta_max": "|theta| <= theta_max_deg",
             "phi_max": "|phi| <= phi_max_deg", "midpoint_deflection_max":
             "the midpoint deflection bound", "mean_current_max": "the mean-current budget",
             "mean_current": "the required mean current", "min_drag": "min_drag_N"}
    if bad:
        # Every group IPOPT left violated, worst first: an infeasible pair (a libration
        # bound and a required mean current) shows up as one of them traded for the other.
        bad.sort(key=lambda k: -viol[k])
        what = "; ".join(f"constraint '{k}' ({words.get(k, k)}) violated by {viol[k]:.3g}"
                         for k in bad)
    else:
        what = "no constraint violated at the last iterate (the optimum was not reached)"
    infeasible = "infeasible" if "Infeasible" in status else "not solved"
    return f"{problem.name}: {infeasible}: IPOPT {status}; {what}"


def _optimal_orbit(problem, tr, w, sol, status, iterations, seconds, stability):
    nx, n, s = tr.nx, tr.n, tr.opt
    z = w[: nx * n].reshape(n, nx)
    c = w[nx * n: nx * n + tr.nc]
    x = np.vstack([z[-1:], z])
    mean_fy, mean_u, u_nodes, g = (np.asarray(v).ravel() for v in tr.diag(w))
    u_nodes = np.concatenate([u_nodes[-1:], u_nodes])
    law_problem, table, harmonics = _law_problem(problem, tr, c, u_nodes)
    lib = np.asarray(problem.model.libration.map(n + 1)(x.T))
    amplitude = float(np.degrees(np.max(np.abs(lib[:2]))))
    value = {"drag": -float(mean_fy[0]), "thrust": float(mean_fy[0]),
             "libration": amplitude}[s.objective]
    nlp_residual = float(np.max(np.abs(g[: nx * n])))
    nu, tau, residual = tr.nu.copy(), lgl(n).tau, nlp_residual
    if s.segments > 1:
        # A PeriodicOrbit (its interpolant, both monodromy methods, the orbit file) lives
        # on the global LGL nodes of the same N: the segments' polynomials are evaluated
        # there, and the orbit's residual is that of the global collocation at those
        # nodes, which measures what the interpolation loses.
        nu = np.pi * (tau + 1.0)
        x = tr.grid.interpolate(x, nu)
        u_nodes = (law_problem.current.values(nu) if s.parametrization == "fourier"
                   else tr.grid.interpolate(u_nodes, nu))
        residual = global_residual(problem, x, u_nodes)
    force = along_track_force(problem, x, nu, u_nodes)
    lam_g = np.asarray(sol["lam_g"]).ravel()
    lam_x = np.asarray(sol["lam_x"]).ravel()
    optimum = Optimum(
        objective=s.objective, objective_value=value, mean_force_N=float(mean_fy[0]),
        mean_current_A=float(mean_u[0]) * amperes_per_unit(problem),
        parametrization=s.parametrization, harmonics=harmonics, current_table=table,
        force_N=force, constraints=_active(tr, g, lam_g, w, lam_x), lam_g=lam_g,
        lam_x=lam_x, g_names=tr.g_names(), status=status, iterations=iterations,
        solve_seconds=seconds, source_text=problem.text, segments=s.segments,
        nlp_nu=tr.nu.copy(), nlp_residual=nlp_residual,
    )
    orbit = OptimalOrbit(problem=law_problem, nu=nu, tau=tau, x=x, current=u_nodes,
                         status=status, iterations=iterations, solve_seconds=seconds,
                         max_residual=residual, solver="ipopt", optimum=optimum)
    if stability:
        orbit.stability = compute_stability(orbit, methods=stability)
    return orbit


def global_residual(problem: Problem, x: np.ndarray, u: np.ndarray) -> float:
    """Largest residual of the global LGL collocation of an orbit given at its LGL nodes.

    Parameters
    ----------
    problem : Problem
        The problem (its model's right-hand side).
    x : numpy.ndarray, shape (N + 1, nx)
        States at the N + 1 LGL nodes ν = π (τ + 1), x[0] = x[N].
    u : numpy.ndarray, shape (N + 1,)
        Control at the nodes, in the model's unit.

    Returns
    -------
    float
        max |D x − π f(x, ν, u)| over nodes 1..N (the rows the orbit solver collocates),
        in state units per unit τ: what the orbit solver's residual would be at these
        states.
    """
    grid = lgl(x.shape[0] - 1)
    nu = np.pi * (grid.tau + 1.0)
    f = np.asarray(problem.model.rhs.map(nu.size)(x.T, nu[None, :], u[None, :])).T
    return float(np.max(np.abs(grid.D[1:] @ x - np.pi * f[1:])))


def _active(tr, g, lam_g, w, lam_x) -> list[dict]:
    """Active inequality and equality constraints with KKT multipliers (≥ 0 when valid)."""
    out = []
    i = 0
    for name, size in tr.groups:
        if name == "dynamics":
            i += size
            continue
        for j in range(size):
            lo, hi, v, lam = tr.lbg[i + j], tr.ubg[i + j], g[i + j], lam_g[i + j]
            node = j + 1 if size == tr.n else -1
            if lo == hi:
                out.append({"name": name, "node": node, "bound": "equality", "value": v,
                            "limit": hi, "multiplier": lam})
            elif np.isfinite(hi) and abs(v - hi) <= ACTIVE_TOL * max(1.0, abs(hi)):
                out.append({"name": name, "node": node, "bound": "upper", "value": v,
                            "limit": hi, "multiplier": lam})
            elif np.isfinite(lo) and abs(v - lo) <= ACTIVE_TOL * max(1.0, abs(lo)):
                out.append({"name": name, "node": node, "bound": "lower", "value": v,
                            "limit": lo, "multiplier": -lam})
        i += size
    start = tr.nx * tr.n
    u_min, u_max = tr.limits
    for j in range(tr.nc if tr.opt.parametrization == "nodes" else 0):
        v = w[start + j]
        for bound, limit, sign in (("upper", u_max, 1.0), ("lower", u_min, -1.0)):
            if abs(v - limit) <= ACTIVE_TOL * max(1.0, abs(limit)):
                out.append({"name": "current_limits", "node": j + 1, "bound": bound,
                            "value": v, "limit": limit, "multiplier": sign * lam_x[start + j]})
    return out


def _law_problem(problem: Problem, tr: _Transcription, c: np.ndarray, u_nodes: np.ndarray):
    """The problem with the optimal law as its ``[current]`` table, and that table."""
    s = tr.opt
    if s.parametrization == "fourier":
        k = s.harmonics
        c = tr.expand @ c
        a0, a, b = c[0], c[1: k + 1], c[k + 1:]
    else:
        k = s.harmonics or NODES_FIT_HARMONICS
        # Fit to the node polynomial on a uniform grid (the law is that polynomial).
        m = 4 * max(k, tr.n) + 1
        nu_u = 2 * np.pi * np.arange(m) / m
        vals = tr.grid.interpolate(u_nodes, nu_u)
        series = FourierSeries.fit(vals, harmonics=k, rtol=0.0)
        a0, a, b = series.a[0], series.a[1:], series.b[1:]
        k = series.harmonics
    current = problem.settings.current
    unit, factor = problem.current.file_unit, problem.current.file_units_per_unit
    table = {"law": "fourier", f"mean_{unit}": float(a0 * factor),
             f"cos_{unit}": [float(v * factor) for v in a],
             f"sin_{unit}": [float(v * factor) for v in b]}
    for key in ("min_A", "max_A", "min_eps", "max_eps", "current_factor"):
        if key in current:
            table[key] = current[key]
    data = problem.settings.to_data()
    data["current"] = table
    if problem.name:
        data["name"] = problem.name
    text = to_toml(data)
    law_problem = parse_problem(text, source=f"{problem.source} (optimal law)")
    law_problem = replace(law_problem, name=problem.name)
    lines = [f"{key} = {_toml(value)}" for key, value in table.items()]
    return law_problem, "[current]\n" + "\n".join(lines) + "\n", int(k)


def _toml(v) -> str:
    from tetherocp.problem import _toml_value

    return _toml_value(v)


# --------------------------------------------------------------------------- files
def save_optimum(orbit: OptimalOrbit, path: str | Path) -> Path:
    """Write an :class:`OptimalOrbit` atomically: the orbit schema plus ``/optimum``.

    Parameters
    ----------
    orbit : OptimalOrbit
        The optimal orbit.
    path : str or pathlib.Path
        Output HDF5 file.

    Returns
    -------
    pathlib.Path
        The file written.
    """
    path = Path(path)
    opt = orbit.optimum
    with orbit_file(orbit, path) as f:
        g = f.create_group("optimum")
        for key in ("objective", "parametrization", "current_table", "status", "source_text"):
            g.attrs[key] = getattr(opt, key)
        g.attrs["objective_unit"] = "deg" if opt.objective == "libration" else "N"
        for key in ("objective_value", "mean_force_N", "mean_current_A", "solve_seconds",
                    "nlp_residual"):
            g.attrs[key] = float(getattr(opt, key))
        for key in ("harmonics", "iterations", "segments"):
            g.attrs[key] = int(getattr(opt, key))
        current = "1 (eps)" if orbit.problem.kind == "dumbbell" else "A"
        # Constraint rows are in their group's own unit: rad for the tip-line angles, the
        # current's unit for limits and means, m^2 for the squared midpoint deflection, N
        # for the drag, rad per unit nu for the dynamics residuals.
        own = (f"each row in its constraint's unit (rad: angles; {current}: current; m^2: "
               "squared midpoint deflection; N: drag; rad per unit true anomaly: dynamics)")
        per = ("objective per unit of the constraint: the objective is scaled by the "
               "vertical tether's force at I_max (see optimal.py)")
        label(g.create_dataset("nlp_nu", data=opt.nlp_nu), "rad",
              note="true anomaly of the NLP's nodes")
        label(g.create_dataset("force_N", data=opt.force_N), "N", ["F_x_N", "F_y_N", "F_z_N"],
              note="electrodynamic force on the system at the orbit's nodes")
        label(g.create_dataset("lam_g", data=opt.lam_g), per,
              note="IPOPT's constraint multipliers, one per row of g_names")
        label(g.create_dataset("lam_x", data=opt.lam_x), per,
              note="IPOPT's bound multipliers of the unknowns")
        label(g.create_dataset("g_names", data=np.array(opt.g_names, dtype=h5_str())), TEXT,
              note="the constraint group of each row")
        act = g.create_group("active")
        rows = opt.constraints
        label(act.create_dataset("name", data=np.array([r["name"] for r in rows],
                                                       dtype=h5_str())), TEXT)
        label(act.create_dataset("bound", data=np.array([r["bound"] for r in rows],
                                                        dtype=h5_str())), TEXT,
              note="upper, lower or equality")
        label(act.create_dataset("node", data=np.array([r["node"] for r in rows], dtype=int)),
              COUNT, note="NLP node index (1 ... N), -1 for a constraint on the whole orbit")
        for key in ("value", "limit"):
            label(act.create_dataset(key, data=np.array([r[key] for r in rows], dtype=float)),
                  own)
        label(act.create_dataset("multiplier", data=np.array([r["multiplier"] for r in rows],
                                                             dtype=float)), per,
              note=">= 0 at a valid optimum")
    return path


def h5_str():
    """The HDF5 variable-length UTF-8 string type."""
    import h5py

    return h5py.string_dtype()


def load_optimum(path: str | Path) -> OptimalOrbit:
    """Read an orbit file written by :func:`save_optimum`.

    Parameters
    ----------
    path : str or pathlib.Path
        The HDF5 file, or the name of a shipped one (``"optimal_dumbbell_fig8"``).

    Returns
    -------
    OptimalOrbit
        The orbit, its problem and stored stability, with its :class:`Optimum` read from
        ``/optimum``.

    Raises
    ------
    FileFormatError
        If it is no orbit file or has no valid ``/optimum`` group.
    """
    path = resolve(path, "orbit")
    orbit = load(path)
    with open_h5(path, "tetherocp.orbit") as f:
        if "optimum" not in f:
            raise FileFormatError(f"{path}: no /optimum group (not written by 'tetherocp "
                                  "optimize')")
        g = f["optimum"]
        m = orbit.nodes

        def text(key):
            v = g.attrs.get(key, "")
            return v.decode() if isinstance(v, bytes) else str(v)

        def strings(group, key):
            return [s.decode() if isinstance(s, bytes) else str(s) for s in group[key][()]]

        act = g["active"]
        names = strings(act, "name")
        k = len(names)
        bounds = strings(act, "bound")
        cols = {key: read_array(act, key, path, (k,), "fiu") for key in
                ("node", "value", "limit", "multiplier")}
        rows = [{"name": names[i], "node": int(cols["node"][i]), "bound": bounds[i],
                 "value": float(cols["value"][i]), "limit": float(cols["limit"][i]),
                 "multiplier": float(cols["multiplier"][i])} for i in range(k)]
        optimum = Optimum(
            objective=text("objective"), objective_value=float(g.attrs["objective_value"]),
            mean_force_N=float(g.attrs["mean_force_N"]),
            mean_current_A=float(g.attrs["mean_current_A"]),
            parametrization=text("parametrization"), harmonics=int(g.attrs["harmonics"]),
            current_table=text("current_table"),
            force_N=read_array(g, "force_N", path, (m, 3), "f", finite=True),
            constraints=rows, lam_g=read_array(g, "lam_g", path, None, "f"),
            lam_x=read_array(g, "lam_x", path, None, "f"), g_names=strings(g, "g_names"),
            status=text("status"), iterations=int(g.attrs["iterations"]),
            solve_seconds=float(g.attrs["solve_seconds"]), source_text=text("source_text"),
            # Files written before segmented transcriptions: the orbit's own nodes.
            segments=int(g.attrs.get("segments", 1)),
            nlp_nu=(read_array(g, "nlp_nu", path, (m,), "f", finite=True) if "nlp_nu" in g
                    else orbit.nu.copy()),
            nlp_residual=float(g.attrs.get("nlp_residual", orbit.max_residual)),
        )
    fields = {k: getattr(orbit, k) for k in PeriodicOrbit.__dataclass_fields__}
    return OptimalOrbit(**fields, optimum=optimum)


# --------------------------------------------------------------------------- trade-off
def mean_force(orbit: PeriodicOrbit, samples: int = 512) -> float:
    """Orbit-averaged along-track force F̄_y of an orbit under its own law, N.

    By the trapezoid rule on a uniform grid of the interpolated orbit (spectrally accurate
    for a smooth periodic integrand), so it does not share the NLP's LGL quadrature: the
    same number for a fixed-law orbit and an optimum.

    Parameters
    ----------
    orbit : PeriodicOrbit
        Any orbit (fixed-law or optimal); its problem's law gives the current.
    samples : int
        Points of the uniform grid over one period.

    Returns
    -------
    float
        F̄_y, N (negative: drag, deorbit).
    """
    nu = 2 * np.pi * np.arange(samples) / samples
    force = along_track_force(orbit.problem, orbit.interpolate(nu), nu,
                              orbit.problem.current.values(nu))
    return float(np.mean(force[:, 1]))


def with_bounds(problem: Problem, **keys) -> Problem:
    """The problem with ``[optimize]`` keys set (e.g. ``theta_max_deg=10.0``), re-validated.

    Parameters
    ----------
    problem : Problem
        A problem with an ``[optimize]`` table.
    **keys
        ``[optimize]`` keys and their values (units as in the key names).

    Returns
    -------
    Problem
        Validated like a file (:meth:`tetherocp.problem.Problem.with_values`).
    """
    return problem.with_values({f"optimize.{key}": value for key, value in keys.items()})


def bound_continuation(text: str, bounds_deg, nodes: int | None = None,
                       out_dir: str | None = None) -> list[dict]:
    """Optimal orbits along a sequence of tip-line bounds, each started from the previous.

    Parameters
    ----------
    text : str
        A problem file's TOML text with an ``[optimize]`` table (text, so the call can be
        shipped to another process).
    bounds_deg : sequence of float
        The bound b imposed as |θ| ≤ b and |φ| ≤ b, deg, in continuation order.
    nodes : int, optional
        N (default: the table's).
    out_dir : str, optional
        If given, each optimum is written there as ``bound_<b>.h5``.

    Returns
    -------
    list of dict
        One per bound: ``bound_deg``, ``status``, ``mean_force_N`` (F̄_y, :func:`mean_force`),
        ``mean_current_A``, ``in_plane_deg``, ``out_of_plane_deg``, ``max_mu``
        (collocation), ``iterations``, ``seconds`` (the NLP's wall time), ``path``. A point
        IPOPT could not solve has status ``"failed: ..."`` and NaN values; the next point
        starts from the last solved one.
    """
    base = parse_problem(text)
    guess, rows = None, []
    for bound in bounds_deg:
        problem = with_bounds(base, theta_max_deg=float(bound), phi_max_deg=float(bound))
        row = {"bound_deg": float(bound), "path": ""}
        try:
            orbit = optimize(problem, nodes=nodes, guess=guess, stability=("collocation",))
        except OptimizeError as exc:
            nan = float("nan")
            row.update(status=f"failed: {exc}", mean_force_N=nan, mean_current_A=nan,
                       in_plane_deg=nan, out_of_plane_deg=nan, max_mu=nan, iterations=0,
                       seconds=nan)
            rows.append(row)
            continue
        guess = orbit
        row.update(status=orbit.status, mean_force_N=mean_force(orbit),
                   mean_current_A=orbit.optimum.mean_current_A, **orbit.amplitudes_deg(),
                   max_mu=orbit.max_multiplier, iterations=orbit.optimum.iterations,
                   seconds=orbit.optimum.solve_seconds)
        if out_dir is not None:
            row["path"] = str(orbit.save(Path(out_dir) / f"bound_{bound:g}.h5"))
        rows.append(row)
    return rows
