"""The fused rotation kernel (csrc/rotation.cpp) against the eager recursion.

The eager reference runs with ``TORCH_SH_NO_EXT=1`` in the same process. Tolerances:
float64 within 1e-12 (the kernel repeats the eager steps, in practice bit for bit); a
float32 result computed in float64 is that float64 value rounded once, so two paths whose
float64 values differ by ~1e-16 can round to neighbouring floats: one float32 ulp of a
value, ``2⁻²³·|v|``; float32 computed in float32 and the float32 sums of ``rotate`` may
differ in the order of their ``r = 2l+1`` terms, a difference of at most ``r·ε`` times the
sum of their magnitudes (``ε = 2⁻²⁴``), bounded here by ``r·ε·√r·max|c|``.
"""

import math

import pytest
import torch

from tests.conftest import require_family
from tests.test_rotation import F64, g_seed, hard_rotations, random_rotations
from torch_sh import rotation
from torch_sh.rotation import rotate, rotation_matrices

F32 = torch.float32
EPS32 = 2.0 ** -24


@pytest.fixture(scope="module")
def kernel(fused):
    """The rotation family built (skips where it cannot be)."""
    return require_family(fused, "rotation")


@pytest.fixture
def calls(kernel, monkeypatch):
    """Names of the fused ops called (``_fused.ops`` wrapped)."""
    seen = []
    real = kernel.ops

    class Spy:
        def __init__(self, ns):
            self.ns = ns

        def __getattr__(self, name):
            seen.append(name)
            return getattr(self.ns, name)

    monkeypatch.setattr(kernel, "ops", lambda ext="sh": Spy(real(ext)))
    return seen


def eager(monkeypatch, fn):
    """``fn()`` on the eager path (TORCH_SH_NO_EXT=1), the environment restored after."""
    with monkeypatch.context() as m:
        m.setenv("TORCH_SH_NO_EXT", "1")
        return fn()


def hard_set(dtype, n_random=40, seed=0):
    """Random rotations, identity, exact half turns (poles of both Euler charts) and
    rotations within 1e-8 of the identity and of a half turn."""
    return hard_rotations(n_random, seed).to(dtype)


def ulp_tol(dtype, cdt, v, r=1):
    """Tolerance on values ``v``: see the module docstring."""
    if dtype == F64:
        return 1e-12
    if cdt == F64:
        return 2 * EPS32 * max(v.abs().max().item(), 1.0)
    return r * EPS32 * math.sqrt(r) * max(v.abs().max().item(), 1.0)


@pytest.mark.parametrize("dtype,cdt", [(F64, F64), (F32, F64), (F32, F32)],
                         ids=["f64", "f32-in-f64", "f32-in-f32"])
@pytest.mark.parametrize("L", [0, 1, 2, 4, 9, 16, 32, 48])
def test_blocks_fused_equals_eager(monkeypatch, calls, dtype, cdt, L):
    R = hard_set(dtype, seed=L)
    ref = eager(monkeypatch, lambda: rotation_matrices(R, L, compute_dtype=cdt))
    assert calls == []
    new = rotation_matrices(R, L, compute_dtype=cdt)
    assert calls == ["rotation_blocks"]
    for l, (a, b) in enumerate(zip(new, ref)):
        assert a.dtype == dtype and a.shape == b.shape and a.is_contiguous()
        torch.testing.assert_close(a, b, rtol=0, atol=ulp_tol(dtype, cdt, b, 2 * l + 1))


@pytest.mark.parametrize("dtype,cdt", [(F64, F64), (F32, F64), (F32, F32)],
                         ids=["f64", "f32-in-f64", "f32-in-f32"])
@pytest.mark.parametrize("L", [0, 1, 3, 8, 16])
def test_rotate_fused_equals_eager(monkeypatch, calls, dtype, cdt, L):
    R = hard_set(dtype, seed=100 + L)
    n, K = R.shape[0], (L + 1) ** 2
    shared = torch.randn(1, 3, K, generator=g_seed(L), dtype=F64).to(dtype)
    each = torch.randn(n, 2, K, generator=g_seed(L + 1), dtype=F64).to(dtype)
    for c in (shared, each):
        ref = eager(monkeypatch, lambda c=c: rotate(c, R, compute_dtype=cdt))
        calls.clear()
        new = rotate(c, R, compute_dtype=cdt)
        assert calls == ["rotation_rotate"]
        assert new.dtype == dtype and new.shape == ref.shape
        torch.testing.assert_close(new, ref, rtol=0, atol=ulp_tol(dtype, cdt, c, 2 * L + 1))


def test_rotate_above_the_switch_point_keeps_eager_high_bands(monkeypatch, calls):
    """l_max 20: bands ≤ 16 fused, 17 … 20 by the eager quarter turns."""
    R = hard_set(F64, n_random=5)
    c = torch.randn(1, 2, 21 ** 2, generator=g_seed(3), dtype=F64)
    ref = eager(monkeypatch, lambda: rotate(c, R))
    new = rotate(c, R)
    assert calls == ["rotation_rotate"]
    torch.testing.assert_close(new, ref, rtol=0, atol=1e-12)
    refb = eager(monkeypatch, lambda: rotation_matrices(R, 50))
    newb = rotation_matrices(R, 50)
    for a, b in zip(newb, refb):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-12)


@pytest.mark.parametrize("shape", [(2, 3), (1,), (7, 1, 2)])
def test_batch_shapes(monkeypatch, calls, shape):
    R = random_rotations(math.prod(shape), seed=5).reshape(*shape, 3, 3)
    ref = eager(monkeypatch, lambda: rotation_matrices(R, 3))
    new = rotation_matrices(R, 3)
    assert "rotation_blocks" in calls
    for a, b in zip(new, ref):
        assert a.shape == b.shape == (*shape, *b.shape[-2:])
        torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
    for c_shape in ((1, 3, 16), (*shape, 3, 16), (2, *shape, 3, 16)):
        c = torch.randn(c_shape, generator=g_seed(6), dtype=F64)
        ref = eager(monkeypatch, lambda c=c: rotate(c, R))
        new = rotate(c, R)
        assert new.shape == ref.shape
        torch.testing.assert_close(new, ref, rtol=0, atol=1e-12)


@pytest.mark.parametrize("shape", [(0,), (2, 0), (0, 4)])
def test_empty_batches(calls, shape):
    R = torch.empty(*shape, 3, 3, dtype=F64)
    D = rotation_matrices(R, 4)
    assert [tuple(d.shape) for d in D] == [(*shape, 2 * l + 1, 2 * l + 1) for l in range(5)]
    out = rotate(torch.randn(1, 3, 25, dtype=F64), R)
    assert out.shape == (*shape, 3, 25)


def test_large_batch_over_threads(monkeypatch, calls):
    """Many lane blocks and chunks (a partial last block), every thread's result checked."""
    R = random_rotations(20_003, seed=7, dtype=F32)
    c = torch.randn(1, 3, 25, generator=g_seed(8))
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        new, rot = rotation_matrices(R, 4), rotate(c, R)
    finally:
        torch.set_num_threads(threads)
    ref = eager(monkeypatch, lambda: rotation_matrices(R, 4))
    for a, b in zip(new, ref):
        torch.testing.assert_close(a, b, rtol=0, atol=ulp_tol(F32, F64, b))
    ref = eager(monkeypatch, lambda: rotate(c, R))
    torch.testing.assert_close(rot, ref, rtol=0, atol=ulp_tol(F32, F64, ref))


@pytest.mark.parametrize("bad", ["scaled", "nan", "reflection"])
def test_non_rotations_are_rejected_on_the_fused_path(calls, bad):
    R = random_rotations(50, seed=9)
    R[17] = {"scaled": 1.01 * R[17], "nan": R[17] * math.nan,
             "reflection": -R[17]}[bad]
    with pytest.raises(ValueError, match="flat batch index 17"):
        rotation_matrices(R, 3)
    with pytest.raises(ValueError, match="flat batch index 17"):
        rotate(torch.randn(1, 3, 16, dtype=F64), R)
    assert calls == ["rotation_blocks", "rotation_rotate"]


def test_fallback_without_extension_gives_the_same_values(monkeypatch, calls):
    R = hard_set(F32)
    c = torch.randn(1, 3, 36, generator=g_seed(10))
    monkeypatch.setenv("TORCH_SH_NO_EXT", "1")
    old = rotation_matrices(R, 5), rotate(c, R)
    assert calls == []
    monkeypatch.delenv("TORCH_SH_NO_EXT")
    new = rotation_matrices(R, 5), rotate(c, R)
    assert calls == ["rotation_blocks", "rotation_rotate"]
    for a, b in zip(new[0], old[0]):
        torch.testing.assert_close(a, b, rtol=0, atol=ulp_tol(F32, F64, b))
    torch.testing.assert_close(new[1], old[1], rtol=0, atol=ulp_tol(F32, F64, c))


def test_other_dtypes_devices_and_autograd_take_the_eager_path(calls):
    R = random_rotations(9, seed=11)
    rotation_matrices(R, 3, compute_dtype=F32)                  # float64 in float32: eager
    rotation_matrices(R.requires_grad_(), 3)                    # a gradient w.r.t. R: eager
    rotate(torch.randn(1, 2, 16, dtype=F64), R)
    assert calls == []
    assert not rotation._fusable(R.detach().to("meta"), F64)
    if torch.cuda.is_available():
        rotation_matrices(R.detach().cuda(), 3)
        assert calls == []


def test_coefficient_gradient_uses_the_kernel(calls):
    """The gradient w.r.t. the coefficients alone (a rotation by Rᵀ) runs fused; gradcheck."""
    R = hard_set(F64, n_random=3)
    c = torch.randn(R.shape[0], 2, 9, generator=g_seed(12), dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: rotate(x, R), (c,))
    assert set(calls) == {"rotation_rotate"}
