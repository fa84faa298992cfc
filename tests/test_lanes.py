"""Maps run two or four points at a time in generated C (:mod:`tetherocp.codegen.lanes`).

Oracles: the same library built without lanes (the scalar loop), which the two-lane form of
the portable build must equal bit for bit (same machine, same compiler, the same IEEE
operations per lane), and CasADi's virtual machine evaluating the same map, to the
per-step contract (:func:`tests.contract.assert_step_close`: another back end). The native
build's four lanes (fused multiply-adds, libmvec) are held to the contract against both,
and to the same bits from one call to the next.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from tests.contract import assert_same_bits, assert_step_close
from tetherocp.codegen import Build, compile_functions, find_compiler, lanes, target
from tetherocp.codegen.kernel import Kernel

COMMAND = find_compiler()
pytestmark = [pytest.mark.contract, pytest.mark.skipif(
    COMMAND is None or not lanes.cxx_available(tuple(COMMAND)),
    reason="no C compiler with C++ on this machine")]


def point_step(unsupported: bool = False) -> ca.Function:
    """An RK4 step of a pendulum-like model with every kind of operation lanes provide
    (or, with ``unsupported``, fabs, which they do not)."""
    x, p, e = ca.SX.sym("x", 3), ca.SX.sym("p", 2), ca.SX.sym("e", 2)

    def f(z):
        dx = ca.vertcat(z[1], -p[0] * ca.sin(z[0]) + e[0] * ca.cos(z[2]),
                        ca.exp(-z[2] ** 2) * ca.tanh(z[1]) + ca.sqrt(1 + z[0] ** 2)
                        - ca.atan2(z[1], 1 + z[2] ** 2) + (1 + z[1] ** 2) ** e[1] / 7
                        + 1e-3 * (ca.log(2 + ca.cos(z[0])) + ca.atan(z[1]) + ca.tan(0.1 * z[2])
                                  + ca.asin(0.5 * ca.sin(z[0])) - ca.acos(0.5 * ca.cos(z[1]))
                                  + ca.sinh(0.1 * z[2]) - ca.cosh(0.1 * z[0])
                                  + ca.floor(3 * z[1]) - ca.ceil(2 * z[2]) + (1 + z[0] ** 2) ** 1.5))
        return ca.fabs(dx) if unsupported else dx

    h = 0.01
    k1 = f(x)
    k2 = f(x + h / 2 * k1)
    k3 = f(x + h / 2 * k2)
    k4 = f(x + h * k3)
    out = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("pend_step", [x, p, e], [out, ca.sumsqr(out) * p[1]])


def graph(point: ca.Function, n: int, shared: list[int]) -> ca.Function:
    m = lanes.lane_map(point, n, shared)
    args = [ca.MX.sym(f"a{i}", point.size1_in(i), 1 if i in shared else n)
            for i in range(point.n_in())]
    return ca.Function(f"g{n}_{len(shared)}", args, [2.0 * o for o in m(*args)])


def inputs(point, n, shared, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.normal(size=(point.size1_in(i), 1 if i in shared else n))
            for i in range(point.n_in())]


def evaluate(f, args):
    return [np.asarray(o) for o in (Kernel(f)(*args) if f.n_out() > 1 else [Kernel(f)(*args)])]


def native_or_skip() -> Build:
    build = target.native_build(COMMAND)
    if build is None:
        pytest.skip("no native build on this machine (no -march=native or no AVX2)")
    return build


@pytest.mark.parametrize("n, shared", [(2, [1, 2]), (7, [1, 2]), (16, [2]), (9, [])])
def test_two_lanes_equal_the_vm_and_the_scalar_loop(cache, n, shared, monkeypatch):
    point = point_step()
    g = graph(point, n, shared)
    lib = compile_functions([g], name=f"lanes_{n}_{len(shared)}", build=Build.portable())
    assert "two per call of the lane kernel" in lib.source_path.read_text()
    assert lib.source_path.with_suffix(".cpp").is_file()
    monkeypatch.setattr(lanes, "cxx_available", lambda command: False)
    scalar = compile_functions([g], name=f"scalar_{n}_{len(shared)}", build=Build.portable())
    assert not scalar.source_path.with_suffix(".cpp").exists()
    for seed in range(5):
        args = inputs(point, n, shared, seed)
        want = evaluate(g, args)
        for got, s, w in zip(evaluate(lib[g.name()], args), evaluate(scalar[g.name()], args),
                             want, strict=True):
            assert_same_bits(got, s, "lanes vs scalar loop")
            assert_step_close(got, w, "lanes vs VM")


@pytest.mark.parametrize("n, shared", [(4, [1, 2]), (7, [1, 2]), (16, [2]), (9, [])])
def test_four_native_lanes_agree_with_the_vm_and_repeat_their_bits(cache, n, shared,
                                                                    monkeypatch):
    build = native_or_skip()
    point = point_step()
    g = graph(point, n, shared)
    lib = compile_functions([g], name=f"native_{n}_{len(shared)}", build=build)
    text = lib.source_path.read_text()
    assert "four per call of the lane kernel" in text
    cpp = lib.source_path.with_suffix(".cpp").read_text()
    assert lib.build.vector_math == target.vector_math_links(tuple(COMMAND))
    for name in lib.build.vector_math:  # every function that links comes from libmvec
        assert target.mvec_symbol(name) in cpp
    monkeypatch.setattr(lanes, "cxx_available", lambda command: False)
    scalar = compile_functions([g], name=f"native_scalar_{n}_{len(shared)}", build=build)
    for seed in range(5):
        args = inputs(point, n, shared, seed)
        want = evaluate(g, args)
        first = evaluate(lib[g.name()], args)
        for got, again, s, w in zip(first, evaluate(lib[g.name()], args),
                                    evaluate(scalar[g.name()], args), want, strict=True):
            assert_same_bits(got, again, "native lanes, called twice")
            assert_step_close(got, s, "native lanes vs the native scalar loop")
            assert_step_close(got, w, "native lanes vs VM")


def test_lane_header_takes_the_named_functions_from_libmvec():
    two = lanes.lane_header(2)
    assert "vector_size(16)" in two and "_ZGV" not in two
    four = lanes.lane_header(4, ("sin", "atan2"))
    assert "vector_size(32)" in four
    assert "TETHEROCP_VECTOR(sin, _ZGVdN4v_sin)" in four
    assert "TETHEROCP_VECTOR2(atan2, _ZGVdN4vv_atan2)" in four
    assert "TETHEROCP_LANEWISE(cos)" in four and "::F(a.v[3])" in four


def test_point_function_with_fabs_keeps_the_scalar_loop(cache):
    point = point_step(unsupported=True)
    g = graph(point, 5, [1, 2])
    lib = compile_functions([g], name="lanes_fabs")
    assert "lane kernel" not in lib.source_path.read_text()
    args = inputs(point, 5, [1, 2])
    for got, want in zip(evaluate(lib[g.name()], args), evaluate(g, args), strict=True):
        assert_step_close(got, want, "scalar loop vs VM")


def test_unmarked_map_keeps_the_scalar_loop(cache):
    point = point_step()
    x = ca.MX.sym("x", 3, 4)
    p, e = ca.MX.sym("p", 2), ca.MX.sym("e", 2)
    g = ca.Function("plain", [x, p, e], point.map("plain_map", "serial", 4, [1, 2], [])(x, p, e))
    lib = compile_functions([g], name="lanes_plain")
    assert "lane kernel" not in lib.source_path.read_text()


def test_maps_of_two_point_functions_of_one_name_stay_apart(cache):
    a, b = point_step(), point_step()
    x = ca.SX.sym("x", 3)
    other = ca.Function("pend_step", [x, ca.SX.sym("p", 2), ca.SX.sym("e", 2)],
                        [ca.cos(x), ca.sumsqr(x)])
    assert lanes.lane_map(a, 4, [1]).name() == lanes.lane_map(b, 4, [1]).name()
    assert lanes.lane_map(a, 4, [1]).name() != lanes.lane_map(other, 4, [1]).name()
    ga, go = graph(a, 4, [1, 2]), graph(other, 4, [1, 2])
    go = ca.Function("g_other", go.mx_in(), go.call(go.mx_in()))
    lib = compile_functions([ga, go], name="lanes_two", build=Build.portable())
    assert lib.source_path.read_text().count("two per call of the lane kernel") == 2
    for f, point in ((ga, a), (go, other)):
        args = inputs(point, 4, [1, 2])
        for got, want in zip(evaluate(lib[f.name()], args), evaluate(f, args), strict=True):
            assert_step_close(got, want, f.name())
