"""Tests of the square-root UKF (tetherocp.estimation) against independent oracles.

Oracles: the linear Kalman filter (tests/oracles/kalman.py), a plain covariance-form UKF
(tests/oracles/plain_ukf.py), chi-square consistency bounds, and hand-built cases whose
fallback behaviour is known analytically.
"""

from __future__ import annotations

import functools
import shutil
import subprocess

import casadi as ca
import numpy as np
import pytest
from scipy.stats import chi2

from tests.contract import assert_step_close
from tests.oracles import kalman, plain_ukf
from tetherocp.estimation import (
    NonFiniteFilterError,
    SigmaPoints,
    SquareRootUKF,
    run_filter,
)

# --------------------------------------------------------------------------- models
DT = 0.1  # step of the constant-velocity model, s
A_CV = np.block([[np.eye(2), DT * np.eye(2)], [np.zeros((2, 2)), np.eye(2)]])
C_CV = np.hstack([np.eye(2), np.zeros((2, 2))])
# white-noise-acceleration Q: deliberately non-diagonal, so sqrtQ is a full lower factor
Q_CV = 0.5 * np.block(
    [[DT**3 / 3 * np.eye(2), DT**2 / 2 * np.eye(2)], [DT**2 / 2 * np.eye(2), DT * np.eye(2)]]
)
R_CV = np.array([[0.04, 0.01], [0.01, 0.09]])  # correlated position noise, m^2
G_CV = np.vstack([DT**2 / 2 * np.eye(2), DT * np.eye(2)])  # acceleration input map


@functools.cache
def linear_models():
    """f(x, p) = A x, h(x, p) = C x with empty parameter vectors."""
    x, p = ca.SX.sym("x", 4), ca.SX.sym("p", 0)
    f = ca.Function("f_cv", [x, p], [A_CV @ x])
    h = ca.Function("h_cv", [x, p], [C_CV @ x])
    return f, h


@functools.cache
def linear_models_augmented():
    """f(x, v, p) = A x + G v, h(x, w, p) = C x + w."""
    x, v, w, p = ca.SX.sym("x", 4), ca.SX.sym("v", 2), ca.SX.sym("w", 2), ca.SX.sym("p", 0)
    f = ca.Function("f_cv_aug", [x, v, p], [A_CV @ x + G_CV @ v])
    h = ca.Function("h_cv_aug", [x, w, p], [C_CV @ x + w])
    return f, h


def dumbbell_rhs(x):
    """Rigid dumbbell libration at zero current, x = [theta, phi, theta', phi'] (' = d/dnu)."""
    th, ph, dth, dph = x[0], x[1], x[2], x[3]
    ddth = 2 * (dth + 1) * dph * ca.tan(ph) - 3 * ca.sin(th) * ca.cos(th)
    ddph = -((dth + 1) ** 2 + 3 * ca.cos(th) ** 2) * ca.sin(ph) * ca.cos(ph)
    return [dth, dph, ddth, ddph]


def _rk4(x, dt):
    def rhs(z):
        return ca.vertcat(*dumbbell_rhs(z))

    k1 = rhs(x)
    k2 = rhs(x + dt / 2 * k1)
    k3 = rhs(x + dt / 2 * k2)
    k4 = rhs(x + dt * k3)
    return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def _range_bearing(x, s):
    """Range and bearing of the tip e(theta, phi) from a sensor at s (3-vector)."""
    th, ph = x[0], x[1]
    e = ca.vertcat(ca.cos(th) * ca.cos(ph), ca.sin(th) * ca.cos(ph), ca.sin(ph))
    d = e - s
    return ca.vertcat(ca.norm_2(d), ca.atan2(d[1], d[0]))


@functools.cache
def dumbbell_models():
    """f(x, p=[dnu]) an RK4 step, h(x, p=sensor position) range/bearing."""
    x, pf, ph = ca.SX.sym("x", 4), ca.SX.sym("dnu", 1), ca.SX.sym("s", 3)
    f = ca.Function("f_db", [x, pf], [_rk4(x, pf[0])])
    h = ca.Function("h_db", [x, ph], [_range_bearing(x, ph)])
    return f, h


@functools.cache
def dumbbell_models_augmented():
    """Augmented: noise enters the rates through the step and the outputs non-additively."""
    x, v, w = ca.SX.sym("x", 4), ca.SX.sym("v", 2), ca.SX.sym("w", 2)
    pf, ph = ca.SX.sym("dnu", 1), ca.SX.sym("s", 3)
    xv = x + ca.vertcat(0, 0, v)
    f = ca.Function("f_db_aug", [x, v, pf], [_rk4(xv, pf[0])])
    y = _range_bearing(x, ph)
    h = ca.Function("h_db_aug", [x, w, ph], [ca.vertcat(y[0] * ca.exp(w[0]), y[1] + w[1])])
    return f, h


DNU = 0.05  # RK4 step in true anomaly, rad
SENSOR = np.array([0.4, -0.3, 0.2])  # sensor position in the Hill frame, tether lengths


def num(fun, *args):
    """Evaluate a casadi.Function at numeric args; return numpy arrays (vectors flattened)."""
    out = fun(*args)
    out = out if isinstance(out, tuple) else (out,)
    return tuple(o.full().ravel() if o.shape[1] == 1 else o.full() for o in out)


def cov(S):
    return S @ S.T


def random_factor(rng, n, scale):
    M = rng.normal(size=(n, n))
    return np.linalg.cholesky(scale**2 * (M @ M.T / n + 0.3 * np.eye(n)))


DEFAULT = SigmaPoints()  # alpha 0.5, beta 2, kappa 3 - L: W0_cov < 0 for L >= 3
POSITIVE = SigmaPoints(alpha=1.0, beta=2.0)  # kappa 3 - L: W0_cov = 5/3 > 0 for L = 4


# --------------------------------------------------------------------------- sigma
def test_sigma_weights_values():
    w = SigmaPoints().weights(4)
    # lambda = 0.25 * 3 - 4; L + lambda = 0.75 (exact fractions, so 1e-15 is rounding)
    assert w.lam == pytest.approx(-3.25, abs=1e-15)
    assert w.gamma == pytest.approx(np.sqrt(0.75), abs=1e-15)
    assert w.W0_mean == pytest.approx(-13 / 3, abs=1e-14)
    assert w.W0_cov == pytest.approx(-19 / 12, abs=1e-14)
    assert np.allclose(w.W_mean[1:], 2 / 3, atol=1e-15)
    assert w.W_mean.sum() == pytest.approx(1.0, abs=1e-14)
    assert POSITIVE.weights(4).W0_cov == pytest.approx(5 / 3, abs=1e-14)
    # kappa None means 3 - L, so the spread is sqrt(3 alpha^2) = sqrt(0.75) for every L
    for L in (2, 4, 70):
        assert SigmaPoints().weights(L).gamma == pytest.approx(np.sqrt(0.75), abs=1e-15)


def test_sigma_rejects_bad_parameters():
    with pytest.raises(ValueError, match="alpha"):
        SigmaPoints(alpha=0.0)
    with pytest.raises(ValueError, match="L \\+ lambda"):
        SigmaPoints(kappa=-4.0).weights(4)


# --------------------------------------------------------------------------- 1. linear
# Both filters compute the same quantities with backward-stable steps; in this contracting
# (observable) filter the rounding differences stay at ~1e-14 of the state/covariance
# scale (states up to ~20 here, observed differences ~5e-14). 1e-10 leaves three orders
# of margin and still catches any algebraic slip (a wrong weight or a missing term is
# O(1e-3) or larger).
TOL_KF = 1e-10


@pytest.mark.parametrize(
    "sigma,w0_sign", [(DEFAULT, -1), (POSITIVE, 1)], ids=["alpha0.5-W0c<0", "alpha1-W0c>0"]
)
def test_linear_gaussian_equals_kalman(sigma, w0_sign):
    f, h = linear_models()
    ukf = SquareRootUKF(f, h, sigma=sigma)
    assert np.sign(ukf.weights.W0_cov) == w0_sign  # both Cholupdate branches are exercised
    rng = np.random.default_rng(11)
    sqQ, sqR = np.linalg.cholesky(Q_CV), np.linalg.cholesky(R_CV)
    x_true = np.array([0.0, 1.0, 0.5, -0.3])
    x, P = np.array([0.3, 0.6, 0.0, 0.0]), np.diag([1.0, 1.0, 0.5, 0.5])
    xs, S = x.copy(), np.linalg.cholesky(P)
    for k in range(80):
        x_true = A_CV @ x_true + sqQ @ rng.normal(size=4)
        x, P = kalman.kf_predict(x, P, A_CV, Q_CV)
        xs, S, ok = num(ukf.predict, xs, S, [], sqQ)
        assert ok == 1.0
        np.testing.assert_allclose(xs, x, rtol=0, atol=TOL_KF)
        np.testing.assert_allclose(cov(S), P, rtol=0, atol=TOL_KF)
        if k % 4 == 3:
            continue  # some steps without a measurement
        y = C_CV @ x_true + sqR @ rng.normal(size=2)
        x, P, nu, Py = kalman.kf_update(x, P, y, C_CV, R_CV)
        xs, S, ok, nus, Sy = num(ukf.update, xs, S, y, [], sqR)
        assert ok == 1.0
        assert np.allclose(np.triu(S, 1), 0.0) and np.all(np.diag(S) > 0)
        np.testing.assert_allclose(xs, x, rtol=0, atol=TOL_KF)
        np.testing.assert_allclose(cov(S), P, rtol=0, atol=TOL_KF)
        np.testing.assert_allclose(nus, nu, rtol=0, atol=TOL_KF)
        np.testing.assert_allclose(cov(Sy), Py, rtol=0, atol=TOL_KF)


def test_augmented_linear_equals_kalman():
    f, h = linear_models_augmented()
    ukf = SquareRootUKF(f, h, augmented=True)
    assert (ukf.L, ukf.nv, ukf.nw) == (8, 2, 2)
    assert ukf.weights.W0_cov < 0  # 3.75 - 4 * 8 / 3
    qv = np.diag([0.3, 0.2])  # acceleration noise std, m/s^2
    Q = G_CV @ qv @ qv.T @ G_CV.T
    sqR = np.linalg.cholesky(R_CV)
    x, P = np.array([1.0, -1.0, 0.2, 0.1]), np.diag([0.5, 0.5, 0.2, 0.2])
    xs, S = x.copy(), np.linalg.cholesky(P)
    ys = np.random.default_rng(5).normal(size=(30, 2))
    for y in ys:
        x, P = kalman.kf_predict(x, P, A_CV, Q)
        xs, S, _ = num(ukf.predict, xs, S, [], qv)
        x, P, _, _ = kalman.kf_update(x, P, y, C_CV, R_CV)
        xs, S, ok, _, _ = num(ukf.update, xs, S, y, [], sqR)
        assert ok == 1.0
        np.testing.assert_allclose(xs, x, rtol=0, atol=TOL_KF)  # same argument as TOL_KF
        np.testing.assert_allclose(cov(S), P, rtol=0, atol=TOL_KF)


def test_run_filter_multirate_equals_kalman():
    """run_filter: predict every step, fuse every 3rd step, some steps with one sensor."""
    f, h = linear_models()
    ukf = SquareRootUKF(f, h)
    steps = 40
    rng = np.random.default_rng(3)
    Y = np.full((steps + 1, 2), np.nan)
    Y[::3] = rng.normal(size=Y[::3].shape)
    Y[9, 0] = np.nan  # only sensor 1 at step 9
    Y[21, 1] = np.nan  # only sensor 0 at step 21
    x0, P0 = np.array([0.1, 0.2, 0.0, 0.0]), np.diag([1.0, 2.0, 0.3, 0.3])
    res = run_filter(
        ukf,
        x0,
        np.linalg.cholesky(P0),
        steps,
        None,
        np.linalg.cholesky(Q_CV),
        Y,
        None,
        np.linalg.cholesky(R_CV),
        store_factors=True,
    )
    x, P = x0.copy(), P0.copy()
    n_upd = 0
    for k in range(steps + 1):
        if k > 0:
            x, P = kalman.kf_predict(x, P, A_CV, Q_CV)
        rows = np.flatnonzero(np.isfinite(Y[k]))
        if rows.size:
            x, P, nu, _ = kalman.kf_update(x, P, Y[k, rows], C_CV[rows], R_CV[np.ix_(rows, rows)])
            np.testing.assert_allclose(res.innovations[k, rows], nu, rtol=0, atol=TOL_KF)
            n_upd += 1
        np.testing.assert_allclose(res.x[k], x, rtol=0, atol=TOL_KF)
        np.testing.assert_allclose(cov(res.S[k]), P, rtol=0, atol=TOL_KF)
        np.testing.assert_allclose(res.P_diag[k], np.diag(P), rtol=0, atol=TOL_KF)
    assert res.update_count == n_upd == 14
    assert res.fallback_count == 0
    assert np.all(np.isnan(res.nis[1::3])) and np.all(np.isfinite(res.nis[::3]))


# --------------------------------------------------------------------------- 2. plain UKF
# The oracle evaluates the same sigma points (the Cholesky factor is unique) and forms the
# moments as explicit sums, the SR-UKF by QR and rank-1 updates. With O(1) states and
# covariances ~0.1 both are accurate to ~1e-15; 1e-9 (the required figure) is far above
# rounding and far below any modelling difference (a wrong weight changes P by ~1e-3).
TOL_UT = 1e-9


def _oracle_f(x):
    return np.asarray(dumbbell_models()[0](x, DNU)).ravel()


def _oracle_h(x):
    return np.asarray(dumbbell_models()[1](x, SENSOR)).ravel()


@pytest.mark.parametrize("sigma", [DEFAULT, POSITIVE], ids=["W0c<0", "W0c>0"])
def test_nonlinear_predict_and_update_match_plain_ukf(sigma):
    f, h = dumbbell_models()
    ukf = SquareRootUKF(f, h, sigma=sigma)
    wts = plain_ukf.ut_weights(4, sigma.alpha, sigma.beta, sigma.kappa)
    rng = np.random.default_rng(7)
    for _ in range(5):
        x = np.array([0.3, -0.2, 0.1, 0.05]) + 0.1 * rng.normal(size=4)
        S = random_factor(rng, 4, 0.2)  # 0.2 rad spread: clearly nonlinear
        sqQ = random_factor(rng, 4, 0.01)
        xp_o, Pp_o = plain_ukf.ut_predict(_oracle_f, x, cov(S), cov(sqQ), wts)
        xp, Sp, ok = num(ukf.predict, x, S, DNU, sqQ)
        assert ok == 1.0
        np.testing.assert_allclose(xp, xp_o, rtol=0, atol=TOL_UT)
        np.testing.assert_allclose(cov(Sp), Pp_o, rtol=0, atol=TOL_UT)
        # the UT mean differs from f(x) here, i.e. the test is not a linear one
        assert np.abs(xp_o - _oracle_f(x)).max() > 1e-4

        sqR = np.diag([0.02, 0.03])
        y = _oracle_h(x) + sqR @ rng.normal(size=2)
        xu_o, Pu_o, nu_o, Py_o = plain_ukf.ut_update(_oracle_h, xp_o, Pp_o, y, cov(sqR), wts)
        xu, Su, ok, nu, Sy = num(ukf.update, xp_o, np.linalg.cholesky(Pp_o), y, SENSOR, sqR)
        assert ok == 1.0
        np.testing.assert_allclose(xu, xu_o, rtol=0, atol=TOL_UT)
        np.testing.assert_allclose(cov(Su), Pu_o, rtol=0, atol=TOL_UT)
        np.testing.assert_allclose(nu, nu_o, rtol=0, atol=TOL_UT)
        np.testing.assert_allclose(cov(Sy), Py_o, rtol=0, atol=TOL_UT)


def test_augmented_nonlinear_matches_plain_augmented_ukf():
    """Augmented filter vs an oracle that evaluates all 2L + 1 points of z = [x; v; w]."""
    f, h = dumbbell_models_augmented()
    ukf = SquareRootUKF(f, h, augmented=True)
    wts = plain_ukf.ut_weights(8)
    rng = np.random.default_rng(8)

    def fo(x, v):
        return np.asarray(f(x, v, DNU)).ravel()

    def ho(x, w):
        return np.asarray(h(x, w, SENSOR)).ravel()

    x = np.array([0.2, 0.1, -0.05, 0.02])
    S = random_factor(rng, 4, 0.15)
    sqQ, sqR = np.diag([0.05, 0.04]), np.diag([0.1, 0.05])
    xp_o, Pp_o = plain_ukf.ut_predict_augmented(fo, x, cov(S), cov(sqQ), 2, wts)
    xp, Sp, ok = num(ukf.predict, x, S, DNU, sqQ)
    assert ok == 1.0
    np.testing.assert_allclose(xp, xp_o, rtol=0, atol=TOL_UT)  # as TOL_UT
    np.testing.assert_allclose(cov(Sp), Pp_o, rtol=0, atol=TOL_UT)
    y = ho(x, np.zeros(2)) + np.array([0.05, -0.02])
    xu_o, Pu_o, nu_o, Py_o = plain_ukf.ut_update_augmented(ho, xp_o, Pp_o, y, cov(sqR), 2, wts)
    xu, Su, ok, nu, Sy = num(ukf.update, xp_o, np.linalg.cholesky(Pp_o), y, SENSOR, sqR)
    assert ok == 1.0
    np.testing.assert_allclose(xu, xu_o, rtol=0, atol=TOL_UT)
    np.testing.assert_allclose(cov(Su), Pu_o, rtol=0, atol=TOL_UT)
    np.testing.assert_allclose(nu, nu_o, rtol=0, atol=TOL_UT)
    np.testing.assert_allclose(cov(Sy), Py_o, rtol=0, atol=TOL_UT)


# --------------------------------------------------------------------------- 3. NEES/NIS
N_MC, STEPS_MC = 60, 40
P0_MC = np.diag([0.03, 0.03, 0.02, 0.02]) ** 2
Q_MC = np.diag([1e-4, 1e-4, 2e-4, 2e-4]) ** 2  # additive process noise per RK4 step
R_MC = np.diag([0.01, 0.01]) ** 2  # range (tether lengths) and bearing (rad) noise


def _monte_carlo(r_scale_filter=1.0):
    """NEES and NIS of N_MC runs (truth with additive noise; filter told R * scale^2)."""
    f, h = dumbbell_models()
    ukf = _mc_filter()
    rng = np.random.default_rng(2024)
    sq0, sqQ, sqR = (np.linalg.cholesky(m) for m in (P0_MC, Q_MC, R_MC))
    x_hat0 = np.array([0.25, 0.15, 0.0, 0.0])
    nees = np.empty((N_MC, STEPS_MC + 1))
    nis = np.empty((N_MC, STEPS_MC // 2 + 1))
    for r in range(N_MC):
        xt = x_hat0 + sq0 @ rng.normal(size=4)
        X, Y = [xt], []
        for _ in range(STEPS_MC):
            X.append(np.asarray(f(X[-1], DNU)).ravel() + sqQ @ rng.normal(size=4))
        for xk in X:
            Y.append(np.asarray(h(xk, SENSOR)).ravel() + sqR @ rng.normal(size=2))
        Y = np.array(Y)
        Y[1::2] = np.nan  # fuse every second step
        res = run_filter(
            ukf,
            x_hat0,
            sq0,
            STEPS_MC,
            np.full((STEPS_MC, 1), DNU),
            sqQ,
            Y,
            SENSOR,
            r_scale_filter * sqR,
            store_factors=True,
        )
        e = np.array(X) - res.x
        z = np.linalg.solve(res.S, e[..., None])[..., 0]  # S^-1 e per step
        nees[r] = np.sum(z**2, axis=1)
        nis[r] = res.nis[::2]
        assert res.fallback_count == 0
    return nees, nis


@functools.cache
def _mc_filter():
    return SquareRootUKF(*dumbbell_models())


def _fraction_inside(eps, dof, conf=0.95):
    """Fraction of steps whose run-averaged statistic is in the two-sided chi2 interval."""
    n = eps.shape[0]
    lo, hi = chi2.ppf([(1 - conf) / 2, (1 + conf) / 2], n * dof) / n
    avg = eps.mean(axis=0)
    return np.mean((avg >= lo) & (avg <= hi)), avg


def test_nees_nis_consistent():
    nees, nis = _monte_carlo()
    f_nees, avg_nees = _fraction_inside(nees, 4)
    f_nis, avg_nis = _fraction_inside(nis, 2)
    # A consistent filter puts each step's run average inside the 95% interval with
    # probability 0.95; with 41 (21) steps the count outside is about binomial with mean
    # 2 (1). Requiring 80% inside allows 8 (4) misses: P(false alarm) = 2e-4 (3e-3) for a
    # consistent filter, while an inconsistent one (see the next test) has none inside.
    assert f_nees >= 0.8, avg_nees
    assert f_nis >= 0.8, avg_nis
    # The grand mean must be near its expectation nx = 4 (ny = 2). A run's time average
    # has variance at most that of one sample (8 for chi2(4), 4 for chi2(2)) even if its
    # steps were fully correlated, so over 60 runs the standard error is <= 0.37 (0.26):
    # +-25% (+-35%) is >= 2.7 standard errors, and far from the negative control's 100x.
    assert 0.75 * 4 < nees.mean() < 1.25 * 4
    assert 0.65 * 2 < nis.mean() < 1.35 * 2


def test_nees_detects_inconsistent_filter():
    """Negative control: a filter told R/100 is overconfident and fails the same check."""
    nees, nis = _monte_carlo(r_scale_filter=0.1)
    assert _fraction_inside(nis, 2)[0] < 0.5
    assert nis.mean() > 10.0  # NIS ~ (R_true / R_filter) ny = 100 * 2 for R-dominated Py


# --------------------------------------------------------------------------- 4. fallback
def _quadratic_models(b):
    """2-state f(x) = [x0, x1 + b x0^2], h(x) = x1 + b x0^2 (UT moments known exactly)."""
    x, p = ca.SX.sym("x", 2), ca.SX.sym("p", 0)
    g = x[1] + b * x[0] ** 2
    f = ca.Function("f_q", [x, p], [ca.vertcat(x[0], g)])
    h = ca.Function("h_q", [x, p], [g])
    return (
        f,
        h,
        (lambda z: np.array([z[0], z[1] + b * z[0] ** 2])),
        (lambda z: np.array([z[1] + b * z[0] ** 2])),
    )


# Weights for L = 2, alpha 0.5, kappa 0: lambda = -1.5, Wi = 1, W0_cov = -3 + 2.75 + beta.
# With x = 0, S = I the predicted variance of x1 is 1 + q + (2.5 + W0_cov) b^2 (the centre
# deviation is -b).
SIG_Q = SigmaPoints(alpha=0.5, beta=2.0, kappa=0.0)  # W0_cov = -0.25
SIG_HUGE = SigmaPoints(alpha=0.5, beta=-50.0, kappa=0.0)  # W0_cov = -52.25


def test_predict_fallback_refactors_same_covariance():
    """Downdate flagged by a strict margin while P is PD: the refactor equals the oracle."""
    b = 3.0
    f, h, fo, _ = _quadratic_models(b)
    sqQ = 0.1 * np.eye(2)
    # the central downdate shrinks the x1 pivot^2 by (1 + q + 2.25 b^2) / (1 + q + 2.5 b^2)
    # = 0.90; a margin of 0.95 rejects it, while P itself is diagonal (every Cholesky pivot
    # equals the diagonal) and passes
    strict = SquareRootUKF(f, h, sigma=SIG_Q, rtol=0.95)
    normal = SquareRootUKF(f, h, sigma=SIG_Q)
    wts = plain_ukf.ut_weights(2, 0.5, 2.0, 0.0)
    xo, Po = plain_ukf.ut_predict(fo, np.zeros(2), np.eye(2), cov(sqQ), wts)
    xs, Ss, ok_s = num(strict.predict, np.zeros(2), np.eye(2), [], sqQ)
    xn, Sn, ok_n = num(normal.predict, np.zeros(2), np.eye(2), [], sqQ)
    assert ok_s == 0.0 and ok_n == 1.0
    assert np.all(np.isfinite(Ss))
    np.testing.assert_allclose(Po[1, 1], 1 + 0.01 + 2.25 * b**2, rtol=1e-14)  # the algebra
    # same covariance by two routes; rounding only (O(10) entries, 1e-12 absolute)
    np.testing.assert_allclose(cov(Ss), Po, rtol=0, atol=1e-12)
    np.testing.assert_allclose(cov(Sn), Po, rtol=0, atol=1e-12)
    np.testing.assert_allclose(xs, xo, rtol=0, atol=1e-12)


def test_predict_fallback_when_covariance_indefinite():
    """A huge negative W0_cov makes the UT covariance indefinite: conservative factor."""
    b = 1.0
    f, h, fo, _ = _quadratic_models(b)
    ukf = SquareRootUKF(f, h, sigma=SIG_HUGE)
    assert ukf.weights.W0_cov == pytest.approx(-52.25, abs=1e-12)
    sqQ = 0.1 * np.eye(2)
    wts = plain_ukf.ut_weights(2, 0.5, -50.0, 0.0)
    _, P_full = plain_ukf.ut_predict(fo, np.zeros(2), np.eye(2), cov(sqQ), wts)
    assert np.linalg.eigvalsh(P_full).min() < -1.0  # indefinite by construction
    xo, P_pos = plain_ukf.ut_predict(fo, np.zeros(2), np.eye(2), cov(sqQ), wts, drop_negative_center=True)
    x, S, ok = num(ukf.predict, np.zeros(2), np.eye(2), [], sqQ)
    assert ok == 0.0
    assert np.all(np.isfinite(S)) and np.all(np.isfinite(x))
    np.testing.assert_allclose(x, xo, rtol=0, atol=1e-12)  # the mean is not affected
    np.testing.assert_allclose(cov(S), P_pos, rtol=0, atol=1e-12)  # rounding of O(10) values


def test_update_fallback_refactors_same_covariance():
    """Eq. 39 downdate fails a strict margin by construction; the refactor equals the KF.

    Random walk with P = I, C = [I 0], R = 0.01 I: the posterior variance of the observed
    states is 0.01/1.01 of the prior, so every downdate of Eq. 39 shrinks a pivot^2 by a
    factor 0.0099 < 0.5, while the posterior P stays diagonal (Cholesky pivots equal the
    diagonal, ratio 1 > 0.5) and the fallback's refactorisation is accepted.
    """
    x, p = ca.SX.sym("x", 4), ca.SX.sym("p", 0)
    f = ca.Function("f_rw", [x, p], [x])
    h = ca.Function("h_rw", [x, p], [x[:2]])
    strict = SquareRootUKF(f, h, rtol=0.5)
    C = np.hstack([np.eye(2), np.zeros((2, 2))])
    y = np.array([0.3, -0.4])
    xk, Pk, nu_k, Py_k = kalman.kf_update(np.zeros(4), np.eye(4), y, C, 0.01 * np.eye(2))
    xs, Ss, ok, nu, Sy = num(strict.update, np.zeros(4), np.eye(4), y, [], 0.1 * np.eye(2))
    assert ok == 0.0
    assert np.all(np.isfinite(Ss))
    np.testing.assert_allclose(xs, xk, rtol=0, atol=TOL_KF)
    np.testing.assert_allclose(cov(Ss), Pk, rtol=0, atol=TOL_KF)
    np.testing.assert_allclose(cov(Sy), Py_k, rtol=0, atol=TOL_KF)

    # run_filter counts every fallback: with unit process noise every prior variance is
    # >= 1, so each of the 6 updates is flagged again; the predicts (f = x) are exact
    Y = np.full((11, 2), np.nan)
    Y[::2] = y
    res = run_filter(strict, np.zeros(4), np.eye(4), 10, None, np.eye(4), Y, None, 0.1 * np.eye(2))
    assert res.update_count == 6
    assert res.fallback_count == 6
    assert res.fallback_steps == [(k, "update") for k in range(0, 11, 2)]
    assert np.all(np.isfinite(res.x)) and np.all(np.isfinite(res.P_diag))


def test_update_fallback_when_innovation_covariance_indefinite():
    """Huge negative W0_cov in Py: the update falls back to the positive-weight Py."""
    b = 1.0
    f, h, _, ho = _quadratic_models(b)
    ukf = SquareRootUKF(f, h, sigma=SIG_HUGE)
    wts = plain_ukf.ut_weights(2, 0.5, -50.0, 0.0)
    R = np.array([[0.01]])
    y = np.array([0.7])
    _, _, _, Py_full = plain_ukf.ut_update(ho, np.zeros(2), np.eye(2), y, R, wts)
    assert Py_full[0, 0] < 0  # indefinite by construction
    xo, Po, nuo, Pyo = plain_ukf.ut_update(ho, np.zeros(2), np.eye(2), y, R, wts, drop_negative_center=True)
    assert np.linalg.eigvalsh(Po).min() > 0
    x, S, ok, nu, Sy = num(ukf.update, np.zeros(2), np.eye(2), y, [], np.sqrt(R))
    assert ok == 0.0
    assert all(np.all(np.isfinite(a)) for a in (x, S, nu, Sy))
    # rounding of O(1)-O(10) quantities; the conservative Py is ~3.5, so 1e-12 absolute
    np.testing.assert_allclose(x, xo, rtol=0, atol=1e-12)
    np.testing.assert_allclose(cov(S), Po, rtol=0, atol=1e-12)
    np.testing.assert_allclose(nu, nuo, rtol=0, atol=1e-12)
    np.testing.assert_allclose(cov(Sy), Pyo, rtol=0, atol=1e-12)


def test_singular_covariance_stays_finite():
    """A zero-variance state (singular S, sqrtQ = 0 on it) is not PD: the filter may flag
    it, but every branch must stay finite and the result must still be the Kalman one."""
    f, h = linear_models()
    ukf = SquareRootUKF(f, h)
    S0 = np.diag([1.0, 1.0, 0.0, 0.5])  # third state known exactly
    sqQ = np.diag([0.1, 0.1, 0.0, 0.1])
    xk, Pk = kalman.kf_predict(np.ones(4), cov(S0), A_CV, cov(sqQ))
    xs, S, ok = num(ukf.predict, np.ones(4), S0, [], sqQ)
    assert np.all(np.isfinite(S)) and np.all(np.isfinite(xs))
    np.testing.assert_allclose(xs, xk, rtol=0, atol=TOL_KF)  # as TOL_KF
    np.testing.assert_allclose(cov(S), Pk, rtol=0, atol=TOL_KF)
    y = np.array([0.5, 1.5])
    xk, Pk, _, _ = kalman.kf_update(xk, Pk, y, C_CV, R_CV)
    xs, S, ok, nu, Sy = num(ukf.update, xs, S, y, [], np.linalg.cholesky(R_CV))
    assert all(np.all(np.isfinite(a)) for a in (xs, S, nu, Sy))
    np.testing.assert_allclose(xs, xk, rtol=0, atol=TOL_KF)
    np.testing.assert_allclose(cov(S), Pk, rtol=0, atol=TOL_KF)


# --------------------------------------------------------------------------- 6. subsets
def test_update_for_equals_restricted_filter_exactly():
    f, h = dumbbell_models()
    ukf = SquareRootUKF(f, h)
    xs = ca.SX.sym("x", 4)
    ps = ca.SX.sym("s", 3)
    for rows in [(1,), (0,), (1, 0)]:
        h_sub = ca.Function("h_sub", [xs, ps], [h(xs, ps)[list(rows)]])
        ref = SquareRootUKF(f, h_sub)
        rng = np.random.default_rng(len(rows))
        x, S = np.array([0.2, 0.1, 0.0, 0.0]), random_factor(rng, 4, 0.1)
        y, sqR = np.array([1.1, -0.2])[list(rows)], np.diag([0.03, 0.02])[np.ix_(rows, rows)]
        got = num(ukf.update_for(rows), x, S, y, SENSOR, sqR)
        want = num(ref.update, x, S, y, SENSOR, sqR)
        for g, w in zip(got, want, strict=True):
            # identical expression graphs: equal up to the last bit or two
            np.testing.assert_allclose(g, w, rtol=1e-14, atol=1e-15)
    assert ukf.update_for([1]) is ukf.update_for((1,))  # cached per subset
    assert ukf.update_for((0, 1)) is ukf.update
    with pytest.raises(ValueError, match="distinct"):
        ukf.update_for((0, 0))
    with pytest.raises(ValueError, match="distinct"):
        ukf.update_for((2,))


def test_update_for_augmented_equals_restricted_filter():
    """Augmented: the noise vector stays whole (sqrtR [nw, nw]), only outputs are cut."""
    f, h = dumbbell_models_augmented()
    ukf = SquareRootUKF(f, h, augmented=True)
    xs, ws, ps = ca.SX.sym("x", 4), ca.SX.sym("w", 2), ca.SX.sym("s", 3)
    ref = SquareRootUKF(f, ca.Function("h1", [xs, ws, ps], [h(xs, ws, ps)[1]]), augmented=True)
    x, S = np.array([0.2, 0.1, 0.0, 0.0]), random_factor(np.random.default_rng(9), 4, 0.1)
    args = (x, S, np.array([-0.2]), SENSOR, np.diag([0.1, 0.05]))
    for g, w in zip(num(ukf.update_for((1,)), *args), num(ref.update, *args), strict=True):
        np.testing.assert_allclose(g, w, rtol=1e-14, atol=1e-15)  # identical graphs


def test_update_for_approximates_full_update_with_huge_variance():
    f, h = dumbbell_models()
    ukf = SquareRootUKF(f, h)
    rng = np.random.default_rng(4)
    x, S = np.array([0.2, 0.1, 0.0, 0.0]), random_factor(rng, 4, 0.1)
    y = np.array([1.1, -0.2])
    big = 1e7  # std of the omitted row; its gain is O(P / big^2) ~ 1e-16
    full = num(ukf.update, x, S, np.array([y[0], 123.0]), SENSOR, np.diag([0.03, big]))
    sub = num(ukf.update_for((0,)), x, S, y[:1], SENSOR, np.array([[0.03]]))
    # the omitted row changes x and P by ~ P / big^2 * O(1e2 innovation) ~ 1e-14, and the
    # QR carries a 1e7 column, losing ~7 digits of the 1e-2 entries of Sy in the worst
    # case: 1e-8 relative is the resolution this comparison can promise
    np.testing.assert_allclose(full[0], sub[0], rtol=0, atol=1e-8)
    np.testing.assert_allclose(cov(full[1]), cov(sub[1]), rtol=0, atol=1e-8)
    assert full[2] == sub[2] == 1.0
    # and the omitted sensor really is what changes the result when its noise is modest
    mod = num(ukf.update, x, S, np.array([y[0], -0.25]), SENSOR, np.diag([0.03, 0.03]))
    assert np.abs(mod[0] - sub[0]).max() > 1e-3


# --------------------------------------------------------------------------- 7. errors
def test_run_filter_raises_on_nan_parameter_in_predict():
    f, h = dumbbell_models()
    ukf = _mc_filter()
    pf = np.full((10, 1), DNU)
    pf[6] = np.nan  # used by the predict into step 7
    with pytest.raises(NonFiniteFilterError, match=r"step 7 in predict") as err:
        run_filter(ukf, np.zeros(4), 0.1 * np.eye(4), 10, pf, 1e-3 * np.eye(4), {}, SENSOR, 0.01 * np.eye(2))
    assert isinstance(err.value, FloatingPointError) and err.value.step == 7


def test_run_filter_raises_when_state_becomes_nan():
    """f = [x0 + 1, sqrt(5.5 - x0)]: the mean of x0 is k at step k with unit standard
    deviation (x0 is shifted exactly, Q is negligible), so the sigma points reach
    k + gamma = k + 0.866; they first cross 5.5 in the predict from step 5 into step 6,
    which must be the step reported."""
    x, p = ca.SX.sym("x", 2), ca.SX.sym("p", 0)
    f = ca.Function("f_nan", [x, p], [ca.vertcat(x[0] + 1, ca.sqrt(5.5 - x[0]))])
    h = ca.Function("h_nan", [x, p], [x[1]])
    ukf = SquareRootUKF(f, h)
    S0 = np.eye(2)
    sqQ = 1e-9 * np.eye(2)  # keeps the x0 variance at 1 (to 1e-18)
    assert ukf.weights.gamma == pytest.approx(np.sqrt(0.75), abs=1e-15)  # 4.87 < 5.5 < 5.87
    with pytest.raises(NonFiniteFilterError, match=r"step 6 in predict"):
        run_filter(ukf, np.zeros(2), S0, 10, None, sqQ, {}, None, np.eye(1))


def test_run_filter_raises_on_infinite_measurement_and_bad_initial_state():
    f, h = linear_models()
    ukf = SquareRootUKF(f, h)
    Y = np.full((6, 2), np.nan)
    Y[4] = [np.inf, 0.0]
    with pytest.raises(NonFiniteFilterError, match=r"step 4 in update"):
        run_filter(ukf, np.zeros(4), np.eye(4), 5, None, 0.1 * np.eye(4), Y, None, np.eye(2))
    with pytest.raises(NonFiniteFilterError, match=r"step 0 in initial"):
        run_filter(ukf, [np.nan, 0, 0, 0], np.eye(4), 5, None, 0.1 * np.eye(4), Y, None, np.eye(2))
    with pytest.raises(ValueError, match="measurements"):
        run_filter(ukf, np.zeros(4), np.eye(4), 5, None, 0.1 * np.eye(4), Y[:3], None, np.eye(2))


def test_run_filter_progress_and_dict_measurements():
    f, h = linear_models()
    ukf = SquareRootUKF(f, h)
    meas = {0: [0.1, 0.2], 3: [0.3, np.nan]}
    res = run_filter(
        ukf, np.zeros(4), np.eye(4), 4, None, 0.1 * np.eye(4), meas, None, 0.2 * np.eye(2), progress=True
    )
    assert res.update_count == 2
    assert list(res.update_steps) == [0, 3]
    assert np.isnan(res.innovations[3, 1]) and np.isfinite(res.innovations[3, 0])
    assert res.S is None and res.S_final.shape == (4, 4)


# --------------------------------------------------------------------------- codegen
@pytest.mark.parametrize("augmented", [False, True])
def test_model_at_points_shares_work_and_keeps_every_bit(augmented):
    """The model at the sigma points with the work shared by points computed once (the
    parameters' part; augmented: also the centre state's part) equals the model mapped
    over every point exactly, and the shared part is not empty."""
    from tetherocp.estimation.srukf import _sigma_set, _split_shared

    f, h = dumbbell_models_augmented() if augmented else dumbbell_models()
    ukf = SquareRootUKF(f, h, augmented=augmented)
    x, S, p = ca.MX.sym("x", 4), ca.MX.sym("S", 4, 4), ca.MX.sym("p", 1)
    sq = ca.MX.sym("sqrtQ", 2, 2)
    sset = ukf.sigma.sigma_set(ukf.L, ukf.L - ukf.nw)  # predict's points
    X, V = _sigma_set(x, ca.tril(S), ca.tril(sq) if augmented else None, sset)
    npts = X.shape[1]
    got = ukf._at_points(f, X, V, p, cse=False, sset=sset)
    plain = f.map(npts)(*([X, V] if augmented else [X]), ca.repmat(p, 1, npts))
    F = ca.Function("points", [x, S, sq, p], [got, plain])
    rng = np.random.default_rng(11)
    for _ in range(3):
        a, b = F(rng.normal(size=4) * 0.3, random_factor(rng, 4, 0.1), random_factor(rng, 2, 0.2),
                 DNU)
        np.testing.assert_array_equal(a.full(), b.full())
    pre, _ = _split_shared(f, [f.n_in() - 1])
    assert pre.n_instructions() > pre.n_in() + pre.n_out()  # dt/2, dt/6, ... once
    if augmented:
        _, body = _split_shared(f, [2])
        pre_c, _ = _split_shared(body, [0, 2, 3])
        assert pre_c.nnz_out(0) > 0  # sin/cos of the centre's angles, once


def test_functions_are_sx_and_codegen(tmp_path):
    f, h = dumbbell_models()
    ukf = SquareRootUKF(f, h, name="db")
    assert ukf.predict.is_a("SXFunction") and ukf.update.is_a("SXFunction")
    assert ukf.predict.name() == "db_predict"
    assert ukf.predict.name_in() == ["x", "S", "p", "sqrtQ"]
    assert ukf.update.name_out() == ["x", "S", "ok", "innovation", "Sy"]
    cg = ca.CodeGenerator("db_ukf.c")
    cg.add(ukf.predict)
    cg.add(ukf.update)
    cg.add(ukf.update_for((0,)))
    src = tmp_path / "db_ukf.c"
    cg.generate(str(tmp_path) + "/")
    text = src.read_text()
    assert "db_predict" in text and "db_update_0" in text
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("no C compiler to compile the generated code")
    subprocess.run([cc, "-c", "-O0", "-o", str(tmp_path / "db_ukf.o"), str(src)], check=True)


def test_unexpanded_mx_functions_agree():
    """expand=False keeps an MX graph around f.map; same numbers as the SX version."""
    f, h = dumbbell_models()
    sx, mx = SquareRootUKF(f, h), SquareRootUKF(f, h, expand=False)
    assert mx.predict.is_a("MXFunction")
    assert mx.predict.expand().is_a("SXFunction")  # no MX-only operation inside
    rng = np.random.default_rng(0)
    x, S = np.array([0.1, 0.0, 0.0, 0.1]), random_factor(rng, 4, 0.1)
    for a, b in zip(
        num(sx.predict, x, S, DNU, 0.01 * np.eye(4)),
        num(mx.predict, x, S, DNU, 0.01 * np.eye(4)),
        strict=True,
    ):
        np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-15)  # same ops, other order


# --------------------------------------------------------------------------- C forms
# The expanded (VM) Functions carry the form C is generated from: the flat arithmetic with
# a lazy fallback for small filters, the loop-structured graph for large ones. Every form
# performs the same operations (tetherocp.codegen.expand_exactly), so they agree to the
# last bit; these tests compare them bitwise, also on the fallback branches.
def _forms(fun):
    from tetherocp.codegen import codegen_form

    return fun, codegen_form(fun)


def _assert_forms_agree(fun, *args):
    flat, form = _forms(fun)
    assert form is not flat and form.name() == flat.name()
    for a, b in zip(num(flat, *args), num(form, *args), strict=True):
        np.testing.assert_array_equal(a, b)


def stacked_dumbbells(k: int):
    """k independent dumbbells (nx = 4k) with range-bearing sensors: a larger filter."""
    x, pf, ph = ca.SX.sym("x", 4 * k), ca.SX.sym("dnu", 1), ca.SX.sym("s", 3)
    parts = [x[4 * j : 4 * j + 4] for j in range(k)]
    f = ca.Function(f"f_db{k}", [x, pf], [ca.vertcat(*[_rk4(z, pf[0]) for z in parts])])
    h = ca.Function(f"h_db{k}", [x, ph], [ca.vertcat(*[_range_bearing(z, ph) for z in parts])])
    return f, h


def test_small_filter_generates_flat_code_with_lazy_fallback():
    f, h = dumbbell_models()
    ukf = SquareRootUKF(f, h)
    flat, form = _forms(ukf.predict)
    # an MX wrapper around flat pieces: nothing of the MX structure but the lazy branch
    assert form.is_a("MXFunction") and flat.n_instructions() < 20_000
    rng = np.random.default_rng(12)
    x, S = np.array([0.1, 0.0, 0.0, 0.1]), random_factor(rng, 4, 0.1)
    _assert_forms_agree(ukf.predict, x, S, DNU, 0.01 * np.eye(4))
    _assert_forms_agree(ukf.update, x, S, [0.9, 0.3], SENSOR, np.diag([0.02, 0.03]))


def test_large_filter_generates_structured_code():
    f, h = stacked_dumbbells(4)  # nx = 16, 33 sigma points
    ukf = SquareRootUKF(f, h, name="db4")
    assert ukf.predict.n_instructions() > 20_000  # above the flat-C limit
    mx = SquareRootUKF(f, h, name="db4", expand=False)
    rng = np.random.default_rng(13)
    x = 0.1 * rng.normal(size=16)
    S = random_factor(rng, 16, 0.05)
    y = np.asarray(h(x, SENSOR)).ravel() + 0.01
    _assert_forms_agree(ukf.predict, x, S, DNU, 0.01 * np.eye(16))
    _assert_forms_agree(ukf.update, x, S, y, SENSOR, 0.02 * np.eye(8))
    # expand=False is the structured graph itself
    for a, b in zip(num(mx.predict, x, S, DNU, 0.01 * np.eye(16)),
                    num(ukf.predict, x, S, DNU, 0.01 * np.eye(16)), strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("kind", ["predict", "update"])
def test_fallback_branches_agree_in_every_form(kind):
    b = 1.0
    f, h, _, _ = _quadratic_models(b)
    for ukf in (SquareRootUKF(f, h, sigma=SIG_HUGE), SquareRootUKF(f, h, sigma=SIG_Q, rtol=0.95)):
        if kind == "predict":
            _assert_forms_agree(ukf.predict, np.zeros(2), np.eye(2), [], 0.1 * np.eye(2))
            assert num(ukf.predict, np.zeros(2), np.eye(2), [], 0.1 * np.eye(2))[2] == 0.0
        else:
            _assert_forms_agree(ukf.update, np.zeros(2), np.eye(2), np.array([0.7]), [],
                                np.array([[0.1]]))


@pytest.mark.slow
@pytest.mark.contract
def test_compiled_large_filter_equals_vm(tmp_path, monkeypatch):
    if shutil.which("cc") is None and shutil.which("gcc") is None:
        pytest.skip("no C compiler")
    from tetherocp.codegen import compile_functions

    monkeypatch.setenv("TETHEROCP_CACHE", str(tmp_path / "cache"))
    f, h = stacked_dumbbells(3)
    ukf = SquareRootUKF(f, h, name="db3")
    lib = compile_functions([ukf.predict, ukf.update], "db3_filter")
    rng = np.random.default_rng(14)
    x, S = 0.1 * rng.normal(size=12), random_factor(rng, 12, 0.05)
    y = np.asarray(h(x, SENSOR)).ravel() + 0.01
    for fun, args in ((ukf.predict, (x, S, DNU, 0.01 * np.eye(12))),
                      (ukf.update, (x, S, y, SENSOR, 0.02 * np.eye(6)))):
        for a, c in zip(num(fun, *args), num(lib[fun.name()], *args), strict=True):
            assert_step_close(c, a, fun.name())  # C against the VM: another back end
