"""HDF5 files: self-describing, written atomically, no pickle.

Every file carries root attributes ``schema`` (the file kind and version, e.g.
``"tetherocp.orbit/1"``), ``tetherocp_version``, ``casadi_version``, ``numpy_version``,
``created`` (UTC, ISO 8601) and ``problem`` (the problem TOML text). Writers go to a
temporary file beside the target and rename it into place only once the file is complete,
so a failed or interrupted run never leaves a half-written file.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import casadi as ca
import h5py
import numpy as np

from tetherocp import __version__


class FileFormatError(ValueError):
    """An HDF5 file is unreadable, of another kind, or of an unsupported schema."""


def ipopt_version() -> str:
    """Version of the IPOPT bundled with CasADi, or ``"unknown"``."""
    try:
        x = ca.MX.sym("x")
        solver = ca.nlpsol("probe", "ipopt", {"x": x, "f": x**2}, {"print_time": False,
                                                                    "ipopt.print_level": 0})
        return str(solver.stats().get("version", "unknown"))
    except Exception:  # noqa: BLE001 - a version string is best effort only
        return "unknown"


@contextlib.contextmanager
def atomic_h5(path: str | Path, schema: str, problem_text: str = "") -> Iterator[h5py.File]:
    """Open a new HDF5 file for writing that appears at ``path`` only when complete.

    Parameters
    ----------
    path : str or pathlib.Path
        Final location; its folder is created if needed.
    schema : str
        Kind and version of the file, e.g. ``"tetherocp.orbit/1"``.
    problem_text : str
        The problem TOML the contents were computed from.

    Yields
    ------
    h5py.File
        The file, with the standard root attributes already set.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        with h5py.File(tmp, "w") as f:
            f.attrs["schema"] = schema
            f.attrs["tetherocp_version"] = __version__
            f.attrs["casadi_version"] = ca.__version__
            f.attrs["numpy_version"] = np.__version__
            f.attrs["created"] = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
            f.attrs["problem"] = problem_text
            yield f
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def open_h5(path: str | Path, schema_prefix: str | None = None) -> h5py.File:
    """Open a tetherocp HDF5 file for reading, checking its schema.

    Raises
    ------
    FileFormatError
        If the file is missing, not HDF5, not a tetherocp file, or of another kind.
    """
    path = Path(path)
    try:
        f = h5py.File(path, "r")
    except (OSError, ValueError) as exc:
        raise FileFormatError(f"{path}: cannot open as HDF5 ({exc})") from None
    schema = f.attrs.get("schema")
    if not isinstance(schema, str) or not schema.startswith("tetherocp."):
        f.close()
        raise FileFormatError(f"{path}: not a tetherocp file (no 'schema' attribute)")
    if schema_prefix and not schema.startswith(schema_prefix):
        f.close()
        raise FileFormatError(f"{path}: is a {schema!r} file; expected {schema_prefix}*")
    return f


def file_schema(path: str | Path) -> str:
    """The ``schema`` attribute of a tetherocp file."""
    with open_h5(path) as f:
        return str(f.attrs["schema"])
