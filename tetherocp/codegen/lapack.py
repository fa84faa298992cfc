"""LAPACK's QR inside the generated C: the SR-UKF's square-root step by ``dgeqrf``.

The filter's ``qr{}`` (:func:`tetherocp.estimation.factorizations.tria`) is a Function
named ``tria_<n>x<m>`` (``...t`` for a transposed argument) whose generated C is a
left-looking Householder QR: chains of dot products that the compiler may not reorder,
so they run one multiply-add at a time. LAPACK's blocked QR of the same matrix is several
times faster (``benchmarks/bench_kernels.py``). In the native build
(:mod:`tetherocp.codegen.target`) :func:`rewrite` puts, in front of each such Function's
body, a path that copies ``A^T`` to the stack, calls ``dgeqrf`` through a function pointer
and returns ``L = R^T`` with its rows' signs made non-negative on the diagonal, as the
generated QR does. The pointer is SciPy's LAPACK (``scipy.linalg.cython_lapack``, the
OpenBLAS SciPy links), set by :func:`attach` when the library is loaded. Without it (a
library loaded by other means, the onboard export) the Function's own QR runs.

The two QRs agree within the numerical contract: both are backward stable Householder
QRs, they differ in the order of their sums (LAPACK's blocks), so ``L`` differs by
round-off relative to the norm of its row.
"""

from __future__ import annotations

import ctypes
import functools
import re
from pathlib import Path

__all__ = ["SETTER", "attach", "dgeqrf_pointer", "rewrite"]

#: The exported function that receives the dgeqrf pointer.
SETTER = "tetherocp_set_dgeqrf"

#: Smallest ``n * m`` worth a call out: below it the generated QR is as fast.
MIN_SIZE = 512

_TRIA = re.compile(r"\n/\* (tria_(\d+)x(\d+)(t?)):\(")

_GLOBALS = f"""
/* LAPACK's dgeqrf, set by the loader ({SETTER}); when it is not set the QRs below run
   their own Householder steps. */
typedef void (*tetherocp_dgeqrf_t)(int*, int*, double*, int*, double*, double*, int*, int*);
static tetherocp_dgeqrf_t tetherocp_dgeqrf = 0;
CASADI_SYMBOL_EXPORT void {SETTER}(void* f) {{ tetherocp_dgeqrf = (tetherocp_dgeqrf_t)f; }}
"""


def _lapack_block(n: int, m: int, transposed: bool) -> str:
    """C that computes ``res[0] = L`` (n x n, column-major) from ``arg[0]`` by dgeqrf."""
    copy = ("for (k = 0; k < m * n; ++k) b[k] = a[k];" if transposed else
            "for (i = 0; i < n; ++i) for (j = 0; j < m; ++j) b[j + i * m] = a[i + j * n];")
    return f"""  if (tetherocp_dgeqrf && arg[0] && res[0]) {{
    /* B = A^T ({m} x {n}) = Q R by LAPACK; L = R^T with non-negative diagonal */
    int m = {m}, n = {n}, lwork = {64 * n}, info = 0, i, j, k;
    double b[{m * n}], tau[{n}], work[{64 * n}], s;
    const double* a = arg[0];
    double* l = res[0];
    {copy}
    tetherocp_dgeqrf(&m, &n, b, &m, tau, work, &lwork, &info);
    if (info == 0) {{
      for (j = 0; j < n; ++j) {{
        s = b[j + j * m] < 0 ? -1.0 : 1.0;
        for (i = 0; i < j; ++i) l[i + j * n] = 0.0;
        for (i = j; i < n; ++i) l[i + j * n] = s * b[j + i * m];
      }}
      return 0;
    }}
  }}
"""


def rewrite(source: str) -> tuple[str, bool]:
    """Give every ``tria_<n>x<m>`` Function of ``source`` a LAPACK path in front of its body.

    Parameters
    ----------
    source : str
        C written by :class:`casadi.CodeGenerator`.

    Returns
    -------
    (str, bool)
        The source, and whether any QR got the path (the library then exports
        :data:`SETTER`, and :func:`attach` must be called when it is loaded).
    """
    found = [(mt.start(), int(mt.group(2)), int(mt.group(3)), mt.group(4) == "t")
             for mt in _TRIA.finditer(source)]
    found = [f for f in found if f[1] * f[2] >= MIN_SIZE and f[2] >= f[1]]
    if not found or "CASADI_SYMBOL_EXPORT" not in source:
        return source, False
    # from the last to the first, so the positions found stay valid
    for at, n, m, transposed in reversed(found):
        line_end = source.index("\n", at + 1)
        opening = source.index("\n", line_end + 1)
        if not re.fullmatch(r"static int \w+\(.*\) \{", source[line_end + 1:opening]):
            continue
        source = source[:opening + 1] + _lapack_block(n, m, transposed) + source[opening + 1:]
    first = found[0][0]
    return source[:first] + "\n" + _GLOBALS + source[first:], True


@functools.cache
def dgeqrf_pointer() -> int | None:
    """Address of SciPy's LAPACK ``dgeqrf`` (32-bit integers), or None without SciPy.

    Returns
    -------
    int or None
        The C function pointer, from ``scipy.linalg.cython_lapack``'s capsule.
    """
    try:
        from scipy.linalg import cython_lapack
    except ImportError:
        return None
    capsule = cython_lapack.__pyx_capi__.get("dgeqrf")
    if capsule is None:
        return None
    api = ctypes.pythonapi
    api.PyCapsule_GetName.restype = ctypes.c_char_p
    api.PyCapsule_GetName.argtypes = [ctypes.py_object]
    api.PyCapsule_GetPointer.restype = ctypes.c_void_p
    api.PyCapsule_GetPointer.argtypes = [ctypes.py_object, ctypes.c_char_p]
    return api.PyCapsule_GetPointer(capsule, api.PyCapsule_GetName(capsule)) or None


def attach(path: Path) -> None:
    """Give the loaded library at ``path`` SciPy's dgeqrf (nothing without SciPy).

    Parameters
    ----------
    path : pathlib.Path
        The shared object just loaded by :func:`casadi.external`: opening the same path
        again returns the same loaded library, whose pointer is set.
    """
    pointer = dgeqrf_pointer()
    if pointer is not None:
        getattr(ctypes.CDLL(str(path)), SETTER)(ctypes.c_void_p(pointer))
