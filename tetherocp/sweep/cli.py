"""The ``tetherocp sweep`` command (registered by :func:`add_parser`)."""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from tetherocp.problem import ProblemError

_DESCRIPTION = """\
Run a Monte Carlo or parameter sweep of a scenario, or a stability chart of a problem,
as described by SWEEP.toml (see the sweep file format in docs/guide/sweeps.rst or `python -c "import
tetherocp.sweep; help(tetherocp.sweep)"`), and store one row per run in RESULTS.h5.

Runs are Dask tasks on an embedded LocalCluster of --workers single-threaded processes
(default: one per core), or on a running scheduler (--scheduler), or serial in this
process (--workers 0). Each run is seeded from the sweep seed and its index, so results do
not depend on the number of workers. Rows are appended and flushed as runs finish: after
an interruption (Ctrl-C, a crash, a lost machine), --resume runs only the missing ones.
A run that fails (e.g. a diverged tether) is recorded with its error; it does not stop
the sweep. `tetherocp show RESULTS.h5` and `tetherocp plot RESULTS.h5` read the file.
"""

_EPILOG = """\
external cluster (loopback example; the workers must see the same files):
  dask scheduler --host 127.0.0.1 --port 8786 &
  dask worker tcp://127.0.0.1:8786 --nthreads 1 --nworkers 2 &
  tetherocp sweep problems/sweep_dumbbell_montecarlo.toml -o mc.h5 \\
      --scheduler tcp://127.0.0.1:8786

exit status: 0 every run is in the file (some may have failed: see `tetherocp show`),
1 tasks were lost (workers died repeatedly; --resume reruns them) or the results file
could not be written (a full disk: the runs already in it are kept, and --resume
completes it once there is space), 2 bad input, 130 interrupted (finished runs are kept;
--resume completes the file).
"""


def _workers(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if n < 0:
        raise argparse.ArgumentTypeError(f"{n} < 0; give 0 (serial) or a number of workers")
    return n


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``tetherocp sweep`` on an ``argparse`` sub-parsers object.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        From ``ArgumentParser.add_subparsers``.

    Returns
    -------
    argparse.ArgumentParser
        The sub-command's parser (its ``func`` default is :func:`cmd_sweep`).
    """
    p = subparsers.add_parser(
        "sweep", help="run a Monte Carlo / parameter sweep or a stability chart (Dask)",
        description=_DESCRIPTION, epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("sweep", metavar="SWEEP.toml", help="sweep file (see problems/sweep_*.toml, "
                   "problems/chart_*.toml)")
    p.add_argument("-o", "--output", metavar="RESULTS.h5", required=True,
                   help="HDF5 results file (schema tetherocp.sweep/1)")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="run on the Dask scheduler at ADDRESS (e.g. tcp://127.0.0.1:8786) "
                   "instead of an embedded LocalCluster")
    p.add_argument("--workers", metavar="N", type=_workers, default=None,
                   help="worker processes of the embedded cluster (default: the number of "
                   "cores); 0 runs serially in this process")
    p.add_argument("--resume", action="store_true",
                   help="complete an interrupted RESULTS.h5: run only the missing runs (the "
                   "sweep definition stored in the file must match SWEEP.toml)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing RESULTS.h5 (default: refuse)")
    p.add_argument("--set", action="append", metavar="TABLE.KEY=VALUE",
                   help="override a setting in every run, after the sweep file's "
                   "[overrides] (e.g. --set run.orbits=0.5 to shorten the runs); not an axis; "
                   "--resume needs the same ones")
    p.add_argument("--backend", choices=("vm", "c", "auto"), default=None,
                   help="per-step kernels in CasADi's VM or as compiled C (default: the sweep "
                   "file's backend, else vm)")
    p.add_argument("-q", "--quiet", action="store_true", help="print no progress on stderr "
                   "(what is being built, compiled or run, and how far)")
    p.set_defaults(func=cmd_sweep)
    return p


def cmd_sweep(args) -> int:
    """Handler of ``tetherocp sweep``: run the sweep, print a one-paragraph summary.

    Parameters
    ----------
    args : argparse.Namespace
        The parsed ``tetherocp sweep`` arguments.

    Returns
    -------
    int
        0 when every run is in the file, 1 when tasks were lost (``--resume`` reruns them).

    Raises
    ------
    ProblemError
        On a bad sweep file, an existing output (without --resume/--overwrite), a file that
        cannot be resumed, or option conflicts.
    OutputWriteError
        When the results file cannot be written (full disk, quota, I/O error); its message
        says how many runs the file keeps and how to complete it.
    """
    from dataclasses import replace

    from tetherocp.io import OutputWriteError
    from tetherocp.sweep.execute import run_sweep
    from tetherocp.sweep.spec import load_sweep

    if args.resume and args.overwrite:
        raise ProblemError("--resume and --overwrite exclude each other")
    if args.scheduler and args.workers is not None:
        raise ProblemError("--workers sets the size of the embedded cluster; with --scheduler "
                           "the scheduler's workers are used (start them with `dask worker`)")
    from tetherocp.io import check_output
    from tetherocp.scenario import parse_overrides

    sweep = load_sweep(args.sweep, parse_overrides(args.set))
    check_output(args.output, sweep.inputs)
    if args.backend:
        sweep = replace(sweep, backend=args.backend)
    try:
        summary = run_sweep(sweep, args.output, workers=args.workers, scheduler=args.scheduler,
                            resume=args.resume, overwrite=args.overwrite,
                            progress=not args.quiet)
    except KeyboardInterrupt:
        # Unlike the other commands, a sweep keeps what it finished: say so, and how to go on.
        from tetherocp.sweep.store import load_results

        if not Path(args.output).exists():
            print("tetherocp sweep: interrupted before the first run finished; nothing "
                  "written", file=sys.stderr)
            return 130
        try:
            kept = load_results(args.output).n_done
        except Exception:  # noqa: BLE001 - a damaged file: report none kept
            kept = 0
        again = "".join(f" --set {shlex.quote(item)}" for item in args.set or ())
        print(f"tetherocp sweep: interrupted; {kept} of {sweep.size} runs kept in "
              f"{args.output}; complete it with: tetherocp sweep {shlex.quote(str(args.sweep))} "
              f"-o {shlex.quote(str(args.output))}{again} --resume", file=sys.stderr)
        return 130
    except OutputWriteError as exc:
        if Path(exc.filename) != Path(args.output):
            raise  # another output (the kernel cache): the results file is not concerned
        # One line, raised on to the command line's error handling (exit status 1): what
        # could not be written, what the file keeps, how to go on once there is space.
        raise OutputWriteError(exc.filename, f"{exc.reason}; {_kept(args, sweep)}",
                               exc.errno) from None
    where = "serially" if summary.workers == 0 else f"on {summary.workers} worker(s)"
    unit = "points" if sweep.kind == "stability" else "runs"
    print(f"{sweep.name}: {summary.executed} {unit} in {summary.seconds:.1f} s {where}"
          + (f" ({summary.skipped} already in the file)" if summary.skipped else "")
          + f"; {summary.failed} failed")
    if summary.lost:
        for err in summary.errors[:5]:
            print(f"  lost: {err}", file=sys.stderr)
        print(f"{summary.lost} task(s) lost; run again with --resume to complete {args.output}",
              file=sys.stderr)
        return 1
    print(f"wrote {args.output}")
    return 0


def _kept(args, sweep) -> str:
    """What a results file that could not take more runs keeps, and how to complete it."""
    from tetherocp.sweep.store import load_results

    if not Path(args.output).exists():
        return "no run was kept"
    try:
        kept = load_results(args.output).n_done
    except Exception:  # noqa: BLE001 - damaged by the failed write: say so, still one line
        return f"{args.output} may be damaged; start again with --overwrite"
    units = "points" if sweep.kind == "stability" else "runs"
    return (f"{kept} of {sweep.size} {units} are kept; once there is space, complete them "
            f"with: tetherocp sweep {args.sweep} -o {args.output} --resume")


_CONSISTENCY_DESCRIPTION = """\
Check whether a filter's covariance means what it says: run SCENARIO with M seeds (a sweep
over run.seed on Dask, as `tetherocp sweep` runs it) and compare, after the first 10 % of
the samples, the mean NEES over the runs (ANEES) with its two-sided 95 % chi-square band
for M nx degrees of freedom, the NIS of every sensor with its band, and each state's rms
normalised error (error / sigma) with 1. Writes the statistics as HDF5 (schema
tetherocp.consistency/1) and a figure: ANEES(t) and NIS(t) in their bands, and the
per-state bars (red: overconfident, blue: conservative).

The runs' seeds come from SeedSequence([--seed, r]), r = 0 ... M - 1: the same --seed gives
the same truths, initial errors and noise, so two settings compare on common random
numbers. A run that diverges is counted and left out of the statistics.
"""

_CONSISTENCY_EPILOG = """\
examples:
  tetherocp consistency estimate_case1 -M 50 --set run.orbits=0.5 -o case1.h5
  tetherocp consistency simulate_dumbbell_fig8 -M 20 --set run.orbits=3 -o fig7.h5 --plot fig7.png

exit status: 0 the statistics were written (whatever their verdict), 1 runs were lost or
fewer than two finished, 2 bad input, 130 interrupted (with --runs-file, --resume goes on).
"""


def _integer(lo: int, hi: int, refusal: str):
    """An argparse type: an integer from ``lo`` to ``hi``; ``refusal`` formats the error
    of one outside (``{n}`` is the value)."""
    def parse(text: str) -> int:
        try:
            n = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if not lo <= n <= hi:
            raise argparse.ArgumentTypeError(refusal.format(n=n))
        return n
    return parse


_runs = _integer(2, 100_000, "M = {n}: a consistency check needs at least 2 runs (and at most "
                             "100,000)")
_budget = _integer(4, 1000, "{n} is not in [4, 1000]")


def _fraction(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0.0 <= v < 1.0:
        raise argparse.ArgumentTypeError(f"{v} is not in [0, 1)")
    return v


def add_consistency_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``tetherocp consistency`` on an ``argparse`` sub-parsers object.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        From ``ArgumentParser.add_subparsers``.

    Returns
    -------
    argparse.ArgumentParser
        The sub-command's parser (its ``func`` default is :func:`cmd_consistency`).
    """
    p = subparsers.add_parser(
        "consistency", help="Monte Carlo NEES / NIS consistency of a scenario's filter (Dask)",
        description=_CONSISTENCY_DESCRIPTION, epilog=_CONSISTENCY_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scenario", help="scenario TOML or a shipped scenario's name")
    p.add_argument("-o", "--output", metavar="STATS.h5", required=True,
                   help="HDF5 file of the statistics (schema tetherocp.consistency/1)")
    p.add_argument("-M", "--runs", type=_runs, default=50, metavar="M",
                   help="Monte Carlo runs (default 50)")
    _monte_carlo_options(p, "override a scenario setting in every run, e.g. --set "
                            "run.orbits=0.5")
    p.add_argument("--plot", metavar="FIG.png", help="the figure (default: STATS with .png)")
    p.add_argument("--skip", type=_fraction, default=0.1, metavar="FRACTION",
                   help="fraction of the samples at the start left out (default 0.1)")
    p.add_argument("--runs-file", metavar="RUNS.h5",
                   help="keep the runs (a sweep results file with traces) here; default: a "
                   "temporary file")
    p.add_argument("--resume", action="store_true", help="complete an interrupted --runs-file")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --runs-file")
    p.set_defaults(func=cmd_consistency)
    return p


def _monte_carlo_options(p: argparse.ArgumentParser, set_help: str) -> None:
    """The options ``consistency`` and ``tune`` share: settings, seed, workers, back end."""
    p.add_argument("--set", action="append", metavar="TABLE.KEY=VALUE", help=set_help)
    p.add_argument("--seed", type=int, default=0, help="sweep seed the runs' seeds come from "
                   "(default 0; the same seed: the same truths and noise)")
    p.add_argument("--workers", metavar="N", type=_workers, default=None,
                   help="Dask worker processes (default: one per core); 0 runs serially")
    p.add_argument("--backend", choices=("vm", "c", "auto"), default="auto",
                   help="per-step kernels in compiled C (auto: when a compiler is found) or "
                   "CasADi's VM")
    p.add_argument("-q", "--quiet", action="store_true", help="print no progress on stderr "
                   "(what is being built, compiled or run, and how far)")


def cmd_consistency(args) -> int:
    """Handler of ``tetherocp consistency``: run, write the statistics and the figure.

    Parameters
    ----------
    args : argparse.Namespace
        The parsed ``tetherocp consistency`` arguments.

    Returns
    -------
    int
        0 when the statistics were written.

    Raises
    ------
    ProblemError
        On a bad scenario or setting, a scenario without a filter, or an output that is an
        input.
    """
    from pathlib import Path

    from tetherocp.data import resolve
    from tetherocp.io import check_output
    from tetherocp.scenario import parse_overrides
    from tetherocp.sweep.consistency import (
        NotEnoughRuns,
        plot_consistency,
        run_consistency,
        save_consistency,
    )

    if args.resume and not args.runs_file:
        raise ProblemError("--resume completes a --runs-file; name it")
    if args.resume and args.overwrite:
        raise ProblemError("--resume and --overwrite exclude each other")
    overrides = parse_overrides(args.set)
    scenario_path = resolve(args.scenario)
    figure = Path(args.plot) if args.plot else Path(args.output).with_suffix(".png")
    for out in (args.output, figure, *([args.runs_file] if args.runs_file else [])):
        check_output(out, [("scenario file", scenario_path)])
    try:
        result = run_consistency(scenario_path, args.runs, overrides, seed=args.seed,
                                 workers=args.workers, runs_file=args.runs_file,
                                 resume=args.resume, overwrite=args.overwrite,
                                 progress=not args.quiet, backend=args.backend,
                                 skip_fraction=args.skip)
    except KeyboardInterrupt:
        kept = f"; finished runs are in {args.runs_file} (--resume goes on)" \
            if args.runs_file and Path(args.runs_file).exists() else ""
        print(f"tetherocp consistency: interrupted{kept}", file=sys.stderr)
        return 130
    except NotEnoughRuns as exc:  # a result (the filter diverges), not bad input
        print(f"tetherocp: failed: {exc}; nothing written", file=sys.stderr)
        return 1
    save_consistency(result, args.output)
    plot_consistency(args.output, figure)
    print(result.summary())
    print(f"wrote {args.output} and {figure} ({result.seconds:.0f} s)")
    return 0


_TUNE_DESCRIPTION = """\
Choose SCENARIO's process noise Q by optimisation rather than by hand: every candidate Q
is a consistency check (M seeds on Dask, the same seeds for every candidate), scored by
its time-averaged NEES against the 95 % chi-square band and its mean position error, and
SciPy's Nelder-Mead moves log10 Q within 4 decades of the start. The best candidate whose
ANEES lies in its band (else the best score) is written as a scenario file, with a
before/after table on stdout. Groups: angles_rates (the paper's Q on the angle and rate
equations) or libration_shape (flexible tether: those on the chain's common motion and two
more on its shape).
"""

_TUNE_EPILOG = """\
example (20 candidates of 20 half-orbit runs, about 28 minutes on two cores):
  tetherocp tune estimate_case1 --set run.orbits=0.5 -M 20 --budget 20 -o case1_tuned.toml

exit status: 0 the tuned scenario was written, 2 bad input, 130 interrupted (nothing
written).
"""


def add_tune_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``tetherocp tune`` on an ``argparse`` sub-parsers object.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        From ``ArgumentParser.add_subparsers``.

    Returns
    -------
    argparse.ArgumentParser
        The sub-command's parser (its ``func`` default is :func:`cmd_tune`).
    """
    from tetherocp.sweep.tune import GROUPS

    p = subparsers.add_parser(
        "tune", help="tune a scenario's process noise by Monte Carlo consistency (Dask)",
        description=_TUNE_DESCRIPTION, epilog=_TUNE_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scenario", help="scenario TOML or a shipped scenario's name")
    p.add_argument("-o", "--output", metavar="TUNED.toml",
                   help="the tuned scenario (default: NAME_tuned.toml beside a scenario file, "
                   "or in the current folder for a shipped name)")
    p.add_argument("--group", choices=sorted(GROUPS), default=None,
                   help="what is tuned (default: libration_shape for the flexible tether, "
                   "angles_rates for the dumbbell)")
    p.add_argument("-M", "--runs", type=_runs, default=20, metavar="M",
                   help="Monte Carlo runs per candidate (default 20)")
    p.add_argument("--budget", type=_budget, default=30, help="most candidates (default 30)")
    _monte_carlo_options(p, "a setting for every run while tuning (e.g. --set run.orbits=0.5); "
                            "not written into the tuned scenario")
    p.set_defaults(func=cmd_tune)
    return p


def cmd_tune(args) -> int:
    """Handler of ``tetherocp tune``: tune, write the scenario, print the table.

    Parameters
    ----------
    args : argparse.Namespace
        The parsed ``tetherocp tune`` arguments.

    Returns
    -------
    int
        0 when the tuned scenario was written.

    Raises
    ------
    ProblemError
        On bad input (see :func:`tetherocp.sweep.tune.tune_scenario`).
    """
    from pathlib import Path

    from tetherocp.data import resolve, shipped
    from tetherocp.io import check_output
    from tetherocp.scenario import parse_overrides
    from tetherocp.sweep.tune import tune_scenario, write_tuned

    overrides = parse_overrides(args.set)
    path = resolve(args.scenario)
    if args.output:
        out = Path(args.output)
    elif Path(args.scenario).exists() or shipped(args.scenario) is None:
        out = path.with_name(f"{path.stem}_tuned.toml")
    else:
        out = Path(f"{path.stem}_tuned.toml")
    check_output(out, [("scenario file", path)])
    try:
        tuned = tune_scenario(path, args.group, args.runs, args.budget, overrides,
                              seed=args.seed, workers=args.workers, backend=args.backend,
                              progress=not args.quiet)
    except KeyboardInterrupt:
        print("tetherocp tune: interrupted; nothing written", file=sys.stderr)
        return 130
    write_tuned(tuned, out)
    b = tuned.result.best
    verdict = "inside its band" if b.consistent else "still outside its band (best score)"
    print(f"{tuned.scenario_path.stem}: {len(tuned.result.history)} candidates of {tuned.runs} "
          f"runs in {tuned.seconds / 60:.1f} min; ANEES {verdict}")
    print(tuned.table())
    print(f"wrote {out}")
    return 0
