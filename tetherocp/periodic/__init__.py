"""Periodic libration orbits of the tethers: solve, load, continuation, families.

The tether-orbit layer, built on the model-agnostic core :mod:`tetherocp.collocation`
(LGL collocation, monodromy, Floquet multipliers), whose public names are re-exported
here. The orbits of a problem are in :mod:`tetherocp.periodic.orbit`, continuation in
:mod:`tetherocp.periodic.continuation` and the problem families in
:mod:`tetherocp.periodic.family`. The orbit names are also reachable from here, imported
on first use (the orbit module takes longer to import)::

    orbit = tetherocp.periodic.solve(problem, nodes=150)     # PeriodicOrbit
    orbit = tetherocp.periodic.load("solutions/flexible_n8_fig9.h5")

``load_orbit`` is the same function as ``load``, named for what it loads. The optimal
periodic current (:mod:`tetherocp.periodic.optimal`) is reachable the same way::

    optimum = tetherocp.periodic.optimize(problem)           # OptimalOrbit
"""

from tetherocp.collocation import (
    CollocationResult,
    LGLGrid,
    PeriodicCollocation,
    barycentric_interpolate,
    barycentric_weights,
    floquet_exponents,
    floquet_multipliers,
    interpolation_matrix,
    lgl,
    lgl_barycentric_weights,
    lgl_diff_matrix,
    lgl_nodes,
    lgl_weights,
    monodromy_by_integration,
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
    # The orbit module, imported on first use (see __getattr__).
    "PeriodicOrbit",
    "SolveError",
    "Stability",
    "load",
    "load_orbit",
    "solve",
    # The optimal-current module, imported on first use.
    "OptimalOrbit",
    "load_optimum",
    "optimize",
]

# Public name -> name in tetherocp.periodic.orbit.
_ORBIT_NAMES = {"PeriodicOrbit": "PeriodicOrbit", "SolveError": "SolveError",
                "Stability": "Stability", "load": "load", "load_orbit": "load", "solve": "solve"}


# Public name -> name in tetherocp.periodic.optimal.
_OPTIMAL_NAMES = {"OptimalOrbit": "OptimalOrbit", "load_optimum": "load_optimum",
                  "optimize": "optimize"}


def __getattr__(name: str):
    # Lazy: importing this package for the core names or the families does not import
    # the orbit module and all it needs.
    if name in _ORBIT_NAMES:
        from tetherocp.periodic import orbit

        return getattr(orbit, _ORBIT_NAMES[name])
    if name in _OPTIMAL_NAMES:
        from tetherocp.periodic import optimal

        return getattr(optimal, _OPTIMAL_NAMES[name])
    raise AttributeError(f"module 'tetherocp.periodic' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_ORBIT_NAMES) | set(_OPTIMAL_NAMES))
