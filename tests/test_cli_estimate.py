"""``torch-sh estimate`` from the command line (issue 24, issue 23 item 9): an environment
map from glossy images (``--brdf``), relight's output folder as input, outputs named by map
and image, and the warning where the normals leave bands unconstrained."""

import json

import torch

import torch_sh
from tests.conftest import run_cli
from tests.test_estimate import known_map, render, sphere
from torch_sh.brdf import GGX
from torch_sh.io import read_exr, write_exr

NORMAL, ALBEDO = ["N.x", "N.y", "N.z"], ["albedo.R", "albedo.G", "albedo.B"]
SPEC, VIEW = ["specular.R", "specular.G", "specular.B"], ["V.x", "V.y", "V.z"]


def _write_gbuffer(path, gb):
    fields, names = [gb.normal[0]], list(NORMAL)
    for t, n in ((gb.albedo, ALBEDO), (gb.specular, SPEC), (gb.view, VIEW)):
        if t is not None:
            fields.append(t[0])
            names += n
    write_exr(path, torch.cat(fields).float(), names)


def _glossy_set(tmp_path, n=24):
    """A GGX 0.5 and a matte sphere under the known 16×32 map: images and G-buffers."""
    true = torch_sh.Environment(known_map(16, torch.float32))
    g = sphere(n, specular=(1.0, 1.0, 1.0), dtype=torch.float32)
    m = sphere(n, albedo=(0.8, 0.8, 0.8), dtype=torch.float32)
    (tmp_path / "gb").mkdir()
    (tmp_path / "img").mkdir()
    for name, gb, brdf in (("glossy", g, GGX(0.5)), ("matte", m, None)):
        _write_gbuffer(tmp_path / "gb" / f"{name}.exr", gb)
        write_exr(tmp_path / "img" / f"{name}.exr", render(gb, brdf, true)[0])
    return true


def test_brdf_fits_an_environment_map_that_environment_load_reads(tmp_path, capsys):
    true = _glossy_set(tmp_path)
    code, out, err = run_cli(["estimate", tmp_path / "img", "--gbuffer", tmp_path / "gb",
                              "--shared", "--brdf", "ggx:0.5", "--envmap-size", "8x16",
                              "--steps", "40", "--out", tmp_path / "e", "--quiet"], capsys)
    assert code == 0, err
    env = torch_sh.Environment.load(tmp_path / "e" / "shared.env.exr")
    assert env.layout == "latlong" and env.image.shape == (1, 3, 8, 16)
    assert read_exr(tmp_path / "e" / "shared.env.exr").header["envmap"] == 0  # lat-long
    # the map's mean radiance is the true map's (the fit is in the images' units)
    ratio = float(env.image.mean() / true.image.mean())
    assert 0.8 < ratio < 1.25, ratio
    d = torch.load(tmp_path / "e" / "shared.sh.pt", weights_only=True)
    j = json.loads((tmp_path / "e" / "shared.sh.json").read_text())
    assert d["coeffs"].shape == (3, 9) and j["envmap"] == "shared.env.exr"
    assert 0 < j["directions"] <= 128 and j["relative_error"] < 0.05
    assert "shared.env.exr: 8x16 map" in out and "texels constrained" in out


def test_envmap_size_beyond_what_the_images_resolve_is_refused(tmp_path, capsys):
    _glossy_set(tmp_path, n=16)
    code, _, err = run_cli(["estimate", tmp_path / "img", "--gbuffer", tmp_path / "gb",
                            "--shared", "--brdf", "ggx:0.5", "--envmap-size", "128x256",
                            "--out", tmp_path / "e", "--quiet"], capsys)
    assert code == 2 and "far beyond what shared's images resolve" in err, err
    assert len(err.strip().splitlines()) == 1 and not (tmp_path / "e").exists()
    for bad in ("32x32", "4x8", "big"):
        code, _, err = run_cli(["estimate", tmp_path / "img", "--gbuffer", tmp_path / "gb",
                                "--brdf", "ggx:0.5", "--envmap-size", bad, "--out",
                                tmp_path / "e"], capsys)
        assert code == 2 and "--envmap-size must be HxW with W = 2H" in err, (bad, err)


def _relit(tmp_path, capsys):
    """relight of two G-buffers (one camera view each) under two maps: OUT/MAP/NAME.exr."""
    (tmp_path / "gb").mkdir()
    for name, view in (("front", (1.0, 0.0, 0.0)), ("side", (0.0, 1.0, 0.0))):
        _write_gbuffer(tmp_path / "gb" / f"{name}.exr",
                       sphere(16, view=view, albedo=(0.8, 0.8, 0.8), dtype=torch.float32))
    (tmp_path / "maps").mkdir()
    for name, H in (("sky", 16), ("dusk", 8)):
        write_exr(tmp_path / "maps" / f"{name}.exr", known_map(H, torch.float32),
                  envmap="latlong")
    code, _, err = run_cli(["relight", tmp_path / "gb", "--envmap", tmp_path / "maps",
                            "--out", tmp_path / "r", "--no-png", "--quiet"], capsys)
    assert code == 0, err


def test_relights_output_folder_is_read_through_its_map_folders(tmp_path, capsys):
    """Before: "image folder ... holds no .exr files" (exit 2); outputs were named
    front-1, front-2 by position. Now each image pairs with the G-buffer of its name and
    its outputs are MAP_NAME."""
    _relit(tmp_path, capsys)
    code, out, err = run_cli(["estimate", tmp_path / "r", "--gbuffer", tmp_path / "gb",
                              "--out", tmp_path / "e", "--quiet"], capsys)
    assert code == 0, err
    names = sorted(p.name for p in (tmp_path / "e").glob("*.sh.pt"))
    assert names == ["dusk_front.sh.pt", "dusk_side.sh.pt", "sky_front.sh.pt",
                     "sky_side.sh.pt"]
    assert "4 lighting(s)" in out
    # each fit is of its own image and G-buffer: the side view's image under the front
    # view's normals would leave a large residual
    for n in names:
        j = json.loads((tmp_path / "e" / n.replace(".pt", ".json")).read_text())
        assert j["gbuffer"].endswith(n.split("_")[1].replace(".sh.pt", ".exr"))
        assert j["relative_residual"] < 0.05, (n, j["relative_residual"])


def test_one_view_warns_which_bands_are_unconstrained(tmp_path, capsys):
    """A sphere seen from one side: normals over half the sphere. Before: no word (the fit
    was 9-60 % off on bands 0-2 with a small residual). Now one warning line per fit, naming
    the bands; normals all around (a shared fit of four views) give none."""
    _relit(tmp_path, capsys)
    code, _, err = run_cli(["estimate", tmp_path / "r" / "sky" / "front.exr", "--gbuffer",
                            tmp_path / "gb" / "front.exr", "--out", tmp_path / "e",
                            "--quiet"], capsys)
    assert code == 0
    lines = [x for x in err.splitlines() if "warning" in x]
    assert len(lines) == 1 and "front: the normals cover" in lines[0], err
    assert "band(s) 0-2 are unconstrained" in lines[0] or "band(s) 1-2" in lines[0], lines
    # four views around the sphere, one shared fit: no warning
    for name, view in (("back", (-1.0, 0.0, 0.0)), ("left", (0.0, -1.0, 0.0)),
                       ("top", (0.1, 0.1, 1.0)), ("bottom", (0.1, -0.1, -1.0))):
        _write_gbuffer(tmp_path / "gb" / f"{name}.exr",
                       sphere(16, view=view, albedo=(0.8, 0.8, 0.8), dtype=torch.float32))
    code, _, err = run_cli(["relight", tmp_path / "gb", "--envmap", tmp_path / "maps" /
                            "sky.exr", "--out", tmp_path / "r2", "--no-png", "--quiet"],
                           capsys)
    assert code == 0, err
    code, _, err = run_cli(["estimate", tmp_path / "r2" / "sky", "--gbuffer", tmp_path / "gb",
                            "--shared", "--out", tmp_path / "e2", "--quiet"], capsys)
    assert code == 0 and "warning" not in err, err


def test_steps_default_is_the_fits():
    """The parser keeps its defaults as literals (no torch_sh.estimate import at start-up):
    --steps must stay fit_environment's."""
    from torch_sh.cli.parser import build_parser
    from torch_sh.estimate import STEPS
    args = build_parser().parse_args(["estimate", "img.exr", "--gbuffer", "gb.exr"])
    assert args.steps == STEPS
