"""The options of CasADi's CVODES integrator, shared by every propagation in the package.

The tether models are not stiff at the tolerances used (1e-10 … 1e-12): Adams with
functional iteration needs no Newton solve, which for the variational system of a 32-state
chain (1056 states) would dominate the cost. Knows Functions, nothing about tethers.
"""

from __future__ import annotations

__all__ = ["cvodes_options"]


def cvodes_options(rtol: float, atol: float, max_num_steps: int) -> dict:
    """Options for ``casadi.integrator(..., "cvodes", ...)``.

    Parameters
    ----------
    rtol, atol : float
        Relative and absolute local error tolerances.
    max_num_steps : int
        Internal steps allowed per output interval (a bound on a runaway state's cost).

    Returns
    -------
    dict
        CVODES options: the tolerances, the step bound and the non-stiff Adams method with
        functional iteration.
    """
    return {
        "abstol": atol,
        "reltol": rtol,
        "max_num_steps": int(max_num_steps),
        "linear_multistep_method": "adams",
        "nonlinear_solver_iteration": "functional",
    }
