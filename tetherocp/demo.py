"""The built-in default job: the Fig. 9 tether propagated open loop."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from tetherocp.models import propagate
from tetherocp.plots import plot_tip_midpoint
from tetherocp.problem import Problem, load_problem

DEFAULT_PROBLEM = Path(__file__).resolve().parent.parent / "problems" / "flexible_n8_fig9.toml"


def run_demo(problem: Problem | None = None, out_dir: str | Path = "out", orbits: float = 3.0,
             samples_per_orbit: int = 400) -> dict:
    """Propagate ``problem`` open loop from the local vertical and plot the motion.

    Parameters
    ----------
    problem : Problem, optional
        Defaults to ``problems/flexible_n8_fig9.toml``.
    out_dir : str or pathlib.Path
        Folder for the figure.
    orbits : float
        Duration in orbits.
    samples_per_orbit : int
        Output samples per orbit.

    Returns
    -------
    dict
        Summary figures (amplitudes in m, timings in s) and the figure path.
    """
    problem = problem or load_problem(DEFAULT_PROBLEM)
    model = problem.model
    nu = np.linspace(0.0, 2 * np.pi * orbits, int(samples_per_orbit * orbits) + 1)
    start = time.perf_counter()
    states = propagate(model.rhs, model.equilibrium(), nu, problem.current.function)
    seconds = time.perf_counter() - start
    tip = np.array(model.tip.map(len(nu))(states.T)[0]).T
    mid = np.array(model.midpoint.map(len(nu))(states.T)).T
    chord = tip / 2
    figure = plot_tip_midpoint(
        nu, tip, mid, Path(out_dir) / "demo_tip_midpoint.png",
        title=f"{problem.name}: open loop from the local vertical",
    )
    jacobi = np.array(model.jacobi.map(len(nu))(states.T)).ravel()
    return {
        "problem": problem.name,
        "model": repr(model),
        "orbits": orbits,
        "propagation_s": seconds,
        "tip_in_plane_max_m": float(np.max(np.abs(tip[:, 1]))),
        "tip_out_of_plane_max_m": float(np.max(np.abs(tip[:, 2]))),
        "midpoint_bow_max_m": float(np.max(np.linalg.norm(mid - chord, axis=1))),
        "jacobi_change": float(jacobi[-1] - jacobi[0]),
        "figure": str(figure),
    }
