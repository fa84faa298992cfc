"""Problem, scenario and sweep files shipped with tetherocp (package data, no code).

Installed as ``tetherocp.problems``; see :mod:`tetherocp.data` for how a shipped name
resolves.
"""
