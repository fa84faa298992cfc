"""Compile casadi.Functions to a cached shared library and load them back.

The per-step kernels of the toolkit are ``casadi.Function`` objects. This module turns a
set of them into one C source file with :class:`casadi.CodeGenerator`, builds a shared
library with the system C compiler (:mod:`.compiler`), keeps it in the kernel cache
(:mod:`.cache`: the layout, the key and its guarantees) and loads every Function back with
:func:`casadi.external`. The loaded Functions have the same names, inputs, outputs and
sparsity as the originals, so callers swap one for the other without further changes;
:func:`select` makes that swap for a back end (:class:`Backend`).

A Function may carry the form C is to be generated from
(:class:`~tetherocp.codegen.forms.StructuredFunction`, e.g. the SR-UKF's loop-structured MX
graph behind its flat SX expansion): the library is built from that form, under the
Function's name. Only the Functions' API is exported from the shared object
(``-fvisibility=hidden``), so the generated helpers inline.
"""

from __future__ import annotations

import dataclasses
import enum
import re
import warnings
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

import casadi as ca

from tetherocp.codegen import cache, lanes, lapack, target
from tetherocp.codegen.compiler import (
    VISIBILITY_FLAGS,
    CodegenError,
    CompilerError,
    CompilerUnavailable,
    compiler_version,
    find_compiler,
    no_compiler_reason,
)
from tetherocp.codegen.forms import codegen_form
from tetherocp.codegen.target import Build

__all__ = [
    "DEFAULT_BACKEND",
    "Backend",
    "CompiledLibrary",
    "compile_functions",
    "compiled",
    "select",
]

#: Options of casadi.CodeGenerator. ``with_mem`` and ``main`` would add a memory-managed
#: API and a ``main`` function that the loader does not need; ``with_header`` only matters
#: for :meth:`casadi.CodeGenerator.generate` (``dump`` returns the .c text alone), it is
#: kept so the generated source is the one an onboard export with a header would contain.
_CODEGEN_OPTIONS = {"with_header": True, "casadi_real": "double", "with_mem": False, "main": False}


#: C identifiers: the library name prefixes internal symbols of the generated code and
#: every Function name becomes an exported symbol.
_IDENTIFIER = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")

#: What casadi.CodeGenerator writes in place of a Function it cannot generate.
_UNSUPPORTED = re.compile(r"#error Code generation not supported for (\w+)")


class Backend(enum.StrEnum):
    """Where the per-step Functions run: ``"c"`` (compiled), ``"vm"`` or ``"auto"``."""

    C = "c"
    VM = "vm"
    AUTO = "auto"

    @classmethod
    def resolve(cls, backend: str | Backend = "auto") -> str:
        """The back end actually used for a requested one.

        Parameters
        ----------
        backend : {"c", "vm", "auto"}
            ``"vm"``: CasADi's virtual machine. ``"c"`` and ``"auto"``: generated C when a
            compiler is available; otherwise CasADi's virtual machine, with one
            :class:`RuntimeWarning` saying so.

        Returns
        -------
        str
            ``"c"`` or ``"vm"``.

        Raises
        ------
        ValueError
            For any other value.
        """
        try:
            choice = cls(str(backend).lower())
        except ValueError:
            raise ValueError(
                f"unknown backend {backend!r}; expected one of {[b.value for b in cls]}"
            ) from None
        if choice is cls.VM:
            return cls.VM.value
        if find_compiler() is None:
            warnings.warn(
                f"no C compiler found ({no_compiler_reason()}); using CasADi's virtual machine",
                RuntimeWarning,
                stacklevel=2,
            )
            return cls.VM.value
        return cls.C.value


#: The back end a caller gets without asking: compiled C when a compiler is found (one
#: RuntimeWarning and CasADi's virtual machine otherwise).
DEFAULT_BACKEND = Backend.AUTO


# --------------------------------------------------------------------------- library


class CompiledLibrary(Mapping[str, ca.Function]):
    """Functions loaded from one compiled shared library, looked up by name.

    Parameters
    ----------
    name : str
        Library name given to :func:`compile_functions`.
    path : pathlib.Path
        The shared library.
    source_path : pathlib.Path
        The generated C source.
    key : str
        The cache key (sha256 in hex), kept as :attr:`hash`.
    build_seconds : float
        Wall time of the compiler run in seconds (0.0 from the cache).
    from_cache : bool
        Whether the library was loaded from the cache.
    functions : dict of str to casadi.Function
        The loaded Functions by name.
    build : tetherocp.codegen.target.Build
        How it was built.

    Attributes
    ----------
    name : str
        Library name given to :func:`compile_functions`.
    path : pathlib.Path
        The shared library.
    source_path : pathlib.Path
        The generated C source it was built from.
    hash : str
        Full sha256 (hex) cache key; the file names carry its first 16 characters.
    build_seconds : float
        Wall time of the compiler run; 0.0 when loaded from the cache.
    from_cache : bool
        True when an existing, verified library was loaded without compiling.
    build : tetherocp.codegen.target.Build
        How it was built (native or portable, lanes, libmvec).
    """

    def __init__(
        self,
        name: str,
        path: Path,
        source_path: Path,
        key: str,
        build_seconds: float,
        from_cache: bool,
        functions: dict[str, ca.Function],
        build: Build,
    ):
        self.name = name
        self.path = path
        self.source_path = source_path
        self.hash = key
        self.build_seconds = build_seconds
        self.from_cache = from_cache
        self._functions = functions
        self.build = build

    def __getitem__(self, fname: str) -> ca.Function:
        try:
            return self._functions[fname]
        except KeyError:
            raise KeyError(
                f"{fname!r} is not in library {self.name!r}; it holds {sorted(self._functions)}"
            ) from None

    def __iter__(self) -> Iterator[str]:
        return iter(self._functions)

    def __len__(self) -> int:
        return len(self._functions)

    def __repr__(self) -> str:
        origin = "cache" if self.from_cache else f"built in {self.build_seconds:.2f} s"
        return f"CompiledLibrary({self.name!r}, {list(self._functions)}, {self.path}, {origin})"


def _generate_source(functions: Sequence[ca.Function], name: str) -> str:
    """C source of all ``functions`` in one translation unit."""
    gen = ca.CodeGenerator(name, dict(_CODEGEN_OPTIONS))
    for f in functions:
        try:
            gen.add(codegen_form(f))
        except RuntimeError as err:
            raise CodegenError(f"casadi cannot generate C code for Function {f.name()!r}: {err}") from err
    source = gen.dump()
    # CasADi does not raise for a Function (or a Function called inside one) without code
    # generation support, e.g. a CVODES integrator: it prints a warning and emits an
    # ``#error`` directive. Catch that here with a message naming the culprit rather than
    # let the compiler fail on it.
    unsupported = sorted(set(_UNSUPPORTED.findall(source)))
    if unsupported:
        raise CodegenError(
            f"library {name!r}: CasADi cannot generate C code for {', '.join(unsupported)} "
            f"(called from {[f.name() for f in functions]}); run these Functions with backend='vm'"
        )
    return source


def compile_functions(
    functions: Sequence[ca.Function],
    name: str,
    flags: Sequence[str] | None = None,
    build: Build | None = None,
) -> CompiledLibrary:
    """Generate C for ``functions``, build (or reuse) a cached shared library, load it.

    Parameters
    ----------
    functions : sequence of casadi.Function
        Functions to put in one library. Their names must be distinct C identifiers;
        Functions they call are generated along with them.
    name : str
        Library name (a C identifier): file prefix and prefix of internal C symbols.
    flags : sequence of str, optional
        Compiler flags besides ``-fPIC -shared`` (e.g. ``("-O1", "-g")``), for a build of
        two lanes and scalar libm; a flag with ``native`` in it puts the resolved target
        in the cache key. Default: the flags of ``build``.
    build : tetherocp.codegen.target.Build, optional
        How to build (:mod:`tetherocp.codegen.target`). Default: ``$TETHEROCP_BUILD``,
        native when unset. A native build that the compiler rejects is made again
        portable, with one warning per process.

    Returns
    -------
    CompiledLibrary
        ``lib[f.name()]`` is a Function loaded with :func:`casadi.external`, with the
        same name and signature as ``f``. The loaded Functions evaluate numerically only:
        they carry no derivative code, so build Jacobians before compiling and compile
        them too.

    Raises
    ------
    CompilerUnavailable
        No C compiler was found.
    CompilerError
        The compiler failed; the message includes the tail of its stderr. Nothing is
        left in the cache.
    CacheError
        The cache directory is unsafe (see :func:`~tetherocp.codegen.cache.cache_dir`).
    tetherocp.io.OutputWriteError
        The cache cannot take the library (full disk, quota, I/O error, failed rename);
        nothing partial is left in it.
    CodegenError
        CasADi cannot generate C for one of the Functions.
    ValueError
        Bad ``name``, duplicate or invalid Function names, or no Functions.
    """
    functions = list(functions)
    if not functions:
        raise ValueError("compile_functions needs at least one casadi.Function")
    if not isinstance(name, str) or not _IDENTIFIER.match(name):
        raise ValueError(f"library name {name!r} must be a C identifier ([A-Za-z_][A-Za-z0-9_]*)")
    names = []
    for f in functions:
        if not isinstance(f, ca.Function):
            raise TypeError(f"expected casadi.Function, got {type(f).__name__}")
        fname = f.name()
        if not _IDENTIFIER.match(fname):
            raise ValueError(f"Function name {fname!r} is not a C identifier; it cannot be exported")
        if fname in names:
            raise ValueError(f"two Functions are named {fname!r}; names must be unique in a library")
        names.append(fname)

    command = find_compiler()
    if command is None:
        raise CompilerUnavailable(
            f"no C compiler found ({no_compiler_reason()}); install gcc or clang, set $CC, "
            f"or use backend='vm'"
        )
    if build is None:
        build = target.default_build(command) if flags is None else _build_with(flags, command)
    source = _generate_source(functions, name)
    try:
        return _compile_source(source, functions, names, name, command, build)
    except CompilerError as err:
        if build.kind is not target.BuildKind.NATIVE:
            raise
        target.native_build_failed(command, str(err).splitlines()[0])
        return _compile_source(source, functions, names, name, command, target.Build.portable())


def _build_with(flags: Sequence[str], command: Sequence[str]) -> Build:
    """The build of explicit ``flags``: two lanes, scalar libm, and the resolved target in
    the key when a flag asks for this processor (``-march=native``, ``-mcpu=native``)."""
    build = target.Build.portable(flags)
    if any("native" in flag for flag in build.flags):
        build = dataclasses.replace(build, target=target.native_target(tuple(command)) or "?")
    return build


def _compile_source(source: str, functions: Sequence[ca.Function], names: Sequence[str],
                    name: str, command: Sequence[str], build: Build) -> CompiledLibrary:
    """Build (or fetch) and load the library of ``source`` under ``build``."""
    # libmvec is probed (a compile and a run, ~0.1 s) only for a library with lane maps
    build = build.resolved(command) if lanes.has_marked_maps(source) else \
        dataclasses.replace(build, vector_math=build.vector_math or ())
    flags = build.flags
    source, lanes_source = lanes.rewrite(source, [codegen_form(f) for f in functions], name,
                                         command, build.lanes, build.vector_math)
    # only when the source marks its API with the macro, else nothing would be exported
    if "CASADI_SYMBOL_EXPORT" in source:
        flags = (*flags, *VISIBILITY_FLAGS)
    lapack_used = False
    if build.lapack_qr:
        source, lapack_used = lapack.rewrite(source)
    libraries = build.link_flags if lanes_source else ()
    key = cache.entry_key(source, command, flags, compiler_version(command), lanes_source,
                          [*build.key_fields(), *libraries])
    directory = cache.cache_dir()
    stem = f"{name}-{key[:16]}"
    files = {".c": source, ".cpp": lanes_source} if lanes_source else {".c": source}
    k = len(functions)
    data, build_seconds = cache.fetch(directory, stem, command, flags, files,
                                      f"{k} kernel{'s' if k != 1 else ''}", libraries)
    return CompiledLibrary(
        name=name,
        path=directory / f"{stem}.so",
        source_path=directory / f"{stem}.c",
        key=key,
        build_seconds=0.0 if build_seconds is None else build_seconds,
        from_cache=build_seconds is None,
        functions=cache.load(directory, f"{stem}.so", data, names,
                             after_load=lapack.attach if lapack_used else None),
        build=build,
    )


def compiled(f: ca.Function, flags: Sequence[str] | None = None) -> ca.Function:
    """Compiled version of one Function (a library named after it).

    Parameters
    ----------
    f : casadi.Function
        Function to compile.
    flags : sequence of str, optional
        Compiler flags, as in :func:`compile_functions` (default: the build's).

    Returns
    -------
    casadi.Function
        Same name and signature as ``f``, evaluated by the shared library.
    """
    return compile_functions([f], name=f.name(), flags=flags)[f.name()]


def select(
    functions: Mapping[str, ca.Function],
    backend: str | Backend = DEFAULT_BACKEND,
    name: str = "kernels",
    flags: Sequence[str] | None = None,
) -> dict[str, ca.Function]:
    """The Functions to run for a back end: compiled for ``"c"``, the originals for ``"vm"``.

    Parameters
    ----------
    functions : mapping of str to casadi.Function
        Keys are the caller's labels; they need not equal the Function names.
    backend : {"c", "vm", "auto"}, default "auto"
        Resolved with :meth:`Backend.resolve` (so ``"c"``/``"auto"`` fall back to the VM,
        with a warning, when there is no compiler).
    name : str
        Library name when compiling.
    flags : sequence of str, optional
        Compiler flags when compiling (default: the build's, :mod:`.target`).

    Returns
    -------
    dict of str to casadi.Function
        Same keys as ``functions``.
    """
    if Backend.resolve(backend) == Backend.VM:
        return dict(functions)
    unique: dict[str, ca.Function] = {}
    for label, f in functions.items():
        other = unique.setdefault(f.name(), f)
        # Two labels may share one Function; two different Functions may not share a name.
        # (hash() of a casadi object is its C++ pointer: equal for wrappers of one Function.)
        if hash(other) != hash(f):
            raise ValueError(f"{label!r}: a different Function named {f.name()!r} is already selected")
    lib = compile_functions(list(unique.values()), name=name, flags=flags)
    return {label: lib[f.name()] for label, f in functions.items()}
