"""Everything a run needs, built from a scenario: models, filter, controller, initial states.

Conventions (choices the paper leaves open, stated once here):

* The filter predicts every ``filter.step_s`` seconds (h = ω·step in true anomaly) with an
  RK4 step of the filter model; measurements arrive every ``measurement_interval_s``.
* Process noise: ``filter.process_noise`` names how the paper's Q enters the filter
  (``"held"`` by default: a perturbation of the state equations held over the step and
  carried through the augmented sigma points); the readings are derived in
  :mod:`tetherocp.simulation.noise`.
* The control is held over each filter step (zero-order hold) in the truth model and in the
  filter's process model; a measurement at step k sees the control applied just before k.
* Initial states: the truth starts at the equilibrium or at the reference orbit's state at
  ν = 0, rotated by the offsets and perturbed by N(0, σ) on every component; the filter
  starts at the truth state resampled to its own n, plus N(0, initial_error_std) on every
  component (``filter.initial_error = "independent"``, the paper's) or one draw each for
  the angles θ, φ and the rates θ', φ' applied to every segment (``"rigid"``: the chain
  stays as straight as the truth's, a shape-consistent error). One generator seeded by
  ``run.seed`` draws, in order: the truth perturbation,
  the filter's initial error, then the measurement noise, so runs that differ only in a
  noise level see the same standard-normal draws.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from tetherocp.control import EnergyRateController, ReferenceEnergy
from tetherocp.estimation import (
    CubatureSigmaPoints,
    SigmaPoints,
    SimplexSigmaPoints,
    SquareRootUKF,
)
from tetherocp.models import TetherModel
from tetherocp.problem import ProblemError
from tetherocp.scenario import FilterSettings, Scenario
from tetherocp.simulation.initial import bow_state, offset_state, resample_state
from tetherocp.simulation.noise import (
    filter_functions,
    process_noise_factor,
    process_noise_root,
    process_noise_variances,
)
from tetherocp.simulation.truth import TruthStepper

#: Uniform samples of the reference orbit used to fit the controller's Fourier series.
REFERENCE_SAMPLES = 512


@dataclass
class Experiment:
    """A scenario made concrete.

    Attributes
    ----------
    scenario : Scenario
        The validated scenario.
    truth_model, filter_model : TetherModel
        The truth's and the filter's models (their n may differ).
    reference : PeriodicOrbit or None
        The stored orbit the run repeats or tracks.
    h : float
        Filter step in true anomaly, rad.
    steps : int
        Number of filter steps in the run.
    measure_every : int
        Filter steps between measurements.
    record_every : int
        Filter steps between recorded samples.
    ukf : SquareRootUKF
        The filter, its process model an RK4 step of ``filter_model`` over h.
    sqrt_q, sqrt_r : numpy.ndarray
        Lower-triangular noise roots added per step / per measurement.
    x_true0, x_est0, s0 : numpy.ndarray
        Initial truth, initial estimate and the initial covariance factor.
    controller : EnergyRateController, NmpcController or None
        The feedback law (``control.law``); None in open loop.
    feedback_step : int
        First filter step at which the feedback acts (``control.start_s``); before it the
        reference control is applied while the filter settles.
    gains : numpy.ndarray
        [k1, k2].
    truth : TruthStepper or None
        None when the truth repeats the reference orbit.
    rng : numpy.random.Generator
        The run's generator, advanced past the initial draws.
    """

    scenario: Scenario
    truth_model: TetherModel
    filter_model: TetherModel
    reference: object
    h: float
    steps: int
    measure_every: int
    record_every: int
    ukf: SquareRootUKF
    sqrt_q: np.ndarray
    sqrt_r: np.ndarray
    x_true0: np.ndarray
    x_est0: np.ndarray
    s0: np.ndarray
    controller: EnergyRateController | None
    feedback_step: int
    gains: np.ndarray
    truth: TruthStepper | None
    rng: np.random.Generator

    @property
    def mode(self) -> str:
        """Control mode: ``"open"``, ``"exact"`` or ``"filtered"``."""
        return self.scenario.control.mode

    def reference_law(self, nu):
        """u_ref(ν), in the model's control unit.

        Parameters
        ----------
        nu : casadi.SX or casadi.MX
            True anomaly, rad.

        Returns
        -------
        casadi.SX or casadi.MX
            The reference current (ε̄ for the dumbbell, A for the flexible tether).
        """
        return self.scenario.problem.current.expression(nu)


def noise_roots(scenario: Scenario, model: TetherModel, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Process-noise root of the scenario's reading, and the measurement-noise root.

    Parameters
    ----------
    scenario : Scenario
        The scenario (its ``[filter]`` process noise and ``[sensors]`` noise levels).
    model : TetherModel
        The filter model.
    h : float
        The filter's step in true anomaly, rad.

    Returns
    -------
    sqrt_q : numpy.ndarray
        Lower-triangular root of the process noise of one step (see
        :func:`~tetherocp.simulation.noise.process_noise_root`).
    sqrt_r : numpy.ndarray
        Diagonal root of the measurement noise: N for the tension components, m for the GPS.
    """
    cfg, sensors = scenario.filter, scenario.sensors
    sqrt_q = process_noise_root(model, cfg.process_noise_angle, cfg.process_noise_rate, h,
                                cfg.process_noise, cfg.process_noise_shape_angle,
                                cfg.process_noise_shape_rate)
    r = np.full(3, sensors.tension_std_N ** 2)
    if model.kind == "flexible":
        r = np.concatenate([r, np.full(3, sensors.gps_std_m ** 2)])
    return sqrt_q, np.diag(np.sqrt(r))


def sigma_scheme(filt: FilterSettings):
    """The sigma-point scheme of a scenario's ``[filter]`` table.

    Parameters
    ----------
    filt : FilterSettings
        The table (``sigma_points`` and the chosen set's parameters).

    Returns
    -------
    SigmaPoints, SimplexSigmaPoints or CubatureSigmaPoints
    """
    if filt.sigma_points == "simplex":
        return SimplexSigmaPoints(w0=filt.simplex_w0)
    if filt.sigma_points == "cubature":
        return CubatureSigmaPoints()
    return SigmaPoints(alpha=filt.alpha, beta=filt.beta, kappa=filt.kappa)


def _initial_factor(scenario: Scenario, model: TetherModel) -> np.ndarray:
    """Root of P0: ``initial_std`` σ I, or scale · Q (the paper's "P0 = 100 Q"), plus the
    covariance of the initial error draw when ``initial_covariance = "with_error"``."""
    cfg = scenario.filter
    if cfg.initial_std is not None:
        p0 = np.eye(model.nx) * cfg.initial_std ** 2
    elif cfg.process_noise_shape_angle is None and cfg.process_noise_shape_rate is None:
        scale = cfg.initial_covariance_scale
        q = process_noise_variances(model, cfg.process_noise_angle, cfg.process_noise_rate)
        # The scale multiplies the Q values as given, whatever the noise reading.
        p0 = np.diag(scale * q)
    else:
        F = process_noise_factor(model, cfg.process_noise_angle, cfg.process_noise_rate,
                                 cfg.process_noise_shape_angle, cfg.process_noise_shape_rate)
        p0 = cfg.initial_covariance_scale * (F @ F.T)
    if cfg.initial_covariance == "with_error":
        p0 = p0 + initial_error_covariance(model, cfg.initial_error_std, cfg.initial_error)
    try:
        return np.linalg.cholesky(p0)
    except np.linalg.LinAlgError:
        raise ProblemError(f"{scenario.source}: the initial covariance P0 is singular (a zero "
                           "process noise with filter.initial_covariance = 'as_given'); give "
                           "filter.initial_std or a positive Q") from None


def initial_error_covariance(model: TetherModel, std: float, kind: str) -> np.ndarray:
    """Covariance of :func:`initial_error`: σ² I, or σ² on every pair of segments within
    each of the four blocks (θ, φ, θ', φ') for the rigid draw.

    Parameters
    ----------
    model : TetherModel
        The filter model.
    std : float
        σ of each state's initial error (rad, rad per unit ν).
    kind : {"independent", "rigid"}
        How :func:`initial_error` draws it.

    Returns
    -------
    numpy.ndarray, shape (nx, nx)
        The covariance, rad² and (rad per unit ν)².
    """
    if kind == "independent":
        return np.eye(model.nx) * std**2
    return np.kron(np.eye(4), np.ones((model.n, model.n))) * std**2


def initial_error(model: TetherModel, std: float, kind: str,
                  rng: np.random.Generator) -> np.ndarray:
    """The filter's initial error: N(0, std) on every state, or one draw per block.

    ``"rigid"`` draws four numbers (θ, φ, θ', φ') and gives them to every segment, so the
    estimated chain is the truth's turned and spun as a whole: no kinks between segments.
    The draws come first from the generator in both cases.

    Parameters
    ----------
    model : TetherModel
        The filter model.
    std : float
        σ of each state's error (rad, rad per unit ν).
    kind : {"independent", "rigid"}
        One draw per state, or one per block shared by the segments.
    rng : numpy.random.Generator
        The run's generator.

    Returns
    -------
    numpy.ndarray, shape (nx,)
        The error to add to the true initial state.
    """
    n = model.n
    if kind == "independent":
        return rng.normal(0.0, 1.0, model.nx) * std
    if kind == "rigid":
        return np.repeat(rng.normal(0.0, 1.0, 4), n) * std
    raise ValueError(f"unknown initial error {kind!r}; expected 'independent' or 'rigid'")


def nmpc_horizon(scenario: Scenario, h: float) -> int:
    """Control intervals N of the NMPC's horizon (``horizon_steps``, or ``horizon_orbits``
    rounded to whole intervals, at least one; 0.1 orbit by default).

    Parameters
    ----------
    scenario : Scenario
        With ``control.law = "nmpc"``.
    h : float
        The filter's step in true anomaly, rad.

    Returns
    -------
    int
        The number of control intervals, at least 1.
    """
    ctrl = scenario.control
    if ctrl.horizon_steps is not None:
        return int(ctrl.horizon_steps)
    orbits = DEFAULT_HORIZON_ORBITS if ctrl.horizon_orbits is None else ctrl.horizon_orbits
    return max(1, int(round(orbits * 2 * math.pi / (h * ctrl.interval_steps))))


#: The NMPC's horizon when the scenario gives none: with the periodic LQR's cost-to-go as
#: terminal cost the horizon only has to cover the current limits' effect.
DEFAULT_HORIZON_ORBITS = 0.1


def build_nmpc(scenario: Scenario, reference, model: TetherModel, h: float):
    """The NMPC of ``scenario`` (``control.law = "nmpc"``) on ``model``.

    Parameters
    ----------
    scenario : Scenario
        The validated scenario.
    reference : PeriodicOrbit
        The orbit tracked; resampled to ``model``'s n when it has another.
    model : TetherModel
        The model the controller predicts with (the filter's, or the truth's for exact
        feedback).
    h : float
        The filter's step in true anomaly, rad.

    Returns
    -------
    tetherocp.nmpc.NmpcController
    """
    from tetherocp.nmpc import tether_nmpc

    ctrl = scenario.control
    uniform = 2 * np.pi * np.arange(REFERENCE_SAMPLES) / REFERENCE_SAMPLES
    states = reference.interpolate(uniform)
    ref_model = reference.problem.model
    if ref_model.n != model.n:
        states = np.array([resample_state(ref_model, x, model) for x in states])
    weights = {"angle": ctrl.weight_angle, "rate": ctrl.weight_rate,
               "shape_angle": ctrl.weight_shape_angle, "shape_rate": ctrl.weight_shape_rate,
               "current": ctrl.weight_current}
    bounds = [None if deg is None else math.radians(deg)
              for deg in (ctrl.theta_max_deg, ctrl.phi_max_deg)]
    return tether_nmpc(
        model, scenario.problem.current, states, h, ctrl.interval_steps,
        ctrl.rk4_steps or ctrl.interval_steps, nmpc_horizon(scenario, h), weights,
        scenario.problem.current.limits, *bounds, ctrl.bound_penalty, ctrl.terminal,
        ctrl.solver, ctrl.qp_solver)


def build_experiment(scenario: Scenario, reference=None) -> Experiment:
    """Build the models, filter, controller and initial states of ``scenario``.

    Parameters
    ----------
    scenario : Scenario
        A validated scenario.
    reference : PeriodicOrbit, optional
        The reference orbit, if already loaded (else read from ``scenario.reference_path``).

    Returns
    -------
    Experiment
        Everything a run needs: models, Functions, noise roots and initial states.

    Raises
    ------
    ProblemError
        When the scenario and the reference do not fit together.
    """
    from tetherocp.periodic.orbit import load as load_orbit

    run, truth_cfg, filt, ctrl = scenario.run, scenario.truth, scenario.filter, scenario.control
    truth_model = scenario.truth_problem().model
    filter_model = scenario.filter_problem().model
    params = scenario.problem.params
    h = params.omega_rad_s * filt.step_s
    steps = int(round(run.orbits * 2 * math.pi / h))
    measure_every = max(1, int(round(filt.measurement_interval_s / filt.step_s)))
    record_every = max(1, int(round(run.record_every_s / filt.step_s)))

    if reference is None and scenario.reference_path is not None:
        if not Path(scenario.reference_path).exists():
            raise ProblemError(f"{scenario.source}: reference orbit file "
                               f"{scenario.reference_path} does not exist (make solutions)")
        reference = load_orbit(scenario.reference_path)

    if reference is not None and (reference.problem.current != scenario.problem.current or
                                  replace(reference.problem.params, segments=1) !=
                                  replace(params, segments=1)):
        raise ProblemError(
            f"{scenario.source}: the reference orbit ({reference.problem.name}) was solved for "
            f"another tether, orbit or current law than the scenario's problem "
            f"({scenario.problem.name})"
        )
    rng = np.random.default_rng(run.seed)
    initial = truth_cfg.initial
    if initial == "equilibrium":
        x_true0 = truth_model.equilibrium()
    else:
        if reference.x.shape[1] != truth_model.nx:
            raise ProblemError(
                f"{scenario.source}: truth.initial = {initial!r} needs a reference orbit with "
                f"n = {truth_model.n}; the reference has n = {reference.x.shape[1] // 4}"
            )
        x_true0 = reference.x[0].copy()
    if initial == "repeat_reference" and (truth_cfg.perturbation_std_rad or
                                          truth_cfg.shape_disturbance_m or
                                          truth_cfg.in_plane_offset_deg or
                                          truth_cfg.out_of_plane_offset_deg):
        raise ProblemError(f"{scenario.source}: truth.initial = 'repeat_reference' repeats the "
                           "orbit exactly; perturbations and offsets are not allowed with it")
    x_true0 = offset_state(truth_model, x_true0, math.radians(truth_cfg.in_plane_offset_deg),
                           math.radians(truth_cfg.out_of_plane_offset_deg))
    x_true0 = bow_state(truth_model, x_true0, truth_cfg.shape_disturbance_m)
    x_true0 = x_true0 + rng.normal(0.0, 1.0, truth_model.nx) * truth_cfg.perturbation_std_rad
    x_est0 = resample_state(truth_model, x_true0, filter_model)
    x_est0 = x_est0 + initial_error(filter_model, filt.initial_error_std,
                                    filt.initial_error, rng)

    f, hy, augmented = filter_functions(filter_model, h, filt.process_noise)
    ukf = SquareRootUKF(f, hy, sigma=sigma_scheme(filt), augmented=augmented,
                        name=f"{filter_model.kind}{filter_model.n}")
    sqrt_q, sqrt_r = noise_roots(scenario, filter_model, h)

    controller = None
    if ctrl.mode != "open" and ctrl.law == "nmpc":
        controller = build_nmpc(scenario, reference, filter_model if ctrl.mode == "filtered"
                                else truth_model, h)
    elif ctrl.mode != "open":
        uniform = 2 * np.pi * np.arange(REFERENCE_SAMPLES) / REFERENCE_SAMPLES
        ref_energy = ReferenceEnergy.from_states(reference.problem.model,
                                                 reference.interpolate(uniform),
                                                 ctrl.lateral_reference)
        # The limits are the tether's (its problem file), switched on by the scenario.
        limits = scenario.problem.current.limits if ctrl.saturate else None
        feedback_model = filter_model if ctrl.mode == "filtered" else truth_model
        controller = EnergyRateController(feedback_model, scenario.problem.current, ref_energy,
                                          limits, lateral_reference=ctrl.lateral_reference,
                                          lateral_sign=ctrl.lateral_sign)
    truth = None
    if initial != "repeat_reference":
        truth = TruthStepper(truth_model.rhs, h, rtol=truth_cfg.rtol, atol=truth_cfg.rtol)
    return Experiment(
        scenario=scenario, truth_model=truth_model, filter_model=filter_model,
        reference=reference, h=h, steps=steps, measure_every=measure_every,
        record_every=record_every, ukf=ukf, sqrt_q=sqrt_q, sqrt_r=sqrt_r,
        x_true0=x_true0, x_est0=x_est0, s0=_initial_factor(scenario, filter_model),
        controller=controller, feedback_step=int(math.ceil(ctrl.start_s / filt.step_s - 1e-9)),
        gains=np.array([ctrl.k1, ctrl.k2]), truth=truth, rng=rng,
    )
