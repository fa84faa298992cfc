"""Periodic orbits: LGL collocation against SciPy's ``solve_bvp`` and single shooting.

Run as a plain script (about 1–2 minutes on the 2-core development machine)::

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_periodic.py
    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_periodic.py --scaling   # cost vs N only

All methods solve the same model (``problem.model.rhs`` with the problem's current law) in
one process, and every orbit is judged the same way: its start point is integrated over
one period with CVODES at rtol = atol = 1e-12 (:func:`tetherocp.models.propagate`) and
the table shows ``max |x(2 pi) - x(0)|``. Peers get their best configuration: the
``solve_bvp`` right-hand side and its exact Jacobian are one mapped CasADi Function over
the mesh, evaluated through preallocated buffers (:class:`tetherocp.codegen.Kernel`), kept
across runs and compiled to C under the rule LGL's Newton kernels follow (small models,
:data:`~tetherocp.collocation.transcription.COMPILE_MAX_INSTRUCTIONS`), its tolerance
and initial mesh are scanned (:data:`BVP_TOLS` x :data:`BVP_MESHES`) and the goal
compares against the fastest run as accurate as LGL's; shooting uses the accurate
propagator directly. Every method starts from the equilibrium (zero state).
Quick runs are timed as the best of :data:`QUICK_REPEAT` (for every method alike); wall
and CPU seconds are both printed because the machine may be shared (wall > CPU then).

Printed: the dumbbell 25 deg table (LGL N = 150 on the global polynomial and on K
segments, ``solve_bvp`` at each tolerance with its fastest initial mesh, shooting), the
flexible n = 8 Fig. 9 table (LGL N = 150 with both stability methods, ``solve_bvp``), the
two goals, the cost of a periodic solve against N
with fitted exponents (alone with ``--scaling``), and the Floquet-multiplier convergence
with N for one dumbbell and one flexible orbit.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import casadi as ca
import numpy as np
from scipy.integrate import solve_bvp
from scipy.optimize import root

import tetherocp
from tetherocp.codegen.kernel import Kernel, kernel_for
from tetherocp.collocation.floquet import floquet_multipliers, monodromy_by_integration
from tetherocp.collocation.start import COARSE_NODES
from tetherocp.collocation.transcription import COMPILE_MAX_INSTRUCTIONS
from tetherocp.models import propagate
from tetherocp.periodic import orbit as orbit_api
from tetherocp.periodic.family import family_parameters

ROOT = Path(__file__).resolve().parent.parent
PERIOD = 2.0 * np.pi
CONVERGENCE_NODES = (20, 40, 80, 150, 200)
SCALING_NODES = (40, 60, 80, 100, 150, 200)
#: Repeats of the runs of a few milliseconds (the best is kept): on a shared machine one
#: of three is often interrupted.
QUICK_REPEAT = 7
#: solve_bvp settings scanned for the dumbbell: tolerance x initial mesh points.
BVP_TOLS = (1e-6, 1e-7, 5e-8, 2e-8, 1e-8)
BVP_MESHES = (101, 201, 401)
#: Segments tried for the dumbbell at N = 150 (degrees 30, 25, 15).
SEGMENTS = (5, 6, 10)
#: "As accurate": integrated residual within this factor of LGL's (the 1e-12 yardstick
#: itself is good to a few 1e-11 on the dumbbell, so residuals are equal only to that).
EQUAL_RESIDUAL = 2.0


def load(name: str):
    return tetherocp.load_problem(ROOT / "problems" / f"{name}.toml")


def timed(fn, repeat: int = 1):
    """(result of the last call, best wall s, CPU s of that call)."""
    best = (np.inf, np.inf)
    out = None
    for _ in range(repeat):
        w, c = time.perf_counter(), time.process_time()
        out = fn()
        best = min(best, (time.perf_counter() - w, time.process_time() - c))
    return out, best[0], best[1]


def periodicity_residual(problem, x0) -> float:
    """max |x(2 pi) - x(0)| after one period from x0 at 1e-12 (the common yardstick)."""
    xs = propagate(problem.model.rhs, x0, [0.0, PERIOD], problem.current.function,
                   rtol=1e-12, atol=1e-12)
    return float(np.max(np.abs(xs[-1] - xs[0])))


#: The ``solve_bvp`` callbacks by (problem, mesh size), kept across runs as LGL's
#: collocations are (solve_bvp's mesh size changes as it refines).
_BVP_KERNELS: dict[tuple[str, int], Kernel] = {}


class BvpModel:
    """``solve_bvp`` callbacks for a problem: f and df/dx mapped over the mesh.

    The mapped Functions run in C when LGL's Newton kernels of the problem do (the same
    back end for both: compiled for small models, see
    :data:`~tetherocp.collocation.transcription.COMPILE_MAX_INSTRUCTIONS`).
    """

    def __init__(self, problem):
        model, law = problem.model, problem.current
        self.nx = model.rhs.size1_in(0)
        x = ca.SX.sym("x", self.nx)
        nu = ca.SX.sym("nu")
        f = model.rhs(x, nu, law.expression(nu))
        jac = ca.jacobian(f, x)
        self.fj = ca.Function("f_jac", [x, nu], [f, ca.densify(jac)])
        self.name = problem.name
        small = ca.Function("df_dx", [x, nu], [jac]).n_instructions() <= COMPILE_MAX_INSTRUCTIONS
        self.backend = "auto" if small else "vm"
        self.nfev = 0

    def _eval(self, t, y):
        key = (self.name, t.size)
        if key not in _BVP_KERNELS:
            _BVP_KERNELS[key] = kernel_for(self.fj.map(t.size), self.backend)
        return _BVP_KERNELS[key](y, t[None, :])

    def fun(self, t, y):
        self.nfev += 1
        return self._eval(t, y)[0]

    def jac(self, t, y):
        a = self._eval(t, y)[1]  # (nx, m nx): A_k side by side
        return a.reshape(self.nx, t.size, self.nx).transpose(0, 2, 1)

    @staticmethod
    def bc(ya, yb):
        return ya - yb  # periodicity

    def bc_jac(self, ya, yb):
        return np.eye(self.nx), -np.eye(self.nx)


def run_bvp(problem, tol: float, max_nodes: int, mesh_points: int = 101):
    """solve_bvp from the equilibrium (zero state), the same start as LGL's."""
    bvp = BvpModel(problem)
    mesh = np.linspace(0.0, PERIOD, mesh_points)
    sol = solve_bvp(bvp.fun, bvp.bc, mesh, np.zeros((bvp.nx, mesh.size)), fun_jac=bvp.jac,
                    bc_jac=bvp.bc_jac, tol=tol, max_nodes=max_nodes)
    return sol


def run_shooting(problem):
    """Single shooting: root of x0 -> x(2 pi) - x0 (MINPACK hybrd, finite-difference
    Jacobian), each evaluation one 1e-12 propagation."""
    model, law = problem.model, problem.current
    nx = model.rhs.size1_in(0)
    calls = [0]

    def defect(x0):
        calls[0] += 1
        xs = propagate(model.rhs, x0, [0.0, PERIOD], law.function, rtol=1e-12, atol=1e-12)
        return xs[-1] - x0

    sol = root(defect, np.zeros(nx), method="hybr", options={"xtol": 1e-13})
    return sol, calls[0]


def fmt_row(cols, widths):
    return "  ".join(str(c).rjust(w) if i else str(c).ljust(w) for i, (c, w) in
                     enumerate(zip(cols, widths, strict=True)))


def print_table(title, header, rows):
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]
    print(f"\n{title}")
    print(fmt_row(header, widths))
    print("  ".join("-" * w for w in widths))
    for r in rows:
        print(fmt_row(r, widths))


HEADER = ("method", "wall s", "cpu s", "iterations", "mesh", "|x(2pi)-x(0)|", "note")


def build_collocations(problem, nodes: int):
    """The collocations a solve from the equilibrium uses: the coarse start's and N's."""
    if nodes > COARSE_NODES:
        orbit_api.collocation_for(problem, COARSE_NODES)
    return orbit_api.collocation_for(problem, nodes)


def lgl_rows(problem, nodes: int = 150, stability=True):
    """Build, solve and (optionally) both stability computations, timed separately."""
    colloc, t_build, c_build = timed(lambda: build_collocations(problem, nodes))
    orb, t_solve, c_solve = timed(lambda: orbit_api.solve(problem, nodes, stability=()),
                                  repeat=QUICK_REPEAT if problem.kind == "dumbbell" else 1)
    resid = periodicity_residual(problem, orb.x[0])
    rows = [
        (f"LGL N={nodes} build (cached)", f"{t_build:.3f}", f"{c_build:.3f}", "", "", "",
         f"once per model structure and N (and N={COARSE_NODES}, the coarse "
         "start)"),
        (f"LGL N={nodes} solve", f"{t_solve:.3f}", f"{c_solve:.3f}", orb.iterations,
         orb.nodes, f"{resid:.1e}", f"{orb.solver}, {orb.status}"),
    ]
    totals = {"solve": (t_solve, c_solve), "resid": resid, "orbit": orb,
              "build": (t_build, c_build)}
    if stability:
        p = family_parameters(problem)
        m_col, t_col, c_col = timed(lambda: colloc.monodromy(orb.x, p))
        st = colloc.last_monodromy_stats
        m_int, t_int, c_int = timed(lambda: monodromy_by_integration(colloc.rhs, orb.x[0], p))
        mu_c, mu_i = floquet_multipliers(m_col), floquet_multipliers(m_int)
        rows.append(("  stability: collocation", f"{t_col:.3f}", f"{c_col:.3f}", "", "", "",
                     f"segmented K={st['segments']}, est. err {st['error_estimate']:.0e}, "
                     f"max|mu| {abs(mu_c[0]):.7f}"))
        rows.append(("  stability: integration", f"{t_int:.3f}", f"{c_int:.3f}", "", "", "",
                     f"DOP853 1e-12, max|mu| {abs(mu_i[0]):.7f}, "
                     f"|mu_c - mu_i| {set_distance(mu_c, mu_i):.0e}"))
        tw = t_solve + t_col + t_int
        tc = c_solve + c_col + c_int
        rows.append(("  solve + stability", f"{tw:.3f}", f"{tc:.3f}", "", "", "",
                     f"with build: {tw + t_build:.2f} s wall"))
        totals["with_stability"] = (tw, tc)
    return rows, totals


def bvp_row(problem, tol, max_nodes, meshes=(101,)):
    """solve_bvp at ``tol`` from each initial mesh size; the row of the fastest success."""
    best = None
    for mesh in meshes:
        sol, t, c = timed(lambda m=mesh: run_bvp(problem, tol, max_nodes, m),
                          repeat=QUICK_REPEAT if problem.kind == "dumbbell" else 1)
        if best is None or (sol.success, -t) > (best[0].success, -best[1]):
            best = (sol, t, c, mesh)
    sol, t, c, mesh = best
    resid = periodicity_residual(problem, sol.y[:, 0]) if sol.success else np.nan
    note = "converged" if sol.success else f"FAILED: {sol.message}"
    scanned = f"fastest of initial meshes {meshes}, " if len(meshes) > 1 else ""
    row = (f"solve_bvp tol={tol:.0e}", f"{t:.3f}", f"{c:.3f}", sol.niter,
           f"{mesh}->{sol.x.size}", f"{resid:.1e}",
           f"{note} ({scanned}max_nodes {max_nodes})")
    return row, (t, c, resid, sol.success, mesh)


def set_distance(a, b) -> float:
    """Hausdorff distance of two multiplier sets (no pairing by sort order)."""
    d = np.abs(np.asarray(a)[:, None] - np.asarray(b)[None, :])
    return float(max(np.max(np.min(d, axis=1)), np.max(np.min(d, axis=0))))


def distinct_moduli(mu, count: int = 3) -> list[float]:
    """The largest moduli with conjugate pairs (equal moduli) counted once."""
    out: list[float] = []
    for r in np.abs(mu):
        if not out or abs(r - out[-1]) > 1e-9 * max(1.0, r):
            out.append(float(r))
        if len(out) == count:
            break
    return out


def convergence_table(name: str):
    problem = load(name)
    p = family_parameters(problem)
    base = orbit_api.solve(problem, 150, stability=())
    rows = []
    results = {}
    for n in CONVERGENCE_NODES:
        orb = orbit_api.solve(problem, n, guess=base, stability=())
        colloc = orbit_api.collocation_for(problem, n)
        (m_seg, t_seg, _) = timed(lambda c=colloc, o=orb: c.monodromy(o.x, p))
        st = dict(colloc.last_monodromy_stats)
        m_glob, t_glob, _ = timed(lambda c=colloc, o=orb: c.monodromy(o.x, p, method="global"))
        results[n] = (orb, floquet_multipliers(m_seg), floquet_multipliers(m_glob), st,
                      t_seg, t_glob)
    # The integrated reference from the finest orbit's start point.
    finest = results[CONVERGENCE_NODES[-1]][0]
    m_int, t_int, _ = timed(lambda: monodromy_by_integration(
        orbit_api.collocation_for(problem, finest.nodes - 1).rhs, finest.x[0], p))
    mu_int = floquet_multipliers(m_int)
    for n, (_orb, mu_seg, mu_glob, st, t_seg, t_glob) in results.items():
        top = distinct_moduli(mu_seg)
        rows.append((n, f"{top[0]:.10f}", ", ".join(f"{v:.7f}" for v in top[1:]),
                     f"{set_distance(mu_seg, mu_int):.1e}", st["segments"], f"{t_seg:.2f}",
                     f"{abs(mu_glob[0]):.7f}", f"{set_distance(mu_glob, mu_int):.1e}",
                     f"{t_glob:.2f}"))
    top = distinct_moduli(mu_int)
    rows.append(("integrated", f"{top[0]:.10f}", ", ".join(f"{v:.7f}" for v in top[1:]), "",
                 "", f"{t_int:.2f}", "", "", ""))
    header = ("N", "max|mu|", "next |mu|", "d(mu, int)", "K", "s", "global max|mu|",
              "global d(mu, int)", "global s")
    print_table(f"Floquet multipliers vs N: {name} (collocation = segmented default; "
                f"'global' = orbit nodes, node 0 dropped; integrated = DOP853 1e-12 from "
                f"x(0) of N={CONVERGENCE_NODES[-1]}; d = Hausdorff distance of the "
                "multiplier sets; conjugate pairs counted once)", header, rows)


def scaling_table(name: str, nodes=SCALING_NODES, repeat: int = QUICK_REPEAT):
    """Cost of one periodic solve from the equilibrium against N, with fitted exponents.

    Two solves per N: the public one (:func:`tetherocp.periodic.orbit.solve`, with its
    coarse start above N = COARSE_NODES; stability not computed) and Newton on N alone
    from the equilibrium (:meth:`PeriodicCollocation.solve`), which shows how the
    transcription's own cost grows. The exponents are least-squares slopes of log(CPU s)
    against log(N) (CPU, not wall: the machine may be shared), the public solve's over
    the N above the coarse degree, where it always takes the same path. The build of
    the collocations is timed once beside them.
    """
    problem = load(name)
    p = family_parameters(problem)
    rows, fit_api, fit_direct = [], [], []
    for n in nodes:
        colloc, t_build, _ = timed(lambda n=n: build_collocations(problem, n))
        orb, t, c = timed(lambda n=n: orbit_api.solve(problem, n, stability=()), repeat=repeat)
        resid = periodicity_residual(problem, orb.x[0])
        zero = np.zeros((n + 1, colloc.nx))
        res, t_d, c_d = timed(lambda c=colloc, z=zero: c.solve(z, p), repeat=repeat)
        stats = colloc.last_solve_stats
        how = (f"GMRES {stats['gmres_iterations']} it." if "gmres_iterations" in stats else
               f"{stats.get('dense_factorizations', 0)} LU of {colloc.dense_size}^2")
        rows.append((n, f"{t * 1e3:.1f}", f"{c * 1e3:.1f}", orb.iterations, f"{resid:.1e}",
                     f"{t_d * 1e3:.1f}", f"{c_d * 1e3:.1f}", res.iterations, how,
                     f"{t_build:.2f}"))
        fit_direct.append((n, c_d))
        if n > COARSE_NODES:
            fit_api.append((n, c))
    header = ("N", "solve ms", "cpu ms", "Newton steps", "|x(2pi)-x(0)|",
              "N alone ms", "cpu ms", "steps", "linear solves", "build s")
    print_table(f"Cost of a periodic solve vs N: {name} (best of {repeat}; 'solve' = "
                f"orbit.solve from the equilibrium, coarse start N={COARSE_NODES} "
                "above it, steps of all grids; 'N alone' = Newton on N from the "
                "equilibrium)", header, rows)
    for label, fit in (("solve", fit_api), ("N alone", fit_direct)):
        if len(fit) >= 2:
            slope = np.polyfit(np.log([f[0] for f in fit]), np.log([f[1] for f in fit]), 1)[0]
            print(f"  {label}: CPU time ~ N^{slope:.2f} for N = {fit[0][0]}..{fit[-1][0]}")


def scaling():
    scaling_table("dumbbell_i25_eps1.2_var", repeat=QUICK_REPEAT)
    scaling_table("flexible_n8_fig9", repeat=5)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scaling", action="store_true",
                        help="print only the cost of a periodic solve against N")
    args = parser.parse_args()
    if os.environ.get("OPENBLAS_NUM_THREADS") != "1":
        print("note: OPENBLAS_NUM_THREADS is not 1; BLAS threads may distort the timings")
    if args.scaling:
        scaling()
        return
    start = time.perf_counter()
    print(f"tetherocp periodic-orbit benchmark (casadi {ca.__version__}, numpy {np.__version__})")

    # ---------------------------------------------------------------- dumbbell 25 deg
    db = load("dumbbell_i25_eps1.2_var")
    rows, lgl_db = lgl_rows(db)
    # N = 150 (the paper's) is more than the dumbbell needs: also the smallest N whose
    # integrated residual is within 2x of N = 150's, for an equal-accuracy comparison.
    lgl_small = None
    for n in (60, 80, 100, 125):
        orbit_api.collocation_for(db, n)
        orb, t, c = timed(lambda n=n: orbit_api.solve(db, n, stability=()),
                          repeat=QUICK_REPEAT)
        resid = periodicity_residual(db, orb.x[0])
        if resid <= 2 * lgl_db["resid"]:
            lgl_small = (n, t, resid)
            rows.append((f"LGL N={n} solve", f"{t:.3f}", f"{c:.3f}", orb.iterations, orb.nodes,
                         f"{resid:.1e}", "smallest N (of 60, 80, 100, 125) as accurate as 150"))
            break
    # The same N on K segments (condensed, block-banded Newton matrix), for each K whose
    # residual is as accurate as the global polynomial's.
    lgl_seg = {}
    for k in SEGMENTS:
        orbit_api.collocation_for(db, 150, collocation_segments=k)
        orb, t, c = timed(lambda k=k: orbit_api.solve(db, 150, stability=(),
                                                       collocation_segments=k),
                          repeat=QUICK_REPEAT)
        resid = periodicity_residual(db, orb.x[0])
        diff = float(np.max(np.abs(orb.x - lgl_db["orbit"].x)))
        equal = resid <= EQUAL_RESIDUAL * lgl_db["resid"]
        if equal:
            lgl_seg[k] = (t, c, resid)
        rows.append((f"LGL N=150, K={k} segments", f"{t:.3f}", f"{c:.3f}", orb.iterations,
                     orb.nodes, f"{resid:.1e}",
                     f"degree {150 // k} each; max|x - global| {diff:.0e}"
                     + ("" if equal else "; less accurate than the global polynomial")))
    bvp_db = {}
    for tol in BVP_TOLS:
        row, bvp_db[tol] = bvp_row(db, tol, 100_000, BVP_MESHES)
        rows.append(row)
    (sh, calls), t_sh, c_sh = timed(lambda: run_shooting(db))
    rows.append(("shooting (root hybr)", f"{t_sh:.3f}", f"{c_sh:.3f}", f"{calls} prop.", "",
                 f"{periodicity_residual(db, sh.x):.1e}",
                 "converged" if sh.success else f"FAILED: {sh.message}"))
    print_table("Dumbbell, 25 deg orbit, eps = 1.2 (1 + 0.5 sin 2nu) [dumbbell_i25_eps1.2_var]",
                HEADER, rows)

    # ---------------------------------------------------------------- flexible n = 8
    fx = load("flexible_n8_fig9")
    rows, lgl_fx = lgl_rows(fx)
    bvp_fx = {}
    for tol in (1e-6, 1e-8):
        row, bvp_fx[tol] = bvp_row(fx, tol, 20_000)
        rows.append(row)
    print_table("Flexible tether, n = 8, 32 states, Fig. 9 current [flexible_n8_fig9]",
                HEADER, rows)

    # ---------------------------------------------------------------- goals
    t_lgl, _ = lgl_db["solve"]
    # The cheapest solve_bvp run (of every tolerance and initial mesh) as accurate as LGL.
    ok = {tol: v for tol, v in bvp_db.items()
          if v[3] and v[2] <= EQUAL_RESIDUAL * lgl_db["resid"]}
    print("\nGoals")
    if ok:
        tol = min(ok, key=lambda k: ok[k][0])
        t_bvp, c_bvp, r_bvp, _, mesh = ok[tol]
        ratio = t_bvp / t_lgl
        c_lgl = lgl_db["solve"][1]
        print(f"  dumbbell: LGL N=150 solve {t_lgl * 1e3:.2f} ms (CPU {c_lgl * 1e3:.2f}; residual "
              f"{lgl_db['resid']:.1e}) vs solve_bvp tol={tol:.0e}, {mesh} initial nodes, "
              f"{t_bvp * 1e3:.1f} ms (CPU {c_bvp * 1e3:.1f}; residual {r_bvp:.1e}, the fastest "
              f"within {EQUAL_RESIDUAL:g}x of LGL's): {ratio:.1f}x faster (CPU "
              f"{c_bvp / c_lgl:.1f}x) -> goal >= 10x {'MET' if ratio >= 10 else 'NOT MET'}")
        for k, (t, c, r) in lgl_seg.items():
            print(f"            LGL N=150 on K={k} segments {t * 1e3:.2f} ms (CPU "
                  f"{c * 1e3:.2f}; residual {r:.1e}): {t_bvp / t:.1f}x faster (CPU "
                  f"{c_bvp / c:.1f}x) -> {'MET' if t_bvp / t >= 10 else 'NOT MET'}")
        if lgl_small:
            n, t, r = lgl_small
            print(f"            LGL N={n} solve {t * 1e3:.2f} ms (residual {r:.1e}): "
                  f"{t_bvp / t:.1f}x faster -> {'MET' if t_bvp / t >= 10 else 'NOT MET'}")
    else:
        print("  dumbbell: no solve_bvp run reached LGL's integrated accuracy")
    tw, tc = lgl_fx["with_stability"]
    tb, cb = lgl_fx["build"]
    print(f"  flexible n=8, N=150: build + solve + both stability methods {tw + tb:.2f} s wall "
          f"({tc + cb:.2f} s CPU) -> goal <= 1.5 s {'MET' if tw + tb <= 1.5 else 'NOT MET'}")
    ok_fx = {tol: v for tol, v in bvp_fx.items() if v[3]}
    if ok_fx:
        tol_best = min(ok_fx, key=lambda k: ok_fx[k][2])
        print(f"  flexible: solve_bvp {ok_fx[tol_best][0]:.2f} s at tol={tol_best:.0e} "
              f"(residual {ok_fx[tol_best][2]:.1e}) vs LGL solve {lgl_fx['solve'][0]:.2f} s "
              f"(residual {lgl_fx['resid']:.1e}): "
              f"{ok_fx[tol_best][0] / lgl_fx['solve'][0]:.0f}x")

    scaling()

    # ---------------------------------------------------------------- convergence
    convergence_table("dumbbell_i45_eps1.5")
    convergence_table("flexible_n8_fig9")
    print(f"\ntotal {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
