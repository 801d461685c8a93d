"""The fused C++ forward of shade_diffuse's 9-term path (torch_sh/csrc/diffuse.cpp).

Compared with the eager paths (the out-of-place Horner reference and shade_diffuse with
TORCH_SH_NO_EXT=1) on hard normals (zero, NaN, inf, huge, subnormal), masks, clamping and
batch broadcasting; dispatch and fallback; gradients keep their eager path (gradcheck).
Skipped where the extension cannot be built.
"""

import math

import pytest
import torch
from torch.autograd import gradcheck

from torch_sh import _fused, shade_diffuse
from torch_sh.shading import diffuse as D

#: max |fused − eager| relative to the largest |output|
REL = {torch.float64: 1e-12, torch.float32: 1e-6}
DTYPES = (torch.float64, torch.float32)


def hard_normals(B, H, W, dtype, seed=0):
    """Random normals of mixed lengths with zero, NaN, inf, huge and subnormal rows."""
    g = torch.Generator().manual_seed(seed)
    n = torch.randn(B, 3, H, W, dtype=dtype, generator=g)
    n = n * torch.exp(4 * torch.randn(B, 1, H, W, dtype=dtype, generator=g))  # lengths
    fi = torch.finfo(dtype)
    n[0, :, 0, 0] = 0                          # background
    n[0, 0, 0, 1] = float("nan")               # NaN row
    n[0, 1, 0, 2] = float("inf")               # inf row → NaN
    n[0, :, 0, 3] = fi.tiny / 8                # subnormal, all components
    n[0, :, 0, 4] = torch.tensor([fi.tiny / 4, 0.0, -fi.tiny / 16], dtype=dtype)
    n[0, :, 0, 5] = fi.max / 2                 # |n|² overflows
    n[0, :, 0, 6] = torch.tensor([0.0, -fi.max, 0.0], dtype=dtype)
    n[0, :, 0, 7] = torch.tensor([0.0, 0.0, 1.0], dtype=dtype)
    return n


def lighting(Bl, C, dtype, seed=1):
    g = torch.Generator().manual_seed(seed)
    c = torch.randn(Bl, C, 9, dtype=dtype, generator=g)
    c[..., 0] += 3.0
    return c


def close(a, b, dtype):
    assert torch.equal(a.isnan(), b.isnan())
    scale = b.nan_to_num(0).abs().max().clamp_min(1e-300)
    err = (a - b).nan_to_num(0).abs().max() / scale
    assert err <= REL[dtype], float(err)


def eager_shade(monkeypatch, *args, **kw):
    with monkeypatch.context() as m:
        m.setenv("TORCH_SH_NO_EXT", "1")
        return shade_diffuse(*args, **kw)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("clamp", [False, True])
def test_kernel_matches_the_horner_reference(fused, dtype, clamp):
    n = hard_normals(2, 16, 20, dtype).reshape(2, 3, -1)
    alb = torch.rand(2, 3, n.shape[-1], dtype=dtype)
    _, w = D._diffuse_lighting(lighting(2, 3, dtype), None, None)
    out = torch.full((2, 3, n.shape[-1]), 7.0, dtype=dtype)
    fused.diffuse(n, alb, w.contiguous(), clamp, out)
    ref = D._quad_reference(n, alb, w, clamp)
    close(out, ref, dtype)
    assert torch.isnan(out[0, :, 1:3]).all()                  # NaN and inf rows
    assert (out[0, :, 0] == 0).all()                          # zero normal: background
    assert torch.isfinite(out[0, :, 3:8]).all()               # subnormal, huge: a direction


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("B,Bl", [(1, 1), (1, 3), (3, 1), (2, 2)])
def test_shade_diffuse_matches_eager_with_broadcasting(fused, dtype, B, Bl, monkeypatch):
    n = hard_normals(B, 9, 37, dtype)
    alb = torch.rand(B, 3, 9, 37, dtype=dtype)
    L = lighting(Bl, 3, dtype)
    for clamp in (False, True):
        close(shade_diffuse(n, alb, L, clamp=clamp),
              eager_shade(monkeypatch, n, alb, L, clamp=clamp), dtype)


@pytest.mark.parametrize("dtype", DTYPES)
def test_masks_match_eager(fused, dtype, monkeypatch):
    n = hard_normals(2, 40, 50, dtype)
    alb = torch.rand(2, 3, 40, 50, dtype=dtype)
    L = lighting(1, 3, dtype)
    g = torch.Generator().manual_seed(3)
    sparse = torch.rand(2, 1, 40, 50, generator=g) < 0.3      # scattered pixels
    runs = torch.zeros(2, 1, 40, 50, dtype=torch.bool)
    runs[:, :, 5:30] = True                                   # long runs of rows
    for mask in (sparse, runs):
        out = shade_diffuse(n, alb, L, mask)
        close(out, eager_shade(monkeypatch, n, alb, L, mask), dtype)
        assert (out.masked_select(~mask.expand_as(out)) == 0).all()


def test_dispatches_to_the_fused_kernel(fused, monkeypatch):
    calls = []
    real = _fused.diffuse
    monkeypatch.setattr(_fused, "diffuse", lambda *a: calls.append(1) or real(*a))
    monkeypatch.setattr(D, "_quad_fast", lambda *a: pytest.fail("eager kernel used"))
    n = torch.randn(1, 3, 8, 8)
    shade_diffuse(n, torch.rand(1, 3, 8, 8), lighting(1, 3, torch.float32))
    assert calls


def test_no_ext_falls_back_to_eager(monkeypatch):
    monkeypatch.setenv("TORCH_SH_NO_EXT", "1")
    monkeypatch.setattr(_fused, "diffuse", lambda *a: pytest.fail("fused kernel used"))
    n = hard_normals(1, 6, 9, torch.float64)
    alb = torch.rand(1, 3, 6, 9, dtype=torch.float64)
    L = lighting(1, 3, torch.float64)
    out = shade_diffuse(n, alb, L)
    nf, af = n.reshape(1, 3, -1), alb.reshape(1, 3, -1)
    ref = D._quad_reference(nf, af, D._diffuse_lighting(L, None, None)[1], False)
    close(out, ref.reshape(out.shape), torch.float64)


def test_uniform_sky_gives_the_albedo(fused):
    L = torch.zeros(1, 3, 9, dtype=torch.float64)
    L[..., 0] = math.sqrt(4 * math.pi)
    n = torch.randn(2, 3, 30, 30, dtype=torch.float64) * 1e-200
    alb = torch.rand(2, 3, 30, 30, dtype=torch.float64)
    assert torch.allclose(shade_diffuse(n, alb, L), alb, rtol=1e-14, atol=0)


def test_gradcheck_still_passes(fused):
    n = torch.randn(1, 3, 3, 4, dtype=torch.float64, requires_grad=True)
    alb = torch.rand(1, 3, 3, 4, dtype=torch.float64, requires_grad=True)
    L = lighting(1, 3, torch.float64).requires_grad_()
    assert gradcheck(lambda a, b, c: shade_diffuse(a, b, c, clamp=True), (n, alb, L))
