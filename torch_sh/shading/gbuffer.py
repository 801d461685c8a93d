"""G-buffers: :class:`GBuffer`, :func:`normals_from_depth` and the view directions.

Convention: per-pixel tensors are channels-first ``(B, C, H, W)``; ``normal`` and ``view``
``(B, 3, H, W)`` are in the lighting's frame (torch_sh's z-up frame unless the lighting
was rotated), ``view`` pointing from the surface toward the eye.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import torch
from torch import Tensor

from .._checks import check_float_tensor

__all__ = ["GBuffer", "normals_from_depth"]


_THREE = ("normal", "view", "position")


@dataclass(eq=False)
class GBuffer:
    """A G-buffer: per-pixel tensors ``(B, C, H, W)``, every field optional.

    Fields (:ref:`conventions-gbuffer`): ``normal`` ``(B, 3, H, W)`` in the lighting's
    frame; ``albedo`` ``(B, C, H, W)`` linear diffuse reflectance; ``mask`` ``(B, 1, H, W)``
    bool, False = not shaded (output 0, never evaluated); ``specular``, ``roughness``,
    ``material`` ``(B, *, H, W)``; ``view`` ``(B, 3, H, W)`` from the surface toward the
    eye; ``position`` ``(B, 3, H, W)``; ``tangent`` ``(B, 3 or 4, H, W)``. A missing field
    means "this effect is absent" (no albedo → no diffuse term), not zeros to be computed.
    All present fields share B, H and W.

    Example: a 2×4 patch facing up with a grey albedo; fields must agree in (B, H, W):
        >>> n = torch.zeros(1, 3, 2, 4, dtype=torch.float64)
        >>> n[:, 2] = 1
        >>> g = GBuffer(normal=n, albedo=torch.full((1, 3, 2, 4), 0.5, dtype=torch.float64))
        >>> g.batch, g.size
        (1, (2, 4))
        >>> GBuffer(normal=n, albedo=torch.ones(1, 3, 2, 5, dtype=torch.float64))
        Traceback (most recent call last):
        ...
        ValueError: GBuffer fields must share (B, H, W): normal has (1, 2, 4), albedo has (1, 2, 5)
    """

    normal: Tensor | None = None
    albedo: Tensor | None = None
    mask: Tensor | None = None
    specular: Tensor | None = None
    roughness: Tensor | None = None
    view: Tensor | None = None
    position: Tensor | None = None
    tangent: Tensor | None = None
    material: Tensor | None = None

    def __post_init__(self):
        ref = None
        for f in fields(self):
            t = getattr(self, f.name)
            if t is None:
                continue
            if not isinstance(t, Tensor):
                raise TypeError(f"GBuffer.{f.name} must be a torch.Tensor, got {type(t).__name__}")
            if t.ndim != 4:
                raise ValueError(f"GBuffer.{f.name} must have shape (B, C, H, W), "
                                 f"got {tuple(t.shape)}")
            if f.name == "mask":
                if t.dtype != torch.bool or t.shape[1] != 1:
                    raise ValueError(f"GBuffer.mask must be a bool (B, 1, H, W) tensor, "
                                     f"got {t.dtype} {tuple(t.shape)}")
            elif f.name == "material":
                if t.shape[1] != 1 or t.dtype == torch.bool or t.is_complex():
                    raise ValueError(f"GBuffer.material must be a (B, 1, H, W) tensor of "
                                     f"integer ids, got {t.dtype} {tuple(t.shape)}")
            else:
                check_float_tensor(t, f"GBuffer.{f.name}")
            if f.name in _THREE and t.shape[1] != 3:
                raise ValueError(f"GBuffer.{f.name} must have shape (B, 3, H, W), "
                                 f"got {tuple(t.shape)}")
            if f.name == "tangent" and t.shape[1] not in (3, 4):
                raise ValueError(f"GBuffer.tangent must have 3 or 4 channels, got {tuple(t.shape)}")
            bhw = (t.shape[0], t.shape[2], t.shape[3])
            if ref is None:
                ref = (f.name, bhw)
            elif bhw != ref[1]:
                raise ValueError(f"GBuffer fields must share (B, H, W): {ref[0]} has {ref[1]}, "
                                 f"{f.name} has {bhw}")
        self._bhw = None if ref is None else ref[1]

    @property
    def batch(self) -> int:
        return self._require_bhw()[0]

    @property
    def size(self) -> tuple[int, int]:
        """``(H, W)``."""
        return self._require_bhw()[1:]

    def _require_bhw(self):
        if self._bhw is None:
            raise ValueError("GBuffer has no fields")
        return self._bhw

    def to(self, device=None, dtype: torch.dtype | None = None, *,
           non_blocking: bool = False) -> GBuffer:
        """This G-buffer on ``device`` with its floating fields in ``dtype``, as
        :meth:`torch.Tensor.to` (``g.to(torch.float32)``, ``g.to("cuda", torch.float16)``);
        ``mask`` and ``material`` keep their dtypes. ``self`` where nothing changes.

        Example:
            >>> g = GBuffer(normal=torch.ones(1, 3, 2, 2), mask=torch.ones(1, 1, 2, 2).bool())
            >>> h = g.to(torch.float64)
            >>> h.normal.dtype, h.mask.dtype, g.to("cpu") is g
            (torch.float64, torch.bool, True)
        """
        if isinstance(device, torch.dtype):
            device, dtype = None, device
        moved = {f.name: t.to(device, dtype if t.is_floating_point() else None,
                              non_blocking=non_blocking)
                 for f in fields(self) if (t := getattr(self, f.name)) is not None}
        if all(t is getattr(self, k) for k, t in moved.items()):
            return self
        return replace(self, **moved)

    @classmethod
    def from_depth(cls, depth: Tensor, camera_matrix: Tensor, cam_to_light: Tensor | None = None,
                   *, normalize_points: bool = False, **fields_) -> GBuffer:
        """A G-buffer whose ``normal`` comes from depth (:func:`normals_from_depth`)."""
        n = normals_from_depth(depth, camera_matrix, cam_to_light,
                               normalize_points=normalize_points)
        return cls(normal=n, **fields_)


def normals_from_depth(depth: Tensor, camera_matrix: Tensor, cam_to_light: Tensor | None = None,
                       *, normalize_points: bool = False) -> Tensor:
    """Unit normals ``(B, 3, H, W)`` from depth ``(B, 1, H, W)`` and intrinsics ``(B, 3, 3)``.

    Through :func:`kornia.geometry.depth.depth_to_normals` (Sobel tangents of the
    unprojected points). Convention: kornia's camera frame is OpenCV's (x right, y down,
    z forward) and its normals point *away* from the camera (a fronto-parallel plane gets
    ``(0, 0, +1)``). Shading needs the outward normal of the visible surface, so the sign is
    flipped here (``(0, 0, −1)`` for that plane), then ``n_light = cam_to_light @ n_cam``
    maps it to the lighting frame: ``cam_to_light`` ``(B or 1, 3, 3)`` is the rotation whose
    columns are the camera's x (right), y (down), z (forward) axes in the lighting frame
    (``None``: the lighting frame is the camera frame). Zero-depth pixels are not masked:
    give the G-buffer a mask.

    Example: a wall at constant depth 2 faces the camera, ``n = (0, 0, −1)`` in camera axes:
        >>> depth = torch.full((1, 1, 4, 4), 2.0, dtype=torch.float64)
        >>> K = torch.tensor([[[2.0, 0, 2], [0, 2.0, 2], [0, 0, 1]]], dtype=torch.float64)
        >>> n = normals_from_depth(depth, K)  # (B, 3, H, W)
        >>> n.shape, n[0, 2].unique().tolist()
        (torch.Size([1, 3, 4, 4]), [-1.0])
    """
    from kornia.geometry.depth import depth_to_normals

    check_float_tensor(depth, "depth")
    if depth.ndim != 4 or depth.shape[1] != 1:
        raise ValueError(f"depth must have shape (B, 1, H, W), got {tuple(depth.shape)}")
    if camera_matrix.shape != (depth.shape[0], 3, 3):
        raise ValueError(f"camera_matrix must have shape ({depth.shape[0]}, 3, 3), "
                         f"got {tuple(camera_matrix.shape)}")
    n = -depth_to_normals(depth, camera_matrix.to(depth.dtype), normalize_points=normalize_points)
    if cam_to_light is None:
        return n
    if cam_to_light.ndim != 3 or cam_to_light.shape[1:] != (3, 3) \
            or cam_to_light.shape[0] not in (1, depth.shape[0]):
        raise ValueError(f"cam_to_light must have shape ({depth.shape[0]} or 1, 3, 3), "
                         f"got {tuple(cam_to_light.shape)}")
    B, _, H, W = n.shape
    R = cam_to_light.to(n.dtype)
    return torch.matmul(R, n.reshape(B, 3, H * W)).reshape(B, 3, H, W)


def _check_origin(camera_origin, batch: int | None = None) -> Tensor | None:
    """``camera_origin`` as a float64 tensor ``(3,)`` or ``(n, 3)`` (``n`` = 1 or ``batch``
    when given), else TypeError/ValueError."""
    if camera_origin is None:
        return None
    try:
        o = torch.as_tensor(camera_origin, dtype=torch.float64)
    except (TypeError, ValueError, RuntimeError):
        raise TypeError("camera_origin must be a (3,) or (B, 3) tensor or sequence of numbers, "
                        f"got {type(camera_origin).__name__} {camera_origin!r}") from None
    n = o.shape[0] if o.ndim == 2 else 1
    if not (o.shape == (3,) or (o.ndim == 2 and o.shape[1] == 3
                                and (batch is None or n in (1, batch)))):
        b = "B" if batch is None else f"B = {batch}"
        raise ValueError(f"camera_origin must have shape (3,) or (B, 3) ({b}, or 1), "
                         f"got {tuple(o.shape)}")
    return o


def _view_dirs(gbuffer: GBuffer, camera_origin) -> Tensor | None:
    if gbuffer.view is not None:
        return gbuffer.view
    if gbuffer.position is None or camera_origin is None:
        return None
    p = gbuffer.position
    o = _check_origin(camera_origin, p.shape[0])
    return o.to(dtype=p.dtype, device=p.device).reshape(-1, 3, 1, 1) - p
