"""Compile casadi.Functions to a cached shared library and load them back.

The per-step kernels of the toolkit are ``casadi.Function`` objects. This module turns a
set of them into one C source file with :class:`casadi.CodeGenerator`, builds a shared
library with the system C compiler and loads every Function back with
:func:`casadi.external`. The loaded Functions have the same names, inputs, outputs and
sparsity as the originals, so callers swap one for the other without further changes.

Cache layout (one entry per content hash; ``<stem>`` is ``<name>-<hash16>``)::

    <cache_dir>/<stem>.c        generated source (0o600)
    <cache_dir>/<stem>.cpp      its lane kernels, when it has any (:mod:`.lanes`)
    <cache_dir>/<stem>.so       shared library (0o600: dlopen needs only read access)
    <cache_dir>/<stem>.sha256   sha256 of the .so, written after it (sha256sum format)
    <cache_dir>/<stem>.lock     flock target that serialises builds of this entry

The hash covers the generated source, the compiler command and flags, the compiler's
version line, the CasADi version and this module's build-recipe version, so changing any
of them yields a new entry instead of a stale library. A build happens in a private
temporary directory inside the cache and is promoted with :func:`os.replace`, so readers
see either no file or a complete one, and concurrent builders of the same entry both
succeed. A library whose sha256 does not match its sidecar is rebuilt, never loaded.

A Function may carry the form C is to be generated from (:class:`StructuredFunction`,
e.g. the SR-UKF's loop-structured MX graph behind its flat SX expansion): the library is
built from that form, under the Function's name. Only the Functions' API is exported from
the shared object (``-fvisibility=hidden``), so the generated helpers inline.

POSIX only (``fcntl``, ``.so``), which is what the project targets.
"""

from __future__ import annotations

import contextlib
import enum
import errno
import fcntl
import functools
import hashlib
import os
import re
import shlex
import shutil
import stat
import subprocess
import tempfile
import time
import warnings
from collections.abc import Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path

import casadi as ca

from tetherocp import progress
from tetherocp.codegen import lanes
from tetherocp.io import OutputWriteError, write_error

__all__ = [
    "DEFAULT_BACKEND",
    "Backend",
    "CacheError",
    "CodegenError",
    "CompiledLibrary",
    "CompilerError",
    "CompilerUnavailable",
    "StructuredFunction",
    "cache_dir",
    "codegen_form",
    "compile_functions",
    "expand_exactly",
    "compiled",
    "find_compiler",
    "select",
]

#: Bumped whenever the way a library is built changes (command layout, options of the
#: code generator, file naming), so entries built by an older recipe are not reused.
_RECIPE_VERSION = "3"

#: Options of casadi.CodeGenerator. ``with_mem`` and ``main`` would add a memory-managed
#: API and a ``main`` function that the loader does not need; ``with_header`` only matters
#: for :meth:`casadi.CodeGenerator.generate` (``dump`` returns the .c text alone), it is
#: kept so the generated source is the one an onboard export with a header would contain.
_CODEGEN_OPTIONS = {"with_header": True, "casadi_real": "double", "with_mem": False, "main": False}

#: Flags always passed: position-independent code in a shared object.
_FIXED_FLAGS = ("-fPIC", "-shared")

#: Export only the Functions' API (what CasADi marks CASADI_SYMBOL_EXPORT). The generated
#: runtime helpers (casadi_sq, casadi_copy, ...) are plain global functions; in a shared
#: object every call to them would go through the PLT and could not be inlined (a global
#: symbol may be interposed), which costs ~15 % in arithmetic-heavy kernels.
_VISIBILITY_FLAGS = ("-fvisibility=hidden",
                     '-DCASADI_SYMBOL_EXPORT=__attribute__((visibility("default")))')

#: Added when the library has lane kernels (C++, built by the same command): they use no
#: exceptions, so the library needs no C++ runtime.
_LANES_FLAGS = ("-fno-exceptions",)

#: The compilers tried, in order, when $CC is not set.
_COMPILER_CANDIDATES = ("cc", "gcc", "clang")

#: C identifiers: the library name prefixes internal symbols of the generated code and
#: every Function name becomes an exported symbol.
_IDENTIFIER = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")

#: What casadi.CodeGenerator writes in place of a Function it cannot generate.
_UNSUPPORTED = re.compile(r"#error Code generation not supported for (\w+)")

#: How much of the compiler's stderr an error message carries.
_STDERR_TAIL_CHARS = 3000

#: errno values whose words in the compiler's stderr mean it could not write its output
#: (the compiler quotes strerror: "error writing to …: No space left on device").
_COMPILER_WRITE_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EIO)


class CodegenError(RuntimeError):
    """Base class of the errors raised by :mod:`tetherocp.codegen`."""


class CompilerUnavailable(CodegenError):
    """No C compiler was found ($CC, ``cc``, ``gcc`` and ``clang`` were tried)."""


class CompilerError(CodegenError):
    """The C compiler failed; the message carries the command and the tail of its stderr.

    Attributes
    ----------
    command : list of str
        The command that was run.
    returncode : int
        Its exit status.
    stderr : str
        Its complete standard error.
    """

    def __init__(self, message: str, command: Sequence[str], returncode: int, stderr: str):
        super().__init__(message)
        self.command = list(command)
        self.returncode = returncode
        self.stderr = stderr


class CacheError(CodegenError):
    """The cache directory is unusable or unsafe (not ours, or writable by others)."""


# ------------------------------------------------------------------ codegen forms


class StructuredFunction(ca.Function):
    """A Function that is generated to C from another, equivalent Function.

    The expanded (SX) form of a large kernel runs fastest in CasADi's virtual machine, but
    as C it is one function with hundreds of thousands of statements, which compilers
    take minutes over and which does not fit the instruction cache. An MX graph of the
    same operations, calling small kernels in loops, compiles in seconds and runs faster.
    This class is the SX Function (it behaves exactly like it: ``isinstance(f,
    casadi.Function)``, the same name, signature and numbers) that remembers the MX form
    for :func:`compile_functions`.

    Parameters
    ----------
    function : casadi.Function
        The Function to behave as (typically an expanded SXFunction).
    codegen_form : casadi.Function
        What to generate C from: same name, inputs, outputs and sparsity, the same
        operations (so results agree to rounding).

    Attributes
    ----------
    codegen_form : casadi.Function
    """

    def __init__(self, function: ca.Function, codegen_form: ca.Function) -> None:
        super().__init__(function)
        if codegen_form.name() != function.name():
            raise ValueError(f"codegen form {codegen_form.name()!r} must be named like "
                             f"{function.name()!r}")
        same = (function.n_in() == codegen_form.n_in() and function.n_out() == codegen_form.n_out()
                and all(function.sparsity_in(i) == codegen_form.sparsity_in(i)
                        for i in range(function.n_in()))
                and all(function.sparsity_out(i) == codegen_form.sparsity_out(i)
                        for i in range(function.n_out())))
        if not same:
            raise ValueError(f"codegen form of {function.name()!r} has another signature")
        self.codegen_form = codegen_form

    # copies and pickling (process pools such as Dask's) keep the form; CasADi's own
    # methods would call __init__ with the Function alone
    def __copy__(self) -> StructuredFunction:
        return StructuredFunction(ca.Function(self), self.codegen_form)

    def __deepcopy__(self, memo=None) -> StructuredFunction:
        return StructuredFunction(ca.Function(self), ca.Function(self.codegen_form))

    def __getstate__(self) -> dict:
        return {"serialization": ca.Function(self).serialize(),
                "codegen_form": self.codegen_form.serialize()}

    def __setstate__(self, state: dict) -> None:
        self.__init__(ca.Function.deserialize(state["serialization"]),
                      ca.Function.deserialize(state["codegen_form"]))


def expand_exactly(f: ca.Function, cse: bool = False) -> ca.Function:
    """SX expansion of ``f`` that performs exactly ``f``'s floating-point operations.

    ``Function.expand`` inlines every Function ``f`` calls; CasADi then simplifies across
    the former call boundaries on the fly (``sq(sqrt(x)) -> x``, ``a - (a + b) -> -b``,
    ...), which is exact algebra but not exact arithmetic. With the simplification
    switched off for the expansion (constant folding still happens), the expanded
    Function gives the same bits as ``f`` evaluated as a graph or compiled to C, for
    finite data; it has somewhat more instructions.

    Parameters
    ----------
    f : casadi.Function
        Usually an MX Function calling SX kernels.
    cse : bool, default False
        Also merge common subexpressions (identical operations on identical operands:
        the same values, fewer instructions), with the simplification still off.

    Returns
    -------
    casadi.Function
        An SXFunction.
    """
    previous = ca.GlobalOptions.getSimplificationOnTheFly()
    ca.GlobalOptions.setSimplificationOnTheFly(False)
    try:
        flat = f.expand()
        if cse:
            args = flat.sx_in()
            flat = ca.Function(flat.name(), args, flat.call(args), flat.name_in(),
                               flat.name_out(), {"cse": True})
        return flat
    finally:
        ca.GlobalOptions.setSimplificationOnTheFly(previous)


def codegen_form(f: ca.Function) -> ca.Function:
    """The Function C is generated from for ``f`` (see :class:`StructuredFunction`).

    Parameters
    ----------
    f : casadi.Function
        Any Function.

    Returns
    -------
    casadi.Function
        ``f.codegen_form`` for a :class:`StructuredFunction`, else ``f``.
    """
    return getattr(f, "codegen_form", f)


# --------------------------------------------------------------------------- cache dir


def cache_dir() -> Path:
    """Directory of the compiled-kernel cache, created (mode 0o700) if missing.

    Returns
    -------
    pathlib.Path
        ``$TETHEROCP_CACHE`` if set, else ``$XDG_CACHE_HOME/tetherocp``, else
        ``~/.cache/tetherocp``.

    Raises
    ------
    CacheError
        If the directory is not owned by the current user or is writable by group or
        others: shared libraries found there are loaded into the process, so anyone who can
        write to it could run code as this user.
    """
    env = os.environ.get("TETHEROCP_CACHE")
    if env:
        path = Path(env).expanduser()
    else:
        xdg = os.environ.get("XDG_CACHE_HOME")
        base = Path(xdg).expanduser() if xdg else Path.home() / ".cache"
        path = base / "tetherocp"
    # makedirs applies ``mode`` to the leaf only (parents get the umask default), which is
    # what we want: the parents are the user's, the leaf is private.
    path.mkdir(mode=0o700, parents=True, exist_ok=True)
    st = path.stat()
    if st.st_uid != os.getuid():
        raise CacheError(f"cache directory {path} is owned by uid {st.st_uid}, not by this user")
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        raise CacheError(
            f"cache directory {path} is writable by group or others (mode "
            f"{stat.S_IMODE(st.st_mode):o}); refusing to load shared libraries from it. "
            f"Run `chmod 700 {path}` or point TETHEROCP_CACHE elsewhere."
        )
    return path


# --------------------------------------------------------------------------- compiler


def find_compiler() -> list[str] | None:
    """The C compiler command, or None when there is none.

    ``$CC`` wins when set (it may carry arguments, e.g. ``ccache gcc``) — like ``make``, an
    explicit choice is not second-guessed, so a ``$CC`` that does not exist means no
    compiler. Otherwise the first of ``cc``, ``gcc``, ``clang`` on ``$PATH``.

    Returns
    -------
    list of str or None
        The command with its executable resolved to an absolute path.
    """
    env = os.environ.get("CC", "").strip()
    if env:
        argv = shlex.split(env)
        exe = shutil.which(argv[0])
        return [exe, *argv[1:]] if exe else None
    for name in _COMPILER_CANDIDATES:
        exe = shutil.which(name)
        if exe:
            return [exe]
    return None


def _no_compiler_reason() -> str:
    """Why :func:`find_compiler` found nothing, for messages."""
    env = os.environ.get("CC", "").strip()
    if env:
        return f"$CC={env!r} is not an executable on PATH"
    return f"none of {', '.join(_COMPILER_CANDIDATES)} is on PATH and $CC is not set"


@functools.lru_cache(maxsize=16)
def _compiler_version_cached(argv: tuple[str, ...], mtime_ns: int) -> str:
    # mtime_ns is part of the key so that an upgraded compiler is noticed in a long process.
    del mtime_ns
    try:
        proc = subprocess.run([*argv, "--version"], capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired) as err:
        return f"unknown ({err})"
    lines = (proc.stdout or proc.stderr).strip().splitlines()
    return lines[0] if lines else "unknown"


def _compiler_version(argv: Sequence[str]) -> str:
    """First line of ``<compiler> --version``: it goes into the cache key."""
    try:
        mtime = os.stat(argv[0]).st_mtime_ns
    except OSError:
        mtime = 0
    return _compiler_version_cached(tuple(argv), mtime)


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
                f"no C compiler found ({_no_compiler_reason()}); using CasADi's virtual machine",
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
    ):
        self.name = name
        self.path = path
        self.source_path = source_path
        self.hash = key
        self.build_seconds = build_seconds
        self.from_cache = from_cache
        self._functions = functions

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


def _cache_key(source: str, command: Sequence[str], flags: Sequence[str], version: str,
               lanes_source: str = "") -> str:
    h = hashlib.sha256()
    # Length-prefixed fields so that no two different inputs concatenate to the same bytes.
    fields = [
        f"tetherocp-codegen-recipe={_RECIPE_VERSION}",
        f"casadi={ca.__version__}",
        "command=" + "\0".join(command),
        "flags=" + "\0".join(flags),
        f"compiler-version={version}",
        source,
        "lanes=" + lanes_source,
    ]
    for field in fields:
        data = field.encode()
        h.update(len(data).to_bytes(8, "little"))
        h.update(data)
    return h.hexdigest()


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _read_entry(path: Path) -> bytes | None:
    """The bytes of a cache entry, or None when it is missing or not to be trusted.

    An entry is trusted only if it is a regular file (not a symlink: O_NOFOLLOW), owned by
    this user and not writable by group or others; checked on the open descriptor, so the
    checks and the read concern the same file.
    """
    flags = os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC | os.O_NONBLOCK
    try:
        fd = os.open(path, flags)
    except OSError:  # missing, or a symlink (ELOOP)
        return None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_uid != os.getuid() or \
                st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
            return None
        with os.fdopen(os.dup(fd), "rb") as fh:
            return fh.read()
    except OSError:
        return None
    finally:
        os.close(fd)


def _verified(so_path: Path, sidecar: Path) -> bytes | None:
    """The library's bytes when they are trusted entries and their sha256 equals the one
    recorded in ``sidecar``; None otherwise."""
    record = _read_entry(sidecar)
    data = _read_entry(so_path)
    if record is None or data is None:
        return None
    fields = record.decode("ascii", "replace").split()
    if not fields or hashlib.sha256(data).hexdigest() != fields[0]:
        return None
    return data


def _write_private(path: Path, data: bytes, durable: bool = True) -> None:
    """Write ``data`` to a new file readable and writable by its owner only.

    ``durable`` forces it to disk before returning: cache entries must survive a crash,
    the throw-away copy a load makes need not (the fsync cost ~8 ms a library).
    """
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)
        if durable:
            fh.flush()
            os.fsync(fh.fileno())


@contextmanager
def _locked(lock_path: Path):
    """Exclusive flock on ``lock_path`` for the duration of the block."""
    fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        # Closing releases the lock. The lock file itself stays: unlinking it would let a
        # waiter lock an unlinked inode while a newcomer locks a fresh one.
        os.close(fd)


def _build(command: Sequence[str], flags: Sequence[str], source: str, directory: Path, stem: str,
           lanes_source: str = "") -> float:
    """Compile ``source`` into ``<directory>/<stem>.so`` (plus .c and .sha256); return seconds.

    ``lanes_source``, when not empty, is the C++ of the lane kernels the C calls
    (:mod:`tetherocp.codegen.lanes`), built into the same library and kept as ``.cpp``.
    Everything is produced in a private temporary directory and moved into place with
    os.replace in the order .c (.cpp), .so, .sha256, so no reader sees a partial file and
    an interrupted build leaves at worst a library without a sidecar (which is rebuilt).
    """
    # Leftovers of builds that were killed: safe to remove because we hold this entry's
    # lock, so no live process is building it.
    for stale in directory.glob(f".build-{stem}-*"):
        shutil.rmtree(stale, ignore_errors=True)
    work = Path(tempfile.mkdtemp(prefix=f".build-{stem}-", dir=directory))
    try:
        c_name, so_name = f"{stem}.c", f"{stem}.so"
        _write_private(work / c_name, source.encode())
        sources, suffixes = [c_name], [".c"]
        if lanes_source:
            _write_private(work / f"{stem}.cpp", lanes_source.encode())
            sources.append(f"{stem}.cpp")
            suffixes.append(".cpp")
        # Compile with relative names inside ``work`` so that nothing in the output (e.g.
        # the STT_FILE symbol) depends on the temporary directory's random name.
        cmd = [*command, *flags, *_FIXED_FLAGS, *(_LANES_FLAGS if lanes_source else ()),
               "-o", so_name, *sources, "-lm"]
        # The compiler's own temporary files go into ``work`` too: then a full disk while
        # building is always the cache's, and a full /tmp does not stop a build.
        env = {**os.environ, "TMPDIR": str(work)}
        t0 = time.perf_counter()
        try:
            proc = subprocess.run(cmd, cwd=work, capture_output=True, text=True, env=env)
        except OSError as err:
            raise CompilerUnavailable(f"cannot run the C compiler {command[0]!r}: {err}") from err
        seconds = time.perf_counter() - t0
        if proc.returncode != 0 or not (work / so_name).is_file():
            for code in _COMPILER_WRITE_ERRNOS:
                if os.strerror(code) in proc.stderr:
                    raise OutputWriteError(directory / so_name, os.strerror(code)[:1].lower()
                                           + os.strerror(code)[1:] + " (the C compiler could "
                                           "not write the library)", code)
            tail = proc.stderr.strip()[-_STDERR_TAIL_CHARS:]
            raise CompilerError(
                f"C compiler failed (exit status {proc.returncode}) building {stem}.so\n"
                f"command: {shlex.join(cmd)}\n"
                f"stderr (tail):\n{tail}",
                cmd,
                proc.returncode,
                proc.stderr,
            )
        so_tmp = work / so_name
        os.chmod(so_tmp, 0o600)
        digest = _sha256_file(so_tmp)
        _write_private(work / f"{stem}.sha256", f"{digest}  {so_name}\n".encode())
        for suffix in (*suffixes, ".so", ".sha256"):
            os.replace(work / f"{stem}{suffix}", directory / f"{stem}{suffix}")
        return seconds
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _load(directory: Path, so_name: str, data: bytes, names: Iterable[str]) -> dict[str, ca.Function]:
    """Load ``names`` from a private copy of exactly the bytes whose hash was checked.

    dlopen takes a path, so loading the cache entry itself would leave a window between
    the hash check and the load in which the file could be replaced. Instead the checked
    bytes are written to a fresh directory only this process knows (mkdtemp: 0o700, random
    name), loaded from there and removed; the loaded library stays mapped. The copy has
    the entry's file name, under a unique directory, so the dynamic loader never mistakes
    it for another library it already holds.
    """
    for stale in directory.glob(".load-*"):
        # Copies of processes killed while loading (a load takes milliseconds).
        with contextlib.suppress(OSError):
            if time.time() - stale.lstat().st_mtime > 3600:
                shutil.rmtree(stale, ignore_errors=True)
    work = Path(tempfile.mkdtemp(prefix=".load-", dir=directory))
    try:
        copy = work / so_name
        _write_private(copy, data, durable=False)
        return {fname: ca.external(fname, str(copy)) for fname in names}
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _drop(path: Path) -> None:
    """Remove an untrusted or stale cache entry (a symlink itself, never its target)."""
    try:
        path.unlink(missing_ok=True)
    except OSError as err:
        raise CacheError(f"cache entry {path} is not a regular file and cannot be removed "
                         f"({err.strerror}); remove it by hand") from None


def compile_functions(
    functions: Sequence[ca.Function],
    name: str,
    flags: Sequence[str] = ("-O3",),
) -> CompiledLibrary:
    """Generate C for ``functions``, build (or reuse) a cached shared library, load it.

    Parameters
    ----------
    functions : sequence of casadi.Function
        Functions to put in one library. Their names must be distinct C identifiers;
        Functions they call are generated along with them.
    name : str
        Library name (a C identifier): file prefix and prefix of internal C symbols.
    flags : sequence of str
        Compiler flags besides ``-fPIC -shared`` (e.g. ``("-O3",)``, ``("-O1", "-g")``).
        ``-march=native`` is allowed; the compiler version is in the cache key but the
        CPU is not, so do not share such a cache between machines.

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
        The cache directory is unsafe (see :func:`cache_dir`).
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
    flags = tuple(str(flag) for flag in flags)

    command = find_compiler()
    if command is None:
        raise CompilerUnavailable(
            f"no C compiler found ({_no_compiler_reason()}); install gcc or clang, set $CC, "
            f"or use backend='vm'"
        )
    source = _generate_source(functions, name)
    source, lanes_source = lanes.rewrite(source, [codegen_form(f) for f in functions], name,
                                         command)
    # only when the source marks its API with the macro, else nothing would be exported
    if "CASADI_SYMBOL_EXPORT" in source:
        flags = (*flags, *_VISIBILITY_FLAGS)
    key = _cache_key(source, command, flags, _compiler_version(command), lanes_source)
    directory = cache_dir()
    stem = f"{name}-{key[:16]}"
    so_path = directory / f"{stem}.so"
    sidecar = directory / f"{stem}.sha256"

    build_seconds, from_cache = 0.0, True
    data = _verified(so_path, sidecar)
    if data is None:
        try:
            with _locked(directory / f"{stem}.lock"):
                # Another process may have finished the build while we waited for the lock.
                data = _verified(so_path, sidecar)
                if data is None:
                    # A library that fails verification (or is a symlink, or not ours) is
                    # never loaded: drop it with its sidecar so a failed rebuild cannot
                    # leave it looking current.
                    for stale in (sidecar, so_path):
                        _drop(stale)
                    with progress.task(_building_text(functions, source, lanes_source,
                                                      directory), delay=0.0):
                        build_seconds = _build(command, flags, source, directory, stem,
                                               lanes_source)
                    from_cache = False
                    data = _verified(so_path, sidecar)
                    if data is None:
                        raise CacheError(f"cache entry {so_path} changed right after it was "
                                         "built")
        except OSError as exc:
            # Writing the entry failed (full disk, quota, I/O error, a failed rename); the
            # build's temporary folder is gone and no partial entry is visible.
            raise write_error(so_path, exc) from None
    try:
        functions = _load(directory, so_path.name, data, names)
    except OSError as exc:
        raise write_error(directory, exc, "loading a kernel writes a private copy of it "
                          "there") from None
    return CompiledLibrary(
        name=name,
        path=so_path,
        source_path=directory / f"{stem}.c",
        key=key,
        build_seconds=build_seconds,
        from_cache=from_cache,
        functions=functions,
    )


def _building_text(functions: Sequence[ca.Function], source: str, lanes_source: str,
                   directory: Path) -> str:
    """What a build is about to do, for the progress line: a build of a large kernel takes
    the compiler tens of seconds, and happens once per kernel and machine."""
    lines = source.count("\n") + lanes_source.count("\n")
    size = f"{lines / 1000:.0f}k lines of C" if lines >= 1000 else f"{lines} lines of C"
    home = Path.home()
    where = f"~/{directory.relative_to(home)}" if directory.is_relative_to(home) else directory
    k = len(functions)
    return f"compiling {k} kernel{'s' if k != 1 else ''}, {size} (first run only; cached in {where})"


def compiled(f: ca.Function, flags: Sequence[str] = ("-O3",)) -> ca.Function:
    """Compiled version of one Function (a library named after it).

    Parameters
    ----------
    f : casadi.Function
        Function to compile.
    flags : sequence of str
        Compiler flags, as in :func:`compile_functions`.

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
    flags: Sequence[str] = ("-O3",),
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
    flags : sequence of str
        Compiler flags when compiling.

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
