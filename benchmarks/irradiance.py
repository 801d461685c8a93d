"""What accuracy costs in time: SH irradiance vs brute force, and the diffuse shader at 1080p.

Part 1, per real map in ``$TORCH_SH_ENVMAPS`` (default ``data/envmaps/``; area-downsampled
to 64×128 lat-long / 128×128 angular, the "reference resolution"): the irradiance error vs
the brute-force integral of that map over 10⁴ Fibonacci normals, and the time per 1920×1080
frame, for
  * SH with l_max ∈ {1, 2, 4, 8} (shade_diffuse on a 1080p normal buffer; projection of the
    map is done once per map and timed apart),
  * brute force E(n) = Σ_p L_p max(n·ω_p, 0) dΩ_p at several env-map resolutions (error
    vs the reference-resolution brute force; time measured on a slice of the frame and
    scaled to 2,073,600 pixels — marked "extrapolated").
Part 2: ms per 1080p frame of shade_diffuse (9 coefficients) for B ∈ {1, 8}, eager and
``backend="compile"`` and with the fused kernels off (``TORCH_SH_NO_EXT=1``), next to a
plain copy of the normal buffer (the memory floor), all measured side by side in one run
(medians over repeats, IQR in brackets).
Part 0, issue 13's target: shade_diffuse (1080p, 9 coefficients, default backend) against
a clone of the normal buffer, interleaved in one run (``_timing.interleaved``, medians of
--repeats ≥ 9), quiet and, with ``--contended``, beside 1 and 2 CPU-bound busy processes
(``_timing.contended``; bounded, killed after each condition); the ratio next to the target
(≤ 3×), and the torch ops per call (profiler events) with and without the fused kernel.

Run:  .venv/bin/python benchmarks/irradiance.py [--plot out.png] [--quick] [--threads N]
          [--contended] [--json PATH]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
from _timing import ENVMAPS, contended, measure, op_count, recorded, run_info, table, verdict

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.oracle import sh_numpy as O  # noqa: E402
from torch_sh.basis import sh_basis  # noqa: E402
from torch_sh.io import load_envmap  # noqa: E402
from torch_sh.shading import shade_diffuse  # noqa: E402

H1080, W1080 = 1080, 1920


def timeit(fn, repeats=7, warmup=1):
    """(median, IQR) in ms: :func:`_timing.measure`."""
    return measure(fn, repeats, warmup)


def project_latlong(env: torch.Tensor, l_max: int) -> torch.Tensor:
    """Local projection (used when torch_sh.projection is absent): Σ L Y dΩ, exact dΩ."""
    C, H, W = env.shape
    d = torch.from_numpy(O.latlong_directions(H, W)).to(env.dtype)
    w = torch.from_numpy(O.latlong_solid_angles(H, W)).to(env.dtype)
    Y = sh_basis(d, l_max)                                            # (H, W, K)
    return torch.einsum("chw,hwk->ck", env * w, Y)


try:  # the library's projection, where it exists
    from torch_sh.projection import project_latlong as _lib_project  # noqa: E402
    PROJECT = _lib_project
    PROJECT_NAME = "torch_sh.projection.project_latlong"
except ImportError:
    PROJECT, PROJECT_NAME = project_latlong, "local helper (sh_basis × exact solid angles)"


def to_latlong(path: Path, H: int) -> torch.Tensor:
    """Any real map as an (3, H, 2H) float64 lat-long map in the library frame.

    Angular probes are resampled (nearest pixel of the probe at each lat-long pixel centre,
    at full probe resolution, then area-downsampled), lat-long files area-downsampled. The
    frame is irrelevant to the error (the same map feeds both SH and brute force).
    """
    square = path.suffix == ".hdr" and "probe" in path.name
    img = load_envmap(path, layout="angular" if square else None)
    px = img.pixels.double()
    if img.layout == "angular":
        S = px.shape[-1]
        Hf = min(512, S // 2)
        d = torch.from_numpy(O.latlong_directions(Hf, 2 * Hf))
        theta = torch.acos(d[..., 2].clamp(-1, 1))
        phi = torch.atan2(d[..., 1], d[..., 0])
        r = theta / math.pi
        u, v = r * torch.cos(phi), r * torch.sin(phi)
        j = ((u * S / 2 + S / 2 - 0.5).round().clamp(0, S - 1)).long()
        i = ((S / 2 - 0.5 - v * S / 2).round().clamp(0, S - 1)).long()
        px = px[:, i, j]
    return torch.nn.functional.interpolate(px[None], size=(H, 2 * H), mode="area")[0]


def brute_force(env: torch.Tensor, normals: torch.Tensor, chunk=8192) -> torch.Tensor:
    """E(n) = Σ_p L_p max(n·ω_p, 0) dΩ_p: env (3, H, W), normals (N, 3) → (N, 3)."""
    C, H, W = env.shape
    d = torch.from_numpy(O.latlong_directions(H, W)).reshape(-1, 3).to(env.dtype)
    w = torch.from_numpy(O.latlong_solid_angles(H, W)).reshape(-1).to(env.dtype)
    Lw = env.reshape(C, -1).T * w[:, None]
    out = []
    for i in range(0, normals.shape[0], chunk):
        out.append((normals[i:i + chunk] @ d.T).clamp_min_(0) @ Lw)
    return torch.cat(out)


def frame_normals(B=1, dtype=torch.float32, seed=0):
    g = torch.Generator().manual_seed(seed)
    n = torch.randn(B, 3, H1080, W1080, generator=g, dtype=dtype)
    return n / n.norm(dim=1, keepdim=True)


def accuracy_table(maps, quick: bool):
    n_eval = torch.from_numpy(O.fibonacci_sphere(10_000))
    normals = frame_normals()
    albedo = torch.ones_like(normals)
    rows = []
    env_res = [8, 16, 32]                  # 64x128 is the reference (row "ref" below)
    for path in maps:
        env = to_latlong(path, 64)                                     # reference resolution
        ref = brute_force(env, n_eval)
        t_proj, _ = timeit(lambda env=env: PROJECT(env, 8), repeats=3)
        for L in (1, 2, 4, 8):
            c = PROJECT(env, L)
            E = shade_diffuse(n_eval.T.reshape(1, 3, -1, 1).contiguous(),
                              torch.ones(1, 3, n_eval.shape[0], 1, dtype=torch.float64),
                              c[None])[0, :, :, 0].T * math.pi
            rel = ((E - ref).abs() / ref)
            c32 = c.float()[None]
            t, iqr = timeit(lambda c32=c32: shade_diffuse(normals, albedo, c32),
                            repeats=3 if L > 2 else 7)
            rows.append((path.name, f"SH l_max={L}", (L + 1) ** 2, rel.mean().item(),
                         rel.max().item(), t, iqr, ""))
        for h in env_res:
            small = to_latlong(path, h)
            E = brute_force(small, n_eval)
            rel = (E - ref).abs() / ref
            sl = 16384 if h >= 32 else 65536
            part = normals[0].reshape(3, -1)[:, :sl].T.contiguous()
            t, iqr = timeit(lambda small=small, part=part: brute_force(small.float(), part),
                            repeats=3)
            scale = H1080 * W1080 / sl
            rows.append((path.name, f"brute {h}x{2 * h}", 2 * h * h, rel.mean().item(),
                         rel.max().item(), t * scale, iqr * scale, "extrapolated"))
        # brute force at the reference resolution (error 0 by definition): the time only
        part = normals[0].reshape(3, -1)[:, :8192].T.contiguous()
        env32 = env.float()
        t, iqr = timeit(lambda env32=env32, part=part: brute_force(env32, part), repeats=3)
        scale = H1080 * W1080 / 8192
        rows.append((path.name, "brute 64x128 (ref)", 8192, 0.0, 0.0, t * scale, iqr * scale,
                     "extrapolated"))
        print(f"  {path.name}: projection to l_max=8 of the 64x128 map {t_proj:.1f} ms",
              flush=True)
    return rows


CLOCK = time.perf_counter


def interleaved(fns: dict, repeats: int):
    """Median [IQR] ms of each callable, timed in turn within every repeat (so that load
    changes on a shared machine hit all of them alike)."""
    for f in fns.values():
        f()
    ts = {k: [] for k in fns}
    for _ in range(repeats):
        for k, f in fns.items():
            t = CLOCK()
            f()
            ts[k].append(CLOCK() - t)
    out = {}
    for k, v in ts.items():
        q = np.percentile(v, [25, 50, 75]) * 1e3
        out[k] = (q[1], q[2] - q[0])
    return out


def speed_table(repeats: int):
    rows = []
    for B in (1, 8):
        n = frame_normals(B)
        alb = torch.rand(B, 3, H1080, W1080, generator=torch.Generator().manual_seed(1))
        c = torch.randn(1, 3, 9)
        c[..., 0] += 3
        top = torch.zeros(B, 1, H1080, W1080, dtype=torch.bool)
        top[..., : H1080 // 2, :] = True             # top half: whole tiles, shaded in place
        left = torch.zeros(B, 1, H1080, W1080, dtype=torch.bool)
        left[..., :, : W1080 // 2] = True            # left half: every tile mixed, gathered
        fns = {"copy": lambda n=n: n.clone(),
               "eager": lambda n=n, alb=alb, c=c: shade_diffuse(n, alb, c),
               "no_ext": lambda n=n, alb=alb, c=c: without_extension(shade_diffuse, n, alb, c),
               "top": lambda n=n, alb=alb, c=c, m=top: shade_diffuse(n, alb, c, mask=m),
               "left": lambda n=n, alb=alb, c=c, m=left: shade_diffuse(n, alb, c, mask=m)}
        try:
            shade_diffuse(n, alb, c, backend="compile")                # compile outside timing
            fns["compile"] = lambda n=n, alb=alb, c=c: shade_diffuse(n, alb, c, backend="compile")
        except Exception as e:  # noqa: BLE001
            print(f"  compile backend unavailable: {e}")
        t = interleaved(fns, repeats)
        nan = (float("nan"), float("nan"))
        rows.append((B, t["copy"], t["eager"], t.get("compile", nan), t["top"], t["left"],
                     t["no_ext"]))
    return rows


TARGET = 3.0  # issue 13: shade_diffuse at 1080p, 9 coefficients, ≤ 3× a clone of the normals


def target_table(args, result: dict) -> None:
    """Issue 13's row: shade_diffuse vs a clone of the normal buffer, interleaved, with 0
    (and with --contended 1 and 2) busy processes; op counts per call."""
    n = frame_normals(1)
    alb = torch.rand(1, 3, H1080, W1080, generator=torch.Generator().manual_seed(1))
    c = torch.randn(1, 3, 9, generator=torch.Generator().manual_seed(2))
    c[..., 0] += 3
    fns = {"clone": lambda: n.clone(), "shade_diffuse": lambda: shade_diffuse(n, alb, c),
           "no extension": lambda: without_extension(shade_diffuse, n, alb, c)}
    ops = [["shade_diffuse (default)", op_count(fns["shade_diffuse"])],
           ["shade_diffuse, no extension", op_count(fns["no extension"])],
           ["clone of the normals", op_count(fns["clone"])]]
    conditions = (0, 1, 2) if args.contended else (0,)
    med = contended(fns, args.repeats, conditions, args.busy_timeout)
    ms = {key: t * 1e3 for key, t in med.items()}
    labels = {0: "quiet", 1: "1 busy", 2: "2 busy"}
    cols = ["shade_diffuse 1080p, 9 coefficients"] + [labels[k] for k in conditions] + [
        "target", "met"]
    ratio = [ms[k, "shade_diffuse"] / ms[k, "clone"] for k in conditions]
    rows = [["default backend / clone of the normals", *ratio, f"≤ {TARGET:g}",
             verdict({labels[k]: r for k, r in zip(conditions, ratio)}, TARGET)],
            ["no extension / clone", *[ms[k, "no extension"] / ms[k, "clone"]
                                       for k in conditions], "—", "—"],
            ["default backend, ms", *[ms[k, "shade_diffuse"] for k in conditions], "—", "—"],
            ["clone of the normals, ms", *[ms[k, "clone"] for k in conditions], "—", "—"],
            ["no extension, ms", *[ms[k, "no extension"] for k in conditions], "—", "—"]]
    if args.contended:
        rows += [[f"{name}, slowdown vs its quiet time", 1.0,
                  *[ms[k, name] / ms[0, name] for k in conditions[1:]], "—", "—"]
                 for name in ("shade_diffuse", "clone")]
    title = (f"shade_diffuse vs a clone of the normal buffer, issue 13's target, "
             f"{torch.get_num_threads()} threads, float32, B = 1, wall time, medians of "
             f"{args.repeats} interleaved runs")
    print(f"\n## {title}")
    _print_md(cols, rows)
    print(f"ops per call: {', '.join(f'{a} {b}' for a, b in ops)}")
    result["tables"] += [table(title, cols, rows, readme=True),
                         table("torch ops per call (profiler events)", ["call", "ops"], ops)]


def _print_md(cols, rows):
    def f(v):
        return f"{v:.3g}" if isinstance(v, float) else str(v)

    print("| " + " | ".join(cols) + " |\n|" + "---|" * len(cols))
    for r in rows:
        print("| " + " | ".join(f(v) for v in r) + " |")


def without_extension(fn, *args):
    """``fn(*args)`` with the fused C++ kernels switched off (``TORCH_SH_NO_EXT=1``)."""
    old = os.environ.get("TORCH_SH_NO_EXT")
    os.environ["TORCH_SH_NO_EXT"] = "1"
    try:
        return fn(*args)
    finally:
        if old is None:
            del os.environ["TORCH_SH_NO_EXT"]
        else:
            os.environ["TORCH_SH_NO_EXT"] = old


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--plot", type=Path, default=None, help="write the error-vs-time plot here")
    ap.add_argument("--quick", action="store_true", help="fewer maps and resolutions")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--repeats", type=int, default=9, help="at least 9 (medians)")
    ap.add_argument("--contended", action="store_true",
                    help="also time the target row beside 1 and 2 busy processes")
    ap.add_argument("--busy-timeout", type=float, default=600.0,
                    help="seconds after which a busy process exits by itself")
    ap.add_argument("--speed-only", action="store_true", help="only the shade_diffuse table")
    ap.add_argument("--cpu-time", action="store_true",
                    help="time the shade_diffuse table in process CPU time (steadier than wall "
                         "time on a loaded machine; use with --threads 1)")
    ap.add_argument("--json", default=None, help="write the tables as JSON (default: "
                    "$TORCH_SH_BENCH_JSON/irradiance.json when that is set)")
    args = ap.parse_args()
    if args.repeats < 9:
        ap.error(f"--repeats must be at least 9 (medians of the floor), got {args.repeats}")
    result = {"name": "irradiance", "title": __doc__.splitlines()[0],
              "run": run_info(args.quick), "notes": [], "tables": [], "plots": []}
    with recorded(__file__, args.json, result):
        try:
            run(args, result)
        finally:
            load = os.getloadavg()
            result["notes"].append(f"load average at end {load[0]:.2f} {load[1]:.2f} "
                                   f"{load[2]:.2f}")
            print(result["notes"][-1])


def run(args, result: dict) -> None:
    """The benchmark; tables, notes and plots are also collected into ``result``."""
    if args.threads:
        torch.set_num_threads(args.threads)
    global CLOCK
    if args.cpu_time:
        CLOCK = time.process_time
    load = os.getloadavg()
    head = (f"torch {torch.__version__}, {torch.get_num_threads()} threads, {os.cpu_count()} "
            f"CPUs; load average at start {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}; "
            f"projection: {PROJECT_NAME}")
    print(head)
    result["notes"].append(head)
    target_table(args, result)

    clock = "process CPU time" if args.cpu_time else "wall time"
    print(f"\n## shade_diffuse at 1920x1080, float32, 9 coefficients (ms per frame, {clock}, "
          f"median [IQR])")
    speed = speed_table(args.repeats)
    print("| B | copy of normals | eager | eager / copy | compile | compile / copy "
          "| eager, top half masked | eager, left half masked | no extension "
          "| no extension / copy |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for B, tc, te, tk, tt, tl, tn in speed:
        print(f"| {B} | {tc[0]:.2f} [{tc[1]:.2f}] | {te[0]:.2f} [{te[1]:.2f}] | "
              f"{te[0] / tc[0]:.1f}x | {tk[0]:.2f} [{tk[1]:.2f}] | {tk[0] / tc[0]:.1f}x | "
              f"{tt[0]:.2f} [{tt[1]:.2f}] | {tl[0]:.2f} [{tl[1]:.2f}] | "
              f"{tn[0]:.2f} [{tn[1]:.2f}] | {tn[0] / tc[0]:.1f}x |")
    result["tables"].append(table(
        f"shade_diffuse at 1920x1080, float32, 9 coefficients (ms per frame, {clock}; "
        "median, IQR; eager: the default backend, the fused C++ kernel where it is built; "
        "no extension: TORCH_SH_NO_EXT=1)",
        ["B", "copy of normals", "IQR", "eager", "IQR", "eager / copy",
         "compile", "IQR", "compile / copy", "eager, top half masked",
         "eager, left half masked", "no extension", "IQR", "no extension / copy"],
        [[B, *tc, *te, te[0] / tc[0], *tk, tk[0] / tc[0], tt[0], tl[0], *tn, tn[0] / tc[0]]
         for B, tc, te, tk, tt, tl, tn in speed]))

    if args.speed_only:
        return
    if not ENVMAPS.is_dir():
        print(f"\nno real maps at {ENVMAPS}: accuracy table skipped")
        result["notes"].append(f"no real maps at {ENVMAPS}: accuracy table skipped")
        return
    maps = sorted(p for p in ENVMAPS.iterdir() if p.suffix in (".hdr", ".exr"))
    if args.quick:
        maps = maps[:2]
    print("\n## irradiance error vs brute force (64x128 map, 1e4 normals) and time per 1080p "
          "frame")
    rows = accuracy_table(maps, args.quick)
    print("| map | method | samples/coeffs | mean rel. err | max rel. err | ms / frame | note |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]} | {r[3]:.4f} | {r[4]:.3f} | {r[5]:.1f} [{r[6]:.1f}] "
              f"| {r[7]} |")
    result["tables"].append(table(
        "irradiance error vs brute force (64x128 map, 1e4 normals) and time per 1080p frame",
        ["map", "method", "samples/coeffs", "mean rel. err", "max rel. err", "ms / frame",
         "IQR", "note"], [list(r) for r in rows]))
    print("\n## speed-up of the 9-coefficient path over brute force at equal resolution (64x128)")
    speedup = []
    for name in dict.fromkeys(r[0] for r in rows):
        sh = next(r for r in rows if r[0] == name and r[1] == "SH l_max=2")
        bf = next(r for r in rows if r[0] == name and r[1].startswith("brute 64x128"))
        print(f"  {name}: brute {bf[5]:.0f} ms / SH {sh[5]:.1f} ms = {bf[5] / sh[5]:.0f}x, "
              f"SH error mean {sh[3]:.4f} max {sh[4]:.3f}")
        sh8 = next(r for r in rows if r[0] == name and r[1] == "SH l_max=8")
        speedup.append([name, bf[5], sh[5], bf[5] / sh[5], sh[3], sh[4], sh8[3]])
    result["tables"].append(table(
        "speed-up of the 9-coefficient path over brute force at equal resolution (64x128; "
        "ms per 1080p frame, brute force extrapolated from a slice; relative irradiance "
        "errors vs brute force over 1e4 normals)",
        ["map", "brute ms", "SH l_max=2 ms", "speed-up", "SH l_max=2 mean rel. err",
         "SH l_max=2 max rel. err", "SH l_max=8 mean rel. err"], speedup, readme=True))
    series = []
    for name in dict.fromkeys(r[0] for r in rows):
        for kind, style in (("SH", "o-"), ("brute", "s--")):
            sel = [r for r in rows if r[0] == name and r[1].startswith(kind) and r[3] > 0]
            series.append({"label": f"{name} {kind}", "style": style,
                           "x": [r[5] for r in sel], "y": [r[3] for r in sel]})
    result["plots"].append({"title": "SH l_max 1/2/4/8 (o) vs brute force 8x16…32x64 (s)",
                            "x_label": "ms per 1920x1080 frame",
                            "y_label": "mean relative irradiance error", "x_log": True,
                            "y_log": True, "series": series})

    if args.plot:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, ax = plt.subplots(figsize=(7, 5))
        for name in dict.fromkeys(r[0] for r in rows):
            sel = [r for r in rows if r[0] == name and r[3] > 0]
            sh = [r for r in sel if r[1].startswith("SH")]
            bf = [r for r in sel if r[1].startswith("brute")]
            line = ax.plot([r[5] for r in sh], [r[3] for r in sh], "o-", label=f"{name} SH")[0]
            ax.plot([r[5] for r in bf], [r[3] for r in bf], "s--", color=line.get_color(),
                    label=f"{name} brute")
        ax.set(xscale="log", yscale="log", xlabel="ms per 1920x1080 frame",
               ylabel="mean relative irradiance error",
               title="SH l_max 1/2/4/8 (o) vs brute force 8x16…64x128 (s)")
        ax.legend(fontsize=6)
        fig.tight_layout()
        fig.savefig(args.plot, dpi=120)
        print(f"\nplot written to {args.plot}")


if __name__ == "__main__":
    main()
