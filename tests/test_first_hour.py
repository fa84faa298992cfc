"""The first hour, from a terminal: the quick start never goes quiet for long.

The commands a new user types first run in a pseudo-terminal, from an empty folder, with a
kernel cache of their own that starts empty (every kernel is built), on tiny settings.
Every piece of output is timed; no command may stay silent for more than
:data:`SILENCE_S` seconds, from its start to its exit. One build is made to take longer
than that (the compiler is wrapped in a pause), so the test sees a build report its
progress rather than happening to be quick.
"""

from __future__ import annotations

import fcntl
import os
import select
import shutil
import struct
import subprocess
import sys
import termios
import time
from pathlib import Path

import pytest

#: The longest a command may say nothing, s: about when a person starts to wonder.
SILENCE_S = 5.0

EXE = Path(sys.executable).with_name("tetherocp")

QUICK_START = [
    ["problems"],
    ["periodic", "dumbbell_i45_eps1.5", "--nodes", "40", "-o", "orbit.h5"],
    ["show", "orbit.h5"],
    ["plot", "orbit.h5", "-o", "orbit.png"],
    ["estimate", "estimate_dumbbell_fig6", "--set", "run.orbits=0.05", "-o", "run.h5"],
    ["show", "run.h5"],
    ["plot", "run.h5", "-o", "run.png"],
    ["optimize", "optimize_dumbbell_drag", "--nodes", "40", "-o", "opt.h5"],
    ["continue", "dumbbell_i45_eps1.5", "--param", "current.mean_eps", "--to", "1.4",
     "--steps", "2", "--nodes", "40", "-o", "branch.h5"],
    ["demo", "simulate_dumbbell_fig8", "--orbits", "0.02", "--out", "out"],
]

#: The command whose builds are slowed down past SILENCE_S.
SLOW_BUILDS = "estimate"


def _in_terminal(argv, cwd: Path, env: dict, timeout: float = 300.0):
    """Run ``argv`` on a pseudo-terminal; return (status, output, longest silence in s)."""
    master, slave = os.openpty()
    # 40 rows x 200 columns: the progress lines are not cut short
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 200, 0, 0))
    start = time.monotonic()
    proc = subprocess.Popen(argv, stdin=slave, stdout=slave, stderr=slave, cwd=cwd, env=env,
                            close_fds=True)
    os.close(slave)
    stamps, output = [0.0], []
    try:
        while True:
            if time.monotonic() - start > timeout:
                proc.kill()
                pytest.fail(f"{argv}: still running after {timeout} s")
            ready, _, _ = select.select([master], [], [], 0.1)
            if not ready:
                continue
            try:
                data = os.read(master, 65536)
            except OSError:  # EIO: the terminal's other side is closed, the command is done
                data = b""
            if not data:
                break
            stamps.append(time.monotonic() - start)
            output.append(data)
        status = proc.wait(timeout=60)
    finally:
        os.close(master)
    stamps.append(time.monotonic() - start)
    silence = max(b - a for a, b in zip(stamps, stamps[1:], strict=False))
    return status, b"".join(output).decode("utf-8", "replace"), silence


@pytest.mark.slow
def test_the_quick_start_never_goes_quiet(tmp_path):
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("needs a C compiler (the quick start builds kernels)")
    work = tmp_path / "new user"
    work.mkdir()
    slow_cc = tmp_path / "slow-cc"
    slow_cc.write_text(f'#!/bin/sh\ncase " $* " in *" -shared "*) sleep {SILENCE_S + 1};; esac\n'
                       f'exec {cc} "$@"\n')
    slow_cc.chmod(0o755)
    env = {**os.environ, "TETHEROCP_CACHE": str(tmp_path / "cold cache"), "TERM": "xterm",
           "COLUMNS": "200"}
    env.pop("CC", None)
    report = []
    for args in QUICK_START:
        run_env = {**env, "CC": str(slow_cc)} if args[0] == SLOW_BUILDS else env
        status, text, silence = _in_terminal([str(EXE), *args], work, run_env)
        assert status == 0, f"tetherocp {' '.join(args)} exited {status}:\n{text}"
        report.append((silence, " ".join(args)))
        if args[0] == SLOW_BUILDS:
            assert "compiling" in text and "first run only" in text, text
    worst = max(report)
    assert worst[0] <= SILENCE_S, f"'tetherocp {worst[1]}' was silent for {worst[0]:.1f} s " \
                                  f"(every command: {report})"
