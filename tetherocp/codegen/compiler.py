"""The C compiler: finding it, its version, and building a shared library with it.

:func:`find_compiler` chooses the command (``$CC``, else ``cc``, ``gcc``, ``clang``), its
version line goes into the kernel cache's key (:func:`compiler_version`), and
:func:`build_library` runs it on generated sources in a private directory, turning its
failures into errors that carry the command and the tail of its standard error. What is
built where, and when, is the cache's business (:mod:`tetherocp.codegen.cache`).
"""

from __future__ import annotations

import errno
import functools
import os
import shlex
import shutil
import subprocess
import time
from collections.abc import Sequence
from pathlib import Path

from tetherocp.io import OutputWriteError

__all__ = [
    "VISIBILITY_FLAGS",
    "CodegenError",
    "CompilerError",
    "CompilerUnavailable",
    "build_library",
    "compiler_version",
    "find_compiler",
    "no_compiler_reason",
]

#: Flags always passed: position-independent code in a shared object.
_FIXED_FLAGS = ("-fPIC", "-shared")

#: Export only the Functions' API (what CasADi marks CASADI_SYMBOL_EXPORT). The generated
#: runtime helpers (casadi_sq, casadi_copy, ...) are plain global functions; in a shared
#: object every call to them would go through the PLT and could not be inlined (a global
#: symbol may be interposed), which costs ~15 % in arithmetic-heavy kernels.
VISIBILITY_FLAGS = ("-fvisibility=hidden",
                    '-DCASADI_SYMBOL_EXPORT=__attribute__((visibility("default")))')

#: Added when the library has lane kernels (C++, built by the same command): they use no
#: exceptions, so the library needs no C++ runtime.
_LANES_FLAGS = ("-fno-exceptions",)

#: The compilers tried, in order, when $CC is not set.
_COMPILER_CANDIDATES = ("cc", "gcc", "clang")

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

    Parameters
    ----------
    message : str
        What failed, with the command and the tail of its stderr.
    command : sequence of str
        The command that was run.
    returncode : int
        Its exit status.
    stderr : str
        Its complete standard error.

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


def no_compiler_reason() -> str:
    """Why :func:`find_compiler` found nothing, for messages.

    Returns
    -------
    str
        The ``$CC`` that is not an executable, or the candidates that are not on ``$PATH``.
    """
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


def compiler_version(argv: Sequence[str]) -> str:
    """First line of ``<compiler> --version``: it goes into the kernel cache's key.

    Parameters
    ----------
    argv : sequence of str
        The compiler command, as :func:`find_compiler` returns it.

    Returns
    -------
    str
        The version line, or ``"unknown (…)"`` when the compiler cannot say. Cached per
        command and modification time of the executable, so an upgraded compiler is
        noticed in a long process.
    """
    try:
        mtime = os.stat(argv[0]).st_mtime_ns
    except OSError:
        mtime = 0
    return _compiler_version_cached(tuple(argv), mtime)


def build_library(command: Sequence[str], flags: Sequence[str], sources: Sequence[str],
                  so_name: str, work: Path, destination: Path,
                  libraries: Sequence[str] = ()) -> float:
    """Run the C compiler on ``sources`` inside ``work``, producing ``work/so_name``.

    Parameters
    ----------
    command : sequence of str
        The compiler command (:func:`find_compiler`).
    flags : sequence of str
        Flags besides the fixed ``-fPIC -shared`` (and ``-fno-exceptions`` when one of the
        sources is C++).
    sources : sequence of str
        File names inside ``work``: the C (``.c``) and C++ (``.cpp``) sources of one
        library.
    so_name : str
        File name of the shared library to produce inside ``work``.
    work : pathlib.Path
        A private directory holding the sources; the compiler runs there, with its own
        temporary files there too.
    destination : pathlib.Path
        Where the library is going, named in the error when the compiler cannot write it.
    libraries : sequence of str, optional
        Libraries to link besides libm (e.g. ``-lmvec``), after the sources.

    Returns
    -------
    float
        Wall time of the compiler run, in seconds.

    Raises
    ------
    CompilerUnavailable
        The compiler cannot be run.
    CompilerError
        The compiler failed; the message carries the command and the tail of its stderr.
    tetherocp.io.OutputWriteError
        The compiler could not write its output (full disk, quota, I/O error).
    """
    # Relative names inside ``work``, so that nothing in the output (e.g. the STT_FILE
    # symbol) depends on the temporary directory's random name.
    has_cxx = any(source.endswith(".cpp") for source in sources)
    cmd = [*command, *flags, *_FIXED_FLAGS, *(_LANES_FLAGS if has_cxx else ()),
           "-o", so_name, *sources, *libraries, "-lm"]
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
                raise OutputWriteError(destination, os.strerror(code)[:1].lower()
                                       + os.strerror(code)[1:] + " (the C compiler could "
                                       "not write the library)", code)
        tail = proc.stderr.strip()[-_STDERR_TAIL_CHARS:]
        raise CompilerError(
            f"C compiler failed (exit status {proc.returncode}) building {so_name}\n"
            f"command: {shlex.join(cmd)}\n"
            f"stderr (tail):\n{tail}",
            cmd,
            proc.returncode,
            proc.stderr,
        )
    return seconds
