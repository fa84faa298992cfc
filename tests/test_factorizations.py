"""Unit tests of the symbolic square-root linear algebra (tetherocp.estimation.factorizations).

Every routine is compiled once per size into a casadi.Function and compared with NumPy on
hypothesis-generated matrices. Matrices are drawn from a seed plus a conditioning
parameter, so that each example has a known condition number and the tolerances can be
stated in terms of it.
"""

from __future__ import annotations

import functools

import casadi as ca
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from tetherocp.estimation.factorizations import (
    chol,
    cholupdate,
    cholupdate_columns,
    solve_lower,
    solve_lower_t,
    tria,
)

EPS = np.finfo(float).eps
SETTINGS = settings(max_examples=60, deadline=None)
sizes = st.integers(min_value=1, max_value=6)
seeds = st.integers(min_value=0, max_value=2**32 - 1)


def spd(rng, n, cond=1e3):
    """Random SPD matrix with eigenvalues log-spaced in [1/cond, 1] (so ||P||_2 = 1)."""
    Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    return (Q * np.logspace(-np.log10(cond), 0, n)) @ Q.T


@functools.cache
def f_update(n, w):
    S, x = ca.SX.sym("S", n, n), ca.SX.sym("x", n)
    return ca.Function("cu", [S, x], list(cholupdate(S, x, w)))


@functools.cache
def f_tria(n, m):
    A = ca.SX.sym("A", n, m)
    return ca.Function("tria", [A], [tria(A)])


@functools.cache
def f_chol(n):
    P = ca.SX.sym("P", n, n)
    return ca.Function("chol", [P], list(chol(P)))


def evaluate(fun, *args):
    """Numeric outputs of ``fun`` as numpy arrays (flags as 1x1 arrays: use ``.item()``)."""
    out = fun(*args)
    out = out if isinstance(out, tuple) else (out,)
    return tuple(o.full() for o in out)


def assert_lower_positive(L):
    assert np.all(np.isfinite(L))
    np.testing.assert_array_equal(np.triu(L, 1), 0.0)
    assert np.all(np.diag(L) >= 0)


# ------------------------------------------------------------------------ cholupdate
@SETTINGS
@given(n=sizes, seed=seeds, scale=st.floats(1e-3, 1e3))
def test_update_matches_numpy(n, seed, scale):
    rng = np.random.default_rng(seed)
    P = spd(rng, n)
    x = scale * rng.normal(size=n)
    L, ok = evaluate(f_update(n, 1.0), np.linalg.cholesky(P), x)
    M = P + np.outer(x, x)
    assert ok.item() == 1.0
    assert_lower_positive(L)
    # Givens rotations are backward stable: reconstruction error ~ n eps ||M||; 100 n eps
    # leaves room for the O(n) rotations applied to every entry
    assert np.abs(L @ L.T - M).max() <= 100 * n * EPS * np.linalg.norm(M, 2)
    # forward error against LAPACK's factor: bounded by cond(M) times the above
    cond = np.linalg.cond(M)
    np.testing.assert_allclose(
        L, np.linalg.cholesky(M), rtol=0, atol=100 * n * EPS * cond * np.sqrt(np.linalg.norm(M, 2))
    )


@SETTINGS
@given(n=sizes, seed=seeds, t=st.floats(0.0, 3.0))
def test_downdate_matches_numpy_or_flags(n, seed, t):
    """x is scaled so that x^T P^-1 x = t: P - x x^T is PD iff t < 1 (Sylvester)."""
    rng = np.random.default_rng(seed)
    P = spd(rng, n, cond=100.0)
    d = rng.normal(size=n)
    x = d * np.sqrt(t / (d @ np.linalg.solve(P, d)))
    assume(abs(t - 1.0) > 1e-3)  # within 1e-3 of singular: either answer is legitimate
    L, ok = evaluate(f_update(n, -1.0), np.linalg.cholesky(P), x)
    assert np.all(np.isfinite(L))  # never NaN/inf, even when it fails
    if t < 1.0:
        M = P - np.outer(x, x)
        assert ok.item() == 1.0
        assert_lower_positive(L)
        # hyperbolic rotations amplify rounding by up to 1/(1 - t) (the growth of the
        # rotation's cosh); 1e3 n eps / (1 - t) is that bound with a generous constant
        assert np.abs(L @ L.T - M).max() <= 1e3 * n * EPS / (1.0 - t)
    else:
        assert ok.item() == 0.0


def test_update_weight_scales_vector():
    rng = np.random.default_rng(0)
    P = spd(rng, 4, cond=10.0)
    x = rng.normal(size=4)
    x *= np.sqrt(0.5 / 0.3 / (x @ np.linalg.solve(P, x)))  # 0.3 x^T P^-1 x = 0.5: PD downdate
    for w in (2.5, -0.3):
        L, ok = evaluate(f_update(4, w), np.linalg.cholesky(P), x)
        assert ok.item() == 1.0
        # exactness of one well-conditioned update: rounding only
        np.testing.assert_allclose(L @ L.T, P + w * np.outer(x, x), rtol=0, atol=1e-14)


def test_update_of_zero_and_singular_factors():
    """Zero pivots with zero x_k must rotate by the identity, not lose x (guarded 0/0)."""
    x = np.array([0.0, 2.0, -1.0])
    L, ok = evaluate(f_update(3, 1.0), np.zeros((3, 3)), x)
    assert ok.item() == 1.0 and np.all(np.isfinite(L))
    np.testing.assert_allclose(L @ L.T, np.outer(x, x), rtol=0, atol=1e-15)  # exact inputs
    # downdate of a singular factor cannot stay positive definite: flagged, finite
    L, ok = evaluate(f_update(3, -1.0), np.diag([1.0, 0.0, 1.0]), np.array([0.1, 0.1, 0.1]))
    assert ok.item() == 0.0 and np.all(np.isfinite(L))


def test_cholupdate_columns_sequence():
    rng = np.random.default_rng(1)
    P = spd(rng, 5, cond=10.0)
    U = 0.05 * rng.normal(size=(5, 3))
    S, Us = ca.SX.sym("S", 5, 5), ca.SX.sym("U", 5, 3)
    F = ca.Function("cc", [S, Us], list(cholupdate_columns(S, Us, -1.0)))
    L, ok = evaluate(F, np.linalg.cholesky(P), U)
    M = P - U @ U.T
    assert np.linalg.eigvalsh(M).min() > 0.01  # the test case is a valid downdate
    assert np.linalg.eigvalsh(P - 1e4 * U @ U.T).min() < -1.0  # and 100 U is not
    assert ok.item() == 1.0
    np.testing.assert_allclose(L @ L.T, M, rtol=0, atol=1e-13)  # cond ~ 1e2, 3 downdates
    L, ok = evaluate(F, np.linalg.cholesky(P), 100 * U)
    assert ok.item() == 0.0 and np.all(np.isfinite(L))


# ------------------------------------------------------------------------------ tria
@SETTINGS
@given(n=sizes, m=st.integers(1, 15), seed=seeds)
def test_tria_is_lower_factor_of_gram_matrix(n, m, seed):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, m)) * rng.uniform(0.1, 10.0)
    A[:, rng.integers(m)] = 0.0  # a zero column: the reflection must be skipped, not NaN
    (L,) = evaluate(f_tria(n, m), A)
    assert_lower_positive(L)
    G = A @ A.T
    # Householder QR is backward stable: ||R^T R - A A^T|| ~ (m + n) eps ||A||^2
    assert np.abs(L @ L.T - G).max() <= 50 * (m + n) * EPS * np.linalg.norm(A, 2) ** 2
    if m > n and np.linalg.matrix_rank(A) == n:
        cond = np.linalg.cond(G)
        assume(cond < 1e8)
        # forward error against LAPACK Cholesky of the Gram matrix: up to cond(G) times
        # the backward error (the Gram matrix squares A's condition)
        np.testing.assert_allclose(
            L, np.linalg.cholesky(G), rtol=0, atol=50 * (m + n) * EPS * cond * np.linalg.norm(A, 2)
        )


def test_tria_rank_deficient_is_finite():
    A = np.zeros((3, 4))
    A[:, 1] = [1.0, 2.0, 3.0]
    (L,) = evaluate(f_tria(3, 4), A)
    assert_lower_positive(L)
    np.testing.assert_allclose(L @ L.T, A @ A.T, rtol=0, atol=1e-14)  # rank one, exact data


# ------------------------------------------------------------------------------ chol
@SETTINGS
@given(n=sizes, seed=seeds, logcond=st.floats(0.0, 8.0))
def test_chol_matches_numpy_on_spd(n, seed, logcond):
    P = spd(np.random.default_rng(seed), n, cond=10.0**logcond)
    L, ok = evaluate(f_chol(n), P)
    assert ok.item() == 1.0  # smallest pivot >= lambda_min = 1e-8 >> 1e-12 * P_jj
    assert_lower_positive(L)
    # same algorithm as LAPACK up to operation order: componentwise ~ n eps ||P|| / pivot
    np.testing.assert_allclose(L, np.linalg.cholesky(P), rtol=0, atol=100 * n * EPS * 10.0 ** (logcond / 2))


@SETTINGS
@given(n=st.integers(2, 6), seed=seeds, neg=st.floats(1e-6, 10.0))
def test_chol_flags_indefinite_with_diagonal_jitter_only(n, seed, neg):
    rng = np.random.default_rng(seed)
    Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    ev = np.r_[-neg, rng.uniform(0.1, 1.0, n - 1)]
    P = (Q * ev) @ Q.T
    L, ok = evaluate(f_chol(n), P)
    assert ok.item() == 0.0
    assert np.all(np.isfinite(L)) and np.all(np.diag(L) > 0)
    E = L @ L.T - P
    # modifying pivots only changes diagonal entries: E is diagonal and non-negative up
    # to rounding of the products of L, whose entries are bounded: by beta = sqrt(max |P_ij|)
    # below the diagonal, by n beta on it (1e-12 allows for rounding of the bound)
    beta2 = np.abs(P).max()
    assert np.abs(np.tril(L, -1)).max() <= np.sqrt(beta2) * (1 + 1e-12)
    assert np.abs(L).max() <= n * np.sqrt(beta2) * (1 + 1e-12)
    scale = n**2 * beta2
    off = E - np.diag(np.diag(E))
    assert np.abs(off).max() <= 1e2 * n * EPS * scale
    assert np.diag(E).min() >= -1e2 * n * EPS * scale


# --------------------------------------------------------------------------- solves
@pytest.mark.parametrize("n,q", [(1, 1), (4, 2), (6, 6)])
def test_triangular_solves(n, q):
    rng = np.random.default_rng(n)
    L = np.linalg.cholesky(spd(rng, n, cond=1e2))
    B = rng.normal(size=(n, q))
    Ls, Bs = ca.SX.sym("L", n, n), ca.SX.sym("B", n, q)
    F = ca.Function("sol", [Ls, Bs], [solve_lower(Ls, Bs), solve_lower_t(Ls, Bs)])
    X1, X2 = evaluate(F, L, B)
    # cond(L) ~ 10: residuals of substitution are a few eps; 1e-13 is generous
    np.testing.assert_allclose(L @ X1, B, rtol=0, atol=1e-13)
    np.testing.assert_allclose(L.T @ X2, B, rtol=0, atol=1e-13)


# ------------------------------------------------------------------- structured forms
def _mx_and_sx(build, shapes):
    """The same routine as an MX graph of kernels and as SX expressions (inlined)."""
    mx = [ca.MX.sym(f"a{i}", *s) for i, s in enumerate(shapes)]
    sx = [ca.SX.sym(f"a{i}", *s) for i, s in enumerate(shapes)]
    return ca.Function("mx", mx, list(build(*mx))), ca.Function("sx", sx, list(build(*sx)))


@pytest.mark.parametrize("n,m", [(1, 1), (3, 2), (4, 9), (6, 13)])
def test_structured_forms_are_bit_identical(n, m):
    """MX input builds the loop-structured graph; SX input inlines the same kernels.

    Both must perform the same operations: equal to the last bit (finite data).
    """
    rng = np.random.default_rng(10 * n + m)
    A = rng.normal(size=(n, m))
    P = spd(rng, n, cond=1e4)
    L = np.linalg.cholesky(P)
    U = 0.1 * rng.normal(size=(n, 3))
    cases = [
        (lambda a: (tria(a),), [(n, m)], [A]),
        (lambda a: chol(a), [(n, n)], [P]),
        (lambda a: chol(a), [(n, n)], [P - 2 * np.eye(n)]),  # indefinite: modified pivots
        (lambda s, x: cholupdate(s, x, 0.7), [(n, n), (n, 1)], [L, U[:, 0]]),
        (lambda s, x: cholupdate(s, x, -1.3), [(n, n), (n, 1)], [L, U[:, 0]]),
        (lambda s, u: cholupdate_columns(s, u, -1.0), [(n, n), (n, 3)], [L, U]),
        (lambda s, u: cholupdate_columns(s, u, 2.0), [(n, n), (n, 3)], [L, U]),
    ]
    for build, shapes, args in cases:
        f_mx, f_sx = _mx_and_sx(build, shapes)
        for a, b in zip(evaluate(f_mx, *args), evaluate(f_sx, *args), strict=True):
            np.testing.assert_array_equal(a, b)


def test_sequence_of_downdates_equals_one_at_a_time():
    """cholupdate_columns rotates all columns per pivot: the same arithmetic as q
    successive rank-1 downdates (each rotation sees the same operands)."""
    rng = np.random.default_rng(2)
    P = spd(rng, 6, cond=10.0)
    U = 0.05 * rng.normal(size=(6, 4))
    L1, ok1 = evaluate(_mx_and_sx(lambda s, u: cholupdate_columns(s, u, -1.0),
                                  [(6, 6), (6, 4)])[0], np.linalg.cholesky(P), U)
    L2 = np.linalg.cholesky(P)
    for j in range(4):
        L2, ok = evaluate(f_update(6, -1.0), L2, U[:, j])
        assert ok.item() == 1.0
    np.testing.assert_array_equal(L1, L2)
    assert ok1.item() == 1.0
