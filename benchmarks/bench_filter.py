"""Per-step cost of the SR-UKF: CasADi VM, compiled C, and FilterPy's UKF as the peer.

Dumbbell, on the settings of problems/estimate_dumbbell_fig6.toml (truth = the 45 deg,
ε̄ = 1.5 periodic orbit repeated, tension-only sensor with 0.25 N noise, 1 s filter step,
a measurement every 10 s), three orbits, the same measurements for every filter:

* SR-UKF, VM: ``predict``/``update`` Functions in CasADi's virtual machine, called
  through buffer-bound kernels from the Python loop;
* SR-UKF, C: the same Functions compiled (the default back end when a compiler exists);
* SR-UKF, C, one call: the whole run as one compiled ``mapaccum`` of the onboard step
  (update if measured + predict; open loop here), i.e. no Python per step;
* FilterPy ``UnscentedKalmanFilter`` with ``MerweScaledSigmaPoints`` (same alpha, beta,
  kappa, so the same sigma points), its process model an RK4 step of the same dumbbell
  equations written in plain NumPy below (checked against the model's CasADi rhs).

Also the flexible n = 8 filter (problems/estimate_case1.toml: 32 states, 65 sigma points,
6 sensors): predict and update in the VM and compiled, and the cold compile time.

Times are the best of several repetitions (wall clock, single thread): on a shared
machine the best is the least disturbed. Errors are the mean Euclidean tip-position
error at the measurement steps of the final orbit, m.

``--scaling`` prints instead the cost of one predict and one update of the flexible
filter against its number of segments n = 2, 4, 8, 16 (problems/simulate_case4_filtered.toml
with ``filter.segments = n``), in the VM and compiled, with additive noise
(``held_closed_form``, L = 4n) and augmented noise (``held``, the default, L = 8n + 6):
medians of several timed batches, wall and CPU time, the SX instruction counts, and the
exponent of a least-squares fit ``cost ~ n^k`` over n.

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_filter.py [--orbits 1] [--repeat 5]
    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_filter.py --scaling [--sizes 2 4 8]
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
FIG6 = ROOT / "problems" / "estimate_dumbbell_fig6.toml"
CASE1 = ROOT / "problems" / "estimate_case1.toml"
CASE4 = ROOT / "problems" / "simulate_case4_filtered.toml"


# ------------------------------------------------------------------ NumPy dumbbell peer
def numpy_dumbbell(params):
    """The dumbbell rhs, RK4 step and tension sensor of Eqs. (1)-(3) in plain NumPy."""
    si, ci = math.sin(params.inclination_rad), math.cos(params.inclination_rad)
    w0 = params.perigee_rad
    tension_scale = (params.subsatellite_mass_kg + 0.5 * params.tether_mass_kg) * \
        params.omega_rad_s**2 * params.length_m

    def rhs(x, nu, eps):
        th, ph, dth, dph = x
        u = w0 + nu
        st, ct, sp, cp = math.sin(th), math.cos(th), math.sin(ph), math.cos(ph)
        tp = sp / cp
        ddth = 2 * (dth + 1) * dph * tp - 3 * st * ct - eps * (
            si * tp * (2 * math.sin(u) * ct - math.cos(u) * st) + ci)
        ddph = -sp * cp * ((dth + 1) ** 2 + 3 * ct**2) + eps * (
            2 * math.sin(u) * st + math.cos(u) * ct) * si
        return np.array([dth, dph, ddth, ddph])

    def rk4(x, h, nu, eps):
        k1 = rhs(x, nu, eps)
        k2 = rhs(x + 0.5 * h * k1, nu + 0.5 * h, eps)
        k3 = rhs(x + 0.5 * h * k2, nu + 0.5 * h, eps)
        k4 = rhs(x + h * k3, nu + h, eps)
        return x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

    def measure(x, nu=0.0, eps=0.0):
        th, ph, dth, dph = x
        cp2 = math.cos(ph) ** 2
        tension = tension_scale * (dph**2 + (dth + 1) ** 2 * cp2 + 3 * math.cos(th) ** 2 * cp2 - 1)
        return tension * np.array([math.cos(th) * math.cos(ph), math.sin(th) * math.cos(ph),
                                   math.sin(ph)])

    return rhs, rk4, measure


def best_of(fn, repeat: int) -> float:
    """Smallest wall time of ``repeat`` calls of ``fn``, s."""
    best = math.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


# ------------------------------------------------------------------------- dumbbell
def dumbbell_problem(orbits: float):
    from tetherocp.scenario import load_scenario
    from tetherocp.simulation import build_experiment

    scenario = load_scenario(FIG6).with_value("run.orbits", float(orbits))
    exp = build_experiment(scenario)
    steps, h = exp.steps, exp.h
    nu = h * np.arange(steps + 1)
    x_true = exp.reference.interpolate(nu)
    eps = np.array([float(exp.reference_law(v)) for v in nu])
    measured = np.arange(steps + 1) % exp.measure_every == 0
    clean = np.asarray(exp.truth_model.measure.map(steps + 1)(x_true.T, nu[None, :],
                                                               eps[None, :])).T
    rng = np.random.default_rng(6)
    Y = clean + np.diag(exp.sqrt_r) * rng.standard_normal(clean.shape)
    return exp, nu, x_true, eps, measured, Y


def tip_error(exp, x_est, x_true, rows) -> float:
    tip = exp.truth_model.tip.map(len(rows))
    a = np.asarray(tip(x_est[rows].T)[0]).T
    b = np.asarray(tip(x_true[rows].T)[0]).T
    return float(np.mean(np.linalg.norm(a - b, axis=1)))


def run_srukf(exp, nu, eps, measured, Y, backend):
    """The Python-loop filter (update if measured, then predict); returns estimates, time."""
    from tetherocp.codegen.kernel import kernel_for

    predict = kernel_for(exp.ukf.predict, backend)
    update = kernel_for(exp.ukf.update, backend)
    x, S = exp.x_est0.copy(), exp.s0.copy()
    out = np.empty((nu.size, x.size))
    t_pred = t_upd = 0.0
    for k in range(nu.size):
        if measured[k]:
            t0 = time.perf_counter()
            x, S, _, _, _ = update(x, S, Y[k], [nu[k], eps[k]], exp.sqrt_r)
            t_upd += time.perf_counter() - t0
        out[k] = x
        t0 = time.perf_counter()
        x, S, _ = predict(x, S, [nu[k], eps[k]], exp.sqrt_q)
        t_pred += time.perf_counter() - t0
    return out, t_pred, t_upd


def run_filterpy(exp, nu, eps, measured, Y):
    from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

    _, rk4, measure = numpy_dumbbell(exp.filter_model.params)
    sig = exp.ukf.sigma
    points = MerweScaledSigmaPoints(4, alpha=sig.alpha, beta=sig.beta,
                                    kappa=sig.kappa_for(4))

    def fx(x, dt, nu=0.0, eps=0.0):
        return rk4(x, dt, nu, eps)

    def hx(x, nu=0.0, eps=0.0):
        return measure(x, nu, eps)

    ukf = UnscentedKalmanFilter(dim_x=4, dim_z=3, dt=exp.h, hx=hx, fx=fx, points=points)
    ukf.x = exp.x_est0.copy()
    ukf.P = exp.s0 @ exp.s0.T
    ukf.Q = exp.sqrt_q @ exp.sqrt_q.T
    ukf.R = exp.sqrt_r @ exp.sqrt_r.T
    out = np.empty((nu.size, 4))
    t_pred = t_upd = 0.0
    for k in range(nu.size):
        if measured[k]:
            t0 = time.perf_counter()
            ukf.update(Y[k], nu=nu[k], eps=eps[k])
            t_upd += time.perf_counter() - t0
        out[k] = ukf.x
        t0 = time.perf_counter()
        ukf.predict(nu=nu[k], eps=eps[k])
        t_pred += time.perf_counter() - t0
    return out, t_pred, t_upd


def bench_dumbbell(orbits: float, repeat: int):
    from tetherocp.codegen import compiled
    from tetherocp.codegen.kernel import Kernel
    from tetherocp.onboard.step import onboard_steps_function

    exp, nu, x_true, eps, measured, Y = dumbbell_problem(orbits)
    rhs_np, _, measure_np = numpy_dumbbell(exp.filter_model.params)
    # the peer's equations are the model's: same numbers at a random point
    rng = np.random.default_rng(0)
    xr = rng.normal(size=4) * 0.3
    assert np.allclose(rhs_np(xr, 0.7, 1.5), np.asarray(exp.filter_model.rhs(xr, 0.7, 1.5)).ravel(),
                       rtol=1e-12, atol=1e-12)
    assert np.allclose(measure_np(xr), np.asarray(exp.filter_model.measure(xr, 0.7, 1.5)).ravel(),
                       rtol=1e-12, atol=1e-9)
    steps, n_upd = nu.size, int(measured.sum())
    # the error is taken over the final orbit, after the initial transient
    rows = np.flatnonzero(measured & (nu >= nu[-1] - 2 * np.pi))
    results = {}
    for label, backend in (("SR-UKF, CasADi VM", "vm"), ("SR-UKF, compiled C", "c")):
        run_srukf(exp, nu[:20], eps, measured, Y, backend)  # build/load outside the timing
        best = None
        for _ in range(repeat):
            est, tp, tu = run_srukf(exp, nu, eps, measured, Y, backend)
            if best is None or tp + tu < best[1] + best[2]:
                best = (est, tp, tu)
        results[label] = best
    try:
        best = None
        for _ in range(repeat):
            est, tp, tu = run_filterpy(exp, nu, eps, measured, Y)
            if best is None or tp + tu < best[1] + best[2]:
                best = (est, tp, tu)
        results["FilterPy UKF, NumPy RK4"] = best
    except np.linalg.LinAlgError as exc:
        results["FilterPy UKF, NumPy RK4"] = (None, math.nan, math.nan, str(exc))

    # whole run in compiled mapaccum calls (chunks of `chunk` steps)
    chunk = 100
    many = Kernel(compiled(onboard_steps_function(exp, chunk)))
    n = steps - steps % chunk

    def onboard_run():
        x, S, u = exp.x_est0.copy(), exp.s0.copy(), float(eps[0])
        est = np.empty((n, 4))
        for s in range(0, n, chunk):
            sl = slice(s, s + chunk)
            X, S, U, XU, _, _ = many(x, S, u, Y[sl].T, measured[sl][None, :].astype(float),
                                     nu[sl][None, :], [0.0, 0.0])
            est[sl] = XU.T
            x, u = X[:, -1], float(np.ravel(U)[-1])
        return est

    est_onboard = onboard_run()
    t_onboard = best_of(onboard_run, max(repeat, 30))  # ~0.05 s a run: repeats are cheap

    print(f"\nDumbbell SR-UKF (L = 4, 9 sigma points), {orbits:g} orbits: {steps} steps, "
          f"{n_upd} updates (tension only, 0.25 N), best of {repeat}; tip error: mean over "
          "the final orbit")
    print(f"{'filter':<32}{'predict us':>12}{'update us':>12}{'us/step':>10}{'speed-up':>10}"
          f"{'tip err m':>11}")
    peer = results["FilterPy UKF, NumPy RK4"]
    peer_step = (peer[1] + peer[2]) / steps if peer[0] is not None else math.nan
    for label, res in results.items():
        if res[0] is None:
            print(f"{label:<32}  failed: {res[3]}")
            continue
        est, tp, tu = res[:3]
        per_step = (tp + tu) / steps
        print(f"{label:<32}{1e6 * tp / steps:>12.1f}{1e6 * tu / n_upd:>12.1f}"
              f"{1e6 * per_step:>10.1f}{peer_step / per_step:>9.0f}x"
              f"{tip_error(exp, est, x_true, rows):>11.3f}")
    per_step = t_onboard / n
    rows_o = rows[rows < n]
    print(f"{'SR-UKF, C, mapaccum x' + str(chunk):<32}{'':>12}{'':>12}{1e6 * per_step:>10.2f}"
          f"{peer_step / per_step:>9.0f}x{tip_error(exp, est_onboard, x_true, rows_o):>11.3f}")
    ours = results["SR-UKF, compiled C"][0]
    print(f"compiled vs VM estimates: max |difference| "
          f"{np.abs(ours - results['SR-UKF, CasADi VM'][0]).max():.1e}; onboard vs loop "
          f"{np.abs(est_onboard - ours[:n]).max():.1e}")


# ------------------------------------------------------------------------ flexible n8
def bench_flexible(repeat: int):
    from tetherocp.codegen import compile_functions
    from tetherocp.codegen.kernel import Kernel
    from tetherocp.scenario import load_scenario
    from tetherocp.simulation import build_experiment

    t0 = time.perf_counter()
    exp = build_experiment(load_scenario(CASE1))
    t_build = time.perf_counter() - t0
    ukf = exp.ukf
    x = exp.x_est0
    S = exp.s0
    p = np.array([0.0, 5.0])
    y = np.asarray(exp.ukf.h(x, np.zeros(exp.ukf.h.size1_in(1)), p)).ravel()  # noise-free
    with tempfile.TemporaryDirectory() as cold:
        old = os.environ.get("TETHEROCP_CACHE")
        os.environ["TETHEROCP_CACHE"] = cold
        try:
            t0 = time.perf_counter()
            lib = compile_functions([ukf.predict, ukf.update], "bench_flexible8")
            t_cold = time.perf_counter() - t0
            t0 = time.perf_counter()
            compile_functions([ukf.predict, ukf.update], "bench_flexible8")
            t_load = time.perf_counter() - t0
        finally:
            if old is None:
                del os.environ["TETHEROCP_CACHE"]
            else:
                os.environ["TETHEROCP_CACHE"] = old
        kernels = {"CasADi VM": (Kernel(ukf.predict), Kernel(ukf.update)),
                   "compiled C": (Kernel(lib[ukf.predict.name()]), Kernel(lib[ukf.update.name()]))}
        print(f"\nFlexible n = 8 SR-UKF ({ukf.nx} states, {2 * ukf.L + 1} sigma points, "
              f"{ukf.ny} sensors): build {t_build:.1f} s, compile (cold) {t_cold:.1f} s, "
              f"load from cache {1e3 * t_load:.0f} ms; {ukf.predict.n_instructions()} / "
              f"{ukf.update.n_instructions()} SX instructions (predict / update)")
        print(f"{'back end':<32}{'predict us':>12}{'update us':>12}{'us/step':>10}")
        for label, (kp, ku) in kernels.items():
            n = 20 if label == "CasADi VM" else 200
            tp = best_of(lambda kp=kp, n=n: [kp(x, S, p, exp.sqrt_q) for _ in range(n)], repeat) / n
            tu = best_of(lambda ku=ku, n=n: [ku(x, S, y, p, exp.sqrt_r) for _ in range(n)],
                         repeat) / n
            print(f"{label:<32}{1e6 * tp:>12.0f}{1e6 * tu:>12.0f}"
                  f"{1e6 * (tp + tu / exp.measure_every):>10.0f}")
        a = kernels["CasADi VM"][0](x, S, p, exp.sqrt_q)
        b = kernels["compiled C"][0](x, S, p, exp.sqrt_q)
        diff = max(np.abs(np.asarray(ai) - np.asarray(bi)).max() for ai, bi in zip(a, b, strict=True))
        print(f"compiled vs VM predict: max |difference| {diff:.1e}")


# ------------------------------------------------------------------------- scaling
def median_time(fn, calls: int, repeat: int) -> tuple[float, float]:
    """Median over ``repeat`` batches of ``calls`` calls of ``fn``: (wall, CPU) s per call."""
    wall, cpu = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(calls):
            fn()
        wall.append((time.perf_counter() - t0) / calls)
        cpu.append((time.process_time() - c0) / calls)
    return float(np.median(wall)), float(np.median(cpu))


def fit_exponent(n, cost) -> float:
    """``k`` of the least-squares fit ``log cost = k log n + c``."""
    return float(np.polyfit(np.log(n), np.log(cost), 1)[0])


def bench_scaling(sizes, repeat: int) -> None:
    """Predict and update cost against the filter's segments n (see the module notes)."""
    from tetherocp.codegen import compile_functions
    from tetherocp.codegen.kernel import Kernel
    from tetherocp.scenario import load_scenario
    from tetherocp.simulation import build_experiment

    rows = []
    for noise, label in (("held_closed_form", "additive"), ("held", "augmented")):
        for n in sizes:
            scenario = load_scenario(CASE4).with_value("filter.segments", int(n)) \
                .with_value("filter.process_noise", noise)
            t0 = time.perf_counter()
            exp = build_experiment(scenario)
            t_build = time.perf_counter() - t0
            ukf = exp.ukf
            x, S, p = exp.x_est0, exp.s0, np.array([0.3, 4.0])
            w = [np.zeros(ukf.nw)] if ukf.augmented else []
            y = np.asarray(ukf.h(x, *w, p)).ravel()
            t0 = time.perf_counter()
            lib = compile_functions([ukf.predict, ukf.update], f"bench_scaling_{label}_{n}")
            t_compile = time.perf_counter() - t0
            for backend in ("C", "VM"):
                if backend == "C":
                    kp = Kernel(lib[ukf.predict.name()])
                    ku = Kernel(lib[ukf.update.name()])
                else:
                    kp, ku = Kernel(ukf.predict), Kernel(ukf.update)
                once = time.perf_counter()
                kp(x, S, p, exp.sqrt_q)
                # batches of about 50 ms
                calls = max(3, int(0.05 / max(time.perf_counter() - once, 1e-6)))
                args_p, args_u = (x, S, p, exp.sqrt_q), (x, S, y, p, exp.sqrt_r)
                tp = median_time(lambda kp=kp, a=args_p: kp(*a), calls, repeat)
                tu = median_time(lambda ku=ku, a=args_u: ku(*a), calls, repeat)
                rows.append((label, n, ukf.L, backend, tp, tu, ukf.predict.n_instructions(),
                             ukf.update.n_instructions(), t_build, t_compile))
            print(f"  {label} n = {n}: build {t_build:.1f} s, compile {t_compile:.1f} s",
                  flush=True)
    print(f"\nFlexible SR-UKF cost per call against n (medians of {repeat} batches; "
          "wall / CPU us)")
    print(f"{'noise':<10}{'n':>3}{'L':>5}{'back end':>9}{'predict wall':>14}{'cpu':>9}"
          f"{'update wall':>13}{'cpu':>9}{'SX instr predict':>18}{'update':>10}")
    for label, n, L, backend, tp, tu, ip, iu, _, _ in rows:
        print(f"{label:<10}{n:>3}{L:>5}{backend:>9}{1e6 * tp[0]:>14.1f}{1e6 * tp[1]:>9.1f}"
              f"{1e6 * tu[0]:>13.1f}{1e6 * tu[1]:>9.1f}{ip:>18}{iu:>10}")
    if len(sizes) > 1:
        print("\nexponent k of cost ~ n^k (least squares over n = "
              f"{', '.join(str(n) for n in sizes)}; CPU times)")
        for label in ("additive", "augmented"):
            for backend in ("C", "VM"):
                sel = [r for r in rows if r[0] == label and r[3] == backend]
                ns = [r[1] for r in sel]
                cp, cu = [r[4][1] for r in sel], [r[5][1] for r in sel]
                # and between neighbouring n, where the O(L^3) factorisations take over
                local = "  ".join(f"{fit_exponent(ns[i:i + 2], cp[i:i + 2]):.2f}/"
                                  f"{fit_exponent(ns[i:i + 2], cu[i:i + 2]):.2f}"
                                  for i in range(len(ns) - 1))
                print(f"  {label:<10}{backend:<4} predict {fit_exponent(ns, cp):.2f}   update "
                      f"{fit_exponent(ns, cu):.2f}   between neighbours (predict/update): "
                      f"{local}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--orbits", type=float, default=3.0, help="dumbbell run length")
    parser.add_argument("--repeat", type=int, default=3, help="repetitions (best is shown)")
    parser.add_argument("--skip-flexible", action="store_true")
    parser.add_argument("--scaling", action="store_true",
                        help="only the cost-against-n table of the flexible filter")
    parser.add_argument("--sizes", type=int, nargs="+", default=[2, 4, 8, 16],
                        help="segments n of the --scaling table")
    args = parser.parse_args(argv)
    if args.scaling:
        bench_scaling(args.sizes, max(args.repeat, 5))
        return 0
    bench_dumbbell(args.orbits, args.repeat)
    if not args.skip_flexible:
        bench_flexible(args.repeat)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
