"""Sweep files: parse, validate and expand them into runs (see :mod:`tetherocp.sweep`)."""

from __future__ import annotations

import hashlib
import itertools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tetherocp.data import resolve, resolve_reference, wrong_kind
from tetherocp.problem import PROBLEM_TABLES, Problem, ProblemError, load_problem
from tetherocp.settings import Table, parse_table, parse_toml, read_toml, setting

#: Tables of a scenario file.
SCENARIO_TABLES = ("run", "truth", "sensors", "filter", "control")

#: Default threshold of the ``stable`` column, as a fraction of the tether length: a finished
#: run is stable when the truth's tip stays within this distance of the reference orbit's
#: tip over the final orbit. Half a length is about 30 deg of libration off the reference
#: cycle: far above the filtered controller's tracking error (about 0.2 L over the final
#: orbit of the 30-orbit Fig. 8 run) and far below a tether that has left the cycle (a
#: tumbling tether's tip comes up to 2 L from the reference's).
STABLE_FRACTION_OF_LENGTH = 0.5

#: Most runs (or chart points) of one sweep, and most values of one axis. Counted from the
#: axis specs before anything is expanded, so a tiny step or a huge grid is refused without
#: building it.
MAX_RUNS = 1_000_000
#: Integers an axis or seed may hold: they are stored as int64.
_INT64 = (-(2**63), 2**63 - 1)

@dataclass(frozen=True)
class SweepFileSettings(Table):
    """The keys at a sweep file's top level (the tables ``[axes]`` and ``[overrides]`` are
    read on their own).

    Attributes
    ----------
    name : str or None
        The sweep's name (default: the file stem).
    description : str
        A line about the sweep.
    scenario : str or None
        The base scenario file (``kind = "runs"``), relative to the sweep file, or a shipped
        name.
    problem : str or None
        The base problem file (``kind = "stability"``), likewise.
    kind : {"runs", "stability"}
        Scenario runs, or a chart of periodic orbits and their stability.
    combine : {"grid", "zip"}
        Every combination of the axes' values, or their i-th values together.
    seed : int
        The sweep seed.
    seed_runs : bool
        Derive every run's ``run.seed`` from the sweep seed.
    traces : bool
        Store every run's full trace (every orbit of a chart).
    stable_threshold_m : float or None
        Tip deviation below which a finished run counts as stable, m (default: a fraction of
        the tether length).
    nodes : int
        Polynomial degree N of a chart's collocation.
    backend : {"auto", "c", "vm"}
        Where the runs' per-step kernels run.
    """

    name: str | None = setting(None, "a string")
    description: str = setting("", "a string")
    scenario: str | None = setting(None, "a scenario file, relative to the sweep file")
    problem: str | None = setting(None, "a problem file, relative to the sweep file")
    kind: str = setting("runs", "'runs' or 'stability'", lambda v: v in ("runs", "stability"))
    combine: str = setting("grid", "'grid' (every combination) or 'zip' (the i-th values "
                           "together)", lambda v: v in ("grid", "zip"))
    seed: int = setting(0, f"an integer from 0 to {_INT64[1]}", lambda v: 0 <= v <= _INT64[1])
    seed_runs: bool = setting(True, "true or false")
    traces: bool = setting(False, "true or false")
    # Default: STABLE_FRACTION_OF_LENGTH times the tether length (it needs the problem).
    stable_threshold_m: float | None = setting(None, "a distance > 0 m", lambda v: v > 0)
    nodes: int = setting(80, "an integer from 10 to 400 (the collocation degree N)",
                         lambda v: 10 <= v <= 400)
    backend: str = setting("auto", "'vm', 'c' or 'auto'", lambda v: v in ("vm", "c", "auto"))


_TABLES_READ_APART = ("axes", "overrides")


@dataclass(frozen=True)
class Axis:
    """One swept key.

    Attributes
    ----------
    key : str
        Dotted key, ``"table.name"`` (scenario or problem table).
    values : tuple
        Its values, in order (Python ``int``, ``float``, ``bool`` or ``str``).
    target : str
        ``"scenario"`` or ``"problem"``: what the key changes.
    """

    key: str
    values: tuple
    target: str

    @property
    def kind(self) -> str:
        """Storage kind of the values: ``"int"``, ``"float"``, ``"bool"`` or ``"str"``."""
        return _value_kind(self.values)


@dataclass(frozen=True)
class Sweep:
    """A validated sweep.

    Attributes
    ----------
    name : str
        The sweep's name (file stem by default).
    kind : str
        ``"runs"`` (scenarios) or ``"stability"`` (periodic-orbit chart).
    source : pathlib.Path
        The sweep file.
    text : str
        Its TOML text.
    base_path : pathlib.Path
        Absolute path of the base scenario (``runs``) or problem (``stability``).
    base_text : str
        The base file's text.
    problem_text : str
        The base problem's TOML text.
    scenario_text : str
        The base scenario's TOML text (empty for a stability chart).
    axes : tuple of Axis
        In file order. For a stability chart the first axis gives the rows (solved in
        parallel), the second the points along a row (solved in order, each warm-started
        from the previous one).
    combine : str
        ``"grid"`` (Cartesian product, last axis fastest) or ``"zip"``.
    seed : int
        The sweep seed.
    seed_runs : bool
        Derive every run's ``run.seed`` from the sweep seed (see :meth:`run_seed`).
    traces : bool
        Store every run's full trace (or every orbit of a chart).
    overrides : tuple of (str, value)
        Settings applied to every run before the axis values.
    stable_threshold_m : float
        Tip deviation (m) below which a finished run counts as stable (default:
        :data:`STABLE_FRACTION_OF_LENGTH` times the tether length).
    nodes : int
        Polynomial degree N of the chart's collocation (stability only).
    backend : str
        Per-step kernels: ``"auto"`` (default: compiled C when a compiler is found, as for
        every other command), ``"c"`` or ``"vm"`` (runs only; not part of the definition,
        since the back ends give the same results).
    description : str
        A line about the sweep.
    reference_path : pathlib.Path or None
        The base scenario's reference orbit, when it names one.
    reference_sha256 : str
        Its sha256 (hex); empty without a reference.
    inputs : tuple
        ``(label, path)`` of every file the sweep reads, so an output never overwrites one.
    """

    name: str
    kind: str
    source: Path
    text: str
    base_path: Path
    base_text: str
    problem_text: str
    scenario_text: str
    # Built only by parse_sweep: the defaults live in SweepFileSettings, once.
    axes: tuple[Axis, ...]
    combine: str
    seed: int
    seed_runs: bool
    traces: bool
    overrides: tuple
    stable_threshold_m: float
    nodes: int
    backend: str
    description: str
    reference_path: Path | None
    reference_sha256: str
    inputs: tuple
    _points: tuple = field(repr=False, compare=False)

    # -- expansion -----------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, ...]:
        """Number of values per axis (grid) or (n,) for a zip."""
        if self.combine == "zip":
            return (len(self.axes[0].values),)
        return tuple(len(a.values) for a in self.axes)

    @property
    def size(self) -> int:
        """Number of runs (or chart points)."""
        return len(self._points)

    def point(self, index: int) -> dict:
        """Axis values of run ``index``: ``{key: value}`` in axis order.

        Parameters
        ----------
        index : int
            Run index, 0 to ``size - 1``.

        Returns
        -------
        dict
            ``{key: value}`` in axis order, each value in its key's unit.
        """
        return dict(zip((a.key for a in self.axes), self._points[index], strict=True))

    def points(self) -> list[dict]:
        """Axis values of every run, by index.

        Returns
        -------
        list of dict
            :meth:`point` of every run.
        """
        return [self.point(i) for i in range(self.size)]

    def run_seed(self, index: int) -> int | None:
        """The ``run.seed`` of run ``index``, or None to keep the scenario's (or the axis's).

        With ``seed_runs``, the seed is drawn from ``numpy.random.SeedSequence([seed, r])``
        where ``r`` is the run's ``run.seed`` axis value when there is such an axis (so runs
        that share a replicate share their noise across the other axes: common random
        numbers), otherwise the run index. It depends only on the sweep seed and the run,
        never on the worker or the order of execution.

        Parameters
        ----------
        index : int
            Run index.

        Returns
        -------
        int or None
            A seed in int64's non-negative range, or None.
        """
        if not self.seed_runs or self.kind != "runs":
            return None
        point = self.point(index)
        r = point.get("run.seed", index)
        state = np.random.SeedSequence([self.seed, int(r)]).generate_state(1, np.uint64)[0]
        # Shifted into int64's range so that it round-trips through TOML and HDF5 as is.
        return int(state >> np.uint64(1))

    # -- identity -------------------------------------------------------------------------
    def definition(self) -> dict:
        """Everything that determines the results, as plain JSON data.

        ``--resume`` refuses a file whose stored definition differs from this one. It
        holds the hash of every file the runs read: the base file, its problem and, for
        runs, the scenario's reference orbit (replacing the reference would otherwise mix
        two references in one table).

        Returns
        -------
        dict
            Plain JSON data: name, kind, hashes of the files read, seeds, overrides, axes and
            the stability threshold (m).
        """
        out = {
            "name": self.name,
            "kind": self.kind,
            "base": self.base_path.name,
            "base_sha256": _sha(self.base_text),
            "problem_sha256": _sha(self.problem_text),
            "combine": self.combine,
            "seed": self.seed,
            "seed_runs": self.seed_runs,
            "traces": self.traces,
            "overrides": [[k, v] for k, v in self.overrides],
            "axes": [[a.key, list(a.values)] for a in self.axes],
            "stable_threshold_m": self.stable_threshold_m,
            "nodes": self.nodes if self.kind == "stability" else None,
        }
        if self.reference_sha256:
            # Only when there is a reference, so files of sweeps without one still resume.
            out["reference_sha256"] = self.reference_sha256
        return out

    def definition_json(self) -> str:
        """:meth:`definition` as canonical JSON text.

        Returns
        -------
        str
            JSON with sorted keys.
        """
        return json.dumps(self.definition(), sort_keys=True)

    # -- tasks ----------------------------------------------------------------------------
    def run_spec(self, index: int) -> dict:
        """Plain-data description of run ``index`` for a worker (see
        :func:`tetherocp.sweep.tasks.run_one`).

        Parameters
        ----------
        index : int
            Run index.

        Returns
        -------
        dict
            The run's index, base scenario (path and sha256), settings, traces flag, back end
            and reference (path and sha256).
        """
        settings = list(self.overrides) + list(self.point(index).items())
        seed = self.run_seed(index)
        if seed is not None:
            settings = [(k, v) for k, v in settings if k != "run.seed"] + [("run.seed", seed)]
        return {
            "index": int(index),
            "scenario_path": str(self.base_path),
            "scenario_sha256": _sha(self.base_text),
            "settings": [[k, v] for k, v in settings],
            "traces": self.traces,
            "backend": self.backend,
            "reference_path": str(self.reference_path) if self.reference_path else "",
            "reference_sha256": self.reference_sha256,
        }

    def rows(self) -> list[list[int]]:
        """Stability chart: the point indices of each row (first axis), in solve order.

        Returns
        -------
        list of list of int
            One list per value of the first axis (one list for a single axis).
        """
        if len(self.axes) == 1:
            return [list(range(self.size))]
        n_col = len(self.axes[1].values)
        return [list(range(r * n_col, (r + 1) * n_col)) for r in range(len(self.axes[0].values))]

    def row_spec(self, row: int) -> dict:
        """Plain-data description of chart row ``row`` for a worker (see
        :func:`tetherocp.sweep.tasks.solve_row`).

        Parameters
        ----------
        row : int
            Index of the row, 0 to ``len(rows()) - 1``.

        Returns
        -------
        dict
            The row's index, base problem (path and sha256), overrides, points, nodes and traces
            flag.
        """
        indices = self.rows()[row]
        return {
            "row": int(row),
            "problem_path": str(self.base_path),
            "problem_sha256": _sha(self.base_text),
            "overrides": [[k, v] for k, v in self.overrides],
            "points": [[i, [[k, v] for k, v in self.point(i).items()]] for i in indices],
            "nodes": self.nodes,
            "traces": self.traces,
        }


def _sha(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def file_sha256(path: str | Path) -> str:
    """sha256 (hex) of a file's bytes.

    Parameters
    ----------
    path : str or pathlib.Path
        The file.

    Returns
    -------
    str
        64 hex digits.
    """
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _int_ok(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and _INT64[0] <= v <= _INT64[1]


def _too_many(where: str, count) -> ProblemError:
    return ProblemError(f"{where} has {count:.4g} values; an axis (and a sweep) is limited to "
                        f"{MAX_RUNS:,}")


def _value_kind(values) -> str:
    if all(isinstance(v, bool) for v in values):
        return "bool"
    if all(isinstance(v, int) and not isinstance(v, bool) for v in values):
        return "int"
    if all(isinstance(v, int | float) and not isinstance(v, bool) for v in values):
        return "float"
    if all(isinstance(v, str) for v in values):
        return "str"
    return "mixed"


def _number(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def expand_axis(source: str, key: str, spec) -> tuple:
    """The values of one ``[axes]`` entry.

    Parameters
    ----------
    source : str
        The sweep file (for messages).
    key : str
        The axis key (for messages).
    spec : list or dict
        A list of values, ``{start, stop, step}`` (stop included when it lies on the
        grid), ``{linspace = [start, stop, n]}`` or ``{range = [start, stop]}`` /
        ``{range = [start, stop, step]}`` (integers, stop excluded, like Python's range).

    Returns
    -------
    tuple
        The axis values, in order (in the key's unit).

    Raises
    ------
    ProblemError
        Naming the axis, when the spec is malformed or gives no values.
    """
    where = f"{source}: [axes] {key!r}"
    if isinstance(spec, list):
        values = tuple(spec)
    elif isinstance(spec, dict):
        forms = {frozenset(("start", "stop", "step")), frozenset(("linspace",)),
                 frozenset(("range",))}
        if frozenset(spec) not in forms:
            raise ProblemError(
                f"{where} = {spec!r}: expected a list of values, {{start, stop, step}}, "
                "{linspace = [start, stop, n]} or {range = [start, stop(, step)]}"
            )
        if "step" in spec:
            start, stop, step = spec["start"], spec["stop"], spec["step"]
            ratio = (stop - start) / step if all(_number(v) for v in (start, stop, step)) \
                and step != 0 else math.nan
            if not math.isfinite(ratio) or ratio < -1e-9:
                raise ProblemError(f"{where}: start = {start!r}, stop = {stop!r}, step = "
                                   f"{step!r} must be finite numbers with a step > 0 towards stop")
            # Counted before anything is built: step = 1e-12 would otherwise expand 1e12
            # values in memory before any limit is looked at.
            if ratio + 1 > MAX_RUNS:
                raise _too_many(where, ratio + 1)
            count = int(math.floor(ratio + 1e-9)) + 1
            ints = all(isinstance(v, int) for v in (start, stop, step))
            # start + k·step, rounded to 12 significant digits so that 0.25-steps print as
            # 0.75 rather than 0.7500000000000001 (the values are labels as well as inputs).
            values = tuple(start + k * step if ints else float(f"{start + k * step:.12g}")
                           for k in range(count))
        elif "linspace" in spec:
            ls = spec["linspace"]
            if not (isinstance(ls, list) and len(ls) == 3 and _number(ls[0]) and _number(ls[1])
                    and isinstance(ls[2], int) and not isinstance(ls[2], bool) and ls[2] >= 1):
                raise ProblemError(f"{where}: linspace = {ls!r} must be [start, stop, n] "
                                   "with numbers start, stop and an integer n >= 1")
            if ls[2] > MAX_RUNS:
                raise _too_many(where, ls[2])
            values = tuple(float(f"{v:.12g}") for v in np.linspace(ls[0], ls[1], ls[2]))
        else:
            rg = spec["range"]
            if not (isinstance(rg, list) and len(rg) in (2, 3) and
                    all(isinstance(v, int) and not isinstance(v, bool) for v in rg)) or \
                    (len(rg) == 3 and rg[2] == 0):
                raise ProblemError(f"{where}: range = {rg!r} must be [start, stop] or "
                                   "[start, stop, step] of integers (stop excluded), step != 0")
            if len(range(*rg)) > MAX_RUNS:  # len() of a range is arithmetic
                raise _too_many(where, len(range(*rg)))
            values = tuple(range(*rg))
    else:
        raise ProblemError(f"{where} = {spec!r}: expected a list of values or a table "
                           "({start, stop, step}, {linspace = …} or {range = …})")
    if not values:
        raise ProblemError(f"{where} is empty: an axis needs at least one value")
    kind = _value_kind(values)
    if kind == "mixed":
        raise ProblemError(f"{where} = {list(values)!r} mixes types; give numbers, strings or "
                           "booleans, not a mixture")
    if len(values) > MAX_RUNS:
        raise _too_many(where, len(values))
    if kind in ("int", "float"):
        # math.isfinite(10**400) raises; integers are checked against int64 instead.
        bad = [v for v in values if not (_int_ok(v) if isinstance(v, int) else math.isfinite(v))]
        if bad:
            raise ProblemError(f"{where} has a non-finite or out-of-range value: {bad[0]!r} "
                               "(numbers must be finite, integers within 64 bits)")
    return values


def _target(source: str, where: str, key: str, kind: str) -> str:
    table, dot, name = key.partition(".")
    if not dot or not name:
        raise ProblemError(f"{source}: {where} {key!r} is not a dotted key 'table.name' "
                           "(e.g. 'sensors.tension_std_N' or 'current.mean_eps')")
    if table in PROBLEM_TABLES:
        return "problem"
    if table in SCENARIO_TABLES and kind == "runs":
        return "scenario"
    tables = PROBLEM_TABLES if kind == "stability" else SCENARIO_TABLES + PROBLEM_TABLES
    raise ProblemError(f"{source}: {where} {key!r}: unknown table {table!r}; a {kind!r} sweep "
                       f"varies keys of the tables {', '.join(tables)}")


def _apply(base_scenario, base_problem: Problem, target: str, key: str, value):
    """Apply one setting to the base (validates key and value); returns (scenario, problem)."""
    if target == "scenario":
        return base_scenario.with_value(key, value), base_problem
    return base_scenario, base_problem.with_value(key, value)


def load_sweep(path: str | Path, overrides=()) -> Sweep:
    """Read and validate a sweep file.

    Every axis value and override is applied to the base scenario or problem once, so an
    unknown key or an out-of-range value is reported before anything runs.

    Parameters
    ----------
    path : str or pathlib.Path
        A sweep file, or the name of a shipped one (``"sweep_fig6_sigma"``).
    overrides : iterable of (str, object)
        Settings applied to every run after the file's ``[overrides]`` (the command
        line's ``--set``; :func:`tetherocp.scenario.parse_overrides` reads those): they
        replace a file override of the same key, and may not name an axis. They are part
        of the sweep's definition, so ``--resume`` needs the same ones.

    Returns
    -------
    Sweep
        The validated sweep.

    Raises
    ------
    ProblemError
        On a missing or unreadable file, invalid TOML, or a missing, unknown or malformed
        key; the message names the file (or the ``--set`` option) and the key.
    """
    path = resolve(path)
    text, data = read_toml(path, "sweep file")
    return _sweep_from_data(data, text, path, overrides)


def parse_sweep(text: str, path: str | Path, overrides=()) -> Sweep:
    """Validate sweep TOML ``text`` as if read from ``path`` (relative paths and shipped
    names resolve as in a scenario file); see :func:`load_sweep`.

    Parameters
    ----------
    text : str
        The sweep file's TOML.
    path : str or pathlib.Path
        Where it is taken to be (for relative paths and messages).
    overrides : iterable of (str, object)
        Settings applied to every run after the file's ``[overrides]`` (as in
        :func:`load_sweep`).

    Returns
    -------
    Sweep
        The validated sweep.
    """
    return _sweep_from_data(parse_toml(text, str(path)), text, path, overrides)


def _sweep_from_data(data: dict, text: str, path: str | Path, overrides=()) -> Sweep:
    from tetherocp.scenario import load_scenario

    extra = list(overrides)

    path = Path(path)
    src = str(path)
    wrong = wrong_kind(src, data, "sweep")
    if wrong:
        raise ProblemError(wrong)
    for table in _TABLES_READ_APART:
        if table in data and not isinstance(data[table], dict):
            raise ProblemError(f"{src}: {table} = {data[table]!r} must be a table [{table}]")
    top = parse_table(SweepFileSettings,
                      {k: v for k, v in data.items() if k not in _TABLES_READ_APART}, src, "")
    kind, combine, backend, seed, nodes = top.kind, top.combine, top.backend, top.seed, top.nodes

    # The base: a scenario for runs, a problem for a chart.
    base_key = "scenario" if kind == "runs" else "problem"
    other = "problem" if kind == "runs" else "scenario"
    if other in data:
        raise ProblemError(f"{src}: {other} = {data[other]!r} is not allowed with kind = "
                           f"{kind!r}; a {kind!r} sweep names a {base_key} file")
    if base_key not in data:
        raise ProblemError(f"{src}: missing key {base_key!r} (path of the base {base_key} "
                           "TOML, relative to the sweep file)")
    base_path = resolve_reference(path, data[base_key]).resolve()
    if not base_path.is_file():
        raise ProblemError(f"{src}: {base_key} = {data[base_key]!r}: no such file "
                           f"({base_path})")
    if kind == "runs":
        scenario = load_scenario(base_path)
        problem = scenario.problem
    else:
        scenario = None
        problem = load_problem(base_path)
    base_text = base_path.read_text(encoding="utf-8")
    problem_text = problem.text  # as written in its file; the overrides are stored apart
    threshold = top.stable_threshold_m
    if threshold is None:
        threshold = STABLE_FRACTION_OF_LENGTH * problem.params.length_m

    # Overrides, applied in file order (they are validated like axis values).
    overrides = []
    for key, value in data.get("overrides", {}).items():
        if isinstance(value, dict):
            raise ProblemError(f"{src}: [overrides] {key!r} = {value!r}: write a dotted key in "
                               "quotes, e.g. \"run.orbits\" = 0.05")
        target = _target(src, "[overrides]", key, kind)
        try:
            scenario, problem = _apply(scenario, problem, target, key, value)
        except ProblemError as exc:
            raise ProblemError(f"{src}: [overrides] {key!r} = {value!r}: {exc}") from None
        overrides.append((key, value))
    # The command line's (--set), after the file's: the same key is replaced, not repeated.
    for key, value in extra:
        if key in data.get("axes", {}):
            raise ProblemError(f"--set {key}: {key!r} is an axis of {src}; an axis is set "
                               "by the sweep, not overridden")
        target = _target(f"--set {key}={value!r}", "setting", key, kind)
        try:
            scenario, problem = _apply(scenario, problem, target, key, value)
        except ProblemError as exc:
            message = str(exc)
            for prefix in (f"{base_path}: ", f"{problem.source}: "):
                message = message.removeprefix(prefix)
            raise ProblemError(f"--set {key}={value!r}: {message}") from None
        overrides = [(k, v) for k, v in overrides if k != key] + [(key, value)]

    raw_axes = data.get("axes", {})
    if not raw_axes:
        raise ProblemError(f"{src}: missing table [axes] (at least one swept key)")
    axes = []
    for key, spec in raw_axes.items():
        target = _target(src, "[axes]", key, kind)
        if key in dict(overrides):
            raise ProblemError(f"{src}: [axes] {key!r} is also set in [overrides]; keep one")
        axes.append(Axis(key, expand_axis(src, key, spec), target))
    # The run count is a product of axis lengths: refuse it before validating every value
    # (two 20,000-value axes make 4e8 runs) and before building the grid.
    lengths = [len(a.values) for a in axes]
    total = lengths[0] if combine == "zip" else math.prod(lengths)
    if total > MAX_RUNS:
        raise ProblemError(f"{src}: {total:,} runs ({' x '.join(map(str, lengths))}); a sweep "
                           f"is limited to {MAX_RUNS:,}")
    for a in axes:
        for value in dict.fromkeys(a.values):
            try:
                _apply(scenario, problem, a.target, a.key, value)
            except ProblemError as exc:
                raise ProblemError(f"{src}: [axes] {a.key!r} value {value!r}: {exc}") from None
    if kind == "runs" and "run.seed" in dict(overrides) and top.seed_runs:
        raise ProblemError(f"{src}: [overrides] 'run.seed' conflicts with seed_runs = true "
                           "(which derives every run's seed); set seed_runs = false")

    if combine == "zip":
        lengths = {a.key: len(a.values) for a in axes}
        if len(set(lengths.values())) > 1:
            detail = ", ".join(f"{k!r} has {n}" for k, n in lengths.items())
            raise ProblemError(f"{src}: combine = 'zip' needs axes of equal length; {detail}")
        points = tuple(zip(*(a.values for a in axes), strict=True))
    else:
        for a in axes:
            # A repeated value would only run the same combinations twice (a zip may repeat).
            if len(set(a.values)) != len(a.values):
                raise ProblemError(f"{src}: [axes] {a.key!r} repeats a value")
        points = tuple(itertools.product(*(a.values for a in axes)))
    if kind == "stability":
        if combine != "grid":
            raise ProblemError(f"{src}: combine = {combine!r} is not allowed with kind = "
                               "'stability'; a chart is a grid")
        if len(axes) > 2:
            raise ProblemError(f"{src}: a stability chart has one or two [axes] (rows, then "
                               f"the key continued along a row); got {len(axes)}: "
                               f"{', '.join(a.key for a in axes)}")
        if any(a.kind not in ("int", "float") for a in axes):
            raise ProblemError(f"{src}: the axes of a stability chart must be numeric")
    reference_path, reference_sha = None, ""
    if scenario is not None and scenario.reference_path is not None:
        reference_path = Path(scenario.reference_path)
        try:
            reference_sha = file_sha256(reference_path)
        except OSError as exc:
            raise ProblemError(f"{src}: cannot read the reference orbit {reference_path} "
                               f"({exc.strerror})") from None
    inputs = (("sweep file", path), (f"base {base_key} file", base_path),
              ("problem file", Path(problem.source)), ("reference orbit", reference_path))

    return Sweep(
        name=top.name or path.stem,
        kind=kind,
        source=path,
        text=text,
        base_path=base_path,
        base_text=base_text,
        problem_text=problem_text,
        scenario_text=base_text if kind == "runs" else "",
        axes=tuple(axes),
        combine=combine,
        seed=seed,
        seed_runs=top.seed_runs,
        traces=top.traces,
        overrides=tuple(overrides),
        stable_threshold_m=threshold,
        nodes=nodes,
        backend=backend,
        description=top.description,
        reference_path=reference_path,
        reference_sha256=reference_sha,
        inputs=tuple((k, v) for k, v in inputs if v is not None),
        _points=points,
    )

