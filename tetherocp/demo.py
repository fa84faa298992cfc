"""The built-in default job (``make demo``).

Solves the paper's Fig. 9 periodic orbit with its Floquet stability, stores it as HDF5,
runs a short closed loop around it — SR-UKF on the end-point sensors feeding energy-rate
control of the current — and writes the figures and a one-screen summary under ``out/``.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from tetherocp import progress as progress_messages
from tetherocp.data import problems_dir
from tetherocp.periodic.orbit import PeriodicOrbit, solve
from tetherocp.plots import plot_orbit, plot_run
from tetherocp.scenario import load_scenario
from tetherocp.simulation import run_scenario
from tetherocp.simulation.metrics import deviation_per_orbit, summary_lines
from tetherocp.simulation.runfile import load_run, save_run

# The shipped copy, so the demo runs from an installed package as from the checkout.
DEFAULT_SCENARIO = problems_dir() / "demo_fig9_filtered.toml"


def run_demo(scenario_path: str | Path = DEFAULT_SCENARIO, out_dir: str | Path = "out",
             orbits: float | None = None, nodes: int = 150, progress: bool = True) -> dict:
    """Solve the reference orbit, run the closed loop, write files under ``out_dir``.

    Parameters
    ----------
    scenario_path : str or pathlib.Path
        Closed-loop scenario (default ``problems/demo_fig9_filtered.toml``); its problem's
        periodic orbit is solved afresh and used as the reference.
    out_dir : str or pathlib.Path
        Output folder.
    orbits : float, optional
        Override the scenario's duration, orbits.
    nodes : int
        Polynomial degree of the orbit.
    progress : bool
        Show on stderr what is being solved, built and compiled, and a bar of the closed
        loop's steps (:mod:`tetherocp.progress`).

    Returns
    -------
    dict
        The summary figures and the paths written.
    """
    with progress_messages.enabled(progress):
        return _run_demo(scenario_path, Path(out_dir), orbits, nodes, progress)


def _run_demo(scenario_path, out: Path, orbits, nodes: int, progress: bool) -> dict:
    scenario = load_scenario(scenario_path)
    if orbits is not None:
        scenario = scenario.with_value("run.orbits", orbits)
        scenario = scenario.with_value("run.metric_orbits", min(orbits, scenario.run.metric_orbits))
    problem = scenario.problem
    start = time.perf_counter()
    orbit: PeriodicOrbit = solve(problem, nodes=nodes)
    orbit_seconds = time.perf_counter() - start
    with progress_messages.task(f"{problem.name}: writing the orbit file and its figure"):
        orbit_path = orbit.save(out / f"{problem.name}_orbit.h5")
        orbit_png = plot_orbit(orbit, out / f"{problem.name}_orbit.png")

    result = run_scenario(scenario, progress=progress, reference=orbit)
    with progress_messages.task(f"{scenario.name}: writing the run file and its figure"):
        run_path = save_run(result, out / f"{scenario.name}.h5")
        run_png = plot_run(load_run(run_path), out / f"{scenario.name}.png")
    dev = deviation_per_orbit(result) if result.nu[-1] >= 2 * np.pi else None
    return {
        "problem": problem.name,
        "model": repr(problem.model),
        "orbit_status": orbit.status,
        "orbit_seconds": orbit_seconds,
        "multipliers": {k: s.max_modulus for k, s in orbit.stability.items()},
        "amplitudes": orbit.amplitudes_deg(),
        "scenario": scenario.name,
        "mode": scenario.control.mode,
        "metrics": result.metrics,
        "deviation_per_orbit": dev,
        "files": [str(orbit_path), str(orbit_png), str(run_path), str(run_png)],
    }


def print_summary(s: dict) -> None:
    """One screen of text about a :func:`run_demo` result.

    Parameters
    ----------
    s : dict
        The summary :func:`run_demo` returns.
    """
    m = s["metrics"]
    print(f"tetherocp demo — {s['model']}")
    print(f"1. periodic orbit of {s['problem']}: {s['orbit_status']} in {s['orbit_seconds']:.1f} s "
          "(LGL, N = 150, with stability)")
    for method, mu in s["multipliers"].items():
        print(f"     largest Floquet multiplier |μ| by {method}: {mu:.7f}"
              f"{'  (unstable)' if mu > 1 else ''}")
    a = s["amplitudes"]
    print(f"     tip libration amplitude: in-plane {a['in_plane_deg']:.2f} deg, out-of-plane "
          f"{a['out_of_plane_deg']:.2f} deg")
    print(f"2. closed loop '{s['scenario']}': {m['orbits']:.2f} orbits in {m['wall_seconds']:.1f} s "
          "(SR-UKF on the tension at the main satellite and GPS on the subsatellite, "
          "energy-rate feedback of the current on the estimate)")
    ran, window = float(m["orbits"]), float(m.get("metric_orbits", m["orbits"]))
    span = (f"over the whole run ({ran:.2f} orbits)" if window >= ran - 1e-9
            else f"over the final {window:g} orbits")
    for line in summary_lines(m, s.get("mode", "filtered"), span):
        print(f"     {line}")
    if s["deviation_per_orbit"] is not None:
        print(f"     tip distance from the reference orbit, largest in each orbit: "
              f"{', '.join(f'{v:.0f}' for v in s['deviation_per_orbit']['tip'])} m")
    print("3. files:")
    for f in s["files"]:
        print(f"     {f}")
