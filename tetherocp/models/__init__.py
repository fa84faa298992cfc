"""Symbolic CasADi models of electrodynamic tethers.

``build_model(params, kind)`` returns a :class:`TetherModel`: named ``casadi.Function``
objects for the right-hand side, the sensors, tensions, positions and energy functions.
"""

from tetherocp.models.base import TetherModel, line_angles, state_names
from tetherocp.models.dumbbell import build_dumbbell
from tetherocp.models.flexible import build_flexible, lumped_masses
from tetherocp.models.parameters import TetherParameters
from tetherocp.models.propagation import propagate, rk4_step

__all__ = [
    "TetherModel",
    "TetherParameters",
    "build_dumbbell",
    "build_flexible",
    "build_model",
    "line_angles",
    "lumped_masses",
    "propagate",
    "rk4_step",
    "state_names",
]


def build_model(params: TetherParameters, kind: str) -> TetherModel:
    """Build the ``"dumbbell"`` or ``"flexible"`` model for ``params``."""
    if kind == "dumbbell":
        return build_dumbbell(params)
    if kind == "flexible":
        return build_flexible(params)
    raise ValueError(f"unknown model kind {kind!r}; expected 'dumbbell' or 'flexible'")
