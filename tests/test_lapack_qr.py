"""The filter's QR by LAPACK inside the generated C (:mod:`tetherocp.codegen.lapack`).

Oracles: the defining property ``L L^T = A A^T`` with ``L`` lower-triangular with a
non-negative diagonal (unique for a full-rank ``A``), checked in exact-enough arithmetic
(NumPy's ``A A^T``), and CasADi's VM evaluating the same Function (its own Householder QR),
within the per-step contract. Without the pointer the Function's own QR runs.
"""

from __future__ import annotations

import shutil

import casadi as ca
import numpy as np
import pytest

from tests.contract import assert_same_bits, assert_step_close
from tetherocp.codegen import compile_functions, find_compiler, lapack, target
from tetherocp.codegen.kernel import Kernel
from tetherocp.estimation.factorizations import tria_function

COMMAND = find_compiler()
pytestmark = [pytest.mark.contract,
              pytest.mark.skipif(COMMAND is None, reason="no C compiler on this machine")]


def native_or_skip():
    build = target.native_build(COMMAND)
    if build is None:
        pytest.skip("no native build on this machine")
    if lapack.dgeqrf_pointer() is None:
        pytest.skip("SciPy's LAPACK is not available")
    return build


def matrix(n, m, transposed, seed, zero_column=None):
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(n, m)) * np.logspace(0, -6, m)  # columns of many scales
    if zero_column is not None:
        a[:, zero_column] = 0.0
    return np.asfortranarray(a.T) if transposed else a


@pytest.mark.parametrize("n, m, transposed", [(32, 96, False), (32, 128, False),
                                              (16, 40, True), (8, 80, False)])
def test_lapack_qr_gives_the_factor_and_agrees_with_the_vm(cache, n, m, transposed):
    build = native_or_skip()
    f = tria_function(n, m, transposed=transposed)
    lib = compile_functions([f], f"lapack_{n}_{m}", build=build)
    assert "tetherocp_dgeqrf(&m, &n" in lib.source_path.read_text()
    k = Kernel(lib[f.name()])
    for seed, zero in ((0, None), (1, 3), (2, None)):
        a = matrix(n, m, transposed, seed, zero)
        got = np.array(k(a), copy=True)
        assert_same_bits(got, np.array(k(a), copy=True), "LAPACK QR called twice")
        assert np.all(np.triu(got, 1) == 0.0) and np.all(np.diag(got) >= 0.0)
        aat = (a.T @ a) if transposed else (a @ a.T)
        scale = np.sqrt(np.outer(np.diag(aat), np.diag(aat)))
        assert np.max(np.abs(got @ got.T - aat) / scale) < 1e-13
        assert_step_close(got, np.asarray(f(a)), "LAPACK QR vs the VM's QR")


def test_small_and_wide_qrs_keep_the_generated_code(cache):
    build = native_or_skip()
    small, wide = tria_function(4, 12), tria_function(32, 20)  # n m < MIN_SIZE; m < n
    lib = compile_functions([small, wide], "lapack_none", build=build)
    assert "tetherocp_dgeqrf" not in lib.source_path.read_text()


def test_without_the_pointer_the_functions_own_qr_runs(cache, tmp_path):
    build = native_or_skip()
    f = tria_function(32, 96)
    lib = compile_functions([f], "lapack_unset", build=build)
    # another copy, loaded without attach(): the pointer stays NULL
    copy = tmp_path / "unset.so"
    shutil.copy(lib.path, copy)
    plain = Kernel(ca.external(f.name(), str(copy)))
    a = matrix(32, 96, False, 5)
    assert_step_close(np.array(plain(a), copy=True), np.asarray(f(a)), "own QR vs VM")
    assert_step_close(np.array(Kernel(lib[f.name()])(a), copy=True),
                      np.array(plain(a), copy=True), "LAPACK QR vs own QR")


def test_portable_build_has_no_lapack_path(cache):
    f = tria_function(32, 96)
    lib = compile_functions([f], "lapack_portable", build=target.Build.portable())
    assert "tetherocp_dgeqrf" not in lib.source_path.read_text()
