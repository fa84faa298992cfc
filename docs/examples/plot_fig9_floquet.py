"""
Floquet multipliers of the Fig. 9 orbit
=======================================

Load the shipped periodic orbit of the flexible tether of the paper's Fig. 9 (n = 8,
32 states, I = 1 + 0.25 sin 2ν A) without solving it, and draw its Floquet multipliers
against the unit circle: the orbit is weakly unstable, its largest multiplier just outside.
"""

import matplotlib.pyplot as plt
import numpy as np

import tetherocp
from tetherocp.data import resolve

path = resolve("flexible_n8_fig9", "orbit")   # the shipped orbit file in solutions/
orbit = tetherocp.periodic.load(path)
print(f"{orbit.problem.name}: N = {orbit.nodes - 1}, {orbit.x.shape[1]} states")
for method, stability in orbit.stability.items():
    print(f"max |mu| by {method}: {stability.max_modulus:.7f}")

# %%
# Both stored methods (the collocated monodromy and the integrated one) give the same
# 32 multipliers. All lie within about 0.2 % of the unit circle (over one orbit the modes
# are barely damped or excited); the largest, 1.0012, is just outside it.
mu_c = orbit.stability["collocation"].multipliers
mu_i = orbit.stability["integration"].multipliers
t = np.linspace(0, 2 * np.pi, 400)

fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4.6), layout="constrained")
ax1.plot(np.cos(t), np.sin(t), color="0.6", lw=0.8, label="|μ| = 1")
ax1.plot(mu_c.real, mu_c.imag, "o", mfc="none", label="collocation")
ax1.plot(mu_i.real, mu_i.imag, "x", label="integration")
ax1.set_aspect("equal")
ax1.set_xlabel("Re μ")
ax1.set_ylabel("Im μ")
ax1.legend(loc="lower left", fontsize=8)
ax1.set_title("multipliers in the complex plane")
order = np.argsort(-np.abs(mu_c))
ax2.semilogy(np.arange(1, mu_c.size + 1), np.abs(np.abs(mu_c[order]) - 1.0), "o-", ms=3)
ax2.set_xlabel("multiplier, by decreasing |μ|")
ax2.set_ylabel("| |μ| − 1 |")
ax2.set_title("distance from the unit circle")
ax2.grid(alpha=0.3)
fig.suptitle(f"{orbit.problem.name}: max |μ| = {orbit.max_multiplier:.5f}")
plt.show()
