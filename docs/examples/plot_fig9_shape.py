"""
The flexible tether's shape along its orbit
===========================================

Load the shipped Fig. 9 orbit of the flexible tether (n = 8 segments, 10 km) and draw the
chain of point masses at eight true anomalies over the orbit, in the orbital plane and
across it, with the bow of the midpoint off the straight line from the main satellite to
the tip: the lateral modes the controller's ℰ term damps.
"""

import matplotlib.pyplot as plt
import numpy as np

import tetherocp
from tetherocp.data import resolve

orbit = tetherocp.periodic.load(resolve("flexible_n8_fig9", "orbit"))
model = orbit.problem.model
print(model)

# %%
# ``positions`` gives the 3 × (n + 1) positions of the masses, m: mass 1 (the subsatellite
# end) first, the main satellite (the origin) last.
nus = np.linspace(0.0, 2 * np.pi, 8, endpoint=False)
chains = [np.asarray(model.positions(x)) for x in orbit.interpolate(nus)]
nu = np.linspace(0.0, 2 * np.pi, 400)
bow = []
for x in orbit.interpolate(nu):
    tip, mid = np.asarray(model.positions(x))[:, 0], np.asarray(model.midpoint(x)).ravel()
    line = tip / np.linalg.norm(tip)
    bow.append(np.linalg.norm(mid - (mid @ line) * line))

fig, (ax1, ax2, ax3) = plt.subplots(1, 3, figsize=(12, 4.4), layout="constrained")
for v, r in zip(nus, chains, strict=True):
    ax1.plot(r[1] / 1e3, r[0] / 1e3, ".-", lw=0.8, label=f"ν = {v:.2f}")
    ax2.plot(r[2] / 1e3, r[0] / 1e3, ".-", lw=0.8)
ax1.set_xlabel("y (along-track), km")
ax1.set_ylabel("x (radial), km")
ax1.set_title("orbital plane")
ax1.legend(fontsize=6, ncol=2)
ax2.set_xlabel("z (orbit normal), km")
ax2.set_title("across the orbital plane")
for ax in (ax1, ax2):
    ax.grid(alpha=0.3)
ax3.plot(nu, bow)
ax3.set_xlabel("true anomaly ν, rad")
ax3.set_ylabel("midpoint off the tip line, m")
ax3.grid(alpha=0.3)
fig.suptitle(f"{orbit.problem.name}: the chain of {model.n} segments over one orbit")
plt.show()
