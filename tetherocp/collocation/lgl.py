"""Legendre–Gauss–Lobatto (LGL) nodes, weights, differentiation and interpolation.

The LGL nodes of degree ``N`` are the ``N + 1`` points ``tau_0 = -1 < tau_1 < ... <
tau_N = 1``, i.e. the endpoints and the ``N - 1`` roots of ``P_N'`` (the derivative of the
Legendre polynomial of degree ``N``). Everything here is plain NumPy: these are numeric
constants of the transcription, built once per node count and then handed to CasADi.

Accuracy notes (why the algorithms below are the ones used):

* Nodes: Newton's method on ``q(x) = (1 - x^2) P_N'(x)`` from the Chebyshev–Gauss–Lobatto
  points ``-cos(pi j / N)``. These lie within ``O(1/N^2)`` of the LGL nodes, close enough
  for Newton to converge quadratically to round-off for every node (``N`` tested up to 400).
  Using ``(1 - x^2) P_N' = N (P_{N-1} - x P_N)`` and ``d/dx[(1 - x^2) P_N'] = -N (N + 1)
  P_N``, the Newton step needs only ``P_N`` and ``P_{N-1}``, evaluated by the (stable)
  three-term recurrence.
* Weights: ``w_j = 2 / (N (N + 1) P_N(tau_j)^2)``.
* Barycentric weights: for LGL points they are proportional to ``1 / P_N(tau_j)``,
  equivalently ``(-1)^(N - j) sqrt(w_j)`` (sign of ``P_N`` at the extrema alternates), which
  avoids the overflowing/underflowing products of the generic formula.
* Differentiation matrix: ``D_ij = (lambda_j / lambda_i) / (tau_i - tau_j)`` off the
  diagonal with the diagonal from the "negative sum trick" ``D_ii = -sum_{j != i} D_ij``,
  which makes ``D @ 1 = 0`` to round-off and is known to be the more accurate choice
  (Baltensperger & Trummer 2003). The unavoidable error of ``D`` applied to data is about
  ``eps * max|tau_i - tau_j|^-1 ~ eps * N^2`` relative to the data, because node
  differences near the endpoints are ``O(1/N^2)`` and carry an absolute error of ``eps``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "LGLGrid",
    "barycentric_interpolate",
    "barycentric_weights",
    "interpolation_matrix",
    "legendre_pair",
    "lgl",
    "lgl_barycentric_weights",
    "lgl_diff_matrix",
    "lgl_nodes",
    "lgl_weights",
]


def legendre_pair(n: int, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Evaluate ``P_n`` and ``P_{n-1}`` by the three-term recurrence.

    Parameters
    ----------
    n : int
        Degree, ``n >= 1``.
    x : numpy.ndarray
        Points in ``[-1, 1]``, any shape.

    Returns
    -------
    p_n, p_nm1 : numpy.ndarray
        ``P_n(x)`` and ``P_{n-1}(x)``, same shape as ``x``.
    """
    if n < 1:
        raise ValueError(f"legendre_pair needs n >= 1, got {n}")
    x = np.asarray(x, dtype=float)
    p_prev = np.ones_like(x)
    p = x.copy()
    for k in range(2, n + 1):
        # (k) P_k = (2k - 1) x P_{k-1} - (k - 1) P_{k-2}
        p_prev, p = p, ((2 * k - 1) * x * p - (k - 1) * p_prev) / k
    return p, p_prev


def lgl_nodes(n: int, *, maxiter: int = 100) -> np.ndarray:
    """Legendre–Gauss–Lobatto nodes on ``[-1, 1]``.

    Parameters
    ----------
    n : int
        Polynomial degree ``N >= 1``; ``N + 1`` nodes are returned.
    maxiter : int, optional
        Newton iteration cap (convergence takes about 5–10 iterations).

    Returns
    -------
    tau : numpy.ndarray, shape (N + 1,)
        Nodes in increasing order, ``tau[0] = -1``, ``tau[N] = 1`` exactly, and exactly
        symmetric: ``tau[j] = -tau[N - j]``.
    """
    n = int(n)
    if n < 1:
        raise ValueError(f"LGL needs at least 2 nodes (N >= 1), got N = {n}")
    if n == 1:
        return np.array([-1.0, 1.0])
    # Chebyshev–Gauss–Lobatto initial guess (interior points only; endpoints are exact).
    x = -np.cos(np.pi * np.arange(1, n) / n)
    for _ in range(maxiter):
        p_n, p_nm1 = legendre_pair(n, x)
        # Newton on (1 - x^2) P_N' = N (P_{N-1} - x P_N), derivative -N (N + 1) P_N.
        dx = (x * p_n - p_nm1) / ((n + 1) * p_n)
        x = x - dx
        if np.max(np.abs(dx)) <= 4.0 * np.finfo(float).eps:
            break
    # Symmetrise: the exact nodes are symmetric, so averaging removes the (round-off)
    # asymmetry and makes the middle node exactly 0 for even N.
    x = 0.5 * (x - x[::-1])
    return np.concatenate(([-1.0], x, [1.0]))


def lgl_weights(tau: np.ndarray) -> np.ndarray:
    """LGL quadrature weights for nodes from :func:`lgl_nodes`.

    Parameters
    ----------
    tau : numpy.ndarray, shape (N + 1,)
        LGL nodes.

    Returns
    -------
    w : numpy.ndarray, shape (N + 1,)
        Weights with ``sum(w * f(tau)) = int_{-1}^{1} f`` exactly for polynomials of
        degree ``<= 2N - 1``; ``sum(w) = 2``.
    """
    tau = np.asarray(tau, dtype=float)
    n = tau.size - 1
    p_n, _ = legendre_pair(n, tau)
    return 2.0 / (n * (n + 1) * p_n**2)


def lgl_barycentric_weights(tau: np.ndarray) -> np.ndarray:
    """Barycentric weights for LGL nodes, in closed form.

    Parameters
    ----------
    tau : numpy.ndarray, shape (N + 1,)
        LGL nodes.

    Returns
    -------
    lam : numpy.ndarray, shape (N + 1,)
        Weights proportional to ``1 / prod_{k != j}(tau_j - tau_k)``, scaled so that
        ``max|lam| = 1`` (only ratios matter).
    """
    tau = np.asarray(tau, dtype=float)
    n = tau.size - 1
    p_n, _ = legendre_pair(n, tau)
    lam = 1.0 / p_n
    return lam / np.max(np.abs(lam))


def barycentric_weights(nodes: np.ndarray) -> np.ndarray:
    """Barycentric weights for arbitrary distinct nodes (generic formula).

    The product ``prod_{k != j}(x_j - x_k)`` is accumulated as a sum of logarithms with a
    separate sign, so it neither overflows nor underflows for hundreds of nodes.

    Parameters
    ----------
    nodes : numpy.ndarray, shape (M,)
        Distinct nodes.

    Returns
    -------
    lam : numpy.ndarray, shape (M,)
        Weights scaled so that ``max|lam| = 1``.
    """
    x = np.asarray(nodes, dtype=float)
    diff = x[:, None] - x[None, :]
    np.fill_diagonal(diff, 1.0)
    if np.any(diff == 0.0):
        raise ValueError("barycentric_weights needs distinct nodes")
    log_abs = -np.sum(np.log(np.abs(diff)), axis=1)
    sign = np.prod(np.sign(diff), axis=1)
    lam = sign * np.exp(log_abs - np.max(log_abs))
    return lam


def lgl_diff_matrix(tau: np.ndarray, lam: np.ndarray | None = None) -> np.ndarray:
    """Differentiation matrix on the nodes ``tau``.

    Parameters
    ----------
    tau : numpy.ndarray, shape (N + 1,)
        Nodes (LGL, or any distinct nodes if ``lam`` is given for them).
    lam : numpy.ndarray, shape (N + 1,), optional
        Barycentric weights of ``tau``; default: the LGL closed form.

    Returns
    -------
    D : numpy.ndarray, shape (N + 1, N + 1)
        ``(D @ f(tau))[i] = p'(tau_i)`` where ``p`` interpolates ``f`` at the nodes; exact
        (to round-off) for polynomials of degree ``<= N``. For LGL nodes the corner values
        are ``D[0, 0] = -N (N + 1) / 4`` and ``D[N, N] = N (N + 1) / 4``.
    """
    tau = np.asarray(tau, dtype=float)
    if lam is None:
        lam = lgl_barycentric_weights(tau)
    diff = tau[:, None] - tau[None, :]
    np.fill_diagonal(diff, 1.0)
    d = (lam[None, :] / lam[:, None]) / diff
    np.fill_diagonal(d, 0.0)
    # Negative sum trick: the row sums of the exact D vanish (derivative of a constant).
    np.fill_diagonal(d, -np.sum(d, axis=1))
    return d


def interpolation_matrix(
    nodes: np.ndarray, x_eval: np.ndarray, lam: np.ndarray | None = None
) -> np.ndarray:
    """Matrix of the barycentric interpolant from ``nodes`` to ``x_eval``.

    Uses the second ("true") barycentric formula, which is forward stable for node sets
    with a small Lebesgue constant such as LGL (Higham 2004).

    Parameters
    ----------
    nodes : numpy.ndarray, shape (M,)
        Interpolation nodes.
    x_eval : numpy.ndarray, shape (K,)
        Evaluation points (may coincide with nodes; those rows are unit vectors).
    lam : numpy.ndarray, shape (M,), optional
        Barycentric weights of ``nodes``; default: :func:`barycentric_weights`.

    Returns
    -------
    E : numpy.ndarray, shape (K, M)
        ``E @ f(nodes)`` is the interpolant at ``x_eval``.
    """
    nodes = np.asarray(nodes, dtype=float)
    x_eval = np.atleast_1d(np.asarray(x_eval, dtype=float))
    if lam is None:
        lam = barycentric_weights(nodes)
    diff = x_eval[:, None] - nodes[None, :]
    exact = diff == 0.0
    hit_rows = np.any(exact, axis=1)
    diff[exact] = 1.0  # placeholder, the rows are overwritten below
    c = lam[None, :] / diff
    e = c / np.sum(c, axis=1, keepdims=True)
    if np.any(hit_rows):
        e[hit_rows] = exact[hit_rows].astype(float)
    return e


def barycentric_interpolate(
    nodes: np.ndarray,
    values: np.ndarray,
    x_eval: np.ndarray,
    lam: np.ndarray | None = None,
) -> np.ndarray:
    """Evaluate the polynomial interpolant of nodal values at arbitrary points.

    Parameters
    ----------
    nodes : numpy.ndarray, shape (M,)
        Interpolation nodes.
    values : numpy.ndarray, shape (M,) or (M, m)
        Nodal values, one column per state.
    x_eval : numpy.ndarray, shape (K,)
        Evaluation points.
    lam : numpy.ndarray, shape (M,), optional
        Barycentric weights; default: :func:`barycentric_weights` of ``nodes``.

    Returns
    -------
    numpy.ndarray, shape (K,) or (K, m)
        Interpolated values (shape follows ``values``).
    """
    values = np.asarray(values, dtype=float)
    return interpolation_matrix(nodes, x_eval, lam) @ values


@dataclass(frozen=True)
class LGLGrid:
    """All LGL constants of one node count.

    Attributes
    ----------
    n : int
        Polynomial degree ``N`` (``N + 1`` nodes).
    tau : numpy.ndarray, shape (N + 1,)
        Nodes on ``[-1, 1]``.
    weights : numpy.ndarray, shape (N + 1,)
        Quadrature weights.
    bary : numpy.ndarray, shape (N + 1,)
        Barycentric weights.
    D : numpy.ndarray, shape (N + 1, N + 1)
        Differentiation matrix (d/dtau).
    """

    n: int
    tau: np.ndarray
    weights: np.ndarray
    bary: np.ndarray
    D: np.ndarray

    def interpolate(self, values: np.ndarray, tau_eval: np.ndarray) -> np.ndarray:
        """Interpolate nodal ``values`` (shape (N + 1,) or (N + 1, m)) to ``tau_eval``.

        Parameters
        ----------
        values : numpy.ndarray, shape (N + 1,) or (N + 1, m)
            Nodal values.
        tau_eval : numpy.ndarray, shape (K,)
            Points in ``[-1, 1]``.

        Returns
        -------
        numpy.ndarray, shape (K,) or (K, m)
        """
        return barycentric_interpolate(self.tau, values, tau_eval, self.bary)


def lgl(n: int) -> LGLGrid:
    """Build the LGL grid of degree ``n``.

    Parameters
    ----------
    n : int
        Polynomial degree ``N`` (``N + 1`` nodes).

    Returns
    -------
    LGLGrid
    """
    tau = lgl_nodes(n)
    bary = lgl_barycentric_weights(tau)
    return LGLGrid(n=int(n), tau=tau, weights=lgl_weights(tau), bary=bary,
                   D=lgl_diff_matrix(tau, bary))
