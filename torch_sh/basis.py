"""Real spherical harmonics: indexing, the basis, evaluation.

Convention (used everywhere in torch_sh):
    * Directions are ``(x, y, z)`` in a right-handed frame, polar axis ``+z``; θ from ``+z``,
      φ from ``+x`` toward ``+y``.
    * Real SH, orthonormal on the sphere (∫ Y_i Y_j dω = δ_ij), **no Condon–Shortley phase**,
      ``m > 0`` ↔ ``cos(mφ)``, ``m < 0`` ↔ ``sin(|m|φ)``:
      ``Y(1,-1) = c·y, Y(1,0) = c·z, Y(1,1) = c·x`` with ``c = sqrt(3/(4π))``
      (Ramamoorthi & Hanrahan 2001; Sloan, "Stupid SH Tricks", 2008).
    * Flat index ``i = l(l+1) + m``, order (l, m) = (0,0), (1,-1), (1,0), (1,1), (2,-2), …;
      ``l_max = L`` gives ``K = (L+1)²`` coefficients.

Algorithm: a Cartesian recurrence, no ``acos``/``atan2`` and no division by sin θ, so the
poles are ordinary points. With ``ρ^m e^{imφ} = (x + iy)^m`` (``C_m + i S_m``) and
``Q̄_l^m`` the normalised associated-Legendre polynomial divided by ``sin^m θ`` (a polynomial
in ``z`` and ``r²``),

    Y_lm = √2 Q̄_l^|m| C_m (m > 0),   Q̄_l^0 (m = 0),   √2 Q̄_l^|m| S_|m| (m < 0)
    Q̄_m^m = √((2m+1)/(2m)) Q̄_{m-1}^{m-1},  Q̄_0^0 = 1/√(4π)
    Q̄_l^m = a_lm z Q̄_{l-1}^m − b_lm r² Q̄_{l-2}^m,
    a_lm = √((4l²−1)/(l²−m²)),  b_lm = √(((l−1)²−m²)(2l+1)/((2l−3)(l²−m²)))

(the fully normalised recurrence, e.g. Limpanuparb & Milthorpe 2014). No quantity
underflows, but ``Q̄_l^m`` grows like ``P̄_l^m / sin^m θ`` near the poles: it passes float32's
range from l = 186 and float64's from l = 1477 (θ ≲ 0.1 from a pole; l = 1608 at 0.3 rad,
1929 at 0.52, none to 2000 beyond 0.8). So float32 inputs with ``l_max >``
:data:`FLOAT32_MAX_L` are computed in float64 (and returned in float32); above l ≈ 1476
rows near the poles are NaN. With ``r²`` kept the
result is the *solid* harmonic ``r^l Y_lm(x/r)``, a homogeneous polynomial: it equals
``Y_lm`` on unit vectors and is 0 for ``l ≥ 1`` at the origin.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from . import _fused
from ._cache import byte_lru_cache
from ._checks import (
    check_broadcast,
    check_coeffs,
    check_dirs,
    check_l_max,
    check_same_dtype,
    compute_dtype,
    flatten_batch,
)
from ._numerics import CHUNK_ELEMENTS

__all__ = ["num_coeffs", "lm_index", "index_lm", "band_index", "normalize_dirs", "sh_basis",
           "sh_eval", "SphericalHarmonics"]

Y00 = 0.5 / math.sqrt(math.pi)
# Scratch of the chunked kernels: a (K, n) block of this many elements (~8 MB in float32)
# stays cache-friendly; n is at least _MIN_CHUNK directions (rows of a high band are
# long anyway) and never more than the call has.
_MIN_CHUNK = 64
#: Bytes one :func:`sh_basis` call may allocate (result, scratch — the fused kernel's
#: tables and per-thread rows included — and, with autograd, the backward's scratch),
#: checked before anything is allocated: above it, MemoryError.
MEMORY_BUDGET = 8 << 30
#: Highest order the fused kernel serves (``csrc/sh_basis.cpp`` refuses more); above it the
#: eager path runs.
_FUSED_MAX_L = 4096
#: Highest order computed in float32 for float32 (and float16/bfloat16) input: above it
#: the rows Q̄ near the poles approach float32's range (1e38 at l ≈ 186), so float64.
FLOAT32_MAX_L = 160
#: Bytes of tables each cache below keeps (least recently used out first): the tables of
#: every order up to ~1400 fit; larger ones are rebuilt per call (a few ms).
_CACHE_BYTES = 32 << 20


# ----------------------------------------------------------------------------- indexing
def num_coeffs(l_max: int) -> int:
    """Number of coefficients ``K = (l_max + 1)²`` of bands ``0 … l_max``.

    Example:
        >>> num_coeffs(0), num_coeffs(2), num_coeffs(8)  # 1 constant, 9 for R&H irradiance
        (1, 9, 81)
    """
    l_max = check_l_max(l_max)
    return (l_max + 1) ** 2


def lm_index(l: int, m: int) -> int:
    """Flat index ``i = l(l+1) + m`` of ``(l, m)``, ``|m| ≤ l``.

    Order: (0,0), (1,-1), (1,0), (1,1), (2,-2), (2,-1), (2,0), (2,1), (2,2), (3,-3), …

    Example:
        >>> lm_index(0, 0), lm_index(1, -1), lm_index(2, 0)  # Y_00, Y_1-1 (∝ y), Y_20
        (0, 1, 6)
    """
    l = check_l_max(l, "l")
    if isinstance(m, bool) or not isinstance(m, int) or abs(m) > l:
        raise ValueError(f"m must be an int with |m| <= l = {l}, got {m!r}")
    return l * (l + 1) + m


def index_lm(i: int) -> tuple[int, int]:
    """Inverse of :func:`lm_index`: flat index ``i`` → ``(l, m)``.

    Example:
        >>> [index_lm(i) for i in range(5)]
        [(0, 0), (1, -1), (1, 0), (1, 1), (2, -2)]
        >>> all(lm_index(*index_lm(i)) == i for i in range(100))
        True
    """
    i = check_l_max(i, "i")
    l = math.isqrt(i)
    return l, i - l * (l + 1)


@byte_lru_cache(16 << 20)
def _band_index(l_max: int, device: torch.device) -> Tensor:
    return torch.repeat_interleave(torch.arange(l_max + 1, device=device),
                                   2 * torch.arange(l_max + 1, device=device) + 1)


def band_index(l_max: int, device=None) -> Tensor:
    """The band ``l`` of every flat coefficient index ``(K,)`` int64, ``K = (l_max+1)²``:
    per-band factors ``f (L+1,)`` apply as ``coeffs * f[band_index(L)]``. Cached; the
    returned tensor is shared, do not modify it in place.

    Example:
        >>> band_index(2).tolist()
        [0, 1, 1, 1, 2, 2, 2, 2, 2]
    """
    return _band_index(check_l_max(l_max), torch.device("cpu" if device is None else device))


# ----------------------------------------------------------------------------- tables
@byte_lru_cache(_CACHE_BYTES)
def _recurrence_tables(l_max: int) -> tuple[Tensor, ...]:
    """float64 recurrence constants on the "doubled" rows m = −l … l of each band.

    Returns ``(a, b, edge)``: ``a[l]`` and ``b[l]`` are ``(2l−1,)`` rows for m = −(l−1)…l−1
    (``b`` is 0 where ``|m| > l−2``); ``edge[l]`` scales ``Q̄_{l-1}^{l-1}`` to ``Q̄_l^l``.
    The √2 of ``m ≠ 0`` is folded into the rows (the recurrence is linear in each m).
    """
    a, b, edge = [None], [None], [None]
    for l in range(1, l_max + 1):
        ms = torch.arange(-(l - 1), l, dtype=torch.float64)
        m2 = ms * ms
        a.append(torch.sqrt((4 * l * l - 1) / (l * l - m2)))
        num = ((l - 1) ** 2 - m2).clamp(min=0) * (2 * l + 1)
        b.append(torch.sqrt(num / ((2 * l - 3) * (l * l - m2))) if l >= 2 else torch.zeros(1))
        e = math.sqrt((2 * l + 1) / (2 * l))
        edge.append(e * math.sqrt(2) if l == 1 else e)  # band 0 → 1 gains the √2 of m ≠ 0
    return tuple(a), tuple(b), tuple(edge)


@byte_lru_cache(_CACHE_BYTES)
def _tables_as(l_max: int, dtype: torch.dtype, device: torch.device):
    a, b, edge = _recurrence_tables(l_max)
    cast = [None] + [t.to(dtype=dtype, device=device)[:, None] for t in a[1:]]
    cast_b = [None] + [t.to(dtype=dtype, device=device)[:, None] for t in b[1:]]
    return cast, cast_b, edge


# ----------------------------------------------------------------------------- kernels
def _pow2_factors(big: Tensor) -> tuple[Tensor, Tensor]:
    """Two powers of two whose product is ``2^-e``, ``e`` the exponent of ``big``
    (``big = f·2^e``, ``f ∈ [½, 1)``; 1 where ``big`` is 0). Each factor is finite in
    ``big``'s dtype (``2^-e`` itself is not for subnormal ``big``: 2^149 in float32), so
    ``v · s1 · s2`` is exact and brings the largest component of ``v`` to ``[½, 1)``."""
    e = torch.frexp(big).exponent
    half = torch.div(e, 2, rounding_mode="floor")
    one = torch.ones_like(big)
    return torch.ldexp(one, -half), torch.ldexp(one, half - e)


def normalize_dirs(dirs: Tensor) -> Tensor:
    """Unit vectors ``dirs / |dirs|``, robust to scale: ``(*, 3) → (*, 3)``.

    The vector is first scaled by the power of two nearest its largest component (exact,
    as two finite factors), so inputs of any finite size — 1e-30, 1e30, subnormal
    (1e-39 in float32, 1e-310 in float64) — neither underflow nor overflow, and then
    divided by its correctly rounded length (≈ 1 ulp; ``rsqrt`` would cost a few). A zero
    vector maps to the zero vector with zero gradient; a row with NaN or ±inf gives a NaN
    row (that row only).

    Example (a 3-4-5 vector, a zero vector, and one whose squared length underflows):
        >>> normalize_dirs(torch.tensor([[3.0, 0.0, 4.0], [0.0, 0.0, 0.0], [1e-30, 0.0, 0.0]]))
        tensor([[0.6000, 0.0000, 0.8000],
                [0.0000, 0.0000, 0.0000],
                [1.0000, 0.0000, 0.0000]])
    """
    return _normalize(dirs, -1)


def _normalize(v: Tensor, dim: int) -> Tensor:
    """:func:`normalize_dirs` along ``dim`` (the diffuse kernel's channels-first planes)."""
    big = v.detach().abs().amax(dim, keepdim=True)
    if v.numel() and bool(((big >= 2.0**-20) & (big <= 2.0**20)).all()):
        # every row's largest component within 2^±20 (no zero, NaN or inf row): its
        # squares neither underflow nor overflow, and scaling by a power of two would
        # change no bit of the quotient: v / |v| directly (a third of the passes)
        return v / (v * v).sum(dim, keepdim=True).sqrt()
    # v · 2^-e by float factors: exact, and differentiable (ldexp's own backward
    # rounds 2^-e to 0 for integer exponents in torch 2.13)
    s1, s2 = _pow2_factors(big)
    u = v * s1 * s2
    n2 = (u * u).sum(dim, keepdim=True)
    n2 = n2 + (n2 - n2)  # an infinite component makes the whole row NaN
    zero = n2 == 0  # NaN compares unequal, so NaN rows stay NaN
    return torch.where(zero, torch.zeros_like(u), u / torch.where(zero, 1, n2).sqrt())


def _solid_reference(xyz: Tensor, l_max: int) -> Tensor:
    """Differentiable out-of-place solid harmonics ``(n, 3) → (n, K)``.

    Same recurrence as the fast path, built band by band without in-place writes, so that
    autograd (including double backward) can go through it.
    """
    x, y, z = xyz.unbind(-1)
    r2 = (x * x + y * y + z * z)[:, None]
    a, b, edge = _tables_as(l_max, xyz.dtype, xyz.device)
    cos, sin = [torch.ones_like(x)], [torch.zeros_like(x)]
    for _ in range(l_max):
        cos, sin = cos + [x * cos[-1] - y * sin[-1]], sin + [x * sin[-1] + y * cos[-1]]
    bands = [torch.full_like(x, Y00)[:, None]]
    for l in range(1, l_max + 1):
        prev = bands[-1]
        inner = prev * z[:, None] * a[l].T
        if l >= 2:
            inner = inner - nn.functional.pad(bands[-2] * r2 * b[l][1:-1].T, (1, 1))
        e = prev[:, :1] * edge[l]
        bands.append(torch.cat([e, inner, e], 1))
    out = []
    for l, q in enumerate(bands):
        phase = torch.stack(sin[l:0:-1] + [torch.ones_like(x)] + cos[1:l + 1], 1)
        out.append(q * phase)
    return torch.cat(out, 1)


def _phase_rows(x: Tensor, y: Tensor, L: int, phase: Tensor) -> Tensor:
    """Fill ``phase`` ``(2L+1, n)`` with rows S_L … S_1, 1, C_1 … C_L, C_m + i S_m = (x+iy)^m."""
    phase[L].fill_(1)
    if L:
        phase[L + 1].copy_(x)
        phase[L - 1].copy_(y)
    for m in range(2, L + 1):
        c, s = phase[L + m - 1], phase[L - m + 1]
        torch.mul(x, c, out=phase[L + m]).addcmul_(y, s, value=-1)
        torch.mul(x, s, out=phase[L - m]).addcmul_(y, c)
    return phase


def _unit_rows(v: Tensor, normalize: bool):
    """Chunk ``(n, 3)`` → contiguous rows ``x, y, z`` (unit if ``normalize``) and ``r²``,
    plus the factors ``(f1, f2)`` with ``1/|v| = f1 · f2`` (0 for a zero vector), each
    finite, for the backward pass (``1/|v|`` itself overflows for subnormal ``v``).

    Scale-robust and ≈ 1 ulp, as :func:`normalize_dirs`.
    """
    x, y, z = (c.contiguous() for c in v.unbind(1))  # ~5× faster than v.T.contiguous()
    if not normalize:
        return x, y, z, x * x + y * y + z * z, None
    s1, s2 = _pow2_factors(torch.maximum(torch.maximum(x.abs(), y.abs()), z.abs()))
    x, y, z = x * s1 * s2, y * s1 * s2, z * s1 * s2
    n2 = x * x + y * y + z * z
    n2 = n2 + (n2 - n2)  # an infinite component makes the whole row NaN
    zero = n2 == 0  # NaN compares unequal, so NaN rows stay NaN
    length = torch.where(zero, 1, n2).sqrt()
    x, y, z = x / length, y / length, z / length
    inv_norm = (torch.where(zero, 0, s1), s2 / length)  # 1/|v| = s1 · s2 / |v·s1·s2|
    return x, y, z, torch.where(zero, 0, 1).to(n2.dtype), inv_norm


def _legendre_rows(z: Tensor, r2: Tensor, L: int, buf: Tensor, phase: Tensor | None) -> Tensor:
    """Fill ``buf`` ``(K, n)`` with the doubled rows ``√2^[m≠0] Q̄_l^|m|`` of every band.

    With ``phase`` given, each band is multiplied by its phase rows as soon as the
    recurrence no longer needs it, so ``buf`` ends up holding the solid harmonics.
    """
    a, b, edge = _tables_as(L, z.dtype, z.device)
    n = z.shape[0]
    buf[0].fill_(Y00)
    for l in range(1, L + 1):
        cur, prev = buf[l * l:(l + 1) ** 2], buf[(l - 1) ** 2:l * l]
        inner = cur[1:-1]
        torch.mul(prev, z, out=inner)
        inner.mul_(a[l])
        if l >= 2:
            prev2 = buf[(l - 2) ** 2:(l - 1) ** 2]
            inner[1:-1].addcmul_(prev2 * r2, b[l][1:-1], value=-1)
        cur[0::2 * l].copy_((prev[0] * edge[l]).expand(2, n))
        if l >= 2 and phase is not None:  # band l-2 is no longer needed: apply its phase
            k = l - 2
            prev2.mul_(phase[L - k:L + k + 1])
    if phase is not None:
        for k in range(max(L - 1, 1), L + 1):
            buf[k * k:(k + 1) ** 2].mul_(phase[L - k:L + k + 1])
    return buf


def _chunks(N: int, K: int):
    chunk = min(N, max(_MIN_CHUNK, CHUNK_ELEMENTS // K))
    return chunk, [(i0, min(chunk, N - i0)) for i0 in range(0, N, chunk)]


def _fused_scratch_bytes(N: int, l_max: int, item: int, backward: bool) -> int:
    """Bytes the fused kernel (``csrc/sh_basis.cpp``) allocates for ``N`` directions besides
    its result: the recurrence tables (triangles of ``L(L+1)/2`` entries: ``a, b``, and
    ``γ, β`` for the backward) and one scratch per task (rows of ``P = 16`` lanes: ``7·16 +
    4 + 5(L+1)`` and the band rows, ``K`` where ``K ≤ 1024`` in the forward, else ``2L+1``;
    as many tasks as threads, fewer for small ``N``). Mirrors the kernel's ``Tables``,
    ``Work`` and ``grain_for``."""
    if N == 0:
        return 0
    L, K, P = l_max, (l_max + 1) ** 2, 16
    tables = (4 if backward else 2) * (L * (L + 1) // 2) + L + 1
    rows = K if K <= 1024 and not backward else 2 * L + 1
    grain = max(1, (1 << 16) // (P * (4 * K if backward else K)))
    tasks = max(1, min(_fused.threads(), -(-N // P) // grain))
    return item * (tables + tasks * P * (7 * 16 + 4 + 5 * (L + 1) + rows))


def _check_memory(N: int, l_max: int, dtype: torch.dtype, result: bool, backward: bool,
                  out_dtype: torch.dtype, fused: bool = False) -> None:
    """MemoryError, before any allocation, if the call would need more than
    :data:`MEMORY_BUDGET` bytes: the ``(N, K)`` result in the compute ``dtype`` (unless
    given) and its copy in ``out_dtype`` if that differs, and the scratch: of the ``fused``
    kernel (:func:`_fused_scratch_bytes`, with ``backward`` its backward's too), else the
    ``(K, n)`` scratch and phase rows of a chunk and with ``backward`` the backward's two
    blocks."""
    K = (l_max + 1) ** 2
    item = torch.empty((), dtype=dtype).element_size()
    copy = torch.empty((), dtype=out_dtype).element_size() if out_dtype != dtype else 0

    def need(n: int) -> int:
        if fused:
            scratch = (_fused_scratch_bytes(n, l_max, item, False)
                       + backward * _fused_scratch_bytes(n, l_max, item, True))
            return item * n * K * result + scratch + copy * n * K
        scratch = (K + 2 * l_max + 1) * (_chunks(n, K)[0] if n else 0)
        return item * (n * K * result + scratch + backward * (2 * scratch)) + copy * n * K

    total = need(N)
    if total > MEMORY_BUDGET:
        lo, hi = 0, N  # the most directions per call within the budget (need grows with n)
        while lo < hi:
            mid = (lo + hi + 1) // 2
            lo, hi = (mid, hi) if need(mid) <= MEMORY_BUDGET else (lo, mid - 1)
        way = f"pass at most {lo} directions per call" if lo else "lower l_max"
        raise MemoryError(
            f"sh_basis at l_max={l_max} for {N} directions ({dtype}) needs about "
            f"{total / 2**30:.2f} GiB (result and scratch), more than "
            f"torch_sh.basis.MEMORY_BUDGET = {MEMORY_BUDGET / 2**30:.2f} GiB: {way}, "
            "or raise the budget")


@torch.no_grad()
def _solid_fast(xyz: Tensor, l_max: int, out: Tensor, normalize: bool = False) -> Tensor:
    """Fill ``out`` ``(N, K)`` with the solid harmonics of ``xyz`` ``(N, 3)``, in place
    (of ``xyz / |xyz|`` with ``normalize``; then the r² of a zero vector is 0, else 1).

    Works on chunks in a transposed ``(K, n)`` scratch so that each vectorised op runs over
    contiguous rows (one row per (l, m)), then writes the chunk with one transpose-copy.
    """
    N, K, L = xyz.shape[0], (l_max + 1) ** 2, l_max
    if N == 0:
        return out
    chunk, spans = _chunks(N, K)
    scratch = xyz.new_empty(K, chunk)
    phase_buf = xyz.new_empty(2 * L + 1, chunk)
    for i0, n in spans:
        x, y, z, r2, _ = _unit_rows(xyz[i0:i0 + n], normalize)
        phase = _phase_rows(x, y, L, phase_buf[:, :n])
        buf = _legendre_rows(z, r2, L, scratch[:, :n], phase)
        if K <= 16:  # few rows: stacking them beats torch's transposed copy (~2× at K = 9)
            torch.stack(buf.unbind(0), 1, out=out[i0:i0 + n])
        else:
            out[i0:i0 + n].copy_(buf.T)
    return out


@byte_lru_cache(_CACHE_BYTES)
def _derivative_tables(l_max: int) -> tuple[tuple[Tensor, ...], tuple[Tensor, ...]]:
    """float64 constants of the derivative identities of the normalised rows.

    ``∂_z Q̄_l^m = γ_lm Q̄_{l-1}^m`` and ``∂_x Q̄_l^m = −x β_lm Q̄_{l-1}^{m+1}`` (likewise y),
    ``γ_lm = √((2l+1)(l−m)(l+m)/(2l−1))``, ``β_lm = √((2l+1)(l−m)(l−m−1)/(2l−1))``
    (Bigi et al., "sphericart", 2023, in our normalisation). ``gamma[l]`` covers doubled
    rows m = −(l−1)…l−1; ``beta[l]`` rows m = −(l−2)…l−2, its m = 0 row divided by √2
    because the stored ``Q̄^{1}`` rows carry the √2 of m ≠ 0.
    """
    gamma, beta = [None], [None]
    for l in range(1, l_max + 1):
        c = (2 * l + 1) / (2 * l - 1)
        m = torch.arange(-(l - 1), l, dtype=torch.float64).abs()
        gamma.append(torch.sqrt(c * (l - m) * (l + m)))
        m = torch.arange(-(l - 2), l - 1, dtype=torch.float64).abs() if l >= 2 else None
        if m is not None:
            bt = torch.sqrt(c * (l - m) * (l - m - 1))
            bt[l - 2] /= math.sqrt(2)
        beta.append(bt if m is not None else torch.zeros(0, dtype=torch.float64))
    return tuple(gamma), tuple(beta)


@torch.no_grad()
def _solid_backward_fast(xyz: Tensor, l_max: int, grad_out: Tensor, normalize: bool = False
                         ) -> Tensor:
    """Vector–Jacobian product ``(N, K) → (N, 3)`` of the solid harmonics, chunked.

    With ``H_l = g_l ⊙ phase_l`` and ``g ⊙ Q`` per band (rows m = −l…l):
    ``∂/∂z = Σ γ Q_{l-1} H_l``, ``∂/∂x = −x Σ β Q_{l-1}^{|m|+1} H_l + Σ_m |m| (gQ)_l C/S_{|m|-1}``,
    and ``∂/∂y`` alike with the roles of C and S exchanged (from ``∂_x C_m = m C_{m-1}``,
    ``∂_y C_m = −m S_{m-1}``, ``∂_x S_m = m S_{m-1}``, ``∂_y S_m = m C_{m-1}``).
    With ``normalize`` the result is carried through ``u = v/|v|``:
    ``∂/∂v = (I − u uᵀ) ∂/∂u / |v|`` (0 for a zero vector).
    """
    N, K, L = xyz.shape[0], (l_max + 1) ** 2, l_max
    grad = xyz.new_zeros(N, 3)
    if N == 0 or L == 0:
        return grad
    dt, dev = xyz.dtype, xyz.device
    gamma, beta = _derivative_tables(L)
    gamma = [None] + [t.to(dtype=dt, device=dev)[:, None] for t in gamma[1:]]
    beta = [None] + [t.to(dtype=dt, device=dev)[:, None] for t in beta[1:]]
    ramp = torch.arange(0, L + 1, dtype=dt, device=dev)[:, None]  # 0 … L
    down = ramp.flip(0)  # L … 0
    chunk, spans = _chunks(N, K)
    scratch, gbuf = xyz.new_empty(K, chunk), xyz.new_empty(K, chunk)
    phase_buf = xyz.new_empty(2 * L + 1, chunk)
    for i0, n in spans:
        x, y, z, r2, inv_norm = _unit_rows(xyz[i0:i0 + n], normalize)
        P = _phase_rows(x, y, L, phase_buf[:, :n])
        Pr = P.flip(0)  # C_L … C_1, 1, S_1 … S_L
        Q = _legendre_rows(z, r2, L, scratch[:, :n], None)
        G = gbuf[:, :n]
        G.copy_(grad_out[i0:i0 + n].T)
        t1, t2x, t2y, t3 = (xyz.new_zeros(n) for _ in range(4))
        for l in range(1, L + 1):
            q, qp, g = Q[l * l:(l + 1) ** 2], Q[(l - 1) ** 2:l * l], G[l * l:(l + 1) ** 2]
            h = g * P[L - l:L + l + 1]
            t3 += (qp * h[1:-1]).mul_(gamma[l]).sum(0)
            if l >= 2:
                qs = torch.cat([qp[:l - 2], qp[l:]])  # Q̄_{l-1}^{|m|+1} on rows m = −(l−2)…l−2
                t1 += (qs * h[2:-2]).mul_(beta[l]).sum(0)
            gq = g * q
            t2x += (gq[l + 1:] * P[L:L + l]).mul_(ramp[1:l + 1]).sum(0)
            t2y += (gq[:l] * Pr[L - l + 1:L + 1]).mul_(down[L - l:L]).sum(0)
            if l >= 2:
                t2x += (gq[:l - 1] * P[L - l + 1:L]).mul_(down[L - l:L - 1]).sum(0)
                t2y -= (gq[l + 2:] * Pr[L + 1:L + l]).mul_(ramp[2:l + 1]).sum(0)
        gx, gy, gz = t2x - x * t1, t2y - y * t1, t3
        if normalize:
            radial = gx * x + gy * y + gz * z
            f1, f2 = inv_norm  # one factor at a time: 0 stays 0, a genuine overflow is ±inf
            gx, gy, gz = ((g - radial * c) * f1 * f2 for g, c in ((gx, x), (gy, y), (gz, z)))
        grad[i0:i0 + n] = torch.stack([gx, gy, gz], 1)
    return grad


def _traced_backward(xyz: Tensor, l_max: int, normalize: bool, grad_out: Tensor) -> Tensor:
    """The gradient w.r.t. ``xyz`` through the out-of-place reference, traced: the backward
    of a double backward (``create_graph=True``), for the chunked and the fused paths."""
    y = _solid_reference(normalize_dirs(xyz) if normalize else xyz, l_max)
    return torch.autograd.grad(y, xyz, grad_out, create_graph=True)[0]


class _SolidHarmonics(torch.autograd.Function):
    """Fast chunked forward and analytic chunked backward (bounded memory); when a graph
    of the backward is requested (double backward) it goes through the reference path."""

    @staticmethod
    def forward(ctx, xyz: Tensor, l_max: int, normalize: bool) -> Tensor:
        out = xyz.new_empty(xyz.shape[0], (l_max + 1) ** 2)
        _solid_fast(xyz, l_max, out, normalize)
        ctx.save_for_backward(xyz)
        ctx.l_max, ctx.normalize = l_max, normalize
        return out

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        (xyz,) = ctx.saved_tensors
        L, normalize = ctx.l_max, ctx.normalize
        if torch.is_grad_enabled():  # create_graph=True: keep the whole computation traced
            return _traced_backward(xyz, L, normalize, grad_out), None, None
        return _solid_backward_fast(xyz, L, grad_out.contiguous(), normalize), None, None


# ----------------------------------------------------------------------------- public
def sh_basis(dirs: Tensor, l_max: int, normalize: bool = True, out: Tensor | None = None
             ) -> Tensor:
    """Real orthonormal SH of bands ``0 … l_max``: ``(*, 3) → (*, K)``, ``K = (l_max+1)²``.

    Convention: see the module docstring (no Condon–Shortley phase, z up, flat index
    ``l(l+1) + m``).

    Args:
        dirs: ``(*, 3)`` float directions, any device (float16/bfloat16 are computed in
            float32, and float32 in float64 above ``l_max =`` :data:`FLOAT32_MAX_L`, then
            returned in their dtype; integers raise TypeError). Non-contiguous and
            broadcast (expanded) inputs are fine.
        l_max: highest band, any ``int ≥ 0``.
        normalize: divide by the length first (robustly, see :func:`normalize_dirs`).
            A zero vector then gives ``Y_00 = 1/√(4π)`` and 0 for every ``l ≥ 1`` (the
            average of each ``Y_lm`` over the sphere), with zero gradient; NaN/inf in a row
            gives NaN in every ``l ≥ 1`` entry of that row only (``Y_00`` is constant).
            With ``normalize=False`` the solid harmonics
            ``|d|^l Y_lm(d/|d|)`` are returned (equal to ``Y_lm`` for unit input), which
            skips one pass for callers whose directions are already unit.
        out: optional preallocated ``(*, K)`` contiguous tensor to fill (no autograd); it
            may share memory with ``dirs`` (``dirs`` is then read from a copy).

    Differentiable (first and second order) w.r.t. ``dirs``; values and gradients are
    finite at the poles and on every axis.

    Example: at +z only ``Y_00 = 1/√(4π) ≈ 0.2821`` and ``Y_10 = √(3/4π) ≈ 0.4886`` are
    non-zero, at +x ``Y_00`` and ``Y_11``; the rows are orthonormal under an exact quadrature
    (``G[i, j] = ∫ Y_i Y_j dω = δ_ij``):

        >>> from torch_sh.projection import project_function
        >>> sh_basis(torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]], dtype=torch.float64), 1)
        tensor([[0.2821, 0.0000, 0.4886, 0.0000],
                [0.2821, 0.0000, 0.0000, 0.4886]], dtype=torch.float64)
        >>> G = project_function(lambda d: sh_basis(d, 2), l_max=2)  # (9, 9)
        >>> bool(torch.allclose(G, torch.eye(9, dtype=torch.float64), atol=1e-12))
        True
    """
    check_dirs(dirs)
    l_max = check_l_max(l_max)
    flat, restore = flatten_batch(dirs, 1)
    K = (l_max + 1) ** 2
    cdt = compute_dtype(dirs.dtype)
    if cdt == torch.float32 and l_max > FLOAT32_MAX_L:
        cdt = torch.float64
    fused = l_max <= _FUSED_MAX_L and _fused.usable(flat.new_empty(0, dtype=cdt))
    if out is not None:
        expected = (*dirs.shape[:-1], K)
        if tuple(out.shape) != expected or out.dtype != dirs.dtype or not out.is_contiguous():
            raise ValueError(f"out must be a contiguous {dirs.dtype} tensor of shape {expected}, "
                             f"got {out.dtype} {tuple(out.shape)}")
        if torch.is_grad_enabled() and flat.requires_grad:
            raise RuntimeError("sh_basis(out=...) does not support autograd; "
                               "call it under torch.no_grad() or without out=")
        half = cdt != dirs.dtype  # half input or a high order: computed apart, then copied
        _check_memory(flat.shape[0], l_max, cdt, half, False, cdt, fused)
        target = out.view(-1, K) if not half else flat.new_empty(flat.shape[0], K, dtype=cdt)
        x = flat.to(cdt)  # fused C++ kernel for CPU float32/float64 where it is built
        if torch.compiler.is_compiling() or (  # (Dynamo cannot trace data_ptr: a copy)
                x.untyped_storage().data_ptr() == target.untyped_storage().data_ptr()):
            x = x.clone()  # out shares memory with dirs: chunks written before others are read
        (_fused.fill if fused else _solid_fast)(x, l_max, target, normalize)
        if half:
            out.view(-1, K).copy_(target)
        return out
    _check_memory(flat.shape[0], l_max, cdt, True,
                  torch.is_grad_enabled() and flat.requires_grad, dirs.dtype, fused)
    x = flat.to(cdt)
    kernel = _fused.FusedSH if fused else _SolidHarmonics
    return restore(kernel.apply(x, l_max, normalize).to(dirs.dtype))


def sh_eval(coeffs: Tensor, dirs: Tensor, normalize: bool = True) -> Tensor:
    """Evaluate SH expansions at directions: ``(*, C, K), (*, 3) → (*, C)``.

    ``f_c(d) = Σ_i coeffs[..., c, i] · Y_i(d)``; batch dims of ``coeffs[..., :, :]`` and
    ``dirs[..., :]`` broadcast. Convention as :func:`sh_basis`. ``coeffs`` and ``dirs``
    share one dtype (float16/bfloat16: computed in float32, returned in it).

    Example: one channel with ``c_00 = 1`` and ``c_10 = 0.5`` is
    ``0.2821 + 0.5·0.4886 = 0.5264`` at +z and ``Y_00 = 0.2821`` alone at +x:

        >>> c = torch.tensor([[1.0, 0.0, 0.5, 0.0]], dtype=torch.float64)  # (C=1, K=4)
        >>> d = torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]], dtype=torch.float64)
        >>> sh_eval(c, d)  # (2 dirs, C=1)
        tensor([[0.5264],
                [0.2821]], dtype=torch.float64)
    """
    L = check_coeffs(coeffs)
    if coeffs.ndim < 2:
        raise ValueError(f"coeffs must have shape (*, C, K), got {tuple(coeffs.shape)}")
    check_dirs(dirs)
    dt = check_same_dtype(("coeffs", coeffs), ("dirs", dirs))
    check_broadcast(f"coeffs (*, C, K) = {tuple(coeffs.shape)} and dirs (*, 3) = "
                    f"{tuple(dirs.shape)}", coeffs.shape[:-2], dirs.shape[:-1])
    cdt = compute_dtype(dt)
    Y = sh_basis(dirs.to(cdt), L, normalize=normalize)
    return torch.matmul(coeffs.to(cdt), Y[..., :, None])[..., 0].to(dt)


class SphericalHarmonics(nn.Module):
    """Module form of :func:`sh_basis`: ``(*, 3) → (*, (l_max+1)²)``.

    Args:
        l_max: highest band, any ``int ≥ 0``.
        normalize: divide the directions by their length first (as :func:`sh_basis`).

    Example:
        >>> Y = SphericalHarmonics(l_max=2)
        >>> Y
        SphericalHarmonics(l_max=2, normalize=True)
        >>> d = torch.randn(4, 5, 3, dtype=torch.float64)
        >>> Y(d).shape, bool(torch.equal(Y(d), sh_basis(d, 2)))
        (torch.Size([4, 5, 9]), True)
    """

    def __init__(self, l_max: int, normalize: bool = True):
        """Store ``l_max`` and ``normalize`` (see the class docstring); no tables."""
        super().__init__()
        self.l_max = check_l_max(l_max)
        self.normalize = normalize

    def forward(self, dirs: Tensor) -> Tensor:
        """:func:`sh_basis` of ``dirs`` ``(*, 3)`` → ``(*, K)``, ``K = (l_max+1)²``."""
        return sh_basis(dirs, self.l_max, normalize=self.normalize)

    def extra_repr(self) -> str:
        return f"l_max={self.l_max}, normalize={self.normalize}"
