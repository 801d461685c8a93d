"""Rotation of coefficients: :func:`rotate` (the recursion's blocks applied chunk by chunk
or in the fused kernel, the quarter turns applied directly above band 16),
:func:`apply_blocks`, the O(K) turn about z and the turn of a zonal function's axis. Part
of :mod:`torch_sh.rotation`, which re-exports its public names."""

from __future__ import annotations

import math
from functools import lru_cache

import torch
from torch import Tensor

from .. import _fused
from .._checks import check_broadcast, check_coeffs, check_dirs, check_float_tensor, l_max_of
from ..basis import sh_basis
from ._conversions import ROTATION_ATOL, _check_matrices, _prepare, _rotation_atol
from ._wigner import (
    _IR_MAX_L,
    _band1,
    _bands,
    _blocks_ir,
    _check_l_limit,
    _check_margins,
    _chunks,
    _compute_dtype,
    _fusable,
    _needs_grad,
    _recursion,
    _rotate_high,
    _tables_as,
)


def _check_channel_coeffs(coeffs) -> int:
    """Check ``(*, C, K)`` coefficients; return their ``l_max``."""
    L = check_coeffs(coeffs)
    if coeffs.ndim < 2:
        raise ValueError(f"coeffs must have shape (*, C, K), got {tuple(coeffs.shape)}")
    return L


def _check_blocks(blocks, L: int) -> None:
    if not isinstance(blocks, (list, tuple)) or len(blocks) < L + 1:
        raise ValueError(f"blocks must be a list of at least l_max + 1 = {L + 1} band blocks, "
                         f"got {type(blocks).__name__} of length "
                         f"{len(blocks) if isinstance(blocks, (list, tuple)) else 'n/a'}")
    for l in range(L + 1):
        D = blocks[l]
        check_float_tensor(D, f"blocks[{l}]")
        if D.ndim < 2 or D.shape[-2:] != (2 * l + 1, 2 * l + 1):
            raise ValueError(f"blocks[{l}] must have shape (*, {2 * l + 1}, {2 * l + 1}), got "
                             f"{tuple(D.shape)}")


def apply_blocks(coeffs: Tensor, blocks: list[Tensor]) -> Tensor:
    """Apply band blocks to coefficients: ``(*, C, K), [(*, 2l+1, 2l+1)] → (*, C, K)``.

    ``out[..., c, band l] = D_l @ coeffs[..., c, band l]``; batch dims of ``coeffs[..., :, :]``
    and of the blocks broadcast. Bands of ``coeffs`` above ``len(blocks) − 1`` are an error.

    Example: blocks built once, applied to two lightings, equal :func:`rotate` (blocks of a
    higher band than the coefficients need are fine):
        >>> R = rotation_from_axis_angle(torch.tensor([0.3, -0.2, 0.9], dtype=torch.float64))
        >>> D = rotation_matrices(R, 4)
        >>> c = torch.randn(2, 3, 9, dtype=torch.float64)  # (2 lightings, RGB, l_max = 2)
        >>> out = apply_blocks(c, D)
        >>> out.shape, bool(torch.allclose(out, rotate(c, R)))
        (torch.Size([2, 3, 9]), True)
    """
    L = _check_channel_coeffs(coeffs)
    _check_blocks(blocks, L)
    for l in range(L + 1):
        if blocks[l].dtype != coeffs.dtype:
            raise TypeError(f"coeffs and blocks must share a dtype, got {coeffs.dtype} and "
                            f"{blocks[l].dtype} (blocks[{l}])")
    batch = check_broadcast("coeffs (*, C, K) and blocks (*, 2l+1, 2l+1)", coeffs.shape[:-2],
                       *(blocks[l].shape[:-2] for l in range(L + 1)))
    out = [coeffs[..., l * l:(l + 1) ** 2] @ blocks[l].mT for l in range(L + 1)]
    return torch.cat([o.expand(*batch, *o.shape[-2:]) for o in out], -1)


def rotate(coeffs: Tensor, R: Tensor, *, orthonormalize: bool = False,
           atol: float = ROTATION_ATOL, compute_dtype: torch.dtype | None = None) -> Tensor:
    """Rotate SH coefficients: ``(*, C, K), (*, 3, 3) → (*, C, K)``.

    The coefficients of ``g(x) = f(Rᵀ x)`` (the function turned by ``R``), band by band
    ``c_l → D_l(R) c_l`` with :func:`rotation_matrices`' convention. Batch dims of
    ``coeffs[..., :, :]`` and ``R[..., :, :]`` broadcast (one lighting into many frames, many
    lightings by one rotation, or one to one). To express coefficients given in a frame A in
    a frame B whose axes are the rows of ``F`` (``v_B = F v_A``), rotate by ``F``.

    ``orthonormalize``, ``atol`` and ``compute_dtype`` as in :func:`rotation_matrices`;
    ``l_max ≤ L_LIMIT = 1000``. Bands up to 16: with one rotation per output the blocks are
    built chunk by chunk and applied at once, never stored for the whole batch; so is the
    gradient w.r.t. ``coeffs`` (a rotation by ``Rᵀ``); a gradient w.r.t. ``R`` goes through
    the stored blocks. Bands above 16: the quarter-turn factorisation applied to the
    coefficients (≈ 2 l² multiply–adds per band and channel, no block built; orthogonal and
    norm-preserving to ≈ 1e-14 in float64 at any ``l``). Batch shapes that do not broadcast
    are a ``ValueError``. Differentiable (first and second order) w.r.t. both.

    Example: the rotated function at ``R d`` is the original at ``d``, and ``Rᵀ`` undoes ``R``:
        >>> from torch_sh import sh_eval
        >>> R = rotation_from_axis_angle(torch.tensor([0.3, -0.2, 0.9], dtype=torch.float64))
        >>> c = torch.randn(3, 16, dtype=torch.float64)  # (C = 3, K = 16): l_max = 3
        >>> d = torch.nn.functional.normalize(torch.randn(5, 3, dtype=torch.float64), dim=-1)
        >>> bool(torch.allclose(sh_eval(rotate(c, R), d @ R.T), sh_eval(c, d)))
        True
        >>> bool(torch.allclose(rotate(rotate(c, R), R.T), c))
        True
    """
    L = _check_channel_coeffs(coeffs)
    _check_matrices(R)
    _check_l_limit(L)
    if coeffs.dtype != R.dtype:
        raise TypeError(f"coeffs and R must share a dtype, got {coeffs.dtype} and {R.dtype}")
    batch = check_broadcast("coeffs (*, C, K) and R (*, 3, 3)", coeffs.shape[:-2], R.shape[:-2])
    R = _prepare(R, orthonormalize)
    atol = _rotation_atol(atol, R.dtype)
    cdt = _compute_dtype(R.dtype, compute_dtype)
    low = min(L, _IR_MAX_L["rotate"])
    c_low = coeffs[..., :(low + 1) ** 2]
    N = math.prod(batch)
    if _needs_grad(R) or N <= 1 or R[..., 0, 0].numel() != N:
        # Rotations shared by several coefficient sets (or a gradient w.r.t. R): build each
        # block once and multiply.
        out = apply_blocks(c_low, _blocks_ir(R, low, cdt, atol)).expand(*batch, *c_low.shape[-2:])
    elif _needs_grad(coeffs):
        out = _RotateCoeffs.apply(c_low, R, atol, cdt)
    else:
        out = _rotate_fused(c_low, R, atol, cdt)
    if L == low or N == 0:
        return out if L == low else coeffs.new_empty(*batch, *coeffs.shape[-2:])
    C, K = coeffs.shape[-2:]
    x = coeffs[..., (low + 1) ** 2:].expand(*batch, C, K - (low + 1) ** 2)
    with torch.set_grad_enabled(_needs_grad(coeffs, R)):
        D1 = _band1(R.expand(*batch, 3, 3).reshape(N, 3, 3), cdt, atol)[0]
        high = _rotate_high(x.reshape(N, C, x.shape[-1]).to(cdt), D1, low + 1).to(coeffs.dtype)
    return torch.cat((out, high.view(*batch, C, x.shape[-1])), -1)


def _rotate_fused(coeffs: Tensor, R: Tensor, atol: float, cdt: torch.dtype) -> Tensor:
    """:func:`rotate` without autograd for one rotation per output: the blocks of each chunk
    are applied as they are made (batch last), never stored."""
    L = l_max_of(coeffs.shape[-1])
    C, K = coeffs.shape[-2:]
    batch = torch.broadcast_shapes(coeffs.shape[:-2], R.shape[:-2])
    N, N_c = math.prod(batch), math.prod(coeffs.shape[:-2])   # C may be 0
    Rf = R.reshape(N, 3, 3)
    shared = N_c == 1
    cf = coeffs.reshape(C, K) if shared else coeffs.expand(*batch, C, K).reshape(N, C, K)
    if _fusable(R, cdt):   # blocks made and applied per lane block, in one kernel (checks R)
        out = _fused.rotation_rotate(cf.reshape(1 if shared else N, C, K).contiguous(),
                                     Rf.contiguous(), atol, cdt)
        return out.view(*batch, C, K)
    out = coeffs.new_empty(N, C, K)
    tables = _tables_as(L, cdt, R.device)
    c_shared = [cf[:, band].to(cdt) for band in _bands(L)] if shared else None
    margins = []
    with torch.no_grad():
        for i0, n, w in _chunks(L, N, cdt, R.device):
            # D(Rᵀ) batch-last is D(R) with rows and columns swapped, [m', m, n]: contracting
            # over m' is then one GEMM with the shared coefficients.
            D1, margin = _band1(Rf[i0:i0 + n], cdt, atol, transpose=True)
            margins.append(margin)
            y = torch.empty(C, K, n, dtype=cdt, device=R.device)     # out chunk, batch last
            if not shared:                                           # (K, C, n), batch last
                ct = torch.empty(K, C, n, dtype=cdt, device=R.device)
                ct.copy_(cf[i0:i0 + n].permute(2, 1, 0))
            for l, Dt in enumerate(_recursion(D1, L, tables, w)):
                r, band = 2 * l + 1, _bands(L)[l]
                if shared:  # y[c, m, n] = Σ_m' c[c, m'] D[m, m'](n)
                    torch.matmul(c_shared[l], Dt.view(r, r * n), out=y[:, band].view(C, r * n))
                else:
                    torch.sum(Dt[:, None] * ct[band, :, None], 0, out=y[:, band])
            out[i0:i0 + n].view(n, C * K).copy_(y.view(C * K, n).T)
    _check_margins(margins, R, atol)
    return out.view(*batch, C, K)


class _RotateCoeffs(torch.autograd.Function):
    """``rotate`` as a linear map of the coefficients (``R`` is data): the backward is the
    rotation by ``Rᵀ`` (``D(R)ᵀ = D(Rᵀ)``) on the same fused path, so no block is stored;
    it is itself differentiable (double backward)."""

    @staticmethod
    def forward(ctx, coeffs, R, atol, cdt):
        ctx.save_for_backward(R)
        ctx.coeffs_shape, ctx.cdt = coeffs.shape, cdt
        return _rotate_fused(coeffs, R, atol, cdt)

    @staticmethod
    def backward(ctx, grad):
        (R,) = ctx.saved_tensors
        g = _RotateCoeffs.apply(grad.contiguous(), R.mT, math.inf, ctx.cdt)
        return g.sum_to_size(ctx.coeffs_shape), None, None, None


def rotate_about_z(coeffs: Tensor, cos_phi: Tensor, sin_phi: Tensor) -> Tensor:
    """Rotate coefficients about ``+z`` by the angle φ given as ``(cos φ, sin φ)``:
    ``(*, C, K), (*), (*) → (*, C, K)``; the coefficients of ``g(w) = f(Rz(−φ) w)`` (f
    turned by ``+φ``, x toward y), equal to ``rotate(coeffs, Rz(φ))`` at O(K) cost.

    Per ``m > 0`` a 2×2 turn of the pair ``(c_m, c_{−m})`` (cos ↔ sin, no Condon–Shortley
    phase): ``c'_m = cos(mφ) c_m − sin(mφ) c_{−m}``, ``c'_{−m} = sin(mφ) c_m + cos(mφ)
    c_{−m}``, from ``Y_lm(Rz(φ) w) = cos(mφ) Y_lm(w) − sin(mφ) Y_l,−m(w)``. ``cos(mφ),
    sin(mφ)`` come from ``(cos φ, sin φ)`` by the Chebyshev recurrence (no trigonometry),
    so ``(cos φ, sin φ)`` may be read off a frame (no ``atan2``, nothing singular); they are
    used as given (not normalised). Their shape broadcasts with ``coeffs.shape[:-2]``.

    The one turn about z of the library (:func:`rotate_z`, the shader's frames, the reduced
    BRDF textures). It works on whole rows ``(l, ±m)`` of the K-major view of ``coeffs``, so
    the result is a view of a K-major tensor (call ``.contiguous()`` if needed).
    Differentiable w.r.t. all three.

    Example: equal to :func:`rotate` by the matrix ``Rz(φ)``:
        >>> phi = torch.tensor(0.7, dtype=torch.float64)
        >>> Rz = rotation_from_axis_angle(torch.stack([0 * phi, 0 * phi, phi]))
        >>> c = torch.randn(3, 16, dtype=torch.float64)
        >>> bool(torch.allclose(rotate_about_z(c, phi.cos(), phi.sin()), rotate(c, Rz)))
        True
    """
    L = _check_channel_coeffs(coeffs)
    dt, dev = coeffs.dtype, coeffs.device
    c = torch.as_tensor(cos_phi, dtype=dt, device=dev)[..., None]   # (*, 1): against C
    s = torch.as_tensor(sin_phi, dtype=dt, device=dev)[..., None]
    zonal, plus, minus = _z_rows(L, dev)
    batch = check_broadcast("coeffs (*, C, K) and cos_phi, sin_phi (*)", coeffs.shape[:-2],
                       c.shape[:-1], s.shape[:-1]) + coeffs.shape[-2:-1]
    extra = len(batch) + 1 - coeffs.ndim                            # cos, sin with more dims
    x = coeffs.reshape((1,) * extra + coeffs.shape).movedim(-1, 0)  # (K, *, C) view
    shape = (x.shape[0], *batch)
    out = torch.empty(shape, dtype=dt, device=dev)
    out.index_copy_(0, zonal, x.index_select(0, zonal).expand(zonal.numel(), *shape[1:]))
    cm, sm = torch.ones_like(c), torch.zeros_like(c)
    for kp, km in zip(plus, minus):                                 # m = 1 … L
        cm, sm = cm * c - sm * s, sm * c + cm * s                   # cos(mφ), sin(mφ)
        bp, bm = x.index_select(0, kp), x.index_select(0, km)
        out.index_copy_(0, kp, (bp * cm - bm * sm).expand(kp.numel(), *shape[1:]))
        out.index_copy_(0, km, (bm * cm + bp * sm).expand(km.numel(), *shape[1:]))
    return out.movedim(0, -1)


def rotate_z(coeffs: Tensor, angle: Tensor) -> Tensor:
    """Deprecated: use ``rotate_about_z(coeffs, angle.cos(), angle.sin())`` (the same
    result; this warns with a :class:`DeprecationWarning`).

    Rotates coefficients about ``+z`` by ``angle`` (radians, x toward y): ``(*, C, K), (*)
    → (*, C, K)``; equal to ``rotate(coeffs, Rz(angle))`` at O(K) cost. ``angle``'s shape
    broadcasts with ``coeffs.shape[:-2]``. Differentiable.

    Example: a quarter turn takes the function ``∝ x`` (``Y_11``) to ``∝ y`` (``Y_1,−1``):
        >>> c = torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=torch.float64)  # (C = 1, K = 4)
        >>> a = torch.tensor(math.pi / 2, dtype=torch.float64)
        >>> rotate_about_z(c, a.cos(), a.sin()).round(decimals=6)
        tensor([[0., 1., 0., 0.]], dtype=torch.float64)
    """
    import warnings

    warnings.warn("rotate_z(coeffs, angle) is deprecated: use rotate_about_z(coeffs, "
                  "angle.cos(), angle.sin())", DeprecationWarning, stacklevel=2)
    _check_channel_coeffs(coeffs)
    angle = torch.as_tensor(angle, dtype=coeffs.dtype, device=coeffs.device)
    check_broadcast("coeffs (*, C, K) and angle (*)", coeffs.shape[:-2], angle.shape)
    return rotate_about_z(coeffs, torch.cos(angle), torch.sin(angle))


@lru_cache(maxsize=16)          # ≤ 16 entries of 8 (L+1)² bytes (int64 indices)
def _z_rows(L: int, device: torch.device) -> tuple[Tensor, tuple, tuple]:
    """Flat indices of the rows ``(l, 0)``, and per ``m = 1 … L`` of ``(l, m)`` and
    ``(l, −m)`` for ``l = m … L``."""
    zonal = torch.tensor([l * (l + 1) for l in range(L + 1)], device=device)
    plus = tuple(torch.tensor([l * (l + 1) + m for l in range(m, L + 1)], device=device)
                 for m in range(1, L + 1))
    minus = tuple(torch.tensor([l * (l + 1) - m for l in range(m, L + 1)], device=device)
                  for m in range(1, L + 1))
    return zonal, plus, minus


def rotate_zonal(zonal: Tensor, axis: Tensor) -> Tensor:
    """Turn a zonal function's axis from ``+z`` to ``axis``: ``(*, C, L+1), (*, 3) → (*, C, K)``.

    ``zonal[..., l]`` is the coefficient ``z_l`` of ``Y_l0``; the result has
    ``c_lm = √(4π/(2l+1)) · z_l · Y_lm(axis)`` (``D_l[m, 0] = √(4π/(2l+1)) Y_lm(R e_z)``), with
    no rotation matrix built. ``axis`` is normalised; batch dims broadcast. Differentiable.

    Example: ``Y_10 ∝ z`` turned to the axis ``+x`` is ``Y_11 ∝ x``; in general it equals
    :func:`rotate` of the zonal coefficients by any ``R`` with ``R e_z = axis``:
        >>> z = torch.tensor([[0.0, 1.0]], dtype=torch.float64)  # (C = 1, L+1 = 2): z_1 = 1
        >>> rotate_zonal(z, torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)).round(decimals=6)
        tensor([[0., 0., 0., 1.]], dtype=torch.float64)
        >>> R = rotation_from_axis_angle(torch.tensor([0.3, -0.2, 0.9], dtype=torch.float64))
        >>> zonal = torch.tensor([[1.0, 0.5, -0.3]], dtype=torch.float64)  # z_0, z_1, z_2
        >>> full = torch.zeros(1, 9, dtype=torch.float64)
        >>> full[:, [0, 2, 6]] = zonal  # flat indices of (l, 0): l(l+1)
        >>> bool(torch.allclose(rotate_zonal(zonal, R[:, 2]), rotate(full, R)))
        True
    """
    check_float_tensor(zonal, "zonal")
    if zonal.ndim < 2 or zonal.shape[-1] == 0:
        raise ValueError(f"zonal must have shape (*, C, L+1) with at least one coefficient z_0 "
                         f"in its last dimension, got {tuple(zonal.shape)}")
    check_dirs(axis, "axis")
    if zonal.dtype != axis.dtype:
        raise TypeError(f"zonal and axis must share a dtype, got {zonal.dtype} and {axis.dtype}")
    check_broadcast("zonal (*, C, L+1) and axis (*, 3)", zonal.shape[:-2], axis.shape[:-1])

    L = zonal.shape[-1] - 1
    Y = sh_basis(axis, L)                                     # (*, K)
    band = torch.tensor([l for l in range(L + 1) for _ in range(2 * l + 1)], device=zonal.device)
    scale = torch.tensor([math.sqrt(4 * math.pi / (2 * l + 1)) for l in range(L + 1)],
                         dtype=zonal.dtype, device=zonal.device)
    return (zonal * scale)[..., band] * Y[..., None, :]
