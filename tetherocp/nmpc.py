"""Nonlinear model predictive control of the tether current within its limits.

The energy-rate law of :mod:`tetherocp.control` is a proportional law that does not know
the tether's current limits; clipping its command makes a loop its stability argument no
longer covers. This module tracks the same reference periodic orbit by solving, at every
control interval, a finite-horizon optimal-control problem on the filter's own model with
the limits as hard bounds.

Problem (one control interval Δν = ``rk4_steps`` · h of true anomaly, N intervals)::

    min   Σ_{k<N} ½‖r(x_k, ν_k, u_k)‖² + ρ Σ_k (s_k + ½ s_k²) + ½ (x_N − x_ref)ᵀ P(ν_N) (x_N − x_ref)
    s.t.  x_0 = x̂,  x_{k+1} = F(x_k, ν_k, u_k),  lb(ν_k) ≤ u_k ≤ ub(ν_k),
          |c_j(x_k)| ≤ b_j + s_k,  s_k ≥ 0          (soft bounds, optional)

* Transcription: multiple shooting. F is ``rk4_steps`` calls of the RK4 step Function the
  filter predicts with (:func:`tetherocp.models.rk4_step`, h an input).
* The decision u_k of a tether's NMPC (:func:`tether_nmpc`) is the current's offset from
  the reference law, held over the interval: the current applied at filter step j is
  u_ref(ν_j) + u_k. A current held as a whole over a 60 s interval could not follow the
  law's variation within it (a forced ripple of 15 m at the dumbbell's tip); the offset
  is zero on the reference orbit. With the filter's own step (``rk4_steps`` =
  ``interval_steps``) the model holds the law over each step as the loop does; longer
  steps see u_ref at their stages' ν (the law inside the right-hand side), which follows
  the held law to first order in the filter's step. Figs. 7-8 disturbance, exact
  feedback, 60 s intervals: the tip settles to within 0.26 m of the reference with 1 s
  steps, 1.1 m with 10 s steps, against 9 m when each 10 s step held the law. The hard limits
  then bound u_k on each interval by u_min − min_j u_ref(ν_j) and u_max − max_j u_ref(ν_j)
  over its filter steps, so the current is within them at every step.
* Tracking residual r: weighted deviations from the reference orbit of the libration
  state (the tip line's angles and rates) and, for the flexible tether, of the shape (each
  segment's angles and rates relative to the tip line), and the offset scaled by the
  law's mean. Weights are per group.
* Soft bounds: |θ_tip| ≤ θ_max, |φ_tip| ≤ φ_max with one slack per interval and an exact
  (L1) penalty ρ s: the solution satisfies the bounds whenever it can and ρ exceeds the
  bound's multiplier, and the problem stays feasible when it cannot. The ½ρ s² term
  keeps the QP strictly convex for a Riccati-based QP solver without moving that
  solution (its optimality condition ρ(1 + s) = λ has s = 0 for λ ≤ ρ).
* Terminal cost: the cost-to-go of the periodic LQR of the same cost on the linearisation
  about the reference orbit (:func:`periodic_riccati`). Near the orbit, with the limits
  inactive, the finite-horizon problem then has the infinite-horizon solution, whatever
  N; the horizon only has to be long enough for the limits and soft bounds. A Floquet
  (Lyapunov) cost of the uncontrolled orbit was not chosen: it is the cost of the open
  loop's continuation, which does not exist for an unstable orbit (Fig. 9: |μ| = 1.0012)
  and overstates the cost-to-go of a controllable one.

Solvers, on the same transcription:

* ``"rti"``: real-time iteration, one Gauss-Newton SQP step per control interval,
  warm-started by shifting the previous solution one interval (the last control repeated,
  the last state propagated with it). The QP is solved by HPIPM (a Riccati-structured
  interior-point solver shipped with CasADi) or qrqp (CasADi's own active-set solver,
  code-generated with the step for C). The first call (or a call that does not follow
  the previous one by one interval) starts from the model's prediction under the
  reference law and iterates to convergence (:data:`COLD_ITERATIONS`).
* ``"ipopt"``: the same NLP solved to convergence (exact Hessian), warm-started from the
  shifted solution: the reference the RTI is tested against.

Everything per step is a ``casadi.Function`` (:meth:`ShootingNmpc.functions`): the
shift, the cold start, the QP data (linearisation, Gauss-Newton Hessian, gradient and
constraint Jacobian), and with qrqp the whole step; they run in the VM or compiled to C.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from tetherocp.fourier import FourierSeries

__all__ = ["COLD_ITERATIONS", "NmpcController", "PeriodicRiccati", "ShootingNmpc",
           "SoftBounds", "VectorSeries", "interval_functions", "periodic_riccati",
           "tether_nmpc"]

#: Gauss-Newton iterations of a cold start (the first call): from the prediction under the
#: reference law the RTI iterates converge to round-off within a few; the loop stops
#: earlier when a step changes no variable by more than :data:`COLD_TOLERANCE`.
COLD_ITERATIONS = 20
COLD_TOLERANCE = 1e-10

#: Largest multiple of the interval by which a call may follow the previous one and still
#: be warm-started by a shift (a call at another time starts cold).
_SHIFT_SLACK = 1e-9

#: QP solvers the controller knows (both ship in CasADi's wheel).
QP_SOLVERS = ("hpipm", "qrqp")


def _hpipm_options(N: int, nx: int, nv: int, ng: int) -> dict:
    """Options of CasADi's HPIPM interface for the stage structure of the QP.

    The interface boxes every variable; an infinite bound is given as ±HPIPM_INF (its
    default, 1e8, leaves the complementarity tolerance out of reach: 50 iterations
    without convergence on the dumbbell's QP, against 10 at 1e4). The tolerances are
    well below the iteration's own progress: an RTI step is the next iterate.
    """
    return {"N": N, "nx": [nx] * (N + 1), "nu": [nv] * N + [0], "ng": [ng] * N + [0],
            "inf": HPIPM_INF, "error_on_fail": False,
            "hpipm": {"mode": "speed", "iter_max": 50, "res_g_max": 1e-10,
                      "res_b_max": 1e-10, "res_d_max": 1e-10, "res_m_max": 1e-10}}


#: What HPIPM is given for an infinite bound (states in rad and rad per unit ν, currents in
#: A or ε̄: far beyond any value a tether reaches).
HPIPM_INF = 1e4


def _qrqp_options() -> dict:
    return {"print_iter": False, "print_header": False, "print_info": False,
            "error_on_fail": False, "max_iter": 200}


@dataclass(frozen=True)
class VectorSeries:
    """A vector of 2π-periodic functions as truncated Fourier series of ν.

    Attributes
    ----------
    series : tuple of FourierSeries
        One per component.
    """

    series: tuple[FourierSeries, ...]

    @classmethod
    def fit(cls, samples, rtol: float = 1e-10) -> VectorSeries:
        """Series through uniform samples, row j at ν_j = 2π j / M.

        Parameters
        ----------
        samples : array_like
            Shape (M, m).
        rtol : float
            Trailing harmonics below ``rtol`` × each component's largest are dropped.

        Returns
        -------
        VectorSeries
            One Fourier series per column, in the samples' units.
        """
        s = np.asarray(samples, dtype=float)
        return cls(tuple(FourierSeries.fit(s[:, i], rtol=rtol) for i in range(s.shape[1])))

    def __call__(self, nu) -> np.ndarray:
        """Values at numeric ν, shape (len(ν), m)."""
        return np.stack([f(nu) for f in self.series], axis=-1)

    def expression(self, nu):
        """The vector as a CasADi column of ν: one sine and one cosine for every component
        (the harmonics by the angle-addition recurrence, shared).

        Parameters
        ----------
        nu : casadi.SX or casadi.MX
            True anomaly ν, rad, scalar.

        Returns
        -------
        casadi.SX or casadi.MX
            Column of the m components at ν.
        """
        top = max(f.harmonics for f in self.series)
        c1, s1 = ca.cos(nu), ca.sin(nu)
        cos_k, sin_k = [1.0], [0.0]
        ck, sk = c1, s1
        for _ in range(top):
            cos_k.append(ck)
            sin_k.append(sk)
            ck, sk = ck * c1 - sk * s1, sk * c1 + ck * s1
        out = []
        for f in self.series:
            total = f.a[0]
            for k in range(1, f.a.size):
                total = total + f.a[k] * cos_k[k] + f.b[k] * sin_k[k]
            out.append(total)
        return ca.vertcat(*out)


@dataclass(frozen=True)
class SoftBounds:
    """Soft bounds |c_j(x)| ≤ b_j with an exact penalty.

    Attributes
    ----------
    function : casadi.Function
        ``(x) -> c`` (m values).
    bound : numpy.ndarray
        b (m values, > 0), in c's unit.
    penalty : float
        ρ > 0: cost per unit of violation (one slack per interval bounds all m).
    """

    function: ca.Function
    bound: np.ndarray
    penalty: float


@dataclass
class PeriodicRiccati:
    """The periodic LQR of a tracking cost about a periodic orbit.

    Attributes
    ----------
    nu : numpy.ndarray
        Phases ν_j = 2π j / M, rad.
    P : numpy.ndarray
        Cost-to-go matrices at the phases, shape (M, nx, nx): V = ½ δxᵀ P δx.
    K : numpy.ndarray
        LQR gains, shape (M, nu, nx): δu = −K δx.
    periods : int
        Backward periods iterated.
    change : float
        Relative change of P over the last period (converged below the tolerance).
    multipliers : numpy.ndarray
        Eigenvalues of the LQR closed loop over one period (sorted by decreasing modulus):
        the growth per orbit of the slowest disturbance under the local law.
    """

    nu: np.ndarray
    P: np.ndarray
    K: np.ndarray
    periods: int
    change: float
    multipliers: np.ndarray

    @property
    def converged(self) -> bool:
        """Whether the backward iteration met its tolerance."""
        return bool(self.change <= RICCATI_TOL)


#: Relative change of P over one period at which the backward iteration stops, and the
#: most periods it runs (a mode that the current barely reaches converges slowly; the
#: cost-to-go of that many periods is still a valid terminal cost).
RICCATI_TOL = 1e-11
RICCATI_PERIODS = 400
#: Harmonics of the terminal cost's factor L(ν) (P = L Lᵀ) below this fraction of each
#: entry's largest are dropped: the terminal cost needs no more than a few digits, and
#: the fit through P's converged samples would otherwise keep harmonics of their noise.
FACTOR_RTOL = 1e-6


def periodic_riccati(A, B, Q, R, S=None, tol: float = RICCATI_TOL,
                     max_periods: int = RICCATI_PERIODS) -> PeriodicRiccati:
    """Periodic solution of the discrete Riccati recursion by backward iteration.

    Stage cost ½ (δxᵀ Q_j δx + 2 δuᵀ S_j δx + δuᵀ R_j δu), dynamics
    δx_{j+1} = A_j δx_j + B_j δu_j, j = 0 … M−1, repeating with period M. The recursion
    P_j = Q_j + A_jᵀ P_{j+1} A_j − (A_jᵀ P_{j+1} B_j + S_jᵀ) K_j,
    K_j = (R_j + B_jᵀ P_{j+1} B_j)⁻¹ (B_jᵀ P_{j+1} A_j + S_j) is run backward from
    P = Q_0 until P_0 repeats to ``tol`` (relative, max norm) or ``max_periods``.

    Parameters
    ----------
    A, B : array_like
        Shapes (M, nx, nx) and (M, nx, nu).
    Q, R : array_like
        Shapes (M, nx, nx) and (M, nu, nu).
    S : array_like, optional
        Shape (M, nu, nx); zero by default.
    tol : float
        Relative change of P_0 over a period that ends the iteration.
    max_periods : int
        Most periods iterated.

    Returns
    -------
    PeriodicRiccati
        With ``nu`` the uniform phases 2π j / M.
    """
    A, B, Q, R = (np.asarray(a, dtype=float) for a in (A, B, Q, R))
    M, nx, nu = B.shape
    S = np.zeros((M, nu, nx)) if S is None else np.asarray(S, dtype=float)
    P = Q[0].copy()
    Ps, Ks = np.empty((M, nx, nx)), np.empty((M, nu, nx))
    change, periods = math.inf, 0
    while periods < max_periods:
        P_start = P.copy()
        for j in range(M - 1, -1, -1):
            PA, PB = P @ A[j], P @ B[j]
            K = np.linalg.solve(R[j] + B[j].T @ PB, B[j].T @ PA + S[j])
            P = Q[j] + A[j].T @ PA - (A[j].T @ PB + S[j].T) @ K
            P = 0.5 * (P + P.T)
            Ps[j], Ks[j] = P, K
        periods += 1
        change = float(np.max(np.abs(P - P_start)) / max(np.max(np.abs(P)), 1e-300))
        if change <= tol:
            break
    closed = np.eye(nx)
    for j in range(M):
        closed = (A[j] - B[j] @ Ks[j]) @ closed
    mu = np.linalg.eigvals(closed)
    mu = mu[np.argsort(-np.abs(mu))]
    return PeriodicRiccati(nu=2 * np.pi * np.arange(M) / M, P=Ps, K=Ks, periods=periods,
                           change=change, multipliers=mu)


def interval_functions(step: ca.Function, h: float, steps: int, name: str = "nmpc",
                       step_sens: ca.Function | None = None) -> tuple[ca.Function, ca.Function]:
    """One control interval of ``steps`` calls of ``step``, and its sensitivities.

    Parameters
    ----------
    step : casadi.Function
        ``(x, nu, u, h) -> x_next``.
    h : float
        Step, rad of true anomaly.
    steps : int
        Steps per interval.
    name : str
        Name prefix.
    step_sens : casadi.Function, optional
        ``(x, nu, u, h) -> (x_next, A, B)``: the step with its Jacobians (e.g.
        :func:`tetherocp.models.rk4_sensitivity`); default: the SX Jacobian of ``step``.

    Returns
    -------
    interval_sens : casadi.Function
        ``(x, nu, u) -> (x_next, A, B)``: the state after the interval and its Jacobians
        with respect to x and u, chained step by step from one Function of a step's
        Jacobians (the C holds one copy of the step's derivative).
    interval : casadi.Function
        ``(x, nu, u) -> x_next``: the same steps without derivatives.
    """
    nx = step.size1_in(0)
    x, nu, u = ca.SX.sym("x", nx), ca.SX.sym("nu"), ca.SX.sym("u")
    xn = step(x, nu, u, h)
    if step_sens is None:
        step_sens = ca.Function(f"{name}_step_sens", [x, nu, u],
                                [xn, ca.jacobian(xn, x), ca.jacobian(xn, u)])
    else:
        xm, num, um = ca.MX.sym("x", nx), ca.MX.sym("nu"), ca.MX.sym("u")
        step_sens = ca.Function(f"{name}_step_sens", [xm, num, um], step_sens(xm, num, um, h))
    step_only = ca.Function(f"{name}_step", [x, nu, u], [xn])
    xm, num, um = ca.MX.sym("x", nx), ca.MX.sym("nu"), ca.MX.sym("u")
    xk, Phi, Gam, xf = xm, ca.MX.eye(nx), ca.MX.zeros(nx, 1), xm
    for j in range(steps):
        xk, Jx, Ju = step_sens(xk, num + j * h, um)
        Phi, Gam = ca.mtimes(Jx, Phi), ca.mtimes(Jx, Gam) + Ju
        xf = step_only(xf, num + j * h, um)
    sens = ca.Function(f"{name}_interval_sens", [xm, num, um], [xk, Phi, Gam],
                       ["x", "nu", "u"], ["x_next", "A", "B"])
    plain = ca.Function(f"{name}_interval", [xm, num, um], [xf], ["x", "nu", "u"], ["x_next"])
    return sens, plain


class ShootingNmpc:
    """Multiple-shooting tracking NMPC of a model given as Functions (model-agnostic).

    Variables w = [x_0, v_0, x_1, v_1, …, x_{N−1}, v_{N−1}, x_N], v_k = [u_k] or
    [u_k, s_k] with the soft bounds' slack; constraints per interval k: the gap
    F(x_k, ν_k, u_k) − x_{k+1} = 0, then (with soft bounds) c(x_k) − s_k ≤ b and
    −c(x_k) − s_k ≤ b. This is the stage order HPIPM's interface reads.

    Parameters
    ----------
    step : casadi.Function
        ``(x, nu, u, h) -> x_next``: one RK4 step (or any one-step map).
    h : float
        Step of ``step`` in true anomaly, rad.
    rk4_steps : int
        Steps per control interval (Δν = rk4_steps · h).
    horizon : int
        Control intervals N, ≥ 1.
    stage_residual : casadi.Function
        ``(x, nu, u) -> r``: stage cost ½‖r‖².
    terminal : casadi.Function or None
        ``(x, nu) -> r_N``: terminal cost ½‖r_N‖²; None for none.
    limits : tuple of float
        (u_min, u_max), either may be infinite.
    guess_law : casadi.Function
        ``(nu) -> u``: the control a cold start predicts with.
    soft : SoftBounds, optional
        Soft state bounds.
    name : str
        Prefix of the Functions' names (a C identifier).
    bounds : casadi.Function, optional
        ``(nu) -> (lb, ub)``: the bounds on the control of the interval starting at ν,
        when they vary (default: ``limits`` on every interval).
    step_sens : casadi.Function, optional
        ``(x, nu, u, h) -> (x_next, A, B)``: ``step`` with its Jacobians
        (:func:`interval_functions`).
    """

    def __init__(self, step: ca.Function, h: float, rk4_steps: int, horizon: int,
                 stage_residual: ca.Function, terminal: ca.Function | None,
                 limits: tuple[float, float], guess_law: ca.Function,
                 soft: SoftBounds | None = None, name: str = "nmpc",
                 bounds: ca.Function | None = None,
                 step_sens: ca.Function | None = None) -> None:
        if horizon < 1 or rk4_steps < 1:
            raise ValueError(f"horizon and rk4_steps must be >= 1, got {horizon}, {rk4_steps}")
        lo, hi = float(limits[0]), float(limits[1])
        if not lo < hi:
            raise ValueError(f"current limits must satisfy min < max, got {limits}")
        if bounds is None:
            nu_b = ca.SX.sym("nu")
            bounds = ca.Function(f"{name}_bounds", [nu_b], [ca.SX(lo), ca.SX(hi)],
                                 ["nu"], ["lb", "ub"])
        self.control_bounds = bounds
        self.step_sens = step_sens
        self.name, self.N, self.h, self.rk4_steps = name, int(horizon), float(h), int(rk4_steps)
        self.dnu = self.h * self.rk4_steps
        self.nx = step.size1_in(0)
        self.limits = (lo, hi)
        self.soft = soft
        self.ns = 0 if soft is None else 1
        self.nv = 1 + self.ns
        self.nz = self.nx + self.nv
        self.nw = self.N * self.nz + self.nx
        self.ng = 0 if soft is None else 2 * soft.function.size1_out(0)
        self.step, self.stage_residual, self.terminal = step, stage_residual, terminal
        self.guess_law = guess_law
        self._build()

    # ---------------------------------------------------------------- layout
    @property
    def u_index(self) -> np.ndarray:
        """Positions of u_0 … u_{N−1} in w."""
        return self.nx + self.nz * np.arange(self.N)

    def split(self, w) -> tuple[np.ndarray, np.ndarray]:
        """States (N+1, nx) and controls (N,) of a numeric w.

        Parameters
        ----------
        w : array_like, shape (nw,)
            NLP variables.

        Returns
        -------
        X : numpy.ndarray, shape (N + 1, nx)
            The states at the shooting nodes.
        U : numpy.ndarray, shape (N,)
            The decision of each interval.
        """
        w = np.asarray(w, dtype=float).ravel()
        X = np.vstack([w[k * self.nz:k * self.nz + self.nx] for k in range(self.N + 1)])
        return X, w[self.u_index]

    def _stage_vars(self, w):
        """X (nx × N+1), V (nv × N) of a symbolic w."""
        body = ca.reshape(w[:self.N * self.nz], self.nz, self.N)
        X = ca.horzcat(body[:self.nx, :], w[self.N * self.nz:])
        return X, body[self.nx:, :]

    def _pack(self, X, V):
        """w from X (nx × N+1) and V (nv × N)."""
        body = ca.vertcat(X[:, :self.N], V)
        return ca.vertcat(ca.vec(body), X[:, self.N])

    # ---------------------------------------------------------------- building
    def _build(self) -> None:
        nx, name = self.nx, self.name
        nu = ca.SX.sym("nu")
        self.interval_sens, self.interval = interval_functions(self.step, self.h,
                                                               self.rk4_steps, name,
                                                               self.step_sens)

        # stage QP blocks (SX): Gauss-Newton Hessian and gradient of one interval's cost
        z = ca.SX.sym("z", self.nz)
        xs, us = z[:nx], z[nx]
        r = self.stage_residual(xs, nu, us)
        Jr = ca.jacobian(r, z)
        Hk = ca.mtimes(Jr.T, Jr)
        gk = ca.mtimes(Jr.T, r)
        cost = 0.5 * ca.sumsqr(r)
        if self.soft is not None:
            rho = float(self.soft.penalty)
            s = z[nx + 1]
            e = ca.DM.zeros(self.nz, 1)
            e[nx + 1] = 1.0
            Hk = Hk + rho * ca.mtimes(e, e.T)
            gk = gk + rho * (1 + s) * e
            cost = cost + rho * (s + 0.5 * s ** 2)
        self.stage_qp = ca.Function(f"{name}_stage_qp", [z, nu], [ca.densify(Hk), gk, cost],
                                    ["z", "nu"], ["H", "g", "cost"])
        xN = ca.SX.sym("xN", nx)
        if self.terminal is not None:
            rN = self.terminal(xN, nu)
            JN = ca.jacobian(rN, xN)
            HN, gN, cN = ca.mtimes(JN.T, JN), ca.mtimes(JN.T, rN), 0.5 * ca.sumsqr(rN)
        else:
            HN, gN, cN = ca.SX.zeros(nx, nx), ca.SX.zeros(nx, 1), ca.SX(0)
        self.terminal_qp = ca.Function(f"{name}_terminal_qp", [xN, nu],
                                       [ca.densify(HN), gN, cN], ["x", "nu"], ["H", "g", "cost"])
        if self.soft is not None:
            c = self.soft.function(xs)
            s = z[nx + 1]
            rows = ca.vertcat(c - s, -c - s)
            self.soft_rows = ca.Function(f"{name}_soft_rows", [z], [rows, ca.jacobian(rows, z)],
                                         ["z"], ["c", "J"])
        self._build_qp_data()
        self._build_shift_and_guess()
        self._build_nlp()
        self._qp_solvers: dict[str, ca.Function] = {}
        self._rti: dict[str, ca.Function] = {}

    def _nus(self, nu0):
        return nu0 + self.dnu * ca.DM(np.arange(self.N)).T

    def _build_qp_data(self) -> None:
        """``qp_data(w, x0, nu0) -> (H, g, A, lba, uba, lbx, ubx)`` of the QP in Δw."""
        nx, nv, nz, N, ng = self.nx, self.nv, self.nz, self.N, self.ng
        w, x0, nu0 = ca.MX.sym("w", self.nw), ca.MX.sym("x0", nx), ca.MX.sym("nu0")
        X, V = self._stage_vars(w)
        nus = self._nus(nu0)
        Z = ca.vertcat(X[:, :N], V)
        Xn, A, B = self.interval_sens.map(N)(X[:, :N], nus, V[0, :])
        Hs, gs, _ = self.stage_qp.map(N)(Z, nus)
        HN, gN, _ = self.terminal_qp(X[:, N], nu0 + N * self.dnu)
        H = ca.diagcat(*ca.horzsplit(Hs, nz), HN)
        g = ca.vertcat(ca.vec(gs), gN)
        gaps = Xn - X[:, 1:]
        minus_i = -ca.DM.eye(nx)
        zeros_s = ca.MX(nx, nv - 1)
        rows, lba, uba = [], [], []
        if ng:
            C, JC = self.soft_rows.map(N)(Z)
            bound = np.concatenate([self.soft.bound, self.soft.bound])
        for k in range(N):
            Ak, Bk = A[:, k * nx:(k + 1) * nx], B[:, k]
            left, right = k * nz, self.nw - (k + 1) * nz - nx
            blocks = [ca.MX(nx, left)] if left else []
            blocks += [Ak, Bk] + ([zeros_s] if nv > 1 else []) + [ca.MX(minus_i)]
            if right:
                blocks.append(ca.MX(nx, right))
            rows.append(ca.horzcat(*blocks))
            lba.append(-gaps[:, k])
            uba.append(-gaps[:, k])
            if ng:
                blocks = ([ca.MX(ng, left)] if left else []) + [JC[:, k * nz:(k + 1) * nz]]
                if self.nw - (k + 1) * nz:
                    blocks.append(ca.MX(ng, self.nw - (k + 1) * nz))
                rows.append(ca.horzcat(*blocks))
                lba.append(-np.inf * ca.DM.ones(ng))
                uba.append(ca.DM(bound) - C[:, k])
        Acon = ca.vertcat(*rows)
        lo, hi = self.control_bounds.map(N)(nus)
        lbv = ca.vertcat(lo - V[0, :], *([-V[1, :]] if nv > 1 else []))
        ubv = ca.vertcat(hi - V[0, :], *([np.inf * ca.DM.ones(1, N)] if nv > 1 else []))
        inf_x = np.inf * ca.DM.ones(nx, N - 1)
        lbX = ca.horzcat(x0 - X[:, 0], -inf_x) if N > 1 else x0 - X[:, 0]
        ubX = ca.horzcat(x0 - X[:, 0], inf_x) if N > 1 else x0 - X[:, 0]
        lbx = ca.vertcat(ca.vec(ca.vertcat(lbX, lbv)), -np.inf * ca.DM.ones(nx))
        ubx = ca.vertcat(ca.vec(ca.vertcat(ubX, ubv)), np.inf * ca.DM.ones(nx))
        self.qp_data = ca.Function(
            f"{self.name}_qp_data", [w, x0, nu0],
            [H, g, Acon, ca.vertcat(*lba), ca.vertcat(*uba), lbx, ubx],
            ["w", "x0", "nu0"], ["H", "g", "A", "lba", "uba", "lbx", "ubx"])

    def _build_shift_and_guess(self) -> None:
        nx, N = self.nx, self.N
        w, nu0, x0 = ca.MX.sym("w", self.nw), ca.MX.sym("nu0"), ca.MX.sym("x0", nx)
        X, V = self._stage_vars(w)
        # the previous solution started one interval before nu0: its interval k+1 is the
        # new interval k; the last control is repeated and the last state propagated
        x_end = self.interval(X[:, N], nu0 + (N - 1) * self.dnu, V[0, N - 1])
        Xs = ca.horzcat(X[:, 1:], x_end)
        Vs = ca.horzcat(V[:, 1:], V[:, N - 1]) if N > 1 else V
        if self.ns:
            Vs[1, :] = 0.0
        self.shift = ca.Function(f"{self.name}_shift", [w, nu0], [self._pack(Xs, Vs)],
                                 ["w", "nu0"], ["w_shifted"])
        # cold start: the model's prediction from x0 under the guess law, slacks zero
        xs, vs, xk = [x0], [], x0
        for k in range(N):
            nuk = nu0 + k * self.dnu
            lb, ub = self.control_bounds(nuk)
            uk = ca.fmin(ca.fmax(self.guess_law(nuk), lb), ub)
            vs.append(ca.vertcat(uk, ca.MX.zeros(self.ns, 1)))
            xk = self.interval(xk, nuk, uk)
            xs.append(xk)
        self.guess = ca.Function(f"{self.name}_guess", [x0, nu0],
                                 [self._pack(ca.horzcat(*xs), ca.horzcat(*vs))],
                                 ["x0", "nu0"], ["w"])

    def _build_nlp(self) -> None:
        """The NLP of the same transcription, for IPOPT."""
        nx, N = self.nx, self.N
        w, p = ca.MX.sym("w", self.nw), ca.MX.sym("p", nx + 1)
        nu0 = p[nx]
        X, V = self._stage_vars(w)
        nus = self._nus(nu0)
        Xn = self.interval.map(N)(X[:, :N], nus, V[0, :])
        _, _, costs = self.stage_qp.map(N)(ca.vertcat(X[:, :N], V), nus)
        _, _, cN = self.terminal_qp(X[:, N], nu0 + N * self.dnu)
        gaps = Xn - X[:, 1:]
        if self.ng:
            C, _ = self.soft_rows.map(N)(ca.vertcat(X[:, :N], V))
            g = ca.vec(ca.vertcat(gaps, C))
            bound = np.concatenate([self.soft.bound, self.soft.bound])
            ubg = np.concatenate([np.zeros((N, nx)), np.tile(bound, (N, 1))], axis=1).ravel()
            lbg = np.concatenate([np.zeros((N, nx)), np.full((N, self.ng), -np.inf)],
                                 axis=1).ravel()
        else:
            g = ca.vec(gaps)
            lbg = ubg = np.zeros(N * nx)
        self._nlp = {"x": w, "p": p, "f": ca.sum2(costs) + cN, "g": g}
        self._lbg, self._ubg = lbg, ubg
        self._ipopt = None

    def bounds(self, x0, nu0: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Bounds on w for the NLP: x_0 fixed at ``x0``, the control bounds, s ≥ 0.

        Parameters
        ----------
        x0 : array_like
            The measured or estimated state.
        nu0 : float
            True anomaly of the first interval, rad.

        Returns
        -------
        lb, ub : numpy.ndarray, shape (nw,)
            Lower and upper bounds on w (infinite where there is none).
        """
        lb, ub = np.full(self.nw, -np.inf), np.full(self.nw, np.inf)
        lb[:self.nx] = ub[:self.nx] = np.asarray(x0, dtype=float).ravel()
        lo, hi = self.control_bounds.map(self.N)(nu0 + self.dnu * np.arange(self.N)[None, :])
        lb[self.u_index] = np.asarray(lo).ravel()
        ub[self.u_index] = np.asarray(hi).ravel()
        if self.ns:
            lb[self.u_index + 1] = 0.0
        return lb, ub

    # ---------------------------------------------------------------- solvers
    def qp_solver(self, solver: str = "hpipm") -> ca.Function:
        """The QP solver ``conic`` for the sparsity of :attr:`qp_data`.

        Parameters
        ----------
        solver : {"hpipm", "qrqp"}
            The structured interior-point solver, or CasADi's active-set solver.

        Returns
        -------
        casadi.Function
            The ``conic`` solver (built once per solver name).
        """
        if solver not in QP_SOLVERS:
            raise ValueError(f"unknown QP solver {solver!r}; expected one of {QP_SOLVERS}")
        if solver not in self._qp_solvers:
            spec = {"h": self.qp_data.sparsity_out(0), "a": self.qp_data.sparsity_out(2)}
            opts = (_hpipm_options(self.N, self.nx, self.nv, self.ng) if solver == "hpipm"
                    else _qrqp_options())
            self._qp_solvers[solver] = ca.conic(f"{self.name}_{solver}", solver, spec, opts)
        return self._qp_solvers[solver]

    def rti_function(self) -> ca.Function:
        """The whole real-time iteration with qrqp as one Function (code-generable).

        Returns
        -------
        casadi.Function
            ``(w, x0, nu0) -> (w_next, u0, qp_ok)``: one Gauss-Newton SQP step from ``w``
            (already shifted), the first control (projected onto the limits: the QP's
            round-off stays inside them), and 1 when the QP was solved.
        """
        if "qrqp" not in self._rti:
            w, x0, nu0 = ca.MX.sym("w", self.nw), ca.MX.sym("x0", self.nx), ca.MX.sym("nu0")
            H, g, A, lba, uba, lbx, ubx = self.qp_data(w, x0, nu0)
            qp = self.qp_solver("qrqp")
            sol = qp(h=H, g=g, a=A, lba=lba, uba=uba, lbx=lbx, ubx=ubx)
            w_next = w + sol["x"]
            lb, ub = self.control_bounds(nu0)
            u0 = ca.fmin(ca.fmax(w_next[self.nx], lb), ub)
            ok = ca.MX(1.0)  # qrqp with error_on_fail off: the step is taken either way
            self._rti["qrqp"] = ca.Function(f"{self.name}_rti", [w, x0, nu0], [w_next, u0, ok],
                                            ["w", "x0", "nu0"], ["w_next", "u0", "qp_ok"])
        return self._rti["qrqp"]

    def ipopt(self) -> ca.Function:
        """IPOPT on the NLP (exact Hessian, tight tolerance): the reference solver.

        Returns
        -------
        casadi.Function
            The ``nlpsol`` (built on first use).
        """
        if self._ipopt is None:
            self._ipopt = ca.nlpsol(f"{self.name}_ipopt", "ipopt", self._nlp, {
                "print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes",
                "ipopt.tol": 1e-12, "ipopt.acceptable_tol": 1e-10, "ipopt.max_iter": 500})
        return self._ipopt

    def solve_ipopt(self, x0, nu0: float, w_guess) -> tuple[np.ndarray, dict]:
        """The NLP solved to convergence from ``w_guess``.

        Parameters
        ----------
        x0 : array_like
            Initial state.
        nu0 : float
            True anomaly of the first interval, rad.
        w_guess : array_like
            Starting point (e.g. the shifted previous solution).

        Returns
        -------
        w : numpy.ndarray
        stats : dict
            IPOPT's statistics (``return_status``, ``iter_count``, ``success``).
        """
        lb, ub = self.bounds(x0, nu0)
        solver = self.ipopt()
        p = np.concatenate([np.asarray(x0, dtype=float).ravel(), [nu0]])
        sol = solver(x0=np.clip(np.asarray(w_guess, dtype=float).ravel(), lb, ub), p=p,
                     lbx=lb, ubx=ub, lbg=self._lbg, ubg=self._ubg)
        return np.asarray(sol["x"]).ravel(), dict(solver.stats())

    def cost(self, w, nu0: float) -> float:
        """The NLP's objective at ``w`` for a horizon starting at ``nu0``.

        Parameters
        ----------
        w : array_like
            Variables.
        nu0 : float
            True anomaly of the first interval, rad.

        Returns
        -------
        float
            The objective (nondimensional: weighted squared deviations).
        """
        f = ca.Function("cost", [self._nlp["x"], self._nlp["p"]], [self._nlp["f"]])
        return float(f(w, np.concatenate([np.zeros(self.nx), [nu0]])))

    def functions(self, qp_solver: str = "hpipm") -> dict[str, ca.Function]:
        """The per-step Functions a controller calls, by label (to compile together).

        Parameters
        ----------
        qp_solver : {"hpipm", "qrqp"}
            With qrqp the whole step is one Function (``rti``); HPIPM is called on the
            QP data from outside (its CasADi interface is not code-generated).

        Returns
        -------
        dict of str to casadi.Function
            ``shift``, ``guess`` and ``rti`` (qrqp) or ``qp_data`` (HPIPM).
        """
        out = {"shift": self.shift, "guess": self.guess}
        if qp_solver == "qrqp":
            out["rti"] = self.rti_function()
        else:
            out["qp_data"] = self.qp_data
        return out


class _Buffers:
    """A Function evaluated on bound NumPy arrays of its nonzeros (no conversions)."""

    def __init__(self, function: ca.Function, inputs=None) -> None:
        self.function = function
        self._buf, self._eval = function.buffer()
        self.inputs = inputs if inputs is not None else [
            np.zeros(function.nnz_in(i)) for i in range(function.n_in())]
        self.outputs = [np.zeros(function.nnz_out(i)) for i in range(function.n_out())]
        for i, a in enumerate(self.inputs):
            self._buf.set_arg(i, memoryview(a))
        for i, a in enumerate(self.outputs):
            self._buf.set_res(i, memoryview(a))

    def __call__(self) -> None:
        self._eval()


@dataclass
class NmpcController:
    """The NMPC as a feedback law with its warm start (see the module notes).

    Parameters
    ----------
    core : ShootingNmpc
        The transcription.
    solver : {"rti", "ipopt"}
        One SQP step per call, or IPOPT to convergence.
    qp_solver : {"qrqp", "hpipm"}
        The RTI's QP solver.
    riccati : PeriodicRiccati, optional
        The periodic LQR the terminal cost came from (kept for reports).

    interval_steps : int
        Filter steps per control interval (the loop decides every this many steps).
    offset : bool
        The decision variable is the current's offset from the reference law, held over
        the interval while the law varies (see :func:`tether_nmpc`).

    Attributes
    ----------
    cpu_seconds : list of float
        Thread CPU time of every call, s.
    qp_failures : int
        Calls whose QP (or NLP) did not report success; their step is still taken.
    restarts : int
        Calls whose solution was not finite (the model's roll-out overflowed along the
        step): their decision is the reference law's, and the next call starts from the
        prediction under it.
    """

    core: ShootingNmpc
    solver: str = "rti"
    qp_solver: str = "qrqp"
    riccati: PeriodicRiccati | None = None
    interval_steps: int = 1
    offset: bool = False
    cpu_seconds: list = field(default_factory=list)
    qp_failures: int = 0

    def __post_init__(self) -> None:
        if self.solver not in ("rti", "ipopt"):
            raise ValueError(f"unknown NMPC solver {self.solver!r}; expected 'rti' or 'ipopt'")
        if self.qp_solver not in QP_SOLVERS:
            raise ValueError(f"unknown QP solver {self.qp_solver!r}")
        self.bind()
        self.reset()

    def functions(self) -> dict[str, ca.Function]:
        """The Functions to compile with a run (see :meth:`ShootingNmpc.functions`).

        Returns
        -------
        dict of str to casadi.Function
            The per-step Functions by label.
        """
        return self.core.functions(self.qp_solver)

    def bind(self, kernels: dict | None = None) -> None:
        """Evaluate the step with these Functions (e.g. compiled); default: the VM ones.

        Parameters
        ----------
        kernels : dict of str to casadi.Function, optional
            Same labels as :meth:`functions`.
        """
        fns = dict(self.functions())
        fns.update(kernels or {})
        self._shift = _Buffers(fns["shift"])
        self._guess = _Buffers(fns["guess"])
        if self.qp_solver == "qrqp":
            self._rti = _Buffers(fns["rti"])
        else:
            self._data = _Buffers(fns["qp_data"])
            self._qp = self.core.qp_solver("hpipm")
            # the QP data's outputs have the solver's input sparsity; the solver is called
            # with matrices (its evaluation on bound buffers returns the first call's
            # solution again in CasADi 3.8)
            self._qp_sparsity = [self._qp.sparsity_in(i) for i in range(7)]
            self._qp_rest = [ca.DM()] * (self._qp.n_in() - 7)

    def reset(self) -> None:
        """Forget the warm start and the statistics (a new run)."""
        self.w: np.ndarray | None = None
        self.nu_last = math.nan
        self.cpu_seconds = []
        self.qp_failures = 0
        self.restarts = 0
        self.calls = 0

    def _sqp_step(self, w: np.ndarray, x, nu: float) -> np.ndarray:
        """One Gauss-Newton SQP step from w."""
        if self.qp_solver == "qrqp":
            r = self._rti
            r.inputs[0][:], r.inputs[1][:], r.inputs[2][0] = w, x, nu
            r()
            return r.outputs[0].copy()
        d = self._data
        d.inputs[0][:], d.inputs[1][:], d.inputs[2][0] = w, x, nu
        d()
        args = [ca.DM(sp, a) for sp, a in zip(self._qp_sparsity, d.outputs, strict=True)]
        dw = np.asarray(self._qp.call(args + self._qp_rest)[0]).ravel()
        if not (self._qp.stats()["success"] and np.all(np.isfinite(dw))):
            self.qp_failures += 1
            if not np.all(np.isfinite(dw)):
                return w
        return w + dw

    def _follows(self, nu: float) -> bool:
        """Whether a call at ``nu`` is the next interval after the last one (so the last
        solution, shifted by one interval, is a warm start)."""
        return self.w is not None and \
            abs(nu - self.nu_last - self.core.dnu) <= _SHIFT_SLACK * max(1.0, abs(nu))

    def warm_start(self, x, nu: float) -> np.ndarray:
        """The starting point for a call at ``nu``: the previous solution shifted, or a
        cold start (the prediction under the reference law) when there is none.

        Parameters
        ----------
        x : array_like
            Current state (estimate).
        nu : float
            True anomaly, rad.

        Returns
        -------
        numpy.ndarray, shape (nw,)
            The NLP variables w to start from.
        """
        x = np.asarray(x, dtype=float).ravel()
        if self._follows(nu):
            s = self._shift
            s.inputs[0][:], s.inputs[1][0] = self.w, nu
            s()
            return s.outputs[0].copy()
        return self._prediction(x, nu)

    def _prediction(self, x: np.ndarray, nu: float) -> np.ndarray:
        """The cold start: the model's prediction from ``x`` at ``nu`` under the guess law."""
        g = self._guess
        g.inputs[0][:], g.inputs[1][0] = x, nu
        g()
        return g.outputs[0].copy()

    def solve(self, x, nu: float) -> np.ndarray:
        """The solution w for state ``x`` at ``nu`` (warm start, then the solver).

        Parameters
        ----------
        x : array_like
            Current state (estimate).
        nu : float
            True anomaly, rad.

        Returns
        -------
        numpy.ndarray, shape (nw,)
            The NLP variables w after the step (RTI) or at convergence (IPOPT); kept for the
            next call's warm start.
        """
        x = np.asarray(x, dtype=float).ravel()
        cold = not self._follows(nu)
        w = self.warm_start(x, nu)
        if self.solver == "ipopt":
            w, stats = self.core.solve_ipopt(x, nu, w)
            if not stats.get("success", False):
                self.qp_failures += 1
        else:
            for _ in range(COLD_ITERATIONS if cold else 1):
                w_new = self._sqp_step(w, x, nu)
                done = float(np.max(np.abs(w_new - w))) <= COLD_TOLERANCE
                w = w_new
                if done:
                    break
        if not np.all(np.isfinite(w)):
            # nothing to warm-start from: the prediction under the reference law
            self.restarts += 1
            w = self._prediction(x, nu)
        self.w, self.nu_last = w, float(nu)
        return w

    def __call__(self, x, nu: float) -> float:
        """The decision for the interval starting at ``nu``: the control (within the
        limits), or with ``offset`` the correction to the reference law
        (:meth:`applied` gives the current).

        Parameters
        ----------
        x : array_like
            Current state (estimate).
        nu : float
            True anomaly, rad.
        """
        t0 = time.thread_time()
        w = self.solve(x, nu)
        u = float(w[self.core.nx])
        if not self.offset:
            lo, hi = self.core.limits
            # the QP's round-off may leave u_0 a few ulps outside the bounds
            u = float(min(max(u, lo), hi))
        self.cpu_seconds.append(time.thread_time() - t0)
        self.calls += 1
        return u

    def applied(self, u_ref, decision: float) -> np.ndarray:
        """The current applied at steps whose reference law is ``u_ref``: the decision, or
        with ``offset`` the reference plus the decision, within the limits (a QP's
        round-off may leave it a few ulps outside).

        Parameters
        ----------
        u_ref : array_like
            The reference law at the steps.
        decision : float
            What :meth:`__call__` returned for their interval.

        Returns
        -------
        numpy.ndarray
            The current at each step, in the unit of the reference law, shaped like ``u_ref``.
        """
        u_ref = np.asarray(u_ref, dtype=float)
        if not self.offset:
            return np.full(u_ref.shape, decision)
        lo, hi = self.core.limits
        return np.minimum(np.maximum(u_ref + decision, lo), hi)


# ------------------------------------------------------------------- tether NMPC
def _tracking_coordinates(model):
    """``(x) -> (angles, rates, shape_angles, shape_rates)`` of the tether's state.

    Libration: the tip line's [θ, φ] and [θ', φ'] (the dumbbell's state itself). Shape
    (flexible): each segment's angles and rates minus the tip line's, i.e. the chain's
    bend apart from its rigid motion.
    """
    x = ca.SX.sym("x", model.nx)
    n = model.n
    if model.kind == "dumbbell":
        return ca.Function("coordinates", [x], [x[0:2], x[2:4], ca.SX(0, 1), ca.SX(0, 1)])
    lib = model.libration(x)
    th, ph, dth, dph = x[0:n], x[n:2 * n], x[2 * n:3 * n], x[3 * n:4 * n]
    shape = ca.vertcat(th - lib[0], ph - lib[1])
    shape_rate = ca.vertcat(dth - lib[2], dph - lib[3])
    return ca.Function("coordinates", [x], [lib[0:2], lib[2:4], shape, shape_rate])


def _tip_angles(model):
    x = ca.SX.sym("x", model.nx)
    angles = x[0:2] if model.kind == "dumbbell" else model.libration(x)[0:2]
    return ca.Function("tip_angles", [x], [angles])


def tether_nmpc(model, law, reference_states, h: float, interval_steps: int, rk4_steps: int,
                horizon: int, weights: dict, limits: tuple[float, float],
                theta_max_rad: float | None = None, phi_max_rad: float | None = None,
                bound_penalty: float = 1e3, terminal: str = "riccati",
                solver: str = "rti", qp_solver: str = "qrqp", name: str | None = None):
    """The tracking NMPC of a tether around a reference periodic orbit.

    Parameters
    ----------
    model : TetherModel
        The model the controller predicts with (the filter's, or the truth's for exact
        feedback).
    law : CurrentLaw
        The reference current law u_ref(ν) (ε̄ or A).
    reference_states : array_like
        The reference orbit at ν_j = 2π j / M, shape (M, nx) (M ≥ 64).
    h : float
        The filter's step in true anomaly, rad.
    interval_steps : int
        Filter steps per control interval (Δν = interval_steps · h).
    rk4_steps : int
        RK4 steps per control interval (each of Δν / rk4_steps).
    horizon : int
        Control intervals N.
    weights : dict
        ``angle``, ``rate`` (tip line, per rad² and per (rad per unit ν)²),
        ``shape_angle``, ``shape_rate`` (flexible), ``current`` (per (Δu / mean u_ref)²).
        All ≥ 0.
    limits : tuple of float
        (u_min, u_max): the tether's current limits, hard bounds.
    theta_max_rad, phi_max_rad : float, optional
        Soft bounds on |θ| and |φ| of the tip line.
    bound_penalty : float
        ρ of the soft bounds' exact penalty (per rad of violation, per interval).
    terminal : {"riccati", "none"}
        The periodic LQR's cost-to-go as terminal cost, or none.
    solver : {"rti", "ipopt"}
        See :class:`NmpcController`.
    qp_solver : {"qrqp", "hpipm"}
        The RTI's QP solver.
    name : str, optional
        Function-name prefix; default ``"nmpc_<kind><n>"``.

    Returns
    -------
    NmpcController
        Bound to the VM Functions (the loop binds compiled ones), its decision the offset
        from the law (``offset``); ``riccati`` is set with the terminal cost.
    """
    from tetherocp.models import rk4_sensitivity, rk4_step

    name = name or f"nmpc_{model.kind}{model.n}"
    samples = np.asarray(reference_states, dtype=float)
    M = samples.shape[0]
    ref = VectorSeries.fit(samples)
    nu_s, u_s, x_s = ca.SX.sym("nu"), ca.SX.sym("u"), ca.SX.sym("x", model.nx)
    u_mean = abs(float(np.mean(law.values(2 * np.pi * np.arange(M) / M)))) or 1.0
    coords = _tracking_coordinates(model)
    x_ref = ref.expression(nu_s)
    got, want = coords(x_s), coords(x_ref)
    groups = ("angle", "rate", "shape_angle", "shape_rate")
    parts = [math.sqrt(weights.get(g, 0.0)) * (a - b) for g, a, b in zip(groups, got, want,
                                                                        strict=True)]
    # the decision is the offset δu from the law: u = u_ref(ν) + δu
    parts.append(math.sqrt(weights.get("current", 0.0)) * u_s / u_mean)
    residual = ca.Function(f"{name}_residual", [x_s, nu_s, u_s], [ca.vertcat(*parts)],
                           ["x", "nu", "u"], ["r"])
    guess_law = ca.Function(f"{name}_no_offset", [nu_s], [ca.SX(0)])
    h_s = ca.SX.sym("h")
    if rk4_steps == interval_steps:
        # the filter's step: the law held over it at its start, as the loop applies it
        rk4, sens = rk4_step(model.rhs, substeps=1), rk4_sensitivity(model.rhs)
        step = ca.Function("rk4_offset", [x_s, nu_s, u_s, h_s],
                           [rk4(x_s, nu_s, law.expression(nu_s) + u_s, h_s)],
                           ["x", "nu", "u", "h"], ["x_next"])
        xm, num, um, hm = ca.MX.sym("x", model.nx), ca.MX.sym("nu"), ca.MX.sym("u"), \
            ca.MX.sym("h")
        step_sens = ca.Function("rk4_offset_sens", [xm, num, um, hm],
                                sens(xm, num, law.expression(num) + um, hm))
    else:
        # longer steps: RK4 on x' = f(x, ν, u_ref(ν) + δu), its stages seeing the law at
        # their own ν, which follows the loop's law held step by step to first order in
        # the filter's step
        rhs = ca.Function("rhs_offset", [x_s, nu_s, u_s],
                          [model.rhs(x_s, nu_s, law.expression(nu_s) + u_s)])
        step = rk4_step(rhs, substeps=1, name="rk4_offset")
        step_sens = rk4_sensitivity(rhs, name="rk4_offset_sens")
    h_rk4 = h * interval_steps / rk4_steps
    # u_ref(ν_k) + δu within the limits at every filter step k of the interval
    lo, hi = limits
    steps_ref = [law.expression(nu_s + j * h) for j in range(int(interval_steps))]
    lb = lo - ca.mmin(ca.vertcat(*steps_ref))
    # (a law whose swing within one interval exceeded the limits' range would leave no
    # offset: the loop's clip then keeps the current within them)
    ub = ca.fmax(hi - ca.mmax(ca.vertcat(*steps_ref)), lb)
    control_bounds = ca.Function(f"{name}_bounds", [nu_s], [lb, ub], ["nu"], ["lb", "ub"])
    soft = None
    bounds = [(i, b) for i, b in enumerate((theta_max_rad, phi_max_rad)) if b is not None]
    if bounds:
        tip = _tip_angles(model)
        c = ca.vertcat(*[tip(x_s)[i] for i, _ in bounds])
        soft = SoftBounds(ca.Function("tip_bounds", [x_s], [c]),
                          np.array([b for _, b in bounds]), float(bound_penalty))
    riccati, term = None, None
    if terminal == "riccati":
        sens, _ = interval_functions(step, h_rk4, rk4_steps, f"{name}_lin", step_sens)
        riccati = _riccati_of(sens, residual, ref, guess_law, h_rk4 * rk4_steps)
        # a shift of 1e-12 of P's scale keeps the factor defined where a weight of 0 leaves
        # P semidefinite
        scale = 1e-12 * max(float(np.max(np.abs(riccati.P))), 1e-300)
        L = np.array([np.linalg.cholesky(P + scale * np.eye(model.nx)) for P in riccati.P])
        rows, cols = np.tril_indices(model.nx)
        factor = VectorSeries.fit(L[:, rows, cols], rtol=FACTOR_RTOL)
        Lx = ca.SX(model.nx, model.nx)
        for value, i, j in zip(ca.vertsplit(factor.expression(nu_s)), rows, cols, strict=True):
            Lx[int(i), int(j)] = value
        term = ca.Function(f"{name}_terminal", [x_s, nu_s], [ca.mtimes(Lx.T, x_s - x_ref)],
                           ["x", "nu"], ["r"])
    elif terminal != "none":
        raise ValueError(f"unknown terminal cost {terminal!r}; expected 'riccati' or 'none'")
    core = ShootingNmpc(step, h_rk4, rk4_steps, horizon, residual, term, limits, guess_law,
                        soft, name=name, bounds=control_bounds, step_sens=step_sens)
    return NmpcController(core, solver, qp_solver, riccati, int(interval_steps), offset=True)


def _riccati_of(interval_sens: ca.Function, residual: ca.Function, ref: VectorSeries,
                law: ca.Function, dnu: float) -> PeriodicRiccati:
    """The periodic LQR of the stage cost on the interval maps about the reference.

    The phases are ν_j = 2π j / M with M = round(2π / Δν); each A_j, B_j is the interval
    map of the true Δν from ν_j (so the recursion's grid is off the orbit's by
    |2π/M − Δν| per interval, at most Δν²/4π: P(ν) is the same smooth function of the
    phase to that order).
    """
    M = max(8, int(round(2 * np.pi / dnu)))
    nus = 2 * np.pi * np.arange(M) / M
    xr = ref(nus)
    ur = np.array([float(law(v)) for v in nus])
    sens = interval_sens.map(M)
    _, A, B = sens(xr.T, nus[None, :], ur[None, :])
    nx = interval_sens.size1_in(0)
    A = np.asarray(A).reshape(nx, M, nx).transpose(1, 0, 2)
    B = np.asarray(B).T.reshape(M, nx, 1)
    x, nu, u = ca.SX.sym("x", nx), ca.SX.sym("nu"), ca.SX.sym("u")
    r = residual(x, nu, u)
    jac = ca.Function("residual_jacobians", [x, nu, u], [ca.jacobian(r, x), ca.jacobian(r, u)]).map(M)
    Jx, Ju = jac(xr.T, nus[None, :], ur[None, :])
    nr = r.numel()
    Jx = np.asarray(Jx).reshape(nr, M, nx).transpose(1, 0, 2)
    Ju = np.asarray(Ju).reshape(nr, M, 1)
    Ju = np.asarray(Ju).transpose(1, 0, 2)
    Q = np.einsum("mri,mrj->mij", Jx, Jx)
    R = np.einsum("mri,mrj->mij", Ju, Ju)
    S = np.einsum("mri,mrj->mij", Ju, Jx)
    return periodic_riccati(A, B, Q, R, S)
