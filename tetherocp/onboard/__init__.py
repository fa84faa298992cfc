"""The onboard step and the standalone C export, built from an experiment.

:mod:`tetherocp.onboard.step` makes one ``casadi.Function`` of a whole onboard step (filter
update, controller, filter predict), :mod:`tetherocp.onboard.export` writes it with the
models as standalone C99, and :mod:`tetherocp.onboard.cli` is the ``tetherocp codegen``
command. This layer sits above :mod:`tetherocp.simulation` (it needs a built experiment);
the compiler and cache it uses are the back end in :mod:`tetherocp.codegen`.
"""

from tetherocp.onboard.export import OnboardExport, export_onboard
from tetherocp.onboard.step import onboard_step_function, onboard_steps_function

__all__ = ["OnboardExport", "export_onboard", "onboard_step_function", "onboard_steps_function"]
