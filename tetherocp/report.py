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

from tetherocp.periodic.orbit import load as load_orbit
from tetherocp.plots import plot_orbit, plot_run, plt, save
from tetherocp.scenario import load_scenario
from tetherocp.simulation import run_scenario
from tetherocp.simulation.runfile import load_run, save_run

ROOT = Path(__file__).resolve().parent.parent
PROBLEMS = ROOT / "problems"
L_M = 10_000.0  # tether length of every paper configuration, m
SIGMAS = np.round(np.arange(0.25, 5.0001, 0.25), 2)


def _cell(v) -> str:
    if isinstance(v, float):
        return "" if np.isnan(v) else f"{v:.4g}"
    return str(v)


class Report:
    """Collects table rows and figures while the experiments run."""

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
        """A further markdown table under ``title``."""
        lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
        for row in rows:
            lines.append("| " + " | ".join(_cell(v) for v in row) + " |")
        self.tables.append((title, lines))

    def row(self, quantity: str, paper, ours: float, command: str, unit: str = "") -> None:
        ratio = (ours / paper) if isinstance(paper, int | float) and paper else float("nan")
        self.rows.append((quantity, paper, ours, ratio, command, unit))

    def figure(self, path: Path, caption: str) -> None:
        self.figures.append((path.name, caption))

    def scenario(self, name: str, **overrides):
        sc = load_scenario(PROBLEMS / f"{name}.toml")
        if self.quick:
            sc = sc.with_value("run.orbits", min(sc.run.orbits, 1.0))
            sc = sc.with_value("run.metric_orbits", min(sc.run.metric_orbits, 1.0))
        return sc.with_values(overrides)

    def run(self, name: str, tag: str | None = None, **overrides):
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
    print("periodic orbits", flush=True)
    for stem, paper in (("dumbbell_i45_eps1.5", "Fig. 4"), ("dumbbell_i25_eps1.2_var", "Figs. 7-8"),
                        ("flexible_n8_fig9", "Fig. 9 (unstable)"),
                        ("flexible_n8_case4", "Fig. 22a")):
        orbit = load_orbit(ROOT / "solutions" / f"{stem}.h5")
        for method, stab in orbit.stability.items():
            rep.row(f"{stem}: max \\|μ\\| ({method})", paper, stab.max_modulus,
                    f"tetherocp periodic problems/{stem}.toml -o {stem}.h5")
        png = rep.out / f"orbit_{stem}.png"
        plot_orbit(orbit, png)
        rep.figure(png, f"Periodic orbit {stem} ({paper})")


def dumbbell_estimation(rep: Report) -> None:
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
    """Every headline number under each process-noise reading, with filter consistency."""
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
    """Start-up divergences over 100 seeds (``tetherocp sweep``), literal and default start."""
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
    """Figs. 11-17 and case 4 under each reading of ℰ (and the sign it needs)."""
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
    much of the disturbance is in the lateral modes at the start."""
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
    """What sets the Fig. 7 angle errors: the process noise, or the tension measurements."""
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
}


def main(argv: list[str] | None = None) -> int:
    """Entry point: ``python -m tetherocp.report [--quick] [--out report]``."""
    parser = argparse.ArgumentParser(prog="python -m tetherocp.report",
                                     description="Run every experiment of the paper and write "
                                     "report/README.md with the figures.")
    parser.add_argument("--out", default=str(ROOT / "report"), help="output folder")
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


if __name__ == "__main__":
    raise SystemExit(main())
