"""Progress messages: on when asked, off in library use, and saying what is going on."""

from __future__ import annotations

import io
import time

import casadi as ca
import pytest

from tests.conftest import PROBLEMS
from tetherocp import progress


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.fixture(autouse=True)
def _off():
    progress.disable()
    yield
    progress.disable()


def test_nothing_is_written_unless_progress_is_on(capsys):
    with progress.task("hidden", delay=0.0) as t:
        time.sleep(0.4)
        t.update(3)
    assert capsys.readouterr().err == "" and not progress.is_enabled()
    with progress.enabled(False):
        assert not progress.is_enabled()
    with progress.enabled(True):
        assert progress.is_enabled()
    assert not progress.is_enabled()


def test_a_log_gets_a_line_on_start_heartbeats_and_the_end(monkeypatch):
    monkeypatch.setattr(progress, "HEARTBEAT_S", 0.3)
    stream = io.StringIO()
    progress.enable(stream)
    with progress.task("compiling 2 kernels", delay=0.0):
        time.sleep(1.2)
    lines = stream.getvalue().splitlines()
    assert "\r" not in stream.getvalue()
    assert lines[0].startswith("compiling 2 kernels: ")
    assert len(lines) >= 4  # the first line, at least two heartbeats, the end
    assert lines[-1].startswith("compiling 2 kernels: done, ") and lines[-1].endswith(" s")


def test_a_quick_task_says_nothing():
    stream = io.StringIO()
    progress.enable(stream)
    with progress.task("found in the cache"):  # delay 0.5 s
        pass
    time.sleep(0.6)
    assert stream.getvalue() == ""


def test_a_terminal_line_is_rewritten_in_place_with_the_chain_and_a_bar():
    stream = _Terminal()
    progress.enable(stream)
    with progress.task("case1", delay=0.0), progress.task("steps", total=4, unit="step",
                                                          delay=0.0) as t:
        for _ in range(4):
            t.update(1, note="ok")
            time.sleep(0.3)
    text = stream.getvalue()
    assert "\r" in text and text.endswith("\n")
    assert "case1: steps: [" in text and "4/4 step, ok" in text
    # the inner task took about 1.2 s (< INNER_DONE_S): only the outer one says it ended
    assert text.count("done") == 1 and "case1: done" in text


def test_a_build_says_how_many_kernels_and_where_they_are_cached(tmp_path, monkeypatch):
    from tetherocp.codegen import compile_functions, find_compiler

    if find_compiler() is None:
        pytest.skip("needs a C compiler")
    monkeypatch.setenv("TETHEROCP_CACHE", str(tmp_path / "cache"))
    x = ca.SX.sym("x", 3)
    fs = [ca.Function("progress_probe_a", [x], [ca.sin(x)]),
          ca.Function("progress_probe_b", [x], [ca.cos(x)])]
    stream = io.StringIO()
    progress.enable(stream)
    compile_functions(fs, "progress_probe")
    first = stream.getvalue()
    assert "compiling 2 kernels" in first and "first run only" in first
    assert str(tmp_path / "cache") in first
    compile_functions(fs, "progress_probe")  # from the cache: not a word
    time.sleep(0.3)
    assert stream.getvalue() == first


def test_library_runs_are_silent_unless_asked(capfd):
    import tetherocp

    scenario = tetherocp.load_scenario(PROBLEMS / "estimate_dumbbell_fig6.toml")
    tetherocp.run_scenario(scenario, overrides={"run.orbits": 0.01}, backend="vm")
    assert capfd.readouterr().err == ""
    tetherocp.run_scenario(scenario, overrides={"run.orbits": 0.01}, backend="vm",
                           progress=True)
    assert "estimate_dumbbell_fig6" in capfd.readouterr().err
    assert not progress.is_enabled()  # progress=True holds for that call only


def test_ipopt_iterations_and_objective_are_reported():
    import tetherocp
    from tetherocp.periodic.optimal import optimize

    problem = tetherocp.load_problem(PROBLEMS / "optimize_dumbbell_drag.toml")
    stream = io.StringIO()
    progress.enable(stream)
    opt = optimize(problem, nodes=40, stability=())
    text = stream.getvalue()
    # the last line of the IPOPT task counts every iteration IPOPT reported
    done = [line for line in text.splitlines() if "IPOPT" in line and "done" in line]
    assert done, text
    count = int(done[-1].split("iteration ")[1].split(",")[0])
    assert abs(count - opt.optimum.iterations) <= 1  # the callback also sees iteration 0
    assert " N, constraint violation " in done[-1] and "drag " in done[-1]


def test_a_stand_in_gives_way_to_the_first_step_and_leaves_no_line():
    stream = _Terminal()
    progress.enable(stream)
    with progress.task("cmd: loading", transient=True, delay=0.0):
        time.sleep(0.3)
        with progress.task("solving", delay=0.0):
            time.sleep(0.3)
    text = stream.getvalue()
    assert "cmd: loading" in text and "solving: done" in text
    assert "cmd: loading: solving" not in text and "loading: done" not in text
    log = io.StringIO()  # not a terminal: no stand-in at all
    progress.enable(log)
    with progress.task("cmd: loading", transient=True, delay=0.0):
        time.sleep(0.3)
    assert log.getvalue() == ""
