"""Solves from rest in the model-agnostic core (tetherocp.collocation.start).

Oracles that do not depend on the implementation: a polynomial of degree at most M is its
own degree-M interpolant, so the prolongation reproduces it at any nodes; the forced damped
linear oscillator y'' + 2 zeta y' + w2 y = a cos(nu) has the 2 pi-periodic solution
y = A cos(nu) + B sin(nu) with A = a (w2 - 1) / D, B = 2 zeta a / D,
D = (w2 - 1)^2 + 4 zeta^2, linear in the forcing amplitude a.
"""

import casadi as ca
import numpy as np
import pytest

from tetherocp.collocation import PeriodicCollocation
from tetherocp.collocation.start import (
    COARSE_NODES,
    forcing_homotopy,
    prolongation,
    solve_from_rest,
)

ZETA = 0.1
#: p = [a, w2]: the forcing amplitude, then the stiffness, which is no forcing (the
#: homotopy must leave it alone: scaled with a, the orbit would be another one).
P = np.array([0.5, 3.0])
FORCING = (0,)


def oscillator() -> ca.Function:
    x, nu, p = ca.SX.sym("x", 2), ca.SX.sym("nu"), ca.SX.sym("p", 2)
    xdot = ca.vertcat(x[1], -2 * ZETA * x[1] - p[1] * x[0] + p[0] * ca.cos(nu))
    return ca.Function("damped_oscillator", [x, nu, p], [xdot])


def exact(nu, a, w2):
    d = (w2 - 1.0) ** 2 + 4 * ZETA**2
    amp_cos, amp_sin = a * (w2 - 1.0) / d, 2 * ZETA * a / d
    return np.stack([amp_cos * np.cos(nu) + amp_sin * np.sin(nu),
                     -amp_cos * np.sin(nu) + amp_sin * np.cos(nu)], axis=-1)


_CACHE: dict[int, PeriodicCollocation] = {}


def collocation(nodes: int) -> PeriodicCollocation:
    """The oscillator's transcription of degree ``nodes``, built once (as a caller caches)."""
    if nodes not in _CACHE:
        _CACHE[nodes] = PeriodicCollocation(oscillator(), 2, nodes=nodes, n_param=2,
                                            backend="vm")
    return _CACHE[nodes]


def test_prolongation_is_exact_for_polynomials_of_the_coarse_degree():
    coarse, fine = collocation(12), collocation(40)
    rng = np.random.default_rng(3)
    # Degree 12 with equal values at tau = -1 and 1, as the nodes of a periodic orbit
    # have: the last fine node (nu = T) wraps onto the first coarse one (nu = 0).
    coeffs = rng.standard_normal((11, 2))

    def values(tau):
        return (1.0 - tau**2)[:, None] * np.polynomial.polynomial.polyval(tau, coeffs).T + 0.3

    got = prolongation(coarse, fine) @ values(coarse.grid.tau)
    # Barycentric interpolation at these degrees is accurate to a few eps times the
    # Lebesgue constant (< 3 for 13 LGL nodes) and the values are O(1): 1e-13.
    np.testing.assert_allclose(got, values(fine.grid.tau), rtol=0, atol=1e-13)


def test_the_forcing_homotopy_follows_the_closed_form_orbit_and_keeps_the_rest_of_p():
    colloc = collocation(30)
    steps = list(forcing_homotopy(colloc, P, FORCING, 4))
    assert [s for s, _ in steps] == pytest.approx([0.25, 0.5, 0.75, 1.0])
    for s, result in steps:
        assert result.success, (s, result.status)
        # cos(nu) is resolved at N = 30 to round-off; Newton stops at a max-norm residual
        # of 1e-10 on a Jacobian of modest condition: 1e-9 with room.
        np.testing.assert_allclose(result.x, exact(colloc.nu, s * P[0], P[1]), rtol=0,
                                   atol=1e-9)


def test_no_homotopy_steps_give_no_solve():
    assert list(forcing_homotopy(collocation(30), P, FORCING, 0)) == []


def test_a_solve_from_rest_above_the_coarse_degree_reaches_the_closed_form_orbit():
    nodes = COARSE_NODES + 20
    result, iterations = solve_from_rest(collocation, nodes, P, FORCING)
    assert result.success and result.x.shape == (nodes + 1, 2)
    # The coarse start ran too (its grid is built and its steps counted).
    assert COARSE_NODES in _CACHE and iterations > result.iterations
    np.testing.assert_allclose(result.x, exact(collocation(nodes).nu, *P), rtol=0, atol=1e-9)
