"""Environment map → 9 SH coefficients → irradiance map, with the error of the 9-term
approximation against brute-force integration of the map (Ramamoorthi & Hanrahan 2001).

    python examples/envmap_to_irradiance.py [MAP --layout angular] [--out out/irradiance]
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import torch

import torch_sh
from torch_sh.io import write_exr, write_png
from torch_sh.projection import (
    angular_directions,
    angular_solid_angles,
    cube_directions,
    cube_solid_angles,
    latlong_directions,
    latlong_solid_angles,
)
from torch_sh.scenes import procedural_sky


def pixel_samples(pixels: torch.Tensor, layout: str):
    """Directions ``(P, 3)``, solid angles ``(P,)`` and radiance ``(P, 3)`` of every pixel."""
    if layout == "latlong":
        H, W = pixels.shape[-2:]
        d, w = latlong_directions(H, W), latlong_solid_angles(H, W)
        v = pixels.permute(1, 2, 0)
    elif layout == "angular":
        S = pixels.shape[-1]
        (d, _), w = angular_directions(S), angular_solid_angles(S)
        v = pixels.permute(1, 2, 0)
    else:
        S = pixels.shape[-1]
        d, w = cube_directions(S), cube_solid_angles(S)
        v = pixels.permute(0, 2, 3, 1)
    return d.reshape(-1, 3), w.reshape(-1), v.reshape(-1, 3).double()


def brute_force_irradiance(dirs, weights, values, normals: torch.Tensor) -> torch.Tensor:
    """``E(n) = Σ_pixels L(ω) max(n·ω, 0) dω``: ``(N, 3)`` for normals ``(N, 3)``."""
    keep = weights > 0
    dirs, Lw = dirs[keep], values[keep] * weights[keep, None]
    chunk = max(1, (1 << 24) // dirs.shape[0])  # (chunk × P) float64 ≤ 128 MiB
    return torch.cat([(n @ dirs.T).clamp(min=0) @ Lw for n in normals.split(chunk)])


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("map", nargs="?", default=None, help="default: the procedural sky")
    ap.add_argument("--layout", default=None, choices=["latlong", "angular", "cube"])
    ap.add_argument("--height", type=int, default=64, help="irradiance map height")
    ap.add_argument("--out", default="out/irradiance_example")
    args = ap.parse_args(argv)

    if args.map:
        env = torch_sh.io.load_envmap(args.map, args.layout)
        pixels, layout, name = env.pixels.double(), env.layout, Path(args.map).stem
    else:
        pixels = procedural_sky(64, 128, torch.float64, sun_intensity=2e2, sun_sharpness=50.0)
        layout, name = "latlong", "procedural_sky"
    L = torch_sh.project_envmap(pixels, layout, 8)                      # (3, 81)
    E = torch_sh.irradiance(L, 2)                                        # (3, 9)
    H = args.height
    E_map = torch_sh.render_latlong(E, H, 2 * H)
    normals = latlong_directions(H, 2 * H).reshape(-1, 3)
    E_ref = brute_force_irradiance(*pixel_samples(pixels, layout), normals)
    E_ref = E_ref.T.reshape(3, H, 2 * H)

    def rel_error(E_sh):
        return (E_sh - E_ref).abs() / E_ref.abs().clamp(min=1e-12)

    rel = rel_error(E_map)
    by_order = {l: rel_error(torch_sh.render_latlong(torch_sh.irradiance(L, l), H, 2 * H))
                for l in (4, 8)}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_exr(out / f"{name}_irradiance.exr", E_map.float(), envmap="latlong")
    write_png(out / f"{name}_irradiance.png", (E_map / math.pi).float(), exposure=1.0)
    print(f"{name}: 9-coefficient irradiance vs brute force over {normals.shape[0]} normals: "
          f"mean rel. error {rel.mean():.3%}, max {rel.max():.3%} -> {out}/")
    print(f"  = |E_9 - E| / E per normal and colour (E: brute-force sum over the map's pixels);"
          f" it peaks where E is small, on normals facing away from bright light; against the "
          f"mean E it is {((E_map - E_ref).abs().mean() / E_ref.mean()):.1%}")
    print("  with more bands it falls: " + ", ".join(
        f"l_max {l}: mean {r.mean():.2%}, max {r.max():.2%}" for l, r in by_order.items()))
    return {"mean_error": rel.mean().item(), "max_error": rel.max().item()}


if __name__ == "__main__":
    main()
