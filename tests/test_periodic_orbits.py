"""Periodic orbits of the paper's problems: solve, accuracy, storage, CLI."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

import tetherocp
from tests.conftest import PROBLEMS, SOLUTIONS
from tests.contract import assert_converged_close
from tetherocp.cli import main
from tetherocp.collocation.start import COARSE_NODES, COARSE_TOL, prolongation
from tetherocp.periodic.family import family_parameters
from tetherocp.periodic.orbit import SolveError, collocation_for, load, solve

pytestmark = pytest.mark.contract

# Requirement: integrating a stored orbit from x(0) over one period at 1e-12 returns
# to x(0) within 1e-9 (dumbbell) and 1e-7 (flexible n = 8). The orbits are unstable
# (max |μ| up to 3), so this checks the transcription, the solver and the storage together.
STORED = {
    "dumbbell_i45_eps1.5": 1e-9,
    "dumbbell_i25_eps1.2_var": 1e-9,
    "flexible_n8_fig9": 1e-7,
    "flexible_n8_case4": 1e-7,
}


@pytest.mark.parametrize("stem", sorted(STORED))
def test_stored_orbit_is_periodic_to_the_issue_tolerance(stem):
    orbit = load(SOLUTIONS / f"{stem}.h5")
    assert orbit.success and orbit.problem.name == stem
    assert orbit.periodicity_error() < STORED[stem]


@pytest.mark.parametrize("stem", ["dumbbell_i45_eps1.5", "dumbbell_i25_eps1.2_var",
                                  "flexible_n8_case4"])
def test_fresh_solve_matches_the_committed_file(stem):
    stored = load(SOLUTIONS / f"{stem}.h5")
    fresh = solve(tetherocp.load_problem(PROBLEMS / f"{stem}.toml"), nodes=stored.nodes - 1,
                  stability=())
    # Both are converged solutions of the same square system (residual ~1e-12); the
    # difference is solver round-off amplified by the conditioning of the collocation
    # Jacobian (~1e4 here): 1e-8 rad leaves ample room and catches any real change.
    assert_converged_close(fresh.x, stored.x, 1e-8, stem)


def test_fresh_dumbbell_solves_match_the_files_to_round_off():
    # The stored orbits are the roots of the same collocation equations: a fresh solve
    # (coarse start, chord steps) agrees with them to round-off, states and multipliers.
    for stem in ("dumbbell_i45_eps1.5", "dumbbell_i25_eps1.2_var"):
        stored = load(SOLUTIONS / f"{stem}.h5")
        fresh = solve(tetherocp.load_problem(PROBLEMS / f"{stem}.toml"),
                      nodes=stored.nodes - 1, stability=("collocation",))
        assert_converged_close(fresh.x, stored.x, 1e-10, stem)
        mu_fresh = np.sort_complex(fresh.multipliers)
        mu_stored = np.sort_complex(stored.stability["collocation"].multipliers)
        assert_converged_close(mu_fresh, mu_stored, 1e-10, f"{stem}: multipliers")


def test_coarse_start_prolongation_is_the_result_interpolant():
    problem = tetherocp.load_problem(PROBLEMS / "dumbbell_i25_eps1.2_var.toml")
    coarse, fine = collocation_for(problem, COARSE_NODES), collocation_for(problem, 150)
    res = coarse.solve(np.zeros((COARSE_NODES + 1, 4)), family_parameters(problem),
                       tol=COARSE_TOL)
    assert res.success and res.max_residual <= COARSE_TOL
    np.testing.assert_array_equal(prolongation(coarse, fine) @ res.x,
                                  res.interpolate(fine.nu))


def test_coarse_start_reaches_the_orbit_of_newton_on_n_alone():
    # From the equilibrium, solve() first solves on COARSE_NODES nodes and starts N's
    # Newton from that orbit: it must end at the root Newton finds on N alone, in at most
    # two steps on N (the point of the coarse start; N alone takes six here).
    problem = tetherocp.load_problem(PROBLEMS / "dumbbell_i25_eps1.2_var.toml")
    orbit = solve(problem, nodes=150, stability=())
    colloc = collocation_for(problem, 150)
    assert colloc.last_solve_stats["dense_factorizations"] <= 2
    direct = colloc.solve(np.zeros((151, 4)), family_parameters(problem))
    assert direct.success and direct.iterations >= 4
    assert orbit.iterations > direct.iterations - 4  # coarse and fine steps are counted
    # Both converged to residual ~1e-12 on a Jacobian of condition ~1e4.
    assert_converged_close(orbit.x, direct.x, 1e-11, "coarse start")


def test_stored_multipliers_agree_between_methods():
    for stem in ("dumbbell_i45_eps1.5", "dumbbell_i25_eps1.2_var", "flexible_n8_case4"):
        orbit = load(SOLUTIONS / f"{stem}.h5")
        a = np.sort_complex(orbit.stability["collocation"].multipliers)
        b = np.sort_complex(orbit.stability["integration"].multipliers)
        # Collocation at N = 150 vs DOP853 at 1e-12: both converged far below 1e-8.
        assert_converged_close(a, b, 1e-8, f"{stem}: multipliers")


def test_dumbbell_monodromy_is_volume_preserving():
    # The dumbbell equations are divergence-free in (q, q') for any ε̄(ν) (the current enters
    # as a force independent of the rates, and the Coriolis terms' divergence cancels), so
    # Liouville gives det Φ(2π) = 1: a structural oracle independent of the solver.
    for stem in ("dumbbell_i45_eps1.5", "dumbbell_i25_eps1.2_var"):
        orbit = load(SOLUTIONS / f"{stem}.h5")
        for s in orbit.stability.values():
            assert np.linalg.det(s.monodromy) == pytest.approx(1.0, abs=1e-9)


def test_hdf5_layout_is_as_documented(tmp_path):
    orbit = load(SOLUTIONS / "dumbbell_i25_eps1.2_var.h5")
    path = orbit.save(tmp_path / "o.h5")
    with h5py.File(path) as f:
        for key in ("schema", "tetherocp_version", "casadi_version", "created", "problem"):
            assert key in f.attrs
        assert f.attrs["schema"] == "tetherocp.orbit/1"
        g = f["orbit"]
        assert g["x"].shape == (151, 4) and g["nu"].shape == (151,)
        assert {"nodes", "ipopt_status", "iterations", "solve_seconds", "state_names"} <= set(g.attrs)
        assert list(g.attrs["state_names"]) == ["theta", "phi", "theta_rate", "phi_rate"]
        s = f["stability"]
        assert s["monodromy"].shape == (4, 4) and np.iscomplexobj(s["multipliers"][()])
        assert set(s) >= {"collocation", "integration"} and s.attrs["method"] == "collocation"
    again = load(path)
    np.testing.assert_array_equal(again.x, orbit.x)
    assert again.problem.current == orbit.problem.current


def test_interpolation_between_nodes_is_spectral():
    orbit = load(SOLUTIONS / "dumbbell_i25_eps1.2_var.h5")
    nu = np.linspace(0.0, 2 * np.pi, 7)[1:-1]
    model = orbit.problem.model
    from tetherocp.models import propagate

    # Integrate from the orbit's x(0) to interior points: the barycentric interpolant must
    # agree to the collocation accuracy (≪ 1e-8 for this smooth orbit at N = 150).
    xs = propagate(model.rhs, orbit.x[0], np.concatenate([[0.0], nu]), orbit.problem.current.function)
    np.testing.assert_allclose(orbit.interpolate(nu), xs[1:], atol=1e-8)


def test_unsolvable_problem_raises_and_cli_leaves_no_file(tmp_path, capsys):
    text = (PROBLEMS / "dumbbell_i45_eps1.5.toml").read_text().replace("mean_eps = 1.5",
                                                                        "mean_eps = 1e4")
    bad = tmp_path / "huge.toml"
    bad.write_text(text)
    with pytest.raises(SolveError, match="periodic orbit not found"):
        solve(tetherocp.load_problem(bad), nodes=40, stability=(), homotopy_steps=2)
    out = tmp_path / "o.h5"
    assert main(["periodic", str(bad), "-o", str(out), "--nodes", "40"]) == 1
    assert not out.exists() and not list(tmp_path.glob(".o.h5*"))
    assert "periodic orbit not found" in capsys.readouterr().err


def test_cli_periodic_show_plot(tmp_path, capsys):
    out = tmp_path / "d.h5"
    assert main(["periodic", str(PROBLEMS / "dumbbell_i25_eps1.2_var.toml"), "-o", str(out),
                 "--nodes", "80"]) == 0
    assert "methods agree" in capsys.readouterr().out
    assert main(["show", str(out)]) == 0
    assert "max 2.96" in capsys.readouterr().out
    assert main(["plot", str(out), "-o", str(tmp_path / "d.png")]) == 0
    assert (tmp_path / "d.png").stat().st_size > 10_000
    assert main(["show", str(tmp_path / "missing.h5")]) == 2
    (tmp_path / "junk.h5").write_text("not hdf5")
    assert main(["plot", str(tmp_path / "junk.h5")]) == 2


def test_report_multipliers_are_the_stored_orbits():
    # report/README.md (make reproduce) prints each stored orbit's largest |mu| with 6
    # significant digits: it must be the stored file's number to that rounding, half a unit
    # in the 6th digit, so a regenerated solutions/ without a regenerated report fails here.
    import re

    text = (PROBLEMS.parent / "report" / "README.md").read_text()
    rows = re.findall(r"^\| (\S+): max \\\|μ\\\| \((\w+)\) \|[^|]*\| ([0-9.e+-]+) ", text, re.M)
    assert len(rows) >= 8
    for stem, method, value in rows:
        stored = load(SOLUTIONS / f"{stem}.h5").stability[method].max_modulus
        half_unit = 0.5 * 10.0 ** (np.floor(np.log10(stored)) - 5)
        assert_converged_close(float(value), stored, half_unit, f"report: {stem} {method}")
