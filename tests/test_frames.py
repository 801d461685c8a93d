"""Named map frames (torch_sh.frames): each frame checked against its renderer's own
direction → texture-coordinate formula, written here from the renderer's source."""

import math

import pytest
import torch

from torch_sh import Environment
from torch_sh.frames import MAP_FRAMES, resolve_frame, to_library
from torch_sh.io import frame_change, load_envmap, read_exr, write_exr
from torch_sh.maps import angular_directions, latlong_directions

TWO_PI = 2 * math.pi


def _atan2_01(y, x):
    """atan2 / 2π wrapped into [0, 1)."""
    return torch.remainder(torch.atan2(y, x) / TWO_PI, 1.0)


# (u, row) of a file direction d (N, 3) in each renderer's own coordinates; u in [0, 1)
# left to right, row in [0, 1) top to bottom of the stored image.
def _blender(d):  # Cycles direction_to_equirectangular: u = (atan2(y, x) − π) / −2π, z up
    x, y, z = d.unbind(-1)
    return torch.remainder((torch.atan2(y, x) - math.pi) / -TWO_PI, 1.0), \
        torch.acos(z.clamp(-1, 1)) / math.pi


def _mitsuba(d):  # Mitsuba 3 envmap: u = atan2(x, −z) / 2π, v = acos(y) / π (row 0 top)
    x, y, z = d.unbind(-1)
    return _atan2_01(x, -z), torch.acos(y.clamp(-1, 1)) / math.pi


def _threejs(d):  # three.js equirectUv: u = atan2(z, x)/2π + ½, v = asin(y)/π + ½ (flipY)
    x, y, z = d.unbind(-1)
    return torch.remainder(torch.atan2(z, x) / TWO_PI + 0.5, 1.0), \
        1 - (torch.asin(y.clamp(-1, 1)) / math.pi + 0.5)


def _unity(d):  # Unity ToRadialCoords, left-handed (z forward = −z of a right-handed y-up)
    x, y, z = d[..., 0], d[..., 1], -d[..., 2]
    u = torch.remainder(0.5 - torch.atan2(z, x) / TWO_PI, 1.0)
    v = 1.0 - torch.acos(y.clamp(-1, 1)) / math.pi       # texture v, 0 at the bottom row
    return u, 1 - v


UP = {"blender": "z_up", "mitsuba": "y_up", "threejs": "y_up", "unity": "y_up"}
RULE = {"blender": _blender, "mitsuba": _mitsuba, "threejs": _threejs, "unity": _unity}
FRAME = {"blender": "blender", "mitsuba": "mitsuba", "threejs": "threejs", "unity": "threejs"}


@pytest.mark.parametrize("renderer", sorted(RULE))
def test_latlong_frames_put_each_direction_where_the_renderer_reads_it(renderer):
    """A map coded by pixel index, turned into the library's frame: the library pixel of a
    world direction holds the file pixel the renderer reads for that direction (its
    formula, in its coordinates: d_file = Rᵀ d for the frame's up rotation R)."""
    H, W = 8, 16
    rows, cols = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    coded = torch.stack([rows, cols, rows * W + cols]).double() + 1    # (3, H, W)
    lib = to_library(coded, "latlong", FRAME[renderer])
    d = latlong_directions(H, W).reshape(-1, 3)              # library pixel centres, z up
    d_file = d @ frame_change(UP[renderer])                  # Rᵀ d, row vectors
    u, row = RULE[renderer](d_file)
    i, j = (row * H).floor().long(), (u * W).floor().long()
    assert torch.equal(lib.reshape(3, -1), coded[:, i, j])
    # the known directions: world up is the top row; the library's +x is ...
    up = torch.tensor([[0.0, 0, 1]], dtype=torch.float64) @ frame_change(UP[renderer])
    assert float(RULE[renderer](up)[1][0]) == 0.0
    centre = {"blender": "+x", "mitsuba": "+z", "threejs": "+x", "unity": "+x"}[renderer]
    axis = torch.tensor([[1.0, 0, 0]] if centre == "+x" else [[0.0, 0, 1]], dtype=torch.float64)
    assert float(RULE[renderer](axis)[0][0]) == 0.5   # ... the file's centre column


def _debevec_probe(S):
    """A probe coded by its direction (Debevec 1998, y up: centre +z, u = Dx r, v = Dy r,
    r = acos(Dz) / (π sin θ)): RGB = d + 1.5, black outside the disk."""
    c = (torch.arange(S, dtype=torch.float64) + 0.5) / S * 2 - 1
    v, u = -c[:, None].expand(S, S), c[None, :].expand(S, S)
    r = torch.hypot(u, v)
    theta, phi = math.pi * r.clamp(max=1), torch.atan2(v, u)
    d = torch.stack([theta.sin() * phi.cos(), theta.sin() * phi.sin(), theta.cos()])
    return (d + 1.5) * (r <= 1)


def test_debevec_probes_come_in_with_their_up_along_z():
    """A y-up probe in the debevec frame: the library probe's pixel of direction d holds
    the file's code of Rᵀ d (bilinear: within a texel's change of the code); the probe's
    up (+y) is the library's +z, its centre (+z) the library's −y."""
    S = 128
    probe = _debevec_probe(S)
    lib = to_library(probe.float(), "angular", "debevec").double()
    d, inside = angular_directions(S)
    d_file = d @ frame_change("y_up")                          # Rᵀ d, row vectors
    expect = d_file.permute(2, 0, 1) + 1.5                     # its code
    # away from both disks' rims (each read there mixes in the black outside)
    core = inside & (torch.acos(d[..., 2]) < 0.9 * math.pi) & (
        torch.acos(d_file[..., 2].clamp(-1, 1)) < 0.9 * math.pi)
    err = (lib - expect).abs().amax(0)[core]
    assert float(err.max()) < 4 * math.pi / S, float(err.max())
    env = Environment(probe, "angular", frame="debevec")
    up, ahead = env.radiance(torch.tensor([[0.0, 0, 1], [0, -1, 0]], dtype=torch.float64))[0]
    torch.testing.assert_close(up, torch.tensor([1.5, 2.5, 1.5], dtype=torch.float64),
                               atol=0.05, rtol=0)
    torch.testing.assert_close(ahead, torch.tensor([1.5, 1.5, 2.5], dtype=torch.float64),
                               atol=0.05, rtol=0)
    assert torch.equal(to_library(probe, "angular", "torch_sh"), probe)


def test_load_envmap_frames_and_auto(tmp_path):
    """frame= on load_envmap (default None: as stored) and Environment.load (default auto);
    auto: a torch_sh-written map keeps its pixels, an untagged lat-long map is Blender's,
    an untagged square probe Debevec's."""
    img = torch.rand(3, 8, 16) + 0.1
    write_exr(tmp_path / "ours.exr", img, envmap="latlong")
    write_exr(tmp_path / "theirs.exr", img)
    assert read_exr(tmp_path / "ours.exr").header["torch_sh:frame"] == "torch_sh"
    assert torch.equal(load_envmap(tmp_path / "ours.exr", frame="auto").pixels, img)
    blender = to_library(img, "latlong", "blender")
    assert torch.equal(load_envmap(tmp_path / "theirs.exr", frame="auto").pixels, blender)
    assert torch.equal(load_envmap(tmp_path / "theirs.exr").pixels, img)  # None: as stored
    env = Environment.load(tmp_path / "theirs.exr", frame="blender")
    assert torch.equal(env.image[0], blender)
    # Environment.load's default is auto: a Poly Haven map as Blender shows it
    assert torch.equal(Environment.load(tmp_path / "theirs.exr").image[0], blender)
    assert torch.equal(Environment.load(tmp_path / "ours.exr").image[0], img)
    assert torch.equal(Environment.load(tmp_path / "theirs.exr", frame=None).image[0], img)
    assert resolve_frame("auto", "angular") == "debevec"
    assert resolve_frame("auto", "cube") == "torch_sh"
    for frame in MAP_FRAMES:
        assert resolve_frame(frame, "latlong") == frame


def test_frame_errors_are_one_line(tmp_path):
    img = torch.rand(3, 8, 8)
    write_exr(tmp_path / "x.exr", torch.rand(3, 4, 8))
    with pytest.raises(ValueError, match=r"the blender frame has no angular maps; the "
                                         r"frames of angular maps: \['torch_sh', 'debevec'\]"):
        to_library(img, "angular", "blender")
    with pytest.raises(ValueError, match="frame must be one of"):
        to_library(img, "angular", "Blender")
    with pytest.raises(ValueError, match="the debevec frame has no latlong maps"):
        Environment(torch.rand(3, 8, 16), frame="debevec")
    with pytest.raises(ValueError, match="not both"):
        load_envmap(tmp_path / "x.exr", frame="blender", convention="blender")


def test_latlong_frames_are_differentiable():
    img = torch.rand(3, 4, 8, dtype=torch.float64, requires_grad=True)
    for frame in ("blender", "mitsuba", "threejs"):
        assert torch.autograd.gradcheck(lambda x, f=frame: to_library(x, "latlong", f), (img,))
    probe = torch.rand(3, 8, 8, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: to_library(x, "angular", "debevec"), (probe,))
