"""Rotation of SH coefficients: real Wigner-D band blocks, batched and differentiable.

Convention (see :mod:`torch_sh.basis`: real orthonormal SH, no Condon–Shortley phase, polar
axis ``+z``, flat index ``l(l+1) + m``, coefficients ``(*, C, K)``):

    sh_basis(x @ Rᵀ) = sh_basis(x) @ D(R)ᵀ,   i.e.  Y(R x) = D(R) Y(x)  (Y a column),

with ``D(R) = diag(D_0, D_1, …, D_L)`` block diagonal, ``D_l`` of size ``(2l+1)²`` indexed
``[m, m']`` with ``m, m' = −l … l``. Rotating a function by ``R``, ``g(x) = f(Rᵀ x)``, maps its
coefficients ``c → D(R) c``; ``D(R₁R₂) = D(R₁) D(R₂)``, ``D(Rᵀ) = D(R)ᵀ = D(R)⁻¹``. Band 1 is
the rotation itself in the order (y, z, x): ``D_1 = P R Pᵀ`` with ``P`` the rows (y, z, x) of
the identity. ``R`` acts on column vectors from the left (``x ↦ R x``), as in kornia.

**Representation.** :func:`rotation_matrices` returns a Python list of ``L+1`` tensors, block
``l`` of shape ``(*, 2l+1, 2l+1)``; a dense ``(K, K)`` matrix is built only on request
(:func:`blocks_to_dense`). :func:`rotate` applies the blocks without materialising them when it
can (many rotations of shared coefficients, the shader's case).

**Algorithms.** Low bands: the recursion of Ivanic & Ruedenberg, "Rotation matrices for real
spherical harmonics. Direct determination by recursion", J. Phys. Chem. 100 (1996) 6342, with
the errata of J. Phys. Chem. A 102 (1998) 9099: ``D_l`` is a bilinear function of ``D_1`` and
``D_{l-1}``, ::

    D_l[m, n] = u P(0, m, n) + v V(m, n) + w W(m, n),   P(i, a, n) = D_1[i, 0] D_{l-1}[a, n]
    (|n| < l), with the two boundary columns n = ±l mixing D_{l-1}[a, ±(l-1)] by D_1[i, ±1],

implemented band by band as ``D_l[:, n] = s(n) Σ_i D_1[i, j(n)] (A_i D_{l-1})[:, b(n)]``:
the ``A_i`` (i = −1, 0, 1) are constant row mixings holding u, v, w (five shifted diagonals
in all, the reflected ones read from the reversed rows of ``D_{l-1}``), ``s(n) = 1/√den(n)``
their column factor, and the inner columns take ``D_1[i, 0]``, the boundary columns
``n = ±l`` the pair ``D_1[i, ±1]``. The constants are float64 tables built once per ``l`` and
cached; the batch is the last (contiguous) dimension of every operand, so each of the
~15 vectorised ops of a band runs over contiguous batch rows, chunk by chunk. Cost per
rotation ≈ 8 Σ_l (2l+1)² multiply–adds, no trigonometry. Its rounding errors grow
geometrically with ``l`` (float64 ``max|D Dᵀ − I|`` ≈ 4e-14 at l = 32, 3e-11 at 64, 5e-8 at
100, 2e-4 at 140), so it serves only bands up to ``_IR_MAX_L`` (48 for blocks, 16 inside
:func:`rotate`, where the other method is faster).

High bands: the quarter-turn factorisation (Kautz, Sloan & Snyder 2002, §4), with
``Ry(β) = Rx(−90°) Rz(β) Rx(90°)``,

    R = Rz(α) Ry(β) Rz(γ)  ⇒  D_l(R) = Z(α) J Z(β) Jᵀ Z(γ),   J = D_l(Rx(−90°)),

``Z(φ) = D_l(Rz(φ))`` the 2×2 turns of the pairs ``(c_m, c_−m)``. ``J`` is built once per band
from ``d^l(π/2)`` by a stable three-term recurrence (:func:`_delta_quadrant`), in float64
(orthogonal to 2e-14 at l = 256, 5e-14 at 1000), split into its four dense parity blocks and
cached (128 MiB in all). Rotations with ``|R₂₂| > 0.9`` (near the Euler singularity) use
``D(R) = J D(Rx(90°) R)``, so ``sin β ≥ 0.44`` and the angles and their derivatives stay
well conditioned. Applied to coefficients this costs ≈ 2 l² multiply–adds per band and
channel; building a block costs ≈ 2 l³ (one GEMM). Bands up to ``L_LIMIT = 1000``.

**Accuracy.** Either method evaluates a polynomial of ``R``: for a matrix that is orthonormal
only to ``ε`` (every float32 matrix is, to ε ≈ 1e-7), ``D_l`` is orthogonal only to about
``2lε``. ``R`` is therefore first projected onto SO(3) in float64 (two Newton steps of the
polar decomposition, exact to rounding for inputs within ``atol``), and by default float32
input is computed in float64 and rounded once at the end (``compute_dtype``). In float64,
``max|D Dᵀ − I| ≲ 1e-12`` at every ``l ≤ L_LIMIT`` (≈ 1e-14 above l = 48); in float32
``≲ 1e-7``. See ``benchmarks/rotation.py`` for the cost.

**Fused kernel.** Without autograd, on CPU float32/float64 (computed in float64, or float32
in float32), the recursion's bands (blocks, and :func:`rotate`'s bands ≤ 16) come from one
C++ kernel per call (``csrc/rotation.cpp``, ``torch_sh._fused`` family ``"rotation"``):
the same steps in the same order, eight rotations per vector lane block, one
``at::parallel_for``; :func:`rotate` applies each lane block's blocks as they are made. Its
blocks equal the eager path's bit for bit (multiply-adds fused where torch's kernels fuse
them); :func:`rotate` differs only by the order of its sums (≲ 1e-15 relative in float64).
The gradient w.r.t. the coefficients alone (a rotation by ``Rᵀ``) takes it too; one w.r.t.
``R``, other dtypes and devices, ``torch.compile`` and ``TORCH_SH_NO_EXT=1`` take the eager
path, as do the bands above the switch points (the quarter turns).
"""

# Split as e3nn splits o3/: _conversions (the SO(3) check and projection, quaternions,
# axis-angle, Euler angles), _wigner (the recursion, the quarter turns, the blocks),
# _rotate (applying them to coefficients, the turn about z, zonal functions), _module
# (SHRotation). Every public name, and the internals the tests read, are importable here.
from ._conversions import (  # noqa: F401  (ROTATION_ATOL)
    ROTATION_ATOL,
    check_rotation,
    nearest_rotation,
    rotation_from_axis_angle,
    rotation_from_euler,
    rotation_from_quaternion,
)
from ._module import SHRotation
from ._rotate import (  # noqa: F401  (internals the tests read)
    _z_rows,
    apply_blocks,
    rotate,
    rotate_about_z,
    rotate_z,
    rotate_zonal,
)
from ._wigner import (  # noqa: F401  (L_LIMIT, and internals the tests read)
    _BLOCK_ELEMENTS,
    _IR_MAX_L,
    L_LIMIT,
    _band1,
    _bands,
    _blocks_high,
    _euler,
    _fusable,
    _ir_table,
    _perm9,
    _quarter_turn,
    _tables_as,
    blocks_to_dense,
    rotation_matrices,
)

__all__ = ["rotation_matrices", "rotate", "apply_blocks", "blocks_to_dense", "rotate_z",
           "rotate_about_z", "rotate_zonal", "nearest_rotation", "check_rotation",
           "rotation_from_quaternion", "rotation_from_axis_angle", "rotation_from_euler",
           "SHRotation"]
