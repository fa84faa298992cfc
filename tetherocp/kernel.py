"""Former path of :mod:`tetherocp.codegen.kernel`, kept importable.

``Kernel`` and ``kernel_for`` live in the codegen back end, one layer with the compiler
and the cache; this module only re-exports them (same layer, so no upward import).
"""

from tetherocp.codegen.kernel import Kernel, kernel_for

__all__ = ["Kernel", "kernel_for"]
