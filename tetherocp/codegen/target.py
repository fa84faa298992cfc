"""What the kernels are built for: the portable baseline, or the processor they run on.

Two builds (:class:`Build`):

* ``portable``: ``-O3`` for the architecture's baseline (x86-64: SSE2), maps over points
  run two at a time (:mod:`.lanes`), every libm call scalar. The bits of a result do not
  depend on the processor's vector extensions, only on libm's run-time choices.
* ``native`` (the default): ``-O3 -march=native -ffp-contract=fast`` — the compiler may
  use every instruction of this processor and contract ``a * b + c`` into one fused
  multiply-add — with maps run four points at a time in AVX2 registers, sin, cos, exp,
  ... evaluated four at a time by glibc's vector math library (``libmvec``) where it links,
  and the filter's QRs by LAPACK's ``dgeqrf`` (:mod:`.lapack`).
  The resolved target (the compiler's reading of ``-march=native``: CPU name and feature
  flags) is part of the kernel cache's key, so a cache is never shared across processors.

The numbers of the two builds, and of CasADi's virtual machine, agree within the suite's
numerical contract (docs/testing.rst): a fused multiply-add rounds once where two
operations round twice, and libmvec's functions are accurate to 4 ulp where libm's are
to 1. Each build is deterministic on one machine: the same inputs give the same bits.

``$TETHEROCP_BUILD`` (``native`` or ``portable``) chooses the build; the native one falls
back to the portable one, with one :class:`RuntimeWarning` per process, when the compiler
cannot resolve ``-march=native``, when the processor has no AVX2, or when a native build
fails.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import os
import platform
import re
import subprocess
import tempfile
import warnings
from collections.abc import Sequence
from pathlib import Path

__all__ = [
    "BUILD_ENV",
    "NATIVE_FLAGS",
    "PORTABLE_FLAGS",
    "Build",
    "BuildKind",
    "default_build",
    "mvec_symbol",
    "native_build",
    "native_build_failed",
    "native_target",
    "requested_build",
    "vector_math_links",
    "warn_once",
]

#: Environment variable that chooses the build: ``native`` (default) or ``portable``.
BUILD_ENV = "TETHEROCP_BUILD"

#: Flags of the portable build: the baseline instruction set, no contraction beyond it.
PORTABLE_FLAGS = ("-O3",)

#: Flags of the native build. GCC contracts by default in its GNU dialects and clang only
#: within one expression; saying it makes both contract the same way.
NATIVE_FLAGS = ("-O3", "-march=native", "-ffp-contract=fast")

#: The libmvec library, and the functions the lane kernels take from it: glibc 2.35 and
#: later have them all (AVX2 names ``_ZGVdN4v_<f>``, ``_ZGVdN4vv_<f>`` for two arguments);
#: 2.22 to 2.34 the first five.
_MVEC_LIB = "-lmvec"
_MVEC_ALL = ("sin", "cos", "exp", "log", "pow", "tan", "asin", "acos", "atan", "sinh",
             "cosh", "tanh", "atan2")
_MVEC_CORE = _MVEC_ALL[:5]
_MVEC_BINARY = frozenset({"pow", "atan2"})


def mvec_symbol(name: str) -> str:
    """libmvec's AVX2 (four-double) symbol of the libm function ``name``.

    Parameters
    ----------
    name : str
        A libm function, e.g. ``"sin"`` or ``"atan2"``.

    Returns
    -------
    str
        The vector ABI name, e.g. ``_ZGVdN4v_sin`` or ``_ZGVdN4vv_atan2``.
    """
    return f"_ZGVdN4{'vv' if name in _MVEC_BINARY else 'v'}_{name}"


def _mvec_probe(names: Sequence[str]) -> str:
    """A C program that calls the AVX2 variant of every function in ``names``."""
    decls, calls = [], []
    for name in names:
        args = "v4, v4" if name in _MVEC_BINARY else "v4"
        decls.append(f"extern v4 {mvec_symbol(name)}({args});")
        calls.append(f"y += {mvec_symbol(name)}({'x, x' if name in _MVEC_BINARY else 'x'});")
    return ("typedef double v4 __attribute__((vector_size(32)));\n" + "\n".join(decls)
            + "\nint main(void) { v4 x = {0.1, 0.2, 0.3, 0.4}, y = x;\n" + "\n".join(calls)
            + "\nreturn y[0] > 100.0; }\n")


#: Words of the resolved target that matter for the kernels' bytes: -march=, -m…, and
#: clang's -target-cpu / -target-feature pairs.
_TARGET_WORD = re.compile(r'"?(-march=[\w.-]+|-m[\w.-]+|\+[\w.-]+|-[\w.-]+(?=")|'
                          r'-target-cpu|-target-feature)"?')


class BuildKind(enum.StrEnum):
    """Which build: ``"native"`` or ``"portable"``."""

    NATIVE = "native"
    PORTABLE = "portable"


@dataclasses.dataclass(frozen=True)
class Build:
    """How a library of kernels is compiled.

    Parameters
    ----------
    kind : BuildKind
        ``native`` or ``portable``.
    flags : tuple of str
        Compiler flags besides those the compiler module always adds.
    lanes : int
        Points per call of a lane kernel (:mod:`.lanes`): 2 (SSE2, NEON) or 4 (AVX2).
    vector_math : tuple of str or None
        The libm functions the lane kernels take from libmvec, four at a time (4 lanes
        only). None: all that link (:func:`vector_math_links`), found out when a library
        with lane kernels is built (:meth:`resolved`), so that other processes do not
        pay for the probe.
    target : str
        The resolved ``-march=native`` (empty for the portable build): part of the cache
        key.
    lapack_qr : bool
        Whether the filter's QRs call LAPACK's ``dgeqrf`` (:mod:`.lapack`).
    """

    kind: BuildKind
    flags: tuple[str, ...]
    lanes: int = 2
    vector_math: tuple[str, ...] | None = ()
    target: str = ""
    lapack_qr: bool = False

    @classmethod
    def portable(cls, flags: Sequence[str] = PORTABLE_FLAGS) -> Build:
        """The portable build, with ``flags`` (default ``-O3``).

        Parameters
        ----------
        flags : sequence of str
            Compiler flags.

        Returns
        -------
        Build
            Two lanes, scalar libm, no target in the key.
        """
        return cls(BuildKind.PORTABLE, tuple(str(f) for f in flags))

    def resolved(self, command: Sequence[str]) -> Build:
        """This build with :attr:`vector_math` found out (the libmvec probe) if it is None.

        Parameters
        ----------
        command : sequence of str
            The C compiler command.

        Returns
        -------
        Build
            The same build with a tuple of functions.
        """
        if self.vector_math is not None:
            return self
        names = vector_math_links(tuple(command)) if self.lanes == 4 else ()
        return dataclasses.replace(self, vector_math=names)

    @property
    def link_flags(self) -> tuple[str, ...]:
        """Libraries the shared object links besides libm."""
        return (_MVEC_LIB,) if self.vector_math else ()

    def key_fields(self) -> list[str]:
        """What the cache key takes from the build (besides the flags).

        Returns
        -------
        list of str
            ``name=value`` fields: kind, lanes, libmvec functions, resolved target and
            machine.
        """
        return [f"build={self.kind.value}", f"lanes={self.lanes}",
                "vector_math=" + ",".join(self.vector_math or ()), f"target={self.target}",
                f"lapack_qr={int(self.lapack_qr)}", f"machine={platform.machine()}"]

    def describe(self) -> str:
        """One line for messages: the kind, flags, lanes and libm.

        Returns
        -------
        str
            E.g. ``native build (-O3 -march=native -ffp-contract=fast; 4 lanes, libmvec)``.
        """
        libm = ("libmvec (if it links)" if self.vector_math is None
                else "libmvec" if self.vector_math else "scalar libm")
        return f"{self.kind.value} build ({' '.join(self.flags)}; {self.lanes} lanes, {libm})"


_WARNED: set[str] = set()

#: Compiler commands whose native build failed in this process: they build portable from
#: then on, so the failure costs one compiler run and one warning.
_NATIVE_FAILED: set[tuple[str, ...]] = set()


def warn_once(message: str) -> None:
    """A :class:`RuntimeWarning` with ``message``, once per process.

    Parameters
    ----------
    message : str
        The warning's text; a second call with the same text is silent.
    """
    if message not in _WARNED:
        _WARNED.add(message)
        warnings.warn(message, RuntimeWarning, stacklevel=3)


@functools.lru_cache(maxsize=8)
def native_target(command: tuple[str, ...]) -> str | None:
    """The compiler's resolved ``-march=native``: CPU name and feature flags, or None.

    Parameters
    ----------
    command : tuple of str
        The C compiler command.

    Returns
    -------
    str or None
        The target words of the compile command the driver would run (``-###``), e.g.
        ``-march=znver3 -mmmx ... -mavx2 ...`` for GCC or ``-target-cpu znver3
        -target-feature +avx2 ...`` for clang; None when the compiler rejects
        ``-march=native``.
    """
    proc = _driver_query(command, "-march=native")
    if proc is None:
        return None
    # The driver's -### lists the commands it would run; the first that names the resolved
    # target is the compiler proper (cc1, or clang -cc1).
    for line in proc.stderr.splitlines():
        if "-march=" in line or "-target-cpu" in line:
            words = [m.group(1) for m in _TARGET_WORD.finditer(line)
                     if "-march=native" not in m.group(1)]
            target = " ".join(w for w in words if w.startswith(("-march=", "-m", "+", "-target")))
            if "-march=" in target or "-target-cpu" in target:
                return target
    return None


@functools.lru_cache(maxsize=8)
def _driver_runs(command: tuple[str, ...]) -> bool:
    """Whether the compiler driver answers the target query without ``-march=native``."""
    return _driver_query(command) is not None


def _driver_query(command: Sequence[str], *flags: str) -> subprocess.CompletedProcess | None:
    """The driver's ``-###`` answer (the commands it would run) with ``flags``, or None
    when it cannot be run or fails."""
    try:
        proc = subprocess.run([*command, *flags, "-###", "-E", "-x", "c", os.devnull],
                              capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.SubprocessError):
        return None
    return proc if proc.returncode == 0 else None


def _has_avx2(target: str) -> bool:
    """Whether the resolved target enables AVX2 (GCC ``-mavx2``, clang ``+avx2``)."""
    return bool(re.search(r"(^|\s)(-mavx2|\+avx2)(\s|$)", target))


def _links(command: tuple[str, ...], names: Sequence[str]) -> bool:
    """Whether the probe calling ``names`` compiles, links and runs."""
    with tempfile.TemporaryDirectory(prefix="tetherocp-mvec-") as tmp:
        (Path(tmp) / "probe.c").write_text(_mvec_probe(names))
        try:
            build = subprocess.run([*command, "-mavx2", "probe.c", "-o", "probe", _MVEC_LIB,
                                    "-lm"], cwd=tmp, capture_output=True, timeout=60)
            if build.returncode != 0:
                return False
            # run it: a library that links but lacks a symbol fails only when loaded
            return subprocess.run([str(Path(tmp) / "probe")], capture_output=True,
                                  timeout=60).returncode == 0
        except (OSError, subprocess.SubprocessError):
            return False


@functools.lru_cache(maxsize=8)
def vector_math_links(command: tuple[str, ...]) -> tuple[str, ...]:
    """The libm functions whose libmvec AVX2 variants link and load with ``command``.

    Parameters
    ----------
    command : tuple of str
        The C compiler command.

    Returns
    -------
    tuple of str
        All of sin, cos, exp, log, pow, tan, asin, acos, atan, sinh, cosh, tanh, atan2 on
        glibc >= 2.35; sin, cos, exp, log, pow on 2.22 to 2.34; none elsewhere (no glibc,
        not x86-64, or a compiler without ``-mavx2``).
    """
    for names in (_MVEC_ALL, _MVEC_CORE):
        if _links(command, names):
            return names
    return ()


def requested_build() -> BuildKind:
    """The build ``$TETHEROCP_BUILD`` asks for (``native`` when unset).

    Returns
    -------
    BuildKind
        The requested kind.

    Raises
    ------
    ValueError
        For a value other than ``native`` or ``portable``.
    """
    value = os.environ.get(BUILD_ENV, "").strip().lower() or BuildKind.NATIVE.value
    try:
        return BuildKind(value)
    except ValueError:
        raise ValueError(f"${BUILD_ENV}={value!r}: expected 'native' or 'portable'") from None


def native_build(command: Sequence[str], lanes: int = 4,
                 vector_math: Sequence[str] | None = None) -> Build | None:
    """The native build for this processor, or None (with one warning) when there is none.

    Parameters
    ----------
    command : sequence of str
        The C compiler command.
    lanes : {4, 2}
        Points per lane-kernel call; 2 gives the native flags with SSE-width lanes (for
        measuring what each change gives).
    vector_math : sequence of str, optional
        The functions to take from libmvec; default: all that link
        (:func:`vector_math_links`, probed when first needed). Ignored with 2 lanes.

    Returns
    -------
    Build or None
        None when the compiler cannot resolve ``-march=native`` or the processor has no
        AVX2; a warning then says the portable build is used.
    """
    command = tuple(command)
    if command in _NATIVE_FAILED:
        return None
    target = native_target(command)
    if target is None:
        if not _driver_runs(command):
            # a compiler that runs nothing: its build error will say so, in one line
            return None
        warn_once(f"the C compiler {command[0]!r} cannot build for -march=native; "
                  f"kernels are built portable (${BUILD_ENV}=portable silences this)")
        return None
    if not _has_avx2(target):
        warn_once("this processor has no AVX2; kernels are built portable "
                  f"(${BUILD_ENV}=portable silences this)")
        return None
    if lanes != 4:
        vector_math = ()
    return Build(BuildKind.NATIVE, NATIVE_FLAGS, lanes=lanes,
                 vector_math=None if vector_math is None else tuple(vector_math),
                 target=target, lapack_qr=True)


def native_build_failed(command: Sequence[str], reason: str) -> None:
    """Record that a native build with ``command`` failed: warn once, build portable after.

    Parameters
    ----------
    command : sequence of str
        The C compiler command.
    reason : str
        The first line of the compiler's error, for the warning.
    """
    if tuple(command) not in _NATIVE_FAILED:
        _NATIVE_FAILED.add(tuple(command))
        warn_once(f"a native build failed ({reason}); kernels are built portable from now "
                  f"on (${BUILD_ENV}=portable silences this)")


def default_build(command: Sequence[str]) -> Build:
    """The build kernels get without asking: ``$TETHEROCP_BUILD``, native by default.

    Parameters
    ----------
    command : sequence of str
        The C compiler command.

    Returns
    -------
    Build
        The native build, or the portable one when asked for or when there is no native
        one (:func:`native_build` warns then).
    """
    if requested_build() is BuildKind.PORTABLE:
        return Build.portable()
    return native_build(command) or Build.portable()
