"""``tetherocp consistency``: a filter's NEES, NIS and normalised errors over M seeds.

The M runs are a sweep over ``run.seed`` (:mod:`tetherocp.sweep`), so they run on Dask,
show progress, keep every finished run in a results file and resume after an interruption.
Each run's seed is drawn from ``SeedSequence([seed, r])`` for r = 0 … M − 1, so two calls
with the same ``seed`` see the same truths, initial errors and sensor noise: common random
numbers, which is what lets :mod:`tetherocp.sweep.tune` compare candidate filters by their
statistics rather than by their luck. The statistics are those of
:mod:`tetherocp.estimation.consistency`.

Consistency file (schema ``tetherocp.consistency/1``)::

    /                 attrs: schema, versions, created, problem, scenario (TOML with the
                      overrides applied), overrides, runs, diverged, failed, seed,
                      skip_fraction, level, verdict, anees, anees_lower, anees_upper,
                      inside, within_99, state_dim, position_error_m
    /nees             time_s, anees (attrs: unit, band)
    /states           names, normalised_rms (attrs lower, upper: the band's roots)
    /nis/<type>       time_s, anis (attrs dof, lower, upper, anis, inside)
    /runs             seed, status, position_error_m, anees (per run, NaN where diverged)
"""

from __future__ import annotations

import contextlib
import json
import math
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tetherocp.estimation.consistency import Consistency, consistency
from tetherocp.problem import ProblemError

__all__ = ["ConsistencyRun", "NotEnoughRuns", "consistency_sweep", "load_consistency",
           "plot_consistency", "run_consistency", "save_consistency"]

CONSISTENCY_SCHEMA = "tetherocp.consistency/1"

#: Runs of a consistency check by default (the issue's and Bar-Shalom's usual M).
DEFAULT_RUNS = 50


class NotEnoughRuns(RuntimeError):
    """Fewer than two runs finished (the others diverged or failed): no statistics.

    Parameters
    ----------
    message : str
        What happened.
    runs, diverged, failed : int
        Runs in all, and how many diverged or raised.

    Attributes
    ----------
    runs, diverged, failed : int
        Runs in all, and how many diverged or raised.
    """

    def __init__(self, message: str, runs: int, diverged: int, failed: int) -> None:
        super().__init__(message)
        self.runs, self.diverged, self.failed = runs, diverged, failed


@dataclass(frozen=True)
class ConsistencyRun:
    """A consistency check of one scenario and what it was computed from.

    Attributes
    ----------
    stats : Consistency
        The statistics.
    scenario_name : str
        The base scenario.
    scenario_text : str
        Its TOML with every override applied.
    overrides : tuple of (str, value)
        The settings applied to every run.
    state_names : tuple of str
        The filter's states.
    seed : int
        The sweep seed the runs' seeds are drawn from.
    failed : int
        Runs that raised (not diverged: an error of the set-up).
    position_error_m : float
        Mean over the finished runs of (tip + midpoint mean position error) / 2, m.
    run_seeds, run_status : numpy.ndarray
        Every run's ``run.seed`` and status.
    run_position_error_m, run_anees : numpy.ndarray
        Per run: its mean position error and its time-averaged NEES / nx (NaN where it did
        not finish).
    seconds : float
        Wall time of the runs, s.
    problem_text : str
        The problem's TOML.
    """

    stats: Consistency
    scenario_name: str
    scenario_text: str
    overrides: tuple
    state_names: tuple
    seed: int
    failed: int
    position_error_m: float
    run_seeds: np.ndarray
    run_status: np.ndarray
    run_position_error_m: np.ndarray
    run_anees: np.ndarray
    seconds: float
    problem_text: str

    def summary(self) -> str:
        """A few lines for a terminal.

        Returns
        -------
        str
            ANEES and NIS against their bands, the 99 % bound coverage, the position error (m)
            and the overconfident states.
        """
        c = self.stats
        b = c.nees_band
        lines = [
            f"{self.scenario_name}: {c.runs} runs ({c.diverged} diverged, {self.failed} "
            f"failed), nx = {c.state_dim}; after the first {c.skip} samples:",
            f"  ANEES {c.anees:.3f} ({c.anees / c.state_dim:.2f} nx) against its 95 % band "
            f"[{b.lower:.3f}, {b.upper:.3f}]: {c.verdict}; ANEES(t) inside the band for "
            f"{100 * c.inside:.0f} % of the samples",
        ]
        for name, d in c.nis.items():
            lines.append(f"  NIS {name} ({d['dof']} rows): {d['anis']:.3f} against "
                         f"[{d['band'].lower:.3f}, {d['band'].upper:.3f}], inside for "
                         f"{100 * d['inside']:.0f} % of the fusions")
        lines.append(f"  {100 * c.within_99:.1f} % of the state errors within the 99 % bounds; "
                     f"mean position error {self.position_error_m:.3f} m")
        over = c.overconfident_states()
        if over.size:
            worst = sorted(over, key=lambda i: -c.normalised_rms[i])[:6]
            lines.append("  overconfident states (rms e/σ): " + ", ".join(
                f"{self.state_names[i]} {c.normalised_rms[i]:.2f}" for i in worst)
                + (f" and {over.size - len(worst)} more" if over.size > len(worst) else ""))
        return "\n".join(lines)


def consistency_sweep(scenario: str | Path, runs: int = DEFAULT_RUNS, overrides=(),
                      seed: int = 0, backend: str = "auto"):
    """The sweep of ``runs`` seeds of ``scenario`` that a consistency check runs.

    Parameters
    ----------
    scenario : str or pathlib.Path
        A scenario file or a shipped scenario's name.
    runs : int
        M, at least 2.
    overrides : iterable of (str, value)
        Settings applied to every run (``--set``).
    seed : int
        The sweep seed.
    backend : str
        ``"vm"``, ``"c"`` or ``"auto"``.

    Returns
    -------
    tetherocp.sweep.spec.Sweep

    Raises
    ------
    ProblemError
        For fewer than 2 runs, a scenario without a filter, or a bad setting. (A filter of
        another n than the truth is compared with the truth resampled to its n.)
    """
    from tetherocp.data import resolve
    from tetherocp.problem import _toml_value
    from tetherocp.scenario import load_scenario
    from tetherocp.sweep.spec import parse_sweep

    if not isinstance(runs, int) or runs < 2:
        raise ProblemError(f"a consistency check needs at least 2 runs (M = {runs!r})")
    path = resolve(scenario)
    base = load_scenario(path).with_values(list(overrides), origin="override")
    if not base.filter.enabled:
        raise ProblemError(f"{path}: filter.enabled = false: a consistency check needs a filter")
    name = f"consistency_{base.name}"
    top = {"name": name, "scenario": str(Path(path).resolve()), "kind": "runs",
           "seed": int(seed), "seed_runs": True, "traces": True, "backend": backend}
    lines = [f"{k} = {_toml_value(v)}" for k, v in top.items()]
    lines.append("[overrides]")
    lines += [f"{_toml_value(k)} = {_toml_value(v)}" for k, v in overrides]
    lines += ["[axes]", f'"run.seed" = {{range = [0, {runs}]}}']
    # Parsed as if it lay beside the scenario (the scenario path is absolute anyway).
    return parse_sweep("\n".join(lines) + "\n", Path(path).resolve().parent / f"{name}.toml")


def _position_error(metrics: dict, index: int) -> float:
    return 0.5 * (metrics["tip_error_mean_m"][index] + metrics["midpoint_error_mean_m"][index])


def statistics_of(results_path: str | Path, scenario, skip_fraction: float = 0.1,
                  level: float = 0.95) -> tuple[Consistency, dict]:
    """Consistency statistics of a finished consistency sweep's results file.

    Parameters
    ----------
    results_path : str or pathlib.Path
        The sweep results file (with traces).
    scenario : tetherocp.scenario.Scenario
        The scenario with the overrides (for the filter's measurement groups).
    skip_fraction, level : float
        As for :func:`tetherocp.estimation.consistency.consistency`.

    Returns
    -------
    (Consistency, dict)
        The statistics and per-run columns (``seed``, ``status``, ``position_error_m``,
        ``anees``) plus ``failed``.

    Raises
    ------
    NotEnoughRuns
        When fewer than 2 runs finished.
    """
    from tetherocp.sweep.store import load_results

    res = load_results(results_path)
    model = scenario.filter_problem().model
    groups = model.measurement_groups
    # "all" only where it differs from the one sensor's own rows.
    names = (*groups, "all") if len(groups) > 1 else tuple(groups)
    dims = {**{g: len(r) for g, r in groups.items()}, "all": model.ny}
    status = np.asarray(res.table["status"]).astype(str)
    nees, errors, variances, nis = [], [], [], {g: [] for g in names}
    per_error = np.full(status.size, np.nan)
    per_anees = np.full(status.size, np.nan)
    time = nis_time = None
    for i, index in enumerate(res.table["index"]):
        if status[i] != "ok":
            continue
        tr = res.traces(int(index))
        nees.append(tr["estimate/nees"])
        errors.append(tr["estimate/state_error"])
        variances.append(tr["estimate/p_diag"])
        time = tr["time/t_s"]
        nis_time = tr["measurements/nis_step"] * scenario.filter.step_s
        columns = (*groups, "all")  # the run's own NIS columns (RunResult.nis_names)
        for g in names:
            nis[g].append(tr["measurements/nis"][:, columns.index(g)])
        per_error[i] = _position_error(res.metrics, i)
        per_anees[i] = float(np.mean(tr["estimate/nees"])) / model.nx
    finished = len(nees)
    if finished < 2:
        diverged, failed = int(np.sum(status == "diverged")), int(np.sum(status == "failed"))
        raise NotEnoughRuns(f"{scenario.name}: {finished} of {status.size} runs finished "
                            f"({diverged} diverged, {failed} failed); the statistics need at "
                            "least 2", int(status.size), diverged, failed)
    stats = consistency(np.array(nees), np.array(errors), np.array(variances), time,
                        nis={g: np.array(v) for g, v in nis.items()},
                        nis_time=dict.fromkeys(names, nis_time), nis_dims=dims,
                        diverged=int(np.sum(status == "diverged")),
                        skip_fraction=skip_fraction, level=level)
    columns = {"seed": np.asarray(res.table["seed"]), "status": status,
               "position_error_m": per_error, "anees": per_anees,
               "failed": int(np.sum(status == "failed"))}
    return stats, columns


def run_consistency(scenario: str | Path, runs: int = DEFAULT_RUNS, overrides=(),
                    seed: int = 0, workers: int | None = None, runs_file: str | Path | None = None,
                    resume: bool = False, overwrite: bool = False, progress: bool = True,
                    backend: str = "auto",
                    skip_fraction: float = 0.1, level: float = 0.95) -> ConsistencyRun:
    """Run the M seeds of a consistency check and compute its statistics.

    Parameters
    ----------
    scenario : str or pathlib.Path
        A scenario file or a shipped scenario's name.
    runs : int
        M (default :data:`DEFAULT_RUNS`).
    overrides : iterable of (str, value)
        Settings applied to every run.
    seed : int
        The sweep seed (the same seed: the same noise in every run r).
    workers : int, optional
        Dask worker processes (default: one per core; 0: serial in this process).
    runs_file : str or pathlib.Path, optional
        Keep the runs' sweep results file here (resumable); default: a temporary file,
        removed afterwards.
    resume : bool
        Complete an interrupted ``runs_file``.
    overwrite : bool
        Replace an existing ``runs_file`` (otherwise it is refused without ``resume``).
    progress : bool
        Show the sweep's progress bar.
    backend : str
        ``"vm"``, ``"c"`` or ``"auto"``.
    skip_fraction, level : float
        As for :func:`tetherocp.estimation.consistency.consistency`.

    Returns
    -------
    ConsistencyRun
    """
    import time as _time

    from tetherocp.scenario import load_scenario
    from tetherocp.sweep.execute import run_sweep

    overrides = tuple(overrides)
    sweep = consistency_sweep(scenario, runs, overrides, seed, backend)
    scenario_obj = load_scenario(sweep.base_path).with_values(list(overrides))
    start = _time.perf_counter()
    with contextlib.ExitStack() as stack:
        if runs_file is None:
            folder = stack.enter_context(tempfile.TemporaryDirectory(prefix="tetherocp-nees-"))
            path = Path(folder) / "runs.h5"
        else:
            path = Path(runs_file)
        summary = run_sweep(sweep, path, workers=workers, resume=resume, overwrite=overwrite,
                            progress=progress)
        if not summary.complete:
            raise ProblemError(f"{scenario_obj.name}: {summary.lost} of {sweep.size} runs were "
                               "lost (workers died); run again"
                               + (" with --resume" if runs_file is not None else ""))
        stats, cols = statistics_of(path, scenario_obj, skip_fraction, level)
    model = scenario_obj.filter_problem().model
    finished = cols["status"] == "ok"
    return ConsistencyRun(
        stats=stats, scenario_name=scenario_obj.name, scenario_text=scenario_obj.text,
        overrides=overrides, state_names=tuple(model.state_names), seed=int(seed),
        failed=cols["failed"], position_error_m=float(np.mean(cols["position_error_m"][finished])),
        run_seeds=cols["seed"], run_status=cols["status"],
        run_position_error_m=cols["position_error_m"], run_anees=cols["anees"],
        seconds=_time.perf_counter() - start, problem_text=scenario_obj.problem.text)


def save_consistency(run: ConsistencyRun, path: str | Path) -> Path:
    """Write a consistency check atomically (schema ``tetherocp.consistency/1``).

    Parameters
    ----------
    run : ConsistencyRun
        From :func:`run_consistency`.
    path : str or pathlib.Path
        The file.

    Returns
    -------
    pathlib.Path
    """
    from tetherocp.h5attrs import DIMENSIONLESS, TEXT, label, mark_frame
    from tetherocp.io import atomic_h5

    c = run.stats
    with atomic_h5(path, CONSISTENCY_SCHEMA, run.problem_text) as f:
        a = f.attrs
        a["scenario"] = run.scenario_text
        a["scenario_name"] = run.scenario_name
        a["overrides"] = json.dumps([[k, v] for k, v in run.overrides])
        a["runs"], a["diverged"], a["failed"] = c.runs, c.diverged, run.failed
        a["seed"], a["skip_samples"], a["level"] = run.seed, c.skip, c.nees_band.level
        a["verdict"], a["anees"], a["inside"] = c.verdict, c.anees, c.inside
        a["anees_lower"], a["anees_upper"] = c.nees_band.lower, c.nees_band.upper
        a["within_99"], a["state_dim"] = c.within_99, c.state_dim
        a["position_error_m"] = run.position_error_m
        a["seconds"] = run.seconds
        mark_frame(f)
        g = f.create_group("nees")
        label(g.create_dataset("time_s", data=c.time), "s")
        ds = g.create_dataset("anees", data=c.anees_t)
        ds.attrs.update({"unit": "1", "lower": c.nees_band.lower, "upper": c.nees_band.upper,
                         "note": f"mean NEES over the runs; 95 % band of chi2({c.runs} x "
                                 f"{c.state_dim}) / {c.runs}"})
        g = f.create_group("states")
        label(g.create_dataset("names", data=np.array(run.state_names, dtype="S")), TEXT,
              note="the filter's states, in the order of normalised_rms")
        ds = g.create_dataset("normalised_rms", data=c.normalised_rms)
        ds.attrs.update({"unit": "1", "lower": math.sqrt(c.normalised_band.lower),
                         "upper": math.sqrt(c.normalised_band.upper),
                         "columns": list(run.state_names),
                         "note": "rms over runs and samples of error / sigma, per state"})
        for name, d in c.nis.items():
            g = f.create_group(f"nis/{name}")
            label(g.create_dataset("time_s", data=d["time"]), "s")
            ds = g.create_dataset("anis", data=d["anis_t"])
            ds.attrs.update({"unit": "1", "dof": d["dof"], "lower": d["band"].lower,
                             "upper": d["band"].upper, "anis": d["anis"],
                             "inside": d["inside"]})
        g = f.create_group("runs")
        label(g.create_dataset("seed", data=run.run_seeds), DIMENSIONLESS, note="run.seed")
        label(g.create_dataset("status", data=run.run_status.astype("S")), TEXT)
        label(g.create_dataset("position_error_m", data=run.run_position_error_m), "m",
              note="mean of the tip's and the midpoint's mean estimation errors")
        label(g.create_dataset("anees", data=run.run_anees), "1 (in units of nx)",
              note="the run's time-averaged NEES over nx")
    return Path(path)


def load_consistency(path: str | Path) -> dict:
    """Read a consistency file's attributes and datasets.

    Parameters
    ----------
    path : str or pathlib.Path
        A file written by :func:`save_consistency`.

    Returns
    -------
    dict
        ``attrs`` (root attributes) and every dataset by its HDF5 path, with its
        attributes under ``"<path>@attrs"``.
    """
    from tetherocp.io import FileFormatError, open_h5

    out: dict = {}
    with open_h5(path, "tetherocp.consistency") as f:
        out["attrs"] = dict(f.attrs)

        def visit(name, obj):
            if hasattr(obj, "shape"):
                out[name] = obj[()]
                out[f"{name}@attrs"] = dict(obj.attrs)

        f.visititems(visit)
    for need in ("nees/time_s", "nees/anees", "states/normalised_rms", "states/names"):
        if need not in out:
            raise FileFormatError(f"{path}: missing dataset /{need}")
    return out


def plot_consistency(path: str | Path, out: str | Path) -> Path:
    """Figure of a consistency file: ANEES(t) and NIS(t) in their bands, per-state bars.

    Parameters
    ----------
    path : str or pathlib.Path
        A consistency file.
    out : str or pathlib.Path
        The PNG file.

    Returns
    -------
    pathlib.Path
    """
    from tetherocp.plots import plt, save

    d = load_consistency(path)
    a = d["attrs"]
    nis_names = sorted({k.split("/")[1] for k in d if k.startswith("nis/") and "@" not in k})
    fig, axes = plt.subplots(2 + len(nis_names), 1, figsize=(9, 3.0 * (2 + len(nis_names))),
                             constrained_layout=True)
    ax = axes[0]
    t = d["nees/time_s"]
    ax.semilogy(t, d["nees/anees"], color="C0", label="ANEES(t)")
    ax.axhspan(a["anees_lower"], a["anees_upper"], color="C2", alpha=0.25,
               label="95 % band")
    ax.axhline(a["state_dim"], color="k", lw=0.8, ls=":", label=f"nx = {a['state_dim']}")
    ax.set(xlabel="time, s", ylabel="ANEES (dimensionless)",
           title=f"{a['scenario_name']}: {a['runs']} runs, ANEES {a['anees']:.2f} "
                 f"({a['verdict']}), inside the band {100 * a['inside']:.0f} % of the time")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    for ax, name in zip(axes[1:-1], nis_names, strict=True):
        attrs = d[f"nis/{name}/anis@attrs"]
        ax.plot(d[f"nis/{name}/time_s"], d[f"nis/{name}/anis"], ".", ms=3, color="C1",
                label=f"ANIS {name}")
        ax.axhspan(attrs["lower"], attrs["upper"], color="C2", alpha=0.25, label="95 % band")
        ax.set(xlabel="time, s", ylabel=f"ANIS, dimensionless ({attrs['dof']} rows)",
               title=f"NIS of {name}: {attrs['anis']:.2f}, inside {100 * attrs['inside']:.0f} %")
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    ax = axes[-1]
    rms = d["states/normalised_rms"]
    names = [n.decode() if isinstance(n, bytes) else str(n) for n in d["states/names"]]
    lo, hi = d["states/normalised_rms@attrs"]["lower"], d["states/normalised_rms@attrs"]["upper"]
    colours = ["C3" if r > hi else ("C0" if r < lo else "C2") for r in rms]
    ax.bar(np.arange(rms.size), rms, color=colours)
    ax.axhspan(lo, hi, color="C2", alpha=0.2)
    ax.axhline(1.0, color="k", lw=0.8, ls=":")
    ax.set_xticks(np.arange(rms.size), names, rotation=90, fontsize=7)
    ax.set(xlabel="state", ylabel="rms of error / σ (dimensionless)",
           title="per state: red overconfident, blue conservative")
    return save(fig, out)
