"""Figures, drawn with matplotlib's non-interactive Agg back end and saved to files."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def save(fig, path: str | Path) -> Path:
    """Save ``fig`` to ``path`` (parent folders created) and close it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def plot_tip_midpoint(nu, tip_m, mid_m, path, title: str = "") -> Path:
    """Tip and midpoint motion in the orbital frame against orbits.

    Parameters
    ----------
    nu : array_like
        True anomaly, rad, shape (K,).
    tip_m, mid_m : array_like
        Positions in m, shape (K, 3): x radial, y along-track, z orbit normal.
    path : str or pathlib.Path
        Output PNG.
    """
    orbits = np.asarray(nu) / (2 * np.pi)
    tip_m, mid_m = np.asarray(tip_m), np.asarray(mid_m)
    fig, axes = plt.subplots(2, 2, figsize=(10, 7))
    for ax, r, label in ((axes[0, 0], tip_m, "tip"), (axes[0, 1], mid_m, "midpoint")):
        ax.plot(r[:, 1] / 1e3, r[:, 0] / 1e3, lw=0.8)
        ax.set_xlabel("y (along-track), km")
        ax.set_ylabel("x (radial), km")
        ax.set_title(f"{label}, in-plane")
        ax.grid(alpha=0.3)
    for ax, r, label in ((axes[1, 0], tip_m, "tip"), (axes[1, 1], mid_m, "midpoint")):
        ax.plot(orbits, r[:, 1], lw=0.8, label="y")
        ax.plot(orbits, r[:, 2], lw=0.8, label="z")
        ax.set_xlabel("orbits")
        ax.set_ylabel(f"{label} position, m")
        ax.legend()
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    return save(fig, path)
