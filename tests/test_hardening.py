"""Bad input of every kind: no traceback, no silent nonsense, no clobbered file.

Each family of failure is held shut at its root: finite and bounded values in the one
validation layer, sizes counted before anything is allocated, HDF5 readers that check
schema, members and shapes first, one output layer that checks paths before the work and
writes atomically, one-line errors from ``main()``, and a kernel cache that trusts only
regular files whose bytes it hashed.
"""

from __future__ import annotations

import os
import shutil
import socket
import stat
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.conftest import PROBLEMS, SOLUTIONS
from tetherocp.cli import main
from tetherocp.cli.simulate import _metric_window
from tetherocp.io import (
    FileFormatError,
    OutputPathError,
    atomic_write_text,
    check_output,
    open_h5,
    remove_stale_temporaries,
)
from tetherocp.periodic.orbit import load
from tetherocp.problem import ProblemError, parse_problem
from tetherocp.simulation.runfile import load_run
from tetherocp.sweep.spec import MAX_RUNS, load_sweep
from tetherocp.sweep.store import SweepStore, load_results

EXE = Path(sys.executable).with_name("tetherocp")

GOOD = """
[tether]
model = "dumbbell"
length_m = 20000.0
subsatellite_mass_kg = 200.0
tether_mass_kg = 10.0

[orbit]
radius_m = 6870e3
inclination_deg = 45.0

[current]
law = "harmonic"
mean_eps = 1.2
amplitude_eps = 0.6
"""
#: Every numeric key of a problem file: (table, key, text in GOOD or None to append it).
NUMERIC_KEYS = [
    ("tether", "length_m"), ("tether", "subsatellite_mass_kg"), ("tether", "tether_mass_kg"),
    ("orbit", "radius_m"), ("orbit", "inclination_deg"), ("orbit", "perigee_deg"),
    ("orbit", "mu_m3_s2"), ("orbit", "dipole_T_m3"), ("current", "mean_eps"),
    ("current", "amplitude_eps"), ("current", "current_factor"),
]


def _with(table: str, key: str, value: str) -> str:
    """GOOD with ``[table] key = value`` set (replacing the key if present)."""
    lines = [line for line in GOOD.splitlines() if not line.startswith(f"{key} =")]
    at = lines.index(f"[{table}]") + 1
    lines.insert(at, f"{key} = {value}")
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- family 1


def test_good_problem_is_accepted():
    assert parse_problem(GOOD).params.length_m == 20000.0


@settings(max_examples=60, deadline=None)
@given(st.sampled_from(NUMERIC_KEYS), st.sampled_from(["inf", "-inf", "nan", "+inf", "-nan"]))
def test_every_numeric_key_refuses_non_finite_values(entry, literal):
    table, key = entry
    with pytest.raises(ProblemError, match=key):
        parse_problem(_with(table, key, literal))


OUT_OF_RANGE = {
    "length_m": [0.0, -1.0, 2e6, 1e300], "subsatellite_mass_kg": [0.0, 1e8, 1e300],
    "tether_mass_kg": [-1.0, 1e8], "radius_m": [6.0e6, 1e10, 1e300],
    "inclination_deg": [-0.1, 180.5], "mu_m3_s2": [0.0, 1.0, 1e25],
    "current_factor": [0.0, 1.5],
}


@settings(max_examples=60, deadline=None)
@given(st.sampled_from([(t, k) for t, k in NUMERIC_KEYS if k in OUT_OF_RANGE]), st.data())
def test_bounded_keys_refuse_out_of_range_values(entry, data):
    table, key = entry
    value = data.draw(st.sampled_from(OUT_OF_RANGE[key]))
    with pytest.raises(ProblemError, match=key):
        parse_problem(_with(table, key, repr(value)))


def test_huge_integer_is_refused_not_an_overflow_traceback():
    with pytest.raises(ProblemError, match="length_m"):
        parse_problem(_with("tether", "length_m", str(10**400)))


def test_derived_current_must_be_finite():
    # Each value is in range, but ε̄ = f_e I μ_m / (μ m) overflows.
    text = _with("current", "mean_A", "1e300").replace("mean_eps = 1.2\n", "")
    text = text.replace("amplitude_eps = 0.6", "amplitude_A = 0.0")
    text = text.replace("[orbit]\n", "[orbit]\ndipole_T_m3 = 1e300\n")
    with pytest.raises(ProblemError, match="finite"):
        parse_problem(text)


@pytest.mark.parametrize("argv", [
    ["periodic", "P", "-o", "x.h5", "--nodes", "1000000"],
    ["periodic", "P", "-o", "x.h5", "--nodes", "1"],
    ["continue", "P", "--param", "orbit.inclination_deg", "--to", "nan", "-o", "x.h5"],
    ["continue", "P", "--param", "orbit.inclination_deg", "--to", "1", "--steps", "99999999",
     "-o", "x.h5"],
    ["demo", "--orbits", "inf"],
])
def test_cost_and_finiteness_bounds_on_the_command_line(argv, capsys, tmp_path):
    argv = [str(PROBLEMS / "dumbbell_i45_eps1.5.toml") if a == "P" else a for a in argv]
    argv = [str(tmp_path / a) if a == "x.h5" else a for a in argv]
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "x.h5").exists()


def test_run_step_count_is_bounded(tmp_path, capsys):
    out = tmp_path / "r.h5"
    code = main(["estimate", str(PROBLEMS / "estimate_dumbbell_fig6.toml"), "-o", str(out),
                 "--set", "run.orbits=1000", "--set", "filter.step_s=0.01", "-q"])
    assert code == 2 and "limited to" in capsys.readouterr().err and not out.exists()


# --------------------------------------------------------------------------- family 2


def _sweep_file(tmp_path: Path, axes: str, name="s.toml") -> Path:
    path = tmp_path / name
    path.write_text(f'scenario = "{PROBLEMS / "estimate_dumbbell_fig6.toml"}"\n'
                    f'[overrides]\n"run.orbits" = 0.02\n[axes]\n{axes}\n')
    return path


@pytest.mark.parametrize("axes", [
    '"sensors.tension_std_N" = {start = 0.25, stop = 5.0, step = 1e-12}',
    '"sensors.tension_std_N" = {linspace = [0.1, 5.0, 100000000]}',
    '"run.seed" = {range = [0, 100000000000]}',
    '"sensors.tension_std_N" = {linspace = [0.1, 5.0, 20000]}\n"run.seed" = {range = [0, 20000]}',
    '"sensors.tension_std_N" = {start = -1e308, stop = 1e308, step = 1e-300}',
])
def test_sweep_sizes_are_counted_before_expansion(tmp_path, axes):
    start = time.perf_counter()
    with pytest.raises(ProblemError, match=f"{MAX_RUNS:,}|finite"):
        load_sweep(_sweep_file(tmp_path, axes))
    # Expanding (or validating) 1e8 values would take minutes and gigabytes.
    assert time.perf_counter() - start < 5.0


def test_sweep_axis_refuses_integers_beyond_64_bits(tmp_path):
    with pytest.raises(ProblemError, match="64 bits"):
        load_sweep(_sweep_file(tmp_path, f'"run.seed" = [1, {2**70}]'))


def test_declared_dataset_bomb_is_refused_before_reading(tmp_path):
    path = tmp_path / "bomb.h5"
    with h5py.File(path, "w") as f:
        f.attrs["schema"] = "tetherocp.orbit/1"
        f.attrs["problem"] = GOOD
        f.create_dataset("orbit/x", shape=(10**9, 4), dtype="f8", chunks=(65536, 4),
                         compression="gzip")
    assert path.stat().st_size < 100_000  # a few kB declaring 30 GiB
    with pytest.raises(FileFormatError, match="declares shape"):
        load(path)
    assert main(["show", str(path)]) == 2


def test_links_to_other_files_are_refused(tmp_path):
    path = tmp_path / "ext.h5"
    with h5py.File(path, "w") as f:
        f.attrs["schema"] = "tetherocp.run/1"
        f["time"] = h5py.ExternalLink("/etc/passwd", "/")
    with pytest.raises(FileFormatError, match="external link"):
        open_h5(path)


# --------------------------------------------------------------------------- family 3


def _orbit_copy(tmp_path: Path, name="dumbbell_i45_eps1.5.h5") -> Path:
    out = tmp_path / name
    shutil.copy(SOLUTIONS / name, out)
    return out


def test_stored_orbit_loads():
    orbit = load(SOLUTIONS / "dumbbell_i45_eps1.5.h5")
    assert np.all(np.isfinite(orbit.x)) and orbit.x.shape[1] == 4


@pytest.mark.parametrize("damage", ["nan_state", "wrong_width", "no_orbit", "schema_only",
                                    "tau_unsorted", "bad_monodromy", "no_problem"])
def test_damaged_orbit_files_are_refused(tmp_path, damage, capsys):
    path = _orbit_copy(tmp_path)
    with h5py.File(path, "r+") as f:
        if damage == "nan_state":
            f["orbit/x"][3, 1] = np.nan
        elif damage == "wrong_width":
            x = f["orbit/x"][()]
            del f["orbit/x"]
            f["orbit/x"] = np.hstack([x, x])
        elif damage == "no_orbit":
            del f["orbit"]
        elif damage == "schema_only":
            for name in list(f):
                del f[name]
            for name in list(f.attrs):
                if name != "schema":
                    del f.attrs[name]
        elif damage == "tau_unsorted":
            f["orbit/tau"][1] = 0.99
        elif damage == "bad_monodromy":
            del f["stability/collocation/monodromy"]
            f["stability/collocation/monodromy"] = np.zeros((3, 3))
        elif damage == "no_problem":
            del f.attrs["problem"]
    with pytest.raises(FileFormatError):
        load(path)
    for argv in (["show", str(path)], ["plot", str(path), "-o", str(tmp_path / "p.png")]):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "p.png").exists()


_SCHEMAS = ["tetherocp.orbit/1", "tetherocp.run/1", "tetherocp.sweep/1", "tetherocp.branch/1"]
_MEMBERS = ["orbit/nu", "orbit/tau", "orbit/x", "orbit/current", "stability/collocation/monodromy",
            "stability/collocation/multipliers", "time/nu", "time/t_s", "truth/x",
            "truth/tip_m", "estimate/x", "control/u", "table/index", "table/status",
            "branch/value", "branch/x", "axes/a", "grid/max_multiplier"]
_ATTRS = {"problem": GOOD, "truth_n": 1, "filter_n": 1, "scenario_name": "s", "mode": "open",
          "kind": "runs", "n_total": 3, "axis_keys": ["a"], "key": "orbit.inclination_deg",
          "nodes": 4}


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(schema=st.sampled_from(_SCHEMAS),
       members=st.lists(st.tuples(st.sampled_from(_MEMBERS),
                                  st.lists(st.integers(0, 5), min_size=0, max_size=3),
                                  st.sampled_from([0.0, 1.0, np.nan, np.inf, -1.0])),
                        max_size=8, unique_by=lambda m: m[0]),
       attrs=st.lists(st.sampled_from(sorted(_ATTRS)), unique=True))
def test_random_garbage_hdf5_gives_one_line_not_a_traceback(tmp_path, capsys, schema,
                                                            members, attrs):
    path = tmp_path / "garbage.h5"
    with h5py.File(path, "w") as f:
        f.attrs["schema"] = schema
        for name in attrs:
            f.attrs[name] = _ATTRS[name]
        for name, shape, fill in members:
            with_group = name.rpartition("/")[0]
            if with_group and with_group in f and not isinstance(f[with_group], h5py.Group):
                continue
            try:
                f.create_dataset(name, data=np.full(shape, fill))
            except (ValueError, TypeError):
                continue
    code = main(["show", str(path)])
    out = capsys.readouterr()
    assert code in (0, 2), out.err
    assert "Traceback" not in out.err
    if code == 2:
        assert len(out.err.strip().splitlines()) == 1
    else:
        # Accepted files show real numbers, never an unset scenario or a NaN orbit.
        assert "None" not in out.out and "nan" not in out.out.lower()


def test_incomplete_run_and_sweep_files_are_refused(tmp_path):
    run = tmp_path / "run.h5"
    with h5py.File(run, "w") as f:
        f.attrs["schema"] = "tetherocp.run/1"
    with pytest.raises(FileFormatError, match="truth_n"):
        load_run(run)
    sweep = tmp_path / "sweep.h5"
    with h5py.File(sweep, "w") as f:
        f.attrs["schema"] = "tetherocp.sweep/1"
        f.attrs["kind"] = "runs"
        f.attrs["n_total"] = 2
        f.attrs["axis_keys"] = ["a"]
        f["table/index"] = np.array([0, 5])
    with pytest.raises(FileFormatError, match="sweep file"):
        load_results(sweep)


# --------------------------------------------------------------------------- family 4


def test_output_may_not_be_an_input(tmp_path, capsys):
    problem = tmp_path / "p.toml"
    problem.write_text(GOOD)
    before = problem.read_bytes()
    assert main(["periodic", str(problem), "-o", str(problem), "--nodes", "20"]) == 2
    assert problem.read_bytes() == before
    assert "is the problem file" in capsys.readouterr().err
    link = tmp_path / "link.h5"
    link.symlink_to(problem)
    assert main(["periodic", str(problem), "-o", str(link), "--nodes", "20"]) == 2
    assert problem.read_bytes() == before


def test_run_output_may_not_be_the_scenario_reference(tmp_path, capsys):
    ref = _orbit_copy(tmp_path)
    scenario = tmp_path / "s.toml"
    text = (PROBLEMS / "estimate_dumbbell_fig6.toml").read_text()
    text = text.replace('problem = "dumbbell_i45_eps1.5.toml"',
                        f'problem = "{PROBLEMS / "dumbbell_i45_eps1.5.toml"}"')
    text = text.replace('reference = "../solutions/dumbbell_i45_eps1.5.h5"',
                        f'reference = "{ref}"')
    scenario.write_text(text)
    before = ref.read_bytes()
    assert main(["estimate", str(scenario), "-o", str(ref), "-q", "--backend", "vm"]) == 2
    assert ref.read_bytes() == before
    assert "reference orbit" in capsys.readouterr().err


def test_output_checks_refuse_folders_fifos_and_missing_folders(tmp_path):
    with pytest.raises(OutputPathError, match="is a folder"):
        check_output(tmp_path)
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    with pytest.raises(OutputPathError, match="not a regular file"):
        check_output(fifo)
    with pytest.raises(OutputPathError, match="does not exist"):
        check_output(tmp_path / "missing" / "x.h5")
    assert check_output(tmp_path / "new.h5") == tmp_path / "new.h5"


def test_output_errors_come_before_the_work(tmp_path, capsys):
    start = time.perf_counter()
    code = main(["periodic", str(PROBLEMS / "flexible_n8_fig9.toml"), "-o",
                 str(tmp_path / "missing" / "x.h5")])
    assert code == 2 and time.perf_counter() - start < 5.0  # the solve takes longer
    assert "does not exist" in capsys.readouterr().err
    assert main(["codegen", str(PROBLEMS / "simulate_case4_filtered.toml"), "--onboard", "-o",
                 str(PROBLEMS / "simulate_case4_filtered.toml")]) == 2


def test_atomic_outputs_respect_the_umask(tmp_path):
    old = os.umask(0o027)
    try:
        path = atomic_write_text(tmp_path / "a.txt", "x")
    finally:
        os.umask(old)
    assert stat.S_IMODE(path.stat().st_mode) == 0o640
    assert [p.name for p in tmp_path.iterdir()] == ["a.txt"]


def test_interrupted_png_keeps_the_old_figure(tmp_path, monkeypatch):
    from tetherocp.plots import plt, save

    target = tmp_path / "fig.png"
    target.write_bytes(b"old figure")
    fig = plt.figure()

    def killed(*args, **kwargs):
        Path(args[0]).write_bytes(b"half")
        raise KeyboardInterrupt

    monkeypatch.setattr(fig, "savefig", killed)
    with pytest.raises(KeyboardInterrupt):
        save(fig, target)
    assert target.read_bytes() == b"old figure"
    assert [p.name for p in tmp_path.iterdir()] == ["fig.png"]


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_stale_temporaries_of_killed_runs_are_swept_up(tmp_path):
    old = time.time() - 3600
    stale = tmp_path / f".x.h5.{_dead_pid()}.abcd1234.tmp"
    legacy = tmp_path / ".x.h5.k2j4h5g6.tmp"
    live = tmp_path / f".y.h5.{os.getpid()}.abcd1234.tmp"
    foreign = tmp_path / ".notes.tmp"
    for p in (stale, legacy, live, foreign):
        p.write_bytes(b"")
        os.utime(p, (old, old))
    fresh = tmp_path / f".z.h5.{_dead_pid()}.abcd1234.tmp"
    fresh.write_bytes(b"")  # written after this process started: not ours to judge
    check_output(tmp_path / "out.h5")
    left = {p.name for p in tmp_path.iterdir()}
    assert stale.name not in left and legacy.name not in left
    assert {live.name, foreign.name, fresh.name} <= left
    assert remove_stale_temporaries(tmp_path) == []


# --------------------------------------------------------------------------- families 5 and 6


BAD_COMMANDS = [
    (["periodic", "MISSING.toml", "-o", "OUT/x.h5"], 2),
    (["periodic", "P", "-o", "TMP"], 2),
    (["continue", "P", "--param", "orbit.colour", "--to", "1", "-o", "OUT/b.h5"], 2),
    (["continue", "P", "--param", "orbit.inclination_deg", "--to", "1", "-o", "P"], 2),
    (["show", "MISSING.h5"], 2),
    (["show", "TMP"], 2),
    (["show", "P"], 2),
    (["plot", "P"], 2),
    (["plot", "ORBIT", "-o", "ORBIT"], 2),
    (["estimate", "P", "-o", "OUT/r.h5"], 2),
    (["estimate", "S", "-o", "OUT/missing/r.h5"], 2),
    (["simulate", "S", "-o", "S"], 2),
    (["simulate", "S", "-o", "OUT/r.h5", "--set", "run.orbits=inf"], 2),
    (["sweep", "P", "-o", "OUT/s.h5"], 2),
    (["sweep", "MISSING.toml", "-o", "OUT/s.h5"], 2),
    (["codegen", "MISSING.toml"], 2),
    (["codegen", "S", "--onboard", "-o", "P"], 2),
    (["demo", "S", "--out", "P"], 2),
    (["bogus-command"], 2),
]


@pytest.mark.parametrize(("argv", "code"), BAD_COMMANDS, ids=[" ".join(a[:2]) for a, _ in
                                                              BAD_COMMANDS])
def test_every_subcommand_on_bad_input_prints_one_line(tmp_path, capsys, argv, code):
    names = {"P": str(PROBLEMS / "dumbbell_i45_eps1.5.toml"),
             "S": str(PROBLEMS / "estimate_dumbbell_fig6.toml"),
             "ORBIT": str(_orbit_copy(tmp_path)), "TMP": str(tmp_path),
             "MISSING.toml": str(tmp_path / "missing.toml"),
             "MISSING.h5": str(tmp_path / "missing.h5")}
    argv = [names.get(a, a.replace("OUT", str(tmp_path))) for a in argv]
    before = {p.name for p in tmp_path.iterdir()}
    try:
        got = main(argv)
    except SystemExit as exc:  # argparse's refusals
        got = exc.code
    err = capsys.readouterr().err
    assert got == code, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert {p.name for p in tmp_path.iterdir()} == before  # nothing left behind


def _cli(*args, env=None):
    return subprocess.run([str(EXE), *args], capture_output=True, text=True, timeout=120,
                          env={**os.environ, **(env or {})})


def test_broken_pipe_is_quiet():
    proc = subprocess.run(f"'{EXE}' show '{SOLUTIONS / 'flexible_n8_fig9.h5'}' | head -c 10",
                          shell=True, capture_output=True, text=True, timeout=120)
    assert len(proc.stdout) == 10
    assert "Traceback" not in proc.stderr and "BrokenPipe" not in proc.stderr


def test_cache_and_compiler_errors_are_one_line(tmp_path):
    if shutil.which("cc") is None:
        pytest.skip("needs a C compiler")
    open_cache = tmp_path / "open_cache"
    open_cache.mkdir()
    open_cache.chmod(0o777)
    scenario = str(PROBLEMS / "estimate_dumbbell_fig6.toml")
    proc = _cli("codegen", scenario, "-q", env={"TETHEROCP_CACHE": str(open_cache)})
    assert proc.returncode == 1 and "writable by group or others" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and "Traceback" not in proc.stderr
    private = tmp_path / "private"
    proc = _cli("codegen", scenario, "-q", env={"TETHEROCP_CACHE": str(private),
                                                "CC": "/bin/false"})
    assert proc.returncode == 1 and "C compiler failed" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and "Traceback" not in proc.stderr
    # Without -q the build was announced first; the failure is still the one last line.
    proc = _cli("codegen", scenario, env={"TETHEROCP_CACHE": str(private), "CC": "/bin/false"})
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 1 and lines[-1].startswith("tetherocp: failed: C compiler failed")
    assert "compiling 2 kernels" in lines[0] and "Traceback" not in proc.stderr


def test_no_compiler_warns_once_on_one_line(tmp_path):
    out = tmp_path / "r.h5"
    proc = _cli("estimate", str(PROBLEMS / "estimate_dumbbell_fig6.toml"), "-o", str(out), "-q",
                "--set", "run.orbits=0.05", "--backend", "auto",
                env={"CC": "tetherocp-no-such-compiler", "TETHEROCP_CACHE": str(tmp_path / "c")})
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.strip().splitlines() == [
        proc.stderr.strip().splitlines()[0]] and "no C compiler found" in proc.stderr
    # Labels name the orbits actually used: a 0.05-orbit run has no "final 5 orbits".
    assert "over the whole run (0.05 orbits)" in proc.stdout and "final" not in proc.stdout


def test_metric_window_words():
    from tetherocp.scenario import load_scenario

    sc = load_scenario(PROBLEMS / "estimate_case1.toml")
    short = sc.with_values({"run.orbits": 3.0, "run.metric_orbits": 5.0})
    assert _metric_window(short, {"orbits": 3.0}) == "over the whole run (3.00 orbits)"
    long = sc.with_values({"run.orbits": 10.0, "run.metric_orbits": 4.0})
    assert _metric_window(long, {"orbits": 10.0}) == "over the final 4 orbits"


# --------------------------------------------------------------------------- family 7


def test_symlinked_cache_entry_is_never_loaded(cache, tmp_path):
    import casadi as ca

    from tetherocp.codegen.compile import compile_functions

    if shutil.which("cc") is None:
        pytest.skip("needs a C compiler")
    x = ca.SX.sym("x")
    f = ca.Function("hardening_sq", [x], [x * x + 1])
    first = compile_functions([f], name="hardening_sq")
    elsewhere = tmp_path / "elsewhere.so"
    shutil.copy(first.path, elsewhere)  # same bytes: the sidecar's hash matches
    first.path.unlink()
    first.path.symlink_to(elsewhere)
    again = compile_functions([f], name="hardening_sq")
    assert not again.from_cache, "a symlinked library must be rebuilt, not followed"
    assert first.path.is_file() and not first.path.is_symlink()
    assert float(again["hardening_sq"](3.0)) == 10.0
    # The loaded copy is private and gone: nothing but the entry's own files remain.
    assert not [p for p in cache.iterdir() if p.name.startswith(".load-")]


def _port_nobody_listens_on() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unreachable_scheduler_fails_fast_and_leaves_no_file(tmp_path):
    from tetherocp.sweep.execute import run_sweep

    sweep = load_sweep(_sweep_file(tmp_path, '"run.seed" = [0, 1]'))
    out = tmp_path / "r.h5"
    start = time.perf_counter()
    with pytest.raises(ProblemError, match="cannot connect"):
        run_sweep(sweep, out, scheduler=f"tcp://127.0.0.1:{_port_nobody_listens_on()}",
                  progress=False)
    assert time.perf_counter() - start < 3.0
    assert not out.exists()


def test_resume_refuses_a_replaced_reference_orbit(tmp_path):
    ref = _orbit_copy(tmp_path)
    scenario = tmp_path / "s.toml"
    text = (PROBLEMS / "estimate_dumbbell_fig6.toml").read_text()
    text = text.replace('problem = "dumbbell_i45_eps1.5.toml"',
                        f'problem = "{PROBLEMS / "dumbbell_i45_eps1.5.toml"}"')
    scenario.write_text(text.replace('reference = "../solutions/dumbbell_i45_eps1.5.h5"',
                                     f'reference = "{ref}"'))
    sweep_file = tmp_path / "sw.toml"
    sweep_file.write_text(f'scenario = "{scenario}"\n[axes]\n"run.seed" = [0, 1]\n')
    out = tmp_path / "r.h5"
    SweepStore.create(out, load_sweep(sweep_file)).close()
    SweepStore.resume(out, load_sweep(sweep_file)).close()  # unchanged: accepted
    with h5py.File(ref, "r+") as f:
        f["orbit/x"][0, 0] += 1e-9
    with pytest.raises(ProblemError, match="reference_sha256"):
        SweepStore.resume(out, load_sweep(sweep_file))


def test_a_scenario_beyond_the_step_budget_is_refused_wherever_it_is_changed():
    from tetherocp.scenario import MAX_RUN_STEPS, load_scenario

    sc = load_scenario(PROBLEMS / "estimate_case1.toml")
    # 1000 orbits of 94 min at a 1 s step is 5.7 million steps: allowed; a 0.5 s step
    # doubles it past the bound, from Python as from the command line.
    assert sc.with_value("run.orbits", 1000.0).run.orbits == 1000.0
    with pytest.raises(ProblemError, match=f"{MAX_RUN_STEPS:,}"):
        sc.with_value("run.orbits", 1000.0).with_value("filter.step_s", 0.5)


def test_a_branch_file_whose_arrays_do_not_fit_its_problem_is_refused(tmp_path):
    import h5py

    from tetherocp.io import FileFormatError
    from tetherocp.periodic.continuation import load_branch

    path = tmp_path / "b.h5"
    with h5py.File(path, "w") as f:
        f.attrs.update(schema="tetherocp.branch/1", key="orbit.inclination_deg",
                       method="natural", nodes=11, seconds=0.0,
                       problem=(PROBLEMS / "dumbbell_i45_eps1.5.toml").read_text())
        g = f.create_group("branch")
        g["value"] = [1.0, 2.0]
        g["x"] = np.zeros((2, 11, 6))  # a dumbbell state has 4 entries, not 6
        g["multipliers"] = np.ones((2, 4))
        g["amplitude_in_plane_deg"] = [0.0, 0.0]
        g["amplitude_out_of_plane_deg"] = [0.0, 0.0]
        f.create_group("events").attrs["count"] = 0
    with pytest.raises(FileFormatError, match="/branch/x"):
        load_branch(path)
    assert main(["show", str(path)]) == 2


def test_solve_refuses_node_counts_outside_its_range_from_python_too():
    from tetherocp.periodic import solve
    from tetherocp.problem import load_problem

    problem = load_problem(PROBLEMS / "dumbbell_i45_eps1.5.toml")
    for nodes in (5, 1_000_000, 2.5, True):
        with pytest.raises(ProblemError, match="nodes"):
            solve(problem, nodes=nodes)


# --------------------------------------------------------------------------- malformed settings


#: Settings files that are no settings files: (name, bytes, words the message must hold).
MALFORMED_TOML = [
    ("deep_arrays", b"name = " + b"[" * 3000 + b"]" * 3000 + b"\n", "nested too deeply"),
    ("deep_inline_tables", b"a = " + b"{b = " * 3000 + b"1" + b"}" * 3000 + b"\n",
     "nested too deeply"),
    ("deep_dotted_table", b"[" + b".".join([b"x"] * 3000) + b"]\ny = 1\n",
     "nested more than 16 levels deep"),
    ("not_utf8", b"name = \"\xff\xfe\"\n", "not UTF-8 text (byte 0xff at offset 8)"),
    ("too_large", b"# " + b"x" * (1024 * 1024) + b"\n", "larger than 1048576 bytes"),
]


@pytest.mark.parametrize("command", ["periodic", "simulate", "sweep", "codegen"])
@pytest.mark.parametrize(("name", "data", "words"), MALFORMED_TOML,
                         ids=[m[0] for m in MALFORMED_TOML])
def test_a_malformed_settings_file_is_bad_input_naming_it(tmp_path, capsys, command, name,
                                                          data, words):
    path = tmp_path / f"{name}.toml"
    path.write_bytes(data)
    argv = {"periodic": ["periodic", str(path), "-o", str(tmp_path / "o.h5")],
            "simulate": ["simulate", str(path), "-o", str(tmp_path / "r.h5")],
            "sweep": ["sweep", str(path), "-o", str(tmp_path / "s.h5")],
            "codegen": ["codegen", "--onboard", str(path), "-o", str(tmp_path / "c")]}[command]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"tetherocp: error: {path}: ") and words in err, err
    assert len(err.splitlines()) == 1 and "RecursionError" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]


def test_a_deeply_nested_setting_on_the_command_line_is_bad_input(tmp_path, capsys):
    out = tmp_path / "r.h5"
    assert main(["simulate", str(PROBLEMS / "estimate_dumbbell_fig6.toml"), "-o", str(out),
                 "--set", "run.orbits=" + "[" * 3000]) == 2
    assert capsys.readouterr().err.strip() == (
        "tetherocp: error: --set run.orbits: the value nests arrays or tables too deeply to "
        "parse")
    assert main(["simulate", str(PROBLEMS / "estimate_dumbbell_fig6.toml"), "-o", str(out),
                 "--set", "run.orbits=" + "[" * 20 + "1" + "]" * 20]) == 2
    assert "nested more than 16 levels deep" in capsys.readouterr().err
    assert not out.exists()


def test_a_stored_problem_nested_too_deeply_is_refused_naming_the_file(tmp_path, capsys):
    orbit = _orbit_copy(tmp_path)
    with h5py.File(orbit, "r+") as f:
        f.attrs["problem"] = "name = " + "[" * 3000 + "]" * 3000
    assert main(["show", str(orbit)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"tetherocp: error: {orbit}") and "nested too deeply" in err, err
