"""The files that ship with tetherocp: problems, scenarios, sweeps and reference orbits.

``problems/`` (TOML problem, scenario and sweep files) and ``solutions/`` (HDF5 reference
orbits) sit at the top of a checkout and are installed as the package data
``tetherocp.problems`` and ``tetherocp.solutions``, read through :mod:`importlib.resources`.
Wherever the package is installed, a shipped file can be named without a path::

    resolve("flexible_n8_fig9")            # .../problems/flexible_n8_fig9.toml
    resolve("flexible_n8_fig9", "orbit")   # .../solutions/flexible_n8_fig9.h5

A path that exists always wins over a shipped name, so a local file of the same name is
never shadowed. Both folders are installed side by side, like in the checkout, so the
relative references inside scenario files (``problem = "flexible_n8_case4.toml"``,
``reference = "../solutions/flexible_n8_case4.h5"``) resolve from the installed copy too.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

__all__ = ["ShippedFile", "problems_dir", "resolve", "resolve_reference", "shipped",
           "shipped_files", "solutions_dir", "toml_kind", "wrong_kind"]

# What each kind of name looks for: the shipped folder and the file suffix.
_KINDS = {"toml": ("problems", ".toml"), "orbit": ("solutions", ".h5")}


def _folder(package: str) -> Path:
    # Both folders are regular packages (an __init__.py each: the editable install's
    # finder maps only those to the checkout) installed as plain directories, so the
    # resource is a real path; the relative references between shipped files need one.
    try:
        root = resources.files(f"tetherocp.{package}")
    except ModuleNotFoundError:
        # Sources used without installing them (PYTHONPATH pointing at a checkout), or an
        # editable install made before the data was mapped: the checkout's own folder.
        checkout = Path(__file__).resolve().parent.parent / package
        if (checkout / "__init__.py").is_file():
            return checkout
        raise
    path = Path(str(root))
    if not path.is_dir():
        raise FileNotFoundError(f"tetherocp.{package}: the shipped data is not a folder on disk "
                                f"({root}); install the package unpacked")
    return path


def problems_dir() -> Path:
    """The folder of the shipped problem, scenario and sweep files.

    Returns
    -------
    pathlib.Path
        ``problems/`` of the checkout, or ``tetherocp/problems`` of an installed copy.
    """
    return _folder("problems")


def solutions_dir() -> Path:
    """The folder of the shipped HDF5 reference orbits.

    Returns
    -------
    pathlib.Path
        ``solutions/`` of the checkout, or ``tetherocp/solutions`` of an installed copy.
    """
    return _folder("solutions")


def _kind_folder(kind: str) -> tuple[Path, str]:
    try:
        package, suffix = _KINDS[kind]
    except KeyError:
        raise ValueError(f"kind = {kind!r}; expected one of {', '.join(_KINDS)}") from None
    return _folder(package), suffix


def shipped(name: str | Path, kind: str = "toml") -> Path | None:
    """The shipped file called ``name``, or None.

    Parameters
    ----------
    name : str or pathlib.Path
        A bare file name, with or without its suffix (``"flexible_n8_fig9"``,
        ``"flexible_n8_fig9.toml"``). A name with a folder part is never a shipped name.
    kind : {"toml", "orbit"}
        ``"toml"`` looks in the shipped problems (problem, scenario and sweep files),
        ``"orbit"`` in the shipped solutions (HDF5 reference orbits).

    Returns
    -------
    pathlib.Path or None
        The shipped file's path, or None if nothing of that name ships.
    """
    text = str(name)
    if not text or Path(text).name != text or text in (".", ".."):
        return None
    folder, suffix = _kind_folder(kind)
    for candidate in (text, text + suffix):
        path = folder / candidate
        if path.suffix == suffix and path.is_file():
            return path
    return None


def resolve(name: str | Path, kind: str = "toml") -> Path:
    """A path for ``name``: the path itself if it exists, else the shipped file of that name.

    Parameters
    ----------
    name : str or pathlib.Path
        A file path, or the name of a shipped file (see :func:`shipped`).
    kind : {"toml", "orbit"}
        Which shipped folder a bare name is looked up in.

    Returns
    -------
    pathlib.Path
        ``name`` unchanged when it exists or when no shipped file has that name (so the
        caller's error message names what the user wrote), otherwise the shipped file.
    """
    path = Path(name)
    if path.exists():
        return path
    found = shipped(name, kind)
    return found if found is not None else path


def resolve_reference(base: str | Path, reference: str | Path, kind: str = "toml") -> Path:
    """Resolve a file named inside another file (a scenario's problem or reference orbit,
    a sweep's scenario or problem).

    Parameters
    ----------
    base : str or pathlib.Path
        The file that holds the reference (e.g. a scenario TOML).
    reference : str or pathlib.Path
        The path written in it, relative to ``base``'s folder (or absolute), or the name of
        a shipped file (``"estimate_dumbbell_fig6"``, ``"flexible_n8_fig9"``).
    kind : {"toml", "orbit"}
        Which shipped folder a bare name is looked up in.

    Returns
    -------
    pathlib.Path
        ``base``'s folder joined with ``reference`` if that exists; otherwise, if the same
        relative path exists from the shipped problems folder (where the shipped scenarios
        live, e.g. ``"flexible_n8_fig9.toml"`` or ``"../solutions/flexible_n8_fig9.h5"``),
        that shipped file; otherwise the shipped file of that name (:func:`shipped`);
        otherwise the joined path unchanged (for the caller's message).
    """
    joined = Path(base).parent / reference
    if joined.exists() or Path(reference).is_absolute():
        return joined
    candidate = problems_dir() / reference
    if candidate.is_file():
        return candidate
    found = shipped(reference, kind)
    return found if found is not None else joined


@dataclass(frozen=True)
class ShippedFile:
    """One file that ships with the package.

    Attributes
    ----------
    kind : str
        ``"problem"``, ``"scenario"``, ``"sweep"`` or ``"orbit"``.
    name : str
        The name it resolves by (the file name without its suffix).
    path : pathlib.Path
        Where it is.
    description : str
        Its ``description`` line (for an orbit: that of the problem stored in it).
    """

    kind: str
    name: str
    path: Path
    description: str


def toml_kind(data: dict) -> str:
    """What kind of file a parsed TOML document is, by the keys that only it has.

    Parameters
    ----------
    data : dict
        The document as read by :mod:`tomllib`.

    Returns
    -------
    str
        ``"sweep"`` (it has ``[axes]`` or ``kind``), ``"problem"`` (a ``[tether]`` table),
        ``"scenario"`` (it names a ``problem``), or ``"unknown"``.
    """
    if "axes" in data or "kind" in data:
        return "sweep"
    if "tether" in data:
        return "problem"
    return "scenario" if "problem" in data else "unknown"


#: What each kind of file is for, for messages about a file of the wrong kind.
_KIND_USE = {
    "problem": "a problem file (a tether, its orbit and current law) is solved by "
               "'tetherocp periodic', 'continue' or 'optimize'",
    "scenario": "a scenario file (a run of a problem: truth, sensors, filter, control) runs "
                "with 'tetherocp estimate' or 'simulate'",
    "sweep": "a sweep file runs with 'tetherocp sweep'",
}


def wrong_kind(source: str, data: dict, expected: str) -> str | None:
    """The message for a file of another kind than ``expected``, or None when it fits.

    Parameters
    ----------
    source : str
        The file, for the message.
    data : dict
        Its parsed TOML.
    expected : {"problem", "scenario", "sweep"}
        The kind the caller reads.

    Returns
    -------
    str or None
        "FILE: this is a scenario file, not a problem file; …" with what the file is for.
    """
    found = toml_kind(data)
    if found in (expected, "unknown"):
        return None
    return (f"{source}: this is a {found} file, not a {expected} file; "
            f"{_KIND_USE[found]} (see 'tetherocp problems')")


def _orbit_description(path: Path) -> str:
    import h5py

    try:
        with h5py.File(path, "r") as f:
            text = f.attrs.get("problem", "")
        text = text.decode() if isinstance(text, bytes) else str(text)
        return str(tomllib.loads(text).get("description", ""))
    except (OSError, tomllib.TOMLDecodeError, RecursionError):
        return ""


def shipped_files() -> list[ShippedFile]:
    """Every shipped problem, scenario, sweep and orbit file, sorted by kind and name.

    Returns
    -------
    list of ShippedFile
        Problems, scenarios and sweeps from the shipped problems folder, then the HDF5
        reference orbits from the shipped solutions folder.
    """
    order = {"problem": 0, "scenario": 1, "sweep": 2, "unknown": 3}
    files = []
    for path in sorted(problems_dir().glob("*.toml")):
        try:
            data = tomllib.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError, RecursionError):
            data = {}
        files.append(ShippedFile(toml_kind(data), path.stem, path,
                                 str(data.get("description", ""))))
    files.sort(key=lambda f: (order[f.kind], f.name))
    for path in sorted(solutions_dir().glob("*.h5")):
        files.append(ShippedFile("orbit", path.stem, path, _orbit_description(path)))
    return files
