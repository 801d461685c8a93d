"""G-buffers in renderers' file formats, cameras, and datasets for dataset-scale jobs.

* :func:`read_gbuffer` reads a G-buffer from OpenEXR (single-part; single- or multi-layer
  channel names) or ``.pt`` into a :class:`~torch_sh.shading.GBuffer`, with the channel
  names of a preset (:data:`PRESETS`: ``"torch_sh"``, ``"blender"``) or an explicit mapping
  (:func:`parse_channels`). Where the file holds depth but no normals or views, a camera
  (:func:`read_camera`, :func:`camera_from_blender`) derives them
  (:func:`geometry_from_depth`).
* :class:`GBufferDataset` and :class:`EnvironmentDataset` read one file per item, lazily,
  for a :class:`torch.utils.data.DataLoader` (workers, ``DistributedSampler``);
  :func:`collate_gbuffers` batches G-buffers; :func:`pairs` and :func:`read_manifest` say
  which G-buffer is lit by which map.

Conventions
    World frame: the library's (right-handed, ``+z`` up). Blender's world is z-up and
    right-handed too, so its world-space ``Normal`` and ``Position`` passes are used as
    stored. Camera frame: OpenCV's (and kornia's): ``x`` right, ``y`` down, ``z`` forward;
    pixel ``(row i, column j)`` has its centre at ``(u, v) = (j, i)``, so a centred principal
    point is ``((W − 1)/2, (H − 1)/2)``. Blender's camera is ``x`` right, ``y`` up, ``−z``
    forward: ``cam_to_world_opencv = matrix_world @ diag(1, −1, −1, 1)``
    (:func:`camera_from_blender`). ``view`` points from the surface toward the eye.

Memory: nothing is cached across items; every ``__getitem__`` reads its file and returns
CPU tensors. ``pin_memory`` is left to the caller (``DataLoader``'s default, off): pinned
host memory is a scarce, page-locked resource that only pays for asynchronous copies to a
GPU, which a CPU job never makes.
"""

from __future__ import annotations

import csv
import glob as _glob
import json
import math
import warnings
from dataclasses import fields
from pathlib import Path
from typing import NamedTuple

import torch
from torch import Tensor
from torch.nn import functional as F

from ._checks import check_choice, check_float_tensor
from .io import _existing_file, load_envmap, read_exr
from .shading.gbuffer import GBuffer, normals_from_depth

__all__ = ["PRESETS", "FIELDS", "parse_channels", "read_gbuffer", "Camera", "read_camera",
           "camera_from_blender", "geometry_from_depth", "GBufferDataset", "collate_gbuffers",
           "EnvironmentDataset", "pairs", "read_manifest", "FAR_DEPTH"]

#: Fields a file may hold: the :class:`GBuffer` fields plus ``depth`` (used with a camera).
FIELDS = ("normal", "albedo", "mask", "specular", "roughness", "view", "position", "tangent",
          "material", "depth")
_N_CHANNELS = {"normal": (3,), "view": (3,), "position": (3,), "tangent": (3, 4), "mask": (1,),
               "roughness": (1,), "material": (1,), "depth": (1,)}

#: Channel names per field; each field lists alternatives tried in order. Every field is
#: optional except ``normal`` (which a camera and depth can replace). ``"blender"`` names
#: are matched as suffixes after any view-layer prefix (``ViewLayer.Normal.X``,
#: ``MyLayer.Normal.X``, or ``Normal.X`` from a compositor File Output node, whose float
#: sockets are written as ``.V``).
PRESETS = {
    "torch_sh": {
        "normal": [("N.x", "N.y", "N.z")],
        "albedo": [("albedo.R", "albedo.G", "albedo.B")],
        "specular": [("specular.R", "specular.G", "specular.B")],
        "view": [("V.x", "V.y", "V.z")],
        "roughness": [("roughness",)],
        "material": [("material",)],
        "depth": [("Z",)],
    },
    "blender": {  # Cycles / EEVEE pass names (world-space Normal and Position passes)
        "normal": [("Normal.X", "Normal.Y", "Normal.Z")],
        "albedo": [("DiffCol.R", "DiffCol.G", "DiffCol.B")],
        "specular": [("GlossCol.R", "GlossCol.G", "GlossCol.B")],
        "material": [("IndexMA.X",), ("IndexMA.V",)],
        "depth": [("Depth.Z",), ("Depth.V",)],
        "position": [("Position.X", "Position.Y", "Position.Z")],
        "mask": [("Combined.A",), ("Image.A",)],
        "roughness": [("Roughness.X",), ("Roughness.V",)],  # a Value AOV named "Roughness"
    },
}
_SUFFIX_PRESETS = ("blender",)

#: Depths at or beyond this are background (Cycles writes 1e10 where no surface is hit).
FAR_DEPTH = 1e9


# ----------------------------------------------------------------------------- channels
def _check_mapping(mapping: dict, what: str) -> dict:
    out = {}
    for field, names in mapping.items():
        if field not in FIELDS:
            raise ValueError(f"{what}: unknown field {field!r}; fields are {list(FIELDS)}")
        if isinstance(names, str):
            names = names.split(",")
        names = tuple(names)
        if not names or not all(isinstance(n, str) and n.strip() == n and n for n in names):
            raise ValueError(f"{what}: field {field!r} needs a list of non-empty channel "
                             f"names, got {names!r}")
        if field in _N_CHANNELS and len(names) not in _N_CHANNELS[field]:
            raise ValueError(f"{what}: field {field!r} takes {_N_CHANNELS[field]} channel(s), "
                             f"got {len(names)}: {list(names)}")
        out[field] = list(names)
    return out


def parse_channels(text: str) -> dict:
    """``"normal=N.X,N.Y,N.Z albedo=C.R,C.G,C.B"`` → ``{"normal": ["N.X", ...], ...}``.

    Entries ``FIELD=CHANNEL,CHANNEL,...`` are separated by spaces, or by ``;`` where the
    text holds one (for channel names with spaces: ``"normal=Denoising Normal.X,..."``).
    Fields: :data:`FIELDS`; ``normal``, ``view``, ``position`` take 3 channels, ``tangent``
    3 or 4, ``mask``, ``roughness``, ``material``, ``depth`` 1. Raises ValueError naming
    the bad entry.

    Example:
        >>> parse_channels("normal=N.X,N.Y,N.Z albedo=C.R,C.G,C.B")
        {'normal': ['N.X', 'N.Y', 'N.Z'], 'albedo': ['C.R', 'C.G', 'C.B']}
    """
    if not isinstance(text, str):
        raise TypeError(f"channels text must be a str, got {type(text).__name__}")
    entries = [e.strip() for e in (text.split(";") if ";" in text else text.split())]
    entries = [e for e in entries if e]
    if not entries:
        raise ValueError("channels mapping is empty; expected e.g. "
                         "'normal=Normal.X,Normal.Y,Normal.Z albedo=DiffCol.R,DiffCol.G,DiffCol.B'")
    mapping = {}
    for e in entries:
        field, eq, names = e.partition("=")
        if not eq or not field or not names:
            raise ValueError(f"channels entry {e!r} is not FIELD=CHANNEL,CHANNEL,... "
                             f"(fields: {list(FIELDS)})")
        if field in mapping:
            raise ValueError(f"channels mapping names field {field!r} twice")
        mapping[field] = [n.strip() for n in names.split(",")]
    return _check_mapping(mapping, f"channels {text!r}")


class _Spec(NamedTuple):
    fields: dict      # field -> list of alternative channel-name tuples
    explicit: bool    # every field required, names exact
    suffix: bool      # names match after a view-layer prefix
    layer: str | None  # that prefix, if fixed ("blender:ViewLayer")


def _spec(channels) -> _Spec:
    if isinstance(channels, dict):
        m = _check_mapping(channels, "channels")
        return _Spec({k: [tuple(v)] for k, v in m.items()}, True, False, None)
    if not isinstance(channels, str):
        raise TypeError(f"channels must be a preset name, a mapping string or a dict, "
                        f"got {type(channels).__name__}")
    if "=" in channels:
        return _Spec({k: [tuple(v)] for k, v in parse_channels(channels).items()},
                     True, False, None)
    name, _, layer = channels.partition(":")
    if name not in PRESETS or (layer and name not in _SUFFIX_PRESETS):
        raise ValueError(f"channels must be a preset {list(PRESETS)} ('blender:LAYER' picks "
                         f"a view layer) or a mapping 'FIELD=CH,CH,...', got {channels!r}")
    return _Spec(PRESETS[name], False, name in _SUFFIX_PRESETS, layer or None)


def _find(names: list, alt: tuple, spec: _Spec, field: str, path) -> tuple | None:
    """The file's channels for one alternative, or None; error if several layers match."""
    if not spec.suffix:
        return alt if all(c in names for c in alt) else None
    layers = None
    for c in alt:
        pre = {n[: len(n) - len(c) - 1] if n != c else "" for n in names
               if n == c or n.endswith("." + c)}
        layers = pre if layers is None else layers & pre
    if spec.layer is not None:
        layers &= {spec.layer}
    if not layers:
        return None
    if len(layers) > 1:
        raise ValueError(f"{path}: channels {list(alt)} for {field!r} appear under several "
                         f"view layers {sorted(layers)}; pick one with channels='blender:LAYER' "
                         f"or an explicit mapping")
    (pre,) = layers
    return tuple(f"{pre}.{c}" if pre else c for c in alt)


# ----------------------------------------------------------------------------- cameras
class Camera(NamedTuple):
    """A pinhole camera: intrinsics ``K`` ``(3, 3)`` and ``cam_to_world`` ``(4, 4)``, both
    float64, OpenCV camera axes (x right, y down, z forward); ``depth`` ``"z"`` (planar,
    along the optical axis, as Blender's Depth pass) or ``"distance"`` (along the ray);
    optional ``size`` ``(H, W)`` the intrinsics belong to.

    Example (what :func:`read_camera` returns):
        >>> cam = read_camera({"fx": 2.0, "fy": 2.0, "cx": 1.5, "cy": 1.5,
        ...                    "R": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "t": [0, 0, 0]})
        >>> cam.K
        tensor([[2.0000, 0.0000, 1.5000],
                [0.0000, 2.0000, 1.5000],
                [0.0000, 0.0000, 1.0000]], dtype=torch.float64)
        >>> cam.depth, cam.size
        ('z', None)
    """

    K: Tensor
    cam_to_world: Tensor
    depth: str = "z"
    size: tuple | None = None


_CAMERA_BYTES = 1 << 20  # a camera JSON is a few hundred bytes
_CAMERA_KEYS = ("fx", "fy", "cx", "cy", "cam_to_world", "R", "t", "depth", "width", "height")


def _first_line_of(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


def _number(v, key: str) -> float:
    """A camera number: an int or float (not a bool or str), as a float."""
    if isinstance(v, (bool, str)):
        raise ValueError(f"{key} must be a number, got {v!r}")
    try:
        return float(v)
    except OverflowError:
        raise ValueError(f"{key} is out of the float range") from None


def _size(v, key: str) -> int:
    """A camera image size: an integer in ``[1, 2**31 - 1]`` (JSON may write it ``64.0``)."""
    ok = isinstance(v, int) or (isinstance(v, float) and v.is_integer())
    if isinstance(v, bool) or not ok or not 1 <= v <= 2 ** 31 - 1:
        shown = repr(v) if not isinstance(v, int) or abs(v) < 10 ** 20 else "a huge integer"
        raise ValueError(f"{key} must be an integer in [1, 2**31 - 1], got {shown}")
    return int(v)


def read_camera(camera) -> Camera:
    """A :class:`Camera` from a dict, a JSON file holding one, or a :class:`Camera`.

    Keys: ``fx, fy, cx, cy`` (pixels; centre of pixel ``(i, j)`` at ``(u, v) = (j, i)``);
    the pose, camera-to-world with OpenCV axes, either ``cam_to_world`` (4 x 4 nested
    list) or ``R`` (3 x 3) and ``t`` (3): ``x_world = R @ x_cam + t``, so ``t`` is the
    camera centre (this is *not* OpenCV's world-to-camera ``[R|t]``); optional ``depth``
    (``"z"`` default, or ``"distance"``) and ``width``, ``height`` (checked against the
    depth map). Raises ValueError naming what is missing or wrong.

    Example: a camera at (0, 0, 5) with OpenCV axes; a key missing is named:
        >>> cam = read_camera({"fx": 100, "fy": 100, "cx": 31.5, "cy": 23.5, "t": [0, 0, 5],
        ...                    "R": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "width": 64, "height": 48})
        >>> cam.cam_to_world[:3, 3].tolist(), cam.size
        ([0.0, 0.0, 5.0], (48, 64))
        >>> read_camera({"fx": 100, "fy": 100, "cx": 31.5})
        Traceback (most recent call last):
        ...
        ValueError: camera: missing ['cy']; a camera has keys ...
    """
    if isinstance(camera, Camera):
        return camera
    what = "camera"
    if isinstance(camera, (str, Path)):
        what = str(camera)
        try:
            f = _existing_file(camera)  # not a FIFO or device: /dev/zero never ends
        except FileNotFoundError:
            raise FileNotFoundError(f"{what}: no such camera file") from None
        if f.stat().st_size > _CAMERA_BYTES:
            raise ValueError(f"{what}: {f.stat().st_size} bytes, more than a camera JSON "
                             f"holds ({_CAMERA_BYTES} at most)")
        try:
            camera = json.loads(f.read_bytes().decode("utf-8-sig"))
        except UnicodeDecodeError:
            raise ValueError(f"{what}: not a JSON camera (not UTF-8 text)") from None
        except RecursionError:
            raise ValueError(f"{what}: not a JSON camera (nested too deeply)") from None
        except json.JSONDecodeError as e:  # says where, not what, the text is
            raise ValueError(f"{what}: not a JSON camera ({e})") from None
        except ValueError:  # Python's cap on the digits of an int
            raise ValueError(f"{what}: not a JSON camera (a number with thousands of "
                             f"digits)") from None
    if not isinstance(camera, dict):
        raise TypeError(f"{what}: a camera must be a dict, a JSON file path or a Camera, "
                        f"got {type(camera).__name__}")
    unknown = sorted(set(camera) - set(_CAMERA_KEYS))
    missing = [k for k in ("fx", "fy", "cx", "cy") if k not in camera]
    if ("width" in camera) != ("height" in camera):
        missing.append("height" if "width" in camera else "width")
    if unknown or missing:
        problems = ([f"missing {missing}"] if missing else []) + \
            ([f"unknown keys {unknown}"] if unknown else [])
        raise ValueError(f"{what}: {' and '.join(problems)}; a camera has keys "
                         f"{list(_CAMERA_KEYS)} (fx, fy, cx, cy and a pose required)")
    f64 = dict(dtype=torch.float64)
    try:
        fx, fy, cx, cy = (_number(camera[k], k) for k in ("fx", "fy", "cx", "cy"))
        if "cam_to_world" in camera and ("R" in camera or "t" in camera):
            raise ValueError("give either cam_to_world or R and t, not both")
        if "cam_to_world" in camera:
            M = torch.tensor(camera["cam_to_world"], **f64)
            if M.shape != (4, 4) or not torch.equal(M[3], torch.tensor([0., 0, 0, 1], **f64)):
                raise ValueError(f"cam_to_world must be 4 x 4 with last row 0 0 0 1, "
                                 f"got {M.tolist()}")
        elif "R" in camera and "t" in camera:
            R, t = torch.tensor(camera["R"], **f64), torch.tensor(camera["t"], **f64)
            if R.shape != (3, 3) or t.shape != (3,):
                raise ValueError(f"R must be 3 x 3 and t 3 numbers, got shapes "
                                 f"{tuple(R.shape)} and {tuple(t.shape)}")
            M = torch.eye(4, **f64)
            M[:3, :3], M[:3, 3] = R, t
        else:
            raise ValueError("the pose is missing: give cam_to_world (4 x 4) or R (3 x 3) "
                             "and t (3)")
        if not bool(torch.isfinite(M).all()):
            raise ValueError(f"the pose must be finite, got cam_to_world {M.tolist()}")
        size = (_size(camera["height"], "height"), _size(camera["width"], "width")) \
            if "width" in camera else None
    except (TypeError, ValueError, OverflowError) as e:
        raise ValueError(f"{what}: {_first_line_of(e)}") from None
    R = M[:3, :3]
    if not (torch.allclose(R @ R.T, torch.eye(3, **f64), atol=1e-4)
            and abs(float(torch.linalg.det(R)) - 1) < 1e-4):
        raise ValueError(f"{what}: the camera-to-world rotation is not a rotation "
                         f"(orthonormal, det +1): {R.tolist()}")
    if not (fx > 0 and fy > 0 and all(map(math.isfinite, (fx, fy, cx, cy)))):
        raise ValueError(f"{what}: fx, fy must be > 0 and cx, cy finite, got "
                         f"{(fx, fy, cx, cy)}")
    depth = camera.get("depth", "z")
    if depth not in ("z", "distance"):
        raise ValueError(f"{what}: depth must be 'z' or 'distance', got {depth!r}")
    K = torch.tensor([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], **f64)
    return Camera(K, M, depth, size)


def camera_from_blender(matrix_world, lens: float, sensor_width: float, width: int,
                        height: int, *, sensor_height: float | None = None,
                        sensor_fit: str = "AUTO", shift_x: float = 0.0,
                        shift_y: float = 0.0) -> dict:
    """A camera dict (:func:`read_camera`'s keys) from a Blender perspective camera.

    Args: ``matrix_world`` 4 x 4 (``camera_object.matrix_world``, Blender camera axes x
    right, y up, −z forward), ``lens`` and ``sensor_width`` / ``sensor_height`` in mm,
    the render ``width`` x ``height`` in pixels (after the resolution percentage; square
    pixels), ``sensor_fit`` ``"AUTO"`` (``sensor_width`` spans the larger side),
    ``"HORIZONTAL"`` or ``"VERTICAL"`` (``sensor_height`` spans H), ``shift_x/y`` in units
    of the fitted side. Returns OpenCV axes: ``cam_to_world = matrix_world @
    diag(1, −1, −1, 1)``; ``depth="z"`` (Blender's Depth pass is planar).

    Example: a 50 mm lens on a 36 mm sensor at 640 × 480 is ``f = 50/36 · 640 = 888.89``
    pixels, centred at ``((W − 1)/2, (H − 1)/2)``; Blender's y and z axes flip:

        >>> c = camera_from_blender(torch.eye(4), lens=50.0, sensor_width=36.0, width=640,
        ...                         height=480)
        >>> round(c["fx"], 2), c["cx"], c["cy"], torch.tensor(c["cam_to_world"]).diag().tolist()
        (888.89, 319.5, 239.5, [1.0, -1.0, -1.0, 1.0])
    """
    check_choice(sensor_fit, ("AUTO", "HORIZONTAL", "VERTICAL"), "sensor_fit")
    if sensor_fit == "AUTO":
        sensor_fit = "HORIZONTAL" if width >= height else "VERTICAL"
        sensor, side = sensor_width, max(width, height)
    elif sensor_fit == "HORIZONTAL":
        sensor, side = sensor_width, width
    else:
        if sensor_height is None:
            raise ValueError("sensor_fit='VERTICAL' needs sensor_height")
        sensor, side = sensor_height, height
    f = lens / sensor * side
    M = torch.as_tensor(matrix_world, dtype=torch.float64) @ torch.diag(
        torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=torch.float64))
    return {"fx": f, "fy": f, "cx": (width - 1) / 2 - shift_x * side,
            "cy": (height - 1) / 2 + shift_y * side, "cam_to_world": M.tolist(),
            "depth": "z", "width": int(width), "height": int(height)}


def geometry_from_depth(depth: Tensor, camera) -> dict:
    """World-space ``normal``, ``position``, ``view`` ``(B, 3, H, W)`` and ``mask``
    ``(B, 1, H, W)`` from ``depth`` ``(B, 1, H, W)`` and one camera (:func:`read_camera`).

    Back-projection through kornia (:func:`kornia.geometry.depth.depth_to_3d_v2`, OpenCV
    axes; ``camera.depth == "distance"`` reads depth along the ray), then
    ``position = R x_cam + t``; ``normal`` from :func:`~torch_sh.shading.normals_from_depth`
    (Sobel tangents, outward, rotated by ``R``); ``view = normalize(t − position)``.
    ``valid`` ``(B, 1, H, W)``: the pixel's depth is finite and in ``(0, FAR_DEPTH)``
    (``position`` and ``view`` are zero elsewhere); ``mask``: valid over the pixel's 3 x 3
    Sobel stencil (``normal`` is zero elsewhere). Differentiable w.r.t. ``depth``.

    Example: a wall at depth 2 in front of a camera at the origin looking along +z: its
    normal faces the camera, ``(0, 0, −1)``, and a pixel left of and above the centre sees
    ``(−0.5, −0.5, 2)``:

        >>> cam = {"fx": 2.0, "fy": 2.0, "cx": 1.5, "cy": 1.5, "t": [0, 0, 0],
        ...        "R": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}
        >>> g = geometry_from_depth(torch.full((1, 1, 4, 4), 2.0, dtype=torch.float64), cam)
        >>> sorted(g), g["normal"][0, :, 1, 1].tolist(), g["position"][0, :, 1, 1].tolist()
        (['mask', 'normal', 'position', 'valid', 'view'], [0.0, 0.0, -1.0], [-0.5, -0.5, 2.0])
    """
    from kornia.geometry.depth import depth_to_3d_v2

    cam = read_camera(camera)
    check_float_tensor(depth, "depth")
    if depth.ndim != 4 or depth.shape[1] != 1:
        raise ValueError(f"depth must have shape (B, 1, H, W), got {tuple(depth.shape)}")
    B, _, H, W = depth.shape
    if cam.size is not None and cam.size != (H, W):
        raise ValueError(f"the camera is for {cam.size[1]} x {cam.size[0]} images, the depth "
                         f"map is {W} x {H}")
    valid = torch.isfinite(depth) & (depth > 0) & (depth < FAR_DEPTH)
    mask = -F.max_pool2d(-valid.to(depth.dtype), 3, stride=1, padding=1) > 0.5
    d = torch.where(valid, depth, torch.ones_like(depth))
    K = cam.K.to(depth)[None].expand(B, 3, 3)
    R, t = cam.cam_to_world[:3, :3].to(depth), cam.cam_to_world[:3, 3].to(depth)
    distance = cam.depth == "distance"
    p_cam = depth_to_3d_v2(d[:, 0], K, normalize_points=distance)  # (B, H, W, 3)
    position = (p_cam @ R.T + t).permute(0, 3, 1, 2)
    normal = normals_from_depth(d, K, R[None], normalize_points=distance)
    view = F.normalize(t.reshape(1, 3, 1, 1) - position, dim=1)
    zero = torch.zeros((), dtype=depth.dtype, device=depth.device)
    return {"normal": torch.where(mask, normal, zero),
            "position": torch.where(valid, position, zero),
            "view": torch.where(valid, view, zero), "mask": mask, "valid": valid}


# ----------------------------------------------------------------------------- reading
def _material_ids(t: Tensor, path) -> Tensor:
    if not t.is_floating_point():
        return t.long()
    r = torch.round(t)
    if not bool(torch.isfinite(t).all()) or float((t - r).abs().max()) > 1e-3:
        raise ValueError(f"{path}: material ids must be integers, got values such as "
                         f"{t[(t - r).abs() > 1e-3][:3].tolist()} (a filtered ID pass?)")
    return r.long()


def _zero_nonfinite_outside(data: dict, p) -> None:
    """Non-finite values of the float fields (``inf`` or NaN where a renderer hit nothing):
    set to 0 outside the mask, where nothing reads them; inside it, a ValueError naming
    the field and the first such pixel."""
    mask = data.get("mask")
    for k, v in data.items():
        if k == "mask" or not v.is_floating_point():
            continue
        bad = ~torch.isfinite(v)
        if not bool(bad.any()) or (mask is not None and (v.shape[0], *v.shape[2:]) != (
                mask.shape[0], *mask.shape[2:])):
            continue  # (sizes that differ: GBuffer's error, which names them)
        inside = bad.any(1, keepdim=True) if mask is None else bad.any(1, keepdim=True) & mask
        if bool(inside.any()):
            b, _, i, j = inside.nonzero()[0].tolist()
            raise ValueError(f"{p}: {k} is not finite (NaN or inf) at {int(inside.sum())} "
                             f"covered pixel(s), the first at row {i}, column {j}"
                             f"{f' of item {b}' if v.shape[0] > 1 else ''}; fix the file or "
                             f"leave those pixels out of the mask (a zero normal, or a mask "
                             f"or alpha channel of 0 there)")
        data[k] = torch.where(bad, torch.zeros((), dtype=v.dtype), v)


def _read_pt(p: Path) -> dict:
    try:
        data = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # UnpicklingError, RuntimeError (not a zip), EOFError, ...
        raise ValueError(f"{p}: not a readable .pt file of tensors ({type(e).__name__})"
                         ) from None
    if not isinstance(data, dict):
        raise ValueError(f"{p}: expected a dict of tensors, got {type(data).__name__}")
    unknown = sorted(set(data) - set(FIELDS))
    if unknown:
        raise ValueError(f"{p}: unknown keys {unknown}; a G-buffer .pt holds {list(FIELDS)}")
    out = {}
    for k, v in data.items():
        if not isinstance(v, Tensor) or v.ndim not in (3, 4):
            raise ValueError(f"{p}: {k!r} must be a (C, H, W) or (B, C, H, W) tensor, got "
                             f"{tuple(v.shape) if isinstance(v, Tensor) else type(v).__name__}")
        out[k] = v[None] if v.ndim == 3 else v
    return out


def _read_exr_fields(p: Path, spec: _Spec) -> tuple[dict, dict]:
    img = read_exr(p, allow_nonfinite=True)  # judged per field, against the mask
    idx = {n: i for i, n in enumerate(img.channels)}
    out, missing = {}, {}
    for field, alts in spec.fields.items():
        found = next((f for f in (_find(img.channels, a, spec, field, p) for a in alts)
                      if f is not None), None)
        if found is None:
            missing[field] = alts
        else:
            out[field] = img.pixels[[idx[c] for c in found]][None]
    if spec.explicit and missing:
        lack = {f: [c for c in a[0] if c not in idx] for f, a in missing.items()}
        raise ValueError(f"{p}: missing channels {lack}; the file has {img.channels}")
    return out, {"channels": img.channels, "missing": missing}


def read_gbuffer(path, channels="torch_sh", camera=None) -> GBuffer:
    """Read a G-buffer from an OpenEXR or ``.pt`` file.

    Args:
        path: ``.pt`` (else read as OpenEXR: the first part, any channel names).
        channels: EXR channel names — a preset of :data:`PRESETS` (``"torch_sh"``: ``N.x
            N.y N.z``, ``albedo.R/G/B``, ``specular.R/G/B``, ``V.x/y/z``, ``roughness``,
            ``material``, ``Z``; ``"blender"``: Cycles pass names under any view-layer
            prefix, ``"blender:LAYER"`` for one layer), a mapping string
            (:func:`parse_channels`) or a dict ``{field: [channel, ...]}`` (every field in
            it required). Ignored for ``.pt``.
        camera: None, or a camera (:func:`read_camera`): with a ``depth`` field it
            derives ``normal`` (if absent), ``position`` (if absent) and ``view`` (if
            absent) by :func:`geometry_from_depth`; with a ``position`` field and no depth
            it derives ``view`` only.

    ``.pt`` files hold a dict of tensors ``(C, H, W)`` or ``(B, C, H, W)`` keyed by
    :data:`FIELDS`: ``normal``, ``view``, ``position`` 3 channels, world (lighting) frame,
    ``view`` toward the eye; ``albedo``, ``specular`` linear reflectance; ``roughness`` 1
    channel; ``mask`` 1 channel (bool, or > 0 is True); ``material`` 1 channel integer
    ids; ``depth`` 1 channel in scene units, of the camera's kind. Dtypes are kept (EXR:
    float32).

    Semantics: ``mask`` (EXR) is where the file's normal is non-zero and its mask/alpha
    channel, if any, is > 0 (an opaque film's alpha is 1 on the background too); ``.pt``:
    its ``mask`` as given, else normal ≠ 0. Where geometry is derived from depth the mask
    is and-ed with :func:`geometry_from_depth`'s (its ``mask`` for derived normals, its
    ``valid`` for the file's). ``material`` becomes int64
    ``(B, 1, H, W)`` (float ids must be integers: UINT EXR channels pass through float32,
    exact below 2²⁴). Absent fields stay None ("effect absent"; no albedo is filled in).

    Raises FileNotFoundError, or ValueError naming the file: missing channels (with the
    file's channel list), an ambiguous view layer, bad shapes.

    Example: a ``.pt`` G-buffer of one ``(C, H, W)`` frame gets its batch dim, and its mask
    is where the normal is non-zero (the left column here has none):

        >>> n = torch.zeros(3, 4, 6)
        >>> n[2, :, 1:] = 1
        >>> torch.save({"normal": n, "albedo": torch.full((3, 4, 6), 0.5)}, "frame.pt")
        >>> gb = read_gbuffer("frame.pt")
        >>> gb.normal.shape, int(gb.mask.sum()), gb.specular
        (torch.Size([1, 3, 4, 6]), 20, None)
    """
    p = _existing_file(path)
    spec = _spec(channels)
    cam = None if camera is None else read_camera(camera)
    if p.suffix == ".pt":
        data, info = _read_pt(p), None
    else:
        data, info = _read_exr_fields(p, spec)
    if "mask" in data:
        data["mask"] = data["mask"].bool() if data["mask"].dtype == torch.bool \
            else data["mask"] > 0
    unshaded = None  # pixels a NaN/inf normal leaves out of the mask (rendered black)
    if "normal" in data and (info is not None or "mask" not in data):
        unshaded = ~torch.isfinite(data["normal"]).all(1, keepdim=True)
        if "mask" in data:
            unshaded = unshaded & data["mask"]
        covered = data["normal"].abs().sum(1, keepdim=True) > 0  # an alpha of 1 everywhere
        data["mask"] = covered & data["mask"] if "mask" in data else covered
    if cam is not None and "depth" in data:
        geo = geometry_from_depth(check_float_tensor(data["depth"], f"{p}: depth"), cam)
        inside = geo["valid"] if "normal" in data else geo["mask"]
        for k in ("normal", "position", "view"):
            data.setdefault(k, geo[k])
        data["mask"] = inside & data["mask"] if "mask" in data else inside
        unshaded = None if unshaded is None else unshaded & inside
    elif cam is not None and "position" in data and "view" not in data:
        t = cam.cam_to_world[:3, 3].to(data["position"]).reshape(1, 3, 1, 1)
        data["view"] = F.normalize(t - data["position"], dim=1)
    if unshaded is not None and bool(unshaded.any()):
        warnings.warn(f"{p}: {int(unshaded.sum())} pixel(s) with NaN or inf normals, left "
                      f"unshaded (black); a mask or alpha of 0 there says they are background",
                      RuntimeWarning, stacklevel=2)
    if "normal" not in data:
        if info is None:
            raise ValueError(f"{p}: no 'normal' (nor 'depth' with a camera); keys {list(data)}")
        names, alts = info["channels"], info["missing"].get("normal", [])

        def there(c):  # a channel of the file, under any view layer where the spec allows
            return c in names or (spec.suffix and any(n.endswith("." + c) for n in names))

        for a in alts:  # some channels of an alternative are there: name the others
            have = [c for c in a if there(c)]
            if have:
                raise ValueError(f"{p}: normal channel(s) {[c for c in a if c not in have]} "
                                 f"missing ({have} found); the file has {names}")
        tried = " or ".join(str(list(a)) for a in alts)
        how = f"normal channels {tried}" if tried else "no normal channels in the mapping"
        if "depth" in data:  # depth without a camera: the camera is what lacks
            found = next(f for f in (_find(names, a, spec, "depth", p)
                                     for a in spec.fields["depth"]) if f is not None)
            raise ValueError(f"{p}: no {how}, and its depth {list(found)} needs a camera "
                             f"to derive them (camera=, or --camera JSON)")
        depth = " or ".join(str(list(a)) for a in spec.fields.get("depth", []))
        raise ValueError(f"{p}: missing {how}; the file has {names}. Without "
                         f"normals, give depth {depth or 'channels'} and a camera")
    data.pop("depth", None)  # geometry_from_depth took its non-finite values as background
    _zero_nonfinite_outside(data, p)
    if "material" in data:
        data["material"] = _material_ids(data["material"], p)
    try:
        return GBuffer(**data)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{p}: {e}") from None


# ----------------------------------------------------------------------------- datasets
def _paths(source, patterns: tuple, what: str) -> list:
    if isinstance(source, (str, Path)):
        s = str(source)
        if Path(s).is_dir():
            paths = sorted(str(q) for q in Path(s).iterdir() if q.suffix.lower() in patterns)
        elif any(ch in s for ch in "*?["):
            paths = sorted(_glob.glob(s))
        else:
            paths = [s]
    else:
        paths = [str(q) for q in source]
    for q in paths:
        if not Path(q).is_file():
            raise FileNotFoundError(f"{what}: {q}: no such file")
    if not paths:
        raise ValueError(f"{what}: no files in {source!s} (looked for {list(patterns)})")
    return paths


class GBufferDataset(torch.utils.data.Dataset):
    """G-buffer files as a map-style dataset, one file per item, read in ``__getitem__``.

    Args: ``source`` a folder (its ``*.exr`` and ``*.pt``, sorted), a glob pattern (sorted
    matches) or a list of paths; ``channels`` and ``camera`` as in :func:`read_gbuffer`;
    ``camera`` may also be a callable ``path -> camera`` (e.g. a JSON file beside each
    frame; define it at module level so worker processes can pickle it).

    Items: ``{"name": stem, "path": str, "gbuffer": {field: tensor (B, C, H, W)}}`` with
    only the fields present. Batch them with ``collate_fn=collate_gbuffers``; build the
    shading input with ``GBuffer(**batch["gbuffer"])``.

    Example: two frames in a folder, batched by a DataLoader into one ``(2, C, H, W)``
    G-buffer:

        >>> import os
        >>> from torch.utils.data import DataLoader
        >>> os.makedirs("frames", exist_ok=True)
        >>> for k in range(2):
        ...     torch.save({"normal": torch.ones(3, 4, 6), "albedo": torch.ones(3, 4, 6)},
        ...                f"frames/f{k}.pt")
        >>> ds = GBufferDataset("frames")
        >>> batch = next(iter(DataLoader(ds, batch_size=2, collate_fn=collate_gbuffers)))
        >>> len(ds), batch["name"], GBuffer(**batch["gbuffer"]).normal.shape
        (2, ['f0', 'f1'], torch.Size([2, 3, 4, 6]))
    """

    def __init__(self, source, channels="torch_sh", camera=None):
        self.paths = _paths(source, (".exr", ".pt"), "GBufferDataset")
        _spec(channels)  # fail here, not in a worker
        self.channels, self.camera = channels, camera

    def __len__(self) -> int:
        return len(self.paths)

    def __getitem__(self, i: int) -> dict:
        path = self.paths[i]
        cam = self.camera(path) if callable(self.camera) else self.camera
        gb = read_gbuffer(path, self.channels, cam)
        return {"name": Path(path).stem, "path": path,
                "gbuffer": {f.name: getattr(gb, f.name) for f in fields(gb)
                            if getattr(gb, f.name) is not None}}


def collate_gbuffers(items: list) -> dict:
    """Batch :class:`GBufferDataset` items: ``{"name": [...], "path": [...], "gbuffer":
    {field: cat over dim 0}}`` (each item's own batch B is kept, so a batch of N single
    G-buffers is ``(N, C, H, W)``). Items must share their fields, sizes and dtypes;
    otherwise ValueError names the first item that differs.

    Example (items as :class:`GBufferDataset` returns them):
        >>> item = {"name": "a", "path": "a.pt", "gbuffer": {"normal": torch.ones(1, 3, 4, 6)}}
        >>> batch = collate_gbuffers([item, {**item, "name": "b", "path": "b.pt"}])
        >>> batch["name"], batch["gbuffer"]["normal"].shape
        (['a', 'b'], torch.Size([2, 3, 4, 6]))
    """
    first = items[0]["gbuffer"]
    ref = ({k: (v.shape[1:], v.dtype) for k, v in first.items()}, items[0]["path"])
    for it in items[1:]:
        got = {k: (v.shape[1:], v.dtype) for k, v in it["gbuffer"].items()}
        if got != ref[0]:
            raise ValueError(f"cannot batch {it['path']} with {ref[1]}: fields (C, H, W, dtype) "
                             f"{got} vs {ref[0]}; batch only equal sizes (batch_size=1 or "
                             "group files by size)")
    return {"name": [it["name"] for it in items], "path": [it["path"] for it in items],
            "gbuffer": {k: torch.cat([it["gbuffer"][k] for it in items]) for k in first}}


def _split_layout(spec: str, layout):
    head, sep, tail = str(spec).rpartition(":")
    if sep and tail in ("latlong", "angular", "cube"):
        return head, tail
    return str(spec), layout


class EnvironmentDataset(torch.utils.data.Dataset):
    """Environment maps as a map-style dataset: ``{"name": stem, "path": str, "image":
    tensor, "layout": str}`` per item, read by :func:`torch_sh.io.load_envmap` in
    ``__getitem__`` (shapes as it returns them: ``(3, H, W)``, cube ``(6, 3, S, S)``).

    ``source``: a folder (its ``*.exr`` and ``*.hdr``, sorted), a glob, or a list of paths,
    each optionally suffixed with its layout (``"probe.hdr:angular"``, overriding
    ``layout``); ``convention`` is passed to ``load_envmap``. Maps differ in size, so
    load with ``batch_size=None``. Build ``Environment(item["image"], item["layout"])`` in
    the main process: its SH projections and prefiltered chains are caches on the object,
    computed once per map (on the device the shading runs on) and reused for every
    G-buffer; built in a worker they would be computed there and thrown away.

    Example: a lat-long map (told by its 2:1 shape) and a probe marked ``:angular``:
        >>> import os
        >>> from torch_sh.io import write_exr
        >>> os.makedirs("maps", exist_ok=True)
        >>> write_exr("maps/sky.exr", torch.ones(3, 4, 8))
        >>> write_exr("maps/probe.exr", torch.ones(3, 8, 8))
        >>> ds = EnvironmentDataset(["maps/sky.exr", "maps/probe.exr:angular"])
        >>> [(item["name"], item["layout"], tuple(item["image"].shape)) for item in ds]
        [('sky', 'latlong', (3, 4, 8)), ('probe', 'angular', (3, 8, 8))]
    """

    def __init__(self, source, layout: str | None = None, convention: str | None = None):
        if layout is not None:
            check_choice(layout, ("latlong", "angular", "cube"), "layout")
        kinds = (".exr", ".hdr")
        if isinstance(source, (str, Path)):
            head, lay = (str(source), layout) if Path(source).is_dir() \
                else _split_layout(source, layout)
            self.entries = [(q, lay) for q in _paths(head, kinds, "EnvironmentDataset")]
        else:
            split = [_split_layout(q, layout) for q in source]
            paths = _paths([q for q, _ in split], kinds, "EnvironmentDataset")
            self.entries = [(q, lay) for q, (_, lay) in zip(paths, split)]
        self.convention = convention

    def __len__(self) -> int:
        return len(self.entries)

    def __getitem__(self, i: int) -> dict:

        path, layout = self.entries[i]
        env = load_envmap(path, layout, convention=self.convention)
        return {"name": Path(path).stem, "path": path, "image": env.pixels,
                "layout": env.layout}


# ----------------------------------------------------------------------------- pairings
def pairs(n_gbuffers: int, n_maps: int, mode: str = "all") -> list:
    """``(gbuffer_index, map_index)`` jobs: ``"all"`` every G-buffer under every map
    (G-buffer-major, ``n_gbuffers * n_maps`` jobs), ``"zip"`` the i-th with the i-th
    (equal counts).

    Example:
        >>> pairs(2, 3)
        [(0, 0), (0, 1), (0, 2), (1, 0), (1, 1), (1, 2)]
        >>> pairs(2, 2, "zip")
        [(0, 0), (1, 1)]
    """
    check_choice(mode, ("all", "zip"), "mode")
    if mode == "zip":
        if n_gbuffers != n_maps:
            raise ValueError(f"mode='zip' needs as many maps as G-buffers, got {n_gbuffers} "
                             f"G-buffers and {n_maps} maps")
        return [(i, i) for i in range(n_gbuffers)]
    return [(g, m) for g in range(n_gbuffers) for m in range(n_maps)]


def read_manifest(csv_path) -> list:
    """Jobs from a CSV of ``gbuffer,map,rotation`` rows (a header row with those names is
    optional; blank lines and lines starting with ``#`` are skipped).

    ``gbuffer``: an integer index (into a :class:`GBufferDataset`) or a path; ``map``: a
    path, optionally with a ``:layout`` suffix; relative paths are taken from the CSV's
    folder. ``rotation``: empty, or the axis-angle vector ``"ax ay az"`` (radians, axis
    × angle, library frame) of the rotation applied to the map. Returns a list of
    ``(int or str, str, Tensor (3,) float64 or None)``. Raises ValueError with the line
    number of a bad row.

    Example: G-buffer 0 under the sky as it is, G-buffer 1 under the probe turned 90°
    about z:

        >>> rows = [["gbuffer", "map", "rotation"], [0, "sky.exr", ""],
        ...         [1, "probe.exr:angular", "0 0 1.5708"]]
        >>> with open("jobs.csv", "w", newline="") as f:
        ...     csv.writer(f).writerows(rows)
        >>> for job in read_manifest("jobs.csv"):
        ...     print(job)
        (0, 'sky.exr', None)
        (1, 'probe.exr:angular', tensor([0.0000, 0.0000, 1.5708], dtype=torch.float64))
    """
    try:
        p = _existing_file(csv_path)
    except FileNotFoundError:
        raise FileNotFoundError(f"{csv_path}: no such manifest") from None
    base = p.parent

    def resolve(s: str) -> str:
        head, lay = _split_layout(s, None)
        q = Path(head) if Path(head).is_absolute() else base / head
        return f"{q}:{lay}" if lay else str(q)

    jobs = []
    with open(p, newline="", encoding="utf-8-sig") as f:  # "-sig": a BOM before the header
        try:
            rows = list(csv.reader(f))
        except UnicodeDecodeError:
            raise ValueError(f"{p}: not UTF-8 text; a manifest is a CSV file of "
                             f"gbuffer,map,rotation rows") from None
        except csv.Error as e:  # e.g. a field beyond csv's size limit
            raise ValueError(f"{p}: not a readable CSV file of gbuffer,map,rotation rows "
                             f"({e})") from None
        for n, row in enumerate(rows, 1):
            row = [c.strip() for c in row]
            if any("\0" in c for c in row):
                raise ValueError(f"{p}:{n}: a NUL byte; a manifest is text, one "
                                 f"gbuffer,map,rotation row per line")
            if not any(row) or row[0].startswith("#"):
                continue
            if not jobs and [c.lower() for c in row[:2]] == ["gbuffer", "map"]:
                continue
            if len(row) == 2:
                row.append("")
            if len(row) != 3 or not row[0] or not row[1]:
                raise ValueError(f"{p}:{n}: expected 'gbuffer,map,rotation' (rotation may be "
                                 f"empty), got {row}")
            digits = row[0][1:] if row[0].startswith("-") else row[0]
            index = digits.isascii() and digits.isdigit()  # an index; else a path
            if index and len(digits) > 18:
                raise ValueError(f"{p}:{n}: a G-buffer index must be a small integer, got "
                                 f"{len(digits)} digits")
            g = int(row[0]) if index else resolve(row[0])
            if isinstance(g, int) and g < 0:
                raise ValueError(f"{p}:{n}: a G-buffer index must be >= 0, got {g}")
            rot = None
            if row[2]:
                try:
                    rot = torch.tensor([float(x) for x in row[2].split()], dtype=torch.float64)
                except ValueError:
                    rot = None
                if rot is None or rot.shape != (3,) or not bool(torch.isfinite(rot).all()):
                    raise ValueError(f"{p}:{n}: rotation must be 3 numbers 'ax ay az' "
                                     f"(axis-angle, radians) or empty, got {row[2]!r}")
            jobs.append((g, resolve(row[1]), rot))
    if not jobs:
        raise ValueError(f"{p}: the manifest holds no jobs")
    return jobs
