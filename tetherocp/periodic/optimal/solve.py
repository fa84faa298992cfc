"""The optimal periodic current: the solve, its start, and continuation in the bounds.

:func:`optimize` reads the problem's ``[optimize]`` table, builds (or reuses) its NLP
(:mod:`tetherocp.periodic.optimal.nlp`), starts IPOPT from an orbit and solves it. A
failure names the constraint group IPOPT left violated (:class:`OptimizeError`); a
success becomes an :class:`~tetherocp.periodic.optimal.files.OptimalOrbit`: the orbit at
the N + 1 global LGL nodes (a segmented optimum is evaluated there), its problem carrying
the optimal law as a ``fourier`` ``[current]`` table, with the active constraints and their
multipliers and, on request, its Floquet stability.

Start
-----
Without a guess the dumbbell starts cold, from the equilibrium (the exact orbit at zero
current) with a constant current in mid-range; the flexible model starts from the
fixed-law orbit of the problem's own law. An orbit of the same model, or a dumbbell orbit
for a flexible problem (the chain straight along the rod), starts it otherwise.

Trade-off
---------
:func:`bound_continuation` solves a sequence of tip-line bounds, each optimum started from
the previous one (continuation), and returns the mean force of each.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from tetherocp import progress
from tetherocp.collocation.lgl import lgl
from tetherocp.fourier import FourierSeries
from tetherocp.periodic.optimal.files import OptimalOrbit, Optimum
from tetherocp.periodic.optimal.force import along_track_force, amperes_per_unit, mean_force
from tetherocp.periodic.optimal.nlp import (
    Transcription,
    basis_columns,
    budget,
    node_count,
    optimize_table,
    transcription,
)
from tetherocp.periodic.orbit import PeriodicOrbit, compute_stability, load
from tetherocp.problem import Problem, ProblemError, parse_problem, to_toml

__all__ = ["OptimizeError", "bound_continuation", "global_residual", "optimize", "with_bounds"]

#: A constraint counts as active when within this of its bound (in its own unit, relative
#: to max(1, |bound|)).
ACTIVE_TOL = 1e-6

#: Order of the Fourier fit stored for the free-node parametrisation without ``harmonics``.
NODES_FIT_HARMONICS = 40


class OptimizeError(RuntimeError):
    """IPOPT found no optimum; the message names the constraint it could not satisfy."""


def _check_consistent(problem: Problem) -> None:
    """Contradictions visible without solving: they exit 1 like an infeasible NLP."""
    unit = "A" if problem.kind == "flexible" else "eps"
    u_min, u_max = problem.current.limits
    for what, value in (("mean current", budget(problem, "mean_current")),
                        ("mean-current budget", budget(problem, "mean_current_max"))):
        if value is None:
            continue
        if value > u_max * (1 + 1e-12) or (what == "mean current" and value < u_min):
            raise OptimizeError(
                f"{problem.name}: infeasible: the {what} {value:.6g} {unit} is outside the "
                f"current limits [{u_min:.6g}, {u_max:.6g}] {unit} (constraint "
                f"'{'mean_current' if what == 'mean current' else 'mean_current_max'}' with "
                "'current_limits')")


def _start(problem: Problem, tr: Transcription, guess):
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
        from tetherocp.periodic.orbit import solve as solve_orbit

        guess = solve_orbit(problem, nodes=tr.n, stability=())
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
        IPOPT options over :data:`~tetherocp.periodic.optimal.nlp.IPOPT_OPTIONS` and the
        table's ``tol``/``max_iter``, e.g.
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
    opt = optimize_table(problem)
    n = node_count(problem, nodes)
    cols = basis_columns(opt, terms)
    _check_consistent(problem)
    start = time.perf_counter()
    with progress.task(f"{problem.name}: building the NLP and its derivatives (N = {n})"):
        tr = transcription(problem, n, cols, tuple(sorted((ipopt_options or {}).items())))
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


def _violations(tr: Transcription, g: np.ndarray) -> dict[str, float]:
    """Largest violation of each constraint group (in the group's unit)."""
    excess = np.maximum(tr.lbg - g, 0.0) + np.maximum(g - tr.ubg, 0.0)
    out, i = {}, 0
    for name, size in tr.groups:
        out[name] = out.get(name, 0.0)
        out[name] = max(out[name], float(np.max(excess[i: i + size]))) if size else out[name]
        i += size
    return out


def _failure(problem: Problem, tr: Transcription, w: np.ndarray, status: str) -> str:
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
                         max_residual=residual, solver="ipopt", optimum=optimum,
                         collocation_segments=s.segments)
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


def _law_problem(problem: Problem, tr: Transcription, c: np.ndarray, u_nodes: np.ndarray):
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
        The bound b imposed as ``|θ| ≤ b`` and ``|φ| ≤ b``, deg, in continuation order.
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
