"""Legendre–Gauss–Lobatto nodes, weights, differentiation matrix, interpolation.

Round-off reasoning used for the tolerances: the LGL nodes near +-1 are O(1/N^2) apart
and each node carries an absolute error of about eps, so the entries of D (size up to
N(N+1)/4) have relative errors up to about eps N^2. Applied to data f, the error of D f
is therefore about C eps N^2 (||f|| + ||f'||) with a modest constant C; we allow C = 10,
i.e. 8.9e-11 at N = 200 (the required ~1e-10), and observe about 1/10 of that.
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.polynomial import legendre as leg

from tetherocp.collocation.lgl import (
    barycentric_interpolate,
    barycentric_weights,
    interpolation_matrix,
    lgl,
    lgl_barycentric_weights,
    lgl_diff_matrix,
    lgl_nodes,
    lgl_weights,
)

EPS = np.finfo(float).eps


@pytest.mark.parametrize("n", [2, 4, 8, 16, 32])
def test_nodes_match_numpy_roots_of_dP(n):
    # numpy's legroots (eigenvalues of a scaled companion matrix) is accurate to a few
    # eps for these moderate degrees; 1e-13 leaves a margin of ~50x over what we observe.
    tau = lgl_nodes(n)
    roots = np.sort(leg.Legendre.basis(n).deriv().roots().real)
    assert tau.shape == (n + 1,)
    np.testing.assert_allclose(tau[1:-1], roots, rtol=0, atol=1e-13)


@pytest.mark.parametrize("n", [1, 2, 7, 50, 151, 300])
def test_nodes_endpoints_symmetry_order(n):
    tau = lgl_nodes(n)
    assert tau[0] == -1.0 and tau[-1] == 1.0
    assert np.array_equal(tau, -tau[::-1])  # exactly symmetric by construction
    assert np.all(np.diff(tau) > 0)


@pytest.mark.parametrize("n", [10, 100, 300])
def test_nodes_are_roots_of_dP_to_roundoff(n):
    # (1 - x^2) P_N'(x) = N (P_{N-1} - x P_N): its value at the nodes, relative to the
    # size of the terms (|P| <= 1), must be round-off (the Newton iteration converged).
    tau = lgl_nodes(n)[1:-1]
    c = np.zeros(n + 1)
    c[n] = 1.0
    dp = leg.legval(tau, leg.legder(c))
    assert np.max(np.abs((1 - tau**2) * dp)) < 100 * n * EPS


@pytest.mark.parametrize("n", [3, 10, 64, 200])
def test_quadrature_exact_to_degree_2n_minus_1(n):
    tau = lgl_nodes(n)
    w = lgl_weights(tau)
    assert np.all(w > 0)
    assert abs(w.sum() - 2.0) < 1e-13
    # int P_k = 2 delta_k0 for every k <= 2N - 1 (Legendre basis: well conditioned).
    for k in range(1, 2 * n):
        c = np.zeros(k + 1)
        c[k] = 1.0
        assert abs(w @ leg.legval(tau, c)) < 1e-13, k
    # ... and not for degree 2N: sum w P_N^2 = 2/N instead of 2/(2N + 1). This shows the
    # check above can fail.
    c = np.zeros(n + 1)
    c[n] = 1.0
    assert w @ leg.legval(tau, c) ** 2 == pytest.approx(2.0 / n, rel=1e-12)


@pytest.mark.parametrize("n", [5, 20, 50, 100, 200])
def test_diff_matrix_exact_for_degree_le_n(n):
    g = lgl(n)
    tol_c = 10 * n**2 * EPS  # see module docstring
    rng = np.random.default_rng(n)
    cases = []
    for k in sorted({0, 1, 2, n // 2, n - 1, n}):
        c = np.zeros(k + 1)
        c[k] = 1.0
        cases.append(c)
    cases.append(rng.standard_normal(n + 1) / (1 + np.arange(n + 1)))  # random, degree N
    for c in cases:
        f = leg.legval(g.tau, c)
        df = leg.legval(g.tau, leg.legder(c)) if c.size > 1 else np.zeros_like(f)
        err = np.max(np.abs(g.D @ f - df))
        scale = np.max(np.abs(f)) + np.max(np.abs(df))
        assert err <= tol_c * scale, (c.size - 1, err / scale)
    # Degree N + 1 is not differentiated exactly: the test can fail.
    c = np.zeros(n + 2)
    c[n + 1] = 1.0
    err = np.max(np.abs(g.D @ leg.legval(g.tau, c) - leg.legval(g.tau, leg.legder(c))))
    assert err > 1.0


def test_diff_matrix_corners_and_constants():
    n = 40
    g = lgl(n)
    assert g.D[0, 0] == pytest.approx(-n * (n + 1) / 4, rel=1e-13)
    assert g.D[n, n] == pytest.approx(n * (n + 1) / 4, rel=1e-13)
    assert np.max(np.abs(g.D @ np.ones(n + 1))) < 1e-11  # negative sum trick
    # Centro-antisymmetry of the exact matrix, D[i, j] = -D[N - i, N - j].
    np.testing.assert_allclose(g.D, -g.D[::-1, ::-1], atol=1e-11 * n**2)


@settings(max_examples=25, deadline=None)
@given(n=st.integers(2, 120), data=st.data())
def test_diff_matrix_property(n, data):
    # Any polynomial of degree <= N in the Legendre basis is differentiated to round-off.
    deg = data.draw(st.integers(0, n))
    coef = np.array(data.draw(st.lists(st.floats(-1, 1), min_size=deg + 1, max_size=deg + 1)))
    tau = lgl_nodes(n)
    d = lgl_diff_matrix(tau)
    f = leg.legval(tau, coef)
    df = leg.legval(tau, leg.legder(coef)) if deg > 0 else np.zeros_like(f)
    scale = 1.0 + np.max(np.abs(f)) + np.max(np.abs(df))
    assert np.max(np.abs(d @ f - df)) <= 10 * n**2 * EPS * scale


@pytest.mark.parametrize("n", [10, 60, 200])
def test_barycentric_weights_closed_form_matches_generic(n):
    tau = lgl_nodes(n)
    a = lgl_barycentric_weights(tau)
    b = barycentric_weights(tau)  # log-sum product formula
    # Both scaled to max|w| = 1; agreement to ~n eps (each product has n factors).
    np.testing.assert_allclose(a, b, rtol=0, atol=1e3 * n * EPS)
    assert np.all(np.sign(a[1:]) == -np.sign(a[:-1]))  # alternating signs


def test_interpolation_reproduces_polynomials_vectorised():
    n = 40
    g = lgl(n)
    rng = np.random.default_rng(1)
    coef = rng.standard_normal((n + 1, 3)) / (1 + np.arange(n + 1))[:, None]
    values = np.stack([leg.legval(g.tau, coef[:, j]) for j in range(3)], axis=1)
    x = np.concatenate([rng.uniform(-1, 1, 200), g.tau[[0, 5, n]]])  # includes node hits
    exact = np.stack([leg.legval(x, coef[:, j]) for j in range(3)], axis=1)
    out = g.interpolate(values, x)
    assert out.shape == (x.size, 3)
    # The second barycentric formula is forward stable with LGL's small Lebesgue
    # constant: errors of a few eps times the data size.
    np.testing.assert_allclose(out, exact, rtol=0, atol=1e-13)
    # Exact node hits return the nodal value itself.
    np.testing.assert_array_equal(out[-3:], values[[0, 5, n]])
    # 1-D values give 1-D output; the matrix form agrees.
    one = barycentric_interpolate(g.tau, values[:, 0], x, g.bary)
    assert one.shape == (x.size,)
    np.testing.assert_allclose(interpolation_matrix(g.tau, x, g.bary) @ values[:, 0], one)


def test_interpolation_converges_spectrally_for_periodic_function():
    # f(nu) = exp(sin nu) on nu in [0, 2 pi] (tau = nu / pi - 1): entire, so the error of
    # polynomial interpolation on LGL nodes falls faster than any power of N.
    nu = np.linspace(0, 2 * np.pi, 1001)
    tau = nu / np.pi - 1
    errs = {}
    for n in (8, 16, 32, 64):
        g = lgl(n)
        f = np.exp(np.sin(np.pi * (g.tau + 1)))
        errs[n] = np.max(np.abs(g.interpolate(f, tau) - np.exp(np.sin(nu))))
    # Each doubling of N must gain far more than an algebraic rate would (>= 1e2 per
    # doubling until round-off), and N = 64 is at round-off.
    assert errs[16] < 1e-2 * errs[8]
    assert errs[32] < 1e-4 * errs[16]
    assert errs[64] < 1e-13
