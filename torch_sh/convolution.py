"""Zonal kernels, convolution by the Funk–Hecke theorem, and SH irradiance.

Convention (see :mod:`torch_sh.basis`): real orthonormal SH, no Condon–Shortley phase, polar
axis ``+z``, flat index ``l(l+1) + m``; coefficients are ``(*, C, K)`` (or ``(*, K)``).

**Kernels are per-band tables ``(L+1,)`` of Funk–Hecke eigenvalues.** A zonal (rotationally
symmetric about its axis) kernel with profile ``h(t)``, ``t = cos γ``, convolved with
``f`` gives ``(h ⋆ f)(n) = ∫ h(n·ω) f(ω) dω``. By the Funk–Hecke theorem this scales band
``l`` of ``f`` by

    λ_l = 2π ∫_{-1}^{1} h(t) P_l(t) dt = sqrt(4π/(2l+1)) · k_l,   k_l = ∫ h(cos θ) Y_l0 dω,

``k_l`` being the zonal SH coefficients of the profile. Every kernel function here returns
``λ_l`` (Ramamoorthi & Hanrahan 2001 write it ``Â_l``); :func:`zonal_convolve` takes
``λ_l`` by default and ``k_l`` with ``normalization="zonal"``.

**Accuracy of the 9-term irradiance** (``irradiance(coeffs, 2)``; measured by
``tests/test_convolution.py::test_realdata_nine_term_error_vs_bruteforce`` against the
brute-force integral of the same map, area-downsampled to 64×128 lat-long / 128×128
angular, over 10⁴ Fibonacci normals; relative error ``|E₉ − E| / E`` per normal and colour):

=========================  ==========  =========
map                        mean rel.   max rel.
=========================  ==========  =========
venice_sunset_1k.hdr       0.020       0.20
rnl_probe.hdr              0.032       0.50
campus_probe.hdr           0.044       0.87
grace_latlong.exr          0.093       1.24
grace_probe.hdr            0.093       1.27
studio_small_03_1k.hdr     0.27        7.0
smooth procedural sky      0.0008      0.025
=========================  ==========  =========

Stated bound (tested: 1.5 × the measured value of each map): mean relative error ≤ 14 % and
max ≤ 190 % for the five natural maps, mean ≤ 41 % / max ≤ 1070 % for the studio; a map not
in the table is held to a mean of 60 % / max 1650 %. R&H's "about 1 % on average" holds for
smooth skies only. Why: the 9-term kernel ``3/32 + t/2 + 15/32 t²`` differs from
``max(t, 0)`` by up to 9.4 % of a point source's peak irradiance (at grazing, ``t = 0``)
and rings to −4 % of it at 122°. On maps lit
by a few compact, bright sources (the studio's soft boxes in a dark room, Grace Cathedral's
windows) that absolute error lands on normals that receive little light, so the error
divided by their small irradiance exceeds 1. Relative to the mean irradiance the same
errors are at most 6–28 %; with more bands they fall fast (l_max = 8: mean 0.15–6 %).

Dtypes (:mod:`torch_sh`): ``coeffs`` and ``kernel`` share one dtype (TypeError naming
both otherwise); float16 / bfloat16 are convolved in float32 and returned in their dtype;
the kernel functions take any floating ``dtype`` (an integer one is a TypeError). The
``window`` tensor of :func:`irradiance` (band factors, like ``dtype=``) is cast.

References: Ramamoorthi & Hanrahan, "An efficient representation for irradiance
environment maps", SIGGRAPH 2001 (A_l, the quadratic form); Ramamoorthi & Hanrahan,
"Frequency space environment map rendering", SIGGRAPH 2002 (Phong lobes); Basri & Jacobs
2003 (Funk–Hecke for Lambertian reflectance).
"""

from __future__ import annotations

import math
from functools import lru_cache

import torch
from torch import Tensor

from ._checks import (
    check_broadcast,
    check_choice,
    check_coeffs,
    check_float_dtype,
    check_float_tensor,
    check_l_max,
    check_real,
    check_same_dtype,
    compute_dtype,
    l_max_of,
)
from ._numerics import gauss_legendre
from .basis import band_index

__all__ = ["clamped_cosine", "phong_lobe", "vmf_lobe", "zonal_convolve", "irradiance",
           "irradiance_matrix", "IRRADIANCE_WINDOWS", "RH_CONSTANTS"]

_NORMALIZATIONS = ("eigenvalue", "zonal")
#: Named windows accepted by :func:`irradiance` (besides a per-band tensor).
IRRADIANCE_WINDOWS = ("nonnegative",)

_Y00 = 0.5 / math.sqrt(math.pi)
_C1 = math.sqrt(3.0 / (4.0 * math.pi))           # Y_1m = _C1 · (y, z, x)
_C2 = 0.5 * math.sqrt(15.0 / math.pi)            # Y_2,-2 = _C2 xy, Y_2,-1 = _C2 yz, Y_21 = _C2 xz
_C20 = 0.25 * math.sqrt(5.0 / math.pi)           # Y_20 = _C20 (3z² − 1)
#: R&H 2001 eq. 12 constants c1…c5, exact (their paper rounds them to
#: 0.429043, 0.511664, 0.743125, 0.886227, 0.247708).
RH_CONSTANTS = (math.pi / 4 * _C2 / 2, math.pi / 3 * _C1, math.pi / 4 * 3 * _C20,
                math.pi * _Y00, math.pi / 4 * _C20)


def _out(table: tuple, dtype, device) -> Tensor:
    check_float_dtype(dtype)
    return torch.tensor(table, dtype=torch.float64).to(dtype=dtype, device=device, copy=True)


# ----------------------------------------------------------------------------- kernels
@lru_cache(maxsize=64)
def _clamped_cosine_table(l_max: int) -> tuple:
    out = []
    for l in range(l_max + 1):
        if l == 0:
            out.append(math.pi)
        elif l == 1:
            out.append(2.0 * math.pi / 3.0)
        elif l % 2:
            out.append(0.0)
        else:
            h = l // 2  # l!/(2^l (h!)²) = binom(l, h)/2^l, exact integer ratio
            out.append(2.0 * math.pi * (-1) ** (h - 1) / ((l + 2) * (l - 1))
                       * (math.comb(l, h) / 2 ** l))
    return tuple(out)


def clamped_cosine(l_max: int, dtype: torch.dtype = torch.float64, device=None) -> Tensor:
    """Funk–Hecke eigenvalues ``A_l`` of the clamped cosine ``h(t) = max(t, 0)``: ``(L+1,)``.

    Convention: ``λ_l`` normalisation (module docstring): irradiance SH are
    ``E_lm = A_l L_lm``. R&H 2001 closed form: ``A_0 = π``, ``A_1 = 2π/3``, ``A_l = 0`` for
    odd ``l > 1`` and, for even ``l ≥ 2``,
    ``A_l = 2π (−1)^{l/2−1} / ((l+2)(l−1)) · l! / (2^l ((l/2)!)²)``
    (``A_2 = π/4``, ``A_4 = −π/24``, ``A_6 = π/64``).

    Example: ``π, 2π/3, π/4, 0, −π/24``:
        >>> clamped_cosine(4)
        tensor([ 3.1416,  2.0944,  0.7854,  0.0000, -0.1309], dtype=torch.float64)
    """
    return _out(_clamped_cosine_table(check_l_max(l_max)), dtype, device)


@lru_cache(maxsize=256)
def _phong_table(exponent: float, l_max: int) -> tuple:
    s = exponent
    # I_l = ∫_0^1 t^s P_l(t) dt:  I_0 = 1/(s+1), I_1 = 1/(s+2), I_l = (s−l+2)/(s+l+1) I_{l−2}
    I = [1.0 / (s + 1.0), 1.0 / (s + 2.0)]
    for l in range(2, l_max + 1):
        I.append((s - l + 2.0) / (s + l + 1.0) * I[l - 2])
    return tuple((s + 1.0) * v for v in I[:l_max + 1])


def phong_lobe(exponent: float, l_max: int, dtype: torch.dtype = torch.float64,
               device=None) -> Tensor:
    """Funk–Hecke eigenvalues of the normalised Phong lobe: ``(L+1,)``.

    Profile ``h(t) = (s+1)/(2π) · max(t, 0)^s`` (``∫ h dω = 1``, so ``λ_0 = 1`` and
    convolution preserves the mean), ``s = exponent ≥ 0`` (real). With
    ``I_l = ∫_0^1 t^s P_l dt`` (``I_0 = 1/(s+1)``, ``I_1 = 1/(s+2)``,
    ``I_l = (s−l+2)/(s+l+1) · I_{l−2}``), ``λ_l = (s+1) I_l`` — for large ``s`` close to
    ``exp(−l²/(2s))`` (Ramamoorthi & Hanrahan 2002). ``s = 1`` gives ``A_l / π``.

    Convention: ``λ_l`` normalisation (module docstring). The lobe is the prefilter of
    the normalised Phong BRDF ``(s+2)/(2π) cosˢ`` without its ``cos θ_i`` factor.

    Example: ``λ_0 = 1`` (the mean is kept) and the bands fall off slowly for ``s = 20``;
    ``s = 1`` is the clamped cosine over π:

        >>> phong_lobe(20.0, 3)
        tensor([1.0000, 0.9545, 0.8696, 0.7557], dtype=torch.float64)
        >>> bool(torch.allclose(phong_lobe(1.0, 4), clamped_cosine(4) / math.pi))
        True
    """
    return _out(_phong_table(check_real(exponent, "exponent"), check_l_max(l_max)), dtype, device)


def _vmf_recurrence(kappa: float, l_max: int) -> tuple:
    """λ_l from the ratios r_l = λ_l/λ_{l−1} = I_{l+½}(κ)/I_{l−½}(κ) by the backward
    recurrence 1/r_l = (2l+1)/κ + r_{l+1} (stable; the tail error decays like
    exp(−N²/κ)), started at N = l_max + 30 + 10√κ: O(√κ) steps."""
    n_top = l_max + 30 + int(10.0 * math.sqrt(kappa))
    r, ratios = 0.0, {}
    for l in range(n_top, 0, -1):
        r = 1.0 / ((2 * l + 1) / kappa + r)
        if l <= l_max:
            ratios[l] = r
    out = [1.0]
    for l in range(1, l_max + 1):
        out.append(out[-1] * ratios[l])
    return tuple(out)


def _vmf_series(kappa: float, l_max: int) -> tuple:
    """λ_l for large κ from the terminating Hankel series of half-integer orders:
    ``I_{l+½}(κ)/I_{½}(κ) = (Σ_k (−1)^k a_k(l) (2κ)^{−k} + O(e^{−2κ})) / (1 − e^{−2κ})``,
    ``a_k(l) = (l+k)!/(k!(l−k)!)``. For ``2κ ≥ l_max(l_max+1)`` the terms shrink by at
    least ``l(l+1)/(2κ) ≤ 1`` each (an alternating, decreasing series, summed until the
    terms fall below 1e-17); ``κ ≥ 20`` makes the ``e^{−2κ}`` terms < 1e-17."""
    scale = 1.0 / -math.expm1(-2.0 * kappa)
    out = []
    for l in range(l_max + 1):
        term, total = 1.0, 1.0
        for k in range(l):
            term *= -(l - k) * (l + k + 1) / ((k + 1) * 2.0 * kappa)
            total += term
            if abs(term) < 1e-17 * abs(total):
                break
        out.append(total * scale)
    return tuple(out)


@lru_cache(maxsize=256)
def _vmf_table(kappa: float, l_max: int) -> tuple:
    if kappa == 0.0:
        return (1.0,) + (0.0,) * l_max
    if kappa >= 20.0 and 2.0 * kappa >= l_max * (l_max + 1):
        return _vmf_series(kappa, l_max)
    return _vmf_recurrence(kappa, l_max)


def vmf_lobe(kappa: float, l_max: int, dtype: torch.dtype = torch.float64,
             device=None) -> Tensor:
    """Funk–Hecke eigenvalues of the normalised von Mises–Fisher (spherical Gaussian) lobe.

    Profile ``h(t) = κ / (4π sinh κ) · exp(κ t)`` (``∫ h dω = 1``), concentration
    ``κ ≥ 0`` (``κ ≈ 1/σ²`` for a Gaussian of angular width σ); ``κ = 0`` is the uniform
    kernel. ``λ_l = I_{l+½}(κ) / I_{½}(κ)`` (modified Bessel functions), ≈
    ``exp(−l(l+1)/(2κ))`` for large κ. Returns ``(L+1,)``, ``λ_l`` normalisation.

    Algorithm: for ``κ ≥ 20`` and ``2κ ≥ l_max(l_max+1)`` the terminating series of the
    half-integer Bessel functions (a few terms each); otherwise the backward recurrence of
    the ratios (``l_max + 30 + 10√κ`` steps, so at most ``≈ 8 l_max`` there). Both agree
    to ~1e-15 where both apply (tested).

    Example: at ``κ = 100`` the bands are close to ``exp(−l(l+1)/200) = 1, 0.990, 0.970,
    0.942``; ``κ = 0`` keeps only the mean:

        >>> vmf_lobe(100.0, 3)
        tensor([1.0000, 0.9900, 0.9703, 0.9415], dtype=torch.float64)
        >>> vmf_lobe(0.0, 2)
        tensor([1., 0., 0.], dtype=torch.float64)
    """
    return _out(_vmf_table(check_real(kappa, "kappa"), check_l_max(l_max)), dtype, device)


@lru_cache(maxsize=64)
def _zonal_scale(l_max: int) -> tuple:
    return tuple(math.sqrt(4.0 * math.pi / (2 * l + 1)) for l in range(l_max + 1))


def zonal_convolve(coeffs: Tensor, kernel: Tensor, normalization: str = "eigenvalue") -> Tensor:
    """Convolve SH coefficients with a zonal kernel: ``(*, K), (*, L'+1) → (*, K)``.

    Band ``l`` of ``coeffs`` is multiplied by ``λ_l`` (Funk–Hecke). ``kernel`` holds per-band
    values for ``l = 0 … L'`` with ``L' ≥ l_max`` of ``coeffs`` (extra bands are ignored);
    its leading dims broadcast against those of ``coeffs`` without K (so a ``(L'+1,)``
    kernel applies to every channel; a ``(C, L'+1)`` kernel to channel ``c`` per row).

    Args:
        normalization: ``"eigenvalue"`` (default): ``kernel[l] = λ_l`` as returned by
            :func:`clamped_cosine`, :func:`phong_lobe`, :func:`vmf_lobe`;
            ``"zonal"``: ``kernel[l] = k_l = ∫ h Y_l0 dω`` (the kernel's own SH
            coefficients), scaled here by ``sqrt(4π/(2l+1))``.

    ``coeffs`` and ``kernel`` share one dtype (TypeError otherwise); float16 / bfloat16
    are computed in float32. Differentiable w.r.t. both ``coeffs`` and ``kernel``.

    Example: a normalised lobe (``λ_0 = 1``) blurs the lighting and keeps its mean ``c_00``:
        >>> from torch_sh.scenes import random_bandlimited
        >>> c = random_bandlimited(2)  # (C=3, K=9)
        >>> blurred = zonal_convolve(c, vmf_lobe(10.0, 2))
        >>> blurred.shape, bool(torch.equal(blurred[:, 0], c[:, 0]))
        (torch.Size([3, 9]), True)
    """
    L = check_coeffs(coeffs)
    check_float_tensor(kernel, "kernel")
    check_same_dtype(("coeffs", coeffs), ("kernel", kernel))
    check_choice(normalization, _NORMALIZATIONS, "normalization")
    if kernel.ndim == 0 or kernel.shape[-1] < L + 1:
        raise ValueError(f"kernel must have shape (*, L'+1) with L' >= l_max = {L} of coeffs, "
                         f"got {tuple(kernel.shape)}")
    check_broadcast(f"kernel {tuple(kernel.shape)} (all but L'+1) and coeffs "
                    f"{tuple(coeffs.shape)} (all but K)", kernel.shape[:-1], coeffs.shape[:-1])
    k = kernel[..., :L + 1]
    if normalization == "zonal":
        k = k * torch.tensor(_zonal_scale(L), dtype=k.dtype, device=k.device)
    return _scale_bands(coeffs, k, L)


def _scale_bands(coeffs: Tensor, k: Tensor, L: int) -> Tensor:
    """``coeffs (*, K) · k[..., l(i)]`` in the compute dtype, returned in coeffs' dtype."""
    cdt = compute_dtype(coeffs.dtype)
    out = coeffs.to(cdt) * k[..., band_index(L, k.device)].to(cdt)
    return out.to(coeffs.dtype)


# ----------------------------------------------------------------------------- irradiance
@lru_cache(maxsize=64)
def _nonnegative_table(l_max: int) -> tuple:
    """λ_l of the kernel ∝ (1 + t)^L scaled to λ_0 = π, by exact Gauss–Legendre."""
    t, w = gauss_legendre(l_max + 2)
    h = (1.0 + t) ** l_max
    P = [t * 0 + 1, t]
    for l in range(1, l_max):
        P.append(((2 * l + 1) * t * P[l] - l * P[l - 1]) / (l + 1))
    lam = [float((w * h * P[l]).sum()) for l in range(l_max + 1)]
    return tuple(math.pi * v / lam[0] for v in lam)


def _irradiance_kernel(L: int, window, dtype, device) -> Tensor:
    if window is None:
        return clamped_cosine(L, dtype, device)
    if isinstance(window, str):
        check_choice(window, IRRADIANCE_WINDOWS, "window")
        return _out(_nonnegative_table(L), dtype, device)
    if not isinstance(window, Tensor):
        raise TypeError(f"window must be None, one of {list(IRRADIANCE_WINDOWS)} or a (L+1,) "
                        f"tensor of band factors, got {type(window).__name__}")
    check_float_tensor(window, "window")
    if window.ndim != 1 or window.shape[0] < L + 1:
        raise ValueError(f"window must be a (L+1,) tensor of band factors with L >= {L}, "
                         f"got {tuple(window.shape)}")
    return clamped_cosine(L, dtype, device) * window[:L + 1].to(dtype)


def irradiance(coeffs: Tensor, l_max: int | None = 2, window=None) -> Tensor:
    """Radiance SH → irradiance SH: ``(*, K) → (*, (l_max+1)²)``, ``E_lm = A_l L_lm``.

    ``E(n) = ∫ L(ω) max(n·ω, 0) dω`` (R&H 2001). Bands above ``l_max`` are dropped
    (``l_max=None`` keeps every band of ``coeffs``); asking for more bands than
    ``coeffs`` has is an error. Units: irradiance of a radiance map (W m⁻² for W m⁻² sr⁻¹);
    diffuse outgoing radiance is ``albedo/π · E``.

    Args:
        window: ``None`` (exact ``A_l``); a ``(L+1,)`` tensor of band factors ``w_l``
            multiplying ``A_l`` (e.g. a deringing window); or ``"nonnegative"``: the
            degree-``l_max`` kernel ``∝ (1 + n·ω)^{l_max}`` with the same ``λ_0 = π``
            (for ``l_max = 2``: ``(π, π/2, π/10)``, i.e. ``w = (1, 0.75, 0.4)``). Its
            response to any non-negative radiance is non-negative (a sum of non-negative
            lobes), at the price of more blur than the clamped cosine: the cure for the
            negative ring of an HDR sun, where clamping only hides it.

    Example: a uniform sky of radiance 1 (``c_00 = √(4π)``) gives ``E = π`` at every normal:
        >>> from torch_sh.basis import sh_eval
        >>> L = torch.zeros(1, 9, dtype=torch.float64)
        >>> L[0, 0] = math.sqrt(4 * math.pi)
        >>> E = irradiance(L)  # (C=1, 9)
        >>> sh_eval(E, torch.randn(4, 3, dtype=torch.float64)).flatten()
        tensor([3.1416, 3.1416, 3.1416, 3.1416], dtype=torch.float64)
    """
    L_in = check_coeffs(coeffs)
    L = L_in if l_max is None else check_l_max(l_max)
    if L > L_in:
        raise ValueError(f"l_max = {L} needs (l_max+1)**2 = {(L + 1) ** 2} coefficients, "
                         f"coeffs has K = {coeffs.shape[-1]}")
    kernel = _irradiance_kernel(L, window, compute_dtype(coeffs.dtype), coeffs.device)
    return _scale_bands(coeffs[..., :(L + 1) ** 2], kernel, L)


def _quadratic_form(e: Tensor) -> Tensor:
    """Irradiance SH (already convolved) ``(*, 9) → (*, 4, 4)`` with E(n) = nᵀ M n."""
    e00, e1m1, e10, e11, e2m2, e2m1, e20, e21, e22 = e.unbind(-1)
    h = 0.5 * _C2
    a = _C1
    m00, m11, m22 = h * e22, -h * e22, 3 * _C20 * e20     # x², y², z²  (R&H's split of
    m01, m02, m12 = h * e2m2, h * e21, h * e2m1           # Y_20 ∝ 3z² − 1: z² and 1)
    m03, m13, m23 = 0.5 * a * e11, 0.5 * a * e1m1, 0.5 * a * e10
    m33 = _Y00 * e00 - _C20 * e20
    rows = [[m00, m01, m02, m03], [m01, m11, m12, m13], [m02, m12, m22, m23],
            [m03, m13, m23, m33]]
    return torch.stack([torch.stack(r, -1) for r in rows], -2)


def irradiance_matrix(coeffs9: Tensor, window=None) -> Tensor:
    """R&H 2001 quadratic form: radiance SH ``(*, C, 9) → (*, C, 4, 4)``.

    ``E(n) = nᵀ M n`` with ``n = (x, y, z, 1)`` a unit normal, equal to the 9-term sum
    ``Σ_{l≤2} A_l L_lm Y_lm(n)`` (eq. 12 of R&H 2001, with the exact constants
    :data:`RH_CONSTANTS` ≈ 0.429043, 0.511664, 0.743125, 0.886227, 0.247708)::

        M = [[ c1 L22,  c1 L2-2, c1 L21, c2 L11],
             [ c1 L2-2, -c1 L22, c1 L2-1, c2 L1-1],
             [ c1 L21,  c1 L2-1, c3 L20, c2 L10],
             [ c2 L11,  c2 L1-1, c2 L10, c4 L00 − c5 L20]]

    ``M`` is symmetric. ``K = 1`` or ``4`` is accepted (the missing bands are zero);
    ``window`` as in :func:`irradiance`. Higher orders have no 4×4 form: use
    :func:`irradiance` and :func:`torch_sh.basis.sh_eval`.

    Example: ``nᵀ M n`` at unit normals equals the 9-term irradiance evaluated there:
        >>> from torch_sh.basis import sh_eval
        >>> from torch_sh.scenes import random_bandlimited
        >>> c = random_bandlimited(2)  # (C=3, 9) radiance SH
        >>> M = irradiance_matrix(c)  # (3, 4, 4)
        >>> n = torch.nn.functional.normalize(torch.randn(5, 3, dtype=torch.float64), dim=-1)
        >>> nh = torch.cat([n, torch.ones(5, 1, dtype=torch.float64)], -1)  # (x, y, z, 1)
        >>> E = torch.einsum("pi,cij,pj->pc", nh, M, nh)  # (5, 3)
        >>> bool(torch.allclose(E, sh_eval(irradiance(c), n)))
        True
    """
    check_coeffs(coeffs9, "coeffs9")
    K = coeffs9.shape[-1]
    if K not in (1, 4, 9):
        raise ValueError(f"coeffs9 must have K = 9 (or 1, 4) coefficients, got K = {K}; "
                         f"truncate with coeffs[..., :9] for the 9-term approximation")
    L = l_max_of(K)
    e = irradiance(coeffs9.to(compute_dtype(coeffs9.dtype)), L, window)
    if K < 9:
        e = torch.nn.functional.pad(e, (0, 9 - K))
    return _quadratic_form(e).to(coeffs9.dtype)
