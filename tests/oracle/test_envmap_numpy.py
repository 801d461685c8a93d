"""Self-checks of :mod:`tests.oracle.envmap_numpy` (closed forms, identities, independent
quadratures and Monte Carlo with fixed seeds).  Procedural maps only; fast (< 20 s)."""

import math

import numpy as np
import pytest

from . import envmap_numpy as em
from . import sh_numpy as o

SUN = np.array([0.6, 0.3, 0.74]) / np.linalg.norm([0.6, 0.3, 0.74])


def _sky_sun(H, W, ratio=1e3, radius=2.5):
    """Smooth sky plus a "sun" ``ratio`` × brighter, ``radius`` texels wide (3 channels)."""
    d = o.latlong_directions(H, W)
    sky = (0.5 + 0.5 * d[..., 2:3] * np.array([0.3, 0.5, 1.0])
           + 0.2 * np.array([1.0, 0.6, 0.3]) * np.clip(d[..., 0:1], 0, None))
    ang = np.arccos(np.clip(d @ SUN, -1, 1))
    sun = ratio * np.sqrt(np.clip(1 - ang / (radius * math.pi / H), 0, None))[..., None]
    return np.moveaxis(sky + sun * np.array([1.0, 0.9, 0.8]), -1, 0)


def _tri_map(H, W):
    """A map whose bilinear interpolant is known in closed form away from the polar caps:
    ``L(θ, φ) = (a + b θ)(0.3 + tri(φ))`` with ``tri`` piecewise linear, kinks at the centres
    of columns 0 and W/2 (2 channels).  Returns ``env, L``."""
    p0, p1 = 2 * math.pi * 0.5 / W, 2 * math.pi * (W // 2 + 0.5) / W

    def tri(p):
        p = np.mod(p - p0, 2 * math.pi)
        return np.where(p <= p1 - p0, p / (p1 - p0), (2 * math.pi - p) / (2 * math.pi - p1 + p0))

    def L(theta, phi):
        a = np.stack([1.0 + 0.8 * theta, 2.0 - 0.5 * theta], -1)
        return a * (0.3 + tri(phi))[..., None]
    th = math.pi * (np.arange(H) + 0.5) / H
    ph = 2 * math.pi * (np.arange(W) + 0.5) / W
    return np.moveaxis(L(th[:, None], ph[None, :]), -1, 0), L


def _views(n, cos_o, rng):
    """A view at ``cos_o`` to the unit normal ``n`` in a random azimuth."""
    t = np.cross(n, rng.normal(size=3))
    t /= np.linalg.norm(t)
    return cos_o * n + math.sqrt(1 - cos_o ** 2) * t


def _toward(r, cos_o, rng):
    """Normal and view at ``cos_o`` whose mirror direction is ``r``."""
    t = np.cross(r, rng.normal(size=3))
    t /= np.linalg.norm(t)
    th = math.acos(cos_o)
    n = math.cos(th) * r + math.sin(th) * t
    return n, 2 * (n @ r) * n - r


# ----------------------------------------------------------------------------
# lookup and scene
# ----------------------------------------------------------------------------

def test_lookup_reproduces_texel_centres():
    rng = np.random.default_rng(0)
    env = rng.random((3, 8, 16))
    d = o.latlong_directions(8, 16).reshape(-1, 3)
    got = em.latlong_lookup(env, d)
    np.testing.assert_allclose(got, env.reshape(3, -1).T, rtol=0, atol=1e-14)


def test_lookup_bilinear_periodic_and_clamped():
    rng = np.random.default_rng(1)
    H, W = 6, 12
    env = rng.random((2, H, W))
    th = lambda i: math.pi * (i + 0.5) / H          # noqa: E731
    ph = lambda j: 2 * math.pi * (j + 0.5) / W      # noqa: E731
    d = o._sph_to_dir(np.array([0.5 * (th(2) + th(3)), th(4), th(1)]),
                      np.array([ph(5), 0.5 * (ph(7) + ph(8)), 0.0]))
    got = em.latlong_lookup(env, d)
    np.testing.assert_allclose(got[0], 0.5 * (env[:, 2, 5] + env[:, 3, 5]), atol=1e-14)
    np.testing.assert_allclose(got[1], 0.5 * (env[:, 4, 7] + env[:, 4, 8]), atol=1e-14)
    # phi = 0 lies half way between column W-1 and column 0 (periodic)
    np.testing.assert_allclose(got[2], 0.5 * (env[:, 1, W - 1] + env[:, 1, 0]), atol=1e-14)
    # continuity across the seam, and a weight-3/4 point on it
    eps = 1e-9
    seam = np.array([eps, 2 * math.pi - eps])
    a, b = em.latlong_lookup(env, o._sph_to_dir(np.full(2, th(2)), seam))
    np.testing.assert_allclose(a, b, atol=1e-7)
    q = em.latlong_lookup(env, o._sph_to_dir(np.array([th(2)]),
                                             np.array([ph(W - 1) + 0.25 * 2 * math.pi / W])))
    np.testing.assert_allclose(q[0], 0.75 * env[:, 2, W - 1] + 0.25 * env[:, 2, 0], atol=1e-14)
    # within half a texel of the poles: the first / last row, interpolated in phi only
    for t, row in ((0.3 * th(0), 0), (math.pi - 0.2 * th(0), H - 1)):
        g = em.latlong_lookup(env, o._sph_to_dir(np.array([t]), np.array([ph(3)])))
        np.testing.assert_allclose(g[0], env[:, row, 3], atol=1e-14)


def test_sphere_scene_headon():
    n, v = em.sphere_scene_headon(24, view=(0.6, 0.6, 0.53))
    vw = np.array([0.6, 0.6, 0.53]) / np.linalg.norm([0.6, 0.6, 0.53])
    c = (np.arange(24) + 0.5) / 12 - 1
    assert n.shape[0] == int(((c[:, None] ** 2 + c[None, :] ** 2) < 1).sum())
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1, atol=1e-14)
    np.testing.assert_allclose(v, np.broadcast_to(vw, v.shape), atol=1e-15)
    assert ((n * v).sum(1) > 0).all()
    np.testing.assert_allclose(n.mean(0) / np.linalg.norm(n.mean(0)), vw, atol=1e-12)
    # image plane: the component of n orthogonal to view is the pixel position (up = +z side first)
    up = np.array([0, 0, 1.0]) - vw[2] * vw
    assert (n[0] - (n[0] @ vw) * vw) @ up > 0
    nz, _ = em.sphere_scene_headon(8, view=(0, 0, 1))
    assert np.isfinite(nz).all() and ((nz @ [0, 0, 1]) > 0).all()


# ----------------------------------------------------------------------------
# Karis prefilter
# ----------------------------------------------------------------------------

def test_prefilter_constant_and_symmetric():
    rng = np.random.default_rng(2)
    H, W = 16, 32
    d = rng.normal(size=(20, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    for rough in (0.05, 0.4, 1.0):
        np.testing.assert_allclose(em.prefilter_texel_sum(np.full((2, H, W), 3.5), d, rough),
                                   3.5, rtol=1e-13)
    env = rng.random((3, H, W))
    a = em.prefilter_texel_sum(env, d, 0.5)
    k = 5                                   # rolling columns by k = rotating about z by 2πk/W
    c, s = math.cos(2 * math.pi * k / W), math.sin(2 * math.pi * k / W)
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    np.testing.assert_allclose(em.prefilter_texel_sum(np.roll(env, k, axis=2), d @ Rz.T, 0.5), a,
                               rtol=1e-12)
    flip = d * [1, 1, -1]                   # flipping rows = mirroring z
    np.testing.assert_allclose(em.prefilter_texel_sum(env[:, ::-1], flip, 0.5), a, rtol=1e-12)
    # very sharp: the texel itself
    t = o.latlong_directions(H, W)[[3, 9], [4, 30]]
    np.testing.assert_allclose(em.prefilter_texel_sum(env, t, 0.02), env[:, [3, 9], [4, 30]].T,
                               rtol=1e-7)


# ----------------------------------------------------------------------------
# directional albedo and DFG
# ----------------------------------------------------------------------------

def test_albedo_normalisations():
    co = np.array([1.0, 0.6, 0.2, 0.03])
    np.testing.assert_allclose(em.directional_albedo(o.lambert(), co), 1.0, rtol=1e-12)
    for s in (1.0, 10.0, 2000.0):          # normalised Phong: 1 at normal view
        assert em.directional_albedo(o.phong(s), 1.0) == pytest.approx(1.0, rel=1e-10)
    a = em.directional_albedo(o.ggx(0.3, np.array([0.1, 0.5, 1.0])), co)
    assert a.shape == (4, 3)


def test_ggx_dfg_roughness_one_closed_form():
    # α = 1: D = 1/π, G1(c) = 2c/(1 + c), so A + B = G1(co)/(4π co) · 2π ∫0^1 2c/(1+c) dc
    #                                          = 2 (1 − ln 2)/(1 + co)
    co = np.array([1.0, 0.7, 0.3, 0.05, 0.001])
    d = em.ggx_dfg(1.0, co)
    np.testing.assert_allclose(d.sum(1), 2 * (1 - math.log(2)) / (1 + co), rtol=1e-11)


def _dfg_mc(rough, co, n=400_000, seed=7):
    """Importance-sampled (h ~ D cos θh) Monte Carlo of (A, B) and their standard errors."""
    rng = np.random.default_rng(seed)
    a2 = rough ** 4
    u, v = rng.random(n), rng.random(n)
    ch = np.sqrt((1 - u) / (1 + (a2 - 1) * u))
    sh = np.sqrt(1 - ch * ch)
    h = np.stack([sh * np.cos(2 * np.pi * v), sh * np.sin(2 * np.pi * v), ch], -1)
    wo = np.array([math.sqrt(1 - co * co), 0.0, co])
    oh = h @ wo
    wi = 2 * oh[:, None] * h - wo
    ci = wi[:, 2]
    ok = (ci > 0) & (oh > 0)
    g = o.ggx_g1(np.where(ok, ci, 0), rough ** 2) * o.ggx_g1(co, rough ** 2)
    w = np.where(ok, g * oh / (co * ch), 0.0)        # f cos θi / pdf without Fresnel
    s = (1 - np.clip(oh, 0, 1)) ** 5
    est = np.stack([w * (1 - s), w * s], 1)
    return est.mean(0), est.std(0) / math.sqrt(n)


@pytest.mark.parametrize("rough", [0.05, 0.3, 1.0])
def test_ggx_dfg_vs_monte_carlo(rough):
    co = np.array([1.0, 0.5, 0.1])
    d = em.ggx_dfg(rough, co)
    assert (d >= 0).all() and (d.sum(1) <= 1 + 1e-12).all()
    for i, c in enumerate(co):
        m, se = _dfg_mc(rough, float(c))
        assert np.all(np.abs(d[i] - m) < 5 * se + 1e-12), (c, d[i], m, se)


def test_albedo_converges_for_sharp_grazing_lobes():
    for f in (o.ggx(0.05, 1.0), o.blinn_phong(2000), o.phong(2000)):
        co = np.array([0.5, 0.02])
        a1 = em.directional_albedo(f, co, rel_tol=1e-7)
        a2 = em.directional_albedo(f, co, parts=2, rel_tol=1e-7)     # 100x tighter, finer panels
        np.testing.assert_allclose(a1, a2, rtol=3e-7)


# ----------------------------------------------------------------------------
# shade_exact
# ----------------------------------------------------------------------------

def _brdfs():
    return {"lambert": o.lambert(), "ggx1": o.ggx(1.0, 0.04), "ggx0.3": o.ggx(0.3, 0.5),
            "ggx0.05": o.ggx(0.05, 1.0), "phong2000": o.phong(2000),
            "blinn2000": o.blinn_phong(2000)}


def test_shade_constant_map_is_albedo():
    rng = np.random.default_rng(3)
    env = np.ones((1, 32, 64)) * 2.5
    nrm = [np.array([0.0, 0.0, 1.0]), np.array([0.48, -0.6, 0.64]), np.array([0.8, 0.6, 0.0])]
    N, V, C = [], [], []
    for n in nrm:
        for c in (1.0, 0.5, 0.02):
            N.append(n)
            V.append(_views(n, c, rng))
            C.append(c)
    N, V, C = np.array(N), np.array(V), np.array(C)
    cu, inv = np.unique(C, return_inverse=True)
    for name, f in _brdfs().items():
        got = em.shade_exact(env, N, V, f)[:, 0]
        alb = em.directional_albedo(f, cu, rel_tol=1e-7)[inv]
        np.testing.assert_allclose(got, 2.5 * alb, rtol=3e-4, err_msg=name)


def _sun_pixels(rng):
    """Mirror directions at / next to the sun at normal, oblique and grazing views, plus two
    unrelated pixels."""
    N, V = [], []
    for c, off in ((1.0, 0.0), (0.3, 0.03), (0.03, 0.01)):
        r = SUN + off * rng.normal(size=3)
        n, v = _toward(r / np.linalg.norm(r), c, rng)
        N.append(n)
        V.append(v)
    for c in (0.7, 0.02):
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        N.append(n)
        V.append(_views(n, c, rng))
    return np.array(N), np.array(V)


def test_shade_converges_on_a_sun_map():
    rng = np.random.default_rng(4)
    env = _sky_sun(64, 128)
    N, V = _sun_pixels(rng)
    for name in ("ggx0.05", "ggx0.3", "ggx1", "phong2000", "blinn2000"):
        f = _brdfs()[name]
        a = em.shade_exact(env, N, V, f, rel_tol=1e-3)
        b = em.shade_exact(env, N, V, f, rel_tol=5e-4)
        np.testing.assert_allclose(a, b, rtol=1e-3, err_msg=name)


def test_shade_interpolation_path_agrees_with_all_direct():
    rng = np.random.default_rng(5)
    env = _sky_sun(32, 64)
    N, V = _sun_pixels(rng)
    N, V = N[[0, 2, 3]], V[[0, 2, 3]]
    for name in ("ggx0.05", "ggx0.3", "phong2000"):
        f = _brdfs()[name]
        a = em.shade_exact(env, N, V, f)
        b = em.shade_exact(env, N, V, f, rel_tol=1e-4, _all_direct=True)
        np.testing.assert_allclose(a, b, rtol=1e-3, err_msg=name)


def test_shade_lambert_vs_upsampled_texel_sum():
    """Lambert = irradiance / π; reference: texel sum (exact solid angles) over an 8x finer,
    texel-aligned lat-long grid of L (latlong_lookup), where L has no kink inside a fine
    texel (the map's kinks lie on fine-texel edges: even factor)."""
    rng = np.random.default_rng(6)
    H, W, f = 32, 64, 8
    env = _sky_sun(H, W)
    fd = o.latlong_directions(H * f, W * f).reshape(-1, 3)
    fw = o.latlong_solid_angles(H * f, W * f).reshape(-1)
    Lf = em.latlong_lookup(env, fd)
    N = rng.normal(size=(6, 3))
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    N[0] = SUN
    V = np.array([_views(n, 0.5, rng) for n in N])
    ref = o.irradiance_bruteforce(fd, Lf, fw, N) / math.pi
    np.testing.assert_allclose(em.shade_exact(env, N, V, o.lambert()), ref, rtol=2e-4)


def _smooth_reference(Lfun, n, v, brdf, tol=1e-7):
    """``∫ L f cos`` for an analytic ``L`` by adaptive cubature in the pixel's frame (the
    half-vector and the mirror-direction polar rules of ``directional_albedo``, full azimuth,
    horizon cut analytically) - no texel grid involved."""
    R = em._frames(n[None])[0]
    wol = R @ v
    co = float(np.clip(wol[2], 0, 1))
    so = math.sqrt(1 - co * co)
    az = math.atan2(wol[1], wol[0])
    Rz = np.array([[math.cos(az), math.sin(az), 0], [-math.sin(az), math.cos(az), 0], [0, 0, 1]])
    M = Rz @ R
    wo_a = np.array([so, 0.0, co])

    def finish(wi, jac):
        f = np.asarray(brdf(wi @ Rz, np.broadcast_to(wol, wi.shape)), float).reshape(len(wi), -1)
        wd = wi @ M
        th = np.arctan2(np.hypot(wd[:, 0], wd[:, 1]), wd[:, 2])
        ph = np.mod(np.arctan2(wd[:, 1], wd[:, 0]), 2 * math.pi)
        return f * Lfun(th, ph) * (jac * np.clip(wi[:, 2], 0, None))[:, None]

    def half(be, t, g):
        cb, sb = np.cos(be), np.sin(be)
        Gm = em._arc(-co * (cb * cb - sb * sb), so * 2 * sb * cb)
        h = np.stack([sb * np.cos(Gm * t), sb * np.sin(Gm * t), cb], -1)
        oh = h @ wo_a
        return finish(2 * oh[:, None] * h - wo_a, Gm * sb * 4 * np.clip(oh, 0, None))

    def mirror(al, t, g):
        ca, sa = np.cos(al), np.sin(al)
        Dl = em._arc(-co * ca, so * sa)
        p = Dl * t
        wi = np.stack([-so * ca + sa * np.cos(p) * co, sa * np.sin(p),
                       co * ca + sa * np.cos(p) * so], -1)
        return finish(wi, Dl * sa)

    a_s = math.atan2(co, so)
    best = None
    for br, fn in ((np.r_[em._graded_breaks(0, a_s / 2, peak=True),
                          em._graded_breaks(a_s / 2, math.pi / 2 - a_s / 2)], half),
                   (np.r_[em._graded_breaks(0, a_s, peak=True),
                          em._graded_breaks(a_s, math.pi - a_s)], mirror)):
        br = np.unique(br)
        tb = np.linspace(-1, 1, 9)
        rects = np.stack(np.broadcast_arrays(br[:-1, None], br[1:, None], tb[None, :-1],
                                             tb[None, 1:]), -1).reshape(-1, 4)
        tot, err, lim = em._adaptive_rect(rects, np.zeros(len(rects), int), 1, fn, tol,
                                          abs_floor=1e-300, max_rects=300_000)
        rel = err[0] / np.abs(tot[0]).max()
        if best is None or rel < best[0]:
            best = (rel, tot[0])
    assert best[0] < 1e-5
    return best[1]


def test_shade_matches_independent_smooth_map_reference():
    rng = np.random.default_rng(8)
    env, Lfun = _tri_map(64, 128)
    N, V = [], []
    for k, c in enumerate((1.0, 0.3, 0.05)):
        th, ph = rng.uniform(0.8, 2.3), rng.uniform(0.5, 2.6) + (math.pi if k % 2 else 0)
        n = np.array([math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), math.cos(th)])
        N.append(n)
        V.append(_views(n, c, rng))
    N, V = np.array(N), np.array(V)
    for name in ("ggx0.05", "blinn2000", "phong2000"):
        f = _brdfs()[name]
        ref = np.array([_smooth_reference(Lfun, N[i], V[i], f) for i in range(len(N))])
        np.testing.assert_allclose(em.shade_exact(env, N, V, f), ref, rtol=1e-3, err_msg=name)


def test_shade_coloured_brdf_and_shapes():
    rng = np.random.default_rng(9)
    env = _sky_sun(16, 32)
    N = rng.normal(size=(3, 3))
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    V = np.array([_views(n, 0.6, rng) for n in N])
    f0 = np.array([0.04, 0.5, 0.9])
    col = em.shade_exact(env, N, V, o.ggx(0.4, f0))
    assert col.shape == (3, 3)
    for c in range(3):
        one = em.shade_exact(env[c:c + 1], N, V, o.ggx(0.4, float(f0[c])))
        np.testing.assert_allclose(col[:, c], one[:, 0], rtol=1e-3)
