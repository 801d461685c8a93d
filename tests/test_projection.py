import math
import subprocess
import sys
import time
import warnings

import numpy as np
import pytest
import torch
from torch.autograd import gradcheck

from tests.conftest import TOL, random_dirs
from tests.oracle import projection_numpy as poracle
from tests.oracle import sh_numpy as oracle
from torch_sh import projection as P
from torch_sh.basis import sh_basis, sh_eval
from torch_sh.projection import (
    Projector,
    angular_directions,
    angular_solid_angles,
    cube_directions,
    cube_solid_angles,
    latlong_directions,
    latlong_solid_angles,
    project_angular,
    project_cubemap,
    project_function,
    project_latlong,
    project_samples,
    render_angular,
    render_cubemap,
    render_latlong,
)

F64 = torch.float64
# several exactness tests project tiny maps at orders they do not resolve, on purpose
pytestmark = pytest.mark.filterwarnings(r"ignore:l_max = \d+ exceeds:UserWarning")


def rand_coeffs(C, L, seed=0, batch=()):
    g = torch.Generator().manual_seed(seed)
    c = torch.randn(*batch, C, (L + 1) ** 2, generator=g, dtype=F64)
    return c / c.norm(dim=-1, keepdim=True)


def sky_sun(d, sun=(0.3, 0.5, 0.8), width=8.0):
    """Smooth procedural environment (C = 3): sky gradient + ground + a broad sun lobe."""
    s = torch.tensor(sun, dtype=d.dtype)
    s = s / s.norm()
    z = d[..., 2]
    lobe = torch.exp(width * ((d * s).sum(-1) - 1))
    base = torch.stack([0.3 + 0.2 * z, 0.4 + 0.3 * z, 0.6 + 0.4 * z], 0)
    return base + torch.stack([3 * lobe, 2.5 * lobe, 2 * lobe], 0)


# --------------------------------------------------------------------------- geometry
def test_geometry_matches_oracle():
    torch.testing.assert_close(latlong_directions(5, 12), torch.from_numpy(
        oracle.latlong_directions(5, 12)), rtol=0, atol=1e-15)
    torch.testing.assert_close(latlong_solid_angles(5, 12), torch.from_numpy(
        oracle.latlong_solid_angles(5, 12)), rtol=0, atol=1e-15)
    torch.testing.assert_close(cube_directions(5), torch.from_numpy(oracle.cube_directions(5)),
                               rtol=0, atol=1e-15)
    torch.testing.assert_close(cube_solid_angles(5), torch.from_numpy(
        oracle.cube_solid_angles(5)), rtol=0, atol=1e-15)
    d, mask = angular_directions(9)
    ref, inside = oracle.angular_directions(9)
    torch.testing.assert_close(d[torch.from_numpy(inside)], torch.from_numpy(ref[inside]),
                               rtol=0, atol=1e-14)
    assert bool(mask[torch.from_numpy(inside)].all())


def test_cube_orientation_table():
    """Spot checks of the docstring table: face centres and the first texel of +X and +Z."""
    S = 4
    d = cube_directions(S)
    c = (S // 2 - 1, S // 2)
    centres = d[:, c[0]:c[1] + 1, c[0]:c[1] + 1].mean((1, 2))
    torch.testing.assert_close(torch.nn.functional.normalize(centres, dim=-1),
                               torch.tensor([[1.0, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0],
                                             [0, 0, 1], [0, 0, -1]], dtype=F64))
    a = b = 2 * 0.5 / S - 1  # texel (0, 0)
    for f, v in [(0, (1, a, -b)), (1, (-1, -a, -b)), (2, (-a, 1, -b)), (3, (a, -1, -b)),
                 (4, (b, a, 1)), (5, (-b, a, -1))]:
        e = torch.tensor(v, dtype=F64)
        torch.testing.assert_close(d[f, 0, 0], e / e.norm(), rtol=0, atol=1e-15)


@pytest.mark.parametrize("S", [1, 2, 3, 6, 7])
def test_angular_solid_angles_exact_vs_adaptive_quadrature(S):
    ref = poracle.angular_solid_angles_exact(S)
    torch.testing.assert_close(angular_solid_angles(S), torch.from_numpy(ref), rtol=0,
                               atol=1e-13)


@pytest.mark.parametrize("S", [4, 33, 128, 301])
def test_solid_angles_sum_to_4pi(S):
    assert abs(float(angular_solid_angles(S).sum()) - 4 * math.pi) < 1e-12
    assert abs(float(cube_solid_angles(S).sum()) - 4 * math.pi) < 1e-12
    assert abs(float(latlong_solid_angles(S, 2 * S).sum()) - 4 * math.pi) < 1e-12
    # the pixel-centre rule the exact integration replaces is off by O(1/S):
    mid = oracle.angular_solid_angles(S).sum() - 4 * math.pi
    assert abs(mid) > 1e-6


# --------------------------------------------------------------------------- oracle
def test_latlong_vs_oracle_and_plain_sum():
    g = torch.Generator().manual_seed(1)
    env = torch.rand(2, 3, 12, 24, generator=g, dtype=F64) * 5
    c = project_latlong(env, 7)
    assert c.shape == (2, 3, 64)
    for b in range(2):
        ref = oracle.project_latlong(env[b].numpy(), 7)
        torch.testing.assert_close(c[b], torch.from_numpy(ref), rtol=0, atol=1e-12)
        plain = poracle.plain_latlong_sum(env[b].numpy(), 7)
        torch.testing.assert_close(c[b], torch.from_numpy(plain), rtol=0, atol=1e-12)


@pytest.mark.parametrize("HW", [(6, 10), (5, 7), (3, 1)])
def test_latlong_fft_aliasing_is_exact(HW):
    """W <= 2 l_max: modes m > W/2 fold onto the rfft output; still the plain sum."""
    env = torch.rand(2, *HW, generator=torch.Generator().manual_seed(2), dtype=F64)
    torch.testing.assert_close(project_latlong(env, 9),
                               torch.from_numpy(poracle.plain_latlong_sum(env.numpy(), 9)),
                               rtol=0, atol=1e-12)


def test_cubemap_vs_oracle():
    env = torch.rand(2, 6, 3, 5, 5, generator=torch.Generator().manual_seed(3), dtype=F64)
    c = project_cubemap(env, 6)
    assert c.shape == (2, 3, 49)
    for b in range(2):
        ref = oracle.project_cubemap(env[b].numpy(), 6)
        torch.testing.assert_close(c[b], torch.from_numpy(ref), rtol=0, atol=1e-12)


def test_angular_vs_oracle():
    env = torch.rand(3, 7, 7, generator=torch.Generator().manual_seed(4), dtype=F64)
    c = project_angular(env, 5)
    ref = poracle.project_angular_exact(env.numpy(), 5)
    torch.testing.assert_close(c, torch.from_numpy(ref), rtol=0, atol=1e-12)


def test_procedural_maps_vs_oracle_every_layout():
    L = 4
    env = sky_sun(latlong_directions(16, 32).permute(2, 0, 1).permute(1, 2, 0))
    torch.testing.assert_close(project_latlong(env, L), torch.from_numpy(
        oracle.project_latlong(env.numpy(), L)), rtol=0, atol=1e-12)
    cube = sky_sun(cube_directions(6)).permute(1, 0, 2, 3)          # (6, C, S, S)
    torch.testing.assert_close(project_cubemap(cube, L), torch.from_numpy(
        oracle.project_cubemap(cube.numpy(), L)), rtol=0, atol=1e-12)


def test_chunked_paths_equal_cached(monkeypatch):
    env = torch.rand(3, 10, 20, generator=torch.Generator().manual_seed(5), dtype=F64)
    cube = torch.rand(6, 2, 6, 6, generator=torch.Generator().manual_seed(6), dtype=F64)
    ang = torch.rand(2, 9, 9, generator=torch.Generator().manual_seed(7), dtype=F64)
    ref = (project_latlong(env, 5), project_cubemap(cube, 5), project_angular(ang, 5))
    monkeypatch.setattr(P, "_FFT_CHUNK", 20 * 3 * 3)       # 3 rows per FFT block
    monkeypatch.setattr(P, "_TABLE_BUDGET", 0)             # no cached table
    monkeypatch.setattr(P, "CHUNK_ELEMENTS", 7 * 36)      # 256-pixel blocks
    P._pixel_table.cache_clear()
    try:
        got = (project_latlong(env, 5), project_cubemap(cube, 5), project_angular(ang, 5))
    finally:
        P._pixel_table.cache_clear()
    for a, b in zip(got, ref):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-13)


# --------------------------------------------------------------------------- round trips
# Stated bounds for a unit-norm band-4 function at resolution n (H = n, W = 2n; S = n):
# the pixel-centre rule is second order, max |Δc| ≤ k / n² with k = 2.5 (lat-long),
# 0.4 (cube), 7.0 (angular) (largest measured over 30 random functions: 2.06, 0.33, 5.88).
BOUND = {"latlong": 2.5, "cube": 0.4, "angular": 7.0}


def _round_trip(layout, c, n, L):
    if layout == "latlong":
        return project_latlong(render_latlong(c, n, 2 * n), L)
    if layout == "cube":
        return project_cubemap(render_cubemap(c, n), L)
    return project_angular(render_angular(c, n), L)


@pytest.mark.parametrize("layout", ["latlong", "cube", "angular"])
def test_round_trip_band_limited(layout):
    c = rand_coeffs(3, 4, seed=8)
    errs = [(_round_trip(layout, c, n, 4) - c).abs().max().item() for n in (24, 48)]
    assert errs[1] <= BOUND[layout] / 48 ** 2, errs
    assert 3.5 < errs[0] / errs[1] < 4.5, errs  # second order


def test_round_trip_project_function_exact():
    c = rand_coeffs(2, 6, seed=9)
    got = project_function(lambda d: sh_eval(c, d), 6, n=7)
    torch.testing.assert_close(got, c, rtol=0, atol=1e-13)
    # higher bands of fn are exactly orthogonal to the bands kept when n is large enough
    c8 = rand_coeffs(1, 8, seed=10)[0]
    got = project_function(lambda d: sh_basis(d, 8) @ c8, 3, n=6)   # 8 + 3 < 12
    torch.testing.assert_close(got, c8[:16], rtol=0, atol=1e-13)
    assert got.shape == (16,)


def test_layout_consistency():
    """One procedural environment in the three layouts: same coefficients within the
    midpoint-rule error (measured 2e-3 for the lobe at n = 64)."""
    L = 4
    ll = project_latlong(sky_sun(latlong_directions(64, 128)).squeeze(), L)
    cube = project_cubemap(sky_sun(cube_directions(64)).permute(1, 0, 2, 3), L)
    d, mask = angular_directions(96)
    ang = project_angular(sky_sun(d) * mask, L)
    ref = torch.from_numpy(oracle.project_function(
        lambda x: sky_sun(torch.from_numpy(x)).T.numpy(), L, 48))
    for c in (ll, cube, ang):
        assert (c - ref).abs().max() < 4e-3
    torch.testing.assert_close(ll, cube, rtol=0, atol=4e-3)


def test_cube_latlong_resampling_round_trip():
    """A lat-long map resampled (bilinear) at the cube texel directions projects to the
    lat-long coefficients: checks the stated orientation against the lat-long layout."""
    L, H = 3, 128
    env = sky_sun(latlong_directions(H, 2 * H), width=3.0)         # (3, H, 2H)
    d = cube_directions(32)
    theta = torch.acos(d[..., 2].clamp(-1, 1))
    phi = torch.remainder(torch.atan2(d[..., 1], d[..., 0]), 2 * math.pi)
    x = phi / math.pi - 1                                           # grid_sample coords
    y = 2 * theta / math.pi - 1
    grid = torch.stack([x, y], -1)                                  # (6, S, S, 2)
    pad = torch.cat([env[..., -1:], env, env[..., :1]], -1)         # wrap in longitude
    scale = (2 * H) / (2 * H + 2)
    grid = grid * torch.tensor([scale, 1.0], dtype=F64)
    cube = torch.nn.functional.grid_sample(pad.expand(6, -1, -1, -1), grid,
                                           mode="bilinear", padding_mode="border",
                                           align_corners=False)     # (6, 3, S, S)
    torch.testing.assert_close(project_cubemap(cube, L), project_latlong(env, L),
                               rtol=0, atol=2e-3)
    # a mirrored face order would not agree
    wrong = project_cubemap(cube[[1, 0, 2, 3, 4, 5]], L)
    assert (wrong - project_latlong(env, L)).abs().max() > 0.05


# --------------------------------------------------------------------------- HDR
def _sun_map(H, W):
    d = latlong_directions(H, W)
    sky = 1 + 0.5 * d[..., 1] + 0.3 * d[..., 0] * d[..., 1] + 0.2 * d[..., 1] * d[..., 2]
    sun = (d[..., 0] > math.cos(0.05)).to(F64) * 1e5     # symmetric about φ = 0
    return sky, sun


@pytest.mark.parametrize("precise", [False, True])
def test_hdr_sun_float32_keeps_small_coefficients(precise):
    """A 10⁵ sun on the +x axis contributes nothing to the sin (m < 0) coefficients: they
    come from the sky alone (|c| ~ 1). float32 vs float64 on the same float32 map."""
    L = 8
    sky, sun = _sun_map(128, 256)
    env = (sky + sun)[None].float()
    c64 = project_latlong(env.double(), L)
    c32 = project_latlong(env, L, precise=precise).double()
    neg = torch.tensor([m < 0 for l in range(L + 1) for m in range(-l, l + 1)])
    err = (c32 - c64).abs()
    scale = c64.abs().max()
    assert err.max() <= 4e-7 * scale                    # all coefficients: ~eps32 of the sun
    small = project_latlong(sky[None], L)[:, neg].abs().max()
    # stated: default (float32 FFT) ≤ 1e-4 · |small|, precise ≤ 1e-6 · |small|
    assert err[:, neg].max() <= (1e-6 if precise else 1e-4) * small, err[:, neg].max()
    cube = torch.zeros(6, 1, 16, 16, dtype=torch.float32)
    cube[..., :] = 1.0
    cube[0, 0, 7:9, 7:9] = 1e5
    torch.testing.assert_close(project_cubemap(cube, L).double(),
                               project_cubemap(cube.double(), L), rtol=2e-7, atol=2e-7)


def test_memory_4k_latlong_stays_in_budget():
    """2048 x 4096 x 3 float32 at l_max = 16: the peak RSS growth stays under 400 MB (an
    (H·W × K) float32 table alone would be 9.7 GB)."""
    code = (
        "import resource, torch\n"
        "from torch_sh.projection import project_latlong\n"
        "env = torch.rand(3, 2048, 4096)\n"
        "project_latlong(env[:, :64, :128].contiguous(), 16)\n"
        "base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
        "c = project_latlong(env, 16)\n"
        "assert torch.isfinite(c).all()\n"
        "print((resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base) / 1024)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, check=True)
    assert float(out.stdout.strip()) < 400, out.stdout


# --------------------------------------------------------------------------- samples
def test_project_samples_quadrature_vs_oracle():
    d = random_dirs(500, seed=11)
    v = torch.rand(500, 3, generator=torch.Generator().manual_seed(12), dtype=F64)
    w = torch.rand(500, generator=torch.Generator().manual_seed(13), dtype=F64)
    c = project_samples(d, v, 5, weights=w)
    ref = oracle.project_samples(d.numpy(), v.numpy(), w.numpy(), 5)
    torch.testing.assert_close(c, torch.from_numpy(ref), rtol=0, atol=1e-12)
    c_default = project_samples(d, v, 5)
    ref = oracle.project_samples(d.numpy(), v.numpy(), np.full(500, 4 * math.pi / 500), 5)
    torch.testing.assert_close(c_default, torch.from_numpy(ref), rtol=0, atol=1e-12)


def test_lstsq_equals_quadrature_on_exact_rule():
    dirs, w = oracle.gauss_legendre_sphere(6, 12)        # exact for degree ≤ 5 + 5 < 12
    d, w = torch.from_numpy(dirs), torch.from_numpy(w)
    v = torch.rand(d.shape[0], 2, generator=torch.Generator().manual_seed(14), dtype=F64)
    q = project_samples(d, v, 5, weights=w)
    ls = project_samples(d, v, 5, weights=w, method="lstsq")
    torch.testing.assert_close(ls, q, rtol=0, atol=1e-12)


def test_lstsq_beats_quadrature_on_scattered_samples():
    """Non-uniform samples (clustered toward +z) of a band-4 function: least squares
    recovers it; Monte-Carlo quadrature with equal weights is biased."""
    c = rand_coeffs(1, 4, seed=15)
    g = torch.Generator().manual_seed(16)
    d = torch.randn(400, 3, generator=g, dtype=F64)
    d[:, 2] = d[:, 2].abs() + 0.5
    d = torch.nn.functional.normalize(d, dim=-1)
    v = sh_eval(c, d)
    q = project_samples(d, v, 4)
    ls = project_samples(d, v, 4, method="lstsq")
    err_q, err_ls = (q - c).norm(), (ls - c).norm()
    assert err_ls < 1e-8 and err_ls < 1e-5 * err_q  # exact up to cond · eps


def test_lstsq_fewer_samples_than_coefficients():
    """Underdetermined (N < K): refused up front with ridge = 0 (with the ways out), warned
    with ridge > 0."""
    d = random_dirs(10, seed=17)
    v = torch.rand(10, 3, generator=torch.Generator().manual_seed(18), dtype=F64)
    with pytest.raises(ValueError, match=r"underdetermined: 10 samples for K = 25 .*ridge > 0, "
                                         r"l_max <= 2"):
        project_samples(d, v, 4, method="lstsq")
    with pytest.warns(UserWarning, match="underdetermined"):
        c = project_samples(d, v, 4, method="lstsq", ridge=1e-3)
    assert c.shape == (3, 25) and torch.isfinite(c).all()
    # ridge → the fit still interpolates the samples closely
    fit = sh_basis(d, 4) @ c.T
    assert (fit - v).abs().max() < 0.1


def test_lstsq_ill_conditioned_warns():
    # samples on a thin cap: the Gram matrix is nearly singular but not numerically so
    g = torch.Generator().manual_seed(19)
    d = torch.randn(300, 3, generator=g, dtype=F64)
    d[:, 2] = d[:, 2].abs() + 6
    d = torch.nn.functional.normalize(d, dim=-1)
    v = torch.ones(300, 1, dtype=F64)
    with pytest.warns(UserWarning, match="condition number"):
        project_samples(d, v, 3, method="lstsq")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        project_samples(d, v, 3, method="lstsq", ridge=1e-2)


def test_project_samples_batched_and_errors():
    d = random_dirs(64, seed=20).reshape(2, 32, 3)
    v = torch.rand(2, 32, 3, generator=torch.Generator().manual_seed(21), dtype=F64)
    c = project_samples(d, v, 2)
    for b in range(2):
        torch.testing.assert_close(c[b], project_samples(d[b], v[b], 2))
    shared = project_samples(d[0], v, 2)                 # dirs broadcast over the batch
    torch.testing.assert_close(shared[1], project_samples(d[0], v[1], 2))
    with pytest.raises(ValueError, match="method must be one of"):
        project_samples(d, v, 2, method="lsq")
    with pytest.raises(ValueError, match="share N"):
        project_samples(d, v[:, :5], 2)
    with pytest.raises(ValueError, match="ridge"):
        project_samples(d, v, 2, method="lstsq", ridge=-1.0)
    with pytest.raises(TypeError):
        project_samples(d, v.float(), 2)


# --------------------------------------------------------------------------- autograd
def test_gradcheck_projections():
    g = torch.Generator().manual_seed(22)
    env = torch.rand(2, 4, 6, generator=g, dtype=F64, requires_grad=True)
    assert gradcheck(lambda e: project_latlong(e, 3), (env,))
    cube = torch.rand(6, 1, 3, 3, generator=g, dtype=F64, requires_grad=True)
    assert gradcheck(lambda e: project_cubemap(e, 2), (cube,))
    ang = torch.rand(1, 5, 5, generator=g, dtype=F64, requires_grad=True)
    assert gradcheck(lambda e: project_angular(e, 2), (ang,))


def test_gradcheck_samples_and_render():
    d = random_dirs(30, seed=23)
    v = torch.rand(30, 2, generator=torch.Generator().manual_seed(24), dtype=F64,
                   requires_grad=True)
    assert gradcheck(lambda x: project_samples(d, x, 2), (v,))
    assert gradcheck(lambda x: project_samples(d, x, 2, method="lstsq", ridge=0.1), (v,))
    c = rand_coeffs(2, 2, seed=25).requires_grad_()
    assert gradcheck(lambda x: render_latlong(x, 3, 5), (c,))
    assert gradcheck(lambda x: render_cubemap(x, 2), (c,))
    assert gradcheck(lambda x: render_angular(x, 3), (c,))


# --------------------------------------------------------------------------- rendering
def test_render_matches_sh_eval():
    c = rand_coeffs(3, 5, seed=26, batch=(2,))
    img = render_latlong(c, 7, 9)
    ref = torch.einsum("bck,hwk->bchw", c, sh_basis(latlong_directions(7, 9), 5))
    torch.testing.assert_close(img, ref, rtol=0, atol=1e-13)
    cube = render_cubemap(c, 3)
    assert cube.shape == (2, 6, 3, 3, 3)
    ref = torch.einsum("bck,fijk->bfcij", c, sh_basis(cube_directions(3), 5))
    torch.testing.assert_close(cube, ref, rtol=0, atol=1e-13)
    d, mask = angular_directions(5)
    ref = torch.einsum("bck,ijk->bcij", c, sh_basis(d, 5)) * mask
    torch.testing.assert_close(render_angular(c, 5), ref, rtol=0, atol=1e-13)
    assert render_latlong(c.float(), 4, 8).dtype == torch.float32


# --------------------------------------------------------------------------- module
@pytest.mark.parametrize("layout,size,shape", [("latlong", (6, 12), (2, 3, 6, 12)),
                                               ("cube", 4, (6, 3, 4, 4)),
                                               ("angular", 5, (3, 5, 5))])
def test_projector_equals_function(layout, size, shape, dtype):
    env = torch.rand(*shape, generator=torch.Generator().manual_seed(27), dtype=dtype)
    mod = Projector(layout, 4, size)
    fn = {"latlong": project_latlong, "cube": project_cubemap, "angular": project_angular}
    torch.testing.assert_close(mod(env), fn[layout](env, 4), rtol=0, atol=TOL[dtype])
    assert mod.state_dict() == {} and layout in repr(mod)
    with pytest.raises(ValueError):
        mod(torch.rand(3, 7, 7, dtype=dtype) if layout != "cube" else torch.rand(6, 3, 5, 5))


def test_input_errors():
    with pytest.raises(TypeError):
        project_latlong(torch.zeros(3, 4, 8, dtype=torch.int64), 2)
    with pytest.raises(ValueError):
        project_latlong(torch.zeros(4, 8), 2)
    with pytest.raises(ValueError, match=r"\(\*, 6, C, S, S\)"):
        project_cubemap(torch.zeros(5, 3, 4, 4), 2)
    with pytest.raises(ValueError):
        project_angular(torch.zeros(3, 4, 5), 2)
    with pytest.raises(ValueError, match="layout must be one of"):
        Projector("sphere", 2, 4)
    with pytest.raises(ValueError):
        render_latlong(torch.zeros(3, 9), 0, 4)


def test_empty_batch():
    assert project_latlong(torch.zeros(0, 3, 4, 8), 2).shape == (0, 3, 9)
    assert project_samples(torch.zeros(0, 3, dtype=F64), torch.zeros(0, 2, dtype=F64),
                           2).shape == (2, 9)


# --------------------------------------------------------------------------- real data
def _band_norms(c):
    return torch.stack([c[..., l * l:(l + 1) ** 2].norm(dim=-1) for l in range(3)], -1)


@pytest.mark.realdata
def test_realdata_every_map_projects_finitely(envmaps):
    from torch_sh.io import load_envmap
    files = sorted(p for p in envmaps.iterdir() if p.suffix in (".hdr", ".exr"))
    assert len(files) >= 6
    for f in files:
        layout = "angular" if "probe" in f.name else None
        env, lay = load_envmap(f, layout=layout)
        fn = {"latlong": project_latlong, "angular": project_angular,
              "cube": project_cubemap}[lay]
        c = fn(env, 4)
        assert c.shape == (3, 25) and torch.isfinite(c).all(), f.name
        assert (c[:, 0] > 0).all(), f.name


@pytest.mark.realdata
def test_realdata_grace_band_energies_agree(envmaps):
    """grace_latlong.exr and grace_probe.hdr: same scene, another scale and frame. Band
    norms ||L_l|| (rotation invariant) in the ratios of SOURCES.md, and each file's values
    within 1% of the numbers there (probe: computed there with pixel-centre weights)."""
    from torch_sh.io import load_envmap
    ll = project_latlong(load_envmap(envmaps / "grace_latlong.exr").pixels.double(), 2)
    pr = project_angular(load_envmap(envmaps / "grace_probe.hdr", "angular").pixels.double(), 2)
    n_ll, n_pr = _band_norms(ll), _band_norms(pr)
    ref_ll = torch.tensor([[0.0794, 0.0598, 0.0682], [0.0439, 0.0399, 0.0333],
                           [0.0544, 0.0664, 0.0613]], dtype=F64)
    ref_pr = torch.tensor([[2.5386, 1.9150, 2.1792], [1.4053, 1.2770, 1.0647],
                           [1.7401, 2.1257, 1.9620]], dtype=F64)
    torch.testing.assert_close(n_ll, ref_ll, rtol=1e-2, atol=0)
    torch.testing.assert_close(n_pr, ref_pr, rtol=1e-2, atol=0)
    r_ll = n_ll / n_ll[:, :1]
    r_pr = n_pr / n_pr[:, :1]
    torch.testing.assert_close(r_ll, r_pr, rtol=2e-2, atol=0)


def test_project_envmap_dispatches_by_layout():
    from torch_sh.projection import project_envmap

    g = torch.Generator().manual_seed(0)
    maps = {"latlong": torch.rand(3, 8, 16, generator=g, dtype=torch.float64),
            "angular": torch.rand(3, 8, 8, generator=g, dtype=torch.float64),
            "cube": torch.rand(6, 3, 4, 4, generator=g, dtype=torch.float64)}
    fns = {"latlong": project_latlong, "angular": project_angular, "cube": project_cubemap}
    for layout, env in maps.items():
        torch.testing.assert_close(project_envmap(env, layout, 2), fns[layout](env, 2))
    with pytest.raises(ValueError, match="one of"):
        project_envmap(maps["latlong"], "equirect", 2)


# --------------------------------------------------------------------------- hardening
def test_geometry_getters_return_copies():
    """Issue 11 item 2: the getters hand out copies; changing one changes no later call."""
    S, H, W = 13, 11, 22                       # sizes no other test caches first
    ones = torch.ones(6, 1, S, S, dtype=F64)
    ref_cube = project_cubemap(ones, 0)
    om = cube_solid_angles(S)
    om /= om.sum()
    cube_directions(S).zero_()
    torch.testing.assert_close(project_cubemap(ones, 0), ref_cube, rtol=0, atol=0)
    assert abs(float(cube_solid_angles(S).sum()) - 4 * math.pi) < 1e-12
    assert float(cube_directions(S).norm(dim=-1).min()) > 0.999
    angular_solid_angles(S).zero_()
    d, mask = angular_directions(S)
    d.zero_()
    mask.zero_()
    c = torch.zeros(1, 9, dtype=F64)
    c[0, 0] = 1.0
    assert float(render_angular(c, S).abs().max()) > 0.2      # not zeroed by the caller
    assert abs(float(angular_solid_angles(S).sum()) - 4 * math.pi) < 1e-12
    ll = latlong_solid_angles(H, W)
    ll.mul_(2)                                  # its own storage: writable, no effect
    assert abs(float(latlong_solid_angles(H, W).sum()) - 4 * math.pi) < 1e-12
    latlong_directions(H, W).zero_()
    env = torch.ones(1, H, W, dtype=F64)
    assert abs(float(project_latlong(env, 0)[0, 0]) - math.sqrt(4 * math.pi)) < 1e-12


def test_cached_tables_are_not_copied_per_call(monkeypatch):
    """The hot paths read the cached tensors (a copy per call would slow them)."""
    env = torch.rand(6, 3, 8, 8, dtype=F64)
    project_cubemap(env, 3)
    calls = []
    real = torch.Tensor.clone
    monkeypatch.setattr(torch.Tensor, "clone", lambda t, *a, **k: calls.append(1) or real(t))
    project_cubemap(env, 3)
    project_angular(env[0], 2)
    project_latlong(env[0], 2)
    assert not calls
    # the caches serve the same tensors again (no copy per lookup)
    assert P._pixel_table("cube", 8, 3) is P._pixel_table("cube", 8, 3)
    assert P._latlong_tables(3, 8, 2)[0] is P._latlong_tables(3, 8, 2)[0]
    assert P._pixel_geometry("cube", 8)[0].data_ptr() == P._cube_geometry(8)[0].data_ptr()


def test_lstsq_memory_checked_up_front():
    """Item 14: 100 samples at l_max = 200 would need a 12 GiB Gram matrix: refused at once
    with the estimate and the ways out."""
    d = random_dirs(100, seed=30)
    v = torch.rand(100, 1, dtype=F64)
    t = time.perf_counter()
    with pytest.raises(ValueError, match=r"(?s)12.2 GiB.*quadrature.*MEMORY_BUDGET"):
        project_samples(d, v, 200, method="lstsq")
    assert time.perf_counter() - t < 1.0


def test_latlong_resolution_warning_and_memory_budget():
    """Item 14: orders above what the map resolves warn; tables over the budget refuse."""
    env = torch.rand(3, 16, 32, dtype=F64)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        project_latlong(env, 14)                 # 7/8 · 16 = 14: resolved
        project_cubemap(torch.rand(6, 1, 8, 8), 12)
        project_angular(torch.rand(1, 16, 16), 7)
    with pytest.warns(UserWarning, match=r"l_max = 15 exceeds l = 14.*16×32 lat-long"):
        project_latlong(env, 15)
    with pytest.warns(UserWarning, match="l = 12.*cube"):
        project_cubemap(torch.rand(6, 1, 8, 8), 13)
    with pytest.warns(UserWarning, match="l = 7.*angular"):
        project_angular(torch.rand(1, 16, 16), 8)
    with pytest.warns(UserWarning, match="exceeds"):
        Projector("latlong", 15, (16, 32))
    t = time.perf_counter()
    with pytest.raises(ValueError, match=r"(?s)512×1024 lat-long projection at l_max = 1000 "
                                         r"needs about 11.\d GiB.*MEMORY_BUDGET"):
        project_latlong(torch.rand(3, 512, 1024), 1000)
    with pytest.raises(ValueError, match="GiB"):
        render_latlong(torch.zeros(3, 1001 ** 2), 512, 1024)
    with pytest.raises(ValueError, match="GiB"):
        project_cubemap(torch.rand(6, 3, 4, 4), 1000)
    assert time.perf_counter() - t < 1.0


def test_latlong_memory_budget_is_a_knob(monkeypatch):
    monkeypatch.setattr(P, "MEMORY_BUDGET", 1 << 16)
    with pytest.raises(ValueError, match="budget"):
        project_latlong(torch.rand(1, 32, 64), 16)
    monkeypatch.setattr(P, "MEMORY_BUDGET", 2 << 30)
    assert project_latlong(torch.rand(1, 32, 64), 16).shape == (1, 289)


def test_caches_bounded_by_bytes(monkeypatch):
    """Item 15: every tensor cache holds at most its byte bound while sizes are swept; the
    values served after evictions are still right."""
    from torch_sh._cache import tensor_nbytes

    caches = (P._latlong_tables, P._pixel_table, P._pixel_geometry, P._cube_geometry,
              P._angular_geometry, P._latlong_geometry, P._angular_folded,
              P._angular_fold_geometry)
    bound = 1 << 20
    for cache in caches:
        cache.cache_clear()
        monkeypatch.setattr(cache, "max_bytes", bound)
    try:
        for n in (8, 16, 24, 32, 48, 64):
            env = torch.rand(1, n, 2 * n, dtype=F64)
            project_latlong(env, 32)
            project_cubemap(torch.rand(6, 1, n, n, dtype=F64), 8)
            project_angular(torch.rand(1, n, n, dtype=F64), 8)
            for cache in caches:
                assert cache.nbytes() <= bound, (cache.__name__, cache.nbytes())
        assert P._latlong_tables.cache_info().entries < 6     # evicted, not unbounded
        assert tensor_nbytes(P._latlong_tables.__wrapped__(64, 128, 32)) > bound // 2
        env = torch.rand(2, 8, 16, dtype=F64)                 # evicted size: recomputed
        torch.testing.assert_close(project_latlong(env, 4), torch.from_numpy(
            poracle.plain_latlong_sum(env.numpy(), 4)), rtol=0, atol=1e-12)
    finally:
        for cache in caches:
            cache.cache_clear()


def test_project_samples_empty_batch_and_no_samples():
    """Item 19: an empty batch gives an empty result; zero samples give zeros (quadrature)
    or the underdetermined error (lstsq)."""
    for method in ("quadrature", "lstsq"):
        c = project_samples(torch.zeros(0, 30, 3, dtype=F64), torch.zeros(0, 30, 2, dtype=F64),
                            2, method=method)
        assert c.shape == (0, 2, 9)
    c = project_samples(random_dirs(5), torch.zeros(4, 0, 5, 2, dtype=F64), 1)
    assert c.shape == (4, 0, 2, 4)
    assert project_samples(torch.zeros(0, 3), torch.zeros(0, 2), 2).abs().sum() == 0
    with pytest.raises(ValueError, match="0 samples"):
        project_samples(torch.zeros(0, 3), torch.zeros(0, 2), 2, method="lstsq")


def test_dtype_policy():
    """Item 20: half types work in every layout (float32 inside, input dtype out); mixed
    floating dtypes raise naming both; integers list the accepted dtypes."""
    g = torch.Generator().manual_seed(31)
    ll = torch.rand(3, 16, 32, generator=g)
    cube = torch.rand(6, 3, 8, 8, generator=g)
    ang = torch.rand(3, 16, 16, generator=g)
    d, v = random_dirs(200, dtype=torch.float32), torch.rand(200, 3, generator=g)
    c = rand_coeffs(3, 3).float()
    for half, tol in ((torch.float16, 2e-3), (torch.bfloat16, 1.6e-2)):
        for fn, x in ((project_latlong, ll), (project_cubemap, cube), (project_angular, ang)):
            got = fn(x.to(half), 3)
            assert got.dtype == half
            ref = fn(x.to(half).float(), 3)
            torch.testing.assert_close(got.float(), ref, rtol=tol, atol=tol)
        got = project_samples(d.to(half), v.to(half), 3)
        assert got.dtype == half
        torch.testing.assert_close(got.float(), project_samples(d.to(half).float(),
                                                                v.to(half).float(), 3),
                                   rtol=tol, atol=tol)
        for fn, args in ((render_latlong, (8, 16)), (render_cubemap, (4,)),
                         (render_angular, (8,))):
            got = fn(c.to(half), *args)
            assert got.dtype == half
            torch.testing.assert_close(got.float(), fn(c.to(half).float(), *args),
                                       rtol=tol, atol=tol)
        assert Projector("latlong", 3, (16, 32))(ll.to(half)).dtype == half
    with pytest.raises(TypeError, match=r"dirs and weights .* torch.float64 and torch.float32"):
        project_samples(d.double(), v.double(), 2, weights=torch.ones(200))
    with pytest.raises(TypeError, match="float16, bfloat16, float32 or float64"):
        project_latlong(torch.zeros(3, 4, 8, dtype=torch.int32), 2)
    with pytest.raises(TypeError, match="bfloat16"):
        project_samples(d, torch.ones(200, 1, dtype=torch.bool), 2)


def test_degenerate_inputs_raise_value_error():
    """Item 21: our ValueErrors instead of torch's reshape / ZeroDivision / eigh errors."""
    with pytest.raises(ValueError, match="at least one pixel"):
        project_latlong(torch.rand(3, 0, 8), 2)
    with pytest.raises(ValueError, match="at least one pixel"):
        project_latlong(torch.rand(3, 8, 0), 2)
    with pytest.raises(ValueError, match="at least one pixel"):
        project_cubemap(torch.rand(6, 3, 0, 0), 2)
    with pytest.raises(ValueError, match="at least one pixel"):
        project_angular(torch.rand(3, 0, 0), 2)
    d = random_dirs(50, seed=32)
    d[3, 1] = float("nan")
    v = torch.rand(50, 1, dtype=F64)
    with pytest.raises(ValueError, match="dirs must be finite, got 1 NaN"):
        project_samples(d, v, 2, method="lstsq")
    w = torch.full((50,), 4 * math.pi / 50, dtype=F64)
    w[0] = math.inf
    with pytest.raises(ValueError, match="weights must be finite"):
        project_samples(random_dirs(50), v, 2, weights=w, method="lstsq")
    with pytest.raises(ValueError, match="non-negative weights"):
        project_samples(random_dirs(50), v, 2, weights=-w.clamp(max=1), method="lstsq")
    with pytest.raises(ValueError, match="do not broadcast"):
        project_samples(random_dirs(64).reshape(2, 32, 3), torch.rand(3, 32, 1, dtype=F64), 2)


def test_channel_last_latlong_is_refused():
    """Item 22: an (H, W, C) image would project as C = H maps of W = 3 columns."""
    img = torch.rand(64, 128, 3)
    with pytest.raises(ValueError, match=r"channels-last.*permute\(2, 0, 1\)"):
        project_latlong(img, 2)
    with pytest.raises(ValueError, match=r"channels-last.*movedim"):
        project_latlong(img[None], 2)
    with pytest.raises(ValueError, match="channels-last"):
        Projector("latlong", 2, (128, 3))(img)
    with pytest.raises(ValueError, match="channels-last"):
        project_angular(torch.rand(32, 32, 3), 2)
    assert project_latlong(img.permute(2, 0, 1), 2).shape == (3, 9)


# --------------------------------------------------------------------------- angular: D4 fold
@pytest.mark.parametrize("S", [1, 2, 3, 4, 7, 8, 17, 32])
def test_angular_folded_equals_unfolded(S):
    """Issue 13: the D4-folded table (one pixel per orbit of the square's 8 reflections)
    gives today's per-pixel sums, blocked and full-table, to 1e-12, odd S (axis and centre
    pixels) included."""
    env = torch.rand(2, 3, S, S, generator=torch.Generator().manual_seed(S), dtype=F64)
    vals = env.reshape(-1, S * S)
    for L in (0, 1, 2, 5, 8):
        got = project_angular(env, L).reshape(-1, (L + 1) ** 2)
        blocked = P._pixels_apply(vals, "angular", S, L, None)
        full = P._pixels_apply(vals, "angular", S, L, sh_basis(
            P._pixel_geometry("angular", S)[0], L) * P._pixel_geometry("angular", S)[1][:, None])
        for ref in (blocked, full):
            torch.testing.assert_close(got, ref, rtol=0, atol=1e-12 * float(ref.abs().max()))


def test_angular_table_cached_above_the_old_table_budget(monkeypatch):
    """Issue 13: a probe whose full table exceeds ``_TABLE_BUDGET`` (300² pixels at l_max 8:
    5.7M elements) was re-tabulated on every call; the folded table is computed once."""
    P._angular_folded.cache_clear()
    env = torch.rand(3, 300, 300, dtype=F64)
    first = project_angular(env, 8)
    calls = []
    real = P.sh_basis
    monkeypatch.setattr(P, "sh_basis", lambda *a, **k: calls.append(1) or real(*a, **k))
    again = project_angular(env, 8)
    assert not calls
    assert torch.equal(first, again)
    assert P._angular_folded.nbytes() <= P._angular_folded.max_bytes


def test_angular_folded_respects_its_cache_bound(monkeypatch):
    """A folded table larger than the cache's ``max_bytes`` is not built: the blocked path
    runs (same values), and nothing is stored beyond the bound."""
    env = torch.rand(2, 24, 24, generator=torch.Generator().manual_seed(2), dtype=F64)
    ref = project_angular(env, 6)
    P._angular_folded.cache_clear()
    n_t = P._angular_fold_geometry(24)[0].shape[1]                  # one pixel per orbit
    monkeypatch.setattr(P._angular_folded, "max_bytes", 8 * n_t * 49 - 1)  # < n_T·K·8
    try:
        assert P._angular_folded(24, 6) is None
        torch.testing.assert_close(project_angular(env, 6), ref, rtol=0,
                                   atol=1e-12 * float(ref.abs().max()))
        assert P._angular_folded.nbytes() <= P._angular_folded.max_bytes
        mod = P.Projector("angular", 6, 24)
        torch.testing.assert_close(mod(env), ref, rtol=0, atol=1e-12 * float(ref.abs().max()))
    finally:
        P._angular_folded.cache_clear()
