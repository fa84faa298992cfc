"""Sphinx configuration of the tetherocp documentation (``make docs``).

The build is offline: no intersphinx, no remote images or scripts, no math renderer from a
CDN (the pages write their formulas as text). The example gallery runs the scripts in
``docs/examples`` on every build; the settings reference is generated from the settings
classes (``docs/_ext/settings_reference.py``).
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE / "_ext"))

# The gallery draws with Agg, never a window; one BLAS thread as in the Makefile.
os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import tetherocp  # noqa: E402

project = "tetherocp"
author = "the tetherocp developers"
copyright = f"{time.gmtime().tm_year}, {author}"
release = tetherocp.__version__
version = release

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "numpydoc",
    "sphinx_gallery.gen_gallery",
    "settings_reference",
]

exclude_patterns = ["_build", "examples/README.rst"]
templates_path = []
root_doc = "index"
default_role = "literal"
nitpicky = False

# -- autodoc and numpydoc ------------------------------------------------------------------
autodoc_default_options = {"member-order": "bysource"}
autodoc_typehints = "none"          # the numpydoc sections carry the types
autosummary_generate = False        # the API pages are written by hand, one per module
numpydoc_show_class_members = False  # members are documented by autodoc, not listed twice
numpydoc_class_members_toctree = False
numpydoc_xref_param_type = False
numpydoc_validation_checks = set()

# -- the example gallery -------------------------------------------------------------------
sphinx_gallery_conf = {
    "examples_dirs": "examples",
    "gallery_dirs": "auto_examples",
    "filename_pattern": r"/plot_",
    "abort_on_example_error": True,
    "only_warn_on_example_error": False,
    "download_all_examples": False,
    "show_signature": False,
    "show_memory": False,
    "remove_config_comments": True,
    "within_subsection_order": "gallery_order.ExampleOrder",
    "image_scrapers": ("matplotlib",),
    "reset_modules": ("matplotlib",),
    "capture_repr": (),
    "plot_gallery": "True",
    # The timing pages load jQuery and DataTables from a CDN: not in an offline site.
    "write_computation_times": False,
}

# -- HTML ----------------------------------------------------------------------------------
html_theme = "alabaster"
html_title = f"tetherocp {release}"
html_static_path = ["_static"]
html_css_files = ["tetherocp.css"]
html_theme_options = {
    "description": "Estimation and control of electrodynamic tethers with CasADi",
    "page_width": "1180px",
    "sidebar_width": "240px",
    "fixed_sidebar": False,
    "show_powered_by": False,
}
html_sidebars = {"**": ["about.html", "navigation.html", "relations.html", "searchbox.html"]}
html_last_updated_fmt = "%Y-%m-%d"
html_copy_source = True
