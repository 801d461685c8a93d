"""Sphinx configuration of the torch_sh site: ``make docs`` builds it into docs/_build/html
with warnings as errors. Pages are MyST Markdown; the API pages, the Performance page's
tables and the import graph are generated on every build (``docs/_ext/generate.py``)."""

import inspect
import sys
from pathlib import Path

from docutils import nodes

DOCS = Path(__file__).resolve().parent
sys.path[:0] = [str(DOCS.parent), str(DOCS / "_ext")]

import generate  # noqa: E402

import torch_sh  # noqa: E402

project = "torch_sh"
author = "the torch_sh authors"
copyright = "torch_sh authors"
release = version = torch_sh.__version__

extensions = ["myst_parser", "sphinx.ext.autodoc", "sphinx.ext.napoleon",
              "sphinx.ext.mathjax"]
source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
exclude_patterns = ["_build", "_generated/tables", "_generated/summaries",
                    "_generated/*.md"]
myst_enable_extensions = ["colon_fence", "dollarmath"]
myst_heading_anchors = 3

autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_default_options = {"exclude-members": "__init__"}
autoclass_content = "both"
napoleon_google_docstring = True
napoleon_numpy_docstring = False

html_theme = "alabaster"
html_title = "torch_sh"
html_static_path = []
html_theme_options = {"description": "Real spherical harmonics for graphics and learning, "
                      "in PyTorch", "page_width": "1260px", "sidebar_width": "230px",
                      "body_max_width": "none", "fixed_sidebar": True}
html_sidebars = {"**": ["about.html", "navigation.html", "searchbox.html"]}

nitpicky = False

FACTS = {}


def perf_role(name, rawtext, text, lineno, inliner, options=None, content=None):
    """``{perf}`key```: a figure of the Performance page's prose, read from the JSON."""
    if text not in FACTS:
        msg = inliner.reporter.error(f"no figure {text!r} in the benchmark results "
                                     f"(have {sorted(FACTS)})", line=lineno)
        return [inliner.problematic(rawtext, rawtext, msg)], [msg]
    return [nodes.Text(FACTS[text])], []


def _docstrings(app, what, name, obj, options, lines):
    """Docstrings introduce their examples with a line ending in ``:`` directly above the
    indented ``>>>`` lines (as :mod:`doctest` reads them); reST needs a blank line there.
    Module constants without a ``#:`` comment would show their type's docstring (``dict``'s
    for a dict): none then."""
    if what in ("data", "attribute") and lines and type(obj).__doc__ and \
            "\n".join(lines).strip() == (inspect.getdoc(type(obj)) or "").strip():
        lines.clear()
        return
    for i in range(len(lines) - 1, 0, -1):
        here, above = lines[i].lstrip(), lines[i - 1].strip()
        if here.startswith(">>>") and above and not above.startswith((">>>", "...")):
            lines.insert(i, "")


def _generate(app):
    generate.generate()
    FACTS.update(generate.performance_facts())


def setup(app):
    app.connect("builder-inited", _generate)
    app.add_role("perf", perf_role)
    app.connect("autodoc-process-docstring", _docstrings, priority=600)
    return {"parallel_read_safe": True}
