"""State estimation: square-root unscented Kalman filter as CasADi Functions.

Public names
------------
SigmaPoints
    Scaled sigma-point scheme (alpha, beta, kappa; kappa None means 3 - L).
SquareRootUKF
    Builds ``predict``/``update`` casadi.Functions from a process and a measurement model.
run_filter
    Plain-Python multi-rate driver around a :class:`SquareRootUKF`.
"""

from tetherocp.estimation.sigma import SigmaPoints, SigmaWeights
from tetherocp.estimation.srukf import SquareRootUKF
from tetherocp.estimation.stepper import (
    FilterResult,
    FilterStepper,
    NonFiniteFilterError,
    run_filter,
)

__all__ = [
    "FilterResult",
    "FilterStepper",
    "NonFiniteFilterError",
    "SigmaPoints",
    "SigmaWeights",
    "SquareRootUKF",
    "run_filter",
]
