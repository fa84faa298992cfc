"""Process noise chosen by optimisation: consistency first, then the smallest error.

After Chen, Ahmed et al., "Weak in the NEES?: Auto-tuning Kalman Filters with Bayesian
Optimization" (FUSION 2018): a filter's Q is tuned by what a Monte Carlo says of the
filter, not by hand. Each candidate log Q is scored by M runs on common random numbers
(the same truths and noise for every candidate, so candidates differ by their filter
alone), and the score asks for a time-averaged NEES inside its χ² band at the smallest
mean estimation error:

    J = log10(error / error_0) + ρ · d + ρ_div · (diverged runs / M)

with d the distance, in decades, of the ANEES outside its band (0 inside), ρ = 5 (an ANEES
twice the band's edge costs 1.5 decades of error) and ρ_div = 10. The minimiser is SciPy's
Nelder–Mead over log10 Q within bounds: derivative-free, and since common random numbers
make J a deterministic function of Q, it needs no model of the noise in J (a Gaussian
process, as in the paper, would spend its budget learning that noise). Everything here is
arithmetic on what the caller's ``evaluate`` returns; which filter and runs produce it is
the caller's.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Candidate", "TuneResult", "score", "tune"]

#: Weight of the ANEES's distance outside its band, per decade.
BAND_WEIGHT = 5.0
#: Weight of the fraction of runs that diverged.
DIVERGED_WEIGHT = 10.0


@dataclass(frozen=True)
class Candidate:
    """One evaluated candidate.

    Attributes
    ----------
    log_q : tuple of float
        log10 of the tuned values.
    anees, lower, upper : float
        Time-averaged NEES and its 95 % band (same units).
    error : float
        The mean estimation error the tuner minimises (the caller's unit, e.g. m).
    diverged : float
        Fraction of the runs that diverged.
    score : float
        J (see the module notes).
    """

    log_q: tuple
    anees: float
    lower: float
    upper: float
    error: float
    diverged: float
    score: float

    @property
    def consistent(self) -> bool:
        """Whether the ANEES lies in its band and no run diverged."""
        return self.lower <= self.anees <= self.upper and self.diverged == 0.0


@dataclass
class TuneResult:
    """What :func:`tune` found.

    Attributes
    ----------
    best : Candidate
        The best consistent candidate if any was consistent, else the lowest score.
    start : Candidate
        The starting point's evaluation.
    history : list of Candidate
        Every evaluation, in order.
    """

    best: Candidate
    start: Candidate
    history: list = field(default_factory=list)


def score(anees: float, lower: float, upper: float, error: float, diverged: float,
          error_0: float) -> float:
    """J of a candidate (see the module notes).

    Parameters
    ----------
    anees, lower, upper : float
        Time-averaged NEES and its band.
    error, error_0 : float
        The candidate's mean error and the starting point's.
    diverged : float
        Fraction of runs that diverged.

    Returns
    -------
    float
        ``inf`` when no run finished (``anees`` or ``error`` not finite).
    """
    if not (math.isfinite(anees) and math.isfinite(error)) or anees <= 0 or error <= 0:
        return math.inf
    outside = max(0.0, math.log10(anees / upper), math.log10(lower / anees))
    return math.log10(error / error_0) + BAND_WEIGHT * outside + DIVERGED_WEIGHT * diverged


def tune(evaluate: Callable[[np.ndarray], tuple], log_q0: Sequence[float],
         bounds: Sequence[tuple[float, float]], budget: int = 30, step: float = 1.0,
         on_candidate: Callable[[Candidate], None] | None = None) -> TuneResult:
    """Minimise J over log10 Q by Nelder–Mead within ``bounds``.

    Parameters
    ----------
    evaluate : callable
        ``evaluate(log_q) -> (anees, lower, upper, error, diverged_fraction)`` for the
        candidate ``10 ** log_q``; the same random numbers for every call.
    log_q0 : sequence of float
        The starting point (for instance the paper's Q).
    bounds : sequence of (float, float)
        Lower and upper bound of each log10 value.
    budget : int
        Most evaluations (the start included), at least ``len(log_q0) + 2``.
    step : float
        Initial simplex edge, decades.
    on_candidate : callable, optional
        Called with every :class:`Candidate` as it is evaluated (progress).

    Returns
    -------
    TuneResult
    """
    from scipy.optimize import minimize

    x0 = np.asarray(log_q0, dtype=float)
    lo = np.array([b[0] for b in bounds], dtype=float)
    hi = np.array([b[1] for b in bounds], dtype=float)
    if x0.shape != lo.shape or np.any(lo >= hi) or np.any((x0 < lo) | (x0 > hi)):
        raise ValueError(f"tune: the start {x0.tolist()} must lie inside the bounds "
                         f"{list(map(tuple, bounds))}")
    if budget < x0.size + 2:
        raise ValueError(f"tune: a budget of {budget} evaluations cannot span a simplex in "
                         f"{x0.size} dimensions (at least {x0.size + 2})")
    history: list[Candidate] = []
    cache: dict[tuple, Candidate] = {}

    def candidate(x: np.ndarray) -> Candidate:
        x = np.clip(x, lo, hi)
        key = tuple(np.round(x, 12))
        if key in cache:
            return cache[key]
        anees, lower, upper, error, diverged = (float(v) for v in evaluate(x))
        # The error scale: the first candidate whose runs finished (the start, normally).
        finite = [c.error for c in history if math.isfinite(c.error)]
        error_0 = finite[0] if finite else error
        c = Candidate(tuple(float(v) for v in x), anees, lower, upper, error, diverged,
                      score(anees, lower, upper, error, diverged, error_0))
        cache[key] = c
        history.append(c)
        if on_candidate is not None:
            on_candidate(c)
        return c

    start = candidate(x0)
    # The first simplex: one step along each axis, towards the inside of the bounds.
    simplex = [x0]
    for i in range(x0.size):
        e = x0.copy()
        e[i] = x0[i] + step if x0[i] + step <= hi[i] else x0[i] - step
        simplex.append(e)

    class _Done(Exception):
        pass

    def objective(x):
        if len(history) >= budget:
            raise _Done
        return candidate(x).score

    try:
        minimize(objective, x0, method="Nelder-Mead",
                 options={"initial_simplex": np.array(simplex), "maxfev": budget,
                          "xatol": 0.05, "fatol": 0.005})
    except _Done:
        pass
    consistent = [c for c in history if c.consistent]
    best = min(consistent or history, key=lambda c: c.score)
    return TuneResult(best=best, start=start, history=history)
