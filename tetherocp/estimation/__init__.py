"""State estimation: square-root unscented Kalman filter as CasADi Functions.

Public names
------------
SigmaPoints
    Scaled sigma-point scheme (alpha, beta, kappa; kappa None means 3 - L), the default.
SimplexSigmaPoints, CubatureSigmaPoints
    The spherical simplex set (L + 2 points) and the cubature rule (2L points).
SquareRootUKF
    Builds ``predict``/``update`` casadi.Functions from a process and a measurement model.
run_filter
    Plain-Python multi-rate driver around a :class:`SquareRootUKF`.
"""

from tetherocp.estimation.sigma import (
    CubatureSigmaPoints,
    SigmaPoints,
    SigmaSet,
    SigmaWeights,
    SimplexSigmaPoints,
)
from tetherocp.estimation.srukf import SquareRootUKF
from tetherocp.estimation.stepper import (
    FilterResult,
    FilterStepper,
    NonFiniteFilterError,
    run_filter,
)

__all__ = [
    "CubatureSigmaPoints",
    "FilterResult",
    "FilterStepper",
    "NonFiniteFilterError",
    "SigmaPoints",
    "SigmaSet",
    "SigmaWeights",
    "SimplexSigmaPoints",
    "SquareRootUKF",
    "run_filter",
]
