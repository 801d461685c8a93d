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

**Algorithm.** The recursion of Ivanic & Ruedenberg, "Rotation matrices for real spherical
harmonics. Direct determination by recursion", J. Phys. Chem. 100 (1996) 6342, with the
errata of J. Phys. Chem. A 102 (1998) 9099: ``D_l`` is a bilinear function of ``D_1`` and
``D_{l-1}``,

    D_l[m, n] = u P(0, m, n) + v V(m, n) + w W(m, n),   P(i, a, n) = D_1[i, 0] D_{l-1}[a, n]
    (|n| < l), with the two boundary columns n = ±l mixing D_{l-1}[a, ±(l-1)] by D_1[i, ±1],

implemented band by band as ``D_l[:, n] = s(n) Σ_i D_1[i, j(n)] (A_i D_{l-1})[:, b(n)]``:
the ``A_i`` (i = −1, 0, 1) are constant row mixings holding u, v, w (five shifted diagonals
in all, the reflected ones read from the reversed rows of ``D_{l-1}``), ``s(n) = 1/√den(n)``
their column factor, and the inner columns take ``D_1[i, 0]``, the boundary columns
``n = ±l`` the pair ``D_1[i, ±1]``. The constants are float64 tables built once per ``l`` and
cached; the batch is the last (contiguous) dimension of every operand, so each of the
~15 vectorised ops of a band runs over contiguous batch rows, chunk by chunk. Cost per
rotation ≈ 8 Σ_l (2l+1)² multiply–adds, no trigonometry.

**Accuracy.** The recursion evaluates a degree-``l`` polynomial of ``R``: for a matrix that
is orthonormal only to ``ε`` (every float32 matrix is, to ε ≈ 1e-7), ``D_l`` is orthogonal
only to about ``2lε``. ``R`` is therefore first projected onto SO(3) in float64 (two
Newton steps of the polar decomposition, exact to rounding for inputs within ``atol``),
and by default float32 input is computed in float64 and rounded once at the end
(``compute_dtype``); this gives ``max|D Dᵀ − I| ≲ 1e-7`` in float32 at every ``l`` instead of
≈ 1e-6 at l = 16 and 2e-5 at l = 32 with float32 arithmetic. See ``benchmarks/rotation.py``
for the cost.
"""

from __future__ import annotations

import math
from functools import lru_cache

import torch
from torch import Tensor, nn

from ._checks import check_coeffs, check_dirs, check_float_tensor, check_l_max, l_max_of

__all__ = ["rotation_matrices", "rotate", "apply_blocks", "blocks_to_dense", "rotate_z",
           "rotate_about_z", "rotate_zonal", "nearest_rotation", "check_rotation",
           "rotation_from_quaternion", "rotation_from_axis_angle", "rotation_from_euler",
           "SHRotation"]

#: Default tolerance on ``max |RᵀR − I|`` for a matrix to be accepted as a rotation.
ROTATION_ATOL = 1e-5
# Scratch budget of one chunk of the recursion (elements of Q_l at l = l_max): large enough
# that per-op overhead is small, small enough to stay in cache and bound temporary memory.
_CHUNK_ELEMENTS = {"cpu": 1 << 19}
_CHUNK_ELEMENTS_DEFAULT = 1 << 24   # accelerators: few, large launches
# Permutation (x, y, z) → (y, z, x) of band 1: D_1[i, j] = R[p[i], p[j]].
_P = (1, 2, 0)


# ----------------------------------------------------------------------------- tables
@lru_cache(maxsize=None)
def _ir_table(l: int) -> tuple:
    """float64 Ivanic–Ruedenberg constants of band ``l ≥ 2``: ``(u, c1, c2, c3, c4, s, s_edge)``.

    ``D_l[m, n] = s(n) · Σ_t c_t[m] · P(i_t, a_t(m), n)`` with Ivanic & Ruedenberg's
    ``P(i, a, n) = D_1[i, 0] D_{l-1}[a, n]`` (``|n| < l``; the boundary columns take
    ``D_1[i, ±1]``) and the five terms

        t = u: i = 0, a = m       (rows m = −l+1 … l−1)      U
        t = 1: i = 1, a = m − 1   (rows m = −l+2 … l)       V (m > 0), W (m < 0)
        t = 2: i = 1, a = m + 1   (rows m = −l … l−2)       V (m ≤ 0), W (m > 0)
        t = 3: i = −1, a = 1 − m  (rows m = −l+2 … l)       V (m > 0), W (m < 0)
        t = 4: i = −1, a = −1 − m (rows m = −l … l−2)       V (m ≥ 0), W (m < 0)

    each a ``(2l−1,)`` vector over its rows. ``s = 1/√den(n)``, ``den = (l+n)(l−n)`` for
    ``|n| < l`` (``s``, ``(2l−1,)``) and ``2l(2l−1)`` for ``n = ±l`` (``s_edge``). u, v, w and
    the V, W cases (m = 0, ±1 included) are those of the paper with the 1998 errata.
    """
    c = {t: [0.0] * (2 * l + 1) for t in "u1234"}
    for m in range(-l, l + 1):
        am, d0 = abs(m), float(m == 0)
        v = 0.5 * math.sqrt((1 + d0) * (l + am - 1) * (l + am)) * (1 - 2 * d0)
        w = -0.5 * math.sqrt(max(l - am - 1, 0) * (l - am)) * (1 - d0)
        d1 = float(am == 1)
        c["u"][m + l] = math.sqrt((l + m) * (l - m))
        if m == 0:                          # V = P(1, 1) + P(-1, -1)
            c["2"][m + l] = c["4"][m + l] = v
        elif m > 0:                         # V = √(1+δ) P(1, m−1) − (1−δ) P(-1, 1−m)
            c["1"][m + l] = v * math.sqrt(1 + d1)
            c["3"][m + l] = -v * (1 - d1)
            c["2"][m + l] = c["4"][m + l] = w   # W = P(1, m+1) + P(-1, −m−1)
        else:                               # V = (1−δ) P(1, m+1) + √(1+δ) P(-1, −m−1)
            c["2"][m + l] = v * (1 - d1)
            c["4"][m + l] = v * math.sqrt(1 + d1)
            c["1"][m + l] = w                   # W = P(1, m−1) − P(-1, 1−m)
            c["3"][m + l] = -w
    rows = {"u": slice(1, -1), "1": slice(2, None), "2": slice(None, -2), "3": slice(2, None),
            "4": slice(None, -2)}
    t = [torch.tensor(c[k][rows[k]], dtype=torch.float64) for k in "u1234"]
    n = torch.arange(-(l - 1), l, dtype=torch.float64)
    return (*t, ((l + n) * (l - n)).rsqrt(), 1.0 / math.sqrt(2 * l * (2 * l - 1)))


@lru_cache(maxsize=64)
def _tables_as(l_max: int, dtype: torch.dtype, device: torch.device) -> tuple:
    """Per band ``l ≥ 2``: :func:`_ir_table` cast to ``dtype``/``device``, the five row
    vectors shaped ``(2l−1, 1, 1)`` and ``s`` ``(2l−1, 1)`` for broadcasting over
    ``[row, column, batch]``, then the reversed row order of band ``l − 1``. Private (never
    handed to callers): shared, not copied."""
    out = [None, None]
    for l in range(2, l_max + 1):
        *rows, s, e = _ir_table(l)
        rows = [r.to(dtype=dtype, device=device)[:, None, None] for r in rows]
        rev = torch.arange(2 * l - 2, -1, -1, device=device)
        out.append((*rows, s.to(dtype=dtype, device=device)[:, None], e, rev))
    return tuple(out)


# ----------------------------------------------------------------------------- checks
def _check_matrices(R, name: str = "R") -> Tensor:
    check_float_tensor(R, name)
    if R.ndim < 2 or R.shape[-2:] != (3, 3):
        raise ValueError(f"{name} must have shape (*, 3, 3), got {tuple(R.shape)}")
    return R


def _batch_last(R: Tensor) -> Tensor:
    """``(*, 3, 3)`` → contiguous ``(3, 3, n)`` (differentiable)."""
    return R.reshape(-1, 9).T.reshape(3, 3, -1)


def _from_batch_last(X: Tensor, batch: torch.Size) -> Tensor:
    return X.reshape(9, -1).T.reshape(*batch, 3, 3)


def _cof_det(X: Tensor) -> tuple[Tensor, Tensor]:
    """Cofactor matrices and determinants of batch-last ``(3, 3, n)`` matrices; the rows of
    ``cof(X)/det X`` are those of ``X⁻ᵀ``."""
    c = torch.linalg.cross(X.roll(-1, 0), X.roll(-2, 0), dim=1)   # rows r1×r2, r2×r0, r0×r1
    return c, (X[0] * c[0]).sum(0)


def _gram_error(X: Tensor) -> Tensor:
    """``max |XᵀX − I|`` per matrix of a batch-last ``(3, 3, n)`` stack: ``(n,)``."""
    G = (X[:, :, None] * X[:, None, :]).sum(0)
    G.diagonal(0, 0, 1).sub_(1)
    return G.abs().amax((0, 1))


def _polar_step(X: Tensor, scaled: bool = False) -> Tensor:
    """One Newton step ``X ← (ζX + X⁻ᵀ/ζ)/2`` of the polar decomposition (Higham 1986) of
    batch-last ``(3, 3, n)`` matrices. Converges quadratically to the orthogonal polar factor;
    with ``scaled`` (ζ = |det X|^(−1/3)) from any non-singular start in a few steps."""
    c, det = _cof_det(X)
    if scaled:
        z = det.abs().pow(-1.0 / 3.0)
        return 0.5 * (z * X + c / (det * z))
    return 0.5 * (X + c / det)


def check_rotation(R: Tensor, atol: float = ROTATION_ATOL, name: str = "R") -> Tensor:
    """Check that ``R`` ``(*, 3, 3)`` holds rotations: ``max|RᵀR − I| ≤ atol`` and ``det R > 0``.

    Returns ``R`` unchanged; raises ``ValueError`` naming the worst matrix otherwise (one
    host synchronisation). NaN or inf entries fail the check.
    """
    _check_matrices(R, name)
    if R.numel() == 0:
        return R
    with torch.no_grad():
        X = _batch_last(R).to(torch.float64)
        _raise_if_not_rotations(_gram_error(X), _cof_det(X)[1], atol, name)
    return R


def _raise_if_not_rotations(err: Tensor, det: Tensor, atol: float, name: str = "R") -> None:
    err = torch.where(err.isnan(), torch.inf, err)
    worst = int(err.argmax())
    e, dmin = err[worst].item(), det.min().item()
    if not e <= atol:
        raise ValueError(f"{name} must hold rotation matrices (max |RᵀR − I| <= atol = {atol:g}),"
                         f" got an error of {e:.3g} at flat batch index {worst}; pass "
                         f"orthonormalize=True to project onto the nearest rotation")
    if not dmin > 0:
        raise ValueError(f"{name} must hold rotations (det R = +1), got det R = {dmin:.3g} at "
                         f"flat batch index {int(det.argmin())}: a reflection is not a rotation")


def nearest_rotation(M: Tensor, tol: float | None = None, max_iter: int = 50) -> Tensor:
    """The rotation nearest to ``M`` ``(*, 3, 3)`` in the Frobenius norm (its polar factor).

    Scaled Newton iteration ``X ← (ζX + X⁻ᵀ/ζ)/2`` (Higham 1986), differentiable, in ``M``'s
    dtype; it stops when ``max|XᵀX − I| ≤ tol`` (default: 8 ε of the dtype) for the whole
    batch. ``M`` must have ``det M > 0`` (a matrix with ``det M < 0`` is nearest to a
    reflection, and one with ``det M = 0`` has no unique polar factor): ``ValueError``
    otherwise.
    """
    _check_matrices(M, "M")
    if M.numel() == 0:
        return M.clone()
    X = _batch_last(M)
    with torch.no_grad():
        det = _cof_det(X)[1]
        if not bool((det > 0).all()):
            raise ValueError(f"M must have det > 0 to be projected onto a rotation, got "
                             f"min det = {det.min().item():.3g}")
    tol = 8 * torch.finfo(M.dtype).eps if tol is None else tol
    for it in range(max_iter):
        X = _polar_step(X, scaled=it < max_iter // 2)
        with torch.no_grad():
            if _gram_error(X).max().item() <= tol:
                break
    # One more unscaled step: the identity at convergence, it carries the gradient of the
    # exact projection (the scaled steps' ζ does not matter at the fixed point).
    return _from_batch_last(_polar_step(X), M.shape[:-2])


def _prepare(R: Tensor, orthonormalize: bool) -> Tensor:
    return nearest_rotation(R) if orthonormalize else R


def _compute_dtype(dtype: torch.dtype, compute_dtype: torch.dtype | None) -> torch.dtype:
    if compute_dtype is None:
        return torch.float64 if dtype in (torch.float32, torch.float16, torch.bfloat16) else dtype
    if not (isinstance(compute_dtype, torch.dtype) and compute_dtype.is_floating_point):
        raise TypeError(f"compute_dtype must be a floating torch.dtype or None, got "
                        f"{compute_dtype!r}")
    return compute_dtype


# ----------------------------------------------------------------------------- recursion
def _band1(R: Tensor, dtype: torch.dtype, atol: float, transpose: bool = False
           ) -> tuple[Tensor, Tensor]:
    """``(n, 3, 3)`` rotations → ``(D_1, margin)``: ``D_1`` batch-last ``(3, 3, n)`` in
    ``dtype`` (of ``Rᵀ`` with ``transpose``), projected onto SO(3) in float64 by two Newton
    polar steps (exact to rounding for inputs orthonormal to ~1e-5); ``margin`` (0-d) is
    ``min(atol − max|RᵀR − I|, det R)`` over the chunk: the input is valid iff it is > 0
    (NaN is not)."""
    X = R.reshape(-1, 9).T.index_select(0, _perm9(R.device)).to(torch.float64).view(3, 3, -1)
    c, det = _cof_det(X)
    margin = torch.minimum(atol - _gram_error(X), det).min()
    X = _polar_step(0.5 * (X + c / det))
    return (X.transpose(0, 1) if transpose else X).to(dtype).contiguous(), margin


@lru_cache(maxsize=8)
def _perm9(device: torch.device) -> Tensor:
    """Flat index of ``D_1[i, j] = R[p[i], p[j]]`` in a row-major 3×3 matrix."""
    return torch.tensor([3 * _P[i] + _P[j] for i in range(3) for j in range(3)], device=device)


def _recursion(D1: Tensor, l_max: int, tables: tuple, work: Tensor | None = None):
    """Yield ``D_l`` batch-last ``(2l+1, 2l+1, n)`` for ``l = 0 … l_max`` from ``D_1``.

    Band ``l``: ``Q_i = A_i D_{l-1}`` (``i = −1, 0, 1``; a constant mixing of rows, five
    shifted products, the reflected terms read from the reversed rows of ``D_{l-1}``), then
    ``D_l[:, n] = Σ_i D_1[i, 0] s(n) Q_i[:, n]`` on the inner columns and the two boundary
    columns from ``Q_i[:, ±(l−1)]`` and ``D_1[i, ±1]``.
    With ``work`` (a flat scratch of :func:`_work_size` elements; no autograd) every band is
    written into it and ``D_l`` is overwritten two bands later; without it every tensor is
    new and the computation is differentiable (first and higher order).
    """
    n = D1.shape[-1]
    yield D1.new_ones(1, 1, n)
    if l_max == 0:
        return
    yield D1
    fast = work is not None
    grad = not fast and _needs_grad(D1)
    a_minus, a_plus = D1[:, 0, None], D1[:, 2, None]   # D_1[i, ∓1]: (3, 1, n)
    off_Q = 3 * (2 * l_max + 1) * (2 * l_max - 1) * n
    off_D = off_Q + (2 * l_max - 1) ** 2 * n
    prev = D1
    for l in range(2, l_max + 1):
        u, c1, c2, c3, c4, s, s_edge, rev = tables[l]
        k, r = 2 * l - 1, 2 * l + 1
        if fast:
            Q = work[:3 * r * k * n].view(3, r, k, n)
            D = work[off_D + (l % 2) * r * r * n:][:r * r * n].view(r, r, n)
        else:
            Q, D = D1.new_empty(3, r, k, n), D1.new_empty(r, r, n)
        if fast:
            prev_f = work[off_Q:off_Q + k * k * n].view(k, k, n)
            torch.index_select(prev, 0, rev, out=prev_f)
        else:
            prev_f = prev.flip(0)
        # Q_0[m] = u D[m];  Q_1[m] = c1 D[m−1] + c2 D[m+1];  Q_{-1}[m] = c3 D[1−m] + c4 D[−1−m]
        Q[1, ::r - 1].zero_()
        _mul_into(Q[1, 1:-1], u, prev, grad)
        for i, src, lo_c, hi_c in ((2, prev, c1, c2), (0, prev_f, c3, c4)):
            _mul_into(Q[i, :-2], hi_c, src, grad)
            Q[i, -2:].zero_()
            Q[i, 2:].addcmul_(lo_c, src)
        W = D1[:, 1, None, :] * s                       # D_1[i, 0] s(n): (3, 2l−1, n)
        _mul_into(D[:, 1:-1], W[0], Q[0], grad)
        D[:, 1:-1].addcmul_(W[1], Q[1]).addcmul_(W[2], Q[2])
        first, last = Q[:, :, 0], Q[:, :, -1]           # Q_i[:, ∓(l−1)]: (3, 2l+1, n)
        ep, em = a_plus * s_edge, a_minus * s_edge
        # n = −l: Σ_i D_1[i,1] Q_i[:, 1−l] + D_1[i,−1] Q_i[:, l−1];  n = +l: the rotated pair
        _sum_into(D[:, 0], ep * first + em * last, grad)
        _sum_into(D[:, -1], ep * last - em * first, grad)
        yield D
        prev = D


def _sum_into(dst: Tensor, x: Tensor, grad: bool) -> None:
    if grad:
        dst.copy_(x.sum(0))
    else:
        torch.sum(x, 0, out=dst)


def _mul_into(dst: Tensor, a: Tensor, b: Tensor, grad: bool) -> None:
    """``dst[...] = a * b`` without a temporary, or through autograd when ``grad``."""
    if grad:
        dst.copy_(a * b)
    else:
        torch.mul(a, b, out=dst)


def _work_size(l_max: int, n: int) -> int:
    k, r = 2 * l_max - 1, 2 * l_max + 1
    return (3 * r * k + k * k + 2 * r * r) * n


@lru_cache(maxsize=None)
def _bands(l_max: int) -> tuple[slice, ...]:
    """Flat-index slices of bands ``0 … l_max``."""
    return tuple(slice(l * l, (l + 1) ** 2) for l in range(l_max + 1))


def _needs_grad(*ts: Tensor) -> bool:
    return torch.is_grad_enabled() and any(t.requires_grad for t in ts)


# ----------------------------------------------------------------------------- public
def rotation_matrices(R: Tensor, l_max: int, *, orthonormalize: bool = False,
                      atol: float = ROTATION_ATOL, compute_dtype: torch.dtype | None = None
                      ) -> list[Tensor]:
    """Real Wigner-D band blocks of rotations: ``(*, 3, 3) → [(*, 2l+1, 2l+1) for l ≤ l_max]``.

    Convention: ``Y(R x) = D(R) Y(x)`` with ``Y = sh_basis`` as a column, i.e.
    ``sh_basis(x @ Rᵀ)[..., band l] = sh_basis(x)[..., band l] @ D_l(R)ᵀ``; rotating a function
    by ``R`` (``g(x) = f(Rᵀx)``) maps coefficients ``c_l → D_l c_l``. Block ``l`` is indexed
    ``[..., m, m']``, ``m, m' = −l … l`` (see the module docstring).

    Args:
        R: ``(*, 3, 3)`` rotation matrices acting on column vectors, float32/float64.
        l_max: highest band (``int ≥ 0``).
        orthonormalize: project ``R`` onto the nearest rotation first
            (:func:`nearest_rotation`) instead of checking it.
        atol: without ``orthonormalize``, ``max|RᵀR − I|`` allowed (``ValueError`` beyond it
            or for ``det R ≤ 0``). Accepted matrices are projected onto SO(3) in float64
            (two Newton steps of the polar decomposition), so ``D`` is that of the nearest
            rotation (the gradient w.r.t. ``R`` is tangent to SO(3)).
        compute_dtype: dtype of the recursion; default float64 for float32 input (float32
            orthogonality error ≲ 1e-7 at any ``l``), else the input's dtype. Pass
            ``torch.float32`` for speed (≈ 1.3–1.5× on CPU): the error then grows to
            ≈ 1e-6 at l = 16 and 1e-5 at l = 32.

    Returns:
        A list of ``l_max + 1`` contiguous tensors in ``R``'s dtype and device.

    Differentiable (first and second order) w.r.t. ``R``; never builds a ``(K, K)`` matrix
    (see :func:`blocks_to_dense`).
    """
    _check_matrices(R)
    l_max = check_l_max(l_max)
    R = _prepare(R, orthonormalize)
    return _blocks(R, l_max, _compute_dtype(R.dtype, compute_dtype), atol)


def _blocks(R: Tensor, l_max: int, cdt: torch.dtype, atol: float) -> list[Tensor]:
    """:func:`rotation_matrices` after the argument checks: recursion in ``cdt``."""
    batch, N = R.shape[:-2], R[..., 0, 0].numel()
    Rf = R.reshape(N, 3, 3)
    tables = _tables_as(l_max, cdt, R.device)
    if N == 0:
        return [R.new_empty(*batch, 2 * l + 1, 2 * l + 1) for l in range(l_max + 1)]
    if _needs_grad(R):
        D1, margin = _band1(Rf, cdt, atol)
        if not margin > 0:
            check_rotation(R, atol)
        return [D.permute(2, 0, 1).to(R.dtype).reshape(*batch, *D.shape[:2]).contiguous()
                for D in _recursion(D1, l_max, tables)]
    out = [R.new_empty(N, 2 * l + 1, 2 * l + 1) for l in range(l_max + 1)]
    margins = []
    with torch.no_grad():
        for i0, n, w in _chunks(l_max, N, cdt, R.device):
            D1, margin = _band1(Rf[i0:i0 + n], cdt, atol)
            margins.append(margin)
            for l, D in enumerate(_recursion(D1, l_max, tables, w)):
                r = 2 * l + 1
                out[l][i0:i0 + n].view(n, r * r).copy_(D.view(r * r, n).T)
    _check_margins(margins, R, atol)
    return [o.view(*batch, *o.shape[1:]) for o in out]


def _check_margins(margins: list[Tensor], R: Tensor, atol: float) -> None:
    """One synchronisation for the whole batch; on failure the full check names the culprit."""
    if not (margins[0] if len(margins) == 1 else torch.stack(margins).min()) > 0:
        check_rotation(R, atol)


def _chunks(l_max: int, N: int, dtype: torch.dtype, device: torch.device):
    """Yield ``(start, size, work)`` over ``N`` rotations, ``work`` a scratch for
    :func:`_recursion` reused by every chunk."""
    per = max(1, 3 * (2 * l_max - 1) * (2 * l_max + 1))
    budget = _CHUNK_ELEMENTS.get(torch.device(device).type, _CHUNK_ELEMENTS_DEFAULT)
    chunk = max(64, min(N, budget // per))
    work = torch.empty(_work_size(l_max, chunk), dtype=dtype, device=device)
    for i0 in range(0, N, chunk):
        n = min(chunk, N - i0)
        yield i0, n, work[:_work_size(l_max, n)]


def blocks_to_dense(blocks: list[Tensor]) -> Tensor:
    """Dense block-diagonal ``(*, K, K)`` matrix of band blocks (for inspection and tests)."""
    L = len(blocks) - 1
    K = (L + 1) ** 2
    b0 = blocks[0]
    out = b0.new_zeros(*b0.shape[:-2], K, K)
    for l, D in enumerate(blocks):
        s = slice(l * l, (l + 1) ** 2)
        out[..., s, s] = D
    return out


def _check_channel_coeffs(coeffs) -> int:
    """Check ``(*, C, K)`` coefficients; return their ``l_max``."""
    L = check_coeffs(coeffs)
    if coeffs.ndim < 2:
        raise ValueError(f"coeffs must have shape (*, C, K), got {tuple(coeffs.shape)}")
    return L


def _check_blocks(blocks, L: int) -> None:
    if not isinstance(blocks, (list, tuple)) or len(blocks) < L + 1:
        raise ValueError(f"blocks must be a list of at least l_max + 1 = {L + 1} band blocks, "
                         f"got {type(blocks).__name__} of length "
                         f"{len(blocks) if isinstance(blocks, (list, tuple)) else 'n/a'}")
    for l in range(L + 1):
        D = blocks[l]
        check_float_tensor(D, f"blocks[{l}]")
        if D.ndim < 2 or D.shape[-2:] != (2 * l + 1, 2 * l + 1):
            raise ValueError(f"blocks[{l}] must have shape (*, {2 * l + 1}, {2 * l + 1}), got "
                             f"{tuple(D.shape)}")


def apply_blocks(coeffs: Tensor, blocks: list[Tensor]) -> Tensor:
    """Apply band blocks to coefficients: ``(*, C, K), [(*, 2l+1, 2l+1)] → (*, C, K)``.

    ``out[..., c, band l] = D_l @ coeffs[..., c, band l]``; batch dims of ``coeffs[..., :, :]``
    and of the blocks broadcast. Bands of ``coeffs`` above ``len(blocks) − 1`` are an error.
    """
    L = _check_channel_coeffs(coeffs)
    _check_blocks(blocks, L)
    out = [coeffs[..., l * l:(l + 1) ** 2] @ blocks[l].mT.to(coeffs.dtype) for l in range(L + 1)]
    return torch.cat(out, -1)


def rotate(coeffs: Tensor, R: Tensor, *, orthonormalize: bool = False,
           atol: float = ROTATION_ATOL, compute_dtype: torch.dtype | None = None) -> Tensor:
    """Rotate SH coefficients: ``(*, C, K), (*, 3, 3) → (*, C, K)``.

    The coefficients of ``g(x) = f(Rᵀ x)`` (the function turned by ``R``), band by band
    ``c_l → D_l(R) c_l`` with :func:`rotation_matrices`' convention. Batch dims of
    ``coeffs[..., :, :]`` and ``R[..., :, :]`` broadcast (one lighting into many frames, many
    lightings by one rotation, or one to one). To express coefficients given in a frame A in
    a frame B whose axes are the rows of ``F`` (``v_B = F v_A``), rotate by ``F``.

    ``orthonormalize``, ``atol`` and ``compute_dtype`` as in :func:`rotation_matrices`.
    With one rotation per output the blocks are built chunk by chunk and applied at once,
    never stored for the whole batch; so is the gradient w.r.t. ``coeffs`` (a rotation by
    ``Rᵀ``). A gradient w.r.t. ``R`` goes through the stored blocks. Differentiable (first
    and second order) w.r.t. both.
    """
    L = _check_channel_coeffs(coeffs)
    _check_matrices(R)
    if coeffs.dtype != R.dtype:
        raise TypeError(f"coeffs and R must share a dtype, got {coeffs.dtype} and {R.dtype}")
    R = _prepare(R, orthonormalize)
    cdt = _compute_dtype(R.dtype, compute_dtype)
    batch = torch.broadcast_shapes(coeffs.shape[:-2], R.shape[:-2])
    N = math.prod(batch)
    if _needs_grad(R) or N <= 1 or R[..., 0, 0].numel() != N:
        # Rotations shared by several coefficient sets (or a gradient w.r.t. R): build each
        # block once and multiply.
        return apply_blocks(coeffs, _blocks(R, L, cdt, atol)).expand(*batch, *coeffs.shape[-2:])
    if _needs_grad(coeffs):
        return _RotateCoeffs.apply(coeffs, R, atol, cdt)
    return _rotate_fused(coeffs, R, atol, cdt)


def _rotate_fused(coeffs: Tensor, R: Tensor, atol: float, cdt: torch.dtype) -> Tensor:
    """:func:`rotate` without autograd for one rotation per output: the blocks of each chunk
    are applied as they are made (batch last), never stored."""
    L = l_max_of(coeffs.shape[-1])
    C, K = coeffs.shape[-2:]
    batch = torch.broadcast_shapes(coeffs.shape[:-2], R.shape[:-2])
    N, N_c = math.prod(batch), coeffs[..., 0, 0].numel()
    Rf = R.reshape(N, 3, 3)
    shared = N_c == 1
    cf = coeffs.reshape(C, K) if shared else coeffs.expand(*batch, C, K).reshape(N, C, K)
    out = coeffs.new_empty(N, C, K)
    tables = _tables_as(L, cdt, R.device)
    c_shared = [cf[:, band].to(cdt) for band in _bands(L)] if shared else None
    margins = []
    with torch.no_grad():
        for i0, n, w in _chunks(L, N, cdt, R.device):
            # D(Rᵀ) batch-last is D(R) with rows and columns swapped, [m', m, n]: contracting
            # over m' is then one GEMM with the shared coefficients.
            D1, margin = _band1(Rf[i0:i0 + n], cdt, atol, transpose=True)
            margins.append(margin)
            y = torch.empty(C, K, n, dtype=cdt, device=R.device)     # out chunk, batch last
            if not shared:                                           # (K, C, n), batch last
                ct = torch.empty(K, C, n, dtype=cdt, device=R.device)
                ct.copy_(cf[i0:i0 + n].permute(2, 1, 0))
            for l, Dt in enumerate(_recursion(D1, L, tables, w)):
                r, band = 2 * l + 1, _bands(L)[l]
                if shared:  # y[c, m, n] = Σ_m' c[c, m'] D[m, m'](n)
                    torch.matmul(c_shared[l], Dt.view(r, r * n), out=y[:, band].view(C, r * n))
                else:
                    torch.sum(Dt[:, None] * ct[band, :, None], 0, out=y[:, band])
            out[i0:i0 + n].view(n, C * K).copy_(y.view(C * K, n).T)
    _check_margins(margins, R, atol)
    return out.view(*batch, C, K)


class _RotateCoeffs(torch.autograd.Function):
    """``rotate`` as a linear map of the coefficients (``R`` is data): the backward is the
    rotation by ``Rᵀ`` (``D(R)ᵀ = D(Rᵀ)``) on the same fused path, so no block is stored;
    it is itself differentiable (double backward)."""

    @staticmethod
    def forward(ctx, coeffs, R, atol, cdt):
        ctx.save_for_backward(R)
        ctx.coeffs_shape, ctx.cdt = coeffs.shape, cdt
        return _rotate_fused(coeffs, R, atol, cdt)

    @staticmethod
    def backward(ctx, grad):
        (R,) = ctx.saved_tensors
        g = _RotateCoeffs.apply(grad.contiguous(), R.mT, math.inf, ctx.cdt)
        return g.sum_to_size(ctx.coeffs_shape), None, None, None


def rotate_about_z(coeffs: Tensor, cos_phi: Tensor, sin_phi: Tensor) -> Tensor:
    """Rotate coefficients about ``+z`` by the angle φ given as ``(cos φ, sin φ)``:
    ``(*, C, K), (*), (*) → (*, C, K)``; the coefficients of ``g(w) = f(Rz(−φ) w)`` (f
    turned by ``+φ``, x toward y), equal to ``rotate(coeffs, Rz(φ))`` at O(K) cost.

    Per ``m > 0`` a 2×2 turn of the pair ``(c_m, c_{−m})`` (cos ↔ sin, no Condon–Shortley
    phase): ``c'_m = cos(mφ) c_m − sin(mφ) c_{−m}``, ``c'_{−m} = sin(mφ) c_m + cos(mφ)
    c_{−m}``, from ``Y_lm(Rz(φ) w) = cos(mφ) Y_lm(w) − sin(mφ) Y_l,−m(w)``. ``cos(mφ),
    sin(mφ)`` come from ``(cos φ, sin φ)`` by the Chebyshev recurrence (no trigonometry),
    so ``(cos φ, sin φ)`` may be read off a frame (no ``atan2``, nothing singular); they are
    used as given (not normalised). Their shape broadcasts with ``coeffs.shape[:-2]``.

    The one turn about z of the library (:func:`rotate_z`, the shader's frames, the reduced
    BRDF textures). It works on whole rows ``(l, ±m)`` of the K-major view of ``coeffs``, so
    the result is a view of a K-major tensor (call ``.contiguous()`` if needed).
    Differentiable w.r.t. all three.
    """
    L = _check_channel_coeffs(coeffs)
    dt, dev = coeffs.dtype, coeffs.device
    c = torch.as_tensor(cos_phi, dtype=dt, device=dev)[..., None]   # (*, 1): against C
    s = torch.as_tensor(sin_phi, dtype=dt, device=dev)[..., None]
    zonal, plus, minus = _z_rows(L, dev)
    batch = torch.broadcast_shapes(coeffs.shape[:-1], c.shape, s.shape)
    extra = len(batch) + 1 - coeffs.ndim                            # cos, sin with more dims
    x = coeffs.reshape((1,) * extra + coeffs.shape).movedim(-1, 0)  # (K, *, C) view
    shape = (x.shape[0], *batch)
    out = torch.empty(shape, dtype=dt, device=dev)
    out.index_copy_(0, zonal, x.index_select(0, zonal).expand(zonal.numel(), *shape[1:]))
    cm, sm = torch.ones_like(c), torch.zeros_like(c)
    for kp, km in zip(plus, minus):                                 # m = 1 … L
        cm, sm = cm * c - sm * s, sm * c + cm * s                   # cos(mφ), sin(mφ)
        bp, bm = x.index_select(0, kp), x.index_select(0, km)
        out.index_copy_(0, kp, (bp * cm - bm * sm).expand(kp.numel(), *shape[1:]))
        out.index_copy_(0, km, (bm * cm + bp * sm).expand(km.numel(), *shape[1:]))
    return out.movedim(0, -1)


def rotate_z(coeffs: Tensor, angle: Tensor) -> Tensor:
    """Rotate coefficients about ``+z`` by ``angle`` (radians, x toward y): ``(*, C, K), (*) →
    (*, C, K)``; equal to ``rotate(coeffs, Rz(angle))`` at O(K) cost.

    :func:`rotate_about_z` with ``(cos angle, sin angle)``; ``angle``'s shape broadcasts
    with ``coeffs.shape[:-2]``. Differentiable.
    """
    _check_channel_coeffs(coeffs)
    angle = torch.as_tensor(angle, dtype=coeffs.dtype, device=coeffs.device)
    return rotate_about_z(coeffs, torch.cos(angle), torch.sin(angle))


@lru_cache(maxsize=32)
def _z_rows(L: int, device: torch.device) -> tuple[Tensor, tuple, tuple]:
    """Flat indices of the rows ``(l, 0)``, and per ``m = 1 … L`` of ``(l, m)`` and
    ``(l, −m)`` for ``l = m … L``."""
    zonal = torch.tensor([l * (l + 1) for l in range(L + 1)], device=device)
    plus = tuple(torch.tensor([l * (l + 1) + m for l in range(m, L + 1)], device=device)
                 for m in range(1, L + 1))
    minus = tuple(torch.tensor([l * (l + 1) - m for l in range(m, L + 1)], device=device)
                  for m in range(1, L + 1))
    return zonal, plus, minus


def rotate_zonal(zonal: Tensor, axis: Tensor) -> Tensor:
    """Turn a zonal function's axis from ``+z`` to ``axis``: ``(*, C, L+1), (*, 3) → (*, C, K)``.

    ``zonal[..., l]`` is the coefficient ``z_l`` of ``Y_l0``; the result has
    ``c_lm = √(4π/(2l+1)) · z_l · Y_lm(axis)`` (``D_l[m, 0] = √(4π/(2l+1)) Y_lm(R e_z)``), with
    no rotation matrix built. ``axis`` is normalised; batch dims broadcast. Differentiable.
    """
    check_float_tensor(zonal, "zonal")
    if zonal.ndim < 2:
        raise ValueError(f"zonal must have shape (*, C, L+1), got {tuple(zonal.shape)}")
    check_dirs(axis, "axis")
    if zonal.dtype != axis.dtype:
        raise TypeError(f"zonal and axis must share a dtype, got {zonal.dtype} and {axis.dtype}")
    from .basis import sh_basis

    L = zonal.shape[-1] - 1
    Y = sh_basis(axis, L)                                     # (*, K)
    band = torch.tensor([l for l in range(L + 1) for _ in range(2 * l + 1)], device=zonal.device)
    scale = torch.tensor([math.sqrt(4 * math.pi / (2 * l + 1)) for l in range(L + 1)],
                         dtype=zonal.dtype, device=zonal.device)
    return (zonal * scale)[..., band] * Y[..., None, :]


# ----------------------------------------------------------------------------- constructors
def rotation_from_quaternion(q: Tensor) -> Tensor:
    """Rotation matrices ``(*, 3, 3)`` from quaternions ``(*, 4)`` in **(w, x, y, z)** order.

    Hamilton convention, real part first (kornia's
    :func:`kornia.geometry.conversions.quaternion_to_rotation_matrix`, which normalises ``q``;
    ``q`` and ``−q`` give the same matrix). A quaternion in (x, y, z, w) order is not
    detected and gives a wrong rotation.
    """
    from kornia.geometry.conversions import quaternion_to_rotation_matrix

    check_float_tensor(q, "q")
    if q.ndim == 0 or q.shape[-1] != 4:
        raise ValueError(f"q must have shape (*, 4) in (w, x, y, z) order, got {tuple(q.shape)}")
    return quaternion_to_rotation_matrix(q)


def rotation_from_axis_angle(axis_angle: Tensor) -> Tensor:
    """Rotation matrices ``(*, 3, 3)`` from axis-angle vectors ``(*, 3)`` (direction = axis,
    length = angle in radians, right-hand rule), through kornia's
    :func:`kornia.geometry.conversions.axis_angle_to_rotation_matrix`."""
    from kornia.geometry.conversions import axis_angle_to_rotation_matrix

    check_dirs(axis_angle, "axis_angle")
    return axis_angle_to_rotation_matrix(axis_angle)


def rotation_from_euler(roll: Tensor, pitch: Tensor, yaw: Tensor) -> Tensor:
    """Rotation matrices ``R = Rz(yaw) Ry(pitch) Rx(roll)`` ``(*, 3, 3)`` from angles ``(*)``
    in radians (extrinsic x-y-z, as kornia's :func:`~kornia.geometry.conversions.
    quaternion_from_euler`); the three shapes broadcast."""
    from kornia.geometry.conversions import quaternion_from_euler

    for name, t in (("roll", roll), ("pitch", pitch), ("yaw", yaw)):
        check_float_tensor(t, name)
    roll, pitch, yaw = torch.broadcast_tensors(roll, pitch, yaw)
    w, x, y, z = quaternion_from_euler(roll.contiguous(), pitch.contiguous(), yaw.contiguous())
    return rotation_from_quaternion(torch.stack((w, x, y, z), -1))


# ----------------------------------------------------------------------------- module
class SHRotation(nn.Module):
    """Module form of :func:`rotate`: ``(*, C, K) → (*, C, K)``.

    ``SHRotation(l_max, R)`` holds a fixed rotation ``R`` ``(*, 3, 3)`` (a buffer) and its band
    blocks, computed once in float64 and stored non-persistent, cast to the input's dtype
    in ``forward``; ``forward(coeffs)`` applies them (:func:`apply_blocks`).
    ``SHRotation(l_max)`` holds only the configuration: ``forward(coeffs, R)`` calls
    :func:`rotate`. A rotation passed to ``forward`` overrides the stored one. Coefficients
    may have up to ``l_max`` bands. Construct from other parametrisations with
    :meth:`from_quaternion`, :meth:`from_axis_angle`, :meth:`from_euler`.
    """

    def __init__(self, l_max: int, R: Tensor | None = None, *, orthonormalize: bool = False,
                 atol: float = ROTATION_ATOL, compute_dtype: torch.dtype | None = None):
        super().__init__()
        self.l_max = check_l_max(l_max)
        self.orthonormalize = orthonormalize
        self.atol = atol
        self.compute_dtype = compute_dtype
        self._n_blocks = 0
        if R is not None:
            R = check_rotation(_prepare(_check_matrices(R).detach(), orthonormalize), atol)
            self.register_buffer("R", R.clone())
            for l, D in enumerate(rotation_matrices(R.double(), self.l_max, atol=atol)):
                self.register_buffer(f"D{l}", D, persistent=False)
            self._n_blocks = self.l_max + 1
        else:
            self.R = None

    @classmethod
    def from_quaternion(cls, q: Tensor, l_max: int, **kw) -> SHRotation:
        """From ``(w, x, y, z)`` quaternions (see :func:`rotation_from_quaternion`)."""
        return cls(l_max, rotation_from_quaternion(q), **kw)

    @classmethod
    def from_axis_angle(cls, axis_angle: Tensor, l_max: int, **kw) -> SHRotation:
        """From axis-angle vectors (see :func:`rotation_from_axis_angle`)."""
        return cls(l_max, rotation_from_axis_angle(axis_angle), **kw)

    @classmethod
    def from_euler(cls, roll: Tensor, pitch: Tensor, yaw: Tensor, l_max: int, **kw
                   ) -> SHRotation:
        """From ``Rz(yaw) Ry(pitch) Rx(roll)`` (see :func:`rotation_from_euler`)."""
        return cls(l_max, rotation_from_euler(roll, pitch, yaw), **kw)

    def blocks(self) -> list[Tensor]:
        """The stored float64 band blocks (copies)."""
        if not self._n_blocks:
            raise RuntimeError("this SHRotation holds no rotation; pass R to forward")
        return [getattr(self, f"D{l}").clone() for l in range(self._n_blocks)]

    def forward(self, coeffs: Tensor, R: Tensor | None = None) -> Tensor:
        L = check_coeffs(coeffs)
        if L > self.l_max:
            raise ValueError(f"coeffs has l_max = {L} > the module's l_max = {self.l_max}")
        if R is not None:
            return rotate(coeffs, R, orthonormalize=self.orthonormalize, atol=self.atol,
                          compute_dtype=self.compute_dtype)
        if not self._n_blocks:
            raise ValueError("SHRotation(l_max) without a stored rotation needs forward(coeffs, R)")
        blocks = [getattr(self, f"D{l}").to(coeffs.dtype) for l in range(L + 1)]
        return apply_blocks(coeffs, blocks)

    def extra_repr(self) -> str:
        shape = None if self.R is None else tuple(self.R.shape)
        return (f"l_max={self.l_max}, R={shape}, orthonormalize={self.orthonormalize}, "
                f"atol={self.atol:g}")
