"""The built documentation site, read as a visitor would.

``make docs`` builds the site and then runs this file with ``TETHEROCP_DOCS_SITE`` pointing
at it (``docs/_build/html``). Every internal link (``href``) and every image or script
(``src``) of every page must resolve to a file of the site, and a link's ``#anchor`` to an
element of its target page; no page may load a script, style sheet or image from the
network (the site is read offline). Without the variable the checks of the built site are
skipped, since building it needs the ``docs`` extra and a minute; the checker itself is
tested on a small site made here, so that it is known to catch what it looks for.
"""

from __future__ import annotations

import os
import re
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import unquote, urlsplit

import pytest

SITE_VARIABLE = "TETHEROCP_DOCS_SITE"

#: Attributes that load something into the page (checked for remote addresses too).
_LOADS = {("img", "src"), ("script", "src"), ("source", "src"), ("link", "href"),
          ("iframe", "src"), ("video", "src"), ("audio", "src")}


class _Page(HTMLParser):
    """The anchors a page defines and the addresses it refers to."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.ids: set[str] = set()
        self.refs: list[tuple[str, str, str]] = []  # (tag, attribute, address)

    def handle_starttag(self, tag, attrs):
        for name, value in attrs:
            if value is None:
                continue
            if name == "id" or (tag == "a" and name == "name"):
                self.ids.add(value)
            elif name in ("href", "src") and tag != "base":
                self.refs.append((tag, name, value))


def _parse(path: Path) -> _Page:
    page = _Page()
    page.feed(path.read_text(encoding="utf-8", errors="replace"))
    return page


def site_problems(site: Path) -> list[str]:
    """Every broken internal link or image, missing anchor and remote load of a site.

    Parameters
    ----------
    site : pathlib.Path
        The root of a built HTML site.

    Returns
    -------
    list of str
        One line per problem (page, address, what is wrong); empty for a sound site.
    """
    site = site.resolve()
    pages = sorted(site.rglob("*.html"))
    parsed = {p: _parse(p) for p in pages}
    problems = []
    for page, content in parsed.items():
        where = page.relative_to(site)
        for tag, attr, address in content.refs:
            parts = urlsplit(address)
            if parts.scheme in ("http", "https") or address.startswith("//"):
                if (tag, attr) in _LOADS and not (tag == "link" and _is_plain_link(address)):
                    problems.append(f"{where}: <{tag} {attr}> loads {address} from the network")
                continue
            if parts.scheme in ("mailto", "javascript", "data") or parts.scheme:
                continue
            target = page if not parts.path else (page.parent / unquote(parts.path)).resolve()
            if target.is_dir():
                target = target / "index.html"
            if not target.is_relative_to(site):
                problems.append(f"{where}: {address} points outside the site")
                continue
            if not target.is_file():
                problems.append(f"{where}: {address} does not resolve ({target.relative_to(site)})")
                continue
            fragment = unquote(parts.fragment)
            if fragment and target.suffix == ".html":
                ids = parsed[target].ids if target in parsed else _parse(target).ids
                if fragment not in ids:
                    problems.append(f"{where}: {address}: no anchor #{fragment} in "
                                    f"{target.relative_to(site)}")
    return problems


def _is_plain_link(address: str) -> bool:
    """A ``<link>`` that only names a page (canonical, author) loads nothing; style sheets,
    scripts and icons are told apart by their extension."""
    return not re.search(r"\.(css|js|png|svg|ico|woff2?|ttf)(\?|#|$)", address)


# -- the checker, on a site made here ------------------------------------------------------
def _write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")


def test_the_checker_accepts_a_sound_site(tmp_path):
    _write(tmp_path / "index.html",
           '<a href="guide/a.html#part">a</a><a href="#top" id="top">top</a>'
           '<img src="_images/f.png"><a href="https://example.org/x">out</a>')
    _write(tmp_path / "guide" / "a.html", '<h1 id="part">A</h1><a href="../index.html">up</a>')
    _write(tmp_path / "_images" / "f.png", "png")
    assert site_problems(tmp_path) == []


def test_the_checker_finds_broken_links_missing_anchors_and_remote_loads(tmp_path):
    _write(tmp_path / "index.html",
           '<a href="missing.html">x</a><a href="a.html#nowhere">y</a>'
           '<img src="_images/gone.png"><script src="https://cdn.example.org/m.js"></script>'
           '<a href="../outside.html">z</a>')
    _write(tmp_path / "a.html", '<p id="here">a</p>')
    found = "\n".join(site_problems(tmp_path))
    assert "missing.html does not resolve" in found
    assert "no anchor #nowhere" in found
    assert "_images/gone.png does not resolve" in found
    assert "loads https://cdn.example.org/m.js from the network" in found
    assert "points outside the site" in found


# -- the built site ------------------------------------------------------------------------
@pytest.fixture(scope="module")
def site() -> Path:
    value = os.environ.get(SITE_VARIABLE)
    if not value:
        pytest.skip(f"{SITE_VARIABLE} is not set: `make docs` builds the site and runs this "
                    "file on it")
    path = Path(value)
    assert (path / "index.html").is_file(), f"{SITE_VARIABLE}={value} holds no built site"
    return path


def test_every_internal_link_and_image_of_the_site_resolves(site):
    problems = site_problems(site)
    assert not problems, f"{len(problems)} problems:\n" + "\n".join(problems[:50])


def test_the_site_has_every_page_of_its_table_of_contents(site):
    expected = ["index", "getting_started", "cli", "readings", "settings", "formats", "testing",
                "benchmarks", "api/index", "auto_examples/index"]
    expected += [f"guide/{name}" for name in ("files", "models", "periodic", "continuation",
                                              "estimation", "consistency", "control",
                                              "optimal", "codegen", "sweeps")]
    missing = [name for name in expected if not (site / f"{name}.html").is_file()]
    assert not missing, missing


def test_the_settings_page_lists_every_key_of_every_table(site):
    from tetherocp.problem import _ALL_TABLES
    from tetherocp.scenario import TABLES

    text = (site / "settings.html").read_text(encoding="utf-8")
    missing = [f"[{table}] {key}" for tables in (_ALL_TABLES, TABLES)
               for table, cls in tables.items() for key in cls.keys_declared()
               if f'<span class="pre">{key}</span>' not in text]
    assert not missing, missing


def test_every_gallery_example_ran_and_drew_a_figure(site):
    examples = sorted(Path(__file__).resolve().parent.parent.glob("docs/examples/plot_*.py"))
    assert examples, "docs/examples holds no plot_*.py"
    for example in examples:
        page = site / "auto_examples" / f"{example.stem}.html"
        assert page.is_file(), f"{example.name} has no gallery page"
        images = [src for tag, _, src in _parse(page).refs
                  if tag == "img" and f"sphx_glr_{example.stem}_" in src]
        assert images, f"{page.name} shows no figure of {example.name}"


def test_the_api_reference_documents_the_public_packages(site):
    for module in ("tetherocp", "tetherocp.models", "tetherocp.periodic",
                   "tetherocp.collocation", "tetherocp.estimation",
                   "tetherocp.estimation.consistency", "tetherocp.estimation.tuning",
                   "tetherocp.estimation.ensemble", "tetherocp.control",
                   "tetherocp.simulation", "tetherocp.codegen", "tetherocp.onboard",
                   "tetherocp.sweep"):
        page = site / "api" / f"{module}.html"
        assert page.is_file(), module
        ids = _parse(page).ids
        assert any(i.startswith(f"{module}.") for i in ids), f"{module}: no object documented"


#: Public names of a documented package that its page leaves to another, with the reason.
_DOCUMENTED_ELSEWHERE = {
    # a subpackage: its own page; the reader of every result file, at home (tetherocp.results)
    "tetherocp": {"periodic", "load_any"},
    # re-exported from the model-agnostic core, documented at home (tetherocp.collocation)
    "tetherocp.periodic": {"CollocationResult", "LGLGrid", "PeriodicCollocation",
                           "barycentric_interpolate", "barycentric_weights",
                           "floquet_exponents", "floquet_multipliers", "interpolation_matrix",
                           "lgl", "lgl_barycentric_weights", "lgl_diff_matrix", "lgl_nodes",
                           "lgl_weights", "monodromy_by_integration"},
}


def test_every_public_function_and_class_of_a_documented_module_is_on_its_page(site):
    import importlib
    import inspect

    pages = sorted((site / "api").glob("tetherocp*.html"))
    assert pages
    missing = []
    for page in pages:
        module = importlib.import_module(page.stem)
        ids = _parse(page).ids
        for name in getattr(module, "__all__", ()):
            obj = getattr(module, name)
            if not (inspect.isfunction(obj) or inspect.isclass(obj)):
                continue  # constants are documented where a comment describes them
            if name in _DOCUMENTED_ELSEWHERE.get(page.stem, ()):
                continue
            if f"{page.stem}.{name}" not in ids:
                missing.append(f"{page.stem}.{name}")
    assert not missing, missing


def test_the_screenshots_are_images_when_taken(site):
    folder = site / "_screenshots"
    if not folder.is_dir():
        pytest.skip("no screenshots in the site (no chromium where it was built)")
    for name in ("index.png", "gallery.png"):
        data = (folder / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n", name
        assert len(data) > 10_000, f"{name} is {len(data)} bytes: a blank page?"
