"""
Estimating the dumbbell from its tension
========================================

A short run of the paper's Fig. 6 experiment: the rigid dumbbell follows its 45° periodic
orbit, a tension sensor at the main satellite (σ = 0.25 N) is fused every 10 s, and the
square-root UKF, started half a radian off, estimates the librations. The estimation
errors are drawn with the filter's 99 % bounds (±2.576 σ).
"""

import matplotlib.pyplot as plt
import numpy as np

import tetherocp
from tetherocp.scenario import load_scenario
from tetherocp.simulation.angles import align_aliases

scenario = load_scenario("estimate_dumbbell_fig6")           # the shipped scenario
scenario = scenario.with_value("run.orbits", 1.0)             # like --set run.orbits=1
scenario = scenario.with_value("run.metric_orbits", 1.0)
result = tetherocp.run_scenario(scenario, backend="vm")       # CasADi's VM: no compiling
m = result.metrics
print(f"{m['updates']:.0f} updates; errors within the 99 % bounds: {m['within_99_bounds']:.3f}")
print(f"mean angle errors: θ {m['theta_error_mean_deg']:.3f} deg, φ {m['phi_error_mean_deg']:.3f} deg")

# %%
# The state is ``[θ, φ, θ', φ']``; ``p_diag`` is the diagonal of the filter's covariance
# at each recorded sample (every 10 s). The estimate is compared on the angle branch
# nearest the truth: e(θ + π, π − φ) = e(θ, φ) is the same tether, so a filter on the other
# branch has not erred.
orbits = result.nu / (2 * np.pi)
error = align_aliases(result.x_est, result.x_true, 1) - result.x_true
bound = 2.5758 * np.sqrt(result.p_diag)
names = ("θ, deg", "φ, deg", "θ', deg per unit ν", "φ', deg per unit ν")

fig, axes = plt.subplots(2, 2, figsize=(10, 6), sharex=True, layout="constrained")
for i, ax in enumerate(axes.ravel()):
    ax.plot(orbits, np.degrees(error[:, i]), lw=0.9, label="error")
    ax.plot(orbits, np.degrees(bound[:, i]), "--", color="0.4", lw=0.8, label="99 % bound")
    ax.plot(orbits, -np.degrees(bound[:, i]), "--", color="0.4", lw=0.8)
    lim = 3 * np.degrees(np.percentile(bound[len(bound) // 4:, i], 90))
    ax.set_ylim(-lim, lim)
    ax.set_ylabel(names[i])
    ax.grid(alpha=0.3)
axes[0, 0].legend(fontsize=8)
for ax in axes[1]:
    ax.set_xlabel("orbits")
fig.suptitle("estimate_dumbbell_fig6, one orbit: estimation error and the filter's 99 % bounds")
plt.show()
