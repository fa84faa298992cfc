"""What the optimiser found beside its orbit, and the optimum's file.

:class:`OptimalOrbit` is a :class:`~tetherocp.periodic.orbit.PeriodicOrbit` whose problem
carries the optimal law, with its :class:`Optimum` (objective, active constraints, NLP
multipliers). Its file is an orbit file (schema ``tetherocp.orbit/1``, docs/formats.rst),
written by the orbit's own writer (:func:`tetherocp.periodic.orbit.orbit_file`), plus an
``/optimum`` group: :func:`save_optimum` writes it, :func:`load_optimum` reads it back.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tetherocp.data import resolve
from tetherocp.h5attrs import COUNT, TEXT, label
from tetherocp.io import FileFormatError, open_h5, read_array
from tetherocp.periodic.orbit import PeriodicOrbit, load, orbit_file

__all__ = ["OptimalOrbit", "Optimum", "load_optimum", "save_optimum"]


@dataclass
class Optimum:
    """What the optimiser found, beside the orbit.

    Attributes
    ----------
    objective : str
        ``"drag"``, ``"thrust"`` or ``"libration"``.
    objective_value : float
        Mean drag −F̄_y (N), mean thrust F̄_y (N) or the amplitude (deg), by objective.
    mean_force_N : float
        F̄_y, the orbit-averaged along-track force, N (negative: deorbit).
    mean_current_A : float
        (1/2π) ∫ I dν, A.
    parametrization : str
        ``"fourier"`` or ``"nodes"``.
    harmonics : int
        K of the stored law.
    current_table : str
        The optimal law as a problem file's ``[current]`` table (TOML).
    force_N : numpy.ndarray, shape (N + 1, 3)
        Electrodynamic force on the system at the nodes, N.
    constraints : list of dict
        The active constraints: ``name``, ``node`` (the NLP's node, of ``nlp_nu``; −1 for a
        scalar one), ``bound``
        (``"lower"``/``"upper"``/``"equality"``), ``value``, ``limit`` and ``multiplier``
        (the KKT multiplier in the sign convention that makes an inequality's ≥ 0).
    lam_g : numpy.ndarray
        IPOPT's constraint multipliers (CasADi's sign: > 0 at an upper bound).
    lam_x : numpy.ndarray
        Multipliers of the unknowns' simple bounds.
    g_names : list of str
        The constraint group of each entry of ``lam_g``.
    status : str
        IPOPT's return status.
    iterations : int
        IPOPT iterations.
    solve_seconds : float
        Wall time of the NLP (build and solve), s.
    source_text : str
        The problem text as given (with the law it started from).
    segments : int
        K, the LGL segments of the NLP's transcription (1: the orbit's own global nodes).
    nlp_nu : numpy.ndarray, shape (N + 1,)
        The NLP's nodes, rad: the orbit's nodes for K = 1, the segments' nodes otherwise.
        The ``node`` of a constraint row counts these.
    nlp_residual : float
        Largest dynamics residual of the NLP at its own nodes (per unit of the segments'
        τ, i.e. of the orbit's for K = 1).
    """

    objective: str
    objective_value: float
    mean_force_N: float
    mean_current_A: float
    parametrization: str
    harmonics: int
    current_table: str
    force_N: np.ndarray
    constraints: list = field(default_factory=list)
    lam_g: np.ndarray = field(default_factory=lambda: np.zeros(0))
    lam_x: np.ndarray = field(default_factory=lambda: np.zeros(0))
    g_names: list = field(default_factory=list)
    status: str = ""
    iterations: int = 0
    solve_seconds: float = 0.0
    source_text: str = ""
    segments: int = 1
    nlp_nu: np.ndarray = field(default_factory=lambda: np.zeros(0))
    nlp_residual: float = 0.0


@dataclass
class OptimalOrbit(PeriodicOrbit):
    """A periodic orbit whose problem carries the optimal ``fourier`` law, with the optimum.

    The fields of :class:`~tetherocp.periodic.orbit.PeriodicOrbit`, then ``optimum``.

    Attributes
    ----------
    problem : Problem
        The problem with the optimal law as its ``[current]`` table.
    nu : numpy.ndarray, shape (N + 1,)
        True anomaly at the orbit's global LGL nodes, rad (also for ``segments`` > 1,
        whose optimum is evaluated there).
    tau : numpy.ndarray, shape (N + 1,)
        Those LGL nodes on [−1, 1] (nondimensional), ν = π (τ + 1).
    x : numpy.ndarray, shape (N + 1, nx)
        States at the nodes in the models' order ``[q; q']``: angles in rad, their rates
        in rad per unit ν; x[0] = x[N].
    current : numpy.ndarray, shape (N + 1,)
        Optimal control at the nodes, in the model's unit (the dimensionless ε̄ for the
        dumbbell, A for the flexible tether).
    status : str
        IPOPT's return status (e.g. ``"Solve_Succeeded"``).
    iterations : int
        IPOPT iterations.
    solve_seconds : float
        Wall time of the NLP (build and solve), s.
    max_residual : float
        Largest residual of the global collocation at the nodes, in state units per unit
        τ; for ``segments`` > 1 what interpolating the segments' optimum there loses (the
        NLP's own residual is ``optimum.nlp_residual``).
    solver : str
        ``"ipopt"``.
    stability : dict of str to Stability
        Floquet stability by method (the ``stability`` methods of
        :func:`~tetherocp.periodic.optimal.optimize`, ``"collocation"`` first when
        present); empty when none was asked for.
    collocation_segments : int
        K of the NLP's transcription, ``[optimize] segments`` (1: the global polynomial).
    optimum : Optimum or None
        The objective, active constraints and multipliers.
    """

    optimum: Optimum | None = None

    def save(self, path: str | Path) -> Path:
        """Write the orbit and its optimum to ``path`` atomically.

        Parameters
        ----------
        path : str or pathlib.Path
            Output HDF5 file (:func:`save_optimum`).

        Returns
        -------
        pathlib.Path
            The file written.
        """
        return save_optimum(self, path)


def save_optimum(orbit: OptimalOrbit, path: str | Path) -> Path:
    """Write an :class:`OptimalOrbit` atomically: the orbit schema plus ``/optimum``.

    Parameters
    ----------
    orbit : OptimalOrbit
        The optimal orbit.
    path : str or pathlib.Path
        Output HDF5 file.

    Returns
    -------
    pathlib.Path
        The file written.
    """
    path = Path(path)
    opt = orbit.optimum
    with orbit_file(orbit, path) as f:
        g = f.create_group("optimum")
        for key in ("objective", "parametrization", "current_table", "status", "source_text"):
            g.attrs[key] = getattr(opt, key)
        g.attrs["objective_unit"] = "deg" if opt.objective == "libration" else "N"
        for key in ("objective_value", "mean_force_N", "mean_current_A", "solve_seconds",
                    "nlp_residual"):
            g.attrs[key] = float(getattr(opt, key))
        for key in ("harmonics", "iterations", "segments"):
            g.attrs[key] = int(getattr(opt, key))
        current = "1 (eps)" if orbit.problem.kind == "dumbbell" else "A"
        # Constraint rows are in their group's own unit: rad for the tip-line angles, the
        # current's unit for limits and means, m^2 for the squared midpoint deflection, N
        # for the drag, rad per unit nu for the dynamics residuals.
        own = (f"each row in its constraint's unit (rad: angles; {current}: current; m^2: "
               "squared midpoint deflection; N: drag; rad per unit true anomaly: dynamics)")
        per = ("objective per unit of the constraint: the objective is scaled by the "
               "vertical tether's force at I_max (see tetherocp/periodic/optimal/nlp.py)")
        label(g.create_dataset("nlp_nu", data=opt.nlp_nu), "rad",
              note="true anomaly of the NLP's nodes")
        label(g.create_dataset("force_N", data=opt.force_N), "N", ["F_x_N", "F_y_N", "F_z_N"],
              note="electrodynamic force on the system at the orbit's nodes")
        label(g.create_dataset("lam_g", data=opt.lam_g), per,
              note="IPOPT's constraint multipliers, one per row of g_names")
        label(g.create_dataset("lam_x", data=opt.lam_x), per,
              note="IPOPT's bound multipliers of the unknowns")
        label(g.create_dataset("g_names", data=np.array(opt.g_names, dtype=h5_str())), TEXT,
              note="the constraint group of each row")
        act = g.create_group("active")
        rows = opt.constraints
        label(act.create_dataset("name", data=np.array([r["name"] for r in rows],
                                                       dtype=h5_str())), TEXT)
        label(act.create_dataset("bound", data=np.array([r["bound"] for r in rows],
                                                        dtype=h5_str())), TEXT,
              note="upper, lower or equality")
        label(act.create_dataset("node", data=np.array([r["node"] for r in rows], dtype=int)),
              COUNT, note="NLP node index (1 ... N), -1 for a constraint on the whole orbit")
        for key in ("value", "limit"):
            label(act.create_dataset(key, data=np.array([r[key] for r in rows], dtype=float)),
                  own)
        label(act.create_dataset("multiplier", data=np.array([r["multiplier"] for r in rows],
                                                             dtype=float)), per,
              note=">= 0 at a valid optimum")
    return path


def h5_str():
    """The HDF5 variable-length UTF-8 string type."""
    import h5py

    return h5py.string_dtype()


def load_optimum(path: str | Path) -> OptimalOrbit:
    """Read an orbit file written by :func:`save_optimum`.

    Parameters
    ----------
    path : str or pathlib.Path
        The HDF5 file, or the name of a shipped one (``"optimal_dumbbell_fig8"``).

    Returns
    -------
    OptimalOrbit
        The orbit, its problem and stored stability, with its :class:`Optimum` read from
        ``/optimum``.

    Raises
    ------
    FileFormatError
        If it is no orbit file or has no valid ``/optimum`` group.
    """
    path = resolve(path, "orbit")
    orbit = load(path)
    with open_h5(path, "tetherocp.orbit") as f:
        if "optimum" not in f:
            raise FileFormatError(f"{path}: no /optimum group (not written by 'tetherocp "
                                  "optimize')")
        g = f["optimum"]
        m = orbit.nodes

        def text(key):
            v = g.attrs.get(key, "")
            return v.decode() if isinstance(v, bytes) else str(v)

        def strings(group, key):
            return [s.decode() if isinstance(s, bytes) else str(s) for s in group[key][()]]

        act = g["active"]
        names = strings(act, "name")
        k = len(names)
        bounds = strings(act, "bound")
        cols = {key: read_array(act, key, path, (k,), "fiu") for key in
                ("node", "value", "limit", "multiplier")}
        rows = [{"name": names[i], "node": int(cols["node"][i]), "bound": bounds[i],
                 "value": float(cols["value"][i]), "limit": float(cols["limit"][i]),
                 "multiplier": float(cols["multiplier"][i])} for i in range(k)]
        optimum = Optimum(
            objective=text("objective"), objective_value=float(g.attrs["objective_value"]),
            mean_force_N=float(g.attrs["mean_force_N"]),
            mean_current_A=float(g.attrs["mean_current_A"]),
            parametrization=text("parametrization"), harmonics=int(g.attrs["harmonics"]),
            current_table=text("current_table"),
            force_N=read_array(g, "force_N", path, (m, 3), "f", finite=True),
            constraints=rows, lam_g=read_array(g, "lam_g", path, None, "f"),
            lam_x=read_array(g, "lam_x", path, None, "f"), g_names=strings(g, "g_names"),
            status=text("status"), iterations=int(g.attrs["iterations"]),
            solve_seconds=float(g.attrs["solve_seconds"]), source_text=text("source_text"),
            # Files written before segmented transcriptions: the orbit's own nodes.
            segments=int(g.attrs.get("segments", 1)),
            nlp_nu=(read_array(g, "nlp_nu", path, (m,), "f", finite=True) if "nlp_nu" in g
                    else orbit.nu.copy()),
            nlp_residual=float(g.attrs.get("nlp_residual", orbit.max_residual)),
        )
    fields = {k: getattr(orbit, k) for k in PeriodicOrbit.__dataclass_fields__}
    # Files written before the orbit group said it: the optimum's own record.
    fields["collocation_segments"] = optimum.segments
    return OptimalOrbit(**fields, optimum=optimum)
