"""One validator for the tables of problem, scenario and sweep files.

A table is a frozen dataclass whose fields are its keys. Each field is declared with
:func:`setting`, which holds the key's one default, what is allowed (the words an error
shows) and its check. :func:`parse_table` turns a TOML table into an instance, or raises a
:class:`ProblemError` that names the file, the table, the key, the value and what is
allowed.

Values are checked by type before the key's own check: a number must be a finite ``int``
or ``float`` (never a ``bool``; an ``int`` given for a ``float`` key is converted), a list
of numbers a list of finite numbers (converted to floats), a string a ``str``, a flag a
``bool``. A key whose default is :data:`REQUIRED` must be
given; a key whose default is ``None`` is optional and then absent.

Instances read as attributes (``settings.step_s``) and, for code written against plain
tables, as read-only mappings (``settings["step_s"]``, ``"kappa" in settings`` is true only
for a key that has a value).

Files are read with :func:`read_toml` and text with :func:`parse_toml`, which refuse, as a
:class:`ProblemError` naming the file, what is not a settings file: more than
:data:`MAX_TOML_BYTES`, text that is not UTF-8, invalid TOML, and tables or arrays nested
deeper than :data:`MAX_TOML_DEPTH` (Python's TOML parser recurses once per level, and
gives up a few hundred levels down).
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import tomllib
import types
import typing
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

__all__ = ["KEYS_HELP", "MAX_TOML_BYTES", "MAX_TOML_DEPTH", "REQUIRED", "ProblemError",
           "Table", "check_nesting", "describe", "finite_number", "one_of", "parse_table",
           "parse_toml", "read_toml", "replace_value", "setting", "unknown_key"]

#: Where every key of every table is listed, for messages about an unknown key.
KEYS_HELP = "every key: tetherocp problems --keys"

#: Largest problem, scenario or sweep file read, bytes. The shipped ones are about a
#: kilobyte; a free-form current law at 1000 nodes is some 20 kB.
MAX_TOML_BYTES = 1024 * 1024
#: Deepest nesting of tables and arrays in a settings file (the document itself is level
#: 0). The files use three: a table, an inline table in it (``{range = [0, 3]}``), a list.
MAX_TOML_DEPTH = 16


class ProblemError(ValueError):
    """A problem, scenario or sweep file is missing a key, has an unknown key or a bad value.

    Also available as :class:`tetherocp.problem.ProblemError`.
    """


def check_nesting(data: Any, source: str) -> None:
    """Refuse tables and arrays nested deeper than :data:`MAX_TOML_DEPTH`.

    Walked without recursion, so a hostile document cannot exhaust the stack here either.

    Parameters
    ----------
    data : object
        A parsed TOML document or value.
    source : str
        Where it came from (for the message).

    Raises
    ------
    ProblemError
        Naming ``source``.
    """
    stack = [(data, 0)]
    while stack:
        value, depth = stack.pop()
        if isinstance(value, dict | list):
            if depth > MAX_TOML_DEPTH:
                raise ProblemError(f"{source}: tables or arrays nested more than "
                                   f"{MAX_TOML_DEPTH} levels deep; not a settings file")
            items = value.values() if isinstance(value, dict) else value
            stack.extend((item, depth + 1) for item in items)


def parse_toml(text: str, source: str) -> dict:
    """Parse the TOML text of a problem, scenario or sweep file.

    Parameters
    ----------
    text : str
        The document.
    source : str
        Where it came from (for messages): a path, or ``PATH:problem`` for the copy an
        HDF5 file holds.

    Returns
    -------
    dict

    Raises
    ------
    ProblemError
        If the text is longer than :data:`MAX_TOML_BYTES`, is not valid TOML, or nests
        deeper than :data:`MAX_TOML_DEPTH`; the message names ``source``.
    """
    if len(text) > MAX_TOML_BYTES:
        raise ProblemError(f"{source}: {len(text)} characters; a settings file holds at most "
                           f"{MAX_TOML_BYTES} bytes")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ProblemError(f"{source}: not valid TOML ({exc})") from None
    except RecursionError:
        raise ProblemError(f"{source}: tables or arrays nested too deeply to parse (more "
                           f"than {MAX_TOML_DEPTH} levels); not a settings file") from None
    check_nesting(data, source)
    return data


def read_toml(path: str | Path, what: str = "file") -> tuple[str, dict]:
    """Read and parse a TOML settings file.

    At most :data:`MAX_TOML_BYTES` + 1 bytes are read, so a huge file, a device or a FIFO
    that never ends is refused rather than read into memory.

    Parameters
    ----------
    path : str or pathlib.Path
        The file.
    what : str
        What it is, for messages (``"problem file"``).

    Returns
    -------
    text : str
        The file's text.
    data : dict
        The parsed document.

    Raises
    ------
    ProblemError
        If the file cannot be read, is larger than :data:`MAX_TOML_BYTES`, is not UTF-8,
        or fails :func:`parse_toml`; the message names the file.
    """
    try:
        with open(path, "rb") as fh:
            raw = fh.read(MAX_TOML_BYTES + 1)
    except OSError as exc:
        raise ProblemError(f"{path}: cannot read {what} ({exc})") from None
    if len(raw) > MAX_TOML_BYTES:
        raise ProblemError(f"{path}: larger than {MAX_TOML_BYTES} bytes; not a {what}")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ProblemError(f"{path}: cannot read {what}: not UTF-8 text (byte "
                           f"0x{raw[exc.start]:02x} at offset {exc.start})") from None
    return text, parse_toml(text, str(path))


class _Required:
    def __repr__(self) -> str:
        return "REQUIRED"


#: Default of a key that must be given.
REQUIRED: Any = _Required()


def setting(default: Any, allowed: str, check: Callable[[Any], bool] | None = None):
    """Declare one key of a :class:`Table`.

    Parameters
    ----------
    default : object
        The key's only default; :data:`REQUIRED` for a key that must be given, ``None``
        for an optional key without a default.
    allowed : str
        What the key accepts, in the words an error message uses.
    check : callable, optional
        ``check(value) -> bool`` on a value that already has the field's type.

    Returns
    -------
    dataclasses.Field
        The field, its default ``default`` (None for a required key) and its metadata
        ``allowed``, ``check`` and ``required``.
    """
    meta = {"allowed": allowed, "check": check, "required": default is REQUIRED}
    return dataclasses.field(default=None if default is REQUIRED else default, metadata=meta)


def one_of(*options: Any) -> Callable[[Any], bool]:
    """A key's check that its value is one of ``options``.

    Parameters
    ----------
    *options : object
        The values allowed.

    Returns
    -------
    callable
        ``check(value) -> bool``, for :func:`setting`.
    """
    return lambda v: v in options


def finite_number(value: Any) -> bool:
    """True for a finite int or float (not a bool).

    Parameters
    ----------
    value : object
        Anything read from a file.

    Returns
    -------
    bool
        Whether ``value`` is a finite number.
    """
    return (isinstance(value, int | float) and not isinstance(value, bool)
            and math.isfinite(value))


class Table(Mapping):
    """Base of a table's frozen dataclass: attribute access and a read-only mapping view."""

    def __getitem__(self, key: str) -> Any:
        if key not in self:
            raise KeyError(key)
        return getattr(self, key)

    def __contains__(self, key: object) -> bool:
        return isinstance(key, str) and key in self.keys_declared() and getattr(self, key) is not None

    def __iter__(self) -> Iterator[str]:
        return (k for k in self.keys_declared() if getattr(self, k) is not None)

    def __len__(self) -> int:
        return sum(1 for _ in self)

    @classmethod
    def keys_declared(cls) -> tuple[str, ...]:
        """Every key the table accepts, in declaration order.

        Returns
        -------
        tuple of str
            The names of the dataclass fields.
        """
        return tuple(f.name for f in dataclasses.fields(cls))

    def frozen_items(self) -> tuple[tuple[str, Any], ...]:
        """Every declared key with its value, hashable: a cache key of the table.

        Returns
        -------
        tuple of (str, object)
            In declaration order; None for a key without a value, a list as a tuple.
        """
        return tuple((k, tuple(v) if isinstance(v, list) else v)
                     for k, v in ((k, getattr(self, k)) for k in self.keys_declared()))


def _kind(cls: type, name: str) -> type:
    """The value type of a field: ``float`` for ``float | None``, ``list`` for
    ``list[float]``."""
    hint = typing.get_type_hints(cls)[name]
    if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union:
        hint = next(a for a in typing.get_args(hint) if a is not type(None))
    return typing.get_origin(hint) or hint


def _label(table: str, name: str) -> str:
    """How a key is named in messages: ``[table] name``, or ``name`` at a file's top level."""
    return f"[{table}] {name}" if table else name


def _checked(source: str, table: str, cls: type, f: dataclasses.Field, value: Any) -> Any:
    kind = _kind(cls, f.name)
    allowed = f.metadata["allowed"]
    where = f"{source}: {_label(table, f.name)} = {value!r}"

    def wrong_type() -> ProblemError:
        return ProblemError(f"{where} has type {type(value).__name__}; expected {allowed}")

    def to_float(v):
        try:
            return float(v)
        except OverflowError:  # an integer beyond the float range
            raise ProblemError(f"{where} is out of range; expected {allowed}") from None

    if kind is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise wrong_type()
        value = to_float(value)
        if not math.isfinite(value):
            raise ProblemError(f"{where} is not allowed; expected {allowed}")
    elif kind is list:
        if not isinstance(value, list) or any(isinstance(c, bool) or not isinstance(c, int | float)
                                              for c in value):
            raise ProblemError(f"{where} is not allowed; expected {allowed}")
        value = [to_float(c) for c in value]
        if not all(math.isfinite(c) for c in value):
            raise ProblemError(f"{where} is not allowed; expected {allowed}")
    elif kind in (int, bool, str):
        if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
            raise wrong_type()
    check = f.metadata["check"]
    if check is not None and not check(value):
        # The value as converted (an integer given for a float key reads as that float).
        raise ProblemError(f"{source}: {_label(table, f.name)} = {value!r} is not allowed; "
                           f"expected {allowed}")
    return value


def _close(word: str, candidates) -> str:
    """ "; did you mean 'x'?" for the closest candidates (difflib), or ""."""
    close = difflib.get_close_matches(word, list(candidates), n=2, cutoff=0.6)
    return f"; did you mean {' or '.join(repr(c) for c in close)}?" if close else ""


def unknown_key(key: str, tables: Mapping[str, type], what: str = "setting") -> ProblemError:
    """The error for an unknown dotted key: the closest known keys, and the table's keys.

    Parameters
    ----------
    key : str
        ``"table.key"`` as given (``"run.orbit"``).
    tables : mapping of str to type
        The tables the key may name, each a :class:`Table` class.
    what : str
        What the key is, for the message ("scenario setting", "problem parameter").

    Returns
    -------
    ProblemError
        "unknown scenario setting 'run.orbit'; did you mean 'run.orbits'? (every key:
        tetherocp problems --keys; [run] has orbits, metric_orbits, …)".
    """
    table, _, _name = key.partition(".")
    keys = [f"{t}.{k}" for t, cls in tables.items() for k in cls.keys_declared()]
    if table in tables:
        listing = f"[{table}] has {', '.join(tables[table].keys_declared())}"
    else:
        listing = f"the tables are {', '.join(tables)}"
    return ProblemError(f"unknown {what} {key!r}{_close(key, keys)} ({KEYS_HELP}; {listing})")


def describe(cls: type) -> list[tuple[str, str, str, str]]:
    """Rows (key, type, default, allowed) of a table class, in declaration order.

    Parameters
    ----------
    cls : type
        A :class:`Table` dataclass.

    Returns
    -------
    list of (str, str, str, str)
        Per key: its name; its type (``"float"``, ``"int"``, ``"str"``, ``"bool"`` or
        ``"list of numbers"``); its default, as text (``"required"`` for a
        required key, ``"—"`` for an optional key without one); what it allows.
    """
    rows = []
    for f in dataclasses.fields(cls):
        kind = _kind(cls, f.name)
        if f.metadata["required"]:
            default = "required"
        elif f.default is None:
            default = "—"
        else:
            default = f.default
            if isinstance(default, bool):
                default = "true" if default else "false"
            elif isinstance(default, float):
                default = f"{default:.10g}"
            else:
                default = repr(default) if isinstance(default, str) else str(default)
        rows.append((f.name, {list: "list of numbers"}.get(kind, kind.__name__), default,
                     f.metadata["allowed"]))
    return rows


def parse_table(cls: type, raw: Any, source: str, table: str, missing_ok: bool = True):
    """Validate one TOML table into an instance of ``cls``.

    Parameters
    ----------
    cls : type
        A frozen dataclass deriving from :class:`Table`, its fields made with
        :func:`setting`.
    raw : object
        The table as read (a dict), or None when the file has no such table.
    source : str
        The file, for messages.
    table : str
        The table's name, for messages; ``""`` for the keys at a file's top level.
    missing_ok : bool
        Whether a file without the table is allowed (its keys then take their defaults).

    Returns
    -------
    Table
        An instance of ``cls``: every given key checked (an int given for a float key
        converted), the others at their defaults.

    Raises
    ------
    ProblemError
        On a table that is not a table, an unknown key, a missing required key or a value
        that is not allowed.
    """
    if raw is None:
        if not missing_ok:
            raise ProblemError(f"{source}: missing table [{table}]")
        raw = {}
    if not isinstance(raw, dict):
        raise ProblemError(f"{source}: {table} = {raw!r} must be a table [{table}]")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key in raw:
        if key not in fields:
            what = f"[{table}] {key}" if table else repr(key)
            raise ProblemError(f"{source}: unknown key {what}{_close(key, fields)}; allowed "
                               f"keys: {', '.join(fields)}")
    values = {}
    for name, f in fields.items():
        if name in raw:
            values[name] = _checked(source, table, cls, f, raw[name])
        elif f.metadata["required"]:
            what = f"[{table}] {name}" if table else repr(name)
            raise ProblemError(f"{source}: missing key {what} ({f.metadata['allowed']})")
    return cls(**values)


def replace_value(settings, key: str, value: Any, source: str, table: str):
    """A copy of a table instance with one key changed, checked like a file's value.

    Parameters
    ----------
    settings : Table
        The table instance.
    key : str
        The key to change.
    value : object
        Its new value.
    source : str
        Where the table came from, for messages.
    table : str
        The table's name, for messages.

    Returns
    -------
    Table
        A copy of ``settings`` with ``key`` set to the checked (and converted) value.

    Raises
    ------
    ProblemError
        For an unknown key or a value that is not allowed.
    """
    fields = {f.name: f for f in dataclasses.fields(settings)}
    if key not in fields:
        raise ProblemError(f"unknown setting [{table}] {key}{_close(key, fields)}; allowed "
                           f"keys: {', '.join(fields)}")
    checked = _checked(source, table, type(settings), fields[key], value)
    return dataclasses.replace(settings, **{key: checked})
