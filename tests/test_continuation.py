"""Continuation of forced periodic orbits: consistency, events, storage and CLI."""

from __future__ import annotations

import numpy as np
import pytest

import tetherocp
from tests.conftest import PROBLEMS
from tetherocp.cli import main
from tetherocp.periodic.continuation import continue_orbit, load_branch
from tetherocp.periodic.family import parameter_index
from tetherocp.periodic.orbit import solve
from tetherocp.problem import ProblemError


def test_branch_points_are_the_orbits_a_fresh_solve_finds(dumbbell_problem):
    branch = continue_orbit(dumbbell_problem, "current.mean_eps", 0.5, steps=5, nodes=120)
    assert np.allclose(branch.values, np.linspace(1.5, 0.5, 6))
    for pt in branch.points[1::2]:
        fresh = solve(dumbbell_problem.with_value("current.mean_eps", pt.value), nodes=120,
                      stability=("integration",))
        # Both are converged solutions (residual ~1e-12) of the same system; the integrated
        # multipliers are an independent check of the branch's collocated ones, to the
        # orbit's discretisation error at N = 120 (≈1e-10 here, see the multiplier table of
        # docs/benchmarks.rst).
        np.testing.assert_allclose(pt.x, fresh.x, atol=1e-8)
        assert pt.max_modulus == pytest.approx(fresh.max_multiplier, abs=1e-8)
    # At zero current the orbit is the equilibrium, whose multipliers lie on the unit
    # circle: max |μ| must fall towards 1 as ε̄ decreases.
    assert np.all(np.diff(branch.max_moduli) < 0)


def test_arclength_follows_the_same_branch(dumbbell_problem):
    natural = continue_orbit(dumbbell_problem, "current.mean_eps", 0.5, steps=8, nodes=60)
    arc = continue_orbit(dumbbell_problem, "current.mean_eps", 0.5, steps=8, nodes=60, method="arclength")
    assert len(arc.points) >= 3 and arc.points[-1].value <= 0.5 + 1e-9
    # Interpolating the natural branch's max |μ| at the arclength points: same curve. The
    # spacing of 0.125 in ε̄ and the smoothness of the branch bound the interpolation error.
    interp = np.interp([p.value for p in arc.points[1:-1]], natural.values[::-1],
                       natural.max_moduli[::-1])
    np.testing.assert_allclose([p.max_modulus for p in arc.points[1:-1]], interp, rtol=1e-2)


def test_arclength_points_fall_on_round_values_and_end_at_the_target(dumbbell_problem):
    # Away from folds the arclength points are the round values start + k (to - start) / K,
    # and the last one is the target itself, not a point past it.
    arc = continue_orbit(dumbbell_problem, "orbit.inclination_deg", 54.0, steps=3, nodes=60,
                         method="arclength", locate=False)
    assert arc.values.tolist() == [45.0, 48.0, 51.0, 54.0]
    natural = continue_orbit(dumbbell_problem, "orbit.inclination_deg", 54.0, steps=3, nodes=60,
                             locate=False)
    # Both end on the same orbit, converged to the Newton tolerances (1e-10 on the step).
    np.testing.assert_allclose(arc.points[-1].x, natural.points[-1].x, atol=1e-8)


def test_stability_change_is_located_between_its_brackets(dumbbell_problem):
    branch = continue_orbit(dumbbell_problem, "orbit.inclination_deg", 0.0, steps=3, nodes=60)
    # The equatorial orbit is an equilibrium (the field has no in-plane component there)
    # with multipliers on the unit circle; at 15° the orbit is unstable.
    assert branch.points[0].max_modulus > 1.1
    assert branch.points[-1].max_modulus == pytest.approx(1.0, abs=1e-6)
    events = [e for e in branch.events if e.kind == "stability"]
    assert len(events) == 1
    assert 0.0 <= events[0].value < 15.0
    assert events[0].max_modulus == pytest.approx(1.0, abs=1e-3)


def test_bad_continuation_requests(dumbbell_problem):
    with pytest.raises(ProblemError, match="cannot continue in 'tether.length_m'"):
        continue_orbit(dumbbell_problem, "tether.length_m", 5e3)
    with pytest.raises(ProblemError, match="inclination_deg = 200.0 is not allowed"):
        continue_orbit(dumbbell_problem, "orbit.inclination_deg", 200.0)
    with pytest.raises(ProblemError, match="in amperes"):
        flex = tetherocp.load_problem(PROBLEMS / "flexible_n8_fig9.toml")
        continue_orbit(flex, "current.mean_eps", 1.0)


def test_a_dumbbell_current_in_amperes_continues_from_zero():
    # p holds ε̄: a key in amperes enters through the law's amperes per ε̄, which does not
    # depend on the current (a mean of 0 A is a start like any other).
    text = (PROBLEMS / "dumbbell_i45_eps1.5.toml").read_text(encoding="utf-8")
    text = text.replace("mean_eps = 1.5", "mean_A = 0.0")
    problem = tetherocp.parse_problem(text)
    assert parameter_index(problem, "current.mean_A") == (
        0, pytest.approx(1.0 / problem.current.amperes_per_unit, rel=1e-15))
    assert problem.with_value("current.mean_A", 2.0).current.mean == pytest.approx(
        2.0 * parameter_index(problem, "current.mean_A")[1], rel=1e-15)
    with pytest.raises(ProblemError, match="gives its current in amperes"):
        parameter_index(problem, "current.mean_eps")


def test_cli_continue_show_plot(tmp_path, capsys):
    out = tmp_path / "b.h5"
    assert main(["continue", str(PROBLEMS / "dumbbell_i45_eps1.5.toml"), "--param",
                 "orbit.inclination_deg", "--to", "0", "--steps", "3", "--nodes", "60", "-o",
                 str(out), "-q"]) == 0
    assert "stability at orbit.inclination_deg" in capsys.readouterr().out
    branch = load_branch(out)
    assert len(branch.points) == 4 and branch.events[0].kind == "stability"
    assert main(["show", str(out)]) == 0
    assert main(["plot", str(out), "-o", str(tmp_path / "b.png")]) == 0
    assert (tmp_path / "b.png").stat().st_size > 10_000
    assert main(["continue", str(PROBLEMS / "dumbbell_i45_eps1.5.toml"), "--param", "x.y",
                 "--to", "1", "-o", str(tmp_path / "c.h5")]) == 2
    assert not (tmp_path / "c.h5").exists()
