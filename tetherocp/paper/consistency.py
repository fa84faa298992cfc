"""The report's consistency sections: the filter's NEES over seeds, its diagnosis, remedies,
tuned process noise and the paper's literal start.

Every number comes from :func:`tetherocp.sweep.consistency.run_consistency` (M seeds on
Dask, common random numbers) or from a ``tetherocp sweep`` over seeds, run here; a quick
report (``--quick``) uses fewer seeds and shorter runs and says so.
"""

from __future__ import annotations

import numpy as np

from tetherocp.data import problems_dir
from tetherocp.sweep.consistency import plot_consistency, run_consistency, save_consistency

#: Every shipped filtered scenario, with the run length of its consistency check (orbits;
#: the flexible runs are shortened to half an orbit, 2,850 one-second steps, as the
#: filter's NEES settles within the first tenth of an orbit).
SHIPPED = (("estimate_dumbbell_fig6", 1.0), ("simulate_dumbbell_fig8", 3.0),
           ("estimate_case1", 0.5), ("estimate_case2", 0.5), ("estimate_case3", 0.5),
           ("simulate_case4_filtered", 0.5), ("demo_fig9_filtered", 0.5))

#: The remedies measured side by side on cases 1 and 4, as settings over the shipped ones.
REMEDIES = (
    ("the paper's filter (shipped)", ()),
    ("P0 = Q + the start's error covariance", (("filter.initial_covariance_scale", 1.0),)),
    ("ensemble start-up, 300 s", (("filter.startup", "ensemble"),)),
    ("decaying Q (100 Q fading over 300 s)", (("filter.noise_schedule", "decaying"),)),
    ("adaptive Q (mean NIS of 10 fusions)", (("filter.noise_schedule", "adaptive"),)),
    ("κ = 0", (("filter.kappa", 0.0),)),
    ("`density` reading of Q", (("filter.process_noise", "density"),)),
)


def _row(label: str, r) -> list:
    c = r.stats
    nx = c.state_dim
    nis = ", ".join(f"{k} {v['anis']:.2f}" for k, v in c.nis.items())
    worst = int(np.argmax(c.normalised_rms))
    return [label, f"{c.runs + c.diverged + r.failed}", f"{c.diverged}",
            f"{c.anees / nx:.3g}", f"{c.nees_band.lower / nx:.3g}–{c.nees_band.upper / nx:.3g}",
            f"{100 * c.inside:.0f} %", nis, f"{100 * c.within_99:.1f} %",
            f"{r.state_names[worst]} {c.normalised_rms[worst]:.2f}",
            f"{r.position_error_m:.3g}", c.verdict]


_HEADER = ["scenario", "runs", "diverged", "ANEES / nx", "95 % band / nx", "ANEES(t) in band",
           "ANIS per sensor", "within 99 % bounds", "worst state (rms e/σ)",
           "mean position error, m", "verdict"]


def _check(rep, name: str, orbits: float, settings=(), runs: int = 50):
    runs = 8 if rep.quick else runs
    orbits = min(orbits, 0.1) if rep.quick else orbits
    return run_consistency(problems_dir() / f"{name}.toml", runs,
                           [("run.orbits", orbits), *settings], progress=False,
                           backend=rep.backend)


def consistency_section(rep) -> None:
    """ANEES of every shipped filtered scenario (and its tuned variant) over 50 seeds.

    Parameters
    ----------
    rep : tetherocp.paper.report.Report
        The report being written (its run folder, back end and ``quick`` flag).
    """
    print("filter consistency (50 seeds per scenario)", flush=True)
    rows = []
    for name, orbits in SHIPPED:
        for variant in (name, f"{name}_tuned"):
            if not (problems_dir() / f"{variant}.toml").is_file():
                continue
            r = _check(rep, variant, orbits)
            rows.append(_row(f"`{variant}` ({orbits if not rep.quick else 0.1:g} orbits)", r))
            if variant.startswith("estimate_case1"):
                out = rep.runs / f"consistency_{variant}.h5"
                save_consistency(r, out)
                png = plot_consistency(out, rep.out / f"consistency_{variant}.png")
                rep.figure(png, f"Consistency of {variant}: ANEES(t) and NIS(t) in their 95 % "
                                "bands, rms normalised error per state")
            print(f"  {variant}: ANEES {r.stats.anees / r.stats.state_dim:.2f} nx", flush=True)
    rep.table("Filter consistency over seeds (`tetherocp consistency NAME -M 50 --set "
              "run.orbits=…`)", _HEADER, rows)


def remedies_section(rep) -> None:
    """The remedies of the diagnosis side by side on cases 1 and 4 (50 seeds each).

    Parameters
    ----------
    rep : tetherocp.paper.report.Report
        The report being written (its run folder, back end and ``quick`` flag).
    """
    print("consistency remedies", flush=True)
    rows = []
    for name in ("estimate_case1", "simulate_case4_filtered"):
        for label, settings in REMEDIES:
            r = _check(rep, name, 0.5, settings)
            rows.append(_row(f"{name}: {label}", r))
            print(f"  {name} / {label}: ANEES {r.stats.anees / r.stats.state_dim:.2f} nx",
                  flush=True)
    rep.table("Remedies side by side (50 seeds × 0.5 orbit, rigid start as shipped)", _HEADER,
              rows)


def diagnosis_section(rep) -> None:
    """The unscented transform against Monte Carlo, and the sensors' observability.

    Parameters
    ----------
    rep : tetherocp.paper.report.Report
        The report being written (its run folder, back end and ``quick`` flag).
    """
    from tetherocp.scenario import load_scenario
    from tetherocp.simulation import build_experiment
    from tetherocp.simulation.diagnosis import observability_gramian, transform_check

    print("transform and observability diagnosis", flush=True)
    exp = build_experiment(load_scenario(problems_dir() / "estimate_case1.toml"))
    samples = 500 if rep.quick else 2000
    rows = []
    for sa, sr, label in ((0.003, 0.003, "0.003 rad, 0.003 per unit ν"),
                          (0.01, 0.01, "0.01, 0.01"), (0.1, 0.1, "0.1, 0.1 (the literal start)"),
                          (0.0316, 3.16, "P0 = 100 Q: 0.032, 3.2")):
        for steps in (1, 10):
            t = transform_check(exp, sa, sr, steps=steps, samples=samples)
            rows.append([label, f"{steps} s", f"{t.state_spread['angles']:.2f}",
                         f"{t.state_spread['rates']:.2f}",
                         f"{t.measurement_spread['tension']:.2f}",
                         f"{t.measurement_spread['gps']:.2f}",
                         f"{t.measurement_bias['tension']:.2f}",
                         f"{t.tension_mean_N[0]:.3g} / {t.tension_mean_N[1]:.3g} / "
                         f"{t.tension_mean_N[2]:.3g}"])
    rep.table(f"The unscented transform against Monte Carlo ({samples} draws), case 1 at "
              "its start, the paper's α, β, κ",
              ["independent prior σ (angles, rates)", "after", "spread MC/UT: angles",
               "rates", "tension", "GPS", "tension mean off by (MC σ)",
               "tension |mean|, N: UT / MC / at the mean"], rows)
    g = observability_gramian(exp, 600.0, 0.0316, 3.16)
    rows = [[f"{i + 1}", f"{v:.3g}", f"{100 * s:.0f} %"]
            for i, (v, s) in enumerate(zip(g.eigenvalues, g.shape_fraction, strict=True))
            if i < 6 or i >= len(g.eigenvalues) - 2]
    rep.table(f"Empirical observability Gramian of case 1 over 600 s ({g.measurements} "
              "fusions of tension and GPS), in units of P0 = 100 Q: smallest and largest "
              "eigenvalues", ["rank", "eigenvalue", "weight on the shape"], rows)


#: The literal start's scenarios (independent N(0, 0.1) on every state, P0 = 100 Q).
LITERAL = ("estimate_case1_literal", "simulate_case4_filtered_literal")

#: What is tried on the literal start, over 100 seeds of 0.1 orbit (570 s) each: the paper's
#: filter; the ensemble start-up (its members drawn from P0 = 100 Q); the same with P0 that
#: also holds the start's own error covariance (0.1² on every state), the start the filter
#: is actually given.
LITERAL_REMEDIES = (
    ("the paper's filter", ()),
    ("ensemble start-up, 300 s", (("filter.startup", "ensemble"),)),
    ("ensemble start-up, P0 = 100 Q + the start's covariance",
     (("filter.startup", "ensemble"), ("filter.initial_covariance", "with_error"))),
)

#: The literal start as settings over a shipped (rigid-start) scenario of cases 1-4.
LITERAL_START = (("filter.initial_error", "independent"),
                 ("filter.initial_covariance", "as_given"))

#: The paper's case 1-4 errors (subsatellite, midpoint: mean absolute position error over
#: the final four orbits, m) and the scenarios that run them.
CASES = (("case 1", "estimate_case1", 1.34, 5.00), ("case 2", "estimate_case2", 2.66, 34.54),
         ("case 3", "estimate_case3", 1.50, 8.53),
         ("case 4", "simulate_case4_filtered", 1.32, 6.53))


def _divergences(rep, variant: str, settings, runs: int) -> tuple[int, int]:
    from dataclasses import replace

    from tetherocp.sweep import load_results, run_sweep
    from tetherocp.sweep.consistency import consistency_sweep

    sweep = consistency_sweep(problems_dir() / f"{variant}.toml", runs,
                              [("run.orbits", 0.1), *settings], seed=100)
    out = rep.runs / f"literal_{variant}_{len(settings)}.h5"
    run_sweep(replace(sweep, traces=False, backend=rep.backend), out, overwrite=True,
              progress=False)
    status = np.asarray(load_results(out).table["status"]).astype(str)
    return int(np.sum(status == "diverged")), int(status.size)


def literal_section(rep) -> None:
    """Divergences of the paper's literal start over 100 seeds, with the remedies, and the
    case 1-4 errors under the literal start beside the paper's and the rigid start's.

    Parameters
    ----------
    rep : tetherocp.paper.report.Report
        The report being written (its run folder, back end and ``quick`` flag).
    """
    print("literal start (100 seeds)", flush=True)
    runs = 10 if rep.quick else 100
    rows = []
    for name in LITERAL:
        for variant in (name, name.replace("_literal", "_tuned_literal")):
            if not (problems_dir() / f"{variant}.toml").is_file():
                continue
            for label, settings in LITERAL_REMEDIES:
                diverged, total = _divergences(rep, variant, settings, runs)
                rows.append([f"`{variant}`", label, f"{diverged} / {total}"])
                print(f"  {variant} / {label}: {rows[-1][-1]} diverged", flush=True)
    rep.table("The paper's literal start: runs that leave their bounds (0.1 orbit each)",
              ["scenario", "filter", "diverged"], rows)

    print("cases 1-4 under the literal start", flush=True)
    starts = (("rigid start (shipped)", ()), ("literal start, the paper's filter", LITERAL_START),
              ("literal start, ensemble start-up",
               (*LITERAL_START, ("filter.startup", "ensemble"))))
    rows = []
    for case, name, tip_paper, mid_paper in CASES:
        for label, settings in starts:
            tag = f"literal_cases_{name}_{len(settings)}"
            result, path = rep.run(name, tag=tag, **{k.replace(".", "__"): v
                                                     for k, v in settings})
            m = result.metrics
            status = _status(path)
            tip, mid = m.get("tip_error_abs_mean_m", np.nan), m.get("midpoint_error_abs_mean_m",
                                                                     np.nan)
            rows.append([case, label, f"{tip_paper:g} / {mid_paper:g}",
                         f"{tip:.3g} ({tip / tip_paper:.2f}×) / {mid:.3g} "
                         f"({mid / mid_paper:.2f}×)" + ("" if status == "ok" else
                                                        f" {status}")])
            print(f"  {case} / {label}: {rows[-1][-1]}", flush=True)
    rep.table("Cases 1-4 under the paper's literal start (seed 1, the scenarios' full length): "
              "mean absolute position error over the final four orbits",
              ["case", "start", "paper: subsatellite / midpoint, m",
               "ours: subsatellite / midpoint, m"], rows)


def _status(path) -> str:
    """A run file's status attribute (``"ok"``, ``"diverged"``)."""
    from tetherocp.simulation.runfile import load_run

    return str(load_run(path).attrs.get("status", "ok"))
