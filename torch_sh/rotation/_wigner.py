"""Real Wigner-D band blocks: the Ivanic–Ruedenberg recursion (low bands, and the fused
kernel's) and the quarter-turn factorisation (high bands), and :func:`rotation_matrices`.
The methods and their accuracy: :mod:`torch_sh.rotation`, which re-exports the public
names."""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import torch
from torch import Tensor

from .. import _fused
from .._cache import byte_lru_cache
from .._checks import check_l_max
from .._numerics import CHUNK_ELEMENTS
from ._conversions import (
    ROTATION_ATOL,
    _check_matrices,
    _cof_det,
    _gram_error,
    _polar_step,
    _prepare,
    _rotation_atol,
    check_rotation,
)

# Scratch budget of one chunk of the recursion (elements of Q_l at l = l_max): large enough
# that per-op overhead is small, small enough to stay in cache and bound temporary memory.
_BLOCK_ELEMENTS = {"cpu": CHUNK_ELEMENTS // 4}   # blocks of rotation matrices, by device
_BLOCK_ELEMENTS_DEFAULT = 8 * CHUNK_ELEMENTS       # accelerators: few, large launches
# Permutation (x, y, z) → (y, z, x) of band 1: D_1[i, j] = R[p[i], p[j]].
_P = (1, 2, 0)
# Bands up to _IR_MAX_L[path] come from the Ivanic–Ruedenberg recursion, higher ones from the
# quarter-turn factorisation (stable at every l). Chosen by measurement (float64, 1 thread):
# the recursion's max |D Dᵀ − I| over random rotations is 4e-14 at l = 32, 1.1e-12 at 48,
# 3e-11 at 64 and 5e-8 at 100; building blocks it is ≈ 2× faster than the factorisation at
# l = 64, so "blocks" keeps it while it is accurate to ~1e-12; applied to coefficients the
# factorisation (≈ 2 l² multiply–adds per channel) is faster from l ≈ 16 on.
_IR_MAX_L = {"blocks": 48, "rotate": 16}
#: Highest band of rotation_matrices / rotate: d^l_ll(π/2) = 2^(−l) stays a normal float64.
L_LIMIT = 1000
# |R₂₂| above which a rotation takes the polar Euler chart (:func:`_euler`).
_POLAR = 0.9


# ----------------------------------------------------------------------------- tables
@lru_cache(maxsize=64)          # bands l ≤ _IR_MAX_L: ≤ 7 (2l+1) float64 each
def _ir_table(l: int) -> tuple:
    """float64 Ivanic–Ruedenberg constants of band ``l ≥ 2``: ``(u, c1, c2, c3, c4, s, s_edge)``.

    ``D_l[m, n] = s(n) · Σ_t c_t[m] · P(i_t, a_t(m), n)`` with Ivanic & Ruedenberg's
    ``P(i, a, n) = D_1[i, 0] D_{l-1}[a, n]`` (``|n| < l``; the boundary columns take
    ``D_1[i, ±1]``) and the five terms

        t = u: i = 0, a = m       (rows m = −l+1 … l−1)      U
        t = 1: i = 1, a = m − 1   (rows m = −l+2 … l)       V (m > 0), W (m < 0)
        t = 2: i = 1, a = m + 1   (rows m = −l … l−2)       V (m ≤ 0), W (m > 0)
        t = 3: i = −1, a = 1 − m  (rows m = −l+2 … l)       V (m > 0), W (m < 0)
        t = 4: i = −1, a = −1 − m (rows m = −l … l−2)       V (m ≥ 0), W (m < 0)

    each a ``(2l−1,)`` vector over its rows. ``s = 1/√den(n)``, ``den = (l+n)(l−n)`` for
    ``|n| < l`` (``s``, ``(2l−1,)``) and ``2l(2l−1)`` for ``n = ±l`` (``s_edge``). u, v, w and
    the V, W cases (m = 0, ±1 included) are those of the paper with the 1998 errata.
    """
    c = {t: [0.0] * (2 * l + 1) for t in "u1234"}
    for m in range(-l, l + 1):
        am, d0 = abs(m), float(m == 0)
        v = 0.5 * math.sqrt((1 + d0) * (l + am - 1) * (l + am)) * (1 - 2 * d0)
        w = -0.5 * math.sqrt(max(l - am - 1, 0) * (l - am)) * (1 - d0)
        d1 = float(am == 1)
        c["u"][m + l] = math.sqrt((l + m) * (l - m))
        if m == 0:                          # V = P(1, 1) + P(-1, -1)
            c["2"][m + l] = c["4"][m + l] = v
        elif m > 0:                         # V = √(1+δ) P(1, m−1) − (1−δ) P(-1, 1−m)
            c["1"][m + l] = v * math.sqrt(1 + d1)
            c["3"][m + l] = -v * (1 - d1)
            c["2"][m + l] = c["4"][m + l] = w   # W = P(1, m+1) + P(-1, −m−1)
        else:                               # V = (1−δ) P(1, m+1) + √(1+δ) P(-1, −m−1)
            c["2"][m + l] = v * (1 - d1)
            c["4"][m + l] = v * math.sqrt(1 + d1)
            c["1"][m + l] = w                   # W = P(1, m−1) − P(-1, 1−m)
            c["3"][m + l] = -w
    rows = {"u": slice(1, -1), "1": slice(2, None), "2": slice(None, -2), "3": slice(2, None),
            "4": slice(None, -2)}
    t = [torch.tensor(c[k][rows[k]], dtype=torch.float64) for k in "u1234"]
    n = torch.arange(-(l - 1), l, dtype=torch.float64)
    return (*t, ((l + n) * (l - n)).rsqrt(), 1.0 / math.sqrt(2 * l * (2 * l - 1)))


@lru_cache(maxsize=64)
def _tables_as(l_max: int, dtype: torch.dtype, device: torch.device) -> tuple:
    """Per band ``l ≥ 2``: :func:`_ir_table` cast to ``dtype``/``device``, the five row
    vectors shaped ``(2l−1, 1, 1)`` and ``s`` ``(2l−1, 1)`` for broadcasting over
    ``[row, column, batch]``, then the reversed row order of band ``l − 1``. Private (never
    handed to callers): shared, not copied."""
    out = [None, None]
    for l in range(2, l_max + 1):
        *rows, s, e = _ir_table(l)
        rows = [r.to(dtype=dtype, device=device)[:, None, None] for r in rows]
        rev = torch.arange(2 * l - 2, -1, -1, device=device)
        out.append((*rows, s.to(dtype=dtype, device=device)[:, None], e, rev))
    return tuple(out)


# ----------------------------------------------------------------------------- quarter turns
def _delta_quadrant(l: int) -> np.ndarray:
    """``Δ[m, m'] = d^l_{mm'}(π/2)``, ``m, m' = 0 … l`` (complex basis, Condon–Shortley), float64.

    Column ``m'`` is the eigenvector of ``J_x`` for the eigenvalue ``m'`` (``J_x Δ = Δ J_z``), so
    ``Δ[m−1] = (2m' Δ[m] − √((l−m)(l+m+1)) Δ[m+1]) / √((l+m)(l−m+1))`` from the exact top row
    ``Δ[l, m'] = (−1)^(l−m') 2^(−l) √C(2l, l+m')`` downward. That is the stable direction: it
    grows out of the region ``m² > l(l+1) − m'²`` where the column is exponentially small and
    never recurs into it (the negative rows follow by symmetry). The result is orthogonal to
    ≈ 2e-14 at l = 256 and 5e-14 at l = 1000 (``2^(−l)`` stays a normal float up to there).
    """
    top, n = np.empty(l + 1), math.comb(2 * l, l)
    for k in range(l + 1):           # 2^(−l) √C(2l, l+k), rounded once (exact integers)
        e = max(0, (n.bit_length() - 120) // 2)
        top[k] = (-1.0) ** (l - k) * math.ldexp(math.sqrt(n >> (2 * e)), e - l)
        n = n * (l - k) // (l + k + 1)
    m = np.arange(l + 1.0)
    up, down = np.sqrt((l - m) * (l + m + 1)), np.sqrt((l + m) * (l - m + 1))
    Q = np.empty((l + 1, l + 1))
    Q[l], nxt = top, np.zeros(l + 1)
    for i in range(l, 0, -1):
        Q[i - 1] = (2 * m * Q[i] - up[i] * nxt) / down[i]
        nxt = Q[i]
    return Q


def _quarter_turn_np(l: int) -> tuple[np.ndarray, np.ndarray]:
    """float64 ``J = D_l(Rx(−90°))`` of band ``l ≥ 1`` as its two parity blocks ``(J_E, J_O)``.

    ``J`` commutes with the reflection ``x → −x``, under which ``Y_lm`` is even for
    ``m ≥ 0`` even and ``m < 0`` odd (class E, one member per ``k = |m| = 0 … l``) and odd
    otherwise (class O, ``k = 1 … l``); ``J_E[i, j]``, ``J_O[i, j]`` are indexed by
    ``k``. From the complex matrix: ``J = Re(T conj(𝒟) Tᴴ)`` with ``𝒟[m, m'] = i^(m−m')
    d^l_{m'm}(π/2)`` (``Rx(θ) = Rz(−90°) Ry(θ) Rz(90°)``, ``d(−β) = d(β)ᵀ``) and ``T`` the
    complex-to-real map of :mod:`torch_sh.basis` (no Condon–Shortley phase). Each real entry
    is ``c · Δ[j, i]`` for a small exact ``c`` summed over the supports ``±i``, ``±j`` of T's
    rows, using ``Δ[−a, b] = (−1)^(l−b) Δ[a, b]`` and ``Δ[a, −b] = (−1)^(l+a) Δ[a, b]``.
    """
    Q = _delta_quadrant(l)
    ipow = np.array([1, 1j, -1, -1j])
    rep = np.arange(5)                   # c depends on k only through k = 0 and k mod 4
    out = []
    for k0, odd_sign in ((0, -1), (1, 1)):       # E: a = +k (k even) / −k (k odd); O: opposite
        sa = np.where(rep % 2 == 0, -odd_sign, odd_sign)        # sign of the real index a
        par = (-1.0) ** rep
        # T[a, s k] / w for s = ±1 (w = 1/√2, or 1 at k = 0 where only s = +1 exists)
        t = {1: np.where(rep == 0, 1, np.where(sa > 0, par, -1j * par)),
             -1: np.where(rep == 0, 0, np.where(sa > 0, 1, 1j))}
        i, j = rep[:, None], rep[None, :]
        c = 0
        for s in (1, -1):
            for s2 in (1, -1):
                sig = ((-1.0) ** (l + i) if s2 < 0 else 1) * ((-1.0) ** (l + j) if s < 0 else 1)
                c = c + t[s][:, None] * ipow[(s2 * j - s * i) % 4] * sig * np.conj(t[s2])[None]
        c = c.real * np.where((i > 0) & (j > 0), 0.5, np.where((i > 0) | (j > 0), 0.5 ** 0.5, 1))
        k = np.arange(k0, l + 1)
        r = np.where(k == 0, 0, (k - 1) % 4 + 1)
        out.append(c[r[:, None], r[None, :]] * Q[k0:, k0:].T)
    return out[0], out[1]


#: Per-band quarter-turn tables of every (band, dtype, device) in use, bounded to 128 MiB in
#: all: every band up to l = 290 at once in float64 (≈ 2 (l+1)³/3 · 8 bytes).
_QUARTER_BYTES = 128 << 20


@byte_lru_cache(_QUARTER_BYTES)
def _quarter_turn(l: int, dtype: torch.dtype, device: torch.device) -> tuple:
    """``J = D_l(Rx(−90°))`` of band ``l ≥ 1`` in the *sorted order* of the band, cached.

    Sorted order: ``[k = 0 | A | B]``, ``A`` the class-E and ``B`` the class-O members (see
    :func:`_quarter_turn_np`) of ``k = 2, 4, … , 1, 3, …`` (same k at ``A[t]`` and ``B[t]``),
    so a turn about z mixes ``A[t]`` with ``B[t]`` and ``J`` is four dense square blocks
    (``J_E[i, j] ≠ 0`` only for ``i + j ≡ l``, ``J_O`` for ``i + j ≡ l + 1``, mod 2).
    Returns ``(perm, inv, k, sign, blocks)``: ``v_sorted = v[..., perm]``, ``v = v_sorted[...,
    inv]``, ``k`` and ``(−1)^k`` ``(l,)`` of ``A``/``B`` in ``dtype``, and ``blocks`` a tuple
    of ``(dst, src, M)``: ``(J v)[dst] = M v[src]`` with ``dst``, ``src`` slices.
    """
    JE, JO = _quarter_turn_np(l)
    ev, od = list(range(2, l + 1, 2)), list(range(1, l + 1, 2))
    kA = ev + od
    e_pos = [l] + [(q if q % 2 == 0 else -q) + l for q in kA]
    o_pos = [(-q if q % 2 == 0 else q) + l for q in kA]
    perm = torch.tensor(e_pos + o_pos, device=device)
    ne = len(ev) + 1                                  # |E_ev|: k = 0, 2, 4, …
    sl = {"Ee": slice(0, ne), "Eo": slice(ne, l + 1), "Oe": slice(l + 1, l + ne),
          "Oo": slice(l + ne, 2 * l + 1)}
    kE, kO = {"Ee": [0] + ev, "Eo": od}, {"Oe": ev, "Oo": od}
    flip = l % 2 == 1                                 # J maps parity p to p + l (E)
    pairs = (("Ee", "Eo" if flip else "Ee"), ("Eo", "Ee" if flip else "Eo"),
             ("Oe", "Oe" if flip else "Oo"), ("Oo", "Oo" if flip else "Oe"))
    blocks = []
    for dst, src in pairs:
        J, ks, off = (JE, kE, 0) if dst[0] == "E" else (JO, kO, 1)
        M = J[np.ix_(np.array(ks[dst], dtype=int) - off, np.array(ks[src], dtype=int) - off)]
        blocks.append((sl[dst], sl[src], torch.from_numpy(np.ascontiguousarray(M)).to(
            dtype=dtype, device=device)))
    k = torch.tensor(kA, dtype=dtype, device=device)
    return (perm, torch.argsort(perm), k, 1 - 2 * (k % 2), tuple(blocks))




def _compute_dtype(dtype: torch.dtype, compute_dtype: torch.dtype | None) -> torch.dtype:
    if compute_dtype is None:
        return torch.float64 if dtype in (torch.float32, torch.float16, torch.bfloat16) else dtype
    if not (isinstance(compute_dtype, torch.dtype) and compute_dtype.is_floating_point):
        raise TypeError(f"compute_dtype must be a floating torch.dtype or None, got "
                        f"{compute_dtype!r}")
    return compute_dtype



# ----------------------------------------------------------------------------- recursion
def _band1(R: Tensor, dtype: torch.dtype, atol: float, transpose: bool = False
           ) -> tuple[Tensor, Tensor]:
    """``(n, 3, 3)`` rotations → ``(D_1, margin)``: ``D_1`` batch-last ``(3, 3, n)`` in
    ``dtype`` (of ``Rᵀ`` with ``transpose``), projected onto SO(3) in float64 by two Newton
    polar steps (exact to rounding for inputs orthonormal to ~1e-5); ``margin`` (0-d) is
    ``min(atol − max|RᵀR − I|, det R)`` over the chunk: the input is valid iff it is > 0
    (NaN is not)."""
    X = R.reshape(-1, 9).T.index_select(0, _perm9(R.device)).to(torch.float64).view(3, 3, -1)
    c, det = _cof_det(X)
    margin = torch.minimum(atol - _gram_error(X), det).min()
    X = _polar_step(0.5 * (X + c / det))
    return (X.transpose(0, 1) if transpose else X).to(dtype).contiguous(), margin


@lru_cache(maxsize=8)
def _perm9(device: torch.device) -> Tensor:
    """Flat index of ``D_1[i, j] = R[p[i], p[j]]`` in a row-major 3×3 matrix."""
    return torch.tensor([3 * _P[i] + _P[j] for i in range(3) for j in range(3)], device=device)


def _recursion(D1: Tensor, l_max: int, tables: tuple, work: Tensor | None = None):
    """Yield ``D_l`` batch-last ``(2l+1, 2l+1, n)`` for ``l = 0 … l_max`` from ``D_1``.

    Band ``l``: ``Q_i = A_i D_{l-1}`` (``i = −1, 0, 1``; a constant mixing of rows, five
    shifted products, the reflected terms read from the reversed rows of ``D_{l-1}``), then
    ``D_l[:, n] = Σ_i D_1[i, 0] s(n) Q_i[:, n]`` on the inner columns and the two boundary
    columns from ``Q_i[:, ±(l−1)]`` and ``D_1[i, ±1]``.
    With ``work`` (a flat scratch of :func:`_work_size` elements; no autograd) every band is
    written into it and ``D_l`` is overwritten two bands later; without it every tensor is
    new and the computation is differentiable (first and higher order).
    """
    n = D1.shape[-1]
    yield D1.new_ones(1, 1, n)
    if l_max == 0:
        return
    yield D1
    fast = work is not None
    grad = not fast and _needs_grad(D1)
    a_minus, a_plus = D1[:, 0, None], D1[:, 2, None]   # D_1[i, ∓1]: (3, 1, n)
    off_Q = 3 * (2 * l_max + 1) * (2 * l_max - 1) * n
    off_D = off_Q + (2 * l_max - 1) ** 2 * n
    prev = D1
    for l in range(2, l_max + 1):
        u, c1, c2, c3, c4, s, s_edge, rev = tables[l]
        k, r = 2 * l - 1, 2 * l + 1
        if fast:
            Q = work[:3 * r * k * n].view(3, r, k, n)
            D = work[off_D + (l % 2) * r * r * n:][:r * r * n].view(r, r, n)
        else:
            Q, D = D1.new_empty(3, r, k, n), D1.new_empty(r, r, n)
        if fast:
            prev_f = work[off_Q:off_Q + k * k * n].view(k, k, n)
            torch.index_select(prev, 0, rev, out=prev_f)
        else:
            prev_f = prev.flip(0)
        # Q_0[m] = u D[m];  Q_1[m] = c1 D[m−1] + c2 D[m+1];  Q_{-1}[m] = c3 D[1−m] + c4 D[−1−m]
        Q[1, ::r - 1].zero_()
        _mul_into(Q[1, 1:-1], u, prev, grad)
        for i, src, lo_c, hi_c in ((2, prev, c1, c2), (0, prev_f, c3, c4)):
            _mul_into(Q[i, :-2], hi_c, src, grad)
            Q[i, -2:].zero_()
            Q[i, 2:].addcmul_(lo_c, src)
        W = D1[:, 1, None, :] * s                       # D_1[i, 0] s(n): (3, 2l−1, n)
        _mul_into(D[:, 1:-1], W[0], Q[0], grad)
        D[:, 1:-1].addcmul_(W[1], Q[1]).addcmul_(W[2], Q[2])
        first, last = Q[:, :, 0], Q[:, :, -1]           # Q_i[:, ∓(l−1)]: (3, 2l+1, n)
        ep, em = a_plus * s_edge, a_minus * s_edge
        # n = −l: Σ_i D_1[i,1] Q_i[:, 1−l] + D_1[i,−1] Q_i[:, l−1];  n = +l: the rotated pair
        _sum_into(D[:, 0], ep * first + em * last, grad)
        _sum_into(D[:, -1], ep * last - em * first, grad)
        yield D
        prev = D


def _sum_into(dst: Tensor, x: Tensor, grad: bool) -> None:
    if grad:
        dst.copy_(x.sum(0))
    else:
        torch.sum(x, 0, out=dst)


def _mul_into(dst: Tensor, a: Tensor, b: Tensor, grad: bool) -> None:
    """``dst[...] = a * b`` without a temporary, or through autograd when ``grad``."""
    if grad:
        dst.copy_(a * b)
    else:
        torch.mul(a, b, out=dst)


def _work_size(l_max: int, n: int) -> int:
    k, r = 2 * l_max - 1, 2 * l_max + 1
    return (3 * r * k + k * k + 2 * r * r) * n


@lru_cache(maxsize=64)          # 64 tuples of L+1 slices
def _bands(l_max: int) -> tuple[slice, ...]:
    """Flat-index slices of bands ``0 … l_max``."""
    return tuple(slice(l * l, (l + 1) ** 2) for l in range(l_max + 1))


def _needs_grad(*ts: Tensor) -> bool:
    return torch.is_grad_enabled() and any(t.requires_grad for t in ts)


# ----------------------------------------------------------------------------- quarter turns
def _euler(D1: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """z-y-z angles of rotations in two charts: batch-last band-1 blocks ``D1`` ``(3, 3, n)``
    (exact rotations) → ``(α, β, γ, polar)``, each ``(n,)``.

    ``R = Rz(α) Ry(β) Rz(γ)`` where ``|R₂₂| ≤ _POLAR``; elsewhere (``polar``, ``R e_z`` near
    ``±e_z``, where α and γ are ill-defined) ``Rx(90°) R = Rz(α) Ry(β) Rz(γ)``. So
    ``sin β ≥ √(1 − 0.9²) ≈ 0.44`` in both charts: the angles are well conditioned and every
    derivative is finite (identity and half turns included)."""
    R = D1[[2, 0, 1]][:, [2, 0, 1]]                    # R[a, b] = D_1[p⁻¹(a), p⁻¹(b)]
    polar = R[2, 2].detach().abs() > _POLAR
    R = torch.where(polar, torch.stack((R[0], -R[2], R[1])), R)   # rows of Rx(90°) R
    alpha = torch.atan2(R[1, 2], R[0, 2])
    gamma = torch.atan2(R[2, 1], -R[2, 0])
    beta = torch.atan2(torch.hypot(R[0, 2], R[1, 2]), R[2, 2])
    return alpha, beta, gamma, polar


def _turn(v: Tensor, C: Tensor, S: Tensor, dim: int = 0) -> Tensor:
    """``Z(φ) v`` along ``dim`` of band vectors in sorted order (:func:`_quarter_turn`):
    ``A' = C A − S B``, ``B' = S A + C B`` with ``C = cos(kφ)``, ``S = (−1)^k sin(kφ)``
    (the 2×2 turn of ``(c_m, c_−m)`` of :func:`rotate_about_z` in the E/O members)."""
    l = (v.shape[dim] - 1) // 2
    a, b = v.narrow(dim, 1, l), v.narrow(dim, l + 1, l)
    if _needs_grad(v, C, S):
        return torch.cat((v.narrow(dim, 0, 1), C * a - S * b, S * a + C * b), dim)
    out = torch.empty_like(v)
    out.narrow(dim, 0, 1).copy_(v.narrow(dim, 0, 1))
    torch.mul(C, a, out=out.narrow(dim, 1, l)).addcmul_(S, b, value=-1)
    torch.mul(S, a, out=out.narrow(dim, l + 1, l)).addcmul_(C, b)
    return out


def _quarter_rows(v: Tensor, blocks: tuple, transpose: bool = False) -> Tensor:
    """``J v`` (``Jᵀ v``) for band rows ``v`` ``(..., 2l+1)`` in sorted order."""
    parts = [(s, d, M) for d, s, M in blocks] if transpose else [(d, s, M.mT) for d, s, M in blocks]
    parts.sort(key=lambda p: p[0].start)
    return torch.cat([v[..., src] @ M for _, src, M in parts], -1)


def _quarter_lead(T: Tensor, blocks: tuple) -> Tensor:
    """``J T`` on the leading dim of a contiguous ``(2l+1, ...)`` stack: one GEMM per block."""
    rest = T.shape[1:]
    return torch.cat([(M @ T[src].reshape(M.shape[1], -1)).view(-1, *rest)
                      for _, src, M in blocks], 0)


def _angle_tables(kx: Tensor, sign: Tensor) -> tuple[Tensor, Tensor]:
    """``cos(kφ)``, ``(−1)^k sin(kφ)`` from the products ``kφ``."""
    return kx.cos(), kx.sin() * sign


def _rotate_high(x: Tensor, D1: Tensor, l0: int) -> Tensor:
    """Bands ``l0 … L`` of :func:`rotate` by the quarter-turn factorisation: ``x`` ``(N, C,
    K_hi)`` holds them, ``D1`` ``(3, 3, N)`` the exact band-1 blocks; differentiable.

    Per band, ``c → Z(α) J Z(β) Jᵀ Z(γ) c`` (then ``J c`` for the polar chart): two products
    with the four dense blocks of ``J`` and three O(l) turns, ≈ 2 l² multiply–adds per
    channel against (2l+1)² for applying a built block."""
    alpha, beta, gamma, polar = _euler(D1)
    idx = polar.nonzero().squeeze(1)
    ang = torch.stack((gamma, beta, alpha), -1)[:, :, None]         # (N, 3, 1)
    out, off, l = [], 0, l0
    while off < x.shape[-1]:
        perm, inv, k, sign, blocks = _quarter_turn(l, x.dtype, x.device)
        v = x[..., off:off + 2 * l + 1].index_select(-1, perm)
        C, S = _angle_tables(ang[..., None] * k, sign)             # (N, 3, 1, l)
        v = _quarter_rows(_turn(v, C[:, 0], S[:, 0], -1), blocks, transpose=True)
        v = _turn(_quarter_rows(_turn(v, C[:, 1], S[:, 1], -1), blocks), C[:, 2], S[:, 2], -1)
        if idx.numel() == v.shape[0]:
            v = _quarter_rows(v, blocks)
        elif idx.numel():
            v = v.index_copy(0, idx, _quarter_rows(v.index_select(0, idx), blocks))
        out.append(v.index_select(-1, inv))
        off, l = off + 2 * l + 1, l + 1
    return torch.cat(out, -1)


def _blocks_high(D1: Tensor, l0: int, l_max: int) -> list[Tensor]:
    """Blocks ``D_l`` ``(n, 2l+1, 2l+1)`` for ``l = l0 … l_max`` from the exact band-1 blocks
    ``D1`` ``(3, 3, n)``: ``D_l = Z(α) J Z(β) Jᵀ Z(γ)`` (``J D_l`` in the polar chart), batch
    last, chunk by chunk. ``Z(β) Jᵀ`` is one product per entry (``Jᵀ`` maps A to E and B to
    O), ``J ·`` one GEMM per block of ``J`` over all columns of a chunk, and the outer turns
    are row mixings (of the transpose for ``Z(γ)``). Differentiable."""
    alpha, beta, gamma, polar = _euler(D1)
    n, dt, dev = D1.shape[-1], D1.dtype, D1.device
    budget = _BLOCK_ELEMENTS.get(dev.type, _BLOCK_ELEMENTS_DEFAULT)
    grad = _needs_grad(D1)
    out = []
    for l in range(l0, l_max + 1):
        perm, inv, k, sign, blocks = _quarter_turn(l, dt, dev)
        r, kc, sc = 2 * l + 1, k[:, None], sign[:, None]
        Jt = D1.new_zeros(r, r)
        for d, s, M in blocks:
            Jt[s, d] = M.T
        j0, JAE, JBO = Jt[0, :l + 1, None], Jt[1:l + 1, :l + 1, None], Jt[l + 1:, l + 1:, None]
        flat = (inv * r + inv[:, None]).view(-1)        # D[i, j] = (Dᵀ sorted)[inv j, inv i]
        chunk, parts = max(1, budget // (r * r)), []
        D = None if grad else D1.new_empty(n, r, r)
        for i0 in range(0, n, chunk):
            sl = slice(i0, i0 + chunk)
            m = min(chunk, n - i0)
            C, S = (t[:, None] for t in _angle_tables(kc * beta[sl], sc))     # (l, 1, m)
            X = torch.cat((torch.cat((j0.expand(l + 1, m), j0.new_zeros(l, m)))[None],
                           torch.cat((C * JAE, -S * JBO), 1), torch.cat((S * JAE, C * JBO), 1)))
            C, S = (t[:, None] for t in _angle_tables(kc * alpha[sl], sc))
            T = _turn(_quarter_lead(X, blocks), C, S)         # Z(α) J Z(β) Jᵀ
            C, S = (t[:, None] for t in _angle_tables(kc * gamma[sl], sc))
            T = _turn(T.transpose(0, 1).contiguous(), C, -S)  # its transpose, times Z(γ)ᵀ
            idx = polar[sl].nonzero().squeeze(1)
            if idx.numel():                                   # Dᵀ Jᵀ in the polar chart
                T = T.index_copy(2, idx, _quarter_lead(T.index_select(2, idx).transpose(
                    0, 1).contiguous(), blocks).transpose(0, 1))
            T = T.reshape(r * r, m).index_select(0, flat).T
            if grad:
                parts.append(T)
            else:
                D[sl].view(m, r * r).copy_(T)
        out.append(D if D is not None else torch.cat(parts).view(n, r, r))
    return out


# ----------------------------------------------------------------------------- public
def rotation_matrices(R: Tensor, l_max: int, *, orthonormalize: bool = False,
                      atol: float = ROTATION_ATOL, compute_dtype: torch.dtype | None = None
                      ) -> list[Tensor]:
    """Real Wigner-D band blocks of rotations: ``(*, 3, 3) → [(*, 2l+1, 2l+1) for l ≤ l_max]``.

    Convention: ``Y(R x) = D(R) Y(x)`` with ``Y = sh_basis`` as a column, i.e.
    ``sh_basis(x @ Rᵀ)[..., band l] = sh_basis(x)[..., band l] @ D_l(R)ᵀ``; rotating a function
    by ``R`` (``g(x) = f(Rᵀx)``) maps coefficients ``c_l → D_l c_l``. Block ``l`` is indexed
    ``[..., m, m']``, ``m, m' = −l … l`` (see the module docstring).

    Args:
        R: ``(*, 3, 3)`` rotation matrices acting on column vectors, float32/float64.
        l_max: highest band (``0 ≤ l_max ≤ L_LIMIT = 1000``). Bands above 48 come from the
            quarter-turn factorisation (module docstring), orthogonal to ≈ 1e-14 in float64.
        orthonormalize: project ``R`` onto the nearest rotation first
            (:func:`nearest_rotation`) instead of checking it.
        atol: without ``orthonormalize``, ``max|RᵀR − I|`` allowed (``ValueError`` beyond it
            or for ``det R ≤ 0``). Accepted matrices are projected onto SO(3) in float64
            (two Newton steps of the polar decomposition), so ``D`` is that of the nearest
            rotation (the gradient w.r.t. ``R`` is tangent to SO(3)).
        compute_dtype: dtype of the computation; default float64 for float32 input (float32
            orthogonality error ≲ 1e-7 at any ``l``), else the input's dtype. Pass
            ``torch.float32`` for speed (≈ 1.3–1.5× on CPU): the error then grows to
            ≈ 1e-6 at l = 16 and 1e-5 at l = 32.

    Returns:
        A list of ``l_max + 1`` contiguous tensors in ``R``'s dtype and device.

    Differentiable (first and second order) w.r.t. ``R``; never builds a ``(K, K)`` matrix
    (see :func:`blocks_to_dense`).

    Example: the blocks are orthogonal, band 1 is ``R`` in the order (y, z, x), and
    ``sh_basis(x @ Rᵀ) = sh_basis(x) @ Dᵀ`` band by band (here band 2, flat indices 4…8):
        >>> R = rotation_from_axis_angle(torch.tensor([0.3, -0.2, 0.9], dtype=torch.float64))
        >>> D = rotation_matrices(R, 3)
        >>> [tuple(b.shape) for b in D], all(bool(torch.allclose(b @ b.mT, torch.eye(
        ...     len(b), dtype=torch.float64))) for b in D)
        ([(1, 1), (3, 3), (5, 5), (7, 7)], True)
        >>> from torch_sh import sh_basis
        >>> x = torch.nn.functional.normalize(torch.randn(5, 3, dtype=torch.float64), dim=-1)
        >>> bool(torch.allclose(D[1], R[[1, 2, 0]][:, [1, 2, 0]])), bool(torch.allclose(
        ...     sh_basis(x @ R.T, 2)[:, 4:], sh_basis(x, 2)[:, 4:] @ D[2].T))
        (True, True)
    """
    _check_matrices(R)
    l_max = check_l_max(l_max)
    _check_l_limit(l_max)
    R = _prepare(R, orthonormalize)
    return _blocks(R, l_max, _compute_dtype(R.dtype, compute_dtype),
                   _rotation_atol(atol, R.dtype))


def _blocks(R: Tensor, l_max: int, cdt: torch.dtype, atol: float) -> list[Tensor]:
    """:func:`rotation_matrices` after the argument checks: the recursion in ``cdt`` up to
    ``_IR_MAX_L``, the quarter-turn factorisation above."""
    low = min(l_max, _IR_MAX_L["blocks"])
    out = _blocks_ir(R, low, cdt, atol)
    if l_max == low or R.numel() == 0:
        return out + [R.new_empty(*R.shape[:-2], 2 * l + 1, 2 * l + 1)
                      for l in range(low + 1, l_max + 1)]
    with torch.set_grad_enabled(_needs_grad(R)):
        D1 = _band1(R.reshape(-1, 3, 3), cdt, atol)[0]       # validated by _blocks_ir
        high = _blocks_high(D1, low + 1, l_max)
    return out + [D.to(R.dtype).reshape(*R.shape[:-2], *D.shape[1:]).contiguous() for D in high]


def _blocks_ir(R: Tensor, l_max: int, cdt: torch.dtype, atol: float) -> list[Tensor]:
    """:func:`rotation_matrices` by the recursion in ``cdt`` (checks ``R`` against ``atol``)."""
    batch, N = R.shape[:-2], R[..., 0, 0].numel()
    Rf = R.reshape(N, 3, 3)
    if N == 0:
        return [R.new_empty(*batch, 2 * l + 1, 2 * l + 1) for l in range(l_max + 1)]
    if not _needs_grad(R) and _fusable(R, cdt):   # the same recursion in one C++ kernel
        out = _fused.rotation_blocks(Rf.contiguous(), l_max, atol, cdt)  # checks R
        return [o.view(*batch, *o.shape[1:]) for o in out]
    tables = _tables_as(l_max, cdt, R.device)
    if _needs_grad(R):
        D1, margin = _band1(Rf, cdt, atol)
        if not margin > 0:
            check_rotation(R, atol)
        return [D.permute(2, 0, 1).to(R.dtype).reshape(*batch, *D.shape[:2]).contiguous()
                for D in _recursion(D1, l_max, tables)]
    out = [R.new_empty(N, 2 * l + 1, 2 * l + 1) for l in range(l_max + 1)]
    margins = []
    with torch.no_grad():
        for i0, n, w in _chunks(l_max, N, cdt, R.device):
            D1, margin = _band1(Rf[i0:i0 + n], cdt, atol)
            margins.append(margin)
            for l, D in enumerate(_recursion(D1, l_max, tables, w)):
                r = 2 * l + 1
                out[l][i0:i0 + n].view(n, r * r).copy_(D.view(r * r, n).T)
    _check_margins(margins, R, atol)
    return [o.view(*batch, *o.shape[1:]) for o in out]


def _fusable(R: Tensor, cdt: torch.dtype) -> bool:
    """Whether the fused kernel (``csrc/rotation.cpp``, family ``"rotation"``) serves
    rotations ``R`` computed in ``cdt``: CPU float32/float64 with ``cdt`` float64, or
    float32 in float32 (callers take it only where no autograd graph is needed)."""
    return ((cdt == torch.float64 or cdt == R.dtype == torch.float32)
            and _fused.usable(R, "rotation"))


def _check_margins(margins: list[Tensor], R: Tensor, atol: float) -> None:
    """One synchronisation for the whole batch; on failure the full check names the culprit."""
    if not (margins[0] if len(margins) == 1 else torch.stack(margins).min()) > 0:
        check_rotation(R, atol)


def _chunks(l_max: int, N: int, dtype: torch.dtype, device: torch.device):
    """Yield ``(start, size, work)`` over ``N`` rotations, ``work`` a scratch for
    :func:`_recursion` reused by every chunk."""
    per = max(1, 3 * (2 * l_max - 1) * (2 * l_max + 1))
    budget = _BLOCK_ELEMENTS.get(torch.device(device).type, _BLOCK_ELEMENTS_DEFAULT)
    chunk = max(64, min(N, budget // per))
    work = torch.empty(_work_size(l_max, chunk), dtype=dtype, device=device)
    for i0 in range(0, N, chunk):
        n = min(chunk, N - i0)
        yield i0, n, work[:_work_size(l_max, n)]


def blocks_to_dense(blocks: list[Tensor]) -> Tensor:
    """Dense block-diagonal ``(*, K, K)`` matrix of band blocks (for inspection and tests).

    Example: an orthogonal ``(9, 9)`` matrix that rotates ``(C, K)`` coefficients as ``c @ Mᵀ``:
        >>> R = rotation_from_axis_angle(torch.tensor([0.3, -0.2, 0.9], dtype=torch.float64))
        >>> M = blocks_to_dense(rotation_matrices(R, 2))
        >>> c = torch.randn(3, 9, dtype=torch.float64)
        >>> M.shape, bool(torch.allclose(M @ M.T, torch.eye(9, dtype=torch.float64)))
        (torch.Size([9, 9]), True)
        >>> bool(torch.allclose(c @ M.T, rotate(c, R)))
        True
    """
    L = len(blocks) - 1
    K = (L + 1) ** 2
    b0 = blocks[0]
    out = b0.new_zeros(*b0.shape[:-2], K, K)
    for l, D in enumerate(blocks):
        s = slice(l * l, (l + 1) ** 2)
        out[..., s, s] = D
    return out


def _check_l_limit(l_max: int) -> None:
    if l_max > L_LIMIT:
        raise ValueError(f"rotations support l_max <= {L_LIMIT} (the float64 quarter-turn tables "
                         f"underflow beyond), got l_max = {l_max}")
