"""The truth model: high-accuracy propagation over one control interval at a time."""

from __future__ import annotations

import casadi as ca
import numpy as np

from tetherocp.kernel import Kernel


class TruthStepper:
    """Integrate ``rhs`` over steps of fixed length h with the control held (zero-order hold).

    One CVODES integrator (Adams, variable order and step) is built for the interval
    [0, h] with parameters p = [ν0, u], so every step reuses it.

    Parameters
    ----------
    rhs : casadi.Function
        ``(x, nu, u) -> xdot``.
    h : float
        Step in true anomaly, rad.
    rtol, atol : float
        Integrator tolerances (the paper's truth runs used 1e-12).
    """

    def __init__(self, rhs: ca.Function, h: float, rtol: float = 1e-12, atol: float = 1e-12):
        nx = rhs.size1_in(0)
        nu_dim = rhs.size1_in(2)
        x = ca.SX.sym("x", nx)
        t = ca.SX.sym("t")
        p = ca.SX.sym("p", 1 + nu_dim)
        ode = rhs(x, p[0] + t, p[1:])
        opts = {
            "abstol": atol,
            "reltol": rtol,
            "max_num_steps": 10**6,
            "linear_multistep_method": "adams",
            "nonlinear_solver_iteration": "functional",
        }
        self.h = float(h)
        self.nx = nx
        integrator = ca.integrator(
            "truth_step", "cvodes", {"x": x, "p": p, "t": t, "ode": ode}, 0.0, self.h, opts
        )
        # (x0, p) -> xf only, bound to buffers for cheap repeated calls.
        x0 = ca.MX.sym("x0", nx)
        pp = ca.MX.sym("p", 1 + nu_dim)
        self._step = Kernel(ca.Function("truth_step_xf", [x0, pp],
                                        [integrator(x0=x0, p=pp)["xf"]]))

    def step(self, x, nu0: float, u) -> np.ndarray:
        """State at ν0 + h from ``x`` at ν0 under the constant control ``u``."""
        return self._step(x, np.concatenate([[nu0], np.atleast_1d(u)]))
