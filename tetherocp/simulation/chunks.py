"""The per-step Functions of the closed loop, and ``mapaccum`` chunks of them.

The loop (:mod:`tetherocp.simulation.loop`) advances a run by chunks: the steps between
two points where Python has to act (a measurement that depends on the loop's own
controls, a record, the progress bar) run in one call of a Function that repeats the
per-step Functions with ``casadi.Function.mapaccum``. Each step inside a chunk performs
exactly the operations of one separate call of the same per-step Functions (the filter's
predict and update, the controller, the truth's DOP853 step), so a chunked run gives the
numbers of a step-by-step run to the last bit, in the virtual machine and in C.

Three chunk Functions:

:func:`filter_steps_function`
    The filter and controller path: at each step the measurement update if one arrives,
    the control, the prediction to the next step.
:func:`closed_steps_function`
    The whole filtered closed loop: at each step the truth's sensors (plus noise drawn
    beforehand) when a measurement arrives, the filter step above, and one whole-interval
    DOP853 step of the truth under the filter's control. The loop runs it while the truth
    keeps to whole intervals and replays the measurement interval of the first
    irregular step (a rejected truth step, a failure) with the two Functions around it.
:func:`truth_steps_function`
    Whole-interval DOP853 steps of the truth (with the exact-feedback controller in the
    loop when the control comes from the truth). The adaptive integrator's step-size loop
    reduces to this fixed sequence while every step is accepted (see
    :meth:`tetherocp.simulation.truth.TruthStepper.whole_step_ready`); the loop checks
    each step's error and falls back to the adaptive loop from the first rejected one.

Each comes as a :class:`~tetherocp.codegen.StructuredFunction`: the graph over the
expanded (SX) per-step Functions for the VM, the graph over their codegen forms for C;
a run on a known back end builds only the form it calls (``forms``).
"""

from __future__ import annotations

import casadi as ca

from tetherocp.codegen.forms import StructuredFunction, codegen_form

__all__ = ["closed_steps_function", "filter_step_graph", "filter_steps_function",
           "truth_steps_function"]

#: Inputs and outputs of one filter step, accumulators (estimate, factor, last control)
#: first as ``mapaccum`` wants them.
FILTER_IN = ["x_hat", "S", "u_prev", "y", "has_y", "nu", "u_given", "use_law", "gains",
             "sqrtQ", "sqrtR"]
FILTER_OUT = ["x_next", "S_next", "u", "x_upd", "S_upd", "ok_update", "ok_predict",
              "innovation", "Sy"]


def filter_step_graph(experiment, name: str, form, law) -> ca.Function:
    """One filter step: update if measured, control, predict (an MX graph).

    Parameters
    ----------
    experiment : tetherocp.simulation.Experiment
        Gives the filter, its noise roots and the step.
    name : str
        Function name (a C identifier).
    form : callable
        Applied to every per-step Function before it is called: the identity for the VM
        (the expanded SX Functions), :func:`tetherocp.codegen.codegen_form` for C.
    law : callable
        ``law(x_upd, nu, gains, u_given, use_law) -> u`` on MX symbols: the control of
        the step from the updated estimate.

    Returns
    -------
    casadi.Function
        ``(x_hat[nx], S[nx,nx], u_prev, y[ny], has_y, nu, u_given, use_law, gains[2],
        sqrtQ, sqrtR) ->
        (x_next[nx], S_next[nx,nx], u, x_upd[nx], S_upd[nx,nx], ok_update, ok_predict,
        innovation[ny], Sy[ny,ny])``. ``nu`` is the step's true anomaly (rad); ``u``,
        ``u_prev`` and ``u_given`` are in the control's unit (ε̄ or A); factors are
        lower-triangular (upper triangles zero); the update is a lazy branch, taken when
        ``has_y`` is non-zero (without it ``ok_update`` is 1 and the innovation and ``Sy``
        are zero). The noise roots are inputs (as in the filter's own Functions), so runs
        that differ only in their noise levels share one compiled library.
    """
    ukf = experiment.ukf
    nx, ny = ukf.nx, ukf.ny
    predict, update = form(ukf.predict), form(ukf.update)
    sqrt_q = ca.MX.sym("sqrtQ", *experiment.sqrt_q.shape)
    sqrt_r = ca.MX.sym("sqrtR", *experiment.sqrt_r.shape)

    # lazy measurement update: a Switch evaluates only the branch taken; both branches
    # return dense outputs, since their sparsity must agree
    xs, Ss = ca.MX.sym("x", nx), ca.MX.sym("S", nx, nx)
    ys, nus, ups = ca.MX.sym("y", ny), ca.MX.sym("nu"), ca.MX.sym("u_prev")
    srs = ca.MX.sym("sqrtR", *experiment.sqrt_r.shape)
    xu, Su, oku, inn, Sy = update(xs, Ss, ys, ca.vertcat(nus, ups), srs)
    f_upd = ca.Function(f"{name}_update", [xs, Ss, ys, nus, ups, srs],
                        [xu, ca.densify(ca.tril(Su)), ca.densify(oku), ca.densify(inn),
                         ca.densify(ca.tril(Sy))])
    f_keep = ca.Function(f"{name}_no_update", [xs, Ss, ys, nus, ups, srs],
                         [xs, ca.densify(ca.tril(Ss)), ca.densify(ca.MX(1)),
                          ca.MX.zeros(ny, 1), ca.MX.zeros(ny, ny)])
    maybe_update = ca.Function.if_else(f"{name}_measure", f_upd, f_keep)

    x, S, u_prev = ca.MX.sym("x_hat", nx), ca.MX.sym("S", nx, nx), ca.MX.sym("u_prev")
    y, has_y, nu = ca.MX.sym("y", ny), ca.MX.sym("has_y"), ca.MX.sym("nu")
    u_given, use_law, gains = ca.MX.sym("u_given"), ca.MX.sym("use_law"), ca.MX.sym("gains", 2)
    x_upd, S_upd, ok_u, innov, Sy_upd = maybe_update.call([has_y, x, S, y, nu, u_prev, sqrt_r])
    u = law(x_upd, nu, gains, u_given, use_law)
    x_next, S_next, ok_p = predict(x_upd, S_upd, ca.vertcat(nu, u), sqrt_q)
    return ca.Function(name, [x, S, u_prev, y, has_y, nu, u_given, use_law, gains, sqrt_q,
                              sqrt_r],
                       [x_next, ca.densify(ca.tril(S_next)), u, x_upd, S_upd, ok_u, ok_p,
                        innov, Sy_upd], FILTER_IN, FILTER_OUT)


def _loop_law(experiment, form):
    """The loop's control: the filtered feedback where ``use_law``, else ``u_given``."""
    if experiment.mode != "filtered" or _nmpc(experiment):
        # an NMPC's controls are decided between chunks and given
        return lambda x, nu, gains, u_given, use_law: u_given
    controller = form(experiment.controller.function)
    # if_else without short-circuit: c ? a : b as (c ? a : 0) + (c ? 0 : b), exact
    return lambda x, nu, gains, u_given, use_law: ca.if_else(
        use_law, controller(x, nu, gains), u_given)


def _nmpc(experiment) -> bool:
    return experiment.scenario.control.law == "nmpc"


def _mapaccum(step: ca.Function, name: str, steps: int, n_acc: int, names_in, names_out,
              repeated: tuple[int, ...] = ()) -> ca.Function:
    """``steps`` calls of ``step`` with the first ``n_acc`` outputs fed back as inputs.

    The inputs listed in ``repeated`` are given once and used at every step. Long chunks
    are built as a chain of shorter chains (:func:`_nested_mapaccum`): the same calls in
    the same order, so the same numbers.
    """
    acc = _nested_mapaccum(step, f"{name}_acc", steps, n_acc)
    args = []
    for i in range(step.n_in()):
        n1, n2 = step.size1_in(i), step.size2_in(i)
        if i < n_acc or i in repeated:
            args.append(ca.MX.sym(names_in[i], n1, n2))
        else:
            args.append(ca.MX.sym(names_in[i], n1, n2 * steps))
    call = [ca.repmat(a, 1, steps) if i in repeated else a for i, a in enumerate(args)]
    return ca.Function(name, args, acc(*call), names_in, names_out)


#: What a chunk builder returns for each ``forms``: both forms (a StructuredFunction
#: that runs in the VM and is generated to C from its graph over the codegen forms), or
#: only the one a run on a known back end calls (building a form costs tens of ms).
FORMS = ("both", "vm", "c")


def _in_forms(build, forms: str) -> ca.Function:
    """``build(form)`` for the forms ``forms`` asks for (see :data:`FORMS`)."""
    if forms not in FORMS:
        raise ValueError(f"forms must be one of {FORMS}, got {forms!r}")
    if forms == "vm":
        return build(lambda f: f)
    if forms == "c":
        return build(codegen_form)
    return StructuredFunction(build(lambda f: f), build(codegen_form))


#: Most steps of one ``mapaccum`` level. CasADi's own nesting of a long ``mapaccum``
#: (a chain of chains once N reaches its base, 10) costs seconds to build for the
#: closed-loop step (0.16 s for 100 steps of the n = 8 loop, 2.9 s for 1000) and a flat
#: chain far more (90 s for 100); chains of at most this many calls, nested by hand,
#: build in tens of milliseconds.
INNER_STEPS = 25


def _nested_mapaccum(step: ca.Function, name: str, steps: int, n_acc: int) -> ca.Function:
    """``step.mapaccum(name, steps, n_acc)``, built as a chain of inner chains.

    The inner chain runs ``b`` steps (the largest divisor of ``steps`` up to
    :data:`INNER_STEPS`); a wrapper returns its accumulators' last columns (fed back by
    the outer chain) and every step's outputs, which the outer chain lays side by side in
    step order, as the flat ``mapaccum`` does.
    """
    inner_steps = max(d for d in range(1, min(steps, INNER_STEPS) + 1) if steps % d == 0)
    outer_steps = steps // inner_steps
    if outer_steps == 1 or inner_steps == 1:
        return step.mapaccum(name, steps, n_acc)
    inner = step.mapaccum(f"{name}_inner", inner_steps, n_acc)
    args = inner.mx_in()
    outs = inner(*args)
    ends = [o[:, o.shape[1] - step.size2_out(i):] for i, o in enumerate(outs[:n_acc])]
    wrapped = ca.Function(f"{name}_block", args, [*ends, *outs])
    outer = _nested_mapaccum(wrapped, f"{name}_outer", outer_steps, n_acc)
    args = outer.mx_in()
    return ca.Function(name, args, outer(*args)[n_acc:])


def filter_steps_function(experiment, steps: int, name: str | None = None,
                          forms: str = "both") -> ca.Function:
    """``steps`` filter steps of the loop in one call (a ``mapaccum``).

    Parameters
    ----------
    experiment : tetherocp.simulation.Experiment
        With the filter enabled.
    steps : int
        Steps per call, N.
    name : str, optional
        Function name; default ``"<filter name>_<mode>_steps<N>"``.
    forms : {"both", "vm", "c"}
        Which forms to build (:data:`FORMS`).

    Returns
    -------
    casadi.Function
        A StructuredFunction for ``forms="both"``, else the one form asked for.
        The step of :func:`filter_step_graph` with the loop's control (the feedback on the
        updated estimate where ``use_law`` is non-zero in ``filtered`` mode, else the
        given control), mapped: ``(x_hat[nx], S[nx,nx], u_prev, Y[ny,N], has_y[1,N],
        nu[1,N], u_given[1,N], use_law[1,N], gains[2], sqrtQ, sqrtR)`` to the outputs of
        :func:`filter_step_graph` side by side, column (or block) k being step k.
    """
    steps = int(steps)
    tag = "nmpc" if experiment.mode == "filtered" and _nmpc(experiment) else experiment.mode
    name = name or f"{experiment.ukf.name}_{tag}_steps{steps}"

    def build(form):
        step = filter_step_graph(experiment, f"{name}_step", form, _loop_law(experiment, form))
        return _mapaccum(step, name, steps, 3, FILTER_IN, FILTER_OUT, repeated=(8, 9, 10))

    return _in_forms(build, forms)


#: Inputs and outputs of one step of the closed loop (accumulators first, as mapaccum wants).
CLOSED_IN = ["x_true", "x_hat", "S", "u_prev", "noise", "has_y", "nu", "u_given", "use_law",
             "gains", "sqrtQ", "sqrtR", "noise_std"]
CLOSED_OUT = ["x_true_next", "x_next", "S_next", "u", "y", "err", "x_upd", "S_upd",
              "ok_update", "ok_predict", "innovation", "Sy"]


def closed_steps_function(experiment, steps: int, name: str | None = None,
                          forms: str = "both") -> ca.Function:
    """``steps`` steps of the filtered closed loop with its truth in one call.

    Each step is, in this order: the measurement ``y = h(x_true, nu, u_prev) + noise_std
    * noise`` (used where ``has_y``), the step of :func:`filter_step_graph` with the
    filtered feedback, and one DOP853 step of the whole interval of the truth under the
    step's control, as in :func:`truth_steps_function`. The operations are those of the
    three separate calls, so the numbers are too.

    Parameters
    ----------
    experiment : tetherocp.simulation.Experiment
        In ``filtered`` mode, with a DOP853 truth.
    steps : int
        Steps per call, N.
    name : str, optional
        Function name; default ``"<filter name>_closed_steps<N>"``.
    forms : {"both", "vm", "c"}
        Which forms to build (:data:`FORMS`).

    Returns
    -------
    casadi.Function
        A StructuredFunction for ``forms="both"``, else the one form asked for.
        ``(x_true[nt], x_hat[nx], S[nx,nx], u_prev, noise[ny,N], has_y[1,N], nu[1,N],
        u_given[1,N], use_law[1,N], gains[2], sqrtQ, sqrtR, noise_std[ny])`` to
        ``(X_true[nt,N], X_next, S_next, u, Y[ny,N], err[1,N], X_upd, S_upd, ok_update,
        ok_predict, innovation, Sy)``, column (or block) k being step k: the truth at
        the end of the step, the filter's outputs as in :func:`filter_steps_function`, the
        measurement and the truth step's scaled error norm (accepted when finite and
        <= 1).
    """
    steps = int(steps)
    name = name or f"{experiment.ukf.name}_closed_steps{steps}"
    truth, model = experiment.truth, experiment.truth_model
    ny = experiment.ukf.ny

    def build(form):
        filt = filter_step_graph(experiment, f"{name}_filter", form,
                                 _loop_law(experiment, form))
        measure, truth_step = form(model.measure), form(truth.step_function())
        xt = ca.MX.sym("x_true", model.nx)
        ins = [xt] + [ca.MX.sym(n, filt.size1_in(i), filt.size2_in(i))
                      for i, n in enumerate(FILTER_IN[:3])]
        noise, noise_std = ca.MX.sym("noise", ny), ca.MX.sym("noise_std", ny)
        rest = [ca.MX.sym(n, filt.size1_in(i), filt.size2_in(i))
                for i, n in enumerate(FILTER_IN) if i > 3]
        x, S, u_prev = ins[1:]
        nu = rest[1]
        y = measure(xt, nu, u_prev) + noise_std * noise
        out = filt(x, S, u_prev, y, *rest)
        u = out[2]
        xt_next, err = truth_step(xt, ca.vertcat(nu, u), truth.h)
        body = ca.Function(f"{name}_step", [*ins, noise, *rest, noise_std],
                           [xt_next, out[0], out[1], u, y, err, *out[3:]])
        return _mapaccum(body, name, steps, 4, CLOSED_IN, CLOSED_OUT, repeated=(9, 10, 11, 12))

    return _in_forms(build, forms)


def truth_steps_function(truth, steps: int, controller=None,
                         name: str | None = None, forms: str = "both") -> ca.Function:
    """``steps`` whole-interval DOP853 steps of the truth in one call (a ``mapaccum``).

    Parameters
    ----------
    truth : tetherocp.simulation.truth.TruthStepper
        The DOP853 truth; its step Function is called with ``dt = h`` from ``t = 0`` of
        each interval, exactly as the adaptive loop's first attempt of an interval.
    steps : int
        Intervals per call, N.
    controller : casadi.Function, optional
        ``(x, nu, gains) -> u`` on the truth state (exact feedback).
    name : str, optional
        Function name.
    forms : {"both", "vm", "c"}
        Which forms to build (:data:`FORMS`).

    Returns
    -------
    casadi.Function
        A StructuredFunction for ``forms="both"``, else the one form asked for.
        ``(x0[nx], nu[1,N], u_given[1,N], use_law[1,N], gains[2]) -> (X[nx,N], err[1,N],
        u[1,N])``: the state at the end of each interval, the step's scaled error norm
        (acceptable when finite and <= 1) and the control held over the interval (the
        controller's where ``use_law`` is non-zero, else ``u_given``).
    """
    steps = int(steps)
    f = truth.step_function()
    name = name or f"{f.name()}_{'fb' if controller is not None else 'given'}_x{steps}"
    names_in = ["x0", "nu", "u_given", "use_law", "gains"]
    names_out = ["X", "err", "u"]

    def build(form):
        step = form(f)
        x, nu = ca.MX.sym("x", truth.nx), ca.MX.sym("nu")
        u_given, use_law, gains = ca.MX.sym("u_given"), ca.MX.sym("use_law"), ca.MX.sym("gains", 2)
        u = u_given
        if controller is not None:
            u = ca.if_else(use_law, form(controller)(x, nu, gains), u_given)
        x_new, err = step(x, ca.vertcat(nu, u), truth.h)
        body = ca.Function(f"{name}_step", [x, nu, u_given, use_law, gains], [x_new, err, u])
        return _mapaccum(body, name, steps, 1, names_in, names_out, repeated=(4,))

    return _in_forms(build, forms)
