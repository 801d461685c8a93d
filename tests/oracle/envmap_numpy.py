"""Independent NumPy float64 reference for environment-map shading (written from formulas).

Nothing here reads or mirrors ``torch_sh``; the BRDFs come from :mod:`tests.oracle.sh_numpy`.

Conventions
-----------
Unit directions ``(x, y, z)``, polar axis ``+z``; ``θ`` from ``+z``, ``φ`` from ``+x`` toward
``+y`` in ``[0, 2π)``.  A lat-long map is ``(C, H, W)``; pixel centre ``(i, j)`` is
``θ_i = π (i + ½)/H``, ``φ_j = 2π (j + ½)/W``; texel solid angle
``(cos(π i/H) − cos(π (i+1)/H)) 2π/W``.

The environment radiance ``L(ω)`` of a map is its **bilinear interpolant** in ``(θ, φ)`` pixel
coordinates, periodic in ``φ`` and clamped in ``θ`` to the first / last row centre (within half
a texel of a pole it is the nearest row interpolated in ``φ`` only).  Between consecutive
texel-centre lines ("texel cells", ``(H + 1) × W`` of them, the two polar rows being half
cells) ``L`` is an exact bilinear polynomial in ``(θ, φ)``; every quadrature below that touches
``L`` is aligned with those cells, so ``L``'s kinks never degrade it.

Contents
--------
* :func:`latlong_lookup` - ``L`` at directions.
* :func:`shade_exact` - ``Lo = ∫ L(ωi) f(ωi, ωo) max(n·ωi, 0) dωi`` per pixel: a hierarchy of
  cubic interpolants of the cosine-weighted BRDF on sub-grids of the texel grid, integrated
  exactly against ``L``, plus adaptive texel-aligned cubature (exact horizon cut) wherever
  that interpolant is not accurate - notes above :func:`_lagrange`.
* :func:`prefilter_texel_sum` - Karis' GGX prefiltered map (n = v = r) as an exact texel sum.
* :func:`directional_albedo`, :func:`ggx_dfg` - ``∫ f cos θi dωi`` by a polar rule around the
  mirror direction, graded toward it, with the horizon cut analytically on every ring.
* :func:`sphere_scene_headon` - normals / views of an orthographic view of a unit sphere.
"""

from __future__ import annotations

import hashlib
import math
import weakref
from collections import OrderedDict

import numpy as np

from . import sh_numpy as _sh
from .brdf_numpy import ggx_parts as _ggx_parts

__all__ = ["latlong_lookup", "shade_exact", "prefilter_texel_sum", "directional_albedo",
           "ggx_dfg", "sphere_scene_headon"]

_F = np.float64
_PI = math.pi
_TWO_PI = 2.0 * math.pi


def _gl01(q: int):
    """Gauss-Legendre nodes / weights on [0, 1]."""
    x, w = np.polynomial.legendre.leggauss(int(q))
    return 0.5 * (x + 1.0), 0.5 * w


class _GLTable(dict):
    def __missing__(self, q):
        self[q] = v = _gl01(q)
        return v


_GL = _GLTable()


def _unit(d):
    d = np.asarray(d, _F)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def _sph(theta, phi):
    st = np.sin(theta)
    return np.stack(np.broadcast_arrays(st * np.cos(phi), st * np.sin(phi), np.cos(theta)), -1)


# ----------------------------------------------------------------------------
# 1. bilinear lookup
# ----------------------------------------------------------------------------

def latlong_lookup(env, dirs) -> np.ndarray:
    """Bilinear interpolant ``L`` of ``env (C, H, W)`` at ``dirs (N, 3)`` -> ``(N, C)``.

    Continuous pixel coordinates ``u = θ H/π − ½`` (rows), ``v = φ W/(2π) − ½`` (columns);
    ``u`` is clamped to ``[0, H − 1]`` (poles), ``v`` wraps (column ``W − 1`` neighbours column
    0).  ``θ = atan2(hypot(x, y), z)``, ``φ = atan2(y, x) mod 2π``; non-unit ``dirs`` are
    normalised.
    """
    env = np.asarray(env, _F)
    C, H, W = env.shape
    d = _unit(dirs).reshape(-1, 3)
    theta = np.arctan2(np.hypot(d[:, 0], d[:, 1]), d[:, 2])
    phi = np.mod(np.arctan2(d[:, 1], d[:, 0]), _TWO_PI)
    u = np.clip(theta * (H / _PI) - 0.5, 0.0, H - 1.0)
    i0 = np.clip(np.floor(u).astype(np.int64), 0, max(H - 2, 0))
    fu = u - i0
    i1 = np.minimum(i0 + 1, H - 1)
    v = phi * (W / _TWO_PI) - 0.5
    j0f = np.floor(v)
    fv = v - j0f
    j0 = np.mod(j0f.astype(np.int64), W)
    j1 = np.mod(j0 + 1, W)
    e = np.moveaxis(env, 0, -1)                          # (H, W, C)
    fu, fv = fu[:, None], fv[:, None]
    return ((1.0 - fu) * ((1.0 - fv) * e[i0, j0] + fv * e[i0, j1])
            + fu * ((1.0 - fv) * e[i1, j0] + fv * e[i1, j1]))


# ----------------------------------------------------------------------------
# 3. Karis prefilter as an exact texel sum
# ----------------------------------------------------------------------------

def prefilter_texel_sum(env, dirs, roughness, max_elems: int = 1 << 23) -> np.ndarray:
    """GGX-prefiltered radiance (Karis 2013, n = v = r) as an exact sum over all texels.

    ``Σ_t L_t D(h_t) max(r·ω_t, 0) Ω_t / Σ_t D(h_t) max(r·ω_t, 0) Ω_t`` with ``r = dirs (N, 3)``
    (normalised), ``ω_t`` the texel centre, ``Ω_t`` its exact solid angle,
    ``h_t = normalize(ω_t + r)`` and ``D = α²/(π((r·h)²(α² − 1) + 1)²)``, ``α = roughness²``.
    ``(r·h)² = (1 + r·ω_t)/2`` is used (the same number as normalising ``ω_t + r``).
    Returns ``(N, C)``.
    """
    env = np.asarray(env, _F)
    C, H, W = env.shape
    om = _sh.latlong_directions(H, W).reshape(-1, 3)
    sa = _sh.latlong_solid_angles(H, W).reshape(-1)
    Lt = env.reshape(C, -1).T                              # (T, C)
    r = _unit(dirs).reshape(-1, 3)
    a2 = float(roughness) ** 4
    out = np.empty((r.shape[0], C), _F)
    step = max(1, int(max_elems) // om.shape[0])
    for s in range(0, r.shape[0], step):
        c = r[s:s + step] @ om.T                           # (n, T) = r . w_t
        ch2 = 0.5 * (1.0 + c)
        D = a2 / (_PI * (ch2 * (a2 - 1.0) + 1.0) ** 2)
        wgt = D * np.clip(c, 0.0, None) * sa[None, :]
        out[s:s + step] = (wgt @ Lt) / wgt.sum(axis=1, keepdims=True)
    return out


# ----------------------------------------------------------------------------
# 5. head-on sphere scene
# ----------------------------------------------------------------------------

def sphere_scene_headon(n: int, view=(1.0, 0.0, 0.0)):
    """Orthographic head-on view of a unit sphere on an ``n × n`` image grid.

    Image plane orthogonal to ``view`` (unit direction toward the camera); ``up`` is ``+z``
    (``+x`` when ``view`` is parallel to ``z``), ``right = normalize(up × view)``,
    ``up' = view × right``.  Pixel ``(i, j)`` (row i from the top) has normalised coordinates
    ``u = 2 (j + ½)/n − 1`` (right), ``v = 1 − 2 (i + ½)/n`` (up); pixels with
    ``u² + v² < 1`` are kept in row-major order.  Returns ``normals (N, 3)`` (the visible
    sphere point ``u right + v up' + sqrt(1 − u² − v²) view``) and ``views (N, 3)`` (``view``
    repeated).
    """
    vw = _unit(np.asarray(view, _F).reshape(3))
    up = np.array([0.0, 0.0, 1.0]) if abs(vw[2]) < 1.0 - 1e-12 else np.array([1.0, 0.0, 0.0])
    right = np.cross(up, vw)
    right /= np.linalg.norm(right)
    up2 = np.cross(vw, right)
    c = (np.arange(int(n)) + 0.5) * (2.0 / n)
    u = (c - 1.0)[None, :]
    v = (1.0 - c)[:, None]
    u, v = np.broadcast_arrays(u, v)
    rr = u * u + v * v
    inside = rr < 1.0
    u, v, rr = u[inside], v[inside], rr[inside]
    w = np.sqrt(1.0 - rr)
    nrm = u[:, None] * right + v[:, None] * up2 + w[:, None] * vw
    nrm = _unit(nrm)
    return nrm, np.repeat(vw[None, :], nrm.shape[0], axis=0)


# ----------------------------------------------------------------------------
# 4. directional albedo
# ----------------------------------------------------------------------------

def _rect_rules(rects, grp, integrand, qhi, qlo):
    """``Q_hi``, ``|Q_hi − Q_lo|`` (max over channels) of tensor Gauss rules on rectangles."""
    M = rects.shape[0]
    da = rects[:, 1] - rects[:, 0]
    db = rects[:, 3] - rects[:, 2]
    Q = []
    for q in (qhi, qlo):
        x, w = _GL[q]
        a = (rects[:, 0:1] + da[:, None] * x[None, :])[:, :, None]
        b = (rects[:, 2:3] + db[:, None] * x[None, :])[:, None, :]
        a, b = np.broadcast_arrays(a, b)
        v = integrand(a.reshape(-1), b.reshape(-1), np.repeat(grp, q * q))
        v = v.reshape(M, q * q, -1)
        ww = (da * db)[:, None] * np.outer(w, w).reshape(1, -1)
        Q.append((v * ww[:, :, None]).sum(axis=1))
    return Q[0], np.abs(Q[0] - Q[1]).max(axis=1)


def _adaptive_rect(rects, grp, ngroups, integrand, rel_tol, qhi=6, qlo=4, max_iter=80,
                   abs_floor=0.0, max_rects=1 << 20):
    """Vectorised adaptive tensor Gauss-Legendre cubature over rectangles (global control).

    ``rects (M, 4) = [a0, a1, b0, b1]``, ``grp (M,)`` the integral each rectangle belongs to;
    ``integrand(a, b, g) -> (n, C)`` (Jacobians included).  Every leaf carries a ``qhi²`` rule
    value and the estimate ``|Q_hi − Q_lo|``; while a group's summed estimate exceeds
    ``rel_tol |Σ Q_hi| + abs_floor`` its leaves with an above-average estimate are split into
    four.  Returns ``(ngroups, C)``.
    """
    rects = np.asarray(rects, _F).reshape(-1, 4)
    grp = np.asarray(grp, np.int64).reshape(-1)
    qh, err = _rect_rules(rects, grp, integrand, qhi, qlo)
    for _ in range(max_iter):
        tot = np.zeros((ngroups, qh.shape[1]), _F)
        np.add.at(tot, grp, qh)
        gerr = np.bincount(grp, weights=err, minlength=ngroups)
        cnt = np.bincount(grp, minlength=ngroups)
        lim = rel_tol * np.abs(tot).max(axis=1) + abs_floor
        open_ = gerr > lim
        split = open_[grp] & (err > gerr[grp] / np.maximum(cnt[grp], 1))
        if not split.any() or rects.shape[0] + 3 * int(split.sum()) > max_rects:
            break
        r = rects[split]
        am = 0.5 * (r[:, 0] + r[:, 1])
        bm = 0.5 * (r[:, 2] + r[:, 3])
        kids = np.concatenate([
            np.stack([r[:, 0], am, r[:, 2], bm], 1), np.stack([am, r[:, 1], r[:, 2], bm], 1),
            np.stack([r[:, 0], am, bm, r[:, 3]], 1), np.stack([am, r[:, 1], bm, r[:, 3]], 1)])
        kg = np.tile(grp[split], 4)
        kq, ke = _rect_rules(kids, kg, integrand, qhi, qlo)
        keep = ~split
        rects = np.concatenate([rects[keep], kids])
        grp = np.concatenate([grp[keep], kg])
        qh = np.concatenate([qh[keep], kq])
        err = np.concatenate([err[keep], ke])
    tot = np.zeros((ngroups, qh.shape[1]), _F)
    np.add.at(tot, grp, qh)
    gerr = np.bincount(grp, weights=err, minlength=ngroups)
    return tot, gerr, rel_tol * np.abs(tot).max(axis=1) + abs_floor


def _graded_breaks(lo: float, hi: float, a0: float = 1e-8, nend: int = 24, peak: bool = False):
    """Breakpoints on ``[lo, hi]`` graded geometrically toward both ends (``peak``: toward
    ``lo`` only, from ``lo + a0`` doubling)."""
    if hi <= lo:
        return np.array([lo, hi])
    if peak:
        br, x = [lo], a0
        while lo + x < 0.5 * (lo + hi):
            br.append(lo + x)
            x *= 2.0
        br.append(hi)
        return np.unique(np.asarray(br))
    g = [2.0 ** -k for k in range(nend, 0, -1)]
    g = np.asarray([0.0] + g + [1.0 - t for t in reversed(g)] + [1.0])
    return np.unique(lo + (hi - lo) * g)


def _albedo_rects(br, p):
    br = np.unique(np.concatenate([np.linspace(br[k], br[k + 1], p + 1)
                                   for k in range(br.size - 1)]))
    tb = np.linspace(0.0, 1.0, 2 * p + 1)
    return np.stack(np.broadcast_arrays(br[:-1, None], br[1:, None], tb[None, :-1],
                                        tb[None, 1:]), -1).reshape(-1, 4)


def _arc(num, den):
    """Half-width of ``{γ : den cos γ > num}`` for ``den >= 0``: π, 0 or ``acos(num/den)``."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(num < -den, _PI, np.where(num >= den, 0.0,
                        np.arccos(np.clip(num / np.where(den > 0, den, 1.0), -1.0, 1.0))))


def _albedo_mirror(brdf, co, so, p, tol, budget):
    """Polar rule around the mirror direction (see :func:`directional_albedo`)."""
    rects, grp = [], []
    for gi, c in enumerate(co):
        a_s = math.atan2(c, so[gi])
        br = np.unique(np.concatenate([_graded_breaks(0.0, a_s, peak=True),
                                       _graded_breaks(a_s, _PI - a_s),
                                       [min(0.5 * _PI, _PI - a_s)]]))
        r = _albedo_rects(br[br <= _PI - a_s], p)
        rects.append(r)
        grp.append(np.full(r.shape[0], gi))

    def integrand(al, t, g):
        c, s = co[g], so[g]
        ca, sa = np.cos(al), np.sin(al)
        Dl = _arc(-c * ca, s * sa)
        ph = Dl * t
        cp, sp = np.cos(ph), np.sin(ph)
        wi = np.stack([-s * ca + sa * cp * c, sa * sp, c * ca + sa * cp * s], -1)
        wo = np.stack([s, np.zeros_like(s), c], -1)
        f = np.asarray(brdf(wi, wo), _F).reshape(wi.shape[0], -1)
        return f * (2.0 * Dl * sa * np.clip(wi[:, 2], 0.0, None))[:, None]

    return _adaptive_rect(np.concatenate(rects), np.concatenate(grp), co.size, integrand, tol,
                          abs_floor=1e-300, max_rects=budget)


def _albedo_half(brdf, co, so, p, tol, budget):
    """Polar rule for the half vector around the normal (see :func:`directional_albedo`)."""
    rects, grp = [], []
    for gi, c in enumerate(co):
        b0 = 0.5 * math.atan2(c, so[gi])
        b1 = 0.5 * _PI - b0
        br = np.unique(np.concatenate([_graded_breaks(0.0, b0, peak=True), _graded_breaks(b0, b1)]))
        r = _albedo_rects(br, p)
        rects.append(r)
        grp.append(np.full(r.shape[0], gi))

    def integrand(be, t, g):
        c, s = co[g], so[g]
        cb, sb = np.cos(be), np.sin(be)
        Gm = _arc(-c * (cb * cb - sb * sb), s * 2.0 * sb * cb)
        ga = Gm * t
        h = np.stack([sb * np.cos(ga), sb * np.sin(ga), cb], -1)
        wo = np.stack([s, np.zeros_like(s), c], -1)
        oh = (h * wo).sum(-1)
        wi = 2.0 * oh[:, None] * h - wo
        f = np.asarray(brdf(wi, wo), _F).reshape(wi.shape[0], -1)
        jac = 2.0 * Gm * sb * 4.0 * np.clip(oh, 0.0, None) * np.clip(wi[:, 2], 0.0, None)
        return f * jac[:, None]

    return _adaptive_rect(np.concatenate(rects), np.concatenate(grp), co.size, integrand, tol,
                          abs_floor=1e-300, max_rects=budget)


def directional_albedo(brdf, cos_o, parts=None, rel_tol: float = 1e-9) -> np.ndarray:
    """``a(θo) = ∫ f(ωi, ωo) max(cos θi, 0) dωi`` with ``ωo = (sin θo, 0, cos θo)`` (local frame).

    ``brdf(wi (M, 3), wo (M, 3)) -> (M,)`` or ``(M, C)``; ``cos_o`` scalar or ``(M,)`` (clipped
    to [0, 1]).  Returns ``(M,)`` or ``(M, C)`` (a scalar ``cos_o`` drops the leading axis).

    Two exact parametrisations of the upper hemisphere, each cut at the horizon analytically
    and integrated by :func:`_adaptive_rect` (Gauss 6² vs 4², global error control):

    * around the mirror direction ``r = (−so, 0, co)``:
      ``ωi = cos α r + sin α (cos φ e1 + sin φ e2)``, ``e1 = (co, 0, so)``, ``e2 = (0, 1, 0)``,
      ``cos θi = co cos α + so sin α cos φ``, the part above the horizon of every ring is
      ``|φ| < Δ(α)``, integrated as ``φ = Δ(α) t``; radial panels graded geometrically toward
      0 (down to 1e-8 rad) and toward ``atan2(co, so)``, ``π − atan2(co, so)`` where the cut
      opens / closes (natural for Phong-like lobes);
    * over the half vector ``h`` (polar angle β around the normal, azimuth γ):
      ``ωi = 2 (ωo·h) h − ωo``, ``dωi = 4 (ωo·h) dωh``, ``cos θi > 0`` iff
      ``so sin 2β cos γ > −co cos 2β`` (natural for microfacet / Blinn lobes, which are round
      in ``h`` but very anisotropic in ``ωi`` at grazing views).

    The integrand is even in the azimuth (isotropic BRDF, ``ωo`` in the xz-plane): weights
    doubled.  Both rules run with a bounded budget; per view the one with the smaller error
    estimate is kept (rerun with a larger budget if neither reached ``rel_tol``).  Relative
    accuracy ~1e-11 at the default ``rel_tol`` (checked against ``parts=2`` for GGX
    roughness 0.05 - 1, Phong / Blinn-Phong 1 - 10⁴, ``cos θo`` down to 1e-3).

    ``parts``: ``None`` or a positive integer ``p``: ``rel_tol`` divided by ``100^(p−1)`` and
    every initial panel split ``p × p`` (for convergence checks).
    """
    p = 1 if parts is None else int(parts)
    if p < 1:
        raise ValueError("parts must be a positive integer")
    tol = float(rel_tol) * 1e-2 ** (p - 1)
    co = np.clip(np.asarray(cos_o, _F), 0.0, 1.0)
    scalar = co.ndim == 0
    co = co.reshape(-1)
    so = np.sqrt(1.0 - co * co)
    budget = 6000 * p * p * co.size
    ta, ea, la = _albedo_mirror(brdf, co, so, p, tol, budget)
    tb, eb, lb = _albedo_half(brdf, co, so, p, tol, budget)
    use_b = eb / lb < ea / la
    res = np.where(use_b[:, None], tb, ta)
    bad = np.minimum(ea / la, eb / lb) > 1.0
    for gi in np.flatnonzero(bad):
        fn = _albedo_half if use_b[gi] else _albedo_mirror
        res[gi] = fn(brdf, co[gi:gi + 1], so[gi:gi + 1], p, tol, 1 << 20)[0][0]
    if _returns_scalar(brdf):
        res = res[:, 0]
    return res[0] if scalar else res


def _returns_scalar(brdf) -> bool:
    wi = np.array([[0.0, 0.0, 1.0]])
    return np.asarray(brdf(wi, wi)).ndim == 1


def ggx_dfg(roughness, cos_o, parts=None) -> np.ndarray:
    """Split-sum terms of GGX with Schlick Fresnel: ``a(θo) = f0 A + B`` -> ``(M, 2)`` = (A, B).

    ``A = ∫ D G (1 − s)/(4 cos θi cos θo) cos θi dωi``,
    ``B = ∫ D G s/(4 cos θi cos θo) cos θi dωi``,
    ``s = (1 − ωi·h)^5``, ``G = G1(cos θi) G1(cos θo)`` (separable Smith), ``α = roughness²``:
    :func:`directional_albedo` of ``brdf_numpy.ggx_parts(sh_numpy.ggx, roughness)``.
    """
    return directional_albedo(_ggx_parts(_sh.ggx, roughness), cos_o, parts=parts)


# ----------------------------------------------------------------------------
# 2. exact shading
# ----------------------------------------------------------------------------
#
# Notation: K(ω) = f(ω_local, ωo_local) max(n·ω, 0) (the cosine-weighted BRDF of one pixel), so
# Lo = ∫ L K.  "Texel cells" are the rectangles between texel-centre lines in (θ, φ) (rows
# k = 0..H, the first and last half cells touching the poles; columns j = 0..W-1 between
# φ_j and φ_{j+1}); inside one, L is exactly bilinear, so every rule below is exact in L.
#
# 1. Interpolation levels.  Level ℓ samples K on a sub-grid of texel centres (rows
#    S = {0, m, 2m, ...} ∪ {H-1}, columns {0, m, 2m, ...}, m = 2^ℓ, the coarsest step
#    ~0.1 rad) and represents it by the tensor cubic Lagrange interpolant K̃ (4 × 4 nodes
#    around each level cell; the θ grid continues across the poles by reflection
#    θ → −θ, φ → φ + π, the same point of the sphere, so K̃ is smooth there).  ∫_cell L K̃ is
#    exact (precomputed moments of L against the cardinal functions).  Below the horizon K
#    is continued for the interpolation by a C² Hestenes reflection along the meridian
#    through n (depth s -> heights s/3, 2s/3, s: K*(−s) = 15 K(s/3) − 24 K(2s/3) + 10 K(s)),
#    so K̃ stays accurate up to the horizon; integrals are taken over the part above the
#    horizon only, cut exactly (:func:`_cut_nodes`).
# 2. Refinement.  A level cell goes to the next finer level when its error estimate (the
#    spread of shifted-stencil interpolants at its centre × its area × its largest |L|,
#    calibrated by E_CAL) is among the largest that exceed, summed per pixel, a share of
#    rel_tol (:func:`_budget_flags`); or when it is near the mirror direction r; or when the
#    half-vector grid of :meth:`_Shader.heavy` sees structure finer than it; or when it is too
#    large for a lobe that is sharp in the half-vector domain (:meth:`_Shader.h_forced`:
#    microfacet / Blinn lobes are round in h but, at grazing views, thin in ωi by the factor
#    ωo·h).  Finest-level (texel) cells so flagged are integrated directly.
# 3. Direct cubature (:meth:`_Shader.direct`): texel-aligned sub-rectangles, Gauss 4² (result)
#    vs 3² (estimate), horizon cut exactly, global per-pixel error control, and forced
#    splitting near r down to the probed lobe size (:meth:`_Shader.probe`) and near the
#    half-vector peak (:meth:`_Shader.h_forced`).
# Tolerances are relative to a per-pixel estimate of |Lo| (the larger of the top level's
# ∫ L K̃ and L(r) × albedo); a pixel whose result comes out far below its estimate is redone
# with the result as the estimate.

_EXT_B = np.array([1.0 / 3.0, 2.0 / 3.0, 1.0])
_EXT_A = np.array([15.0, -24.0, 10.0])      # Σ a b^k = (−1)^k, k = 0, 1, 2


def _lagrange(nodes, t):
    """Cubic Lagrange cardinals: ``nodes (..., 4)``, ``t (...)`` -> ``(..., 4)``."""
    x = np.asarray(nodes, _F)
    t = np.asarray(t, _F)[..., None]
    out = []
    for a in range(4):
        v = np.ones(np.broadcast_shapes(x.shape[:-1] + (1,), t.shape), _F)[..., 0]
        for b in range(4):
            if b != a:
                v = v * (t[..., 0] - x[..., b]) / (x[..., a] - x[..., b])
        out.append(v)
    return np.stack(out, -1)


def _lagrange_uniform(s):
    """Cubic Lagrange cardinals on the uniform nodes −1, 0, 1, 2 at ``s (...)`` -> ``(..., 4)``."""
    s = np.asarray(s, _F)
    sm, s1, s2 = s + 1.0, s - 1.0, s - 2.0
    return np.stack([-s * s1 * s2 / 6.0, sm * s1 * s2 / 2.0, -sm * s * s2 / 2.0,
                     sm * s * s1 / 6.0], -1)


class _Level:
    pass


class _Map:
    pass


def _build_level(mp, m: int):
    H, W, h, hp = mp.H, mp.W, mp.h, mp.hp
    lv = _Level()
    lv.m = m
    S = np.unique(np.r_[np.arange(0, H, m), H - 1])
    Hk, Wk = S.size, W // m
    lv.S, lv.Hk, lv.Wk = S, Hk, Wk
    thS = _PI * (S + 0.5) / H
    lv.E = np.r_[-thS[2::-1], thS, _TWO_PI - thS[:-4:-1]]             # (Hk + 6,)
    lv.ext_row = np.r_[[2, 1, 0], np.arange(Hk), [Hk - 1, Hk - 2, Hk - 3]]
    lv.ext_shift = np.r_[[True] * 3, [False] * Hk, [True] * 3]
    P = np.arange(Hk + 1)
    lv.th0 = np.maximum(lv.E[P + 2], 0.0)
    lv.th1 = np.minimum(lv.E[P + 3], _PI)
    lv.kstart = np.r_[0, S[:-1] + 1, H]
    lv.kend = np.r_[1, S[1:] + 1, H + 1]
    lv.P_of_k = np.searchsorted(S, np.arange(H + 1), side="left")
    lv.ph0 = _TWO_PI * (m * np.arange(Wk) + 0.5) / W
    phK = _TWO_PI * (m * np.arange(Wk) + 0.5) / W
    lv.node_dir = _sph(thS[:, None], phK[None, :]).reshape(-1, 3)
    # 6 x 6 patch of flat node indices around every cell (ext rows P..P+5, cols Q-2..Q+3)
    er = P[:, None] + np.arange(6)[None, :]                               # (Hk+1, 6)
    rows = lv.ext_row[er]
    shift = lv.ext_shift[er]
    cols = (np.arange(Wk)[:, None] + np.arange(-2, 4)[None, :]) % Wk       # (Wk, 6)
    cols = (cols[None, :, None, :] + np.where(shift, Wk // 2, 0)[:, None, :, None]) % Wk
    lv.patch = (rows[:, None, :, None] * Wk + cols).astype(np.int64)      # (Hk+1, Wk, 6, 6)
    # detector weights at the cell centre: theta variants (std, minus, plus), phi variants
    thm = 0.5 * (lv.th0 + lv.th1)
    lv.det_t = np.stack([_lagrange(lv.E[er[:, o:o + 4]], thm) for o in (1, 0, 2)], 1)
    um = 0.5
    lv.det_p = np.stack([_lagrange(np.arange(4.0) + o - 1.0, um) for o in (0, -1, 1)], 0)
    lv.det_off = (1, 0, 2)
    # moments: texel-cell rows k, theta factor (k, c0, a); phi factor (j mod m, c1, b)
    xg, wg = _GL[8]
    Theta = np.zeros((H + 1, 2, 4))
    for k in range(H + 1):
        t0, t1 = mp.tc_th0[k], mp.tc_th1[k]
        th = t0 + (t1 - t0) * xg
        x = (th - mp.tc_thv[k]) / h
        Pk = lv.P_of_k[k]
        ell = _lagrange(lv.E[Pk + 1:Pk + 5], th)                          # (8, 4)
        ww = (t1 - t0) * wg * np.sin(th)
        Theta[k, 0] = ((1.0 - x) * ww) @ ell
        Theta[k, 1] = (x * ww) @ ell
    Phi = np.zeros((m, 2, 4))
    for jm in range(m):
        y = xg
        ell = _lagrange(m * (np.arange(4.0) - 1.0), jm + y)               # (8, 4)
        Phi[jm, 0] = ((1.0 - y) * wg * hp) @ ell
        Phi[jm, 1] = (y * wg * hp) @ ell
    Phi_j = Phi[np.arange(W) % m]                                         # (W, 2, 4)
    lv.w_tc = np.einsum("kjxyc,kxa,jyb->kjabc", mp.Lc, Theta, Phi_j, optimize=True)
    wc = np.add.reduceat(lv.w_tc, lv.kstart, axis=0)
    lv.w_cell = np.add.reduceat(wc, np.arange(0, W, m), axis=1)           # (Hk+1, Wk, 4, 4, C)
    # geometry of cells
    lv.area = (np.cos(lv.th0) - np.cos(lv.th1)) * (m * hp)
    lv.centre = _sph(thm[:, None], (lv.ph0 + 0.5 * m * hp)[None, :])     # (Hk+1, Wk, 3)
    corners = [_sph(lv.th0, -0.5 * m * hp), _sph(lv.th0, 0.5 * m * hp),
               _sph(lv.th1, -0.5 * m * hp), _sph(lv.th1, 0.5 * m * hp)]
    cc = _sph(thm, 0.0)
    lv.rad = np.max([np.arccos(np.clip((c * cc).sum(-1), -1, 1)) for c in corners], 0)
    # largest |L| over each cell (texel rows kstart-1..kend-1 clamped, cols mQ..mQ+m)
    absE = np.abs(mp.Ehwc)
    rmax = np.stack([absE[max(lv.kstart[p] - 1, 0):min(lv.kend[p], H)].max(0)
                     for p in range(Hk + 1)], 0)                          # (Hk+1, W, C)
    cm = np.stack([np.roll(rmax, -s, axis=1) for s in range(m + 1)], 0).max(0)
    lv.Lmax = cm[:, ::m]                                                  # (Hk+1, Wk, C)
    lv.sband = min(4.5 * m * max(h, hp), 0.45 * _PI)
    return lv


_MAP_CACHE: "OrderedDict[tuple, _Map]" = OrderedDict()


def _map_data(env, target_step: float = 0.1):
    env = np.ascontiguousarray(env, _F)
    key = (env.shape, hashlib.blake2b(env.tobytes(), digest_size=16).hexdigest(), target_step)
    if key in _MAP_CACHE:
        _MAP_CACHE.move_to_end(key)
        return _MAP_CACHE[key]
    C, H, W = env.shape
    if W % 2 or H < 4 or W < 8:
        raise ValueError("shade_exact needs H >= 4 and an even W >= 8")
    mp = _Map()
    mp.env, mp.C, mp.H, mp.W = env, C, H, W
    mp.h, mp.hp = _PI / H, _TWO_PI / W
    mp.Ehwc = np.moveaxis(env, 0, -1)
    k = np.arange(H + 1)
    mp.tc_th0 = np.r_[0.0, _PI * (np.arange(H) + 0.5) / H]
    mp.tc_th1 = np.r_[_PI * (np.arange(H) + 0.5) / H, _PI]
    mp.tc_thv = _PI * (k - 0.5) / H
    mp.tc_r0 = np.clip(k - 1, 0, H - 1)
    mp.tc_r1 = np.clip(k, 0, H - 1)
    jj = np.arange(W)
    E = mp.Ehwc
    mp.Lc = np.stack([np.stack([E[mp.tc_r0][:, jj], E[mp.tc_r0][:, (jj + 1) % W]], 2),
                      np.stack([E[mp.tc_r1][:, jj], E[mp.tc_r1][:, (jj + 1) % W]], 2)], 2)
    # strides: powers of two, step ~ target_step, W divisible by 2 m, >= 4 rows
    ms = [1]
    while True:
        m2 = ms[-1] * 2
        if m2 * max(mp.h, mp.hp) > target_step * 1.01 or W % (2 * m2) or H // m2 < 4:
            break
        ms.append(m2)
    mp.levels = [_build_level(mp, m) for m in reversed(ms)]
    for a, b in zip(mp.levels[:-1], mp.levels[1:]):
        a.child_r0 = b.P_of_k[a.kstart]
        a.child_r1 = b.P_of_k[a.kend - 1] + 1
        a.child_ratio = a.m // b.m
    _MAP_CACHE[key] = mp
    while len(_MAP_CACHE) > 6:
        _MAP_CACHE.popitem(last=False)
    return mp


def _frames(n):
    """Rows ``(t, b, n)`` of right-handed orthonormal frames, ``n (N, 3)`` -> ``(N, 3, 3)``."""
    helper = np.where((np.abs(n[:, 0]) < 0.9)[:, None], [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    t = np.cross(helper, n)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    b = np.cross(n, t)
    return np.stack([t, b, n], 1)


def _in_arc(x, lo, width):
    return np.mod(x - lo, _TWO_PI) <= width


def _ci_range(nrm, th0, th1, ph0, ph1):
    """Exact min / max of ``n·ω`` over the (θ, φ) rectangles (corners, edge extrema, ±n)."""
    nx, ny, nz = nrm[:, 0], nrm[:, 1], nrm[:, 2]
    rho = np.hypot(nx, ny)
    phn = np.arctan2(ny, nx)
    wph = ph1 - ph0
    vals = []
    for th in (th0, th1):
        st, ct = np.sin(th), np.cos(th)
        for ph in (ph0, ph1):
            vals.append(st * (nx * np.cos(ph) + ny * np.sin(ph)) + nz * ct)
    lo = np.minimum.reduce(vals)
    hi = np.maximum.reduce(vals)
    for th in (th0, th1):
        st, ct = np.sin(th), np.cos(th)
        hi = np.where(_in_arc(phn, ph0, wph), np.maximum(hi, st * rho + nz * ct), hi)
        lo = np.where(_in_arc(phn + _PI, ph0, wph), np.minimum(lo, -st * rho + nz * ct), lo)
    for ph in (ph0, ph1):
        a = nx * np.cos(ph) + ny * np.sin(ph)
        R = np.hypot(a, nz)
        ts = np.arctan2(a, nz)
        hi = np.where((ts >= th0) & (ts <= th1), np.maximum(hi, R), hi)
        tm = np.where(ts < 0, ts + _PI, ts - _PI)
        lo = np.where((tm >= th0) & (tm <= th1), np.minimum(lo, -R), lo)
    thn = np.arccos(np.clip(nz, -1, 1))
    hi = np.where((thn >= th0) & (thn <= th1) & _in_arc(phn, ph0, wph), 1.0, hi)
    lo = np.where((_PI - thn >= th0) & (_PI - thn <= th1) & _in_arc(phn + _PI, ph0, wph), -1.0, lo)
    return lo, hi


def _cut_nodes(nrm, th0, th1, ph0, ph1, qt, qp):
    """Gauss nodes over ``{n·ω > 0}`` ∩ (θ, φ) rectangles, the horizon cut exactly.

    Per rectangle the outer variable is the one along which the horizon runs (at the
    centre): θ outer with, for every θ node, the (at most two) φ-intervals where
    ``n·ω = A cos(φ − φn) + B > 0``; or φ outer with, for every φ node, the θ-interval where
    ``n·ω = R cos(θ − θ*) > 0``.  Returns ``theta, phi, w`` of shape ``(M, qt, 2, qp)``
    (weights include ``sin θ``; empty slots have zero weight)."""
    xt, wt = _GL[qt]
    xp, wp = _GL[qp]
    nx, ny, nz = nrm[:, 0:1], nrm[:, 1:2], nrm[:, 2:3]
    # --- theta outer
    dth = (th1 - th0)[:, None]
    th = th0[:, None] + dth * xt
    wth = dth * wt * np.sin(th)
    rho = np.hypot(nx, ny)
    phn = np.arctan2(ny, nx)
    A = np.sin(th) * rho
    B = nz * np.cos(th)
    p0 = np.broadcast_to(ph0[:, None], th.shape)
    p1 = np.broadcast_to(ph1[:, None], th.shape)
    mid = 0.5 * (p0 + p1)
    Dl = _arc(-B, A)
    small = Dl <= 0.5 * _PI
    c = phn + _TWO_PI * np.round((mid - phn) / _TWO_PI)
    cn = phn + _PI + _TWO_PI * np.round((mid - phn - _PI) / _TWO_PI)
    hw = _PI - Dl
    full = Dl >= _PI
    lo1 = np.where(small, np.maximum(p0, c - Dl), p0)
    hi1 = np.where(small, np.minimum(p1, c + Dl), np.where(full, p1, np.minimum(p1, cn - hw)))
    lo2 = np.where(small | full, p1, np.maximum(p0, cn + hw))
    l1 = np.clip(hi1 - lo1, 0.0, None)
    l2 = np.clip(p1 - lo2, 0.0, None)
    lo_ = np.stack([lo1, lo2], -1)[..., None]
    ln = np.stack([l1, l2], -1)[..., None]
    phi_a = lo_ + ln * xp
    w_a = wth[..., None, None] * ln * wp
    th_a = np.broadcast_to(th[..., None, None], phi_a.shape)
    # --- phi outer (qt nodes in phi, qp in theta)
    dph = (ph1 - ph0)[:, None]
    ph = ph0[:, None] + dph * xt
    a = nx * np.cos(ph) + ny * np.sin(ph)
    ts = np.arctan2(a, nz)
    tmid = 0.5 * (th0 + th1)[:, None]
    ts = ts + _TWO_PI * np.round((tmid - ts) / _TWO_PI)
    t_lo = np.maximum(th0[:, None], ts - 0.5 * _PI)
    t_ln = np.clip(np.minimum(th1[:, None], ts + 0.5 * _PI) - t_lo, 0.0, None)
    th_b = t_lo[..., None] + t_ln[..., None] * xp                           # (M, qt, qp)
    w_b = (dph * wt)[..., None] * t_ln[..., None] * wp * np.sin(th_b)
    phi_b = np.broadcast_to(ph[..., None], th_b.shape)
    # --- choose per rectangle: horizon direction at the centre
    tc = tmid[:, 0]
    pc = 0.5 * (ph0 + ph1)
    gt = np.cos(tc) * (nx[:, 0] * np.cos(pc) + ny[:, 0] * np.sin(pc)) - nz[:, 0] * np.sin(tc)
    gp = np.sin(tc) * (-nx[:, 0] * np.sin(pc) + ny[:, 0] * np.cos(pc))
    use_b = (np.abs(gt) * (th1 - th0) > np.abs(gp) * (ph1 - ph0))[:, None, None, None]
    zero = np.zeros_like(th_b)
    th_b2 = np.stack([th_b, zero], 2)
    phi_b2 = np.stack([phi_b, zero + ph0[:, None, None]], 2)
    w_b2 = np.stack([w_b, zero], 2)
    return (np.where(use_b, th_b2, th_a), np.where(use_b, phi_b2, phi_a),
            np.where(use_b, w_b2, w_a))


_ALB_CO = np.array([0.0, 1e-3, 3e-3, 1e-2, 3e-2, 0.1, 0.2, 0.35, 0.5, 0.7, 0.85, 1.0])
_ALB_CACHE = weakref.WeakKeyDictionary()     # brdf -> rough albedo table (for tolerances)


class _Shader:
    """One ``shade_exact`` call: map data, BRDF and per-batch pixel state (see the notes above
    :func:`_lagrange` for the method)."""

    F_LEVEL = 0.1      # share of rel_tol for the unrefined cells of each interpolation level
    F_DIRECT = 0.3     # share of rel_tol for the adaptive direct cubature
    E_CAL = 0.25       # shifted-stencil spread -> integrated error of the centred cubic
    QH, QL = 4, 3      # Gauss orders (result, estimate) of the direct cubature
    E_DIR = 1.0        # |Q_QH - Q_QL| -> error estimate of Q_QH
    H_GRADE = 1.0      # forced size / (lobe radius or distance) in the half-vector domain
    USE_HEAVY = True
    QX = 2             # Gauss order of the cut rule for ∫ L K̃ over crossing texel cells

    def __init__(self, mp, brdf, rel_tol, all_direct=False):
        self.mp, self.brdf, self.rel_tol = mp, brdf, float(rel_tol)
        self.all_direct = bool(all_direct)
        self.n_eval = 0
        wi = np.array([[0.0, 0.0, 1.0]])
        self.Cb = np.asarray(brdf(wi, wi), _F).reshape(1, -1).shape[1]
        self.Cout = max(self.Cb, mp.C)
        if self.Cb not in (1, self.Cout) or mp.C not in (1, self.Cout):
            raise ValueError(f"BRDF channels {self.Cb} do not broadcast with map channels {mp.C}")
        try:
            a = _ALB_CACHE[brdf]
        except (KeyError, TypeError):
            a = np.asarray(directional_albedo(brdf, _ALB_CO, rel_tol=1e-4), _F)
            a = a.reshape(_ALB_CO.size, -1)
            try:
                _ALB_CACHE[brdf] = a
            except TypeError:
                pass
        self.alb = a
        self.floor = 1e-13 * max(float(np.abs(mp.env).max()), 1e-300)
        self.rho0 = 1.5 * max(mp.h, mp.hp)

    # -- BRDF evaluation -----------------------------------------------------
    def K(self, b, dirs, chunk=1 << 17):
        """``K = f(ω_local, ωo_local) max(n·ω, 0)`` for pixels ``b (M,)`` at ``dirs (M, 3)``."""
        M = dirs.shape[0]
        out = np.zeros((M, self.Cb), _F)
        for s in range(0, M, chunk):
            bb, dd = b[s:s + chunk], dirs[s:s + chunk]
            wl = np.einsum("mij,mj->mi", self.R[bb], dd)
            ok = wl[:, 2] > 0
            if not ok.any():
                continue
            wl = wl[ok]
            f = np.asarray(self.brdf(wl, self.WO[bb[ok]]), _F).reshape(wl.shape[0], -1)
            self.n_eval += wl.shape[0]
            o = out[s:s + chunk]
            o[ok] = f * wl[:, 2:3]
        return out

    def Kstar(self, lv, b, dirs, ci=None):
        """``K`` above the horizon, its C² reflection within ``lv.sband`` below, else 0."""
        n = self.N[b]
        if ci is None:
            ci = (dirs * n).sum(-1)
        out = np.zeros((dirs.shape[0], self.Cb), _F)
        up = ci > 0
        if up.any():
            out[up] = self.K(b[up], dirs[up])
        band = (~up) & (-ci < math.sin(lv.sband))
        if band.any():
            d, nn, c = dirs[band], n[band], ci[band]
            s = np.arcsin(np.clip(-c, 0.0, 1.0))
            u = d - c[:, None] * nn
            u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-300)
            acc = 0.0
            for a, bj in zip(_EXT_A, _EXT_B):
                img = np.cos(bj * s)[:, None] * u + np.sin(bj * s)[:, None] * nn
                acc = acc + a * self.K(b[band], img)
            out[band] = acc
        return out

    def ensure(self, li, b, flat):
        """Evaluate ``K*`` of (sparse) level ``li`` at the nodes ``(b, flat)`` not yet known."""
        lv, Kst, done = self.mp.levels[li], self.Kst[li], self.Kdone[li]
        need = np.zeros(done.shape, bool)
        need[np.asarray(b).reshape(-1), np.asarray(flat).reshape(-1)] = True
        need &= ~done
        bb, ff = np.nonzero(need)
        if bb.size:
            Kst[bb, ff] = self.Kstar(lv, bb, lv.node_dir[ff])
            done[bb, ff] = True

    def classify(self, b, lv, P, Q):
        """``above``, ``below`` (the rest crosses the horizon) for level cells ``(P, Q)``."""
        ci = (lv.centre[P, Q] * self.N[b]).sum(-1)
        sr = np.sin(lv.rad[P]) + 1e-12
        above, below = ci > sr, ci < -sr
        amb = ~(above | below)
        if amb.any():
            Pa, Qa = P[amb], Q[amb]
            ph0 = lv.ph0[Qa]
            lo, hi = _ci_range(self.N[b[amb]], lv.th0[Pa], lv.th1[Pa], ph0, ph0 + lv.m * self.mp.hp)
            above[amb] = lo > 0
            below[amb] = hi <= 0
        return above, below

    # -- per-batch driver ----------------------------------------------------
    def run(self, N, V, Lo_est=None):
        mp = self.mp
        B = N.shape[0]
        self.N = N
        self.R = _frames(N)
        self.WO = np.einsum("bij,bj->bi", self.R, V)
        co = self.WO[:, 2]
        r = 2.0 * co[:, None] * N - V
        self.rvec = r / np.linalg.norm(r, axis=1, keepdims=True)
        self.Kst = [None] + [np.zeros((B, lv.Hk * lv.Wk, self.Cb)) for lv in mp.levels[1:]]
        self.Kdone = [None] + [np.zeros((B, lv.Hk * lv.Wk), bool) for lv in mp.levels[1:]]
        self.rmin = self.probe()
        self.sig_h = self.probe_h()
        self.Lo = np.zeros((B, self.Cout), _F)
        top = self.top()
        if Lo_est is None:
            Lo_est = self.estimate(top)
        self.scale = np.maximum(np.abs(Lo_est), self.floor)
        if self.USE_HEAVY:
            self.heavy()
        else:
            self.hv = dict(b=np.zeros(0, np.int64))
        b_idx, c_idx = self.decide(0, top)
        for li in range(1, len(mp.levels)):
            if b_idx.size == 0:
                break
            b_idx, c_idx = self.children(li - 1, b_idx, c_idx)
            b_idx, c_idx = self.decide(li, self.cells(li, b_idx, c_idx))
        if b_idx.size:
            self.direct(b_idx, c_idx)
        return self.Lo, Lo_est

    def probe(self):
        """Per pixel: the smallest radius around the mirror direction at which the BRDF
        (``f``, zero below the horizon) has changed by half its value there (4 directions,
        radii 1e-6 .. 1 rad)."""
        B = self.N.shape[0]
        rl = np.einsum("bij,bj->bi", self.R, self.rvec)
        ea = np.array([0.0, 0.0, 1.0]) - rl[:, 2:3] * rl
        nea = np.linalg.norm(ea, axis=1, keepdims=True)
        ea = np.where(nea > 1e-9, ea / np.maximum(nea, 1e-300), [[1.0, 0.0, 0.0]])
        eb = np.cross(rl, ea)
        psi = 1e-6 * 2.0 ** (np.arange(41) / 2.0)
        parts = [rl[:, None, :]]
        for e in (ea, -ea, eb, -eb):
            parts.append(np.cos(psi)[None, :, None] * rl[:, None, :]
                         + np.sin(psi)[None, :, None] * e[:, None, :])
        wl = np.concatenate(parts, 1)
        nd = wl.shape[1]
        f = np.asarray(self.brdf(wl.reshape(-1, 3), np.repeat(self.WO, nd, axis=0)), _F)
        self.n_eval += B * nd
        Kv = f.reshape(B, nd, -1).max(-1) * (wl[..., 2] > 0)
        K0 = Kv[:, :1]
        Kd = Kv[:, 1:].reshape(B, 4, psi.size)
        bad = np.abs(Kd - K0[:, :, None]) > 0.5 * K0[:, :, None]
        first = np.where(bad.any(-1), psi[np.argmax(bad, -1)], np.inf).min(1)
        return np.where(K0[:, 0] > 0, first, np.inf)

    def _reflect_half(self, hl):
        """Every pixel's view reflected about the half vectors ``hl (nh, 3)`` (local
        frame): ``wo``, ``wi = 2 (wo·h) h − wo`` ``(B·nh, 3)``, ``wo·h`` ``(B·nh,)`` and
        where both lie above the horizon with ``wo·h > 0``."""
        nh = hl.shape[0]
        wo = np.repeat(self.WO, nh, axis=0)
        h = np.tile(hl, (self.N.shape[0], 1))
        oh = (h * wo).sum(1)
        wi = 2.0 * oh[:, None] * h - wo
        return wo, wi, oh, (oh > 0) & (wi[:, 2] > 0)

    def probe_h(self, n_az=8):
        """Per pixel: the lobe radius in the half-vector domain - the largest, over ``n_az``
        azimuths, of the angle from the normal at which ``f(ωi(h))`` (zero below the horizon)
        has changed by half its value at ``h = n`` (``ωi`` = mirror direction)."""
        B = self.N.shape[0]
        beta = 1e-5 * 2.0 ** (np.arange(45) / 2.0)
        beta = beta[beta < 0.5 * _PI]
        gam = _TWO_PI * np.arange(n_az) / n_az
        sb = np.sin(beta)
        hl = np.concatenate([[[0.0, 0.0, 1.0]], np.stack(np.broadcast_arrays(
            np.cos(gam)[:, None] * sb, np.sin(gam)[:, None] * sb,
            np.cos(beta)[None, :]), -1).reshape(-1, 3)])
        nh = hl.shape[0]
        wo, wi, _, ok = self._reflect_half(hl)
        Kv = np.zeros(B * nh)
        if ok.any():
            f = np.asarray(self.brdf(wi[ok], wo[ok]), _F).reshape(int(ok.sum()), -1).max(1)
            Kv[ok] = f
            self.n_eval += int(ok.sum())
        Kv = Kv.reshape(B, nh)
        K0 = Kv[:, :1]
        Kd = Kv[:, 1:].reshape(B, n_az, beta.size)
        bad = np.abs(Kd - K0[:, :, None]) > 0.5 * K0[:, :, None]
        first = np.where(bad.any(-1), beta[np.argmax(bad, -1)], 0.5 * _PI).max(1)
        # extent: beyond it f < 1e-4 f(h = n) along every azimuth
        big = Kd > 1e-4 * K0[:, :, None]
        last = np.where(big.any(-1), beta[beta.size - 1 - np.argmax(big[..., ::-1], -1)], 0.0)
        self.ext_h = np.where(K0[:, 0] > 0, np.minimum(last.max(1) * 2.0 ** 0.5, 0.5 * _PI), 0.0)
        return np.where(K0[:, 0] > 0, first, np.inf)

    def h_forced(self, b, cen, rad):
        """Cells / sub-rectangles (centre ``cen``, radius ``rad``) that are too large for a
        lobe that is sharp in the half-vector domain (``σ_h < 0.25``): within the lobe's
        extent ``e_h`` of the normal in ``h`` (and ``2 e_h`` of the mirror direction in
        ``ωi``) and larger than half of ``max(σ_h, its h-distance from the normal)`` there
        (graded toward the peak), the ``h``-size of a patch being ``rad / (2 ωo·h)``."""
        sig = self.sig_h[b]
        ext = self.ext_h[b]
        cand = sig < 0.25
        out = np.zeros(b.size, bool)
        if not cand.any():
            return out
        cr = (cen[cand] * self.rvec[b[cand]]).sum(1)
        cand[cand] = cr > np.cos(np.minimum(2.0 * ext[cand] + rad[cand], _PI))
        if not cand.any():
            return out
        b, cen, rad, sig, ext = b[cand], cen[cand], rad[cand], sig[cand], ext[cand]
        dw = np.arccos(np.clip((cen * self.rvec[b]).sum(1), -1.0, 1.0))
        cl = np.einsum("mij,mj->mi", self.R[b], cen)
        hv = cl + self.WO[b]
        hv /= np.maximum(np.linalg.norm(hv, axis=1, keepdims=True), 1e-300)
        oh = np.maximum((hv * self.WO[b]).sum(1), 1e-3)
        dh = np.arccos(np.clip(hv[:, 2], -1.0, 1.0))
        rad_h = rad / (2.0 * oh)
        near = np.maximum(dh - rad_h, 0.0)
        out[cand] = ((dw < 2.0 * ext + rad) & (dh < ext + rad_h)
                     & (rad_h > self.H_GRADE * np.maximum(sig, near)))
        return out

    def top(self):
        """Dense top level: ``K*`` at all nodes, every cell's ``∫ L K̃`` and error estimate."""
        lv = self.mp.levels[0]
        B, Hk, Wk, Cb = self.N.shape[0], lv.Hk, lv.Wk, self.Cb
        nd = lv.node_dir
        ci = self.N @ nd.T
        near_h = ci > -math.sin(lv.sband)
        bb, ff = np.nonzero(near_h)
        Kst = np.zeros((B, nd.shape[0], Cb), _F)
        Kst[bb, ff] = self.Kstar(lv, bb, nd[ff], ci[bb, ff])
        self.Kst[0] = Kst
        Kg = Kst.reshape(B, Hk, Wk, Cb)
        Kext = Kg[:, lv.ext_row]
        sh = lv.ext_shift
        Kext[:, sh] = np.roll(Kext[:, sh], Wk // 2, axis=2)
        # periodic padding in phi: column index q + 2 of Kp is q (q = -2 .. Wk + 2)
        Kp = np.concatenate([Kext[:, :, -2:], Kext, Kext[:, :, :3]], axis=2)   # (B, Hk+6, Wk+5, Cb)
        n1 = Hk + 1

        def sl(i, j):           # Kp rows P + i, cols Q - 2 + j, for all cells (P, Q)
            return Kp[:, i:i + n1, j:j + Wk]
        I = 0.0
        for a in range(4):
            for c in range(4):
                I = I + lv.w_cell[None, :, :, a, c, :] * sl(1 + a, 1 + c)
        # phi-interpolated rows for the three phi stencils, then theta variants
        Gp = []
        for v, off in ((0, 1), (1, 0), (2, 2)):
            g = 0.0
            for c in range(4):
                g = g + lv.det_p[v, c] * Kp[:, :, off + c:off + c + Wk]
            Gp.append(g)                                                       # (B, Hk+6, Wk, Cb)
        wt = lv.det_t                                                          # (Hk+1, 3, 4)

        def val(tv, g, off):
            out = 0.0
            for a in range(4):
                out = out + wt[:, tv, a][None, :, None, None] * g[:, off + a:off + a + n1]
            return out
        v00 = val(0, Gp[0], 1)
        d = np.abs(val(1, Gp[0], 0) - v00)
        d = np.maximum(d, np.abs(val(2, Gp[0], 2) - v00))
        d = np.maximum(d, np.abs(val(0, Gp[1], 1) - v00))
        d = np.maximum(d, np.abs(val(0, Gp[2], 1) - v00))
        e = (self.E_CAL * lv.area[None, :, None, None] * lv.Lmax[None]) * d
        nc = (Hk + 1) * Wk
        b = np.repeat(np.arange(B), nc)
        c = np.tile(np.arange(nc), B)
        P, Q = c // Wk, c % Wk
        above, below = self.classify(b, lv, P, Q)
        keep = ~below
        return dict(b=b[keep], c=c[keep], P=P[keep], Q=Q[keep], above=above[keep],
                    I=I.reshape(B * nc, -1)[keep], e=e.reshape(B * nc, -1)[keep], V=None)

    def cells(self, li, b, c):
        """Sparse level ``li``: classify, drop cells below the horizon, ``∫ L K̃`` and the
        error estimate of the rest."""
        lv = self.mp.levels[li]
        P, Q = c // lv.Wk, c % lv.Wk
        above, below = self.classify(b, lv, P, Q)
        keep = ~below
        b, c, P, Q, above = b[keep], c[keep], P[keep], Q[keep], above[keep]
        patch = lv.patch[P, Q]                                              # (M, 6, 6)
        self.ensure(li, np.repeat(b, 36), patch)
        Vp = self.Kst[li][b[:, None, None], patch]                          # (M, 6, 6, Cb)
        I = _contract(lv.w_cell[P, Q], Vp[:, 1:5, 1:5])
        G = [np.einsum("v,mevd->med", lv.det_p[v], Vp[:, :, o:o + 4]) for v, o in
             ((0, 1), (1, 0), (2, 2))]
        wt = lv.det_t[P]                                                    # (M, 3, 4)
        v00 = np.einsum("ma,mad->md", wt[:, 0], G[0][:, 1:5])
        d = np.abs(np.einsum("ma,mad->md", wt[:, 1], G[0][:, 0:4]) - v00)
        d = np.maximum(d, np.abs(np.einsum("ma,mad->md", wt[:, 2], G[0][:, 2:6]) - v00))
        d = np.maximum(d, np.abs(np.einsum("ma,mad->md", wt[:, 0], G[1][:, 1:5]) - v00))
        d = np.maximum(d, np.abs(np.einsum("ma,mad->md", wt[:, 0], G[2][:, 1:5]) - v00))
        e = (self.E_CAL * lv.area[P][:, None] * lv.Lmax[P, Q]) * d
        return dict(b=b, c=c, P=P, Q=Q, above=above, I=I, e=e, V=Vp[:, 1:5, 1:5])

    def heavy(self, n_ring=14, n_az=24):
        """Fine structure of ``K`` seen on a half-vector polar grid around the normal
        (``β = 1e-4 2^i``, ``n_az`` azimuths; microfacet / Blinn lobes are round there however
        thin they are in ``ωi``).  A sample marks structure of size ``ρ`` (half the
        ``ωi``-distance to a grid neighbour whose ``K`` differs by more than 30 %) when its
        cell carries more than 2 % of the direct error budget of ``∫ L K``.  Level cells and
        sub-rectangles containing such a sample larger than ``ρ`` are refined
        (:meth:`heavy_cells`, :meth:`forced`)."""
        B = self.N.shape[0]
        beta = 1e-4 * 2.0 ** np.arange(n_ring)
        beta = beta[beta < 0.5 * _PI]
        nb = beta.size
        gam = _TWO_PI * (np.arange(n_az) + 0.5) / n_az
        sb = np.sin(beta)
        hl = np.stack(np.broadcast_arrays(sb[:, None] * np.cos(gam), sb[:, None] * np.sin(gam),
                                          np.cos(beta)[:, None]), -1).reshape(-1, 3)
        nh = hl.shape[0]
        wo, wi, oh, ok = self._reflect_half(hl)
        f = np.zeros((B * nh, self.Cb))
        if ok.any():
            f[ok] = np.asarray(self.brdf(wi[ok], wo[ok]), _F).reshape(-1, self.Cb)
            self.n_eval += int(ok.sum())
        Kh = f.max(1) * np.clip(wi[:, 2], 0, None)
        dbeta = np.tile(np.repeat(beta * (2.0 ** 0.5 - 2.0 ** -0.5), n_az), B)
        sdg = np.tile(np.repeat(sb * (_TWO_PI / n_az), n_az), B)
        area = 4.0 * np.clip(oh, 0, None) * sdg * dbeta
        bb = np.repeat(np.arange(B), nh)
        wd = np.einsum("mji,mj->mi", self.R[bb], wi)          # local -> world (R orthogonal)
        Lw = latlong_lookup(self.mp.env, wd)
        mass = (Kh * area)[:, None] * np.abs(Lw)
        heavy = ok & ((mass / self.scale[bb]).max(1) > 0.02 * self.F_DIRECT * self.rel_tol)
        Kg = Kh.reshape(B, nb, n_az)
        wg = wi.reshape(B, nb, n_az, 3)
        rho = np.full((B, nb, n_az), np.inf)
        for ax, sft in ((1, 1), (1, -1), (2, 1), (2, -1)):
            Kn = np.roll(Kg, sft, axis=ax)
            wn = np.roll(wg, sft, axis=ax)
            dist = np.arccos(np.clip((wg * wn).sum(-1), -1.0, 1.0))
            sig = np.abs(Kg - Kn) > 0.3 * np.maximum(Kg, Kn)
            if ax == 1:                                        # no wrap-around in beta
                edge = np.zeros(nb, bool)
                edge[0 if sft == 1 else -1] = True
                sig &= ~edge[None, :, None]
            rho = np.where(sig, np.minimum(rho, 0.5 * dist), rho)
        rho = rho.reshape(-1)
        heavy &= np.isfinite(rho)
        d = wd[heavy]
        th = np.arctan2(np.hypot(d[:, 0], d[:, 1]), d[:, 2])
        ph = np.mod(np.arctan2(d[:, 1], d[:, 0]), _TWO_PI)
        H, W = self.mp.H, self.mp.W
        k = np.clip(np.floor(th * H / _PI + 0.5).astype(np.int64), 0, H)
        j = np.mod(np.floor(ph * W / _TWO_PI - 0.5).astype(np.int64), W)
        ph = np.where(ph < _TWO_PI * (j + 0.5) / W, ph + _TWO_PI, ph)
        self.hv = dict(b=bb[heavy], rho=rho[heavy], th=th, ph=ph, k=k, j=j)

    def heavy_cells(self, li, b, P, Q):
        """Cells of level ``li`` containing a heavy sample smaller than the cell."""
        hv, lv = self.hv, self.mp.levels[li]
        if hv["b"].size == 0:
            return np.zeros(b.size, bool)
        Ps = lv.P_of_k[hv["k"]]
        Qs = hv["j"] // lv.m
        small = hv["rho"] < lv.rad[Ps]
        nc = (lv.Hk + 1) * lv.Wk
        keys = np.unique(hv["b"][small] * nc + Ps[small] * lv.Wk + Qs[small])
        return np.isin(b * nc + P * lv.Wk + Q, keys)

    def stencil(self, li, b, P, Q):
        lv = self.mp.levels[li]
        return self.Kst[li][b[:, None, None], lv.patch[P, Q][:, 1:5, 1:5]]

    def estimate(self, st):
        """Rough ``Lo`` for the tolerances: the larger of the top level's ``∫ L K̃`` over cells
        above the horizon and ``L(r)`` times the directional albedo."""
        B = self.N.shape[0]
        est = np.zeros((B, self.Cout))
        a = st["above"]
        np.add.at(est, st["b"][a], np.clip(st["I"][a], 0.0, None))
        co = np.clip(self.WO[:, 2], 0.0, 1.0)
        alb = np.stack([np.interp(co, _ALB_CO, self.alb[:, k]) for k in range(self.Cb)], 1)
        Lr = latlong_lookup(self.mp.env, self.rvec)
        return np.maximum(est, np.abs(Lr * alb))

    def decide(self, li, st):
        """Add the accepted cells' integrals; return the cells to refine."""
        lv = self.mp.levels[li]
        b, P, Q = st["b"], st["P"], st["Q"]
        if b.size == 0:
            return b, st["c"]
        flag = _budget_flags(b, (st["e"] / self.scale[b]).max(1), self.F_LEVEL * self.rel_tol)
        near = ((lv.centre[P, Q] * self.rvec[b]).sum(1)
                > np.cos(np.minimum(self.rho0 + lv.rad[P], _PI)))
        flag |= near | self.all_direct | self.heavy_cells(li, b, P, Q)
        flag |= self.h_forced(b, lv.centre[P, Q], lv.rad[P])
        acc = ~flag & st["above"]
        np.add.at(self.Lo, b[acc], st["I"][acc])
        cr = ~flag & ~st["above"]
        if cr.any():
            V = st["V"][cr] if st["V"] is not None else self.stencil(li, b[cr], P[cr], Q[cr])
            self.crossing(li, b[cr], P[cr], Q[cr], V)
        return b[flag], st["c"][flag]

    def crossing(self, li, b, P, Q, V):
        """``∫_{cell ∩ above} L K̃`` of level cells crossing the horizon, texel cell by texel
        cell (moments for texel cells above, the exact cut rule for the crossing ones)."""
        mp, lv, tl = self.mp, self.mp.levels[li], self.mp.levels[-1]
        m = lv.m
        kk = lv.kstart[P][:, None] + np.arange(m)[None, :]
        okk = kk < lv.kend[P][:, None]
        jj = m * Q[:, None] + np.arange(m)[None, :]
        ii = np.broadcast_to(np.arange(b.size)[:, None, None], (b.size, m, m))
        sel = np.broadcast_to(okk[:, :, None], ii.shape)
        ii = ii[sel]
        tk = np.broadcast_to(kk[:, :, None], sel.shape)[sel]
        tj = np.broadcast_to(jj[:, None, :], sel.shape)[sel]
        tb = b[ii]
        up, down = self.classify(tb, tl, tk, tj)
        if up.any():
            np.add.at(self.Lo, tb[up], _contract(lv.w_tc[tk[up], tj[up]], V[ii[up]]))
        cr = ~(up | down)
        if not cr.any():
            return
        ii, tk, tj, tb = ii[cr], tk[cr], tj[cr], tb[cr]
        ph0 = _TWO_PI * (tj + 0.5) / mp.W
        q = self.QX
        th, ph, w = _cut_nodes(self.N[tb], mp.tc_th0[tk], mp.tc_th1[tk], ph0, ph0 + mp.hp, q, q)
        n = tk.size
        th, ph, w = th.reshape(n, -1), ph.reshape(n, -1), w.reshape(n, -1)
        pos = w > 0
        cell = np.nonzero(pos)[0]
        th, ph, w = th[pos], ph[pos], w[pos]
        ii, tk, tj, tb, ph0 = ii[cell], tk[cell], tj[cell], tb[cell], ph0[cell]
        Pc = P[ii]
        lt = _lagrange(lv.E[Pc[:, None] + np.arange(1, 5)], th)                     # (nodes, 4)
        lp = _lagrange_uniform(((tj - m * Q[ii]) + (ph - ph0) / mp.hp) / m)        # (nodes, 4)
        Vn = V[ii]                                                                  # (nodes,4,4,Cb)
        Kt = np.einsum("na,nad->nd", lt, np.einsum("nb,nabd->nad", lp, Vn))
        L = self.bilinear(tk, tj, th, ph)
        val = L * Kt * w[:, None]
        for cc in range(self.Cout):
            self.Lo[:, cc] += np.bincount(tb, weights=val[:, cc], minlength=self.Lo.shape[0])

    def bilinear(self, k, j, th, ph):
        """``L`` at nodes ``th, ph (M, ...)`` of texel cells ``(k, j)`` -> ``(M, ..., C)``."""
        mp = self.mp
        ex = (slice(None),) + (None,) * (th.ndim - 1)
        x = ((th - mp.tc_thv[k][ex]) / mp.h)[..., None]
        y = ((ph - (_TWO_PI * (j + 0.5) / mp.W)[ex]) / mp.hp)[..., None]
        Lc = mp.Lc[k, j]                                                     # (M, 2, 2, C)
        ec = ex + (slice(None),)
        return ((1 - x) * ((1 - y) * Lc[:, 0, 0][ec] + y * Lc[:, 0, 1][ec])
                + x * ((1 - y) * Lc[:, 1, 0][ec] + y * Lc[:, 1, 1][ec]))

    def children(self, li, b, c):
        lv = self.mp.levels[li]
        nxt = self.mp.levels[li + 1]
        P, Q = c // lv.Wk, c % lv.Wk
        r0, r1 = lv.child_r0[P], lv.child_r1[P]
        nr = int((r1 - r0).max())
        ratio = lv.child_ratio
        rr = r0[:, None] + np.arange(nr)[None, :]
        ok = rr < r1[:, None]
        qq = ratio * Q[:, None] + np.arange(ratio)[None, :]
        sel = np.broadcast_to(ok[:, :, None], (b.size, nr, ratio))
        cb = np.broadcast_to(b[:, None, None], sel.shape)[sel]
        cr = np.broadcast_to(rr[:, :, None], sel.shape)[sel]
        cq = np.broadcast_to(qq[:, None, :], sel.shape)[sel]
        return cb, cr * nxt.Wk + cq

    # -- adaptive direct cubature on texel cells -----------------------------
    def direct(self, b, c, max_depth=40, max_iter=60):
        """Adaptive cubature of ``∫ L K`` over texel cells ``c`` (flat ``k W + j``) of pixels
        ``b``: Gauss ``QH²`` (result) vs ``QL²`` (estimate) on sub-rectangles, horizon cut
        exactly.  All leaves stay in a pool; while a pixel's summed estimate exceeds
        ``F_DIRECT rel_tol`` (relative to its ``Lo`` estimate) its leaves with an
        above-average estimate are split; leaves near the mirror direction are split
        regardless until they are smaller than the probed lobe scale."""
        mp = self.mp
        W = mp.W
        k, j = c // W, c % W
        th0, th1 = mp.tc_th0[k], mp.tc_th1[k]
        ph0 = _TWO_PI * (j + 0.5) / W
        ph1 = ph0 + mp.hp
        B = self.N.shape[0]
        tol = self.F_DIRECT * self.rel_tol
        items = dict(b=b, k=k, j=j, th0=th0, th1=th1, ph0=ph0, ph1=ph1,
                     depth=np.zeros(b.size, np.int64))
        pool = None
        new = items
        for _ in range(max_iter):
            qh, ql = self.rules(new, (self.QH, self.QL))
            new["qh"] = qh
            new["e"] = self.E_DIR * (np.abs(qh - ql) / self.scale[new["b"]]).max(1)
            new["forced"] = self.forced(new)
            pool = new if pool is None else {key: np.concatenate([pool[key], new[key]])
                                             for key in pool}
            bb = pool["b"]
            tot = np.bincount(bb, weights=pool["e"], minlength=B)
            cnt = np.bincount(bb, minlength=B)
            open_ = tot > tol
            split = (open_[bb] & (pool["e"] > tot[bb] / np.maximum(cnt[bb], 1))) | pool["forced"]
            split &= pool["depth"] < max_depth
            if not split.any():
                break
            sp = {key: v[split] for key, v in pool.items()}
            pool = {key: v[~split] for key, v in pool.items()}
            tm, pm = 0.5 * (sp["th0"] + sp["th1"]), 0.5 * (sp["ph0"] + sp["ph1"])
            new = {key: np.tile(sp[key], 4) for key in ("b", "k", "j")}
            new["depth"] = np.tile(sp["depth"] + 1, 4)
            new["th0"] = np.concatenate([sp["th0"], tm, sp["th0"], tm])
            new["th1"] = np.concatenate([tm, sp["th1"], tm, sp["th1"]])
            new["ph0"] = np.concatenate([sp["ph0"], sp["ph0"], pm, pm])
            new["ph1"] = np.concatenate([pm, pm, sp["ph1"], sp["ph1"]])
        np.add.at(self.Lo, pool["b"], pool["qh"])

    def forced(self, it):
        """Sub-rectangles to split whatever their estimate: near the mirror direction and
        larger than the probed lobe scale."""
        th0, th1, ph0, ph1, b = it["th0"], it["th1"], it["ph0"], it["ph1"], it["b"]
        rad = 0.5 * np.hypot(th1 - th0, (ph1 - ph0) * np.maximum(np.sin(th0), np.sin(th1)))
        cen = _sph(0.5 * (th0 + th1), 0.5 * (ph0 + ph1))
        dist = np.arccos(np.clip((cen * self.rvec[b]).sum(1), -1.0, 1.0))
        out = (rad > self.rmin[b]) & (dist < 1.5 * rad)
        out |= self.h_forced(b, cen, rad)
        return out

    def rules(self, it, qs):
        """Gauss rules of the orders ``qs`` for ``∫ L K`` over sub-rectangles (horizon cut
        exactly where it crosses them) -> list of ``(M, Cout)``."""
        b, k, j, th0, th1, ph0, ph1 = (it[key] for key in
                                       ("b", "k", "j", "th0", "th1", "ph0", "ph1"))
        M = b.size
        rad = 0.5 * np.hypot(th1 - th0, (ph1 - ph0) * np.maximum(np.sin(th0), np.sin(th1)))
        cen = _sph(0.5 * (th0 + th1), 0.5 * (ph0 + ph1))
        above = (cen * self.N[b]).sum(1) > np.sin(np.minimum(rad, 0.5 * _PI)) + 1e-12
        ia, ic = np.nonzero(above)[0], np.nonzero(~above)[0]
        T, P_, Wt, I_, R_ = [], [], [], [], []
        for r, q in enumerate(qs):
            x, wq = _GL[q]
            if ia.size:
                dt = (th1 - th0)[ia][:, None]
                dp = (ph1 - ph0)[ia][:, None]
                tt = th0[ia][:, None] + dt * x                               # (Ma, q)
                pp = ph0[ia][:, None] + dp * x
                w = (dt * wq * np.sin(tt))[:, :, None] * (dp * wq)[:, None, :]
                T.append(np.broadcast_to(tt[:, :, None], w.shape).reshape(-1))
                P_.append(np.broadcast_to(pp[:, None, :], w.shape).reshape(-1))
                Wt.append(w.reshape(-1))
                I_.append(np.repeat(ia, q * q))
                R_.append(np.full(ia.size * q * q, r))
            if ic.size:
                tt, pp, w = _cut_nodes(self.N[b[ic]], th0[ic], th1[ic], ph0[ic], ph1[ic], q, q)
                w = w.reshape(ic.size, -1)
                pos = w > 0
                T.append(tt.reshape(ic.size, -1)[pos])
                P_.append(pp.reshape(ic.size, -1)[pos])
                Wt.append(w[pos])
                I_.append(np.broadcast_to(ic[:, None], pos.shape)[pos])
                R_.append(np.full(int(pos.sum()), r))
        out = [np.zeros((M, self.Cout)) for _ in qs]
        if not T:
            return out
        tt, pp, ww = np.concatenate(T), np.concatenate(P_), np.concatenate(Wt)
        itm, rr = np.concatenate(I_), np.concatenate(R_)
        Kv = self.K(b[itm], _sph(tt, pp))
        L = self.bilinear(k[itm], j[itm], tt, pp)
        val = L * Kv * ww[:, None]
        key = rr * M + itm
        for cc in range(self.Cout):
            acc = np.bincount(key, weights=val[:, cc], minlength=len(qs) * M)
            for r in range(len(qs)):
                out[r][:, cc] = acc[r * M:(r + 1) * M]
        return out


def _budget_flags(b, e, budget):
    """Flag, per pixel ``b``, the cells with the largest estimates ``e`` so that the sum of
    the estimates left unflagged is at most ``budget``."""
    order = np.lexsort((e, b))                       # by pixel, then ascending e
    bs, es = b[order], e[order]
    cs = np.cumsum(es)
    start = np.r_[0, np.flatnonzero(np.diff(bs)) + 1]
    base = np.repeat(cs[start] - es[start], np.diff(np.r_[start, bs.size]))
    flag = np.empty(b.size, bool)
    flag[order] = (cs - base) > budget
    return flag


def _contract(w, V):
    """``Σ_ab w[m, a, b, c] V[m, a, b, d]`` with map (c) and BRDF (d) channels broadcast."""
    if w.shape[-1] == V.shape[-1]:
        return np.einsum("mabc,mabc->mc", w, V)
    return np.einsum("mabc,mabd->mcd", w, V).reshape(w.shape[0], -1)


def shade_exact(env, normals, views, brdf, rel_tol=1e-3, batch: int = 16,
                _all_direct: bool = False, _stats: dict | None = None) -> np.ndarray:
    """Outgoing radiance ``Lo = ∫_{S²} L(ωi) f(ωi, ωo) max(n·ωi, 0) dωi`` -> ``(N, C)``.

    ``env (C, H, W)`` lat-long map (``L`` is its bilinear interpolant, see the module doc;
    ``W`` even, ``H >= 4``); ``normals``, ``views (N, 3)`` (normalised here; ``view`` points
    from the surface toward the eye); ``brdf(wi (M, 3), wo (M, 3)) -> (M,)`` or ``(M, C)``
    evaluated in a local frame with ``z = n`` (isotropic BRDFs: the tangent is arbitrary),
    e.g. :func:`sh_numpy.lambert`, ``phong``, ``blinn_phong``, ``ggx``.  The result has
    ``max(C_map, C_brdf)`` channels.

    ``rel_tol`` is the target relative accuracy per pixel and channel; the quadrature is
    refined where its error estimates exceed shares of it.  Measured at the default 1e-3
    (64 × 128 and 128 × 256 maps with a 10³× sun, GGX roughness 0.05 - 1, Phong /
    Blinn-Phong up to 2000, Lambert, ``n·v`` from 1 down to 0.01, mirror directions at the
    poles): relative errors <= 5.5e-4 (typically 1e-6 - 1e-4; the worst are sharp GGX at
    grazing views) against ``rel_tol=2e-5`` with ``_all_direct=True``, against an
    independent local-frame integration of a map with a closed-form interpolant, and
    against ``directional_albedo`` for constant maps.  Method: notes above :func:`_lagrange`.

    Cost (2-core machine, the 489 pixels of ``sphere_scene_headon(25)``, either map size):
    about 2.5 - 3.5 s per call for Lambert / GGX 1, 4 - 7.5 s for GGX 0.05 - 0.3 and Phong /
    Blinn-Phong 100 - 2000 (4k - 11k BRDF evaluations per pixel); linear in the number of
    pixels, grazing pixels cost the most.  The map's moments are cached (6 maps) and so is a
    rough albedo table per BRDF callable (weakly): reuse BRDF objects across maps.

    ``_all_direct=True`` integrates every texel cell by the adaptive direct cubature (slow:
    an independent check of the interpolation path); ``_stats`` (a dict) receives
    ``n_eval``, the number of BRDF evaluations.
    """
    mp = _map_data(env)
    n = _unit(normals).reshape(-1, 3)
    v = _unit(views).reshape(-1, 3)
    sh = _Shader(mp, brdf, rel_tol, all_direct=_all_direct)
    out = np.empty((n.shape[0], sh.Cout), _F)
    for s in range(0, n.shape[0], batch):
        N, V = n[s:s + batch], v[s:s + batch]
        Lo, est = sh.run(N, V)
        for _ in range(2):
            bad = (np.abs(Lo) * 3.0 < np.abs(est) - sh.floor).any(1)
            if not bad.any():
                break
            est2 = np.maximum(np.abs(Lo[bad]), sh.floor)
            Lo2, _e = sh.run(N[bad], V[bad], Lo_est=est2)
            Lo = Lo.copy()
            Lo[bad] = Lo2
            est = est.copy()
            est[bad] = est2
        out[s:s + batch] = Lo
    if _stats is not None:
        _stats["n_eval"] = sh.n_eval
    return out
