"""Periodic orbits of forced systems: LGL collocation, monodromy, Floquet multipliers.

Model-agnostic core: everything imported here works for any CasADi right-hand side
``(x[nx], nu[1], p[n_param]) -> xdot[nx]`` with a fixed forcing period in ``nu``.

The tether orbits of a problem are in :mod:`tetherocp.periodic.orbit`; its public names
are also reachable from here, imported on first use (the tether layer sits above this
core and takes longer to import)::

    orbit = tetherocp.periodic.solve(problem, nodes=150)     # PeriodicOrbit
    orbit = tetherocp.periodic.load("solutions/flexible_n8_fig9.h5")

``load_orbit`` is the same function as ``load``, named for what it loads.
"""

from .collocation import CollocationResult, PeriodicCollocation
from .floquet import floquet_exponents, floquet_multipliers, monodromy_by_integration
from .lgl import (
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

__all__ = [
    "CollocationResult",
    "LGLGrid",
    "PeriodicCollocation",
    "barycentric_interpolate",
    "barycentric_weights",
    "floquet_exponents",
    "floquet_multipliers",
    "interpolation_matrix",
    "lgl",
    "lgl_barycentric_weights",
    "lgl_diff_matrix",
    "lgl_nodes",
    "lgl_weights",
    "monodromy_by_integration",
    # The tether-orbit layer, imported on first use (see __getattr__).
    "PeriodicOrbit",
    "SolveError",
    "Stability",
    "load",
    "load_orbit",
    "solve",
]

# Public name -> name in tetherocp.periodic.orbit.
_ORBIT_NAMES = {"PeriodicOrbit": "PeriodicOrbit", "SolveError": "SolveError",
                "Stability": "Stability", "load": "load", "load_orbit": "load", "solve": "solve"}


def __getattr__(name: str):
    # Lazy, so importing the model-agnostic core never pulls in the tether layer above it.
    if name in _ORBIT_NAMES:
        from tetherocp.periodic import orbit

        return getattr(orbit, _ORBIT_NAMES[name])
    raise AttributeError(f"module 'tetherocp.periodic' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_ORBIT_NAMES))
