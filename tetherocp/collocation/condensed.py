"""Linear solves of the segmented collocation matrix by condensation onto the joints.

On K segments (:mod:`tetherocp.collocation.segmented`) the periodic Newton matrix
``kron(D_seg, I_nx) - h blockdiag(A_k)`` couples the rows of segment s only to that
segment's own nodes (its local nodes 1 … P) and to its left joint ``j_s`` (local node 0,
the last own node of segment s − 1; ``j_0`` is node N). With ``u_s`` the unknowns of the
own nodes, each segment's rows read

    B_s u_s + C_s j_s = b_s,

so ``u_s = B_s^-1 (b_s - C_s j_s)``, and the segment's last node, the next joint, is an
affine function of ``j_s``: ``j_{s+1} = M_s j_s + g_s``. Periodicity (``j_K = j_0``) closes
these K relations into a cyclic block-bidiagonal system of ``K nx`` unknowns, the joints,
solved by dense LU; the own nodes follow segment by segment. It is the multiple-shooting
condensation of the collocation equations: the work is K LUs of order ``P nx`` (or
``P nx / 2``, below) and one of order ``K nx``, where the global transcription's dense
matrix needs one of order ``N nx`` (dumbbell, N = 150, K = 5: five of 60 and one of 20
instead of one of 300, after the second-order elimination). Pivoting is partial within
each block and within the joint system, so an unstable orbit (multipliers up to ~10) is
solved as accurately as by the dense LU of the whole matrix; the solution is the same to
round-off (test ``test_condensed_solve_equals_the_dense_lu``).

Second-order models ``x = [q; v]`` with ``A_k = [[0, I], [G_k, H_k]]`` get the exact
elimination of the ``q`` rows that the global dense solver uses, done within each segment.
With ``R = D[1:, 1:]``, ``c = D[1:, 0]`` the local differentiation rows of the own nodes and
``(q_j, v_j)`` the joint's state, the ``q`` rows give ``V = (R Q + c q_j^T - B_q) / h``
exactly, and the ``v`` rows become

    R^2 Q - h H o (R Q) - h^2 G o Q
        = h B_v + R B_q - h H o B_q - (R c) q_j^T + h c o (H q_j) - h c v_j^T

(``o``: node by node), ``P nx / 2`` unknowns per segment with the joint's full state on the
right. The next joint is ``(Q_P, V_P)``, ``V_P`` from the last ``q`` row.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import scipy.linalg as sla

__all__ = ["JointCondensation"]


def _lu(mat: np.ndarray):
    """LAPACK LU of ``mat`` (overwritten), or None if it is exactly singular."""
    lu, piv, info = sla.lapack.dgetrf(mat, overwrite_a=True)
    return (lu, piv) if info == 0 else None


def _lu_solve(lu, b: np.ndarray, trans: int = 0) -> np.ndarray:
    """``mat^-1 b`` (``trans=1``: ``mat^-T b``) from :func:`_lu`'s factors; NaN on failure."""
    x, info = sla.lapack.dgetrs(lu[0], lu[1], b, trans=trans)
    return x if info == 0 else np.full_like(b, np.nan)


class JointCondensation:
    """The segmented periodic Newton matrix's solves by condensation onto the joints.

    Built once per transcription (its constants); :meth:`factorize` then takes the
    Jacobian blocks of one Newton step.

    Parameters
    ----------
    d_local : numpy.ndarray, shape (P + 1, P + 1)
        The LGL differentiation matrix of one segment, on [-1, 1].
    segments : int
        K; the unknowns are the N = K P nodes 1 … N, node-major.
    h : float
        dν/dτ on a segment (T / 2K).
    nx : int
        State dimension.
    second_order : bool
        Whether every ``A_k = [[0, I], [G_k, H_k]]`` (the ``q`` rows are then eliminated
        exactly, halving each block's order).
    """

    def __init__(self, d_local: np.ndarray, segments: int, h: float, nx: int,
                 second_order: bool):
        self.k, self.p, self.nx, self.h = int(segments), d_local.shape[0] - 1, int(nx), h
        self.second_order = bool(second_order)
        k, p, h = self.k, self.p, self.h
        self._r = np.ascontiguousarray(d_local[1:, 1:])
        self._c = np.ascontiguousarray(d_local[1:, 0])
        # Within a segment the reduced unknowns are component-major, (a, i): the
        # assembly's innermost loops then run over the P nodes.
        n1 = nx // 2 if self.second_order else nx
        self._n1 = n1
        eye1 = np.eye(n1)
        # The next joint from the segment's unknowns u and its left joint j:
        # j_{s+1} = E u + F j (+ e(b) for second order).
        e_mat = np.zeros((nx, n1, p))
        f_mat = np.zeros((nx, nx))
        if self.second_order:
            e_mat[:n1, :, -1] = eye1  # Q_P
            e_mat[n1:] = eye1[:, :, None] * (self._r[-1] / h)  # V_P = (R[-1] Q + ...) / h
            f_mat[n1:, :n1] = (self._c[-1] / h) * eye1
            self._r2 = self._r @ self._r
            self._rc = self._r @ self._c
        else:
            e_mat[:, :, -1] = eye1
            # C_s = kron(c, I), the same for every segment, in (a, i) rows.
            coup = np.zeros((n1, p, nx))
            coup[np.arange(n1), :, np.arange(n1)] = self._c
            self._coup = coup.reshape(n1 * p, nx)
        self._e = e_mat.reshape(nx, n1 * p)
        self._f = f_mat
        # Joint system pattern: row block s reads j_{(s+1) mod K} - M_s j_s = g_s.
        self._z0 = np.zeros((k, nx, k, nx))
        for s in range(k):
            self._z0[s, :, (s + 1) % k] += np.eye(nx)

    def factorize(self, a_blocks: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
        """Factorise the matrix with Jacobian blocks ``a_blocks``; return ``b -> x``.

        Parameters
        ----------
        a_blocks : numpy.ndarray, shape (N, nx, nx)
            ``A_k = df/dx`` at nodes 1 … N.

        Returns
        -------
        callable
            ``solve(b)`` with ``b`` of shape (N nx, nb) returns ``x`` of the same shape,
            the solution of ``(kron(D_seg, I) - h blockdiag(A_k)) x = b``; NaN if a block
            or the joint system is exactly singular. The factors are kept, so one
            factorisation serves later right-hand sides (the chord steps).
        """
        k, p, nx, n1, h = self.k, self.p, self.nx, self._n1, self.h
        a = a_blocks.reshape(k, p, nx, nx)
        ip = np.arange(p)
        i1 = np.arange(n1)
        if self.second_order:
            g = a[:, :, n1:, :n1].transpose(0, 2, 1, 3)  # (K, a, i, b)
            hh = a[:, :, n1:, n1:].transpose(0, 2, 1, 3)
            # mat[s, a, i, b, l] = R2[i, l] d_ab - h H_si[a, b] R[i, l] - h^2 d_il G_si[a, b]
            mat = np.empty((k, n1, p, n1, p))
            np.multiply((-h * hh)[..., None], self._r[:, None, :], out=mat)
            mat[:, i1, :, i1, :] += self._r2
            mat[:, :, ip, :, ip] -= (h * h) * g.transpose(2, 0, 1, 3)
            # C_s on (q_j, v_j): (R c)_i d_ab - h c_i H_si[a, b], and h c_i d_ab.
            coup = np.zeros((k, n1, p, nx))
            coup[:, :, :, :n1] = (-h * self._c[:, None]) * hh
            coup[:, i1, :, i1] += self._rc
            coup[:, i1, :, n1 + i1] += h * self._c
            coup = coup.reshape(k, n1 * p, nx)
        else:
            hh = None
            mat = np.zeros((k, n1, p, n1, p))
            mat[:, i1, :, i1, :] = self._r
            mat[:, :, ip, :, ip] -= h * a.transpose(1, 0, 2, 3)
            coup = np.broadcast_to(self._coup, (k, n1 * p, nx))
        mat = mat.reshape(k, n1 * p, n1 * p)
        factors, y_mats = [], []
        for s in range(k):
            lu = _lu(mat[s].T)  # the transpose is Fortran-ordered: no copy
            if lu is None:
                return lambda b: np.full_like(b, np.nan)
            factors.append(lu)
            y_mats.append(_lu_solve(lu, coup[s], trans=1))
        y = np.stack(y_mats)  # (K, m, nx): B_s^-1 C_s
        z_mat = self._z0.copy()
        z_mat[np.arange(k), :, np.arange(k)] -= self._f - self._e @ y  # M_s
        joints_lu = _lu(z_mat.reshape(k * nx, k * nx))
        if joints_lu is None:
            return lambda b: np.full_like(b, np.nan)
        return lambda b: self._solve(factors, y, joints_lu, hh, b)

    def _solve(self, factors, y, joints_lu, hh, b: np.ndarray) -> np.ndarray:
        """``x`` from the factors of :meth:`factorize` for ``b`` of shape (N nx, nb)."""
        k, p, nx, n1, h = self.k, self.p, self.nx, self._n1, self.h
        nb = b.shape[1]
        bb = b.reshape(k, p, nx, nb).transpose(0, 2, 1, 3)  # (K, component, i, nb)
        if self.second_order:
            bq, bv = bb[:, :n1], bb[:, n1:]
            # h B_v + R B_q - h H o B_q, per segment and component.
            rhs = h * bv + self._r @ bq - h * np.einsum("saib,sbin->sain", hh, bq)
            extra = np.zeros((k, nx, nb))
            extra[:, n1:] = -bq[:, :, -1] / h
        else:
            rhs = bb
            extra = 0.0
        rhs = rhs.reshape(k, n1 * p, nb)
        w = np.stack([_lu_solve(factors[s], rhs[s], trans=1) for s in range(k)])
        g_vec = self._e @ w + extra  # (K, nx, nb)
        # joints[s] is j_s, the joint on the left of segment s (j_0 = node N).
        joints = _lu_solve(joints_lu, g_vec.reshape(k * nx, nb)).reshape(k, nx, nb)
        u = (w - y @ joints).reshape(k, n1, p, nb)
        out = np.empty((k, nx, p, nb))
        out[:, :n1] = u
        if self.second_order:
            out[:, n1:] = (self._r @ u + self._c[:, None] * joints[:, :n1, None] - bq) / h
        return out.transpose(0, 2, 1, 3).reshape(k * p * nx, nb)
