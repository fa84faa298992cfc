"""How strongly an NMPC's decision answers the filter's error: the periodic LQR's K(ν) e.

Near the reference orbit, with the limits inactive, the NMPC with the periodic LQR's
cost-to-go as terminal cost decides δu = −K(ν) δx (tetherocp.nmpc). Fed the estimate
x̂ = x + e instead of the state, its decision moves by −K(ν) e. This script takes the
filter's error e(ν) from a run file (the filter runs beside the loop in every mode: an
exact-feedback run gives the error of a filter that does not act on the loop) and prints
the rms and largest |K e| over the run after its first orbit, for the scenario's NMPC
weights and for each variant given:

    OPENBLAS_NUM_THREADS=1 python benchmarks/nmpc_sensitivity.py simulate_case4_nmpc_exact \\
        case4_exact.h5 --variant "control.weight_shape_rate=1e-2" \\
        --variant "control.weight_shape_rate=1e-4 control.weight_current=10"

(``case4_exact.h5`` from ``tetherocp simulate simulate_case4_nmpc_exact -o case4_exact.h5``.)
Building each variant's LQR takes tens of seconds for n = 8; nothing is compiled.
"""

from __future__ import annotations

import argparse

import h5py
import numpy as np


def response(scenario, nu: np.ndarray, error: np.ndarray) -> dict[str, float]:
    """rms and max of K(ν) e for the NMPC of ``scenario``, with its LQR's key figures.

    Parameters
    ----------
    scenario : tetherocp.scenario.Scenario
        A scenario with ``control.law = "nmpc"`` and ``terminal = "riccati"``.
    nu : numpy.ndarray, shape (K,)
        True anomaly of each sample, rad.
    error : numpy.ndarray, shape (K, nx)
        The filter's error at the samples, in the states' units.

    Returns
    -------
    dict of str to float
        ``rms_A`` and ``max_A`` of K e (the current's unit), ``max_gain`` (largest |K|
        entry), ``max_cost_to_go`` (largest eigenvalue of P at ν = 0, nondimensional) and
        ``slowest_multiplier`` (|μ| of the LQR loop per orbit).
    """
    from tetherocp.simulation import build_experiment

    ric = build_experiment(scenario).controller.riccati
    m = len(ric.nu)
    j = np.round(np.mod(nu, 2 * np.pi) / (2 * np.pi) * m).astype(int) % m
    du = np.einsum("ki,ki->k", ric.K[j, 0, :], error)
    return {"rms_A": float(np.sqrt(np.mean(du ** 2))), "max_A": float(np.max(np.abs(du))),
            "max_gain": float(np.max(np.abs(ric.K))),
            "max_cost_to_go": float(np.linalg.eigvalsh(ric.P[0]).max()),
            "slowest_multiplier": float(abs(ric.multipliers[0]))}


def main() -> None:
    """Print the response for the scenario and each variant."""
    from tetherocp.scenario import load_scenario, parse_overrides

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("scenario", help="an NMPC scenario (name or TOML)")
    parser.add_argument("run", help="a run file whose filter error is used")
    parser.add_argument("--variant", action="append", default=[],
                        help="space-separated TABLE.KEY=VALUE overrides (repeatable)")
    parser.add_argument("--skip-orbits", type=float, default=1.0,
                        help="leave out the filter's first orbits (default 1)")
    args = parser.parse_args()
    with h5py.File(args.run, "r") as f:
        nu, error = f["time/nu"][:], f["estimate/state_error"][:]
    keep = nu > 2 * np.pi * args.skip_orbits
    base = load_scenario(args.scenario)
    print(f"K e over {keep.sum()} samples of {args.run} after orbit {args.skip_orbits:g}")
    print(f"{'variant':58s} {'rms A':>8s} {'max A':>8s} {'max|K|':>8s} {'max eig P':>10s} "
          f"{'|mu| LQR':>9s}")
    for variant in [""] + args.variant:
        sc = base.with_values(parse_overrides(variant.split()), origin="--variant") \
            if variant else base
        r = response(sc, nu[keep], error[keep])
        print(f"{variant or '(the scenario)':58s} {r['rms_A']:8.3g} {r['max_A']:8.3g} "
              f"{r['max_gain']:8.3g} {r['max_cost_to_go']:10.3g} "
              f"{r['slowest_multiplier']:9.4f}")


if __name__ == "__main__":
    main()
