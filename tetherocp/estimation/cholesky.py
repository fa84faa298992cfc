"""Symbolic square-root linear algebra on ``casadi.SX`` for the square-root UKF.

Every routine here builds SX expressions only (no numeric factorisation, no callbacks),
so a Function built from them can be code-generated to C. Factors are LOWER-triangular
with a non-negative diagonal (P = S S^T).

Robustness convention: no routine may produce NaN/inf for finite input. Wherever a
square root or a division could fail, its argument is floored (``fmax``) and the failure
is reported through an ``ok`` flag (an SX 0/1 scalar) instead. CasADi's SX ``if_else``
selects between precomputed branches, so a caller can switch on ``ok`` and the untaken
branch stays finite (the guards make sure of that; the selection alone would already
discard a NaN in SX, but not necessarily in derivatives or other back ends).
"""

from __future__ import annotations

import casadi as ca

__all__ = [
    "DEFAULT_RTOL",
    "TINY",
    "chol",
    "cholupdate",
    "cholupdate_columns",
    "solve_lower",
    "solve_lower_t",
    "symmetrise",
    "tria",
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


def _sx(a) -> ca.SX:
    """Return ``a`` as a (copied) ``casadi.SX`` matrix."""
    return ca.SX(a)


def symmetrise(P):
    """Return ``(P + P^T) / 2`` (removes the asymmetric rounding of a product)."""
    return 0.5 * (P + P.T)


def tria(A) -> ca.SX:
    """Lower-triangular factor of ``A A^T`` by Householder QR of ``A^T``.

    This is the ``qr{}`` of the square-root UKF (Eqs. 28, 34): with ``A^T = Q R`` the
    returned ``L = R^T`` satisfies ``L L^T = A A^T``. The rows of ``R`` are sign-flipped
    so that the diagonal of ``L`` is non-negative (it is the norm of the reflected
    column). A zero column (rank deficiency) skips its reflection instead of dividing by
    zero, so the result is finite for every finite ``A``.

    Parameters
    ----------
    A : casadi.SX or array-like, shape (n, m)
        Any matrix; typically ``[sqrt(W) dX, sqrtQ]`` with m = 2L + n.

    Returns
    -------
    casadi.SX, shape (n, n)
        Lower-triangular L with non-negative diagonal and L L^T = A A^T. If m < n the
        last n - m columns of L are zero.
    """
    A = _sx(A)
    n, m = A.shape
    R = ca.SX.zeros(n, n)
    B = A.T  # (m, n): triangularise from the top, one column per step
    for k in range(min(m, n)):
        col = B[:, 0]
        rest = B[:, 1:]
        x0 = col[0]
        nrm = ca.norm_2(col)
        s = ca.if_else(x0 >= 0, 1.0, -1.0)  # reflect away from x0: no cancellation in v0
        v = ca.SX(col)
        v[0] = x0 + s * nrm
        vv = ca.sumsqr(v)  # = 2 nrm (nrm + |x0|)
        beta = ca.if_else(vv > 0, 2.0 / ca.fmax(vv, TINY), 0.0)
        if rest.shape[1] > 0:
            rest = rest - (beta * v) @ (v.T @ rest)
            # H col = -s nrm e1; multiply the row by -s so that R_kk = nrm >= 0.
            R[k, k + 1 :] = -s * rest[0, :]
            B = rest[1:, :]
        R[k, k] = nrm
    return ca.densify(R.T)


def cholupdate(S, x, w: float = 1.0, rtol: float = DEFAULT_RTOL):
    """Rank-1 Cholesky update/downdate ``S S^T + w x x^T`` (MATLAB ``cholupdate``).

    Parameters
    ----------
    S : casadi.SX or array-like, shape (n, n)
        Lower-triangular factor with non-negative diagonal (only the lower triangle is
        read).
    x : casadi.SX or array-like, shape (n, 1)
        Update vector.
    w : float
        Weight, a build-time constant. ``w > 0``: update with ``sqrt(w) x`` (Givens
        rotations, always succeeds). ``w < 0``: downdate with ``sqrt(|w|) x`` (mixed
        hyperbolic rotations, may fail). ``w == 0`` returns ``S`` unchanged.
    rtol : float
        A downdated pivot is accepted only if ``r_kk^2 - |w| x_k^2 > rtol * r_kk^2``.

    Returns
    -------
    S_new : casadi.SX, shape (n, n)
        Lower-triangular factor of ``S S^T + w x x^T`` (when ``ok``). When a downdated
        pivot fails, that step is skipped: the result is finite (bounded by the input)
        but meaningless.
    ok : casadi.SX, scalar
        1 if every downdated pivot stayed positive with margin, else 0 (always 1 for
        ``w >= 0``).
    """
    L = ca.tril(_sx(S))
    L = ca.densify(L)
    n = L.shape[0]
    x = _sx(x)
    if x.shape != (n, 1):
        raise ValueError(f"cholupdate: x must have shape ({n}, 1), got {x.shape}")
    ok = ca.SX(1)
    if w == 0:
        return L, ok
    x = (abs(w) ** 0.5) * x
    for k in range(n):
        lkk = L[k, k]
        xk = x[k]
        if w > 0:
            r2 = lkk**2 + xk**2
            r = ca.sqrt(r2)
            rs = ca.fmax(r, TINY)
            # r == 0 means both pivot and x_k vanish: identity rotation, keep x.
            c = ca.if_else(r2 > 0, lkk / rs, 1.0)
            s = ca.if_else(r2 > 0, xk / rs, 0.0)
            if k < n - 1:
                lc, xr = L[k + 1 :, k], x[k + 1 :]
                L[k + 1 :, k] = c * lc + s * xr
                x[k + 1 :] = c * xr - s * lc
        else:
            r2 = lkk**2 - xk**2
            okk = r2 > rtol * lkk**2  # implies lkk > 0 and r2 > 0
            ok = ca.logic_and(ok, okk)
            r = ca.sqrt(ca.fmax(r2, TINY))
            ls = ca.fmax(lkk, TINY)
            # a failed pivot applies the identity (c = 1, s = 0) instead of a rotation with
            # c -> 0: the result is meaningless but bounded by the input, also through a
            # sequence of downdates (cholupdate_columns), so it can never overflow
            c = ca.if_else(okk, r / ls, 1.0)  # in (sqrt(rtol), 1] when okk
            s = ca.if_else(okk, xk / ls, 0.0)
            r = ca.if_else(okk, r, lkk)
            if k < n - 1:
                lc, xr = L[k + 1 :, k], x[k + 1 :]
                lnew = (lc - s * xr) / c
                L[k + 1 :, k] = lnew
                x[k + 1 :] = c * xr - s * lnew
        L[k, k] = r
    return L, ok


def cholupdate_columns(S, U, w: float = -1.0, rtol: float = DEFAULT_RTOL):
    """Sequence of rank-1 modifications ``S S^T + w U U^T``, one column of ``U`` at a time.

    This is ``Cholupdate{S, U, -1}`` of Eq. 39 when ``U = K Sy`` and ``w = -1``.

    Parameters
    ----------
    S : casadi.SX or array-like, shape (n, n)
        Lower-triangular factor.
    U : casadi.SX or array-like, shape (n, q)
        Columns to add (``w > 0``) or remove (``w < 0``).
    w : float
        Build-time weight applied to every column.
    rtol : float
        Downdate acceptance threshold, see :func:`cholupdate`.

    Returns
    -------
    S_new : casadi.SX, shape (n, n)
    ok : casadi.SX, scalar
        Logical AND of the per-column flags.
    """
    U = _sx(U)
    ok = ca.SX(1)
    L = _sx(S)
    for j in range(U.shape[1]):
        L, okj = cholupdate(L, U[:, j], w, rtol)
        ok = ca.logic_and(ok, okj)
    return L, ok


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
    P : casadi.SX or array-like, shape (n, n)
        Symmetric (it is symmetrised here anyway).
    rtol : float
        A pivot counts as positive if ``d_j > rtol * P_jj``.

    Returns
    -------
    L : casadi.SX, shape (n, n)
        Lower-triangular, positive diagonal.
    ok : casadi.SX, scalar
        1 if ``P`` is positive definite with margin (every ``d_j > rtol * P_jj``), else 0;
        when 1, ``E = 0`` up to rounding.
    """
    P = symmetrise(_sx(P))
    n = P.shape[0]
    beta2 = ca.fmax(ca.mmax(ca.fabs(P)), TINY)
    L = ca.SX.zeros(n, n)
    ok = ca.SX(1)
    eps = 2.220446049250313e-16
    for j in range(n):
        pjj = P[j, j]
        d = pjj - ca.sumsqr(L[j, :j]) if j > 0 else pjj
        ok = ca.logic_and(ok, d > rtol * pjj)
        dmod = ca.fmax(ca.fabs(d), rtol * ca.fmax(pjj, eps * beta2) + TINY)
        if j < n - 1:
            c = P[j + 1 :, j]
            if j > 0:
                c = c - L[j + 1 :, :j] @ L[j, :j].T
            dmod = ca.fmax(dmod, ca.mmax(c**2) / beta2)
        ljj = ca.sqrt(dmod)  # = sqrt(d) for PD P: no extra term binds
        L[j, j] = ljj
        if j < n - 1:
            L[j + 1 :, j] = c / ljj
    return ca.densify(L), ok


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
    L, B = _sx(L), _sx(B)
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
    L, B = _sx(L), _sx(B)
    n = L.shape[0]
    X = ca.SX.zeros(n, B.shape[1])
    for i in reversed(range(n)):
        row = B[i, :]
        if i < n - 1:
            row = row - L[i + 1 :, i].T @ X[i + 1 :, :]
        X[i, :] = row / ca.fmax(L[i, i], TINY)
    return X
