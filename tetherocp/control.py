"""Energy-rate feedback of the tether current, Eqs. (11)–(15) of the paper.

The applied control is the reference scaled by the feedback ratio,

    u = u_ref (1 − k1 s (E − E_ref) + σ k2 s (ℰ − ℰ_ref)),   s = sign(u_ref),

which is Eq. (13) with Eqs. (14)–(15) written as I = I_ref (1 + Δε̄/ε̄_ref): the controller
needs only ratios, so the same law drives ε̄ (dumbbell) or amperes (flexible). σ = +1 is
Eq. (15) as printed. E is the energy-rate function (Eq. 12) on the libration state (the
line from the main satellite to the tip) and ℰ the lateral term below. For the dumbbell
the two coincide; use k2 = 0.

Two readings of ℰ (``lateral_reference``). The paper: ℰ "is defined similarly to Eq. (12),
except that it uses a point of reference close to the main satellite … the first
discretized mass".

* ``"first_mass"`` (default): Eq. (12) with its point of reference moved from the main
  satellite to the first discretized mass (mass n): ℰ is Eq. (12) on the line from that
  mass to the tip. Read this way the printed +k2 of Eq. (15) is used as printed.
* ``"tangent"``: Eq. (12) on the tether tangent at the main satellite (segment n, the
  direction a tension sensor there sees). Read this way the printed +k2 feeds the lateral
  modes (around Fig. 9 with k1 = 2, k2 = 0.45 the current saturates within an orbit), so
  the sign of Eq. (14) is used instead, −k2.

``lateral_sign = "auto"`` takes the sign each reading needs; ``"printed"`` (+1) and
``"flipped"`` (−1) force one, to show what the other combination does.

Interpretation (the paper leaves it implicit): the reference terms E_ref(ν), ℰ_ref(ν) are
those of the stored periodic orbit; they enter the per-step Function as Fourier series of ν
fitted to the orbit, and u_ref(ν) is the problem's current law.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from tetherocp.fourier import FourierSeries
from tetherocp.models import TetherModel
from tetherocp.problem import CurrentLaw

#: ℰ readings and the sign of Eq. (15) each needs (see the module notes).
LATERAL_READINGS = {"first_mass": 1.0, "tangent": -1.0}
_SIGNS = {"printed": 1.0, "flipped": -1.0}


def lateral_sign(reference: str, sign: str = "auto") -> float:
    """Sign of the k2 term relative to Eq. (15) as printed.

    Parameters
    ----------
    reference : str
        ``"first_mass"`` or ``"tangent"`` (the reading of ℰ).
    sign : str
        ``"auto"`` (the reading's own sign), ``"printed"`` or ``"flipped"``.

    Returns
    -------
    float
        +1.0 for the printed sign, -1.0 for the flipped one.
    """
    if reference not in LATERAL_READINGS:
        raise ValueError(f"unknown reading of the lateral energy {reference!r}; expected one "
                         f"of {tuple(LATERAL_READINGS)}")
    if sign == "auto":
        return LATERAL_READINGS[reference]
    if sign not in _SIGNS:
        raise ValueError(f"unknown lateral sign {sign!r}; expected 'auto', 'printed' or "
                         "'flipped'")
    return _SIGNS[sign]


def lateral_energy(model: TetherModel, reference: str) -> ca.Function:
    """The model's ℰ Function for a reading.

    Parameters
    ----------
    model : TetherModel
        The model whose state the controller reads.
    reference : str
        ``"first_mass"`` or ``"tangent"`` (see the module notes).

    Returns
    -------
    casadi.Function
        ``(x, nu) -> E`` on the model's state; nondimensional (units of the energy-rate
        function of Eq. 12).
    """
    if reference == "first_mass":
        return model.first_mass_energy_rate
    if reference == "tangent":
        return model.tangent_energy_rate
    raise ValueError(f"unknown reading of the lateral energy {reference!r}; expected one of "
                     f"{tuple(LATERAL_READINGS)}")


@dataclass(frozen=True)
class ReferenceEnergy:
    """Reference energy-rate terms of a periodic orbit as Fourier series of ν.

    Attributes
    ----------
    libration, tangent : FourierSeries
        E_ref(ν) and ℰ_ref(ν) (ℰ of the reading the series was fitted for).
    """

    libration: FourierSeries
    tangent: FourierSeries

    @classmethod
    def from_states(cls, model: TetherModel, states_uniform,
                    lateral_reference: str = "first_mass") -> ReferenceEnergy:
        """Fit both series to orbit states sampled at ν_j = 2π j / M, j = 0 … M−1.

        Parameters
        ----------
        model : TetherModel
            The model the orbit belongs to.
        states_uniform : array_like
            Orbit states, shape (M, nx), on the uniform grid (M ≥ 64 recommended).
        lateral_reference : str
            The reading of ℰ (see the module notes).

        Returns
        -------
        ReferenceEnergy
            The Fourier series of E and ℰ along the orbit, functions of ν (rad).
        """
        x = np.asarray(states_uniform, dtype=float)
        m = x.shape[0]
        nu = 2 * np.pi * np.arange(m) / m
        e = np.array(model.energy_rate.map(m)(x.T, nu[None, :])).ravel()
        e_tan = np.array(lateral_energy(model, lateral_reference).map(m)(x.T, nu[None, :])).ravel()
        return cls(FourierSeries.fit(e), FourierSeries.fit(e_tan))


@dataclass(frozen=True)
class EnergyRateController:
    """Energy-rate feedback as a ``casadi.Function``.

    Parameters
    ----------
    model : TetherModel
        Model whose state the controller reads (the filter's model, in closed loop).
    law : CurrentLaw
        Reference control u_ref(ν) (ε̄ for the dumbbell, A for the flexible tether).
    reference : ReferenceEnergy
        E_ref and ℰ_ref of the periodic orbit tracked.
    limits : tuple of float, optional
        (u_min, u_max) saturation of the applied control, in the control's unit.
    lateral_reference : str
        The reading of ℰ: ``"first_mass"`` or ``"tangent"``; ``reference`` must have
        been fitted for the same reading.
    lateral_sign : str
        ``"auto"``, ``"printed"`` or ``"flipped"`` (see :func:`lateral_sign`).

    Attributes
    ----------
    function : casadi.Function
        ``(x, nu, gains[2]) -> u``, gains = [k1, k2].
    """

    model: TetherModel
    law: CurrentLaw
    reference: ReferenceEnergy
    limits: tuple[float, float] | None = None
    lateral_reference: str = "first_mass"
    lateral_sign: str = "auto"
    function: ca.Function = field(init=False, repr=False)

    def __post_init__(self):
        x = ca.SX.sym("x", self.model.nx)
        nu = ca.SX.sym("nu")
        gains = ca.SX.sym("gains", 2)
        u_ref = self.law.expression(nu)
        e_err = self.model.energy_rate(x, nu) - self.reference.libration.expression(nu)
        etan_err = (lateral_energy(self.model, self.lateral_reference)(x, nu)
                    - self.reference.tangent.expression(nu))
        s = ca.sign(u_ref)
        sign = lateral_sign(self.lateral_reference, self.lateral_sign)
        u = u_ref * (1 - gains[0] * s * e_err + sign * gains[1] * s * etan_err)
        if self.limits is not None:
            lo, hi = self.limits
            if not lo < hi:
                raise ValueError(f"current limits must satisfy min < max, got {self.limits}")
            u = ca.fmin(ca.fmax(u, lo), hi)
        fn = ca.Function("energy_rate_control", [x, nu, gains], [u], ["x", "nu", "gains"], ["u"])
        object.__setattr__(self, "function", fn)

    def __call__(self, x, nu, k1: float, k2: float = 0.0) -> float:
        """Applied control at state ``x`` and true anomaly ``nu`` (numeric)."""
        return float(self.function(x, nu, [k1, k2]))
