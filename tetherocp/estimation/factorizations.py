"""Symbolic square-root linear algebra for the square-root UKF, built to generate good C.

Every routine here builds CasADi expressions only (no numeric factorisation, no callbacks),
so a Function built from them can be code-generated to C. Factors are LOWER-triangular
with a non-negative diagonal (P = S S^T).

Structure (why this module looks the way it does): each factorisation is a sequence of
steps of one shape -- a Householder reflection, a Givens or hyperbolic rotation, a
Cholesky column. Each step is one small, fixed-size ``casadi.Function`` on SX (it finds
its place in the matrix through an index input ``k`` and element masks ``i > k``), and the
whole factorisation is an MX graph that calls these kernels (through ``map`` for the
columns a reflection is applied to). Generated C then consists of a handful of small
functions called in loops instead of one straight-line function with O(n^3) statements,
which is what makes compiling an n = 32 filter take seconds instead of minutes and keeps
its code in the instruction cache.

* Called with MX arguments, the routines return MX expressions that call the kernels (the
  form to generate C from).
* Called with SX (or numeric) arguments, the same graph is evaluated symbolically: the
  masks and indices are constants then, so CasADi folds them away and the result is the
  plain straight-line SX expression of the algorithm (the form that runs fastest in
  CasADi's virtual machine). Both forms perform the same floating-point operations in the
  same order, so they agree to the last bit for finite data (the MX form only adds exact
  operations such as ``x + 0`` or selections).

Robustness convention: no routine may produce NaN/inf for finite input. Wherever a
square root or a division could fail, its argument is floored (``fmax``) and the failure
is reported through an ``ok`` flag (a 0/1 scalar) instead. A caller can switch on ``ok``
and the untaken branch stays finite (the guards make sure of that).
"""

from __future__ import annotations

import functools

import casadi as ca

__all__ = [
    "DEFAULT_RTOL",
    "TINY",
    "chol",
    "chol_function",
    "cholupdate",
    "cholupdate_columns",
    "cholupdate_function",
    "kalman_gain",
    "solve_lower",
    "solve_lower_t",
    "symmetrise",
    "tria",
    "tria_function",
]

#: Relative threshold for "positive definite with margin": a downdated pivot must keep
#: r_new^2 > DEFAULT_RTOL * r_old^2, a Cholesky pivot d_j > DEFAULT_RTOL * P_jj. The
#: pivot r^2 - x^2 is computed with an absolute rounding error of about 2 eps r^2
#: (4.4e-16 r^2); at 1e-12 r^2 the new pivot still carries about 3-4 correct digits,
#: below that it is mostly rounding noise and the factor is treated as lost.
DEFAULT_RTOL = 1e-12

#: Absolute floor that keeps square roots and divisors strictly positive (close to the
#: smallest normal double, 2.2e-308, but with room for a few multiplications).
TINY = 1e-300

#: Machine epsilon of double precision.
_EPS = 2.220446049250313e-16


# ------------------------------------------------------------------------- plumbing
def _is_mx(*args) -> bool:
    return any(isinstance(a, ca.MX) for a in args)


def _sym_like(*args):
    """``ca.MX`` if any argument is MX, else ``ca.SX`` (numeric input becomes SX)."""
    return ca.MX if _is_mx(*args) else ca.SX


def _as(a, kind):
    """``a`` as a dense matrix of ``kind`` (SX input is copied, MX input kept)."""
    if kind is ca.MX:
        return ca.densify(a if isinstance(a, ca.MX) else ca.MX(ca.DM(a)))
    return ca.densify(ca.SX(a))


def _rows(n: int) -> ca.DM:
    """Row indices 0 ... n-1 as a DM column, for element masks like ``i > k``."""
    return ca.DM(list(range(n)))


def symmetrise(P):
    """Return ``(P + P^T) / 2`` (removes the asymmetric rounding of a product).

    Parameters
    ----------
    P : numpy.ndarray, shape (n, n)
        A nearly symmetric matrix (a covariance, in the units of its state squared).

    Returns
    -------
    numpy.ndarray, shape (n, n)
        Its symmetric part.
    """
    return 0.5 * (P + P.T)


#: Independent partial sums in the dot products of the kernels. A dot product summed
#: in one chain costs one floating-point add latency (~4 cycles) per element in C; with
#: this many interleaved chains the additions overlap (and may be vectorised). The sum is
#: as accurate as a sequential one (the error bound only improves).
_DOT_CHAINS = 8


def _dot(a, b):
    """``a^T b`` summed in :data:`_DOT_CHAINS` interleaved chains, combined pairwise."""
    n = a.shape[0]
    parts = []
    for j in range(min(_DOT_CHAINS, n)):
        acc = a[j] * b[j]
        for i in range(j + _DOT_CHAINS, n, _DOT_CHAINS):
            acc = acc + a[i] * b[i]
        parts.append(acc)
    while len(parts) > 1:
        parts = [parts[i] + parts[i + 1] if i + 1 < len(parts) else parts[i]
                 for i in range(0, len(parts), 2)]
    return parts[0]


# --------------------------------------------------------------------------- kernels
@functools.cache
def _house_kernel(m: int) -> ca.Function:
    """Householder reflector that zeroes rows k+1.. of a column and keeps rows < k.

    ``(col[m], x0, k) -> (u[m], s, nrm)`` with ``x0 = col[k]``: the reflection is
    ``I - u u^T``, ``u = sqrt(2) v / |v|`` with ``v`` zero above row k; ``u = 0`` for a zero
    column (the reflection is skipped instead of dividing by zero). ``s`` is the sign
    chosen so that ``v_k = x0 + s nrm`` does not cancel, ``nrm`` the norm of rows k.. (the
    new diagonal entry, up to the sign -s). Scaling v once here leaves one vector, not
    two, for every application of the reflection.
    """
    col, x0, k = ca.SX.sym("col", m), ca.SX.sym("x0"), ca.SX.sym("k")
    idx = _rows(m)
    x = ca.if_else(idx >= k, col, 0)
    nrm = ca.sqrt(_dot(x, x))
    s = ca.if_else(x0 >= 0, 1.0, -1.0)  # reflect away from x0: no cancellation in v_k
    v = ca.if_else(idx == k, x0 + s * nrm, x)
    vv = 2 * nrm * (nrm + ca.fabs(x0))  # = |v|^2, without a second pass over v
    scale = ca.if_else(vv > 0, ca.sqrt(2.0 / ca.fmax(vv, TINY)), 0.0)
    return ca.Function(f"house_{m}", [col, x0, k], [scale * v, s, nrm],
                       ["col", "x0", "k"], ["u", "s", "nrm"])


@functools.cache
def _reflect_kernel(m: int) -> ca.Function:
    """Apply a Householder reflection to one column: ``c - u (u^T c)``."""
    u, c = ca.SX.sym("u", m), ca.SX.sym("c", m)
    return ca.Function(f"reflect_{m}", [u, c], [c - u * _dot(u, c)], ["u", "c"], ["c_new"])


@functools.cache
def _rotate_kernel(n: int, q: int, sign: int, rtol: float) -> ca.Function:
    """Step k of ``q`` rank-1 updates (``sign`` +1: Givens) or downdates (-1: hyperbolic).

    ``(lcol[n], U[n,q], lkk, uk[q], k) -> (lcol_new, U_new, ok)`` acts on column k of the
    factor (``lkk = lcol[k]``) and the remaining update vectors (``uk = U[k, :]``),
    applying the rotations of vectors 0, 1, ... q-1 in turn. That is the same arithmetic
    as the q modifications one after the other: rotation j at column k sees column k as
    left by rotation j - 1 and its own vector as left by column k - 1 either way. Rows
    <= k of ``U`` and rows < k of ``lcol`` are passed through.
    """
    lcol_in, U = ca.SX.sym("lcol", n), ca.SX.sym("U", n, q)
    lkk_in, uk, k = ca.SX.sym("lkk"), ca.SX.sym("uk", q), ca.SX.sym("k")
    idx = _rows(n)
    below = idx > k
    lcol, lkk = lcol_in, lkk_in
    ok = ca.SX(1)
    cols = []
    for j in range(q):
        x, xk = U[:, j], uk[j]
        if sign > 0:
            r2 = lkk**2 + xk**2
            r = ca.sqrt(r2)
            rs = ca.fmax(r, TINY)
            # r == 0 means both pivot and x_k vanish: identity rotation, keep x.
            c = ca.if_else(r2 > 0, lkk / rs, 1.0)
            s = ca.if_else(r2 > 0, xk / rs, 0.0)
            lnew = c * lcol + s * x
            xnew = c * x - s * lcol
        else:
            r2 = lkk**2 - xk**2
            okj = r2 > rtol * lkk**2  # implies lkk > 0 and r2 > 0
            ok = ca.logic_and(ok, okj)
            r = ca.sqrt(ca.fmax(r2, TINY))
            ls = ca.fmax(lkk, TINY)
            # a failed pivot applies the identity (c = 1, s = 0) instead of a rotation with
            # c -> 0: the result is meaningless but bounded by the input, also through a
            # sequence of downdates, so it can never overflow
            c = ca.if_else(okj, r / ls, 1.0)  # in (sqrt(rtol), 1] when okj
            s = ca.if_else(okj, xk / ls, 0.0)
            r = ca.if_else(okj, r, lkk)
            lnew = (lcol - s * x) / c
            xnew = c * x - s * lnew
        lcol = ca.if_else(below, lnew, ca.if_else(idx == k, r, lcol))
        lkk = r
        cols.append(ca.if_else(below, xnew, x))
    tag = "up" if sign > 0 else "down"
    return ca.Function(f"rot{tag}_{n}x{q}", [lcol_in, U, lkk_in, uk, k],
                       [lcol, ca.horzcat(*cols), ok],
                       ["lcol", "U", "lkk", "uk", "k"], ["lcol_new", "U_new", "ok"])


@functools.cache
def _axpy_kernel(n: int) -> ca.Function:
    """``(z[n], a, l[n]) -> z + a l``: one term of the sums of a left-looking Cholesky."""
    z, a, lv = ca.SX.sym("z", n), ca.SX.sym("a"), ca.SX.sym("l", n)
    return ca.Function(f"axpy_{n}", [z, a, lv], [z + a * lv], ["z", "a", "l"], ["z_new"])


@functools.cache
def _chol_kernel(n: int, rtol: float) -> ca.Function:
    """Column j of a left-looking modified Cholesky factorisation.

    ``(pcol[n], z[n], zj, pjj, beta2, j) -> (lcol, ok)``: ``pcol = P[:, j]``, ``z = L[:, :j]
    L[j, :j]^T``, ``zj = z[j] = |L[j, :j]|^2``, ``pjj = P[j, j]``.
    """
    pcol, z = ca.SX.sym("pcol", n), ca.SX.sym("z", n)
    zj, pjj, beta2, j = ca.SX.sym("zj"), ca.SX.sym("pjj"), ca.SX.sym("beta2"), ca.SX.sym("j")
    idx = _rows(n)
    d = pjj - zj
    ok = d > rtol * pjj
    dmod = ca.fmax(ca.fabs(d), rtol * ca.fmax(pjj, _EPS * beta2) + TINY)
    c = ca.if_else(idx > j, pcol - z, 0)  # the column entries below the pivot, before division
    dmod = ca.fmax(dmod, ca.mmax(c**2) / beta2)
    ljj = ca.sqrt(dmod)  # = sqrt(d) for PD P: no extra term binds
    lcol = ca.if_else(idx == j, ljj, c / ljj)
    return ca.Function(f"cholcol_{n}", [pcol, z, zj, pjj, beta2, j], [lcol, ok],
                       ["pcol", "z", "zj", "pjj", "beta2", "j"], ["lcol", "ok"])


# --------------------------------------------------------------------- factorisations
def _tria_graph(B):
    """Lower factor L with L L^T = B^T B, B (m x n) MX with m >= n, by Householder QR.

    Left-looking: column k of B receives the reflections 0 ... k-1 (each kept as its own
    vector, so nothing is copied but the column), then yields reflection k. Row j < k of
    the reflected column k is R[j, k] (reflections after j leave row j alone).
    """
    m, n = B.shape
    house, reflect = _house_kernel(m), _reflect_kernel(m)
    refl, signs, rows = [], [], []
    for k in range(n):
        col = B[:, k]
        for u in refl:
            col = reflect(u, col)
        u, s, nrm = house(col, col[k], k)
        refl.append(u)
        # H col = -s nrm e_k; multiplying row k of R by -s makes R_kk = nrm >= 0.
        rows.append(ca.vertcat(*[-signs[j] * col[j] for j in range(k)], nrm))
        signs.append(s)
    # column k of R is rows[k] (length k + 1); L = R^T
    R = ca.horzcat(*[ca.vertcat(r, ca.MX(n - r.shape[0], 1)) for r in rows])
    return ca.densify(R.T)


@functools.cache
def tria_function(n: int, m: int, transposed: bool = False) -> ca.Function:
    """:func:`tria` as a structured Function for an ``n x m`` argument.

    Parameters
    ----------
    n, m : int
        Shape of ``A``.
    transposed : bool, default False
        Take ``A^T`` (``m x n``) instead of ``A``: saves a transpose when the caller can
        build the transposed matrix directly.

    Returns
    -------
    casadi.Function
        ``(A) -> L`` (MX graph of SX kernels).
    """
    A = ca.MX.sym("At" if transposed else "A", *((m, n) if transposed else (n, m)))
    B = A if transposed else A.T
    if m < n:
        # zero columns of A do not change A A^T; with them the QR has n full steps, and
        # the steps on zero columns have a zero norm and are skipped (identity)
        B = ca.vertcat(B, ca.MX(n - m, n))
    L = _tria_graph(ca.densify(B))
    return ca.Function(f"tria_{n}x{m}{'t' if transposed else ''}", [A], [L], ["A"], ["L"])


def tria(A):
    """Lower-triangular factor of ``A A^T`` by Householder QR of ``A^T``.

    This is the ``qr{}`` of the square-root UKF (Eqs. 28, 34): with ``A^T = Q R`` the
    returned ``L = R^T`` satisfies ``L L^T = A A^T``. The rows of ``R`` are sign-flipped
    so that the diagonal of ``L`` is non-negative (it is the norm of the reflected
    column). A zero column (rank deficiency) skips its reflection instead of dividing by
    zero, so the result is finite for every finite ``A``.

    Parameters
    ----------
    A : casadi.SX, casadi.MX or array-like, shape (n, m)
        Any matrix; typically ``[sqrt(W) dX, sqrtQ]`` with m = 2L + n.

    Returns
    -------
    casadi.SX or casadi.MX, shape (n, n)
        Lower-triangular L with non-negative diagonal and L L^T = A A^T (MX for MX input,
        else SX). If m < n the last n - m columns of L are zero.
    """
    kind = _sym_like(A)
    A = _as(A, kind)
    n, m = A.shape
    return tria_function(n, m)(A)


@functools.cache
def cholupdate_function(n: int, w: float = 1.0, rtol: float = DEFAULT_RTOL,
                        q: int = 1) -> ca.Function:
    """:func:`cholupdate_columns` as a structured Function ``(S[n,n], U[n,q]) -> (S_new, ok)``.

    Parameters
    ----------
    n : int
        Dimension.
    w : float
        Build-time weight (see :func:`cholupdate`).
    rtol : float
        Downdate acceptance threshold.
    q : int, default 1
        Number of columns of ``U`` (1: :func:`cholupdate`).

    Returns
    -------
    casadi.Function
        MX graph calling one rotation kernel per column of the factor.
    """
    S, Us = ca.MX.sym("S", n, n), ca.MX.sym("U", n, q)
    L = ca.densify(ca.tril(S))
    ok = ca.MX(1)
    if w != 0 and q > 0:
        U = (abs(w) ** 0.5) * ca.densify(Us)
        rot = _rotate_kernel(n, q, 1 if w > 0 else -1, float(rtol))
        cols = ca.horzsplit(L)
        for k in range(n):
            cols[k], U, okk = rot(cols[k], U, cols[k][k], U[k, :].T, k)
            if w < 0:
                ok = ca.logic_and(ok, okk)
        L = ca.horzcat(*cols)
    tag = "up" if w >= 0 else "down"
    return ca.Function(f"chol{tag}date_{n}x{q}", [S, Us], [L, ok], ["S", "U"], ["S_new", "ok"])


def cholupdate(S, x, w: float = 1.0, rtol: float = DEFAULT_RTOL):
    """Rank-1 Cholesky update/downdate ``S S^T + w x x^T`` (MATLAB ``cholupdate``).

    Parameters
    ----------
    S : casadi.SX, casadi.MX or array-like, shape (n, n)
        Lower-triangular factor with non-negative diagonal (only the lower triangle is
        read).
    x : casadi.SX, casadi.MX or array-like, shape (n, 1)
        Update vector.
    w : float
        Weight, a build-time constant. ``w > 0``: update with ``sqrt(w) x`` (Givens
        rotations, always succeeds). ``w < 0``: downdate with ``sqrt(|w|) x`` (mixed
        hyperbolic rotations, may fail). ``w == 0`` returns ``S`` unchanged.
    rtol : float
        A downdated pivot is accepted only if ``r_kk^2 - |w| x_k^2 > rtol * r_kk^2``.

    Returns
    -------
    S_new : casadi.SX or casadi.MX, shape (n, n)
        Lower-triangular factor of ``S S^T + w x x^T`` (when ``ok``). When a downdated
        pivot fails, that step is skipped: the result is finite (bounded by the input)
        but meaningless.
    ok : casadi.SX or casadi.MX, scalar
        1 if every downdated pivot stayed positive with margin, else 0 (always 1 for
        ``w >= 0``).
    """
    kind = _sym_like(S, x)
    S, x = _as(S, kind), _as(x, kind)
    n = S.shape[0]
    if x.shape != (n, 1):
        raise ValueError(f"cholupdate: x must have shape ({n}, 1), got {x.shape}")
    if w == 0:
        return ca.densify(ca.tril(S)), kind(1)
    L, ok = cholupdate_function(n, float(w), float(rtol), 1)(S, x)
    return L, ok


def cholupdate_columns(S, U, w: float = -1.0, rtol: float = DEFAULT_RTOL):
    """Sequence of rank-1 modifications ``S S^T + w U U^T``, one column of ``U`` at a time.

    This is ``Cholupdate{S, U, -1}`` of Eq. 39 when ``U = K Sy`` and ``w = -1``.

    Parameters
    ----------
    S : casadi.SX, casadi.MX or array-like, shape (n, n)
        Lower-triangular factor.
    U : casadi.SX, casadi.MX or array-like, shape (n, q)
        Columns to add (``w > 0``) or remove (``w < 0``).
    w : float
        Build-time weight applied to every column.
    rtol : float
        Downdate acceptance threshold, see :func:`cholupdate`.

    Returns
    -------
    S_new : casadi.SX or casadi.MX, shape (n, n)
    ok : casadi.SX or casadi.MX, scalar
        Logical AND of the per-column flags.
    """
    kind = _sym_like(S, U)
    S, U = _as(S, kind), _as(U, kind)
    n, q = U.shape
    if w == 0 or q == 0:
        return ca.densify(ca.tril(S)), kind(1)
    L, ok = cholupdate_function(n, float(w), float(rtol), q)(S, U)
    return L, ok


@functools.cache
def chol_function(n: int, rtol: float = DEFAULT_RTOL) -> ca.Function:
    """:func:`chol` as a structured Function ``(P[n,n]) -> (L, ok)``.

    Parameters
    ----------
    n : int
        Dimension.
    rtol : float
        Pivot threshold.

    Returns
    -------
    casadi.Function
        MX graph of a left-looking elimination: one multiply-add kernel per term of the
        column sums, one pivot kernel per column.
    """
    Ps = ca.MX.sym("P", n, n)
    P = symmetrise(ca.densify(Ps))
    beta2 = ca.fmax(ca.mmax(ca.fabs(P)), TINY)
    kernel, axpy = _chol_kernel(n, float(rtol)), _axpy_kernel(n)
    ok = ca.MX(1)
    cols = []
    for j in range(n):
        # z = L[:, :j] L[j, :j]^T accumulated term by term, in the order of a matrix
        # product (so z_j is also |L[j, :j]|^2 summed in order)
        z = ca.MX.zeros(n, 1)
        for k in range(j):
            z = axpy(z, cols[k][j], cols[k])
        lcol, okj = kernel(P[:, j], z, z[j], P[j, j], beta2, j)
        ok = ca.logic_and(ok, okj)
        cols.append(lcol)
    return ca.Function(f"chol_{n}", [Ps], [ca.horzcat(*cols), ok], ["P"], ["L", "ok"])


def chol(P, rtol: float = DEFAULT_RTOL):
    """Symbolic Cholesky factor of the symmetric part of ``P``, modified where not PD.

    A modified Cholesky in the spirit of Gill & Murray: each pivot
    ``d_j = P_jj - sum_k L_jk^2`` is replaced by

        max(|d_j|, rtol * max(P_jj, eps * beta^2) + TINY, max_i c_ij^2 / beta^2)

    where ``c_ij`` are the column entries before division and ``beta^2 = max_ij |P_ij|``
    (the largest diagonal entry when P is PD). For a positive definite ``P`` none of the
    extra terms binds (``L_ij^2 <= P_ii`` holds anyway), so the result is the ordinary
    Cholesky factor. Otherwise only pivots change, hence ``L L^T = P + E`` with ``E``
    diagonal and non-negative; the entries below the diagonal stay bounded by ``beta``
    and ``L_jj <= (j + 1) beta`` (since ``|c_ij|, |d_j| <= (j + 1) beta^2``): the factor
    is finite for every finite ``P``.

    Parameters
    ----------
    P : casadi.SX, casadi.MX or array-like, shape (n, n)
        Symmetric (it is symmetrised here anyway).
    rtol : float
        A pivot counts as positive if ``d_j > rtol * P_jj``.

    Returns
    -------
    L : casadi.SX or casadi.MX, shape (n, n)
        Lower-triangular, positive diagonal.
    ok : casadi.SX or casadi.MX, scalar
        1 if ``P`` is positive definite with margin (every ``d_j > rtol * P_jj``), else 0;
        when 1, ``E = 0`` up to rounding.
    """
    kind = _sym_like(P)
    P = _as(P, kind)
    L, ok = chol_function(P.shape[0], float(rtol))(P)
    return L, ok


def solve_lower(L, B) -> ca.SX:
    """Forward substitution: ``X`` with ``L X = B`` for lower-triangular ``L``.

    Parameters
    ----------
    L : casadi.SX, shape (n, n)
        Lower-triangular with positive diagonal (divisors floored at ``TINY``).
    B : casadi.SX, shape (n, q)

    Returns
    -------
    casadi.SX, shape (n, q)
    """
    L, B = ca.SX(L), ca.SX(B)
    n = L.shape[0]
    X = ca.SX.zeros(n, B.shape[1])
    for i in range(n):
        row = B[i, :]
        if i > 0:
            row = row - L[i, :i] @ X[:i, :]
        X[i, :] = row / ca.fmax(L[i, i], TINY)
    return X


def solve_lower_t(L, B) -> ca.SX:
    """Back substitution: ``X`` with ``L^T X = B`` for lower-triangular ``L``.

    Parameters
    ----------
    L : casadi.SX, shape (n, n)
        Lower-triangular with positive diagonal (divisors floored at ``TINY``).
    B : casadi.SX, shape (n, q)

    Returns
    -------
    casadi.SX, shape (n, q)
    """
    L, B = ca.SX(L), ca.SX(B)
    n = L.shape[0]
    X = ca.SX.zeros(n, B.shape[1])
    for i in reversed(range(n)):
        row = B[i, :]
        if i < n - 1:
            row = row - L[i + 1 :, i].T @ X[i + 1 :, :]
        X[i, :] = row / ca.fmax(L[i, i], TINY)
    return X


@functools.cache
def _gain_kernel(nx: int, ny: int) -> ca.Function:
    Pxy, Sy = ca.SX.sym("Pxy", nx, ny), ca.SX.sym("Sy", ny, ny)
    Z = solve_lower(Sy, Pxy.T)
    K = solve_lower_t(Sy, Z).T
    return ca.Function(f"gain_{nx}x{ny}", [Pxy, Sy], [K, Z], ["Pxy", "Sy"], ["K", "Z"])


def kalman_gain(Pxy, Sy):
    """Kalman gain ``K = (Pxy / Sy^T) / Sy`` (Eq. 37) by two triangular solves.

    With ``Z = Sy^{-1} Pxy^T``: ``K^T = Sy^{-T} Z`` and ``K Sy = Z^T``, so the covariance
    reduction ``K Py K^T = Z^T Z`` is symmetric by construction.

    Parameters
    ----------
    Pxy : casadi.MX or casadi.SX, shape (nx, ny)
        State-measurement cross covariance.
    Sy : casadi.MX or casadi.SX, shape (ny, ny)
        Lower-triangular factor of the innovation covariance.

    Returns
    -------
    K, Z : same kind as the inputs
        The gain ``(nx, ny)`` and ``Z = Sy^{-1} Pxy^T`` ``(ny, nx)``.
    """
    return tuple(_gain_kernel(Pxy.shape[0], Pxy.shape[1])(Pxy, Sy))
