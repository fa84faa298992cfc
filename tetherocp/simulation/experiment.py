"""Everything a run needs, built from a scenario: models, filter, controller, initial states.

Conventions (choices the paper leaves open, stated once here):

* The filter predicts every ``filter.step_s`` seconds (h = ω·step in true anomaly) with an
  RK4 step of the filter model; measurements arrive every ``measurement_interval_s``.
* Process noise: with ``process_noise_units = "per_unit_nu"`` (default) the paper's Q
  values are spectral densities in the nondimensional state units per unit true anomaly,
  and Q·h is added at each step; with ``"per_step"`` Q itself is added at each step.
* The control is held over each filter step (zero-order hold) in the truth model and in the
  filter's process model; a measurement at step k sees the control applied just before k.
* Initial states: the truth starts at the equilibrium or at the reference orbit's state at
  ν = 0, rotated by the offsets and perturbed by N(0, σ) on every component; the filter
  starts at the truth state resampled to its own n, plus N(0, initial_error_std) on every
  component. One generator seeded by ``run.seed`` draws, in order: the truth perturbation,
  the filter's initial error, then the measurement noise, so runs that differ only in a
  noise level see the same standard-normal draws.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import casadi as ca
import numpy as np

from tetherocp.control import EnergyRateController, ReferenceEnergy
from tetherocp.estimation import SigmaPoints, SquareRootUKF
from tetherocp.models import TetherModel, rk4_step
from tetherocp.problem import ProblemError
from tetherocp.scenario import Scenario
from tetherocp.simulation.initial import bow_state, offset_state, resample_state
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
    controller : EnergyRateController or None
        None in open loop.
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
    gains: np.ndarray
    truth: TruthStepper | None
    rng: np.random.Generator

    @property
    def mode(self) -> str:
        """Control mode: ``"open"``, ``"exact"`` or ``"filtered"``."""
        return self.scenario["control"]["mode"]

    def reference_law(self, nu):
        """u_ref(ν), in the model's control unit."""
        return self.scenario.problem.current.expression(nu)


def _filter_functions(model: TetherModel, h: float) -> tuple[ca.Function, ca.Function]:
    """Process f(x, p = [ν, u]) over one step h and measurement h(x, p = [ν, u])."""
    step = rk4_step(model.rhs, substeps=1)
    x = ca.SX.sym("x", model.nx)
    p = ca.SX.sym("p", 2)
    f = ca.Function("process", [x, p], [step(x, p[0], p[1], h)], ["x", "p"], ["x_next"])
    hy = ca.Function("sensors", [x, p], [model.measure(x, p[0], p[1])], ["x", "p"], ["y"])
    return f, hy


def noise_roots(scenario: Scenario, model: TetherModel, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Process and measurement noise roots (diagonal) for the filter model."""
    cfg, sensors = scenario["filter"], scenario["sensors"]
    n = model.n
    q = np.concatenate([np.full(2 * n, cfg["process_noise_angle"]),
                        np.full(2 * n, cfg["process_noise_rate"])])
    if cfg["process_noise_units"] == "per_unit_nu":
        q = q * h
    r = np.full(3, sensors["tension_std_N"] ** 2)
    if model.kind == "flexible":
        r = np.concatenate([r, np.full(3, sensors["gps_std_m"] ** 2)])
    return np.diag(np.sqrt(q)), np.diag(np.sqrt(r))


def _initial_factor(scenario: Scenario, model: TetherModel) -> np.ndarray:
    cfg = scenario["filter"]
    n = model.n
    if "initial_std" in cfg:
        return np.eye(model.nx) * cfg["initial_std"]
    scale = cfg.get("initial_covariance_scale", 100.0)
    q = np.concatenate([np.full(2 * n, cfg["process_noise_angle"]),
                        np.full(2 * n, cfg["process_noise_rate"])])
    # "P0 = 100 Q" (paper, flexible cases): the scale multiplies the Q values as given.
    return np.diag(np.sqrt(scale * q))


def build_experiment(scenario: Scenario, reference=None) -> Experiment:
    """Build the models, filter, controller and initial states of ``scenario``.

    Parameters
    ----------
    scenario : Scenario
        A validated scenario.
    reference : PeriodicOrbit, optional
        The reference orbit, if already loaded (else read from ``scenario.reference_path``).

    Raises
    ------
    ProblemError
        When the scenario and the reference do not fit together.
    """
    from tetherocp.periodic.orbit import load as load_orbit

    run, truth_cfg, filt, ctrl = (scenario[t] for t in ("run", "truth", "filter", "control"))
    truth_model = scenario.truth_problem().model
    filter_model = scenario.filter_problem().model
    params = scenario.problem.params
    h = params.omega_rad_s * filt["step_s"]
    steps = int(round(run["orbits"] * 2 * math.pi / h))
    measure_every = max(1, int(round(filt["measurement_interval_s"] / filt["step_s"])))
    record_every = max(1, int(round(run["record_every_s"] / filt["step_s"])))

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
    rng = np.random.default_rng(run["seed"])
    initial = truth_cfg["initial"]
    if initial == "equilibrium":
        x_true0 = truth_model.equilibrium()
    else:
        if reference.x.shape[1] != truth_model.nx:
            raise ProblemError(
                f"{scenario.source}: truth.initial = {initial!r} needs a reference orbit with "
                f"n = {truth_model.n}; the reference has n = {reference.x.shape[1] // 4}"
            )
        x_true0 = reference.x[0].copy()
    if initial == "repeat_reference" and (truth_cfg["perturbation_std_rad"] or
                                          truth_cfg["shape_disturbance_m"] or
                                          truth_cfg["in_plane_offset_deg"] or
                                          truth_cfg["out_of_plane_offset_deg"]):
        raise ProblemError(f"{scenario.source}: truth.initial = 'repeat_reference' repeats the "
                           "orbit exactly; perturbations and offsets are not allowed with it")
    x_true0 = offset_state(truth_model, x_true0, math.radians(truth_cfg["in_plane_offset_deg"]),
                           math.radians(truth_cfg["out_of_plane_offset_deg"]))
    x_true0 = bow_state(truth_model, x_true0, truth_cfg["shape_disturbance_m"])
    x_true0 = x_true0 + rng.normal(0.0, 1.0, truth_model.nx) * truth_cfg["perturbation_std_rad"]
    x_est0 = resample_state(truth_model, x_true0, filter_model)
    x_est0 = x_est0 + rng.normal(0.0, 1.0, filter_model.nx) * filt["initial_error_std"]

    f, hy = _filter_functions(filter_model, h)
    sigma = SigmaPoints(alpha=filt["alpha"], beta=filt["beta"], kappa=filt.get("kappa"))
    ukf = SquareRootUKF(f, hy, sigma=sigma, name=f"{filter_model.kind}{filter_model.n}")
    sqrt_q, sqrt_r = noise_roots(scenario, filter_model, h)

    controller = None
    if ctrl["mode"] != "open":
        uniform = 2 * np.pi * np.arange(REFERENCE_SAMPLES) / REFERENCE_SAMPLES
        ref_energy = ReferenceEnergy.from_states(reference.problem.model,
                                                 reference.interpolate(uniform))
        limits = None
        if "current_min" in ctrl or "current_max" in ctrl:
            limits = (ctrl.get("current_min", -np.inf), ctrl.get("current_max", np.inf))
        feedback_model = filter_model if ctrl["mode"] == "filtered" else truth_model
        controller = EnergyRateController(feedback_model, scenario.problem.current, ref_energy,
                                          limits)
    truth = None
    if initial != "repeat_reference":
        truth = TruthStepper(truth_model.rhs, h, rtol=truth_cfg["rtol"], atol=truth_cfg["rtol"])
    return Experiment(
        scenario=scenario, truth_model=truth_model, filter_model=filter_model,
        reference=reference, h=h, steps=steps, measure_every=measure_every,
        record_every=record_every, ukf=ukf, sqrt_q=sqrt_q, sqrt_r=sqrt_r,
        x_true0=x_true0, x_est0=x_est0, s0=_initial_factor(scenario, filter_model),
        controller=controller, gains=np.array([ctrl["k1"], ctrl["k2"]]), truth=truth, rng=rng,
    )
