"""Prefiltered-environment specular shading: split-sum and filtered importance sampling.

For lobes that SH cannot hold (GGX roughness ≲ 0.4, Phong/Blinn–Phong exponents ≳ 20
under real HDR maps), the outgoing radiance ``Lo = ∫ L(l) f(l, v) cos θl dl`` is read
from :class:`torch_sh.environment.PrefilteredChain` s (the map convolved with lobes by
roughness: GGX's for GGX split-sum, Karis 2013; a compact ``cosˢ`` lobe of equal width for
Phong-type split-sum and for every FIS footprint):

* **split-sum** (``samples = 0``): ``Lo ≈ Σ_p W_p · DFG_p(n·v, r) · L̃(reflect(v, n), α)``
  (Karis 2013; Filament's IBL), ``DFG_p = ∫ f_p cos θl dl`` the directional albedo of part
  ``p`` (:func:`dfg_table`). Exact for constant lighting; wrong where the lobe is cut or
  stretched at grazing views, and where its shape differs from GGX's ``n = v = r`` form.
* **filtered importance sampling** (``samples = k``, Křivánek & Colbert 2008): k fixed
  low-discrepancy samples of the actual lobe (GGX: visible normals, Heitz 2018;
  Blinn–Phong: ``cosˢ θh``; Phong: ``cosˢ`` about the mirror direction), each read from
  the chain at the roughness whose prefilter footprint ``4π α_f²`` equals the sample's
  share of the lobe, ``1/(k · pdf)``. The samples' BRDF-weighted mean is normalised by
  the exact ``DFG_p`` (a ratio estimator: exact for constant lighting, continuous in
  every input, no noise).

Blinn–Phong and Phong get their own chain, the compact ``cosˢ`` one, read through an
equivalent roughness (the ``α`` whose lobe has the same half-maximum width:
``α = 1.83/√s`` Blinn–Phong, ``0.915/√s`` Phong); their DFG tables and samples are their
own. (Read through the GGX chain instead, the heavy GGX tails leak studio lights into
dark reflections: 10× errors there.)

Convention: vectors ``(N, 3)`` in the lighting's frame, ``view`` toward the eye; a view
below the surface is clamped to the horizon (as in the SH path). Differentiable w.r.t. the
map (through the chain), ``normal``, ``view``, ``specular`` and ``roughness``.
"""

from __future__ import annotations

import math
import numbers
from functools import lru_cache

import torch
from torch import Tensor

from .. import _diskcache, _fused
from .._checks import check_float_tensor, check_same_dtype
from ..basis import normalize_dirs
from ..brdf import GGX, BlinnPhong, Phong, project_brdf
from .sh_specular import local_frames

__all__ = ["supports", "equivalent_alpha", "lights_resolve", "light_rows", "dfg_table",
           "dfg_lookup", "shade_prefiltered",
           "DFG_ROUGHNESS"]

#: Roughness range of the GGX DFG table (per-pixel roughness is clamped to it); its low
#: end is :attr:`GGX.MIN_ROUGHNESS`, below which GGX is evaluated at that roughness.
DFG_ROUGHNESS = (GGX.MIN_ROUGHNESS, 1.0)
_DFG_THETA_NODES = 49
_DFG_ROUGH_NODES = 34
_DFG_QUADRATURE = (20, 16)  # band 0 only: far fewer nodes than a texture needs
_MIN_COS = 1e-4  # n·v at the horizon (views below are clamped to it)
_POINTS_PER_CHUNK = 1 << 19  # pixel × sample lookups per chunk
#: FIS footprint scale: the filter's solid angle is this many times the sample's share.
FOOTPRINT_BIAS = 1.0
#: Light-cut tolerance of the fused kernel: each cluster of lights that the cut keeps adds
#: at most this fraction of the pixel's value as error (Lightcuts, Walter et al. 2005).
LIGHT_TOLERANCE = 1e-2
#: Fewest lights that the fused kernel sums through a light cut: below, the exact loop is
#: as fast (``benchmarks/glossy_speed.py --light-cut``: 0.74× at 204 lights, 1.4× at 727,
#: 3.0× at 2,743, 7.1× at 10,533, at tolerance 1e-2).
LIGHT_CUT_MIN = 512
#: Most FIS samples per pixel (256 × the planner's 4096-sample reference).
MAX_SAMPLES = 1 << 20


def supports(brdf) -> bool:
    """Whether the prefiltered path knows this BRDF (GGX, Blinn–Phong, Phong).

    Example (Lambert's lobe is SH's job: its irradiance is exact at order 2):
        >>> from torch_sh.brdf import GGX, Lambert
        >>> supports(GGX(0.3)), supports(Lambert())
        (True, False)
    """
    return isinstance(brdf, (GGX, BlinnPhong, Phong))


def equivalent_alpha(brdf, roughness: Tensor | None = None) -> Tensor | float:
    """GGX ``α`` of the chain lookup: ``roughness²`` (GGX; per pixel when given, clamped
    to :data:`DFG_ROUGHNESS`), else
    the half-maximum match ``1.83/√s`` (Blinn–Phong) or ``0.915/√s`` (Phong), ≤ 1.

    Example: GGX roughness 0.5 is ``α = 0.25``; exponent 100 is ``0.0915`` (Phong) and
    ``0.1829`` (Blinn–Phong, whose half-vector lobe is twice as wide):

        >>> from torch_sh.brdf import GGX, BlinnPhong, Phong
        >>> [equivalent_alpha(b) for b in (GGX(0.5), Phong(100.0), BlinnPhong(100.0))]
        [0.25, 0.0915, 0.1829]
    """
    if isinstance(brdf, GGX):
        if roughness is None:
            return brdf.roughness ** 2
        return roughness.clamp(*DFG_ROUGHNESS) ** 2
    s = max(brdf.exponent, 1e-6)
    c = 1.829 if isinstance(brdf, BlinnPhong) else 0.915
    return min(1.0, c / math.sqrt(s))


# ----------------------------------------------------------------------------- DFG
_DFG_CACHE: dict = {}


def _dfg_build(brdf) -> tuple[Tensor, Tensor | None]:
    theta = torch.linspace(0, math.pi / 2, _DFG_THETA_NODES, dtype=torch.float64)
    cos_o = torch.cos(theta).clamp_min(_MIN_COS)
    wo = torch.stack([(1 - cos_o ** 2).sqrt(), torch.zeros_like(cos_o), cos_o], -1)
    y00 = math.sqrt(4 * math.pi)  # ∫ f cos = b_00 / Y_00
    if isinstance(brdf, GGX):
        rs = torch.linspace(*DFG_ROUGHNESS, _DFG_ROUGH_NODES, dtype=torch.float64)
        tab = torch.stack([project_brdf(brdf.with_roughness(float(r)), wo, 0,
                                        _DFG_QUADRATURE)[..., 0] * y00 for r in rs])  # (R, T, P)
        return tab, rs
    return project_brdf(brdf, wo, 0, _DFG_QUADRATURE)[..., 0][None] * y00, None  # (1, T, P)


def dfg_table(brdf) -> tuple[Tensor, Tensor | None]:
    """Directional albedo ``∫ f_p(l, v) cos θl dl`` per part: ``(R, T, P)`` float64 over
    roughness nodes ``(R,)`` (GGX; ``R = 1`` and None otherwise) × ``θo`` uniform on
    ``[0, π/2]`` (T nodes; ``cos θo ≥ 1e-4``), by the lobe-aligned quadrature of
    :func:`torch_sh.brdf.project_brdf` (band 0). Cached per BRDF, in memory and on disk
    (:mod:`torch_sh._diskcache`).

    Example: the normalised Phong lobe reflects all light at normal view (1.0) and 8.8 %
    at grazing, where the horizon cuts most of the lobe:

        >>> from torch_sh.brdf import Phong
        >>> tab, roughness = dfg_table(Phong(20.0))  # (R, T, P): 1 roughness, 49 angles, 1 part
        >>> tab.shape, roughness, round(float(tab[0, 0, 0]), 4), round(float(tab[0, -1, 0]), 4)
        (torch.Size([1, 49, 1]), None, 1.0, 0.0881)
    """
    key = "GGX" if isinstance(brdf, GGX) else repr(brdf)  # GGX: every roughness, any f0
    if key not in _DFG_CACHE:
        if len(_DFG_CACHE) >= 32:
            _DFG_CACHE.pop(next(iter(_DFG_CACHE)))
        from ..brdf import models, quadrature

        _DFG_CACHE[key] = tuple(_diskcache.cached(
            "dfg", key, (__file__, models.__file__, quadrature.__file__),
            lambda: _dfg_build(GGX(1.0) if isinstance(brdf, GGX) else brdf)))
    return _DFG_CACHE[key]


def _lerp_axis(tab: Tensor, x: Tensor, lo: float, hi: float, dim_size: int):
    """Index and weight of linear interpolation on a uniform grid (one-sided at the ends,
    so the derivative at an end is the end segment's slope)."""
    pos = ((x - lo) / (hi - lo) * (dim_size - 1)).clamp(0, dim_size - 1)
    i0 = pos.detach().floor().long().clamp(0, dim_size - 2)
    return i0, pos - i0.to(pos.dtype)


def dfg_lookup(brdf, cos_o: Tensor, roughness: Tensor | None = None) -> Tensor:
    """``(N,)`` view cosines (and GGX roughness ``(N,)``) → DFG ``(N, P)``, bilinear in
    ``(θo, roughness)``; differentiable in both.

    Example (Phong, exponent 20, at ``cos θo`` = 1, 0.5, 0.1):
        >>> from torch_sh.brdf import Phong
        >>> dfg_lookup(Phong(20.0), torch.tensor([1.0, 0.5, 0.1], dtype=torch.float64))
        tensor([[1.0000],
                [0.5005],
                [0.1468]], dtype=torch.float64)
    """
    tab, rs = dfg_table(brdf)
    tab = tab.to(dtype=cos_o.dtype, device=cos_o.device)
    theta = torch.acos(cos_o.clamp(_MIN_COS, 1 - 1e-12))
    ti, tw = _lerp_axis(tab, theta, 0.0, math.pi / 2, tab.shape[1])
    tw = tw[:, None]
    if rs is None:
        row = tab[0]
        return row[ti] * (1 - tw) + row[ti + 1] * tw
    r = roughness if roughness is not None else torch.full_like(cos_o, brdf.roughness)
    ri, rw = _lerp_axis(tab, r.to(cos_o.dtype), *DFG_ROUGHNESS, tab.shape[0])
    rw = rw[:, None]
    a = tab[ri, ti] * (1 - tw) + tab[ri, ti + 1] * tw
    b = tab[ri + 1, ti] * (1 - tw) + tab[ri + 1, ti + 1] * tw
    return a * (1 - rw) + b * rw


# ----------------------------------------------------------------------------- samples
@lru_cache(maxsize=16)
def _hammersley(k: int) -> Tensor:
    """``(k, 2)`` float64 points of the unit square: ``((i + ½)/k, radical inverse₂(i))``
    (one point, k = 1, is the centre)."""
    i = torch.arange(k, dtype=torch.int64)
    inv = torch.zeros(k, dtype=torch.float64)
    bit, x = 0.5, i.clone()
    for _ in range(max(1, k.bit_length())):
        inv += bit * (x & 1).to(torch.float64)
        x >>= 1
        bit /= 2
    return torch.stack([(i.to(torch.float64) + 0.5) / k, inv if k > 1 else inv + 0.5], -1)


def _g1(c: Tensor, a2: Tensor) -> Tensor:
    """Separable Smith ``G1 = 2c / (c + √(α² + (1 − α²) c²))`` (0 for c ≤ 0)."""
    c = c.clamp_min(0)
    return 2 * c / (c + (a2 + (1 - a2) * c * c).sqrt()).clamp_min(1e-30)


def _lobe_samples(brdf, sin_o: Tensor, cos_o: Tensor, alpha: Tensor, u: Tensor):
    """Local-frame samples of the lobe at ``wo = (sin θo, 0, cos θo)``: directions
    ``(N, k, 3)``, pdf ``(N, k)`` over solid angle, weights ``f_p cos/pdf`` up to a
    per-pixel constant ``(N, k, P)``."""
    u1, u2 = u[:, 0], u[:, 1]
    so, co = sin_o[:, None], cos_o[:, None]
    cph, sph = torch.cos(2 * math.pi * u2), torch.sin(2 * math.pi * u2)
    if isinstance(brdf, GGX):  # visible normals (Heitz 2018), view in the xz-plane
        a = alpha[:, None]
        a2 = a * a
        vx, vz = a * so, co
        vn = (vx * vx + vz * vz).sqrt()
        vx, vz = vx / vn, vz / vn                       # Vh = (vx, 0, vz); T1 = (0, 1, 0)
        r = u1.sqrt()
        t1, t2 = r * cph, r * sph
        s = 0.5 * (1 + vz)
        t2 = (1 - s) * (1 - t1 * t1).clamp_min(0).sqrt() + s * t2
        tz = (1 - t1 * t1 - t2 * t2).clamp_min(0).sqrt()
        nx, ny, nz = -t2 * vz + tz * vx, t1 + 0 * vx, t2 * vx + tz * vz  # t1 T1 + t2 T2 + tz Vh
        h = torch.stack([a * nx, a * ny, nz.clamp_min(0)], -1)
        h = h / h.norm(dim=-1, keepdim=True).clamp_min(1e-30)
        vh = (so * h[..., 0] + co * h[..., 2]).clamp_min(0)
        wo = torch.stack([so, torch.zeros_like(so), co], -1)
        l = 2 * vh[..., None] * h - wo
        hz2 = h[..., 2] ** 2
        D = a2 / (math.pi * (hz2 * (a2 - 1) + 1) ** 2)
        pdf = _g1(co, a2) * D / (4 * co)
        g = _g1(l[..., 2], a2)
        sf = (1 - vh) ** 5
        w = torch.stack([g * (1 - sf), g * sf], -1)
        return l, pdf, w
    e = max(brdf.exponent, 0.0)
    ct = u1 ** (1 / (e + 1))
    st = (1 - ct * ct).clamp_min(0).sqrt()
    if isinstance(brdf, BlinnPhong):  # h ~ cosˢ θh about n; l = reflect(v, h)
        h = torch.stack([st * cph, st * sph, ct], -1).expand(cos_o.shape[0], -1, -1)
        vh = so * h[..., 0] + co * h[..., 2]
        wo = torch.stack([so, torch.zeros_like(so), co], -1)
        l = 2 * vh[..., None] * h - wo
        pdf = (e + 1) / (2 * math.pi) * ct ** e / (4 * vh.clamp_min(1e-30))
        w = (l[..., 2].clamp_min(0) * vh.clamp_min(0))[..., None]
        return l, pdf, w
    # Phong: l ~ cosˢ about the mirror direction m = (−sin θo, 0, cos θo)
    e1x, e1z = co, so                                   # e1 = (cos θo, 0, sin θo), e2 = y
    lx = st * cph * e1x - ct * so
    ly = st * sph + 0 * so
    lz = st * cph * e1z + ct * co
    l = torch.stack([lx, ly, lz], -1)
    pdf = ((e + 1) / (2 * math.pi) * ct ** e).expand_as(lx)
    return l, pdf, l[..., 2].clamp_min(0)[..., None]


# ----------------------------------------------------------------------------- shading


def _fused_fis(env, chain, brdf, F: Tensor, sin_o: Tensor, cos_o: Tensor, alpha: Tensor,
               W: Tensor, dfg: Tensor, k: int, lights: bool, light_tolerance: float
               ) -> Tensor | None:
    """FIS (and its point lights) in one pass of the fused kernel, ``(B, N, C)``; None
    where it cannot serve (no kernel, another dtype or device, a gradient recorded)."""
    args = chain.fused_args(F, sin_o, cos_o, alpha, W, dfg)
    if args is None:
        return None
    if lights:
        dirs, phi = env.lights(light_rows(brdf, alpha))
        if dirs.requires_grad and torch.is_grad_enabled():
            return None
        dirs, phi = dirs.detach().contiguous(), phi.detach().contiguous()
    else:
        B, C = args[3], chain.channels
        dirs, phi = F.new_zeros(B, 0, 3), F.new_zeros(B, 0, C)
    u = _hammersley(k).to(dtype=cos_o.dtype) if k else F.new_zeros(0, 2)
    e = float(getattr(brdf, "exponent", 0.0))
    return _fused.ops("prefiltered").fis_forward(
        F.contiguous(), sin_o.contiguous(), cos_o.contiguous(), alpha.contiguous(),
        W.expand(F.shape[0], -1, -1).contiguous(), dfg.contiguous(), u, *args,
        0 if isinstance(brdf, GGX) else 1 if isinstance(brdf, BlinnPhong) else 2, e,
        FOOTPRINT_BIAS, dirs, phi,
        light_tolerance if dirs.shape[1] >= LIGHT_CUT_MIN else 0.0)


def _reflect_inputs(normal: Tensor, view: Tensor):
    """Unit n, the view clamped to the horizon, its local frame, ``sin θo, cos θo``."""
    F = local_frames(normal, view)                       # rows t, b, n
    n, t = F[:, 2], F[:, 0]
    v = normalize_dirs(view)
    nv = (n * v).sum(-1)
    cos_o = nv.clamp(_MIN_COS, 1.0)
    vt = v - nv[:, None] * n
    sin2 = (vt * vt).sum(-1)
    ok = sin2 > 1e-24
    # |v_t| with a finite gradient at v ∥ n; a view below the horizon is clamped to it
    sin_o = torch.where(ok, torch.where(ok, sin2, 1).sqrt(), 0) * (cos_o < 1)
    sin_o = torch.where(nv < _MIN_COS, math.sqrt(1 - _MIN_COS ** 2), sin_o)
    return F, n, t, sin_o, cos_o


#: Light-grid limits: cells across a lobe's half-maximum width (≈ 2.57 α) wanted, the
#: fewest that still resolve it, and the finest grid (rows; never finer than the map).
_LIGHT_CELLS, _LIGHT_CELLS_MIN, _LIGHT_ROWS_MAX = 6.0, 2.0, 256


def lights_resolve(alpha: Tensor, map_rows: int = _LIGHT_ROWS_MAX) -> bool:
    """Whether the light grid (at most 256 rows, and never finer than the map's
    ``map_rows``) puts two cells across lobes as sharp as ``α`` ``(N,)``: only then are
    lights worth separating (a sharper lobe would alias: a point light stands for a whole
    cell, and a lobe narrower than the cell sees all of it or none).

    Example: a lobe of ``α = 0.3`` is resolved, one of ``α = 0.001`` is not:
        >>> lights_resolve(torch.tensor([0.3])), lights_resolve(torch.tensor([0.001]))
        (True, False)
    """
    a = float(alpha.detach().min()) if alpha.numel() else 1.0
    rows = min(_LIGHT_ROWS_MAX, int(map_rows))
    return _LIGHT_CELLS_MIN * math.pi / (2.57 * max(a, 1e-6)) <= rows


def light_rows(brdf, alpha: Tensor) -> int:
    """Rows of the light grid for lobes as sharp as the sharpest ``α`` ``(N,)``: six cells
    across the lobe's half-maximum width, between 16 and 256 rows (and at most the map's:
    :meth:`~torch_sh.environment.Environment.lights` caps it).

    Example: ``α = 0.09`` needs 82 rows; sharper lobes stop at 256, wide ones at 16:
        >>> from torch_sh.brdf import GGX
        >>> [light_rows(GGX(0.3), torch.tensor([a])) for a in (0.09, 0.001, 1.0)]
        [82, 256, 16]
    """
    a = float(alpha.detach().min()) if alpha.numel() else 1.0
    rows = math.ceil(_LIGHT_CELLS * math.pi / (2.57 * max(a, 1e-6)))
    return int(min(_LIGHT_ROWS_MAX, max(16, rows)))


def _light_sum(env, brdf, F: Tensor, sin_o: Tensor, cos_o: Tensor, alpha: Tensor, rows: int
               ) -> Tensor:
    """``Σ_m Φ_m f_p(ω_m, v) max(n·ω_m, 0)`` over the point lights of ``env.lights(rows)``:
    ``(B, N, C, P)``, the BRDF evaluated exactly (per-pixel α for GGX)."""
    dirs, phi = env.lights(rows)                                        # (B, M, 3), (B, M, C)
    B, M, C = phi.shape
    N = F.shape[0]
    wo = torch.stack([sin_o, torch.zeros_like(sin_o), cos_o], -1)[:, None]   # (N, 1, 3)
    out = []
    step = max(1, _POINTS_PER_CHUNK // max(M, 1))
    for b in range(B):
        d, ph = dirs[b].to(F.dtype), phi[b].to(F.dtype)
        parts = []
        for i0 in range(0, N, step):
            Fi = F[i0:i0 + step]
            wi = torch.einsum("nij,mj->nmi", Fi, d)                            # (n, M, 3)
            if isinstance(brdf, GGX):
                f = brdf.with_alpha(wi, wo[i0:i0 + step].expand_as(wi),
                                    alpha[i0:i0 + step, None].expand(wi.shape[:2]))
            else:
                f = brdf(wi, wo[i0:i0 + step].expand_as(wi))                  # (n, M, P)
            parts.append(torch.einsum("nmp,nm,mc->ncp", f, wi[..., 2].clamp_min(0), ph))
        out.append(torch.cat(parts, 0) if parts else F.new_zeros(0, C, brdf.parts))
    return torch.stack(out)


def _check_inputs(env, normal, view, specular, roughness, samples, lights, light_tolerance):
    """The arguments of :func:`shade_prefiltered` checked (one-line TypeError/ValueError);
    returns ``specular`` ``(N, C)`` (a ``(N, 1)`` one expanded to the map's C), k and the
    light tolerance."""
    from ..environment import Environment

    if not isinstance(env, Environment):
        raise TypeError(f"env must be a torch_sh.Environment (the prefiltered path reads its "
                        f"chains), got {type(env).__name__}")
    for name, x, cols in (("normal", normal, 3), ("view", view, 3), ("specular", specular, 0),
                          ("roughness", roughness, -1)):
        if x is None and name == "roughness":
            continue
        check_float_tensor(x, name)
        N = normal.shape[0] if normal.ndim else 0
        want = (N,) if cols < 0 else (N, cols or env.channels)
        ok = x.shape == want or (cols == 0 and x.shape == (N, 1))
        if not ok:
            alt = f" or ({N}, 1)" if cols == 0 and want != (N, 1) else ""
            raise ValueError(f"{name} must have shape {want}{alt}, one row per pixel of "
                             f"normal (N, 3), got {tuple(x.shape)}")
    check_same_dtype(("normal", normal), ("view", view), ("specular", specular),
                     ("roughness", roughness), ("the Environment's map", env.image))
    want = f"samples must be an int in [0, {MAX_SAMPLES}] (0: split-sum), got"
    if isinstance(samples, bool) or not isinstance(samples, numbers.Integral):
        raise TypeError(f"{want} {type(samples).__name__} {samples!r}")
    if not 0 <= samples <= MAX_SAMPLES:
        raise ValueError(f"{want} {samples}")
    if not isinstance(lights, bool):
        raise TypeError(f"lights must be a bool, got {type(lights).__name__} {lights!r}")
    if light_tolerance is None:
        light_tolerance = LIGHT_TOLERANCE
    want = "light_tolerance must be a finite number >= 0 (0: every light exactly), got"
    if isinstance(light_tolerance, bool) or not isinstance(light_tolerance, numbers.Real):
        raise TypeError(f"{want} {type(light_tolerance).__name__} {light_tolerance!r}")
    if not 0 <= light_tolerance < math.inf:
        raise ValueError(f"{want} {light_tolerance!r}")
    return specular.expand(-1, env.channels), int(samples), float(light_tolerance)


def shade_prefiltered(env, brdf, normal: Tensor, view: Tensor, specular: Tensor,
                      roughness: Tensor | None = None, samples: int = 0,
                      lights: bool = False, light_tolerance: float | None = None) -> Tensor:
    """Specular radiance of N pixels from a prefiltered chain: ``(B_e, N, C)``.

    ``normal``, ``view`` ``(N, 3)``; ``specular`` ``(N, C)`` (colour, or F0 for GGX,
    combined by ``brdf.part_weights``); ``roughness`` ``(N,)`` per-pixel GGX roughness
    (None: the BRDF's own); ``samples`` 0 for split-sum, else k FIS samples (module
    docstring). ``env`` is a :class:`torch_sh.environment.Environment`; its ``B_e`` maps
    are all shaded. Chains: split-sum reads the ``"ggx"`` chain for GGX and the compact
    ``"phong"`` chain for Phong-type lobes; FIS footprints always read the compact chain
    (GGX's heavy-tailed kernel would leak bright lights into every sample).

    ``lights``: take the map's brightest texels out as point lights
    (:meth:`~torch_sh.environment.Environment.lights`, on a grid six cells across the
    lobe), sum them with the BRDF, and split-sum or importance-sample only the
    residual map, whose dynamic range is then small: what makes both converge under studio
    lights and suns (a lobe narrower than a light cell would alias: keep ``lights`` for
    lobes the grid resolves, as the planner does). ``light_tolerance`` (≥ 0; None:
    :data:`LIGHT_TOLERANCE`): where there are at least :data:`LIGHT_CUT_MIN` lights, the
    fused kernel sums them through a light cut (Lightcuts, Walter et al. 2005: a tree of
    light clusters, refined per pixel, largest bound first, until each kept cluster's bound
    on its share is at most this fraction of the pixel's value; a cluster adds its power
    at its brightest light's direction); 0 sums every light exactly, as the eager path
    always does.

    CPU float32/float64 calls that record no gradient run the fused kernel
    (``csrc/prefiltered.cpp``: one pass per pixel over its samples and lights); others,
    and every call that needs a gradient, the eager code below (the same values).

    Example (the white furnace): under uniform radiance 1, split-sum and FIS both return
    the directional albedo, here 1 for a white Phong lobe seen along the normal:

        >>> import torch_sh
        >>> env = torch_sh.Environment(torch.ones(3, 16, 32, dtype=torch.float64))
        >>> n = torch.nn.functional.normalize(torch.randn(4, 3, dtype=torch.float64), dim=-1)
        >>> white = torch.ones(4, 3, dtype=torch.float64)
        >>> phong = torch_sh.Phong(20.0)
        >>> out = [shade_prefiltered(env, phong, n, n, white, samples=k) for k in (0, 16)]
        >>> out[0].shape, [bool(torch.allclose(o, torch.ones_like(o))) for o in out]
        (torch.Size([1, 4, 3]), [True, True])
    """
    if not supports(brdf):
        raise TypeError(f"the prefiltered path supports GGX, BlinnPhong and Phong, got {brdf!r}")
    specular, k, light_tolerance = _check_inputs(env, normal, view, specular, roughness,
                                                 samples, lights, light_tolerance)
    N = normal.shape[0]
    if roughness is not None and isinstance(brdf, GGX):
        roughness = roughness.clamp(*DFG_ROUGHNESS)
    F, n, t, sin_o, cos_o = _reflect_inputs(normal, view)
    dfg = dfg_lookup(brdf, cos_o, roughness if isinstance(brdf, GGX) else None)   # (N, P)
    W = brdf.part_weights(specular)                                                # (N, C, P)
    alpha = equivalent_alpha(brdf, roughness)
    alpha = alpha if isinstance(alpha, Tensor) else torch.full_like(cos_o, alpha)
    alpha = alpha.to(cos_o.dtype)
    refl = 2 * cos_o[:, None] * n - (cos_o[:, None] * n + sin_o[:, None] * t)     # mirror of v
    # split-sum reads GGX's own (Karis) chain for GGX; FIS footprints the compact one
    chain = env.chain("ggx" if k == 0 and isinstance(brdf, GGX) else "phong", residual=lights)
    fused = _fused_fis(env, chain, brdf, F, sin_o, cos_o, alpha, W, dfg, k, lights,
                       light_tolerance)
    if fused is not None:
        return fused
    extra = None
    if lights:
        extra = _light_sum(env, brdf, F, sin_o, cos_o, alpha, light_rows(brdf, alpha))
    if k == 0:
        L = chain.sample(refl, alpha)                                              # (B, N, C)
        if extra is None:
            return (W * dfg[:, None, :]).sum(-1)[None] * L
        return (W * (dfg[:, None, :] * L[..., None] + extra)).sum(-1)
    u = _hammersley(k).to(dtype=cos_o.dtype, device=cos_o.device)
    out = []
    step = max(1, _POINTS_PER_CHUNK // k)
    for i0 in range(0, max(N, 1), step):  # N = 0: one empty chunk (empty in, empty out)
        sl = slice(i0, i0 + step)
        m = cos_o[sl].shape[0]
        l, pdf, w = _lobe_samples(brdf, sin_o[sl], cos_o[sl], alpha[sl], u)
        Fi = F[sl]
        lw = torch.einsum("nki,nij->nkj", l, Fi)            # local → world: Fᵀ l
        lw = lw / lw.norm(dim=-1, keepdim=True).clamp_min(1e-30)
        a_f = (FOOTPRINT_BIAS / (4 * math.pi * k * pdf.clamp_min(1e-30))).sqrt().clamp(max=1.0)
        L = chain.sample(lw.reshape(-1, 3), a_f.reshape(-1))
        L = L.reshape(L.shape[0], m, k, chain.channels)
        num = torch.einsum("bnkc,nkp->bncp", L, w)
        den = w.sum(1)                                                             # (m, P)
        ok = den > 0
        est = torch.where(ok[None, :, None, :], num / torch.where(ok, den, 1)[None, :, None, :],
                          chain.sample(refl[sl], alpha[sl])[..., None])           # (B, m, C, P)
        term = dfg[sl, None, :] * est
        if extra is not None:
            term = term + extra[:, sl]
        out.append((W[sl] * term).sum(-1))
    return torch.cat(out, 1)

