"""The ``tetherocp`` command line.

Every command reports a one-line reason and exits non-zero on bad input (status 2) or on
failure (status 1); no command leaves a partial output file behind (files are written
atomically, after the computation succeeded). Output paths are checked before the work
starts (:func:`tetherocp.io.check_output`), so a bad output fails at once.

The sub-commands live in the modules of :data:`COMMANDS`, grouped by what they do; each
module's ``register(subparsers)`` adds its parsers and sets each one's handler as
``func``. :func:`main` parses, resolves shipped file names, runs the handler and maps
every error to its one line and exit status.
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings
from pathlib import Path

from tetherocp import progress
from tetherocp.cli import codegen, consistency, demo, orbits, problems, simulate, sweep, view
from tetherocp.cli.common import CommandError, first_line
from tetherocp.problem import ProblemError
from tetherocp.provenance import __version__

__all__ = ["COMMANDS", "build_parser", "main"]

#: The command modules, in the order ``tetherocp --help`` lists their sub-commands.
COMMANDS = (demo, orbits, view, simulate, problems, sweep, consistency, codegen)

EXIT_FAILURE = 1
EXIT_BAD_INPUT = 2
#: Status when the reader of our output went away (``tetherocp show … | head``): what a
#: process killed by SIGPIPE reports (128 + 13), but without a traceback.
EXIT_BROKEN_PIPE = 141


def _resolve_shipped(args) -> None:
    # A positional file argument may name a shipped file ("flexible_n8_fig9"); a path that
    # exists wins. show and plot read HDF5, so there a bare name is a shipped orbit.
    from tetherocp.data import shipped

    for attr in ("problem", "scenario", "sweep", "file", "guess"):
        value = getattr(args, attr, None)
        if isinstance(value, str) and not Path(value).exists():
            kind = "orbit" if attr == "guess" or args.command in ("show", "plot") else "toml"
            found = shipped(value, kind)
            if found is not None:
                setattr(args, attr, str(found))


class _Parser(argparse.ArgumentParser):
    """argparse with the package's error format: one line and exit status 2 (argparse's
    own prints the whole usage first). Sub-command parsers inherit the class."""

    def error(self, message: str):
        _say("error", f"{self.prog}: {message} (see {self.prog} --help)")
        raise SystemExit(EXIT_BAD_INPUT)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every sub-command.

    Returns
    -------
    argparse.ArgumentParser
        The ``tetherocp`` parser; each sub-command's parser sets ``func`` to its handler.
    """
    parser = _Parser(
        prog="tetherocp",
        description="Periodic orbits, estimation and control of electrodynamic tethers.",
        epilog="Exit status: 0 success, 1 failure (solver, divergence, compiler, an output "
        "that could not be written), 2 bad input (a missing, unknown or out-of-range key, an "
        "unreadable file), 130 interrupted (Ctrl-C; a sweep keeps its finished runs), 141 "
        "when the reader of the output went away (e.g. `| head`). Progress goes to stderr "
        "(-q: none). Shipped files go by name: `tetherocp problems` lists them (--copy NAME "
        "copies one to edit, --keys lists every setting).",
    )
    parser.add_argument("--version", action="version", version=f"tetherocp {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for command in COMMANDS:
        command.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``tetherocp`` console script.

    Parameters
    ----------
    argv : list of str, optional
        The arguments after the program name (default: ``sys.argv[1:]``).

    Returns
    -------
    int
        The exit status: 0 success, 1 failure, 2 bad input, 130 interrupted, 141 when the
        reader of the output went away.
    """

    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_BAD_INPUT
    with warnings.catch_warnings(), progress.enabled(not getattr(args, "quiet", False)):
        warnings.showwarning = _one_line_warning({})
        try:
            _resolve_shipped(args)
            with _loading(args):
                return _run(args)
        except BrokenPipeError:
            # The reader of stdout went away (`| head`): nothing more to say to anyone. Point
            # stdout at /dev/null so the interpreter's final flush cannot raise again.
            with _suppress_os_error():
                devnull = os.open(os.devnull, os.O_WRONLY)
                os.dup2(devnull, sys.stdout.fileno())
            return EXIT_BROKEN_PIPE


#: Commands whose first step is a progress task: until it starts (imports, reading the
#: files), a "loading" line stands in. The others print their results, or draw a bar of
#: their own, with no task before them that would end the stand-in.
_LOADING_COMMANDS = ("periodic", "optimize", "continue", "estimate", "simulate", "demo", "plot",
                     "codegen")


def _loading(args):
    import contextlib

    if args.command not in _LOADING_COMMANDS:
        return contextlib.nullcontext()
    return progress.task(f"tetherocp {args.command}: loading", transient=True)


def _run(args) -> int:
    """Run the command; every error becomes one line on stderr and its exit status."""
    from tetherocp.codegen.compiler import CodegenError, CompilerError
    from tetherocp.io import FileFormatError, OutputWriteError

    try:
        return args.func(args)
    except BrokenPipeError:
        raise
    except OutputWriteError as exc:
        # The machine could not store a result (full disk, quota, I/O error): a failure,
        # named by the output and its cause; the input was fine.
        _say("failed", first_line(exc))
        return EXIT_FAILURE
    except (ProblemError, FileFormatError, ValueError) as exc:
        _say("error", first_line(exc))
        return EXIT_BAD_INPUT
    except CompilerError as exc:
        tail = [line for line in exc.stderr.strip().splitlines() if line.strip()]
        last = f"; the compiler said: {tail[-1].strip()}" if tail else ""
        _say("failed", f"{first_line(exc)}{last} (--backend vm runs without a compiler)")
        return EXIT_FAILURE
    except (CommandError, CodegenError) as exc:
        _say("failed", first_line(exc))
        return EXIT_FAILURE
    except MemoryError:
        _say("failed", "out of memory")
        return EXIT_FAILURE
    except OSError as exc:
        where = f"{exc.filename}: " if exc.filename else ""
        _say("failed", f"{where}{exc.strerror or exc}")
        return EXIT_FAILURE
    except KeyboardInterrupt:
        _say("interrupted", "no output written")
        return 130
    except Exception as exc:
        # Solver and filter failures that a command did not word itself, or a bug: still
        # one line (TETHEROCP_TRACEBACK=1 shows the traceback when debugging).
        if os.environ.get("TETHEROCP_TRACEBACK"):
            raise
        _say("failed", f"{type(exc).__name__}: {first_line(exc)}")
        return EXIT_FAILURE


def _say(kind: str, message: str) -> None:
    with _suppress_os_error():
        print(f"tetherocp: {kind}: {message}", file=sys.stderr)


def _suppress_os_error():
    import contextlib

    return contextlib.suppress(OSError)


def _one_line_warning(seen: dict):
    """A ``warnings.showwarning`` that prints each distinct warning once, on one line.

    Several kernels resolve their back end; without a compiler each one warns, and the
    default display adds the source line: four lines for one fact.
    """
    def show(message, category, filename, lineno, file=None, line=None):
        text = str(message).strip().splitlines()[0] if str(message).strip() else category.__name__
        if text in seen:
            return
        seen[text] = True
        _say("warning", text)
    return show
