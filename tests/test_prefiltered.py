"""The prefiltered specular path, the accuracy planner, and pictures that stay right.

References are the independent NumPy oracle (tests/oracle/envmap_numpy.py): exact
integration of the bilinear environment × BRDF × cos, the DFG by adaptive quadrature.
"""

import warnings

import numpy as np
import pytest
import torch

import torch_sh
from torch_sh.brdf import GGX, BlinnPhong, Phong
from torch_sh.shading.plan import mean_relative_error
from torch_sh.shading.prefiltered import dfg_lookup, shade_prefiltered

from .oracle import envmap_numpy as oracle
from .oracle import sh_numpy as np_brdf

F64 = torch.float64
BRDFS = ([("ggx", r) for r in (0.05, 0.1, 0.2, 0.3, 0.5, 1.0)]
         + [("blinn", s) for s in (2, 20, 200, 2000)] + [("phong", s) for s in (2, 20, 200, 2000)])


def _pair(kind, p):
    if kind == "ggx":
        return GGX(p, 1.0), np_brdf.ggx(p, 1.0)
    if kind == "blinn":
        return BlinnPhong(p), np_brdf.blinn_phong(p)
    return Phong(p), np_brdf.phong(p)


def _sky(H=32):
    return torch_sh.scenes.procedural_sky(H, 2 * H, F64)


def _sphere_gbuffer(n=16, view=(1.0, 0.0, 0.0)):
    """The oracle's head-on sphere as a G-buffer ``(1, C, n, n)`` (specular 1 = F0 1)."""
    nrm, v = oracle.sphere_scene_headon(n, view)
    c = (np.arange(n) + 0.5) * (2.0 / n) - 1.0
    inside = (c[None, :] ** 2 + c[::-1, None] ** 2) < 1.0
    normal = torch.zeros(1, 3, n, n, dtype=F64)
    normal[0, :, torch.from_numpy(inside)] = torch.from_numpy(nrm).T
    mask = torch.from_numpy(inside)[None, None]
    gb = torch_sh.GBuffer(normal=normal, mask=mask, specular=mask.to(F64).expand(1, 3, n, n),
                          view=torch.tensor(view, dtype=F64).reshape(1, 3, 1, 1).expand(1, 3, n, n))
    return gb, nrm, v, mask[0, 0]


# ----------------------------------------------------------------------------- DFG
@pytest.mark.parametrize("kind,p", [("ggx", 0.1), ("ggx", 0.5), ("blinn", 200), ("phong", 20)])
def test_dfg_matches_numerical_integration(kind, p):
    brdf, _ = _pair(kind, p)
    cos_o = torch.tensor([1.0, 0.8, 0.5, 0.2, 0.05], dtype=F64)
    got = dfg_lookup(brdf, cos_o).numpy()
    if kind == "ggx":
        ref = oracle.ggx_dfg(p, cos_o.numpy())
    else:
        ref = oracle.directional_albedo(_pair(kind, p)[1], cos_o.numpy())[:, None]
    np.testing.assert_allclose(got, ref, rtol=2e-2, atol=2e-4)


# ----------------------------------------------------------------------------- exactness
@pytest.mark.parametrize("samples,lights", [(0, False), (1, False), (16, False), (16, True)])
@pytest.mark.parametrize("kind,p", [("ggx", 0.3), ("blinn", 20), ("phong", 200)])
def test_constant_map_gives_the_directional_albedo(samples, lights, kind, p):
    brdf, _ = _pair(kind, p)
    env = torch_sh.Environment(torch.full((3, 16, 32), 2.0, dtype=F64))
    g = torch.Generator().manual_seed(0)
    n = torch.nn.functional.normalize(torch.randn(40, 3, generator=g, dtype=F64), dim=-1)
    v = torch.nn.functional.normalize(n + 0.7 * torch.randn(40, 3, generator=g, dtype=F64), dim=-1)
    v = torch.where(((n * v).sum(-1, keepdim=True) > 0.05), v, n)
    out = shade_prefiltered(env, brdf, n, v, torch.ones(40, 3, dtype=F64), None, samples,
                            lights=lights)[0]
    albedo = dfg_lookup(brdf, (n * v).sum(-1)).sum(-1)
    torch.testing.assert_close(out, 2 * albedo[:, None].expand(-1, 3), rtol=1e-6, atol=1e-8)


def test_view_below_the_surface_is_clamped_to_the_horizon():
    env = torch_sh.Environment(_sky(16) + 0.05)
    n = torch.tensor([[0.0, 0.0, 1.0]], dtype=F64).expand(2, 3)
    v = torch.tensor([[1.0, 0.0, -0.3], [1.0, 0.0, -1e-3]], dtype=F64)  # both below
    for k, lights in ((0, False), (16, False), (16, True)):
        out = shade_prefiltered(env, GGX(0.3, 1.0), n, v, torch.ones(2, 3, dtype=F64), None,
                                k, lights=lights)
        assert bool(torch.isfinite(out).all()) and float(out.min()) >= 0
        torch.testing.assert_close(out[:, 0], out[:, 1])  # both read the horizon view


# ----------------------------------------------------------------------------- gradients
@pytest.mark.parametrize("samples,lights", [(0, False), (8, False), (8, True)])
def test_gradcheck_normal_view_specular_roughness(samples, lights):
    env = torch_sh.Environment(_sky(16) + 0.05)
    g = torch.Generator().manual_seed(1)
    n = torch.nn.functional.normalize(torch.randn(3, 3, generator=g, dtype=F64), dim=-1)
    # a generic pair, n = v at the pole (a top-down camera on a floor), n = v off the pole
    n = torch.cat([n[:1], torch.tensor([[0.0, 0.0, 1.0], [0.3, -0.5, 0.8]], dtype=F64)])
    n = torch.nn.functional.normalize(n, dim=-1)
    v = torch.cat([torch.nn.functional.normalize(n[:1] + torch.tensor([[0.3, 0.2, 0.1]],
                                                                     dtype=F64), dim=-1), n[1:]])
    n, v = n.clone().requires_grad_(True), v.clone().requires_grad_(True)
    s = torch.rand(3, 3, generator=g, dtype=F64).requires_grad_(True)
    r = torch.tensor([0.35, 0.5, 0.7], dtype=F64, requires_grad=True)

    def f(n, v, s, r):
        return shade_prefiltered(env, GGX(0.5, 0.04), n, v, s, r, samples, lights=lights)
    out = f(n, v, s, r)
    grads = torch.autograd.grad(out.sum(), (n, v, s, r))
    assert all(bool(torch.isfinite(t).all()) for t in grads)
    # generic pixel: full gradcheck; n = v rows: finite (a fixed sample pattern turns with the
    # frame there, a measure-zero seam of the FIS estimate)
    assert torch.autograd.gradcheck(lambda a, b, c, d: f(a, b, c, d)[:, :1], (n, v, s, r),
                                    eps=1e-6, atol=1e-5)


def test_split_sum_is_smooth_through_n_parallel_v():
    """Split-sum reads the mirror direction and n·v only: n = v is an ordinary point."""
    env = torch_sh.Environment(_sky(16) + 0.05)
    n = torch.tensor([[0.0, 0.0, 1.0], [0.3, -0.5, 0.8]], dtype=F64)
    n = torch.nn.functional.normalize(n, dim=-1)
    v = n.clone().requires_grad_(True)
    r = torch.tensor([0.4, 0.4], dtype=F64)
    assert torch.autograd.gradcheck(
        lambda v: shade_prefiltered(env, GGX(0.4, 1.0), n, v, torch.ones(2, 3, dtype=F64), r, 0),
        (v,), eps=1e-6, atol=1e-5)


def test_gradient_wrt_map_pixels():
    img = (_sky(8) + 0.05).requires_grad_(True)
    n = torch.nn.functional.normalize(torch.randn(3, 3, dtype=F64), dim=-1)
    v = torch.nn.functional.normalize(n + 0.3, dim=-1)

    def f(m, lights):
        return shade_prefiltered(torch_sh.Environment(m), GGX(0.5, 1.0), n, v,
                                 torch.ones(3, 3, dtype=F64), None, 4, lights=lights)
    assert torch.autograd.gradcheck(lambda m: f(m, False), (img,), eps=1e-6, atol=1e-6,
                                    fast_mode=True)
    # with lights the texels at the threshold τ are kinks (they enter or leave the light
    # set; the sky's rows tie there): compare with central differences away from it
    g, = torch.autograd.grad(f(img, True)[0, :, 0].sum(), img)
    lum = img.detach().sum(0)
    ex = torch_sh.Environment(img.detach())._excess().sum(1)[0]
    thr = float(lum[ex == 0].max())  # τ: the brightest texel left in the residual
    rng = torch.Generator().manual_seed(2)
    for _ in range(12):
        c, i, j = (int(torch.randint(n_, (1,), generator=rng)) for n_ in (3, 8, 16))
        if abs(float(lum[i, j]) - thr) < 1e-3 * thr:
            continue
        e = torch.zeros_like(img)
        e[c, i, j] = 1e-6
        fd = (f(img.detach() + e, True)[0, :, 0].sum()
              - f(img.detach() - e, True)[0, :, 0].sum()) / 2e-6
        assert abs(float(g[c, i, j]) - float(fd)) < 1e-5, (c, i, j, float(g[c, i, j]), float(fd))


def test_lights_are_not_separated_for_lobes_narrower_than_the_maps_texels():
    """A point light stands for a whole grid cell: a lobe narrower than the cell sees all of
    it or none, so FIS + lights converges to a wrong value (CI once saw 138 % at one pixel
    of a 64-row map with GGX 0.1). The planner must then sample the map as it is."""
    from torch_sh.shading.prefiltered import lights_resolve
    a = torch.tensor([0.01])  # GGX roughness 0.1: half-maximum width ≈ 0.026 rad
    assert lights_resolve(a, 256) and not lights_resolve(a, 64)
    assert lights_resolve(torch.tensor([0.05]), 64)
    gb, nrm, v, inside = _sphere_gbuffer(8)
    sky = _sky(64)
    mp = torch_sh.DeferredShader(brdf=GGX(0.1, 1.0)).plan(gb, torch_sh.Environment(sky))
    mp = mp.specular.methods[None]
    assert not mp.lights and not any("lights" in c[0] for c in mp.candidates)


# ----------------------------------------------------------------------------- the planner
def test_diffuse_only_scene_builds_nothing_glossy():
    s = torch_sh.scenes.sphere_scene(24, 40, F64)
    gb = torch_sh.GBuffer(normal=s["normal"], albedo=s["albedo"], mask=s["mask"])
    env = torch_sh.Environment(_sky())
    shader = torch_sh.DeferredShader(brdf=GGX(0.3, 1.0))
    plan = shader.plan(gb, env)
    assert plan.specular is None and len(shader.textures) == 0
    img = shader(gb, env)
    assert not any(k[0] == "chain" for k in env._cache)  # no prefiltered chain built
    assert float(img.min()) >= 0


def test_rough_goes_to_sh_and_sharp_to_prefiltered():
    gb, *_ = _sphere_gbuffer(12)
    env = torch_sh.Environment(_sky(32))
    # a rough lobe under a soft sky: a few SH bands are the cheapest way to 5 %
    soft = torch_sh.Environment(torch_sh.scenes.procedural_sky(32, 64, F64, sun_intensity=3.0))
    rough = torch_sh.DeferredShader(brdf=Phong(2), tolerance=0.05).plan(gb, soft)
    sharp = torch_sh.DeferredShader(brdf=GGX(0.1, 1.0), tolerance=0.05).plan(gb, env)
    assert rough.specular.methods[None].method == "sh"
    assert sharp.specular.methods[None].method in ("split_sum", "fis")
    assert "predicted error" in repr(sharp)


def test_tightening_the_tolerance_never_increases_the_predicted_error():
    gb, *_ = _sphere_gbuffer(12)
    env = torch_sh.Environment(_sky(32))
    errors, costs = [], []
    for tol in (0.3, 0.1, 0.03, 0.01):
        mp = torch_sh.DeferredShader(brdf=GGX(0.4, 1.0), tolerance=tol).plan(gb, env)
        mp = mp.specular.methods[None]
        errors.append(mp.predicted_error)
        costs.append(mp.time_ms)  # measured once per process: one ranking for all four
    assert all(b <= a for a, b in zip(errors, errors[1:])), errors
    assert all(b >= a for a, b in zip(costs, costs[1:])), costs


def test_warns_once_when_the_tolerance_is_unreachable():
    gb, *_ = _sphere_gbuffer(8)
    env = torch_sh.Environment(_sky(32))
    shader = torch_sh.DeferredShader(brdf=GGX(0.3, 1.0), tolerance=1e-5)
    with pytest.warns(UserWarning, match="cannot be met; best predicted error"):
        shader(gb, env)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        shader(gb, env)  # once per shader and material


def test_sh_coefficients_warn_when_a_material_needs_more():
    gb, *_ = _sphere_gbuffer(8)
    coeffs = torch_sh.project_latlong(_sky(32), 4)[None]
    shader = torch_sh.DeferredShader(brdf=GGX(0.2, 1.0))
    with pytest.warns(UserWarning, match="pass a torch_sh.Environment"):
        out = shader(gb, coeffs)
    assert float(out.min()) >= 0
    assert shader.plan(gb, coeffs).specular.methods[None].method == "sh"


# ----------------------------------------------------------------------------- pictures
def _cell(env_img, kind, p, n=16):
    """Default-settings shading of the head-on sphere vs the exact oracle."""
    brdf, ob = _pair(kind, p)
    gb, nrm, v, inside = _sphere_gbuffer(n)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        img = torch_sh.DeferredShader(brdf=brdf)(gb, torch_sh.Environment(env_img))
    got = img[0][:, inside].T[None]
    ref = torch.from_numpy(oracle.shade_exact(env_img.numpy(), nrm, v, ob))[None]
    return mean_relative_error(got, ref), float(img.min()), [str(w.message) for w in caught]


@pytest.mark.parametrize("kind,p", [("ggx", 0.1), ("ggx", 0.3), ("phong", 20), ("blinn", 200)])
def test_procedural_sky_cells(kind, p):
    """A sun 2·10⁴ × the sky: non-negative, within 5 % of the exact integral (or warned)."""
    err, lo, warned = _cell(_sky(32), kind, p)
    assert lo >= 0
    assert err <= 0.05 or any("cannot be met" in w for w in warned), (kind, p, err)


_REAL = ["grace_latlong.exr", "venice_sunset_1k.hdr", "studio_small_03_1k.hdr",
         "grace_probe.hdr", "rnl_probe.hdr", "campus_probe.hdr"]
_MAPS: dict = {}


def _real_map(folder, name):
    """A real map as a 64×128 lat-long, mean 1 (the oracle and the shader see the same)."""
    if name not in _MAPS:
        layout = "angular" if "probe" in name else None
        img = torch_sh.io.load_envmap(folder / name, layout).pixels.double()
        if layout == "angular":
            img = torch_sh.environment.to_latlong(img[None], "angular", 64)[0]
        else:
            img = torch.nn.functional.adaptive_avg_pool2d(img[None], (64, 128))[0]
        _MAPS[name] = img / img.mean()
    return _MAPS[name]


@pytest.mark.realdata
@pytest.mark.parametrize("kind,p", BRDFS)
def test_real_maps_every_brdf(envmaps, kind, p):
    """Each BRDF of the issue's table on all six real maps at default settings: no
    negative pixel, and the mean relative error vs exact integration ≤ 5 %, or a warning
    that the tolerance cannot be met (never a wrong picture in silence)."""
    brdf, ob = _pair(kind, p)
    gb, nrm, v, inside = _sphere_gbuffer(8)
    shader = torch_sh.DeferredShader(brdf=brdf)  # one texture for all maps
    failures = []
    for name in _REAL:
        img = _real_map(envmaps, name)
        shader._warned.clear()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            out = shader(gb, torch_sh.Environment(img))
        assert float(out.min()) >= 0, name
        ref = torch.from_numpy(oracle.shade_exact(img.numpy(), nrm, v, ob))[None]
        err = mean_relative_error(out[0][:, inside].T[None], ref)
        if err > 0.05 and not any("cannot be met" in str(w.message) for w in caught):
            failures.append((name, round(err, 4)))
    assert not failures, failures


# ----------------------------------------------------------------------------- issue 22
def test_shade_prefiltered_checks_its_arguments():
    """Found attacking issue 22: shade_prefiltered checked nothing. samples=-1 gave torch's
    'upper bound and lower bound inconsistent', 10**10 tried to allocate 80 GB, 2.5 and
    '4' were truncated or parsed silently, lights='no' switched the lights on, SH
    coefficients as env an AttributeError, mismatched rows raw RuntimeErrors (or the
    kernel's), float32 specular beside float64 normals was accepted and a float64 map with
    float32 pixels failed inside the kernel. Now each is one TypeError/ValueError line, and
    a (N, 1) specular (the shader's grey F0) serves every channel."""
    env = torch_sh.Environment(_sky(16))
    g = torch.Generator().manual_seed(5)
    n = torch.nn.functional.normalize(torch.randn(8, 3, generator=g, dtype=F64), dim=-1)
    v = torch.nn.functional.normalize(n + 0.3, dim=-1)
    w, r = torch.rand(8, 3, generator=g, dtype=F64), torch.full((8,), 0.3, dtype=F64)
    for k in (0, 4):
        torch.testing.assert_close(shade_prefiltered(env, GGX(0.3), n, v, w[:, :1], r, k),
                                   shade_prefiltered(env, GGX(0.3), n, v, w[:, :1].expand(8, 3),
                                                     r, k), rtol=0, atol=0)
    cases = [
        (TypeError, r"samples must be an int in \[0, 1048576\] \(0: split-sum\), got float",
         dict(samples=2.5)),
        (TypeError, r"got str '4'", dict(samples="4")),
        (TypeError, r"got bool True", dict(samples=True)),
        (ValueError, r"samples must be an int .*, got -1", dict(samples=-1)),
        (ValueError, r"samples must be an int .*, got 10000000000", dict(samples=10 ** 10)),
        (TypeError, r"lights must be a bool, got str 'no'", dict(lights="no")),
        (TypeError, r"env must be a torch_sh.Environment .*got Tensor", dict(env=env.sh(2))),
        (ValueError, r"normal must have shape \(8, 3\)", dict(normal=n[:, :2])),
        (ValueError, r"view must have shape \(8, 3\), .* got \(7, 3\)", dict(view=v[:7])),
        (ValueError, r"specular must have shape \(8, 3\) or \(8, 1\)", dict(specular=w[:, :2])),
        (ValueError, r"specular must have shape", dict(specular=w[:7])),
        (ValueError, r"roughness must have shape \(8,\)", dict(roughness=r[:7])),
        (ValueError, r"roughness must have shape \(8,\)", dict(roughness=r[:, None])),
        (TypeError, r"normal and specular must share one dtype", dict(specular=w.float())),
        (TypeError, r"normal and the Environment's map must share one dtype",
         dict(normal=n.float(), view=v.float(), specular=w.float(), roughness=r.float())),
        (TypeError, r"normal and the Environment's map", dict(env=env.to(torch.float32))),
        (ValueError, r"specular must have shape \(8, 1\), one row",
         dict(env=torch_sh.Environment(_sky(16)[:1]))),
    ]
    for err, match, kw in cases:
        args = dict(env=env, brdf=GGX(0.3), normal=n, view=v, specular=w, roughness=r,
                    samples=4, lights=False) | kw
        with pytest.raises(err, match=match):
            shade_prefiltered(**args)
