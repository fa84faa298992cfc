"""The multi-rate run: truth, sensors, square-root UKF and energy-rate feedback.

At each filter step k (true anomaly ν_k = k h):

1. a measurement arrives every ``measure_every`` steps: the truth's sensors plus noise,
   fused by the filter (the control in the sensor model is the one applied up to ν_k);
2. the controller computes u_k from the truth (``exact``), from the filter's current
   estimate (``filtered``: the estimate is the model's prediction forward from the last
   fused measurement — the paper's option 3), or u_k = u_ref(ν_k) (``open``);
3. the truth and the filter's process model advance to ν_{k+1} with u_k held.

Before ``exp.feedback_step`` the reference control is applied (the filter's warm-up).

A run that diverges is stopped at the first non-finite value or the first estimate out of
physical bounds (a rate above :data:`RATE_BOUND`), before the truth is driven by absurd
currents: the result keeps every sample up to there, with ``status = "diverged"`` and the
step, stage and reason in ``divergence``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import solve_triangular

from tetherocp.codegen import Backend
from tetherocp.codegen.kernel import kernel_for
from tetherocp.estimation import FilterStepper, NonFiniteFilterError
from tetherocp.simulation.angles import align_aliases
from tetherocp.simulation.experiment import Experiment

#: Largest |angle rate| of an estimate that is still a tether, per unit ν (50 ω: a segment
#: turning once in about two minutes at 1.1e-3 rad/s orbit rate). The lateral modes of the
#: paper's tethers ring at 65-125 ω with amplitudes of milliradians, far below it.
RATE_BOUND = 50.0


class Divergence(Exception):
    """Raised inside the loop to stop a diverged run (step, stage, reason)."""

    def __init__(self, step: int, stage: str, reason: str) -> None:
        super().__init__(reason)
        self.step, self.stage, self.reason = int(step), stage, reason


def _nees(x_est: np.ndarray, S: np.ndarray, x_true: np.ndarray, n: int) -> float:
    err = align_aliases(x_est[None, :], x_true[None, :], n)[0] - x_true
    z = solve_triangular(S, err, lower=True, check_finite=False)
    return float(z @ z)


def _check_estimate(k: int, x: np.ndarray, n: int) -> None:
    rates = np.abs(x[2 * n:])
    if rates.size and float(rates.max()) > RATE_BOUND:
        raise Divergence(k, "estimate", f"estimated rate {float(rates.max()):.3g} per unit nu "
                         f"exceeds the bound {RATE_BOUND:g}")


@dataclass
class RunResult:
    """Recorded samples of a run (every ``record_every`` filter steps, and the last).

    Attributes
    ----------
    experiment : Experiment
        What was run.
    step : numpy.ndarray
        Filter-step index of each sample.
    nu : numpy.ndarray
        True anomaly, rad.
    x_true, x_est : numpy.ndarray
        Truth and estimate states (their own models' layouts).
    p_diag : numpy.ndarray
        Diagonal of the filter covariance.
    u, u_ref : numpy.ndarray
        Applied and reference control (ε̄ or A) over the step starting at the sample.
    y : numpy.ndarray
        Measurement fused at the sample (NaN rows where none).
    nees : numpy.ndarray
        Normalised estimation error squared eᵀ P⁻¹ e at each sample (e on the angle
        branch nearest the truth); NaN when the truth and filter models differ in n.
    fallback_count, update_count : int
        Filter factorisation fallbacks, and measurements fused.
    wall_seconds : float
        Wall time of the loop, s.
    backend : str
        The back end the per-step Functions ran on (``"c"`` or ``"vm"``).
    status : str
        ``"ok"`` or ``"diverged"``.
    divergence : dict
        For a diverged run: ``step`` (filter step), ``stage`` (``"predict"``,
        ``"update"``, ``"estimate"``, ``"control"`` or ``"truth"``) and ``reason``.
    """

    experiment: Experiment
    step: np.ndarray
    nu: np.ndarray
    x_true: np.ndarray
    x_est: np.ndarray
    p_diag: np.ndarray
    u: np.ndarray
    u_ref: np.ndarray
    y: np.ndarray
    nees: np.ndarray
    fallback_count: int = 0
    update_count: int = 0
    wall_seconds: float = 0.0
    metrics: dict = field(default_factory=dict)
    backend: str = ""
    status: str = "ok"
    divergence: dict = field(default_factory=dict)

    @property
    def t_s(self) -> np.ndarray:
        """Time since the start, s."""
        return self.nu / self.experiment.scenario.problem.params.omega_rad_s


def run(exp: Experiment, progress: bool = False, backend: str = "auto") -> RunResult:
    """Run ``exp`` to the end.

    Parameters
    ----------
    exp : Experiment
        What to run.
    progress : bool
        Show a progress bar.
    backend : str
        ``"vm"``, ``"c"`` or ``"auto"`` (C when a compiler is found): where the per-step
        Functions (filter predict and update, sensors, controller, truth step) run.

    Returns
    -------
    RunResult
        With ``status = "diverged"`` and the samples up to the divergence when the
        filter, the control or the truth left its bounds (see the module notes).
    """
    truth_model, filter_model = exp.truth_model, exp.filter_model
    backend = Backend.resolve(backend)
    measure = kernel_for(truth_model.measure, backend)
    h, steps = exp.h, exp.steps
    law = exp.scenario.problem.current
    noise_std = np.diag(exp.sqrt_r)
    if exp.truth is not None:
        exp.truth.backend = backend
    filtering = exp.scenario["filter"]["enabled"]
    if exp.mode == "filtered" and not filtering:
        raise ValueError("control.mode = 'filtered' needs filter.enabled = true")
    stepper = FilterStepper(exp.ukf, exp.x_est0, exp.s0, backend=backend) if filtering else None
    controller = kernel_for(exp.controller.function, backend) if exp.controller else None

    samples = list(range(0, steps + 1, exp.record_every))
    if samples[-1] != steps:
        samples.append(steps)
    n_rec = len(samples)
    rec = {
        "x_true": np.empty((n_rec, truth_model.nx)),
        "x_est": np.empty((n_rec, filter_model.nx)),
        "p_diag": np.empty((n_rec, filter_model.nx)),
        "u": np.empty(n_rec),
        "u_ref": np.empty(n_rec),
        "y": np.full((n_rec, exp.ukf.ny), np.nan),
        "nees": np.full(n_rec, np.nan),
    }
    same_n = truth_model.n == filter_model.n
    slot = 0
    x_true = exp.x_true0.copy()
    # A repeated reference is known in advance: interpolate it once for every step.
    repeated = exp.reference.interpolate(np.arange(steps + 1) * h) if exp.truth is None else None
    u_prev = float(law.expression(0.0))

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=steps, desc=exp.scenario.name, unit="step", mininterval=0.5)
    start = time.perf_counter()
    status, divergence = "ok", {}
    step_s = exp.scenario["filter"]["step_s"]
    n_f = filter_model.n
    try:
        for k in range(steps + 1):
            nu = k * h
            if repeated is not None:
                x_true = repeated[k]
            y = None
            if k % exp.measure_every == 0:
                clean = measure(x_true, nu, u_prev)
                y = clean + noise_std * exp.rng.standard_normal(clean.size)
                if stepper is not None:
                    stepper.update(k, y, [nu, u_prev], exp.sqrt_r)
                    _check_estimate(k, stepper.x, n_f)
            u_ref = float(law.expression(nu))
            if controller is None or k < exp.feedback_step:
                u = u_ref
            else:
                x_fb = x_true if exp.mode == "exact" else stepper.x
                u = float(controller(x_fb, nu, exp.gains)[0])
                if not np.isfinite(u):
                    raise Divergence(k, "control", f"the feedback current is {u}")
            if slot < n_rec and samples[slot] == k:
                rec["x_true"][slot] = x_true
                rec["x_est"][slot] = stepper.x if stepper is not None else np.nan
                rec["p_diag"][slot] = stepper.variances() if stepper is not None else np.nan
                rec["u"][slot], rec["u_ref"][slot] = u, u_ref
                if y is not None:
                    rec["y"][slot] = y
                if stepper is not None and same_n:
                    rec["nees"][slot] = _nees(stepper.x, stepper.S, x_true, n_f)
                slot += 1
            if k == steps:
                break
            if exp.truth is not None:
                try:
                    x_true = exp.truth.step(x_true, nu, u)
                except RuntimeError as exc:  # CVODES gives up on a runaway state
                    if "KeyboardInterrupt" in str(exc):  # Ctrl-C inside the integrator
                        raise KeyboardInterrupt from None
                    raise Divergence(k + 1, "truth", f"truth integrator failed (t = "
                                     f"{(k + 1) * step_s:.0f} s, u = {u:.4g}): "
                                     f"{str(exc).splitlines()[-1][:120]}") from None
                if not np.all(np.isfinite(x_true)):
                    raise Divergence(k + 1, "truth", f"truth state non-finite (t = "
                                     f"{(k + 1) * step_s:.0f} s)")
            if stepper is not None:
                stepper.predict(k + 1, [nu, u], exp.sqrt_q)
                _check_estimate(k + 1, stepper.x, n_f)
            u_prev = u
            if bar is not None:
                bar.update(1)
    except NonFiniteFilterError as exc:
        status = "diverged"
        divergence = {"step": exc.step, "stage": exc.stage, "reason": str(exc)}
    except Divergence as exc:
        status = "diverged"
        divergence = {"step": exc.step, "stage": exc.stage, "reason": exc.reason}
    finally:
        if bar is not None:
            bar.close()
    if status != "ok":
        rec = {key: value[:slot] for key, value in rec.items()}
        samples = samples[:slot]
    wall = time.perf_counter() - start
    return RunResult(
        experiment=exp, step=np.asarray(samples), nu=np.asarray(samples) * h, **rec,
        fallback_count=len(stepper.fallback_steps) if stepper is not None else 0,
        update_count=len(stepper.update_steps) if stepper is not None else 0,
        wall_seconds=wall, backend=backend, status=status, divergence=divergence,
    )
