"""Built-in procedural data: an HDR sky and a G-buffer of spheres on a floor.

They let the demo, the examples and the tests run on a fresh clone with no files.

Convention: library frame, z up; lat-long pixel (i, j) ↔ θ = π(i+½)/H, φ = 2π(j+½)/W;
radiance linear. G-buffer tensors are channels-first ``(1, C, H, W)``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .maps import latlong_directions

__all__ = ["sky_radiance", "procedural_sky", "sphere_scene", "sphere_camera",
           "random_bandlimited"]

SKY_SUN_DIR = (math.cos(math.radians(35)) * math.cos(math.radians(60)),
               math.cos(math.radians(35)) * math.sin(math.radians(60)),
               math.sin(math.radians(35)))


def sky_radiance(dirs: Tensor, sun_dir=SKY_SUN_DIR, sun_intensity: float = 2e4,
                 sun_sharpness: float = 4000.0) -> Tensor:
    """Radiance ``(*, 3)`` of a procedural sky at unit directions ``(*, 3)``.

    A blue sky brightening toward the horizon, a brown ground below it (z < 0, blended over
    a few degrees) and a sun: a von Mises–Fisher lobe ``I·exp(κ(ω·s − 1))`` (κ = 4000,
    about 1.3° wide) whose peak is ``sun_intensity`` — 10⁴…10⁵ × the sky, the HDR hard case.

    Example: the sun's centre (RGB ``2e4 · (1, 0.9, 0.75)`` plus the sky) and the ground
    straight down:

        >>> d = torch.tensor([SKY_SUN_DIR, (0.0, 0.0, -1.0)], dtype=torch.float64)
        >>> sky_radiance(d)
        tensor([[2.0000e+04, 1.8001e+04, 1.5001e+04],
                [1.8000e-01, 1.4000e-01, 1.0000e-01]], dtype=torch.float64)
    """
    z = dirs[..., 2:3]
    sky = torch.tensor([0.25, 0.45, 0.9], dtype=dirs.dtype, device=dirs.device)
    horizon = torch.tensor([0.8, 0.85, 0.9], dtype=dirs.dtype, device=dirs.device)
    ground = torch.tensor([0.18, 0.14, 0.1], dtype=dirs.dtype, device=dirs.device)
    t = z.clamp(0, 1) ** 0.5
    upper = horizon + (sky - horizon) * t
    blend = torch.sigmoid(z * 40)
    s = torch.tensor(sun_dir, dtype=dirs.dtype, device=dirs.device)
    s = s / s.norm()
    cos = (dirs * s).sum(-1, keepdim=True)
    sun = sun_intensity * torch.exp(sun_sharpness * (cos - 1)) * torch.tensor(
        [1.0, 0.9, 0.75], dtype=dirs.dtype, device=dirs.device)
    return blend * upper + (1 - blend) * ground + sun


def procedural_sky(H: int = 64, W: int = 128, dtype=torch.float32, **kwargs) -> Tensor:
    """The procedural sky as a lat-long map ``(3, H, W)`` (see :func:`sky_radiance`).

    Example: all radiance is positive; a 22°-pixel map misses the ~1° sun (peak 2·10⁴),
    so its brightest pixel, the sun's tail, is only 23:

        >>> sky = procedural_sky(8, 16, dtype=torch.float64)
        >>> sky.shape, bool((sky > 0).all()), round(float(sky.max()))
        (torch.Size([3, 8, 16]), True, 23)
    """
    if H < 1 or W != 2 * H:
        raise ValueError(f"a lat-long map needs W == 2H >= 2, got H={H}, W={W}")
    d = latlong_directions(H, W, torch.float64)
    return sky_radiance(d, **kwargs).permute(2, 0, 1).to(dtype).contiguous()


def random_bandlimited(l_max: int, channels: int = 3, seed: int = 0,
                       dtype=torch.float64) -> Tensor:
    """Random SH coefficients ``(channels, K)`` with a decaying spectrum (band l scaled by
    1/(1+l)) and a positive DC term — a band-limited test environment.

    Example: the same seed gives the same coefficients; ``c_00 ≥ 3`` in every channel:
        >>> c = random_bandlimited(2)
        >>> c.shape, bool(torch.equal(c, random_bandlimited(2))), bool((c[:, 0] >= 3).all())
        (torch.Size([3, 9]), True, True)
    """
    g = torch.Generator().manual_seed(seed)
    ls = torch.tensor([l for l in range(l_max + 1) for _ in range(2 * l + 1)],
                      dtype=torch.float64)
    c = torch.randn(channels, (l_max + 1) ** 2, generator=g, dtype=torch.float64) / (1 + ls)
    c[:, 0] = c[:, 0].abs() + 3.0
    return c.to(dtype)


# Materials of the demo scene: (albedo, specular colour, roughness) per material id.
MATERIALS = {
    0: ("floor", (0.45, 0.45, 0.45), (0.0, 0.0, 0.0), 1.0),
    1: ("matte", (0.75, 0.2, 0.15), (0.0, 0.0, 0.0), 1.0),
    2: ("plastic", (0.1, 0.25, 0.7), (0.04, 0.04, 0.04), 0.35),
    3: ("metal", (0.0, 0.0, 0.0), (1.0, 0.78, 0.34), 0.25),
}


def _sphere_camera_axes() -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Eye, right, up, forward (float64 ``(3,)``) of :func:`sphere_scene`'s camera."""
    f64 = torch.float64
    eye = torch.tensor([0.0, -6.0, 1.6], dtype=f64)
    fwd = torch.tensor([0.0, 0.0, 0.7], dtype=f64) - eye
    fwd = fwd / fwd.norm()
    right = torch.linalg.cross(fwd, torch.tensor([0.0, 0.0, 1.0], dtype=f64))
    right = right / right.norm()
    return eye, right, torch.linalg.cross(right, fwd), fwd


def sphere_camera(H: int = 96, W: int = 160) -> dict:
    """:func:`sphere_scene`'s pinhole camera as a camera dict of
    :func:`torch_sh.data.read_camera` (intrinsics in pixels, camera-to-world with OpenCV
    axes, z-depth), e.g. to write beside the scene's G-buffer for ``--camera``.

    Example: the camera sits at (0, −6, 1.6); the principal point is the image centre:
        >>> cam = sphere_camera(12, 20)
        >>> [row[3] for row in cam["cam_to_world"][:3]], cam["cx"], cam["cy"]
        ([0.0, -6.0, 1.6], 9.5, 5.5)
    """
    eye, right, up, fwd = _sphere_camera_axes()
    f = H / (2 * math.tan(math.radians(20)))      # 40° vertical field of view
    R = torch.stack([right, -up, fwd], 1)          # OpenCV: x right, y down, z forward
    M = torch.eye(4, dtype=torch.float64)
    M[:3, :3], M[:3, 3] = R, eye
    return {"fx": f, "fy": f, "cx": (W - 1) / 2, "cy": (H - 1) / 2, "depth": "z",
            "width": W, "height": H, "cam_to_world": M.tolist()}


def sphere_scene(H: int = 96, W: int = 160, dtype=torch.float32) -> dict[str, Tensor]:
    """A ray-cast G-buffer: matte, plastic and metal spheres on a round floor.

    Pinhole camera at (0, −6, 1.6) looking at (0, 0, 0.7), 40° vertical field of view, z up
    (:func:`sphere_camera`).
    Returns ``(1, C, H, W)`` tensors: ``normal`` (3, unit, analytic), ``albedo`` (3),
    ``specular`` (3), ``roughness`` (1), ``material`` (1, int64 ids of :data:`MATERIALS`),
    ``view`` (3, from the surface toward the eye), ``position`` (3) and ``mask`` (1, bool).

    Example (material −1 marks the background, where ``mask`` is False):
        >>> s = sphere_scene(12, 20)
        >>> sorted(s)
        ['albedo', 'mask', 'material', 'normal', 'position', 'roughness', 'specular', 'view']
        >>> s["normal"].shape, torch.unique(s["material"]).tolist()
        (torch.Size([1, 3, 12, 20]), [-1, 0, 1, 2, 3])
    """
    f64 = torch.float64
    eye, right, up, fwd = _sphere_camera_axes()
    tan = math.tan(math.radians(20))
    v = (1 - 2 * (torch.arange(H, dtype=f64) + 0.5) / H) * tan
    u = (2 * (torch.arange(W, dtype=f64) + 0.5) / W - 1) * tan * W / H
    ray = fwd + u[None, :, None] * right + v[:, None, None] * up
    ray = ray / ray.norm(dim=-1, keepdim=True)  # (H, W, 3)

    t_hit = torch.full((H, W), math.inf, dtype=f64)
    normal = torch.zeros(H, W, 3, dtype=f64)
    mat = torch.full((H, W), -1, dtype=torch.int64)
    # floor z = 0, a disk of radius 5
    t = -eye[2] / ray[..., 2]
    p = eye + t[..., None] * ray
    hit = (t > 0) & (p[..., :2].norm(dim=-1) < 5)
    t_hit = torch.where(hit, t, t_hit)
    normal[hit] = torch.tensor([0.0, 0.0, 1.0], dtype=f64)
    mat[hit] = 0
    for mid, cx in ((1, -1.9), (2, 0.0), (3, 1.9)):
        c = torch.tensor([cx, 0.0, 0.85], dtype=f64)
        oc = eye - c
        b = (ray * oc).sum(-1)
        disc = b * b - (oc @ oc - 0.85**2)
        t = -b - disc.clamp(min=0).sqrt()
        hit = (disc > 0) & (t > 0) & (t < t_hit)
        t_hit = torch.where(hit, t, t_hit)
        n = (eye + t[..., None] * ray - c) / 0.85
        normal[hit] = n[hit]
        mat[hit] = mid
    mask = mat >= 0
    position = torch.where(mask[..., None], eye + t_hit.nan_to_num(posinf=0)[..., None] * ray,
                           torch.zeros(()))
    albedo, spec, rough = (torch.zeros(H, W, 3, dtype=f64), torch.zeros(H, W, 3, dtype=f64),
                           torch.ones(H, W, 1, dtype=f64))
    for mid, (_, a, s, r) in MATERIALS.items():
        sel = mat == mid
        albedo[sel] = torch.tensor(a, dtype=f64)
        spec[sel] = torch.tensor(s, dtype=f64)
        rough[sel] = r
    view = torch.where(mask[..., None], -ray, torch.zeros(()))

    def chw(t):
        return t.permute(2, 0, 1)[None].to(dtype).contiguous()

    return {"normal": chw(normal), "albedo": chw(albedo), "specular": chw(spec),
            "roughness": chw(rough), "material": mat[None, None], "view": chw(view),
            "position": chw(position), "mask": mask[None, None]}
