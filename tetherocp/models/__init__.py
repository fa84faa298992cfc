"""Symbolic CasADi models of electrodynamic tethers.

``build_model(params, kind)`` returns a :class:`TetherModel`: named ``casadi.Function``
objects for the right-hand side, the sensors, tensions, positions and energy functions.
"""

from tetherocp.models.base import TetherModel, line_angles, state_names
from tetherocp.models.dumbbell import build_dumbbell, dumbbell_expressions
from tetherocp.models.flexible import build_flexible, flexible_expressions, lumped_masses
from tetherocp.models.parameters import TetherParameters
from tetherocp.models.propagation import propagate, rk4_sensitivity, rk4_step

__all__ = [
    "TetherModel",
    "TetherParameters",
    "build_dumbbell",
    "build_flexible",
    "build_model",
    "dumbbell_expressions",
    "flexible_expressions",
    "line_angles",
    "lumped_masses",
    "propagate",
    "rhs_expression",
    "rk4_sensitivity",
    "rk4_step",
    "state_names",
]


def build_model(params: TetherParameters, kind: str) -> TetherModel:
    """Build the ``"dumbbell"`` or ``"flexible"`` model for ``params``.

    Parameters
    ----------
    params : TetherParameters
        Tether, orbit and field parameters (SI units).
    kind : {"dumbbell", "flexible"}
        The model.

    Returns
    -------
    TetherModel
        Its named ``casadi.Function`` objects.
    """
    if kind == "dumbbell":
        return build_dumbbell(params)
    if kind == "flexible":
        return build_flexible(params)
    raise ValueError(f"unknown model kind {kind!r}; expected 'dumbbell' or 'flexible'")


def rhs_expression(kind: str, params: TetherParameters, x, nu, u):
    """dx/dν as an expression of the symbols ``x``, ``nu``, ``u`` (see ``build_model``).

    Parameters
    ----------
    kind : {"dumbbell", "flexible"}
        The model.
    params : TetherParameters
        Tether, orbit and field parameters (SI units); ``inclination_deg`` and
        ``perigee_deg`` may be symbolic.
    x : casadi.SX
        State ``[q; q']``: angles in rad, rates in rad per unit ν.
    nu : casadi.SX
        True anomaly, rad.
    u : casadi.SX
        Current: ε̄ (dimensionless) for the dumbbell, A for the flexible tether.

    Returns
    -------
    casadi.SX
        dx/dν, the same length as ``x``.
    """
    if kind == "dumbbell":
        return dumbbell_expressions(params, x, nu, u)["rhs"]
    if kind == "flexible":
        return flexible_expressions(params, x, nu, u)["rhs"]
    raise ValueError(f"unknown model kind {kind!r}; expected 'dumbbell' or 'flexible'")
