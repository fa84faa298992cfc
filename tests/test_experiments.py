"""Shortened versions of the paper's experiments, and closed-loop verdicts over seeds.

Bounds are stated with their reason; the full-length runs are ``make reproduce``.
"""

from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import PROBLEMS
from tetherocp.cli import main
from tetherocp.problem import ProblemError
from tetherocp.scenario import load_scenario
from tetherocp.simulation import run_scenario
from tetherocp.simulation.metrics import deviation_per_orbit
from tetherocp.simulation.runfile import load_run


def scenario(name, **settings):
    sc = load_scenario(PROBLEMS / f"{name}.toml")
    for key, value in settings.items():
        sc = sc.with_value(key.replace("__", "."), value)
    return sc


@pytest.mark.slow
def test_dumbbell_tension_only_filter_converges_from_30_degree_errors():
    r = run_scenario(scenario("estimate_dumbbell_fig6", run__orbits=1.0, run__metric_orbits=0.5))
    assert r.status == "ok", r.divergence
    m = r.metrics
    # Initial errors are N(0, π/6) on every state (≈ 5 km at the tip). After half an orbit
    # of 0.25 N tension measurements the tip must be known to a few per cent of L; the
    # filter must also be consistent (its 99 % bounds hold for nearly all state errors).
    assert m["tip_error_mean_m"] < 300.0
    assert m["within_99_bounds"] > 0.95
    assert m["fallbacks"] == 0


@pytest.mark.slow
def test_flexible_shape_from_end_sensors_case1_short():
    r = run_scenario(scenario("estimate_case1", run__orbits=0.3, run__metric_orbits=0.15))
    assert r.status == "ok", r.divergence
    m = r.metrics
    # GPS gives the tip to 10 m per fix (1σ, 3 axes: mean norm ≈ 16 m); fusing fixes every
    # 10 s with the model must do better than one fix. The midpoint is never measured: its
    # error must still be a small fraction of its 100-m-scale lateral motion.
    assert m["tip_error_mean_m"] < 12.0
    assert m["midpoint_error_mean_m"] < 50.0


@pytest.mark.slow
def test_truth_and_filter_of_different_resolution_case2_short():
    r = run_scenario(scenario("estimate_case2", run__orbits=0.2, run__metric_orbits=0.1))
    assert r.experiment.truth_model.n == 8 and r.experiment.filter_model.n == 4
    assert r.metrics["tip_error_mean_m"] < 20.0


def _stays_near(result, bound_m):
    dev = deviation_per_orbit(result)["tip"]
    return dev[-1] < bound_m, dev


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_dumbbell_filtered_closed_loop_is_stable_for_several_seeds(seed):
    sc = scenario("simulate_dumbbell_fig8", run__orbits=6.0, run__seed=seed)
    r = run_scenario(sc)
    assert r.status == "ok", r.divergence
    ok, dev = _stays_near(r, 2500.0)
    # Open loop the orbit's largest multiplier is 2.96 per orbit: a 1.6 km initial
    # deviation would grow past the tether length within four orbits. With filtered
    # feedback (σ = 4 N) the tip stays within 2.5 km of the reference through six orbits.
    assert ok, dev
    assert r.metrics["within_99_bounds"] > 0.95


@pytest.mark.slow
def test_dumbbell_without_feedback_leaves_the_reference():
    sc = scenario("simulate_dumbbell_fig8", run__orbits=6.0, run__seed=1, control__k1=0.0)
    r = run_scenario(sc)
    if r.status == "diverged":
        # Only the truth may run away here (the open loop is unstable); a filter blow-up
        # would be a failure of the estimator, not the verdict.
        assert r.divergence["stage"] == "truth", r.divergence
        return
    dev = deviation_per_orbit(r)["tip"]
    assert dev.max() > 5000.0, dev


@pytest.mark.slow
@pytest.mark.parametrize(("seed", "reading", "fifth_orbit_fraction"),
                         [(1, "first_mass", 1 / 3), (2, "first_mass", 1 / 3),
                          (1, "tangent", 0.2), (2, "tangent", 0.2)])
def test_flexible_libration_and_lateral_feedback_converges(seed, reading, fifth_orbit_fraction):
    sc = scenario("simulate_fig9_exact", run__orbits=5.0, run__seed=seed,
                  truth__perturbation_std_rad=0.02, control__lateral_reference=reading)
    r = run_scenario(sc)
    assert r.status == "ok", r.divergence
    d = deviation_per_orbit(r)
    # k1 = 2, k2 = 0.45 from a 5° / −5° rigid rotation (≈1.2 km at the tip): the tip and the
    # midpoint deviations fall every orbit. The printed +k2 on the first-mass line must
    # contract them by at least 0.8 an orbit on average (a third in five orbits); the
    # tangent reading with the flipped sign also damps the lateral modes directly and must
    # reach a fifth.
    assert np.all(np.diff(d["tip"]) < 0) and np.all(np.diff(d["midpoint"]) < 0)
    assert d["tip"][-1] < fifth_orbit_fraction * d["tip"][0]
    assert d["midpoint"][-1] < fifth_orbit_fraction * d["midpoint"][0]


@pytest.mark.slow
def test_flexible_libration_only_feedback_lets_the_lateral_modes_grow():
    sc = scenario("simulate_fig9_libration_only", run__orbits=12.0)
    d = deviation_per_orbit(run_scenario(sc))
    # The librations are damped at first, then the lateral modes take over: the midpoint's
    # deviation passes through a minimum and has at least doubled from it by orbit 12.
    low = int(np.argmin(d["midpoint"]))
    assert 0 < low < 11
    assert d["midpoint"][-1] > 2.0 * d["midpoint"][low], d["midpoint"]


def test_scenario_errors_name_the_key(tmp_path):
    bad = tmp_path / "s.toml"
    bad.write_text('problem = "%s"\n[filter]\nstep_s = -1.0\n' % (PROBLEMS / "flexible_n8_case1.toml"))
    with pytest.raises(ProblemError, match=r"\[filter\] step_s = -1.0 is not allowed"):
        load_scenario(bad)
    bad.write_text('problem = "%s"\n[control]\nmode = "exact"\n' % (PROBLEMS / "flexible_n8_case1.toml"))
    with pytest.raises(ProblemError, match="missing key 'reference'"):
        load_scenario(bad)
    bad.write_text('problem = "%s"\n[filter]\ncolour = 1\n' % (PROBLEMS / "flexible_n8_case1.toml"))
    with pytest.raises(ProblemError, match=r"unknown key \[filter\] colour"):
        load_scenario(bad)
    assert main(["estimate", str(bad), "-o", str(tmp_path / "r.h5")]) == 2
    assert not (tmp_path / "r.h5").exists()


def test_cli_estimate_show_plot(tmp_path, capsys):
    out = tmp_path / "run.h5"
    assert main(["estimate", str(PROBLEMS / "estimate_dumbbell_fig6.toml"), "-o", str(out),
                 "--set", "run.orbits=0.1", "--set", "sensors.tension_std_N=2", "-q"]) == 0
    assert "estimation error, mean over the whole run" in capsys.readouterr().out
    run = load_run(out)
    assert run["truth/x"].shape[1] == 4 and np.isfinite(run["estimate/x"]).all()
    assert "tension_std_N = 2.0" in run.attrs["scenario"]  # the settings actually used
    assert main(["show", str(out)]) == 0
    assert "tip_error_mean_m" in capsys.readouterr().out
    assert main(["plot", str(out), "-o", str(tmp_path / "run.png")]) == 0
    assert (tmp_path / "run.png").stat().st_size > 10_000
    # a closed-loop scenario is not an estimation run
    assert main(["estimate", str(PROBLEMS / "simulate_dumbbell_fig8.toml"), "-o", str(out)]) == 2


def test_a_run_without_a_filter_reports_only_what_applies(tmp_path, capsys):
    # Exact feedback needs no filter: no estimation metrics, no estimate or measurement
    # datasets, no NaN anywhere in what is printed, and a verdict in words.
    out = tmp_path / "exact.h5"
    assert main(["simulate", str(PROBLEMS / "simulate_dumbbell_fig8.toml"), "-o", str(out), "-q",
                 "--backend", "vm", "--set", "run.orbits=0.05", "--set", "control.mode=exact",
                 "--set", "filter.enabled=false"]) == 0
    printed = capsys.readouterr().out
    assert "nan" not in printed and "no filter" in printed
    assert "exact feedback, back to the reference orbit: aim not met in 0.05 orbits" in printed
    assert "estimation error" not in printed and "fallback" not in printed
    run = load_run(out)
    assert run.attrs["filter_enabled"] == 0 or run.attrs["filter_enabled"] is np.False_
    assert not any(k.startswith(("estimate/", "measurements/")) for k in run.data)
    m = run.metrics
    assert "tip_error_mean_m" not in m and "updates" not in m and "within_99_bounds" not in m
    assert {"tip_settled_orbits", "tip_deviation_end_m", "current_convergence_orbits"} <= set(m)
    assert main(["show", str(out)]) == 0
    shown = capsys.readouterr().out
    assert "no filter" in shown and "tip_error" not in shown
    # a settling time that never came reads "never", not nan
    assert "nan" not in shown.replace("never", "")


def test_summary_words_follow_the_metrics():
    from tetherocp.simulation.metrics import settled_orbits, summary_lines

    nu = 2 * np.pi * np.linspace(0.0, 2.0, 201)
    dist = 400.0 * np.exp(-nu / (2 * np.pi))  # 400 m decaying by e per orbit
    # within 5 % of 400 m from ln(20) = 3.0 orbits: not within these 2 orbits
    assert np.isnan(settled_orbits(nu, dist, 20.0))
    assert settled_orbits(nu, dist, 60.0) == pytest.approx(np.log(400 / 60), abs=0.01)
    m = {"orbits": 2.0, "tip_settled_orbits": 1.9, "tip_settle_tolerance_m": 20.0,
         "current_convergence_orbits": 0.5, "tip_deviation_end_m": 10.0,
         "tip_deviation_final_m": 20.0}
    lines = summary_lines(m, "exact")
    assert lines[0].startswith("exact feedback, back to the reference orbit: aim met")
    assert "after 1.90 orbits" in lines[0] and "after 0.50 orbits" in lines[0]
    lines = summary_lines({**m, "tip_settled_orbits": float("nan")}, "exact")
    assert "aim not met in 2.00 orbits" in lines[0] and "did not come back" in lines[0]
    assert summary_lines({"orbits": 1.0}, "open") == []
