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

The steps run in chunks of one Function call each (:mod:`tetherocp.simulation.chunks`),
whose steps perform exactly the operations of the step above; the checks read each
chunk's outputs step by step in the order above, so a diverged run reports the first bad
step and stage, with the samples before it, as a step-by-step loop would.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.linalg import get_lapack_funcs

from tetherocp import progress as _progress
from tetherocp.codegen import Backend, select
from tetherocp.codegen.kernel import Kernel
from tetherocp.estimation import NonFiniteFilterError
from tetherocp.simulation.angles import align_aliases
from tetherocp.simulation.experiment import Experiment
from tetherocp.simulation.initial import resample_state

#: Largest |angle rate| of an estimate that is still a tether, per unit ν (50 ω: a segment
#: turning once in about two minutes at 1.1e-3 rad/s orbit rate). The lateral modes of the
#: paper's tethers ring at 65-125 ω with amplitudes of milliradians, far below it.
RATE_BOUND = 50.0

(_TRTRS,) = get_lapack_funcs(("trtrs",), (np.eye(2),))


def _nees(x_est: np.ndarray, S: np.ndarray, x_true: np.ndarray, n: int) -> np.ndarray:
    """eᵀ (S Sᵀ)⁻¹ e of each row (e on the angle branch nearest the truth).

    Each row's triangular solve is LAPACK's ``trtrs`` called as
    ``scipy.linalg.solve_triangular(S, e, lower=True)`` calls it for a C-ordered ``S``
    (the transposed upper system), without that wrapper's per-call checks.
    """
    err = align_aliases(x_est, x_true, n) - x_true
    out = np.empty(len(err))
    for i, (e, Si) in enumerate(zip(err, S, strict=True)):
        Si = np.ascontiguousarray(Si)
        z, info = _TRTRS(Si.T, e, lower=0, trans=1, unitdiag=0)
        if info > 0:
            raise np.linalg.LinAlgError(f"singular matrix: resolution failed at diagonal "
                                        f"{info - 1}")
        out[i] = float(z @ z)
    return out


def _ensemble_steps(exp: Experiment):
    """The ensemble start-up's Functions, or None without ``filter.startup = "ensemble"``."""
    cfg = exp.scenario.filter
    if cfg.startup != "ensemble":
        return None
    from tetherocp.estimation.ensemble import EnsembleSteps
    from tetherocp.simulation.noise import filter_functions

    f, hy, augmented = filter_functions(exp.filter_model, exp.h, cfg.process_noise)
    return EnsembleSteps(f, hy, cfg.startup_members, augmented,
                         name=f"{exp.filter_model.kind}{exp.filter_model.n}_ens"
                              f"{cfg.startup_members}")


def _truth_at_filter(exp: Experiment, X: np.ndarray) -> np.ndarray:
    """Truth states (rows) resampled to the filter's n (the same rows when n agrees)."""
    if exp.truth_model.n == exp.filter_model.n:
        return X
    return np.array([resample_state(exp.truth_model, x, exp.filter_model) for x in X]) \
        .reshape(len(X), exp.filter_model.nx)


def _nis(innov: np.ndarray, Sy: np.ndarray, groups) -> np.ndarray:
    """νᵀ P_yy⁻¹ ν of each row of ``innov`` (P_yy = Sy Syᵀ) over each group of rows.

    Returns
    -------
    numpy.ndarray, shape (len(innov), len(groups))
    """
    out = np.empty((len(innov), len(groups)))
    pyy = np.einsum("kij,klj->kil", Sy, Sy)
    for c, rows in enumerate(groups):
        r = np.asarray(rows)
        block = pyy[:, r[:, None], r[None, :]]
        v = innov[:, r]
        out[:, c] = np.einsum("ki,ki->k", v, np.linalg.solve(block, v[..., None])[..., 0])
    return out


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
        branch nearest the truth). When the truth and filter models differ in n, e is taken
        against the truth resampled to the filter's n (:attr:`x_true_at_filter`).
    nis_step : numpy.ndarray
        Filter step of every measurement fused (not only those on samples).
    nis : numpy.ndarray, shape (len(nis_step), len(nis_names))
        Normalised innovation squared νᵀ P_yy⁻¹ ν of each fused measurement, for each
        sensor's rows alone (P_yy's block of them) and for all rows together.
    nis_names : tuple of str
        The columns of ``nis``: the filter model's measurement groups, then ``"all"``.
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
    metrics : dict
        Scalars of the run (:func:`~tetherocp.simulation.metrics.compute_metrics`), in the
        units their keys name; empty until computed.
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
    nis_step: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    nis: np.ndarray = field(default_factory=lambda: np.zeros((0, 1)))
    nis_names: tuple[str, ...] = ("all",)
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

    def save(self, path) -> Path:
        """Write the run as a run file (schema ``tetherocp.run/1``), atomically: what
        ``tetherocp estimate``/``simulate -o`` write, read back by
        :func:`tetherocp.simulation.runfile.load_run`, ``tetherocp show`` and ``plot``.

        Parameters
        ----------
        path : str or pathlib.Path
            The HDF5 file.

        Returns
        -------
        pathlib.Path
            ``path``.
        """
        from tetherocp.simulation.runfile import save_run

        return save_run(self, path)

    @functools.cached_property
    def x_true_at_filter(self) -> np.ndarray:
        """The truth in the filter's state layout: ``x_true`` itself when both have the same
        n, else the filter's chain through the truth's shape at every sample
        (:func:`~tetherocp.simulation.initial.resample_state`): what the filter's estimate
        is an estimate of."""
        exp = self.experiment
        return _truth_at_filter(exp, self.x_true)


#: Steps per chunk when the controls do not depend on the filter (open loop, exact
#: feedback, no filter): a multiple of the measurement interval near this.
CHUNK_STEPS = 1000

#: Steps per closed-loop chunk in filtered mode, times the filter's state size: a multiple
#: of the measurement interval near ``CLOSED_CHUNK_STEPS / nx``. Longer chunks gain
#: nothing measurable (dumbbell loop: 200 or 1000 steps, 26.6 ms an orbit either way;
#: case 4: 25 or 200 steps, the same), while a chunk is cut back to the measurement
#: interval of its first irregular step, whose steps after that are redone.
CLOSED_CHUNK_STEPS = 800

# Stages in the order the step of the loop meets them (the first bad one stops the run):
# the update at k and its bound check, the control at k, then (the sample at k is
# recorded) the truth to k + 1, the prediction to k + 1 and its bound check.
_UPDATE, _UPDATE_BOUND, _CONTROL, _TRUTH, _PREDICT, _PREDICT_BOUND = range(6)


def compile_kernels(exp: Experiment, backend: str = "auto") -> None:
    """Build (or load from the cache) every Function :func:`run` calls for ``exp``.

    Parameters
    ----------
    exp : Experiment
        What is to be run; the Functions depend on its models, modes, steps and chunk
        sizes, not on its seed or noise levels.
    backend : str
        As for :func:`run`; nothing is compiled for ``"vm"``.
    """
    _build_loop(exp, Backend.resolve(backend))


def _build_loop(exp: Experiment, backend: str) -> _Loop:
    """The run's state and its Functions, built (and compiled) under a progress line."""
    with _progress.task(f"{exp.scenario.name}: building the run's Functions "
                        f"({_describe(exp, backend)})"):
        return _Loop(exp, backend)


def run(exp: Experiment, progress: bool = False, backend: str = "auto") -> RunResult:
    """Run ``exp`` to the end.

    The steps run in chunks (:mod:`tetherocp.simulation.chunks`), with Python between
    chunks for the checks, the records and the progress bar. In filtered mode, while the
    truth's adaptive step size keeps to whole intervals, one call runs truth, sensors,
    filter and controller over many measurement intervals; otherwise the filter and
    controller steps of one measurement interval take one call and the truth's steps
    another. In the other modes the truth runs first over a chunk, then the filter over
    its measurements. Every step performs
    the operations of the step-by-step loop the module notes describe, so the numbers are
    those of that loop, and a diverged run stops at its first bad step.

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
    backend = Backend.resolve(backend)
    if exp.mode == "filtered" and not exp.scenario.filter.enabled:
        raise ValueError("control.mode = 'filtered' needs filter.enabled = true")
    start = time.perf_counter()
    with _progress.enabled(progress):
        loop = _build_loop(exp, backend)
        show_bar = _progress.is_enabled()
    bar = None
    if show_bar:
        from tqdm import tqdm

        bar = tqdm(total=exp.steps, desc=exp.scenario.name, unit="step", mininterval=0.5)
    try:
        k0 = 0
        while k0 <= exp.steps and loop.divergence is None:
            k1 = loop.advance_closed(k0) if loop.closed_ready(k0) else k0
            if k1 == k0:
                k1 = min(k0 + loop.chunk, exp.steps + 1, loop.phase_end(k0))
                loop.advance(k0, k1)
            if bar is not None:
                bar.update(min(k1, exp.steps) - min(k0, exp.steps))
            k0 = k1
    finally:
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - start
    rec, samples = loop.rec, loop.samples
    status, divergence = "ok", {}
    if loop.divergence is not None:
        status, divergence = "diverged", loop.divergence
        rec = {key: value[:loop.slot] for key, value in rec.items()}
        samples = samples[:loop.slot]
    parts = loop.nis_parts
    nis_step = np.concatenate([p[0] for p in parts]) if parts else np.zeros(0, dtype=int)
    nis = np.vstack([p[1] for p in parts]) if parts else np.zeros((0, len(loop.nis_names)))
    return RunResult(
        experiment=exp, step=np.asarray(samples), nu=np.asarray(samples) * exp.h, **rec,
        nis_step=nis_step, nis=nis, nis_names=loop.nis_names,
        fallback_count=loop.fallbacks, update_count=loop.updates,
        wall_seconds=wall, backend=backend, status=status, divergence=divergence,
    )


def _describe(exp: Experiment, backend: str) -> str:
    """What a run's Functions are, in a few words for the progress line."""
    parts = [f"truth n = {exp.truth_model.n}"]
    if exp.scenario.filter.enabled:
        parts.append(f"filter n = {exp.filter_model.n}")
    if exp.mode != "open":
        parts.append(f"{exp.mode} feedback")
    if backend != Backend.C:
        parts.append("CasADi's VM")
    return ", ".join(parts)


#: Points of the reference law evaluated per call (the law at every step of a run).
LAW_BLOCK = 8192

#: Tag of the ensemble start-up's own random stream (SeedSequence([run.seed, tag])).
_ENSEMBLE_STREAM = 0x656E73


def _law_at(law, nus: np.ndarray) -> np.ndarray:
    """The law's Function at every ``nus`` (rad), in blocks of :data:`LAW_BLOCK` points.

    A map over the whole run would be built anew for every run's length (its
    construction costs more than evaluating it); one map of a fixed size, bound to
    buffers, evaluates the same operations at every point.
    """
    size = min(LAW_BLOCK, nus.size)
    block = Kernel(law.map(size))
    out = np.empty(nus.size)
    buf = np.zeros(size)
    for i in range(0, nus.size, size):
        n = min(size, nus.size - i)
        buf[:n] = nus[i:i + n]
        out[i:i + n] = np.ravel(block(buf))[:n]
    return out


def _first(bad: np.ndarray) -> int | None:
    """Index of the first True, or None."""
    hits = np.flatnonzero(bad)
    return int(hits[0]) if hits.size else None


def _unfinite(**arrays) -> str | None:
    """Name of the first array (in the order given) with a non-finite entry."""
    for name, a in arrays.items():
        if not np.all(np.isfinite(a)):
            return name
    return None


class _Loop:
    """The state of a run between chunks, and the chunk step (see :func:`run`)."""

    def __init__(self, exp: Experiment, backend: str) -> None:
        from tetherocp.simulation.chunks import (
            closed_steps_function,
            filter_steps_function,
            truth_steps_function,
        )

        self.exp = exp
        h, steps, me = exp.h, exp.steps, exp.measure_every
        self.filtering = exp.scenario.filter.enabled
        self.feedback_on_truth = exp.mode == "exact"
        # The filtered feedback needs the measurement of each chunk before the chunk; the
        # other modes know their controls step by step, so a chunk may span many.
        # A process-noise schedule changes Q at every measurement: one interval a chunk too.
        scheduled = self.filtering and exp.scenario.filter.noise_schedule != "constant"
        self.chunk = me if exp.mode == "filtered" or scheduled else \
            me * max(1, round(CHUNK_STEPS / me))
        # An NMPC decides at the start of every control interval from the state there (the
        # shift carries its warm start from one call to the next in Python): a chunk is
        # one interval, or the steps between a decision and a measurement.
        self.nmpc = exp.controller if exp.mode != "open" and \
            exp.scenario.control.law == "nmpc" else None
        if self.nmpc is not None:
            interval = self.nmpc.interval_steps
            self.chunk = math.gcd(interval, me) if exp.mode == "filtered" or scheduled \
                else interval
            self.nmpc.reset()
            self.nmpc_u = None
        self.n_meas = -(-self.chunk // me)  # most measurements a chunk can hold
        ny, nx_f = exp.ukf.ny, exp.filter_model.nx
        # Every Function the run calls, compiled (for C) into one library: the chunk
        # Functions call the same filter and truth steps, whose code is then built once.
        forms = "vm" if backend == Backend.VM else "c"  # the chunk form this run calls
        functions = {"measure": exp.truth_model.measure.map(
            f"{exp.truth_model.measure.name()}_x{self.n_meas}", "serial", self.n_meas, [], [])}
        if exp.truth is not None and exp.truth.method == "dop853":
            ctrl = exp.controller.function if self.feedback_on_truth and self.nmpc is None \
                else None
            functions["truth"] = truth_steps_function(exp.truth, self.chunk, ctrl,
                                                     forms=forms)
        if self.feedback_on_truth and self.nmpc is None:
            functions["controller"] = exp.controller.function
        if self.filtering:
            functions["filter"] = filter_steps_function(exp, self.chunk, forms=forms)
        if self.nmpc is not None:
            functions.update({f"nmpc_{k}": f for k, f in self.nmpc.functions().items()})
            if exp.mode == "filtered":
                functions["update"] = exp.ukf.update
        if exp.mode == "filtered" and "truth" in functions and self.nmpc is None:
            self.closed_steps = me * max(1, round(CLOSED_CHUNK_STEPS / nx_f / me))
            functions["closed"] = closed_steps_function(exp, self.closed_steps,
                                                        forms=forms)
        self.ensemble = _ensemble_steps(exp) if self.filtering else None
        if self.ensemble is not None:
            e = self.ensemble
            functions.update(ens_predict=e.predict, ens_update=e.update, ens_moments=e.moments)
        last = list(functions.values())[-1]  # the most specific: names the library
        selected = select(functions, backend, name=f"{last.name()}_run")
        if self.nmpc is not None:
            self.nmpc.bind({k[5:]: f for k, f in selected.items() if k.startswith("nmpc_")})
        kernels = {label: Kernel(f) for label, f in selected.items()
                   if not label.startswith("nmpc_")}
        self.update = kernels.get("update")
        self.measure = kernels["measure"]
        self.truth_chunk = kernels.get("truth")
        self.controller = kernels.get("controller")
        self.filter = kernels.get("filter")
        self.ens = {k: kernels[f"ens_{k}"] for k in ("predict", "update", "moments")} \
            if self.ensemble is not None else None
        self.closed = kernels.get("closed")
        self.noise_std = np.diag(exp.sqrt_r)
        # The reference law at every step, from the law's own Function (its operations are
        # those of the law evaluated at a float).
        nus = np.arange(steps + 1) * h
        self.u_ref = _law_at(exp.scenario.problem.current.function, nus)
        self.use_law = (np.arange(steps + 1) >= exp.feedback_step).astype(float) \
            if exp.controller is not None else np.zeros(steps + 1)
        self.nus = nus
        if exp.truth is not None:
            exp.truth.backend = backend
        self.truth = exp.truth
        # A repeated reference is interpolated chunk by chunk: one matrix for the whole run
        # would hold steps x nodes entries (150 MB for 20 dumbbell orbits).
        self.repeated = exp.reference if exp.truth is None else None

        self.x_true = exp.x_true0.copy()
        self.u_prev = float(self.u_ref[0])
        if self.filtering:
            x0 = np.asarray(exp.x_est0, dtype=float).reshape(-1)
            S0 = np.tril(np.asarray(exp.s0, dtype=float))
            if x0.shape != (nx_f,) or S0.shape != (nx_f, nx_f):
                raise ValueError(f"filter: x0 must have shape ({nx_f},) and S0 ({nx_f}, "
                                 f"{nx_f}), got {x0.shape} and {S0.shape}")
            bad = _unfinite(x0=x0, S0=S0)
            if bad is not None:
                raise NonFiniteFilterError(0, "initial", f"{bad} is not finite")
            self.x_est, self.S = x0, S0
        self._init_startup(exp)
        self.sqrt_q_finite = bool(np.all(np.isfinite(exp.sqrt_q)))

        samples = list(range(0, steps + 1, exp.record_every))
        if samples[-1] != steps:
            samples.append(steps)
        self.samples = samples
        self.is_sample = np.zeros(steps + 1, dtype=bool)
        self.is_sample[samples] = True
        n_rec = len(samples)
        self.rec = {
            "x_true": np.empty((n_rec, exp.truth_model.nx)),
            "x_est": np.empty((n_rec, nx_f)),
            "p_diag": np.empty((n_rec, nx_f)),
            "u": np.empty(n_rec),
            "u_ref": np.empty(n_rec),
            "y": np.full((n_rec, ny), np.nan),
            "nees": np.full(n_rec, np.nan),
        }
        groups = exp.filter_model.measurement_groups
        self.nis_names = (*groups, "all")
        self.nis_rows = (*groups.values(), tuple(range(ny)))
        self.nis_parts: list[tuple[np.ndarray, np.ndarray]] = []
        self.slot = 0
        self.fallbacks = self.updates = 0
        self.divergence: dict | None = None

    # ------------------------------------------------------------------ pieces
    def _measurements(self, k0: int, k1: int, X: np.ndarray, U_prev: np.ndarray):
        """Noisy measurements at the measurement steps in [k0, k1) (truth ``X[k - k0]``,
        control ``U_prev[k - k0]`` applied up to k), drawn in step order."""
        exp, me = self.exp, self.exp.measure_every
        ks = np.arange(k0 + (-k0) % me, k1, me)
        if ks.size == 0:
            return ks, None
        M = self.n_meas
        xs = np.zeros((X.shape[1], M))
        nus, ups = np.zeros((1, M)), np.zeros((1, M))
        xs[:, :ks.size] = X[ks - k0].T
        nus[0, :ks.size] = self.nus[ks]
        ups[0, :ks.size] = U_prev[ks - k0]
        clean = np.reshape(self.measure(xs, nus, ups), (-1, M))[:, :ks.size].T
        noise = exp.rng.standard_normal((ks.size, clean.shape[1]))
        return ks, clean + self.noise_std * noise

    def _truth_python(self, k: int, x, u: float):
        """One interval of the truth by :meth:`TruthStepper.step`; (state, failure)."""
        step_s = self.exp.scenario.filter.step_s
        try:
            x_new = self.truth.step(x, self.nus[k], u)
        except RuntimeError as exc:  # CVODES gives up on a runaway state
            if "KeyboardInterrupt" in str(exc):  # Ctrl-C inside the integrator
                raise KeyboardInterrupt from None
            return None, f"truth integrator failed (t = {(k + 1) * step_s:.0f} s, u = " \
                         f"{u:.4g}): {str(exc).splitlines()[-1][:120]}"
        if not np.all(np.isfinite(x_new)):
            return None, f"truth state non-finite (t = {(k + 1) * step_s:.0f} s)"
        return x_new, None

    def _control_failure(self, k: int, u: float) -> dict:
        return {"step": k, "stage": "control", "reason": f"the feedback current is {u}"}

    def _advance_truth(self, k0: int, count: int, U: np.ndarray | None):
        """Truth through the steps k0 ... k0 + count - 1.

        ``U`` holds the controls (None: exact feedback, computed here from the truth).
        Returns the states at k0 ... k0 + count (rows; fewer after a failure), the controls
        used, and the first failure as ``(k, stage, reason)`` or None.
        """
        exp = self.exp
        X = np.empty((count + 1, self.x_true.size))
        X[0] = self.x_true
        U_used = np.empty(count) if U is None else U[:count].copy()
        if self.repeated is not None:
            if U is None:  # exact feedback on a repeated truth reads it at every step
                X[:] = self.repeated.interpolate(self.nus[k0:k0 + count + 1])
            else:
                # only the rows a measurement, a sample or the next chunk reads; the others
                # stay NaN, so a read of one would show
                ks = np.arange(k0, k0 + count + 1)
                need = self.is_sample[ks] | (ks % exp.measure_every == 0)
                need[-1] = True
                X[:] = np.nan
                X[need] = self.repeated.interpolate(self.nus[ks[need]])
            if U is None:
                for j in range(count):
                    k = k0 + j
                    u = self._feedback(k, X[j])
                    if not math.isfinite(u):
                        return X[:j + 1], U_used[:j], (k, _CONTROL, self._control_failure(k, u))
                    U_used[j] = u
            return X, U_used, None
        j = 0
        while j < count:
            if self.truth_chunk is not None and self.truth.whole_step_ready():
                # whole-interval steps, as many as are accepted; the first rejected one is
                # redone below by the adaptive loop
                N, m = self.chunk, count - j
                ks = np.arange(k0 + j, k0 + j + N).clip(max=exp.steps)
                u_given = np.zeros((1, N))
                if U is None:
                    u_given[0] = self.u_ref[ks]
                else:
                    u_given[0, :m] = U[j:count]
                Xc, err, uc = self.truth_chunk(X[j], self.nus[ks][None, :], u_given,
                                               (self.use_law[ks] if U is None
                                                else np.zeros(N))[None, :], exp.gains)
                Xc = np.reshape(Xc, (-1, N))[:, :m].T
                err, uc = np.ravel(err)[:m], np.ravel(uc)[:m]
                ok = np.isfinite(err) & (err <= 1.0) & np.all(np.isfinite(Xc), axis=1)
                if U is None:
                    fb = self.use_law[k0 + j:k0 + count] > 0
                    bad_u = _first(fb & ~np.isfinite(uc))
                    if bad_u is not None:
                        ok[bad_u:] = False
                good = m if np.all(ok) else int(np.argmin(ok))
                X[j + 1:j + 1 + good] = Xc[:good]
                U_used[j:j + good] = uc[:good]
                self.truth.count_whole_steps(good)
                j += good
                if j == count:
                    break
                u = float(uc[good])
            else:
                k = k0 + j
                u = self._feedback(k, X[j]) if U is None else float(U[j])
            k = k0 + j
            if U is None and self.use_law[k] and not math.isfinite(u):
                return X[:j + 1], U_used[:j], (k, _CONTROL, self._control_failure(k, u))
            x_new, reason = self._truth_python(k, X[j], u)
            if x_new is None:
                return X[:j + 1], U_used[:j + 1], (k, _TRUTH, {"step": k + 1, "stage": "truth",
                                                               "reason": reason})
            X[j + 1], U_used[j] = x_new, u
            j += 1
        return X, U_used, None

    def _nmpc_plan(self, k0: int, m: int, x) -> np.ndarray:
        """The controls of the steps k0 ... k0 + m - 1 under the NMPC: a decision from
        ``x`` (the state at k0) when k0 starts a control interval at or after the
        feedback step, held until the next (as an offset from the reference law,
        :meth:`~tetherocp.nmpc.NmpcController.applied`); the reference law before the
        first."""
        exp = self.exp
        kk = np.arange(k0, k0 + m).clip(max=exp.steps)
        if self.use_law[kk[0]] and k0 % self.nmpc.interval_steps == 0:
            self.nmpc_u = self.nmpc(x, self.nus[kk[0]]) if np.all(np.isfinite(x)) \
                else math.nan
        if self.nmpc_u is None:
            return self.u_ref[kk].copy()
        return np.where(self.use_law[kk] > 0, self.nmpc.applied(self.u_ref[kk], self.nmpc_u),
                        self.u_ref[kk])

    def _run_filter_nmpc(self, k0: int, m: int, ks, Y):
        """The filtered NMPC over the steps k0 ... k0+m-1 (one measurement at most, at
        k0): the update, the NMPC's decision from the updated estimate, then the filter's
        predictions under the held control, as :meth:`_run_filter` returns them."""
        exp = self.exp
        x, S = self.x_est, self.S
        upd = None
        if ks.size:
            nu = self.nus[k0]
            upd = self.update(x, S, Y[0], [nu, self.u_prev], exp.sqrt_r)
            x, S = np.ravel(upd[0]), np.tril(upd[1])
        ok = np.all(np.isfinite(x)) and np.all(np.isfinite(S))
        U = self._nmpc_plan(k0, m, x if ok else np.full_like(x, np.nan))
        x_prev, S_prev = self.x_est, self.S
        self.x_est, self.S = x, S  # the chunk predicts from the updated estimate
        try:
            f, _ = self._run_filter(k0, m, np.zeros(0, dtype=int), None, U)
        finally:
            self.x_est, self.S = x_prev, S_prev
        if upd is not None:
            f["x_upd"][0], f["S_upd"][0] = x, S
            f["ok_u"][0] = float(np.ravel(upd[2])[0])
            f["innov"][0], f["Sy"][0] = np.ravel(upd[3]), np.tril(upd[4])
            f["has"][0] = True
        use = self.use_law[np.arange(k0, k0 + m).clip(max=exp.steps)]
        return f, self._first_filter_failure(k0, m, f, use)

    def _feedback(self, k: int, x) -> float:
        """The control at step k: the truth feedback from the feedback step on."""
        if not self.use_law[k]:
            return float(self.u_ref[k])
        return float(self.controller(x, self.nus[k], self.exp.gains)[0])

    def _run_filter(self, k0: int, m: int, ks, Y, U: np.ndarray | None):
        """The filter (and, in filtered mode, the controller) over the steps k0 ... k0+m-1.

        Returns the chunk's outputs as per-step arrays and the first failure as
        ``(k, stage, divergence)`` or None.
        """
        exp, N = self.exp, self.chunk
        ny = exp.ukf.ny
        kk = np.arange(k0, k0 + N).clip(max=exp.steps)
        Yc, has = np.zeros((ny, N)), np.zeros((1, N))
        if ks.size:
            Yc[:, ks - k0] = Y.T
            has[0, ks - k0] = 1.0
        u_given = np.zeros((1, N))
        u_given[0] = self.u_ref[kk]
        use = self.use_law[kk][None, :] if exp.mode == "filtered" else np.zeros((1, N))
        if U is not None:
            u_given[0, :U.size] = U
        out = self.filter(self.x_est, self.S, self.u_prev, Yc, has, self.nus[kk][None, :],
                          u_given, use, exp.gains, self.sqrt_q_at(k0), exp.sqrt_r)
        f = self._filter_arrays(out, N, m, has)
        return f, self._first_filter_failure(k0, m, f, use[0])

    # ------------------------------------------------------------ ensemble start-up
    def _init_startup(self, exp: Experiment) -> None:
        """The members of ``filter.startup = "ensemble"`` (the Monte Carlo transform of
        :mod:`tetherocp.estimation.ensemble`) over the first ``startup_s`` seconds.

        Their draws come from a generator of their own (seeded by ``run.seed`` and a fixed
        tag), so the truth's and the sensors' noise are those of the same seed without a
        start-up.
        """
        cfg = exp.scenario.filter
        self.schedule = cfg.noise_schedule if self.filtering else "constant"
        self.startup_steps = 0
        if self.ensemble is None:
            return
        self.ens_rng = np.random.default_rng([exp.scenario.run.seed, _ENSEMBLE_STREAM])
        # Whole measurement intervals: a filtered-mode chunk starts at a measurement.
        me = exp.measure_every
        intervals = math.ceil(cfg.startup_s / cfg.step_s / me - 1e-9)
        self.startup_steps = min(exp.steps + 1, intervals * me)
        self.members = self.ens_rng.standard_normal((exp.filter_model.nx, cfg.startup_members))
        self.members = self.x_est[:, None] + self.S @ self.members
        self.ens_law = Kernel(exp.controller.function) if exp.mode == "filtered" else None

    def phase_end(self, k0: int) -> int:
        """The first step after k0's phase: the ensemble start-up's end, or the next
        measurement while the process noise follows a schedule (it changes at
        measurements), or the run's end."""
        if k0 < self.startup_steps:
            return self.startup_steps
        if self.schedule != "constant":
            me = self.exp.measure_every
            return (k0 // me + 1) * me
        return self.exp.steps + 1

    def sqrt_q_at(self, k: int) -> np.ndarray:
        """The process-noise root the filter uses from step k (``filter.noise_schedule``).

        ``"constant"``: the scenario's. ``"decaying"``: scaled by the root of
        1 + (s − 1) e^(−t / τ), s = ``startup_noise_scale``, τ = ``startup_s``: a start-up
        level that fades into the scenario's Q. ``"adaptive"``: scaled by the root of
        max(1, mean NIS per measured row over the last ``adaptive_window`` fusions), the
        innovations' own covariance matching (Q grows while the innovations are larger
        than the filter predicts, and returns to the scenario's when they are not).
        """
        exp, cfg = self.exp, self.exp.scenario.filter
        if self.schedule == "constant":
            return exp.sqrt_q
        if self.schedule == "decaying":
            t = k * cfg.step_s
            factor = 1.0 + (cfg.startup_noise_scale - 1.0) * math.exp(-t / cfg.startup_s)
        else:
            recent = [p[1][:, -1] for p in self.nis_parts[-cfg.adaptive_window:]]
            values = np.concatenate(recent)[-cfg.adaptive_window:] if recent else np.zeros(0)
            factor = max(1.0, float(np.mean(values)) / exp.ukf.ny) if values.size else 1.0
        return math.sqrt(factor) * exp.sqrt_q

    def _filter_path(self, k0: int):
        return self._run_ensemble if k0 < self.startup_steps else self._run_filter

    def _run_ensemble(self, k0: int, m: int, ks, Y, U: np.ndarray | None):
        """The ensemble filter over the steps k0 ... k0+m-1, as :meth:`_run_filter`."""
        exp, ens, rng = self.exp, self.ens, self.ens_rng
        nx, ny, N = self.ensemble.nx, self.ensemble.ny, self.ensemble.members
        # NaN where a step is not reached (after a non-finite ensemble): read as a failure
        f = {"x_next": np.full((m, nx), np.nan), "S_next": np.full((m, nx, nx), np.nan),
             "u": np.full(m, np.nan), "x_upd": np.full((m, nx), np.nan),
             "S_upd": np.full((m, nx, nx), np.nan),
             "ok_u": np.ones(m), "ok_p": np.ones(m), "innov": np.zeros((m, ny)),
             "Sy": np.zeros((m, ny, ny)), "has": np.zeros(m, dtype=bool)}
        at = dict(zip(ks.tolist(), range(len(ks)), strict=True)) if len(ks) else {}
        X, u_prev = self.members, self.u_prev
        for j in range(m):
            k = k0 + j
            nu = self.nus[min(k, exp.steps)]
            if k in at:
                W = rng.standard_normal((ny, N))
                X, innov, Sy = (np.asarray(v) for v in ens["update"](X, Y[at[k]], W,
                                                                     [nu, u_prev], exp.sqrt_r))
                f["innov"][j], f["Sy"][j], f["has"][j] = innov.ravel(), Sy, True
            mean, S, ok = ens["moments"](X)
            f["x_upd"][j], f["S_upd"][j] = np.ravel(mean), np.tril(np.asarray(S))
            f["ok_u"][j] = float(np.ravel(ok)[0])
            if U is not None:
                u = float(U[j])
            elif self.use_law[min(k, exp.steps)]:
                u = float(np.ravel(self.ens_law(f["x_upd"][j], nu, exp.gains))[0])
            else:
                u = float(self.u_ref[min(k, exp.steps)])
            f["u"][j] = u
            if k < exp.steps:
                Z = rng.standard_normal((self.ensemble.nq, N))
                X = np.asarray(ens["predict"](X, Z, [nu, u], self.sqrt_q_at(k)))
            mean, S, ok = ens["moments"](X)
            f["x_next"][j], f["S_next"][j] = np.ravel(mean), np.tril(np.asarray(S))
            f["ok_p"][j] = float(np.ravel(ok)[0])
            u_prev = u
            if not np.all(np.isfinite(X)):
                break
        self.members = X
        use = self.use_law[np.arange(k0, k0 + m).clip(max=exp.steps)] \
            if exp.mode == "filtered" else np.zeros(m)
        return f, self._first_filter_failure(k0, m, f, use)

    def _filter_arrays(self, out, N: int, m: int, has: np.ndarray) -> dict:
        """The first m steps of a chunk's filter outputs (of N) as per-step arrays."""
        exp = self.exp
        nx, ny = exp.ukf.nx, exp.ukf.ny
        X_next, S_next, u, X_upd, S_upd, ok_u, ok_p, innov, Sy = out
        return {
            "x_next": np.reshape(X_next, (nx, N))[:, :m].T,
            "S_next": np.reshape(S_next, (nx, N * nx)).reshape(nx, N, nx)[:, :m].transpose(1, 0, 2),
            "u": np.ravel(u)[:m],
            "x_upd": np.reshape(X_upd, (nx, N))[:, :m].T,
            "S_upd": np.reshape(S_upd, (nx, N * nx)).reshape(nx, N, nx)[:, :m].transpose(1, 0, 2),
            "ok_u": np.ravel(ok_u)[:m], "ok_p": np.ravel(ok_p)[:m],
            "innov": np.reshape(innov, (ny, N))[:, :m].T,
            "Sy": np.reshape(Sy, (ny, N * ny)).reshape(ny, N, ny)[:, :m].transpose(1, 0, 2),
            "has": np.ravel(has)[:m] > 0,
        }

    def _bad_filter_steps(self, k0: int, f: dict, use: np.ndarray) -> np.ndarray:
        """Whether each step of a chunk's filter outputs ``f`` (from step k0) has a bad
        value at any stage."""
        exp, n, m = self.exp, self.exp.filter_model.n, f["u"].size
        finite = lambda a: np.isfinite(a.reshape(m, -1)).all(axis=1)  # noqa: E731
        rate = lambda a: np.abs(a[:, 2 * n:]).max(axis=1, initial=0.0) > RATE_BOUND  # noqa: E731
        kk = np.arange(k0, k0 + m).clip(max=exp.steps)
        bad = f["has"] & ~(finite(f["x_upd"]) & finite(f["S_upd"]) & finite(f["innov"])
                           & finite(f["Sy"]))
        bad |= f["has"] & rate(f["x_upd"])
        if exp.mode == "filtered":
            bad |= (use[:m] > 0) & ~np.isfinite(f["u"])
        bad |= (np.arange(k0, k0 + m) < exp.steps) & (
            ~(np.isfinite(self.nus[kk]) & np.isfinite(f["u"]) & self.sqrt_q_finite
              & finite(f["x_next"]) & finite(f["S_next"])) | rate(f["x_next"]))
        return bad

    def _first_filter_failure(self, k0: int, m: int, f: dict, use: np.ndarray):
        """The first bad stage of a chunk's filter outputs, in the order the step meets
        them, as ``(k, stage, divergence)``, or None: the steps with any bad value are
        flagged at once, then the first of them is read stage by stage."""
        j = _first(self._bad_filter_steps(k0, f, use))
        return None if j is None else self._filter_stage(k0 + j, j, f, use[j] > 0)

    def _filter_stage(self, k: int, j: int, f: dict, feedback: bool):
        """The first bad stage of filter step ``j`` of a chunk (step k of the run)."""
        exp, n = self.exp, self.exp.filter_model.n
        if f["has"][j]:
            bad = _unfinite(x=f["x_upd"][j], S=f["S_upd"][j], innovation=f["innov"][j],
                            Sy=f["Sy"][j])
            if bad is not None:
                return k, _UPDATE, self._filter_failure(k, "update", bad)
            rate = self._rate(f["x_upd"][j], n)
            if rate is not None:
                return k, _UPDATE_BOUND, self._bound_failure(k, rate)
        if exp.mode == "filtered" and feedback and not math.isfinite(f["u"][j]):
            return k, _CONTROL, self._control_failure(k, float(f["u"][j]))
        if not (math.isfinite(self.nus[k]) and math.isfinite(f["u"][j])):
            return k, _PREDICT, self._filter_failure(k + 1, "predict", "p_f")
        if not self.sqrt_q_finite:
            return k, _PREDICT, self._filter_failure(k + 1, "predict", "sqrtQ")
        bad = _unfinite(x=f["x_next"][j], S=f["S_next"][j])
        if bad is not None:
            return k, _PREDICT, self._filter_failure(k + 1, "predict", bad)
        return k, _PREDICT_BOUND, self._bound_failure(k + 1, self._rate(f["x_next"][j], n))

    @staticmethod
    def _rate(x: np.ndarray, n: int) -> float | None:
        rates = np.abs(x[2 * n:])
        if rates.size and float(rates.max()) > RATE_BOUND:
            return float(rates.max())
        return None

    @staticmethod
    def _filter_failure(k: int, stage: str, what: str) -> dict:
        return {"step": k, "stage": stage,
                "reason": str(NonFiniteFilterError(k, stage, f"{what} is not finite"))}

    @staticmethod
    def _bound_failure(k: int, rate: float) -> dict:
        return {"step": k, "stage": "estimate",
                "reason": f"estimated rate {rate:.3g} per unit nu exceeds the bound "
                          f"{RATE_BOUND:g}"}

    # ------------------------------------------------------------------- chunk
    def advance(self, k0: int, k1: int) -> None:
        """The steps k0 ... k1 - 1 (the last of the run has no truth step or prediction)."""
        exp = self.exp
        m = k1 - k0
        n_adv = m - 1 if k1 == exp.steps + 1 else m  # steps with a truth step and a predict
        f = None
        if exp.mode == "filtered":
            # the measurement at k0 (the chunk ends before the next one), then the filter
            # and controller, then the truth under their controls
            ks, Y = self._measurements(k0, k0 + 1, self.x_true[None, :],
                                       np.array([self.u_prev]))
            first_f = None
            if ks.size and not np.all(np.isfinite(Y)):
                first_f = (k0, _UPDATE, {"step": k0, "stage": "update", "reason": str(
                    NonFiniteFilterError(k0, "update", f"measurement y = {Y[0]} is not "
                                         "finite"))})
                f = None
            elif self.nmpc is not None:
                f, first_f = self._run_filter_nmpc(k0, m, ks, Y)
            else:
                f, first_f = self._filter_path(k0)(k0, m, ks, Y, None)
            # the truth runs through the last step whose control is sound
            limit = n_adv
            if first_f is not None:
                limit = min(limit, first_f[0] - k0 + (first_f[1] > _CONTROL))
            X, U, first_t = self._advance_truth(k0, limit, f["u"] if f is not None else None)
        else:
            # the truth first (its controls are known, or fed back from it), then the
            # measurements it gives, then the filter following the same controls
            plan = None
            if self.nmpc is not None:  # the interval's control from the truth at k0
                plan = self._nmpc_plan(k0, m, self.x_true)
            X, U, first_t = self._advance_truth(k0, n_adv, plan if plan is not None else
                                                None if self.feedback_on_truth
                                                else self.u_ref[k0:k0 + n_adv])
            if plan is not None and k1 == exp.steps + 1 and first_t is None:
                U = np.append(U, plan[m - 1])
                if not math.isfinite(U[-1]):
                    first_t = (exp.steps, _CONTROL, self._control_failure(exp.steps, U[-1]))
            elif k1 == exp.steps + 1 and first_t is None:
                U = np.append(U, self._feedback(exp.steps, X[-1]) if self.feedback_on_truth
                              else self.u_ref[exp.steps])
                if self.feedback_on_truth and self.use_law[exp.steps] and \
                        not math.isfinite(U[-1]):
                    first_t = (exp.steps, _CONTROL, self._control_failure(exp.steps, U[-1]))
            valid = X.shape[0]  # steps whose truth is known
            U_prev = np.concatenate([[self.u_prev], U])
            ks, Y = self._measurements(k0, k0 + min(valid, m), X, U_prev)
            first_f = None
            if self.filtering:
                Uf = np.zeros(m)
                Uf[:U.size] = U
                f, first_f = self._filter_path(k0)(k0, m, ks, Y, Uf)
        events = [e for e in (first_f, first_t) if e is not None]
        first = min(events, key=lambda e: (e[0], e[1])) if events else None
        # the steps that completed, and whether the sample of the last one was recorded
        end = m if first is None else first[0] - k0
        recorded = end + (first is not None and first[1] > _CONTROL)
        if exp.mode == "filtered":
            u_steps = f["u"] if f is not None else np.zeros(0)
        else:
            u_steps = U
        self._record(k0, recorded, X, u_steps, ks, Y, f)
        self._count(k0, end, first, f)
        if first is not None:
            self.divergence = first[2]
            return
        self.x_true = X[n_adv]
        self.u_prev = float(u_steps[m - 1])
        if f is not None:
            self.x_est, self.S = f["x_next"][m - 1].copy(), f["S_next"][m - 1].copy()

    def closed_ready(self, k0: int) -> bool:
        """Whether :meth:`advance_closed` can run from step k0: filtered mode, a DOP853
        truth at whole intervals, and a whole closed-loop chunk before the last step."""
        return (self.closed is not None and k0 >= self.startup_steps
                and self.schedule == "constant"
                and k0 + self.closed_steps <= self.exp.steps and self.truth.whole_step_ready())

    def advance_closed(self, k0: int) -> int:
        """The steps from k0 (a measurement step) by one closed-loop chunk.

        The steps before the measurement interval of the chunk's first irregular step (a
        truth step not accepted, a bad filter value, a non-finite measurement) are kept;
        that interval and the ones after it are left to :meth:`advance`, which replays
        them (the measurement noise drawn for them is drawn again). Returns the step to
        continue from (k0 when no step was kept).
        """
        exp, N, me = self.exp, self.closed_steps, self.exp.measure_every
        ks = np.arange(k0, k0 + N)
        meas = ks % me == 0
        rng_state = exp.rng.bit_generator.state
        noise = np.zeros((exp.ukf.ny, N))
        noise[:, meas] = exp.rng.standard_normal((int(meas.sum()), exp.ukf.ny)).T
        use = self.use_law[ks]
        out = self.closed(self.x_true, self.x_est, self.S, self.u_prev, noise,
                          meas[None, :].astype(float), self.nus[ks][None, :],
                          self.u_ref[ks][None, :], use[None, :], exp.gains, exp.sqrt_q,
                          exp.sqrt_r, self.noise_std)
        Xt, Y, err = np.reshape(out[0], (-1, N)).T, np.reshape(out[4], (-1, N)).T, np.ravel(out[5])
        f = self._filter_arrays((*out[1:4], *out[6:]), N, N, meas)
        irregular = self._bad_filter_steps(k0, f, use)
        irregular |= ~(np.isfinite(err) & (err <= 1.0) & np.isfinite(Xt).all(axis=1))
        irregular |= meas & ~np.isfinite(Y).all(axis=1)
        j = _first(irregular)
        count = N if j is None else me * (j // me)
        if count < N:
            exp.rng.bit_generator.state = rng_state
            exp.rng.standard_normal((int(meas[:count].sum()), exp.ukf.ny))
        if count == 0:
            return k0
        f = {key: value[:count] for key, value in f.items()}
        X = np.vstack([self.x_true[None, :], Xt[:count]])
        ks_y = ks[:count][meas[:count]]
        self._record(k0, count, X, f["u"], ks_y, Y[ks_y - k0], f)
        self._count(k0, count, None, f)
        self.truth.count_whole_steps(count)
        self.x_true = X[count]
        self.u_prev = float(f["u"][count - 1])
        self.x_est, self.S = f["x_next"][count - 1].copy(), f["S_next"][count - 1].copy()
        return k0 + count

    def _record(self, k0, count, X, U, ks, Y, f) -> None:
        """The samples at the steps k0 ... k0 + count - 1."""
        rec, exp = self.rec, self.exp
        n_f = exp.filter_model.n
        js = np.flatnonzero(self.is_sample[k0:k0 + count])
        slots = np.arange(self.slot, self.slot + js.size)
        rec["x_true"][slots] = X[js]
        rec["u"][slots], rec["u_ref"][slots] = U[js], self.u_ref[k0 + js]
        if Y is not None and len(ks):
            # the measurements that fall on samples, into those samples' slots
            at = np.searchsorted(k0 + js, ks)
            hit = at < js.size
            hit[hit] = k0 + js[at[hit]] == ks[hit]
            rec["y"][slots[at[hit]]] = Y[hit]
        if f is not None:
            rec["x_est"][slots] = f["x_upd"][js]
            S = np.ascontiguousarray(f["S_upd"][js])
            rec["p_diag"][slots] = np.einsum("sij,sij->si", S, S)
            if js.size:
                rec["nees"][slots] = _nees(f["x_upd"][js], f["S_upd"][js],
                                           _truth_at_filter(exp, X[js]), n_f)
        else:
            rec["x_est"][slots] = np.nan
            rec["p_diag"][slots] = np.nan
        self.slot += js.size

    def _count(self, k0, end, first, f) -> None:
        """Updates and factorisation fallbacks of the steps that completed."""
        if f is None:
            return
        m = f["u"].size
        upd = np.zeros(m, dtype=bool)
        prd = np.zeros(m, dtype=bool)
        upd[:end] = True
        prd[:end] = True
        if first is not None and first[0] - k0 < m:
            j = first[0] - k0
            upd[j] = first[1] > _UPDATE
            prd[j] = first[1] > _PREDICT
        prd &= np.arange(k0, k0 + m) < self.exp.steps
        upd &= f["has"]
        self.updates += int(upd.sum())
        js = np.flatnonzero(upd)
        if js.size:
            self.nis_parts.append((k0 + js, _nis(f["innov"][js], f["Sy"][js], self.nis_rows)))
        self.fallbacks += int(np.sum(upd & (f["ok_u"] == 0.0)) + np.sum(prd & (f["ok_p"] == 0.0)))
