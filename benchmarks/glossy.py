"""Glossy shading: what accuracy costs in time, and does time follow the glossy pixels?

1. For each BRDF (Phong 2…200, GGX roughness 0.05…1) and real map: error of the SH
   shader vs brute-force integration (environment × BRDF × cos over every pixel of a
   64×128 version of the map) on 1000 random (normal, view) pairs, and ms per 1920×1080
   frame, as l_max grows; the order the planner picks (tolerance 1e-2) is marked with *.
   Frame time is measured on a 480×270 G-buffer of glossy pixels and scaled by the pixel
   count (×16), stated in the table.
2. A 480×270 sphere scene with x % of its covered pixels glossy, x ∈ {0, 10, 50, 100}:
   time must follow x, and the diffuse-only scene must cost within 10 % of
   ``shade_diffuse`` alone (same run).

    python benchmarks/glossy.py [--quick] [--plot out.png]
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import torch
from _timing import markdown_table, measure

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import torch_sh  # noqa: E402
from tests.oracle import sh_numpy as oracle  # noqa: E402
from torch_sh.brdf import GGX, BRDFTexture, Phong  # noqa: E402
from torch_sh.scenes import procedural_sky, sphere_scene  # noqa: E402
from torch_sh.shading.sh_specular import shade_specular  # noqa: E402

ENVMAPS = Path(os.environ.get("TORCH_SH_ENVMAPS",
                              Path(__file__).resolve().parents[2] / "shared" / "data" / "envmaps"))


def maps(quick: bool):
    """(name, lat-long 64×128 float64) of the real lat-long maps, or the procedural sky."""
    out = []
    files = ["grace_latlong.exr", "venice_sunset_1k.hdr", "studio_small_03_1k.hdr"]
    for f in files[: 1 if quick else None]:
        p = ENVMAPS / f
        if p.is_file():
            env = torch_sh.io.load_envmap(p, "latlong").pixels.double()
            env = torch.nn.functional.adaptive_avg_pool2d(env[None], (64, 128))[0]
            out.append((p.stem, env / env.mean()))
    if not out:
        print(f"real maps not found in {ENVMAPS}: using the procedural sky")
        out.append(("procedural_sky", procedural_sky(64, 128, torch.float64)))
    return out


def pairs(n: int):
    g = torch.Generator().manual_seed(0)
    nrm = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=torch.float64), dim=-1)
    v = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=torch.float64), dim=-1)
    v = torch.where((nrm * v).sum(-1, keepdim=True) < 0, -v, v)
    keep = (nrm * v).sum(-1) > 0.05  # views at least 3° above the surface
    return nrm[keep][: n // 2], v[keep][: n // 2]


def accuracy_table(quick: bool):
    lobes = [("Phong", 2.0), ("Phong", 20.0), ("Phong", 200.0), ("GGX", 0.05), ("GGX", 0.3),
             ("GGX", 1.0)]
    lmaxes = [2, 4, 8] if quick else [2, 4, 8, 12]
    if quick:
        lobes = lobes[1:2] + lobes[4:5]
    nrm, v = pairs(600 if quick else 2000)
    one = torch.ones(nrm.shape[0], 3, dtype=torch.float64)
    frame = torch_sh.scenes.sphere_scene(270, 480)
    fm = frame["mask"][0, 0]
    fn = frame["normal"][0].permute(1, 2, 0)[fm]
    fv = frame["view"][0].permute(1, 2, 0)[fm]
    fs = torch.ones(fn.shape[0], 3)
    scale = 1920 * 1080 / fn.shape[0]
    rows, curves, times = [], {}, {}
    for name, env in maps(quick):
        d = torch_sh.projection.latlong_directions(64, 128).reshape(-1, 3).numpy()
        w = torch_sh.projection.latlong_solid_angles(64, 128).reshape(-1).numpy()
        vals = env.reshape(3, -1).T.numpy()
        coeffs = torch_sh.project_latlong(env, max(lmaxes))
        for kind, p in lobes:
            brdf = Phong(p) if kind == "Phong" else GGX(p)
            ob = oracle.phong(p) if kind == "Phong" else oracle.ggx(p, 1.0)
            ref = torch.from_numpy(oracle.shade_bruteforce(d, vals, w, nrm.numpy(), v.numpy(), ob))
            tex = BRDFTexture(brdf, max(lmaxes), resolution=32, dtype=torch.float64)
            picked = min(tex.band_limit(1e-2), max(lmaxes))
            for L in lmaxes:
                out = shade_specular(tex, brdf, nrm, v, one, coeffs[None], l_max=L)[0]
                err = ((out - ref).abs().mean() / ref.abs().mean()).item()
                if (kind, p, L) not in times:  # time does not depend on the map
                    tex32 = tex.truncate(L).to(torch.float32)
                    light = coeffs[None, :, : (L + 1) ** 2].float()
                    with torch.no_grad():
                        times[kind, p, L] = measure(
                            lambda: shade_specular(tex32, brdf, fn, fv, fs, light), 3)[0]
                t = times[kind, p, L]
                mark = "*" if L == picked else ""
                rows.append([name, f"{kind} {p:g}", f"{L}{mark}", err, t * scale])
                curves.setdefault(f"{kind} {p:g} — {name}", []).append((t * scale, err))
    print(markdown_table(["map", "BRDF", "l_max (* planner)", "mean rel. error vs brute force",
                          "ms / 1080p frame (scaled from 480x270)"], rows))
    return curves


def split_table(quick: bool):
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
    print(f"\nshade_diffuse alone: {t_diffuse:.2f} ms (480x270, {covered.numel()} covered)")
    print(markdown_table(["glossy %", "glossy pixels", "ms", "IQR", "/ shade_diffuse"], rows))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--plot", default=str(Path(__file__).parent / "out" / "glossy.png"))
    args = ap.parse_args()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    curves = accuracy_table(args.quick)
    split_table(args.quick)
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    Path(args.plot).parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    maps_seen = sorted({k.split(" — ")[1] for k in curves})
    brdfs = list(dict.fromkeys(k.split(" — ")[0] for k in curves))
    for label, pts in curves.items():
        b, m = label.split(" — ")
        ax.loglog([p[0] for p in pts], [max(p[1], 1e-6) for p in pts],
                  ["o-", "s--", "^:"][maps_seen.index(m) % 3], color=f"C{brdfs.index(b)}",
                  label=b if m == maps_seen[0] else None)
    ax.text(0.02, 0.02, "maps: " + ", ".join(f"{['o', 's', '^'][i % 3]} {m}"
                                              for i, m in enumerate(maps_seen)),
            transform=ax.transAxes, fontsize=7)
    ax.set_xlabel("ms per 1080p frame")
    ax.set_ylabel("mean relative error vs brute force")
    ax.legend(fontsize=7)
    ax.set_title("glossy SH shading: error vs time")
    fig.tight_layout()
    fig.savefig(args.plot, dpi=120)
    print(f"plot: {args.plot}")


if __name__ == "__main__":
    main()
