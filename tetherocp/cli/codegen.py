"""``tetherocp codegen``: the standalone onboard C export, or the compiled-kernel cache.

With ``--onboard`` the scenario's onboard step becomes a C99 package
(:func:`tetherocp.onboard.export_onboard`); without it the kernels a run calls are compiled
into the kernel cache.
"""

from __future__ import annotations

import argparse
import time

from tetherocp.problem import ProblemError

__all__ = ["register"]

_DESCRIPTION = """\
With --onboard: write a standalone C99 package for FILE's filter, controller and models
to DIR (CasADi-generated kernels, a small API with static work buffers, the reference
tables, an example main.c and a Makefile; `make -C DIR` builds ./onboard, which runs a
built-in closed loop, or with --stdin reads lines "nu y_1 ... y_ny has_y" and prints the
control u per line). FILE is a scenario, or a problem (then default filter settings,
closed loop when its stored reference orbit exists). With [control] law = "nmpc" the
controller is the NMPC's real-time iteration (qrqp, generated), its warm start kept in
the filter struct.

Without --onboard: compile the kernels a run of the scenario calls (filter predict and update,
sensors, controller, truth step) into the kernel cache, so later runs with
--backend c (or auto) start at once, and print the build and the time it took. Kernels
are built for this processor (-march=native, four AVX2 lanes, libmvec) unless
TETHEROCP_BUILD=portable; a machine that cannot falls back to the portable build with
one warning. The onboard export carries no -march: it is built where it runs.
"""


def register(subparsers) -> None:
    """Register ``tetherocp codegen`` on the ``tetherocp`` sub-parsers.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        From ``ArgumentParser.add_subparsers``; the parser it adds sets ``func`` to its
        handler.
    """
    p = subparsers.add_parser(
        "codegen", help="export onboard C code, or build the compiled-kernel cache",
        description=_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("file", metavar="PROBLEM_OR_SCENARIO", help="problem or scenario TOML")
    p.add_argument("--onboard", action="store_true", help="write the standalone C package")
    p.add_argument("-o", "--output", metavar="DIR", help="output directory (with --onboard)")
    p.add_argument("-q", "--quiet", action="store_true", help="print no progress on stderr "
                   "(what is being built or compiled)")
    p.set_defaults(func=_cmd_codegen)


def _cmd_codegen(args) -> int:
    """Run ``tetherocp codegen``; returns the exit status (0).

    Parameters
    ----------
    args : argparse.Namespace
        The parsed ``tetherocp codegen`` arguments (``file``, ``output``, ``onboard``).

    Returns
    -------
    int
        The exit status, 0.

    Raises
    ------
    tetherocp.problem.ProblemError
        For bad input (unreadable file, invalid keys, --onboard without -o, a scenario
        that cannot be exported).
    """
    if args.onboard:
        if not args.output:
            raise ProblemError("tetherocp codegen --onboard needs -o DIR")
        from tetherocp.io import check_output_dir
        from tetherocp.onboard.export import FILES, export_onboard

        # Before the (long) export: a folder that cannot take the files fails at once.
        check_output_dir(args.output, FILES, [("input file", args.file)])
        t0 = time.perf_counter()
        result = export_onboard(args.file, args.output)
        print(f"{result.scenario.name}: onboard C for a {result.nx}-state filter, "
              f"{result.ny} sensors, control mode {result.scenario['control']['mode']!r}, "
              f"written in {time.perf_counter() - t0:.1f} s")
        for path in result.files:
            print(f"  {path}")
        print(f"build: make -C {result.out_dir}   run: {result.out_dir}/onboard [--stdin]")
        return 0
    if args.output:
        raise ProblemError("-o DIR is only used with --onboard")
    return _warm_cache(args.file)


def _warm_cache(path) -> int:
    from tetherocp.codegen.compile import Backend
    from tetherocp.codegen.compiler import find_compiler
    from tetherocp.codegen.target import default_build
    from tetherocp.scenario import load_scenario
    from tetherocp.simulation import build_experiment
    from tetherocp.simulation.loop import compile_kernels

    if Backend.resolve("auto") != "c":
        raise ProblemError("no C compiler found; nothing to build (runs use CasADi's VM)")
    scenario = load_scenario(path)
    t0 = time.perf_counter()
    # The library a run loads is built from the run's own chunk Functions (filter, truth,
    # sensors and controller over many steps): build exactly that one.
    compile_kernels(build_experiment(scenario), "c")
    # after the build: a native build that failed has fallen back by now
    build = default_build(find_compiler())
    print(f"{scenario.name}: the run's kernels are in the cache, {build.kind.value} build "
          f"({time.perf_counter() - t0:.1f} s)")
    return 0
