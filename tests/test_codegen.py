"""Tests of the compile-and-cache back end (tetherocp.codegen).

The oracle for every compiled Function is the same Function run in CasADi's virtual
machine: both execute the same sequence of IEEE operations (no -ffast-math, no
reassociation), so results agree to rounding. They are compared by the suite's per-step
contract (:func:`tests.contract.assert_step_close`, 1e-12 relative), which leaves room for a
compiler that contracts a*b+c into an FMA and for another libm.
"""

from __future__ import annotations

import multiprocessing
import os
import stat
import warnings

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.contract import STEP_RTOL, assert_step_close
from tetherocp.codegen import (
    DEFAULT_BACKEND,
    Backend,
    CacheError,
    CodegenError,
    CompiledLibrary,
    CompilerError,
    CompilerUnavailable,
    StructuredFunction,
    cache_dir,
    codegen_form,
    compile_functions,
    compiled,
    expand_exactly,
    find_compiler,
    select,
)

pytestmark = [pytest.mark.contract,
              pytest.mark.skipif(find_compiler() is None, reason="no C compiler on this machine")]


# --------------------------------------------------------------------------- test Functions


def multi_io() -> ca.Function:
    """Several inputs and outputs of different shapes, including a matrix output."""
    x = ca.SX.sym("x", 3)
    y = ca.SX.sym("y")
    p = ca.SX.sym("p", 2, 2)
    a = ca.sin(x) * y + ca.exp(-(x**2)) * ca.cos(3 * y)
    b = ca.sumsqr(x) / (1 + y**2) + ca.atan2(x[1], x[0])
    c = ca.mtimes(p, p.T) + ca.log1p(y**2) * ca.DM.eye(2)
    return ca.Function("multi_io", [x, y, p], [a, b, c], ["x", "y", "p"], ["a", "b", "c"])


def matrix_valued() -> ca.Function:
    """Dense and sparse (lower-triangular) matrix outputs of a vector input."""
    x = ca.SX.sym("x", 4)
    outer = ca.mtimes(x, x.T) + ca.diag(ca.cosh(x))
    lower = ca.tril(outer * ca.tanh(x[0]))
    return ca.Function("matrix_valued", [x], [outer, lower], ["x"], ["outer", "lower"])


def piecewise() -> ca.Function:
    """SX with nested if_else (both branches are computed; the condition selects)."""
    x = ca.SX.sym("x")
    y = ca.SX.sym("y")
    inner = ca.if_else(y > x, ca.sqrt(ca.fabs(y - x)), (x - y) ** 3)
    out = ca.if_else(x < -1, -(x**2), ca.if_else(x < 1, inner, ca.log(x) + ca.fmin(x, y)))
    return ca.Function("piecewise", [x, y], [out, ca.sign(x - y) * ca.fmax(x, y)], ["x", "y"], ["v", "w"])


def _oscillator() -> ca.Function:
    x = ca.SX.sym("x", 2)
    k = ca.SX.sym("k")
    xdot = ca.vertcat(x[1], -k * ca.sin(x[0]) - 0.1 * x[1] ** 3)
    return ca.Function("osc_rhs", [x, k], [xdot], ["x", "k"], ["xdot"])


def rk4_of(rhs: ca.Function, name: str) -> ca.Function:
    x = ca.SX.sym("x", rhs.size1_in(0))
    k = ca.SX.sym("k")
    h = 0.05
    k1 = rhs(x, k)
    k2 = rhs(x + h / 2 * k1, k)
    k3 = rhs(x + h / 2 * k2, k)
    k4 = rhs(x + h * k3, k)
    return ca.Function(name, [x, k], [x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)], ["x", "k"], ["x_next"])


def mapped() -> ca.Function:
    """An RK4 step mapped over 17 columns (the sigma-point pattern)."""
    return rk4_of(_oscillator(), "osc_step").map("mapped_step", "serial", 17, [1], [])


def mx_calling() -> ca.Function:
    """MX graph that calls other Functions: an SX step, its mapaccum, and a matrix product."""
    step = rk4_of(_oscillator(), "osc_step_inner")
    roll = step.mapaccum("osc_roll", 12, [0], [0])
    x = ca.MX.sym("x", 2)
    k = ca.MX.sym("k")
    a = ca.MX.sym("a", 2, 2)
    traj = roll(x, ca.repmat(k, 1, 12))
    x1 = step(ca.mtimes(a, x), k)
    return ca.Function("mx_calling", [x, k, a], [traj, x1 + traj[:, -1]], ["x", "k", "a"], ["traj", "end"])


ALL = (multi_io, matrix_valued, piecewise, mapped, mx_calling)


def random_args(f: ca.Function, rng: np.random.Generator) -> list[np.ndarray]:
    return [rng.uniform(-2.0, 2.0, f.size_in(i)) for i in range(f.n_in())]


def assert_same_outputs(f_vm: ca.Function, f_c: ca.Function, args) -> None:
    out_vm = f_vm.call(args)
    out_c = f_c.call(args)
    assert len(out_vm) == len(out_c)
    for i, (a, b) in enumerate(zip(out_vm, out_c, strict=True)):
        assert a.sparsity() == b.sparsity(), f_vm.name_out(i)
        # assert_allclose treats NaN == NaN as a match; a NaN here would hide a bug.
        assert np.all(np.isfinite(np.asarray(a.nonzeros()))), f_vm.name_out(i)
        assert_step_close(np.asarray(b.nonzeros()), np.asarray(a.nonzeros()), f_vm.name_out(i))


def assert_same_signature(f_vm: ca.Function, f_c: ca.Function) -> None:
    assert f_c.name() == f_vm.name()
    assert f_c.name_in() == f_vm.name_in()
    assert f_c.name_out() == f_vm.name_out()
    for i in range(f_vm.n_in()):
        assert f_c.sparsity_in(i) == f_vm.sparsity_in(i)
    for i in range(f_vm.n_out()):
        assert f_c.sparsity_out(i) == f_vm.sparsity_out(i)


def cache_files(directory) -> list[str]:
    """Entries of the cache other than lock files (which are kept on purpose)."""
    return sorted(p.name for p in directory.iterdir() if not p.name.endswith(".lock"))


@pytest.fixture(scope="module")
def library(tmp_path_factory):
    """All test Functions compiled once into one library (shared by the tests below)."""
    functions = [make() for make in ALL]
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("TETHEROCP_CACHE", str(tmp_path_factory.mktemp("shared") / "cache"))
        lib = compile_functions(functions, name="testlib")
    return {f.name(): f for f in functions}, lib


# --------------------------------------------------------------------------- equivalence


@pytest.mark.parametrize("make", ALL, ids=lambda m: m.__name__)
def test_compiled_matches_vm(library, make):
    originals, lib = library
    name = make().name()
    f_vm, f_c = originals[name], lib[name]
    assert_same_signature(f_vm, f_c)
    rng = np.random.default_rng(7)
    for _ in range(5):
        assert_same_outputs(f_vm, f_c, random_args(f_vm, rng))


def test_piecewise_covers_every_branch(library):
    # Points chosen in each region of the nested if_else (x < -1, |x| < 1 with y > x and
    # y < x, x >= 1), including the boundaries themselves.
    originals, lib = library
    for x, y in [(-3.0, 0.5), (-1.0, 0.0), (0.2, 0.9), (0.2, -0.9), (0.0, 0.0), (1.0, 2.0), (4.0, 1.5)]:
        assert_same_outputs(originals["piecewise"], lib["piecewise"], [x, y])


@settings(max_examples=60, deadline=None)
@given(
    x=st.lists(st.floats(-50, 50, allow_nan=False), min_size=3, max_size=3),
    y=st.floats(-50, 50, allow_nan=False),
    p=st.lists(st.floats(-1e3, 1e3, allow_nan=False), min_size=4, max_size=4),
)
def test_multi_io_matches_vm_property(library, x, y, p):
    originals, lib = library
    args = [np.array(x), y, np.array(p).reshape(2, 2)]
    assert_same_outputs(originals["multi_io"], lib["multi_io"], args)


def test_mx_calling_symbolic_use(library):
    # A loaded Function can be called on symbols and embedded in a new graph.
    originals, lib = library
    x = ca.MX.sym("x", 2)
    outer = ca.Function("outer", [x], [lib["mx_calling"](x, 1.5, ca.DM.eye(2))[1]])
    ref = originals["mx_calling"]([0.3, -0.2], 1.5, ca.DM.eye(2))[1]
    assert_step_close(np.asarray(outer([0.3, -0.2])), np.asarray(ref), "outer")


def test_library_mapping_interface(library):
    _, lib = library
    assert isinstance(lib, CompiledLibrary)
    assert set(lib) == {make().name() for make in ALL}
    assert len(lib) == len(ALL)
    assert "piecewise" in lib
    with pytest.raises(KeyError, match="not in library"):
        lib["nope"]
    assert lib.path.name == f"testlib-{lib.hash[:16]}.so"
    assert lib.source_path.with_suffix(".so") == lib.path
    assert len(lib.hash) == 64


# --------------------------------------------------------------------------- cache


def test_cache_dir_from_env_is_private(cache):
    path = cache_dir()
    assert path == cache
    assert stat.S_IMODE(path.stat().st_mode) == 0o700


def test_cache_dir_xdg_and_home(tmp_path, monkeypatch):
    monkeypatch.delenv("TETHEROCP_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_dir() == tmp_path / "xdg" / "tetherocp"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cache_dir() == tmp_path / "home" / ".cache" / "tetherocp"


def test_cache_dir_writable_by_others_is_refused(cache):
    cache.mkdir(mode=0o700)
    os.chmod(cache, 0o777)
    with pytest.raises(CacheError, match="writable by group or others"):
        cache_dir()


def test_second_compile_loads_from_cache(cache):
    f = multi_io()
    first = compile_functions([f], name="cached")
    assert not first.from_cache and first.build_seconds > 0.0
    second = compile_functions([multi_io()], name="cached")
    assert second.from_cache and second.build_seconds == 0.0
    assert second.path == first.path and second.hash == first.hash
    stem = first.path.stem
    assert cache_files(cache) == [f"{stem}.c", f"{stem}.sha256", f"{stem}.so"]
    # Only the owner may read anything in the cache.
    for entry in cache.iterdir():
        assert stat.S_IMODE(entry.stat().st_mode) & 0o077 == 0, entry.name
    assert_same_outputs(f, second["multi_io"], random_args(f, np.random.default_rng(1)))


def test_key_depends_on_flags_and_source(cache):
    f = piecewise()
    o3 = compile_functions([f], name="keyed", flags=("-O3",))
    o1 = compile_functions([f], name="keyed", flags=("-O1",))
    assert o1.hash != o3.hash and not o1.from_cache
    x, y = ca.SX.sym("x"), ca.SX.sym("y")
    g = ca.Function("piecewise", [x, y], [x + y, x - y], ["x", "y"], ["v", "w"])
    other = compile_functions([g], name="keyed", flags=("-O3",))
    assert other.hash != o3.hash


def test_corrupted_library_is_rebuilt(cache):
    f = matrix_valued()
    first = compile_functions([f], name="corrupt")
    data = first.path.read_bytes()
    # Replace (new inode) rather than write in place: the original is mapped into this
    # process by dlopen, and rewriting mapped pages under it could crash the test run.
    for bad in (data[: len(data) // 2], data[:-1] + bytes([data[-1] ^ 0xFF])):
        tmp = cache / "tampered"
        tmp.write_bytes(bad)
        os.replace(tmp, first.path)
        again = compile_functions([f], name="corrupt")
        assert not again.from_cache, "a library that fails its sha256 check must be rebuilt"
        assert again.path.read_bytes() != bad
        assert_same_outputs(f, again["matrix_valued"], random_args(f, np.random.default_rng(2)))
    assert compile_functions([f], name="corrupt").from_cache


def test_missing_sidecar_means_rebuild(cache):
    f = piecewise()
    first = compile_functions([f], name="sidecar")
    first.path.with_suffix(".sha256").unlink()
    assert not compile_functions([f], name="sidecar").from_cache


def _compile_in_child(cache_path: str, barrier, queue) -> None:
    os.environ["TETHEROCP_CACHE"] = cache_path
    f = rk4_of(_oscillator(), "race_step").map("race", "serial", 40, [1], [])
    barrier.wait()
    lib = compile_functions([f], name="race")
    args = [np.linspace(-1, 1, 80).reshape(2, 40), 0.7]
    ok = np.allclose(np.asarray(lib["race"].call(args)[0]), np.asarray(f.call(args)[0]),
                     rtol=STEP_RTOL, atol=STEP_RTOL)
    queue.put((lib.from_cache, ok))


def test_concurrent_builds_of_one_kernel(cache):
    ctx = multiprocessing.get_context("spawn")
    barrier = ctx.Barrier(2)
    queue = ctx.Queue()
    procs = [ctx.Process(target=_compile_in_child, args=(str(cache), barrier, queue)) for _ in range(2)]
    for p in procs:
        p.start()
    results = [queue.get(timeout=120) for _ in procs]
    for p in procs:
        p.join(timeout=60)
        assert p.exitcode == 0
    assert all(ok for _, ok in results)
    # Both loaded a working library; the lock means at most one of them compiled.
    assert sorted(from_cache for from_cache, _ in results) == [False, True]
    assert not [name for name in cache_files(cache) if name.startswith(".build-")]


# --------------------------------------------------------------------------- failures


@pytest.fixture
def no_compiler(tmp_path, monkeypatch):
    empty = tmp_path / "empty_bin"
    empty.mkdir()
    monkeypatch.setenv("CC", "tetherocp-no-such-compiler")
    monkeypatch.setenv("PATH", str(empty))


def test_resolve_without_compiler_warns_once(cache, no_compiler):
    for requested in ("c", "auto", Backend.C):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            assert Backend.resolve(requested) == "vm"
        assert len(caught) == 1
        assert caught[0].category is RuntimeWarning
        message = str(caught[0].message)
        assert message.startswith("no C compiler found (") and "tetherocp-no-such-compiler" in message
        assert message.endswith("; using CasADi's virtual machine")


def test_compile_without_compiler_raises(cache, no_compiler):
    with pytest.raises(CompilerUnavailable, match="no C compiler found"):
        compile_functions([piecewise()], name="nocc")
    assert isinstance(CompilerUnavailable("x"), RuntimeError)


def test_select_without_compiler_returns_originals(cache, no_compiler):
    f = piecewise()
    with pytest.warns(RuntimeWarning, match="virtual machine"):
        chosen = select({"p": f}, "auto")
    assert chosen["p"] is f


def test_resolve_with_compiler(cache):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert Backend.resolve("vm") == "vm"
        assert Backend.resolve("c") == "c"
        assert Backend.resolve("AUTO") == "c"
    with pytest.raises(ValueError, match="unknown backend"):
        Backend.resolve("gpu")


def test_vm_never_warns(cache, no_compiler):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert Backend.resolve("vm") == "vm"


def test_compiler_failure_is_clear_and_leaves_nothing(cache):
    with pytest.raises(CompilerError) as info:
        compile_functions([piecewise()], name="badflag", flags=("-fno-such-flag-tetherocp",))
    err = info.value
    assert isinstance(err, RuntimeError)
    assert "no-such-flag-tetherocp" in str(err)  # the compiler's complaint, from stderr
    assert "command:" in str(err) and err.returncode != 0
    assert cache_files(cache) == []


def test_invalid_names(cache):
    with pytest.raises(ValueError, match="C identifier"):
        compile_functions([piecewise()], name="bad-name")
    with pytest.raises(ValueError, match="unique"):
        compile_functions([piecewise(), piecewise()], name="dups")
    with pytest.raises(ValueError, match="at least one"):
        compile_functions([], name="empty")


def test_function_without_codegen_support(cache):
    # CasADi only warns and emits an #error directive for such Functions; the back end
    # turns that into a CodegenError naming the class, before running the compiler.
    x = ca.MX.sym("x")
    integrator = ca.integrator("intg", "cvodes", {"x": x, "ode": -x}, 0, 1)
    wrapper = ca.Function("wrapper", [x], [2 * integrator(x0=x)["xf"]])
    with pytest.raises(CodegenError, match="CvodesInterface"):
        compile_functions([wrapper], name="nocodegen")
    assert not cache.exists() or cache_files(cache) == []


# --------------------------------------------------------------------------- conveniences


def test_compiled_single_function(cache):
    f = multi_io()
    fc = compiled(f)
    assert_same_signature(f, fc)
    assert_same_outputs(f, fc, random_args(f, np.random.default_rng(3)))


def test_select_compiles_under_labels(cache):
    f, g = piecewise(), matrix_valued()
    chosen = select({"step": f, "alias": f, "mat": g}, "c", name="selected")
    assert set(chosen) == {"step", "alias", "mat"}
    assert chosen["step"].name() == "piecewise" and chosen["mat"].name() == "matrix_valued"
    assert_same_outputs(g, chosen["mat"], random_args(g, np.random.default_rng(4)))
    assert select({"step": f}, "vm")["step"] is f
    x, y = ca.SX.sym("x"), ca.SX.sym("y")
    clash = ca.Function("piecewise", [x, y], [x, y])
    with pytest.raises(ValueError, match="different Function"):
        select({"a": f, "b": clash}, "c")


# --------------------------------------------------------------------------- codegen forms


def _structured_pair():
    """An MX graph of SX kernels and its exact expansion (the SR-UKF pattern).

    The norm is taken in one kernel and squared outside it: an expansion that simplifies
    across the call turns sq(sqrt(s)) - s into 0, the graph computes its rounding.
    """
    step = rk4_of(_oscillator(), "osc_step_form")
    z = ca.SX.sym("z", 2)
    norm = ca.Function("norm_form", [z], [ca.sqrt(ca.sumsqr(z))])
    x, k = ca.MX.sym("x", 2), ca.MX.sym("k")
    x1 = step(x, k)
    y = ca.vertcat(step(x1, k), norm(x1) ** 2 - ca.sumsqr(x1))
    graph = ca.Function("formed", [x, k], [y], ["x", "k"], ["y"])
    return graph, expand_exactly(graph)


def test_structured_function_behaves_as_its_function_and_compiles_its_form(cache):
    graph, flat = _structured_pair()
    f = StructuredFunction(flat, graph)
    assert isinstance(f, ca.Function) and f.is_a("SXFunction") and codegen_form(f) is graph
    assert codegen_form(graph) is graph
    args = random_args(f, np.random.default_rng(5))
    # the exact expansion performs the graph's operations: identical bits in the VM ...
    for a, b in zip(f.call(args), graph.call(args), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # ... and C generated from the graph (not from the flat form) gives the same numbers
    lib = compile_functions([f], name="formlib")
    assert "osc_step_form" in lib.source_path.read_text()  # the called kernel survives in C
    for a, b in zip(lib["formed"].call(args), f.call(args), strict=True):
        assert_step_close(np.asarray(a), np.asarray(b), "formed")


def test_plain_expand_may_differ_but_expand_exactly_does_not():
    """sq(sqrt(s)) is rewritten to s by the on-the-fly simplification of a plain expand:
    exact algebra, not exact arithmetic; expand_exactly keeps the graph's operations."""
    graph, flat = _structured_pair()
    plain = graph.expand()
    assert plain.n_instructions() < flat.n_instructions()
    rng = np.random.default_rng(6)
    differ = 0
    for _ in range(200):
        args = random_args(graph, rng)
        ref = np.asarray(graph(*args))
        np.testing.assert_array_equal(np.asarray(flat(*args)), ref)
        differ += int(np.any(np.asarray(plain(*args)) != ref))
    assert differ > 0  # otherwise this test would not show anything
    assert ca.GlobalOptions.getSimplificationOnTheFly()  # restored after expand_exactly


def test_structured_function_survives_a_copy():
    import copy

    graph, flat = _structured_pair()
    original = StructuredFunction(flat, graph)
    state = original.__getstate__()  # what pickle (e.g. a process pool) transports
    restored = StructuredFunction.__new__(StructuredFunction)
    restored.__setstate__(state)
    args = random_args(graph, np.random.default_rng(7))
    for f in (copy.copy(original), copy.deepcopy(original), restored):
        assert isinstance(f, StructuredFunction) and f.codegen_form.is_a("MXFunction")
        np.testing.assert_array_equal(np.asarray(f(*args)), np.asarray(graph(*args)))


def test_structured_function_rejects_another_signature():
    graph, flat = _structured_pair()
    x = ca.SX.sym("x", 3)
    with pytest.raises(ValueError, match="signature"):
        StructuredFunction(ca.Function("formed", [x, ca.SX.sym("k")], [x]), graph)
    with pytest.raises(ValueError, match="named"):
        StructuredFunction(flat, ca.Function("other", graph.mx_in(), graph.call(graph.mx_in())))


def test_default_backend_is_auto(cache):
    assert DEFAULT_BACKEND == Backend.AUTO == "auto"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert Backend.resolve() == "c"  # a compiler exists here (module skip otherwise)
    f = piecewise()
    assert select({"p": f})["p"] is not f  # compiled by default
