import math
import time

import numpy as np
import pytest
import torch
from torch.autograd import gradcheck

from tests.oracle import sh_numpy as oracle
from torch_sh.basis import sh_basis
from torch_sh.projection import latlong_directions, project_latlong
from torch_sh.window import WINDOWS, dering_lambda, window, window_factors

F64 = torch.float64


def sun_coeffs(L, sun=(0.3, 0.5, 0.8), power=(1e3, 0.0, 5e2), H=64):
    """Sky + a small bright sun (cap of 0.1 rad), projected: rings at every l_max."""
    d = latlong_directions(H, 2 * H)
    s = torch.tensor(sun, dtype=F64)
    disk = ((d @ (s / s.norm())) > math.cos(0.1)).to(F64)
    env = torch.stack([0.1 + power[0] * disk, 0.2 + power[1] * disk, 0.05 + power[2] * disk])
    return project_latlong(env, L)


def oracle_min(c, target="irradiance", n=8000):
    """Minimum of the reconstruction on a Fibonacci set, through the NumPy oracle."""
    c = c.detach().numpy()
    if target == "irradiance":
        c = oracle.irradiance_sh(c)
    return oracle.sh_eval(c, oracle.fibonacci_sphere(n)).min()


def test_factor_formulas():
    l = np.arange(7.0)
    w = 7.0
    np.testing.assert_allclose(window_factors("hann", 6).numpy(),
                               0.5 * (1 + np.cos(np.pi * l / w)), rtol=0, atol=1e-15)
    np.testing.assert_allclose(window_factors("lanczos", 6).numpy(), np.sinc(l / w),
                               rtol=0, atol=1e-15)
    np.testing.assert_allclose(window_factors("sinc4", 6).numpy(), np.sinc(l / w) ** 4,
                               rtol=0, atol=1e-15)
    np.testing.assert_allclose(window_factors("laplacian", 6, lam=0.01).numpy(),
                               1 / (1 + 0.01 * l ** 2 * (l + 1) ** 2), rtol=0, atol=1e-15)
    h = window_factors("hann", 6, width=3.5)
    assert h[0] == 1 and (h[4:] == 0).all() and (h[:4] > 0).all()
    for kind in ("hann", "lanczos", "sinc4"):
        f = window_factors(kind, 6)
        assert f[0] == 1 and (f.diff() < 0).all()        # monotone taper, mean kept


def test_window_scales_each_band(dtype):
    g = torch.Generator().manual_seed(0)
    c = torch.randn(2, 3, 25, generator=g, dtype=dtype)
    out = window(c, "lanczos", width=3.0)
    f = window_factors("lanczos", 4, width=3.0, dtype=dtype)
    for l in range(5):
        torch.testing.assert_close(out[..., l * l:(l + 1) ** 2], f[l] * c[..., l * l:(l + 1) ** 2])
    assert out.dtype == dtype


def test_laplacian_lambda_per_map():
    g = torch.Generator().manual_seed(1)
    c = torch.randn(2, 3, 16, generator=g, dtype=F64)
    lam = torch.tensor([0.0, 0.5], dtype=F64)
    out = window(c, "laplacian", lam=lam)
    torch.testing.assert_close(out[0], c[0])
    torch.testing.assert_close(out[1], window(c[1], "laplacian", lam=0.5))


def test_auto_makes_irradiance_nonnegative_and_is_weakest():
    for L in (2, 4, 8):
        c = sun_coeffs(L)
        assert oracle_min(c) < 0                          # the raw irradiance rings below 0
        lam = dering_lambda(c)
        out = window(c, "auto")
        torch.testing.assert_close(out, window(c, "laplacian", lam=lam))
        mean = math.pi * c[:, 0].min().item() / (2 * math.sqrt(math.pi))
        assert oracle_min(out) >= -1e-6 * mean, (L, oracle_min(out))
        # weakest: 1% less smoothing goes negative again
        assert oracle_min(window(c, "laplacian", lam=0.99 * lam)) < 0, L


def test_auto_radiance_target():
    c = sun_coeffs(6)
    out = window(c, "auto", target="radiance")
    assert oracle_min(c, "radiance") < 0 <= oracle_min(out, "radiance") + 1e-6
    assert dering_lambda(c, target="radiance") > dering_lambda(c)  # radiance rings more


def test_auto_batched_and_already_nonnegative():
    c = torch.stack([sun_coeffs(4), sun_coeffs(4, sun=(0, 0, -1))])
    lam = dering_lambda(c)
    assert lam.shape == (2,)
    for b in range(2):
        torch.testing.assert_close(lam[b], dering_lambda(c[b]))
    smooth = torch.zeros(3, 25, dtype=F64)
    smooth[:, 0] = 1.0
    smooth[:, 2] = 0.3                                     # 1 + small z-gradient: positive
    assert dering_lambda(smooth) == 0
    torch.testing.assert_close(window(smooth, "auto"), smooth)


def test_auto_impossible_mean():
    c = torch.zeros(1, 9, dtype=F64)
    c[0, 0], c[0, 2] = -0.1, 1.0
    with pytest.raises(ValueError, match="c_00"):
        dering_lambda(c)


def test_errors():
    c = torch.zeros(3, 9, dtype=F64)
    with pytest.raises(ValueError, match="kind must be one of"):
        window(c, "hanning")
    with pytest.raises(ValueError, match="lam"):
        window(c, "laplacian")
    with pytest.raises(ValueError, match="width"):
        window(c, "hann", lam=0.1)
    with pytest.raises(ValueError):
        window(c, "hann", width=0)
    with pytest.raises(ValueError):
        window(c, "laplacian", lam=-1.0)
    with pytest.raises(ValueError, match="target must be one of"):
        window(c, "auto", target="irradiance_")
    assert set(WINDOWS) == {"hann", "lanczos", "sinc4", "laplacian", "gaussian", "auto"}


def test_gradcheck():
    g = torch.Generator().manual_seed(2)
    c = torch.randn(2, 9, generator=g, dtype=F64, requires_grad=True)
    assert gradcheck(lambda x: window(x, "hann"), (c,))
    lam = torch.tensor(0.3, dtype=F64, requires_grad=True)
    assert gradcheck(lambda x, lm: window(x, "laplacian", lam=lm), (c, lam))
    # "auto": λ is found without autograd and held constant: the gradient is the fixed-λ one
    cs = sun_coeffs(2).requires_grad_()
    lam = dering_lambda(cs)
    (g_auto,) = torch.autograd.grad(window(cs, "auto").square().sum(), cs)
    (g_fix,) = torch.autograd.grad(window(cs, "laplacian", lam=lam).square().sum(), cs)
    torch.testing.assert_close(g_auto, g_fix)


# --------------------------------------------------------------------------- hardening
@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_dering_rejects_non_finite_at_once(bad):
    """Issue 11 item 9: NaN/inf gave a finite garbage λ (6e131) after seconds."""
    c = sun_coeffs(2).clone()
    c[0, 3] = bad
    t = time.perf_counter()
    with pytest.raises(ValueError, match="coeffs must be finite"):
        dering_lambda(c)
    with pytest.raises(ValueError, match="coeffs must be finite"):
        window(c, "auto")
    assert time.perf_counter() - t < 0.5


def test_window_factors_reject_integer_dtype():
    """Item 11: an integer dtype truncated the factors silently."""
    with pytest.raises(TypeError, match="float16, bfloat16, float32 or float64"):
        window_factors("hann", 3, dtype=torch.int64)
    with pytest.raises(TypeError, match="dtype"):
        window_factors("laplacian", 3, lam=0.1, dtype=torch.bool)
    assert window_factors("hann", 3, dtype=torch.float16).dtype == torch.float16


def test_dering_black_channel_and_hopeless_channel():
    """Item 23: a map with an all-zero channel (pure red light) was refused as 'a channel
    with c_00 <= 0 and negative values'; it is deringed. A channel with zero mean that is
    not identically zero is refused, and the message names it."""
    c = sun_coeffs(4, power=(1e3, 0.0, 0.0))
    c[1:] = 0                                              # green and blue: black
    lam = dering_lambda(c)
    assert lam > 0
    out = window(c, "auto")
    assert oracle_min(out) >= -1e-6 * float(c[0, 0])
    z = torch.zeros(3, 9, dtype=F64)
    z[:, 0] = 1.0
    z[2, 0], z[2, 2] = 0.0, 0.3                            # channel 2: mean 0, not zero
    with pytest.raises(ValueError, match=r"map 0 .*channel 2 has mean c_00 = 0"):
        dering_lambda(z)


def test_lam_tensor_checks_and_dtypes():
    """Items 20 and 23: a scalar lam tensor works on (K,) coefficients (it was refused
    with 'must have the batch shape (), got ()'); lam shares coeffs' dtype; integer lam
    tensors are refused; half coefficients are windowed in float32."""
    c = torch.randn(9, dtype=F64)
    lam = torch.tensor(0.1, dtype=F64)
    torch.testing.assert_close(window(c, "laplacian", lam=lam), window(c, "laplacian", lam=0.1))
    with pytest.raises(ValueError, match=r"no dims for coeffs of shape \(9,\), got \(2,\)"):
        window(c, "laplacian", lam=torch.ones(2, dtype=F64))
    with pytest.raises(TypeError, match="coeffs and lam must share one dtype"):
        window(c[None], "laplacian", lam=lam.float())
    with pytest.raises(TypeError, match="lam must be a floating-point tensor"):
        window(torch.randn(2, 3, 9, dtype=F64), "laplacian", lam=torch.tensor([0, 1]))
    with pytest.raises(ValueError, match=r"lam must be >= 0, got a minimum of -1"):
        window_factors("laplacian", 2, lam=torch.tensor([0.5, -1.0], dtype=F64))
    with pytest.raises(ValueError, match="lam must be finite, got 1 NaN"):
        window_factors("laplacian", 2, lam=torch.tensor([0.5, math.nan], dtype=F64))
    c32 = sun_coeffs(2).float()
    for half in (torch.float16, torch.bfloat16):
        for kind in ("hann", "auto"):
            got = window(c32.to(half), kind)
            assert got.dtype == half
            ref = window(c32.to(half).float(), kind)
            torch.testing.assert_close(got.float(), ref.to(half).float(), rtol=0, atol=0)


def test_check_grid_cache_bounded_and_built_once(monkeypatch):
    """Item 15: the check-grid cache is bounded by bytes; a grid too big to cache is
    built once per call, not once per bisection step."""
    import importlib

    W = importlib.import_module("torch_sh.window")         # torch_sh.window is the function

    calls = []
    real = W._check_grid

    def counting(L, n):
        calls.append((L, n))
        return real(L, n)

    for attr in ("max_bytes", "nbytes", "cache_clear"):
        setattr(counting, attr, getattr(real, attr))
    monkeypatch.setattr(real, "max_bytes", 0)              # nothing fits: nothing cached
    monkeypatch.setattr(W, "_check_grid", counting)
    real.cache_clear()
    dering_lambda(sun_coeffs(4), iters=3)
    assert len(calls) == 1 and real.nbytes() == 0
    monkeypatch.setattr(real, "max_bytes", 128 << 10)      # grids of 28, 60, 115, 203 kB
    for L in (2, 3, 4, 5):
        dering_lambda(sun_coeffs(L), iters=3)
        assert 0 < real.nbytes() <= 128 << 10 or L == 5
    assert real.cache_info().entries == 1                  # L = 4 alone; L = 5 too big
    real.cache_clear()


def test_auto_gaussian_family_falls_with_l_max_where_the_laplacian_saturates():
    """A point light (the limit of a sun) at l_max = 8 and 24. The Laplacian kernel has
    negative lobes of its own, so its λ converges to ≈ 1/3 whatever the order (bands 0-1
    kept): the CLI's preview showed the same blur at l = 8 and l = 100 (issue 23 item 7).
    The heat kernel is positive: its λ falls with l_max, and the window passes (nothing
    below -1e-9 of the mean on the oracle grid)."""
    lam = {}
    for L in (8, 24):
        c = sh_basis(torch.tensor([0.0, 0.0, 1.0], dtype=F64), L)[None]
        lam[L] = {f: float(dering_lambda(c, target="radiance", family=f))
                  for f in ("laplacian", "gaussian")}
        w = window(c, "auto", target="radiance", family="gaussian")
        assert oracle_min(w, target="radiance") >= -1e-9 / math.sqrt(4 * math.pi), L
        torch.testing.assert_close(w, window(c, "gaussian", lam=lam[L]["gaussian"]))
    assert abs(lam[24]["laplacian"] / lam[8]["laplacian"] - 1) < 0.02, lam
    assert lam[24]["gaussian"] < 0.6 * lam[8]["gaussian"], lam
    with pytest.raises(ValueError, match="family is the 'auto' window's"):
        window(c, "hann", family="gaussian")
    with pytest.raises(ValueError, match="family"):
        dering_lambda(c, family="box")
