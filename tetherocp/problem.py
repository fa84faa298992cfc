"""Problem files: TOML descriptions of a tether, its orbit and its current law.

A problem file names every physical quantity with its unit in the key::

    [tether]
    model = "flexible"          # or "dumbbell"
    segments = 8                # flexible only
    length_m = 10000.0
    subsatellite_mass_kg = 50.0
    tether_mass_kg = 10.0

    [orbit]
    radius_m = 6870e3
    inclination_deg = 45.0
    perigee_deg = 0.0           # optional, default 0
    mu_m3_s2 = 3.986004418e14   # optional
    dipole_T_m3 = 8.0e15        # optional

    [current]
    law = "harmonic"            # "constant", "harmonic" (mean + amplitude sin(k nu)) or "fourier"
    mean_A = 1.0
    amplitude_A = 0.25
    harmonic = 2                # k, optional, default 2

A ``fourier`` law is u(ν) = mean + Σ_{k=1}^{K} (a_k cos kν + b_k sin kν), with
``cos_A = [a_1, …, a_K]`` and ``sin_A = [b_1, …, b_K]`` (``cos_eps``/``sin_eps`` for the
dimensionless dumbbell current; a shorter list is padded with zeros); ``tetherocp
optimize`` writes its optimal law in this form. An optional ``[optimize]`` table states an
optimal-current problem (:class:`OptimizeSettings`, :mod:`tetherocp.periodic.optimal`).

The dumbbell may give the dimensionless current directly (``mean_eps``,
``amplitude_eps``) or in amperes, converted with ε̄ = f_e I μ_m / (μ (m_s + m_t/3)),
f_e = ``current_factor`` (default 1/2). :func:`load_problem` validates everything and
raises :class:`ProblemError` naming the key, the value and what is allowed.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from tetherocp.constants import DIPOLE_T_M3, F_E_UNIFORM, MU_EARTH_M3_S2
from tetherocp.data import resolve, wrong_kind
from tetherocp.fourier import FourierSeries
from tetherocp.models import TetherModel, TetherParameters, build_model
from tetherocp.settings import (
    REQUIRED,
    ProblemError,
    Table,
    one_of,
    parse_table,
    parse_toml,
    read_toml,
    setting,
    unknown_key,
)


# Every check also requires a finite value (the validator refuses inf and nan, which TOML
# reads as floats): an infinite length or mass passes "> 0" only to give a solver nonsense
# it calls converged.
def _within(lo, hi, lo_open=False):
    """A check of lo <= v <= hi (lo < v with ``lo_open``)."""
    return lambda v: (lo < v if lo_open else lo <= v) and v <= hi


#: Most harmonics a ``fourier`` current law may have (far more than a periodic orbit at
#: N = 150 nodes resolves).
MAX_HARMONICS = 100


def _coefficients(v):
    """Fourier coefficients: at most MAX_HARMONICS of them."""
    return len(v) <= MAX_HARMONICS


@dataclass(frozen=True)
class TetherSettings(Table):
    """``[tether]``: the model and the tether's physical parameters."""

    model: str = setting(REQUIRED, "'dumbbell' or 'flexible'", one_of("dumbbell", "flexible"))
    segments: int | None = setting(None, "an integer from 1 to 200", _within(1, 200))
    # Physical bounds: space tethers are at most a few hundred km long (the models assume
    # L << R) and no end mass exceeds a space station's.
    length_m: float = setting(REQUIRED, "a length > 0 m and <= 1e6 m",
                              _within(0.0, 1e6, lo_open=True))
    subsatellite_mass_kg: float = setting(REQUIRED, "a mass > 0 kg and <= 1e7 kg",
                                          _within(0.0, 1e7, lo_open=True))
    tether_mass_kg: float = setting(REQUIRED, "a mass >= 0 kg and <= 1e7 kg", _within(0.0, 1e7))


@dataclass(frozen=True)
class OrbitSettings(Table):
    """``[orbit]``: the circular orbit and the field."""

    radius_m: float = setting(REQUIRED, "an orbit radius > 6.4e6 m (above the Earth) and <= "
                              "1e9 m", _within(6.4e6, 1e9, lo_open=True))
    inclination_deg: float = setting(REQUIRED, "an angle in [0, 180] deg", _within(0.0, 180.0))
    perigee_deg: float = setting(0.0, "a finite angle in deg")
    # From a small moon to the Sun: below, an orbit lasts so long that a run's step count
    # explodes; the Earth's is 3.986e14.
    mu_m3_s2: float = setting(MU_EARTH_M3_S2, "a gravitational parameter from 1e9 to 1e21 "
                              "m^3/s^2", _within(1e9, 1e21))
    dipole_T_m3: float = setting(DIPOLE_T_M3, "a finite dipole strength in T m^3")


_COEFF_A = f"a list of at most {MAX_HARMONICS} finite currents in A"
_COEFF_EPS = f"a list of at most {MAX_HARMONICS} finite dimensionless currents"


@dataclass(frozen=True)
class CurrentSettings(Table):
    """``[current]``: the open-loop current law and the tether's current limits."""

    law: str = setting(REQUIRED, "'constant', 'harmonic' or 'fourier'",
                       one_of("constant", "harmonic", "fourier"))
    mean_A: float | None = setting(None, "a finite current in A")
    amplitude_A: float | None = setting(None, "a finite current amplitude in A")
    mean_eps: float | None = setting(None, "a finite dimensionless current")
    amplitude_eps: float | None = setting(None, "a finite dimensionless amplitude")
    harmonic: int = setting(2, "an integer from 0 to 100", _within(0, 100))
    # law = "fourier": a_1 … a_K and b_1 … b_K of mean + Σ a_k cos kν + b_k sin kν.
    cos_A: list[float] | None = setting(None, _COEFF_A, _coefficients)
    sin_A: list[float] | None = setting(None, _COEFF_A, _coefficients)
    cos_eps: list[float] | None = setting(None, _COEFF_EPS, _coefficients)
    sin_eps: list[float] | None = setting(None, _COEFF_EPS, _coefficients)
    current_factor: float = setting(F_E_UNIFORM, "a factor in (0, 1]",
                                    _within(0.0, 1.0, lo_open=True))
    # The tether's own limits: a bare tether cannot reverse its current (min 0 by default)
    # and collects only so much. Applied when a scenario sets control.saturate = true.
    min_A: float | None = setting(None, "a finite current in A")
    max_A: float | None = setting(None, "a finite current in A")
    min_eps: float | None = setting(None, "a finite dimensionless current")
    max_eps: float | None = setting(None, "a finite dimensionless current")


@dataclass(frozen=True)
class OptimizeSettings(Table):
    """The optional ``[optimize]`` table: an optimal-current problem on the periodic orbit
    (:mod:`tetherocp.periodic.optimal`). I_max is the ``[current]`` table's max_A / max_eps.
    """

    # "drag": maximise the orbit-averaged deorbit (along-track, −y) force; "thrust": the
    # +y force; "libration": minimise the tip-line amplitude max(|θ|, |φ|) at the nodes
    # subject to a mean drag of at least min_drag_N.
    objective: str = setting(REQUIRED, "'drag', 'thrust' or 'libration'",
                             one_of("drag", "thrust", "libration"))
    parametrization: str = setting("fourier", "'fourier' (coefficients of a Fourier series) "
                                   "or 'nodes' (free current at every node)",
                                   one_of("fourier", "nodes"))
    harmonics: int = setting(4, "an integer from 0 to 50", _within(0, 50))
    nodes: int = setting(150, "an integer from 10 to 1000", _within(10, 1000))
    # K LGL segments of degree P = nodes/K each (tetherocp.collocation.segmented): the KKT
    # matrix is banded instead of dense within each state's nodes, several times faster
    # (README benchmark). The default 1 is the orbit solver's single global polynomial,
    # kept so that today's optima stay as they are: bounds hold at the NLP's nodes, so a
    # segmented optimum differs from the global one by the node placement (about 1e-4 of
    # the objective at N = 150), and a cold start may reach another local optimum. P
    # must resolve one segment: P >= 20 for the dumbbell's large swings, P >= 10 for the
    # flexible examples (e.g. nodes = 80, segments = 8).
    segments: int = setting(1, "an integer from 1 to 500 that divides nodes, at least 2 "
                            "nodes per segment", _within(1, 500))
    theta_max_deg: float | None = setting(None, "an angle in (0, 90] deg",
                                          _within(0.0, 90.0, lo_open=True))
    phi_max_deg: float | None = setting(None, "an angle in (0, 90] deg",
                                        _within(0.0, 90.0, lo_open=True))
    midpoint_deflection_max_m: float | None = setting(None, "a finite distance > 0 m",
                                                      lambda v: v > 0)
    mean_current_max_A: float | None = setting(None, "a finite current > 0 A", lambda v: v > 0)
    mean_current_max_eps: float | None = setting(None, "a finite dimensionless current > 0",
                                                 lambda v: v > 0)
    mean_current_A: float | None = setting(None, "a finite current >= 0 A", lambda v: v >= 0)
    mean_current_eps: float | None = setting(None, "a finite dimensionless current >= 0",
                                             lambda v: v >= 0)
    min_drag_N: float | None = setting(None, "a finite force in N")
    tol: float = setting(1e-9, "a tolerance from 1e-14 to 1e-2", _within(1e-14, 1e-2))
    max_iter: int = setting(1000, "an integer from 1 to 100000", _within(1, 100_000))


_TOP = {"name": str, "description": str}
#: The tables every problem file has.
_TABLES = {"tether": TetherSettings, "orbit": OrbitSettings, "current": CurrentSettings}
#: The tables of a problem file whose keys an override (``--set``, a sweep axis) may change.
PROBLEM_TABLES = tuple(_TABLES)
#: Tables a problem may leave out.
_OPTIONAL_TABLES = {"optimize": OptimizeSettings}
_ALL_TABLES = {**_TABLES, **_OPTIONAL_TABLES}


@dataclass(frozen=True)
class CurrentLaw:
    """Open-loop control law u(ν) = mean + amplitude · sin(harmonic · ν) [+ Fourier terms].

    Attributes
    ----------
    mean, amplitude : float
        In the model's control unit: ε̄ (dimensionless) for the dumbbell, A for the
        flexible tether.
    harmonic : int
        k, the number of current cycles per orbit.
    unit : str
        ``"eps"`` or ``"A"``.
    limits : tuple of float
        (u_min, u_max) the tether can carry, in the same unit: by default (0, ∞), since a
        bare tether cannot reverse its current. Not part of the law's identity (a stored
        orbit solved without limits still fits a problem that states them).
    cos, sin : tuple of float
        The ``fourier`` law's a_1 … a_K and b_1 … b_K (same length, in the law's unit), added
        to ``mean`` (a_0); empty for the constant and harmonic laws. A fourier law has
        ``amplitude`` 0.
    file_unit : str
        The unit the problem file's ``[current]`` table gives the current in: ``"A"`` or
        ``"eps"``; by default ``unit``. A dumbbell law given in amperes has unit ``"eps"``
        and file unit ``"A"``.
    amperes_per_unit : float
        I / u, A per unit of the law: 1 for a law in amperes, the dumbbell's
        μ (m_s + m_t/3) / (f_e μ_m) for ε̄. Not part of the law's identity (it follows from
        the problem's parameters).
    """

    mean: float
    amplitude: float
    harmonic: int
    unit: str
    limits: tuple[float, float] = field(default=(0.0, math.inf), compare=False)
    cos: tuple[float, ...] = ()
    sin: tuple[float, ...] = ()
    file_unit: str = field(default="", compare=False)
    amperes_per_unit: float = field(default=1.0, compare=False)

    def __post_init__(self) -> None:
        if not self.file_unit:
            object.__setattr__(self, "file_unit", self.unit)

    @property
    def file_units_per_unit(self) -> float:
        """The file unit's value of one unit of the law.

        Returns
        -------
        float
            ``amperes_per_unit`` (A per unit) when the file gives amperes, else 1: a
            value in the law's unit times this is the value a ``[current]`` table writes.
        """
        return self.amperes_per_unit if self.file_unit == "A" else 1.0

    @property
    def is_fourier(self) -> bool:
        """Whether the law has Fourier terms beyond mean + amplitude sin(kν)."""
        return bool(self.cos or self.sin)

    @cached_property
    def series(self) -> FourierSeries:
        """The Fourier terms (a_0 = 0) as a :class:`~tetherocp.fourier.FourierSeries`."""
        return FourierSeries(np.array((0.0,) + tuple(self.cos)),
                             np.array((0.0,) + tuple(self.sin)))

    def expression(self, nu):
        """The law as a CasADi expression (or float) of ν.

        Parameters
        ----------
        nu : float or casadi.SX or casadi.MX
            True anomaly, rad.

        Returns
        -------
        float or casadi.SX or casadi.MX
            u(ν), in the law's unit (:attr:`unit`: A, or the dimensionless ε̄); a float
            for a numeric ν.
        """
        return self.expression_of(nu, self.mean, self.amplitude)

    def expression_of(self, nu, mean, amplitude):
        """The law with its mean and amplitude replaced (e.g. by CasADi parameters).

        Parameters
        ----------
        nu : float or casadi.SX
            True anomaly, rad.
        mean, amplitude : float or casadi.SX
            In the law's unit; the Fourier terms, if any, are added unchanged.

        Returns
        -------
        float or casadi.SX or casadi.MX
            u(ν) = mean + amplitude sin(kν) [+ the Fourier terms], in the law's unit; a
            float when every argument is numeric.
        """
        u = mean + amplitude * ca.sin(self.harmonic * nu)
        if self.is_fourier:
            # Only for fourier laws, so the constant and harmonic laws keep their graph.
            u = u + self.series.expression(nu)
        return u

    def values(self, nu) -> np.ndarray:
        """The law at numeric ν, as an array.

        Parameters
        ----------
        nu : array_like
            True anomaly, rad.

        Returns
        -------
        numpy.ndarray
            u(ν), shaped like ``nu``, in the law's unit (A, or the dimensionless ε̄).
        """
        nu = np.asarray(nu, dtype=float)
        u = self.mean + self.amplitude * np.sin(self.harmonic * nu)
        return u + self.series(nu) if self.is_fourier else u

    def __call__(self, nu):
        return self.expression(nu)

    @cached_property
    def function(self) -> ca.Function:
        """``(nu) -> u`` as a casadi.Function."""
        nu = ca.SX.sym("nu")
        return ca.Function("current_law", [nu], [self.expression(nu)], ["nu"], ["u"])


@dataclass(frozen=True)
class ProblemSettings:
    """The validated tables of a problem file, every key with its value or its default.

    Attributes
    ----------
    tether : TetherSettings
        ``[tether]``.
    orbit : OrbitSettings
        ``[orbit]``.
    current : CurrentSettings
        ``[current]``; its ``harmonic`` is None for a ``fourier`` law, which has no such
        key.
    optimize : OptimizeSettings or None
        ``[optimize]``, None for a problem without one.
    top_level : tuple of (str, str)
        The file's top-level keys (``name``, ``description``) with their values, in the
        file's order.
    """

    tether: TetherSettings
    orbit: OrbitSettings
    current: CurrentSettings
    optimize: OptimizeSettings | None = None
    top_level: tuple[tuple[str, str], ...] = ()

    def __getitem__(self, table: str) -> Table:
        tables = self.tables()
        if table not in tables:
            raise KeyError(table)
        return tables[table]

    def tables(self) -> dict[str, Table]:
        """The tables the problem has.

        Returns
        -------
        dict of str to Table
            ``tether``, ``orbit``, ``current`` and, if given, ``optimize``, in that order.
        """
        tables = {"tether": self.tether, "orbit": self.orbit, "current": self.current}
        if self.optimize is not None:
            tables["optimize"] = self.optimize
        return tables

    def to_data(self) -> dict:
        """The problem as a TOML document of plain values (what :func:`to_toml` writes).

        Returns
        -------
        dict
            The top-level keys, then every table as a dict of the keys that have a value
            (defaults included), in declaration order; a fresh copy the caller may change.
        """
        data: dict[str, Any] = dict(self.top_level)
        for name, table in self.tables().items():
            data[name] = copy.deepcopy(dict(table))
        return data


@dataclass(frozen=True)
class Problem:
    """A validated, immutable problem.

    Attributes
    ----------
    name : str
        Short name (the file stem unless the file gives one).
    kind : str
        ``"dumbbell"`` or ``"flexible"``.
    params : TetherParameters
        Physical parameters in SI units.
    current : CurrentLaw
        The reference (open-loop) current law in the model's control unit.
    text : str
        The problem as TOML text (the file's text, or a regenerated one after
        :meth:`with_value`), stored with every result.
    settings : ProblemSettings
        The validated tables the problem was made from.
    source : str
        Where the problem came from (a path, or ``"<string>"``).
    description : str
        The file's description line.
    """

    name: str
    kind: str
    params: TetherParameters
    current: CurrentLaw
    text: str = field(repr=False)
    settings: ProblemSettings = field(repr=False, compare=False)
    source: str = "<string>"
    description: str = ""

    @property
    def optimize(self) -> OptimizeSettings | None:
        """The validated ``[optimize]`` table (defaults filled in), or None without one."""
        return self.settings.optimize

    @cached_property
    def model(self) -> TetherModel:
        """The symbolic model (built on first use, then cached)."""
        return build_model(self.params, self.kind)

    def value(self, key: str) -> Any:
        """A validated value by dotted key.

        Parameters
        ----------
        key : str
            ``"table.key"``, e.g. ``"current.mean_A"``.

        Returns
        -------
        object
            The value (a default where the file gives none), in the key's unit.

        Raises
        ------
        ProblemError
            If the problem has no such key or the key has no value.
        """
        table, _, name = key.partition(".")
        try:
            return self.settings[table][name]
        except KeyError:
            raise ProblemError(f"{self.source}: no key {key!r} in this problem") from None

    def with_value(self, key: str, value: Any) -> Problem:
        """A copy of the problem with one dotted key changed and re-validated.

        Parameters
        ----------
        key : str
            ``"table.key"``, e.g. ``"current.mean_A"`` or ``"orbit.inclination_deg"``.
        value : Any
            The new value.

        Returns
        -------
        Problem
            Validated like a file, its :attr:`text` regenerated with the change.

        Raises
        ------
        ProblemError
            For an unknown key, or a value the problem does not allow.
        """
        return self.with_values({key: value})

    def with_values(self, items) -> Problem:
        """A copy of the problem with several dotted keys changed, validated once.

        Parameters
        ----------
        items : mapping or iterable of (str, object)
            ``{"optimize.theta_max_deg": 10.0, "optimize.phi_max_deg": 10.0}``; the keys
            as for :meth:`with_value`. They are validated together, so keys that need each
            other (``objective = "libration"`` and ``min_drag_N``) may change at once.

        Returns
        -------
        Problem
            Validated like a file, its :attr:`text` regenerated with the changes.

        Raises
        ------
        ProblemError
            For an unknown key, or values the problem does not allow.
        """
        data = self.settings.to_data()
        for key, value in (items.items() if isinstance(items, Mapping) else items):
            table, _, name = key.partition(".")
            if table not in _ALL_TABLES or name not in _ALL_TABLES[table].keys_declared():
                raise unknown_key(key, _ALL_TABLES, "problem parameter")
            data.setdefault(table, {})[name] = value
        if self.name:
            data["name"] = self.name
        return _from_data(data, to_toml(data), self.source)


def to_toml(data: dict) -> str:
    """Serialise a problem dictionary (top-level strings and tables of scalars) as TOML.

    Parameters
    ----------
    data : dict
        Top-level keys with string values, and tables (dicts) of numbers, strings, flags
        and lists of numbers.

    Returns
    -------
    str
        The TOML text: the top-level keys first, then one ``[table]`` per dict, in the
        dictionary's order.
    """
    lines = []
    for key, value in data.items():
        if not isinstance(value, dict):
            lines.append(f"{key} = {_toml_value(value)}")
    for key, value in data.items():
        if isinstance(value, dict):
            lines.append(f"\n[{key}]")
            lines.extend(f"{k} = {_toml_value(v)}" for k, v in value.items())
    return "\n".join(lines) + "\n"


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return str(v)


def load_problem(path: str | Path) -> Problem:
    """Read and validate a problem file.

    Parameters
    ----------
    path : str or pathlib.Path
        A TOML problem file, or the name of a shipped one (``"flexible_n8_fig9"``); a path
        that exists wins (:func:`tetherocp.data.resolve`).

    Returns
    -------
    Problem
        The validated problem; its name is the file stem unless the file gives one.

    Raises
    ------
    ProblemError
        If the file cannot be read or parsed, or any key is missing, unknown, of the
        wrong type or out of range; the message names the file, the key, the value and
        what is allowed.
    """
    path = resolve(path)
    text, data = read_toml(path, "problem file")
    problem = _from_data(data, text, str(path))
    if not problem.name:
        problem = replace(problem, name=path.stem)
    return problem


def parse_problem(text: str, source: str = "<string>") -> Problem:
    """Validate problem TOML ``text``; see :func:`load_problem`.

    Parameters
    ----------
    text : str
        The problem as TOML.
    source : str
        Where the text came from, for messages and :attr:`Problem.source`.

    Returns
    -------
    Problem
        The validated problem (its name empty unless the text gives one).

    Raises
    ------
    ProblemError
        As for :func:`load_problem`.
    """
    return _from_data(parse_toml(text, source), text, source)


def _table(source: str, data: dict, name: str) -> Table:
    """One validated table (an optional one that the file leaves out: its defaults)."""
    return parse_table(_ALL_TABLES[name], data.get(name), source, name,
                       missing_ok=name in _OPTIONAL_TABLES)


def _from_data(data: dict, text: str, source: str) -> Problem:
    if not isinstance(data, dict):
        raise ProblemError(f"{source}: a problem file must be a TOML document of tables")
    wrong = wrong_kind(source, data, "problem")
    if wrong:
        raise ProblemError(wrong)
    for key, value in data.items():
        if key in _ALL_TABLES:
            continue
        if key not in _TOP:
            allowed = ", ".join(list(_TOP) + [f"[{t}]" for t in _ALL_TABLES])
            raise ProblemError(f"{source}: unknown key {key!r}; allowed: {allowed}")
        if not isinstance(value, _TOP[key]):
            raise ProblemError(f"{source}: {key} = {value!r} must be a string")
    tether = _table(source, data, "tether")
    orbit = _table(source, data, "orbit")
    current = _table(source, data, "current")

    kind = tether.model
    if kind == "flexible" and tether.segments is None:
        raise ProblemError(f"{source}: missing key [tether] segments (flexible model)")
    if kind == "dumbbell" and tether.segments not in (None, 1):
        raise ProblemError(
            f"{source}: [tether] segments = {tether.segments!r} is not allowed for the "
            "dumbbell; expected 1 or no key"
        )
    params = TetherParameters(
        length_m=tether.length_m,
        subsatellite_mass_kg=tether.subsatellite_mass_kg,
        tether_mass_kg=tether.tether_mass_kg,
        radius_m=orbit.radius_m,
        inclination_deg=orbit.inclination_deg,
        perigee_deg=orbit.perigee_deg,
        segments=tether.segments or 1,
        mu_m3_s2=orbit.mu_m3_s2,
        dipole_T_m3=orbit.dipole_T_m3,
    )
    law = _current_law(source, kind, current, params, data["current"])
    optimize = None
    if "optimize" in data:
        optimize = _table(source, data, "optimize")
        _check_optimize(source, kind, optimize, law)
    # Derived numbers must be finite too: each key can be in range while the dimensionless
    # current (a ratio of them) overflows.
    for what, v in (("the orbital rate", params.omega_rad_s), ("the mean current", law.mean),
                    ("the current amplitude", law.amplitude)):
        if not math.isfinite(v):
            raise ProblemError(f"{source}: {what} derived from these values is {v!r}; "
                               "expected a finite number (check [current] and [orbit])")
    if current.law == "fourier":
        current = replace(current, harmonic=None)  # not part of the law
    settings = ProblemSettings(
        tether=tether, orbit=orbit, current=current, optimize=optimize,
        top_level=tuple((k, v) for k, v in data.items() if k in _TOP),
    )
    return Problem(
        name=data.get("name", ""),
        kind=kind,
        params=params,
        current=law,
        text=text,
        settings=settings,
        source=source,
        description=data.get("description", ""),
    )


def _current_law(source: str, kind: str, current: CurrentSettings, params: TetherParameters,
                 raw: dict) -> CurrentLaw:
    amps = [k for k in ("mean_A", "amplitude_A", "cos_A", "sin_A") if k in current]
    epss = [k for k in ("mean_eps", "amplitude_eps", "cos_eps", "sin_eps") if k in current]
    if amps and epss:
        raise ProblemError(
            f"{source}: [current] mixes {amps[0]} and {epss[0]}; give the current either in "
            "amperes (_A) or as the dimensionless eps (_eps)"
        )
    if kind == "flexible" and epss:
        raise ProblemError(
            f"{source}: [current] {epss[0]} is not allowed for the flexible model; expected "
            "mean_A (and amplitude_A) in amperes"
        )
    unit = "eps" if epss else "A"
    mean_key, amp_key = f"mean_{unit}", f"amplitude_{unit}"
    if mean_key not in current:
        raise ProblemError(f"{source}: missing key [current] {mean_key} (or mean_eps/mean_A)")
    if current["law"] == "constant" and current.get(amp_key, 0.0) != 0.0:
        raise ProblemError(
            f"{source}: [current] {amp_key} = {current[amp_key]!r} is not allowed with "
            "law = 'constant'; expected 0 or no key (or law = 'harmonic')"
        )
    if current["law"] == "harmonic" and amp_key not in current:
        raise ProblemError(f"{source}: missing key [current] {amp_key} (law = 'harmonic')")
    series_keys = [k for k in ("cos_A", "sin_A", "cos_eps", "sin_eps") if k in current]
    if current["law"] != "fourier" and series_keys:
        raise ProblemError(f"{source}: [current] {series_keys[0]} is not allowed with law = "
                           f"{current['law']!r}; expected law = 'fourier'")
    if current["law"] == "fourier":
        for key in (amp_key, "harmonic"):
            if key in raw:
                raise ProblemError(f"{source}: [current] {key} is not allowed with law = "
                                   f"'fourier'; expected mean_{unit}, cos_{unit}, sin_{unit}")
    cos = list(current.get(f"cos_{unit}", []))
    sin = list(current.get(f"sin_{unit}", []))
    width = max(len(cos), len(sin))
    cos += [0.0] * (width - len(cos))
    sin += [0.0] * (width - len(sin))
    mean, amplitude = current[mean_key], current.get(amp_key, 0.0)
    limit_keys = [k for k in ("min_A", "max_A", "min_eps", "max_eps") if k in current]
    if any(not k.endswith(unit) for k in limit_keys):
        raise ProblemError(f"{source}: [current] limits must be given in the unit of the law "
                           f"({unit}); got {', '.join(limit_keys)}")
    limits = (current.get(f"min_{unit}", 0.0), current.get(f"max_{unit}", math.inf))
    if not limits[0] < limits[1]:
        raise ProblemError(f"{source}: [current] min_{unit} = {limits[0]!r} must be below "
                           f"max_{unit} = {limits[1]!r}")
    amperes = 1.0
    if kind == "dumbbell":
        # I = ε̄ μ (m_s + m_t/3) / (f_e μ_m), the inverse of the conversion below. Each is
        # evaluated in its own order, as they always were: the law and the amperes derived
        # from it keep their last bits. Without a field (μ_m = 0) no current gives any ε̄.
        amperes = (params.mu_m3_s2 * (params.subsatellite_mass_kg + params.tether_mass_kg / 3)
                   / (current["current_factor"] * params.dipole_T_m3)
                   if params.dipole_T_m3 else math.inf)
    if kind == "dumbbell" and unit == "A":
        # ε̄ = f_e I μ_m / (μ (m_s + m_t/3)): the rod's inertia, not the tension mass.
        scale = (
            current["current_factor"]
            * params.dipole_T_m3
            / (params.mu_m3_s2 * (params.subsatellite_mass_kg + params.tether_mass_kg / 3))
        )
        return CurrentLaw(mean * scale, amplitude * scale, current["harmonic"], "eps",
                          (limits[0] * scale, limits[1] * scale),
                          tuple(c * scale for c in cos), tuple(c * scale for c in sin),
                          file_unit="A", amperes_per_unit=amperes)
    return CurrentLaw(mean, amplitude, current["harmonic"], unit, limits, tuple(cos), tuple(sin),
                      file_unit=unit, amperes_per_unit=amperes)


def _check_optimize(source: str, kind: str, opt: OptimizeSettings, law: CurrentLaw) -> None:
    """Cross-key checks of a validated ``[optimize]`` table.

    The mean-current budgets must be in the unit the ``[current]`` table gave its current
    in (the law's ``file_unit``).
    """
    file_unit = law.file_unit
    other = "eps" if file_unit == "A" else "A"
    for key in opt:
        if key.endswith(f"_{other}"):
            raise ProblemError(f"{source}: [optimize] {key} is not allowed here; give it in the "
                               f"unit of [current] ({key[: -len(other)]}{file_unit})")
    if kind != "flexible" and "midpoint_deflection_max_m" in opt:
        raise ProblemError(f"{source}: [optimize] midpoint_deflection_max_m is not allowed for "
                           "the dumbbell (a rigid rod does not deflect); expected the flexible "
                           "model")
    if not math.isfinite(law.limits[1]):
        raise ProblemError(f"{source}: [optimize] needs I_max: give [current] max_{file_unit}")
    if opt["nodes"] % opt["segments"] or opt["nodes"] < 2 * opt["segments"]:
        raise ProblemError(f"{source}: [optimize] segments = {opt['segments']} must divide "
                           f"nodes = {opt['nodes']} with at least 2 nodes per segment")
    if opt["objective"] == "libration" and "min_drag_N" not in opt:
        raise ProblemError(f"{source}: [optimize] min_drag_N is required with objective = "
                           "'libration' (the mean deorbit force to keep, N)")
    budgets = [k for k in opt if k.startswith("mean_current_")]
    if len(budgets) > 1:
        raise ProblemError(f"{source}: [optimize] {budgets[0]} and {budgets[1]} together; give "
                           "one mean-current budget")
