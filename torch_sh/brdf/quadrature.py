"""Quadrature of BRDF SH projections: :func:`project_brdf` and its node rules.

For each ``wo`` the integral ``b[p, k] = ∫ f_p(wi, wo) max(cos θi, 0) Y_k(wi) dωi`` is a
product rule on rings around the lobe's axis; the polar variable absorbs the lobe's
sharpness, so the node count depends on ``l_max`` and not on the exponent or roughness:

    * Phong: rings around the mirror direction ``r = (−wo_x, −wo_y, wo_z)``, polar
      variable ``t = cos α``;
    * Blinn–Phong, GGX: rings of the half vector ``h`` around the normal, ``wi = 2(wo·h)h −
      wo``, ``dωi = 4 (wo·h) dωh`` (Walter et al. 2007); GGX in ``η``, ``ξ = 1 − (1 − η)²``
      with ``ξ`` the GGX CDF of ``cos θh`` (the standard sampling map, smooth at grazing h);
    * ``c^s`` lobes (Phong, Blinn–Phong) in ``x = ln c^{s+1}`` (the log of the lobe's CDF:
      the integrand is an entire function of x), or plain Gauss–Legendre in ``c`` where that
      is exact (``s + l_max + 1 < 2 n``);
    * Lambert and user BRDFs: rings around the normal, Gauss–Legendre in ``cos θi`` (exact
      for Lambert).

On each ring only the arc with ``wi_z > 0`` is integrated; it is an arc symmetric about a
known azimuth, found in closed form (Gauss–Legendre on the arc, the midpoint rule on
whole rings). The polar range is split where rings start being cut (Phong: ``α = π/2 −
θo``; half vectors: ``θh = π/4 ∓ θo/2``, with ``q = −cot θo cot 2θh``), and the cut segment
is graded toward its ends (``S(τ) = 3τ² − 2τ³``), where the ring integrals behave like
``|y − y*|^{3/2}``. So the horizon is a boundary of the domain, not a kink inside it, and
the rule converges spectrally. Default ``(n_polar, n_azimuth) = (max(32, l_max + 24),
2 l_max + 16)`` (n_polar per segment): at l_max = 8, vs a rule 6× finer, relative errors
≤ 1e-12 for Phong/Blinn–Phong and ≤ 3e-7 for GGX up to θo = 75°, ≤ 2e-5 at 85° and
≤ 1e-4 at 89° (GGX 0.05–0.3); the tests compare with the NumPy brute force.

The node rules (``_hemisphere_nodes``, ``_half_vector_nodes``, …) are used by the BRDFs'
``_nodes`` methods in :mod:`torch_sh.brdf.models`.
"""

from __future__ import annotations

import math
import numbers

import torch
from torch import Tensor, nn

from .._checks import check_dirs, check_l_max, flatten_batch
from .._numerics import CHUNK_ELEMENTS, gauss_legendre
from ..basis import sh_basis

__all__ = ["project_brdf", "default_quadrature"]







def _gl_segment(a: Tensor, b: Tensor, n: int, graded: bool = False) -> tuple[Tensor, Tensor]:
    """Gauss–Legendre nodes and weights ``(M, n)`` on the intervals ``[a, b]`` ``(M,)``.

    ``graded``: through ``y = a + (b − a) S(τ)``, ``S(τ) = 3τ² − 2τ³`` (``S' = 0`` at both
    ends), which turns endpoint singularities ``(y − a)^β`` into ``τ^{2β}``: the ring
    integrals of cut rings behave like ``(y − y*)^{3/2}`` at the horizon breaks.
    """
    x, w = gauss_legendre(n)
    x = torch.tensor(x, dtype=a.dtype, device=a.device)
    w = torch.tensor(w, dtype=a.dtype, device=a.device)
    if graded:
        tau = (x + 1) / 2
        x, w = 2 * tau * tau * (3 - 2 * tau) - 1, w * 6 * tau * (1 - tau)
    half = ((b - a) / 2)[:, None]
    return (a + b)[:, None] / 2 + half * x, half * w


def _power_lobe_segment(a: Tensor, b: Tensor, s: float, n: int, l_max: int,
                        graded: bool = False) -> tuple[Tensor, Tensor]:
    """Polar nodes ``c`` and ``dc`` weights ``(M, n)`` on ``[a, b]`` for an integrand
    ``c^s G(c)``, ``G`` smooth (a polynomial of degree ≤ ``l_max + 1`` on whole rings).

    Plain Gauss–Legendre in ``c`` when that is exact for integer ``s`` on whole rings
    (``s + l_max + 1 < 2n``). Otherwise Gauss–Legendre in ``x = ln c^{s+1}`` (the log of
    the lobe's CDF): ``c^s dc = e^x dx / (s + 1)`` and ``e^x G(e^{x/(s+1)})`` is an entire
    function of ``x``, so the lobe is absorbed however sharp it is; ``x ≥ −30`` (the lobe
    mass below is < 1e-13 of the whole).
    """
    if s + l_max + 1 < 2 * n:
        return _gl_segment(a, b, n, graded)
    k = s + 1
    x_hi = (k * b.log()).clamp(min=-30)
    x_lo = torch.minimum((k * a.log()).clamp(min=-30), x_hi)
    x, wx = _gl_segment(x_lo, x_hi, n, graded)
    c = (x / k).exp()
    return c, wx * c / k



def _polar_legendre01(n: int, dtype, device) -> tuple[Tensor, Tensor]:
    x, w = gauss_legendre(n)
    return (torch.tensor((x + 1) / 2, dtype=dtype, device=device),
            torch.tensor(w / 2, dtype=dtype, device=device))


def _half_vector_breaks(wo: Tensor) -> tuple[Tensor, Tensor]:
    """``cos θh`` where half-vector rings start being cut by the horizon (``c1``) and
    where they vanish (``c2``): with ``q = −cot θo cot 2θh`` the ring is whole for
    ``θh < π/4 − θo/2`` and hidden for ``θh > π/4 + θo/2``."""
    th = torch.atan2((wo[:, 0] ** 2 + wo[:, 1] ** 2).sqrt(), wo[:, 2])
    return torch.cos(math.pi / 4 - th / 2), torch.cos(math.pi / 4 + th / 2).clamp(min=0)


def _rings(e1: Tensor, e2: Tensor, axis: Tensor, c: Tensor, wc: Tensor, q: Tensor,
           n_az: int) -> tuple[Tensor, Tensor]:
    """Ring nodes ``d = sin·(cos φ e1 + sin φ e2) + c·axis`` on the visible arcs.

    ``e1, e2, axis`` ``(M, 3)``; ``c, wc`` ``(M, A)`` polar nodes and ``dc`` weights; ``q``
    ``(M, A)``: the ring is visible where ``cos φ > q``, an arc ``|φ| < acos q`` (all of it
    for ``q ≤ −1``, none for ``q ≥ 1``). Full rings get the midpoint rule, arcs
    Gauss–Legendre on the arc. Returns ``d (M, A, B, 3)``, weights ``(M, A, B)`` (``dω``).
    """
    dt, dev = c.dtype, c.device
    xg, wg = gauss_legendre(n_az)
    xg, wg = torch.tensor(xg, dtype=dt, device=dev), torch.tensor(wg, dtype=dt, device=dev)
    xm = (2 * torch.arange(n_az, dtype=dt, device=dev) + 1 - n_az) / n_az
    full = (q <= -1)[..., None]
    half = torch.arccos(q.clamp(-1, 1))[..., None]
    phi = torch.where(full, math.pi * xm, half * xg)
    wphi = torch.where(full, 2 * math.pi / n_az, half * wg)
    s = (1 - c * c).clamp(min=0).sqrt()[..., None, None]
    cp, sp = phi.cos()[..., None], phi.sin()[..., None]
    e1, e2, axis = e1[:, None, None], e2[:, None, None], axis[:, None, None]
    d = s * (cp * e1 + sp * e2) + c[..., None, None] * axis
    return d, wc[..., None] * wphi


def _azimuth(wo: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``ρ = |wo_xy|`` and ``(cos φo, sin φo)`` (``(1, 0)`` where ``ρ = 0``)."""
    rho2 = wo[..., 0] ** 2 + wo[..., 1] ** 2
    ok = rho2 > 0
    rho = torch.where(ok, rho2, 1).sqrt()
    cph = torch.where(ok, wo[..., 0] / rho, 1)
    sph = torch.where(ok, wo[..., 1] / rho, 0)
    return torch.where(ok, rho, 0), cph, sph


def _hemisphere_nodes(wo: Tensor, n_polar: int, n_az: int) -> tuple[Tensor, Tensor]:
    """Gauss–Legendre in ``cos θi`` on [0, 1] × midpoint in φ: the whole upper hemisphere."""
    M, dt, dev = wo.shape[0], wo.dtype, wo.device
    c, wc = _polar_legendre01(n_polar, dt, dev)
    eye = torch.eye(3, dtype=dt, device=dev)
    e1, e2, ax = (eye[i].expand(M, 3) for i in range(3))
    q = torch.full((M, n_polar), -2.0, dtype=dt, device=dev)
    return _rings(e1, e2, ax, c.expand(M, -1), wc.expand(M, -1), q, n_az)


def _half_vector_nodes(wo: Tensor, c: Tensor, wc: Tensor, n_az: int) -> tuple[Tensor, Tensor]:
    """Rings of ``h`` around the normal (polar nodes ``c = cos θh`` with ``dc`` weights),
    mapped to ``wi = 2 (wo·h) h − wo`` with ``dωi = 4 (wo·h) dωh``, on the arcs where
    ``wi_z > 0``: ``cos(φh − φo) > wo_z (1 − 2c²) / (2 c sin θh ρo)``."""
    M, dt, dev = wo.shape[0], wo.dtype, wo.device
    rho, cph, sph = _azimuth(wo)
    zero = torch.zeros_like(rho)
    e1 = torch.stack([cph, sph, zero], -1)
    e2 = torch.stack([-sph, cph, zero], -1)
    ax = torch.tensor([0.0, 0.0, 1.0], dtype=dt, device=dev).expand(M, 3)
    c, wc = c.expand(M, -1), wc.expand(M, -1)
    sh = (1 - c * c).clamp(min=0).sqrt()
    num = wo[:, 2:3] * (1 - 2 * c * c)
    den = 2 * c * sh * rho[:, None]
    q = torch.where(den > 0, num / torch.where(den > 0, den, 1),
                    torch.where(num < 0, -2.0, 2.0))
    h, w = _rings(e1, e2, ax, c, wc, q, n_az)
    woh = (h * wo[:, None, None]).sum(-1)
    wi = 2 * woh[..., None] * h - wo[:, None, None]
    return wi, w * 4 * woh.clamp(min=0)


def default_quadrature(l_max: int) -> tuple[int, int]:
    """Default ``(n_polar, n_azimuth) = (max(32, l_max + 24), 2 l_max + 16)`` of
    :func:`project_brdf` (``n_polar`` per polar segment).

    Example:
        >>> default_quadrature(4), default_quadrature(40)
        ((32, 24), (64, 96))
    """
    l_max = check_l_max(l_max)
    return max(32, l_max + 24), 2 * l_max + 16


def _check_quadrature(quadrature, l_max: int) -> tuple[int, int]:
    if quadrature is None:
        return default_quadrature(l_max)
    if isinstance(quadrature, numbers.Integral) and not isinstance(quadrature, bool):
        quadrature = (int(quadrature), 2 * int(quadrature))
    ok = (isinstance(quadrature, (tuple, list)) and len(quadrature) == 2
          and all(isinstance(n, numbers.Integral) and not isinstance(n, bool) and n >= 1
                  for n in quadrature))
    if not ok:
        raise ValueError("quadrature must be None, a positive int n (n polar × 2n azimuthal "
                         "nodes) or a pair (n_polar, n_azimuth) of positive ints, "
                         f"got {quadrature!r}")
    return int(quadrature[0]), int(quadrature[1])



# ----------------------------------------------------------------------------- projection
@torch.no_grad()
def project_brdf(brdf, wo: Tensor, l_max: int, quadrature=None) -> Tensor:
    """SH coefficients of ``f(·, wo) max(cos θi, 0)``: ``(*, 3) → (*, P, K)``.

    ``b[p, k] = ∫ f_p(wi, wo) max(cos θi, 0) Y_k(wi) dωi`` by the lobe-aligned product rule
    of :mod:`torch_sh.brdf.quadrature` (``quadrature``: None for :func:`default_quadrature`, an int
    n for n × 2n, or ``(n_polar, n_azimuth)``). Computed in float64, returned in ``wo``'s
    dtype; not differentiable (it builds tables). ``wo`` is normalised; directions with
    ``cos θo ≤ 0`` give 0.

    Example: Lambert's vector is the clamped cosine over π, ``b_l0 = A_l/π · √((2l+1)/4π)``
    (0.2821, 0.3257, 0.1577, every ``m ≠ 0`` entry 0), at any view above the horizon:

        >>> from torch_sh.brdf import Lambert
        >>> wo = torch.tensor([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]], dtype=torch.float64)
        >>> b = project_brdf(Lambert(), wo, 2)  # (N, P, K)
        >>> b.shape, [round(float(b[1, 0, i]), 4) for i in (0, 2, 6)]
        (torch.Size([2, 1, 9]), [0.2821, 0.3257, 0.1577])
    """
    from .models import as_brdf  # models imports the node rules of this module

    brdf = as_brdf(brdf)
    check_dirs(wo, "wo")
    l_max = check_l_max(l_max)
    n_polar, n_az = _check_quadrature(quadrature, l_max)
    flat, restore = flatten_batch(wo, 1)
    out_dtype = wo.dtype
    w64 = nn.functional.normalize(flat.to(torch.float64), dim=-1)
    M, K, P, N = w64.shape[0], (l_max + 1) ** 2, brdf.parts, 2 * n_polar * n_az
    out = torch.zeros(M, P, K, dtype=torch.float64, device=wo.device)
    up = w64[:, 2] > 0
    idx = up.nonzero().squeeze(1)
    step = max(1, 2 * CHUNK_ELEMENTS // (N * max(K, 8)))  # M·N·K ≤ 32 MB in float64
    for i0 in range(0, idx.numel(), step):
        sel = idx[i0:i0 + step]
        o = w64[sel]
        wi, w = brdf._nodes(o, n_polar, n_az, l_max)
        wi = wi.reshape(o.shape[0], -1, 3)
        w = w.reshape(o.shape[0], -1) * wi[..., 2].clamp(min=0)
        f = brdf(wi, o[:, None, :].expand_as(wi))  # (m, N, P)
        Y = sh_basis(wi.reshape(-1, 3), l_max, normalize=False).reshape(*wi.shape[:2], K)
        out[sel] = torch.bmm((f * w[..., None]).transpose(1, 2), Y)
    return restore(out.to(out_dtype))

