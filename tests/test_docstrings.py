"""Every public name has a numpydoc docstring that documents its parameters and its result.

What is public: in a module with ``__all__``, the functions and classes it names that are
defined in that module (a name re-exported by a package is checked once, at its home); in
a module without ``__all__``, its functions and classes whose names do not start with an
underscore; in a public class, the methods it defines itself whose names do not start with
an underscore, and its properties.

What is required, read with numpydoc's own parser (:mod:`numpydoc.docscrape`):

- a docstring that parses as numpydoc;
- a ``Parameters`` section with an entry for every parameter but ``self`` and ``cls``
  (``*args`` and ``**kwargs`` included, private ``_name`` ones excepted); a class documents
  its constructor's parameters in its own docstring, under ``Parameters`` or, for the
  fields of a data class, ``Attributes``; a settings table (a
  :class:`tetherocp.settings.Table` data class) documents each field with the description
  its :func:`~tetherocp.settings.setting` declaration gives instead;
- a ``Returns`` section when the function returns something: its return annotation is not
  ``None``, or, without one, a ``return`` statement gives a value. A generator documents
  what it yields under ``Yields`` (a context manager's bare ``yield`` gives nothing).
  Properties read as attributes and need neither.
"""

from __future__ import annotations

import ast
import contextlib
import dataclasses
import inspect
import textwrap
import warnings

import pytest
from numpydoc.docscrape import NumpyDocString

from tests.conftest import package_modules
from tetherocp.settings import Table, setting

_NO_RESULT = {"None", "NoReturn", "Never"}


MODULES = package_modules()


def _public_objects(module):
    """(qualified name, object, kind) of the module's public functions, classes, methods."""
    names = getattr(module, "__all__", None)
    if names is None:
        names = [n for n in vars(module) if not n.startswith("_")]
    for name in names:
        obj = getattr(module, name, None)
        if not (inspect.isfunction(obj) or inspect.isclass(obj)) or \
                getattr(obj, "__module__", None) != module.__name__:
            continue
        if inspect.isfunction(obj):
            yield f"{module.__name__}.{name}", obj, "function"
            continue
        yield f"{module.__name__}.{name}", obj, "class"
        for attr, member in vars(obj).items():
            if attr.startswith("_"):
                continue
            if isinstance(member, property):
                yield f"{module.__name__}.{name}.{attr}", member, "property"
            elif isinstance(member, staticmethod | classmethod):
                yield f"{module.__name__}.{name}.{attr}", member.__func__, "method"
            elif inspect.isfunction(member):
                yield f"{module.__name__}.{name}.{attr}", member, "method"


def _function_node(fn) -> ast.FunctionDef | ast.AsyncFunctionDef | None:
    try:
        source = textwrap.dedent(inspect.getsource(fn))
    except (OSError, TypeError):
        return None
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) and node.name == fn.__name__:
            return node
    return None


def _own_nodes(node):
    """The nodes of a function's body, not those of the functions and classes inside it."""
    for child in ast.iter_child_nodes(node):
        if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda | ast.ClassDef):
            continue
        yield child
        yield from _own_nodes(child)


def _result(fn) -> str | None:
    """``"Yields"``, ``"Returns"`` or None: which section the function's result needs."""
    node = _function_node(fn)
    body = list(_own_nodes(node)) if node is not None else []
    yields = [n for n in body if isinstance(n, ast.Yield | ast.YieldFrom)]
    if yields:
        # A context manager's bare ``yield`` hands over nothing to document.
        gives = any(isinstance(n, ast.YieldFrom) or n.value is not None for n in yields)
        return "Yields" if gives else None
    annotation = fn.__annotations__.get("return")
    if annotation is not None:
        text = annotation if isinstance(annotation, str) else getattr(annotation, "__name__", "")
        return None if text in _NO_RESULT else "Returns"
    gives = any(isinstance(n, ast.Return) and n.value is not None
                and not (isinstance(n.value, ast.Constant) and n.value.value is None)
                for n in body)
    return "Returns" if gives else None


def _parse(doc: str) -> NumpyDocString:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # an unknown section is a typo, not a section
        return NumpyDocString(doc)


def _names(entries) -> set[str]:
    return {n.strip().lstrip("*") for entry in entries for n in entry.name.split(",")}


def _undescribed_settings(table: type) -> list[str]:
    """The fields of a settings table whose ``setting()`` declaration gives no description."""
    return [f.name for f in dataclasses.fields(table)
            if not str(f.metadata.get("allowed") or "").strip()]


def _problems(qualname: str, obj, kind: str) -> list[str]:
    doc = inspect.getdoc(obj.fget if kind == "property" else obj)
    if not doc:
        return [f"{qualname}: no docstring"]
    try:
        parsed = _parse(doc)
    except (ValueError, UserWarning) as exc:
        return [f"{qualname}: not numpydoc ({exc})"]
    if kind == "property":
        return []
    if kind == "class":
        init = vars(obj).get("__init__")
        if init is None:
            return []
        if issubclass(obj, Table) and dataclasses.is_dataclass(obj):
            # A settings table's keys are documented by their setting() descriptions, which
            # the settings reference (docs/settings.rst) prints; a docstring would only
            # repeat them. Every field must have one.
            missing = _undescribed_settings(obj)
            return [f"{qualname}: no setting() description for {', '.join(missing)}"] \
                if missing else []
        target, documented = init, _names(parsed["Parameters"]) | _names(parsed["Attributes"])
    else:
        target, documented = obj, _names(parsed["Parameters"])
    problems = []
    lacking = [p for p in inspect.signature(target).parameters
               if p not in ("self", "cls") and not p.startswith("_") and p not in documented]
    if lacking:
        problems.append(f"{qualname}: Parameters lacks {', '.join(lacking)}")
    if kind != "class":
        section = _result(obj)
        if section == "Yields" and not (parsed["Yields"] or parsed["Returns"]):
            problems.append(f"{qualname}: no Yields section")
        elif section == "Returns" and not parsed["Returns"]:
            problems.append(f"{qualname}: no Returns section")
    return problems


@pytest.mark.parametrize("module", MODULES, ids=lambda m: m.__name__)
def test_every_public_name_documents_its_parameters_and_result(module):
    problems = [p for args in _public_objects(module) for p in _problems(*args)]
    assert not problems, "numpydoc sections missing:\n" + "\n".join(problems)


def test_the_check_reads_sections_and_results():
    def documented(a, *args, b=1, **kwargs) -> int:
        """Summary.

        Parameters
        ----------
        a, b : float
            Two.
        *args
            More.
        **kwargs
            Options.

        Returns
        -------
        int
            A count.
        """
        return 1

    def undocumented(a, b):
        """Summary.

        Parameters
        ----------
        a : float
            One.
        """
        return a + b

    def generator(n: int):
        """Summary.

        Parameters
        ----------
        n : int
            How many.

        Yields
        ------
        int
            Each.
        """
        yield from range(n)

    @contextlib.contextmanager
    def block():
        """Summary."""
        yield

    def quiet(x) -> None:
        """Summary.

        Parameters
        ----------
        x : object
            Anything.
        """

    assert _problems("documented", documented, "function") == []
    assert _problems("undocumented", undocumented, "function") == [
        "undocumented: Parameters lacks b", "undocumented: no Returns section"]
    assert _result(generator) == "Yields" and _problems("generator", generator, "function") == []
    assert _result(quiet) is None and _problems("quiet", quiet, "function") == []
    assert _result(block.__wrapped__) is None


def test_a_settings_table_documents_its_fields_by_their_settings():
    @dataclasses.dataclass(frozen=True)
    class Described(Table):
        """Summary."""

        step_s: float = setting(1.0, "a step > 0 s", lambda v: v > 0)

    @dataclasses.dataclass(frozen=True)
    class Undescribed(Table):
        """Summary."""

        step_s: float = setting(1.0, "a step > 0 s")
        seed: int = setting(0, " ")
        plain: int = 0

    assert _problems("Described", Described, "class") == []
    assert _problems("Undescribed", Undescribed, "class") == [
        "Undescribed: no setting() description for seed, plain"]
