"""Sphinx configuration of the vsplan documentation (``make docs``: warnings are errors)."""

from __future__ import annotations

import sys
import types
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # document this tree's vsplan, not another installed copy

import vsplan  # noqa: E402

project = "vsplan"
author = "vsplan developers"
release = vsplan.__version__
version = release

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.doctest",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
    "numpydoc",
    "myst_parser",
]

source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
exclude_patterns = ["_build", "foxglove_layout.json"]
templates_path = ["_templates"]

# The API pages: one per module, generated from the package at build time.
autosummary_generate = True
autosummary_imported_members = False
# Each object is documented in the module that defines it (a package's __all__ re-exports are not repeated).
autodoc_default_options = {"members": True, "show-inheritance": True, "ignore-module-all": True}
autodoc_typehints = "none"  # the numpydoc sections give the types (with shapes and units)
autodoc_mock_imports: list[str] = []
numpydoc_show_class_members = False
numpydoc_validation_checks: set[str] = set()
numpydoc_xref_param_type = False

# The Markdown pages link to each other and to source files by relative path; headings get anchors.
myst_heading_anchors = 3
myst_enable_extensions = ["dollarmath", "colon_fence"]
suppress_warnings = ["myst.xref_missing"]  # links to source files (vsplan/..., tests/...) outside the docs tree

nitpicky = False
html_theme = "alabaster"
html_title = f"vsplan {release}"
html_static_path: list[str] = []

# The tutorial's code runs under sphinx.ext.doctest (make docs runs the doctest builder as well).
doctest_global_setup = "import numpy as np"


def _skip_type_aliases(app, what, name, obj, skip, options):  # noqa: ANN001, ANN202 - Sphinx's event signature
    """Leave out module-level type aliases (``tuple[...]``): autodoc cannot format them as classes."""
    if isinstance(obj, types.GenericAlias):
        return True
    return None


def setup(app):  # noqa: ANN001, ANN201
    app.connect("autodoc-skip-member", _skip_type_aliases)
