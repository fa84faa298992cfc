"""The truth model: high-accuracy propagation over one control interval at a time.

Two integrators, both with local error control at the requested tolerances:

* ``"dop853"`` (default): the explicit Runge-Kutta pair of Dormand & Prince of order 8
  with the 5th/3rd-order error estimator of Hairer, Norsett & Wanner ("Solving Ordinary
  Differential Equations I", 2nd ed., Sec. II.10; the coefficients are SciPy's, the
  error norm and step-size rule are those of ``scipy.integrate.DOP853``). One step of the
  pair is one ``casadi.Function`` (compiled to C with the other kernels when a compiler is
  available); the step-size loop is plain Python. A one-step method restarts for free at
  every control change (the control is held piecewise constant), whereas CVODES' Adams
  method restarts at order one with tiny steps after every reinitialisation: for the
  flexible n = 8 tether at a 1 s control interval (h ~ 1.1e-3 rad, fastest mode
  |lambda| ~ 125 per rad) DOP853 needs one step of 13 right-hand-side evaluations per
  interval at 1e-12, CVODES several dozen.
* ``"cvodes"``: SUNDIALS CVODES (Adams, variable order and step) through CasADi, the
  integrator the paper's 1e-12 truth runs correspond to; kept as the independent
  reference.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from tetherocp.codegen.kernel import Kernel
from tetherocp.integrators import cvodes_options

__all__ = ["TruthStepper"]

#: Step-size control of the RK pair (as scipy.integrate.DOP853): safety factor, bounds of
#: the change of the step per step, and the order of the error estimator (7, so the
#: exponent is -1/8).
_SAFETY, _MIN_FACTOR, _MAX_FACTOR, _ERR_EXPONENT = 0.9, 0.2, 10.0, -1.0 / 8.0

#: Rejected steps tolerated within one control interval before giving up: with factors of
#: at most 0.2 per rejection this is a step 1e-35 times the interval, i.e. a diverged state.
_MAX_REJECTS = 50

#: Accepted steps allowed within one control interval (a tether at 1e-12 needs one to a
#: few; this many means time scales 1e5 times faster than the interval: a runaway state).
_MAX_STEPS = 100_000


def _dop853_tableau():
    """Butcher tableau and error weights of DOP853 (12 stages plus the FSAL stage)."""
    # The coefficients are long rational-derived decimals; SciPy's table is the one its
    # own DOP853 is validated with, so it is read from that solver's public class
    # attributes rather than re-typed.
    from scipy.integrate import DOP853

    s = DOP853.n_stages
    return (np.asarray(DOP853.A[:s, :s]), np.asarray(DOP853.B), np.asarray(DOP853.C[:s]),
            np.asarray(DOP853.E3), np.asarray(DOP853.E5))


def dop853_step_function(rhs: ca.Function, rtol: float, atol: float,
                         name: str = "truth_dop853") -> ca.Function:
    """One DOP853 step with its error estimate, as an MX graph calling ``rhs``.

    Parameters
    ----------
    rhs : casadi.Function
        ``(x, nu, u) -> xdot``.
    rtol, atol : float
        Tolerances of the error norm.
    name : str
        Function name.

    Returns
    -------
    casadi.Function
        ``(x, p = [nu0, u], dt) -> (x_new, err)``: the state at ``nu0 + dt`` and the
        scaled error norm (the step is acceptable when ``err <= 1``).
    """
    A, B, C, E3, E5 = _dop853_tableau()
    nx, nu_dim = rhs.size1_in(0), rhs.size1_in(2)
    x = ca.MX.sym("x", nx)
    p = ca.MX.sym("p", 1 + nu_dim)
    dt = ca.MX.sym("dt")
    t0, u = p[0], p[1:]
    K = [rhs(x, t0, u)]
    for i in range(1, len(C)):
        dx = sum((float(A[i, j]) * K[j] for j in range(i) if A[i, j] != 0.0), ca.MX.zeros(nx))
        K.append(rhs(x + dt * dx, t0 + float(C[i]) * dt, u))
    x_new = x + dt * sum((float(B[j]) * K[j] for j in range(len(B)) if B[j] != 0.0),
                         ca.MX.zeros(nx))
    K.append(rhs(x_new, t0 + dt, u))
    scale = atol + ca.fmax(ca.fabs(x), ca.fabs(x_new)) * rtol
    err5 = sum((float(E5[j]) * K[j] for j in range(len(E5)) if E5[j] != 0.0), ca.MX.zeros(nx)) / scale
    err3 = sum((float(E3[j]) * K[j] for j in range(len(E3)) if E3[j] != 0.0), ca.MX.zeros(nx)) / scale
    e5, e3 = ca.sumsqr(err5), ca.sumsqr(err3)
    denom = ca.fmax(e5 + 0.01 * e3, 1e-300)
    err = ca.if_else(e5 + e3 > 0, ca.fabs(dt) * e5 / ca.sqrt(denom * nx), 0.0)
    return ca.Function(name, [x, p, dt], [x_new, err], ["x", "p", "dt"], ["x_next", "err"])


class TruthStepper:
    """Integrate ``rhs`` over steps of fixed length h with the control held (zero-order hold).

    Parameters
    ----------
    rhs : casadi.Function
        ``(x, nu, u) -> xdot``.
    h : float
        Step in true anomaly, rad.
    rtol, atol : float
        Integrator tolerances (the paper's truth runs used 1e-12).
    method : {"dop853", "cvodes"}, default "dop853"
        Integrator (see the module notes).
    backend : {"auto", "c", "vm"}, default "auto"
        Where the DOP853 step runs (:class:`tetherocp.codegen.Backend`); resolved, and
        the step compiled if so, at the first :meth:`step`. CVODES always runs in CasADi.

    Attributes
    ----------
    h, nx : float, int
        Step and state dimension.
    steps_taken, steps_rejected : int
        DOP853 steps accepted and rejected so far (0 for CVODES).
    """

    def __init__(self, rhs: ca.Function, h: float, rtol: float = 1e-12, atol: float = 1e-12,
                 method: str = "dop853", backend: str = "auto"):
        if method not in ("dop853", "cvodes"):
            raise ValueError(f"TruthStepper: method must be 'dop853' or 'cvodes', got {method!r}")
        self.h = float(h)
        self.nx = rhs.size1_in(0)
        self.rtol, self.atol = float(rtol), float(atol)
        self.method = method
        self.backend = backend
        self.steps_taken = 0
        self.steps_rejected = 0
        self._rhs = rhs
        self._step = None
        self._dt = self.h  # proposed size of the next DOP853 step
        if method == "cvodes":
            self._step = self._cvodes_kernel()

    # ------------------------------------------------------------------ builders
    def _cvodes_kernel(self) -> Kernel:
        """One CVODES integrator for [0, h] with p = [nu0, u], bound to buffers."""
        rhs, nx = self._rhs, self.nx
        nu_dim = rhs.size1_in(2)
        x = ca.SX.sym("x", nx)
        t = ca.SX.sym("t")
        p = ca.SX.sym("p", 1 + nu_dim)
        ode = rhs(x, p[0] + t, p[1:])
        opts = cvodes_options(self.rtol, self.atol, 10**6)
        integrator = ca.integrator(
            "truth_step", "cvodes", {"x": x, "p": p, "t": t, "ode": ode}, 0.0, self.h, opts
        )
        x0 = ca.MX.sym("x0", nx)
        pp = ca.MX.sym("p", 1 + nu_dim)
        return Kernel(ca.Function("truth_step_xf", [x0, pp], [integrator(x0=x0, p=pp)["xf"]]))

    def step_function(self) -> ca.Function:
        """The DOP853 step ``(x, p = [nu0, u], dt) -> (x_next, err)`` (see module notes).

        Returns
        -------
        casadi.Function
            The SX expansion (fastest in the VM), generating C from the MX graph that
            calls ``rhs`` thirteen times (one copy of the right-hand side in C).
        """
        from tetherocp.codegen.forms import StructuredFunction, expand_exactly

        name = f"truth_dop853_{self._rhs.name()}"
        F = dop853_step_function(self._rhs, self.rtol, self.atol, name)
        return StructuredFunction(expand_exactly(F), F)

    def _dop853_kernel(self) -> Kernel:
        from tetherocp.codegen import Backend, compiled

        f = self.step_function()
        if Backend.resolve(self.backend) == "c":
            f = compiled(f)
        return Kernel(f)

    # ------------------------------------------------------- whole-interval steps
    def whole_step_ready(self) -> bool:
        """Whether the next interval starts with one DOP853 step of the whole interval.

        The step-size loop of :meth:`step` tries ``dt = h`` first when the planned step
        is at least the interval, and it keeps planning at least that while every step
        is accepted (an interval ended by an accepted step plans
        ``max(proposal, planned)``); below the interval, only a rejection lowers the
        plan. So while this holds, a sequence of intervals integrated by single accepted
        steps (:func:`tetherocp.simulation.chunks.truth_steps_function`) is what
        :meth:`step` computes, bit for bit; from the first rejected step on, :meth:`step`
        takes over.

        Returns
        -------
        bool
        """
        return self.method == "dop853" and self._dt >= self.h * (1.0 - 1e-12)

    def count_whole_steps(self, count: int) -> None:
        """Count ``count`` intervals integrated outside :meth:`step` by single accepted
        whole-interval steps (see :meth:`whole_step_ready`).

        Parameters
        ----------
        count : int
            Intervals integrated so.
        """
        self.steps_taken += int(count)

    # --------------------------------------------------------------------- step
    def step(self, x, nu0: float, u) -> np.ndarray:
        """State at ν0 + h from ``x`` at ν0 under the constant control ``u``.

        Parameters
        ----------
        x : array_like, shape (nx,)
            The truth state at ``nu0``.
        nu0 : float
            True anomaly at the start of the interval, rad.
        u : float or array_like
            The control held over the interval (ε̄ or A).

        Returns
        -------
        numpy.ndarray, shape (nx,)
            The state at ``nu0 + h``.

        Raises
        ------
        RuntimeError
            When the step size collapses (the state diverges or becomes non-finite).
        """
        p = np.concatenate([[float(nu0)], np.atleast_1d(np.asarray(u, dtype=float))])
        if self.method == "cvodes":
            return self._step(x, p)
        if self._step is None:
            self._step = self._dop853_kernel()
        x = np.asarray(x, dtype=float).reshape(-1)
        h, t = self.h, 0.0
        planned = self._dt
        rejects = accepted = 0
        while True:
            # the last step of the interval is shortened to end exactly at nu0 + h
            last = planned >= (h - t) * (1.0 - 1e-12)
            dt = h - t if last else planned
            p[0] = nu0 + t
            x_new, err = self._step(x, p, dt)
            err = float(err.item())
            finite = math.isfinite(err) and bool(np.all(np.isfinite(x_new)))
            if not finite or err > 1.0:
                self.steps_rejected += 1
                rejects += 1
                factor = max(_MIN_FACTOR, _SAFETY * err**_ERR_EXPONENT) if finite else _MIN_FACTOR
                planned = dt * factor
                if rejects > _MAX_REJECTS:
                    raise RuntimeError(
                        f"TruthStepper: DOP853 step size collapsed to {planned:.3g} rad at "
                        f"nu = {nu0 + t:.6g} (error norm {err:.3g}); the state diverges")
                continue
            self.steps_taken += 1
            accepted += 1
            if accepted > _MAX_STEPS:
                raise RuntimeError(
                    f"TruthStepper: more than {_MAX_STEPS} DOP853 steps in one interval at "
                    f"nu = {nu0 + t:.6g}; the state diverges")
            factor = _MAX_FACTOR if err == 0.0 else min(_MAX_FACTOR, _SAFETY * err**_ERR_EXPONENT)
            # after a rejection in this interval the step is not enlarged again at once
            proposal = dt * (min(factor, 1.0) if rejects else factor)
            x = x_new
            if last:
                # a step shortened to end the interval says nothing against the size
                # planned before it
                self._dt = proposal if rejects else max(proposal, planned)
                return x
            t += dt
            planned = proposal
