"""The import graph of torch_sh, read from the source with :mod:`ast` and drawn with
matplotlib (the Architecture page's picture).

A node is a module (package ``__init__`` files are left out: an import of a package's name
is drawn to the submodule that defines it; a package's private parts, such as
``rotation/_wigner.py``, are drawn as the package; left out are the internals ``_checks``,
``_numerics``, ``_cache`` and ``_fused``, which nearly every module imports, and deprecated
aliases); an edge ``a → b`` says that ``a`` imports ``b``: solid when at the top of ``a``,
dashed when inside a function (a lazy import). The picture leaves out an edge that a longer
chain of imports already implies (solid by solid ones; the transitive reduction), so that
the layers stay legible. Modules are placed in layers by the longest chain of imports below
them, so arrows point down (but where a lazy import closes a cycle).

    python docs/_ext/imports.py OUT.png
"""

from __future__ import annotations

import ast
import importlib
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[2] / "torch_sh"

#: Groups by the first matching prefix of a module's name (without ``torch_sh.``).
GROUPS = [("tools", ("cli", "jobs", "build", "__main__"), "#f4cccc"),
          ("internals", ("_",), "#eeeeee"),
          ("lighting, shading and BRDFs", ("shading", "brdf", "environment", "estimate"),
           "#d9ead3"),
          ("files and data", ("io", "data", "splats", "scenes"), "#fff2cc"),
          ("maths", ("",), "#cfe2f3")]


def modules() -> dict[str, Path]:
    """Dotted name → source file of every module of the package, ``__init__`` files and
    deprecated aliases (a docstring starting with "Deprecated") excepted."""
    out = {}
    for p in sorted(PACKAGE.rglob("*.py")):
        if p.name == "__init__.py":
            continue
        doc = ast.get_docstring(ast.parse(p.read_text(encoding="utf-8"))) or ""
        if doc.startswith("Deprecated"):
            continue
        rel = p.relative_to(PACKAGE.parent).with_suffix("")
        out[".".join(rel.parts)] = p
    return out


def node(name: str) -> str:
    """The node a module is drawn as: a package's private submodule
    (``torch_sh.rotation._wigner``) as its package, whose ``__init__`` re-exports it."""
    parts = name.split(".")
    return ".".join(parts[:-1]) if len(parts) > 2 and parts[-1].startswith("_") else name


def _resolve(name: str, mods: dict) -> str | None:
    """The module that ``name`` (a module, a package or ``package.attribute``) stands for."""
    if name in mods:
        return name
    pkg, _, attr = name.rpartition(".")
    try:
        obj = getattr(importlib.import_module(pkg), attr) if pkg else None
    except (ImportError, AttributeError):
        obj = None
    where = getattr(obj, "__module__", None) if obj is not None else None
    if where in mods:
        return where
    return None


def edges() -> set[tuple[str, str, bool]]:
    """``(importer, imported, lazy)`` for every import between the package's modules."""
    mods = modules()
    out = set()
    for name, path in mods.items():
        tree = ast.parse(path.read_text(encoding="utf-8"))
        top = {id(n) for n in tree.body}
        pkg = name.rpartition(".")[0]
        for imp in ast.walk(tree):
            targets = []
            if isinstance(imp, ast.Import):
                targets = [a.name for a in imp.names]
            elif isinstance(imp, ast.ImportFrom):
                base = imp.module or ""
                if imp.level:
                    parts = pkg.split(".")
                    up = parts[:len(parts) - imp.level + 1]
                    base = ".".join(up + ([base] if base else []))
                targets = [f"{base}.{a.name}" for a in imp.names if a.name != "*"] or [base]
            for t in targets:
                if not t.startswith("torch_sh"):
                    continue
                dest = _resolve(t, mods)
                if dest is None and t.rpartition(".")[0] in mods:
                    dest = t.rpartition(".")[0]
                if dest and node(dest) != node(name):
                    out.add((node(name), node(dest), id(imp) not in top))
    # a lazy edge that is also a top-level one is drawn once, solid
    solid = {(a, b) for a, b, lazy in out if not lazy}
    return {(a, b, lazy) for a, b, lazy in out if not (lazy and (a, b) in solid)}


def reduced(es) -> set[tuple[str, str, bool]]:
    """``es`` without the edges a longer chain implies: a solid edge where a chain of solid
    edges leads from its start to its end, a lazy one where any chain does."""
    def reaches(a, b, skip, solid_only):
        stack, seen = [a], set()
        while stack:
            n = stack.pop()
            for x, y, lazy in es:
                if x == n and (x, y) != skip and not (solid_only and lazy) and y not in seen:
                    if y == b:
                        return True
                    seen.add(y)
                    stack.append(y)
        return False

    return {(a, b, lazy) for a, b, lazy in es if not reaches(a, b, (a, b), not lazy)}


def group(name: str) -> tuple[str, str]:
    short = name.removeprefix("torch_sh.")
    for label, prefixes, colour in GROUPS:
        if any(short.startswith(p) for p in prefixes):
            return label, colour
    raise AssertionError(name)


def layers(names, es) -> dict[str, int]:
    """Layer of each module: 0 where it imports no other module drawn, else one above the
    highest module it imports. Top-level imports form no cycle; a lazy one that would close
    a cycle does not count."""
    deps = {n: {b for a, b, lazy in es if a == n and not lazy} for n in names}

    def reaches(a, b):
        stack, seen = [a], set()
        while stack:
            n = stack.pop()
            if n == b:
                return True
            if n not in seen:
                seen.add(n)
                stack.extend(deps[n])
        return False

    for a, b, lazy in sorted(es):
        if lazy and not reaches(b, a):
            deps[a].add(b)
    memo: dict[str, int] = {}

    def depth(n):
        if n not in memo:
            memo[n] = 1 + max((depth(d) for d in deps[n]), default=-1)
        return memo[n]

    return {n: depth(n) for n in names}


def draw(out) -> Path:
    """Draw the graph to the PNG ``out``; returns its path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import FancyArrowPatch, Patch

    names = sorted({node(n) for n in modules()} - {n for n in modules()
                                                     if group(n)[0] == "internals"})
    es = {e for e in edges() if e[0] in names and e[1] in names}
    layer = layers(names, es)
    es = reduced(es)
    rows: dict[int, list[str]] = {}
    for n in names:
        rows.setdefault(layer[n], []).append(n)
    order = [g[0] for g in GROUPS]
    for r in rows.values():
        r.sort(key=lambda n: (order.index(group(n)[0]), n))
    pos = {}
    for _ in range(4):  # barycentre passes: each module under the mean of its neighbours
        for k in sorted(rows):
            r = rows[k]
            for i, n in enumerate(r):
                pos[n] = (i - (len(r) - 1) / 2, k)
        for k in sorted(rows):
            nbr = {n: [pos[b][0] for a, b, _ in es if a == n and b in pos] +
                   [pos[a][0] for a, b, _ in es if b == n and a in pos] for n in rows[k]}
            rows[k].sort(key=lambda n: sum(nbr[n]) / len(nbr[n]) if nbr[n] else 0.0)
    for k, r in rows.items():
        for i, n in enumerate(r):
            pos[n] = (2.3 * (i - (len(r) - 1) / 2), 1.6 * k)
    width = max(len(r) for r in rows.values())
    fig, ax = plt.subplots(figsize=(max(10, 1.9 * width), 1.25 * (len(rows) + 1)))
    for a, b, lazy in sorted(es):
        ax.add_patch(FancyArrowPatch(pos[a], pos[b], arrowstyle="-|>", mutation_scale=9,
                                     shrinkA=11, shrinkB=11, lw=0.6 if lazy else 0.8,
                                     ls=(0, (3, 3)) if lazy else "-",
                                     color="#999999" if lazy else "#4a4a4a",
                                     connectionstyle="arc3,rad=0.06", zorder=1))
    for n, (x, y) in pos.items():
        ax.text(x, y, n.removeprefix("torch_sh."), ha="center", va="center", fontsize=9,
                zorder=2, bbox={"boxstyle": "round,pad=0.35", "fc": group(n)[1],
                                "ec": "#666666", "lw": 0.6})
    xs = [p[0] for p in pos.values()]
    ax.set_xlim(min(xs) - 1.4, max(xs) + 1.4)
    ax.set_ylim(-0.8, 1.6 * max(rows) + 0.8)
    ax.axis("off")
    ax.legend(handles=[Patch(fc=c, ec="#666666", label=g) for g, _, c in GROUPS
                       if g != "internals"] +
              [plt.Line2D([], [], color="#4a4a4a", label="imports (top of module)"),
               plt.Line2D([], [], color="#999999", ls="--", label="imports inside a function")],
              loc="upper left", fontsize=8.5, frameon=False, ncol=2)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


if __name__ == "__main__":
    print(draw(sys.argv[1] if len(sys.argv) > 1 else "imports.png"))
