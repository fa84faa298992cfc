"""``tetherocp sweep``: a Monte Carlo, a parameter sweep or a stability chart on Dask.

The sweep file's runs (:mod:`tetherocp.sweep`) go to an embedded cluster, a running
scheduler or this process, one row each in a results file that an interrupted sweep
completes with ``--resume``.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from tetherocp.cli.common import workers
from tetherocp.problem import ProblemError

__all__ = ["register"]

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


def register(subparsers) -> None:
    """Register ``tetherocp sweep`` on the ``tetherocp`` sub-parsers.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        From ``ArgumentParser.add_subparsers``; the parser it adds sets ``func`` to its
        handler.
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
    p.add_argument("--workers", metavar="N", type=workers, default=None,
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
    p.set_defaults(func=_cmd_sweep)


def _cmd_sweep(args) -> int:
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
