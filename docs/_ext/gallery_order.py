"""The order of the example gallery: from a stored orbit to a closed loop."""

from __future__ import annotations

from pathlib import Path

#: Gallery scripts in reading order; a script not listed comes after them, by name.
ORDER = ("plot_dumbbell_orbit.py", "plot_fig9_floquet.py", "plot_fig9_shape.py",
         "plot_estimation_fig6.py", "plot_closed_loop.py")


class ExampleOrder:
    """Sort key of sphinx-gallery's ``within_subsection_order``.

    Parameters
    ----------
    src_dir : str or pathlib.Path
        The gallery's source folder (unused: the order is by file name).
    """

    def __init__(self, src_dir) -> None:
        self.src_dir = src_dir

    def __call__(self, filename) -> tuple:
        name = Path(filename).name
        return (ORDER.index(name), "") if name in ORDER else (len(ORDER), name)

    def __repr__(self) -> str:
        return "ExampleOrder"
