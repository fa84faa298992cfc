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


def rk4_sensitivity(rhs: ca.Function, name: str = "rk4_sens") -> ca.Function:
    """One step of :func:`rk4_step` with its Jacobians, by the chain rule through the stages.

    With k_i = f(x_i) and K_i = ∂k_i/∂x (x_1 = x, x_2 = x + h/2 k_1, …):
    K_1 = F_1, K_2 = F_2 (I + h/2 K_1), K_3 = F_3 (I + h/2 K_2), K_4 = F_4 (I + h K_3), and
    A = I + h/6 (K_1 + 2 K_2 + 2 K_3 + K_4), likewise B from ∂f/∂u, where F_i are the
    right-hand side's Jacobians at the stages. The graph calls one Function of the
    right-hand side and its Jacobians four times, so generated C holds it once (the
    expanded Jacobian of a whole step of the n = 8 tether is 158,000 instructions in one C
    function, which compilers take many minutes over; the right-hand side's is 12,600).

    Parameters
    ----------
    rhs : casadi.Function
        ``(x, nu, u) -> xdot``.
    name : str
        Name of the returned Function.

    Returns
    -------
    casadi.Function
        ``(x, nu, u, h) -> (x_next, A, B)``: the state at ν + h (the control held) and its
        Jacobians with respect to x and u.
    """
    nx, nu_dim = rhs.size1_in(0), rhs.size1_in(2)
    xs, ts, us = ca.SX.sym("x", nx), ca.SX.sym("nu"), ca.SX.sym("u", nu_dim)
    f = rhs(xs, ts, us)
    with_jac = ca.Function(f"{name}_rhs_jac", [xs, ts, us],
                           [f, ca.jacobian(f, xs), ca.jacobian(f, us)])
    x, t, u, h = ca.MX.sym("x", nx), ca.MX.sym("nu"), ca.MX.sym("u", nu_dim), ca.MX.sym("h")
    eye = ca.MX.eye(nx)
    k1, F1, G1 = with_jac(x, t, u)
    K1, L1 = F1, G1
    k2, F2, G2 = with_jac(x + 0.5 * h * k1, t + 0.5 * h, u)
    K2, L2 = ca.mtimes(F2, eye + 0.5 * h * K1), G2 + 0.5 * h * ca.mtimes(F2, L1)
    k3, F3, G3 = with_jac(x + 0.5 * h * k2, t + 0.5 * h, u)
    K3, L3 = ca.mtimes(F3, eye + 0.5 * h * K2), G3 + 0.5 * h * ca.mtimes(F3, L2)
    k4, F4, G4 = with_jac(x + h * k3, t + h, u)
    K4, L4 = ca.mtimes(F4, eye + h * K3), G4 + h * ca.mtimes(F4, L3)
    x_next = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    A = eye + h / 6 * (K1 + 2 * K2 + 2 * K3 + K4)
    B = h / 6 * (L1 + 2 * L2 + 2 * L3 + L4)
    return ca.Function(name, [x, t, u, h], [x_next, A, B], ["x", "nu", "u", "h"],
                       ["x_next", "A", "B"])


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
