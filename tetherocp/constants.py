"""Physical constants and defaults shared by every model (SI units)."""

#: Earth's gravitational parameter, m^3/s^2.
MU_EARTH_M3_S2 = 3.986004418e14

#: Strength of the Earth's (non-tilted) magnetic dipole, T·m^3.
DIPOLE_T_M3 = 8.0e15

#: Current distribution factor of a uniform current on a rigid tether (dimensionless).
F_E_UNIFORM = 0.5

#: Polynomial degrees N a periodic-orbit solve accepts: below 10 the libration cycle is not
#: resolved, and above 1000 the dense collocation matrices (O(N²) per state pair) outgrow
#: the machine.
NODES_RANGE = (10, 1000)
