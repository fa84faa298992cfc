"""``make reproduce``: every numerical experiment of the paper, with a report.

Runs the periodic orbits, the estimation experiments (dumbbell σ sweep, flexible cases
1–3) and the closed loops (dumbbell σ sweep, Fig. 9 feedback variants, case 4), writes each
figure as PNG under ``report/`` and ``report/README.md`` with a table: quantity, paper
value, ours, ratio, and the command that reproduces it.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from tetherocp.data import problems_dir, solutions_dir
from tetherocp.paper.consistency import (
    consistency_section,
    diagnosis_section,
    literal_section,
    remedies_section,
)
from tetherocp.paper.nmpc import section as nmpc_section
from tetherocp.periodic.orbit import load as load_orbit
from tetherocp.plots import plot_orbit, plot_run, plt, save
from tetherocp.scenario import load_scenario
from tetherocp.simulation import run_scenario
from tetherocp.simulation.runfile import load_run, save_run

PROBLEMS = problems_dir()
L_M = 10_000.0  # tether length of every paper configuration, m
SIGMAS = np.round(np.arange(0.25, 5.0001, 0.25), 2)


def _cell(v) -> str:
    if isinstance(v, float):
        return "" if np.isnan(v) else f"{v:.4g}"
    return str(v)


class Report:
    """Collects table rows and figures while the experiments run.

    Parameters
    ----------
    out : pathlib.Path
        The report's folder (its runs go to ``out/runs``).
    backend : {"auto", "c", "vm"}
        Where the runs' kernels run.
    quick : bool
        One orbit per run and fewer noise levels.
    reuse : bool
        Read runs already in ``out/runs`` instead of running them again.
    """

    def __init__(self, out: Path, backend: str, quick: bool, reuse: bool = False) -> None:
        self.out = out
        self.runs = out / "runs"
        self.runs.mkdir(parents=True, exist_ok=True)
        self.backend = backend
        self.quick = quick
        self.reuse = reuse
        self.rows: list[tuple] = []
        self.figures: list[tuple[str, str]] = []
        self.notes: list[str] = []
        self.tables: list[tuple[str, list[str]]] = []

    def table(self, title: str, header: list[str], rows: list[list]) -> None:
        """A further markdown table under ``title``.

        Parameters
        ----------
        title : str
            The table's heading.
        header : list of str
            Column titles.
        rows : list of list
            One list of cells per row (numbers are formatted, text kept).
        """
        lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
        for row in rows:
            lines.append("| " + " | ".join(_cell(v) for v in row) + " |")
        self.tables.append((title, lines))

    def row(self, quantity: str, paper, ours: float, command: str, unit: str = "") -> None:
        """One row of the main table: a quantity of the paper beside ours.

        Parameters
        ----------
        quantity : str
            What is compared.
        paper : float or str
            The paper's value (a number in ``unit``) or a word (``"figure only"``).
        ours : float
            Ours, in ``unit``.
        command : str
            The command that recomputes it.
        unit : str
            The unit of both values (``"m"``, ``"deg"``; empty for a ratio).
        """
        ratio = (ours / paper) if isinstance(paper, int | float) and paper else float("nan")
        self.rows.append((quantity, paper, ours, ratio, command, unit))

    def figure(self, path: Path, caption: str) -> None:
        """A figure of the report, with its caption.

        Parameters
        ----------
        path : pathlib.Path
            The PNG, inside the report's folder.
        caption : str
            Its caption.
        """
        self.figures.append((path.name, caption))

    def scenario(self, name: str, **overrides):
        """A shipped scenario with the report's settings (one orbit when quick).

        Parameters
        ----------
        name : str
            The shipped scenario's name.
        **overrides
            ``{"table.key": value}`` settings on top.

        Returns
        -------
        tetherocp.Scenario
            The scenario to run.
        """
        sc = load_scenario(PROBLEMS / f"{name}.toml")
        if self.quick:
            sc = sc.with_value("run.orbits", min(sc.run.orbits, 1.0))
            sc = sc.with_value("run.metric_orbits", min(sc.run.metric_orbits, 1.0))
        return sc.with_values(overrides)

    def run(self, name: str, tag: str | None = None, **overrides):
        """Run a shipped scenario (or read its run back with ``reuse``) and store it.

        Parameters
        ----------
        name : str
            The shipped scenario's name.
        tag : str, optional
            The run file's stem under ``runs/`` (default: ``name``).
        **overrides
            Settings on top, with ``__`` for the dot (``sensors__tension_std_N=4.0``).

        Returns
        -------
        result : tetherocp.simulation.RunResult or types.SimpleNamespace
            The run (only its ``metrics`` when it was read back).
        path : pathlib.Path
            Its run file.
        """
        sc = self.scenario(name, **{k.replace("__", "."): v for k, v in overrides.items()})
        path = self.runs / f"{tag or name}.h5"
        if self.reuse and path.exists():
            # Only the metrics are read back: enough for the table and the figures.
            print(f"  {tag or name}: reused {path}", flush=True)
            return SimpleNamespace(metrics=load_run(path).metrics), path
        start = time.perf_counter()
        result = run_scenario(sc, backend=self.backend)
        save_run(result, path)
        print(f"  {tag or name}: {time.perf_counter() - start:.1f} s", flush=True)
        return result, path

    def write(self, seconds: float) -> Path:
        """Write the report's README.md: the table, the further tables, notes and figures.

        Parameters
        ----------
        seconds : float
            Wall time of the whole reproduction, s.

        Returns
        -------
        pathlib.Path
            The README.md written.
        """
        lines = [
            "# Reproduction of Williams, *Electrodynamic Tethers Under Forced-Current Variations "
            "Part 2*",
            "",
            f"Produced by `make reproduce` ({'quick' if self.quick else 'full'} run, back end "
            f"`{self.backend}`, {seconds / 60:.1f} min"
            f"{'; runs already in runs/ were reused' if self.reuse else ''}). Every number "
            "below is recomputed; none is copied from the paper.",
            "",
            "| quantity | paper | ours | ours / paper | command |",
            "| --- | --- | --- | --- | --- |",
        ]
        for quantity, paper, ours, ratio, command, unit in self.rows:
            p = f"{paper:g} {unit}".strip() if isinstance(paper, int | float) else str(paper)
            lines.append(f"| {quantity} | {p} | {ours:.6g} {unit} | "
                         f"{'' if np.isnan(ratio) else f'{ratio:.2f}'} | `{command}` |")
        for title, table in self.tables:
            lines += ["", f"## {title}", ""] + table
        if self.notes:
            lines += ["", "## Notes", ""] + [f"- {n}" for n in self.notes]
        discussion = self.out / "discussion.md"
        if discussion.exists():  # the written account of the gaps, kept beside the report
            lines += ["", discussion.read_text(encoding="utf-8").rstrip()]
        lines += ["", "## Figures", ""]
        for name, caption in self.figures:
            lines += [f"**{caption}**", "", f"![{caption}]({name})", ""]
        path = self.out / "README.md"
        path.write_text("\n".join(lines) + "\n", encoding="utf-8")
        return path


def orbits_section(rep: Report) -> None:
    """The shipped reference orbits' largest Floquet multipliers and their figures (Figs. 4, 7-9, 22a).

    Parameters
    ----------
    rep : Report
        Collects the section's table rows, tables, notes and figures.
    """
    print("periodic orbits", flush=True)
    for stem, paper in (("dumbbell_i45_eps1.5", "Fig. 4"), ("dumbbell_i25_eps1.2_var", "Figs. 7-8"),
                        ("flexible_n8_fig9", "Fig. 9 (unstable)"),
                        ("flexible_n8_case4", "Fig. 22a")):
        orbit = load_orbit(solutions_dir() / f"{stem}.h5")
        for method, stab in orbit.stability.items():
            rep.row(f"{stem}: max \\|μ\\| ({method})", paper, stab.max_modulus,
                    f"tetherocp periodic problems/{stem}.toml -o {stem}.h5")
        png = rep.out / f"orbit_{stem}.png"
        plot_orbit(orbit, png)
        rep.figure(png, f"Periodic orbit {stem} ({paper})")


def dumbbell_estimation(rep: Report) -> None:
    """Dumbbell estimation against the tension noise σ (Figs. 5-6).

    Parameters
    ----------
    rep : Report
        Collects the section's table rows, tables, notes and figures.
    """
    print("dumbbell estimation (Figs. 5-6)", flush=True)
    stds, paths = [], {}
    sigmas = SIGMAS[::4] if rep.quick else SIGMAS
    for sigma in sigmas:
        result, path = rep.run("estimate_dumbbell_fig6", tag=f"fig6_sigma{sigma:g}",
                               sensors__tension_std_N=float(sigma))
        m = result.metrics
        stds.append([m[f"tip_{c}_error_std"] for c in ("x", "y", "z", "dx", "dy", "dz")])
        paths[sigma] = path
    stds = np.array(stds)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for sigma in (sigmas[0], sigmas[len(sigmas) // 2], sigmas[-1]):
        run = load_run(paths[sigma])
        err = (run["estimate/tip_m"] - run["truth/tip_m"]) / 1e4
        axes[0].plot(run["time/nu"] / (2 * np.pi), err[:, 1], lw=0.7,
                     ls="--" if sigma == sigmas[0] else "-", label=f"y, σ = {sigma:g} N")
    axes[0].set_ylim(-0.1, 0.1)
    axes[0].set_xlabel("orbits")
    axes[0].set_ylabel("error of nondimensional tip y")
    axes[0].legend(fontsize=7)
    for i, name in enumerate(("x", "y", "z", "x'", "y'", "z'")):
        axes[1].plot(sigmas, stds[:, i], marker=".", label=name)
    axes[1].set_xlabel("measurement noise σ, N")
    axes[1].set_ylabel("std of tip-coordinate error over five orbits")
    axes[1].legend(fontsize=7)
    for a in axes:
        a.grid(alpha=0.3)
    png = save(fig, rep.out / "fig6_dumbbell_estimation.png")
    rep.figure(png, "Fig. 6: tip-coordinate errors (a) and their standard deviation vs σ (b)")
    rep.row("Fig. 6: std of tip x error at σ = 0.25 N", "figure only", stds[0, 0],
            "tetherocp estimate problems/estimate_dumbbell_fig6.toml -o fig6.h5")
    rep.row("Fig. 6: std of tip x error at σ = 5 N", "figure only", stds[-1, 0],
            "tetherocp estimate problems/estimate_dumbbell_fig6.toml --set sensors.tension_std_N=5 "
            "-o fig6.h5")


def flexible_estimation(rep: Report) -> None:
    """Flexible-tether estimation, cases 1-3 (Figs. 18-21): the position errors.

    Parameters
    ----------
    rep : Report
        Collects the section's table rows, tables, notes and figures.
    """
    print("flexible estimation (cases 1-3, Figs. 18-21)", flush=True)
    paper = {1: (1.34, 5.00), 2: (2.66, 34.54), 3: (1.50, 8.53)}
    for case, (tip, mid) in paper.items():
        name = f"estimate_case{case}"
        result, path = rep.run(name)
        m = result.metrics
        cmd = f"tetherocp estimate problems/{name}.toml -o {name}.h5"
        rep.row(f"case {case}: subsatellite mean absolute position error, final 4 orbits", tip,
                m["tip_error_abs_mean_m"], cmd, "m")
        rep.row(f"case {case}: midpoint mean absolute position error, final 4 orbits", mid,
                m["midpoint_error_abs_mean_m"], cmd, "m")
        rep.row(f"case {case}: subsatellite mean error norm (other reading)", tip,
                m["tip_error_mean_m"], cmd, "m")
        rep.row(f"case {case}: midpoint mean error norm (other reading)", mid,
                m["midpoint_error_mean_m"], cmd, "m")
        png = rep.out / f"{name}.png"
        plot_run(load_run(path), png)
        rep.figure(png, f"Case {case} (Figs. 18-21): estimates and errors")


def dumbbell_closed_loop(rep: Report) -> None:
    """The dumbbell's filtered closed loop (Figs. 7-8), at several noise levels.

    Parameters
    ----------
    rep : Report
        Collects the section's table rows, tables, notes and figures.
    """
    print("dumbbell closed loop (Figs. 7-8)", flush=True)
    result, path = rep.run("simulate_dumbbell_fig8", tag="fig7_sigma4")
    m = result.metrics
    cmd = "tetherocp simulate problems/simulate_dumbbell_fig8.toml -o fig7.h5"
    rep.row("Fig. 7: mean abs in-plane angle error, σ = 4 N", 0.32, m["theta_error_mean_deg"], cmd,
            "deg")
    rep.row("Fig. 7: mean abs out-of-plane angle error, σ = 4 N", 0.34, m["phi_error_mean_deg"],
            cmd, "deg")
    rep.row("Fig. 7: fraction of state errors within the 99 % bounds", 0.99,
            m["within_99_bounds"], cmd)
    png = rep.out / "fig7_dumbbell_closed_loop.png"
    plot_run(load_run(path), png)
    rep.figure(png, "Fig. 7: closed loop with σ = 4 N")
    fig, ax = plt.subplots(figsize=(7, 5))
    stable = 0
    sigmas = SIGMAS[::4] if rep.quick else SIGMAS[::2]
    for sigma in sigmas:
        try:
            res, p = rep.run("simulate_dumbbell_fig8", tag=f"fig8_sigma{sigma:g}",
                             sensors__tension_std_N=float(sigma))
        except FloatingPointError as exc:
            rep.notes.append(f"Fig. 8, σ = {sigma:g} N diverged: {exc}")
            continue
        run = load_run(p)
        tip = run["truth/tip_m"] / 1e3
        ax.plot(tip[:, 1], tip[:, 2], lw=0.5, label=f"{sigma:g} N")
        stable += int(res.metrics["tip_deviation_final_m"] < 0.5 * L_M)
    ax.set_xlabel("y, km")
    ax.set_ylabel("z, km")
    ax.legend(fontsize=6, ncol=2)
    ax.grid(alpha=0.3)
    png = save(fig, rep.out / "fig8_closed_loop_trajectories.png")
    rep.figure(png, "Fig. 8: closed-loop subsatellite trajectories for several σ")
    rep.row(f"Fig. 8: closed loops within L/2 of the reference in the last orbit "
            f"(of {len(sigmas)})", len(sigmas), stable,
            "tetherocp simulate problems/simulate_dumbbell_fig8.toml --set sensors.tension_std_N=S "
            "-o fig8.h5")


def flexible_feedback(rep: Report) -> None:
    """Exact feedback on the flexible tether (Figs. 9-17): libration only, with the lateral
    term, and a shape disturbance.

    Parameters
    ----------
    rep : Report
        Collects the section's table rows, tables, notes and figures.
    """
    print("flexible exact feedback (Figs. 9-17)", flush=True)
    for name, caption in (("simulate_fig9_libration_only", "Fig. 10: libration-only feedback"),
                          ("simulate_fig9_exact", "Figs. 11-14: libration + lateral feedback"),
                          ("simulate_fig9_shape", "Figs. 15-17: shape disturbance")):
        try:
            result, path = rep.run(name)
        except FloatingPointError as exc:
            rep.notes.append(f"{name} diverged: {exc}")
            continue
        m = result.metrics
        cmd = f"tetherocp simulate problems/{name}.toml -o {name}.h5"
        rep.row(f"{caption}: midpoint deviation from the reference, last orbit",
                "large" if "libration_only" in name else "small", m["midpoint_deviation_final_m"],
                cmd, "m")
        rep.row(f"{caption}: tip deviation from the reference, last orbit",
                "large" if "libration_only" in name else "small", m["tip_deviation_final_m"], cmd,
                "m")
        png = rep.out / f"{name}.png"
        plot_run(load_run(path), png)
        rep.figure(png, caption)


def case4(rep: Report) -> None:
    """Case 4 (Figs. 22-25): the current's convergence with exact and filtered feedback.

    Parameters
    ----------
    rep : Report
        Collects the section's table rows, tables, notes and figures.
    """
    print("case 4 (Figs. 22-25)", flush=True)
    conv = {}
    for mode in ("exact", "filtered"):
        name = f"simulate_case4_{mode}"
        result, path = rep.run(name)
        m = result.metrics
        cmd = f"tetherocp simulate problems/{name}.toml -o {name}.h5"
        conv[mode] = m["current_convergence_orbits"]
        rep.row(f"case 4 ({mode}): orbits until the current stays within 5 % of the reference",
                3.0 if mode == "exact" else 6.0, conv[mode], cmd, "orbits")
        if mode == "filtered":
            rep.row("case 4: subsatellite mean absolute position error", 1.32,
                    m["tip_error_abs_mean_m"], cmd, "m")
            rep.row("case 4: midpoint mean absolute position error", 6.53,
                    m["midpoint_error_abs_mean_m"], cmd, "m")
            rep.row("case 4: subsatellite mean error norm (other reading)", 1.32,
                    m["tip_error_mean_m"], cmd, "m")
            rep.row("case 4: midpoint mean error norm (other reading)", 6.53,
                    m["midpoint_error_mean_m"], cmd, "m")
        png = rep.out / f"{name}.png"
        plot_run(load_run(path), png)
        rep.figure(png, f"Case 4 with {mode} feedback (Figs. 22-25)")


#: Headline numbers of the paper shown under every process-noise reading: (label, scenario,
#: metric, paper value); the estimation errors in the component reading of the metric.
HEADLINES = (
    ("Fig. 6 tip x error std, σ = 0.25 N", "estimate_dumbbell_fig6", "tip_x_error_std", None),
    ("Fig. 7 in-plane angle, deg", "simulate_dumbbell_fig8", "theta_error_mean_deg", 0.32),
    ("Fig. 7 out-of-plane angle, deg", "simulate_dumbbell_fig8", "phi_error_mean_deg", 0.34),
    ("case 1 subsatellite, m", "estimate_case1", "tip_error_abs_mean_m", 1.34),
    ("case 1 midpoint, m", "estimate_case1", "midpoint_error_abs_mean_m", 5.00),
    ("case 2 subsatellite, m", "estimate_case2", "tip_error_abs_mean_m", 2.66),
    ("case 2 midpoint, m", "estimate_case2", "midpoint_error_abs_mean_m", 34.54),
    ("case 3 subsatellite, m", "estimate_case3", "tip_error_abs_mean_m", 1.50),
    ("case 3 midpoint, m", "estimate_case3", "midpoint_error_abs_mean_m", 8.53),
    ("case 4 subsatellite, m", "simulate_case4_filtered", "tip_error_abs_mean_m", 1.32),
    ("case 4 midpoint, m", "simulate_case4_filtered", "midpoint_error_abs_mean_m", 6.53),
)


def noise_readings(rep: Report) -> None:
    """Every headline number under each process-noise reading, with filter consistency.

    Parameters
    ----------
    rep : Report
        Collects the section's table rows, tables, notes and figures.
    """
    from tetherocp.scenario import NOISE_MODELS

    print("process-noise readings", flush=True)
    results: dict[tuple[str, str], dict] = {}
    for noise in NOISE_MODELS:
        for name in dict.fromkeys(h[1] for h in HEADLINES):
            tag = f"noise_{noise}_{name}"
            result, path = rep.run(name, tag=tag, filter__process_noise=noise)
            m = dict(result.metrics)
            m["status"] = load_run(path).attrs.get("status", "ok")
            results[(noise, name)] = m
    header = ["quantity", "paper"] + [f"`{n}`" for n in NOISE_MODELS]
    rows = []
    for label, name, key, paper in HEADLINES:
        row = [label, "figure only" if paper is None else paper]
        for noise in NOISE_MODELS:
            m = results[(noise, name)]
            value = m.get(key, float("nan"))
            text = _cell(float(value))
            if paper:
                text += f" ({value / paper:.2f}×)"
            if m["status"] != "ok":
                text += " diverged"
            row.append(text)
        rows.append(row)
    for name in dict.fromkeys(h[1] for h in HEADLINES):
        if name == "estimate_case2" or name == "estimate_case3":
            continue  # different n in truth and filter: no NEES
        rows.append([f"{name}: mean NEES / nx", "1"] + [
            _cell(results[(n, name)].get("nees_mean", float("nan"))
                  / results[(n, name)].get("nx", float("nan"))) for n in NOISE_MODELS])
        rows.append([f"{name}: errors within 99 % bounds", "0.99"] + [
            _cell(results[(n, name)].get("within_99_bounds", float("nan")))
            for n in NOISE_MODELS])
    rep.table("Process-noise readings side by side (default `held`)", header, rows)


#: Scenarios of the divergence sweeps: the default start and the paper's literal start.
DIVERGENCE = ("estimate_case1", "simulate_case4_filtered", "simulate_dumbbell_fig8")


def divergence_rates(rep: Report) -> None:
    """Start-up divergences over 100 seeds (``tetherocp sweep``), literal and default start.

    Parameters
    ----------
    rep : Report
        Collects the section's table rows, tables, notes and figures.
    """
    from dataclasses import replace

    from tetherocp.sweep import load_results, load_sweep, run_sweep

    print("divergence sweeps", flush=True)
    if rep.quick:
        rep.notes.append("Quick run: the 100-seed divergence sweeps are left to `make reproduce`.")
        return
    rows = []
    for name in DIVERGENCE:
        row = [name]
        for variant in ("", "_literal"):
            sweep = f"sweep_divergence_{name}{variant}"
            out = rep.runs / f"{sweep}.h5"
            if not (rep.reuse and out.exists()):
                spec = replace(load_sweep(PROBLEMS / f"{sweep}.toml"), backend=rep.backend)
                run_sweep(spec, out, overwrite=True, progress=False)
            status = [s.decode() if isinstance(s, bytes) else str(s)
                      for s in load_results(out).table["status"]]
            row.append(f"{sum(s == 'diverged' for s in status)} / {len(status)}")
        row.append(f"`tetherocp sweep problems/sweep_divergence_{name}.toml -o d.h5`")
        rows.append(row)
    rep.table("Filter start-up divergences (100 seeds, 120 s runs)",
              ["scenario", "default start", "paper's literal start (`*_literal.toml`)",
               "command"], rows)


def _per_orbit(run, key: str) -> np.ndarray:
    nu = run["time/nu"]
    # The last sample lands within half a filter step of the final orbit's end: count that
    # orbit as complete (a step is about 2e-4 of an orbit).
    orbit = np.floor(nu / (2 * np.pi) + 1e-3).astype(int)
    if key == "bow":  # the midpoint's offset from the chord, against the reference's
        d = (run["truth/midpoint_m"] - 0.5 * run["truth/tip_m"]) - (
            run["reference/midpoint_m"] - 0.5 * run["reference/tip_m"])
    else:
        d = run[f"truth/{key}_m"] - run[f"reference/{key}_m"]
    dev = np.linalg.norm(d, axis=1)
    return np.array([dev[orbit == k].max() for k in range(int(orbit[-1]))])


def lateral_readings(rep: Report) -> None:
    """Figs. 11-17 and case 4 under each reading of ℰ (and the sign it needs).

    Parameters
    ----------
    rep : Report
        Collects the section's table rows, tables, notes and figures.
    """
    print("readings of the lateral energy", flush=True)
    rows = []
    for name in ("simulate_fig9_exact", "simulate_fig9_shape", "simulate_case4_exact",
                 "simulate_case4_filtered"):
        for reading in ("first_mass", "tangent"):
            result, path = rep.run(name, tag=f"lateral_{reading}_{name}",
                                   control__lateral_reference=reading)
            run = load_run(path)
            if run.attrs.get("status", "ok") != "ok":
                rows.append([name, f"`{reading}`", "diverged", "", "", ""])
                continue
            tip, mid, bow = (_per_orbit(run, k) for k in ("tip", "midpoint", "bow"))
            pick = [0, 2, 4, len(tip) - 1]
            rows.append([name, f"`{reading}`",
                         " / ".join(f"{tip[k]:.0f}" for k in pick),
                         " / ".join(f"{mid[k]:.0f}" for k in pick),
                         " / ".join(f"{bow[k]:.1f}" for k in pick),
                         f"{np.max(np.abs(run['control/u'])):.3g}"])
    rep.table("Readings of ℰ (Eq. 15): deviation from the reference in orbits 1 / 3 / 5 / last",
              ["scenario", "ℰ reading", "tip, m", "midpoint, m", "bow, m", "peak |u|"], rows)


def closed_loop_multipliers(rep: Report) -> None:
    """Floquet multipliers of the Fig. 9 orbit under continuous energy-rate feedback.

    On the reference orbit E = E_ref and ℰ = ℰ_ref, so u = u_ref and the orbit is also a
    periodic orbit of the closed loop x' = f(x, ν, u(x, ν)). Its largest multiplier is the
    growth per orbit of the worst disturbance: the evidence for how fast Fig. 10's lateral
    modes can grow, and for which gains and readings damp them.

    Parameters
    ----------
    rep : Report
        Collects the section's table rows, tables, notes and figures.
    """
    import casadi as ca

    from tetherocp.collocation.floquet import floquet_multipliers, monodromy_by_integration
    from tetherocp.simulation import build_experiment

    print("closed-loop multipliers (Figs. 10-14)", flush=True)
    rows = []
    cases = (("open loop (k1 = k2 = 0)", 0.0, 0.0, "first_mass"),
             ("libration only, k1 = 2 (Fig. 10)", 2.0, 0.0, "first_mass"),
             ("k1 = 2, k2 = 0.45, ℰ `first_mass`, +k2 (Figs. 11-14)", 2.0, 0.45, "first_mass"),
             ("k1 = 2, k2 = 0.45, ℰ `tangent`, −k2", 2.0, 0.45, "tangent"))
    base = rep.scenario("simulate_fig9_exact")
    for label, k1, k2, reading in cases:
        sc = base.with_value("control.lateral_reference", reading)
        exp = build_experiment(sc)
        model, ctrl = exp.truth_model, exp.controller.function
        x, nu = ca.SX.sym("x", model.nx), ca.SX.sym("nu")
        u = ctrl(x, nu, ca.DM([k1, k2]))
        rhs = ca.Function("closed_loop", [x, nu, ca.SX.sym("p", 0)], [model.rhs(x, nu, u)])
        mono = monodromy_by_integration(rhs, exp.reference.x[0], rtol=1e-11, atol=1e-11)
        mu = np.abs(floquet_multipliers(mono))
        rows.append([label, f"{mu.max():.4f}", f"{np.sort(mu)[-2]:.4f}",
                     f"{np.log(1e3) / np.log(mu.max()):.1f}" if mu.max() > 1 else "never"])
    rep.table("Floquet multipliers of the Fig. 9 orbit under continuous feedback",
              ["feedback", "max |μ|", "second |μ|", "orbits to grow 1000×"], rows)


def libration_only_disturbance(rep: Report) -> None:
    """Fig. 10 from three initial disturbances: when the lateral growth shows depends on how
    much of the disturbance is in the lateral modes at the start.

    Parameters
    ----------
    rep : Report
        Collects the section's table rows, tables, notes and figures.
    """
    print("libration-only feedback vs initial disturbance (Fig. 10)", flush=True)
    rows = []
    for std in (0.0, 0.02, 0.1):
        result, path = rep.run("simulate_fig9_libration_only", tag=f"fig10_perturbation{std:g}",
                               truth__perturbation_std_rad=std, run__orbits=8.0)
        run = load_run(path)
        mid = _per_orbit(run, "midpoint")
        rows.append([f"5° / −5° rotation + N(0, {std:g} rad) on every state",
                     " / ".join(f"{v:.0f}" for v in mid), int(np.argmin(mid)) + 1])
    rep.table("Fig. 10: midpoint deviation per orbit (m) against the initial disturbance",
              ["initial disturbance", "orbits 1 … 8", "orbit of the minimum"], rows)


def fig7_evidence(rep: Report) -> None:
    """What sets the Fig. 7 angle errors: the process noise, or the tension measurements.

    Parameters
    ----------
    rep : Report
        Collects the section's table rows, tables, notes and figures.
    """
    print("Fig. 7: what limits the angle errors", flush=True)
    rows = []
    cases = (("as shipped (held Q, tension fused every 10 s)", {}),
             ("Q on the rates 100× smaller", {"filter__process_noise_rate": 1e-4,
                                              "filter__process_noise_angle": 1e-8}),
             ("Q on the rates 10⁴× smaller", {"filter__process_noise_rate": 1e-6,
                                              "filter__process_noise_angle": 1e-10}),
             ("tension fused every 1 s (not the paper's text)",
              {"filter__measurement_interval_s": 1.0}))
    for k, (label, overrides) in enumerate(cases):
        result, path = rep.run("simulate_dumbbell_fig8", tag=f"fig7_evidence{k}", **overrides)
        m = result.metrics
        run = load_run(path)
        sigma = np.degrees(np.sqrt(run["estimate/p_diag"][:, :2]).mean(axis=0))
        rows.append([label, f"{m['theta_error_mean_deg']:.3f} ({m['theta_error_mean_deg'] / 0.32:.2f}×)",
                     f"{m['phi_error_mean_deg']:.3f} ({m['phi_error_mean_deg'] / 0.34:.2f}×)",
                     f"{sigma[0]:.2f} / {sigma[1]:.2f}", f"{m['nees_mean'] / m['nx']:.2f}"])
    rep.table("Fig. 7 (σ = 4 N): mean absolute angle errors, deg (paper 0.32 / 0.34)",
              ["filter", "in-plane", "out-of-plane", "filter's own σ θ / φ, deg", "NEES / nx"],
              rows)


#: The paper's laws beside the optimum at the same mean current and libration bound: (case,
#: the paper's orbit in solutions/, the optimisation problem, start from the paper's orbit).
OPTIMAL_CASES = (
    ("Fig. 4: dumbbell 45°, ε = 1.5", "dumbbell_i45_eps1.5", "optimize_dumbbell_fig4", True),
    ("Figs. 7-8: dumbbell 25°, ε = 1.2 (1 + 0.5 sin 2ν)", "dumbbell_i25_eps1.2_var",
     "optimize_dumbbell_fig8", True),
    ("Fig. 9: flexible n = 8, I = 1 + 0.25 sin 2ν A", "flexible_n8_fig9",
     "optimize_flexible_fig9", False),
)
#: Libration bounds of the trade-off curve, deg: two continuation chains out of the middle.
TRADEOFF_BOUNDS = ((25.0, 20.0, 15.0, 10.0, 5.0), (30.0, 35.0, 40.0, 45.0, 50.0))


def _optimum(rep: Report, stem: str, guess):
    """The optimum of problems/<stem>.toml, solved or (with --reuse) read from runs/."""
    from tetherocp.periodic.optimal import load_optimum, optimize
    from tetherocp.problem import load_problem

    path = rep.runs / f"{stem}.h5"
    if rep.reuse and path.exists():
        print(f"  {stem}: reused {path}", flush=True)
        return load_optimum(path), path
    orbit = optimize(load_problem(PROBLEMS / f"{stem}.toml"), guess=guess)
    orbit.save(path)
    print(f"  {stem}: {orbit.optimum.solve_seconds:.1f} s", flush=True)
    return orbit, path


def _tracking_scenario(rep: Report, orbit, orbit_path: Path) -> Path:
    """A scenario (in runs/) that tracks the optimum as simulate_dumbbell_fig8 tracks Fig. 7:
    the optimal law as its problem's [current], the optimum as its reference orbit."""
    import json
    import re

    problem_path = rep.runs / "track_optimal_fig8_problem.toml"
    problem_path.write_text(orbit.problem.text, encoding="utf-8")
    text = (PROBLEMS / "simulate_dumbbell_fig8.toml").read_text(encoding="utf-8")
    for key, value in (("name", "track_optimal_fig8"),
                       ("description", "Dumbbell closed loop (filtered energy-rate feedback, "
                        "the paper's Figs. 7-8 settings) around the drag-optimal orbit of "
                        "optimize_dumbbell_fig8"),
                       ("problem", problem_path.name), ("reference", orbit_path.name)):
        # A JSON string is a TOML basic string.
        text = re.sub(rf'(?m)^{key} = ".*"$', lambda _, k=key, v=value: f"{k} = {json.dumps(v)}",
                      text)
    path = rep.runs / "track_optimal_fig8.toml"
    path.write_text(text, encoding="utf-8")
    return path


def _tradeoff(rep: Report) -> list[dict]:
    """Mean drag against the bound |θ|, |φ| ≤ b: two continuation chains on Dask workers.

    Continuation makes each point depend on its neighbour, so the grid is not a set of
    independent tasks (what ``tetherocp sweep`` schedules): it is split into two chains
    leaving the middle in both directions, one Dask task each.
    """
    import json

    from tetherocp.periodic.optimal import bound_continuation

    cache = rep.runs / "tradeoff_optimal.json"
    if rep.reuse and cache.exists():
        print(f"  trade-off: reused {cache}", flush=True)
        return json.loads(cache.read_text(encoding="utf-8"))
    text = (PROBLEMS / "optimize_dumbbell_drag.toml").read_text(encoding="utf-8")
    folder = rep.runs / "tradeoff"
    folder.mkdir(exist_ok=True)
    start = time.perf_counter()
    try:
        import dask
        from distributed import Client, LocalCluster

        # As in tetherocp.sweep: single-threaded worker processes, no dashboard, no spilling.
        with dask.config.set({"distributed.worker.memory.target": False,
                              "distributed.worker.memory.spill": False}), \
                LocalCluster(n_workers=len(TRADEOFF_BOUNDS), threads_per_worker=1,
                             processes=True, dashboard_address=None, host="127.0.0.1") as cl, \
                Client(cl) as client:
            futures = [client.submit(bound_continuation, text, list(chain), None, str(folder),
                                     pure=False) for chain in TRADEOFF_BOUNDS]
            chains = client.gather(futures)
    except ImportError:
        chains = [bound_continuation(text, list(chain), None, str(folder))
                  for chain in TRADEOFF_BOUNDS]
    print(f"  trade-off: {time.perf_counter() - start:.1f} s", flush=True)
    rows = sorted((row for chain in chains for row in chain), key=lambda r: r["bound_deg"])
    cache.write_text(json.dumps(rows, indent=1), encoding="utf-8")
    return rows


def optimal_current(rep: Report) -> None:
    """The paper's current laws against the optimal periodic current (``tetherocp optimize``).

    Each optimum has the paper's mean current and, as its libration bound, the paper orbit's
    own tip-line amplitude (|θ|, |φ| at the nodes), so the paper's law is a feasible point;
    0 ≤ I ≤ 2 × the mean. The mean along-track force F̄_y (negative: drag, deorbit) is the
    trapezoid rule on the interpolated orbit for both. Then: a filtered energy-rate closed
    loop around the Figs. 7-8 optimum (the paper's Fig. 7 settings and disturbance), and the
    trade-off of mean drag against the libration bound.

    Parameters
    ----------
    rep : Report
        Collects the section's table rows, tables, notes and figures.
    """
    from tetherocp.periodic.optimal import amperes_per_unit, mean_force

    print("optimal periodic current (issue 13)", flush=True)
    rows, laws = [], []
    optima = {}
    for label, paper_stem, stem, from_paper in OPTIMAL_CASES:
        paper = load_orbit(solutions_dir() / f"{paper_stem}.h5")
        orbit, path = _optimum(rep, stem, paper if from_paper else None)
        optima[stem] = (orbit, path)
        guess = f" --guess {paper_stem}" if from_paper else ""
        for what, o, cmd in (
                ("paper's law", paper, f"tetherocp periodic {paper_stem} -o {paper_stem}.h5"),
                (f"optimum ({orbit.optimum.harmonics} harmonics)", orbit,
                 f"tetherocp optimize {stem} -o {stem}.h5{guess}")):
            amp = o.amplitudes_deg()
            mu = " / ".join(f"{s.max_modulus:.4f}" for s in o.stability.values())
            nu = np.linspace(0, 2 * np.pi, 513)[:-1]
            mean_a = float(np.mean(o.problem.current.values(nu))) * amperes_per_unit(o.problem)
            rows.append([label, what, f"{mean_a:.4g}", f"{mean_force(o):.4f}",
                         f"{amp['in_plane_deg']:.3f}", f"{amp['out_of_plane_deg']:.3f}",
                         mu, o.nodes - 1, f"`{cmd}`"])
        laws.append((label, paper, orbit))
    rep.table("Optimal periodic current against the paper's laws (same mean current, the "
              "paper orbit's amplitude as the bound)",
              ["case", "law", "mean I, A", "F̄_y, N (− = drag)", "max \\|θ\\|, deg",
               "max \\|φ\\|, deg", "max \\|μ\\| (collocation / integration)", "N", "command"],
              rows)
    fig, axes = plt.subplots(1, len(laws), figsize=(4.2 * len(laws), 3.4))
    nu = np.linspace(0, 2 * np.pi, 400)
    for ax, (label, paper, orbit) in zip(axes, laws, strict=True):
        for o, name in ((paper, "paper"), (orbit, "optimum")):
            ax.plot(nu, o.problem.current.values(nu) * amperes_per_unit(o.problem), label=name)
        ax.set_title(label, fontsize=8)
        ax.set_xlabel("ν, rad")
        ax.set_ylabel("I, A")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    png = save(fig, rep.out / "optimal_current_laws.png")
    rep.figure(png, "Optimal periodic current (drag, same mean and libration bound) against "
               "the paper's laws")

    # Trackable: the Figs. 7-8 optimum in the paper's Fig. 7 closed loop.
    orbit, path = optima["optimize_dumbbell_fig8"]
    scenario_path = _tracking_scenario(rep, orbit, path)
    # The filtered loop as shipped, and the same loop fed the exact states: what the filter
    # noise (σ = 4 N) adds to the deviation floor.
    loops = (("filtered", {}, ""),
             ("exact states", {"control.mode": "exact", "filter.enabled": False},
              " --set control.mode=exact --set filter.enabled=false"))
    runs = {}
    for label, overrides, flags in loops:
        run_path = rep.runs / f"track_optimal_fig8{'_exact' if overrides else ''}.h5"
        if rep.reuse and run_path.exists():
            print(f"  {run_path.stem}: reused {run_path}", flush=True)
        else:
            start = time.perf_counter()
            sc = load_scenario(scenario_path).with_values(overrides)
            save_run(run_scenario(sc, backend=rep.backend), run_path)
            print(f"  {run_path.stem}: {time.perf_counter() - start:.1f} s", flush=True)
        runs[label] = (load_run(run_path),
                       f"`tetherocp simulate {_shown(scenario_path)}{flags} -o track.h5`")
    _, paper_run = rep.run("simulate_dumbbell_fig8", tag="fig7_sigma4")
    runs["paper's law, filtered (Fig. 7)"] = (
        load_run(paper_run), "`tetherocp simulate simulate_dumbbell_fig8 -o fig7.h5`")
    track = runs["filtered"][0]
    rows, fig, axes = [], *plt.subplots(1, 2, figsize=(11, 4))
    for label, (run, cmd) in runs.items():
        dev = _per_orbit(run, "tip")
        pick = [k for k in (0, 1, 4, 9) if k < dev.size] + [dev.size - 1]
        mu = (laws[1][1] if label.startswith("paper") else orbit).max_multiplier
        rows.append([f"{label if label.startswith('paper') else 'optimum, ' + label} "
                     f"(open-loop max \\|μ\\| {mu:.3f})",
                     " / ".join(f"{dev[k]:.0f}" for k in pick),
                     f"{np.median(dev[-10:]):.0f}", f"{np.max(np.abs(run['control/u'])):.3g}",
                     run.attrs.get("status", "ok"), cmd])
        axes[0].semilogy(np.arange(1, dev.size + 1), dev, marker=".", label=label)
    rep.table("Closed loop around the Figs. 7-8 optimum (energy-rate feedback k1 = 3, the "
              "paper's Fig. 7 settings: σ = 4 N, N(0, 0.1 rad) on the initial state, 30 "
              "orbits): largest tip deviation from the reference per orbit",
              ["loop", "orbits 1 / 2 / 5 / 10 / last, m", "median of the last 10, m",
               "peak ε", "status", "command"], rows)
    axes[0].set_xlabel("orbit")
    axes[0].set_ylabel("largest tip deviation from the reference, m")
    axes[0].legend(fontsize=7)
    orbits = track["time/nu"] / (2 * np.pi)
    first = orbits <= 3
    axes[1].plot(orbits[first], track["control/u"][first], lw=0.7, label="applied")
    axes[1].plot(orbits[first], track["control/u_ref"][first], lw=0.9, label="optimal law")
    axes[1].set_xlabel("orbits")
    axes[1].set_ylabel("ε (dimensionless current)")
    axes[1].legend(fontsize=7)
    for a in axes:
        a.grid(alpha=0.3)
    png = save(fig, rep.out / "optimal_current_tracking.png")
    rep.figure(png, "Closed loop around the Figs. 7-8 drag optimum: tip deviation per orbit "
               "(a), applied current and the optimal law (b)")

    # The trade-off curve.
    curve = _tradeoff(rep)
    rep.table("Trade-off: the most mean drag with |θ|, |φ| ≤ b (45° dumbbell, 0 ≤ ε ≤ 2, "
              "4 harmonics, N = 150; continuation from b = 25° down and from 30° up)",
              ["b, deg", "F̄_y, N", "mean I, A", "max \\|θ\\|, deg", "max \\|φ\\|, deg",
               "max \\|μ\\|", "IPOPT iterations", "status"],
              [[r["bound_deg"], f"{r['mean_force_N']:.4f}", f"{r['mean_current_A']:.4g}",
                f"{r['in_plane_deg']:.2f}", f"{r['out_of_plane_deg']:.2f}",
                f"{r['max_mu']:.4g}", r["iterations"], r["status"]] for r in curve])
    fig, ax = plt.subplots(figsize=(6, 4))
    ok = [r for r in curve if not r["status"].startswith("failed")]
    ax.plot([r["bound_deg"] for r in ok], [-r["mean_force_N"] for r in ok], marker="o")
    ax.set_xlabel("libration bound b on |θ|, |φ|, deg")
    ax.set_ylabel("mean deorbit drag −F̄_y, N")
    ax.grid(alpha=0.3)
    png = save(fig, rep.out / "optimal_current_tradeoff.png")
    rep.figure(png, "Most mean drag against the libration bound (45° dumbbell, 0 ≤ ε ≤ 2)")
    rep.notes.append("Optimal current: the optimum's libration bound is the paper orbit's "
                     "own amplitude at its nodes (rounded up), its mean current the paper's, "
                     "0 ≤ I ≤ twice the mean; Fig. 9 at N = 80 (the flexible KKT cost, see "
                     "README). The tracking scenario and its problem file are written to "
                     "runs/ from the optimum, so no stale copy ships.")


def _shown(path: Path) -> str:
    """A path as a command would name it: relative to the working folder when inside it."""
    try:
        return str(path.resolve().relative_to(Path.cwd()))
    except ValueError:
        return str(path)

SECTIONS = {
    "orbits": orbits_section,
    "dumbbell-estimation": dumbbell_estimation,
    "flexible-estimation": flexible_estimation,
    "dumbbell-closed-loop": dumbbell_closed_loop,
    "flexible-feedback": flexible_feedback,
    "case4": case4,
    "noise-readings": noise_readings,
    "divergence": divergence_rates,
    "lateral-readings": lateral_readings,
    "closed-loop-multipliers": closed_loop_multipliers,
    "fig10-disturbance": libration_only_disturbance,
    "fig7-evidence": fig7_evidence,
    "optimal-current": optimal_current,
    "consistency": consistency_section,
    "consistency-diagnosis": diagnosis_section,
    "consistency-remedies": remedies_section,
    "literal-start": literal_section,
    "nmpc": nmpc_section,
}


def main(argv: list[str] | None = None) -> int:
    """Entry point: ``python -m tetherocp.paper [--quick] [--out report]``.

    Parameters
    ----------
    argv : list of str, optional
        The arguments (default: ``sys.argv[1:]``).

    Returns
    -------
    int
        The exit status, 0.
    """
    parser = argparse.ArgumentParser(prog="python -m tetherocp.paper",
                                     description="Run every experiment of the paper and write "
                                     "report/README.md with the figures.")
    parser.add_argument("--out", default="report", help="output folder (default: report)")
    parser.add_argument("--quick", action="store_true", help="one orbit per run, fewer σ")
    parser.add_argument("--backend", default="auto", choices=("vm", "c", "auto"))
    parser.add_argument("--only", nargs="*", choices=list(SECTIONS), help="run these sections")
    parser.add_argument("--reuse", action="store_true",
                        help="read runs already in OUT/runs instead of running them again")
    args = parser.parse_args(argv)
    rep = Report(Path(args.out), args.backend, args.quick, args.reuse)
    start = time.perf_counter()
    for name, section in SECTIONS.items():
        if args.only and name not in args.only:
            continue
        section(rep)
    path = rep.write(time.perf_counter() - start)
    print(f"wrote {path}")
    return 0

