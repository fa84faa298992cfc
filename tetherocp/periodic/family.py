"""A problem's right-hand side as a family in its continuous parameters.

Periodic orbits are solved, and continued, with the NLP built once per model structure and
node count; what changes between solves — the current law's mean and amplitude, the orbit
inclination, the argument of perigee — enters as the parameter vector

    p = [mean, amplitude, inclination_deg, perigee_deg]

of ``rhs(x, nu, p)``, with mean and amplitude in the model's control unit (ε̄ for the
dumbbell, A for the flexible tether).
"""

from __future__ import annotations

from dataclasses import replace

import casadi as ca
import numpy as np

from tetherocp.models import rhs_expression
from tetherocp.problem import Problem, ProblemError

#: Order of the entries of p.
PARAMETERS = ("mean", "amplitude", "inclination_deg", "perigee_deg")
#: The entries of p that carry the current. With them at zero the equilibrium (the
#: straight, vertical tether, x = 0) is the exact orbit: the forcing a solve from rest
#: continues from zero (:func:`tetherocp.collocation.start.forcing_homotopy`).
CURRENT_ENTRIES = (PARAMETERS.index("mean"), PARAMETERS.index("amplitude"))


def family_rhs(problem: Problem) -> ca.Function:
    """``(x, nu, p) -> xdot`` for the problem's model structure (kind, n, masses, orbit).

    Parameters
    ----------
    problem : Problem
        Its kind, masses, lengths and harmonic fix the Function; the values in
        :data:`PARAMETERS` become the input ``p``.

    Returns
    -------
    casadi.Function
        ``family_rhs(x, nu, p) -> xdot``.
    """
    x = ca.SX.sym("x", 4 * problem.params.segments)
    nu = ca.SX.sym("nu")
    p = ca.SX.sym("p", len(PARAMETERS))
    params = replace(problem.params, inclination_deg=p[2], perigee_deg=p[3])
    # The law's own expression with its mean and amplitude as parameters (a fourier law's
    # further terms stay fixed), so every law reaches the solver by the same path.
    u = problem.current.expression_of(nu, p[0], p[1])
    xdot = rhs_expression(problem.kind, params, x, nu, u)
    return ca.Function("family_rhs", [x, nu, p], [xdot], ["x", "nu", "p"], ["xdot"])


def family_parameters(problem: Problem) -> np.ndarray:
    """The problem's own p.

    Parameters
    ----------
    problem : Problem
        The problem.

    Returns
    -------
    numpy.ndarray
        ``[mean, amplitude, inclination_deg, perigee_deg]`` (see :data:`PARAMETERS`):
        the current in the model's control unit (ε̄ or A), the angles in degrees.
    """
    return np.array([
        problem.current.mean,
        problem.current.amplitude,
        problem.params.inclination_deg,
        problem.params.perigee_deg,
    ])


def structure_key(problem: Problem) -> tuple:
    """What the family's Function depends on besides p (a cache key).

    Parameters
    ----------
    problem : Problem
        The problem.

    Returns
    -------
    tuple
        Hashable: the model kind, the parameters other than the orbit angles, the
        current harmonic and a fourier law's coefficients.
    """
    params = replace(problem.params, inclination_deg=0.0, perigee_deg=0.0)
    law = problem.current
    return (problem.kind, params, law.harmonic, law.cos, law.sin)


def parameter_index(problem: Problem, key: str) -> tuple[int, float]:
    """Where a problem key sits in p, and the factor from the key's unit to p's.

    Parameters
    ----------
    problem : Problem
        The problem (the dumbbell's ampere keys convert to ε̄).
    key : str
        ``current.mean_A``, ``current.amplitude_A``, ``current.mean_eps``,
        ``current.amplitude_eps``, ``orbit.inclination_deg`` or ``orbit.perigee_deg``.

    Returns
    -------
    index : int
        The entry of p (:data:`PARAMETERS`).
    factor : float
        p's value per unit of the key: 1, or the dumbbell's ε̄ per ampere for a current in
        amperes.

    Raises
    ------
    ProblemError
        For a key that is not a continuation parameter, or a current in the unit the
        problem file does not use.
    """
    if key in ("orbit.inclination_deg", "orbit.perigee_deg"):
        return PARAMETERS.index(key.split(".")[1]), 1.0
    table, _, name = key.partition(".")
    if table == "current" and name in ("mean_A", "amplitude_A", "mean_eps", "amplitude_eps"):
        slot, unit = name.split("_")
        law = problem.current
        if problem.kind == "flexible" and unit == "eps":
            raise ProblemError(f"{key}: the flexible model's current is in amperes (use _A)")
        if unit != law.file_unit:
            words = {"A": "in amperes", "eps": "as eps"}[law.file_unit]
            raise ProblemError(f"{key}: this dumbbell problem gives its current {words}")
        return PARAMETERS.index(slot), 1.0 / law.file_units_per_unit
    allowed = ("current.mean_A, current.amplitude_A, current.mean_eps, current.amplitude_eps, "
               "orbit.inclination_deg, orbit.perigee_deg")
    raise ProblemError(f"cannot continue in {key!r}; continuation parameters: {allowed}")
