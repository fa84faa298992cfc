"""Continuation of forced periodic orbits in one problem parameter.

Two methods:

* ``"natural"``: the parameter λ steps from its value to the target; each orbit is solved
  by the collocation solver from a secant prediction of the previous two. Cheap, but it
  cannot pass a fold (where the orbit turns back in λ).
* ``"arclength"``: pseudo-arclength continuation (Keller): the unknowns are the orbit and λ
  together, advanced along the branch's tangent by a step in arclength and corrected by
  Newton on the collocation equations bordered by the arclength condition, so folds are
  followed around. Its Newton step solves a dense bordered system of size N·nx + 1.

At every point the Floquet multipliers are computed; between consecutive points the branch
is searched for (a) the largest ``|μ|`` crossing 1 (stability change) and (b) a fold (λ reverses
direction along the arclength, or a real multiplier passes through +1), each located by
bisection on the arclength/parameter between the bracketing points.

A branch is stored in HDF5 (schema ``tetherocp.branch/1``): per point the parameter, the
multipliers, max ``|μ|``, the libration amplitudes and the orbit states at the nodes.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.linalg as sla

from tetherocp import progress as progress_messages
from tetherocp.collocation.floquet import floquet_multipliers
from tetherocp.h5attrs import (
    DIMENSIONLESS,
    TEXT,
    label,
    mark_frame,
    state_unit,
    state_units,
    unit_of_name,
)
from tetherocp.io import FileFormatError, atomic_h5, open_h5, read_array
from tetherocp.periodic.family import family_parameters, parameter_index
from tetherocp.periodic.orbit import (
    PERIOD,
    PeriodicOrbit,
    SolveError,
    collocation_for,
    compute_stability,
    solve,
)
from tetherocp.problem import Problem, ProblemError, parse_problem

BRANCH_SCHEMA = "tetherocp.branch/1"


@dataclass
class BranchPoint:
    """One orbit of a branch.

    Attributes
    ----------
    value : float
        Parameter value, in the key's unit.
    x : numpy.ndarray
        Orbit states at the nodes, (N+1, nx).
    multipliers : numpy.ndarray
        Floquet multipliers (complex, by decreasing modulus).
    amplitude_in_deg, amplitude_out_deg : float
        Peak tip-line angles, deg.
    """

    value: float
    x: np.ndarray
    multipliers: np.ndarray
    amplitude_in_deg: float
    amplitude_out_deg: float

    @property
    def max_modulus(self) -> float:
        """Largest ``|μ|``."""
        return float(np.max(np.abs(self.multipliers)))


@dataclass
class Event:
    """A located event on the branch: ``"stability"`` (max ``|μ|`` = 1) or ``"fold"``.

    Attributes
    ----------
    kind : str
        ``"stability"`` or ``"fold"``.
    value : float
        Parameter value where it was located, in the key's unit.
    max_modulus : float
        Largest ``|μ|`` of the orbit there.
    between : tuple of int
        Indices of the branch points it lies between.
    """

    kind: str
    value: float
    max_modulus: float
    between: tuple[int, int]


@dataclass
class Branch:
    """A continued branch of periodic orbits.

    Attributes
    ----------
    problem : Problem
        The problem at the branch's start.
    key : str
        The continued parameter (``"current.mean_eps"`` …).
    method : str
        ``"natural"`` or ``"arclength"``.
    nodes : int
        Polynomial degree N of every orbit.
    points : list of BranchPoint
        The orbits, in the order they were found.
    events : list of Event
        Stability changes and folds located on the branch.
    seconds : float
        Wall time of the continuation, s.
    """

    problem: Problem
    key: str
    method: str
    nodes: int
    points: list[BranchPoint] = field(default_factory=list)
    events: list[Event] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def values(self) -> np.ndarray:
        """Parameter values of the points."""
        return np.array([pt.value for pt in self.points])

    @property
    def max_moduli(self) -> np.ndarray:
        """max ``|μ|`` of the points."""
        return np.array([pt.max_modulus for pt in self.points])

    def print_summary(self) -> None:
        """Print the branch as a table with its events."""
        print(f"branch of {self.problem.name} in {self.key} ({self.method}, N = {self.nodes - 1}, "
              f"{len(self.points)} points, {self.seconds:.1f} s)")
        print(f"  {'value':>12} {'max |mu|':>12} {'in-plane deg':>13} {'out-of-plane deg':>17}")
        for pt in self.points:
            print(f"  {pt.value:12.6g} {pt.max_modulus:12.8f} {pt.amplitude_in_deg:13.4f} "
                  f"{pt.amplitude_out_deg:17.4f}")
        for ev in self.events:
            print(f"  {ev.kind} at {self.key} = {ev.value:.8g} (max |mu| = {ev.max_modulus:.6f}, "
                  f"between points {ev.between[0]} and {ev.between[1]})")
        if not self.events:
            print("  no stability change or fold on this branch")

    def save(self, path: str | Path) -> Path:
        """Write the branch atomically.

        Parameters
        ----------
        path : str or pathlib.Path
            Output HDF5 file (schema ``tetherocp.branch/1``).

        Returns
        -------
        pathlib.Path
            ``path``.
        """
        return save_branch(self, path)


def _point(problem: Problem, nodes: int, value: float, x: np.ndarray, key: str) -> BranchPoint:
    """Multipliers and amplitudes of an orbit on the branch."""
    prob = problem.with_value(key, value)
    colloc = collocation_for(prob, nodes - 1)
    law = prob.current
    orbit = PeriodicOrbit(prob, colloc.nu, colloc.grid.tau, x,
                          law.values(colloc.nu),
                          "Solve_Succeeded", 0, 0.0, 0.0)
    stab = compute_stability(orbit, colloc, methods=("collocation",))["collocation"]
    amp = orbit.amplitudes_deg()
    return BranchPoint(float(value), x, stab.multipliers, amp["in_plane_deg"], amp["out_of_plane_deg"])


def continue_orbit(problem: Problem, key: str, to: float, steps: int = 20, nodes: int = 150,
                   method: str = "natural", guess=None, locate: bool = True,
                   progress: bool = False) -> Branch:
    """Continue the problem's periodic orbit in parameter ``key`` up to ``to``.

    Parameters
    ----------
    problem : Problem
        Start of the branch (its own value of ``key``).
    key : str
        ``current.mean_A``, ``current.amplitude_A``, ``current.mean_eps``,
        ``current.amplitude_eps``, ``orbit.inclination_deg`` or ``orbit.perigee_deg``.
    to : float
        Target value, in the key's unit.
    steps : int
        Number of steps. Natural: equal steps to ``to``. Arclength: where the branch moves
        in the parameter the points are the same round values start + k (to − start) /
        steps (the corrector holds the parameter there); near a fold the steps follow the
        arclength; a step that would pass ``to`` is shortened to end exactly there.
    nodes : int
        Polynomial degree N.
    method : str
        ``"natural"`` or ``"arclength"``.
    guess : optional
        Initial guess for the first orbit (see :func:`tetherocp.periodic.orbit.solve`).
    locate : bool
        Locate stability changes and folds by bisection.
    progress : bool
        Show on stderr a bar of the points and what is being computed
        (:mod:`tetherocp.progress`).

    Returns
    -------
    Branch
        The orbits found, with their multipliers and the located events.

    Raises
    ------
    ProblemError
        For an unknown key or a bad target.
    SolveError
        If the first orbit cannot be found; later failures end the branch early.
    """
    with progress_messages.enabled(progress):
        return _continue(problem, key, to, steps, nodes, method, guess, locate, progress)


def _continue(problem, key, to, steps, nodes, method, guess, locate, progress) -> Branch:
    if method not in ("natural", "arclength"):
        raise ProblemError(f"continuation method must be 'natural' or 'arclength', got {method!r}")
    if steps < 1:
        raise ProblemError(f"steps must be >= 1, got {steps}")
    index, factor = parameter_index(problem, key)
    start_value = float(problem.value(key))
    if not np.isfinite(to) or to == start_value:
        raise ProblemError(f"--to must be finite and differ from the start {key} = {start_value}")
    problem.with_value(key, to)  # validate the target (e.g. inclination within [0, 180])
    t0 = time.perf_counter()
    first = solve(problem, nodes=nodes, guess=guess, stability=())
    branch = Branch(problem, key, method, nodes + 1)
    colloc = collocation_for(problem, nodes)
    p0 = family_parameters(problem)

    def params(value):
        p = p0.copy()
        p[index] = value * factor
        return p

    params.derivative = np.zeros_like(p0)  # dp/dλ
    params.derivative[index] = factor

    with progress_messages.task(f"continue {key} to {to:g} ({method})", total=steps,
                                unit="points", delay=0.0) as bar:
        if method == "natural":
            xs, vals = _natural(colloc, params, first.x, start_value, to, steps, bar)
        else:
            xs, vals = _arclength(colloc, params, first.x, start_value, to, steps, bar)
    with progress_messages.task(f"continue {key}: Floquet multipliers of the points",
                                total=len(xs), unit="points") as task:
        for x, v in zip(xs, vals, strict=True):
            branch.points.append(_point(problem, nodes + 1, v, x, key))
            task.update(1)
    if locate:
        with progress_messages.task(f"continue {key}: locating stability changes and folds"):
            branch.events = _locate_events(branch, colloc, params)
    branch.seconds = time.perf_counter() - t0
    return branch


def _natural(colloc, params, x0, start, to, steps, bar):
    values = np.linspace(start, to, steps + 1)
    xs, vals = [x0], [start]
    for v in values[1:]:
        guess = xs[-1] if len(xs) < 2 else xs[-1] + (xs[-1] - xs[-2]) * (
            (v - vals[-1]) / (vals[-1] - vals[-2]))
        res = colloc.solve(guess, params(v))
        if not res.success:
            res = colloc.solve(xs[-1], params(v))
        if not res.success:
            break
        xs.append(res.x)
        vals.append(float(v))
        bar.update(1, note=f"last point at {vals[-1]:.6g}")
    return xs, vals


def _bordered_newton(colloc, params, z, lam, tangent, z_prev, lam_prev, ds, tol=1e-10, iters=12,
                     bar=None):
    """Correct (z, λ) onto the branch with the arclength condition; None if it fails.

    ``bar`` (a progress task) hears of every iteration: a dense step of a flexible orbit
    takes seconds.
    """
    for it in range(iters):
        if bar is not None:
            bar.set_note(f"correcting the point, Newton iteration {it + 1}")
        r, jz, jp = colloc.linearization(colloc.nodes_from(z), params(lam))
        jl = jp @ params.derivative
        g = tangent[:-1] @ (z - z_prev).ravel() + tangent[-1] * (lam - lam_prev) - ds
        big = np.zeros((r.size + 1, r.size + 1))
        big[:-1, :-1] = jz
        big[:-1, -1] = jl
        big[-1] = tangent
        delta = sla.solve(big, -np.concatenate([r.ravel(), [g]]))
        z = z + delta[:-1].reshape(z.shape)
        lam = lam + delta[-1]
        if np.max(np.abs(delta)) < tol:
            return z, lam
    return None


def _tangent(colloc, params, z, lam, previous=None):
    """Unit tangent of the branch at (z, λ), oriented like ``previous``."""
    _, jz, jp = colloc.linearization(colloc.nodes_from(z), params(lam))
    jl = jp @ params.derivative
    # Null vector of [J_z  J_λ]: solve J_z dz = −J_λ with dλ = 1, then normalise.
    dz = sla.solve(jz, -jl)
    t = np.concatenate([dz, [1.0]])
    t /= np.linalg.norm(t)
    if previous is not None and t @ previous < 0:
        t = -t
    return t


def _arclength(colloc, params, x0, start, to, steps, bar):
    """Pseudo-arclength continuation whose points fall on the round values of λ.

    The points are λ_k = start + k (to − start) / steps where the branch moves in λ: the
    predictor follows the tangent to λ_k and the corrector holds λ = λ_k (the bordered
    system with the row e_λ). Where the branch turns (a λ-step would be much longer in
    arclength than the current step, near a fold), the step is a plain arclength step
    and λ lands where the branch takes it. The last point is λ = to exactly: a step that
    would pass it is shortened to end there.
    """
    z = colloc.unknowns_from(x0)
    lam = start
    direction = np.sign(to - start)
    grid = (to - start) / steps
    t = _tangent(colloc, params, z, lam)
    if np.sign(t[-1]) != direction:
        t = -t
    # Arclength in the unknowns' norm; the first step advances λ by (to − start)/steps.
    ds = ds0 = abs(grid) / max(abs(t[-1]), 1e-12)
    e_lam = np.zeros_like(t)
    e_lam[-1] = 1.0
    xs, vals = [x0], [start]
    for _ in range(10 * steps):
        target = _next_round(lam, start, to, grid, np.sign(t[-1]))
        out = None
        if target is not None and abs(target - lam) <= _ROUND_STEP_SLACK * ds * abs(t[-1]):
            # A λ-step: predictor along the tangent to λ = target, corrector at that λ.
            ds_l = (target - lam) / t[-1]
            out = _bordered_newton(colloc, params, z + ds_l * t[:-1].reshape(z.shape), target,
                                   e_lam, z, lam, target - lam, bar=bar)
            if out is not None:
                out = (out[0], target)  # exactly: the corrector holds λ to round-off
        if out is None:
            out = _bordered_newton(colloc, params, z + ds * t[:-1].reshape(z.shape),
                                   lam + ds * t[-1], t, z, lam, ds, bar=bar)
            if out is not None and (out[1] - to) * direction > 0 and (lam - to) * direction < 0:
                # Past the target: shorten the step to end at λ = to.
                ds_l = (to - lam) / t[-1] if t[-1] * direction > 0 else ds
                out = _bordered_newton(colloc, params, z + ds_l * t[:-1].reshape(z.shape), to,
                                       e_lam, z, lam, to - lam, bar=bar)
                if out is not None:
                    out = (out[0], float(to))
        if out is None:
            ds *= 0.5
            if ds < 1e-6 * abs(to - start):
                break
            continue
        z, lam = out
        ds = min(2.0 * ds, ds0)  # a step that was halved grows back after a success
        xs.append(colloc.nodes_from(z))
        vals.append(float(lam))
        bar.update(1, note=f"last point at {vals[-1]:.6g}")
        if lam == to or (lam - to) * direction > 0 or len(xs) > steps * 10:
            break
        t = _tangent(colloc, params, z, lam, previous=t)
    return xs, vals


#: A λ-step to the next round value is taken when its arclength is at most this many times
#: the current arclength step; beyond it the branch is turning (near a fold), where a fixed
#: λ has no nearby solution or a singular Jacobian.
_ROUND_STEP_SLACK = 1.5


def _next_round(lam: float, start: float, to: float, grid: float, moving: float) -> float | None:
    """The next value start + k·grid beyond λ in the direction the branch moves, clipped to
    ``to``; None when that direction leads away from the interval's far end."""
    if moving == 0 or moving != np.sign(to - start):
        return None  # moving back towards the start: no round target ahead
    k = (lam - start) / grid
    nxt = math.floor(k + 1e-9) + 1  # grid > 0 or < 0 alike: k grows along the direction
    value = start + nxt * grid
    if (value - to) * np.sign(grid) >= -1e-12 * max(1.0, abs(to)):
        return float(to)
    return float(value)


def _locate_events(branch: Branch, colloc, params) -> list[Event]:
    """Bisection between points for max |μ| = 1 and folds."""
    events = []
    pts = branch.points
    vals = branch.values
    for i in range(len(pts) - 1):
        a, b = pts[i], pts[i + 1]
        if _unstable(a.max_modulus) != _unstable(b.max_modulus):
            events.append(_bisect_stability(colloc, params, a, b, (i, i + 1)))
        if 0 < i < len(pts) - 1 and (vals[i] - vals[i - 1]) * (vals[i + 1] - vals[i]) < 0:
            events.append(Event("fold", float(vals[i]), pts[i].max_modulus, (i - 1, i + 1)))
    return events


#: max |μ| above 1 + this counts as unstable. Multipliers of these forced, volume-preserving
#: systems come in pairs μ, 1/μ, so on the stable side they sit on the unit circle and max
#: |μ| equals 1 to round-off; the margin keeps that round-off from reading as instability.
UNSTABLE_MARGIN = 1e-6


def _unstable(max_modulus: float) -> bool:
    return max_modulus > 1.0 + UNSTABLE_MARGIN


def _bisect_stability(colloc, params, a: BranchPoint, b: BranchPoint, between) -> Event:
    lo, hi = (a, b)
    x_lo = lo.x
    v_lo, v_hi = lo.value, hi.value
    unstable_lo = _unstable(lo.max_modulus)
    mid_mod = np.nan
    for _ in range(30):
        v_mid = 0.5 * (v_lo + v_hi)
        res = colloc.solve(x_lo, params(v_mid))
        if not res.success:
            break
        mid_mod = float(np.max(np.abs(floquet_multipliers(colloc.monodromy(res.x, params(v_mid))))))
        if _unstable(mid_mod) == unstable_lo:
            v_lo, x_lo = v_mid, res.x
        else:
            v_hi = v_mid
        if abs(v_hi - v_lo) < 1e-9 * max(1.0, abs(v_mid)):
            break
    return Event("stability", 0.5 * (v_lo + v_hi), mid_mod, between)


def save_branch(branch: Branch, path: str | Path) -> Path:
    """Write ``branch`` atomically (schema ``tetherocp.branch/1``).

    Parameters
    ----------
    branch : Branch
        From :func:`continue_orbit`.
    path : str or pathlib.Path
        The HDF5 file to write.

    Returns
    -------
    pathlib.Path
        ``path``.
    """
    names = branch.problem.model.state_names
    unit = unit_of_name(branch.key)
    with atomic_h5(path, BRANCH_SCHEMA, branch.problem.text) as f:
        f.attrs["key"] = branch.key
        f.attrs["method"] = branch.method
        f.attrs["nodes"] = branch.nodes
        f.attrs["seconds"] = branch.seconds
        f.attrs["problem_name"] = branch.problem.name
        mark_frame(f)
        g = f.create_group("branch")
        label(g.create_dataset("value", data=branch.values), unit, key=branch.key,
              note="the continued parameter at each point")
        label(g.create_dataset("max_multiplier", data=branch.max_moduli), DIMENSIONLESS,
              note="largest Floquet multiplier modulus of each point")
        mults = np.array([pt.multipliers for pt in branch.points])
        label(g.create_dataset("multipliers", data=mults), DIMENSIONLESS,
              [f"mu_{i + 1}" for i in range(mults.shape[1])], rows="points",
              note="Floquet multipliers of each point (complex)")
        label(g.create_dataset("amplitude_in_plane_deg",
                               data=[pt.amplitude_in_deg for pt in branch.points]), "deg")
        label(g.create_dataset("amplitude_out_of_plane_deg",
                               data=[pt.amplitude_out_deg for pt in branch.points]), "deg")
        label(g.create_dataset("x", data=np.array([pt.x for pt in branch.points]),
                               compression="gzip"), state_unit(), names,
              column_units=state_units(names), axes=["point", "LGL node", "state"],
              note="each point's orbit at its nodes")
        e = f.create_group("events")
        label(e.create_dataset("kind", data=[ev.kind for ev in branch.events] or [""]), TEXT,
              note="'stability' (max |mu| crosses 1) or 'fold'")
        label(e.create_dataset("value", data=[ev.value for ev in branch.events] or [np.nan]),
              unit, key=branch.key)
        label(e.create_dataset("max_multiplier",
                               data=[ev.max_modulus for ev in branch.events] or [np.nan]),
              DIMENSIONLESS)
        e.attrs["count"] = len(branch.events)
    return Path(path)


def load_branch(path: str | Path) -> Branch:
    """Read a branch file.

    Parameters
    ----------
    path : str or pathlib.Path
        An HDF5 file written by :func:`save_branch`.

    Returns
    -------
    Branch
        The points, their multipliers and the located events.
    """
    with open_h5(path, "tetherocp.branch") as f:
        for key in ("problem", "key", "method", "nodes", "seconds"):
            if key not in f.attrs:
                raise FileFormatError(f"{path}: branch file without the '{key}' attribute")
        if "branch" not in f or "events" not in f:
            raise FileFormatError(f"{path}: branch file without its /branch and /events groups")
        problem = parse_problem(str(f.attrs["problem"]), source=f"{path}:problem")
        nodes, nx = int(f.attrs["nodes"]), problem.model.nx
        g, e = f["branch"], f["events"]
        # Shapes are checked against the file's own problem before anything is read.
        value = read_array(g, "value", path, (None,), finite=True)
        m = value.size
        x = read_array(g, "x", path, (m, nodes, nx), finite=True)  # "nodes" counts the points
        mult = read_array(g, "multipliers", path, (m, nx), kinds="fc")
        a_in = read_array(g, "amplitude_in_plane_deg", path, (m,))
        a_out = read_array(g, "amplitude_out_of_plane_deg", path, (m,))
        branch = Branch(problem, str(f.attrs["key"]), str(f.attrs["method"]), nodes,
                        seconds=float(f.attrs["seconds"]))
        for i, v in enumerate(value):
            branch.points.append(BranchPoint(float(v), x[i], mult[i], float(a_in[i]),
                                             float(a_out[i])))
        count = int(e.attrs.get("count", -1))
        if count < 0:
            raise FileFormatError(f"{path}: /events without its 'count' attribute")
        if count:
            kinds = e["kind"][()] if "kind" in e else None
            if kinds is None or len(kinds) != count:
                raise FileFormatError(f"{path}: /events/kind does not hold {count} events")
            ev_value = read_array(e, "value", path, (count,))
            ev_mu = read_array(e, "max_multiplier", path, (count,))
            for i in range(count):
                kind = kinds[i].decode() if isinstance(kinds[i], bytes) else str(kinds[i])
                branch.events.append(Event(kind, float(ev_value[i]), float(ev_mu[i]), (-1, -1)))
    return branch


__all__ = ["Branch", "BranchPoint", "Event", "continue_orbit", "load_branch", "save_branch",
           "PERIOD", "SolveError"]
