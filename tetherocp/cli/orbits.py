"""``tetherocp periodic``, ``optimize`` and ``continue``: the commands that solve orbits.

Each stores its result as HDF5 and prints the solver's status, the Floquet multipliers and
the amplitudes (:func:`print_stability`; ``tetherocp show`` prints the same of a file).
"""

from __future__ import annotations

from tetherocp.cli.common import QUIET_HELP, CommandError, finite_float, int_in
from tetherocp.constants import NODES_RANGE
from tetherocp.problem import ProblemError, load_problem

__all__ = ["print_active", "print_stability", "register"]

#: Continuation steps accepted by ``tetherocp continue``.
STEPS_RANGE = (1, 10_000)


def register(subparsers) -> None:
    """Register ``tetherocp periodic``, ``optimize`` and ``continue`` on the sub-parsers.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        From ``ArgumentParser.add_subparsers``; each parser it adds sets ``func`` to its
        handler.
    """
    p = subparsers.add_parser(
        "periodic", help="solve a periodic libration orbit and its stability",
        description="Find the 2π-periodic orbit of PROBLEM by Legendre–Gauss–Lobatto "
        "collocation, compute its monodromy matrix (collocated variational equation, and "
        "independently by integration) and Floquet multipliers, and store it as HDF5.",
    )
    p.add_argument("problem", help="problem TOML")
    p.add_argument("-o", "--output", required=True, help="output HDF5 file")
    p.add_argument("--nodes", type=int_in(*NODES_RANGE), default=150,
                   help=f"polynomial degree N, {NODES_RANGE[0]} to {NODES_RANGE[1]} (default 150)")
    p.add_argument("--collocation-segments", type=int_in(1, NODES_RANGE[1] // 2), default=1,
                   metavar="K",
                   help="solve on K equal LGL segments of degree N/K (K must divide N) "
                   "instead of one polynomial of degree N (default 1, the paper's): a "
                   "block-banded Newton matrix, faster where each segment still resolves "
                   "the orbit (the dumbbell at N = 150: K = 5). The orbit is stored at the "
                   "global LGL nodes either way")
    p.add_argument("--guess", help="orbit HDF5 to start from (default: the equilibrium)")
    p.add_argument("--no-integration", action="store_true",
                   help="skip the integrated monodromy (faster for large n)")
    p.add_argument("-q", "--quiet", action="store_true", help=QUIET_HELP)
    p.set_defaults(func=_cmd_periodic)

    p = subparsers.add_parser(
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
    p.add_argument("--nodes", type=int_in(*NODES_RANGE), default=None,
                   help="polynomial degree N (default: [optimize] nodes, 150)")
    p.add_argument("--guess", help="orbit HDF5 to start from: an optimum or orbit of the same "
                   "model, or a dumbbell one for a flexible problem (default: cold start for "
                   "the dumbbell, the fixed-law orbit for the flexible model)")
    p.add_argument("--no-integration", action="store_true",
                   help="skip the integrated monodromy (faster for large n)")
    p.add_argument("-q", "--quiet", action="store_true", help=QUIET_HELP)
    p.set_defaults(func=_cmd_optimize)

    p = subparsers.add_parser(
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
    p.add_argument("--to", type=finite_float, required=True,
                   help="target value, in the key's unit")
    p.add_argument("--steps", type=int_in(*STEPS_RANGE), default=20,
                   help=f"number of steps, up to {STEPS_RANGE[1]} (default 20)")
    p.add_argument("--nodes", type=int_in(*NODES_RANGE), default=150,
                   help=f"polynomial degree N, {NODES_RANGE[0]} to {NODES_RANGE[1]} (default 150)")
    p.add_argument("--method", choices=("natural", "arclength"), default="natural")
    p.add_argument("--guess", help="orbit HDF5 to start from")
    p.add_argument("-o", "--output", required=True, help="output branch HDF5 file")
    p.add_argument("-q", "--quiet", action="store_true", help=QUIET_HELP)
    p.set_defaults(func=_cmd_continue)


def _cmd_periodic(args) -> int:
    from tetherocp.io import check_output
    from tetherocp.periodic.orbit import SolveError, solve

    problem = load_problem(args.problem)
    check_output(args.output, [("problem file", problem.source), ("guess orbit", args.guess)])
    methods = ("collocation",) if args.no_integration else ("collocation", "integration")
    try:
        orbit = solve(problem, nodes=args.nodes, guess=args.guess, stability=methods,
                      collocation_segments=args.collocation_segments)
    except SolveError as exc:
        raise CommandError(str(exc)) from None
    orbit.save(args.output)
    k = args.collocation_segments
    on = f", {k} segments" if k > 1 else ""
    print(f"{problem.name}: {orbit.status} in {orbit.iterations} iterations, "
          f"{orbit.solve_seconds:.2f} s ({orbit.solver}, N = {args.nodes}{on})")
    print_stability(orbit)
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
    print_active(opt)
    print_stability(orbit)
    print("optimal law (for a problem file):")
    print(opt.current_table.rstrip())
    print(f"wrote {args.output}")
    return 0


def print_active(opt) -> None:
    """Print an optimum's active constraints, one line per group and bound.

    Parameters
    ----------
    opt : tetherocp.periodic.optimal.Optimum
        The optimum; its ``constraints`` rows carry name, bound and KKT multiplier.
    """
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


def print_stability(orbit) -> None:
    """Print an orbit's Floquet multipliers by each method, and its amplitudes.

    Parameters
    ----------
    orbit : tetherocp.periodic.PeriodicOrbit
        The orbit (an optimum too), with the stability it was solved or stored with.
    """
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
