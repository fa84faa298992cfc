"""The built wheel works outside the checkout: shipped data, shipped names, the console script.

Builds the wheel from a copy of the sources, installs it with ``--no-deps`` into a fresh
virtual environment that borrows this environment's site-packages for the dependencies
(so no download is needed), and runs cheap commands from an empty temporary directory.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

from tests.conftest import ROOT


def _run(argv, cwd, env, timeout=600):
    done = subprocess.run([str(a) for a in argv], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=timeout)
    assert done.returncode == 0, f"{argv} failed ({done.returncode}):\n{done.stdout}\n{done.stderr}"
    return done.stdout


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """A fresh venv with the wheel installed: (bin folder, environment, working dir)."""
    tmp = tmp_path_factory.mktemp("install")
    # Build from a copy so the build leaves nothing (build/, egg-info) in the checkout.
    src = tmp / "src"
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.so")
    for name in ("tetherocp", "problems", "solutions"):
        shutil.copytree(ROOT / name, src / name, ignore=ignore)
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, src / name)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", tmp / "dist", src], tmp, env)
    wheel = next((tmp / "dist").glob("tetherocp-*.whl"))

    venv = tmp / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", venv], tmp, env)
    bindir = venv / "bin"
    python = bindir / "python"
    # The dependencies come from this environment: its site-packages is appended to the new
    # venv's path by a .pth line. Only the directory is added, so the editable install's
    # own .pth hook there does not run and the checkout stays invisible.
    site = Path(_run([python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                     tmp, env).strip())
    (site / "zz_dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    _run([sys.executable, "-m", "pip", "--python", python, "install", "--no-deps", "--no-index", "-q",
          wheel], tmp, env)
    work = tmp / "work"
    work.mkdir()
    env["PATH"] = f"{bindir}{os.pathsep}{env.get('PATH', '')}"
    return bindir, env, work, site


@pytest.mark.slow
def test_installed_copy_is_imported(installed):
    bindir, env, work, site = installed
    where = _run([bindir / "python", "-c",
                  "import tetherocp, tetherocp.data as d; print(tetherocp.__file__); "
                  "print(d.problems_dir()); print(d.solutions_dir())"], work, env).split()
    assert all(Path(p).is_relative_to(site) for p in where), where
    assert not any(Path(p).is_relative_to(ROOT) for p in where), where


@pytest.mark.slow
def test_shipped_names_run_from_anywhere(installed):
    bindir, env, work, site = installed
    listing = _run([bindir / "tetherocp", "problems"], work, env)
    for name in ("flexible_n8_fig9", "demo_fig9_filtered", "sweep_fig6_sigma"):
        assert name in listing
    assert str(site) in listing

    out = _run([bindir / "tetherocp", "periodic", "dumbbell_i45_eps1.5", "--nodes", "40",
                "--no-integration", "-o", "x.h5"], work, env)
    assert "Solve_Succeeded" in out and (work / "x.h5").is_file()
    assert "periodic orbit" in _run([bindir / "tetherocp", "show", "flexible_n8_fig9"], work, env)

    # A shipped scenario names its problem and its reference orbit by relative paths; both
    # must resolve inside the installed copy.
    out = _run([bindir / "tetherocp", "estimate", "estimate_dumbbell_fig6", "--set", "run.orbits=0.1",
                "--set", "run.metric_orbits=0.1", "--backend", "vm", "-q", "-o", "run.h5"], work, env)
    assert (work / "run.h5").is_file(), out
