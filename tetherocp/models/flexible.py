"""Flexible lumped-mass tether at fixed segment lengths, Eqs. (4)–(10) of the paper.

n point masses joined by inelastic links hang from the main satellite. Mass 1 is the
subsatellite end; segment j joins mass j+1 to mass j, p_j = Λ_j e(θ_j, φ_j) points away
from the main satellite (mass n+1, infinitely heavy, at the origin).

Eqs. (4)–(6) are the components of one vector equation per segment on the triad
(e_j, e_θ, e_φ). Writing it as a vector equation keeps the trigonometry shared and the
tension system symmetric:

    p_j'' = H(p_j, p_j') + g_j − g_{j+1}
            − τ_j (1/m_j + 1/m_{j+1}) e_j + τ_{j−1} e_{j−1}/m_j + τ_{j+1} e_{j+1}/m_{j+1},

where H is the Hill acceleration, g_k = F_k/(m_k ω² L) the electrodynamic acceleration of
mass k (Eq. 8) and τ_j = T_j/(ω² L) the tension of segment j in kg (τ_j = u_j m_j). The
e_j component of this equation at Λ_j'' = Λ_j' = 0 is Eq. (6) set to zero: a symmetric,
diagonally dominant tridiagonal system for τ, solved by elimination (no pivoting needed).
The e_θ and e_φ components give θ_j'' and φ_j'' (Eqs. 4–5).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from tetherocp.models.base import TetherModel, line_angles, state_names
from tetherocp.models.energy import energy_rate, hill_potential
from tetherocp.models.geometry import (
    dipole_direction,
    direction_rate,
    hill_acceleration,
    triad,
)
from tetherocp.models.parameters import TetherParameters


def lumped_masses(params: TetherParameters) -> np.ndarray:
    """Masses of the chain, kg, mass 1 (subsatellite end) first.

    Each segment's mass m_t/n is split half to each end; the half at the main satellite is
    dropped (that end does not move): m_1 = m_s + m_t/(2n), m_j = m_t/n for j ≥ 2.

    Parameters
    ----------
    params : TetherParameters
        The tether: segments, subsatellite and tether masses (kg).

    Returns
    -------
    numpy.ndarray, shape (n,)
        m_1 … m_n, kg.
    """
    n = params.segments
    masses = np.full(n, params.tether_mass_kg / n)
    masses[0] = params.subsatellite_mass_kg + params.tether_mass_kg / (2 * n)
    return masses


def solve_tridiagonal(lower, diag, upper, rhs):
    """Solve a tridiagonal system symbolically by forward elimination (Thomas).

    Parameters
    ----------
    lower, diag, upper, rhs : list of casadi.SX
        ``lower[j]`` multiplies unknown j−1 in row j (``lower[0]`` unused), ``upper[j]``
        multiplies unknown j+1 (``upper[-1]`` unused). The matrix must not need pivoting
        (here it is symmetric and diagonally dominant).

    Returns
    -------
    list of casadi.SX
        The unknowns, in the rows' order.
    """
    n = len(diag)
    c_prime, d_prime = [None] * n, [None] * n
    c_prime[0] = upper[0] / diag[0] if n > 1 else None
    d_prime[0] = rhs[0] / diag[0]
    for j in range(1, n):
        denom = diag[j] - lower[j] * c_prime[j - 1]
        if j < n - 1:
            c_prime[j] = upper[j] / denom
        d_prime[j] = (rhs[j] - lower[j] * d_prime[j - 1]) / denom
    sol = [None] * n
    sol[-1] = d_prime[-1]
    for j in range(n - 2, -1, -1):
        sol[j] = d_prime[j] - c_prime[j] * sol[j + 1]
    return sol


def flexible_expressions(params: TetherParameters, x, nu, current) -> dict:
    """Expressions of the flexible model for symbols ``x``, ``nu``, ``current``.

    ``params.inclination_deg`` and ``params.perigee_deg`` may themselves be CasADi
    symbols (continuation in the field geometry); everything else must be numeric.

    Parameters
    ----------
    params : TetherParameters
        The tether, orbit and field.
    x : casadi.SX
        State [θ_1 … θ_n, φ_1 … φ_n, θ'_1 … φ'_n] (rad, rad per unit ν).
    nu : casadi.SX
        True anomaly, rad.
    current : casadi.SX
        Tether current, A.

    Returns
    -------
    dict
        ``rhs``, ``tensions``, ``measure``, ``positions``, ``tip``, ``tip_rate``,
        ``midpoint``, ``libration``, ``tangent``, ``energy``, ``tangent_energy``,
        ``jacobi``, and ``masses`` (numpy).
    """
    n = params.segments
    theta, phi = x[0:n], x[n : 2 * n]
    theta_rate, phi_rate = x[2 * n : 3 * n], x[3 * n : 4 * n]

    masses = lumped_masses(params)
    seg = np.full(n, 1.0 / n)  # Λ_j = l_j / L
    inv_mass = list(1.0 / masses) + [0.0]  # 1/m_{n+1} = 0: the main satellite
    i_rad, w_rad = params.inclination_rad, params.perigee_rad

    e, e_th, e_ph, p, p_rate = [], [], [], [], []
    for j in range(n):
        ej, etj, epj = triad(theta[j], phi[j])
        e.append(ej)
        e_th.append(etj)
        e_ph.append(epj)
        p.append(seg[j] * ej)
        p_rate.append(seg[j] * direction_rate(theta[j], phi[j], theta_rate[j], phi_rate[j]))

    # Eq. (8): each mass carries half of each adjacent element's force I p × B; the
    # nondimensional acceleration is F_k / (m_k ω² L) = I μ_m / (2 μ m_k) (p_{k−1} + p_k) × b.
    b = dipole_direction(nu, i_rad, w_rad)
    per_amp = params.dipole_T_m3 / (2.0 * params.mu_m3_s2)
    g = []
    for k in range(n):
        tangent_sum = p[k] + (p[k - 1] if k > 0 else 0)
        g.append(current * per_amp / masses[k] * ca.cross(tangent_sum, b))
    g.append(ca.DM.zeros(3, 1))

    free = [hill_acceleration(p[j], p_rate[j]) + g[j] - g[j + 1] for j in range(n)]

    # e_j · p_j'' = −|p_j'|²/Λ_j keeps segment j's length fixed.
    diag, lower, upper, rhs_t = [], [], [], []
    for j in range(n):
        diag.append(-(inv_mass[j] + inv_mass[j + 1]))
        lower.append(ca.dot(e[j], e[j - 1]) * inv_mass[j] if j > 0 else 0)
        upper.append(ca.dot(e[j], e[j + 1]) * inv_mass[j + 1] if j < n - 1 else 0)
        rhs_t.append(-ca.sumsqr(p_rate[j]) / seg[j] - ca.dot(e[j], free[j]))
    tau = solve_tridiagonal(lower, diag, upper, rhs_t)

    theta_acc, phi_acc = [], []
    for j in range(n):
        acc = free[j] - tau[j] * (inv_mass[j] + inv_mass[j + 1]) * e[j]
        if j > 0:
            acc += tau[j - 1] * inv_mass[j] * e[j - 1]
        if j < n - 1:
            acc += tau[j + 1] * inv_mass[j + 1] * e[j + 1]
        # p'' = Λ[(θ'' cos φ − 2θ'φ' sin φ) e_θ + (φ'' + θ'² sin φ cos φ) e_φ − |e'|² e]
        sp, cp = ca.sin(phi[j]), ca.cos(phi[j])
        theta_acc.append(
            (ca.dot(acc, e_th[j]) / seg[j] + 2 * theta_rate[j] * phi_rate[j] * sp) / cp
        )
        phi_acc.append(ca.dot(acc, e_ph[j]) / seg[j] - theta_rate[j] ** 2 * sp * cp)

    xdot = ca.vertcat(theta_rate, phi_rate, *theta_acc, *phi_acc)

    length = params.length_m
    force_scale = params.omega_rad_s**2 * length  # τ (kg) × ω² L = tension (N)
    tensions = ca.vertcat(*tau) * force_scale
    tension_main = tau[n - 1] * force_scale * e[n - 1]

    # Positions: r_k = Σ_{j ≥ k} p_j; main satellite at the origin.
    r = [None] * (n + 1)
    r_rate = [None] * (n + 1)
    r[n] = ca.DM.zeros(3, 1)
    r_rate[n] = ca.DM.zeros(3, 1)
    for k in range(n - 1, -1, -1):
        r[k] = r[k + 1] + p[k]
        r_rate[k] = r_rate[k + 1] + p_rate[k]
    positions = ca.horzcat(*r) * length
    velocities = ca.horzcat(*r_rate) * length
    tip, tip_rate = r[0] * length, r_rate[0] * length
    midpoint = _arc_point(r, seg, 0.5) * length

    libration = line_angles(r[0], r_rate[0])
    tangent = ca.vertcat(theta[n - 1], phi[n - 1], theta_rate[n - 1], phi_rate[n - 1])
    # Eq. (12) with its point of reference moved from the main satellite to the first
    # discretized mass (mass n): the line from that mass to the tip. With one segment
    # there is no such mass and the line is the tether itself.
    first_mass_line = libration if n == 1 else line_angles(r[0] - r[n - 1],
                                                           r_rate[0] - r_rate[n - 1])
    jacobi = sum(
        masses[k] * (0.5 * ca.sumsqr(r_rate[k]) + hill_potential(r[k])) for k in range(n)
    )
    return {
        "rhs": xdot,
        "tensions": tensions,
        "measure": ca.vertcat(tension_main, tip),
        "positions": positions,
        "velocities": velocities,
        "tip": tip,
        "tip_rate": tip_rate,
        "midpoint": midpoint,
        "libration": libration,
        "tangent": tangent,
        "energy": energy_rate(libration, nu, i_rad, w_rad),
        "tangent_energy": energy_rate(tangent, nu, i_rad, w_rad),
        "first_mass_energy": energy_rate(first_mass_line, nu, i_rad, w_rad),
        "jacobi": jacobi,
        "masses": masses,
    }


def build_flexible(params: TetherParameters) -> TetherModel:
    """Build the flexible model's Functions.

    Parameters
    ----------
    params : TetherParameters
        Physical parameters; ``segments`` is n ≥ 1 (equal segment lengths L/n).

    Returns
    -------
    TetherModel
        ``rhs(x, nu, current_A)``; ``measure(x, nu, current_A)`` = [T_x, T_y, T_z of
        segment n at the main satellite, N; tip x, y, z, m] (Eq. 18 without biases); and
        the other Functions of :class:`~tetherocp.models.base.TetherModel`.
    """
    n = params.segments
    x = ca.SX.sym("x", 4 * n)
    nu = ca.SX.sym("nu")
    current = ca.SX.sym("current_A")
    ex = flexible_expressions(params, x, nu, current)

    def fn(name, inputs, names, outputs, out_names):
        return ca.Function(f"flexible{n}_{name}", inputs, outputs, names, out_names)

    full, full_names = [x, nu, current], ["x", "nu", "current_A"]
    return TetherModel(
        kind="flexible",
        params=params,
        n=n,
        masses=ex["masses"],
        state_names=state_names(n) if n > 1 else _flexible_names_n1(),
        control_name="current_A",
        rhs=fn("rhs", full, full_names, [ex["rhs"]], ["xdot"]),
        measure=fn("measure", full, full_names, [ex["measure"]], ["y"]),
        tensions=fn("tensions", full, full_names, [ex["tensions"]], ["T"]),
        positions=fn("positions", [x], ["x"], [ex["positions"]], ["r"]),
        velocities=fn("velocities", [x], ["x"], [ex["velocities"]], ["v"]),
        tip=fn("tip", [x], ["x"], [ex["tip"], ex["tip_rate"]], ["r", "v"]),
        midpoint=fn("midpoint", [x], ["x"], [ex["midpoint"]], ["r"]),
        libration=fn("libration", [x], ["x"], [ex["libration"]], ["angles"]),
        tangent=fn("tangent", [x], ["x"], [ex["tangent"]], ["angles"]),
        energy_rate=fn("E", [x, nu], ["x", "nu"], [ex["energy"]], ["E"]),
        tangent_energy_rate=fn("Etan", [x, nu], ["x", "nu"], [ex["tangent_energy"]], ["E"]),
        first_mass_energy_rate=fn("Efirst", [x, nu], ["x", "nu"], [ex["first_mass_energy"]],
                                  ["E"]),
        jacobi=fn("jacobi", [x], ["x"], [ex["jacobi"]], ["J"]),
    )


def _flexible_names_n1() -> tuple[str, ...]:
    return ("theta_1", "phi_1", "theta_1_rate", "phi_1_rate")


def _arc_point(r, seg, fraction):
    """Point at arc length ``fraction`` of the tether, measured from the main satellite.

    The links are straight, so between two masses the point lies on the chord; the
    segment that holds it is known when the model is built (fixed lengths).
    """
    n = len(seg)
    target = fraction * float(np.sum(seg))
    walked = 0.0
    for j in range(n - 1, -1, -1):  # segment n starts at the main satellite
        if walked + seg[j] >= target - 1e-15:
            s = (target - walked) / seg[j]
            return (1 - s) * r[j + 1] + s * r[j]
        walked += seg[j]
    return r[0]
