"""Model predictive control of the current beside energy-rate feedback, on the shipped loops.

Each comparison runs the energy-rate scenario with its current clipped to the tether's
limits (``control.saturate = true``: the same limits the NMPC keeps as hard bounds) and
the NMPC scenario beside it, with the same truth, disturbance, sensors and filter. The
figures (:func:`tetherocp.simulation.metrics.control_metrics`):

* orbits to settle: the first whole orbit from which the tip line stays within 5 % of the
  reference's libration amplitude, in every later orbit;
* the largest tip and midpoint distance from the reference over the last 10 orbits (the
  whole run when shorter) and in the last orbit;
* the current's range and the fraction of samples it sits on a limit;
* the sensitivity to the filter's error: for a filtered loop, the same loop fed the exact
  states (``control.mode = "exact"``) beside it; the difference is what the estimation
  error costs each law (its settling and its deviation floor);
* CPU per control step: for energy-rate feedback, one call of its compiled Function (it
  runs every filter step); for the NMPC, the thread CPU time of one decision (one
  real-time iteration, compiled with the run), with its median and largest.

Used by the report (:func:`section`, ``python -m tetherocp.paper --only nmpc``) and by
``benchmarks/bench_nmpc.py``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

__all__ = ["COMPARISONS", "Comparison", "compare", "controller_cpu", "section"]


@dataclass(frozen=True)
class Comparison:
    """One loop run under both laws.

    Attributes
    ----------
    label : str
        What it is (the paper's figures).
    energy_rate, nmpc : str
        The shipped scenarios.
    filtered : bool
        Whether the loop feeds back the filter's estimate (then the exact-state loop is run
        beside it).
    """

    label: str
    energy_rate: str
    nmpc: str
    filtered: bool


COMPARISONS = (
    Comparison("Figs. 7-8 (dumbbell, σ = 4 N)", "simulate_dumbbell_fig8",
               "simulate_dumbbell_fig8_nmpc", True),
    Comparison("Figs. 7-8 optimum (0 ≤ ε̄ ≤ 2.4)", "simulate_optimal_fig7",
               "simulate_optimal_fig7_nmpc", True),
    Comparison("case 4 (n = 8, filtered)", "simulate_case4_filtered", "simulate_case4_nmpc",
               True),
    Comparison("Figs. 11-14 (n = 8, exact states)", "simulate_fig9_exact", "simulate_fig9_nmpc",
               False),
)

#: The exact-state variant of a filtered loop.
EXACT = {"control.mode": "exact", "filter.enabled": False}


def controller_cpu(experiment) -> dict[str, float]:
    """CPU time per control step of the law a run used, s.

    Parameters
    ----------
    experiment : tetherocp.simulation.Experiment
        After its run (the NMPC's decisions are timed as they are made).

    Returns
    -------
    dict
        ``mean``, ``median`` and ``max`` per decision, and ``per_filter_step`` (the mean
        spread over the filter steps of an interval).
    """
    ctrl = experiment.controller
    if hasattr(ctrl, "cpu_seconds"):
        # the first decision is a cold start (iterated to convergence): timed apart
        t = np.asarray(ctrl.cpu_seconds[1:] or ctrl.cpu_seconds)
        return {"mean": float(t.mean()), "median": float(np.median(t)), "max": float(t.max()),
                "per_filter_step": float(t.mean()) / ctrl.interval_steps}
    from tetherocp.codegen import compiled
    from tetherocp.codegen.kernel import Kernel

    kernel = Kernel(compiled(ctrl.function))
    x, gains = experiment.x_true0, experiment.gains
    best = math.inf
    for _ in range(5):
        t0 = time.thread_time()
        for _ in range(2000):
            kernel(x, 0.0, gains)
        best = min(best, (time.thread_time() - t0) / 2000)
    return {"mean": best, "median": best, "max": best, "per_filter_step": best}


def compare(comparison: Comparison, runner) -> list[dict]:
    """The runs of one comparison and their figures.

    Parameters
    ----------
    comparison : Comparison
        What to run.
    runner : callable
        ``runner(name, overrides) -> (RunResult, Experiment)``: runs a shipped scenario with
        ``table.key`` overrides.

    Returns
    -------
    list of dict
        One per run: ``law``, ``feedback`` ("filtered" or "exact"), the figures of
        :func:`~tetherocp.simulation.metrics.control_metrics`, ``cpu`` (of
        :func:`controller_cpu`), ``wall_seconds`` and ``status``.
    """
    from tetherocp.simulation.metrics import control_metrics

    runs = [("energy rate", comparison.energy_rate, {"control.saturate": True}),
            ("NMPC", comparison.nmpc, {})]
    modes = [("filtered", {}), ("exact", EXACT)] if comparison.filtered else [("exact", {})]
    out = []
    for feedback, extra in modes:
        for law, name, overrides in runs:
            result, exp = runner(name, overrides | extra)
            row = {"law": law, "feedback": feedback, **control_metrics(result),
                   "cpu": controller_cpu(exp), "wall_seconds": float(result.wall_seconds),
                   "status": result.status, "orbits": float(result.nu[-1] / (2 * np.pi))}
            out.append(row)
    return out


def _fmt(value: float, digits: int = 0) -> str:
    return "never" if not np.isfinite(value) else f"{value:.{digits}f}"


def _m(value: float) -> str:
    """A distance in m: whole metres from 100 m, tenths below."""
    return f"{value:.0f}" if abs(value) >= 100 else f"{value:.1f}"


def table_rows(comparison: Comparison, rows: list[dict]) -> list[list]:
    """Markdown-table rows of :func:`compare`'s results.

    Parameters
    ----------
    comparison : Comparison
        What was run.
    rows : list of dict
        :func:`compare`'s output.
    """
    out = []
    for r in rows:
        cpu = r["cpu"]
        cpu_text = (f"{1e6 * cpu['median']:.0f} (max {1e6 * cpu['max']:.0f}) per decision"
                    if r["law"] == "NMPC" else f"{1e6 * cpu['median']:.2f} per step")
        out.append([comparison.label, r["law"], r["feedback"], _fmt(r["settle_orbits"]),
                    f"{_m(r['tip_deviation_max_m'])} / {_m(r['midpoint_deviation_max_m'])}",
                    f"{_m(r['tip_deviation_last_orbit_m'])} / "
                    f"{_m(r['midpoint_deviation_last_orbit_m'])}",
                    f"{r['current_min']:.3g} … {r['current_max']:.3g}",
                    f"{100 * r['at_limit_fraction']:.2f}", f"{r['current_rms_deviation']:.3g}",
                    cpu_text])
    return out


HEADER = ["loop", "law", "feedback", "orbits to settle (5 %)",
          "max tip / midpoint deviation, last 10 orbits, m", "in the last orbit, m",
          "current range", "% on a limit", "RMS u − u_ref, last 10 orbits",
          "CPU, µs"]


def section(rep) -> None:
    """Report section ``nmpc``: every comparison of :data:`COMPARISONS`.

    Parameters
    ----------
    rep : tetherocp.paper.report.Report
        The report being written.
    """
    from tetherocp.simulation import build_experiment, run
    from tetherocp.simulation.metrics import compute_metrics

    print("NMPC beside energy-rate feedback", flush=True)

    def runner(name, overrides):
        sc = rep.scenario(name, **overrides)
        exp = build_experiment(sc)
        start = time.perf_counter()
        result = run(exp, backend=rep.backend)
        result.metrics = compute_metrics(result)
        print(f"  {name} {overrides}: {time.perf_counter() - start:.1f} s", flush=True)
        return result, exp

    rows = []
    for comparison in COMPARISONS:
        rows += table_rows(comparison, compare(comparison, runner))
    rep.table("Model predictive control of the current beside energy-rate feedback "
              "(same limits, truth, disturbance, sensors and filter)", HEADER, rows)
    rep.notes.append(
        "NMPC (tetherocp.nmpc): real-time iteration (one Gauss-Newton SQP step per control "
        "interval, qrqp) on the filter's RK4 model, the tether's [current] limits as hard "
        "bounds, the periodic LQR's cost-to-go as terminal cost; energy-rate feedback with "
        "its command clipped to the same limits. Settling is of the tip line within 5 % of "
        "the reference's amplitude, from the first orbit it holds to the end.")
