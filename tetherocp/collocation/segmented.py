"""Segmented LGL collocation of a periodic function: K segments of M LGL nodes each.

The global transcription (:mod:`tetherocp.collocation.transcription`) carries one LGL
polynomial of degree N over the whole period, so its differentiation matrix is dense: every
collocation row couples every node, and a Newton or KKT matrix built from it is dense
within each state's N nodes (its factorisation costs O((N nx)^3)). Here the period
[0, T) is cut into K equal segments, each carrying its own LGL polynomial of degree
P = M − 1 on its own M = P + 1 nodes (:func:`tetherocp.collocation.lgl.lgl` mapped onto
the segment). Row i of the differentiation matrix then touches only the nodes of node i's
segment: the matrix is block-banded with blocks of M columns, and a KKT matrix built on it
is banded with a bandwidth of about M nx.

Layout
------
* **Nodes.** N = K P intervals and N + 1 nodes ν_0 = 0 < … < ν_N = T; segment k holds
  nodes kP … (k + 1)P, ν = k T/K + (T/2K)(τ + 1) for the local LGL node τ.
* **Continuity at the joints.** Adjacent segments share their joint node (one unknown per
  joint), so the state is continuous there by construction; its derivative is not (each
  segment's polynomial has its own slope at the joint).
* **Periodicity across the last joint.** Node N is node 0 of the first segment: X_0 ≡ X_N,
  the unknowns are X_1 … X_N.
* **Collocation.** The dynamics are collocated at local nodes 1 … P of each segment (the
  segment's first node's rows are dropped, as the global transcription drops node 0's):
  N rows for N unknowns. In each segment this is the collocation method whose points are
  the LGL nodes without the left end (it is the global transcription for K = 1, with the
  very same matrix). Its order is P at the joints (the nodal polynomial of those points is
  not orthogonal to the constants, so there is no superconvergence) and it is exact for
  polynomial solutions of degree ≤ P on each segment: K segments of degree P are accurate
  when P is large enough to resolve the solution on one segment, like the global
  polynomial of degree N over the period.
* **Quadrature.** The mean over the period is the sum of the segments' LGL quadratures,
  exact for piecewise polynomials of degree ≤ 2P − 1; the joint weights add up.

Everything here is plain NumPy/SciPy (numeric constants of a transcription, built once per
(K, P) and handed to CasADi), with no model: the caller collocates its own right-hand side.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sps

from tetherocp.collocation.lgl import LGLGrid, interpolation_matrix, lgl

__all__ = ["SegmentedLGL", "segmented_lgl"]


@dataclass(frozen=True)
class SegmentedLGL:
    """K equal segments of degree-P LGL polynomials over one period.

    Attributes
    ----------
    segments : int
        K.
    degree : int
        P, the polynomial degree of each segment (M = P + 1 nodes per segment).
    period : float
        T, in the unit of the independent variable (rad of true anomaly for the orbits).
    local : LGLGrid
        The degree-P LGL nodes, weights and differentiation matrix on [−1, 1].
    nu : numpy.ndarray, shape (N + 1,)
        The nodes over the period, ν_0 = 0 and ν_N = T; joints at multiples of T/K.
    """

    segments: int
    degree: int
    period: float
    local: LGLGrid = field(repr=False)
    nu: np.ndarray = field(repr=False)

    @property
    def nodes(self) -> int:
        """N = K P, the number of unknown nodes (X_1 … X_N; X_0 ≡ X_N)."""
        return self.segments * self.degree

    @property
    def scale(self) -> float:
        """dν/dτ on every segment, T / (2K)."""
        return self.period / (2.0 * self.segments)

    def periodic_differentiation(self) -> sps.csr_matrix:
        """d/dτ at nodes 1 … N from the unknowns X_1 … X_N, with X_0 ≡ X_N.

        Returns
        -------
        scipy.sparse.csr_matrix, shape (N, N)
            Row i − 1 is the local LGL differentiation row of node i in its segment (the
            segment whose local nodes 1 … P contain it); the column of node 0 is folded
            into that of node N. Divide by :attr:`scale` for d/dν. For K = 1 it equals
            ``D[1:, 1:]`` with ``D[1:, 0]`` added to the last column, the global
            transcription's matrix.
        """
        k_seg, p, n = self.segments, self.degree, self.nodes
        d = self.local.D[1:, :]  # local rows 1 … P, columns 0 … P
        rows, cols, vals = [], [], []
        local_rows, local_cols = np.meshgrid(np.arange(1, p + 1), np.arange(p + 1),
                                             indexing="ij")
        for k in range(k_seg):
            rows.append(k * p + local_rows - 1)
            # Global node kP + m is unknown kP + m − 1; node 0 (m = 0, k = 0) is node N.
            cols.append(np.mod(k * p + local_cols - 1, n))
            vals.append(d)
        return sps.csr_matrix((np.concatenate(vals, axis=None),
                               (np.concatenate(rows, axis=None),
                                np.concatenate(cols, axis=None))), shape=(n, n))

    def mean_weights(self) -> np.ndarray:
        """Weights of the mean over the period on the unknown nodes 1 … N.

        Returns
        -------
        numpy.ndarray, shape (N,)
            (1/T) ∫_0^T g dν ≈ Σ_i w_i g(ν_i): the segments' LGL weights times
            (T/2K)/T = 1/(2K), a joint's two weights added (node 0's to node N's). They sum
            to 1; exact for piecewise polynomials of degree ≤ 2P − 1.
        """
        p, n = self.degree, self.nodes
        w = np.zeros(n)
        for k in range(self.segments):
            np.add.at(w, np.mod(k * p + np.arange(p + 1) - 1, n), self.local.weights)
        return w / (2.0 * self.segments)

    def interpolation_matrix(self, nu_eval) -> sps.csr_matrix:
        """Matrix of the piecewise polynomial from the N + 1 nodes to ``nu_eval``.

        Parameters
        ----------
        nu_eval : array_like, shape (Q,)
            Points in the unit of :attr:`nu`, wrapped into one period. A point on a joint
            takes the joint's value (both segments' polynomials pass through it).

        Returns
        -------
        scipy.sparse.csr_matrix, shape (Q, N + 1)
            ``E @ values`` interpolates values given at all N + 1 nodes (node 0 and N
            both present; their rows are equal for a periodic function).
        """
        nu_eval = np.mod(np.atleast_1d(np.asarray(nu_eval, dtype=float)), self.period)
        width = self.period / self.segments
        seg = np.minimum((nu_eval // width).astype(int), self.segments - 1)
        tau = 2.0 * (nu_eval - seg * width) / width - 1.0
        p = self.degree
        rows, cols, vals = [], [], []
        for k in np.unique(seg):
            at = np.flatnonzero(seg == k)
            e = interpolation_matrix(self.local.tau, np.clip(tau[at], -1.0, 1.0),
                                     self.local.bary)
            rows.append(np.repeat(at, p + 1))
            cols.append(np.tile(k * p + np.arange(p + 1), at.size))
            vals.append(e.ravel())
        if not rows:
            return sps.csr_matrix((0, self.nodes + 1))
        return sps.csr_matrix((np.concatenate(vals), (np.concatenate(rows),
                                                      np.concatenate(cols))),
                              shape=(nu_eval.size, self.nodes + 1))

    def interpolate(self, values, nu_eval) -> np.ndarray:
        """Values at ``nu_eval`` of the piecewise polynomial through nodal ``values``.

        Parameters
        ----------
        values : array_like, shape (N + 1,) or (N + 1, m)
            Values at the N + 1 nodes.
        nu_eval : array_like, shape (Q,)
            Points, wrapped into one period.

        Returns
        -------
        numpy.ndarray, shape (Q,) or (Q, m)
        """
        return self.interpolation_matrix(nu_eval) @ np.asarray(values, dtype=float)


def segmented_lgl(nodes: int, segments: int, period: float = 2.0 * np.pi) -> SegmentedLGL:
    """Build K equal LGL segments with N = ``nodes`` intervals in all.

    Parameters
    ----------
    nodes : int
        N; must be a multiple of ``segments``.
    segments : int
        K ≥ 1; each segment has degree P = N / K ≥ 2.
    period : float
        T (default 2π).

    Returns
    -------
    SegmentedLGL

    Raises
    ------
    ValueError
        If K does not divide N or P < 2 (a segment needs an interior node).
    """
    nodes, segments = int(nodes), int(segments)
    if segments < 1 or nodes % segments:
        raise ValueError(f"segments = {segments} must be a divisor of nodes = {nodes}")
    p = nodes // segments
    if p < 2:
        raise ValueError(f"{segments} segments of {nodes} nodes have degree {p}; each segment "
                         "needs degree >= 2")
    local = lgl(p)
    width = period / segments
    # For K = 1 this is exactly the global transcription's ν = π (τ + 1) (T = 2π).
    half = width / 2.0
    nu = np.concatenate([k * width + half * (local.tau[:-1] + 1.0) for k in range(segments)]
                        + [[period]])
    return SegmentedLGL(segments=segments, degree=p, period=float(period), local=local, nu=nu)
