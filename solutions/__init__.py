"""Reference orbits (HDF5) shipped with tetherocp (package data, no code).

Installed as ``tetherocp.solutions``; regenerated from ``problems/`` by ``make solutions``.
See :mod:`tetherocp.data` for how a shipped name resolves.
"""
