"""Shared test paths and the test run's own kernel cache.

Test files import the paths (``from tests.conftest import PROBLEMS``) rather than each
computing them from ``__file__``.
"""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PROBLEMS = ROOT / "problems"
SOLUTIONS = ROOT / "solutions"
README = ROOT / "README.md"


@pytest.fixture(scope="session", autouse=True)
def kernel_cache(tmp_path_factory):
    """Point ``$TETHEROCP_CACHE`` at a fresh folder for the whole test run.

    Tests compile kernels (``--backend auto`` picks C when a compiler is found); they must
    never write into, or be skewed by, the user's real cache. Subprocesses the tests start
    inherit the variable. Tests that check the cache itself set their own folder on top.
    """
    path = tmp_path_factory.mktemp("kernel_cache")
    path.chmod(0o700)  # cache_dir() refuses a folder that others can write
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("TETHEROCP_CACHE", str(path))
        yield path
