"""What the command modules share: the one-line failure, argparse types, the ``-q`` text.

A command that fails for a reason worth one line raises :class:`CommandError` (exit status
1, :func:`tetherocp.cli.main`); an argument that does not parse is refused by its argparse
type with a one-line reason (exit status 2).
"""

from __future__ import annotations

import argparse
import math

__all__ = ["QUIET_HELP", "CommandError", "finite_float", "first_line", "int_in", "workers"]

#: What ``-q`` turns off, for the commands that solve or run one thing.
QUIET_HELP = "print no progress on stderr (what is being built, compiled or solved, and how far)"


class CommandError(RuntimeError):
    """A command failed for a reason worth one line (exit status 1)."""


def first_line(exc: BaseException) -> str:
    """The first line of an exception's message (CasADi's run to dozens of lines).

    Parameters
    ----------
    exc : BaseException
        The exception.

    Returns
    -------
    str
        Its message's first line, at most 1000 characters (our own, listing a table's keys,
        stay below), or the exception's type name when the message is empty.
    """
    text = str(exc).strip()
    line = text.splitlines()[0] if text else type(exc).__name__
    return line if len(line) <= 1000 else line[:997] + "..."


def int_in(lo: int, hi: int, refusal: str | None = None):
    """An argparse type: an integer from ``lo`` to ``hi``.

    Parameters
    ----------
    lo, hi : int
        The smallest and largest integer accepted.
    refusal : str, optional
        The message for an integer outside, formatted with ``n`` (the value); default:
        ``"{n} is out of range; expected {lo} to {hi}"``.

    Returns
    -------
    callable
        ``parse(text) -> int``, raising :class:`argparse.ArgumentTypeError`.
    """
    def parse(text: str) -> int:
        try:
            n = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if not lo <= n <= hi:
            raise argparse.ArgumentTypeError(
                f"{n} is out of range; expected {lo} to {hi}" if refusal is None
                else refusal.format(n=n))
        return n
    return parse


def finite_float(text: str) -> float:
    """An argparse type: a finite number (argparse's ``float`` takes ``inf`` and ``nan``).

    Parameters
    ----------
    text : str
        The argument.

    Returns
    -------
    float
        Its value.

    Raises
    ------
    argparse.ArgumentTypeError
        If it is not a number, or not finite.
    """
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return v


def workers(text: str) -> int:
    """An argparse type: a number of Dask worker processes, 0 for a serial run.

    Parameters
    ----------
    text : str
        The argument.

    Returns
    -------
    int
        The number, ≥ 0.

    Raises
    ------
    argparse.ArgumentTypeError
        If it is not an integer, or negative.
    """
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if n < 0:
        raise argparse.ArgumentTypeError(f"{n} < 0; give 0 (serial) or a number of workers")
    return n
