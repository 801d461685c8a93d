"""The benchmark report page, built from the benchmarks' JSON results.

``torch-sh bench --report`` runs ``benchmarks/*.py`` with ``$TORCH_SH_BENCH_JSON`` set to
``OUT/results``; every script that knows the convention writes ``<stem>.json`` there
(``benchmarks/_timing.write_json``: ``schema`` ``torch_sh.bench/1``, with ``tables``,
``plots``, ``figures``, ``notes``, ``gallery``), and the command saves what each script
printed as ``<stem>.txt``. :func:`build_report` turns that folder into one
self-contained ``index.html``: every table generated from the JSON, plots drawn from the
JSON with matplotlib (if installed; else the tables alone) and embedded as base64 PNG,
the gallery's pictures and error heatmaps embedded likewise, and a script's printed text
where it wrote no JSON. :func:`generated_tables` gives the documentation's tables (the
site's Performance page, ``docs/performance.md``) from the same JSON, so that none is
transcribed by hand; :func:`readme_tables` prints them as Markdown.

    python benchmarks/report.py RESULTS [--out RESULTS/../index.html]
    python benchmarks/report.py RESULTS --readme
    python benchmarks/report.py RESULTS --figure NAME PNG [--map NAME]

``--figure`` (:func:`figure`) draws the README's figures from the same JSON:
``gallery`` (``--gallery-figure PNG`` is the same), ``glossy_rings``, and the ``plots``
of any other result, e.g. ``projection``.
"""

from __future__ import annotations

import argparse
import base64
import html
import io
import json
import math
import sys
from pathlib import Path

__all__ = ["SCHEMA", "load_results", "build_report", "render_html", "generated_tables",
           "readme_tables", "figure", "gallery_figure", "glossy_rings_figure", "plots_figure",
           "main"]

SCHEMA = "torch_sh.bench/1"
_OPEN_ROWS = 30   # longer tables start folded (but a section's first)
_OPEN_TABLES = 6  # sections with more tables show the first and fold the others together


# ----------------------------------------------------------------------------- input
def load_results(folder) -> list[dict]:
    """The results in ``folder``: each ``*.json`` with ``schema`` ``torch_sh.bench/1``
    (``"_dir"`` added: where its files lie), then ``{"name": stem, "text": ...}`` for each
    ``*.txt`` without a JSON of the same stem. The gallery comes first, the rest by name.
    A JSON that cannot be read becomes an entry with an ``"error"`` line."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"results folder not found: {folder}")
    out, seen = [], set()
    for p in sorted(folder.glob("*.json")):
        try:
            data = json.loads(p.read_text(encoding="utf-8"))
        except (OSError, ValueError) as e:
            out.append({"name": p.stem, "error": f"{p.name}: {e}"})
            seen.add(p.stem)
            continue
        if not isinstance(data, dict) or data.get("schema") != SCHEMA:
            continue
        data.setdefault("name", p.stem)
        data["_dir"] = str(p.parent)
        out.append(data)
        seen.add(p.stem)
    for p in sorted(folder.glob("*.txt")):
        if p.stem not in seen:
            out.append({"name": p.stem, "text": p.read_text(encoding="utf-8", errors="replace")})
    out.sort(key=lambda r: (r["name"] != "gallery", r["name"]))
    return out


# ----------------------------------------------------------------------------- formatting
def _fmt(v) -> str:
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if not math.isfinite(v):
            return "—"
        return f"{v:.0f}" if abs(v) >= 1000 else f"{v:.3g}"
    return str(v)


def _pct(v) -> str:
    if v is None or not math.isfinite(v):
        return "—"
    return f"{100 * v:.2g} %" if v < 0.1 else f"{100 * v:.0f} %"


def _ms(v) -> str:
    if v is None or not math.isfinite(v):
        return "—"
    if v >= 3.6e6:
        return f"{v / 3.6e6:.3g} h"
    if v >= 1000:
        return f"{v / 1000:.3g} s"
    return f"{v:.3g} ms"


def _esc(x) -> str:
    return html.escape(str(x), quote=True)


def _data_uri(path: Path) -> str | None:
    try:
        data = path.read_bytes()
    except OSError:
        return None
    kind = "image/svg+xml" if path.suffix.lower() == ".svg" else "image/png"
    return f"data:{kind};base64," + base64.b64encode(data).decode("ascii")


def _img(path: Path, alt: str, cls: str = "") -> str:
    uri = _data_uri(path)
    if uri is None:
        return f'<div class="missing {cls}">missing: {_esc(path.name)}</div>'
    return f'<img class="{cls}" src="{uri}" alt="{_esc(alt)}" title="{_esc(alt)}">'


# ----------------------------------------------------------------------------- parts
def _cell(v) -> str:
    number = isinstance(v, (int, float)) and not isinstance(v, bool)
    return f'<td class="n">{_esc(_fmt(v))}</td>' if number else f"<td>{_esc(_fmt(v))}</td>"


def _table_html(t: dict, opened: bool) -> str:
    cols, rows = t.get("columns", []), t.get("rows", [])
    head = "".join(f"<th>{_esc(c)}</th>" for c in cols)
    body = "".join("<tr>" + "".join(_cell(v) for v in r) + "</tr>" for r in rows)
    title = _esc(t.get("title") or "table")
    note = f'<p class="note">{_esc(t["note"])}</p>' if t.get("note") else ""
    opened = " open" if opened else ""
    return (f'<details class="table"{opened}><summary>{title} <span class="count">'
            f'({len(rows)} rows)</span></summary>{note}<div class="scroll"><table>'
            f"<thead><tr>{head}</tr></thead><tbody>{body}</tbody></table></div></details>")


def _pyplot():
    """matplotlib's pyplot on the Agg backend (ImportError without matplotlib)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _draw_plot(ax, p: dict) -> None:
    """A plot spec (``_timing.write_json``'s ``plots``; a series may also name its
    matplotlib ``color``) drawn on a matplotlib axis."""
    import matplotlib.ticker

    for s in p.get("series", []):
        pts = [(x, y) for x, y in zip(s.get("x", []), s.get("y", []))
               if x is not None and y is not None]
        if not pts:
            continue
        xs, ys = zip(*pts)
        ax.plot(xs, ys, s.get("style", "o-"), ms=4, lw=1.2, label=s.get("label"),
                **({"color": s["color"]} if s.get("color") else {}))
        labels = s.get("point_labels") or []
        for (x, y), lab in zip(pts, labels):
            ax.annotate(str(lab), (x, y), fontsize=5.5, xytext=(2, 2),
                        textcoords="offset points", alpha=0.8)
    if p.get("hline") is not None:
        ax.axhline(p["hline"], color="0.4", lw=0.8, ls=":")
    if p.get("x_log"):
        ax.set_xscale("log")
    if p.get("y_log"):
        ax.set_yscale("log")
    ax.set_xlabel(p.get("x_label", ""), fontsize=8)
    ax.set_ylabel(p.get("y_label", ""), fontsize=8)
    ax.set_title(p.get("title", ""), fontsize=9)
    ax.tick_params(labelsize=7)
    for axis, lim, log in ((ax.xaxis, ax.get_xlim(), p.get("x_log")),
                           (ax.yaxis, ax.get_ylim(), p.get("y_log"))):
        if not log:
            continue
        axis.set_minor_locator(matplotlib.ticker.LogLocator(10, subs=(2.0, 5.0)))
        if lim[0] > 0 and lim[1] / lim[0] >= 10:  # decades labelled: minor labels crowd
            axis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    ax.grid(True, which="major", lw=0.3, alpha=0.5)
    if sum(bool(s.get("label")) for s in p.get("series", [])) > 1:
        ax.legend(fontsize=6.5, frameon=False)


def _png_uri(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    _pyplot().close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _plot_png(p: dict) -> str | None:
    """A plot spec drawn by matplotlib as a base64 PNG data URI (None without matplotlib)."""
    try:
        plt = _pyplot()
    except ImportError:
        return None
    fig, ax = plt.subplots(figsize=(5.2, 3.5))
    _draw_plot(ax, p)
    fig.tight_layout()
    return _png_uri(fig)


def _gallery_html(g: dict, folder: Path) -> str:
    heat = g.get("heat", {})
    stops = heat.get("stops") or ["#000", "#fff"]
    lo, hi = heat.get("min", 1e-3), heat.get("max", 1.0)
    ticks = []
    if lo > 0 and hi > lo:
        k = math.log10(lo)
        while k <= math.log10(hi) + 1e-9:
            pos = (k - math.log10(lo)) / (math.log10(hi) - math.log10(lo)) * 100
            ticks.append(f'<span style="left:{pos:.1f}%">{_pct(10 ** k)}</span>')
            k += 1
    tol = g.get("tolerance")
    legend = (f'<div class="legend"><div>per-pixel relative error |Σc pred − Σc ref| / Σc ref '
              f'(log scale)</div><div class="bar" style="background:linear-gradient(to right,'
              f'{",".join(stops)})"></div><div class="ticks">{"".join(ticks)}</div></div>')
    parts = [legend, '<p class="note">Each card: the picture (the row\'s exposure), its error '
             "heatmap, the mean relative error"
             + (f" (green: within the planner's tolerance {_pct(tol)})" if tol else "")
             + " and the time per 1920×1080 frame; the planner's pick is framed in gold.</p>"]
    for row in g.get("rows", []):
        pl = row.get("planner", {})
        pred = pl.get("predicted_error")
        head = (f'<h3>{_esc(row["map"])} · {_esc(row["material"])} '
                f'<span class="brdf">{_esc(row.get("brdf", ""))}</span></h3>'
                f'<p class="planner">planner: <b>{_esc(pl.get("method", "—"))}</b>'
                + (f", predicted {_pct(pred)}" if pred is not None else "")
                + (f", planning {_ms(pl.get('plan_ms'))}" if pl.get("plan_ms") else "")
                + ("" if pl.get("meets_tolerance", True) else " — tolerance not met")
                + "</p>")
        cards = [f'<figure class="card ref">{_img(folder / row["reference"], "reference", "px")}'
                 f'<div class="px blank">exact</div><figcaption><b>reference</b><br>'
                 f'NumPy oracle</figcaption></figure>']
        for c in row.get("cells", []):
            err = c.get("mean_error")
            ok = tol is not None and err is not None and err <= tol
            cls = "card" + (" chosen" if c.get("planner") else "")
            neg = c.get("negative_pixels") or 0
            cards.append(
                f'<figure class="{cls}">{_img(folder / c["image"], c["method"], "px")}'
                f'{_img(folder / c["heatmap"], c["method"] + " error", "px")}'
                f'<figcaption><b>{_esc(c["method"])}</b>'
                + (' <span class="badge">planner</span>' if c.get("planner") else "")
                + f'<br><span class="{"ok" if ok else "bad"}">{_pct(err)}</span>'
                f' · {_ms(c.get("ms_per_frame"))}'
                + (f"<br>{neg} px &lt; 0" if neg else "") + "</figcaption></figure>")
        parts.append(f'<div class="grow">{head}<div class="cards">{"".join(cards)}</div></div>')
    return '<div class="gallery">' + "".join(parts) + "</div>"


def _run_line(r: dict) -> str:
    run = r.get("run") or {}
    bits = [f"<code>{_esc(run['command'])}</code>"] if run.get("command") else []
    for k, label in (("date", ""), ("torch", "torch "), ("threads", "threads "),
                     ("cpus", "CPUs "), ("git", "")):
        if run.get(k) is not None:
            bits.append(_esc(f"{label}{run[k]}"))
    if run.get("quick"):
        bits.append("<b>--quick</b>")
    return f'<p class="run">{" · ".join(bits)}</p>' if bits else ""


def _section_html(r: dict, plots: bool) -> str:
    name = r["name"]
    out = [f'<section id="{_esc(name)}"><h2>{_esc(r.get("title") or name)} '
           f'<span class="stem">{_esc(name)}</span></h2>']
    if "error" in r:
        return out[0] + f'<p class="bad">{_esc(r["error"])}</p></section>'
    if "text" in r and "schema" not in r:
        return (out[0] + '<p class="note">This script wrote no JSON: what it printed.</p>'
                f'<pre>{_esc(r["text"])}</pre></section>')
    out.append(_run_line(r))
    folder = Path(r.get("_dir", "."))
    if r.get("notes"):
        out.append("<ul class='notes'>" + "".join(f"<li>{_esc(n)}</li>" for n in r["notes"])
                   + "</ul>")
    if r.get("gallery"):
        out.append(_gallery_html(r["gallery"], folder))
    figs = [f'<figure class="fig">{_img(folder / f["file"], f.get("title", ""), "figure")}'
            f'<figcaption>{_esc(f.get("caption") or f.get("title", ""))}</figcaption></figure>'
            for f in r.get("figures", [])]
    if plots and name in FIGURES and name != "gallery":  # the gallery has its own cards
        buf = io.BytesIO()
        try:
            FIGURES[name](folder, buf)
            figs.append(f'<figure class="fig"><img class="figure" src="data:image/png;base64,'
                        f'{base64.b64encode(buf.getvalue()).decode("ascii")}" '
                        f'alt="{_esc(name)}"></figure>')
        except ImportError:
            figs.append('<p class="note">matplotlib is not installed: figure omitted.</p>')
        except (OSError, ValueError, KeyError) as e:
            figs.append(f'<p class="bad">figure: {_esc(e)}</p>')
    if r.get("plots"):
        if plots:
            for p in r["plots"]:
                uri = _plot_png(p)
                if uri is None:
                    figs.append('<p class="note">matplotlib is not installed: plots omitted '
                                "(the tables hold the same numbers).</p>")
                    break
                figs.append(f'<figure class="plot"><img src="{uri}" alt="{_esc(p.get("title"))}">'
                            "</figure>")
    if figs:
        out.append('<div class="figs">' + "".join(figs) + "</div>")
    tables = r.get("tables", [])
    if len(tables) <= _OPEN_TABLES:  # the first open, the others where short
        out += [_table_html(t, i == 0 or len(t.get("rows", [])) <= _OPEN_ROWS)
                for i, t in enumerate(tables)]
    elif tables:  # the first open, the many others behind one fold
        out.append(_table_html(tables[0], True))
        out.append(f'<details class="more"><summary>{len(tables) - 1} more tables</summary>'
                   + "".join(_table_html(t, False) for t in tables[1:]) + "</details>")
    return "".join(out) + "</section>"


_CSS = """
body{font:14px/1.45 system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:0;color:#1d2129;
background:#f6f7f9}
header{background:#1d2129;color:#fff;padding:18px 28px}header h1{margin:0;font-size:22px}
header p{margin:4px 0 0;color:#b8c0cc}nav{padding:8px 28px;background:#e9ecf1}
nav a{margin-right:14px;color:#1f5fbf;text-decoration:none}
main{padding:8px 28px 40px}section{background:#fff;border:1px solid #dde1e7;border-radius:8px;
padding:6px 18px 14px;margin:16px 0}h2{font-size:18px;margin:10px 0 4px}
h2 .stem{font:12px monospace;color:#778;margin-left:8px}h3{font-size:14px;margin:14px 0 2px}
.brdf{font-weight:normal;color:#667;font-size:12px}.run{color:#667;font-size:12px;margin:2px 0}
.note{color:#555;font-size:12px}.notes{font-size:12.5px;color:#333;padding-left:18px}
table{border-collapse:collapse;font-size:12px;margin:4px 0}
th,td{border:1px solid #dde1e7;padding:2px 7px;text-align:left;white-space:nowrap}
th{background:#eef1f5}td.n{text-align:right;font-variant-numeric:tabular-nums}
details.table{margin:8px 0}details.more{margin:8px 0 0 0}
details.more>summary{color:#1f5fbf}details.more details.table{margin-left:14px}
summary{cursor:pointer;font-weight:600;font-size:13px}
.count{color:#889;font-weight:normal}.scroll{overflow-x:auto}
pre{background:#f1f3f6;padding:10px;overflow-x:auto;font-size:11.5px;max-height:600px}
.figs{display:flex;flex-wrap:wrap;gap:12px}.figs img{max-width:100%}
.figs figure{margin:0}
.figure{max-width:1100px}.plot img{width:520px}
.gallery .grow{border-top:1px solid #e3e6eb;padding-top:2px}
.planner{margin:0 0 4px;font-size:12.5px}.cards{display:flex;flex-wrap:wrap;gap:8px}
.card{margin:0;padding:4px;border:2px solid #e3e6eb;border-radius:6px;width:116px;
box-sizing:border-box;background:#fafbfc}.card.chosen{border-color:#e0a800;background:#fff8e1}
.card.ref{border-color:#5b6b80}
.px{width:104px;height:104px;image-rendering:pixelated;display:block;background:#000;
margin-bottom:3px}.px.blank{background:#404040;color:#ddd;display:flex;align-items:center;
justify-content:center;font-size:12px}
figcaption{font-size:11px;line-height:1.3}.badge{background:#e0a800;color:#fff;
border-radius:3px;padding:0 4px;font-size:10px}.ok{color:#137333;font-weight:600}
.bad{color:#b3261e;font-weight:600}.missing{color:#b3261e;font-size:11px;width:104px;
height:104px;overflow:hidden}
.legend{margin:6px 0 2px;font-size:12px;max-width:420px}.bar{height:12px;border-radius:2px}
.ticks{position:relative;height:16px;font-size:11px}.ticks span{position:absolute;
transform:translateX(-50%);white-space:nowrap}
"""


def render_html(results: list[dict], title: str = "torch_sh benchmark report",
                plots: bool = True) -> str:
    """The page (a str) of :func:`load_results`' entries."""
    import datetime

    nav = "".join(f'<a href="#{_esc(r["name"])}">{_esc(r["name"])}</a>' for r in results)
    body = "".join(_section_html(r, plots) for r in results) or \
        "<p>No results found: run <code>torch-sh bench --report</code>.</p>"
    made = datetime.datetime.now().isoformat(timespec="seconds")
    return (f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8">'
            f"<title>{_esc(title)}</title><style>{_CSS}</style></head><body>"
            f"<header><h1>{_esc(title)}</h1><p>generated {made} from {len(results)} "
            "result file(s); every table and plot below is generated from the benchmarks' "
            f"JSON</p></header><nav>{nav}</nav><main>{body}</main></body></html>\n")


def build_report(folder, out=None, plots: bool = True) -> Path:
    """Write the report page of the results in ``folder`` to ``out`` (default: ``index.html``
    in the folder's parent) and return its path."""
    folder = Path(folder)
    out = Path(out) if out is not None else folder.parent / "index.html"
    page = render_html(load_results(folder), plots=plots)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(page, encoding="utf-8")
    return out


# ----------------------------------------------------------------------------- README
def _md_table(columns, rows) -> str:
    lines = ["| " + " | ".join(map(str, columns)) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(map(str, r)) + " |" for r in rows]
    return "\n".join(lines)


def generated_tables(folder) -> list[dict]:
    """The tables the documentation shows, from the JSON results in ``folder``: the glossy
    planner table (``glossy.json``), the gallery's summary (``gallery.json``) and every
    table a script marked ``"readme": true`` (``benchmarks/_timing.table(readme=True)``,
    in file-name order). Each is a dict ``name`` (the result), ``title``, ``date`` (of the
    run), ``columns`` and ``rows`` (cells formatted as strings). Missing results are
    skipped."""
    by_name = {r["name"]: r for r in load_results(folder) if "schema" in r}
    date = {n: r.get("run", {}).get("date", "?") for n, r in by_name.items()}
    out = []
    g = by_name.get("glossy", {}).get("data")
    if g:
        maps = g["maps"]
        cells = {}
        for e in g["results"]:
            pl = e["planner"]
            cells[e["map"], e["cell"]] = f"{100 * pl[2]:.1f} % {pl[0]}"
        names = list(dict.fromkeys(e["cell"] for e in g["results"]))
        out.append({"name": "glossy", "title": None, "date": date["glossy"],
                    "columns": ["BRDF", *maps],
                    "rows": [[c] + [cells.get((m, c), "—") for m in maps] for c in names]})
    gal = by_name.get("gallery", {}).get("gallery")
    if gal:
        rows = []
        for r in gal["rows"]:
            chosen = next((c for c in r["cells"] if c.get("planner")), None)
            best = min(r["cells"], key=lambda c: c["mean_error"])
            rows.append([r["map"], r["material"],
                         "—" if chosen is None else
                         f"{chosen['method']}: {_pct(chosen['mean_error'])}, "
                         f"{_ms(chosen['ms_per_frame'])}",
                         f"{best['method']}: {_pct(best['mean_error'])}, "
                         f"{_ms(best['ms_per_frame'])}"])
        out.append({"name": "gallery", "title": None, "date": date["gallery"],
                    "columns": ["map", "material", "planner's choice (error, time per "
                                "1080p frame)", "most accurate shown"], "rows": rows})
    for r in sorted(by_name.values(), key=lambda r: r["name"]):
        for t in r.get("tables", []):
            if t.get("readme"):
                out.append({"name": r["name"], "title": t["title"], "date": date[r["name"]],
                            "columns": list(t["columns"]),
                            "rows": [[_fmt(v) for v in row] for row in t["rows"]]})
    return out


def readme_tables(folder) -> str:
    """:func:`generated_tables` as Markdown, each table after a comment line naming its
    source (``<!-- from FOLDER/NAME.json: TITLE (DATE) -->``, FOLDER as seen from the
    checkout's root), blank-line separated."""
    where = Path(folder).resolve()
    try:  # name the folder as the readers see it: from the checkout's root
        where = where.relative_to(Path(__file__).resolve().parents[1])
    except ValueError:
        pass
    out = []
    for t in generated_tables(folder):
        title = f": {t['title']}" if t["title"] else ""
        out.append(f"<!-- from {where.as_posix()}/{t['name']}.json{title} ({t['date']}) -->\n"
                   + _md_table(t["columns"], t["rows"]))
    return "\n\n".join(out) + ("\n" if out else "")


def gallery_figure(folder, out, map_name: str | None = None) -> Path:
    """A PNG sheet of one map's gallery rows (``gallery.json`` in ``folder``): per
    material the reference and every method, each over its error heatmap, titled with
    its mean error and time per 1080p frame; the planner's pick framed in gold. Needs
    matplotlib. ``map_name``: default the first map."""
    plt = _pyplot()
    import matplotlib.image as mpimg

    folder = Path(folder)
    g = _result(folder, "gallery")["gallery"]
    maps = list(dict.fromkeys(r["map"] for r in g["rows"]))
    name = maps[0] if map_name is None else map_name
    if name not in maps:
        raise ValueError(f"map {name!r} is not in the gallery; it has {maps}")
    rows = [r for r in g["rows"] if r["map"] == name]
    ncol = 1 + max(len(r["cells"]) for r in rows)
    fig, axes = plt.subplots(2 * len(rows), ncol, figsize=(1.25 * ncol, 2.75 * len(rows)),
                             squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    for i, r in enumerate(rows):
        top, bottom = axes[2 * i], axes[2 * i + 1]
        top[0].imshow(mpimg.imread(folder / r["reference"]), interpolation="nearest")
        top[0].set_title(f"{r['material']}\nreference", fontsize=7, fontweight="bold")
        for j, c in enumerate(r["cells"], start=1):
            top[j].imshow(mpimg.imread(folder / c["image"]), interpolation="nearest")
            bottom[j].imshow(mpimg.imread(folder / c["heatmap"]), interpolation="nearest")
            method = c["method"].replace(", ", ",\n").replace(" (the shader's)", "")
            top[j].set_title(method, fontsize=6)
            bottom[j].set_title(f"{_pct(c['mean_error'])} · {_ms(c['ms_per_frame'])}",
                                fontsize=6.5, color="#137333"
                                if c["mean_error"] <= g.get("tolerance", 0) else "#b3261e")
            if c.get("planner"):
                for ax in (top[j], bottom[j]):
                    ax.axis("on")
                    ax.set_xticks([])
                    ax.set_yticks([])
                    for sp in ax.spines.values():
                        sp.set_edgecolor("#e0a800")
                        sp.set_linewidth(2.5)
    lo, hi = g["heat"]["min"], g["heat"]["max"]
    fig.suptitle(f"{name}: exact reference and each method (gold: the planner's pick); "
                 f"heatmaps: per-pixel relative error, log {_pct(lo)} (black) … {_pct(hi)} "
                 "(yellow); mean error · time per 1080p frame", fontsize=7.5)
    fig.tight_layout(rect=(0, 0, 1, 0.97), h_pad=0.3, w_pad=0.2)
    return _save(fig, out, 110)


def _result(folder, name: str) -> dict:
    """``NAME.json`` of ``folder`` (FileNotFoundError naming the results there; ValueError
    if it is not a ``torch_sh.bench/1`` result)."""
    p = Path(folder) / f"{name}.json"
    if not p.is_file():
        have = sorted(q.stem for q in Path(folder).glob("*.json"))
        raise FileNotFoundError(f"no result {p.name} in {folder}; it has {have}")
    data = json.loads(p.read_text(encoding="utf-8"))
    if not isinstance(data, dict) or data.get("schema") != SCHEMA:
        raise ValueError(f"{p}: not a {SCHEMA} result")
    return data


def _save(fig, out, dpi: int):
    """Save a figure as PNG to a path (parents created; returned as a Path) or a binary
    file object (returned as is), and close it."""
    if isinstance(out, (str, Path)):
        out = Path(out)
        out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, format="png", dpi=dpi)
    _pyplot().close(fig)
    return out


def plots_figure(folder, name: str, out) -> Path:
    """The ``plots`` of ``NAME.json`` in ``folder`` side by side in one PNG, each drawn as
    the report page draws it (e.g. ``docs/projection.png``). Needs matplotlib."""
    plots = _result(folder, name).get("plots") or []
    if not plots:
        raise ValueError(f"{name}.json in {folder} has no plots to draw")
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(plots), figsize=(6 * len(plots), 4.5), squeeze=False)
    for ax, p in zip(axes[0], plots):
        _draw_plot(ax, p)
    fig.tight_layout()
    return _save(fig, out, 120)


def glossy_rings_figure(folder, out) -> Path:
    """The pictures of ``glossy_rings.json`` (``benchmarks/glossy_rings.py``) side by side
    in one PNG: each linear ``(H, W, 3)`` ``.npy`` image of ``data["panels"]``
    tonemapped at the shared ``data["exposure"]`` (Reinhard, sRGB, as ``io.write_png``),
    titled with its label, its share of negative pixels (before any clamp), its mean
    relative error against the reference and its time per 1080p frame. Needs matplotlib."""
    import numpy as np
    import torch

    from torch_sh.io import tonemap

    d = _result(folder, "glossy_rings")["data"]
    panels = d["panels"]
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(panels), figsize=(3.1 * len(panels), 3.4), squeeze=False)
    for ax, pnl in zip(axes[0], panels):
        img = torch.from_numpy(np.load(Path(folder) / pnl["image"])).permute(2, 0, 1)
        ax.imshow(tonemap(img.float(), d["exposure"]).permute(1, 2, 0).numpy(),
                  interpolation="nearest")
        ax.axis("off")
        stats = [f"{_pct(pnl['negative_share'])} of pixels < 0"]
        if pnl.get("mean_error") is not None:
            stats.append(f"error {_pct(pnl['mean_error'])}")
        stats.append(_ms(pnl.get("ms_per_frame")) + " / 1080p")
        ax.set_title(f"{pnl['label']}\n" + " · ".join(stats), fontsize=7.5)
    fig.suptitle(f"{d['brdf']} sphere under {d['map']}: mean relative error against the "
                 "right-hand reference", fontsize=8)
    fig.tight_layout(rect=(0, 0, 1, 0.95), w_pad=0.4)
    return _save(fig, out, 120)


#: Results with a figure of their own (else a figure is the result's ``plots``).
FIGURES = {"gallery": gallery_figure, "glossy_rings": glossy_rings_figure}


def figure(folder, name: str, out, **options) -> Path:
    """The figure of result ``name`` (``NAME.json`` in ``folder``) as a PNG at ``out``: the
    gallery sheet (``options``: ``map_name``), the glossy-rings pictures, or else the
    result's ``plots`` side by side (:func:`plots_figure`). Needs matplotlib."""
    if name in FIGURES:
        return FIGURES[name](folder, out, **options)
    if options:
        raise ValueError(f"options {sorted(options)} are for the gallery figure, not {name!r}")
    return plots_figure(folder, name, out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python benchmarks/report.py",
                                 description="build the benchmark report page from JSON results")
    ap.add_argument("results", help="folder of the benchmarks' JSON (and .txt) results, e.g. "
                    "out/report/results")
    ap.add_argument("--out", default=None, help="the page (default: index.html beside the "
                    "results folder)")
    ap.add_argument("--readme", action="store_true",
                    help="print the documentation's tables (Markdown) from the JSON instead")
    ap.add_argument("--no-plots", action="store_true", help="tables only")
    ap.add_argument("--figure", nargs=2, default=None, metavar=("NAME", "PNG"),
                    help="write the figure of result NAME (NAME.json) to PNG instead: "
                    "'gallery' (one map's sheet), 'glossy_rings' (its pictures) or any "
                    "result with plots, e.g. 'projection'")
    ap.add_argument("--gallery-figure", default=None, metavar="PNG",
                    help="the same as --figure gallery PNG")
    ap.add_argument("--map", default=None, help="the map of the gallery figure (default: the "
                    "gallery's first)")
    args = ap.parse_args(argv)
    if args.figure and args.gallery_figure:
        ap.error("give --figure or --gallery-figure, not both")
    fig = ("gallery", args.gallery_figure) if args.gallery_figure else args.figure
    if args.map is not None and (fig is None or fig[0] != "gallery"):
        ap.error("--map goes with --figure gallery PNG (or --gallery-figure PNG)")
    try:
        if fig:
            options = {"map_name": args.map} if fig[0] == "gallery" else {}
            print(figure(args.results, fig[0], fig[1], **options))
        elif args.readme:
            sys.stdout.write(readme_tables(args.results))
        else:
            print(build_report(args.results, args.out, plots=not args.no_plots))
    except (OSError, ValueError) as e:
        print(f"report.py: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
