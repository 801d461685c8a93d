"""BRDFs in the local frame: :class:`BRDF` and Lambert, Phong, Blinn–Phong, GGX, custom.

Convention (:mod:`torch_sh.brdf`): local frame ``z`` = surface normal; ``wi`` (toward the
light) and ``wo`` (toward the viewer) are unit ``(*, 3)`` vectors in it. A BRDF returns
``(*, P)`` *parts* (see :class:`BRDF`), 0 when either direction is at or below the horizon
(``z ≤ 0``). Each BRDF's ``_nodes`` is the quadrature of :func:`~torch_sh.brdf.project_brdf`
(rules in :mod:`torch_sh.brdf.quadrature`).
"""

from __future__ import annotations

import math
import numbers

import torch
from torch import Tensor

from .._checks import check_dirs, check_float_tensor, check_real
from .quadrature import (
    _azimuth,
    _gl_segment,
    _half_vector_breaks,
    _half_vector_nodes,
    _hemisphere_nodes,
    _power_lobe_segment,
    _rings,
)

__all__ = ["BRDF", "Lambert", "Phong", "BlinnPhong", "GGX", "CustomBRDF", "as_brdf"]

_INV_PI = 1.0 / math.pi
#: Largest Phong / Blinn–Phong exponent evaluated (larger ones are lowered to it).
_MAX_EXPONENT = 1e6


# ----------------------------------------------------------------------------- helpers
def _pair(wi: Tensor, wo: Tensor) -> tuple[Tensor, Tensor]:
    check_dirs(wi, "wi")
    check_dirs(wo, "wo")
    if wi.dtype != wo.dtype:
        raise TypeError(f"wi and wo must share a dtype, got {wi.dtype} and {wo.dtype}")
    try:
        shape = torch.broadcast_shapes(wi.shape, wo.shape)
    except RuntimeError:
        raise ValueError(f"wi and wo must broadcast, got {tuple(wi.shape)} and "
                         f"{tuple(wo.shape)}") from None
    return wi.expand(shape), wo.expand(shape)


def _half(wi: Tensor, wo: Tensor) -> Tensor:
    h = wi + wo
    n2 = (h * h).sum(-1, keepdim=True)
    return h / torch.where(n2 > 0, n2, 1).sqrt()


# ----------------------------------------------------------------------------- BRDFs
class BRDF:
    """Base class: ``brdf(wi, wo)`` → ``(*, P)`` parts in the local frame (z = normal).

    Subclasses set ``parts`` (P) and ``isotropic`` and implement ``_eval`` (unit inputs,
    both above the horizon handled by the caller) and ``_nodes`` (the quadrature of
    :func:`project_brdf`). The shaded BRDF is ``f = Σ_p w_p f_p`` with the per-pixel
    weights of :meth:`part_weights`.

    Example: a minimal subclass (a constant half-Lambert); the base class zeroes it below
    the horizon:

        >>> class Flat(BRDF):
        ...     def _eval(self, wi, wo):
        ...         return torch.full_like(wi[..., :1], 0.5 / math.pi)
        >>> wi = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]], dtype=torch.float64)
        >>> Flat()(wi, torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))  # (*, P)
        tensor([[0.1592],
                [0.0000]], dtype=torch.float64)
    """

    parts: int = 1
    isotropic: bool = True

    def __call__(self, wi: Tensor, wo: Tensor) -> Tensor:
        """``(*, 3), (*, 3) → (*, P)`` (batch dims broadcast); 0 if ``wi_z ≤ 0`` or ``wo_z ≤ 0``."""
        wi, wo = _pair(wi, wo)
        up = (wi[..., 2] > 0) & (wo[..., 2] > 0)
        f = self._eval(wi, wo)
        return torch.where(up[..., None], f, 0)

    def _eval(self, wi: Tensor, wo: Tensor) -> Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def _nodes(self, wo: Tensor, n_polar: int, n_az: int, l_max: int
               ) -> tuple[Tensor, Tensor]:
        return _hemisphere_nodes(wo, n_polar, n_az)

    def part_weights(self, specular: Tensor) -> Tensor:
        """Per-pixel weights ``(*, C) → (*, C, P)`` of the parts: ``f_c = Σ_p W[c, p] f_p``.

        For ``P = 1`` the part is scaled by the colour (albedo or specular colour).
        """
        check_float_tensor(specular, "specular")
        return specular[..., None]

    def combine(self, parts: Tensor, specular: Tensor) -> Tensor:
        """``(*, P), (*, C) → (*, C)``: the BRDF value ``Σ_p W[c, p] parts[p]``."""
        return (self.part_weights(specular) * parts[..., None, :]).sum(-1)

    def with_roughness(self, roughness: float) -> BRDF:
        raise ValueError(f"{type(self).__name__} has no roughness parameter: a texture over "
                         "roughness values needs a BRDF with one (GGX)")

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class Lambert(BRDF):
    """Lambertian BRDF ``f = 1/π`` (albedo is applied by the shader through
    :meth:`part_weights`). P = 1, isotropic. Its texture is exact: the clamped cosine
    ``b_l0 = A_l/π · √((2l+1)/(4π))``, ``b_lm = 0`` for m ≠ 0 (Ramamoorthi & Hanrahan 2001).

    Example: ``1/π = 0.3183`` above the horizon, 0 below; its texture at normal view is
    ``b_00, b_10, b_20 = 0.2821, 0.3257, 0.1577`` (``A_l/π · √((2l+1)/4π)``):

        >>> from torch_sh.brdf import project_brdf
        >>> up = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
        >>> Lambert()(torch.tensor([[0.6, 0.0, 0.8], [0.6, 0.0, -0.8]], dtype=torch.float64), up)
        tensor([[0.3183],
                [0.0000]], dtype=torch.float64)
        >>> [round(float(project_brdf(Lambert(), up, 2)[0, i]), 4) for i in (0, 2, 6)]
        [0.2821, 0.3257, 0.1577]
    """

    def _eval(self, wi: Tensor, wo: Tensor) -> Tensor:
        return torch.full_like(wi[..., :1], _INV_PI)


class Phong(BRDF):
    """Normalised Phong BRDF ``f = (s + 2)/(2π) · max(cos α, 0)^s``, ``α`` the angle between
    ``wi`` and the mirror direction of ``wo``, ``r = (−wo_x, −wo_y, wo_z)`` in the local
    frame (Phong 1975; energy-normalised as in Lafortune & Willems 1994: ``∫ f cos θi dωi
    = 1`` at normal view, less elsewhere). P = 1, isotropic; ``exponent`` s ≥ 0.

    Near-mirror lobes: an exponent above :attr:`MAX_EXPONENT` = 1e6 is lowered to it
    (``Phong(1e308).exponent == 1e6``), as :class:`GGX` raises roughness to its
    ``MIN_ROUGHNESS``. At 1e6 the lobe's half-maximum width (2.4 mrad) is below any SH
    band the textures hold and any map texel (6 mrad at 512 rows), so the picture does not
    change, while float64 cannot place much sharper lobes: the directional albedo, 1 to
    1e-11 at 1e6, drifted by 2e-5 at 1e12 and was 30 at 1e18, where renders turned NaN.

    Example: the peak, at the mirror direction, is ``(s+2)/(2π) = 3.5014`` for s = 20; the
    directional albedo ``∫ f cos θi dωi = √(4π) b_00`` is 1 at normal view:

        >>> from torch_sh.brdf import project_brdf
        >>> up = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
        >>> Phong(20.0)(up, up), project_brdf(Phong(20.0), up, 0) * math.sqrt(4 * math.pi)
        (tensor([3.5014], dtype=torch.float64), tensor([[1.0000]], dtype=torch.float64))
    """

    #: Largest exponent evaluated (larger ones are lowered to it).
    MAX_EXPONENT = _MAX_EXPONENT

    def __init__(self, exponent: float):
        self.exponent = min(check_real(exponent, "exponent", 0.0), self.MAX_EXPONENT)

    def _eval(self, wi: Tensor, wo: Tensor) -> Tensor:
        s = self.exponent
        c = (wo[..., 2] * wi[..., 2] - wo[..., 0] * wi[..., 0] - wo[..., 1] * wi[..., 1])
        return ((s + 2) / (2 * math.pi) * c.clamp(min=0) ** s)[..., None]

    def _nodes(self, wo: Tensor, n_polar: int, n_az: int, l_max: int
               ) -> tuple[Tensor, Tensor]:
        # rings around r; e1 = (wo_z cos φo, wo_z sin φo, ρo) lies in the (r, z) plane, so
        # wi_z = sin α cos φ' ρo + cos α wo_z > 0  ⟺  cos φ' > −cos α wo_z / (sin α ρo)
        rho, cph, sph = _azimuth(wo)
        wz = wo[:, 2]
        r = torch.stack([-wo[:, 0], -wo[:, 1], wz], -1)
        e1 = torch.stack([wz * cph, wz * sph, rho], -1)
        e2 = torch.stack([-sph, cph, torch.zeros_like(rho)], -1)
        # whole rings for α < π/2 − θo (t > sin θo = ρo), cut ones below: two segments
        ta, wa = _power_lobe_segment(rho, torch.ones_like(rho), self.exponent, n_polar,
                                      l_max)
        tb, wb = _power_lobe_segment(torch.zeros_like(rho), rho, self.exponent, n_polar,
                                      l_max, graded=True)
        t, wt = torch.cat([ta, tb], 1), torch.cat([wa, wb], 1)
        den = (1 - t * t).clamp(min=0).sqrt() * rho[:, None]
        q = torch.where(den > 0, -t * wz[:, None] / torch.where(den > 0, den, 1), -2.0)
        return _rings(e1, e2, r, t, wt, q, n_az)

    def __repr__(self) -> str:
        return f"Phong(exponent={self.exponent:g})"


class BlinnPhong(BRDF):
    """Normalised Blinn–Phong BRDF ``f = (s + 8)/(8π) · max(n·h, 0)^s``,
    ``h = normalize(wi + wo)`` (Blinn 1977; normalisation of Akenine-Möller et al.,
    "Real-Time Rendering"). P = 1, isotropic; ``exponent`` s ≥ 0, lowered to
    :attr:`MAX_EXPONENT` = 1e6 above it (``BlinnPhong(1e308).exponent == 1e6``; a lobe of
    4.7 mrad half-maximum width there, for the reasons given under :class:`Phong`).

    Example: that normalisation is approximate: at normal view the directional albedo
    ``√(4π) b_00`` of s = 20 is 1.06, not 1:

        >>> from torch_sh.brdf import project_brdf
        >>> up = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
        >>> project_brdf(BlinnPhong(20.0), up, 0) * math.sqrt(4 * math.pi)
        tensor([[1.0607]], dtype=torch.float64)
    """

    #: Largest exponent evaluated (larger ones are lowered to it).
    MAX_EXPONENT = _MAX_EXPONENT

    def __init__(self, exponent: float):
        self.exponent = min(check_real(exponent, "exponent", 0.0), self.MAX_EXPONENT)

    def _eval(self, wi: Tensor, wo: Tensor) -> Tensor:
        s = self.exponent
        return ((s + 8) / (8 * math.pi) * _half(wi, wo)[..., 2].clamp(min=0) ** s)[..., None]

    def _nodes(self, wo: Tensor, n_polar: int, n_az: int, l_max: int
               ) -> tuple[Tensor, Tensor]:
        c1, c2 = _half_vector_breaks(wo)
        ca, wa = _power_lobe_segment(c1, torch.ones_like(c1), self.exponent, n_polar, l_max)
        cb, wb = _power_lobe_segment(c2, c1, self.exponent, n_polar, l_max, graded=True)
        return _half_vector_nodes(wo, torch.cat([ca, cb], 1), torch.cat([wa, wb], 1), n_az)

    def __repr__(self) -> str:
        return f"BlinnPhong(exponent={self.exponent:g})"


def _ggx_parts(wi: Tensor, wo: Tensor, a2) -> Tensor:
    """GGX parts ``[D G (1 − s), D G s] / (4 cos θi cos θo)`` at ``α²`` (a float or a
    tensor broadcasting with ``wi[..., 0]``); see :class:`GGX`."""
    ci, co = wi[..., 2].clamp(min=0), wo[..., 2].clamp(min=0)
    h = _half(wi, wo)
    nh = h[..., 2].clamp(min=0)
    # (n·h)²(α² − 1) + 1 = |h_xy|² + α² (n·h)²: no cancellation near the peak
    D = a2 / (math.pi * (h[..., 0] ** 2 + h[..., 1] ** 2 + a2 * nh * nh) ** 2)
    # G1(c)/c = 2 / (c + √(α² + (1 − α²)c²)): no 0/0 at grazing angles
    gi = ci + (a2 + (1 - a2) * ci * ci).sqrt()
    go = co + (a2 + (1 - a2) * co * co).sqrt()
    base = D / (gi * go)
    s = (1 - (wi * h).sum(-1).clamp(0, 1)) ** 5
    return torch.stack([base * (1 - s), base * s], -1)


class GGX(BRDF):
    """Cook–Torrance microfacet BRDF with the GGX / Trowbridge–Reitz distribution, the
    separable Smith shadowing and Schlick's Fresnel (Walter et al. 2007; Karis 2013):

        f = D(h) G1(cos θi) G1(cos θo) F(wi·h) / (4 cos θi cos θo),  α = roughness²,
        D = α² / (π ((n·h)² (α² − 1) + 1)²),  G1(c) = 2c / (c + √(α² + (1 − α²) c²)),
        F = f0 (1 − s) + s,  s = (1 − wi·h)^5.

    F is linear in ``f0``, so the BRDF returns P = 2 parts
    ``[D G (1 − s)/(4 cos θi cos θo), D G s/(4 cos θi cos θo)]`` and the shader combines
    them exactly with a per-pixel f0 colour: ``f = f0 · part0 + part1``
    (:meth:`part_weights`; ``f0`` here is only the default colour). Isotropic;
    ``roughness ∈ (0, 1]``.

    Near-mirror lobes: roughness below :attr:`MIN_ROUGHNESS` = 0.02 (``α = 4e-4``) is
    raised to it (``GGX(1e-6).roughness == 0.02``), here, in :meth:`with_alpha` (``α ≥
    4e-4``) and in the DFG table of the prefiltered path
    (:data:`torch_sh.shading.prefiltered.DFG_ROUGHNESS`). Such a lobe is narrower than any
    SH band the textures hold and than any map texel, so the picture does not change,
    while float64 cannot place the half vectors of much sharper lobes (at roughness 1e-4,
    ``cos θh`` rounds to 1 and the projection is off by 2×; at 3e-5 it was NaN). At 0.02
    the projection agrees with a 6× finer rule to ≤ 1e-6.

    Example: the two parts at a mirror pair of directions, combined with ``f0 = 0.04``
    (``f = 0.04 · part0 + part1``); a too-small roughness is raised to 0.02:

        >>> g = GGX(0.5)
        >>> wi, wo = torch.tensor([0.6, 0.0, 0.8]), torch.tensor([-0.6, 0.0, 0.8])
        >>> g(wi, wo), g.combine(g(wi, wo), torch.tensor([0.04, 0.04, 0.04]))
        (tensor([1.9546e+00, 6.2567e-04]), tensor([0.0788, 0.0788, 0.0788]))
        >>> GGX(1e-6).roughness, g.alpha
        (0.02, 0.25)
    """

    parts = 2
    #: Smallest roughness evaluated (smaller values are raised to it).
    MIN_ROUGHNESS = 0.02

    def __init__(self, roughness: float = 0.5, f0: float = 0.04):
        r = check_real(roughness, "roughness", 0.0, 1.0, low_open=True)
        self.roughness = max(r, self.MIN_ROUGHNESS)
        self.f0 = check_real(f0, "f0", 0.0, 1.0)

    @property
    def alpha(self) -> float:
        return self.roughness ** 2

    def _eval(self, wi: Tensor, wo: Tensor) -> Tensor:
        return _ggx_parts(wi, wo, self.alpha ** 2)

    def with_alpha(self, wi: Tensor, wo: Tensor, alpha: Tensor) -> Tensor:
        """The parts ``(*, 2)`` at a per-element ``α`` ``(*)`` (a roughness map) instead of
        the BRDF's own, ``α`` raised to ``MIN_ROUGHNESS²``; 0 below the horizon, as
        :meth:`__call__`."""
        wi, wo = _pair(wi, wo)
        up = (wi[..., 2] > 0) & (wo[..., 2] > 0)
        alpha = alpha.clamp_min(self.MIN_ROUGHNESS ** 2)
        return torch.where(up[..., None], _ggx_parts(wi, wo, alpha ** 2), 0)

    def _nodes(self, wo: Tensor, n_polar: int, n_az: int, l_max: int
               ) -> tuple[Tensor, Tensor]:
        # c = cos θh from the GGX CDF ξ (tan² θh = α² ξ/(1 − ξ)), ξ = 1 − (1 − η)²:
        # c = (1 − η)/√q, q = 1 + (α² − 1) ξ, and dc = α² q^{-3/2} dη / (2π D c) · 2π D c
        # split at the horizon breaks c1 > c2 (η(c) = 1 − √(c²α² / (1 + c²(α² − 1))))
        a2 = self.alpha ** 2
        c1, c2 = _half_vector_breaks(wo)

        def eta_of(c):  # 1 + c²(α² − 1) = s² + α² c², s² = 1 − c² computed apart
            return 1 - (c * c * a2 / ((1 - c) * (1 + c) + a2 * c * c)).sqrt()
        e1, e2 = eta_of(c1), eta_of(c2)
        ea, wa = _gl_segment(torch.zeros_like(e1), e1, n_polar, graded=True)
        eb, wb = _gl_segment(e1, e2, n_polar, graded=True)
        eta, w_eta = torch.cat([ea, eb], 1), torch.cat([wa, wb], 1)
        xi = 1 - (1 - eta) ** 2
        q = (1 - eta) ** 2 + a2 * xi  # = 1 + (α² − 1) ξ without cancellation near ξ = 1
        c = (1 - eta) / q.sqrt()
        wc = w_eta * a2 * q ** -1.5
        return _half_vector_nodes(wo, c, wc, n_az)

    def part_weights(self, specular: Tensor | None = None) -> Tensor:
        """``(*, C) → (*, C, 2)``: ``[f0, 1]`` per channel (``specular`` is the f0 colour)."""
        check_float_tensor(specular, "specular")
        return torch.stack([specular, torch.ones_like(specular)], -1)

    def with_roughness(self, roughness: float) -> GGX:
        return GGX(roughness, self.f0)

    def __repr__(self) -> str:
        return f"GGX(roughness={self.roughness:g}, f0={self.f0:g})"


class CustomBRDF(BRDF):
    """A user BRDF ``fn(wi, wo) → (*,)`` or ``(*, P)`` in the local frame (z = normal).

    ``fn`` gets unit float64 (during texture builds) or caller-dtype directions, broadcast
    to one shape; the result is zeroed below the horizon. ``isotropic=True`` promises
    ``f(Rz wi, Rz wo) = f(wi, wo)`` for rotations about the normal (enables the reduced
    texture). Part weights: ``P = 1`` → the colour; ``P > 1`` → the parts are the colour
    channels (``C = P``), each scaled by its channel. Quadrature: Gauss–Legendre in
    ``cos θi`` × midpoint in φ over the hemisphere; pass ``quadrature=`` large enough for
    sharp lobes. A lambda cannot be pickled (``torch.save`` of a texture): use a function.

    Example: Lambert written by hand; its directional albedo ``√(4π) b_00`` is 1:
        >>> from torch_sh.brdf import project_brdf
        >>> def flat(wi, wo):
        ...     return torch.full(wi.shape[:-1], 1 / math.pi, dtype=wi.dtype)
        >>> b = CustomBRDF(flat, isotropic=True)
        >>> up = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
        >>> b, project_brdf(b, up, 0) * math.sqrt(4 * math.pi)
        (CustomBRDF(flat, parts=1, isotropic=True), tensor([[1.0000]], dtype=torch.float64))
    """

    def __init__(self, fn, parts: int = 1, isotropic: bool = False):
        if not callable(fn):
            raise TypeError(f"fn must be callable, got {type(fn).__name__}")
        if isinstance(parts, bool) or not isinstance(parts, numbers.Integral) or parts < 1:
            raise ValueError(f"parts must be a positive int, got {parts!r}")
        self.fn, self.parts, self.isotropic = fn, int(parts), bool(isotropic)

    def _eval(self, wi: Tensor, wo: Tensor) -> Tensor:
        f = self.fn(wi, wo)
        if not isinstance(f, Tensor):
            raise TypeError(f"the BRDF callable must return a tensor, got {type(f).__name__}")
        batch = wi.shape[:-1]
        if self.parts == 1 and tuple(f.shape) == tuple(batch):
            f = f[..., None]
        if tuple(f.shape) != (*batch, self.parts):
            raise ValueError(f"the BRDF callable must return shape {(*batch, self.parts)} "
                             f"(or {tuple(batch)} for parts=1), got {tuple(f.shape)}")
        return f.to(wi.dtype)

    def part_weights(self, specular: Tensor) -> Tensor:
        check_float_tensor(specular, "specular")
        if self.parts == 1:
            return specular[..., None]
        if specular.shape[-1] != self.parts:
            raise ValueError(f"a CustomBRDF with parts={self.parts} treats parts as colour "
                             f"channels: specular must have C = {self.parts}, got "
                             f"{tuple(specular.shape)}")
        return torch.diag_embed(specular)

    def __repr__(self) -> str:
        name = getattr(self.fn, "__name__", type(self.fn).__name__)
        return f"CustomBRDF({name}, parts={self.parts}, isotropic={self.isotropic})"


def as_brdf(brdf) -> BRDF:
    """A :class:`BRDF` as is; a plain callable wrapped as ``CustomBRDF(fn)`` (P = 1,
    anisotropic).

    Example:
        >>> def flat(wi, wo):
        ...     return torch.full(wi.shape[:-1], 1 / math.pi, dtype=wi.dtype)
        >>> as_brdf(flat), as_brdf(Lambert())
        (CustomBRDF(flat, parts=1, isotropic=False), Lambert())
    """
    if isinstance(brdf, BRDF):
        return brdf
    if callable(brdf):
        return CustomBRDF(brdf)
    raise TypeError(f"brdf must be a BRDF or a callable f(wi, wo), got {type(brdf).__name__}")

