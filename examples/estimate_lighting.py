"""Gradient-based lighting estimation through the differentiable shader.

1. Render the built-in sphere G-buffer under a known lighting (the procedural HDR sky,
   or a real map with --envmap), diffuse only.
2. Recover the 9 SH coefficients per colour by Adam through ``DeferredShader`` (in
   coordinates whitened by the normals' Gram matrix) and compare with the closed-form
   least-squares solution (the image is linear in the lighting).
3. Recover an unknown rotation of a known lighting: optimise an axis-angle vector through
   ``rotation_from_axis_angle`` (kornia) and ``rotate``.
4. Over a dataset (``--dataset N``): N views of the scene (turned G-buffers), each rendered
   under its own lighting and under one shared lighting, written as EXR files as a
   renderer would; :func:`torch_sh.jobs.estimate_lighting` fits them back per image and
   shared (the normal equations summed over images; under ``torchrun`` over ranks too),
   as ``torch-sh estimate`` does.

    python examples/estimate_lighting.py [--envmap MAP --layout angular] [--steps 300]
        [--dataset 4 --out DIR]
"""

from __future__ import annotations

import argparse
import math
import tempfile
from pathlib import Path

import torch

import torch_sh
from torch_sh.rotation import rotate, rotation_from_axis_angle
from torch_sh.scenes import procedural_sky, sphere_scene


def true_lighting(envmap: str | None, layout: str | None) -> torch.Tensor:
    if envmap:
        env = torch_sh.io.load_envmap(envmap, layout)
        pix, lay = env.pixels.double(), env.layout
        L = torch_sh.project_envmap(pix, lay, 2)
        return (L / L[:, 0].mean()).float()  # exposure-normalised
    # sun smoothed a little so that the l ≤ 2 lighting is not dominated by one lobe
    return torch_sh.project_latlong(procedural_sky(64, 128, torch.float64, sun_intensity=2e2,
                                                   sun_sharpness=50.0), 2).float()


def design_matrix(gb: torch_sh.GBuffer) -> torch.Tensor:
    """``X`` ``(P, 9)`` of the covered pixels: irradiance ``E = X @ L`` (``Â_l Y_k(n)``)."""
    n = gb.normal[0].permute(1, 2, 0)[gb.mask[0, 0]]
    A = torch_sh.clamped_cosine(2, dtype=torch.float32)
    band = torch.tensor([l for l in range(3) for _ in range(2 * l + 1)])
    return torch_sh.sh_basis(n, 2) * A[band]


def closed_form(gb: torch_sh.GBuffer, target: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    """Least squares per channel: image_c = (albedo_c/π) · X @ L_c."""
    mask = gb.mask[0, 0]
    out = []
    for c in range(3):
        a = gb.albedo[0, c][mask] / math.pi
        out.append(torch.linalg.lstsq(X * a[:, None], target[0, c][mask][:, None]).solution[:, 0])
    return torch.stack(out)[None]


def whitening(X: torch.Tensor) -> torch.Tensor:
    """``S = G^{-1/2}`` of the normals' Gram matrix ``G = XᵀX/P``.

    The visible normals cover about half the sphere, so the 9 coefficients are seen through
    a Gram matrix of condition ~3·10³: plain Adam crawls along its thin valleys. Optimising
    ``W`` with ``L = W S`` makes the problem isotropic (the target image is not used).
    """
    ev, V = torch.linalg.eigh(X.T @ X / X.shape[0])
    return V @ torch.diag(ev.rsqrt()) @ V.T


def dataset(root: Path, n: int, size: int, L_shared: torch.Tensor) -> list:
    """``root/gbuffers/view{i}.exr`` (the scene turned about z and tilted, as a camera
    circling it would see it in the scene's frame), ``root/own/view{i}.exr`` under lighting
    ``i`` and ``root/shared/view{i}.exr`` under ``L_shared``, rendered by the library's
    diffuse shader. Returns the per-image lightings ``(3, 9)``."""
    s = sphere_scene(size, int(size * 1.6))
    names = ["N.x", "N.y", "N.z", "albedo.R", "albedo.G", "albedo.B"]
    lights = []
    for d in ("gbuffers", "own", "shared"):
        (root / d).mkdir(parents=True, exist_ok=True)
    for i in range(n):
        R = rotation_from_axis_angle(torch.tensor([0.4 * math.sin(i), 0.0, 2 * math.pi * i / n]))
        normal = torch.einsum("ij,bjhw->bihw", R, s["normal"])
        torch_sh.io.write_exr(root / "gbuffers" / f"view{i}.exr",
                              torch.cat([normal[0], s["albedo"][0]]), names)
        L = torch_sh.scenes.random_bandlimited(2, seed=i).float()
        lights.append(L)
        for d, light in (("own", L), ("shared", L_shared)):
            img = torch_sh.shade_diffuse(normal, s["albedo"], light[None], s["mask"])
            torch_sh.io.write_exr(root / d / f"view{i}.exr", img[0])
    return lights


def estimate_dataset(root: Path, n: int, size: int, L_true: torch.Tensor) -> dict:
    """Section 4: fit the rendered dataset back, per image and shared."""
    from torch_sh.jobs import estimate_lighting

    lights = dataset(root, n, size, L_true[0])
    gbs = sorted((root / "gbuffers").glob("*.exr"))
    per = estimate_lighting(sorted((root / "own").glob("*.exr")), gbs, root / "fit_own")
    shared = estimate_lighting(sorted((root / "shared").glob("*.exr")), gbs,
                               root / "fit_shared", shared=True)
    err_per = max(float((per.fits[f"view{i}"] - L).abs().max() / L.abs().max())
                  for i, L in enumerate(lights))
    err_shared = float((shared.fits["shared"] - L_true[0]).abs().max() / L_true.abs().max())
    print(f"dataset of {n} views: per-image fits, max coefficient error / max |L| "
          f"{err_per:.2e}; one shared fit {err_shared:.2e} (files in {root})")
    print(f"   the same from the shell: torch-sh estimate {root}/shared --gbuffer "
          f"{root}/gbuffers --shared --out {root}/fit_shared/ --overwrite")
    return {"dataset_error_per_image": err_per, "dataset_error_shared": err_shared}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envmap", default=None)
    ap.add_argument("--layout", default=None, choices=["latlong", "angular", "cube"])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--size", type=int, default=64, help="image height (width = 1.6 h)")
    ap.add_argument("--dataset", type=int, default=4, help="views in section 4 (0: skip)")
    ap.add_argument("--out", default=None, help="folder of section 4's files (default: a "
                    "temporary folder)")
    args = ap.parse_args(argv)
    torch.manual_seed(0)

    s = sphere_scene(args.size, int(args.size * 1.6))
    gb = torch_sh.GBuffer(normal=s["normal"], albedo=s["albedo"], mask=s["mask"])
    shader = torch_sh.DeferredShader()
    plan = shader.plan(gb)
    L_true = true_lighting(args.envmap, args.layout)[None]            # (1, 3, 9)
    target = shader(gb, L_true, plan=plan)

    # 1. Adam through the shader, in whitened coordinates
    X = design_matrix(gb)
    S = whitening(X)
    W = torch.zeros_like(L_true, requires_grad=True)
    opt = torch.optim.Adam([W], lr=1.0)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, args.steps)
    for _ in range(args.steps):
        opt.zero_grad()
        loss = (shader(gb, W @ S, plan=plan) - target).square().mean()
        loss.backward()
        opt.step()
        sched.step()
    L = W.detach() @ S
    L_ls = closed_form(gb, target, X)
    scale = L_true.abs().max()
    err_adam = ((L - L_true).abs().max() / scale).item()
    err_ls = ((L_ls - L_true).abs().max() / scale).item()
    img_err = ((shader(gb, L, plan=plan) - target).abs().max() / target.max()).item()
    print(f"lighting (9 coeffs x 3): max coefficient error / max |L|: Adam {err_adam:.2e}, "
          f"least squares {err_ls:.2e}; image max error / max {img_err:.2e}")
    print("  (errors relative to the largest coefficient: the image is linear in the 27 "
          "coefficients, so Adam (whitened) and least squares both reach ~float32 rounding; "
          "the image error is the Adam fit re-rendered, relative to the target's max)")

    # 2. unknown rotation of a known lighting
    axis_true = torch.tensor([0.3, -0.5, 0.8])
    axis_true = axis_true / axis_true.norm() * 0.6
    target_rot = shader(gb, rotate(L_true, rotation_from_axis_angle(axis_true)), plan=plan)
    w = torch.full((3,), 1e-3, requires_grad=True)
    opt = torch.optim.Adam([w], lr=0.1)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, args.steps)
    for _ in range(args.steps):
        opt.zero_grad()
        pred = shader(gb, rotate(L_true, rotation_from_axis_angle(w)), plan=plan)
        loss = (pred - target_rot).square().mean()
        loss.backward()
        opt.step()
        sched.step()
    R_err = (rotation_from_axis_angle(w.detach()) - rotation_from_axis_angle(axis_true))
    rot_err = math.degrees(float(R_err.norm()) / math.sqrt(2))  # ≈ angle for small errors
    print(f"rotation: true axis-angle {axis_true.tolist()}, recovered "
          f"{[round(v, 4) for v in w.detach().tolist()]}, error ≈ {rot_err:.3f}°")
    print("  (the error is the angle between the recovered and the true rotation, "
          "|R_fit - R_true|_F / sqrt(2) for small angles)")
    result = {"coeff_error_adam": err_adam, "coeff_error_lstsq": err_ls,
              "image_error": img_err, "rotation_error_deg": rot_err}
    if args.dataset > 0:
        if args.out is None:
            with tempfile.TemporaryDirectory() as tmp:
                result.update(estimate_dataset(Path(tmp), args.dataset, args.size, L_true))
        else:
            result.update(estimate_dataset(Path(args.out), args.dataset, args.size, L_true))
    return result


if __name__ == "__main__":
    main()
