"""Reading and writing HDR images and environment maps: OpenEXR and Radiance ``.hdr``.

Every reader returns channels-first ``float32`` tensors on the CPU in the file's own
linear units. Errors name the file and the problem.

Convention (library frame, :ref:`conventions-frame`)
    Right-handed, ``+z`` up; θ from ``+z``, φ from ``+x`` toward ``+y``. A lat-long map
    ``(..., C, H, W)`` has pixel centre ``(i, j)`` at ``θ = π(i + ½)/H``,
    ``φ = 2π(j + ½)/W`` (also pbrt-v2/v3's convention for its ``infinite`` light).
    Files in other conventions are converted explicitly with :func:`latlong_to_library`,
    whose frame change is :func:`frame_change`; nothing here flips axes silently.
"""

from __future__ import annotations

import errno
import math
import os
import stat
from fractions import Fraction
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from ._atomic import atomic_path
from ._atomic import write_bytes as _write_bytes
from ._checks import check_choice as _choice
from ._checks import check_float_tensor
from ._extras import require
from .frames import FRAME_ATTRIBUTE
from .maps import cube_directions

__all__ = ["Image", "EnvMap", "LAYOUTS", "LATLONG_CONVENTIONS", "FRAMES", "read_exr",
           "write_exr", "read_hdr", "load_envmap", "frame_change", "latlong_to_library",
           "cube_to_library", "tonemap", "write_png", "MAX_PIXELS"]

LAYOUTS = ("latlong", "angular", "cube")
_EXR_ENVMAP = {0: "latlong", 1: "cube"}  # OpenEXR's Envmap enum (ImfEnvmap.h)
_EXR_MAGIC = b"\x76\x2f\x31\x01"
_HALF_MAX = 65504.0
_COLOUR = ("R", "G", "B", "A")
#: Default cap on the pixels a reader allocates (16384 x 16384; 3.2 GB as RGB float32).
MAX_PIXELS = 2**28


def _cv2():
    """OpenCV, imported on first use (``import torch_sh`` stays light). OpenCV, not
    imageio, reads Radiance files: imageio's HDR reader goes through FreeImage, a binary
    it downloads at run time; OpenCV's RGBE decoder ships in a wheel."""
    return require("cv2", "io", "read .hdr and write PNG files")


def _exr():
    """The OpenEXR bindings, imported on first use."""
    return require("OpenEXR", "io", "read and write EXR files")


class Image(NamedTuple):
    """An image as read from a file: ``pixels (C, H, W) float32``, ``channels`` (C names,
    in tensor order) and the file's ``header`` attributes. Unpacks as a tuple.

    Example:
        >>> write_exr("rgb.exr", torch.zeros(3, 2, 4))
        >>> pixels, channels, header = read_exr("rgb.exr")
        >>> pixels.shape, channels, "displayWindow" in header
        (torch.Size([3, 2, 4]), ['R', 'G', 'B'], True)
    """

    pixels: Tensor
    channels: list[str]
    header: dict


class EnvMap(NamedTuple):
    """An environment map: ``pixels`` ``(3, H, W)`` (latlong, angular) or ``(6, 3, S, S)``
    (cube), RGB, and its ``layout``, one of :data:`LAYOUTS`. Unpacks as a tuple.

    Example:
        >>> write_exr("sky.exr", torch.ones(3, 4, 8), envmap="latlong")
        >>> pixels, layout = load_envmap("sky.exr")
        >>> pixels.shape, layout
        (torch.Size([3, 4, 8]), 'latlong')
    """

    pixels: Tensor
    layout: str


def _existing_file(path) -> Path:
    p = Path(path)
    try:
        mode = p.stat().st_mode
    except OSError as e:
        if e.errno == errno.ELOOP:
            raise ValueError(f"{p}: symlink loop (too many levels of symbolic links)") from None
        if e.errno not in (errno.ENOENT, errno.ENOTDIR):
            raise
        if p.is_symlink():
            raise FileNotFoundError(f"{p}: broken symbolic link (to {os.readlink(p)!r}, "
                                    "which does not exist)") from None
        raise FileNotFoundError(f"{p}: no such file") from None
    if not stat.S_ISREG(mode):
        raise ValueError(f"{p}: not a regular file")
    return p


def _check_pixels(p: Path, what: str, w: int, h: int, max_pixels) -> None:
    """Refuse to allocate a ``w x h`` image (``what``: its description) over ``max_pixels``."""
    if max_pixels is not None and w * h > max_pixels:
        raise ValueError(f"{p}: the header claims a {w} x {h} {what} ({w * h} pixels) in a "
                         f"{p.stat().st_size}-byte file, more than max_pixels={max_pixels}; "
                         "pass a larger max_pixels (or None) to read it anyway")


def _check_max_pixels(max_pixels) -> None:
    if max_pixels is None:
        return
    if isinstance(max_pixels, bool) or not isinstance(max_pixels, int):
        raise TypeError(f"max_pixels must be a positive int or None, got "
                        f"{type(max_pixels).__name__} {max_pixels!r}")
    if max_pixels <= 0:
        raise ValueError(f"max_pixels must be a positive int or None, got {max_pixels}")


def _check_finite(pixels: Tensor, path: Path, allow_nonfinite: bool) -> Tensor:
    """Raise unless every value of ``pixels (C, H, W)`` is finite (or allowed)."""
    bad = ~torch.isfinite(pixels)
    if not allow_nonfinite and bool(bad.any()):
        n_nan = int(torch.isnan(pixels).sum())
        n_inf = int(bad.sum()) - n_nan
        n_px = int(bad.any(dim=0).sum())
        raise ValueError(f"{path}: {n_px} pixel(s) are not finite ({n_nan} NaN, {n_inf} inf "
                         "values); pass allow_nonfinite=True to read them anyway")
    return pixels


# ---------------------------------------------------------------------------- OpenEXR
# Scanlines per chunk (ImfCompression.h); the others (DWAB, HTJ2K, ...) hold at most 256.
_EXR_LINES = {"NO": 1, "RLE": 1, "ZIPS": 1, "ZIP": 16, "PXR24": 16, "PIZ": 32, "B44": 32,
              "B44A": 32, "DWAA": 32}
# Largest ratio of pixel bytes to compressed bytes: RLE stores up to 128 equal bytes in 2,
# deflate (ZIP, ZIPS) up to 258 bytes in 2 bits (1032:1). Unlisted: no bound but the cap.
_EXR_RATIO = {"NO": 1, "RLE": 64, "ZIPS": 1032, "ZIP": 1032}


def _window(box) -> tuple[int, int, int, int]:
    """An EXR box ``((x0, y0), (x1, y1))`` as ``(x0, y0, width, height)``."""
    (x0, y0), (x1, y1) = box
    return int(x0), int(y0), int(x1) - int(x0) + 1, int(y1) - int(y0) + 1


def _exr_header(p: Path, max_pixels) -> tuple[dict, list]:
    """Header and channel list of part 0, after checking the windows against the file."""
    try:
        with _exr().File(str(p), header_only=True) as f:
            header = dict(f.header())
    except Exception as e:  # the bindings raise RuntimeError for any unreadable file
        raise ValueError(f"{p}: not a readable OpenEXR file ({e})") from e
    channels = header.pop("channels")
    _, _, w, h = _window(header["dataWindow"])
    _, _, dw, dh = _window(header.get("displayWindow", header["dataWindow"]))
    if min(w, h, dw, dh) <= 0:
        raise ValueError(f"{p}: empty or inverted window (dataWindow {w} x {h}, "
                         f"displayWindow {dw} x {dh})")
    # Lower bound on the file: an offset (8 bytes) and a chunk header (>= 8) per chunk, and
    # the pixel bytes (HALF, the smallest sample) over the compressor's largest ratio.
    comp = getattr(header.get("compression"), "name", "").removesuffix("_COMPRESSION")
    tiles = header.get("tiles")
    if tiles is not None and header.get("type") == _exr().tiledimage:
        chunks = math.ceil(w / max(tiles.xSize, 1)) * math.ceil(h / max(tiles.ySize, 1))
    else:
        chunks = math.ceil(h / _EXR_LINES.get(comp, 256))
    raw = sum((w // c.xSampling) * (h // c.ySampling) * 2 for c in channels)
    need = 16 * chunks + (raw // _EXR_RATIO[comp] if comp in _EXR_RATIO else 0)
    size = p.stat().st_size
    if size < need:
        raise ValueError(f"{p}: the header claims a {w} x {h} data window ({w * h} pixels, "
                         f"{len(channels)} channels, {comp or '?'} compression), which needs "
                         f"at least {need} bytes, but the file holds only {size}")
    _check_pixels(p, "data window", w, h, max_pixels)
    _check_pixels(p, "display window", dw, dh, max_pixels)
    return header, channels


def read_exr(path, *, allow_nonfinite: bool = False, max_pixels: int | None = MAX_PIXELS
             ) -> Image:
    """Read the first part of an OpenEXR file.

    Returns ``Image(pixels (C, H, W) float32, channels, header)`` over the file's
    ``displayWindow`` (H x W): pixels of the display window outside the ``dataWindow``
    are 0 (every channel, alpha included) and data outside it (overscan) is cropped.
    HALF, FLOAT and UINT channels all become float32. Channel order: ``R, G, B, A``
    (those present) first, whatever the order in the file (files usually store
    ``B, G, R``), then the other channels in file order, under their own names.
    ``header`` is the file's attribute dict without ``"channels"`` (e.g.
    ``header.get("envmap")``; ``"dataWindow"``, ``"displayWindow"`` as in the file).

    The header's sizes are checked before any pixel is read: against the file size (a
    lower bound on the bytes its chunks and compression need) and against
    ``max_pixels`` (default :data:`MAX_PIXELS`; None for no cap).

    Raises FileNotFoundError for a missing file, ValueError for a file that is not a
    readable OpenEXR image, claims more pixels than the file can hold (or than
    ``max_pixels``), has subsampled channels, or holds NaN/inf values (unless
    ``allow_nonfinite``).

    Example: float pixels round-trip exactly:
        >>> img = torch.arange(24, dtype=torch.float32).reshape(3, 2, 4)
        >>> write_exr("ramp.exr", img)
        >>> r = read_exr("ramp.exr")
        >>> r.channels, bool(torch.equal(r.pixels, img))
        (['R', 'G', 'B'], True)
    """
    p = _existing_file(path)
    _check_max_pixels(max_pixels)
    header, _ = _exr_header(p, max_pixels)
    try:
        with _exr().File(str(p), separate_channels=True) as f:
            planes = {name: ch.pixels for name, ch in f.channels().items()}
    except Exception as e:
        raise ValueError(f"{p}: not a readable OpenEXR file ({e})") from e
    x0, y0, w, h = _window(header["dataWindow"])
    vx0, vy0, vw, vh = _window(header.get("displayWindow", header["dataWindow"]))
    names = [c for c in _COLOUR if c in planes] + [c for c in planes if c not in _COLOUR]
    for name in names:
        if planes[name].shape != (h, w):
            raise ValueError(f"{p}: channel {name!r} has shape {planes[name].shape}, not the "
                             f"data window's {(h, w)} (subsampled channels are unsupported)")
    data = np.stack([planes[c].astype(np.float32, copy=False) for c in names])
    if (x0, y0, w, h) != (vx0, vy0, vw, vh):  # place the data window in the display window
        out = np.zeros((len(names), vh, vw), np.float32)
        ax, ay = max(x0, vx0), max(y0, vy0)
        bx, by = min(x0 + w, vx0 + vw), min(y0 + h, vy0 + vh)
        if ax < bx and ay < by:
            out[:, ay - vy0:by - vy0, ax - vx0:bx - vx0] = data[:, ay - y0:by - y0,
                                                               ax - x0:bx - x0]
        data = out
    pixels = torch.from_numpy(data)
    return Image(_check_finite(pixels, p, allow_nonfinite), names, header)


def _default_channels(c: int) -> list:
    names = {1: ["Y"], 3: ["R", "G", "B"], 4: ["R", "G", "B", "A"]}
    if c not in names:
        raise ValueError(f"channel_names is required for an image with {c} channels "
                         "(defaults exist for 1: Y, 3: RGB, 4: RGBA)")
    return names[c]


def _check_envmap_shape(layout: str, h: int, w: int, what) -> None:
    expected = {"latlong": (w == 2 * h, "W == 2H"), "angular": (w == h, "W == H"),
                "cube": (h == 6 * w, "H == 6W, OpenEXR's vertical strip of 6 square faces")}
    ok, rule = expected[layout]
    if not ok:
        raise ValueError(f"{what}: a {layout!r} map needs {rule}, got W x H = {w} x {h}")


def write_exr(path, image: Tensor, channel_names=None, *, pixel_type: str = "float",
              envmap: str | None = None, header: dict | None = None) -> None:
    """Write ``image`` ``(C, H, W)`` or ``(H, W)`` to a single-part scanline OpenEXR file.

    Args:
        image: floating tensor, any device; written as linear values.
        channel_names: C names, unique, in tensor order. Default ``Y`` / ``RGB`` /
            ``RGBA`` for C = 1 / 3 / 4.
        pixel_type: ``"float"`` (32-bit) or ``"half"`` (16-bit; finite values beyond
            ±65504 are refused rather than written as inf).
        envmap: ``"latlong"`` or ``"cube"`` sets OpenEXR's ``envmap`` attribute
            (the shape must be W == 2H, resp. H == 6W) and names the map's frame
            (``torch_sh:frame``, ``"torch_sh"`` unless ``header`` names another;
            :mod:`torch_sh.frames`).
        header: extra attributes, e.g. ``{"comment": "..."}``, or a header returned by
            :func:`read_exr` for an image of the same size; ZIP compression unless
            ``"compression"`` is given. The data and display windows are both the
            image's extent, at the header's ``displayWindow`` origin when that window has
            the image's size, else at (0, 0).

    The write is atomic (:mod:`torch_sh._atomic`): the file goes to a temporary name in
    the same folder, synced, and is renamed over ``path`` only once complete, so a failure
    leaves no partial file. The file's mode is ``0o666`` less the process umask.

    Example: a lat-long map tagged as such, and a value half floats cannot hold:
        >>> write_exr("sky.exr", torch.ones(3, 4, 8), envmap="latlong", header={"comment": "hi"})
        >>> read_exr("sky.exr").header["comment"]
        'hi'
        >>> write_exr("sun.exr", torch.full((3, 2, 4), 1e5), pixel_type="half")
        Traceback (most recent call last):
        ...
        ValueError: image has values up to 100000, beyond the HALF range (±65504); use ...
    """
    check_float_tensor(image, "image")
    if image.ndim == 2:
        image = image[None]
    if image.ndim != 3 or image.shape[-1] == 0 or image.shape[-2] == 0:
        raise ValueError(f"image must have shape (C, H, W) or (H, W) with H, W > 0, "
                         f"got {tuple(image.shape)}")
    c, h, w = image.shape
    names = _default_channels(c) if channel_names is None else list(channel_names)
    if len(names) != c:
        raise ValueError(f"channel_names has {len(names)} names for an image with {c} "
                         f"channels: {names}")
    if len(set(names)) != c or not all(isinstance(n, str) and n for n in names):
        raise ValueError(f"channel_names must be unique non-empty strings, got {names}")
    _choice(pixel_type, ("float", "half"), "pixel_type")
    OpenEXR = _exr()
    attrs = {"compression": OpenEXR.ZIP_COMPRESSION, **(header or {}),
             "type": OpenEXR.scanlineimage}
    attrs.pop("tiles", None)  # from a tiled file's header: this writer makes scanlines
    x0, y0, dw, dh = _window(attrs.get("displayWindow", ((0, 0), (w - 1, h - 1))))
    if (dw, dh) != (w, h):
        x0 = y0 = 0
    attrs["dataWindow"] = attrs["displayWindow"] = ((x0, y0), (x0 + w - 1, y0 + h - 1))
    if envmap is not None:
        _choice(envmap, ("latlong", "cube"), "envmap")
        _check_envmap_shape(envmap, h, w, f"write_exr({str(path)!r})")
        attrs["envmap"] = OpenEXR.ENVMAP_LATLONG if envmap == "latlong" else OpenEXR.ENVMAP_CUBE
        attrs.setdefault(FRAME_ATTRIBUTE, "torch_sh")  # load_envmap(frame="auto") reads it
    data = image.detach().to("cpu", torch.float32).numpy()
    if pixel_type == "half":
        finite = data[np.isfinite(data)]
        if finite.size and np.abs(finite).max() > _HALF_MAX:
            raise ValueError(f"image has values up to {np.abs(finite).max():.6g}, beyond the "
                             f"HALF range (±{_HALF_MAX:g}); use pixel_type='float'")
        data = data.astype(np.float16)
    channels = {n: np.ascontiguousarray(data[k]) for k, n in enumerate(names)}

    with atomic_path(path) as tmp:
        OpenEXR.File(attrs, channels).write(str(tmp))


# ---------------------------------------------------------------------------- Radiance
def _radiance_header(p: Path, data: bytes) -> tuple[dict, int]:
    """``KEY=VALUE`` lines of a Radiance header plus ``"resolution"`` (``-Y H +X W``),
    and the offset of the pixel data in ``data`` (the file's bytes)."""
    if not data.startswith(b"#?"):
        raise ValueError(f"{p}: not a Radiance .hdr file (no '#?' signature)")
    pos, header = 0, {}

    def line() -> str:
        nonlocal pos
        end = data.find(b"\n", pos)
        end = len(data) if end < 0 else end
        text, pos = data[pos:end].strip().decode("latin-1"), end + 1
        return text

    line()  # the '#?RADIANCE' signature line
    for _ in range(256):  # a bounded header: no file of this kind has more lines
        text = line()
        if not text:
            break
        key, sep, value = text.partition("=")
        if sep:
            header[key.strip()] = value.strip()
    header["resolution"] = line()
    return header, min(pos, len(data))


def _rle_scanlines(buf: bytes, pos: int, w: int, rows: int) -> tuple[int, int]:
    """Walk up to ``rows`` new-style RLE scanlines of width ``w`` from ``buf[pos:]``
    (a ``2, 2, W >> 8, W & 255`` marker, then 4 channels of runs ``128 + n, byte`` and
    literals ``n, n bytes``, as Radiance and OpenCV read them). Returns the number of
    complete, valid scanlines and the offset just after the last of them."""
    n = len(buf)
    for r in range(rows):
        if pos + 4 > n or buf[pos] != 2 or buf[pos + 1] != 2 or (
                buf[pos + 2] << 8 | buf[pos + 3]) != w:
            return r, pos
        q = pos + 4
        for _ in range(4):
            left = w
            while left > 0:
                if q >= n:
                    return r, pos
                c = buf[q]
                if c > 128:
                    c, q = c - 128, q + 2
                else:
                    q += 1 + c
                if c == 0 or c > left:
                    return r, pos
                left -= c
        if q > n:
            return r, pos
        pos = q
    return rows, pos


def _check_rgbe_data(p: Path, data: bytes, start: int, h: int, w: int, res: str) -> None:
    """Check that the pixel data ``data[start:]`` holds exactly the ``h x w`` pixels the
    header claims, before any decoding: flat RGBE (4 bytes a pixel) is checked by size;
    RLE scanlines (widths 8 … 32767 whose first scanline starts ``2, 2``) are walked."""
    have = len(data) - start
    rle = 8 <= w <= 0x7FFF and have >= 4 and data[start] == 2 == data[start + 1] and not (
        data[start + 2] & 0x80)
    # fewest bytes the claimed image can take: RLE runs of 127 (2 bytes each), else flat
    need = h * (4 + 8 * math.ceil(w / 127)) if 8 <= w <= 0x7FFF else h * w * 4
    if have < need:
        raise ValueError(f"{p}: the header claims a {w} x {h} image ('{res}'), which needs "
                         f"at least {need} bytes of pixel data, but the file holds {have} "
                         f"bytes of pixel data ({len(data)} bytes in all)")
    if not rle:
        if have != 4 * w * h:
            raise ValueError(f"{p}: the header claims {w} x {h} pixels ('{res}'), "
                             f"{4 * w * h} bytes of flat RGBE data, but the file holds "
                             f"{have} bytes ({have / (4 * w):g} rows)")
        return
    rows, end = _rle_scanlines(data, start, w, h)
    if rows < h:
        raise ValueError(f"{p}: the header claims {h} rows ('{res}') but the file holds only "
                         f"{rows} complete RLE scanlines (truncated or corrupt at byte {end})")
    if end < len(data):
        more, end2 = _rle_scanlines(data, end, w, (len(data) - end) // 4)
        whole = f"; they are {more} more scanline(s): the file holds {h + more} rows" \
            if more and end2 == len(data) else ""
        raise ValueError(f"{p}: the header claims {h} rows ('{res}') but {len(data) - end} "
                         f"bytes follow them{whole}")


def read_hdr(path, *, allow_nonfinite: bool = False, max_pixels: int | None = MAX_PIXELS
             ) -> Image:
    """Read a Radiance RGBE ``.hdr`` file (flat or RLE) with OpenCV.

    Returns ``Image(pixels (3, H, W) float32, ["R", "G", "B"], header)``; rows from the
    top of the image (``-Y H +X W``, the standard orientation; others are refused).
    ``header`` holds the ``KEY=VALUE`` header lines as strings (e.g. ``"FORMAT"``,
    ``"EXPOSURE"``) and ``"resolution"``. Values are in file units: ``EXPOSURE`` is
    reported, not applied.

    Decoding: a pixel (r, g, b, e) with e > 0 is ``(mantissa + ½)·2^(e − 136)``, the
    centre of its quantisation bin, as in Radiance's own ``colr_color``. OpenCV returns
    ``mantissa·2^(e − 136)`` (and BGR order); the half step is added back from the
    exponent, recovered exactly from the largest channel (its mantissa is in [128, 255]).

    Before decoding, the pixel data is checked against the header's size: it must hold
    exactly H rows of W pixels (flat data by its size, RLE scanlines by walking them),
    and ``W·H`` must not exceed ``max_pixels`` (default :data:`MAX_PIXELS`; None: no cap).
    A mismatch is a ValueError giving the claimed size and what the file holds.

    Example: 1.0 is stored as mantissa 128 · 2^(129 − 136) and read back as the centre of
    its bin, ``128.5/128 = 1.0039``:

        >>> import cv2, numpy as np
        >>> _ = cv2.imwrite("one.hdr", np.ones((2, 4, 3), np.float32))
        >>> img = read_hdr("one.hdr")
        >>> img.pixels[:, 0, 0], img.header["resolution"]
        (tensor([1.0039, 1.0039, 1.0039]), '-Y 2 +X 4')
    """
    p = _existing_file(path)
    _check_max_pixels(max_pixels)
    data = p.read_bytes()
    header, start = _radiance_header(p, data)
    res = header["resolution"].split()
    if len(res) != 4 or res[0] != "-Y" or res[2] != "+X":
        raise ValueError(f"{p}: unsupported Radiance orientation {header['resolution']!r} "
                         "(only '-Y H +X W' is read)")
    if not (res[1].isdigit() and res[3].isdigit() and int(res[1]) > 0 and int(res[3]) > 0):
        raise ValueError(f"{p}: bad Radiance resolution line {header['resolution']!r} "
                         "(expected '-Y H +X W' with H, W > 0)")
    h, w = int(res[1]), int(res[3])
    _check_rgbe_data(p, data, start, h, w, header["resolution"])
    _check_pixels(p, "image", w, h, max_pixels)
    cv2 = _cv2()
    try:
        bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error as e:
        raise ValueError(f"{p}: OpenCV could not decode it as a Radiance RGBE image "
                         f"({str(e).strip()})") from e
    if bgr is None or bgr.dtype != np.float32 or bgr.shape != (h, w, 3):
        raise ValueError(f"{p}: OpenCV could not decode it as a Radiance RGBE image")
    rgb = bgr[..., ::-1]
    peak = rgb.max(axis=-1, keepdims=True)
    _, exp2 = np.frexp(peak)  # peak = m·2^(e-136), m in [128, 256)  =>  exp2 = e - 128
    half_step = np.where(peak > 0, np.ldexp(np.float32(1), exp2 - 9), 0).astype(np.float32)
    pixels = torch.from_numpy(np.ascontiguousarray((rgb + half_step).transpose(2, 0, 1)))
    return Image(_check_finite(pixels, p, allow_nonfinite), ["R", "G", "B"], header)


# ---------------------------------------------------------------------------- env maps
def load_envmap(path, layout: str | None = None, *, convention: str | None = None,
                frame: str | None = None, allow_nonfinite: bool = False,
                max_pixels: int | None = MAX_PIXELS) -> EnvMap:
    """Load an RGB environment map from an OpenEXR or Radiance file (told by content).

    Layout: the EXR ``envmap`` attribute when present (``ENVMAP_LATLONG`` = 0 →
    ``"latlong"``, ``ENVMAP_CUBE`` = 1 → ``"cube"``; a conflicting ``layout`` argument is
    an error), else ``layout``, else guessed from the shape only where it is
    unambiguous: W == 2H → ``"latlong"``, H == 6W → ``"cube"``. Square images need
    ``layout="angular"`` (real probes are not reliably black outside the disk).

    Returns ``EnvMap(pixels, layout)``, pixels as stored in the file, RGB only:
        - ``"latlong"`` ``(3, H, W)``. With ``convention`` (one of
          :data:`LATLONG_CONVENTIONS`) it is passed through :func:`latlong_to_library`;
          by default the file is taken to be in the library convention already.
          OpenEXR files with an ``envmap`` attribute follow ``"openexr"``; Poly Haven
          ``.hdr`` files are made for Blender: ``"blender"``.
        - ``"angular"`` ``(3, S, S)``: the library's angular convention
          (:ref:`conventions-angular`) is Debevec's probe mapping, so library ``+z`` is
          the probe's centre direction, ``+x`` image right, ``+y`` image up (the scene's up;
          ``frame="debevec"`` turns that up to ``+z``).
        - ``"cube"`` ``(6, 3, S, S)``: OpenEXR's vertical strip ``S x 6S`` split into the
          faces +X, −X, +Y, −Y, +Z, −Z, each face image as stored (OpenEXR's in-face
          orientation and y-up frame, ImfEnvmap.h); with ``convention="openexr"`` it is
          resampled into the library's cube layout by :func:`cube_to_library`.

    ``frame``: the map's named frame (:data:`torch_sh.frames.MAP_FRAMES`: ``"torch_sh"``,
    ``"blender"``, ``"mitsuba"``, ``"threejs"``, ``"debevec"``, or ``"auto"``: the frame
    the file names, else lat-long ``blender``, angular ``debevec``, cube ``torch_sh``),
    changed into the library's (:func:`torch_sh.frames.to_library`); not with
    ``convention``. None (default): as stored.

    EXR files are read over their display window (:func:`read_exr`); ``max_pixels``
    caps the pixels allocated (see :func:`read_exr`, :func:`read_hdr`).

    Raises FileNotFoundError (missing file) or ValueError naming the file: not an
    OpenEXR/Radiance image, a header claiming more pixels than the file holds (or than
    ``max_pixels``), no R, G, B channels, unknown layout, wrong aspect for the layout,
    NaN/inf pixels (unless ``allow_nonfinite``).

    Example: the EXR ``envmap`` attribute gives the layout; an untagged square map needs one:
        >>> write_exr("sky.exr", torch.ones(3, 4, 8), envmap="latlong")
        >>> load_envmap("sky.exr", convention="openexr").layout
        'latlong'
        >>> write_exr("probe.exr", torch.ones(3, 8, 8))
        >>> load_envmap("probe.exr", layout="angular").pixels.shape
        torch.Size([3, 8, 8])
    """
    p = _existing_file(path)
    if layout is not None:
        _choice(layout, LAYOUTS, "layout")
    if convention is not None:
        _choice(convention, LATLONG_CONVENTIONS, "convention")
    if frame is not None:
        from .frames import check_frame

        check_frame(frame, auto=True)
        if convention is not None:
            raise ValueError(f"give frame= or convention=, not both (got {frame!r} and "
                             f"{convention!r})")
    with open(p, "rb") as f:
        magic = f.read(4)
    if magic == _EXR_MAGIC:
        img = read_exr(p, allow_nonfinite=allow_nonfinite, max_pixels=max_pixels)
    elif magic[:2] == b"#?":
        img = read_hdr(p, allow_nonfinite=allow_nonfinite, max_pixels=max_pixels)
    else:
        raise ValueError(f"{p}: not an OpenEXR or Radiance .hdr image (expected a file "
                         f"starting with the OpenEXR magic number 76 2f 31 01 or '#?')")
    if not all(c in img.channels for c in "RGB"):
        raise ValueError(f"{p}: no R, G, B colour channels; found {img.channels}")
    pixels = img.pixels[:3]
    h, w = pixels.shape[-2:]

    if "envmap" in img.header:
        code = int(img.header["envmap"])
        if code not in _EXR_ENVMAP:
            raise ValueError(f"{p}: unknown OpenEXR envmap attribute value {code}")
        if layout is not None and layout != _EXR_ENVMAP[code]:
            raise ValueError(f"{p}: layout={layout!r} contradicts the file's envmap "
                             f"attribute ({_EXR_ENVMAP[code]!r})")
        layout = _EXR_ENVMAP[code]
    elif layout is None:
        layout = "latlong" if w == 2 * h else "cube" if h == 6 * w else None
        if layout is None:
            raise ValueError(f"{p}: cannot tell the layout of a {w} x {h} image; pass "
                             f"layout= one of {list(LAYOUTS)}")
    _check_envmap_shape(layout, h, w, p)

    if layout == "cube":
        pixels = pixels.reshape(3, 6, w, w).transpose(0, 1)
    if convention is not None:
        if layout == "cube" and convention == "openexr":
            pixels = cube_to_library(pixels, convention)
        elif layout != "latlong":
            raise ValueError(f"{p}: convention={convention!r} applies to lat-long maps "
                             f"(and 'openexr' to cube maps), this one is {layout!r}")
        else:
            pixels = latlong_to_library(pixels, convention)
    if frame is not None:
        from .frames import resolve_frame, to_library

        try:
            pixels = to_library(pixels, layout, resolve_frame(frame, layout, img.header))
        except ValueError as e:
            raise ValueError(f"{p}: {e}") from None
    return EnvMap(pixels.contiguous(), layout)


# ---------------------------------------------------------------------------- frames
# Rotation R (det +1) taking a direction's coordinates in a file's frame to the library
# frame: d_library = R @ d_file.
_FRAMES = {
    "z_up": ((1, 0, 0), (0, 1, 0), (0, 0, 1)),
    # y-up world: library (x, y, z) = file (x, -z, y), a +90° turn about x. File up
    # (+y) becomes +z, file +z becomes -y (so an OpenGL camera's forward -z becomes +y).
    "y_up": ((1, 0, 0), (0, 0, -1), (0, 1, 0)),
}
_FRAMES["openexr"] = _FRAMES["y_up"]  # ImfEnvmap.h: latitude ±π/2 is ±y
FRAMES = tuple(_FRAMES)


def frame_change(name: str, dtype: torch.dtype = torch.float64, device=None) -> Tensor:
    """Rotation matrix ``R`` ``(3, 3)`` from a file's frame into the library frame.

    ``d_library = R @ d_file`` for unit directions (``R`` also rotates SH coefficients
    through the rotation module). ``name`` is one of :data:`FRAMES`:

    - ``"z_up"``: identity (right-handed z-up files: pbrt, Blender, Poly Haven).
    - ``"y_up"``: library ``(x, y, z)`` = file ``(x, −z, y)``, i.e.
      ``R = [[1, 0, 0], [0, 0, −1], [0, 1, 0]]``, a +90° rotation about ``x``.
    - ``"openexr"``: OpenEXR's environment-map frame, which is y-up (ImfEnvmap.h), so the
      same matrix as ``"y_up"``.

    Example: a y-up file's up (+y) is the library's up (+z):
        >>> frame_change("y_up") @ torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
        tensor([0., 0., 1.], dtype=torch.float64)
    """
    _choice(name, FRAMES, "frame")
    return torch.tensor(_FRAMES[name], dtype=dtype, device=device)


# Lat-long conventions: the frame they live in and, after that frame change, the azimuth
# offset φ0 (in turns) of a mirrored column order φ = φ0 − 2π(j + ½)/W. Rows need no
# change: every convention here has θ = π(i + ½)/H from the up axis after the change.
_LATLONG = {"library": ("z_up", None), "openexr": ("openexr", Fraction(1, 4)),
            "blender": ("z_up", Fraction(1, 2))}
LATLONG_CONVENTIONS = tuple(_LATLONG)


def latlong_to_library(env: Tensor, convention: str) -> Tensor:
    """Reorder a lat-long map ``(..., C, H, W)`` from a file convention to the library's.

    Output pixel ``(i, j)`` holds the file's radiance for the library direction
    ``θ = π(i + ½)/H``, ``φ = 2π(j + ½)/W`` (z-up), with the file's frame mapped by
    ``frame_change``. ``convention`` is one of :data:`LATLONG_CONVENTIONS`:

    - ``"library"``: already ``θ = π(i + ½)/H``, ``φ = 2π(j + ½)/W``; returned as is.
    - ``"openexr"`` (ImfEnvmap.h, y-up): latitude ``λ = π/2 − π(i + ½)/H``, longitude
      ``ψ = π − 2π(j + ½)/W``, ``d = (sin ψ cos λ, sin λ, cos ψ cos λ)``; frame
      ``"openexr"``. Then θ = π/2 − λ and φ = ψ − π/2: library column
      ``j' = (W/4 − 1 − j) mod W``, so W must be a multiple of 4. Pixel centres are
      read at half-pixel offsets; OpenEXR's own helper functions put the first and last
      centres on ψ = ±π and λ = ±π/2 (denominators W − 1, H − 1), a shift under half a
      pixel which would make the map a resampling rather than a permutation.
    - ``"blender"`` (Cycles' equirectangular mapping, used by Poly Haven maps): z-up,
      rows from zenith to nadir ``θ = π(i + ½)/H``, ``φ = π − 2π(j + ½)/W``: the centre
      column faces ``+x`` and azimuth grows to the left (the view from inside the
      sphere); library column ``j' = (W/2 − 1 − j) mod W``.

    The result is an exact permutation of pixels (a horizontal flip and a roll; no
    interpolation), and its own inverse: the same call converts a library map back.

    Example: Blender's 8 columns, flipped and rolled by W/2; twice is the identity:
        >>> env = torch.arange(8.0).reshape(1, 1, 8)  # (C, H, W)
        >>> latlong_to_library(env, "blender")
        tensor([[[3., 2., 1., 0., 7., 6., 5., 4.]]])
        >>> back = latlong_to_library(latlong_to_library(env, "blender"), "blender")
        >>> bool(torch.equal(back, env))
        True
    """
    _choice(convention, LATLONG_CONVENTIONS, "convention")
    check_float_tensor(env, "env")
    if env.ndim < 2:
        raise ValueError(f"env must have shape (..., H, W), got {tuple(env.shape)}")
    offset = _LATLONG[convention][1]
    if offset is None:
        return env
    w = env.shape[-1]
    shift = offset * w
    if shift.denominator != 1:
        raise ValueError(f"the {convention!r} convention maps to library pixels exactly only "
                         f"when W is a multiple of {offset.denominator}, got W = {w}")
    return env.flip(-1).roll(int(shift), dims=-1)


def _openexr_face_pixel(d: Tensor, S: int) -> tuple[Tensor, Tensor, Tensor]:
    """OpenEXR's ``faceAndPixelPosition`` then ``pixelPosition`` (ImfEnvmap.cpp) for
    directions ``(..., 3)`` in the file's frame: face index and in-face pixel coordinates
    ``(x, y)`` (column, row of the stored face image; pixel centres at 0 … S−1)."""
    ax, ay, az = d.abs().unbind(-1)
    x, y, z = d.unbind(-1)
    on_x = (ax >= ay) & (ax >= az)
    on_y = ~on_x & (ay >= az)
    major = torch.where(on_x, ax, torch.where(on_y, ay, az)).clamp(min=1e-30)
    u = torch.where(on_x, y, x) / major           # pif.x / (S−1) · 2 − 1
    v = torch.where(on_x | on_y, z, y) / major    # pif.y / (S−1) · 2 − 1
    px, py = (u + 1) / 2 * (S - 1), (v + 1) / 2 * (S - 1)
    axis = torch.where(on_x, 0, torch.where(on_y, 1, 2))
    neg = torch.where(on_x, x, torch.where(on_y, y, z)) < 0
    face = 2 * axis + neg.long()                  # +X, −X, +Y, −Y, +Z, −Z
    top = S - 1
    col = torch.stack([py, top - py, px, px, top - px, px])       # pixelPosition, per face
    row = torch.stack([top - px, top - px, top - py, py, top - py, top - py])
    pick = face[None]
    return face, col.gather(0, pick)[0], row.gather(0, pick)[0]


def cube_to_library(faces: Tensor, convention: str = "openexr") -> Tensor:
    """Resample OpenEXR cube faces ``(..., 6, C, S, S)`` (as :func:`load_envmap` returns
    them) into the library's cube layout (:func:`torch_sh.maps.cube_directions`).

    Each library texel direction ``d`` is taken to the file's frame
    (``frame_change("openexr")ᵀ d``, y-up), located on OpenEXR's faces with ImfEnvmap's
    ``faceAndPixelPosition``/``pixelPosition`` (pixel centres at ``±1`` of each face, a
    ``(S−1)`` denominator), and read bilinearly within that face. Unlike the lat-long case
    this is an interpolation, not a permutation: the two layouts put texel centres at
    different places. Radiance per texel is kept (not re-weighted by solid angle).

    Example: a uniform map stays uniform (the faces move, the radiance does not change):
        >>> faces = cube_to_library(torch.ones(6, 3, 4, 4))
        >>> faces.shape, bool(torch.allclose(faces, torch.ones_like(faces)))
        (torch.Size([6, 3, 4, 4]), True)
    """

    _choice(convention, ("openexr",), "convention")
    check_float_tensor(faces, "faces")
    if faces.ndim < 4 or faces.shape[-4] != 6 or faces.shape[-1] != faces.shape[-2]:
        raise ValueError(f"faces must have shape (..., 6, C, S, S), got {tuple(faces.shape)}")
    S = faces.shape[-1]
    batch = faces.shape[:-4]
    flat = faces.reshape(-1, 6, faces.shape[-3], S, S)
    d_lib = cube_directions(S, dtype=torch.float64, device=faces.device).reshape(-1, 3)
    d_file = d_lib @ frame_change("openexr", device=faces.device)   # Rᵀ d, row vectors
    face, col, row = _openexr_face_pixel(d_file, S)
    scale = 2.0 / max(S - 1, 1)
    grid = torch.stack([col * scale - 1, row * scale - 1], -1).to(faces.dtype)
    grid = grid.reshape(1, 6 * S, S, 2).expand(flat.shape[0], -1, -1, -1)
    out = torch.zeros(flat.shape[0], flat.shape[2], 6 * S, S, dtype=faces.dtype,
                      device=faces.device)
    sel = face.reshape(1, 1, 6 * S, S)
    for f in range(6):
        sampled = torch.nn.functional.grid_sample(flat[:, f], grid, mode="bilinear",
                                                  padding_mode="border", align_corners=True)
        out = torch.where(sel == f, sampled, out)
    out = out.reshape(flat.shape[0], flat.shape[2], 6, S, S).transpose(1, 2)
    return out.reshape(*batch, 6, faces.shape[-3], S, S)


# ----------------------------------------------------------------------------- display
_TONEMAPS = ("reinhard", "clip")


def tonemap(image: Tensor, exposure: float = 1.0, method: str = "reinhard") -> Tensor:
    """Linear radiance ``(C, H, W)`` → display values in [0, 1] with the sRGB transfer curve.

    ``method="reinhard"``: ``x / (1 + x)`` of the exposed value (Reinhard et al. 2002);
    ``"clip"``: clamp to [0, 1]. The only place in torch_sh that leaves linear units.

    Example: Reinhard maps 1 to 0.5, which sRGB encodes as 0.7354; a sun of 10⁶ to ≈ 1:
        >>> tonemap(torch.tensor([[[0.0, 1.0, 1e6]]]))
        tensor([[[0.0000, 0.7354, 1.0000]]])
    """
    check_float_tensor(image, "image")
    _choice(method, _TONEMAPS, "method")
    x = (image * exposure).clamp(min=0)
    x = x / (1 + x) if method == "reinhard" else x.clamp(max=1)
    return torch.where(x <= 0.0031308, 12.92 * x, 1.055 * x.clamp(min=0.0031308) ** (1 / 2.4)
                       - 0.055)


def write_png(path, image: Tensor, exposure: float = 1.0, method: str = "reinhard") -> None:
    """Tonemap a linear ``(3, H, W)`` or ``(1, H, W)`` image and write an 8-bit sRGB PNG
    to ``path``, which must end in ``.png`` (any case); atomically, as :func:`write_exr`.

    Example (read back with OpenCV: rows, columns, BGR):
        >>> import cv2
        >>> write_png("grey.png", torch.ones(3, 4, 6))
        >>> cv2.imread("grey.png").shape, int(cv2.imread("grey.png")[0, 0, 0])  # 0.7354 · 255
        ((4, 6, 3), 188)
    """
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise ValueError(f"{path}: expected a .png path, got "
                         f"{repr(path.suffix) if path.suffix else 'no extension'}")
    check_float_tensor(image, "image")
    if image.ndim != 3 or image.shape[0] not in (1, 3):
        raise ValueError(f"image must have shape (3, H, W) or (1, H, W), got {tuple(image.shape)}")
    x = tonemap(image.detach().float().cpu(), exposure, method)
    arr = (x * 255 + 0.5).clamp(0, 255).to(torch.uint8).permute(1, 2, 0).numpy()
    arr = arr[..., ::-1] if arr.shape[-1] == 3 else arr[..., 0]  # OpenCV writes BGR
    cv2 = _cv2()
    try:  # encoded in memory, then written atomically (cv2.imwrite writes in place)
        ok, png = cv2.imencode(".png", np.ascontiguousarray(arr))
    except cv2.error as e:
        raise ValueError(f"{path}: could not encode PNG ({str(e).strip()})") from e
    if not ok:
        raise ValueError(f"{path}: could not encode PNG")
    _write_bytes(path, png.tobytes())
