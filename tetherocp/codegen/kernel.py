"""Repeated evaluation of a ``casadi.Function`` on NumPy arrays with little overhead.

Calling a Function from Python converts every argument to a CasADi matrix and back, which
costs tens of microseconds per argument — more than the arithmetic of a filter step.
:class:`Kernel` binds preallocated NumPy buffers to the Function's inputs and outputs once
(``Function.buffer``) and evaluates in place, for any Function: CasADi's VM or a compiled
``casadi.external``.
"""

from __future__ import annotations

import casadi as ca
import numpy as np


class Kernel:
    """A casadi.Function bound to NumPy buffers.

    Parameters
    ----------
    function : casadi.Function
        Any Function with numeric (double) inputs and outputs.

    Notes
    -----
    Calls return copies of the outputs, shaped (n,) for column vectors and (n, m)
    otherwise; sparse outputs are returned dense with structural zeros filled in.
    Not thread-safe: one Kernel per thread.
    """

    def __init__(self, function: ca.Function) -> None:
        self.function = function
        self._buffer, self._evaluate = function.buffer()
        self._inputs = [self._slot(function.sparsity_in(i)) for i in range(function.n_in())]
        self._outputs = [self._slot(function.sparsity_out(i)) for i in range(function.n_out())]
        for i, slot in enumerate(self._inputs):
            self._buffer.set_arg(i, memoryview(slot["data"]))
        for i, slot in enumerate(self._outputs):
            self._buffer.set_res(i, memoryview(slot["data"]))

    @staticmethod
    def _slot(sp: ca.Sparsity) -> dict:
        rows, cols = sp.get_triplet()
        return {
            "shape": (sp.size1(), sp.size2()),
            "dense": sp.is_dense(),
            "rows": np.asarray(rows, dtype=int),
            "cols": np.asarray(cols, dtype=int),
            "data": np.zeros(max(sp.nnz(), 1)),
        }

    @property
    def name(self) -> str:
        """The Function's name."""
        return self.function.name()

    def __call__(self, *args):
        """Evaluate; returns one array, or a tuple for several outputs."""
        if len(args) != len(self._inputs):
            raise TypeError(f"{self.name}: expected {len(self._inputs)} inputs, got {len(args)}")
        for slot, arg in zip(self._inputs, args, strict=True):
            a = np.asarray(arg, dtype=float)
            n1, n2 = slot["shape"]
            if a.size != n1 * n2:
                raise ValueError(f"{self.name}: input of shape {a.shape} for a {n1}x{n2} slot")
            if slot["dense"]:
                slot["data"][: n1 * n2] = a.reshape(n1, n2).ravel(order="F")
            else:
                slot["data"][: slot["rows"].size] = a.reshape(n1, n2)[slot["rows"], slot["cols"]]
        self._evaluate()
        outs = []
        for slot in self._outputs:
            n1, n2 = slot["shape"]
            if slot["dense"]:
                m = slot["data"][: n1 * n2].reshape((n1, n2), order="F").copy()
            else:
                m = np.zeros((n1, n2))
                m[slot["rows"], slot["cols"]] = slot["data"][: slot["rows"].size]
            outs.append(m.reshape(-1) if n2 == 1 else m)
        return outs[0] if len(outs) == 1 else tuple(outs)


def kernel_for(function: ca.Function, backend: str = "auto") -> Kernel:
    """A :class:`Kernel` of ``function`` run in CasADi's VM or compiled to C.

    Parameters
    ----------
    function : casadi.Function
        The kernel.
    backend : str
        ``"vm"``, ``"c"`` or ``"auto"`` (C when a compiler is found; see
        :class:`tetherocp.codegen.Backend`).

    Returns
    -------
    Kernel
        ``function`` (or its compiled version) bound to NumPy buffers.
    """
    from tetherocp.codegen import Backend, compiled

    if Backend.resolve(backend) == "c":
        return Kernel(compiled(function))
    return Kernel(function)
