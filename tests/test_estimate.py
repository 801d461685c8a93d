"""Lighting estimation (torch_sh.estimate, issue 24): a map from glossy and matte images.

Small images (sphere G-buffers of 24–40 pixels across) and small maps (8×16, 16×32): a
known map is recovered from the library's own renders, masked and NaN pixels are left out,
bad input is refused with a clear error, and the parametrisation passes gradcheck.
"""

import math

import pytest
import torch

import torch_sh
from torch_sh import estimate
from torch_sh.brdf import GGX, Phong
from torch_sh.projection import latlong_directions
from torch_sh.shading import DeferredShader, GBuffer

F64 = torch.float64


def known_map(H: int, dtype=F64) -> torch.Tensor:
    """A sky with a bright sun-like lobe and two softer coloured lights ``(3, H, 2H)``."""
    d = latlong_directions(H, 2 * H, dtype=F64)
    z = d[..., 2:]
    img = torch.tensor([0.3, 0.5, 0.9], dtype=F64) * (0.5 + 0.5 * z.clamp(min=0)) \
        + torch.tensor([0.2, 0.15, 0.1], dtype=F64) * (z < 0)
    for c, k, col in [((0.6, 0.3, 0.74), 40.0, (20.0, 18.0, 15.0)),
                      ((-0.5, -0.7, 0.5), 15.0, (2.0, 4.0, 6.0)),
                      ((0.0, 0.8, -0.6), 20.0, (3.0, 1.0, 0.5))]:
        c = torch.tensor(c, dtype=F64)
        c = c / c.norm()
        img = img + torch.tensor(col, dtype=F64) * torch.exp(k * ((d * c).sum(-1, True) - 1))
    return img.permute(2, 0, 1).contiguous().to(dtype)


def sphere(n: int, view=(1.0, 0.0, 0.0), albedo=None, specular=None, dtype=F64) -> GBuffer:
    """Orthographic sphere seen along ``view`` (z up), ``n × n`` pixels."""
    v = torch.tensor(view, dtype=F64)
    v = v / v.norm()
    right = torch.linalg.cross(torch.tensor([0.0, 0.0, 1.0], dtype=F64), v)
    right = right / right.norm()
    up = torch.linalg.cross(v, right)
    c = (torch.arange(n, dtype=F64) + 0.5) * (2.0 / n) - 1
    u, w = c[None, :].expand(n, n), -c[:, None].expand(n, n)
    inside = u * u + w * w < 1
    nz = (1 - u * u - w * w).clamp_min(0).sqrt()
    nrm = (u[..., None] * right + w[..., None] * up + nz[..., None] * v) * inside[..., None]
    normal = nrm.permute(2, 0, 1)[None].to(dtype)
    m = inside[None, None]
    view_img = (v[:, None, None] * inside)[None].to(dtype)

    def const(x):
        return None if x is None else (torch.tensor(x, dtype=F64).reshape(1, -1, 1, 1)
                                       .expand(1, 3, n, n) * inside).to(dtype).contiguous()
    return GBuffer(normal=normal, view=view_img, mask=m, albedo=const(albedo),
                   specular=const(specular))


def render(gb, brdf, env) -> torch.Tensor:
    """The library's own render: the shader with its most accurate glossy method (FIS with
    the most samples; the planner's choice, the fastest within tolerance, is timed and
    varies from run to run)."""
    shader = DeferredShader(brdf=brdf, texture_l_max=4, texture_resolution=8)
    return shader(gb, env, plan=estimate._reference_plan(shader, gb, env)).detach()


@pytest.fixture(scope="module")
def scene():
    """A GGX 0.5 and a matte sphere rendered under the known 32×64 map (float32)."""
    true = torch_sh.Environment(known_map(32, torch.float32))
    g = sphere(40, specular=(1.0, 1.0, 1.0), dtype=torch.float32)
    m = sphere(40, albedo=(0.8, 0.8, 0.8), dtype=torch.float32)
    return true, [render(g, GGX(0.5), true), render(m, None, true)], [g, m]


def blurred(env, H: int, alpha: float) -> torch.Tensor:
    """The map seen through the lobe: its GGX-prefiltered radiance (sum of channels) at
    the texel centres of an ``H × 2H`` grid ``(H, 2H)``, read from the map's own chain (as
    the shader reads it)."""
    d = latlong_directions(H, 2 * H, dtype=F64).reshape(-1, 3)
    a = torch.full((d.shape[0],), alpha, dtype=F64)
    e = torch_sh.Environment(env.image.double())
    return e.chain().sample(d, a)[0].sum(-1).reshape(H, 2 * H)


# ----------------------------------------------------------------------------- recovery
def test_recovers_a_known_map_blurred_to_the_lobe_where_constrained(scene):
    true, images, gbs = scene
    fit = estimate.fit_environment(images, gbs, GGX(0.5), (16, 32), steps=100)
    assert isinstance(fit, torch_sh.Environment) and fit.image.shape == (1, 3, 16, 32)
    assert fit.stages == [(8, 16), (16, 32)]
    rel = (blurred(fit, 16, 0.25) - blurred(true, 16, 0.25)).abs() / blurred(true, 16, 0.25)
    c = fit.constrained
    assert fit.directions == int(c.sum()) >= 0.9 * c.numel()
    assert float(rel[c].max()) <= 0.05, f"max {float(rel[c].max()):.3f}"
    # the report: the shader at its defaults reproduces the inputs
    assert fit.relative_error < 0.02 and fit.residual < 0.05
    assert fit.pixels == sum(int(g.mask.sum()) for g in gbs)


def test_image_residual_scores_any_map_as_the_fit_scores_itself(scene):
    true, images, gbs = scene
    fit = estimate.fit_environment(images, gbs, GGX(0.5), (8, 16), steps=20)
    res, rel = estimate.image_residual(fit, images, gbs, GGX(0.5))
    assert res == pytest.approx(fit.residual, rel=1e-4)
    assert rel == pytest.approx(fit.relative_error, rel=1e-4)
    # the map that rendered the images (by the same methods) explains them exactly; a
    # uniform map of the same mean does not, and a scale of the images' units changes nothing
    assert max(estimate.image_residual(true, images, gbs, GGX(0.5))) < 1e-5
    flat = torch_sh.Environment(torch.full_like(true.image, float(true.image.mean())))
    assert estimate.image_residual(flat, images, gbs, GGX(0.5))[1] > 0.1
    scaled = torch_sh.Environment(true.image * 1e3)
    assert max(estimate.image_residual(scaled, [1e3 * i for i in images], gbs,
                                       GGX(0.5))) < 1e-5
    with pytest.raises(TypeError, match="env must be an Environment, got Tensor"):
        estimate.image_residual(true.image, images, gbs, GGX(0.5))
    with pytest.raises(ValueError, match="give one G-buffer per image"):
        estimate.image_residual(true, images, gbs + gbs, GGX(0.5))


def test_a_sphere_leaves_the_cap_behind_it_to_the_prior(scene):
    """Seen from +x, the glossy sphere constrains everything but the directions near −x
    (reflected only at grazing views); a matte sphere alone constrains no direction."""
    _, images, gbs = scene
    shader = DeferredShader(brdf=GGX(0.5), texture_l_max=2, texture_resolution=8)
    pairs, _ = estimate._pairs(images, gbs)
    c = estimate._constrained_texels(pairs, shader, (32, 64))
    d = latlong_directions(32, 64, dtype=F64)
    assert bool(c[d[..., 0] > -0.5].all())
    assert not bool(c[d[..., 0] < -0.97].any())
    matte, _ = estimate._pairs(images[1:], gbs[1:])
    assert not bool(estimate._constrained_texels(matte, shader, (32, 64)).any())


def test_diffuse_only_fit_is_the_l2_solution_where_nothing_is_glossy(scene):
    """A matte image constrains no direction: the fit stays near the l <= 2 solution and
    reproduces the image as well as that solution does (shaded as SH coefficients)."""
    true, images, gbs = scene
    fit = estimate.fit_environment(images[1], gbs[1], None, (8, 16), steps=60)
    assert fit.directions == 0
    gb = gbs[1]
    m = gb.mask[0, 0]
    coeffs = estimate.diffuse_lighting(gb.normal[0].permute(1, 2, 0)[m].double(),
                                       gb.albedo[0].permute(1, 2, 0)[m].double(),
                                       images[1][0].permute(1, 2, 0)[m].double())
    l2 = DeferredShader()(gb, coeffs[None].float())[0].permute(1, 2, 0)[m]
    ref = images[1][0].permute(1, 2, 0)[m]
    e_l2 = float(((l2 - ref).sum(-1).abs() / ref.sum(-1)).mean())
    assert fit.relative_error <= e_l2 + 0.002, (fit.relative_error, e_l2)


# ----------------------------------------------------------------------------- masks, NaN
def test_masked_and_nan_pixels_are_left_out(scene):
    _, images, gbs = scene
    g = gbs[0]
    bad = torch.zeros_like(g.mask)
    bad[..., 5:15, 8:30] = True
    bad &= g.mask
    nan_img = torch.where(bad, torch.nan, images[0])
    junk_img = torch.where(bad, 1e4, images[0])
    masked = GBuffer(**{**vars_of(g), "mask": g.mask & ~bad})
    kw = dict(size=(8, 16), steps=15)
    a = estimate.fit_environment([nan_img, images[1]], [g, gbs[1]], GGX(0.5), **kw)
    b = estimate.fit_environment([junk_img, images[1]], [masked, gbs[1]], GGX(0.5), **kw)
    c = estimate.fit_environment([junk_img, images[1]], [g, gbs[1]], GGX(0.5), **kw)
    assert a.pixels == b.pixels == c.pixels - int(bad.sum())
    torch.testing.assert_close(a.image, b.image, rtol=1e-5, atol=0)
    assert float((c.image - a.image).abs().max() / a.image.max()) > 0.1  # junk matters


def vars_of(g: GBuffer) -> dict:
    return {k: getattr(g, k) for k in ("normal", "albedo", "mask", "specular", "roughness",
                                       "view", "position", "tangent", "material")}


# ----------------------------------------------------------------------------- options
def test_lbfgs_and_split_sum_run_and_fit(scene):
    _, images, gbs = scene
    for kw in (dict(optimizer="lbfgs", steps=20), dict(method="split_sum", steps=40)):
        fit = estimate.fit_environment(images, gbs, GGX(0.5), (8, 16), **kw)
        assert fit.relative_error < 0.1, kw
        assert len(fit.history) >= 1 and fit.history[-1] < fit.history[0]


def test_roughness_of_a_material_is_fitted():
    true = torch_sh.Environment(known_map(32, torch.float32))
    g = sphere(32, specular=(1.0, 1.0, 1.0), dtype=torch.float32)
    m = sphere(32, albedo=(0.8, 0.8, 0.8), dtype=torch.float32)
    images = [render(g, GGX(0.45), true), render(m, None, true)]
    fit = estimate.fit_environment(images, [g, m], GGX(0.3), (16, 32), steps=80,
                                   fit_roughness=True)
    assert abs(fit.roughness[None] - 0.45) < 0.05, fit.roughness


def test_progress_bar_goes_to_stderr(scene, capsys):
    _, images, gbs = scene
    estimate.fit_environment(images[1], gbs[1], None, (8, 16), steps=3, progress=True)
    assert "fit_environment" in capsys.readouterr().err


# ----------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("kwargs, error, text", [
    (dict(size=(16, 16)), ValueError, "size must be (H, 2H) with H >= 8"),
    (dict(size=(4, 8)), ValueError, "H >= 8, got (4, 8)"),
    (dict(size="big"), TypeError, "size must be (H, W)"),
    (dict(optimizer="sgd"), ValueError, "optimizer must be one of"),
    (dict(method="fis"), ValueError, "method must be one of"),
    (dict(steps=0), ValueError, "steps must be an int >= 1"),
    (dict(smoothness_weight=-1.0), ValueError, "smoothness_weight"),
    (dict(fit_roughness=[3]), ValueError, "material 3 is not a GGX material"),
])
def test_bad_options_are_refused(scene, kwargs, error, text):
    _, images, gbs = scene
    with pytest.raises(error, match=_re(text)):
        estimate.fit_environment(images, gbs, GGX(0.5), **{"size": (8, 16), **kwargs})


def _re(text):
    import re

    return re.escape(text)


def test_bad_inputs_are_refused(scene):
    _, images, gbs = scene
    g = gbs[0]
    with pytest.raises(ValueError, match="one G-buffer per image, or one for all: 2 image"):
        estimate.fit_environment(images, [g, g, g], GGX(0.5), (8, 16))
    with pytest.raises(ValueError, match=r"images\[0\] is \(1, 3, 20, 40\); its G-buffer"):
        estimate.fit_environment(images[0][..., :20, :], g, GGX(0.5), (8, 16))
    with pytest.raises(TypeError, match=r"images\[0\] must be a floating-point tensor"):
        estimate.fit_environment((images[0] * 100).long(), g, GGX(0.5), (8, 16))
    with pytest.raises(TypeError, match=r"gbuffers\[0\] must be a GBuffer, got dict"):
        estimate.fit_environment(images[0], [vars_of(g)], GGX(0.5), (8, 16))
    with pytest.raises(ValueError, match="no pixel to fit"):
        estimate.fit_environment(torch.full_like(images[0], torch.nan), g, GGX(0.5), (8, 16))
    with pytest.raises(ValueError, match="no images to fit"):
        estimate.fit_environment([], [], GGX(0.5), (8, 16))
    with pytest.raises(ValueError, match="has a roughness map"):
        gr = GBuffer(**{**vars_of(g), "roughness": torch.ones_like(g.mask, dtype=torch.float32)})
        estimate.fit_environment(images[0], gr, GGX(0.5), (8, 16), fit_roughness=True)
    with pytest.raises(ValueError, match="not a GGX material"):
        estimate.fit_environment(images[0], g, Phong(20.0), (8, 16), fit_roughness=[None])


# ----------------------------------------------------------------------------- gradients
def test_gradcheck_of_the_parametrisation_and_priors():
    g = torch.Generator().manual_seed(0)
    theta = torch.randn(2, 8, 16, generator=g, dtype=F64, requires_grad=True)
    target = torch.randn(2, 8, 16, generator=g, dtype=F64)
    u = torch.rand(8, 16, generator=g, dtype=F64)
    assert torch.autograd.gradcheck(estimate.radiance_from_params, (theta,))
    assert torch.autograd.gradcheck(estimate.smoothness, (theta,))
    assert torch.autograd.gradcheck(lambda t: estimate.prior_energy(t, target, u), (theta,))


def test_gradcheck_through_the_shader():
    """θ → exp θ → Environment → split-sum + diffuse terms of a few pixels, float64."""
    gb = sphere(4, specular=(1.0, 1.0, 1.0), albedo=(0.5, 0.5, 0.5))
    shader = DeferredShader(brdf=GGX(0.5), texture_l_max=2, texture_resolution=8)
    plan = estimate._forced_plan(shader, gb)
    theta = estimate.params_from_radiance(known_map(8)).requires_grad_(True)

    def f(t):
        return shader(gb, torch_sh.Environment(estimate.radiance_from_params(t)), plan=plan)
    assert torch.autograd.gradcheck(f, (theta,), atol=1e-6, rtol=1e-4, fast_mode=True)


def test_smoothness_is_the_dirichlet_energy_at_every_resolution():
    for H in (16, 64):
        th = torch.cos(math.pi * (torch.arange(H, dtype=F64) + 0.5) / H)
        val = float(estimate.smoothness(th[None, :, None].expand(1, H, 2 * H)))
        assert abs(val - 2 / 3) < 0.02, (H, val)  # (1/4π) ∫ sin²ϑ dΩ
    assert float(estimate.smoothness(torch.ones(3, 8, 16, dtype=F64))) == 0.0
