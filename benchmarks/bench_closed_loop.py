"""Wall time of whole closed-loop runs, VM against compiled kernels, and compile costs.

* the dumbbell closed loop of problems/simulate_dumbbell_fig8.toml (30 orbits, filtered
  energy-rate feedback, k1 = 3, 4 N tension noise);
* case 4 of the paper, problems/simulate_case4_filtered.toml (15 orbits, flexible n = 8
  truth and filter, filtered feedback k1 = 2, k2 = 1, 5 deg / -5 deg disturbance).

For each: the cold compile time of every per-step kernel the loop uses (empty private
cache), the time to load them from the cache, the wall time and real-time factor (time
simulated / wall time) of the run with the compiled kernels and in CasADi's VM (the VM
run of case 4 is timed over --vm-orbits and extrapolated: it takes minutes), and where
the time of a compiled step goes (each kernel timed alone, the rest is the Python loop).
The truth integrator is also compared: DOP853 (compiled) against the CVODES truth it
replaced.

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_closed_loop.py [--quick]
"""

from __future__ import annotations

import argparse
import math
import os
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = {
    "dumbbell fig. 8": ROOT / "problems" / "simulate_dumbbell_fig8.toml",
    "case 4 (n = 8)": ROOT / "problems" / "simulate_case4_filtered.toml",
}


def kernels_of(exp) -> dict:
    """The Functions the loop compiles (tetherocp.simulation.loop), by label."""
    out = {"filter predict": exp.ukf.predict, "filter update": exp.ukf.update,
           "sensors": exp.truth_model.measure}
    if exp.controller is not None:
        out["controller"] = exp.controller.function
    if exp.truth is not None and exp.truth.method == "dop853":
        out["truth step"] = exp.truth.step_function()
    return out


def compile_all(exp) -> tuple[float, dict]:
    from tetherocp.codegen import compiled

    times = {}
    for label, f in kernels_of(exp).items():
        t0 = time.perf_counter()
        compiled(f)
        times[label] = time.perf_counter() - t0
    return sum(times.values()), times


def best_per_call(fn, calls: int, repeat: int = 5) -> float:
    best = math.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        best = min(best, (time.perf_counter() - t0) / calls)
    return best


def step_breakdown(exp) -> dict:
    """Time of each compiled kernel call at the initial state, s."""
    from tetherocp.codegen import compiled
    from tetherocp.codegen.kernel import Kernel
    from tetherocp.simulation.truth import TruthStepper

    x, S, nu, u = exp.x_est0, exp.s0, 0.0, float(exp.reference_law(0.0))
    p = np.array([nu, u])
    predict, update = Kernel(compiled(exp.ukf.predict)), Kernel(compiled(exp.ukf.update))
    measure = Kernel(compiled(exp.truth_model.measure))
    y = measure(exp.x_true0, nu, u)
    n = 50 if exp.ukf.nx > 8 else 500
    out = {
        "filter predict": best_per_call(lambda: predict(x, S, p, exp.sqrt_q), n),
        "filter update / measure_every": best_per_call(
            lambda: update(x, S, y, p, exp.sqrt_r), n) / exp.measure_every,
        "sensors / measure_every": best_per_call(lambda: measure(exp.x_true0, nu, u), n)
        / exp.measure_every,
    }
    if exp.controller is not None:
        ctrl = Kernel(compiled(exp.controller.function))
        out["controller"] = best_per_call(lambda: ctrl(x, nu, exp.gains), n)
    truth = TruthStepper(exp.truth_model.rhs, exp.h, exp.truth.rtol, exp.truth.atol)
    cvodes = TruthStepper(exp.truth_model.rhs, exp.h, exp.truth.rtol, exp.truth.atol,
                          method="cvodes")
    out["truth step (DOP853, C)"] = best_per_call(lambda: truth.step(exp.x_true0, nu, u), n)
    out["  [CVODES truth, VM, for comparison]"] = best_per_call(
        lambda: cvodes.step(exp.x_true0, nu, u), max(5, n // 10))
    return out


def run_timed(scenario, backend: str, orbits: float | None = None):
    from tetherocp.simulation import run_scenario

    if orbits is not None:
        scenario = scenario.with_value("run.orbits", float(orbits))
    result = run_scenario(scenario, backend=backend)
    return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true",
                        help="short runs (dumbbell 3 orbits, case 4 1 orbit)")
    parser.add_argument("--vm-orbits", type=float, default=0.25,
                        help="orbits of the case-4 VM run that is extrapolated")
    args = parser.parse_args(argv)

    from tetherocp.scenario import load_scenario
    from tetherocp.simulation import build_experiment

    rows = []
    for label, path in SCENARIOS.items():
        scenario = load_scenario(path)
        if args.quick:
            scenario = scenario.with_value("run.orbits", 3.0 if "dumbbell" in label else 1.0)
        orbits = scenario.run.orbits
        period = 2 * math.pi / scenario.problem.params.omega_rad_s
        t0 = time.perf_counter()
        exp = build_experiment(scenario)
        t_build = time.perf_counter() - t0

        with tempfile.TemporaryDirectory() as cold:
            saved = os.environ.get("TETHEROCP_CACHE")
            os.environ["TETHEROCP_CACHE"] = cold
            try:
                t_cold, per_kernel = compile_all(exp)
                t_load, _ = compile_all(exp)
            finally:
                if saved is None:
                    os.environ.pop("TETHEROCP_CACHE", None)
                else:
                    os.environ["TETHEROCP_CACHE"] = saved
        compile_all(exp)  # the default cache, which the runs below use

        print(f"\n== {label}: {scenario.name}, {orbits:g} orbits = {exp.steps} filter steps "
              f"({scenario['filter']['step_s']:g} s), filter n = {exp.filter_model.n}, truth "
              f"n = {exp.truth_model.n}")
        print(f"experiment build {t_build:.1f} s; kernels compiled cold in {t_cold:.1f} s "
              f"(" + ", ".join(f"{k} {v:.1f}" for k, v in per_kernel.items()) + "); "
              f"loaded from the cache in {t_load:.2f} s")

        res_c = run_timed(scenario, "c")
        vm_orbits = orbits if "dumbbell" in label else min(orbits, args.vm_orbits)
        res_vm = run_timed(scenario, "vm", None if vm_orbits == orbits else vm_orbits)
        vm_wall = res_vm.wall_seconds * orbits / vm_orbits
        sim = orbits * period
        parts = step_breakdown(exp)
        per_step_c = res_c.wall_seconds / exp.steps
        print(f"{'back end (loop.run)':<26}{'wall s':>10}{'us/step':>10}{'real-time x':>13}")
        print(f"{'compiled C':<26}{res_c.wall_seconds:>10.1f}{1e6 * per_step_c:>10.0f}"
              f"{sim / res_c.wall_seconds:>13.0f}")
        note = "" if vm_orbits == orbits else f" (extrapolated from {vm_orbits:g} orbit)"
        print(f"{'CasADi VM' + note:<26}{vm_wall:>10.1f}{1e6 * vm_wall / exp.steps:>10.0f}"
              f"{sim / vm_wall:>13.0f}")
        print("compiled step, by part (each kernel alone, best of 5):")
        accounted = 0.0
        for name, t in parts.items():
            print(f"  {name:<36}{1e6 * t:>9.1f} us")
            if not name.startswith("  ["):
                accounted += t
        print(f"  {'Python loop and bookkeeping (rest)':<36}"
              f"{1e6 * max(per_step_c - accounted, 0.0):>9.1f} us")
        m = res_c.metrics
        print(f"metrics (C run): tip error {m['tip_error_mean_m']:.2f} m, midpoint "
              f"{m['midpoint_error_mean_m']:.2f} m, fallbacks {int(m['fallbacks'])}")
        rows.append((label, orbits, res_c.wall_seconds, vm_wall, t_cold, t_load))

    print("\nsummary")
    print(f"{'run':<20}{'orbits':>8}{'C wall s':>10}{'VM wall s':>11}{'compile s':>11}"
          f"{'load s':>8}")
    for label, orbits, wc, wv, tc, tl in rows:
        print(f"{label:<20}{orbits:>8g}{wc:>10.1f}{wv:>11.1f}{tc:>11.1f}{tl:>8.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
