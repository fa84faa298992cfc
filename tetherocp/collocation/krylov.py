"""Krylov solver of the collocation's linear systems, with its preconditioner.

The Newton matrix of the periodic transcription and the matrix of the global monodromy
are ``kron(D, I_nx) - (T/2) blockdiag(A_k)`` (:mod:`tetherocp.collocation.transcription`,
"Numerics"). :func:`gmres` solves such a system for several right-hand sides at once;
:class:`KronSumPreconditioner` is its exact inverse with every ``A_k`` replaced by their
node average, the preconditioner that keeps the iteration count independent of ``N``.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import scipy.linalg as sla

__all__ = ["KronSumPreconditioner", "gmres"]


def gmres(matvec: Callable[[np.ndarray], np.ndarray], psolve: Callable[[np.ndarray], np.ndarray],
          b: np.ndarray, tol: np.ndarray, maxiter: int = 80,
          restarts: int = 2) -> tuple[np.ndarray, bool, int]:
    """Right-preconditioned GMRES for several right-hand sides at once.

    The columns are independent systems run in lock-step so that every operation is
    one BLAS call over all columns (the monodromy needs ``nx`` of them).

    Parameters
    ----------
    matvec : callable
        ``(n, nb) -> (n, nb)``, the operator.
    psolve : callable
        ``(n, nb) -> (n, nb)``, a fixed approximate inverse (right preconditioner).
    b : numpy.ndarray, shape (n, nb)
        Right-hand sides.
    tol : numpy.ndarray, shape (nb,)
        Absolute 2-norm residual tolerance per column.
    maxiter : int
        Krylov dimension per cycle.
    restarts : int
        Restarts after the first cycle.

    Returns
    -------
    x : numpy.ndarray, shape (n, nb)
        The solutions, one column per right-hand side.
    converged : bool
        Whether every column met its tolerance (by the Arnoldi residual estimate,
        confirmed by a true residual at the start of the next cycle).
    iterations : int
        Total Krylov iterations.
    """
    n, nb = b.shape
    x = np.zeros((n, nb))
    total = 0
    tiny = np.finfo(float).tiny
    for cycle in range(restarts + 1):
        r = b - matvec(x) if cycle else b.copy()
        beta = np.linalg.norm(r, axis=0)
        if np.all(beta <= tol):
            return x, True, total
        basis = np.empty((maxiter + 1, n, nb))
        hess = np.zeros((maxiter + 1, maxiter, nb))
        cs = np.zeros((maxiter, nb))
        sn = np.zeros((maxiter, nb))
        g = np.zeros((maxiter + 1, nb))
        g[0] = beta
        basis[0] = r / np.where(beta > tiny, beta, 1.0)
        # Krylov dimension at which each column converged: its solution uses only that
        # many vectors, so iterating on in lock-step for the other columns (possibly into
        # a breakdown with a tiny subdiagonal) cannot pollute it.
        done_at = np.where(beta <= tol, 0, -1)
        k = 0
        for j in range(maxiter):
            w = matvec(psolve(basis[j]))
            # Classical Gram-Schmidt twice (CGS2): as stable as modified GS, but BLAS-2.
            for _ in range(2):
                h = np.einsum("inb,nb->ib", basis[: j + 1], w)
                w -= np.einsum("inb,ib->nb", basis[: j + 1], h)
                hess[: j + 1, j] += h
            hn = np.linalg.norm(w, axis=0)
            hess[j + 1, j] = hn
            basis[j + 1] = w / np.where(hn > tiny, hn, 1.0)
            for i in range(j):  # previous Givens rotations
                t = cs[i] * hess[i, j] + sn[i] * hess[i + 1, j]
                hess[i + 1, j] = -sn[i] * hess[i, j] + cs[i] * hess[i + 1, j]
                hess[i, j] = t
            den = np.hypot(hess[j, j], hess[j + 1, j])
            den = np.where(den > tiny, den, 1.0)
            cs[j] = hess[j, j] / den
            sn[j] = hess[j + 1, j] / den
            hess[j, j] = cs[j] * hess[j, j] + sn[j] * hess[j + 1, j]
            hess[j + 1, j] = 0.0
            g[j + 1] = -sn[j] * g[j]
            g[j] = cs[j] * g[j]
            k = j + 1
            total += 1
            done_at[(done_at < 0) & (np.abs(g[j + 1]) <= tol)] = k
            if np.all(done_at >= 0):
                break
        u = np.zeros((n, nb))
        for c in range(nb):
            kc = done_at[c] if done_at[c] >= 0 else k
            if kc > 0:
                y = sla.solve_triangular(hess[:kc, :kc, c], g[:kc, c], check_finite=False)
                u[:, c] = basis[:kc, :, c].T @ y
        x += psolve(u)
    r = b - matvec(x)
    return x, bool(np.all(np.linalg.norm(r, axis=0) <= tol)), total


class KronSumPreconditioner:
    """Exact inverse of ``kron(dmat, I) - kron(I, hA)`` (node-major), a Sylvester solve.

    With ``Z`` the ``nx x N`` matrix of a node-major vector, the operator is
    ``Z -> Z dmat^T - hA Z``. The real Schur form of ``dmat^T`` is computed once; that of
    the ``nx x nx`` matrix ``hA`` per update; each application is then a triangular
    Sylvester solve (LAPACK ``dtrsyl``), ``O(nx N (nx + N))`` flops. Used with ``hA`` the
    node average of ``(T/2) A_k``: the rest of the Jacobian is then a compact
    (smoothing) perturbation, and GMRES converges in a number of iterations that does
    not grow with ``N``.

    Parameters
    ----------
    dmat : numpy.ndarray, shape (N, N)
        The differentiation part of the collocation matrix (rows and columns of the
        unknown nodes).
    nx : int
        State dimension.
    """

    def __init__(self, dmat: np.ndarray, nx: int):
        self.n = dmat.shape[0]
        self.nx = nx
        self.t, self.u = sla.schur(dmat.T, output="real")
        self.s = self.q = None

    def update(self, ha: np.ndarray) -> None:
        """Take a new ``hA`` (its real Schur form is computed here, once per update).

        Parameters
        ----------
        ha : numpy.ndarray, shape (nx, nx)
            ``(T/2)`` times the node average of the Jacobian blocks ``A_k``.
        """
        self.s, self.q = sla.schur(ha, output="real")

    def __call__(self, b: np.ndarray) -> np.ndarray:
        """Apply the inverse to the columns of ``b`` (after :meth:`update`).

        Parameters
        ----------
        b : numpy.ndarray, shape (N nx, nb)
            Node-major right-hand sides.

        Returns
        -------
        numpy.ndarray, shape (N nx, nb)
            ``(kron(dmat, I) - kron(I, hA))^-1 b``.
        """
        nb = b.shape[1]
        rmat = b.T.reshape(nb, self.n, self.nx).transpose(0, 2, 1)  # (nb, nx, N)
        c = -(self.q.T @ rmat @ self.u)
        out = np.empty_like(c)
        for i in range(nb):
            y, scale, _ = sla.lapack.dtrsyl(self.s, self.t, c[i], isgn=-1)
            out[i] = y / scale
        z = self.q @ out @ self.u.T  # (nb, nx, N)
        return z.transpose(0, 2, 1).reshape(nb, -1).T
