"""Map geometry: the pixel grids of the lat-long, cube and angular layouts, their
pixel-centre directions and exact solid angles.

Convention (:doc:`/conventions`, section "Map layouts"): z up; pixel ``(i, j)`` is row
``i`` (down), column ``j`` (right), sampled at its centre.

* **Lat-long** ``(*, C, H, W)``: ``θ_i = π(i+½)/H`` from ``+z``, ``φ_j = 2π(j+½)/W`` from
  ``+x`` toward ``+y``; exact pixel solid angles ``(2π/W)(cos θ_top − cos θ_bottom)``.
* **Cube** ``(*, 6, C, S, S)``: faces ``+X, −X, +Y, −Y, +Z, −Z``; texel ``(i, j)`` (row,
  column) has ``a = 2(j+½)/S − 1`` (right) and ``b = 2(i+½)/S − 1`` (down) and the
  unnormalised direction ``+X: (1, a, −b)``, ``−X: (−1, −a, −b)``, ``+Y: (−a, 1, −b)``,
  ``−Y: (a, −1, −b)``, ``+Z: (b, a, 1)``, ``−Z: (−b, a, −1)`` (z up: rows go down, −z, on
  the side faces). Exact texel solid angle ``Σ± A(a, b)`` over the texel corners with
  ``A(a, b) = atan2(ab, sqrt(a² + b² + 1))``.
  This is the library's own orientation; a file's cube map (OpenEXR's y-up strip, as
  returned by :func:`torch_sh.io.load_envmap`) is a different one.
* **Angular** (Debevec light probe) ``(*, C, S, S)``: ``u = (j+½−S/2)/(S/2)``,
  ``v = (S/2−i−½)/(S/2)``, ``r = |(u, v)|``, ``θ = π r``, ``φ = atan2(v, u)``. The map's
  Jacobian is ``dω = π sin(πr)/r du dv`` (= ``π² sinc(r)``); each pixel's solid angle is
  that Jacobian integrated *exactly* over the pixel ∩ unit disk (Gauss–Legendre inside the
  disk; in polar form ``∫ (cos πr_in − cos πr_out) dφ``, split at the corners and at the
  disk's crossings, on the pixels the disk's edge cuts). They sum to 4π to ~1e-14. Pixels
  wholly outside the disk carry no light; an edge pixel whose centre lies outside gets its
  inside share of solid angle and the direction with ``θ = π min(r, 1)``.

The geometry is computed in float64 and cached per size (byte-bounded LRU caches,
:func:`torch_sh._cache.byte_lru_cache`, ``_CACHE_BYTES`` = 128 MiB each); the public
getters return new tensors in the asked dtype and device, internal paths (the projections
and renderers of :mod:`torch_sh.projection`) read the cached ones.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ._cache import byte_lru_cache
from ._numerics import gauss_legendre

__all__ = ["LAYOUTS", "latlong_directions", "latlong_solid_angles", "cube_directions",
           "cube_solid_angles", "angular_directions", "angular_solid_angles"]

#: The map layouts, by name.
LAYOUTS = ("latlong", "cube", "angular")
_CACHE_BYTES = 128 << 20     # each geometry cache holds at most 128 MiB
_F64 = torch.float64


def _check_size(n, name: str) -> int:
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"{name} must be a positive int, got {n!r}")
    return n


@byte_lru_cache(_CACHE_BYTES)
def _latlong_geometry(H: int, W: int) -> tuple[Tensor, Tensor]:
    i = torch.arange(H, dtype=_F64)
    theta = math.pi * (i + 0.5) / H
    edges = torch.cos(math.pi * torch.arange(H + 1, dtype=_F64) / H)
    w_row = (2 * math.pi / W) * (edges[:-1] - edges[1:])
    return theta, w_row


def latlong_directions(H: int, W: int, dtype=_F64, device=None) -> Tensor:
    """Pixel-centre directions ``(H, W, 3)``: ``θ = π(i+½)/H``, ``φ = 2π(j+½)/W``.

    Example: pixel (0, 0) of a 4×8 map is at θ = φ = π/8, so ``z = cos(π/8) = 0.9239``:
        >>> d = latlong_directions(4, 8)
        >>> d.shape, d[0, 0]
        (torch.Size([4, 8, 3]), tensor([0.3536, 0.1464, 0.9239], dtype=torch.float64))
    """
    H, W = _check_size(H, "H"), _check_size(W, "W")
    theta, _ = _latlong_geometry(H, W)
    phi = 2 * math.pi * (torch.arange(W, dtype=_F64) + 0.5) / W
    st = torch.sin(theta)[:, None]
    d = torch.stack(torch.broadcast_tensors(st * torch.cos(phi), st * torch.sin(phi),
                                            torch.cos(theta)[:, None]), -1)
    return d.to(dtype=dtype, device=device)


def latlong_solid_angles(H: int, W: int, dtype=_F64, device=None) -> Tensor:
    """Exact pixel solid angles ``(H, W)``: ``(2π/W)(cos(πi/H) − cos(π(i+1)/H))`` (a new
    tensor).

    Example: the pixels tile the sphere, 4π in all:
        >>> w = latlong_solid_angles(4, 8)
        >>> w.shape, round(float(w.sum() / math.pi), 12)
        (torch.Size([4, 8]), 4.0)
    """
    H, W = _check_size(H, "H"), _check_size(W, "W")
    return _latlong_geometry(H, W)[1].to(dtype=dtype, device=device)[:, None].repeat(1, W)


def _cube_face(f: int, a: Tensor, b: Tensor) -> Tensor:
    o = torch.ones_like(a)
    table = ((o, a, -b), (-o, -a, -b), (-a, o, -b), (a, -o, -b), (b, a, o), (-b, a, -o))
    return torch.stack(table[f], -1)


@byte_lru_cache(_CACHE_BYTES)
def _cube_geometry(S: int) -> tuple[Tensor, Tensor]:
    c = 2 * (torch.arange(S, dtype=_F64) + 0.5) / S - 1
    a, b = c[None, :].expand(S, S), c[:, None].expand(S, S)
    d = torch.stack([_cube_face(f, a, b) for f in range(6)])
    d = d / d.norm(dim=-1, keepdim=True)
    e = 2 * torch.arange(S + 1, dtype=_F64) / S - 1

    def A(x, y):
        return torch.atan2(x * y, torch.sqrt(x * x + y * y + 1))

    a0, a1, b0, b1 = e[None, :-1], e[None, 1:], e[:-1, None], e[1:, None]
    om = A(a0, b0) - A(a0, b1) - A(a1, b0) + A(a1, b1)
    return d, om.expand(6, S, S).contiguous()


def cube_directions(S: int, dtype=_F64, device=None) -> Tensor:
    """Unit texel-centre directions ``(6, S, S, 3)`` (orientation: module docstring); a copy.

    Example: face 4 is +Z, every texel on it points up:
        >>> d = cube_directions(2)
        >>> d.shape, bool((d[4, ..., 2] > 0).all()), bool((d[5, ..., 2] < 0).all())
        (torch.Size([6, 2, 2, 3]), True, True)
    """
    return _cube_geometry(_check_size(S, "S"))[0].to(dtype=dtype, device=device, copy=True)


def cube_solid_angles(S: int, dtype=_F64, device=None) -> Tensor:
    """Exact texel solid angles ``(6, S, S)``, ``Σ± atan2(ab, sqrt(a²+b²+1))`` at the corners;
    a copy.

    Example: the six faces tile the sphere, 4π in all:
        >>> w = cube_solid_angles(8)
        >>> w.shape, round(float(w.sum() / math.pi), 12)
        (torch.Size([6, 8, 8]), 4.0)
    """
    return _cube_geometry(_check_size(S, "S"))[1].to(dtype=dtype, device=device, copy=True)


def _gauss(n: int) -> tuple[Tensor, Tensor]:
    x, w = gauss_legendre(n)
    return torch.tensor(x), torch.tensor(w)


def _angular_interior(u0, v0, h: float, S: int) -> Tensor:
    """``∫∫ π² sinc(r) du dv`` over whole pixels ``[u0, u0+h] × [v0, v0+h]`` inside the disk.

    The integrand is entire in (u, v); the n-point tensor Gauss rule errs by about
    ``(π/S)^{2n}/(2n)!`` relative, and n is picked to make that < 1e-16.
    """
    n = 2
    while (math.pi / S) ** (2 * n) / math.factorial(2 * n) > 1e-16:
        n += 1
    x, w = _gauss(n)
    uu = u0[:, None] + 0.5 * h * (x + 1)
    vv = v0[:, None] + 0.5 * h * (x + 1)
    r = torch.sqrt(uu[:, :, None] ** 2 + vv[:, None, :] ** 2)
    g = math.pi ** 2 * torch.sinc(r)
    return (g * w[:, None] * w[None, :]).sum((1, 2)) * (0.5 * h) ** 2


def _angular_edge(u0, u1, v0, v1, n: int = 16) -> Tensor:
    """Solid angle of pixel ∩ unit disk for pixels the circle cuts, in polar form.

    ``ω = ∫ (cos π r_in(φ) − cos π min(r_out(φ), 1)) dφ`` (``∫ π sin(πr) dr = 1 − cos πr``)
    with ``r_in``, ``r_out`` where the ray at angle φ enters and leaves the pixel. The
    integrand is analytic between the corner angles and the circle's crossings of the
    pixel's edges, so Gauss–Legendre on each such segment converges spectrally.
    """
    P = u0.shape[0]
    uc, vc = 0.5 * (u0 + u1), 0.5 * (v0 + v1)
    ref = torch.atan2(vc, uc)

    def rel(x, y):
        a = torch.atan2(y, x) - ref[:, None]
        return torch.remainder(a + math.pi, 2 * math.pi) - math.pi

    cu = torch.stack([u0, u1, u1, u0], 1)
    cv = torch.stack([v0, v0, v1, v1], 1)
    corners = torch.where((cu == 0) & (cv == 0), torch.zeros_like(cu), rel(cu, cv))
    pts = [corners]
    for e, lo, hi, vertical in ((u0, v0, v1, True), (u1, v0, v1, True),
                                (v0, u0, u1, False), (v1, u0, u1, False)):
        s = torch.sqrt((1 - e * e).clamp(min=0))
        for t in (s, -s):
            ok = (e * e < 1) & (t >= lo) & (t <= hi)
            x, y = (e, t) if vertical else (t, e)
            r_ = rel(x[:, None], y[:, None])[:, 0]
            pts.append(torch.where(ok, r_, torch.zeros_like(e))[:, None])
    contains = (u0 < 0) & (u1 > 0) & (v0 < 0) & (v1 > 0)
    lo = torch.where(contains, -math.pi, corners.amin(1))
    hi = torch.where(contains, math.pi, corners.amax(1))
    br = torch.cat(pts + [lo[:, None], hi[:, None]], 1)
    br = torch.minimum(torch.maximum(br, lo[:, None]), hi[:, None]).sort(1).values
    x, w = _gauss(n)
    a, b = br[:, :-1, None], br[:, 1:, None]
    phi = ref[:, None, None] + a + 0.5 * (b - a) * (x + 1)         # (P, segments, n)
    dx, dy = torch.cos(phi), torch.sin(phi)
    tiny = 1e-300

    def slab(lo_, hi_, d):
        d = torch.where(d.abs() < tiny, torch.full_like(d, tiny), d)
        t1, t2 = lo_[:, None, None] / d, hi_[:, None, None] / d
        return torch.minimum(t1, t2), torch.maximum(t1, t2)

    tu0, tu1 = slab(u0, u1, dx)
    tv0, tv1 = slab(v0, v1, dy)
    t_in = torch.maximum(torch.maximum(tu0, tv0), torch.zeros_like(tu0))
    t_out = torch.minimum(tu1, tv1)
    val = torch.cos(math.pi * t_in.clamp(max=1)) - torch.cos(math.pi * t_out.clamp(max=1))
    val = torch.where(t_out > t_in, val, torch.zeros_like(val))
    return (val * w * 0.5 * (b - a)).reshape(P, -1).sum(1)


@byte_lru_cache(_CACHE_BYTES)
def _angular_geometry(S: int) -> tuple[Tensor, Tensor]:
    h = 2.0 / S
    c = (torch.arange(S, dtype=_F64) + 0.5 - S / 2) / (S / 2)
    u, v = c[None, :].expand(S, S), -c[:, None].expand(S, S)
    r = torch.sqrt(u * u + v * v)
    theta = math.pi * r.clamp(max=1)
    phi = torch.atan2(v, u)
    st = torch.sin(theta)
    d = torch.stack([st * torch.cos(phi), st * torch.sin(phi), torch.cos(theta)], -1)
    u0, v0 = (u - h / 2).reshape(-1), (v - h / 2).reshape(-1)
    u1, v1 = u0 + h, v0 + h
    near = torch.sqrt(torch.maximum(torch.maximum(u0, -u1), torch.zeros_like(u0)) ** 2
                      + torch.maximum(torch.maximum(v0, -v1), torch.zeros_like(v0)) ** 2)
    far = torch.sqrt(torch.maximum(u0 * u0, u1 * u1) + torch.maximum(v0 * v0, v1 * v1))
    om = torch.zeros(S * S, dtype=_F64)
    inside, edge = far <= 1, (near < 1) & (far > 1)
    om[inside] = _angular_interior(u0[inside], v0[inside], h, S)
    om[edge] = _angular_edge(u0[edge], u1[edge], v0[edge], v1[edge])
    return d, om.reshape(S, S)


def angular_directions(S: int, dtype=_F64, device=None) -> tuple[Tensor, Tensor]:
    """Angular-map pixel directions ``(S, S, 3)`` and ``mask (S, S)`` (True: carries light).

    ``θ = π min(r, 1)``, ``φ = atan2(v, u)`` at the pixel centre; the mask is
    ``solid angle > 0`` (the pixel meets the unit disk). New tensors.

    Example: 60 of an 8×8 probe's 64 pixels meet the disk (the 4 corners carry no light):
        >>> d, mask = angular_directions(8)
        >>> d.shape, mask.shape, int(mask.sum())
        (torch.Size([8, 8, 3]), torch.Size([8, 8]), 60)
    """
    d, om = _angular_geometry(_check_size(S, "S"))
    return d.to(dtype=dtype, device=device, copy=True), (om > 0).to(device)


def angular_solid_angles(S: int, dtype=_F64, device=None) -> Tensor:
    """Exact solid angles ``(S, S)`` of angular-map pixels (∫ π² sinc(r) du dv over pixel ∩
    disk; module docstring); 0 outside the disk; they sum to 4π. A copy.

    Example:
        >>> w = angular_solid_angles(8)
        >>> round(float(w.sum() / math.pi), 12), float(w[0, 0])  # 4π; a corner: no light
        (4.0, 0.0)
    """
    return _angular_geometry(_check_size(S, "S"))[1].to(dtype=dtype, device=device, copy=True)


@byte_lru_cache(_CACHE_BYTES)
def _pixel_geometry(layout: str, S: int) -> tuple[Tensor, Tensor, Tensor]:
    """Directions ``(P, 3)``, solid angles ``(P,)`` and flat pixel indices of the pixels
    with non-zero solid angle (cube: ``(6·S·S)``, face-major; angular: ``(S·S)``)."""
    if layout == "cube":
        d, om = _cube_geometry(S)
    else:
        d, om = _angular_geometry(S)
    d, om = d.reshape(-1, 3), om.reshape(-1)
    keep = torch.nonzero(om > 0)[:, 0]
    if keep.numel() == om.numel():      # every pixel (cube): views of the cached geometry
        return d, om, keep
    return d[keep], om[keep], keep
