"""Periodic solves from rest: the coarse start, its prolongation and the forcing homotopy.

A forced system ``x' = f(x, nu, p)`` is solved for its periodic orbit without a guess by
starting from rest, ``x = 0`` at every node. Three starts are tried in turn, each only when
the one before failed (:func:`solve_from_rest`):

1. **Coarse start** (nested iteration): the orbit is solved first on
   :data:`COARSE_NODES` nodes, to :data:`COARSE_TOL`, and its interpolant at the requested
   nodes (:func:`prolongation`) starts the solve there. The coarse Newton steps are cheap
   and the fine iteration starts inside its quadratic range.
2. **Direct**: Newton from rest on the requested nodes.
3. **Forcing homotopy** (:func:`forcing_homotopy`): the entries of ``p`` that carry the
   forcing are scaled by ``s`` from 0 to 1, each step started from the orbit of the step
   before. It needs rest to be the exact orbit at ``s = 0``: with the forcing off,
   ``f(0, nu, p) = 0``.

Which entries of ``p`` are the forcing is the caller's knowledge (the family of right-hand
sides it built), passed in as their indices; nothing here knows what the parameters mean.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence

import numpy as np

from tetherocp.collocation.lgl import interpolation_matrix
from tetherocp.collocation.transcription import CollocationResult, PeriodicCollocation

__all__ = ["COARSE_NODES", "COARSE_TOL", "forcing_homotopy", "prolongation", "solve_from_rest"]

#: Degree of the coarse grid a solve from rest starts on (nested iteration): its orbit,
#: interpolated to the requested nodes, is within the fine Newton iteration's quadratic
#: range (1-2 steps instead of 4-6). Measured at N = 150 on the package's tether orbits:
#: 30 and 40 left 2-3 fine steps, 60 one or two, for the dumbbell and the n = 4 and n = 8
#: flexible orbits. With chord steps (dumbbell): 30 and 40 leave one factorisation and
#: 2 / 1 chord steps, 60 one Newton step; the whole solve takes the same time within 0.2 ms.
COARSE_NODES = 60
#: Max-norm residual the coarse start stops at: the fine grid finishes the solve, and the
#: coarse orbit's interpolation error (a fine-grid residual of about 1e-5 for the
#: dumbbell at N = 150) dominates the coarse iteration's error below this level, so the
#: fine iteration takes as many steps as from a fully converged coarse orbit.
COARSE_TOL = 1e-6

#: Interpolation matrices from a coarse grid's nodes to a fine one's, by the (degree,
#: segments) of each: computing one costs about as much as a coarse Newton step.
_PROLONGATIONS: dict[tuple[int, int], np.ndarray] = {}


def prolongation(coarse: PeriodicCollocation, fine: PeriodicCollocation) -> np.ndarray:
    """The matrix that interpolates node values of ``coarse`` at the nodes of ``fine``.

    It is the matrix of :meth:`CollocationResult.interpolate`: the same barycentric
    interpolant (piecewise for a segmented ``coarse``), the same numbers. The fine nodes
    are wrapped into one period first, so the last fine node takes the value of the first
    coarse one, as a periodic orbit does.
    Cached by the two grids' degrees and segments.

    Parameters
    ----------
    coarse : PeriodicCollocation
        The grid the values are given on (degree M, period T).
    fine : PeriodicCollocation
        The grid they are wanted on (degree N, the same period).

    Returns
    -------
    numpy.ndarray, shape (N + 1, M + 1)
        ``prolongation(coarse, fine) @ x_coarse`` are the values at ``fine.nu``,
        dimensionless weights.
    """
    key = (coarse.n, coarse.segments, fine.n, fine.segments)
    if key not in _PROLONGATIONS:
        if coarse.grid is None:  # segmented: its piecewise polynomial
            _PROLONGATIONS[key] = coarse.layout.interpolation_matrix(fine.nu).toarray()
        else:
            tau_eval = 2.0 * np.mod(fine.nu, coarse.period) / coarse.period - 1.0
            _PROLONGATIONS[key] = interpolation_matrix(coarse.grid.tau, tau_eval)
    return _PROLONGATIONS[key]


def forcing_homotopy(colloc: PeriodicCollocation, p, forcing: Sequence[int],
                     steps: int) -> Iterator[tuple[float, CollocationResult]]:
    """Solve with the forcing entries of ``p`` scaled by s = 1/steps, 2/steps … 1.

    Each step starts from the orbit of the step before, the first from rest (``x = 0``),
    which must be the exact orbit at s = 0. The steps stop after the first that fails.

    Parameters
    ----------
    colloc : PeriodicCollocation
        The transcription to solve on.
    p : array_like, shape (n_param,)
        The parameters at s = 1, in the units of ``colloc``'s right-hand side.
    forcing : sequence of int
        Indices of the entries of ``p`` that carry the forcing; the others keep their
        values at every step.
    steps : int
        Number of steps; 0 gives none.

    Yields
    ------
    s : float
        The scale of the step, in (0, 1].
    result : CollocationResult
        Its solve; the last one yielded is at s = 1 unless a step failed.
    """
    p = np.asarray(p, dtype=float)
    x = np.zeros((colloc.n + 1, colloc.nx))
    for s in np.linspace(0.0, 1.0, steps + 1)[1:]:
        ps = p.copy()
        ps[list(forcing)] *= s
        result = colloc.solve(x, ps)
        yield float(s), result
        if not result.success:
            return
        x = result.x


def solve_from_rest(collocation: Callable[[int], PeriodicCollocation], nodes: int, p,
                    forcing: Sequence[int],
                    homotopy_steps: int = 8) -> tuple[CollocationResult, int]:
    """The periodic orbit on ``nodes`` nodes without a guess: coarse start, direct, homotopy.

    The coarse start is tried when ``nodes`` exceeds :data:`COARSE_NODES`; Newton from rest
    on ``nodes`` when it was not tried or failed; the forcing homotopy when that failed too
    (see the module docstring).

    Parameters
    ----------
    collocation : callable
        ``collocation(n)`` gives the transcription of degree n of the system (the caller's,
        typically cached: it is asked for ``nodes`` and for :data:`COARSE_NODES`).
    nodes : int
        N, the degree of the orbit wanted.
    p : array_like, shape (n_param,)
        The parameters, in the units of the system's right-hand side.
    forcing : sequence of int
        Indices of the entries of ``p`` that carry the forcing (:func:`forcing_homotopy`).
    homotopy_steps : int
        Steps of the forcing homotopy.

    Returns
    -------
    result : CollocationResult
        The last solve on ``nodes`` nodes: the orbit when ``result.success``, else the
        failure of the last start tried.
    iterations : int
        Solver iterations of every start tried, the coarse grid's included.
    """
    fine = collocation(nodes)
    result, iterations = None, 0
    if nodes > COARSE_NODES:
        coarse = collocation(COARSE_NODES)
        first = coarse.solve(np.zeros((COARSE_NODES + 1, coarse.nx)), p, tol=COARSE_TOL)
        iterations += first.iterations
        if first.success:
            result = fine.solve(prolongation(coarse, fine) @ first.x, p)
            iterations += result.iterations
    if result is None or not result.success:
        result = fine.solve(np.zeros((nodes + 1, fine.nx)), p)
        iterations += result.iterations
    if not result.success:
        # The homotopy's last solve is the outcome: that at s = 1, or the step that failed.
        for _, result in forcing_homotopy(fine, p, forcing, homotopy_steps):
            iterations += result.iterations
    return result, iterations
