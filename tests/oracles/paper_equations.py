"""Literal NumPy transcription of the paper's model equations.

Source: P. Williams, "Electrodynamic Tethers Under Forced-Current Variations Part 2"
(OCR text ``seeds/000_c03ca8855514a76f.txt``), section "Mathematical Models".

Every function here is typed term by term from the printed equations, with the symbols of
the paper, so that a test comparing the package against this module checks the paper and
not a re-derivation:

* :func:`dumbbell_accelerations` — Eqs. (1)–(2);
* :func:`dumbbell_tension` — Eq. (3);
* :func:`epsilon_bar` — the definition of ε̄ above Eq. (1);
* :func:`flexible_accelerations` — Eqs. (4)–(6) at fixed length (Λ'' = Λ' = 0), with the
  boundary conditions (7), the tensions u_j from a dense solve of Eq. (6) = 0, and the
  electrodynamic forces of Eqs. (8)–(10);
* :func:`energy_rate` — Eq. (12);
* :func:`dumbbell_measurement` — Eq. (17), with its OCR errors fixed (and
  :func:`dumbbell_measurement_as_printed`, the unfixed text, for contrast);
* :func:`cartesian_tip` — Eqs. (40)–(41).

OCR findings (checked against the independent Cartesian oracle in
``tests/oracles/cartesian_chain.py`` by ``tests/test_models_flexible.py``):

* Eqs. (4), (5) and (6) as printed in the OCR text are correct: the literal transcription
  agrees with the Cartesian rigid-link formulation to round-off (relative ~1e-14) for
  n = 1 … 8, including the mass ratios m_{j−1}/m_j on u_{j−1}, the absence of a mass ratio
  on u_{j+1}, the −(1 + m_j/m_{j+1}) u_j of Eq. (6), and every sign of the force terms.
  No sign needed to be changed. (The DESIGN notes warned that OCR *may* have damaged a
  sign; for these equations it did not.) The symbol u_j is the tension divided by
  m_j ω² L, i.e. T_j = u_j m_j ω² L, as Eq. (18) uses it.
* Eq. (17): the first two lines print φ² where φ'² is meant (the bracket must equal that of
  Eq. (3), the tension magnitude), and the third line repeats the x bias b_Tx (and noise
  w_Tx) where b_Tz (w_Tz) is meant. :func:`dumbbell_measurement` uses φ'² in all three
  lines and b_Tz for T_z.
* Eqs. (1)–(3), (8)–(10), (12) and (40)–(41) are transcribed as printed; the "ν̇²" in
  Eqs. (3) and (17) is ω² for a circular orbit. Where the field phase matters, the caller
  passes ϖ + ν for ν (the paper's results use ϖ = 0).
"""

from __future__ import annotations

import math

import numpy as np

# --------------------------------------------------------------------------------------
# Dumbbell
# --------------------------------------------------------------------------------------


def epsilon_bar(current, mu_m, mu, m_s, m_t, f_e=0.5):
    """Dimensionless current ε̄ = f_e I μ_m / (μ (m_s + m_t/3)) as printed above Eq. (1).

    Parameters
    ----------
    current : float
        I, A.
    mu_m, mu : float
        Dipole strength (T m^3) and gravitational parameter (m^3/s^2).
    m_s, m_t : float
        Subsatellite and tether masses, kg.
    f_e : float
        Current-distribution factor (1/2 for a uniform current).

    Returns
    -------
    float
        ε̄.
    """
    return f_e * current * mu_m / (mu * (m_s + m_t / 3.0))


def dumbbell_accelerations(theta, phi, dtheta, dphi, nu, eps, inc):
    """θ'' and φ'' of the rigid dumbbell, Eqs. (1) and (2) as printed.

    Parameters
    ----------
    theta, phi, dtheta, dphi : float
        θ, φ (rad) and θ', φ' (rad per unit ν).
    nu : float
        Field phase (the true anomaly ν; pass ϖ + ν for a non-zero perigee).
    eps : float
        ε̄.
    inc : float
        Inclination i, rad.

    Returns
    -------
    tuple of float
        (θ'', φ'').
    """
    sin, cos, tan = math.sin, math.cos, math.tan
    # Eq. (1)
    theta_dd = (
        2 * (dtheta + 1) * dphi * tan(phi)
        - 3 * sin(theta) * cos(theta)
        - eps * (sin(inc) * tan(phi) * (2 * sin(nu) * cos(theta) - cos(nu) * sin(theta)) + cos(inc))
    )
    # Eq. (2)
    phi_dd = -sin(phi) * cos(phi) * ((dtheta + 1) ** 2 + 3 * cos(theta) ** 2) + eps * (
        2 * sin(nu) * sin(theta) + cos(nu) * cos(theta)
    ) * sin(inc)
    return theta_dd, phi_dd


def dumbbell_tension(theta, phi, dtheta, dphi, m_s, m_t, omega, length):
    """Tether tension of the dumbbell, Eq. (3).

    Parameters
    ----------
    theta, phi, dtheta, dphi : float
        Libration state.
    m_s, m_t : float
        Subsatellite and tether masses, kg.
    omega : float
        Orbital rate (the printed ν̇), rad/s.
    length : float
        Tether length l, m.

    Returns
    -------
    float
        T, N.
    """
    cos = math.cos
    bracket = dphi**2 + (dtheta + 1) ** 2 * cos(phi) ** 2 + (3 * cos(theta) ** 2 * cos(phi) ** 2 - 1)
    return (m_s + m_t / 2) * omega**2 * length * bracket


def dumbbell_measurement(theta, phi, dtheta, dphi, m_s, m_t, omega, length, bias=(0, 0, 0)):
    """Tension-vector measurement of the dumbbell, Eq. (17) with the OCR errors fixed.

    Fixes (see the module docstring): φ'² instead of the printed φ² in the first two lines;
    T_z carries its own bias b_Tz (the print repeats b_Tx). Noise is omitted.

    Parameters
    ----------
    theta, phi, dtheta, dphi : float
        Libration state.
    m_s, m_t : float
        Subsatellite and tether masses, kg.
    omega : float
        Orbital rate, rad/s.
    length : float
        Tether length l, m.
    bias : sequence of float
        (b_Tx, b_Ty, b_Tz), N.

    Returns
    -------
    numpy.ndarray
        (T_x, T_y, T_z), N.
    """
    sin, cos = math.sin, math.cos
    mass = m_s + m_t / 2
    bracket = (
        dphi**2  # printed "φ²" in lines 1–2: OCR error, φ'² as in line 3 and Eq. (3)
        + (dtheta + 1) ** 2 * cos(phi) ** 2
        + (3 * cos(theta) ** 2 * cos(phi) ** 2 - 1)
    )
    b_tx, b_ty, b_tz = bias
    t_x = mass * omega**2 * length * bracket * cos(theta) * cos(phi) + b_tx
    t_y = mass * omega**2 * length * bracket * sin(theta) * cos(phi) + b_ty
    t_z = mass * omega**2 * length * bracket * sin(phi) + b_tz  # printed b_Tx: OCR error
    return np.array([t_x, t_y, t_z])


def dumbbell_measurement_as_printed(theta, phi, dtheta, dphi, m_s, m_t, omega, length, bias=(0, 0, 0)):
    """Eq. (17) exactly as the OCR text prints it (φ² in lines 1–2, b_Tx in line 3).

    Kept only to show that the OCR fixes of :func:`dumbbell_measurement` change the
    result; it is not a physical model.

    Parameters
    ----------
    theta, phi, dtheta, dphi : float
        Libration state.
    m_s, m_t : float
        Subsatellite and tether masses, kg.
    omega : float
        Orbital rate, rad/s.
    length : float
        Tether length l, m.
    bias : sequence of float
        (b_Tx, b_Ty, b_Tz), N.

    Returns
    -------
    numpy.ndarray
        (T_x, T_y, T_z), N.
    """
    sin, cos = math.sin, math.cos
    mass = m_s + m_t / 2
    printed = phi**2 + (dtheta + 1) ** 2 * cos(phi) ** 2 + (3 * cos(theta) ** 2 * cos(phi) ** 2 - 1)
    line3 = dphi**2 + (dtheta + 1) ** 2 * cos(phi) ** 2 + (3 * cos(theta) ** 2 * cos(phi) ** 2 - 1)
    b_tx, b_ty, _ = bias
    return np.array(
        [
            mass * omega**2 * length * printed * cos(theta) * cos(phi) + b_tx,
            mass * omega**2 * length * printed * sin(theta) * cos(phi) + b_ty,
            mass * omega**2 * length * line3 * sin(phi) + b_tx,
        ]
    )


def energy_rate(theta, phi, dtheta, dphi, nu, inc):
    """Energy-rate function of Eq. (12) (written there for the reference state).

    Parameters
    ----------
    theta, phi, dtheta, dphi : float
        Angles and rates of the direction.
    nu : float
        Field phase (ν; pass ϖ + ν for a non-zero perigee).
    inc : float
        Inclination, rad.

    Returns
    -------
    float
        E.
    """
    sin, cos, tan = math.sin, math.cos, math.tan
    return (
        dphi * (2 * sin(nu) * sin(theta) + cos(nu) * cos(theta)) * sin(inc)
        - (sin(inc) * tan(phi) * (2 * sin(nu) * cos(theta) - cos(nu) * sin(theta)) + cos(inc))
        * dtheta
        * cos(phi) ** 2
    )


def cartesian_tip(theta, phi, dtheta, dphi, length):
    """Tip position and ν-rate of a fixed-length rod, Eqs. (40)–(41).

    Parameters
    ----------
    theta, phi, dtheta, dphi : float
        Libration state.
    length : float
        l (any unit; the result has the same unit).

    Returns
    -------
    tuple of numpy.ndarray
        (x, y, z) and (x', y', z').
    """
    sin, cos = math.sin, math.cos
    pos = np.array([length * cos(theta) * cos(phi), length * sin(theta) * cos(phi), length * sin(phi)])
    rate = np.array(
        [
            -length * dtheta * sin(theta) * cos(phi) - length * dphi * cos(theta) * sin(phi),
            length * dtheta * cos(theta) * cos(phi) - length * dphi * sin(theta) * sin(phi),
            length * dphi * cos(phi),
        ]
    )
    return pos, rate


# --------------------------------------------------------------------------------------
# Flexible tether, Eqs. (4)–(10)
# --------------------------------------------------------------------------------------


def electrodynamic_forces(theta, phi, lengths, nu, current, field_scale, inc):
    """Electrodynamic forces on masses 1 … n, Eqs. (8)–(10), newtons.

    Parameters
    ----------
    theta, phi : numpy.ndarray
        Segment angles, shape (n,).
    lengths : numpy.ndarray
        l_j, m.
    nu : float
        Field phase (ϖ + ν).
    current : float
        I, A.
    field_scale : float
        μ_m / R³, T.
    inc : float
        Inclination, rad.

    Returns
    -------
    numpy.ndarray
        F_j, shape (n, 3).
    """
    n = len(theta)
    # Eq. (9)
    p = [
        np.array(
            [
                lengths[i] * math.cos(theta[i]) * math.cos(phi[i]),
                lengths[i] * math.sin(theta[i]) * math.cos(phi[i]),
                lengths[i] * math.sin(phi[i]),
            ]
        )
        for i in range(n)
    ]
    # Eq. (10)
    B = np.array(
        [
            -2 * field_scale * math.sin(nu) * math.sin(inc),
            field_scale * math.cos(nu) * math.sin(inc),
            field_scale * math.cos(inc),
        ]
    )
    # Eq. (8), j = 1 … n (0-based here)
    F = np.zeros((n, 3))
    for j in range(n):
        if j == 0:
            F[j] = 0.5 * current * np.cross(p[j], B)
        else:
            F[j] = 0.5 * (current * np.cross(p[j - 1], B) + current * np.cross(p[j], B))
    return F


class _Padded:
    """Arrays indexed 0 … n+1 as in the paper, with the boundary values of Eq. (7)."""

    def __init__(self, theta, phi, dtheta, dphi, lam, masses, forces):
        n = len(theta)
        pad = np.zeros(1)
        self.n = n
        self.th = np.concatenate([pad, theta, pad])
        self.ph = np.concatenate([pad, phi, pad])
        self.dth = np.concatenate([pad, dtheta, pad])
        self.dph = np.concatenate([pad, dphi, pad])
        self.lam = np.concatenate([np.ones(1), lam, np.ones(1)])
        # Eq. (7): m_0 = 0, m_{n+1} = ∞ (a finite number divided by ∞ is 0 in IEEE).
        self.m = np.concatenate([[0.0], masses, [np.inf]])
        self.F = np.vstack([np.zeros((1, 3)), forces, np.zeros((1, 3))])


def _eq6(P, u, j, lam_rate, omega, L):
    """Λ_j'' of Eq. (6) for given tensions u (padded, u_0 = u_{n+1} = 0)."""
    th, ph, dth, dph, lam, m, F = P.th, P.ph, P.dth, P.dph, P.lam, P.m, P.F
    sin, cos = math.sin, math.cos
    Fx, Fy, Fz = F[:, 0], F[:, 1], F[:, 2]
    w2L = omega**2 * L
    del lam_rate  # Λ' does not appear in Eq. (6)
    val = lam[j] * (
        (dth[j] + 1) ** 2 * cos(ph[j]) ** 2 + dph[j] ** 2 - (1 - 3 * cos(th[j]) ** 2 * cos(ph[j]) ** 2)
    )
    val += (
        -u[j]
        - m[j] / m[j + 1] * u[j]
        + Fz[j] * sin(ph[j]) / (m[j] * w2L)
        - Fz[j + 1] * sin(ph[j]) / (m[j + 1] * w2L)
        + Fy[j] * sin(th[j]) * cos(ph[j]) / (m[j] * w2L)
        - Fy[j + 1] * sin(th[j]) * cos(ph[j]) / (m[j + 1] * w2L)
        + Fx[j] * cos(th[j]) * cos(ph[j]) / (m[j] * w2L)
        - Fx[j + 1] * cos(th[j]) * cos(ph[j]) / (m[j + 1] * w2L)
    )
    val += (
        m[j - 1]
        / m[j]
        * u[j - 1]
        * (
            cos(th[j]) * cos(ph[j]) * cos(th[j - 1]) * cos(ph[j - 1])
            + sin(ph[j]) * sin(ph[j - 1])
            + sin(th[j]) * cos(ph[j]) * sin(th[j - 1]) * cos(ph[j - 1])
        )
    )
    val += u[j + 1] * (
        cos(th[j]) * cos(ph[j]) * cos(th[j + 1]) * cos(ph[j + 1])
        + sin(ph[j]) * sin(ph[j + 1])
        + sin(th[j]) * cos(ph[j]) * sin(th[j + 1]) * cos(ph[j + 1])
    )
    return val


def _eq4(P, u, j, lam_rate, omega, L):
    """θ_j'' of Eq. (4)."""
    th, ph, dth, dph, lam, m, F = P.th, P.ph, P.dth, P.dph, P.lam, P.m, P.F
    sin, cos, tan = math.sin, math.cos, math.tan
    Fx, Fy = F[:, 0], F[:, 1]
    w2L = omega**2 * L
    den = lam[j] * cos(ph[j])
    val = 2 * (dth[j] + 1) * (dph[j] * tan(ph[j]) - lam_rate[j] / lam[j])
    val -= 3 * sin(th[j]) * cos(th[j])
    val -= m[j - 1] / m[j] * u[j - 1] * sin(th[j]) * cos(th[j - 1]) * cos(ph[j - 1]) / den
    val += m[j - 1] / m[j] * u[j - 1] * cos(th[j]) * sin(th[j - 1]) * cos(ph[j - 1]) / den
    val += u[j + 1] * cos(th[j]) * sin(th[j + 1]) * cos(ph[j + 1]) / den
    val -= u[j + 1] * sin(th[j]) * cos(th[j + 1]) * cos(ph[j + 1]) / den
    val += Fy[j] * cos(th[j]) / (m[j] * w2L * den)
    val -= Fx[j] * sin(th[j]) / (m[j] * w2L * den)
    val += Fx[j + 1] * sin(th[j]) / (m[j + 1] * w2L * den)
    val -= Fy[j + 1] * cos(th[j]) / (m[j + 1] * w2L * den)
    return val


def _eq5(P, u, j, lam_rate, omega, L):
    """φ_j'' of Eq. (5)."""
    th, ph, dth, dph, lam, m, F = P.th, P.ph, P.dth, P.dph, P.lam, P.m, P.F
    sin, cos = math.sin, math.cos
    Fx, Fy, Fz = F[:, 0], F[:, 1], F[:, 2]
    w2L = omega**2 * L
    val = -2 * lam_rate[j] / lam[j] * dph[j]
    val -= ((dth[j] + 1) ** 2 + 3 * cos(th[j]) ** 2) * sin(ph[j]) * cos(ph[j])
    val += (
        m[j - 1]
        / m[j]
        * u[j - 1]
        / lam[j]
        * (
            cos(ph[j]) * sin(ph[j - 1])
            - cos(th[j]) * sin(ph[j]) * cos(th[j - 1]) * cos(ph[j - 1])
            - sin(th[j]) * sin(ph[j]) * sin(th[j - 1]) * cos(ph[j - 1])
        )
    )
    val += (
        u[j + 1]
        / lam[j]
        * (
            cos(ph[j]) * sin(ph[j + 1])
            - cos(th[j]) * sin(ph[j]) * cos(th[j + 1]) * cos(ph[j + 1])
            - sin(th[j]) * sin(ph[j]) * sin(th[j + 1]) * cos(ph[j + 1])
        )
    )
    val += Fz[j] * cos(ph[j]) / (m[j] * w2L * lam[j])
    val -= Fz[j + 1] * cos(ph[j]) / (m[j + 1] * w2L * lam[j])
    val += Fy[j + 1] * sin(th[j]) * sin(ph[j]) / (m[j + 1] * w2L * lam[j])
    val -= Fy[j] * sin(th[j]) * sin(ph[j]) / (m[j] * w2L * lam[j])
    val -= Fx[j] * cos(th[j]) * sin(ph[j]) / (m[j] * w2L * lam[j])
    val += Fx[j + 1] * cos(th[j]) * sin(ph[j]) / (m[j + 1] * w2L * lam[j])
    return val


def flexible_accelerations(x, nu, current, masses, lam, length, omega, field_scale, inc):
    """θ_j'', φ_j'' and tensions of the flexible tether at fixed length, Eqs. (4)–(10).

    Eq. (6) with Λ_j'' = Λ_j' = 0 (j = 1 … n) is affine in u = (u_1 … u_n). Its matrix and
    constant are read off the literal Eq. (6) by evaluating it at u = 0 and at the unit
    vectors (exact for an affine function up to round-off), and the system is solved with
    :func:`numpy.linalg.solve`. The u_j are then substituted into Eqs. (4)–(5).

    Parameters
    ----------
    x : array_like
        [θ_1…θ_n, φ_1…φ_n, θ_1'…θ_n', φ_1'…φ_n'].
    nu : float
        Field phase (ϖ + ν), rad.
    current : float
        I, A.
    masses : array_like
        m_1 … m_n, kg (mass 1 at the subsatellite end).
    lam : array_like
        Λ_j = l_j / L.
    length : float
        L, m.
    omega : float
        Orbital rate, rad/s.
    field_scale : float
        μ_m / R³, T.
    inc : float
        Inclination, rad.

    Returns
    -------
    theta_dd, phi_dd : numpy.ndarray
        θ_j'', φ_j''.
    u : numpy.ndarray
        Nondimensional tensions u_j.
    tensions : numpy.ndarray
        T_j = u_j m_j ω² L, N.
    """
    x = np.asarray(x, dtype=float).ravel()
    n = x.size // 4
    theta, phi = x[:n], x[n : 2 * n]
    dtheta, dphi = x[2 * n : 3 * n], x[3 * n :]
    masses = np.asarray(masses, dtype=float)
    lam = np.asarray(lam, dtype=float)
    forces = electrodynamic_forces(theta, phi, lam * length, nu, current, field_scale, inc)
    P = _Padded(theta, phi, dtheta, dphi, lam, masses, forces)
    lam_rate = np.zeros(n + 2)  # fixed-length tether: Λ' = 0

    def eq6_all(u_inner):
        u = np.concatenate([[0.0], u_inner, [0.0]])  # Eq. (7): u_0 = u_{n+1} = 0
        return np.array([_eq6(P, u, j, lam_rate, omega, length) for j in range(1, n + 1)])

    const = eq6_all(np.zeros(n))
    A = np.column_stack([eq6_all(np.eye(n)[k]) - const for k in range(n)])
    u_inner = np.linalg.solve(A, -const)  # Λ'' = 0
    u = np.concatenate([[0.0], u_inner, [0.0]])

    theta_dd = np.array([_eq4(P, u, j, lam_rate, omega, length) for j in range(1, n + 1)])
    phi_dd = np.array([_eq5(P, u, j, lam_rate, omega, length) for j in range(1, n + 1)])
    tensions = u_inner * masses * omega**2 * length
    return theta_dd, phi_dd, u_inner, tensions
