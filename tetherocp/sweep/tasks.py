"""What a worker runs: one scenario, or one row of a stability chart.

Tasks take and return plain data only (paths, keys, numbers, strings, NumPy arrays), so
they travel to any Dask worker and nothing but the finished numbers comes back. The worker
rebuilds the scenario or problem from its file (checking that the file is the one the sweep
was defined with) and applies the run's settings.

Per process, the base scenario or problem is cached, so its symbolic model (a cached
property of the problem) is built once per worker rather than once per run.
"""

from __future__ import annotations

import hashlib
import math
import os
import socket
import time
from pathlib import Path

import numpy as np

from tetherocp.problem import PROBLEM_TABLES, Problem, ProblemError, load_problem

_BASES: dict[tuple[str, str], object] = {}
_REFERENCES: dict[tuple[str, str], object] = {}
_MAX_REFERENCES = 32

#: Chart metrics, in the order they are stored.
CHART_METRICS = ("max_multiplier", "in_plane_deg", "out_of_plane_deg", "iterations",
                 "solve_seconds", "max_residual")


def worker_name() -> str:
    """``host:pid`` of this process (stored per run, to see where it ran).

    Returns
    -------
    str
        ``"host:pid"``.
    """
    return f"{socket.gethostname()}:{os.getpid()}"


def _checked_text(path: str, sha256: str, what: str) -> None:
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise ProblemError(f"{path}: cannot read the {what} file on this worker ({exc}); "
                           "workers must see the same files as the client") from None
    if hashlib.sha256(text.encode("utf-8")).hexdigest() != sha256:
        raise ProblemError(f"{path}: the {what} file differs from the one the sweep was "
                           "defined with (changed during the sweep, or another file system)")


_CHECKED_FILES: set[tuple[str, str]] = set()


def checked_reference(path: str, sha256: str) -> None:
    """Check (once per process) that the reference orbit is the one the sweep was defined
    with: a replaced reference would mix two references in one table.

    Parameters
    ----------
    path : str
        The file.
    sha256 : str
        Its sha256 (hex) when the sweep was defined; empty: not checked.
    """
    from tetherocp.sweep.spec import file_sha256

    if not sha256 or (path, sha256) in _CHECKED_FILES:
        return
    try:
        digest = file_sha256(path)
    except OSError as exc:
        raise ProblemError(f"{path}: cannot read the reference orbit on this worker ({exc}); "
                           "workers must see the same files as the client") from None
    if digest != sha256:
        raise ProblemError(f"{path}: the reference orbit differs from the one the sweep was "
                           "defined with (replaced during the sweep, or another file system)")
    _CHECKED_FILES.add((path, sha256))


def base_scenario(path: str, sha256: str):
    """The base scenario of a sweep, loaded once per process.

    Parameters
    ----------
    path : str
        The file.
    sha256 : str
        The sha256 (hex) of its text when the sweep was defined; the file must still
        have it.

    Returns
    -------
    Scenario
        The scenario (cached per path and digest).
    """
    from tetherocp.scenario import load_scenario

    key = (path, sha256)
    if key not in _BASES:
        _checked_text(path, sha256, "scenario")
        _BASES[key] = load_scenario(path)
    return _BASES[key]


def base_problem(path: str, sha256: str) -> Problem:
    """The base problem of a chart, loaded once per process.

    Parameters
    ----------
    path : str
        The file.
    sha256 : str
        The sha256 (hex) of its text when the sweep was defined; the file must still
        have it.

    Returns
    -------
    Problem
        The problem (cached per path and digest).
    """
    key = (path, sha256)
    if key not in _BASES:
        _checked_text(path, sha256, "problem")
        _BASES[key] = load_problem(path)
    return _BASES[key]


def apply_settings(scenario, settings):
    """Apply ``[key, value]`` pairs to a scenario (problem tables change its problem).

    Parameters
    ----------
    scenario : Scenario
        The base scenario.
    settings : list of (str, value)
        ``["table.key", value]`` pairs of one run.

    Returns
    -------
    scenario : Scenario
        The changed scenario.
    problem_settings : list of (str, value)
        The settings that changed the problem.
    """
    problem_settings = [(k, v) for k, v in settings if k.partition(".")[0] in PROBLEM_TABLES]
    return scenario.with_values(settings), problem_settings


def resolved_reference(scenario, problem_settings):
    """The scenario's reference orbit re-solved for a changed problem.

    A stored reference belongs to the base problem; when a sweep changes the current or the
    orbit, the run needs the periodic orbit of its own problem. It is solved at the stored
    orbit's node count, warm-started from the stored orbit (from the equilibrium, with the
    current homotopy, if that fails), and cached per process.

    Parameters
    ----------
    scenario : Scenario
        The run's scenario (its ``reference_path`` names the stored orbit).
    problem_settings : list of (str, value)
        The run's settings that change the problem.

    Returns
    -------
    tetherocp.periodic.PeriodicOrbit
        The orbit of the changed problem, without stability.

    Raises
    ------
    tetherocp.periodic.orbit.SolveError
        If the orbit is not found (the run is then recorded as failed).
    """
    from tetherocp.periodic.orbit import SolveError, load, solve

    path = str(scenario.reference_path)
    stored = load(path)
    problem = stored.problem
    for key, value in problem_settings:
        # The reference keeps its own discretisation (its n may differ from the truth's).
        if key != "tether.segments":
            problem = problem.with_value(key, value)
    key = (path, problem.text)
    if key not in _REFERENCES:
        try:
            orbit = solve(problem, nodes=stored.nodes - 1, guess=stored, stability=())
        except SolveError:
            orbit = solve(problem, nodes=stored.nodes - 1, guess=None, stability=())
        if len(_REFERENCES) >= _MAX_REFERENCES:
            _REFERENCES.pop(next(iter(_REFERENCES)))
        _REFERENCES[key] = orbit
    return _REFERENCES[key]


def trace_arrays(result) -> dict[str, np.ndarray]:
    """The datasets of a run file (:func:`tetherocp.simulation.runfile.run_arrays`) as a
    dictionary ``{"group/name": array}``.

    Parameters
    ----------
    result : tetherocp.simulation.RunResult
        The run.

    Returns
    -------
    dict of str to numpy.ndarray
        The run's datasets by HDF5 path, in the run file's units.
    """
    from tetherocp.simulation.runfile import run_arrays

    return run_arrays(result)


def _orbit_trace_attrs(problem) -> dict[str, dict]:
    """Units and columns of a chart point's orbit trace (as in an orbit file)."""
    from tetherocp.h5attrs import DIMENSIONLESS, state_unit, state_units

    names = list(problem.model.state_names)
    return {"nu": {"unit": "rad"}, "tau": {"unit": DIMENSIONLESS},
            "x": {"unit": state_unit(), "columns": names, "column_units": state_units(names)},
            "current": {"unit": "1 (eps)" if problem.kind == "dumbbell" else "A"},
            "multipliers": {"unit": DIMENSIONLESS, "note": "Floquet multipliers (complex)"}}


def _error_text(exc: BaseException) -> str:
    text = f"{type(exc).__name__}: {exc}"
    return text if len(text) <= 2000 else text[:1997] + "..."


def run_one(spec: dict) -> dict:
    """Run one scenario of a sweep.

    Parameters
    ----------
    spec : dict
        From :meth:`tetherocp.sweep.spec.Sweep.run_spec`: ``index``, ``scenario_path``,
        ``scenario_sha256``, ``settings`` (``[key, value]`` pairs), ``traces``,
        ``backend``.

    Returns
    -------
    dict
        ``index``, ``status`` (``"ok"``, ``"diverged"`` or ``"failed"``), ``error`` (the
        divergence, or the exception type and
        message, or ``""``), ``seed`` (the run's ``run.seed``), ``metrics`` (name to float),
        ``wall_seconds`` (build and run, s), ``worker`` and ``traces`` (name to array, or
        None). A run that raises is returned as failed rather than raising, so one diverged
        tether never stops a sweep.
    """
    from tetherocp.simulation import run_scenario

    start = time.perf_counter()
    out = {"index": int(spec["index"]), "status": "ok", "error": "", "seed": -1,
           "metrics": {}, "traces": None, "worker": worker_name()}
    # Outside the try: a worker that cannot read the sweep's files fails every run alike,
    # which must stop the sweep rather than fill the table with failures.
    base = base_scenario(spec["scenario_path"], spec["scenario_sha256"])
    checked_reference(spec.get("reference_path", ""), spec.get("reference_sha256", ""))
    try:
        scenario, problem_settings = apply_settings(base, spec["settings"])
        out["seed"] = int(scenario.run.seed)
        reference = None
        if problem_settings and scenario.reference_path is not None:
            reference = resolved_reference(scenario, problem_settings)
        result = run_scenario(scenario, reference=reference, backend=spec.get("backend", "vm"))
        out["metrics"] = {k: float(v) for k, v in result.metrics.items()}
        if result.status != "ok":  # stopped at its first non-finite or out-of-bounds value
            d = result.divergence
            out["status"] = result.status
            out["error"] = f"{d['stage']} at step {d['step']}: {d['reason']}"
        if spec.get("traces"):
            from tetherocp.simulation.runfile import run_attrs

            out["traces"] = trace_arrays(result)
            out["trace_attrs"] = run_attrs(result)
    except Exception as exc:  # noqa: BLE001 - any failure of one run is recorded, not fatal
        out["status"] = "failed"
        out["error"] = _error_text(exc)
    out["wall_seconds"] = time.perf_counter() - start
    return out


def solve_row(spec: dict) -> list[dict]:
    """Solve one row of a stability chart, each point warm-started from the previous one.

    Parameters
    ----------
    spec : dict
        From :meth:`tetherocp.sweep.spec.Sweep.row_spec`: ``problem_path``,
        ``problem_sha256``, ``overrides``, ``points`` (``[index, [[key, value], …]]`` in
        solve order), ``nodes``, ``traces``.

    Returns
    -------
    list of dict
        One record per point, like :func:`run_one`'s, with the metrics of
        :data:`CHART_METRICS` (NaN where the solve failed) and, with ``traces``, the orbit's
        ``nu``, ``tau``, ``x``, ``current`` and ``multipliers``.
    """
    from tetherocp.periodic.orbit import SolveError, solve

    worker = worker_name()
    problem = base_problem(spec["problem_path"], spec["problem_sha256"])
    for key, value in spec["overrides"]:
        problem = problem.with_value(key, value)
    previous = None
    records = []
    for index, settings in spec["points"]:
        start = time.perf_counter()
        rec = {"index": int(index), "status": "ok", "error": "", "seed": -1, "traces": None,
               "worker": worker, "metrics": dict.fromkeys(CHART_METRICS, math.nan)}
        try:
            p = problem
            for key, value in settings:
                p = p.with_value(key, value)
            try:
                orbit = solve(p, nodes=spec["nodes"], guess=previous, stability=("collocation",))
            except SolveError:
                if previous is None:
                    raise
                # The neighbour's orbit can be on the far side of a fold; the equilibrium with
                # the current homotopy is the other natural start.
                orbit = solve(p, nodes=spec["nodes"], guess=None, stability=("collocation",))
            amp = orbit.amplitudes_deg()
            rec["metrics"] = {
                "max_multiplier": float(orbit.max_multiplier),
                "in_plane_deg": amp["in_plane_deg"],
                "out_of_plane_deg": amp["out_of_plane_deg"],
                "iterations": float(orbit.iterations),
                "solve_seconds": float(orbit.solve_seconds),
                "max_residual": float(orbit.max_residual),
            }
            if spec.get("traces"):
                rec["traces"] = {"nu": orbit.nu, "tau": orbit.tau, "x": orbit.x,
                                 "current": orbit.current,
                                 "multipliers": np.asarray(orbit.multipliers, dtype=complex)}
                rec["trace_attrs"] = _orbit_trace_attrs(p)
            previous = orbit
        except Exception as exc:  # noqa: BLE001 - a failed point is recorded as NaN
            rec["status"] = "failed"
            rec["error"] = _error_text(exc)
        rec["wall_seconds"] = time.perf_counter() - start
        records.append(rec)
    return records
