"""Optimal periodic current: the LGL transcription as an optimal-control problem.

``optimize(problem)`` finds the current law I(ν) and the 2π-periodic libration orbit
together, on the same LGL nodes, models and differentiation matrix as
:func:`tetherocp.periodic.solve`, as one NLP solved by IPOPT with exact CasADi derivatives.
The problem file's ``[optimize]`` table (:class:`tetherocp.problem.OptimizeSettings`) states
the objective and the constraints.

The package reads in the order of the work:

:mod:`~tetherocp.periodic.optimal.force`
    the electrodynamic force on the system (its orbit average is the drag or thrust
    objective) and the current's unit;
:mod:`~tetherocp.periodic.optimal.nlp`
    the NLP: objectives, constraints, the current's parametrisation, the global or
    segmented transcription, the assembled Jacobian and Hessian, and its cache;
:mod:`~tetherocp.periodic.optimal.solve`
    :func:`optimize` (start, IPOPT, the failure message, the optimal orbit) and the
    continuation in a tip-line bound, :func:`bound_continuation`;
:mod:`~tetherocp.periodic.optimal.files`
    :class:`Optimum` and :class:`OptimalOrbit`, and the optimum's file
    (:func:`save_optimum`, :func:`load_optimum`).

The public names of those modules are importable from here.
"""

from tetherocp.periodic.optimal.files import OptimalOrbit, Optimum, load_optimum, save_optimum
from tetherocp.periodic.optimal.force import along_track_force, amperes_per_unit, mean_force
from tetherocp.periodic.optimal.solve import (
    OptimizeError,
    bound_continuation,
    global_residual,
    optimize,
    with_bounds,
)

__all__ = ["OptimalOrbit", "OptimizeError", "Optimum", "along_track_force", "amperes_per_unit",
           "bound_continuation", "global_residual", "load_optimum", "mean_force", "optimize",
           "save_optimum", "with_bounds"]
