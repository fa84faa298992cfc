"""Scenario files: an experiment around a problem (truth, sensors, filter, controller).

A scenario names the problem it runs (a path relative to the scenario file) and, where the
experiment tracks or repeats a periodic orbit, the stored reference orbit::

    name = "case1"
    problem = "flexible_n8_case1.toml"
    reference = "../solutions/flexible_n8_case4.h5"    # optional

    [run]
    orbits = 10.0
    seed = 1
    metric_orbits = 4.0         # the error metrics average over the final orbits
    record_every_s = 10.0       # a sample is stored this often

    [truth]
    segments = 8                # optional: the truth model's n (default: the problem's)
    initial = "equilibrium"     # "equilibrium", "reference" or "repeat_reference"
    perturbation_std_rad = 0.1  # N(0, σ) on every state component
    in_plane_offset_deg = 0.0   # added to every θ_j
    out_of_plane_offset_deg = 0.0
    shape_disturbance_m = 0.0   # bow the tether (half sine, this many m at the midpoint)
    rtol = 1e-12                # the truth integrator's tolerances (relative and absolute)

    [sensors]
    tension_std_N = 0.25
    gps_std_m = 10.0            # flexible only

    [filter]
    enabled = true              # false: no estimation (exact feedback or open loop only)
    segments = 8
    step_s = 1.0
    measurement_interval_s = 10.0
    process_noise_angle = 1e-5  # Q on the kinematic (angle) equations
    process_noise_rate = 1e-1   # Q on the rate equations
    process_noise = "held"      # how Q enters: "held", "held_closed_form", "density",
                                # "per_step" (tetherocp.simulation.noise)
    initial_covariance_scale = 100.0   # P0 = scale · Q, or instead
    initial_std = …                    # P0 = initial_std² I
    initial_error_std = 0.1            # estimate error N(0, σ), same units as the state
    initial_error = "independent"      # or "rigid": one draw for the whole chain
    initial_covariance = "as_given"    # or "with_error": P0 + the error draw's covariance
    alpha = 0.5                 # unscented spread, and
    beta = 2.0                  # prior-knowledge weight (paper's values)
    kappa = …                   # optional; default 3 − L (L the filter's sigma dimension)
    sigma_points = "scaled"     # the scaled set of alpha, beta, kappa (2L + 1 points), or
                                # "simplex" (L + 2) or "cubature" (2L)
    simplex_w0 = 0.0            # the simplex set's central weight, in [0, 1)
    process_noise_shape_angle = …   # optional: Q on the chain's shape (angles), apart
    process_noise_shape_rate = …    # from its common motion (default: the same Q)
    startup = "none"            # or "ensemble": an ensemble Kalman filter (Monte Carlo
    startup_s = 300.0           #   moments) for the first startup_s seconds, then the
    startup_members = 1000      #   SR-UKF from its mean and covariance
    noise_schedule = "constant" # or "decaying": Q × (1 + (startup_noise_scale − 1)
    startup_noise_scale = 100.0 #   e^(−t / startup_s)); or "adaptive": Q × the mean NIS
    adaptive_window = 10        #   per row of the last adaptive_window fusions (at least 1)
    process_noise_units = …     # older name of process_noise ("per_unit_nu" = "density")

    [control]
    mode = "open"               # "open", "exact" or "filtered"
    k1 = 2.0
    k2 = 1.0
    start_s = 0.0               # feedback on from this time; before it u = u_ref
    saturate = false            # clip u to the tether's limits ([current] min/max)
    lateral_reference = "first_mass"   # ℰ of Eq. (15): "first_mass" or "tangent"
    lateral_sign = "auto"       # "auto", "printed" (+k2) or "flipped" (−k2)
    law = "energy_rate"         # or "nmpc": model predictive control (tetherocp.nmpc);
                                # the keys below are its settings
    horizon_orbits = …          # horizon in orbits (default 0.1), or instead
    horizon_steps = …           #   in control intervals
    interval_steps = 10         # filter steps per control interval (u held over it)
    rk4_steps = …               # RK4 steps per interval (default interval_steps: the
                                #   filter's own step)
    weight_angle = 1.0          # tracking weights: tip-line angles (per rad²),
    weight_rate = 1.0           #   their rates (per (rad per unit ν)²),
    weight_shape_angle = 1.0    #   each segment's angles and rates relative to the
    weight_shape_rate = 1.0     #   tip line (flexible only),
    weight_current = 0.1        #   and the current's deviation from the reference law
                                #   (per (Δu / mean u_ref)², > 0)
    theta_max_deg = …           # optional soft bounds on the tip line's |θ| and |φ|,
    phi_max_deg = …             #   with an exact (L1) penalty of
    bound_penalty = 1000.0      #   this much per rad of violation and interval
    terminal = "riccati"        # terminal cost: the periodic LQR's cost-to-go, or "none"
    solver = "rti"              # one SQP step per interval, or "ipopt" to convergence
    qp_solver = "qrqp"          # the RTI's QP solver: "qrqp" (code-generated with the
                                #   step) or "hpipm"

The NMPC keeps the current within the problem's ``[current]`` limits (hard bounds; a
reference law that crosses them by more than 1 % of its largest value is refused) and needs
``mode = "exact"`` or ``"filtered"``.

Like problem files, every key is validated and an error names the key, value and what is
allowed (:class:`~tetherocp.problem.ProblemError`).
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from tetherocp.data import resolve, resolve_reference, wrong_kind
from tetherocp.problem import PROBLEM_TABLES, Problem, ProblemError, load_problem, to_toml
from tetherocp.settings import (
    Table,
    check_nesting,
    describe,
    one_of,
    parse_table,
    parse_toml,
    read_toml,
    replace_value,
    setting,
    unknown_key,
)


def _noise_model(value: str) -> str:
    """The process-noise model named by either key (``per_unit_nu`` is ``density``)."""
    return "density" if value == "per_unit_nu" else value


def _words(*options) -> str:
    return ", ".join(map(repr, options[:-1])) + f" or {options[-1]!r}"


#: How the filter's Q enters (see :mod:`tetherocp.simulation.noise`).
NOISE_MODELS = ("held", "held_closed_form", "density", "per_step")

#: The filter's sigma-point sets (see :mod:`tetherocp.estimation.sigma`): the paper's
#: scaled symmetric set, the spherical simplex and the cubature rule.
SIGMA_SETS = ("scaled", "simplex", "cubature")


@dataclass(frozen=True)
class RunSettings(Table):
    """``[run]``: length, metrics window, sampling and seed of a run."""

    orbits: float = setting(5.0, "a number of orbits in (0, 1000]", lambda v: 0 < v <= 1000)
    metric_orbits: float = setting(4.0, "a number of orbits > 0", lambda v: v > 0)
    record_every_s: float = setting(10.0, "an interval > 0 s", lambda v: v > 0)
    seed: int = setting(0, "an integer >= 0", lambda v: v >= 0)


@dataclass(frozen=True)
class TruthSettings(Table):
    """``[truth]``: the truth model's resolution, initial state and integrator."""

    segments: int | None = setting(None, "an integer from 1 to 200", lambda v: 1 <= v <= 200)
    initial: str = setting("equilibrium", _words("equilibrium", "reference", "repeat_reference"),
                           one_of("equilibrium", "reference", "repeat_reference"))
    perturbation_std_rad: float = setting(0.0, "a standard deviation >= 0", lambda v: v >= 0)
    in_plane_offset_deg: float = setting(0.0, "a finite angle in deg")
    out_of_plane_offset_deg: float = setting(0.0, "a finite angle in deg")
    shape_disturbance_m: float = setting(0.0, "a finite bow of the midpoint in m")
    rtol: float = setting(1e-12, "a tolerance in (0, 1e-3)", lambda v: 0 < v < 1e-3)


@dataclass(frozen=True)
class SensorSettings(Table):
    """``[sensors]``: noise of the tension sensor and of the GPS."""

    tension_std_N: float = setting(1.0, "a standard deviation > 0 N", lambda v: v > 0)
    gps_std_m: float = setting(10.0, "a standard deviation > 0 m", lambda v: v > 0)


@dataclass(frozen=True)
class FilterSettings(Table):
    """``[filter]``: the SR-UKF's model, rates, noise and start."""

    enabled: bool = setting(True, "true or false")
    segments: int | None = setting(None, "an integer from 1 to 200", lambda v: 1 <= v <= 200)
    step_s: float = setting(1.0, "a step in (0, 600] s", lambda v: 0 < v <= 600)
    measurement_interval_s: float = setting(10.0, "an interval in (0, 6000] s",
                                            lambda v: 0 < v <= 6000)
    process_noise_angle: float = setting(1e-5, "a variance >= 0 (rad^2)", lambda v: v >= 0)
    process_noise_rate: float = setting(1e-1, "a variance >= 0", lambda v: v >= 0)
    process_noise: str = setting("held", "one of " + ", ".join(map(repr, NOISE_MODELS)),
                                 one_of(*NOISE_MODELS))
    # Older name of the same choice ("per_unit_nu" is "density"), folded into
    # process_noise when a file is read.
    process_noise_units: str | None = setting(
        None, "'per_unit_nu' (spectral density) or 'per_step'", one_of("per_unit_nu", "per_step"))
    initial_covariance_scale: float = setting(100.0, "a factor > 0", lambda v: v > 0)
    initial_std: float | None = setting(None, "a standard deviation > 0", lambda v: v > 0)
    initial_error_std: float = setting(0.1, "a standard deviation >= 0", lambda v: v >= 0)
    initial_error: str = setting("independent", _words("independent", "rigid"),
                                 one_of("independent", "rigid"))
    initial_covariance: str = setting("as_given", _words("as_given", "with_error"),
                                      one_of("as_given", "with_error"))
    alpha: float = setting(0.5, "a number in (0, 1]", lambda v: 0 < v <= 1)
    beta: float = setting(2.0, "a number >= 0", lambda v: v >= 0)
    kappa: float | None = setting(None, "a finite number (default 3 - L)")
    sigma_points: str = setting("scaled", _words(*SIGMA_SETS), one_of(*SIGMA_SETS))
    simplex_w0: float = setting(0.0, "a weight in [0, 1) (sigma_points = 'simplex')",
                                lambda v: 0 <= v < 1)
    # Q on the chain's shape (the part of each block of angles or rates that is not the
    # chain's common motion); None: the same Q as its common motion.
    process_noise_shape_angle: float | None = setting(None, "a variance >= 0 (rad^2)",
                                                      lambda v: v >= 0)
    process_noise_shape_rate: float | None = setting(None, "a variance >= 0", lambda v: v >= 0)
    startup: str = setting("none", _words("none", "ensemble"), one_of("none", "ensemble"))
    noise_schedule: str = setting("constant", _words("constant", "decaying", "adaptive"),
                                  one_of("constant", "decaying", "adaptive"))
    startup_noise_scale: float = setting(100.0, "a factor >= 1", lambda v: v >= 1)
    adaptive_window: int = setting(10, "a number of fusions from 1 to 10000",
                                   lambda v: 1 <= v <= 10_000)
    startup_s: float = setting(300.0, "a duration > 0 s", lambda v: v > 0)
    startup_members: int = setting(1000, "an integer from 10 to 100000",
                                   lambda v: 10 <= v <= 100_000)


@dataclass(frozen=True)
class ControlSettings(Table):
    """``[control]``: the feedback mode, the law (energy-rate gains and the readings of
    Eq. (15), or the NMPC's horizon, weights, bounds and solver)."""

    mode: str = setting("open", _words("open", "exact", "filtered"),
                        one_of("open", "exact", "filtered"))
    k1: float = setting(0.0, "a finite gain")
    k2: float = setting(0.0, "a finite gain")
    start_s: float = setting(0.0, "a time >= 0 s", lambda v: v >= 0)
    saturate: bool = setting(False, "true or false")
    lateral_reference: str = setting("first_mass", _words("first_mass", "tangent"),
                                     one_of("first_mass", "tangent"))
    lateral_sign: str = setting("auto", _words("auto", "printed", "flipped"),
                                one_of("auto", "printed", "flipped"))
    law: str = setting("energy_rate", _words("energy_rate", "nmpc"),
                       one_of("energy_rate", "nmpc"))
    horizon_orbits: float | None = setting(None, "a horizon in (0, 10] orbits",
                                           lambda v: 0 < v <= 10)
    horizon_steps: int | None = setting(None, "a number of control intervals from 1 to 10000",
                                        lambda v: 1 <= v <= 10_000)
    interval_steps: int = setting(10, "a number of filter steps from 1 to 100000",
                                  lambda v: 1 <= v <= 100_000)
    rk4_steps: int | None = setting(None, "a number of RK4 steps from 1 to 100000",
                                    lambda v: 1 <= v <= 100_000)
    weight_angle: float = setting(1.0, "a finite weight >= 0", lambda v: v >= 0)
    weight_rate: float = setting(1.0, "a finite weight >= 0", lambda v: v >= 0)
    weight_shape_angle: float = setting(1.0, "a finite weight >= 0", lambda v: v >= 0)
    weight_shape_rate: float = setting(1.0, "a finite weight >= 0", lambda v: v >= 0)
    weight_current: float = setting(0.1, "a finite weight > 0", lambda v: v > 0)
    theta_max_deg: float | None = setting(None, "an angle in (0, 90] deg", lambda v: 0 < v <= 90)
    phi_max_deg: float | None = setting(None, "an angle in (0, 90] deg", lambda v: 0 < v <= 90)
    bound_penalty: float = setting(1000.0, "a finite penalty > 0", lambda v: v > 0)
    terminal: str = setting("riccati", _words("riccati", "none"), one_of("riccati", "none"))
    solver: str = setting("rti", _words("rti", "ipopt"), one_of("rti", "ipopt"))
    qp_solver: str = setting("qrqp", _words("qrqp", "hpipm"), one_of("qrqp", "hpipm"))


#: The tables of a scenario file and their settings classes.
TABLES: dict[str, type] = {"run": RunSettings, "truth": TruthSettings,
                           "sensors": SensorSettings, "filter": FilterSettings,
                           "control": ControlSettings}


_TOP = ("name", "description", "problem", "reference")
#: Most filter steps of one run: the cost bound of a scenario (a run of this length takes
#: hours); checked whenever a scenario is loaded or changed, before anything is allocated.
MAX_RUN_STEPS = 10_000_000


def _check_cost(problem: Problem, run: RunSettings, filt: FilterSettings, source: str) -> None:
    """Refuse a run whose filter step count is beyond :data:`MAX_RUN_STEPS`."""
    period = problem.params.period_s
    steps = run.orbits * period / filt.step_s
    if not steps <= MAX_RUN_STEPS:
        raise ProblemError(
            f"{source}: run.orbits = {run.orbits:g} of {period:.4g} s at filter.step_s = "
            f"{filt.step_s:g} is {steps:.3g} steps; a run is limited to {MAX_RUN_STEPS:,} "
            "(fewer orbits or a longer step)"
        )


def _check_together(problem: Problem, tables: dict, reference, source: str) -> None:
    """The checks that involve more than one key."""
    if problem.kind == "dumbbell":
        for table in ("truth", "filter"):
            if tables[table].segments not in (None, 1):
                raise ProblemError(f"{source}: [{table}] segments is not allowed for the dumbbell")
    initial, mode = tables["truth"].initial, tables["control"].mode
    if (initial != "equilibrium" or mode != "open") and reference is None:
        raise ProblemError(
            f"{source}: missing key 'reference' (a periodic-orbit HDF5 file), needed by "
            f"truth.initial = {initial!r} / control.mode = {mode!r}"
        )
    _check_cost(problem, tables["run"], tables["filter"], source)
    _check_sigma_points(tables["filter"], source)
    if tables["control"].law == "nmpc":
        _check_nmpc(problem, tables, source)


def _check_sigma_points(filt: FilterSettings, source: str) -> None:
    """Refuse a parameter of one sigma-point set given for another (it would be ignored)."""
    defaults = FilterSettings()
    if filt.sigma_points != "scaled":
        given = [k for k in ("alpha", "beta", "kappa") if getattr(filt, k) != getattr(defaults, k)]
        if given:
            raise ProblemError(f"{source}: [filter] {', '.join(given)} set the scaled sigma "
                               f"points, not sigma_points = {filt.sigma_points!r}")
    if filt.sigma_points != "simplex" and filt.simplex_w0 != defaults.simplex_w0:
        raise ProblemError(f"{source}: [filter] simplex_w0 = {filt.simplex_w0!r} sets the "
                           f"simplex set, not sigma_points = {filt.sigma_points!r}")


#: Samples of the reference law checked against the current limits (per orbit), and the
#: fraction of its largest magnitude by which it may cross them.
_LAW_SAMPLES = 1024
_LAW_SLACK = 0.01


def _check_nmpc(problem: Problem, tables: dict, source: str) -> None:
    """The NMPC's settings that involve other keys or the problem."""
    ctrl, filt = tables["control"], tables["filter"]
    if ctrl.horizon_orbits is not None and ctrl.horizon_steps is not None:
        raise ProblemError(f"{source}: [control] gives both horizon_orbits and horizon_steps; "
                           "keep one")
    if ctrl.weight_angle == 0 and ctrl.weight_rate == 0 and (
            problem.kind == "dumbbell" or ctrl.weight_shape_angle == ctrl.weight_shape_rate == 0):
        raise ProblemError(f"{source}: [control] every state weight is 0 (weight_angle, "
                           "weight_rate, ...): the NMPC would track nothing")
    if tables["control"].mode == "filtered" and filt.startup != "none":
        raise ProblemError(f"{source}: [control] law = 'nmpc' with filter.startup = "
                           f"{filt.startup!r} is not supported; use startup = 'none'")
    law = problem.current
    lo, hi = law.limits
    values = law.values(2 * math.pi * np.arange(_LAW_SAMPLES) / _LAW_SAMPLES)
    # a law that touches a limit may cross it by its truncation between collocation nodes
    # (the Figs. 7-8 optimum reaches -0.0063 on a 0 <= eps bound): tracked as closely as
    # the limit allows
    slack = _LAW_SLACK * float(np.max(np.abs(values)))
    if not (values.min() >= lo - slack and values.max() <= hi + slack):
        raise ProblemError(
            f"{source}: [control] law = 'nmpc': the reference current law ranges "
            f"{values.min():.4g} ... {values.max():.4g} ({law.unit}), outside the [current] "
            f"limits [{lo:g}, {hi:g}] (min_{law.unit} / max_{law.unit}): the reference orbit "
            "cannot be tracked within them")


def _fold_older_names(filt: FilterSettings, source: str, both: bool) -> FilterSettings:
    """``process_noise_units`` (the older key) read as ``process_noise``."""
    if filt.process_noise_units is None:
        return filt
    if both:
        raise ProblemError(f"{source}: [filter] gives both process_noise and its older name "
                           "process_noise_units; keep process_noise")
    return replace(filt, process_noise=_noise_model(filt.process_noise_units),
                   process_noise_units=None)


@dataclass(frozen=True)
class Scenario:
    """A validated scenario.

    Attributes
    ----------
    name : str
        The scenario's name (file stem by default).
    problem : Problem
        The physical problem (the truth model's, before ``truth.segments``).
    reference_path : pathlib.Path or None
        Stored periodic orbit the experiment repeats or tracks.
    run, truth, sensors, filter, control : Table
        The validated tables (:class:`RunSettings`, :class:`TruthSettings`,
        :class:`SensorSettings`, :class:`FilterSettings`, :class:`ControlSettings`),
        frozen, every key present with its value or its default; ``scenario["filter"]``
        is the same object as ``scenario.filter``.
    text : str
        The scenario's TOML text: the file's, or regenerated with every override of
        :meth:`with_value` applied, so a run file records the settings actually used.
    source : str
        Where it came from.
    description : str
        The file's description line.
    overrides : tuple of str
        ``"table.key=value"`` for every :meth:`with_value` applied, in order.
    """

    name: str
    problem: Problem
    reference_path: Path | None
    run: RunSettings
    truth: TruthSettings
    sensors: SensorSettings
    filter: FilterSettings
    control: ControlSettings
    text: str
    source: str
    description: str = ""
    overrides: tuple[str, ...] = ()

    def __getitem__(self, table: str) -> Table:
        if table not in TABLES:
            raise KeyError(table)
        return getattr(self, table)

    def with_value(self, key: str, value) -> Scenario:
        """A copy with one ``table.key`` setting changed and re-validated.

        Parameters
        ----------
        key : str
            ``"table.key"``, e.g. ``"sensors.tension_std_N"``.
        value : object
            The new value, checked like a value in a file.

        Returns
        -------
        Scenario
            The copy, its :attr:`text` regenerated with the change and the change listed
            in :attr:`overrides`.

        Raises
        ------
        ProblemError
            For an unknown key, or a value the scenario does not allow.
        """
        table, _, name = key.partition(".")
        if table not in TABLES or name not in TABLES[table].keys_declared():
            raise unknown_key(key, _settable_tables(), "scenario setting")
        changed = replace_value(getattr(self, table), name, value, self.source, table)
        value = getattr(changed, name)
        data = parse_toml(self.text, self.source)
        data.setdefault(table, {})[name] = value
        if table == "filter":
            changed = _fold_older_names(changed, self.source, both=False)
            if name in ("process_noise", "process_noise_units"):
                data["filter"].pop("process_noise_units", None)
                data["filter"]["process_noise"] = changed.process_noise
        tables = {t: getattr(self, t) for t in TABLES} | {table: changed}
        _check_together(self.problem, tables, self.reference_path, self.source)
        return replace(self, **{table: changed}, text=to_toml(data),
                       overrides=(*self.overrides, f"{key}={value!r}"))

    def with_values(self, items, origin: str | None = None) -> Scenario:
        """A copy with every ``table.key`` setting applied in order.

        The one way overrides are applied (``--set``, sweeps, :func:`tetherocp.run_scenario`):
        keys of a problem table (``tether``, ``orbit``, ``current``) change the scenario's
        problem, the others the scenario's own tables; each is checked like a file's value
        and listed in :attr:`overrides`.

        Parameters
        ----------
        items : mapping or iterable of (str, object)
            ``{"sensors.tension_std_N": 4.0}`` or ``[("orbit.inclination_deg", 30.0)]``.
        origin : str, optional
            Where the settings come from (``"--set"``): an error then names the setting as
            given there (``--set run.orbits=-1: [run] orbits = -1.0 is not allowed; …``)
            rather than the scenario file, which is not at fault.

        Returns
        -------
        Scenario
            The copy with every setting applied, each listed in :attr:`overrides`.

        Raises
        ------
        ProblemError
            For an unknown key, or a value the scenario or its problem does not allow.
        """
        scenario = self
        for key, value in (items.items() if isinstance(items, Mapping) else items):
            try:
                scenario = scenario._with_one(key, value)
            except ProblemError as exc:
                if origin is None:
                    raise
                raise ProblemError(f"{origin} {key}={_toml_text(value)}: "
                                   f"{_without_source(str(exc), scenario)}") from None
        return scenario

    def _with_one(self, key: str, value) -> Scenario:
        table = key.partition(".")[0]
        if table not in PROBLEM_TABLES:
            return self.with_value(key, value)
        name = key.partition(".")[2]
        from tetherocp.problem import _ALL_TABLES

        if name not in _ALL_TABLES[table].keys_declared():
            raise unknown_key(key, _settable_tables(), "scenario setting")
        problem = self.problem.with_value(key, value)
        tables = {t: getattr(self, t) for t in TABLES}
        _check_together(problem, tables, self.reference_path, self.source)
        return replace(self, problem=problem, overrides=(*self.overrides, f"{key}={value!r}"))

    def truth_problem(self) -> Problem:
        """The truth model's problem (``truth.segments`` applied).

        Returns
        -------
        Problem
            :attr:`problem` itself when ``truth.segments`` is unset or already its
            segment count, else a copy with ``tether.segments`` changed.
        """
        n = self.truth.segments
        if n is None or n == self.problem.params.segments:
            return self.problem
        return self.problem.with_value("tether.segments", n)

    def filter_problem(self) -> Problem:
        """The filter model's problem (``filter.segments`` applied).

        Returns
        -------
        Problem
            :attr:`problem` itself when ``filter.segments`` is unset or already its
            segment count, else a copy with ``tether.segments`` changed.
        """
        n = self.filter.segments
        if n is None or n == self.problem.params.segments:
            return self.problem
        return self.problem.with_value("tether.segments", n)


def _settable_tables() -> dict[str, type]:
    """The tables a scenario setting may name: the scenario's, then its problem's."""
    from tetherocp.problem import _ALL_TABLES

    return {**TABLES, **{t: _ALL_TABLES[t] for t in PROBLEM_TABLES}}


def _toml_text(value) -> str:
    """A value as it would be written after ``--set KEY=`` (TOML)."""
    from tetherocp.problem import _toml_value

    try:
        return _toml_value(value)
    except (TypeError, ValueError):
        return str(value)


def _without_source(message: str, scenario: Scenario) -> str:
    """``message`` without the leading "FILE: " of the scenario's or its problem's file."""
    for source in (scenario.source, scenario.problem.source):
        if source and message.startswith(f"{source}: "):
            return message[len(source) + 2:]
    return message


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file.

    Parameters
    ----------
    path : str or pathlib.Path
        A TOML scenario file, or the name of a shipped one (``"simulate_case4_filtered"``);
        a path that exists wins. The problem and reference orbit it names are relative to
        it, else to the shipped problems folder (:func:`tetherocp.data.resolve_reference`).

    Returns
    -------
    Scenario
        The validated scenario, with its problem loaded; its name is the file stem unless
        the file gives one.

    Raises
    ------
    ProblemError
        On a missing or unreadable file, invalid TOML, or a missing, unknown or
        out-of-range key (naming it), in the scenario or in the problem it names.
    """
    path = resolve(path)
    text, data = read_toml(path, "scenario file")
    wrong = wrong_kind(str(path), data, "scenario")
    if wrong:
        raise ProblemError(wrong)
    for key, value in data.items():
        if key not in _TOP and key not in TABLES:
            allowed = ", ".join(list(_TOP) + [f"[{t}]" for t in TABLES])
            raise ProblemError(f"{path}: unknown key {key!r}; allowed: {allowed}")
        if key in _TOP and not isinstance(value, str):
            raise ProblemError(f"{path}: {key} = {value!r} must be a string")
    if "problem" not in data:
        raise ProblemError(f"{path}: missing key 'problem' (path of the problem TOML)")
    problem = load_problem(resolve_reference(path, data["problem"]))
    reference = resolve_reference(path, data["reference"], "orbit") if "reference" in data \
        else None
    tables = {t: parse_table(cls, data.get(t), str(path), t) for t, cls in TABLES.items()}
    tables["filter"] = _fold_older_names(tables["filter"], str(path),
                                         both="process_noise" in data.get("filter", {}))
    _check_together(problem, tables, reference, str(path))
    return Scenario(
        name=data.get("name", path.stem),
        problem=problem,
        reference_path=reference,
        text=text,
        source=str(path),
        description=data.get("description", ""),
        **tables,
    )


def settings_reference() -> str:
    """Every key of problem and scenario files as markdown tables (the settings reference).

    Generated from the settings classes, which hold each key's one default and what it
    allows; the documentation's settings page is made from this text when the site is
    built (docs/_ext/settings_reference.py), and a test checks that it is reproduced
    exactly.

    Returns
    -------
    str
        Markdown: for each table of problem files, then of scenario files, a heading line
        and a table with one row (key, type, default, allowed) per key, in declaration
        order.
    """
    from tetherocp.problem import _ALL_TABLES

    lines = []
    for kind, tables in (("problem", _ALL_TABLES), ("scenario", TABLES)):
        for table, cls in tables.items():
            lines += [f"**{kind} `[{table}]`**", "", "| key | type | default | allowed |",
                      "| --- | --- | --- | --- |"]
            lines += [f"| `{k}` | {t} | {d} | {a} |" for k, t, d, a in describe(cls)]
            lines.append("")
    return "\n".join(lines).rstrip() + "\n"


def parse_overrides(items) -> list[tuple[str, object]]:
    """``TABLE.KEY=VALUE`` strings (``--set``) as ``(key, value)`` pairs.

    The value is read as a TOML value (``4``, ``1e-3``, ``true``, ``"held"``); text that is
    not one is kept as a string, so ``--set filter.process_noise=density`` works unquoted.

    Parameters
    ----------
    items : iterable of str
        The settings, each ``"table.key=value"``.

    Returns
    -------
    list of (str, object)

    Raises
    ------
    ProblemError
        For an item without ``=``, or a value nested deeper than a settings file may be.
    """
    out = []
    for item in items or ():
        key, eq, text = item.partition("=")
        if not eq or not key.strip():
            raise ProblemError(f"--set {item!r}: expected TABLE.KEY=VALUE, e.g. "
                               "--set run.orbits=0.5")
        try:
            value = tomllib.loads(f"v = {text}")["v"]
        except tomllib.TOMLDecodeError:
            value = text
        except RecursionError:
            raise ProblemError(f"--set {key.strip()}: the value nests arrays or tables too "
                               "deeply to parse") from None
        check_nesting(value, f"--set {key.strip()}")
        out.append((key.strip(), value))
    return out
