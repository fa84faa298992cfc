"""Faults of the machine while outputs are written: failures with one line, never crashes.

Every writer (orbit, optimum, branch, run and sweep files, figures, the C export, the
kernel cache) meets a full disk, a quota, an I/O error or a failed rename with
:class:`tetherocp.io.OutputWriteError` ("cannot write PATH: REASON", exit status 1 on the
command line), removes its temporary file and leaves the previous file under the final
name. The faults are injected where the operating system would report them: the write to
the temporary file, its close (where NFS reports a full disk), the fsync, the rename, and
HDF5's own flush and close. A sweep that meets a full disk keeps its finished runs and is
completed by ``--resume``.

Two tests use real faults of the kernel instead: a file-size limit (``RLIMIT_FSIZE``,
anywhere) and a small tmpfs mounted by the test (root only; skipped otherwise).
"""

from __future__ import annotations

import builtins
import contextlib
import errno
import io
import os
import re
import resource
import signal
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from tests.conftest import PROBLEMS, SOLUTIONS
from tetherocp.cli import main
from tetherocp.io import OutputWriteError, atomic_write_files
from tetherocp.problem import load_problem

EXE = Path(sys.executable).parent / "tetherocp"
DUMBBELL = "dumbbell_i25_eps1.2_var"
ORBIT = SOLUTIONS / f"{DUMBBELL}.h5"
FIG6 = PROBLEMS / "estimate_dumbbell_fig6.toml"
#: A sweep of three runs of a twentieth of an orbit (a fraction of a second each), in the
#: VM: the results file is then the only file the sweep writes.
TINY_SWEEP = f"""
name = "tiny"
scenario = "{FIG6}"
seed = 3
traces = true
backend = "vm"
[overrides]
"run.orbits" = 0.05
"run.metric_orbits" = 0.05
[axes]
"sensors.tension_std_N" = [0.25, 1.0, 4.0]
"""
#: The package's temporary names (tetherocp.io): only writes to them are made to fail.
_TMP = re.compile(r"\..+\.\d+\.[a-z0-9_]{8}\.tmp\Z")

REASONS = {errno.ENOSPC: "no space left on device", errno.EDQUOT: "disk quota exceeded",
           errno.EIO: "input/output error"}


# --------------------------------------------------------------------------- injection


def _oserror(code: int) -> OSError:
    return OSError(code, os.strerror(code))


class _FailingFile:
    """A file whose write or close fails as the disk would (everything else passes)."""

    def __init__(self, fh, kind: str, code: int):
        self._fh, self._kind, self._code = fh, kind, code

    def write(self, data):
        if self._kind == "write":
            raise _oserror(self._code)
        return self._fh.write(data)

    def close(self):
        self._fh.close()
        if self._kind == "close":
            raise _oserror(self._code)

    def fileno(self):
        # Writers that find a descriptor write through it (PIL does): keep them on write().
        raise io.UnsupportedOperation("fileno")

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __getattr__(self, name):
        return getattr(self._fh, name)


#: Fault kinds: (what fails, the errno it reports).
FAULTS = {
    "write": ("write", errno.ENOSPC),   # a full disk
    "close": ("close", errno.EDQUOT),   # a quota, reported when the file is closed (NFS)
    "fsync": ("fsync", errno.EIO),      # the device fails while the data goes to disk
    "rename": ("rename", errno.EIO),    # the finished file cannot take its name
}
#: Faults of HDF5 itself, for the HDF5 writers.
H5_FAULTS = {
    "h5flush": ("h5flush", errno.ENOSPC),
    "h5close": ("h5close", errno.ENOSPC),
}


def inject(monkeypatch, kind: str, code: int) -> None:
    """Make one step of writing an output fail with ``code``."""
    if kind in ("write", "close"):
        real_open = builtins.open

        def failing_open(file, mode="r", *args, **kwargs):
            fh = real_open(file, mode, *args, **kwargs)
            if "w" in mode and isinstance(file, str | os.PathLike) and \
                    _TMP.match(os.path.basename(os.fspath(file))):
                return _FailingFile(fh, kind, code)
            return fh

        monkeypatch.setattr(builtins, "open", failing_open)
    elif kind == "fsync":
        def failing_fsync(fd):
            raise _oserror(code)

        monkeypatch.setattr(os, "fsync", failing_fsync)
    elif kind == "rename":
        def failing_replace(src, dst, **kwargs):
            raise _oserror(code)

        monkeypatch.setattr(os, "replace", failing_replace)
    elif kind == "h5flush":
        def failing_flush(self):
            # How h5py reports it: no errno of its own, HDF5's quoted in the message.
            raise RuntimeError("Unable to synchronously flush file (file write failed: "
                               f"errno = {code}, error message = '{os.strerror(code)}')")

        monkeypatch.setattr(h5py.File, "flush", failing_flush)
    elif kind == "h5close":
        real_close = h5py.File.close

        def failing_close(self):
            real_close(self)
            raise OSError(code, f"Can't close file (file write failed: errno = {code})")

        monkeypatch.setattr(h5py.File, "close", failing_close)
    else:  # pragma: no cover - a typo in a test
        raise ValueError(kind)


def _limited(limit_bytes: int):
    """A subprocess set-up: files may not grow past ``limit_bytes`` (the kernel refuses
    with EFBIG, as a full disk refuses with ENOSPC)."""
    def setup():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))
    return setup


def _listing(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


# --------------------------------------------------------------------------- the writers


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    """One small result of each kind, computed once."""
    from tetherocp.periodic.continuation import continue_orbit
    from tetherocp.periodic.optimal import load_optimum
    from tetherocp.periodic.orbit import solve
    from tetherocp.scenario import load_scenario
    from tetherocp.simulation import run_scenario
    from tetherocp.sweep.spec import load_sweep

    problem = load_problem(DUMBBELL)
    scenario = load_scenario("simulate_dumbbell_fig8").with_values([("run.orbits", 0.01)])
    sweep_file = tmp_path_factory.mktemp("sweep") / "tiny.toml"
    sweep_file.write_text(TINY_SWEEP, encoding="utf-8")
    return {
        "orbit": solve(problem, nodes=20, stability=("collocation",)),
        "optimum": load_optimum(SOLUTIONS / "optimal_dumbbell_fig8.h5"),
        "branch": continue_orbit(problem, "current.mean_eps", 1.25, steps=1, nodes=20),
        "run": run_scenario(scenario, backend="vm"),
        "sweep": load_sweep(sweep_file),
    }


def _write_png(results, path):
    from tetherocp.plots import plt, save

    fig = plt.figure(figsize=(1, 1))
    fig.gca().plot([0, 1], [0, 1])
    save(fig, path)


def _write_sweep(results, path):
    from tetherocp.sweep.store import SweepStore

    SweepStore.create(path, results["sweep"]).close()


def _write_run(results, path):
    from tetherocp.simulation.runfile import save_run

    save_run(results["run"], path)


def _write_export(results, path):
    # The C export writes its files together (tetherocp.onboard.export); two stand for all.
    atomic_write_files({path: "int main(void) { return 0; }\n",
                        path.with_name("Makefile"): "all:\n"})


WRITERS = {
    "orbit": (lambda r, p: r["orbit"].save(p), "o.h5", True),
    "optimum": (lambda r, p: r["optimum"].save(p), "opt.h5", True),
    "branch": (lambda r, p: r["branch"].save(p), "b.h5", True),
    "run": (_write_run, "r.h5", True),
    "sweep": (_write_sweep, "s.h5", True),
    "png": (_write_png, "p.png", False),
    "export": (_write_export, "main.c", False),
}

CASES = [(w, f) for w, (_, _, h5) in WRITERS.items()
         for f in [*FAULTS, *(H5_FAULTS if h5 else ())]]


@pytest.mark.parametrize(("writer", "fault"), CASES, ids=[f"{w}-{f}" for w, f in CASES])
def test_a_writer_that_meets_a_fault_fails_cleanly(results, tmp_path, monkeypatch, writer,
                                                   fault):
    write, name, _ = WRITERS[writer]
    kind, code = {**FAULTS, **H5_FAULTS}[fault]
    target = tmp_path / name
    target.write_bytes(b"the previous file")
    before = _listing(tmp_path)
    with monkeypatch.context() as mp:
        inject(mp, kind, code)
        with pytest.raises(OutputWriteError) as caught:
            write(results, target)
    message = str(caught.value)
    assert message.startswith(f"cannot write {target}: {REASONS[code]}"), message
    assert "\n" not in message and caught.value.errno == code
    # No temporary left, the previous file intact, nothing else written.
    assert _listing(tmp_path) == before


@pytest.mark.parametrize("writer", list(WRITERS))
def test_the_writers_still_write(results, tmp_path, writer):
    """The same writers without a fault: the file appears, and no temporary beside it."""
    write, name, _ = WRITERS[writer]
    write(results, tmp_path / name)
    assert (tmp_path / name).stat().st_size > 0
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_an_hdf5_file_is_written_whole_after_the_block(results, tmp_path, monkeypatch):
    """The HDF5 writers build the file in memory: nothing touches the disk until the
    block is done, so a failure inside it has no file to leave behind."""
    from tetherocp.io import atomic_h5

    seen = []
    with atomic_h5(tmp_path / "x.h5", "tetherocp.test/1") as f:
        f.create_dataset("x", data=np.arange(1000.0))
        seen = [p.stat().st_size for p in tmp_path.iterdir()]
    assert seen == [0]  # only the empty temporary existed while the block ran
    with h5py.File(tmp_path / "x.h5", "r") as f:
        assert f.attrs["schema"] == "tetherocp.test/1" and f["x"][-1] == 999.0


# --------------------------------------------------------------------------- command line


def test_a_full_disk_is_a_failure_named_by_the_output(tmp_path, monkeypatch, capsys):
    out = tmp_path / "o.h5"
    inject(monkeypatch, "write", errno.ENOSPC)
    code = main(["periodic", DUMBBELL, "--nodes", "20", "--no-integration", "-q", "-o",
                 str(out)])
    err = capsys.readouterr().err
    assert code == 1, err
    assert err.strip() == f"tetherocp: failed: cannot write {out}: no space left on device"
    assert list(tmp_path.iterdir()) == []


def test_a_figure_that_cannot_be_written_does_not_blame_the_input(tmp_path, monkeypatch,
                                                                   capsys):
    out = tmp_path / "p.png"
    inject(monkeypatch, "write", errno.ENOSPC)
    code = main(["plot", str(ORBIT), "-q", "-o", str(out)])
    err = capsys.readouterr().err
    assert code == 1, err
    assert err.strip() == f"tetherocp: failed: cannot write {out}: no space left on device"
    assert "inconsistent" not in err and str(ORBIT) not in err
    assert list(tmp_path.iterdir()) == []


def test_a_reader_that_goes_away_is_not_a_bad_input():
    """``show`` of a run or sweep prints from inside the readers' net: a closed pipe there
    is the reader's business (exit status 141), not an inconsistent input."""
    from tetherocp.cli.view import _Reading

    with pytest.raises(BrokenPipeError), _Reading(ORBIT):
        raise BrokenPipeError(errno.EPIPE, os.strerror(errno.EPIPE))
    with pytest.raises(OutputWriteError), _Reading(ORBIT):
        raise OutputWriteError("p.png", "no space left on device", errno.ENOSPC)


# --------------------------------------------------------------------------- sweeps


def _sweep_file(tmp_path: Path) -> Path:
    path = tmp_path / "tiny.toml"
    path.write_text(TINY_SWEEP, encoding="utf-8")
    return path


def test_a_sweep_that_meets_a_full_disk_keeps_its_runs_and_resumes(tmp_path, monkeypatch,
                                                                   capsys):
    from tetherocp.sweep import store
    from tetherocp.sweep.store import load_results

    sweep, out = _sweep_file(tmp_path), tmp_path / "s.h5"
    real_reserve = store.reserve_space
    calls = []

    def full_after_the_first_run(fd, offset, nbytes, path):
        calls.append(offset + nbytes)
        if len(calls) > 1:
            raise OutputWriteError(path, "no space left on device", errno.ENOSPC)
        real_reserve(fd, offset, nbytes, path)

    with monkeypatch.context() as mp:
        mp.setattr(store, "reserve_space", full_after_the_first_run)
        code = main(["sweep", str(sweep), "-o", str(out), "--workers", "0", "-q"])
    err = capsys.readouterr().err
    assert code == 1, err
    assert err.strip() == (f"tetherocp: failed: cannot write {out}: no space left on device; "
                           "1 of 3 runs are kept; once there is space, complete them with: "
                           f"tetherocp sweep {sweep} -o {out} --resume")
    kept = load_results(out)
    assert kept.n_done == 1 and not kept.attrs["complete"] and kept.traces(0)
    # The space reserved for the append was given back once it was written.
    assert out.stat().st_size < calls[0]
    assert main(["sweep", str(sweep), "-o", str(out), "--workers", "0", "-q", "--resume"]) == 0
    done = load_results(out)
    assert done.n_done == 3 and bool(done.attrs["complete"])
    assert list(done.table["index"]) == [0, 1, 2] and all(done.ok)


def test_a_sweep_whose_first_run_cannot_be_stored_leaves_no_file(tmp_path, monkeypatch,
                                                                 capsys):
    from tetherocp.sweep import store

    def full(fd, offset, nbytes, path):
        raise OutputWriteError(path, "disk quota exceeded", errno.EDQUOT)

    out = tmp_path / "s.h5"
    monkeypatch.setattr(store, "reserve_space", full)
    assert main(["sweep", str(_sweep_file(tmp_path)), "-o", str(out), "--workers", "0",
                 "-q"]) == 1
    err = capsys.readouterr().err.strip()
    assert err == f"tetherocp: failed: cannot write {out}: disk quota exceeded; no run was kept"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tiny.toml"]


def test_a_sweep_append_whose_flush_fails_releases_the_file(results, tmp_path, monkeypatch):
    """A flush that fails, errno or not, means the rows did not reach the disk: the store
    reports it and closes the file for good (using it again would crash HDF5 at exit)."""
    from tetherocp.sweep.store import SweepStore
    from tetherocp.sweep.tasks import run_one

    sweep = results["sweep"]
    store = SweepStore.create(tmp_path / "s.h5", sweep)
    record = run_one(sweep.run_spec(0))
    with monkeypatch.context() as mp:
        def failing_flush(self):
            raise RuntimeError("Unable to synchronously flush file (file write failed)")

        mp.setattr(h5py.File, "flush", failing_flush)
        with pytest.raises(OutputWriteError, match=r"s\.h5: Unable to synchronously flush"):
            store.append([record])
    assert not store.f.id.valid and store.done() == set()
    store.close()  # nothing more to do, and no second error


def test_hdf5_meeting_the_limit_inside_a_sweep_append_does_not_crash(tmp_path):
    """Without the reservation, HDF5 itself fails in the middle of an append: the store
    releases the file (no crash at exit, one line), and says the file may be damaged."""
    sweep, out = _sweep_file(tmp_path), tmp_path / "s.h5"
    # The whole file, once: the limit then leaves room for all but the last append.
    assert main(["sweep", str(sweep), "-o", str(out), "--workers", "0", "-q"]) == 0
    limit = out.stat().st_size - 1
    out.unlink()
    script = (
        "import sys\n"
        "import tetherocp.sweep.store as store\n"
        "store.reserve_space = lambda *args: None\n"
        "from tetherocp.cli import main\n"
        f"sys.exit(main(['sweep', {str(sweep)!r}, '-o', {str(out)!r}, '--workers', '0', "
        "'-q']))\n"
    )
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=300, preexec_fn=_limited(limit))
    assert proc.returncode == 1, proc.stderr  # 139 (a segmentation fault) before
    line = proc.stderr.strip()
    assert "\n" not in line and "Traceback" not in line and "Exception ignored" not in line
    assert re.fullmatch(rf"tetherocp: failed: cannot write {re.escape(str(out))}: file too "
                        rf"large; ({re.escape(str(out))} may be damaged; start again with "
                        r"--overwrite|2 of 3 runs are kept; .* --resume)", line), line


# --------------------------------------------------------------------------- kernel cache


def _tiny_function():
    import casadi as ca

    x = ca.SX.sym("x", 2)
    return ca.Function("fault_kernel", [x], [ca.sin(x) * 2])


def _entries(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.iterdir() if not p.name.endswith(".lock"))


def test_a_kernel_cache_that_cannot_take_a_library_fails_cleanly(cache, monkeypatch):
    from tetherocp.codegen import cache as kernel_cache
    from tetherocp.codegen import compile_functions, find_compiler

    if find_compiler() is None:
        pytest.skip("needs a C compiler")

    def full(path, data, durable=True):
        raise _oserror(errno.ENOSPC)

    with monkeypatch.context() as mp:
        mp.setattr(kernel_cache, "_write_private", full)
        with pytest.raises(OutputWriteError) as caught:
            compile_functions([_tiny_function()], "faulty")
    assert re.fullmatch(rf"cannot write {re.escape(str(cache))}/faulty-[0-9a-f]{{16}}\.so: "
                        "no space left on device", str(caught.value)), caught.value
    assert _entries(cache) == []  # no entry, no build folder
    with monkeypatch.context() as mp:
        inject(mp, "rename", errno.EIO)
        with pytest.raises(OutputWriteError, match="input/output error"):
            compile_functions([_tiny_function()], "faulty")
    assert _entries(cache) == []
    # Built, then loaded from a cache that has no room for the private copy a load makes.
    lib = compile_functions([_tiny_function()], "faulty")
    assert float(lib["fault_kernel"]([0.5, 0.0])[0]) == pytest.approx(2 * np.sin(0.5))
    with monkeypatch.context() as mp:
        mp.setattr(kernel_cache, "_write_private", full)
        with pytest.raises(OutputWriteError) as caught:
            compile_functions([_tiny_function()], "faulty")
    assert str(caught.value).startswith(f"cannot write {cache}: no space left on device")


def test_a_compiler_that_meets_a_full_disk_is_reported_as_such(cache, tmp_path, monkeypatch,
                                                                capsys):
    compiler = tmp_path / "fullcc"
    compiler.write_text('#!/bin/sh\nif [ "$1" = "--version" ]; then echo "fullcc 1"; exit 0; '
                        'fi\necho "fatal error: error writing to k.so: No space left on '
                        'device" >&2\nexit 1\n')
    compiler.chmod(0o755)
    monkeypatch.setenv("CC", str(compiler))
    code = main(["codegen", "estimate_dumbbell_fig6", "-q"])
    err = capsys.readouterr().err.strip()
    assert code == 1, err
    assert re.fullmatch(rf"tetherocp: failed: cannot write {re.escape(str(cache))}/\S+\.so: no "
                        r"space left on device \(the C compiler could not write the "
                        r"library\)", err), err
    assert _entries(cache) == []


# --------------------------------------------------------------------------- the C export


def test_the_c_export_replaces_all_its_files_or_none(tmp_path, monkeypatch, capsys):
    from tetherocp.onboard.export import FILES

    out = tmp_path / "onboard"
    out.mkdir()
    for name in FILES:
        (out / name).write_text(f"old {name}\n")
    before = _listing(out)
    written = []
    real_open = builtins.open

    def full_at_the_fifth(file, mode="r", *args, **kwargs):
        fh = real_open(file, mode, *args, **kwargs)
        if "w" in mode and _TMP.match(os.path.basename(os.fspath(file))):
            written.append(file)
            if len(written) == 5:
                return _FailingFile(fh, "write", errno.ENOSPC)
        return fh

    monkeypatch.setattr(builtins, "open", full_at_the_fifth)
    assert main(["codegen", "--onboard", "estimate_dumbbell_fig6", "-q", "-o", str(out)]) == 1
    err = capsys.readouterr().err.strip()
    assert err == f"tetherocp: failed: cannot write {out / FILES[4]}: no space left on device"
    assert _listing(out) == before  # four were complete: none of them replaced an old file


# --------------------------------------------------------------------------- real faults


def _cli(*args, setup=None, env=None):
    return subprocess.run([str(EXE), *map(str, args)], capture_output=True, text=True,
                          timeout=300, preexec_fn=setup, env={**os.environ, **(env or {})})


def test_a_file_size_limit_is_met_with_one_line_not_a_crash(tmp_path):
    out = tmp_path / "r.h5"
    # The VM back end: no kernel is compiled or copied, the run file is the one write.
    proc = _cli("simulate", "simulate_dumbbell_fig8", "--set", "run.orbits=0.01", "-q",
                "--backend", "vm", "-o", out, setup=_limited(8192))
    assert proc.returncode == 1, proc.stderr
    assert proc.stderr.strip() == f"tetherocp: failed: cannot write {out}: file too large"
    assert list(tmp_path.iterdir()) == []


@contextlib.contextmanager
def _tmpfs(folder: Path, size: str):
    """A tmpfs of ``size`` mounted on ``folder`` for the block (root only)."""
    if os.geteuid() != 0:
        pytest.skip("mounting a small file system needs root")
    folder.mkdir()
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size},mode=0755", "tmpfs",
                           str(folder)], capture_output=True, text=True)
    if proc.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {proc.stderr.strip() or proc.returncode}")
    try:
        yield folder
    finally:
        if subprocess.run(["umount", str(folder)], capture_output=True).returncode != 0:
            subprocess.run(["umount", "-l", str(folder)], capture_output=True)


def _fill(folder: Path) -> Path:
    """Fill the file system of ``folder`` to the last byte; return the filler."""
    filler = folder / "filler"
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)
    try:
        for chunk in (1 << 16, 1 << 12, 1):
            with contextlib.suppress(OSError):
                while True:
                    os.write(fd, b"\0" * chunk)
    finally:
        os.close(fd)
    return filler


def test_a_real_full_disk(tmp_path, monkeypatch, capsys):
    """Every kind of output onto a tmpfs with no space left, then a sweep that fills it."""
    from tetherocp.codegen.compiler import find_compiler
    from tetherocp.onboard.export import FILES
    from tetherocp.sweep import store
    from tetherocp.sweep.store import load_results

    with _tmpfs(tmp_path / "full", "4m") as full:
        filler = _fill(full)
        # The crash of the issue was at exit: the whole process is what must not crash.
        for argv in (["periodic", DUMBBELL, "--nodes", "20", "--no-integration", "-q", "-o",
                      full / "o.h5"],
                     ["simulate", "simulate_dumbbell_fig8", "--set", "run.orbits=0.01", "-q",
                      "--backend", "vm", "-o", full / "r.h5"]):
            proc = _cli(*argv)
            assert proc.returncode == 1, proc.stderr
            assert proc.stderr.strip() == (f"tetherocp: failed: cannot write {argv[-1]}: no "
                                           "space left on device")
        # The rest in this process: same code, quicker.
        assert main(["plot", str(ORBIT), "-q", "-o", str(full / "p.png")]) == 1
        assert main(["codegen", "--onboard", "estimate_dumbbell_fig6", "-q", "-o",
                     str(full / "c")]) == 1
        cache = full / "cache"
        monkeypatch.setenv("TETHEROCP_CACHE", str(cache))
        compiler = find_compiler() is not None
        if compiler:
            assert main(["codegen", "estimate_dumbbell_fig6", "-q"]) == 1
        lines = capsys.readouterr().err.strip().splitlines()
        assert lines[:2] == [
            f"tetherocp: failed: cannot write {full / 'p.png'}: no space left on device",
            f"tetherocp: failed: cannot write {full / 'c' / FILES[0]}: no space left on "
            "device"]
        assert len(lines) == 2 + compiler, lines
        assert not compiler or re.fullmatch(
            rf"tetherocp: failed: cannot write {re.escape(str(cache))}/\S+\.so: no space left "
            r"on device.*", lines[2]), lines
        assert sorted(p.name for p in full.iterdir()) == sorted(
            ["filler", *(["cache"] if cache.exists() else [])])
        assert not cache.exists() or not _entries(cache)

        # A sweep with room for its file and first run; then the disk fills.
        filler.unlink()
        sweep, out = _sweep_file(tmp_path), full / "s.h5"
        real_append = store.SweepStore.append

        def append_then_fill(self, records):
            real_append(self, records)
            _fill(full)

        with monkeypatch.context() as mp:
            mp.setattr(store.SweepStore, "append", append_then_fill)
            assert main(["sweep", str(sweep), "-o", str(out), "--workers", "0", "-q"]) == 1
        assert capsys.readouterr().err.strip().startswith(
            f"tetherocp: failed: cannot write {out}: no space left on device; 1 of 3 runs "
            "are kept")
        assert load_results(out).n_done == 1
        filler.unlink()
        assert main(["sweep", str(sweep), "-o", str(out), "--workers", "0", "-q",
                     "--resume"]) == 0
        done = load_results(out)
        assert done.n_done == 3 and bool(done.attrs["complete"]) and all(done.ok)
        assert sorted(p.name for p in full.iterdir() if p.is_file()) == ["s.h5"]
