"""Segmented LGL transcription (tetherocp.collocation.segmented) and its optimal-control use.

Oracles: on each segment the differentiation rows are exact for polynomials of degree
≤ P = M − 1 and the quadrature for degree ≤ 2P − 1 (LGL theory), here applied to
continuous periodic piecewise polynomials that vanish at the joints; K = 1 is the global
transcription's matrix and weights bit for bit; the interpolant reproduces the piecewise
polynomial. The optimum on K segments agrees with the global transcription's where both
are converged (an interior constant-current optimum, no path bounds), and its stored orbit,
interpolated onto the global nodes, is the fixed-law orbit of its own stored law.
"""

from __future__ import annotations

import numpy as np
import pytest

import tetherocp
from tests.conftest import PROBLEMS
from tetherocp.cli import main
from tetherocp.collocation.lgl import lgl
from tetherocp.collocation.segmented import segmented_lgl
from tetherocp.periodic.optimal import load_optimum, optimize, with_bounds

TWO_PI = 2.0 * np.pi


def _bubbles(grid, degree, rng):
    """A continuous, periodic piecewise polynomial of ``degree`` on each segment: on
    segment k, s (1 − s) r_k(s) in the local coordinate s ∈ [0, 1], r_k random of degree
    ``degree`` − 2, so every joint value is 0. Returns parts(ν, k) -> (value, d/dν)."""
    width = grid.period / grid.segments
    coef = rng.standard_normal((grid.segments, degree - 1))

    def parts(nu, k):
        a = k * width
        s = (nu - a) / width  # in [0, 1] on the segment: keeps the values O(1)
        r = np.polynomial.polynomial.Polynomial(coef[k])
        bubble = s * (1.0 - s)
        value = bubble * r(s)
        slope = ((1.0 - 2.0 * s) * r(s) + bubble * r.deriv()(s)) / width
        return value, slope

    return parts


def _at_rows(grid, fn):
    """fn(ν, k) at nodes 1..N, each node taken in the segment whose rows hold it."""
    return np.array([fn(grid.nu[i], (i - 1) // grid.degree) for i in range(1, grid.nodes + 1)])


@pytest.mark.parametrize("nodes, segments", [(30, 3), (48, 8), (150, 10), (40, 20)])
def test_differentiation_on_each_segment_is_exact_for_degree_p(nodes, segments):
    grid = segmented_lgl(nodes, segments)
    p = grid.degree
    d = grid.periodic_differentiation()
    for degree, exact in ((p, True), (p + 1, False)):
        parts = _bubbles(grid, degree, np.random.default_rng(nodes))
        values = _at_rows(grid, lambda v, k, f=parts: f(v, k)[0])
        slope = _at_rows(grid, lambda v, k, f=parts: f(v, k)[1])
        err = np.max(np.abs(d @ values / grid.scale - slope))
        # LGL differentiation of a degree-P polynomial is exact up to round-off, which
        # grows like eps P² / (segment half-width) relative to the values.
        tol = 50 * np.finfo(float).eps * p**2 / grid.scale * np.max(np.abs(values))
        if exact:
            assert err <= tol
        else:  # one degree more is not: the check can fail
            assert err > 1e3 * tol


def test_one_segment_is_the_global_transcription_bit_for_bit():
    n = 60
    grid, glob = segmented_lgl(n, 1), lgl(n)
    d = glob.D[1:, 1:].copy()
    d[:, -1] += glob.D[1:, 0]
    w = glob.weights[1:].copy()
    w[-1] += glob.weights[0]
    assert np.array_equal(grid.periodic_differentiation().toarray(), d)
    assert np.array_equal(grid.mean_weights(), 0.5 * w)
    assert np.array_equal(grid.nu, np.pi * (glob.tau + 1.0))
    assert grid.scale == np.pi


@pytest.mark.parametrize("nodes, segments", [(30, 3), (48, 8), (40, 20)])
def test_mean_weights_are_exact_to_degree_2p_minus_1(nodes, segments):
    from math import factorial

    grid = segmented_lgl(nodes, segments)
    p = grid.degree
    w = grid.mean_weights()
    assert w.sum() == pytest.approx(1.0, abs=1e-15)
    width = TWO_PI / segments
    # s^j (1 − s)^(2P − 1 − j) in the local coordinate s ∈ [0, 1] of every segment: a
    # continuous periodic piecewise polynomial of degree 2P − 1 (0 < j < 2P − 1) whose
    # mean is the Beta function B(j + 1, 2P − j) = j! (2P − 1 − j)! / (2P)!.
    for j in (1, p, 2 * p - 2):
        f = _at_rows(grid, lambda v, k, j=j: ((v - k * width) / width) ** j
                     * (1 - (v - k * width) / width) ** (2 * p - 1 - j))
        exact = factorial(j) * factorial(2 * p - 1 - j) / factorial(2 * p)
        assert w @ f == pytest.approx(exact, rel=1e-12)


def test_interpolation_reproduces_the_piecewise_polynomial():
    grid = segmented_lgl(48, 8)
    parts = _bubbles(grid, grid.degree, np.random.default_rng(1))
    width = TWO_PI / 8
    values = np.concatenate([[0.0], _at_rows(grid, lambda v, k: parts(v, k)[0])])
    nu = np.random.default_rng(2).uniform(0, TWO_PI, 200)
    expect = np.array([parts(v, int(v // width))[0] for v in nu])
    np.testing.assert_allclose(grid.interpolate(values, nu), expect, rtol=0, atol=1e-13)
    # At the nodes shifted by a period (ν + 2π − 2π is ν to round-off) it returns the
    # nodal values.
    np.testing.assert_allclose(grid.interpolate(values, grid.nu + TWO_PI), values, atol=1e-14)


def test_bad_segment_counts_are_refused():
    with pytest.raises(ValueError, match="divisor"):
        segmented_lgl(50, 3)
    with pytest.raises(ValueError, match="degree"):
        segmented_lgl(50, 50)


# --------------------------------------------------------------------------- the NLP
DUMBBELL = (PROBLEMS / "optimize_dumbbell_drag.toml").read_text(encoding="utf-8")


def _problem(optimize_table: str, current: str | None = None):
    head = DUMBBELL.split("[optimize]")[0]
    if current is not None:
        head = head.split("[current]")[0] + "[current]\n" + current + "\n"
    return tetherocp.parse_problem(head + "[optimize]\n" + optimize_table + "\n")


@pytest.mark.slow
def test_segmented_optimum_agrees_with_the_global_where_both_are_converged():
    # An interior constant-current optimum without path bounds: the two transcriptions
    # differ only in their discretisation error. At N = 120 with P = 20 both are
    # converged to about 1e-11 (the global N = 240 optimum agrees with both to that).
    problem = _problem('objective = "drag"\nharmonics = 0\nnodes = 120',
                       current='law = "constant"\nmean_eps = 1.0\nmax_eps = 2.0')
    glob = optimize(problem, stability=()).optimum
    seg = optimize(with_bounds(problem, segments=6), stability=()).optimum
    assert seg.segments == 6 and glob.segments == 1
    assert seg.objective_value == pytest.approx(glob.objective_value, rel=1e-9)
    assert seg.mean_current_A == pytest.approx(glob.mean_current_A, rel=1e-9)


@pytest.fixture(scope="module")
def bounded_pair():
    problem = _problem('objective = "drag"\nharmonics = 4\nnodes = 120\ntheta_max_deg = 25.0\n'
                       'phi_max_deg = 25.0')
    glob = optimize(problem, stability=())
    seg = optimize(with_bounds(problem, segments=4), guess=glob)
    return glob, seg


@pytest.mark.slow
def test_segmented_optimum_with_active_bounds_is_the_global_one_to_the_node_placement(
        bounded_pair):
    glob, seg = bounded_pair
    # The angle bounds hold at each NLP's own nodes, which differ: between the nodes the
    # orbit may exceed a bound by O(Δν²) (about 0.01 deg here), which moves this
    # constrained optimum by a few 1e-4 of itself.
    assert seg.optimum.objective_value == pytest.approx(glob.optimum.objective_value, rel=1e-3)
    assert max(seg.amplitudes_deg().values()) <= 25.0 + 0.05


@pytest.mark.slow
def test_stored_segmented_orbit_is_the_fixed_law_orbit_of_its_law(bounded_pair, tmp_path):
    _, seg = bounded_pair
    # On the global nodes (interpolated), with Floquet multipliers from both methods.
    assert seg.nodes == 121 and set(seg.stability) == {"collocation", "integration"}
    np.testing.assert_allclose(seg.nu, np.pi * (lgl(120).tau + 1.0))
    path = seg.save(tmp_path / "seg.h5")
    loaded = load_optimum(path)
    assert loaded.optimum.segments == 4
    np.testing.assert_array_equal(loaded.optimum.nlp_nu, seg.optimum.nlp_nu)
    fixed = tetherocp.periodic.solve(tetherocp.parse_problem(loaded.problem.text), nodes=120,
                                     guess=loaded)
    # The interpolation from 4 segments of degree 30 onto the global nodes loses about
    # 1e-9 rad; the multipliers (|μ| about 2) follow to 1e-6.
    np.testing.assert_allclose(loaded.x, fixed.x, rtol=0, atol=1e-7)
    for method in ("collocation", "integration"):
        np.testing.assert_allclose(np.abs(loaded.stability[method].multipliers),
                                   np.abs(fixed.stability[method].multipliers), atol=1e-6)


@pytest.mark.parametrize("table", ['objective = "drag"\nnodes = 100\nsegments = 3',
                                   'objective = "drag"\nnodes = 100\nsegments = 0'])
def test_segments_that_do_not_divide_the_nodes_exit_2_naming_the_key(tmp_path, capsys, table):
    src = tmp_path / "bad.toml"
    src.write_text(DUMBBELL.split("[optimize]")[0] + "[optimize]\n" + table + "\n",
                   encoding="utf-8")
    out = tmp_path / "out.h5"
    assert main(["optimize", str(src), "-o", str(out)]) == 2
    assert "segments" in capsys.readouterr().err
    assert not out.exists()


def test_a_node_override_that_segments_do_not_divide_is_refused():
    problem = _problem('objective = "drag"\nnodes = 100\nsegments = 5')
    with pytest.raises(tetherocp.ProblemError, match="segments"):
        optimize(problem, nodes=101)
