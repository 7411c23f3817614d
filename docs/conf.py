"""Sphinx configuration of formation-gym's documentation (furo theme, MyST Markdown, autodoc).

Build: ``sphinx-build -W --keep-going -b html docs docs/_build`` (what scripts/test runs; every
warning, a broken reference included, is an error). The reference tables under ``generated/``
are written by ``docs/gen.py`` from the core and committed; ``tests/test_docs.py`` fails when
they differ from what it writes now.
"""

from __future__ import annotations

import re

import formation_gym

project = "formation-gym"
author = "the formation-gym authors"
copyright = "2026, the formation-gym authors"
release = formation_gym.__version__
version = release

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
]
source_suffix = {".md": "markdown", ".rst": "restructuredtext"}
exclude_patterns = ["_build", "generated/*.md"]  # the generated tables are included by the pages
root_doc = "index"

myst_enable_extensions = ["dollarmath", "colon_fence", "deflist"]
myst_heading_anchors = 3

# The optional extras' libraries are not needed to document the modules that use them.
autodoc_mock_imports = [
    "torch",
    "ray",
    "stable_baselines3",
    "torchrl",
    "tensordict",
    "supersuit",
    "dm_env_rpc",
    "dm_env",
    "grpc",
    "google.protobuf",
    "google.rpc",
]
autodoc_default_options = {"members": True, "show-inheritance": True}
autodoc_member_order = "bysource"
autodoc_typehints = "description"
# A subclass's method without a docstring shows nothing rather than its base class's text
# (Gymnasium's and PettingZoo's docstrings are written for their own sites).
autodoc_inherit_docstrings = False
napoleon_google_docstring = True
napoleon_numpy_docstring = False

html_theme = "furo"
html_title = f"formation-gym {release}"
html_static_path: list[str] = []


def _core_markdown(app, what, name, obj, options, lines):
    """The compiled module's docstrings are Rust doc comments: Markdown, whose `code` is a
    literal (``code`` in reStructuredText)."""
    owner = getattr(obj, "__objclass__", obj)
    if name.startswith("formation_gym._core") or getattr(owner, "__module__", None) == "formation_gym._core":
        lines[:] = [re.sub(r"(?<!`)`([^`]+)`(?!`)", r"``\1``", line) for line in lines]


def setup(app):
    app.connect("autodoc-process-docstring", _core_markdown)
