"""Projection of environment maps and samples onto real SH, and reconstruction.

Convention (:doc:`/conventions`): real orthonormal SH without the Condon–Shortley phase, polar axis
``+z``, flat index ``i = l(l+1) + m`` in the order (l, m) = (0,0), (1,-1), (1,0), (1,1),
(2,-2), …; coefficients ``(*, C, K)``, ``K = (l_max+1)²``; radiance linear. Every
projection is the quadrature ``c_i = Σ_p f(p) Y_i(d_p) ω_p`` over pixels ``p`` with centre
direction ``d_p`` and solid angle ``ω_p``. The layouts and their geometry (pixel grids,
directions, exact solid angles) are :mod:`torch_sh.maps`'s; this module re-exports its
public names.

Algorithms and exactness
    ``project_latlong`` is the same quadrature sum computed separably: an FFT along each
    row (``torch.fft.rfft``, phase-shifted by the half-pixel ``e^{−iπm/W}``) gives the
    ``Σ_j f cos mφ_j`` and ``Σ_j f sin mφ_j`` of every ``m ≤ l_max`` (aliased modes folded
    exactly when ``W ≤ 2 l_max``), then a per-``m`` Legendre matmul over latitude with
    float64 tables ``w_i Λ_lm(θ_i)``. It equals the plain per-pixel sum up to rounding
    (tested at ~1e-13 in float64); no ``(H·W × K)`` table exists. Cube maps multiply by a
    cached float64 ``(P × K)`` table of ``ω_p Y(d_p)`` when it holds at most
    ``_TABLE_BUDGET`` elements, else by blocks of at most ``CHUNK_ELEMENTS`` computed per call.
    Angular maps fold the square's 8 reflections first (signed sums of each orbit's
    values, :func:`_folded_apply`) and multiply by a cached table of one pixel per orbit
    (⅛ of the ``(P × K)`` one; used while it fits its cache's ``max_bytes``, else blocks);
    equal to the per-pixel sum to ~1e-13 (tested).

Memory budget: scratch of at most ``_FFT_CHUNK`` input elements per FFT block (rows of
a lat-long map are transformed in blocks), cached pixel tables ≤ ``_TABLE_BUDGET`` float64
elements (32 MiB), per-call blocks ≤ ``CHUNK_ELEMENTS`` (16 MiB in float64). Every cache
is a byte-bounded LRU (:func:`torch_sh._cache.byte_lru_cache`, ``_CACHE_BYTES`` = 128 MiB
each; its ``max_bytes`` attribute is writable). A call whose estimated tables and scratch
exceed :data:`MEMORY_BUDGET` (2 GiB; e.g. a lat-long table at ``l_max = 1000``, or an
``lstsq`` Gram matrix at ``l_max = 200``) raises ValueError before allocating; raise the
budget with ``torch_sh.projection.MEMORY_BUDGET = 8 << 30`` when the memory is there.

Resolution: a map resolves bands up to about ``7/8 · min(H, W/2)`` (lat-long), ``3S/2``
(cube) and ``7S/16`` (angular): measured, the render → project round trip of a random
band-limited function keeps ~1e-2 error there and breaks down (≥ 5e-2) at ``min(H, W/2)``,
``7S/4`` and ``S/2``. Asking a map for more bands warns (the coefficients above are
aliased).

Dtypes (:mod:`torch_sh`): float16/bfloat16 maps are projected in float32 (lat-long) or
float64 (cube, angular, samples) and returned in the input dtype.

Cached geometry and tables are shared: the public getters (``*_directions``,
``*_solid_angles``) return copies, internal paths read the cached tensors.

HDR care: every reduction over pixels or samples accumulates in float64 and the result is
cast back to the input dtype. For lat-long maps the FFT runs in the input dtype (its
rounding error is ~eps·log₂W of the row's norm, pairwise-summation-like), the latitude
sum in float64; a sun 10⁵× the sky in float32 keeps the small coefficients to ~1e-5 of
their size (``precise=True``: the FFT in float64 too, ~3e-8; tested, figures in
:func:`project_latlong`).
"""

from __future__ import annotations

import math
import warnings

import torch
from torch import Tensor, nn

from ._cache import byte_lru_cache
from ._checks import (
    check_broadcast,
    check_choice,
    check_coeffs,
    check_dirs,
    check_finite,
    check_float_tensor,
    check_l_max,
    check_same_dtype,
    compute_dtype,
)
from ._numerics import CHUNK_ELEMENTS
from .basis import sh_basis
from .maps import (
    _CACHE_BYTES,
    LAYOUTS,
    _angular_geometry,
    _check_size,
    _cube_geometry,
    _gauss,
    _latlong_geometry,
    _pixel_geometry,
    angular_directions,
    angular_solid_angles,
    cube_directions,
    cube_solid_angles,
    latlong_directions,
    latlong_solid_angles,
)

__all__ = ["latlong_directions", "latlong_solid_angles", "cube_directions",
           "cube_solid_angles", "angular_directions", "angular_solid_angles",
           "project_latlong", "project_cubemap", "project_angular", "project_envmap",
           "project_samples", "resolved_l_max",
           "project_function", "render_latlong", "render_cubemap", "render_angular",
           "Projector", "MEMORY_BUDGET"]

_TABLE_BUDGET = 1 << 22      # cached (P, K) float64 tables: at most 32 MiB
_FFT_CHUNK = 1 << 24         # input elements per rfft block (64 MiB of float32)
#: Largest estimated table + scratch memory (bytes) of one projection call; above it the
#: call raises ValueError before allocating. Writable: ``projection.MEMORY_BUDGET = 8 << 30``.
MEMORY_BUDGET = 2 << 30
_F64 = torch.float64


def _cast(t: Tensor, like: Tensor) -> Tensor:
    """``t`` in ``like``'s dtype and device; no copy when they match (read-only use)."""
    return t.to(dtype=like.dtype, device=like.device)


def _check_budget(nbytes: float, what: str, way_out: str) -> None:
    if nbytes > MEMORY_BUDGET:
        raise ValueError(f"{what} needs about {nbytes / 2**30:.3g} GiB, over the "
                         f"{MEMORY_BUDGET / 2**30:.3g} GiB budget: {way_out}, or raise "
                         f"torch_sh.projection.MEMORY_BUDGET (bytes, now {MEMORY_BUDGET})")


def resolved_l_max(layout: str, shape) -> int:
    """The highest band a map of ``layout`` and trailing shape ``(H, W)`` (lat-long) or
    ``(S, S)`` (cube face, angular) resolves: ``7/8 · min(H, W/2)`` lat-long, ``3S/2``
    cube, ``7S/16`` angular (measured: beyond it the render → project round trip error
    passes 1e-2). Higher orders warn in the projections.

    Example:
        >>> resolved_l_max("latlong", (64, 128)), resolved_l_max("cube", (16, 16))
        (56, 24)
    """
    check_choice(layout, LAYOUTS, "layout")
    H, W = int(shape[-2]), int(shape[-1])
    if layout == "latlong":
        return 7 * min(H, W // 2) // 8
    return 3 * H // 2 if layout == "cube" else 7 * H // 16


def _warn_resolution(l_max: int, l_res: int, what: str, stacklevel: int = 3) -> None:
    if l_max > l_res:
        warnings.warn(f"l_max = {l_max} exceeds l = {l_res}, the highest band {what} "
                      f"resolves (module docstring); the coefficients above it are aliased: "
                      f"use a larger map or l_max <= {l_res}", stacklevel=stacklevel)


def _latlong_bytes(H: int, L: int, N: int) -> int:
    """Estimated peak bytes of the lat-long tables (basis, Legendre table and its weighted
    copy, 3·H·(L+1)² float64) and the per-m results (4·N·(L+1)²)."""
    return 8 * (L + 1) ** 2 * (3 * H + 4 * N)


# ============================================================================ tables
@byte_lru_cache(_CACHE_BYTES)
def _latlong_tables(H: int, W: int, l_max: int):
    """float64 tables of the separable lat-long transform.

    ``leg (L+1, H, L+1)``: ``leg[m, i, l] = Λ_lm(θ_i)`` for ``l ≥ m`` (0 otherwise), the
    θ-part of ``Y_l±m = Λ_lm(θ)·(cos mφ, sin mφ)`` taken from :func:`sh_basis` at φ = 0;
    ``w (H,)`` the row solid angles; ``mode``, ``conj`` fold modes ``m ≥ W/2`` onto the
    rfft output; ``cs``, ``sn`` the half-pixel phase ``cos, sin(πm/W)``; ``gather (K,)``
    maps the ``(cos | sin, m, l)`` results to flat SH order.
    """
    L = l_max
    theta, w = _latlong_geometry(H, W)
    dirs = torch.stack([torch.sin(theta), torch.zeros_like(theta), torch.cos(theta)], -1)
    Y = sh_basis(dirs, L)                                            # (H, K) float64
    leg = torch.zeros(L + 1, H, L + 1, dtype=_F64)
    for m in range(L + 1):
        ls = torch.arange(m, L + 1)
        leg[m, :, m:] = Y[:, ls * (ls + 1) + m]
    del Y
    ms = torch.arange(L + 1)
    k = ms % W
    conj = k > W // 2
    mode = torch.where(conj, W - k, k)
    cs = torch.cos(math.pi * ms.double() / W)
    sn = torch.sin(math.pi * ms.double() / W)
    i = torch.arange((L + 1) ** 2)
    l = torch.sqrt(i.to(_F64)).floor().long()                        # flat index → (l, m)
    m = i - l * (l + 1)
    gather = (m.abs() + (L + 1) * (m < 0)) * (L + 1) + l
    return leg, w, mode, conj, cs, sn, gather



@byte_lru_cache(_CACHE_BYTES)
def _pixel_table(layout: str, S: int, l_max: int) -> Tensor | None:
    """Cached float64 ``(P, K)`` table ``ω_p Y(d_p)``, or None above ``_TABLE_BUDGET``."""
    d, om, _ = _pixel_geometry(layout, S)
    if d.shape[0] * (l_max + 1) ** 2 > _TABLE_BUDGET:
        return None
    return sh_basis(d, l_max) * om[:, None]


@byte_lru_cache(_CACHE_BYTES)
def _angular_fold_geometry(S: int) -> tuple[Tensor, Tensor, Tensor]:
    """The angular map's symmetry (the 8 reflections of the square, D4) folded away.

    ``T``: the pixels with ``u ≥ v ≥ 0`` and non-zero solid angle, one per orbit. Returns
    ``idx (8, n_T)``, the flat indices of the images ``q, σ_u q, σ_v q, σ_uσ_v q`` and of
    the same four of ``τq`` (σ_u: u → −u, σ_v: v → −v, τ: u ↔ v); ``d (n_T, 3)``, the
    directions of ``q``; ``w (n_T,)``, ``ω_q / |stabiliser of q|`` (1, ½ on the diagonal
    or an axis, ⅛ at the centre: exact), so that ``Σ_T w Σ_g = Σ_all``."""
    d, om = _angular_geometry(S)
    i = torch.arange(S)[:, None].expand(S, S)
    j = torch.arange(S)[None, :].expand(S, S)
    a, b = 2 * j - (S - 1), (S - 1) - 2 * i                  # ∝ u and v, exact integers
    keep = ((a >= b) & (b >= 0) & (om > 0)).reshape(-1).nonzero()[:, 0]
    i, j, a, b = (t.reshape(-1)[keep] for t in (i, j, a, b))
    stab = torch.where((a == b) | (b == 0), 2, 1) * torch.where((a == 0) & (b == 0), 4, 1)
    r = S - 1
    it, jt = r - j, r - i                                     # τq
    idx = torch.stack([i * S + j, i * S + (r - j), (r - i) * S + j, (r - i) * S + (r - j),
                       it * S + jt, it * S + (r - jt), (r - it) * S + jt,
                       (r - it) * S + (r - jt)])
    return idx, d.reshape(-1, 3)[keep], om.reshape(-1)[keep] / stab.to(_F64)


def _fold_columns(l_max: int) -> tuple[Tensor, ...]:
    """Flat SH columns by their behaviour under D4: ``m ≡ 0 (mod 4)`` cos and sin (m > 0),
    ``m ≡ 2`` cos and sin, odd ``m`` cos and their sin partners ``(l, −m)``, the sign
    ``β = ±1`` of odd ``m`` (``i^m = iβ``), and the inverse of their concatenation."""
    cols: dict = {k: [] for k in ("0c", "0s", "2c", "2s", "oc", "os")}
    sign = []
    for l in range(l_max + 1):
        for m in range(l + 1):
            c, s = l * (l + 1) + m, l * (l + 1) - m
            if m % 2:
                cols["oc"].append(c)
                cols["os"].append(s)
                sign.append(1.0 if m % 4 == 1 else -1.0)
            else:
                cols[f"{m % 4}c"].append(c)
                if m:
                    cols[f"{m % 4}s"].append(s)
    order = torch.tensor([k for v in cols.values() for k in v])
    return (*(torch.tensor(v, dtype=torch.long) for v in cols.values()),
            torch.tensor(sign, dtype=_F64), torch.argsort(order))


#: ``_FOLD @ (f1, f2, f3, f4, g1, g2, g3, g4)``, the eight signed sums of an orbit's values
#: (``f`` at ``q, σ_u q, σ_v q, σ_uσ_v q``, ``g`` at the same images of ``τq``) that the
#: column groups of :func:`_fold_columns` take, in their order: ``m ≡ 0`` cos, sin,
#: ``m ≡ 2`` cos, sin (one each); odd cos (at q, with ``τq``'s sin sum: ``f1 − f2 + f3 −
#: f4``, ``g1 + g2 − g3 − g4``), odd sin (``f1 + f2 − f3 − f4``, ``g1 − g2 + g3 − g4``).
_FOLD = ((1, 1, 1, 1, 1, 1, 1, 1), (1, -1, -1, 1, -1, 1, 1, -1),
         (1, 1, 1, 1, -1, -1, -1, -1), (1, -1, -1, 1, 1, -1, -1, 1),
         (1, -1, 1, -1, 0, 0, 0, 0), (0, 0, 0, 0, 1, 1, -1, -1),
         (1, 1, -1, -1, 0, 0, 0, 0), (0, 0, 0, 0, 1, -1, 1, -1))


@byte_lru_cache(_CACHE_BYTES)
def _angular_folded(S: int, l_max: int):
    """Cached D4-folded table of an angular map: ``idx (8 n_T,)`` (the images of
    :func:`_angular_fold_geometry`, flattened), the float64 blocks ``(ω Y / |stab|)ᵀ``
    ``(k, n_T)`` of the column groups of :func:`_fold_columns`, the odd signs ``(k_odd,
    1)``, the inverse column order and :data:`_FOLD`; None when the blocks exceed the
    cache's ``max_bytes``."""
    idx, d, w = _angular_fold_geometry(S)
    if 8 * d.shape[0] * (l_max + 1) ** 2 > _angular_folded.max_bytes:
        return None
    *groups, sign, inv = _fold_columns(l_max)
    Y = (sh_basis(d, l_max) * w[:, None]).T
    return (idx.reshape(-1), tuple(Y[g].contiguous() for g in groups), sign[:, None], inv,
            torch.tensor(_FOLD, dtype=_F64))


def _folded_apply(vals: Tensor, folded) -> Tensor:
    """``vals (N, S·S)`` → ``(N, K)`` float64 ``Σ_p vals ω_p Y(d_p)`` from the D4 orbits.

    Under σ_u ``(C_m, S_m) → (−1)^m (C_m, −S_m)``, under σ_v ``S_m → −S_m``, under τ
    ``C_m + iS_m → i^m (C_m − iS_m)``: each cos / sin column takes one signed sum of the
    orbit's eight values (even m), or two, against its own and its partner's column (odd
    m, ``i^m = iβ``): :data:`_FOLD`."""
    idx, tabs, sign, inv, fold = (x if isinstance(x, tuple) else x.to(vals.device)
                                  for x in folded)
    N = vals.shape[0]
    f = torch.index_select(vals, 1, idx).to(_F64).reshape(N, 8, -1)
    V = torch.matmul(fold, f)                                         # (N, 8, n_T)
    t = [x.to(vals.device) for x in tabs]
    even = [t[r] @ V[:, r].T for r in range(4)]                       # (k, N) each
    a = (t[4] @ V[:, 4:6].reshape(2 * N, -1).T).reshape(-1, N, 2)     # odd cos block
    b = (t[5] @ V[:, 6:8].reshape(2 * N, -1).T).reshape(-1, N, 2)     # odd sin block
    odd = [a[..., 0] + sign * b[..., 1], b[..., 0] + sign * a[..., 1]]
    return torch.cat(even + odd, 0)[inv].T


# ============================================================================ projection
def _check_map(env, name: str, trailing: int) -> Tensor:
    check_float_tensor(env, name)
    if env.ndim < trailing:
        raise ValueError(f"{name} must have at least {trailing} dims, got {tuple(env.shape)}")
    if 0 in env.shape[-2:]:
        raise ValueError(f"{name} must have at least one pixel, got shape {tuple(env.shape)} "
                         f"(its last two dims are the map's rows and columns)")
    return env


def _check_latlong(env, name: str = "env") -> Tensor:
    _check_map(env, name, 3)
    C, W = env.shape[-3], env.shape[-1]
    if C > 4 and W <= 4:
        raise ValueError(f"{name} must be channels-first (*, C, H, W); shape "
                         f"{tuple(env.shape)} looks channels-last (*, H, W, C) with C = {W}: "
                         f"pass {name}.permute(2, 0, 1) (batched: {name}.movedim(-1, -3))")
    return env


def _latlong_apply(env: Tensor, l_max: int, tables, precise: bool = False) -> Tensor:
    leg, w, mode, conj, cs, sn, gather = (t.to(env.device) for t in tables)
    batch, (H, W) = env.shape[:-2], env.shape[-2:]
    x = env.reshape(-1, H, W).to(compute_dtype(env.dtype))          # half types: float32
    N, L = x.shape[0], l_max
    if N == 0:
        return env.new_zeros(*batch, (L + 1) ** 2)
    rows = max(1, _FFT_CHUNK // max(1, N * W))
    folded = L > W // 2
    parts = []
    for i0 in range(0, H, rows):
        block = x[:, i0:i0 + rows]
        F = torch.fft.rfft(block.to(_F64) if precise else block, dim=-1)
        F = F[..., mode] if folded else F[..., :L + 1]
        parts.append(torch.view_as_real(F).to(_F64))
    Fr, Fi = torch.cat(parts, 1).unbind(-1)                           # (N, H, L+1)
    if folded:
        Fi = Fi * torch.where(conj, -1.0, 1.0).to(_F64)
    # G_m = e^{-iπm/W} F_m = Σ_j f_j e^{-imφ_j}: Re G = Σ f cos mφ, −Im G = Σ f sin mφ
    X = torch.stack([cs * Fr + sn * Fi, sn * Fr - cs * Fi], 1)         # (N, 2, H, L+1)
    X = X.permute(3, 0, 1, 2).reshape(L + 1, 2 * N, H).contiguous()
    out = torch.bmm(X, leg * w[:, None])                              # (L+1, 2N, L+1)
    out = out.reshape(L + 1, N, 2, L + 1).permute(1, 2, 0, 3).reshape(N, -1)
    return out[:, gather].to(env.dtype).reshape(*batch, (L + 1) ** 2)


def project_latlong(env: Tensor, l_max: int, *, precise: bool = False) -> Tensor:
    """Project a lat-long map onto SH: ``(*, C, H, W) → (*, C, K)``.

    Convention: module docstring (``θ = π(i+½)/H``, ``φ = 2π(j+½)/W``, z up). The result is
    the exact-solid-angle quadrature ``Σ_ij f_ij Y(d_ij) (2π/W)(cos θ_i⁻ − cos θ_i⁺)``,
    computed as an rfft along longitude then a float64 Legendre matmul over latitude
    (Driscoll & Healy 1994; Schaeffer 2013), equal to the per-pixel sum up to rounding.
    For a band-limited map the pixel-centre rule errs by O(H⁻²) (a midpoint rule in θ);
    use :func:`project_function` for exact integration of a known function.
    Differentiable w.r.t. ``env``; any H, W ≥ 1. Warns when ``l_max`` exceeds the
    ``7/8 · min(H, W/2)`` bands the map resolves; raises ValueError when the tables would
    exceed :data:`MEMORY_BUDGET` (about ``8 (L+1)² (3H + 4N)`` bytes, N = maps × channels).
    A channels-last ``(H, W, C)`` image (C > 4 with W ≤ 4) is refused with a hint.

    ``precise=True`` runs the FFT in float64 too (each block of rows is cast): a float32
    map then carries only its own rounding. By default the FFT runs in the input dtype
    (faster in float32). Measured, 128×256 map with a 10⁵ sun on +x, l_max = 8: error on
    the sky-only (m < 0) coefficients 1.1e-5 of their size (3.5e-8 with ``precise``; a
    plain float32 pixel×table matmul: 2.5e-5), on all coefficients 8e-8 of the largest
    (3.7e-8; matmul 1.4e-5).

    Example: a uniform sky of radiance 1 has ``c_00 = √(4π) = 3.5449`` and no band-1
    terms; rendering band-limited coefficients and projecting them back errs by O(H⁻²),
    the midpoint rule in θ (max error 0.018 at 16×32, 0.0044 at 32×64):

        >>> from torch_sh.scenes import random_bandlimited
        >>> c = project_latlong(torch.ones(3, 16, 32, dtype=torch.float64), l_max=2)  # (3, 9)
        >>> round(float(c[0, 0]), 4), float(c[:, 1:4].abs().max()) < 1e-12
        (3.5449, True)
        >>> c = random_bandlimited(2)  # (3, 9)
        >>> [round(float((project_latlong(render_latlong(c, H, 2 * H), 2) - c).abs().max()), 4)
        ...  for H in (16, 32)]
        [0.0179, 0.0044]
    """
    _check_latlong(env)
    L = check_l_max(l_max)
    H, W = int(env.shape[-2]), int(env.shape[-1])
    _check_budget(_latlong_bytes(H, L, math.prod(env.shape[:-2])),
                  f"a {H}×{W} lat-long projection at l_max = {L}", "lower l_max")
    _warn_resolution(L, resolved_l_max("latlong", (H, W)), f"this {H}×{W} lat-long map")
    return _latlong_apply(env, L, _latlong_tables(H, W, L), precise)


def _pixels_apply(vals: Tensor, layout: str, S: int, l_max: int, table: Tensor | None
                  ) -> Tensor:
    """``vals (N, P_all)`` → ``(N, K)`` float64 with ``Σ_p vals ω_p Y(d_p)``."""
    d, om, keep = (t.to(vals.device) for t in _pixel_geometry(layout, S))
    v = vals[:, keep].to(_F64)
    if table is not None:
        return v @ table.to(vals.device)
    K = (l_max + 1) ** 2
    n = max(256, CHUNK_ELEMENTS // K)
    out = torch.zeros(v.shape[0], K, dtype=_F64, device=vals.device)
    for p0 in range(0, d.shape[0], n):
        Y = sh_basis(d[p0:p0 + n], l_max) * om[p0:p0 + n, None]
        out = out + v[:, p0:p0 + n] @ Y
    return out


def _check_cube(env: Tensor) -> None:
    if env.ndim < 4 or env.shape[-4] != 6 or env.shape[-1] != env.shape[-2]:
        raise ValueError(f"env must have shape (*, 6, C, S, S), got {tuple(env.shape)}")


def _check_square(env: Tensor) -> None:
    if env.shape[-1] != env.shape[-2]:
        hint = ""
        if env.shape[-1] <= 4 and env.shape[-3] == env.shape[-2]:
            hint = " (channels-last? pass env.permute(2, 0, 1) or env.movedim(-1, -3))"
        raise ValueError(f"env must have shape (*, C, S, S), got {tuple(env.shape)}{hint}")


def _cube_apply(env: Tensor, l_max: int, table) -> Tensor:
    _check_cube(env)
    S = int(env.shape[-1])
    batch, C = env.shape[:-4], env.shape[-3]
    vals = env.reshape(-1, 6, C, S * S).transpose(1, 2).reshape(-1, 6 * S * S)
    out = _pixels_apply(vals, "cube", S, l_max, table)
    return out.to(env.dtype).reshape(*batch, C, (l_max + 1) ** 2)


def _check_pixels(layout: str, S: int, L: int, N: int) -> None:
    """Budget (blocks of ``ω Y`` rows and the float64 results) and resolution checks."""
    K = (L + 1) ** 2
    block = max(256, CHUNK_ELEMENTS // K)
    _check_budget(8 * K * (3 * block + 2 * N), f"a {layout} projection at l_max = {L}",
                  "lower l_max")
    l_res = resolved_l_max(layout, (S, S))
    what = f"this {S}×{S} angular map" if layout == "angular" else f"this {S}×{S}-face cube map"
    _warn_resolution(L, l_res, what, stacklevel=4)


def project_cubemap(env: Tensor, l_max: int) -> Tensor:
    """Project a cube map onto SH: ``(*, 6, C, S, S) → (*, C, K)``.

    Convention: faces +X, −X, +Y, −Y, +Z, −Z with the orientation of the module docstring;
    exact texel solid angles. Accumulates in float64. Differentiable w.r.t. ``env``.

    Example: a uniform cube map of radiance 1 gives ``c_00 = √(4π)``; the render →
    project round trip of band-limited coefficients errs by < 1e-2 at S = 8:

        >>> from torch_sh.scenes import random_bandlimited
        >>> c = project_cubemap(torch.ones(6, 3, 4, 4, dtype=torch.float64), l_max=2)  # (3, 9)
        >>> round(float(c[0, 0]), 4), float(c[:, 1:].abs().max()) < 1e-12
        (3.5449, True)
        >>> c = random_bandlimited(2)
        >>> float((project_cubemap(render_cubemap(c, 8), 2) - c).abs().max()) < 1e-2
        True
    """
    _check_map(env, "env", 4)
    L = check_l_max(l_max)
    _check_cube(env)
    S = int(env.shape[-1])
    _check_pixels("cube", S, L, math.prod(env.shape[:-4]) * env.shape[-3])
    return _cube_apply(env, L, _pixel_table("cube", S, L) if env.shape[-2] == S else None)


def _angular_apply(env: Tensor, l_max: int, table=None) -> Tensor:
    """The D4-folded table when it fits its cache, else ``table`` or blocks of rows."""
    _check_square(env)
    S = int(env.shape[-1])
    batch = env.shape[:-2]
    vals = env.reshape(-1, S * S)
    folded = _angular_folded(S, l_max) if table is None else None
    out = (_folded_apply(vals, folded) if folded is not None
           else _pixels_apply(vals, "angular", S, l_max, table))
    return out.to(env.dtype).reshape(*batch, (l_max + 1) ** 2)


def project_angular(env: Tensor, l_max: int) -> Tensor:
    """Project an angular map (Debevec light probe) onto SH: ``(*, C, S, S) → (*, C, K)``.

    Convention: module docstring (centre = +z, ``θ = π r``, ``φ = atan2(v, u)``); exact
    per-pixel solid angles of the map's Jacobian ``π sin(πr)/r``; pixels outside the unit
    disk carry no light. Accumulates in float64. Differentiable w.r.t. ``env``.

    Example: a uniform probe of radiance 1 gives ``c_00 = √(4π)`` exactly (the solid
    angles sum to 4π); the higher terms, 0 in theory, are the midpoint rule's O(S⁻²)
    error, largest near the rim where the whole circle r = 1 is the one direction −z:

        >>> c = project_angular(torch.ones(3, 32, 32, dtype=torch.float64), l_max=2)
        >>> round(float(c[0, 0]), 4), float(c[:, 1:].abs().max()) < 1e-2
        (3.5449, True)
    """
    _check_map(env, "env", 3)
    L = check_l_max(l_max)
    _check_square(env)
    S = int(env.shape[-1])
    _check_pixels("angular", S, L, math.prod(env.shape[:-2]))
    return _angular_apply(env, L)


# ============================================================================ samples
_METHODS = ("quadrature", "lstsq")


def project_envmap(env: Tensor, layout: str, l_max: int) -> Tensor:
    """Project a map in any layout (as :func:`torch_sh.io.load_envmap` returns it):
    ``"latlong"`` → :func:`project_latlong`, ``"angular"`` → :func:`project_angular`,
    ``"cube"`` → :func:`project_cubemap`.

    Example:
        >>> env = torch.rand(6, 3, 4, 4, dtype=torch.float64)  # a cube map
        >>> bool(torch.equal(project_envmap(env, "cube", 2), project_cubemap(env, 2)))
        True
    """
    fn = {"latlong": project_latlong, "angular": project_angular, "cube": project_cubemap}
    check_choice(layout, tuple(fn), "layout")
    return fn[layout](env, l_max)


def project_samples(dirs: Tensor, values: Tensor, l_max: int, weights: Tensor | None = None,
                    method: str = "quadrature", ridge: float = 0.0) -> Tensor:
    """Project scattered samples onto SH: ``(*, N, 3), (*, N, C) → (*, C, K)``.

    Args:
        dirs: ``(*, N, 3)`` directions (normalised internally).
        values: ``(*, N, C)`` sample values; batch dims broadcast with ``dirs``.
        l_max: highest band.
        weights: ``(*, N)`` quadrature weights (solid angles); default ``4π/N`` each.
        method: ``"quadrature"``: ``c = Σ_p w_p f_p Y(d_p)``. ``"lstsq"``: weighted least
            squares ``min_c Σ_p w_p (f_p − c·Y(d_p))² + ridge·|c|²``, solved through the
            normal equations ``(G + ridge·I) c = Bᵀ W f`` with the Gram matrix
            ``G = Bᵀ W B`` (Cholesky solve, never an inverse; e.g. Sloan 2008, §"least
            squares projection"). On an exact quadrature ``G = I`` and both agree.
        ridge: Tikhonov parameter ``λ ≥ 0`` (in units of ``G``, which is ≈ I for weights
            that sum to 4π).

    The Gram matrix and right-hand side accumulate in float64 over blocks of samples; the
    solve is float64; the result has the input dtype (float16/bfloat16 directions are
    evaluated in float32). ``lstsq`` raises ValueError up front when there are fewer
    samples than coefficients with ``ridge = 0`` (warns with ``ridge > 0``), when the
    ``B`` float64 ``K × K`` Gram matrices and their solve (``24 B K²`` bytes) exceed
    :data:`MEMORY_BUDGET`, or when ``dirs`` / ``weights`` hold NaN or inf; it raises
    (with the condition number) when ``G + ridge·I`` is numerically singular and warns
    when its condition number exceeds ``1/sqrt(eps)`` of the input dtype. An empty batch
    gives an empty ``(*batch, C, K)`` result; zero samples (N = 0) give zeros with
    ``"quadrature"`` (an empty sum). Differentiable w.r.t. ``values``, ``dirs``,
    ``weights``.

    Example: from 200 random samples of a band-limited function least squares recovers
    its 9 coefficients to rounding (the default quadrature, weights 4π/N, would be only a
    Monte Carlo estimate here):

        >>> from torch_sh.scenes import random_bandlimited
        >>> c = random_bandlimited(2)  # (3, 9)
        >>> dirs = torch.randn(200, 3, dtype=torch.float64)
        >>> values = sh_basis(dirs, 2) @ c.T  # (200, 3)
        >>> float((project_samples(dirs, values, 2, method="lstsq") - c).abs().max()) < 1e-12
        True
    """
    check_dirs(dirs)
    check_float_tensor(values, "values")
    if weights is not None:
        check_float_tensor(weights, "weights")
    check_same_dtype(("dirs", dirs), ("values", values), ("weights", weights))
    L = check_l_max(l_max)
    check_choice(method, _METHODS, "method")
    if dirs.ndim < 2 or values.ndim < 2 or values.shape[-2] != dirs.shape[-2]:
        raise ValueError(f"dirs (*, N, 3) and values (*, N, C) must share N, got "
                         f"{tuple(dirs.shape)} and {tuple(values.shape)}")
    N, C, K = dirs.shape[-2], values.shape[-1], (L + 1) ** 2
    if weights is None:
        weights = torch.full(dirs.shape[:-1], 4 * math.pi / max(N, 1), dtype=dirs.dtype,
                             device=dirs.device)
    if weights.ndim < 1 or weights.shape[-1] != N:
        raise ValueError(f"weights must have shape (*, N) with N = {N}, got {tuple(weights.shape)}")
    if isinstance(ridge, bool) or not isinstance(ridge, (int, float)) or not ridge >= 0 \
            or math.isinf(ridge):
        raise ValueError(f"ridge must be a finite float >= 0, got {ridge!r}")
    batch = check_broadcast(f"dirs {tuple(dirs.shape)}, values {tuple(values.shape)} and "
                            f"weights {tuple(weights.shape)} (all but the last 2, 2 and 1)",
                            dirs.shape[:-2], values.shape[:-2], weights.shape[:-1])
    B = math.prod(batch)
    shared = dirs.ndim == 2  # one set of directions for the whole batch
    n = max(64, CHUNK_ELEMENTS // (K * (1 if shared else max(B, 1))))
    _check_budget(8 * K * (2 * n * (1 if shared else B) + 2 * B * C),
                  f"project_samples at l_max = {L}", "lower l_max")
    if method == "lstsq":
        gram = 8 * B * K * K
        _check_budget(3 * gram, f"lstsq's {B} float64 Gram matrices of K × K = {K} × {K} "
                      f"({gram / 2**30:.3g} GiB, ×3 with the solve)",
                      "use method='quadrature' or a lower l_max")
        if N < K:
            msg = (f"least squares is underdetermined: {N} samples for K = {K} coefficients "
                   f"(l_max = {L})")
            fit = f"l_max <= {math.isqrt(N) - 1}, " if N else ""
            if ridge == 0:
                raise ValueError(f"{msg}; pass ridge > 0, {fit}more samples or "
                                 "method='quadrature'")
            warnings.warn(f"{msg}: the ridge term picks the solution", stacklevel=2)
        check_finite(dirs, "dirs")
        check_finite(weights, "weights")
        if bool((weights < 0).any()):
            raise ValueError(f"lstsq needs non-negative weights, got a minimum of "
                             f"{float(weights.min()):.3g}")
    if B == 0:
        return values.new_zeros(*batch, C, K)
    cdt = compute_dtype(dirs.dtype)
    d = dirs.to(cdt).expand(*batch, N, 3).reshape(B, N, 3)
    v = values.expand(*batch, N, C).reshape(B, N, C).to(_F64)
    w = weights.expand(*batch, N).reshape(B, N).to(_F64)
    rhs = torch.zeros(B, C, K, dtype=_F64, device=dirs.device)
    G = torch.zeros(B, K, K, dtype=_F64, device=dirs.device) if method == "lstsq" else None
    for p0 in range(0, N, n):
        sl = slice(p0, p0 + n)
        Y = sh_basis(dirs[sl].to(cdt) if shared else d[:, sl], L).to(_F64)
        Yb = Y.expand(B, *Y.shape) if shared else Y
        wv = v[:, sl] * w[:, sl, None]
        rhs = rhs + wv.transpose(1, 2) @ Yb
        if G is not None:
            G = G + (Yb * w[:, sl, None]).transpose(1, 2) @ Yb
    if G is None:
        return rhs.to(values.dtype).reshape(*batch, C, K)
    A = G + ridge * torch.eye(K, dtype=_F64, device=G.device)
    with torch.no_grad():
        ev = torch.linalg.eigvalsh(A)
        lo, hi = ev[:, 0], ev[:, -1]
        cond = torch.where(lo > 0, hi / lo.clamp(min=1e-300), torch.full_like(hi, math.inf))
        worst = float(cond.max()) if B else 1.0
    if worst * K * torch.finfo(_F64).eps >= 1 or not math.isfinite(worst):
        raise ValueError(f"least-squares system is singular (condition number {worst:.3g}, "
                         f"{N} samples for {K} coefficients); pass ridge > 0 or more samples")
    if worst > 1 / math.sqrt(torch.finfo(values.dtype).eps):
        warnings.warn(f"least-squares system is ill-conditioned (condition number "
                      f"{worst:.3g}); consider ridge > 0", stacklevel=2)
    chol, info = torch.linalg.cholesky_ex(A)
    if bool((info > 0).any()):
        c = torch.linalg.solve(A, rhs.transpose(1, 2))
    else:
        c = torch.cholesky_solve(rhs.transpose(1, 2), chol)
    return c.transpose(1, 2).to(values.dtype).reshape(*batch, C, K)


def project_function(fn, l_max: int, n: int | None = None, *, dtype=_F64, device=None
                     ) -> Tensor:
    """Project ``fn(dirs (N, 3)) → (N,) or (N, C)`` with an exact product quadrature.

    Gauss–Legendre with ``n`` nodes in ``cos θ`` times ``2n`` uniform ``φ_k = 2π(k+½)/(2n)``
    (Stroud 1971; Driscoll & Healy 1994). Exact (up to rounding) when ``fn`` is
    band-limited to degree ``B`` with ``B + l_max < 2n``. ``n`` defaults to ``l_max + 17``
    (exact for ``B ≤ l_max + 33``). Returns ``(K,)`` for a scalar ``fn``, else ``(C, K)``.

    Example: ``z = √(4π/3) Y_10``, so its only coefficient is ``c_10 = 2.0467``:
        >>> c = project_function(lambda d: d[:, 2], l_max=1)  # (K,) = (4,)
        >>> round(float(c[2]), 4), float(c[[0, 1, 3]].abs().max()) < 1e-12
        (2.0467, True)
    """
    L = check_l_max(l_max)
    n = L + 17 if n is None else _check_size(n, "n")
    x, wx = _gauss(n)
    phi = 2 * math.pi * (torch.arange(2 * n, dtype=_F64) + 0.5) / (2 * n)
    st = torch.sqrt((1 - x * x).clamp(min=0))[:, None]
    dirs = torch.stack(torch.broadcast_tensors(st * torch.cos(phi), st * torch.sin(phi),
                                               x[:, None]), -1).reshape(-1, 3)
    w = (wx[:, None] * (2 * math.pi / (2 * n))).expand(n, 2 * n).reshape(-1)
    dirs, w = dirs.to(dtype=dtype, device=device), w.to(dtype=dtype, device=device)
    v = fn(dirs)
    if not isinstance(v, Tensor) or v.shape[:1] != (dirs.shape[0],) or v.ndim > 2:
        raise ValueError(f"fn must return a tensor of shape (N,) or (N, C) with N = "
                         f"{dirs.shape[0]}, got {getattr(v, 'shape', type(v))}")
    scalar = v.ndim == 1
    c = project_samples(dirs, v.reshape(dirs.shape[0], -1).to(dtype), L, weights=w)
    return c[0] if scalar else c


# ============================================================================ rendering
def render_latlong(coeffs: Tensor, H: int, W: int) -> Tensor:
    """Evaluate SH on a lat-long grid: ``(*, C, K) → (*, C, H, W)``.

    Pixel centres ``θ = π(i+½)/H``, ``φ = 2π(j+½)/W`` (module docstring); a Legendre
    matmul per ``m`` then a cos/sin synthesis along longitude. Differentiable.

    Example: ``c_00 = √(4π)`` alone is the uniform map of radiance 1:
        >>> c = torch.zeros(3, 9, dtype=torch.float64)
        >>> c[:, 0] = math.sqrt(4 * math.pi)
        >>> img = render_latlong(c, 8, 16)  # (C, H, W)
        >>> img.shape, bool(torch.allclose(img, torch.ones(3, 8, 16, dtype=torch.float64)))
        (torch.Size([3, 8, 16]), True)
    """
    L = check_coeffs(coeffs)
    H, W = _check_size(H, "H"), _check_size(W, "W")
    _check_budget(_latlong_bytes(H, L, math.prod(coeffs.shape[:-1])),
                  f"a {H}×{W} lat-long rendering at l_max = {L}", "lower l_max")
    leg, *_ = _latlong_tables(H, W, L)
    out_dtype, coeffs = coeffs.dtype, coeffs.to(compute_dtype(coeffs.dtype))
    leg = _cast(leg, coeffs)                                          # (L+1, H, L+1)
    batch, K = coeffs.shape[:-1], (L + 1) ** 2
    c = coeffs.reshape(-1, K)
    c = torch.cat([c, torch.zeros_like(c[:, :1])], 1)                 # column K is 0
    ll, mm = torch.arange(L + 1, device=c.device), torch.arange(L + 1, device=c.device)[:, None]
    idx_cos = torch.where(ll >= mm, ll * (ll + 1) + mm, K)            # (m, l) → flat index
    idx_sin = torch.where((ll >= mm) & (mm > 0), ll * (ll + 1) - mm, K)
    cos_c = c[:, idx_cos].transpose(0, 1)                             # (L+1, N, L+1)
    sin_c = c[:, idx_sin].transpose(0, 1)
    a_cos = torch.bmm(cos_c, leg.transpose(1, 2))                     # (L+1, N, H)
    a_sin = torch.bmm(sin_c, leg.transpose(1, 2))
    phi = 2 * math.pi * (torch.arange(W, dtype=_F64) + 0.5) / W
    mphi = torch.arange(L + 1, dtype=_F64)[:, None] * phi
    cosw, sinw = _cast(torch.cos(mphi), coeffs), _cast(torch.sin(mphi), coeffs)
    img = torch.einsum("mnh,mw->nhw", a_cos, cosw) + torch.einsum("mnh,mw->nhw", a_sin, sinw)
    return img.reshape(*batch, H, W).to(out_dtype)


def _render_dirs(coeffs: Tensor, dirs: Tensor) -> Tensor:
    """``(*, C, K), (P, 3) float64 → (*, C, P)`` in blocks of bounded size."""
    L = check_coeffs(coeffs)
    K = (L + 1) ** 2
    cdt = compute_dtype(coeffs.dtype)
    c = coeffs.reshape(-1, K).to(cdt)
    n = max(256, CHUNK_ELEMENTS // K)
    out = [c @ sh_basis(dirs[p0:p0 + n], L).to(cdt).T for p0 in range(0, dirs.shape[0], n)]
    out = torch.cat(out, 1).to(coeffs.dtype)
    return out.reshape(*coeffs.shape[:-1], dirs.shape[0])


def render_cubemap(coeffs: Tensor, S: int) -> Tensor:
    """Evaluate SH at cube-map texel centres: ``(*, C, K) → (*, 6, C, S, S)``.

    Example: ``c_10`` alone (∝ z) is positive on the +Z face (4), negative on −Z (5):
        >>> c = torch.tensor([[0.0, 0.0, 1.0, 0.0]], dtype=torch.float64)  # (C=1, K=4)
        >>> img = render_cubemap(c, 4)
        >>> img.shape, bool((img[4] > 0).all()), bool((img[5] < 0).all())
        (torch.Size([6, 1, 4, 4]), True, True)
    """
    check_coeffs(coeffs)
    if coeffs.ndim < 2:
        raise ValueError(f"coeffs must have shape (*, C, K), got {tuple(coeffs.shape)}")
    S = _check_size(S, "S")
    d = _cube_geometry(S)[0].reshape(-1, 3).to(coeffs.device)
    img = _render_dirs(coeffs, d).reshape(*coeffs.shape[:-1], 6, S, S)
    return img.movedim(-3, -4)


def render_angular(coeffs: Tensor, S: int) -> Tensor:
    """Evaluate SH on an angular map: ``(*, C, K) → (*, C, S, S)``; 0 on pixels outside
    the disk (the pixels :func:`angular_directions`' mask marks False).

    Example: a uniform map of radiance 1 fills the disk; the 4 corner pixels of an 8×8
    probe lie outside it and stay 0:

        >>> c = torch.tensor([[math.sqrt(4 * math.pi)]], dtype=torch.float64)  # (C=1, K=1)
        >>> img = render_angular(c, 8)
        >>> img.shape, int((img == 0).sum()), round(float(img.max()), 12)
        (torch.Size([1, 8, 8]), 4, 1.0)
    """
    check_coeffs(coeffs)
    S = _check_size(S, "S")
    d, om = _angular_geometry(S)
    img = _render_dirs(coeffs, d.reshape(-1, 3).to(coeffs.device))
    mask = (om.reshape(-1) > 0).to(coeffs.device)
    return (img * mask).reshape(*coeffs.shape[:-1], S, S)


# ============================================================================ module
class Projector(nn.Module):
    """Module form of ``project_latlong`` / ``project_cubemap`` / ``project_angular`` for
    one map size, holding the float64 tables as non-persistent buffers.

    ``Projector("latlong", l_max, (H, W))``, ``Projector("cube", l_max, S)``,
    ``Projector("angular", l_max, S)``; ``forward(env)`` as the matching function (same
    shapes, convention and numbers; ``precise`` as in :func:`project_latlong`). Cube tables
    above ``_TABLE_BUDGET`` elements are not stored (the function's blocked path runs);
    angular maps read the D4-folded table cache of :func:`project_angular`.

    Args:
        layout: ``"latlong"``, ``"cube"`` or ``"angular"``.
        l_max: highest band.
        size: ``(H, W)`` for a lat-long map, the face or probe side ``S`` otherwise.
        precise: lat-long only: run the FFT in float64 (see :func:`project_latlong`).

    Example:
        >>> P = Projector("latlong", 2, (16, 32))
        >>> P
        Projector(layout='latlong', l_max=2, size=(16, 32))
        >>> env = torch.rand(2, 3, 16, 32, dtype=torch.float64)  # (B, C, H, W)
        >>> P(env).shape, bool(torch.equal(P(env), project_latlong(env, 2)))
        (torch.Size([2, 3, 9]), True)
    """

    def __init__(self, layout: str, l_max: int, size, *, precise: bool = False):
        """Build the tables for one layout, order and size (arguments: class docstring)."""
        super().__init__()
        self.precise = bool(precise)
        self.layout = check_choice(layout, LAYOUTS, "layout")
        self.l_max = check_l_max(l_max)
        if layout == "latlong":
            if not (isinstance(size, (tuple, list)) and len(size) == 2):
                raise ValueError(f"size must be (H, W) for a lat-long map, got {size!r}")
            self.size = (_check_size(size[0], "H"), _check_size(size[1], "W"))
            H, W = self.size
            _check_budget(_latlong_bytes(H, self.l_max, 0),
                          f"a {H}×{W} lat-long Projector at l_max = {self.l_max}", "lower l_max")
            _warn_resolution(self.l_max, resolved_l_max("latlong", (H, W)),
                             f"this {H}×{W} lat-long map")
            names = ("leg", "w", "mode", "conj", "cs", "sn", "gather")
            for name, t in zip(names, _latlong_tables(*self.size, self.l_max)):
                self.register_buffer(name, t.clone(), persistent=False)
        else:
            self.size = _check_size(size, "S")
            _check_pixels(layout, self.size, self.l_max, 0)
            # angular: the D4-folded cache (:func:`_angular_folded`) serves forward
            table = _pixel_table(layout, self.size, self.l_max) if layout == "cube" else None
            self.register_buffer("table", None if table is None else table.clone(),
                                 persistent=False)

    def forward(self, env: Tensor) -> Tensor:
        """Project ``env`` onto SH: ``(*, C, H, W)`` (lat-long), ``(*, 6, C, S, S)`` (cube)
        or ``(*, C, S, S)`` (angular) → ``(*, C, K)``; the size must match the module's."""
        if self.layout == "latlong":
            _check_latlong(env)
        else:
            _check_map(env, "env", 4 if self.layout == "cube" else 3)
        if self.layout == "latlong":
            if tuple(env.shape[-2:]) != self.size:
                raise ValueError(f"env must be (*, C, {self.size[0]}, {self.size[1]}), "
                                 f"got {tuple(env.shape)}")
            tables = (self.leg, self.w, self.mode, self.conj, self.cs, self.sn, self.gather)
            return _latlong_apply(env, self.l_max, tables, self.precise)
        if tuple(env.shape[-2:]) != (self.size, self.size):
            raise ValueError(f"env must end in ({self.size}, {self.size}), got {tuple(env.shape)}")
        if self.layout == "cube":
            return _cube_apply(env, self.l_max, self.table)
        return _angular_apply(env, self.l_max, self.table)

    def extra_repr(self) -> str:
        return f"layout={self.layout!r}, l_max={self.l_max}, size={self.size}"
