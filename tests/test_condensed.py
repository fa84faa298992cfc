"""Periodic orbits on K LGL segments: the condensed linear solve and the segmented Newton.

Oracles:
* the condensed solve against NumPy's dense LU of the same matrix, assembled here from
  the segmented differentiation matrix (backward-stable solvers of one system agree to
  cond(J) times round-off);
* the periodic solution of linear forced oscillators, known in closed form by harmonic
  balance, against the collocation's interpolation error bound;
* the paper's dumbbell orbit stored in ``solutions/`` (solved on the global polynomial),
  against the same orbit solved on segments.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest

import tetherocp
from tests.conftest import PROBLEMS, SOLUTIONS
from tests.contract import assert_converged_close
from tetherocp.cli import main
from tetherocp.collocation.condensed import JointCondensation
from tetherocp.collocation.segmented import segmented_lgl
from tetherocp.collocation.transcription import PeriodicCollocation
from tetherocp.periodic.orbit import collocation_for, load, solve
from tetherocp.problem import ProblemError

TWO_PI = 2.0 * np.pi
U = np.finfo(float).eps


def _dense_matrix(layout, a_blocks):
    """``kron(D_seg, I) - h blockdiag(A_k)``, built from the layout alone."""
    n, nx, _ = a_blocks.shape
    d = layout.periodic_differentiation().toarray()
    jac = np.kron(d, np.eye(nx))
    for i in range(n):
        jac[i * nx:(i + 1) * nx, i * nx:(i + 1) * nx] -= layout.scale * a_blocks[i]
    return jac


def _random_blocks(rng, n, nx, second_order):
    a = rng.standard_normal((n, nx, nx))
    if second_order:
        n2 = nx // 2
        a[:, :n2, :n2] = 0.0
        a[:, :n2, n2:] = np.eye(n2)
    return a


@pytest.mark.parametrize("second_order", [False, True])
@pytest.mark.parametrize("segments", [1, 3, 5])
def test_condensed_solve_equals_the_dense_lu(segments, second_order):
    rng = np.random.default_rng(7 + segments)
    nodes, nx = 30, 4
    layout = segmented_lgl(nodes, segments, TWO_PI)
    a = _random_blocks(rng, nodes, nx, second_order)
    b = rng.standard_normal((nodes * nx, 3))
    jac = _dense_matrix(layout, a)
    want = np.linalg.solve(jac, b)
    got = JointCondensation(layout.local.D, segments, layout.scale, nx,
                            second_order).factorize(a.copy())(b)
    # Both are backward-stable solves of one system: their difference is bounded by
    # cond(J) u ||x|| times a modest factor for the order (120) of the matrix.
    bound = 100 * np.linalg.cond(jac) * U * np.max(np.abs(want))
    assert np.max(np.abs(got - want)) <= bound
    # The factors serve a second right-hand side (chord steps) just as well.
    solver = JointCondensation(layout.local.D, segments, layout.scale, nx,
                               second_order).factorize(a.copy())
    b2 = rng.standard_normal((nodes * nx, 1))
    solver(b)
    assert np.max(np.abs(solver(b2) - np.linalg.solve(jac, b2))) <= bound * 10


def test_condensed_solve_of_non_finite_blocks_is_nan_not_an_exception():
    # The Newton iteration turns a NaN step into "Singular_Jacobian"; it must get one.
    layout = segmented_lgl(12, 3, TWO_PI)
    solver = JointCondensation(layout.local.D, 3, layout.scale, 2, False)
    out = solver.factorize(np.full((12, 2, 2), np.nan))(np.ones((24, 1)))
    assert out.shape == (24, 1) and not np.all(np.isfinite(out))


def _oscillator(first_order: bool):
    """A forced linear system with its closed-form periodic solution.

    Second order: q'' + 2 zeta q' + w^2 q = cos nu + 0.5 sin 2 nu, state [q, q'].
    First order: x' = A x + [cos nu, 0.5 sin 2 nu] with a full A (not second order).
    Returns the CasADi right-hand side, the exact solution x(nu) and max over the
    harmonics of |X_k| k^(P+1) for the bound.
    """
    x = ca.SX.sym("x", 2)
    nu = ca.SX.sym("nu")
    p = ca.SX.sym("p", 0)
    if first_order:
        a = np.array([[-0.3, 1.0], [-2.0, 0.1]])
        b = {1: np.array([1.0, 0.0]), 2: np.array([0.0, -0.5j])}  # cos = Re e^{i nu}
        forcing = ca.vertcat(ca.cos(nu), 0.5 * ca.sin(2 * nu))
        rhs = ca.Function("osc1", [x, nu, p], [ca.mtimes(ca.DM(a), x) + forcing])
    else:
        zeta, w = 0.1, 1.7
        a = np.array([[0.0, 1.0], [-w * w, -2.0 * zeta]])
        b = {1: np.array([0.0, 1.0]), 2: np.array([0.0, -0.5j])}
        rhs = ca.Function("osc2", [x, nu, p],
                          [ca.vertcat(x[1], -w * w * x[0] - 2 * zeta * x[1] + ca.cos(nu)
                                      + 0.5 * ca.sin(2 * nu))])
    # x = Re sum_k X_k e^{i k nu} with (i k I - A) X_k = B_k.
    amps = {k: np.linalg.solve(1j * k * np.eye(2) - a, bk) for k, bk in b.items()}

    def exact(nus):
        return sum(np.real(np.outer(np.exp(1j * k * nus), xk)) for k, xk in amps.items())

    return rhs, exact, amps


@pytest.mark.parametrize("first_order", [False, True])
def test_segmented_orbit_of_a_linear_oscillator_is_within_the_interpolation_bound(
        first_order):
    rhs, exact, amps = _oscillator(first_order)
    nodes, segments = 60, 5
    colloc = PeriodicCollocation(rhs, 2, nodes=nodes, segments=segments)
    assert colloc._second_order is not first_order
    res = colloc.solve(np.zeros(2))
    assert res.success and res.segments == segments
    assert colloc.last_solve_stats.get("condensed_factorizations", 0) >= 1
    p = nodes // segments
    half = TWO_PI / (2 * segments)
    # Remainder of degree-P interpolation on a segment: (h^(P+1) / (P+1)!) max |x^(P+1)|,
    # with |x^(P+1)| <= sum_k |X_k| k^(P+1). The collocation solution's error is that
    # times the scheme's stability constant (Lebesgue constant of LGL nodes ~ 2, times
    # the inverse damping of the periodic problem ~ 10): 100 bounds it.
    deriv = sum(np.max(np.abs(xk)) * k ** (p + 1) for k, xk in amps.items())
    bound = 100 * half ** (p + 1) / math.factorial(p + 1) * deriv
    assert 1e-14 < bound < 1e-5  # a bound that means something at this P
    err = np.max(np.abs(res.x - exact(res.nu)))
    assert err <= bound
    # Between the nodes the piecewise interpolant is as good.
    nus = np.linspace(0.0, TWO_PI, 397)
    assert np.max(np.abs(res.interpolate(nus) - exact(nus))) <= 10 * bound
    # The joints' rows, not imposed, measure the derivative jump: small, not zero.
    assert res.node0_defect <= 1e3 * bound


def test_every_back_end_reaches_the_same_segmented_root():
    rhs, _, _ = _oscillator(False)
    roots = {}
    for label, kwargs in (("condensed", {}),
                          ("dense", {"options": {"linear_solver": "dense"}}),
                          ("gmres", {"options": {"linear_solver": "gmres"}}),
                          ("ipopt", {"solver": "ipopt"})):
        colloc = PeriodicCollocation(rhs, 2, nodes=40, segments=4, **kwargs)
        res = colloc.solve(np.zeros(2))
        assert res.success, label
        roots[label] = res.x
    # One linear system, each solve converged to 1e-10 in the residual: the roots differ
    # by that times the conditioning of the collocation matrix (< 1e2 here).
    for label in ("dense", "gmres", "ipopt"):
        assert_converged_close(roots[label], roots["condensed"], 1e-8, label)
    # The same linear algebra up to the pivoting: the two LU paths agree to round-off.
    assert_converged_close(roots["dense"], roots["condensed"], 1e-12, "dense")


@pytest.mark.contract
@pytest.mark.parametrize("stem", ["dumbbell_i25_eps1.2_var", "dumbbell_i45_eps1.5"])
def test_dumbbell_on_segments_agrees_with_the_stored_global_orbit(tmp_path, stem):
    stored = load(SOLUTIONS / f"{stem}.h5")
    problem = tetherocp.load_problem(PROBLEMS / f"{stem}.toml")
    orbit = solve(problem, nodes=150, collocation_segments=5, stability=("collocation",))
    colloc = collocation_for(problem, 150, collocation_segments=5)
    assert colloc.last_solve_stats.get("condensed_factorizations", 0) >= 1
    assert orbit.collocation_segments == 5
    np.testing.assert_array_equal(orbit.tau, stored.tau)
    # Two discretisations of one orbit, each converged to 1e-10 with a periodicity error
    # below 1e-10: their difference is their discretisation errors (measured 3e-14 here,
    # 5e-10 on the 45 deg orbit) times the conditioning of the orbit (|mu| ~ 3). 1e-8 rad,
    # as for a fresh global solve against the file, catches any real change.
    assert_converged_close(orbit.x, stored.x, 1e-8, stem)
    mu = np.sort_complex(orbit.multipliers)
    mu_stored = np.sort_complex(stored.stability["collocation"].multipliers)
    assert_converged_close(mu, mu_stored, 1e-8, f"{stem}: multipliers")
    assert orbit.periodicity_error() < 1e-9
    out = orbit.save(tmp_path / "seg.h5")
    assert load(out).collocation_segments == 5
    assert load(SOLUTIONS / f"{stem}.h5").collocation_segments == 1  # older file: default


def test_segmented_solve_repeats_its_bits():
    problem = tetherocp.load_problem(PROBLEMS / "dumbbell_i25_eps1.2_var.toml")
    first = solve(problem, nodes=150, collocation_segments=5, stability=())
    again = solve(problem, nodes=150, collocation_segments=5, stability=())
    np.testing.assert_array_equal(first.x, again.x)


def test_bad_segments_are_refused_with_reasons(tmp_path, capsys):
    rhs, _, _ = _oscillator(False)
    with pytest.raises(ValueError, match="divisor"):
        PeriodicCollocation(rhs, 2, nodes=150, segments=7)
    with pytest.raises(ValueError, match="degree"):
        PeriodicCollocation(rhs, 2, nodes=20, segments=20)
    with pytest.raises(ValueError, match="needs a segmented"):
        PeriodicCollocation(rhs, 2, nodes=20, options={"linear_solver": "condensed"})
    seg = PeriodicCollocation(rhs, 2, nodes=20, segments=2)
    x = seg.solve(np.zeros(2)).x
    with pytest.raises(ValueError, match="global transcription"):
        seg.monodromy(x, method="global")
    assert np.all(np.isfinite(seg.monodromy(x)))
    problem = tetherocp.load_problem(PROBLEMS / "dumbbell_i25_eps1.2_var.toml")
    for k in (7, 0, 76, True, 2.5):
        with pytest.raises(ProblemError, match="collocation_segments"):
            solve(problem, nodes=150, collocation_segments=k, stability=())
    code = main(["periodic", str(PROBLEMS / "dumbbell_i25_eps1.2_var.toml"), "-o",
                 str(tmp_path / "o.h5"), "--collocation-segments", "7"])
    assert code == 2 and not (tmp_path / "o.h5").exists()
    assert "divisor of nodes = 150" in capsys.readouterr().err
