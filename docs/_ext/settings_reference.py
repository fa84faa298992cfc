"""The settings reference page, generated when the documentation is built.

:func:`tetherocp.scenario.settings_reference` writes every key of problem and scenario
files as Markdown tables, from the settings classes that hold each key's one default and
check. This extension turns that text into reStructuredText (one section and one table per
file table) for the directive ``.. tetherocp-settings-reference::``, so the page is made
from the classes at every build and cannot go stale.

The conversion is lossless: :func:`markdown_from_rst` turns :func:`settings_rst`'s output
back into the very text of ``settings_reference()``, which the test suite checks
(``tests/test_conventions.py``). Nothing here imports Sphinx at module level, so the test
suite can import it without the documentation tools.
"""

from __future__ import annotations

import re

#: Marks a generated table's header row and its cells in the reStructuredText.
_HEADER = ("key", "type", "default", "allowed")
_TITLE = re.compile(r"^\*\*(problem|scenario) `\[(\w+)\]`\*\*$")


def _code_to_rst(cell: str) -> str:
    """Markdown inline code (`x`) as reStructuredText inline literals (``x``)."""
    return re.sub(r"`([^`]+)`", r"``\1``", cell)


def _code_to_markdown(cell: str) -> str:
    return re.sub(r"``([^`]+)``", r"`\1`", cell)


def settings_rst(text: str | None = None) -> str:
    """The settings reference as reStructuredText sections with list tables.

    Parameters
    ----------
    text : str, optional
        The Markdown reference; default: ``tetherocp.scenario.settings_reference()``.

    Returns
    -------
    str
        One section per file table (``problem [tether]`` …), each holding a
        ``list-table`` of key, type, default and what is allowed.
    """
    if text is None:
        from tetherocp.scenario import settings_reference

        text = settings_reference()
    out: list[str] = []
    for line in text.splitlines():
        title = _TITLE.match(line)
        if title:
            heading = f"{title.group(1)} ``[{title.group(2)}]``"
            out += [heading, "-" * len(heading), "",
                    ".. list-table::", "   :header-rows: 1", "   :class: settings-reference", ""]
        elif line.startswith("| ---"):
            continue
        elif line.startswith("| "):
            cells = [c.strip() for c in line.strip()[1:-1].split(" | ")]
            if len(cells) != len(_HEADER):
                raise ValueError(f"settings reference row with {len(cells)} cells: {line!r}")
            out += [f"   * - {_code_to_rst(cells[0])}"]
            out += [f"     - {_code_to_rst(c)}" for c in cells[1:]]
        elif line.strip():
            raise ValueError(f"unexpected line in the settings reference: {line!r}")
        else:
            out.append("")
    return "\n".join(out).rstrip() + "\n"


def markdown_from_rst(rst: str) -> str:
    """The Markdown text :func:`settings_rst` was made from (its inverse).

    Parameters
    ----------
    rst : str
        Output of :func:`settings_rst`.

    Returns
    -------
    str
        The Markdown reference, as ``settings_reference()`` writes it.
    """
    lines: list[str] = []
    rows: list[list[str]] = []

    def flush():
        for i, row in enumerate(rows):
            lines.append("| " + " | ".join(row) + " |")
            if i == 0:
                lines.append("| " + " | ".join(["---"] * len(row)) + " |")
        if rows:
            lines.append("")
        rows.clear()

    source = rst.splitlines()
    for k, line in enumerate(source):
        nxt = source[k + 1] if k + 1 < len(source) else ""
        if nxt and set(nxt) == {"-"} and len(nxt) == len(line):
            flush()
            kind, table = re.fullmatch(r"(\w+) ``\[(\w+)\]``", line).groups()
            lines += [f"**{kind} `[{table}]`**", ""]
        elif line.startswith("   * - "):
            rows.append([_code_to_markdown(line[len("   * - "):])])
        elif line.startswith("     - "):
            rows[-1].append(_code_to_markdown(line[len("     - "):]))
    flush()
    return "\n".join(lines).rstrip() + "\n"


def setup(app):
    """Register ``.. tetherocp-settings-reference::`` with Sphinx.

    Parameters
    ----------
    app : sphinx.application.Sphinx
        The application.

    Returns
    -------
    dict
        The extension's metadata.
    """
    from docutils import nodes
    from docutils.statemachine import StringList
    from sphinx.util.docutils import SphinxDirective
    from sphinx.util.nodes import nested_parse_with_titles

    class SettingsReference(SphinxDirective):
        """The generated tables, parsed in place."""

        has_content = False

        def run(self):
            import tetherocp.problem
            import tetherocp.scenario
            import tetherocp.settings

            for module in (tetherocp.problem, tetherocp.scenario, tetherocp.settings):
                self.env.note_dependency(module.__file__)
            node = nodes.section()
            node.document = self.state.document
            content = StringList(settings_rst().splitlines(), source="<settings reference>")
            nested_parse_with_titles(self.state, content, node)
            return node.children

    app.add_directive("tetherocp-settings-reference", SettingsReference)
    return {"version": "1", "parallel_read_safe": True, "parallel_write_safe": True}
