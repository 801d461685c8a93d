"""Batch relighting: one G-buffer under several environment maps and rotations at once.

The built-in sphere G-buffer is relit under the procedural sky turned to several
azimuths (``rotate`` with kornia-built rotations) plus any maps given with --envmap; all
lightings go through the shader as one batch ``(B_light, 3, 9)`` against a ``B = 1``
G-buffer, whose plan is computed once.

    python examples/relight_gbuffer.py [--envmap MAP ...] [--out out/relight_example]
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import torch

import torch_sh
from torch_sh.io import write_png
from torch_sh.rotation import rotate, rotation_from_axis_angle
from torch_sh.scenes import procedural_sky, sphere_scene


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envmap", nargs="*", default=[])
    ap.add_argument("--layout", default=None, choices=["latlong", "angular", "cube"])
    ap.add_argument("--rotations", type=int, default=4)
    ap.add_argument("--size", type=int, default=96)
    ap.add_argument("--out", default="out/relight_example")
    args = ap.parse_args(argv)

    s = sphere_scene(args.size, int(args.size * 1.6))
    gb = torch_sh.GBuffer(normal=s["normal"], albedo=s["albedo"], mask=s["mask"])
    sky = torch_sh.project_latlong(procedural_sky(64, 128, torch.float64), 2).float()
    angles = torch.arange(args.rotations) * (2 * math.pi / args.rotations)
    R = rotation_from_axis_angle(torch.stack([torch.zeros_like(angles), torch.zeros_like(angles),
                                              angles], -1))          # turns about +z
    lights = [rotate(sky, R)]                                          # (rotations, 3, 9)
    for m in args.envmap:
        env = torch_sh.io.load_envmap(m, args.layout)
        L = torch_sh.project_envmap(env.pixels.double(), env.layout, 2).float()
        lights.append((L / L[:, 0].mean())[None])
    lighting = torch.cat(lights)
    shader = torch_sh.DeferredShader(window="nonnegative")
    plan = shader.plan(gb)
    images = shader(gb, lighting, plan=plan)                           # (B_light, 3, H, W)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    strip = torch.cat(list(images), 2)
    write_png(out / "relit_strip.png", strip, exposure=0.5)
    print(f"{plan}\nrelit 1 G-buffer under {len(lighting)} lightings -> {out / 'relit_strip.png'}")
    print(f"  (the plan, made once for all {len(lighting)} lightings: {plan.pixels_shaded} of "
          f"{plan.pixels_total} pixels are covered by the mask and shaded, diffuse only; "
          "'gathered' counts those read from partly covered tiles)")
    return {"images": images, "plan": plan}


if __name__ == "__main__":
    main()
