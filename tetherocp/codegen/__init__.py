"""Compiled back end: casadi.Functions generated to C, built once, cached and loaded.

>>> from tetherocp.codegen import compile_functions, compiled, Backend, select
>>> lib = compile_functions([f1, f2], name="closed_loop", flags=("-O3",))  # doctest: +SKIP
>>> lib["f1_name"](x)  # doctest: +SKIP

See :mod:`tetherocp.codegen.compile` for the cache layout and its guarantees, and
:mod:`tetherocp.codegen.kernel` for evaluating a Function on NumPy buffers. The
one-Function onboard step and the standalone C export are built from an experiment, so
they live in the layer above the simulation, :mod:`tetherocp.onboard`.
"""

from tetherocp.codegen.compile import (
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
from tetherocp.codegen.kernel import Kernel, kernel_for

__all__ = [
    "DEFAULT_BACKEND",
    "Backend",
    "CacheError",
    "CodegenError",
    "CompiledLibrary",
    "CompilerError",
    "CompilerUnavailable",
    "Kernel",
    "StructuredFunction",
    "cache_dir",
    "codegen_form",
    "compile_functions",
    "expand_exactly",
    "compiled",
    "find_compiler",
    "kernel_for",
    "select",
]
