"""Environment: layouts, caching, validation, and the prefiltered chain vs brute force."""

import math
import warnings

import numpy as np
import pytest
import torch

import torch_sh
from torch_sh.environment import Environment, PrefilteredChain, latlong_coords
from torch_sh.projection import latlong_directions, render_angular, render_cubemap
from torch_sh.scenes import procedural_sky, random_bandlimited

from .oracle import envmap_numpy as oracle


def _sky(H=32, dtype=torch.float64):
    return procedural_sky(H, 2 * H, dtype)


def test_layouts_agree():
    """One band-limited function in three layouts: same SH and same chain lookups."""
    c = random_bandlimited(3, seed=1).double()
    c[:, 0] += 3.0  # positive everywhere
    ll = torch_sh.render_latlong(c, 64, 128)
    envs = [Environment(ll), Environment(render_angular(c, 128), "angular"),
            Environment(render_cubemap(c, 48), "cube")]
    assert envs[2].layout == "cube" and envs[0].layout == "latlong"
    for e in envs[1:]:
        torch.testing.assert_close(e.sh(3), envs[0].sh(3), atol=3e-3, rtol=0)
    d = torch.nn.functional.normalize(torch.randn(50, 3, dtype=torch.float64), dim=-1)
    a = torch.full((50,), 0.2, dtype=torch.float64)
    base = envs[0].chain("ggx").sample(d, a)
    for e in envs[1:]:
        torch.testing.assert_close(e.chain("ggx").sample(d, a), base, atol=2e-2, rtol=1e-2)


def test_bad_input_errors():
    with pytest.raises(ValueError, match="negative radiance"):
        Environment(-torch.ones(3, 8, 16))
    with pytest.raises(ValueError, match="NaN or inf"):
        Environment(torch.full((3, 8, 16), float("nan")))
    with pytest.raises(ValueError, match="cannot tell the layout"):
        Environment(torch.ones(3, 10, 10))
    with pytest.raises(ValueError, match="layout must be one of"):
        Environment(torch.ones(3, 8, 16), "mercator")
    with pytest.raises(ValueError, match="W = 2H"):
        Environment(torch.ones(3, 8, 12), "latlong")
    with pytest.raises(ValueError, match="kernel must be one of"):
        Environment(torch.ones(3, 8, 16)).chain("box")


def test_cache_is_reused_and_invalidated():
    img = _sky()
    env = Environment(img)
    a, b = env.sh(4), env.sh(4)
    assert a is b and env.chain() is env.chain()
    img.mul_(2)  # an in-place change of the map (an optimiser step) invalidates the cache
    torch.testing.assert_close(env.sh(4), 2 * a)


def test_latlong_coords_and_lookup_match_oracle():
    img = _sky()
    d = torch.nn.functional.normalize(torch.randn(200, 3, dtype=torch.float64), dim=-1)
    d = torch.cat([d, torch.tensor([[0.0, 0, 1], [0, 0, -1], [1, 0, 0]], dtype=torch.float64)])
    got = Environment(img).radiance(d)[0]
    ref = oracle.latlong_lookup(img.numpy(), d.numpy())
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-10, atol=1e-10)
    theta, phi = latlong_coords(d)
    assert bool((phi >= 0).all() and (phi < 2 * math.pi).all())


@pytest.mark.parametrize("kernel", ["ggx"])
def test_chain_levels_vs_bruteforce(kernel):
    """Every level at its texel centres equals the exact texel sum of the (area-averaged)
    map it is computed from; between texels, bilinear reads stay within 1 % on average."""
    img = _sky(32)
    chain = Environment(img).chain(kernel)
    assert chain.num_levels >= 6 and float(chain.alphas[-1]) == 1.0
    for j in range(1, chain.num_levels):
        a = float(chain.alphas[j])
        lev = chain.levels[j][0, :, :, 1:-1]
        h = lev.shape[-2]
        d = latlong_directions(h, 2 * h).reshape(-1, 3)
        ref = oracle.prefilter_texel_sum(img.numpy(), d.numpy(), math.sqrt(a))
        got = lev.reshape(3, -1).T.numpy()
        assert np.mean(np.abs(got - ref) / ref) < 2e-3, (j, a)
    g = torch.Generator().manual_seed(3)
    d = torch.nn.functional.normalize(torch.randn(300, 3, generator=g, dtype=torch.float64), dim=-1)
    for a in (0.2, 0.4, 0.7):  # between ladder levels (below α_1 it blends with the map)
        got = chain.sample(d, torch.full((300,), a, dtype=torch.float64))[0].numpy()
        ref = oracle.prefilter_texel_sum(img.numpy(), d.numpy(), math.sqrt(a))
        assert np.mean(np.abs(got - ref) / ref) < 0.02, a


def test_chain_constant_map_and_batch():
    img = torch.stack([torch.ones(3, 16, 32), 2 * torch.ones(3, 16, 32)])
    chain = Environment(img).chain("phong")
    d = torch.nn.functional.normalize(torch.randn(20, 3), dim=-1)
    out = chain.sample(d, torch.rand(20))
    torch.testing.assert_close(out[0], torch.ones(20, 3))
    torch.testing.assert_close(out[1], 2 * torch.ones(20, 3))
    assert chain.sample(d[:0], torch.rand(0)).shape == (2, 0, 3)


def test_chain_gradcheck_dirs_alpha():
    chain = Environment(_sky(16) + 0.1).chain()
    g = torch.Generator().manual_seed(5)
    d = torch.nn.functional.normalize(torch.randn(4, 3, generator=g, dtype=torch.float64), dim=-1)
    d.requires_grad_(True)
    # below the first prefiltered level and inside segments (the interpolation is piecewise
    # linear in log α: at a node the one-sided slopes differ)
    a = torch.tensor([0.05, 0.3, 0.7, 0.5], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda d, a: chain.sample(d / d.norm(dim=-1, keepdim=True), a), (d, a), eps=1e-6,
        atol=1e-5)
    # at α = 1 (the end of the range) the gradient is the end segment's one-sided slope
    top = torch.tensor([1.0], dtype=torch.float64, requires_grad=True)
    gr, = torch.autograd.grad(chain.sample(d[:1].detach(), top).sum(), top)
    h = 1e-6
    fd = (chain.sample(d[:1].detach(), top.detach()).sum()
          - chain.sample(d[:1].detach(), top.detach() - h).sum()) / h
    assert float(gr.abs()) > 0
    torch.testing.assert_close(gr[0], fd, rtol=1e-4, atol=1e-8)
    # at a pole φ is undefined (the lat-long interpolant has no derivative there): finite
    pole = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64, requires_grad=True)
    gp, = torch.autograd.grad(chain.sample(pole, a[1:2].detach()).sum(), pole)
    assert bool(torch.isfinite(gp).all())


def test_chain_gradcheck_map():
    img = (_sky(8) + 0.1).requires_grad_(True)
    d = torch.nn.functional.normalize(torch.randn(3, 3, dtype=torch.float64), dim=-1)
    a = torch.tensor([0.2, 0.5, 1.0], dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda m: PrefilteredChain(m[None]).sample(d, a), (img,),
                                    eps=1e-6, atol=1e-6, fast_mode=True)


def test_environment_is_differentiable_wrt_pixels():
    img = (_sky(16) + 0.1).requires_grad_(True)
    env = Environment(img)
    loss = env.sh(2).sum() + env.chain().sample(torch.tensor([[0.0, 0.6, 0.8]],
                                                             dtype=torch.float64),
                                                torch.tensor([0.2], dtype=torch.float64)).sum()
    loss.backward()
    assert img.grad is not None and float(img.grad.abs().sum()) > 0
    assert env._cache == {}  # nothing kept while autograd records through the map


@pytest.mark.realdata
def test_load_real_maps(envmaps):
    for name, layout in [("grace_latlong.exr", None), ("campus_probe.hdr", "angular")]:
        env = Environment.load(envmaps / name, layout)
        assert env.layout == (layout or "latlong") and env.channels == 3
        assert float(env.sh(0)[0, 1, 0]) > 0


@pytest.mark.parametrize("sun", [3.0, 3e3])
def test_default_diffuse_matches_brute_force_irradiance(sun):
    """The shader's default diffuse term under an Environment (its irradiance map) against
    brute-force texel sums of L·max(n·ω, 0)·Ω/π: within 1 % even under a bright sun, where
    R&H's 9 terms with the non-negative kernel were 20–190 % off on real maps."""
    img = torch_sh.scenes.procedural_sky(64, 128, torch.float64, sun_intensity=sun,
                                         sun_sharpness=60.0)
    s = torch_sh.scenes.sphere_scene(16, 16, torch.float64)
    gb = torch_sh.GBuffer(normal=s["normal"], mask=s["mask"], albedo=s["albedo"])
    out = torch_sh.DeferredShader()(gb, torch_sh.Environment(img))
    d = torch_sh.projection.latlong_directions(64, 128).reshape(-1, 3)
    om = torch_sh.projection.latlong_solid_angles(64, 128).reshape(-1)
    m = s["mask"][0, 0]
    n = s["normal"][0].permute(1, 2, 0)[m]                                # (N, 3)
    E = ((n @ d.T).clamp_min(0) * om) @ img.reshape(3, -1).T             # (N, 3)
    ref = s["albedo"][0].permute(1, 2, 0)[m] * E / math.pi
    got = out[0].permute(1, 2, 0)[m]
    lit = ref.sum(-1) > 1e-3 * ref.sum(-1).max()      # normals facing a black lower half
    err = ((got - ref).abs().sum(-1)[lit] / ref.sum(-1)[lit]).mean()
    assert float(err) < 0.01, float(err)
    assert float((got - ref).abs().max()) < 0.01 * float(ref.max())
    assert float(out.min()) >= 0 and (out[0][:, ~m] == 0).all()
    g = torch_sh.GBuffer(normal=s["normal"], mask=s["mask"], albedo=s["albedo"])
    old = torch_sh.DeferredShader(diffuse_l_max=2)(g, torch_sh.Environment(img))
    assert float(old.min()) >= 0  # an explicit order keeps the non-negative kernel
    assert not torch.allclose(old, out, rtol=1e-3)  # the caller's order/window still honoured


@pytest.mark.realdata
def test_default_diffuse_on_the_real_maps(envmaps):
    """The irradiance-map diffuse term on all six real maps (64×128, as the glossy
    real-map test reads them) against brute-force texel sums: ≤ 1 % mean relative error
    (measured ≤ 0.8 %, the studio's small bright lights the worst)."""
    from .test_prefiltered import _real_map, _sphere_gbuffer

    gb, nrm, _, inside = _sphere_gbuffer(12)
    gb = torch_sh.GBuffer(normal=gb.normal, mask=gb.mask,
                          albedo=gb.mask.to(torch.float64).expand(1, 3, 12, 12))
    d = latlong_directions(64, 128).reshape(-1, 3)
    om = torch_sh.projection.latlong_solid_angles(64, 128).reshape(-1)
    cos = (torch.from_numpy(nrm) @ d.T).clamp_min(0) * om                   # (N, texels)
    for name in ["grace_latlong.exr", "venice_sunset_1k.hdr", "studio_small_03_1k.hdr",
                 "grace_probe.hdr", "rnl_probe.hdr", "campus_probe.hdr"]:
        img = _real_map(envmaps, name)
        out = torch_sh.DeferredShader()(gb, torch_sh.Environment(img))[0][:, inside].T
        ref = cos @ img.reshape(3, -1).T / math.pi
        err = float(((out - ref).abs().sum(-1) / ref.abs().sum(-1)).mean())
        assert err <= 0.01, (name, err)


# ----------------------------------------------------------------------------- hardening
@pytest.mark.parametrize("path", ["fused", "eager"])
def test_nan_directions_give_nan_on_every_lookup(path, monkeypatch):
    """NaN in, NaN out: a NaN direction (any component) or α is never read as the zenith,
    on the fused chain read and the eager one (TORCH_SH_NO_EXT=1)."""
    if path == "eager":
        monkeypatch.setenv("TORCH_SH_NO_EXT", "1")
    else:
        monkeypatch.delenv("TORCH_SH_NO_EXT", raising=False)
    nan = float("nan")
    d = torch.tensor([[nan, 0, 0], [0, nan, 0], [0, 0, nan], [nan] * 3, [0, 0, 1],
                      [0, 0, 1]], dtype=torch.float64)
    a = torch.tensor([0.3, 0.3, 0.3, 0.3, nan, 0.3], dtype=torch.float64)
    for layout, img in [("latlong", _sky(16)),
                        ("angular", torch.rand(3, 16, 16, dtype=torch.float64)),
                        ("cube", torch.rand(6, 3, 8, 8, dtype=torch.float64))]:
        env = Environment(img, layout)
        for out in (env.radiance(d[:5]), env.irradiance(d[:5])):
            assert out[0, :4].isnan().all() and out[0, 4].isfinite().all(), layout
    env = Environment(_sky(16))
    for kernel in ("ggx", "phong"):
        out = env.chain(kernel).sample(d, a)[0]                        # (N, C)
        assert out[:5].isnan().all() and out[5].isfinite().all(), kernel


def test_nan_normals_shade_nan_under_an_environment():
    """Through the shader, NaN normals are NaN pixels under an Environment (as under SH
    coefficients), diffuse and glossy alike, never lit."""
    n = torch.zeros(1, 3, 2, 2, dtype=torch.float64)
    n[:, 2] = 1
    n[0, 0, 0, 0] = float("nan")
    env = Environment(_sky(16))
    g = torch_sh.GBuffer(normal=n, albedo=torch.ones_like(n), view=n.nan_to_num(0.0) + 0.1,
                         specular=torch.ones_like(n))
    for shader in (torch_sh.DeferredShader(),
                   torch_sh.DeferredShader(brdf=torch_sh.GGX(0.1), tolerance=0.5,
                                           texture_resolution=4, texture_l_max=2)):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # a loose tolerance, on purpose
            img = shader(g, env)
        assert img[0, :, 0, 0].isnan().all() and img[0, :, 1].isfinite().all()


def test_chain_sample_and_lights_check_their_arguments():
    env = Environment(_sky(16))
    chain = env.chain()
    d = torch.tensor([[0.0, 0, 1], [1, 0, 0]], dtype=torch.float64)
    for alpha in (torch.full((1,), 0.3, dtype=torch.float64),
                  torch.full((3,), 0.3, dtype=torch.float64),
                  torch.full((2, 1), 0.3, dtype=torch.float64)):
        with pytest.raises(ValueError, match=r"alpha must have shape \(2,\)"):
            chain.sample(d, alpha)
    with pytest.raises(ValueError, match=r"dirs must have shape \(N, 3\)"):
        chain.sample(d[None], torch.full((2,), 0.3, dtype=torch.float64))
    for rows in (0, -4):
        with pytest.raises(ValueError, match=f"rows must be an int >= 1, got {rows}"):
            env.lights(rows)
    with pytest.raises(TypeError, match="rows must be an int"):
        env.lights(2.5)
    assert env.lights(1)[0].shape[:1] == (1,)


@pytest.mark.parametrize("shape", [(0, 16, 32), (0, 3, 16, 32), (2, 0, 16, 32)])
def test_empty_maps_are_refused_clearly(shape):
    with pytest.raises(ValueError, match="needs at least one map, one channel and one pixel"):
        Environment(torch.zeros(shape))


def test_small_maps_and_load_take_chain_height(tmp_path):
    """A 4×8 map has a chain (its base resampled to the 8 rows a chain needs), not an error
    about an argument never passed; ``load`` takes ``chain_height`` as the constructor."""
    env = Environment(torch.ones(3, 4, 8, dtype=torch.float64))
    assert env.chain_height == 8
    up = torch.tensor([[0.0, 0, 1]], dtype=torch.float64)
    torch.testing.assert_close(env.chain().sample(up, torch.tensor([0.2], dtype=torch.float64)),
                               torch.ones(1, 1, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="chain_height must be >= 8, got 4"):
        Environment(torch.ones(3, 16, 32), chain_height=4)
    with pytest.raises(TypeError, match="chain_height must be an int"):
        Environment(torch.ones(3, 16, 32), chain_height=16.5)
    pytest.importorskip("OpenEXR")
    path = tmp_path / "sky.exr"
    torch_sh.io.write_exr(path, torch.ones(3, 16, 32))
    env = Environment.load(path, chain_height=8)
    assert env.chain_height == 8 and env.latlong().shape[-2:] == (8, 16)


def test_a_chain_beyond_the_memory_budget_is_refused_up_front(monkeypatch):
    """Found attacking issue 22: ``Environment(map, chain_height=2**20)`` was accepted and
    its first chain read asked the allocator for 16 TiB (torch's raw 'DefaultCPUAllocator:
    can't allocate memory'; with overcommit, the OOM killer). The chain's size (~8 bases
    of B·C·h·2h values) is checked against projection.MEMORY_BUDGET on construction."""
    import torch_sh.projection as projection

    for h, dt in ((1 << 20, torch.float32), (4096, torch.float64)):
        with pytest.raises(ValueError, match=rf"chain of chain_height = {h} \(1 map\(s\), 3 "
                                             r"channels\) needs about .* GiB, over the 2 GiB "
                                             r"budget: lower chain_height"):
            Environment(torch.ones(3, 16, 32, dtype=dt), chain_height=h)
    assert Environment(torch.ones(3, 16, 32), chain_height=2048).chain_height == 2048
    monkeypatch.setattr(projection, "MEMORY_BUDGET", 1 << 20)            # the budget rules
    with pytest.raises(ValueError, match="over the 0.000977 GiB budget"):
        Environment(torch.ones(3, 16, 32), chain_height=128)
    assert Environment(torch.ones(3, 16, 32), chain_height=16).latlong().shape[-2] == 16


def test_fused_chain_reads_follow_changes_of_the_levels(monkeypatch):
    """Found attacking issue 22 (item 5's kind): the fused kernel read a texel-major copy of
    the chain's levels made once, so after ``levels[j] *= 2`` (or new levels) the fused
    PrefilteredChain.sample still returned the old values while the eager path read the
    new ones. The copy is keyed by the levels and their version counters."""
    ch = Environment(torch_sh.scenes.procedural_sky(16, 32, dtype=torch.float64)).chain()
    levels = [lv.clone() for lv in ch.levels]
    c = PrefilteredChain.from_levels(levels, ch.alphas, "ggx")
    d = torch.nn.functional.normalize(torch.randn(6, 3, dtype=torch.float64), dim=-1)
    a = torch.linspace(0.05, 0.9, 6, dtype=torch.float64)
    x = c.sample(d, a)

    def eager():
        with monkeypatch.context() as m:
            m.setenv("TORCH_SH_NO_EXT", "1")
            return c.sample(d, a)

    for lv in levels:
        lv.mul_(2)
    torch.testing.assert_close(c.sample(d, a), 2 * x, rtol=1e-12, atol=0)
    torch.testing.assert_close(c.sample(d, a), eager(), rtol=1e-12, atol=0)
    c.levels[0] = levels[0] / 2                                    # a level replaced
    torch.testing.assert_close(c.sample(d, a), eager(), rtol=1e-12, atol=0)


def test_environment_and_shader_under_inference_mode():
    """Found attacking issue 22: a map made under torch.inference_mode() has no version
    counter, so every cached product (chain, SH, irradiance, lights) raised 'Inference
    tensors do not track version counter', and so did the shader under an Environment
    (half maps too). Under inference mode each works, with the values of normal mode."""
    s = torch_sh.scenes.sphere_scene(6, 8, dtype=torch.float64)
    fields = {k: s[k] for k in ("normal", "albedo", "mask", "view", "specular")}
    d = torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]], dtype=torch.float64)
    a = torch.tensor([0.1, 0.6], dtype=torch.float64)

    def run():
        env = Environment(torch_sh.scenes.procedural_sky(16, 32, dtype=torch.float64))
        shader = torch_sh.DeferredShader(brdf=torch_sh.GGX(0.3, 1.0), texture_l_max=4,
                                         texture_resolution=4, tolerance=0.5)
        g = torch_sh.GBuffer(**fields)
        return (env.chain().sample(d, a), env.sh(4), env.irradiance(d), env.lights(4)[1],
                shader(g, env, plan=shader.plan(g)), shader(g.to(torch.float16),
                                                            env.to(torch.float16)))

    ref = run()
    with torch.inference_mode():
        got = run()
    for r, x in zip(ref, got):
        torch.testing.assert_close(x, r, rtol=0, atol=0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fused_irradiance_read_equals_the_eager_one(dtype, monkeypatch):
    """The irradiance map read by the prefiltered kernel (a two-level chain of the map at
    α = 0) equals the eager bilinear read (θ/φ, grid_sample on the φ-padded map) to
    rounding, poles and NaN rows included, for a batch of maps."""
    from torch_sh import _fused
    from torch_sh.environment import _sample_layout

    if not _fused.available("prefiltered"):
        pytest.skip("no fused prefiltered kernel")
    env = Environment((torch.rand(2, 3, 16, 32, generator=torch.Generator().manual_seed(3))
                       + 0.1).to(dtype))
    n = torch.nn.functional.normalize(torch.randn(500, 3, dtype=dtype), dim=-1)
    n[:3] = torch.tensor([[0, 0, 1.0], [0, 0, -1.0], [float("nan"), 0, 0]], dtype=dtype)
    with torch.no_grad():
        out = env.irradiance(n)
        ref = _sample_layout(env._cached(("irradiance",), None), "latlong", n)
    assert out[:, 2].isnan().all() and ref[:, 2].isnan().all()
    keep = torch.arange(500) != 2
    tol = 1e-6 if dtype == torch.float32 else 1e-14
    torch.testing.assert_close(out[:, keep], ref[:, keep], rtol=tol, atol=0)


def test_the_map_and_residual_chains_are_built_as_one_batch(monkeypatch, tmp_path):
    """The planner asks for both chains of a kernel (split-sum / FIS with and without the
    point lights); their map-independent kernel spectra are shared only when they are built
    together (built one after the other, a 1k map's ~250 MB of spectra cycled through the
    LRU and the second chain found none: 56 misses, 0 hits, 4 of 11 CPU s of a plan)."""
    from torch_sh import environment as E

    monkeypatch.setenv("TORCH_SH_CACHE_DIR", str(tmp_path))
    built = []
    real = E.PrefilteredChain.__init__

    def counting(self, latlong, kernel="ggx"):
        built.append(latlong.shape[0])
        real(self, latlong, kernel)

    monkeypatch.setattr(E.PrefilteredChain, "__init__", counting)
    env = Environment(torch_sh.scenes.procedural_sky(32, 64))
    plain, residual = env.chain("phong"), env.chain("phong", residual=True)
    assert built == [2]                                   # one build, of both maps
    monkeypatch.setattr(E.PrefilteredChain, "__init__", real)
    base = env.latlong()
    for got, want in ((plain, E.PrefilteredChain(base, "phong")),
                      (residual, E.PrefilteredChain(base - env._excess(), "phong"))):
        for a, b in zip(got.levels, want.levels):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6 * float(b.abs().max()))


def test_chain_levels_built_in_threads_equal_the_serial_build():
    """Without a graph to record, the levels are built side by side, one Python thread per
    intra-op thread: bitwise the one-thread build, also under inference mode; a map that
    requires grad is built serially and keeps its graph."""
    img = torch_sh.scenes.procedural_sky(32, 64)[None]
    n = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        serial = PrefilteredChain(img, "phong").levels
        torch.set_num_threads(2)
        threaded = PrefilteredChain(img, "phong").levels
        with torch.inference_mode():
            inference = PrefilteredChain(img.clone(), "phong").levels
        leaf = img.clone().requires_grad_()
        graph = PrefilteredChain(leaf, "phong").levels
    finally:
        torch.set_num_threads(n)
    assert len(serial) == len(threaded) > 3
    assert all(torch.equal(a, b) for a, b in zip(serial, threaded))
    assert all(torch.equal(a, b) for a, b in zip(serial, inference))
    assert all(lv.requires_grad for lv in graph[1:])
    (g,) = torch.autograd.grad(graph[-1].sum(), leaf)
    assert torch.isfinite(g).all() and g.abs().sum() > 0
