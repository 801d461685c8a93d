"""torch_sh.data: G-buffer files in renderers' channel names, cameras, datasets, manifests."""

import json

import numpy as np
import OpenEXR
import pytest
import torch
from torch.nn import functional as F
from torch.utils.data import DataLoader

from torch_sh.data import (
    FIELDS,
    PRESETS,
    EnvironmentDataset,
    GBufferDataset,
    camera_from_blender,
    collate_gbuffers,
    geometry_from_depth,
    pairs,
    parse_channels,
    read_camera,
    read_gbuffer,
    read_manifest,
)

H, W = 4, 5


def write(path, planes: dict):
    """An OpenEXR file holding ``planes`` {name: (H, W) array} as FLOAT channels."""
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    OpenEXR.File(header, {k: np.ascontiguousarray(v, np.float32) for k, v in planes.items()}
                 ).write(str(path))
    return path


def scene(seed=0):
    """Per-pixel float32 values: unit normals (pixel (0, 0) background), colours, ids."""
    g = torch.Generator().manual_seed(seed)
    n = F.normalize(torch.randn(3, H, W, generator=g), dim=0)
    n[:, 0, 0] = 0
    return {"normal": n, "albedo": torch.rand(3, H, W, generator=g),
            "specular": torch.rand(3, H, W, generator=g),
            "view": F.normalize(torch.randn(3, H, W, generator=g), dim=0),
            "roughness": torch.rand(1, H, W, generator=g),
            "material": torch.randint(0, 7, (1, H, W), generator=g).float(),
            "alpha": (torch.rand(1, H, W, generator=g) > 0.3).float()}


def planes(s, names: dict) -> dict:
    """{channel name: plane} for the fields of ``s`` under ``names`` {field: [channels]}."""
    return {c: s[f][i].numpy() for f, cs in names.items() for i, c in enumerate(cs)}


def covered(s):
    """The expected EXR mask: alpha > 0 where the normal is non-zero, ``(1, 1, H, W)``."""
    return ((s["alpha"][0] > 0) & (s["normal"].abs().sum(0) > 0))[None, None]


def check_fields(gb, s, fields):
    for f in fields:
        assert torch.equal(getattr(gb, f), s[f][None]), f


# ----------------------------------------------------------------------------- channels
def test_torch_sh_preset_reads_back_exactly(tmp_path):
    s = scene()
    names = {f: PRESETS["torch_sh"][f][0] for f in ("normal", "albedo", "specular", "view",
                                                   "roughness", "material")}
    gb = read_gbuffer(write(tmp_path / "g.exr", planes(s, names)))
    check_fields(gb, s, ("normal", "albedo", "specular", "view", "roughness"))
    assert gb.material.dtype == torch.int64 and gb.material.shape == (1, 1, H, W)
    assert torch.equal(gb.material, s["material"][None].long())
    assert torch.equal(gb.mask, (s["normal"].abs().sum(0) > 0)[None, None])
    assert not gb.mask[0, 0, 0, 0] and gb.position is None


@pytest.mark.parametrize("layer", ["ViewLayer", "My Layer"])
def test_blender_multilayer_any_view_layer(tmp_path, layer):
    s = scene(1)
    names = {"normal": ["Normal.X", "Normal.Y", "Normal.Z"],
             "albedo": ["DiffCol.R", "DiffCol.G", "DiffCol.B"],
             "specular": ["GlossCol.R", "GlossCol.G", "GlossCol.B"],
             "material": ["IndexMA.X"], "alpha": ["Combined.A"]}
    names = {f: [f"{layer}.{c}" for c in cs] for f, cs in names.items()}
    p = planes(s, names)
    p[f"{layer}.Combined.R"] = np.ones((H, W))
    gb = read_gbuffer(write(tmp_path / "b.exr", p), "blender")
    check_fields(gb, s, ("normal", "albedo", "specular"))
    assert torch.equal(gb.material, s["material"][None].long())
    assert torch.equal(gb.mask, covered(s))  # alpha > 0 where there is a normal
    assert not torch.equal(gb.mask, (s["normal"].abs().sum(0) > 0)[None, None])
    assert gb.view is None and gb.roughness is None


def test_opaque_film_alpha_does_not_unmask_the_background(tmp_path):
    """Without Film > Transparent Blender writes Combined.A = 1 everywhere: pixels with no
    normal (the background) stay masked out."""
    s = scene(7)
    p = planes(s, {"normal": ["ViewLayer.Normal.X", "ViewLayer.Normal.Y", "ViewLayer.Normal.Z"]})
    p["ViewLayer.Combined.A"] = np.ones((H, W))
    gb = read_gbuffer(write(tmp_path / "opaque.exr", p), "blender")
    assert torch.equal(gb.mask, (s["normal"].abs().sum(0) > 0)[None, None])
    assert not gb.mask[0, 0, 0, 0]


def test_blender_file_output_names_without_prefix(tmp_path):
    """The compositor's File Output node: no view layer, float sockets as ``.V``."""
    s = scene(2)
    p = planes(s, {"normal": ["Normal.X", "Normal.Y", "Normal.Z"], "material": ["IndexMA.V"],
                   "alpha": ["Image.A"], "roughness": ["Roughness.V"]})
    gb = read_gbuffer(write(tmp_path / "f.exr", p), "blender")
    check_fields(gb, s, ("normal", "roughness"))
    assert torch.equal(gb.material, s["material"][None].long())
    assert torch.equal(gb.mask, covered(s))
    assert not torch.equal(gb.mask, (s["normal"].abs().sum(0) > 0)[None, None])


def test_blender_ambiguous_view_layer_is_an_error_unless_picked(tmp_path):
    s = scene(3)
    p = {**planes(s, {"normal": ["A.Normal.X", "A.Normal.Y", "A.Normal.Z"]}),
         **planes(scene(4), {"normal": ["B.Normal.X", "B.Normal.Y", "B.Normal.Z"]})}
    path = write(tmp_path / "two.exr", p)
    with pytest.raises(ValueError, match=r"several view layers \['A', 'B'\].*blender:LAYER"):
        read_gbuffer(path, "blender")
    check_fields(read_gbuffer(path, "blender:A"), s, ("normal",))


def test_explicit_mapping_string_and_dict(tmp_path):
    s = scene(5)
    names = {"normal": ["nrm.x", "nrm.y", "nrm.z"], "albedo": ["base.r", "base.g", "base.b"],
             "material": ["matid"], "mask": ["cov"]}
    path = write(tmp_path / "m.exr", planes({**s, "mask": s["alpha"]}, names))
    text = " ".join(f"{f}={','.join(c)}" for f, c in names.items())
    assert parse_channels(text) == names
    for channels in (text, names, {f: ",".join(c) for f, c in names.items()}):
        gb = read_gbuffer(path, channels)
        check_fields(gb, s, ("normal", "albedo"))
        assert torch.equal(gb.material, s["material"][None].long())
        assert torch.equal(gb.mask, covered(s))


def test_parse_channels_semicolons_allow_spaces_in_names():
    got = parse_channels("normal=VL.Denoising Normal.X,VL.Denoising Normal.Y,"
                         "VL.Denoising Normal.Z; depth=VL.Depth.Z")
    assert got == {"normal": [f"VL.Denoising Normal.{a}" for a in "XYZ"],
                   "depth": ["VL.Depth.Z"]}


@pytest.mark.parametrize("text, needle", [
    ("normal", "not FIELD=CHANNEL"),
    ("normal=", "not FIELD=CHANNEL"),
    ("normals=a,b,c", "unknown field 'normals'"),
    ("normal=a,b", r"takes \(3,\) channel\(s\), got 2"),
    ("normal=a,,c", "non-empty channel names"),
    ("normal=a,b,c normal=d,e,f", "twice"),
    ("   ", "empty"),
])
def test_parse_channels_errors(text, needle):
    with pytest.raises(ValueError, match=needle):
        parse_channels(text)


def test_unknown_preset_is_an_error(tmp_path):
    path = write(tmp_path / "g.exr", planes(scene(), {"normal": ["N.x", "N.y", "N.z"]}))
    with pytest.raises(ValueError, match=r"preset \['torch_sh', 'blender'\]"):
        read_gbuffer(path, "cycles")


def test_missing_channels_are_named_with_the_files_channels(tmp_path):
    path = write(tmp_path / "rgb.exr", {"R": np.ones((H, W)), "G": np.ones((H, W))})
    with pytest.raises(ValueError, match=r"rgb.exr: missing normal channels \['N.x', 'N.y', "
                                         r"'N.z'\]; the file has \['R', 'G'\]"):
        read_gbuffer(path)
    with pytest.raises(ValueError, match=r"missing channels \{'albedo': \['a.R', 'a.G', "
                                         r"'a.B'\]\}; the file has \['R', 'G'\]"):
        read_gbuffer(path, "normal=R,G,G albedo=a.R,a.G,a.B")


def test_material_ids_must_be_integers(tmp_path):
    s = scene()
    p = planes(s, {"normal": ["N.x", "N.y", "N.z"]})
    p["material"] = np.full((H, W), 4 - 1e-5)  # an id a float pipeline left a hair below 4
    assert (read_gbuffer(write(tmp_path / "g.exr", p)).material == 4).all()
    p["material"] = np.full((H, W), 2.5)
    with pytest.raises(ValueError, match="material ids must be integers"):
        read_gbuffer(write(tmp_path / "g.exr", p))


# ----------------------------------------------------------------------------- .pt
@pytest.mark.parametrize("batched", [False, True])
def test_pt_chw_and_bchw(tmp_path, batched):
    s = scene(6)
    data = {k: s[k] for k in ("normal", "albedo", "view")}
    data["material"] = s["material"].long()
    data["mask"] = s["alpha"].bool()
    if batched:
        data = {k: torch.stack([v, v]) for k, v in data.items()}
    torch.save(data, tmp_path / "g.pt")
    gb = read_gbuffer(tmp_path / "g.pt")
    for k, v in data.items():
        assert torch.equal(getattr(gb, k), v if batched else v[None]), k
    assert gb.material.dtype == torch.int64 and gb.batch == (2 if batched else 1)


def test_pt_unknown_key_is_an_error(tmp_path):
    torch.save({"normals": torch.ones(3, H, W)}, tmp_path / "g.pt")
    with pytest.raises(ValueError, match=r"unknown keys \['normals'\]"):
        read_gbuffer(tmp_path / "g.pt")


# ----------------------------------------------------------------------------- cameras
def look_at(eye, target):
    """OpenCV camera-to-world 4 x 4 (x right, y down, z forward) in a z-up world."""
    eye, target = torch.tensor(eye, dtype=torch.float64), torch.tensor(target, dtype=torch.float64)
    f = F.normalize(target - eye, dim=0)
    r = F.normalize(torch.linalg.cross(f, torch.tensor([0., 0, 1], dtype=torch.float64)), dim=0)
    M = torch.eye(4, dtype=torch.float64)
    M[:3, 0], M[:3, 1], M[:3, 2], M[:3, 3] = r, torch.linalg.cross(f, r), f, eye
    return M


def pose(cam):
    return torch.tensor(cam["cam_to_world"], dtype=torch.float64)


def rays(cam, h, w):
    """World-space ray directions (with unit camera-z component) ``(3, h, w)``."""
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float64),
                          torch.arange(w, dtype=torch.float64), indexing="ij")
    d = torch.stack([(u - cam["cx"]) / cam["fx"], (v - cam["cy"]) / cam["fy"],
                     torch.ones_like(u)])
    return torch.einsum("ij,jhw->ihw", pose(cam)[:3, :3], d), d


def camera(h, w, eye, target, **extra):
    return {"fx": 1.1 * w, "fy": 1.1 * w, "cx": (w - 1) / 2 + 0.7, "cy": (h - 1) / 2 - 0.4,
            "cam_to_world": look_at(eye, target).tolist(), **extra}


def plane_depth(cam, h, w, p0, n):
    """Analytic z-depth of the plane through ``p0`` with normal ``n`` (toward the camera)."""
    d, d_cam = rays(cam, h, w)
    C = pose(cam)[:3, 3]
    p0, n = torch.tensor(p0, dtype=torch.float64), torch.tensor(n, dtype=torch.float64)
    t = torch.einsum("i,i->", n, p0 - C) / torch.einsum("i,ihw->hw", n, d)
    return t, C[:, None, None] + t * d, d_cam


def test_normals_and_views_from_z_depth_of_a_plane(tmp_path):
    h, w = 24, 32
    cam = camera(h, w, (0.4, -5.0, 2.0), (0.0, 0.0, 0.3))
    n = F.normalize(torch.tensor([0.3, -0.8, 0.5], dtype=torch.float64), dim=0)
    z, P, _ = plane_depth(cam, h, w, (0.1, 0.2, 0.3), n.tolist())
    path = write(tmp_path / "plane.exr", {"ViewLayer.Depth.Z": z.numpy()})
    gb = read_gbuffer(path, "blender", camera=cam)
    C = pose(cam)[:3, 3]
    assert gb.mask.all()  # every depth valid: no pixel masked, borders included
    err = (gb.normal[0].double() - n[:, None, None]).norm(dim=0)
    assert err[1:-1, 1:-1].max() < 1e-3
    view = F.normalize(C[:, None, None] - P, dim=0)
    assert (gb.view[0].double() - view).norm(dim=0).max() < 1e-5
    assert (gb.position[0].double() - P).abs().max() < 1e-5


def sphere_scene(h, w, cam, S, r, kind):
    d, d_cam = rays(cam, h, w)
    C = pose(cam)[:3, 3]
    oc = (C - torch.tensor(S, dtype=torch.float64))[:, None, None]
    a, b, c = (d * d).sum(0), 2 * (d * oc).sum(0), (oc * oc).sum() - r * r
    disc = b * b - 4 * a * c
    hit = disc > 0
    t = torch.where(hit, (-b - disc.clamp(min=0).sqrt()) / (2 * a), torch.zeros_like(a))
    P = C[:, None, None] + t * d
    depth = t if kind == "z" else t * d_cam.norm(dim=0)
    depth = torch.where(hit, depth, torch.full_like(depth, 1e10))  # Cycles' background
    normal = F.normalize(P - torch.tensor(S, dtype=torch.float64)[:, None, None], dim=0)
    return depth, P, normal, hit


@pytest.mark.parametrize("kind", ["z", "distance"])
def test_normals_and_views_from_depth_of_a_sphere(kind):
    h, w = 128, 128  # the sphere's radius is ~50 pixels: Sobel's error ~ (pixel / radius)²
    cam = camera(h, w, (1.5, -2.0, 1.2), (0.1, 0.0, 0.2), depth=kind)
    depth, P, n, hit = sphere_scene(h, w, cam, (0.1, 0.0, 0.2), 1.0, kind)
    geo = geometry_from_depth(depth[None, None], cam)
    C = pose(cam)[:3, 3]
    view = F.normalize(C[:, None, None] - P, dim=0)
    # interior: two pixels inside the silhouette and not grazing (cos > 0.7)
    inner = -F.max_pool2d(-hit[None, None].double(), 5, 1, 2)[0, 0] > 0.5
    inner &= (n * view).sum(0) > 0.7
    assert inner.sum() > 3000
    assert (geo["normal"][0] - n).norm(dim=0)[inner].max() < 1e-3
    assert (geo["view"][0] - view).norm(dim=0)[hit].max() < 1e-9
    assert (geo["position"][0] - P).norm(dim=0)[hit].max() < 1e-9
    assert torch.equal(geo["valid"][0, 0], hit)
    assert torch.equal(geo["mask"][0, 0], erode(hit))  # the Sobel stencil inside the sphere
    assert (geo["normal"][0][:, ~erode(hit)] == 0).all() and (geo["view"][0][:, ~hit] == 0).all()


def erode(m):
    """Pixels whose 3 x 3 neighbourhood (inside the image) is all in ``m`` ``(H, W)``."""
    return -F.max_pool2d(-m[None, None].double(), 3, 1, 1)[0, 0] > 0.5


def test_read_gbuffer_masks_what_depth_cannot_give(tmp_path):
    """Derived normals need the 3 x 3 stencil on the surface; a file's normals only need
    the pixel's own depth (for the view)."""
    h = w = 24
    cam = camera(h, w, (1.5, -2.0, 1.2), (0.1, 0.0, 0.2))
    depth, _, n, hit = sphere_scene(h, w, cam, (0.1, 0.0, 0.2), 1.0, "z")
    p = {"ViewLayer.Depth.Z": depth.numpy()}
    gb = read_gbuffer(write(tmp_path / "d.exr", p), "blender", camera=cam)
    assert torch.equal(gb.mask[0, 0], erode(hit)) and erode(hit).sum() > 50
    n = torch.where(hit, n, 0.0)
    p.update({f"ViewLayer.Normal.{a}": n[i].numpy() for i, a in enumerate("XYZ")})
    gb = read_gbuffer(write(tmp_path / "dn.exr", p), "blender", camera=cam)
    assert torch.equal(gb.mask[0, 0], hit) and torch.equal(gb.normal[0], n.float())


def test_inf_depth_background_is_read_as_background(tmp_path):
    """Renderers write ``inf`` depth where no surface is hit: read_gbuffer takes it as
    background, the same G-buffer as with Cycles' 1e10, and every field is finite."""
    h = w = 24
    cam = camera(h, w, (1.5, -2.0, 1.2), (0.1, 0.0, 0.2))
    depth, _, _, hit = sphere_scene(h, w, cam, (0.1, 0.0, 0.2), 1.0, "z")
    far = read_gbuffer(write(tmp_path / "far.exr", {"Z": depth.numpy()}), camera=cam)
    inf = torch.where(hit, depth, torch.tensor(float("inf"), dtype=depth.dtype))
    gb = read_gbuffer(write(tmp_path / "inf.exr", {"Z": inf.numpy()}), camera=cam)
    assert torch.equal(gb.mask[0, 0], erode(hit))
    for f in ("normal", "view", "position", "mask"):
        assert torch.equal(getattr(gb, f), getattr(far, f)), f


def test_nonfinite_values_outside_the_mask_are_zeroed_inside_refused(tmp_path):
    """NaN normals (not covered) and NaN/inf colours of background pixels read as 0; a
    covered pixel that is not finite is refused, naming the field and the pixel, with
    advice a reader of a file can follow (no ``allow_nonfinite``)."""
    s = scene()
    names = PRESETS["torch_sh"]
    p = planes(s, {k: names[k][0] for k in ("normal", "albedo")})
    p["N.x"][1, 2] = np.nan  # the normal of pixel (1, 2) is junk: not covered
    p["albedo.R"][1, 2] = np.inf
    p["albedo.G"][0, 0] = np.nan  # (0, 0) is background
    gb = read_gbuffer(write(tmp_path / "bg.exr", p))
    assert not gb.mask[0, 0, 1, 2] and not gb.mask[0, 0, 0, 0]
    assert torch.isfinite(gb.normal).all() and torch.isfinite(gb.albedo).all()
    assert gb.albedo[0, :, 1, 2].tolist() == [0.0, s["albedo"][1, 1, 2].item(),
                                              s["albedo"][2, 1, 2].item()]
    p["albedo.B"][3, 4] = np.nan  # covered
    with pytest.raises(ValueError, match=r"albedo is not finite .* 1 covered pixel\(s\), "
                                         r"the first at row 3, column 4; fix the file") as e:
        read_gbuffer(write(tmp_path / "fg.exr", p))
    assert "allow_nonfinite" not in str(e.value)
    # .pt files alike: a NaN albedo on the surface was read as is (NaN renders)
    albedo = s["albedo"].clone()
    albedo[0, 2, 2] = float("nan")
    torch.save({"normal": s["normal"], "albedo": albedo}, tmp_path / "g.pt")
    with pytest.raises(ValueError, match="albedo is not finite"):
        read_gbuffer(tmp_path / "g.pt")


def test_geometry_from_depth_gradcheck():
    cam = camera(5, 6, (0.0, -3.0, 1.0), (0.0, 0.0, 0.0), depth="distance")
    depth = (3 + torch.rand(1, 1, 5, 6, dtype=torch.float64)).requires_grad_()
    for k in ("normal", "position", "view"):
        assert torch.autograd.gradcheck(lambda d, k=k: geometry_from_depth(d, cam)[k], (depth,))


def test_camera_json_file_and_r_t_form(tmp_path):
    cam = camera(4, 5, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0))
    (tmp_path / "c.json").write_text(json.dumps(cam))
    a = read_camera(tmp_path / "c.json")
    M = pose(cam)
    b = read_camera({**{k: cam[k] for k in ("fx", "fy", "cx", "cy")},
                     "R": M[:3, :3].tolist(), "t": M[:3, 3].tolist()})
    assert torch.equal(a.K, b.K) and torch.equal(a.cam_to_world, b.cam_to_world)
    assert a.K[0, 0] == cam["fx"] and a.K[1, 2] == cam["cy"] and a.depth == "z"


@pytest.mark.parametrize("change, needle", [
    ({"fx": None}, r"missing \['fx'\]"),
    ({"fov": 1.0}, r"unknown keys \['fov'\]"),
    ({"cam_to_world": None}, "the pose is missing"),
    ({"cam_to_world": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]},
     "not a rotation"),
    ({"depth": "planar"}, "depth must be 'z' or 'distance'"),
    ({"fy": -1.0}, "fx, fy must be > 0"),
    ({"width": 5}, r"missing \['height'\]"),
])
def test_camera_errors(change, needle):
    cam = camera(4, 5, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0))
    cam.update(change)
    cam = {k: v for k, v in cam.items() if v is not None}
    with pytest.raises(ValueError, match=needle):
        read_camera(cam)


_IDENTITY = '"R": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]'


@pytest.mark.parametrize("text, needle", [
    ('{"fx": 2, "fy": 2, "cx": 1, "cy": 1, %s, "t": [NaN, 0, 0]}' % _IDENTITY,
     "pose must be finite"),
    ('{"fx": 2, "fy": 2, "cx": 1, "cy": 1, %s, "t": [0, Infinity, 0]}' % _IDENTITY,
     "pose must be finite"),
    ('{"fx": 2, "fy": 2, "cx": 1, "cy": 1, "cam_to_world": [[1, 0, 0, 0], [0, 1, 0, NaN], '
     '[0, 0, 1, 0], [0, 0, 0, 1]]}', "pose must be finite"),
    ('{"fx": 2, "fy": 2, "cx": 1, "cy": 1, %s, "t": [0, 0, 0], "width": 1e999, '
     '"height": 4}' % _IDENTITY, r"width must be an integer in \[1, 2\*\*31 - 1\], got inf"),
    ('{"fx": 2, "fy": 2, "cx": 1, "cy": 1, %s, "t": [0, 0, 0], "width": 6.5, '
     '"height": 4}' % _IDENTITY, "width must be an integer"),
    ('{"fx": 2, "fy": 2, "cx": 1, "cy": 1, %s, "t": [0, 0, 0], "width": 6, '
     '"height": 0}' % _IDENTITY, "height must be an integer"),
    ('{"fx": 1%s, "fy": 2, "cx": 1, "cy": 1, %s, "t": [0, 0, 0]}' % ("0" * 400, _IDENTITY),
     "fx is out of the float range"),
    ('{"fx": true, "fy": 2, "cx": 1, "cy": 1, %s, "t": [0, 0, 0]}' % _IDENTITY,
     "fx must be a number"),
    ("[" * 100000 + "]" * 100000, "nested too deeply"),
    ('{"fx": 1%s}' % ("0" * 5000), "thousands of digits"),
])
def test_camera_json_non_finite_overflowing_and_deep_are_refused(tmp_path, text, needle):
    """Each is one ValueError naming the file: never a camera with a NaN centre (every view
    NaN), an OverflowError or a RecursionError."""
    (tmp_path / "c.json").write_text(text)
    with pytest.raises(ValueError, match=needle) as e:
        read_camera(tmp_path / "c.json")
    assert str(e.value).startswith(str(tmp_path / "c.json"))
    assert "set_int_max_str_digits" not in str(e.value)  # advice a user cannot follow


def test_camera_size_must_match_the_depth_map():
    cam = camera(4, 5, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0), width=5, height=4)
    with pytest.raises(ValueError, match="camera is for 5 x 4 images, the depth map is 6 x 4"):
        geometry_from_depth(torch.ones(1, 1, 4, 6), cam)


def test_camera_from_blender_projects_like_blender():
    """Blender camera at the origin, unrotated: looks down world −z, image up is world +y.
    A point on the frustum's right edge lands on the last column's outer edge."""
    w, h, lens, sensor = 64, 48, 50.0, 36.0
    cam = read_camera(camera_from_blender(torch.eye(4).tolist(), lens, sensor, w, h))
    M = cam.cam_to_world

    def project(X):
        x = M[:3, :3].T @ (torch.tensor(X, dtype=torch.float64) - M[:3, 3])
        uvw = cam.K @ x
        return (uvw[:2] / uvw[2]).tolist()

    u, v = project([0.0, 0.0, -5.0])
    assert (u, v) == pytest.approx(((w - 1) / 2, (h - 1) / 2))
    u, _ = project([5.0 * (sensor / 2) / lens, 0.0, -5.0])  # half the sensor: right edge
    assert u == pytest.approx(w - 0.5)
    _, v = project([0.0, 1.0, -5.0])
    assert v < (h - 1) / 2  # world +y (Blender's image up) is up in the image
    shifted = camera_from_blender(torch.eye(4).tolist(), lens, sensor, w, h, shift_x=0.5)
    assert shifted["cx"] == pytest.approx(-0.5)  # the optical axis at the left image edge


# ----------------------------------------------------------------------------- datasets
def four_gbuffers(tmp_path):
    for i in range(4):
        s = scene(10 + i)
        write(tmp_path / f"g{i}.exr", planes(s, {"normal": ["N.x", "N.y", "N.z"],
                                               "albedo": ["albedo.R", "albedo.G", "albedo.B"]}))
    return tmp_path


def test_dataloader_with_workers_returns_every_item(tmp_path):
    ds = GBufferDataset(four_gbuffers(tmp_path))
    assert len(ds) == 4 and [p.rsplit("/", 1)[1] for p in ds.paths] == [
        f"g{i}.exr" for i in range(4)]
    loader = DataLoader(ds, batch_size=2, num_workers=2, collate_fn=collate_gbuffers)
    batches = list(loader)
    assert [n for b in batches for n in b["name"]] == ["g0", "g1", "g2", "g3"]
    normals = torch.cat([b["gbuffer"]["normal"] for b in batches])
    for i in range(4):
        assert torch.equal(normals[i], scene(10 + i)["normal"])
    assert set(batches[0]["gbuffer"]) == {"normal", "albedo", "mask"}


def test_dataset_sources_glob_list_and_errors(tmp_path):
    four_gbuffers(tmp_path)
    assert len(GBufferDataset(str(tmp_path / "g[12].exr"))) == 2
    assert GBufferDataset([tmp_path / "g3.exr"])[0]["name"] == "g3"
    with pytest.raises(FileNotFoundError, match="nope.exr"):
        GBufferDataset([tmp_path / "nope.exr"])
    with pytest.raises(ValueError, match="no files"):
        GBufferDataset(str(tmp_path / "*.pt"))
    with pytest.raises(ValueError, match="preset"):
        GBufferDataset(tmp_path, channels="cycles")


def test_collate_refuses_unequal_sizes(tmp_path):
    write(tmp_path / "a.exr", planes(scene(), {"normal": ["N.x", "N.y", "N.z"]}))
    write(tmp_path / "b.exr", {c: np.ones((H + 1, W)) for c in ("N.x", "N.y", "N.z")})
    ds = GBufferDataset(tmp_path)
    with pytest.raises(ValueError, match="batch only equal sizes"):
        collate_gbuffers([ds[0], ds[1]])


def test_per_file_camera_callable(tmp_path):
    h, w = 6, 8
    cam = camera(h, w, (0.0, -4.0, 1.0), (0.0, 0.0, 0.0))
    z, _, _ = plane_depth(cam, h, w, (0.0, 0.0, 0.0), [0.0, -1.0, 0.0])
    write(tmp_path / "f.exr", {"Z": z.numpy()})
    (tmp_path / "f.json").write_text(json.dumps(cam))
    item = GBufferDataset(tmp_path, camera=_sidecar)[0]
    assert set(item["gbuffer"]) == {"normal", "position", "view", "mask"}
    n = item["gbuffer"]["normal"][0, :, 1:-1, 1:-1]
    assert (n - torch.tensor([0.0, -1.0, 0.0])[:, None, None]).abs().max() < 1e-3


def _sidecar(path):
    return path.rsplit(".", 1)[0] + ".json"


def test_environment_dataset_layout_suffix(tmp_path):
    write(tmp_path / "ll.exr", {c: np.full((4, 8), v) for c, v in zip("RGB", (1, 2, 3))})
    write(tmp_path / "probe.exr", {c: np.full((4, 4), 0.5) for c in "RGB"})
    ds = EnvironmentDataset([tmp_path / "ll.exr", f"{tmp_path / 'probe.exr'}:angular"])
    a, b = ds[0], ds[1]
    assert a["layout"] == "latlong" and a["image"].shape == (3, 4, 8)
    assert torch.equal(a["image"][:, 0, 0], torch.tensor([1.0, 2.0, 3.0]))
    assert b["layout"] == "angular" and b["name"] == "probe"
    with pytest.raises(ValueError, match="cannot tell the layout"):
        EnvironmentDataset(tmp_path / "probe.exr")[0]
    assert len(list(DataLoader(EnvironmentDataset(str(tmp_path / "ll.exr")), batch_size=None,
                               num_workers=0))) == 1


# ----------------------------------------------------------------------------- pairings
def test_pairs():
    assert pairs(2, 3) == [(0, 0), (0, 1), (0, 2), (1, 0), (1, 1), (1, 2)]
    assert pairs(3, 3, "zip") == [(0, 0), (1, 1), (2, 2)]
    with pytest.raises(ValueError, match="as many maps as G-buffers"):
        pairs(2, 3, "zip")
    with pytest.raises(ValueError, match="must be one of"):
        pairs(2, 3, "product")


def test_read_manifest(tmp_path):
    (tmp_path / "jobs.csv").write_text(
        "gbuffer,map,rotation\n# a comment\n0,sky.hdr,0 0 1.5\n"
        "frames/f1.exr,/abs/probe.hdr:angular,\n\n2,sky.hdr\n")
    jobs = read_manifest(tmp_path / "jobs.csv")
    sky = str(tmp_path / "sky.hdr")
    assert [j[:2] for j in jobs] == [(0, sky), (str(tmp_path / "frames" / "f1.exr"),
                                                "/abs/probe.hdr:angular"), (2, sky)]
    assert torch.equal(jobs[0][2], torch.tensor([0, 0, 1.5], dtype=torch.float64))
    assert jobs[1][2] is None and jobs[2][2] is None


@pytest.mark.parametrize("text, needle", [
    ("0,sky.hdr,1 2\n", r"jobs.csv:1: rotation must be 3 numbers"),
    ("0,sky.hdr,a b c\n", "rotation must be 3 numbers"),
    ("0,sky.hdr,0 0 1\n1\n", r"jobs.csv:2: expected 'gbuffer,map,rotation'"),
    ("0,,0 0 1\n", "expected 'gbuffer,map,rotation'"),
    ("0,a,,extra\n", "expected 'gbuffer,map,rotation'"),
    ("-1,sky.hdr,\n", "index must be >= 0"),
    ("gbuffer,map,rotation\n", "holds no jobs"),
])
def test_read_manifest_errors(tmp_path, text, needle):
    (tmp_path / "jobs.csv").write_text(text)
    with pytest.raises(ValueError, match=needle):
        read_manifest(tmp_path / "jobs.csv")


def test_read_manifest_utf8_bom_and_non_ascii_digits(tmp_path):
    """A header after a UTF-8 BOM (Excel's "CSV UTF-8") is a header; '²' is a file name,
    not an index (int('²') raised)."""
    (tmp_path / "jobs.csv").write_bytes("\ufeffgbuffer,map,rotation\n0,sky.hdr,\n²,sky.hdr,\n"
                                        .encode())
    assert read_manifest(tmp_path / "jobs.csv") == [
        (0, str(tmp_path / "sky.hdr"), None), (str(tmp_path / "²"), str(tmp_path / "sky.hdr"),
                                               None)]


@pytest.mark.parametrize("data, needle", [
    (b"\xff\xfe0\x00,\x00s\x00", "not UTF-8 text; a manifest is a CSV file"),  # UTF-16
    (b"0,sky.hdr,\n0,s\x00ky.hdr,\n", r"jobs.csv:2: a NUL byte"),
    (b"0,sky.hdr,\n" + b"1" * 30 + b",sky.hdr,\n", "index must be a small integer"),
])
def test_read_manifest_binary_is_one_clear_error(tmp_path, data, needle):
    (tmp_path / "jobs.csv").write_bytes(data)
    with pytest.raises(ValueError, match=needle) as e:
        read_manifest(tmp_path / "jobs.csv")
    assert "codec" not in str(e.value) and "0xff" not in str(e.value)


def test_fields_are_the_gbuffer_fields_plus_depth():
    from dataclasses import fields

    from torch_sh.shading import GBuffer
    assert set(FIELDS) == {f.name for f in fields(GBuffer)} | {"depth"}
