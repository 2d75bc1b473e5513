"""Sphinx configuration of the mpc_needle documentation (``pip install '.[docs]'``, then
``sphinx-build -W -b html docs docs/_build/html``)."""

from __future__ import annotations

import sys
from importlib import metadata
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent / "_ext"))

project = "mpc_needle"
author = "the mpc_needle developers"
copyright = "2026, the mpc_needle developers"
release = metadata.version("mpc-needle")
version = release

extensions = [
    "myst_parser",
    "numpydoc",
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.mathjax",
    "cli_reference",
]
source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
exclude_patterns = ["_build", "results/*-full.md", "results/*.md"]  # results are included where they are shown
myst_heading_anchors = 3
myst_enable_extensions = ["dollarmath"]
suppress_warnings = ["myst.header"]

autosummary_generate = True
autosummary_imported_members = False
autodoc_default_options = {"members": True, "undoc-members": False, "show-inheritance": True}
autodoc_typehints = "none"  # numpydoc renders the types of the docstrings' Parameters
numpydoc_show_class_members = False
numpydoc_class_members_toctree = False
numpydoc_xref_param_type = False


html_theme = "pydata_sphinx_theme"
html_title = f"mpc_needle {release}"
html_theme_options = {"navigation_depth": 2, "show_toc_level": 2}

_NORM = __import__("re").compile(r"(?<![A-Za-z0-9_|`])\|([^|`\n]{1,60}?)\|(?![A-Za-z0-9_|`])")


def _norms(app, what, name, obj, options, lines):
    """Docstrings write norms and magnitudes as ``|x|``, which reStructuredText reads as a substitution: render
    them as ‖x‖."""
    lines[:] = [_NORM.sub(r"‖\1‖", line) if "|" in line and not line.lstrip().startswith(("+", "|")) else line
                for line in lines]


def setup(app):
    app.connect("autodoc-process-docstring", _norms, priority=400)
