"""Compiled back end: casadi.Functions generated to C, built once, cached and loaded.

>>> from tetherocp.codegen import compile_functions, compiled, Backend, select
>>> lib = compile_functions([f1, f2], name="closed_loop")  # doctest: +SKIP
>>> lib["f1_name"](x)  # doctest: +SKIP

The rooms: :mod:`tetherocp.codegen.forms` (the form C is generated from),
:mod:`tetherocp.codegen.compiler` (finding and running the C compiler),
:mod:`tetherocp.codegen.cache` (the kernel cache: its layout, keys, locking and
verification), :mod:`tetherocp.codegen.compile` (Functions in, loaded library out; the
back-end choice), :mod:`tetherocp.codegen.target` (the native or portable build and its
fallback), :mod:`tetherocp.codegen.lanes` (maps run two or four points at a time) and
:mod:`tetherocp.codegen.kernel` (evaluating a Function on NumPy buffers). The
one-Function onboard step and the standalone C export are built from an experiment, so
they live in the layer above the simulation, :mod:`tetherocp.onboard`.
"""

from tetherocp.codegen.cache import CacheError, cache_dir
from tetherocp.codegen.compile import (
    DEFAULT_BACKEND,
    Backend,
    CompiledLibrary,
    compile_functions,
    compiled,
    select,
)
from tetherocp.codegen.compiler import CodegenError, CompilerError, CompilerUnavailable, find_compiler
from tetherocp.codegen.forms import StructuredFunction, codegen_form, expand_exactly
from tetherocp.codegen.kernel import Kernel, kernel_for
from tetherocp.codegen.target import Build, BuildKind

__all__ = [
    "DEFAULT_BACKEND",
    "Backend",
    "Build",
    "BuildKind",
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
