"""The package's own conventions: resolvable ``__all__``, no mutable defaults, a ``--help``,
a README entry and a documentation entry for every sub-command, loadable shipped files, a
wheel that carries every package, a README example that runs, and a documentation settings
reference that is the generated one. The docstrings' sections are checked in
``tests/test_docstrings.py``.
"""

from __future__ import annotations

import ast
import importlib
import importlib.util
import re
import tomllib
from pathlib import Path

import pytest

import tetherocp
from tests.conftest import DOCS, PROBLEMS, README, ROOT, package_modules
from tetherocp import data
from tetherocp.cli import build_parser, main

PACKAGE = ROOT / "tetherocp"

MODULES = package_modules()


@pytest.mark.parametrize("module", [m for m in MODULES if hasattr(m, "__all__")],
                         ids=lambda m: m.__name__)
def test_all_resolves(module):
    names = list(module.__all__)
    assert len(names) == len(set(names)), f"duplicates in {module.__name__}.__all__"
    unresolved = [n for n in names if not hasattr(module, n)]
    assert not unresolved, f"{module.__name__}.__all__ names what it lacks: {unresolved}"


_MUTABLE_CALLS = {"list", "dict", "set", "bytearray", "defaultdict", "OrderedDict", "deque"}


def _is_mutable(node: ast.expr) -> bool:
    if isinstance(node, ast.List | ast.Dict | ast.Set | ast.ListComp | ast.DictComp | ast.SetComp):
        return True
    if isinstance(node, ast.Call):
        func = node.func
        name = func.id if isinstance(func, ast.Name) else getattr(func, "attr", "")
        return name in _MUTABLE_CALLS or name in ("array", "zeros", "ones", "empty")
    return False


def test_no_mutable_default_arguments():
    found = []
    for path in sorted(PACKAGE.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda):
                defaults = node.args.defaults + [d for d in node.args.kw_defaults if d is not None]
                found += [f"{path.relative_to(ROOT)}:{d.lineno}" for d in defaults if _is_mutable(d)]
    assert not found, f"mutable default arguments (shared between calls): {found}"


def _subcommands() -> list[str]:
    import argparse

    parser = build_parser()
    actions = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return sorted(actions[0].choices)


SUBCOMMANDS = _subcommands()


def test_the_command_line_has_the_expected_subcommands():
    assert {"demo", "periodic", "continue", "estimate", "simulate", "show", "plot", "problems",
            "sweep", "codegen"} <= set(SUBCOMMANDS)


@pytest.mark.parametrize("command", SUBCOMMANDS)
def test_every_subcommand_has_help_and_a_readme_entry(command, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main([command, "--help"])
    assert exit_info.value.code == 0
    assert f"tetherocp {command}" in capsys.readouterr().out
    assert re.search(rf"\btetherocp {re.escape(command)}\b", README.read_text(encoding="utf-8")), \
        f"'tetherocp {command}' does not appear in README.md"
    assert re.search(rf"`tetherocp {re.escape(command)}`", (DOCS / "cli.rst").read_text(encoding="utf-8")), \
        f"'tetherocp {command}' is not in the table of docs/cli.rst"


def _toml_files():
    return sorted(PROBLEMS.glob("*.toml"))


@pytest.mark.parametrize("path", _toml_files(), ids=lambda p: p.name)
def test_every_shipped_file_loads(path):
    kind = data.toml_kind(tomllib.loads(path.read_text(encoding="utf-8")))
    if kind == "problem":
        problem = tetherocp.load_problem(path)
        assert problem.name
    elif kind == "scenario":
        scenario = tetherocp.load_scenario(path)
        assert scenario.reference_path is None or scenario.reference_path.is_file()
    elif kind == "sweep":
        from tetherocp.sweep import load_sweep

        load_sweep(path)
    else:
        pytest.fail(f"{path.name} is neither a problem, a scenario nor a sweep file")


def test_shipped_names_resolve_to_the_shipped_files(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # no local file of the same name
    files = data.shipped_files()
    assert {f.kind for f in files} == {"problem", "scenario", "sweep", "orbit"}
    for f in files:
        kind = "orbit" if f.kind == "orbit" else "toml"
        assert data.resolve(f.name, kind) == f.path
        assert data.resolve(f.path.name, kind) == f.path
        assert f.description, f"{f.path.name} has no description"
    assert tetherocp.load_problem("flexible_n8_fig9").name == "flexible_n8_fig9"
    assert data.resolve("no_such_problem") == Path("no_such_problem")
    # A path that exists wins over the shipped name.
    (tmp_path / "flexible_n8_fig9").write_text("local")
    assert data.resolve("flexible_n8_fig9") == Path("flexible_n8_fig9")


def test_the_wheel_lists_every_package():
    config = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["tool"]["setuptools"]
    listed = set(config["packages"])
    found = {".".join(p.parent.relative_to(ROOT).parts) for p in PACKAGE.rglob("__init__.py")}
    assert found - listed == set(), "packages missing from pyproject.toml [tool.setuptools] packages"
    assert {"tetherocp.problems", "tetherocp.solutions"} <= listed
    assert listed - found <= set(config["package-dir"]), "pyproject lists packages that do not exist"


def _readme_python_example() -> str:
    text = README.read_text(encoding="utf-8")
    section = text.split("\n## Python\n", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_readme_python_example_needs_at_most_two_imports():
    imports = [line for line in _readme_python_example().splitlines()
               if re.match(r"\s*(import|from)\s", line)]
    assert len(imports) <= 2, imports


@pytest.mark.slow
def test_readme_python_example_runs(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the example writes fig9.h5 where it runs
    namespace = {"__name__": "readme_example"}
    exec(compile(_readme_python_example(), str(README), "exec"), namespace)
    assert (tmp_path / "fig9.h5").is_file()
    assert namespace["stored"].max_multiplier == pytest.approx(namespace["orbit"].max_multiplier)
    assert namespace["result"].metrics["orbits"] == pytest.approx(1.0, rel=1e-3)  # whole 1 s steps


def _readme_command_line_example() -> list[str]:
    text = README.read_text(encoding="utf-8")
    section = text.split("\n## Command line\n", 1)[1]
    block = re.search(r"```sh\n(.*?)```", section, re.S).group(1)
    return [line.split("#", 1)[0].strip() for line in block.splitlines() if line.strip()]


@pytest.mark.slow
def test_readme_command_line_example_runs(tmp_path, monkeypatch, capsys):
    import shlex

    monkeypatch.chdir(tmp_path)  # the example writes its files where it runs
    commands = _readme_command_line_example()
    assert len(commands) >= 2 and all(c.startswith("tetherocp ") for c in commands), commands
    for command in commands:
        assert main(shlex.split(command)[1:]) == 0, command
    written = {p.name for p in tmp_path.iterdir()}
    outputs = {w for c in commands for w in shlex.split(c) if w.endswith((".h5", ".png"))}
    assert outputs and outputs <= written, (outputs, written)
    assert "Solve_Succeeded" in capsys.readouterr().out  # tetherocp show of the orbit


def test_every_scenario_key_is_documented_once_in_the_scenario_module():
    import tetherocp.scenario as scenario

    # The module docstring is the one description of the format (the README points to it).
    missing = [f"[{table}] {key}" for table, cls in scenario.TABLES.items()
               for key in cls.keys_declared() if f"\n    {key} = " not in scenario.__doc__]
    assert not missing, missing


def _settings_page_generator():
    """``docs/_ext/settings_reference.py``, the documentation's generator of the settings
    page (imported by path: ``docs/`` is not a package, and it needs no Sphinx)."""
    spec = importlib.util.spec_from_file_location(
        "settings_reference", DOCS / "_ext" / "settings_reference.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_docs_settings_reference_is_the_generated_one():
    from tetherocp.scenario import settings_reference

    generator = _settings_page_generator()
    reference = settings_reference()
    rst = generator.settings_rst()  # what the settings page is built from
    # The page holds exactly settings_reference()'s text: converted back, it is that text.
    assert generator.markdown_from_rst(rst) == reference
    assert rst == generator.settings_rst(reference)
    # Every row of the reference is a row of the page's tables.
    rows = [line for line in reference.splitlines() if line.startswith("| `")]
    assert rows and rst.count("   * - ``") == len(rows)
    # The page uses the generator, rather than a pasted copy.
    page = (DOCS / "settings.rst").read_text(encoding="utf-8")
    assert ".. tetherocp-settings-reference::" in page
    assert "| key | type | default | allowed |" not in page
    assert "<!-- settings reference" not in README.read_text(encoding="utf-8")


def test_the_settings_page_generator_is_not_a_copy(monkeypatch):
    # A changed settings class changes the generated page: it is computed, not stored.
    import tetherocp.scenario as scenario

    generator = _settings_page_generator()
    text = scenario.settings_reference().replace("| `orbits` | float | 5 |",
                                                 "| `orbits` | float | 6 |")
    assert text != scenario.settings_reference()
    monkeypatch.setattr(scenario, "settings_reference", lambda: text)
    assert "     - 6" in generator.settings_rst()
    assert generator.markdown_from_rst(generator.settings_rst()) == text
