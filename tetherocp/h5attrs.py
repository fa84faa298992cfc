"""What every HDF5 file of the package says about itself: units, columns and the frame.

Every dataset carries a ``unit`` attribute (``"1"`` for a dimensionless number, ``"count"``
for counts and indices, ``"text"`` for strings), and every dataset of two or more
dimensions a ``columns`` attribute naming its last axis (state names, ``x_m`` … ``z_m``,
measurement rows ``tension_x_N`` … ``gps_z_m``), with ``rows`` or ``axes`` where the other
axes are not samples in time. Every file states its coordinate frame in the root attribute
``frame`` (:data:`FRAME`). The writers of each file kind call :func:`label` and
:func:`mark_frame`; the tests walk each kind and refuse a dataset without them.
"""

from __future__ import annotations

from collections.abc import Sequence

__all__ = ["COUNT", "DIMENSIONLESS", "FRAME", "TEXT", "XYZ_M", "label", "mark_frame",
           "state_unit", "state_units", "unit_of_name"]

#: The coordinate frame of every position, velocity and angle the package stores.
FRAME = ("orbital (Hill) frame at the main satellite, which is on a circular orbit: x radial "
         "(outward, along the local vertical), y along-track, z along the orbit normal; the "
         "independent variable is the true anomaly nu = omega t (rad); angles: theta "
         "in-plane (about z), phi out-of-plane, a segment along (cos theta cos phi, "
         "sin theta cos phi, sin phi)")

#: ``unit`` of a dimensionless number.
DIMENSIONLESS = "1"
#: ``unit`` of a count or an index.
COUNT = "count"
#: ``unit`` of a string dataset.
TEXT = "text"
#: ``columns`` of a position in the frame.
XYZ_M = ["x_m", "y_m", "z_m"]


def state_units(state_names: Sequence[str], squared: bool = False) -> list[str]:
    """The unit of each state: ``rad`` for the angles, ``rad per unit true anomaly`` (rad)
    for their rates (d/dν); squared for variances.

    Parameters
    ----------
    state_names : sequence of str
        A model's :attr:`~tetherocp.models.TetherModel.state_names`.
    squared : bool
        Units of variances (covariance diagonals) instead.

    Returns
    -------
    list of str
        One unit per state, in the order of ``state_names``.
    """
    units = ["rad per unit true anomaly" if name.endswith("_rate") else "rad"
             for name in state_names]
    return [f"({u})^2" if squared and " " in u else (f"{u}^2" if squared else u)
            for u in units]


def state_unit(squared: bool = False) -> str:
    """The ``unit`` of a state matrix, whose ``column_units`` say it per column.

    Parameters
    ----------
    squared : bool
        The unit of a matrix of variances instead.

    Returns
    -------
    str
        The matrix's ``unit`` attribute text.
    """
    if squared:
        return "rad^2 (angles), (rad per unit true anomaly)^2 (rates): see column_units"
    return "rad (angles), rad per unit true anomaly (rates): see column_units"


#: Units named by the ends of key and metric names (``tension_std_N``, ``tip_error_mean_m``).
_SUFFIX_UNITS = (("_m3_s2", "m^3/s^2"), ("_T_m3", "T m^3"), ("_deg", "deg"), ("_rad", "rad"),
                 ("_kg", "kg"), ("_A", "A"), ("_N", "N"), ("_m", "m"), ("_seconds", "s"),
                 ("_s", "s"), ("_orbits", "orbits"), ("_eps", DIMENSIONLESS))


def unit_of_name(name: str, default: str = DIMENSIONLESS) -> str:
    """The unit a settings key or metric name ends with (``orbit.inclination_deg``: deg,
    ``sensors.tension_std_N``: N, ``current.mean_eps``: 1), else ``default``.

    Parameters
    ----------
    name : str
        A key (``"table.key"``) or metric name.
    default : str
        The unit of a name without a unit suffix.

    Returns
    -------
    str
        The unit (``"deg"``, ``"N"``, ``"1"`` …).
    """
    for suffix, unit in _SUFFIX_UNITS:
        if name.endswith(suffix):
            return unit
    return default


def label(ds, unit: str, columns: Sequence[str] | None = None, **extra):
    """Attach ``unit`` (and ``columns``, and any further attributes) to a dataset.

    Parameters
    ----------
    ds : h5py.Dataset
        The dataset.
    unit : str
        Its unit (:data:`DIMENSIONLESS`, :data:`COUNT`, :data:`TEXT` or a physical unit).
    columns : sequence of str, optional
        Names along its last axis; required in spirit for two or more dimensions.
    **extra
        Further attributes (``rows``, ``axes``, ``column_units``, ``note``).

    Returns
    -------
    h5py.Dataset
        ``ds``.
    """
    ds.attrs["unit"] = unit
    if columns is not None:
        ds.attrs["columns"] = [str(c) for c in columns]
    for key, value in extra.items():
        ds.attrs[key] = list(value) if isinstance(value, tuple) else value
    return ds


def mark_frame(f) -> None:
    """State the coordinate frame in a file's root attributes (``frame``).

    Parameters
    ----------
    f : h5py.File
        A file open for writing.
    """
    f.attrs["frame"] = FRAME
