"""Physics tests of the rigid dumbbell model (paper Eqs. 1–3, 17, 40–41).

References: the small-amplitude libration frequencies √3 (in plane) and 2 (out of plane)
in units of ω, the Jacobi integral, the literal paper equations in
``tests/oracles/paper_equations.py`` and the Cartesian chain oracle with n = 1.
"""

from __future__ import annotations

import functools
import math

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.interpolate import CubicHermiteSpline

from tests.oracles import cartesian_chain as cc
from tests.oracles import paper_equations as pe
from tetherocp.models import TetherParameters, build_model, propagate

CONFIGS = {
    "paper": dict(
        length_m=10_000.0,
        subsatellite_mass_kg=200.0,
        tether_mass_kg=10.0,
        radius_m=6.87e6,
        inclination_deg=45.0,
        perigee_deg=0.0,
    ),
    "tilted": dict(
        length_m=20_000.0,
        subsatellite_mass_kg=50.0,
        tether_mass_kg=10.0,
        radius_m=7.0e6,
        inclination_deg=25.0,
        perigee_deg=30.0,
    ),
}


@functools.cache
def _params(config: str) -> TetherParameters:
    return TetherParameters(segments=1, **CONFIGS[config])


@functools.cache
def _model(config: str = "paper"):
    return build_model(_params(config), "dumbbell")


def _np(dm) -> np.ndarray:
    return np.array(dm, dtype=float).squeeze()


_angle = st.floats(-1.2, 1.2, allow_nan=False)
_rate = st.floats(-1.0, 1.0, allow_nan=False)
_states = dict(theta=_angle, phi=_angle, dtheta=_rate, dphi=_rate)


# --------------------------------------------------------------------------------------
# Small-amplitude frequencies
# --------------------------------------------------------------------------------------


def test_linearised_frequencies():
    """Eigenvalues of ∂rhs/∂x at the zero state, ε̄ = 0, are ±i√3 and ±2i.

    The Jacobian is exact (CasADi AD); the eigenvalues of a 4 × 4 matrix with O(1)
    entries are accurate to ~1e-15: tolerance 1e-12.
    """
    model = _model()
    x = ca.SX.sym("x", 4)
    jac = ca.Function("A", [x], [ca.jacobian(model.rhs(x, 0.0, 0.0), x)])
    a = np.array(jac(np.zeros(4)))
    eig = np.linalg.eigvals(a)
    assert np.max(np.abs(eig.real)) < 1e-12
    np.testing.assert_allclose(np.sort(eig.imag), [-2.0, -math.sqrt(3.0), math.sqrt(3.0), 2.0], atol=1e-12)
    # The in-plane and out-of-plane blocks decouple at the equilibrium.
    assert abs(a[2, 1]) < 1e-15 and abs(a[3, 0]) < 1e-15


def _zero_crossing_frequency(nu, angle, rate):
    """Angular frequency from the zero crossings of a sampled oscillation.

    Crossings are the roots of the cubic Hermite interpolant of (angle, rate) — error
    O(h⁴) per root for grid step h — and the half period is the least-squares slope of
    crossing time against crossing index.
    """
    roots = CubicHermiteSpline(nu, angle, rate).roots(extrapolate=False)
    roots = np.unique(np.round(roots, 12))
    k = np.arange(roots.size)
    half_period = np.polyfit(k, roots, 1)[0]
    return math.pi / half_period, roots.size


@pytest.mark.parametrize(
    ("index", "expected"), [(0, math.sqrt(3.0)), (1, 2.0)], ids=["in_plane", "out_of_plane"]
)
def test_simulated_small_amplitude_frequencies(index, expected):
    """A 1e-4 rad offset librates at √3 (θ) or 2 (φ), measured over ~8 periods.

    Error budget: the amplitude-dependent frequency shift is O(A²) ≈ 1e-8 relative;
    CVODES with rtol = 1e-12 and atol = 1e-16 (atol scaled to the 1e-4 amplitude) gives
    phase errors ≲ 1e-10; the Hermite root error with 400 samples per orbit is
    ~(h ω)⁴ ≈ 1e-7 rad per crossing but averages out in the least-squares slope. We assert
    1e-7 relative (observed 2.5e-9 in plane, 1.7e-9 out of
    plane), far below the 15 % gap between √3 and 2.
    """
    model = _model()
    x0 = np.zeros(4)
    x0[index] = 1e-4
    periods = 8
    span = periods * 2 * math.pi / expected
    nu = np.linspace(0.0, span, int(400 * span / (2 * math.pi)) + 1)
    states = propagate(model.rhs, x0, nu, control=0.0, rtol=1e-12, atol=1e-16)
    # Coupling into the other angle: none for a planar libration (φ ≡ 0 is invariant);
    # an out-of-plane libration drives θ at second order through 2(θ'+1)φ' tan φ, i.e.
    # O(A²) = 1e-8: bound 10 A².
    other = 1 - index
    assert np.max(np.abs(states[:, other])) < (1e-15 if index == 0 else 10 * x0[index] ** 2)
    freq, crossings = _zero_crossing_frequency(nu, states[:, index], states[:, index + 2])
    assert crossings >= 2 * periods - 1
    assert abs(freq - expected) < 1e-7 * expected, freq


# --------------------------------------------------------------------------------------
# Jacobi integral
# --------------------------------------------------------------------------------------


def _jacobi_drift(model, x0, eps, orbits):
    grid = np.linspace(0.0, 2 * math.pi * orbits, 50 * orbits + 1)
    states = propagate(model.rhs, x0, grid, control=eps, rtol=1e-12, atol=1e-12)
    values = np.array([float(model.jacobi(x)) for x in states])
    return float(np.max(np.abs(values - values[0])) / abs(values[0]))


#: 10 orbits at rtol = atol = 1e-12 take ~4e3 steps; random-walk accumulation of the
#: local error gives ~1e-12 × 65 ≈ 7e-11, linear growth at worst ~4e-9 (the 1e-9 bound
#: sits between); J is O(m) so relative and absolute agree. Observed: 3e-11. ε̄ = 1.5
#: changes J by a factor of order 10 within one orbit.
DUMBBELL_JACOBI_DRIFT = 1e-9


def test_jacobi_conserved_at_zero_current():
    """J is constant to 1e-9 relative over 10 orbits of a large libration at ε̄ = 0."""
    x0 = np.array([0.6, 0.4, 0.2, -0.1])
    drift = _jacobi_drift(_model(), x0, 0.0, orbits=10)
    assert drift < DUMBBELL_JACOBI_DRIFT, drift


def test_jacobi_not_conserved_with_current():
    """Sanity: the same measure fails clearly at the paper's ε̄ = 1.5."""
    x0 = np.array([0.6, 0.4, 0.2, -0.1])
    drift = _jacobi_drift(_model(), x0, 1.5, orbits=1)
    assert drift > 1e3 * DUMBBELL_JACOBI_DRIFT, drift


@settings(max_examples=50, deadline=None)
@given(**_states)
def test_jacobi_value(theta, phi, dtheta, dphi):
    """model.jacobi is (m_s + m_t/2)[½|e'|² − 3/2 x² + ½ z²] with e from Eqs. (40)–(41).

    The dumbbell's Jacobi uses the Eq. (3) mass (a constant factor, irrelevant to the
    conservation test). Closed form: 1e-12 relative.
    """
    model, p = _model(), _params("paper")
    pos, rate = pe.cartesian_tip(theta, phi, dtheta, dphi, 1.0)
    mass = p.subsatellite_mass_kg + p.tether_mass_kg / 2
    ref = cc.jacobi(pos[None, :], rate[None, :], [mass])
    got = float(model.jacobi(np.array([theta, phi, dtheta, dphi])))
    assert abs(got - ref) < 1e-12 * (1 + abs(ref))


# --------------------------------------------------------------------------------------
# Equations of motion, tension and measurement against the literal paper equations
# --------------------------------------------------------------------------------------


@settings(max_examples=100, deadline=None)
@given(**_states, nu=st.floats(0.0, 2 * math.pi), eps=st.floats(-3.0, 3.0))
def test_rhs_is_eqs_1_2(theta, phi, dtheta, dphi, nu, eps):
    """rhs equals Eqs. (1)–(2) as printed, with field phase ϖ + ν.

    tan φ ≤ tan 1.2 ≈ 2.6 and all terms O(10): 1e-12 relative to 1 + |x'|.
    """
    for config in CONFIGS:
        model, p = _model(config), _params(config)
        x = np.array([theta, phi, dtheta, dphi])
        ref = pe.dumbbell_accelerations(theta, phi, dtheta, dphi, p.perigee_rad + nu, eps, p.inclination_rad)
        xd = _np(model.rhs(x, nu, eps))
        np.testing.assert_allclose(xd[:2], [dtheta, dphi], rtol=0, atol=0)
        assert np.max(np.abs(xd[2:] - ref)) < 1e-12 * (1 + np.max(np.abs(ref)))


@settings(max_examples=100, deadline=None)
@given(**_states, nu=st.floats(0.0, 2 * math.pi), eps=st.floats(-3.0, 3.0))
def test_tension_eq3_and_measurement_eq17(theta, phi, dtheta, dphi, nu, eps):
    """model.tensions is Eq. (3); model.measure is Eq. (17) with its OCR fixes, no bias.

    The tension depends on the state only (not on ν or ε̄). Closed form: 1e-12 relative
    to the scale (m_s + m_t/2) ω² L of the tension.
    """
    for config in CONFIGS:
        model, p = _model(config), _params(config)
        x = np.array([theta, phi, dtheta, dphi])
        args = (p.subsatellite_mass_kg, p.tether_mass_kg, p.omega_rad_s, p.length_m)
        scale = (p.subsatellite_mass_kg + p.tether_mass_kg / 2) * p.omega_rad_s**2 * p.length_m
        t_ref = pe.dumbbell_tension(theta, phi, dtheta, dphi, *args)
        assert abs(float(model.tensions(x, nu, eps)) - t_ref) < 1e-12 * scale
        y_ref = pe.dumbbell_measurement(theta, phi, dtheta, dphi, *args)
        assert np.max(np.abs(_np(model.measure(x, nu, eps)) - y_ref)) < 1e-12 * scale


def test_measurement_eq17_ocr_fix_matters():
    """The printed φ² (instead of φ'²) would give a different reading: the fix is tested.

    At θ = 0, φ = 0.3, θ' = 0, φ' = 0.5 the brackets differ by φ'² − φ² = 0.16, i.e. 16 %
    of the (m_s + m_t/2) ω² L scale — far above the 1e-12 tolerance above.
    """
    p = _params("paper")
    theta, phi, dtheta, dphi = 0.0, 0.3, 0.0, 0.5
    args = (p.subsatellite_mass_kg, p.tether_mass_kg, p.omega_rad_s, p.length_m)
    y_fixed = pe.dumbbell_measurement(theta, phi, dtheta, dphi, *args)
    y_printed = pe.dumbbell_measurement_as_printed(theta, phi, dtheta, dphi, *args)
    y_model = _np(_model().measure(np.array([theta, phi, dtheta, dphi]), 0.0, 0.0))
    scale = (p.subsatellite_mass_kg + p.tether_mass_kg / 2) * p.omega_rad_s**2 * p.length_m
    assert np.max(np.abs(y_model - y_fixed)) < 1e-12 * scale
    assert np.max(np.abs(y_model - y_printed)) > 1e-2 * scale
    # T_z's own bias: a z bias moves only the z reading (the print would move it by b_Tx).
    bias = (0.5, 0.0, 1.0)
    y_bias = pe.dumbbell_measurement(theta, phi, dtheta, dphi, *args, bias=bias)
    np.testing.assert_allclose(y_bias - y_fixed, bias, atol=1e-12)
    y_bias_printed = pe.dumbbell_measurement_as_printed(theta, phi, dtheta, dphi, *args, bias=bias)
    assert y_bias_printed[2] - y_printed[2] == pytest.approx(0.5)


# --------------------------------------------------------------------------------------
# Geometry
# --------------------------------------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(**_states)
def test_tip_positions_midpoint_geometry(theta, phi, dtheta, dphi):
    """tip = Eqs. (40)–(41) times L; positions = [tip, origin]; midpoint = tip/2.

    Also equal to the Cartesian chain oracle with one segment. Closed form: 1e-12 × L.
    """
    for config in CONFIGS:
        model, p = _model(config), _params(config)
        length = p.length_m
        x = np.array([theta, phi, dtheta, dphi])
        pos_ref, rate_ref = pe.cartesian_tip(theta, phi, dtheta, dphi, length)
        tip, tip_rate = (_np(w) for w in model.tip(x))
        tol = 1e-12 * length
        assert np.max(np.abs(tip - pos_ref)) < tol
        assert np.max(np.abs(tip_rate - rate_ref)) < tol
        r_cc, v_cc = cc.angles_to_cartesian(x, [1.0])
        assert np.max(np.abs(tip - r_cc[0] * length)) < tol
        assert np.max(np.abs(tip_rate - v_cc[0] * length)) < tol
        positions = _np(model.positions(x)).reshape(3, 2)
        assert np.max(np.abs(positions[:, 0] - pos_ref)) < tol
        assert np.max(np.abs(positions[:, 1])) == 0.0
        assert np.max(np.abs(_np(model.midpoint(x)) - 0.5 * pos_ref)) < tol
        # The rod is straight: the tip line and the tangent are the rod's direction in
        # canonical angles (θ in (−π, π], φ in [−π/2, π/2]), which for these states are the
        # state itself; atan2 and the rate formulas round at the 1e-16 level.
        np.testing.assert_allclose(_np(model.libration(x)), x, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(_np(model.tangent(x)), x, rtol=1e-12, atol=1e-14)


def test_equilibrium_tension():
    """At the zero state the tension is 3 (m_s + m_t/2) ω² L along +x (Eq. 3 bracket = 3)."""
    model, p = _model(), _params("paper")
    expected = 3 * (p.subsatellite_mass_kg + p.tether_mass_kg / 2) * p.omega_rad_s**2
    expected *= p.length_m
    np.testing.assert_allclose(float(model.tensions(np.zeros(4), 0.0, 0.0)), expected, rtol=1e-14)
    np.testing.assert_allclose(
        _np(model.measure(np.zeros(4), 0.0, 0.0)), [expected, 0, 0], rtol=1e-14, atol=1e-14
    )
