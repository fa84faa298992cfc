"""
A closed loop: filtered energy-rate feedback
============================================

Three orbits of the paper's Fig. 7 loop: the rigid dumbbell starts 0.1 rad off its 25°
periodic orbit, the SR-UKF estimates it from the tension (σ = 4 N, fused every 10 s), and
energy-rate feedback of the estimate (k1 = 3) drives the current back toward the orbit's.
The figure shows the libration angles against the reference orbit and the applied current
against the reference law.
"""

import matplotlib.pyplot as plt
import numpy as np

import tetherocp

result = tetherocp.run_scenario("simulate_dumbbell_fig8", backend="vm",
                                overrides={"run.orbits": 3.0, "run.metric_orbits": 3.0})
print(f"status {result.status}; tip distance from the reference in the last orbit: "
      f"{result.metrics['tip_deviation_final_m']:.0f} m")

# %%
# The reference orbit is the shipped one the scenario names; the experiment holds it.
orbits = result.nu / (2 * np.pi)
reference = result.experiment.reference.interpolate(result.nu)

fig, axes = plt.subplots(3, 1, figsize=(10, 8), sharex=True, layout="constrained")
for i, (ax, name) in enumerate(zip(axes[:2], ("θ (in-plane)", "φ (out-of-plane)"), strict=True)):
    ax.plot(orbits, np.degrees(result.x_true[:, i]), lw=1.0, label="truth")
    ax.plot(orbits, np.degrees(result.x_est[:, i]), "--", lw=0.8, label="estimate")
    ax.plot(orbits, np.degrees(reference[:, i]), ":", color="0.3", lw=1.0, label="reference")
    ax.set_ylabel(f"{name}, deg")
    ax.grid(alpha=0.3)
axes[0].legend(fontsize=8, ncol=3)
axes[2].plot(orbits, result.u, lw=0.8, label="applied")
axes[2].plot(orbits, result.u_ref, lw=1.0, label="reference law")
axes[2].set_ylabel("ε̄")
axes[2].set_xlabel("orbits")
axes[2].legend(fontsize=8)
axes[2].grid(alpha=0.3)
fig.suptitle("simulate_dumbbell_fig8, three orbits: filtered energy-rate feedback, k1 = 3")
plt.show()
