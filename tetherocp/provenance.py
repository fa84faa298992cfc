"""Where a result came from: package, CasADi and NumPy versions, and the git revision.

Every HDF5 file the package writes carries these (see :mod:`tetherocp.io`), so a stored
result can be traced to the code that made it.
"""

from __future__ import annotations

import functools
import subprocess
from pathlib import Path

import casadi as ca
import numpy as np

#: The package version (as in pyproject.toml); kept here, at the bottom of the package, so
#: that every file writer can record it without importing the package's upper layers.
__version__ = "0.1.0"

#: The checkout the package runs from, if it runs from one (not from an installed wheel).
_CHECKOUT = Path(__file__).resolve().parent.parent


@functools.cache
def git_revision() -> str:
    """The git commit of the running code (with ``+dirty`` for local changes), or ``""``.

    Empty when the package is installed outside a checkout or git is not available.
    """
    if not (_CHECKOUT / ".git").exists() or not (_CHECKOUT / "pyproject.toml").exists():
        return ""
    try:
        rev = subprocess.run(["git", "-C", str(_CHECKOUT), "rev-parse", "HEAD"],
                             capture_output=True, text=True, timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(_CHECKOUT), "status", "--porcelain",
                                "--untracked-files=no", "--", "tetherocp"],
                               capture_output=True, text=True, timeout=5, check=True).stdout
    except (OSError, subprocess.SubprocessError):
        return ""
    return rev + ("+dirty" if dirty.strip() else "")


def versions() -> dict[str, str]:
    """``tetherocp_version``, ``git_revision``, ``casadi_version`` and ``numpy_version``.

    Returns
    -------
    dict of str to str
        The four versions, as the root attributes of every file written.
    """
    return {
        "tetherocp_version": __version__,
        "git_revision": git_revision(),
        "casadi_version": ca.__version__,
        "numpy_version": np.__version__,
    }
