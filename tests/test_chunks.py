"""How the loop's chunk Functions are built: nested ``mapaccum``, forms, the reference law.

Oracles: CasADi's own flat ``mapaccum`` and ``map`` of the same Function (the nested and
blocked constructions must call the same operations in the same order, so the numbers
agree bit for bit).
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from tetherocp.simulation import chunks
from tetherocp.simulation.loop import _law_at


def _step() -> ca.Function:
    """A step with a vector and a matrix accumulator, a per-step input and outputs."""
    x, m = ca.MX.sym("x", 3), ca.MX.sym("m", 2, 2)
    u, q = ca.MX.sym("u", 2), ca.MX.sym("q", 2, 2)
    x_next = ca.sin(x) + ca.vertcat(u, u[0] * u[1]) / (1.0 + ca.sumsqr(x))
    m_next = q @ m @ q.T / ca.trace(m) + ca.diag(u)
    return ca.Function("step", [x, m, u, q], [x_next, m_next, ca.cos(x[0]) * u, ca.det(m)])


@pytest.mark.parametrize("steps", [1, 7, 30, 250, 1000])
def test_nested_mapaccum_equals_flat(steps, monkeypatch):
    monkeypatch.setattr(chunks, "INNER_STEPS", 5)  # several levels for the longer chains
    step = _step()
    nested = chunks._nested_mapaccum(step, "nested", steps, 2)
    flat = step.mapaccum("flat", steps, 2)
    rng = np.random.default_rng(steps)
    args = [rng.normal(size=3), np.eye(2) + 0.1 * rng.normal(size=(2, 2)),
            rng.normal(size=(2, steps)), np.tile(0.9 * np.eye(2), (1, steps))]
    got, want = nested(*args), flat(*args)
    assert [o.shape for o in got] == [o.shape for o in want]
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(np.asarray(g), np.asarray(w))


def test_forms_are_the_structured_functions_halves():
    from tests.conftest import PROBLEMS
    from tetherocp.codegen import StructuredFunction
    from tetherocp.scenario import load_scenario
    from tetherocp.simulation import build_experiment

    exp = build_experiment(load_scenario(PROBLEMS / "estimate_dumbbell_fig6.toml")
                           .with_value("run.orbits", 0.01))
    both = chunks.filter_steps_function(exp, 20)
    vm = chunks.filter_steps_function(exp, 20, forms="vm")
    c = chunks.filter_steps_function(exp, 20, forms="c")
    assert isinstance(both, StructuredFunction) and not isinstance(vm, StructuredFunction)
    assert vm.name() == c.name() == both.name()
    assert str(vm) == str(ca.Function(both)) and str(c) == str(both.codegen_form)
    with pytest.raises(ValueError, match="forms"):
        chunks.filter_steps_function(exp, 20, forms="gpu")


def test_law_in_blocks_equals_one_map(monkeypatch):
    nu = ca.SX.sym("nu")
    law = ca.Function("law", [nu], [4.0 + 0.5 * ca.sin(2 * nu) - 0.1 * ca.cos(3 * nu)])
    nus = np.arange(1001) * 0.0123
    want = np.asarray(law.map(nus.size)(nus[None, :])).ravel()
    for block in (1, 64, 1000, 5000):
        monkeypatch.setattr("tetherocp.simulation.loop.LAW_BLOCK", block)
        np.testing.assert_array_equal(_law_at(law, nus), want)
