"""The SR-UKF's sigma-point sets side by side: the paper's scaled set, the simplex, the cubature.

For the shipped flexible n = 8 filter scenarios of case 1 (problems/estimate_case1.toml,
open loop, shape estimation) and case 4 (problems/simulate_case4_filtered.toml, filtered
feedback around the periodic orbit), each with ``[filter] sigma_points`` = "scaled"
(2L + 1 points, the default), "simplex" (L + 2, ``simplex_w0`` = 0: L + 1) and
"cubature" (2L), L being the augmented dimension (8n + 6 = 70 for the default process-noise
reading):

* the cost of one filter step, compiled: CPU time of one predict and of one update (medians
  of timed batches on the scenario's initial estimate), and predict + update / 10 (a
  measurement every 10 s at a 1 s step);
* over ``--seeds`` seeds of ``--orbits`` orbits each (the seeds of a consistency check,
  :func:`tetherocp.sweep.consistency.run_consistency`), from the scenario's own initial
  error: the mean tip and midpoint position errors over the whole run (m; mean over the
  seeds that finished), the time-averaged ANEES / nx after the first 10 % of the samples
  (about 1 for a consistent filter, with its 95 % band; needs two finished runs), and how
  many runs diverged and when.

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_sigma_sets.py [--seeds 10] [--orbits 0.5]

The runs are serial in this process. A first run compiles six n = 8 filters (minutes
each); later runs load them from the kernel cache.
"""

from __future__ import annotations

import argparse
import re
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = {"case 1": ROOT / "problems" / "estimate_case1.toml",
             "case 4": ROOT / "problems" / "simulate_case4_filtered.toml"}
SETS = ("scaled", "simplex", "cubature")


def cpu_per_call(fn, repeat: int = 7, batch_s: float = 0.05) -> float:
    """Least over ``repeat`` batches of the CPU time of one call of ``fn``, s (on a shared
    machine the least is the least disturbed)."""
    start = time.process_time()
    fn()
    calls = max(3, int(batch_s / max(time.process_time() - start, 1e-6)))
    times = []
    for _ in range(repeat):
        c0 = time.process_time()
        for _ in range(calls):
            fn()
        times.append((time.process_time() - c0) / calls)
    return float(np.min(times))


def step_cost(scenario) -> dict:
    """Compiled predict and update CPU time of the scenario's filter, s, and its points."""
    from tetherocp.codegen import compile_functions
    from tetherocp.codegen.kernel import Kernel
    from tetherocp.simulation import build_experiment

    exp = build_experiment(scenario)
    ukf = exp.ukf
    lib = compile_functions([ukf.predict, ukf.update],
                            f"bench_sigma_{scenario.name}_{scenario.filter.sigma_points}")
    kp, ku = Kernel(lib[ukf.predict.name()]), Kernel(lib[ukf.update.name()])
    x, S, p = exp.x_est0, exp.s0, np.array([0.3, 4.0])
    w = [np.zeros(ukf.nw)] if ukf.augmented else []
    y = np.asarray(ukf.h(x, *w, p)).ravel()  # noise-free
    # the points each Function evaluates: the noise its model does not take is merged
    points = (ukf.sigma.sigma_set(ukf.L, ukf.L - ukf.nw).count,
              ukf.sigma.sigma_set(ukf.L, ukf.L - ukf.nv).count)
    return {"L": ukf.L, "points": points, "measure_every": exp.measure_every,
            "period_s": scenario.problem.params.period_s, "step_s": scenario.filter.step_s,
            "predict": cpu_per_call(lambda: kp(x, S, p, exp.sqrt_q)),
            "update": cpu_per_call(lambda: ku(x, S, y, p, exp.sqrt_r))}


def accuracy(path: Path, seeds: int, overrides: list) -> dict:
    """Errors, ANEES / nx and divergences (their steps) over ``seeds`` seeds."""
    from tetherocp.sweep.consistency import NotEnoughRuns, run_consistency
    from tetherocp.sweep.store import load_results

    with tempfile.TemporaryDirectory(prefix="bench-sigma-") as folder:
        runs_file = Path(folder) / "runs.h5"
        out = {}
        try:
            check = run_consistency(path, runs=seeds, overrides=overrides, workers=0,
                                    runs_file=runs_file, progress=False, backend="c")
            c = check.stats
            out.update(anees=c.anees / c.state_dim,
                       band=(c.nees_band.lower / c.state_dim, c.nees_band.upper / c.state_dim))
        except NotEnoughRuns:
            pass  # fewer than two runs finished: errors and divergences only
        res = load_results(runs_file)
        status = np.asarray(res.table["status"]).astype(str)
        ok = status == "ok"
        steps = [int(re.search(r"at step (\d+)", str(e)).group(1))
                 for e, st in zip(res.table["error"], status, strict=True) if st == "diverged"]
        out.update(runs=status.size, finished=int(ok.sum()), failed=int(np.sum(status == "failed")),
                   diverged_steps=np.array(steps))
        if ok.any():
            out["tip"] = float(np.mean(res.metrics["tip_error_mean_m"][ok]))
            out["midpoint"] = float(np.mean(res.metrics["midpoint_error_mean_m"][ok]))
        return out


def main(argv=None) -> int:
    from tetherocp.scenario import load_scenario

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10, help="seeds per scenario and set")
    parser.add_argument("--orbits", type=float, default=0.5, help="orbits per run")
    parser.add_argument("--only", nargs="*", choices=SETS, help="these sets only")
    args = parser.parse_args(argv)
    rows = []
    for label, path in SCENARIOS.items():
        for name in args.only or SETS:
            overrides = [("run.orbits", args.orbits), ("filter.sigma_points", name)]
            scenario = load_scenario(path).with_values(overrides)
            t0 = time.perf_counter()
            cost = step_cost(scenario)
            t_build = time.perf_counter() - t0
            acc = accuracy(path, args.seeds, overrides)
            rows.append((label, name, cost, acc))
            print(f"  {label} {name}: build and compile {t_build:.0f} s, runs "
                  f"{time.perf_counter() - t0 - t_build:.0f} s", flush=True)

    print(f"\nSigma-point sets, flexible n = 8 filter; {args.seeds} seeds x {args.orbits:g} "
          "orbit per scenario and set; compiled C, CPU times")
    print(f"{'scenario':<9}{'set':<10}{'L':>4}{'points':>10}{'predict us':>12}"
          f"{'update us':>11}{'us/step':>9}{'tip m':>8}{'mid m':>8}{'ANEES/nx':>10}"
          f"{'95 % band':>14}  diverged (at orbit: median, range)")
    for label, name, cost, acc in rows:
        per_step = cost["predict"] + cost["update"] / cost["measure_every"]
        points = "{} / {}".format(*cost["points"])
        line = (f"{label:<9}{name:<10}{cost['L']:>4}{points:>10}"
                f"{1e6 * cost['predict']:>12.0f}{1e6 * cost['update']:>11.0f}"
                f"{1e6 * per_step:>9.0f}")
        line += (f"{acc['tip']:>8.2f}{acc['midpoint']:>8.2f}" if "tip" in acc
                 else f"{'-':>8}{'-':>8}")
        band = "[{:.2f}, {:.2f}]".format(*acc["band"]) if "anees" in acc else "-"
        line += f"{acc['anees']:>10.2f}{band:>14}" if "anees" in acc else f"{'-':>10}{band:>14}"
        steps = acc["diverged_steps"]
        line += f"  {steps.size} of {acc['runs']}"
        if steps.size:
            at = steps * cost["step_s"] / cost["period_s"]
            line += f" ({np.median(at):.2f}, {at.min():.2f} ... {at.max():.2f})"
        if acc["failed"]:
            line += f"; {acc['failed']} failed"
        print(line)
    print("points: evaluated per predict / per update (the noise each model does not take "
          "is merged into the centre); us/step: predict + update / measurement interval in "
          "steps; errors: mean Euclidean tip and midpoint error over each whole run, averaged "
          "over the runs that finished; ANEES / nx after the first 10 % of the samples")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
