"""
A periodic orbit of the dumbbell
================================

Solve the 2π-periodic libration orbit of the rigid dumbbell of the paper's Figs. 7–8
(25° orbit, ε̄ = 1.2 (1 + 0.5 sin 2ν)) by LGL collocation, with its Floquet multipliers by
both methods, and draw the tip-line angles over one orbit and the tip's path in the
orbital frame.
"""

import matplotlib.pyplot as plt
import numpy as np

import tetherocp

problem = tetherocp.load_problem("dumbbell_i25_eps1.2_var")  # a shipped problem
orbit = tetherocp.periodic.solve(problem, nodes=150)
print(f"{orbit.status}: {orbit.iterations} iterations, {orbit.solve_seconds * 1e3:.1f} ms")
for method, stability in orbit.stability.items():
    print(f"max |mu| by {method}: {stability.max_modulus:.8f}")
print(f"|x(2pi) - x(0)| integrated at 1e-12: {orbit.periodicity_error():.1e}")

# %%
# The orbit at any true anomaly, by barycentric interpolation of the LGL nodes; the
# model's ``positions`` Function gives the tip in the orbital frame (x radial, y
# along-track, z orbit normal).
nu = np.linspace(0.0, 2 * np.pi, 400)
x = orbit.interpolate(nu)                     # (400, 4): [θ, φ, θ', φ']
model = problem.model
tip = np.array([np.asarray(model.positions(xk))[:, 0] for xk in x]) / 1e3   # km

fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4), layout="constrained")
ax1.plot(nu, np.degrees(x[:, 0]), label="θ (in-plane)")
ax1.plot(nu, np.degrees(x[:, 1]), label="φ (out-of-plane)")
ax1.plot(orbit.nu, np.degrees(orbit.x[:, 0]), ".", ms=3, color="0.4", label="LGL nodes")
ax1.set_xlabel("true anomaly ν, rad")
ax1.set_ylabel("angle, deg")
ax1.legend()
ax1.grid(alpha=0.3)
ax2.plot(tip[:, 1], tip[:, 0], label="orbital plane (y, x)")
ax2.plot(tip[:, 2], tip[:, 0], label="across it (z, x)")
ax2.set_xlabel("y or z, km")
ax2.set_ylabel("x (radial), km")
ax2.set_aspect("equal", adjustable="datalim")
ax2.legend()
ax2.grid(alpha=0.3)
fig.suptitle(f"{problem.name}: max |μ| = {orbit.max_multiplier:.4f}")
plt.show()
