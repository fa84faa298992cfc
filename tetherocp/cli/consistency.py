"""``tetherocp consistency`` and ``tune``: Monte Carlo checks of a scenario's filter.

``consistency`` runs a scenario with M seeds (a sweep over ``run.seed`` on Dask) and compares
NEES, NIS and the normalised errors with their chi-square bands
(:mod:`tetherocp.sweep.consistency`); ``tune`` chooses the process noise by such checks
(:mod:`tetherocp.sweep.tune`).
"""

from __future__ import annotations

import argparse
import sys

from tetherocp.cli.common import int_in, workers
from tetherocp.problem import ProblemError

__all__ = ["register"]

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


_runs = int_in(2, 100_000, "M = {n}: a consistency check needs at least 2 runs (and at most "
                             "100,000)")
_budget = int_in(4, 1000, "{n} is not in [4, 1000]")


def _fraction(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0.0 <= v < 1.0:
        raise argparse.ArgumentTypeError(f"{v} is not in [0, 1)")
    return v


def register(subparsers) -> None:
    """Register ``tetherocp consistency`` and ``tune`` on the ``tetherocp`` sub-parsers.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        From ``ArgumentParser.add_subparsers``; each parser it adds sets ``func`` to its
        handler.
    """
    from tetherocp.sweep.tune import GROUPS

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
    p.set_defaults(func=_cmd_consistency)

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
    p.set_defaults(func=_cmd_tune)


def _monte_carlo_options(p: argparse.ArgumentParser, set_help: str) -> None:
    """The options ``consistency`` and ``tune`` share: settings, seed, workers, back end."""
    p.add_argument("--set", action="append", metavar="TABLE.KEY=VALUE", help=set_help)
    p.add_argument("--seed", type=int, default=0, help="sweep seed the runs' seeds come from "
                   "(default 0; the same seed: the same truths and noise)")
    p.add_argument("--workers", metavar="N", type=workers, default=None,
                   help="Dask worker processes (default: one per core); 0 runs serially")
    p.add_argument("--backend", choices=("vm", "c", "auto"), default="auto",
                   help="per-step kernels in compiled C (auto: when a compiler is found) or "
                   "CasADi's VM")
    p.add_argument("-q", "--quiet", action="store_true", help="print no progress on stderr "
                   "(what is being built, compiled or run, and how far)")


def _cmd_consistency(args) -> int:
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


def _cmd_tune(args) -> int:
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
