"""Progress messages for the long steps: what is being done, and how far it has got.

Off by default, so that library calls print nothing. The command line turns it on
(:func:`enable`, on stderr) unless ``-q`` is given; the library's ``progress=True``
arguments turn it on for one call (:func:`enabled`); a program of one's own may call
:func:`enable` once::

    import tetherocp.progress
    tetherocp.progress.enable()          # progress of every long step on stderr

A long step is a :func:`task`; tasks nest, and the line shows the chain of them, outermost
first ("estimate_case1: preparing the run: compiling 3 kernels … 12 s"). A task appears
once it has run for ``delay`` seconds, so steps that finish at once (a kernel found in the
cache) say nothing; an outermost task that appeared, and an inner one that took at least
:data:`INNER_DONE_S`, say when they ended and how long they took.

On a terminal the line is rewritten in place a few times a second. Into a file or a pipe
each message is a line of its own: when the task appears, every :data:`HEARTBEAT_S`
seconds while it runs, and when it ends; so a log never goes quiet for long either.
"""

from __future__ import annotations

import contextlib
import sys
import threading
import time
from collections.abc import Iterator
from typing import TextIO

__all__ = ["HEARTBEAT_S", "INNER_DONE_S", "Task", "disable", "enable", "enabled", "is_enabled", "silenced",
           "task"]

#: Seconds between the messages of a running task when the stream is not a terminal: below
#: the 5 s a reader waits before wondering whether the program hangs.
HEARTBEAT_S = 3.0

#: An inner task (one started inside another) that ends sooner than this leaves no line of
#: its own when it ends; the outer task's line goes on.
INNER_DONE_S = 5.0

#: Seconds between redraws of the line on a terminal.
_REDRAW_S = 0.25

#: Width of the bar of a task with a known total, characters.
_BAR = 20

_lock = threading.RLock()
_stream: TextIO | None = None
_stack: list[Task] = []
_wake = threading.Event()
_ticker: threading.Thread | None = None
_drawn = 0  # length of the line last drawn on a terminal (0: none is on screen)
_last_line_at = 0.0  # when a line was last written to a non-terminal stream


class Task:
    """One long step: its text, and a count or a note that says how far it is.

    Use it through :func:`task`. Methods may be called from any thread; they only record,
    the drawing happens in a background thread.

    Parameters
    ----------
    text : str
        What is being done.
    total : int or None
        Units of work in all, for a bar.
    unit : str
        Name of a unit of work.
    delay : float
        Seconds the task runs before it is shown.
    transient : bool
        A stand-in that ends, without a line, when another task starts.

    Attributes
    ----------
    text : str
        What is being done ("compiling 3 kernels").
    total : int or None
        Units of work in all, for a bar; None when unknown.
    unit : str
        Name of a unit of work ("step", "iteration").
    count : int
        Units done.
    note : str
        A short status after the count ("objective -1.23").
    """

    def __init__(self, text: str, total: int | None, unit: str, delay: float,
                 transient: bool = False) -> None:
        self.text = text
        self.total = total
        self.unit = unit
        self.count = 0
        self.note = ""
        self.delay = delay
        self.transient = transient
        self.start = time.monotonic()
        self.shown = False

    def update(self, n: int = 1, note: str | None = None) -> None:
        """Count ``n`` more units of work done (and replace the note when given).

        Parameters
        ----------
        n : int
            Units done since the last call.
        note : str, optional
            New note.
        """
        self.count += n
        if note is not None:
            self.note = note

    def set_note(self, note: str) -> None:
        """Replace the note shown after the count.

        Parameters
        ----------
        note : str
            The new note ("" for none).
        """
        self.note = note

    def elapsed(self) -> float:
        """Seconds since the task started.

        Returns
        -------
        float
            Seconds since the task started (monotonic clock).
        """
        return time.monotonic() - self.start

    def status(self) -> str:
        """Count, bar, note and elapsed time, as shown after the text.

        Returns
        -------
        str
            The text shown after the task's own, e.g. ``"[####....] 3/8 steps, 1.2 s"``.
        """
        parts = []
        if self.total:
            done = min(self.count, self.total) / self.total
            filled = int(round(_BAR * done))
            parts.append(f"[{'#' * filled}{'.' * (_BAR - filled)}] {self.count}/{self.total}"
                         f"{' ' + self.unit if self.unit else ''}")
        elif self.count:
            parts.append(f"{self.unit + ' ' if self.unit else ''}{self.count}")
        if self.note:
            parts.append(self.note)
        parts.append(_seconds(self.elapsed()))
        return ", ".join(parts)


def _seconds(s: float) -> str:
    return f"{s:.1f} s" if s < 10 else f"{s:.0f} s"


def enable(stream: TextIO | None = None) -> None:
    """Show progress from now on.

    Parameters
    ----------
    stream : file-like, optional
        Where to write; default ``sys.stderr`` (looked up when each line is written, so a
        redirected stderr is followed).
    """
    global _stream
    with _lock:
        _stream = stream if stream is not None else _StdErr()


def disable() -> None:
    """Show no progress from now on (the default)."""
    global _stream
    with _lock:
        _stream = None


def is_enabled() -> bool:
    """Whether progress is shown.

    Returns
    -------
    bool
        True while progress is shown.
    """
    return _stream is not None


@contextlib.contextmanager
def enabled(flag: bool = True) -> Iterator[None]:
    """Show progress inside the block when ``flag`` is true (and as before otherwise).

    Parameters
    ----------
    flag : bool
        A ``progress=`` argument: False leaves the setting as it is, so an outer
        :func:`enable` still holds.
    """
    if not flag or is_enabled():
        yield
        return
    enable()
    try:
        yield
    finally:
        disable()


@contextlib.contextmanager
def silenced() -> Iterator[None]:
    """Show no progress inside the block (e.g. the runs of a sweep under its own bar)."""
    global _stream
    with _lock:
        before, _stream = _stream, None
    try:
        yield
    finally:
        with _lock:
            _stream = before


@contextlib.contextmanager
def task(text: str, total: int | None = None, unit: str = "",
         delay: float = 0.5, transient: bool = False) -> Iterator[Task]:
    """A long step, shown while it runs when progress is on.

    Parameters
    ----------
    text : str
        What is being done, in a few words.
    total : int, optional
        Units of work in all: a bar. Without it, the count (if any) and elapsed time.
    unit : str
        Name of a unit of work.
    delay : float
        Seconds the task runs before it is shown (0: at once).
    transient : bool
        A stand-in until the first real step ("loading"), shown on a terminal only: it
        ends, without a word, as soon as another task starts, and leaves no line.

    Yields
    ------
    Task
        Call :meth:`Task.update` as work is done.
    """
    t = Task(text, total, unit, delay, transient)
    if not is_enabled():
        yield t
        return
    with _lock:
        for stand_in in [s for s in _stack if s.transient]:
            _stack.remove(stand_in)
        outermost = not _stack
        _stack.append(t)
        _start_ticker()
        if delay <= 0:
            _tick()  # at once, not at the ticker's next turn: the step may be over by then
    _wake.set()
    failed = True
    try:
        yield t
        failed = False
    finally:
        with _lock:
            if t in _stack:
                _stack.remove(t)
            if failed or t.transient:
                # The error message (or the command's output) comes next, on a line of its
                # own: no "done", and no half-drawn line for it to be appended to.
                if t.shown or failed:
                    _clear_tty()
            elif t.shown and (outermost or t.elapsed() >= INNER_DONE_S):
                # Inner steps that were quick vanish into their outer task's line; the long
                # ones (a compiler run) leave a line saying how long they took.
                _finish(t)


class _StdErr:
    """``sys.stderr`` as it is when written to."""

    def write(self, text: str) -> None:
        sys.stderr.write(text)

    def flush(self) -> None:
        sys.stderr.flush()

    def isatty(self) -> bool:
        return sys.stderr.isatty()


def _is_tty() -> bool:
    try:
        return bool(_stream is not None and _stream.isatty())
    except (AttributeError, ValueError, OSError):
        return False


def _write(text: str) -> None:
    # A reader that went away, or a closed stream, must not turn progress into an error.
    with contextlib.suppress(OSError, ValueError, AttributeError):
        _stream.write(text)
        _stream.flush()


def _chain(upto: Task) -> str:
    """The texts of the tasks from the outermost to ``upto``, joined by colons."""
    texts = []
    for t in _stack:
        texts.append(t.text)
        if t is upto:
            break
    else:
        texts.append(upto.text)
    return ": ".join(texts)


def _draw_tty(line: str) -> None:
    global _drawn
    width = _terminal_width()
    if len(line) > width - 1:
        line = line[: width - 2] + "…"
    _write("\r" + line + " " * max(0, _drawn - len(line)))
    _drawn = len(line)


def _terminal_width() -> int:
    import shutil

    return max(40, shutil.get_terminal_size((100, 24)).columns)


def _clear_tty() -> None:
    global _drawn
    if _drawn and _is_tty():
        _write("\r" + " " * _drawn + "\r")
    _drawn = 0


def _finish(t: Task) -> None:
    """The last message of a task that was shown."""
    global _drawn, _last_line_at
    line = f"{_chain(t)}: done, {t.status()}"
    if _is_tty():
        _draw_tty(line)
        _write("\n")
        _drawn = 0
    else:
        _write(line + "\n")
        _last_line_at = time.monotonic()


def _tick() -> None:
    """Draw the current line (terminal) or a heartbeat (other streams), once."""
    global _last_line_at
    if not _stack or _stream is None:
        return
    now = time.monotonic()
    tty = _is_tty()
    # A stand-in is for a person watching: a log gets no "loading" line (nor a line before
    # the one line of an error that comes early).
    visible = [t for t in _stack if now - t.start >= t.delay and (tty or not t.transient)]
    if not visible:
        return
    inner = visible[-1]
    fresh = [t for t in visible if not t.shown]
    for t in visible:
        t.shown = True
    line = f"{_chain(inner)}: {inner.status()}"
    if tty:
        _draw_tty(line)
    elif fresh or now - _last_line_at >= HEARTBEAT_S:
        _write(line + "\n")
        _last_line_at = now


def _run_ticker() -> None:
    while True:
        _wake.wait(_REDRAW_S)
        _wake.clear()
        with _lock:
            _tick()


def _start_ticker() -> None:
    global _ticker
    if _ticker is None or not _ticker.is_alive():
        _ticker = threading.Thread(target=_run_ticker, name="tetherocp-progress", daemon=True)
        _ticker.start()
