"""``tetherocp problems``: the shipped problem, scenario, sweep and orbit files.

Lists them with their description lines, copies one out to edit (``--copy NAME [DEST]``),
or prints every key of problem and scenario files (``--keys``).
"""

from __future__ import annotations

from pathlib import Path

from tetherocp.problem import ProblemError

__all__ = ["register"]


def register(subparsers) -> None:
    """Register ``tetherocp problems`` on the ``tetherocp`` sub-parsers.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        From ``ArgumentParser.add_subparsers``; each parser it adds sets ``func`` to its
        handler.
    """
    p = subparsers.add_parser("problems", help="list the problem, scenario, sweep and orbit files that ship",
                              description="List the shipped problem, scenario and sweep files and "
                              "reference orbits with their description line. Any command takes "
                              "their names without a path; a path that exists wins. With --copy, "
                              "copy one into the current folder (or DEST) to edit it; with --keys, "
                              "list every key of problem and scenario files with its default and "
                              "what it allows.")
    p.add_argument("--copy", metavar="NAME", help="copy the shipped file NAME to DEST "
                   "(default: the current folder); an existing file is not overwritten")
    p.add_argument("dest", nargs="?", metavar="DEST", help="with --copy: the file or folder "
                   "to copy to")
    p.add_argument("--keys", action="store_true", help="print every key of problem and "
                   "scenario files (tables of key, type, default, allowed values)")
    p.set_defaults(func=_cmd_problems)


def _cmd_problems(args) -> int:
    from tetherocp.data import problems_dir, shipped_files, solutions_dir

    if args.keys:
        from tetherocp.scenario import settings_reference

        print(settings_reference(), end="")
        return 0
    if args.copy:
        return _copy_shipped(args.copy, args.dest)
    if args.dest:
        raise ProblemError(f"{args.dest}: a destination is given with --copy NAME [DEST]")
    files = shipped_files()
    width = max(len(f.name) for f in files)
    titles = {"problem": f"problems ({problems_dir()})", "scenario": "scenarios",
              "sweep": "sweeps", "orbit": f"reference orbits ({solutions_dir()})"}
    for kind, title in titles.items():
        group = [f for f in files if f.kind == kind]
        if group:
            print(f"{title}:")
            for f in group:
                print(f"  {f.name:<{width}}  {f.description}")
    print("Name any of these without a path, e.g. 'tetherocp periodic flexible_n8_fig9 -o x.h5'.")
    return 0


def _copy_shipped(name: str, dest: str | None) -> int:
    """``tetherocp problems --copy NAME [DEST]``: a shipped file, copied to edit."""
    import difflib

    from tetherocp.data import shipped, shipped_files
    from tetherocp.io import atomic_write_bytes, check_output

    source = shipped(name, "toml") or shipped(name, "orbit")
    if source is None:
        names = [f.name for f in shipped_files()]
        close = difflib.get_close_matches(Path(name).stem, names, n=3, cutoff=0.6)
        hint = f"; did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
        raise ProblemError(f"{name}: no shipped file of that name{hint} (tetherocp problems "
                           "lists them)")
    target = Path(dest) if dest else Path(source.name)
    if target.is_dir():
        target = target / source.name
    if target.exists():
        raise ProblemError(f"{target}: exists; not overwritten (give another DEST, or remove "
                           "it first)")
    check_output(target, [("shipped file", source)], allow_existing=False)
    atomic_write_bytes(target, source.read_bytes())
    print(f"copied {source} to {target}")
    if source.suffix == ".toml":
        import shlex
        import tomllib

        from tetherocp.data import toml_kind

        data = tomllib.loads(source.read_text(encoding="utf-8"))
        kind = toml_kind(data)
        mode = data.get("control", {}).get("mode", "open") if kind == "scenario" else ""
        command = {"problem": "periodic", "sweep": "sweep",
                   "scenario": "estimate" if mode == "open" else "simulate"}.get(kind)
        if command:
            out = {"periodic": "orbit.h5", "sweep": "results.h5"}.get(command, "run.h5")
            print(f"edit it, then: tetherocp {command} {shlex.quote(str(target))} -o {out}")
        if kind in ("scenario", "sweep"):
            # What a copy names (its problem, reference orbit or base scenario) is looked up
            # beside it first, then among the shipped files: it runs where it was copied to.
            print("the files it names still resolve to the shipped ones (copy those too to "
                  "change them, beside it)")
    return 0
