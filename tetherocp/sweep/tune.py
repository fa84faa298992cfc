"""``tetherocp tune``: a scenario's process noise chosen by Monte Carlo and Nelder–Mead.

Each candidate Q is one consistency check (:mod:`tetherocp.sweep.consistency`: M seeds on
Dask, common random numbers across candidates) scored by
:func:`tetherocp.estimation.tuning.score`: the time-averaged NEES inside its 95 % band at
the smallest mean position error (the mean of the tip's and the midpoint's). The groups
tuned:

``angles_rates``
    the paper's two numbers, Q on the angle and on the rate equations;
``libration_shape``
    (flexible tether) those two on the chain's common motion, and two more on its shape
    (``process_noise_shape_angle`` / ``_rate``, :func:`tetherocp.simulation.noise.
    process_noise_factor`).

The tuned scenario is the original with the tuned keys set (and, where the paper's rule
P0 = scale · Q applies, P0 follows the tuned Q), written as TOML; paths inside it are
rewritten so that they resolve from where it is written.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tetherocp import progress as progress_messages
from tetherocp.problem import ProblemError

__all__ = ["GROUPS", "TunedScenario", "tune_scenario", "write_tuned"]

#: The tuned keys of each group, in order.
GROUPS = {
    "angles_rates": ("filter.process_noise_angle", "filter.process_noise_rate"),
    "libration_shape": ("filter.process_noise_angle", "filter.process_noise_rate",
                        "filter.process_noise_shape_angle", "filter.process_noise_shape_rate"),
}

#: How far from the start the tuner may go, decades each way.
SPAN_DECADES = 4.0


@dataclass
class TunedScenario:
    """The outcome of :func:`tune_scenario`.

    Attributes
    ----------
    scenario_path : pathlib.Path
        The scenario tuned.
    keys : tuple of str
        The tuned settings.
    start, tuned : dict
        The settings' values at the start and the tuned ones.
    result : tetherocp.estimation.tuning.TuneResult
        Every candidate and the best.
    runs, seed : int
        M and the sweep seed of the common random numbers.
    overrides : tuple
        The other settings applied to every run (``--set``).
    seconds : float
        Wall time, s.
    """

    scenario_path: Path
    keys: tuple
    start: dict
    tuned: dict
    result: object
    runs: int
    seed: int
    overrides: tuple
    seconds: float

    def table(self) -> str:
        """Before and after, as a Markdown table.

        Returns
        -------
        str
            Settings, ANEES / nx with its band, mean position error (m), diverged runs and the
            score, at the start and tuned.
        """
        s, b = self.result.start, self.result.best
        rows = [("setting", "start", "tuned")]
        rows += [(k, f"{self.start[k]:.3g}", f"{self.tuned[k]:.3g}") for k in self.keys]
        rows += [("ANEES / nx", f"{s.anees:.3g} (band {s.lower:.3g}–{s.upper:.3g})",
                  f"{b.anees:.3g} (band {b.lower:.3g}–{b.upper:.3g})"),
                 ("mean position error, m", f"{s.error:.3g}", f"{b.error:.3g}"),
                 ("diverged runs", f"{s.diverged * self.runs:.0f} / {self.runs}",
                  f"{b.diverged * self.runs:.0f} / {self.runs}"),
                 ("score J", f"{s.score:.3f}", f"{b.score:.3f}")]
        lines = ["| " + " | ".join(r) + " |" for r in rows]
        lines.insert(1, "| --- | --- | --- |")
        return "\n".join(lines)


def _start_values(scenario, keys) -> dict:
    out = {}
    for key in keys:
        table, _, name = key.partition(".")
        value = getattr(scenario[table], name)
        if value is None:  # a shape value defaults to its common motion's
            value = getattr(scenario[table], name.replace("_shape", ""))
        out[key] = float(value)
    return out


def _compile_once(base, backend: str) -> None:
    """Build the runs' kernels before the candidates' bar starts, under a progress line of
    their own (every candidate's runs then load them from the cache)."""
    from tetherocp.codegen import Backend
    from tetherocp.simulation import build_experiment
    from tetherocp.simulation.loop import compile_kernels

    if Backend.resolve(backend) != "c":
        return
    with progress_messages.task(f"tune {base.name}: building the runs' kernels once"):
        compile_kernels(build_experiment(base), "c")


def tune_scenario(scenario: str | Path, group: str | None = None, runs: int = 20,
                  budget: int = 30, overrides=(), seed: int = 0, workers: int | None = None,
                  backend: str = "auto", progress: bool = True) -> TunedScenario:
    """Tune a scenario's process noise (see the module notes).

    Parameters
    ----------
    scenario : str or pathlib.Path
        A scenario file or a shipped scenario's name (with a filter).
    group : str, optional
        A key of :data:`GROUPS`; default ``"libration_shape"`` for the flexible tether,
        ``"angles_rates"`` for the dumbbell.
    runs : int
        M of every candidate's Monte Carlo.
    budget : int
        Most candidates evaluated (the start included).
    overrides : iterable of (str, value)
        Settings applied to every run (for instance a shorter ``run.orbits``).
    seed : int
        Sweep seed of the common random numbers.
    workers : int, optional
        Dask worker processes (default: one per core).
    backend : str
        ``"vm"``, ``"c"`` or ``"auto"``.
    progress : bool
        A progress bar over the candidates (best score, ANEES and error so far).

    Returns
    -------
    TunedScenario

    Raises
    ------
    ProblemError
        For an unknown group, a group the model does not have, a zero Q (its logarithm is
        undefined), a scenario without a filter, or fewer than 2 runs.
    """
    from tetherocp.data import resolve
    from tetherocp.estimation.tuning import tune
    from tetherocp.scenario import load_scenario
    from tetherocp.sweep.consistency import NotEnoughRuns, consistency_sweep, run_consistency

    path = resolve(scenario)
    overrides = tuple(overrides)
    consistency_sweep(path, runs, overrides, seed)  # checks the scenario, M and the filter
    base = load_scenario(path).with_values(list(overrides), origin="override")
    kind = base.filter_problem().model.kind
    group = group or ("libration_shape" if kind == "flexible" else "angles_rates")
    if group not in GROUPS:
        raise ProblemError(f"unknown tuning group {group!r}; expected one of "
                           f"{', '.join(map(repr, GROUPS))}")
    if group == "libration_shape" and kind != "flexible":
        raise ProblemError(f"{path}: the group 'libration_shape' needs a flexible tether; the "
                           "dumbbell has no shape (use 'angles_rates')")
    keys = GROUPS[group]
    start = _start_values(base, keys)
    if any(v <= 0 for v in start.values()):
        zero = [k for k, v in start.items() if v <= 0]
        raise ProblemError(f"{path}: {', '.join(zero)} = 0; the tuner searches log Q, so start "
                           "from a positive value (--set)")
    log0 = np.log10([start[k] for k in keys])
    bounds = [(v - SPAN_DECADES, v + SPAN_DECADES) for v in log0]
    with progress_messages.enabled(progress):
        _compile_once(base, backend)
    bar = None
    if progress:
        import sys

        from tqdm import tqdm

        bar = tqdm(total=budget, desc=f"tune {base.name}", unit="candidate", file=sys.stderr)

    def evaluate(log_q):
        settings = [*overrides, *zip(keys, (float(10 ** v) for v in log_q), strict=True)]
        try:
            with progress_messages.silenced():  # the candidates' bar says how far it is
                r = run_consistency(path, runs, settings, seed=seed, workers=workers,
                                    progress=False, backend=backend)
        except NotEnoughRuns as exc:  # nearly every run diverged: the worst score
            return math.nan, math.nan, math.nan, math.nan, exc.diverged / exc.runs
        c, nx = r.stats, r.stats.state_dim
        return (c.anees / nx, c.nees_band.lower / nx, c.nees_band.upper / nx,
                r.position_error_m, c.diverged / runs)

    best = [math.inf]

    def on_candidate(c):
        best[0] = min(best[0], c.score)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(J=f"{best[0]:.3f}", anees=f"{c.anees:.2f}nx", err=f"{c.error:.2f}m",
                            refresh=False)

    t0 = time.perf_counter()
    try:
        result = tune(evaluate, log0, bounds, budget=budget, on_candidate=on_candidate)
    finally:
        if bar is not None:
            bar.close()
    tuned = dict(zip(keys, (float(10 ** v) for v in result.best.log_q), strict=True))
    return TunedScenario(Path(path), keys, start, tuned, result, runs, seed, overrides,
                         time.perf_counter() - t0)


def _rebased(value: str, source: Path, target_dir: Path) -> str:
    """A path written in ``source`` as it must be written in a file in ``target_dir``."""
    from tetherocp.data import resolve_reference

    resolved = resolve_reference(source, value)
    if (target_dir / value).resolve() == resolved.resolve():
        return value
    return str(resolved.resolve())


def write_tuned(tuned: TunedScenario, path: str | Path) -> Path:
    """Write the tuned scenario as TOML, its problem and reference paths rebased.

    Parameters
    ----------
    tuned : TunedScenario
        From :func:`tune_scenario`.
    path : str or pathlib.Path
        The TOML file.

    Returns
    -------
    pathlib.Path
    """
    import tomllib

    from tetherocp.io import atomic_path
    from tetherocp.problem import to_toml
    from tetherocp.scenario import load_scenario

    path = Path(path)
    sc = load_scenario(tuned.scenario_path).with_values(list(tuned.tuned.items()))
    data = tomllib.loads(sc.text)
    for key in ("problem", "reference"):
        if isinstance(data.get(key), str):
            data[key] = _rebased(data[key], tuned.scenario_path, path.parent.resolve())
    data["name"] = f"{sc.name}_tuned"
    b = tuned.result.best
    data["description"] = (
        f"{sc.description} -- process noise tuned by tetherocp tune ({tuned.runs} runs x "
        f"{len(tuned.result.history)} candidates, seed {tuned.seed}"
        + (f", with {', '.join(f'{k}={v!r}' for k, v in tuned.overrides)}" if tuned.overrides
           else "") + f"): ANEES {b.anees:.2f} nx in [{b.lower:.2f}, {b.upper:.2f}], "
        f"mean position error {b.error:.2f} m")
    text = to_toml(data)
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text, encoding="utf-8")
    load_scenario(path)  # what was written loads
    return path
