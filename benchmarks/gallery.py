"""The visual accuracy gallery: what each shading method looks like next to the exact answer.

For a few maps (real ones from ``$TORCH_SH_ENVMAPS``, default ``data/envmaps/``: grace,
studio, venice; the procedural sky where none is found or with ``--maps procedural``) and
four materials — matte (Lambert, albedo 0.8), plastic (red Lambert + white Phong 60,
specular 0.05), rough metal (GGX 0.5, gold F0) and smooth metal (GGX 0.1, silver F0) — a
head-on sphere (``--size`` pixels across, seen from +x, z up) is shaded by

* the reference: ``tests/oracle/envmap_numpy.shade_exact`` (the NumPy float64 oracle: the
  exact ``∫ L f cos`` of the map's bilinear interpolant, per-pixel relative accuracy
  ~1e-4 at its ``rel_tol = 1e-3``; Lambert and the lobes are integrated apart, the
  shading is linear in the BRDF), cached on disk in ``benchmarks/out/gallery_cache``;
* every method the planner of :class:`torch_sh.DeferredShader` can choose, each forced
  through the shader's own ``forward`` (a plan whose ``MaterialPlan`` is replaced): SH at
  l = 4 and 16 with the BRDF texture, split-sum, FIS with 16 and 256 samples, FIS-64 with
  the map's brightest texels as point lights (where the light grid resolves the lobe),
  and the planner's own pick (``tolerance = 0.02``) where it is none of these. Matte has
  no plan (the shader reads the Environment's irradiance map): its columns are that, R&H's
  9 terms with the non-negative kernel, and ``shade_diffuse`` with the exact
  clamped-cosine kernel at l = 2, 4, 8.

Each method gets its picture (the row's exposure), a heatmap of the per-pixel relative
error ``|Σc pred − Σc ref| / Σc ref`` (log scale, 0.1 % … 100 %), its mean relative error
(:func:`torch_sh.shading.plan.mean_relative_error`) and its time per 1920×1080 frame:
the median over repeats of the same forced shader call on a larger head-on sphere (grown
until one call takes ``--time-budget`` seconds, so that per-call overheads do not pass for
per-pixel work), float32, no autograd, scaled by 2073600 / covered pixels.

Writes ``gallery.json`` (``--json``, else ``$TORCH_SH_BENCH_JSON/gallery.json``, else
``benchmarks/out/gallery.json``) and the PNGs in ``gallery/`` beside it; prints a table.
``--quick`` (one map at 32×64, a 20-pixel sphere, one repeat) finishes in well under a
minute on 2 cores.

    python benchmarks/gallery.py [--quick] [--maps all|procedural|NAME ...] [--size 48]
"""

from __future__ import annotations

import argparse
import concurrent.futures
import functools
import hashlib
import math
import multiprocessing
import sys
import time
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from _timing import (
    ENVMAPS,
    clock,
    clock_name,
    json_path,
    measure,
    real_map,
    run_info,
    table,
    write_json,
)

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import torch_sh  # noqa: E402
from tests.oracle import envmap_numpy as oracle_env  # noqa: E402
from tests.oracle import sh_numpy as oracle  # noqa: E402
from torch_sh.brdf import GGX, Phong  # noqa: E402
from torch_sh.scenes import procedural_sky  # noqa: E402
from torch_sh.shading.plan import MaterialPlan, mean_relative_error  # noqa: E402
from torch_sh.shading.prefiltered import equivalent_alpha, lights_resolve  # noqa: E402

CACHE = ROOT / "benchmarks" / "out" / "gallery_cache"
MAPS = ["grace_latlong.exr", "studio_small_03_1k.hdr", "venice_sunset_1k.hdr"]
VIEW = (1.0, 0.0, 0.0)
FRAME = 1920 * 1080
TOLERANCE = 0.02
HEAT = (1e-3, 1.0)  # heatmap range of the relative error (log scale)
REL_TOL = 1e-3      # the oracle's accuracy target

GOLD = (1.0, 0.71, 0.29)
SILVER = (0.97, 0.96, 0.91)
#: name → (albedo or None, lobe (kind, parameter) or None, specular colour or None)
MATERIALS = {
    "matte": ((0.8, 0.8, 0.8), None, None),
    "plastic": ((0.60, 0.10, 0.06), ("phong", 60.0), (0.05, 0.05, 0.05)),
    "rough metal": (None, ("ggx", 0.5), GOLD),
    "smooth metal": (None, ("ggx", 0.1), SILVER),
}


def describe(material: str) -> str:
    albedo, lobe, spec = MATERIALS[material]
    parts = [] if albedo is None else [f"Lambert albedo {albedo}"]
    if lobe is not None:
        kind, p = lobe
        parts.append(f"Phong s={p:g}, specular {spec}" if kind == "phong"
                     else f"GGX r={p:g}, F0 {spec}")
    return " + ".join(parts)


# ----------------------------------------------------------------------------- inputs
def load_maps(names: list, rows: int):
    """``[(name, (3, rows, 2 rows) float64 lat-long, mean 1)]``: the real maps found
    (probes resampled to lat-long first), area-averaged; the procedural sky if none."""
    out = []
    for f in names:
        if f == "procedural":
            continue
        p = ENVMAPS / f
        if not p.is_file():
            continue
        out.append((p.stem, real_map(p, rows)))
    if not out:
        if "procedural" not in names:
            print(f"real maps not found in {ENVMAPS}: using the procedural sky", file=sys.stderr)
        sky = procedural_sky(rows, 2 * rows, torch.float64)
        out.append(("procedural_sky", sky / sky.mean()))
    return out


def sphere(n: int):
    """Normals, views ``(N, 3)`` float64 of the head-on sphere and its ``(n, n)`` mask."""
    nrm, v = oracle_env.sphere_scene_headon(n, VIEW)
    c = (np.arange(n) + 0.5) * (2.0 / n)
    u, w = np.broadcast_arrays((c - 1.0)[None, :], (1.0 - c)[:, None])
    return nrm, v, torch.from_numpy(u * u + w * w < 1.0)


@functools.lru_cache(maxsize=4)
def gbuffer(material: str, n: int) -> tuple[torch_sh.GBuffer, torch.Tensor]:
    """The material's G-buffer of the head-on sphere ``(1, C, n, n)`` float32, and its mask."""
    nrm, v, inside = sphere(n)

    def image(values):
        out = torch.zeros(3, n, n)
        out[:, inside] = torch.as_tensor(values, dtype=torch.float32).reshape(-1, 3).T
        return out[None]

    albedo, lobe, spec = MATERIALS[material]
    k = int(inside.sum())
    g = torch_sh.GBuffer(normal=image(nrm), view=image(v), mask=inside[None, None],
                         albedo=None if albedo is None else image([albedo] * k),
                         specular=None if lobe is None else image([spec] * k))
    return g, inside


def torch_brdf(material: str):
    lobe = MATERIALS[material][1]
    if lobe is None:
        return None
    kind, p = lobe
    return Phong(p) if kind == "phong" else GGX(p)


# ----------------------------------------------------------------------------- reference
def _reference_job(env: np.ndarray, nrm: np.ndarray, v: np.ndarray, part: str):
    """One linear part of a material's exact shading ``(N, 3)``: ``"lambert"`` (albedo 1,
    ``f = 1/π``) or a material's lobe (its specular colour folded in)."""
    if part == "lambert":
        brdf = oracle.lambert(1.0)
    else:
        material = part
        kind, p = MATERIALS[material][1]
        spec = np.asarray(MATERIALS[material][2], np.float64)
        brdf = oracle.phong(p, spec) if kind == "phong" else oracle.ggx(p, spec)
    out = oracle_env.shade_exact(env, nrm, v, brdf, rel_tol=REL_TOL)
    return np.broadcast_to(out, (nrm.shape[0], 3)).copy()


def references(maps, nrm, v, workers: int, cache: Path | None) -> tuple[dict, float]:
    """``{(map, material): (N, 3)}`` exact shading, and the oracle's seconds per pixel of
    the parts computed now (NaN when all came from the cache)."""
    jobs = {}
    for mname, img in maps:
        env = img.numpy()
        for part in ["lambert"] + [m for m in MATERIALS if MATERIALS[m][1] is not None]:
            jobs[mname, part] = (env, nrm, v, part)
    parts, todo = {}, []
    for key, args in jobs.items():
        h = hashlib.sha1(args[0].tobytes() + nrm.tobytes() + v.tobytes()
                         + f"{args[3]}{MATERIALS.get(args[3])}{REL_TOL}".encode()).hexdigest()
        path = None if cache is None else cache / f"{h[:20]}.npy"
        if path is not None and path.is_file():
            parts[key] = np.load(path)
        else:
            todo.append((key, path, args))
    t0 = time.perf_counter()
    if todo:
        print(f"computing {len(todo)} exact references ({workers} process(es)) ...",
              file=sys.stderr)
    if workers > 1 and len(todo) > 1:
        ctx = multiprocessing.get_context("spawn")
        with concurrent.futures.ProcessPoolExecutor(workers, mp_context=ctx) as ex:
            futs = {ex.submit(_reference_job, *args): (key, path) for key, path, args in todo}
            for f in concurrent.futures.as_completed(futs):
                key, path = futs[f]
                parts[key] = f.result()
    else:
        for key, _path, args in todo:
            parts[key] = _reference_job(*args)
    for key, path, _args in todo:
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            np.save(path, parts[key])
    per_px = ((time.perf_counter() - t0) * max(1, min(workers, len(todo))) /
              (len(todo) * nrm.shape[0])) if todo else math.nan
    out = {}
    for mname, _img in maps:
        for m, (albedo, lobe, _spec) in MATERIALS.items():
            ref = np.zeros((nrm.shape[0], 3))
            if albedo is not None:
                ref += parts[mname, "lambert"] * np.asarray(albedo)  # lambert(1) = 1/π
            if lobe is not None:
                ref += parts[mname, m]
            out[mname, m] = ref
    return out, per_px


# ----------------------------------------------------------------------------- methods
def glossy_methods(brdf, env) -> list[MaterialPlan]:
    """The fixed columns: one or two settings of every method the planner chooses from."""
    out = [MaterialPlan(None, "sh", 4), MaterialPlan(None, "sh", 16),
           MaterialPlan(None, "split_sum"), MaterialPlan(None, "fis", samples=16),
           MaterialPlan(None, "fis", samples=256)]
    alpha = torch.tensor([float(equivalent_alpha(brdf))])
    if lights_resolve(alpha, env.latlong().shape[-2]):  # as the planner allows them
        out.append(MaterialPlan(None, "fis", samples=64, lights=True))
    return out


def forced(shader, gb, mp: MaterialPlan):
    """``shader.plan(gb)`` with the glossy material's method replaced by ``mp``."""
    plan = shader.plan(gb)
    return replace(plan, specular=replace(plan.specular, methods={None: mp}))


#: The shader's own diffuse term under an Environment (its irradiance map), then SH orders.
SHADER_DIFFUSE = "irradiance map (the shader's)"
DIFFUSE = [("SH l=2, non-negative kernel", 2, "nonnegative"),
           ("SH l=2, exact kernel", 2, None), ("SH l=4, exact kernel", 4, None),
           ("SH l=8, exact kernel", 8, None)]


def per_frame(make_call, n: int, budget: float, repeats: int) -> tuple[float, int]:
    """(ms per 1080p frame, pixels timed) of one method: ``make_call(n) → (fn, covered)``
    on an ``n``-pixel head-on sphere, grown until one call takes about ``budget`` seconds
    (at most 1080 pixels across), so that per-call overheads do not pass for per-pixel
    work; the median of ``repeats`` calls × 2073600 / covered."""
    fn, covered = make_call(n)
    t0 = clock()
    fn()
    t = clock() - t0
    grown = min(1080, int(n * math.sqrt(budget / max(t, 1e-6))))
    if grown > n:
        fn, covered = make_call(grown)
    return measure(fn, repeats)[0] * FRAME / covered, covered


def run_row(material, env, n, budget, repeats, shader_cache):
    """Pictures ``{method: (1, 3, n, n)}``, ``{method: (ms per frame, pixels timed)}``,
    and the planner's pick with its planning time, for one map and material."""
    g, _ = gbuffer(material, n)
    brdf = torch_brdf(material)
    imgs, times = {}, {}
    with torch.no_grad():
        if brdf is None:  # matte: the diffuse term only
            matte = torch_sh.DeferredShader()
            imgs[SHADER_DIFFUSE] = matte(g, env)

            def call_shader(k):
                gt, inside = gbuffer(material, k)
                return (lambda: matte(gt, env)), int(inside.sum())
            times[SHADER_DIFFUSE] = per_frame(call_shader, n, budget, repeats)
            for name, L, w in DIFFUSE:
                c = env.sh(L).float()
                imgs[name] = torch_sh.shade_diffuse(g.normal, g.albedo, c, g.mask, l_max=L,
                                                    window=w)

                def call(k, c=c, L=L, w=w):
                    gt, inside = gbuffer(material, k)
                    return (lambda: torch_sh.shade_diffuse(gt.normal, gt.albedo, c, gt.mask,
                                                           l_max=L, window=w)), int(inside.sum())
                times[name] = per_frame(call, n, budget, repeats)
            return imgs, times, {"method": SHADER_DIFFUSE, "predicted_error": None,
                                 "plan_ms": 0.0, "candidates": []}
        shader = shader_cache.setdefault(material, torch_sh.DeferredShader(
            brdf=brdf, tolerance=TOLERANCE))
        t0 = time.perf_counter()
        mp = shader.plan(g, env).specular.methods[None]
        plan_ms = (time.perf_counter() - t0) * 1e3
        methods = glossy_methods(brdf, env)
        if mp.label not in [m.label for m in methods]:
            methods.append(mp)
        with warnings.catch_warnings():  # "tolerance cannot be met": in the JSON instead
            warnings.simplefilter("ignore")
            for m in methods:
                name = m.label
                imgs[name] = shader(g, env, plan=forced(shader, g, m))

                def call(k, m=m):
                    gt, inside = gbuffer(material, k)
                    pt = forced(shader, gt, m)
                    return (lambda: shader(gt, env, plan=pt)), int(inside.sum())
                times[name] = per_frame(call, n, budget, repeats)
    return imgs, times, {"method": mp.label, "predicted_error": mp.predicted_error,
                         "plan_ms": plan_ms, "meets_tolerance": mp.meets_tolerance,
                         "candidates": [list(c) for c in mp.candidates]}


# ----------------------------------------------------------------------------- images
def heat_stops(k: int = 9) -> list[str]:
    """``k`` colours (hex) of the heatmap's colour map, low to high (for a CSS legend)."""
    import cv2

    ramp = np.linspace(0, 255, k).round().astype(np.uint8)[None, :]
    bgr = cv2.applyColorMap(ramp, cv2.COLORMAP_INFERNO)[0]
    return ["#%02x%02x%02x" % (int(c[2]), int(c[1]), int(c[0])) for c in bgr]


def write_heatmap(path: Path, err: torch.Tensor, inside: torch.Tensor) -> None:
    """Per-pixel relative error ``(n, n)`` as a log-scale colour PNG (background grey)."""
    import cv2

    lo, hi = HEAT
    t = (err.clamp(lo, hi).log10() - math.log10(lo)) / (math.log10(hi) - math.log10(lo))
    t = torch.where(torch.isfinite(err), t, torch.ones_like(t))
    u8 = (t * 255).round().to(torch.uint8).numpy()
    bgr = cv2.applyColorMap(u8, cv2.COLORMAP_INFERNO)
    bgr[~inside.numpy()] = (64, 64, 64)
    if not cv2.imwrite(str(path), bgr):
        raise OSError(f"could not write {path}")


def slug(text: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in text.lower()).strip("_")


# ----------------------------------------------------------------------------- main
def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help="one map at 32x64, a 20-pixel sphere, one repeat (< 60 s)")
    ap.add_argument("--maps", nargs="+", default=None,
                    help="'all' (default: grace, studio, venice; the first only with --quick), "
                         "'procedural' (the built-in sky) or file names in the maps folder")
    ap.add_argument("--size", type=int, default=None, help="sphere pixels across (default "
                    "48, --quick 20)")
    ap.add_argument("--map-rows", type=int, default=None,
                    help="rows of the lat-long maps (default 64, --quick 32)")
    ap.add_argument("--time-budget", type=float, default=None,
                    help="seconds one timed call should take; the timing sphere grows to it "
                    "(default 0.5, --quick 0.1)")
    ap.add_argument("--repeats", type=int, default=None, help="timing repeats (default 5, "
                    "--quick 1)")
    ap.add_argument("--jobs", type=int, default=2, help="processes for the references")
    ap.add_argument("--json", default=None, help="the JSON to write (PNGs go to gallery/ "
                    "beside it)")
    ap.add_argument("--no-cache", action="store_true", help="recompute every reference")
    ap.add_argument("--threads", type=int, default=None, help="torch threads")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    q = args.quick
    n = args.size or (20 if q else 48)
    rows = args.map_rows or (32 if q else 64)
    budget = args.time_budget or (0.1 if q else 0.5)
    repeats = args.repeats or (1 if q else 5)
    for name, value, lo in (("--size", n, 4), ("--map-rows", rows, 8), ("--time-budget", budget, 0),
                            ("--repeats", repeats, 1), ("--jobs", args.jobs, 1)):
        if value < lo:
            ap.error(f"{name} must be >= {lo}, got {value}")
    names = MAPS[:1] if q else MAPS
    if args.maps and args.maps != ["all"]:
        names = args.maps
    out_json = json_path(__file__, args.json) or ROOT / "benchmarks" / "out" / "gallery.json"
    img_dir = out_json.parent / "gallery"
    img_dir.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()

    maps = load_maps(names, rows)
    nrm, v, inside = sphere(n)
    refs, per_px = references(maps, nrm, v, args.jobs, None if args.no_cache else CACHE)
    t_ref = time.perf_counter() - t_start
    gallery_rows, summary, shaders = [], [], {}
    for mname, img in maps:
        env = torch_sh.Environment(img.float())
        for material in MATERIALS:
            ref = torch.from_numpy(refs[mname, material])
            ref_img = torch.zeros(3, n, n, dtype=torch.float64)
            ref_img[:, inside] = ref.T
            lum = ref.sum(-1)
            exposure = float(1.8 / lum.clamp_min(1e-12).median())  # median pixel → ~0.6
            stem = f"{slug(mname)}__{slug(material)}"
            torch_sh.io.write_png(img_dir / f"{stem}__reference.png", ref_img, exposure)
            imgs, times, pinfo = run_row(material, env, n, budget, repeats, shaders)
            cells = []
            for name, out in imgs.items():
                pred = out[0][:, inside].T.double()                     # (N, 3)
                err = mean_relative_error(pred, ref)
                px = (pred.sum(-1) - lum).abs() / lum.clamp_min(1e-30)
                emap = torch.full((n, n), math.nan, dtype=torch.float64)
                emap[inside] = px
                f = f"{stem}__{slug(name)}"
                torch_sh.io.write_png(img_dir / f"{f}.png", out[0], exposure)
                write_heatmap(img_dir / f"{f}__error.png", emap, inside)
                cells.append({"method": name, "image": f"gallery/{f}.png",
                              "heatmap": f"gallery/{f}__error.png", "mean_error": err,
                              "max_error": float(px.max()), "ms_per_frame": times[name][0],
                              "timed_pixels": times[name][1],
                              "negative_pixels": int((out[0][:, inside] < 0).any(0).sum()),
                              "planner": name == pinfo["method"]})
                summary.append([mname, material, name + (" *" if cells[-1]["planner"] else ""),
                                err, cells[-1]["max_error"], times[name][0]])
            gallery_rows.append({"map": mname, "material": material,
                                 "brdf": describe(material), "exposure": exposure,
                                 "reference": f"gallery/{stem}__reference.png",
                                 "planner": pinfo, "cells": cells})
            print(f"done: {mname} / {material} (planner: {pinfo['method']})", file=sys.stderr,
                  flush=True)
    total = time.perf_counter() - t_start

    ref_note = (f"reference: tests/oracle/envmap_numpy.shade_exact (NumPy float64, exact "
                f"integral of the map's bilinear interpolant, rel_tol {REL_TOL:g})")
    if math.isfinite(per_px):
        ref_note += (f", {per_px * 1e3:.1f} ms per pixel on one core, i.e. "
                     f"{per_px * FRAME / 3600:.0f} core-hours per 1080p frame")
    else:
        ref_note += ", all from the cache"
    time_note = (f"time per 1920×1080 frame: median of {repeats} forced DeferredShader calls "
                 f"({clock_name()}; matte: shade_diffuse; float32, no autograd, "
                 f"{torch.get_num_threads()} thread(s)) on a head-on sphere grown until one "
                 f"call takes ~{budget:g} s "
                 "(≤ 1080 pixels across; the pixels timed are in the JSON), × 2073600 / "
                 "covered pixels: every pixel of the frame taken as this material")
    headline = ["map", "material", "method (* planner)", "mean rel. error", "max rel. error",
                "ms / 1080p frame"]
    result = {
        "name": "gallery",
        "title": "Visual accuracy gallery: every method next to the exact reference",
        "run": run_info(q),
        "notes": [f"{n}×{n} head-on sphere seen from {VIEW} (z up); maps {rows}×{2 * rows} "
                  "lat-long, mean 1, the same array for the shader and the reference",
                  ref_note + ".", time_note + ".",
                  f"planner: DeferredShader(brdf, tolerance={TOLERANCE}); matte has no plan "
                  "(the diffuse term reads the Environment's irradiance map).",
                  f"total {total:.0f} s (references {t_ref:.0f} s)."],
        "tables": [table("Every cell of the gallery", headline, summary,
                         "mean relative error: mean over pixels of |Σc pred − Σc ref| / Σc "
                         "ref")],
        "plots": [{"title": f"{m}: error against time",
                   "x_label": "ms per 1080p frame", "y_label": "mean relative error",
                   "x_log": True, "y_log": True, "hline": TOLERANCE,
                   "series": [{"label": r["map"], "style": "o",
                               "x": [c["ms_per_frame"] for c in r["cells"]],
                               "y": [max(c["mean_error"], 1e-5) for c in r["cells"]],
                               "point_labels": [c["method"] for c in r["cells"]]}
                              for r in gallery_rows if r["material"] == m]}
                  for m in MATERIALS],
        "gallery": {"size": n, "map_rows": rows, "view": list(VIEW), "tolerance": TOLERANCE,
                    "heat": {"scale": "log10", "min": HEAT[0], "max": HEAT[1],
                             "stops": heat_stops(), "background": "#404040"},
                    "reference": ref_note, "time": time_note, "rows": gallery_rows},
    }
    write_json(out_json, result)
    print(f"# {result['title']}\n")
    for note in result["notes"]:
        print(f"- {note}")
    print()
    from _timing import markdown_table

    print(markdown_table(headline, summary))
    print(f"\njson: {out_json}")
    return result


if __name__ == "__main__":
    main()
