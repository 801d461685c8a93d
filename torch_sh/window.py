"""Windowing (band-wise tapering) of SH coefficients and automatic deringing.

A truncated SH series of a function with sharp features rings (Gibbs): an HDR sun gives a
negative halo, and the irradiance made from it can go negative. A window multiplies band
``l`` by a factor ``σ_l`` (a zonal filter, so it commutes with rotations):
``c'_lm = σ_l c_lm``, ``(*, C, K) → (*, C, K)``.

Windows (``w`` is the width, default ``l_max + 1``; ``σ_l = 0`` for ``l ≥ w``):

* ``"hann"``: ``σ_l = (1 + cos(π l / w)) / 2`` (Hann window; Sloan 2008, "Stupid
  Spherical Harmonics (SH) Tricks", §"Windowing").
* ``"lanczos"``: ``σ_l = sinc(l / w) = sin(π l / w) / (π l / w)`` (Lanczos σ-factors,
  Lanczos 1956, *Applied Analysis* ch. IV; Sloan 2008).
* ``"sinc4"``: ``σ_l = sinc⁴(l / w)``, the Lanczos factor to the fourth power. In 1-D it
  is the spectrum of the cubic B-spline (four boxes convolved), a non-negative kernel:
  less ringing than Lanczos at the price of more blur.
* ``"laplacian"``: ``σ_l = 1 / (1 + λ l²(l+1)²)``, the minimiser of
  ``∫ (f − g)² + λ ∫ (Δg)²`` since ``Δ Y_lm = −l(l+1) Y_lm`` (Sloan 2008, §"Windowing";
  no width, ``λ ≥ 0``). Its kernel (the Green's function of ``1 + λΔ²``) has negative
  side lobes of its own.
* ``"gaussian"``: ``σ_l = exp(−λ l(l+1))``, the heat kernel of the sphere at time ``λ``
  (diffusion ``∂f/∂t = Δf``; the spherical analogue of a Gaussian blur, e.g. Chung 2007,
  "Heat kernel smoothing on unit sphere"). Its kernel is positive everywhere, so it only
  rings where it truncates (no width, ``λ ≥ 0``).
* ``"auto"``: the weakest window of a family (``family="laplacian"`` by default, or
  ``"gaussian"``; smallest ``λ``, found by bisection in ``log λ``) that makes the
  reconstruction non-negative on a check grid (:func:`dering_lambda`); by default the
  *irradiance* ``E_lm = A_l σ_l c_lm``, with the
  clamped-cosine ``A_l`` of Ramamoorthi & Hanrahan 2001 (``A_0 = π``, ``A_1 = 2π/3``,
  ``A_l = 0`` for odd ``l > 1``, ``A_l = 2π (−1)^{l/2−1}/((l+2)(l−1)) · l!/(2^l ((l/2)!)²)``
  for even ``l``) from :func:`torch_sh.convolution.clamped_cosine`.

Convention: real orthonormal SH, no Condon–Shortley phase, flat index ``l(l+1) + m``
(:mod:`torch_sh.basis`); ``σ_0 = 1`` for every window, so the mean is kept.
Dtypes (:mod:`torch_sh`): a ``lam`` tensor shares the dtype of ``coeffs``; float16 /
bfloat16 coefficients are windowed in float32 and returned in their dtype.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ._cache import byte_lru_cache
from ._checks import (
    check_choice,
    check_coeffs,
    check_finite,
    check_float_dtype,
    check_float_tensor,
    check_l_max,
    check_same_dtype,
    compute_dtype,
)
from ._numerics import gauss_legendre
from .basis import band_index, sh_basis
from .convolution import clamped_cosine

__all__ = ["WINDOWS", "window_factors", "window", "dering_lambda"]

WINDOWS = ("hann", "lanczos", "sinc4", "laplacian", "gaussian", "auto")
_TARGETS = ("irradiance", "radiance")
_FAMILIES = ("laplacian", "gaussian")   # the windows of one parameter λ that "auto" searches


def _width(width, l_max: int) -> float:
    if width is None:
        return float(l_max + 1)
    if isinstance(width, bool) or not isinstance(width, (int, float)) or not width > 0:
        raise ValueError(f"width must be a number > 0, got {width!r}")
    return float(width)


def window_factors(kind: str, l_max: int, *, width=None, lam=None, dtype=torch.float64,
                   device=None) -> Tensor:
    """Band factors ``σ_l``, ``l = 0 … l_max``: ``(L+1,)``, or ``(*, L+1)`` for a ``lam``
    tensor ``(*)``. ``kind`` is one of ``"hann"``, ``"lanczos"``, ``"sinc4"`` (with
    ``width``), ``"laplacian"`` or ``"gaussian"`` (with ``lam``); formulas in the module
    docstring.

    Example: Hann of width 4 is ``(1 + cos(πl/4))/2``; the Laplacian ``1/(1 + λ l²(l+1)²)``:
        >>> window_factors("hann", 3)
        tensor([1.0000, 0.8536, 0.5000, 0.1464], dtype=torch.float64)
        >>> window_factors("laplacian", 2, lam=0.01)
        tensor([1.0000, 0.9615, 0.7353], dtype=torch.float64)
    """
    check_choice(kind, WINDOWS[:-1], "kind")
    L = check_l_max(l_max)
    check_float_dtype(dtype)
    l = torch.arange(L + 1, dtype=torch.float64, device=device)
    if kind in _FAMILIES:
        if lam is None:
            raise ValueError(f"the {kind!r} window needs lam (a float or tensor >= 0)")
        if width is not None:
            raise ValueError(f"the {kind!r} window takes lam, not width")
        if isinstance(lam, Tensor):
            check_float_tensor(lam, "lam")
            check_finite(lam, "lam")
            if bool((lam.detach() < 0).any()):
                raise ValueError(f"lam must be >= 0, got a minimum of {float(lam.min()):.3g}")
            lam = lam[..., None].to(torch.float64)
        elif not isinstance(lam, (int, float)) or not lam >= 0 or math.isinf(lam):
            raise ValueError(f"lam must be a finite number >= 0, got {lam!r}")
        return _family_factors(kind, lam, l * (l + 1)).to(dtype)
    if lam is not None:
        raise ValueError(f"the {kind!r} window takes width, not lam")
    x = l / _width(width, L)
    if kind == "hann":
        s = 0.5 * (1 + torch.cos(math.pi * x))
    else:
        s = torch.sinc(x) ** (1 if kind == "lanczos" else 4)
    return torch.where(x < 1, s, torch.zeros_like(s)).to(dtype)


def _family_factors(kind: str, lam, ll: Tensor) -> Tensor:
    """``σ`` of the one-parameter windows at ``ll = l(l+1)``: Laplacian or heat kernel."""
    return 1 / (1 + lam * ll ** 2) if kind == "laplacian" else torch.exp(-lam * ll)


def _apply(coeffs: Tensor, factors: Tensor, L: int) -> Tensor:
    cdt = compute_dtype(coeffs.dtype)
    f = factors.to(cdt)[..., band_index(L, coeffs.device)]
    if f.ndim > 1:  # per-map factors (*, K) → (*, 1, K) against (*, C, K)
        f = f[..., None, :]
    return (coeffs.to(cdt) * f).to(coeffs.dtype)


@byte_lru_cache(256 << 20)
def _check_grid(L: int, n: int) -> tuple[Tensor, Tensor]:
    """float64 directions ``(P, 3)`` of a Gauss–Legendre (n) × uniform (2n) grid plus the
    poles, and the basis ``(K, P)`` on them."""
    t = torch.tensor(gauss_legendre(n)[0])
    phi = 2 * math.pi * (torch.arange(2 * n, dtype=torch.float64) + 0.5) / (2 * n)
    st = torch.sqrt(1 - t * t)[:, None]
    d = torch.stack(torch.broadcast_tensors(st * torch.cos(phi), st * torch.sin(phi),
                                            t[:, None]), -1).reshape(-1, 3)
    d = torch.cat([d, torch.tensor([[0.0, 0, 1], [0, 0, -1]], dtype=torch.float64)])
    return d, sh_basis(d, L).T.contiguous()


def _minimum(c: Tensor, L: int, n: int, d: Tensor, Y: Tensor, starts: int = 2,
             steps: int = 30) -> Tensor:
    """Minimum over the sphere and channels of ``Σ c_k Y_k``: ``(B, C, K) → (B,)``.

    Grid minimum, then a pattern search from the ``starts`` lowest grid nodes of each
    channel: 8 neighbours on a tangent circle of radius ρ (from the grid spacing), move to
    the best, halve ρ when the centre is best. Converges to the local minimum near each
    start to ~ρ_final² (ρ_final = spacing · 2^-steps when it keeps halving). ``d, Y``: the
    check grid (:func:`_check_grid`) on ``c``'s device.
    """
    v = c @ Y                                                     # (B, C, P)
    k = min(starts, v.shape[-1])
    best_v, idx = v.topk(k, dim=-1, largest=False)
    p = d[idx]                                                    # (B, C, k, 3)
    rho = torch.full(p.shape[:-1], math.pi / n, dtype=c.dtype, device=c.device)
    ang = torch.arange(8, dtype=c.dtype, device=c.device) * (math.pi / 4)
    ca, sa = torch.cos(ang), torch.sin(ang)
    ez = torch.tensor([0.0, 0, 1], dtype=c.dtype, device=c.device)
    ex = torch.tensor([1.0, 0, 0], dtype=c.dtype, device=c.device)
    for _ in range(steps):
        a = torch.where(p[..., 2:].abs() < 0.9, ez, ex)
        t1 = torch.nn.functional.normalize(torch.linalg.cross(p, a), dim=-1)
        t2 = torch.linalg.cross(p, t1)
        off = ca[:, None] * t1[..., None, :] + sa[:, None] * t2[..., None, :]
        q = torch.nn.functional.normalize(p[..., None, :] + rho[..., None, None] * off, dim=-1)
        vq = (sh_basis(q, L) * c[:, :, None, None, :]).sum(-1)    # (B, C, k, 8)
        mv, mi = vq.min(-1)
        better = mv < best_v
        p = torch.where(better[..., None], q.gather(-2, mi[..., None, None].expand(
            *mi.shape, 1, 3))[..., 0, :], p)
        best_v = torch.minimum(best_v, mv)
        rho = torch.where(better, rho, rho / 2)
    return torch.minimum(v.amin(-1), best_v.amin(-1)).amin(-1)


def dering_lambda(coeffs: Tensor, target: str = "irradiance", n_check: int | None = None,
                  iters: int = 40, *, family: str = "laplacian") -> Tensor:
    """Smallest ``λ`` of a window ``family`` making each map's reconstruction non-negative.

    ``coeffs (*, C, K) → λ (*)``, one ``λ`` per map shared by its C channels (so colours
    are filtered alike). ``target``: ``"irradiance"`` (``E_lm = A_l σ_l c_lm``, clamped
    cosine ``A_l``, R&H 2001) or ``"radiance"`` (``σ_l c_lm``). ``family``:
    ``"laplacian"`` (Sloan 2008) or ``"gaussian"`` (the heat kernel). The Laplacian
    kernel has negative lobes of its own, so on a map with a point-like light (a sun,
    Grace Cathedral's windows) its ``λ`` stops falling with ``l_max``: ≈ 0.33 for a point
    light and 0.175 for Grace Cathedral's radiance at every order from 8 to 64, which
    keeps bands 0–2 only. The heat kernel is positive, so only its truncation rings and
    its ``λ`` falls with ``l_max`` (Grace: half of band 3 kept at ``l_max = 8``, of band
    23 at 64). Non-negativity (down to ``−10⁻⁹`` of the channel's mean, float64
    rounding) is checked
    on a Gauss–Legendre ``n_check × 2 n_check`` grid plus both poles (default
    ``n_check = 2 l_max + 8``) refined by a pattern search from the two lowest nodes of
    each channel (a separate dip narrower than the grid spacing π/n_check can escape);
    ``λ = 0`` where the map already passes (an identically zero channel passes). ``λ`` is
    bracketed by ×4 steps from 1e-8 and
    bisected in ``log λ`` (``iters`` steps) on the grid alone, then stepped up by ×1.25
    and bisected again (``iters // 3`` steps, relative precision ~3e-5 for the default)
    with the refined minimum; the returned end of the bracket always passes. Raises
    ValueError at once for NaN or inf coefficients, and for a map with a channel whose
    mean ``c_00`` is < 0, or = 0 while the channel is not identically zero (of the
    target): it is negative somewhere for every λ, so no window fixes it.

    Example: a point light at +z truncated at ``l_max = 4`` rings negative; ``λ ≈ 0.32``
    is the weakest Laplacian window that removes it, ``λ ≈ 0.21`` the weakest heat kernel:

        >>> c = sh_basis(torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), 4)[None]  # (1, 25)
        >>> round(float(dering_lambda(c, target="radiance")), 2)
        0.32
        >>> round(float(dering_lambda(c, target="radiance", family="gaussian")), 2)
        0.21
    """
    return _dering_lambda(coeffs, target, n_check, iters, family).to(coeffs.dtype)


@torch.no_grad()
def _dering_lambda(coeffs: Tensor, target: str, n_check, iters: int,
                   family: str = "laplacian") -> Tensor:
    """:func:`dering_lambda` in float64."""
    L = check_coeffs(coeffs)
    check_choice(target, _TARGETS, "target")
    check_choice(family, _FAMILIES, "family")
    if coeffs.ndim < 2:
        raise ValueError(f"coeffs must have shape (*, C, K), got {tuple(coeffs.shape)}")
    check_finite(coeffs, "coeffs")
    n = 2 * L + 8 if n_check is None else check_l_max(n_check, "n_check")
    if n < 1:
        raise ValueError(f"n_check must be >= 1, got {n_check!r}")
    batch = coeffs.shape[:-2]
    c = coeffs.detach().to(torch.float64).reshape(-1, *coeffs.shape[-2:])
    if target == "irradiance":
        c = c * clamped_cosine(L, device=c.device)[band_index(L, c.device)]
    c00 = c[..., 0]
    hopeless = (c00 < 0) | ((c00 == 0) & (c[..., 1:] != 0).any(-1))      # (B, C)
    if bool(hopeless.any()):
        i, j = (int(k) for k in torch.nonzero(hopeless)[0])
        raise ValueError(f"map {i} (flattened batch index), channel {j} has mean c_00 = "
                         f"{float(coeffs.reshape(-1, *coeffs.shape[-2:])[i, j, 0]):.3g} <= 0 "
                         f"and is not identically zero ({target}): it is negative somewhere "
                         "for every λ, so no window makes it non-negative")
    ll = torch.arange(L + 1, dtype=torch.float64, device=c.device)
    ll = (ll * (ll + 1))[band_index(L, c.device)]
    # float64 rounding of a sum that peaks ~K times its mean: a heat kernel's e^-80 at the
    # antipode of a point light reads as -1e-16; 1e-9 of the mean is no visible dip
    floor = -1e-9 * c00.amin(-1) / math.sqrt(4 * math.pi)                 # (B,)

    def scaled(lam: Tensor) -> Tensor:
        return c * _family_factors(family, lam[:, None, None], ll)

    def grid_ok(lam: Tensor) -> Tensor:
        return (scaled(lam) @ Y).amin((1, 2)) >= floor

    def ok(lam: Tensor) -> Tensor:
        return _minimum(scaled(lam), L, n, d, Y) >= floor

    def bisect(test, lo: Tensor, hi: Tensor, steps: int) -> tuple[Tensor, Tensor]:
        for _ in range(steps):
            mid = torch.where(lo > 0, torch.sqrt(lo * hi), hi / 4)
            g = test(mid)
            hi, lo = torch.where(g, mid, hi), torch.where(g, lo, mid)
        return lo, hi

    d, Y = (t.to(c.device) for t in _check_grid(L, n))
    zero = torch.zeros(c.shape[0], dtype=torch.float64, device=c.device)
    good0 = ok(zero)
    # phase 1, on the grid alone (a necessary condition, so its λ is a lower bound)
    hi, lo = torch.full_like(zero, 1e-8), torch.zeros_like(zero)
    for _ in range(200):
        g = grid_ok(hi) | good0
        if bool(g.all()):
            break
        lo, hi = torch.where(g, lo, hi), torch.where(g, hi, hi * 4)
    lo, hi = bisect(grid_ok, lo, hi, iters)
    # phase 2, with the refined minimum: step up from the grid's answer, then bisect
    lo = torch.where(lo > 0, lo, hi / 4)
    for _ in range(200):
        g = ok(hi) | good0
        if bool(g.all()):
            break
        lo, hi = torch.where(g, lo, hi), torch.where(g, hi, hi * 1.25)
    lo, hi = bisect(ok, lo, hi, max(1, iters // 3))
    return torch.where(good0, zero, hi).reshape(batch)


def window(coeffs: Tensor, kind: str, *, width=None, lam=None, target: str = "irradiance",
           n_check: int | None = None, family: str = "laplacian") -> Tensor:
    """Apply a window to SH coefficients: ``(*, C, K) → (*, C, K)``, ``c'_lm = σ_l c_lm``.

    ``kind``: one of :data:`WINDOWS` (formulas and citations in the module docstring).
    ``width`` (hann, lanczos, sinc4; default ``l_max + 1``), ``lam`` (laplacian, gaussian:
    a float or a ``(*)`` tensor, one per map), ``target`` / ``n_check`` / ``family`` (auto:
    see :func:`dering_lambda`). Differentiable w.r.t. ``coeffs`` (and a tensor ``lam``); for
    ``"auto"`` the found ``λ`` is held constant.

    Example: the point light at +z truncated at ``l_max = 4`` dips to −0.30 (its peak is
    ``25/(4π) = 1.99``); Hann leaves −0.03 and ``"auto"`` nothing below 0 (3 decimals):

        >>> from torch_sh.projection import render_latlong
        >>> c = sh_basis(torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), 4)[None]  # (1, 25)
        >>> def lowest(c): return round(float(render_latlong(c, 32, 64).min()), 3)
        >>> lowest(c), lowest(window(c, "hann")), lowest(window(c, "auto", target="radiance"))
        (-0.302, -0.031, 0.0)
    """
    L = check_coeffs(coeffs)
    check_choice(kind, WINDOWS, "kind")
    check_choice(family, _FAMILIES, "family")
    if family != "laplacian" and kind != "auto":
        raise ValueError(f"family is the 'auto' window's, got family={family!r} with "
                         f"kind={kind!r}")
    if kind == "auto":
        if width is not None or lam is not None:
            raise ValueError("the 'auto' window takes neither width nor lam")
        lam = _dering_lambda(coeffs, target, n_check, 40, family)   # float64, held constant
        return _apply(coeffs, window_factors(family, L, lam=lam, device=coeffs.device), L)
    if isinstance(lam, Tensor):
        check_float_tensor(lam, "lam")
        check_same_dtype(("coeffs", coeffs), ("lam", lam))
        batch = tuple(coeffs.shape[:-2])
        if lam.ndim and (coeffs.ndim < 2 or tuple(lam.shape) != batch):
            want = (f"the batch shape {batch} of coeffs (*, C, K)" if coeffs.ndim >= 2 else
                    f"no dims for coeffs of shape {tuple(coeffs.shape)}")
            raise ValueError(f"a lam tensor must have {want}, got {tuple(lam.shape)}")
    f = window_factors(kind, L, width=width, lam=lam, device=coeffs.device)   # float64
    return _apply(coeffs, f, L)
