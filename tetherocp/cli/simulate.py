"""``tetherocp estimate`` and ``simulate``: one run of a scenario, stored as HDF5.

``estimate`` runs open-loop scenarios (truth, sensors, SR-UKF), ``simulate`` closed-loop
ones (the scenario's controller on exact or estimated states); both through
:func:`tetherocp.simulation.run_scenario`.
"""

from __future__ import annotations

from tetherocp.cli.common import QUIET_HELP, CommandError
from tetherocp.problem import ProblemError

__all__ = ["register"]


def register(subparsers) -> None:
    """Register ``tetherocp estimate`` and ``simulate`` on the ``tetherocp`` sub-parsers.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        From ``ArgumentParser.add_subparsers``; each parser it adds sets ``func`` to its
        handler.
    """
    for name, text in (("estimate", "run an open-loop estimation scenario"),
                       ("simulate", "run a closed-loop scenario (filter + controller + truth)")):
        law = (" The controller is the scenario's [control] law: energy-rate feedback, or "
               "model predictive control of the current within the tether's [current] "
               "limits (law = \"nmpc\"; e.g. simulate_fig9_nmpc)." if name == "simulate" else "")
        p = subparsers.add_parser(name, help=text, description=text[0].upper() + text[1:] + ", and "
                                  "store truth, estimates, covariances, current, measurements and "
                                  "metrics as HDF5." + law)
        p.add_argument("scenario", help="scenario TOML (see problems/)")
        p.add_argument("-o", "--output", required=True, help="output HDF5 run file")
        p.add_argument("--set", action="append", metavar="TABLE.KEY=VALUE",
                       help="override a scenario setting, e.g. --set sensors.tension_std_N=4")
        p.add_argument("-q", "--quiet", action="store_true", help=QUIET_HELP)
        p.add_argument("--backend", choices=("vm", "c", "auto"), default="auto",
                       help="where the per-step kernels run: compiled C (auto, the default, "
                       "when a C compiler is found; built once into the kernel cache, the "
                       "first build of an n = 8 filter takes a while) or CasADi's VM; both "
                       "give the same numbers")
        p.set_defaults(func=_cmd_run)


def _cmd_run(args) -> int:
    from tetherocp.estimation import NonFiniteFilterError
    from tetherocp.io import check_output
    from tetherocp.scenario import load_scenario, parse_overrides
    from tetherocp.simulation import run_scenario
    from tetherocp.simulation.runfile import save_run

    scenario = load_scenario(args.scenario).with_values(parse_overrides(args.set), origin="--set")
    if args.command == "estimate" and scenario.control.mode != "open":
        raise ProblemError(f"{args.scenario}: control.mode = {scenario['control']['mode']!r}; "
                           "'tetherocp estimate' runs open-loop scenarios (use 'simulate')")
    check_output(args.output, _scenario_inputs(scenario))
    try:
        result = run_scenario(scenario, progress=not args.quiet, backend=args.backend)
    except (NonFiniteFilterError, FloatingPointError) as exc:
        raise CommandError(f"{scenario.name}: {exc}") from None
    save_run(result, args.output)
    if result.status == "diverged":
        # A diverged run is a result: its file is kept (status "diverged") for plotting.
        d = result.divergence
        raise CommandError(f"{scenario.name}: diverged at step {d['step']} ({d['stage']}): "
                           f"{d['reason']}; wrote {args.output} with status 'diverged'")
    from tetherocp.simulation.metrics import summary_lines

    m = result.metrics
    print(f"{scenario.name}: {m['orbits']:.2f} orbits in {m['wall_seconds']:.1f} s "
          f"({_run_kind(scenario)})")
    for line in summary_lines(m, scenario.control.mode, _metric_window(scenario, m)):
        print(f"  {line}")
    print(f"wrote {args.output}")
    return 0


def _run_kind(scenario) -> str:
    """What a run is, in a few words: its truth, filter and feedback."""
    parts = [f"truth n = {scenario.truth_problem().model.n}"]
    if scenario.filter.enabled:
        parts.append(f"SR-UKF n = {scenario.filter_problem().model.n}")
    else:
        parts.append("no filter")
    parts.append({"open": "open loop", "exact": "exact-state feedback",
                  "filtered": "feedback on the estimate"}.get(scenario.control.mode,
                                                            scenario.control.mode))
    return ", ".join(parts)


def _metric_window(scenario, metrics) -> str:
    """The window the run's mean errors cover, in words that match what was computed.

    The metrics average over the final ``run.metric_orbits`` orbits, or over the whole run
    when it is shorter than that.
    """
    window = scenario.run.metric_orbits
    ran = float(metrics.get("orbits", scenario.run.orbits))
    if window >= ran - 1e-9:
        return f"over the whole run ({ran:.2f} orbits)"
    return f"over the final {window:g} orbit{'s' if window != 1 else ''}"


def _scenario_inputs(scenario) -> list[tuple[str, object]]:
    """The files a scenario's run reads: no output may be one of them."""
    return [("scenario file", scenario.source), ("problem file", scenario.problem.source),
            ("reference orbit", scenario.reference_path)]
