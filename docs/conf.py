"""Sphinx configuration of the sb3-causaldyna documentation.

Build: ``sphinx-build -W -b html docs docs/_build/html`` (``pip install -e ".[docs]"`` first).
The API reference is generated from the installed packages at build time (autosummary, recursive),
so it follows the code when modules move; ``tests/test_docs.py`` builds it with ``-W`` in CI.
"""

from __future__ import annotations

import sb3_causaldyna

project = "sb3-causaldyna"
author = "sb3-causaldyna developers"
copyright = "sb3-causaldyna developers, MIT License"
version = release = sb3_causaldyna.__version__

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.napoleon",
    "sphinx.ext.viewcode",
    "sphinx.ext.mathjax",
]

source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
templates_path = ["_templates"]
exclude_patterns = ["_build", "Thumbs.db", ".DS_Store"]

# MyST: ``$...$`` maths, ``:::`` fences, and anchors for ``[text](page.md#heading)`` links.
myst_enable_extensions = ["colon_fence", "dollarmath", "deflist"]
myst_heading_anchors = 3

# --- API reference -------------------------------------------------------------------------------
autosummary_generate = True
# Package ``__init__`` files re-export names of their submodules (``sb3_causaldyna.CausalDyna``):
# document every object once, where it is defined, and ignore ``__all__``.
autosummary_ignore_module_all = True
autosummary_imported_members = False
autodoc_default_options = {
    "members": True,
    "show-inheritance": True,
    "ignore-module-all": True,
    "member-order": "bysource",
}
autodoc_typehints = "description"
autodoc_typehints_description_target = "documented_params"
autodoc_class_signature = "mixed"
autodoc_preserve_defaults = True
# Methods that override Gymnasium's or SB3's without a docstring of their own (``step``, ``reset``) are
# left out rather than shown with the parent's docstring: those are written for other renderers and
# break the build's no-warning rule; their own documentation covers them.
autodoc_inherit_docstrings = False
# The docstrings use Sphinx's ``:param x:`` fields; napoleon only for the odd Google-style section.
napoleon_google_docstring = True
napoleon_numpy_docstring = False

# --- HTML ----------------------------------------------------------------------------------------
html_theme = "sphinx_rtd_theme"
html_title = f"sb3-causaldyna {release}"
html_static_path: list[str] = []
html_show_sourcelink = False
