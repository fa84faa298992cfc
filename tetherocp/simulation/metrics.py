"""Figures of merit of a run, in the paper's terms.

* Position errors are compared in Cartesian coordinates (paper Eqs. 40–41), so estimates
  that differ from the truth by multiples of 2π in an angle count as equal, and truth and
  filter models of different n are comparable: the tip and the tether midpoint (arc length
  L/2) of each model, in m.
* "Mean absolute position error" has two readings, both reported over the final
  ``metric_orbits`` orbits: ``*_error_mean_m``, the mean of the Euclidean norm of the
  position error, and ``*_error_abs_mean_m``, the mean absolute value of the in-plane (y,
  along-track) and out-of-plane (z) error components, the two coordinates the paper's
  Figs. 18-24 plot ("only the in-plane and out-of-plane Cartesian coordinates are shown").
  The paper's words support the second: "absolute" is the word it uses for the scalar
  angle errors, and the position errors it shows are components. For Gaussian errors of
  equal spread the norm reads about twice the component value (1.60 σ against 0.80 σ).
* Filter consistency: mean NEES (eᵀ P⁻¹ e, expected nx for a consistent filter) and the
  fraction of state errors within the 99 % bounds, over the same final orbits.
* Angle errors are those of the tip line's canonical angles, wrapped into (−π, π]; the
  state errors checked against the filter's 99 % bounds are taken on the angle branch
  nearest the truth (e(θ + π, π − φ) = e(θ, φ)).
* The current converges at the first time after which the one-orbit running mean of
  |u − u_ref| / |u_ref| stays below 5 %.
* A closed loop's aim is to bring the tether back to its reference orbit after a
  disturbance. Like a step response's settling time: the tip settles at the first time
  after which its distance from the reference's tip stays within 5 % of the largest
  distance it had in the run (``tip_settled_orbits``, NaN if it never does;
  ``tip_settle_tolerance_m`` the band); the distance at the last sample and its largest
  value over the last orbit say where it ended.
* Only what applies is computed: a run without a filter has no estimation metrics (errors,
  bounds, NEES, updates, fallbacks), a run without a reference no deviations from it, and
  an open-loop run no settling times. :func:`summary_lines` says the result in words.
* Comparing control laws (:func:`control_metrics`): the run settles within 5 % of the
  reference at the first whole orbit from which, in every later orbit, the tip line's
  in-plane and out-of-plane angles stay within 5 % of the reference orbit's amplitude of
  each (its largest |θ| and |φ|) of the reference's; the deviations are the truth's tip
  and midpoint distances from the reference's; the current's range and the fraction of
  steps it sits on a limit of the tether (within 1e-9 of the limit's scale).
"""

from __future__ import annotations

import numpy as np

from tetherocp.h5attrs import COUNT, DIMENSIONLESS, unit_of_name
from tetherocp.simulation.angles import align_aliases, wrap
from tetherocp.simulation.loop import RunResult

__all__ = ["align_aliases", "compute_metrics", "control_metrics", "current_convergence_orbits",
           "deviation_per_orbit", "mapped", "metric_unit", "positions", "settled_orbits",
           "settling_orbits", "summary_lines", "wrap"]

#: Threshold of the relative current deviation that counts as converged.
CURRENT_TOLERANCE = 0.05
#: The tip counts as back on its reference within this fraction of its largest distance from
#: it in the run (the disturbance it recovers from).
TIP_TOLERANCE = 0.05
#: 99 % two-sided bound of a Gaussian, in standard deviations.
BOUND_99 = 2.5758293035489


#: Units of the metrics whose names do not end with their unit.
_METRIC_UNITS = {
    "within_99_bounds": "1 (fraction of the state errors)",
    "nees_mean": DIMENSIONLESS, "nx": COUNT, "updates": COUNT, "fallbacks": COUNT,
    "metric_orbits": "orbits", "orbits": "orbits",
    "max_multiplier": DIMENSIONLESS, "iterations": COUNT,
    "max_residual": "rad per unit true anomaly (collocation residual)",
}


def metric_unit(name: str) -> str:
    """The unit of a metric of :func:`compute_metrics` (or of a stability chart's point).

    Parameters
    ----------
    name : str
        The metric's name.

    Returns
    -------
    str
        ``tip_x_error_std`` … ``tip_dz_error_std`` are nondimensional (errors of the tip
        coordinates over the tether length, and of their rates per unit true anomaly);
        the other names end with their unit or are listed in ``_METRIC_UNITS``.
    """
    if name.startswith("tip_") and name.endswith("_error_std"):
        return "1 (nondimensional: by the tether length L; rates per unit true anomaly)"
    return _METRIC_UNITS.get(name) or unit_of_name(name)


def mapped(fn, states: np.ndarray, out: int = 0) -> np.ndarray:
    """Evaluate a model Function of x over many states; rows are samples.

    Parameters
    ----------
    fn : casadi.Function
        A Function of the state (``x -> ...``).
    states : numpy.ndarray, shape (K, nx)
        The states, one per row.
    out : int
        Which output, when ``fn`` has several.

    Returns
    -------
    numpy.ndarray
        One row per state, in the output's unit.
    """
    res = fn.map(states.shape[0])(states.T)
    if isinstance(res, tuple | list):
        res = res[out]
    return np.asarray(res).T


def positions(result: RunResult) -> dict[str, np.ndarray]:
    """Tip and midpoint of truth and estimate, m, each of shape (K, 3).

    Parameters
    ----------
    result : RunResult
        A run.

    Returns
    -------
    dict of str to numpy.ndarray
        ``tip_true``, ``tip_est``, ``mid_true``, ``mid_est``: (K, 3), m, orbital frame.
    """
    tm, fm = result.experiment.truth_model, result.experiment.filter_model
    return {
        "tip_true": mapped(tm.tip, result.x_true),
        "tip_est": mapped(fm.tip, result.x_est),
        "mid_true": mapped(tm.midpoint, result.x_true),
        "mid_est": mapped(fm.midpoint, result.x_est),
    }


def cartesian_tip_errors(result: RunResult) -> np.ndarray:
    """Errors of the nondimensional tip coordinates (x, y, z, x', y', z'), Eqs. (40)–(41)."""
    tm, fm = result.experiment.truth_model, result.experiment.filter_model
    length = result.experiment.scenario.problem.params.length_m
    true = np.hstack([mapped(tm.tip, result.x_true, 0), mapped(tm.tip, result.x_true, 1)])
    est = np.hstack([mapped(fm.tip, result.x_est, 0), mapped(fm.tip, result.x_est, 1)])
    return (est - true) / length


def current_convergence_orbits(nu: np.ndarray, u: np.ndarray, u_ref: np.ndarray,
                               tolerance: float = CURRENT_TOLERANCE) -> float:
    """Orbits until the one-orbit running mean of |u/u_ref − 1| stays below ``tolerance``.

    Returns NaN if it never does.

    Parameters
    ----------
    nu : numpy.ndarray, shape (K,)
        True anomaly of the samples, rad.
    u, u_ref : numpy.ndarray, shape (K,)
        Applied and reference current at the samples (ε̄ or A: only their ratio counts).
    tolerance : float
        Fraction of the reference current.

    Returns
    -------
    float
        Orbits (nondimensional); 0.0 when it is within ``tolerance`` from the start, NaN
        if it never settles.
    """
    orbits = nu / (2 * np.pi)
    dev = np.abs(u - u_ref) / np.maximum(np.abs(u_ref), 1e-12)
    per_orbit = max(1, int(np.searchsorted(orbits, 1.0)))
    if dev.size < per_orbit:
        return float("nan")
    kernel = np.ones(per_orbit) / per_orbit
    running = np.convolve(dev, kernel, mode="valid")  # window starting at each sample
    above = np.nonzero(running >= tolerance)[0]
    if above.size == 0:
        return 0.0
    first_ok = above[-1] + 1
    if first_ok >= running.size:
        return float("nan")
    return float(orbits[first_ok])


def settled_orbits(nu: np.ndarray, distance: np.ndarray, tolerance: float) -> float:
    """Orbits until ``distance`` stays within ``tolerance`` to the end of the run.

    Parameters
    ----------
    nu : numpy.ndarray
        True anomaly of the samples, rad.
    distance : numpy.ndarray
        A distance at the samples (e.g. of the tip from its reference), m.
    tolerance : float
        The distance that counts as arrived, m.

    Returns
    -------
    float
        The time of the first sample from which on every sample is within ``tolerance``,
        orbits; 0 when all are; NaN when the last one is not.
    """
    outside = np.flatnonzero(~(np.asarray(distance) <= tolerance))
    if outside.size == 0:
        return 0.0
    if outside[-1] + 1 >= len(nu):
        return float("nan")
    return float(nu[outside[-1] + 1] / (2 * np.pi))


def compute_metrics(result: RunResult) -> dict[str, float]:
    """The scalar metrics that apply to a run (see the module notes).

    Parameters
    ----------
    result : RunResult
        A finished (or diverged) run.

    Returns
    -------
    dict of str to float
        Units in the key names (``_m``, ``_deg``, ``_orbits``, ``_s``); ``*_error_std`` of
        the tip are nondimensional (by the tether length), ``within_99_bounds`` is a
        fraction, counts are floats.
    """
    exp = result.experiment
    run_cfg = exp.scenario.run
    filtering = exp.scenario.filter.enabled
    orbits = result.nu / (2 * np.pi)
    counts = {"fallbacks": float(result.fallback_count),
              "updates": float(result.update_count)} if filtering else {}
    if orbits.size == 0:  # diverged before the first sample
        return {"orbits": 0.0, "metric_orbits": 0.0, "wall_seconds": float(result.wall_seconds),
                **counts}
    final = orbits >= orbits[-1] - run_cfg.metric_orbits - 1e-9
    pos = positions(result)
    out = {
        "metric_orbits": float(min(run_cfg.metric_orbits, orbits[-1])),
        **counts,
        "wall_seconds": float(result.wall_seconds),
        "orbits": float(orbits[-1]),
    }
    if filtering:
        tip_diff, mid_diff = pos["tip_est"] - pos["tip_true"], pos["mid_est"] - pos["mid_true"]
        tip_err = np.linalg.norm(tip_diff, axis=1)
        mid_err = np.linalg.norm(mid_diff, axis=1)
        out.update({
            "tip_error_mean_m": float(np.mean(tip_err[final])),
            "midpoint_error_mean_m": float(np.mean(mid_err[final])),
            "tip_error_abs_mean_m": float(np.mean(np.abs(tip_diff[final, 1:]))),
            "midpoint_error_abs_mean_m": float(np.mean(np.abs(mid_diff[final, 1:]))),
            "tip_error_max_m": float(np.max(tip_err[final])),
        })
        cart = cartesian_tip_errors(result)
        for name, col in zip(("x", "y", "z", "dx", "dy", "dz"), cart.T, strict=True):
            out[f"tip_{name}_error_std"] = float(np.std(col[final]))
        n = exp.filter_model.n
        x_true = result.x_true_at_filter
        err = align_aliases(result.x_est, x_true, n) - x_true
        lib_t = mapped(exp.truth_model.libration, result.x_true)
        lib_e = mapped(exp.filter_model.libration, result.x_est)
        lib_err = wrap(lib_e[:, :2] - lib_t[:, :2])
        out["theta_error_mean_deg"] = float(np.degrees(np.mean(np.abs(lib_err[final, 0]))))
        out["phi_error_mean_deg"] = float(np.degrees(np.mean(np.abs(lib_err[final, 1]))))
        sigma = np.sqrt(result.p_diag)
        out["within_99_bounds"] = float(np.mean(np.abs(err[final]) <= BOUND_99 * sigma[final]))
        out["nees_mean"] = float(np.mean(result.nees[final]))
        out["nx"] = float(n * 4)
    if exp.reference is not None:
        ref = exp.reference
        ref_tip = mapped(ref.problem.model.tip, ref.interpolate(result.nu))
        ref_mid = mapped(ref.problem.model.midpoint, ref.interpolate(result.nu))
        tip_dev = np.linalg.norm(pos["tip_true"] - ref_tip, axis=1)
        last = orbits >= orbits[-1] - 1
        out["tip_deviation_final_m"] = float(np.max(tip_dev[last]))
        out["midpoint_deviation_final_m"] = float(np.max(np.linalg.norm(
            pos["mid_true"] - ref_mid, axis=1)[last]))
        out["tip_deviation_end_m"] = float(tip_dev[-1])
        if exp.mode != "open":
            tolerance = TIP_TOLERANCE * float(np.max(tip_dev))
            out["tip_settle_tolerance_m"] = float(tolerance)
            out["tip_settled_orbits"] = settled_orbits(result.nu, tip_dev, tolerance)
    if exp.mode != "open":
        out["current_convergence_orbits"] = current_convergence_orbits(
            result.nu, result.u, result.u_ref)
    return out


def _orbits_text(v: float) -> str:
    return f"{v:.2f} orbit{'' if abs(v - 1) < 5e-3 else 's'}"


def summary_lines(metrics: dict, mode: str, window: str = "") -> list[str]:
    """A run's result in words: what it aimed at and whether it got there.

    Parameters
    ----------
    metrics : dict
        From :func:`compute_metrics` (or a run file's ``/metrics``).
    mode : str
        ``control.mode``: ``"open"``, ``"exact"`` or ``"filtered"``.
    window : str, optional
        The words for the span the mean errors cover (e.g. "over the final 4 orbits").

    Returns
    -------
    list of str
        One line per finding, without indentation: the closed loop's verdict (tip and
        current back on the reference, and where the tip ended), then the estimation's
        errors and consistency. Only what the run computed is mentioned.
    """
    m = metrics
    lines = []
    ran = float(m.get("orbits", 0.0))
    if mode != "open":
        tip = m.get("tip_settled_orbits")
        tol = m.get("tip_settle_tolerance_m")
        cur = m.get("current_convergence_orbits")
        tip_ok = tip is not None and np.isfinite(tip)
        cur_ok = cur is not None and np.isfinite(cur)
        parts = []
        if tip is not None:
            band = f"within 5 % of its largest distance from the reference ({tol:.3g} m of " \
                   f"{tol / TIP_TOLERANCE:.4g} m)"
            parts.append(f"the tip came back {band} after {_orbits_text(tip)} and stayed "
                         "there" if tip_ok else f"the tip did not come back {band}")
        if cur is not None:
            if cur_ok:
                parts.append(f"the current settled within 5 % of the reference law after "
                             f"{_orbits_text(cur)}")
            elif ran < 1.0:
                parts.append("the current's settling is judged over a whole orbit: the run "
                             "is too short to tell")
            else:
                parts.append("the current never settled within 5 % of the reference law")
        judged = [ok for ok, v in ((tip_ok, tip), (cur_ok, cur if ran >= 1.0 else None))
                  if v is not None]
        verdict = ("aim met" if judged and all(judged) else
                   f"aim not met in {_orbits_text(ran)}")
        lines.append(f"{mode} feedback, back to the reference orbit: {verdict}: "
                     + "; ".join(parts))
    if mode != "open" and "tip_deviation_end_m" in m:
        lines.append(f"at the end the tip is {m['tip_deviation_end_m']:.1f} m from its place "
                     f"on the reference orbit (largest over the last orbit: "
                     f"{m['tip_deviation_final_m']:.1f} m)")
    if "tip_error_mean_m" in m:
        lines.append(f"estimation error, mean {window or 'over the final orbits'}: tip "
                     f"{m['tip_error_mean_m']:.3f} m, midpoint {m['midpoint_error_mean_m']:.3f} "
                     "m (the midpoint is not measured)")
    if "theta_error_mean_deg" in m:
        lines.append(f"mean angle error: in-plane {m['theta_error_mean_deg']:.3f} deg, "
                     f"out-of-plane {m['phi_error_mean_deg']:.3f} deg; "
                     f"{100 * m['within_99_bounds']:.1f} % of the state errors within the "
                     "filter's 99 % bounds (a consistent filter: about 99 %)")
    if "updates" in m:
        fb = int(m.get("fallbacks", 0))
        lines.append(f"{int(m['updates'])} measurements fused; {fb} factorisation "
                     f"fallback{'s' if fb != 1 else ''} (square-root covariance downdates "
                     "that would have lost positive definiteness, redone from the explicit "
                     "covariance: a sign of trouble when frequent)")
    return lines


def deviation_per_orbit(result: RunResult) -> dict[str, np.ndarray]:
    """Largest distance of the truth's tip and midpoint from the reference, per orbit, m.

    Parameters
    ----------
    result : RunResult
        A run with a reference orbit.

    Returns
    -------
    dict
        ``tip`` and ``midpoint``: arrays with one entry per completed orbit.
    """
    exp = result.experiment
    ref = exp.reference
    if ref is None:
        raise ValueError("the run has no reference orbit")
    xr = ref.interpolate(result.nu)
    pos = positions(result)
    dev_tip = np.linalg.norm(pos["tip_true"] - mapped(ref.problem.model.tip, xr), axis=1)
    dev_mid = np.linalg.norm(pos["mid_true"] - mapped(ref.problem.model.midpoint, xr), axis=1)
    orbit_index = np.floor(result.nu / (2 * np.pi) + 1e-9).astype(int)
    done = int(orbit_index[-1])
    return {
        "tip": np.array([dev_tip[orbit_index == k].max() for k in range(done)]),
        "midpoint": np.array([dev_mid[orbit_index == k].max() for k in range(done)]),
    }


#: Tolerance of :func:`settling_orbits`: a fraction of the reference's libration amplitude.
SETTLE_TOLERANCE = 0.05


def _orbit_index(nu: np.ndarray) -> np.ndarray:
    return np.floor(nu / (2 * np.pi) + 1e-9).astype(int)


def settling_orbits(result: RunResult, tolerance: float = SETTLE_TOLERANCE) -> float:
    """Whole orbits after which the tip line stays within ``tolerance`` of the reference.

    Per completed orbit, the largest of |θ − θ_ref| / max|θ_ref| and |φ − φ_ref| / max|φ_ref|
    of the truth's tip line (angles wrapped); the result is the first orbit k such that
    this stays below ``tolerance`` in orbits k, k + 1, … to the end, or NaN if the last
    orbit is above it.

    Parameters
    ----------
    result : RunResult
        A run with a reference orbit.
    tolerance : float
        Fraction of the reference's amplitude.

    Returns
    -------
    float
        Whole orbits (a count, as a float); NaN if the last orbit is above ``tolerance``.
    """
    exp = result.experiment
    ref = exp.reference
    if ref is None:
        raise ValueError("the run has no reference orbit")
    lib = mapped(exp.truth_model.libration, result.x_true)[:, :2]
    ref_model = ref.problem.model
    lib_ref = mapped(ref_model.libration, ref.interpolate(result.nu))[:, :2]
    amplitude = np.abs(mapped(ref_model.libration, ref.x)[:, :2]).max(axis=0)
    err = (np.abs(wrap(lib - lib_ref)) / np.maximum(amplitude, 1e-12)).max(axis=1)
    index = _orbit_index(result.nu)
    done = int(index[-1])
    per_orbit = np.array([err[index == k].max() for k in range(done)])
    if per_orbit.size == 0 or per_orbit[-1] >= tolerance:
        return float("nan")
    above = np.flatnonzero(per_orbit >= tolerance)
    return float(above[-1] + 1) if above.size else 0.0


def control_metrics(result: RunResult, last_orbits: float = 10.0) -> dict[str, float]:
    """The figures that compare control laws on one run (see the module notes).

    Parameters
    ----------
    result : RunResult
        A closed-loop run with a reference orbit.
    last_orbits : float
        The window of the final deviations, orbits (the whole run when shorter).

    Returns
    -------
    dict
        ``settle_orbits``, ``tip_deviation_max_m`` and ``midpoint_deviation_max_m`` over the
        last ``last_orbits``, ``tip_deviation_last_orbit_m``,
        ``midpoint_deviation_last_orbit_m`` (the final orbit), ``current_min``,
        ``current_max`` (in the control's unit), ``at_limit_fraction`` (of the steps
        recorded), ``current_rms_deviation`` (RMS of u − u_ref over the last orbits) and
        ``current_convergence_orbits``.
    """
    exp = result.experiment
    ref = exp.reference
    xr = ref.interpolate(result.nu)
    pos = positions(result)
    tip = np.linalg.norm(pos["tip_true"] - mapped(ref.problem.model.tip, xr), axis=1)
    mid = np.linalg.norm(pos["mid_true"] - mapped(ref.problem.model.midpoint, xr), axis=1)
    orbits = result.nu / (2 * np.pi)
    window = orbits >= orbits[-1] - last_orbits - 1e-9
    last = orbits >= orbits[-1] - 1.0 - 1e-9
    lo, hi = exp.scenario.problem.current.limits
    scale = 1e-9 * max(1.0, float(np.max(np.abs(result.u_ref))))
    on_limit = (result.u <= lo + scale) | (result.u >= hi - scale)
    return {
        "settle_orbits": settling_orbits(result),
        "tip_deviation_max_m": float(tip[window].max()),
        "midpoint_deviation_max_m": float(mid[window].max()),
        "tip_deviation_last_orbit_m": float(tip[last].max()),
        "midpoint_deviation_last_orbit_m": float(mid[last].max()),
        "current_min": float(result.u.min()),
        "current_max": float(result.u.max()),
        "at_limit_fraction": float(np.mean(on_limit)),
        "current_rms_deviation": float(np.sqrt(np.mean((result.u - result.u_ref)[window] ** 2))),
        "current_convergence_orbits": current_convergence_orbits(result.nu, result.u,
                                                                 result.u_ref),
    }
