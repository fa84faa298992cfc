"""How the filter's process noise Q enters its process model: four readings of the paper.

The paper gives Q "on the kinematic states" (the angle equations q' = ω) and "on the state
equations" (the rate equations ω' = g(q, ω, u)), without units or a discretisation. Its
system model is x_{k+1} = f(x_k, v_k, u_k, t_k) (Eq. 20) with v_k ~ N(0, Q_k), carried in
the augmented state of Eq. (22); its SR-UKF adds √Q_k in Eq. (28). Write the continuous
model as x' = F(x, ν, u) + v (every state equation gets its own noise), h the filter step
in true anomaly, and Q = diag(Q_a on the n angle pairs, Q_r on the rates). The readings:

``"per_step"``
    Eq. (28) with Q_k = Q: x_{k+1} = Φ_h(x_k) + v_k. Q is a covariance of the state
    itself, added once per filter step, whatever the step.

``"density"``
    v(ν) is white noise of spectral density Q per unit ν. Over one step the added
    covariance is ∫₀ʰ Φ(s) Q Φ(s)ᵀ ds = Q h + O(h²), and Q h is what is added.

``"held"`` (the default)
    v_k ~ N(0, Q) is a perturbation of the state equations held constant over the step,
    like the control (zero-order hold): x_{k+1} = Φ_h(x_k; v_k), the RK4 step of
    F(x, ν, u) + v_k. The noise is propagated exactly through the process model by the
    augmented sigma points of Eq. (22) (L = nx + nv + nw; the measurement noise stays
    additive inside h, w enters as y = h(x) + w).

``"held_closed_form"``
    The same reading to leading order in h, with additive noise. Linearising the step,
    x_{k+1} ≈ Φ_h(x_k) + Γ v_k with Γ = ∫₀ʰ e^{A s} ds = h I + h² A / 2 + O(h³). Of A,
    only the kinematic block (∂q'/∂ω = I) acts at this order on both rows, so for each
    angle and its rate

        Γ Q Γᵀ = [[h² Q_a + h⁴ Q_r / 4, h³ Q_r / 2],
                  [h³ Q_r / 2,          h² Q_r    ]],

    i.e. Q h² on the rates to leading order. It drops the dynamics' own coupling within a
    step (∂ω'/∂q h, about (65 … 125 rad)·h ≈ 0.07 … 0.14 for the lateral modes at a 1 s
    step), which the exact reading keeps.

Why ``"held"`` is the default: the paper puts the noise *on the state equations* and *in*
f (Eq. 20), carries it in the augmented state (Eq. 22), and says it "accounts for the fact
that control inputs may not be known exactly": the control is held over the step, so an
error in it is too. ``"per_step"`` puts the noise on the states rather than the equations,
and ``"density"`` needs a spectral density that the paper never mentions.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from tetherocp.models import TetherModel, rk4_step
from tetherocp.scenario import NOISE_MODELS


def process_noise_variances(model: TetherModel, q_angle: float, q_rate: float) -> np.ndarray:
    """Diagonal of Q in the model's state order: Q_a on the angles, Q_r on the rates.

    Parameters
    ----------
    model : TetherModel
        The filter model.
    q_angle, q_rate : float
        The scenario's Q on the angle and on the rate equations.

    Returns
    -------
    numpy.ndarray, shape (nx,)
        ``q_angle`` on the 2 n angles, ``q_rate`` on the 2 n rates.
    """
    n = model.n
    return np.concatenate([np.full(2 * n, q_angle), np.full(2 * n, q_rate)])


def process_noise_factor(model: TetherModel, q_angle: float, q_rate: float,
                         shape_angle: float | None = None,
                         shape_rate: float | None = None) -> np.ndarray:
    """A square factor F of Q (F Fᵀ = Q), with the chain's shape apart from its motion.

    In each block of the state (θ_1…θ_n, φ_1…φ_n and their rates) Q is
    ``q_common u uᵀ + q_shape (I − u uᵀ)`` with u = (1, …, 1)/√n, the chain's common motion
    (all segments turning together): ``q_common`` is Q_a or Q_r, ``q_shape`` the shape's own
    value (default: the same, which makes Q the diagonal of :func:`process_noise_variances`).
    F is the symmetric root ``√q_common u uᵀ + √q_shape (I − u uᵀ)``.

    Parameters
    ----------
    model : TetherModel
        The filter model.
    q_angle, q_rate : float
        Q on the angle and on the rate equations (the chain's common motion).
    shape_angle, shape_rate : float or None
        Q on their shape; None: the same as the common motion.

    Returns
    -------
    numpy.ndarray, shape (nx, nx)
    """
    if shape_angle is None and shape_rate is None:
        return np.diag(np.sqrt(process_noise_variances(model, q_angle, q_rate)))
    n = model.n
    sa = q_angle if shape_angle is None else shape_angle
    sr = q_rate if shape_rate is None else shape_rate
    common = np.full((n, n), 1.0 / n)
    blocks = [np.sqrt(qc) * common + np.sqrt(qs) * (np.eye(n) - common)
              for qc, qs in ((q_angle, sa), (q_angle, sa), (q_rate, sr), (q_rate, sr))]
    F = np.zeros((4 * n, 4 * n))
    for b, block in enumerate(blocks):
        F[b * n:(b + 1) * n, b * n:(b + 1) * n] = block
    return F


def lower_root(F: np.ndarray) -> np.ndarray:
    """The lower-triangular G with G Gᵀ = F Fᵀ and a non-negative diagonal.

    From the QR factorisation Fᵀ = Q R (G = Rᵀ), which also holds where F Fᵀ is singular
    (a Cholesky factorisation would refuse it).

    Parameters
    ----------
    F : numpy.ndarray, shape (n, m)
        Any factor of the covariance F Fᵀ.

    Returns
    -------
    numpy.ndarray, shape (n, n) or (n, m) when m < n
        G, lower-triangular with a non-negative diagonal.
    """
    r = np.linalg.qr(np.asarray(F, dtype=float).T, mode="r")
    G = r.T
    signs = np.where(np.diag(G) < 0.0, -1.0, 1.0)
    return G * signs[None, :]


def filter_functions(model: TetherModel, h: float,
                     noise: str) -> tuple[ca.Function, ca.Function, bool]:
    """The filter's process and measurement Functions for a noise reading.

    Parameters
    ----------
    model : TetherModel
        The filter model.
    h : float
        Filter step in true anomaly, rad.
    noise : str
        One of :data:`NOISE_MODELS`.

    Returns
    -------
    f, hy : casadi.Function
        Additive readings: ``f(x, p = [ν, u]) -> x_next`` (one RK4 step over h) and
        ``hy(x, p) -> y``. ``"held"``: ``f(x, v, p)``, the RK4 step of F + v, and
        ``hy(x, w, p) = h(x, p) + w``.
    augmented : bool
        True for ``"held"`` (the SR-UKF's augmented form).
    """
    if noise not in NOISE_MODELS:
        raise ValueError(f"unknown process-noise model {noise!r}; expected one of {NOISE_MODELS}")
    x = ca.SX.sym("x", model.nx)
    p = ca.SX.sym("p", 2)
    y = model.measure(x, p[0], p[1])
    if noise != "held":
        step = rk4_step(model.rhs, substeps=1)
        f = ca.Function("process", [x, p], [step(x, p[0], p[1], h)], ["x", "p"], ["x_next"])
        hy = ca.Function("sensors", [x, p], [y], ["x", "p"], ["y"])
        return f, hy, False
    # The same RK4 stages as models.rk4_step, with the held perturbation in every stage.
    v = ca.SX.sym("v", model.nx)
    k1 = model.rhs(x, p[0], p[1]) + v
    k2 = model.rhs(x + h / 2 * k1, p[0] + h / 2, p[1]) + v
    k3 = model.rhs(x + h / 2 * k2, p[0] + h / 2, p[1]) + v
    k4 = model.rhs(x + h * k3, p[0] + h, p[1]) + v
    x_next = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    f = ca.Function("process", [x, v, p], [x_next], ["x", "v", "p"], ["x_next"])
    w = ca.SX.sym("w", y.numel())
    hy = ca.Function("sensors", [x, w, p], [y + w], ["x", "w", "p"], ["y"])
    return f, hy, True


def process_noise_root(model: TetherModel, q_angle: float, q_rate: float, h: float,
                       noise: str, shape_angle: float | None = None,
                       shape_rate: float | None = None) -> np.ndarray:
    """Lower-triangular root of the noise covariance the filter is given each step.

    Parameters
    ----------
    model : TetherModel
        The filter model.
    q_angle, q_rate : float
        The scenario's Q on the angle and on the rate equations.
    h : float
        Filter step in true anomaly, rad.
    noise : str
        One of :data:`NOISE_MODELS`.
    shape_angle, shape_rate : float or None
        Q on the chain's shape (:func:`process_noise_factor`); None: the same as the
        common motion's.

    Returns
    -------
    numpy.ndarray
        ``(nx, nx)``: √Q of the held perturbation (``"held"``: the augmented noise
        input's root), or the root of the per-step covariance of the other readings.
    """
    if shape_angle is not None or shape_rate is not None:
        if noise not in NOISE_MODELS:
            raise ValueError(f"unknown process-noise model {noise!r}; expected one of "
                             f"{NOISE_MODELS}")
        F = process_noise_factor(model, q_angle, q_rate, shape_angle, shape_rate)
        if noise == "density":
            F = F * np.sqrt(h)
        elif noise == "held_closed_form":
            # Γ F with Γ = [[h I, h²/2 I], [0, h I]] on the (angles, rates) halves.
            m = 2 * model.n
            G = np.zeros_like(F)
            G[:m] = h * F[:m] + h**2 / 2 * F[m:]
            G[m:] = h * F[m:]
            F = G
        return lower_root(F)
    q = process_noise_variances(model, q_angle, q_rate)
    if noise in ("held", "per_step"):
        return np.diag(np.sqrt(q))
    if noise == "density":
        return np.diag(np.sqrt(q * h))
    if noise == "held_closed_form":
        # Cholesky factor of each angle/rate 2 x 2 block, written out: the block is
        # singular when Q_a = 0, where a library factorisation would refuse it.
        m = 2 * model.n
        a = h**2 * q_angle + h**4 * q_rate / 4
        b = h**3 * q_rate / 2
        c = h**2 * q_rate
        l11 = np.sqrt(a)
        l21 = b / l11 if a > 0 else 0.0
        l22 = np.sqrt(max(c - l21**2, 0.0))
        root = np.zeros((2 * m, 2 * m))
        i, j = np.arange(m), np.arange(m) + m
        root[i, i], root[j, i], root[j, j] = l11, l21, l22
        return root
    raise ValueError(f"unknown process-noise model {noise!r}; expected one of {NOISE_MODELS}")
