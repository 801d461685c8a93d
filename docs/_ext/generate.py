"""Pages generated at build time (into ``docs/_generated/``), so that none goes stale.

* ``api/*.rst``: one page per public module (no ``_`` in its dotted name) with its
  docstring and every name of its ``__all__``; a name defined elsewhere (a re-export)
  links to its home page. ``api/index.rst``: the modules with their first lines.
* ``tables/NAME.md``: the tables of ``benchmarks/results/NAME.json`` that the Performance
  page shows (``benchmarks/report.py``'s :func:`generated_tables`), each with its source.
* figures quoted in the Performance page's prose come from the JSON through
  :func:`performance_facts` and the ``{perf}`` role (``docs/conf.py``).
* ``summaries/NAME.md``: the benchmarks' short Markdown summaries, headings made captions.
* ``presets.md``: the G-buffer channel presets of :data:`torch_sh.data.PRESETS`.
* ``commands.md``: the ``torch-sh`` subcommands and their options, from the parser.
* ``imports.png``: the import graph of the package (``docs/_ext/imports.py``).

Run by ``docs/conf.py`` on every build; ``tests/test_docs.py`` calls the same functions.
"""

from __future__ import annotations

import argparse
import ast
import functools
import importlib
import importlib.util
import inspect
import pkgutil
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
DOCS = ROOT / "docs"
OUT = DOCS / "_generated"
RESULTS = ROOT / "benchmarks" / "results"


# ----------------------------------------------------------------------------- API
@functools.lru_cache(maxsize=1)
def public_modules() -> tuple[str, ...]:
    """Dotted names of torch_sh's public modules: the package and every submodule without
    a leading underscore in its path; deprecated aliases (a module docstring starting with
    "Deprecated") left out, and so are the modules of the command line's package
    (``torch_sh.cli.*``: the commands, documented by their ``--help``, and the dataset
    jobs, documented as :mod:`torch_sh.jobs`, which re-exports them)."""
    import torch_sh

    names = ["torch_sh"] + sorted(
        m.name for m in pkgutil.walk_packages(torch_sh.__path__, "torch_sh.")
        if not any(p.startswith("_") for p in m.name.split(".")[1:])
        and not m.name.startswith("torch_sh.cli."))
    return tuple(n for n in names if not _is_deprecated(n))


def deprecated_modules() -> list[str]:
    """Public modules whose docstring starts with "Deprecated" (kept working, warned)."""
    import torch_sh

    return [m.name for m in pkgutil.walk_packages(torch_sh.__path__, "torch_sh.")
            if not any(p.startswith("_") for p in m.name.split(".")[1:])
            and _is_deprecated(m.name)]


def _is_deprecated(name: str) -> bool:
    spec = importlib.util.find_spec(name)
    src = Path(spec.origin).read_text(encoding="utf-8")
    doc = ast.get_docstring(ast.parse(src)) or ""
    return doc.startswith("Deprecated")


def _assigned(modname: str) -> set[str]:
    """Names bound at the top level of a module's source by an assignment."""
    src = Path(importlib.util.find_spec(modname).origin).read_text(encoding="utf-8")
    out = set()
    for node in ast.parse(src).body:
        targets = node.targets if isinstance(node, ast.Assign) else \
            [node.target] if isinstance(node, ast.AnnAssign) else []
        for t in targets:
            for n in ast.walk(t):
                if isinstance(n, ast.Name):
                    out.add(n.id)
    return out


def public_module(modname: str, qualname: str) -> str:
    """The public module ``modname.qualname`` is documented under: ``modname``, or, for an
    object defined in a private submodule (``torch_sh.rotation._wigner``), the nearest
    public package above it that exports the object under the same name
    (``torch_sh.rotation``)."""
    parts = modname.split(".")
    if not any(p.startswith("_") for p in parts[1:]):
        return modname
    top = qualname.split(".")[0]
    obj = getattr(importlib.import_module(modname), top, None)
    for i in range(len(parts) - 1, 0, -1):
        if obj is not None and not any(p.startswith("_") for p in parts[1:i]) and \
                getattr(importlib.import_module(".".join(parts[:i])), top, None) is obj:
            return ".".join(parts[:i])
    return modname


def home(modname: str, name: str) -> tuple[str, str]:
    """``(kind, module)`` of ``modname.name``: kind ``module``, ``function``, ``class`` or
    ``data``; module: where it is documented: where it is defined, or ``modname`` for
    what an internal module defines."""
    mod = importlib.import_module(modname)
    obj = getattr(mod, name)
    if inspect.ismodule(obj):
        return "module", obj.__name__
    if inspect.isclass(obj) or inspect.isfunction(obj) or inspect.isbuiltin(obj):
        kind = "class" if inspect.isclass(obj) else "function"
        where = public_module(getattr(obj, "__module__", modname), name)
        if where in public_modules() and getattr(sys.modules.get(where), name, None) is obj:
            return kind, where
        return kind, modname  # defined in an internal module: documented where exported
    if name in _assigned(modname):
        return "data", modname
    for other in public_modules():
        if other != modname and name in _assigned(other) and \
                getattr(importlib.import_module(other), name, None) is obj:
            return "data", other
    return "data", modname


_DIRECTIVE = {"function": "autofunction", "class": "autoclass", "data": "autodata"}
_ROLE = {"function": "func", "class": "class", "data": "data", "module": "mod"}


def api_page(modname: str) -> str:
    """The reST of one module's API page."""
    mod = importlib.import_module(modname)
    own, elsewhere = [], []
    for name in getattr(mod, "__all__", []):
        kind, where = home(modname, name)
        (own if where == modname and kind != "module" else elsewhere).append((name, kind,
                                                                             where))
    lines = [modname, "=" * len(modname), "", f".. automodule:: {modname}", "   :no-members:",
             ""]
    if elsewhere:
        lines += ["Also here (documented where they are defined):", ""]
        for name, kind, where in elsewhere:
            target = where if kind == "module" else f"{where}.{name}"
            lines.append(f"* ``{modname}.{name}``: :{_ROLE[kind]}:`{target}`")
        lines.append("")
    for name, kind, _ in own + [(n, "data", modname) for n in referenced_constants(modname)]:
        lines.append(f".. {_DIRECTIVE[kind]}:: {modname}.{name}")
        if kind == "class":
            lines += ["   :members:", "   :show-inheritance:"]
        value = getattr(mod, name)
        if kind == "data" and not (isinstance(value, (int, float, str)) and
                                   len(repr(value)) <= 60):
            lines.append("   :no-value:")
        lines.append("")
    return "\n".join(lines)


def referenced_constants(modname: str) -> list[str]:
    """Top-level constants of a module that are not in its ``__all__`` but that its own
    docstrings refer to (``:data:`NAME```): documented too, so the references resolve."""
    mod = importlib.import_module(modname)
    src = Path(importlib.util.find_spec(modname).origin).read_text(encoding="utf-8")
    names = dict.fromkeys(re.findall(r":data:`~?(?:\.)?([A-Za-z]\w*)`", src))
    return [n for n in names if n not in getattr(mod, "__all__", []) and
            n in _assigned(modname) and hasattr(mod, n)]


def _first_line(modname: str) -> str:
    """A module docstring's first paragraph, its roles made literals (the index has no
    module context in which short names resolve)."""
    doc = inspect.getdoc(importlib.import_module(modname)) or ""
    text = doc.split("\n\n")[0].replace("\n", " ")
    return re.sub(r":\w+:`~?([^`]+)`", r"``\1``", text)


def write_api(out: Path = OUT / "api") -> list[str]:
    out.mkdir(parents=True, exist_ok=True)
    mods = public_modules()
    for m in mods:
        _write(out / f"{m}.rst", api_page(m))
    for m in deprecated_modules():
        _write(out / f"{m}.rst", f"{m}\n{'=' * len(m)}\n\n.. automodule:: {m}\n"
               "   :no-members:\n")
    index = ["API reference", "=============", "",
             "Every public module of ``torch_sh`` (no leading underscore) and every name in "
             "its ``__all__``, from the docstrings. Shapes and conventions follow "
             ":doc:`/conventions`.", "", ".. toctree::", "   :hidden:", ""]
    index += [f"   {m}" for m in (*mods, *deprecated_modules())]
    index += ["", ".. list-table::", "   :header-rows: 1", "   :widths: 30 70", "",
              "   * - module", "     - what it holds"]
    for m in mods:
        index += [f"   * - :mod:`{m}`", f"     - {_first_line(m)}"]
    _write(out / "index.rst", "\n".join(index) + "\n")
    return mods


# ----------------------------------------------------------------------------- tables
def report_module():
    """``benchmarks/report.py`` imported as a module."""
    if "_torch_sh_report" not in sys.modules:
        spec = importlib.util.spec_from_file_location("_torch_sh_report",
                                                      ROOT / "benchmarks" / "report.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = mod
        spec.loader.exec_module(mod)
    return sys.modules["_torch_sh_report"]


def _cell(v) -> str:
    return str(v).replace("|", "\\|")


def _plain(text: str) -> str:
    """A title or header without the project's work-item numbers ("issue 13's targets" →
    "targets"): the site speaks to users."""
    out = re.sub(r"\b[Ii]ssue \d+ target\b", "measure", text)
    out = re.sub(r"\b[Ii]ssue \d+(?:'s)? ", "", out)
    return out[:1].upper() + out[1:] if text[:1].isupper() else out


def table_markdown(t: dict) -> str:
    """One generated table as MyST Markdown: a caption naming its source, then the table."""
    title = f": {_plain(t['title'])}" if t["title"] else ""
    lines = [f"*From `benchmarks/results/{t['name']}.json`{title} (run of {t['date']}).*", "",
             "| " + " | ".join(_cell(_plain(c)) for c in t["columns"]) + " |",
             "|" + "---|" * len(t["columns"])]
    lines += ["| " + " | ".join(map(_cell, r)) + " |" for r in t["rows"]]
    return "\n".join(lines)


def tables_by_result(results: Path = RESULTS) -> dict[str, str]:
    """Result name → the Markdown of its generated tables (in the report's order)."""
    out: dict[str, list[str]] = {}
    for t in report_module().generated_tables(results):
        out.setdefault(t["name"], []).append(table_markdown(t))
    return {k: "\n\n".join(v) + "\n" for k, v in out.items()}


def write_tables(out: Path = OUT / "tables", results: Path = RESULTS) -> dict[str, str]:
    out.mkdir(parents=True, exist_ok=True)
    tables = tables_by_result(results)
    for name, md in tables.items():
        _write(out / f"{name}.md", md)
    return tables


def summary_markdown(path: Path) -> str:
    """A benchmark's own Markdown summary (``benchmarks/results/NAME.md``) for inclusion
    in a page: its headings become bold paragraphs (they are no sections of the page)."""
    out = []
    for line in path.read_text(encoding="utf-8").splitlines():
        m = re.match(r"^#+ (.*)$", line)
        out.append(f"**{m.group(1).strip()}**" if m else line)
    return "\n".join(out).strip() + "\n"


def write_summaries(out: Path = OUT / "summaries", results: Path = RESULTS,
                    max_bytes: int = 20000) -> list[str]:
    """``summaries/NAME.md`` for each short ``NAME.md`` of the results (longer ones are
    logs, linked rather than shown)."""
    out.mkdir(parents=True, exist_ok=True)
    names = []
    for md in sorted(results.glob("*.md")):
        if md.stat().st_size <= max_bytes:
            _write(out / md.name, summary_markdown(md))
            names.append(md.stem)
    return names


def performance_facts(results: Path = RESULTS) -> dict[str, str]:
    """Figures the Performance page quotes in its prose, read from the JSON (role
    ``{perf}`name```)."""
    import json

    facts = {}
    rings = results / "glossy_rings.json"
    if rings.is_file():
        panels = json.loads(rings.read_text())["data"]["panels"]
        facts["rings_negative"] = f"{round(100 * panels[0]['negative_share'])} %"
        facts["rings_default_error"] = f"{100 * panels[1]['mean_error']:.1f} %"
    frame = results / "glossy_frame.json"
    if frame.is_file():
        result = json.loads(frame.read_text())
        (table,) = result["tables"]
        col = {c: [row[i] for row in table["rows"]] for i, c in enumerate(table["columns"])}
        plan_cpu = [c["plan_cpu"] for c in result["data"]["cells"]]
        load = re.search(r"load average at the end: ([\d.]+)", " ".join(result["notes"]))
        facts.update({
            "frame_worst_s": f"{max(col['s per 1080p frame']):.0f} s",
            "frame_worst_cpu_s": f"{max(col['CPU s per 1080p frame']):.0f} s",
            "frame_best_s": f"{min(col['s per 1080p frame']):.3g} s",
            "plan_worst_s": f"{max(col['plan s (chains included)']):.0f} s",
            "plan_cpu_range": f"{min(plan_cpu):.0f}–{max(plan_cpu):.0f} s",
            "frame_load": f"{float(load.group(1)):.0f}" if load else "unknown"})
    return facts


# ----------------------------------------------------------------------------- code tables
def presets_markdown() -> str:
    """The G-buffer channel presets as a Markdown table: a row per field, a column per
    preset; alternatives joined by "or"."""
    from torch_sh.data import FIELDS, PRESETS

    names = list(PRESETS)
    rows = []
    for field in FIELDS:
        cells = [" or ".join(" ".join(f"`{c}`" for c in alt) for alt in PRESETS[p][field])
                 if field in PRESETS[p] else "—" for p in names]
        if any(c != "—" for c in cells):
            rows.append(f"| `{field}` | " + " | ".join(cells) + " |")
    return "\n".join(["| field | " + " | ".join(f'`"{p}"`' for p in names) + " |",
                      "|---|" + "---|" * len(names), *rows]) + "\n"


def commands_markdown(width: int = 92) -> str:
    """Every ``torch-sh`` subcommand's ``--help``, as the parser prints it, one section
    each (MyST Markdown)."""
    import os

    from torch_sh.cli import build_parser

    old = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = str(width)  # argparse wraps to $COLUMNS
    try:
        ap = build_parser()
        sub = next(a for a in ap._actions if isinstance(a, argparse._SubParsersAction))
        out = []
        for name, parser in sub.choices.items():
            text = parser.format_help().replace("usage: ", "", 1).rstrip()
            out += [f"### `{name}`", "", "```text", text, "```", ""]
    finally:
        if old is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = old
    return "\n".join(out)


# ----------------------------------------------------------------------------- all
def _write(path: Path, text: str) -> None:
    """Write only when the text changed (Sphinx then rebuilds only what changed)."""
    if not path.is_file() or path.read_text(encoding="utf-8") != text:
        path.write_text(text, encoding="utf-8")


def generate() -> None:
    sys.path.insert(0, str(DOCS / "_ext"))
    import imports

    write_api()
    write_tables()
    write_summaries()
    _write(OUT / "presets.md", presets_markdown())
    _write(OUT / "commands.md", commands_markdown())
    imports.draw(OUT / "imports.png")
