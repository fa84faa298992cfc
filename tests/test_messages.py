"""Messages that point the right way, and shipped names that work wherever a file goes."""

from __future__ import annotations

import io
import sys

import pytest

import tetherocp
from tests.conftest import PROBLEMS
from tetherocp.cli import main
from tetherocp.problem import ProblemError, load_problem
from tetherocp.scenario import load_scenario, parse_overrides
from tetherocp.sweep import load_sweep, run_sweep


def _error(capsys, argv) -> str:
    code = main(argv)
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1, err
    return err


def test_a_file_of_the_wrong_kind_says_what_it_is(tmp_path, capsys):
    err = _error(capsys, ["periodic", "simulate_dumbbell_fig8", "-o", str(tmp_path / "o.h5")])
    assert "this is a scenario file, not a problem file" in err and "simulate" in err
    err = _error(capsys, ["simulate", "dumbbell_i45_eps1.5", "-o", str(tmp_path / "r.h5")])
    assert "this is a problem file, not a scenario file" in err and "periodic" in err
    with pytest.raises(ProblemError, match="this is a sweep file, not a problem file"):
        load_problem("sweep_fig6_sigma")
    with pytest.raises(ProblemError, match="this is a scenario file, not a sweep file"):
        load_sweep("estimate_case1")


def test_set_errors_blame_the_option_not_the_file(tmp_path, capsys):
    err = _error(capsys, ["estimate", "estimate_dumbbell_fig6", "-o", str(tmp_path / "r.h5"),
                          "--set", "run.orbits=-1"])
    assert "--set run.orbits=-1: [run] orbits = -1.0 is not allowed" in err
    assert "estimate_dumbbell_fig6.toml" not in err
    # a problem key set through a scenario is the option's doing too
    err = _error(capsys, ["estimate", "estimate_dumbbell_fig6", "-o", str(tmp_path / "r.h5"),
                          "--set", "orbit.inclination_deg=200"])
    assert err.startswith("tetherocp: error: --set orbit.inclination_deg=200: [orbit]")


def test_unknown_keys_suggest_the_closest_and_point_to_all(tmp_path, capsys):
    err = _error(capsys, ["estimate", "estimate_dumbbell_fig6", "-o", str(tmp_path / "r.h5"),
                          "--set", "run.orbit=1"])
    assert "did you mean 'run.orbits'" in err and "tetherocp problems --keys" in err
    assert "[run] has orbits, metric_orbits, record_every_s, seed)" in err
    # the longest table is listed to its last key, not cut off
    err = _error(capsys, ["estimate", "estimate_dumbbell_fig6", "-o", str(tmp_path / "r.h5"),
                          "--set", "filter.step=1"])
    assert "did you mean 'filter.step_s'" in err and err.endswith("startup_members)")
    with pytest.raises(ProblemError, match="did you mean 'orbit.inclination_deg'"):
        load_problem("flexible_n8_fig9").with_value("orbit.inclinaton_deg", 30.0)
    bad = tmp_path / "bad.toml"
    bad.write_text(f'problem = "{PROBLEMS / "flexible_n8_case1.toml"}"\n[run]\norbit = 2\n')
    with pytest.raises(ProblemError, match=r"unknown key \[run\] orbit; did you mean 'orbits'"):
        load_scenario(bad)
    assert main(["problems", "--keys"]) == 0
    keys = capsys.readouterr().out
    assert "`startup_members`" in keys and "`inclination_deg`" in keys


def test_an_onboard_refusal_names_the_file_given_not_a_temporary_one():
    from tetherocp.onboard.export import export_onboard

    with pytest.raises(ProblemError) as info:
        export_onboard(PROBLEMS / "optimal_dumbbell_fig8.toml", "unused")
    assert str(info.value).startswith(str(PROBLEMS / "optimal_dumbbell_fig8.toml"))
    assert "tetherocp-onboard" not in str(info.value) and "fourier" in str(info.value)


def test_shipped_names_resolve_in_files_and_loaders(tmp_path):
    orbit = tetherocp.periodic.load("flexible_n8_fig9")
    assert orbit.problem.name == "flexible_n8_fig9" and orbit.x.shape[1] == 32
    # a copied sweep or scenario may name shipped files by name, suffix or not
    sweep = tmp_path / "mine.toml"
    sweep.write_text('scenario = "estimate_dumbbell_fig6"\n[axes]\n'
                     '"sensors.tension_std_N" = [1.0, 2.0]\n')
    loaded = load_sweep(sweep, parse_overrides(["run.orbits=0.01"]))
    assert loaded.base_path == (PROBLEMS / "estimate_dumbbell_fig6.toml").resolve()
    assert loaded.overrides == (("run.orbits", 0.01),)
    scenario = tmp_path / "s.toml"
    scenario.write_text('problem = "dumbbell_i45_eps1.5"\nreference = "dumbbell_i45_eps1.5"\n'
                        '[truth]\ninitial = "reference"\n')
    sc = load_scenario(scenario)
    assert sc.problem.name == "dumbbell_i45_eps1.5" and sc.reference_path.suffix == ".h5"


def test_sweep_set_overrides_every_run_and_may_not_name_an_axis(tmp_path, capsys):
    path = tmp_path / "tiny.toml"
    path.write_text('scenario = "estimate_dumbbell_fig6"\n[overrides]\n"run.orbits" = 5.0\n'
                    '[axes]\n"sensors.tension_std_N" = [1.0, 2.0]\n')
    # the command line's value replaces the file's
    assert load_sweep(path, [("run.orbits", 0.01)]).overrides == (("run.orbits", 0.01),)
    err = _error(capsys, ["sweep", str(path), "-o", str(tmp_path / "s.h5"), "--set",
                          "sensors.tension_std_N=3"])
    assert "is an axis" in err
    err = _error(capsys, ["sweep", str(path), "-o", str(tmp_path / "s.h5"), "--set",
                          "run.orbits=-2"])
    assert "--set run.orbits=-2: [run] orbits = -2.0 is not allowed" in err
    assert not (tmp_path / "s.h5").exists()


def test_problems_copy_makes_an_editable_copy_and_never_overwrites(tmp_path, capsys,
                                                                   monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["problems", "--copy", "estimate_case1"]) == 0
    copy = tmp_path / "estimate_case1.toml"
    assert copy.read_bytes() == (PROBLEMS / "estimate_case1.toml").read_bytes()
    assert "tetherocp estimate estimate_case1.toml -o run.h5" in capsys.readouterr().out
    # the copy runs from here: the problem it names still resolves to the shipped one
    assert load_scenario(copy).problem.name == "flexible_n8_case1"
    copy.write_text(copy.read_text() + "\n# mine\n")
    err = _error(capsys, ["problems", "--copy", "estimate_case1"])
    assert "exists; not overwritten" in err and copy.read_text().endswith("# mine\n")
    (tmp_path / "sub").mkdir()
    assert main(["problems", "--copy", "flexible_n8_fig9", "sub"]) == 0
    assert (tmp_path / "sub" / "flexible_n8_fig9.toml").is_file()
    err = _error(capsys, ["problems", "--copy", "estimat_case1"])
    assert "did you mean 'estimate_case1'" in err


class _GoneReader(io.StringIO):
    """A stdout whose reader went away after the first line (``| head -1``)."""

    def write(self, text):
        if self.getvalue().count("\n") >= 1:
            raise BrokenPipeError(32, "Broken pipe")
        return super().write(text)


def test_show_of_a_sweep_to_a_reader_that_went_away_exits_141_quietly(tmp_path, capsys,
                                                                       monkeypatch):
    path = tmp_path / "tiny.toml"
    path.write_text('scenario = "estimate_dumbbell_fig6"\nbackend = "vm"\n[overrides]\n'
                    '"run.orbits" = 0.01\n[axes]\n"sensors.tension_std_N" = [1.0, 2.0]\n')
    out = tmp_path / "tiny.h5"
    assert run_sweep(load_sweep(path), out, workers=0, progress=False).complete
    capsys.readouterr()
    monkeypatch.setattr(sys, "stdout", _GoneReader())
    monkeypatch.setattr("os.dup2", lambda *a: None)  # the handler points fd 1 at /dev/null
    assert main(["show", str(out)]) == 141
    assert capsys.readouterr().err == ""


def test_top_level_help_lists_every_exit_status(capsys):
    with pytest.raises(SystemExit) as info:
        main(["--help"])
    assert info.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    for status in ("0 success", "1 failure", "2 bad input", "130 interrupted", "141 when"):
        assert status in text


def test_a_run_result_saves_itself(tmp_path):
    from tetherocp.simulation.runfile import load_run

    result = tetherocp.run_scenario("estimate_dumbbell_fig6", overrides={"run.orbits": 0.01},
                                    backend="vm")
    path = result.save(tmp_path / "r.h5")
    run = load_run(path)
    assert run.attrs["scenario_name"] == "estimate_dumbbell_fig6"
    assert run["truth/x"].shape == result.x_true.shape
    assert run.metrics["updates"] == result.metrics["updates"]
