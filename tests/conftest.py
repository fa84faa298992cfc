"""Shared test paths and the test run's own kernel cache.

Test files import the paths (``from tests.conftest import PROBLEMS``) rather than each
computing them from ``__file__``.
"""

from __future__ import annotations

import importlib
import pkgutil
from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def worker_id(request) -> str:
    """``"gw0"``, ``"gw1"``, ... in a worker of ``pytest -n``, ``"master"`` otherwise.

    pytest-xdist provides this fixture itself; this one stands in when the suite runs
    without it (``pytest -p no:xdist``, or a copy without the test extras).
    """
    return getattr(request.config, "workerinput", {}).get("workerid", "master")

ROOT = Path(__file__).resolve().parent.parent
PROBLEMS = ROOT / "problems"
SOLUTIONS = ROOT / "solutions"
README = ROOT / "README.md"
CHANGELOG = ROOT / "CHANGELOG.md"
DOCS = ROOT / "docs"


def package_modules() -> list:
    """Every module of the package, imported, in name order (the root first)."""
    import tetherocp

    names = ["tetherocp"] + [m.name for m in pkgutil.walk_packages(tetherocp.__path__, "tetherocp.")]
    return [importlib.import_module(n) for n in sorted(names)]


@pytest.fixture(scope="session", autouse=True)
def kernel_cache(tmp_path_factory, worker_id):
    """Point ``$TETHEROCP_CACHE`` at a fresh folder for the whole test run.

    Tests compile kernels (``--backend auto`` picks C when a compiler is found); they must
    never write into, or be skewed by, the user's real cache. Subprocesses the tests start
    inherit the variable. Tests that check the cache itself set their own folder on top.
    The worker processes of one ``pytest -n`` run share the folder (their base temporary
    folders sit side by side in the run's own), so a kernel is compiled once per run: the
    cache serialises builds of one entry with a file lock and promotes finished files
    atomically.
    """
    if worker_id == "master":
        path = tmp_path_factory.mktemp("kernel_cache")
    else:
        path = tmp_path_factory.getbasetemp().parent / "kernel_cache"
        path.mkdir(mode=0o700, exist_ok=True)
    path.chmod(0o700)  # cache_dir() refuses a folder that others can write
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("TETHEROCP_CACHE", str(path))
        yield path


@pytest.fixture
def cache(tmp_path, monkeypatch):
    """A kernel cache of the test's own (``$TETHEROCP_CACHE`` at a folder not yet created),
    for tests that look at what a build writes or read the cache's own checks."""
    directory = tmp_path / "cache"
    monkeypatch.setenv("TETHEROCP_CACHE", str(directory))
    return directory


@pytest.fixture(scope="module")
def dumbbell_problem():
    """The paper's Fig. 4 problem (45 deg, eps = 1.5), as loaded from its shipped file."""
    from tetherocp.problem import load_problem

    return load_problem(PROBLEMS / "dumbbell_i45_eps1.5.toml")


@pytest.fixture(scope="module")
def dumbbell_model():
    """A dumbbell model of the paper's tether (L = 10 km, 200 kg + 10 kg, R = 6870 km,
    i = 25 deg), built directly from its parameters."""
    from tetherocp.models import TetherParameters, build_model

    return build_model(TetherParameters(10_000.0, 200.0, 10.0, 6.87e6, 25.0), "dumbbell")
