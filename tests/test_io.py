"""Tests for torch_sh.io: EXR/HDR round trips, error paths, atomic writes, frame changes.

Files are made procedurally in tmp_path; the real maps are used only by ``realdata``
tests, which skip where $TORCH_SH_ENVMAPS (default data/envmaps/) is absent.
"""

import math
import os
import stat
import struct
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import OpenEXR
import pytest
import torch

import torch_sh.io as tio


def _write_raw_exr(path, planes: dict, header=None):
    """Write planes {name: (H, W) array} with the bindings directly (file order is theirs)."""
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, **(header or {})}, planes).write(
        str(path))


def _image(c, h=6, w=12, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(c, h, w, generator=g) * torch.logspace(-3, 4, w)  # HDR range


# ---------------------------------------------------------------------------- EXR
@pytest.mark.parametrize("pixel_type", ["float", "half"])
@pytest.mark.parametrize("names", [["R", "G", "B"], ["R", "G", "B", "A"]])
def test_exr_round_trip(tmp_path, pixel_type, names):
    img = _image(len(names))
    path = tmp_path / "x.exr"
    tio.write_exr(path, img, names, pixel_type=pixel_type, header={"comment": "hi"})
    out = tio.read_exr(path)
    expected = img.half().float() if pixel_type == "half" else img
    assert out.pixels.dtype == torch.float32 and out.pixels.shape == img.shape
    assert out.channels == names
    torch.testing.assert_close(out.pixels, expected, rtol=0, atol=0)
    assert out.header["comment"] == "hi" and "channels" not in out.header
    tio.write_exr(tmp_path / "again.exr", out.pixels, out.channels, header=out.header)
    again = tio.read_exr(tmp_path / "again.exr")
    assert torch.equal(again.pixels, out.pixels) and again.header["comment"] == "hi"
    kind = OpenEXR.HALF if pixel_type == "half" else OpenEXR.FLOAT
    with OpenEXR.File(str(path), separate_channels=True) as f:
        assert all(ch.type() == kind for ch in f.channels().values())


def test_exr_file_order_bgr_is_returned_rgb(tmp_path):
    h, w = 4, 8
    planes = {n: np.full((h, w), v, np.float16) for n, v in
              [("B", 3.0), ("G", 2.0), ("R", 1.0), ("A", 0.5), ("Z", 7.0), ("depth", 9.0)]}
    _write_raw_exr(tmp_path / "bgr.exr", planes)
    with OpenEXR.File(str(tmp_path / "bgr.exr"), header_only=True) as f:
        assert [c.name for c in f.header()["channels"]][:3] == ["A", "B", "G"]  # EXR sorts
    img, names, _ = tio.read_exr(tmp_path / "bgr.exr")
    assert names == ["R", "G", "B", "A", "Z", "depth"]
    assert img[:, 0, 0].tolist() == [1.0, 2.0, 3.0, 0.5, 7.0, 9.0]


def test_write_exr_defaults_and_grayscale(tmp_path):
    tio.write_exr(tmp_path / "y.exr", torch.ones(3, 5, dtype=torch.float64))
    img = tio.read_exr(tmp_path / "y.exr")
    assert img.channels == ["Y"] and img.pixels.shape == (1, 3, 5)


@pytest.mark.parametrize("image, names, kwargs, error, match", [
    (np.ones((3, 2, 2), np.float32), None, {}, TypeError, "torch.Tensor"),
    (torch.ones(3, 2, 2, dtype=torch.int32), None, {}, TypeError, "floating-point"),
    (torch.ones(1, 3, 2, 2), None, {}, ValueError, r"\(C, H, W\) or \(H, W\)"),
    (torch.ones(3, 0, 2), None, {}, ValueError, "H, W > 0"),
    (torch.ones(2, 2, 2), None, {}, ValueError, "channel_names is required"),
    (torch.ones(3, 2, 2), ["R", "G"], {}, ValueError, "2 names for an image with 3"),
    (torch.ones(2, 2, 2), ["R", "R"], {}, ValueError, "unique"),
    (torch.ones(3, 2, 2), None, {"pixel_type": "double"}, ValueError, "'float', 'half'"),
    (torch.full((3, 2, 2), 1e5), None, {"pixel_type": "half"}, ValueError, "HALF range"),
    (torch.ones(3, 2, 3), None, {"envmap": "latlong"}, ValueError, "W == 2H"),
    (torch.ones(3, 2, 4), None, {"envmap": "angular"}, ValueError, "'latlong', 'cube'"),
])
def test_write_exr_validation(tmp_path, image, names, kwargs, error, match):
    with pytest.raises(error, match=match):
        tio.write_exr(tmp_path / "bad.exr", image, names, **kwargs)
    assert os.listdir(tmp_path) == []


def test_write_exr_is_atomic(tmp_path, monkeypatch):
    path = tmp_path / "out.exr"
    tio.write_exr(path, torch.ones(3, 2, 4))
    before = path.read_bytes()

    class HalfWritingFile:  # writes part of a file, then fails like a full disk would
        def __init__(self, *args):
            pass

        def write(self, name):
            Path(name).write_bytes(b"\x76\x2f\x31\x01partial")
            raise OSError("disk full")

    monkeypatch.setattr(OpenEXR, "File", HalfWritingFile)
    with pytest.raises(OSError, match="disk full"):
        tio.write_exr(path, torch.zeros(3, 2, 4))
    with pytest.raises(OSError, match="disk full"):
        tio.write_exr(tmp_path / "new.exr", torch.zeros(3, 2, 4))
    monkeypatch.undo()
    assert sorted(os.listdir(tmp_path)) == ["out.exr"]  # no temp file, no new.exr
    assert path.read_bytes() == before  # the old file is untouched

    with pytest.raises(RuntimeError):  # a real failure inside the bindings
        tio.write_exr(tmp_path / "new.exr", torch.ones(3, 2, 4), header={"bad": object()})
    assert sorted(os.listdir(tmp_path)) == ["out.exr"]


def test_read_exr_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.exr"):
        tio.read_exr(tmp_path / "missing.exr")
    with pytest.raises(ValueError, match="not a regular file"):
        tio.read_exr(tmp_path)
    (tmp_path / "text.exr").write_text("hello")
    with pytest.raises(ValueError, match=r"text\.exr: not a readable OpenEXR"):
        tio.read_exr(tmp_path / "text.exr")
    tio.write_exr(tmp_path / "ok.exr", _image(3, 16, 32))
    data = (tmp_path / "ok.exr").read_bytes()
    (tmp_path / "cut.exr").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="cut.exr"):
        tio.read_exr(tmp_path / "cut.exr")


def test_nonfinite_pixels(tmp_path):
    img = torch.ones(3, 4, 8)
    img[0, 1, 1] = float("nan")
    img[1, 1, 1] = float("inf")
    img[2, 3, 5] = -float("inf")
    path = tmp_path / "nan.exr"
    tio.write_exr(path, img)
    msg = r"nan\.exr: 2 pixel\(s\) are not finite \(1 NaN, 2 inf values\)"
    with pytest.raises(ValueError, match=msg):
        tio.read_exr(path)
    with pytest.raises(ValueError, match=msg):
        tio.load_envmap(path)
    out = tio.read_exr(path, allow_nonfinite=True).pixels
    assert torch.equal(torch.isfinite(out), torch.isfinite(img))
    assert tio.load_envmap(path, allow_nonfinite=True).pixels.shape == (3, 4, 8)


# ---------------------------------------------------------------------------- Radiance
def _write_flat_hdr(path, rgbe_rows, orientation="-Y {h} +X {w}"):
    """A Radiance file with flat (non-RLE) RGBE pixels, written byte by byte."""
    px = np.asarray(rgbe_rows, np.uint8)
    h, w = px.shape[:2]
    head = ("#?RADIANCE\n# test\nFORMAT=32-bit_rle_rgbe\nEXPOSURE=2.5\n\n"
            + orientation.format(h=h, w=w) + "\n")
    Path(path).write_bytes(head.encode() + px.tobytes())


def test_read_hdr_decodes_rgbe_bin_centres(tmp_path):
    # (r, g, b, e) -> (m + 1/2) * 2**(e - 136), in R, G, B order (OpenCV gives BGR)
    _write_flat_hdr(tmp_path / "a.hdr", [[(128, 64, 0, 129), (0, 0, 0, 0)],
                                         [(3, 255, 200, 140), (255, 0, 0, 100)]])
    img, names, header = tio.read_hdr(tmp_path / "a.hdr")
    assert names == ["R", "G", "B"] and img.shape == (3, 2, 2) and img.dtype == torch.float32
    expect = {(0, 0): ((128.5, 64.5, 0.5), 129), (0, 1): ((0, 0, 0), None),
              (1, 0): ((3.5, 255.5, 200.5), 140), (1, 1): ((255.5, 0.5, 0.5), 100)}
    for (i, j), (m, e) in expect.items():
        scale = 0.0 if e is None else 2.0 ** (e - 136)
        assert img[:, i, j].tolist() == [v * scale for v in m]
    assert header["EXPOSURE"] == "2.5" and header["resolution"] == "-Y 2 +X 2"


def test_read_hdr_rle_round_trip_through_opencv(tmp_path):
    rgb = _image(3, 16, 32, seed=1).numpy() + 1e-3
    rgb[0, :2] *= 50  # R brighter than G, B in the top rows: checks the channel order
    ok, buf = cv2.imencode(".hdr", np.ascontiguousarray(rgb.transpose(1, 2, 0)[..., ::-1]))
    assert ok and buf[:2].tobytes() == b"#?"
    (tmp_path / "rle.hdr").write_bytes(buf.tobytes())
    out = tio.read_hdr(tmp_path / "rle.hdr").pixels
    rel = (out.numpy() - rgb) / rgb.max(axis=0, keepdims=True)
    assert out.shape == (3, 16, 32) and np.abs(rel).max() < 1 / 128  # 8-bit shared exponent
    env, layout = tio.load_envmap(tmp_path / "rle.hdr")
    assert layout == "latlong" and torch.equal(env, out)


def test_read_hdr_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.hdr"):
        tio.read_hdr(tmp_path / "nope.hdr")
    (tmp_path / "png.hdr").write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(64))
    with pytest.raises(ValueError, match=r"png\.hdr: not a Radiance"):
        tio.read_hdr(tmp_path / "png.hdr")
    _write_flat_hdr(tmp_path / "flip.hdr", [[(1, 1, 1, 128)]], orientation="+Y {h} +X {w}")
    with pytest.raises(ValueError, match="unsupported Radiance orientation"):
        tio.read_hdr(tmp_path / "flip.hdr")
    head = b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y 4 +X 4\n"
    (tmp_path / "empty.hdr").write_bytes(head)
    with pytest.raises(ValueError, match=r"empty\.hdr: the header claims a 4 x 4 image .*holds"
                                         rf" 0 bytes of pixel data \({len(head)} bytes in all\)"):
        tio.read_hdr(tmp_path / "empty.hdr")


# ---------------------------------------------------------------------------- env maps
def test_load_envmap_layouts(tmp_path):
    lat = _image(3, 4, 8)
    tio.write_exr(tmp_path / "lat.exr", lat)  # no envmap attribute: guessed from 2:1
    env, layout = tio.load_envmap(tmp_path / "lat.exr")
    assert layout == "latlong" and torch.equal(env, lat)

    rgba = torch.cat([lat, torch.ones(1, 4, 8)])
    tio.write_exr(tmp_path / "attr.exr", rgba, envmap="latlong", pixel_type="half")
    env, layout = tio.load_envmap(tmp_path / "attr.exr")
    assert layout == "latlong" and env.shape == (3, 4, 8)  # alpha dropped
    with pytest.raises(ValueError, match="contradicts the file's envmap attribute"):
        tio.load_envmap(tmp_path / "attr.exr", "angular")

    faces = torch.stack([torch.full((3, 5, 5), float(k)) + _image(3, 5, 5, k) for k in range(6)])
    strip = faces.transpose(0, 1).reshape(3, 30, 5)  # OpenEXR: faces stacked vertically
    tio.write_exr(tmp_path / "cube.exr", strip, envmap="cube")
    env, layout = tio.load_envmap(tmp_path / "cube.exr")
    assert layout == "cube" and torch.equal(env, faces)

    tio.write_exr(tmp_path / "sq.exr", _image(3, 6, 6))
    assert tio.load_envmap(tmp_path / "sq.exr", layout="angular").layout == "angular"
    with pytest.raises(ValueError, match=r"sq\.exr: cannot tell the layout of a 6 x 6.*"
                                         r"'latlong', 'angular', 'cube'"):
        tio.load_envmap(tmp_path / "sq.exr")


def test_load_envmap_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="gone.exr"):
        tio.load_envmap(tmp_path / "gone.exr")
    (tmp_path / "pic.png").write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(64))
    with pytest.raises(ValueError, match=r"pic\.png: not an OpenEXR or Radiance"):
        tio.load_envmap(tmp_path / "pic.png")
    (tmp_path / "passwd").write_bytes(b"SECRET:x:0:0\n")
    with pytest.raises(ValueError, match=r"expected a file starting with the OpenEXR magic "
                                         r"number 76 2f 31 01 or '#\?'") as e:
        tio.load_envmap(tmp_path / "passwd")
    assert "SECR" not in str(e.value)  # the expected format, never the file's first bytes
    _write_raw_exr(tmp_path / "rg.exr", {c: np.ones((4, 8), np.float32) for c in "RGZ"})
    with pytest.raises(ValueError, match=r"rg\.exr: no R, G, B .*\['R', 'G', 'Z'\]"):
        tio.load_envmap(tmp_path / "rg.exr")
    tio.write_exr(tmp_path / "lat.exr", _image(3, 4, 8))
    with pytest.raises(ValueError, match=r"layout must be one of \['latlong', 'angular', 'cube'\]"):
        tio.load_envmap(tmp_path / "lat.exr", "equirect")
    with pytest.raises(ValueError, match=r"lat\.exr: a 'angular' map needs W == H, got"):
        tio.load_envmap(tmp_path / "lat.exr", "angular")
    with pytest.raises(ValueError, match=r"lat\.exr: a 'cube' map needs H == 6W"):
        tio.load_envmap(tmp_path / "lat.exr", "cube")
    tio.write_exr(tmp_path / "sq.exr", _image(3, 6, 6))
    with pytest.raises(ValueError, match=r"sq\.exr: a 'latlong' map needs W == 2H"):
        tio.load_envmap(tmp_path / "sq.exr", "latlong")
    with pytest.raises(ValueError, match="applies to lat-long maps"):
        tio.load_envmap(tmp_path / "sq.exr", "angular", convention="openexr")
    with pytest.raises(ValueError, match=r"convention must be one of \['library', 'openexr'"):
        tio.load_envmap(tmp_path / "lat.exr", convention="opengl")


# ------------------------------------------------------------- windows, sizes, paths
def _write_windowed_exr(path, data, data_window, display_window):
    """Planes R, G, B (data (3, h, w)) with the given windows ((x0, y0), (x1, y1))."""
    _write_raw_exr(path, {c: np.ascontiguousarray(data[k]) for k, c in enumerate("RGB")},
                   {"type": OpenEXR.scanlineimage, "dataWindow": data_window,
                    "displayWindow": display_window})


def test_exr_data_window_inside_display_window_is_zero_filled(tmp_path):
    data = _image(3, 16, 32).numpy()
    path = tmp_path / "dw.exr"
    _write_windowed_exr(path, data, ((10, 5), (41, 20)), ((0, 0), (63, 31)))
    img = tio.read_exr(path)
    assert img.pixels.shape == (3, 32, 64)
    expected = torch.zeros(3, 32, 64)
    expected[:, 5:21, 10:42] = torch.from_numpy(data)
    assert torch.equal(img.pixels, expected)
    env, layout = tio.load_envmap(path)
    assert layout == "latlong" and torch.equal(env, expected)
    tio.write_exr(tmp_path / "back.exr", img.pixels, img.channels, header=img.header)
    back = tio.read_exr(tmp_path / "back.exr")  # written over the display window
    assert torch.equal(back.pixels, expected)
    assert [w.tolist() for w in back.header["dataWindow"]] == [[0, 0], [63, 31]]


def test_exr_overscan_is_cropped_and_offset_windows_are_both(tmp_path):
    data = _image(3, 20, 40).numpy()
    path = tmp_path / "over.exr"
    _write_windowed_exr(path, data, ((-4, -2), (35, 17)), ((0, 0), (31, 15)))
    env, layout = tio.load_envmap(path)
    assert layout == "latlong" and torch.equal(env, torch.from_numpy(data[:, 2:18, 4:36]))
    # a data window sticking out of one corner of a display window with its own origin
    _write_windowed_exr(path, data, ((100, 50), (139, 69)), ((110, 40), (141, 55)))
    img = tio.read_exr(path).pixels
    expected = torch.zeros(3, 16, 32)
    expected[:, 10:, :30] = torch.from_numpy(data[:, :6, 10:])
    assert torch.equal(img, expected)


def _patched_exr(tmp_path, name, data_window, h=16, w=32):
    """A small ZIP EXR whose header then claims another dataWindow (bytes patched)."""
    path = tmp_path / name
    tio.write_exr(path, _image(3, h, w))
    b = bytearray(path.read_bytes())
    key = b"dataWindow\x00box2i\x00" + struct.pack("<i", 16)
    i = b.index(key) + len(key)
    b[i:i + 16] = struct.pack("<4i", *data_window)
    path.write_bytes(bytes(b))
    return path


@pytest.fixture
def no_full_exr_read(monkeypatch):
    """Fail if OpenEXR is asked for pixels (not just the header): nothing is allocated."""
    real = OpenEXR.File

    def header_only(*args, **kwargs):
        if isinstance(args[0], str) and not kwargs.get("header_only"):  # (path, ...): a read
            raise AssertionError("pixels were read before the size was checked")
        return real(*args, **kwargs)

    monkeypatch.setattr(OpenEXR, "File", header_only)


@pytest.mark.parametrize("window, match", [
    ((0, 0, 40000, 20000), r"40001 x 20001 data window .*at least \d+ bytes.*holds only \d+"),
    ((0, 0, 3999999, 15), r"4000000 x 16 data window .*at least \d+ bytes.*holds only \d+"),
])
def test_exr_huge_claimed_size_is_refused_before_reading(tmp_path, no_full_exr_read, window,
                                                         match):
    path = _patched_exr(tmp_path, "huge.exr", window)
    with pytest.raises(ValueError, match=r"huge\.exr: .*" + match):
        tio.read_exr(path)
    with pytest.raises(ValueError, match=match):
        tio.load_envmap(path)


def test_exr_huge_display_window_hits_max_pixels(tmp_path, no_full_exr_read):
    path = tmp_path / "disp.exr"
    data = _image(3, 4, 8).numpy()
    _write_windowed_exr(path, data, ((0, 0), (7, 3)), ((0, 0), (39999, 19999)))
    with pytest.raises(ValueError, match=r"disp\.exr: .*40000 x 20000 display window "
                                         r"\(800000000 pixels\).*max_pixels=268435456"):
        tio.read_exr(path)


def test_max_pixels_is_a_way_out(tmp_path):
    tio.write_exr(tmp_path / "a.exr", _image(3, 16, 32))
    cv2.imwrite(str(tmp_path / "a.hdr"), np.ones((16, 32, 3), np.float32))
    for name in ("a.exr", "a.hdr"):
        with pytest.raises(ValueError, match=r"32 x 16 .*\(512 pixels\).*max_pixels=500"):
            tio.load_envmap(tmp_path / name, max_pixels=500)
        assert tio.load_envmap(tmp_path / name, max_pixels=None).pixels.shape == (3, 16, 32)
        assert tio.load_envmap(tmp_path / name, max_pixels=512).pixels.shape == (3, 16, 32)
    with pytest.raises(ValueError, match="max_pixels must be a positive int or None, got 0"):
        tio.read_exr(tmp_path / "a.exr", max_pixels=0)
    with pytest.raises(TypeError, match="max_pixels must be a positive int or None, got float"):
        tio.read_hdr(tmp_path / "a.hdr", max_pixels=1e6)


def test_exr_tiled_file_with_windows(tmp_path):
    data = _image(3, 20, 40).numpy()
    tiles = OpenEXR.TileDescription()
    tiles.xSize, tiles.ySize = 16, 8
    _write_raw_exr(tmp_path / "t.exr", {c: np.ascontiguousarray(data[k])
                                        for k, c in enumerate("RGB")},
                   {"type": OpenEXR.tiledimage, "tiles": tiles,
                    "dataWindow": ((0, 0), (39, 19)), "displayWindow": ((0, 2), (31, 17))})
    env, layout = tio.load_envmap(tmp_path / "t.exr")
    assert layout == "latlong" and torch.equal(env, torch.from_numpy(data[:, 2:18, :32]))


def _rle_hdr(path, h=16, w=32, seed=1):
    rgb = _image(3, h, w, seed=seed).numpy() + 1e-3
    ok, buf = cv2.imencode(".hdr", np.ascontiguousarray(rgb.transpose(1, 2, 0)[..., ::-1]))
    assert ok
    Path(path).write_bytes(buf.tobytes())
    return buf.tobytes()


def _with_resolution(data: bytes, old: str, new: str) -> bytes:
    assert data.count(old.encode()) == 1
    return data.replace(old.encode(), new.encode())


def test_read_hdr_header_claiming_one_row_less_is_refused(tmp_path):
    data = _rle_hdr(tmp_path / "ok.hdr")
    assert data[data.index(b"-Y 16 +X 32\n") + 12] == 2  # RLE scanlines follow
    (tmp_path / "short.hdr").write_bytes(_with_resolution(data, "-Y 16 +X 32", "-Y 15 +X 32"))
    with pytest.raises(ValueError, match=r"short\.hdr: the header claims 15 rows \('-Y 15 \+X 32'\)"
                                         r" but \d+ bytes follow them.*holds 16 rows"):
        tio.read_hdr(tmp_path / "short.hdr")
    (tmp_path / "long.hdr").write_bytes(_with_resolution(data, "-Y 16 +X 32", "-Y 17 +X 32"))
    with pytest.raises(ValueError, match=r"long\.hdr: the header claims 17 rows .* but the "
                                         r"file holds only 16 complete RLE scanlines"):
        tio.read_hdr(tmp_path / "long.hdr")
    rows = [[(128, 64, 0, 129)] * 4] * 3
    _write_flat_hdr(tmp_path / "flat.hdr", rows, orientation="-Y 2 +X {w}")
    with pytest.raises(ValueError, match=r"flat\.hdr: the header claims 4 x 2 pixels "
                                         r"\('-Y 2 \+X 4'\), 32 bytes of flat RGBE data, but "
                                         r"the file holds 48 bytes \(3 rows\)"):
        tio.read_hdr(tmp_path / "flat.hdr")
    assert tio.read_hdr(tmp_path / "ok.hdr").pixels.shape == (3, 16, 32)


def test_read_hdr_huge_claimed_size_is_refused_before_decoding(tmp_path, monkeypatch):
    data = _rle_hdr(tmp_path / "ok.hdr", 64, 128)
    (tmp_path / "huge.hdr").write_bytes(_with_resolution(data, "-Y 64 +X 128",
                                                         "-Y 30000 +X 30000"))

    def no_decode(*args):
        raise AssertionError("OpenCV was asked to decode before the size was checked")

    monkeypatch.setattr(cv2, "imdecode", no_decode)
    size = (tmp_path / "huge.hdr").stat().st_size
    with pytest.raises(ValueError, match=rf"huge\.hdr: the header claims a 30000 x 30000 image"
                                         rf" .*at least \d+ bytes of pixel data.*\({size} bytes"):
        tio.load_envmap(tmp_path / "huge.hdr")


def test_write_png_needs_a_png_path(tmp_path):
    img = torch.ones(3, 2, 4)
    for name in ("noext", "pic.jpg"):
        with pytest.raises(ValueError, match=rf"{name}: expected a \.png path"):
            tio.write_png(tmp_path / name, img)
    assert os.listdir(tmp_path) == []
    tio.write_png(tmp_path / "ok.PNG", img)
    assert (tmp_path / "ok.PNG").read_bytes()[:4] == b"\x89PNG"


def test_symlink_loop_and_broken_link_are_named(tmp_path):
    os.symlink(tmp_path / "b.exr", tmp_path / "a.exr")
    os.symlink(tmp_path / "a.exr", tmp_path / "b.exr")
    os.symlink(tmp_path / "gone.exr", tmp_path / "dangling.exr")
    for fn in (tio.read_exr, tio.read_hdr, tio.load_envmap):
        with pytest.raises(ValueError, match=r"a\.exr: symlink loop"):
            fn(tmp_path / "a.exr")
        with pytest.raises(FileNotFoundError, match=r"dangling\.exr: broken symbolic link"):
            fn(tmp_path / "dangling.exr")


def test_write_exr_sets_the_mode_without_touching_the_umask(tmp_path, monkeypatch):
    old = os.umask(0o027)
    try:
        def no_umask(mask):  # os.umask changes process-wide state: racy across threads
            raise AssertionError(f"write_exr called os.umask({mask:#o})")

        monkeypatch.setattr(os, "umask", no_umask)
        tio.write_exr(tmp_path / "m.exr", torch.ones(3, 2, 4))
        monkeypatch.undo()
    finally:
        os.umask(old)
    assert stat.S_IMODE(os.stat(tmp_path / "m.exr").st_mode) == 0o640
    assert os.listdir(tmp_path) == ["m.exr"]


def test_import_does_not_load_opencv_or_openexr():
    code = ("import sys, torch_sh, torch_sh.io; "
            "print(sorted({'cv2', 'OpenEXR'} & set(sys.modules)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, cwd=Path(__file__).resolve().parents[1])
    assert out.stdout.strip() == "[]"


# ---------------------------------------------------------------------------- frames
def test_frame_change_matrices():
    for name in tio.FRAMES:
        R = tio.frame_change(name)
        assert R.shape == (3, 3) and R.dtype == torch.float64
        torch.testing.assert_close(R @ R.T, torch.eye(3, dtype=torch.float64))
        assert torch.linalg.det(R).item() == pytest.approx(1.0)
    R = tio.frame_change("y_up", dtype=torch.float32)
    x, y, z = torch.eye(3)
    assert torch.equal(R @ y, z)  # file up -> library up
    assert torch.equal(R @ z, -y)
    assert torch.equal(R @ x, x)
    assert torch.equal(R @ torch.tensor([1.0, 2.0, 3.0]), torch.tensor([1.0, -3.0, 2.0]))
    assert torch.equal(tio.frame_change("openexr"), tio.frame_change("y_up"))
    assert torch.equal(tio.frame_change("z_up"), torch.eye(3, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"frame must be one of \['z_up', 'y_up', 'openexr'\]"):
        tio.frame_change("x_up")


def _library_dirs(h, w):
    """Library lat-long pixel centres (docs/conventions.md), (H, W, 3)."""
    theta = math.pi * (torch.arange(h, dtype=torch.float64) + 0.5) / h
    phi = 2 * math.pi * (torch.arange(w, dtype=torch.float64) + 0.5) / w
    t, p = torch.meshgrid(theta, phi, indexing="ij")
    return torch.stack([t.sin() * p.cos(), t.sin() * p.sin(), t.cos()], -1)


def _openexr_dirs(h, w):
    """ImfEnvmap.cpp's direction(): (sin lon cos lat, sin lat, cos lon cos lat), y up;
    pixel (0, 0) at latitude +pi/2, longitude +pi, read at pixel centres."""
    lat = math.pi / 2 - math.pi * (torch.arange(h, dtype=torch.float64) + 0.5) / h
    lon = math.pi - 2 * math.pi * (torch.arange(w, dtype=torch.float64) + 0.5) / w
    la, lo = torch.meshgrid(lat, lon, indexing="ij")
    return torch.stack([lo.sin() * la.cos(), la.sin(), lo.cos() * la.cos()], -1)


def _blender_dirs(h, w):
    """Cycles' equirectangular: u = (j + 1/2)/W, phi = pi - 2 pi u, theta from +z by row."""
    theta = math.pi * (torch.arange(h, dtype=torch.float64) + 0.5) / h
    phi = math.pi - 2 * math.pi * (torch.arange(w, dtype=torch.float64) + 0.5) / w
    t, p = torch.meshgrid(theta, phi, indexing="ij")
    return torch.stack([t.sin() * p.cos(), t.sin() * p.sin(), t.cos()], -1)


def test_openexr_direction_formula_matches_its_documented_axes():
    d = _openexr_dirs(2, 4)  # centres at lat +-pi/4, lon 3pi/4, pi/4, -pi/4, -3pi/4
    s = math.sqrt(0.5)
    torch.testing.assert_close(d[0, 1], torch.tensor([0.5, s, 0.5], dtype=torch.float64))
    assert (d[0, :, 1] > 0).all() and (d[1, :, 1] < 0).all()  # top half is +y
    assert d[0, 1, 0] > 0 and d[0, 2, 0] < 0  # longitude +pi/2 is +x, decreasing to the right


@pytest.mark.parametrize("convention, frame, file_dirs", [
    ("openexr", "openexr", _openexr_dirs), ("blender", "z_up", _blender_dirs)])
def test_latlong_to_library_is_the_exact_permutation_of_directions(convention, frame, file_dirs):
    h, w = 4, 8
    env = torch.arange(2 * h * w, dtype=torch.float64).reshape(2, 1, h, w)  # batched, C = 1
    out = tio.latlong_to_library(env, convention)
    assert out.shape == env.shape
    assert torch.equal(out.flatten().sort().values, env.flatten().sort().values)  # permutation
    R = tio.frame_change(frame)
    src = out[0, 0].long()  # index of the file pixel each library pixel came from
    d_file = file_dirs(h, w).reshape(-1, 3)[src.flatten()].reshape(h, w, 3)
    torch.testing.assert_close(d_file @ R.T, _library_dirs(h, w), rtol=0, atol=1e-12)
    torch.testing.assert_close(out[1], env[1, :, src // w, src % w], rtol=0, atol=0)
    assert torch.equal(tio.latlong_to_library(out, convention), env)  # its own inverse


def test_latlong_to_library_sun(tmp_path):
    # a sun at OpenEXR longitude +pi/2 (file +x), latitude pi/4 above the horizon
    h, w = 8, 16
    env = torch.zeros(3, h, w)
    d = _openexr_dirs(h, w)
    i, j = 1, 3  # lat = pi/2 - pi*1.5/8, lon = pi - 2pi*3.5/16
    env[:, i, j] = 1e5
    tio.write_exr(tmp_path / "sun.exr", env, envmap="latlong")
    lib, _ = tio.load_envmap(tmp_path / "sun.exr", convention="openexr")
    k = int(lib[0].flatten().argmax())
    d_lib = _library_dirs(h, w)[k // w, k % w]
    torch.testing.assert_close(d_lib, tio.frame_change("openexr") @ d[i, j])
    assert d_lib[2] > 0  # above the horizon stays above it: library +z is the file's up


def test_latlong_to_library_checks():
    env = torch.rand(3, 4, 8)
    assert tio.latlong_to_library(env, "library") is env
    with pytest.raises(ValueError, match="multiple of 4, got W = 6"):
        tio.latlong_to_library(torch.rand(3, 3, 6), "openexr")
    assert tio.latlong_to_library(torch.rand(3, 3, 6), "blender").shape == (3, 3, 6)
    with pytest.raises(ValueError, match=r"convention must be one of \['library', 'openexr', "
                                         r"'blender'\]"):
        tio.latlong_to_library(env, "equirect")
    with pytest.raises(ValueError, match=r"\(\.\.\., H, W\)"):
        tio.latlong_to_library(torch.rand(8), "openexr")


# ---------------------------------------------------------------------------- real data
from tests.conftest import ENVMAPS  # noqa: E402  (one definition of the folder)

# SOURCES.md: layout, W x H and the per-channel mean (R, G, B) over all pixels.
REAL = {
    "grace_probe.hdr": ("angular", 1000, 1000, (0.5334, 0.2887, 0.3565)),
    "rnl_probe.hdr": ("angular", 900, 900, (0.6496, 0.7205, 0.7562)),
    "campus_probe.hdr": ("angular", 640, 640, (1.5324, 1.9291, 2.0969)),
    "grace_latlong.exr": ("latlong", 1024, 512, (0.01961, 0.01177, 0.01571)),
    "venice_sunset_1k.hdr": ("latlong", 1024, 512, (0.4065, 0.4181, 0.5753)),
    "studio_small_03_1k.hdr": ("latlong", 1024, 512, (1.6418, 1.8882, 2.1333)),
}


def _real(name) -> Path:
    if not ENVMAPS.is_dir():
        pytest.skip(f"real environment maps not found at {ENVMAPS}")
    assert (ENVMAPS / name).is_file(), f"{name} missing from {ENVMAPS} (see its SOURCES.md)"
    return ENVMAPS / name


@pytest.mark.realdata
@pytest.mark.parametrize("name", sorted(REAL))
def test_real_envmaps_load(name):
    layout, w, h, mean = REAL[name]
    given = "angular" if layout == "angular" else None  # lat-long is recognised by shape
    env, got = tio.load_envmap(_real(name), given)
    assert got == layout and env.shape == (3, h, w) and env.dtype == torch.float32
    assert torch.isfinite(env).all() and (env >= 0).all()
    for value, ref in zip(env.double().mean(dim=(1, 2)).tolist(), mean):
        digit = 10.0 ** (math.floor(math.log10(ref)) - 2)  # 3 significant digits
        assert abs(value - ref) <= digit / 2, (name, value, ref)


@pytest.mark.realdata
def test_real_envmaps_folder_is_covered():
    _real("SOURCES.md")
    files = {p.name for p in ENVMAPS.iterdir() if p.suffix in (".exr", ".hdr")}
    assert files <= set(REAL), f"add these files to REAL: {sorted(files - set(REAL))}"


@pytest.mark.realdata
@pytest.mark.parametrize("name", ["venice_sunset_1k.hdr", "studio_small_03_1k.hdr"])
def test_real_polyhaven_up_is_top_row(name):
    # the sun / studio lights are above the horizon: rows run from the zenith (+z) down
    env, _ = tio.load_envmap(_real(name), convention="blender")
    row = int(env.sum(0).flatten().argmax()) // env.shape[-1]
    assert row < env.shape[-2] // 2


# --------------------------------------------------------------------------- cube maps
def _openexr_direction(face, x, y, S):
    """ImfEnvmap.cpp's CubeMap::direction for stored face pixel (column x, row y), written
    from its pixelPosition inverse: the reference for cube_to_library."""
    top = S - 1
    pif = {0: (top - y, x), 1: (top - y, top - x), 2: (x, top - y), 3: (x, y),
           4: (top - x, top - y), 5: (x, top - y)}[face]
    u, v = (pif[0] / top * 2 - 1, pif[1] / top * 2 - 1)
    one = torch.ones_like(u)
    return {0: (one, u, v), 1: (-one, u, v), 2: (u, one, v), 3: (u, -one, v),
            4: (u, v, one), 5: (u, v, -one)}[face]


def test_cube_to_library_follows_openexr_geometry():
    from torch_sh.io import cube_to_library, frame_change
    from torch_sh.projection import cube_directions

    S = 24
    a = torch.tensor([0.3, -0.5, 0.8], dtype=torch.float64)

    def g(d):  # a smooth function of the file-frame direction
        d = d / d.norm(dim=-1, keepdim=True)
        return torch.stack([1 + d @ a, (d[..., 1] + 0.5) ** 2, d[..., 0] * d[..., 2]], 0)

    c = torch.arange(S, dtype=torch.float64)
    y, x = torch.meshgrid(c, c, indexing="ij")
    faces = torch.stack([g(torch.stack(_openexr_direction(f, x, y, S), -1)) for f in range(6)])
    lib = cube_to_library(faces)
    d_lib = cube_directions(S)
    expected = g(d_lib @ frame_change("openexr")).permute(1, 0, 2, 3)  # (6, 3, S, S)
    err = (lib - expected).abs().max()
    assert err < 0.02, err  # bilinear reading of a quadratic: O(1/S²)
    # a 90° rotation of the frame: the file's up (+y) is the library's +z
    face_up = faces.new_zeros(6, 3, S, S)
    face_up[2] = 1.0  # OpenEXR +Y face lit
    out = cube_to_library(face_up)
    assert out[4].min() > 0.99 and out[5].max() < 1e-12  # library +Z lit, −Z dark


def test_cube_to_library_bad_input():
    from torch_sh.io import cube_to_library

    with pytest.raises(ValueError, match=r"\(\.\.\., 6, C, S, S\)"):
        cube_to_library(torch.zeros(5, 3, 4, 4))
    with pytest.raises(ValueError, match="one of"):
        cube_to_library(torch.zeros(6, 3, 4, 4), "blender")


def test_load_envmap_cube_with_openexr_convention(tmp_path):
    from torch_sh.io import cube_to_library

    S = 8
    strip = torch.rand(3, 6 * S, S)
    tio.write_exr(tmp_path / "c.exr", strip, envmap="cube")
    raw = tio.load_envmap(tmp_path / "c.exr")
    conv = tio.load_envmap(tmp_path / "c.exr", convention="openexr")
    assert raw.layout == conv.layout == "cube" and conv.pixels.shape == (6, 3, S, S)
    torch.testing.assert_close(conv.pixels, cube_to_library(raw.pixels))
    with pytest.raises(ValueError, match="applies to lat-long"):
        tio.load_envmap(tmp_path / "c.exr", convention="blender")
