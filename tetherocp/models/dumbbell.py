"""Rigid dumbbell tether, Eqs. (1)–(3) of the paper.

The tether is a rigid rod of length L from the main satellite (origin of the orbital
frame, on a circular orbit) to the subsatellite; the electrodynamic torque enters through
the dimensionless current ε̄ = f_e I μ_m / (μ (m_s + m_t/3)).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from tetherocp.models.base import TetherModel, line_angles, state_names
from tetherocp.models.energy import energy_rate, hill_potential
from tetherocp.models.geometry import direction_rate, triad
from tetherocp.models.parameters import TetherParameters


def dumbbell_accelerations(q, q_rate, nu, eps, inclination_rad, perigee_rad):
    """θ'' and φ'' of Eqs. (1)–(2), with the field phase ϖ + ν.

    Parameters
    ----------
    q, q_rate : casadi.SX
        [θ, φ] and [θ', φ'].
    nu : casadi.SX
        True anomaly, rad.
    eps : casadi.SX
        Dimensionless current ε̄.
    inclination_rad, perigee_rad : float
        Orbit inclination and argument of perigee, rad.

    Returns
    -------
    casadi.SX
        [θ'', φ''], rad per unit ν squared.
    """
    theta, phi = q[0], q[1]
    dtheta, dphi = q_rate[0], q_rate[1]
    u = perigee_rad + nu
    si, ci = ca.sin(inclination_rad), ca.cos(inclination_rad)
    st, ct = ca.sin(theta), ca.cos(theta)
    sp, cp = ca.sin(phi), ca.cos(phi)
    tp = sp / cp
    theta_acc = (
        2 * (dtheta + 1) * dphi * tp
        - 3 * st * ct
        - eps * (si * tp * (2 * ca.sin(u) * ct - ca.cos(u) * st) + ci)
    )
    phi_acc = -sp * cp * ((dtheta + 1) ** 2 + 3 * ct**2) + eps * (
        2 * ca.sin(u) * st + ca.cos(u) * ct
    ) * si
    return ca.vertcat(theta_acc, phi_acc)


def dumbbell_tension_factor(q, q_rate):
    """Bracket of Eq. (3): φ'² + (θ'+1)² cos²φ + 3 cos²θ cos²φ − 1 (dimensionless).

    Parameters
    ----------
    q : casadi.SX
        [θ, φ], rad.
    q_rate : casadi.SX
        [θ', φ'], rad per unit ν.

    Returns
    -------
    casadi.SX
        The bracket; the tension is (m_s + m_t/2) ω² l times it, N.
    """
    theta, phi = q[0], q[1]
    cp2 = ca.cos(phi) ** 2
    return q_rate[1] ** 2 + (q_rate[0] + 1) ** 2 * cp2 + 3 * ca.cos(theta) ** 2 * cp2 - 1


def dumbbell_expressions(params: TetherParameters, x, nu, eps) -> dict:
    """Expressions of the dumbbell model for symbols ``x``, ``nu``, ``eps``.

    ``params.inclination_deg`` and ``params.perigee_deg`` may be CasADi symbols.

    Parameters
    ----------
    params : TetherParameters
        The tether, orbit and field.
    x : casadi.SX
        State [θ, φ, θ', φ'] (rad, rad per unit ν).
    nu : casadi.SX
        True anomaly, rad.
    eps : casadi.SX
        Dimensionless current ε̄.

    Returns
    -------
    dict
        ``rhs``, ``tension``, ``measure``, ``tip``, ``tip_rate``, ``energy``, ``jacobi``
        and ``tension_mass`` (kg).
    """
    q, q_rate = x[0:2], x[2:4]
    i_rad, w_rad = params.inclination_rad, params.perigee_rad
    length = params.length_m
    xdot = ca.vertcat(q_rate, dumbbell_accelerations(q, q_rate, nu, eps, i_rad, w_rad))
    # Eq. (3): the end mass m_s plus half the tether, at the rod's full length.
    tension_mass = params.subsatellite_mass_kg + 0.5 * params.tether_mass_kg
    tension = tension_mass * params.omega_rad_s**2 * length * dumbbell_tension_factor(q, q_rate)
    e, _, _ = triad(q[0], q[1])
    e_rate = direction_rate(q[0], q[1], q_rate[0], q_rate[1])
    return {
        "rhs": xdot,
        "tension": tension,
        "measure": tension * e,
        "tip": length * e,
        "tip_rate": length * e_rate,
        "energy": energy_rate(x, nu, i_rad, w_rad),
        "jacobi": tension_mass * (0.5 * ca.sumsqr(e_rate) + hill_potential(e)),
        "tension_mass": tension_mass,
    }


def build_dumbbell(params: TetherParameters) -> TetherModel:
    """Build the dumbbell model's Functions.

    Parameters
    ----------
    params : TetherParameters
        Physical parameters; ``segments`` is ignored (the rod is one segment).

    Returns
    -------
    TetherModel
        ``rhs(x, nu, eps)``, ``measure(x, nu, eps)`` = tension vector at the main
        satellite in N (Eq. 17 without biases), and the other Functions of
        :class:`~tetherocp.models.base.TetherModel`.
    """
    x = ca.SX.sym("x", 4)
    nu = ca.SX.sym("nu")
    eps = ca.SX.sym("eps")
    ex = dumbbell_expressions(params, x, nu, eps)
    r_tip = ex["tip"]
    line = line_angles(r_tip, ex["tip_rate"])
    positions = ca.horzcat(r_tip, ca.DM.zeros(3, 1))
    velocities = ca.horzcat(ex["tip_rate"], ca.DM.zeros(3, 1))
    inputs, names = [x, nu, eps], ["x", "nu", "eps"]
    return TetherModel(
        kind="dumbbell",
        params=params,
        n=1,
        masses=np.array([ex["tension_mass"]]),
        state_names=state_names(1),
        control_name="eps",
        rhs=ca.Function("dumbbell_rhs", inputs, [ex["rhs"]], names, ["xdot"]),
        measure=ca.Function("dumbbell_measure", inputs, [ex["measure"]], names, ["y"]),
        tensions=ca.Function("dumbbell_tensions", inputs, [ex["tension"]], names, ["T"]),
        positions=ca.Function("dumbbell_positions", [x], [positions], ["x"], ["r"]),
        velocities=ca.Function("dumbbell_velocities", [x], [velocities], ["x"], ["v"]),
        tip=ca.Function("dumbbell_tip", [x], [r_tip, ex["tip_rate"]], ["x"], ["r", "v"]),
        midpoint=ca.Function("dumbbell_midpoint", [x], [0.5 * r_tip], ["x"], ["r"]),
        # The rod is straight: the tip line and the tangent are the rod's direction, in the
        # canonical angles (φ in [−π/2, π/2]) so that (θ + π, π − φ) reads as (θ, φ).
        libration=ca.Function("dumbbell_libration", [x], [line], ["x"], ["angles"]),
        tangent=ca.Function("dumbbell_tangent", [x], [line], ["x"], ["angles"]),
        energy_rate=ca.Function("dumbbell_E", [x, nu], [ex["energy"]], ["x", "nu"], ["E"]),
        tangent_energy_rate=ca.Function(
            "dumbbell_Etan", [x, nu], [ex["energy"]], ["x", "nu"], ["E"]
        ),
        first_mass_energy_rate=ca.Function(
            "dumbbell_Efirst", [x, nu], [ex["energy"]], ["x", "nu"], ["E"]
        ),
        jacobi=ca.Function("dumbbell_jacobi", [x], [ex["jacobi"]], ["x"], ["J"]),
    )
