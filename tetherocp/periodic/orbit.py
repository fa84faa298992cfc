"""Periodic libration orbits of a problem: solve, check stability, store and load.

``solve(problem)`` finds the 2π-periodic orbit of the problem's forced model by LGL
collocation (:mod:`tetherocp.collocation`), computes its monodromy matrix from the
collocated variational equation and, independently, by integrating the variational
equations along the orbit, and returns a :class:`PeriodicOrbit`. ``save``/``load`` keep it
in a self-describing HDF5 file (docs/formats.rst).
"""

from __future__ import annotations

import contextlib
import functools
import time
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import h5py
import numpy as np

from tetherocp import progress
from tetherocp.collocation.floquet import floquet_multipliers, monodromy_by_integration
from tetherocp.collocation.lgl import lgl
from tetherocp.collocation.segmented import segmented_lgl
from tetherocp.collocation.start import solve_from_rest
from tetherocp.collocation.transcription import CollocationResult, PeriodicCollocation
from tetherocp.constants import NODES_RANGE
from tetherocp.data import resolve
from tetherocp.h5attrs import DIMENSIONLESS, label, mark_frame, state_unit, state_units
from tetherocp.io import FileFormatError, atomic_h5, ipopt_version, open_h5, read_array
from tetherocp.periodic.family import (
    CURRENT_ENTRIES,
    family_parameters,
    family_rhs,
    structure_key,
)
from tetherocp.problem import Problem, ProblemError, parse_problem

ORBIT_SCHEMA = "tetherocp.orbit/1"
PERIOD = 2.0 * np.pi

_COLLOCATIONS: dict[tuple, PeriodicCollocation] = {}


class SolveError(RuntimeError):
    """The periodic-orbit solver did not converge."""


@dataclass
class Stability:
    """Monodromy matrix and Floquet multipliers of an orbit by one method.

    Attributes
    ----------
    method : str
        ``"collocation"`` (variational equation on the orbit's nodes) or
        ``"integration"`` (variational equations integrated at rtol = atol = 1e-12).
    monodromy : numpy.ndarray
        Φ(2π), shape (nx, nx).
    multipliers : numpy.ndarray
        Eigenvalues of Φ(2π), complex, sorted by decreasing modulus.
    seconds : float
        Wall time of the computation, s.
    """

    method: str
    monodromy: np.ndarray
    multipliers: np.ndarray
    seconds: float = 0.0

    @property
    def max_modulus(self) -> float:
        """Largest ``|μ|``: the orbit is unstable when it exceeds 1."""
        return float(np.max(np.abs(self.multipliers)))


@dataclass
class PeriodicOrbit:
    """A 2π-periodic orbit at the LGL nodes.

    Attributes
    ----------
    problem : Problem
        The problem it solves.
    nu : numpy.ndarray
        True anomaly at the N+1 nodes, rad.
    tau : numpy.ndarray
        LGL nodes on [−1, 1].
    x : numpy.ndarray
        States at the nodes, shape (N+1, nx), in the models' order; x[0] = x[N].
    current : numpy.ndarray
        Control at the nodes (ε̄ for the dumbbell, A for the flexible tether).
    status : str
        Solver status (e.g. ``"Solve_Succeeded"``).
    iterations : int
        Solver iterations, summed over the grids and attempts of the solve.
    solve_seconds : float
        Wall time of the solve, s.
    max_residual : float
        Largest collocation residual left by the solver.
    solver : str
        ``"ipopt"`` or ``"newton"``.
    stability : dict of str to Stability
        By method; ``"collocation"`` first when present.
    collocation_segments : int
        K of the transcription it was solved on: 1 for the global polynomial, else K LGL
        segments whose piecewise polynomial was evaluated at these global nodes (not the
        tether's segments).
    """

    problem: Problem
    nu: np.ndarray
    tau: np.ndarray
    x: np.ndarray
    current: np.ndarray
    status: str
    iterations: int
    solve_seconds: float
    max_residual: float
    solver: str = "ipopt"
    stability: dict[str, Stability] = field(default_factory=dict)
    collocation_segments: int = 1

    @property
    def nodes(self) -> int:
        """N + 1, the number of LGL nodes."""
        return int(self.nu.size)

    @property
    def success(self) -> bool:
        """Whether the solver reported convergence."""
        return self.status in ("Solve_Succeeded", "Solved_To_Acceptable_Level")

    @property
    def multipliers(self) -> np.ndarray:
        """Floquet multipliers of the first stored method."""
        return next(iter(self.stability.values())).multipliers

    @property
    def max_multiplier(self) -> float:
        """Largest ``|μ|`` of the first stored method."""
        return next(iter(self.stability.values())).max_modulus

    def interpolate(self, nu) -> np.ndarray:
        """States at arbitrary ν (wrapped into one period) by barycentric interpolation.

        Parameters
        ----------
        nu : float or array_like, shape (K,)
            True anomaly, rad; wrapped into [0, 2π).

        Returns
        -------
        numpy.ndarray
            Shape (K, nx).
        """
        from tetherocp.collocation.lgl import barycentric_interpolate

        nu = np.mod(np.atleast_1d(np.asarray(nu, dtype=float)), PERIOD)
        return barycentric_interpolate(self.tau, self.x, nu / np.pi - 1.0, self._weights)

    @functools.cached_property
    def _weights(self) -> np.ndarray:
        """Barycentric weights of the nodes, computed once: a run interpolating the orbit
        chunk by chunk would otherwise recompute them (O(N²)) at every chunk."""
        from tetherocp.collocation.lgl import barycentric_weights

        return barycentric_weights(self.tau)

    def amplitudes_deg(self) -> dict[str, float]:
        """Peak in-plane and out-of-plane libration angles of the tip line, deg.

        Returns
        -------
        dict of str to float
            ``in_plane_deg`` and ``out_of_plane_deg``: the largest ``|θ|`` and ``|φ|`` of the
            tip line over the nodes, deg.
        """
        model = self.problem.model
        lib = np.asarray(model.libration.map(self.nodes)(self.x.T)).T
        return {
            "in_plane_deg": float(np.degrees(np.max(np.abs(lib[:, 0])))),
            "out_of_plane_deg": float(np.degrees(np.max(np.abs(lib[:, 1])))),
        }

    def periodicity_error(self, rtol: float = 1e-12) -> float:
        """Max ``|x(2π) − x(0)|`` after integrating one period from x(0) at ``rtol``.

        Parameters
        ----------
        rtol : float
            Relative and absolute tolerance of the integration (CVODES).

        Returns
        -------
        float
            The max-norm of the closure error, in the states' units (rad, rad per unit ν).
        """
        from tetherocp.models import propagate

        model = self.problem.model
        xs = propagate(model.rhs, self.x[0], [0.0, PERIOD], self.problem.current.function,
                       rtol=rtol, atol=rtol)
        return float(np.max(np.abs(xs[-1] - self.x[0])))

    def save(self, path: str | Path) -> Path:
        """Write the orbit to ``path`` atomically (the orbit format of docs/formats.rst).

        Parameters
        ----------
        path : str or pathlib.Path
            Output HDF5 file.

        Returns
        -------
        pathlib.Path
            ``path``.
        """
        return save(self, path)


def collocation_for(problem: Problem, nodes: int, solver: str | None = None,
                    collocation_segments: int = 1) -> PeriodicCollocation:
    """The (cached) collocation NLP for the problem's model structure and node count.

    Parameters that vary within a family — current mean and amplitude, inclination,
    perigee — are NLP parameters, so re-solving them never rebuilds it.

    Parameters
    ----------
    problem : Problem
        The problem (its model structure: kind and segments).
    nodes : int
        Polynomial degree N.
    solver : {"newton", "ipopt"}, optional
        Back end (default: that of :class:`~tetherocp.collocation.PeriodicCollocation`).
    collocation_segments : int, optional
        K equal LGL segments of degree N / K (1: the global polynomial).

    Returns
    -------
    PeriodicCollocation
        Built once per model structure, node count, solver and segments.
    """
    key = (structure_key(problem), int(nodes), solver, int(collocation_segments))
    if key not in _COLLOCATIONS:
        rhs = family_rhs(problem)
        kwargs = {"solver": solver} if solver else {}
        _COLLOCATIONS[key] = PeriodicCollocation(
            rhs, rhs.size1_in(0), nodes=nodes, period=PERIOD, n_param=rhs.size1_in(2),
            segments=collocation_segments, **kwargs
        )
    return _COLLOCATIONS[key]


def _guess_states(problem: Problem, colloc: PeriodicCollocation, guess) -> np.ndarray | None:
    """Guess at the collocation nodes from None, an orbit, a file, or an array."""
    nx = 4 * problem.params.segments
    nu = np.asarray(colloc.nu)
    if guess is None:
        return None
    if isinstance(guess, str | Path):
        guess = load(guess)
    if isinstance(guess, PeriodicOrbit):
        if guess.x.shape[1] != nx:
            raise ProblemError(
                f"guess orbit has {guess.x.shape[1]} states; this problem needs {nx}"
            )
        return guess.interpolate(nu)
    arr = np.asarray(guess, dtype=float)
    if arr.shape == (nx,):
        return np.tile(arr, (nu.size, 1))
    if arr.shape != (nu.size, nx):
        raise ValueError(f"guess must have shape ({nu.size}, {nx}) or ({nx},), got {arr.shape}")
    return arr


def solve(problem: Problem, nodes: int = 150, guess=None, solver: str | None = None,
          stability: tuple[str, ...] = ("collocation", "integration"),
          homotopy_steps: int = 8, collocation_segments: int = 1) -> PeriodicOrbit:
    """Find the problem's 2π-periodic orbit.

    Parameters
    ----------
    problem : Problem
        Dumbbell or flexible problem with its current law.
    nodes : int
        N, the polynomial degree; the orbit has N+1 LGL nodes (the paper used 150).
    guess : None, PeriodicOrbit, path or array, optional
        Initial guess: None starts from the equilibrium (the straight, vertical tether),
        solved first on :data:`~tetherocp.collocation.start.COARSE_NODES` nodes when
        ``nodes`` is larger (that orbit, interpolated, starts the solve on ``nodes``) and,
        if that fails, from the equilibrium on ``nodes`` itself and then by continuing the
        current from zero in ``homotopy_steps`` steps
        (:func:`~tetherocp.collocation.start.solve_from_rest`);
        a stored orbit (object or HDF5 path, interpolated to the new nodes); or states.
    solver : str, optional
        Back end of :class:`~tetherocp.collocation.PeriodicCollocation`.
    stability : tuple of str
        Monodromy methods to compute: ``"collocation"`` and/or ``"integration"``.
    homotopy_steps : int
        Steps of the current homotopy used when the direct solve fails.
    collocation_segments : int
        K: solve on K equal LGL segments of degree N / K
        (:mod:`tetherocp.collocation.segmented`), whose Newton matrix is block-banded
        (:mod:`tetherocp.collocation.condensed`), instead of the paper's single
        polynomial of degree N (1, the default). The orbit is returned, and stored, at the
        N + 1 global LGL nodes all the same: the piecewise polynomial is evaluated there,
        so files, interpolation and every consumer are those of a global solve. Each
        segment's degree must resolve the orbit on it: at N = 150 the dumbbell's 25° orbit
        on K = 5 or 6 (P = 30, 25) agrees with the global solve to 1e-13, on K = 15
        (P = 10) only to 5e-10; its 45° orbit, with larger swings, to 5e-10 on K = 5.

    Returns
    -------
    PeriodicOrbit
        The orbit at the LGL nodes, with its stability by each method of ``stability``.

    Raises
    ------
    SolveError
        If the solver does not converge (the message gives its status).
    ProblemError
        If ``nodes`` is not an integer within :data:`NODES_RANGE`, or
        ``collocation_segments`` not a divisor of it that leaves each segment a degree
        of at least 2.
    """
    lo, hi = NODES_RANGE
    if isinstance(nodes, bool) or not isinstance(nodes, int | np.integer) or not lo <= nodes <= hi:
        raise ProblemError(f"nodes = {nodes!r} is not allowed; expected an integer from {lo} to {hi}")
    k = collocation_segments
    if (isinstance(k, bool) or not isinstance(k, int | np.integer)
            or not 1 <= k <= nodes // 2 or nodes % k):
        raise ProblemError(f"collocation_segments = {k!r} is not allowed; expected a divisor "
                           f"of nodes = {nodes} from 1 to {nodes // 2} (each segment of "
                           "degree at least 2)")
    label_k = f", {k} collocation segments" if k > 1 else ""
    with progress.task(f"{problem.name}: solving the periodic orbit (N = {nodes}{label_k})"):
        orbit, colloc, p = _solve(problem, nodes, guess, solver, homotopy_steps, int(k))
    orbit.stability = compute_stability(orbit, colloc, p, stability)
    return orbit


def _solve(problem: Problem, nodes: int, guess, solver: str | None, homotopy_steps: int,
           collocation_segments: int = 1):
    """The orbit of :func:`solve` without its stability, the transcription and parameters."""
    colloc = collocation_for(problem, nodes, solver, collocation_segments)
    p = family_parameters(problem)
    x_guess = _guess_states(problem, colloc, guess)
    start = time.perf_counter()
    if x_guess is None:
        # From the equilibrium, which is the exact orbit at zero current: the homotopy
        # continues the current's entries of p from zero.
        # The coarse start stays global: its degree need not be a multiple of K.
        result, iterations = solve_from_rest(
            lambda n: colloc if n == nodes else collocation_for(problem, n, solver),
            nodes, p, CURRENT_ENTRIES, homotopy_steps)
    else:
        result = colloc.solve(x_guess, p)
        iterations = result.iterations
    if not result.success:
        raise SolveError(
            f"{problem.name}: periodic orbit not found at N = {nodes} ({result.solver}: "
            f"{result.status} after {result.iterations} iterations, residual "
            f"{result.max_residual:.2e})"
        )
    seconds = time.perf_counter() - start
    return _orbit_from(problem, result, iterations, seconds), colloc, p


def _orbit_from(problem: Problem, result: CollocationResult, iterations: int,
                seconds: float) -> PeriodicOrbit:
    law = problem.current
    nu, tau, x = result.nu, result.tau, result.x
    if result.segments > 1:
        # The piecewise polynomial at the global LGL nodes of the same degree: an orbit
        # has one layout whatever solved it. Node 0 and N are joints, held exactly.
        tau, nu, to_global = _global_nodes(nu.size - 1, result.segments)
        x = to_global @ x
    return PeriodicOrbit(
        problem=problem,
        nu=np.asarray(nu, dtype=float),
        tau=np.asarray(tau, dtype=float),
        x=np.asarray(x, dtype=float),
        current=law.values(nu),
        status=result.status,
        iterations=int(iterations),
        solve_seconds=float(seconds),
        max_residual=float(result.max_residual),
        solver=result.solver,
        collocation_segments=int(result.segments),
    )


@functools.cache
def _global_nodes(nodes: int, segments: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """LGL nodes of degree ``nodes`` (tau, nu) and the matrix from K segments' nodes to them.

    Cached: building the nodes of degree 150 costs more than a segmented Newton solve.
    The arrays are shared, so they are made read-only.
    """
    tau = lgl(nodes).tau
    nu = 0.5 * PERIOD * (tau + 1.0)
    mat = segmented_lgl(nodes, segments, PERIOD).interpolation_matrix(nu).toarray()
    for arr in (tau, nu, mat):
        arr.flags.writeable = False
    return tau, nu, mat


def compute_stability(orbit: PeriodicOrbit, colloc: PeriodicCollocation | None = None,
                      p=None, methods: tuple[str, ...] = ("collocation", "integration")
                      ) -> dict[str, Stability]:
    """Monodromy and multipliers of ``orbit`` by each of ``methods``.

    Parameters
    ----------
    orbit : PeriodicOrbit
        The solved orbit.
    colloc : PeriodicCollocation, optional
        The collocation it was solved with (default: :func:`collocation_for` its problem).
    p : array_like, optional
        The family's parameters of the orbit (default: those of its problem).
    methods : tuple of str
        ``"collocation"`` and/or ``"integration"``.

    Returns
    -------
    dict of str to Stability
        The monodromy matrix and Floquet multipliers by method.
    """
    problem = orbit.problem
    colloc = colloc or collocation_for(problem, orbit.nodes - 1)
    p = family_parameters(problem) if p is None else p
    out: dict[str, Stability] = {}
    for method in methods:
        if method not in ("collocation", "integration"):
            raise ValueError(f"unknown stability method {method!r}")
        start = time.perf_counter()
        with progress.task(f"{problem.name}: monodromy matrix by {method}"):
            if method == "collocation":
                # A segmented transcription's monodromy reads the orbit at its own nodes.
                x_nodes = orbit.x if colloc.segments == 1 else orbit.interpolate(colloc.nu)
                m = colloc.monodromy(x_nodes, p)
            else:
                m = monodromy_by_integration(colloc.rhs, orbit.x[0], p, PERIOD)
        out[method] = Stability(method, np.asarray(m), floquet_multipliers(m),
                                time.perf_counter() - start)
    return out


@contextlib.contextmanager
def orbit_file(orbit: PeriodicOrbit, path: str | Path) -> Iterator[h5py.File]:
    """An orbit file being written atomically, with its orbit and stability groups.

    The one writer of the orbit layout: :func:`save` closes it at once, other file kinds
    of the orbit schema (the optimum) add their groups before it is renamed into place.

    Parameters
    ----------
    orbit : PeriodicOrbit
        The orbit.
    path : str or pathlib.Path
        Output HDF5 file.

    Yields
    ------
    h5py.File
        The file open for writing, its orbit and stability groups written.
    """
    with atomic_h5(Path(path), ORBIT_SCHEMA, orbit.problem.text) as f:
        f.attrs["ipopt_version"] = ipopt_version()
        f.attrs["problem_name"] = orbit.problem.name
        mark_frame(f)
        write_orbit_group(f.create_group("orbit"), orbit)
        if orbit.stability:
            write_stability_group(f.create_group("stability"), orbit.stability,
                                  orbit.problem.model.state_names)
        yield f


def save(orbit: PeriodicOrbit, path: str | Path) -> Path:
    """Write ``orbit`` to an HDF5 file atomically (schema ``tetherocp.orbit/1``).

    Parameters
    ----------
    orbit : PeriodicOrbit
        The orbit.
    path : str or pathlib.Path
        Output HDF5 file.

    Returns
    -------
    pathlib.Path
        ``path``.
    """
    with orbit_file(orbit, path):
        pass
    return Path(path)


def write_orbit_group(g, orbit: PeriodicOrbit) -> None:
    """Datasets and attributes of one orbit into HDF5 group ``g``.

    Parameters
    ----------
    g : h5py.Group
        The group to write into (``/orbit``).
    orbit : PeriodicOrbit
        The orbit.
    """
    names = orbit.problem.model.state_names
    label(g.create_dataset("nu", data=orbit.nu), "rad", note="true anomaly at the LGL nodes")
    label(g.create_dataset("tau", data=orbit.tau), DIMENSIONLESS, note="LGL nodes on [-1, 1]")
    label(g.create_dataset("x", data=orbit.x), state_unit(), names,
          column_units=state_units(names), note="state at each node (rows)")
    label(g.create_dataset("current", data=orbit.current),
          "1 (eps)" if orbit.problem.kind == "dumbbell" else "A",
          note="current law at the nodes (dimensionless eps for the dumbbell)")
    g.attrs["nodes"] = orbit.nodes
    g.attrs["ipopt_status"] = orbit.status
    g.attrs["solver"] = orbit.solver
    g.attrs["iterations"] = orbit.iterations
    g.attrs["solve_seconds"] = orbit.solve_seconds
    g.attrs["max_residual"] = orbit.max_residual
    g.attrs["collocation_segments"] = orbit.collocation_segments
    g.attrs["state_names"] = list(orbit.problem.model.state_names)


def write_stability_group(g, stability: dict[str, Stability],
                          state_names: tuple[str, ...] | None = None) -> None:
    """The first method's monodromy and multipliers at the group level, each method in a
    subgroup of its own.

    Parameters
    ----------
    g : h5py.Group
        The group to write into (``/stability``).
    stability : dict of str to Stability
        Stability by method; the first is also written at the group level.
    state_names : tuple of str, optional
        Names of the monodromy's rows and columns (default: ``x0``, ``x1`` …).
    """
    first = next(iter(stability.values()))
    nx = first.monodromy.shape[0]
    names = list(state_names) if state_names is not None else [f"x{i}" for i in range(nx)]

    def write(group, s):
        # Φ(2π) maps a perturbation of x(0) to x(2π): rows are final states, columns
        # initial ones; the units of entry (i, j) are those of state i over state j.
        label(group.create_dataset("monodromy", data=s.monodromy),
              "unit of row state / unit of column state", names, rows=names,
              note="monodromy matrix: d x(2 pi) / d x(0)")
        label(group.create_dataset("multipliers", data=s.multipliers.astype(complex)),
              DIMENSIONLESS, note="Floquet multipliers (eigenvalues of the monodromy)")

    g.attrs["method"] = first.method
    write(g, first)
    for s in stability.values():
        sub = g.create_group(s.method)
        sub.attrs["method"] = s.method
        sub.attrs["seconds"] = s.seconds
        write(sub, s)
    if len(stability) > 1:
        mus = [np.sort_complex(s.multipliers) for s in stability.values()]
        g.attrs["max_multiplier_difference"] = float(np.max(np.abs(mus[0] - mus[1])))


#: Node counts a stored orbit may have: N + 1 for the degrees the solver accepts.
MIN_NODES, MAX_NODES = 3, 2001


def _attr(g, name: str, path, kind, default=None):
    """A scalar attribute of ``g`` converted to ``kind``, or ``default`` when absent."""
    if name not in g.attrs:
        if default is None:
            raise FileFormatError(f"{path}: {g.name} lacks attribute {name!r}")
        return default
    value = g.attrs[name]
    if isinstance(value, bytes):
        value = value.decode("utf-8", "replace")
    try:
        if kind is str:
            if not isinstance(value, str):
                raise TypeError(type(value).__name__)
            return value
        if np.ndim(value) != 0:
            raise TypeError("not a scalar")
        return kind(value)
    except (TypeError, ValueError) as exc:
        raise FileFormatError(f"{path}: {g.name} attribute {name!r} = {value!r} is not a "
                              f"{kind.__name__} ({exc})") from None


def read_orbit_group(g, problem: Problem, path="<file>") -> PeriodicOrbit:
    """A :class:`PeriodicOrbit` from HDF5 group ``g`` written by :func:`write_orbit_group`.

    Every member is checked against ``problem`` before it is read: nodes ``nu`` and
    ``tau`` (M,) with 3 <= M <= 2001, ``tau`` strictly increasing from -1 to 1 (the
    interpolation divides by node differences), states ``x`` (M, 4 n) and ``current``
    (M,), all finite.

    Parameters
    ----------
    g : h5py.Group
        The ``/orbit`` group.
    problem : Problem
        The file's problem, which fixes the state dimension.
    path : str or pathlib.Path
        The file (for messages).

    Returns
    -------
    PeriodicOrbit
        The orbit, without stability.

    Raises
    ------
    FileFormatError
        Naming the member that is missing, of the wrong shape or not finite.
    """
    if not isinstance(g, h5py.Group):
        raise FileFormatError(f"{path}: /orbit is not a group")
    nx = 4 * problem.params.segments
    tau_ds = g.get("tau")
    m = tau_ds.shape[0] if isinstance(tau_ds, h5py.Dataset) and tau_ds.ndim == 1 else None
    if m is None or not MIN_NODES <= m <= MAX_NODES:
        raise FileFormatError(f"{path}: /orbit/tau must be 1-d with {MIN_NODES} to "
                              f"{MAX_NODES} nodes")
    tau = read_array(g, "tau", path, (m,), "f", finite=True)
    if not (np.all(np.diff(tau) > 0) and abs(tau[0] + 1) < 1e-9 and abs(tau[-1] - 1) < 1e-9):
        raise FileFormatError(f"{path}: /orbit/tau is not a set of nodes increasing from -1 "
                              "to 1")
    nu = read_array(g, "nu", path, (m,), "f", finite=True)
    x = read_array(g, "x", path, (m, nx), "f", finite=True)
    current = read_array(g, "current", path, (m,), "fiu", finite=True)
    return PeriodicOrbit(
        problem=problem,
        nu=np.asarray(nu, dtype=float),
        tau=np.asarray(tau, dtype=float),
        x=np.asarray(x, dtype=float),
        current=np.asarray(current, dtype=float),
        status=_attr(g, "ipopt_status", path, str),
        iterations=_attr(g, "iterations", path, int),
        solve_seconds=_attr(g, "solve_seconds", path, float),
        max_residual=_attr(g, "max_residual", path, float, np.nan),
        solver=_attr(g, "solver", path, str, "ipopt"),
        collocation_segments=_attr(g, "collocation_segments", path, int, 1),
    )


def read_stability_group(g, nx: int | None = None, path="<file>") -> dict[str, Stability]:
    """Stability by method from HDF5 group ``g``.

    With ``nx``, each method's ``monodromy`` must be (nx, nx) and ``multipliers`` (nx,),
    both finite; otherwise only square, matching shapes are required.

    Parameters
    ----------
    g : h5py.Group
        The ``/stability`` group.
    nx : int, optional
        The state dimension the matrices must have.
    path : str or pathlib.Path
        The file (for messages).

    Returns
    -------
    dict of str to Stability
        Stability by method, the group's own first method first.

    Raises
    ------
    FileFormatError
        Naming the member that does not fit.
    """
    if not isinstance(g, h5py.Group):
        raise FileFormatError(f"{path}: /stability is not a group")
    out = {}
    for name in g:
        sub = g.get(name)
        if isinstance(sub, h5py.Group):
            mono = read_array(sub, "monodromy", path, (nx, nx) if nx else None, "f", True)
            if mono.ndim != 2 or mono.shape[0] != mono.shape[1]:
                raise FileFormatError(f"{path}: {sub.name}/monodromy is not square")
            mus = read_array(sub, "multipliers", path, (mono.shape[0],), "fc", True)
            out[name] = Stability(_attr(sub, "method", path, str), mono, mus,
                                  _attr(sub, "seconds", path, float, 0.0))
    first = str(g.attrs.get("method", ""))
    if first in out:
        out = {first: out.pop(first), **out}
    return out


def load(path: str | Path) -> PeriodicOrbit:
    """Read an orbit file written by :func:`save`.

    Parameters
    ----------
    path : str or pathlib.Path
        An orbit file, or the name of a shipped reference orbit (``"flexible_n8_fig9"``,
        see ``tetherocp problems``); a path that exists wins.

    Returns
    -------
    PeriodicOrbit
        The orbit with its problem and stability.

    Raises
    ------
    FileFormatError
        If the file is not a tetherocp orbit file, lacks a member, or holds arrays that
        do not fit its problem (shapes, node set) or are not finite. Everything is checked
        before the arrays are used, so a damaged orbit is never shown, plotted or tracked.
    """
    path = resolve(path, "orbit")
    with open_h5(path, "tetherocp.orbit") as f:
        try:
            text = f.attrs.get("problem")
            if isinstance(text, bytes):
                text = text.decode("utf-8", "replace")
            if not isinstance(text, str):
                raise FileFormatError(f"{path}: no problem text (root attribute 'problem')")
            problem = parse_problem(text, source=f"{path}:problem")
            name = f.attrs.get("problem_name", "")
            if isinstance(name, str) and name and not problem.name:
                problem = replace(problem, name=name)
            if "orbit" not in f:
                raise FileFormatError(f"{path}: incomplete orbit file (no /orbit group)")
            orbit = read_orbit_group(f["orbit"], problem, path)
            if "stability" in f:
                orbit.stability = read_stability_group(f["stability"], orbit.x.shape[1], path)
        except (KeyError, ProblemError) as exc:
            raise FileFormatError(f"{path}: incomplete orbit file ({exc})") from None
    return orbit
