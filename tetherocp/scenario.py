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
    process_noise_units = …     # older name of process_noise ("per_unit_nu" = "density")

    [control]
    mode = "open"               # "open", "exact" or "filtered"
    k1 = 2.0
    k2 = 1.0
    start_s = 0.0               # feedback on from this time; before it u = u_ref
    saturate = false            # clip u to the tether's limits ([current] min/max)
    lateral_reference = "first_mass"   # ℰ of Eq. (15): "first_mass" or "tangent"
    lateral_sign = "auto"       # "auto", "printed" (+k2) or "flipped" (−k2)

Like problem files, every key is validated and an error names the key, value and what is
allowed (:class:`~tetherocp.problem.ProblemError`).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, replace
from pathlib import Path

from tetherocp.data import resolve, resolve_reference
from tetherocp.problem import Problem, ProblemError, load_problem, to_toml


def _noise_model(value: str) -> str:
    """The process-noise model named by either key (``per_unit_nu`` is ``density``)."""
    return "density" if value == "per_unit_nu" else value


def _num(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


#: How the filter's Q enters (see :mod:`tetherocp.simulation.noise`).
NOISE_MODELS = ("held", "held_closed_form", "density", "per_step")

_SPEC = {
    "run": {
        "orbits": (lambda v: _num(v) and 0 < v <= 1000, "a number of orbits in (0, 1000]", 5.0),
        "metric_orbits": (lambda v: _num(v) and v > 0, "a number of orbits > 0", 4.0),
        "record_every_s": (lambda v: _num(v) and v > 0, "an interval > 0 s", 10.0),
        "seed": (lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 0,
                 "an integer >= 0", 0),
    },
    "truth": {
        "segments": (lambda v: isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= 200,
                     "an integer from 1 to 200", None),
        "initial": (lambda v: v in ("equilibrium", "reference", "repeat_reference"),
                    "'equilibrium', 'reference' or 'repeat_reference'", "equilibrium"),
        "perturbation_std_rad": (lambda v: _num(v) and v >= 0, "a standard deviation >= 0", 0.0),
        "in_plane_offset_deg": (_num, "a finite angle in deg", 0.0),
        "out_of_plane_offset_deg": (_num, "a finite angle in deg", 0.0),
        "shape_disturbance_m": (_num, "a finite bow of the midpoint in m", 0.0),
        "rtol": (lambda v: _num(v) and 0 < v < 1e-3, "a tolerance in (0, 1e-3)", 1e-12),
    },
    "sensors": {
        "tension_std_N": (lambda v: _num(v) and v > 0, "a standard deviation > 0 N", 1.0),
        "gps_std_m": (lambda v: _num(v) and v > 0, "a standard deviation > 0 m", 10.0),
    },
    "filter": {
        "enabled": (lambda v: isinstance(v, bool), "true or false", True),
        "segments": (lambda v: isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= 200,
                     "an integer from 1 to 200", None),
        "step_s": (lambda v: _num(v) and 0 < v <= 600, "a step in (0, 600] s", 1.0),
        "measurement_interval_s": (lambda v: _num(v) and 0 < v <= 6000,
                                   "an interval in (0, 6000] s", 10.0),
        "process_noise_angle": (lambda v: _num(v) and v >= 0, "a variance >= 0 (rad^2)", 1e-5),
        "process_noise_rate": (lambda v: _num(v) and v >= 0, "a variance >= 0", 1e-1),
        "process_noise": (lambda v: v in NOISE_MODELS,
                          "one of " + ", ".join(map(repr, NOISE_MODELS)), "held"),
        # Older name of the same choice: "per_unit_nu" is "density".
        "process_noise_units": (lambda v: v in ("per_unit_nu", "per_step"),
                                "'per_unit_nu' (spectral density) or 'per_step'", None),
        "initial_covariance_scale": (lambda v: _num(v) and v > 0, "a factor > 0", 100.0),
        "initial_std": (lambda v: _num(v) and v > 0, "a standard deviation > 0", None),
        "initial_error_std": (lambda v: _num(v) and v >= 0, "a standard deviation >= 0", 0.1),
        "initial_error": (lambda v: v in ("independent", "rigid"), "'independent' or 'rigid'",
                          "independent"),
        "initial_covariance": (lambda v: v in ("as_given", "with_error"),
                               "'as_given' or 'with_error'", "as_given"),
        "alpha": (lambda v: _num(v) and 0 < v <= 1, "a number in (0, 1]", 0.5),
        "beta": (lambda v: _num(v) and v >= 0, "a number >= 0", 2.0),
        "kappa": (_num, "a finite number (default 3 - L)", None),
    },
    "control": {
        "mode": (lambda v: v in ("open", "exact", "filtered"), "'open', 'exact' or 'filtered'",
                 "open"),
        "k1": (_num, "a finite gain", 0.0),
        "k2": (_num, "a finite gain", 0.0),
        "start_s": (lambda v: _num(v) and v >= 0, "a time >= 0 s", 0.0),
        "saturate": (lambda v: isinstance(v, bool), "true or false", False),
        "lateral_reference": (lambda v: v in ("first_mass", "tangent"),
                              "'first_mass' or 'tangent'", "first_mass"),
        "lateral_sign": (lambda v: v in ("auto", "printed", "flipped"),
                         "'auto', 'printed' or 'flipped'", "auto"),
    },
}
_TOP = ("name", "description", "problem", "reference")
#: Most filter steps of one run: the cost bound of a scenario (a run of this length takes
#: hours); checked whenever a scenario is loaded or changed, before anything is allocated.
MAX_RUN_STEPS = 10_000_000


def _check_cost(problem: Problem, settings: dict, source: str) -> None:
    """Refuse a run whose filter step count is beyond :data:`MAX_RUN_STEPS`."""
    period = problem.params.period_s
    orbits, step = settings["run"]["orbits"], settings["filter"]["step_s"]
    steps = orbits * period / step
    if not steps <= MAX_RUN_STEPS:
        raise ProblemError(
            f"{source}: run.orbits = {orbits:g} of {period:.4g} s at filter.step_s = {step:g} "
            f"is {steps:.3g} steps; a run is limited to {MAX_RUN_STEPS:,} (fewer orbits or a "
            "longer step)"
        )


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
    settings : dict
        Validated tables ``run``, ``truth``, ``sensors``, ``filter``, ``control`` with
        defaults filled in.
    text : str
        The scenario's TOML text: the file's, or regenerated with every override of
        :meth:`with_value` applied, so a run file records the settings actually used.
    source : str
        Where it came from.
    overrides : tuple of str
        ``"table.key=value"`` for every :meth:`with_value` applied, in order.
    """

    name: str
    problem: Problem
    reference_path: Path | None
    settings: dict
    text: str
    source: str
    description: str = ""
    overrides: tuple[str, ...] = ()

    def __getitem__(self, table: str) -> dict:
        return self.settings[table]

    def with_value(self, key: str, value) -> Scenario:
        """A copy with one ``table.key`` setting changed and re-validated."""
        table, _, name = key.partition(".")
        if table not in _SPEC or name not in _SPEC[table]:
            allowed = ", ".join(f"{t}.{k}" for t, spec in _SPEC.items() for k in spec)
            raise ProblemError(f"unknown scenario setting {key!r}; allowed: {allowed}")
        ok, allowed, default = _SPEC[table][name]
        if not ok(value):
            raise ProblemError(f"{self.source}: [{table}] {name} = {value!r} is not allowed; "
                               f"expected {allowed}")
        settings = {t: dict(v) for t, v in self.settings.items()}
        value = float(value) if isinstance(default, float) else value
        settings[table][name] = value
        if table == "filter" and name in ("process_noise", "process_noise_units"):
            settings["filter"].pop("process_noise_units", None)
            settings["filter"]["process_noise"] = _noise_model(value)
        data = tomllib.loads(self.text)
        data.setdefault(table, {})[name] = value
        if table == "filter" and name in ("process_noise", "process_noise_units"):
            data["filter"].pop("process_noise_units", None)
            data["filter"]["process_noise"] = _noise_model(value)
        _check_cost(self.problem, settings, self.source)
        return replace(self, settings=settings, text=to_toml(data),
                       overrides=(*self.overrides, f"{key}={value!r}"))

    def truth_problem(self) -> Problem:
        """The truth model's problem (``truth.segments`` applied)."""
        n = self.settings["truth"].get("segments")
        if n is None or n == self.problem.params.segments:
            return self.problem
        return self.problem.with_value("tether.segments", n)

    def filter_problem(self) -> Problem:
        """The filter model's problem (``filter.segments`` applied)."""
        n = self.settings["filter"].get("segments")
        if n is None or n == self.problem.params.segments:
            return self.problem
        return self.problem.with_value("tether.segments", n)


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file.

    Parameters
    ----------
    path : str or pathlib.Path
        A TOML scenario file, or the name of a shipped one (``"simulate_case4_filtered"``);
        a path that exists wins. The problem and reference orbit it names are relative to
        it, else to the shipped problems folder (:func:`tetherocp.data.resolve_reference`).

    Raises
    ------
    ProblemError
        On a missing or unreadable file, invalid TOML, or a missing, unknown or
        out-of-range key (naming it), in the scenario or in the problem it names.
    """
    path = resolve(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ProblemError(f"{path}: cannot read scenario file ({exc})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ProblemError(f"{path}: not valid TOML ({exc})") from None
    for key, value in data.items():
        if key not in _TOP and key not in _SPEC:
            allowed = ", ".join(list(_TOP) + [f"[{t}]" for t in _SPEC])
            raise ProblemError(f"{path}: unknown key {key!r}; allowed: {allowed}")
        if key in _TOP and not isinstance(value, str):
            raise ProblemError(f"{path}: {key} = {value!r} must be a string")
    if "problem" not in data:
        raise ProblemError(f"{path}: missing key 'problem' (path of the problem TOML)")
    problem = load_problem(resolve_reference(path, data["problem"]))
    reference = resolve_reference(path, data["reference"]) if "reference" in data else None
    settings = {}
    for table, spec in _SPEC.items():
        raw = data.get(table, {})
        if not isinstance(raw, dict):
            raise ProblemError(f"{path}: {table} = {raw!r} must be a table [{table}]")
        for key in raw:
            if key not in spec:
                raise ProblemError(
                    f"{path}: unknown key [{table}] {key}; allowed keys: {', '.join(spec)}"
                )
        out = {}
        for key, (ok, allowed, default) in spec.items():
            if key in raw:
                value = raw[key]
                if not ok(value):
                    raise ProblemError(
                        f"{path}: [{table}] {key} = {value!r} is not allowed; expected {allowed}"
                    )
                out[key] = float(value) if isinstance(value, int) and isinstance(default, float) \
                    else value
            elif default is not None:
                out[key] = default
        settings[table] = out
    filt = settings["filter"]
    if "process_noise_units" in filt:
        if "process_noise" in data.get("filter", {}):
            raise ProblemError(f"{path}: [filter] gives both process_noise and its older name "
                               "process_noise_units; keep process_noise")
        filt["process_noise"] = _noise_model(filt.pop("process_noise_units"))
    if problem.kind == "dumbbell":
        for table in ("truth", "filter"):
            if settings[table].get("segments", 1) != 1:
                raise ProblemError(f"{path}: [{table}] segments is not allowed for the dumbbell")
    needs_reference = settings["truth"]["initial"] != "equilibrium" or \
        settings["control"]["mode"] != "open"
    if needs_reference and reference is None:
        raise ProblemError(
            f"{path}: missing key 'reference' (a periodic-orbit HDF5 file), needed by "
            f"truth.initial = {settings['truth']['initial']!r} / control.mode = "
            f"{settings['control']['mode']!r}"
        )
    _check_cost(problem, settings, str(path))
    return Scenario(
        name=data.get("name", path.stem),
        problem=problem,
        reference_path=reference,
        settings=settings,
        text=text,
        source=str(path),
        description=data.get("description", ""),
    )
