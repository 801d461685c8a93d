"""The benchmark report: JSON results → one self-contained page (benchmarks/report.py), the
benchmarks' JSON convention (benchmarks/_timing.py), the gallery (benchmarks/gallery.py),
``torch-sh bench --report`` and the figures drawn from the JSON (the documentation's tables
from it: tests/test_docs.py)."""

import importlib.util
import json
import math
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from torch_sh.cli import main

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "benchmarks"


def _bench_module(name: str):
    """A benchmarks/ script imported as a module (its folder on sys.path, as when run)."""
    if str(BENCH) not in sys.path:
        sys.path.insert(0, str(BENCH))
    spec = importlib.util.spec_from_file_location(f"_bench_{name}", BENCH / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


timing = _bench_module("_timing")
report = _bench_module("report")


def _result(name="demo", **extra):
    body = {"name": name, "title": f"{name} title", "run": {"command": "python x.py",
                                                             "torch": "2", "quick": True}}
    body.update(extra)
    return body


# ----------------------------------------------------------------------------- convention
def test_write_json_is_plain_json_with_nan_as_null(tmp_path):
    data = _result(tables=[timing.table("t", ["a", "b"], [(1, float("nan")),
                                                         (np.float32(2.5), torch.tensor(3))])],
                   data={"inf": math.inf, "path": Path("x/y"), "arr": np.arange(3)})
    p = timing.write_json(tmp_path / "sub" / "demo.json", data)
    loaded = json.loads(p.read_text())  # strict JSON: NaN would not parse in other readers
    assert loaded["schema"] == report.SCHEMA == timing.SCHEMA
    assert loaded["tables"][0]["rows"] == [[1, None], [2.5, 3]]
    assert loaded["data"] == {"inf": None, "path": "x/y", "arr": [0, 1, 2]}
    assert not list((tmp_path / "sub").glob("*.tmp"))


def test_json_path_from_option_or_environment(tmp_path, monkeypatch):
    monkeypatch.delenv(timing.JSON_ENV, raising=False)
    assert timing.json_path("/a/b/glossy.py") is None
    assert timing.json_path("/a/b/glossy.py", "o.json") == Path("o.json")
    monkeypatch.setenv(timing.JSON_ENV, str(tmp_path))
    assert timing.json_path("/a/b/glossy.py") == tmp_path / "glossy.json"


# ----------------------------------------------------------------------------- the page
def _synthetic_results(folder: Path) -> None:
    timing.write_json(folder / "alpha.json", _result(
        "alpha", notes=["a <note> & more"],
        tables=[timing.table("speed <b>", ["l_max", "ms"], [[2, 12.3456], [4, 98765.4]]),
                timing.table("long", ["i"], [[i] for i in range(40)])],
        plots=[{"title": "p", "x_label": "x", "y_label": "y", "x_log": True, "y_log": True,
                "series": [{"label": "s", "x": [1, 10], "y": [0.1, None],
                            "point_labels": ["one", "ten"]}]}]))
    (folder / "beta.txt").write_text("| beta printed | 42 |\n")
    (folder / "alpha.txt").write_text("ALPHA PRINTED TEXT\n")  # has JSON: not shown
    (folder / "other.json").write_text(json.dumps({"not": "ours"}))
    (folder / "broken.json").write_text("{")


def test_report_page_is_generated_from_the_json(tmp_path):
    res = tmp_path / "results"
    _synthetic_results(res)
    page = report.build_report(res)
    assert page == tmp_path / "index.html"
    text = page.read_text()
    # tables: every value from the JSON, formatted, never transcribed
    for cell in ('<td class="n">12.3</td>', '<td class="n">98765</td>', "<th>l_max</th>",
                 '<td class="n">39</td>'):
        assert cell in text
    assert "speed &lt;b&gt;" in text and "a &lt;note&gt; &amp; more" in text  # escaped
    assert re.search(r"<details class=\"table\"><summary>long", text)  # 40 rows: folded
    # a script without JSON shows what it printed; one with JSON does not
    assert "| beta printed | 42 |" in text and "ALPHA PRINTED TEXT" not in text
    assert "other" not in re.findall(r'<section id="([^"]+)"', text)  # foreign schema
    assert "broken.json" in text  # unreadable JSON: said so
    # self-contained: every image is embedded, nothing is fetched
    srcs = re.findall(r'src="([^"]*)"', text)
    assert srcs and all(s.startswith("data:image/") for s in srcs)
    assert "http://" not in text and "https://" not in text


def test_report_without_matplotlib_keeps_the_tables(tmp_path, monkeypatch):
    res = tmp_path / "results"
    _synthetic_results(res)
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib → ImportError
    text = report.render_html(report.load_results(res))
    assert "matplotlib is not installed" in text and '<td class="n">12.3</td>' in text
    assert "data:image/png" not in text


def test_report_module_command(tmp_path, capsys):
    res = tmp_path / "results"
    _synthetic_results(res)
    assert report.main([str(res), "--out", str(tmp_path / "p" / "page.html")]) == 0
    assert (tmp_path / "p" / "page.html").is_file()
    assert report.main([str(tmp_path / "nothing")]) == 2
    assert "results folder not found" in capsys.readouterr().err


def test_glossy_results_survive_json(tmp_path):
    """``glossy.py --replot X.json`` redraws the README figure from the JSON: the results
    come back as they went in (an infinite error as null and back)."""
    glossy = _bench_module("glossy")
    results = {("m1", "GGX", 0.1): {"methods": [("SH l=2", "sh", 0.5, 10.0, ""),
                                                ("FIS k=4", "fis", math.inf, 20.0, "†")],
                                    "planner": ("SH l=2", "sh", 0.5, 10.0, "")},
               ("m2", "GGX", 0.1): {"methods": [("split-sum", "fis", 0.01, 1.0, "")],
                                    "planner": ("split-sum", "fis", 0.01, 1.0, "")}}
    data = glossy.results_to_json(results, ["m1", "m2"], [("GGX", 0.1)])
    p = timing.write_json(tmp_path / "g.json", {"name": "glossy", "data": data})
    back = glossy.results_from_json(json.loads(p.read_text())["data"])
    assert back == (results, ["m1", "m2"], [("GGX", 0.1)])
    matrix = glossy.planner_matrix(*back)
    assert matrix["rows"] == [["GGX r=0.1", "50.0 % SH l=2", "1.0 % split-sum"]]


# ----------------------------------------------------------------------------- gallery
@pytest.fixture(scope="module")
def tiny_gallery(tmp_path_factory):
    """A --quick gallery of the procedural sky on tiny sizes (a few seconds)."""
    out = tmp_path_factory.mktemp("gallery") / "results" / "gallery.json"
    gallery = _bench_module("gallery")
    result = gallery.main(["--quick", "--maps", "procedural", "--size", "8", "--map-rows",
                           "16", "--time-budget", "0.002", "--jobs", "1", "--no-cache",
                           "--json", str(out)])
    return out, result


def test_gallery_json_images_and_errors(tiny_gallery):
    out, result = tiny_gallery
    saved = json.loads(out.read_text())
    g = saved["gallery"]
    assert [r["material"] for r in g["rows"]] == ["matte", "plastic", "rough metal",
                                                  "smooth metal"]
    assert {r["map"] for r in g["rows"]} == {"procedural_sky"}
    for r in g["rows"]:
        assert (out.parent / r["reference"]).is_file()
        assert sum(c["planner"] for c in r["cells"]) == 1, r["material"]
        for c in r["cells"]:
            assert (out.parent / c["image"]).is_file() and (out.parent / c["heatmap"]).is_file()
            assert math.isfinite(c["mean_error"]) and c["ms_per_frame"] > 0
        if r["material"] != "matte":  # every method the planner chooses from has a column
            names = " ".join(c["method"] for c in r["cells"])
            assert all(k in names for k in ("SH l=", "split-sum", "FIS k="))
    # the reference and the shader agree where they must: l = 8 diffuse of a smooth sky
    matte = next(r for r in g["rows"] if r["material"] == "matte")
    l8 = next(c for c in matte["cells"] if c["method"].startswith("SH l=8"))
    assert l8["mean_error"] < 0.01
    assert len(saved["tables"][0]["rows"]) == sum(len(r["cells"]) for r in g["rows"])


def test_gallery_in_the_report(tiny_gallery):
    out, result = tiny_gallery
    text = report.render_html(report.load_results(out.parent))
    n_cells = sum(len(r["cells"]) for r in result["gallery"]["rows"])
    # every picture and heatmap embedded, plus the references and one plot per material
    assert text.count('src="data:image/png;base64,') >= 2 * n_cells + 4
    assert text.count('class="card chosen"') == 4
    assert "linear-gradient" in text  # the heatmap legend


def test_gallery_figure_sheet(tiny_gallery, tmp_path):
    import cv2

    out, result = tiny_gallery
    png = report.gallery_figure(out.parent, tmp_path / "sheet.png")
    img = cv2.imread(str(png))
    assert img is not None and np.unique(img.reshape(-1, 3), axis=0).shape[0] > 64
    with pytest.raises(ValueError, match="procedural_sky"):
        report.gallery_figure(out.parent, tmp_path / "x.png", "no_such_map")


def test_gallery_figure_commands(tiny_gallery, tmp_path, capsys):
    """``--figure gallery PNG [--map]`` and the older ``--gallery-figure PNG`` draw the sheet;
    ``--map`` goes with the gallery only."""
    out, _ = tiny_gallery
    res = str(out.parent)
    assert report.main([res, "--figure", "gallery", str(tmp_path / "a.png"), "--map",
                        "procedural_sky"]) == 0
    assert report.main([res, "--gallery-figure", str(tmp_path / "b.png")]) == 0
    assert (tmp_path / "a.png").stat().st_size > 1000 and (tmp_path / "b.png").is_file()
    assert report.main([res, "--figure", "gallery", str(tmp_path / "c.png"), "--map",
                        "nowhere"]) == 2
    assert "procedural_sky" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        report.main([res, "--figure", "projection", str(tmp_path / "d.png"), "--map", "x"])


# ----------------------------------------------------------------------------- figures
def _png(path):
    import cv2

    img = cv2.imread(str(path))
    assert img is not None, path
    return img


def _synthetic_figures(folder: Path) -> None:
    """A projection-like result with two plots and a glossy-rings result whose left
    picture is striped (half its pixels negative), the others smooth."""
    timing.write_json(folder / "projection.json", _result("projection", plots=[
        {"title": f"{lay}: sweep", "x_label": "ms", "y_label": "error", "x_log": True,
         "y_log": True, "series": [{"label": f"l_max={L}", "style": "o-", "color": c,
                                    "x": [0.1 * L, 1.0 * L], "y": [1e-2, 1e-8],
                                    "point_labels": ["32", "512"]}
                                   for L, c in ((2, "C0"), (8, "C2"))]}
        for lay in ("latlong", "angular")]))
    n = 24
    (folder / "glossy_rings").mkdir(parents=True, exist_ok=True)
    yy = np.arange(n)[:, None, None] * np.ones((1, n, 3))
    images = {"sh": np.where((yy // 3) % 2 == 0, 4.0, 0.0),
              "default": np.full((n, n, 3), 1.0), "reference": np.full((n, n, 3), 1.02)}
    panels = []
    for key, img in images.items():
        np.save(folder / "glossy_rings" / f"{key}.npy", img.astype(np.float16))
        panels.append({"label": key, "method": key, "key": key,
                       "image": f"glossy_rings/{key}.npy",
                       "negative_share": 0.5 if key == "sh" else 0.0,
                       "mean_error": None if key == "reference" else 0.3,
                       "ms_per_frame": 1234.5})
    timing.write_json(folder / "glossy_rings.json", _result(
        "glossy_rings", data={"map": "synthetic", "brdf": "GGX r=0.3", "size": n,
                              "exposure": 1.0, "panels": panels}))


def test_figure_command_draws_the_plots_of_a_json(tmp_path, capsys):
    """``--figure projection PNG``: the result's plots side by side, from the JSON alone."""
    res = tmp_path / "results"
    _synthetic_figures(res)
    png = tmp_path / "docs" / "projection.png"
    assert report.main([str(res), "--figure", "projection", str(png)]) == 0
    assert capsys.readouterr().out.strip() == str(png)
    img = _png(png)
    assert img.shape[1] > 1.8 * img.shape[0]  # two panels side by side
    # the curves' colours (C0 blue, C2 green) are drawn, not just axes
    b, g, r = (img[..., k].astype(int) for k in range(3))
    assert ((b - r > 80) & (b > 150)).sum() > 50 and ((g - r > 50) & (g - b > 50)).sum() > 50
    # a result without plots, or none of that name: one line, exit 2
    timing.write_json(res / "bare.json", _result("bare"))
    assert report.main([str(res), "--figure", "bare", str(tmp_path / "x.png")]) == 2
    assert "no plots" in capsys.readouterr().err
    assert report.main([str(res), "--figure", "nosuch", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err
    assert "nosuch.json" in err and "projection" in err
    assert not (tmp_path / "x.png").exists()


def test_glossy_rings_figure_from_json(tmp_path):
    """The pictures come from the JSON's images: the striped left panel shows its stripes,
    the smooth ones do not; the page embeds the same figure."""
    res = tmp_path / "results"
    _synthetic_figures(res)
    png = report.figure(res, "glossy_rings", tmp_path / "rings.png")
    grey = _png(png).mean(-1)
    H, W = grey.shape
    assert W > 2.5 * H
    band = grey[int(0.3 * H):int(0.8 * H)]  # through the pictures, below the titles
    thirds = [band[:, int(k * W / 3) + 20:int((k + 1) * W / 3) - 20] for k in range(3)]
    stripes = [np.abs(np.diff(t.mean(1))).max() for t in thirds]
    assert stripes[0] > 100 and max(stripes[1:]) < 20, stripes
    text = report.render_html(report.load_results(res))
    assert re.search(r'<section id="glossy_rings">.*?<img class="figure" src="data:image/png',
                     text, re.S)


def test_glossy_rings_script_writes_its_json(tmp_path):
    """``benchmarks/glossy_rings.py`` on the procedural sky and tiny sizes: three pictures
    saved beside the JSON, their metrics, the README table and the figure from them."""
    rings = _bench_module("glossy_rings")
    out = tmp_path / "results" / "glossy_rings.json"
    rings.main(["--map", "procedural", "--size", "10", "--map-rows", "32", "--time-budget",
                "0.002", "--repeats", "1", "--jobs", "1", "--no-cache", "--json", str(out)])
    saved = json.loads(out.read_text())
    panels = saved["data"]["panels"]
    assert [p["key"] for p in panels] == ["sh", "default", "reference"]
    imgs = [np.load(out.parent / p["image"]) for p in panels]
    assert all(i.shape == (10, 10, 3) for i in imgs)
    assert all(float(i.min()) >= 0 for i in imgs)  # SH shown clamped; the others never < 0
    assert panels[1]["negative_share"] == panels[2]["negative_share"] == 0
    assert 0 <= panels[0]["negative_share"] <= 1
    for p in panels[:2]:
        assert math.isfinite(p["mean_error"]) and p["ms_per_frame"] > 0
    # the default meets the planner's tolerance against the exact reference here
    assert panels[1]["mean_error"] < 0.05
    t = saved["tables"][0]
    assert t["readme"] and [r[0] for r in t["rows"]] == ["left", "middle", "right"]
    assert report.figure(out.parent, "glossy_rings", tmp_path / "f.png").is_file()


def test_projection_peak_memory_ignores_the_parent_size():
    """``projection.peak_memory`` counts the child's call only: a child's ``ru_maxrss``
    keeps its parent's size at ``exec``, which passed 600 MiB off as the call's peak."""
    projection = _bench_module("projection")
    parent = torch.ones(100 * 2**20)  # 400 MiB resident here
    [(hw, L, peak, table_mib)] = projection.peak_memory(quick=True)
    assert parent[-1] == 1 and (hw, L) == ("1024x2048", 16)
    assert 1 <= peak < 200 < table_mib, peak  # the 1024x2048 call itself: ~30 MiB


def test_docs_figures_are_drawn_from_the_committed_json(tmp_path):
    """docs/projection.png and docs/glossy_rings.png are what ``python benchmarks/report.py
    benchmarks/results --figure NAME PNG`` draws from the committed JSON (redraw them when
    it changes)."""
    pytest.importorskip("matplotlib")
    results = BENCH / "results"
    for name in ("projection", "glossy_rings"):
        drawn = _png(report.figure(results, name, tmp_path / f"{name}.png")).astype(float)
        docs = _png(ROOT / "docs" / f"{name}.png").astype(float)
        assert docs.shape == drawn.shape, name
        assert np.abs(docs - drawn).mean() < 2.0, name  # fonts may differ, not the content


# ----------------------------------------------------------------------------- CLI
_JSON_SCRIPT = """import json, os, sys
d = os.environ["TORCH_SH_BENCH_JSON"]
json.dump({"schema": "torch_sh.bench/1", "name": "withjson", "title": "With JSON",
           "tables": [{"title": "t", "columns": ["quick", "value"],
                       "rows": [["--quick" in sys.argv, 31415.9]]}]},
          open(os.path.join(d, "withjson.json"), "w"))
print("printed by withjson")
"""


def test_bench_report_writes_the_page(tmp_path, capsys):
    d = tmp_path / "benchmarks"
    d.mkdir()
    (d / "withjson.py").write_text(_JSON_SCRIPT)
    (d / "textonly.py").write_text("print('TEXT ONLY 2718')\n")
    out = tmp_path / "r"
    assert main(["bench", "--dir", str(d), "--out", str(out), "--report", "--quick",
                 "--quiet"]) == 0
    assert "index.html" in capsys.readouterr().out.splitlines()[-1]
    page = (out / "index.html").read_text()
    assert '<td class="n">31416</td>' in page and "<td>yes</td>" in page  # from the JSON
    assert "TEXT ONLY 2718" in page and "printed by withjson" not in page
    assert (out / "results" / "textonly.txt").read_text() == "TEXT ONLY 2718\n"
    # existing outputs are kept without --overwrite (one line, exit 2)
    assert main(["bench", "--dir", str(d), "--out", str(out), "--report", "--quiet"]) == 2
    assert "--overwrite" in capsys.readouterr().err
    # a stale JSON of a script that no longer writes one is not passed off as this run's
    timing.write_json(out / "results" / "textonly.json", _result("textonly", notes=["STALE"]))
    assert main(["bench", "--dir", str(d), "--out", str(out), "--report", "--quiet",
                 "--overwrite"]) == 0
    page = (out / "index.html").read_text()
    assert "STALE" not in page and "TEXT ONLY 2718" in page


# ----------------------------------------------------------------------------- tables
def test_generated_tables_are_the_json_tables(tmp_path):
    """Every table a result marks ``readme`` comes out with its columns and formatted rows,
    under its result's name; unmarked ones do not; the Markdown names the source."""
    res = tmp_path / "results"
    timing.write_json(res / "alpha.json", _result("alpha", tables=[
        timing.table("shown", ["l_max", "ms"], [[2, 12.3456], [4, float("nan")]], readme=True),
        timing.table("hidden", ["x"], [[1]])]))
    [t] = report.generated_tables(res)
    assert (t["name"], t["title"], t["columns"]) == ("alpha", "shown", ["l_max", "ms"])
    assert t["rows"] == [["2", "12.3"], ["4", "—"]]
    md = report.readme_tables(res)
    assert md.startswith(f"<!-- from {res.resolve().as_posix()}/alpha.json: shown (")
    assert "| 2 | 12.3 |" in md and "hidden" not in md


# ----------------------------------------------------------------------------- browser
@pytest.mark.browser
def test_page_renders_in_headless_chromium(tiny_gallery, tmp_path):
    exe = next((shutil.which(n) for n in ("chromium", "chromium-browser") if shutil.which(n)),
               None)
    if exe is None:
        pytest.skip("no chromium binary found")
    import cv2

    out, _ = tiny_gallery
    res = out.parent
    _synthetic_results(res)
    page = report.build_report(res, tmp_path / "index.html")
    shot = tmp_path / "shot.png"
    subprocess.run([exe, "--headless", "--disable-gpu", "--no-sandbox", f"--screenshot={shot}",
                    "--window-size=1200,3000", page.as_uri()], capture_output=True,
                   timeout=180, check=False)
    assert shot.is_file(), "chromium wrote no screenshot"
    img = cv2.imread(str(shot))
    assert img is not None and img.shape[:2] == (3000, 1200)
    colours = np.unique(img.reshape(-1, 3), axis=0).shape[0]
    chroma = img.max(-1).astype(int) - img.min(-1).astype(int)
    assert colours >= 256, colours                      # not blank
    assert (chroma > 60).mean() > 0.01                  # the pictures and heatmaps show
