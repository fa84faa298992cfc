"""The results file of a sweep: one HDF5 file, appended to as runs finish.

Layout (schema ``tetherocp.sweep/1``)::

    /                   attrs: schema, tetherocp/casadi/numpy versions, created, frame, problem
                        (base problem TOML), scenario (base scenario TOML, runs only),
                        sweep (the sweep file's TOML), sweep_name, sweep_source, kind,
                        combine, axis_keys, shape, n_total, definition (JSON, checked by
                        --resume), stable_threshold_m, complete (true once every run is in)
    /axes/<key>         the axis's values (attr target: "scenario" or "problem")
    /table/index        int64, run index (rows are in completion order: sort by index)
    /table/status       "ok" or "failed"
    /table/error        exception type and message of a failed run, else ""
    /table/seed         int64, the run's run.seed (-1 for chart points)
    /table/wall_seconds task wall time (build + run), s
    /table/worker       host:pid of the worker
    /table/stable       1.0 stable, 0.0 not, NaN unknown (see the package notes)
    /table/values/<key> the run's value of each axis
    /table/metrics/<m>  float64 per metric (NaN where a run has none: failed, or a metric
                        its scenario does not produce); attr unit (tip_*_error_std are
                        nondimensional: by the tether length)
    /traces/<index>/…   with traces = true: the run-file arrays (time/nu, truth/x, …) or,
                        for a chart, the orbit (nu, tau, x, current, multipliers)
    /grid/<m>           stability charts: metric m on the (rows, columns) grid, NaN where a
                        point failed or is not computed yet

The file is created once (atomically, with its header and empty tables) and then opened
for appending; every finished run's row is written and flushed at once, so an interrupted
sweep keeps all finished runs and ``--resume`` completes it.

A full disk must not cost the runs already in the file. Before each append the disk space
it may need is reserved (:func:`tetherocp.io.reserve_space`): when there is none, the
append fails before the file is touched, with :class:`tetherocp.io.OutputWriteError`, and
the file keeps every earlier row. After the flush the file is cut back to its contents.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from tetherocp.h5attrs import COUNT, DIMENSIONLESS, TEXT, label, mark_frame, unit_of_name
from tetherocp.io import (
    FileFormatError,
    OutputWriteError,
    abandon_h5,
    atomic_h5,
    check_h5,
    error_errno,
    open_h5,
    release_space,
    reserve_space,
    write_error,
)
from tetherocp.problem import ProblemError
from tetherocp.simulation.metrics import metric_unit
from tetherocp.sweep.spec import Sweep

SWEEP_SCHEMA = "tetherocp.sweep/1"
_STR = h5py.string_dtype("utf-8")
_GZIP = {"compression": "gzip", "compression_opts": 4, "shuffle": True}
_KIND_DTYPE = {"int": np.int64, "float": np.float64, "bool": np.bool_, "str": _STR}

#: Tolerance of a chart point's ``stable`` flag: max |μ| ≤ 1 + this. The conservative
#: dumbbell's orbits are at best marginally stable (multipliers in reciprocal pairs on the
#: unit circle), so "stable" means |μ| = 1 to the monodromy's accuracy.
CHART_STABLE_TOL = 1e-6

#: Units and notes of the table's own columns.
_TABLE_COLUMNS = {
    "index": (COUNT, "run index (rows are in completion order: sort by it)"),
    "status": (TEXT, "ok, diverged or failed"),
    "error": (TEXT, "the divergence, or the failure's type and message"),
    "seed": (DIMENSIONLESS, "the run's run.seed (-1 for chart points)"),
    "wall_seconds": ("s", "task wall time (build and run)"),
    "worker": (TEXT, "host:pid of the worker"),
    "stable": (DIMENSIONLESS, "1 stable, 0 not, NaN unknown"),
}


def stable_flag(record: dict, kind: str, threshold_m: float) -> float:
    """The ``stable`` column of one record (1.0, 0.0 or NaN).

    Parameters
    ----------
    record : dict
        A finished run's record (``status`` and ``metrics``).
    kind : {"runs", "stability"}
        The sweep's kind.
    threshold_m : float
        Tip deviation below which a run is stable, m.

    Returns
    -------
    float
        1.0 stable, 0.0 not (or failed), NaN when the record cannot tell.
    """
    if record["status"] != "ok":
        return 0.0
    m = record["metrics"]
    if kind == "stability":
        mu = m.get("max_multiplier", math.nan)
        return math.nan if math.isnan(mu) else float(mu <= 1.0 + CHART_STABLE_TOL)
    dev = m.get("tip_deviation_final_m")
    if dev is None or math.isnan(dev):
        return math.nan
    return float(dev < threshold_m)


#: Disk space reserved for an append beyond the bytes of its records' arrays. What HDF5
#: adds besides the data: a new 2 KiB chunk for each of the ~30 columns every 256 rows,
#: B-tree nodes, heap blocks for the strings and the trace groups' names, new metric
#: columns; a few tens of KiB at most, so 256 KiB leaves a wide margin.
APPEND_RESERVE_BYTES = 256 * 1024
#: Per record and per stored trace array, for its object header and chunk index.
_RECORD_RESERVE_BYTES = 16 * 1024


def _column(group, name: str, dtype, fill=None):
    kwargs = {"fillvalue": fill} if fill is not None else {}
    return group.create_dataset(name, shape=(0,), maxshape=(None,), dtype=dtype, chunks=(256,),
                                **kwargs)


class SweepStore:
    """A sweep's results file opened for appending (use :meth:`create` or :meth:`resume`).

    Parameters
    ----------
    path : pathlib.Path
        The results file.
    f : h5py.File
        It, open for appending.
    sweep : Sweep
        The sweep it holds.
    """

    def __init__(self, path: Path, f: h5py.File, sweep: Sweep):
        self.path = path
        self.f = f
        self.sweep = sweep
        self._table = f["table"]
        self._done = {int(i) for i in self._table["index"][()]}
        # A descriptor of our own to reserve disk space with (HDF5 owns its own).
        try:
            self._fd = os.open(path, os.O_WRONLY | os.O_CLOEXEC)
        except OSError:
            f.close()
            raise
        self._abandoned = False

    # -- opening --------------------------------------------------------------------------
    @classmethod
    def create(cls, path: str | Path, sweep: Sweep) -> SweepStore:
        """Create the file (header and empty table; atomically), then open it to append.

        Parameters
        ----------
        path : str or pathlib.Path
            The results file to create.
        sweep : Sweep
            The sweep.

        Returns
        -------
        SweepStore
            The new file, open for appending.
        """
        path = Path(path)
        with atomic_h5(path, SWEEP_SCHEMA, sweep.problem_text) as f:
            f.attrs["scenario"] = sweep.scenario_text
            f.attrs["sweep"] = sweep.text
            f.attrs["sweep_name"] = sweep.name
            f.attrs["sweep_source"] = str(sweep.source)
            f.attrs["description"] = sweep.description
            f.attrs["kind"] = sweep.kind
            f.attrs["combine"] = sweep.combine
            f.attrs["axis_keys"] = [a.key for a in sweep.axes]
            f.attrs["shape"] = np.asarray(sweep.shape, dtype=np.int64)
            f.attrs["n_total"] = sweep.size
            f.attrs["definition"] = sweep.definition_json()
            f.attrs["stable_threshold_m"] = sweep.stable_threshold_m
            f.attrs["overrides"] = json.dumps([[k, v] for k, v in sweep.overrides])
            f.attrs["complete"] = False
            mark_frame(f)
            g = f.create_group("axes")
            for a in sweep.axes:
                ds = g.create_dataset(a.key, data=np.asarray(a.values, dtype=_KIND_DTYPE[a.kind])
                                      if a.kind != "str" else list(a.values), dtype=_KIND_DTYPE[a.kind])
                ds.attrs["target"] = a.target
                label(ds, TEXT if a.kind == "str" else unit_of_name(a.key))
            t = f.create_group("table")
            for name, dtype, fill in (("index", np.int64, None), ("status", _STR, None),
                                      ("error", _STR, None), ("seed", np.int64, -1),
                                      ("wall_seconds", np.float64, np.nan),
                                      ("worker", _STR, None), ("stable", np.float64, np.nan)):
                unit, note = _TABLE_COLUMNS[name]
                label(_column(t, name, dtype, fill), unit, note=note)
            v = t.create_group("values")
            for a in sweep.axes:
                label(_column(v, a.key, _KIND_DTYPE[a.kind]),
                      TEXT if a.kind == "str" else unit_of_name(a.key),
                      note="the run's value of this axis")
            t.create_group("metrics")
            if sweep.kind == "stability":
                g = f.create_group("grid")
                g.attrs["rows"] = sweep.axes[0].key
                g.attrs["columns"] = sweep.axes[1].key if len(sweep.axes) > 1 else ""
                shape = sweep.shape if len(sweep.shape) == 2 else (1, sweep.shape[0])
                from tetherocp.sweep.tasks import CHART_METRICS

                rows = [f"{sweep.axes[0].key}={v}" for v in sweep.axes[0].values] \
                    if len(sweep.axes) > 1 else ["all"]
                cols = [f"{sweep.axes[-1].key}={v}" for v in sweep.axes[-1].values]
                for name in (*CHART_METRICS, "stable"):
                    ds = g.create_dataset(name, shape=shape, dtype=np.float64, fillvalue=np.nan)
                    label(ds, DIMENSIONLESS if name == "stable" else metric_unit(name), cols,
                          rows=rows)
        return cls(path, h5py.File(path, "r+"), sweep)

    @classmethod
    def resume(cls, path: str | Path, sweep: Sweep) -> SweepStore:
        """Reopen an existing results file of the same sweep to complete it.

        Parameters
        ----------
        path : str or pathlib.Path
            The results file.
        sweep : Sweep
            The sweep, which must have the file's definition.

        Returns
        -------
        SweepStore
            The file, open for appending.

        Raises
        ------
        ProblemError
            If the file is not a sweep file or was written for another sweep definition
            (the message names the fields that differ).
        """
        path = Path(path)
        try:
            with open_h5(path, "tetherocp.sweep") as f:
                stored = json.loads(str(f.attrs["definition"]))
        except (FileFormatError, KeyError, json.JSONDecodeError) as exc:
            raise ProblemError(f"{path}: cannot resume: {exc}") from None
        except RecursionError:
            raise ProblemError(f"{path}: cannot resume: its sweep definition is nested too "
                               "deeply to be read") from None
        current = json.loads(sweep.definition_json())
        if stored != current:
            keys = sorted(k for k in set(stored) | set(current) if stored.get(k) != current.get(k))
            raise ProblemError(
                f"{path}: cannot resume: the file was written for another sweep definition "
                f"(differs in: {', '.join(keys)}); use a new output file, or the sweep file, "
                "base files and --set options the results were started with"
            )
        return cls(path, h5py.File(path, "r+"), sweep)

    # -- state ----------------------------------------------------------------------------
    def done(self) -> set[int]:
        """Indices already in the table.

        Returns
        -------
        set of int
            Run indices.
        """
        return set(self._done)

    def rows(self) -> int:
        """Rows written so far.

        Returns
        -------
        int
            The table's length.
        """
        return int(self._table["index"].shape[0])

    # -- writing --------------------------------------------------------------------------
    def append(self, records: list[dict]) -> None:
        """Append finished records (see :func:`tetherocp.sweep.tasks.run_one`) and flush.

        Parameters
        ----------
        records : list of dict
            Records of finished runs; those already in the table are skipped.

        Raises
        ------
        OutputWriteError
            If the disk space the records need cannot be reserved (the file is left as it
            was, with every earlier row), or a write fails all the same (the file is then
            closed and may have lost its last append).
        """
        records = [r for r in records if int(r["index"]) not in self._done]
        if not records:
            return
        self._reserve(self._append_bytes(records))
        keep: list = []
        self._guarded(self._write, records, keep)
        del keep
        self._done.update(int(r["index"]) for r in records)

    def _reserve(self, nbytes: int) -> None:
        reserve_space(self._fd, self.f.id.get_filesize(), nbytes, self.path)

    def _guarded(self, write, *args) -> None:
        """Run ``write(*args)`` and flush; a failed write closes the file for good.

        After HDF5 fails to write, the file must not be used again (the library would
        crash at exit); the reservation is released once the flush succeeded.
        """
        try:
            write(*args)
        except (OSError, RuntimeError) as exc:
            if not isinstance(exc, OutputWriteError) and error_errno(exc) is None:
                raise  # not the disk: the writer's own error
            self._fail(exc)
        try:
            self.f.flush()
        except (OSError, RuntimeError) as exc:
            self._fail(exc)  # whatever HDF5 says: the file did not reach the disk
        release_space(self._fd, self.f.id.get_filesize())

    def _fail(self, exc: BaseException):
        self._abandoned = True
        abandon_h5(self.f)
        raise write_error(self.path, exc) from None

    def _append_bytes(self, records: list[dict]) -> int:
        """Disk space an append of ``records`` may take, bytes (an upper bound)."""
        need = APPEND_RESERVE_BYTES
        for r in records:
            need += _RECORD_RESERVE_BYTES + 64 * len(r["metrics"]) + \
                4 * sum(len(str(r.get(k, ""))) for k in ("status", "error", "worker"))
            for arr in (r.get("traces") or {}).values():
                # Compression can only add a little to data it cannot shrink.
                nbytes = np.asarray(arr).nbytes
                need += _RECORD_RESERVE_BYTES + nbytes + nbytes // 64
        if "grid" in self.f:
            # A chart's grids get their storage at their first write.
            need += sum(ds.nbytes for ds in self.f["grid"].values()
                        if ds.id.get_storage_size() == 0)
        return need

    def _write(self, records: list[dict], keep: list) -> None:
        """Write ``records`` into the table (not flushed).

        Every dataset and group touched is put in ``keep``: closing one writes its cached
        data, and a close that fails does so inside a destructor, where the error is lost
        and HDF5 is left broken. Held open, they are written by the flush, whose error is
        seen.
        """
        t = self._table
        n0, k = self.rows(), len(records)
        n1 = n0 + k
        sweep = self.sweep
        cols = {
            "index": [int(r["index"]) for r in records],
            "status": [r["status"] for r in records],
            "error": [r["error"] for r in records],
            "seed": [int(r.get("seed", -1)) for r in records],
            "wall_seconds": [float(r.get("wall_seconds", np.nan)) for r in records],
            "worker": [str(r.get("worker", "")) for r in records],
            "stable": [stable_flag(r, sweep.kind, sweep.stable_threshold_m) for r in records],
        }
        for name, data in cols.items():
            ds = t[name]
            keep.append(ds)
            ds.resize((n1,))
            ds[n0:n1] = data
        values = t["values"]
        for a in sweep.axes:
            ds = values[a.key]
            keep.append(ds)
            ds.resize((n1,))
            ds[n0:n1] = [sweep.point(int(r["index"]))[a.key] for r in records]
        metrics = t["metrics"]
        names = sorted({m for r in records for m in r["metrics"]} | set(metrics))
        for name in names:
            if name not in metrics:
                ds = _column(metrics, name, np.float64, np.nan)
                keep.append(ds)
                ds.resize((n0,))  # earlier rows stay NaN (fill value): they had no such metric
                label(ds, metric_unit(name))
            ds = metrics[name]
            keep.append(ds)
            ds.resize((n1,))
            ds[n0:n1] = [float(r["metrics"].get(name, np.nan)) for r in records]
        for r in records:
            if r.get("traces"):
                traces = self.f.require_group("traces")
                g = traces.create_group(str(int(r["index"])))
                keep += [traces, g]
                attrs = r.get("trace_attrs") or {}
                for name, arr in r["traces"].items():
                    arr = np.asarray(arr)
                    ds = g.create_dataset(name, data=arr, **(_GZIP if arr.size > 64 else {}))
                    keep.append(ds)
                    if name in attrs:
                        label(ds, **attrs[name])
        if "grid" in self.f:
            self._grid(records, keep)
        keep += [values, metrics]

    def _grid(self, records: list[dict], keep: list) -> None:
        g = self.f["grid"]
        grids = {name: g[name] for name in g}
        keep += [g, *grids.values()]
        n_col = grids["max_multiplier"].shape[1]
        for r in records:
            i = int(r["index"])
            row, col = divmod(i, n_col)
            for name, ds in grids.items():
                value = stable_flag(r, "stability", 0.0) if name == "stable" else \
                    r["metrics"].get(name, np.nan)
                ds[row, col] = value

    def close(self, complete: bool | None = None) -> None:
        """Mark the file complete (when every run is in) and close it.

        Parameters
        ----------
        complete : bool, optional
            The mark to write (default: whether every run is in).

        Raises
        ------
        OutputWriteError
            If the mark cannot be written (the file stays unmarked, with all its rows;
            ``--resume`` marks it) or the file cannot be closed.
        """
        error = None
        try:
            if self.f.id.valid and not self._abandoned:
                if complete is None:
                    complete = len(self._done) == self.sweep.size
                if bool(self.f.attrs.get("complete", False)) != bool(complete):
                    try:
                        self._reserve(APPEND_RESERVE_BYTES)
                        self._guarded(self.f.attrs.__setitem__, "complete", bool(complete))
                    except OutputWriteError as exc:
                        error = exc
                if self.f.id.valid:
                    try:
                        self.f.close()
                    except (OSError, RuntimeError) as exc:
                        abandon_h5(self.f)
                        error = error or write_error(self.path, exc)
        finally:
            if self._fd >= 0:
                os.close(self._fd)
                self._fd = -1
        if error is not None:
            raise error


@dataclass
class SweepResults:
    """A sweep's results file read back.

    Attributes
    ----------
    path : pathlib.Path
        The file.
    attrs : dict
        Root attributes.
    kind : str
        ``"runs"`` or ``"stability"``.
    axes : dict of str to numpy.ndarray
        Each axis's values, in axis order.
    table : dict of str to numpy.ndarray
        The per-run columns, sorted by run index: ``index``, ``status``, ``error``,
        ``seed``, ``wall_seconds``, ``worker``, ``stable``.
    values : dict of str to numpy.ndarray
        Each run's axis values (same order as ``table``).
    metrics : dict of str to numpy.ndarray
        Each metric per run (same order), NaN where missing.
    grid : dict of str to numpy.ndarray
        Stability charts: each metric on the (rows, columns) grid.
    n_total : int
        Runs the sweep defines.
    """

    path: Path
    attrs: dict
    kind: str
    axes: dict
    table: dict
    values: dict
    metrics: dict
    grid: dict
    n_total: int

    @property
    def ok(self) -> np.ndarray:
        """Boolean mask of the finished runs."""
        return self.table["status"] == "ok"

    @property
    def n_done(self) -> int:
        """Runs in the file (finished or failed)."""
        return int(self.table["index"].size)

    @property
    def n_failed(self) -> int:
        """Runs recorded as failed."""
        return int(np.sum(~self.ok))

    def traces(self, index: int) -> dict[str, np.ndarray]:
        """The stored trace of run ``index`` (empty when the sweep stored none).

        Parameters
        ----------
        index : int
            Run index.

        Returns
        -------
        dict of str to numpy.ndarray
            The trace's datasets by path inside the run's group, in the run file's units.
        """
        out: dict[str, np.ndarray] = {}
        with _open_for_reading(self.path) as f:
            key = f"traces/{int(index)}"
            if key in f:
                f[key].visititems(lambda n, o: out.__setitem__(n, o[()]) if hasattr(o, "shape")
                                  else None)
        return out


def _fail(path: Path, what: str) -> FileFormatError:
    return FileFormatError(f"{path}: incomplete or inconsistent sweep file ({what})")


def _column_of(group, name: str, n: int | None, path: Path) -> h5py.Dataset:
    """A 1-d dataset of ``group`` (of length ``n`` when given), checked before reading."""
    ds = group.get(name) if isinstance(group, h5py.Group) else None
    if not isinstance(ds, h5py.Dataset) or ds.ndim != 1:
        raise _fail(path, f"{getattr(group, 'name', '?')}/{name} is missing or not 1-d")
    if n is not None and ds.shape[0] != n:
        raise _fail(path, f"{ds.name} has {ds.shape[0]} rows; the table has {n}")
    return ds


def load_results(path: str | Path) -> SweepResults:
    """Read a sweep results file (finished or not).

    The header (kind, run count, axis keys) and the shape of every column are checked
    before any column is read: every table column has one row per finished run, run
    indices lie in [0, n_total) without repeats, and chart grids have the sweep's shape.

    Parameters
    ----------
    path : str or pathlib.Path
        A ``tetherocp.sweep`` HDF5 file.

    Returns
    -------
    SweepResults
        Its axes, table columns, metrics (in the units their keys name) and chart grids.

    Raises
    ------
    FileFormatError
        If the file is not a tetherocp sweep file, or is incomplete or inconsistent.
    """
    from tetherocp.sweep.spec import MAX_RUNS

    path = Path(path)
    with _open_for_reading(path) as f:
        attrs = dict(f.attrs)
        kind = attrs.get("kind")
        if kind not in ("runs", "stability"):
            raise _fail(path, f"kind = {kind!r}")
        try:
            n_total = int(attrs["n_total"])
            axis_keys = [str(k) for k in np.atleast_1d(attrs["axis_keys"])]
        except (KeyError, TypeError, ValueError) as exc:
            raise _fail(path, f"header: {exc}") from None
        if not 0 <= n_total <= MAX_RUNS:
            raise _fail(path, f"n_total = {n_total}")
        t = f.get("table")
        if not isinstance(t, h5py.Group):
            raise _fail(path, "no /table")
        n = _column_of(t, "index", None, path).shape[0]
        names = ("index", "status", "error", "seed", "wall_seconds", "worker", "stable")
        columns = {name: _column_of(t, name, n, path) for name in names}
        if n > n_total:
            raise _fail(path, f"{n} rows for {n_total} runs")
        index = columns["index"][()]
        if index.dtype.kind not in "iu" or (n and (index.min() < 0 or index.max() >= n_total)) \
                or np.unique(index).size != n:
            raise _fail(path, "run indices out of range or repeated")
        order = np.argsort(index, kind="stable")

        def col(ds):
            data = ds.asstr()[()] if ds.dtype.kind == "O" else ds[()]
            return np.asarray(data)[order]

        table = {name: col(ds) for name, ds in columns.items()}
        values_group, metrics_group = t.get("values"), t.get("metrics")
        if not isinstance(values_group, h5py.Group) or not isinstance(metrics_group, h5py.Group):
            raise _fail(path, "no /table/values or /table/metrics")
        values = {k: col(_column_of(values_group, k, n, path)) for k in axis_keys}
        metrics = {k: col(_column_of(metrics_group, k, n, path)) for k in metrics_group}
        axes = {}
        for k in axis_keys:
            ds = _column_of(f.get("axes"), k, None, path)
            axes[k] = np.asarray(ds.asstr()[()] if ds.dtype.kind == "O" else ds[()])
        grid = {}
        if "grid" in f:
            shape = tuple(len(v) for v in axes.values())
            shape = shape if len(shape) == 2 else (1, *shape)
            for k in f["grid"]:
                ds = f["grid"][k]
                if not isinstance(ds, h5py.Dataset) or ds.shape != shape:
                    raise _fail(path, f"/grid/{k} is not a {shape} grid")
                grid[k] = ds[()]
    return SweepResults(path=path, attrs=attrs, kind=str(kind), axes=axes, table=table,
                        values=values, metrics=metrics, grid=grid, n_total=n_total)


def _open_for_reading(path: Path) -> h5py.File:
    """Open a sweep file for reading, also while a running sweep holds it open to append.

    The writer holds HDF5's file lock; a reader (``tetherocp show`` on a running sweep)
    then opens it without locking. Every append ends with a flush, so the reader sees the
    table as of the last finished run (a best-effort live view: a read that races an
    append can fail, and is simply repeated).
    """
    try:
        return open_h5(path, "tetherocp.sweep")
    except FileFormatError as exc:
        if "lock" not in str(exc):
            raise
    try:
        f = h5py.File(path, "r", locking=False)
    except (OSError, ValueError) as exc:
        raise FileFormatError(f"{path}: cannot open as HDF5 ({exc})") from None
    try:
        check_h5(f, path, "tetherocp.sweep")
    except BaseException:
        f.close()
        raise
    return f
