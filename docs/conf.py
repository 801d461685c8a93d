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
# quotes and ellipses only: "--" stays two hyphens (command lines in the generated captions
# and tables, e.g. "glossy_speed.py --whole-frame", were shown with an en dash)
smartquotes_action = "qe"

autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_default_options = {"exclude-members": "__init__"}
autoclass_content = "both"
napoleon_google_docstring = True
napoleon_numpy_docstring = False

html_theme = "alabaster"
html_title = "torch_sh"
html_static_path = ["_static"]  # custom.css: long names wrap in the sidebar
html_theme_options = {"description": "Real spherical harmonics for graphics and learning, "
                      "in PyTorch", "page_width": "1260px", "sidebar_width": "230px",
                      "body_max_width": "none", "fixed_sidebar": True}
html_sidebars = {"**": ["about.html", "navigation.html", "searchbox.html"]}

# Every cross-reference must resolve (with -W a broken one fails the build); references
# through a re-export (``torch_sh.sh_eval``) or from a module that imports the name are
# resolved to where it is documented (_reexport), and so is a short name that one documented
# object has. Torch's and the standard library's
# objects have no inventory here (no network at build time), and internals no page.
nitpicky = True
nitpick_ignore_regex = [
    ("py:.*", r"(?s)(torch|pathlib|numpy|np|os|typing|collections|argparse|kornia|plyfile|"
              r"e3nn)\..*"),
    ("py:.*", r"Tensor|Path|load_state_dict|state_dict|UserError"),  # torch's, the CLI's own
    ("py:.*", r"(.*\.)?_\w+(\..*)?"),                                  # internals
    ("py:attr", r".*\.[A-Z][A-Z0-9_]+"),                 # class constants (no docstrings)
]

FACTS = {}


def perf_role(name, rawtext, text, lineno, inliner, options=None, content=None):
    """``{perf}`key```: a figure of the Performance page's prose, read from the JSON."""
    if text not in FACTS:
        msg = inliner.reporter.error(f"no figure {text!r} in the benchmark results "
                                     f"(have {sorted(FACTS)})", line=lineno)
        return [inliner.problematic(rawtext, rawtext, msg)], [msg]
    return [nodes.Text(FACTS[text])], []


_ATTRIBUTE_DOCS = {}


def _keep_attribute_doc(app, what, name, obj, options, lines):
    """Napoleon reads an attribute's first line ``Words: more`` as ``type: description``
    (``#: Fields a file may hold: ...`` became the type "Fields a file may hold"); the
    library's constants and properties carry no such types: keep their text (restored by
    :func:`_docstrings`, after napoleon)."""
    if what in ("data", "attribute", "property"):
        _ATTRIBUTE_DOCS[name] = list(lines)


def _docstrings(app, what, name, obj, options, lines):
    """Docstrings introduce their examples with a line ending in ``:`` directly above the
    indented ``>>>`` lines (as :mod:`doctest` reads them); reST needs a blank line there.
    Module constants without a ``#:`` comment would show their type's docstring (``dict``'s
    for a dict): none then."""
    kept = _ATTRIBUTE_DOCS.pop(name, None)
    if kept and any(line.startswith(":type: ") and kept[0].startswith(line[7:] + ":")
                    for line in lines):
        lines[:] = kept
    if what in ("data", "attribute") and lines and type(obj).__doc__ and \
            "\n".join(lines).strip() == (inspect.getdoc(type(obj)) or "").strip():
        lines.clear()
        return
    for i in range(len(lines) - 1, 0, -1):
        here, above = lines[i].lstrip(), lines[i - 1].strip()
        if here.startswith(">>>") and above and not above.startswith((">>>", "...")):
            lines.insert(i, "")


def _canonical(target: str, modname: str | None, classname: str | None):
    """The documented name of what ``target`` names from ``modname`` (and ``classname``):
    ``torch_sh.sh_eval`` → ``torch_sh.basis.sh_eval``; None where nothing is found."""
    import importlib

    for cand in filter(None, [target, modname and classname and
                              f"{modname}.{classname}.{target}",
                              modname and f"{modname}.{target}"]):
        parts = cand.split(".")
        for i in range(len(parts), 0, -1):
            try:
                obj = importlib.import_module(".".join(parts[:i]))
            except ImportError:
                continue
            try:
                for attr in parts[i:]:
                    obj = getattr(obj, attr)
            except AttributeError:
                break
            if inspect.ismodule(obj):
                return obj.__name__
            mod, qual = getattr(obj, "__module__", None), getattr(obj, "__qualname__", None)
            if mod and qual:
                return f"{generate.public_module(mod, qual)}.{qual}"
            break
    return None


def _reexport(app, env, node, contnode):
    if node.get("refdomain") != "py":
        return None
    target = node["reftarget"]
    name = _canonical(target, node.get("py:module"), node.get("py:class"))
    py = env.get_domain("py")
    if name is None or name not in py.objects:  # a short name another module defines:
        ends = [n for n in py.objects if n.endswith("." + target)]  # resolve if unique
        name = ends[0] if len(ends) == 1 else None
    if name is None or name == target:
        return None
    return py.resolve_xref(env, node["refdoc"], app.builder, node["reftype"], name, node,
                           contnode)


def _generate(app):
    generate.generate()
    FACTS.update(generate.performance_facts())


def setup(app):
    app.connect("builder-inited", _generate)
    app.connect("missing-reference", _reexport)
    app.add_role("perf", perf_role)
    app.connect("autodoc-process-docstring", _keep_attribute_doc, priority=400)  # napoleon: 500
    app.connect("autodoc-process-docstring", _docstrings, priority=600)
    return {"parallel_read_safe": True}
