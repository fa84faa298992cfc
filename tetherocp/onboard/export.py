"""Standalone C99 export of the onboard filter, controller and models.

:func:`export_onboard` writes a self-contained directory that builds with any C99
compiler and nothing else (no Python, no CasADi runtime, no allocation)::

    onboard_kernels.c/.h   the CasADi-generated Functions (see below)
    onboard.h/.c           the API: a filter struct holding the estimate, its factor and
                           static work buffers sized by the generated SZ_* macros, and
                           onboard_init() / onboard_advance()
    onboard_data.h/.c      tables: initial estimate and factor, gains, the current law,
                           the controller's reference Fourier series, the reference orbit
                           at its nodes, the example's truth initial state and noise levels
    main.c                 example: ``./onboard [STEPS [SEED]]`` runs a built-in closed
                           loop (truth integrated by RK4 substeps in C, pseudo-random
                           sensor noise; exit status 1 if it diverges), ``--stdin``
                           reads lines ``nu y_1 ... y_ny has_y``, prints ``u`` per line
    Makefile               ``make`` builds ./onboard with -std=c99 -Wall -Wextra -Werror

Generated Functions (all with CasADi's calling convention ``f(arg, res, iw, w, mem)``):

``onboard_step``
    :func:`tetherocp.onboard.step.onboard_step_function`: filter update if a
    measurement is present, controller, filter predict.
``onboard_control``
    ``(x, nu, gains) -> u``: the controller alone (the reference law in open loop).
``onboard_predict``, ``onboard_update``
    The SR-UKF steps (``sqrtQ``/``sqrtR`` are inputs here).
``onboard_rhs``, ``onboard_measure``
    The filter model's dx/dν and sensor model ``(x, nu, u)``.
``onboard_truth_step``, ``onboard_truth_measure``
    The example's truth: RK4 over one filter step (``substeps`` stages) and its sensors.

With ``control.law = "nmpc"`` the control is the real-time iteration of
:mod:`tetherocp.nmpc`, beside the filter: ``onboard_step`` takes the control as an input
(:func:`tetherocp.onboard.step.onboard_nmpc_step_function`), there is no
``onboard_control``, and onboard.c decides it as the loop does: the update
(``onboard_update``), at the start of every control interval one SQP step from the shifted
previous solution (``onboard_nmpc_shift``, ``onboard_nmpc_rti``; a cold start from
``onboard_nmpc_guess`` iterates), the current held over the interval, then the prediction.
The QP solver in C is qrqp (CasADi generates it; HPIPM's interface is not generated),
whatever ``control.qp_solver`` the scenario's loop uses. The decision variables live in
the filter struct: still no allocation.

CasADi's generated functions take ``iw``, ``w`` and ``mem`` whether they use them or
not; to compile warning-free under ``-Wall -Wextra`` the export marks each unused
parameter with ``(void)name;`` (the only change made to CasADi's output).
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np

from tetherocp import progress
from tetherocp.codegen.forms import codegen_form
from tetherocp.onboard.step import onboard_nmpc_step_function, onboard_step_function
from tetherocp.problem import Problem, ProblemError, load_problem
from tetherocp.scenario import Scenario, load_scenario
from tetherocp.settings import read_toml

__all__ = ["OnboardExport", "export_onboard"]

#: RK4 stages per filter step of the example's truth model (C side). For the flexible
#: n = 8 tether, |lambda| h / 20 ~ 7e-3: local error ~ 1e-13 per step.
TRUTH_SUBSTEPS = 20

_KERNELS = "onboard_kernels"


@dataclass
class OnboardExport:
    """What :func:`export_onboard` wrote.

    Attributes
    ----------
    out_dir : pathlib.Path
        The directory.
    files : list of pathlib.Path
        Files written.
    scenario : Scenario
        The scenario exported (built from defaults for a problem file).
    nx, ny : int
        Filter state and measurement dimensions.
    work : dict
        ``{function name: (sz_arg, sz_res, sz_iw, sz_w)}`` of the generated Functions.
    """

    out_dir: Path
    files: list[Path]
    scenario: Scenario
    nx: int
    ny: int
    work: dict = field(default_factory=dict)


# ------------------------------------------------------------------------- scenario
def _scenario_for_problem(problem: Problem, tmp: Path) -> Scenario:
    """A scenario with default settings around ``problem``.

    Closed loop (``filtered``) when the problem's stored reference orbit exists
    (``../solutions/<name>.h5`` next to the problem file), open loop otherwise.
    """
    source = Path(problem.source)
    if source.is_file():
        problem_path = source.resolve()
    else:
        problem_path = tmp / "problem.toml"
        problem_path.write_text(problem.text, encoding="utf-8")
    lines = [f'name = "{problem.name}_onboard"', f'problem = "{problem_path.as_posix()}"']
    orbit = problem_path.parent.parent / "solutions" / f"{problem.name}.h5"
    if orbit.is_file():
        lines += [f'reference = "{orbit.resolve().as_posix()}"', "[truth]",
                  'initial = "reference"', "[control]", 'mode = "filtered"']
    path = tmp / "scenario.toml"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return load_scenario(path)


def _given_source(item, scenario: Scenario) -> str:
    """The file the caller named (a scenario's, or a problem's), for messages."""
    if isinstance(item, Scenario):
        return item.source
    if isinstance(item, Problem):
        return item.source
    path = Path(item)
    return str(path) if path.exists() else scenario.problem.source


def _as_scenario(item, tmp: Path) -> Scenario:
    """A Scenario from a Scenario, a Problem, or the path of either's TOML file."""
    if isinstance(item, Scenario):
        return item
    if isinstance(item, Problem):
        return _scenario_for_problem(item, tmp)
    path = Path(item)
    _, data = read_toml(path, "file")
    if "problem" in data:
        return load_scenario(path)
    return _scenario_for_problem(load_problem(path), tmp)


# ------------------------------------------------------------------------ functions
def _renamed(f: ca.Function, name: str) -> ca.Function:
    """``f`` under another name (an MX wrapper calling the form C is generated from)."""
    g = codegen_form(f)
    args = g.mx_in()
    return ca.Function(name, args, g.call(args), g.name_in(), g.name_out())


def _is_nmpc(exp) -> bool:
    return exp.mode == "filtered" and exp.scenario.control.law == "nmpc"


def _functions(exp, truth_substeps: int) -> list[ca.Function]:
    from tetherocp.models import rk4_step

    fm, tm = exp.filter_model, exp.truth_model
    nmpc = []
    if _is_nmpc(exp):
        step = codegen_form(onboard_nmpc_step_function(exp, name="onboard_step"))
        core = exp.controller.core
        # the real-time iteration with qrqp, whose C CasADi generates (whatever QP solver
        # the scenario's loop uses)
        nmpc = [_renamed(core.shift, "onboard_nmpc_shift"),
                _renamed(core.guess, "onboard_nmpc_guess"),
                _renamed(core.rti_function(), "onboard_nmpc_rti")]
        control = None  # the NMPC's decision is the three Functions above, in onboard.c
    else:
        step = codegen_form(onboard_step_function(exp, name="onboard_step"))
        if exp.controller is not None:
            control = _renamed(exp.controller.function, "onboard_control")
        else:
            x, nu, g = ca.SX.sym("x", fm.nx), ca.SX.sym("nu"), ca.SX.sym("gains", 2)
            control = ca.Function("onboard_control", [x, nu, g], [exp.reference_law(nu)],
                                  ["x", "nu", "gains"], ["u"])
    # one RK4 stage as an SX kernel, chained in MX: the C has one copy of the stage (an
    # inlined chain of 20 stages of the n = 8 model would be ~90,000 statements)
    stage = rk4_step(tm.rhs, substeps=1, name="onboard_truth_rk4")
    x, nu, u = ca.MX.sym("x", tm.nx), ca.MX.sym("nu"), ca.MX.sym("u")
    dt = exp.h / truth_substeps
    xk = x
    for j in range(truth_substeps):
        xk = stage(xk, nu + j * dt, u, dt)
    truth = ca.Function("onboard_truth_step", [x, nu, u], [xk], ["x", "nu", "u"], ["x_next"])
    return [f for f in (
        step,
        control,
        _renamed(exp.ukf.predict, "onboard_predict"),
        _renamed(exp.ukf.update, "onboard_update"),
        _renamed(fm.rhs, "onboard_rhs"),
        _renamed(fm.measure, "onboard_measure"),
        truth,
        _renamed(tm.measure, "onboard_truth_measure"),
        *nmpc,
    ) if f is not None]


# ---------------------------------------------------------------- source fix-ups
#: A function definition header on one line: (name, parameter list), ending in "{".
_DEF = re.compile(r"^(?:CASADI_SYMBOL_EXPORT\s+)?(?:static\s+)?[A-Za-z_][\w\s\*]*?\b(\w+)"
                  r"\(([^()]*)\)\s*\{\s*$")


def _used(name: str, body: list[str]) -> bool:
    """Whether ``name`` is used in a function body whatever the preprocessor keeps: outside
    every ``#if`` … ``#endif`` block, or in every branch of one (a block without ``#else``
    has an empty one). CasADi's qrqp uses some parameters only under ``#ifdef
    CASADI_SNPRINTF``, its ``fabs`` in both branches of a C99 test."""
    pattern = re.compile(rf"\b{re.escape(name)}\b")
    plain, depth, branches, has_else = [], 0, [], False
    for line in body:
        word = line.strip()
        if word.startswith("#if"):
            depth += 1
            if depth == 1:
                branches, has_else = [[]], False
            continue
        if depth == 1 and word.startswith(("#elif", "#else")):
            branches.append([])
            has_else = has_else or word.startswith("#else")
            continue
        if word.startswith("#endif"):
            depth -= 1
            if depth == 0 and has_else and all(
                    any(pattern.search(b) for b in branch) for branch in branches):
                return True
            continue
        if depth == 0:
            plain.append(line)
        else:
            branches[-1].append(line)
    return any(pattern.search(line) for line in plain)


def mark_unused_parameters(source: str) -> str:
    """Insert ``(void)p;`` for each parameter a function body of ``source`` never uses.

    Applies to multi-line function definitions whose header is one line ending in ``{``
    and whose body ends with ``}`` in column 0 (how CasADi writes them). A parameter used
    only inside preprocessor conditionals counts as unused.

    Parameters
    ----------
    source : str
        C source.

    Returns
    -------
    str
        The source with the markers added.
    """
    lines = source.split("\n")
    out = []
    i = 0
    while i < len(lines):
        # a header on one line, or continued on the next (CasADi's QP helpers)
        head = 1
        m = _DEF.match(lines[i])
        if m is None and i + 1 < len(lines) and not lines[i].rstrip().endswith(";"):
            m = _DEF.match(lines[i].rstrip() + " " + lines[i + 1].strip())
            head = 2
        if not m or m.group(2).strip() in ("", "void"):
            out.append(lines[i])
            i += 1
            continue
        start = i + head
        end = start
        while end < len(lines) and lines[end] != "}":
            end += 1
        body = lines[start:end]
        names = [re.findall(r"\w+", p)[-1] for p in m.group(2).split(",") if p.strip()]
        unused = [n for n in names if not _used(n, body)]
        out.extend(lines[i:start])
        if unused:
            out.append("  " + " ".join(f"(void){n};" for n in unused))
        out.extend(lines[start:end + 1])
        i = end + 1
    return "\n".join(out)


# ------------------------------------------------------------------------ C writers
def _c_array(name: str, values, ctype: str = "casadi_real", per_line: int = 4) -> str:
    vals = np.asarray(values, dtype=float).ravel(order="F")
    if vals.size == 0:
        vals = np.zeros(1)
    items = [repr(float(v)) if np.isfinite(v) else "0.0" for v in vals]
    rows = [", ".join(items[k:k + per_line]) for k in range(0, len(items), per_line)]
    return f"const {ctype} {name}[{vals.size}] = {{\n  " + ",\n  ".join(rows) + "\n};\n"


def _nmpc_macros(exp) -> str:
    """The NMPC's constants in onboard.h (nothing without one)."""
    if not _is_nmpc(exp):
        return ""
    from tetherocp.nmpc import COLD_ITERATIONS, COLD_TOLERANCE

    core, ctrl = exp.controller.core, exp.controller
    lo, hi = core.limits
    c_bound = (lambda v: repr(float(v)) if np.isfinite(v) else  # noqa: E731
               ("HUGE_VAL" if v > 0 else "(-HUGE_VAL)"))
    return f"""
/* Model predictive control of the current (real-time iteration, qrqp): the decision
 * variables w = [x_0, v_0, ..., x_N] of ONBOARD_NMPC_NW values carried between intervals. */
#define ONBOARD_NMPC 1
#define ONBOARD_NMPC_NX {core.nx}        /* the NMPC model's state dimension */
#define ONBOARD_NMPC_NW {core.nw}        /* decision variables */
#define ONBOARD_NMPC_INTERVAL {ctrl.interval_steps}  /* filter steps per control interval */
#define ONBOARD_NMPC_DNU {core.dnu!r}  /* control interval in true anomaly, rad */
#define ONBOARD_NMPC_COLD_ITERATIONS {COLD_ITERATIONS}  /* SQP steps of a cold start at most */
#define ONBOARD_NMPC_COLD_TOLERANCE {COLD_TOLERANCE!r}   /* ... stopping below this step */
#define ONBOARD_FEEDBACK_STEP {exp.feedback_step}  /* first step of the feedback */
#define ONBOARD_U_MIN {c_bound(lo)}      /* the tether's current limits */
#define ONBOARD_U_MAX {c_bound(hi)}
"""


def _nmpc_fields(exp) -> str:
    if not _is_nmpc(exp):
        return ""
    return """  casadi_real innovation[ONBOARD_NY];
  casadi_real Sy[ONBOARD_NY * ONBOARD_NY];
  casadi_real mpc_w[ONBOARD_NMPC_NW];      /* the NMPC's last solution */
  casadi_real mpc_try[ONBOARD_NMPC_NW];
  casadi_real mpc_next[ONBOARD_NMPC_NW];
  casadi_real mpc_nu;                      /* true anomaly of its first interval */
  casadi_real u_hold;                      /* its offset from the law, held */
  int has_w, has_u;
  long k;                                  /* steps advanced */
"""


def _nmpc_advance_note(exp) -> str:
    if not _is_nmpc(exp):
        return ""
    return ("\n * The control: the reference law before ONBOARD_FEEDBACK_STEP, then the NMPC's "
            "decision\n * at every ONBOARD_NMPC_INTERVAL-th step (from the updated estimate), "
            "held in between.")


def _header(exp, fns) -> str:
    sc = exp.scenario
    nx, ny = exp.ukf.nx, exp.ukf.ny
    sizes = []
    for kind in ("ARG", "RES", "IW", "W"):
        terms = " ".join(f"ONBOARD_MAX({f.name()}_SZ_{kind}," for f in fns)
        sizes.append(f"#define ONBOARD_SZ_{kind} ONBOARD_MAX({terms} 1{')' * len(fns)}, 1)")
    unit = "eps (dimensionless)" if exp.filter_model.kind == "dumbbell" else "A"
    return f"""/* Onboard estimation and control of an electrodynamic tether: public API.
 * Generated by tetherocp from scenario "{sc.name}" (problem "{sc.problem.name}").
 * Filter model: {exp.filter_model.kind}, n = {exp.filter_model.n}; control mode: {exp.mode}.
 * States (order [theta_1..n, phi_1..n, then their rates]), rad and rad per unit true anomaly;
 * controls in {unit}; matrices column-major, factors lower-triangular (P = S S^T). */
#ifndef TETHEROCP_ONBOARD_H
#define TETHEROCP_ONBOARD_H

#include "{_KERNELS}.h"

#define ONBOARD_NX {nx}            /* filter state dimension */
#define ONBOARD_NY {ny}            /* measurement dimension */
#define ONBOARD_NX_TRUTH {exp.truth_model.nx}      /* example truth state dimension */
#define ONBOARD_STEP_S {sc['filter']['step_s']!r}      /* filter step, s */
#define ONBOARD_STEP_NU {exp.h!r}  /* filter step in true anomaly, rad */
#define ONBOARD_MEASURE_EVERY {exp.measure_every}  /* filter steps between measurements */
#define ONBOARD_STEPS {exp.steps}  /* steps of the scenario's run */
{_nmpc_macros(exp)}
/* Work-space sizes of the generated functions (CasADi's SZ_* macros); no function
 * allocates: all memory is in the onboard_filter struct, owned by the caller. */
#define ONBOARD_MAX(a, b) ((a) > (b) ? (a) : (b))
{chr(10).join(sizes)}

typedef struct {{
  casadi_real x[ONBOARD_NX];               /* estimate after the last advance */
  casadi_real S[ONBOARD_NX * ONBOARD_NX];  /* its covariance factor */
  casadi_real x_upd[ONBOARD_NX];           /* estimate the control was computed from */
  casadi_real u_prev;                      /* control applied during the last step */
  casadi_real gains[2];                    /* k1, k2 */
  int ok_update, ok_predict;               /* 0: a factorisation fallback was taken */
  /* scratch */
  casadi_real x_next[ONBOARD_NX];
  casadi_real S_next[ONBOARD_NX * ONBOARD_NX];
  casadi_real S_upd[ONBOARD_NX * ONBOARD_NX];
  casadi_real y[ONBOARD_NY];
{_nmpc_fields(exp)}  const casadi_real* arg[ONBOARD_SZ_ARG];
  casadi_real* res[ONBOARD_SZ_RES];
  casadi_int iw[ONBOARD_SZ_IW];
  casadi_real w[ONBOARD_SZ_W];
}} onboard_filter;

/* Initial estimate, factor, gains and u_prev = u_ref(0) of the exported scenario. */
void onboard_init(onboard_filter* f);

/* One filter step at true anomaly nu (rad): fuse y (ONBOARD_NY values) if has_y, compute
 * the control *u, predict to nu + ONBOARD_STEP_NU with it. Returns 0, or 1 when the
 * generated function reports an error.{_nmpc_advance_note(exp)} */
int onboard_advance(onboard_filter* f, casadi_real nu, const casadi_real* y, int has_y,
                    casadi_real* u);

/* 0 when the work-space macros cover what every generated function asks for. */
int onboard_check_work(void);

#endif
"""


_NMPC_ADVANCE = """
/* The NMPC's decision from the updated estimate at nu: the previous solution shifted one
 * interval (or, without one that ends here, the prediction under the reference law and
 * up to ONBOARD_NMPC_COLD_ITERATIONS steps), then one SQP step; the decision is w's u_0,
 * the current's offset from the reference law over the interval. */
static int nmpc_decide(onboard_filter* f, casadi_real nu) {
  casadi_real u0 = 0.0, ok = 0.0, change, e;
  casadi_real scale = fabs(nu) > 1.0 ? fabs(nu) : 1.0;
  int i, j, iterations = 1;
  if (f->has_w && fabs(nu - f->mpc_nu - ONBOARD_NMPC_DNU) <= 1e-9 * scale) {
    f->arg[0] = f->mpc_w;
    f->arg[1] = &nu;
    f->res[0] = f->mpc_try;
    if (onboard_nmpc_shift(f->arg, f->res, f->iw, f->w, 0)) return 1;
  } else {
    f->arg[0] = f->x_upd;
    f->arg[1] = &nu;
    f->res[0] = f->mpc_try;
    if (onboard_nmpc_guess(f->arg, f->res, f->iw, f->w, 0)) return 1;
    iterations = ONBOARD_NMPC_COLD_ITERATIONS;
  }
  for (i = 0; i < iterations; ++i) {
    f->arg[0] = f->mpc_try;
    f->arg[1] = f->x_upd;
    f->arg[2] = &nu;
    f->res[0] = f->mpc_next;
    f->res[1] = &u0;
    f->res[2] = &ok;
    if (onboard_nmpc_rti(f->arg, f->res, f->iw, f->w, 0)) return 1;
    change = 0.0;
    for (j = 0; j < ONBOARD_NMPC_NW; ++j) {
      e = fabs(f->mpc_next[j] - f->mpc_try[j]);
      if (!(e <= change)) change = e; /* a NaN step never counts as converged */
    }
    memcpy(f->mpc_try, f->mpc_next, sizeof f->mpc_try);
    if (change <= ONBOARD_NMPC_COLD_TOLERANCE) break;
  }
  memcpy(f->mpc_w, f->mpc_try, sizeof f->mpc_w);
  f->mpc_nu = nu;
  f->has_w = 1;
  f->u_hold = f->mpc_w[ONBOARD_NMPC_NX]; /* the offset from the reference law */
  f->has_u = 1;
  return 0;
}

int onboard_advance(onboard_filter* f, casadi_real nu, const casadi_real* y, int has_y,
                    casadi_real* u) {
  casadi_real none = 0.0, ok_u = 1.0, ok_p = 1.0, ok_none = 1.0, u_new, u_out = 0.0, p[2];
  int i, j;
  for (i = 0; i < ONBOARD_NY; ++i) f->y[i] = (has_y && y) ? y[i] : 0.0;
  /* 1. the measurement update */
  if (has_y) {
    p[0] = nu;
    p[1] = f->u_prev;
    f->arg[0] = f->x;
    f->arg[1] = f->S;
    f->arg[2] = f->y;
    f->arg[3] = p;
    f->arg[4] = onboard_sqrt_r;
    f->res[0] = f->x_upd;
    f->res[1] = f->S_upd;
    f->res[2] = &ok_u;
    f->res[3] = f->innovation;
    f->res[4] = f->Sy;
    if (onboard_update(f->arg, f->res, f->iw, f->w, 0)) return 1;
    for (j = 0; j < ONBOARD_NX; ++j) /* the factor is lower-triangular */
      for (i = 0; i < j; ++i) f->S_upd[i + j * ONBOARD_NX] = 0.0;
  } else {
    memcpy(f->x_upd, f->x, sizeof f->x_upd);
    memcpy(f->S_upd, f->S, sizeof f->S_upd);
  }
  /* 2. the control */
  if (f->k >= ONBOARD_FEEDBACK_STEP && f->k % ONBOARD_NMPC_INTERVAL == 0) {
    if (nmpc_decide(f, nu)) return 1;
  }
  u_new = onboard_u_ref(nu);
  if (f->k >= ONBOARD_FEEDBACK_STEP && f->has_u) {
    /* the decision is the offset from the law, held; the QP's round-off may leave the
     * sum a few ulps outside the limits */
    u_new = u_new + f->u_hold;
    u_new = u_new < ONBOARD_U_MIN ? ONBOARD_U_MIN : (u_new > ONBOARD_U_MAX ? ONBOARD_U_MAX : u_new);
  }
  /* 3. the prediction with it (the filter step, its update already done) */
  f->arg[0] = f->x_upd;
  f->arg[1] = f->S_upd;
  f->arg[2] = f->y;
  f->arg[3] = &none;
  f->arg[4] = &nu;
  f->arg[5] = &f->u_prev;
  f->arg[6] = &u_new;
  f->res[0] = f->x_next;
  f->res[1] = f->S_next;
  f->res[2] = &u_out;
  f->res[3] = 0;
  f->res[4] = 0;
  f->res[5] = &ok_none;
  f->res[6] = &ok_p;
  if (onboard_step(f->arg, f->res, f->iw, f->w, 0)) return 1;
  memcpy(f->x, f->x_next, sizeof f->x);
  memcpy(f->S, f->S_next, sizeof f->S);
  f->u_prev = u_new;
  f->ok_update = ok_u != 0.0;
  f->ok_predict = ok_p != 0.0;
  f->k += 1;
  if (u) *u = u_new;
  return 0;
}
"""

_ADVANCE = """
int onboard_advance(onboard_filter* f, casadi_real nu, const casadi_real* y, int has_y,
                    casadi_real* u) {
  casadi_real flag = has_y ? 1.0 : 0.0, ok_u = 1.0, ok_p = 1.0, u_new = 0.0;
  int k;
  for (k = 0; k < ONBOARD_NY; ++k) f->y[k] = (has_y && y) ? y[k] : 0.0;
  f->arg[0] = f->x;
  f->arg[1] = f->S;
  f->arg[2] = f->y;
  f->arg[3] = &flag;
  f->arg[4] = &nu;
  f->arg[5] = &f->u_prev;
  f->arg[6] = f->gains;
  f->res[0] = f->x_next;
  f->res[1] = f->S_next;
  f->res[2] = &u_new;
  f->res[3] = f->x_upd;
  f->res[4] = f->S_upd;
  f->res[5] = &ok_u;
  f->res[6] = &ok_p;
  if (onboard_step(f->arg, f->res, f->iw, f->w, 0)) return 1;
  memcpy(f->x, f->x_next, sizeof f->x);
  memcpy(f->S, f->S_next, sizeof f->S);
  f->u_prev = u_new;
  f->ok_update = ok_u != 0.0;
  f->ok_predict = ok_p != 0.0;
  if (u) *u = u_new;
  return 0;
}
"""


def _api_source(fns, nmpc: bool = False) -> str:
    checks = "\n".join(
        f"  if ({f.name()}_work(&a, &r, &i, &w)) return 1;\n"
        f"  if (a > ONBOARD_SZ_ARG || r > ONBOARD_SZ_RES || i > ONBOARD_SZ_IW || "
        f"w > ONBOARD_SZ_W) return 1;" for f in fns)
    init_nmpc = "  f->has_w = f->has_u = 0;\n  f->k = 0;\n  f->mpc_nu = f->u_hold = 0.0;\n" \
        if nmpc else ""
    includes = "#include <math.h>\n#include <string.h>\n" if nmpc else "#include <string.h>\n"
    advance = _NMPC_ADVANCE if nmpc else _ADVANCE
    return f"""/* Onboard API: see onboard.h. Generated by tetherocp. */
{includes}
#include "onboard.h"
#include "onboard_data.h"

void onboard_init(onboard_filter* f) {{
  memcpy(f->x, onboard_x0, sizeof f->x);
  memcpy(f->S, onboard_S0, sizeof f->S);
  memcpy(f->x_upd, onboard_x0, sizeof f->x_upd);
  memcpy(f->gains, onboard_gains, sizeof f->gains);
  f->u_prev = onboard_u_ref(0.0);
  f->ok_update = f->ok_predict = 1;
{init_nmpc}}}
{advance}
int onboard_check_work(void) {{
  casadi_int a, r, i, w;
{checks}
  return 0;
}}
"""


def _control_unit(exp) -> str:
    return "eps" if exp.filter_model.kind == "dumbbell" else "A"


def _columns(exp) -> str:
    """The header of the built-in loop's output: step, nu, u, the first state of the truth
    and of the estimate, each named with its unit."""
    first_truth, first_filter = exp.truth_model.state_names[0], exp.filter_model.state_names[0]
    return (f"step nu_rad u_{_control_unit(exp)} {first_truth}_truth_rad "
            f"{first_filter}_estimate_rad")


def _data(exp) -> tuple[str, str]:
    law = exp.scenario.problem.current
    ref = exp.reference
    ctrl = exp.controller
    parts = [
        "/* Tables of the exported scenario. Generated by tetherocp. */",
        '#include <math.h>\n\n#include "onboard_data.h"\n',
        "/* initial estimate and covariance factor (column-major) */",
        _c_array("onboard_x0", exp.x_est0),
        _c_array("onboard_S0", exp.s0),
        "/* feedback gains k1, k2 */",
        _c_array("onboard_gains", exp.gains),
        "/* example only: truth initial state, sensor noise standard deviations */",
        _c_array("onboard_truth_x0", exp.x_true0),
        _c_array("onboard_sensor_std", np.diag(exp.sqrt_r)),
        f"/* current law u_ref = mean + amplitude sin(harmonic nu) */\n"
        f"const casadi_real onboard_u_ref_mean = {law.mean!r};\n"
        f"const casadi_real onboard_u_ref_amplitude = {law.amplitude!r};\n"
        f"const int onboard_u_ref_harmonic = {int(law.harmonic)};\n",
    ]
    header = [
        "/* Tables of the exported scenario (see onboard_data.c). Generated by tetherocp. */",
        "#ifndef TETHEROCP_ONBOARD_DATA_H\n#define TETHEROCP_ONBOARD_DATA_H\n",
        f'#include "{_KERNELS}.h"\n',
        f"extern const casadi_real onboard_x0[{exp.ukf.nx}];",
        f"extern const casadi_real onboard_S0[{exp.ukf.nx ** 2}];",
        "extern const casadi_real onboard_gains[2];",
        f"extern const casadi_real onboard_truth_x0[{exp.truth_model.nx}];",
        f"extern const casadi_real onboard_sensor_std[{exp.ukf.ny}];",
        "extern const casadi_real onboard_u_ref_mean, onboard_u_ref_amplitude;",
        "extern const int onboard_u_ref_harmonic;",
        "/* what ./onboard prints: the columns of the built-in loop, the current's unit */",
        f'#define ONBOARD_COLUMNS "{_columns(exp)}"',
        f'#define ONBOARD_CONTROL_UNIT "{_control_unit(exp)}"',
    ]
    if _is_nmpc(exp):
        parts += ["/* measurement-noise root the update is given (column-major) */",
                  _c_array("onboard_sqrt_r", exp.sqrt_r)]
        header += [f"extern const casadi_real onboard_sqrt_r[{exp.sqrt_r.size}];"]
    elif ctrl is not None:
        e, t = ctrl.reference.libration, ctrl.reference.tangent
        parts += [
            "/* controller reference terms: Fourier series a_0 + sum_k a_k cos k nu + b_k sin k nu\n"
            " * of E_ref (libration) and of the tangent energy-rate term (the controller has\n"
            " * them built in; the tables are for monitoring) */",
            f"const int onboard_eref_harmonics = {e.harmonics};",
            _c_array("onboard_eref_a", e.a), _c_array("onboard_eref_b", e.b),
            f"const int onboard_etan_harmonics = {t.harmonics};",
            _c_array("onboard_etan_a", t.a), _c_array("onboard_etan_b", t.b),
        ]
        header += [
            "#define ONBOARD_HAS_REFERENCE_SERIES 1",
            "extern const int onboard_eref_harmonics, onboard_etan_harmonics;",
            f"extern const casadi_real onboard_eref_a[{e.a.size}], onboard_eref_b[{e.b.size}];",
            f"extern const casadi_real onboard_etan_a[{t.a.size}], onboard_etan_b[{t.b.size}];",
        ]
    if ref is not None:
        parts += [
            "/* reference periodic orbit at its collocation nodes: nu (rad) and states\n"
            " * (row k = node k, ONBOARD reference model's state layout) */",
            f"const int onboard_reference_nodes = {ref.nu.size};",
            f"const int onboard_reference_nx = {ref.x.shape[1]};",
            _c_array("onboard_reference_nu", ref.nu),
            _c_array("onboard_reference_x", ref.x.T),  # column-major of x.T = row-major x
        ]
        header += [
            "#define ONBOARD_HAS_REFERENCE_ORBIT 1",
            "extern const int onboard_reference_nodes, onboard_reference_nx;",
            f"extern const casadi_real onboard_reference_nu[{ref.nu.size}];",
            f"extern const casadi_real onboard_reference_x[{ref.x.size}];",
        ]
    parts.append("""casadi_real onboard_fourier(const casadi_real* a, const casadi_real* b, int harmonics,
                            casadi_real nu) {
  casadi_real s = a[0];
  int k;
  for (k = 1; k <= harmonics; ++k) s += a[k] * cos(k * nu) + b[k] * sin(k * nu);
  return s;
}

casadi_real onboard_u_ref(casadi_real nu) {
  return onboard_u_ref_mean + onboard_u_ref_amplitude * sin(onboard_u_ref_harmonic * nu);
}
""")
    header += [
        "",
        "/* a[0] + sum_{k=1..harmonics} a[k] cos(k nu) + b[k] sin(k nu) */",
        "casadi_real onboard_fourier(const casadi_real* a, const casadi_real* b, int harmonics,",
        "                            casadi_real nu);",
        "/* the reference current law u_ref(nu) */",
        "casadi_real onboard_u_ref(casadi_real nu);",
        "\n#endif\n",
    ]
    return "\n".join(parts), "\n".join(header)


_MAIN = r"""/* Example closed loop with the exported onboard filter and controller.
 *
 *   ./onboard [STEPS [SEED]]  built-in closed loop: the truth model integrated by RK4
 *                       substeps (onboard_truth_step), its sensors plus Gaussian
 *                       pseudo-noise (SEED) every ONBOARD_MEASURE_EVERY steps; prints a
 *                       header line "# " ONBOARD_COLUMNS, then one line per
 *                       measurement: step, nu (rad), u, first truth and estimate
 *                       states; exit status 1 if the loop diverges
 *   ./onboard --stdin   reads lines "nu y_1 ... y_NY has_y" and prints the control u
 *                       computed at each line (then predicts to the next step)
 *   ./onboard --help    says this
 *
 * Generated by tetherocp. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "onboard.h"
#include "onboard_data.h"

static onboard_filter filter; /* static: the work space may be large for a stack */

static int run_stdin(void) {
  casadi_real nu, y[ONBOARD_NY], flag, u;
  int k;
  onboard_init(&filter);
  while (scanf("%lf", &nu) == 1) {
    for (k = 0; k < ONBOARD_NY; ++k) {
      if (scanf("%lf", &y[k]) != 1) {
        fprintf(stderr, "onboard: expected %d measurements after nu\n", ONBOARD_NY);
        return 2;
      }
    }
    if (scanf("%lf", &flag) != 1) {
      fprintf(stderr, "onboard: expected has_y at the end of the line\n");
      return 2;
    }
    if (onboard_advance(&filter, nu, y, flag != 0.0, &u)) return 1;
    printf("%.17g\n", u);
  }
  return 0;
}

/* xorshift64* and Box-Muller: reproducible noise without a library */
static unsigned long long rng_state = 0x9E3779B97F4A7C15ULL;

static double uniform01(void) {
  rng_state ^= rng_state >> 12;
  rng_state ^= rng_state << 25;
  rng_state ^= rng_state >> 27;
  return ((rng_state * 0x2545F4914F6CDD1DULL) >> 11) * (1.0 / 9007199254740992.0);
}

static double gaussian(void) {
  double u1 = uniform01(), u2 = uniform01();
  if (u1 < 1e-300) u1 = 1e-300;
  return sqrt(-2.0 * log(u1)) * cos(6.283185307179586 * u2);
}

static int run_builtin(long steps) {
  static casadi_real x_true[ONBOARD_NX_TRUTH], x_next[ONBOARD_NX_TRUTH];
  static const casadi_real* arg[ONBOARD_SZ_ARG];
  static casadi_real* res[ONBOARD_SZ_RES];
  static casadi_int iw[ONBOARD_SZ_IW];
  static casadi_real w[ONBOARD_SZ_W];
  casadi_real y[ONBOARD_NY], nu, u, u_prev;
  long k;
  int i;
  onboard_init(&filter);
  memcpy(x_true, onboard_truth_x0, sizeof x_true);
  u_prev = filter.u_prev;
  printf("# %s\n", ONBOARD_COLUMNS); /* a comment line for loadtxt, gnuplot and people */
  for (k = 0; k <= steps; ++k) {
    int has_y = (k % ONBOARD_MEASURE_EVERY) == 0;
    nu = k * ONBOARD_STEP_NU;
    if (has_y) {
      arg[0] = x_true;
      arg[1] = &nu;
      arg[2] = &u_prev;
      res[0] = y;
      if (onboard_truth_measure(arg, res, iw, w, 0)) return 1;
      for (i = 0; i < ONBOARD_NY; ++i) y[i] += onboard_sensor_std[i] * gaussian();
    }
    if (onboard_advance(&filter, nu, y, has_y, &u)) return 1;
    if (!(fabs(u) < HUGE_VAL) || !(fabs(x_true[0]) < HUGE_VAL)) {
      fprintf(stderr, "onboard: the closed loop diverged at step %ld (u = %g)\n", k, u);
      return 1;
    }
    if (has_y) {
      printf("%ld %.6f %.9g %.9g %.9g\n", k, nu, u, x_true[0], filter.x_upd[0]);
    }
    if (k == steps) break;
    arg[0] = x_true;
    arg[1] = &nu;
    arg[2] = &u;
    res[0] = x_next;
    if (onboard_truth_step(arg, res, iw, w, 0)) return 1;
    memcpy(x_true, x_next, sizeof x_true);
    u_prev = u;
  }
  return 0;
}

static void usage(FILE* out) {
  fprintf(out,
          "usage: onboard [STEPS [SEED]] | --stdin | --help\n"
          "\n"
          "The exported filter and energy-rate controller (tetherocp codegen --onboard).\n"
          "\n"
          "  onboard [STEPS [SEED]]  run the built-in closed loop for STEPS filter steps\n"
          "                          (default %ld, one step = %g rad of true anomaly) against\n"
          "                          an RK4 truth model with sensor noise drawn from SEED;\n"
          "                          prints a header line, then a line per measurement\n"
          "                          (every %d steps):\n"
          "                            %s\n"
          "  onboard --stdin         read lines \"nu y_1 ... y_%d has_y\" (nu in rad; y in\n"
          "                          N for tensions and m for GPS; has_y 1 when the line\n"
          "                          holds a measurement, else 0) and print the current\n"
          "                          u (%s) to apply from each line on\n"
          "  onboard --help          this text\n"
          "\n"
          "exit status: 0 done, 1 the loop diverged or a kernel failed, 2 bad input\n",
          (long)ONBOARD_STEPS, (double)ONBOARD_STEP_NU, (int)ONBOARD_MEASURE_EVERY,
          ONBOARD_COLUMNS, (int)ONBOARD_NY, ONBOARD_CONTROL_UNIT);
}

/* A non-negative integer argument, or -1 when the text is not one. */
static long long count_arg(const char* text) {
  char* end = NULL;
  long long v;
  if (text[0] == '\0' || text[0] == '-') return -1;
  v = strtoll(text, &end, 10);
  return (*end == '\0' && v >= 0) ? v : -1;
}

int main(int argc, char** argv) {
  long long steps = (long long)ONBOARD_STEPS, seed = -1;
  if (onboard_check_work()) {
    fprintf(stderr, "onboard: work-space macros too small for the generated functions\n");
    return 1;
  }
  if (argc > 1 && (strcmp(argv[1], "--help") == 0 || strcmp(argv[1], "-h") == 0)) {
    usage(stdout);
    return 0;
  }
  if (argc > 1 && strcmp(argv[1], "--stdin") == 0) return run_stdin();
  if (argc > 3 || (argc > 1 && (steps = count_arg(argv[1])) < 0) ||
      (argc > 2 && (seed = count_arg(argv[2])) < 0)) {
    fprintf(stderr, "onboard: bad arguments\n");
    usage(stderr);
    return 2;
  }
  if (seed >= 0) rng_state = 0x9E3779B97F4A7C15ULL ^ (unsigned long long)seed;
  if (rng_state == 0) rng_state = 1; /* xorshift needs a non-zero state */
  return run_builtin((long)steps);
}
"""

_MAKEFILE = """# Builds the onboard example. Generated by tetherocp.
CC ?= cc
CFLAGS ?= -std=c99 -O2 -Wall -Wextra -Werror
LDLIBS = -lm
SOURCES = main.c onboard.c onboard_data.c onboard_kernels.c

onboard: $(SOURCES) onboard.h onboard_data.h onboard_kernels.h
\t$(CC) $(CFLAGS) -o $@ $(SOURCES) $(LDLIBS)

clean:
\trm -f onboard

.PHONY: clean
"""


#: The files an export writes into its folder (checked before the export starts).
FILES = (f"{_KERNELS}.c", f"{_KERNELS}.h", "onboard.h", "onboard.c", "onboard_data.h",
         "onboard_data.c", "main.c", "Makefile")


def export_onboard(scenario_or_problem, out_dir, truth_substeps: int = TRUTH_SUBSTEPS,
                   reference=None) -> OnboardExport:
    """Write the standalone C99 onboard package (see the module notes).

    Parameters
    ----------
    scenario_or_problem : Scenario, Problem, str or pathlib.Path
        A scenario, or a problem (then default filter and sensor settings; closed loop
        when the problem's reference orbit ``../solutions/<name>.h5`` exists, else open
        loop), or the path of either's TOML file.
    out_dir : str or pathlib.Path
        Output directory (created if missing; files in it are replaced).
    truth_substeps : int
        RK4 stages per filter step of the example's truth model.
    reference : PeriodicOrbit, optional
        The reference orbit if already loaded.

    Returns
    -------
    OnboardExport

    Raises
    ------
    tetherocp.problem.ProblemError
        For an unreadable or invalid file, a missing reference orbit, a scenario whose
        control mode needs the truth (``exact``), or a ``fourier`` current law.
    tetherocp.io.OutputWriteError
        When the files cannot be written (full disk, quota, I/O error); none of the files
        already in ``out_dir`` is then replaced.
    """
    from tetherocp.simulation import build_experiment

    out = Path(out_dir)
    with tempfile.TemporaryDirectory(prefix="tetherocp-onboard-") as tmpname:
        tmp = Path(tmpname)
        scenario = _as_scenario(scenario_or_problem, tmp)
        # A problem is wrapped in a scenario written to the temporary folder: messages name
        # the file the caller gave, never that one.
        where = _given_source(scenario_or_problem, scenario)
        if scenario.problem.current.is_fourier:
            # onboard_data.c tabulates only mean + amplitude sin(harmonic nu): refuse rather
            # than export a law without its Fourier terms.
            raise ProblemError(f"{where}: current.law = 'fourier' cannot be exported onboard "
                               "(the C tables hold only the constant and harmonic laws)")
        with progress.task(f"{scenario.name}: building the filter, controller and models"):
            exp = build_experiment(scenario, reference)
        if exp.mode == "exact":
            raise ProblemError(f"{where}: control.mode = 'exact' feeds back the truth; an "
                               "onboard export needs 'filtered' or 'open'")
        if not exp.scenario.filter.enabled:
            raise ProblemError(f"{where}: filter.enabled = false; the onboard export is the "
                               "filter and controller")
        with progress.task(f"{scenario.name}: generating the onboard C (filter n = "
                           f"{exp.filter_model.n}, controller, truth example)"):
            fns = _functions(exp, int(truth_substeps))
            gen = ca.CodeGenerator(_KERNELS, {"with_header": True, "casadi_real": "double",
                                              "with_mem": False, "main": False})
            for f in fns:
                gen.add(f)
            gen.generate(str(tmp) + os.sep)
        kernels_c = mark_unused_parameters((tmp / f"{_KERNELS}.c").read_text())
        kernels_h = (tmp / f"{_KERNELS}.h").read_text()
        if "#error" in kernels_c:
            raise ProblemError(f"{scenario.source}: CasADi cannot generate C for this scenario")
    from tetherocp.io import OutputWriteError, atomic_write_files, write_error

    created = not out.exists()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise write_error(out, exc) from None
    data_c, data_h = _data(exp)
    texts = {
        out / f"{_KERNELS}.c": kernels_c,
        out / f"{_KERNELS}.h": "#ifndef TETHEROCP_ONBOARD_KERNELS_H\n"
                               "#define TETHEROCP_ONBOARD_KERNELS_H\n" + kernels_h + "#endif\n",
        out / "onboard.h": _header(exp, fns),
        out / "onboard.c": _api_source(fns, _is_nmpc(exp)),
        out / "onboard_data.h": data_h,
        out / "onboard_data.c": data_c,
        out / "main.c": _MAIN,
        out / "Makefile": _MAKEFILE,
    }
    # All or nothing: the package is one program, and a full disk must not leave new
    # kernels beside an old API.
    try:
        files = atomic_write_files(texts)
    except OutputWriteError:
        if created:
            with contextlib.suppress(OSError):
                out.rmdir()  # the folder made for the export, left empty
        raise
    work = {f.name(): (f.sz_arg(), f.sz_res(), f.sz_iw(), f.sz_w()) for f in fns}
    shutil.rmtree(out / "__pycache__", ignore_errors=True)
    return OnboardExport(out_dir=out, files=files, scenario=exp.scenario, nx=exp.ukf.nx,
                         ny=exp.ukf.ny, work=work)
