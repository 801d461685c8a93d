"""The benchmark report: JSON results → one self-contained page (torch_sh.report), the
benchmarks' JSON convention (benchmarks/_timing.py), the gallery (benchmarks/gallery.py),
``torch-sh bench --report`` and the README tables generated from the JSON."""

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

from torch_sh import report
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


# ----------------------------------------------------------------------------- README
def test_readme_tables_come_from_the_committed_json():
    """The README's generated tables equal ``python -m torch_sh.report benchmarks/results
    --readme``: regenerate them with it when the JSON changes."""
    tables = report.readme_tables(BENCH / "results")
    assert tables.count("<!-- from benchmarks/results/") >= 1
    readme = (ROOT / "README.md").read_text()
    for block in tables.strip().split("\n\n"):
        assert block in readme, block.splitlines()[0]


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
