"""Summaries and figures of sweep results files (``tetherocp show`` / ``tetherocp plot``)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from tetherocp.sweep.store import SweepResults, load_results

#: Metrics a summary lists first, when the sweep has them.
_MAIN_METRICS = (
    "tip_error_mean_m", "midpoint_error_mean_m", "theta_error_mean_deg", "phi_error_mean_deg",
    "within_99_bounds", "tip_deviation_final_m", "current_convergence_orbits", "fallbacks",
    "max_multiplier", "in_plane_deg", "out_of_plane_deg", "iterations", "solve_seconds",
    "wall_seconds",
)
_LABELS = {
    "sensors.tension_std_N": "tension noise σ, N",
    "orbit.inclination_deg": "inclination, deg",
    "current.mean_eps": "mean current ε̄ (dimensionless)",
    "current.mean_A": "mean current, A",
    "current.amplitude_eps": "current amplitude ε̄ (dimensionless)",
    "current.amplitude_A": "current amplitude, A",
    "control.k1": "gain k1 (dimensionless)",
    "control.k2": "gain k2 (dimensionless)",
    "filter.segments": "filter segments n (count)",
    "tip_error_mean_m": "mean tip error, m",
    "midpoint_error_mean_m": "mean midpoint error, m",
    "theta_error_mean_deg": "mean |θ error|, deg",
    "phi_error_mean_deg": "mean |φ error|, deg",
    "within_99_bounds": "fraction within 99 % bounds (0 to 1)",
    "tip_deviation_final_m": "final tip deviation from reference, m",
    "current_convergence_orbits": "current convergence, orbits",
    "max_multiplier": "max |μ| (dimensionless)",
    "in_plane_deg": "in-plane amplitude, deg",
    "out_of_plane_deg": "out-of-plane amplitude, deg",
}


def _label(key: str) -> str:
    from tetherocp.plots import _key_label

    return _LABELS.get(key, _key_label(key))


def _fmt(v) -> str:
    if isinstance(v, float | np.floating):
        return f"{v:.6g}"
    return str(v)


def _axis_text(key: str, values: np.ndarray) -> str:
    vals = list(values)
    if len(vals) <= 6:
        shown = ", ".join(_fmt(v) for v in vals)
    else:
        shown = f"{_fmt(vals[0])}, {_fmt(vals[1])}, …, {_fmt(vals[-1])}"
    return f"{key}: {len(vals)} value{'s' if len(vals) != 1 else ''} ({shown})"


def _results(path: str | Path | SweepResults) -> SweepResults:
    """A sweep file's results, read unless the caller has read them already."""
    return path if isinstance(path, SweepResults) else load_results(path)


def summary_text(path: str | Path | SweepResults) -> str:
    """The text :func:`show_sweep` prints.

    Parameters
    ----------
    path : str, pathlib.Path or SweepResults
        A ``tetherocp.sweep`` HDF5 file (finished or not), or its results already read.

    Returns
    -------
    str
        The summary, several lines without a final newline.
    """
    res = _results(path)
    a = res.attrs
    lines = []
    state = "complete" if bool(a.get("complete")) else \
        "incomplete (running, or interrupted: complete it with tetherocp sweep --resume)"
    what = "stability chart" if res.kind == "stability" else "runs"
    lines.append(f"{res.path}: sweep {a.get('sweep_name')} ({a.get('schema')}), {what}, "
                 f"{a.get('combine')} of {res.n_total}: {state}")
    if a.get("description"):
        lines.append(f"  {a['description']}")
    lines.append(f"  sweep file: {a.get('sweep_source')}")
    for key, values in res.axes.items():
        lines.append(f"  axis {_axis_text(key, values)}")
    overrides = json.loads(str(a.get("overrides", "[]")))
    if overrides:
        lines.append("  overrides: " + ", ".join(f"{k} = {_fmt(v)}" for k, v in overrides))
    ok = res.ok
    n_ok, n_failed = int(ok.sum()), res.n_failed
    line = (f"  {res.n_done} of {res.n_total} {'points' if res.kind == 'stability' else 'runs'} "
            f"done: {n_ok} ok, {n_failed} failed")
    stable = res.table["stable"]
    if np.any(np.isfinite(stable)):
        known = np.isfinite(stable)
        line += f"; stable {int(np.sum(stable[known] == 1.0))} of {int(known.sum())}"
        if res.kind == "runs":
            line += f" (tip deviation < {float(a.get('stable_threshold_m')):g} m)"
    lines.append(line)
    if n_failed:
        lines.append("  failures:")
        bad = np.flatnonzero(~ok)
        for i in bad[:5]:
            where = ", ".join(f"{k} = {_fmt(v[i])}" for k, v in res.values.items())
            lines.append(f"    run {int(res.table['index'][i])} ({where}): {res.table['error'][i]}")
        if bad.size > 5:
            lines.append(f"    … and {bad.size - 5} more")
    names = [m for m in _MAIN_METRICS if m in res.metrics]
    names += sorted(m for m in res.metrics if m not in names)
    if n_ok and names:
        lines.append(f"  metrics over the {n_ok} finished runs:")
        width = max(len(n) for n in names)
        lines.append(f"    {'':{width}}  {'mean':>11} {'std':>11} {'min':>11} {'median':>11} "
                     f"{'max':>11}")
        for name in names:
            v = res.metrics[name][ok]
            v = v[np.isfinite(v)]
            if v.size == 0:
                continue
            lines.append(f"    {name:{width}}  {np.mean(v):11.5g} {np.std(v):11.5g} "
                         f"{np.min(v):11.5g} {np.median(v):11.5g} {np.max(v):11.5g}")
    wall = res.table["wall_seconds"]
    if wall.size:
        workers = len(set(res.table["worker"]))
        lines.append(f"  task time: {np.nansum(wall):.1f} s in total, {np.nanmean(wall):.2f} s per "
                     f"{'row point' if res.kind == 'stability' else 'run'}, on {workers} worker "
                     "process(es)")
    if res.kind == "stability" and res.grid:
        lines.extend(_grid_text(res))
    return "\n".join(lines)


def _grid_text(res: SweepResults) -> list[str]:
    keys = list(res.axes)
    mu = res.grid["max_multiplier"]
    rows = res.axes[keys[0]] if len(keys) == 2 else np.array([""])
    cols = res.axes[keys[-1]]
    out = [f"  max |μ| (rows: {keys[0] if len(keys) == 2 else '-'}; columns: {keys[-1]}):"]
    out.append("    " + " " * 10 + "".join(f"{_fmt(c):>10}" for c in cols))
    for r, row in zip(rows, mu, strict=True):
        cells = "".join(f"{v:10.4f}" if np.isfinite(v) else f"{'—':>10}" for v in row)
        out.append(f"    {_fmt(r):>10}" + cells)
    return out


def show_sweep(path: str | Path | SweepResults, file=None) -> None:
    """Print a summary of a sweep results file: axes, runs done and failed, metric
    statistics (and the max ``|μ|`` grid of a stability chart).

    Parameters
    ----------
    path : str, pathlib.Path or SweepResults
        A ``tetherocp.sweep`` HDF5 file (finished or not), or its results already read.
    file : file-like, optional
        Where to print (default: standard output).
    """
    print(summary_text(path), file=file or sys.stdout)


# -- figures ---------------------------------------------------------------------------------
def plot_sweep(path: str | Path | SweepResults, out_png: str | Path) -> Path:
    """Draw the standard figure of a sweep results file.

    * a stability chart: contours of max ``|μ|`` and of the in-plane and out-of-plane
      amplitudes over the grid (failed points marked ×, stable ones ○);
    * a sweep with a numeric axis other than ``run.seed`` (e.g. the tension noise σ): the
      metrics against that axis, like the paper's Fig. 6 (mean over the other axes, with
      their spread), one line per value of a second such axis;
    * otherwise (seeds only: a Monte Carlo): histograms of the main metrics.

    Parameters
    ----------
    path : str, pathlib.Path or SweepResults
        A ``tetherocp.sweep`` HDF5 file, or its results already read.
    out_png : str or pathlib.Path
        Output PNG.

    Returns
    -------
    pathlib.Path
        ``out_png``.
    """
    res = _results(path)
    if res.kind == "stability":
        return _plot_chart(res, out_png)
    x_axes = [k for k, v in res.axes.items()
              if k != "run.seed" and v.dtype.kind in "iuf" and v.size > 1]
    if "sensors.tension_std_N" in x_axes:
        x_axes.remove("sensors.tension_std_N")
        x_axes.insert(0, "sensors.tension_std_N")
    if x_axes:
        return _plot_versus(res, x_axes, out_png)
    return _plot_histograms(res, out_png)


def _title(res: SweepResults) -> str:
    a = res.attrs
    return (f"sweep {a.get('sweep_name')}: {res.n_done} of {res.n_total} runs, "
            f"{res.n_failed} failed")


def _plot_versus(res: SweepResults, x_axes: list[str], out_png) -> Path:
    from tetherocp.plots import legend_outside, plt, save

    xkey = x_axes[0]
    skey = x_axes[1] if len(x_axes) > 1 else None
    ok = res.ok
    x = res.values[xkey].astype(float)
    series = [None] if skey is None else list(res.axes[skey])[:8]
    panels = []
    if "tip_error_mean_m" in res.metrics:
        panels.append(("position error, m", ["tip_error_mean_m", "midpoint_error_mean_m"]))
    cart = [f"tip_{c}_error_std" for c in ("x", "y", "z", "dx", "dy", "dz")]
    if all(c in res.metrics for c in cart):
        panels.append(("std of tip error (nondimensional)", cart))
    if "theta_error_mean_deg" in res.metrics:
        panels.append(("mean |angle error|, deg", ["theta_error_mean_deg", "phi_error_mean_deg"]))
    if "tip_deviation_final_m" in res.metrics and np.nanmax(
            np.abs(res.metrics["tip_deviation_final_m"]), initial=0.0) > 0:
        panels.append(("final tip deviation from reference, m", ["tip_deviation_final_m"]))
    if "current_convergence_orbits" in res.metrics:
        panels.append(("current convergence, orbits", ["current_convergence_orbits"]))
    panels.append(("fraction of runs (0 to 1)", ["__failed", "__stable"]))
    panels = panels[:6]
    ncol = 2 if len(panels) > 1 else 1
    nrow = (len(panels) + ncol - 1) // ncol
    fig, axs = plt.subplots(nrow, ncol, figsize=(6 * ncol, 4.2 * nrow), squeeze=False,
                            layout="constrained")
    xs = np.unique(x)
    for ax, (ylabel, names) in zip(axs.flat, panels, strict=False):
        for s_i, s in enumerate(series):
            sel_s = np.ones_like(ok) if skey is None else res.values[skey] == s
            for n_i, name in enumerate(names):
                means, lo, hi = [], [], []
                for xv in xs:
                    sel = sel_s & (x == xv)
                    if name == "__failed":
                        v = np.array([np.mean(~ok[sel])]) if sel.any() else np.array([np.nan])
                    elif name == "__stable":
                        st = res.table["stable"][sel]
                        v = np.array([np.mean(st[np.isfinite(st)])]) if np.isfinite(st).any() \
                            else np.array([np.nan])
                    else:
                        v = res.metrics[name][sel & ok]
                        v = v[np.isfinite(v)]
                    means.append(np.mean(v) if v.size else np.nan)
                    lo.append(np.min(v) if v.size else np.nan)
                    hi.append(np.max(v) if v.size else np.nan)
                label = {"__failed": "failed", "__stable": "stable"}.get(name, _short(name))
                if skey is not None:
                    label += f", {skey.split('.')[-1]} = {_fmt(s)}"
                style = ["-", "--", ":", "-."][s_i % 4]
                line, = ax.plot(xs, means, style, marker="o", ms=3, lw=1.2, label=label,
                                color=f"C{n_i}" if skey is None else f"C{s_i}")
                if np.any(np.array(hi) > np.array(lo)):
                    ax.fill_between(xs, lo, hi, color=line.get_color(), alpha=0.15, lw=0)
        ax.set_xlabel(_label(xkey))
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
        legend_outside(ax, ncol=3)
    for ax in list(axs.flat)[len(panels):]:
        ax.set_visible(False)
    spread = "; bands: min–max over the other axes" if res.n_done > xs.size else ""
    fig.suptitle(_title(res) + spread, fontsize=10)
    return save(fig, out_png)


def _short(name: str) -> str:
    return {"tip_error_mean_m": "tip", "midpoint_error_mean_m": "midpoint",
            "theta_error_mean_deg": "θ (in-plane)", "phi_error_mean_deg": "φ (out-of-plane)",
            }.get(name, name.removeprefix("tip_").removesuffix("_error_std")
                  if name.endswith("_error_std") else name)


def _plot_histograms(res: SweepResults, out_png) -> Path:
    from tetherocp.plots import legend_outside, plt, save

    ok = res.ok
    names = [m for m in ("tip_error_mean_m", "midpoint_error_mean_m", "theta_error_mean_deg",
                         "phi_error_mean_deg", "within_99_bounds", "tip_deviation_final_m",
                         "current_convergence_orbits") if m in res.metrics]
    names = [n for n in names if np.any(np.isfinite(res.metrics[n][ok]))][:6] or ["wall_seconds"]
    ncol = min(3, len(names))
    nrow = (len(names) + ncol - 1) // ncol
    fig, axs = plt.subplots(nrow, ncol, figsize=(4.5 * ncol, 3.8 * nrow), squeeze=False,
                            layout="constrained")
    for ax, name in zip(axs.flat, names, strict=False):
        v = res.metrics[name][ok] if name in res.metrics else res.table[name][ok]
        v = v[np.isfinite(v)]
        ax.hist(v, bins=max(5, min(30, int(np.sqrt(max(v.size, 1))) * 2)), color="C0", alpha=0.8)
        if v.size:
            ax.axvline(np.mean(v), color="k", lw=1, ls="--", label=f"mean {np.mean(v):.4g}")
            legend_outside(ax, ncol=1)
        ax.set_xlabel(_label(name))
        ax.set_ylabel("runs (count)")
        ax.grid(True, alpha=0.3)
    for ax in list(axs.flat)[len(names):]:
        ax.set_visible(False)
    stable = res.table["stable"]
    extra = ""
    if np.isfinite(stable).any():
        extra = f", stable {int(np.sum(stable == 1.0))} of {int(np.isfinite(stable).sum())}"
    fig.suptitle(_title(res) + extra, fontsize=10)
    return save(fig, out_png)


def _plot_chart(res: SweepResults, out_png) -> Path:
    from tetherocp.plots import legend_outside, plt, save

    keys = list(res.axes)
    names = [("max_multiplier", "max |μ| (dimensionless)"),
             ("in_plane_deg", "in-plane amplitude, deg"),
             ("out_of_plane_deg", "out-of-plane amplitude, deg")]
    fig, axs = plt.subplots(1, 3, figsize=(16, 5.0), layout="constrained")
    if len(keys) == 1:
        x = res.axes[keys[0]].astype(float)
        for ax, (name, label) in zip(axs, names, strict=True):
            ax.plot(x, res.grid[name][0], "o-", ms=3)
            ax.set_xlabel(_label(keys[0]))
            ax.set_ylabel(label)
            ax.grid(True, alpha=0.3)
    else:
        rows = res.axes[keys[0]].astype(float)
        cols = res.axes[keys[1]].astype(float)
        cc, rr = np.meshgrid(cols, rows)
        failed = ~np.isfinite(res.grid["max_multiplier"])
        stable = res.grid["stable"] == 1.0
        for ax, (name, label) in zip(axs, names, strict=True):
            z = np.ma.masked_invalid(res.grid[name])
            if z.count() >= 4 and min(z.shape) >= 2 and np.ptp(z.compressed()) > 0:
                cs = ax.contourf(cc, rr, z, levels=14, cmap="viridis")
                fig.colorbar(cs, ax=ax, label=label)
                if name == "max_multiplier" and np.nanmin(z) < 1.05 < np.nanmax(z):
                    # Where the largest multiplier leaves the unit circle by 5 %.
                    line = ax.contour(cc, rr, z, levels=[1.05], colors="w", linewidths=1.2)
                    ax.clabel(line, fmt="|μ| = %.2f", fontsize=7)
            else:
                mesh = ax.pcolormesh(cc, rr, z, shading="nearest", cmap="viridis")
                fig.colorbar(mesh, ax=ax, label=label)
            if failed.any():
                ax.plot(cc[failed], rr[failed], "rx", ms=6, label="no orbit")
            if name == "max_multiplier" and stable.any():
                ax.plot(cc[stable], rr[stable], "o", mfc="none", mec="w", ms=5)
                # white circles on the chart; the legend's background is white
                ax.plot([], [], "o", mfc="none", mec="k", ms=5, label="stable: |μ| ≤ 1 + 1e-6")
            ax.set_xlabel(_label(keys[1]))
            ax.set_ylabel(_label(keys[0]))
            if failed.any() or (name == "max_multiplier" and stable.any()):
                legend_outside(ax, ncol=2)
            else:
                ax.set_title(label, fontsize=10)
    fig.suptitle(f"stability chart {res.attrs.get('sweep_name')}: {res.n_done} of "
                 f"{res.n_total} points, {res.n_failed} without an orbit", fontsize=10)
    return save(fig, out_png)
