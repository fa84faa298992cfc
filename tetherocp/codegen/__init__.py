"""Compiled back end: casadi.Functions generated to C, built once, cached and loaded.

>>> from tetherocp.codegen import compile_functions, compiled, Backend, select
>>> lib = compile_functions([f1, f2], name="closed_loop", flags=("-O3",))  # doctest: +SKIP
>>> lib["f1_name"](x)  # doctest: +SKIP

See :mod:`tetherocp.codegen.compile` for the cache layout and its guarantees.
"""

from tetherocp.codegen.compile import (
    Backend,
    CacheError,
    CodegenError,
    CompiledLibrary,
    CompilerError,
    CompilerUnavailable,
    cache_dir,
    compile_functions,
    compiled,
    find_compiler,
    select,
)

__all__ = [
    "Backend",
    "CacheError",
    "CodegenError",
    "CompiledLibrary",
    "CompilerError",
    "CompilerUnavailable",
    "cache_dir",
    "compile_functions",
    "compiled",
    "find_compiler",
    "select",
]
