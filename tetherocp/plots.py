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


def plot_orbit(orbit, path, samples: int = 400) -> Path:
    """A periodic orbit in the orbital frame (like the paper's Figs. 4 and 9).

    Panels: the tip path and tether shapes in the orbital plane (x radial, y along-track)
    and across it (z), the libration angles of the tip line and the current, over one orbit.
    """
    model = orbit.problem.model
    nu = np.linspace(0.0, 2 * np.pi, samples)
    xs = orbit.interpolate(nu)
    # map() stacks each sample's 3 × (n+1) block side by side: 3 × (samples·(n+1)).
    pos = np.asarray(model.positions.map(samples)(xs.T))
    pos = pos.reshape(3, samples, model.n + 1) / 1e3  # km
    lib = np.asarray(model.libration.map(samples)(xs.T)).T
    fig, axes = plt.subplots(2, 2, figsize=(10, 8))
    ax = axes[0, 0]
    for j in range(0, samples, samples // 8):
        ax.plot(pos[1, j], pos[0, j], color="0.6", lw=0.8, marker="." if model.n > 1 else None)
    ax.plot(pos[1, :, 0], pos[0, :, 0], lw=1.2, label="tip")
    if model.n > 1:
        mid = np.asarray(model.midpoint.map(samples)(xs.T)).T / 1e3
        ax.plot(mid[:, 1], mid[:, 0], lw=1.0, label="midpoint")
    ax.set_xlabel("y (along-track), km")
    ax.set_ylabel("x (radial), km")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend()
    ax.set_title("orbital plane")
    ax = axes[0, 1]
    for j in range(0, samples, samples // 8):
        ax.plot(pos[2, j], pos[0, j], color="0.6", lw=0.8)
    ax.plot(pos[2, :, 0], pos[0, :, 0], lw=1.2)
    ax.set_xlabel("z (orbit normal), km")
    ax.set_ylabel("x (radial), km")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title("across the orbital plane")
    ax = axes[1, 0]
    ax.plot(nu, np.degrees(lib[:, 0]), label="θ (in-plane)")
    ax.plot(nu, np.degrees(lib[:, 1]), label="φ (out-of-plane)")
    ax.set_xlabel("true anomaly ν, rad")
    ax.set_ylabel("tip-line angle, deg")
    ax.legend()
    ax = axes[1, 1]
    law = orbit.problem.current
    ax.plot(nu, law.values(nu))
    ax.set_xlabel("true anomaly ν, rad")
    ax.set_ylabel("ε̄" if orbit.problem.kind == "dumbbell" else "current, A")
    for a in axes.ravel():
        a.grid(alpha=0.3)
    mu = orbit.max_multiplier if orbit.stability else float("nan")
    fig.suptitle(f"{orbit.problem.name}: periodic orbit, N = {orbit.nodes - 1}, max |μ| = {mu:.4g}")
    return save(fig, path)


def plot_run(run, path) -> Path:
    """Standard figure of a run file: truth vs estimate, errors with 99 % bounds, current."""
    orbits = run["time/nu"] / (2 * np.pi)
    tip_t, tip_e = run["truth/tip_m"], run["estimate/tip_m"]
    mid_t, mid_e = run["truth/midpoint_m"], run["estimate/midpoint_m"]
    has_ref = "reference/tip_m" in run
    fig, axes = plt.subplots(3, 2, figsize=(11, 10), sharex=True)
    has_est = bool(np.isfinite(tip_e).any())
    for col, (true, est, label) in enumerate(((tip_t, tip_e, "tip"), (mid_t, mid_e, "midpoint"))):
        ref = run[f"reference/{'tip_m' if col == 0 else 'midpoint_m'}"] if has_ref else None
        ax = axes[0, col]
        ax.plot(orbits, true[:, 1], lw=0.8, label="y truth")
        ax.plot(orbits, true[:, 2], lw=0.8, label="z truth")
        if has_est:
            ax.plot(orbits, est[:, 1], "--", lw=0.8, label="y estimate")
            ax.plot(orbits, est[:, 2], "--", lw=0.8, label="z estimate")
        if ref is not None:
            ax.plot(orbits, ref[:, 1], ":", color="0.4", lw=0.8, label="y reference")
            ax.plot(orbits, ref[:, 2], ":", color="0.7", lw=0.8, label="z reference")
        ax.set_ylabel(f"{label} position, m")
        ax.legend(fontsize=7, ncol=2)
        ax = axes[1, col]
        if has_est:
            err, what = est - true, "estimation error"
        elif ref is not None:
            err, what = true - ref, "distance from the reference"
        else:
            ax.set_visible(False)
            continue
        for i, name in enumerate("xyz"):
            ax.plot(orbits, err[:, i], lw=0.7, label=name)
        ax.plot(orbits, np.linalg.norm(err, axis=1), color="k", lw=0.8, label="|error|")
        if has_est and len(err) > 10:
            scale = np.nanpercentile(np.abs(err[len(err) // 5 :]), 99.5)
            if np.isfinite(scale) and scale > 0:
                ax.set_ylim(-3 * scale, 3 * scale)
        ax.set_ylabel(f"{label} {what}, m")
        ax.legend(fontsize=7, ncol=4)
    ax = axes[2, 0]
    x_t, pd = run["truth/x"], run["estimate/p_diag"]
    if "estimate/state_error" in run and np.isfinite(run["estimate/state_error"]).any():
        err = run["estimate/state_error"]
        n = x_t.shape[1] // 4
        bound = 2.5758 * np.sqrt(pd)
        for j, name in ((0, "θ"), (n, "φ")):
            d = np.degrees(err[:, j])
            line = ax.plot(orbits, d, lw=0.7, label=f"{name} error")[0]
            ax.plot(orbits, np.degrees(bound[:, j]), "--", lw=0.6, color=line.get_color())
            ax.plot(orbits, -np.degrees(bound[:, j]), "--", lw=0.6, color=line.get_color())
        ax.set_ylabel("segment 1 angle error, deg (dashed: 99 %)" if n > 1
                      else "angle error, deg (dashed: 99 %)")
        b = np.degrees(bound[len(bound) // 5 :, [0, n]])
        lim = 2 * np.nanpercentile(b, 99) if b.size else 1.0
        if np.isfinite(lim) and lim > 0:
            ax.set_ylim(-lim, lim)
        ax.legend(fontsize=7)
    ax.set_xlabel("orbits")
    ax = axes[2, 1]
    ax.plot(orbits, run["control/u"], lw=0.7, label="applied")
    ax.plot(orbits, run["control/u_ref"], lw=0.9, label="reference")
    ax.set_ylabel("ε̄" if run.attrs.get("control_unit") == "1 (eps)" else "current, A")
    ax.set_xlabel("orbits")
    ax.legend(fontsize=7)
    for a in axes.ravel():
        a.grid(alpha=0.3)
    fig.suptitle(f"{run.attrs.get('scenario_name', '')} ({run.attrs.get('mode', '')})")
    return save(fig, path)


def plot_branch(branch, path) -> Path:
    """max |μ| and libration amplitudes against the continuation parameter, with events."""
    values = branch.values
    fig, axes = plt.subplots(2, 1, figsize=(7, 7), sharex=True)
    axes[0].plot(values, branch.max_moduli, marker=".")
    axes[0].axhline(1.0, color="0.5", lw=0.8, ls="--")
    axes[0].set_ylabel("max |μ|")
    axes[1].plot(values, [p.amplitude_in_deg for p in branch.points], marker=".", label="in-plane")
    axes[1].plot(values, [p.amplitude_out_deg for p in branch.points], marker=".",
                 label="out-of-plane")
    axes[1].set_ylabel("tip-line amplitude, deg")
    axes[1].set_xlabel(branch.key)
    axes[1].legend()
    for ev in branch.events:
        for ax in axes:
            ax.axvline(ev.value, color="r" if ev.kind == "stability" else "k", lw=0.8, ls=":")
        axes[0].annotate(ev.kind, (ev.value, 1.0), fontsize=7, rotation=90, va="bottom")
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
    """
    problem, opt = orbit.problem, orbit.optimum
    model = problem.model
    nu = np.linspace(0.0, 2 * np.pi, samples)
    xs = orbit.interpolate(nu)
    lib = np.asarray(model.libration.map(samples)(xs.T)).T
    pos = np.asarray(model.positions.map(samples)(xs.T)).reshape(3, samples, model.n + 1) / 1e3
    settings = problem.optimize or {}
    unit = "ε̄" if problem.kind == "dumbbell" else "current, A"
    fig, axes = plt.subplots(2, 2, figsize=(10, 8))
    ax = axes[0, 0]
    ax.plot(nu, problem.current.values(nu), label="stored Fourier law")
    ax.plot(orbit.nu, orbit.current, ".", ms=3, label="optimum at the nodes")
    lo, hi = problem.current.limits
    for v in (lo, hi):
        if np.isfinite(v):
            ax.axhline(v, color="0.5", ls="--", lw=0.8)
    ax.set_ylabel(unit)
    ax.legend(fontsize=8)
    ax.set_title("current")
    ax = axes[0, 1]
    ax.plot(nu, np.degrees(lib[:, 0]), label="θ (in-plane)")
    ax.plot(nu, np.degrees(lib[:, 1]), label="φ (out-of-plane)")
    for key, color in (("theta_max_deg", "C0"), ("phi_max_deg", "C1")):
        if key in settings:
            for sign in (-1, 1):
                ax.axhline(sign * settings[key], color=color, ls="--", lw=0.8)
    ax.set_ylabel("tip-line angle, deg")
    ax.legend(fontsize=8)
    ax.set_title("libration")
    ax = axes[1, 0]
    ax.plot(orbit.nu, opt.force_N[:, 1], label="along-track F_y")
    ax.plot(orbit.nu, opt.force_N[:, 0], lw=0.8, label="radial F_x")
    ax.plot(orbit.nu, opt.force_N[:, 2], lw=0.8, label="normal F_z")
    ax.axhline(opt.mean_force_N, color="k", ls=":", lw=1.0,
               label=f"mean F_y = {opt.mean_force_N:.4g} N")
    ax.set_ylabel("electrodynamic force, N (F_y < 0: deorbit)")
    ax.legend(fontsize=8)
    ax.set_title("force on the system")
    for a in axes.ravel()[:3]:
        a.set_xlabel("true anomaly ν, rad")
    ax = axes[1, 1]
    for j in range(0, samples, samples // 8):
        ax.plot(pos[1, j], pos[0, j], color="0.6", lw=0.8, marker="." if model.n > 1 else None)
    ax.plot(pos[1, :, 0], pos[0, :, 0], lw=1.2, label="tip")
    ax.set_xlabel("y (along-track), km")
    ax.set_ylabel("x (radial), km")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title("orbital plane")
    for a in axes.ravel():
        a.grid(alpha=0.3)
    mu = orbit.max_multiplier if orbit.stability else float("nan")
    value_unit = "deg" if opt.objective == "libration" else "N"
    fig.suptitle(f"{problem.name}: optimum ({opt.objective} = {opt.objective_value:.4g} "
                 f"{value_unit}), N = {orbit.nodes - 1}, max |μ| = {mu:.4g}")
    fig.tight_layout(rect=(0, 0, 1, 0.96))
    return save(fig, path)
