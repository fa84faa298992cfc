"""Energy functions shared by the models and the controller."""

from __future__ import annotations

import casadi as ca

from tetherocp.models.geometry import dipole_direction, direction_rate, triad


def energy_rate(angles, nu, inclination_rad, perigee_rad):
    """Energy-rate function E of Eq. (12) for a direction and its rate.

    E is the power of the unit electrodynamic torque on the direction e(θ, φ):
    E = (e × b) · e', which expands to Eq. (12),
    E = φ'(2 sin ν sin θ + cos ν cos θ) sin i
        − [sin i tan φ (2 sin ν cos θ − cos ν sin θ) + cos i] θ' cos² φ,
    with ν replaced by ϖ + ν for a non-zero argument of perigee.

    Parameters
    ----------
    angles : casadi.SX
        [θ, φ, θ', φ'], rad and rad per unit ν.
    nu : casadi.SX
        True anomaly, rad.
    inclination_rad, perigee_rad : float
        Orbit inclination and argument of perigee, rad.

    Returns
    -------
    casadi.SX
        E, nondimensional (per unit ν).
    """
    theta, phi, theta_rate, phi_rate = (angles[k] for k in range(4))
    e, _, _ = triad(theta, phi)
    e_rate = direction_rate(theta, phi, theta_rate, phi_rate)
    b = dipole_direction(nu, inclination_rad, perigee_rad)
    return ca.dot(ca.cross(e, b), e_rate)


def hill_potential(r):
    """Effective potential of Hill's equations per unit mass, −3/2 x² + 1/2 z².

    Parameters
    ----------
    r : casadi.SX
        Position (x, y, z) in the orbital frame, nondimensional (lengths by L).

    Returns
    -------
    casadi.SX
        The potential, nondimensional (by ω² L²).
    """
    return -1.5 * r[0] ** 2 + 0.5 * r[2] ** 2
