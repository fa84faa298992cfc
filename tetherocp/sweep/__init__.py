"""Monte Carlo runs, parameter sweeps and stability charts, scaled out on Dask.

A sweep file (TOML) names a base scenario (or, for a stability chart, a base problem) and
the keys to vary::

    name = "fig6_sigma"
    description = "Estimation error against tension noise (paper Fig. 6)"
    scenario = "estimate_dumbbell_fig6.toml"   # relative to the sweep file
    kind = "runs"             # "runs" (scenarios; default) or "stability" (needs problem =)
    combine = "grid"          # "grid": every combination, last axis fastest; "zip": i-th
                              # values of every axis together (equal lengths)
    seed = 1                  # the sweep seed
    seed_runs = true          # derive each run's run.seed from the sweep seed (default)
    traces = false            # store every run's full trace (default false: table only)
    stable_threshold_m = 5000.0   # the "stable" column's threshold (default: L / 2)
    backend = "vm"            # per-step kernels: "vm", "c" or "auto"

    [overrides]               # applied to every run, before the axes (optional)
    "run.orbits" = 5.0

    [axes]                    # dotted keys: scenario tables run, truth, sensors, filter,
                              # control; problem tables tether, orbit, current
    "sensors.tension_std_N" = {start = 0.25, stop = 5.0, step = 0.25}  # stop included
    "control.k1" = [1.0, 2.0, 3.0]                                      # a list
    "orbit.inclination_deg" = {linspace = [0.0, 90.0, 10]}              # n points
    "run.seed" = {range = [0, 100]}                 # integers, stop excluded (Python range)

Every key and every axis value is validated on load against the base scenario or problem;
an error (:class:`~tetherocp.problem.ProblemError`) names the file and the key.

Problem keys (``current.mean_A``, ``current.mean_eps``, ``current.amplitude_*``,
``orbit.inclination_deg``, …) change the scenario's problem. When the scenario tracks or
repeats a stored reference orbit, each such run re-solves the reference for its own problem
(same node count, warm-started from the stored orbit), since the stored one belongs to the
base problem; a run whose orbit is not found is recorded as failed.

Seeds. With ``seed_runs = true`` every run's ``run.seed`` is drawn from
``numpy.random.SeedSequence([seed, r])``, where ``r`` is the run's ``run.seed`` axis value
when the sweep has that axis (then the axis is a replicate label: runs with the same label
share their noise and initial errors across the other axes, i.e. common random numbers) and
otherwise the run index. With ``seed_runs = false`` the ``run.seed`` axis value (or the
scenario's seed) is used as is: the paper's Fig. 6 used one seed for every noise level.
Either way a run's result depends only on the sweep file, never on the number of workers
or the order in which runs finish.

Stability charts (``kind = "stability"``, ``problem = …``): one or two numeric axes of
problem keys. The first axis gives the rows, which run in parallel as Dask tasks; along a
row the points of the second axis are solved in order, each warm-started from the previous
point's orbit (from the equilibrium, with the current homotopy, at the first point or when
the neighbour's orbit does not lead to convergence). Put the current second, starting at 0,
so that each row starts from the trivial equilibrium orbit. ``nodes`` (default 80) is the
collocation degree N. A point stores max ``|μ|`` (collocation monodromy), the in-plane and
out-of-plane amplitudes, iterations, solve time and residual; NaN when the solve fails.

The ``stable`` column: for runs, 1 when the run finished and the truth's tip stayed within
``stable_threshold_m`` of the reference orbit's tip over the final orbit (metric
``tip_deviation_final_m``), 0 when it did not or the run failed (diverged), NaN when the run
has no reference to compare with. The default threshold is half the tether length (5 km for
the paper's 10 km tether): about 30 deg of libration off the reference cycle, well above
the filtered controller's tracking error and well below a tumbling tether (up to 2 L).
For chart points, 1 when max ``|μ|`` ≤ 1 + 1e-6.

Execution (:func:`run_sweep`, ``tetherocp sweep``): one task per run (per row for a chart)
on an embedded ``distributed.LocalCluster`` (one single-threaded process per worker), on a
running scheduler (``--scheduler``), or serially in-process (``--workers 0``). A run that
raises (divergence, non-finite filter, a reference that cannot be solved) is a row with
status ``failed`` and its error message. Results go to one HDF5 file
(:mod:`tetherocp.sweep.store`), appended and flushed as each run finishes: an interrupted
sweep keeps every finished run, and ``--resume`` runs only the missing ones (refusing a
file written for a different sweep definition).
"""

from tetherocp.sweep.execute import SweepSummary, default_workers, run_sweep
from tetherocp.sweep.report import plot_sweep, show_sweep
from tetherocp.sweep.spec import STABLE_FRACTION_OF_LENGTH, Axis, Sweep, expand_axis, load_sweep, parse_sweep
from tetherocp.sweep.store import SWEEP_SCHEMA, SweepResults, SweepStore, load_results

__all__ = [
    "STABLE_FRACTION_OF_LENGTH",
    "SWEEP_SCHEMA",
    "Axis",
    "Sweep",
    "SweepResults",
    "SweepStore",
    "SweepSummary",
    "default_workers",
    "expand_axis",
    "load_results",
    "load_sweep",
    "parse_sweep",
    "plot_sweep",
    "run_sweep",
    "show_sweep",
]
