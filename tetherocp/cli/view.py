"""``tetherocp show`` and ``plot``: a result file in words, or as its standard figure.

Both read any kind of result file through :func:`tetherocp.results.load_any`, keyed on its
schema, and turn an error that no reader foresaw into a one-line bad-input message
(:class:`_Reading`).
"""

from __future__ import annotations

import math
from pathlib import Path

from tetherocp import progress
from tetherocp.cli.common import QUIET_HELP, CommandError, first_line
from tetherocp.cli.orbits import print_active, print_stability
from tetherocp.problem import ProblemError

__all__ = ["register"]


def register(subparsers) -> None:
    """Register ``tetherocp show`` and ``plot`` on the ``tetherocp`` sub-parsers.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        From ``ArgumentParser.add_subparsers``; each parser it adds sets ``func`` to its
        handler.
    """
    p = subparsers.add_parser("show", help="summarise an HDF5 file (orbit, branch, run or sweep)",
                              description="Print the problem, solver status, multipliers and "
                              "amplitudes of an orbit file, or the settings and metrics of a run.")
    p.add_argument("file", help="HDF5 file written by tetherocp")
    p.set_defaults(func=_cmd_show)

    p = subparsers.add_parser("plot", help="plot an HDF5 file (orbit, branch, run or sweep)",
                              description="Draw the standard figure of an orbit (orbital frame, "
                              "like Figs. 4 and 9), a branch (max |μ| and amplitude against the "
                              "parameter) or a run (truth, estimates, errors, current).")
    p.add_argument("file", help="HDF5 file written by tetherocp")
    p.add_argument("-o", "--output", help="PNG file (default: FILE with .png)")
    p.add_argument("-q", "--quiet", action="store_true", help=QUIET_HELP)
    p.set_defaults(func=_cmd_plot)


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
                                  f"{first_line(exc)})") from None
        return False


def _show_orbit(path, schema: str, orbit) -> None:
    print(f"{path}: periodic orbit ({schema})")
    print(f"  problem: {orbit.problem.name} — {orbit.problem.description}")
    print(f"  model: {orbit.problem.model!r}")
    print(f"  current: {orbit.problem.current}")
    k = orbit.collocation_segments
    on = f" on {k} collocation segments" if k > 1 else ""
    print(f"  solver: {orbit.solver}, status {orbit.status}, {orbit.iterations} iterations, "
          f"{orbit.solve_seconds:.3f} s, N = {orbit.nodes - 1}{on}, residual "
          f"{orbit.max_residual:.2e}")
    print_stability(orbit)
    if getattr(orbit, "optimum", None) is not None:
        opt = orbit.optimum
        unit = "deg" if opt.objective == "libration" else "N"
        print(f"  optimum: {opt.objective} = {opt.objective_value:.6g} {unit}, mean "
              f"along-track force {opt.mean_force_N:.6g} N, mean current "
              f"{opt.mean_current_A:.6g} A ({opt.parametrization}, {opt.status})")
        print_active(opt)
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
