"""Truncated Fourier series of 2π-periodic functions, as numbers and as CasADi expressions.

The controller needs reference quantities (E_ref(ν), ℰ_ref(ν)) inside a per-step
``casadi.Function`` that compiles to C; a short Fourier series of a smooth periodic orbit is
spectrally accurate and costs one sine, one cosine and a few multiply-adds per harmonic.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np


@dataclass(frozen=True)
class FourierSeries:
    """f(ν) = a_0 + Σ_{k=1}^{K} (a_k cos kν + b_k sin kν).

    Attributes
    ----------
    a : numpy.ndarray
        Cosine coefficients a_0 … a_K.
    b : numpy.ndarray
        Sine coefficients b_0 … b_K (b_0 = 0).
    """

    a: np.ndarray
    b: np.ndarray

    @classmethod
    def fit(cls, samples, harmonics: int | None = None, rtol: float = 1e-13) -> FourierSeries:
        """Series through uniform samples f(2π j / M), j = 0 … M−1.

        Parameters
        ----------
        samples : array_like
            Values on the uniform grid, shape (M,).
        harmonics : int, optional
            Highest harmonic kept (default: all below the Nyquist frequency).
        rtol : float
            Trailing harmonics whose magnitude is below ``rtol`` × the largest are dropped.

        Returns
        -------
        FourierSeries
            ``a_0 + sum_k (a_k cos kν + b_k sin kν)`` interpolating the samples, in their unit.
        """
        f = np.asarray(samples, dtype=float)
        m = f.size
        c = np.fft.rfft(f) / m
        top = (m - 1) // 2 if harmonics is None else min(harmonics, (m - 1) // 2)
        a = np.concatenate([[c[0].real], 2 * c[1 : top + 1].real])
        b = np.concatenate([[0.0], -2 * c[1 : top + 1].imag])
        mag = np.hypot(a, b)
        keep = np.nonzero(mag > rtol * max(mag.max(), 1e-300))[0]
        k = int(keep[-1]) if keep.size else 0
        return cls(a[: k + 1].copy(), b[: k + 1].copy())

    @property
    def harmonics(self) -> int:
        """Highest harmonic K."""
        return self.a.size - 1

    def __call__(self, nu):
        """Evaluate at numeric ν (array_like)."""
        nu = np.asarray(nu, dtype=float)
        k = np.arange(self.a.size)
        phase = np.multiply.outer(nu, k)
        return np.cos(phase) @ self.a + np.sin(phase) @ self.b

    def expression(self, nu):
        """The series as a CasADi expression of ν.

        Uses the angle-addition recurrence for cos kν, sin kν, so only one sine and one
        cosine are evaluated; the recurrence's round-off grows like K ε, negligible here.

        Parameters
        ----------
        nu : casadi.SX or casadi.MX
            The true anomaly ν (rad), scalar.

        Returns
        -------
        casadi.SX or casadi.MX
            The series at ν, in the unit of the samples it was fitted to.
        """
        c1, s1 = ca.cos(nu), ca.sin(nu)
        total = self.a[0]
        ck, sk = c1, s1
        for k in range(1, self.a.size):
            total = total + self.a[k] * ck + self.b[k] * sk
            ck, sk = ck * c1 - sk * s1, sk * c1 + ck * s1
        return total
