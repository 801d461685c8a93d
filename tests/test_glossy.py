import math
import warnings

import numpy as np
import pytest
import torch
from torch.autograd import gradcheck

import torch_sh
from tests.conftest import random_dirs
from tests.oracle import sh_numpy as oracle
from torch_sh.brdf import GGX, BRDFTexture, Lambert, Phong
from torch_sh.scenes import random_bandlimited, sky_radiance
from torch_sh.shading.sh_specular import (
    local_frames,
    orthonormal_basis,
    rotate_to_world,
    shade_specular,
    specular_coefficients,
)

F64 = torch.float64


@pytest.fixture(scope="module")
def phong_tex():
    return BRDFTexture(Phong(20.0), 10, resolution=48, dtype=F64)


def facing_views(n, seed=1):
    v = random_dirs(n.shape[0], seed=seed)
    return torch.where((n * v).sum(-1, keepdim=True) < 0, -v, v)


# --------------------------------------------------------------------------- frames
def test_frames_hard_normals_are_finite_and_orthonormal():
    e = 1e-7
    n = torch.tensor([[0, 0, 1], [0, 0, -1], [1, 0, 0], [0, -1, 0], [e, 0, -1], [0, e, -1],
                      [e, e, -1 + 1e-14], [0, 0, 0]], dtype=F64)
    for view in (None, torch.tensor([0.0, 0.0, 1.0], dtype=F64).expand(8, 3)):
        F = local_frames(n, view)
        assert torch.isfinite(F).all()
        good = F[:-1]
        eye = torch.eye(3, dtype=F64).expand(7, 3, 3)
        torch.testing.assert_close(good @ good.transpose(1, 2), eye)
        torch.testing.assert_close(torch.det(good), torch.ones(7, dtype=F64))
        torch.testing.assert_close(good[:, 2], torch.nn.functional.normalize(n[:-1], dim=-1))


def test_duff_basis_is_continuous_on_each_hemisphere():
    n = random_dirs(2000, seed=3)
    for sign in (1, -1):
        m = n[(n[:, 2] * sign) > 0.05]
        dn = torch.nn.functional.normalize(m + 1e-6 * random_dirs(m.shape[0], seed=4), dim=-1)
        t, b = orthonormal_basis(m)
        t2, b2 = orthonormal_basis(dn)
        assert (t - t2).norm(dim=-1).max() < 1e-4 and (b - b2).norm(dim=-1).max() < 1e-4


def test_view_aligned_frame_puts_view_in_xz_plane():
    n = random_dirs(100, seed=5)
    v = facing_views(n)
    wo = (local_frames(n, v) @ v[..., None])[..., 0]
    assert wo[:, 1].abs().max() < 1e-12 and (wo[:, 0] >= -1e-12).all()


# --------------------------------------------------------------------------- against brute force
def test_lambert_texture_reproduces_the_irradiance_path():
    L = random_bandlimited(2, seed=2)[None]
    n = random_dirs(50, seed=6)
    v = facing_views(n)
    tex = BRDFTexture(Lambert(), 2, resolution=8, dtype=F64)
    out = shade_specular(tex, Lambert(), n, v, torch.ones(50, 3, dtype=F64), L)[0]
    E = torch_sh.sh_eval(torch_sh.irradiance(L[0], 2), n) / math.pi
    torch.testing.assert_close(out, E, rtol=1e-10, atol=1e-10)


def test_phong_matches_brute_force_on_band_limited_light(phong_tex):
    L = random_bandlimited(6, seed=1)[None]
    d, w = oracle.gauss_legendre_sphere(48)
    vals = oracle.sh_eval(L[0].numpy(), d)
    n = random_dirs(20, seed=7)
    v = facing_views(n)
    out = shade_specular(phong_tex, phong_tex.brdf, n, v, torch.ones(20, 3, dtype=F64), L)[0]
    ref = oracle.shade_bruteforce(d, vals, w, n.numpy(), v.numpy(), oracle.phong(20.0))
    # texture interpolation (48 samples over θo) and the l ≤ 10 cut of the lobe
    assert np.abs(out.numpy() - ref).max() < 2e-3 * np.abs(ref).max()


def sphere_gbuffer(S=32, spec=1.0):
    """A unit sphere seen orthographically from −y: the normals of its visible half."""
    u = (torch.arange(S, dtype=F64) + 0.5) / S * 2 - 1
    x, z = torch.meshgrid(u, -u, indexing="xy")
    r2 = x * x + z * z
    mask = r2 < 1
    y = -(1 - r2.clamp(max=1)).sqrt()
    n = torch.stack([x, y, z]) * mask
    view = torch.tensor([0.0, -1.0, 0.0], dtype=F64)[:, None, None].expand(3, S, S) * mask
    return torch_sh.GBuffer(normal=n[None], view=view[None].contiguous(), mask=mask[None, None],
                            specular=torch.full((1, 3, S, S), spec, dtype=F64) * mask)


def test_shader_converges_to_brute_force_on_a_sphere():
    """Oracle: per-pixel integration of sky × Phong × cos on a 32×32 sphere G-buffer."""
    gb = sphere_gbuffer(32)
    d, w = oracle.gauss_legendre_sphere(96)
    sky = dict(sun_intensity=40.0, sun_sharpness=30.0)  # a soft sun: converging within l ≤ 12
    vals = sky_radiance(torch.from_numpy(d), **sky).numpy()
    m = gb.mask[0, 0]
    n = gb.normal[0].permute(1, 2, 0)[m].numpy()
    v = gb.view[0].permute(1, 2, 0)[m].numpy()
    ref = oracle.shade_bruteforce(d, vals, w, n, v, oracle.phong(10.0))
    tex = BRDFTexture(Phong(10.0), 12, resolution=48, dtype=F64)
    errs = []
    for l in (2, 4, 8, 12):
        L = torch_sh.project_function(lambda x: sky_radiance(x, **sky), l)[None]
        shader = torch_sh.DeferredShader(brdf=tex, l_max=l)
        img = shader(gb, L)
        errs.append(np.abs(img[0].permute(1, 2, 0)[m].numpy() - ref).mean() / np.abs(ref).mean())
    assert all(b < a for a, b in zip(errs, errs[1:])), errs
    assert errs[-1] < 0.02, errs


# --------------------------------------------------------------------------- the plan
def test_diffuse_only_scene_runs_no_rotation_and_no_texture():
    s = torch_sh.scenes.sphere_scene(16, 24, F64)
    shader = torch_sh.DeferredShader(brdf=Phong(30.0))
    gb = torch_sh.GBuffer(normal=s["normal"], albedo=s["albedo"], mask=s["mask"])
    plan = shader.plan(gb)
    assert plan.specular is None and plan.terms == ("diffuse",)
    assert len(shader.textures) == 0  # the texture was never built
    shader(gb, random_bandlimited(2)[None])
    assert shader.stats["rotated_pixels"] == 0 and shader.stats["texture_lookups"] == 0


def test_only_glossy_covered_pixels_are_evaluated(phong_tex):
    s = torch_sh.scenes.sphere_scene(16, 24, F64)
    spec = s["specular"].clone()
    spec[s["material"].expand_as(spec) == 2] = 0.3  # plastic and metal glossy
    gb = torch_sh.GBuffer(normal=s["normal"], albedo=s["albedo"], mask=s["mask"],
                          specular=spec, view=s["view"])
    shader = torch_sh.DeferredShader(brdf=phong_tex)
    plan = shader.plan(gb)
    expected = int(((spec != 0).any(1) & s["mask"][:, 0]).sum())
    assert plan.specular.pixels == expected > 0
    shader(gb, random_bandlimited(4)[None], plan=plan)
    assert shader.stats["rotated_pixels"] == expected
    assert shader.stats["diffuse_pixels"] == int(s["mask"].sum())


def test_orders_grow_with_glossiness():
    # band limits at energy fraction tolerance² = 0.09 (l_max 16): Phong 2 < Phong 30 < Phong 300
    textures = {k: BRDFTexture(Phong(e), 16, resolution=16) for k, e in ((1, 2.0), (2, 30.0),
                                                                          (3, 300.0))}
    s = torch_sh.scenes.sphere_scene(16, 24)
    gb = torch_sh.GBuffer(normal=s["normal"], mask=s["mask"], specular=s["specular"] + 0.1,
                          view=s["view"], material=s["material"])
    plan = torch_sh.DeferredShader(brdf=textures, tolerance=0.3).plan(gb)
    o = plan.specular.orders
    assert o[1] < o[2] < o[3], o
    assert plan.specular.saturated == ()
    sharp = torch_sh.DeferredShader(brdf=textures, tolerance=0.03).plan(gb).specular
    assert 3 in sharp.saturated and 1 not in sharp.saturated  # Phong 300 needs > 16 bands
    assert "saturated=[" in repr(sharp)


# --------------------------------------------------------------------------- gradients
def test_gradcheck_lighting_albedo_specular_roughness_normals():
    tex = BRDFTexture(GGX(0.5), 2, resolution=6, roughness=[0.3, 0.6, 0.9], dtype=F64)
    g = torch.Generator().manual_seed(0)
    n = torch.randn(1, 3, 2, 3, generator=g, dtype=F64)
    n[..., 2] = 0.3 * n[..., 2] + torch.tensor([0.0, 0.0, 1.0], dtype=F64)[:, None]
    v = n.detach() + 0.5 * torch.randn(1, 3, 2, 3, generator=g, dtype=F64)
    alb = torch.rand(1, 3, 2, 3, generator=g, dtype=F64)
    spec = torch.rand(1, 3, 2, 3, generator=g, dtype=F64) + 0.1
    rough = 0.35 + 0.5 * torch.rand(1, 1, 2, 3, generator=g, dtype=F64)
    L = random_bandlimited(2, seed=3)[None]
    shader = torch_sh.DeferredShader(brdf=tex)

    def f(L, alb, spec, rough, n):
        gb = torch_sh.GBuffer(normal=n, albedo=alb, specular=spec, roughness=rough, view=v)
        return shader(gb, L)

    args = [t.clone().requires_grad_() for t in (L, alb, spec, rough, n)]
    assert gradcheck(f, args, atol=1e-6)


def test_gradcheck_texture():
    tex = BRDFTexture(Phong(5.0), 2, resolution=6, dtype=F64)
    n = random_dirs(4, seed=9)
    v = facing_views(n)
    L = random_bandlimited(2, seed=3)[None]
    table = tex.table.clone().requires_grad_()

    def f(table):
        tex.table = table
        return shade_specular(tex, tex.brdf, n, v, torch.ones(4, 3, dtype=F64), L)

    assert gradcheck(f, (table,))


def _unit(*p):
    v = torch.tensor(p, dtype=F64)
    return v / v.norm()


N_OFF = _unit(0.3, -0.5, 0.8)
# a view 1e-7 off the normal (a tangential offset, then normalised)
V_NEAR = torch.nn.functional.normalize(N_OFF + 1e-7 * _unit(0.8, 0.48, 0.0), dim=0)
PARALLEL = {"n=v=+z": (_unit(0, 0, 1), _unit(0, 0, 1)),
            "n=v=-z": (_unit(0, 0, -1), _unit(0, 0, -1)),
            "n=v off the pole": (N_OFF, N_OFF),
            "v 1e-7 from n": (N_OFF, V_NEAR),
            "n=+z, v oblique": (_unit(0, 0, 1), _unit(0.3, 0.2, 0.9)),
            "n=-z, v oblique": (_unit(0, 0, -1), _unit(-0.4, 0.1, -0.7))}


@pytest.fixture(scope="module")
def small_textures():
    return {"phong": BRDFTexture(Phong(10.0), 4, resolution=16, dtype=F64),
            "ggx": BRDFTexture(GGX(0.4), 3, resolution=12, roughness=[0.2, 0.5, 1.0],
                               dtype=F64)}


@pytest.mark.parametrize("case", list(PARALLEL))
@pytest.mark.parametrize("name", ["phong", "ggx"])
def test_gradcheck_normal_and_view_where_view_is_parallel_to_normal(small_textures, name, case):
    """Reduced textures: no view-aligned tangent, the texture turned by the view's azimuth
    inside the world rotation and exact parity (b_lm ∝ sin^|m| θo, b_l0 even) in the
    first cell, so the result is smooth at ωo ∥ n and gradcheck's central differences
    (which step across n for the view 1e-7 away) agree; and a second Euler chart for
    n = ±z (the floor case), where the first one is singular."""
    tex = small_textures[name]
    n0, v0 = PARALLEL[case]
    r = torch.tensor([0.5], dtype=F64) if tex.roughness_values is not None else None

    def f(n, v):
        return specular_coefficients(tex, n, v, r)[0]

    n, v = n0[None].clone().requires_grad_(), v0[None].clone().requires_grad_()
    out = f(n, v)
    grads = torch.autograd.grad(out.sum(), (n, v))
    assert all(torch.isfinite(g).all() for g in grads)
    assert gradcheck(f, (n, v), atol=1e-6)


def test_grad_view_at_exact_alignment_off_the_pole(phong_tex):
    """At v = n off the pole the band-1 part of the lobe turns with the view: d/dv is the
    first cell's slope, not 0 (the view-aligned frame's fallback lost it)."""
    L = random_bandlimited(4, seed=5)[None]
    n = N_OFF[None]
    v = N_OFF[None].clone().requires_grad_()
    spec = torch.ones(1, 3, dtype=F64)
    out = shade_specular(phong_tex, phong_tex.brdf, n, v, spec, L)[0, 0, 0]
    (g,) = torch.autograd.grad(out, v)
    t = _unit(0.8, 0.48, 0.0)  # a tangent of N_OFF
    t = t - (t @ N_OFF) * N_OFF
    h = 1e-5
    fd = (shade_specular(phong_tex, phong_tex.brdf, n, (N_OFF + h * t)[None], spec, L)
          - shade_specular(phong_tex, phong_tex.brdf, n, (N_OFF - h * t)[None], spec, L))
    fd = fd[0, 0, 0] / (2 * h)
    assert abs(fd) > 1e-3
    torch.testing.assert_close(g[0] @ t, fd, rtol=1e-6, atol=1e-9)


def test_specular_result_is_continuous_through_normal_view(phong_tex):
    """Views circling the normal at shrinking distances converge to the value at v = n."""
    n = N_OFF.expand(8, 3)
    t = _unit(0.8, 0.48, 0.0)
    t = t - (t @ N_OFF) * N_OFF
    t = t / t.norm()
    b = torch.linalg.cross(N_OFF, t)
    phi = torch.arange(8, dtype=F64) * (2 * math.pi / 8)
    at, _ = specular_coefficients(phong_tex, N_OFF[None], N_OFF[None])
    for eps in (1e-3, 1e-5, 1e-7):
        v = n + eps * (phi.cos()[:, None] * t + phi.sin()[:, None] * b)
        near, _ = specular_coefficients(phong_tex, n, v)
        assert (near - at).abs().max() < 50 * eps * at.abs().max()


def test_full_textures_have_finite_gradients_at_normal_view():
    tex = BRDFTexture(Phong(10.0), 3, resolution=8, reduced=False, dtype=F64)
    for n0, v0 in PARALLEL.values():
        n, v = n0[None].clone().requires_grad_(), v0[None].clone().requires_grad_()
        out, _ = specular_coefficients(tex, n, v)
        assert all(torch.isfinite(g).all() for g in torch.autograd.grad(out.sum(), (n, v)))


def test_rotate_to_world_matches_wigner_rotation_at_the_poles():
    """Both Euler charts: D(Fᵀ) b equals rotation.rotate by Fᵀ, n = ±z and near included;
    gradcheck w.r.t. the frame at n = +z."""
    n = torch.cat([random_dirs(40, seed=11),
                   torch.tensor([[0, 0, 1.0], [0, 0, -1.0], [1e-9, 0, 1.0], [0, 1.0, 0]],
                                dtype=F64)])
    F = local_frames(n, random_dirs(44, seed=12))
    b = torch.randn(44, 2, 16, dtype=F64)
    torch.testing.assert_close(rotate_to_world(b, F), torch_sh.rotate(b, F.transpose(1, 2)),
                               rtol=0, atol=1e-13)

    def f(F):
        return rotate_to_world(b[:1], F)

    F0 = local_frames(torch.tensor([[0, 0, 1.0]], dtype=F64),
                      torch.tensor([[0.3, 0.4, 0.8]], dtype=F64))
    assert gradcheck(f, (F0.clone().requires_grad_(),))


# --------------------------------------------------------------------------- bad input
def test_view_below_the_surface_is_clamped_to_the_horizon(phong_tex):
    n = torch.tensor([[0.0, 0.0, 1.0]], dtype=F64)
    below = torch.tensor([[1.0, 0.0, -0.2]], dtype=F64)
    horizon = torch.tensor([[1.0, 0.0, 0.0]], dtype=F64)
    L = random_bandlimited(4)[None]
    one = torch.ones(1, 3, dtype=F64)
    a = shade_specular(phong_tex, phong_tex.brdf, n, below, one, L)
    b = shade_specular(phong_tex, phong_tex.brdf, n, horizon, one, L)
    torch.testing.assert_close(a, b)
    gb = torch_sh.GBuffer(normal=n.T.reshape(1, 3, 1, 1), view=below.T.reshape(1, 3, 1, 1),
                          specular=torch.ones(1, 3, 1, 1, dtype=F64))
    assert torch_sh.DeferredShader(brdf=phong_tex).plan(gb).specular.grazing == 1


def test_bad_input():
    tex = BRDFTexture(Phong(5.0), 4, resolution=6, dtype=F64)
    n = random_dirs(3, seed=1)
    one = torch.ones(3, 3, dtype=F64)
    with pytest.raises(ValueError, match="texture holds l_max=4, 8 requested"):
        shade_specular(tex, tex.brdf, n, facing_views(n), one, random_bandlimited(8)[None],
                       l_max=8)
    rt = BRDFTexture(GGX(0.5), 2, resolution=6, roughness=[0.3, 0.6], dtype=F64)
    with pytest.raises(ValueError, match="roughness"):
        rt.sample(torch.tensor([[0.0, 0.0, 1.0]], dtype=F64), torch.tensor([0.95], dtype=F64))
    s = torch_sh.scenes.sphere_scene(8, 8, F64)
    with pytest.raises(ValueError, match="view"):
        torch_sh.DeferredShader(brdf=tex).plan(
            torch_sh.GBuffer(normal=s["normal"], specular=s["specular"] + 1))
    with pytest.raises(ValueError, match="material"):
        torch_sh.DeferredShader(brdf={2: tex}).plan(
            torch_sh.GBuffer(normal=s["normal"], specular=s["specular"] + 1, view=s["view"]))
    with pytest.raises(ValueError, match="share"):
        torch_sh.GBuffer(normal=s["normal"], specular=torch.ones(1, 3, 4, 4, dtype=F64))
    with pytest.raises(TypeError, match="material ids"):
        torch_sh.DeferredShader(brdf={"metal": tex})
    with pytest.raises(TypeError, match="BRDF or BRDFTexture"):
        torch_sh.DeferredShader(brdf={1: "phong"})


def test_material_ids_may_be_integers_and_are_validated():
    s = torch_sh.scenes.sphere_scene(8, 8, F64)
    assert s["material"].dtype == torch.int64
    torch_sh.GBuffer(normal=s["normal"], material=s["material"])
    with pytest.raises(ValueError, match="material"):
        torch_sh.GBuffer(normal=s["normal"], material=s["material"].expand(1, 2, 8, 8))


def test_package_layout_and_aliases():
    """torch_sh.glossy is an alias of shading.sh_specular; brdf and shading are packages
    re-exporting their public names; one z-turn (rotation.rotate_about_z) serves all."""
    import torch_sh.brdf
    import torch_sh.glossy
    import torch_sh.rotation
    import torch_sh.shading
    import torch_sh.shading.sh_specular as sh

    assert torch_sh.glossy.__all__ == sh.__all__
    for name in sh.__all__:
        assert getattr(torch_sh.glossy, name) is getattr(sh, name)
    assert torch_sh.brdf.rotate_about_z is torch_sh.rotation.rotate_about_z
    assert sh.rotate_about_z is torch_sh.rotation.rotate_about_z
    for mod, names in ((torch_sh.brdf, ["BRDF", "Lambert", "Phong", "BlinnPhong", "GGX",
                                        "CustomBRDF", "as_brdf", "project_brdf",
                                        "default_quadrature", "dir_to_parabolic",
                                        "parabolic_to_dir", "rotate_about_z",
                                        "sample_brdf_texture", "BRDFTexture"]),
                       (torch_sh.shading, ["GBuffer", "ShadingPlan", "SpecularPlan",
                                           "SpecularGroup", "DeferredShader", "shade_diffuse",
                                           "normals_from_depth", "BACKENDS"])):
        assert sorted(mod.__all__) == sorted(names)
        for name in names:
            assert getattr(mod, name) is not None


# --------------------------------------------------------------------------- issue 11
def test_near_mirror_ggx_shades_as_its_minimum_roughness():
    """GGX(1e-6) (an all-NaN texture before) shades, through SH and prefiltered methods,
    exactly as GGX at its documented minimum roughness: finite, non-negative."""
    gb = sphere_gbuffer(8)
    sky = torch_sh.scenes.procedural_sky(16, 32, F64)
    env, L = torch_sh.Environment(sky), torch_sh.project_latlong(sky, 4)[None]
    from torch_sh.shading.prefiltered import DFG_ROUGHNESS

    r0 = DFG_ROUGHNESS[0]  # = GGX.MIN_ROUGHNESS
    for lighting in (L, env):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # a near-mirror lobe misses SH tolerances
            img = torch_sh.DeferredShader(brdf=GGX(1e-6, 1.0), texture_l_max=4,
                                          texture_resolution=8)(gb, lighting)
            ref = torch_sh.DeferredShader(brdf=GGX(r0, 1.0), texture_l_max=4,
                                          texture_resolution=8)(gb, lighting)
        assert torch.isfinite(img).all() and (img >= 0).all() and img.abs().max() > 0
        torch.testing.assert_close(img, ref, rtol=0, atol=0)


def test_nan_view_gives_nan_in_every_glossy_path():
    """NaN in, NaN out (that pixel only): texture reads (full and reduced, whose border
    padding swallowed a NaN coordinate), the SH glossy term, the prefiltered methods and
    the shader, whose planner must not score a NaN probe as 0 % error."""
    from torch_sh.shading.prefiltered import shade_prefiltered

    nan = float("nan")
    n = torch.nn.functional.normalize(torch.tensor([[0.0, 0, 1], [0.6, 0, 0.8], [0, 0.6, 0.8],
                                                    [0.3, 0.2, 0.9]], dtype=F64), dim=-1)
    v = torch.tensor([[nan, 0, 1], [0, nan, 1], [0, 0, nan], [0, 0, 1]], dtype=F64)
    bad = torch.tensor([True, True, True, False])
    full = BRDFTexture(Phong(20.0), 4, resolution=8, reduced=False, dtype=F64)
    red = BRDFTexture(Phong(20.0), 4, resolution=8, dtype=F64)
    for tex in (full, red):
        for s in (tex.sample(v), tex.sample_any(v)):
            assert torch.isnan(s[bad]).all() and torch.isfinite(s[~bad]).all()
    L = random_bandlimited(4, seed=3)[None]
    ones = torch.ones(4, 3, dtype=F64)
    env = torch_sh.Environment(torch_sh.scenes.procedural_sky(16, 32, F64))
    outs = [shade_specular(tex, tex.brdf, n, v, ones, L)[0] for tex in (full, red)]
    outs += [shade_prefiltered(env, b, n, v, ones, None, k, lights=li)[0]
             for b in (GGX(0.3, 1.0), Phong(20.0)) for k, li in ((0, False), (4, False),
                                                                  (16, True))]
    for out in outs:
        assert torch.isnan(out[bad]).all() and torch.isfinite(out[~bad]).all()
    gb = sphere_gbuffer(8)
    view = gb.view.clone()
    view[0, :, 4, 4] = nan
    gbn = torch_sh.GBuffer(normal=gb.normal, view=view, mask=gb.mask, specular=gb.specular)
    for brdf in (GGX(0.3, 1.0), Phong(20.0)):
        shader = torch_sh.DeferredShader(brdf=brdf, texture_l_max=8, texture_resolution=8)
        plan, clean = shader.plan(gbn, env), shader.plan(gb, env)
        p, c = plan.specular.methods[None], clean.specular.methods[None]
        assert p.predicted_error > 0 and abs(p.predicted_error - c.predicted_error) < 0.05
        img = shader(gbn, env, plan)
        assert torch.isnan(img[0, :, 4, 4]).all()
        img[0, :, 4, 4] = 0
        assert torch.isfinite(img).all()


def test_empty_pixel_lists_in_the_glossy_functions():
    from torch_sh.shading.prefiltered import shade_prefiltered

    e = torch.zeros(0, 3, dtype=F64)
    env = torch_sh.Environment(torch_sh.scenes.procedural_sky(16, 32, F64))
    r0 = torch.zeros(0, dtype=F64)
    for tex in (BRDFTexture(Phong(20.0), 4, resolution=8, dtype=F64),
                BRDFTexture(Phong(20.0), 4, resolution=8, reduced=False, dtype=F64),
                BRDFTexture(GGX(0.3), 4, resolution=8, roughness=[0.1, 0.5], dtype=F64)):
        r = None if tex.roughness_values is None else r0
        assert tex.sample_any(e, r).shape == (0, tex.parts, 25)
        out = shade_specular(tex, tex.brdf, e, e, e, torch.rand(2, 3, 25, dtype=F64), r)
        assert out.shape == (2, 0, 3)
    for k, li in ((0, False), (4, False), (4, True)):
        for r in (None, r0):
            assert shade_prefiltered(env, GGX(0.3), e, e, e, r, k, lights=li).shape == (1, 0, 3)
