"""Periodic orbits of forced systems: LGL collocation, monodromy, Floquet multipliers.

Model-agnostic core: everything here works for any CasADi right-hand side
``(x[nx], nu[1], p[n_param]) -> xdot[nx]`` with a fixed forcing period in ``nu``; it knows
nothing about tethers. A solve without a guess starts from rest
(:mod:`tetherocp.collocation.start`: a coarse grid first, then a homotopy in the forcing
entries of ``p`` that the caller names). The tether orbits of a problem, built on it, are
the layer above, :mod:`tetherocp.periodic`.
"""

from tetherocp.collocation.floquet import (
    floquet_exponents,
    floquet_multipliers,
    monodromy_by_integration,
)
from tetherocp.collocation.lgl import (
    LGLGrid,
    barycentric_interpolate,
    barycentric_weights,
    interpolation_matrix,
    lgl,
    lgl_barycentric_weights,
    lgl_diff_matrix,
    lgl_nodes,
    lgl_weights,
)
from tetherocp.collocation.start import forcing_homotopy, prolongation, solve_from_rest
from tetherocp.collocation.transcription import CollocationResult, PeriodicCollocation

__all__ = [
    "CollocationResult",
    "LGLGrid",
    "PeriodicCollocation",
    "barycentric_interpolate",
    "barycentric_weights",
    "floquet_exponents",
    "floquet_multipliers",
    "forcing_homotopy",
    "interpolation_matrix",
    "lgl",
    "lgl_barycentric_weights",
    "lgl_diff_matrix",
    "lgl_nodes",
    "lgl_weights",
    "monodromy_by_integration",
    "prolongation",
    "solve_from_rest",
]
