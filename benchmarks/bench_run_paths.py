"""The run paths a user runs, each beside its peer in the same process.

* ``tetherocp estimate problems/estimate_dumbbell_fig6.toml``: the whole command per orbit
  and the loop alone per orbit, beside FilterPy's UKF (predict and update alone, NumPy RK4
  process model) on the same problem;
* ``tetherocp simulate problems/simulate_case4_filtered.toml`` (15 orbits): the whole
  command and its peak memory;
* both commands also run from ``--old REV`` (a git revision, checked out in a temporary
  worktree) when given, so that a change is measured against the code before it in one run;
* the flexible n = 8 SR-UKF predict, compiled, additive and augmented (the default "held"
  noise), in the portable and in the native build (:mod:`tetherocp.codegen.target`);
* the 100-seed dumbbell Monte Carlo on one and on two Dask workers.

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_run_paths.py [--quick] [--old REV]

Wall times on a shared machine are noisy: each figure is the median of ``--repeat`` runs.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = ROOT / "problems"
CLI = [sys.executable, "-m", "tetherocp.cli"]


def timed_command(args, cwd=None, pythonpath=None) -> tuple[float, float]:
    """Wall time (s) and peak resident memory (MiB) of one command in a child process.

    With ``pythonpath`` (another tree's package) the child runs outside this repository:
    ``python -c`` puts its working directory first on ``sys.path``, which from the
    repository root would import this tree's package instead.
    """
    env = dict(os.environ)
    if pythonpath is not None:
        env["PYTHONPATH"] = str(pythonpath)
        cwd = cwd or tempfile.gettempdir()
    # the child reports its own peak: getrusage of the children would be the largest so far
    code = ("import resource, sys\nimport tetherocp\n"
            "print('PACKAGE', tetherocp.__file__, file=sys.stderr)\n"
            "from tetherocp.cli import main\ncode = main(sys.argv[1:])\n"
            "print('PEAK_KIB', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,"
            " file=sys.stderr)\nsys.exit(code)\n")
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", code, *args], cwd=cwd, env=env,
                          capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(args)} failed:\n{proc.stderr[-2000:]}")
    package = [line.split(None, 1)[1] for line in proc.stderr.splitlines()
               if line.startswith("PACKAGE")]
    want = Path(pythonpath or ROOT).resolve()
    if not package or not Path(package[-1]).resolve().is_relative_to(want):
        raise RuntimeError(f"{' '.join(args)} ran the package at {package}, not under {want}")
    peak = [line for line in proc.stderr.splitlines() if line.startswith("PEAK_KIB")]
    return wall, int(peak[-1].split()[1]) / 1024.0 if peak else math.nan


def median_of(fn, repeat: int) -> float:
    return statistics.median(fn() for _ in range(repeat))


def loop_per_orbit(path: Path, orbits: float, repeat: int) -> float:
    """Wall time of :func:`tetherocp.simulation.run` alone (its set-up included: the chunk
    Functions built and their libraries loaded from the cache), s per orbit (median)."""
    from tetherocp.scenario import load_scenario
    from tetherocp.simulation import build_experiment, run

    scenario = load_scenario(path).with_value("run.orbits", orbits)
    run(build_experiment(scenario.with_value("run.orbits", 0.01)))  # kernels loaded
    return median_of(lambda: run(build_experiment(scenario)).wall_seconds, repeat) / orbits


def filterpy_per_orbit(orbits: float) -> float:
    """FilterPy's UKF, predict and update alone on the Fig. 6 problem, s per orbit."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from bench_filter import dumbbell_problem, run_filterpy

    exp, nu, _, eps, measured, Y = dumbbell_problem(orbits)
    _, t_pred, t_upd = run_filterpy(exp, nu, eps, measured, Y)
    return (t_pred + t_upd) / orbits


def predict_times(repeat: int) -> list[tuple[str, float, bool]]:
    """Per-call time of the n = 8 predict in each build (s), and whether its numbers equal
    the portable build's bit for bit (they need not: the contract holds them within
    round-off, checked in the test suite)."""
    from tetherocp.codegen import Build, compile_functions, find_compiler
    from tetherocp.codegen.kernel import Kernel
    from tetherocp.codegen.target import native_build
    from tetherocp.scenario import load_scenario
    from tetherocp.simulation import build_experiment

    builds = {"portable": Build.portable(), "native": native_build(find_compiler())}
    rows = []
    base = load_scenario(PROBLEMS / "simulate_case4_filtered.toml")
    for noise in ("per_step", "held"):
        exp = build_experiment(base.with_value("filter.process_noise", noise))
        p = np.array([0.0, float(exp.reference_law(0.0))])
        reference = None
        for name, build in builds.items():
            if build is None:
                continue
            f = exp.ukf.predict
            k = Kernel(compile_functions([f], f.name(), build=build)[f.name()])
            out = [np.array(o, copy=True) for o in k(exp.x_est0, exp.s0, p, exp.sqrt_q)]
            reference = out if reference is None else reference
            same = all(np.array_equal(a, b) for a, b in zip(out, reference, strict=True))

            def calls(k=k, exp=exp, p=p, n=200):
                t0 = time.perf_counter()
                for _ in range(n):
                    k(exp.x_est0, exp.s0, p, exp.sqrt_q)
                return (time.perf_counter() - t0) / n

            label = f"{'additive' if noise == 'per_step' else 'augmented'} (L = {exp.ukf.L}), " \
                    f"{name} build"
            rows.append((label, median_of(calls, repeat), same))
    return rows


def montecarlo(workers: int, tmp: Path) -> float:
    out = tmp / f"mc{workers}.h5"
    t0 = time.perf_counter()
    subprocess.run([*CLI, "sweep", str(PROBLEMS / "sweep_dumbbell_montecarlo.toml"), "-o",
                    str(out), "--workers", str(workers), "--overwrite"], check=True,
                   capture_output=True)
    return time.perf_counter() - t0


class _Rows(list):
    """The table's rows, each also printed when it is measured (a long run that fails
    later keeps what it measured)."""

    def append(self, row) -> None:
        super().append(row)
        label, value, unit = row
        print(f"  {label}: {value:.4g} {unit}", flush=True)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short runs, no Monte Carlo")
    parser.add_argument("--old", help="git revision to measure the commands from as well")
    parser.add_argument("--repeat", type=int, default=3, help="runs per figure (median)")
    args = parser.parse_args(argv)
    orbits_case4 = 1.0 if args.quick else 15.0
    rows = _Rows()
    with tempfile.TemporaryDirectory() as tmpdir:
        tmp = Path(tmpdir)
        trees = {"now": None}
        if args.old:
            old = tmp / "old"
            subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(old),
                            args.old], check=True, capture_output=True)
            trees[args.old] = old
        try:
            for label, tree in trees.items():
                src = ROOT if tree is None else tree
                case4 = ["simulate", str(src / "problems" / "simulate_case4_filtered.toml"),
                         "-o", str(tmp / "c4.h5"), "-q", "--set", f"run.orbits={orbits_case4}"]
                fig6 = ["estimate", str(src / "problems" / "estimate_dumbbell_fig6.toml"),
                        "-o", str(tmp / "f6.h5"), "-q"]
                # kernels built into the cache first: the figures are of runs, not builds
                timed_command(case4[:-1] + ["run.orbits=0.01"], pythonpath=tree)
                timed_command(fig6 + ["--set", "run.orbits=0.01"], pythonpath=tree)
                w4 = [timed_command(case4, pythonpath=tree) for _ in range(args.repeat)]
                w6 = [timed_command(fig6, pythonpath=tree) for _ in range(args.repeat)]
                rows.append((f"[{label}] tetherocp simulate case 4, {orbits_case4:g} orbits",
                             statistics.median(w for w, _ in w4), "s"))
                rows.append((f"[{label}] peak memory of that run",
                             max(m for _, m in w4), "MiB"))
                rows.append((f"[{label}] tetherocp estimate Fig. 6 (5 orbits), per orbit",
                             statistics.median(w for w, _ in w6) / 5.0, "s"))
        finally:
            if args.old:
                subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force",
                                str(tmp / "old")], capture_output=True)
        loop6 = loop_per_orbit(PROBLEMS / "estimate_dumbbell_fig6.toml", 5.0, args.repeat)
        loop6_long = loop_per_orbit(PROBLEMS / "estimate_dumbbell_fig6.toml",
                                    5.0 if args.quick else 20.0, args.repeat)
        fpy = filterpy_per_orbit(1.0 if args.quick else 2.0)
        rows.append(("[now] Fig. 6 loop alone (simulation.run, set-up included), per orbit",
                     loop6, "s"))
        rows.append((f"[now] the same over {5.0 if args.quick else 20.0:g} orbits, per orbit",
                     loop6_long, "s"))
        rows.append(("FilterPy UKF alone (predict + update), per orbit", fpy, "s"))
        for label, t, same in predict_times(args.repeat):
            rows.append((f"n = 8 predict, {label}{'' if same else ' (other bits)'}",
                         1e6 * t, "us"))
        if not args.quick:
            # The sweep's kernels built into the cache first, so that neither worker count
            # pays their compilation (the 1-worker run would, being first).
            timed_command(["simulate", str(PROBLEMS / "simulate_dumbbell_fig8.toml"), "-o",
                           str(tmp / "warm.h5"), "-q", "--set", "run.orbits=0.01"])
            one, two = montecarlo(1, tmp), montecarlo(2, tmp)
            rows.append(("100-seed dumbbell Monte Carlo, 1 worker", one, "s"))
            rows.append(("100-seed dumbbell Monte Carlo, 2 workers", two, "s"))
            rows.append(("  speed-up 1 -> 2 workers", one / two, "x"))
    head = f"figure (median of {args.repeat})"
    print(f"{head:<72}{'value':>12}")
    for label, value, unit in rows:
        print(f"{label:<72}{value:>10.4g} {unit}")
    print(f"Fig. 6: loop vs FilterPy {fpy / loop6:.0f}x (5 orbits), {fpy / loop6_long:.0f}x "
          f"(longer run); whole command vs FilterPy {fpy / rows[2][1]:.1f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
