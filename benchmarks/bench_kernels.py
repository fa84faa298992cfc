"""What each change of the native build gives: the n = 8 SR-UKF predict and update, built four ways.

The flexible filter of problems/simulate_case4_filtered.toml (n = 8) with additive noise
(``held_closed_form``, L = 32, 65 sigma points) and augmented noise (``held``, the default,
L = 70, 141 points). Its ``predict`` and ``update`` Functions are compiled under

1. the portable build: ``-O3``, two lanes, scalar libm (:meth:`Build.portable`);
2. the native flags alone: ``-O3 -march=native -ffp-contract=fast`` (this processor's
   instructions, fused multiply-adds), still two lanes and scalar libm;
3. + four lanes (AVX2), scalar libm;
4. + libmvec: sin, cos, ... four at a time;
5. + the QRs by LAPACK's dgeqrf (:mod:`tetherocp.codegen.lapack`) — the native build, the
   default;

and timed in one process, in turn (one batch of each per round, so that a machine whose
speed drifts slows them all alike), as medians over the rounds (wall and CPU µs per
call). Each build's predict is compared with the portable one's (max relative
difference of the mean and the factor), and the native build's determinism is checked
(the same bits twice).

Then the predict's square-root step alone, the QR of the 32 x 96 (additive) and 32 x 128
(augmented) compound matrix (:func:`tetherocp.estimation.factorizations.tria_function`),
in both builds, beside LAPACK's ``dgeqrf`` of the same matrix through SciPy (OpenBLAS,
one thread; the ~1.5 µs of a SciPy call included): the lead for a LAPACK QR inside the
kernels.

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_kernels.py [--repeat 15] [--only additive]

The first run compiles 20 libraries (several minutes at n = 8); they are cached.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CASE4 = ROOT / "problems" / "simulate_case4_filtered.toml"
NOISES = {"additive": "held_closed_form", "augmented": "held"}


def builds(command):
    """The four builds, in the order of the module notes."""
    from tetherocp.codegen import Build, target

    native = target.native_build(command)
    if native is None:
        return {"portable (-O3, 2 lanes)": Build.portable()}
    return {
        "portable (-O3, 2 lanes)": Build.portable(),
        "native flags + FMA, 2 lanes": dataclasses.replace(native, lanes=2, vector_math=(),
                                                           lapack_qr=False),
        "+ AVX2, 4 lanes": dataclasses.replace(native, vector_math=(), lapack_qr=False),
        "+ libmvec": dataclasses.replace(native, lapack_qr=False),
        "+ LAPACK QR (the native build)": native,
    }


def interleaved_times(fns, repeat: int) -> list[tuple[float, float]]:
    """Median wall and CPU seconds per call of each of ``fns``, timed in turn.

    Each round times one batch of about 50 ms of every function, one after the other, so
    a machine whose speed drifts (a shared host) slows them all alike; the median over
    ``repeat`` rounds is kept.
    """
    calls = []
    for fn in fns:
        t0 = time.perf_counter()
        fn()
        calls.append(max(3, int(0.05 / max(time.perf_counter() - t0, 1e-7))))
    wall = [[] for _ in fns]
    cpu = [[] for _ in fns]
    for _ in range(repeat):
        for i, fn in enumerate(fns):
            t0, c0 = time.perf_counter(), time.process_time()
            for _ in range(calls[i]):
                fn()
            wall[i].append((time.perf_counter() - t0) / calls[i])
            cpu[i].append((time.process_time() - c0) / calls[i])
    return [(float(np.median(w)), float(np.median(c))) for w, c in zip(wall, cpu, strict=True)]


def relative(a, b) -> float:
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


def bench(label: str, repeat: int) -> list[tuple]:
    from tetherocp.codegen import compile_functions, find_compiler
    from tetherocp.codegen.kernel import Kernel
    from tetherocp.scenario import load_scenario
    from tetherocp.simulation import build_experiment

    scenario = load_scenario(CASE4).with_value("filter.process_noise", NOISES[label])
    exp = build_experiment(scenario)
    ukf = exp.ukf
    x, S, p = exp.x_est0, exp.s0, np.array([0.3, 4.0])
    w = [np.zeros(ukf.nw)] if ukf.augmented else []
    y = np.asarray(ukf.h(x, *w, p)).ravel() + 0.01
    args_p, args_u = (x, S, p, exp.sqrt_q), (x, S, y, p, exp.sqrt_r)
    built, reference = [], None
    for name, build in builds(find_compiler()).items():
        t0 = time.perf_counter()
        lib = compile_functions([ukf.predict, ukf.update], f"bench_kernels_{label}",
                                build=build)
        t_compile = time.perf_counter() - t0
        kp, ku = Kernel(lib[ukf.predict.name()]), Kernel(lib[ukf.update.name()])
        out = [np.array(o, copy=True) for o in kp(*args_p)]
        again = [np.array(o, copy=True) for o in kp(*args_p)]
        same = all(np.array_equal(a, b) for a, b in zip(out, again, strict=True))
        if reference is None:
            reference = out
        diff = max(relative(a, b) for a, b in zip(out[:2], reference[:2], strict=True))
        built.append((name, kp, ku, diff, same, t_compile, lib.from_cache))
        print(f"  {label} {name}: {'cached' if lib.from_cache else f'compiled in {t_compile:.0f} s'}",
              flush=True)
    fns = [f for _, kp, ku, *_ in built
           for f in (lambda kp=kp: kp(*args_p), lambda ku=ku: ku(*args_u))]
    times = interleaved_times(fns, repeat)
    rows = []
    for k, (name, _, _, diff, same, t_compile, cached) in enumerate(built):
        rows.append((label, ukf.L, name, times[2 * k], times[2 * k + 1], diff, same,
                     t_compile, cached))
    return rows


def bench_qr(repeat: int) -> list[tuple]:
    """The generated QR in each build and LAPACK's dgeqrf: (shape, label, wall s) rows."""
    from scipy.linalg import lapack

    from tetherocp.codegen import compile_functions, find_compiler
    from tetherocp.codegen.kernel import Kernel
    from tetherocp.estimation.factorizations import tria_function

    rng = np.random.default_rng(0)
    rows = []
    for n, m in ((32, 96), (32, 128)):
        f = tria_function(n, m)
        a = rng.normal(size=(n, m))
        names, fns = [], []
        for name, build in builds(find_compiler()).items():
            k = Kernel(compile_functions([f], f"bench_qr_{m}", build=build)[f.name()])
            names.append(f"kernel, {name}")
            fns.append(lambda k=k, a=a: k(a))
        at = np.asfortranarray(a.T)
        names.append("LAPACK dgeqrf (SciPy)")
        fns.append(lambda at=at: lapack.dgeqrf(at))
        for name, (wall, _) in zip(names, interleaved_times(fns, repeat), strict=True):
            rows.append((f"{n} x {m}", name, wall))
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=15,
                        help="rounds of timed batches (median)")
    parser.add_argument("--only", choices=sorted(NOISES), help="one noise model only")
    args = parser.parse_args(argv)
    rows = []
    for label in ([args.only] if args.only else list(NOISES)):
        rows += bench(label, args.repeat)
    print(f"\nn = 8 SR-UKF per call, medians of {args.repeat} rounds (wall / CPU µs); "
          "difference: predict's mean and factor against the portable build, relative")
    print(f"{'noise':<10}{'L':>4}  {'build':<32}{'predict':>16}{'update':>16}"
          f"{'vs portable':>13}{'same bits':>11}")
    base = {}
    for label, L, name, tp, tu, diff, same, _, _ in rows:
        base.setdefault(label, tp[1])
        print(f"{label:<10}{L:>4}  {name:<32}{1e6 * tp[0]:>8.1f} /{1e6 * tp[1]:>6.1f}"
              f"{1e6 * tu[0]:>9.1f} /{1e6 * tu[1]:>6.1f}{diff:>13.1e}{'yes' if same else 'NO':>11}"
              f"   predict {base[label] / tp[1]:.2f}x")
    print("\nThe QR of the predict's compound matrix alone (median wall µs a call)")
    for shape, name, t in bench_qr(args.repeat):
        print(f"  {shape:<10}{name:<44}{1e6 * t:>8.1f}")
    return 0 if all(r[6] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
