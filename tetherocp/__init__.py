"""tetherocp: estimation and control of electrodynamic space tethers with CasADi.

The short API::

    import tetherocp

    problem = tetherocp.load_problem("flexible_n8_fig9")        # a path, or a shipped name
    orbit = tetherocp.periodic.solve(problem, nodes=150)          # or tetherocp.periodic.load
    result = tetherocp.run_scenario("simulate_case4_filtered", overrides={"run.orbits": 1.0})
    orbit = tetherocp.load_any("flexible_n8_fig9")     # any result file, read by its schema

``tetherocp.periodic``, :func:`run_scenario` and :func:`~tetherocp.results.load_any` import
their layers on first use, so ``import tetherocp`` stays quick. Long steps (building and
compiling kernels, solving, running) say nothing unless asked: ``progress=True`` for one
call, or ``tetherocp.progress.enable()`` for every call after it (messages on stderr).
"""

from tetherocp.problem import CurrentLaw, Problem, ProblemError, load_problem, parse_problem
from tetherocp.provenance import __version__
from tetherocp.scenario import Scenario, load_scenario

__all__ = ["CurrentLaw", "Problem", "ProblemError", "Scenario", "__version__", "load_any",
           "load_problem", "load_scenario", "parse_problem", "periodic", "progress",
           "run_scenario"]


def run_scenario(scenario, progress: bool = False, reference=None, backend: str = "auto", *,
                 overrides: dict | None = None):
    """Build, run and measure a scenario: what ``tetherocp estimate`` / ``simulate`` do.

    Parameters
    ----------
    scenario : Scenario, str or pathlib.Path
        A loaded scenario, a scenario TOML file, or the name of a shipped scenario
        (``"simulate_case4_filtered"``; see ``tetherocp problems``).
    progress : bool
        Show on stderr what is being built and compiled (the first run of a model builds
        its kernels: tens of seconds for an n = 8 filter) and a bar of the run's steps.
    reference : tetherocp.periodic.PeriodicOrbit, optional
        The reference orbit; default: the one the scenario names.
    backend : {"auto", "vm", "c"}
        Where the per-step kernels run: compiled C (``"auto"`` when a C compiler is found)
        or CasADi's virtual machine; both give the same numbers.
    overrides : dict, optional
        ``{"table.key": value}`` settings applied on top of the scenario, like the command
        line's ``--set`` (e.g. ``{"run.orbits": 1.0}``); validated like the file.

    Returns
    -------
    tetherocp.simulation.RunResult
        Truth, estimates, control and measurements, with ``metrics`` (a dict of scalars
        in the units their keys name, e.g. ``tip_error_mean_m``).

    Raises
    ------
    ProblemError
        On a bad scenario file or override.
    """
    from tetherocp.simulation import run_scenario as _run_scenario

    if not isinstance(scenario, Scenario):
        scenario = load_scenario(scenario)
    scenario = scenario.with_values(overrides or {}, origin="override")
    return _run_scenario(scenario, progress=progress, reference=reference, backend=backend)


def __getattr__(name: str):
    # Subpackages load on first attribute access (``tetherocp.periodic.solve`` after a bare
    # ``import tetherocp``); the periodic layers take half a second to import.
    if name in ("periodic", "progress"):
        import importlib

        return importlib.import_module(f"tetherocp.{name}")
    if name == "load_any":
        # its readers reach every layer; its home documents it (tetherocp.results)
        from tetherocp.results import load_any

        return load_any
    raise AttributeError(f"module 'tetherocp' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | {"load_any", "periodic", "progress"})
