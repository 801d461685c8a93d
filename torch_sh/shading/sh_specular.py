"""Glossy shading with BRDF SH textures: per-pixel frames and the specular term.

Method (Kautz, Sloan & Snyder 2002): for an outgoing direction ``ωo`` in the surface's
local frame (z = normal) an isotropic BRDF times the cosine, ``h(ωi) = f(ωi, ωo)
max(cos θi, 0)``, has SH coefficients ``b(ωo)`` (precomputed by
:class:`torch_sh.brdf.BRDFTexture`). Outgoing radiance under lighting ``L`` (world SH) is
``Lo = Σ_k L_k · (D(Fᵀ) b)_k`` — the BRDF vector turned from the local frame into the
world by the pixel's frame ``F``. We rotate the BRDF vector (P parts, usually 1 or 2)
rather than the lighting (C colour channels), which is cheaper and lets one rotation
serve any number of lightings.

Convention: ``F`` has rows ``(t, b, n)`` (tangent, bitangent, normal): ``v_local = F v``;
all vectors are in the lighting's frame (torch_sh's z-up frame).
"""

from __future__ import annotations

import math
from functools import lru_cache

import torch
from torch import Tensor

from .._checks import check_float_tensor
from ..rotation import rotate_about_z, rotation_matrices

__all__ = ["orthonormal_basis", "local_frames", "rotate_to_world", "specular_coefficients",
           "shade_specular"]

_PARALLEL_EPS = 1e-6  # |tangential part| below this (relative): the frame's x axis is free


def _unit(v: Tensor) -> Tensor:
    n2 = (v * v).sum(-1, keepdim=True)
    return v / torch.where(n2 > 0, n2, 1).sqrt()


def orthonormal_basis(n: Tensor) -> tuple[Tensor, Tensor]:
    """Tangent and bitangent ``(*, 3)`` of unit normals ``(*, 3)``, Duff et al. 2017.

    "Building an Orthonormal Basis, Revisited" (JCGT 6(1)): with ``s = sign(n_z)`` (+1 at
    0), ``a = −1/(s + n_z)``, ``b = n_x n_y a``: ``t = (1 + s n_x² a, s b, −s n_x)``,
    ``b = (b, s + n_y² a, −n_y)``. No division by zero anywhere (``|s + n_z| ≥ 1``), so
    ``n = −z`` is an ordinary point; continuous on each hemisphere ``n_z > 0``, ``n_z < 0``.
    """
    x, y, z = n.unbind(-1)
    s = torch.where(z >= 0, 1.0, -1.0).to(n.dtype)
    a = -1.0 / (s + z)
    b = x * y * a
    t = torch.stack([1 + s * x * x * a, s * b, -s * x], -1)
    bt = torch.stack([b, s + y * y * a, -y], -1)
    return t, bt


def local_frames(normal: Tensor, view: Tensor | None = None, tangent: Tensor | None = None
                 ) -> Tensor:
    """Per-pixel frames ``(N, 3, 3)`` with rows ``(t, b, n)``: ``v_local = F @ v``.

    ``n`` is the normalised ``normal`` ``(N, 3)``. The tangent ``t`` is, in order of
    preference: the part of ``tangent`` orthogonal to ``n``; else the part of ``view``
    orthogonal to ``n`` (so that ``ωo`` lies in the local xz-plane with positive x: the
    frame of the reduced 1-D isotropic BRDF texture); else, and wherever that part vanishes
    (``ωo ∥ n``, where an isotropic lobe is symmetric about ``n``), Duff et al.'s basis.
    ``b = n × t``. Finite for every input, including ``n = ±z`` and zero vectors.
    """
    check_float_tensor(normal, "normal")
    n = _unit(normal)
    t0, _ = orthonormal_basis(n)
    guide = tangent if tangent is not None else view
    if guide is not None:
        g = guide - (guide * n).sum(-1, keepdim=True) * n
        g2 = (g * g).sum(-1, keepdim=True)
        ok = g2 > (_PARALLEL_EPS**2) * (guide * guide).sum(-1, keepdim=True)
        t = torch.where(ok, g / torch.where(ok, g2, 1).sqrt(), t0)
    else:
        t = t0
    b = torch.linalg.cross(n, t)
    return torch.stack([t, b, n], -2)


@lru_cache(maxsize=16)
def _quarter_turns(l_max: int) -> tuple[tuple[Tensor, ...], tuple[Tensor, ...]]:
    """float64 band blocks of ``D(Rx(+90°))`` and ``D(Rx(−90°))``."""
    def rx(a):
        c, s = math.cos(a), math.sin(a)
        return torch.tensor([[1.0, 0, 0], [0, c, -s], [0, s, c]], dtype=torch.float64)

    plus = rotation_matrices(rx(math.pi / 2), l_max)
    minus = rotation_matrices(rx(-math.pi / 2), l_max)
    return tuple(plus), tuple(minus)


def _apply_blocks(x: Tensor, blocks, L: int) -> Tensor:
    """``x_l @ D_lᵀ`` per band, ``x`` ``(N, P, K)``: one GEMM per band, shared matrix."""
    out = []
    for l in range(L + 1):
        D = blocks[l].to(dtype=x.dtype, device=x.device)
        out.append(x[..., l * l:(l + 1) ** 2] @ D.T)
    return torch.cat(out, -1)


def rotate_to_world(b_local: Tensor, F: Tensor) -> Tensor:
    """``D(Fᵀ) b`` for per-pixel frames ``F`` ``(N, 3, 3)`` (rows t, b, n), ``b`` ``(N, P, K)``.

    ``Fᵀ = Rz(α) Ry(β) Rz(γ)`` with (α, β) the spherical angles of ``n`` and γ the angle of
    ``t`` in the standard tangent frame of ``n``; ``Ry(β) = Rx(−90°) Rz(β) Rx(90°)``, so
    ``D(Fᵀ) = Z(α) X₋ Z(β) X₊ Z(γ)``: three O(K) turns about z and two GEMMs against
    constant quarter-turn blocks per band (Kautz, Sloan & Snyder 2002, §4) — no per-pixel
    Wigner matrix. Cosines and sines come from the frame itself, so n = ±z is an ordinary
    point (α = 0 there).
    """
    L = int(round(b_local.shape[-1] ** 0.5)) - 1
    if L == 0:
        return b_local
    t, n = F[:, 0], F[:, 2]
    rho2 = n[:, 0] ** 2 + n[:, 1] ** 2
    pole = rho2 == 0
    rho = torch.where(pole, 1, rho2).sqrt()
    ca = torch.where(pole, 1, n[:, 0] / rho)
    sa = torch.where(pole, 0, n[:, 1] / rho)
    cb, sb = n[:, 2], torch.where(pole, 0, rho)
    e1 = torch.stack([ca * cb, sa * cb, -sb], -1)
    e2 = torch.stack([-sa, ca, torch.zeros_like(ca)], -1)
    cg, sg = (t * e1).sum(-1), (t * e2).sum(-1)
    plus, minus = _quarter_turns(L)
    x = rotate_about_z(b_local, cg, sg)
    x = _apply_blocks(x, plus, L)
    x = rotate_about_z(x, cb, sb)
    x = _apply_blocks(x, minus, L)
    return rotate_about_z(x, ca, sa)


def specular_coefficients(texture, normal: Tensor, view: Tensor, roughness: Tensor | None = None,
                          tangent: Tensor | None = None, l_max: int | None = None
                          ) -> tuple[Tensor, Tensor]:
    """World-frame BRDF SH vectors of glossy pixels: ``(N, P, K)`` and ``cos θo`` ``(N,)``.

    ``normal``, ``view`` (toward the eye), ``tangent`` ``(N, 3)``; ``roughness`` ``(N,)``.
    A view below the surface (``n·v < 0``, e.g. from interpolated or bump-mapped normals) is
    clamped to the horizon (``cos θo = 0``): the texture's grazing entry is used instead of
    a mirrored direction. ``l_max`` truncates the texture (the planner's per-material order).
    """
    if l_max is not None and l_max > texture.l_max:
        raise ValueError(f"texture holds l_max={texture.l_max}, {l_max} requested")
    F = local_frames(normal, view, tangent if not texture.reduced else None)
    wo = (F @ _unit(view)[..., None])[..., 0]
    cz = wo[..., 2].clamp(min=0)  # a view below the surface is clamped to the horizon
    if texture.reduced:  # the view-aligned frame: wo = (sin θo, 0, cos θo)
        wo = torch.stack([(1 - cz * cz).clamp(min=0).sqrt(), torch.zeros_like(cz), cz], -1)
    else:
        wo = _unit(torch.cat([wo[..., :2], cz[..., None]], -1))
    b_local = texture.sample(wo, roughness)
    if l_max is not None:
        b_local = b_local[..., : (l_max + 1) ** 2]
    return rotate_to_world(b_local, F), cz


def shade_specular(texture, brdf, normal: Tensor, view: Tensor, specular: Tensor,
                   lighting: Tensor, roughness: Tensor | None = None,
                   tangent: Tensor | None = None, l_max: int | None = None) -> Tensor:
    """Specular outgoing radiance of N glossy pixels under ``B_l`` lightings.

    ``normal``, ``view`` ``(N, 3)``; ``specular`` ``(N, C)`` colour (or F0 for GGX);
    ``lighting`` ``(B_l, C, K)`` world radiance SH; returns ``(B_l, N, C)``
    ``= Σ_p W_cp(specular) Σ_k b_world[p, k] L[c, k]`` with ``W`` from
    ``brdf.part_weights``. One rotation per pixel serves all ``B_l`` lightings.
    """
    Bl, C, KL = lighting.shape
    L = min(texture.l_max if l_max is None else l_max, math.isqrt(KL) - 1)
    b_world, _ = specular_coefficients(texture, normal, view, roughness, tangent, L)
    N, P, K = b_world.shape  # only the bands both the texture and the lighting hold
    radiance = b_world.reshape(N * P, K) @ lighting[..., :K].reshape(Bl * C, K).T  # (N·P, Bl·C)
    radiance = radiance.reshape(N, P, Bl, C).permute(2, 0, 3, 1)                  # (Bl, N, C, P)
    return (radiance * brdf.part_weights(specular)).sum(-1)
