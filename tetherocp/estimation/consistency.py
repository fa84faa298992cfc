"""Filter consistency over Monte Carlo runs: NEES, NIS and normalised errors against χ².

The tests of Bar-Shalom, Li and Kirubarajan ("Estimation with Applications to Tracking and
Navigation", 2001, Sec. 5.4). For M independent runs of one filter on one scenario, with
the estimation error e and covariance P at a time k:

* NEES ε_k = eᵀ P⁻¹ e; for a consistent filter (errors zero-mean with covariance P)
  M·ANEES_k = Σ over runs of ε_k is χ² with M·nx degrees of freedom, so ANEES_k lies in
  [χ²(α/2; M nx), χ²(1 − α/2; M nx)] / M with probability 1 − α (the band).
* NIS of a measurement type with d rows: the same with M·d degrees of freedom.
* Per state: (e_i / σ_i)² averaged over runs is χ²(M)/M; its root, the rms normalised
  error, is 1 for a consistent filter; above the band the filter is overconfident on that
  state, below it conservative.

The time average of ANEES_k (the single number reported) is compared with the same band
of M·nx degrees of freedom: the samples of one run are correlated in time, so treating K
samples as K·M·nx independent degrees of freedom would make the band far too narrow. The
fraction of samples whose ANEES_k lies in the band is the second verdict: about 1 − α for
a consistent filter.

Everything here is plain arithmetic on arrays; which runs produced them is the caller's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

__all__ = ["ChiSquareBand", "Consistency", "chi2_band", "consistency"]

#: The 99 % bounds of the figures: ±2.576 σ per state.
Z99 = 2.5758293035489004


@dataclass(frozen=True)
class ChiSquareBand:
    """Two-sided interval of a mean of M χ² variables of ``dof`` degrees of freedom each.

    Attributes
    ----------
    lower, upper : float
        The interval of the mean, in units of the statistic (NEES, NIS).
    runs : int
        M.
    dof : int
        Degrees of freedom per run (nx for NEES, the rows for NIS, 1 per state).
    level : float
        Probability content (0.95 by default).
    """

    lower: float
    upper: float
    runs: int
    dof: int
    level: float

    def contains(self, value) -> np.ndarray:
        """Whether ``value`` lies in the interval (elementwise).

        Parameters
        ----------
        value : float or array_like
            Values of the statistic (NEES, NIS: nondimensional).

        Returns
        -------
        numpy.ndarray of bool
            ``lower <= value <= upper``, elementwise.
        """
        v = np.asarray(value, dtype=float)
        return (v >= self.lower) & (v <= self.upper)


def chi2_band(runs: int, dof: int, level: float = 0.95) -> ChiSquareBand:
    """The band of the mean of ``runs`` χ²(``dof``) variables.

    Parameters
    ----------
    runs : int
        Number of Monte Carlo runs M (>= 1).
    dof : int
        Degrees of freedom of one run's statistic (>= 1).
    level : float
        Probability content of the two-sided interval, in (0, 1).

    Returns
    -------
    ChiSquareBand
    """
    if runs < 1 or dof < 1 or not 0.0 < level < 1.0:
        raise ValueError(f"chi2_band: need runs >= 1, dof >= 1 and 0 < level < 1; got "
                         f"{runs}, {dof}, {level}")
    tail = (1.0 - level) / 2.0
    total = runs * dof
    return ChiSquareBand(float(chi2.ppf(tail, total)) / runs,
                         float(chi2.ppf(1.0 - tail, total)) / runs, runs, dof, level)


@dataclass(frozen=True)
class Consistency:
    """The consistency statistics of M runs of one filter.

    Attributes
    ----------
    runs : int
        Runs that finished and entered the statistics (M).
    diverged : int
        Runs that left their bounds (excluded from the statistics).
    state_dim : int
        nx.
    time : numpy.ndarray, shape (K,)
        The samples' times (as given: seconds, or steps).
    anees_t : numpy.ndarray, shape (K,)
        ANEES at each sample (mean NEES over the runs).
    nees_band : ChiSquareBand
        Its band (M·nx degrees of freedom).
    anees : float
        Time average of ``anees_t`` over the samples after the skipped start.
    inside : float
        Fraction of those samples whose ANEES lies in the band.
    nis : dict
        Per measurement type: ``{"time": (K_m,), "anis_t": (K_m,), "band": ChiSquareBand,
        "anis": float, "inside": float, "dof": int}``.
    normalised_rms : numpy.ndarray, shape (nx,)
        rms over runs and samples (after the start) of e_i / σ_i.
    normalised_band : ChiSquareBand
        Band of one sample's mean (e_i/σ_i)² over M runs (1 degree of freedom each); its
        square roots bound ``normalised_rms`` when a state is consistent.
    within_99 : float
        Fraction of all e_i (every state, run and sample after the start) with
        ``|e_i| <= 2.576 σ_i``.
    skip : int
        Samples left out at the start (the filter's transient).
    """

    runs: int
    diverged: int
    state_dim: int
    time: np.ndarray
    anees_t: np.ndarray
    nees_band: ChiSquareBand
    anees: float
    inside: float
    nis: dict
    normalised_rms: np.ndarray
    normalised_band: ChiSquareBand
    within_99: float
    skip: int

    @property
    def verdict(self) -> str:
        """``"consistent"``, ``"overconfident"`` or ``"conservative"``: where the
        time-averaged ANEES falls against its band."""
        if self.anees > self.nees_band.upper:
            return "overconfident"
        if self.anees < self.nees_band.lower:
            return "conservative"
        return "consistent"

    def overconfident_states(self) -> np.ndarray:
        """Indices of the states whose rms normalised error exceeds the band's root.

        Returns
        -------
        numpy.ndarray of int
            State indices whose errors are larger than the filter's own σ says.
        """
        return np.flatnonzero(self.normalised_rms > np.sqrt(self.normalised_band.upper))


def consistency(nees, errors, variances, time, nis=None, nis_time=None, nis_dims=None,
                diverged: int = 0, skip_fraction: float = 0.1,
                level: float = 0.95) -> Consistency:
    """Consistency statistics of M runs sampled at the same K times.

    Parameters
    ----------
    nees : array_like, shape (M, K)
        eᵀ P⁻¹ e of each run at each sample.
    errors : array_like, shape (M, K, nx)
        Estimation errors e (estimate minus truth).
    variances : array_like, shape (M, K, nx)
        The filter's variances P_ii at the same samples.
    time : array_like, shape (K,)
        The samples' times.
    nis : dict of str to array_like (M, K_m), optional
        NIS of each measurement type at its K_m fusion times.
    nis_time : dict of str to array_like (K_m,), optional
        Those times.
    nis_dims : dict of str to int, optional
        Rows of each measurement type (its degrees of freedom).
    diverged : int
        Runs left out because they diverged (reported only).
    skip_fraction : float
        Fraction of the samples at the start left out of the time averages, in [0, 1).
    level : float
        Probability content of the bands.

    Returns
    -------
    Consistency
    """
    nees = np.asarray(nees, dtype=float)
    errors = np.asarray(errors, dtype=float)
    variances = np.asarray(variances, dtype=float)
    time = np.asarray(time, dtype=float)
    if nees.ndim != 2 or errors.ndim != 3 or errors.shape != variances.shape \
            or errors.shape[:2] != nees.shape or time.shape != nees.shape[1:]:
        raise ValueError(f"consistency: nees (M, K) = {nees.shape}, errors and variances "
                         f"(M, K, nx) = {errors.shape}, {variances.shape} and time (K,) = "
                         f"{time.shape} do not fit")
    runs, samples, nx = errors.shape
    if runs < 2:
        raise ValueError(f"consistency: needs at least 2 runs, got {runs}")
    if not 0.0 <= skip_fraction < 1.0:
        raise ValueError(f"consistency: skip_fraction = {skip_fraction} is not in [0, 1)")
    skip = int(np.floor(skip_fraction * samples))
    band = chi2_band(runs, nx, level)
    anees_t = nees.mean(axis=0)
    after = anees_t[skip:]
    normalised = errors / np.sqrt(variances)
    nis_out = {}
    for name, values in (nis or {}).items():
        v = np.asarray(values, dtype=float)
        t = np.asarray(nis_time[name], dtype=float)
        k0 = int(np.searchsorted(t, time[skip])) if samples else 0
        dof = int(nis_dims[name])
        b = chi2_band(runs, dof, level)
        anis_t = v.mean(axis=0)
        nis_out[name] = {"time": t, "anis_t": anis_t, "band": b, "dof": dof,
                         "anis": float(anis_t[k0:].mean()) if anis_t[k0:].size else np.nan,
                         "inside": float(b.contains(anis_t[k0:]).mean())
                         if anis_t[k0:].size else np.nan}
    kept = normalised[:, skip:]
    return Consistency(
        runs=runs, diverged=int(diverged), state_dim=nx, time=time, anees_t=anees_t,
        nees_band=band, anees=float(after.mean()), inside=float(band.contains(after).mean()),
        nis=nis_out, normalised_rms=np.sqrt(np.mean(kept ** 2, axis=(0, 1))),
        normalised_band=chi2_band(runs, 1, level),
        within_99=float(np.mean(np.abs(kept) <= Z99)), skip=skip)
