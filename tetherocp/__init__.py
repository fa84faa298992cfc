"""tetherocp: estimation and control of electrodynamic space tethers with CasADi."""

from tetherocp.problem import CurrentLaw, Problem, ProblemError, load_problem, parse_problem

__version__ = "0.1.0"

__all__ = ["CurrentLaw", "Problem", "ProblemError", "__version__", "load_problem", "parse_problem"]
