"""The documentation site stays true (docs/, built by ``make docs``).

* every public name of the package is on an API page (generated from ``__all__``), and on
  the built site where one is built;
* every page's Python code blocks run;
* the Performance page's tables and figures come from the committed JSON
  (``benchmarks/results``), and every result with tables is shown;
* the generated reference tables (channel presets, the command line) are the code's;
* every page a docstring links to exists, and no file refers to one outside the repository.

The site itself (``make docs``, about a minute) is not built here; CI builds it.
"""

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
RESULTS = ROOT / "benchmarks" / "results"
sys.path.insert(0, str(DOCS / "_ext"))

import generate  # noqa: E402

PAGES = sorted(DOCS.glob("*.md"))


# ----------------------------------------------------------------------------- API
def _directives(page: str) -> set[str]:
    return set(re.findall(r"^\.\. auto(?:function|class|data):: (\S+)$", page, re.M))


def _references(page: str) -> set[str]:
    return set(re.findall(r":(?:func|class|data|mod):`([^`]+)`", page))


def test_every_public_name_is_on_an_api_page():
    """Each name of each public module's ``__all__`` is documented on its module's page or
    linked from it to the page of the module that defines it, where it is documented."""
    mods = generate.public_modules()
    assert {"torch_sh", "torch_sh.basis", "torch_sh.shading.shader", "torch_sh.io"} <= set(mods)
    assert "torch_sh.glossy" not in mods  # deprecated alias: not a page of its own
    pages = {m: generate.api_page(m) for m in mods}
    documented = set().union(*map(_directives, pages.values()))
    import importlib

    for m in mods:
        mod = importlib.import_module(m)
        for name in getattr(mod, "__all__", []):
            kind, where = generate.home(m, name)
            if kind == "module":
                assert where in mods and f":mod:`{where}`" in pages[m], (m, name)
            elif where == m:
                assert f"{m}.{name}" in documented, (m, name)
            else:  # a re-export: linked to its home, which must document it
                assert f"`{where}.{name}`" in pages[m], (m, name)
                assert f"{where}.{name}" in documented, f"{m}.{name} comes from {where}, " \
                    "which is not a public module documenting it"


def test_home_of_a_re_export_is_where_it_is_defined():
    assert generate.home("torch_sh", "sh_basis") == ("function", "torch_sh.basis")
    assert generate.home("torch_sh.brdf", "GGX") == ("class", "torch_sh.brdf.models")
    assert generate.home("torch_sh", "io") == ("module", "torch_sh.io")
    assert generate.home("torch_sh.io", "LAYOUTS") == ("data", "torch_sh.io")
    assert generate.home("torch_sh.shading", "BACKENDS") == ("data", "torch_sh.shading.diffuse")


def _inventory():
    inv = DOCS / "_build" / "html" / "objects.inv"
    if not inv.is_file():
        pytest.skip("the site is not built here (make docs)")
    sources = [*ROOT.joinpath("torch_sh").rglob("*.py"), *DOCS.rglob("*.md"), DOCS / "conf.py"]
    if max(p.stat().st_mtime for p in sources if "_generated" not in p.parts) > \
            inv.stat().st_mtime:
        pytest.skip("the built site is older than its sources (make docs)")
    from sphinx.util.inventory import InventoryFile

    with open(inv, "rb") as f:
        data = InventoryFile.load(f, "", os.path.join)
    return {name for entries in data.values() for name in entries} if isinstance(data, dict) \
        else set(data)


def test_the_built_site_documents_every_public_name():
    names = _inventory()
    import importlib

    for m in generate.public_modules():
        assert m in names, m
        for name in getattr(importlib.import_module(m), "__all__", []):
            kind, where = generate.home(m, name)
            assert (where if kind == "module" else f"{where}.{name}") in names, (m, name)


def test_architecture_table_names_every_module():
    """Each top-level module and subpackage of torch_sh has a row on the Architecture page
    (``brdf/`` for a package; the deprecated alias and ``__main__`` excepted)."""
    page = (DOCS / "architecture.md").read_text()
    rows = " ".join(re.findall(r"^\| ([^|]+) \|", page, re.M))
    tops = {m.split(".")[1] for m in generate.public_modules() if m != "torch_sh"}
    for top in sorted(tops):
        is_pkg = (ROOT / "torch_sh" / top).is_dir()
        assert f"`{top}/`" in rows if is_pkg else f"`{top}`" in rows, top


def test_import_graph_shows_the_layout():
    """The Architecture page's graph (``docs/_ext/imports.py``) is the layout's: the map
    geometry (:mod:`torch_sh.maps`) sits below the projections and imports only internals
    (a name imported through ``projection``'s re-exports is drawn to ``maps``, where it is
    defined); no library module imports a tool (the command line,
    the jobs, the build) at its top."""
    import imports

    es = imports.edges()
    solid = {(a, b) for a, b, lazy in es if not lazy}
    assert ("torch_sh.projection", "torch_sh.maps") in solid
    assert ("torch_sh.io", "torch_sh.maps") in solid
    # a package's private parts are drawn as the package (rotation/_wigner.py: rotation)
    assert ("torch_sh.splats", "torch_sh.rotation") in solid
    assert not [n for e in es for n in e[:2] if "._" in n and n.count(".") > 1]
    # the picture's transitive reduction keeps a direct import that no chain implies
    assert ("torch_sh.projection", "torch_sh.maps", False) in imports.reduced(es)
    assert ("a", "c", False) not in imports.reduced({("a", "b", False), ("b", "c", False),
                                                     ("a", "c", False)})
    assert ("a", "c", False) in imports.reduced({("a", "b", True), ("b", "c", False),
                                                 ("a", "c", False)})  # lazy chain: kept
    below = {b for a, b in solid if a == "torch_sh.maps"}
    assert below and all(imports.group(b)[0] == "internals" for b in below), below
    assert imports.group("torch_sh.maps")[0] == "maths"
    tools = {m for m in imports.modules() if imports.group(m)[0] == "tools"}
    assert {"torch_sh.jobs", "torch_sh.cli.parser", "torch_sh.cli.relight",
            "torch_sh.cli.jobs.relight", "torch_sh.cli.jobs.journal"} <= tools
    # the commands run the jobs; the jobs never import a command
    assert ("torch_sh.cli.relight", "torch_sh.cli.jobs.relight") in {(a, b) for a, b, _ in es}
    assert not [(a, b) for a, b, _ in es if a.startswith("torch_sh.cli.jobs.")
                and b.startswith("torch_sh.cli.") and not b.startswith("torch_sh.cli.jobs.")]
    assert not [(a, b) for a, b in solid if b in tools and a not in tools]


# ----------------------------------------------------------------------------- code blocks
@pytest.mark.parametrize("page", PAGES, ids=[p.stem for p in PAGES])
def test_code_blocks_run(page, tmp_path, monkeypatch):
    """Every ```python block of a page runs, in order, in one namespace, in a fresh
    folder (files a block writes land there)."""
    blocks = re.findall(r"^```python\n(.*?)^```", page.read_text(encoding="utf-8"), re.S | re.M)
    if page.stem in ("conventions", "index", "splats", "datasets"):
        assert blocks, f"{page.name} lost its examples"
    monkeypatch.chdir(tmp_path)
    namespace = {}
    for code in blocks:
        exec(compile(code, str(page), "exec"), namespace)


# ----------------------------------------------------------------------------- performance
def _number(cell: str):
    try:
        return float(cell)
    except ValueError:
        return None


def test_generated_tables_are_the_committed_json():
    """Every table a result marks for the docs is on the page generated for it, row by row,
    each number within its printed precision of the JSON's value."""
    tables = generate.tables_by_result()
    seen = 0
    for path in sorted(RESULTS.glob("*.json")):
        result = json.loads(path.read_text())
        for t in result.get("tables", []):
            if not t.get("readme"):
                continue
            seen += 1
            md = tables[result["name"]]
            lines = [ln for ln in md.splitlines() if ln.startswith("| ")]
            for row in t["rows"]:
                first = str(row[0])
                match = [ln for ln in lines if ln.startswith(f"| {first} |")]
                assert match, (path.name, t["title"], first)
                ok = False
                for ln in match:
                    cells = [c.strip() for c in ln.strip("|").split(" | ")]
                    if len(cells) != len(row):
                        continue
                    good = True
                    for raw, cell in zip(row, cells):
                        if isinstance(raw, (int, float)) and not isinstance(raw, bool) \
                                and math.isfinite(raw):
                            v = _number(cell)
                            good &= v is not None and math.isclose(v, raw, rel_tol=5e-3,
                                                                    abs_tol=1e-12)
                        elif raw is None:
                            good &= cell == "—"
                    ok |= good
                assert ok, (path.name, t["title"], row)
    assert seen >= 5, seen


def test_performance_page_shows_every_generated_table_and_figure(tmp_path):
    page = (DOCS / "performance.md").read_text()
    for name in generate.tables_by_result():
        assert f"_generated/tables/{name}.md" in page, name
    shown = "".join(p.read_text() for p in PAGES)
    for png in DOCS.glob("*.png"):
        assert png.name in shown, f"docs/{png.name} is on no page"
    summaries = generate.write_summaries(tmp_path)  # the benchmarks' short summaries
    assert "relight_scale" in summaries
    for name in summaries:
        assert f"_generated/summaries/{name}.md" in page, name
        text = (tmp_path / f"{name}.md").read_text()
        assert not re.search(r"^#", text, re.M) and text.startswith("**"), name


def test_figures_quoted_in_prose_are_the_json_s():
    facts = generate.performance_facts()
    rings = json.loads((RESULTS / "glossy_rings.json").read_text())["data"]["panels"]
    assert facts["rings_negative"] == f"{round(100 * rings[0]['negative_share'])} %"
    used = set(re.findall(r"\{perf\}`([^`]+)`", "".join(p.read_text() for p in PAGES)))
    assert used and used <= set(facts), used - set(facts)


def test_tables_keep_no_work_item_numbers():
    md = "".join(generate.tables_by_result().values())
    assert not re.search(r"[Ii]ssue \d", md)
    assert generate._plain("Issue 13 rotation targets") == "Rotation targets"
    assert generate._plain("issue 13 target") == "measure"


# ----------------------------------------------------------------------------- reference
def test_presets_table_is_the_code_s():
    from torch_sh.data import PRESETS

    md = generate.presets_markdown()
    for preset, fields in PRESETS.items():
        assert f'`"{preset}"`' in md
        for field, alternatives in fields.items():
            row = next(ln for ln in md.splitlines() if ln.startswith(f"| `{field}` |"))
            for alt in alternatives:
                assert " ".join(f"`{c}`" for c in alt) in row, (preset, field, alt)


def _subcommands():
    import argparse

    from torch_sh.cli import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return list(sub.choices)


def test_command_line_page_covers_every_subcommand():
    names = _subcommands()
    md = generate.commands_markdown()
    page = (DOCS / "cli.md").read_text()
    assert "_generated/commands.md" in page
    for name in names:
        assert f"### `{name}`" in md and f"torch-sh {name} " in md, name
        assert re.search(rf"^\| `{re.escape(name)}[ `]", page, re.M), f"{name} not in cli.md"


def test_command_line_examples_parse():
    """The ``torch-sh ...`` lines of every page parse with the installed parser."""
    from tests.test_readme import command_lines
    from torch_sh.cli import build_parser

    ap = build_parser()
    lines = [argv for p in PAGES for argv in command_lines(p.read_text())]
    assert len(lines) >= 10
    for argv in lines:
        try:
            ap.parse_args(argv)
        except SystemExit:
            pytest.fail(f"`torch-sh {' '.join(argv)}` does not parse")


# ----------------------------------------------------------------------------- references
def _labels() -> set[str]:
    return {m for p in PAGES for m in re.findall(r"^\(([\w-]+)\)=$", p.read_text(), re.M)}


def test_docstring_links_point_to_pages_that_exist():
    text = "".join(p.read_text(encoding="utf-8") for p in ROOT.joinpath("torch_sh").rglob("*.py"))
    refs = re.findall(r":ref:`(?:[^`<]*<)?([\w-]+)>?`", text)
    docs = re.findall(r":doc:`/?([\w/]+)`", text)
    assert refs or docs
    assert set(refs) <= _labels(), set(refs) - _labels()
    for d in docs:
        assert (DOCS / f"{d}.md").is_file(), d


def test_no_file_refers_outside_the_repository():
    """No tracked file (the CI script and the benchmarks' run records included) names
    ``../shared``, a path under ``/work/``, or the design notes that lived outside
    (``DESIGN.md``, ``STYLE.md``); the real maps are reached through $TORCH_SH_ENVMAPS."""
    r = subprocess.run(["git", "grep", "-n", "-I", "-E",
                        r"\.\./shared|/work/|DESIGN\.md|STYLE\.md", "--", ".",
                        ":!tests/test_docs.py"],
                       cwd=ROOT, capture_output=True, text=True)
    if r.returncode not in (0, 1):
        pytest.skip(f"not a git checkout: {r.stderr.strip()}")
    assert r.stdout == "", r.stdout
