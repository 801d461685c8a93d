"""Named map frames: how the renderers users meet lay out an environment map, and the
change into the library's frame (:ref:`conventions-map-frames`).

A frame names a world's up axis and its map layouts' direction rules. :func:`to_library`
takes a map in one to the library's frame (z up; lat-long ``φ = 2π(j + ½)/W`` from ``+x``
toward ``+y``; angular: ``+z`` at the centre, ``+y`` image up):

- ``torch_sh``: the library's, as stored.
- ``blender`` (z up; Poly Haven's maps): Cycles' equirectangular ``φ = π − 2πu``,
  ``u = (j + ½)/W``: the centre column faces +x, u runs the other way (the view from inside).
- ``mitsuba`` (y up): Mitsuba 3's ``envmap``, which is OpenEXR's ImfEnvmap:
  ``u = atan2(x, −z)/2π``, the centre column +z.
- ``threejs`` (y up): three.js's ``equirectUv``, ``u = atan2(z, x)/2π + ½``, the centre
  column +x; Unity's Skybox/Panoramic is the same (its left-handed z flipped).
- ``debevec`` (y up): Debevec's angular light probes, centre +z and image up +y.

Every lat-long change is an exact pixel permutation (:func:`torch_sh.io.latlong_to_library`);
a y-up file's up (+y) becomes the library's +z (:func:`torch_sh.io.frame_change`
``"y_up"``), so a G-buffer from a y-up renderer must be turned by the same rotation. An
angular probe in a y-up frame is resampled (bilinear) into a library angular probe.
``"auto"`` (the CLI's default) reads a frame the file names (:data:`FRAME_ATTRIBUTE`,
written by :func:`torch_sh.io.write_exr` for maps), else ``blender`` for lat-long maps
(Poly Haven's are made for Blender), ``debevec`` for angular probes and ``torch_sh`` for
cube maps.
"""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path
from typing import NamedTuple

import torch
from torch import Tensor

__all__ = ["MAP_FRAMES", "FRAME_ATTRIBUTE", "check_frame", "resolve_frame", "file_header",
           "to_library"]


class _Frame(NamedTuple):
    up: str                    # frame_change name: "z_up" or "y_up"
    latlong: object            # None: as stored; a Fraction: mirrored columns' offset; False: -
    angular: bool              # whether the frame defines angular probes


_FRAMES = {
    "torch_sh": _Frame("z_up", None, True),
    "blender": _Frame("z_up", Fraction(1, 2), False),
    "mitsuba": _Frame("y_up", Fraction(1, 4), False),
    "threejs": _Frame("y_up", Fraction(1, 2), False),
    "debevec": _Frame("y_up", False, True),
}
#: The frames :func:`to_library` knows; ``"auto"`` is also accepted where a file is read.
MAP_FRAMES = tuple(_FRAMES)
#: The EXR header attribute naming a map's frame (written by ``write_exr`` for maps).
FRAME_ATTRIBUTE = "torch_sh:frame"
_AUTO = {"latlong": "blender", "angular": "debevec", "cube": "torch_sh"}


def check_frame(frame: str, auto: bool = False) -> str:
    """``frame`` if it is one of :data:`MAP_FRAMES` (or ``"auto"`` where allowed), else a
    one-line ValueError naming the choices.

    Example:
        >>> check_frame("blender")
        'blender'
        >>> check_frame("Blender")
        Traceback (most recent call last):
        ...
        ValueError: frame must be one of ['torch_sh', 'blender', ..., 'debevec'], got 'Blender'
    """
    names = MAP_FRAMES + (("auto",) if auto else ())
    if not isinstance(frame, str) or frame not in names:
        raise ValueError(f"frame must be one of {list(names)}, got {frame!r}")
    return frame


def resolve_frame(frame: str, layout: str, header: dict | None = None) -> str:
    """The frame ``"auto"`` stands for: the one an EXR ``header`` names
    (:data:`FRAME_ATTRIBUTE`), else by layout (lat-long ``blender``, angular ``debevec``,
    cube ``torch_sh``); other names as given.

    Example: a map that names its frame keeps it; others get their layout's:
        >>> resolve_frame("auto", "latlong", {"torch_sh:frame": "torch_sh"})
        'torch_sh'
        >>> resolve_frame("auto", "latlong"), resolve_frame("auto", "angular")
        ('blender', 'debevec')
    """
    check_frame(frame, auto=True)
    if frame != "auto":
        return frame
    named = (header or {}).get(FRAME_ATTRIBUTE)
    if isinstance(named, bytes):
        named = named.decode(errors="replace")
    return named if named in _FRAMES else _AUTO[layout]


def file_header(path) -> dict | None:
    """An EXR file's header (None for other files): what :func:`resolve_frame` reads.

    Example: :func:`torch_sh.io.write_exr` names a map's frame:
        >>> from torch_sh.io import write_exr
        >>> write_exr("sky.exr", torch.ones(3, 4, 8), envmap="latlong")
        >>> file_header("sky.exr")["torch_sh:frame"]
        'torch_sh'
    """
    from .io import _EXR_MAGIC, MAX_PIXELS, _exr_header

    with open(path, "rb") as f:
        if f.read(4) != _EXR_MAGIC:
            return None
    return _exr_header(Path(path), MAX_PIXELS)[0]


def to_library(pixels: Tensor, layout: str, frame: str) -> Tensor:
    """A map ``(..., C, H, W)`` (cube ``(..., 6, C, S, S)``) in ``frame`` → the same map in
    the library's frame (module docstring). Lat-long: an exact permutation of pixels;
    angular in a y-up frame: bilinear resampling (the disk's outside stays 0).

    Example: Blender's centre column faces +x, the library's first and last columns:
        >>> env = torch.arange(8.0).reshape(1, 1, 8)           # (C, H, W)
        >>> to_library(env, "latlong", "blender")
        tensor([[[3., 2., 1., 0., 7., 6., 5., 4.]]])
    """
    from .io import frame_change, latlong_to_library

    spec = _FRAMES[check_frame(frame)]
    if not _defines(frame, layout):
        raise ValueError(f"the {frame} frame has no {layout} maps; the frames of "
                         f"{layout} maps: {[f for f in MAP_FRAMES if _defines(f, layout)]}")
    if frame == "torch_sh":
        return pixels
    if layout == "latlong":
        return latlong_to_library(pixels, "blender" if spec.latlong == Fraction(1, 2)
                                  else "openexr")
    from .environment import _sample_layout
    from .maps import angular_directions

    S = pixels.shape[-1]
    d, inside = angular_directions(S, dtype=torch.float64, device=pixels.device)
    d_file = d.reshape(-1, 3) @ frame_change(spec.up, device=pixels.device)  # Rᵀ d
    flat = pixels.reshape(-1, *pixels.shape[-3:])
    out = _sample_layout(flat, "angular", d_file.to(pixels.dtype))          # (B, N, C)
    out = out.transpose(1, 2).reshape(flat.shape) * inside.to(pixels.dtype)
    return out.reshape(pixels.shape)


def _defines(frame: str, layout: str) -> bool:
    spec = _FRAMES[frame]
    return frame == "torch_sh" or (layout == "latlong" and spec.latlong is not False) or (
        layout == "angular" and spec.angular)
