"""The ``torch-sh`` command line (also ``python -m torch_sh``).

Subcommands: ``demo`` (built-in sky and scene, no files needed), ``project MAP``,
``irradiance MAP``, ``relight GBUFFER... --envmap MAP...``, ``bench``. User mistakes
(missing file, wrong layout, mismatched channels) end with one line on stderr and exit
code 2, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import torch

__all__ = ["main"]


class UserError(Exception):
    """A mistake in the command's input: reported as one line, exit code 2."""


# ----------------------------------------------------------------------------- helpers
def _timed(fn, repeats: int = 3):
    """(result, median ms) of ``fn()`` over ``repeats`` runs."""
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return out, sorted(times)[len(times) // 2]


def _load_map(path: str, layout: str | None):
    from .io import load_envmap

    env = load_envmap(path, layout)
    return env.pixels.double(), env.layout


def _side_by_side(a, b):
    """Two ``(3, H, W)`` images next to each other (b resized to a's height)."""
    if b.shape[1:] != a.shape[1:]:
        b = torch.nn.functional.interpolate(b[None], size=a.shape[1:], mode="bilinear",
                                            align_corners=False)[0]
    return torch.cat([a, b], 2)


def _auto_exposure(img) -> float:
    """Exposure putting the median of the lit pixels at about 0.18 (mid grey)."""
    lum = img.mean(0)
    lit = lum[lum > 0]
    return 0.18 / max(float(lit.median()) if lit.numel() else 1.0, 1e-8)


# ----------------------------------------------------------------------------- demo
def cmd_demo(args) -> int:
    from . import sh_basis
    from .brdf import GGX, Phong
    from .convolution import irradiance
    from .io import write_exr, write_png
    from .projection import project_latlong, render_latlong
    from .scenes import procedural_sky, random_bandlimited, sphere_scene
    from .shading import DeferredShader, GBuffer

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(0)

    print("1. Real SH (no Condon-Shortley phase, z up) at a few directions:")
    dirs = torch.tensor([[0.0, 0, 1], [1, 0, 0], [0, 1, 0], [1, 1, 1]], dtype=torch.float64)
    Y = sh_basis(dirs, 2)
    names = ["Y00", "Y1-1", "Y10", "Y11", "Y2-2", "Y2-1", "Y20", "Y21", "Y22"]
    print("   dir        " + " ".join(f"{n:>7}" for n in names))
    for d, row in zip(dirs.tolist(), Y.tolist()):
        print(f"   {str([round(v) for v in d]):10} " + " ".join(f"{v:7.4f}" for v in row))

    print("\n2. Projection round trip of a band-limited environment (l_max = 8):")
    c = random_bandlimited(8)
    for H in (32, 64, 128):
        back = project_latlong(render_latlong(c, H, 2 * H), 8)
        print(f"   {H:4d}x{2 * H:<4d} lat-long: max |c - P(R(c))| = {(back - c).abs().max():.2e}")

    H = args.env_height
    # a sun ~4° wide at 3e3 × the sky: HDR, yet resolvable by l ≈ 8–12 highlights
    sky = procedural_sky(H, 2 * H, torch.float64, sun_intensity=3e3, sun_sharpness=400.0)
    print(f"\n3. Procedural HDR sky {H}x{2 * H}: sky ~{sky[:, : H // 3].median():.2f}, "
          f"sun peak {sky.max():.0f}")
    coeffs, t_proj = _timed(lambda: project_latlong(sky, args.l_max))
    print(f"   projected to l_max={args.l_max} in {t_proj:.1f} ms")
    E_exact = render_latlong(irradiance(coeffs, 2), H, 2 * H)
    E = render_latlong(irradiance(coeffs, 2, window="nonnegative"), H, 2 * H)
    print(f"   9-term irradiance min/max: exact {E_exact.min():.3g}/{E_exact.max():.3g} "
          f"(the sun's negative ring), nonnegative window {E.min():.3g}/{E.max():.3g}")
    write_exr(out / "sky.exr", sky.float(), envmap="latlong")
    write_png(out / "sky.png", sky.float(), exposure=0.8)
    write_exr(out / "irradiance.exr", E.float(), envmap="latlong")
    write_png(out / "irradiance.png", (E / math.pi).float(), exposure=0.8)

    scene = sphere_scene(args.height, args.width, torch.float32)
    gb = GBuffer(normal=scene["normal"], albedo=scene["albedo"], mask=scene["mask"],
                 specular=scene["specular"], view=scene["view"],
                 material=scene["material"])
    # plastic: a normalised Phong lobe; brushed metal: GGX with F0 = the specular colour.
    # The lighting is the map itself (an Environment): the planner picks per material SH,
    # split-sum or importance samples of a prefiltered chain to meet the tolerance.
    from .environment import Environment

    env = Environment(sky.float())
    shader = DeferredShader(brdf={2: Phong(30.0), 3: GGX(0.5)}, diffuse_l_max=2)
    plan, t_plan = _timed(lambda: shader.plan(gb, env), repeats=1)
    print(f"\n4. Deferred shading plan (BRDF textures, prefiltered chains and probes of "
          f"every method in {t_plan:.0f} ms):")
    print("   " + str(plan).replace("\n", "\n   "))
    img, t_shade = _timed(lambda: shader(gb, env, plan=plan))
    diffuse_only = DeferredShader(window="nonnegative")
    gb_d = GBuffer(normal=gb.normal, albedo=gb.albedo, mask=gb.mask)
    light = coeffs[None, :, :9].float()
    _, t_diffuse = _timed(lambda: diffuse_only(gb_d, light))
    print(f"   relight {args.width}x{args.height}: diffuse + specular {t_shade:.1f} ms, "
          f"diffuse only {t_diffuse:.1f} ms; work done: {shader.stats}")
    print(f"   output min {float(img.min()):.3g} (never negative), max {float(img.max()):.3g}")
    write_exr(out / "relit.exr", img[0])
    write_png(out / "relit.png", img[0], exposure=_auto_exposure(img[0]))
    print(f"\nWrote {', '.join(sorted(p.name for p in out.iterdir()))} to {out}/")
    return 0


# ----------------------------------------------------------------------------- project
def cmd_project(args) -> int:
    from .io import write_png
    from .projection import project_envmap, render_latlong

    pixels, layout = _load_map(args.map, args.layout)
    coeffs = project_envmap(pixels, layout, args.l_max)
    stem = Path(args.out) if args.out else Path(args.map).with_suffix("")
    torch.save({"coeffs": coeffs.float(), "l_max": args.l_max, "layout": layout,
                "source": str(args.map)}, f"{stem}.sh.pt")
    Path(f"{stem}.sh.json").write_text(json.dumps(
        {"l_max": args.l_max, "source": str(args.map), "layout": layout,
         "convention": "real orthonormal SH, no Condon-Shortley phase, z up, i = l(l+1)+m",
         "coeffs": [[round(v, 7) for v in ch] for ch in coeffs.tolist()]}, indent=1))
    H = 128 if layout != "latlong" else pixels.shape[-2]
    recon = render_latlong(coeffs, H, 2 * H).float()
    orig = pixels.float() if layout == "latlong" else recon
    write_png(f"{stem}.sh.png", _side_by_side(orig, recon), exposure=_auto_exposure(orig))
    print(f"{args.map}: {layout}, l_max={args.l_max}, L00 = "
          + ", ".join(f"{v:.4g}" for v in coeffs[:, 0].tolist())
          + f" -> {stem}.sh.pt, {stem}.sh.json, {stem}.sh.png")
    return 0


# ----------------------------------------------------------------------------- irradiance
def cmd_irradiance(args) -> int:
    from .convolution import irradiance
    from .io import write_exr, write_png
    from .projection import project_envmap, render_latlong

    pixels, layout = _load_map(args.map, args.layout)
    coeffs = project_envmap(pixels, layout, 2)
    E = render_latlong(irradiance(coeffs, 2, window=args.window), args.height, 2 * args.height)
    stem = Path(args.out) if args.out else Path(args.map).with_suffix("")
    write_exr(f"{stem}.irradiance.exr", E.float(), envmap="latlong")
    write_png(f"{stem}.irradiance.png", (E / math.pi).float(), exposure=_auto_exposure(E))
    print(f"{args.map}: irradiance {args.height}x{2 * args.height} -> "
          f"{stem}.irradiance.exr, {stem}.irradiance.png")
    return 0


# ----------------------------------------------------------------------------- relight
_GBUFFER_CHANNELS = {"normal": ("N.x", "N.y", "N.z"), "albedo": ("albedo.R", "albedo.G",
                                                                   "albedo.B"),
                     "specular": ("specular.R", "specular.G", "specular.B"),
                     "view": ("V.x", "V.y", "V.z")}
_GBUFFER_FIELDS = ("normal", "albedo", "mask", "specular", "roughness", "view")


def _parse_brdf(text: str | None):
    """``phong:EXPONENT``, ``blinn:EXPONENT`` or ``ggx:ROUGHNESS`` → a BRDF (None: diffuse)."""
    if text is None:
        return None
    from .brdf import GGX, BlinnPhong, Phong

    kinds = {"phong": Phong, "blinn": BlinnPhong, "ggx": GGX}
    name, _, value = text.partition(":")
    if name not in kinds or not value:
        raise UserError(f"--brdf must be one of {[k + ':VALUE' for k in kinds]}, got {text!r}")
    try:
        return kinds[name](float(value))
    except ValueError as e:
        raise UserError(f"--brdf {text}: {e}") from None


def _load_gbuffer(path: str):
    from .io import read_exr
    from .shading import GBuffer

    p = Path(path)
    if not p.is_file():
        raise UserError(f"{path}: no such file")
    if p.suffix == ".pt":
        data = torch.load(p, map_location="cpu", weights_only=True)
        if not isinstance(data, dict) or "normal" not in data:
            raise UserError(f"{path}: expected a dict of (1, C, H, W) tensors with 'normal'")
        data = {k: v if v.ndim == 4 else v[None] for k, v in data.items()}
    else:
        img = read_exr(p)
        idx = {n: i for i, n in enumerate(img.channels)}
        data = {}
        for field, chans in _GBUFFER_CHANNELS.items():
            missing = [c for c in chans if c not in idx]
            if missing and field == "normal":
                raise UserError(f"{path}: missing G-buffer channels {missing} "
                                f"(found {img.channels})")
            if not missing:
                data[field] = img.pixels[[idx[c] for c in chans]][None]
        if "roughness" in idx:
            data["roughness"] = img.pixels[[idx["roughness"]]][None]
    if "mask" not in data:
        data["mask"] = (data["normal"].abs().sum(1, keepdim=True) > 0)
    data["mask"] = data["mask"].bool()
    if "albedo" not in data:
        data["albedo"] = torch.full_like(data["normal"], 0.8)
    try:
        return GBuffer(**{k: v for k, v in data.items() if k in _GBUFFER_FIELDS})
    except (TypeError, ValueError) as e:
        raise UserError(f"{path}: {e}") from None


def _unique_stems(paths: list[str]) -> list[str]:
    """File stems, suffixed with their position where two inputs share one."""
    stems = [Path(p).stem for p in paths]
    return [f"{s}_{i}" if stems.count(s) > 1 else s for i, s in enumerate(stems)]


def cmd_relight(args) -> int:
    from tqdm import tqdm

    from .environment import Environment
    from .io import write_exr, write_png
    from .shading import DeferredShader

    # each map is an Environment: SH for rough lobes and diffuse, prefiltered chains for
    # sharp ones, as the shader's planner decides per material (built once per map)
    lightings = [Environment(*_load_map(m, args.layout)) for m in args.envmap]
    gbuffers = [_load_gbuffer(g) for g in args.gbuffer]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    g_names, m_names = _unique_stems(args.gbuffer), _unique_stems(args.envmap)
    brdf = _parse_brdf(args.brdf)
    shader = DeferredShader(brdf=brdf, l_max=args.l_max, diffuse_l_max=2,
                            tolerance=args.tolerance)
    if brdf is not None:
        for path, gb in zip(args.gbuffer, gbuffers):
            if gb.specular is None or gb.view is None:
                raise UserError(f"{path}: --brdf needs specular (specular.R/G/B) and view "
                                f"(V.x/V.y/V.z) channels")
    jobs = [(g, m) for g in range(len(gbuffers)) for m in range(len(lightings))]
    for gi, mi in tqdm(jobs, desc="relight", disable=len(jobs) < 4 or args.quiet):
        gb = gbuffers[gi]
        env = lightings[mi]
        if env.dtype != gb.normal.dtype:
            env = lightings[mi] = Environment(env.image.to(gb.normal.dtype), env.layout)
        for img in shader(gb, env):
            name = f"{g_names[gi]}__{m_names[mi]}"
            write_exr(out / f"{name}.exr", img)
            write_png(out / f"{name}.png", img, exposure=_auto_exposure(img))
    if not args.quiet:
        print(f"relit {len(gbuffers)} G-buffer(s) x {len(lightings)} map(s) into {out}/")
    return 0


# ----------------------------------------------------------------------------- bench
def cmd_bench(args) -> int:
    root = Path(args.dir) if args.dir else Path(__file__).resolve().parents[1] / "benchmarks"
    if not root.is_dir():
        raise UserError(f"benchmarks folder not found at {root} (run from a source checkout)")
    scripts = sorted(p for p in root.glob("*.py") if not p.name.startswith("_")
                     and p.stem != "report")
    if args.only:
        scripts = [p for p in scripts if p.stem in args.only]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if not scripts:
        raise UserError(f"no benchmark scripts to run in {root} (--only {args.only})")
    sections, failed = [], []
    for p in scripts:
        cmd = [sys.executable, str(p)] + (["--quick"] if args.quick else [])
        print(f"== {p.name}", flush=True)
        r = subprocess.run(cmd, cwd=root, capture_output=True, text=True)
        print(r.stdout[-4000:])
        if r.returncode != 0:
            failed.append(p.name)
            print(r.stderr[-2000:], file=sys.stderr)
        sections.append(f"## {p.stem}\n\n```\n{r.stdout.strip()}\n```\n")
    report = out / "REPORT.md"
    report.write_text("# torch_sh accuracy/time report\n\n" + "\n".join(sections))
    print(f"wrote {report}")
    if failed:
        raise UserError(f"benchmark(s) failed: {', '.join(failed)} (report written to {report})")
    return 0


# ----------------------------------------------------------------------------- main
def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="torch-sh", description="Real spherical harmonics for "
                                 "lighting: projection, irradiance, relighting.")
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("demo", help="run the built-in demo (procedural sky and scene)")
    p.add_argument("--out", default="out/demo", help="output folder (default out/demo)")
    p.add_argument("--l-max", type=int, default=12, help="SH order of the lighting")
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=192)
    p.add_argument("--env-height", type=int, default=256, help="sky map height (W = 2H)")
    p.set_defaults(fn=cmd_demo)

    p = sub.add_parser("project", help="project an environment map onto SH coefficients")
    p.add_argument("map")
    p.add_argument("--l-max", type=int, default=8)
    p.add_argument("--layout", choices=["latlong", "angular", "cube"], default=None)
    p.add_argument("--out", default=None, help="output stem (default: beside the map)")
    p.set_defaults(fn=cmd_project)

    p = sub.add_parser("irradiance", help="irradiance map of an environment map")
    p.add_argument("map")
    p.add_argument("--layout", choices=["latlong", "angular", "cube"], default=None)
    p.add_argument("--height", type=int, default=128)
    p.add_argument("--window", choices=["nonnegative"], default=None,
                   help="deringing kernel (default: exact clamped cosine)")
    p.add_argument("--out", default=None)
    p.set_defaults(fn=cmd_irradiance)

    p = sub.add_parser("relight", help="relight G-buffers (EXR or .pt) under environment maps")
    p.add_argument("gbuffer", nargs="+")
    p.add_argument("--envmap", nargs="+", required=True)
    p.add_argument("--layout", choices=["latlong", "angular", "cube"], default=None)
    p.add_argument("--brdf", default=None, help="glossy term where the G-buffer has specular "
                   "and view channels: phong:EXPONENT, blinn:EXPONENT or ggx:ROUGHNESS")
    p.add_argument("--tolerance", type=float, default=0.02,
                   help="predicted mean relative error allowed per material (default 0.02); "
                        "the planner picks SH, split-sum or importance samples to meet it")
    p.add_argument("--l-max", type=int, default=None,
                   help="cap of the SH orders the planner may pick (default 16)")
    p.add_argument("--out", default="out/relight")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(fn=cmd_relight)

    p = sub.add_parser("bench", help="run benchmarks/ and write the accuracy/time report")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--only", nargs="*", help="benchmark names, e.g. basis rotation")
    p.add_argument("--out", default="out/report")
    p.add_argument("--dir", default=None, help="folder of benchmark scripts (default: "
                   "the checkout's benchmarks/)")
    p.set_defaults(fn=cmd_bench)
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.fn(args)
    except UserError as e:
        print(f"torch-sh {args.command}: {e}", file=sys.stderr)
        return 2
    except (FileNotFoundError, ValueError) as e:  # raised by io/projection on bad input
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        print(f"torch-sh {args.command}: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
