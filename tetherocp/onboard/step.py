"""One Function for a whole onboard step: filter update, controller, filter predict.

The step is the loop's own filter step (:func:`tetherocp.simulation.chunks.filter_step_graph`,
which :func:`tetherocp.simulation.run` repeats in chunks), with the control law fixed in the
Function, as an onboard computer runs it::

    onboard_step(x_hat, S, y, has_y, nu, u_prev, gains)
        -> (x_next, S_next, u, x_upd, S_upd, ok_update, ok_predict)

1. if ``has_y`` is non-zero the estimate is updated with ``y`` (the sensor model sees the
   control ``u_prev`` applied up to ν); otherwise it is passed through (the update is a
   lazy branch: it is not evaluated without a measurement);
2. the control is ``u = controller(x_upd, ν, gains)`` (``filtered`` mode), or the
   reference law ``u_ref(ν)`` (``open`` mode; ``gains`` are then ignored);
3. the estimate is predicted to ν + h with ``u`` held.

This is the filter and controller path of the loop, so both agree to rounding (the
controller here merges common subexpressions, which computes the same values).

With ``control.law = "nmpc"`` the control is not a function of the step's inputs (the
controller carries its warm start from one interval to the next), so the step takes it
as an input, decided between the update and the prediction as the loop does
(:func:`onboard_nmpc_step_function`)::

    onboard_step(x_hat, S, y, has_y, nu, u_prev, u_given)
        -> (x_next, S_next, u, x_upd, S_upd, ok_update, ok_predict)
The noise roots ``sqrtQ`` and ``sqrtR``, the step h, the models and the
controller's reference series are those of the experiment, fixed in the Function.
"""

from __future__ import annotations

import casadi as ca

from tetherocp.codegen.forms import StructuredFunction, codegen_form, expand_exactly
from tetherocp.simulation.chunks import filter_step_graph

__all__ = ["onboard_nmpc_step_function", "onboard_step_function", "onboard_steps_function"]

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
    """The loop's filter step with the onboard control law, in the onboard signature."""
    law = _control_law(experiment, form)
    core = filter_step_graph(experiment, f"{name}_core", form,
                             lambda x, nu, gains, u_given, use_law: law(x, nu, gains))
    x, S = ca.MX.sym("x_hat", experiment.ukf.nx), ca.MX.sym("S", experiment.ukf.nx,
                                                             experiment.ukf.nx)
    y, has_y = ca.MX.sym("y", experiment.ukf.ny), ca.MX.sym("has_y")
    nu, u_prev, gains = ca.MX.sym("nu"), ca.MX.sym("u_prev"), ca.MX.sym("gains", 2)
    outs = core(x, S, u_prev, y, has_y, nu, 0.0, 1.0, gains, ca.DM(experiment.sqrt_q),
                ca.DM(experiment.sqrt_r))
    return ca.Function(name, [x, S, y, has_y, nu, u_prev, gains], outs[:7], _NAMES_IN,
                       _NAMES_OUT)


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


def onboard_nmpc_step_function(experiment, name: str | None = None) -> ca.Function:
    """The onboard filter step of an NMPC experiment, the control given.

    Parameters
    ----------
    experiment : tetherocp.simulation.Experiment
        With ``control.law = "nmpc"`` in ``filtered`` mode.
    name : str, optional
        Function name; default ``"<filter name>_onboard_nmpc_step"``.

    Returns
    -------
    casadi.Function
        ``(x_hat[nx], S[nx,nx], y[ny], has_y, nu, u_prev, u_given) -> (x_next[nx],
        S_next[nx,nx], u, x_upd[nx], S_upd[nx,nx], ok_update, ok_predict)``: the loop's
        filter step with the control ``u = u_given`` held over it (the NMPC's decision, from the
        estimate updated by the filter's update Function when a measurement arrived; the
        loop then calls this step with ``has_y = 0`` on the updated estimate).
    """
    if experiment.mode != "filtered" or experiment.scenario.control.law != "nmpc":
        raise ValueError("onboard_nmpc_step_function: needs control.law = 'nmpc' in "
                         "'filtered' mode")
    name = name or f"{experiment.ukf.name}_onboard_nmpc_step"

    def build(form):
        core = filter_step_graph(experiment, f"{name}_core", form,
                                 lambda x, nu, gains, u_given, use_law: u_given)
        nx, ny = experiment.ukf.nx, experiment.ukf.ny
        x, S = ca.MX.sym("x_hat", nx), ca.MX.sym("S", nx, nx)
        y, has_y = ca.MX.sym("y", ny), ca.MX.sym("has_y")
        nu, u_prev, u = ca.MX.sym("nu"), ca.MX.sym("u_prev"), ca.MX.sym("u")
        outs = core(x, S, u_prev, y, has_y, nu, u, 0.0, ca.DM.zeros(2),
                    ca.DM(experiment.sqrt_q), ca.DM(experiment.sqrt_r))
        return ca.Function(name, [x, S, y, has_y, nu, u_prev, u], outs[:7],
                           [*_NAMES_IN[:6], "u_given"], _NAMES_OUT)

    return StructuredFunction(build(lambda f: f), build(codegen_form))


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
