"""The forms a Function is generated to C from.

A kernel may run in CasADi's virtual machine as one flat SX expansion and be generated to
C from another, equivalent Function: an MX graph calling small kernels in loops, which
compiles in seconds where the expansion takes minutes. :class:`StructuredFunction` carries
both, :func:`codegen_form` picks the one C is generated from, and :func:`expand_exactly`
builds the flat form without changing a single floating-point operation.
"""

from __future__ import annotations

import casadi as ca

__all__ = ["StructuredFunction", "codegen_form", "expand_exactly"]


class StructuredFunction(ca.Function):
    """A Function that is generated to C from another, equivalent Function.

    The expanded (SX) form of a large kernel runs fastest in CasADi's virtual machine, but
    as C it is one function with hundreds of thousands of statements, which compilers
    take minutes over and which does not fit the instruction cache. An MX graph of the
    same operations, calling small kernels in loops, compiles in seconds and runs faster.
    This class is the SX Function (it behaves exactly like it: ``isinstance(f,
    casadi.Function)``, the same name, signature and numbers) that remembers the MX form
    for :func:`~tetherocp.codegen.compile_functions`.

    Parameters
    ----------
    function : casadi.Function
        The Function to behave as (typically an expanded SXFunction).
    codegen_form : casadi.Function
        What to generate C from: same name, inputs, outputs and sparsity, the same
        operations (so results agree to rounding).

    Attributes
    ----------
    codegen_form : casadi.Function
    """

    def __init__(self, function: ca.Function, codegen_form: ca.Function) -> None:
        super().__init__(function)
        if codegen_form.name() != function.name():
            raise ValueError(f"codegen form {codegen_form.name()!r} must be named like "
                             f"{function.name()!r}")
        same = (function.n_in() == codegen_form.n_in() and function.n_out() == codegen_form.n_out()
                and all(function.sparsity_in(i) == codegen_form.sparsity_in(i)
                        for i in range(function.n_in()))
                and all(function.sparsity_out(i) == codegen_form.sparsity_out(i)
                        for i in range(function.n_out())))
        if not same:
            raise ValueError(f"codegen form of {function.name()!r} has another signature")
        self.codegen_form = codegen_form

    # copies and pickling (process pools such as Dask's) keep the form; CasADi's own
    # methods would call __init__ with the Function alone
    def __copy__(self) -> StructuredFunction:
        return StructuredFunction(ca.Function(self), self.codegen_form)

    def __deepcopy__(self, memo=None) -> StructuredFunction:
        return StructuredFunction(ca.Function(self), ca.Function(self.codegen_form))

    def __getstate__(self) -> dict:
        return {"serialization": ca.Function(self).serialize(),
                "codegen_form": self.codegen_form.serialize()}

    def __setstate__(self, state: dict) -> None:
        self.__init__(ca.Function.deserialize(state["serialization"]),
                      ca.Function.deserialize(state["codegen_form"]))


def expand_exactly(f: ca.Function, cse: bool = False) -> ca.Function:
    """SX expansion of ``f`` that performs exactly ``f``'s floating-point operations.

    ``Function.expand`` inlines every Function ``f`` calls; CasADi then simplifies across
    the former call boundaries on the fly (``sq(sqrt(x)) -> x``, ``a - (a + b) -> -b``,
    ...), which is exact algebra but not exact arithmetic. With the simplification
    switched off for the expansion (constant folding still happens), the expanded
    Function gives the same bits as ``f`` evaluated as a graph or compiled to C, for
    finite data; it has somewhat more instructions.

    Parameters
    ----------
    f : casadi.Function
        Usually an MX Function calling SX kernels.
    cse : bool, default False
        Also merge common subexpressions (identical operations on identical operands:
        the same values, fewer instructions), with the simplification still off.

    Returns
    -------
    casadi.Function
        An SXFunction.
    """
    previous = ca.GlobalOptions.getSimplificationOnTheFly()
    ca.GlobalOptions.setSimplificationOnTheFly(False)
    try:
        flat = f.expand()
        if cse:
            args = flat.sx_in()
            flat = ca.Function(flat.name(), args, flat.call(args), flat.name_in(),
                               flat.name_out(), {"cse": True})
        return flat
    finally:
        ca.GlobalOptions.setSimplificationOnTheFly(previous)


def codegen_form(f: ca.Function) -> ca.Function:
    """The Function C is generated from for ``f`` (see :class:`StructuredFunction`).

    Parameters
    ----------
    f : casadi.Function
        Any Function.

    Returns
    -------
    casadi.Function
        ``f.codegen_form`` for a :class:`StructuredFunction`, else ``f``.
    """
    return getattr(f, "codegen_form", f)
