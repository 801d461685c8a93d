import math

import numpy as np
import pytest
import torch
from torch.autograd import gradcheck, gradgradcheck

from tests.conftest import TOL, random_dirs
from tests.oracle import rotation_numpy as oracle
from torch_sh import sh_basis, sh_eval
from torch_sh.conventions import from_e3nn, rotation_to_e3nn, to_e3nn
from torch_sh.rotation import (
    SHRotation,
    apply_blocks,
    blocks_to_dense,
    check_rotation,
    nearest_rotation,
    rotate,
    rotate_about_z,
    rotate_z,
    rotate_zonal,
    rotation_from_axis_angle,
    rotation_from_euler,
    rotation_from_quaternion,
    rotation_matrices,
)

F64 = torch.float64


def random_rotations(n, seed=0, dtype=F64):
    g = torch.Generator().manual_seed(seed)
    return rotation_from_quaternion(torch.randn(n, 4, generator=g, dtype=F64)).to(dtype)


def g_seed(seed):
    return torch.Generator().manual_seed(seed)


def band(l):
    return slice(l * l, (l + 1) ** 2)


def orthogonality_errors(blocks):
    """max |D Dᵀ − I| per band, in float64 whatever the blocks' dtype."""
    out = []
    for l, D in enumerate(blocks):
        D = D.double()
        out.append((D @ D.mT - torch.eye(2 * l + 1, dtype=F64)).abs().max().item())
    return out


def equivariance_errors(R, x, L):
    """Per band max |Y(R x) − D_l Y(x)| over rotations R (n, 3, 3) and points x (p, 3)."""
    D = rotation_matrices(R, L)
    lhs = sh_basis(x[None] @ R.mT, L).double()                        # (n, p, K)
    Y = sh_basis(x, L).double()
    return [(lhs[..., band(l)] - Y[None, :, band(l)] @ D[l].double().mT).abs().max().item()
            for l in range(L + 1)]


def axis_rotation(axis, angle, dtype=F64):
    return torch.from_numpy(oracle.rotation_about(axis, angle)).to(dtype)


# --------------------------------------------------------------------------- equivariance
def test_equivariance_float64_to_32():
    errs = equivariance_errors(random_rotations(20, seed=1), random_dirs(50, seed=2), 32)
    assert max(errs) <= 1e-10, errs


def test_equivariance_float64_to_64():
    # Stated bound: the recursion's error grows with l (≈ 5e-14 at l = 32, ≈ 5e-11 at 64).
    errs = equivariance_errors(random_rotations(8, seed=3), random_dirs(30, seed=4), 64)
    assert max(errs[:33]) <= 1e-10, errs[:33]
    assert max(errs) <= 1e-9, errs


def test_equivariance_float32_to_32():
    # Stated bound, relative to the band's scale √((2l+1)/4π): 1e-7 (l+1)². It is set by
    # sh_basis's own float32 error; D itself is within 1e-7 of float64 (next test).
    errs = equivariance_errors(random_rotations(10, seed=5, dtype=torch.float32),
                               random_dirs(40, seed=6, dtype=torch.float32), 32)
    for l, e in enumerate(errs):
        assert e / math.sqrt((2 * l + 1) / (4 * math.pi)) <= 1e-7 * (l + 1) ** 2, (l, e)


def test_float32_is_float64_rounded_once():
    R = random_rotations(30, seed=7, dtype=torch.float32)
    D32 = rotation_matrices(R, 32)
    D64 = rotation_matrices(R.double(), 32)
    assert all(D.dtype == torch.float32 for D in D32)
    errs = [(a.double() - b).abs().max().item() for a, b in zip(D32, D64)]
    assert max(errs) <= 1e-7, errs


def test_against_numpy_oracle():
    R = random_rotations(4, seed=8)
    D = rotation_matrices(R, 16)
    for b in range(4):
        ref = oracle.wigner_blocks(R[b].numpy(), 16)
        for l in range(17):
            np.testing.assert_allclose(D[l][b].numpy(), ref[l], rtol=0, atol=TOL[F64])


def test_against_e3nn():
    o3 = pytest.importorskip("e3nn.o3")
    L = 10
    R = random_rotations(6, seed=9)
    ours = rotation_matrices(R, L)
    theirs = o3.Irreps.spherical_harmonics(L).D_from_matrix(rotation_to_e3nn(R))
    # Same real functions and m order (conventions.py): only the frame changes. e3nn's
    # float64 D_from_matrix is orthogonal to 1e-13 but is the D of a rotation off by ~1e-7
    # (its own equivariance error is ≈ 5e-6 at l = 10), hence the loose tolerance.
    for l in range(L + 1):
        torch.testing.assert_close(ours[l], theirs[..., band(l), band(l)], rtol=0, atol=1e-5)
    c = torch.randn(6, 2, (L + 1) ** 2, dtype=F64)
    torch.testing.assert_close(rotate(c, R),
                               from_e3nn(to_e3nn(c) @ theirs.mT), rtol=0, atol=1e-5)


# --------------------------------------------------------------------------- group properties
def test_identity_and_band_1():
    D = rotation_matrices(torch.eye(3, dtype=F64), 20)
    for l, B in enumerate(D):
        torch.testing.assert_close(B, torch.eye(2 * l + 1, dtype=F64), rtol=0, atol=1e-15)
    R = random_rotations(5, seed=10)
    D1 = rotation_matrices(R, 1)[1]
    p = [1, 2, 0]                                    # (y, z, x)
    torch.testing.assert_close(D1, R[:, p][:, :, p], rtol=0, atol=1e-15)
    assert torch.equal(rotation_matrices(R, 0)[0], torch.ones(5, 1, 1, dtype=F64))


def test_homomorphism_and_transpose():
    R1, R2 = random_rotations(10, seed=11), random_rotations(10, seed=12)
    L = 24
    D1, D2, D12 = (rotation_matrices(R, L) for R in (R1, R2, R1 @ R2))
    DT = rotation_matrices(R1.mT, L)
    for l in range(L + 1):
        torch.testing.assert_close(D12[l], D1[l] @ D2[l], rtol=0, atol=1e-12)
        torch.testing.assert_close(DT[l], D1[l].mT, rtol=0, atol=1e-12)


def test_orthogonality_float64_at_32_and_64():
    errs = orthogonality_errors(rotation_matrices(random_rotations(10, seed=13), 64))
    assert max(errs[:33]) <= 1e-13, errs[:33]
    assert max(errs) <= 1e-9, errs          # stated bound at l = 64 (measured ≈ 3e-11)


def test_orthogonality_float32_target():
    R = random_rotations(200, seed=14, dtype=torch.float32)
    errs = orthogonality_errors(rotation_matrices(R, 32))
    assert errs[16] <= 1e-6 and errs[32] <= 1e-6, (errs[16], errs[32])
    assert max(errs) <= 2e-7, errs


def test_float32_compute_dtype_is_faster_and_coarser():
    # compute_dtype=float32 skips the float64 recursion: ≈ 1e-6 at l = 16 (stated bound 3e-6).
    R = random_rotations(100, seed=15, dtype=torch.float32)
    errs = orthogonality_errors(rotation_matrices(R, 16, compute_dtype=torch.float32))
    assert max(errs) <= 3e-6, errs
    ref = rotation_matrices(R.double(), 16)
    fast = rotation_matrices(R, 16, compute_dtype=torch.float32)
    assert max((a.double() - b).abs().max().item() for a, b in zip(fast, ref)) <= 3e-6


# --------------------------------------------------------------------------- hard cases
@pytest.mark.parametrize("axis", [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 1)],
                         ids=["x", "y", "z", "diag"])
def test_half_turns(axis):
    R = axis_rotation(axis, math.pi)
    L = 16
    D = rotation_matrices(R, L)
    ref = oracle.wigner_blocks(R.numpy(), L)
    for l in range(L + 1):
        np.testing.assert_allclose(D[l].numpy(), ref[l], rtol=0, atol=TOL[F64])
        # a half turn is an involution: D² = I
        torch.testing.assert_close(D[l] @ D[l], torch.eye(2 * l + 1, dtype=F64), rtol=0,
                                   atol=1e-13)
    if axis == (0, 0, 1):  # about z: c_lm → (−1)^m c_lm exactly on the diagonal
        for l in range(L + 1):
            signs = torch.tensor([(-1.0) ** m for m in range(-l, l + 1)], dtype=F64)
            torch.testing.assert_close(D[l], torch.diag(signs), rtol=0, atol=1e-14)


def test_near_identity():
    R = axis_rotation((0.3, -0.5, 0.8), 1e-8)
    L = 32
    D = rotation_matrices(R, L)
    x = random_dirs(40, seed=16)
    assert max(equivariance_errors(R[None], x, L)) <= 1e-12
    for l in range(L + 1):
        dev = (D[l] - torch.eye(2 * l + 1, dtype=F64)).abs().max().item()
        assert (0 < dev or l == 0) and dev <= 2e-8 * (l + 1), (l, dev)  # ≈ l · angle


def test_matrices_orthonormal_only_to_1e6():
    R = random_rotations(50, seed=17)
    g = torch.Generator().manual_seed(18)
    noisy = R + 1e-6 * torch.randn(R.shape, generator=g, dtype=F64)
    Q = nearest_rotation(noisy)
    # Accepted within atol, and D is that of the nearest rotation, orthogonal to rounding.
    D = rotation_matrices(noisy, 32)
    D_near = rotation_matrices(Q, 32)
    assert max(orthogonality_errors([d[0] for d in D])) <= 1e-13
    for l in range(33):
        torch.testing.assert_close(D[l], D_near[l], rtol=0, atol=1e-12)
    # ... which differs from the clean rotation by ≈ l · 1e-6
    D_clean = rotation_matrices(R, 32)
    dev = max((a - b).abs().max().item() for a, b in zip(D, D_clean))
    assert dev <= 32 * 2e-6, dev
    # with a tolerance below the noise, it is an error unless projection is asked for
    with pytest.raises(ValueError, match="rotation"):
        rotation_matrices(noisy, 4, atol=1e-8)
    D_proj = rotation_matrices(noisy, 4, atol=1e-8, orthonormalize=True)
    torch.testing.assert_close(D_proj[4], D_near[4], rtol=0, atol=1e-12)


def test_nearest_rotation_is_the_polar_factor():
    g = torch.Generator().manual_seed(19)
    M = torch.randn(20, 3, 3, generator=g, dtype=F64)
    M = M * torch.linalg.det(M).sign()[:, None, None]
    U, _, Vh = torch.linalg.svd(M)
    torch.testing.assert_close(nearest_rotation(M), U @ Vh, rtol=0, atol=1e-12)
    R = random_rotations(3, seed=20)
    torch.testing.assert_close(nearest_rotation(R), R, rtol=0, atol=1e-15)
    with pytest.raises(ValueError, match="det"):
        nearest_rotation(-R)


def test_million_rotations_at_l4():
    N, L = 1_000_000, 4
    R = random_rotations(N, seed=21, dtype=torch.float32)
    D = rotation_matrices(R, L)
    assert [tuple(B.shape) for B in D] == [(N, 2 * l + 1, 2 * l + 1) for l in range(L + 1)]
    idx = torch.tensor([0, 1, 12345, 500_000, N - 2, N - 1])
    ref = rotation_matrices(R[idx].double(), L)
    for l in range(L + 1):
        torch.testing.assert_close(D[l][idx].double(), ref[l], rtol=0, atol=1e-7)
    c = torch.randn(1, 3, (L + 1) ** 2)
    out = rotate(c, R)
    assert out.shape == (N, 3, (L + 1) ** 2)
    torch.testing.assert_close(out[idx].double(), rotate(c.double(), R[idx].double()),
                               rtol=0, atol=1e-5)


def test_chunk_boundaries(monkeypatch):
    import torch_sh.rotation as rotation

    monkeypatch.setitem(rotation._BLOCK_ELEMENTS, "cpu", 3 * 9 * 11 * 70)   # ~70 per chunk
    R = random_rotations(333, seed=22)
    c = torch.randn(1, 2, 36, dtype=F64)
    small = rotation_matrices(R, 5)
    monkeypatch.undo()
    ref = rotation_matrices(R, 5)
    for a, b in zip(small, ref):
        assert torch.equal(a, b)
    monkeypatch.setitem(rotation._BLOCK_ELEMENTS, "cpu", 3 * 9 * 11 * 70)
    torch.testing.assert_close(rotate(c, R), apply_blocks(c, ref), rtol=0, atol=1e-14)


def test_empty_batches():
    D = rotation_matrices(torch.empty(0, 3, 3, dtype=F64), 3)
    assert [tuple(B.shape) for B in D] == [(0, 2 * l + 1, 2 * l + 1) for l in range(4)]
    out = rotate(torch.empty(0, 3, 16, dtype=F64), torch.empty(0, 3, 3, dtype=F64))
    assert out.shape == (0, 3, 16)
    out = rotate(torch.randn(1, 3, 16, dtype=F64), torch.empty(0, 3, 3, dtype=F64))
    assert out.shape == (0, 3, 16)


# --------------------------------------------------------------------------- rotate
def test_rotate_turns_the_function():
    """g = rotate(f, R) satisfies g(x) = f(Rᵀ x)."""
    L = 8
    R = random_rotations(4, seed=23)
    c = torch.randn(4, 3, (L + 1) ** 2, dtype=F64)
    x = random_dirs(30, seed=24)
    g = rotate(c, R)
    lhs = sh_eval(g[:, None], x[None, :, None, :].expand(4, 30, 1, 3)[..., 0, :])
    rhs = sh_eval(c[:, None], (x[None] @ R))
    torch.testing.assert_close(lhs, rhs, rtol=0, atol=1e-12)


@pytest.mark.parametrize("c_shape,R_shape,out_batch", [
    ((1, 3), (7,), (7,)),            # one lighting into many frames (fused, shared)
    ((7, 3), (7,), (7,)),            # one to one (fused)
    ((7, 3), (), (7,)),              # many lightings, one rotation
    ((2, 1, 3), (1, 5), (2, 5)),     # outer product of batches
    ((2, 5, 3), (5,), (2, 5)),       # rotations shared over a leading batch
    ((3,), (4,), (4,)),              # coeffs without batch dims
])
def test_rotate_broadcasting(c_shape, R_shape, out_batch):
    L = 6
    c = torch.randn(*c_shape, (L + 1) ** 2, dtype=F64)
    R = random_rotations(max(1, math.prod(R_shape)), seed=25).reshape(*R_shape, 3, 3)
    out = rotate(c, R)
    assert out.shape == (*out_batch, c_shape[-1], (L + 1) ** 2)
    dense = blocks_to_dense(rotation_matrices(R, L))
    torch.testing.assert_close(out, (c @ dense.mT).expand_as(out), rtol=0, atol=1e-13)


def test_rotate_float32_paths_agree():
    L = 8
    R = random_rotations(500, seed=26, dtype=torch.float32)
    c = torch.randn(1, 3, (L + 1) ** 2)
    ref = rotate(c.double(), R.double())
    for kw in ({}, {"compute_dtype": torch.float32}):
        out = rotate(c, R, **kw)
        assert out.dtype == torch.float32
        torch.testing.assert_close(out.double(), ref, rtol=0, atol=1e-5)
    cs = torch.randn(500, 3, (L + 1) ** 2)
    torch.testing.assert_close(rotate(cs, R).double(), rotate(cs.double(), R.double()),
                               rtol=0, atol=1e-5)


def test_rotate_z_and_zonal_fast_paths():
    L = 12
    g = torch.Generator().manual_seed(27)
    c = torch.randn(5, 2, (L + 1) ** 2, generator=g, dtype=F64)
    a = torch.tensor([0.0, 0.3, -1.2, math.pi, 5.0], dtype=F64)
    Rz = torch.zeros(5, 3, 3, dtype=F64)
    Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1] = a.cos(), -a.sin(), a.sin(), a.cos()
    Rz[:, 2, 2] = 1
    torch.testing.assert_close(rotate_z(c, a), rotate(c, Rz), rtol=0, atol=1e-13)
    # zonal: f = Σ z_l Y_l0 turned so that +z goes to the axis n
    z = torch.randn(5, 2, L + 1, generator=g, dtype=F64)
    R = random_rotations(5, seed=28)
    full = torch.zeros(5, 2, (L + 1) ** 2, dtype=F64)
    for l in range(L + 1):
        full[..., l * (l + 1)] = z[..., l]
    torch.testing.assert_close(rotate_zonal(z, R[:, :, 2]), rotate(full, R), rtol=0, atol=1e-13)
    torch.testing.assert_close(rotate_zonal(z, 3.0 * R[:, :, 2]), rotate(full, R), rtol=0,
                               atol=1e-13)


# --------------------------------------------------------------------------- constructors
def test_constructors_conventions():
    t = 0.7
    Rz = torch.tensor([[math.cos(t), -math.sin(t), 0], [math.sin(t), math.cos(t), 0], [0, 0, 1]],
                      dtype=F64)
    q = torch.tensor([math.cos(t / 2), 0, 0, math.sin(t / 2)], dtype=F64)     # (w, x, y, z)
    torch.testing.assert_close(rotation_from_quaternion(q), Rz)
    torch.testing.assert_close(rotation_from_axis_angle(torch.tensor([0, 0, t], dtype=F64)), Rz)
    roll, pitch, yaw = (torch.tensor(v, dtype=F64) for v in (0.3, -0.4, 1.1))
    ref = (axis_rotation((0, 0, 1), 1.1) @ axis_rotation((0, 1, 0), -0.4)
           @ axis_rotation((1, 0, 0), 0.3))
    torch.testing.assert_close(rotation_from_euler(roll, pitch, yaw), ref)
    with pytest.raises(ValueError, match=r"\(w, x, y, z\)"):
        rotation_from_quaternion(torch.zeros(3, dtype=F64))


# --------------------------------------------------------------------------- autograd
def test_gradcheck_through_quaternion_and_axis_angle():
    g = torch.Generator().manual_seed(29)
    q = torch.randn(3, 4, generator=g, dtype=F64, requires_grad=True)
    v = torch.randn(2, 3, generator=g, dtype=F64, requires_grad=True)

    def blocks_q(q):
        return tuple(rotation_matrices(rotation_from_quaternion(q), 3))

    def blocks_v(v):
        return tuple(rotation_matrices(rotation_from_axis_angle(v), 3))

    assert gradcheck(blocks_q, (q,))
    assert gradgradcheck(blocks_q, (q,))
    assert gradcheck(blocks_v, (v,))


def test_gradcheck_rotate_wrt_coeffs_and_rotation():
    g = torch.Generator().manual_seed(30)
    q = torch.randn(4, 4, generator=g, dtype=F64, requires_grad=True)
    c = torch.randn(4, 2, 16, generator=g, dtype=F64, requires_grad=True)
    c1 = torch.randn(1, 2, 16, generator=g, dtype=F64, requires_grad=True)

    def f(c, q):
        return rotate(c, rotation_from_quaternion(q))

    assert gradcheck(f, (c, q))
    assert gradcheck(f, (c1, q))
    assert gradgradcheck(f, (c, q))
    # w.r.t. the coefficients alone (the rotation is data): the fused path, backward = Rᵀ
    R = rotation_from_quaternion(q.detach())
    for cc in (c, c1):
        assert gradcheck(lambda x: rotate(x, R), (cc,))
        assert gradgradcheck(lambda x: rotate(x, R), (cc,))
        g = torch.randn(4, 2, 16, generator=g_seed(37), dtype=F64)
        (fused,) = torch.autograd.grad(rotate(cc, R), cc, g)
        Rg = R.clone().requires_grad_()                   # forces the stored-blocks path
        (blocks,) = torch.autograd.grad(rotate(cc, Rg), cc, g)
        torch.testing.assert_close(fused, blocks, rtol=0, atol=1e-13)


def test_gradient_w_r_t_matrix_is_tangent():
    """Blocks of an accepted matrix are those of its nearest rotation, so the gradient w.r.t.
    the 9 entries ignores the (to first order) symmetric, non-rotational part."""
    R = random_rotations(1, seed=31)[0].requires_grad_()
    (rotation_matrices(R, 4)[4] ** 3).sum().backward()
    G = R.grad
    S = R.detach().T @ G                  # gradient in the rotation's own frame
    torch.testing.assert_close(S + S.T, torch.zeros(3, 3, dtype=F64), rtol=0, atol=1e-12)


def test_rotate_z_and_zonal_gradcheck():
    g = torch.Generator().manual_seed(32)
    c = torch.randn(3, 2, 9, generator=g, dtype=F64, requires_grad=True)
    a = torch.randn(3, generator=g, dtype=F64, requires_grad=True)
    z = torch.randn(3, 2, 4, generator=g, dtype=F64, requires_grad=True)
    n = torch.randn(3, 3, generator=g, dtype=F64, requires_grad=True)
    assert gradcheck(rotate_z, (c, a))
    assert gradcheck(rotate_zonal, (z, n))
    # rotate_about_z: (cos, sin) as independent inputs, broadcast over extra leading dims
    cs = a.detach().cos().expand(2, 3).clone().requires_grad_()
    sn = a.detach().sin().expand(2, 3).clone().requires_grad_()
    assert rotate_about_z(c, cs, sn).shape == (2, 3, 2, 9)
    assert gradcheck(rotate_about_z, (c, cs, sn))


# --------------------------------------------------------------------------- module
def test_module_matches_function(dtype, device):
    L = 6
    R = random_rotations(5, seed=33).to(device)
    c = torch.randn(5, 3, (L + 1) ** 2, dtype=F64, device=device)
    mod = SHRotation(L, R).to(device=device, dtype=dtype)
    out = mod(c.to(dtype))
    assert out.dtype == dtype
    torch.testing.assert_close(out, rotate(c, R).to(dtype), rtol=0, atol=TOL[dtype])
    # rotation given at call time; fewer bands than l_max
    free = SHRotation(L)
    torch.testing.assert_close(free(c[..., :16], R), rotate(c[..., :16], R), rtol=0, atol=0)
    assert set(mod.state_dict()) == {"R"}          # the blocks are derived, not saved
    assert "l_max=6" in repr(mod)
    with pytest.raises(ValueError, match="l_max"):
        mod(torch.randn(1, 3, 64, dtype=dtype, device=device))
    with pytest.raises(ValueError, match="needs forward"):
        free(c)


def test_module_constructors():
    q = torch.tensor([[0.9, 0.1, -0.3, 0.2]], dtype=F64)
    m = SHRotation.from_quaternion(q, 4)
    torch.testing.assert_close(m.R, rotation_from_quaternion(q))
    v = torch.tensor([0.1, 0.2, -0.3], dtype=F64)
    torch.testing.assert_close(SHRotation.from_axis_angle(v, 2).R, rotation_from_axis_angle(v))
    e = [torch.tensor(a, dtype=F64) for a in (0.1, 0.2, 0.3)]
    torch.testing.assert_close(SHRotation.from_euler(*e, 2).R, rotation_from_euler(*e))
    blocks = m.blocks()
    blocks[2].zero_()                               # copies: the module is unchanged
    assert m.blocks()[2].abs().max() > 0


# --------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("bad", [torch.eye(4), torch.ones(3), torch.eye(3)[:, :2]])
def test_bad_rotation_shapes(bad):
    with pytest.raises(ValueError, match=r"\(\*, 3, 3\)"):
        rotation_matrices(bad.double(), 2)


@pytest.mark.parametrize("name,M", [
    ("scaled", 1.1 * torch.eye(3, dtype=F64)),
    ("reflection", torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=F64))),
    ("nan", torch.full((3, 3), float("nan"), dtype=F64)),
    ("sheared", torch.tensor([[1, 0.1, 0], [0, 1, 0], [0, 0, 1]], dtype=F64)),
])
def test_non_rotations_are_rejected(name, M):
    R = torch.cat([random_rotations(4, seed=34), M[None]])
    for fn in (lambda: rotation_matrices(R, 3), lambda: rotate(torch.randn(5, 1, 16,
                                                                           dtype=F64), R),
               lambda: rotate(torch.randn(1, 1, 16, dtype=F64), R),
               lambda: check_rotation(R), lambda: SHRotation(3, R)):
        with pytest.raises(ValueError, match="rotation"):
            fn()


def test_bad_arguments():
    R = random_rotations(2, seed=35)
    with pytest.raises(ValueError):
        rotation_matrices(R, -1)
    with pytest.raises(TypeError):
        rotation_matrices(R, 2.5)
    with pytest.raises(TypeError):
        rotation_matrices(R.long(), 2)
    with pytest.raises(TypeError):
        rotation_matrices(R, 2, compute_dtype="float64")
    with pytest.raises(ValueError, match="K = "):
        rotate(torch.randn(2, 3, 5, dtype=F64), R)
    with pytest.raises(ValueError, match=r"\(\*, C, K\)"):
        rotate(torch.randn(16, dtype=F64), R)
    with pytest.raises(TypeError, match="dtype"):
        rotate(torch.randn(2, 3, 16), R)
    with pytest.raises(ValueError, match=r"broadcast, got \(3,\) and \(2,\)"):
        rotate(torch.randn(3, 2, 16, dtype=F64), R)          # batch 3 vs 2
    with pytest.raises(ValueError, match="blocks"):
        apply_blocks(torch.randn(2, 1, 16, dtype=F64), rotation_matrices(R, 2))
    with pytest.raises(ValueError, match=r"\(\*, 3\)"):
        rotate_zonal(torch.randn(2, 1, 3, dtype=F64), torch.randn(2, 2, dtype=F64))


# --------------------------------------------------------------------------- high l
def hard_rotations(n_random, seed):
    """Random rotations plus the named hard cases: identity, half turns about x, y, z, a
    rotation 1e-8 from the identity and one whose z axis is 1e-9 from −z (both Euler charts)."""
    hard = [torch.eye(3, dtype=F64)] + [axis_rotation(a, math.pi) for a in
                                        ((1, 0, 0), (0, 1, 0), (0, 0, 1))]
    hard += [axis_rotation((0.3, -0.5, 0.8), 1e-8), axis_rotation((1, 2, 0), math.pi - 1e-9)]
    return torch.cat([torch.stack(hard), random_rotations(n_random, seed=seed)])


def test_orthogonality_float64_high_l():
    """Issue 11: the recursion loses orthogonality (3e-11 at l = 64, 2e-4 at 140); the
    quarter-turn factorisation keeps it at rounding level."""
    R = hard_rotations(6, seed=40)
    D = rotation_matrices(R, 128)
    for l in (49, 64, 100, 128):
        e = (D[l] @ D[l].mT - torch.eye(2 * l + 1, dtype=F64)).abs().max().item()
        assert e <= 1e-12, (l, e)
    # l = 256: one band (the blocks of all 257 bands would be 181 MB per rotation)
    import torch_sh.rotation as rotation

    D1 = rotation._band1(R[[0, 3, 5, 7]], F64, 1e-5)[0]
    D256 = rotation._blocks_high(D1, 256, 256)[0]
    e = (D256 @ D256.mT - torch.eye(513, dtype=F64)).abs().max().item()
    assert e <= 1e-12, e


def test_equivariance_high_l():
    """Y(R x) = D(R) Y(x) against sh_basis (an independent recurrence) at l = 64 … 128."""
    R = hard_rotations(3, seed=41)
    x = random_dirs(25, seed=42)
    D = rotation_matrices(R, 128)
    Y, YR = sh_basis(x, 128).double(), sh_basis(x[None] @ R.mT, 128).double()
    for l in (64, 90, 128):
        err = (YR[..., band(l)] - Y[None, :, band(l)] @ D[l].mT).abs().max().item()
        assert err <= 1e-11, (l, err)


def test_rotate_preserves_norm_at_l_256():
    """Issue 11: rotate multiplied the norm by 13 at l_max 200 and by 2.6e9 at 400."""
    L = 256
    R = torch.cat([rotation_from_axis_angle(torch.tensor([[0.3, 0.2, 0.1]], dtype=F64)),
                   hard_rotations(2, seed=43)[[0, 2, 5, 6]]])
    c = torch.randn(R.shape[0], 3, (L + 1) ** 2, generator=g_seed(44), dtype=F64)
    out = rotate(c, R)
    for l in (20, 64, 128, 200, 256):                  # per band, so no band hides another
        ratio = out[..., band(l)].norm(dim=-1) / c[..., band(l)].norm(dim=-1)
        assert (ratio - 1).abs().max().item() <= 1e-10, l
    # it is the rotation: the inverse brings the coefficients back, z turns agree with rotate_z
    torch.testing.assert_close(rotate(out, R.mT), c, rtol=0, atol=1e-11)
    a = torch.tensor([0.7, -2.0], dtype=F64)
    Rz = torch.stack([axis_rotation((0, 0, 1), t.item()) for t in a])
    torch.testing.assert_close(rotate(c[:2], Rz), rotate_z(c[:2], a), rtol=0, atol=1e-11)


def test_quarter_turn_path_matches_recursion(monkeypatch):
    """The factorisation (forced from l = 2) against the recursion at l ≤ 32, where the
    recursion is accurate to 4e-14: blocks, rotate (shared, one-to-one, broadcast)."""
    import torch_sh.rotation as rotation

    R = hard_rotations(12, seed=45)
    L = 32
    ref = rotation_matrices(R, L)
    c1 = torch.randn(1, 3, (L + 1) ** 2, generator=g_seed(46), dtype=F64)
    cn = torch.randn(R.shape[0], 2, (L + 1) ** 2, generator=g_seed(47), dtype=F64)
    ref_rot = [rotate(c1, R), rotate(cn, R), rotate(cn, R[3])]
    ref32 = rotation_matrices(R.float().double(), 8)
    monkeypatch.setitem(rotation._IR_MAX_L, "blocks", 1)
    monkeypatch.setitem(rotation._IR_MAX_L, "rotate", 1)
    new = rotation_matrices(R, L)
    for l in range(L + 1):
        torch.testing.assert_close(new[l], ref[l], rtol=0, atol=1e-12)
    for a, b in zip([rotate(c1, R), rotate(cn, R), rotate(cn, R[3])], ref_rot):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
    # float32 input: computed in float64, rounded once
    D32 = rotation_matrices(R.float(), 8)
    assert all(d.dtype == torch.float32 for d in D32)
    assert max((a.double() - b).abs().max().item() for a, b in zip(D32, ref32)) <= 1e-7


def test_quarter_turn_tables():
    """J = D_l(Rx(−90°)) from d^l(π/2): equal to the recursion's block at low l, orthogonal
    at high l, and its cache bounded by bytes."""
    import torch_sh.rotation as rotation

    Rx = axis_rotation((1, 0, 0), -math.pi / 2)
    ref = rotation_matrices(Rx, 30)

    def dense(l):
        perm, inv, *_, blocks = rotation._quarter_turn(l, F64, torch.device("cpu"))
        J = torch.zeros(2 * l + 1, 2 * l + 1, dtype=F64)
        for d, s, M in blocks:
            J[d, s] = M
        return J[inv][:, inv]

    for l in range(1, 31):
        torch.testing.assert_close(dense(l), ref[l], rtol=0, atol=1e-13)
    for l in (255, 400):
        J = dense(l)
        assert (J @ J.T - torch.eye(2 * l + 1, dtype=F64)).abs().max().item() <= 1e-12
    info = rotation._quarter_turn.cache_info()
    assert info.max_bytes == 128 << 20 and 0 < info.nbytes <= info.max_bytes


def test_table_caches_are_bounded():
    import torch_sh.rotation as rotation

    for f in (rotation._ir_table, rotation._tables_as, rotation._bands, rotation._z_rows,
              rotation._perm9):
        assert f.cache_info().maxsize is not None and f.cache_info().maxsize <= 64, f


def test_gradcheck_quarter_turn_path(monkeypatch):
    """First and second derivatives through the factorisation (forced from l = 2), in both
    Euler charts and at the identity (polar chart, where z-y-z angles are singular)."""
    import torch_sh.rotation as rotation

    monkeypatch.setitem(rotation._IR_MAX_L, "blocks", 1)
    monkeypatch.setitem(rotation._IR_MAX_L, "rotate", 1)
    q = torch.cat([torch.tensor([[1.0, 0, 0, 0], [0.2, 0.1, 0.05, 0.97]], dtype=F64),
                   torch.randn(2, 4, generator=g_seed(48), dtype=F64)]).requires_grad_()
    assert rotation._euler(rotation._band1(rotation_from_quaternion(q.detach()), F64, 1e-5)[0]
                           )[3].tolist() == [True, True, False, False]
    c = torch.randn(4, 1, 9, generator=g_seed(49), dtype=F64, requires_grad=True)

    def blocks(q):
        return rotation_matrices(rotation_from_quaternion(q), 2)[2]

    def f(c, q):
        return rotate(c, rotation_from_quaternion(q))

    assert gradcheck(blocks, (q,))
    assert gradcheck(f, (c, q))
    assert gradgradcheck(f, (c, q))


def test_l_limit():
    import torch_sh.rotation as rotation

    with pytest.raises(ValueError, match=f"l_max <= {rotation.L_LIMIT}"):
        rotation_matrices(torch.empty(0, 3, 3, dtype=F64), rotation.L_LIMIT + 1)
    with pytest.raises(ValueError, match=f"l_max <= {rotation.L_LIMIT}"):
        rotate(torch.empty(0, 1, (rotation.L_LIMIT + 2) ** 2, dtype=F64),
               torch.empty(0, 3, 3, dtype=F64))


# --------------------------------------------------------------------------- bad input (issue)
@pytest.mark.parametrize("q", [torch.zeros(4), torch.tensor([[1.0, 0, 0, 0], [0, 0, 0, 0]]),
                               torch.tensor([float("nan"), 0, 0, 1]),
                               torch.tensor([float("inf"), 0, 0, 1])],
                         ids=["zero", "zero-in-batch", "nan", "inf"])
def test_quaternion_without_norm_is_rejected(q):
    """Issue 6: a zero quaternion gave the identity."""
    with pytest.raises(ValueError, match="non-zero norm"):
        rotation_from_quaternion(q.double())


def test_broadcast_mismatches_are_value_errors():
    """Issue 21: torch's RuntimeError became ours, naming the shapes."""
    R = random_rotations(2, seed=50)
    c = torch.randn(3, 1, 16, dtype=F64)
    a2 = torch.zeros(2, dtype=F64)
    cases = [
        (lambda: rotate(c, R), r"coeffs \(\*, C, K\) and R \(\*, 3, 3\).*\(3,\) and \(2,\)"),
        (lambda: rotate_z(c, a2), r"angle \(\*\).*\(3,\) and \(2,\)"),
        (lambda: rotate_about_z(c, a2, a2), r"cos_phi, sin_phi.*\(3,\) and \(2,\)"),
        (lambda: rotation_from_euler(torch.zeros(3, dtype=F64), a2, a2),
         r"roll, pitch and yaw.*\(3,\) and \(2,\)"),
        (lambda: rotate_zonal(torch.randn(3, 1, 4, dtype=F64), torch.randn(2, 3, dtype=F64)),
         r"zonal.*axis.*\(3,\) and \(2,\)"),
        (lambda: apply_blocks(c, rotation_matrices(R, 3)), r"blocks.*\(3,\) and \(2,\)"),
    ]
    for fn, msg in cases:
        with pytest.raises(ValueError, match=msg):
            fn()


def test_rotate_zonal_empty_coefficients():
    """Issue 23: an empty last dimension said "l_max must be >= 0, got -1"."""
    with pytest.raises(ValueError, match=r"zonal must have shape \(\*, C, L\+1\).*z_0.*"
                                         r"\(2, 1, 0\)"):
        rotate_zonal(torch.empty(2, 1, 0, dtype=F64), torch.randn(2, 3, dtype=F64))


def test_mixed_dtypes_are_type_errors():
    """Issue 20: apply_blocks cast float64 blocks to float32 coefficients silently."""
    R = random_rotations(2, seed=51)
    msg = r"must share a dtype, got torch.float32 and torch.float64"
    with pytest.raises(TypeError, match="coeffs and R " + msg):
        rotate(torch.randn(2, 3, 16), R)
    with pytest.raises(TypeError, match="coeffs and blocks " + msg + r" \(blocks\[0\]\)"):
        apply_blocks(torch.randn(2, 3, 16), rotation_matrices(R, 3))
    blocks = rotation_matrices(R.float(), 3)                  # same dtype: fine
    assert apply_blocks(torch.randn(2, 3, 16), blocks).dtype == torch.float32


# --------------------------------------------------------------------------- issue 22
@pytest.mark.parametrize("dtype", [torch.float32, F64], ids=["f32", "f64"])
def test_quaternion_scale_does_not_matter(dtype):
    """Issue 22: kornia's eps-clamped norm gave diag(1, 0.98, 0.98) for (0, 1e-13, 0, 0) in
    float64 and the identity for (0, 1e20, 0, 0) in float32 (its norm² overflowed)."""
    g = g_seed(60)
    u = torch.cat([torch.eye(4, dtype=F64), torch.randn(6, 4, generator=g, dtype=F64)])
    u = u / u.norm(dim=-1, keepdim=True)
    ref = rotation_from_quaternion(u)                                  # unit: float64
    I = torch.eye(3, dtype=F64)
    eps = torch.finfo(dtype).eps
    scales = [10.0 ** k for k in range(-30, 31, 3)] + [1e-13, 1e20]
    if dtype == F64:
        scales += [1e-310, 1e300]                                      # subnormal, near max
    for s in scales:
        q = (u * s).to(dtype)
        R = rotation_from_quaternion(q)
        assert R.dtype == dtype
        R64 = R.double()
        assert (R64.mT @ R64 - I).abs().max() <= 8 * eps, s
        assert (torch.linalg.det(R64) - 1).abs().max() <= 8 * eps, s
        # a subnormal q is itself rounded (~44 bits): its reference is q scaled by 2^1060
        want = ref if s > 1e-300 else rotation_from_quaternion(q * 2.0 ** 600 * 2.0 ** 460)
        assert (R64 - want).abs().max() <= 8 * eps, s


def test_rotate_zero_channels(monkeypatch):
    """Issue 22: rotate with C = 0 raised IndexError (fused, eager, autograd, high bands)."""
    R = random_rotations(2, seed=61)
    for no_ext in ("", "1"):
        monkeypatch.setenv("TORCH_SH_NO_EXT", no_ext)
        for shape in [(2, 0, 9), (1, 0, 9), (2, 0, 400), (1, 0, 400)]:
            for grad_c, grad_R in [(False, False), (True, False), (False, True)]:
                c = torch.zeros(shape, dtype=F64, requires_grad=grad_c)
                out = rotate(c, R.clone().requires_grad_(grad_R))
                assert out.shape == (2, 0, shape[-1])
                if grad_c:
                    out.sum().backward()
                    assert c.grad.shape == shape
        with pytest.raises(ValueError, match="rotation"):
            rotate(torch.zeros(2, 0, 9, dtype=F64), 2 * R)             # R is still checked


def test_the_package_keeps_every_name_of_the_module(tmp_path):
    """rotation.py became a package (issue 21: _wigner, _rotate, _conversions, _module behind
    one __init__): every public name, the constants and the internals the tests and
    benchmarks read stay importable from torch_sh.rotation, as the same objects the parts
    use, and a pickled SHRotation loads back."""
    import torch_sh.rotation as rotation
    from torch_sh.rotation import _conversions, _module, _rotate, _wigner

    assert rotation.__all__ == [
        "rotation_matrices", "rotate", "apply_blocks", "blocks_to_dense", "rotate_z",
        "rotate_about_z", "rotate_zonal", "nearest_rotation", "check_rotation",
        "rotation_from_quaternion", "rotation_from_axis_angle", "rotation_from_euler",
        "SHRotation"]
    for name in rotation.__all__:
        assert hasattr(rotation, name), name
    parts = {"_wigner": _wigner, "_rotate": _rotate, "_conversions": _conversions}
    used = {"_wigner": ["_BLOCK_ELEMENTS", "_IR_MAX_L", "L_LIMIT", "_band1", "_bands",
                        "_blocks_high", "_euler", "_fusable", "_ir_table", "_perm9",
                        "_quarter_turn", "_tables_as"],
            "_rotate": ["_z_rows"], "_conversions": ["ROTATION_ATOL"]}
    for part, names in used.items():
        for name in names:
            assert getattr(rotation, name) is getattr(parts[part], name), name
    assert _rotate._IR_MAX_L is _wigner._IR_MAX_L   # monkeypatch.setitem reaches both
    assert _module.SHRotation is rotation.SHRotation
    R = rotation_from_axis_angle(torch.tensor([0.3, -0.2, 0.9], dtype=F64))
    torch.save(SHRotation(2, R), tmp_path / "rot.pt")
    back = torch.load(tmp_path / "rot.pt", weights_only=False)
    c = torch.randn(3, 9, dtype=F64)
    torch.testing.assert_close(back(c), rotate(c, R))


# --------------------------------------------------------------------------- issue 22, attack
@pytest.mark.parametrize("dtype", [torch.float32, F64], ids=["f32", "f64"])
def test_nearest_rotation_of_any_positive_scale(dtype):
    """Found attacking issue 22 (as item 9 for quaternions): nearest_rotation(1e300·R)
    returned NaN in all 9 entries without an error (det, a cube, overflowed), and
    nearest_rotation(1e-300·R) — rotate(..., orthonormalize=True) too — refused it as
    'det > 0 ... got min det = 0'. The polar factor does not change with a positive scale:
    every scale gives R, orthonormal, with the gradient of the unscaled projection."""
    R = random_rotations(5, seed=62)
    M = R + 1e-3 * torch.randn(5, 3, 3, generator=g_seed(63), dtype=F64)
    ref = nearest_rotation(M).to(dtype)
    eps = torch.finfo(dtype).eps
    top = 300 if dtype == F64 else 30
    for k in range(-top, top + 1, 20):
        Q = nearest_rotation((M * 10.0 ** k).to(dtype))
        assert Q.dtype == dtype and torch.isfinite(Q).all(), k
        assert (Q.mT @ Q - torch.eye(3, dtype=dtype)).abs().max() <= 16 * eps, k
        assert (Q - ref).abs().max() <= 16 * eps, k
    c = torch.randn(5, 2, 9, dtype=F64)
    torch.testing.assert_close(rotate(c, 1e300 * M, orthonormalize=True),
                               rotate(c, M, orthonormalize=True), rtol=0, atol=1e-14)
    X = (1e-200 * M).requires_grad_()
    nearest_rotation(X).sum().backward()
    Y = M.clone().requires_grad_()
    nearest_rotation(Y).sum().backward()
    torch.testing.assert_close(X.grad * 1e-200, Y.grad, rtol=1e-10, atol=0)
    assert gradcheck(nearest_rotation, (M[:2].clone().requires_grad_(),))


@pytest.mark.parametrize("half", [torch.float16, torch.bfloat16])
def test_half_precision_rotations_are_accepted(half):
    """Found attacking issue 22: a rotation rounded to float16 is orthonormal only to ~8e-4
    (bfloat16: 6e-3), so rotate(c.half(), R.half()), rotation_matrices and SHRotation always
    refused it against atol = 1e-5, although half input is accepted wherever float32 is.
    The tolerance is at least 2 ε of R's dtype; atol itself must be a real >= 0 (-1 and
    NaN were taken and reported in the rotation error)."""
    R = random_rotations(4, seed=64)
    Rh = R.to(half)
    c = torch.randn(4, 3, 16, dtype=F64)
    out = rotate(c.to(half), Rh)
    ref = rotate(c.to(half).float(), Rh.float(), atol=1e-2).to(half)
    assert out.dtype == half and torch.equal(out, ref)
    assert [b.dtype for b in rotation_matrices(Rh, 2)] == [half] * 3
    torch.testing.assert_close(SHRotation(3, Rh[0])(c[0].to(half)), out[0], rtol=0.02,
                               atol=0.02)
    assert check_rotation(Rh) is Rh
    with pytest.raises(ValueError, match="must hold rotation matrices"):
        check_rotation((R + 0.05).to(half))                     # still checked
    with pytest.raises(ValueError, match="must hold rotation matrices"):
        rotate(c.float(), Rh.float())                           # float32 keeps 1e-5
    for bad, err in ((-1.0, ValueError), (math.nan, ValueError), ("1e-5", TypeError),
                     (True, TypeError)):
        with pytest.raises(err, match="atol must be a real number >= 0"):
            check_rotation(R, atol=bad)
        with pytest.raises(err, match="atol must be a real number >= 0"):
            rotate(c, R, atol=bad)


def test_a_non_finite_rotation_is_named_as_such():
    """Found attacking issue 22: R with NaN entries was refused as 'got an error of inf'
    (NaN is counted as inf to find the worst matrix); the message now says what it is."""
    c = torch.zeros(2, 3, 4, dtype=F64)
    R = random_rotations(2, seed=65)
    for bad in (math.nan, math.inf):
        Rb = R.clone()
        Rb[1, 0, 0] = bad
        for fn, args in ((rotate, (c, Rb)), (check_rotation, (Rb,)),
                         (rotation_matrices, (Rb, 2))):
            with pytest.raises(ValueError, match=r"got NaN or inf entries .* at flat batch "
                                                 r"index 1"):
                fn(*args)
