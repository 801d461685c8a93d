"""Speed of the glossy SH path (issue 13): the fused kernel (``csrc/glossy.cpp``) against
the eager path, quiet and beside busy processes.

1. Per glossy pixel: ``shade_specular`` with ``BRDFTexture(Phong(20), 8)`` (resolution
   32), float32, no autograd, on 480×270 = 129,600 random pixels (normal, view facing it
   within ~30°) under one RGB lighting at l_max 8; fused vs eager (``TORCH_SH_NO_EXT=1``)
   and the floor (a fresh ``(1, N, 3)`` output written), interleaved medians; scaled to a
   1920×1080 frame by the pixel count. Target ≤ 1 s per frame (moonshot 0.25 s).
2. ``--contended``: the same with 0, 1 and 2 competing busy processes
   (``_timing.contended``), each path's slowdown against its own quiet time.
3. One all-glossy 1920×1080 frame through ``DeferredShader(Phong(20), l_max=8,
   texture_l_max=8)`` with SH lighting at l_max 8, measured whole (planning included), in a
   fresh subprocess per path: wall time and peak RSS above the G-buffer (``VmHWM`` after
   resetting it once the G-buffer and the texture exist). Targets ≤ 1 s and ≤ 1 GB.

Wall times on a shared machine grow with its load (printed at the end); the CPU seconds
(``time.process_time``, all threads) grow much less, and bound the wall time of an
unloaded machine from above when divided by the thread count.

Op counts per call are the profiler's event counts; the extension's build time is
``_fused.info("glossy")`` (measured at its first build, kept beside the library).

4. ``--whole-frame``: one all-glossy frame (``--frame-size``, default 135×240 scaled to
   1920×1080 by the pixel count) at the shader's defaults under an ``Environment``, GGX
   0.1/0.3/0.6 and Phong 60 under studio_small_03 and grace_latlong; each cell in a fresh
   process with an empty disk cache, so the plan time includes the chains; with
   ``--contended`` beside 1 and 2 busy processes too. Targets ≤ 2 s per frame and per plan.

5. ``--light-cut``: the point-light sum of the fused prefiltered kernel, exact against
   the light cut (Lightcuts) at tolerances 3e-3, 1e-2 and 3e-2, on light grids of 64–512
   rows of studio_small_03 (204–10,533 lights), a GGX 0.1 lobe (split-sum of the residual
   plus the lights), float32, interleaved medians of 9 beside the floor (a fresh output);
   the error is the cut's mean and largest relative difference from the exact sum.
   ``prefiltered.LIGHT_CUT_MIN`` is where the cut starts to pay.

    python benchmarks/glossy_speed.py [--quick] [--contended] [--threads 2] [--json PATH]
    python benchmarks/glossy_speed.py --whole-frame [--contended] [--json PATH]
    python benchmarks/glossy_speed.py --light-cut [--threads 1] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import torch
from _timing import (
    build_time,
    contended,
    eager_path,
    json_path,
    op_count,
    run_info,
    table,
    verdict,
    write_json,
)

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from torch_sh import _fused  # noqa: E402
from torch_sh.brdf import BRDFTexture, Phong  # noqa: E402
from torch_sh.shading.sh_specular import shade_specular  # noqa: E402

FRAME = 1920 * 1080
H, W = 270, 480


def pixels(N: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    n = torch.nn.functional.normalize(torch.randn(N, 3, generator=g), dim=-1)
    v = torch.nn.functional.normalize(n + 0.5 * torch.randn(N, 3, generator=g), dim=-1)
    return n, v, torch.ones(N, 3), torch.randn(1, 3, 81, generator=g)


def per_pixel(repeats: int, conditions) -> dict:
    brdf = Phong(20.0)
    tex = BRDFTexture(brdf, 8)
    N = H * W
    n, v, s, L = pixels(N)

    def fused():
        with torch.no_grad():
            shade_specular(tex, brdf, n, v, s, L)

    def eager():
        with eager_path(), torch.no_grad():
            shade_specular(tex, brdf, n, v, s, L)

    def floor():
        torch.zeros(1, N, 3)

    fns = {"fused": fused, "eager": eager, "floor": floor}
    with torch.no_grad():
        a = shade_specular(tex, brdf, n, v, s, L)
        with eager_path():
            b = shade_specular(tex, brdf, n, v, s, L)
    diff = float((a - b).abs().max() / b.abs().max())
    times = contended(fns, repeats, conditions)
    ops = {"fused": op_count(fused), "eager": op_count(eager)}
    cpu = {}  # CPU seconds per call, all threads (what load cannot inflate much)
    for name in ("fused", "eager"):
        ts = []
        for _ in range(repeats if name == "fused" else 3):
            c0 = time.process_time()
            fns[name]()
            ts.append(time.process_time() - c0)
        cpu[name] = sorted(ts)[len(ts) // 2]
    return {"N": N, "times": {f"{k}|{name}": t for (k, name), t in times.items()},
            "ops": ops, "cpu": cpu, "max_rel_diff": diff}


FRAME_CODE = r"""
import json, os, sys, time, torch
sys.path.insert(0, {root!r})
import torch_sh
from torch_sh.brdf import Phong

def rss(key):
    for line in open("/proc/self/status"):
        if line.startswith(key):
            return int(line.split()[1]) * 1024
torch.set_num_threads({threads})
torch.manual_seed(0)
H, W = 1080, 1920
n = torch.nn.functional.normalize(torch.randn(1, 3, H, W), dim=1)
v = torch.nn.functional.normalize(n + 0.5 * torch.randn(1, 3, H, W), dim=1)
gb = torch_sh.GBuffer(normal=n, view=v, specular=torch.ones(1, 3, H, W),
                      mask=torch.ones(1, 1, H, W, dtype=torch.bool))
L = torch.randn(1, 3, 81)
shader = torch_sh.DeferredShader(brdf=Phong(20.0), l_max=8, texture_l_max=8, tolerance=1e-4)
small = torch_sh.GBuffer(normal=n[..., :8, :8], view=v[..., :8, :8],
                         specular=torch.ones(1, 3, 8, 8))
with torch.no_grad():
    shader(small, L)  # builds the texture (and loads the extension): not part of a frame
    times, peaks, cpus = [], [], []
    for i in range({repeats}):
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")  # reset VmHWM to the current RSS
        base = rss("VmRSS:")
        t0, c0 = time.perf_counter(), time.process_time()
        img = shader(gb, L)
        times.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
        peaks.append(rss("VmHWM:") - base)
        del img
plan = shader.plan(gb, L)
mp = plan.specular.methods[None] if plan.specular.methods else None
print(json.dumps({{"times": times, "peaks": peaks, "cpu": cpus, "stats": shader.stats,
                  "method": None if mp is None else [mp.method, mp.l_max]}}))
"""


def frame(path: str, repeats: int, threads: int) -> dict:
    env = dict(os.environ)
    if path == "eager":
        env["TORCH_SH_NO_EXT"] = "1"
    code = FRAME_CODE.format(root=str(Path(__file__).resolve().parents[1]), repeats=repeats,
                             threads=threads)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


WHOLE_FRAME_CODE = r"""
import json, math, sys, time, warnings, torch
sys.path.insert(0, {root!r})
import torch_sh
torch.set_num_threads({threads})
H, W = {H}, {W}
# every pixel glossy: normals over the whole visible hemisphere of a sphere seen from +x
# (the frame's corners reach its silhouette: grazing views included), z up
y = (torch.arange(H) + 0.5) / H * 2 - 1
x = (torch.arange(W) + 0.5) / W * 2 - 1
yy, xx = torch.meshgrid(y, x, indexing="ij")
nz = (1 - (xx ** 2 + yy ** 2) / 2).clamp_min(0).sqrt()
n = torch.stack([nz, xx / math.sqrt(2), -yy / math.sqrt(2)])[None]
v = torch.zeros_like(n); v[:, 0] = 1
gb = torch_sh.GBuffer(normal=n, view=v, specular=torch.ones(1, 3, H, W))
kind, value = {brdf!r}.split(":")
brdf = torch_sh.GGX(float(value)) if kind == "ggx" else torch_sh.Phong(float(value))
t0, c0 = time.perf_counter(), time.process_time()
env = torch_sh.Environment.load({path!r})
env = torch_sh.Environment(env.image.float(), env.layout)
shader = torch_sh.DeferredShader(brdf=brdf)
with torch.no_grad(), warnings.catch_warnings():
    warnings.simplefilter("ignore")
    plan = shader.plan(gb, env)
    plan_s, plan_cpu = time.perf_counter() - t0, time.process_time() - c0
    t1, c1 = time.perf_counter(), time.process_time()
    img = shader(gb, env, plan=plan)
    frame_s, frame_cpu = time.perf_counter() - t1, time.process_time() - c1
mp = plan.specular.methods[None]
print(json.dumps({{"plan_s": plan_s, "plan_cpu": plan_cpu, "frame_s": frame_s,
                  "frame_cpu": frame_cpu, "method": mp.label,
                  "predicted_error": mp.predicted_error, "time_ms": mp.time_ms,
                  "candidates": [list(c) for c in mp.candidates], "min": float(img.min()),
                  "finite": bool(torch.isfinite(img).all())}}))
"""
CELL_MAPS = ("studio_small_03_1k.hdr", "grace_latlong.exr")
CELL_BRDFS = ("ggx:0.1", "ggx:0.3", "ggx:0.6", "phong:60")


def whole_frame(a) -> int:
    """Issue 19's targets: one all-glossy frame at the shader's defaults under an
    Environment per cell (2 maps × 4 BRDFs), each in a fresh process with an empty disk
    cache (plan time includes the chains), beside 0 / 1 / 2 busy processes."""
    import tempfile

    from _timing import ENVMAPS, busy

    H, W = a.frame_size
    scale = 1920 * 1080 / (H * W)
    root = str(Path(__file__).resolve().parents[1])
    rows, data = [], []
    for k in ((0, 1, 2) if a.contended else (0,)):
        with busy(k):
            for m in CELL_MAPS:
                path = ENVMAPS / m
                if not path.is_file():
                    print(f"skipping {m}: not in {ENVMAPS}")
                    continue
                for b in CELL_BRDFS:
                    env = dict(os.environ, TORCH_SH_CACHE_DIR=tempfile.mkdtemp())
                    code = WHOLE_FRAME_CODE.format(root=root, threads=a.threads, H=H, W=W,
                                                   brdf=b, path=str(path))
                    out = subprocess.run([sys.executable, "-c", code], env=env, text=True,
                                         capture_output=True, check=True)
                    r = json.loads(out.stdout.strip().splitlines()[-1])
                    r.update(map=path.stem, brdf=b, busy=k)
                    data.append(r)
                    rows.append([path.stem, b, k, r["method"], r["predicted_error"],
                                 r["plan_s"], r["frame_s"] * scale, r["frame_cpu"] * scale,
                                 r["min"] >= 0 and r["finite"]])
                    print(" | ".join(f"{x:.4g}" if isinstance(x, float) else str(x)
                                     for x in rows[-1]), flush=True)
    worst = max((r[6] for r in rows if r[2] == 0), default=float("nan"))
    worst_plan = max((r[5] for r in rows if r[2] == 0), default=float("nan"))
    tables = [table(f"All-glossy frame at the shader's defaults under an Environment, "
                    f"{W}×{H} pixels scaled to 1920×1080, float32, {a.threads} threads, fresh "
                    "process and disk cache per cell (glossy_speed.py --whole-frame)",
                    ["map", "BRDF", "busy processes", "method (planner)", "predicted error",
                     "plan s (chains included)", "s per 1080p frame", "CPU s per 1080p frame",
                     "non-negative, finite"], rows,
                    note=f"worst frame {worst:.3g} s (target ≤ 2 s, moonshot ≤ 0.5 s); "
                         f"worst plan {worst_plan:.3g} s (target ≤ 2 s)", readme=True)]
    notes = [f"load average at the end: {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs"]
    out = json_path(__file__, a.json)
    if out:
        write_json(out, {"name": "glossy_frame", "title": "All-glossy frames at the defaults",
                         "run": run_info(False), "notes": notes, "tables": tables,
                         "data": {"cells": data, "frame_size": [H, W]}})
        print(f"wrote {out}")
    return 0


def light_cut(a) -> int:
    """Exact light sum against the light cut, by light count and tolerance (docstring, 5)."""
    import statistics

    from _timing import ENVMAPS, interleaved

    import torch_sh
    from torch_sh.brdf import GGX
    from torch_sh.shading import prefiltered as pf

    path = ENVMAPS / "studio_small_03_1k.hdr"
    if not path.is_file():
        print(f"skipping: {path} not found (set TORCH_SH_ENVMAPS)")
        return 0
    env = torch_sh.Environment.load(path)
    env = torch_sh.Environment(env.image.float(), env.layout)
    g = torch.Generator().manual_seed(0)
    N = 2000 if a.quick else 4000
    n = torch.nn.functional.normalize(torch.randn(N, 3, generator=g), dim=-1)
    v = torch.nn.functional.normalize(n + 0.9 * torch.randn(N, 3, generator=g), dim=-1)
    spec = torch.full((N, 3), 0.04)
    brdf, tols = GGX(0.1), (3e-3, 1e-2, 3e-2)
    rows_out, data = [], []
    from unittest import mock

    grid = 0
    # every grid through the cut (LIGHT_CUT_MIN 1), the grid's rows whatever the lobe
    with mock.patch.object(pf, "LIGHT_CUT_MIN", 1), \
            mock.patch.object(pf, "light_rows", lambda brdf, alpha: grid):
        for grid in (64, 128, 256, 512):
            M = env.lights(grid)[0].shape[1]

            def shade(tol):
                return pf.shade_prefiltered(env, brdf, n, v, spec, None, 0, lights=True,
                                            light_tolerance=tol)
            fns = {tol: (lambda tol=tol: shade(tol)) for tol in (0.0, *tols)}
            fns["floor"] = lambda: torch.empty(1, N, 3).fill_(0)
            t = interleaved(fns, 5 if a.quick else 9)
            exact = shade(0.0).double()
            for tol in tols:
                rel = (shade(tol).double() - exact).abs().sum(-1) / exact.abs().sum(-1)
                row = [grid, M, tol, t[tol] / N * 1e9, t[0.0] / t[tol], t[tol] / t["floor"],
                       float(rel.mean()), float(rel.max())]
                rows_out.append(row)
                data.append(dict(zip(("grid_rows", "lights", "tolerance", "ns_per_pixel",
                                      "speedup", "x_floor", "mean_rel_err", "max_rel_err"),
                                     row), exact_ns_per_pixel=t[0.0] / N * 1e9))
            print(f"grid {grid}: {M} lights, exact {t[0.0] / N * 1e9:.0f} ns/pixel, floor "
                  f"{t['floor'] / N * 1e9:.1f} ns/pixel", flush=True)
    finest = [r for r in rows_out if r[0] == grid]
    tables = [table(f"Point lights of studio_small_03 under a GGX 0.1 lobe: exact sum against "
                    f"the light cut, {N:,} pixels, float32, {a.threads} threads "
                    "(glossy_speed.py --light-cut)",
                    ["grid rows", "lights", "tolerance", "ns per pixel", "× faster than exact",
                     "× floor", "mean rel. error", "largest rel. error"], rows_out,
                    note=f"the shader cuts from {pf.LIGHT_CUT_MIN} lights at tolerance "
                         f"{pf.LIGHT_TOLERANCE:g}; median speed-up at {finest[0][1]:,} lights "
                         f"{statistics.median(r[4] for r in finest):.1f}×",
                    readme=True)]
    for r in rows_out:
        print(" | ".join(f"{x:.4g}" if isinstance(x, float) else str(x) for x in r))
    out = json_path(__file__, a.json)
    if out:
        write_json(out, {"name": "light_cut", "title": "Point lights: exact sum and light cut",
                         "run": run_info(a.quick), "tables": tables,
                         "notes": [f"load average at the end: {os.getloadavg()[0]:.2f} on "
                                   f"{os.cpu_count()} CPUs"], "data": {"cells": data}})
        print(f"wrote {out}")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats, no eager frame")
    ap.add_argument("--contended", action="store_true", help="also with 1 and 2 busy processes")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", default=None, help="write the result JSON here")
    ap.add_argument("--whole-frame", action="store_true",
                    help="issue 19's cells: all-glossy frames at the shader's defaults under "
                         "studio and grace, GGX 0.1/0.3/0.6 and Phong 60")
    ap.add_argument("--light-cut", action="store_true",
                    help="the point-light sum: exact against the light cut, by light count "
                         "and tolerance (studio_small_03, GGX 0.1)")
    ap.add_argument("--frame-size", type=lambda t: tuple(int(x) for x in t.split("x")),
                    default=(135, 240), help="HxW of the --whole-frame frame")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    if a.whole_frame:
        return whole_frame(a)
    if a.light_cut:
        return light_cut(a)
    t0 = time.perf_counter()
    ok = _fused.load_extension("glossy")
    build = _fused.info("glossy")
    if not ok:
        print(f"glossy extension unavailable: {build.get('error')}")
        return 1
    repeats = 5 if a.quick else 9
    conditions = (0, 1, 2) if a.contended else (0,)
    pp = per_pixel(repeats, conditions)
    T = pp["times"]
    scale = FRAME / pp["N"]
    fu, ea, fl = T["0|fused"], T["0|eager"], T["0|floor"]
    cpu = pp["cpu"]
    rows = [["fused", fu * 1e3, fu * scale, cpu["fused"] * scale, fu / fl, pp["ops"]["fused"],
             "≤ 1 s", verdict(fu * scale, 1.0), verdict(fu * scale, 0.25)],
            ["eager", ea * 1e3, ea * scale, cpu["eager"] * scale, ea / fl, pp["ops"]["eager"],
             "≤ 1 s", verdict(ea * scale, 1.0), verdict(ea * scale, 0.25)],
            ["floor (fresh output)", fl * 1e3, fl * scale, None, 1.0, None, "", "", ""]]
    tables = [table(f"Glossy SH path, Phong 20, l_max 8, {W}×{H} = {pp['N']:,} pixels, "
                    f"float32, {a.threads} threads (glossy_speed.py)",
                    ["path", "ms per call", "s per 1080p frame (scaled)",
                     "CPU s per 1080p frame (all threads)", "× floor",
                     "ops per call", "target", "target met", "moonshot 0.25 s"],
                    rows, note=f"fused/eager: {ea / fu:.1f}× faster; largest difference "
                               f"{pp['max_rel_diff']:.1e} of the largest value",
                    readme=True)]
    if a.contended:
        crow = []
        for name in ("fused", "eager"):
            q = T[f"0|{name}"]
            crow.append([name, q * 1e3, T[f"1|{name}"] / q, T[f"2|{name}"] / q,
                         verdict(T[f"1|{name}"] / q, 1.5), verdict(T[f"2|{name}"] / q, 2.0)])
        tables.append(table("Glossy SH path beside busy processes: slowdown against its own "
                            "quiet time (interleaved medians)",
                            ["path", "quiet ms", "1 busy ×", "2 busy ×", "≤ 1.5× (1 busy)",
                             "≤ 2× (2 busy)"], crow))
    fr = {"fused": frame("fused", 3 if a.quick else 5, a.threads)}
    if not a.quick:
        fr["eager"] = frame("eager", 1, a.threads)
    frows = []
    for name, r in fr.items():
        t = sorted(r["times"])[len(r["times"]) // 2]
        peak = max(r["peaks"]) / 2**30
        cpu_t = sorted(r["cpu"])[len(r["cpu"]) // 2]
        frows.append([name, t, cpu_t, peak, r["method"], verdict(t, 1.0), verdict(peak, 1.0)])
    tables.append(table(f"One all-glossy 1920×1080 frame through DeferredShader (Phong 20, SH "
                        f"lighting l_max 8), whole, fresh process, {a.threads} threads",
                        ["path", "s per frame (median)", "CPU s (all threads)",
                         "peak GB above the G-buffer",
                         "method, order", "≤ 1 s", "≤ 1 GB"], frows, readme=True))
    notes = [f"extension {build_time(build)}" + (f"; load {build['load_seconds']:.3f} s"
                                                   if "load_seconds" in build else ""),
             f"load average at the end: {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs"]
    for t in tables:
        print(f"\n{t['title']}")
        print(" | ".join(t["columns"]))
        for r in t["rows"]:
            print(" | ".join(f"{x:.4g}" if isinstance(x, float) else str(x) for x in r))
        if t["note"]:
            print(t["note"])
    for n_ in notes:
        print(n_)
    out = json_path(__file__, a.json)
    if out:
        write_json(out, {"name": "glossy_speed", "title": "Glossy SH path: fused vs eager",
                         "run": run_info(a.quick), "notes": notes, "tables": tables,
                         "data": {"per_pixel": pp, "frame": fr, "build": build,
                                  "seconds": time.perf_counter() - t0}})
        print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
