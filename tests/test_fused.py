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
from torch import Tensor
from torch.autograd import gradcheck, gradgradcheck

from tests.conftest import random_dirs, require_family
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
               OMP_NUM_THREADS="1", TORCH_SH_NO_PREBUILT="1")   # the JIT path, not the wheel's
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


# --------------------------------------------------------------------------- every C++ op
def _valid_op_calls():
    """op name → (function of the argument list, a valid argument list): small calls of every
    C++ op registered by the families of ``torch_sh/csrc`` (the lead's prefiltered family
    excepted). A family loaded here that adds an op without an entry fails the test."""
    g = torch.Generator().manual_seed(5)

    def r(*shape, dtype=torch.float64):
        return torch.randn(*shape, generator=g, dtype=torch.float64).to(dtype)

    sh, rot = _fused.ops("sh"), _fused.ops("rotation")
    glossy, splats = _fused.ops("glossy"), _fused.ops("splats")
    N, L, K = 37, 3, 16
    R = torch.linalg.qr(r(5, 3, 3))[0]
    R = (R * torch.linalg.det(R)[:, None, None]).contiguous()        # rotations (det +1)
    S = sum((2 * l + 1) ** 2 for l in range(3))
    return {
        "torch_sh::sh_forward": (lambda a: sh.sh_forward(*a), [r(N, 3), L, True, r(N, K)]),
        "torch_sh::sh_backward": (lambda a: sh.sh_backward(*a), [r(N, 3), L, True, r(N, K)]),
        "torch_sh::diffuse_quad": (lambda a: sh.diffuse_quad(*a),
                                   [r(2, 3, 300), r(2, 3, 300), r(2, 3, 10), True,
                                    r(2, 3, 300)]),
        "torch_sh_glossy::glossy_forward": (
            lambda a: glossy.glossy_forward(*a),
            [r(40, 3), r(40, 3), r(40).abs(), r(40, 3, 2), r(2, 9, 3, 8),
             torch.tensor([0.1, 0.5, 1.0], dtype=torch.float64), r(2, 3, 9), r(2, S)]),
        "torch_sh_rotation::rotation_blocks": (
            lambda a: rot.rotation_blocks(*a),
            [R, 2, False, 1e-5, torch.float64, [r(5, 2 * l + 1, 2 * l + 1) for l in range(3)]]),
        "torch_sh_rotation::rotation_rotate": (
            lambda a: rot.rotation_rotate(*a), [r(5, 3, 9), R, 1e-5, torch.float64, r(5, 3, 9)]),
        "torch_sh_splats::affine": (
            lambda a: splats.affine(*a),
            [r(50, 6), r(3, 3), r(3), [1, 2], 2, r(50, 6)]),
    }


def _tensor_variants(t):
    """Bad (or odd but valid) stand-ins for one tensor argument: every size ±1 and 0, one
    dimension more and less, other dtypes, strided, transposed and expanded layouts, meta."""
    out = {}
    for d in range(t.ndim):
        for new in {t.shape[d] + 1, max(t.shape[d] - 1, 0), 0} - {t.shape[d]}:
            shape = list(t.shape)
            shape[d] = new
            out[f"size{d}={new}"] = torch.randn(shape, dtype=torch.float64).to(t.dtype)
    out["unsqueezed"] = t[None]
    if t.ndim:
        out["flattened"] = t.reshape(-1) if t.ndim > 1 else t[0]
        out["strided"] = torch.stack([t, t], -1)[..., 0]
        out["expanded"] = t[:1].expand(t.shape) if t.shape[0] else t
    if t.ndim >= 2:
        out["transposed"] = t.mT.contiguous().mT
    for dt in (torch.float32, torch.float64, torch.float16, torch.int64):
        if dt != t.dtype:
            out[str(dt)] = t.to(dt)
    out["meta"] = t.to("meta")
    return out


def _consistent_variants(op, args):
    """Variants that change several arguments together (an empty axis everywhere it
    appears, the issue's table of 0 roughness nodes with 0 node values)."""
    z = torch.zeros
    f64 = torch.float64
    if op == "torch_sh::sh_forward":
        return {"N=0": [z(0, 3, dtype=f64), 3, True, z(0, 16, dtype=f64)],
                "l_max=0": [args[0], 0, True, z(37, 1, dtype=f64)]}
    if op == "torch_sh::sh_backward":
        return {"N=0": [z(0, 3, dtype=f64), 3, True, z(0, 16, dtype=f64)]}
    if op == "torch_sh::diffuse_quad":
        n, a, w, c, o = args
        buf = torch.randn(2100, dtype=f64)
        return {"N=0": [n[..., :0], a[..., :0], w, c, o[..., :0]],
                "C=0": [n, a[:, :0], w[:, :0], c, o[:, :0]],
                "G=0": [n[:0], a[:0], w[:1], c, o[:0]],
                "out is albedo": [n, a, w, c, a],
                "out overlaps albedo": [n, buf[:1800].view(2, 3, 300), w, c,
                                        buf[300:].view(2, 3, 300)]}
    if op == "torch_sh_glossy::glossy_forward":
        nv, v, rg, w, t, rv, li, b = args
        return {"n_r=0": [nv, v, rg, w, t[:, :, :0], rv[:0], li, b],
                "n_r=1": [nv, v, rg, w, t[:, :, :1], rv[:0], li, b],
                "R=1": [nv, v, rg, w, t[..., :1], rv, li, b],
                "P=0": [nv, v, rg, w[..., :0], t[:0], rv, li, b],
                "C=0": [nv, v, rg, w[:, :0], t, rv, li[:, :0], b],
                "N=0": [nv[:0], v[:0], rg[:0], w[:0], t, rv, li, b],
                "K=0": [nv, v, rg, w, t[:, :0], rv, li[..., :0], b[:, :0]]}
    if op == "torch_sh_rotation::rotation_blocks":
        R, L, tr, atol, cdt, out = args
        return {"N=0": [R[:0], L, tr, atol, cdt, [o[:0] for o in out]]}
    if op == "torch_sh_rotation::rotation_rotate":
        c, R, atol, cdt, o = args
        return {"C=0": [c[:, :0].contiguous(), R, atol, cdt, o[:, :0].contiguous()],
                "N=0": [c[:0], R[:0], atol, cdt, o[:0]],
                "shared": [c[:1], R, atol, cdt, o],
                "in place": [c, R, atol, cdt, c]}
    if op == "torch_sh_splats::affine":
        x, M, b, sizes, groups, o = args
        return {"k=0": [x[:, :0], M[:0, :0], b[:0], [], groups, o[:, :0]],
                "N=0": [x[:0], M, b, sizes, groups, o[:0]],
                "no shift": [x, M, None, sizes, groups, o]}
    return {}


def _op_cases():
    """(case name, op name, thunk) over every single-argument variant of every op's call,
    and the consistent variants."""
    for op, (fn, args) in _valid_op_calls().items():
        yield f"{op} valid", op, (lambda fn=fn, a=args: fn(a))
        for k, v in _consistent_variants(op, args).items():
            yield f"{op} {k}", op, (lambda fn=fn, b=v: fn(b))
        for i, a in enumerate(args):
            if isinstance(a, Tensor):
                variants = _tensor_variants(a)
            elif isinstance(a, list) and a and isinstance(a[0], Tensor):
                variants = {"shorter": a[:-1], "longer": a + [a[-1]]}
                for j, t in enumerate(a):
                    variants.update({f"[{j}] {k}": a[:j] + [v] + a[j + 1:]
                                     for k, v in _tensor_variants(t).items()})
            elif isinstance(a, list):
                variants = {"empty": [], "zero": [0] + a, "longer": a + [1], "negative": [-1] * 2}
            elif isinstance(a, bool) or isinstance(a, float):
                continue
            elif isinstance(a, int):
                variants = {str(v): v for v in (-1, 0, a + 1, 5000, 1 << 40)}
            elif isinstance(a, torch.dtype):
                variants = {str(v): v for v in (torch.float16, torch.int64, torch.float32)}
            else:
                continue
            for k, v in variants.items():
                bad = args[:i] + [v] + args[i + 1:]
                yield f"{op} arg{i} {k}", op, (lambda fn=fn, b=bad: fn(b))


def _run_op_cases():
    """The subprocess side of the test below: each case's name before it runs (a crash names
    it), then how it ended."""
    warnings.simplefilter("ignore")
    n = 0
    for name, _, thunk in _op_cases():
        print("CASE", name, flush=True)
        try:
            thunk()
            print("RETURNED", name, flush=True)
        except (RuntimeError, TypeError, ValueError, NotImplementedError) as e:
            print("RAISED", name, "|", type(e).__name__, str(e).splitlines()[0][:200],
                  flush=True)
        n += 1
    registered = sorted(o for o in torch._C._dispatch_get_all_op_names()
                        if o.split("::")[0] in ("torch_sh", "torch_sh_glossy",
                                                "torch_sh_rotation", "torch_sh_splats"))
    print("REGISTERED", " ".join(registered), flush=True)
    print("ALL", n, flush=True)


#: (op, case) → the start of the message each of these bad calls must raise (the rest of the
#: variants must raise or return, never crash)
MUST_RAISE = {
    ("torch_sh_glossy::glossy_forward", "n_r=0"): "glossy fused kernel: table",
    ("torch_sh_glossy::glossy_forward", "R=1"): "glossy fused kernel: table",
    ("torch_sh::diffuse_quad", "arg4 expanded"): "unsupported operation",
    ("torch_sh_rotation::rotation_rotate", "in place"): "unsupported operation",
    ("torch_sh::diffuse_quad", "out overlaps albedo"): "unsupported operation",
    ("torch_sh::diffuse_quad", "arg2 meta"): "",
    ("torch_sh::sh_forward", "arg0 size0=38"): "sh_basis fused kernel: expected out",
    ("torch_sh::sh_forward", "arg3 size1=17"): "sh_basis fused kernel: expected out",
    ("torch_sh::sh_backward", "arg3 size1=15"): "sh_basis fused kernel: expected grad",
    ("torch_sh::diffuse_quad", "arg1 size2=299"): "diffuse fused kernel: expected albedo",
    ("torch_sh::diffuse_quad", "arg4 size2=299"): "diffuse fused kernel: expected out",
    ("torch_sh_glossy::glossy_forward", "arg3 size2=1"): "glossy fused kernel: weights",
    ("torch_sh_glossy::glossy_forward", "arg7 size1=34"): "glossy fused kernel: blocks",
    ("torch_sh_rotation::rotation_blocks", "arg5 [2] size1=4"): "rotation_blocks: expected out",
    ("torch_sh_rotation::rotation_rotate", "arg4 size2=8"): "rotation_rotate: expected out",
    ("torch_sh_splats::affine", "arg5 size0=49"): "splats affine kernel: expected out",
    ("torch_sh_splats::affine", "arg1 size1=2"): "splats affine kernel: expected M",
}


def test_every_registered_op_checks_its_arguments(fused):
    """Issue 22: glossy_forward with a table of 0 roughness nodes read past its buffers
    (SIGSEGV, exit 139). Every registered C++ op is called with every one-argument variant
    of a valid call (sizes ±1 and 0, ranks, dtypes, layouts, the meta device, lists and
    integers), in a subprocess so that a crash fails this test instead of killing pytest:
    no crash, the named bad calls raise their op's own message, and no op goes untested."""
    for ext in ("sh", "glossy", "rotation", "splats"):
        require_family(fused, ext)
    code = "from tests.test_fused import _run_op_cases; _run_op_cases()"
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=600, cwd=Path(__file__).resolve().parents[1])
    lines = res.stdout.splitlines()
    cases = [ln[5:] for ln in lines if ln.startswith("CASE ")]
    assert res.returncode == 0, (f"exit {res.returncode} in case {cases[-1] if cases else '?'}"
                                 f": {res.stderr[-2000:]}")
    assert lines[-1] == f"ALL {len(cases)}"
    registered = next(ln for ln in lines if ln.startswith("REGISTERED")).split()[1:]
    assert sorted(_valid_op_calls()) == registered
    raised = {ln[7:].split(" | ")[0]: ln.split(" | ", 1)[1] for ln in lines
              if ln.startswith("RAISED ")}
    for op in registered:
        assert f"{op} valid" not in raised, raised.get(f"{op} valid")
    for (op, case), msg in MUST_RAISE.items():
        assert f"{op} {case}" in cases, (op, case)
        assert f"{op} {case}" in raised and msg in raised[f"{op} {case}"], (op, case)


def test_scratch_is_sized_by_the_work_and_budgeted(fused, monkeypatch):
    """Issue 22: each thread's scratch held (l_max+1)² rows of 16 points, and the tables
    a (l_max+1)² square each, outside MEMORY_BUDGET: one direction at l_max 3000 (float64,
    69 MB of result) peaked at 1445 MiB (eager: 510). Now the peak RSS growth of a fresh
    process is within 10 % of the result plus the scratch the budget counts (140 MiB), and
    a budget just below that sum is refused before anything is allocated."""
    from torch_sh import basis

    L, K = 3000, 3001 ** 2
    code = ("import resource, torch\n"
            "from torch_sh import sh_basis\n"
            "from torch_sh.basis import _fused_scratch_bytes\n"
            "d = torch.tensor([[0.3, 0.4, 0.866]], dtype=torch.float64)\n"
            "sh_basis(d, 8)\n"
            "before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
            f"Y = sh_basis(d, {L})\n"
            "grown = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) * 1024\n"
            f"print(grown, Y.numel() * 8 + _fused_scratch_bytes(1, {L}, 8, False))\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 0, res.stderr
    grown, counted = map(int, res.stdout.split())
    assert grown <= 1.1 * counted, f"peak RSS grew by {grown / 2**20:.0f} MiB"
    need = K * 8 + basis._fused_scratch_bytes(1, L, 8, False)
    d = torch.tensor([[0.3, 0.4, 0.866]], dtype=torch.float64)
    monkeypatch.setattr(basis, "MEMORY_BUDGET", need - 1)
    with pytest.raises(MemoryError, match="lower l_max"):
        sh_basis(d, L)
    monkeypatch.setattr(basis, "MEMORY_BUDGET", K * 8 + 1)       # the result alone fits
    with pytest.raises(MemoryError):
        sh_basis(d, L)
