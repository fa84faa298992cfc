"""The SR-UKF's optional sigma-point sets (spherical simplex, cubature) beside the scaled one.

Oracles, each independent of the implementation: the exact mean ``A x + b`` and covariance
``A P A^T`` of a linear map; the weights and point counts of Julier (2003) and of
Arasaratnam & Haykin (2009); a linear Kalman filter written out in NumPy below; the same
filter in CasADi's virtual machine for the generated C; and the scenario loader's and the
command line's error for a bad setting.
"""

from __future__ import annotations

import functools

import casadi as ca
import numpy as np
import pytest

from tests.conftest import PROBLEMS
from tests.contract import assert_step_close
from tetherocp.codegen import compile_functions, find_compiler
from tetherocp.estimation import (
    CubatureSigmaPoints,
    SigmaPoints,
    SimplexSigmaPoints,
    SquareRootUKF,
)
from tetherocp.problem import ProblemError
from tetherocp.scenario import load_scenario

EPS = np.finfo(float).eps

SCHEMES = {
    "scaled": SigmaPoints(),
    "scaled-alpha1": SigmaPoints(alpha=1.0),
    "simplex-w0=0": SimplexSigmaPoints(),
    "simplex-w0=0.4": SimplexSigmaPoints(w0=0.4),
    "cubature": CubatureSigmaPoints(),
}


def _factor(rng, n: int) -> np.ndarray:
    M = rng.normal(size=(n, n))
    return np.linalg.cholesky(M @ M.T / n + 0.3 * np.eye(n))


def _points(sset, x, D) -> np.ndarray:
    return np.asarray(ca.DM(sset.draw(ca.DM(x), ca.DM(D))))


# ----------------------------------------------------------------------- the sets alone
@pytest.mark.parametrize("L", [1, 3, 7])
def test_counts_and_weights(L):
    for w0 in (0.0, 0.4):
        s = SimplexSigmaPoints(w0=w0).sigma_set(L)
        # Julier 2003: W0 and L + 1 points of (1 - W0) / (L + 1); a weightless centre is
        # not evaluated
        assert s.count == L + 2 - (w0 == 0)
        assert s.Wi == pytest.approx((1 - w0) / (L + 1), rel=4 * EPS)
        assert np.all(s.W_mean >= 0) and np.array_equal(s.W_mean, s.W_cov)
        assert s.W_mean.sum() == pytest.approx(1.0, abs=L * EPS)
    c = CubatureSigmaPoints().sigma_set(L)
    assert c.count == 2 * L and not c.centre
    np.testing.assert_allclose(c.W_mean, 1 / (2 * L), rtol=EPS)
    assert np.all(c.W_cov > 0) and c.W_mean.sum() == pytest.approx(1.0, abs=2 * L * EPS)
    assert SigmaPoints().sigma_set(L).count == 2 * L + 1


@pytest.mark.parametrize("name", SCHEMES)
@pytest.mark.parametrize(("L", "n"), [(1, 1), (4, 4), (7, 7), (7, 4), (10, 3)])
def test_linear_map_mean_and_covariance_are_exact(name, L, n):
    """Every set integrates polynomials of degree <= 2 exactly, so the weighted points of
    ``y = A x + b`` have mean ``A x + b`` and covariance ``A P A^T``; along ``n`` of ``L``
    coordinates (the others merged into the centre) as well. Both sums have about ``count``
    terms, each rounded to ``eps`` of at most ``sum |W| max |Y|`` (``max |dY|^2`` for the
    covariance): the bound below, times 4 for the products and the map."""
    sset = SCHEMES[name].sigma_set(L, n)
    rng = np.random.default_rng(L * 10 + n)
    x, D = rng.normal(size=n), 0.5 * _factor(rng, n)
    A, b = rng.normal(size=(3, n)), rng.normal(size=3)
    Y = A @ _points(sset, x, D) + b[:, None]
    mean = Y @ sset.W_mean
    dY = Y - mean[:, None]
    cov = (dY * sset.W_cov) @ dY.T
    scale = sset.count * EPS * np.abs(sset.W_mean).sum()
    np.testing.assert_allclose(mean, A @ x + b, rtol=0, atol=4 * scale * np.abs(Y).max())
    np.testing.assert_allclose(cov, A @ D @ D.T @ A.T, rtol=0,
                               atol=4 * scale * np.abs(dY).max() ** 2)
    # the filter's own symbolic steps on the same points
    Ys = ca.MX.sym("Y", *Y.shape)
    m_sym, dY_sym = sset.mean(Ys)
    S_sym, ok, _ = sset.sqrt_cov(dY_sym, None, 1e-12)
    m2, S2, ok2 = (np.asarray(v) for v in ca.Function("moments", [Ys], [m_sym, S_sym, ok])(Y))
    assert ok2 == 1.0
    np.testing.assert_allclose(m2.ravel(), A @ x + b, rtol=0, atol=4 * scale * np.abs(Y).max())
    np.testing.assert_allclose(S2 @ S2.T, A @ D @ D.T @ A.T, rtol=0,
                               atol=16 * scale * np.abs(dY).max() ** 2)


def test_point_geometry():
    """The simplex points lie on the sphere of radius sqrt(L / (1 - W0)) and are not
    symmetric (a third moment remains); the cubature points are +- sqrt(L) e_j."""
    L = 5
    for w0 in (0.0, 0.4):
        s = SimplexSigmaPoints(w0=w0).sigma_set(L)
        radii = np.linalg.norm(s.offsets, axis=0)
        np.testing.assert_allclose(radii, np.sqrt(L / (1 - w0)), rtol=8 * EPS)
        third = (s.offsets[-1] ** 3) @ np.full(L + 1, s.Wi)  # L points at -d, one at L d
        assert abs(third) > 0.1
    c = CubatureSigmaPoints().sigma_set(L)
    np.testing.assert_array_equal(c.offsets, np.sqrt(L) * np.hstack([np.eye(L), -np.eye(L)]))


def test_bad_parameters():
    for w0 in (-0.1, 1.0, float("nan")):
        with pytest.raises(ValueError, match="w0 must be in"):
            SimplexSigmaPoints(w0=w0)
    with pytest.raises(ValueError, match="coordinates"):
        CubatureSigmaPoints().sigma_set(4, 5)


# ---------------------------------------------------------------- filter = Kalman filter
DT = 0.1  # s
A_CV = np.block([[np.eye(2), DT * np.eye(2)], [np.zeros((2, 2)), np.eye(2)]])
C_CV = np.hstack([np.eye(2), np.zeros((2, 2))])
G_CV = np.vstack([DT**2 / 2 * np.eye(2), DT * np.eye(2)])
Q_CV = G_CV @ np.diag([0.09, 0.04]) @ G_CV.T + 1e-4 * np.eye(4)  # m^2, (m/s)^2
R_CV = np.array([[0.04, 0.01], [0.01, 0.09]])  # m^2


@functools.cache
def _linear_models(augmented: bool):
    x, p = ca.SX.sym("x", 4), ca.SX.sym("p", 0)
    if not augmented:
        return (ca.Function("f", [x, p], [A_CV @ x]), ca.Function("h", [x, p], [C_CV @ x]))
    v, w = ca.SX.sym("v", 2), ca.SX.sym("w", 2)
    return (ca.Function("f", [x, v, p], [A_CV @ x + G_CV @ v]),
            ca.Function("h", [x, w, p], [C_CV @ x + w]))


# Both filters take backward-stable steps on O(1) covariances and states up to ~5: each
# step rounds at ~(2L + 4) eps of that scale (~1e-14), the filter contracts (observable
# model), so the 60 steps add at most linearly: ~1e-12. 1e-10 leaves two orders of margin
# and still catches any slip in a weight or a point (1e-3 or more).
TOL_KF = 1e-10


@pytest.mark.parametrize("augmented", [False, True], ids=["additive", "augmented"])
@pytest.mark.parametrize("name", ["simplex-w0=0", "simplex-w0=0.4", "cubature"])
def test_linear_gaussian_equals_kalman(name, augmented):
    f, h = _linear_models(augmented)
    ukf = SquareRootUKF(f, h, sigma=SCHEMES[name], augmented=augmented, name="lin")
    sqQ = np.diag([0.3, 0.2]) if augmented else np.linalg.cholesky(Q_CV)
    Q = G_CV @ sqQ @ sqQ.T @ G_CV.T if augmented else Q_CV
    sqR = np.linalg.cholesky(R_CV)
    noise_root = G_CV @ sqQ if augmented else sqQ  # of the truth's process noise
    rng = np.random.default_rng(4)
    x_true = np.array([0.0, 1.0, 0.5, -0.3])
    x, P = np.array([0.4, 0.5, 0.0, 0.1]), np.diag([1.0, 1.0, 0.5, 0.5])
    xs, S = x.copy(), np.linalg.cholesky(P)
    for k in range(60):
        x_true = A_CV @ x_true + noise_root @ rng.normal(size=noise_root.shape[1])
        # the Kalman filter, predict
        x, P = A_CV @ x, A_CV @ P @ A_CV.T + Q
        xs, S, ok = (np.asarray(v) for v in ukf.predict(xs, S, [], sqQ))
        xs = xs.ravel()
        assert ok == 1.0
        np.testing.assert_allclose(xs, x, rtol=0, atol=TOL_KF)
        np.testing.assert_allclose(S @ S.T, P, rtol=0, atol=TOL_KF)
        if k % 3 == 2:
            continue
        y = C_CV @ x_true + sqR @ rng.normal(size=2)
        # the Kalman filter, update
        Py = C_CV @ P @ C_CV.T + R_CV
        K = P @ C_CV.T @ np.linalg.inv(Py)
        x, P = x + K @ (y - C_CV @ x), P - K @ Py @ K.T
        xs, S, ok, nu, Sy = (np.asarray(v) for v in ukf.update(xs, S, y, [], sqR))
        xs = xs.ravel()
        assert ok == 1.0
        np.testing.assert_allclose(xs, x, rtol=0, atol=TOL_KF)
        np.testing.assert_allclose(S @ S.T, P, rtol=0, atol=TOL_KF)
        np.testing.assert_allclose(Sy @ Sy.T, Py, rtol=0, atol=TOL_KF)


def test_fewer_points_than_the_scaled_set():
    f, h = _linear_models(True)
    counts = {name: SquareRootUKF(f, h, sigma=SCHEMES[name], augmented=True).weights.count
              for name in ("scaled", "simplex-w0=0", "cubature")}
    assert counts == {"scaled": 17, "simplex-w0=0": 9, "cubature": 16}  # L = 8


@pytest.mark.parametrize("name", ["simplex-w0=0.4", "cubature"])
def test_shared_work_keeps_the_points_order(name):
    """The augmented model at the points, the work of the points that keep the centre's
    state done once, equals the model mapped over every point, bit for bit: the runs of
    points are put back in the set's order."""
    from tetherocp.estimation.srukf import _sigma_set

    f, h = _linear_models(True)
    ukf = SquareRootUKF(f, h, sigma=SCHEMES[name], augmented=True)
    sset = ukf.sigma.sigma_set(ukf.L, ukf.L - ukf.nw)
    assert 0 < len(sset.state_free(4)) < sset.count
    x, S, sq, p = ca.MX.sym("x", 4), ca.MX.sym("S", 4, 4), ca.MX.sym("q", 2, 2), ca.MX.sym("p", 0)
    X, V = _sigma_set(x, ca.tril(S), ca.tril(sq), sset)
    got = ukf._at_points(f, X, V, p, cse=False, sset=sset)
    plain = f.map(X.shape[1])(X, V, ca.repmat(p, 1, X.shape[1]))
    F = ca.Function("points", [x, S, sq, p], [got, plain])
    rng = np.random.default_rng(5)
    a, b = F(rng.normal(size=4), _factor(rng, 4), _factor(rng, 2), [])
    np.testing.assert_array_equal(a.full(), b.full())


# ------------------------------------------------------------------------- generated C
@pytest.mark.contract
@pytest.mark.skipif(find_compiler() is None, reason="no C compiler on this machine")
def test_compiled_c_equals_the_vm():
    """The one implementation, compiled: predicts and updates of the augmented linear filter
    (the cubature set's merged centre, the simplex's general offsets) agree with the VM
    within the per-step contract (1e-12 relative)."""
    f, h = _linear_models(True)
    filters = [SquareRootUKF(f, h, sigma=SCHEMES[name], augmented=True, name=label)
               for name, label in (("simplex-w0=0.4", "simplex"), ("cubature", "cubature"))]
    lib = compile_functions([fun for u in filters for fun in (u.predict, u.update)],
                            "test_sigma_sets")
    rng = np.random.default_rng(2)
    x, S = rng.normal(size=4), _factor(rng, 4)
    sqQ, sqR = np.diag([0.3, 0.2]), np.linalg.cholesky(R_CV)
    for ukf in filters:
        for fun, args in ((ukf.predict, (x, S, [], sqQ)),
                          (ukf.update, (x, S, np.array([1.1, 0.3]), [], sqR))):
            vm, c = fun(*args), lib[fun.name()](*args)
            for a, b, out in zip(c, vm, fun.name_out(), strict=True):
                assert_step_close(np.asarray(a), np.asarray(b), f"{fun.name()} {out}")


# ----------------------------------------------------------------------------- settings
def _scenario(tmp_path, extra: str):
    text = (PROBLEMS / "estimate_dumbbell_fig6.toml").read_text()
    text = text.replace('problem = "', f'problem = "{PROBLEMS}/', 1)
    if "reference = " in text:
        text = text.replace('reference = "', f'reference = "{PROBLEMS}/', 1)
    path = tmp_path / "s.toml"
    path.write_text(text.replace("[filter]", "[filter]\n" + extra, 1))
    return path


@pytest.mark.parametrize(("extra", "message"), [
    ('sigma_points = "sphere"', "sigma_points = 'sphere' is not allowed; expected 'scaled', "
                                "'simplex' or 'cubature'"),
    ('sigma_points = "simplex"\nsimplex_w0 = 1.0', "simplex_w0 = 1.0 is not allowed"),
    ('sigma_points = "simplex"\nsimplex_w0 = -0.5', "simplex_w0 = -0.5 is not allowed"),
    ("simplex_w0 = 0.5", "sets the simplex set, not sigma_points = 'scaled'"),
    ('sigma_points = "cubature"\nalpha = 1.0', "alpha set the scaled sigma points"),
])
def test_bad_setting_is_a_problem_error_and_exit_2(extra, message, tmp_path, capsys):
    from tetherocp.cli import main

    path = _scenario(tmp_path, extra)
    with pytest.raises(ProblemError, match=message.replace("(", r"\(").replace(")", r"\)")):
        load_scenario(path)
    out = tmp_path / "r.h5"
    assert main(["estimate", str(path), "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not out.exists()


def test_setting_reaches_the_filter():
    from tetherocp.simulation import build_experiment

    base = load_scenario(PROBLEMS / "estimate_dumbbell_fig6.toml")
    assert base.filter.sigma_points == "scaled"
    for name, cls in (("simplex", SimplexSigmaPoints), ("cubature", CubatureSigmaPoints)):
        sc = base.with_value("filter.sigma_points", name)
        if name == "simplex":
            sc = sc.with_value("filter.simplex_w0", 0.25)
        ukf = build_experiment(sc).ukf
        assert isinstance(ukf.sigma, cls)
        assert 'sigma_points = "' + name + '"' in sc.text
    assert ukf.weights.count == 2 * ukf.L
