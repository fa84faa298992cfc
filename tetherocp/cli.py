"""The ``tetherocp`` command line.

Every command reports a one-line reason and exits non-zero on bad input (status 2) or on
failure (status 1); no command leaves a partial output file behind.
"""

from __future__ import annotations

import argparse
import sys

from tetherocp import __version__
from tetherocp.problem import ProblemError, load_problem

EXIT_FAILURE = 1
EXIT_BAD_INPUT = 2


def _cmd_demo(args) -> int:
    from tetherocp.demo import DEFAULT_PROBLEM, run_demo

    problem = load_problem(args.problem or DEFAULT_PROBLEM)
    summary = run_demo(problem, out_dir=args.out, orbits=args.orbits)
    print(f"tetherocp demo: {summary['model']}")
    print(f"  propagated {summary['orbits']:g} orbits open loop in {summary['propagation_s']:.2f} s")
    print(f"  tip excursion: in-plane {summary['tip_in_plane_max_m']:.1f} m, "
          f"out-of-plane {summary['tip_out_of_plane_max_m']:.1f} m")
    print(f"  largest bow of the midpoint off the chord: {summary['midpoint_bow_max_m']:.2f} m")
    print(f"  Jacobi integral change (work of the current): {summary['jacobi_change']:.4g}")
    print(f"  figure: {summary['figure']}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every sub-command."""
    parser = argparse.ArgumentParser(
        prog="tetherocp",
        description="Periodic orbits, estimation and control of electrodynamic tethers.",
    )
    parser.add_argument("--version", action="version", version=f"tetherocp {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    demo = sub.add_parser(
        "demo", help="run the built-in default job",
        description="Propagate the paper's Fig. 9 flexible tether (or PROBLEM) open loop "
        "from the local vertical, print a summary and write a figure under OUT.",
    )
    demo.add_argument("problem", nargs="?", help="problem TOML (default: flexible_n8_fig9)")
    demo.add_argument("--out", default="out", help="output folder (default: out)")
    demo.add_argument("--orbits", type=float, default=3.0, help="duration in orbits (default 3)")
    demo.set_defaults(func=_cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``tetherocp`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_BAD_INPUT
    try:
        return args.func(args)
    except ProblemError as exc:
        print(f"tetherocp: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("tetherocp: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
