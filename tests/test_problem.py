"""Problem files: the shipped files load, and every kind of bad input gives one clear error."""

from __future__ import annotations

import math
import tomllib

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import tetherocp
from tests.conftest import PROBLEMS
from tetherocp import ProblemError, load_problem, parse_problem
from tetherocp.cli import main

GOOD = """
[tether]
model = "flexible"
segments = 4
length_m = 10000.0
subsatellite_mass_kg = 200.0
tether_mass_kg = 10.0

[orbit]
radius_m = 6870e3
inclination_deg = 45.0

[current]
law = "harmonic"
mean_A = 5.0
amplitude_A = 1.0
"""


def _edit(text: str, old: str, new: str) -> str:
    assert old in text
    return text.replace(old, new)


SHIPPED = {
    "dumbbell_i45_eps1.5": ("dumbbell", 1, 45.0, 200.0, 1.5, 0.0),
    "dumbbell_i25_eps1.2_var": ("dumbbell", 1, 25.0, 200.0, 1.2, 0.6),
    "flexible_n8_fig9": ("flexible", 8, 45.0, 50.0, 1.0, 0.25),
    "flexible_n4_case1": ("flexible", 4, 45.0, 200.0, 5.0, 1.0),
    "flexible_n8_case1": ("flexible", 8, 45.0, 200.0, 5.0, 1.0),
    "flexible_n16_case1": ("flexible", 16, 45.0, 200.0, 5.0, 1.0),
    "flexible_n8_case4": ("flexible", 8, 45.0, 200.0, 4.0, 0.5),
}


@pytest.mark.parametrize("stem", sorted(SHIPPED))
def test_shipped_problem_files(stem):
    kind, n, inc, m_s, mean, amp = SHIPPED[stem]
    p = load_problem(PROBLEMS / f"{stem}.toml")
    assert (p.name, p.kind, p.params.segments, p.params.inclination_deg) == (stem, kind, n, inc)
    assert p.params.subsatellite_mass_kg == m_s
    assert p.params.length_m == 10_000.0 and p.params.radius_m == 6.87e6
    assert p.params.tether_mass_kg == 10.0
    assert (p.current.mean, p.current.amplitude, p.current.harmonic) == (mean, amp, 2)
    assert p.current.unit == ("eps" if kind == "dumbbell" else "A")
    assert p.model.n == n and p.model.nx == 4 * n


def test_problem_is_immutable_and_defaults_follow_design():
    p = parse_problem(GOOD)
    with pytest.raises(AttributeError):
        p.kind = "dumbbell"
    assert p.params.mu_m3_s2 == 3.986004418e14
    assert p.params.dipole_T_m3 == 8.0e15
    assert p.params.perigee_deg == 0.0
    assert p.current.harmonic == 2


def test_dumbbell_current_in_amperes_is_converted():
    text = _edit(GOOD, 'model = "flexible"\nsegments = 4', 'model = "dumbbell"')
    p = parse_problem(text)
    # ε̄ = f_e I μ_m / (μ (m_s + m_t/3)), f_e = 1/2: computed here by hand.
    scale = 0.5 * 8.0e15 / (3.986004418e14 * (200.0 + 10.0 / 3))
    assert p.current.unit == "eps"
    assert p.current.mean == pytest.approx(5.0 * scale, rel=1e-15)
    assert p.current.amplitude == pytest.approx(1.0 * scale, rel=1e-15)


def test_the_law_knows_its_file_unit_and_amperes_per_unit():
    # I = ε̄ μ (m_s + m_t/3) / (f_e μ_m): the inverse of the file's conversion, whichever
    # unit the file uses; the flexible tether's law is in amperes.
    dumbbell = _edit(GOOD, 'model = "flexible"\nsegments = 4', 'model = "dumbbell"')
    amperes = 3.986004418e14 * (200.0 + 10.0 / 3) / (0.5 * 8.0e15)
    in_amperes = parse_problem(dumbbell).current
    assert (in_amperes.unit, in_amperes.file_unit) == ("eps", "A")
    assert in_amperes.amperes_per_unit == pytest.approx(amperes, rel=1e-15)
    assert in_amperes.file_units_per_unit == in_amperes.amperes_per_unit
    assert in_amperes.mean * in_amperes.amperes_per_unit == pytest.approx(5.0, rel=1e-15)
    eps_problem = parse_problem(_edit(dumbbell, "mean_A = 5.0\namplitude_A = 1.0",
                                      "mean_eps = 1.5\namplitude_eps = 0.5"))
    in_eps = eps_problem.current
    assert (in_eps.unit, in_eps.file_unit, in_eps.file_units_per_unit) == ("eps", "eps", 1.0)
    assert in_eps.amperes_per_unit == in_amperes.amperes_per_unit
    flexible = parse_problem(GOOD).current
    assert (flexible.unit, flexible.file_unit, flexible.amperes_per_unit) == ("A", "A", 1.0)
    # Without a field no current moves the rod: a dimensionless law still loads.
    no_field = eps_problem.with_value("orbit.dipole_T_m3", 0.0).current
    assert no_field.mean == 1.5 and no_field.amperes_per_unit == math.inf
    # A law built by hand is in its own unit.
    assert tetherocp.CurrentLaw(1.0, 0.0, 2, "eps").file_unit == "eps"


def test_with_value_revalidates_and_regenerates_text():
    p = parse_problem(GOOD, source="x.toml")
    q = p.with_value("current.mean_A", 2.5)
    assert q.current.mean == 2.5 and p.current.mean == 5.0
    assert tomllib.loads(q.text)["current"]["mean_A"] == 2.5
    assert parse_problem(q.text).current == q.current
    with pytest.raises(ProblemError, match="inclination_deg = 200.0"):
        p.with_value("orbit.inclination_deg", 200.0)
    with pytest.raises(ProblemError, match="unknown problem parameter 'orbit.colour'"):
        p.with_value("orbit.colour", 1.0)


def test_problem_holds_its_validated_tables():
    from tetherocp.problem import CurrentSettings, TetherSettings, to_toml

    p = parse_problem(GOOD)
    assert isinstance(p.settings.tether, TetherSettings) and p.settings.tether.segments == 4
    assert isinstance(p.settings["current"], CurrentSettings)
    assert p.settings.current.mean_A == 5.0 and p.value("current.mean_A") == 5.0
    # defaults filled in, keys without a value absent
    assert p.value("orbit.perigee_deg") == 0.0 and "mean_eps" not in p.settings.current
    assert p.optimize is None and "optimize" not in p.settings.tables()
    # the tables written out and read back are the same tables
    again = parse_problem(to_toml(p.settings.to_data()))
    assert again.settings == p.settings and again.current == p.current


def test_with_values_validates_the_keys_together():
    text = GOOD + "max_A = 8.0\n\n[optimize]\nobjective = 'drag'\n"
    p = parse_problem(text)
    # libration needs min_drag_N: one key at a time the first change is refused
    with pytest.raises(ProblemError, match="min_drag_N is required"):
        p.with_value("optimize.objective", "libration")
    q = p.with_values({"optimize.objective": "libration", "optimize.min_drag_N": 0.01})
    assert (q.optimize.objective, q.optimize.min_drag_N) == ("libration", 0.01)
    assert q.text == p.with_values([("optimize.min_drag_N", 0.01),
                                    ("optimize.objective", "libration")]).text


BAD_CASES = [
    ("missing key", _edit(GOOD, "length_m = 10000.0\n", ""), r"missing key \[tether\] length_m"),
    ("missing table", _edit(GOOD, "[orbit]\nradius_m = 6870e3\ninclination_deg = 45.0\n", ""),
     r"missing table \[orbit\]"),
    ("unknown key", _edit(GOOD, "length_m", "colour = 1\nlength_m"), r"unknown key \[tether\] colour"),
    ("unknown table", GOOD + "\n[extra]\na = 1\n", "unknown key 'extra'"),
    ("wrong type", _edit(GOOD, "length_m = 10000.0", 'length_m = "10 km"'),
     r"\[tether\] length_m = '10 km' has type str"),
    ("negative mass", _edit(GOOD, "subsatellite_mass_kg = 200.0", "subsatellite_mass_kg = -1.0"),
     r"subsatellite_mass_kg = -1.0 is not allowed; expected a mass > 0 kg"),
    ("zero length", _edit(GOOD, "length_m = 10000.0", "length_m = 0.0"),
     r"length_m = 0.0 is not allowed; expected a length > 0 m"),
    ("segments < 1", _edit(GOOD, "segments = 4", "segments = 0"),
     r"segments = 0 is not allowed; expected an integer from 1 to 200"),
    ("segments float", _edit(GOOD, "segments = 4", "segments = 4.5"), r"segments = 4.5 has type"),
    ("inclination", _edit(GOOD, "inclination_deg = 45.0", "inclination_deg = 181.0"),
     r"inclination_deg = 181.0 is not allowed; expected an angle in \[0, 180\] deg"),
    ("negative inclination", _edit(GOOD, "inclination_deg = 45.0", "inclination_deg = -1"),
     r"inclination_deg = -1.0 is not allowed"),
    ("unknown model", _edit(GOOD, 'model = "flexible"', 'model = "elastic"'),
     r"model = 'elastic' is not allowed; expected 'dumbbell' or 'flexible'"),
    ("nan", _edit(GOOD, "mean_A = 5.0", "mean_A = nan"), r"mean_A = nan is not allowed"),
    ("eps on flexible",
     _edit(GOOD, "mean_A = 5.0\namplitude_A = 1.0", "mean_eps = 1.0\namplitude_eps = 0.1"),
     r"mean_eps is not allowed for the flexible model"),
    ("mixed units", _edit(GOOD, "amplitude_A = 1.0", "amplitude_eps = 1.0"),
     r"mixes mean_A and amplitude_eps"),
    ("harmonic without amplitude", _edit(GOOD, "amplitude_A = 1.0\n", ""),
     r"missing key \[current\] amplitude_A"),
    ("constant with amplitude", _edit(GOOD, 'law = "harmonic"', 'law = "constant"'),
     r"amplitude_A = 1.0 is not allowed with law = 'constant'"),
    ("bad toml", GOOD + "\n[tether\n", "not valid TOML"),
    ("boolean", _edit(GOOD, "tether_mass_kg = 10.0", "tether_mass_kg = true"),
     r"tether_mass_kg = True has type bool"),
    ("flexible without segments", _edit(GOOD, "segments = 4\n", ""), r"missing key \[tether\] segments"),
]


@pytest.mark.parametrize(("label", "text", "message"), BAD_CASES, ids=[c[0] for c in BAD_CASES])
def test_bad_input_names_key_value_and_allowed(label, text, message):
    with pytest.raises(ProblemError, match=message) as info:
        parse_problem(text, source="bad.toml")
    assert str(info.value).startswith("bad.toml: ")


@settings(max_examples=150, deadline=None)
@given(st.text(max_size=300))
def test_random_garbage_raises_problem_error_only(text):
    try:
        parse_problem(text)
    except ProblemError as exc:
        assert str(exc)
    else:  # pragma: no cover - garbage that is a valid problem would be astonishing
        pytest.fail("random text parsed as a problem")


_scalars = st.one_of(
    st.integers(-10**6, 10**6), st.floats(allow_nan=True, allow_infinity=True),
    st.booleans(), st.text(max_size=10),
)


@settings(max_examples=200, deadline=None)
@given(table=st.sampled_from(["tether", "orbit", "current"]), key=st.text(min_size=1, max_size=25),
       value=_scalars)
def test_random_values_either_validate_or_raise_clearly(table, key, value):
    data = tomllib.loads(GOOD)
    data[table][key] = value
    from tetherocp.problem import to_toml

    try:
        text = to_toml(data)
        tomllib.loads(text)
    except (tomllib.TOMLDecodeError, ValueError):
        return  # the value cannot be written as TOML at all (e.g. an odd key)
    try:
        p = parse_problem(text, source="h.toml")
    except ProblemError as exc:
        assert str(exc).startswith("h.toml: ")
        return
    # What validates is physical.
    assert p.params.length_m > 0 and p.params.subsatellite_mass_kg > 0
    assert 0 <= p.params.inclination_deg <= 180 and p.params.segments >= 1
    assert math.isfinite(p.current.mean) and math.isfinite(p.current.amplitude)


def test_unreadable_file(tmp_path):
    with pytest.raises(ProblemError, match="cannot read problem file"):
        load_problem(tmp_path / "missing.toml")


def test_cli_prints_the_reason_and_exits_2(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(_edit(GOOD, "length_m = 10000.0", "length_m = -5.0"))
    assert main(["periodic", str(bad), "-o", str(tmp_path / "o.h5")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "length_m = -5.0 is not allowed" in err[0]
    assert not list(tmp_path.glob("*.h5"))


def test_version():
    assert tetherocp.__version__
