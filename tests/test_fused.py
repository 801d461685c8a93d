"""The fused C++ kernel of sh_basis (torch_sh/_fused.py, torch_sh/csrc/sh_basis.cpp).

Compared with the eager path (same rule, same rounding steps) over every band, on the hard
rows; gradients by gradcheck/gradgradcheck; the fallbacks. Skipped where the extension
cannot be built (no compiler); built at most once per session (then cached on disk).
"""

import math
import os
import platform
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch
from torch.autograd import gradcheck, gradgradcheck

from tests.conftest import random_dirs
from torch_sh import _fused, sh_basis

#: max |fused − eager| relative to the band's scale sqrt((2l+1)/4π)
REL = {torch.float64: 1e-13, torch.float32: 1e-6}


def eager(d, L, normalize=True):
    """sh_basis on the eager path (the extension switched off by its environment variable)."""
    old = os.environ.get("TORCH_SH_NO_EXT")
    os.environ["TORCH_SH_NO_EXT"] = "1"
    try:
        return sh_basis(d, L, normalize=normalize)
    finally:
        if old is None:
            del os.environ["TORCH_SH_NO_EXT"]
        else:
            os.environ["TORCH_SH_NO_EXT"] = old


def fused_basis(d, L, normalize=True):
    out = d.new_empty(d.shape[0], (L + 1) ** 2)
    return _fused.fill(d, L, out, normalize)


def band_rel_error(Y, ref, L):
    err = (Y.double() - ref.double()).abs()
    return max(err[:, l * l:(l + 1) ** 2].max().item() / math.sqrt((2 * l + 1) / (4 * math.pi))
               for l in range(L + 1))


def hard_rows(dtype):
    """Random, axes, poles, near-poles, zero, NaN and inf rows, scaled off the sphere."""
    e = 1e-7 if dtype == torch.float32 else 1e-15
    d = torch.cat([random_dirs(61, seed=21) * 1.7,
                   torch.eye(3, dtype=torch.float64), -torch.eye(3, dtype=torch.float64) * 3,
                   torch.tensor([[e, 0, 1], [0, -e, -1], [e, e, 1], [0, 0, 0]],
                                dtype=torch.float64)]).to(dtype)
    special = torch.tensor([[float("nan"), 0, 1], [0, float("inf"), 0], [1, 2, -float("inf")]],
                           dtype=dtype)
    return torch.cat([d, special])  # 74 rows: 4 full blocks of 16 and a partial one


# --------------------------------------------------------------------------- values
# The eager path's torch.sqrt (MKL's vector sqrt in this build) is not correctly rounded:
# about one float32 length in five is 1 ulp off, and so are those unit vectors, which the
# recurrence carries into every band (~1e-5 at l = 32). The fused kernel takes the IEEE
# sqrt, as the rule says. So the values are compared three ways: the same arithmetic on
# the same unit vectors (normalize=False: the brief's tolerances), the normalisation
# itself (bit for bit against an IEEE emulation), and with normalisation against the
# float64 values (float32: the project's bound 6e-8·(l+1)², as the eager path's own test).
@pytest.mark.parametrize("L", range(33))
def test_same_arithmetic_as_eager_every_band_to_32(fused, L, dtype):
    d = torch.nn.functional.normalize(hard_rows(torch.float64), dim=-1).to(dtype)
    d[-3:] = hard_rows(dtype)[-3:]  # NaN / inf rows
    Y, ref = fused_basis(d, L, False), eager(d, L, normalize=False)
    assert torch.equal(torch.isnan(Y), torch.isnan(ref))
    fin = ~torch.isnan(ref).any(1)
    assert band_rel_error(Y[fin], ref[fin], L) <= REL[dtype]


@pytest.mark.parametrize("L", range(33))
def test_normalized_values_every_band_to_32(fused, L, dtype):
    d = hard_rows(dtype)
    Y = fused_basis(d, L)
    assert torch.isnan(Y[-3:, 1:]).all() and (Y[:, 0] == 0.5 / math.sqrt(math.pi)).all()
    assert not torch.isnan(Y[:-3]).any()
    assert (Y[-4, 1:] == 0).all()  # the zero vector: Y00 only
    ref64 = eager(d[:-3].double(), L)
    if dtype == torch.float64:
        assert band_rel_error(Y[:-3], eager(d, L)[:-3], L) <= REL[dtype]
    assert band_rel_error(Y[:-3], ref64, L) <= max(REL[dtype], 6e-8 * (L + 1) ** 2)


def test_normalisation_is_the_ieee_rule(fused, dtype):
    """Band 1 is (Y00·e1)·(x, y) and (Y00·z)·a10 with no other rounding: so the kernel's
    unit vectors are exactly v·2^-e divided by the correctly rounded length."""
    import numpy as np

    v = torch.cat([hard_rows(dtype)[:-4],
                   (random_dirs(3000, seed=28) * torch.rand(3000, 1, dtype=torch.float64)
                    * 5).to(dtype)])
    Y = fused_basis(v, 1).numpy()
    a = v.numpy()
    f = a.dtype.type
    e = np.frexp(np.abs(a).max(1))[1]
    u = a * np.ldexp(f(1), -e)[:, None].astype(a.dtype)
    n2 = (u[:, 0] * u[:, 0] + u[:, 1] * u[:, 1]) + u[:, 2] * u[:, 2]
    x, y, z = (u / np.sqrt(n2)[:, None]).T  # numpy's sqrt and division are IEEE
    y00, e1, a10 = f(0.5 / math.sqrt(math.pi)), f(math.sqrt(1.5) * math.sqrt(2)), f(math.sqrt(3))
    assert np.array_equal(Y[:, 3], (y00 * e1) * x) and np.array_equal(Y[:, 1], (y00 * e1) * y)
    assert np.array_equal(Y[:, 2], (y00 * z) * a10)


@pytest.mark.parametrize("L", range(0, 33, 4))
def test_solid_harmonics_equal_eager(fused, L, dtype):
    r = 0.5 + torch.rand(70, 1, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    d = torch.cat([random_dirs(67, seed=22) * r[:67], torch.zeros(1, 3, dtype=torch.float64),
                   torch.eye(3, dtype=torch.float64)[:2] * 2]).to(dtype)
    Y, ref = fused_basis(d, L, False), eager(d, L, normalize=False)
    scale = torch.cat([d.norm(dim=1, keepdim=True).double() ** l * torch.ones(1, 2 * l + 1)
                       for l in range(L + 1)], 1).clamp(min=1)  # |Y_l| ~ |d|^l
    assert band_rel_error(Y / scale, ref / scale, L) <= REL[dtype]


@pytest.mark.parametrize("L", [1, 4, 12, 32])
def test_subnormal_and_huge_rows_scale_exactly(fused, L, dtype):
    """Scaling by a power of two first makes the unit vector independent of |v| bit for
    bit: subnormal and near-overflow rows give the values of the same rows brought, by an
    exact power of two, to size ~1."""
    info = torch.finfo(dtype)
    d = random_dirs(40, dtype=dtype, seed=23)
    k = 11 - math.frexp(info.tiny)[1]  # 2^-k·d is subnormal (rounded once, here)
    tiny = d * 2.0**-k
    huge = d * (info.max / 2)
    assert (tiny.abs() < info.tiny).all() and torch.isfinite(huge).all()
    for rows, back in ((tiny, k), (huge, -math.frexp(info.max)[1])):
        unit = rows.double() * 2.0 ** (back // 2) * 2.0 ** (back - back // 2)  # exact
        assert torch.equal(unit.to(dtype).double(), unit)
        ref = fused_basis(unit.to(dtype), L)
        assert torch.equal(fused_basis(rows, L), ref)
        assert band_rel_error(ref, eager(unit, L), L) <= max(REL[dtype], 6e-8 * (L + 1) ** 2)


def test_out_fills_in_place_and_checks(fused):
    d = hard_rows(torch.float64)
    buf = torch.full((d.shape[0], 25), float("nan"), dtype=torch.float64)
    assert _fused.fill(d, 4, buf, True) is buf
    torch.testing.assert_close(buf, eager(d, 4), rtol=0, atol=1e-14, equal_nan=True)
    with torch.no_grad():
        assert sh_basis(d, 4, out=buf) is buf
    with pytest.raises(RuntimeError, match=r"expected out to be a contiguous"):
        _fused.fill(d, 4, torch.empty(25, d.shape[0], dtype=torch.float64).T, True)
    with pytest.raises(RuntimeError, match=r"expected out to be a contiguous"):
        _fused.fill(d, 4, torch.empty(d.shape[0], 16, dtype=torch.float64), True)
    with pytest.raises(RuntimeError, match=r"expected xyz of shape \(N, 3\)"):
        _fused.fill(torch.zeros(4, 2), 1, torch.empty(4, 4), True)


def test_tails_threads_noncontiguous_and_empty(fused):
    L = 8
    d = random_dirs(5003, seed=24)  # several tasks (grain) and a partial last block
    ref = eager(d, L)
    threads = torch.get_num_threads()
    try:
        for t in (1, 2, 3):
            torch.set_num_threads(t)
            assert torch.equal(fused_basis(d, L), fused_basis(d, L))
            torch.testing.assert_close(fused_basis(d, L), ref, rtol=0, atol=1e-13)
    finally:
        torch.set_num_threads(threads)
    for n in (1, 15, 17, 33):
        torch.testing.assert_close(fused_basis(d[:n], L), ref[:n], rtol=0, atol=1e-13)
    nc = torch.stack([d[:, 0], d[:, 1], d[:, 2]], 0).T
    assert not nc.is_contiguous()
    assert torch.equal(fused_basis(nc, L), fused_basis(d, L))
    assert fused_basis(d[:0], L).shape == (0, 81)
    e = d[:0].clone().requires_grad_()
    _fused.FusedSH.apply(e, L, True).sum().backward()
    assert e.grad.shape == (0, 3)


# --------------------------------------------------------------------------- autograd
def hard_points():
    e = 1e-12
    return torch.tensor([[0, 0, 1], [0, 0, -1], [1, 0, 0], [0, -1, 0], [-1, 0, 0], [0, 1, 0],
                         [e, 0, 1], [0, e, -1], [e, -e, 1], [0.3, -0.5, 0.8]],
                        dtype=torch.float64) * 1.3


@pytest.mark.parametrize("L", [1, 2, 6])
@pytest.mark.parametrize("normalize", [True, False])
def test_gradcheck_and_gradgradcheck_through_fused(fused, L, normalize):
    d = hard_points().requires_grad_()
    f = lambda x: _fused.FusedSH.apply(x, L, normalize)  # noqa: E731
    assert gradcheck(f, (d,))
    assert gradgradcheck(f, (d,))


@pytest.mark.parametrize("L", [0, 3, 11, 32])
def test_backward_equals_eager_backward(fused, L, dtype):
    d = hard_rows(dtype)[:-3] * torch.linspace(0.5, 2, 71, dtype=dtype)[:, None]
    K = (L + 1) ** 2
    g = torch.randn(d.shape[0], K, dtype=dtype, generator=torch.Generator().manual_seed(4))
    a, b = d.clone().requires_grad_(), d.clone().requires_grad_()
    (ga,) = torch.autograd.grad(_fused.FusedSH.apply(a, L, True), a, g)
    (gb,) = torch.autograd.grad(eager(b, L), b, g)
    scale = gb.abs().amax(1, keepdim=True).clamp(min=1)
    assert ((ga - gb).abs() / scale).max() <= (1e-12 if dtype == torch.float64 else 2e-5) * (L + 1)
    assert (ga[d.abs().amax(1) == 0] == 0).all()  # zero vector: zero gradient
    # expanded (y.sum().backward()) and strided upstream grads read in place
    a2, b2 = d.clone().requires_grad_(), d.clone().requires_grad_()
    _fused.FusedSH.apply(a2, L, True).sum().backward()
    eager(b2, L).sum().backward()
    torch.testing.assert_close(a2.grad, b2.grad, rtol=1e-5 if dtype == torch.float32 else 1e-11,
                               atol=(1e-4 if dtype == torch.float32 else 1e-11) * (L + 1))
    wide = torch.randn(d.shape[0], 2 * K, dtype=dtype)[:, ::2]
    (gs,) = torch.autograd.grad(_fused.FusedSH.apply(a, L, True), a, wide)
    (gc,) = torch.autograd.grad(_fused.FusedSH.apply(a, L, True), a, wide.contiguous())
    assert torch.equal(gs, gc)


def test_nan_rows_give_nan_gradient_only_there(fused):
    d = torch.tensor([[0.0, 0, 1], [float("nan"), 0, 1], [0, 1.0, 0]], requires_grad=True)
    _fused.FusedSH.apply(d, 3, True).sum().backward()
    assert torch.isnan(d.grad[1]).all() and torch.isfinite(d.grad[[0, 2]]).all()


# --------------------------------------------------------------------------- dispatch
def graph(y):
    """Names of the autograd nodes behind ``y``."""
    names, todo = set(), [y.grad_fn]
    while todo:
        node = todo.pop()
        if node is not None and type(node).__name__ not in names:
            names.add(type(node).__name__)
            todo += [f for f, _ in node.next_functions]
    return names


def test_sh_basis_takes_the_fused_path_for_cpu_float(fused, dtype, monkeypatch):
    d = random_dirs(50, dtype=dtype, seed=25).requires_grad_()
    assert "FusedSHBackward" in graph(sh_basis(d, 3))
    assert "FusedSHBackward" in graph(sh_basis(d.reshape(5, 10, 3), 3))

    def ops(x, L):
        with torch.profiler.profile() as prof, torch.no_grad():
            sh_basis(x, L)
        return [e.name for e in prof.events()]

    # one kernel call, whatever N and l_max; the eager path issues ops per band and chunk
    small, big = ops(d, 3), ops(random_dirs(20_000, dtype=dtype), 8)
    assert big.count("torch_sh::sh_forward") == 1 and len(big) == len(small) <= 16, big
    monkeypatch.setenv("TORCH_SH_NO_EXT", "1")
    assert len(ops(random_dirs(20_000, dtype=dtype), 8)) > 10 * len(big)


def test_fallbacks_give_the_same_values(fused, monkeypatch):
    d = hard_rows(torch.float64)
    ref = sh_basis(d, 6)
    monkeypatch.setenv("TORCH_SH_NO_EXT", "1")
    assert not _fused.available()
    y = sh_basis(d.clone().requires_grad_(), 6)
    assert "FusedSHBackward" not in graph(y) and "_SolidHarmonicsBackward" in graph(y)
    torch.testing.assert_close(y.detach(), ref, rtol=0, atol=1e-13, equal_nan=True)
    monkeypatch.delenv("TORCH_SH_NO_EXT")
    monkeypatch.setattr(_fused, "load_extension", lambda ext="sh": False)
    torch.testing.assert_close(sh_basis(d, 6), ref, rtol=0, atol=1e-13, equal_nan=True)


def test_failed_build_warns_once_and_never_raises(fused, monkeypatch):
    def broken(ext):
        raise OSError("no compiler here")

    monkeypatch.setattr(_fused, "_states", {})
    monkeypatch.setattr(_fused, "_load", broken)
    with pytest.warns(RuntimeWarning, match="no compiler here"):
        assert _fused.load_extension() is False
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert _fused.load_extension() is False and not _fused.available()
        d = random_dirs(9, seed=26)
        assert sh_basis(d, 2).shape == (9, 9)


def test_no_compiler_warns_and_computes_eagerly(tmp_path):
    """A fresh extension cache and no working compiler: one RuntimeWarning, eager values."""
    code = ("import warnings, torch\n"
            "from torch_sh import sh_basis, _fused\n"
            "with warnings.catch_warnings(record=True) as w:\n"
            "    warnings.simplefilter('always')\n"
            "    y = sh_basis(torch.tensor([[0.0, 0.0, 2.0]]), 1)\n"
            "    sh_basis(torch.tensor([[1.0, 0.0, 0.0]]), 1)\n"
            "assert not _fused.available() and len(w) == 1, [str(x.message) for x in w]\n"
            "assert 'fused CPU kernel' in str(w[0].message)\n"
            "assert abs(y[0, 2].item() - (3 / (4 * 3.141592653589793)) ** 0.5) < 1e-6\n")
    env = dict(os.environ, TORCH_EXTENSIONS_DIR=str(tmp_path), CXX=str(tmp_path / "no-cxx"),
               OMP_NUM_THREADS="1")
    env.pop("TORCH_SH_NO_EXT", None)
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]


def test_other_devices_and_dtypes_take_the_eager_path(fused):
    meta = torch.empty(5, 3, device="meta")
    assert not _fused.usable(meta)
    y = sh_basis(meta, 3)
    assert y.device.type == "meta" and y.shape == (5, 16)
    for dt in (torch.float16, torch.bfloat16):
        d = random_dirs(8, seed=27).to(dt)
        assert not _fused.usable(d)
        assert sh_basis(d, 2).dtype == dt


def test_loader_records_build_and_cache(fused):
    info = _fused.info()
    assert info["ok"] and os.path.isfile(info["path"])
    assert info["built"] in (True, False) and info["load_seconds"] >= 0
    assert math.isnan(info["build_seconds"]) or info["build_seconds"] > 0


@pytest.mark.skipif(platform.machine().lower() not in ("x86_64", "amd64"),
                    reason="the plain (non-FMA) build is chosen by x86 capability")
def test_plain_variant_matches_eager_default_kernels(fused):
    """Under ATEN_CPU_CAPABILITY=default torch's kernels fuse no multiply-add; the kernel
    then runs its plain build, and the values still agree."""
    code = ("import torch; from torch_sh import _fused, sh_basis; import os\n"
            "assert _fused.available()\n"
            "d = torch.nn.functional.normalize(torch.randn(999, 3, generator="
            "torch.Generator().manual_seed(0)), dim=-1)\n"
            "for L in (2, 9, 20):\n"
            "    y = sh_basis(d, L, normalize=False)\n"
            "    os.environ['TORCH_SH_NO_EXT'] = '1'; r = sh_basis(d, L, normalize=False)\n"
            "    del os.environ['TORCH_SH_NO_EXT']\n"
            "    assert (y - r).abs().max() <= 1e-6 * ((2 * L + 1) / 12.57) ** 0.5, L\n"
            "print(torch.backends.cpu.get_cpu_capability())\n")
    env = dict(os.environ, ATEN_CPU_CAPABILITY="default", OMP_NUM_THREADS="1")
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip() == "DEFAULT"


def test_extension_names_cover_the_shared_headers(monkeypatch, tmp_path):
    """A change to a shared header (``csrc/*.h``) rebuilds every family, not a stale cache."""
    header = tmp_path / "extra.h"
    header.write_text("// one\n")
    before = _fused._name("rotation")
    glob = Path.glob
    monkeypatch.setattr(Path, "glob", lambda self, pattern: [*glob(self, pattern), header]
                        if pattern == "*.h" else glob(self, pattern))
    with_header = _fused._name("rotation")
    header.write_text("// two\n")
    assert len({before, with_header, _fused._name("rotation")}) == 3
