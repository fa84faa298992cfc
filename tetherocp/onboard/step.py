"""One Function for a whole onboard step: filter update, controller, filter predict.

The multi-rate loop of :mod:`tetherocp.simulation.loop` calls three Functions per step from
Python (update when a measurement arrives, controller, predict). Onboard, or in a fast
replay, the same step is one ``casadi.Function``::

    onboard_step(x_hat, S, y, has_y, nu, u_prev, gains)
        -> (x_next, S_next, u, x_upd, S_upd, ok_update, ok_predict)

1. if ``has_y`` is non-zero the estimate is updated with ``y`` (the sensor model sees the
   control ``u_prev`` applied up to ν); otherwise it is passed through (the update is a
   lazy branch: it is not evaluated without a measurement);
2. the control is ``u = controller(x_upd, ν, gains)`` (``filtered`` mode), or the
   reference law ``u_ref(ν)`` (``open`` mode; ``gains`` are then ignored);
3. the estimate is predicted to ν + h with ``u`` held.

This is exactly the filter and controller path of the Python loop, so both agree to
rounding. The noise roots ``sqrtQ`` and ``sqrtR``, the step h, the models and the
controller's reference series are those of the experiment, fixed in the Function.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from tetherocp.codegen.compile import (
    Backend,
    StructuredFunction,
    codegen_form,
    compiled,
    expand_exactly,
)

__all__ = ["OnboardStepper", "onboard_step_function", "onboard_steps_function"]

_NAMES_IN = ["x_hat", "S", "y", "has_y", "nu", "u_prev", "gains"]
_NAMES_OUT = ["x_next", "S_next", "u", "x_upd", "S_upd", "ok_update", "ok_predict"]


def _control_law(experiment, form):
    """``(x, nu, gains) -> u`` of the experiment's control mode."""
    mode = experiment.mode
    model = experiment.filter_model
    if mode == "filtered":
        # merged common subexpressions (the dumbbell's two identical reference series, the
        # shared trigonometry) compute the same values as the loop's controller kernel
        return expand_exactly(form(experiment.controller.function), cse=True)
    if mode == "open":
        x, nu, gains = ca.SX.sym("x", model.nx), ca.SX.sym("nu"), ca.SX.sym("gains", 2)
        u = experiment.reference_law(nu)
        return ca.Function("reference_law", [x, nu, gains], [u], ["x", "nu", "gains"], ["u"])
    raise ValueError(
        f"onboard step: control.mode = {mode!r} feeds back the truth, which an onboard "
        "computer does not have; use 'filtered' or 'open'"
    )


def _build(experiment, name: str, form) -> ca.Function:
    """The step as an MX graph calling ``form(f)`` for each per-step Function ``f``."""
    ukf = experiment.ukf
    nx, ny = ukf.nx, ukf.ny
    predict, update = form(ukf.predict), form(ukf.update)
    law = _control_law(experiment, form)
    sqrt_q = ca.DM(experiment.sqrt_q)
    sqrt_r = ca.DM(experiment.sqrt_r)

    # lazy measurement update: a Switch evaluates only the branch taken
    xs, Ss = ca.MX.sym("x", nx), ca.MX.sym("S", nx, nx)
    ys, nus, ups = ca.MX.sym("y", ny), ca.MX.sym("nu"), ca.MX.sym("u_prev")
    xu, Su, oku, _, _ = update(xs, Ss, ys, ca.vertcat(nus, ups), sqrt_r)
    # both branches return dense outputs: their sparsity must agree
    f_upd = ca.Function(f"{name}_update", [xs, Ss, ys, nus, ups],
                        [xu, ca.densify(ca.tril(Su)), ca.densify(oku)])
    f_keep = ca.Function(f"{name}_no_update", [xs, Ss, ys, nus, ups],
                         [xs, ca.densify(ca.tril(Ss)), ca.densify(ca.MX(1))])
    maybe_update = ca.Function.if_else(f"{name}_measure", f_upd, f_keep)

    x, S = ca.MX.sym("x_hat", nx), ca.MX.sym("S", nx, nx)
    y, has_y = ca.MX.sym("y", ny), ca.MX.sym("has_y")
    nu, u_prev, gains = ca.MX.sym("nu"), ca.MX.sym("u_prev"), ca.MX.sym("gains", 2)
    x_upd, S_upd, ok_u = maybe_update.call([has_y, x, S, y, nu, u_prev])
    u = law(x_upd, nu, gains)
    x_next, S_next, ok_p = predict(x_upd, S_upd, ca.vertcat(nu, u), sqrt_q)
    return ca.Function(name, [x, S, y, has_y, nu, u_prev, gains],
                       [x_next, ca.densify(ca.tril(S_next)), u, x_upd, S_upd, ok_u, ok_p],
                       _NAMES_IN, _NAMES_OUT)


def onboard_step_function(experiment, name: str | None = None) -> ca.Function:
    """One onboard step of ``experiment`` (see the module notes).

    Parameters
    ----------
    experiment : tetherocp.simulation.Experiment
        A built experiment with ``control.mode`` ``"filtered"`` or ``"open"``.
    name : str, optional
        Function name (a C identifier); default ``"<filter name>_onboard_step"``.

    Returns
    -------
    casadi.Function
        ``(x_hat[nx], S[nx,nx], y[ny], has_y, nu, u_prev, gains[2]) -> (x_next[nx],
        S_next[nx,nx], u, x_upd[nx], S_upd[nx,nx], ok_update, ok_predict)``; ``nu`` is
        the true anomaly of the step (rad), ``u`` and ``u_prev`` are in the control's
        unit (ε̄ or A), ``S`` factors are lower-triangular, the ``ok`` flags are 0 when a
        factorisation fallback was taken (``ok_update`` is 1 without a measurement). For
        the virtual machine it calls the expanded (SX) filter Functions; C is generated
        from the structured MX ones (:class:`tetherocp.codegen.StructuredFunction`).

    Raises
    ------
    ValueError
        For ``control.mode = "exact"`` (it needs the truth).
    """
    name = name or f"{experiment.ukf.name}_onboard_step"
    vm = _build(experiment, name, lambda f: f)
    return StructuredFunction(vm, _build(experiment, name, codegen_form))


def onboard_steps_function(experiment, steps: int, name: str | None = None) -> ca.Function:
    """``steps`` onboard steps in one call (a ``mapaccum`` of :func:`onboard_step_function`).

    Parameters
    ----------
    experiment : tetherocp.simulation.Experiment
        As for :func:`onboard_step_function`.
    steps : int
        Number of steps N.
    name : str, optional
        Function name; default ``"<filter name>_onboard_x<N>"``.

    Returns
    -------
    casadi.Function
        ``(x_hat[nx], S[nx,nx], u_prev, Y[ny,N], has_y[1,N], nu[1,N], gains[2]) ->
        (X_next[nx,N], S_last[nx,nx], U[1,N], X_upd[nx,N], ok_update[1,N],
        ok_predict[1,N])``: column k is step k; the estimate, factor and control are
        carried from one step to the next.
    """
    steps = int(steps)
    if steps < 1:
        raise ValueError(f"onboard_steps_function: steps must be >= 1, got {steps}")
    name = name or f"{experiment.ukf.name}_onboard_x{steps}"

    def build(step: ca.Function) -> ca.Function:
        nx, ny = experiment.ukf.nx, experiment.ukf.ny
        # accumulators first, as mapaccum wants them: (x, S, u) carried from step to step
        x, S, up = ca.MX.sym("x", nx), ca.MX.sym("S", nx, nx), ca.MX.sym("u_prev")
        y, hy, nu, g = ca.MX.sym("y", ny), ca.MX.sym("has_y"), ca.MX.sym("nu"), ca.MX.sym("gains", 2)
        xn, Sn, u, xu, _, oku, okp = step(x, S, y, hy, nu, up, g)
        body = ca.Function(f"{name}_body", [x, S, up, y, hy, nu, g], [xn, Sn, u, xu, oku, okp])
        acc = body.mapaccum(f"{name}_acc", steps, 3)
        x0, S0, u0 = ca.MX.sym("x_hat", nx), ca.MX.sym("S", nx, nx), ca.MX.sym("u_prev")
        Y, HY = ca.MX.sym("Y", ny, steps), ca.MX.sym("has_y", 1, steps)
        NU, G = ca.MX.sym("nu", 1, steps), ca.MX.sym("gains", 2)
        X, Sacc, U, XU, OKU, OKP = acc(x0, S0, u0, Y, HY, NU, ca.repmat(G, 1, steps))
        return ca.Function(name, [x0, S0, u0, Y, HY, NU, G],
                           [X, Sacc[:, (steps - 1) * nx:], U, XU, OKU, OKP],
                           ["x_hat", "S", "u_prev", "Y", "has_y", "nu", "gains"],
                           ["X_next", "S_last", "U", "X_upd", "ok_update", "ok_predict"])

    step = onboard_step_function(experiment, name=f"{name}_step")
    return StructuredFunction(build(step), build(codegen_form(step)))


class OnboardStepper:
    """The filter and controller of a run advanced by one onboard-step call per step.

    A drop-in for the ``filtered``/``open`` path of the Python loop (a
    :class:`~tetherocp.estimation.FilterStepper` plus the controller kernel): one call
    of :func:`onboard_step_function` per step instead of three kernel calls and their
    NumPy conversions, with the estimate kept in the Function's own buffers.

    Parameters
    ----------
    experiment : tetherocp.simulation.Experiment
        With ``control.mode`` ``"filtered"`` or ``"open"``.
    backend : {"auto", "c", "vm"}
        Where the step runs (:class:`tetherocp.codegen.Backend`).

    Attributes
    ----------
    x : numpy.ndarray
        Estimate after the last :meth:`step`'s update (what the controller saw).
    u : float
        Control returned by the last step.
    update_steps, fallback_steps : list
        As in :class:`~tetherocp.estimation.FilterStepper`.
    """

    def __init__(self, experiment, backend: str = "auto") -> None:
        f = onboard_step_function(experiment)
        if Backend.resolve(backend) == "c":
            f = compiled(f)
        self.function = f
        nx, ny = experiment.ukf.nx, experiment.ukf.ny
        self.nx, self.ny = nx, ny
        self._buf, self._eval = f.buffer()
        shapes_in = [nx, nx * nx, ny, 1, 1, 1, 2]
        shapes_out = [nx, nx * nx, 1, nx, nx * nx, 1, 1]
        self._in = [np.zeros(n) for n in shapes_in]
        self._out = [np.zeros(n) for n in shapes_out]
        for i, a in enumerate(self._in):
            self._buf.set_arg(i, memoryview(a))
        for i, a in enumerate(self._out):
            self._buf.set_res(i, memoryview(a))
        self._in[0][:] = experiment.x_est0
        self._in[1][:] = np.tril(experiment.s0).ravel(order="F")
        self._in[5][0] = float(experiment.reference_law(0.0))
        self._in[6][:] = experiment.gains
        self._out[3][:] = experiment.x_est0
        self._out[4][:] = self._in[1]
        self.update_steps: list[int] = []
        self.fallback_steps: list[tuple[int, str]] = []

    @property
    def x(self) -> np.ndarray:
        """Estimate after the last step's update, shape (nx,)."""
        return self._out[3].copy()

    @property
    def u(self) -> float:
        """Control of the last step."""
        return float(self._in[5][0])

    def variances(self) -> np.ndarray:
        """Diagonal of P = S S^T after the last step's update."""
        S = self._out[4].reshape(self.nx, self.nx, order="F")
        return np.einsum("ij,ij->i", S, S)

    def step(self, k: int, nu: float, y=None) -> float:
        """Fuse ``y`` (if given) at true anomaly ``nu``, compute and return u, predict.

        Raises
        ------
        tetherocp.estimation.NonFiniteFilterError
            If the measurement or the estimate is not finite.
        """
        from tetherocp.estimation import NonFiniteFilterError

        xin, Sin, yin, has = self._in[0], self._in[1], self._in[2], self._in[3]
        if y is None:
            has[0] = 0.0
        else:
            yin[:] = y
            if not np.all(np.isfinite(yin)):
                raise NonFiniteFilterError(k, "update", f"measurement y = {yin} is not finite "
                                           "(sensor subsets need the FilterStepper path)")
            has[0] = 1.0
        self._in[4][0] = nu
        self._eval()
        x_next, S_next, u, _, _, ok_u, ok_p = self._out
        # NaN and inf propagate through a sum: one reduction checks every entry
        if not np.isfinite(x_next.sum() + S_next.sum() + u[0]):
            raise NonFiniteFilterError(k, "predict", "the estimate or its factor is not finite")
        if y is not None:
            self.update_steps.append(k)
            if ok_u[0] == 0.0:
                self.fallback_steps.append((k, "update"))
        if ok_p[0] == 0.0:
            self.fallback_steps.append((k + 1, "predict"))
        xin[:] = x_next
        Sin[:] = S_next
        self._in[5][0] = u[0]
        return float(u[0])
