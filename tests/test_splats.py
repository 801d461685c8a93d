"""Gaussian-splat interop: the 3DGS convention, PLY round trips and scene transforms.

The rasteriser's colour comes from the independent NumPy oracle ``tests/oracle/gs_numpy.py``
(graphdeco's / gsplat's constants); the torch side never sees it.
"""

import math

import numpy as np
import pytest
import torch

from tests.conftest import random_dirs, require_family
from tests.oracle import gs_numpy as gs
from torch_sh import sh_eval, splats
from torch_sh.conventions import from_3dgs, from_gsplat, to_3dgs, to_gsplat
from torch_sh.rotation import rotation_from_axis_angle, rotation_from_quaternion
from torch_sh.splats import Splats, read_ply, transform, transform_file, write_ply

plyfile = pytest.importorskip("plyfile")

#: colour tolerances of the equivariance test (brief: 1e-6 in float32, 1e-12 in float64)
COLOUR_TOL = {torch.float32: 1e-6, torch.float64: 1e-12}


def n_rest(degree):
    return 3 * ((degree + 1) ** 2 - 1)


def graphdeco_names(degree):
    return (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
            + [f"f_rest_{i}" for i in range(n_rest(degree))]
            + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])


def graphdeco_table(N, degree=3, seed=0, extra=()):
    """A structured array with the graphdeco attribute set (float32), realistic magnitudes."""
    rng = np.random.default_rng(seed)
    names = graphdeco_names(degree)
    data = np.empty(N, dtype=[(n, "<f4") for n in names] + list(extra))
    for n in names:
        data[n] = rng.standard_normal(N) * (0.3 if n.startswith("f_rest") else 1.0)
    for n in ("nx", "ny", "nz"):
        data[n] = 0.0
    for n, _ in extra:
        data[n] = rng.integers(0, 255, N)
    return data


def write_graphdeco(path, data, elements=(), comments=("made by tests",)):
    el = plyfile.PlyElement.describe(data, "vertex")
    plyfile.PlyData([el, *elements], text=False, byte_order="<", comments=list(comments)).write(
        str(path))
    return path


def random_rotation(seed, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    return rotation_from_quaternion(torch.randn(4, generator=g, dtype=torch.float64)).to(dtype)


def random_splats(N, degree, dtype, seed=0):
    g = torch.Generator().manual_seed(seed)

    def r(*shape, s=1.0):
        return (s * torch.randn(*shape, generator=g, dtype=torch.float64)).to(dtype)

    return Splats(means=r(N, 3), features_dc=r(N, 3), features_rest=r(N, n_rest(degree), s=0.3),
                  opacities=r(N), log_scales=r(N, 3), quats=r(N, 4), normals=r(N, 3))


def oracle_colour(dc, rest, dirs, degree, clamp=False):
    """The rasteriser's colour (NumPy oracle) of 3DGS PLY-layout features at dirs."""
    sh = gs.ply_to_sh(np.asarray(dc, np.float64), np.asarray(rest, np.float64), degree)
    return gs.gs_color(sh, np.asarray(dirs, np.float64), degree, clamp=clamp)


# ----------------------------------------------------------------------------- convention
@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_from_3dgs_equals_rasteriser_colour(degree):
    """sh_eval of the converted coefficients = the rasteriser's colour before the clamp."""
    N = 200
    s = random_splats(N, degree, torch.float64, seed=degree)
    d = random_dirs(N, seed=degree + 10)
    c = from_3dgs(s.features_dc, s.features_rest)
    assert c.shape == (N, 3, (degree + 1) ** 2)
    ref = oracle_colour(s.features_dc, s.features_rest, d, degree)
    np.testing.assert_allclose(sh_eval(c, d).numpy(), ref, rtol=0, atol=1e-12)
    dc, rest = to_3dgs(c)
    torch.testing.assert_close(dc, s.features_dc, rtol=0, atol=1e-14)
    torch.testing.assert_close(rest, s.features_rest, rtol=0, atol=0)


@pytest.mark.parametrize("degree", [0, 1, 2, 3, 4])
def test_from_gsplat_equals_rasteriser_colour(degree):
    K, N = (degree + 1) ** 2, 200
    sh = torch.randn(N, K, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    d = random_dirs(N, seed=4)
    c = from_gsplat(sh)
    ref = gs.gs_color(sh.numpy(), d.numpy(), degree)
    np.testing.assert_allclose(sh_eval(c, d).numpy(), ref, rtol=0, atol=1e-12)
    torch.testing.assert_close(to_gsplat(c), sh, rtol=0, atol=1e-14)
    # graphdeco's in-memory (N, 1, 3) / (N, K-1, 3) tensors are the same layout
    c2 = from_3dgs(sh[:, :1], sh[:, 1:], channels_last=True)
    torch.testing.assert_close(c2, c, rtol=0, atol=0)
    dc, rest = to_3dgs(c, channels_last=True)
    assert dc.shape == (N, 1, 3) and rest.shape == (N, K - 1, 3)


def test_dc_offset_is_folded_into_c00():
    """A zero 3DGS feature set renders mid grey (0.5) everywhere; so does our c00 alone."""
    c = from_3dgs(torch.zeros(1, 3, dtype=torch.float64), torch.zeros(1, 45, dtype=torch.float64))
    assert torch.count_nonzero(c[..., 1:]) == 0
    torch.testing.assert_close(sh_eval(c, random_dirs(1)), torch.full((1, 3), 0.5,
                                                                      dtype=torch.float64))


def test_convention_bad_input():
    with pytest.raises(ValueError, match=r"3·\(\(d\+1\)² − 1\)"):
        from_3dgs(torch.zeros(2, 3), torch.zeros(2, 44))
    with pytest.raises(ValueError, match=r"\(\*, K, 3\)"):
        from_gsplat(torch.zeros(2, 3, 16))
    with pytest.raises(ValueError, match="batch shape"):
        from_3dgs(torch.zeros(2, 3), torch.zeros(3, 45))


# ----------------------------------------------------------------------------- equivariance
def _equivariance(s, degree, dtype, R, colour_of):
    """max |colour'(R d) − colour(d)| for a transform by R (and a translation and scale, which
    must not change colours)."""
    d = random_dirs(len(s), seed=7)
    out = transform(s, R, t=torch.tensor([0.5, -2.0, 3.0]), scale=1.7)
    before = colour_of(s, d.numpy())
    after = colour_of(out, (d @ R.double().T).numpy())
    assert out.features_rest.dtype == dtype
    torch.testing.assert_close(out.features_dc, s.features_dc, rtol=0, atol=0)
    return np.abs(after - before).max()


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_colour_equivariance_ply_layout(degree, dtype):
    s = random_splats(500, degree, dtype, seed=degree)
    R = random_rotation(degree + 1)

    def colour_of(sp, dirs):
        return oracle_colour(sp.features_dc.double(), sp.features_rest.double(), dirs, degree)

    assert _equivariance(s, degree, dtype, R, colour_of) <= COLOUR_TOL[dtype]


@pytest.mark.parametrize("degree", [3, 4])
def test_colour_equivariance_gsplat_layout(degree, dtype):
    """gsplat's (N, K, 3) SH, moved through Splats (features_rest = shN transposed)."""
    N, K = 500, (degree + 1) ** 2
    g = torch.Generator().manual_seed(degree)
    sh = (0.3 * torch.randn(N, K, 3, generator=g, dtype=torch.float64)).to(dtype)
    s = Splats(means=torch.randn(N, 3, dtype=dtype), features_dc=sh[:, 0],
               features_rest=sh[:, 1:].transpose(1, 2).flatten(1))
    R = random_rotation(11)

    def colour_of(sp, dirs):
        shs = torch.cat([sp.features_dc[:, None], sp.features_rest.view(N, 3, K - 1).mT], 1)
        return gs.gs_color(shs.double().numpy(), dirs, degree)

    assert _equivariance(s, degree, dtype, R, colour_of) <= COLOUR_TOL[dtype]


@pytest.mark.parametrize("angle", [0.0, 1e-7, math.pi / 2, math.pi])
def test_colour_equivariance_hard_rotations(angle):
    """Identity, near identity, quarter turn and half turn (q_R with w = 0)."""
    s = random_splats(100, 3, torch.float64)
    R = rotation_from_axis_angle(angle * torch.nn.functional.normalize(
        torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64), dim=0))

    def colour_of(sp, dirs):
        return oracle_colour(sp.features_dc, sp.features_rest, dirs, 3)

    assert _equivariance(s, 3, torch.float64, R, colour_of) <= 1e-12


# ----------------------------------------------------------------------------- geometry
def _covariance(quats, log_scales):
    Rq = rotation_from_quaternion(quats)            # kornia normalises q
    S = torch.diag_embed(log_scales.exp())
    return Rq @ S @ S.mT @ Rq.mT


def test_quaternion_composition_matches_covariance():
    s = random_splats(300, 1, torch.float64, seed=5)
    R, scale = random_rotation(6), 0.37
    out = transform(s, R, scale=scale)
    expected = scale**2 * R @ _covariance(s.quats, s.log_scales) @ R.T
    torch.testing.assert_close(_covariance(out.quats, out.log_scales), expected, rtol=0,
                               atol=1e-12)
    # unnormalised quaternions keep their norm; the means move by s R x
    torch.testing.assert_close(out.quats.norm(dim=1), s.quats.norm(dim=1), rtol=1e-15, atol=0)
    torch.testing.assert_close(out.means, scale * s.means @ R.T, rtol=0, atol=1e-14)
    torch.testing.assert_close(out.normals, s.normals @ R.T, rtol=0, atol=1e-14)


def test_untouched_roles_are_the_same_tensors():
    s = random_splats(10, 2, torch.float32)
    out = transform(s, t=torch.tensor([1.0, 2.0, 3.0]))
    for role in ("features_dc", "features_rest", "opacities", "log_scales", "quats", "normals"):
        assert getattr(out, role) is getattr(s, role)
    torch.testing.assert_close(out.means, s.means + torch.tensor([1.0, 2.0, 3.0]))


def test_chunked_equals_whole_and_any_layout():
    """Chunks of 7, the one-pass autograd form and row-major (gsplat-style) inputs agree."""
    s = random_splats(50, 3, torch.float64, seed=8)
    R = random_rotation(9)
    a = transform(s, R, t=torch.ones(3, dtype=torch.float64), scale=2.0, chunk=7)
    rows = Splats(**{k: getattr(s, k).contiguous() for k in
                     ("means", "features_dc", "features_rest", "opacities", "log_scales",
                      "quats", "normals")})
    b = transform(rows, R, t=torch.ones(3, dtype=torch.float64), scale=2.0)
    with torch.enable_grad():
        means = s.means.clone().requires_grad_()
        c = transform(Splats(means=means, features_dc=s.features_dc,
                             features_rest=s.features_rest.clone().requires_grad_(),
                             quats=s.quats, normals=s.normals, log_scales=s.log_scales),
                      R, t=torch.ones(3, dtype=torch.float64), scale=2.0)
    for role in ("means", "features_rest", "quats", "normals", "log_scales"):
        torch.testing.assert_close(getattr(b, role), getattr(a, role), rtol=0, atol=1e-14)
        torch.testing.assert_close(getattr(c, role).detach(), getattr(a, role), rtol=0,
                                   atol=1e-14)


def test_gradcheck_sh_means_and_rotation():
    s = random_splats(6, 2, torch.float64, seed=12)
    R0 = random_rotation(13)

    def f(means, rest, t):
        out = transform(Splats(means=means, features_dc=s.features_dc, features_rest=rest,
                               quats=s.quats), R0, t=t, scale=1.3)
        return out.means, out.features_rest, out.quats

    inputs = (s.means.clone().requires_grad_(), s.features_rest.clone().requires_grad_(),
              torch.randn(3, dtype=torch.float64, requires_grad=True))
    assert torch.autograd.gradcheck(f, inputs)

    def g(R):
        out = transform(Splats(means=s.means, features_dc=s.features_dc,
                               features_rest=s.features_rest, quats=s.quats), R)
        return out.means, out.features_rest, out.quats

    assert torch.autograd.gradcheck(g, (R0.clone().requires_grad_(),))


# ----------------------------------------------------------------------------- files
def _ulps(before, after, groups):
    """max |after − before| in units of the float32 spacing of each group's norm (a rotated
    vector's components are rounded relative to its length, not to themselves)."""
    worst = 0.0
    for g in groups:
        a, b = before[:, g].astype(np.float64), after[:, g].astype(np.float64)
        ulp = np.spacing(np.linalg.norm(a, axis=1, keepdims=True).astype(np.float32))
        worst = max(worst, float((np.abs(b - a) / ulp).max()))
    return worst


def _table(path):
    return plyfile.PlyData.read(str(path))["vertex"].data


def test_round_trip_is_bit_exact_but_for_rounding(tmp_path):
    """R then Rᵀ through files: untouched fields (and an extra uchar property, another element,
    comments) bit for bit; changed fields within 2 ulp of their vector's norm."""
    data = graphdeco_table(3000, 3, extra=[("red", "u1")])
    data["nx"], data["ny"], data["nz"] = 0.6, 0.0, -0.8
    face = plyfile.PlyElement.describe(np.array([([0, 1, 2],)], dtype=[("vertex_indices", "O")]),
                                       "face", len_types={"vertex_indices": "u1"},
                                       val_types={"vertex_indices": "i4"})
    src = write_graphdeco(tmp_path / "a.ply", data, [face])
    R = random_rotation(21)
    transform_file(src, tmp_path / "b.ply", R)
    transform_file(tmp_path / "b.ply", tmp_path / "c.ply", R.T)
    a, c = _table(src), _table(tmp_path / "c.ply")
    assert a.dtype == c.dtype
    changed = {"x", "y", "z", "nx", "ny", "nz", "rot_0", "rot_1", "rot_2", "rot_3"} | {
        f"f_rest_{i}" for i in range(45)}
    for name in a.dtype.names:
        if name not in changed:
            assert a[name].tobytes() == c[name].tobytes(), name
    def cols(t, names):
        return np.stack([t[n] for n in names], 1)

    assert _ulps(cols(a, "xyz"), cols(c, "xyz"), [slice(0, 3)]) <= 2
    assert _ulps(cols(a, ["nx", "ny", "nz"]), cols(c, ["nx", "ny", "nz"]), [slice(0, 3)]) <= 2
    assert _ulps(cols(a, [f"rot_{i}" for i in range(4)]), cols(c, [f"rot_{i}" for i in range(4)]),
                 [slice(0, 4)]) <= 2
    rest = [f"f_rest_{i}" for i in range(45)]
    bands = [slice(15 * ch + l * l - 1, 15 * ch + (l + 1) ** 2 - 1) for ch in range(3)
             for l in (1, 2, 3)]
    assert _ulps(cols(a, rest), cols(c, rest), bands) <= 2
    ply_a, ply_c = plyfile.PlyData.read(str(src)), plyfile.PlyData.read(str(tmp_path / "c.ply"))
    assert ply_c.comments == ply_a.comments and not ply_c.text and ply_c.byte_order == "<"
    assert [e.name for e in ply_c.elements] == ["vertex", "face"]
    assert list(ply_c["face"].data["vertex_indices"][0]) == [0, 1, 2]


def test_identity_and_in_memory_paths_agree(tmp_path):
    data = graphdeco_table(500, 2)
    src = write_graphdeco(tmp_path / "a.ply", data)
    raw = (tmp_path / "a.ply").read_bytes()
    # no argument: the file comes back byte for byte, through either path
    transform_file(src, tmp_path / "same.ply")
    assert (tmp_path / "same.ply").read_bytes() == raw
    write_ply(tmp_path / "same2.ply", transform(read_ply(src)))
    assert (tmp_path / "same2.ply").read_bytes() == raw
    # a real transform: the streaming and the in-memory path write the same bytes
    R, t = random_rotation(2), torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64)
    transform_file(src, tmp_path / "f.ply", R, t, 2.5)
    write_ply(tmp_path / "m.ply", transform(read_ply(src), R, t, 2.5))
    assert (tmp_path / "f.ply").read_bytes() == (tmp_path / "m.ply").read_bytes()
    out = _table(tmp_path / "f.ply")
    np.testing.assert_array_equal(out["scale_0"],
                                  (data["scale_0"].astype(np.float64) + np.log(2.5)).astype("f4"))


def test_read_ply_roles_and_fresh_write(tmp_path):
    data = graphdeco_table(40, 1)
    s = read_ply(write_graphdeco(tmp_path / "a.ply", data))
    assert s.degree == 1 and len(s) == 40 and s.features_rest.shape == (40, 9)
    np.testing.assert_array_equal(s.quats[:, 0].numpy(), data["rot_0"])
    np.testing.assert_array_equal(s.features_rest[:, 4].numpy(), data["f_rest_4"])
    torch.testing.assert_close(s.coeffs(), from_3dgs(s.features_dc, s.features_rest))
    # without a template, the graphdeco layout is written
    fresh = Splats(**{k: getattr(s, k) for k in ("means", "features_dc", "features_rest",
                                                 "opacities", "log_scales", "quats")})
    write_ply(tmp_path / "fresh.ply", fresh)
    back = _table(tmp_path / "fresh.ply")
    assert list(back.dtype.names) == graphdeco_names(1)
    for n in back.dtype.names:
        expected = np.zeros(40, "f4") if n in ("nx", "ny", "nz") else data[n]
        np.testing.assert_array_equal(back[n], expected)


def test_progress_bar_on_request(tmp_path, capsys):
    src = write_graphdeco(tmp_path / "a.ply", graphdeco_table(10, 0))
    transform_file(src, tmp_path / "b.ply", random_rotation(0), progress=True)
    assert "transform a.ply" in capsys.readouterr().err


# ----------------------------------------------------------------------------- bad input
def test_refuses_ply_without_sh_fields(tmp_path):
    data = np.zeros(3, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1")])
    path = write_graphdeco(tmp_path / "mesh.ply", data)
    with pytest.raises(ValueError, match=r"not a Gaussian-splat PLY: expected SH fields"):
        read_ply(path)
    with pytest.raises(ValueError, match="SH fields"):
        transform_file(path, tmp_path / "out.ply", random_rotation(0))
    assert not (tmp_path / "out.ply").exists()


def test_refuses_bad_f_rest_count(tmp_path):
    data = graphdeco_table(4, 3)
    names = [n for n in data.dtype.names if n != "f_rest_44"]
    from numpy.lib.recfunctions import repack_fields

    path = write_graphdeco(tmp_path / "bad.ply", repack_fields(data[names]))
    with pytest.raises(ValueError, match=r"3·\(\(d\+1\)² − 1\).*got 44"):
        read_ply(path)


@pytest.mark.parametrize("R, match", [
    (torch.diag(torch.tensor([1.0, 1.0, -1.0])), r"det R = -1"),
    (2 * torch.eye(3), r"max \|RᵀR − I\| = 3"),
    (torch.eye(4), r"shape \(3, 3\)"),
    (torch.full((3, 3), float("nan")), "rotation matrix"),
])
def test_refuses_non_rotations(R, match):
    with pytest.raises(ValueError, match=match):
        transform(random_splats(3, 1, torch.float32), R)


def test_refuses_bad_scale_and_translation():
    s = random_splats(3, 1, torch.float64)
    for scale in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="scale"):
            transform(s, scale=scale)
    with pytest.raises(ValueError, match=r"t must have shape \(3,\)"):
        transform(s, t=torch.zeros(2))


def test_nan_attributes_are_reported(tmp_path):
    s = random_splats(20, 2, torch.float32)
    s.features_rest[13, 5] = float("nan")
    with pytest.raises(ValueError, match=r"Splats.features_rest has NaN/inf .* index 13"):
        transform(s, random_rotation(1))
    data = graphdeco_table(20, 2)
    data["opacity"][17] = np.nan            # a field the transform does not change
    src = write_graphdeco(tmp_path / "nan.ply", data)
    with pytest.raises(ValueError, match=r"opacities .*NaN/inf .* index 17"):
        transform_file(src, tmp_path / "out.ply", random_rotation(1))
    assert not (tmp_path / "out.ply").exists()
    assert not list(tmp_path.glob(".out.ply*"))           # no temporary left behind


def test_refuses_existing_output(tmp_path):
    src = write_graphdeco(tmp_path / "a.ply", graphdeco_table(5, 1))
    dst = tmp_path / "b.ply"
    dst.write_bytes(b"keep me")
    with pytest.raises(FileExistsError, match="overwrite"):
        transform_file(src, dst, random_rotation(0))
    assert dst.read_bytes() == b"keep me"
    transform_file(src, dst, random_rotation(0), overwrite=True)
    assert len(_table(dst)) == 5


def test_float32_compute_is_close_and_checked():
    """compute_dtype=float32: within a few ulp of the float64 default, colours still equal."""
    s = random_splats(2000, 3, torch.float32, seed=30)
    R = random_rotation(31)
    fast, ref = transform(s, R, compute_dtype=torch.float32), transform(s, R)
    bands = [slice(15 * ch + l * l - 1, 15 * ch + (l + 1) ** 2 - 1) for ch in range(3)
             for l in (1, 2, 3)]
    assert 0 < _ulps(ref.features_rest.numpy(), fast.features_rest.numpy(), bands) <= 4
    d = random_dirs(2000, seed=32)
    before = oracle_colour(s.features_dc.double(), s.features_rest.double(), d, 3)
    after = oracle_colour(fast.features_dc.double(), fast.features_rest.double(), d @ R.T, 3)
    assert np.abs(after - before).max() <= 1e-6
    with pytest.raises(TypeError, match="compute_dtype"):
        transform(s, R, compute_dtype="float32")


def test_transform_file_leaves_src_alone_and_may_replace_it(tmp_path):
    src = write_graphdeco(tmp_path / "a.ply", graphdeco_table(300, 3))
    raw = src.read_bytes()
    R = random_rotation(40)
    transform_file(src, tmp_path / "b.ply", R, chunk=64)
    assert src.read_bytes() == raw                       # a private mapping: src untouched
    transform_file(src, src, R, overwrite=True)          # in place, atomically
    assert src.read_bytes() == (tmp_path / "b.ply").read_bytes()


def test_splats_page_snippet_turns_y_up_to_z_up(tmp_path, monkeypatch):
    """The Gaussian-splats page's example (docs/splats.md; it left the README for the
    site, and this test still read the README) writes scene_zup.ply: +90° about x takes
    the old y axis to z, and t = (0, 0, 1) lifts it."""
    import re
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "docs" / "splats.md").read_text()
    blocks = re.findall(r"^```python\n(.*?)^```", text, re.S | re.M)
    assert blocks, "docs/splats.md has no Python block"
    monkeypatch.chdir(tmp_path)
    exec(compile(blocks[0], "docs/splats.md", "exec"), {})
    before, after = read_ply(tmp_path / "scene.ply"), read_ply(tmp_path / "scene_zup.ply")
    np.testing.assert_allclose(after.means[:, 2].numpy(), before.means[:, 1].numpy() + 1.0,
                               rtol=0, atol=1e-5)


# ----------------------------------------------------------------------------- CLI
def _cli(*argv):
    from torch_sh.cli import main

    return main([str(a) for a in argv])


def _view_colours(data, cams, degree=3):
    """Rendered colours (clamped, as the rasteriser) of every Gaussian from every camera."""
    mu = np.stack([data["x"], data["y"], data["z"]], 1).astype(np.float64)
    dc = np.stack([data[f"f_dc_{i}"] for i in range(3)], 1)
    rest = np.stack([data[f"f_rest_{i}"] for i in range(n_rest(degree))], 1)
    out = []
    for c in cams:
        d = mu - c
        out.append(oracle_colour(dc, rest, d / np.linalg.norm(d, axis=1, keepdims=True),
                                 degree, clamp=True))
    return np.stack(out)


def test_cli_rotated_file_renders_the_same_from_rotated_views(tmp_path, capsys):
    data = graphdeco_table(400, 3, seed=50)
    src = write_graphdeco(tmp_path / "scene.ply", data)
    aa, t, scale = np.array([0.3, -1.1, 0.7]), np.array([1.0, -2.0, 0.5]), 1.5
    assert _cli("splat-transform", src, "--rotate-axis-angle", *aa, "--translate", *t,
                "--scale", scale, "--out", tmp_path / "moved.ply") == 0
    assert "400 Gaussians" in capsys.readouterr().out
    moved = _table(tmp_path / "moved.ply")
    R = rotation_from_axis_angle(torch.tensor(aa)).numpy()
    cams = np.array([[8.0, 0.0, 0.0], [0.0, -9.0, 3.0], [-5.0, 6.0, -7.0]])
    before = _view_colours(data, cams)
    after = _view_colours(moved, scale * cams @ R.T + t)
    assert np.abs(after - before).max() <= 1e-5
    assert np.abs(before - _view_colours(data, cams[::-1])).max() > 0.1   # views differ
    for name in ("f_dc_0", "opacity"):
        assert moved[name].tobytes() == data[name].tobytes()
    # the same rotation as a quaternion (w, x, y, z)
    q = torch.cat([torch.cos(torch.tensor(np.linalg.norm(aa) / 2)).reshape(1),
                   torch.sin(torch.tensor(np.linalg.norm(aa) / 2)) * torch.tensor(aa)
                   / np.linalg.norm(aa)])
    assert _cli("splat-transform", src, "--rotate-quaternion", *q.tolist(), "--translate", *t,
                "--scale", scale, "--out", tmp_path / "q.ply", "--quiet") == 0
    np.testing.assert_allclose(_table(tmp_path / "q.ply")["x"], moved["x"], rtol=0, atol=1e-5)


@pytest.mark.parametrize("args, match", [
    (["missing.ply", "--scale", "2"], "missing.ply: no such file"),
    (["{src}"], "nothing to do"),
    (["{src}", "--scale", "0"], "must be a finite number > 0"),
    (["{src}", "--rotate-quaternion", "0", "0", "0", "0"], "non-zero"),
    (["{src}", "--rotate-axis-angle", "1", "0", "0", "--rotate-quaternion", "1", "0", "0", "0"],
     "not allowed with"),
    (["{mesh}", "--scale", "2"], "not a Gaussian-splat PLY"),
    (["{src}", "--scale", "2", "--existing"], "exists; pass --overwrite"),
])
def test_cli_errors_are_one_line_exit_2(tmp_path, capsys, args, match):
    src = write_graphdeco(tmp_path / "scene.ply", graphdeco_table(5, 1))
    mesh = write_graphdeco(tmp_path / "mesh.ply", np.zeros(2, dtype=[("x", "f4"), ("y", "f4"),
                                                                        ("z", "f4")]))
    out = tmp_path / "out.ply"
    if "--existing" in args:
        args = [a for a in args if a != "--existing"]
        out.write_bytes(b"keep")
    argv = [a.format(src=src, mesh=mesh) for a in args] + ["--out", out]
    try:
        code = _cli("splat-transform", *argv)
    except SystemExit as e:                    # argparse's usage errors
        code = e.code
    err = capsys.readouterr().err
    assert code == 2 and match in err and len(err.strip().splitlines()) == 1, err
    assert out.read_bytes() == b"keep" if "--overwrite" in match else not out.exists()


@pytest.mark.parametrize("fmt", ["binary_big_endian", "ascii"])
def test_other_formats_are_kept(tmp_path, fmt):
    """Big-endian and ASCII files: the format is kept and both paths agree."""
    data = graphdeco_table(30, 1, seed=60)
    el = plyfile.PlyElement.describe(data, "vertex")
    src = tmp_path / "a.ply"
    plyfile.PlyData([el], text=fmt == "ascii", byte_order=">").write(str(src))
    R = random_rotation(61)
    transform_file(src, tmp_path / "f.ply", R, scale=2.0)
    write_ply(tmp_path / "m.ply", transform(read_ply(src), R, scale=2.0))
    assert (tmp_path / "f.ply").read_bytes() == (tmp_path / "m.ply").read_bytes()
    assert f"format {fmt} 1.0" in (tmp_path / "f.ply").read_bytes()[:200].decode("latin-1")
    out = _table(tmp_path / "f.ply")
    expected = 2.0 * np.stack([data["x"], data["y"], data["z"]], 1).astype(np.float64) @ \
        R.numpy().T
    np.testing.assert_allclose(np.stack([out["x"], out["y"], out["z"]], 1), expected, rtol=0,
                               atol=1e-5)
    assert out["opacity"].tobytes() == data["opacity"].astype(out["opacity"].dtype).tobytes()


def test_degree_zero_file_round_trips(tmp_path):
    """A file without f_rest_* fields (degree 0) is written and read back (it crashed)."""
    s = Splats(torch.randn(2, 3), torch.randn(2, 3), torch.zeros(2, 0),
                      opacities=torch.zeros(2), log_scales=torch.zeros(2, 3),
                      quats=torch.tensor([1.0, 0, 0, 0]).repeat(2, 1))
    write_ply(tmp_path / "a.ply", s)
    back = read_ply(tmp_path / "a.ply")
    assert back.degree == 0 and torch.equal(back.means, s.means)


@pytest.mark.parametrize("grad", [False, True])
def test_float32_overflow_on_rounding_is_reported(grad):
    """A float64 result beyond float32's range rounds to inf: reported, chunked or not."""
    means = torch.tensor([[1.0, 2.0, 3.0], [3e38, 0.0, 0.0]]).requires_grad_(grad)
    s = Splats(means=means, features_dc=torch.zeros(2, 3), features_rest=torch.zeros(2, 0))
    with torch.enable_grad(), pytest.raises(
            ValueError, match=r"Splats.means has values that overflow when transformed in 1 "
                              r"Gaussian\(s\) of this batch, first at index 1: \[3\.0000"):
        transform(s, scale=2.0)


# ----------------------------------------------------------------------------- fused kernel
ROLES = ("means", "log_scales", "quats", "normals", "features_rest")


@pytest.fixture(scope="module")
def splats_kernel(fused):
    """torch_sh._fused with the "splats" family built (skips where it cannot be)."""
    return require_family(fused, "splats")


def _eager(monkeypatch, fn, *args, **kw):
    """fn(*args, **kw) on the eager path (TORCH_SH_NO_EXT=1)."""
    with monkeypatch.context() as m:
        m.setenv("TORCH_SH_NO_EXT", "1")
        return fn(*args, **kw)


def _norm_ulps(a, b, groups, extra=0.0):
    """max |a − b| in ulps (of a's dtype) of each group's norm (+ ``extra``, the size of a
    shift added to it)."""
    a, b = a.double().numpy(), b.double().numpy()
    worst = 0.0
    for g in groups:
        norm = np.linalg.norm(b[:, g], axis=1, keepdims=True) + extra
        r = float((np.abs(a[:, g] - b[:, g]) / np.spacing(norm)).max())
        worst = max(worst, r if math.isfinite(r) else math.inf)   # NaN must not pass
    return worst


def _sh_bands(degree):
    K = (degree + 1) ** 2 - 1
    return [slice(K * ch + l * l - 1, K * ch + (l + 1) ** 2 - 1) for ch in range(3)
            for l in range(1, degree + 1)]


@pytest.mark.parametrize("degree", [3, 4, 5])
def test_fused_equals_eager(splats_kernel, monkeypatch, degree):
    """float32 data: bit-identical (both round float64 sums that differ by ~1e-16 relatively
    once, and a float32 rounding boundary between them has probability ~2^-29 per value, none
    seen in 10^6); float64 data: within 4 ulps of each vector's norm (the summation orders
    differ: BLAS against one FMA chain). Degree 4 uses the 9 × 9 register kernel, 5 the
    generic one (11 × 11)."""
    R, t = random_rotation(70), torch.tensor([0.5, -1.0, 2.0], dtype=torch.float64)
    for dtype in (torch.float32, torch.float64):
        s = random_splats(3000, degree, dtype, seed=71)
        a = transform(s, R, t, 1.5)
        b = _eager(monkeypatch, transform, s, R, t, 1.5)
        for role in ROLES:
            x, y = getattr(a, role), getattr(b, role)
            if dtype == torch.float32:
                assert torch.equal(x, y), role
            else:
                groups = _sh_bands(degree) if role == "features_rest" else [slice(0, x.shape[1])]
                extra = float(t.norm()) if role == "means" else 0.0
                assert _norm_ulps(x, y, groups, extra) <= 4, role


def test_fused_layouts_and_in_place(splats_kernel, monkeypatch):
    """Batch-last, row-major and strided (a column slice of a wider, PLY-record-like table)
    inputs, out of place and in place, give the eager path's values."""
    s = random_splats(1000, 3, torch.float32, seed=72)
    R = random_rotation(73)
    op = splats._similarity(R, torch.ones(3, dtype=torch.float64), 2.0)
    for role, m in op.maps(45).items():
        x = getattr(s, role)                                   # batch last
        ref = torch.empty_like(x)
        _eager(monkeypatch, m.apply, x, ref, 64, role)
        wide = torch.randn(len(x), x.shape[1] + 7)
        layouts = {"batch last": x, "row major": x.contiguous(),
                   "strided": wide[:, 3:3 + x.shape[1]].copy_(x)}
        for name, xs in layouts.items():
            out = torch.empty_like(xs)
            assert m.fused(xs, out) == -1
            assert torch.equal(out, ref), (role, name)
            inplace = xs.clone() if name != "strided" else xs
            assert m.fused(inplace, inplace) == -1
            assert torch.equal(inplace, ref), (role, name, "in place")
        assert torch.equal(wide[:, :3], wide[:, :3].clone())   # neighbours untouched
    other = wide[:, :3].clone()
    m = op.maps(45)["means"]
    m.fused(wide[:, 3:6], wide[:, 3:6])
    assert torch.equal(wide[:, :3], other)


def test_fused_error_messages_match_eager(splats_kernel, monkeypatch, tmp_path):
    """A NaN input and a float32 overflow give the eager path's ValueError word for word, in
    memory (counted in the same chunk) and through a file (in place: redone eagerly)."""
    def message(fn, *args, **kw):
        with pytest.raises(ValueError) as e:
            fn(*args, **kw)
        return str(e.value)

    s = random_splats(50, 3, torch.float32, seed=74)
    s.features_rest[13, 5] = float("nan")
    s.features_rest[40, 0] = float("inf")
    R = random_rotation(75)
    for chunk in (7, None):
        fused = message(transform, s, R, chunk=chunk)
        assert fused == _eager(monkeypatch, message, transform, s, R, chunk=chunk)
        assert "index 13" in fused and ("2 Gaussian(s)" in fused) == (chunk is None)
    big = random_splats(30, 1, torch.float32, seed=76)
    big.means[17] = torch.tensor([3e38, 1.0, 2.0])
    fused = message(transform, big, scale=2.0)
    assert fused == _eager(monkeypatch, message, transform, big, scale=2.0)
    assert "overflow when transformed in 1 Gaussian(s) of this batch, first at index 17" in fused
    data = graphdeco_table(40, 3)
    data["f_rest_7"][29] = np.nan
    src = write_graphdeco(tmp_path / "nan.ply", data)
    fused = message(transform_file, src, tmp_path / "out.ply", R, chunk=16)
    assert fused == _eager(monkeypatch, message, transform_file, src, tmp_path / "out.ply", R,
                           chunk=16)
    assert "index 29" in fused and not (tmp_path / "out.ply").exists()


def test_fallback_without_extension(splats_kernel, monkeypatch, tmp_path):
    """TORCH_SH_NO_EXT=1: the kernel is not called, and files come out byte for byte alike."""
    m = splats._similarity(random_rotation(77), None, None).maps(9)["features_rest"]
    x = random_splats(10, 1, torch.float32).features_rest
    assert _eager(monkeypatch, m.fused, x, torch.empty_like(x)) is None
    assert m.fused(x, torch.empty_like(x)) == -1
    src = write_graphdeco(tmp_path / "a.ply", graphdeco_table(300, 3, seed=78))
    R, t = random_rotation(79), torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64)
    transform_file(src, tmp_path / "f.ply", R, t, 1.7)
    _eager(monkeypatch, transform_file, src, tmp_path / "e.ply", R, t, 1.7)
    assert (tmp_path / "f.ply").read_bytes() == (tmp_path / "e.ply").read_bytes()


@pytest.mark.parametrize("layout", ["batch last", "row major"])
def test_fused_round_trip_within_2_ulp(splats_kernel, layout):
    """R then Rᵀ on the fused path, float32: every changed vector within 2 ulp of its norm."""
    s = random_splats(20000, 3, torch.float32, seed=80)
    if layout == "row major":
        s = Splats(**{r: getattr(s, r).contiguous() for r in
                      ("means", "features_dc", "features_rest", "quats", "normals")})
    R = random_rotation(81)
    m = splats._similarity(R, None, None).maps(45)["features_rest"]
    assert m.fused(s.features_rest, torch.empty_like(s.features_rest)) == -1
    back = transform(transform(s, R), R.T)
    for role, groups in (("means", [slice(0, 3)]), ("quats", [slice(0, 4)]),
                         ("normals", [slice(0, 3)]), ("features_rest", _sh_bands(3))):
        assert _ulps(getattr(s, role).numpy(), getattr(back, role).numpy(), groups) <= 2, role


def test_empty_scenes(splats_kernel, monkeypatch, tmp_path):
    """No Gaussians: empty outputs on both paths, and an empty file round trips."""
    s = random_splats(0, 3, torch.float32)
    R = random_rotation(82)
    for out in (transform(s, R, torch.ones(3), 2.0),
                _eager(monkeypatch, transform, s, R, torch.ones(3), 2.0)):
        assert all(getattr(out, r).shape == getattr(s, r).shape for r in ROLES)
    src = write_graphdeco(tmp_path / "e.ply", graphdeco_table(0, 3))
    transform_file(src, tmp_path / "f.ply", R)
    assert len(_table(tmp_path / "f.ply")) == 0


def test_fused_threads_agree(splats_kernel):
    """Two threads (chunks of rows on each): the same values, and the first bad row named."""
    s = random_splats(40000, 3, torch.float32, seed=83)
    rows = Splats(**{r: getattr(s, r).contiguous() for r in
                     ("means", "features_dc", "features_rest", "quats", "normals")})
    R = random_rotation(84)
    threads = torch.get_num_threads()
    try:
        one = [transform(x, R, scale=1.5) for x in (s, rows)]
        torch.set_num_threads(2)
        two = [transform(x, R, scale=1.5) for x in (s, rows)]
        s.features_rest[35000, 3] = float("nan")
        s.features_rest[9000, 40] = float("inf")
        with pytest.raises(ValueError, match="first at index 9000"):
            transform(s, R)
    finally:
        torch.set_num_threads(threads)
    for a, b in zip(one, two):
        for role in ("means", "quats", "normals", "features_rest"):
            assert torch.equal(getattr(a, role), getattr(b, role)), role


def test_fused_huge_finite_values_pass(splats_kernel, monkeypatch):
    """float64 values near 1e198 (their squares overflow the kernel's quick check): no error,
    the eager path's values within 4 ulps of the norm; float32 values near FLT_MAX alike
    (compared scaled back by the same power of two, which is exact)."""
    R = random_rotation(85)
    for dtype, size in ((torch.float64, 2.0 ** 658), (torch.float32, 2.0 ** 124)):
        s = random_splats(50, 1, dtype, seed=86)
        s.means.mul_(size)
        a, b = transform(s, R), _eager(monkeypatch, transform, s, R)
        assert bool(torch.isfinite(a.means).all()) and a.means.abs().max() > size
        ulps = _norm_ulps(a.means / size, b.means / size, [slice(0, 3)])
        assert math.isfinite(ulps) and ulps <= 4


# ----------------------------------------------------------------------------- issue 22
def test_cached_set_up_keeps_no_reference_to_t():
    """Issue 22: the set-up cached under t's values kept the caller's t, so ``t += 100``
    after one call moved a later call's means by 100."""
    s = random_splats(20, 1, torch.float64, seed=90)
    t = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    first = transform(s, random_rotation(91), t).means
    t += 100
    again = transform(s, random_rotation(91), torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64))
    assert torch.equal(again.means, first)
    torch.testing.assert_close(transform(s, random_rotation(91), t).means,
                               s.means @ random_rotation(91).T + t, atol=1e-12, rtol=0)


@pytest.mark.parametrize("chunk, error", [(-1, ValueError), (0, ValueError), (-5, ValueError),
                                          (2.5, TypeError), (True, TypeError), ("8", TypeError)])
def test_chunk_is_validated(monkeypatch, tmp_path, chunk, error):
    """Issue 22: chunk=-1 returned uninitialised memory on the eager path, transform_file with
    chunk=-5 wrote the file untransformed, chunk=0 raised range()'s error, and the fused path
    ignored chunk: now both paths refuse it alike and write nothing."""
    s = random_splats(30, 1, torch.float32, seed=92)
    R = random_rotation(93)
    src = write_graphdeco(tmp_path / "a.ply", graphdeco_table(30, 1))
    for no_ext in ("", "1"):
        monkeypatch.setenv("TORCH_SH_NO_EXT", no_ext)
        for kw in ({}, {"compute_dtype": torch.float32}):
            with pytest.raises(error, match="chunk must be a positive int"):
                transform(s, R, chunk=chunk, **kw)
        with pytest.raises(error, match="chunk must be a positive int"):
            transform_file(src, tmp_path / "b.ply", R, chunk=chunk)
        assert not (tmp_path / "b.ply").exists()


def test_chunk_sizes_agree_on_both_paths(splats_kernel, monkeypatch):
    """Valid chunks (one Gaussian, an odd size, more than the scene): the fused and eager
    paths give the same float32 values."""
    s = random_splats(100, 2, torch.float32, seed=94)
    R, t = random_rotation(95), torch.tensor([0.5, 0.0, -1.0], dtype=torch.float64)
    ref = transform(s, R, t, 1.5)
    for chunk in (1, 7, 1000):
        for out in (transform(s, R, t, 1.5, chunk=chunk),
                    _eager(monkeypatch, transform, s, R, t, 1.5, chunk=chunk)):
            for role in ROLES:
                assert torch.equal(getattr(out, role), getattr(ref, role)), (chunk, role)


def _reordered_table(N, degree, order):
    """graphdeco records with the properties in ``order`` (names), plus a list property
    ``idx`` when ``order`` ends with it (then an object field)."""
    base = graphdeco_table(N, degree, seed=96)
    dt = [(n, "O") if n == "idx" else (n, "<f4") for n in order]
    data = np.empty(N, dtype=dt)
    for n in order:
        if n == "idx":
            for i in range(N):
                data["idx"][i] = np.arange(i % 4, dtype=np.int32)
        else:
            data[n] = base[n]
    return data


@pytest.mark.parametrize("kind", ["descending", "list property"])
def test_transform_file_reads_every_valid_layout(splats_kernel, monkeypatch, tmp_path, kind):
    """Issue 22: properties in descending order (z y x, rot_3 … rot_0) made a negative-stride
    view (torch's raw error), a list property in 'vertex' numpy's TypeError. Now the file
    comes out as read_ply + transform + write_ply give it, the list kept, on both paths."""
    names = graphdeco_names(2)
    order = names[::-1] if kind == "descending" else names + ["idx"]
    data = _reordered_table(50, 2, order)
    el = plyfile.PlyElement.describe(data, "vertex", val_types={"idx": "i4"},
                                     len_types={"idx": "u1"})
    src = tmp_path / "src.ply"
    plyfile.PlyData([el], text=False, byte_order="<").write(str(src))
    R, t = random_rotation(97), torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
    want = transform(read_ply(src), R, t, 2.0)
    for no_ext in ("", "1"):
        monkeypatch.setenv("TORCH_SH_NO_EXT", no_ext)
        dst = transform_file(src, tmp_path / f"out{no_ext}.ply", R, t, 2.0)
        got = read_ply(dst)
        for role in ROLES:
            assert torch.equal(getattr(got, role), getattr(want, role)), (kind, no_ext, role)
        v = plyfile.PlyData.read(str(dst))["vertex"]
        assert [p.name for p in v.properties] == order
        if kind == "list property":
            assert all(np.array_equal(a, b) for a, b in zip(v["idx"], data["idx"]))
    assert _cli("splat-transform", src, "--scale", 2.0, "--out", tmp_path / "cli.ply",
                "--quiet") == 0
    assert torch.equal(read_ply(tmp_path / "cli.ply").means, 2 * read_ply(src).means)


def _refused(bad, msg: str, out) -> None:
    """Reading ``bad`` and transforming it to ``out`` both raise ``msg``; ``out`` is not
    written."""
    with pytest.raises(ValueError, match=msg):
        read_ply(bad)
    with pytest.raises(ValueError, match=msg):
        transform_file(bad, out, scale=2.0)
    assert not out.exists()


def test_negative_vertex_count_names_the_file(tmp_path):
    """Issue 22: ``element vertex -5`` gave numpy's "negative dimensions are not allowed"."""
    src = write_graphdeco(tmp_path / "ok.ply", graphdeco_table(5, 1))
    bad = tmp_path / "neg.ply"
    bad.write_bytes(src.read_bytes().replace(b"element vertex 5", b"element vertex -5"))
    _refused(bad, r"neg\.ply: not a readable PLY file \(element 'vertex' has the negative "
                  r"count -5", tmp_path / "out.ply")


def test_fused_overflow_message_counts_the_whole_batch(splats_kernel, monkeypatch):
    """Issue 22: the kernel stops at its first bad tile, and the message counted the rows it
    had not written ("117 Gaussian(s)" where the eager path says 3334): now word for word
    the eager message."""
    big = random_splats(10000, 1, torch.float32, seed=98)
    big.means[::3] = torch.tensor([3e38, 1.0, 2.0])
    for chunk in (None, 4096):
        with pytest.raises(ValueError) as fused:
            transform(big, scale=2.0, chunk=chunk)
        with pytest.raises(ValueError) as eager:
            _eager(monkeypatch, transform, big, scale=2.0, chunk=chunk)
        assert str(fused.value) == str(eager.value)
        n = 3334 if chunk is None else 1366                          # rows 0, 3, … below 4096
        assert f"overflow when transformed in {n} Gaussian(s)" in str(fused.value)


def test_from_3dgs_refuses_mixed_dtypes():
    """Issue 22: float32 f_dc with float64 f_rest was promoted silently (dtype policy (a));
    Splats from a file that stores them apart still gives coefficients (the wider dtype)."""
    with pytest.raises(TypeError, match="features_dc and features_rest must share one dtype"):
        from_3dgs(torch.zeros(2, 3), torch.zeros(2, 9, dtype=torch.float64))
    with pytest.raises(TypeError, match="must share one dtype"):
        from_3dgs(torch.zeros(2, 1, 3, dtype=torch.float64), torch.zeros(2, 3, 3),
                  channels_last=True)
    s = Splats(torch.zeros(2, 3), torch.zeros(2, 3), torch.zeros(2, 9, dtype=torch.float64))
    assert s.coeffs().dtype == torch.float64


def test_single_packed_record_and_empty_template(tmp_path):
    """Found attacking issue 22: one Gaussian in records packed by a uchar property kept its
    odd row stride (numpy's ascontiguousarray leaves a single row as it is; torch refuses
    it), and write_ply of an empty scene read from a file raised torch's reshape error."""
    data = graphdeco_table(1, 1, extra=[("red", "u1")])
    src = write_graphdeco(tmp_path / "one.ply", data)
    R = random_rotation(99)
    want = transform(read_ply(src), R, scale=2.0)
    got = read_ply(transform_file(src, tmp_path / "out.ply", R, scale=2.0))
    for role in ROLES:
        assert torch.equal(getattr(got, role), getattr(want, role)), role
    empty = read_ply(write_graphdeco(tmp_path / "empty.ply", graphdeco_table(0, 1)))
    assert len(read_ply(write_ply(tmp_path / "empty2.ply", transform(empty, R)))) == 0


# ----------------------------------------------------------------------------- issue 22, attack
def test_unparsable_files_and_folders_are_named(tmp_path):
    """Found attacking issue 22: a truncated or empty PLY gave plyfile's own error without
    the file name ("element 'vertex': row 2: early end-of-file"; the CLI added it, Python
    callers looping over files got none), and transform_file to an existing folder with
    overwrite=True os.replace's IsADirectoryError about a temporary file."""
    src = write_graphdeco(tmp_path / "ok.ply", graphdeco_table(5, 1))
    body = src.read_bytes()
    cases = {"short.ply": body[:-20], "empty.ply": b"",
             "count.ply": body.replace(b"element vertex 5", b"element vertex 1000000000000")}
    for name, data in cases.items():
        bad = tmp_path / name
        bad.write_bytes(data)
        _refused(bad, rf"{name.replace('.', '[.]')}: not a readable PLY file \(",
                 tmp_path / "out.ply")
    (tmp_path / "folder").mkdir()
    for overwrite in (False, True):
        with pytest.raises(IsADirectoryError, match=r"folder: a folder; transform_file writes "
                                                     r"one PLY file"):
            transform_file(src, tmp_path / "folder", scale=2.0, overwrite=overwrite)


@pytest.mark.parametrize("half", [torch.float16, torch.bfloat16])
def test_a_half_precision_rotation_moves_splats(half):
    """Found attacking issue 22: R.half() of a rotation is orthonormal only to ~8e-4
    (bfloat16 6e-3), so transform refused every half R against 1e-5; the tolerance is at
    least 2 eps of R's dtype (as torch_sh.rotation checks it), and a non-rotation is still
    refused."""
    from torch_sh.rotation import nearest_rotation

    s = random_splats(20, 2, torch.float32, seed=90)
    R = random_rotation(91)
    Rh = R.to(half)
    out = transform(s, Rh)
    ref = transform(s, nearest_rotation(Rh.double()))     # what transform does with Rh
    torch.testing.assert_close(out.means, ref.means, rtol=0, atol=0)
    with pytest.raises(ValueError, match="R must be a rotation matrix"):
        transform(s, (R + 0.05).to(half))
