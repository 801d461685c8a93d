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

Differentiability: isotropic (reduced) textures need no view-aligned tangent (undefined at
``ωo ∥ n``): the frame is the standard one of ``n`` and the texture is turned by the view's
azimuth inside the world rotation, from the unnormalised tangential part of the view
(:meth:`~torch_sh.brdf.BRDFTexture.sample_factors`). The Euler decomposition of the frame
uses two charts (the second for ``|n_z| > |n_y|``), so no angle is singular at ``n = ±z``.
Values and gradients w.r.t. normal and view are finite and right everywhere, ``view ∥
normal`` and ``normal = ±z`` included (float64 gradchecks in ``tests/test_glossy.py``).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .. import _fused
from .._cache import byte_lru_cache
from .._checks import check_float_tensor
from ..basis import normalize_dirs
from ..brdf.texture import _check_roughness
from ..rotation import rotate_about_z, rotation_matrices

__all__ = ["orthonormal_basis", "local_frames", "rotate_to_world", "specular_coefficients",
           "shade_specular"]

_PARALLEL_EPS = 1e-6  # |tangential part| below this (relative): the frame's x axis is free
#: Pixels per eager call of :func:`shade_specular` (its intermediates are ~3 kB a pixel at
#: l_max 8, so a 1080p frame in one piece took 5.7 GB); the fused kernel needs no chunks.
_CHUNK = 1 << 15


def orthonormal_basis(n: Tensor) -> tuple[Tensor, Tensor]:
    """Tangent and bitangent ``(*, 3)`` of unit normals ``(*, 3)``, Duff et al. 2017.

    "Building an Orthonormal Basis, Revisited" (JCGT 6(1)): with ``s = sign(n_z)`` (+1 at
    0), ``a = −1/(s + n_z)``, ``b = n_x n_y a``: ``t = (1 + s n_x² a, s b, −s n_x)``,
    ``b = (b, s + n_y² a, −n_y)``. No division by zero anywhere (``|s + n_z| ≥ 1``), so
    ``n = −z`` is an ordinary point; continuous on each hemisphere ``n_z > 0``, ``n_z < 0``.

    Example: ``(t, b, n)`` is a right-handed orthonormal frame (determinant 1), ``n = −z``
    included:

        >>> n = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [0.6, 0.0, 0.8]],
        ...                  dtype=torch.float64)
        >>> t, b = orthonormal_basis(n)
        >>> F = torch.stack([t, b, n], -2)  # (3, 3, 3), rows t, b, n
        >>> bool(torch.allclose(F @ F.mT, torch.eye(3, dtype=torch.float64))), torch.linalg.det(F)
        (True, tensor([1., 1., 1.], dtype=torch.float64))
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

    Example: in its frame the view has no y component and a positive x component:
        >>> n = torch.nn.functional.normalize(torch.randn(5, 3, dtype=torch.float64), dim=-1)
        >>> view = n + 0.3  # toward the eye, any length
        >>> F = local_frames(n, view)  # (5, 3, 3)
        >>> wo = (F @ view[..., None])[..., 0]  # the view in local coordinates
        >>> bool(wo[:, 1].abs().max() < 1e-12), bool((wo[:, 0] > 0).all())
        (True, True)
    """
    check_float_tensor(normal, "normal")
    n = normalize_dirs(normal)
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


@byte_lru_cache(16 << 20)  # (a constant of a compiled graph, not rebuilt at every call)
def _quarter_turns(l_max: int) -> tuple[tuple[Tensor, ...], tuple[Tensor, ...]]:
    """float64 band blocks of ``D(Rx(+90°))`` and ``D(Rx(−90°))``."""
    def rx(a):
        c, s = math.cos(a), math.sin(a)
        return torch.tensor([[1.0, 0, 0], [0, c, -s], [0, s, c]], dtype=torch.float64)

    plus = rotation_matrices(rx(math.pi / 2), l_max)
    minus = rotation_matrices(rx(-math.pi / 2), l_max)
    return tuple(plus), tuple(minus)


@byte_lru_cache(16 << 20)
def _block_table(L: int) -> Tensor:
    """``(2, Σ (2l+1)²)`` float64: the flattened bands of :func:`_quarter_turns` (plus,
    minus), as the fused kernel reads them."""
    plus, minus = _quarter_turns(L)
    return torch.stack([torch.cat([b.reshape(-1) for b in plus]),
                        torch.cat([b.reshape(-1) for b in minus])])


def _apply_blocks(x: Tensor, blocks, L: int) -> Tensor:
    """``x_l @ D_lᵀ`` per band, ``x`` ``(N, P, K)``: one GEMM per band, shared matrix."""
    out = []
    for l in range(L + 1):
        D = blocks[l].to(dtype=x.dtype, device=x.device)
        out.append(x[..., l * l:(l + 1) ** 2] @ D.T)
    return torch.cat(out, -1)


# Two charts of the Euler decomposition F^T = Rz(α) Ry(β) Rz(γ), singular where n = ±z
# (only α + γ is defined there, and autograd through α and γ separately gives wrong or NaN
# derivatives). Normals with |n_z| > |n_y| use the polar chart: F^T = Q R' with the
# constant Q = Rx(−90°), coordinates v' = Qᵀ v = (x, −z, y), in which n' is near the
# equator; so |n_xy| ≥ 1/√2 in the chart used and every angle is well conditioned.
def _polar(n: Tensor) -> Tensor:
    """``(N,)`` bool: the normal uses the polar chart (``|n_z| > |n_y|``)."""
    n = n.detach()
    return n[:, 2].abs() > n[:, 1].abs()


def _to_chart(v: Tensor, polar: Tensor) -> Tensor:
    """``v`` ``(N, 3)`` in each pixel's chart: ``Qᵀ v = (x, −z, y)`` where ``polar``."""
    return torch.where(polar[:, None], torch.stack([v[:, 0], -v[:, 2], v[:, 1]], -1), v)


def _from_chart(x: Tensor, polar: Tensor, L: int) -> Tensor:
    """``D(Q) x`` on the rows ``(N, P, K)`` of polar-chart pixels: chart → world."""
    if not bool(polar.any()):
        return x
    _, minus = _quarter_turns(L)
    if bool(polar.all()):
        return _apply_blocks(x, minus, L)
    idx = polar.nonzero().squeeze(1)
    return x.index_copy(0, idx, _apply_blocks(x.index_select(0, idx), minus, L))


def _euler(n: Tensor) -> tuple[Tensor, ...]:
    """``(cos α, sin α, cos β, sin β)`` of unit normals ``n`` ``(N, 3)`` (in their chart) and
    the standard tangent frame ``e1 = (cα cβ, sα cβ, −sβ)``, ``e2 = (−sα, cα, 0)`` (the first
    two columns of ``Rz(α) Ry(β)``). Finite for zero normals."""
    rho2 = n[:, 0] ** 2 + n[:, 1] ** 2
    ok = rho2 > 0
    rho = torch.where(ok, rho2, 1).sqrt()
    ca = torch.where(ok, n[:, 0] / rho, 1)
    sa = torch.where(ok, n[:, 1] / rho, 0)
    cb, sb = n[:, 2], torch.where(ok, rho, 0)
    e1 = torch.stack([ca * cb, sa * cb, -sb], -1)
    e2 = torch.stack([-sa, ca, torch.zeros_like(ca)], -1)
    return ca, sa, cb, sb, e1, e2


def _turn(x: Tensor, ca, sa, cb, sb, cg, sg, L: int) -> Tensor:
    """``D(Rz(α) Ry(β) Rz(γ)) x`` for ``x`` ``(N, P, K)``: ``Z(α) X₋ Z(β) X₊ Z(γ)`` with
    ``Ry(β) = Rx(−90°) Rz(β) Rx(90°)``; ``(cg, sg)`` may be unnormalised (rotate_about_z)."""
    plus, minus = _quarter_turns(L)
    x = rotate_about_z(x, cg, sg)
    x = _apply_blocks(x, plus, L)
    x = rotate_about_z(x, cb, sb)
    x = _apply_blocks(x, minus, L)
    return rotate_about_z(x, ca, sa)


def rotate_to_world(b_local: Tensor, F: Tensor) -> Tensor:
    """``D(Fᵀ) b`` for per-pixel frames ``F`` ``(N, 3, 3)`` (rows t, b, n), ``b`` ``(N, P, K)``.

    ``Fᵀ = Rz(α) Ry(β) Rz(γ)`` with (α, β) the spherical angles of ``n`` and γ the angle of
    ``t`` in the standard tangent frame of ``n``; ``Ry(β) = Rx(−90°) Rz(β) Rx(90°)``, so
    ``D(Fᵀ) = Z(α) X₋ Z(β) X₊ Z(γ)``: three O(K) turns about z and two GEMMs against
    constant quarter-turn blocks per band (Kautz, Sloan & Snyder 2002, §4) — no per-pixel
    Wigner matrix. Cosines and sines come from the frame itself (no trigonometry). Normals
    with ``|n_z| > |n_y|`` are decomposed in a second chart (``Fᵀ = Rx(−90°) R'``, one more
    constant GEMM), so that no angle is singular: values and gradients w.r.t. ``F`` are
    right everywhere, ``n = ±z`` included.

    Example: the SH of a point at local +z (the normal), turned to the world, are those of
    a point at ``n``:

        >>> from torch_sh.basis import sh_basis
        >>> n = torch.nn.functional.normalize(torch.randn(5, 3, dtype=torch.float64), dim=-1)
        >>> b_local = sh_basis(torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), 3)
        >>> b_world = rotate_to_world(b_local.expand(5, 1, 16), local_frames(n))  # (N, P, K)
        >>> bool(torch.allclose(b_world[:, 0], sh_basis(n, 3)))
        True
    """
    L = math.isqrt(b_local.shape[-1]) - 1
    if L == 0:
        return b_local
    polar = _polar(F[:, 2])
    n, t = _to_chart(F[:, 2], polar), _to_chart(F[:, 0], polar)
    ca, sa, cb, sb, e1, e2 = _euler(n)
    cg, sg = (t * e1).sum(-1), (t * e2).sum(-1)
    return _from_chart(_turn(b_local, ca, sa, cb, sb, cg, sg, L), polar, L)


def _check_order(texture, l_max: int | None) -> None:
    if l_max is not None and l_max > texture.l_max:
        raise ValueError(f"texture holds l_max={texture.l_max}, {l_max} requested")


def _specular_in_charts(texture, normal: Tensor, view: Tensor, roughness: Tensor | None,
                        tangent: Tensor | None, l_max: int | None
                        ) -> tuple[Tensor, Tensor, Tensor]:
    """BRDF vectors in each pixel's chart ``(N, P, K)``, the polar-chart mask ``(N,)`` and
    ``cos θo`` ``(N,)``: the world vectors are ``_from_chart`` of the first."""
    _check_order(texture, l_max)
    L = texture.l_max if l_max is None else l_max
    K = (L + 1) ** 2
    if not texture.reduced:
        F = local_frames(normal, view, tangent)
        wo = (F @ normalize_dirs(view)[..., None])[..., 0]
        cz = wo[..., 2].clamp(min=0)  # a view below the surface is clamped to the horizon
        wo = normalize_dirs(torch.cat([wo[..., :2], cz[..., None]], -1))
        b_local = texture.sample(wo, roughness)[..., :K]
        if L == 0:
            return b_local, torch.zeros_like(cz, dtype=torch.bool), cz
        polar = _polar(F[:, 2])
        n, t = _to_chart(F[:, 2], polar), _to_chart(F[:, 0], polar)
        ca, sa, cb, sb, e1, e2 = _euler(n)
        cg, sg = (t * e1).sum(-1), (t * e2).sum(-1)
        return _turn(b_local, ca, sa, cb, sb, cg, sg, L), polar, cz
    # Isotropic: the frame (e1, e2, n) of the chart and the texture turned by the view's
    # azimuth φo in it, folded into the first turn: Z(γ = φo) with (cos φo, sin φo) ∝ the
    # tangential part of the view, unnormalised (texture.sample_factors). No view-aligned
    # tangent: nothing is singular at ωo ∥ n, where the result is smooth.
    check_float_tensor(normal, "normal")
    n, v = normalize_dirs(normal), normalize_dirs(view)
    polar = _polar(n)
    n, v = _to_chart(n, polar), _to_chart(v, polar)
    ca, sa, cb, sb, e1, e2 = _euler(n)
    wx, wy, z = (v * e1).sum(-1), (v * e2).sum(-1), (v * n).sum(-1)
    cz = z.clamp(min=0)
    below = z < 0  # a view below the surface: the horizon direction at its azimuth
    w2 = wx * wx + wy * wy
    ok = w2 > 0
    rho = torch.where(ok, w2, 1).sqrt()
    wx = torch.where(below, torch.where(ok, wx / rho, 1), wx)
    wy = torch.where(below, torch.where(ok, wy / rho, 0), wy)
    A, cw, sw = texture.sample_factors(cz, wx, wy, roughness)
    A = A[..., :K]
    if L == 0:
        return A, torch.zeros_like(below), cz
    return _turn(A, ca, sa, cb, sb, cw, sw, L), polar, cz


def specular_coefficients(texture, normal: Tensor, view: Tensor, roughness: Tensor | None = None,
                          tangent: Tensor | None = None, l_max: int | None = None
                          ) -> tuple[Tensor, Tensor]:
    """World-frame BRDF SH vectors of glossy pixels: ``(N, P, K)`` and ``cos θo`` ``(N,)``.

    ``normal``, ``view`` (toward the eye), ``tangent`` ``(N, 3)``; ``roughness`` ``(N,)``.
    A view below the surface (``n·v < 0``, e.g. from interpolated or bump-mapped normals) is
    clamped to the horizon (``cos θo = 0``): the texture's grazing entry is used instead of
    a mirrored direction. ``l_max`` truncates the texture (the planner's per-material order).

    Reduced (isotropic) textures use no view-aligned tangent: the texture is turned by the
    view's azimuth inside the world rotation (:meth:`BRDFTexture.sample_factors`), so the
    result and its gradients w.r.t. ``normal`` and ``view`` are smooth and finite through
    ``view ∥ normal`` and at ``normal = ±z``. Full textures use the frame of
    :func:`local_frames` (``tangent``, else the view's tangential part, else Duff's basis);
    their gradients are finite everywhere, and the frame jumps where ``view ∥ normal``
    without a tangent (an anisotropic lobe's orientation is undefined there).

    Example: Lambert's vector is the clamped cosine about ``n`` at any view,
    ``b_lm = A_l/π · Y_lm(n)`` (:func:`torch_sh.convolution.clamped_cosine`):

        >>> from torch_sh import Lambert, BRDFTexture, clamped_cosine, sh_basis
        >>> from torch_sh.basis import band_index
        >>> tex = BRDFTexture(Lambert(), 2, resolution=4, dtype=torch.float64)
        >>> n = torch.nn.functional.normalize(torch.randn(5, 3, dtype=torch.float64), dim=-1)
        >>> b, cos_o = specular_coefficients(tex, n, n + 0.3)  # (N, P, K), (N,)
        >>> A = clamped_cosine(2)[band_index(2)] / math.pi
        >>> bool(torch.allclose(b[:, 0], A * sh_basis(n, 2)))
        True
    """
    b, polar, cz = _specular_in_charts(texture, normal, view, roughness, tangent, l_max)
    return _from_chart(b, polar, math.isqrt(b.shape[-1]) - 1), cz


def shade_specular(texture, brdf, normal: Tensor, view: Tensor, specular: Tensor,
                   lighting: Tensor, roughness: Tensor | None = None,
                   tangent: Tensor | None = None, l_max: int | None = None) -> Tensor:
    """Specular outgoing radiance of N glossy pixels under ``B_l`` lightings.

    ``normal``, ``view`` ``(N, 3)``; ``specular`` ``(N, C)`` colour (or F0 for GGX);
    ``lighting`` ``(B_l, C, K)`` world radiance SH; returns ``(B_l, N, C)``
    ``= Σ_p W_cp(specular) Σ_k b_world[p, k] L[c, k]`` with ``W`` from
    ``brdf.part_weights``. One rotation per pixel serves all ``B_l`` lightings; the polar
    chart's constant turn is applied to the lighting once instead of to every pixel.

    Example (the white furnace): a white Lambertian surface under uniform radiance 1
    (``c_00 = √(4π)``) reflects radiance 1 at any normal and view:

        >>> from torch_sh import Lambert, BRDFTexture
        >>> tex = BRDFTexture(Lambert(), 2, resolution=4, dtype=torch.float64)
        >>> L = torch.zeros(1, 3, 9, dtype=torch.float64)  # (B_l, C, K)
        >>> L[..., 0] = math.sqrt(4 * math.pi)
        >>> n = torch.nn.functional.normalize(torch.randn(5, 3, dtype=torch.float64), dim=-1)
        >>> white = torch.ones(5, 3, dtype=torch.float64)  # the specular colour
        >>> out = shade_specular(tex, Lambert(), n, n + 0.3, white, L)
        >>> out.shape, bool(torch.allclose(out, torch.ones_like(out)))
        (torch.Size([1, 5, 3]), True)
    """
    Bl, C, KL = lighting.shape
    L = min(texture.l_max if l_max is None else l_max, math.isqrt(KL) - 1)
    out = _shade_fused(texture, brdf, normal, view, specular, lighting, roughness, L)
    if out is not None:
        return out
    N = normal.shape[0] if isinstance(normal, Tensor) and normal.ndim == 2 else 0
    if N > _CHUNK:  # eager in pieces: its intermediates are O(N·P·K) several times over

        def rows(t, i):
            return t if t is None or t.ndim == 0 or t.shape[0] != N else t[i:i + _CHUNK]

        return torch.cat([_shade_eager(texture, brdf, normal[i:i + _CHUNK], view[i:i + _CHUNK],
                                       rows(specular, i), lighting, rows(roughness, i),
                                       rows(tangent, i), L)
                          for i in range(0, N, _CHUNK)], 1)
    return _shade_eager(texture, brdf, normal, view, specular, lighting, roughness, tangent, L)


def _shade_fused(texture, brdf, normal: Tensor, view: Tensor, specular: Tensor,
                 lighting: Tensor, roughness: Tensor | None, L: int) -> Tensor | None:
    """:func:`shade_specular` by the fused kernel (``csrc/glossy.cpp``) at order ``L``, or
    None where the eager path runs: full textures, anything requiring grad, other devices
    or dtypes, no extension (``TORCH_SH_NO_EXT=1``), shapes the eager path must judge."""
    ins = (normal, view, specular, lighting, roughness, texture.table)
    if not (texture.reduced and L <= texture.l_max
            and all(isinstance(t, Tensor) for t in (normal, view, specular, lighting))):
        return None
    if torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in ins):
        return None
    N, dt = normal.shape[0] if normal.ndim == 2 else -1, normal.dtype
    if (normal.shape != (N, 3) or view.shape != (N, 3) or lighting.ndim != 3
            or any(t.dtype != dt for t in (view, specular, lighting))
            or texture.table.device != normal.device
            or (roughness is None) != (texture.roughness_values is None)
            or (roughness is not None and (not isinstance(roughness, Tensor)
                                           or roughness.shape != (N,)
                                           or not roughness.dtype.is_floating_point))):
        return None
    if not _fused.usable(normal, "glossy"):
        return None
    Bl, C, _ = lighting.shape
    P = texture.parts
    w = brdf.part_weights(specular)
    if w.ndim != 3 or w.shape[0] != N or w.shape[1] not in (1, C) or w.shape[2] != P:
        return None
    tab = texture.table.to(dt)
    if texture.roughness_values is None:
        tab, rv, r = tab[:, :, None], normal.new_empty(0), normal.new_empty(0)
    else:
        _check_roughness(roughness, texture.roughness_values)
        rv, r = texture.roughness_values.to(dt), roughness.to(dt)
    return _fused.glossy(normal, view, r, w.expand(N, C, P), tab, rv,
                         lighting[..., :(L + 1) ** 2], _block_table(L))


def _shade_eager(texture, brdf, normal: Tensor, view: Tensor, specular: Tensor,
                 lighting: Tensor, roughness: Tensor | None, tangent: Tensor | None,
                 L: int) -> Tensor:
    """The eager (differentiable) body of :func:`shade_specular` at order ``L``."""
    Bl, C, _ = lighting.shape
    b, polar, _ = _specular_in_charts(texture, normal, view, roughness, tangent, L)
    N, P, K = b.shape  # only the bands both the texture and the lighting hold
    light = lighting[..., :K].reshape(Bl * C, K)
    if L > 0 and bool(polar.any()):
        plus, _ = _quarter_turns(L)  # L·D(Q) = (D(Q)ᵀ L)ᵀ, D(Q)ᵀ = D(Rx(+90°))
        light_q = _apply_blocks(light, plus, L)
        if bool(polar.all()):
            radiance = b.reshape(N * P, K) @ light_q.T
        else:
            radiance = b.reshape(N * P, K) @ light.T                          # (N·P, Bl·C)
            idx = polar.nonzero().squeeze(1)
            rq = b.index_select(0, idx).reshape(-1, K) @ light_q.T
            radiance = radiance.reshape(N, P, Bl * C).index_copy(
                0, idx, rq.reshape(-1, P, Bl * C))
    else:
        radiance = b.reshape(N * P, K) @ light.T
    radiance = radiance.reshape(N, P, Bl, C).permute(2, 0, 3, 1)                # (Bl, N, C, P)
    return (radiance * brdf.part_weights(specular)).sum(-1)
