"""Floquet multipliers, and the monodromy by integrating the variational equations.

:func:`monodromy_by_integration` is the independent check of the collocated monodromy
(:meth:`tetherocp.collocation.PeriodicCollocation.monodromy`): it shares only the model
Function with it and integrates ``x' = f(x, nu, p)``, ``Phi' = A(x, nu, p) Phi``,
``Phi(0) = I`` over one period with an adaptive integrator.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from tetherocp.codegen.kernel import kernel_for
from tetherocp.integrators import cvodes_options

__all__ = ["floquet_exponents", "floquet_multipliers", "monodromy_by_integration",
           "variational_function"]


def floquet_multipliers(monodromy: np.ndarray) -> np.ndarray:
    """Floquet multipliers (eigenvalues of the monodromy matrix), largest modulus first.

    Parameters
    ----------
    monodromy : numpy.ndarray, shape (nx, nx)
        State transition matrix over one period.

    Returns
    -------
    numpy.ndarray of complex, shape (nx,)
        Eigenvalues sorted by decreasing modulus; within (numerically) equal moduli, by
        decreasing imaginary part so that conjugate pairs come out in a fixed order. The
        orbit is linearly stable when all moduli are below 1.
    """
    m = np.asarray(monodromy, dtype=float)
    if m.ndim != 2 or m.shape[0] != m.shape[1]:
        raise ValueError(f"monodromy must be square, got shape {m.shape}")
    mu = np.linalg.eigvals(m).astype(complex)
    mod = np.abs(mu)
    scale = max(float(np.max(mod)), np.finfo(float).tiny) if mu.size else 1.0
    # Conjugate pairs have moduli equal only to round-off: compare moduli rounded to
    # 1e-10 relative so that the imaginary part decides the order within a pair.
    key_mod = np.round(mod / scale, 10)
    order = np.lexsort((-mu.imag, -key_mod))
    return mu[order]


def floquet_exponents(multipliers: np.ndarray, period: float = 2.0 * np.pi) -> np.ndarray:
    """Floquet exponents ``log(mu) / T`` (principal branch of the logarithm).

    Parameters
    ----------
    multipliers : numpy.ndarray, shape (nx,)
        Floquet multipliers.
    period : float, optional
        Period ``T`` in the independent variable (rad of true anomaly for the tethers).

    Returns
    -------
    numpy.ndarray of complex, shape (nx,)
        Exponents per unit ``nu``; the real part is the growth rate. The imaginary part
        is defined only modulo ``2 pi / T``.
    """
    return np.log(np.asarray(multipliers, dtype=complex)) / float(period)


def variational_function(rhs: ca.Function, nx: int, n_param: int) -> ca.Function:
    """The right-hand side and its state Jacobian as one Function.

    The integrated monodromy and the segmented collocated one
    (:mod:`tetherocp.collocation.monodromy`) evaluate this same Function, so its compiled
    form is built once per model structure and shared through the kernel cache.

    Parameters
    ----------
    rhs : casadi.Function
        ``(x[nx], nu[1], p[n_param]) -> xdot[nx]``, the derivative with respect to ``nu``;
        re-evaluated on SX symbols if it allows it, on MX otherwise.
    nx : int
        State dimension.
    n_param : int
        Number of parameters ``p``.

    Returns
    -------
    casadi.Function
        ``"f_and_A"``: ``(x, nu, p) -> (f[nx], A[nx, nx])`` with ``A = df/dx`` dense
        (per unit ``nu``).
    """
    for sym in (ca.SX, ca.MX):
        x = sym.sym("x", nx)
        nu = sym.sym("nu")
        p = sym.sym("p", n_param)
        try:
            f = ca.vec(rhs.call([x, nu, p])[0])
        except Exception:  # MX-only operations cannot be evaluated on SX
            if sym is ca.MX:
                raise
            continue
        return ca.Function("f_and_A", [x, nu, p], [f, ca.densify(ca.jacobian(f, x))])
    raise RuntimeError("unreachable")


def monodromy_by_integration(
    rhs: ca.Function,
    x0: np.ndarray,
    p=None,
    period: float = 2.0 * np.pi,
    rtol: float = 1e-12,
    atol: float = 1e-12,
    method: str = "dop853",
    return_final_state: bool = False,
    backend: str = "auto",
):
    """Monodromy matrix by integrating the variational equations along the orbit.

    Integrates ``x' = f(x, nu, p)`` and ``Phi' = A(x, nu, p) Phi`` with ``x(0) = x0``,
    ``Phi(0) = I`` from ``nu = 0`` to ``nu = period`` (``nx + nx^2`` states; 1056 for
    ``nx = 32``).

    Parameters
    ----------
    rhs : casadi.Function
        ``(x[nx], nu[1], p[n_param]) -> xdot[nx]``.
    x0 : numpy.ndarray, shape (nx,)
        State at ``nu = 0`` (e.g. ``CollocationResult.x[0]``).
    p : array_like, shape (n_param,), optional
        Parameters (empty by default).
    period : float, optional
        Integration length ``T`` in ``nu``.
    rtol, atol : float, optional
        Integrator tolerances (applied to all ``nx + nx^2`` states).
    method : {"dop853", "cvodes"}, optional
        ``"dop853"``: SciPy's explicit 8th-order Dormand–Prince with ``f`` and ``A``
        evaluated by one buffer-bound CasADi Function per stage and ``A Phi`` in NumPy
        (cheap per step even for 1056 states; multipliers of the 32-state Fig. 9 orbit
        accurate to 1e-10). ``"cvodes"``: CasADi's CVODES (Adams, functional iteration:
        the variational system is not stiff for these models, and a Newton iteration on
        1056 states would dominate the cost); less accurate at the same tolerances (the
        README's multiplier tables compare the two).
    return_final_state : bool, optional
        Also return ``x(T)`` (equal to ``x0`` on a periodic orbit).
    backend : {"auto", "c", "vm"}, optional
        ``"dop853"`` only: where ``f`` and ``A`` are evaluated (see
        :func:`tetherocp.codegen.kernel_for`). Compiled C evaluates the 32-state
        flexible model's ``A`` about 4.5 times faster than CasADi's virtual machine
        (8 us against 37 us, ~23 000 evaluations per period for the Fig. 9 orbit); it is
        compiled once per model structure and kept in the kernel cache.

    Returns
    -------
    monodromy : numpy.ndarray, shape (nx, nx)
        ``Phi(T)``.
    x_final : numpy.ndarray, shape (nx,)
        ``x(T)``; only if ``return_final_state``.
    """
    x0 = np.asarray(x0, dtype=float).ravel()
    nx = x0.size
    n_param = rhs.nnz_in(2) if rhs.n_in() >= 3 else 0
    p = np.atleast_1d(np.asarray(p if p is not None else [], dtype=float)).ravel()
    if p.size != n_param:
        raise ValueError(f"expected {n_param} parameters, got {p.size}")
    if rhs.n_in() == 2:
        xs = ca.MX.sym("x", nx)
        nus = ca.MX.sym("nu")
        ps = ca.MX.sym("p", 0)
        rhs = ca.Function("rhs_p", [xs, nus, ps], [rhs(xs, nus)])
    fa_function = variational_function(rhs, nx, n_param)

    if method == "dop853":
        # Buffer-bound evaluation: the DM <-> NumPy conversions of a plain call cost
        # about as much as evaluating f and A.
        fa = kernel_for(fa_function, backend)

        def ode(t, y):
            fv, av = fa(y[:nx], t, p)
            out = np.empty_like(y)
            out[:nx] = fv
            np.matmul(av, y[nx:].reshape(nx, nx), out=out[nx:].reshape(nx, nx))
            return out

        y0 = np.concatenate([x0, np.eye(nx).ravel()])
        # Imported here: scipy.integrate costs a third of a second to import, and most
        # runs that load an orbit never integrate its variational equations.
        from scipy.integrate import solve_ivp

        sol = solve_ivp(ode, (0.0, float(period)), y0, method="DOP853", rtol=rtol, atol=atol)
        if not sol.success:
            raise RuntimeError(f"variational integration failed: {sol.message}")
        y_end = sol.y[:, -1]
        x_end = y_end[:nx]
        phi_end = y_end[nx:].reshape(nx, nx)
    elif method == "cvodes":
        # f and A in one (SX) Function, A Phi as an MX product of dense matrices: CasADi
        # then multiplies with a compiled dense loop, instead of running nx^3
        # multiply-adds of an SX expression through the virtual machine.
        fa = fa_function
        xm = ca.MX.sym("x", nx)
        num = ca.MX.sym("nu")
        pm = ca.MX.sym("p", n_param)
        phi = ca.MX.sym("Phi", nx, nx)
        fm, am = fa(xm, num, pm)
        ode = ca.vertcat(fm, ca.vec(ca.mtimes(am, phi)))
        dae = {"x": ca.vertcat(xm, ca.vec(phi)), "p": pm, "t": num, "ode": ode}
        opts = cvodes_options(rtol, atol, 1_000_000)
        integ = ca.integrator("variational", "cvodes", dae, 0.0, float(period), opts)
        out = integ(x0=np.concatenate([x0, np.eye(nx).ravel(order="F")]), p=p)
        y_end = np.asarray(out["xf"]).ravel()
        x_end = y_end[:nx]
        phi_end = y_end[nx:].reshape(nx, nx, order="F")  # CasADi vec is column-major
    else:
        raise ValueError(f"method must be 'dop853' or 'cvodes', got {method!r}")
    if return_final_state:
        return phi_end, x_end
    return phi_end
