"""Optimal periodic current (tetherocp.periodic.optimal, ``tetherocp optimize``).

Oracles: the force formula F = I (μ_m/R³) r_tip × b against a segment-by-segment numerical
integration of I dl × B over the chain; with no libration bound and a constant current the
drag optimum must sit at I_max (the drag of a near-vertical tether grows with I); the KKT
multipliers of active inequality bounds are non-negative; the stored Fourier law, re-solved
by the fixed-law orbit solver, reproduces the optimal orbit; restricted to the paper's
family m + a sin 2ν the optimum is the best of a brute-force grid of fixed-law orbits, and
the free-form law is no worse. Bad input: a malformed
[optimize] table exits 2 naming the key, an infeasible one exits 1 naming the constraint,
and neither leaves a file.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest

import tetherocp
from tests.conftest import PROBLEMS
from tetherocp.cli import main
from tetherocp.periodic.optimal import (
    OptimizeError,
    along_track_force,
    amperes_per_unit,
    load_optimum,
    mean_force,
    optimize,
    with_bounds,
)

DUMBBELL = (PROBLEMS / "optimize_dumbbell_drag.toml").read_text(encoding="utf-8")


def _dumbbell(optimize_table: str, current: str | None = None, name: str = "t") -> str:
    """The shipped dumbbell example with its [optimize] (and optionally [current]) replaced."""
    head = DUMBBELL.split("[optimize]")[0].replace('name = "optimize_dumbbell_drag"',
                                                   f'name = "{name}"')
    if current is not None:
        head = head.split("[current]")[0] + "[current]\n" + current + "\n"
    return head + "[optimize]\n" + optimize_table + "\n"


# --------------------------------------------------------------------------- the law
def test_fourier_law_is_its_series_and_existing_laws_keep_their_expression():
    text = _dumbbell('objective = "drag"', current='law = "fourier"\nmean_eps = 1.0\n'
                     'cos_eps = [0.1]\nsin_eps = [0.0, 0.3]\nmax_eps = 2.0')
    law = tetherocp.parse_problem(text).current
    nu = np.linspace(0, 2 * np.pi, 7)
    expect = 1.0 + 0.1 * np.cos(nu) + 0.3 * np.sin(2 * nu)
    np.testing.assert_allclose(law.values(nu), expect, rtol=0, atol=1e-14)
    np.testing.assert_allclose([float(law.expression(v)) for v in nu], expect, atol=1e-14)
    # The harmonic law's graph is the one it always had: mean + amplitude sin(k ν).
    harmonic = tetherocp.load_problem("flexible_n8_fig9").current
    sym = ca.SX.sym("nu")
    assert str(harmonic.expression(sym)) == str(1.0 + 0.25 * ca.sin(2 * sym))
    assert not harmonic.is_fourier


def test_fourier_law_round_trips_through_with_value():
    text = _dumbbell('objective = "drag"', current='law = "fourier"\nmean_eps = 1.0\n'
                     'sin_eps = [0.0, 0.3]\nmax_eps = 2.0')
    problem = tetherocp.parse_problem(text).with_value("current.mean_eps", 1.2)
    assert problem.current.mean == 1.2 and problem.current.sin == (0.0, 0.3)
    assert problem.current.cos == (0.0, 0.0)


@pytest.mark.parametrize("table, key", [
    ('objective = "drag"\nharmonic = 3', "harmonic"),
    ('objective = "fastest"', "objective"),
    ('objective = "drag"\nharmonics = "four"', "harmonics"),
    ('objective = "drag"\ntheta_max_deg = -5.0', "theta_max_deg"),
    ('objective = "drag"\nmidpoint_deflection_max_m = 10.0', "midpoint_deflection_max_m"),
    ('objective = "drag"\nmean_current_max_A = 10.0', "mean_current_max_A"),
    ('objective = "libration"', "min_drag_N"),
])
def test_malformed_optimize_table_exits_2_naming_the_key(tmp_path, capsys, table, key):
    src = tmp_path / "bad.toml"
    src.write_text(_dumbbell(table), encoding="utf-8")
    out = tmp_path / "out.h5"
    assert main(["optimize", str(src), "-o", str(out)]) == 2
    assert key in capsys.readouterr().err
    assert not out.exists()


def test_bad_fourier_coefficients_name_the_key():
    for current, key in (('law = "fourier"\nmean_eps = 1.0\ncos_eps = ["a"]\nmax_eps = 2.0',
                          "cos_eps"),
                         ('law = "harmonic"\nmean_eps = 1.0\namplitude_eps = 0.1\n'
                          'sin_eps = [0.1]', "sin_eps"),
                         ('law = "fourier"\nmean_eps = 1.0\namplitude_eps = 0.1',
                          "amplitude_eps")):
        with pytest.raises(tetherocp.ProblemError, match=key):
            tetherocp.parse_problem(_dumbbell('objective = "drag"', current=current))


def test_mean_current_above_imax_exits_1_naming_the_constraint(tmp_path, capsys):
    src = tmp_path / "infeasible.toml"
    src.write_text(_dumbbell('objective = "drag"\nmean_current_eps = 2.5'), encoding="utf-8")
    out = tmp_path / "out.h5"
    assert main(["optimize", str(src), "-o", str(out)]) == 1
    err = capsys.readouterr().err
    assert "infeasible" in err and "mean_current" in err
    assert not out.exists()


def test_output_path_checked_before_the_work(tmp_path, capsys):
    assert main(["optimize", "optimize_dumbbell_drag", "-o",
                 str(tmp_path / "no_such_dir" / "x.h5")]) == 2
    assert "no_such_dir" in capsys.readouterr().err


def test_a_problem_without_optimize_table_exits_2(tmp_path, capsys):
    out = tmp_path / "x.h5"
    assert main(["optimize", "dumbbell_i45_eps1.5", "-o", str(out)]) == 2
    assert "[optimize]" in capsys.readouterr().err
    assert not out.exists()


# --------------------------------------------------------------------------- the force
def _independent_force(problem, x, nu, u, pieces=16):
    """Σ over segments of a midpoint-rule ∫ I dl × B, B rebuilt from the dipole model."""
    p = problem.params
    r = np.asarray(problem.model.positions(x))  # 3 × (n+1), mass 1 first, origin last
    amps = u * amperes_per_unit(problem)
    i, w = math.radians(p.inclination_deg), math.radians(p.perigee_deg)
    field = p.dipole_T_m3 / p.radius_m**3 * np.array(
        [-2 * math.sin(w + nu) * math.sin(i), math.cos(w + nu) * math.sin(i), math.cos(i)])
    total = np.zeros(3)
    for j in range(r.shape[1] - 1):
        start, end = r[:, j + 1], r[:, j]  # current flows away from the main satellite
        dl = (end - start) / pieces
        for _ in range(pieces):
            total += amps * np.cross(dl, field)
    return total


@pytest.mark.parametrize("name", ["flexible_n4_case1", "dumbbell_i45_eps1.5"])
def test_force_formula_equals_integration_over_the_segments(name):
    problem = tetherocp.load_problem(name)
    rng = np.random.default_rng(3)
    for _ in range(5):
        x = 0.3 * rng.standard_normal(problem.model.nx)
        nu, u = rng.uniform(0, 2 * np.pi), rng.uniform(0.1, 3.0)
        got = along_track_force(problem, x[None, :], [nu], [u])[0]
        expect = _independent_force(problem, x, nu, u)
        # Both are sums of the same few products: equal to round-off.
        np.testing.assert_allclose(got, expect, rtol=1e-12, atol=1e-12 * np.abs(expect).max())


def test_vertical_tether_with_positive_current_feels_drag():
    problem = tetherocp.load_problem("flexible_n4_case1")
    force = along_track_force(problem, np.zeros((1, 16)), [0.3], [1.0])[0]
    p = problem.params
    expect = -1.0 * p.field_scale_T * p.length_m * math.cos(p.inclination_rad)
    assert force[1] == pytest.approx(expect, rel=1e-12) and force[1] < 0


# --------------------------------------------------------------------------- optima
@pytest.fixture(scope="module")
def dumbbell_optimum():
    problem = tetherocp.parse_problem(_dumbbell(
        'objective = "drag"\nharmonics = 4\nnodes = 80\ntheta_max_deg = 25.0\n'
        'phi_max_deg = 25.0', name="opt_test"))
    return optimize(problem)


@pytest.mark.slow
def test_active_inequality_multipliers_are_nonnegative(dumbbell_optimum):
    opt = dumbbell_optimum.optimum
    assert opt.status == "Solve_Succeeded"
    names = {row["name"] for row in opt.constraints}
    assert {"current_limits", "theta_max"} <= names or {"current_limits", "phi_max"} <= names
    for row in opt.constraints:
        if row["bound"] != "equality":
            # IPOPT's complementarity tolerance: a multiplier may be -tol at a bound.
            assert row["multiplier"] >= -1e-8, row
    amp = dumbbell_optimum.amplitudes_deg()
    assert max(amp.values()) <= 25.0 + 1e-5


@pytest.mark.slow
def test_stored_law_resolved_by_the_orbit_solver_reproduces_the_optimum(dumbbell_optimum,
                                                                         tmp_path):
    # The orbit file's problem text carries the optimal law as a fourier [current] table.
    path = dumbbell_optimum.save(tmp_path / "opt.h5")
    loaded = load_optimum(path)
    assert loaded.optimum.objective_value == dumbbell_optimum.optimum.objective_value
    problem = tetherocp.parse_problem(loaded.problem.text)
    assert problem.current.is_fourier
    orbit = tetherocp.periodic.solve(problem, nodes=80, guess=loaded)
    # The same equations at the same nodes: the NLP's tolerance (1e-9) bounds the gap.
    np.testing.assert_allclose(orbit.x, loaded.x, atol=1e-7)
    np.testing.assert_allclose(orbit.multipliers, loaded.multipliers, atol=1e-6)
    # Floquet multipliers from both methods, as for 'tetherocp periodic'.
    assert set(loaded.stability) == {"collocation", "integration"}


@pytest.mark.slow
def test_without_libration_bound_a_small_constant_current_drag_optimum_sits_at_imax():
    # For ε̄ ≤ 0.3 the rod tilts a few degrees and the drag I L B cos i (1 − O(ε̄²)) grows
    # with I, so the bound I ≤ I_max must be active at every node.
    problem = tetherocp.parse_problem(_dumbbell(
        'objective = "drag"\nharmonics = 0\nnodes = 60', name="oracle",
        current='law = "constant"\nmean_eps = 0.1\nmax_eps = 0.3'))
    orbit = optimize(problem, stability=("collocation",))
    opt = orbit.optimum
    assert opt.mean_current_A == pytest.approx(0.3 * amperes_per_unit(problem), rel=1e-7)
    upper = [r for r in opt.constraints if r["name"] == "current_limits" and r["bound"] == "upper"]
    assert len(upper) == 60 and all(r["multiplier"] >= -1e-10 for r in upper)
    assert sum(r["multiplier"] for r in upper) > 0
    assert opt.objective_value > 0  # drag


def _mean_drag(orbit) -> float:
    """−F̄_y of a fixed-law orbit, by the trapezoid rule on a uniform grid (spectral for a
    smooth periodic integrand): independent of the NLP's LGL quadrature."""
    nu = np.linspace(0, 2 * np.pi, 257)[:-1]
    force = along_track_force(orbit.problem, orbit.interpolate(nu), nu,
                              orbit.problem.current.values(nu))
    return -float(np.mean(force[:, 1]))


@pytest.mark.slow
def test_constant_current_optimum_matches_a_brute_force_grid_of_periodic_orbits():
    # With a large I_max the drag-optimal constant current is interior: beyond it the rod
    # tilts so far that the drag falls. The optimiser must find the best of a grid of
    # fixed-law periodic solves to within the grid's spacing.
    problem = tetherocp.parse_problem(_dumbbell(
        'objective = "drag"\nharmonics = 0\nnodes = 60', name="grid",
        current='law = "constant"\nmean_eps = 1.0\nmax_eps = 2.0'))
    opt = optimize(problem, stability=()).optimum
    grid = np.arange(0.8, 1.61, 0.05)
    drags, guess = [], None
    for eps in grid:
        orbit = tetherocp.periodic.solve(problem.with_value("current.mean_eps", float(eps)),
                                         nodes=60, guess=guess, stability=())
        guess = orbit
        drags.append(_mean_drag(orbit))
    best = int(np.argmax(drags))
    assert 0 < best < grid.size - 1, "the grid must bracket the optimum"
    eps_opt = opt.mean_current_A / amperes_per_unit(problem)
    assert abs(eps_opt - grid[best]) <= 0.05
    assert opt.objective_value >= max(drags) - 1e-9 * abs(max(drags))


@pytest.mark.slow
def test_libration_bound_tighter_than_any_orbit_exits_1_and_leaves_no_file(tmp_path, capsys):
    # At 1.5 eps mean the 45 deg dumbbell swings tens of degrees: 0.5 deg is out of reach.
    src = tmp_path / "tight.toml"
    src.write_text(_dumbbell('objective = "drag"\nharmonics = 1\nnodes = 40\n'
                             'theta_max_deg = 0.5\nphi_max_deg = 0.5\nmean_current_eps = 1.5\n'
                             'max_iter = 300'), encoding="utf-8")
    out = tmp_path / "out.h5"
    assert main(["optimize", str(src), "-o", str(out), "--no-integration"]) == 1
    err = capsys.readouterr().err
    assert "constraint" in err
    assert not out.exists()


@pytest.mark.slow
def test_optimize_show_plot_from_the_command_line(tmp_path, capsys):
    src = tmp_path / "p.toml"
    src.write_text(_dumbbell('objective = "drag"\nharmonics = 2\nnodes = 60\n'
                             'theta_max_deg = 30.0\nphi_max_deg = 30.0', name="cli"),
                   encoding="utf-8")
    out = tmp_path / "opt.h5"
    assert main(["optimize", str(src), "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "[current]" in printed and 'law = "fourier"' in printed
    assert main(["show", str(out)]) == 0
    assert "optimum: drag" in capsys.readouterr().out
    assert main(["plot", str(out), "-o", str(tmp_path / "opt.png")]) == 0
    assert (tmp_path / "opt.png").stat().st_size > 0


def test_an_optimum_file_starts_an_optimum_as_its_orbit_does(tmp_path):
    problem = tetherocp.parse_problem(_dumbbell('objective = "drag"\nharmonics = 2\nnodes = 40\n'
                                                'theta_max_deg = 30.0\nphi_max_deg = 30.0'))
    first = optimize(problem, stability=())
    path = first.save(tmp_path / "first.h5")
    from_file = optimize(problem, guess=path, stability=())
    from_orbit = optimize(problem, guess=load_optimum(path), stability=())
    np.testing.assert_array_equal(from_file.x, from_orbit.x)


def test_optimize_without_table_raises():
    with pytest.raises(tetherocp.ProblemError, match="optimize"):
        optimize(tetherocp.load_problem("dumbbell_i45_eps1.5"))


def test_optimize_error_is_a_runtime_error():
    assert issubclass(OptimizeError, RuntimeError)


def test_onboard_export_refuses_a_fourier_law(tmp_path, capsys):
    # The C tables hold mean + amplitude sin(harmonic nu) only: exporting a fourier law
    # would drop its terms, so the export refuses it as bad input.
    src = tmp_path / "fourier.toml"
    src.write_text(_dumbbell('objective = "drag"', current='law = "fourier"\nmean_eps = 1.0\n'
                             'sin_eps = [0.0, 0.3]\nmax_eps = 2.0'), encoding="utf-8")
    out = tmp_path / "c"
    assert main(["codegen", str(src), "--onboard", "-o", str(out)]) == 2
    assert "fourier" in capsys.readouterr().err
    assert not (out / "onboard_data.c").exists()


@pytest.mark.slow
def test_paper_family_optimum_matches_a_brute_force_grid_and_free_form_is_no_worse():
    # The oracle: restricted to the paper's family ε = m + a sin 2ν, the optimiser
    # must find the best feasible point (0 <= m ± a <= I_max) of a grid of fixed-law
    # periodic solves to within the grid's spacing, and the free-form law (every term up
    # to the same order) must be at least as good. The grid's laws meet the limits
    # exactly, the optimiser's at the nodes only, so it may do marginally better.
    problem = tetherocp.parse_problem(_dumbbell(
        'objective = "drag"\nharmonics = 2\nnodes = 60', name="family",
        current='law = "harmonic"\nmean_eps = 1.0\namplitude_eps = 0.0\nharmonic = 2\n'
                'min_eps = 0.0\nmax_eps = 2.0'))
    family = optimize(problem, terms=("sin2",), stability=())
    law = family.problem.current
    assert law.cos == (0.0, 0.0) and law.sin[0] == 0.0
    m_opt, a_opt = law.mean, law.sin[1]
    step = 0.05
    best, best_at = -np.inf, None
    for a in np.arange(-1.0, 1.0 + 1e-9, step):
        guess = None
        for m in np.arange(0.8, 1.3 + 1e-9, step):
            if m - abs(a) < -1e-12 or m + abs(a) > 2.0 + 1e-12:
                continue
            fixed = problem.with_value("current.mean_eps", float(m)).with_value(
                "current.amplitude_eps", float(a))
            try:
                orbit = tetherocp.periodic.solve(fixed, nodes=60, guess=guess, stability=())
            except RuntimeError:
                guess = None
                continue
            guess = orbit
            drag = -mean_force(orbit)
            if drag > best:
                best, best_at = drag, (m, a)
    assert best_at is not None and 0.8 < best_at[0] < 1.3, "the grid must bracket the mean"
    assert abs(m_opt - best_at[0]) <= step + 1e-3 and abs(a_opt - best_at[1]) <= step + 1e-3
    assert -mean_force(family) >= best - 1e-9 * best
    free = optimize(problem, guess=family, stability=())
    assert -mean_force(free) >= -mean_force(family) - 1e-9 * best


def test_nlp_cache_key_is_the_structure_of_the_typed_settings():
    # A bound's value enters only lbg/ubg; whether it is there, and every other key, is
    # the NLP's structure.
    from tetherocp.periodic.optimal import nlp

    problem = tetherocp.parse_problem(_dumbbell('objective = "drag"\ntheta_max_deg = 25.0'))
    key = nlp._structure(problem)
    hash(key)
    assert nlp._structure(with_bounds(problem, theta_max_deg=15.0)) == key
    assert nlp._structure(with_bounds(problem, phi_max_deg=15.0)) != key
    assert nlp._structure(with_bounds(problem, harmonics=2)) != key
    assert nlp._structure(problem.with_value("orbit.inclination_deg", 30.0)) != key


@pytest.mark.slow
def test_nlp_reused_across_bounds_gives_what_a_fresh_build_gives():
    # Only lbg/ubg change with a bound's value: the cached NLP must solve the new bound,
    # not the old one.
    from tetherocp.periodic.optimal import nlp

    problem = tetherocp.parse_problem(_dumbbell(
        'objective = "drag"\nharmonics = 2\nnodes = 40\ntheta_max_deg = 25.0\n'
        'phi_max_deg = 25.0', name="cache"))
    optimize(problem, stability=())
    tighter = with_bounds(problem, theta_max_deg=15.0, phi_max_deg=15.0)
    reused = optimize(tighter, stability=()).optimum.objective_value
    nlp._CACHE.clear()
    fresh = optimize(tighter, stability=()).optimum.objective_value
    assert reused == pytest.approx(fresh, rel=1e-8)


@pytest.mark.slow
def test_shipped_tracking_scenario_clips_the_current_at_the_tethers_limits():
    # simulate_optimal_fig7 flies the paper's Fig. 7 loop around the shipped Figs. 7-8
    # optimum (solutions/optimal_dumbbell_fig8.h5) with control.saturate = true: the
    # feedback current must stay within [current] min/max, which the same loop without
    # the clip leaves (its law already touches both limits).
    from tetherocp.simulation import run_scenario

    sc = tetherocp.load_scenario("simulate_optimal_fig7").with_values(
        {"run.orbits": 1.0, "run.metric_orbits": 1.0})
    assert sc.control.saturate
    reference = load_optimum(sc.reference_path)
    assert reference.problem.current == sc.problem.current
    lo, hi = sc.problem.current.limits
    clipped = run_scenario(sc)
    assert clipped.status == "ok"
    assert np.min(clipped.u) >= lo and np.max(clipped.u) <= hi
    assert np.any(clipped.u == hi) or np.any(clipped.u == lo)
    free = run_scenario(sc.with_value("control.saturate", False))
    assert np.max(free.u) > hi or np.min(free.u) < lo


@pytest.mark.parametrize("table, current", [
    ('objective = "drag"\nnodes = 20\nsegments = 4\ntheta_max_deg = 25.0\nphi_max_deg = 25.0\n'
     'mean_current_eps = 1.0', None),
    ('objective = "libration"\nparametrization = "nodes"\nnodes = 20\nmin_drag_N = 1.0\n'
     'mean_current_max_eps = 1.5', None),
    ('objective = "thrust"\nharmonics = 2\nnodes = 12\nsegments = 3\n'
     'midpoint_deflection_max_m = 100.0\ntheta_max_deg = 20.0', "flexible"),
])
def test_assembled_hessian_is_casadis_ad_hessian(table, current):
    # The NLP's Hessian is assembled from per-node SX Hessians; CasADi's AD of the whole
    # NLP (custom Jacobian included) is the oracle, at random points and multipliers.
    from tetherocp.periodic.optimal import nlp

    if current == "flexible":
        head = (PROBLEMS / "optimize_flexible_n4_drag.toml").read_text(encoding="utf-8")
        text = head.split("[optimize]")[0].replace("segments = 4", "segments = 2")
        problem = tetherocp.parse_problem(text + "[optimize]\n" + table + "\n")
    else:
        problem = tetherocp.parse_problem(_dumbbell(table))
    tr = nlp.Transcription(problem, nlp.node_count(problem, None), None, ())
    reference = ca.nlpsol("ad", "ipopt", tr.nlp, {}).get_function("nlp_hess_l")
    assembled = tr.solver.get_function("nlp_hess_l")
    rng = np.random.default_rng(7)
    nw, ng = tr.nlp["x"].size1(), tr.nlp["g"].size1()
    for _ in range(3):
        args = (0.3 * rng.standard_normal(nw), [], rng.standard_normal(), rng.standard_normal(ng))
        expect, got = reference(*args).full(), assembled(*args).full()
        # The same derivatives summed in another order: equal to round-off.
        np.testing.assert_allclose(got, expect, rtol=0, atol=1e-13 * np.max(np.abs(expect)))
