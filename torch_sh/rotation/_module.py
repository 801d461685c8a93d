"""The module form of :func:`~torch_sh.rotation.rotate`: :class:`SHRotation`. Part of
:mod:`torch_sh.rotation`, which re-exports it."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .._checks import check_coeffs, check_l_max
from ._conversions import (
    ROTATION_ATOL,
    _check_matrices,
    _prepare,
    _rotation_atol,
    check_rotation,
    rotation_from_axis_angle,
    rotation_from_euler,
    rotation_from_quaternion,
)
from ._rotate import apply_blocks, rotate
from ._wigner import rotation_matrices


class SHRotation(nn.Module):
    """Module form of :func:`rotate`: ``(*, C, K) → (*, C, K)``.

    ``SHRotation(l_max, R)`` holds a fixed rotation ``R`` ``(*, 3, 3)`` (a buffer) and its band
    blocks, computed once in float64 and stored non-persistent, cast to the input's dtype
    in ``forward``; ``forward(coeffs)`` applies them (:func:`apply_blocks`).
    ``SHRotation(l_max)`` holds only the configuration: ``forward(coeffs, R)`` calls
    :func:`rotate`. A rotation passed to ``forward`` overrides the stored one. Coefficients
    may have up to ``l_max`` bands. Construct from other parametrisations with
    :meth:`from_quaternion`, :meth:`from_axis_angle`, :meth:`from_euler`.

    Example: a module and the one of ``Rᵀ`` undo each other; without a stored rotation the
    module rotates by the ``R`` given at call time:
        >>> R = rotation_from_axis_angle(torch.tensor([0.3, -0.2, 0.9], dtype=torch.float64))
        >>> rot, back = SHRotation(2, R), SHRotation(2, R.T)
        >>> c = torch.randn(4, 3, 9, dtype=torch.float64)  # (4 lightings, RGB, l_max = 2)
        >>> rot(c).shape, bool(torch.allclose(back(rot(c)), c))
        (torch.Size([4, 3, 9]), True)
        >>> bool(torch.allclose(SHRotation(2)(c, R), rot(c)))
        True
    """

    def __init__(self, l_max: int, R: Tensor | None = None, *, orthonormalize: bool = False,
                 atol: float = ROTATION_ATOL, compute_dtype: torch.dtype | None = None):
        """Configure the module and, with ``R``, build its band blocks once.

        Args:
            l_max: highest band the module rotates (coefficients may have fewer).
            R: ``(*, 3, 3)`` fixed rotation(s), or None to pass ``R`` to :meth:`forward`. Stored
                as the buffer ``R`` (detached; projected onto SO(3)); its float64 blocks
                ``D0 … D{l_max}`` are non-persistent buffers (rebuilt, not saved).
            orthonormalize, atol, compute_dtype: as in :func:`rotate` (``atol`` also checks
                the stored ``R``: ``ValueError`` for a non-rotation).
        """
        super().__init__()
        self.l_max = check_l_max(l_max)
        self.orthonormalize = orthonormalize
        self.atol = atol
        self.compute_dtype = compute_dtype
        self._n_blocks = 0
        if R is not None:
            R = check_rotation(_prepare(_check_matrices(R).detach(), orthonormalize), atol)
            self.register_buffer("R", R.clone())
            tol = _rotation_atol(atol, R.dtype)  # R.double() of a half R: its own tolerance
            for l, D in enumerate(rotation_matrices(R.double(), self.l_max, atol=tol)):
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
        """Rotate ``coeffs`` ``(*, C, K)`` (``K ≤ (l_max+1)²``) → ``(*, C, K)``, same dtype.

        With ``R`` ``(*, 3, 3)``: :func:`rotate` by it (batch dims broadcast). Without: the
        stored blocks cast to ``coeffs``' dtype (:func:`apply_blocks`; batch dims of
        ``coeffs`` and the stored ``R`` broadcast); ``ValueError`` if none is stored or
        ``coeffs`` has more than ``l_max`` bands.
        """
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
