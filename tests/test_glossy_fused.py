"""The fused glossy kernel (csrc/glossy.cpp) against the eager SH glossy path."""


import pytest
import torch
from torch.autograd import gradcheck

from tests.conftest import TOL, random_dirs, require_family
from torch_sh.brdf import GGX, BRDFTexture, Phong
from torch_sh.shading import sh_specular
from torch_sh.shading.sh_specular import _shade_eager, _shade_fused, shade_specular

F64 = torch.float64
ROUGH = (0.1, 0.3, 0.6, 1.0)


@pytest.fixture(scope="module")
def glossy(fused):
    return require_family(fused, "glossy")


@pytest.fixture(scope="module")
def textures():
    return {"phong": (Phong(20.0), BRDFTexture(Phong(20.0), 8, resolution=12, dtype=F64)),
            "ggx": (GGX(0.3, 1.0), BRDFTexture(GGX(0.3, 1.0), 8, resolution=12, dtype=F64)),
            "ggx_rough": (GGX(0.3, 1.0), BRDFTexture(GGX(0.3, 1.0), 8, resolution=12,
                                                     roughness=ROUGH, dtype=F64))}


def hard_pixels(dtype, n_random=300, seed=0):
    """Normals at and near ±z (both charts), at ±y and ±x; views along the normal, below
    the horizon (well below it too), grazing; then random pairs. (At the exact antipode
    the horizon azimuth is the rounding noise of the view's tangential part: see
    test_nan_and_zero_inputs.)"""
    z, e = torch.tensor([0.0, 0, 1], dtype=F64), 1e-7
    special_n = [z, -z, torch.tensor([e, 0, 1.0]), torch.tensor([0, e, -1.0]),
                 torch.tensor([0, 1.0, 0]), torch.tensor([0, -1.0, 0]), torch.tensor([1.0, 0, 0]),
                 torch.tensor([0.6, 0.57, 0.56]), torch.tensor([0.3, -0.7, 0.7])]
    ns, vs = [], []
    for nn_ in special_n:
        nn_ = torch.nn.functional.normalize(nn_.to(F64), dim=0)
        t = torch.linalg.cross(nn_, torch.tensor([0.3, 0.5, 0.8], dtype=F64))
        for v in (nn_, 3 * nn_, nn_ + 1e-9 * t, 0.1 * t - nn_, t, t - 0.4 * nn_,
                  nn_ + 0.2 * t):
            ns.append(nn_)
            vs.append(v)
    n = random_dirs(n_random, seed=seed)
    v = random_dirs(n_random, seed=seed + 1)
    v = torch.where((n * v).sum(-1, keepdim=True) < -0.5, -v, v)  # mostly facing, some below
    n = torch.cat([torch.stack(ns), n]).to(dtype)
    v = torch.cat([torch.stack(vs), v]).to(dtype)
    return n, v


def inputs(dtype, l_max, rough, C=3, Bl=2, seed=0):
    n, v = hard_pixels(dtype, seed=seed)
    N = n.shape[0]
    g = torch.Generator().manual_seed(seed)
    spec = torch.rand(N, C, generator=g, dtype=F64).to(dtype)
    light = torch.randn(Bl, C, (l_max + 1) ** 2, generator=g, dtype=F64).to(dtype)
    r = None
    if rough:  # the end nodes, the slack beyond them, the nodes themselves, in between
        r = torch.rand(N, generator=g, dtype=F64) * 0.9 + 0.1
        r[:6] = torch.tensor([0.1, 1.0, 0.1 - 5e-6, 1.0 + 5e-6, 0.3, 0.6], dtype=F64)
        r = r.to(dtype)
    return n, v, spec, light, r


def compare(tex, brdf, n, v, spec, light, r, L, dtype):
    """(fused, eager, tolerance): TOL is for values of O(1), scaled by the largest output.
    float32: the kernel sums in another order than the eager GEMMs (~K + 5 roundings of
    eps32 = 6e-8 along a chain of three turns and two band products), within 1e-5."""
    with torch.no_grad():
        t = tex.to(dtype) if tex.table.dtype != dtype else tex
        f = _shade_fused(t, brdf, n, v, spec, light, r, L)
        assert f is not None, "the fused path was not taken"
        e = _shade_eager(t, brdf, n, v, spec, light, r, None, L)
    return f, e, TOL[dtype] * max(1.0, float(e.abs().max()))


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["f64", "f32"])
@pytest.mark.parametrize("name", ["phong", "ggx", "ggx_rough"])
@pytest.mark.parametrize("l_max", [0, 2, 8])
def test_fused_equals_eager(glossy, textures, name, l_max, dtype):
    brdf, tex = textures[name]
    n, v, spec, light, r = inputs(dtype, l_max, tex.roughness_values is not None)
    f, e, tol = compare(tex, brdf, n, v, spec, light, r, l_max, dtype)
    assert f.shape == e.shape == (2, n.shape[0], 3)
    assert torch.isfinite(f).all()
    torch.testing.assert_close(f, e, atol=tol, rtol=0)
    polar = n[:, 2].abs() > n[:, 1].abs()
    assert polar.any() and (~polar).any()  # both charts were exercised


def test_fused_channels_parts_and_broadcast_specular(glossy, textures):
    """C = 1 and C = 5 (channel blocks of 4 with padding), B_l = 3, specular (N, 1) broadcast
    over the lighting's channels, and a texture with more bands than the lighting."""
    brdf, tex = textures["ggx"]
    for C in (1, 5):
        n, v, spec, light, _ = inputs(F64, 4, False, C=C, Bl=3, seed=2)
        for s in (spec, spec[:, :1]):
            f, e, tol = compare(tex, brdf, n, v, s, light, None, 4, F64)
            assert f.shape == (3, n.shape[0], C)
            torch.testing.assert_close(f, e, atol=tol, rtol=0)


def test_fused_on_several_threads(glossy, textures):
    """Chunks of pixels shared by two threads give the one-thread result exactly."""
    brdf, tex = textures["ggx_rough"]
    n, v, spec, light, r = inputs(F64, 8, True)
    rep = 40  # ~15k pixels: several chunks of 2048
    n, v, spec, r = n.repeat(rep, 1), v.repeat(rep, 1), spec.repeat(rep, 1), r.repeat(rep)
    one = _shade_fused(tex, brdf, n, v, spec, light, r, 8)
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        two = _shade_fused(tex, brdf, n, v, spec, light, r, 8)
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(one, two)


def test_shade_specular_takes_the_fused_path_without_grad(glossy, textures, monkeypatch):
    brdf, tex = textures["phong"]
    n, v, spec, light, _ = inputs(F64, 8, False)
    expect = _shade_eager(tex, brdf, n, v, spec, light, None, None, 8)

    def no_eager(*a, **k):
        raise AssertionError("eager path called")

    monkeypatch.setattr(sh_specular, "_shade_eager", no_eager)
    out = shade_specular(tex, brdf, n, v, spec, light)
    torch.testing.assert_close(out, expect, atol=1e-12 * float(expect.abs().max()), rtol=0)


def test_nan_and_zero_inputs(glossy, textures):
    """NaN in a view or a normal gives NaN in that pixel only (as the eager path); a zero
    normal or view gives the eager path's finite value; a view at the normal's antipode
    a finite one (its horizon azimuth is rounding noise, so not compared)."""
    nan = float("nan")
    for name in ("phong", "ggx_rough"):
        brdf, tex = textures[name]
        n, v, spec, light, r = inputs(F64, 8, name == "ggx_rough")
        v[3, 0] = nan
        v[5, 2] = nan
        n[7, 1] = nan
        n[9] = 0.0
        v[11] = 0.0
        v[13] = -n[13]
        f, e, tol = compare(tex, brdf, n, v, spec, light, r, 8, F64)
        assert torch.isfinite(f[:, 13]).all()
        f[:, 13], e[:, 13] = 0, 0
        bad = torch.zeros(n.shape[0], dtype=torch.bool)
        bad[[3, 5, 7]] = True
        assert torch.isnan(f[:, bad]).all() and torch.isfinite(f[:, ~bad]).all()
        assert torch.isnan(e[:, bad]).all()
        torch.testing.assert_close(f[:, ~bad], e[:, ~bad], atol=tol, rtol=0)


def test_empty_input(glossy, textures):
    brdf, tex = textures["ggx_rough"]
    e3 = torch.zeros(0, 3, dtype=F64)
    light = torch.randn(2, 3, 81, dtype=F64)
    out = _shade_fused(tex, brdf, e3, e3, e3, light, torch.zeros(0, dtype=F64), 8)
    assert out is not None and out.shape == (2, 0, 3)
    ref = _shade_eager(tex, brdf, e3, e3, e3, light, torch.zeros(0, dtype=F64), None, 8)
    assert ref.shape == out.shape


def test_fallback_without_the_extension_is_the_eager_path(textures, monkeypatch):
    brdf, tex = textures["ggx_rough"]
    n, v, spec, light, r = inputs(F64, 8, True)
    monkeypatch.setenv("TORCH_SH_NO_EXT", "1")
    assert _shade_fused(tex, brdf, n, v, spec, light, r, 8) is None
    out = shade_specular(tex, brdf, n, v, spec, light, r)
    assert torch.equal(out, _shade_eager(tex, brdf, n, v, spec, light, r, None, 8))


def test_full_textures_and_grad_take_the_eager_path(textures):
    brdf = Phong(20.0)
    full = BRDFTexture(brdf, 2, resolution=8, reduced=False, dtype=F64)
    n, v, spec, light, _ = inputs(F64, 2, False)
    assert _shade_fused(full, brdf, n, v, spec, light, None, 2) is None
    _, tex = textures["phong"]
    assert _shade_fused(tex, brdf, n.requires_grad_(), v, spec, light, None, 2) is None


def test_gradcheck_goes_through_eager(textures):
    """Inputs requiring grad take the eager path, whose float64 gradients are right."""
    brdf = GGX(0.3, 1.0)
    t4 = BRDFTexture(GGX(0.3, 1.0), 2, resolution=6, roughness=ROUGH, dtype=F64)
    n, v, spec, light, r = inputs(F64, 2, True)
    n, v, spec, r = n[70:76], v[70:76], spec[70:76], r[70:76]  # facing views, no kink
    light = light[:, :, :9]

    def f(n_, v_, s_, L_, r_):
        return shade_specular(t4, brdf, n_, v_, s_, L_, r_)

    args = [a.clone().requires_grad_() for a in (n, v, spec, light, r)]
    assert gradcheck(f, args, atol=1e-6)


def test_eager_path_works_in_chunks(textures, monkeypatch):
    """Without the kernel, shade_specular runs the eager body on at most _CHUNK pixels at
    a time (bounded memory for a whole frame), with the same result."""
    brdf, tex = textures["ggx_rough"]
    n, v, spec, light, r = inputs(F64, 8, True)
    monkeypatch.setenv("TORCH_SH_NO_EXT", "1")
    whole = _shade_eager(tex, brdf, n, v, spec, light, r, None, 8)
    sizes = []
    real = sh_specular._specular_in_charts

    def spy(texture, normal, *a):
        sizes.append(normal.shape[0])
        return real(texture, normal, *a)

    monkeypatch.setattr(sh_specular, "_specular_in_charts", spy)
    monkeypatch.setattr(sh_specular, "_CHUNK", 64)
    out = shade_specular(tex, brdf, n, v, spec, light, r)
    assert max(sizes) <= 64 and sum(sizes) == n.shape[0] and len(sizes) > 1
    torch.testing.assert_close(out, whole, atol=1e-12 * float(whole.abs().max()), rtol=0)
