"""Sweeps: expansion and validation, serial vs Dask equality, lost workers, resume, charts.

The runs are tiny (0.05-0.2 orbits of the Fig. 6 dumbbell estimation, a fraction of a second
each) so that the whole file stays well under a minute and a half including three embedded
two-worker LocalClusters.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
from pathlib import Path

import h5py
import numpy as np
import pytest

from tests.conftest import PROBLEMS
from tetherocp.cli.sweep import register
from tetherocp.problem import ProblemError
from tetherocp.sweep import load_results, load_sweep, plot_sweep, run_sweep, show_sweep
from tetherocp.sweep.spec import expand_axis

FIG6 = PROBLEMS / "estimate_dumbbell_fig6.toml"

TINY = f"""
name = "tiny"
scenario = "{FIG6}"
seed = 3
[overrides]
"run.orbits" = {{orbits}}
"run.metric_orbits" = {{orbits}}
[axes]
"sensors.tension_std_N" = [0.25, 1.0, 4.0]
"run.seed" = {{{{range = [0, {{seeds}}]}}}}
"""


def _tiny(tmp_path: Path, orbits: float = 0.05, seeds: int = 2, name: str = "tiny.toml",
          extra: str = "") -> Path:
    path = tmp_path / name
    path.write_text(extra + TINY.format(orbits=orbits, seeds=seeds), encoding="utf-8")
    return path


def _write(tmp_path: Path, text: str, name: str = "bad.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def _metrics_by_index(path: Path) -> dict[str, np.ndarray]:
    res = load_results(path)
    return {k: v for k, v in res.metrics.items() if k != "wall_seconds"}


@pytest.fixture(scope="module")
def serial_tiny(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("serial")
    sweep = load_sweep(_tiny(tmp))
    out = tmp / "serial.h5"
    summary = run_sweep(sweep, out, workers=0, progress=False)
    return sweep, out, summary


# -- expansion and validation ------------------------------------------------------------------
def test_axis_forms():
    assert expand_axis("f", "k", [1, 2]) == (1, 2)
    sigma = expand_axis("f", "k", {"start": 0.25, "stop": 5.0, "step": 0.25})
    assert len(sigma) == 20 and sigma[0] == 0.25 and sigma[-1] == 5.0 and sigma[2] == 0.75
    assert expand_axis("f", "k", {"linspace": [0, 90, 10]})[1] == 10.0
    assert expand_axis("f", "k", {"range": [0, 100]}) == tuple(range(100))
    assert expand_axis("f", "k", {"start": 1, "stop": 7, "step": 3}) == (1, 4, 7)


def test_grid_expansion_and_seeds(serial_tiny):
    sweep, _, _ = serial_tiny
    assert sweep.size == 6 and sweep.shape == (3, 2)
    # Last axis fastest.
    assert [sweep.point(i)["sensors.tension_std_N"] for i in range(6)] == [0.25] * 2 + [1.0] * 2 \
        + [4.0] * 2
    # seed_runs with a run.seed axis: the replicate label, not the index, picks the seed, so
    # every noise level sees the same realisation of each replicate (common random numbers).
    seeds = [sweep.run_seed(i) for i in range(6)]
    assert seeds[0] == seeds[2] == seeds[4] != seeds[1] == seeds[3] == seeds[5]
    assert all(isinstance(s, int) and 0 <= s < 2**63 for s in seeds)
    expected = int(np.random.SeedSequence([3, 1]).generate_state(1, np.uint64)[0] >> np.uint64(1))
    assert seeds[1] == expected


def test_zip_and_index_seeds(tmp_path):
    path = _write(tmp_path, f"""
scenario = "{FIG6}"
combine = "zip"
seed = 5
[axes]
"sensors.tension_std_N" = [0.5, 1.0, 2.0]
"control.k1" = [1.0, 2.0, 3.0]
""", "zip.toml")
    sweep = load_sweep(path)
    assert sweep.size == 3
    assert sweep.point(2) == {"sensors.tension_std_N": 2.0, "control.k1": 3.0}
    # Without a run.seed axis every run gets its own seed from (sweep seed, index).
    assert len({sweep.run_seed(i) for i in range(3)}) == 3
    spec = sweep.run_spec(1)
    assert dict(map(tuple, spec["settings"]))["control.k1"] == 2.0


@pytest.mark.parametrize(("body", "words"), [
    ('[axes]\n"sensors.tension_sd_N" = [1.0]', ["'sensors.tension_sd_N'", "unknown"]),
    ('[axes]\n"foo.bar" = [1.0]', ["'foo.bar'", "unknown table 'foo'"]),
    ('[axes]\n"sensors.tension_std_N" = []', ["'sensors.tension_std_N'", "is empty"]),
    ('[axes]\n"run.seed" = {range = [3, 3]}', ["'run.seed'", "is empty"]),
    ('combine = "zip"\n[axes]\n"sensors.tension_std_N" = [1.0, 2.0]\n"control.k1" = [1.0]',
     ["zip", "equal length", "'sensors.tension_std_N' has 2", "'control.k1' has 1"]),
    ('combine = "product"\n[axes]\n"control.k1" = [1.0]', ["combine = 'product'", "grid"]),
    ('[axes]\n"sensors.tension_std_N" = [1.0, -1.0]', ["'sensors.tension_std_N'", "-1.0",
                                                       "tension_std_N"]),
    ('[axes]\n"run.seed" = {range = [0.0, 3.0]}', ["'run.seed'", "range"]),
    ('[axes]\n"sensors.tension_std_N" = {start = 1.0, stop = 0.0, step = 0.5}',
     ["'sensors.tension_std_N'", "step"]),
    ('colour = "red"\n[axes]\n"control.k1" = [1.0]', ["unknown key 'colour'"]),
    ('seed = 1', ["missing table [axes]"]),
    ('[axes]\n"control.k1" = [1.0, "a"]', ["'control.k1'", "mixes types"]),
    ('[overrides]\n"run.orbits" = -2.0\n[axes]\n"control.k1" = [1.0]',
     ["[overrides] 'run.orbits'", "orbits"]),
])
def test_malformed_sweep_files(tmp_path, body, words):
    path = _write(tmp_path, f'scenario = "{FIG6}"\n' + body)
    with pytest.raises(ProblemError) as info:
        load_sweep(path)
    for word in words:
        assert word in str(info.value), str(info.value)


def test_missing_base_files(tmp_path):
    path = _write(tmp_path, 'scenario = "nope.toml"\n[axes]\n"control.k1" = [1.0]')
    with pytest.raises(ProblemError, match=r"scenario = 'nope.toml': no such file"):
        load_sweep(path)
    path = _write(tmp_path, '[axes]\n"control.k1" = [1.0]')
    with pytest.raises(ProblemError, match="missing key 'scenario'"):
        load_sweep(path)
    path = _write(tmp_path, f'kind = "stability"\nscenario = "{FIG6}"\n[axes]\n'
                  '"orbit.inclination_deg" = [1.0]')
    with pytest.raises(ProblemError, match="names a problem file"):
        load_sweep(path)
    path = _write(tmp_path, f'kind = "stability"\nproblem = "{PROBLEMS / "dumbbell_i45_eps1.5.toml"}"'
                  '\n[axes]\n"sensors.tension_std_N" = [1.0]')
    with pytest.raises(ProblemError, match="unknown table 'sensors'"):
        load_sweep(path)
    with pytest.raises(ProblemError, match="cannot read sweep file"):
        load_sweep(tmp_path / "absent.toml")


def test_shipped_sweep_files_load():
    sizes = {}
    for path in sorted(PROBLEMS.glob("sweep_*.toml")) + sorted(PROBLEMS.glob("chart_*.toml")):
        sizes[path.stem] = load_sweep(path).size
    assert sizes["sweep_fig6_sigma"] == 20
    assert sizes["sweep_dumbbell_montecarlo"] == 100
    assert sizes["chart_dumbbell_stability"] == 70


# -- serial execution, the file, show and plot -------------------------------------------------
def test_serial_sweep_file(serial_tiny, tmp_path):
    sweep, out, summary = serial_tiny
    assert summary.complete and summary.executed == 6 and summary.failed == 0
    assert sweep.stable_threshold_m == 5000.0  # default: half the 10 km tether
    res = load_results(out)
    assert res.attrs["schema"] == "tetherocp.sweep/1" and bool(res.attrs["complete"])
    assert "[tether]" in res.attrs["problem"] and "repeat_reference" in res.attrs["scenario"]
    assert list(res.table["index"]) == list(range(6))
    assert list(res.values["sensors.tension_std_N"]) == [0.25, 0.25, 1.0, 1.0, 4.0, 4.0]
    assert list(res.table["seed"]) == [sweep.run_seed(i) for i in range(6)]
    assert np.all(np.isfinite(res.metrics["tip_error_mean_m"]))
    # The repeated reference is the truth: zero deviation, so every run is stable.
    assert np.all(res.table["stable"] == 1.0)
    with h5py.File(out) as f:
        assert f["table/metrics/tip_error_mean_m"].attrs["unit"] == "m"
    show_sweep(out, file=open(os.devnull, "w"))  # noqa: SIM115
    png = plot_sweep(out, tmp_path / "tiny.png")
    assert png.stat().st_size > 10_000


def test_failed_runs_are_recorded_and_problem_axes_resolve_the_reference(tmp_path):
    # perturbation_std_rad > 0 is a valid setting but not with truth.initial =
    # 'repeat_reference': that run fails at build time and must become a 'failed' row.
    # current.mean_eps changes the problem: the worker re-solves the reference orbit.
    path = _write(tmp_path, f"""
scenario = "{FIG6}"
combine = "zip"
[overrides]
"run.orbits" = 0.05
"run.metric_orbits" = 0.05
[axes]
"truth.perturbation_std_rad" = [0.0, 0.1, 0.0]
"current.mean_eps" = [1.5, 1.5, 1.3]
""", "fail.toml")
    out = tmp_path / "fail.h5"
    summary = run_sweep(load_sweep(path), out, workers=0, progress=False)
    assert summary.complete and summary.failed == 1
    res = load_results(out)
    assert list(res.table["status"]) == ["ok", "failed", "ok"]
    assert "repeat_reference" in res.table["error"][1]
    assert math.isnan(res.metrics["tip_error_mean_m"][1]) and res.table["stable"][1] == 0.0
    assert res.metrics["tip_error_mean_m"][0] != res.metrics["tip_error_mean_m"][2]
    text = __import__("tetherocp.sweep.report", fromlist=["summary_text"]).summary_text(out)
    assert "1 failed" in text and "repeat_reference" in text


def test_traces_stored(tmp_path):
    path = _tiny(tmp_path, seeds=1, extra="traces = true\n")
    out = tmp_path / "traces.h5"
    run_sweep(load_sweep(path), out, workers=0, progress=False)
    res = load_results(out)
    tr = res.traces(2)
    assert tr["truth/x"].shape[1] == 4 and tr["time/nu"].shape[0] == tr["estimate/x"].shape[0]
    assert "reference/tip_m" in tr


# -- Dask --------------------------------------------------------------------------------------
@pytest.mark.slow
def test_local_cluster_equals_serial(serial_tiny, tmp_path):
    pytest.importorskip("distributed")
    sweep, serial_out, _ = serial_tiny
    out = tmp_path / "dask.h5"
    summary = run_sweep(sweep, out, workers=2, progress=False)
    assert summary.complete and summary.workers == 2 and summary.lost == 0
    a, b = _metrics_by_index(serial_out), _metrics_by_index(out)
    assert a.keys() == b.keys()
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)  # bit-for-bit: same seeds
    assert len(set(load_results(out).table["worker"])) >= 1


@pytest.mark.slow
def test_killed_worker_loses_no_finished_run(tmp_path):
    pytest.importorskip("distributed")
    sweep = load_sweep(_tiny(tmp_path, orbits=0.2, seeds=4))
    out = tmp_path / "killed.h5"
    killed = {}
    seen = []

    def kill_one(records, client):
        seen.extend(records)
        if killed or len(seen) < 2:
            return
        # Kill the process of a worker that is running a task right now: that task is lost
        # with it and the scheduler must run it again elsewhere (or on the restarted worker).
        busy = [addr for addr, keys in client.processing().items() if keys]
        pids = client.run(os.getpid)
        addr = busy[0] if busy else next(iter(pids))
        killed["pid"] = pids[addr]
        os.kill(pids[addr], signal.SIGKILL)

    summary = run_sweep(sweep, out, workers=2, progress=False, on_result=kill_one)
    assert killed, "the hook never killed a worker"
    assert summary.complete and summary.lost == 0 and summary.executed == sweep.size
    res = load_results(out)
    assert sorted(res.table["index"]) == list(range(sweep.size))
    assert np.all(res.table["status"] == "ok")
    # The killed process is gone (a result it sent just before dying may still be in the
    # table: finished runs are never lost, and never written twice).
    psutil = pytest.importorskip("psutil")
    assert not psutil.pid_exists(killed["pid"]) or \
        psutil.Process(killed["pid"]).status() == psutil.STATUS_ZOMBIE


@pytest.mark.slow
def test_interrupted_sweep_resumes_without_redoing_runs(tmp_path):
    pytest.importorskip("distributed")
    sweep = load_sweep(_tiny(tmp_path, seeds=3))
    out = tmp_path / "resume.h5"

    seen = []

    def interrupt(records, client):
        seen.extend(records)
        if len(seen) >= 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_sweep(sweep, out, workers=2, progress=False, on_result=interrupt)
    first = load_results(out)
    n_first = first.n_done
    assert 3 <= n_first < sweep.size and not bool(first.attrs["complete"])
    kept = {int(i): first.metrics["tip_error_mean_m"][k] for k, i in enumerate(first.table["index"])}

    # Another sweep definition is refused, naming what differs.
    other = load_sweep(_tiny(tmp_path, seeds=3, orbits=0.06, name="other.toml"))
    with pytest.raises(ProblemError, match="another sweep definition.*overrides"):
        run_sweep(other, out, workers=0, resume=True, progress=False)
    # Without --resume an existing file is refused.
    with pytest.raises(ProblemError, match="exists; use --resume"):
        run_sweep(sweep, out, workers=0, progress=False)

    summary = run_sweep(sweep, out, workers=0, resume=True, progress=False)
    assert summary.skipped == n_first and summary.executed == sweep.size - n_first
    res = load_results(out)
    assert list(res.table["index"]) == list(range(sweep.size)) and bool(res.attrs["complete"])
    for k, i in enumerate(res.table["index"]):
        if int(i) in kept:
            assert res.metrics["tip_error_mean_m"][k] == kept[int(i)]
    again = run_sweep(sweep, out, workers=0, resume=True, progress=False)
    assert again.executed == 0 and again.skipped == sweep.size


# -- stability charts --------------------------------------------------------------------------
def test_stability_chart(tmp_path):
    path = _write(tmp_path, f"""
name = "chart"
kind = "stability"
problem = "{PROBLEMS / 'dumbbell_i45_eps1.5.toml'}"
nodes = 40
traces = true
[axes]
"orbit.inclination_deg" = [0.0, 45.0]
"current.mean_eps" = [0.0, 0.75, 1.5]
""", "chart.toml")
    sweep = load_sweep(path)
    assert sweep.rows() == [[0, 1, 2], [3, 4, 5]]
    out = tmp_path / "chart.h5"
    summary = run_sweep(sweep, out, workers=0, progress=False)
    assert summary.complete and summary.failed == 0
    res = load_results(out)
    mu = res.grid["max_multiplier"]
    assert mu.shape == (2, 3)
    # eps = 0: the equilibrium, marginally stable (|mu| = 1) and without libration.
    np.testing.assert_allclose(mu[:, 0], 1.0, atol=1e-8)
    np.testing.assert_allclose(res.grid["in_plane_deg"][:, 0], 0.0, atol=1e-8)
    # In the equatorial orbit the motion stays in plane.
    np.testing.assert_allclose(res.grid["out_of_plane_deg"][0], 0.0, atol=1e-6)
    # The paper's 45 deg, eps = 1.5 orbit is unstable (the stored 150-node orbit: 1.884).
    assert 1.5 < mu[1, 2] < 2.3
    assert res.traces(5)["x"].shape == (41, 4)
    pytest.importorskip("distributed")
    # Rows as Dask tasks: the same grid, whichever worker solved which row.
    out2 = tmp_path / "chart2.h5"
    assert run_sweep(sweep, out2, workers=2, progress=False).complete
    np.testing.assert_array_equal(load_results(out2).grid["max_multiplier"], mu)
    assert plot_sweep(out, tmp_path / "chart.png").stat().st_size > 10_000


# -- the command -------------------------------------------------------------------------------
def test_cli(tmp_path, capsys):
    parser = argparse.ArgumentParser(prog="tetherocp")
    register(parser.add_subparsers(dest="command"))
    path = _tiny(tmp_path, seeds=1)
    out = tmp_path / "cli.h5"
    args = parser.parse_args(["sweep", str(path), "-o", str(out), "--workers", "0", "-q"])
    assert args.func(args) == 0
    assert "3 runs" in capsys.readouterr().out
    args = parser.parse_args(["sweep", str(path), "-o", str(out), "--workers", "0", "-q"])
    with pytest.raises(ProblemError, match="exists"):
        args.func(args)
    args = parser.parse_args(["sweep", str(path), "-o", str(out), "--workers", "0", "-q",
                              "--resume", "--backend", "vm"])
    assert args.func(args) == 0
    assert "0 runs" in capsys.readouterr().out
    args = parser.parse_args(["sweep", str(path), "-o", str(out), "--workers", "2",
                              "--scheduler", "tcp://127.0.0.1:1"])
    with pytest.raises(ProblemError, match="--workers"):
        args.func(args)
    with pytest.raises(SystemExit):
        parser.parse_args(["sweep", str(path), "-o", str(out), "--workers", "-1"])


@pytest.mark.slow
def test_ctrl_c_on_a_sweep_says_one_line_and_resume_is_quiet(tmp_path):
    # Ctrl-C reaches the terminal's whole process group, the Dask workers with it.
    pytest.importorskip("distributed")
    import subprocess
    import sys
    import threading
    import time

    exe = Path(sys.executable).parent / "tetherocp"
    path = _write(tmp_path, f"""
name = "long"
scenario = "{FIG6}"
backend = "vm"
[axes]
"run.orbits" = [0.2, 15.0, 15.5]
""", "long.toml")
    out = tmp_path / "long.h5"
    # The short run ends first; then both workers are inside a 15-orbit run (seconds).
    # The sweep starts with SIGINT at its default, as a terminal's foreground job does: a
    # job started with `&` from a script (`make test &`) inherits it ignored.
    proc = subprocess.Popen([str(exe), "sweep", str(path), "-o", str(out), "--workers", "2"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    err: list[str] = []
    reader = threading.Thread(target=lambda: err.extend(iter(lambda: proc.stderr.read(1), "")))
    reader.start()
    deadline = time.monotonic() + 120
    while " 1/3 " not in "".join(err) and time.monotonic() < deadline:
        assert proc.poll() is None, "".join(err)
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGINT)
    code = proc.wait(timeout=60)
    reader.join(timeout=10)
    text = "".join(err)
    assert code == 130, text
    last = text.replace("\r", "\n").strip().splitlines()[-1]
    assert last.startswith("tetherocp sweep: interrupted; 1 of 3 runs kept"), text
    assert last.endswith("--resume")
    for noise in ("Traceback", "KeyboardInterrupt", "CancelledError", "distributed.",
                  "Error"):
        assert noise not in text, text
    done = subprocess.run([str(exe), "sweep", str(path), "-o", str(out), "--workers", "2",
                           "--resume", "-q"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0 and done.stderr == "", done.stderr
    assert load_results(out).n_done == 3
