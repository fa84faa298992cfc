"""The NMPC of tetherocp.nmpc against oracles, and in the closed loop.

Oracles:

* a linear model with a quadratic cost and no active bound: the NMPC is the
  finite-horizon LQR (backward Riccati recursion), and one real-time iteration from any
  starting point solves it (the Gauss-Newton QP is the problem itself);
* with active current limits on a tiny horizon (N = 2): the best of the 3^N candidate
  solutions that fix each control at its lower bound, its upper bound or leave it free
  (each an equality-constrained QP solved by a linear system), i.e. a brute-force
  enumeration of the active sets;
* the nonlinear dumbbell: the real-time iteration repeated at one state converges to
  IPOPT's solution of the same NLP, with the limits and the soft tip-line bound active;
* a time-invariant system: the periodic Riccati recursion gives SciPy's DARE solution.

Tolerances: qrqp is an active-set method, exact to round-off (1e-9 on quantities of
order 1); HPIPM is an interior-point method stopped at residuals of 1e-10 (1e-7 on the
solution); IPOPT at tol 1e-12.
"""

from __future__ import annotations

import itertools
import math

import casadi as ca
import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from tetherocp.cli import main
from tetherocp.nmpc import (
    NmpcController,
    ShootingNmpc,
    SoftBounds,
    periodic_riccati,
)
from tetherocp.scenario import load_scenario
from tetherocp.simulation import build_experiment, run

A = np.array([[1.0, 0.1], [-0.2, 0.95]])
B = np.array([[0.0], [0.1]])
Q = np.diag([2.0, 0.5])
R = np.array([[0.3]])
PF = np.array([[3.0, 0.2], [0.2, 1.5]])


def _linear_core(N: int, limits=(-math.inf, math.inf)) -> ShootingNmpc:
    """x+ = A x + B u, stage cost ½(xᵀQx + uᵀRu), terminal ½ xᵀ P_f x."""
    x, nu, u, h = ca.SX.sym("x", 2), ca.SX.sym("nu"), ca.SX.sym("u"), ca.SX.sym("h")
    step = ca.Function("linear", [x, nu, u, h], [ca.mtimes(A, x) + ca.mtimes(B, u)])
    residual = ca.Function("r", [x, nu, u], [ca.vertcat(ca.mtimes(np.sqrt(Q), x),
                                                        math.sqrt(R[0, 0]) * u)])
    terminal = ca.Function("t", [x, nu], [ca.mtimes(np.linalg.cholesky(PF).T, x)])
    zero = ca.Function("zero", [nu], [ca.SX(0)])
    return ShootingNmpc(step, 0.1, 1, N, residual, terminal, limits, zero, name="lin")


def _lqr_controls(N: int, x0) -> np.ndarray:
    """u_0 … u_{N−1} of the finite-horizon LQR from x0."""
    P, K = PF, []
    for _ in range(N):
        Kk = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        P = Q + A.T @ P @ (A - B @ Kk)
        K.insert(0, Kk)
    x, u = np.asarray(x0, dtype=float), []
    for Kk in K:
        u.append(float(-(Kk @ x)[0]))
        x = A @ x + B[:, 0] * u[-1]
    return np.array(u)


@pytest.mark.parametrize("qp_solver, tol", [("qrqp", 1e-9), ("hpipm", 1e-7)])
def test_unconstrained_linear_nmpc_is_the_finite_horizon_lqr(qp_solver, tol):
    N, x0 = 6, np.array([0.7, -0.4])
    ctrl = NmpcController(_linear_core(N), qp_solver=qp_solver)
    # one RTI step from an arbitrary start: the QP of a linear-quadratic problem is exact
    w = ctrl._sqp_step(np.linspace(-1.0, 1.0, ctrl.core.nw), x0, 0.0)
    _, u = ctrl.core.split(w)
    assert np.max(np.abs(u - _lqr_controls(N, x0))) < tol


def _brute_force(N: int, x0, lo: float, hi: float) -> np.ndarray:
    """The constrained finite-horizon problem by enumeration of the active sets."""
    # condensed: x_k = A^k x0 + Σ A^(k-1-j) B u_j, cost ½ uᵀ H u + fᵀ u + const
    G = np.zeros((2 * (N + 1), N))
    F = np.zeros((2 * (N + 1), 2))
    for k in range(N + 1):
        F[2 * k:2 * k + 2] = np.linalg.matrix_power(A, k)
        for j in range(k):
            G[2 * k:2 * k + 2, j] = (np.linalg.matrix_power(A, k - 1 - j) @ B)[:, 0]
    W = np.kron(np.eye(N + 1), Q)
    W[-2:, -2:] = PF
    H = G.T @ W @ G + R[0, 0] * np.eye(N)
    f = G.T @ W @ F @ x0
    best, best_cost = None, math.inf
    for pattern in itertools.product(("lo", "hi", "free"), repeat=N):
        u = np.array([lo if p == "lo" else hi if p == "hi" else 0.0 for p in pattern])
        free = [j for j, p in enumerate(pattern) if p == "free"]
        if free:
            fixed = [j for j in range(N) if j not in free]
            rhs = -(f[free] + H[np.ix_(free, fixed)] @ u[fixed])
            u[free] = np.linalg.solve(H[np.ix_(free, free)], rhs)
        if np.all(u >= lo - 1e-12) and np.all(u <= hi + 1e-12):
            cost = 0.5 * u @ H @ u + f @ u
            if cost < best_cost:
                best, best_cost = u, cost
    return best


@pytest.mark.parametrize("qp_solver, tol", [("qrqp", 1e-9), ("hpipm", 1e-7)])
def test_linear_nmpc_with_active_limits_equals_the_brute_force_solution(qp_solver, tol):
    N, x0, lo, hi = 2, np.array([1.5, 1.0]), -0.4, 0.3
    expected = _brute_force(N, x0, lo, hi)
    assert np.any(np.isclose(expected, lo)) or np.any(np.isclose(expected, hi))  # active
    ctrl = NmpcController(_linear_core(N, (lo, hi)), qp_solver=qp_solver)
    _, u = ctrl.core.split(ctrl.solve(x0, 0.0))
    assert np.max(np.abs(u - expected)) < tol
    w_ipopt, stats = ctrl.core.solve_ipopt(x0, 0.0, np.zeros(ctrl.core.nw))
    assert stats["success"]
    assert np.max(np.abs(ctrl.core.split(w_ipopt)[1] - expected)) < 1e-8


def test_a_step_that_is_not_finite_falls_back_to_the_reference_law(monkeypatch):
    """A step whose solution overflowed gives the guess law's decision (here 0), counts a
    restart, and the next call warm-starts from that guess, not from the NaNs."""
    ctrl = NmpcController(_linear_core(4))
    x0 = np.array([0.7, -0.4])
    good = ctrl._sqp_step
    monkeypatch.setattr(ctrl, "_sqp_step", lambda w, x, nu: np.full_like(w, np.nan))
    assert ctrl(x0, 0.0) == 0.0
    assert ctrl.restarts == 1 and np.all(np.isfinite(ctrl.w))
    monkeypatch.setattr(ctrl, "_sqp_step", good)
    u = ctrl(x0, ctrl.core.dnu)  # follows the last call: shifted from the guess
    assert math.isfinite(u) and ctrl.restarts == 1
    # a linear-quadratic problem: one step from the shifted guess is the LQR's control
    assert abs(u - _lqr_controls(4, x0)[0]) < 1e-9


def test_periodic_riccati_of_a_time_invariant_system_is_the_dare():
    M = 5
    rep = lambda a: np.repeat(a[None], M, axis=0)  # noqa: E731
    sol = periodic_riccati(rep(A), rep(B), rep(Q), rep(R))
    P = solve_discrete_are(A, B, Q, R)
    assert sol.converged
    assert np.max(np.abs(sol.P - P[None])) < 1e-9 * np.max(np.abs(P))
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    expected = np.linalg.eigvals(np.linalg.matrix_power(A - B @ K, M))
    assert np.allclose(np.sort(np.abs(sol.multipliers)), np.sort(np.abs(expected)), rtol=1e-9)


@pytest.fixture(scope="module")
def dumbbell_nmpc():
    """The Figs. 7-8 dumbbell's NMPC on a short horizon with an upper limit and a soft
    in-plane bound with a small penalty, from a disturbed state where both act: the
    current sits on its limit and θ crosses the bound by 0.2 deg (the penalty's price)."""
    sc = load_scenario("simulate_dumbbell_fig8").with_values({
        "current.max_eps": 2.4, "control.mode": "exact", "control.law": "nmpc",
        "control.interval_steps": 60, "control.rk4_steps": 4, "control.horizon_steps": 5,
        "control.theta_max_deg": THETA_MAX_DEG, "control.bound_penalty": 0.01,
        "filter.enabled": False, "run.orbits": 0.2})
    exp = build_experiment(sc)
    x0 = exp.reference.x[0] + np.array([0.4, 0.0, 0.1, 0.0])
    return exp, x0


THETA_MAX_DEG = 6.3


def test_iterated_rti_converges_to_the_ipopt_solution(dumbbell_nmpc):
    exp, x0 = dumbbell_nmpc
    ctrl = exp.controller
    core = ctrl.core
    w_ipopt, stats = core.solve_ipopt(x0, 0.0, core.guess(x0, 0.0))
    assert stats["success"]
    _, U = core.split(w_ipopt)
    lb, ub = (b[core.u_index] for b in core.bounds(x0, 0.0))
    assert np.any(U > ub - 1e-6) or np.any(U < lb + 1e-6)  # a limit is active
    assert np.max(w_ipopt[core.u_index + 1][1:]) > 1e-3  # the soft bound is crossed
    w = np.asarray(core.guess(x0, 0.0)).ravel()
    steps = []
    for _ in range(25):
        w_new = ctrl._sqp_step(w, x0, 0.0)
        steps.append(np.max(np.abs(w_new - w)))
        w = w_new
    assert steps[-1] < 1e-10 < steps[0]
    assert np.max(np.abs(w - w_ipopt)) < 1e-7


def test_the_penalty_is_exact_when_it_exceeds_the_bounds_multiplier(dumbbell_nmpc):
    exp, x0 = dumbbell_nmpc
    core = exp.controller.core
    loose, _ = core.solve_ipopt(x0, 0.0, core.guess(x0, 0.0))
    strict = ShootingNmpc(core.step, core.h, core.rk4_steps, core.N, core.stage_residual,
                          core.terminal, core.limits, core.guess_law,
                          SoftBounds(core.soft.function, core.soft.bound, 1e4),
                          bounds=core.control_bounds)
    w, stats = strict.solve_ipopt(x0, 0.0, loose)
    assert stats["success"]
    X, _ = strict.split(w)
    slack = w[strict.u_index + 1]
    # from the first predicted state on the bound holds (x_0 is the measured state);
    # IPOPT relaxes bounds by 1e-8 relative
    bound = math.radians(THETA_MAX_DEG)
    assert np.max(np.abs(X[1:-1, 0])) <= bound + 1e-7
    assert np.max(slack[1:]) < 1e-7
    X_loose, _ = core.split(loose)
    assert np.max(np.abs(X_loose[1:-1, 0])) > bound + 1e-3


def _short_run(name: str, sets: dict, backend: str = "vm"):
    exp = build_experiment(load_scenario(name).with_values(sets))
    return exp, run(exp, backend=backend)


_DUMBBELL = {"current.max_eps": 1.85, "control.law": "nmpc", "control.interval_steps": 30,
             "control.rk4_steps": 3, "control.horizon_steps": 8, "run.orbits": 0.15,
             "truth.perturbation_std_rad": 0.2}


@pytest.mark.parametrize("mode", ["exact", "filtered"])
def test_dumbbell_nmpc_closed_loop_keeps_the_current_within_its_limits(mode):
    sets = _DUMBBELL | {"control.mode": mode, "filter.enabled": mode == "filtered"}
    exp, result = _short_run("simulate_dumbbell_fig8", sets)
    assert result.status == "ok"
    lo, hi = exp.scenario.problem.current.limits
    assert np.all(result.u >= lo) and np.all(result.u <= hi)
    assert np.any(result.u >= hi - 1e-9) or np.any(result.u <= lo + 1e-9)  # needed
    # the offset from the law is held over each interval (where no limit clips it)
    inside = (result.u > lo + 1e-9) & (result.u < hi - 1e-9)
    offset = (result.u - result.u_ref)[inside]
    interval = result.step[inside] // exp.controller.interval_steps
    for k in np.unique(interval):
        assert np.ptp(offset[interval == k]) < 1e-12
    assert np.ptp(offset) > 1e-3  # ... and it is feedback
    assert exp.controller.calls == math.ceil((exp.steps + 1) / 30)


def test_flexible_nmpc_closed_loop_keeps_the_current_within_its_limits():
    # n = 2 filter and NMPC around the n = 8 Fig. 9 orbit (resampled), n = 8 truth
    sets = {"current.max_A": 1.3, "control.mode": "filtered", "filter.enabled": True,
            "filter.segments": 2, "control.law": "nmpc", "control.interval_steps": 30,
            "control.rk4_steps": 6, "control.horizon_steps": 4, "run.orbits": 0.05,
            "truth.in_plane_offset_deg": 10.0}
    exp, result = _short_run("simulate_fig9_exact", sets)
    assert result.status == "ok" and exp.controller.core.nx == 8
    lo, hi = exp.scenario.problem.current.limits
    assert np.all(result.u >= lo) and np.all(result.u <= hi)
    assert np.any(result.u >= hi - 1e-9) or np.any(result.u <= lo + 1e-9)


def test_an_nmpc_run_repeats_bit_for_bit():
    sets = _DUMBBELL | {"control.mode": "filtered", "filter.enabled": True, "run.orbits": 0.05}
    _, first = _short_run("simulate_dumbbell_fig8", sets)
    _, second = _short_run("simulate_dumbbell_fig8", sets)
    assert np.array_equal(first.u, second.u) and np.array_equal(first.x_est, second.x_est)


@pytest.mark.parametrize("setting, words", [
    ("control.horizon_steps=0", "horizon_steps"),
    ("control.weight_angle=-1", "weight_angle"),
    ("control.weight_rate=nan", "weight_rate"),
    ("control.weight_current=0", "weight_current"),
    ("current.max_eps=1.5", "outside the [current] limits"),
])
def test_bad_nmpc_settings_exit_2_with_one_line(setting, words, tmp_path, capsys):
    out = tmp_path / "x.h5"
    code = main(["simulate", "simulate_dumbbell_fig8", "--set", "control.law=nmpc",
                 "--set", setting, "-o", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and words in err and not out.exists()
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_the_shipped_nmpc_scenario_runs_from_the_command_line(tmp_path, capsys):
    from tetherocp.simulation.runfile import load_run

    out = tmp_path / "fig8_nmpc.h5"
    code = main(["simulate", "simulate_dumbbell_fig8_nmpc", "--set", "run.orbits=0.05",
                 "--backend", "vm", "-q", "-o", str(out)])
    assert code == 0, capsys.readouterr().err
    run_file = load_run(out)
    assert 'law = "nmpc"' in run_file.attrs["scenario"]
    u, u_ref = run_file["control/u"], run_file["control/u_ref"]
    assert np.all(u >= 0.0) and np.max(np.abs(u - u_ref)) > 1e-3


def test_rk4_sensitivity_is_the_jacobian_of_the_rk4_step():
    from tetherocp.models import rk4_sensitivity, rk4_step
    from tetherocp.problem import load_problem

    model = load_problem("flexible_n8_fig9").with_value("tether.segments", 2).model
    step, sens = rk4_step(model.rhs), rk4_sensitivity(model.rhs)
    x, nu, u, h = ca.SX.sym("x", model.nx), ca.SX.sym("nu"), ca.SX.sym("u"), 0.01
    xn = step(x, nu, u, h)
    exact = ca.Function("j", [x, nu, u], [xn, ca.jacobian(xn, x), ca.jacobian(xn, u)])
    x0 = np.random.default_rng(1).normal(0.0, 0.1, model.nx)
    for got, want in zip(sens(x0, 0.3, 1.1, h), exact(x0, 0.3, 1.1), strict=True):
        got, want = np.asarray(got), np.asarray(want)
        # the same derivatives in another order of operations: round-off of the entries
        assert np.max(np.abs(got - want)) < 1e-13 * max(1.0, np.max(np.abs(want)))


def test_the_rti_loop_tracks_the_ipopt_loop():
    # one SQP step per interval from the shifted solution against IPOPT to convergence at
    # every interval: the currents of the two loops differ by 1.8e-4 (0.05 % of their
    # range) on this disturbance; 1e-3 leaves room for another libm
    sets = _DUMBBELL | {"control.mode": "exact", "filter.enabled": False}
    _, rti = _short_run("simulate_dumbbell_fig8", sets)
    exp, ipopt = _short_run("simulate_dumbbell_fig8", sets | {"control.solver": "ipopt"})
    assert exp.controller.qp_failures == 0 and exp.controller.calls > 20
    assert np.max(np.abs(rti.u - ipopt.u)) < 1e-3 < np.ptp(rti.u)
