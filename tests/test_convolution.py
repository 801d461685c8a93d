"""Zonal kernels, Funk–Hecke convolution, irradiance and the R&H quadratic form."""

import math
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy import integrate
from scipy.special import eval_legendre

from tests.conftest import TOL, random_dirs
from tests.oracle import sh_numpy as O
from torch_sh.basis import sh_basis
from torch_sh.convolution import (
    RH_CONSTANTS,
    clamped_cosine,
    irradiance,
    irradiance_matrix,
    phong_lobe,
    vmf_lobe,
    zonal_convolve,
)

F64 = torch.float64


def _funk_hecke(profile, l_max, points=()):
    """λ_l = 2π ∫_{-1}^{1} h(t) P_l(t) dt by adaptive quadrature (scipy)."""
    out = []
    for l in range(l_max + 1):
        v, _ = integrate.quad(lambda t, l=l: profile(t) * eval_legendre(l, t), -1.0, 1.0,
                              points=list(points) or None, limit=400, epsabs=1e-14, epsrel=1e-12)
        out.append(2 * math.pi * v)
    return np.array(out)


def _nh(n):
    return np.concatenate([n, np.ones((n.shape[0], 1))], 1)


def _quad(M, n):
    """E(n) = nᵀ M n for M (C, 4, 4), unit n (N, 3) → (N, C), in NumPy."""
    nh = _nh(n)
    return np.einsum("nk,ckj,nj->nc", nh, M, nh)


def sun_sky_latlong(H=64, W=128, sun=1e5, sun_dir=(0.3, 0.2, 0.93), seed=0):
    """Procedural lat-long map (3, H, W): blue sky, brown ground, a one-pixel sun."""
    d = O.latlong_directions(H, W)
    z = d[..., 2]
    sky = np.stack([0.4 + 0.2 * z, 0.6 + 0.2 * z, 1.0 + 0.5 * z]) * (z > 0)
    ground = np.stack([0.3, 0.2, 0.1])[:, None, None] * (z <= 0)
    env = sky + ground
    s = np.asarray(sun_dir, float) / np.linalg.norm(sun_dir)
    i, j = np.unravel_index(np.argmax(d @ s), (H, W))
    env[:, i, j] += sun
    return env


# ----------------------------------------------------------------------------- kernels
def test_clamped_cosine_matches_oracle_and_closed_form():
    L = 24
    A = clamped_cosine(L)
    assert A.dtype == F64 and A.shape == (L + 1,)
    np.testing.assert_allclose(A.numpy(), O.clamped_cosine_coeffs(L), atol=1e-13)
    np.testing.assert_allclose(A.numpy(), O.clamped_cosine_coeffs_closed_form(L), atol=1e-14)
    np.testing.assert_allclose(A[:5].numpy(), [math.pi, 2 * math.pi / 3, math.pi / 4, 0,
                                               -math.pi / 24], atol=1e-15)
    assert torch.all(A[3::2] == 0)


def test_clamped_cosine_matches_numerical_integral_of_profile():
    ref = _funk_hecke(lambda t: max(t, 0.0), 10, points=[0.0])
    np.testing.assert_allclose(clamped_cosine(10).numpy(), ref, atol=1e-12)


@pytest.mark.parametrize("s", [0.0, 1.0, 2.5, 10.0, 64.0])
def test_phong_lobe_matches_numerical_integral(s):
    ref = _funk_hecke(lambda t: (s + 1) / (2 * math.pi) * (t**s if t > 0 else 0.0), 12,
                     points=[0.0])
    got = phong_lobe(s, 12).numpy()
    np.testing.assert_allclose(got, ref, atol=1e-11)
    assert got[0] == pytest.approx(1.0, abs=1e-15)


def test_phong_exponent_one_is_clamped_cosine_over_pi():
    torch.testing.assert_close(phong_lobe(1, 16) * math.pi, clamped_cosine(16), atol=1e-14, rtol=0)


@pytest.mark.parametrize("kappa", [0.5, 5.0, 50.0, 2000.0])
def test_vmf_lobe_matches_numerical_integral(kappa):
    # h(t) = κ/(4π sinh κ) e^{κt} = κ/(2π(1 − e^{−2κ})) e^{κ(t−1)}: no overflow
    c = kappa / (2 * math.pi * -math.expm1(-2 * kappa))
    ref = _funk_hecke(lambda t: c * math.exp(kappa * (t - 1)), 12,
                      points=[1 - 1 / kappa, 1 - 5 / kappa] if kappa > 10 else ())
    got = vmf_lobe(kappa, 12).numpy()
    np.testing.assert_allclose(got, ref, atol=1e-10)
    if kappa > 100:  # large-κ limit exp(−l(l+1)/(2κ))
        ls = np.arange(13)
        np.testing.assert_allclose(got, np.exp(-ls * (ls + 1) / (2 * kappa)), rtol=1e-2)


def test_vmf_kappa_zero_is_uniform_and_dtype_device():
    v = vmf_lobe(0, 3, dtype=torch.float32)
    assert v.dtype == torch.float32
    assert v.tolist() == [1.0, 0.0, 0.0, 0.0]


def test_kernels_return_copies():
    a = clamped_cosine(4)
    a.zero_()
    assert clamped_cosine(4)[0] == math.pi
    p = phong_lobe(3.0, 4)
    p.zero_()
    assert phong_lobe(3.0, 4)[0] == 1.0


# ----------------------------------------------------------------------------- convolve
def test_zonal_convolve_matches_oracle_and_broadcasts():
    g = torch.Generator().manual_seed(0)
    c = torch.randn(2, 3, 25, generator=g, dtype=F64)
    k = phong_lobe(7.0, 6)
    got = zonal_convolve(c, k)
    np.testing.assert_allclose(got.numpy(), O.convolve_zonal(c.numpy(), k.numpy()), atol=1e-15)
    per_channel = torch.stack([k, 2 * k, 3 * k])          # (C, L'+1)
    got_c = zonal_convolve(c, per_channel)
    torch.testing.assert_close(got_c[:, 1], 2 * got[:, 1])


def test_zonal_normalization_uses_kernel_sh_coefficients():
    """k_l = ∫ h Y_l0 dω (projected by the oracle) with normalization="zonal" equals λ_l."""
    s = 6.0
    prof = O.project_function(lambda d: (s + 1) / (2 * math.pi) * np.clip(d[:, 2], 0, None) ** s,
                              8, n=200)
    k = torch.from_numpy(prof[[l * (l + 1) for l in range(9)]])
    c = torch.randn(3, 81, dtype=F64)
    torch.testing.assert_close(zonal_convolve(c, k, normalization="zonal"),
                               zonal_convolve(c, phong_lobe(s, 8)), atol=2e-6, rtol=0)


def test_funk_hecke_against_direct_convolution_integral():
    """(h ⋆ f)(n) = ∫ h(n·ω) f(ω) dω on a Gauss–Legendre rule, f band-limited, h = vMF."""
    kappa, L = 3.0, 4
    g = torch.Generator().manual_seed(1)
    c = torch.randn(2, (L + 1) ** 2, generator=g, dtype=F64)
    dirs, w = O.gauss_legendre_sphere(40)
    f = O.sh_eval(c.numpy(), dirs)                                      # (P, 2)
    n = random_dirs(7, seed=3).numpy()
    h = kappa / (4 * math.pi * math.sinh(kappa)) * np.exp(kappa * (n @ dirs.T))
    direct = h @ (f * w[:, None])
    via_sh = O.sh_eval(zonal_convolve(c, vmf_lobe(kappa, L)).numpy(), n)
    np.testing.assert_allclose(via_sh, direct, atol=1e-12)


def test_zonal_convolve_gradcheck():
    c = torch.randn(2, 9, dtype=F64, requires_grad=True)
    k = phong_lobe(4.0, 3).requires_grad_()
    assert torch.autograd.gradcheck(zonal_convolve, (c, k))
    assert torch.autograd.gradgradcheck(zonal_convolve, (c, k))
    k2 = torch.rand(3, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b: zonal_convolve(a, b, "zonal"), (c, k2))


def test_convolution_bad_input():
    c = torch.randn(3, 9, dtype=F64)
    with pytest.raises(ValueError, match="K = 8"):
        zonal_convolve(torch.randn(3, 8), clamped_cosine(3))
    with pytest.raises(ValueError, match="L'"):
        zonal_convolve(c, clamped_cosine(1))
    with pytest.raises(ValueError, match="eigenvalue"):
        zonal_convolve(c, clamped_cosine(2), normalization="sh")
    with pytest.raises(ValueError, match="exponent"):
        phong_lobe(-1.0, 3)
    with pytest.raises(TypeError, match="kappa"):
        vmf_lobe("5", 3)
    with pytest.raises(TypeError, match="l_max"):
        clamped_cosine(2.0)


# ----------------------------------------------------------------------------- irradiance
def test_irradiance_matches_oracle():
    c = torch.randn(2, 3, 36, dtype=F64)
    e = irradiance(c, l_max=None)
    np.testing.assert_allclose(e.numpy(), O.irradiance_sh(c.numpy()), atol=1e-14)
    e2 = irradiance(c)                                                # default l_max = 2
    assert e2.shape == (2, 3, 9)
    torch.testing.assert_close(e2, e[..., :9])
    with pytest.raises(ValueError, match="l_max = 3"):
        irradiance(c[..., :9], l_max=3)


def test_irradiance_matrix_equals_nine_term_sum():
    """nᵀMn equals the oracle's own 9-term result to 1e-10 in float64."""
    g = torch.Generator().manual_seed(2)
    c = torch.randn(4, 3, 9, generator=g, dtype=F64)
    M = irradiance_matrix(c)
    assert M.shape == (4, 3, 4, 4)
    torch.testing.assert_close(M, M.transpose(-1, -2), atol=0, rtol=0)
    n = np.concatenate([O.fibonacci_sphere(500), np.eye(3), -np.eye(3)])   # poles and axes
    for b in range(4):
        np.testing.assert_allclose(_quad(M[b].numpy(), n), O.irradiance_9(c[b].numpy(), n),
                                   atol=1e-10, rtol=0)
    # the torch SH sum agrees as well
    Y = sh_basis(torch.from_numpy(n), 2)
    np.testing.assert_allclose(_quad(M[0].numpy(), n), (Y @ irradiance(c[0]).T).numpy(),
                               atol=1e-12)


def test_irradiance_matrix_is_rh_eq12():
    c1, c2, c3, c4, c5 = RH_CONSTANTS
    # the paper's 6-digit values were computed from rounded intermediates: c2 and c3 are off
    # by about 1.1e-6 from the exact A_l·Y_lm products (0.5116634, 0.7431239)
    np.testing.assert_allclose(RH_CONSTANTS, [0.429043, 0.511664, 0.743125, 0.886227, 0.247708],
                               atol=1.2e-6)
    L = torch.randn(9, dtype=F64)
    L00, L1m1, L10, L11, L2m2, L2m1, L20, L21, L22 = L.tolist()
    ref = torch.tensor([[c1 * L22, c1 * L2m2, c1 * L21, c2 * L11],
                        [c1 * L2m2, -c1 * L22, c1 * L2m1, c2 * L1m1],
                        [c1 * L21, c1 * L2m1, c3 * L20, c2 * L10],
                        [c2 * L11, c2 * L1m1, c2 * L10, c4 * L00 - c5 * L20]], dtype=F64)
    torch.testing.assert_close(irradiance_matrix(L[None])[0], ref, atol=1e-14, rtol=0)


def test_irradiance_matrix_low_orders_and_bad_k():
    c = torch.randn(3, 9, dtype=F64)
    c4 = c[:, :4]
    M4 = irradiance_matrix(c4)
    torch.testing.assert_close(M4, irradiance_matrix(torch.cat([c4, torch.zeros(3, 5, dtype=F64)],
                                                               -1)))
    with pytest.raises(ValueError, match="K = 16"):
        irradiance_matrix(torch.randn(3, 16))
    with pytest.raises(ValueError, match="K = 5"):
        irradiance_matrix(torch.randn(3, 5))


def test_irradiance_float32_matches_float64():
    c = torch.randn(3, 9, dtype=F64)
    n = random_dirs(200)
    M64, M32 = irradiance_matrix(c), irradiance_matrix(c.float())
    assert M32.dtype == torch.float32
    torch.testing.assert_close(M32.double(), M64, atol=TOL[torch.float32], rtol=1e-5)
    nh = torch.cat([n, torch.ones(200, 1, dtype=F64)], 1)
    E64 = torch.einsum("nk,ckj,nj->nc", nh, M64, nh)
    E32 = torch.einsum("nk,ckj,nj->nc", nh.float(), M32, nh.float())
    torch.testing.assert_close(E32.double(), E64, atol=1e-5, rtol=1e-5)


def test_irradiance_gradcheck():
    c = torch.randn(2, 9, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(irradiance_matrix, (c,))
    assert torch.autograd.gradgradcheck(irradiance_matrix, (c,))
    c16 = torch.randn(2, 16, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: irradiance(x, 3), (c16,))


def test_nine_terms_vs_bruteforce_on_procedural_map():
    """Soft sky + ground (no sun): the 9-term irradiance vs the oracle's brute force."""
    env = sun_sky_latlong(sun=0.0)
    d, w = O.latlong_directions(64, 128).reshape(-1, 3), O.latlong_solid_angles(64, 128).ravel()
    vals = env.reshape(3, -1).T
    c = O.project_samples(d, vals, w, 2)
    n = O.fibonacci_sphere(2000)
    bf = O.irradiance_bruteforce(d, vals, w, n)
    E = _quad(irradiance_matrix(torch.from_numpy(c)).numpy(), n)
    rel = np.abs(E - bf) / bf
    # R&H: ~1 % on average for typical maps. Measured here: mean 0.00084, max 0.025 (at the
    # sky/ground step, the least band-limited part of this map)
    assert rel.mean() < 0.002 and rel.max() < 0.04
    np.testing.assert_allclose(E, O.irradiance_9(c, n), atol=1e-10 * np.abs(bf).max())


def test_sun_rings_negative_and_nonnegative_window_cures_it():
    env = sun_sky_latlong(sun=1e5)
    d, w = O.latlong_directions(64, 128).reshape(-1, 3), O.latlong_solid_angles(64, 128).ravel()
    c = torch.from_numpy(O.project_samples(d, env.reshape(3, -1).T, w, 2))
    n = O.fibonacci_sphere(4000)
    E = _quad(irradiance_matrix(c).numpy(), n)
    assert E.min() < -0.01 * E.max()         # the negative ring of a truncated HDR sun
    Ew = _quad(irradiance_matrix(c, window="nonnegative").numpy(), n)
    assert Ew.min() >= 0
    nn_k = irradiance(torch.eye(9, dtype=F64), window="nonnegative").diagonal()
    torch.testing.assert_close(nn_k, torch.tensor([math.pi] + [math.pi / 2] * 3
                                                  + [math.pi / 10] * 5, dtype=F64))
    # a tensor window multiplies A_l; window=ones is the exact kernel
    torch.testing.assert_close(irradiance(c, window=torch.ones(3, dtype=F64)), irradiance(c))
    with pytest.raises(ValueError, match="nonnegative"):
        irradiance(c, window="hann")
    with pytest.raises(ValueError, match="band factors"):
        irradiance(c, window=torch.ones(2, dtype=F64))


# ----------------------------------------------------------------------------- real maps
#: Measured 9-term errors (64×128 lat-long / 128×128 angular, 10⁴ Fibonacci normals):
#: (mean, max) of |E₉ − E| / E per normal and colour channel. Bounds: 1.5× measured.
REAL_BOUNDS = {
    "campus_probe.hdr": (0.044, 0.87),
    "grace_latlong.exr": (0.093, 1.25),
    "grace_probe.hdr": (0.094, 1.28),
    "rnl_probe.hdr": (0.032, 0.51),
    "studio_small_03_1k.hdr": (0.27, 7.1),
    "venice_sunset_1k.hdr": (0.020, 0.21),
}
GENERIC_BOUND = (0.4, 11.0)          # × 1.5 in the test: 60 % mean, 1650 % max


def load_small(path: Path):
    """A real map, area-downsampled, with the oracle's directions and solid angles."""
    from torch_sh.io import load_envmap

    square = path.suffix == ".hdr" and "probe" in path.name
    img = load_envmap(path, layout="angular" if square else None)
    px = img.pixels.double()
    if img.layout == "angular":
        S = px.shape[-1]
        u = (torch.arange(S, dtype=F64) + 0.5 - S / 2) / (S / 2)
        px = px * (torch.hypot(u[None, :], u[:, None]) <= 1)       # no light outside the disk
        px = torch.nn.functional.interpolate(px[None], size=(128, 128), mode="area")[0]
        d, w = O.angular_directions(128)[0], O.angular_solid_angles(128)
    else:
        px = torch.nn.functional.interpolate(px[None], size=(64, 128), mode="area")[0]
        d, w = O.latlong_directions(64, 128), O.latlong_solid_angles(64, 128)
    return d.reshape(-1, 3), px.numpy().reshape(3, -1).T, w.reshape(-1)


def _maps(folder):
    return sorted(p for p in folder.iterdir() if p.suffix in (".hdr", ".exr"))


@pytest.mark.realdata
def test_realdata_nine_term_error_vs_bruteforce(envmaps):
    n = O.fibonacci_sphere(10_000)
    maps = _maps(envmaps)
    assert maps
    for path in maps:
        d, vals, w = load_small(path)
        c = O.project_samples(d, vals, w, 4)
        bf = O.irradiance_bruteforce(d, vals, w, n)
        E = _quad(irradiance_matrix(torch.from_numpy(c[:, :9])).numpy(), n)
        rel = np.abs(E - bf) / bf
        mean_b, max_b = REAL_BOUNDS.get(path.name, GENERIC_BOUND)
        assert rel.mean() < 1.5 * mean_b, (path.name, rel.mean())
        assert rel.max() < 1.5 * max_b, (path.name, rel.max())
        E4 = O.sh_eval(irradiance(torch.from_numpy(c), l_max=4).numpy(), n)
        assert (np.abs(E4 - bf) / bf).mean() < rel.mean()           # more bands, less error


# ----------------------------------------------------------------------------- hardening
def test_kernels_reject_integer_dtype():
    """Issue 11 item 11: clamped_cosine(2, dtype=int64) gave [3, 2, 0]."""
    for fn, args in ((clamped_cosine, (2,)), (phong_lobe, (3.0, 2)), (vmf_lobe, (5.0, 2))):
        with pytest.raises(TypeError, match="float16, bfloat16, float32 or float64"):
            fn(*args, dtype=torch.int64)
        with pytest.raises(TypeError, match="dtype"):
            fn(*args, dtype=torch.bool)
        assert fn(*args, dtype=torch.bfloat16).dtype == torch.bfloat16


def test_vmf_large_kappa_fast_and_accurate():
    """Item 16: κ = 1e14 looped 10√κ = 1e8 times (8.8 s). The terminating Hankel series
    takes over for κ ≥ 20 and 2κ ≥ l_max(l_max+1); it agrees with the recurrence where
    both apply and tends to exp(−l(l+1)/(2κ))."""
    t = time.perf_counter()
    v = vmf_lobe(1e14, 64)
    assert time.perf_counter() - t < 0.1
    ls = np.arange(65)
    np.testing.assert_allclose(v.numpy(), np.exp(-ls * (ls + 1) / 2e14), rtol=1e-15, atol=0)
    from torch_sh.convolution import _vmf_recurrence, _vmf_series
    for kappa, L in ((20.0, 5), (100.0, 12), (2000.0, 40), (1e6, 200)):
        assert 2 * kappa >= L * (L + 1)
        np.testing.assert_allclose(_vmf_series(kappa, L), _vmf_recurrence(kappa, L),
                                   rtol=1e-13, atol=1e-300)
    # the large-κ lobe still matches its Funk–Hecke integral (as in the small-κ test)
    kappa = 5000.0
    c = kappa / (2 * math.pi * -math.expm1(-2 * kappa))
    ref = _funk_hecke(lambda t: c * math.exp(kappa * (t - 1)), 12,
                      points=[1 - 1 / kappa, 1 - 5 / kappa])
    np.testing.assert_allclose(vmf_lobe(kappa, 12).numpy(), ref, atol=1e-10)
    # and scipy's exponentially scaled Bessel functions (an independent evaluation)
    from scipy.special import ive
    # (series: 2e-16 measured; recurrence: a product of up to 1000 ratios, 1.1e-13)
    for kappa, L, rtol in ((1e3, 44, 1e-14), (5.01e5, 1000, 1e-14), (1e5, 1000, 3e-13)):
        ls = np.arange(L + 1)
        np.testing.assert_allclose(vmf_lobe(kappa, L).numpy(),
                                   ive(ls + 0.5, kappa) / ive(0.5, kappa), rtol=rtol, atol=0)


def test_zonal_convolve_dtype_policy():
    """Item 20: mixed dtypes raise naming both (they were cast silently); half types are
    computed in float32 and returned in their dtype."""
    c = torch.randn(3, 9, generator=torch.Generator().manual_seed(5))
    with pytest.raises(TypeError, match=r"coeffs and kernel .* torch.float32 and torch.float64"):
        zonal_convolve(c, clamped_cosine(2))
    with pytest.raises(TypeError, match="float16, bfloat16, float32 or float64"):
        zonal_convolve(c, torch.ones(3, dtype=torch.int64))
    for half in (torch.float16, torch.bfloat16):
        k = phong_lobe(3.0, 2, dtype=half)
        got = zonal_convolve(c.to(half), k)
        assert got.dtype == half
        ref = zonal_convolve(c.to(half).float(), k.float()).to(half)
        torch.testing.assert_close(got, ref, rtol=0, atol=0)
        assert irradiance(c.to(half)).dtype == half
        M = irradiance_matrix(c.to(half))
        assert M.dtype == half
        torch.testing.assert_close(M.float(), irradiance_matrix(c.to(half).float()),
                                   rtol=1e-2, atol=1e-2)


def test_zonal_convolve_broadcast_error_is_ours():
    """Item 21: a kernel whose leading dims do not broadcast gave torch's size error."""
    c = torch.randn(2, 3, 9, dtype=F64)
    with pytest.raises(ValueError, match=r"kernel \(4, 3\).*coeffs \(2, 3, 9\)"):
        zonal_convolve(c, torch.rand(4, 3, dtype=F64))
    assert zonal_convolve(c, torch.rand(2, 1, 3, dtype=F64)).shape == (2, 3, 9)


def test_irradiance_window_type_message():
    """Item 23: a list window was reported as 'must be a torch.Tensor' only."""
    with pytest.raises(TypeError, match=r"window must be None, one of \['nonnegative'\] or"):
        irradiance(torch.randn(3, 9, dtype=F64), window=[1.0, 1.0, 1.0])
