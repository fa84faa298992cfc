"""Figures, drawn with matplotlib's non-interactive Agg back end and saved to files."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def save(fig, path: str | Path) -> Path:
    """Save ``fig`` to ``path`` atomically (parent folders created) and close it.

    The figure goes to a temporary name first (:func:`tetherocp.io.atomic_path`), so an
    interrupted run leaves the previous figure, never an empty or partial one. The format
    follows the suffix of ``path`` (PNG when it has none).

    Parameters
    ----------
    fig : matplotlib.figure.Figure
        The figure (closed afterwards, also on failure).
    path : str or pathlib.Path
        Output file.

    Returns
    -------
    pathlib.Path
        ``path``.
    """
    from tetherocp.io import atomic_path

    path = Path(path)
    fmt = path.suffix.lstrip(".").lower() or "png"
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=120, bbox_inches="tight", format=fmt)
    finally:
        plt.close(fig)
    return path


#: One colour per Cartesian component in every run figure: truth, estimate and reference of
#: a component share it (solid, dashed, dotted), so each estimate sits on its own truth.
COMPONENT_COLORS = {"x": "C2", "y": "C0", "z": "C1", "norm": "k"}


def legend_outside(ax, ncol: int = 4) -> None:
    """The legend of ``ax`` in a row above the axes, outside the data.

    Parameters
    ----------
    ax : matplotlib.axes.Axes
        Axes whose lines carry labels.
    ncol : int
        Entries per row.
    """
    ax.legend(loc="lower left", bbox_to_anchor=(0.0, 1.01), ncol=ncol, fontsize=7,
              frameon=False, borderaxespad=0.0, handlelength=2.4, columnspacing=1.2)


def _current_label(dumbbell: bool) -> str:
    return "current ε̄ (dimensionless)" if dumbbell else "current, A"


def plot_orbit(orbit, path, samples: int = 400) -> Path:
    """A periodic orbit in the orbital frame (like the paper's Figs. 4 and 9).

    Panels: the tip path and tether shapes in the orbital plane (x radial, y along-track)
    and across it (z), the libration angles of the tip line and the current, over one orbit.

    Parameters
    ----------
    orbit : tetherocp.periodic.PeriodicOrbit
        The orbit.
    path : str or pathlib.Path
        Output figure.
    samples : int
        Points over one orbit for the interpolated curves.

    Returns
    -------
    pathlib.Path
        ``path``.
    """
    model = orbit.problem.model
    nu = np.linspace(0.0, 2 * np.pi, samples)
    xs = orbit.interpolate(nu)
    # map() stacks each sample's 3 × (n+1) block side by side: 3 × (samples·(n+1)).
    pos = np.asarray(model.positions.map(samples)(xs.T))
    pos = pos.reshape(3, samples, model.n + 1) / 1e3  # km
    lib = np.asarray(model.libration.map(samples)(xs.T)).T
    fig, axes = plt.subplots(2, 2, figsize=(10, 8.5), layout="constrained")
    ax = axes[0, 0]
    for j in range(0, samples, samples // 8):
        ax.plot(pos[1, j], pos[0, j], color="0.6", lw=0.8, marker="." if model.n > 1 else None,
                label="tether, 8 instants" if j == 0 else None)
    ax.plot(pos[1, :, 0], pos[0, :, 0], lw=1.2, label="tip")
    if model.n > 1:
        mid = np.asarray(model.midpoint.map(samples)(xs.T)).T / 1e3
        ax.plot(mid[:, 1], mid[:, 0], lw=1.0, label="midpoint")
    ax.set_xlabel("y (along-track), km")
    ax.set_ylabel("x (radial), km")
    ax.set_aspect("equal", adjustable="datalim")
    legend_outside(ax, ncol=3)
    ax = axes[0, 1]
    for j in range(0, samples, samples // 8):
        ax.plot(pos[2, j], pos[0, j], color="0.6", lw=0.8)
    ax.plot(pos[2, :, 0], pos[0, :, 0], lw=1.2)
    ax.set_xlabel("z (orbit normal), km")
    ax.set_ylabel("x (radial), km")
    ax.set_aspect("equal", adjustable="datalim")
    ax = axes[1, 0]
    ax.plot(nu, np.degrees(lib[:, 0]), label="θ (in-plane)")
    ax.plot(nu, np.degrees(lib[:, 1]), label="φ (out-of-plane)")
    ax.set_xlabel("true anomaly ν, rad")
    ax.set_ylabel("tip-line angle, deg")
    legend_outside(ax, ncol=2)
    ax = axes[1, 1]
    law = orbit.problem.current
    ax.plot(nu, law.values(nu), label="current law")
    ax.set_xlabel("true anomaly ν, rad")
    ax.set_ylabel(_current_label(orbit.problem.kind == "dumbbell"))
    legend_outside(ax, ncol=1)
    for a in axes.ravel():
        a.grid(alpha=0.3)
    mu = orbit.max_multiplier if orbit.stability else float("nan")
    fig.suptitle(f"{orbit.problem.name}: periodic orbit, N = {orbit.nodes - 1}, max |μ| = "
                 f"{mu:.4g}\norbital (Hill) frame at the main satellite: x radial, "
                 "y along-track, z orbit normal", fontsize=11)
    return save(fig, path)


def _tip_line_angles_deg(tip: np.ndarray) -> np.ndarray:
    """θ (in-plane) and φ (out-of-plane) of the line to the tip, deg, from its position:
    the tip is along e(θ, φ) = (cos θ cos φ, sin θ cos φ, sin φ)."""
    r = np.linalg.norm(tip, axis=1)
    return np.degrees(np.column_stack([np.arctan2(tip[:, 1], tip[:, 0]),
                                       np.arcsin(np.clip(tip[:, 2] / r, -1.0, 1.0))]))


def plot_run(run, path) -> Path:
    """Standard figure of a run file.

    Rows: (1) the tip's and the midpoint's along-track (y) and orbit-normal (z) positions,
    truth solid, estimate dashed, reference dotted, in one colour per component; (2) the
    estimation errors with their norm (without a filter: the distance from the reference);
    (3) the errors of segment 1's angles with the filter's 99 % bounds (without a filter:
    the tip-line angles, truth against reference), and the current, applied and reference.
    Legends sit above their panels, outside the data; a panel with nothing to show is left
    out rather than drawn empty.

    Parameters
    ----------
    run : tetherocp.simulation.runfile.RunFile
        A run file, as :func:`~tetherocp.simulation.runfile.load_run` reads it.
    path : str or pathlib.Path
        Output figure.

    Returns
    -------
    pathlib.Path
        ``path``.
    """
    orbits = run["time/nu"] / (2 * np.pi)
    has_est = "estimate/tip_m" in run and bool(np.isfinite(run["estimate/tip_m"]).any())
    has_ref = "reference/tip_m" in run
    fig, axes = plt.subplots(3, 2, figsize=(11, 11), sharex=True, layout="constrained")
    for col, (key, label) in enumerate((("tip_m", "tip"), ("midpoint_m", "midpoint"))):
        true = run[f"truth/{key}"]
        est = run[f"estimate/{key}"] if has_est else None
        ref = run[f"reference/{key}"] if has_ref else None
        ax = axes[0, col]
        for i, name in ((1, "y"), (2, "z")):
            c = COMPONENT_COLORS[name]
            ax.plot(orbits, true[:, i], color=c, lw=1.0, label=f"{name} truth")
            if est is not None:
                ax.plot(orbits, est[:, i], "--", color=c, lw=1.0, label=f"{name} estimate")
            if ref is not None:
                ax.plot(orbits, ref[:, i], ":", color=c, lw=1.2, alpha=0.8,
                        label=f"{name} reference")
        ax.set_ylabel(f"{label} position, m")
        legend_outside(ax, ncol=3 if est is not None and ref is not None else 4)
        ax = axes[1, col]
        if est is not None:
            err, what = est - true, "error (estimate − truth)"
        elif ref is not None:
            err, what = true - ref, "truth − reference"
        else:
            ax.set_visible(False)
            continue
        for i, name in enumerate("xyz"):
            ax.plot(orbits, err[:, i], lw=0.8, color=COMPONENT_COLORS[name], label=name)
        ax.plot(orbits, np.linalg.norm(err, axis=1), color=COMPONENT_COLORS["norm"], lw=0.9,
                label="|error|" if est is not None else "distance")
        if est is not None and len(err) > 10:
            scale = np.nanpercentile(np.abs(err[len(err) // 5 :]), 99.5)
            if np.isfinite(scale) and scale > 0:
                ax.set_ylim(-3 * scale, 3 * scale)
        ax.set_ylabel(f"{label} {what}, m")
        legend_outside(ax)
    ax = axes[2, 0]
    if "estimate/state_error" in run and np.isfinite(run["estimate/state_error"]).any():
        err, pd = run["estimate/state_error"], run["estimate/p_diag"]
        n = err.shape[1] // 4
        bound = 2.5758 * np.sqrt(pd)
        for j, name, c in ((0, "θ", "C0"), (n, "φ", "C1")):
            ax.plot(orbits, np.degrees(err[:, j]), lw=0.8, color=c, label=f"{name} error")
            ax.plot(orbits, np.degrees(bound[:, j]), "--", lw=0.7, color=c,
                    label=f"{name} 99 % bound")
            ax.plot(orbits, -np.degrees(bound[:, j]), "--", lw=0.7, color=c)
        ax.set_ylabel("segment 1 angle error, deg" if n > 1 else "angle error, deg")
        b = np.degrees(bound[len(bound) // 5 :, [0, n]])
        lim = 2 * np.nanpercentile(b, 99) if b.size else 1.0
        if np.isfinite(lim) and lim > 0:
            ax.set_ylim(-lim, lim)
    else:
        # No filter: how the tip line swings, against the reference when there is one.
        ang = _tip_line_angles_deg(run["truth/tip_m"])
        ref_ang = _tip_line_angles_deg(run["reference/tip_m"]) if has_ref else None
        for j, name, c in ((0, "θ (in-plane)", "C0"), (1, "φ (out-of-plane)", "C1")):
            ax.plot(orbits, ang[:, j], lw=0.9, color=c, label=f"{name} truth")
            if ref_ang is not None:
                ax.plot(orbits, ref_ang[:, j], ":", lw=1.2, color=c, label=f"{name} reference")
        ax.set_ylabel("tip-line angle, deg")
    legend_outside(ax, ncol=2)
    ax.set_xlabel("time, orbits")
    ax = axes[2, 1]
    ax.plot(orbits, run["control/u"], lw=0.8, color="C0", label="applied")
    ax.plot(orbits, run["control/u_ref"], "--", lw=0.9, color="k", label="reference law")
    ax.set_ylabel(_current_label(run.attrs.get("control_unit") == "1 (eps)"))
    ax.set_xlabel("time, orbits")
    legend_outside(ax, ncol=2)
    for a in axes.ravel():
        a.grid(alpha=0.3)
    mode = {"open": "open loop", "exact": "feedback on the true state",
            "filtered": "feedback on the estimate"}.get(run.attrs.get("mode", ""), "")
    fig.suptitle(f"{run.attrs.get('scenario_name', '')} ({mode}"
                 f"{'' if has_est else ', no filter'})\norbital frame: x radial, "
                 "y along-track, z orbit normal", fontsize=11)
    return save(fig, path)


def _key_label(key: str) -> str:
    """An axis label for a settings key or metric, with the unit its name ends with."""
    from tetherocp.h5attrs import unit_of_name

    unit = unit_of_name(key, default="")
    if not unit:
        return f"{key} (dimensionless)"
    return f"{key}, {'dimensionless' if unit == '1' else unit}"


def plot_branch(branch, path) -> Path:
    """max |μ| and libration amplitudes against the continuation parameter, with events.

    Parameters
    ----------
    branch : tetherocp.periodic.continuation.Branch
        The branch.
    path : str or pathlib.Path
        Output figure.

    Returns
    -------
    pathlib.Path
        ``path``.
    """
    values = branch.values
    fig, axes = plt.subplots(2, 1, figsize=(7, 7.5), sharex=True, layout="constrained")
    axes[0].plot(values, branch.max_moduli, marker=".", label="max |μ| of the point")
    axes[0].axhline(1.0, color="0.5", lw=0.8, ls="--", label="|μ| = 1 (stability boundary)")
    axes[0].set_ylabel("largest Floquet multiplier |μ| (dimensionless)")
    axes[1].plot(values, [p.amplitude_in_deg for p in branch.points], marker=".",
                 color="C0", label="in-plane θ")
    axes[1].plot(values, [p.amplitude_out_deg for p in branch.points], marker=".",
                 color="C1", label="out-of-plane φ")
    axes[1].set_ylabel("tip-line amplitude, deg")
    axes[1].set_xlabel(_key_label(branch.key))
    legend_outside(axes[1], ncol=2)
    for ev in branch.events:
        for ax in axes:
            ax.axvline(ev.value, color="r" if ev.kind == "stability" else "k", lw=0.8, ls=":")
        axes[0].annotate(ev.kind, (ev.value, 1.0), fontsize=7, rotation=90, va="bottom")
    if branch.events:
        axes[0].plot([], [], color="r", lw=0.8, ls=":", label="stability change")
    legend_outside(axes[0], ncol=3)
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.suptitle(f"{branch.problem.name}: branch in {branch.key} ({branch.method})")
    return save(fig, path)


def plot_optimum(orbit, path, samples: int = 400) -> Path:
    """An optimal periodic orbit: current, tip-line angles and force along the orbit.

    Parameters
    ----------
    orbit : tetherocp.periodic.optimal.OptimalOrbit
        The optimum (its problem carries the optimal law and the ``[optimize]`` table).
    path : str or pathlib.Path
        Output figure.
    samples : int
        Points over one orbit for the interpolated curves.

    Returns
    -------
    pathlib.Path
        ``path``.
    """
    problem, opt = orbit.problem, orbit.optimum
    model = problem.model
    nu = np.linspace(0.0, 2 * np.pi, samples)
    xs = orbit.interpolate(nu)
    lib = np.asarray(model.libration.map(samples)(xs.T)).T
    pos = np.asarray(model.positions.map(samples)(xs.T)).reshape(3, samples, model.n + 1) / 1e3
    settings = problem.optimize or {}
    unit = _current_label(problem.kind == "dumbbell")
    fig, axes = plt.subplots(2, 2, figsize=(10, 8.5), layout="constrained")
    ax = axes[0, 0]
    ax.plot(nu, problem.current.values(nu), label="stored Fourier law")
    ax.plot(orbit.nu, orbit.current, ".", ms=3, label="optimum at the nodes")
    lo, hi = problem.current.limits
    for v in (lo, hi):
        if np.isfinite(v):
            ax.axhline(v, color="0.5", ls="--", lw=0.8)
    if np.isfinite(lo) or np.isfinite(hi):
        ax.plot([], [], color="0.5", ls="--", lw=0.8, label="current limits")
    ax.set_ylabel(unit)
    legend_outside(ax, ncol=3)
    ax = axes[0, 1]
    ax.plot(nu, np.degrees(lib[:, 0]), label="θ (in-plane)")
    ax.plot(nu, np.degrees(lib[:, 1]), label="φ (out-of-plane)")
    for key, color in (("theta_max_deg", "C0"), ("phi_max_deg", "C1")):
        if key in settings:
            for sign in (-1, 1):
                ax.axhline(sign * settings[key], color=color, ls="--", lw=0.8)
    if "theta_max_deg" in settings or "phi_max_deg" in settings:
        ax.plot([], [], color="0.3", ls="--", lw=0.8, label="bounds (dashed)")
    ax.set_ylabel("tip-line angle, deg")
    legend_outside(ax, ncol=3)
    ax = axes[1, 0]
    ax.plot(orbit.nu, opt.force_N[:, 1], label="along-track F_y")
    ax.plot(orbit.nu, opt.force_N[:, 0], lw=0.8, label="radial F_x")
    ax.plot(orbit.nu, opt.force_N[:, 2], lw=0.8, label="normal F_z")
    ax.axhline(opt.mean_force_N, color="k", ls=":", lw=1.0,
               label=f"mean F_y = {opt.mean_force_N:.4g} N")
    ax.set_ylabel("electrodynamic force, N (F_y < 0: deorbit)")
    legend_outside(ax, ncol=2)
    for a in axes.ravel()[:3]:
        a.set_xlabel("true anomaly ν, rad")
    ax = axes[1, 1]
    for j in range(0, samples, samples // 8):
        ax.plot(pos[1, j], pos[0, j], color="0.6", lw=0.8, marker="." if model.n > 1 else None)
    ax.plot(pos[1, :, 0], pos[0, :, 0], lw=1.2, label="tip")
    ax.set_xlabel("y (along-track), km")
    ax.set_ylabel("x (radial), km")
    ax.set_aspect("equal", adjustable="datalim")
    legend_outside(ax, ncol=1)
    for a in axes.ravel():
        a.grid(alpha=0.3)
    mu = orbit.max_multiplier if orbit.stability else float("nan")
    value_unit = "deg" if opt.objective == "libration" else "N"
    fig.suptitle(f"{problem.name}: optimum ({opt.objective} = {opt.objective_value:.4g} "
                 f"{value_unit}), N = {orbit.nodes - 1}, max |μ| = {mu:.4g}\norbital frame: "
                 "x radial, y along-track, z orbit normal", fontsize=11)
    return save(fig, path)
