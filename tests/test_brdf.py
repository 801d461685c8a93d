"""BRDFs and BRDF SH textures vs the NumPy oracle, properties, autograd and bad input."""

import io
import math

import numpy as np
import pytest
import torch

from tests.conftest import TOL, random_dirs
from tests.oracle import brdf_numpy as OB
from tests.oracle import sh_numpy as O
from torch_sh.brdf import (
    GGX,
    BlinnPhong,
    BRDFTexture,
    CustomBRDF,
    Lambert,
    Phong,
    dir_to_parabolic,
    parabolic_to_dir,
    project_brdf,
    sample_brdf_texture,
)
from torch_sh.rotation import rotate_about_z

F64 = torch.float64
Y00 = 0.5 / math.sqrt(math.pi)


def upper(n, seed=0, dtype=F64, min_z=0.05):
    d = random_dirs(20 * n + 20, seed=seed)
    d = d[d[:, 2] > min_z][:n]
    return d.to(dtype)


def wo_at(theta, phi=0.0, dtype=F64):
    return torch.tensor([[math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi),
                          math.cos(theta)]], dtype=dtype)


def oracle_of(brdf):
    """The oracle's numpy BRDF with the same parts as ``brdf``: (N, P)."""
    if isinstance(brdf, GGX):
        return OB.ggx_parts(O.ggx, brdf.roughness)
    if isinstance(brdf, Phong):
        f = O.phong(brdf.exponent)
    elif isinstance(brdf, BlinnPhong):
        f = O.blinn_phong(brdf.exponent)
    else:
        f = O.lambert()
    return lambda wi, wo: f(wi, wo)[:, None]


def clamped_cosine_sh(l_max):
    """Coefficients of max(cos θ, 0)/π: b_l0 = A_l/π · √((2l+1)/(4π)) (Funk–Hecke with
    n = z: ∫ max(cos, 0) Y_lm = A_l Y_lm(z)), zero for m ≠ 0."""
    A = O.clamped_cosine_coeffs(l_max)
    b = np.zeros((l_max + 1) ** 2)
    for l in range(l_max + 1):
        b[l * l + l] = A[l] / math.pi * math.sqrt((2 * l + 1) / (4 * math.pi))
    return b


BRDFS = [Lambert(), Phong(1.5), Phong(20), Phong(200), BlinnPhong(30), GGX(0.05, 0.3),
         GGX(0.4, 0.04), GGX(1.0, 0.9)]
IDS = [repr(b) for b in BRDFS]


# ----------------------------------------------------------------------------- formulas
@pytest.mark.parametrize("brdf", BRDFS, ids=IDS)
def test_pointwise_vs_oracle(brdf, dtype):
    wi, wo = upper(200, 1), upper(200, 2)
    # put some wi near the mirror direction, where the lobes are sharp
    mirror = wo * torch.tensor([-1.0, -1.0, 1.0], dtype=F64)
    wi[:50] = torch.nn.functional.normalize(mirror[:50] + 0.02 * random_dirs(50, seed=3), dim=-1)
    wi[:50, 2] = wi[:50, 2].abs()
    ref = oracle_of(brdf)(wi.numpy(), wo.numpy())
    got = brdf(wi.to(dtype), wo.to(dtype))
    assert got.shape == (200, brdf.parts) and got.dtype == dtype
    err = np.abs(got.double().numpy() - ref) / np.abs(ref).max()
    tol = 10 * TOL[dtype]
    if isinstance(brdf, GGX):
        # the oracle's D uses (n·h)²(α² − 1) + 1, which cancels near the peak: its own
        # relative rounding error there is ~2 eps64 / α²
        tol = max(tol, 4 * np.finfo(np.float64).eps / brdf.alpha ** 2)
    assert err.max() <= tol


def test_ggx_combine_is_schlick():
    wi, wo = upper(100, 4), upper(100, 5)
    g = GGX(0.3, 0.04)
    f0 = torch.tensor([0.04, 0.5, 1.0], dtype=F64)
    got = g.combine(g(wi, wo), f0.expand(100, 3))
    ref = np.stack([O.ggx(0.3, float(c))(wi.numpy(), wo.numpy()) for c in f0], -1)
    assert np.abs(got.numpy() - ref).max() <= 1e-12 * np.abs(ref).max()
    assert g.part_weights(f0).shape == (3, 2)


@pytest.mark.parametrize("brdf", BRDFS, ids=IDS)
def test_zero_below_horizon_and_reciprocity(brdf):
    wi, wo = upper(100, 6), upper(100, 7)
    assert torch.allclose(brdf(wi, wo), brdf(wo, wi), rtol=1e-12, atol=0)
    down = wi * torch.tensor([1.0, 1.0, -1.0], dtype=F64)
    assert (brdf(down, wo) == 0).all() and (brdf(wi, down) == 0).all()
    assert (brdf(wi, wo) >= 0).all()


@pytest.mark.parametrize("brdf", [Phong(1), Phong(20), Phong(500), GGX(0.05, 1.0),
                                  GGX(0.3, 1.0), GGX(1.0, 1.0)], ids=repr)
def test_energy(brdf):
    """Albedo ∫ f cos dωi = b_00 / Y00 ≤ 1 (white furnace, f0 = 1: f = part0 + part1).
    (The (s+8)/(8π) Blinn–Phong normalisation is approximate: its albedo exceeds 1 at
    normal view, so it is not in this list.)"""
    wo = torch.cat([wo_at(t) for t in (0.0, 0.5, 1.0, 1.3, 1.5)])
    b = project_brdf(brdf, wo, 0)[..., 0] / Y00  # (5, P)
    albedo = b.sum(-1)
    assert (albedo <= 1 + 1e-12).all() and (albedo > 0).all()
    if isinstance(brdf, Phong):  # normalised: exactly 1 at normal view
        assert abs(albedo[0].item() - 1) < 1e-12
    if isinstance(brdf, GGX) and brdf.roughness <= 0.05:  # Smith loses little when smooth
        assert albedo[0] > 0.99


# ----------------------------------------------------------------------------- quadrature
@pytest.mark.parametrize("brdf", [Phong(2), Phong(20), BlinnPhong(50), GGX(0.4), GGX(1.0)],
                         ids=repr)
def test_projection_vs_bruteforce_hemisphere(brdf):
    """Smooth lobes: the oracle's Gauss–Legendre hemisphere rule (200 × 400, converged to
    ~1e-11 for these) vs the lobe-aligned rings, θo up to 69° (nearer grazing: below)."""
    L = 4
    dirs, w = OB.hemisphere_rule(200, 400)
    f = oracle_of(brdf)
    for theta, phi in [(0.2, 0.3), (0.9, 2.0), (1.2, -1.0)]:
        wo = wo_at(theta, phi)
        ref = OB.brdf_sh_bruteforce(f, wo[0].numpy(), L, dirs, w)
        got = project_brdf(brdf, wo, L)[0].numpy()
        assert np.abs(got - ref).max() <= 1e-7 * np.abs(ref).max(), (theta, phi)


@pytest.mark.parametrize("brdf", [Phong(200), GGX(0.05)], ids=repr)
def test_projection_vs_bruteforce_sharp(brdf):
    """Sharp lobes: the oracle's polar grid graded toward the mirror direction
    (α = π u³, 1200 × 128 midpoint nodes; it is converged to ~1e-7 here)."""
    L = 4
    f = oracle_of(brdf)
    for theta in (0.3, 1.0):
        wo = wo_at(theta, 0.7)
        r = wo[0].numpy() * np.array([-1.0, -1.0, 1.0])
        dirs, w = OB.graded_polar_rule(r, 1200, 128, math.pi, 3.0)
        ref = OB.brdf_sh_bruteforce(f, wo[0].numpy(), L, dirs, w)
        got = project_brdf(brdf, wo, L)[0].numpy()
        assert np.abs(got - ref).max() <= 1e-6 * np.abs(ref).max(), theta


def test_projection_converges_at_grazing():
    """Near grazing (θo = 85°) the default rule agrees with a 4× finer one."""
    wo = wo_at(math.radians(85), 0.2)
    for brdf in (Phong(20), GGX(0.3), BlinnPhong(200)):
        a = project_brdf(brdf, wo, 8)
        b = project_brdf(brdf, wo, 8, (160, 64))
        assert (a - b).abs().max() <= 1e-4 * b.abs().max(), brdf


def test_lambert_is_clamped_cosine():
    L = 6
    ref = torch.tensor(clamped_cosine_sh(L))
    b = project_brdf(Lambert(), torch.cat([wo_at(t, 1.0) for t in (0.0, 0.7, 1.5)]), L)
    assert (b[:, 0] - ref).abs().max() < 1e-13
    for reduced in (True, False):
        tex = BRDFTexture(Lambert(), L, 6, reduced=reduced, dtype=F64)
        flat = tex.table.reshape(1, ref.numel(), -1)[0].T  # (texels, K)
        assert (flat - ref).abs().max() < 1e-13


def test_zonal_at_normal_incidence():
    """wo ∥ n: f(·, wo) cos is symmetric about z, so only m = 0 survives (the tangent of a
    frame does not matter there)."""
    L = 6
    m0 = torch.tensor([i == l * l + l for l in range(L + 1) for i in range(l * l, (l + 1) ** 2)])
    z = torch.tensor([[0.0, 0.0, 1.0]], dtype=F64)
    for brdf in (Phong(30), BlinnPhong(10), GGX(0.2)):
        b = project_brdf(brdf, z, L)[0]
        assert b[:, ~m0].abs().max() < 1e-14 * b.abs().max()
        tex = BRDFTexture(brdf, L, 8, dtype=F64)
        assert tex.reduced
        assert tex.table[:, ~m0, 0].abs().max() < 1e-14 * b.abs().max()
        # any tangent: sample_any at azimuths of a vanishing tangential part agrees
        near = torch.tensor([[1e-9, 0.0, 1.0], [0.0, 1e-9, 1.0], [-1e-9, -1e-9, 1.0]], dtype=F64)
        s = tex.sample_any(near)
        assert (s - tex.sample_any(z)).abs().max() < 1e-8 * b.abs().max()


# ----------------------------------------------------------------------------- rotation
def test_rotate_about_z_matches_rotated_projection():
    """Isotropic: b(Rz(φ) wo0) = rotate_about_z(b(wo0), φ); the node sets are rotated with
    wo, so the two agree to rounding whatever the quadrature error."""
    L = 6
    for brdf in (Phong(10), BlinnPhong(40), GGX(0.3)):
        b0 = project_brdf(brdf, wo_at(0.8), L)
        for phi in (0.3, 2.0, -2.5):
            b = project_brdf(brdf, wo_at(0.8, phi), L)
            c, s = torch.tensor([math.cos(phi)], dtype=F64), torch.tensor([math.sin(phi)],
                                                                           dtype=F64)
            assert (rotate_about_z(b0, c, s) - b).abs().max() < 1e-12 * b.abs().max()


def test_rotate_about_z_vs_basis():
    """Y(Rz(φ) w) = rotate_about_z(Y(w), φ) with the oracle's basis (sign convention)."""
    L, phi = 5, 0.9
    w = random_dirs(20, seed=9).numpy()
    Rz = np.array([[math.cos(phi), -math.sin(phi), 0], [math.sin(phi), math.cos(phi), 0],
                   [0, 0, 1]])
    Y = torch.tensor(O.real_sh(w, L))
    YR = torch.tensor(O.real_sh(w @ Rz.T, L))
    c, s = torch.full((20,), math.cos(phi), dtype=F64), torch.full((20,), math.sin(phi), dtype=F64)
    # coefficients of f(Rz^-1 ·) for f = δ_w: the basis at Rz w
    assert (rotate_about_z(Y[:, None], c, s)[:, 0] - YR).abs().max() < 1e-13


# ----------------------------------------------------------------------------- textures
def test_parabolic_round_trip():
    d = upper(50, 10, min_z=0.0)
    uv = dir_to_parabolic(d)
    assert (uv.norm(dim=-1) <= 1 + 1e-15).all()
    assert (parabolic_to_dir(uv) - d).abs().max() < 1e-14
    below = torch.tensor([[0.6, 0.0, -0.8]], dtype=F64)
    assert torch.allclose(dir_to_parabolic(below), torch.tensor([[1.0, 0.0]], dtype=F64))


@pytest.mark.parametrize("brdf", [Phong(20), GGX(0.3), BlinnPhong(30)], ids=repr)
def test_full_texels_are_projections(brdf):
    L = 3
    tex = BRDFTexture(brdf, L, 6, reduced=False, dtype=F64)
    d = tex.texel_dirs()
    ref = project_brdf(brdf, d.reshape(-1, 3), L).permute(1, 2, 0).reshape(tex.table.shape)
    assert (tex.table - ref).abs().max() < 1e-14
    # sampling at texel centres returns the texels (bilinear weights 1, 0)
    s = tex.sample(d.reshape(-1, 3)).reshape(6, 6, brdf.parts, -1).permute(2, 3, 0, 1)
    inside = (d[..., 2] > 1e-3)  # rim/outside texels map back to the rim, not to the corner
    assert (s - tex.table)[..., inside].abs().max() < 1e-12 * ref.abs().max()


@pytest.mark.parametrize("brdf", [Phong(20), GGX(0.3)], ids=repr)
def test_full_and_reduced_agree(brdf):
    """At θo on the reduced nodes (u_j = j/(R−1)) and any φo, reduced.sample_any equals the
    full form's projection exactly. At random directions the full (bilinear) and reduced
    (linear in u, then rotated) textures agree with the projection up to interpolation
    errors that fall as O(h²): halving h divides them by about 4."""
    L = 4
    red = BRDFTexture(brdf, L, 17, dtype=F64)
    assert red.reduced
    u = torch.tensor([0.25, 0.5, 0.75, 0.9375], dtype=F64)  # nodes 4, 8, 12, 15 of 17
    phi = torch.tensor([0.4, 1.9, -2.2, 3.0], dtype=F64)
    d = parabolic_to_dir(torch.stack([u * phi.cos(), u * phi.sin()], -1))
    ref = project_brdf(brdf, d, L)
    assert (red.sample_any(d) - ref).abs().max() < 1e-12 * ref.abs().max()
    d = upper(300, 11, min_z=0.2)
    ref = project_brdf(brdf, d, L)
    scale = ref.abs().max()
    err = {}
    for R in (16, 32):
        full = BRDFTexture(brdf, L, R, reduced=False, dtype=F64)
        red = BRDFTexture(brdf, L, R + 1, dtype=F64)
        err[R] = ((full.sample(d) - ref).abs().max() / scale,
                  (red.sample_any(d) - ref).abs().max() / scale,
                  (full.sample(d) - red.sample_any(d)).abs().max() / scale)
    for k in range(3):
        assert err[32][k] < err[16][k] / 2.5, (k, err)
    assert err[32][0] < 0.1 and err[32][1] < 0.02, err


def test_reduced_sample_uses_only_cos():
    tex = BRDFTexture(Phong(10), 3, 16, dtype=F64)
    d = upper(10, 12)
    rotated = torch.stack([(1 - d[:, 2] ** 2).sqrt(), torch.zeros(10, dtype=F64), d[:, 2]], -1)
    assert torch.equal(tex.sample(d), tex.sample(rotated))
    assert torch.allclose(tex.sample_any(rotated), tex.sample(rotated), rtol=0, atol=1e-15)


def test_roughness_interpolation():
    L, R = 3, 8
    vals = [0.1, 0.3, 0.7, 1.0]
    tex = BRDFTexture(GGX(0.5, 0.04), L, R, roughness=vals, dtype=F64)
    assert tex.table.shape == (2, 16, 4, R)
    d = upper(30, 13)
    single = {r: BRDFTexture(GGX(r), L, R, dtype=F64).sample(d) for r in (0.3, 0.7)}
    r = torch.full((30,), 0.3, dtype=F64)
    assert (tex.sample(d, r) - single[0.3]).abs().max() < 1e-12
    r = torch.full((30,), 0.5, dtype=F64)  # half way between nodes 0.3 and 0.7
    mid = (single[0.3] + single[0.7]) / 2
    assert (tex.sample(d, r) - mid).abs().max() < 1e-12
    full = BRDFTexture(GGX(), L, 6, roughness=[0.2, 0.6], reduced=False, dtype=F64)
    assert full.table.shape == (2, 16, 2, 6, 6)
    one = BRDFTexture(GGX(0.6), L, 6, reduced=False, dtype=F64)
    r = torch.full((30,), 0.6, dtype=F64)
    assert (full.sample(d, r) - one.sample(d)).abs().max() < 1e-12
    with pytest.raises(ValueError, match=r"\[0.1, 1\]"):
        tex.sample(d, torch.full((30,), 0.05, dtype=F64))
    with pytest.raises(ValueError, match="roughness must have shape"):
        tex.sample(d, torch.full((29,), 0.5, dtype=F64))
    with pytest.raises(ValueError, match="roughness must be given"):
        tex.sample(d)


@pytest.mark.parametrize("reduced", [True, False])
def test_roughness_gradient_at_the_end_nodes(reduced):
    """Explicit blend of the two bracketing roughness nodes: at the lowest node and at 1.0
    d/d roughness is the end segment's slope (grid_sample's clamped border axis gave 0);
    gradcheck there (its central step leaves the range by 1e-6, within ROUGHNESS_SLACK,
    where the end segment is extrapolated)."""
    vals = [0.2, 0.5, 1.0]
    tex = BRDFTexture(GGX(0.5), 2, 6, roughness=vals, reduced=reduced, dtype=F64)
    wo = upper(3, 21, min_z=0.2)
    single = {r: BRDFTexture(GGX(r), 2, 6, reduced=reduced, dtype=F64).sample_any(wo)
              for r in vals}
    sample = tex.sample_any
    for r0, (a, b) in ((0.2, (0.2, 0.5)), (1.0, (0.5, 1.0))):
        r = torch.full((3,), r0, dtype=F64, requires_grad=True)
        (g,) = torch.autograd.grad(sample(wo, r).sum(), r)
        slope = (single[b] - single[a]).sum((1, 2)) / (b - a)
        torch.testing.assert_close(g, slope, rtol=1e-10, atol=1e-12)
        assert (g.abs() > 1e-3).all()
        table = tex.table.clone().requires_grad_()
        assert torch.autograd.gradcheck(
            lambda t, r, w: sample_brdf_texture(t, w, reduced=reduced, roughness=r,
                                                roughness_values=tex.roughness_values,
                                                rotate=reduced),
            (table, r, wo.clone().requires_grad_()))
    with pytest.raises(ValueError, match=r"\[0.2, 1\]"):
        sample(wo, torch.full((3,), 1.001, dtype=F64))


def test_shader_roughness_gradcheck_at_the_end_nodes():
    """Through the glossy path (specular_coefficients): roughness at 0.2 and at 1.0."""
    from torch_sh.shading.sh_specular import specular_coefficients

    tex = BRDFTexture(GGX(0.5), 2, 6, roughness=[0.2, 0.5, 1.0], dtype=F64)
    n = random_dirs(2, seed=31)
    v = torch.nn.functional.normalize(n + 0.4 * random_dirs(2, seed=32), dim=-1)
    for r0 in (0.2, 1.0):
        r = torch.full((2,), r0, dtype=F64, requires_grad=True)
        assert torch.autograd.gradcheck(lambda r: specular_coefficients(tex, n, v, r)[0], (r,))


def test_module_equals_function_and_shapes():
    tex = BRDFTexture(GGX(0.3), 3, 8, roughness=[0.2, 0.8])
    d = upper(24, 14, dtype=torch.float32).reshape(2, 3, 4, 3)
    r = torch.full((2, 3, 4), 0.5)
    out = tex.sample(d, r)
    assert out.shape == (2, 3, 4, 2, 16) and out.dtype == torch.float32
    fn = sample_brdf_texture(tex.table, d, reduced=True, roughness=r,
                             roughness_values=tex.roughness_values)
    assert torch.equal(out, fn) and torch.equal(tex(d, r), out)
    assert tex.sample(torch.zeros(0, 3), torch.zeros(0)).shape == (0, 2, 16)
    # float32 storage vs float64 build
    t64 = BRDFTexture(GGX(0.3), 3, 8, roughness=[0.2, 0.8], dtype=F64)
    ref = t64.sample(d.double(), r.double())
    assert (out.double() - ref).abs().max() <= TOL[torch.float32] * ref.abs().max()
    assert "reduced=True" in repr(tex) and tex.parts == 2 and tex.num_coeffs == 16


def test_truncate_and_band_limit():
    tex = BRDFTexture(Phong(50), 4, 8)
    t2 = tex.truncate(2)
    assert t2.l_max == 2 and torch.equal(t2.table, tex.table[:, :9])
    with pytest.raises(ValueError, match="texture holds l_max=4, 8 requested"):
        tex.truncate(8)
    # Lambert: bands above 2 hold 0.76 % of the clamped cosine's energy, above 1 12 %
    lam = BRDFTexture(Lambert(), 8, 4)
    assert lam.band_limit(1e-2) == 2 and lam.band_limit(0.2) == 1
    orders = [BRDFTexture(Phong(s), 8, 8).band_limit(1e-2) for s in (2, 20, 200)]
    assert orders[0] <= orders[1] <= orders[2] and orders[0] < orders[2]
    assert BRDFTexture(Phong(200), 2, 8).band_limit(1e-6) == 2  # cannot certify more
    texs = [BRDFTexture(Phong(s), 8, 8) for s in (1, 5, 200)]
    means = [t.band_limit(1e-2, "mean") for t in texs]
    maxes = [t.band_limit(1e-2) for t in texs]
    assert all(a <= b for a, b in zip(means, maxes)) and means[0] < means[1] < means[2]
    with pytest.raises(ValueError, match="reduce"):
        lam.band_limit(1e-2, "median")


def test_save_load_round_trip():
    tex = BRDFTexture(GGX(0.3), 3, 8, roughness=[0.2, 0.8])
    d, r = upper(10, 15, dtype=torch.float32), torch.full((10,), 0.4)
    buf = io.BytesIO()
    torch.save(tex, buf)
    buf.seek(0)
    back = torch.load(buf, weights_only=False)
    assert torch.equal(back.sample(d, r), tex.sample(d, r))
    empty = BRDFTexture(GGX(0.3), 3, 8, roughness=[0.2, 0.8], build=False)
    assert (empty.table == 0).all()
    buf = io.BytesIO()
    torch.save(tex.state_dict(), buf)
    buf.seek(0)
    empty.load_state_dict(torch.load(buf))
    assert torch.equal(empty.sample(d, r), tex.sample(d, r))
    other = BRDFTexture(GGX(0.3), 4, 8, roughness=[0.2, 0.8], build=False)
    with pytest.raises((ValueError, RuntimeError)):
        other.load_state_dict(tex.state_dict())


def test_custom_brdf():
    def lambert_fn(wi, wo):
        return torch.full(wi.shape[:-1], 1 / math.pi, dtype=wi.dtype)
    lam = BRDFTexture(Lambert(), 4, 6, dtype=F64)
    cus = BRDFTexture(CustomBRDF(lambert_fn, isotropic=True), 4, 6, dtype=F64)
    assert torch.allclose(cus.table, lam.table, rtol=0, atol=1e-14)
    aniso = BRDFTexture(lambert_fn, 2, 4)  # a plain callable: anisotropic → full form
    assert not aniso.reduced and aniso.table.shape == (1, 9, 4, 4)

    def two(wi, wo):
        return torch.stack([wi[..., 0] * 0 + 1, wi[..., 2]], -1)
    c2 = CustomBRDF(two, parts=2)
    assert c2(upper(5), upper(5, 1)).shape == (5, 2)
    with pytest.raises(ValueError, match="must return shape"):
        CustomBRDF(two, parts=3)(upper(5), upper(5, 1))


# ----------------------------------------------------------------------------- shading
def test_radiance_converges_to_bruteforce():
    """Σ_k b_k(wo) L_k with a normal n = z vs the oracle's brute-force shading of a smooth
    environment (sky gradient + a broad warm lobe), converging as l_max grows."""
    H, W = 96, 192
    d = O.latlong_directions(H, W).reshape(-1, 3)
    sa = O.latlong_solid_angles(H, W).reshape(-1)
    mu = np.array([0.5, 0.3, 0.81])
    mu /= np.linalg.norm(mu)
    env = 0.3 + 0.2 * d[:, 2] + 2.0 * np.exp(6.0 * (d @ mu - 1.0))
    brdf = Phong(12)
    views = np.stack([wo_at(t, p)[0].numpy() for t, p in [(0.3, 0.5), (0.9, -1.0)]])
    ref = O.shade_bruteforce(d, env[:, None], sa, np.tile([0.0, 0.0, 1.0], (2, 1)), views,
                             O.phong(12))[:, 0]
    errs = []
    for L in (2, 4, 8, 12):
        Lc = O.project_samples(d, env[:, None], sa, L)[0]
        b = project_brdf(brdf, torch.tensor(views), L)[:, 0].numpy()
        errs.append(np.abs(b @ Lc - ref).max() / ref.max())
    assert errs[0] > errs[1] > errs[2] > errs[3]
    assert errs[3] < 2e-3


# ----------------------------------------------------------------------------- autograd
def test_gradcheck_sample():
    g = torch.Generator().manual_seed(0)
    wo = upper(4, 16, min_z=0.3).requires_grad_()
    for reduced, shape in ((False, (2, 4, 4, 4)), (True, (2, 4, 5))):
        table = torch.randn(shape, generator=g, dtype=F64, requires_grad=True)
        assert torch.autograd.gradcheck(
            lambda t, w, red=reduced: sample_brdf_texture(t, w, reduced=red), (table, wo))
    values = torch.tensor([0.2, 0.5, 0.9], dtype=F64)
    rough = torch.tensor([0.3, 0.45, 0.6, 0.8], dtype=F64, requires_grad=True)
    for reduced, shape in ((False, (2, 4, 3, 4, 4)), (True, (2, 4, 3, 5))):
        table = torch.randn(shape, generator=g, dtype=F64, requires_grad=True)
        assert torch.autograd.gradcheck(
            lambda t, w, r, red=reduced: sample_brdf_texture(
                t, w, reduced=red, roughness=r, roughness_values=values), (table, wo, rough))
    tex = BRDFTexture(Phong(8), 2, 6, dtype=F64)
    assert torch.autograd.gradcheck(tex.sample_any, (wo,))


def test_reduced_first_cell_has_the_parity_of_normal_view():
    """In [0, u_1] the reduced entries follow b_lm ∝ sin^|m| θo and even b_l0 (between the
    nodes 0 and u_1, exact at both): closer to the projection than a linear cell, and
    sample_any is smooth through wo = +z (gradcheck, also 1e-7 away)."""
    R, L = 16, 6
    u1 = 1 / (R - 1)
    u = torch.linspace(0.1, 0.9, 5, dtype=F64) * u1
    th = 2 * torch.atan(u)
    wo = torch.stack([th.sin(), torch.zeros_like(th), th.cos()], -1)
    ms = torch.tensor([abs(m) for l in range(L + 1) for m in range(-l, l + 1)])
    for brdf in (Phong(20), GGX(0.3)):
        tex = BRDFTexture(brdf, L, R, dtype=F64)
        b0, b1 = tex.table[..., 0], tex.table[..., 1]
        q = (u / u1)[:, None, None]
        rule = torch.where(ms == 0, b0 + (b1 - b0) * q * q, b1 * q ** ms)
        torch.testing.assert_close(tex.sample(wo), rule, rtol=0, atol=1e-14)
        exact = project_brdf(brdf, wo, L)
        linear = b0 * (1 - q) + b1 * q
        assert (rule - exact).abs().max() < 0.5 * (linear - exact).abs().max()
        # continuity at u_1 and at a node further out: unchanged linear cells
        torch.testing.assert_close(tex.sample(tex.texel_dirs()[1:3]),
                                   tex.table[..., 1:3].permute(2, 0, 1), rtol=0, atol=1e-13)
    tex = BRDFTexture(Phong(8), 3, 8, dtype=F64)
    for w in ([0.0, 0.0, 1.0], [1e-7, -2e-7, 1.0]):
        w = torch.tensor([w], dtype=F64)
        w = (w / w.norm()).requires_grad_()
        assert torch.autograd.gradcheck(tex.sample_any, (w,))


# ----------------------------------------------------------------------------- bad input
def test_bad_input():
    with pytest.raises(ValueError, match="exponent"):
        Phong(-1)
    with pytest.raises(ValueError, match="exponent"):
        BlinnPhong(float("inf"))
    for r in (0.0, 1.5, -0.2):
        with pytest.raises(ValueError, match="roughness"):
            GGX(r)
    with pytest.raises(ValueError, match="f0"):
        GGX(0.5, 1.5)
    with pytest.raises(TypeError):
        Phong("10")
    with pytest.raises(ValueError, match=r"\(\*, 3\)"):
        Phong(10)(torch.zeros(4, 2, dtype=F64), torch.zeros(4, 3, dtype=F64))
    with pytest.raises(ValueError, match="broadcast"):
        Phong(10)(torch.zeros(4, 3, dtype=F64), torch.zeros(5, 3, dtype=F64))
    tex = BRDFTexture(Phong(10), 2, 4)
    with pytest.raises(ValueError, match=r"\(\*, 3\)"):
        tex.sample(torch.zeros(5, 2))
    with pytest.raises(ValueError, match="roughness must be given"):
        tex.sample(torch.zeros(5, 3), torch.zeros(5))
    with pytest.raises(ValueError, match="no roughness parameter"):
        BRDFTexture(Phong(10), 2, 4, roughness=[0.2, 0.5])
    with pytest.raises(ValueError, match="strictly increasing"):
        BRDFTexture(GGX(), 2, 4, roughness=[0.5, 0.2])
    with pytest.raises(ValueError, match="roughness"):
        BRDFTexture(GGX(), 2, 4, roughness=[0.0, 0.5])
    with pytest.raises(ValueError, match="isotropic"):
        BRDFTexture(CustomBRDF(lambda wi, wo: wi[..., 0]), 2, 4, reduced=True)
    with pytest.raises(ValueError, match="quadrature"):
        project_brdf(Phong(10), torch.tensor([[0.0, 0.0, 1.0]]), 2, quadrature=(0, 4))
    with pytest.raises(ValueError, match="resolution"):
        BRDFTexture(Phong(10), 2, 1)
    with pytest.raises(TypeError):
        BRDFTexture(42, 2, 4)
    with pytest.raises(ValueError, match="table"):
        sample_brdf_texture(torch.zeros(1, 4, 4), torch.zeros(2, 3), reduced=False)


# ----------------------------------------------------------------------------- issue 11
def test_ggx_near_mirror_roughness_is_raised_to_the_documented_minimum():
    """Roughness below GGX.MIN_ROUGHNESS (0.02, the DFG table's lowest node too) is
    evaluated at it: tiny roughness (1e-6 gave an all-NaN table, 1e-4 a table off by up to
    2.3×) gives the minimum's table, which is still accurate (vs a 6× finer rule)."""
    from torch_sh.shading.prefiltered import DFG_ROUGHNESS

    r0 = GGX.MIN_ROUGHNESS
    assert r0 == DFG_ROUGHNESS[0] and "0.02" in GGX.__doc__
    wo = torch.cat([wo_at(t) for t in (0.0, 0.3, 0.8, 1.2, 1.45)])
    ref = project_brdf(GGX(r0, 1.0), wo, 8)
    fine = project_brdf(GGX(r0, 1.0), wo, 8, (200, 120))
    assert ((ref - fine).abs().amax((1, 2)) <= 1e-6 * fine.abs().amax((1, 2))).all()
    assert (ref[0, :, 0].sum() / Y00 > 0.999)                       # near-mirror albedo ≈ 1
    for r in (1e-6, 3e-5, 1e-4, 1e-3):
        g = GGX(r, 1.0)
        assert g.roughness == r0 and g.alpha == r0 ** 2
        b = project_brdf(g, wo, 8)
        assert torch.isfinite(b).all()
        torch.testing.assert_close(b, ref, rtol=0, atol=0)
        wi = upper(50, seed=3)
        alpha = torch.full((50,), r ** 2, dtype=F64)              # a roughness map's α
        torch.testing.assert_close(g.with_alpha(wi, wo[1:2].expand(50, 3), alpha),
                                   GGX(r0, 1.0)(wi, wo[1:2].expand(50, 3)))
    tex = BRDFTexture(GGX(1e-6, 1.0), 6, resolution=8, dtype=F64)
    assert torch.isfinite(tex.table).all()
    torch.testing.assert_close(tex.table, BRDFTexture(GGX(r0, 1.0), 6, resolution=8,
                                                      dtype=F64).table, rtol=0, atol=0)


# ----------------------------------------------------------------------------- issue 22
@pytest.mark.parametrize("cls", [Phong, BlinnPhong])
def test_power_lobe_exponent_is_bounded_like_ggx_roughness(cls):
    """Exponents above MAX_EXPONENT (1e6, documented) are lowered to it, as GGX raises
    roughness to MIN_ROUGHNESS: a finite exponent never renders NaN (1e20 gave 39 NaN
    values through the shader, 1e18 an albedo of 30 instead of 1). At the bound the
    projection is still accurate: the directional albedo at normal view is 1 (Phong;
    Blinn–Phong's approximate normalisation: within 1e-5)."""
    import torch_sh

    top = cls.MAX_EXPONENT
    assert top == 1e6 and "1e6" in cls.__doc__
    up = wo_at(0.0)
    ref = project_brdf(cls(top), up, 4)
    assert abs(float(ref[0, 0, 0]) / Y00 - 1) < 1e-5
    for e in (2e6, 1e18, 1e20, 1e308):
        b = cls(e)
        assert b.exponent == top and repr(b) == repr(cls(top))
        torch.testing.assert_close(project_brdf(b, up, 4), ref, rtol=0, atol=0)
    s = torch_sh.scenes.sphere_scene(6, 6, dtype=F64)
    g = torch_sh.GBuffer(**{k: s[k] for k in ("normal", "mask", "view", "specular")})
    env = torch_sh.Environment(torch_sh.scenes.procedural_sky(8, 16, dtype=F64))
    for dt in (F64, torch.float32):
        for lighting in (env.to(dt), env.to(dt).sh(4)):
            shader = torch_sh.DeferredShader(brdf=cls(1e308), tolerance=0.9,
                                             texture_l_max=4, texture_resolution=4)
            assert torch.isfinite(shader(g.to(dt), lighting)).all()
    from torch_sh.shading.prefiltered import shade_prefiltered

    n = torch.nn.functional.normalize(torch.randn(8, 3, dtype=F64), dim=-1)
    v = torch.nn.functional.normalize(n + 0.3, dim=-1)
    for k in (0, 4, 64):
        for lights in (False, True):
            out = shade_prefiltered(env, cls(1e308), n, v, torch.ones(8, 3, dtype=F64), None,
                                    k, lights=lights)
            assert torch.isfinite(out).all(), (k, lights)


def test_a_texture_beyond_the_memory_budget_is_refused_before_allocating(monkeypatch):
    """Found attacking issue 22: BRDFTexture(GGX(0.3), 10**4) (or a shader's
    texture_l_max=10**4) asked the allocator for 25.6 GB: torch's raw 'DefaultCPUAllocator:
    can't allocate memory', or with overcommit the OOM killer. The table (and, when built,
    its float64 values) is checked against projection.MEMORY_BUDGET first."""
    import torch_sh.projection as projection

    with pytest.raises(ValueError, match=r"a BRDF texture of l_max = 10000 at resolution 32 "
                                         r"needs about 23.8 GiB, over the 2 GiB budget: lower "
                                         r"l_max \(the shader's texture_l_max\)"):
        BRDFTexture(GGX(0.3), 10 ** 4, build=False)
    assert BRDFTexture(GGX(0.3), 200, build=False).table.shape == (2, 201 ** 2, 32)
    monkeypatch.setattr(projection, "MEMORY_BUDGET", 1 << 16)
    with pytest.raises(ValueError, match="over the 6.1e-05 GiB budget"):
        BRDFTexture(GGX(0.3), 8, resolution=64)
    assert BRDFTexture(GGX(0.3), 2, resolution=4).table.shape == (2, 9, 4)
