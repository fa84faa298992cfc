"""Spherical-angle geometry and the dipole field, as CasADi expressions.

A segment direction is e(θ, φ) = (cos θ cos φ, sin θ cos φ, sin φ) in the orbital (Hill)
frame. Together with e_θ = ∂e/∂θ / cos φ and e_φ = ∂e/∂φ it forms a right-handed
orthonormal triad (e, e_θ, e_φ); the models project the vector equations of motion on it.
"""

from __future__ import annotations

import casadi as ca


def triad(theta, phi):
    """Orthonormal triad (e, e_θ, e_φ) of a segment, each a 3-vector expression.

    Parameters
    ----------
    theta, phi : casadi.SX
        In-plane and out-of-plane angles, rad.

    Returns
    -------
    tuple of casadi.SX
        ``e`` along the segment, ``e_theta`` along increasing θ (horizontal),
        ``e_phi`` along increasing φ.
    """
    ct, st = ca.cos(theta), ca.sin(theta)
    cp, sp = ca.cos(phi), ca.sin(phi)
    e = ca.vertcat(ct * cp, st * cp, sp)
    e_theta = ca.vertcat(-st, ct, 0)
    e_phi = ca.vertcat(-ct * sp, -st * sp, cp)
    return e, e_theta, e_phi


def direction_rate(theta, phi, theta_rate, phi_rate):
    """Rate of change e' of the unit vector, d/dν of e(θ, φ).

    Parameters
    ----------
    theta, phi : casadi.SX
        In-plane and out-of-plane angles, rad.
    theta_rate, phi_rate : casadi.SX
        Their rates θ', φ', rad per unit ν.

    Returns
    -------
    casadi.SX
        e', a 3-vector per unit ν.
    """
    _, e_theta, e_phi = triad(theta, phi)
    return theta_rate * ca.cos(phi) * e_theta + phi_rate * e_phi


def dipole_direction(nu, inclination_rad, perigee_rad):
    """Non-tilted dipole field at the orbit, divided by μ_m/R³ (Eq. 10).

    Parameters
    ----------
    nu : casadi.SX
        True anomaly ν, rad.
    inclination_rad, perigee_rad : float
        Orbit inclination i and argument of perigee ϖ, rad.

    Returns
    -------
    casadi.SX
        b = (−2 sin(ϖ+ν) sin i, cos(ϖ+ν) sin i, cos i); B = (μ_m/R³) b.
    """
    u = perigee_rad + nu
    si, ci = ca.sin(inclination_rad), ca.cos(inclination_rad)
    return ca.vertcat(-2 * ca.sin(u) * si, ca.cos(u) * si, ci)


def hill_acceleration(r, v):
    """Gravity-gradient and inertial acceleration of a point in Hill's frame.

    Nondimensional (lengths by L, time by 1/ω): the linearised relative motion about a
    circular orbit, r'' = H(r, r') + f with H = (2y' + 3x, −2x', −z).

    Parameters
    ----------
    r : casadi.SX
        Position (x, y, z), nondimensional (by L).
    v : casadi.SX
        Velocity r', nondimensional (by ω L).

    Returns
    -------
    casadi.SX
        H(r, r'), nondimensional (by ω² L).
    """
    return ca.vertcat(2 * v[1] + 3 * r[0], -2 * v[0], -r[2])
