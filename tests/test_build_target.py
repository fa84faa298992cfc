"""The native and the portable build (:mod:`tetherocp.codegen.target`) and the fallback.

Oracles: the compiler's own answers (a wrapper around the real compiler that rejects
``-march=native`` in the target query or in the build), the numbers of CasADi's virtual
machine (within the per-step contract), and the cache's files (one entry per build).
"""

from __future__ import annotations

import os
import stat
import warnings

import casadi as ca
import numpy as np
import pytest

from tests.contract import assert_same_bits, assert_step_close
from tetherocp.codegen import Build, BuildKind, compile_functions, find_compiler, target

COMMAND = find_compiler()
pytestmark = pytest.mark.skipif(COMMAND is None, reason="no C compiler on this machine")


def model() -> ca.Function:
    """Something with multiply-adds and libm calls, where the builds may differ in bits."""
    x = ca.SX.sym("x", 3)
    y = ca.vertcat(x[0] * x[1] + x[2], ca.sin(x[0]) * ca.cos(x[1]) + ca.exp(-x[2] ** 2),
                   ca.atan2(x[1], 1 + x[0] ** 2) * x[2] + x[0])
    return ca.Function("fma_model", [x], [y])


def wrapper(tmp_path, refuse: str) -> str:
    """A compiler command that runs the real one, except that it exits 1 when its arguments
    contain ``-march=native`` and ``refuse`` (``-###``: the target query; ``-o``: a build)."""
    script = tmp_path / "cc-wrapper"
    script.write_text(
        "#!/bin/sh\n"
        "native=0; hit=0\n"
        'for a in "$@"; do\n'
        '  [ "$a" = "-march=native" ] && native=1\n'
        f'  [ "$a" = "{refuse}" ] && hit=1\n'
        "done\n"
        'if [ $native = 1 ] && [ $hit = 1 ]; then echo "unsupported -march=native" >&2; exit 1; fi\n'
        f'exec {" ".join(COMMAND)} "$@"\n')
    script.chmod(script.stat().st_mode | stat.S_IXUSR)
    return str(script)


def fallback_warnings(caught) -> list[str]:
    return [str(w.message) for w in caught
            if issubclass(w.category, RuntimeWarning) and "built portable" in str(w.message)]


@pytest.fixture
def fresh_warnings(monkeypatch):
    """Each test sees the once-per-process warnings afresh."""
    monkeypatch.setattr(target, "_WARNED", set())
    monkeypatch.setattr(target, "_NATIVE_FAILED", set())
    monkeypatch.delenv(target.BUILD_ENV, raising=False)


def test_native_and_portable_builds_agree_and_each_repeats_its_bits(cache, fresh_warnings):
    native = target.native_build(COMMAND)
    if native is None:
        pytest.skip("no native build on this machine")
    f = model()
    libs = {b.kind: compile_functions([f], name="fma", build=b)
            for b in (native, Build.portable())}
    assert libs[BuildKind.NATIVE].hash != libs[BuildKind.PORTABLE].hash  # two cache entries
    assert native.target and native.target in "".join(native.key_fields())
    rng = np.random.default_rng(3)
    for _ in range(20):
        x = rng.normal(size=3)
        want = np.asarray(f(x))
        for lib in libs.values():
            got = np.asarray(lib["fma_model"](x))
            assert_same_bits(got, np.asarray(lib["fma_model"](x)), "the same build twice")
            assert_step_close(got, want, f"{lib.build.kind} vs VM")


def test_environment_chooses_the_build(cache, fresh_warnings, monkeypatch):
    monkeypatch.setenv(target.BUILD_ENV, "portable")
    assert compile_functions([model()], name="env_portable").build == Build.portable()
    monkeypatch.setenv(target.BUILD_ENV, "fastest")
    with pytest.raises(ValueError, match="TETHEROCP_BUILD"):
        compile_functions([model()], name="env_bad")


def test_compiler_without_march_native_falls_back_with_one_warning(cache, fresh_warnings,
                                                                   tmp_path, monkeypatch):
    monkeypatch.setenv("CC", wrapper(tmp_path, "-###"))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        a = compile_functions([model()], name="no_native_a")
        b = compile_functions([model()], name="no_native_b")
    assert a.build.kind is BuildKind.PORTABLE and b.build.kind is BuildKind.PORTABLE
    said = fallback_warnings(caught)
    assert len(said) == 1 and "-march=native" in said[0], said
    x = np.array([0.3, -0.2, 0.7])
    assert_step_close(np.asarray(a["fma_model"](x)), np.asarray(model()(x)), "fallback vs VM")


def test_failed_native_build_is_made_again_portable_with_one_warning(cache, fresh_warnings,
                                                                     tmp_path, monkeypatch):
    monkeypatch.setenv("CC", wrapper(tmp_path, "-o"))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        libs = [compile_functions([model()], name=f"failed_native_{k}") for k in range(2)]
    assert all(lib.build.kind is BuildKind.PORTABLE for lib in libs)
    said = fallback_warnings(caught)
    assert len(said) == 1 and "native build failed" in said[0], said
    # nothing of the failed build is left in the cache: only the portable entries
    assert len(list(cache.glob("failed_native_*.so"))) == 2


def test_processor_without_avx2_falls_back_with_one_warning(cache, fresh_warnings,
                                                            monkeypatch):
    real = target.native_target(tuple(COMMAND))
    if real is None:
        pytest.skip("the compiler does not resolve -march=native here")
    no_avx2 = " ".join(w for w in real.split() if w not in ("-mavx2", "+avx2"))
    monkeypatch.setattr(target, "native_target", lambda command: no_avx2)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for k in range(2):
            assert compile_functions([model()], name=f"no_avx2_{k}").build == Build.portable()
    said = fallback_warnings(caught)
    assert len(said) == 1 and "no AVX2" in said[0], said


def test_resolved_target_is_read_from_the_compiler():
    resolved = target.native_target(tuple(COMMAND))
    if resolved is None:
        pytest.skip("the compiler does not resolve -march=native here")
    assert "native" not in resolved
    assert resolved.startswith(("-march=", "-target-cpu"))


def test_mvec_probe_reports_only_functions_that_load():
    names = target.vector_math_links(tuple(COMMAND))
    assert set(names) <= set(target._MVEC_ALL)
    if names:
        assert names[:5] == target._MVEC_CORE
    assert target.mvec_symbol("sin") == "_ZGVdN4v_sin"
    assert target.mvec_symbol("pow") == "_ZGVdN4vv_pow"
    assert os.sep not in "".join(names)
