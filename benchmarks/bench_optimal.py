"""Optimal periodic current: IPOPT on the LGL transcription, beside the fixed-law solve.

Run as a plain script (several minutes on the 2-core development machine; the n = 8
optimum dominates)::

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_optimal.py [--skip-n8]

For each problem the peer is the fixed-law periodic orbit of the same model and nodes
(:func:`tetherocp.periodic.solve`, Newton), measured in the same process. Printed per
row: wall and CPU seconds of the optimum (NLP build, start and IPOPT; the Floquet
multipliers are left out, they cost what they cost for ``tetherocp periodic``), IPOPT
iterations, the objective and the largest |μ|. Targets: the dumbbell at N = 150 from a
cold start in at most 3 s, the flexible n = 4 in at most 60 s; n = 8 is measured. Each
problem runs with the default IPOPT options and with the variants of :data:`VARIANTS`
(``--skip-variants`` leaves them out); the last dumbbell row re-solves at another bound,
which reuses the NLP built for the first (only the constraint bounds change).
"""

from __future__ import annotations

import sys
import time

import tetherocp
from tetherocp.periodic import solve
from tetherocp.periodic.optimal import optimize, with_bounds

#: IPOPT option sets measured beside the defaults.
VARIANTS = {
    "L-BFGS": {"hessian_approximation": "limited-memory"},
    "PORD": {"mumps_pivot_order": 4},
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


def main(argv=None) -> int:
    """Print the table; ``--skip-n8`` leaves out the longest row."""
    argv = sys.argv[1:] if argv is None else argv
    rows = [("dumbbell, cold start", tetherocp.load_problem("optimize_dumbbell_drag"), 150),
            ("flexible n = 4, from the fixed-law orbit", _flexible(4), 80),
            ("flexible n = 4, from the fixed-law orbit", _flexible(4), 150)]
    if "--skip-n8" not in argv:
        rows.append(("flexible n = 8, from the fixed-law orbit", _flexible(8), 80))
    variants = {"default": None} if "--skip-variants" in argv else {"default": None, **VARIANTS}
    print(f"{'problem':44s} {'options':>8s} {'N':>4s} {'wall s':>8s} {'cpu s':>8s} {'iter':>5s} "
          f"{'objective':>12s} {'max|mu|':>9s}   peer: fixed-law orbit wall s")
    dumbbell = rows[0][1]
    rows = [(f"{label}", problem, nodes, name, opts) for label, problem, nodes in rows
            for name, opts in variants.items()]
    rows.insert(1, ("dumbbell, cold start, |θ|,|φ| <= 20 deg, NLP reused",
                                with_bounds(dumbbell, theta_max_deg=20.0, phi_max_deg=20.0),
                                150, "default", None))
    for label, problem, nodes, name, opts in rows:
        _, peer_wall, _ = _timed(lambda p=problem, n=nodes: solve(p, nodes=n, stability=()))
        orbit, wall, cpu = _timed(lambda p=problem, n=nodes, o=opts: optimize(
            p, nodes=n, stability=(), ipopt_options=o))
        opt = orbit.optimum
        from tetherocp.periodic.orbit import compute_stability

        mu = max(s.max_modulus for s in compute_stability(orbit, methods=("collocation",))
                 .values())
        print(f"{label:44s} {name:>8s} {nodes:4d} {wall:8.2f} {cpu:8.2f} {opt.iterations:5d} "
              f"{opt.objective_value:10.5g} N {mu:9.6f}   {peer_wall:.3f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
