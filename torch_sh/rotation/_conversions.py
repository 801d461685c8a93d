"""Rotation matrices: the SO(3) check, the projection onto SO(3) (polar decomposition),
and the conversions from quaternions, axis-angle vectors and Euler angles (through
kornia). Part of :mod:`torch_sh.rotation`, which re-exports its public names."""

from __future__ import annotations

import math
import numbers

import torch
from torch import Tensor

from .._checks import check_broadcast, check_dirs, check_float_tensor

#: Default tolerance on ``max |RᵀR − I|`` for a matrix to be accepted as a rotation.
ROTATION_ATOL = 1e-5


def _rotation_atol(atol, dtype: torch.dtype) -> float:
    """``atol`` (a real >= 0, else TypeError/ValueError), raised to 2 ε of ``dtype``: a
    rotation rounded to float16/bfloat16 is orthonormal only to ~0.85 ε (float16: 8e-4),
    above the default 1e-5 (float32 and float64 keep ``atol``)."""
    if isinstance(atol, bool) or not isinstance(atol, numbers.Real):
        raise TypeError(f"atol must be a real number >= 0, got {type(atol).__name__} {atol!r}")
    if math.isnan(atol) or atol < 0:
        raise ValueError(f"atol must be a real number >= 0, got {atol}")
    return max(float(atol), 2 * torch.finfo(dtype).eps)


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
    host synchronisation). NaN or inf entries fail the check. ``atol`` is at least 2 ε of
    ``R``'s dtype (a float16/bfloat16 rotation is rounded by up to ~0.85 ε).

    Example: a rotation passes through, a reflection is refused:
        >>> R = rotation_from_axis_angle(torch.tensor([0.0, 0.0, 0.5], dtype=torch.float64))
        >>> check_rotation(R) is R
        True
        >>> check_rotation(torch.diag(torch.tensor([1.0, 1.0, -1.0])))
        Traceback (most recent call last):
            ...
        ValueError: R must hold rotations (det R = +1), got det R = -1 ...
    """
    _check_matrices(R, name)
    atol = _rotation_atol(atol, R.dtype)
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
        got = (f"an error of {e:.3g}" if math.isfinite(e) else  # NaN counted as inf above
               "NaN or inf entries (or an error that overflows)")
        raise ValueError(f"{name} must hold rotation matrices (max |RᵀR − I| <= atol = {atol:g}),"
                         f" got {got} at flat batch index {worst}; pass "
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
    otherwise. Any positive scale of ``M`` gives the same rotation (each matrix is divided
    by its largest ``|entry|`` first, so that ``det M``, a cube, neither overflows nor
    underflows).

    Example: a scaled, noisy rotation is projected back onto SO(3); a rotation is kept:
        >>> R = rotation_from_axis_angle(torch.tensor([0.3, -0.2, 0.9], dtype=torch.float64))
        >>> Q = nearest_rotation(1.1 * R + 1e-3 * torch.randn(3, 3, dtype=torch.float64))
        >>> I = torch.eye(3, dtype=torch.float64)
        >>> bool(torch.allclose(Q.mT @ Q, I)), round(float(Q.det()), 12)
        (True, 1.0)
        >>> bool(torch.allclose(nearest_rotation(R), R)), bool(torch.allclose(Q, R, atol=1e-2))
        (True, True)
    """
    _check_matrices(M, "M")
    if M.numel() == 0:
        return M.clone()
    X = _batch_last(M)
    big = X.detach().abs().amax((0, 1))          # 1e300·R overflowed to NaN, 1e-300·R
    X = X / torch.where(big > 0, big, 1)         # underflowed to "det = 0"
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



# ----------------------------------------------------------------------------- constructors
def rotation_from_quaternion(q: Tensor) -> Tensor:
    """Rotation matrices ``(*, 3, 3)`` from quaternions ``(*, 4)`` in **(w, x, y, z)** order.

    Hamilton convention, real part first (kornia's
    :func:`kornia.geometry.conversions.quaternion_to_rotation_matrix`; ``q`` and ``−q`` give
    the same matrix). ``q`` is normalised first, scale-safely: divided by its largest
    ``|component|`` in float64, then by its length, so that any finite non-zero scale
    (1e-30 … 1e30 in float32, subnormal or near float64's limit) gives the same rotation;
    the result is in ``q``'s dtype. A quaternion in (x, y, z, w) order is not detected and
    gives a wrong rotation. A zero, infinite or NaN quaternion is a ``ValueError``.

    Example: ``(cos 45°, 0, 0, sin 45°)`` is a quarter turn about ``+z`` (x to y); ``−q`` and
    ``2q`` give the same matrix:
        >>> import math
        >>> q = torch.tensor([math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)], dtype=torch.float64)
        >>> R = rotation_from_quaternion(q)
        >>> Rz90 = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]],
        ...                     dtype=torch.float64)
        >>> bool(torch.allclose(R, Rz90)), bool(torch.allclose(rotation_from_quaternion(-2 * q), R))
        (True, True)
    """
    from kornia.geometry.conversions import quaternion_to_rotation_matrix

    check_float_tensor(q, "q")
    if q.ndim == 0 or q.shape[-1] != 4:
        raise ValueError(f"q must have shape (*, 4) in (w, x, y, z) order, got {tuple(q.shape)}")
    q64 = q.double()
    big = q64.detach().abs().amax(-1, keepdim=True)   # kornia's eps-clamped norm would
    if q.numel():                                     # under/overflow outside ~[1e-12, 1e154]
        bad = ~(big.isfinite() & (big > 0)).reshape(-1)
        if bool(bad.any()):
            i = int(bad.nonzero()[0])
            raise ValueError(f"q must have a finite, non-zero norm (it is normalised), got "
                             f"{q.reshape(-1, 4)[i].tolist()} at flat batch index {i}: a zero, "
                             f"infinite or NaN quaternion is no rotation")
    u = q64 / big                                     # largest |component| 1: norm in [1, 2]
    u = u / torch.linalg.vector_norm(u, dim=-1, keepdim=True)
    return quaternion_to_rotation_matrix(u).to(q.dtype)


def rotation_from_axis_angle(axis_angle: Tensor) -> Tensor:
    """Rotation matrices ``(*, 3, 3)`` from axis-angle vectors ``(*, 3)`` (direction = axis,
    length = angle in radians, right-hand rule), through kornia's
    :func:`kornia.geometry.conversions.axis_angle_to_rotation_matrix`.

    Example: the axis is fixed and a quarter turn about ``+z`` takes x to y:
        >>> import math
        >>> a = torch.tensor([[0.3, -0.2, 0.9], [0.0, 0.0, math.pi / 2]], dtype=torch.float64)
        >>> R = rotation_from_axis_angle(a)  # (2, 3, 3)
        >>> bool(torch.allclose(R[0] @ a[0], a[0]))
        True
        >>> ex, ey = torch.eye(3, dtype=torch.float64)[:2]
        >>> bool(torch.allclose(R[1] @ ex, ey))
        True
    """
    from kornia.geometry.conversions import axis_angle_to_rotation_matrix

    check_dirs(axis_angle, "axis_angle")
    return axis_angle_to_rotation_matrix(axis_angle)


def rotation_from_euler(roll: Tensor, pitch: Tensor, yaw: Tensor) -> Tensor:
    """Rotation matrices ``R = Rz(yaw) Ry(pitch) Rx(roll)`` ``(*, 3, 3)`` from angles ``(*)``
    in radians (extrinsic x-y-z, as kornia's :func:`~kornia.geometry.conversions.
    quaternion_from_euler`); the three shapes broadcast.

    Example: the product of the three axis rotations, x first:
        >>> roll, pitch, yaw = torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64)
        >>> turn = lambda i, a: rotation_from_axis_angle(a * torch.eye(3, dtype=torch.float64)[i])
        >>> R = rotation_from_euler(roll, pitch, yaw)
        >>> bool(torch.allclose(R, turn(2, yaw) @ turn(1, pitch) @ turn(0, roll)))
        True
    """
    from kornia.geometry.conversions import quaternion_from_euler

    for name, t in (("roll", roll), ("pitch", pitch), ("yaw", yaw)):
        check_float_tensor(t, name)
    shape = check_broadcast("roll, pitch and yaw (*)", roll.shape, pitch.shape, yaw.shape)
    roll, pitch, yaw = (t.expand(shape) for t in (roll, pitch, yaw))
    w, x, y, z = quaternion_from_euler(roll.contiguous(), pitch.contiguous(), yaw.contiguous())
    return rotation_from_quaternion(torch.stack((w, x, y, z), -1))
