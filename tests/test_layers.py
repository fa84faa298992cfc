"""Layers read downward: no module of tetherocp imports from a layer above its own.

The order is that of the design notes, from the bottom: constants, io, fourier, plots →
models → problem/scenario settings → codegen back end (``codegen/``) → control,
estimation (``estimation/``), periodic core (``collocation/``) → tether orbits
(``periodic/``) → simulation (``simulation/``) → onboard step and C export (``onboard/``)
→ sweeps (``sweep/``), report, demo, the reader of every kind of result file
(``results``) → cli. A folder holds one layer, and the codegen back end and the periodic
core know nothing about tethers: they import no model and no settings. The import graph
is read with :mod:`ast` from the sources, function-level imports included (they defer
loading, they do not remove the dependency); imports under ``if TYPE_CHECKING:`` are
skipped. The root package ``tetherocp`` (the public facade, whose
names load on first use) belongs to no layer: every submodule import runs it first anyway.
"""

from __future__ import annotations

import ast
import re
from fnmatch import fnmatchcase

from tests.conftest import CHANGELOG, ROOT

PACKAGE = ROOT / "tetherocp"

# From the bottom up; a module belongs to the first layer with a matching pattern. A folder
# holds one layer, so the patterns name folders and top-level modules.
LAYERS = [
    ("base", ["tetherocp.constants", "tetherocp.io", "tetherocp.provenance", "tetherocp.data",
              "tetherocp.integrators", "tetherocp.progress", "tetherocp.h5attrs",
              "tetherocp.fourier", "tetherocp.plots", "tetherocp.problems", "tetherocp.solutions"]),
    ("models", ["tetherocp.models", "tetherocp.models.*"]),
    ("settings", ["tetherocp.settings", "tetherocp.problem", "tetherocp.scenario"]),
    ("codegen back end", ["tetherocp.codegen", "tetherocp.codegen.*", "tetherocp.kernel"]),
    ("control, estimation, periodic core", ["tetherocp.control", "tetherocp.nmpc",
                                            "tetherocp.estimation",
                                            "tetherocp.estimation.*", "tetherocp.collocation",
                                            "tetherocp.collocation.*"]),
    ("tether orbits", ["tetherocp.periodic", "tetherocp.periodic.*"]),
    ("simulation", ["tetherocp.simulation", "tetherocp.simulation.*"]),
    ("onboard step and C export", ["tetherocp.onboard", "tetherocp.onboard.*"]),
    ("sweeps, report, demo", ["tetherocp.sweep", "tetherocp.sweep.*", "tetherocp.paper",
                              "tetherocp.paper.*",
                              "tetherocp.demo", "tetherocp.results"]),
    ("cli", ["tetherocp.cli", "tetherocp.cli.*"]),
]

# Imports that run up the layers today (importer, imported). Each is to be removed by moving
# code, not by editing this list; the test fails when one has gone, so that its entry is
# deleted and cannot come back unnoticed.
KNOWN_UPWARD: set[tuple[str, str]] = set()

# Model-agnostic layers (Functions in, numbers out) and the tether-specific ones they must
# not read: the models and the problem/scenario settings.
MODEL_AGNOSTIC = ["tetherocp.codegen", "tetherocp.codegen.*", "tetherocp.kernel",
                  "tetherocp.collocation", "tetherocp.collocation.*"]
TETHER_SPECIFIC = ["tetherocp.models", "tetherocp.models.*", "tetherocp.problem",
                   "tetherocp.scenario"]


def _module_name(path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _layer(module: str) -> int | None:
    for index, (_, patterns) in enumerate(LAYERS):
        if any(fnmatchcase(module, p) for p in patterns):
            return index
    return None


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or \
        (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imports(path, module: str, known: set[str]):
    """The tetherocp modules that ``module`` (source ``path``) imports, with line numbers."""
    is_package = path.name == "__init__.py"
    package = module if is_package else module.rpartition(".")[0]
    tree = ast.parse(path.read_text(encoding="utf-8"))
    skip = {id(n) for node in ast.walk(tree) if isinstance(node, ast.If) and _is_type_checking(node)
            for child in node.body for n in ast.walk(child)}
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, node.lineno
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module or ""
            for alias in node.names:
                # ``from pkg import sub`` imports the submodule when there is one.
                candidate = f"{source}.{alias.name}"
                yield (candidate if candidate in known else source), node.lineno


def _graph():
    sources = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    known = set(sources) | {"tetherocp.problems", "tetherocp.solutions"}
    edges = {}
    for module, path in sources.items():
        for target, line in _imports(path, module, known):
            if (target == "tetherocp" or target.startswith("tetherocp.")) and target != module:
                edges.setdefault((module, target), f"{path.relative_to(ROOT)}:{line}")
    return sources, edges


def test_every_module_has_a_layer():
    sources, _ = _graph()
    lost = sorted(m for m in sources if m != "tetherocp" and _layer(m) is None)
    assert not lost, f"modules without a layer (add them to LAYERS): {lost}"


def test_no_new_import_runs_up_the_layers():
    _, edges = _graph()
    upward = {}
    for (module, target), where in edges.items():
        if module == "tetherocp":
            continue
        low, high = _layer(module), _layer(target)
        if low is not None and high is not None and high > low:
            upward[(module, target)] = f"{where} ({LAYERS[low][0]} imports {LAYERS[high][0]})"
    new = {k: v for k, v in upward.items() if k not in KNOWN_UPWARD}
    assert not new, "imports from a higher layer: " + "; ".join(
        f"{m} -> {t} at {w}" for (m, t), w in sorted(new.items()))
    gone = KNOWN_UPWARD - set(upward)
    assert not gone, f"no longer upward, delete from KNOWN_UPWARD: {sorted(gone)}"


def test_a_folder_holds_one_layer():
    sources, _ = _graph()
    folders = {}
    for module, path in sources.items():
        if path.parent != PACKAGE:  # a subpackage: its folder is tetherocp/<name>/
            folders.setdefault(path.parent.relative_to(PACKAGE).parts[0], set()).add(module)
    mixed = {folder: sorted({LAYERS[_layer(m)][0] for m in modules if _layer(m) is not None})
             for folder, modules in folders.items()}
    mixed = {folder: layers for folder, layers in mixed.items() if len(layers) > 1}
    assert not mixed, f"folders holding more than one layer: {mixed}"


def test_the_model_agnostic_layers_import_no_model_and_no_settings():
    _, edges = _graph()
    found = sorted(f"{module} -> {target} at {where}" for (module, target), where in edges.items()
                   if any(fnmatchcase(module, p) for p in MODEL_AGNOSTIC)
                   and any(fnmatchcase(target, p) for p in TETHER_SPECIFIC))
    assert not found, "model-agnostic modules importing tether code: " + "; ".join(found)


def test_the_changelog_table_of_moved_modules_names_modules_that_exist():
    sources, _ = _graph()
    rows = re.findall(r"^\| `(tetherocp[\w.]*)` \| (.*) \|$", CHANGELOG.read_text(encoding="utf-8"),
                      flags=re.MULTILINE)
    assert rows, "CHANGELOG.md has no table of moved modules"
    for old, new in rows:
        modules = [m for m in re.findall(r"`(tetherocp[\w.]*)`", new) if m in sources]
        assert modules, f"CHANGELOG: {old} moved to {new!r}, which names no existing module"
        # An old path kept importable says so in its row.
        assert old not in sources or "re-export" in new, \
            f"CHANGELOG lists {old} as moved, but it is still a module"


def test_the_layer_reader_sees_relative_and_function_level_imports(tmp_path):
    pkg = tmp_path / "tetherocp" / "sub"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "mod.py").write_text(
        "from typing import TYPE_CHECKING\n"
        "from . import other\n"
        "from ..io import open_h5\n"
        "def f():\n"
        "    from tetherocp.cli import main\n"
        "if TYPE_CHECKING:\n"
        "    from tetherocp.report import x\n"
    )
    known = {"tetherocp.sub", "tetherocp.sub.mod", "tetherocp.sub.other", "tetherocp.io",
             "tetherocp.cli", "tetherocp.report"}
    found = {t for t, _ in _imports(pkg / "mod.py", "tetherocp.sub.mod", known)}
    assert found == {"typing", "tetherocp.sub.other", "tetherocp.io", "tetherocp.cli"}


def test_no_module_of_the_package_imports_its_root():
    # The root (tetherocp/__init__.py) is the public facade: it imports the settings and,
    # on first use, every upper layer, so a module that imports it reaches above itself.
    _, edges = _graph()
    into_root = sorted(f"{m} at {w}" for (m, t), w in edges.items()
                       if t == "tetherocp" and m != "tetherocp")
    assert not into_root, "imports of the package root: " + "; ".join(into_root)
