"""The electrodynamic force on the tether system, and the current's unit.

The force is what the optimal current (:mod:`tetherocp.periodic.optimal`) trades against
the libration: its orbit average is the drag or thrust objective and the drag bound.

Electrodynamic force on the system
----------------------------------
A tether element dl carrying the current I (flowing along dl, i.e. away from the main
satellite, the sign of the models' electrodynamic force) feels dF = I dl × B. The
models take the dipole field uniform over the tether (L ≪ R) and equal to its value at the main satellite,
B = (μ_m / R³) b(ν), b = (−2 sin(ϖ+ν) sin i, cos(ϖ+ν) sin i, cos i) in the orbital frame
(x radial, y along-track, z orbit normal; :func:`tetherocp.models.geometry.dipole_direction`).
With a uniform current the integral over the tether is that of dl alone:

* flexible chain: dl runs along the straight links, ∫ dl = Σ_j l_j e_j = r_tip, so
  F = I (μ_m/R³) r_tip × b — the force depends on the chain only through the tip vector;
* dumbbell: the same with r_tip = L e(θ, φ), and I = ε̄ / (f_e μ_m / (μ (m_s + m_t/3)))
  (the problem file's conversion).

This is the force on the whole system (main satellite, tether and subsatellite): the
flexible model hands each lumped mass half of each adjacent link's force, and the half of
link n at the main satellite acts on the main satellite. Its along-track component
F_y = I (μ_m/R³) (r_z b_x − r_x b_z) changes the semimajor axis (Gauss: da/dt = 2 F_y /
(m n_orbit) for a circular orbit). For the vertical tether (r = L x̂) F_y = −I (μ_m/R³) L
cos i: a positive current gives **F_y < 0, drag: deorbit** on a prograde orbit (the
passive bare tether's mode, since the motional EMF v × B drives the current upward); F_y >
0 is thrust (boost). The orbit average is F̄_y = (1/2π) ∫ F_y dν: by the LGL quadrature
in the NLP, by the trapezoid rule on a uniform grid in :func:`mean_force`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import casadi as ca
import numpy as np

from tetherocp.models.geometry import dipole_direction
from tetherocp.problem import Problem

if TYPE_CHECKING:
    from tetherocp.periodic.orbit import PeriodicOrbit

__all__ = ["along_track_force", "amperes_per_unit", "force_expression", "mean_force"]


def amperes_per_unit(problem: Problem) -> float:
    """Amperes per unit of the model's control (1 for the flexible tether).

    Parameters
    ----------
    problem : Problem
        The problem; the dumbbell's ε̄ = f_e I μ_m / (μ (m_s + m_t/3)).

    Returns
    -------
    float
        I / u, A (:attr:`tetherocp.problem.CurrentLaw.amperes_per_unit`).
    """
    return problem.current.amperes_per_unit


def force_expression(problem: Problem, x, nu, u):
    """The electrodynamic force on the system as a CasADi expression (module docstring).

    Parameters
    ----------
    problem : Problem
        The problem (model, current unit and field geometry).
    x : casadi.SX or casadi.MX, shape (nx, 1)
        State.
    nu : casadi.SX or casadi.MX
        True anomaly, rad.
    u : casadi.SX or casadi.MX
        Control in the model's unit (ε̄ or A).

    Returns
    -------
    casadi.SX or casadi.MX, shape (3, 1)
        F = I (μ_m/R³) r_tip × b in the orbital frame, N.
    """
    p = problem.params
    r_tip = problem.model.tip(x)[0]
    b = dipole_direction(nu, p.inclination_rad, p.perigee_rad)
    return u * amperes_per_unit(problem) * p.field_scale_T * ca.cross(r_tip, b)


def along_track_force(problem: Problem, x, nu, u) -> np.ndarray:
    """The electrodynamic force on the system at states ``x``, N (orbital frame).

    Parameters
    ----------
    problem : Problem
        The problem (model and field geometry).
    x : array_like, shape (K, nx)
        States.
    nu : array_like, shape (K,)
        True anomaly, rad.
    u : array_like, shape (K,)
        Control in the model's unit (ε̄ or A).

    Returns
    -------
    numpy.ndarray, shape (K, 3)
        F = I (μ_m/R³) r_tip × b; column 1 (y) is the along-track force, negative = drag.
    """
    xs = ca.SX.sym("x", problem.model.nx)
    ns, us = ca.SX.sym("nu"), ca.SX.sym("u")
    fn = ca.Function("force", [xs, ns, us], [force_expression(problem, xs, ns, us)])
    x = np.atleast_2d(np.asarray(x, dtype=float))
    nu = np.atleast_1d(np.asarray(nu, dtype=float))
    u = np.broadcast_to(np.asarray(u, dtype=float), nu.shape)
    return np.asarray(fn.map(nu.size)(x.T, nu[None, :], u[None, :])).T


def mean_force(orbit: PeriodicOrbit, samples: int = 512) -> float:
    """Orbit-averaged along-track force F̄_y of an orbit under its own law, N.

    By the trapezoid rule on a uniform grid of the interpolated orbit (spectrally accurate
    for a smooth periodic integrand), so it does not share the NLP's LGL quadrature: the
    same number for a fixed-law orbit and an optimum.

    Parameters
    ----------
    orbit : PeriodicOrbit
        Any orbit (fixed-law or optimal); its problem's law gives the current.
    samples : int
        Points of the uniform grid over one period.

    Returns
    -------
    float
        F̄_y, N (negative: drag, deorbit).
    """
    nu = 2 * np.pi * np.arange(samples) / samples
    force = along_track_force(orbit.problem, orbit.interpolate(nu), nu,
                              orbit.problem.current.values(nu))
    return float(np.mean(force[:, 1]))
