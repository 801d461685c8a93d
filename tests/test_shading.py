"""Diffuse deferred shading: shade_diffuse, GBuffer, ShadingPlan, DeferredShader."""

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

import torch_sh.shading.diffuse as S
import torch_sh.shading.plan as SP
from tests.conftest import TOL
from tests.oracle import sh_numpy as O
from torch_sh.convolution import irradiance
from torch_sh.shading import (
    DeferredShader,
    GBuffer,
    ShadingPlan,
    normals_from_depth,
    shade_diffuse,
)

F64 = torch.float64


def gbuffer_tensors(B=2, H=3, W=4, C=3, dtype=F64, seed=0, poles=True, zero=True):
    g = torch.Generator().manual_seed(seed)
    n = torch.randn(B, 3, H, W, generator=g, dtype=F64) * 2.0           # non-unit normals
    if poles:
        n[0, :, 0, 0] = torch.tensor([0.0, 0.0, 1.0])
        n[0, :, 0, 1] = torch.tensor([0.0, 0.0, -3.0])
        n[-1, :, -1, -1] = torch.tensor([1.0, 0.0, 0.0])
    if zero:
        n[0, :, 1, 1] = 0.0
    alb = torch.rand(B, C, H, W, generator=g, dtype=F64)
    return n.to(dtype), alb.to(dtype)


def oracle_shade(n, alb, coeffs):
    """albedo/π · Σ A_l L_lm Y_lm(n̂) from the NumPy oracle; zero normals → 0."""
    n, alb, c = n.double().numpy(), alb.double().numpy(), coeffs.double().numpy()
    B, _, H, W = n.shape
    Bl = c.shape[0]
    out = np.zeros((max(B, Bl), alb.shape[1], H, W))
    for b in range(out.shape[0]):
        nb = n[b if B > 1 else 0].reshape(3, -1).T
        cb = c[b if Bl > 1 else 0]
        zero = np.all(nb == 0, axis=1)
        safe = np.where(zero[:, None], 1.0, nb)
        if cb.shape[-1] == 9:
            E = O.irradiance_9(cb, safe)
        else:
            E = O.sh_eval(O.irradiance_sh(cb), safe)
        E[zero] = 0
        out[b] = alb[b if B > 1 else 0] / math.pi * E.T.reshape(-1, H, W)
    return torch.from_numpy(out)


def lighting(Bl=1, C=3, K=9, seed=1, dtype=F64):
    g = torch.Generator().manual_seed(seed)
    c = torch.randn(Bl, C, K, generator=g, dtype=F64)
    c[..., 0] += 3.0
    return c.to(dtype)


# ----------------------------------------------------------------------------- values
@pytest.mark.parametrize("K", [1, 4, 9, 16, 25])
def test_shade_diffuse_matches_oracle(K):
    n, alb = gbuffer_tensors()
    c = lighting(K=K)
    got = shade_diffuse(n, alb, c)
    assert got.shape == (2, 3, 3, 4) and got.dtype == F64
    torch.testing.assert_close(got, oracle_shade(n, alb, c), atol=1e-12, rtol=0)


def test_l_max_truncates_lighting():
    n, alb = gbuffer_tensors()
    c = lighting(K=25)
    torch.testing.assert_close(shade_diffuse(n, alb, c, l_max=2), shade_diffuse(n, alb, c[..., :9]))
    with pytest.raises(ValueError, match="l_max = 5"):
        shade_diffuse(n, alb, c, l_max=5)


def test_fast_reference_and_grad_paths_agree(dtype):
    """The no-grad chunked GEMM kernel, the autograd Horner form and (several chunks)."""
    n, alb = gbuffer_tensors(B=2, H=40, W=50, dtype=dtype)
    c = lighting(Bl=2, dtype=dtype)
    old = S._CHUNK
    try:
        S._CHUNK = 512                       # several chunks, a ragged last one
        fast = shade_diffuse(n, alb, c)
    finally:
        S._CHUNK = old
    ref = shade_diffuse(n, alb, c.clone().requires_grad_()).detach()
    torch.testing.assert_close(fast, ref, atol=10 * TOL[dtype], rtol=0)
    torch.testing.assert_close(fast.double(), oracle_shade(n, alb, c),
                               atol=20 * TOL[dtype], rtol=1e-5 if dtype == torch.float32 else 0)


def test_float32_vs_float64():
    n, alb = gbuffer_tensors(H=8, W=8)
    c = lighting(K=16)
    r64 = shade_diffuse(n, alb, c)
    r32 = shade_diffuse(n.float(), alb.float(), c.float())
    assert r32.dtype == torch.float32
    torch.testing.assert_close(r32.double(), r64, atol=1e-5, rtol=1e-5)


def test_zero_nonunit_and_pole_normals():
    n, alb = gbuffer_tensors()
    c = lighting()
    out = shade_diffuse(n, alb, c)
    assert torch.all(out[0, :, 1, 1] == 0)                           # zero normal = background
    unit = n / n.norm(dim=1, keepdim=True).clamp_min(1e-300)
    torch.testing.assert_close(shade_diffuse(unit, alb, c), out, atol=1e-14, rtol=0)
    assert torch.isfinite(out).all()
    all_zero = shade_diffuse(torch.zeros_like(n), alb, c)
    assert torch.all(all_zero == 0)


def test_hdr_sun_clamp_and_window():
    """Lighting of a sun 10⁵× the sky: the 9-term irradiance rings negative."""
    from tests.test_convolution import sun_sky_latlong
    env = sun_sky_latlong(sun=1e5)
    d, w = O.latlong_directions(64, 128).reshape(-1, 3), O.latlong_solid_angles(64, 128).ravel()
    c = torch.from_numpy(O.project_samples(d, env.reshape(3, -1).T, w, 2))[None]
    nrm = torch.from_numpy(O.fibonacci_sphere(60 * 80).T.reshape(1, 3, 60, 80).copy())
    alb = torch.ones(1, 3, 60, 80, dtype=F64)
    raw = shade_diffuse(nrm, alb, c)
    assert raw.min() < -1e-3 * raw.max()
    clamped = shade_diffuse(nrm, alb, c, clamp=True)
    torch.testing.assert_close(clamped, raw.clamp_min(0), atol=0, rtol=0)
    windowed = shade_diffuse(nrm, alb, c, window="nonnegative")
    assert windowed.min() >= 0
    torch.testing.assert_close(windowed, oracle_shade(nrm, alb, irradiance(c, window="nonnegative")
                                                      / irradiance(c).where(irradiance(c) != 0, 1)
                                                      * c), atol=1e-9 * raw.max(), rtol=0)


# ----------------------------------------------------------------------------- batches
@pytest.mark.parametrize("B,Bl", [(1, 1), (3, 1), (1, 4), (2, 2)])
@pytest.mark.parametrize("K", [9, 16])
def test_batch_broadcasting(B, Bl, K):
    n, alb = gbuffer_tensors(B=B)
    c = lighting(Bl=Bl, K=K)
    out = shade_diffuse(n, alb, c)
    assert out.shape == (max(B, Bl), 3, 3, 4)
    torch.testing.assert_close(out, oracle_shade(n, alb, c), atol=1e-12, rtol=0)
    m = torch.rand(B, 1, 3, 4, generator=torch.Generator().manual_seed(5)) > 0.4
    masked = shade_diffuse(n, alb, c, mask=m)
    torch.testing.assert_close(masked, out * m, atol=1e-12, rtol=0)
    with torch.enable_grad():
        g = shade_diffuse(n, alb, c.clone().requires_grad_(), mask=m)
    torch.testing.assert_close(g.detach(), masked, atol=1e-12, rtol=0)


def test_batch_mismatch_raises():
    n, alb = gbuffer_tensors(B=2)
    with pytest.raises(ValueError, match="does not broadcast"):
        shade_diffuse(n, alb, lighting(Bl=3))


# ----------------------------------------------------------------------------- masks and work
def _count_work(monkeypatch):
    seen = []
    real = S._evaluate

    def spy(n, *args, **kw):
        seen.append(n.shape[0] * n.shape[-1])
        return real(n, *args, **kw)

    monkeypatch.setattr(S, "_evaluate", spy)
    return seen


def test_masked_pixels_are_not_evaluated(monkeypatch):
    n, alb = gbuffer_tensors(B=2, H=10, W=12)
    c = lighting()
    mask = torch.zeros(2, 1, 10, 12, dtype=torch.bool)
    mask[0, :, 2:5, 3:9] = True                          # 18 pixels in image 0, none in 1
    shader = DeferredShader()
    gb = GBuffer(normal=n, albedo=alb, mask=mask)
    plan = shader.plan(gb)
    assert isinstance(plan, ShadingPlan)
    assert (plan.pixels_total, plan.pixels_shaded, plan.dense) == (240, 18, False)
    assert plan.index[0].numel() == 18 and plan.runs[0] == ()      # one partly covered tile
    assert plan.index[1] is None and plan.runs[1] == ()              # nothing to do
    assert "pixels_shaded=18/240" in repr(plan)
    seen = _count_work(monkeypatch)
    out = shader(gb, c, plan)
    assert sum(seen) == 18                              # exactly the covered pixels
    torch.testing.assert_close(out, oracle_shade(n, alb, c) * mask, atol=1e-12, rtol=0)


@pytest.mark.parametrize("grad", [False, True])
def test_tiled_plan_runs_and_gathers(monkeypatch, grad):
    """Full tiles are shaded in place, partly covered ones gathered, empty ones skipped."""
    monkeypatch.setattr(SP, "_TILE", 16)
    n, alb = gbuffer_tensors(B=2, H=12, W=10, zero=False)
    c = lighting(Bl=2)
    mask = torch.zeros(2, 1, 12, 10, dtype=torch.bool)
    mask[0, :, 2:9] = True                                # rows 2–8: pixels 20–89
    mask[0, :, 10, 3] = True
    mask[1] = torch.rand(1, 12, 10, generator=torch.Generator().manual_seed(4)) > 0.5
    plan = DeferredShader().plan(GBuffer(normal=n, albedo=alb, mask=mask))
    assert plan.runs[0] == ((32, 80),)                    # tiles 2–4 are full
    assert plan.index[0].tolist() == list(range(20, 32)) + list(range(80, 90)) + [103]
    assert plan.pixels_shaded == int(mask.sum())
    seen = _count_work(monkeypatch)
    cc = c.clone().requires_grad_(grad)
    with torch.set_grad_enabled(grad):
        out = DeferredShader()(GBuffer(normal=n, albedo=alb, mask=mask), cc, plan)
    assert sum(seen) == int(mask.sum())
    torch.testing.assert_close(out.detach(), oracle_shade(n, alb, c) * mask, atol=1e-12, rtol=0)


def test_all_zero_and_all_one_masks(monkeypatch):
    n, alb = gbuffer_tensors(B=2, H=5, W=6)
    c = lighting()
    seen = _count_work(monkeypatch)
    none = shade_diffuse(n, alb, c, mask=torch.zeros(2, 1, 5, 6, dtype=torch.bool))
    assert seen == [] and torch.all(none == 0) and none.shape == (2, 3, 5, 6)
    full_mask = torch.ones(2, 1, 5, 6, dtype=torch.bool)
    plan = DeferredShader().plan(GBuffer(normal=n, albedo=alb, mask=full_mask))
    assert plan.dense and plan.pixels_shaded == 60
    full = shade_diffuse(n, alb, c, mask=full_mask)
    assert sum(seen) == 60
    torch.testing.assert_close(full, shade_diffuse(n, alb, c), atol=0, rtol=0)


def test_empty_batch():
    n, alb = gbuffer_tensors(B=1)
    out = shade_diffuse(n[:0], alb[:0], lighting(Bl=1))
    assert out.shape == (0, 3, 3, 4)


# ----------------------------------------------------------------------------- autograd
@pytest.mark.parametrize("K", [9, 16])
def test_shade_diffuse_gradcheck(K):
    """w.r.t. lighting, albedo, normals (normals exactly at the poles, with and without a mask).

    A zero normal is a discontinuity (background ↔ surface), so it is checked apart: its
    gradient is finite and zero."""
    n, alb = gbuffer_tensors(B=2, H=3, W=4, zero=False)
    c = lighting(Bl=2, K=K)
    mask = torch.ones(2, 1, 3, 4, dtype=torch.bool)
    mask[1, :, 2, 1:3] = False
    for m in (None, mask):
        args = (n.clone().requires_grad_(), alb.clone().requires_grad_(),
                c.clone().requires_grad_())

        def f(a, b, k, m=m):
            return shade_diffuse(a, b, k, mask=m)

        assert torch.autograd.gradcheck(f, args)
        assert torch.autograd.gradgradcheck(f, args)
    nz, _ = gbuffer_tensors(B=2, H=3, W=4, zero=True)
    nz.requires_grad_()
    shade_diffuse(nz, alb, c).sum().backward()
    assert torch.isfinite(nz.grad).all() and torch.all(nz.grad[0, :, 1, 1] == 0)


def test_clamp_gradcheck_and_broadcast_grad():
    n, alb = gbuffer_tensors(B=1, zero=False)
    c = lighting(Bl=3)
    c[1, :, 0] = -3.0                                    # negative irradiance somewhere
    args = (n.requires_grad_(), alb.requires_grad_(), c.requires_grad_())
    assert torch.autograd.gradcheck(lambda a, b, k: shade_diffuse(a, b, k, clamp=True), args)


def test_deferred_shader_gradcheck_and_matches_function():
    n, alb = gbuffer_tensors(B=2, zero=False)
    c = lighting(Bl=1, K=9)
    shader = DeferredShader(clamp=True)
    mask = torch.rand(2, 1, 3, 4, generator=torch.Generator().manual_seed(2)) > 0.3

    def f(a, b, k):
        return shader(GBuffer(normal=a, albedo=b, mask=mask), k)

    args = (n.clone().requires_grad_(), alb.clone().requires_grad_(), c.clone().requires_grad_())
    assert torch.autograd.gradcheck(f, args)
    torch.testing.assert_close(f(n, alb, c), shade_diffuse(n, alb, c, mask=mask, clamp=True),
                               atol=0, rtol=0)


# ----------------------------------------------------------------------------- module, plan
def test_deferred_shader_module_options_and_repr():
    n, alb = gbuffer_tensors()
    c = lighting(K=25)
    w = torch.tensor([1.0, 0.9, 0.5])
    shader = DeferredShader(l_max=2, window=w)
    assert "l_max=2" in repr(shader) and "window=tensor" in repr(shader)
    assert "window" not in shader.state_dict()
    out = shader(GBuffer(normal=n, albedo=alb), c)
    torch.testing.assert_close(out, shade_diffuse(n, alb, c, l_max=2, window=w), atol=0, rtol=0)
    plan = shader.plan(GBuffer(normal=n, albedo=alb))
    torch.testing.assert_close(shader(GBuffer(normal=n, albedo=alb), c, plan), out)
    with pytest.raises(ValueError, match="plan is for"):
        shader(GBuffer(normal=n[:1], albedo=alb[:1]), c, plan)
    with pytest.raises(TypeError, match="BRDF or BRDFTexture"):
        DeferredShader(brdf="ggx")
    with pytest.raises(ValueError, match="nonnegative"):
        DeferredShader(window="hann")
    with pytest.raises(ValueError, match="eager"):
        DeferredShader(backend="cuda")


def test_gbuffer_without_albedo_has_no_diffuse_term(monkeypatch):
    n, _ = gbuffer_tensors()
    shader = DeferredShader()
    gb = GBuffer(normal=n)
    plan = shader.plan(gb)
    assert plan.terms == () and plan.pixels_shaded == 0
    seen = _count_work(monkeypatch)
    out = shader(gb, lighting(Bl=1))
    assert seen == [] and out.shape == (2, 3, 3, 4) and torch.all(out == 0)
    with pytest.raises(ValueError, match="needs GBuffer.normal"):
        shader.plan(GBuffer(albedo=torch.rand(1, 3, 2, 2)))


def test_compile_backend_matches_eager():
    n, alb = gbuffer_tensors(B=1, H=16, W=16, dtype=torch.float32)
    c = lighting(Bl=2, dtype=torch.float32)
    try:
        got = shade_diffuse(n, alb, c, backend="compile")
    except Exception as e:  # noqa: BLE001 - no working compiler toolchain here
        pytest.skip(f"torch.compile unavailable: {type(e).__name__}: {e}")
    torch.testing.assert_close(got, shade_diffuse(n, alb, c), atol=1e-5, rtol=1e-5)


# ----------------------------------------------------------------------------- bad input
def test_bad_input():
    n, alb = gbuffer_tensors()
    c = lighting()
    with pytest.raises(ValueError, match="share"):
        GBuffer(normal=n, albedo=alb[:, :, :2])
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
        GBuffer(normal=n[:, :2])
    with pytest.raises(ValueError, match="bool"):
        GBuffer(normal=n, albedo=alb, mask=torch.ones(2, 1, 3, 4))
    with pytest.raises(TypeError, match="Tensor"):
        GBuffer(normal=n.numpy())
    with pytest.raises(ValueError, match="K = 8"):
        shade_diffuse(n, alb, torch.randn(1, 3, 8, dtype=F64))
    with pytest.raises(ValueError, match="C = 4 channels"):
        shade_diffuse(n, alb, lighting(C=4))
    with pytest.raises(ValueError, match=r"\(B or 1, C, K\)"):
        shade_diffuse(n, alb, c[0])
    with pytest.raises(TypeError, match="dtype"):
        shade_diffuse(n, alb, c.float())
    with pytest.raises(ValueError, match="share B, H and W"):
        shade_diffuse(n, alb[:1], c)
    with pytest.raises(ValueError, match="normals must have shape"):
        shade_diffuse(n[:, :2], alb, c)
    with pytest.raises(ValueError, match="backend must be one of"):
        shade_diffuse(n, alb, c, backend="numba")


# ----------------------------------------------------------------------------- depth
def test_normals_from_depth_plane_sign_and_frame():
    """A plane n·P = d seen by a pinhole camera: kornia's normal flipped to face the camera."""
    H, W = 24, 32
    K = torch.tensor([[[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]]], dtype=F64)
    nrm = torch.tensor([0.3, -0.2, -1.0], dtype=F64)
    nrm = nrm / nrm.norm()                               # facing the camera: n·(0,0,1) < 0
    v, u = torch.meshgrid(torch.arange(H, dtype=F64), torch.arange(W, dtype=F64), indexing="ij")
    ray = torch.stack([(u - 16) / 30, (v - 12) / 30, torch.ones_like(u)])
    depth = (-2.0 / (nrm[:, None, None] * ray).sum(0))[None, None]   # n·P = −2
    got = normals_from_depth(depth, K)
    inner = got[0, :, 3:-3, 3:-3].reshape(3, -1)
    torch.testing.assert_close(inner, nrm[:, None].expand_as(inner), atol=1e-9, rtol=0)
    # frame change: camera (x right, y down, z forward) → a z-up world where the camera looks
    # along +y: camera x → world x, camera y (down) → world −z, camera z → world +y
    R = torch.tensor([[[1.0, 0, 0], [0, 0, 1], [0, -1, 0]]], dtype=F64)
    world = normals_from_depth(depth, K, R)
    torch.testing.assert_close(world[0, :, 5, 5], R[0] @ nrm, atol=1e-9, rtol=0)
    gb = GBuffer.from_depth(depth, K, R, albedo=torch.ones(1, 3, H, W, dtype=F64))
    torch.testing.assert_close(gb.normal, world)
    with pytest.raises(ValueError, match=r"\(1, 3, 3\)"):
        normals_from_depth(depth, K[0])


# ----------------------------------------------------------------------------- issue 11
@pytest.mark.parametrize("scale", [3e19, 1e30, 1e-20, 1e-30, 1e-39])
@pytest.mark.parametrize("K", [9, 16])
def test_normals_of_any_finite_length_shade_as_unit_ones(scale, K):
    """float32 normals of length 2e19+ (x² overflows) or 1e-19- (x² underflows, 1e-39 is
    subnormal) shade as their unit normals, in the no-grad kernel and the autograd path."""
    n, alb = gbuffer_tensors(H=4, W=5, dtype=torch.float32, zero=False)
    c = lighting(K=K, dtype=torch.float32)
    unit = n / n.norm(dim=1, keepdim=True)
    ref = shade_diffuse(unit, alb, c)
    big = unit * scale
    assert (big.abs().amax(1) > 0).all()
    with torch.no_grad():
        fast = shade_diffuse(big, alb, c)
    grad = shade_diffuse(big.clone().requires_grad_(), alb, c).detach()
    # a subnormal normal keeps few bits of its direction: compare with what it holds
    held = shade_diffuse((big.double() / scale).float(), alb, c) if scale < 1e-37 else ref
    for out in (fast, grad):
        torch.testing.assert_close(out, held, atol=2e-6, rtol=2e-6)


@pytest.mark.parametrize("shape", [(1, 3, 0, 4), (2, 3, 4, 0), (0, 3, 4, 4)])
def test_empty_gbuffers_give_empty_images(shape):
    """Empty in, empty out, with or without a mask, with autograd, through shade_diffuse
    and the DeferredShader's diffuse and glossy terms (SH coefficients or an Environment)."""
    import torch_sh
    from torch_sh.brdf import GGX, Phong

    B, _, H, W = shape
    z = torch.zeros(shape, dtype=F64, requires_grad=True)
    env = torch_sh.Environment(torch_sh.scenes.procedural_sky(16, 32, F64))
    for mask in (None, torch.zeros(B, 1, H, W, dtype=torch.bool)):
        for K in (9, 16):
            out = shade_diffuse(z, z, lighting(K=K), mask)
            assert out.shape == (B, 3, H, W)
            out.sum().backward()
        gb = GBuffer(normal=z, albedo=z, specular=z + 1, view=z + 1, mask=mask,
                     roughness=z[:, :1] + 0.3)
        for brdf in (None, GGX(0.3, 1.0), Phong(20.0)):
            for light in (lighting(), env):
                out = DeferredShader(brdf=brdf, texture_l_max=4, texture_resolution=8)(gb, light)
                assert out.shape == (B, 3, H, W)
                out.sum().backward()


def test_bad_input_gets_our_errors():
    """Broadcast mismatches, wrongly shaped camera origins, a non-plan ``plan`` and a
    non-integer texture resolution: TypeError/ValueError saying what was expected."""
    import torch_sh
    from torch_sh.brdf import Phong

    with pytest.raises(ValueError, match=r"coeffs .*\(4, 3, 9\).* dirs .*\(5, 3\).*broadcast"):
        torch_sh.sh_eval(torch.rand(4, 3, 9), torch.rand(5, 3))
    n, alb = gbuffer_tensors(B=2)
    gb = GBuffer(normal=n, albedo=alb, specular=alb, position=n)
    for origin in ([1.0, 2.0], torch.zeros(3, 3, dtype=F64), torch.zeros(2, 3, 1, dtype=F64)):
        with pytest.raises(ValueError, match=r"camera_origin must have shape \(3,\) or \(B, 3\)"):
            DeferredShader(brdf=Phong(20.0), camera_origin=origin)(gb, lighting())
    with pytest.raises(TypeError, match="camera_origin must be"):
        DeferredShader(brdf=Phong(20.0), camera_origin="origin")
    ok = DeferredShader(brdf=Phong(20.0), camera_origin=torch.zeros(2, 3, dtype=F64))
    assert ok(gb, lighting()).shape == (2, 3, 3, 4)
    with pytest.raises(TypeError, match=r"plan must be a ShadingPlan \(from shader.plan"):
        DeferredShader()(gb, lighting(), plan="x")
    with pytest.raises(TypeError, match="gbuffer must be a GBuffer"):
        DeferredShader()({"normal": n}, lighting(), plan=DeferredShader().plan(gb))
    for bad in (2.7, True, "32", 1, 0):
        with pytest.raises((TypeError, ValueError), match="texture_resolution must be an int"):
            DeferredShader(texture_resolution=bad)


@pytest.mark.parametrize("half", [torch.float16, torch.bfloat16])
def test_half_precision_shading_is_computed_in_float32(half):
    """Dtype policy: float16/bfloat16 G-buffers and lighting are shaded in float32 and
    returned in their dtype (shade_diffuse, masked, with autograd; the shader's diffuse and
    glossy terms under SH coefficients and an Environment)."""
    import torch_sh
    from torch_sh.brdf import GGX

    n, alb = gbuffer_tensors(B=1, H=4, W=5)
    n, alb, c = n.to(half), alb.to(half), lighting(K=16).to(half)
    mask = torch.rand(1, 1, 4, 5, generator=torch.Generator().manual_seed(3)) > 0.3
    f32 = (n.float(), alb.float(), c.float())
    for m in (None, mask):
        out = shade_diffuse(n, alb, c, m)
        assert out.dtype == half and torch.equal(out, shade_diffuse(*f32, m).to(half))
    x = n.clone().requires_grad_()
    shade_diffuse(x, alb, c).sum().backward()
    assert x.grad.dtype == half and torch.isfinite(x.grad).all()
    view = torch.nn.functional.normalize(n.float() + 2 * n.float().abs(), dim=1)
    gb = GBuffer(normal=n, albedo=alb, mask=mask, specular=alb, view=view.to(half))
    gb32 = GBuffer(normal=f32[0], albedo=f32[1], mask=mask, specular=f32[1],
                   view=view.to(half).float())
    sky = torch_sh.scenes.procedural_sky(16, 32).to(half)
    for light, light32 in ((c, f32[2]), (torch_sh.Environment(sky),
                                         torch_sh.Environment(sky.float()))):
        shader = DeferredShader(brdf=GGX(0.4, 1.0), texture_l_max=4, texture_resolution=8,
                                tolerance=0.5)
        out = shader(gb, light)
        assert out.dtype == half
        torch.testing.assert_close(out, shader(gb32, light32).to(half), rtol=0, atol=0)


def test_shading_dtype_mismatch_names_both():
    import torch_sh

    n, alb = gbuffer_tensors()
    c = lighting()
    with pytest.raises(TypeError, match=r"normals and albedo must share one dtype, got "
                                        r"torch.float64 and torch.float32"):
        shade_diffuse(n, alb.float(), c)
    with pytest.raises(TypeError, match=r"normals and lighting must share one dtype"):
        shade_diffuse(n, alb, c.half())
    with pytest.raises(TypeError, match="float16, bfloat16, float32 or float64"):
        shade_diffuse(n, alb, c.long())
    with pytest.raises(TypeError, match=r"GBuffer.normal and GBuffer.albedo must share one "
                                        r"dtype, got torch.float64 and torch.float32"):
        DeferredShader()(GBuffer(normal=n, albedo=alb.float()), c)
    env = torch_sh.Environment(torch_sh.scenes.procedural_sky(16, 32))
    for light in (c.float(), env):
        with pytest.raises(TypeError, match=r"GBuffer.normal and lighting must share one dtype, "
                                            r"got torch.float64 and torch.float32"):
            DeferredShader()(GBuffer(normal=n, albedo=alb), light)


# ----------------------------------------------------------------------------- issue 22
@pytest.mark.parametrize("half", [torch.float16, torch.bfloat16])
def test_half_environment_follows_changes_of_its_map(half):
    """Issue 22 item 5: the float32 twin of a half Environment was made once and kept, so
    the render ignored in-place changes of the map: SGD steps on a half map left the loss
    unchanged (0.028598 for 5 steps) and ``img *= 2`` under no_grad the image. Now every
    render equals that of a fresh Environment of the map as it is (diffuse and glossy
    terms), through an optimiser's steps and in-place edits."""
    import torch_sh
    from torch_sh.brdf import GGX

    s = torch_sh.scenes.sphere_scene(6, 8)
    gb = GBuffer(**{k: s[k] for k in ("normal", "albedo", "mask", "view", "specular")}).to(half)
    img = torch_sh.scenes.procedural_sky(8, 16).to(half).requires_grad_()
    env = torch_sh.Environment(img)
    shader = DeferredShader(brdf=GGX(0.5, 1.0), texture_l_max=4, texture_resolution=4,
                            tolerance=0.5)
    plan = shader.plan(gb, env)

    def fresh():
        with torch.no_grad():
            return shader(gb, torch_sh.Environment(img.detach().clone()), plan=plan)

    opt = torch.optim.SGD([img], lr=50.0)
    losses = []
    for _ in range(3):
        out = shader(gb, env, plan=plan)
        torch.testing.assert_close(out.detach(), fresh(), rtol=0, atol=0)
        loss = out.float().square().mean()
        losses.append(float(loss.detach()))
        opt.zero_grad()
        loss.backward()
        opt.step()
        with torch.no_grad():
            img.clamp_(min=0)
    assert losses[0] > losses[1] > losses[2], losses
    with torch.no_grad():
        before = shader(gb, env, plan=plan)
        img.mul_(2)
        after = shader(gb, env, plan=plan)
        torch.testing.assert_close(after, fresh(), rtol=0, atol=0)
        assert not torch.equal(after, before)
        env.image = img.detach() / 2                                  # another tensor
        ref = shader(gb, torch_sh.Environment(img.detach() / 2), plan=plan)
        torch.testing.assert_close(shader(gb, env, plan=plan), ref, rtol=0, atol=0)


def _glossy_scene(fields=("normal", "albedo", "mask", "view", "specular"), **extra):
    import torch_sh

    s = torch_sh.scenes.sphere_scene(6, 8, dtype=F64)
    return GBuffer(**{k: s[k] for k in fields}, **extra), s


def test_a_plan_serves_the_lightings_that_can_run_it():
    """Issue 22 item 15: a plan made under an Environment and reused with SH coefficients
    raised ``AttributeError: 'Tensor' object has no attribute 'chain'`` (prefiltered
    methods), and an SH plan under coefficients of a lower order than its own shaded a
    truncated lobe silently. Now a plan serves every lighting that can run its methods
    (an SH plan made under an Environment shades coefficients exactly as the Environment's
    own SH), and the others are one-line ValueErrors."""
    import torch_sh
    from torch_sh.brdf import GGX
    from torch_sh.shading.plan import MaterialPlan

    g, _ = _glossy_scene(("normal", "mask", "view", "specular"))
    env = torch_sh.Environment(torch_sh.scenes.procedural_sky(16, 32, dtype=F64))
    shader = DeferredShader(brdf=GGX(0.3, 1.0), texture_l_max=4, texture_resolution=4)
    base = shader.plan(g)

    def forced(mp):
        return replace(base, specular=replace(base.specular, methods={None: mp}))

    sh4 = forced(MaterialPlan(None, "sh", 4))
    torch.testing.assert_close(shader(g, env.sh(4), plan=sh4), shader(g, env, plan=sh4),
                               rtol=0, atol=1e-13)
    assert shader(g, env.sh(6), plan=sh4).shape == (1, 3, 6, 8)
    with pytest.raises(ValueError, match=r"SH to l = 4; the lighting coefficients hold l = 2"):
        shader(g, env.sh(2), plan=sh4)
    for mp in (MaterialPlan(None, "split_sum"), MaterialPlan(None, "fis", samples=4)):
        assert shader(g, env, plan=forced(mp)).shape == (1, 3, 6, 8)
        with pytest.raises(ValueError, match=r"needs a torch_sh.Environment, not SH coeff"):
            shader(g, env.sh(4), plan=forced(mp))
    assert shader(g, env.sh(2), plan=base).shape == (1, 3, 6, 8)  # methods planned per call


def test_a_lighting_that_cannot_shade_the_gbuffer_is_one_line():
    """Issue 22 item 15: under an Environment, a batch that does not broadcast, an albedo
    of another channel count and a 2-channel specular raised raw RuntimeErrors (shape
    '[1, 2, 6, 8]' is invalid..., the expanded size...), from plan() and forward()."""
    import torch_sh
    from torch_sh.brdf import GGX

    g, s = _glossy_scene()
    sky = torch_sh.scenes.procedural_sky(16, 32, dtype=F64)
    two = GBuffer(**{k: torch.cat([s[k]] * 2) for k in ("normal", "albedo", "mask", "view",
                                                         "specular")})
    cases = [(two, torch_sh.Environment(torch.stack([sky] * 3)), r"batch 3, the G-buffer 2"),
             (replace(g, albedo=s["albedo"][:, :2]), None, r"albedo has 2 channels, .* 3"),
             (replace(g, specular=s["albedo"][:, :2]), None, r"specular must have 1 or 3 ch")]
    for gb, env, match in cases:
        env = env or torch_sh.Environment(sky)
        for light in (env, env.sh(2)):
            for brdf in (GGX(0.3, 1.0), None):
                if brdf is None and "specular" in match:
                    continue
                shader = DeferredShader(brdf=brdf, texture_l_max=4, texture_resolution=4)
                with pytest.raises(ValueError, match=match):
                    shader(gb, light)
                with pytest.raises(ValueError, match=match):
                    shader.plan(gb, light)
    with pytest.raises(ValueError, match=r"lighting must be a torch_sh.Environment or SH"):
        DeferredShader().plan(g, torch.zeros(3, 9, dtype=F64))
    # a diffuse-only shader does not read the specular field
    assert DeferredShader()(replace(g, specular=s["albedo"][:, :2]), sky.new_zeros(1, 3, 9)
                            ).shape == (1, 3, 6, 8)


def test_a_stale_plan_is_refused_on_both_paths():
    """Issue 22 item 15: after the mask was changed in place, SH lighting shaded the
    plan's stale mask (21 masked pixels lit) while the Environment path re-read it (its
    glossy term stale). The plan holds the mask it was made for: a G-buffer whose mask
    differs is refused under both lightings; an equal mask in another tensor, or an
    all-True mask for a plan made without one, is served."""
    import torch_sh
    from torch_sh.brdf import GGX

    g, s = _glossy_scene(("normal", "albedo", "view", "specular"), mask=None)
    g.mask = s["mask"].clone()
    env = torch_sh.Environment(torch_sh.scenes.procedural_sky(16, 32, dtype=F64))
    shader = DeferredShader(brdf=GGX(0.3, 1.0), texture_l_max=4, texture_resolution=4,
                            tolerance=0.5)
    for light in (env, env.sh(4)):
        plan = shader.plan(g, light)
        ref = shader(g, light, plan=plan)
        same = replace(g, mask=s["mask"].clone())
        torch.testing.assert_close(shader(same, light, plan=plan), ref, rtol=0, atol=0)
        g.mask[0, 0, 2, 3] = not bool(g.mask[0, 0, 2, 3])
        with pytest.raises(ValueError, match=r"plan was made for another mask \(1 pixels"):
            shader(g, light, plan=plan)
        g.mask[0, 0, 2, 3] = not bool(g.mask[0, 0, 2, 3])
        unmasked = replace(g, mask=None)
        plan = shader.plan(unmasked, light)
        full = replace(g, mask=torch.ones_like(g.mask))
        torch.testing.assert_close(shader(full, light, plan=plan),
                                   shader(unmasked, light, plan=plan), rtol=0, atol=0)
        with pytest.raises(ValueError, match=r"another mask \(16 pixels differ"):
            shader(g, light, plan=plan)


def test_a_nan_roughness_renders_nan_there_on_every_method():
    """Found attacking issue 22: one NaN in GBuffer.roughness made the whole frame a
    ValueError from the SH path ("roughness must lie in the texture's range [0.05, 1], got
    values in [nan, nan]", though out-of-range values are clamped), while the prefiltered
    paths rendered NaN there. Now every method renders NaN at that pixel (NaN in, NaN out,
    as for normals) and the other pixels as without it."""
    import torch_sh
    from torch_sh.brdf import GGX
    from torch_sh.shading.plan import MaterialPlan

    s = torch_sh.scenes.sphere_scene(6, 8, dtype=F64)
    rough = torch.full_like(s["mask"], 0.3, dtype=F64)
    g = GBuffer(**{k: s[k] for k in ("normal", "mask", "view", "specular")}, roughness=rough)
    pix = g.specular[0, 0].nonzero()[0].tolist()
    bad = replace(g, roughness=rough.clone())
    bad.roughness[0, 0, pix[0], pix[1]] = float("nan")
    env = torch_sh.Environment(torch_sh.scenes.procedural_sky(16, 32, dtype=F64))
    shader = DeferredShader(brdf=GGX(0.3, 1.0), texture_l_max=4, texture_resolution=4)
    base = shader.plan(g)
    for mp, light in ((MaterialPlan(None, "sh", 4), env.sh(4)), (MaterialPlan(None, "sh", 4), env),
                      (MaterialPlan(None, "split_sum"), env),
                      (MaterialPlan(None, "fis", samples=4), env)):
        plan = replace(base, specular=replace(base.specular, methods={None: mp}))
        clean, out = shader(g, light, plan=plan), shader(bad, light, plan=plan)
        assert torch.isnan(out[0, :, pix[0], pix[1]]).all(), mp
        out[0, :, pix[0], pix[1]] = clean[0, :, pix[0], pix[1]]
        torch.testing.assert_close(out, clean, rtol=0, atol=0)


def test_material_ids_must_be_integers_where_they_are_read():
    """Found attacking issue 22: GBuffer.material was rounded silently: NaN matched no
    material (those pixels lost their glossy term), 2.4 became material 2, 1e30 an
    overflowed int64. As torch_sh.data reads ID passes, a float id at a glossy pixel must
    be an integer to 1e-3; elsewhere (masked, no specular) it is not read."""
    import torch_sh
    from torch_sh.brdf import GGX

    s = torch_sh.scenes.sphere_scene(6, 8, dtype=F64)
    mat = torch.full_like(s["mask"], 2, dtype=F64)
    g = GBuffer(**{k: s[k] for k in ("normal", "mask", "view", "specular")}, material=mat)
    shader = DeferredShader(brdf={2: GGX(0.3, 1.0)}, texture_l_max=4, texture_resolution=4)
    ref = shader.plan(g).specular
    assert ref.pixels == int((s["specular"][0, 0] != 0).sum()) > 0
    pix = s["specular"][0, 0].nonzero()[0].tolist()
    for bad in (math.nan, 2.4, 1e30, math.inf):
        m = mat.clone()
        m[0, 0, pix[0], pix[1]] = bad
        with pytest.raises(ValueError, match=r"GBuffer.material must hold integer ids, got 1 "
                                             r"glossy pixels with others, such as \["):
            shader.plan(replace(g, material=m))
    m = mat.clone()
    m[~(s["specular"][:, :1] != 0)] = math.nan                        # where nothing reads it
    m[0, 0, pix[0], pix[1]] = 2 + 1e-4
    assert shader.plan(replace(g, material=m)).specular.pixels == ref.pixels
    assert shader.plan(replace(g, material=mat.long())).specular.pixels == ref.pixels


def test_a_brdf_dict_mixing_none_and_ids_is_refused():
    """Found attacking issue 22: brdf={None: ..., 2: ...} (None meaning every pixel) raised
    UnboundLocalError ('mat') on the first glossy G-buffer."""
    from torch_sh.brdf import GGX

    with pytest.raises(ValueError, match=r"None \(every pixel\) cannot be mixed with ids, got "
                                         r"keys \[None, 2\]"):
        DeferredShader(brdf={None: GGX(0.3), 2: GGX(0.5)})
    assert DeferredShader(brdf={None: GGX(0.3)})._brdfs.keys() == {None}


def test_glossy_terms_under_sh_coefficients_of_order_0_and_1():
    """Found attacking issue 22: lighting coefficients of order 0 or 1 (K = 1, 4), or a
    shader l_max / texture_l_max below 2, left the planner no SH candidate (its orders
    start at 2): 'min() arg is an empty sequence'. The order held is now the candidate, and
    the render equals that under the same coefficients padded with zeros to order 2."""
    import torch_sh
    from torch_sh.brdf import GGX, Phong

    g, _ = _glossy_scene()
    env = torch_sh.Environment(torch_sh.scenes.procedural_sky(16, 32, dtype=F64))
    for brdf in (GGX(0.3, 1.0), Phong(20.0)):
        for L in (0, 1):
            c = env.sh(L)
            padded = torch.nn.functional.pad(c, (0, 9 - c.shape[-1]))
            shader = DeferredShader(brdf=brdf, texture_l_max=4, texture_resolution=4)
            out = shader(g, c)
            assert shader.plan(g, c).specular.methods[None].l_max == L
            torch.testing.assert_close(out, DeferredShader(
                brdf=brdf, l_max=L, texture_l_max=4, texture_resolution=4)(g, padded),
                rtol=0, atol=1e-12)
            for kw in (dict(l_max=L), dict(texture_l_max=L)):
                s2 = DeferredShader(brdf=brdf, texture_resolution=4, **({"texture_l_max": 4}
                                                                        | kw))
                assert torch.isfinite(s2(g, env.sh(4))).all() and torch.isfinite(s2(g, env)).all()
