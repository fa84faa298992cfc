"""The suite's numerical contract, carried out in one place (docs/testing.rst, "Numerical contract").

* **One machine, one build**: the same inputs give the same bits, in one process or in
  two. :func:`assert_same_bits` compares those, and only those.
* **Between back ends, machines and recorded references**: glibc's libm and OpenBLAS pick
  their code paths per processor at run time (FMA or not, vector width), so the last bits
  differ. Results agree within tolerances derived from the arithmetic:

  - :func:`assert_step_close` for one step of a kernel or a solver: relative
    :data:`STEP_RTOL` with an absolute floor of the same size times the quantity's scale;
  - :func:`assert_run_close` for a whole run: the per-step bound accumulated step by step
    and amplified by the run's own growth factor (1 in a stable closed loop; the largest
    Floquet multiplier per orbit in an unstable open loop), compared only where that bound
    stays small; a diverged run by its divergence event;
  - :func:`assert_converged_close` for converged solutions (orbits, multipliers, optima):
    the bound is the solver's tolerance times the problem's conditioning, stated by the
    caller with its reason.

A failure of these tolerances is a real change of the numbers, not round-off: the bounds
are orders of magnitude above what libm and BLAS can move, and orders below what a changed
equation, setting or seed moves. To change a recorded reference on purpose, re-record it
(``tests/data/make_loop_reference.py``; ``make solutions`` for ``solutions/``) and say why
in the commit.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping

import numpy as np

#: Relative bound on one step of a kernel or solver, and the absolute floor's factor on the
#: quantity's scale. One step is a chain of at most ~10^4 roundings (an RK4 step of the
#: n = 8 model is ~8,000 operations; a sigma-point QR of 32 x 96 similar), each of relative
#: size u = 2^-53 = 1.1e-16, and libm's code paths differ by at most one ulp per call. A
#: random-walk accumulation gives ~sqrt(10^4) u = 1e-14; the worst case 10^4 u = 1e-12.
#: Kernels with cancellation (an innovation y - h(x) where |y| / sigma_y ~ 10^3, a
#: difference of nearby angles) carry that worst case too, which is why it is not smaller.
STEP_RTOL = 1e-12

#: Largest accumulated relative bound at which a run is still compared: beyond it the
#: perturbation is no longer small (the linearisation behind the growth factor fails), so an
#: unstable open loop is compared only over the part of the run where it stays below this.
RUN_CAP = 1e-6

#: A float in a message (``nu = 0.000235049``, ``u = -2.946e+11``): divergence reasons
#: quote the state they stopped at, which moves with round-off like any other number.
_NUMBER = re.compile(r"[-+]?(?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?")


def _columns_scale(want: np.ndarray) -> np.ndarray:
    """Per-column scale of ``want`` (max |value| over samples), floored by the array's."""
    w = np.abs(np.where(np.isfinite(want), want, 0.0))
    if w.ndim == 0:
        return np.asarray(w)
    col = w.reshape(len(w), -1).max(axis=0) if len(w) else np.zeros(w.shape[1:]).ravel()
    overall = float(col.max()) if col.size else 0.0
    # A column that is exactly zero throughout (a rate held at zero) gets the array's scale:
    # its round-off comes from the same arithmetic as its neighbours'.
    floor = overall if overall > 0.0 else 1.0
    return np.where(col > 0.0, col, floor).reshape(w.shape[1:])


def _check(got, want, bound, name: str) -> None:
    """|got - want| <= bound elementwise, NaN where and only where ``want`` has NaN."""
    kind = complex if np.iscomplexobj(got) or np.iscomplexobj(want) else float
    got, want = np.asarray(got, dtype=kind), np.asarray(want, dtype=kind)
    assert got.shape == want.shape, f"{name}: shape {got.shape} != {want.shape}"
    nan_g, nan_w = np.isnan(got), np.isnan(want)
    assert np.array_equal(nan_g, nan_w), f"{name}: NaN at other places"
    both = ~nan_w
    diff = np.abs(got - want)
    bound = np.broadcast_to(bound, diff.shape)
    # inf == inf is a match; a finite value against inf is not.
    same_inf = np.isinf(want) & (got == want)
    bad = both & ~same_inf & ~(diff <= bound)
    if bad.any():
        idx = np.unravel_index(np.argmax(np.where(bad, diff / np.maximum(bound, 1e-300), 0.0)),
                               diff.shape)
        raise AssertionError(
            f"{name}: {int(bad.sum())} of {int(both.sum())} values outside the contract's "
            f"bound; worst at {tuple(int(i) for i in idx)}: got {got[idx]!r}, want "
            f"{want[idx]!r}, |diff| {diff[idx]:.3e} > bound {bound[idx]:.3e}")


def assert_same_bits(got, want, name: str = "") -> None:
    """Bit-identical arrays (or nested mappings of them): one machine, one build only.

    Parameters
    ----------
    got, want : array_like or Mapping
        Results of the same inputs on the same machine and build.
    name : str
        What is compared, for the message.
    """
    if isinstance(want, Mapping):
        assert set(got) == set(want), f"{name}: fields {sorted(got)} != {sorted(want)}"
        for key in want:
            assert_same_bits(got[key], want[key], f"{name}/{key}" if name else str(key))
        return
    g, w = np.asarray(got), np.asarray(want)
    assert g.shape == w.shape and g.dtype == w.dtype, f"{name}: {g.shape} {g.dtype} != {w.shape} {w.dtype}"
    if w.dtype.kind in "fc":
        # Bit patterns, so NaN == NaN and -0.0 != 0.0.
        assert g.tobytes() == w.tobytes(), f"{name}: not bit-identical (max |diff| " \
            f"{np.nanmax(np.abs(g - w)) if g.size else 0.0:.3e})"
    else:
        assert g.tolist() == w.tolist(), f"{name}: {g.tolist()!r} != {w.tolist()!r}"


def assert_step_close(got, want, name: str = "", rtol: float = STEP_RTOL,
                      scale=None) -> None:
    """One step's results agree to ``rtol`` relative, with a floor of ``rtol * scale``.

    Parameters
    ----------
    got, want : array_like
        The two results; ``want`` is the reference.
    name : str
        What is compared, for the message.
    rtol : float
        Relative bound (default :data:`STEP_RTOL`; a caller with a longer chain of
        operations passes a larger one with its reason).
    scale : float or array_like, optional
        The quantity's scale for the absolute floor; default: per column of ``want`` (the
        largest |value| of each column, over the leading axis).
    """
    want = np.asarray(want, dtype=float)
    s = _columns_scale(want) if scale is None else np.asarray(scale, dtype=float)
    _check(got, want, rtol * (np.abs(want) + s), name)


def assert_converged_close(got, want, atol: float, name: str = "") -> None:
    """Two converged solutions of the same equations agree to ``atol``.

    Parameters
    ----------
    got, want : array_like
        The solutions (for instance a fresh solve and the stored file).
    atol : float
        The bound: the solver's residual tolerance times the conditioning of its Jacobian
        (the forward error of a root); the caller states both in a comment.
    name : str
        What is compared, for the message.
    """
    _check(got, want, atol, name)


def growth_per_orbit(multipliers) -> float:
    """Round-off growth per orbit of a run that follows an orbit open loop.

    Parameters
    ----------
    multipliers : array_like
        Floquet multipliers of the orbit.

    Returns
    -------
    float
        max(1, max |mu|): a perturbation grows by at most this factor per period (up to the
        transient of a non-normal monodromy, which the run cap leaves room for).
    """
    return max(1.0, float(np.max(np.abs(np.asarray(multipliers)))))


def run_bound(step, nu, eps: float = STEP_RTOL, growth: float = 1.0) -> np.ndarray:
    """Relative bound at each sample of a run.

    ``eps (1 + k) g^((nu - nu_0) / 2 pi)``: a new error of at most ``eps`` enters at each
    of the k steps so far (no credit for cancellation between steps, and none for the
    contraction of a stable loop), and every error grows by at most ``g`` per orbit.

    Parameters
    ----------
    step : array_like of int
        Filter step of each sample.
    nu : array_like
        True anomaly of each sample, rad.
    eps : float
        Per-step bound.
    growth : float
        Growth factor per orbit (:func:`growth_per_orbit`; 1 for a stable closed loop).

    Returns
    -------
    numpy.ndarray
    """
    step, nu = np.asarray(step, dtype=float), np.asarray(nu, dtype=float)
    orbits = (nu - nu[0]) / (2.0 * math.pi) if nu.size else nu
    return eps * (1.0 + step) * growth ** orbits


def _divergence_template(reason: str) -> str:
    return _NUMBER.sub("#", reason)


def run_arrays(result) -> dict:
    """The arrays of a :class:`~tetherocp.simulation.RunResult` that runs are compared by.

    Parameters
    ----------
    result : tetherocp.simulation.RunResult
        A finished (or diverged) run.

    Returns
    -------
    dict
        ``step``, ``nu``, ``x_true``, ``x_est``, ``p_diag``, ``u``, ``u_ref``, ``y``,
        ``nees``, ``counts`` (fallbacks, updates), ``status`` and ``divergence`` (step,
        stage, reason; empty strings for a run that did not diverge).
    """
    out = {f: np.asarray(getattr(result, f)) for f in RUN_FIELDS}
    out["counts"] = np.array([result.fallback_count, result.update_count])
    div = result.divergence
    out["status"] = np.array(result.status)
    out["divergence"] = np.array([str(div.get("step", "")), div.get("stage", ""),
                                  div.get("reason", "")])
    return out


#: The per-sample arrays of a run, in the order they are compared.
RUN_FIELDS = ("step", "nu", "x_true", "x_est", "p_diag", "u", "u_ref", "y", "nees")


def assert_run_close(got, want, name: str = "", *, growth: float = 1.0,
                     eps: float = STEP_RTOL, state_dim: int | None = None,
                     measure_every: int = 1, slack_steps: int = 1) -> None:
    """Two runs of one scenario agree within the contract's whole-run bound.

    Parameters
    ----------
    got, want : RunResult or Mapping
        The runs, or their arrays (:func:`run_arrays`; a mapping may hold a subset of
        the fields: ``step`` and ``nu`` are needed, the others are compared when both have
        them).
    name : str
        The run, for messages.
    growth : float
        Round-off growth per orbit (:func:`growth_per_orbit`): 1 for a stable closed loop
        or a filter run, the reference orbit's largest multiplier for an open loop.
    eps : float
        Per-step bound (default :data:`STEP_RTOL`; :func:`run_contract` adds the truth
        integrator's tolerance: a flipped step-size decision moves the truth by up to its
        local error tolerance).
    state_dim : int, optional
        The filter's state dimension, for the NEES bound (default: from ``x_est``).
    measure_every : int
        Filter steps between measurements: a diverged run is compared up to one
        measurement interval before its event, since the update that diverges amplifies
        without bound.
    slack_steps : int
        How far apart, in filter steps, the two runs may detect the divergence: the crossing
        of a bound by a quantity growing by a factor rho per step moves by about
        delta / log(rho) steps for a relative perturbation delta, far below one step for the
        perturbations allowed here unless the growth is slower than 1e-6 per step.
    """
    got = got if isinstance(got, Mapping) else run_arrays(got)
    want = want if isinstance(want, Mapping) else run_arrays(want)
    status_g, status_w = (str(np.asarray(d.get("status", "ok"))) for d in (got, want))
    assert status_g == status_w, f"{name}: status {status_g} != {status_w}"
    step_w, step_g = np.asarray(want["step"]), np.asarray(got["step"])
    n = len(step_w)
    if status_w == "diverged":
        div_g, div_w = (list(map(str, np.asarray(d["divergence"]))) for d in (got, want))
        assert div_g[1] == div_w[1], f"{name}: diverged in stage {div_g[1]} != {div_w[1]}"
        assert abs(int(div_g[0]) - int(div_w[0])) <= slack_steps, \
            f"{name}: diverged at step {div_g[0]}, recorded {div_w[0]} (slack {slack_steps})"
        assert _divergence_template(div_g[2]) == _divergence_template(div_w[2]), \
            f"{name}: divergence reason {div_g[2]!r} != {div_w[2]!r}"
        last = min(int(div_g[0]), int(div_w[0])) - slack_steps - measure_every
        n = int(np.sum(step_w <= last))
        assert step_g[:n].tolist() == step_w[:n].tolist(), f"{name}: sample steps differ"
    else:
        assert step_g.tolist() == step_w.tolist(), f"{name}: sample steps differ"
        if "counts" in got and "counts" in want:
            cg, cw = np.asarray(got["counts"]).tolist(), np.asarray(want["counts"]).tolist()
            assert cg == cw, f"{name}: (fallbacks, updates) {cg} != {cw}"

    def samples(d: Mapping) -> dict:
        return {k: np.asarray(d[k], dtype=float)[:n] for k in RUN_FIELDS[1:] if k in d}

    got, want = samples(got), samples(want)
    rel = run_bound(step_w[:n], want["nu"], eps, growth)
    # Compare where the accumulated bound is still a small perturbation.
    small = rel <= RUN_CAP
    assert small.any() or not n, f"{name}: no sample with a bound below {RUN_CAP}"
    rel = rel[small]
    for key in RUN_FIELDS[1:-1]:
        if key in want and key in got:
            w, g = want[key][small], got[key][small]
            bound = rel.reshape((-1,) + (1,) * (w.ndim - 1)) * (np.abs(w) + _columns_scale(w))
            _check(g, w, bound, f"{name}: {key}")
    if "nees" in want and "nees" in got:
        _check_nees({k: v[small] for k, v in got.items()},
                    {k: v[small] for k, v in want.items()}, rel, state_dim, name)


def _check_nees(got: Mapping, want: Mapping, rel, state_dim, name: str) -> None:
    """NEES = e^T P^-1 e with e = x_est - x_true: bound from the states' bounds.

    With |delta e_i| <= b_i and sigma_i = sqrt(P_ii), the whitened error moves by at most
    ||delta e / sigma|| (for P's diagonal: a correlated P scales this by its correlation
    matrix's smallest eigenvalue^-1/2, which the run does not record), and
    delta NEES <= 2 sqrt(NEES) ||delta e / sigma|| + ||delta e / sigma||^2. The cancellation
    in e is what makes this bound larger than the states' own: b_i / sigma_i is the state's
    scale over its standard deviation times the run's relative bound.
    """
    w, g = want["nees"], got["nees"]
    if not np.isfinite(w).any():
        _check(g, w, 0.0, f"{name}: nees")
        return
    x_est, x_true = want["x_est"], want["x_true"]
    nx = state_dim or x_est.shape[1]
    scale = _columns_scale(x_est)[:nx] + _columns_scale(x_true)[:nx] \
        if x_true.shape[1] >= nx else 2 * _columns_scale(x_est)[:nx]
    sigma = np.sqrt(want["p_diag"][:, :nx])
    # b_i = rel * 2 * scale_i (both states' bounds), per sample
    white = np.sqrt(np.sum((rel[:, None] * 2.0 * scale / sigma) ** 2, axis=1))
    bound = 2.0 * np.sqrt(np.abs(w)) * white + white ** 2 + rel * (np.abs(w) + 1.0)
    _check(g, w, bound, f"{name}: nees")


def run_contract(experiment) -> dict:
    """The keyword arguments of :func:`assert_run_close` for a run of ``experiment``.

    Parameters
    ----------
    experiment : tetherocp.simulation.Experiment
        What was run.

    Returns
    -------
    dict
        ``growth``: the reference orbit's largest multiplier per orbit when the truth
        follows it open loop (no feedback, or an estimation run), else 1 (a stable closed
        loop); ``eps``: :data:`STEP_RTOL` plus twice the truth integrator's relative
        tolerance (a step-size decision that flips under round-off moves the truth by up to
        the local error of either step sequence); ``measure_every`` and ``state_dim``.
    """
    scenario = experiment.scenario
    reference = experiment.reference
    open_loop = experiment.controller is None or experiment.mode == "open"
    growth = growth_per_orbit(reference.multipliers) \
        if open_loop and reference is not None and reference.stability else 1.0
    return {"growth": growth, "eps": STEP_RTOL + 2.0 * scenario.truth.rtol,
            "measure_every": experiment.measure_every,
            "state_dim": experiment.filter_model.nx}
