"""Sphinx configuration of the sb3-cbear documentation.

Build it (warnings are errors, as in CI)::

    python -m sphinx -W --keep-going -b html docs docs/_build/html
"""

from __future__ import annotations

import os
import sys

# The package from this checkout (an editable install has it already; a plain checkout needs the path) and the
# docs folder itself (``_cli.py``, the parser sphinx-argparse reads).
HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
sys.path.insert(0, HERE)

import sb3_cbear  # noqa: E402

project = "sb3-cbear"
author = "sb3-cbear contributors"
copyright = "2025, sb3-cbear contributors"
version = release = sb3_cbear.__version__

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.viewcode",
    "myst_parser",
    "sphinxarg.ext",
]

source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
exclude_patterns = ["_build", "Thumbs.db", ".DS_Store"]

# MyST: $...$ maths is not used (the pages write formulas as text); headings get anchors for [](#...) links.
myst_enable_extensions = ["colon_fence", "deflist"]
myst_heading_anchors = 3

# autodoc: the docstrings use reST :param: fields (SB3's style); members in source order; type hints in the
# description, not in the (long) signature.
autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_typehints_description_target = "documented"
autodoc_default_options = {"show-inheritance": False}
autoclass_content = "class"

# "--out" in argparse help and prose stays two hyphens (no en dash); quotes are still curled.
smartquotes_action = "qe"

html_theme = "furo"
html_title = f"sb3-cbear {release}"
pygments_style = "sphinx"


# --- docstrings: "|" is the package's notation for "given" and "absolute value" (π(a|s), mean|Q|, 2·|A|), which reST
# reads as the start of a substitution reference (|name|). Escape it outside inline literals and literal blocks, so
# that every docstring renders as written; any other reST error in a docstring still fails the build.
def _escape_bars(text: str) -> str:
    parts = text.split("``")
    # even parts are outside ``inline literals``; a part inside one keeps its bars
    return "``".join(part.replace("|", "\\|") if i % 2 == 0 else part for i, part in enumerate(parts))


def _escape_docstring_bars(app, what, name, obj, options, lines: list[str]) -> None:  # noqa: ARG001
    literal_indent = None  # the indentation of the paragraph that opened a literal block (``::``), while inside it
    for i, line in enumerate(lines):
        stripped = line.strip()
        indent = len(line) - len(line.lstrip())
        if literal_indent is not None:
            if not stripped or indent > literal_indent:
                continue
            literal_indent = None
        lines[i] = _escape_bars(line)
        if stripped.endswith("::"):
            literal_indent = indent


# --- cross-references: nitpicky mode is off, since the docstrings and their type hints name many objects these pages
# do not document (numpy, torch, SB3 internals). A Python cross-reference written in the prose of a page of docs/
# must resolve, though: a broken one is a warning (an error in CI). Everything inside an object description (what
# autodoc renders from a docstring and its signature) is left out.
def _check_page_reference(app, env, node, contnode) -> None:
    from sphinx import addnodes
    from sphinx.util import logging

    if node.get("refdomain") != "py" or "docstring of" in (node.source or ""):  # a module docstring
        return None
    parent = node.parent
    while parent is not None:
        if isinstance(parent, addnodes.desc):
            return None
        parent = parent.parent
    logging.getLogger(__name__).warning(
        "unresolved Python reference %r in a docs page", node["reftarget"], location=node, type="ref", subtype="py"
    )
    return None


def setup(app):
    app.connect("autodoc-process-docstring", _escape_docstring_bars)
    app.connect("missing-reference", _check_page_reference)
