"""Diffuse (Lambertian) deferred shading with SH lighting: :func:`shade_diffuse`.

Convention (:mod:`torch_sh.shading`): G-buffers ``(B, C, H, W)``, normals in the lighting's
frame (normalised here; a zero normal is background, output 0); lighting radiance SH
``(B_light, C, K)``; output linear ``albedo/π · E(n)``, ``E`` the irradiance (Ramamoorthi &
Hanrahan 2001); lighting and G-buffer batches broadcast (equal, or one of them 1).

Algorithm: for ``l_max ≤ 2`` the irradiance is the quadratic form ``E = nᵀ M n`` of
:func:`torch_sh.convolution.irradiance_matrix`, evaluated on ``(1, N)`` planes of x, y, z
in channels-first layout (no ``(B, H, W, 4)`` gathers, no einsum). Without autograd, on
CPU float32/float64 with the fused extension available (:mod:`torch_sh._fused`), one C++
pass (``csrc/diffuse.cpp``) reads normals and albedo and writes the output, with the
rounding steps of the Horner form; otherwise it runs chunk by chunk in reused scratch
buffers: 8 feature planes ``x, y, z, x², y², xy, xz, yz`` (``z² = 1 − x² − y²`` on unit
normals) and one GEMM ``(B_light·C, 8) @ (8, n)``. With autograd, an out-of-place Horner
form of the same 10 terms; ``backend="compile"`` runs the Horner form through
``torch.compile`` (fused into one loop). For ``l_max > 2``,
:func:`torch_sh.basis.sh_basis` on the normals. Masked pixels are gathered out before any
arithmetic (:class:`~torch_sh.shading.ShadingPlan` records how many), so they cost
nothing but the scatter.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from .. import _fused
from .._checks import (
    check_choice,
    check_float_tensor,
    check_l_max,
    check_same_dtype,
    compute_dtype,
    l_max_of,
)
from ..basis import _normalize, sh_basis
from ..convolution import _quadratic_form, irradiance
from .gbuffer import GBuffer
from .plan import ShadingPlan, _make_plan

__all__ = ["shade_diffuse", "BACKENDS"]

#: Evaluation backends of the diffuse kernel (``"compile"`` needs a working torch.compile).
BACKENDS = ("eager", "compile")
_CHUNK = 1 << 16  # pixels per chunk of the eager kernel: its scratch stays in L2


# ----------------------------------------------------------------------------- kernels
def _horner_weights(M: Tensor) -> Tensor:
    """``(*, 4, 4) → (*, 10)``: ``E = (w0x + w1y + w2z + w3)x + (w4y + w5z + w6)y
    + (w7z + w8)z + w9``."""
    i = torch.tensor([0, 0, 0, 0, 1, 1, 1, 2, 2, 3], device=M.device)
    j = torch.tensor([0, 1, 2, 3, 1, 2, 3, 2, 3, 3], device=M.device)
    scale = torch.tensor([1, 2, 2, 2, 1, 2, 2, 1, 2, 1], dtype=M.dtype, device=M.device)
    return M[..., i, j] * scale


def _unit_planes(n: Tensor):
    """Normalised x, y, z planes ``(G, 1, N)`` and the validity ``n ≠ 0`` ``(G, 1, N)``.

    As :func:`torch_sh.basis.normalize_dirs` (scaled by the power of two of the largest
    component first): normals of any finite length, subnormal ones included, give their
    direction; NaN stays NaN."""
    u = _normalize(n, 1)
    return u[:, 0:1], u[:, 1:2], u[:, 2:3], (n != 0).any(1, keepdim=True)


def _horner(w: Tensor, x: Tensor, y: Tensor, z: Tensor) -> Tensor:
    """``nᵀ M n`` from the 10 Horner weights ``w`` ``(B_l, C, 10, 1)`` (out of place)."""
    return ((w[:, :, 0] * x + w[:, :, 1] * y + w[:, :, 2] * z + w[:, :, 3]) * x
            + (w[:, :, 4] * y + w[:, :, 5] * z + w[:, :, 6]) * y
            + (w[:, :, 7] * z + w[:, :, 8]) * z + w[:, :, 9])


def _quad_reference(n: Tensor, alb: Tensor, w: Tensor, clamp: bool) -> Tensor:
    """Out-of-place, differentiable: ``n (G, 3, N)``, ``alb (G, C, N)``, ``w (B_l, C, 10)``
    (albedo/π already folded in) → ``(max(G, B_l), C, N)``."""
    x, y, z, valid = _unit_planes(n)
    E = _horner(w[..., None], x, y, z)
    if clamp:
        E = E.clamp_min(0)
    return torch.where(valid, E * alb, torch.zeros_like(E))


def _basis_eval(n: Tensor, alb: Tensor, e: Tensor, clamp: bool) -> Tensor:
    """``l_max > 2``: ``n (G, 3, N)``, ``alb (G, C, N)``, irradiance/π SH ``e (B_l, C, K)``."""
    L = l_max_of(e.shape[-1])
    G, _, N = n.shape
    B = _bcast(G, e.shape[0])
    step = max(1, (1 << 21) // e.shape[-1])
    parts = []
    for i0 in range(0, max(N, 1), step):
        nc = n[..., i0:i0 + step]
        valid = (nc != 0).any(1, keepdim=True)  # |n|² may underflow for a non-zero normal
        Y = sh_basis(nc.transpose(1, 2), L)                     # (G, n, K)
        E = torch.matmul(e, Y.transpose(1, 2))                  # (B, C, n)
        if clamp:
            E = E.clamp_min(0)
        parts.append(torch.where(valid, E * alb[..., i0:i0 + step], torch.zeros_like(E)))
    out = torch.cat(parts, -1) if len(parts) > 1 else parts[0]
    return out.expand(B, *out.shape[1:]) if out.shape[0] != B else out


@torch.no_grad()
def _quad_fast(n: Tensor, alb: Tensor, w: Tensor, clamp: bool, out: Tensor) -> Tensor:
    """No-grad chunked kernel, same contract as :func:`_quad_reference`, written into
    ``out (max(G, B_l), C, N)``. One GEMM per chunk does all channel and lighting mixing."""
    G, _, N = n.shape
    Bl, C, _ = w.shape
    # features x, y, z, x², y², xy, xz, yz (z² = 1 − x² − y²); bias absorbs m22 z²
    Wf = torch.stack([w[..., 3], w[..., 6], w[..., 8], w[..., 0] - w[..., 7],
                      w[..., 4] - w[..., 7], w[..., 1], w[..., 2], w[..., 5]], -1)
    bias = w[..., 9] + w[..., 7]
    P = min(_CHUNK, max(N, 1))
    fi = torch.finfo(n.dtype)
    safe, big = fi.tiny / fi.eps, fi.max  # |n|² in [safe, max]: every square kept exactly enough
    F = torch.empty(8, P, dtype=n.dtype, device=n.device)
    r2 = torch.empty(P, dtype=n.dtype, device=n.device)
    nl = Bl if G == 1 else 1
    E = torch.empty(nl * C, P, dtype=n.dtype, device=n.device)
    for g in range(G):
        ls = slice(0, Bl) if G == 1 else slice(g if Bl > 1 else 0, (g if Bl > 1 else 0) + 1)
        Wg, bg = Wf[ls].reshape(-1, 8), bias[ls].reshape(-1, 1)
        og = out[0:nl] if G == 1 else out[g:g + 1]             # (nl, C, N)
        for i0 in range(0, N, P):
            p = min(P, N - i0)
            x, y, z = n[g, :, i0:i0 + p]
            Fc, r = F[:, :p], r2[:p]
            torch.mul(x, x, out=r)
            r.addcmul_(y, y).addcmul_(z, z)
            lo, hi = torch.aminmax(r)
            valid = None
            if bool(lo > safe) and bool(hi <= big):  # |n|² exact enough: one rsqrt
                r.rsqrt_()
                torch.mul(x, r, out=Fc[0])
                torch.mul(y, r, out=Fc[1])
                torch.mul(z, r, out=Fc[2])
            else:  # zero, NaN, or |n|² under/overflowing: as normalize_dirs
                Fc[:3] = _normalize(n[g, :, i0:i0 + p], 0)
                valid = (n[g, :, i0:i0 + p] != 0).any(0)
            xn, yn, zn = Fc[0], Fc[1], Fc[2]
            torch.mul(xn, xn, out=Fc[3])
            torch.mul(yn, yn, out=Fc[4])
            torch.mul(xn, yn, out=Fc[5])
            torch.mul(xn, zn, out=Fc[6])
            torch.mul(yn, zn, out=Fc[7])
            Ec = E[:, :p]
            torch.addmm(bg, Wg, Fc, out=Ec)
            if clamp:
                Ec.clamp_min_(0)
            if valid is not None:
                Ec.mul_(valid)
            torch.mul(Ec.view(nl, C, p), alb[g, :, i0:i0 + p], out=og[:, :, i0:i0 + p])
    return out


def _quad_nograd(n: Tensor, alb: Tensor, w: Tensor, clamp: bool) -> Tensor:
    """:func:`_quad_reference` without the autograd-safe double ``where`` (fuses better)."""
    x, y, z, valid = _unit_planes(n)
    E = _horner(w[..., None], x, y, z)
    if clamp:
        E = E.clamp_min(0)
    return torch.where(valid, E * alb, 0.0)


_COMPILED = {}


@torch.no_grad()
def _quad_compiled(n, alb, w, clamp):
    if "fn" not in _COMPILED:  # automatic dynamic shapes: static first, dynamic on a new N
        _COMPILED["fn"] = torch.compile(_quad_nograd)
    return _COMPILED["fn"](n, alb, w, clamp)


def _fusable(n: Tensor, alb: Tensor, out: Tensor) -> bool:
    """The fused C++ kernel (:func:`torch_sh._fused.diffuse`) serves CPU float32/float64
    planes with unit pixel stride when the extension is available."""
    return (n.shape[2] > 1 and n.stride(2) == 1 and alb.stride(2) == 1 and out.stride(2) == 1
            and alb.dtype == n.dtype and out.dtype == n.dtype and _fused.usable(n))


def _evaluate(n: Tensor, alb: Tensor, weights: Tensor, method: str, clamp: bool,
              backend: str, out: Tensor | None) -> Tensor:
    """Shade the ``N`` pixels of ``n (G, 3, N)``; the one place where work is done
    (tests count ``N`` here)."""
    grad = torch.is_grad_enabled() and (n.requires_grad or alb.requires_grad
                                        or weights.requires_grad)
    if method == "basis":
        res = _basis_eval(n, alb, weights, clamp)
    elif grad:
        res = _quad_reference(n, alb, weights, clamp)
    elif backend == "compile":
        res = _quad_compiled(n, alb, weights, clamp)
    else:
        if out is None:
            out = n.new_empty(_bcast(n.shape[0], weights.shape[0]), alb.shape[1], n.shape[2])
        if _fusable(n, alb, out):
            return _fused.diffuse(n, alb, weights.to(n.dtype).contiguous(), clamp, out)
        return _quad_fast(n, alb, weights, clamp, out)
    if out is not None and not grad:
        out.copy_(res)
        return out
    return res


# ----------------------------------------------------------------------------- shading
def _diffuse_lighting(coeffs: Tensor, l_max: int | None, window):
    """Radiance SH → (method, weights with the 1/π of albedo/π folded in)."""
    L_in = l_max_of(coeffs.shape[-1], "lighting")
    L = L_in if l_max is None else check_l_max(l_max)
    e = irradiance(coeffs, L, window) / math.pi
    if L <= 2:
        if L < 2:
            e = nn.functional.pad(e, (0, 9 - e.shape[-1]))
        return "quadratic", _horner_weights(_quadratic_form(e))
    return "basis", e


def _check_lighting(coeffs, C: int, B: int, dtype) -> int:
    check_float_tensor(coeffs, "lighting")
    if coeffs.ndim != 3:
        raise ValueError(f"lighting must have shape (B or 1, C, K), got {tuple(coeffs.shape)}")
    l_max_of(coeffs.shape[-1], "lighting")
    if coeffs.shape[1] != C:
        raise ValueError(f"lighting has C = {coeffs.shape[1]} channels, albedo has C = {C}")
    Bl = coeffs.shape[0]
    if Bl != B and Bl != 1 and B != 1:
        raise ValueError(f"lighting batch {Bl} does not broadcast with G-buffer batch {B} "
                         f"(equal, or one of them 1)")
    if coeffs.dtype != dtype:
        raise TypeError(f"lighting and G-buffer must share a dtype, got {coeffs.dtype} and {dtype}")
    return _bcast(B, Bl)


def _bcast(a: int, b: int) -> int:
    """Broadcast of two batch sizes (either may be 1, or 0)."""
    return a if b == 1 else b


def _shade(plan: ShadingPlan, normal: Tensor, albedo: Tensor, coeffs: Tensor, *, l_max, clamp,
           window, backend) -> Tensor:
    B, H, W = plan.batch, plan.height, plan.width
    C = albedo.shape[1]
    Bout = _check_lighting(coeffs, C, B, albedo.dtype)
    if normal.dtype != albedo.dtype:
        raise TypeError(f"normal and albedo must share a dtype, got {normal.dtype} and "
                        f"{albedo.dtype}")
    method, weights = _diffuse_lighting(coeffs, l_max, window)
    Bl, HW = coeffs.shape[0], H * W
    nf, af = normal.reshape(B, 3, HW), albedo.reshape(B, C, HW)
    grad = torch.is_grad_enabled() and (normal.requires_grad or albedo.requires_grad
                                        or coeffs.requires_grad)
    if plan.dense and not grad:
        if method == "quadratic" and backend == "eager":
            out = albedo.new_empty(Bout, C, HW)
            _evaluate(nf, af, weights, method, clamp, backend, out)
        else:  # the kernel allocates its result: no extra copy
            out = _evaluate(nf, af, weights, method, clamp, backend, None)
        return out.reshape(Bout, C, H, W)
    if B == 0:  # an empty batch: nothing to gather or scatter
        return _evaluate(nf, af, weights, method, clamp, backend, None).reshape(Bout, C, H, W)
    out = None if grad else albedo.new_zeros(Bout, C, HW)
    pieces = []
    for b in range(B):
        ws = weights if B == 1 else weights[b:b + 1] if Bl > 1 else weights
        n_b, a_b = nf[b:b + 1], af[b:b + 1]
        ob = None if out is None else (out if B == 1 else out[b:b + 1])
        full = None if out is not None else albedo.new_zeros(ws.shape[0] if B == 1 else 1, C, HW)
        for s, e in plan.runs[b]:
            res = _evaluate(n_b[..., s:e], a_b[..., s:e], ws, method, clamp, backend,
                            None if ob is None else ob[..., s:e])
            if full is not None:
                full = full.slice_scatter(res.expand(full.shape[0], C, e - s), 2, s, e)
        idx = plan.index[b]
        if idx is not None and ob is not None:  # no autograd: in cache-sized pieces
            for j0 in range(0, idx.numel(), 4 * _CHUNK):
                ii = idx[j0:j0 + 4 * _CHUNK]
                res = _evaluate(n_b.gather(2, ii.expand(1, 3, -1)),
                                a_b.gather(2, ii.expand(1, C, -1)), ws, method, clamp, backend,
                                None)
                ob.scatter_(2, ii.expand(ob.shape[0], C, -1), res)
        elif idx is not None:
            n_sel = n_b.gather(2, idx.expand(1, 3, -1))
            a_sel = a_b.gather(2, idx.expand(1, C, -1))
            res = _evaluate(n_sel, a_sel, ws, method, clamp, backend, None)
            full = full.scatter(2, idx.expand(full.shape[0], C, -1),
                                res.expand(full.shape[0], C, -1))
        pieces.append(full)
    if out is None:
        out = torch.cat(pieces, 0) if len(pieces) > 1 else pieces[0]
        if out.shape[0] != Bout:
            out = out.expand(Bout, C, HW)
    return out.reshape(Bout, C, H, W)


def _check_image(t, name: str, channels: int | None = None) -> Tensor:
    check_float_tensor(t, name)
    if t.ndim != 4 or (channels is not None and t.shape[1] != channels):
        c = "C" if channels is None else channels
        raise ValueError(f"{name} must have shape (B, {c}, H, W), got {tuple(t.shape)}")
    return t


def shade_diffuse(normals: Tensor, albedo: Tensor, coeffs: Tensor, mask: Tensor | None = None, *,
                  l_max: int | None = None, clamp: bool = False, window=None,
                  backend: str = "eager") -> Tensor:
    """Diffuse outgoing radiance ``albedo/π · E(n)``: ``(B, 3, H, W), (B, C, H, W),
    (B or 1, C, K) → (max(B, B_light), C, H, W)``.

    Convention: :mod:`torch_sh.shading` (lighting frame, broadcasting, units). ``E(n)`` is the
    irradiance of the radiance SH ``coeffs`` truncated to ``l_max`` bands (default: all of
    them; ``K = 9`` is the R&H 9-term approximation, ``E = nᵀ M n``).

    Args:
        normals: any length (normalised here); zero normals are background (output 0).
        mask: optional ``(B, 1, H, W)`` bool; False pixels are output 0 and not evaluated.
        clamp: clamp negative irradiance to 0 (truncated SH of bright, compact lights — an
            HDR sun — ring negative on the dark side; clamping hides the ring but keeps the
            error; ``window="nonnegative"`` removes it at the price of blur).
        window: band window of the irradiance kernel, see
            :func:`torch_sh.convolution.irradiance`.
        backend: one of :data:`BACKENDS`; ``"compile"`` fuses the 9-term kernel with
            ``torch.compile`` (no-grad calls only; the first call compiles).

    ``normals``, ``albedo`` and ``coeffs`` share one dtype; float16/bfloat16 are computed
    in float32 and returned in their dtype. Differentiable w.r.t. ``normals``, ``albedo``
    and ``coeffs`` (first and second order).

    Example: under a uniform sky of radiance 1 (``c_00 = √(4π)``) every normal receives
    ``E = π``, so the outgoing radiance ``albedo/π · E`` is the albedo itself:

        >>> L = torch.zeros(1, 3, 9, dtype=torch.float64)  # (B_light, C, K)
        >>> L[..., 0] = math.sqrt(4 * math.pi)
        >>> n = torch.randn(2, 3, 4, 4, dtype=torch.float64)  # any normals, (B, 3, H, W)
        >>> out = shade_diffuse(n, torch.full((2, 3, 4, 4), 0.5, dtype=torch.float64), L)
        >>> out.shape, bool(torch.allclose(out, torch.full_like(out, 0.5)))
        (torch.Size([2, 3, 4, 4]), True)
    """
    _check_image(normals, "normals", 3)
    _check_image(albedo, "albedo")
    check_float_tensor(coeffs, "lighting")
    dt = check_same_dtype(("normals", normals), ("albedo", albedo), ("lighting", coeffs))
    cdt = compute_dtype(dt)
    if cdt != dt:
        normals, albedo, coeffs = normals.to(cdt), albedo.to(cdt), coeffs.to(cdt)
    check_choice(backend, BACKENDS, "backend")
    if normals.shape[0] != albedo.shape[0] or normals.shape[2:] != albedo.shape[2:]:
        raise ValueError(f"normals {tuple(normals.shape)} and albedo {tuple(albedo.shape)} must "
                         f"share B, H and W")
    gb = GBuffer(normal=normals, albedo=albedo, mask=mask)
    B, (H, W) = gb.batch, gb.size
    plan = _make_plan(normals, albedo, mask, B, H, W)
    return _shade(plan, normals, albedo, coeffs, l_max=l_max, clamp=clamp, window=window,
                  backend=backend).to(dt)
