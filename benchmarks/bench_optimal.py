"""Optimal periodic current: the global LGL transcription beside the segmented one.

Run as a plain script (tens of minutes on the 2-core development machine; the global
transcription at n = 4, N = 150 and at n = 8 dominates)::

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_optimal.py [--skip-n8] [--skip-variants]
        [--repeats R]

Each problem is solved with the single global LGL polynomial (``segments = 1``, the
default) and, side by side in the same process, with K LGL segments of degree P = N/K
(:mod:`tetherocp.collocation.segmented`), from the same start. Printed per row: the median
wall and CPU seconds over R repeats of the optimum (NLP build, start and IPOPT; the Floquet
multipliers are left out, they cost what they cost for ``tetherocp periodic``), IPOPT's
iterations in each repeat (they vary between identical runs: round-off in the BLAS kernels
changes the path on these ill-conditioned KKT systems), the objective and its relative
difference from the global optimum, the largest |μ| (collocation) of the stored orbit, and
``|x - fixed|``: the largest difference between the stored orbit (for K > 1 interpolated
onto the global nodes) and the fixed-law orbit of its own stored law solved on the global
nodes by Newton. The peer column is that fixed-law solve's wall time.

Targets: the dumbbell at N = 150 from a cold start in at most 3 s, the flexible n = 4 in
at most 60 s; n = 8 is measured. The segmented rows also run the IPOPT variants of
:data:`VARIANTS` (``--skip-variants`` leaves them out). Every repeat builds its NLP (the cache of built
NLPs is cleared), except in the dumbbell's "NLP reused" rows, which re-solve at another bound
with the NLP just built (only the constraint bounds change); their "vs K=1" is 0 by
construction.
"""

from __future__ import annotations

import statistics
import sys
import time

import numpy as np

import tetherocp
from tetherocp.periodic import solve
from tetherocp.periodic.optimal import nlp, optimize, with_bounds
from tetherocp.periodic.orbit import compute_stability

#: IPOPT option sets measured beside the defaults (METIS ordering, exact Hessian, MUMPS).
VARIANTS = {
    "L-BFGS": {"hessian_approximation": "limited-memory"},
    "AMD": {"mumps_pivot_order": 0},
    "PORD": {"mumps_pivot_order": 4},
    "mem 200": {"mumps_mem_percent": 200},
    "SPRAL": {"linear_solver": "spral"},
}


def _timed(fn):
    wall, cpu = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - wall, time.process_time() - cpu


def _flexible(segments: int):
    problem = tetherocp.load_problem("optimize_flexible_n4_drag")
    if segments != 4:
        problem = problem.with_value("tether.segments", segments)
    return problem


def _cold(problem, opts, reuse):
    if not reuse:
        nlp._CACHE.clear()  # every repeat builds its NLP, as a first call does
    return optimize(problem, stability=(), ipopt_options=opts)


def _row(label, problem, nodes, k, name, opts, repeats, reference, reuse=False):
    """Solve ``repeats`` times and print one row; returns the last optimum."""
    problem = with_bounds(problem, nodes=nodes, segments=k)
    runs = [_timed(lambda: _cold(problem, opts, reuse)) for _ in range(repeats)]
    orbit = runs[-1][0]
    opt = orbit.optimum
    wall = statistics.median(r[1] for r in runs)
    cpu = statistics.median(r[2] for r in runs)
    iters = "/".join(str(r[0].optimum.iterations) for r in runs)
    fixed = solve(orbit.problem, nodes=nodes, guess=orbit, stability=())
    mu = compute_stability(orbit, methods=("collocation",))["collocation"].max_modulus
    ref = reference.optimum.objective_value if reference is not None else opt.objective_value
    diff = opt.objective_value / ref - 1.0
    print(f"{label:34s} {nodes:4d} {k:3d} {nodes // k:4d} {name:>8s} {wall:8.2f} {cpu:8.2f} "
          f"{iters:>12s} {opt.objective_value:12.8g} {diff:9.1e} {mu:9.6f} "
          f"{np.max(np.abs(orbit.x - fixed.x)):9.1e}", flush=True)
    return orbit


def main(argv=None) -> int:
    """Print the table; ``--skip-n8`` leaves out the n = 8 rows."""
    argv = sys.argv[1:] if argv is None else argv
    repeats = int(argv[argv.index("--repeats") + 1]) if "--repeats" in argv else 3
    dumbbell = tetherocp.load_problem("optimize_dumbbell_drag")
    # (label, problem, N, segment counts beside the global polynomial)
    rows = [("dumbbell, cold start", dumbbell, 150, (5, 15)),
            ("flexible n = 4, fixed-law start", _flexible(4), 80, (8, 5)),
            ("flexible n = 4, fixed-law start", _flexible(4), 150, (15, 10))]
    if "--skip-n8" not in argv:
        rows.append(("flexible n = 8, fixed-law start", _flexible(8), 80, (8, 5)))
    variants = {} if "--skip-variants" in argv else VARIANTS
    print(f"{'problem':34s} {'N':>4s} {'K':>3s} {'P':>4s} {'options':>8s} {'wall s':>8s} "
          f"{'cpu s':>8s} {'iterations':>12s} {'objective':>12s} {'vs K=1':>9s} "
          f"{'max|mu|':>9s} {'|x-fixed|':>9s}   peer: fixed-law orbit wall s")
    for label, problem, nodes, segments in rows:
        _, peer_wall, _ = _timed(lambda p=problem, n=nodes: solve(p, nodes=n, stability=()))
        print(f"{'':34s} peer {peer_wall:.3f} s")
        bounded = (with_bounds(problem, theta_max_deg=20.0, phi_max_deg=20.0)
                   if problem is dumbbell else None)
        reference = _row(label, problem, nodes, 1, "default", None, repeats, None)
        if problem is dumbbell:
            _row("  20 deg bound, NLP reused", bounded, nodes, 1, "default", None, 1, None,
                 reuse=True)
        for i, k in enumerate(segments):
            _row(label, problem, nodes, k, "default", None, repeats, reference)
            if problem is dumbbell and i == 0:
                _row("  20 deg bound, NLP reused", bounded, nodes, k, "default", None, 1, None,
                     reuse=True)
            for name, opts in (variants.items() if i == 0 else ()):
                _row(label, problem, nodes, k, name, opts, repeats, reference)
    return 0


if __name__ == "__main__":
    sys.exit(main())
