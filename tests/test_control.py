"""Fourier reference series and the energy-rate feedback law (Eqs. 11-15)."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from tetherocp.control import EnergyRateController, ReferenceEnergy
from tetherocp.fourier import FourierSeries
from tetherocp.models import TetherParameters, build_model
from tetherocp.problem import CurrentLaw


def test_fourier_fit_recovers_a_trigonometric_polynomial():
    nu = 2 * np.pi * np.arange(64) / 64
    f = 0.3 + 1.5 * np.cos(nu) - 0.7 * np.sin(3 * nu) + 0.01 * np.cos(11 * nu)
    s = FourierSeries.fit(f)
    # Sampling 64 points resolves harmonics below 32 exactly; the FFT's round-off is ~1e-16.
    assert s.harmonics == 11
    np.testing.assert_allclose(s.a[[0, 1, 11]], [0.3, 1.5, 0.01], atol=1e-14)
    np.testing.assert_allclose(s.b[3], -0.7, atol=1e-14)
    query = np.linspace(-3.0, 20.0, 37)
    exact = 0.3 + 1.5 * np.cos(query) - 0.7 * np.sin(3 * query) + 0.01 * np.cos(11 * query)
    np.testing.assert_allclose(s(query), exact, atol=1e-13)
    v = ca.SX.sym("v")
    fn = ca.Function("f", [v], [s.expression(v)])
    # The angle-addition recurrence loses ~K·ε per harmonic: 1e-13 is ample for K = 11.
    np.testing.assert_allclose([float(fn(q)) for q in query], exact, atol=1e-13)


def _reference(model, amplitude=0.2):
    m = 128
    nu = 2 * np.pi * np.arange(m) / m
    x = np.zeros((m, model.nx))
    x[:, 0] = amplitude * np.sin(nu)
    x[:, 1] = 0.5 * amplitude * np.cos(2 * nu)
    x[:, 2] = amplitude * np.cos(nu)
    x[:, 3] = -amplitude * np.sin(2 * nu)
    return x, ReferenceEnergy.from_states(model, x)


def test_controller_returns_reference_current_on_the_reference(dumbbell_model):
    x, ref = _reference(dumbbell_model)
    law = CurrentLaw(1.2, 0.6, 2, "eps")
    ctrl = EnergyRateController(dumbbell_model, law, ref)
    for j in (0, 17, 77):
        nu = 2 * np.pi * j / x.shape[0]
        # The Fourier series reproduces E_ref at the samples to round-off.
        assert ctrl(x[j], nu, k1=3.0) == pytest.approx(1.2 + 0.6 * np.sin(2 * nu), abs=1e-12)


def test_controller_law_matches_eq_14_by_hand(dumbbell_model):
    x, ref = _reference(dumbbell_model)
    law = CurrentLaw(-0.8, 0.1, 2, "eps")  # negative reference: sign(ε̄_ref) matters
    ctrl = EnergyRateController(dumbbell_model, law, ref)
    rng = np.random.default_rng(3)
    for _ in range(5):
        xs = rng.normal(scale=0.3, size=4)
        nu = rng.uniform(0, 2 * np.pi)
        eps_ref = -0.8 + 0.1 * np.sin(2 * nu)
        e = float(dumbbell_model.energy_rate(xs, nu))
        e_ref = float(ref.libration(nu))
        expected = eps_ref - 2.5 * eps_ref * (e - e_ref) * np.sign(eps_ref)
        assert ctrl(xs, nu, k1=2.5) == pytest.approx(expected, rel=1e-12)


def test_lateral_term_matches_eq_15_with_the_libration_sign():
    model = build_model(TetherParameters(10_000.0, 200.0, 10.0, 6.87e6, 45.0, segments=4),
                        "flexible")
    m = 64
    x = np.zeros((m, model.nx))
    nu_grid = 2 * np.pi * np.arange(m) / m
    x[:, :4] = 0.1 * np.sin(nu_grid)[:, None]
    x[:, 8:12] = 0.1 * np.cos(nu_grid)[:, None]
    ref = ReferenceEnergy.from_states(model, x, lateral_reference="tangent")
    law = CurrentLaw(4.0, 0.5, 2, "A")
    ctrl = EnergyRateController(model, law, ref, limits=(0.0, 4.6), lateral_reference="tangent")
    rng = np.random.default_rng(5)
    xs = rng.normal(scale=0.2, size=model.nx)
    nu = 0.7
    i_ref = 4.0 + 0.5 * np.sin(1.4)
    d_lib = -2.0 * i_ref * (float(model.energy_rate(xs, nu)) - ref.libration(nu))
    # The tangent reading takes Eq. (15) with the sign of Eq. (14) (tetherocp.control).
    d_lat = -1.0 * i_ref * (float(model.tangent_energy_rate(xs, nu)) - ref.tangent(nu))
    unclipped = i_ref + d_lib + d_lat
    assert ctrl(xs, nu, 2.0, 1.0) == pytest.approx(np.clip(unclipped, 0.0, 4.6), rel=1e-12)
    # The first-mass reading keeps the printed +k2, on Eq. (12) of the line from mass n to
    # the tip, computed here from the mass positions.
    ref_fm = ReferenceEnergy.from_states(model, x, lateral_reference="first_mass")
    ctrl_fm = EnergyRateController(model, law, ref_fm, lateral_reference="first_mass")
    r = np.asarray(model.positions(xs)) / model.params.length_m
    v = np.asarray(model.velocities(xs)) / model.params.length_m
    d, dv = r[:, 0] - r[:, model.n - 1], v[:, 0] - v[:, model.n - 1]
    th, ph = np.arctan2(d[1], d[0]), np.arctan2(d[2], np.hypot(d[0], d[1]))
    e = np.array([np.cos(th) * np.cos(ph), np.sin(th) * np.cos(ph), np.sin(ph)])
    e_rate = (dv - e * (e @ dv)) / np.linalg.norm(d)
    i_rad = np.radians(model.params.inclination_deg)
    b = np.array([-2 * np.sin(nu) * np.sin(i_rad), np.cos(nu) * np.sin(i_rad), np.cos(i_rad)])
    e_first = np.cross(e, b) @ e_rate
    d_lat_fm = +1.0 * i_ref * (e_first - ref_fm.tangent(nu))
    assert ctrl_fm(xs, nu, 2.0, 1.0) == pytest.approx(i_ref + d_lib + d_lat_fm, rel=1e-10)
    with pytest.raises(ValueError, match="min < max"):
        EnergyRateController(model, law, ref, limits=(1.0, 1.0))
