"""Maps over points, run two or four points at a time in the lanes of a vector register.

The SR-UKF evaluates its model at every sigma point: the same instructions on different
data. In the generated C a ``Function.map`` is a loop of scalar calls, which the
compilers do not vectorise. This module gives such maps a vector form:

* :func:`lane_map` is the map to build graphs with (a ``serial`` map under a name that
  marks it, so the VM and every other use see an ordinary map);
* :func:`rewrite` (called by :func:`tetherocp.codegen.compile_functions`) finds the marked
  maps of the Functions being compiled, generates their point Function once more as C++
  with ``casadi_real`` a vector type of two or four doubles (:func:`lane_header`), and
  replaces each map's loop in the C source by one that packs points into the lanes, calls
  that kernel and unpacks.

Each lane performs the point Function's operations in the same order. With two lanes (the
portable build, :mod:`.target`) elementary arithmetic on a vector register is IEEE
arithmetic per lane and every libm function is called lane by lane, so the results equal
the scalar loop's bit for bit (tested); two doubles are what the x86-64 baseline (SSE2)
and AArch64 (NEON) registers hold. With four lanes (the native build: AVX2) the compiler
may fuse multiply-adds and sin, cos, exp, ... may come from libmvec four at a time, so
the results agree with the scalar loop within the numerical contract instead. Without a
C++ compiler the maps stay scalar loops.
"""

from __future__ import annotations

import functools
import hashlib
import re
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass

import casadi as ca

from tetherocp.codegen.target import mvec_symbol

__all__ = ["LANE_HEADER", "PREFIX", "cxx_available", "has_marked_maps", "lane_header",
           "lane_map", "rewrite"]

#: Name prefix of the maps :func:`rewrite` gives vector lanes.
PREFIX = "lanes"

#: The C++ lane type and the operations CasADi's generated point code uses on it; the
#: vector width and the functions from libmvec are filled in by :func:`lane_header`.
_HEADER_TEMPLATE = r"""
#include <math.h>
typedef double tetherocp_lane_vec __attribute__((vector_size(@BYTES@)));
struct tetherocp_lane {
  tetherocp_lane_vec v;
  tetherocp_lane() = default;
  constexpr tetherocp_lane(double x) : v{@SPLAT@} {}
  constexpr tetherocp_lane(tetherocp_lane_vec x) : v(x) {}
};
typedef tetherocp_lane TL;
static inline TL operator+(TL a, TL b) { return a.v + b.v; }
static inline TL operator-(TL a, TL b) { return a.v - b.v; }
static inline TL operator*(TL a, TL b) { return a.v * b.v; }
static inline TL operator/(TL a, TL b) { return a.v / b.v; }
static inline TL operator-(TL a) { return -a.v; }
static inline TL operator+(TL a) { return a; }
static inline TL& operator+=(TL& a, TL b) { a.v += b.v; return a; }
static inline TL& operator-=(TL& a, TL b) { a.v -= b.v; return a; }
static inline TL& operator*=(TL& a, TL b) { a.v *= b.v; return a; }
static inline TL& operator/=(TL& a, TL b) { a.v /= b.v; return a; }
#define TETHEROCP_LANEWISE(F) \
  static inline TL F(TL a) { return tetherocp_lane_vec{@UNARY@}; }
#define TETHEROCP_LANEWISE2(F) \
  static inline TL F(TL a, TL b) { return tetherocp_lane_vec{@BINARY@}; }
#define TETHEROCP_VECTOR(F, S) extern "C" tetherocp_lane_vec S(tetherocp_lane_vec); \
  static inline TL F(TL a) { return S(a.v); }
#define TETHEROCP_VECTOR2(F, S) \
  extern "C" tetherocp_lane_vec S(tetherocp_lane_vec, tetherocp_lane_vec); \
  static inline TL F(TL a, TL b) { return S(a.v, b.v); }
@FUNCTIONS@
#define casadi_real tetherocp_lane
"""

#: The libm functions of the point code, each lane by lane unless taken from libmvec.
_UNARY = ("sin", "cos", "tan", "asin", "acos", "atan", "sinh", "cosh", "tanh", "exp", "log",
          "sqrt", "floor", "ceil")
_BINARY = ("atan2", "pow")


def lane_header(lanes: int = 2, vector_math: Sequence[str] = ()) -> str:
    """The C++ lane type of ``lanes`` doubles and its operations.

    Parameters
    ----------
    lanes : {2, 4}
        Doubles per vector: 2 (16 bytes: SSE2, NEON) or 4 (32 bytes: AVX2).
    vector_math : sequence of str
        Functions evaluated by libmvec's AVX2 variants, four lanes in one call
        (:func:`tetherocp.codegen.target.mvec_symbol`); the others lane by lane.

    Returns
    -------
    str
        C++ declarations; ``casadi_real`` is defined as the lane type.
    """
    lines = []
    for name in (*_UNARY, *_BINARY):
        two = "2" if name in _BINARY else ""
        if name in vector_math:
            lines.append(f"TETHEROCP_VECTOR{two}({name}, {mvec_symbol(name)})")
        else:
            lines.append(f"TETHEROCP_LANEWISE{two}({name})")
    lane = range(int(lanes))
    return (_HEADER_TEMPLATE.replace("@BYTES@", str(8 * int(lanes)))
            .replace("@SPLAT@", ", ".join("x" for _ in lane))
            .replace("@UNARY@", ", ".join(f"::F(a.v[{k}])" for k in lane))
            .replace("@BINARY@", ", ".join(f"::F(a.v[{k}], b.v[{k}])" for k in lane))
            .replace("@FUNCTIONS@", "\n".join(lines)))


#: The two-lane header (the portable build's).
LANE_HEADER = lane_header()

#: SX operations the lane type provides: a point Function with any other (a comparison,
#: a conditional, fmin/fmax, or fabs, which CasADi writes as a conditional) keeps its
#: scalar loop.
_LANE_OPS = frozenset(getattr(ca, f"OP_{op}") for op in (
    "INPUT", "OUTPUT", "CONST", "ASSIGN", "ADD", "SUB", "MUL", "DIV", "NEG", "SQ", "TWICE",
    "SIN", "COS", "TAN", "ASIN", "ACOS", "ATAN", "SINH", "COSH", "TANH", "EXP", "LOG",
    "SQRT", "FLOOR", "CEIL", "ATAN2", "POW", "CONSTPOW"))


@dataclass(frozen=True)
class _LaneMap:
    """A marked map found in a graph: its point Function, size and shared inputs."""

    name: str
    point: ca.Function
    n: int
    shared: tuple[int, ...]


def lane_map(point: ca.Function, n: int, shared: Sequence[int]) -> ca.Function:
    """``point.map(..., "serial", n, shared, [])``, marked for vector lanes in generated C.

    Parameters
    ----------
    point : casadi.Function
        The per-point Function (an SXFunction; others keep the scalar loop).
    n : int
        Number of points.
    shared : sequence of int
        Inputs given once for all points.

    Returns
    -------
    casadi.Function
        The map, named ``lanes<n>_<point>_<hash>`` (the hash of the point Function keeps
        maps of different Functions of one name apart in a library).
    """
    digest = hashlib.sha256(point.serialize().encode()).hexdigest()[:10]
    name = f"{PREFIX}{int(n)}_{point.name()}_{digest}"
    return point.map(name, "serial", int(n), list(shared), [])


_MARKED = re.compile(rf"{PREFIX}\d+_\w+_[0-9a-f]{{10}}\Z")
_MARKER = re.compile(rf"^/\* {PREFIX}\d+_\w+_[0-9a-f]{{10}}:", re.MULTILINE)


def _marked_maps(functions: Sequence[ca.Function]) -> list[_LaneMap]:
    """The marked maps called by ``functions`` that lanes can run, by name."""
    found: dict[str, _LaneMap] = {}
    for f in functions:
        for g in [f, *f.find_functions()]:
            name = g.name()
            if name in found or not _MARKED.match(name):
                continue
            points = [h for h in g.find_functions() if h.is_a("SXFunction")]
            if len(points) != 1:
                continue
            point = points[0]
            n = int(name[len(PREFIX):name.index("_")])
            if n < 2 or g.n_in() != point.n_in() or g.n_out() != point.n_out():
                continue
            dense = all(point.sparsity_in(i).is_dense() for i in range(point.n_in())) and \
                all(point.sparsity_out(i).is_dense() for i in range(point.n_out()))
            if not dense:
                continue
            shared = tuple(i for i in range(g.n_in()) if g.nnz_in(i) == point.nnz_in(i))
            mapped_ok = all(g.nnz_in(i) == n * point.nnz_in(i)
                            for i in range(g.n_in()) if i not in shared)
            if mapped_ok and all(g.nnz_out(i) == n * point.nnz_out(i) for i in range(g.n_out())):
                found[name] = _LaneMap(name, point, n, shared)
    return list(found.values())


def _kernel_source(point: ca.Function, kernel: str) -> str:
    """C++ of ``point`` on the lane type, exported as ``kernel``.

    CasADi names the exported function and its API after the Function; rebuilding the
    Function under another name would re-trace its instructions (``2 x`` may come back
    as ``x * 2``), so the generated text is renamed instead. The generator holds this one
    flat Function, so every identifier that starts with its name belongs to it.
    """
    gen = ca.CodeGenerator(kernel, {"cpp": True, "with_header": False, "with_mem": False,
                                    "main": False, "casadi_real": "tetherocp_lane"})
    gen.add(point)
    code = re.sub(rf"\b{re.escape(point.name())}(?=[_(])", kernel, gen.dump())
    return code + "\n#undef CASADI_PREFIX\n"


def _driver(m: _LaneMap, kernel: str, width: int) -> str:
    """C body of the map ``m``: points ``width`` at a time through ``kernel`` (the last one
    repeated when ``width`` does not divide ``n``, only its first lanes kept)."""
    p = m.point
    nnz_in = [p.nnz_in(i) for i in range(p.n_in())]
    nnz_out = [p.nnz_out(i) for i in range(p.n_out())]
    off_in = [sum(nnz_in[:i]) for i in range(len(nnz_in))]
    off_out = [sum(nnz_out[:i]) for i in range(len(nnz_out))]
    w, align = int(width), 8 * int(width)
    words = {2: "two", 4: "four"}.get(w, str(w))
    lines = [
        f"  /* {m.n} points, {words} per call of the lane kernel {kernel} */",
        f"  extern int {kernel}(const casadi_real** arg, casadi_real** res, casadi_int* iw, "
        "casadi_real* w, int mem);",
        f"  casadi_real lin[{w * max(1, sum(nnz_in))}] __attribute__((aligned({align})));",
        f"  casadi_real lout[{w * max(1, sum(nnz_out))}] __attribute__((aligned({align})));",
        f"  casadi_real lw[{w * max(1, p.sz_w())}] __attribute__((aligned({align})));",
        f"  casadi_int liw[{max(1, p.sz_iw())}];",
        f"  const casadi_real* larg[{max(1, p.sz_arg())}];",
        f"  casadi_real* lres[{max(1, p.sz_res())}];",
        "  casadi_int j, k, l, jj;",
        "  const casadi_real* src;",
    ]
    for i, off in enumerate(off_in):
        lines.append(f"  larg[{i}] = lin + {w * off};")
    for o, off in enumerate(off_out):
        lines.append(f"  lres[{o}] = lout + {w * off};")
    for i in m.shared:  # the same in every lane and for every group of points
        lines += [f"  src = arg[{i}];",
                  f"  for (k = 0; k < {nnz_in[i]}; ++k) for (l = 0; l < {w}; ++l) "
                  f"lin[{w * off_in[i]} + {w} * k + l] = src ? src[k] : 0;"]
    lines += [f"  for (j = 0; j < {m.n}; j += {w}) {{",
              f"    for (l = 0; l < {w}; ++l) {{",
              f"      jj = j + l < {m.n} ? j + l : {m.n - 1};"]
    for i in range(p.n_in()):
        if i in m.shared:
            continue
        lines += [f"      src = arg[{i}] ? arg[{i}] + {nnz_in[i]} * jj : 0;",
                  f"      for (k = 0; k < {nnz_in[i]}; ++k) "
                  f"lin[{w * off_in[i]} + {w} * k + l] = src ? src[k] : 0;"]
    lines += ["    }",
              f"    if ({kernel}(larg, lres, liw, lw, 0)) return 1;",
              f"    for (l = 0; l < {w} && j + l < {m.n}; ++l) {{"]
    for o in range(p.n_out()):
        lines.append(f"      if (res[{o}]) for (k = 0; k < {nnz_out[o]}; ++k) "
                     f"res[{o}][{nnz_out[o]} * (j + l) + k] = lout[{w * off_out[o]} + {w} * k + l];")
    lines += ["    }", "  }", "  return 0;"]
    return "\n".join(lines)


def _replace_body(source: str, name: str, body: str) -> str | None:
    """``source`` with the body of the generated function commented ``/* name:...`` replaced,
    or None if it is not found exactly once."""
    header = f"\n/* {name}:("
    at = source.find(header)
    if at < 0 or source.find(header, at + 1) >= 0:
        return None
    line_end = source.find("\n", at + 1)
    opening = source.find("\n", line_end + 1)
    if not re.fullmatch(r"static int \w+\(.*\) \{", source[line_end + 1:opening]):
        return None
    end = source.find("\n}\n", opening)
    if end < 0:
        return None
    return source[:opening + 1] + body + source[end:]


def has_marked_maps(source: str) -> bool:
    """Whether generated C ``source`` contains a map marked by :func:`lane_map`.

    Parameters
    ----------
    source : str
        C written by :class:`casadi.CodeGenerator`.

    Returns
    -------
    bool
        True when :func:`rewrite` may give it lanes.
    """
    return bool(_MARKER.search(source))


@functools.lru_cache(maxsize=8)
def cxx_available(command: tuple[str, ...]) -> bool:
    """Whether the C compiler ``command`` also compiles C++ (``-x c++``)."""
    try:
        proc = subprocess.run([*command, "-x", "c++", "-fsyntax-only", "-"],
                              input="struct a { int b; };\n", capture_output=True,
                              text=True, timeout=60)
    except (OSError, subprocess.SubprocessError):
        return False
    return proc.returncode == 0


def rewrite(source: str, functions: Sequence[ca.Function], library: str,
            command: Sequence[str], width: int = 2,
            vector_math: Sequence[str] = ()) -> tuple[str, str]:
    """Give the marked maps of ``functions`` vector lanes in ``source``.

    Parameters
    ----------
    source : str
        The C that :class:`casadi.CodeGenerator` wrote for ``functions``.
    functions : sequence of casadi.Function
        The (codegen forms of the) Functions of the library.
    library : str
        Library name: prefixes the lane kernels' symbols.
    command : sequence of str
        The C compiler: without C++ support the source stays as it is.
    width : {2, 4}
        Points per lane-kernel call (the build's
        :attr:`~tetherocp.codegen.target.Build.lanes`).
    vector_math : sequence of str
        Functions the lane kernels take from libmvec (4 lanes only; resolved by the
        caller).

    Returns
    -------
    (str, str)
        The C source with each marked map's loop replaced, and the C++ source of the lane
        kernels it calls (empty when no map qualified: ``source`` is then unchanged).
    """
    # the compiler is asked (a subprocess, ~40 ms once a process) only for a library
    # with marked maps
    if not has_marked_maps(source) or not cxx_available(tuple(command)):
        return source, ""
    kernels = []
    for m in _marked_maps(functions):
        p = m.point
        ops = {p.instruction_id(k) for k in range(p.n_instructions())}
        if not ops <= _LANE_OPS:
            continue
        kernel = f"{library}_lane{len(kernels)}"
        new = _replace_body(source, m.name, _driver(m, kernel, width))
        if new is None:
            continue
        source = new
        kernels.append(_kernel_source(p, kernel))
    if not kernels:
        return source, ""
    return source, lane_header(width, vector_math) + "".join(kernels)
