"""``tetherocp demo``: the built-in default job (:mod:`tetherocp.demo`)."""

from __future__ import annotations

import argparse

from tetherocp.cli.common import QUIET_HELP, finite_float

__all__ = ["register"]


def register(subparsers) -> None:
    """Register ``tetherocp demo`` on the ``tetherocp`` sub-parsers.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        From ``ArgumentParser.add_subparsers``; each parser it adds sets ``func`` to its
        handler.
    """
    p = subparsers.add_parser(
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
    p.add_argument("-q", "--quiet", action="store_true", help=QUIET_HELP)
    p.set_defaults(func=_cmd_demo)


def _orbits(text: str) -> float:
    v = finite_float(text)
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
