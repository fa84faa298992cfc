"""Independent Cartesian oracle: point masses in Hill's equations joined by rigid links.

This module is written from first principles, in plain NumPy, without reference to
``tetherocp.models``. It formulates the lumped-mass tether as a constrained multibody
system in Cartesian coordinates:

* n point masses k = 1 … n (mass 1 is the subsatellite end, the tip) in the orbital (Hill)
  frame of a main satellite on a circular orbit. Nondimensional lengths (by the total
  tether length L) and time (by 1/ω), ``'`` = d/dν::

      x'' − 2y' − 3x = f_x,    y'' + 2x' = f_y,    z'' + z = f_z,

  with f the external force divided by m ω² L;
* the main satellite is mass n+1, infinitely heavy, fixed at the origin;
* segment j joins mass j+1 to mass j: p_j = r_j − r_{j+1} (r_{n+1} = 0), held at length
  Λ_j by the holonomic constraint c_j = |p_j|² − Λ_j² = 0;
* the link forces are Lagrange multipliers λ: with the constraint Jacobian J = ∂c/∂r,

      [M  Jᵀ] [a]   [F   ]
      [J  0 ] [μ] = [−J̇ v],   J̇ v = 2 |p_j'|²,

  solved densely with :func:`numpy.linalg.solve`. The constraint force is −Jᵀ μ, so the
  tension of segment j is T_j = 2 μ_j Λ_j ω² L (see :func:`kkt_accelerations`);
* electrodynamic forces (paper Eqs. 8–10), computed in SI units: the element with tangent
  p_j (metres) carrying current I feels I p_j × B, half of it applied to each end mass;
  B = (μ_m/R³)(−2 sin(ϖ+ν) sin i, cos(ϖ+ν) sin i, cos i).

It also maps the angle state of the project (x = [θ_1…θ_n, φ_1…φ_n, θ'…, φ'…]) to
Cartesian positions/velocities and maps Cartesian accelerations back to θ_j'', φ_j''.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Earth's gravitational parameter, m^3/s^2 (DESIGN.md default).
MU_EARTH = 3.986004418e14
#: Dipole strength of the non-tilted Earth field, T m^3 (DESIGN.md default).
DIPOLE = 8.0e15


@dataclass(frozen=True, eq=False)
class Chain:
    """Physical description of the chain, independent of the package's parameter class.

    Parameters
    ----------
    length_m : float
        Total tether length L, m (the length unit of the nondimensional coordinates).
    masses_kg : numpy.ndarray
        Point masses m_1 … m_n, kg, mass 1 (tip) first.
    seg : numpy.ndarray
        Nondimensional segment lengths Λ_1 … Λ_n (segment j joins mass j+1 to mass j).
    radius_m : float
        Orbit radius R, m.
    inclination_rad : float
        Orbit inclination i, rad.
    perigee_rad : float
        Argument of perigee ϖ, rad; the field phase is ϖ + ν.
    mu : float
        Gravitational parameter, m^3/s^2.
    mu_m : float
        Dipole strength, T m^3.
    """

    length_m: float
    masses_kg: np.ndarray
    seg: np.ndarray
    radius_m: float
    inclination_rad: float
    perigee_rad: float = 0.0
    mu: float = MU_EARTH
    mu_m: float = DIPOLE

    @classmethod
    def lumped(
        cls,
        length_m: float,
        subsatellite_mass_kg: float,
        tether_mass_kg: float,
        radius_m: float,
        inclination_deg: float,
        segments: int,
        perigee_deg: float = 0.0,
        mu: float = MU_EARTH,
        mu_m: float = DIPOLE,
    ) -> Chain:
        """Equal segments, each segment's mass split half to each end.

        Parameters
        ----------
        length_m, subsatellite_mass_kg, tether_mass_kg, radius_m : float
            L (m), m_s (kg), m_t (kg), R (m).
        inclination_deg, perigee_deg : float
            i and ϖ, degrees.
        segments : int
            n ≥ 1.
        mu, mu_m : float
            μ (m^3/s^2) and μ_m (T m^3).

        Returns
        -------
        Chain
            m_1 = m_s + m_t/(2n), m_k = m_t/n (k ≥ 2; the main satellite's half is
            irrelevant since it does not move), Λ_j = 1/n.
        """
        n = int(segments)
        seg_mass = tether_mass_kg / n
        masses = np.full(n, seg_mass)
        masses[0] = subsatellite_mass_kg + 0.5 * seg_mass
        return cls(
            length_m=float(length_m),
            masses_kg=masses,
            seg=np.full(n, 1.0 / n),
            radius_m=float(radius_m),
            inclination_rad=math.radians(inclination_deg),
            perigee_rad=math.radians(perigee_deg),
            mu=float(mu),
            mu_m=float(mu_m),
        )

    @property
    def n(self) -> int:
        """Number of moving masses (= number of segments)."""
        return len(self.masses_kg)

    @property
    def omega(self) -> float:
        """Orbital rate sqrt(μ/R³), rad/s."""
        return math.sqrt(self.mu / self.radius_m**3)


# --------------------------------------------------------------------------------------
# Angle state <-> Cartesian
# --------------------------------------------------------------------------------------


def split_state(x):
    """Split an angle state into θ, φ, θ', φ' (each length n).

    Parameters
    ----------
    x : array_like
        [θ_1…θ_n, φ_1…φ_n, θ_1'…θ_n', φ_1'…φ_n'], length 4n.

    Returns
    -------
    tuple of numpy.ndarray
        ``theta, phi, theta_rate, phi_rate``.
    """
    x = np.asarray(x, dtype=float).ravel()
    n = x.size // 4
    if 4 * n != x.size:
        raise ValueError("state length must be a multiple of 4")
    return x[:n], x[n : 2 * n], x[2 * n : 3 * n], x[3 * n :]


def direction_and_partials(theta, phi):
    """Unit vector e(θ, φ) and its first and second partial derivatives.

    Parameters
    ----------
    theta, phi : numpy.ndarray
        Angles, shape (n,).

    Returns
    -------
    dict of numpy.ndarray
        Keys ``e, t, p, tt, tp, pp`` (e and ∂e/∂θ, ∂e/∂φ, ∂²e/∂θ², ∂²e/∂θ∂φ, ∂²e/∂φ²),
        each of shape (n, 3).
    """
    ct, st = np.cos(theta), np.sin(theta)
    cp, sp = np.cos(phi), np.sin(phi)
    zero = np.zeros_like(ct)
    return {
        "e": np.stack([ct * cp, st * cp, sp], axis=-1),
        "t": np.stack([-st * cp, ct * cp, zero], axis=-1),
        "p": np.stack([-ct * sp, -st * sp, cp], axis=-1),
        "tt": np.stack([-ct * cp, -st * cp, zero], axis=-1),
        "tp": np.stack([st * sp, -ct * sp, zero], axis=-1),
        "pp": np.stack([-ct * cp, -st * cp, -sp], axis=-1),
    }


def segment_vectors(x, seg):
    """Segment vectors p_j = Λ_j e_j and their rates p_j' (nondimensional).

    Parameters
    ----------
    x : array_like
        Angle state, length 4n.
    seg : array_like
        Λ_j, length n.

    Returns
    -------
    tuple of numpy.ndarray
        ``p, p_rate``, shape (n, 3), segment 1 first.
    """
    theta, phi, dth, dph = split_state(x)
    d = direction_and_partials(theta, phi)
    lam = np.asarray(seg, dtype=float)[:, None]
    p = lam * d["e"]
    p_rate = lam * (d["t"] * dth[:, None] + d["p"] * dph[:, None])
    return p, p_rate


def angles_to_cartesian(x, seg):
    """Positions and velocities of masses 1 … n from the angle state.

    r_k = Σ_{j ≥ k} p_j: the main satellite (mass n+1) is the origin and segment j points
    from mass j+1 to mass j.

    Parameters
    ----------
    x : array_like
        Angle state, length 4n.
    seg : array_like
        Λ_j, length n.

    Returns
    -------
    tuple of numpy.ndarray
        ``r, v`` (nondimensional, v = dr/dν), shape (n, 3), mass 1 (tip) first.
    """
    p, p_rate = segment_vectors(x, seg)
    r = np.cumsum(p[::-1], axis=0)[::-1]
    v = np.cumsum(p_rate[::-1], axis=0)[::-1]
    return r, v


def positions_to_segments(r):
    """Segment vectors p_j = r_j − r_{j+1} with r_{n+1} = 0, shape (n, 3)."""
    r = np.asarray(r, dtype=float)
    nxt = np.vstack([r[1:], np.zeros((1, 3))])
    return r - nxt


def angle_to_cartesian_accelerations(x, xdot, seg):
    """Cartesian accelerations implied by an angle state and its derivative.

    p_j'' = Λ_j (e_θ θ'' + e_φ φ'' + e_θθ θ'² + 2 e_θφ θ'φ' + e_φφ φ'²), then
    a_k = Σ_{j ≥ k} p_j''.

    Parameters
    ----------
    x, xdot : array_like
        Angle state and its ν-derivative (length 4n each).
    seg : array_like
        Λ_j.

    Returns
    -------
    numpy.ndarray
        a = r'', shape (n, 3), mass 1 first.
    """
    theta, phi, dth, dph = split_state(x)
    n = theta.size
    xdot = np.asarray(xdot, dtype=float).ravel()
    ddth, ddph = xdot[2 * n : 3 * n], xdot[3 * n :]
    d = direction_and_partials(theta, phi)
    lam = np.asarray(seg, dtype=float)[:, None]
    quad = d["tt"] * (dth**2)[:, None] + 2.0 * d["tp"] * (dth * dph)[:, None] + d["pp"] * (dph**2)[:, None]
    p_dd = lam * (d["t"] * ddth[:, None] + d["p"] * ddph[:, None] + quad)
    return np.cumsum(p_dd[::-1], axis=0)[::-1]


def cartesian_to_angle_accelerations(x, a, seg):
    """θ_j'' and φ_j'' implied by Cartesian accelerations of the masses.

    The segment accelerations p_j'' = a_j − a_{j+1} (a_{n+1} = 0) are decomposed by
    solving, per segment, the 3 × 2 linearised kinematics
    [∂e/∂θ  ∂e/∂φ] [θ''; φ''] = p_j''/Λ_j − (second-order terms) in the least-squares
    sense. The residual is the part of p_j'' that no angle acceleration can produce (the
    component along e_j, fixed by the length constraint); it is returned so that callers
    can check that the Cartesian accelerations respect the rigid links.

    Parameters
    ----------
    x : array_like
        Angle state, length 4n (the configuration and rates the accelerations belong to).
    a : array_like
        Cartesian accelerations r_k'', shape (n, 3), mass 1 first.
    seg : array_like
        Λ_j.

    Returns
    -------
    theta_acc, phi_acc : numpy.ndarray
        θ_j'', φ_j'', shape (n,).
    residual : float
        Largest norm of the unresolved part of p_j''/Λ_j over the segments.
    """
    theta, phi, dth, dph = split_state(x)
    n = theta.size
    a = np.asarray(a, dtype=float).reshape(n, 3)
    p_dd = positions_to_segments(a)
    d = direction_and_partials(theta, phi)
    lam = np.asarray(seg, dtype=float)
    theta_acc, phi_acc = np.empty(n), np.empty(n)
    residual = 0.0
    for j in range(n):
        quad = d["tt"][j] * dth[j] ** 2 + 2.0 * d["tp"][j] * dth[j] * dph[j]
        quad = quad + d["pp"][j] * dph[j] ** 2
        rhs = p_dd[j] / lam[j] - quad
        basis = np.column_stack([d["t"][j], d["p"][j]])
        sol, *_ = np.linalg.lstsq(basis, rhs, rcond=None)
        theta_acc[j], phi_acc[j] = sol
        residual = max(residual, float(np.linalg.norm(basis @ sol - rhs)))
    return theta_acc, phi_acc, residual


# --------------------------------------------------------------------------------------
# Forces
# --------------------------------------------------------------------------------------


def dipole_field(nu, chain):
    """Non-tilted dipole field at the orbit (paper Eq. 10), tesla.

    Parameters
    ----------
    nu : float
        True anomaly, rad.
    chain : Chain
        Supplies μ_m, R, i and ϖ.

    Returns
    -------
    numpy.ndarray
        B = (μ_m/R³)(−2 sin(ϖ+ν) sin i, cos(ϖ+ν) sin i, cos i), shape (3,).
    """
    phase = chain.perigee_rad + nu
    si, ci = math.sin(chain.inclination_rad), math.cos(chain.inclination_rad)
    scale = chain.mu_m / chain.radius_m**3
    return scale * np.array([-2.0 * math.sin(phase) * si, math.cos(phase) * si, ci])


def electrodynamic_forces(r, nu, current, chain):
    """Electrodynamic force on each moving mass, newtons (paper Eqs. 8–10).

    The element of segment j (tangent p_j in metres, current I flowing along p_j, i.e.
    away from the main satellite) feels I p_j × B. Mass k receives half of segment k's and
    half of segment k−1's force (mass 1 only half of segment 1's); the half of segment n
    acting on the main satellite is dropped (that body does not move).

    Parameters
    ----------
    r : array_like
        Nondimensional positions of masses 1 … n, shape (n, 3).
    nu : float
        True anomaly, rad.
    current : float
        Current I, A.
    chain : Chain
        Physical description.

    Returns
    -------
    numpy.ndarray
        F_k, N, shape (n, 3), mass 1 first.
    """
    p_metres = positions_to_segments(r) * chain.length_m
    element = current * np.cross(p_metres, dipole_field(nu, chain))
    forces = 0.5 * element.copy()
    forces[1:] += 0.5 * element[:-1]
    return forces


def hill_free_acceleration(r, v):
    """Hill (gravity-gradient plus inertial) acceleration (2y' + 3x, −2x', −z), (n, 3)."""
    r = np.asarray(r, dtype=float)
    v = np.asarray(v, dtype=float)
    return np.column_stack([2.0 * v[:, 1] + 3.0 * r[:, 0], -2.0 * v[:, 0], -r[:, 2]])


def kkt_system(r, v, nu, current, chain):
    """Assemble the constrained-dynamics (KKT) system of the chain.

    Unknowns z = [a_1 … a_n (3n); μ_1 … μ_n]. Rows: M a + Jᵀ μ = F (momentum balance, in
    units of kg · ω² L, with a nondimensional) and J a = −J̇ v (second derivative of the
    constraints c_j = |r_j − r_{j+1}|² − Λ_j² = 0, r_{n+1} ≡ 0). The constraint force on
    the masses is −Jᵀ μ.

    Parameters
    ----------
    r, v : array_like
        Nondimensional positions and velocities of masses 1 … n, shape (n, 3).
    nu, current : float
        True anomaly (rad) and current (A).
    chain : Chain
        Physical description.

    Returns
    -------
    K : numpy.ndarray
        Matrix, shape (4n, 4n).
    rhs : numpy.ndarray
        Right-hand side, shape (4n,).
    """
    r = np.asarray(r, dtype=float)
    v = np.asarray(v, dtype=float)
    n = r.shape[0]
    m = np.asarray(chain.masses_kg, dtype=float)
    p = positions_to_segments(r)
    p_rate = positions_to_segments(v)

    mass_matrix = np.diag(np.repeat(m, 3))
    jac = np.zeros((n, 3 * n))
    for j in range(n):
        jac[j, 3 * j : 3 * j + 3] = 2.0 * p[j]  # ∂c_j/∂r_j
        if j + 1 < n:
            jac[j, 3 * (j + 1) : 3 * (j + 1) + 3] = -2.0 * p[j]  # ∂c_j/∂r_{j+1}
    jdot_v = 2.0 * np.sum(p_rate**2, axis=1)

    f_ed = electrodynamic_forces(r, nu, current, chain) / (chain.omega**2 * chain.length_m)
    force = m[:, None] * hill_free_acceleration(r, v) + f_ed

    K = np.zeros((4 * n, 4 * n))
    K[: 3 * n, : 3 * n] = mass_matrix
    K[: 3 * n, 3 * n :] = jac.T
    K[3 * n :, : 3 * n] = jac
    rhs = np.concatenate([force.ravel(), -jdot_v])
    return K, rhs


def kkt_accelerations(r, v, nu, current, chain):
    """Accelerations of the masses and the link tensions from the KKT system.

    Sign bookkeeping: the constraint force on mass j from link j is −μ_j ∂c_j/∂r_j =
    −2 μ_j p_j = −2 μ_j Λ_j e_j. A tension T_j pulls mass j towards mass j+1, i.e. along
    −e_j, so T_j = 2 μ_j Λ_j (in kg · ω² L), T_j [N] = 2 μ_j Λ_j ω² L.

    Parameters
    ----------
    r, v : array_like
        Nondimensional positions and velocities of masses 1 … n, shape (n, 3).
    nu, current : float
        True anomaly (rad) and current (A).
    chain : Chain
        Physical description.

    Returns
    -------
    a : numpy.ndarray
        r_k'' (nondimensional), shape (n, 3), mass 1 first.
    tensions : numpy.ndarray
        T_j, N, segment 1 first.
    """
    K, rhs = kkt_system(r, v, nu, current, chain)
    n = np.asarray(r).shape[0]
    z = np.linalg.solve(K, rhs)
    a = z[: 3 * n].reshape(n, 3)
    mult = z[3 * n :]
    tensions = 2.0 * mult * np.asarray(chain.seg, dtype=float) * chain.omega**2 * chain.length_m
    return a, tensions


def rhs(x, nu, current, chain):
    """Angle-state derivative dx/dν from the Cartesian formulation.

    Parameters
    ----------
    x : array_like
        Angle state, length 4n.
    nu, current : float
        True anomaly (rad) and current (A).
    chain : Chain
        Physical description.

    Returns
    -------
    xdot : numpy.ndarray
        [θ', φ', θ'', φ''], length 4n.
    tensions : numpy.ndarray
        Link tensions, N, segment 1 first.
    residual : float
        Unresolved part of the segment accelerations (round-off if the constraints hold).
    """
    _, _, dth, dph = split_state(x)
    r, v = angles_to_cartesian(x, chain.seg)
    a, tensions = kkt_accelerations(r, v, nu, current, chain)
    ddth, ddph, residual = cartesian_to_angle_accelerations(x, a, chain.seg)
    return np.concatenate([dth, dph, ddth, ddph]), tensions, residual


# --------------------------------------------------------------------------------------
# Integrals and power
# --------------------------------------------------------------------------------------


def jacobi(r, v, masses):
    """Jacobi integral of Hill's equations, Σ m_k [½|v_k|² − 3/2 x_k² + ½ z_k²].

    Parameters
    ----------
    r, v : array_like
        Nondimensional positions and velocities, shape (n, 3).
    masses : array_like
        m_k, kg.

    Returns
    -------
    float
        J in kg (times ω² L² for joules).
    """
    r = np.asarray(r, dtype=float)
    v = np.asarray(v, dtype=float)
    m = np.asarray(masses, dtype=float)
    per_unit = 0.5 * np.sum(v**2, axis=1) - 1.5 * r[:, 0] ** 2 + 0.5 * r[:, 2] ** 2
    return float(np.sum(m * per_unit))


def jacobi_rate(r, v, a, masses):
    """dJ/dν along a motion with accelerations ``a`` (chain rule, no differencing).

    Parameters
    ----------
    r, v, a : array_like
        Nondimensional positions, velocities and accelerations, shape (n, 3).
    masses : array_like
        m_k, kg.

    Returns
    -------
    float
        Σ m_k [v_k · a_k − 3 x_k x_k' + z_k z_k'].
    """
    r, v, a = (np.asarray(w, dtype=float) for w in (r, v, a))
    m = np.asarray(masses, dtype=float)
    per_unit = np.sum(v * a, axis=1) - 3.0 * r[:, 0] * v[:, 0] + r[:, 2] * v[:, 2]
    return float(np.sum(m * per_unit))


def electrodynamic_power(r, v, nu, current, chain):
    """Power of the electrodynamic forces, nondimensionalised like dJ/dν.

    With v = dr/dν nondimensional, the dimensional power is P = Σ F_k · v_k ω L (W) and
    d(J ω² L²)/dt = P, hence dJ/dν = P / (ω³ L²) = Σ F_k · v_k / (ω² L).

    Parameters
    ----------
    r, v : array_like
        Nondimensional positions and velocities, shape (n, 3).
    nu, current : float
        True anomaly (rad) and current (A).
    chain : Chain
        Physical description.

    Returns
    -------
    power_nondim : float
        Σ F_k · v_k / (ω² L), kg per unit ν (comparable to :func:`jacobi_rate`).
    power_W : float
        Dimensional power, W.
    """
    forces = electrodynamic_forces(r, nu, current, chain)
    dot = float(np.sum(forces * np.asarray(v, dtype=float)))
    return dot / (chain.omega**2 * chain.length_m), dot * chain.omega * chain.length_m
