"""``torch-sh demo``: the built-in procedural sky and sphere scene, projected, convolved and
relit, written with a Blender-style G-buffer to relight again."""

from __future__ import annotations

import json
import math
from pathlib import Path

import torch

from .._atomic import write_text
from ._common import (
    _auto_exposure,
    _check_memory,
    _check_order,
    _check_sh_memory,
    _plan_outputs,
    _status,
    _timed,
)
from .maps import _accurate_irradiance, _relative_error

_PIXEL_BYTES = 1024      # generous per-pixel memory of the demo's shading (~300 B measured)


_DEMO_FILES = ("sky.exr", "sky.png", "irradiance.exr", "irradiance.png", "relit.exr",
               "relit.png", "gbuffer.exr", "camera.json")


#: The demo G-buffer's passes as Blender names them (--channels blender reads them).
_BLENDER_PASSES = {"normal": "Normal.X Normal.Y Normal.Z", "albedo": "DiffCol.R DiffCol.G "
                   "DiffCol.B", "specular": "GlossCol.R GlossCol.G GlossCol.B",
                   "material": "IndexMA.X", "roughness": "Roughness.X", "depth": "Depth.Z"}


def _write_blender_gbuffer(path, scene: dict, camera: dict) -> None:
    """A scene's G-buffer as a Blender (Cycles) multilayer EXR: view layer ``ViewLayer``,
    the passes of :data:`_BLENDER_PASSES` (z-depth along the camera's axis, 1e10 where
    nothing is hit, as Cycles writes it), so that ``--channels blender --camera`` reads it
    back."""
    from ..io import write_exr

    fwd = torch.tensor(camera["cam_to_world"], dtype=torch.float64)[:3, 2]
    eye = torch.tensor(camera["cam_to_world"], dtype=torch.float64)[:3, 3]
    depth = torch.einsum("bchw,c->bhw", scene["position"].double() - eye[:, None, None], fwd)
    fields = {**scene, "depth": torch.where(scene["mask"][:, 0], depth, 1e10)[:, None]}
    planes, names = [], []
    for field, passes in _BLENDER_PASSES.items():
        planes.append(fields[field][0].float())
        names += [f"ViewLayer.{n}" for n in passes.split()]
    write_exr(path, torch.cat(planes), names)


def cmd_demo(args) -> int:
    from .. import sh_basis
    from ..brdf import GGX, Phong
    from ..convolution import irradiance
    from ..io import write_exr, write_png
    from ..projection import project_latlong, render_latlong
    from ..scenes import procedural_sky, random_bandlimited, sphere_camera, sphere_scene
    from ..shading import DeferredShader, GBuffer

    H = args.env_height
    _check_order(args.l_max, "latlong", (3, H, 2 * H), "the procedural sky",
                 more="a larger --env-height")
    _check_sh_memory(args.l_max, H, f"--l-max {args.l_max} on a {2 * H}x{H} sky",
                     " or a smaller --env-height")
    _check_memory(args.width * args.height * _PIXEL_BYTES,
                  f"a {args.width}x{args.height} scene", "use a smaller --width/--height")
    out = Path(args.out)
    outputs = _plan_outputs([out / n for n in _DEMO_FILES], args.overwrite)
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
    for h in (32, 64, 128):
        back = project_latlong(render_latlong(c, h, 2 * h), 8)
        print(f"   {h:4d}x{2 * h:<4d} lat-long: max |c - P(R(c))| = {(back - c).abs().max():.2e}")

    # a sun ~4° wide at 3e3 × the sky: HDR, yet resolvable by l ≈ 8–12 highlights
    sky = procedural_sky(H, 2 * H, torch.float64, sun_intensity=3e3, sun_sharpness=400.0)
    print(f"\n3. Procedural HDR sky {H}x{2 * H}: sky ~{sky[:, : H // 3].median():.2f}, "
          f"sun peak {sky.max():.0f}")
    coeffs, t_proj = _timed(lambda: project_latlong(sky, args.l_max))
    print(f"   projected to l_max={args.l_max} in {t_proj:.1f} ms")
    E = _accurate_irradiance(sky, "latlong", H)  # what irradiance.exr/.png hold
    E_exact = render_latlong(irradiance(coeffs, 2), H, 2 * H)
    E_9 = render_latlong(irradiance(coeffs, 2, window="nonnegative"), H, 2 * H)
    print(f"   irradiance min/max: accurate {E.min():.3g}/{E.max():.3g}; R&H's 9 terms: "
          f"exact kernel {E_exact.min():.3g}/{E_exact.max():.3g} (the sun's negative ring), "
          f"nonnegative {E_9.min():.3g}/{E_9.max():.3g}, "
          f"{100 * _relative_error(E_9, E)[0]:.0f}% mean off the accurate map")

    scene = sphere_scene(args.height, args.width, torch.float32)
    camera = sphere_camera(args.height, args.width)
    gb = GBuffer(normal=scene["normal"], albedo=scene["albedo"], mask=scene["mask"],
                 specular=scene["specular"], view=scene["view"],
                 material=scene["material"])
    # plastic: a normalised Phong lobe; brushed metal: GGX with F0 = the specular colour.
    # The lighting is the map itself (an Environment): the planner picks per material SH,
    # split-sum or importance samples of a prefiltered chain to meet the tolerance.
    from ..environment import Environment

    env = Environment(sky.float())
    shader = DeferredShader(brdf={2: Phong(30.0), 3: GGX(0.5)})
    _status("planning the deferred shading (BRDF textures, prefiltered chains: seconds)")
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
    with outputs:  # everything computed: only now is anything written
        write_exr(out / "sky.exr", sky.float(), envmap="latlong")
        write_png(out / "sky.png", sky.float(), exposure=0.8)
        write_exr(out / "irradiance.exr", E.float(), envmap="latlong")
        write_png(out / "irradiance.png", (E / math.pi).float(), exposure=0.8)
        write_exr(out / "relit.exr", img[0])
        write_png(out / "relit.png", img[0], exposure=_auto_exposure(img[0]))
        _write_blender_gbuffer(out / "gbuffer.exr", scene, camera)
        write_text(out / "camera.json", json.dumps(camera, indent=1))
    print(f"\nWrote {', '.join(_DEMO_FILES)} to {out}/")
    print(f"Relight its G-buffer (Blender pass names) yourself: torch-sh relight "
          f"{out}/gbuffer.exr --channels blender --camera {out}/camera.json --envmap "
          f"{out}/sky.exr --material 2=phong:30 --material 3=ggx:0.5")
    return 0
