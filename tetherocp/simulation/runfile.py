"""Run files: a run's samples, settings and metrics in HDF5 (schema ``tetherocp.run/1``).

Layout::

    /                 attrs: schema, versions (package, git revision, CasADi, NumPy), created,
                      problem (TOML), scenario (TOML with every override applied),
                      overrides ("table.key=value" lines), backend, status ("ok" or
                      "diverged"; a diverged run also has divergence_step,
                      divergence_stage, divergence_reason), scenario_name, mode, truth_n,
                      filter_n, step_s, measurement_interval_s
    /time             nu (rad), t_s (s), step
    /truth            x, tip_m, midpoint_m
    /estimate         x, p_diag, tip_m, midpoint_m, state_error and nees (against the truth
                      resampled to the filter's n where the two differ); only in runs with
                      a filter (root attr filter_enabled), like /measurements
    /control          u, u_ref  (attr unit: "1 (eps)" or "A")
    /measurements     y (NaN rows where nothing was fused); nis_step and nis: every fused
                      measurement's step and its NIS per sensor and for all rows
                      (attr columns)
    /reference        x, tip_m, midpoint_m (when the run has a reference orbit)
    /metrics          attrs: every scalar of tetherocp.simulation.metrics
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tetherocp.h5attrs import COUNT, DIMENSIONLESS, XYZ_M, label, mark_frame, state_unit, state_units
from tetherocp.io import atomic_h5, open_h5
from tetherocp.simulation.loop import RunResult
from tetherocp.simulation.metrics import align_aliases, mapped, positions

RUN_SCHEMA = "tetherocp.run/1"
_GZIP = {"compression": "gzip", "compression_opts": 4, "shuffle": True}


def run_arrays(result: RunResult) -> dict[str, np.ndarray]:
    """Every dataset of a run file by its HDF5 path: the one definition of the layout.

    Parameters
    ----------
    result : RunResult
        A finished (or diverged) run.

    Returns
    -------
    dict
        ``{"group/name": array}`` (see the module notes for the groups).
    """
    exp = result.experiment
    pos = positions(result)
    out = {
        "time/nu": result.nu, "time/t_s": result.t_s, "time/step": result.step,
        "truth/x": result.x_true, "truth/tip_m": pos["tip_true"],
        "truth/midpoint_m": pos["mid_true"],
        "control/u": result.u, "control/u_ref": result.u_ref,
    }
    if exp.scenario.filter.enabled:
        # Without a filter nothing is measured or estimated: no such groups, rather than
        # groups of NaN.
        out.update({
            "estimate/x": result.x_est, "estimate/p_diag": result.p_diag,
            "estimate/tip_m": pos["tip_est"], "estimate/midpoint_m": pos["mid_est"],
            "measurements/y": result.y, "measurements/nis_step": result.nis_step,
            "measurements/nis": result.nis,
        })
        x_true = result.x_true_at_filter
        out["estimate/state_error"] = align_aliases(result.x_est, x_true,
                                                    exp.filter_model.n) - x_true
        out["estimate/nees"] = result.nees
    if exp.reference is not None:
        ref = exp.reference
        xr = ref.interpolate(result.nu)
        out["reference/x"] = xr
        out["reference/tip_m"] = mapped(ref.problem.model.tip, xr)
        out["reference/midpoint_m"] = mapped(ref.problem.model.midpoint, xr)
    return {k: np.asarray(v) for k, v in out.items()}


def run_attrs(result: RunResult) -> dict[str, dict]:
    """The attributes of every dataset :func:`run_arrays` returns: unit, columns, notes.

    Parameters
    ----------
    result : RunResult
        The run the datasets are of.

    Returns
    -------
    dict
        ``{"group/name": {"unit": …, "columns": […], …}}`` for every name of
        :func:`run_arrays`.
    """
    exp = result.experiment
    truth_names = list(exp.truth_model.state_names)
    filter_names = list(exp.filter_model.state_names)
    control = "1 (eps)" if exp.filter_model.kind == "dumbbell" else "A"

    def states(names, squared=False, **notes):
        return {"unit": state_unit(squared), "columns": names,
                "column_units": state_units(names, squared), **notes}

    def xyz(note):
        return {"unit": "m", "columns": XYZ_M, "note": note}

    attrs = {
        "time/nu": {"unit": "rad", "note": "true anomaly since the start"},
        "time/t_s": {"unit": "s", "note": "time since the start"},
        "time/step": {"unit": COUNT, "note": "filter step of each sample"},
        "truth/x": states(truth_names, note="true state"),
        "truth/tip_m": xyz("true position of the tip (subsatellite)"),
        "truth/midpoint_m": xyz("true position of the tether midpoint"),
        "control/u": {"unit": control, "note": "current applied over the step from the sample"},
        "control/u_ref": {"unit": control, "note": "the reference law's current"},
        "estimate/x": states(filter_names, note="the filter's estimate"),
        "estimate/p_diag": states(filter_names, squared=True,
                                  note="diagonal of the filter covariance"),
        "estimate/tip_m": xyz("estimated position of the tip"),
        "estimate/midpoint_m": xyz("estimated position of the tether midpoint"),
        "estimate/state_error": states(filter_names, note="estimate - truth on the angle branch "
                                       "nearest the truth (the truth resampled to the filter's "
                                       "n where they differ)"),
        "estimate/nees": {"unit": DIMENSIONLESS, "note": "normalised estimation error squared, "
                          "e^T P^-1 e (expected: nx)"},
        "measurements/y": {"unit": "N (tension rows), m (gps rows): see column_units",
                           "columns": list(exp.truth_model.measurement_names),
                           "column_units": [n.rsplit("_", 1)[1]
                                            for n in exp.truth_model.measurement_names],
                           "note": "measurement fused at the sample, NaN where none was"},
        "measurements/nis_step": {"unit": COUNT, "note": "filter step of each fused "
                                  "measurement"},
        "measurements/nis": {"unit": DIMENSIONLESS, "columns": list(result.nis_names),
                             "note": "normalised innovation squared of each fused "
                                     "measurement, per sensor and for all rows (expected: "
                                     "their number)"},
    }
    if exp.reference is not None:
        ref_names = list(exp.reference.problem.model.state_names)
        attrs["reference/x"] = states(ref_names, note="the reference orbit at the samples")
        attrs["reference/tip_m"] = xyz("the reference orbit's tip")
        attrs["reference/midpoint_m"] = xyz("the reference orbit's midpoint")
    return attrs


def save_run(result: RunResult, path: str | Path) -> Path:
    """Write ``result`` atomically to ``path``.

    Parameters
    ----------
    result : RunResult
        A finished (or diverged) run; its metrics are stored as attributes of /metrics.
    path : str or pathlib.Path
        The run file.

    Returns
    -------
    pathlib.Path
        ``path``.
    """
    exp = result.experiment
    sc = exp.scenario
    unit = "1 (eps)" if exp.filter_model.kind == "dumbbell" else "A"
    with atomic_h5(path, RUN_SCHEMA, sc.problem.text) as f:
        f.attrs["scenario"] = sc.text
        f.attrs["overrides"] = "\n".join(sc.overrides)
        f.attrs["backend"] = result.backend
        f.attrs["status"] = result.status
        for key, value in result.divergence.items():
            f.attrs[f"divergence_{key}"] = value
        f.attrs["scenario_name"] = sc.name
        f.attrs["mode"] = exp.mode
        f.attrs["control_unit"] = unit
        f.attrs["truth_n"] = exp.truth_model.n
        f.attrs["filter_n"] = exp.filter_model.n
        f.attrs["filter_enabled"] = bool(sc.filter.enabled)
        f.attrs["step_s"] = sc.filter.step_s
        f.attrs["measurement_interval_s"] = sc.filter.measurement_interval_s
        mark_frame(f)
        attrs = run_attrs(result)
        for name, data in run_arrays(result).items():
            # Sample series stay plain (they are short); state arrays are compressed.
            ds = f.create_dataset(name, data=data, **(_GZIP if data.ndim > 1 else {}))
            label(ds, **attrs[name])
        f["truth"].attrs["state_names"] = list(exp.truth_model.state_names)
        if sc.filter.enabled:
            f["estimate"].attrs["state_names"] = list(exp.filter_model.state_names)
        if exp.reference is not None:
            f["reference"].attrs["problem_name"] = exp.reference.problem.name
        g = f.create_group("metrics")
        for key, value in result.metrics.items():
            g.attrs[key] = value
    return Path(path)


@dataclass
class RunFile:
    """A run file read back: arrays by HDF5 path, root attributes and metrics.

    Attributes
    ----------
    path : pathlib.Path
        The file.
    attrs : dict
        Its root attributes (``scenario_name``, ``mode``, ``truth_n``, ``filter_n`` …).
    metrics : dict
        The run's metrics, in the units their keys name.
    data : dict of str to numpy.ndarray
        Every dataset by its HDF5 path (``"truth/x"``, ``"time/nu"`` …), also read as
        ``run["truth/x"]``.
    """

    path: Path
    attrs: dict
    metrics: dict
    data: dict

    def __getitem__(self, key: str) -> np.ndarray:
        return self.data[key]

    def __contains__(self, key: str) -> bool:
        return key in self.data


#: Members every run file has: (path, trailing shape); "truth" and "filter" stand for the
#: state width of truth_n or filter_n (4 n), None for any width. All share the first
#: dimension.
_RUN_MEMBERS = (("time/nu", ()), ("time/t_s", ()), ("truth/x", ("truth",)),
                ("truth/tip_m", (3,)), ("truth/midpoint_m", (3,)), ("control/u", ()),
                ("control/u_ref", ()))
#: Members a run with a filter has besides (files without ``filter_enabled``, written
#: before runs without a filter left them out, have them too).
_FILTER_MEMBERS = (("estimate/x", ("filter",)), ("estimate/p_diag", ("filter",)),
                   ("estimate/tip_m", (3,)), ("estimate/midpoint_m", (3,)))
_RUN_OPTIONAL = (("estimate/state_error", ("filter",)), ("measurements/y", (None,)),
                 ("reference/x", (None,)), ("reference/tip_m", (3,)),
                 ("reference/midpoint_m", (3,)))


def check_run_members(f, path) -> None:
    """Check a run file's attributes and every member's shape before anything is read.

    Parameters
    ----------
    f : h5py.File
        The open run file.
    path : str or pathlib.Path
        Its path (for messages).

    Raises
    ------
    FileFormatError
        Naming the attribute or member that is missing or does not fit.
    """
    from tetherocp.io import FileFormatError

    widths = {}
    for side in ("truth", "filter"):
        n = f.attrs.get(f"{side}_n")
        if not isinstance(n, int | np.integer) or not 1 <= int(n) <= 200:
            raise FileFormatError(f"{path}: attribute {side}_n = {n!r}; expected 1 to 200")
        widths[side] = 4 * int(n)
    for name in ("scenario_name", "mode"):
        if not isinstance(f.attrs.get(name), str):
            raise FileFormatError(f"{path}: missing attribute {name!r}")
    nu = f.get("time/nu")
    if nu is None or not hasattr(nu, "shape") or len(nu.shape) != 1:
        raise FileFormatError(f"{path}: missing dataset /time/nu")
    k = nu.shape[0]
    filtering = bool(f.attrs.get("filter_enabled", True))
    for members, required in ((_RUN_MEMBERS, True), (_FILTER_MEMBERS, filtering),
                              (_RUN_OPTIONAL, False)):
        for name, tail in members:
            ds = f.get(name)
            if ds is None and not required:
                continue
            want = (k, *(widths.get(t, t) for t in tail))
            shape = getattr(ds, "shape", None)
            if shape is None or len(shape) != len(want) or any(
                    w is not None and w != s for w, s in zip(want, shape, strict=True)) \
                    or ds.dtype.kind not in "fiu":
                raise FileFormatError(f"{path}: /{name} is missing or has shape {shape}; "
                                      f"expected {want} numbers")
    if not np.all(np.isfinite(nu[()])):
        raise FileFormatError(f"{path}: /time/nu holds non-finite values")
    # The fused measurements' series have a length of their own (files written before
    # they were recorded have neither).
    steps, nis = f.get("measurements/nis_step"), f.get("measurements/nis")
    if (steps is None) != (nis is None):
        raise FileFormatError(f"{path}: /measurements/nis_step and /measurements/nis come "
                              "together")
    if nis is not None:
        s_shape, n_shape = getattr(steps, "shape", None), getattr(nis, "shape", None)
        if s_shape is None or n_shape is None or len(s_shape) != 1 or len(n_shape) != 2 \
                or n_shape[0] != s_shape[0] or nis.dtype.kind not in "fiu" \
                or steps.dtype.kind not in "iu":
            raise FileFormatError(f"{path}: /measurements/nis has shape {n_shape} for "
                                  f"/measurements/nis_step of shape {s_shape}; expected "
                                  "(m, columns) and (m,) numbers")


def load_run(path: str | Path) -> RunFile:
    """Read every dataset of a run file into memory (after :func:`check_run_members`).

    Parameters
    ----------
    path : str or pathlib.Path
        A run file.

    Returns
    -------
    RunFile
        Its arrays, attributes and metrics.
    """
    data: dict[str, np.ndarray] = {}
    with open_h5(path, "tetherocp.run") as f:
        check_run_members(f, path)
        attrs = dict(f.attrs)
        metrics = dict(f["metrics"].attrs) if "metrics" in f else {}

        def visit(name, obj):
            if hasattr(obj, "shape"):
                data[name] = obj[()]

        f.visititems(visit)
    return RunFile(Path(path), attrs, metrics, data)
