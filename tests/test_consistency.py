"""Consistency statistics (NEES, NIS, normalised errors) against an exact oracle.

Oracle: a textbook Kalman filter (``tests/oracles/kalman.py``, written apart from the
package) on a double integrator with white acceleration noise and position measurements:
linear and Gaussian, so the filter with the true Q and R is consistent by construction and
its NEES is exactly χ²(nx) at every step. Over M = 200 runs the time-averaged ANEES must lie
in the 95 % band, about 95 % of the samples' ANEES too, and every state's rms normalised
error near 1; the same filter given Q / 30 must be found overconfident and given 30 Q
conservative.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from tests.oracles.kalman import kf_predict, kf_update
from tetherocp.estimation.consistency import chi2_band, consistency

DT = 1.0
A = np.array([[1.0, DT], [0.0, 1.0]])
C = np.array([[1.0, 0.0]])
R = np.array([[0.5**2]])


def white_acceleration(q: float) -> np.ndarray:
    """Q of the discretised white-acceleration model (spectral density q)."""
    return q * np.array([[DT**3 / 3, DT**2 / 2], [DT**2 / 2, DT]])


def monte_carlo(q_true: float, q_filter: float, runs: int, steps: int = 60, seed: int = 0):
    """Runs of the oracle KF; returns (nees, errors, variances, nis) sampled every step."""
    rng = np.random.default_rng(seed)
    Qt, Qf = white_acceleration(q_true), white_acceleration(q_filter)
    Lt = np.linalg.cholesky(Qt)
    P0 = np.diag([4.0, 1.0])
    nees = np.empty((runs, steps))
    nis = np.empty((runs, steps))
    err = np.empty((runs, steps, 2))
    var = np.empty((runs, steps, 2))
    for m in range(runs):
        x = rng.multivariate_normal([0.0, 1.0], P0)
        xh, P = np.array([0.0, 1.0]), P0.copy()
        for k in range(steps):
            x = A @ x + Lt @ rng.standard_normal(2)
            xh, P = kf_predict(xh, P, A, Qf)
            y = C @ x + np.sqrt(R[0, 0]) * rng.standard_normal(1)
            xh, P, nu, Py = kf_update(xh, P, y, C, R)
            e = xh - x
            nees[m, k] = e @ np.linalg.solve(P, e)
            nis[m, k] = float(nu @ np.linalg.solve(Py, nu))
            err[m, k], var[m, k] = e, np.diag(P)
    return nees, err, var, nis


@pytest.fixture(scope="module")
def consistent():
    nees, err, var, nis = monte_carlo(0.1, 0.1, runs=200)
    t = np.arange(nees.shape[1]) * DT
    return consistency(nees, err, var, t, nis={"position": nis}, nis_time={"position": t},
                       nis_dims={"position": 1})


def test_chi2_band_is_the_mean_of_m_chi_squares():
    # The band of the mean of M chi2(d) variables: M = 1 is the plain chi2(d) quantiles,
    # and the band narrows around d as M grows (standard deviation sqrt(2 d / M)).
    b1 = chi2_band(1, 2)
    assert b1.lower == pytest.approx(0.0506356, rel=1e-5)   # chi2(0.025; 2)
    assert b1.upper == pytest.approx(7.3777589, rel=1e-5)   # chi2(0.975; 2)
    b = chi2_band(200, 4)
    assert b.lower < 4.0 < b.upper
    assert b.upper - b.lower == pytest.approx(2 * 1.96 * np.sqrt(2 * 4 / 200), rel=0.02)
    rng = np.random.default_rng(3)
    means = rng.chisquare(4, size=(20_000, 200)).mean(axis=1)
    assert b.contains(means).mean() == pytest.approx(0.95, abs=0.006)
    with pytest.raises(ValueError, match="runs"):
        chi2_band(0, 2)


def test_a_consistent_kalman_filter_passes(consistent):
    c = consistent
    assert c.runs == 200 and c.state_dim == 2
    assert c.verdict == "consistent"
    assert c.nees_band.contains(c.anees)
    # ~95 % of the 54 samples after the start: binomial sd 3 %, so 0.85 is 3 sd below.
    assert c.inside >= 0.85
    np.testing.assert_allclose(c.normalised_rms, 1.0, atol=0.05)  # 10,800 samples each
    assert c.overconfident_states().size == 0
    assert c.within_99 == pytest.approx(0.99, abs=0.005)
    nis = c.nis["position"]
    assert nis["band"].contains(nis["anis"]) and nis["inside"] >= 0.85


@pytest.mark.parametrize(("factor", "verdict"), [(1 / 30, "overconfident"), (30.0, "conservative")])
def test_a_wrongly_scaled_q_is_found(factor, verdict):
    nees, err, var, nis = monte_carlo(0.1, 0.1 * factor, runs=200, seed=1)
    t = np.arange(nees.shape[1]) * DT
    c = consistency(nees, err, var, t)
    assert c.verdict == verdict
    assert c.inside < 0.2
    if verdict == "overconfident":
        assert c.overconfident_states().size >= 1 and c.within_99 < 0.97
    else:
        # The position is held by its measurement; the velocity, seen only through it,
        # carries the excess covariance: below its band.
        assert c.normalised_rms[1] < np.sqrt(c.normalised_band.lower) and c.within_99 > 0.99


def test_bad_shapes_and_too_few_runs_are_refused():
    nees, err, var, _ = monte_carlo(0.1, 0.1, runs=2, steps=5)
    t = np.arange(5.0)
    with pytest.raises(ValueError, match="at least 2 runs"):
        consistency(nees[:1], err[:1], var[:1], t)
    with pytest.raises(ValueError, match="do not fit"):
        consistency(nees, err[:, :4], var, t)
    with pytest.raises(ValueError, match="skip_fraction"):
        consistency(nees, err, var, t, skip_fraction=1.0)


# --------------------------------------------------------------------------- the command
def test_consistency_command_writes_the_statistics_and_the_figure(tmp_path):
    from tetherocp.cli import main
    from tetherocp.sweep.consistency import load_consistency

    out = tmp_path / "fig7.h5"
    code = main(["consistency", "simulate_dumbbell_fig8", "-M", "3", "--set", "run.orbits=0.05",
                 "--workers", "0", "-q", "-o", str(out)])
    assert code == 0
    d = load_consistency(out)
    a = d["attrs"]
    assert a["schema"] == "tetherocp.consistency/1" and a["runs"] == 3 and a["state_dim"] == 4
    assert a["anees_lower"] < 4 < a["anees_upper"]
    assert d["nees/anees"].shape == d["nees/time_s"].shape and d["nees/anees"].size > 20
    assert d["states/normalised_rms"].shape == (4,)
    assert set(k.split("/")[1] for k in d if k.startswith("nis/")) == {"tension"}
    assert d["runs/seed"].size == 3 and len(set(d["runs/seed"].tolist())) == 3
    assert (tmp_path / "fig7.png").stat().st_size > 10_000


def test_the_same_seed_gives_the_same_runs():
    # Common random numbers: the runs' seeds depend only on the sweep seed and r.
    from tetherocp.sweep.consistency import consistency_sweep

    a = consistency_sweep("simulate_dumbbell_fig8", 4, seed=7)
    b = consistency_sweep("simulate_dumbbell_fig8", 4, [("sensors.tension_std_N", 1.0)], seed=7)
    c = consistency_sweep("simulate_dumbbell_fig8", 4, seed=8)
    assert [a.run_seed(i) for i in range(4)] == [b.run_seed(i) for i in range(4)]
    assert [a.run_seed(i) for i in range(4)] != [c.run_seed(i) for i in range(4)]


@pytest.mark.parametrize(("args", "message"), [
    (["simulate_dumbbell_fig8", "-M", "1"], "at least 2 runs"),
    (["simulate_dumbbell_fig8", "--set", "filter.enabled=false",
      "--set", "control.mode=exact"], "needs a filter"),
    (["simulate_dumbbell_fig8", "--set", "run.orbit=1"], "unknown scenario setting"),
    (["simulate_dumbbell_fig8", "--set", "run.orbits"], "TABLE.KEY=VALUE"),
    (["no_such_scenario"], "no_such_scenario"),
])
def test_bad_input_exits_2_with_one_line(args, message, tmp_path, capsys):
    from tetherocp.cli import main

    try:
        code = main(["consistency", *args, "-o", str(tmp_path / "c.h5"), "--workers", "0", "-q"])
    except SystemExit as exc:  # argparse's own checks (-M) exit from the parser
        code = exc.code
    err = capsys.readouterr().err.strip()
    assert code == 2 and message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "c.h5").exists()


# --------------------------------------------------------------------------- diagnosis
@pytest.fixture(scope="module")
def case1_experiment():
    from tetherocp.scenario import load_scenario
    from tetherocp.simulation import build_experiment

    return build_experiment(load_scenario("problems/estimate_case1.toml")
                            .with_value("run.orbits", 0.05))


@pytest.mark.slow
def test_transform_check_is_exact_in_the_linear_limit(case1_experiment):
    # At a prior of 1e-6 the models are linear to ~1e-6 relative over a step, where the
    # unscented transform is exact: the Monte Carlo spread must be the filter's within the
    # sampling error of 4000 draws (the rms of a variance estimate: sqrt(2 / 4000) = 2 %),
    # and the means agree to a small fraction of the spread.
    from tetherocp.simulation.diagnosis import transform_check

    t = transform_check(case1_experiment, 1e-6, 1e-6, steps=1, samples=4000, seed=3)
    for ratio in (*t.state_spread.values(), *t.measurement_spread.values()):
        assert ratio == pytest.approx(1.0, abs=0.05)
    assert all(b < 0.1 for b in t.measurement_bias.values())
    # ... and at the spread of the paper's P0 = 100 Q it is not: the tension's mean is off
    # by several of its Monte Carlo standard deviations.
    wide = transform_check(case1_experiment, 0.0316, 3.16, steps=1, samples=2000, seed=3)
    assert wide.measurement_bias["tension"] > 2.0


@pytest.mark.slow
def test_the_shape_is_what_the_sensors_see_least(case1_experiment):
    # The tension at the main satellite and the tip's GPS see the chain's attitude (its
    # rigid motion) directly and its interior shape only through the dynamics: the
    # Gramian's strongest directions are rigid, its weakest are shape modes.
    from tetherocp.simulation.diagnosis import observability_gramian

    g = observability_gramian(case1_experiment, 300.0, 0.0316, 3.16)
    assert g.measurements == 31
    np.testing.assert_allclose(g.gramian, g.gramian.T, atol=1e-9 * np.abs(g.gramian).max())
    assert np.all(g.eigenvalues > -1e-9 * g.eigenvalues[-1])
    assert np.all(g.shape_fraction[:4] > 0.99)
    assert np.all(g.shape_fraction[-2:] < 0.1)


# --------------------------------------------------------------------------- tuning
def test_the_tuner_recovers_the_true_q_of_the_oracle():
    # The Kalman filter with the true Q is consistent and has the smallest error of all Q
    # (it is the minimum-variance estimator): started two decades off, the tuner must come
    # back to it. With 100 runs the ANEES band is +-0.14 nx wide, and a Q a factor 2 off
    # already moves the ANEES by ~10 % here, so 0.3 decades is what the data can resolve.
    from tetherocp.estimation.tuning import tune

    def evaluate(log_q):
        nees, err, var, _ = monte_carlo(0.1, 10 ** log_q[0], runs=100, steps=40, seed=5)
        c = consistency(nees, err, var, np.arange(40.0))
        rms = float(np.sqrt(np.mean(err[:, c.skip:, 0] ** 2)))
        return c.anees, c.nees_band.lower, c.nees_band.upper, rms, 0.0

    seen = []
    result = tune(evaluate, [-3.0], [(-6.0, 2.0)], budget=20, on_candidate=seen.append)
    assert len(result.history) <= 20 and seen == result.history
    assert result.start.log_q == (-3.0,) and not result.start.consistent
    assert result.best.consistent
    assert result.best.log_q[0] == pytest.approx(-1.0, abs=0.3)
    assert result.best.error < result.start.error


def test_the_tuner_refuses_a_start_outside_its_bounds_and_a_tiny_budget():
    from tetherocp.estimation.tuning import tune

    with pytest.raises(ValueError, match="inside the bounds"):
        tune(lambda x: (1, 0, 2, 1, 0), [3.0], [(-1.0, 1.0)])
    with pytest.raises(ValueError, match="budget"):
        tune(lambda x: (1, 0, 2, 1, 0), [0.0, 0.0], [(-1.0, 1.0)] * 2, budget=3)


def test_tune_command_writes_a_scenario_that_loads(tmp_path, capsys):
    from tetherocp.cli import main
    from tetherocp.scenario import load_scenario

    out = tmp_path / "fig7_tuned.toml"
    code = main(["tune", "simulate_dumbbell_fig8", "-M", "2", "--budget", "4", "--set",
                 "run.orbits=0.02", "--workers", "0", "-q", "-o", str(out)])
    text = capsys.readouterr().out
    assert code == 0 and "| filter.process_noise_rate |" in text and "ANEES / nx" in text
    tuned = load_scenario(out)  # the problem and reference resolve from tmp_path
    assert tuned.name == "simulate_dumbbell_fig8_tuned"
    assert tuned.run.orbits == 30.0  # the --set used while tuning is not written
    assert tuned.reference_path is not None and tuned.reference_path.is_file()


@pytest.mark.parametrize(("args", "message"), [
    (["simulate_dumbbell_fig8", "--group", "libration_shape"], "needs a flexible tether"),
    (["simulate_dumbbell_fig8", "--set", "filter.process_noise_angle=0"], "positive value"),
    (["simulate_dumbbell_fig8", "--set", "filter.enabled=false", "--set",
      "control.mode=exact"], "needs a filter"),
])
def test_tune_bad_input_exits_2_with_one_line(args, message, tmp_path, capsys):
    from tetherocp.cli import main

    code = main(["tune", *args, "-o", str(tmp_path / "t.toml"), "--workers", "0", "-q"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "t.toml").exists()


def test_a_candidate_whose_runs_all_diverge_scores_worst():
    from tetherocp.estimation.tuning import tune

    def evaluate(log_q):  # Q below 1e-2 "diverges": no statistics
        if log_q[0] < -2:
            return math.nan, math.nan, math.nan, math.nan, 1.0
        return 2.0, 1.6, 2.4, 1.0 + (log_q[0] + 1) ** 2, 0.0

    result = tune(evaluate, [-3.0], [(-6.0, 2.0)], budget=12)
    assert math.isinf(result.start.score) and result.best.consistent
    assert result.best.log_q[0] == pytest.approx(-1.0, abs=0.3)
