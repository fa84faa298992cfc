"""The interface every tether model exposes: named ``casadi.Function`` objects.

A model is built once from :class:`~tetherocp.models.parameters.TetherParameters`; all
downstream code (periodic orbits, filter, controller, simulation) only calls the Functions
held here, never the expressions.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from tetherocp.models.parameters import TetherParameters


@dataclass(frozen=True, eq=False)
class TetherModel:
    """Symbolic tether model as a bundle of CasADi Functions.

    All Functions take the state ``x`` (length ``nx``, order ``[q; q']`` with
    ``q = [θ_1 … θ_n, φ_1 … φ_n]``, rad and rad per unit ν), the true anomaly ``nu`` (rad)
    and, where forces matter, the control ``u`` (ε̄ for the dumbbell, amperes for the
    flexible tether).

    Attributes
    ----------
    kind : str
        ``"dumbbell"`` or ``"flexible"``.
    params : TetherParameters
        Physical parameters the model was built from.
    n : int
        Number of segments (1 for the dumbbell).
    masses : numpy.ndarray
        Point masses, kg, mass 1 (the subsatellite end) first; shape (n,).
    state_names : tuple of str
        Names of the state components in order.
    control_name : str
        ``"eps"`` (dimensionless ε̄) or ``"current_A"``.
    rhs : casadi.Function
        ``(x, nu, u) -> xdot``: dx/dν.
    measure : casadi.Function
        ``(x, nu, u) -> y``: the sensor outputs (tension vector at the main satellite, N;
        for the flexible tether also the tip position, m).
    tensions : casadi.Function
        ``(x, nu, u) -> T``: tension of each segment, N, segment 1 first.
    positions : casadi.Function
        ``(x) -> r``: 3 × (n+1) positions of the masses in the orbital frame, m, mass 1
        first and the main satellite (origin) last.
    velocities : casadi.Function
        ``(x) -> v``: 3 × (n+1) ν-rates of those positions, m per unit ν.
    tip : casadi.Function
        ``(x) -> (r, v)``: tip position, m, and its rate d/dν, m per unit ν.
    midpoint : casadi.Function
        ``(x) -> r``: position of the tether point at arc length L/2, m.
    libration : casadi.Function
        ``(x) -> [θ, φ, θ', φ']`` of the line from the main satellite to the tip.
    tangent : casadi.Function
        ``(x) -> [θ, φ, θ', φ']`` of the tether tangent at the main satellite.
    energy_rate : casadi.Function
        ``(x, nu) -> E``: energy-rate function of Eq. (12) on the libration state.
    tangent_energy_rate : casadi.Function
        ``(x, nu) -> ℰ``: the same function on the tangent at the main satellite.
    first_mass_energy_rate : casadi.Function
        ``(x, nu) -> ℰ``: the same function on the line from the first discretized mass
        (mass n, next to the main satellite) to the tip; for n = 1 and the dumbbell, the
        tether line.
    jacobi : casadi.Function
        ``(x) -> J``: Jacobi integral ``Σ m_k [½|r_k'|² − 3/2 x_k² + ½ z_k²]`` (nondimensional
        lengths, masses in kg); conserved at zero current.
    """

    kind: str
    params: TetherParameters
    n: int
    masses: np.ndarray
    state_names: tuple[str, ...]
    control_name: str
    rhs: ca.Function
    measure: ca.Function
    tensions: ca.Function
    positions: ca.Function
    velocities: ca.Function
    tip: ca.Function
    midpoint: ca.Function
    libration: ca.Function
    tangent: ca.Function
    energy_rate: ca.Function
    tangent_energy_rate: ca.Function
    first_mass_energy_rate: ca.Function
    jacobi: ca.Function

    @property
    def nx(self) -> int:
        """State dimension 4n."""
        return 4 * self.n

    @property
    def ny(self) -> int:
        """Number of sensor outputs."""
        return self.measure.size1_out(0)

    @property
    def measurement_groups(self) -> dict[str, tuple[int, ...]]:
        """Rows of :attr:`measure` by sensor, in their order.

        ``"tension"``: the tension vector at the main satellite (x, y, z of the orbital
        frame, N); for the flexible tether also ``"gps"``: the tip's position (x, y, z, m).
        """
        groups = {"tension": (0, 1, 2)}
        if self.ny > 3:
            groups["gps"] = tuple(range(3, self.ny))
        return groups

    @property
    def measurement_names(self) -> tuple[str, ...]:
        """Name of each row of :attr:`measure`, with its unit: ``tension_x_N`` …
        ``tension_z_N`` (and ``gps_x_m`` … ``gps_z_m``), by :attr:`measurement_groups`."""
        units = {"tension": "N", "gps": "m"}
        return tuple(f"{group}_{axis}_{units[group]}" for group, rows in
                     self.measurement_groups.items() for axis in "xyz"[:len(rows)])

    def equilibrium(self) -> np.ndarray:
        """Straight tether on the local vertical at rest: the zero state.

        Returns
        -------
        numpy.ndarray, shape (nx,)
            Zeros: every angle (rad) and rate (rad per unit ν) at rest.
        """
        return np.zeros(self.nx)

    def __repr__(self) -> str:
        p = self.params
        return (
            f"TetherModel(kind={self.kind!r}, n={self.n}, L={p.length_m:g} m, "
            f"m_s={p.subsatellite_mass_kg:g} kg, m_t={p.tether_mass_kg:g} kg, "
            f"i={p.inclination_deg:g} deg)"
        )


def state_names(n: int) -> tuple[str, ...]:
    """State names in the models' order: θ_1 … θ_n, φ_1 … φ_n, then their ν-rates.

    Parameters
    ----------
    n : int
        Number of segments (1: the dumbbell).

    Returns
    -------
    tuple of str
        ``theta``, ``phi``, ``theta_rate``, ``phi_rate`` for n = 1; ``theta_1`` …
        ``theta_n``, ``phi_1`` … ``phi_n`` and their ``_rate`` names otherwise.
    """
    if n == 1:
        return ("theta", "phi", "theta_rate", "phi_rate")
    q = [f"theta_{j}" for j in range(1, n + 1)] + [f"phi_{j}" for j in range(1, n + 1)]
    return tuple(q + [f"{name}_rate" for name in q])


def line_angles(r, v):
    """Spherical angles and their rates of the line from the origin to ``r``.

    Parameters
    ----------
    r, v : casadi.SX
        Position and its ν-rate (any length unit).

    Returns
    -------
    casadi.SX
        [θ, φ, θ', φ'] with θ = atan2(y, x), φ = atan2(z, sqrt(x² + y²)).
    """
    rho2 = r[0] ** 2 + r[1] ** 2
    rho = ca.sqrt(rho2)
    theta = ca.atan2(r[1], r[0])
    phi = ca.atan2(r[2], rho)
    theta_rate = (r[0] * v[1] - r[1] * v[0]) / rho2
    rho_rate = (r[0] * v[0] + r[1] * v[1]) / rho
    phi_rate = (rho * v[2] - r[2] * rho_rate) / (rho2 + r[2] ** 2)
    return ca.vertcat(theta, phi, theta_rate, phi_rate)
