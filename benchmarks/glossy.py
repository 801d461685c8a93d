"""Glossy shading: what accuracy costs in time, and does time follow the glossy pixels?

1. Accuracy against time, per method. For each BRDF (GGX roughness 0.05…1, f0 = 1;
   Blinn–Phong and Phong exponents 2…2000) and real map (128×256 lat-long, the same map
   for the shader and the reference), the mean relative error of every method against the
   exact integral (``tests/oracle/envmap_numpy.shade_exact``: ``∫ L f cos`` of the map's
   bilinear interpolant, ~1e-4 accurate) on the pixels of a head-on sphere, and its time
   per 1920×1080 frame of glossy pixels:

   * SH at l ∈ {2, 4, 8, 12, 16}, plain and Hann-windowed lighting (BRDF texture
     ``BRDFTexture(brdf, 16, resolution=32)``, result clamped at 0 as the shader does);
   * split-sum, and split-sum refined by k filtered importance samples, k ∈ {1, 4, 16,
     64, 256};
   * Monte Carlo at equal time: plain BRDF importance sampling (random samples, the
     estimator ``mean f cos / pdf · L``) reading the raw map bilinearly, with the sample
     count whose measured time matches FIS-64's;
   * the planner's choice: ``DeferredShader(brdf, tolerance=0.02).plan(gbuffer, env)`` on a
     G-buffer of the same head-on sphere, marked ``*``, with its predicted and measured
     error and its planning time.

   Times are medians of interleaved repeats (every method once per round), float32, no
   autograd, on the covered pixels of ``sphere_scene(270, 480)`` (all taken as glossy),
   scaled to 1920×1080 by the pixel count. They depend on the BRDF, not on the map, so
   they are measured once per BRDF (SH: once per BRDF family and order — the texture's
   work does not depend on its roughness or exponent, nor on the window). Chain building
   and SH projection are timed per map, once.
2. A 480×270 sphere scene with x % of its covered pixels glossy, x ∈ {0, 10, 50, 100}:
   time must follow x, and the diffuse-only scene must cost within 10 % of
   ``shade_diffuse`` alone (same run).

    python benchmarks/glossy.py [--quick] [--plot out.png] [--results out.md]
                                [--maps all|latlong] [--jobs 2]
"""

from __future__ import annotations

import argparse
import concurrent.futures
import hashlib
import json
import math
import multiprocessing
import os
import pickle
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch
from _timing import (
    ENVMAPS,
    json_path,
    markdown_table,
    real_map,
    run_info,
    table,
    write_json,
)

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import torch_sh  # noqa: E402
from tests.oracle import envmap_numpy as oracle_env  # noqa: E402
from tests.oracle import sh_numpy as oracle  # noqa: E402
from torch_sh.brdf import GGX, BlinnPhong, BRDFTexture, Phong  # noqa: E402
from torch_sh.scenes import procedural_sky, sphere_scene  # noqa: E402
from torch_sh.shading.plan import mean_relative_error  # noqa: E402
from torch_sh.shading.prefiltered import (  # noqa: E402
    _lobe_samples,
    _reflect_inputs,
    equivalent_alpha,
    light_rows,
    lights_resolve,
    shade_prefiltered,
)
from torch_sh.shading.sh_specular import shade_specular  # noqa: E402

CACHE = Path(__file__).resolve().parent / "out" / "glossy_reference_cache"
ROOT = Path(__file__).resolve().parents[1]

LATLONG_MAPS = ["grace_latlong.exr", "venice_sunset_1k.hdr", "studio_small_03_1k.hdr"]
PROBE_MAPS = ["grace_probe.hdr", "rnl_probe.hdr", "campus_probe.hdr"]
CELLS = ([("GGX", r) for r in (0.05, 0.1, 0.2, 0.3, 0.5, 1.0)]
         + [("Blinn-Phong", s) for s in (2.0, 20.0, 200.0, 2000.0)]
         + [("Phong", s) for s in (2.0, 20.0, 200.0, 2000.0)])
QUICK_CELLS = [("GGX", 0.1), ("Blinn-Phong", 200.0), ("Phong", 20.0)]
SH_ORDERS = (2, 4, 8, 12, 16)
FIS = (1, 4, 16, 64, 256)
TOLERANCE = 0.02
MAP_ROWS = 128
VIEW = (1.0, 0.0, 0.0)  # head-on sphere seen from +x (z up)
FRAME = 1920 * 1080


# ----------------------------------------------------------------------------- inputs
def load_maps(which: str, quick: bool):
    """(name, (3, 128, 256) float64 lat-long, mean 1) of the real maps; the probes are
    resampled bilinearly to a 512-row lat-long grid, then area-averaged like the others,
    so the shader and the reference read one and the same 128×256 map."""
    files = LATLONG_MAPS + ([] if which == "latlong" else PROBE_MAPS)
    out = []
    for f in files[: 1 if quick else None]:
        p = ENVMAPS / f
        if not p.is_file():
            continue
        out.append((p.stem, real_map(p, MAP_ROWS)))
    if not out:
        print(f"real maps not found in {ENVMAPS}: using the procedural sky", file=sys.stderr)
        sky = procedural_sky(MAP_ROWS, 2 * MAP_ROWS, torch.float64)
        out.append(("procedural_sky", sky / sky.mean()))
    return out


def make_brdf(kind: str, p: float):
    return {"GGX": lambda: GGX(p, 1.0), "Blinn-Phong": lambda: BlinnPhong(p),
            "Phong": lambda: Phong(p)}[kind]()


def oracle_brdf(kind: str, p: float):
    return {"GGX": lambda: oracle.ggx(p, 1.0), "Blinn-Phong": lambda: oracle.blinn_phong(p),
            "Phong": lambda: oracle.phong(p)}[kind]()


def cell_name(kind: str, p: float) -> str:
    return f"GGX r={p:g}" if kind == "GGX" else f"{kind} s={p:g}"


def headon_gbuffer(n: int):
    """Normals / views (N, 3) of the head-on sphere, and a G-buffer of it for the planner."""
    nrm, v = oracle_env.sphere_scene_headon(n, VIEW)
    c = (np.arange(n) + 0.5) * (2.0 / n)
    u, w = np.broadcast_arrays((c - 1.0)[None, :], (1.0 - c)[:, None])
    inside = torch.from_numpy(u * u + w * w < 1.0)
    normal = torch.zeros(3, n, n)
    normal[:, inside] = torch.from_numpy(nrm.T).float()
    view = torch.zeros(3, n, n)
    view[:, inside] = torch.from_numpy(v.T).float()
    gb = torch_sh.GBuffer(normal=normal[None], view=view[None], mask=inside[None, None],
                          specular=inside[None, None].float().expand(1, 3, n, n).contiguous())
    return nrm, v, gb


# ----------------------------------------------------------------------------- reference
def _reference_job(env: np.ndarray, nrm: np.ndarray, v: np.ndarray, kind: str, p: float):
    brdf = oracle_brdf(kind, p)
    if hasattr(oracle_env, "shade_exact"):
        return oracle_env.shade_exact(env, nrm, v, brdf)
    H, W = env.shape[-2:]  # fallback while shade_exact is absent: texel-centre sums
    d = torch_sh.projection.latlong_directions(H, W).reshape(-1, 3).numpy()
    sa = torch_sh.projection.latlong_solid_angles(H, W).reshape(-1).numpy()
    return oracle.shade_bruteforce(d, env.reshape(env.shape[0], -1).T, sa, nrm, v, brdf)


def references(jobs: list, workers: int) -> tuple[dict, str]:
    """Exact shading per (map, cell), cached on disk (keyed by the map, BRDF and pixels);
    missing ones are computed in ``workers`` processes before any timing. The oracle is
    still being worked on, so each run re-checks cached entries: two of them on 16 pixels
    against the oracle as it is now (all are recomputed if they disagree by > 1e-3).
    Returns the references and a line saying what was checked."""
    CACHE.mkdir(parents=True, exist_ok=True)
    out, todo, cached = {}, [], []
    for key, env, nrm, v, kind, p in jobs:
        h = hashlib.sha1(env.tobytes() + nrm.tobytes() + v.tobytes()
                         + f"{kind}{p!r}".encode()).hexdigest()[:20]
        path = CACHE / f"{h}.npy"
        if path.is_file():
            out[key] = np.load(path)
            cached.append((key, path, (env, nrm, v, kind, p)))
        else:
            todo.append((key, path, (env, nrm, v, kind, p)))
    note = f"references: {len(todo)} computed"
    if cached:
        dev = 0.0
        for key, _path, (env, nrm, v, kind, p) in (cached[0], cached[-1]):
            sel = np.linspace(0, nrm.shape[0] - 1, 16).round().astype(int)
            now = _reference_job(env, nrm[sel], v[sel], kind, p)
            dev = max(dev, float(np.max(np.abs(now - out[key][sel])
                                        / np.abs(out[key][sel]).clip(1e-12))))
        note += (f", {len(cached)} from the cache (spot check against the oracle now: "
                 f"max relative deviation {dev:.2g} on 2 × 16 pixels)")
        if dev > 1e-3:
            note += " — too large: all recomputed"
            todo += cached
    if not todo:
        return out, note
    t0 = time.perf_counter()
    print(f"computing {len(todo)} references ({workers} processes) ...", file=sys.stderr)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = "1"  # inherited by the workers only (numpy is loaded here)
    if workers > 1:
        ctx = multiprocessing.get_context("spawn")
        with concurrent.futures.ProcessPoolExecutor(workers, mp_context=ctx) as ex:
            futs = {ex.submit(_reference_job, *args): (key, path) for key, path, args in todo}
            for f in concurrent.futures.as_completed(futs):
                key, path = futs[f]
                out[key] = f.result()
                np.save(path, out[key])
    else:
        for key, path, args in todo:
            out[key] = _reference_job(*args)
            np.save(path, out[key])
    return out, note + f" in {time.perf_counter() - t0:.0f} s"


# ----------------------------------------------------------------------------- methods
def shade_sh(texture, env, normal, view, specular, L: int, window):
    coeffs = env.sh(L, window).to(normal.dtype)
    return shade_specular(texture, texture.brdf, normal, view, specular, coeffs,
                          l_max=L).clamp_min(0)


def shade_mc(env, brdf, normal, view, specular, k: int, generator=None,
             points_per_chunk: int = 1 << 19):
    """Plain Monte Carlo: k random samples of the lobe per pixel (the FIS sampler, GGX
    visible normals / ``cosˢ`` lobes), ``(1/k) Σ f cos θ / pdf · L(raw map, bilinear)``.
    Unbiased; no prefiltering, no ratio normalisation. → ``(B_e, N, C)``."""
    N = normal.shape[0]
    F, n, t, sin_o, cos_o = _reflect_inputs(normal, view)
    alpha = torch.full_like(cos_o, float(equivalent_alpha(brdf)))  # GGX α; unused otherwise
    W = brdf.part_weights(specular)                                  # (N, C, P)
    out = []
    step = max(1, points_per_chunk // k)
    for i0 in range(0, N, step):
        sl = slice(i0, i0 + step)
        m = cos_o[sl].shape[0]
        # per-pixel random points: u[:, 0], u[:, 1] are (m, k), broadcast against (m, 1)
        u = torch.rand(m, 2, k, generator=generator, dtype=cos_o.dtype)
        l, pdf, _ = _lobe_samples(brdf, sin_o[sl], cos_o[sl], alpha[sl], u)   # (m,k,3), (m,k)
        wo = torch.stack([sin_o[sl], torch.zeros_like(cos_o[sl]), cos_o[sl]], -1)[:, None]
        f = brdf(l, wo.expand_as(l))                                  # (m, k, P), 0 below
        w = f * (l[..., 2].clamp_min(0) / pdf.clamp_min(1e-30))[..., None]
        Fi = F[sl]
        lw = (l[..., 0:1] * Fi[:, None, 0] + l[..., 1:2] * Fi[:, None, 1]
              + l[..., 2:3] * Fi[:, None, 2])
        L = env.radiance(lw.reshape(-1, 3))
        L = L.reshape(L.shape[0], m, k, L.shape[-1])
        est = torch.einsum("bmkc,mkp->bmcp", L, w) / k
        out.append((W[sl] * est).sum(-1))
    return torch.cat(out, 1)


def emit_table(emit, title: str, header: list, rows: list, note: str = "", end: str = "\n"):
    """Print a table (Markdown, through ``emit``) and keep it for the JSON in
    ``emit.tables`` (where ``emit`` has that list)."""
    emit(markdown_table(header, rows) + end)
    if hasattr(emit, "tables"):
        emit.tables.append(table(title, header, rows, note))


def ms(x: float) -> str:
    """Milliseconds for a table: whole numbers from 100 on, else 3 significant digits."""
    return f"{x:.0f}" if x >= 100 else f"{x:.3g}"


#: The clock of every timing: wall time, or with ``--cpu-clock`` the process's CPU time
#: divided by its threads (what an idle machine's wall time would be; steadier on a shared
#: one, whose wall times grow with its load).
_clock = time.perf_counter


def _cpu_clock() -> float:
    return time.process_time() / torch.get_num_threads()


def measure(fn, repeats: int = 5, warmup: int = 1) -> tuple[float, float]:
    """Run ``fn`` ``warmup + repeats`` times; (median, IQR) in ms on :data:`_clock`."""
    t = measure_side_by_side({0: fn}, repeats, warmup)
    return t[0]


def measure_side_by_side(fns: dict, repeats: int, warmup: int = 1) -> dict:
    """Round-robin timing: every function once per round (drift and other load hit all of
    them alike); {name: (median ms, IQR ms)}."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    ts = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t0 = _clock()
            fn()
            ts[k].append((_clock() - t0) * 1e3)
    out = {}
    for k, v in ts.items():
        q = statistics.quantiles(v, n=4) if len(v) >= 2 else [v[0]] * 3
        out[k] = (statistics.median(v), q[2] - q[0])
    return out


# ----------------------------------------------------------------------------- part 1
def _frame_pixels(step: int = 1):
    """Normals / views (N, 3) float32 of the covered pixels of ``sphere_scene(270, 480)``,
    every ``step``-th."""
    frame = sphere_scene(270, 480)
    fm = frame["mask"][0, 0]
    fn = frame["normal"][0].permute(1, 2, 0)[fm][::step].contiguous()
    fv = frame["view"][0].permute(1, 2, 0)[fm][::step].contiguous()
    return fn, fv, int(fm.sum())


def family_times(kind: str, brdf, tex, env, fn, fv, fis, repeats: int) -> dict:
    """Times (ms on the given pixels) of SH at every order, split-sum, FIS and equal-time MC,
    side by side; the MC count is calibrated against FIS-64 first (t = a + b k)."""
    fs = torch.ones_like(fn)
    cal = measure_side_by_side({
        "fis": lambda: shade_prefiltered(env, brdf, fn, fv, fs, samples=64),
        16: lambda: shade_mc(env, brdf, fn, fv, fs, 16),
        64: lambda: shade_mc(env, brdf, fn, fv, fs, 64)}, 3)
    b = max((cal[64][0] - cal[16][0]) / 48, 1e-6)
    a = cal[16][0] - 16 * b
    k_mc = max(1, int(round((cal["fis"][0] - a) / b)))
    fns = {("sh", L): (lambda L=L: shade_sh(tex, env, fn, fv, fs, L, None))
           for L in SH_ORDERS + (6,)}
    fns.update({("fis", k): (lambda k=k: shade_prefiltered(env, brdf, fn, fv, fs, samples=k))
                for k in (0,) + fis + ((64,) if 64 not in fis else ())})
    fns["mc"] = lambda: shade_mc(env, brdf, fn, fv, fs, k_mc)
    t = measure_side_by_side(fns, repeats)
    out = {key: v[0] for key, v in t.items()}
    out["k_mc"], out["mc/fis64"] = k_mc, t["mc"][0] / t["fis", 64][0]
    return out


def accuracy_vs_time(quick: bool, which_maps: str, workers: int, emit):
    repeats = 3 if quick else 9
    step = 4 if quick else 1          # timing pixels: every step-th covered pixel
    lights_step = 4                   # FIS + lights: every 4th (its light sum is slow)
    n_ref = 24 if quick else 32
    fis = FIS[:-1] if quick else FIS
    cells = QUICK_CELLS if quick else CELLS
    maps = load_maps(which_maps, quick)
    fn, fv, n_cov = _frame_pixels(step)
    fs = torch.ones_like(fn)
    ln, lv, _ = _frame_pixels(step * lights_step)
    ls = torch.ones_like(ln)
    scale = FRAME / fn.shape[0]
    lscale = FRAME / ln.shape[0]
    nrm, v, gb = headon_gbuffer(n_ref)
    hn, hv = torch.from_numpy(nrm).float(), torch.from_numpy(v).float()
    hs = torch.ones_like(hn)
    m0 = maps[0][0]

    emit("## 1. Accuracy against time, per method\n")
    emit(f"**Error**: mean relative error (`mean_relative_error`: mean over pixels of "
         f"|Σc pred − Σc ref| / Σc ref) on the {nrm.shape[0]} pixels of a head-on sphere "
         f"({n_ref}×{n_ref} image, view {VIEW}, z up; rim pixels are grazing), against "
         "`tests/oracle/envmap_numpy.shade_exact` (exact ∫ L f cos of the map's bilinear "
         f"interpolant). Maps: {MAP_ROWS}×{2 * MAP_ROWS} lat-long, mean 1, the same array for "
         "the shader and the reference (probes resampled to a 512-row lat-long grid, then "
         "area-averaged). GGX has f0 = 1.\n")
    clock = "CPU time / threads" if _clock is _cpu_clock else "wall time"
    emit(f"**Time**: ms per 1920×1080 frame of glossy pixels = median of {repeats} "
         f"interleaved repeats ({clock}) (every method once per round) on "
         + (f"every {step}th of " if step > 1 else "")
         + f"the {n_cov} covered pixels of `sphere_scene(270, 480)` ({fn.shape[0]} pixels), "
         f"× {scale:.2f} (= {FRAME} / {fn.shape[0]}); float32, no autograd, "
         f"{torch.get_num_threads()} thread(s). SH, split-sum, FIS and MC times are "
         f"measured once per BRDF family, on its middle cell and {m0}: their per-pixel work "
         "does not depend on the roughness / exponent (checked: FIS-16 timed on every cell, "
         "below) nor on the window or the map. FIS + lights (the map's brightest texels as "
         f"point lights, FIS of the rest) is timed per cell on {m0} on every "
         f"{step * lights_step}th pixel (× {lscale:.1f}); its light sum grows with the "
         "map's light count M, listed per cell: on the other maps its times (†) are "
         f"{m0}'s, except the planner's pick, timed on its own map. `*` = the planner's "
         f"choice: `DeferredShader(brdf=BRDFTexture(brdf, 16, resolution=32), "
         f"tolerance={TOLERANCE}).plan(gbuffer, env).specular.methods[None]` on a G-buffer of "
         "the same sphere (the texture is the one the shader builds by default).\n")

    # references first (processes), then every timing on a quiet machine
    jobs = [((mname, kind, p), img.numpy(), nrm, v, kind, p)
            for mname, img in maps for kind, p in cells]
    refs, note = references(jobs, workers)
    emit(note + ".\n")

    # per-map setup: chains and projections, each on a fresh Environment
    envs, rows = {}, []
    for mname, img in maps:
        img32 = img.float()
        tm = measure_side_by_side({
            "ggx": lambda: torch_sh.Environment(img32).chain("ggx"),
            "phong": lambda: torch_sh.Environment(img32).chain("phong"),
            "residual": lambda: torch_sh.Environment(img32).chain("phong", residual=True),
            "sh16": lambda: torch_sh.Environment(img32).sh(16),
            "sh16h": lambda: torch_sh.Environment(img32).sh(16, "hann")}, repeats)
        rows.append([mname] + [ms(tm[k][0]) for k in ("ggx", "phong", "residual", "sh16",
                                                       "sh16h")])
        env = torch_sh.Environment(img32)
        env.chain("ggx"), env.chain("phong"), env.chain("phong", residual=True)
        envs[mname] = env
    emit(f"### Per-map setup (ms, once per map; median of {repeats}, fresh Environment)\n")
    emit_table(emit, f"Per-map setup (ms, once per map; median of {repeats}, fresh "
               "Environment)", ["map", "GGX chain", "compact chain (Phong, FIS)",
                                "compact chain of the map less its lights", "SH l=16",
                                "SH l=16 Hann"], rows)

    env0 = envs[m0]
    textures, fam, cell_t, light_t = {}, {}, {}, {}
    kinds = list(dict.fromkeys(k for k, _ in cells))
    with torch.no_grad():
        # ---- textures, then times (map-independent ones once per family)
        tex_ms = {}
        for kind, p in cells:
            t0 = time.perf_counter()
            textures[kind, p] = BRDFTexture(make_brdf(kind, p), 16, resolution=32)
            tex_ms[kind, p] = (time.perf_counter() - t0) * 1e3
        for kind in kinds:
            ps = [p for k, p in cells if k == kind]
            p = ps[(len(ps) - 1) // 2 + (len(ps) > 2)] if len(ps) > 1 else ps[0]
            fam[kind] = family_times(kind, make_brdf(kind, p), textures[kind, p], env0, fn, fv,
                                     fis, repeats)
            fam[kind]["cell"] = p
            print(f"timed family {kind}", file=sys.stderr)
        check = {}
        for kind, p in cells:
            b = make_brdf(kind, p)
            check[kind, p] = lambda b=b: shade_prefiltered(env0, b, fn, fv, fs, samples=16)
        cell_t = {key: v[0] for key, v in measure_side_by_side(check, repeats).items()}
        for kind, p in cells:
            b = make_brdf(kind, p)
            if not lights_resolve(torch.tensor([float(equivalent_alpha(b))]),
                                  env0.latlong().shape[-2]):
                continue
            lt = measure_side_by_side(
                {k: (lambda k=k: shade_prefiltered(env0, b, ln, lv, ls, samples=k, lights=True))
                 for k in fis}, repeats)
            light_t[kind, p] = {k: v[0] for k, v in lt.items()}
            print(f"timed lights {cell_name(kind, p)}", file=sys.stderr)

        emit(f"### Times per BRDF family (ms per 1080p frame; measured on {m0})\n")
        rows = []
        for kind in kinds:
            f = fam[kind]
            rows.append([kind, f"{f['cell']:g}"]
                        + [ms(f["sh", L] * scale) for L in SH_ORDERS]
                        + [ms(f["fis", k] * scale) for k in (0,) + fis]
                        + [f"{ms(f['mc'] * scale)} (k={f['k_mc']}, "
                           f"{f['mc/fis64']:.2f}× FIS-64)"])
        emit_table(emit, f"Times per BRDF family (ms per 1080p frame; measured on {m0})",
                   ["family", "timed on", *[f"SH l={L}" for L in SH_ORDERS], "split-sum",
                    *[f"FIS {k}" for k in fis], "MC at FIS-64 time"], rows)
        rows = [[cell_name(k, p), ms(cell_t[k, p] * scale)] for k, p in cells]
        emit("FIS-16 per cell (same run; the family times above assume these agree):\n")
        emit_table(emit, "FIS-16 per cell", ["BRDF", "FIS-16 ms / 1080p frame"], rows)

        # ---- errors per map and cell; the planner
        results, summary = {}, []
        for kind, p in cells:
            brdf, tex, f = make_brdf(kind, p), textures[kind, p], fam[kind]
            alpha_t = torch.tensor([float(equivalent_alpha(brdf))])
            for mname, _img in maps:
                env = envs[mname]
                sep = lights_resolve(alpha_t, env.latlong().shape[-2])
                ref = torch.from_numpy(refs[mname, kind, p])
                meth = []  # (name, family, error, ms / frame, note)
                for w in (None, "hann"):
                    for L in SH_ORDERS:
                        e = mean_relative_error(shade_sh(tex, env, hn, hv, hs, L, w), ref)
                        meth.append((f"SH l={L}" + (" Hann" if w else ""),
                                     "sh_hann" if w else "sh", e, f["sh", L] * scale, ""))
                for k in (0,) + fis:
                    e = mean_relative_error(shade_prefiltered(env, brdf, hn, hv, hs,
                                                              samples=k), ref)
                    meth.append(("split-sum" if k == 0 else f"FIS k={k}", "fis", e,
                                 f["fis", k] * scale, ""))
                n_lights = 0
                if sep:
                    n_lights = env.lights(light_rows(brdf, alpha_t))[0].shape[1]
                    for k in fis:
                        e = mean_relative_error(shade_prefiltered(
                            env, brdf, hn, hv, hs, samples=k, lights=True), ref)
                        meth.append((f"FIS k={k} + lights", "fis_lights", e,
                                     light_t[kind, p][k] * lscale, "" if mname == m0 else "†"))
                g = torch.Generator().manual_seed(0)
                e = mean_relative_error(shade_mc(env, brdf, hn, hv, hs, f["k_mc"], g), ref)
                meth.append((f"MC k={f['k_mc']} (FIS-64 time)", "mc", e, f["mc"] * scale, ""))
                # the planner, on the same sphere
                shader = torch_sh.DeferredShader(brdf=tex, tolerance=TOLERANCE)
                t0 = time.perf_counter()
                mp = shader.plan(gb, env).specular.methods[None]
                t_first = (time.perf_counter() - t0) * 1e3
                t_plan = measure(lambda: shader.plan(gb, env), repeats, 0)[0]
                pname = mp.label
                hit = [i for i, m in enumerate(meth) if m[0] == pname]
                li = bool(getattr(mp, "lights", False))
                if hit and meth[hit[0]][4] == "†":  # a lights row: time it on this map
                    t_p = measure(lambda: shade_prefiltered(env, brdf, ln, lv, ls,
                                                            samples=mp.samples, lights=True),
                                  repeats)[0] * lscale
                    meth[hit[0]] = meth[hit[0]][:3] + (t_p, "")
                if not hit:  # an order or count outside the table: evaluate it too
                    if mp.method == "sh":
                        out = shade_sh(tex, env, hn, hv, hs, mp.l_max, mp.window)
                        t_p = (f["sh", mp.l_max] * scale if ("sh", mp.l_max) in f else
                               measure(lambda: shade_sh(tex, env0, fn, fv, fs, mp.l_max,
                                                        None), repeats)[0] * scale)
                        fm = "sh_hann" if mp.window else "sh"
                    else:
                        out = shade_prefiltered(env, brdf, hn, hv, hs, samples=mp.samples,
                                                lights=li)
                        px = (ln, lv, ls, lscale) if li else (fn, fv, fs, scale)
                        t_p = measure(lambda: shade_prefiltered(
                            env, brdf, *px[:3], samples=mp.samples, lights=li),
                            repeats)[0] * px[3]
                        fm = "fis_lights" if li else "fis"
                    meth.append((pname, fm, mean_relative_error(out, ref), t_p, ""))
                    hit = [len(meth) - 1]
                planned = meth[hit[0]]
                results[mname, kind, p] = {"methods": meth, "planner": planned}
                ok = [m for m in meth if m[2] <= TOLERANCE]
                fastest = min(ok, key=lambda m: m[3]) if ok else None
                best = min(meth, key=lambda m: m[2])
                rows = []
                for m in meth:
                    notes = []
                    if m is planned:
                        notes.append("planner")
                    if m is fastest:
                        notes.append(f"fastest ≤ {TOLERANCE:.0%}")
                    if m is best:
                        notes.append("most accurate")
                    rows.append([m[0] + (" *" if m is planned else ""), m[2],
                                 f"{ms(m[3])}{m[4]}", ", ".join(notes)])
                emit(f"### {cell_name(kind, p)} — {mname}\n")
                line = (f"planner: {pname}, predicted error {mp.predicted_error:.3g} "
                        f"(measured {planned[2]:.3g}), cost {mp.cost:.0f} madds/pixel; "
                        f"planning {t_plan:.0f} ms (first call {t_first:.0f} ms). "
                        + (f"Lights: M = {n_lights}. " if sep else "")
                        + f"BRDF texture build {tex_ms[kind, p]:.0f} ms (once per BRDF).")
                emit_table(emit, f"{cell_name(kind, p)} — {mname}",
                           ["method", "mean rel. error", "ms / 1080p frame", ""], rows, line,
                           end="")
                emit(f"\n{line}\n")
                summary.append([mname, cell_name(kind, p),
                                f"{best[0]} ({best[2]:.3g}, {ms(best[3])} ms)",
                                "—" if fastest is None else
                                f"{fastest[0]} ({fastest[2]:.3g}, {ms(fastest[3])} ms)",
                                f"{pname} (pred. {mp.predicted_error:.3g}, meas. "
                                f"{planned[2]:.3g}, {ms(planned[3])} ms)", ms(t_plan)])
                print(f"done: {cell_name(kind, p)} — {mname}", file=sys.stderr)
    emit("### Summary\n")
    emit(f"Per cell: the most accurate method, the fastest whose measured error is ≤ "
         f"{TOLERANCE:.0%}, and the planner's choice (error predicted by the planner on its "
         "64 probe pixels against its own FIS-4096 reference, error measured here against the "
         "exact integral, ms per 1080p frame), with its planning time (warm caches).\n")
    emit_table(emit, "Summary", ["map", "BRDF", "most accurate (error, ms)",
                                 f"fastest ≤ {TOLERANCE:.0%} (error, ms)", "planner's choice",
                                 "planning ms"], summary)
    return results, [m for m, _ in maps], cells


# ----------------------------------------------------------------------------- part 2
def split_table(quick: bool, emit=print):
    s = sphere_scene(270, 480)
    L = torch_sh.project_latlong(procedural_sky(64, 128, torch.float64), 4).float()[None]
    tex = BRDFTexture(Phong(30.0), 4, resolution=32)
    covered = s["mask"][0, 0].reshape(-1).nonzero().squeeze(1)
    g = torch.Generator().manual_seed(0)
    order = covered[torch.randperm(covered.numel(), generator=g)]
    rows = []
    with torch.no_grad():
        t_diffuse, _ = measure(lambda: torch_sh.shade_diffuse(s["normal"], s["albedo"], L[..., :9],
                                                              s["mask"]), 7)
        for x in (0, 10, 50, 100):
            spec = torch.zeros(1, 3, 270 * 480)
            spec[..., order[: covered.numel() * x // 100]] = 0.5
            gb = torch_sh.GBuffer(normal=s["normal"], albedo=s["albedo"], mask=s["mask"],
                                  specular=spec.reshape(1, 3, 270, 480), view=s["view"])
            shader = torch_sh.DeferredShader(brdf=tex, l_max=4, diffuse_l_max=2)
            plan = shader.plan(gb)
            t, iqr = measure(lambda: shader(gb, L, plan=plan), 3 if x else 7)
            n_spec = 0 if plan.specular is None else plan.specular.pixels
            rows.append([x, n_spec, t, iqr, t / t_diffuse])
    emit("## 2. Time follows the glossy pixel fraction\n")
    emit(f"\nshade_diffuse alone: {t_diffuse:.2f} ms (480x270, {covered.numel()} covered)")
    emit_table(emit, "Time follows the glossy pixel fraction (480×270 sphere scene)",
               ["glossy %", "glossy pixels", "ms", "IQR", "/ shade_diffuse"], rows,
               f"shade_diffuse alone: {t_diffuse:.2f} ms", end="")


# ----------------------------------------------------------------------------- plot
FAMILIES = {"sh": ("SH, l = 2…16", "C0", "o-"),
            "sh_hann": ("SH Hann, l = 2…16", "C9", "s--"),
            "fis": ("split-sum → FIS k = 1…256", "C3", "D-"),
            "fis_lights": ("FIS k = 1…256 + lights", "C1", "v-."),
            "mc": ("MC at FIS-64 time", "C2", "X")}


Y_TOP = 5.0  # the plot's error axis ends at 500 %


def frontier(per_map: list) -> tuple[np.ndarray, np.ndarray]:
    """The error-against-time frontier of one cell: over the methods every map has, those
    no other method beats in both time and geometric-mean error; ``(ms, error)`` sorted by
    time."""
    common = set.intersection(*({m[0] for m in pm["methods"]} for pm in per_map))
    pts = []
    for name in common:
        rows = [next(m for m in pm["methods"] if m[0] == name) for pm in per_map]
        if all(math.isfinite(r[3]) for r in rows):
            pts.append((rows[0][3], math.exp(sum(math.log(max(r[2], 1e-5)) for r in rows)
                                             / len(rows))))
    pts.sort()
    front, best = [], math.inf
    for t, e in pts:
        if e < best:
            front.append((t, e))
            best = e
    return np.array([t for t, _ in front]), np.array([e for _, e in front])


def plot(results: dict, map_names: list, cells: list, path: str,
         baseline: dict | None = None):
    """The error-against-time panels; ``baseline`` (results of an earlier run, e.g. the
    committed JSON before a change) adds its frontier beside this run's."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    kinds = list(dict.fromkeys(k for k, _ in cells))
    if len(kinds) == len(cells):  # one cell per family (--quick): one row, a legend panel
        pos = {cell: (0, i) for i, cell in enumerate(cells)}
        nrow, ncol = 1, len(cells) + 1
    else:  # a row per family
        pos = {(k, p): (kinds.index(k), [q for kk, q in cells if kk == k].index(p))
               for k, p in cells}
        nrow, ncol = len(kinds), max(c for _, c in pos.values()) + 1
    fig, axes = plt.subplots(nrow, ncol, figsize=(3.0 * ncol, 2.7 * nrow + 0.4),
                             squeeze=False)
    for kind, p in cells:
        r, c = pos[kind, p]
        ax = axes[r][c]
        per_map = [results[m, kind, p] for m in map_names]
        first = per_map[0]["methods"]
        for f, (label, color, style) in FAMILIES.items():
            # rows every map has (a planner's pick outside the grid is a star only)
            common = set.intersection(*({m[0] for m in pm["methods"]} for pm in per_map))
            sel = [m[0] for m in first if m[1] == f and m[0] in common]
            if not sel:
                continue
            t = np.array([m[3] for m in first if m[1] == f and m[0] in common])
            e = np.array([[max(next(m[2] for m in pm["methods"] if m[0] == nm), 1e-5)
                           for nm in sel] for pm in per_map])            # (maps, methods)
            gm = np.exp(np.log(e).mean(0))
            if f == "mc":
                err = [np.clip(gm - e.min(0), 0, None), np.clip(e.max(0) - gm, 0, None)]
                ax.errorbar(t, gm, yerr=err, fmt=style, color=color, ms=7, capsize=2,
                            label=label, zorder=4)
                continue
            order = np.argsort(t) if f != "fis" else np.arange(len(t))
            ax.plot(t[order], gm[order], style, color=color, ms=3.5, lw=1.2, label=label)
            if len(map_names) > 1:
                ax.fill_between(t[order], e.min(0)[order], e.max(0)[order], color=color,
                                alpha=0.1, lw=0)
            if f != "sh_hann":
                for nm, x, y in zip(sel, t, gm):
                    tag = nm.split("=")[-1].split(" ")[0] if "=" in nm else "ss"
                    ax.annotate(tag, (x, y), fontsize=5.5, color=color, xytext=(2, 2),
                                textcoords="offset points")
        if baseline is not None and all((m, kind, p) in baseline for m in map_names):
            for res, color, ls, label in ((baseline, "0.55", "--", "frontier before"),
                                          (results, "k", "-", "frontier now")):
                ft, fe = frontier([res[m, kind, p] for m in map_names])
                ax.step(ft, fe, where="post", color=color, ls=ls, lw=1.6, alpha=0.8,
                        label=label, zorder=3)
        for j, pm in enumerate(per_map):
            pl = pm["planner"]
            ax.plot(pl[3], max(pl[2], 1e-5), "*", ms=11, mfc="gold", mec="k", mew=0.6,
                    zorder=5, label="planner's choice (one per map)" if j == 0 else None)
        ax.axhline(TOLERANCE, color="0.4", lw=0.8, ls=":")
        ax.set_xscale("log")
        ax.set_yscale("log")
        lo = min(max(m[2], 1e-5) for pm in per_map for m in pm["methods"])
        ax.set_ylim(max(lo * 0.5, 1e-5), Y_TOP)  # errors above Y_TOP: off the top
        ax.set_title(cell_name(kind, p), fontsize=9)
        ax.tick_params(labelsize=7)
        ax.grid(True, which="major", lw=0.3, alpha=0.5)
        ax.set_xlabel("ms per 1080p frame", fontsize=7)
        if c == 0:
            ax.set_ylabel("mean relative error", fontsize=8)
    used = set(pos.values())
    seen = {}
    for row in axes:
        for ax in row:
            for h, lab in zip(*ax.get_legend_handles_labels()):
                seen.setdefault(lab, h)
    order = ([FAMILIES[f][0] for f in FAMILIES] + ["planner's choice (one per map)"]
             + ["frontier before", "frontier now"])
    labels = [lab for lab in order if lab in seen]
    handles = [seen[lab] for lab in labels]
    free = [(r, c) for r in range(nrow) for c in range(ncol) if (r, c) not in used]
    for r, c in free:
        axes[r][c].axis("off")
    maps_txt = "".join(("\n  " if i % 2 == 0 else ", ") + m for i, m in enumerate(map_names))
    note = ("error: against the exact integral, head-on sphere\n"
            "time: covered pixels of a 480×270 frame,\n  scaled to 1920×1080 (CPU)\n"
            + ("line: geometric mean over the maps,\n  band: min–max over the maps\n"
               if len(map_names) > 1 else "")
            + f"dotted: tolerance {TOLERANCE:.0%}; labels: l or k (ss = split-sum)\n"
            + f"errors above {Y_TOP:.0%} run off the top\n"
            + "maps:" + maps_txt)
    if free:
        ax = axes[free[0][0]][free[0][1]]
        ax.legend(handles, labels, loc="upper left", fontsize=8, frameon=False)
        ax = axes[free[-1][0]][free[-1][1]]
        ax.text(0.0, 0.0 if len(free) == 1 else 0.95, note, transform=ax.transAxes,
                fontsize=7, va="bottom" if len(free) == 1 else "top")
    else:
        fig.legend(handles, labels, loc="lower center", ncol=5, fontsize=8, frameon=False)
        fig.text(0.5, 0.005, note.replace("\n", "; "), ha="center", fontsize=6.5)
    fig.suptitle("glossy specular: error against time per method", fontsize=11)
    fig.tight_layout(rect=(0, 0.06 if not free else 0, 1, 1))
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _git_state() -> str:
    import subprocess

    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, text=True,
                              capture_output=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "torch_sh"], cwd=ROOT,
                               text=True, capture_output=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "git state unknown"
    return f"torch_sh at {head}" + (" with uncommitted changes" if dirty else "")


def results_to_json(results: dict, map_names: list, cells: list) -> dict:
    """The plot's input as JSON-ready data (``--replot`` reads it back)."""
    return {"maps": list(map_names), "cells": [list(c) for c in cells],
            "method_fields": ["name", "family", "mean rel. error", "ms / 1080p frame", "note"],
            "results": [{"map": m, "kind": k, "p": p, "cell": cell_name(k, p),
                         "methods": [list(x) for x in r["methods"]],
                         "planner": list(r["planner"])} for (m, k, p), r in results.items()]}


def results_from_json(data: dict):
    """``(results, map_names, cells)`` of :func:`results_to_json`'s data (null → inf)."""
    def row(x):
        return tuple(math.inf if v is None else v for v in x)
    results = {(e["map"], e["kind"], e["p"]): {"methods": [row(x) for x in e["methods"]],
                                               "planner": row(e["planner"])}
               for e in data["results"]}
    return results, data["maps"], [tuple(c) for c in data["cells"]]


def planner_matrix(results: dict, map_names: list, cells: list) -> dict:
    """One table, BRDF × map: the planner's choice and its measured error per cell."""
    rows = [[cell_name(k, p)] + [f"{100 * results[m, k, p]['planner'][2]:.1f} % "
                                 f"{results[m, k, p]['planner'][0]}"
                                 if (m, k, p) in results else "—" for m in map_names]
            for k, p in cells]
    return table("The planner's choice per BRDF and map: measured mean relative error, method",
                 ["BRDF", *map_names], rows)


def derived_tables(results: dict) -> list:
    """Per-cell method tables and the planner summary, from the saved results alone."""
    out, summary = [], []
    for (m, k, p), r in results.items():
        planned = tuple(r["planner"])
        rows = [[x[0] + (" *" if tuple(x) == planned else ""), x[2], f"{ms(x[3])}{x[4]}"]
                for x in r["methods"]]
        out.append(table(f"{cell_name(k, p)} — {m}",
                         ["method", "mean rel. error", "ms / 1080p frame"], rows))
        summary.append([m, cell_name(k, p), planned[0], planned[2], ms(planned[3])])
    return [table("Summary: the planner's choice per map and BRDF",
                  ["map", "BRDF", "planner's choice", "measured error", "ms / 1080p frame"],
                  summary)] + out


def _write_json(path: Path, plot_path, results, map_names, cells, tables, notes, quick):
    fig = []
    if plot_path is not None:
        fig = [{"title": "error against time per method and BRDF",
                "file": os.path.relpath(Path(plot_path).resolve(), path.parent.resolve()),
                "caption": "drawn by benchmarks/glossy.py from this JSON's data; planner "
                           "choices starred"}]
    write_json(path, {"name": "glossy", "title": __doc__.splitlines()[0],
                      "run": run_info(quick), "notes": notes, "tables": tables,
                      "figures": fig, "data": results_to_json(results, map_names, cells)})
    print(f"json: {path}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help="one map, three BRDFs, 5 repeats, no FIS-256 (a smoke run)")
    ap.add_argument("--plot", default=None, help="the plot (default: glossy.png beside the "
                    "JSON, else benchmarks/out/glossy.png)")
    ap.add_argument("--results", default=None, help="also write the tables to this file")
    ap.add_argument("--json", default=None, help="write the results as JSON (default: "
                    "$TORCH_SH_BENCH_JSON/glossy.json when that is set)")
    ap.add_argument("--maps", choices=("all", "latlong"), default="all",
                    help="all six maps, or the three lat-long ones")
    ap.add_argument("--jobs", type=int, default=2, help="processes for the references")
    ap.add_argument("--replot", default=None,
                    help="only redraw the plot from the results a run saved (a .pkl, or a "
                    "JSON this script wrote); with --json, also write them as JSON")
    ap.add_argument("--threads", type=int, default=None,
                    help="torch threads for the timings (default: torch's)")
    ap.add_argument("--baseline", default=None,
                    help="a JSON an earlier run wrote: its error-against-time frontier is "
                    "drawn beside this run's")
    ap.add_argument("--cpu-clock", action="store_true",
                    help="time by the process's CPU time / threads instead of wall time (a "
                    "shared machine's wall times grow with its load)")
    args = ap.parse_args()
    if args.cpu_clock:
        global _clock
        _clock = _cpu_clock
    baseline = None
    if args.baseline:
        with open(args.baseline, encoding="utf-8") as fh:
            baseline = results_from_json(json.load(fh)["data"])[0]
    if args.threads:
        torch.set_num_threads(args.threads)
    jpath = json_path(__file__, args.json)
    plot_path = args.plot or (jpath.parent / "glossy.png" if jpath
                              else Path(__file__).parent / "out" / "glossy.png")
    saved = Path(__file__).parent / "out" / ("glossy_quick.pkl" if args.quick else "glossy.pkl")
    if args.replot:
        if args.replot.endswith(".json"):
            with open(args.replot, encoding="utf-8") as fh:
                res = results_from_json(json.load(fh)["data"])
        else:
            with open(args.replot, "rb") as fh:
                res = pickle.load(fh)
        print(f"plot: {plot(*res, plot_path, baseline)}")
        if jpath:
            _write_json(jpath, plot_path, *res, [planner_matrix(*res)] + derived_tables(res[0]),
                        [f"converted from {args.replot} (saved by a run that ended "
                         f"{time.ctime(os.path.getmtime(args.replot))}): the tables are "
                         "derived from its per-method results"], False)
        return
    lines = []

    def emit(text=""):
        print(text, flush=True)
        lines.append(text)

    emit.tables = []
    t0, load0 = time.perf_counter(), os.getloadavg()
    emit("# Glossy shading benchmark (`benchmarks/glossy.py"
         + (" --quick" if args.quick else "") + "`)\n")
    emit(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), "
         f"{os.cpu_count()} CPUs; {_git_state()}\n")
    results, map_names, cells = accuracy_vs_time(args.quick, args.maps, args.jobs, emit)
    saved.parent.mkdir(parents=True, exist_ok=True)
    with open(saved, "wb") as fh:  # for --replot
        pickle.dump((results, map_names, cells), fh)
    split_table(args.quick, emit)
    end = (f"total run time {time.perf_counter() - t0:.0f} s; load average at the start "
           f"{load0[0]:.1f}, at the end {os.getloadavg()[0]:.1f} (other jobs share the CPUs)")
    emit("\n" + end)
    if args.results:
        Path(args.results).parent.mkdir(parents=True, exist_ok=True)
        Path(args.results).write_text("\n".join(lines) + "\n")
        print(f"results: {args.results}")
    try:
        path = plot(results, map_names, cells, plot_path, baseline)
        print(f"plot: {path}")
    except ImportError:
        path = None
        print("matplotlib not installed: no plot", file=sys.stderr)
    if jpath:
        notes = [ln.strip().replace("**", "") for ln in lines
                 if ln.startswith(("**", "references:"))] + [end]
        tables = [planner_matrix(results, map_names, cells)] + emit.tables
        _write_json(jpath, path, results, map_names, cells, tables, notes, args.quick)


if __name__ == "__main__":
    main()
