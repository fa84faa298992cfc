"""Plain-Python multi-rate driver for :class:`~tetherocp.estimation.SquareRootUKF`.

The filter predicts at every step and fuses a measurement only at the steps where one
arrives (the paper propagates at 1 s and fuses every 10 s). Each step calls the filter's
CasADi Functions; this module only orchestrates and checks.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from tetherocp.codegen.kernel import Kernel, kernel_for

__all__ = ["FilterResult", "FilterStepper", "NonFiniteFilterError", "run_filter"]


class NonFiniteFilterError(FloatingPointError):
    """A state, factor or measurement became non-finite during :func:`run_filter`.

    Parameters
    ----------
    step : int
        Step index at which it happened.
    stage : str
        ``"initial"``, ``"predict"`` or ``"update"``.
    detail : str
        What was not finite, for the message.

    Attributes
    ----------
    step : int
        Step index (0 ... steps) at which it happened.
    stage : str
        ``"initial"``, ``"predict"`` or ``"update"``.
    """

    def __init__(self, step: int, stage: str, detail: str) -> None:
        self.step = int(step)
        self.stage = stage
        super().__init__(f"run_filter: non-finite values at step {step} in {stage}: {detail}")


@dataclass
class FilterResult:
    """Output of :func:`run_filter` (``N = steps + 1`` rows, row k is time step k).

    Attributes
    ----------
    x : numpy.ndarray, shape (N, nx)
        Estimate after the (optional) update at each step; row 0 is ``x0`` (updated if
        a measurement is given at step 0).
    P_diag : numpy.ndarray, shape (N, nx)
        Diagonal of ``P = S S^T`` (variances, in the state's units squared).
    S : numpy.ndarray or None, shape (N, nx, nx)
        Lower-triangular factors, only if ``store_factors=True``.
    S_final : numpy.ndarray, shape (nx, nx)
        Factor at the last step.
    innovations : numpy.ndarray, shape (N, ny)
        ``y - yhat`` of the rows used at each update; NaN elsewhere.
    nis : numpy.ndarray, shape (N,)
        Normalised innovation squared ``nu^T (Sy Sy^T)^{-1} nu`` at update steps; NaN
        elsewhere.
    update_steps : numpy.ndarray of int
        Steps at which an update was made.
    fallback_steps : list of (int, str)
        ``(step, "predict" | "update")`` for every call that returned ``ok == 0``.
    """

    x: np.ndarray
    P_diag: np.ndarray
    S: np.ndarray | None
    S_final: np.ndarray
    innovations: np.ndarray
    nis: np.ndarray
    update_steps: np.ndarray
    fallback_steps: list[tuple[int, str]] = field(default_factory=list)

    @property
    def fallback_count(self) -> int:
        """Number of predict/update calls that used the fallback factorisation."""
        return len(self.fallback_steps)

    @property
    def update_count(self) -> int:
        """Number of measurement updates made."""
        return int(len(self.update_steps))


def _per_step(a, n: int, shape: tuple[int, ...], what: str) -> np.ndarray:
    """Broadcast a constant (``shape``) or per-step (``(n,) + shape``) input to ``(n,)+shape``."""
    if a is None:
        if int(np.prod(shape)) != 0:
            raise ValueError(f"run_filter: {what} is required (shape {shape})")
        return np.zeros((n, *shape))
    a = np.asarray(a, dtype=float)
    if a.shape == shape:
        return np.broadcast_to(a, (n, *shape))
    if a.shape == (n, *shape):
        return a
    raise ValueError(f"run_filter: {what} must have shape {shape} or {(n, *shape)}, got {a.shape}")


def _measurement_array(measurements, n: int, ny: int) -> np.ndarray:
    """Normalise ``measurements`` (dict or array) to an ``(n, ny)`` array with NaN gaps."""
    if isinstance(measurements, Mapping):
        Y = np.full((n, ny), np.nan)
        for k, y in measurements.items():
            k = int(k)
            if not 0 <= k < n:
                raise ValueError(f"run_filter: measurement step {k} outside [0, {n - 1}]")
            y = np.asarray(y, dtype=float).reshape(-1)
            if y.shape != (ny,):
                raise ValueError(f"run_filter: measurement at step {k} must have {ny} entries, "
                                 f"got {y.shape}")
            Y[k] = y
        return Y
    Y = np.asarray(measurements, dtype=float)
    if Y.shape != (n, ny):
        raise ValueError(f"run_filter: measurements must be a dict or an array of shape "
                         f"{(n, ny)} (NaN = no measurement), got {Y.shape}")
    return Y


def _check_finite(step: int, stage: str, **arrays) -> None:
    for name, a in arrays.items():
        if not np.all(np.isfinite(a)):
            raise NonFiniteFilterError(step, stage, f"{name} is not finite")


def _nis(nu: np.ndarray, Sy: np.ndarray) -> float:
    """``nu^T (Sy Sy^T)^{-1} nu`` via one triangular solve."""
    z = np.linalg.solve(np.tril(Sy), nu)
    return float(z @ z)


class FilterStepper:
    """The filter's running estimate, advanced one predict or update at a time.

    :func:`run_filter` and the closed-loop simulation both step the filter through this
    object, so the checks (finite values, fallback counting, sensor subsets) live in one
    place.

    Parameters
    ----------
    ukf : SquareRootUKF
        The filter.
    x0 : array-like, shape (nx,)
        Initial estimate.
    S0 : array-like, shape (nx, nx)
        Lower-triangular factor of the initial covariance.
    backend : str
        ``"vm"`` (CasADi's virtual machine), ``"c"`` or ``"auto"`` (the same Functions
        compiled to C, see :mod:`tetherocp.codegen`).

    Attributes
    ----------
    x, S : numpy.ndarray
        Current estimate and factor.
    update_steps : list of int
        Steps at which a measurement was fused.
    fallback_steps : list of (int, str)
        ``(step, "predict" | "update")`` for every call that returned ``ok == 0``.
    """

    def __init__(self, ukf, x0, S0, backend: str = "auto") -> None:
        self.ukf = ukf
        self.backend = backend
        self.x = np.asarray(x0, dtype=float).reshape(-1)
        self.S = np.tril(np.asarray(S0, dtype=float))
        nx = ukf.nx
        if self.x.shape != (nx,) or self.S.shape != (nx, nx):
            raise ValueError(f"filter: x0 must have shape ({nx},) and S0 ({nx}, {nx}), "
                             f"got {self.x.shape} and {self.S.shape}")
        _check_finite(0, "initial", x0=self.x, S0=self.S)
        # Buffer-bound kernels: a Python call of a Function costs more than a small step.
        self._predict = kernel_for(ukf.predict, backend)
        self._updates: dict[tuple[int, ...], Kernel] = {}
        self.update_steps: list[int] = []
        self.fallback_steps: list[tuple[int, str]] = []

    def variances(self) -> np.ndarray:
        """Diagonal of P = S S^T.

        Returns
        -------
        numpy.ndarray, shape (nx,)
            The variance of each state, in its unit squared (rad², (rad per unit ν)²).
        """
        return np.einsum("ij,ij->i", self.S, self.S)

    def predict(self, k: int, p_f, sqrtQ) -> None:
        """Predict to step ``k`` with process parameters ``p_f`` and noise root ``sqrtQ``.

        Parameters
        ----------
        k : int
            The step predicted to (for error messages and the fallback record).
        p_f : array_like
            Parameters ``p`` of the process model ``f`` for this step.
        sqrtQ : array_like
            Lower-triangular root of the process-noise covariance of the step.
        """
        _check_finite(k, "predict", p_f=p_f, sqrtQ=sqrtQ)
        xn, Sn, ok = self._predict(self.x, self.S, p_f, sqrtQ)
        Sn = np.tril(Sn)
        _check_finite(k, "predict", x=xn, S=Sn)
        if float(ok.item()) == 0.0:
            self.fallback_steps.append((k, "predict"))
        self.x, self.S = xn, Sn

    def update(self, k: int, y, p_h, sqrtR):
        """Fuse measurement ``y`` at step ``k`` (NaN entries are sensors not read).

        Parameters
        ----------
        sqrtR : array-like
            Lower-triangular noise root of the FULL measurement vector; a subset's root
            is the Cholesky factor of ``R[rows][:, rows]``.
        k : int
            The step (for error messages and the update record).
        y : array_like, shape (ny,)
            The measurements in the measurement model's units; NaN where a sensor was not read.
        p_h : array_like
            Parameters ``p`` of the measurement model ``h`` for this step.

        Returns
        -------
        tuple or None
            ``(rows, innovation, nis)`` when something was fused, else None.
        """
        ukf, ny = self.ukf, self.ukf.ny
        yk = np.asarray(y, dtype=float).reshape(-1)
        if np.any(np.isinf(yk)):
            raise NonFiniteFilterError(k, "update", f"measurement y = {yk} has infinite entries")
        rows = np.flatnonzero(np.isfinite(yk))
        if rows.size == 0:
            return None
        key = tuple(rows.tolist())
        if key not in self._updates:
            fn = ukf.update if rows.size == ny else ukf.update_for(key)
            self._updates[key] = kernel_for(fn, self.backend)
        F = self._updates[key]
        if rows.size == ny:
            sr = sqrtR
        else:
            if ukf.augmented:
                sr = sqrtR
            else:
                Lr = np.tril(sqrtR)
                sr = np.linalg.cholesky((Lr @ Lr.T)[np.ix_(rows, rows)])
        _check_finite(k, "update", p_h=p_h, sqrtR=sr)
        xn, Sn, ok, nu, Sy = F(self.x, self.S, yk[rows], p_h, sr)
        xn, Sn, Sy, nu = xn.reshape(-1), np.tril(Sn), np.tril(np.atleast_2d(Sy)), nu.reshape(-1)
        _check_finite(k, "update", x=xn, S=Sn, innovation=nu, Sy=Sy)
        if float(ok.item()) == 0.0:
            self.fallback_steps.append((k, "update"))
        self.x, self.S = xn, Sn
        self.update_steps.append(k)
        return rows, nu, _nis(nu, Sy)


def run_filter(ukf, x0, S0, steps: int, p_f, sqrtQ, measurements, p_h, sqrtR,
               progress: bool = False, store_factors: bool = False) -> FilterResult:
    """Run a square-root UKF over ``steps`` predict steps with sparse measurements.

    At step k = 1 ... steps the filter predicts from k - 1 with ``p_f[k - 1]`` and then,
    if a measurement exists at k, updates with it; a measurement at step 0 updates the
    initial estimate.

    Parameters
    ----------
    ukf : SquareRootUKF
        The filter (its ``predict``, ``update`` and ``update_for`` are called).
    x0 : array-like, shape (nx,)
        Initial estimate.
    S0 : array-like, shape (nx, nx)
        Lower-triangular factor of the initial covariance.
    steps : int
        Number of predict steps.
    p_f : array-like, shape (steps, np_f) or (np_f,), or None if np_f == 0
        Process-model parameters; row k takes the state from step k to k + 1.
    sqrtQ : array-like, shape (nq, nq) or (steps, nq, nq)
        Lower-triangular process-noise root (nq = nx additive, nv augmented).
    measurements : array-like (steps + 1, ny) or dict {step: y[ny]}
        Row/entry k is the measurement at step k. A row of NaN means no measurement; a
        row with some NaN entries is a sensor subset: the finite entries are fused with
        ``ukf.update_for(rows)``. ``+-inf`` is an error.
    p_h : array-like, shape (steps + 1, np_h) or (np_h,), or None if np_h == 0
        Measurement-model parameters at each step.
    sqrtR : array-like, shape (nr, nr) or (steps + 1, nr, nr)
        Lower-triangular measurement-noise root of the FULL measurement vector (nr = ny
        additive, nw augmented). For a subset the driver factors ``R[rows][:, rows]``.
    progress : bool, default False
        Show a tqdm progress bar.
    store_factors : bool, default False
        Keep every factor in ``FilterResult.S`` (``(steps + 1) nx^2`` floats).

    Returns
    -------
    FilterResult

    Raises
    ------
    NonFiniteFilterError
        (a ``FloatingPointError``) naming the step and the stage when an input, the
        state or a factor is not finite.
    ValueError
        On inconsistent shapes.
    """
    steps = int(steps)
    if steps < 0:
        raise ValueError(f"run_filter: steps must be >= 0, got {steps}")
    ny, n = ukf.ny, steps + 1
    nx = ukf.nx
    nq = ukf.nv if ukf.augmented else nx
    nr = ukf.nw if ukf.augmented else ny
    stepper = FilterStepper(ukf, x0, S0)
    PF = _per_step(p_f, steps, (ukf.np_f,), "p_f")
    PH = _per_step(p_h, n, (ukf.np_h,), "p_h")
    SQ = _per_step(sqrtQ, steps, (nq, nq), "sqrtQ")
    SR = _per_step(sqrtR, n, (nr, nr), "sqrtR")
    Y = _measurement_array(measurements, n, ny)

    X_out = np.empty((n, nx))
    Pd = np.empty((n, nx))
    S_all = np.empty((n, nx, nx)) if store_factors else None
    innov = np.full((n, ny), np.nan)
    nis = np.full(n, np.nan)

    def record(k: int) -> None:
        X_out[k] = stepper.x
        Pd[k] = stepper.variances()
        if S_all is not None:
            S_all[k] = stepper.S

    def update(k: int) -> None:
        fused = stepper.update(k, Y[k], PH[k], SR[k])
        if fused is not None:
            rows, nu, nis[k] = fused
            innov[k, rows] = nu

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=steps, desc=f"{ukf.name} filter", unit="step")
    try:
        update(0)
        record(0)
        for k in range(1, n):
            stepper.predict(k, PF[k - 1], SQ[k - 1])
            update(k)
            record(k)
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    return FilterResult(x=X_out, P_diag=Pd, S=S_all, S_final=stepper.S.copy(),
                        innovations=innov, nis=nis,
                        update_steps=np.asarray(stepper.update_steps, dtype=int),
                        fallback_steps=stepper.fallback_steps)
