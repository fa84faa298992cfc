"""Physical parameters of a tethered system, in SI units.

The models consume a :class:`TetherParameters`; problem files (``tetherocp.problem``)
produce one after validation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from tetherocp.constants import DIPOLE_T_M3, MU_EARTH_M3_S2


@dataclass(frozen=True)
class TetherParameters:
    """Geometry, masses and orbit of a tether hanging from a main satellite.

    Parameters
    ----------
    length_m : float
        Total tether length L, m.
    subsatellite_mass_kg : float
        Mass of the end body m_s, kg.
    tether_mass_kg : float
        Total tether mass m_t, kg.
    radius_m : float
        Radius R of the main satellite's circular orbit, m.
    inclination_deg : float
        Orbit inclination i, deg.
    perigee_deg : float
        Argument of perigee ϖ, deg (the field phase is ϖ + ν).
    segments : int
        Number n of tether segments (1 for the dumbbell).
    mu_m3_s2 : float
        Gravitational parameter μ, m^3/s^2.
    dipole_T_m3 : float
        Dipole strength μ_m, T·m^3.
    """

    length_m: float
    subsatellite_mass_kg: float
    tether_mass_kg: float
    radius_m: float
    inclination_deg: float
    perigee_deg: float = 0.0
    segments: int = 1
    mu_m3_s2: float = MU_EARTH_M3_S2
    dipole_T_m3: float = DIPOLE_T_M3

    @property
    def omega_rad_s(self) -> float:
        """Orbital rate ω = sqrt(μ/R³), rad/s."""
        return math.sqrt(self.mu_m3_s2 / self.radius_m**3)

    @property
    def period_s(self) -> float:
        """Orbital period 2π/ω, s."""
        return 2.0 * math.pi / self.omega_rad_s

    # Plain arithmetic rather than math.radians: the model builders also accept CasADi
    # symbols for the angles (continuation builds the field with a symbolic inclination).
    @property
    def inclination_rad(self) -> float:
        """Inclination i, rad."""
        return self.inclination_deg * (math.pi / 180.0)

    @property
    def perigee_rad(self) -> float:
        """Argument of perigee ϖ, rad."""
        return self.perigee_deg * (math.pi / 180.0)

    @property
    def field_scale_T(self) -> float:
        """Dipole field scale μ_m / R³ at the orbit, T."""
        return self.dipole_T_m3 / self.radius_m**3
