"""Model predictive control of the current beside energy-rate feedback, and the RTI's cost.

For each shipped loop (Figs. 7-8, the Figs. 7-8 optimum, case 4, Figs. 11-14) the
energy-rate scenario with its current clipped to the tether's limits and the NMPC
scenario, run in one process with compiled kernels; filtered loops also with the exact
states, for the sensitivity to the filter's error (tetherocp.paper.nmpc). Then the
real-time iteration's CPU time per decision for the dumbbell and for the n = 4 flexible
tether (the Fig. 9 loop with a 4-segment filter and NMPC model), compiled, and the targets:

* RTI step <= 1 ms (dumbbell) and <= 20 ms (n = 4), compiled;
* NMPC settles the Figs. 7-8 disturbance in fewer orbits than energy-rate feedback under
  the same limits;
* NMPC reduces the Figs. 11-14 deviations in the tenth orbit at least 3x.

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_nmpc.py [--quick] [--only LABEL ...]

A first run compiles the n = 8 loops' kernels (minutes); later runs load them.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def runner_for(backend: str, orbits: float | None):
    """``runner(name, overrides) -> (result, experiment)`` on ``backend``."""
    from tetherocp.scenario import load_scenario
    from tetherocp.simulation import build_experiment, run

    def runner(name, overrides):
        sc = load_scenario(name).with_values(overrides)
        if orbits is not None:
            sc = sc.with_value("run.orbits", min(orbits, sc.run.orbits))
        exp = build_experiment(sc)
        t0 = time.perf_counter()
        result = run(exp, backend=backend)
        print(f"  ran {name} {overrides or ''}: {time.perf_counter() - t0:.1f} s "
              f"({result.status})", flush=True)
        return result, exp

    return runner


def rti_cost(name: str, overrides: dict, orbits: float, backend: str) -> dict:
    """CPU per decision of a short NMPC run, s (the first, a cold start, apart)."""
    from tetherocp.paper.nmpc import controller_cpu

    _, exp = runner_for(backend, orbits)(name, overrides)
    cpu = controller_cpu(exp)
    core = exp.controller.core
    cpu["size"] = f"nx = {core.nx}, N = {core.N}, {core.rk4_steps} RK4 steps an interval"
    return cpu


def main(argv=None) -> int:
    from tetherocp.paper.nmpc import COMPARISONS, HEADER, compare, table_rows

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true",
                        help="3 orbits a run (the targets need the full runs)")
    parser.add_argument("--only", nargs="*", metavar="WORD",
                        help="comparisons whose label contains one of these words")
    parser.add_argument("--backend", default="c", choices=("c", "vm", "auto"))
    args = parser.parse_args(argv)
    orbits = 3.0 if args.quick else None
    runner = runner_for(args.backend, orbits)

    results = {}
    for comparison in COMPARISONS:
        if args.only and not any(w in comparison.label for w in args.only):
            continue
        print(f"\n== {comparison.label}: {comparison.energy_rate} / {comparison.nmpc}",
              flush=True)
        rows = compare(comparison, runner)
        results[comparison.label] = rows
        print(" | ".join(HEADER[1:]))
        for row in table_rows(comparison, rows):
            print(" | ".join(str(v) for v in row[1:]))

    print("\n== real-time iteration, CPU per decision (compiled)", flush=True)
    timing = {
        "dumbbell (Figs. 7-8 NMPC)": rti_cost("simulate_dumbbell_fig8_nmpc", {}, 0.3,
                                              args.backend),
        "flexible n = 4 (Fig. 9, 4-segment filter and model)": rti_cost(
            "simulate_fig9_nmpc", {"control.mode": "filtered", "filter.enabled": True,
                                   "filter.segments": 4}, 0.2, args.backend),
    }
    for label, cpu in timing.items():
        print(f"  {label}: median {1e3 * cpu['median']:.3f} ms, mean {1e3 * cpu['mean']:.3f} "
              f"ms, max {1e3 * cpu['max']:.3f} ms ({cpu['size']})")

    print("\n== targets")
    checks = []
    dumbbell, flexible = timing.values()
    checks.append(("RTI step, dumbbell <= 1 ms", dumbbell["median"] <= 1e-3,
                   f"{1e3 * dumbbell['median']:.3f} ms"))
    checks.append(("RTI step, n = 4 <= 20 ms", flexible["median"] <= 20e-3,
                   f"{1e3 * flexible['median']:.2f} ms"))
    fig8 = results.get(COMPARISONS[0].label)
    if fig8 is not None:
        settle = {(r["law"], r["feedback"]): r["settle_orbits"] for r in fig8}
        er, nm = settle[("energy rate", "exact")], settle[("NMPC", "exact")]
        checks.append(("Figs. 7-8 disturbance settles in fewer orbits (exact states)",
                       np.isfinite(nm) and (not np.isfinite(er) or nm < er),
                       f"NMPC {nm:g} against energy rate {er:g} orbits; filtered: NMPC "
                       f"{settle[('NMPC', 'filtered')]:g}, energy rate "
                       f"{settle[('energy rate', 'filtered')]:g}"))
    fig9 = results.get(COMPARISONS[3].label)
    if fig9 is not None:
        by = {r["law"]: r for r in fig9}
        er, nm = by["energy rate"], by["NMPC"]
        tip = er["tip_deviation_last_orbit_m"] / nm["tip_deviation_last_orbit_m"]
        mid = er["midpoint_deviation_last_orbit_m"] / nm["midpoint_deviation_last_orbit_m"]
        ok = tip >= 3 and mid >= 3 and nm["orbits"] >= 9.99
        checks.append(("Figs. 11-14 deviations in the tenth orbit reduced >= 3x", ok,
                       f"tip {er['tip_deviation_last_orbit_m']:.1f} -> "
                       f"{nm['tip_deviation_last_orbit_m']:.1f} m ({tip:.1f}x), midpoint "
                       f"{er['midpoint_deviation_last_orbit_m']:.1f} -> "
                       f"{nm['midpoint_deviation_last_orbit_m']:.1f} m ({mid:.1f}x)"))
    for label, ok, detail in checks:
        print(f"  [{'met' if ok else 'NOT met'}] {label}: {detail}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
