"""The Newton back end of the collocation, and the linear solves of its matrices.

:class:`CollocationNewton` is mixed into
:class:`~tetherocp.collocation.PeriodicCollocation` (``solver="newton"``). It solves the
square collocation system ``r(z) = 0`` of :mod:`tetherocp.collocation.transcription` by a
damped Newton iteration (Armijo backtracking on ``||r||_2``) with the assembled Jacobian
``kron(D_eff, I_nx) - (T/2) blockdiag(A_k)``.

The Newton systems are solved either by dense LAPACK LU (``O((N nx)^3)``, which grows too
costly for the flexible models' ``N nx`` in the thousands; for second-order models
``x = [q; q']`` the ``q`` rows are eliminated first, exactly, leaving a matrix of order
``N nx / 2`` and 8x fewer flops) or by right-preconditioned GMRES
(:func:`~tetherocp.collocation.krylov.gmres`) whose preconditioner is the exact inverse of
the Jacobian with every ``A_k`` replaced by their node average ``A_bar``:
``kron(D, I) - (T/2) kron(I, A_bar)`` is a Kronecker sum, inverted by one Sylvester solve
on precomputed Schur forms (:class:`~tetherocp.collocation.krylov.KronSumPreconditioner`,
``O(nx N (nx + N))``). The remainder ``(T/2) blockdiag(A_k - A_bar)`` is a compact
(smoothing) perturbation after preconditioning, so GMRES needs few iterations (observed
2–10 per Newton step) independent of ``N``. If GMRES does not converge the step falls back
to LU. The same linear solves serve the global monodromy
(:mod:`tetherocp.collocation.monodromy`), on the matrix with ``Phi_0`` given instead of
periodicity.

With LU, a factorisation is reused for chord steps (``z -= J_old^-1 r``) once a full
Newton step has cut ``||r||_2`` by the factor ``chord_contraction`` (1e-2): the Jacobian
then changes little over the remaining steps, a chord step contracts about as much as the
step the factors were made for, and it costs one residual and one back-substitution
(dumbbell, N = 60: about 0.05 ms, a Newton step 0.19 ms). A chord step that contracts less
is discarded and the Jacobian re-evaluated at the same point; the iteration converges to
the same root.

Option ``linear_solver``: ``"auto"`` (on segments the condensation; else LU when the matrix
it factorises has order at most :data:`DENSE_MAX`, else GMRES), ``"dense"``, ``"gmres"``,
``"condensed"`` (segmented transcriptions only: the block-banded matrix condensed onto the
segments' joints, :mod:`tetherocp.collocation.condensed`; chord steps as for LU). The
residual and the Jacobian blocks are evaluated through preallocated buffers
(:class:`~tetherocp.codegen.kernel.Kernel`; for small models on the dense path compiled to
C, see ``backend`` of :class:`~tetherocp.collocation.PeriodicCollocation`), and a step's
Jacobian only when the line search's last residual (that of the new point) is not yet
converged.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla

from tetherocp.collocation.condensed import JointCondensation
from tetherocp.collocation.krylov import KronSumPreconditioner, gmres

__all__ = ["DENSE_MAX", "NEWTON_DEFAULTS", "CollocationNewton"]

#: Newton options and their defaults.
NEWTON_DEFAULTS: dict = {
    "tol": 1e-10,  # max-norm collocation residual at which the iteration stops
    "max_iter": 100,  # steps (Newton and chord)
    # A full step this small relative to max|x| means round-off is reached: accept if the
    # residual is below acceptable_tol (the analogue of IPOPT's acceptable level).
    "step_tol": 1e-14,
    "acceptable_tol": 1e-7,
    "armijo": 1e-4,  # sufficient-decrease constant of the backtracking line search
    "min_step": 2.0**-20,  # smallest line-search step before giving up
    # "dense" (LAPACK LU of the N nx square Jacobian), "gmres" (Kronecker-sum
    # preconditioned GMRES, LU fallback), "condensed" (segments only: onto the joints)
    # or "auto" (condensed on segments, else dense up to N nx = 500).
    "linear_solver": "auto",
    # Chord steps (dense LU and condensed): after a full Newton step that cut ||r||_2 at least by
    # this factor, the next steps reuse its factorisation for as long as each cuts ||r||_2
    # by this factor again (a step that does not is discarded and the Jacobian is
    # re-evaluated at the same point). 0 disables them.
    "chord_contraction": 1e-2,
    "verbose": False,
}

#: Largest order of the dense matrix (``N nx``, or ``N nx / 2`` after the second-order
#: elimination) for which "auto" uses LU. Measured from the equilibrium (CPU ms, LU
#: against GMRES): dumbbell N = 250 (order 500) 29 / 40, N = 350 (700) 68 / 70; flexible
#: n = 4 N = 40 (320) 12 / 14, N = 60 (480) 27 / 20; n = 8 N = 30 (480) 22 / 15.
DENSE_MAX = 500


def _lu_factor(mat: np.ndarray):
    """LAPACK LU (``getrf``) of ``mat`` (overwritten), or None if it is exactly singular.

    LAPACK is called directly: SciPy's ``lu_factor``/``lu_solve`` wrappers (the same
    ``getrf``/``getrs`` calls) cost about 20 us each, a tenth of a coarse Newton step.
    """
    lu, piv, info = sla.lapack.dgetrf(mat, overwrite_a=True)
    return (lu, piv) if info == 0 else None


def _lu_apply(lu, b: np.ndarray) -> np.ndarray:
    """``mat^-1 b`` from :func:`_lu_factor`'s factors (``getrs``); NaN if there are none."""
    if lu is None:
        return np.full_like(b, np.nan)
    x, info = sla.lapack.dgetrs(lu[0], lu[1], b)
    return x if info == 0 else np.full_like(b, np.nan)


class CollocationNewton:
    """The Newton back end and the collocation matrices' linear solves, as a mixin.

    The methods read the host's grid and model (``n``, ``nx``, ``_h`` = T/2, ``_d_per``,
    ``_second_order``), its options (keys of :data:`NEWTON_DEFAULTS`), its kernels of
    the residual's ``f`` at the nodes and of the Jacobian blocks (``_f_nodes_kernel``,
    ``_a_blocks_kernel``), its dense assembly ``_assemble`` and its counters
    ``_last_stats``; :meth:`_init_linear_solvers` sets up their own state.
    """

    def _init_linear_solvers(self, d_per: np.ndarray, d_ivp: np.ndarray) -> None:
        """The two collocation matrices' differentiation parts and their preconditioners.

        ``"per"`` is the periodic (Newton) matrix, ``"ivp"`` the one with ``X_0`` given
        (the global monodromy).
        """
        # A segmented transcription has no initial-value matrix (d_ivp is None).
        self._dmat = {k: v for k, v in (("per", d_per), ("ivp", d_ivp)) if v is not None}
        self._dmat_sq = {k: v @ v for k, v in self._dmat.items()}
        self._precond = {k: KronSumPreconditioner(v, self.nx) for k, v in self._dmat.items()}
        self._condensation = None  # built on the first segmented factorisation
        self._dense_max = DENSE_MAX
        self._gmres_maxiter = 60  # Krylov dimension per cycle (observed need: 2-25)

    def _newton_residual(self, zmat, p):
        """The imposed residual ``D_per X - (T/2) f`` (nodes 1..N), node-major."""
        f = self._f_nodes_kernel(zmat.T, p)  # (nx, N)
        return (self._d_per @ zmat - self._h * f.T).ravel()

    def _linear_solve(self, which: str, a_dense: np.ndarray, b: np.ndarray, tol: np.ndarray,
                      method: str, stats: dict) -> np.ndarray:
        """Solve ``(kron(dmat, I) - (T/2) blockdiag(A_k)) x = b`` for ``b`` (N nx, nb).

        ``which`` is ``"per"`` (periodic, the Newton matrix) or ``"ivp"`` (the monodromy
        matrix). ``method`` is ``"dense"`` (LAPACK LU) or ``"gmres"`` (Kronecker-sum
        preconditioned GMRES, falling back to LU if it does not converge).
        """
        nx, n, h = self.nx, self.n, self._h
        dmat = self._dmat[which]
        if method == "gmres":
            blocks = a_dense.reshape(nx, n, nx).transpose(1, 0, 2)  # (N, nx, nx)
            prec = self._precond[which]
            prec.update(h * blocks.mean(axis=0))

            def matvec(v):
                nb = v.shape[1]
                vv = v.T.reshape(nb, n, nx)
                out = dmat @ vv - h * (blocks @ vv[..., None])[..., 0]
                return out.reshape(nb, -1).T

            x, ok, its = gmres(matvec, prec, b, tol, maxiter=self._gmres_maxiter)
            stats["gmres_iterations"] = stats.get("gmres_iterations", 0) + its
            if ok:
                return x
            stats["gmres_fallbacks"] = stats.get("gmres_fallbacks", 0) + 1
        stats["dense_factorizations"] = stats.get("dense_factorizations", 0) + 1
        return self._factorize(which, a_dense)(b)

    def _factorize_condensed(self, a_dense: np.ndarray):
        """The segmented periodic matrix's solver, by condensation onto the joints
        (:class:`~tetherocp.collocation.condensed.JointCondensation`); ``b`` is (N nx, nb)."""
        nx, n = self.nx, self.n
        if self._condensation is None:
            self._condensation = JointCondensation(self.layout.local.D, self.segments,
                                                   self._h, nx, self._second_order)
        blocks = a_dense.reshape(nx, n, nx).transpose(1, 0, 2)  # (N, nx, nx), A_k
        return self._condensation.factorize(blocks)

    def _factorize(self, which: str, a_dense: np.ndarray):
        """Dense LU of ``kron(dmat, I) - (T/2) blockdiag(A_k)``, as a solver ``b -> x``.

        ``b`` is (N nx, nb). The factors are kept in the returned callable, so one
        factorisation serves several right-hand sides, also later ones (the chord steps
        of :meth:`_solve_newton`). Second-order models go through
        :meth:`_factorize_second_order`. A singular matrix gives a solver returning NaN.
        """
        if self._second_order:
            return self._factorize_second_order(which, a_dense)
        lu = _lu_factor(self._assemble(self._dmat[which], a_dense))
        return lambda b: _lu_apply(lu, b)

    def _factorize_second_order(self, which: str, a_dense: np.ndarray):
        """The dense solver for ``x = [q; v]``, ``A_k = [[0, I], [G_k, H_k]]``, on
        ``N nx / 2`` unknowns.

        With ``Dk = kron(dmat, I)`` the ``q`` rows read ``Dk x_q - h x_v = b_q``: they give
        ``x_v = (Dk x_q - b_q) / h`` exactly, and the ``v`` rows become
        ``((Dk - h H) Dk - h^2 G) x_q = h b_v + (Dk - h H) b_q`` (``G``, ``H`` block
        diagonal). The same solution as the full LU to round-off, with 8x fewer flops
        (dumbbell, N = 150: a 300^2 LU instead of 600^2).
        """
        nx, n, h = self.nx, self.n, self._h
        n2 = nx // 2
        dmat = self._dmat[which]
        blocks = a_dense.reshape(nx, n, nx).transpose(1, 0, 2)  # (N, nx, nx), A_k
        g, hh = blocks[:, n2:, :n2], blocks[:, n2:, n2:]
        # Component-major unknowns (a, k): m[a, k, b, j] = (dmat^2)[k, j] delta_ab
        # - h H_k[a, b] dmat[k, j] - h^2 delta_kj G_k[a, b]. In this order the innermost
        # loops of the assembly run over nodes (length N), not over n2 components.
        m = np.empty((n2, n, n2, n))
        np.multiply((-h * hh).transpose(1, 2, 0)[:, :, :, None], dmat,
                    out=m.transpose(0, 2, 1, 3))
        d2 = self._dmat_sq[which]
        for ia in range(n2):
            m[ia, :, ia, :] += d2
        ik = np.arange(n)
        m[:, ik, :, ik] -= (h * h) * g
        lu = _lu_factor(m.reshape(n2 * n, n2 * n))

        def solve(b: np.ndarray) -> np.ndarray:
            nb = b.shape[1]
            bb = b.reshape(n, nx, nb)
            bq, bv = bb[:, :n2], bb[:, n2:]
            dbq = (dmat @ bq.reshape(n, n2 * nb)).reshape(n, n2, nb)
            rhs = h * bv + dbq - h * (hh @ bq)  # (N, n2, nb)
            xq = _lu_apply(lu, rhs.transpose(1, 0, 2).reshape(n2 * n, nb))
            out = np.empty((n, nx, nb))
            out[:, :n2] = xq.reshape(n2, n, nb).transpose(1, 0, 2)
            dxq = (dmat @ out[:, :n2].reshape(n, n2 * nb)).reshape(n, n2, nb)
            out[:, n2:] = (dxq - bq) / h
            return out.reshape(n * nx, nb)

        return solve

    @property
    def dense_size(self) -> int:
        """Order of the matrix a dense linear solve factorises: ``N nx / 2`` for
        second-order models (:meth:`_factorize_second_order`), ``N nx`` otherwise."""
        return self.n * (self.nx // 2 if self._second_order else self.nx)


    def _method(self, method: str) -> str:
        if method == "auto":
            if self.segments > 1:
                return "condensed"
            # Dense LU is exact and cheap for small systems; for large ones (e.g. 32 states
            # at N = 150: LU of 2400^2 after the second-order elimination ~ 0.3 s)
            # preconditioned GMRES is far cheaper.
            return "dense" if self.dense_size <= self._dense_max else "gmres"
        if method not in ("dense", "gmres", "condensed"):
            raise ValueError("linear solver must be 'auto', 'dense', 'gmres' or 'condensed', "
                             f"got {method!r}")
        if method == "condensed" and self.segments == 1:
            raise ValueError("linear solver 'condensed' needs a segmented transcription "
                             "(segments > 1)")
        return method

    def _solve_newton(self, zmat, p, tol):
        opt = self.options
        method = self._method(opt["linear_solver"])
        z = zmat.ravel().copy()
        shape = (self.n, self.nx)
        iters = 0
        stats = self._last_stats
        # The factorised Newton matrix of the last full step, while chord steps may reuse
        # it: in the quadratic range a factorisation costs several times a residual, and
        # the chord step's contraction, about that of the step it was factorised for, is
        # then still far below 1. The iteration converges to the same root.
        chord = None
        # The residual at an accepted point is the line search's last one: the Jacobian
        # blocks are evaluated only when another step is taken.
        r = self._newton_residual(zmat, p)
        while True:
            rmax = np.max(np.abs(r))
            if not np.isfinite(rmax):
                return z.reshape(shape), r, "Invalid_Number_Detected", False, iters
            if opt["verbose"]:
                print(f"newton {iters:3d}  max|r| = {rmax:.3e}")
            if rmax <= tol:
                return z.reshape(shape), r, "Solve_Succeeded", True, iters
            if iters >= opt["max_iter"]:
                return z.reshape(shape), r, "Maximum_Iterations_Exceeded", False, iters
            norm0 = np.linalg.norm(r)
            if chord is not None:
                z_try = z + chord(-r[:, None])[:, 0]
                r_try = self._newton_residual(z_try.reshape(shape), p)
                norm_try = np.linalg.norm(r_try)
                if np.isfinite(norm_try) and norm_try <= opt["chord_contraction"] * norm0:
                    iters += 1
                    stats["chord_steps"] = stats.get("chord_steps", 0) + 1
                    z, r = z_try, r_try
                    continue
                stats["chord_rejections"] = stats.get("chord_rejections", 0) + 1
                chord = None
            a = self._a_blocks_kernel(z.reshape(shape).T, p)
            if not np.all(np.isfinite(a)):
                return z.reshape(shape), r, "Invalid_Number_Detected", False, iters
            if method in ("dense", "condensed"):
                key = f"{method}_factorizations"
                stats[key] = stats.get(key, 0) + 1
                solver = (self._factorize("per", a) if method == "dense"
                          else self._factorize_condensed(a))
                dz = solver(-r[:, None])[:, 0]
            else:
                # Inexact Newton forcing term min(1e-4, ||r||) keeps quadratic
                # convergence; the floor is far below tol so the last step is as good
                # as an exact one.
                ltol = np.array([max(min(1e-4, norm0) * norm0, 1e-3 * tol)])
                dz = self._linear_solve("per", a, -r[:, None], ltol, method, stats)[:, 0]
            if not np.all(np.isfinite(dz)):
                return z.reshape(shape), r, "Singular_Jacobian", False, iters
            iters += 1
            # Backtracking on ||r||_2 (Armijo): the Newton direction is a descent direction.
            alpha = 1.0
            while True:
                z_try = z + alpha * dz
                r_try = self._newton_residual(z_try.reshape(shape), p)
                norm_try = np.linalg.norm(r_try)
                if np.isfinite(norm_try) and norm_try <= (1.0 - opt["armijo"] * alpha) * norm0:
                    break
                alpha *= 0.5
                if alpha < opt["min_step"]:
                    break
            if alpha < opt["min_step"]:
                # No decrease along the Newton direction: converged to round-off if the
                # residual is already small, else a genuine failure.
                if rmax <= opt["acceptable_tol"]:
                    return z.reshape(shape), r, "Solved_To_Acceptable_Level", True, iters
                return z.reshape(shape), r, "Line_Search_Failed", False, iters
            z, r = z_try, r_try
            if (method in ("dense", "condensed") and alpha == 1.0
                    and norm_try <= opt["chord_contraction"] * norm0):
                chord = solver
            if alpha == 1.0 and np.max(np.abs(dz)) <= opt["step_tol"] * (1 + np.max(np.abs(z))):
                rmax = np.max(np.abs(r_try))
                if rmax <= tol:
                    return z.reshape(shape), r, "Solve_Succeeded", True, iters
                if rmax <= opt["acceptable_tol"]:
                    return z.reshape(shape), r, "Solved_To_Acceptable_Level", True, iters
