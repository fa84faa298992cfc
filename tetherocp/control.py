"""Energy-rate feedback of the tether current, Eqs. (11)–(15) of the paper.

The applied control is the reference scaled by the feedback ratio,

    u = u_ref (1 − k1 s (E − E_ref) − k2 s (ℰ − ℰ_ref)),   s = sign(u_ref),

which is Eq. (13) with Eqs. (14)–(15) written as I = I_ref (1 + Δε̄/ε̄_ref): the controller
needs only ratios, so the same law drives ε̄ (dumbbell) or amperes (flexible). E is the
energy-rate function (Eq. 12) on the libration state (the line from the main satellite to
the tip) and ℰ the same function on the tether tangent at the main satellite, which is what
a tension sensor there sees. For the dumbbell the two coincide; use k2 = 0.

Sign of the lateral term (a departure from the text): Eq. (15) is printed with +k2. In this
model — checked against an independent Cartesian formulation — the printed sign feeds the
lateral modes: with the paper's k1 = 2, k2 = 0.45 around the Fig. 9 orbit the current
saturates within an orbit and the tip leaves the reference by over 10 km, while with the
sign of Eq. (14) the same gains damp both librations and lateral modes faster than k1
alone. The law therefore uses −k2, so the paper's positive gains keep their meaning
("more k2, more lateral damping"); ``LATERAL_SIGN`` records the choice.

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

#: Sign of the lateral term relative to Eq. (15) as printed (see the module notes).
LATERAL_SIGN = -1.0


@dataclass(frozen=True)
class ReferenceEnergy:
    """Reference energy-rate terms of a periodic orbit as Fourier series of ν.

    Attributes
    ----------
    libration, tangent : FourierSeries
        E_ref(ν) and ℰ_ref(ν).
    """

    libration: FourierSeries
    tangent: FourierSeries

    @classmethod
    def from_states(cls, model: TetherModel, states_uniform) -> ReferenceEnergy:
        """Fit both series to orbit states sampled at ν_j = 2π j / M, j = 0 … M−1.

        Parameters
        ----------
        model : TetherModel
            The model the orbit belongs to.
        states_uniform : array_like
            Orbit states, shape (M, nx), on the uniform grid (M ≥ 64 recommended).
        """
        x = np.asarray(states_uniform, dtype=float)
        m = x.shape[0]
        nu = 2 * np.pi * np.arange(m) / m
        e = np.array(model.energy_rate.map(m)(x.T, nu[None, :])).ravel()
        e_tan = np.array(model.tangent_energy_rate.map(m)(x.T, nu[None, :])).ravel()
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

    Attributes
    ----------
    function : casadi.Function
        ``(x, nu, gains[2]) -> u``, gains = [k1, k2].
    """

    model: TetherModel
    law: CurrentLaw
    reference: ReferenceEnergy
    limits: tuple[float, float] | None = None
    function: ca.Function = field(init=False, repr=False)

    def __post_init__(self):
        x = ca.SX.sym("x", self.model.nx)
        nu = ca.SX.sym("nu")
        gains = ca.SX.sym("gains", 2)
        u_ref = self.law.expression(nu)
        e_err = self.model.energy_rate(x, nu) - self.reference.libration.expression(nu)
        etan_err = self.model.tangent_energy_rate(x, nu) - self.reference.tangent.expression(nu)
        s = ca.sign(u_ref)
        u = u_ref * (1 - gains[0] * s * e_err + LATERAL_SIGN * gains[1] * s * etan_err)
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
