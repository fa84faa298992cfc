"""Closed-loop and estimation runs: truth model, sensors, SR-UKF and energy-rate feedback."""

from tetherocp.simulation.experiment import Experiment, build_experiment
from tetherocp.simulation.loop import RunResult, run
from tetherocp.simulation.metrics import compute_metrics

__all__ = ["Experiment", "RunResult", "build_experiment", "compute_metrics", "run",
           "run_scenario"]


def run_scenario(scenario, progress: bool = False, reference=None,
                 backend: str = "auto") -> RunResult:
    """Build and run a scenario; the result carries its metrics.

    ``backend`` is ``"vm"``, ``"c"`` or ``"auto"`` (see :func:`tetherocp.simulation.run`).
    ``progress=True`` shows on stderr what is being built and compiled, then a bar of the
    run's steps (see :mod:`tetherocp.progress`).

    Parameters
    ----------
    scenario : Scenario
        A validated scenario.
    progress : bool
        Show on stderr what is being built and compiled, then a bar of the run's steps.
    reference : tetherocp.periodic.PeriodicOrbit, optional
        The reference orbit, if already loaded (else the one the scenario names).
    backend : {"auto", "c", "vm"}
        Where the per-step Functions run.

    Returns
    -------
    RunResult
        The recorded run with its ``metrics`` (scalars in the units their keys name).
    """
    from tetherocp import progress as _progress

    with _progress.enabled(progress):
        with _progress.task(f"{scenario.name}: building the models, the filter and the "
                            "controller"):
            exp = build_experiment(scenario, reference)
        result = run(exp, progress=progress, backend=backend)
    result.metrics = compute_metrics(result)
    return result
