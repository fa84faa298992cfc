"""The ``tetherocp`` command line.

Every command reports a one-line reason and exits non-zero on bad input (status 2) or on
failure (status 1); no command leaves a partial output file behind (files are written
atomically, after the computation succeeded). Output paths are checked before the work
starts (:func:`tetherocp.io.check_output`), so a bad output fails at once.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import warnings
from pathlib import Path

from tetherocp import progress
from tetherocp.constants import NODES_RANGE
from tetherocp.problem import ProblemError, load_problem
from tetherocp.provenance import __version__

EXIT_FAILURE = 1
EXIT_BAD_INPUT = 2
#: Status when the reader of our output went away (``tetherocp show … | head``): what a
#: process killed by SIGPIPE reports (128 + 13), but without a traceback.
EXIT_BROKEN_PIPE = 141

#: Polynomial degrees N the periodic-orbit commands accept: below 10 no libration orbit is
#: resolved, above 1000 the dense collocation matrices grow past what the machine holds
#: (the work is O(N^2) per state and the paper used 150).
#: Continuation steps accepted by ``tetherocp continue``.
STEPS_RANGE = (1, 10_000)
#: Most filter steps one closed-loop or estimation run may take (about 110 orbits of the
#: paper's 6870 km orbit at 1 s); a run beyond it would take days.


#: What ``-q`` turns off, for every command that has it.
_QUIET_HELP = "print no progress on stderr (what is being built, compiled or solved, and how far)"


class CommandError(RuntimeError):
    """A command failed for a reason worth one line (exit status 1)."""


def _int_in(lo: int, hi: int):
    """An argparse type: an integer from ``lo`` to ``hi``."""
    def parse(text: str) -> int:
        try:
            n = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if not lo <= n <= hi:
            raise argparse.ArgumentTypeError(f"{n} is out of range; expected {lo} to {hi}")
        return n
    return parse


def _finite_float(text: str) -> float:
    """An argparse type: a finite number (argparse's ``float`` takes ``inf`` and ``nan``)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return v


def _orbits(text: str) -> float:
    v = _finite_float(text)
    if not 0 < v <= 1000:
        raise argparse.ArgumentTypeError(f"{v:g} is out of range; expected orbits in (0, 1000]")
    return v


def _cmd_demo(args) -> int:
    from tetherocp.demo import DEFAULT_SCENARIO, print_summary, run_demo
    from tetherocp.io import check_output_dir

    check_output_dir(args.out)
    summary = run_demo(args.scenario or DEFAULT_SCENARIO, out_dir=args.out, orbits=args.orbits,
                       progress=not args.quiet)
    print_summary(summary)
    return 0


def _cmd_periodic(args) -> int:
    from tetherocp.io import check_output
    from tetherocp.periodic.orbit import SolveError, solve

    problem = load_problem(args.problem)
    check_output(args.output, [("problem file", problem.source), ("guess orbit", args.guess)])
    methods = ("collocation",) if args.no_integration else ("collocation", "integration")
    try:
        orbit = solve(problem, nodes=args.nodes, guess=args.guess, stability=methods)
    except SolveError as exc:
        raise CommandError(str(exc)) from None
    orbit.save(args.output)
    print(f"{problem.name}: {orbit.status} in {orbit.iterations} iterations, "
          f"{orbit.solve_seconds:.2f} s ({orbit.solver}, N = {args.nodes})")
    _print_stability(orbit)
    print(f"wrote {args.output}")
    return 0


def _cmd_optimize(args) -> int:
    from tetherocp.io import check_output
    from tetherocp.periodic.optimal import OptimizeError, optimize
    from tetherocp.periodic.orbit import SolveError

    problem = load_problem(args.problem)
    if problem.optimize is None:
        raise ProblemError(f"{problem.source}: no [optimize] table (see "
                           "problems/optimize_dumbbell_drag.toml)")
    check_output(args.output, [("problem file", problem.source), ("guess orbit", args.guess)])
    methods = ("collocation",) if args.no_integration else ("collocation", "integration")
    try:
        orbit = optimize(problem, nodes=args.nodes, guess=args.guess, stability=methods)
    except (OptimizeError, SolveError) as exc:
        raise CommandError(str(exc)) from None
    orbit.save(args.output)
    opt = orbit.optimum
    unit = "deg" if opt.objective == "libration" else "N"
    print(f"{problem.name}: {opt.status} in {opt.iterations} iterations, "
          f"{opt.solve_seconds:.2f} s (ipopt, N = {orbit.nodes - 1}, {opt.parametrization})")
    print(f"  objective {opt.objective}: {opt.objective_value:.6g} {unit}; mean along-track "
          f"force {opt.mean_force_N:.6g} N (negative: deorbit), mean current "
          f"{opt.mean_current_A:.6g} A")
    _print_active(opt)
    _print_stability(orbit)
    print("optimal law (for a problem file):")
    print(opt.current_table.rstrip())
    print(f"wrote {args.output}")
    return 0


def _print_active(opt) -> None:
    groups: dict[str, list] = {}
    for row in opt.constraints:
        groups.setdefault((row["name"], row["bound"]), []).append(row)
    if not groups:
        print("  active constraints: none")
    for (name, bound), rows in groups.items():
        mults = [r["multiplier"] for r in rows]
        print(f"  active {name} ({bound}) at {len(rows)} node(s): multipliers "
              f"{min(mults):.3g} to {max(mults):.3g}")


def _cmd_continue(args) -> int:
    from tetherocp.io import check_output
    from tetherocp.periodic.continuation import continue_orbit
    from tetherocp.periodic.orbit import SolveError

    problem = load_problem(args.problem)
    check_output(args.output, [("problem file", problem.source), ("guess orbit", args.guess)])
    try:
        branch = continue_orbit(problem, args.param, args.to, steps=args.steps, nodes=args.nodes,
                                method=args.method, guess=args.guess, progress=not args.quiet)
    except SolveError as exc:
        raise CommandError(str(exc)) from None
    branch.save(args.output)
    branch.print_summary()
    reached = branch.points[-1].value
    if (reached - args.to) * (args.to - branch.points[0].value) < -1e-12 * max(1.0, abs(args.to)):
        print(f"note: the branch ended at {args.param} = {reached:.6g} before reaching {args.to:g}")
    print(f"wrote {args.output}")
    return 0


def _print_stability(orbit) -> None:
    import numpy as np

    for s in orbit.stability.values():
        mus = ", ".join(f"{abs(m):.6g}" for m in s.multipliers[:6])
        more = " …" if len(s.multipliers) > 6 else ""
        print(f"  |μ| by {s.method}: {mus}{more}  (max {s.max_modulus:.8g}, {s.seconds:.2f} s)")
    if len(orbit.stability) > 1:
        a, b = (np.sort_complex(s.multipliers) for s in orbit.stability.values())
        print(f"  methods agree to {np.max(np.abs(a - b)):.2e}")
    amp = orbit.amplitudes_deg()
    print(f"  amplitude: in-plane {amp['in_plane_deg']:.3f} deg, "
          f"out-of-plane {amp['out_of_plane_deg']:.3f} deg")


class _Reading:
    """Turn any error while a file is read into a one-line :class:`FileFormatError`.

    The readers check schema, members and shapes first; this is the net under them, so a
    file damaged in a way no check foresaw is still reported as bad input, not a traceback.
    """

    def __init__(self, path):
        self.path = path

    def __enter__(self):
        return self

    def __exit__(self, kind, exc, tb):
        from tetherocp.io import FileFormatError, OutputWriteError

        if exc is None or isinstance(exc, ProblemError | FileFormatError | CommandError
                                     | OutputWriteError | BrokenPipeError):
            # Already worded, or not the input's fault: an output that could not be
            # written, a reader of stdout that went away (`show … | head`).
            return False
        if isinstance(exc, OSError) and exc.filename not in (None, str(self.path)):
            return False  # another file's fault, not this input's
        if isinstance(exc, KeyError | TypeError | IndexError | ValueError | RuntimeError
                      | AttributeError | OSError | ZeroDivisionError):
            raise FileFormatError(f"{self.path}: inconsistent file ({type(exc).__name__}: "
                                  f"{_first_line(exc)})") from None
        return False


def _show_orbit(path, schema: str, orbit) -> None:
    print(f"{path}: periodic orbit ({schema})")
    print(f"  problem: {orbit.problem.name} — {orbit.problem.description}")
    print(f"  model: {orbit.problem.model!r}")
    print(f"  current: {orbit.problem.current}")
    print(f"  solver: {orbit.solver}, status {orbit.status}, {orbit.iterations} iterations, "
          f"{orbit.solve_seconds:.3f} s, N = {orbit.nodes - 1}, residual {orbit.max_residual:.2e}")
    _print_stability(orbit)
    if getattr(orbit, "optimum", None) is not None:
        opt = orbit.optimum
        unit = "deg" if opt.objective == "libration" else "N"
        print(f"  optimum: {opt.objective} = {opt.objective_value:.6g} {unit}, mean "
              f"along-track force {opt.mean_force_N:.6g} N, mean current "
              f"{opt.mean_current_A:.6g} A ({opt.parametrization}, {opt.status})")
        _print_active(opt)
        print("  optimal law:")
        for line in opt.current_table.rstrip().splitlines():
            print(f"    {line}")


def _show_branch(path, schema: str, branch) -> None:
    branch.print_summary()


def _show_run(path, schema: str, run) -> None:
    from tetherocp.simulation.metrics import summary_lines

    a = run.attrs
    filtering = "estimate/x" in run
    print(f"{path}: run ({schema}) of scenario {a.get('scenario_name')}, status "
          f"{a.get('status', 'ok')}")
    if filtering:
        print(f"  mode {a.get('mode')}, truth n = {a.get('truth_n')}, filter n = "
              f"{a.get('filter_n')}, filter step {a.get('step_s')} s, measurements every "
              f"{a.get('measurement_interval_s')} s")
    else:
        print(f"  mode {a.get('mode')}, truth n = {a.get('truth_n')}, no filter, control "
              f"step {a.get('step_s')} s")
    for line in summary_lines(run.metrics, str(a.get("mode")),
                              f"over the final {float(run.metrics.get('metric_orbits', 0)):g} "
                              "orbits"):
        print(f"  {line}")
    print("  metrics:")
    for key, value in sorted(run.metrics.items()):
        try:
            v = float(value)
        except (TypeError, ValueError):
            print(f"    {key}: {value}")
            continue
        # NaN is how a settling time says "never" (the run ended before it settled)
        text = "never" if math.isnan(v) and key.endswith("_orbits") else f"{v:.6g}"
        print(f"    {key}: {text}")


def _show_sweep(path, schema: str, results) -> None:
    from tetherocp.sweep.report import show_sweep

    show_sweep(results)


# What `show` prints for each kind of result file (tetherocp.results.KINDS).
_VIEWERS = {"orbit": _show_orbit, "optimum": _show_orbit, "branch": _show_branch,
            "run": _show_run, "sweep": _show_sweep}


def _cmd_show(args) -> int:
    from tetherocp.results import identify, load_any

    kind, schema = identify(args.file)
    view = _VIEWERS.get(kind)
    if view is None:
        raise ProblemError(f"{args.file}: no viewer for schema {schema!r}")
    with _Reading(args.file):
        view(args.file, schema, load_any(args.file))
    return 0


def _plotter(kind: str):
    """The figure `plot` draws for a kind of result file, or None."""
    if kind == "sweep":
        # apart: the sweep package is not imported for the other kinds
        from tetherocp.sweep.report import plot_sweep

        return plot_sweep
    from tetherocp import plots

    return {"orbit": plots.plot_orbit, "optimum": plots.plot_optimum,
            "branch": plots.plot_branch, "run": plots.plot_run}.get(kind)


def _cmd_plot(args) -> int:
    from tetherocp.io import check_output
    from tetherocp.results import identify, load_any

    kind, schema = identify(args.file)
    out = args.output or str(Path(args.file).with_suffix(".png"))
    check_output(out, [("input file", args.file)])
    plot = _plotter(kind)
    if plot is None:
        raise ProblemError(f"{args.file}: no plot for schema {schema!r}")
    with _Reading(args.file), progress.task(f"drawing {out}"):
        plot(load_any(args.file), out)
    print(f"wrote {out}")
    return 0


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


def _cmd_problems(args) -> int:
    from tetherocp.data import problems_dir, shipped_files, solutions_dir

    if args.keys:
        from tetherocp.scenario import settings_reference

        print(settings_reference(), end="")
        return 0
    if args.copy:
        return _copy_shipped(args.copy, args.dest)
    if args.dest:
        raise ProblemError(f"{args.dest}: a destination is given with --copy NAME [DEST]")
    files = shipped_files()
    width = max(len(f.name) for f in files)
    titles = {"problem": f"problems ({problems_dir()})", "scenario": "scenarios",
              "sweep": "sweeps", "orbit": f"reference orbits ({solutions_dir()})"}
    for kind, title in titles.items():
        group = [f for f in files if f.kind == kind]
        if group:
            print(f"{title}:")
            for f in group:
                print(f"  {f.name:<{width}}  {f.description}")
    print("Name any of these without a path, e.g. 'tetherocp periodic flexible_n8_fig9 -o x.h5'.")
    return 0


def _copy_shipped(name: str, dest: str | None) -> int:
    """``tetherocp problems --copy NAME [DEST]``: a shipped file, copied to edit."""
    import difflib

    from tetherocp.data import shipped, shipped_files
    from tetherocp.io import atomic_write_bytes, check_output

    source = shipped(name, "toml") or shipped(name, "orbit")
    if source is None:
        names = [f.name for f in shipped_files()]
        close = difflib.get_close_matches(Path(name).stem, names, n=3, cutoff=0.6)
        hint = f"; did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
        raise ProblemError(f"{name}: no shipped file of that name{hint} (tetherocp problems "
                           "lists them)")
    target = Path(dest) if dest else Path(source.name)
    if target.is_dir():
        target = target / source.name
    if target.exists():
        raise ProblemError(f"{target}: exists; not overwritten (give another DEST, or remove "
                           "it first)")
    check_output(target, [("shipped file", source)], allow_existing=False)
    atomic_write_bytes(target, source.read_bytes())
    print(f"copied {source} to {target}")
    if source.suffix == ".toml":
        import shlex
        import tomllib

        from tetherocp.data import toml_kind

        data = tomllib.loads(source.read_text(encoding="utf-8"))
        kind = toml_kind(data)
        mode = data.get("control", {}).get("mode", "open") if kind == "scenario" else ""
        command = {"problem": "periodic", "sweep": "sweep",
                   "scenario": "estimate" if mode == "open" else "simulate"}.get(kind)
        if command:
            out = {"periodic": "orbit.h5", "sweep": "results.h5"}.get(command, "run.h5")
            print(f"edit it, then: tetherocp {command} {shlex.quote(str(target))} -o {out}")
        if kind in ("scenario", "sweep"):
            # What a copy names (its problem, reference orbit or base scenario) is looked up
            # beside it first, then among the shipped files: it runs where it was copied to.
            print("the files it names still resolve to the shipped ones (copy those too to "
                  "change them, beside it)")
    return 0


def _resolve_shipped(args) -> None:
    # A positional file argument may name a shipped file ("flexible_n8_fig9"); a path that
    # exists wins. show and plot read HDF5, so there a bare name is a shipped orbit.
    from tetherocp.data import shipped

    for attr in ("problem", "scenario", "sweep", "file", "guess"):
        value = getattr(args, attr, None)
        if isinstance(value, str) and not Path(value).exists():
            kind = "orbit" if attr == "guess" or args.command in ("show", "plot") else "toml"
            found = shipped(value, kind)
            if found is not None:
                setattr(args, attr, str(found))


class _Parser(argparse.ArgumentParser):
    """argparse with the package's error format: one line and exit status 2 (argparse's
    own prints the whole usage first). Sub-command parsers inherit the class."""

    def error(self, message: str):
        _say("error", f"{self.prog}: {message} (see {self.prog} --help)")
        raise SystemExit(EXIT_BAD_INPUT)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every sub-command.

    Returns
    -------
    argparse.ArgumentParser
        The ``tetherocp`` parser; each sub-command's parser sets ``func`` to its handler.
    """
    parser = _Parser(
        prog="tetherocp",
        description="Periodic orbits, estimation and control of electrodynamic tethers.",
        epilog="Exit status: 0 success, 1 failure (solver, divergence, compiler, an output "
        "that could not be written), 2 bad input (a missing, unknown or out-of-range key, an "
        "unreadable file), 130 interrupted (Ctrl-C; a sweep keeps its finished runs), 141 "
        "when the reader of the output went away (e.g. `| head`). Progress goes to stderr "
        "(-q: none). Shipped files go by name: `tetherocp problems` lists them (--copy NAME "
        "copies one to edit, --keys lists every setting).",
    )
    parser.add_argument("--version", action="version", version=f"tetherocp {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser(
        "demo", help="run the built-in default job",
        description="Solve the paper's Fig. 9 periodic orbit with its Floquet stability, store "
        "it as HDF5, run a short closed loop around it (SR-UKF on the tension sensor and the "
        "subsatellite GPS feeding energy-rate control of the current), and write the figures "
        "and a summary under OUT.",
    )
    p.add_argument("scenario", nargs="?",
                   help="closed-loop scenario TOML (default: problems/demo_fig9_filtered.toml)")
    p.add_argument("--out", default="out", help="output folder (default: out)")
    p.add_argument("--orbits", type=_orbits, help="override the scenario's duration, orbits "
                   "(0 to 1000)")
    p.add_argument("-q", "--quiet", action="store_true", help=_QUIET_HELP)
    p.set_defaults(func=_cmd_demo)

    p = sub.add_parser(
        "periodic", help="solve a periodic libration orbit and its stability",
        description="Find the 2π-periodic orbit of PROBLEM by Legendre–Gauss–Lobatto "
        "collocation, compute its monodromy matrix (collocated variational equation, and "
        "independently by integration) and Floquet multipliers, and store it as HDF5.",
    )
    p.add_argument("problem", help="problem TOML")
    p.add_argument("-o", "--output", required=True, help="output HDF5 file")
    p.add_argument("--nodes", type=_int_in(*NODES_RANGE), default=150,
                   help=f"polynomial degree N, {NODES_RANGE[0]} to {NODES_RANGE[1]} (default 150)")
    p.add_argument("--guess", help="orbit HDF5 to start from (default: the equilibrium)")
    p.add_argument("--no-integration", action="store_true",
                   help="skip the integrated monodromy (faster for large n)")
    p.add_argument("-q", "--quiet", action="store_true", help=_QUIET_HELP)
    p.set_defaults(func=_cmd_periodic)

    p = sub.add_parser(
        "optimize", help="find the optimal periodic current law and its orbit",
        description="Solve the problem's [optimize] table: the current law (Fourier "
        "coefficients or free node values, within the [current] limits) and its 2π-periodic "
        "orbit together, on the LGL transcription with IPOPT, maximising the orbit-averaged "
        "deorbit (or boost) force or minimising the libration amplitude, under libration, "
        "midpoint and mean-current bounds. Stores the orbit with the optimal law, the "
        "active constraints, the NLP multipliers and the Floquet multipliers; prints the "
        "law as a [current] table. Exits 1 naming the constraint when infeasible.",
    )
    p.add_argument("problem", help="problem TOML with an [optimize] table")
    p.add_argument("-o", "--output", required=True, help="output HDF5 orbit file")
    p.add_argument("--nodes", type=_int_in(*NODES_RANGE), default=None,
                   help="polynomial degree N (default: [optimize] nodes, 150)")
    p.add_argument("--guess", help="orbit HDF5 to start from: an optimum or orbit of the same "
                   "model, or a dumbbell one for a flexible problem (default: cold start for "
                   "the dumbbell, the fixed-law orbit for the flexible model)")
    p.add_argument("--no-integration", action="store_true",
                   help="skip the integrated monodromy (faster for large n)")
    p.add_argument("-q", "--quiet", action="store_true", help=_QUIET_HELP)
    p.set_defaults(func=_cmd_optimize)

    p = sub.add_parser(
        "continue", help="continue a periodic orbit in one parameter",
        description="Follow the problem's periodic orbit as one parameter moves to VALUE, "
        "computing the Floquet multipliers at every point and locating where the largest "
        "|μ| crosses 1 and where the branch folds. Natural-parameter steps by default; "
        "--method arclength follows folds (pseudo-arclength, dense bordered Newton).",
    )
    p.add_argument("problem", help="problem TOML (the start of the branch)")
    p.add_argument("--param", required=True,
                   help="current.mean_A, current.amplitude_A, current.mean_eps, "
                   "current.amplitude_eps, orbit.inclination_deg or orbit.perigee_deg")
    p.add_argument("--to", type=_finite_float, required=True,
                   help="target value, in the key's unit")
    p.add_argument("--steps", type=_int_in(*STEPS_RANGE), default=20,
                   help=f"number of steps, up to {STEPS_RANGE[1]} (default 20)")
    p.add_argument("--nodes", type=_int_in(*NODES_RANGE), default=150,
                   help=f"polynomial degree N, {NODES_RANGE[0]} to {NODES_RANGE[1]} (default 150)")
    p.add_argument("--method", choices=("natural", "arclength"), default="natural")
    p.add_argument("--guess", help="orbit HDF5 to start from")
    p.add_argument("-o", "--output", required=True, help="output branch HDF5 file")
    p.add_argument("-q", "--quiet", action="store_true", help=_QUIET_HELP)
    p.set_defaults(func=_cmd_continue)

    p = sub.add_parser("show", help="summarise an HDF5 file (orbit, branch, run or sweep)",
                       description="Print the problem, solver status, multipliers and "
                       "amplitudes of an orbit file, or the settings and metrics of a run.")
    p.add_argument("file", help="HDF5 file written by tetherocp")
    p.set_defaults(func=_cmd_show)

    p = sub.add_parser("plot", help="plot an HDF5 file (orbit, branch, run or sweep)",
                       description="Draw the standard figure of an orbit (orbital frame, "
                       "like Figs. 4 and 9), a branch (max |μ| and amplitude against the "
                       "parameter) or a run (truth, estimates, errors, current).")
    p.add_argument("file", help="HDF5 file written by tetherocp")
    p.add_argument("-o", "--output", help="PNG file (default: FILE with .png)")
    p.add_argument("-q", "--quiet", action="store_true", help=_QUIET_HELP)
    p.set_defaults(func=_cmd_plot)

    for name, text in (("estimate", "run an open-loop estimation scenario"),
                       ("simulate", "run a closed-loop scenario (filter + controller + truth)")):
        law = (" The controller is the scenario's [control] law: energy-rate feedback, or "
               "model predictive control of the current within the tether's [current] "
               "limits (law = \"nmpc\"; e.g. simulate_fig9_nmpc)." if name == "simulate" else "")
        p = sub.add_parser(name, help=text, description=text[0].upper() + text[1:] + ", and "
                           "store truth, estimates, covariances, current, measurements and "
                           "metrics as HDF5." + law)
        p.add_argument("scenario", help="scenario TOML (see problems/)")
        p.add_argument("-o", "--output", required=True, help="output HDF5 run file")
        p.add_argument("--set", action="append", metavar="TABLE.KEY=VALUE",
                       help="override a scenario setting, e.g. --set sensors.tension_std_N=4")
        p.add_argument("-q", "--quiet", action="store_true", help=_QUIET_HELP)
        p.add_argument("--backend", choices=("vm", "c", "auto"), default="auto",
                       help="where the per-step kernels run: compiled C (auto, the default, "
                       "when a C compiler is found; built once into the kernel cache, the "
                       "first build of an n = 8 filter takes a while) or CasADi's VM; both "
                       "give the same numbers")
        p.set_defaults(func=_cmd_run)

    p = sub.add_parser("problems", help="list the problem, scenario, sweep and orbit files that ship",
                       description="List the shipped problem, scenario and sweep files and "
                       "reference orbits with their description line. Any command takes "
                       "their names without a path; a path that exists wins. With --copy, "
                       "copy one into the current folder (or DEST) to edit it; with --keys, "
                       "list every key of problem and scenario files with its default and "
                       "what it allows.")
    p.add_argument("--copy", metavar="NAME", help="copy the shipped file NAME to DEST "
                   "(default: the current folder); an existing file is not overwritten")
    p.add_argument("dest", nargs="?", metavar="DEST", help="with --copy: the file or folder "
                   "to copy to")
    p.add_argument("--keys", action="store_true", help="print every key of problem and "
                   "scenario files (tables of key, type, default, allowed values)")
    p.set_defaults(func=_cmd_problems)

    from tetherocp.onboard.cli import add_parser as add_codegen_parser
    from tetherocp.sweep.cli import add_consistency_parser, add_tune_parser
    from tetherocp.sweep.cli import add_parser as add_sweep_parser

    add_sweep_parser(sub)
    add_consistency_parser(sub)
    add_tune_parser(sub)
    add_codegen_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``tetherocp`` console script.

    Parameters
    ----------
    argv : list of str, optional
        The arguments after the program name (default: ``sys.argv[1:]``).

    Returns
    -------
    int
        The exit status: 0 success, 1 failure, 2 bad input, 130 interrupted, 141 when the
        reader of the output went away.
    """

    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_BAD_INPUT
    with warnings.catch_warnings(), progress.enabled(not getattr(args, "quiet", False)):
        warnings.showwarning = _one_line_warning({})
        try:
            _resolve_shipped(args)
            with _loading(args):
                return _run(args)
        except BrokenPipeError:
            # The reader of stdout went away (`| head`): nothing more to say to anyone. Point
            # stdout at /dev/null so the interpreter's final flush cannot raise again.
            with _suppress_os_error():
                devnull = os.open(os.devnull, os.O_WRONLY)
                os.dup2(devnull, sys.stdout.fileno())
            return EXIT_BROKEN_PIPE


#: Commands whose first step is a progress task: until it starts (imports, reading the
#: files), a "loading" line stands in. The others print their results, or draw a bar of
#: their own, with no task before them that would end the stand-in.
_LOADING_COMMANDS = ("periodic", "optimize", "continue", "estimate", "simulate", "demo", "plot",
                     "codegen")


def _loading(args):
    import contextlib

    if args.command not in _LOADING_COMMANDS:
        return contextlib.nullcontext()
    return progress.task(f"tetherocp {args.command}: loading", transient=True)


def _run(args) -> int:
    """Run the command; every error becomes one line on stderr and its exit status."""
    from tetherocp.codegen.compiler import CodegenError, CompilerError
    from tetherocp.io import FileFormatError, OutputWriteError

    try:
        return args.func(args)
    except BrokenPipeError:
        raise
    except OutputWriteError as exc:
        # The machine could not store a result (full disk, quota, I/O error): a failure,
        # named by the output and its cause; the input was fine.
        _say("failed", _first_line(exc))
        return EXIT_FAILURE
    except (ProblemError, FileFormatError, ValueError) as exc:
        _say("error", _first_line(exc))
        return EXIT_BAD_INPUT
    except CompilerError as exc:
        tail = [line for line in exc.stderr.strip().splitlines() if line.strip()]
        last = f"; the compiler said: {tail[-1].strip()}" if tail else ""
        _say("failed", f"{_first_line(exc)}{last} (--backend vm runs without a compiler)")
        return EXIT_FAILURE
    except (CommandError, CodegenError) as exc:
        _say("failed", _first_line(exc))
        return EXIT_FAILURE
    except MemoryError:
        _say("failed", "out of memory")
        return EXIT_FAILURE
    except OSError as exc:
        where = f"{exc.filename}: " if exc.filename else ""
        _say("failed", f"{where}{exc.strerror or exc}")
        return EXIT_FAILURE
    except KeyboardInterrupt:
        _say("interrupted", "no output written")
        return 130
    except Exception as exc:
        # Solver and filter failures that a command did not word itself, or a bug: still
        # one line (TETHEROCP_TRACEBACK=1 shows the traceback when debugging).
        if os.environ.get("TETHEROCP_TRACEBACK"):
            raise
        _say("failed", f"{type(exc).__name__}: {_first_line(exc)}")
        return EXIT_FAILURE


def _first_line(exc: BaseException) -> str:
    """The first line of an exception's message (CasADi's run to dozens of lines), at most
    1000 characters (our own, listing a table's keys, stay below)."""
    text = str(exc).strip()
    line = text.splitlines()[0] if text else type(exc).__name__
    return line if len(line) <= 1000 else line[:997] + "..."


def _say(kind: str, message: str) -> None:
    with _suppress_os_error():
        print(f"tetherocp: {kind}: {message}", file=sys.stderr)


def _suppress_os_error():
    import contextlib

    return contextlib.suppress(OSError)


def _one_line_warning(seen: dict):
    """A ``warnings.showwarning`` that prints each distinct warning once, on one line.

    Several kernels resolve their back end; without a compiler each one warns, and the
    default display adds the source line: four lines for one fact.
    """
    def show(message, category, filename, lineno, file=None, line=None):
        text = str(message).strip().splitlines()[0] if str(message).strip() else category.__name__
        if text in seen:
            return
        seen[text] = True
        _say("warning", text)
    return show


if __name__ == "__main__":
    sys.exit(main())
