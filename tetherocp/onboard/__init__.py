"""The onboard step and the standalone C export, built from an experiment.

:mod:`tetherocp.onboard.step` makes one ``casadi.Function`` of a whole onboard step (filter
update, controller, filter predict) and :mod:`tetherocp.onboard.export` writes it with the
models as standalone C99 (the ``tetherocp codegen --onboard`` command,
:mod:`tetherocp.cli.codegen`). This layer sits above :mod:`tetherocp.simulation` (it needs a
built experiment); the compiler and cache it uses are the back end in
:mod:`tetherocp.codegen`.
"""

import importlib

__all__ = ["OnboardExport", "export_onboard", "onboard_step_function", "onboard_steps_function"]

#: Where each public name lives. They load on first use: the export pulls in the whole
#: simulation layer.
_HOMES = {"OnboardExport": "export", "export_onboard": "export",
          "onboard_step_function": "step", "onboard_steps_function": "step"}


def __getattr__(name: str):
    if name in _HOMES:
        return getattr(importlib.import_module(f"tetherocp.onboard.{_HOMES[name]}"), name)
    raise AttributeError(f"module 'tetherocp.onboard' has no attribute {name!r}")
