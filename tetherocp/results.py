"""Result files of every kind, read by their ``schema``: one :func:`load_any` for all.

Every HDF5 file the toolkit writes names its kind and version in its root ``schema``
attribute (``"tetherocp.orbit/1"``, see :mod:`tetherocp.io`). :func:`identify` reads that
attribute, and :func:`load_any` reads the file with the reader of its kind, so whatever
takes "a result file" (``tetherocp show``, ``tetherocp plot``, a script) needs no ladder
on the schema of its own. The kinds (:data:`KINDS`) and what they are read as:

- ``"orbit"`` (``tetherocp.orbit``): a :class:`~tetherocp.periodic.PeriodicOrbit`
  (:func:`tetherocp.periodic.load`);
- ``"optimum"`` (``tetherocp.orbit`` with an ``/optimum`` group, written by
  ``tetherocp optimize``): an :class:`~tetherocp.periodic.optimal.OptimalOrbit`
  (:func:`~tetherocp.periodic.optimal.load_optimum`);
- ``"branch"`` (``tetherocp.branch``): a continuation
  :class:`~tetherocp.periodic.continuation.Branch`
  (:func:`~tetherocp.periodic.continuation.load_branch`);
- ``"run"`` (``tetherocp.run``): a :class:`~tetherocp.simulation.runfile.RunFile`
  (:func:`~tetherocp.simulation.runfile.load_run`);
- ``"sweep"`` (``tetherocp.sweep``): :class:`~tetherocp.sweep.SweepResults`
  (:func:`~tetherocp.sweep.load_results`);
- ``"consistency"`` (``tetherocp.consistency``): a dict of the filter-consistency study's
  attributes and datasets (:func:`~tetherocp.sweep.consistency.load_consistency`).

Each reader checks its file before anything is used, as it does when called directly.
The readers are imported when a file of their kind is read, so importing this module
does not load the layers below it.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from tetherocp.data import resolve
from tetherocp.io import FileFormatError, open_h5

__all__ = ["KINDS", "identify", "load_any"]


def _orbit(path: Path) -> Any:
    from tetherocp.periodic.orbit import load

    return load(path)


def _optimum(path: Path) -> Any:
    from tetherocp.periodic.optimal import load_optimum

    return load_optimum(path)


def _branch(path: Path) -> Any:
    from tetherocp.periodic.continuation import load_branch

    return load_branch(path)


def _run(path: Path) -> Any:
    from tetherocp.simulation.runfile import load_run

    return load_run(path)


def _sweep(path: Path) -> Any:
    from tetherocp.sweep.store import load_results

    return load_results(path)


def _consistency(path: Path) -> Any:
    from tetherocp.sweep.consistency import load_consistency

    return load_consistency(path)


# The reader of each kind; an orbit file is an "optimum" when it holds an /optimum group.
_READERS: dict[str, Callable[[Path], Any]] = {
    "orbit": _orbit,
    "optimum": _optimum,
    "branch": _branch,
    "run": _run,
    "sweep": _sweep,
    "consistency": _consistency,
}

#: The kinds of result file :func:`load_any` reads.
KINDS = tuple(_READERS)


def identify(path: str | Path) -> tuple[str, str]:
    """The kind of a result file and its schema, read from the file.

    Parameters
    ----------
    path : str or pathlib.Path
        A tetherocp HDF5 file, or the name of a shipped reference orbit
        (``"flexible_n8_fig9"``); a path that exists wins.

    Returns
    -------
    kind : str
        One of :data:`KINDS`.
    schema : str
        The file's ``schema`` attribute (``"tetherocp.orbit/1"``).

    Raises
    ------
    FileFormatError
        If the file is not a tetherocp file, or of a kind no reader knows.
    """
    path = resolve(path, "orbit")
    with open_h5(path) as f:
        schema = str(f.attrs["schema"])
        kind = schema.partition("/")[0].removeprefix("tetherocp.")
        if kind == "orbit" and "optimum" in f:
            kind = "optimum"
    if kind not in _READERS:
        raise FileFormatError(f"{path}: no reader for schema {schema!r}")
    return kind, schema


def load_any(path: str | Path) -> Any:
    """Read a result file of any kind with the reader its ``schema`` names.

    Parameters
    ----------
    path : str or pathlib.Path
        A tetherocp HDF5 file (an orbit, optimum, branch, run, sweep or consistency
        file), or the name of a shipped reference orbit.

    Returns
    -------
    object
        What the kind's reader returns (the list in :mod:`tetherocp.results`): a
        ``PeriodicOrbit``, ``OptimalOrbit``, ``Branch``, ``RunFile``, ``SweepResults`` or,
        for a consistency file, a dict.

    Raises
    ------
    FileFormatError
        If the file is not a tetherocp file, of an unknown kind, or fails its reader's
        checks.
    """
    kind, _ = identify(path)
    return _READERS[kind](resolve(path, "orbit"))
