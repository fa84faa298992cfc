"""Physics tests of the flexible lumped-mass model against independent oracles.

Oracles (``tests/oracles``): a Cartesian rigid-link chain in Hill's equations with the
link tensions as Lagrange multipliers (dense KKT solve), and a literal transcription of
the paper's Eqs. (4)–(10). Neither imports ``tetherocp``.

Tolerance policy for the pointwise comparisons: the model (symbolic, tridiagonal
elimination) and the oracles (dense LU of a KKT matrix or of Eq. (6)'s matrix) are
different backward-stable computations of the same quantities. The relevant sensitivity
of the KKT solve is its Skeel condition number || |K⁻¹| |K| ||_∞ (insensitive to the
row scaling by the masses, 1.25 kg to 205 kg); at the sampled states it is below 2e3
(asserted < 1e4; the plain 2-norm condition number reaches ~1e5 only through the mass
scaling). The projection onto the angle accelerations divides by cos φ ≥ cos 1.2 ≈ 0.36,
so the expected discrepancy is ≲ 1e4 × 2.2e-16 × 3 ≈ 7e-12 relative to the size of the
accelerations. We assert 1e-10 relative (observed ≤ 1.1e-14): a modelling error of any
physical size fails by many orders of magnitude.
"""

from __future__ import annotations

import functools
import math

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.oracles import cartesian_chain as cc
from tests.oracles import paper_equations as pe
from tetherocp.models import TetherParameters, build_model, propagate

#: Parameter sets. "paper": the paper's 10 km / 200 kg / 10 kg tether at 45°; "fig9": the
#: lighter 50 kg subsatellite of Fig. 9, at another inclination and a non-zero perigee so
#: that the field phase ϖ + ν and the inclination enter non-trivially.
CONFIGS = {
    "paper": dict(
        length_m=10_000.0,
        subsatellite_mass_kg=200.0,
        tether_mass_kg=10.0,
        radius_m=6.87e6,
        inclination_deg=45.0,
        perigee_deg=0.0,
    ),
    "fig9_tilted": dict(
        length_m=10_000.0,
        subsatellite_mass_kg=50.0,
        tether_mass_kg=10.0,
        radius_m=6.87e6,
        inclination_deg=25.0,
        perigee_deg=30.0,
    ),
}

RTOL_POINTWISE = 1e-10  # see the module docstring
SAMPLES = 150  # random states per (n, configuration)


@functools.cache
def _params(config: str, n: int) -> TetherParameters:
    return TetherParameters(segments=n, **CONFIGS[config])


@functools.cache
def _model(config: str, n: int, kind: str = "flexible"):
    return build_model(_params(config, n), kind)


@functools.cache
def _chain(config: str, n: int) -> cc.Chain:
    c = CONFIGS[config]
    return cc.Chain.lumped(
        c["length_m"],
        c["subsatellite_mass_kg"],
        c["tether_mass_kg"],
        c["radius_m"],
        c["inclination_deg"],
        n,
        perigee_deg=c["perigee_deg"],
    )


def _random_states(n: int, count: int, seed: int):
    """Angles |θ|, |φ| < 1.2 rad, rates |.| < 1, ν in [0, 2π), current in [−10, 10] A."""
    rng = np.random.default_rng(seed)
    for _ in range(count):
        x = np.concatenate([rng.uniform(-1.2, 1.2, 2 * n), rng.uniform(-1.0, 1.0, 2 * n)])
        yield x, rng.uniform(0.0, 2.0 * math.pi), rng.uniform(-10.0, 10.0)


def _np(dm) -> np.ndarray:
    return np.array(dm, dtype=float).squeeze()


def _skeel_condition(K) -> float:
    """Skeel condition number || |K⁻¹| |K| ||_∞ of a linear solve."""
    return float(np.linalg.norm(np.abs(np.linalg.inv(K)) @ np.abs(K), np.inf))


def _rel_err(a, b) -> float:
    """max |a − b| / (1 + max |b|): relative for large values, absolute for small ones."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return float(np.max(np.abs(a - b)) / (1.0 + np.max(np.abs(b))))


# --------------------------------------------------------------------------------------
# Oracle self-checks (so that a wrong oracle cannot silently agree with a wrong model)
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("n", [1, 3, 8])
def test_oracle_kinematics_against_finite_differences(n):
    """Hand-coded partials of the angle map against central differences.

    Along q(s) = q0 + s q' + ½ s² q'', r'(0) and r''(0) are the first and second
    s-derivatives of r(q(s)). Central differences with h = 1e-4 have truncation error
    ~h² ≈ 1e-8 and round-off ~1e-16/h² ≈ 1e-8 for the second difference: tolerance 1e-6.
    """
    chain = _chain("paper", n)
    rng = np.random.default_rng(11)
    h = 1e-4
    for _ in range(10):
        q = rng.uniform(-1.2, 1.2, 2 * n)
        qd = rng.uniform(-1, 1, 2 * n)
        qdd = rng.uniform(-3, 3, 2 * n)
        x = np.concatenate([q, qd])
        xdot = np.concatenate([qd, qdd])

        def r_of(s, q=q, qd=qd, qdd=qdd):
            return cc.angles_to_cartesian(np.concatenate([q + s * qd + 0.5 * s**2 * qdd, qd]), chain.seg)[0]

        _, v = cc.angles_to_cartesian(x, chain.seg)
        a = cc.angle_to_cartesian_accelerations(x, xdot, chain.seg)
        v_fd = (r_of(h) - r_of(-h)) / (2 * h)
        a_fd = (r_of(h) - 2 * r_of(0.0) + r_of(-h)) / h**2
        assert np.max(np.abs(v - v_fd)) < 1e-6
        assert np.max(np.abs(a - a_fd)) < 1e-6
        # And the inverse map recovers θ'', φ'' exactly (it is a 3×2 solve per segment).
        ddth, ddph, residual = cc.cartesian_to_angle_accelerations(x, a, chain.seg)
        assert np.max(np.abs(np.concatenate([ddth, ddph]) - qdd)) < 1e-12
        assert residual < 1e-12


def test_oracle_constraints_hold():
    """The KKT accelerations keep every link length fixed: p·p'' + |p'|² = 0."""
    chain = _chain("fig9_tilted", 8)
    for x, nu, current in _random_states(8, 20, seed=5):
        r, v = cc.angles_to_cartesian(x, chain.seg)
        a, _ = cc.kkt_accelerations(r, v, nu, current, chain)
        p, pd, pdd = (cc.positions_to_segments(w) for w in (r, v, a))
        second_derivative = np.sum(p * pdd, axis=1) + np.sum(pd * pd, axis=1)
        assert np.max(np.abs(second_derivative)) < 1e-11


@pytest.mark.parametrize("n", [2, 3, 8])
def test_lumped_masses(n):
    """Model masses are the DESIGN lumping m_1 = m_s + m_t/(2n), m_j = m_t/n."""
    model = _model("paper", n)
    expected = [200.0 + 10.0 / (2 * n)] + [10.0 / n] * (n - 1)
    np.testing.assert_allclose(model.masses, expected, rtol=1e-15)
    np.testing.assert_allclose(model.masses, _chain("paper", n).masses_kg, rtol=1e-15)


# --------------------------------------------------------------------------------------
# Model against the Cartesian rigid-link oracle
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("config", sorted(CONFIGS))
@pytest.mark.parametrize("n", [2, 3, 8])
def test_rhs_tensions_measure_match_cartesian_oracle(n, config):
    """rhs, tensions and the sensor outputs equal the KKT chain at random states.

    Accelerations: relative 1e-10 (module docstring). Tensions: relative to the largest
    |T| of the state, 1e-10 for the same reason. Positions/tip: 1e-12 relative to L (a
    sum of n sines and cosines).
    """
    model, chain = _model(config, n), _chain(config, n)
    length = chain.length_m
    worst = {"xdot": 0.0, "T": 0.0, "y": 0.0, "pos": 0.0}
    for x, nu, current in _random_states(n, SAMPLES, seed=100 + n):
        xd_ref, t_ref, residual = cc.rhs(x, nu, current, chain)
        r, v = cc.angles_to_cartesian(x, chain.seg)
        K, _ = cc.kkt_system(r, v, nu, current, chain)
        assert _skeel_condition(K) < 1e4  # premise of the tolerance
        assert residual < 1e-11  # the oracle's accelerations respect the links

        xd = _np(model.rhs(x, nu, current))
        worst["xdot"] = max(worst["xdot"], _rel_err(xd, xd_ref))

        tension = _np(model.tensions(x, nu, current))
        t_scale = float(np.max(np.abs(t_ref)))
        worst["T"] = max(worst["T"], float(np.max(np.abs(tension - t_ref))) / t_scale)

        # Eq. (18): tension of segment n along e_n (pulling the main satellite outward),
        # then the tip position in metres.
        e_n = cc.positions_to_segments(r)[-1] / chain.seg[-1]
        y_ref = np.concatenate([t_ref[-1] * e_n, r[0] * length])
        y = _np(model.measure(x, nu, current))
        worst["y"] = max(
            worst["y"],
            float(np.max(np.abs(y[:3] - y_ref[:3]))) / t_scale,
            float(np.max(np.abs(y[3:] - y_ref[3:]))) / length,
        )

        pos = _np(model.positions(x))
        pos_ref = np.vstack([r, np.zeros((1, 3))]).T * length
        tip, tip_rate = (_np(w) for w in model.tip(x))
        worst["pos"] = max(
            worst["pos"],
            float(np.max(np.abs(pos - pos_ref))) / length,
            float(np.max(np.abs(tip - r[0] * length))) / length,
            float(np.max(np.abs(tip_rate - v[0] * length))) / length,
        )
    assert worst["xdot"] < RTOL_POINTWISE, worst
    assert worst["T"] < RTOL_POINTWISE, worst
    assert worst["y"] < RTOL_POINTWISE, worst
    assert worst["pos"] < 1e-12, worst


# --------------------------------------------------------------------------------------
# Model against the literal paper equations (4)–(10)
# --------------------------------------------------------------------------------------


def _paper_flexible(config, n, x, nu, current):
    chain = _chain(config, n)
    ddth, ddph, _, tensions = pe.flexible_accelerations(
        x,
        chain.perigee_rad + nu,  # the printed ν is the field phase ϖ + ν
        current,
        chain.masses_kg,
        chain.seg,
        chain.length_m,
        chain.omega,
        chain.mu_m / chain.radius_m**3,
        chain.inclination_rad,
    )
    return np.concatenate([x[2 * n :], ddth, ddph]), tensions


@pytest.mark.parametrize("config", sorted(CONFIGS))
@pytest.mark.parametrize("n", [1, 2, 3, 8])
def test_rhs_matches_paper_equations_4_to_10(n, config):
    """The model equals Eqs. (4)–(6) as printed (Λ'' = Λ' = 0, boundary conditions (7)).

    OCR finding: no discrepancy. The literal transcription — every sign, the mass ratio
    m_{j−1}/m_j on u_{j−1} and none on u_{j+1} — agrees with the model and with the
    Cartesian oracle to round-off, so Eqs. (4)–(6) carry no OCR damage (see also
    :func:`test_paper_equations_agree_with_cartesian_oracle`). Tolerance as in the module
    docstring: Eq. (6)'s matrix is the tension block of the same constrained problem (a
    column scaling, by the masses, of a symmetric diagonally dominant matrix in
    τ_j = u_j m_j), and the observed discrepancy is at round-off (≤ 1.1e-14).
    """
    model = _model(config, n)
    worst_xd, worst_t = 0.0, 0.0
    for x, nu, current in _random_states(n, SAMPLES, seed=200 + n):
        xd_ref, t_ref = _paper_flexible(config, n, x, nu, current)
        worst_xd = max(worst_xd, _rel_err(_np(model.rhs(x, nu, current)), xd_ref))
        tension = _np(model.tensions(x, nu, current))
        worst_t = max(worst_t, float(np.max(np.abs(tension - t_ref)) / np.max(np.abs(t_ref))))
    assert worst_xd < RTOL_POINTWISE
    assert worst_t < RTOL_POINTWISE


@pytest.mark.parametrize("n", [1, 4, 8])
def test_paper_equations_agree_with_cartesian_oracle(n):
    """Oracle against oracle: the printed Eqs. (4)–(10) are the rigid-link chain.

    This is the check that decides the DESIGN question "OCR may have damaged a sign": it
    does not involve the model at all. Tolerance as in the module docstring.
    """
    config = "fig9_tilted"
    chain = _chain(config, n)
    for x, nu, current in _random_states(n, 30, seed=300 + n):
        xd_paper, t_paper = _paper_flexible(config, n, x, nu, current)
        xd_cart, t_cart, _ = cc.rhs(x, nu, current, chain)
        assert _rel_err(xd_paper, xd_cart) < RTOL_POINTWISE
        assert np.max(np.abs(t_paper - t_cart)) / np.max(np.abs(t_cart)) < RTOL_POINTWISE


# --------------------------------------------------------------------------------------
# n = 1 reduces to the dumbbell
# --------------------------------------------------------------------------------------

_angle = st.floats(-1.2, 1.2, allow_nan=False)
_rate = st.floats(-1.0, 1.0, allow_nan=False)


@settings(max_examples=80, deadline=None)
@given(
    theta=_angle,
    phi=_angle,
    dtheta=_rate,
    dphi=_rate,
    nu=st.floats(0.0, 2 * math.pi),
    current=st.floats(-10.0, 10.0),
)
def test_single_segment_is_the_dumbbell(theta, phi, dtheta, dphi, nu, current):
    """Flexible n = 1 with current I equals the dumbbell with ε̄ = f_e I μ_m / (μ m_1).

    f_e = 1/2 and m_1 = m_s + m_t/2 (the lumped mass; the dumbbell's own ε̄ definition
    uses m_s + m_t/3, which is the distributed-mass inertia, not this reduction). Both
    sides evaluate closed-form trigonometry: tolerance 1e-12 relative (observed ~1e-15).
    """
    for config in CONFIGS:
        flex, dumb = _model(config, 1), _model(config, 1, "dumbbell")
        p = _params(config, 1)
        m1 = p.subsatellite_mass_kg + p.tether_mass_kg / 2
        eps = 0.5 * current * p.dipole_T_m3 / (p.mu_m3_s2 * m1)
        x = np.array([theta, phi, dtheta, dphi])
        xd_f, xd_d = _np(flex.rhs(x, nu, current)), _np(dumb.rhs(x, nu, eps))
        assert _rel_err(xd_f, xd_d) < 1e-12
        t_f, t_d = float(flex.tensions(x, nu, current)), float(dumb.tensions(x, nu, eps))
        assert abs(t_f - t_d) <= 1e-12 * (1.0 + abs(t_d))
        y_f, y_d = _np(flex.measure(x, nu, current)), _np(dumb.measure(x, nu, eps))
        assert np.max(np.abs(y_f[:3] - y_d)) <= 1e-12 * (1.0 + np.max(np.abs(y_d)))
        np.testing.assert_allclose(flex.masses, [m1], rtol=1e-15)


# --------------------------------------------------------------------------------------
# Jacobi integral
# --------------------------------------------------------------------------------------

#: Relative Jacobi drift allowed over 10 orbits at rtol = atol = 1e-12. CVODES controls
#: the local error to ~1e-12 per step; 10 orbits of the n = 8 chain take ~3.5e5 steps
#: (its highest lateral mode is ~100 ω), and a random-walk accumulation gives
#: ~1e-12 × sqrt(3.5e5) ≈ 6e-10. J (~270 kg) is dominated by the −3/2 Σ m x² term, so
#: relative ≈ absolute per unit state. Observed: 6e-12. A 1 A current changes J by
#: 1.8e-2 (relative) in one orbit.
JACOBI_DRIFT = 1e-9


def _jacobi_drift(model, x0, orbits, current):
    grid = np.linspace(0.0, 2 * math.pi * orbits, 20 * orbits + 1)
    states = propagate(model.rhs, x0, grid, control=current, rtol=1e-12, atol=1e-12)
    values = np.array([float(model.jacobi(x)) for x in states])
    return float(np.max(np.abs(values - values[0])) / abs(values[0]))


def _librating_state(n):
    """A libration of ~0.3 rad in plane, ~0.1 rad out of plane, with lateral bending."""
    rng = np.random.default_rng(1)
    x0 = np.zeros(4 * n)
    x0[:n] = 0.3 + 0.05 * rng.standard_normal(n)
    x0[n : 2 * n] = 0.1 + 0.05 * rng.standard_normal(n)
    x0[2 * n :] = 0.05 * rng.standard_normal(2 * n)
    return x0


def test_jacobi_value_matches_oracle():
    """model.jacobi equals Σ m_k [½|v_k|² − 3/2 x_k² + ½ z_k²] of the Cartesian oracle."""
    model, chain = _model("paper", 8), _chain("paper", 8)
    for x, _, _ in _random_states(8, 20, seed=7):
        r, v = cc.angles_to_cartesian(x, chain.seg)
        ref = cc.jacobi(r, v, chain.masses_kg)
        assert abs(float(model.jacobi(x)) - ref) < 1e-12 * (1 + abs(ref))


def test_jacobi_conserved_at_zero_current_n8():
    """J is constant to 1e-9 relative over 10 orbits without current (n = 8)."""
    drift = _jacobi_drift(_model("paper", 8), _librating_state(8), orbits=10, current=0.0)
    assert drift < JACOBI_DRIFT, drift


def test_jacobi_not_conserved_with_current_n8():
    """Sanity: the same check fails by orders of magnitude with a 1 A current."""
    drift = _jacobi_drift(_model("paper", 8), _librating_state(8), orbits=1, current=1.0)
    assert drift > 1e3 * JACOBI_DRIFT, drift


# --------------------------------------------------------------------------------------
# Electrodynamic power
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("n", [2, 8])
def test_jacobi_rate_is_electrodynamic_power(n):
    """dJ/dν along the model's rhs equals Σ F_k · v_k / (ω² L) at random states.

    The Hill inertial/gravity-gradient forces derive from the Jacobi potential and the
    link forces do no work, so the only source of dJ/dν is the electrodynamic power
    (computed by the oracle from Eqs. 8–10 in SI units). dJ/dν is computed two ways from
    the model: by AD of model.jacobi along model.rhs, and by the chain rule with the
    model's accelerations mapped to Cartesian by the oracle. Tolerance 1e-10 relative to
    Σ m_k |v_k| |a_k| (the size of the terms that cancel), for the round-off reasons in
    the module docstring.
    """
    config = "fig9_tilted"
    model, chain = _model(config, n), _chain(config, n)
    xs = ca.SX.sym("x", 4 * n)
    nus, cur = ca.SX.sym("nu"), ca.SX.sym("I")
    jac_rate = ca.Function("jdot", [xs, nus, cur], [ca.jtimes(model.jacobi(xs), xs, model.rhs(xs, nus, cur))])
    for x, nu, current in _random_states(n, 30, seed=400 + n):
        r, v = cc.angles_to_cartesian(x, chain.seg)
        power, power_w = cc.electrodynamic_power(r, v, nu, current, chain)
        xd = _np(model.rhs(x, nu, current))
        a = cc.angle_to_cartesian_accelerations(x, xd, chain.seg)
        scale = float(np.sum(chain.masses_kg * np.linalg.norm(v, axis=1) * np.linalg.norm(a, axis=1)))
        scale += abs(power)
        rate_chain = cc.jacobi_rate(r, v, a, chain.masses_kg)
        rate_ad = float(jac_rate(x, nu, current))
        assert abs(rate_chain - power) < 1e-10 * scale
        assert abs(rate_ad - power) < 1e-10 * scale
        # Dimensional consistency of the oracle: P [W] = (dJ/dν) ω³ L².
        assert power_w == pytest.approx(power * chain.omega**3 * chain.length_m**2, rel=1e-12)
    # The test is not vacuous: the power is not identically zero at these states.
    assert abs(power) > 1e-3


# --------------------------------------------------------------------------------------
# Measurement model, positions and midpoint at the equilibrium
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("n", [1, 2, 3, 7, 8])
def test_equilibrium_measurement_positions_midpoint(n):
    """Straight tether on the local vertical, at rest, no current.

    Mass k sits at x_k = (n − k + 1)/n. Each mass balances the gravity gradient 3 ω² L x_k
    m_k outward with the difference of its two link tensions, so T_j = 3 ω² L Σ_{k ≤ j}
    m_k x_k, and the sensor at the main satellite reads T_n along +x. The tip is at
    (L, 0, 0) and the arc-length midpoint at (L/2, 0, 0) for even and odd n. Closed-form
    sums of a few terms: tolerance 1e-12 relative.
    """
    model, p = _model("paper", n), _params("paper", n)
    x0 = np.zeros(4 * n)
    length, omega2 = p.length_m, p.omega_rad_s**2
    masses = np.array([p.subsatellite_mass_kg + p.tether_mass_kg / (2 * n)])
    masses = np.concatenate([masses, np.full(n - 1, p.tether_mass_kg / n)])
    xk = (n - np.arange(n)) / n  # mass 1 first
    t_expected = 3 * omega2 * length * np.cumsum(masses * xk)

    # The zero state is an equilibrium.
    assert np.max(np.abs(_np(model.rhs(x0, 0.3, 0.0)))) < 1e-14

    np.testing.assert_allclose(_np(model.tensions(x0, 0.3, 0.0)), t_expected, rtol=1e-12)
    y = _np(model.measure(x0, 0.3, 0.0))
    np.testing.assert_allclose(y[:3], [t_expected[-1], 0.0, 0.0], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(y[3:], [length, 0.0, 0.0], rtol=1e-12, atol=1e-9)

    pos = _np(model.positions(x0)).reshape(3, n + 1)
    expected_pos = np.zeros((3, n + 1))
    expected_pos[0, :n] = xk * length
    np.testing.assert_allclose(pos, expected_pos, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(_np(model.midpoint(x0)), [length / 2, 0, 0], atol=1e-9)


@pytest.mark.parametrize("n", [2, 3, 7, 8])
def test_midpoint_at_random_states(n):
    """Arc-length midpoint: mass n/2 + 1 for even n, centre of the middle link for odd n.

    Masses are numbered from the tip; the arc length from the main satellite to mass k is
    (n − k + 1) L/n. Positions from the oracle; tolerance 1e-12 relative to L.
    """
    model, chain = _model("paper", n), _chain("paper", n)
    for x, _, _ in _random_states(n, 10, seed=500 + n):
        r, _ = cc.angles_to_cartesian(x, chain.seg)
        r = np.vstack([r, np.zeros((1, 3))]) * chain.length_m  # index k−1 is mass k
        if n % 2 == 0:
            ref = r[n // 2]  # mass n/2 + 1
        else:
            k = (n + 1) // 2  # middle segment joins mass k+1 to mass k
            ref = 0.5 * (r[k - 1] + r[k])
        got = _np(model.midpoint(x))
        assert np.max(np.abs(got - ref)) < 1e-12 * chain.length_m


# --------------------------------------------------------------------------------------
# Energy-rate functions (Eq. 12)
# --------------------------------------------------------------------------------------


def _line_angles_fd(r, v, h=1e-5):
    """Angles of the line to r by arctan2, rates by a Richardson-extrapolated difference.

    The rates are d/ds of the angles of r + s v at s = 0. Central differences at h and 2h
    combined to fourth order: truncation ~h⁴ ≈ 1e-20, round-off ~1e-16/h ≈ 1e-11.
    """

    def ang(s):
        w = r + s * v
        return np.array([math.atan2(w[1], w[0]), math.atan2(w[2], math.hypot(w[0], w[1]))])

    d1 = (ang(h) - ang(-h)) / (2 * h)
    d2 = (ang(2 * h) - ang(-2 * h)) / (4 * h)
    rates = (4 * d1 - d2) / 3
    theta, phi = ang(0.0)
    return theta, phi, rates[0], rates[1]


@pytest.mark.parametrize("config", sorted(CONFIGS))
@pytest.mark.parametrize("n", [2, 8])
def test_flexible_energy_rates_are_eq12(n, config):
    """E = Eq. (12) on the tip line's angles; ℰ = Eq. (12) on segment n's angles.

    The tip line's angles come from arctan2 of the oracle's tip position and their rates
    from finite differences (error ~1e-10, see :func:`_line_angles_fd`); Eq. (12) is
    O(1) with bounded derivatives, so tolerance 1e-8 on E. ℰ needs no differencing:
    1e-12. Also model.libration against the same angles (1e-8) and model.tangent.
    """
    model, chain = _model(config, n), _chain(config, n)
    inc = chain.inclination_rad
    for x, nu, _ in _random_states(n, 20, seed=600 + n):
        r, v = cc.angles_to_cartesian(x, chain.seg)
        line = _line_angles_fd(r[0], v[0])
        phase = chain.perigee_rad + nu
        e_ref = pe.energy_rate(*line, phase, inc)
        assert abs(float(model.energy_rate(x, nu)) - e_ref) < 1e-8
        np.testing.assert_allclose(_np(model.libration(x)), line, atol=1e-8)

        tangent = (x[n - 1], x[2 * n - 1], x[3 * n - 1], x[4 * n - 1])
        e_tan = pe.energy_rate(*tangent, phase, inc)
        assert abs(float(model.tangent_energy_rate(x, nu)) - e_tan) < 1e-12
        np.testing.assert_allclose(_np(model.tangent(x)), tangent, atol=0)


@settings(max_examples=60, deadline=None)
@given(
    theta=_angle,
    phi=_angle,
    dtheta=_rate,
    dphi=_rate,
    nu=st.floats(0.0, 2 * math.pi),
)
def test_dumbbell_energy_rate_is_eq12(theta, phi, dtheta, dphi, nu):
    """model.energy_rate of the dumbbell equals the literal Eq. (12) (field phase ϖ + ν).

    Closed-form trigonometry on both sides: 1e-12 absolute (E is O(1)).
    """
    for config in CONFIGS:
        model, p = _model(config, 1, "dumbbell"), _params(config, 1)
        x = np.array([theta, phi, dtheta, dphi])
        ref = pe.energy_rate(theta, phi, dtheta, dphi, p.perigee_rad + nu, p.inclination_rad)
        assert abs(float(model.energy_rate(x, nu)) - ref) < 1e-12
        assert abs(float(model.tangent_energy_rate(x, nu)) - ref) < 1e-12
