"""Why glossy lobes are not shaded in SH: a GGX 0.3 sphere under studio_small_03.

Three pictures of one head-on sphere (``--size`` pixels across, seen from +x, z up; GGX
roughness 0.3 with F0 = 1, no diffuse term) under studio_small_03 (from
``$TORCH_SH_ENVMAPS`` (default ``data/envmaps/``), as a ``--map-rows`` × 2·rows lat-long
of mean 1, the same array for the shader and the reference; ``--map procedural``: the
built-in sky, also taken where the map is absent):

* left, SH l = 16: ``DeferredShader(brdf=GGX(0.3))`` forced to the SH method at l = 16
  (its BRDF texture, unwindowed lighting), clamped at 0 as the shader clamps it; its
  negative pixels (any channel < 0) are counted before the clamp, by ``shade_specular``;
* middle, the shader's default: the same shader with the method its planner picks;
* right, the reference: ``tests/oracle/envmap_numpy.shade_exact`` (NumPy float64, the
  exact ``∫ L f cos`` of the map's bilinear interpolant, ``rel_tol`` 1e-3), computed in
  ``--jobs`` processes and cached in ``benchmarks/out/glossy_rings_cache``.

Each gets its share of negative pixels, its mean relative error against the reference
(:func:`torch_sh.shading.plan.mean_relative_error`) and its time per 1920×1080 frame
(the gallery's ``per_frame``: float32, no autograd, a sphere grown until one call takes
``--time-budget`` s; the reference: the oracle's core-seconds per pixel, where computed).

Writes ``glossy_rings.json`` (``--json``, else ``$TORCH_SH_BENCH_JSON/glossy_rings.json``,
else ``benchmarks/out/glossy_rings.json``), the three linear images ``(n, n, 3)`` float16
as ``.npy`` in ``glossy_rings/`` beside it, and ``benchmarks/out/glossy_rings.png`` drawn
from them by ``python benchmarks/report.py FOLDER --figure glossy_rings PNG`` (as
``docs/glossy_rings.png`` is); prints a table. ``--quick`` (a 64-row map, a 32-pixel
sphere, one repeat) takes well under a minute on 2 cores; the default (128 rows, 96
pixels) a few minutes, most of it the reference, once.

    python benchmarks/glossy_rings.py [--quick] [--size 96] [--map-rows 128]
"""

from __future__ import annotations

import argparse
import concurrent.futures
import hashlib
import math
import multiprocessing
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from _timing import clock_name, json_path, markdown_table, real_map, run_info, table, write_json
from gallery import ENVMAPS, FRAME, ROOT, VIEW, per_frame, sphere

import torch_sh
from tests.oracle import envmap_numpy as oracle_env
from tests.oracle import sh_numpy as oracle
from torch_sh.scenes import procedural_sky
from torch_sh.shading.plan import MaterialPlan, mean_relative_error
from torch_sh.shading.sh_specular import shade_specular

MAP = "studio_small_03_1k.hdr"
ROUGHNESS = 0.3
L_SH = 16
REL_TOL = 1e-3
CACHE = ROOT / "benchmarks" / "out" / "glossy_rings_cache"


def load_map(name: str, rows: int) -> tuple[str, torch.Tensor]:
    """``(stem, (3, rows, 2 rows) float64 lat-long of mean 1)``; the procedural sky for
    ``"procedural"`` or where the file is absent (said on stderr)."""
    p = ENVMAPS / name
    if name != "procedural" and p.is_file():
        return p.stem, real_map(p, rows)
    if name != "procedural":
        print(f"{p} not found: using the procedural sky", file=sys.stderr)
    sky = procedural_sky(rows, 2 * rows, torch.float64)
    return "procedural_sky", sky / sky.mean()


def gbuffer(n: int) -> tuple[torch_sh.GBuffer, torch.Tensor]:
    """The glossy head-on sphere ``(1, C, n, n)`` float32 (F0 = 1, no albedo) and its mask."""
    nrm, v, inside = sphere(n)

    def image(values):
        out = torch.zeros(3, n, n)
        out[:, inside] = torch.as_tensor(values, dtype=torch.float32).reshape(-1, 3).T
        return out[None]

    g = torch_sh.GBuffer(normal=image(nrm), view=image(v), mask=inside[None, None],
                         albedo=None, specular=image(np.ones_like(nrm)))
    return g, inside


def _reference_chunk(env: np.ndarray, nrm: np.ndarray, v: np.ndarray) -> tuple:
    t0 = time.perf_counter()
    out = oracle_env.shade_exact(env, nrm, v, oracle.ggx(ROUGHNESS, np.ones(3)), rel_tol=REL_TOL)
    return np.broadcast_to(out, (nrm.shape[0], 3)).copy(), time.perf_counter() - t0


def reference(env: np.ndarray, nrm: np.ndarray, v: np.ndarray, jobs: int,
              cache: Path | None) -> tuple[np.ndarray, float]:
    """The exact shading ``(N, 3)`` and the oracle's core-seconds per pixel (from the
    cache when there; computed in ``jobs`` processes otherwise)."""
    key = hashlib.sha1(env.tobytes() + nrm.tobytes() + v.tobytes()
                       + f"ggx{ROUGHNESS}{REL_TOL}".encode()).hexdigest()[:20]
    path = None if cache is None else cache / f"{key}.npz"
    if path is not None and path.is_file():
        z = np.load(path)
        return z["shade"], float(z["seconds_per_pixel"])
    print(f"computing the exact reference of {nrm.shape[0]} pixels ({jobs} process(es)) ...",
          file=sys.stderr, flush=True)
    parts = np.array_split(np.arange(nrm.shape[0]), max(1, min(jobs, nrm.shape[0])))
    if len(parts) > 1:
        ctx = multiprocessing.get_context("spawn")
        with concurrent.futures.ProcessPoolExecutor(len(parts), mp_context=ctx) as ex:
            done = list(ex.map(_reference_chunk, [env] * len(parts),
                               [nrm[i] for i in parts], [v[i] for i in parts]))
    else:
        done = [_reference_chunk(env, nrm, v)]
    shade = np.concatenate([d[0] for d in done])
    per_px = sum(d[1] for d in done) / nrm.shape[0]
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, shade=shade, seconds_per_pixel=per_px)
    return shade, per_px


def pct(x) -> str:
    """A share as the README writes it: ``0 %``, ``2.0 %``, ``39 %``; None as ``—``."""
    if x is None:
        return "—"
    return "0 %" if x == 0 else f"{100 * x:.1f} %" if x < 0.1 else f"{100 * x:.0f} %"


def duration(ms) -> str:
    """Milliseconds as ``850 ms``, ``42.8 s`` or ``48.3 h``; None as ``—``."""
    if ms is None:
        return "—"
    return f"{ms:.3g} ms" if ms < 1e3 else f"{ms / 1e3:.3g} s" if ms < 3.6e6 else \
        f"{ms / 3.6e6:.3g} h"


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help="a 64-row map, a 32-pixel sphere, one repeat")
    ap.add_argument("--map", default=MAP, help=f"map file in the maps folder, or "
                    f"'procedural' (default {MAP})")
    ap.add_argument("--size", type=int, default=None, help="sphere pixels across (default "
                    "96, --quick 32)")
    ap.add_argument("--map-rows", type=int, default=None,
                    help="rows of the lat-long map (default 128, --quick 64)")
    ap.add_argument("--time-budget", type=float, default=None,
                    help="seconds one timed call should take (default 0.5, --quick 0.1)")
    ap.add_argument("--repeats", type=int, default=None, help="timing repeats (default 5, "
                    "--quick 1)")
    ap.add_argument("--jobs", type=int, default=2, help="processes for the reference")
    ap.add_argument("--json", default=None, help="the JSON to write (images go to "
                    "glossy_rings/ beside it)")
    ap.add_argument("--no-cache", action="store_true", help="recompute the reference")
    ap.add_argument("--threads", type=int, default=None, help="torch threads")
    args = ap.parse_args(argv)
    q = args.quick
    n = args.size or (32 if q else 96)
    rows = args.map_rows or (64 if q else 128)
    budget = args.time_budget or (0.1 if q else 0.5)
    repeats = args.repeats or (1 if q else 5)
    for name, value, lo in (("--size", n, 4), ("--map-rows", rows, 8),
                            ("--time-budget", budget, 0), ("--repeats", repeats, 1),
                            ("--jobs", args.jobs, 1),
                            ("--threads", 1 if args.threads is None else args.threads, 1)):
        if value < lo:
            ap.error(f"{name} must be >= {lo}, got {value}")
    if args.threads:
        torch.set_num_threads(args.threads)
    out_json = json_path(__file__, args.json) or ROOT / "benchmarks" / "out" / "glossy_rings.json"
    img_dir = out_json.parent / "glossy_rings"
    img_dir.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()

    mname, img = load_map(args.map, rows)
    env = torch_sh.Environment(img.float())
    nrm, v, inside = sphere(n)
    ref, per_px = reference(img.numpy(), nrm, v, args.jobs, None if args.no_cache else CACHE)
    ref = torch.from_numpy(ref)
    brdf = torch_sh.GGX(ROUGHNESS)
    shader = torch_sh.DeferredShader(brdf=brdf)
    g, _ = gbuffer(n)

    def forced(gb, mp):
        plan = shader.plan(gb, env)
        return plan if mp is None else replace(
            plan, specular=replace(plan.specular, methods={None: mp}))

    with torch.no_grad():
        t0 = time.perf_counter()
        chosen = shader.plan(g, env).specular.methods[None]
        plan_ms = (time.perf_counter() - t0) * 1e3
        sh_plan = MaterialPlan(None, "sh", L_SH)
        raw = shade_specular(shader.texture(None), brdf, g.normal[0][:, inside].T,
                             g.view[0][:, inside].T, g.specular[0][:, inside].T,
                             env.sh(L_SH).float(), l_max=L_SH)[0]          # (N, 3) unclamped
        panels = []
        for label, mp, key in ((f"SH l={L_SH}, clamped", sh_plan, "sh"),
                               (f"shader default: {chosen.label}", None, "default")):
            out = shader(g, env, plan=forced(g, mp))[0]                 # (3, n, n)
            pred = out[:, inside].T.double()

            def call(k, mp=mp):
                gk, ink = gbuffer(k)
                pk = forced(gk, mp)
                return (lambda: shader(gk, env, plan=pk)), int(ink.sum())
            ms = per_frame(call, n, budget, repeats)[0]
            neg = raw if key == "sh" else pred
            panels.append({"label": label, "method": (mp or chosen).label, "key": key,
                           "image": out.permute(1, 2, 0),
                           "negative_share": float((neg < 0).any(-1).double().mean()),
                           "mean_error": mean_relative_error(pred, ref),
                           "ms_per_frame": ms})
    ref_img = torch.zeros(n, n, 3, dtype=torch.float64)
    ref_img[inside] = ref
    panels.append({"label": "reference: exact integral", "method": "NumPy oracle",
                   "key": "reference", "image": ref_img,
                   "negative_share": float((ref < 0).any(-1).double().mean()),
                   "mean_error": None,
                   "ms_per_frame": per_px * FRAME * 1e3 if math.isfinite(per_px) else None})
    for p in panels:
        f = f"glossy_rings/{p['key']}.npy"
        np.save(out_json.parent / f, p["image"].numpy().astype(np.float16))
        p["image"] = f
    exposure = float(1.8 / ref.sum(-1).clamp_min(1e-12).median())  # median pixel → ~0.6
    total = time.perf_counter() - t_start

    cols = ["picture", "method", "pixels < 0 (before any clamp)", "mean rel. error",
            "time per 1080p frame"]
    trows = [[pos, p["label"], pct(p["negative_share"]), pct(p["mean_error"]),
              duration(p["ms_per_frame"])] for pos, p in zip(("left", "middle", "right"),
                                                              panels)]
    brdf_text = f"GGX r={ROUGHNESS:g}, F0 1"
    result = {
        "name": "glossy_rings",
        "title": f"Glossy rings: {brdf_text} under {mname}, SH l={L_SH} vs the shader's "
                 "default vs the exact reference",
        "run": run_info(q),
        "notes": [f"{n}×{n} head-on sphere seen from {VIEW} (z up), {int(inside.sum())} "
                  f"pixels; map {rows}×{2 * rows} lat-long, mean 1, the same array for the "
                  "shader and the reference",
                  f"reference: tests/oracle/envmap_numpy.shade_exact (rel_tol {REL_TOL:g}); "
                  "its time: the oracle's core-seconds per pixel × 2073600",
                  f"shader: DeferredShader(brdf=GGX({ROUGHNESS:g})), planner pick "
                  f"{chosen.label} (predicted {pct(chosen.predicted_error)}, planned in "
                  f"{plan_ms:.0f} ms); SH l={L_SH}: the same shader forced to it",
                  f"times: median of {repeats} calls ({clock_name()}), float32, no autograd, "
                  f"{torch.get_num_threads()} thread(s), on a sphere grown until one call "
                  f"takes ~{budget:g} s, × 2073600 / covered pixels",
                  f"total {total:.0f} s"],
        "tables": [table(f"{brdf_text} sphere under {mname} ({n}×{n}, map {rows}×{2 * rows}): "
                         "the pictures of docs/glossy_rings.png", cols, trows, readme=True)],
        "data": {"map": mname, "brdf": brdf_text, "size": n, "map_rows": rows,
                 "view": list(VIEW), "exposure": exposure, "panels": panels},
    }
    write_json(out_json, result)
    print(f"# {result['title']}\n")
    for note in result["notes"]:
        print(f"- {note}")
    print()
    print(markdown_table(cols, trows))
    print(f"\njson: {out_json}")
    try:
        from report import figure

        png = ROOT / "benchmarks" / "out" / "glossy_rings.png"
        print(f"figure: {figure(out_json.parent, 'glossy_rings', png)}")
    except ImportError:
        print("matplotlib not installed: no figure drawn")
    return result


if __name__ == "__main__":
    main()
