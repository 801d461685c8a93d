import math

import numpy as np
import pytest
import torch
from torch.autograd import gradcheck, gradgradcheck

from tests.conftest import TOL, random_dirs
from tests.oracle import sh_numpy as oracle
from torch_sh import SphericalHarmonics, index_lm, lm_index, num_coeffs, sh_basis, sh_eval
from torch_sh.basis import _solid_fast, _solid_reference, normalize_dirs


@pytest.fixture(autouse=True, params=["fused", "eager"])
def backend(request, monkeypatch):
    """Every test of this file on both CPU paths of sh_basis: the fused kernel (where it
    builds) and the eager PyTorch one (TORCH_SH_NO_EXT=1)."""
    if request.param == "eager":
        monkeypatch.setenv("TORCH_SH_NO_EXT", "1")
    else:
        monkeypatch.delenv("TORCH_SH_NO_EXT", raising=False)
    return request.param


def band_scale(l):
    """Scale of band l: sqrt(Σ_m Y_lm²) = sqrt((2l+1)/(4π)) (addition theorem)."""
    return math.sqrt((2 * l + 1) / (4 * math.pi))


def band_errors(Y, ref, l_max):
    err = (Y - ref).abs()
    return [err[..., l * l:(l + 1) ** 2].max().item() for l in range(l_max + 1)]


# --------------------------------------------------------------------------- indexing
def test_indexing_round_trip():
    assert num_coeffs(0) == 1 and num_coeffs(2) == 9 and num_coeffs(64) == 65**2
    i = 0
    for l in range(12):
        for m in range(-l, l + 1):
            assert lm_index(l, m) == i and index_lm(i) == (l, m)
            i += 1


@pytest.mark.parametrize("bad", [-1, 1.5, "2", True, None])
def test_indexing_bad_input(bad):
    with pytest.raises((TypeError, ValueError)):
        num_coeffs(bad)
    with pytest.raises(ValueError):
        lm_index(2, 3)


# --------------------------------------------------------------------------- oracle
def test_vs_oracle_float64_every_lm_to_64():
    d = random_dirs(400, seed=1)
    d = torch.cat([d, torch.eye(3, dtype=torch.float64), -torch.eye(3, dtype=torch.float64)])
    Y = sh_basis(d, 64)
    ref = torch.from_numpy(oracle.real_sh(d.numpy(), 64))
    errs = band_errors(Y, ref, 64)
    assert max(errs[:17]) <= 1e-12, errs[:17]
    # Stated bound for l > 16: 2e-15 · (l+1)² absolute (both recurrences round ~l² times).
    for l in range(17, 65):
        assert errs[l] <= 2e-15 * (l + 1) ** 2, (l, errs[l])


def test_vs_oracle_float32():
    d = random_dirs(2000, seed=2)
    Y = sh_basis(d.float(), 64).double()
    ref = torch.from_numpy(oracle.real_sh(d.float().double().numpy(), 64))
    errs = band_errors(Y, ref, 64)
    rel = [e / band_scale(l) for l, e in enumerate(errs)]
    assert max(rel[:17]) <= 1e-5, rel[:17]
    # Stated bound at high l: 6e-8 · (l+1)² relative to the band's scale (l² roundings).
    for l in range(65):
        assert rel[l] <= 6e-8 * (l + 1) ** 2, (l, rel[l])
    assert torch.isfinite(Y).all()


def test_closed_form_band_1_and_2():
    d = random_dirs(50, seed=3)
    x, y, z = d.unbind(-1)
    Y = sh_basis(d, 2)
    c = math.sqrt(3 / (4 * math.pi))
    torch.testing.assert_close(Y[:, 1:4], c * torch.stack([y, z, x], -1), rtol=0, atol=1e-15)
    torch.testing.assert_close(Y[:, 6], 0.25 * math.sqrt(5 / math.pi) * (3 * z * z - 1),
                               rtol=0, atol=1e-15)


# --------------------------------------------------------------------------- properties
def test_orthonormal_on_gauss_legendre():
    L = 24
    t, w = np.polynomial.legendre.leggauss(L + 1)
    n_phi = 2 * L + 2
    phi = 2 * np.pi * (np.arange(n_phi) + 0.5) / n_phi
    st = np.sqrt(1 - t**2)
    dirs = np.stack([st[:, None] * np.cos(phi), st[:, None] * np.sin(phi),
                     np.broadcast_to(t[:, None], (L + 1, n_phi))], -1).reshape(-1, 3)
    weights = torch.from_numpy(np.repeat(w, n_phi) * 2 * np.pi / n_phi)
    Y = sh_basis(torch.from_numpy(dirs), L)
    gram = Y.T @ (Y * weights[:, None])
    assert (gram - torch.eye(Y.shape[1], dtype=torch.float64)).abs().max() < 1e-12


def test_parity_and_addition_theorem():
    d = random_dirs(300, seed=4)
    L = 48
    Y, Yneg = sh_basis(d, L), sh_basis(-d, L)
    for l in range(L + 1):
        sl = slice(l * l, (l + 1) ** 2)
        torch.testing.assert_close(Yneg[:, sl], (-1) ** l * Y[:, sl], rtol=0, atol=1e-12)
        s = (Y[:, sl] ** 2).sum(-1)
        assert (s - (2 * l + 1) / (4 * math.pi)).abs().max() < 1e-12 * (l + 1)


# --------------------------------------------------------------------------- paths agree
@pytest.mark.parametrize("L", [0, 1, 2, 7, 20])
def test_fast_path_equals_reference(L, dtype):
    r = 0.8 + 0.4 * torch.rand(700, 1, dtype=dtype, generator=torch.Generator().manual_seed(0))
    d = random_dirs(700, dtype=dtype, seed=5) * r  # off the sphere: solid harmonics
    out = torch.empty(700, (L + 1) ** 2, dtype=dtype)
    _solid_fast(d, L, out)
    ref = _solid_reference(d, L)
    torch.testing.assert_close(out, ref, rtol=TOL[dtype], atol=TOL[dtype] * 1.2**L)


def test_chunking_boundaries(monkeypatch):
    import torch_sh.basis as basis

    monkeypatch.setattr(basis, "CHUNK_ELEMENTS", 16 * 256)  # many small chunks
    d = random_dirs(1234, seed=6)
    torch.testing.assert_close(sh_basis(d, 3), _solid_reference(d, 3), rtol=0, atol=1e-14)


def test_normalize_false_gives_solid_harmonics():
    d = random_dirs(100, seed=7)
    r = torch.rand(100, 1, dtype=torch.float64) + 0.5
    Y = sh_basis(d, 6)
    S = sh_basis(d * r, 6, normalize=False)
    ls = torch.tensor([l for l in range(7) for _ in range(2 * l + 1)], dtype=torch.float64)
    torch.testing.assert_close(S, Y * r**ls, rtol=1e-12, atol=1e-13)


# --------------------------------------------------------------------------- autograd
def hard_points():
    e = 1e-12
    return torch.tensor([[0, 0, 1], [0, 0, -1], [1, 0, 0], [0, -1, 0], [-1, 0, 0], [0, 1, 0],
                         [e, 0, 1], [0, e, -1], [e, -e, 1], [0.3, -0.5, 0.8]],
                        dtype=torch.float64)


@pytest.mark.parametrize("L", [2, 6])
def test_gradcheck_at_poles_and_axes(L):
    d = (hard_points() * 1.3).requires_grad_()
    assert gradcheck(lambda x: sh_basis(x, L), (d,))
    assert gradgradcheck(lambda x: sh_basis(x, L), (d,))


def test_gradcheck_normalize_false_and_sh_eval():
    d = random_dirs(5, seed=8).requires_grad_()
    c = torch.randn(2, 3, 16, dtype=torch.float64, requires_grad=True)
    assert gradcheck(lambda x: sh_basis(x, 3, normalize=False), (d,))
    assert gradcheck(lambda a, x: sh_eval(a, x[:, None, :].expand(5, 2, 3)[:2]), (c, d))


@pytest.mark.parametrize("L", [1, 4, 13])
def test_analytic_chunked_backward_equals_autograd_of_reference(monkeypatch, L):
    import torch_sh.basis as basis

    K = (L + 1) ** 2
    monkeypatch.setattr(basis, "CHUNK_ELEMENTS", K * 300)
    d = (random_dirs(1000, seed=9) * 1.1).requires_grad_()
    g = torch.randn(1000, K, dtype=torch.float64)
    (fast,) = torch.autograd.grad(sh_basis(d, L, normalize=False), d, g)
    (ref,) = torch.autograd.grad(_solid_reference(d, L), d, g)
    torch.testing.assert_close(fast, ref, rtol=1e-11, atol=1e-11 * 1.1**L)


def test_gradients_finite_for_zero_and_tiny_vectors():
    d = torch.tensor([[0.0, 0.0, 0.0], [1e-30, 0, 0], [0, 0, 1e30]], requires_grad=True)
    Y = sh_basis(d, 8)
    Y.sum().backward()
    assert torch.isfinite(Y).all() and torch.isfinite(d.grad).all()
    assert (d.grad[0] == 0).all()


# --------------------------------------------------------------------------- hard cases
def test_high_order_float32_finite_and_accurate():
    d = random_dirs(500, seed=10)
    for L in (32, 64):
        Y32 = sh_basis(d.float(), L)
        assert torch.isfinite(Y32).all()
        ref = sh_basis(d.float().double(), L)
        rel = (Y32.double() - ref).abs().max() / band_scale(L)
        assert rel < 6e-8 * (L + 1) ** 2


def test_scale_invariance_extreme_magnitudes(dtype):
    d = random_dirs(64, dtype=dtype, seed=11)
    Y = sh_basis(d, 10)
    for s in (1e-30, 1e30):
        Ys = sh_basis(d * s, 10)
        assert torch.isfinite(Ys).all()
        torch.testing.assert_close(Ys, Y, rtol=0, atol=TOL[dtype] * 10)


def test_zero_vector_gives_isotropic_row(dtype):
    Y = sh_basis(torch.zeros(2, 3, dtype=dtype), 5)
    expected = torch.zeros(2, 36, dtype=dtype)
    expected[:, 0] = 0.5 / math.sqrt(math.pi)
    assert torch.equal(Y, expected)


def test_nan_and_inf_rows_are_nan_and_do_not_leak():
    d = torch.tensor([[0.0, 0, 1], [float("nan"), 0, 1], [float("inf"), 0, 0], [0, 1.0, 0]])
    Y = sh_basis(d, 3)
    assert torch.isnan(Y[1:3, 1:]).all()
    assert (Y[:, 0] == 0.5 / math.sqrt(math.pi)).all()  # Y_00 is a constant
    assert torch.isfinite(Y[[0, 3]]).all()
    torch.testing.assert_close(Y[[0, 3]], sh_basis(d[[0, 3]], 3))


def test_empty_noncontiguous_and_broadcast_inputs():
    assert sh_basis(torch.zeros(0, 3), 4).shape == (0, 25)
    assert sh_basis(torch.zeros(2, 0, 3), 1).shape == (2, 0, 4)
    d = random_dirs(40, seed=12)
    base = sh_basis(d, 5)
    nc = torch.stack([d[:, 0], d[:, 1], d[:, 2]], 0).T  # transposed storage
    assert not nc.is_contiguous()
    torch.testing.assert_close(sh_basis(nc, 5), base, rtol=0, atol=0)
    b = d[:1].expand(7, 3)
    torch.testing.assert_close(sh_basis(b, 5), base[:1].expand(7, 36), rtol=0, atol=0)
    assert sh_basis(d.reshape(4, 10, 3), 5).shape == (4, 10, 36)


def test_out_argument():
    d = random_dirs(300, seed=13)
    buf = torch.full((300, 16), float("nan"), dtype=torch.float64)
    with torch.no_grad():
        r = sh_basis(d, 3, out=buf)
    assert r is buf
    torch.testing.assert_close(buf, sh_basis(d, 3), rtol=0, atol=0)
    with pytest.raises(ValueError, match="out must be"):
        sh_basis(d, 3, out=torch.empty(300, 9, dtype=torch.float64))
    with pytest.raises(RuntimeError, match="autograd"):
        sh_basis(d.clone().requires_grad_(), 3, out=buf)


# --------------------------------------------------------------------------- bad input
def test_bad_input_messages():
    with pytest.raises(ValueError, match=r"\(\*, 3\), got \(5, 2\)"):
        sh_basis(torch.zeros(5, 2), 2)
    with pytest.raises(ValueError, match=">= 0, got -1"):
        sh_basis(torch.zeros(5, 3), -1)
    with pytest.raises(TypeError, match="int"):
        sh_basis(torch.zeros(5, 3), 2.0)
    with pytest.raises(TypeError, match="floating-point"):
        sh_basis(torch.zeros(5, 3, dtype=torch.int64), 2)
    with pytest.raises(TypeError, match="torch.Tensor"):
        sh_basis(np.zeros((5, 3)), 2)
    with pytest.raises(ValueError, match="K = 10"):
        sh_eval(torch.zeros(3, 10), torch.zeros(3))


# --------------------------------------------------------------------------- eval / module
def test_sh_eval_and_module_agree_with_basis():
    d = random_dirs(20, seed=14)
    c = torch.randn(4, 1, 3, 25, dtype=torch.float64)
    f = sh_eval(c, d.reshape(4, 5, 1, 3).expand(4, 5, 1, 3).reshape(4, 5, 3)[:, :1])
    Y = sh_basis(d.reshape(4, 5, 3)[:, :1], 4)  # (4, 1, 25)
    torch.testing.assert_close(f, (c * Y[:, :, None, :]).sum(-1))
    m = SphericalHarmonics(4)
    assert "l_max=4" in repr(m)
    torch.testing.assert_close(m(d), sh_basis(d, 4), rtol=0, atol=0)


def test_device_and_dtype_follow_input(device, dtype):
    d = random_dirs(10, dtype=dtype, device=device)
    Y = sh_basis(d, 3)
    assert Y.device == d.device and Y.dtype == dtype


def test_normalized_backward_equals_autograd_of_reference():
    from torch_sh.basis import normalize_dirs

    d = (random_dirs(500, seed=15) * torch.rand(500, 1, dtype=torch.float64) * 3).requires_grad_()
    g = torch.randn(500, 49, dtype=torch.float64)
    (fast,) = torch.autograd.grad(sh_basis(d, 6), d, g)
    (ref,) = torch.autograd.grad(_solid_reference(normalize_dirs(d), 6), d, g)
    torch.testing.assert_close(fast, ref, rtol=1e-10, atol=1e-10)


# --------------------------------------------------------------------------- issue 11
@pytest.mark.parametrize("dtype,scale,k", [(torch.float32, 1e-39, 130), (torch.float32, 1e-44, 146),
                                           (torch.float64, 1e-310, 1030),
                                           (torch.float64, 1e-320, 1062)])
def test_subnormal_directions_values_and_gradients(dtype, scale, k):
    """Subnormal vectors are ordinary directions: values and gradients (fast backward and
    the double-backward path) match float64 at the exactly rescaled point ``d · 2^k``."""
    d = torch.cat([torch.eye(3, dtype=torch.float64), random_dirs(5, seed=16)]).to(dtype) * scale
    assert (d[d != 0].abs() < torch.finfo(dtype).tiny).all() and (d.abs().amax(1) > 0).all()
    ref_d = d.double() * 2.0 ** (k // 2) * 2.0 ** (k - k // 2)
    L = 3
    # gradients ~ |g|/|d|: keep them below the dtype's max
    g = torch.randn(d.shape[0], (L + 1) ** 2, dtype=torch.float64,
                    generator=torch.Generator().manual_seed(0))
    g = g * (1e-3 * scale / torch.finfo(dtype).tiny)
    x = ref_d.clone().requires_grad_()
    (ref_grad,) = torch.autograd.grad(sh_basis(x, L), x, g)
    ref_grad = ref_grad * 2.0 ** (k // 2) * 2.0 ** (k - k // 2)  # chain rule of d · 2^k
    tol = TOL[dtype] * 10
    torch.testing.assert_close(normalize_dirs(d).double(), normalize_dirs(ref_d), rtol=0, atol=tol)
    x = d.clone().requires_grad_()
    Y = sh_basis(x, L)
    torch.testing.assert_close(Y.double(), sh_basis(ref_d, L), rtol=0, atol=tol)
    assert torch.equal(Y[:3].detach(), sh_basis(torch.eye(3, dtype=dtype), L))  # axes: exact
    for create_graph in (False, True):
        (grad,) = torch.autograd.grad(sh_basis(x, L), x, g.to(dtype), create_graph=create_graph)
        assert torch.isfinite(grad).all()
        torch.testing.assert_close(grad.double(), ref_grad, rtol=tol,
                                   atol=tol * float(ref_grad.abs().max()))


def test_scratch_is_sized_by_the_directions_given():
    """One direction at l_max 600 (float64, K = 361201) allocates O(K), not a (K, 256)
    scratch (740 MB before): the peak RSS of a fresh process grows by < 150 MB."""
    import subprocess
    import sys

    code = ("import resource, torch\n"
            "from torch_sh import sh_basis\n"
            "torch.set_num_threads(1)\n"
            "sh_basis(torch.tensor([[0.3, 0.4, 0.866]], dtype=torch.float64), 8)\n"
            "before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
            "d = torch.tensor([[0.3, 0.4, 0.866]], dtype=torch.float64, requires_grad=True)\n"
            "Y = sh_basis(d, 600)\n"
            "Y.sum().backward()\n"
            "assert bool(Y.isfinite().all()) and bool(d.grad.isfinite().all())\n"
            "print((resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024)\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr
    assert float(res.stdout) < 150, f"peak RSS grew by {float(res.stdout):.0f} MB"


def test_memory_budget_is_checked_before_allocating(monkeypatch):
    import torch_sh.basis as basis

    monkeypatch.setattr(basis, "MEMORY_BUDGET", 1 << 20)  # 1 MiB
    d = random_dirs(3000, seed=17)                       # the result alone is 1.9 MB
    with pytest.raises(MemoryError, match=r"l_max=8 for 3000 directions .* GiB.*"
                                          r"pass at most \d+ directions per call"):
        sh_basis(d, 8)
    n = int(str(pytest.raises(MemoryError, sh_basis, d, 8).value).split("at most ")[1].split()[0])
    assert 0 < n < 3000
    sh_basis(d[:n], 8)                                             # the advice works
    with pytest.raises(MemoryError):
        sh_basis(d[:n + 1], 8)
    with pytest.raises(MemoryError, match="lower l_max"):
        sh_basis(d[:1], 400)                                       # K alone is over
    with torch.no_grad():  # a given out= is not counted: only the scratch
        sh_basis(d[:1000], 8, out=torch.empty(1000, 81, dtype=torch.float64))


def test_table_caches_are_bounded_by_bytes(monkeypatch):
    """A sweep over orders keeps at most each cache's byte bound of tables (unbounded,
    l_max 0…299 kept 286 MB), and evicted tables are rebuilt identically."""
    import torch_sh.basis as basis
    from torch_sh._cache import tensor_nbytes

    monkeypatch.setenv("TORCH_SH_NO_EXT", "1")  # the eager path's tables (not the fused kernel)
    caches = (basis._recurrence_tables, basis._derivative_tables, basis._tables_as)
    assert all(c.max_bytes <= 32 << 20 for c in caches)
    for c in caches:
        monkeypatch.setattr(c, "max_bytes", 1 << 20)
        c.cache_clear()
    d = random_dirs(3, seed=18).requires_grad_()
    first = sh_basis(d, 180)
    swept = 0
    for L in range(100, 260, 20):
        sh_basis(d, L).sum().backward()
        swept += tensor_nbytes(basis._recurrence_tables(L))
    assert swept > 3 << 20                                         # more than the bound…
    for c in caches:
        assert 0 < c.cache_info().nbytes <= 1 << 20               # …is never kept
    assert torch.equal(sh_basis(d, 180), first)
    for c in caches:
        c.cache_clear()


@pytest.mark.parametrize("half", [torch.float16, torch.bfloat16])
def test_half_precision_is_computed_in_float32(half):
    """Dtype policy: float16/bfloat16 in, computed in float32, returned in the input dtype
    (values, gradients, out=, sh_eval)."""
    d = random_dirs(50, seed=19).to(half)
    Y = sh_basis(d, 6)
    assert Y.dtype == half and torch.equal(Y, sh_basis(d.float(), 6).to(half))
    x, x32 = d.clone().requires_grad_(), d.float().requires_grad_()
    g = torch.randn(50, 49, generator=torch.Generator().manual_seed(1))
    (gx,) = torch.autograd.grad(sh_basis(x, 6), x, g.to(half))
    (g32,) = torch.autograd.grad(sh_basis(x32, 6), x32, g.to(half).float())
    assert gx.dtype == half and torch.equal(gx, g32.to(half))
    buf = torch.empty(50, 49, dtype=half)
    with torch.no_grad():
        assert sh_basis(d, 6, out=buf) is buf and torch.equal(buf, Y)
    c = torch.randn(50, 2, 49, generator=torch.Generator().manual_seed(2)).to(half)
    f = sh_eval(c, d)
    assert f.dtype == half
    assert torch.equal(f, sh_eval(c.float(), d.float()).to(half))


def test_dtype_policy_errors_name_the_dtypes():
    with pytest.raises(TypeError, match="float16, bfloat16, float32 or float64"):
        sh_basis(torch.zeros(2, 3, dtype=torch.int32), 2)
    with pytest.raises(TypeError, match="float16, bfloat16, float32 or float64"):
        sh_eval(torch.zeros(2, 9, dtype=torch.int64), torch.zeros(3))
    with pytest.raises(TypeError, match=r"coeffs and dirs must share one dtype, got "
                                        r"torch.float32 and torch.float64"):
        sh_eval(torch.zeros(2, 9), torch.zeros(3, dtype=torch.float64))
    with pytest.raises(TypeError, match=r"coeffs and dirs must share one dtype, got "
                                        r"torch.float16 and torch.float32"):
        sh_eval(torch.zeros(2, 9, dtype=torch.float16), torch.zeros(3))


def test_float32_beyond_its_range_is_computed_in_float64():
    """Q̄_l^m = P̄_l^m / sin^m θ reaches 1e38 near l = 186 (near the poles first), where
    float32 gave NaN rows (4 % of random directions at l_max = 200): such orders are
    computed in float64 and returned in float32."""
    t = torch.tensor([0.0, 1e-6, 1e-3, 1e-2, 0.1, 0.5, 1.5], dtype=torch.float64)
    d = torch.cat([torch.stack([t.sin() * 0.6, t.sin() * 0.8, t.cos()], -1),
                   random_dirs(300, seed=20)])
    x = d.float().requires_grad_()
    Y = sh_basis(x, 200)
    assert Y.dtype == torch.float32 and torch.isfinite(Y).all()
    torch.testing.assert_close(Y, sh_basis(d.float().double(), 200).float(), rtol=0, atol=0)
    Y[:, -401:].sum().backward()
    assert torch.isfinite(x.grad).all()


def test_band_index_values_and_cache_bounded_by_bytes(monkeypatch):
    """One home for the band of each flat index (window, convolution, conventions use it);
    its (K,) tensors are held in a byte-bounded cache (issue 11 items 15, 25)."""
    from torch_sh.basis import _band_index, band_index, index_lm

    assert band_index(5).tolist() == [index_lm(i)[0] for i in range(36)]
    monkeypatch.setattr(_band_index, "max_bytes", 64 << 10)
    _band_index.cache_clear()
    for L in range(0, 80, 4):
        assert band_index(L).shape == ((L + 1) ** 2,)
        assert _band_index.nbytes() <= 64 << 10
    assert 0 < _band_index.cache_info().entries < 20
    _band_index.cache_clear()


@pytest.mark.parametrize("N", [1000, 300000], ids=["one chunk", "many chunks"])
def test_out_may_overlap_dirs(N):
    """Issue 22: sh_basis(x, L, out=buf) with x a view of buf was wrong in 744 of 1000 rows
    on the fused path, and on the eager one wherever a chunk's output overwrote a later
    chunk's input: dirs is now read from a copy."""
    buf = torch.randn(N * 9, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    x = buf[:3 * N].view(N, 3)
    ref = sh_basis(x.clone(), 2)
    with torch.no_grad():
        assert sh_basis(x, 2, out=buf.view(N, 9)).data_ptr() == buf.data_ptr()
    assert torch.equal(buf.view(N, 9), ref)


def test_orders_above_the_fused_kernels_bound(backend, monkeypatch):
    """Found attacking issue 22: l_max 4097 raised the fused kernel's own RuntimeError
    ("expected 0 <= l_max <= 4096") although l_max may be any int: above the kernel's bound
    (checked here against the kernel itself) the eager path serves it."""
    import torch_sh.basis as basis
    from torch_sh import _fused

    if backend == "fused" and _fused.available():
        L, empty = basis._FUSED_MAX_L, torch.empty(0, 3, dtype=torch.float64)
        _fused.fill(empty, L, empty.new_empty(0, (L + 1) ** 2))     # the bound itself serves
        with pytest.raises(RuntimeError, match=f"l_max <= {L}"):
            _fused.fill(empty, L + 1, empty.new_empty(0, (L + 2) ** 2))
    d = random_dirs(40, seed=31)
    ref = sh_basis(d, 10)
    monkeypatch.setattr(basis, "_FUSED_MAX_L", 9)                  # a bound below the call
    torch.testing.assert_close(sh_basis(d, 10), ref, rtol=0, atol=1e-13)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_normalize_fast_path_is_bitwise_the_scaled_one(dtype):
    """Rows whose largest component lies within 2^±20 are divided by their length directly
    (a third of the passes): bitwise the power-of-two-scaled result, over scales 2^-19 to
    2^19; a batch with one tiny row takes the scaled path for all."""
    from torch_sh import basis

    g = torch.Generator().manual_seed(5)
    v = torch.randn(20000, 3, dtype=dtype, generator=g) * torch.exp2(
        torch.randint(-19, 19, (20000, 1), generator=g)).to(dtype)
    big = v.abs().amax(-1, keepdim=True)
    s1, s2 = basis._pow2_factors(big)
    u = v * s1 * s2
    assert torch.equal(basis.normalize_dirs(v), u / (u * u).sum(-1, keepdim=True).sqrt())
    w = torch.cat([v[:4], torch.tensor([[1e-30, 0, 0]], dtype=dtype)])
    torch.testing.assert_close(basis.normalize_dirs(w)[4], torch.tensor([1.0, 0, 0],
                                                                        dtype=dtype))
