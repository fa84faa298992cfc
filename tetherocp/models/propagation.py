"""Time stepping of a model: a fixed-step RK4 Function and a high-accuracy propagator."""

from __future__ import annotations

from collections.abc import Callable

import casadi as ca
import numpy as np

from tetherocp.integrators import cvodes_options


def rk4_step(rhs: ca.Function, substeps: int = 1, name: str = "rk4") -> ca.Function:
    """Fixed-step fourth-order Runge–Kutta step of ``rhs`` with the control held.

    Parameters
    ----------
    rhs : casadi.Function
        ``(x, nu, u) -> xdot``.
    substeps : int
        Number of RK4 stages of length h/substeps inside one step.
    name : str
        Name of the returned Function.

    Returns
    -------
    casadi.Function
        ``(x, nu, u, h) -> x_next``: the state at ν + h (h in rad of true anomaly).
    """
    nx = rhs.size1_in(0)
    nu_dim = rhs.size1_in(2)
    x = ca.SX.sym("x", nx)
    nu = ca.SX.sym("nu")
    u = ca.SX.sym("u", nu_dim)
    h = ca.SX.sym("h")
    dt = h / substeps
    xk, t = x, nu
    for _ in range(substeps):
        k1 = rhs(xk, t, u)
        k2 = rhs(xk + 0.5 * dt * k1, t + 0.5 * dt, u)
        k3 = rhs(xk + 0.5 * dt * k2, t + 0.5 * dt, u)
        k4 = rhs(xk + dt * k3, t + dt, u)
        xk = xk + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        t = t + dt
    return ca.Function(name, [x, nu, u, h], [xk], ["x", "nu", "u", "h"], ["x_next"])


def _law_expression(control, nu):
    """Control as an expression of ν: a number, a casadi.Function of ν, or a callable."""
    if isinstance(control, ca.Function):
        return control(nu)
    if callable(control):
        return control(nu)
    return ca.DM(np.atleast_1d(np.asarray(control, dtype=float)))


def propagate(
    rhs: ca.Function,
    x0,
    nu_grid,
    control: float | ca.Function | Callable = 0.0,
    rtol: float = 1e-12,
    atol: float = 1e-12,
) -> np.ndarray:
    """Integrate ``rhs`` accurately with CVODES (Adams, variable order and step).

    Parameters
    ----------
    rhs : casadi.Function
        ``(x, nu, u) -> xdot``.
    x0 : array_like
        State at ``nu_grid[0]``.
    nu_grid : array_like
        Increasing true anomalies at which the state is returned, rad.
    control : float, casadi.Function or callable
        The control u: a constant, or a law of ν (e.g. the problem's current law).
    rtol, atol : float
        Integrator tolerances.

    Returns
    -------
    numpy.ndarray
        States at the grid points, shape (len(nu_grid), nx); the first row is ``x0``.
    """
    grid = np.asarray(nu_grid, dtype=float)
    if grid.ndim != 1 or grid.size < 2 or np.any(np.diff(grid) <= 0):
        raise ValueError("nu_grid must be a strictly increasing 1-D array of two or more values")
    nx = rhs.size1_in(0)
    x = ca.SX.sym("x", nx)
    t = ca.SX.sym("t")
    ode = rhs(x, t, _law_expression(control, t))
    opts = cvodes_options(rtol, atol, 10**7)
    integ = ca.integrator("truth", "cvodes", {"x": x, "t": t, "ode": ode}, grid[0], grid[1:], opts)
    out = integ(x0=ca.DM(np.asarray(x0, dtype=float)))
    xf = np.array(out["xf"]).T
    return np.vstack([np.asarray(x0, dtype=float)[None, :], xf])
