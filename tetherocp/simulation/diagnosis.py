"""Why a filter is inconsistent: the unscented transform against Monte Carlo, and what the
sensors can see.

Two measurements of a scenario's filter, each independent of the filter's own account:

* :func:`transform_check` propagates one Gaussian prior through the filter's own process
  and sensor Functions twice: by the filter's predict and update (the unscented transform
  of its sigma-point rule) and by Monte Carlo (the same Functions mapped over thousands of
  draws). Where the two disagree, the filter's predicted spread and mean are wrong before
  any measurement has been fused.
* :func:`observability_gramian` is the empirical observability Gramian of the truth model
  along the run's initial trajectory: how much each direction of the state moves the
  sensors over a window, against their noise. Its small eigenvalues are the directions the
  measurements cannot correct, where an error made early stays.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from tetherocp.codegen.kernel import Kernel
from tetherocp.simulation.experiment import Experiment

__all__ = ["GramianResult", "TransformCheck", "observability_gramian", "transform_check"]


@dataclass(frozen=True)
class TransformCheck:
    """The unscented transform of a prior against Monte Carlo, after ``steps`` predicts.

    Attributes
    ----------
    steps : int
        Filter steps propagated.
    samples : int
        Monte Carlo draws.
    state_spread : dict
        ``{"angles": r, "rates": r}``: sqrt(trace of the Monte Carlo covariance / trace of
        the filter's) over those states; above 1 the filter understates the spread.
    measurement_spread : dict
        Per sensor: the same ratio for the predicted measurement without its noise.
    measurement_bias : dict
        Per sensor: ``|mean of the transform - Monte Carlo mean|`` / the Monte Carlo spread
        (the rms of the rows' standard deviations).
    tension_mean_N : tuple
        (transform, Monte Carlo, noise-free at the prior's mean) of the measured tension's
        magnitude, N.
    """

    steps: int
    samples: int
    state_spread: dict
    measurement_spread: dict
    measurement_bias: dict
    tension_mean_N: tuple


def _prior(exp: Experiment, sigma_angle: float, sigma_rate: float):
    n = exp.filter_model.n
    std = np.concatenate([np.full(2 * n, sigma_angle), np.full(2 * n, sigma_rate)])
    return np.diag(std)


def transform_check(exp: Experiment, sigma_angle: float, sigma_rate: float,
                    steps: int = 1, samples: int = 2000, seed: int = 0,
                    x0: np.ndarray | None = None) -> TransformCheck:
    """The filter's transform of N(x0, diag(σ²)) through ``steps`` predicts and its sensors.

    Parameters
    ----------
    exp : Experiment
        The scenario made concrete (:func:`tetherocp.simulation.build_experiment`); its
        filter, process and sensor Functions are the ones checked.
    sigma_angle, sigma_rate : float
        Independent standard deviations of the prior on every angle (rad) and every rate
        (rad per unit ν).
    steps : int
        Filter steps to propagate (1 s each in the paper's set-up).
    samples : int
        Monte Carlo draws.
    seed : int
        Seed of the draws.
    x0 : numpy.ndarray, optional
        The prior's mean (default: the run's initial truth, resampled to the filter's n).

    Returns
    -------
    TransformCheck
    """
    ukf, model = exp.ukf, exp.filter_model
    x0 = np.asarray(_truth_at_filter(exp) if x0 is None else x0, dtype=float)
    S0 = _prior(exp, sigma_angle, sigma_rate)
    h = exp.h
    u0 = float(exp.reference_law(0.0))
    zero_q = np.zeros(np.shape(exp.sqrt_q))
    # The filter: its predict, then its update's predicted measurement (y = 0: the
    # innovation is -yhat; Sy Sy^T = P_yy + R, and R is additive).
    x, S = x0.copy(), S0.copy()
    for k in range(steps):
        x, S, _ = (np.asarray(v) for v in ukf.predict(x, S, [k * h, u0], zero_q))
        x = x.ravel()
    y0 = np.zeros(ukf.ny)
    _, _, _, innov, Sy = ukf.update(x, S, y0, [steps * h, u0], exp.sqrt_r)
    yhat_ut = -np.asarray(innov).ravel()
    Sy = np.asarray(Sy)
    pyy_ut = Sy @ Sy.T - exp.sqrt_r @ exp.sqrt_r.T
    P_ut = S @ S.T
    # Monte Carlo through the same Functions, mapped over the draws.
    rng = np.random.default_rng(seed)
    X = x0[:, None] + S0 @ rng.standard_normal((model.nx, samples))
    f, hy = _process_and_sensors(exp, samples)
    for k in range(steps):
        X = np.asarray(f(X, np.tile([[k * h], [u0]], (1, samples))))
    Y = np.asarray(hy(X, np.tile([[steps * h], [u0]], (1, samples))))
    P_mc, y_mc = np.cov(X), Y.mean(axis=1)
    pyy_mc = np.cov(Y)
    n = model.n
    ang, rate = np.arange(2 * n), np.arange(2 * n, 4 * n)

    def ratio(P_a, P_b, idx):
        return float(np.sqrt(np.trace(P_a[np.ix_(idx, idx)]) / np.trace(P_b[np.ix_(idx, idx)])))

    spread, bias = {}, {}
    for name, rows in model.measurement_groups.items():
        r = np.asarray(rows)
        spread[name] = ratio(pyy_mc, pyy_ut, r)
        scale = np.sqrt(np.mean(np.diag(pyy_mc)[r]))
        bias[name] = float(np.linalg.norm(yhat_ut[r] - y_mc[r]) / scale)
    _, hy1 = _process_and_sensors(exp, 1)
    clean = np.asarray(hy1(_mean_path(exp, x0, steps, u0), [[steps * h], [u0]])).ravel()
    return TransformCheck(
        steps=steps, samples=samples,
        state_spread={"angles": ratio(P_mc, P_ut, ang), "rates": ratio(P_mc, P_ut, rate)},
        measurement_spread=spread, measurement_bias=bias,
        tension_mean_N=(float(np.linalg.norm(yhat_ut[:3])), float(np.linalg.norm(y_mc[:3])),
                        float(np.linalg.norm(clean[:3]))))


def _truth_at_filter(exp: Experiment) -> np.ndarray:
    from tetherocp.simulation.initial import resample_state

    return resample_state(exp.truth_model, exp.x_true0, exp.filter_model)


def _process_and_sensors(exp: Experiment, count: int):
    """The filter's process step and noise-free sensors mapped over ``count`` states."""
    model, h = exp.filter_model, exp.h
    from tetherocp.simulation.noise import filter_functions

    f, hy, augmented = filter_functions(model, h, exp.scenario.filter.process_noise)
    x, p = ca.SX.sym("x", model.nx), ca.SX.sym("p", 2)
    if augmented:
        step = ca.Function("step", [x, p], [f(x, ca.DM.zeros(f.size1_in(1)), p)])
        sense = ca.Function("sense", [x, p], [hy(x, ca.DM.zeros(hy.size1_in(1)), p)])
    else:
        step, sense = f, hy
    return Kernel(step.map(count)), Kernel(sense.map(count))


def _mean_path(exp: Experiment, x0: np.ndarray, steps: int, u0: float) -> np.ndarray:
    f, _ = _process_and_sensors(exp, 1)
    x = x0[:, None]
    for k in range(steps):
        x = np.asarray(f(x, [[k * exp.h], [u0]]))
    return x


@dataclass(frozen=True)
class GramianResult:
    """Empirical observability Gramian of the sensors over a window.

    Attributes
    ----------
    gramian : numpy.ndarray, shape (nx, nx)
        W = Σ_k Δy_kᵀ R⁻¹ Δy_k / (2ε)² over the measurement times of the window, in the
        coordinates scaled by the prior's standard deviations (so W ≪ 1 in a direction means
        the window's measurements barely shrink the prior there).
    eigenvalues : numpy.ndarray
        Ascending.
    eigenvectors : numpy.ndarray
        Columns, in the same order.
    shape_fraction : numpy.ndarray
        For each eigenvector, the fraction of its (scaled) weight outside the rigid
        libration subspace (every segment the same angle and rate): 0 a rigid motion,
        1 a pure shape mode.
    measurements : int
        Measurement times in the window.
    """

    gramian: np.ndarray
    eigenvalues: np.ndarray
    eigenvectors: np.ndarray
    shape_fraction: np.ndarray
    measurements: int


def observability_gramian(exp: Experiment, window_s: float, sigma_angle: float,
                          sigma_rate: float, epsilon: float = 1e-6) -> GramianResult:
    """Empirical observability Gramian of the truth model from the run's initial state.

    Each direction e_i of the (prior-scaled) state is perturbed by ±ε, both propagated with
    the filter's process step and the current law, and the sensors' differences at every
    measurement of the window are weighed by R⁻¹.

    Parameters
    ----------
    exp : Experiment
        The scenario made concrete.
    window_s : float
        Length of the window, s.
    sigma_angle, sigma_rate : float
        The prior's standard deviations that scale the directions (rad, rad per unit ν).
    epsilon : float
        Perturbation, in units of those standard deviations.

    Returns
    -------
    GramianResult
    """
    model, h = exp.filter_model, exp.h
    nx, n = model.nx, model.n
    steps = int(round(window_s / exp.scenario.filter.step_s))
    D = np.diag(_prior(exp, sigma_angle, sigma_rate))
    x0 = _truth_at_filter(exp)
    X = np.hstack([x0[:, None] + epsilon * D[:, None] * np.eye(nx),
                   x0[:, None] - epsilon * D[:, None] * np.eye(nx)])
    f, hy = _process_and_sensors(exp, 2 * nx)
    r_inv = np.linalg.inv(exp.sqrt_r @ exp.sqrt_r.T)
    W = np.zeros((nx, nx))
    count = 0
    for k in range(steps + 1):
        nu = k * h
        u = float(exp.reference_law(nu))
        if k % exp.measure_every == 0:
            Y = np.asarray(hy(X, np.tile([[nu], [u]], (1, 2 * nx))))
            dY = (Y[:, :nx] - Y[:, nx:]) / (2 * epsilon)
            W += dY.T @ r_inv @ dY
            count += 1
        if k < steps:
            X = np.asarray(f(X, np.tile([[nu], [u]], (1, 2 * nx))))
    W = 0.5 * (W + W.T)
    vals, vecs = np.linalg.eigh(W)
    # The rigid subspace: in each of the four blocks the all-equal vector.
    rigid = np.zeros((nx, 4))
    for b in range(4):
        rigid[b * n:(b + 1) * n, b] = 1.0 / np.sqrt(n)
    inside = np.sum((rigid.T @ vecs) ** 2, axis=0)
    return GramianResult(W, vals, vecs, 1.0 - inside, count)
