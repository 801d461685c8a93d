"""The torch-sh command line on tiny inputs: every subcommand, its outputs and error paths.

Error contract: a user mistake ends with exit code 2 and one line on stderr, and a failed
run leaves the folder tree exactly as it found it.
"""

import io
import json
import math
import os
import pickle
import sys

import cv2
import pytest
import torch

from tests.conftest import run_cli
from torch_sh import cli
from torch_sh.cli import _common, main
from torch_sh.cli import maps as cli_maps
from torch_sh.io import read_exr, write_exr
from torch_sh.scenes import procedural_sky, sphere_scene


@pytest.fixture
def sky_exr(tmp_path):
    p = tmp_path / "sky.exr"
    write_exr(p, procedural_sky(16, 32), envmap="latlong")
    return p


def _sunny(H):
    """A lat-long sky whose sun rings: its truncated SH go negative."""
    return procedural_sky(H, 2 * H, sun_intensity=3e3, sun_sharpness=60.0)


def _probe(S):
    """A square (angular-probe) map without an envmap attribute: smooth, positive."""
    t = torch.linspace(0, math.pi, S)
    return 1 + 0.5 * torch.stack([torch.sin(t)[:, None] * torch.cos(t)[None, :],
                                  torch.cos(t)[:, None] ** 2 + 0 * t, torch.sin(t)[None, :]
                                  + 0 * t[:, None]])


def _gbuffer_pt(path, batch=1, scale=None):
    """A tiny sphere G-buffer ``(batch, C, 12, 20)`` saved as .pt; item b's albedo is
    multiplied by ``scale[b]``."""
    s = sphere_scene(12, 20)
    albedo = s["albedo"].repeat(batch, 1, 1, 1)
    if scale is not None:
        albedo = albedo * torch.tensor(scale)[:, None, None, None]
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"normal": s["normal"].repeat(batch, 1, 1, 1), "albedo": albedo}, path)
    return path


_run = run_cli


def _tree(root):
    """Every file and folder under root, with file sizes: a snapshot to compare."""
    return {(str(p.relative_to(root)), p.stat().st_size if p.is_file() else -1)
            for p in root.rglob("*")}


def _one_line_error(code, err, *needles):
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


# ----------------------------------------------------------------------------- happy paths
def test_demo(tmp_path, capsys):
    """The demo's files; its sample G-buffer (Blender pass names, issue 23 item 11) reads
    back as the scene it shaded and relights as the demo did."""
    code, out, _ = _run(["demo", "--out", tmp_path, "--width", "48", "--height", "32",
                         "--env-height", "32", "--l-max", "4"], capsys)
    assert code == 0
    assert "ShadingPlan" in out and "Y00" in out
    for name in ("sky.exr", "sky.png", "irradiance.exr", "irradiance.png", "relit.exr",
                 "relit.png", "gbuffer.exr", "camera.json"):
        assert (tmp_path / name).is_file()
    from torch_sh.data import read_gbuffer

    gb = read_gbuffer(tmp_path / "gbuffer.exr", "blender", tmp_path / "camera.json")
    s = sphere_scene(32, 48)
    m = s["mask"][0, 0]
    assert torch.equal(gb.mask, s["mask"])
    for f in ("normal", "albedo", "specular", "roughness", "view"):
        torch.testing.assert_close(getattr(gb, f)[..., m], s[f][..., m], atol=1e-5, rtol=0)
    assert torch.equal(gb.material[..., m], s["material"][..., m])
    command = out.strip().splitlines()[-1].partition("yourself: torch-sh ")[2].split()
    assert command[:2] == ["relight", str(tmp_path / "gbuffer.exr")], out
    code, _, err = _run(command + ["--out", tmp_path / "r", "--quiet"], capsys)
    assert code == 0, err
    mine, demo = (read_exr(p).pixels for p in (tmp_path / "r" / "sky" / "gbuffer.exr",
                                               tmp_path / "relit.exr"))
    assert float((mine - demo).abs().mean() / demo.mean()) < 0.01


def test_project(sky_exr, tmp_path):
    assert main(["project", str(sky_exr), "--l-max", "2", "--out", str(tmp_path / "s")]) == 0
    data = json.loads((tmp_path / "s.sh.json").read_text())
    assert len(data["coeffs"]) == 3 and len(data["coeffs"][0]) == 9
    pt = torch.load(tmp_path / "s.sh.pt", weights_only=True)
    assert pt["coeffs"].shape == (3, 9)
    assert (tmp_path / "s.sh.png").is_file()


def test_irradiance(sky_exr, tmp_path):
    assert main(["irradiance", str(sky_exr), "--height", "8", "--out", str(tmp_path / "e")]) == 0
    assert read_exr(tmp_path / "e.irradiance.exr").pixels.shape == (3, 8, 16)


def test_relight_pt_and_exr(sky_exr, tmp_path):
    s = sphere_scene(12, 20)
    torch.save({"normal": s["normal"], "albedo": s["albedo"]}, tmp_path / "g.pt")
    chans = torch.cat([s["normal"][0], s["albedo"][0]])
    write_exr(tmp_path / "g.exr", chans, ["N.x", "N.y", "N.z", "albedo.R", "albedo.G",
                                          "albedo.B"])
    assert main(["relight", str(tmp_path / "g.pt"), str(tmp_path / "g.exr"), "--envmap",
                 str(sky_exr), str(sky_exr), "--out", str(tmp_path / "o"), "--quiet"]) == 0
    # the same stems twice: outputs get distinct names, none is overwritten
    exrs = sorted(str(p.relative_to(tmp_path / "o")) for p in (tmp_path / "o").rglob("*.exr"))
    assert exrs == ["sky-1/g-1.exr", "sky-1/g-2.exr", "sky-2/g-1.exr", "sky-2/g-2.exr"]


def test_relight_glossy_exr(sky_exr, tmp_path, capsys):
    s = sphere_scene(12, 20)
    chans = torch.cat([s["normal"][0], s["albedo"][0], s["specular"][0] + 0.2, s["view"][0]])
    names = ["N.x", "N.y", "N.z", "albedo.R", "albedo.G", "albedo.B", "specular.R",
             "specular.G", "specular.B", "V.x", "V.y", "V.z"]
    write_exr(tmp_path / "g.exr", chans, names)
    out = tmp_path / "o"
    assert main(["relight", str(tmp_path / "g.exr"), "--envmap", str(sky_exr), "--brdf",
                 "phong:20", "--l-max", "4", "--out", str(out), "--quiet"]) == 0
    assert main(["relight", str(tmp_path / "g.exr"), "--envmap", str(sky_exr), "--out",
                 str(tmp_path / "d"), "--quiet"]) == 0
    glossy = read_exr(out / "sky" / "g.exr").pixels
    diffuse = read_exr(tmp_path / "d" / "sky" / "g.exr").pixels
    assert (glossy - diffuse).abs().max() > 0 and (glossy >= diffuse - 1e-6).all()


def test_bench_runs_scripts_and_writes_the_report(tmp_path, capsys):
    d = tmp_path / "benchmarks"
    d.mkdir()
    (d / "fast.py").write_text("import sys\nprint('| l_max | ms |')\n"
                               "print('--quick' in sys.argv)\n")
    (d / "_helper.py").write_text("raise SystemExit('helpers are not benchmarks')\n")
    code, out, _ = _run(["bench", "--dir", d, "--quick", "--out", tmp_path / "r"], capsys)
    assert code == 0
    report = (tmp_path / "r" / "REPORT.md").read_text()
    assert "## fast" in report and "| l_max | ms |" in report and "True" in report
    assert "1 script(s)" in out.splitlines()[-1] and "per script" in out.splitlines()[-1]
    (d / "broken.py").write_text("raise SystemExit(3)\n")
    code, _, err = _run(["bench", "--dir", d, "--out", tmp_path / "r", "--overwrite"], capsys)
    _one_line_error(code, err, "broken.py")
    code, _, err = _run(["bench", "--dir", d, "--only", "nothing", "--out", tmp_path / "q"],
                        capsys)
    _one_line_error(code, err, "nothing")
    assert not (tmp_path / "q").exists()


# ----------------------------------------------------------------------------- 11.12 names
@pytest.mark.parametrize("gbuffers, maps", [
    (["d1/a.pt", "d2/a.pt", "a_1.pt"], ["m.exr"]),
    (["x__y.pt", "x.pt"], ["z.exr", "y__z.exr"]),
    (["A.pt", "a.pt"], ["s.exr", "S.exr"]),  # case-insensitive file systems
])
def test_relight_every_render_gets_its_own_file(gbuffers, maps, tmp_path, capsys):
    for i, g in enumerate(gbuffers):
        _gbuffer_pt(tmp_path / g, scale=[1.0 / (i + 1)])
    for m in maps:
        write_exr(tmp_path / m, procedural_sky(8, 16), envmap="latlong")
    out = tmp_path / "o"
    code, _, err = _run(["relight", *[tmp_path / g for g in gbuffers], "--envmap",
                         *[tmp_path / m for m in maps], "--out", out], capsys)
    assert code == 0, err
    exrs = sorted(out.rglob("*.exr"))
    assert len(exrs) == len(gbuffers) * len(maps)
    assert len({str(p).casefold() for p in exrs}) == len(exrs)
    assert len(list(out.rglob("*.png"))) == len(exrs)
    # G-buffer i has albedo / (i + 1): each file holds its own render
    means = sorted(float(read_exr(p).pixels.mean()) for p in exrs)
    assert len({round(m, 6) for m in means}) == len(gbuffers)


def test_plan_outputs_refuses_two_outputs_on_one_file(tmp_path):
    with pytest.raises(_common.UserError, match="both"):
        _common._plan_outputs([tmp_path / "a.exr", tmp_path / "b.exr", tmp_path / "A.exr"], False)
    assert not any(tmp_path.iterdir())


# ----------------------------------------------------------------------------- 11.13 ints
@pytest.mark.parametrize("argv, option", [
    (["demo", "--width", "0"], "--width"),
    (["demo", "--height", "-3"], "--height"),
    (["demo", "--env-height", "4"], "--env-height"),
    (["demo", "--l-max", "1"], "--l-max"),
    (["project", "{sky}", "--l-max", "-1"], "--l-max"),
    (["project", "{sky}", "--l-max", "two"], "--l-max"),
    (["irradiance", "{sky}", "--height", "0"], "--height"),
    (["relight", "{g}", "--envmap", "{sky}", "--l-max", "-1"], "--l-max"),
    (["relight", "{g}", "--envmap", "{sky}", "--tolerance", "0"], "--tolerance"),
    (["relight", "{g}", "--envmap", "{sky}", "--batch-size", "0"], "--batch-size"),
    (["relight", "{g}", "--envmap", "{sky}", "--batch-size", "-1"], "--batch-size"),
    (["relight", "{g}", "--envmap", "{sky}", "--workers", "-1"], "--workers"),
])
def test_numeric_options_are_usage_errors(argv, option, sky_exr, tmp_path, capsys,
                                          monkeypatch):
    monkeypatch.chdir(tmp_path)
    g = _gbuffer_pt(tmp_path / "g.pt")
    before = _tree(tmp_path)
    code, _, err = _run([a.format(sky=sky_exr, g=g) for a in argv], capsys)
    _one_line_error(code, err, option)
    assert _tree(tmp_path) == before


# ----------------------------------------------------------------------------- 11.14 l_max
@pytest.mark.parametrize("argv", [
    ["project", "{sky}", "--l-max", "1000", "--out", "{tmp}/p"],
    ["demo", "--l-max", "1000", "--env-height", "32", "--width", "8", "--height", "8",
     "--out", "{tmp}/demo"],
])
def test_l_max_the_map_cannot_hold_is_refused_up_front(argv, sky_exr, tmp_path, capsys):
    before = _tree(tmp_path)
    code, _, err = _run([a.format(sky=sky_exr, tmp=tmp_path) for a in argv], capsys)
    _one_line_error(code, err, "--l-max 1000", "resolves l <")
    assert _tree(tmp_path) == before


def test_l_max_over_the_memory_budget_is_refused_with_the_estimate(sky_exr, tmp_path,
                                                                    capsys, monkeypatch):
    monkeypatch.setattr(_common, "_available_memory", lambda: 10_000)
    before = _tree(tmp_path)
    code, _, err = _run(["project", sky_exr, "--l-max", "4", "--out", tmp_path / "p"], capsys)
    line = _one_line_error(code, err, "memory", "smaller --l-max")
    assert "KiB" in line or "MiB" in line
    fits = int(line.split("smaller --l-max (")[1].split()[0])  # the way out works
    assert 0 <= fits < 4
    code, _, _ = _run(["project", sky_exr, "--l-max", fits, "--out", tmp_path / "p"], capsys)
    assert code == 0
    before = _tree(tmp_path)
    code, _, err = _run(["demo", "--l-max", "4", "--env-height", "32", "--out",
                         tmp_path / "d"], capsys)
    _one_line_error(code, err, "memory")
    assert _tree(tmp_path) == before


def test_l_max_above_the_map_resolution_gets_a_note(sky_exr, tmp_path, capsys):
    code, _, err = _run(["project", sky_exr, "--l-max", "8", "--out", tmp_path / "p"], capsys)
    assert code == 0 and "resolves about l < 8" in err


# ----------------------------------------------------------------------------- 11.18 errors
def test_relight_batched_pt_gbuffer_writes_one_render_per_item(sky_exr, tmp_path, capsys):
    g = _gbuffer_pt(tmp_path / "g.pt", batch=2, scale=[1.0, 0.5])
    code, _, err = _run(["relight", g, "--envmap", sky_exr, "--out", tmp_path / "o"], capsys)
    assert code == 0, err
    a = read_exr(tmp_path / "o" / "sky" / "g_b0.exr").pixels
    b = read_exr(tmp_path / "o" / "sky" / "g_b1.exr").pixels
    assert torch.allclose(b, 0.5 * a, rtol=1e-5, atol=1e-7) and a.max() > 0


def _setup_failure(kind, tmp_path, sky_exr):
    """argv of a run that must fail, and a word its message must hold."""
    g = _gbuffer_pt(tmp_path / "g.pt")
    if kind == "out_is_a_file":
        (tmp_path / "taken").write_text("x")
        return ["relight", g, "--envmap", sky_exr, "--out", tmp_path / "taken"], "taken"
    if kind == "parent_is_a_file":
        (tmp_path / "f.txt").write_text("x")
        return ["irradiance", sky_exr, "--out", tmp_path / "f.txt" / "e"], "f.txt"
    if kind == "output_is_a_folder":
        (tmp_path / "o" / "sky" / "g.png").mkdir(parents=True)
        return ["relight", g, "--envmap", sky_exr, "--out", tmp_path / "o"], "g.png"
    if kind == "garbage_pt":
        (tmp_path / "bad.pt").write_bytes(b"garbage" * 10)
        return ["relight", tmp_path / "bad.pt", "--envmap", sky_exr, "--out",
                tmp_path / "o"], "bad.pt"
    if kind == "pt_not_tensors":
        torch.save({"normal": [1, 2, 3]}, tmp_path / "list.pt")
        return ["relight", tmp_path / "list.pt", "--envmap", sky_exr, "--out",
                tmp_path / "o"], "normal"
    if kind == "pt_batch_mismatch":
        s = sphere_scene(12, 20)
        torch.save({"normal": s["normal"].repeat(2, 1, 1, 1), "albedo": s["albedo"]},
                   tmp_path / "mix.pt")
        return ["relight", tmp_path / "mix.pt", "--envmap", sky_exr, "--out",
                tmp_path / "o"], "mix.pt"
    if kind == "bad_brdf":
        return ["relight", g, "--envmap", sky_exr, "--brdf", "mirror", "--out",
                tmp_path / "o"], "phong:VALUE"
    if kind == "brdf_without_channels":
        return ["relight", g, "--envmap", sky_exr, "--brdf", "ggx:0.5", "--out",
                tmp_path / "o"], "V.x"
    if kind == "missing_map":
        return ["project", tmp_path / "missing.exr", "--out", tmp_path / "o/"], "missing.exr"
    if kind == "gbuffer_without_normals":
        write_exr(tmp_path / "bad.exr", torch.ones(3, 4, 4))
        return ["relight", tmp_path / "bad.exr", "--envmap", sky_exr, "--out",
                tmp_path / "o"], "N.x"
    if kind == "map_unusable":  # also: the square-map note is not printed on failure
        probe = _probe(8)
        probe[:, 3, 4] = -1.0  # a map of any size relights (test_a_tiny_map_relights); this not
        write_exr(tmp_path / "bad_probe.exr", probe)
        return ["relight", g, "--envmap", tmp_path / "bad_probe.exr", "--out",
                tmp_path / "o"], "negative radiance"
    raise AssertionError(kind)


@pytest.mark.parametrize("kind", ["out_is_a_file", "parent_is_a_file", "output_is_a_folder",
                                  "garbage_pt", "pt_not_tensors", "pt_batch_mismatch",
                                  "bad_brdf", "brdf_without_channels", "missing_map",
                                  "gbuffer_without_normals", "map_unusable"])
def test_failures_are_one_line_and_leave_nothing_behind(kind, sky_exr, tmp_path, capsys):
    argv, needle = _setup_failure(kind, tmp_path, sky_exr)
    before = _tree(tmp_path)
    code, _, err = _run(argv, capsys)
    line = _one_line_error(code, err, needle)
    assert ".tmp" not in line  # no temporary file name leaks into the message
    assert _tree(tmp_path) == before


def test_a_tiny_map_relights(tmp_path, capsys):
    """A map too small for an 8-row prefiltered chain (an 8 x 8 probe: 4 rows per pi) gets an
    8-row chain base (torch_sh.environment) and relights; it was refused as "too small"
    before. The square-map note is printed once the run's checks passed."""
    g = _gbuffer_pt(tmp_path / "g.pt")
    write_exr(tmp_path / "tiny.exr", _probe(8))
    code, _, err = _run(["relight", g, "--envmap", tmp_path / "tiny.exr", "--out",
                         tmp_path / "o", "--no-png"], capsys)
    assert code == 0, err
    assert "read as an angular light probe" in err
    img = read_exr(tmp_path / "o" / "tiny" / "g.exr").pixels
    assert torch.isfinite(img).all() and img.max() > 0


def test_unwritable_folder_is_refused_before_writing(sky_exr, tmp_path, capsys, monkeypatch):
    locked = tmp_path / "locked"
    locked.mkdir()
    real = os.access
    monkeypatch.setattr(_common.os, "access", lambda p, mode: real(p, mode)
                        and os.path.realpath(p) != str(locked.resolve()))
    code, _, err = _run(["project", sky_exr, "--l-max", "2", "--out", locked / "sub" / "s"],
                        capsys)
    _one_line_error(code, err, "locked", "not writable")
    assert not any(locked.iterdir())


@pytest.mark.parametrize("fail_at", [1, 2])
def test_a_disk_full_keeps_the_recorded_renders_and_the_rerun_resumes(fail_at, sky_exr,
                                                                       tmp_path, capsys,
                                                                       monkeypatch):
    """A run-level error (disk full on write ``fail_at``) is one line, exit 2. Renders
    completed before it stay, journalled, so that the same command resumes; a failure on
    the first write leaves the tree as it was found."""
    import torch_sh.io

    g = _gbuffer_pt(tmp_path / "g.pt", batch=2)
    calls = []
    real = torch_sh.io.write_png

    def flaky(path, *a, **k):
        calls.append(path)
        if len(calls) == fail_at:
            raise OSError(28, "No space left on device")
        return real(path, *a, **k)

    monkeypatch.setattr(torch_sh.io, "write_png", flaky)
    before = _tree(tmp_path)
    argv = ["relight", g, "--envmap", sky_exr, "--out", tmp_path / "o" / "p"]
    code, _, err = _run(argv, capsys)
    _one_line_error(code, err, "No space left")
    out = tmp_path / "o" / "p"
    if fail_at == 1:
        assert _tree(tmp_path) == before
        return
    assert "resume" in err
    assert sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()) == \
        [".torch_sh/rank-0.jsonl", "sky/g_b0.exr", "sky/g_b0.png"]
    monkeypatch.setattr(torch_sh.io, "write_png", real)
    code, stdout, err = _run(argv + ["--quiet"], capsys)
    assert code == 0, err
    assert "wrote 1 render(s)" in stdout and "1 already complete" in stdout


def _glossy_pt(path):
    """A sphere G-buffer with specular, view and material channels (materials 1, 2, 3)."""
    s = sphere_scene(12, 20)
    torch.save({k: s[k] for k in ("normal", "albedo", "specular", "view", "material")}, path)
    return path


@pytest.mark.parametrize("argv, needle", [
    (["--device", f"cuda:{torch.cuda.device_count()}"], "CUDA device"),  # one too many
    (["--device", "meta"], "cpu, cuda or cuda:N, got 'meta'"),
    (["--device", "nonsense"], "cpu, cuda or cuda:N, got 'nonsense'"),
    (["--material", "99999999999999999999=ggx:0.3"], "[0, 2**63 - 1]"),
    (["--material=-1=ggx:0.3"], "[0, 2**63 - 1]"),
])
def test_relight_bad_device_or_material_id_is_one_line(argv, needle, sky_exr, tmp_path,
                                                        capsys):
    g = _glossy_pt(tmp_path / "g.pt")
    before = _tree(tmp_path)
    code, _, err = _run(["relight", g, "--envmap", sky_exr, "--out", tmp_path / "o", *argv],
                        capsys)
    _one_line_error(code, err, needle)
    assert _tree(tmp_path) == before


@pytest.mark.parametrize("camera, needle", [
    ('{"fx": 20, "fy": 20, "cx": 9.5, "cy": 5.5, "R": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], '
     '"t": [NaN, 0, 0]}', "pose must be finite"),
    ('{"fx": 20, "fy": 20, "cx": 9.5, "cy": 5.5, "R": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], '
     '"t": [0, 0, 0], "width": 1e999, "height": 12}', "width must be an integer"),
    ("[" * 100000 + "]" * 100000, "nested too deeply"),
])
def test_relight_bad_camera_json_is_one_line(camera, needle, sky_exr, tmp_path, capsys):
    """A camera with a NaN centre made every view NaN (NaN renders, exit 0); an infinite
    width and deep nesting gave OverflowError and RecursionError tracebacks."""
    torch.save({"depth": torch.full((1, 1, 12, 20), 3.0)}, tmp_path / "d.pt")
    (tmp_path / "cam.json").write_text(camera)
    before = _tree(tmp_path)
    code, _, err = _run(["relight", tmp_path / "d.pt", "--camera", tmp_path / "cam.json",
                         "--envmap", sky_exr, "--out", tmp_path / "o"], capsys)
    _one_line_error(code, err, "--camera", needle)
    assert _tree(tmp_path) == before


def test_relight_depth_with_an_inf_background_and_non_finite_maps(sky_exr, tmp_path,
                                                                    capsys):
    """An EXR of depth ``Z`` that is ``inf`` where nothing was hit (what renderers write)
    relights with --camera (it was refused, with advice to pass allow_nonfinite=True, which
    the CLI has no option for); a map with a NaN pixel is refused with advice it can take."""
    z = torch.full((1, 12, 20), 3.0)
    z[:, :4] = float("inf")
    write_exr(tmp_path / "z.exr", z, ["Z"])
    (tmp_path / "cam.json").write_text(json.dumps(
        {"fx": 20, "fy": 20, "cx": 9.5, "cy": 5.5, "t": [0, 0, 3],
         "R": [[1, 0, 0], [0, -1, 0], [0, 0, -1]]}))  # looking down at the floor z = 0
    code, _, err = _run(["relight", tmp_path / "z.exr", "--camera", tmp_path / "cam.json",
                         "--envmap", sky_exr, "--out", tmp_path / "o", "--quiet"], capsys)
    assert code == 0, err
    img = read_exr(tmp_path / "o" / "sky" / "z.exr").pixels
    assert torch.isfinite(img).all() and img[:, 6:10].min() > 0 and (img[:, :4] == 0).all()
    bad = procedural_sky(16, 32)
    bad[1, 3, 5] = float("nan")
    write_exr(tmp_path / "nan.exr", bad, envmap="latlong")
    code, _, err = _run(["project", tmp_path / "nan.exr", "--out", tmp_path / "p/"], capsys)
    line = _one_line_error(code, err, "nan.exr", "not finite", "repair or clamp")
    assert "allow_nonfinite" not in line


def test_camera_and_manifest_that_are_no_regular_file_are_refused_unread(sky_exr, tmp_path,
                                                                          capsys):
    """A FIFO (or /dev/zero, which never ends) as --camera was read to its end; as
    --manifest it was 'no such manifest'. Both are one line naming what is expected."""
    import threading

    g = _gbuffer_pt(tmp_path / "g.pt")
    fifo = tmp_path / "cam.fifo"
    os.mkfifo(fifo)

    def writer():  # feeds "{}" to whoever opens the FIFO for reading
        with open(fifo, "w") as f:
            f.write("{}")

    t = threading.Thread(target=writer, daemon=True)
    t.start()
    try:
        for flag in ("--camera", "--manifest"):
            argv = ["relight", g, "--out", tmp_path / "o", flag, fifo] + (
                ["--envmap", sky_exr] if flag == "--camera" else [])
            code, _, err = _run(argv, capsys)
            _one_line_error(code, err, "cam.fifo: not a regular file")
    finally:
        fd = os.open(fifo, os.O_RDONLY | os.O_NONBLOCK)  # let the writer finish
        t.join(10)
        os.close(fd)
    assert not (tmp_path / "o").exists()


def test_workers_and_estimate_l_max_beyond_reason_are_one_line(sky_exr, tmp_path, capsys):
    """--workers 100000 forked 100000 DataLoader workers; estimate --l-max 10^20 raised
    a raw 'Storage size calculation overflowed' traceback."""
    from torch_sh.jobs import max_workers

    g = _gbuffer_pt(tmp_path / "g.pt")
    code, _, err = _run(["relight", g, "--envmap", sky_exr, "--out", tmp_path / "o",
                         "--workers", "100000"], capsys)
    _one_line_error(code, err, "--workers", f"[0, {max_workers()}]")
    with pytest.raises(ValueError, match="workers must be an int in"):
        from torch_sh.jobs import relight_dataset
        relight_dataset([str(g)], [str(sky_exr)], tmp_path / "o", workers=max_workers() + 1)
    write_exr(tmp_path / "img.exr", torch.ones(3, 12, 20))
    for l_max in ("100000000000000000000", "300"):
        code, _, err = _run(["estimate", tmp_path / "img.exr", "--gbuffer", g, "--out",
                             tmp_path / "e", "--l-max", l_max], capsys)
        _one_line_error(code, err, f"--l-max {l_max}", "of memory")
    assert not (tmp_path / "o").exists() and not (tmp_path / "e").exists()


@pytest.mark.parametrize("exc", [OSError(5, "Input/output error"), pickle.UnpicklingError("x"),
                                 MemoryError(), RuntimeError("DefaultCPUAllocator: can't "
                                                             "allocate memory: 1 GB")])
def test_expected_exceptions_are_one_line(exc, sky_exr, capsys, monkeypatch):
    def boom(args):
        raise exc

    monkeypatch.setattr(cli_maps, "cmd_project", boom)
    code, _, err = _run(["project", sky_exr], capsys)
    _one_line_error(code, err, "torch-sh project:")


def test_unexpected_exceptions_keep_their_traceback(sky_exr, monkeypatch):
    def boom(args):
        raise RuntimeError("a bug")

    monkeypatch.setattr(cli_maps, "cmd_project", boom)
    with pytest.raises(RuntimeError, match="a bug"):
        main(["project", str(sky_exr)])


# ----------------------------------------------------------------------------- 12.3 layouts
def test_per_map_layouts_and_square_maps(sky_exr, tmp_path, capsys):
    g = _gbuffer_pt(tmp_path / "g.pt")
    probe = tmp_path / "probe.exr"
    write_exr(probe, _probe(16))  # square, no envmap attribute
    colon = tmp_path / "c:sky.exr"            # a ':' in the name that is not a layout
    colon.write_bytes(sky_exr.read_bytes())
    code, _, err = _run(["relight", g, "--envmap", f"{probe}:angular", colon, "--out",
                         tmp_path / "o", "--quiet"], capsys)
    frame_note = ("torch-sh: note: angular probes that name no frame are read as Debevec's, "
                  "y up (--frame debevec); --frame torch_sh reads them as stored")
    assert code == 0 and err.strip() == frame_note, err
    assert {p.parent.name for p in (tmp_path / "o").rglob("g.exr")} == {"probe", "c:sky"}
    # a square map without a layout: read as an angular probe, with a one-line note
    code, _, err = _run(["project", probe, "--l-max", "2", "--out", tmp_path / "p"], capsys)
    notes = [ln for ln in err.splitlines() if ln.startswith("torch-sh: note:")]
    assert code == 0 and len(notes) == 2 and "angular" in notes[0], err
    assert notes[1] == frame_note, err
    # a layout the file contradicts: the message names the CLI's words, not Python's
    code, _, err = _run(["project", f"{sky_exr}:angular", "--out", tmp_path / "q"], capsys)
    line = _one_line_error(code, err, "sky.exr:angular")
    assert "layout=" not in line
    code, _, err = _run(["irradiance", sky_exr, "--layout", "angular"], capsys)
    assert "--layout angular" in _one_line_error(code, err)
    odd = tmp_path / "odd.exr"
    write_exr(odd, torch.ones(3, 8, 24))
    code, _, err = _run(["project", odd], capsys)
    line = _one_line_error(code, err, "--layout", ":LAYOUT")
    assert "layout=" not in line


# ----------------------------------------------------------------------------- 12.4 previews
def _panels(png, aspect=1):
    """The preview's three panels (each ``aspect`` times as wide as tall; the error
    panel's colour bar follows them)."""
    img = cv2.imread(str(png))
    h, w = img.shape[:2]
    pw = aspect * h
    assert w > 3 * pw
    return h, [img[:, i * pw:(i + 1) * pw] for i in range(3)]


def test_project_preview_original_reconstruction_error(tmp_path, capsys):
    probe = tmp_path / "probe.exr"
    img = _probe(16)
    img[:, :4, :4] = 5.0  # a bright corner that the probe's disk does not hold
    write_exr(probe, img)
    code, out, _ = _run(["project", f"{probe}:angular", "--l-max", "3", "--out",
                         tmp_path / "p", "--frame", "torch_sh"], capsys)  # as stored
    assert code == 0
    h, (orig, recon, err) = _panels(tmp_path / "p.sh.png")
    assert h == 16 and orig.shape[1] == 16
    assert (orig != recon).any() and orig[:2, :2].max() > recon[:2, :2].max()
    assert "auto window" in out and "pixels negative" in out


def test_project_preview_window_dering(tmp_path, capsys):
    write_exr(tmp_path / "sun.exr", _sunny(16), envmap="latlong")
    code, out, _ = _run(["project", tmp_path / "sun.exr", "--l-max", "4", "--window", "none",
                         "--out", tmp_path / "a"], capsys)
    neg_plain = int(out.split("no window): ")[1].split(" of ")[0])
    code, out, _ = _run(["project", tmp_path / "sun.exr", "--l-max", "4", "--out",
                         tmp_path / "b"], capsys)
    assert neg_plain > 0 and "auto window" in out and "): 0 of 512 pixels negative" in out


def test_irradiance_is_nonnegative_by_default_and_exact_says_when_negative(tmp_path, capsys):
    write_exr(tmp_path / "sun.exr", _sunny(16), envmap="latlong")
    for argv, name in (([], "n"), (["--l-max", "2"], "n2")):
        code, _, err = _run(["irradiance", tmp_path / "sun.exr", "--height", "16", "--out",
                             tmp_path / name, *argv], capsys)
        assert code == 0 and err == ""
        assert read_exr(tmp_path / f"{name}.irradiance.exr").pixels.min() >= 0
    code, _, err = _run(["irradiance", tmp_path / "sun.exr", "--height", "16", "--l-max", "2",
                         "--window", "exact", "--out", tmp_path / "x"], capsys)
    E = read_exr(tmp_path / "x.irradiance.exr").pixels
    assert code == 0 and E.min() < 0
    assert "negative" in err and f"{float(E.min()):.3g}" in err and "%" in err
    code, _, err = _run(["irradiance", tmp_path / "sun.exr", "--window", "exact", "--out",
                         tmp_path / "w"], capsys)
    _one_line_error(code, err, "--window exact shapes the truncated SH of --l-max")


def _brute_force_irradiance(pixels, layout, H, block=1):
    """E(n) = Σ_p L_p max(n·ω_p, 0) Ω_p (the oracle's texel directions and exact solid
    angles) at the lat-long texel centres ``(3, H, 2H)``; texels summed in ``block`` ×
    ``block`` groups (energy kept, at the Ω-weighted mean direction) to bound the work."""
    from tests.oracle import sh_numpy as O

    S, W = pixels.shape[-2:]
    d, om = (O.latlong_directions(S, W), O.latlong_solid_angles(S, W)) if layout == \
        "latlong" else (O.angular_directions(S)[0], O.angular_solid_angles(S))
    d, om = torch.from_numpy(d), torch.from_numpy(om)
    pool = torch.nn.functional.avg_pool2d
    energy = (pool((pixels.double() * om)[None], block)[0] * block ** 2).reshape(3, -1)
    dw = pool((d.permute(2, 0, 1) * om)[None], block)[0].reshape(3, -1)
    keep = dw.norm(dim=0) > 0
    dirs = torch.nn.functional.normalize(dw[:, keep].T, dim=-1)
    n = torch.from_numpy(O.latlong_directions(H, 2 * H)).reshape(-1, 3)
    return ((n @ dirs.T).clamp_min(0) @ energy[:, keep].T).T.reshape(3, H, 2 * H)


def test_irradiance_defaults_to_the_accurate_map(tmp_path, capsys):
    """torch-sh irradiance writes Environment.irradiance's map (within 2 % of brute force
    under an HDR sun; it wrote R&H's 9 terms, ~100 % off here, before issue 23 item 1);
    --l-max 2 keeps the 9 terms and prints their error against the accurate map."""
    sky = _sunny(32)
    write_exr(tmp_path / "sun.exr", sky, envmap="latlong")
    ref = _brute_force_irradiance(sky, "latlong", 16)
    code, out, err = _run(["irradiance", tmp_path / "sun.exr", "--height", "16", "--out",
                           tmp_path / "a"], capsys)
    assert code == 0 and err == "" and "accurate" in out, err
    E = read_exr(tmp_path / "a.irradiance.exr").pixels.double()
    assert float(((E - ref).abs() / ref).mean()) < 0.02
    code, out, err = _run(["irradiance", tmp_path / "sun.exr", "--height", "16", "--l-max",
                           "2", "--out", tmp_path / "b"], capsys)
    assert code == 0, err
    E9 = read_exr(tmp_path / "b.irradiance.exr").pixels.double()
    assert float(((E9 - ref).abs() / ref).mean()) > 0.1
    mean, peak = cli_maps._relative_error(E9, E)
    assert f"l_max 2 SH, nonnegative kernel: {100 * mean:.1f}% mean, {100 * peak:.0f}% max " \
           "off the accurate map" in out, out


@pytest.mark.realdata
def test_realdata_irradiance_cli_within_2_percent_of_brute_force(envmaps, tmp_path, capsys):
    """Issue 23 item 1's measure: on the six real maps, torch-sh irradiance (default: the
    accurate map) within 2 % mean of brute force over the map's texels (measured 0.02–0.35
    %, studio the worst; R&H's 9 terms, --l-max 2, 24–89 %)."""
    maps = sorted(p for p in envmaps.iterdir() if p.suffix in (".exr", ".hdr"))
    assert len(maps) == 6
    for path in maps:
        code, _, err = _run(["irradiance", path, "--height", "32", "--out",
                             tmp_path / path.stem], capsys)
        assert code == 0, err
        E = read_exr(tmp_path / f"{path.stem}.irradiance.exr").pixels.double()
        pixels, layout, _ = _common._load_map(str(path), None)  # the frame the command read
        ref = _brute_force_irradiance(pixels, layout, 32, block=4)
        rel = (E - ref).abs() / ref
        assert float(rel.mean()) < 0.02, (path.name, float(rel.mean()))


# ----------------------------------------------------------------------------- 12.5 outputs
def test_out_folder_and_stem(sky_exr, tmp_path, capsys):
    code, out, _ = _run(["project", sky_exr, "--l-max", "1", "--out", f"{tmp_path}/new/"],
                        capsys)
    assert code == 0 and (tmp_path / "new" / "sky.sh.pt").is_file()
    code, _, _ = _run(["irradiance", sky_exr, "--height", "4", "--out", tmp_path / "new"],
                      capsys)  # an existing folder
    assert code == 0 and (tmp_path / "new" / "sky.irradiance.exr").is_file()
    code, _, _ = _run(["project", sky_exr, "--l-max", "1", "--out", tmp_path / "a" / "b" / "s"],
                      capsys)  # a stem: its parents are created
    assert code == 0 and (tmp_path / "a" / "b" / "s.sh.json").is_file()


@pytest.mark.parametrize("argv, first", [
    (["project", "{sky}", "--l-max", "1", "--out", "{tmp}/p"], "p.sh.pt"),
    (["irradiance", "{sky}", "--height", "4", "--out", "{tmp}/p"], "p.irradiance.exr"),
    (["relight", "{g}", "--envmap", "{sky}", "--out", "{tmp}/p"], "g.exr"),
])
def test_existing_outputs_are_kept_unless_overwrite(argv, first, sky_exr, tmp_path, capsys):
    g = _gbuffer_pt(tmp_path / "g.pt")
    argv = [a.format(sky=sky_exr, tmp=tmp_path, g=g) for a in argv]
    assert _run(argv, capsys)[0] == 0
    stale = next(p for p in (tmp_path / "p").parent.rglob("*") if p.name == first)
    stale.write_bytes(b"keep me")
    before = _tree(tmp_path)
    code, _, err = _run(argv, capsys)
    _one_line_error(code, err, first, "--overwrite")
    assert _tree(tmp_path) == before
    assert _run(argv + ["--overwrite"], capsys)[0] == 0
    assert stale.read_bytes() != b"keep me"


def test_demo_refuses_to_overwrite_before_computing(tmp_path, capsys):
    (tmp_path / "relit.png").write_bytes(b"keep me")
    code, out, err = _run(["demo", "--out", tmp_path], capsys)
    _one_line_error(code, err, "relit.png", "--overwrite")
    assert out == "" and sorted(p.name for p in tmp_path.iterdir()) == ["relit.png"]


# ----------------------------------------------------------------------------- 12.8 progress
class _TTY(io.StringIO):
    def isatty(self):
        return True


def test_relight_progress_bar_and_summary(sky_exr, tmp_path, capsys, monkeypatch):
    g = _gbuffer_pt(tmp_path / "g.pt", batch=3)
    tty = _TTY()
    monkeypatch.setattr(sys, "stderr", tty)
    assert main(["relight", str(g), "--envmap", str(sky_exr), "--out", str(tmp_path / "o")]) == 0
    assert "3/3" in tty.getvalue()
    summary = capsys.readouterr().out.strip().splitlines()
    assert len(summary) == 1 and "3 render(s)" in summary[0] and "per render" in summary[0]
    assert str(tmp_path / "o") in summary[0]
    tty = _TTY()
    monkeypatch.setattr(sys, "stderr", tty)
    assert main(["relight", str(g), "--envmap", str(sky_exr), "--out", str(tmp_path / "q"),
                 "--quiet"]) == 0
    assert tty.getvalue() == ""


# ----------------------------------------------------------------------------- help
def test_help_on_every_subcommand_shows_defaults(capsys):
    parser = cli.build_parser()
    subs = next(a for a in parser._actions if a.dest == "command").choices
    assert {"demo", "project", "irradiance", "relight", "bench", "splat-transform"} <= set(subs)
    for name, sub in subs.items():
        with pytest.raises(SystemExit) as e:
            main([name, "--help"])
        assert e.value.code == 0
        text = " ".join(capsys.readouterr().out.split())
        for action in sub._actions:
            if action.option_strings and action.default not in (None, False, "==SUPPRESS=="):
                assert f"(default: {action.default})" in text, (name, action.dest)
            elif action.option_strings and action.default is None and not action.required:
                assert "default" in (action.help or ""), (name, action.dest)


def _blender_sphere_exr(path, cam_path, h=24, w=32, roughness=None):
    """A Cycles-style multilayer EXR of a unit sphere (ViewLayer.Normal, DiffCol, GlossCol,
    IndexMA 1 | 2 by the sign of x, Depth.Z; background depth 1e10; a Roughness AOV of
    value ``roughness`` if given) and its camera JSON."""
    import numpy as np
    import OpenEXR

    eye, f = torch.tensor([0.0, -4.0, 0.0], dtype=torch.float64), 1.2 * w
    cam = {"fx": f, "fy": f, "cx": (w - 1) / 2, "cy": (h - 1) / 2, "depth": "z",
           # OpenCV axes (x right, y down, z forward) looking along +y in a z-up world
           "cam_to_world": [[1, 0, 0, 0], [0, 0, 1, -4], [0, -1, 0, 0], [0, 0, 0, 1]]}
    cam_path.write_text(json.dumps(cam))
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float64),
                          torch.arange(w, dtype=torch.float64), indexing="ij")
    d = torch.stack([(u - cam["cx"]) / f, torch.ones_like(u), -(v - cam["cy"]) / f])  # world
    a, b, c = (d * d).sum(0), 2 * (d * eye[:, None, None]).sum(0), float(eye @ eye) - 1
    disc = b * b - 4 * a * c
    hit = disc > 0
    t = torch.where(hit, (-b - disc.clamp(min=0).sqrt()) / (2 * a), torch.zeros_like(a))
    P = eye[:, None, None] + t * d
    n = torch.where(hit, P, torch.zeros_like(P))
    mat = torch.where(P[0] < 0, 1.0, 2.0) * hit
    planes = {"ViewLayer.Depth.Z": torch.where(hit, t, torch.full_like(t, 1e10))}
    for i, ax in enumerate("XYZ"):
        planes[f"ViewLayer.Normal.{ax}"] = n[i]
    for ch in "RGB":
        planes[f"ViewLayer.DiffCol.{ch}"] = 0.5 * hit + 0 * t
        planes[f"ViewLayer.GlossCol.{ch}"] = 0.9 * hit + 0 * t
    planes["ViewLayer.IndexMA.X"] = mat
    if roughness is not None:
        planes["ViewLayer.Roughness.X"] = roughness + 0 * t
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    OpenEXR.File(header, {k: np.ascontiguousarray(p.numpy(), np.float32)
                          for k, p in planes.items()}).write(str(path))
    return hit, mat


def test_relight_blender_exr_per_material_under_a_probe_and_a_latlong(sky_exr, tmp_path,
                                                                       capsys):
    """The issue's newcomer run: a Blender multilayer EXR (views from depth + camera),
    per-material BRDFs, an angular probe and a lat-long map in one command."""
    gb, cam = tmp_path / "shot.exr", tmp_path / "cam.json"
    hit, mat = _blender_sphere_exr(gb, cam)
    probe = tmp_path / "probe.exr"
    write_exr(probe, _probe(32))
    code, out, err = _run(["relight", gb, "--channels", "blender", "--camera", cam,
                           "--material", "1=ggx:0.3", "--material", "2=phong:60",
                           "--envmap", f"{probe}:angular", sky_exr, "--out",
                           tmp_path / "o", "--quiet"], capsys)
    assert code == 0, err
    imgs = [read_exr(tmp_path / "o" / m / "shot.exr").pixels for m in ("probe", "sky")]
    for img in imgs:
        assert torch.isfinite(img).all() and float(img.min()) >= 0
        assert (img.sum(0)[~hit] == 0).all() and (img.sum(0)[hit] > 0).all()
    # per material: with material 1 turned into Phong 60 too, only its pixels change
    code, _, err = _run(["relight", gb, "--channels", "blender", "--camera", cam,
                         "--material", "1=phong:60", "--material", "2=phong:60",
                         "--envmap", sky_exr, "--out", tmp_path / "o2", "--quiet"], capsys)
    assert code == 0, err
    both = read_exr(tmp_path / "o2" / "sky" / "shot.exr").pixels
    assert torch.equal(both[:, mat == 2], imgs[1][:, mat == 2])
    assert (both[:, mat == 1] - imgs[1][:, mat == 1]).abs().max() > 1e-3
    code, _, err = _run(["relight", gb, "--channels", "blender", "--material", "1=ggx:0.3",
                         "--envmap", sky_exr, "--out", tmp_path / "p"], capsys)
    _one_line_error(code, err, "--material needs specular", "--camera")
    code, _, err = _run(["relight", gb, "--channels", "blender", "--camera", cam,
                         "--material", "x=ggx:0.3", "--envmap", sky_exr, "--out",
                         tmp_path / "q"], capsys)
    _one_line_error(code, err, "--material must be ID=BRDF")
    assert not (tmp_path / "p").exists() and not (tmp_path / "q").exists()


def _rough_sphere_exr(path, roughness):
    """sphere_scene's G-buffer with normal, albedo, specular, view and a roughness channel
    (``roughness``: a number everywhere, or None for the scene's own channel)."""
    s = sphere_scene(12, 20)
    r = s["roughness"][0] if roughness is None else torch.full_like(s["roughness"][0],
                                                                    roughness)
    chans = torch.cat([s["normal"][0], s["albedo"][0], s["specular"][0] + 0.2, s["view"][0],
                       r])
    write_exr(path, chans, ["N.x", "N.y", "N.z", "albedo.R", "albedo.G", "albedo.B",
                            "specular.R", "specular.G", "specular.B", "V.x", "V.y", "V.z",
                            "roughness"])
    return path


def test_relight_ggx_roughness_given_wins_over_the_channel(sky_exr, tmp_path, capsys):
    """``--brdf ggx:R`` fixes the roughness even where the G-buffer has a roughness channel;
    ``--brdf ggx`` alone reads the channel per pixel; the manifest records which. Before
    (issue 23 item 3), ggx:0.3 and ggx:0.1 on sphere_scene's G-buffer (which has a roughness
    channel) gave bit-identical files and the manifest still said ggx:0.3."""
    gb = _rough_sphere_exr(tmp_path / "g.exr", None)

    def render(brdf, name, g=gb):
        code, _, err = _run(["relight", g, "--envmap", sky_exr, "--brdf", brdf, "--out",
                             tmp_path / name, "--quiet", "--no-png"], capsys)
        assert code == 0, err
        manifest = json.loads((tmp_path / name / "manifest.json").read_text())
        return read_exr(tmp_path / name / "sky" / g.name).pixels, manifest["parameters"]

    a, pa = render("ggx:0.3", "a")
    b, pb = render("ggx:0.1", "b")
    c, pc = render("ggx", "c")
    assert (a - b).abs().max() > 1e-3 and (a - c).abs().max() > 1e-3
    assert pa["brdf"] == "ggx:0.3" and pa["fixed_roughness"] == {"None": 0.3}
    assert pb["fixed_roughness"] == {"None": 0.1}
    assert pc["brdf"] == "ggx" and "fixed_roughness" not in pc
    # ggx:0.3 renders as a G-buffer whose channel is 0.3 everywhere read per pixel
    (tmp_path / "h").mkdir()
    same, _ = render("ggx", "d", _rough_sphere_exr(tmp_path / "h" / "g.exr", 0.3))
    assert torch.allclose(a, same, rtol=1e-5, atol=1e-6)
    # ggx alone on a G-buffer without a roughness channel: one line naming the channel
    s = sphere_scene(12, 20)
    write_exr(tmp_path / "n.exr", torch.cat([s["normal"][0], s["albedo"][0],
                                             s["specular"][0], s["view"][0]]),
              ["N.x", "N.y", "N.z", "albedo.R", "albedo.G", "albedo.B", "specular.R",
               "specular.G", "specular.B", "V.x", "V.y", "V.z"])
    code, _, err = _run(["relight", tmp_path / "n.exr", "--envmap", sky_exr, "--brdf", "ggx",
                         "--out", tmp_path / "e"], capsys)
    _one_line_error(code, err, "roughness channel (roughness)", "ggx:ROUGHNESS")


def test_relight_material_ggx_fixed_or_per_pixel(tmp_path, sky_exr, capsys):
    """Per material: ``1=ggx:0.1`` fixes material 1's roughness, ``1=ggx`` reads the
    channel; other ids' pixels are unchanged (issue 23 item 3)."""
    gb, cam = tmp_path / "shot.exr", tmp_path / "cam.json"
    hit, mat = _blender_sphere_exr(gb, cam, roughness=0.6)
    imgs = {}
    for spec in ("1=ggx:0.1", "1=ggx", "1=ggx:0.6"):
        code, _, err = _run(["relight", gb, "--channels", "blender", "--camera", cam,
                             "--material", spec, "--material", "2=ggx:0.3", "--envmap",
                             sky_exr, "--out", tmp_path / spec, "--quiet", "--no-png"], capsys)
        assert code == 0, err
        imgs[spec] = read_exr(tmp_path / spec / "sky" / "shot.exr").pixels
        params = json.loads((tmp_path / spec / "manifest.json").read_text())["parameters"]
        assert params["fixed_roughness"] == ({"1": 0.1, "2": 0.3} if spec == "1=ggx:0.1"
                                             else {"2": 0.3} if spec == "1=ggx"
                                             else {"1": 0.6, "2": 0.3})
    m1, m2 = mat == 1, mat == 2
    assert (imgs["1=ggx:0.1"][:, m1] - imgs["1=ggx"][:, m1]).abs().max() > 1e-3
    assert torch.allclose(imgs["1=ggx"], imgs["1=ggx:0.6"], rtol=1e-5, atol=1e-6)
    assert torch.equal(imgs["1=ggx:0.1"][:, m2], imgs["1=ggx"][:, m2])


def _cycles_pixel(d, H, W):
    """Row and column of a z-up direction in Blender's equirectangular image (Cycles'
    direction_to_equirectangular: u = (atan2(y, x) − π) / −2π, rows from the zenith)."""
    u = ((math.atan2(d[1], d[0]) - math.pi) / (-2 * math.pi)) % 1.0
    return int(math.acos(d[2]) / math.pi * H), int(u * W)


def test_relight_blender_map_and_gbuffer_agree_without_options(tmp_path, capsys):
    """Issue 23 item 2: a lat-long map as Blender reads it (a Poly Haven map names no frame)
    and a Blender G-buffer relight with the sun where Blender puts it: the brightest normal
    faces the sun. Before, the map was read as stored: the sun's azimuth φ became π − φ
    (Poly Haven's venice sun at 216° instead of Blender's 324°). --frame torch_sh reads it
    so; a frame without that layout is one line."""
    gb, cam = tmp_path / "shot.exr", tmp_path / "cam.json"
    hit, _ = _blender_sphere_exr(gb, cam, h=48, w=64)
    from torch_sh.data import read_gbuffer

    sun = torch.nn.functional.normalize(torch.tensor([1.0, -1.0, 0.6]), dim=0)
    sky = torch.full((3, 32, 64), 0.05)
    i, j = _cycles_pixel(sun.tolist(), 32, 64)
    sky[:, i - 1:i + 2, j - 1:j + 2] = 500.0
    write_exr(tmp_path / "poly.exr", sky)                  # no frame named: Blender's
    normals = {}
    for frame in (None, "torch_sh"):
        out = tmp_path / f"o-{frame}"
        code, _, err = _run(["relight", gb, "--channels", "blender", "--camera", cam,
                             "--envmap", tmp_path / "poly.exr", "--out", out, "--quiet",
                             "--no-png"] + ([] if frame is None else ["--frame", frame]),
                            capsys)
        assert code == 0, err
        assert ("read as Blender shows them" in err) == (frame is None), err
        img = read_exr(out / "poly" / "shot.exr").pixels.sum(0)
        k = int(torch.where(hit, img, torch.zeros_like(img)).argmax())
        normals[frame] = read_gbuffer(gb, "blender").normal[0, :, k // 64, k % 64]
        params = json.loads((out / "manifest.json").read_text())["parameters"]
        assert params["frame"] == (frame or "auto")
    assert float(normals[None] @ sun) > 0.95, normals[None]
    mirrored = sun * torch.tensor([-1.0, 1.0, 1.0])       # φ → π − φ
    assert float(normals["torch_sh"] @ mirrored) > 0.95, normals["torch_sh"]
    write_exr(tmp_path / "probe.exr", _probe(16))
    code, _, err = _run(["irradiance", f"{tmp_path / 'probe.exr'}:angular", "--frame",
                         "blender", "--out", tmp_path / "e"], capsys)
    _one_line_error(code, err, "--frame blender", "the frames of angular maps")



def test_relight_warns_of_nan_normals_and_material_ids_no_pixel_has(sky_exr, tmp_path,
                                                                    capsys):
    """Issue 23 item 4: NaN normals rendered black, and --material 9=... for an id absent
    from the G-buffer rendered diffuse only, both with exit 0 and no word. Each now gets
    one warning line with the count (once per file, though the file is read twice)."""
    s = sphere_scene(12, 20)
    n = s["normal"][0].clone()
    n[:, 5, 8:12] = float("nan")
    write_exr(tmp_path / "g.exr", torch.cat([n, s["albedo"][0]]),
              ["N.x", "N.y", "N.z", "albedo.R", "albedo.G", "albedo.B"])
    code, _, err = _run(["relight", tmp_path / "g.exr", "--envmap", sky_exr, "--out",
                         tmp_path / "o", "--quiet", "--no-png"], capsys)
    assert code == 0, err
    lines = [ln for ln in err.splitlines() if "warning" in ln]
    assert lines == [f"torch-sh: warning: {tmp_path / 'g.exr'}: 4 pixel(s) with NaN or inf "
                     "normals, left unshaded (black); a mask or alpha of 0 there says they "
                     "are background"], err
    gb, cam = tmp_path / "shot.exr", tmp_path / "cam.json"
    hit, mat = _blender_sphere_exr(gb, cam)
    code, _, err = _run(["relight", gb, "--channels", "blender", "--camera", cam, "--material",
                         "9=ggx:0.3", "--material", "1=phong:20", "--envmap", sky_exr, "--out",
                         tmp_path / "m", "--quiet", "--no-png"], capsys)
    assert code == 0, err
    counts = {k: int((mat == k).sum()) for k in (1, 2)}
    lines = [ln for ln in err.splitlines() if "warning" in ln]
    assert lines == [f"torch-sh: warning: {gb}: --material 9 matches no pixel (ids there: "
                     f"1: {counts[1]} px, 2: {counts[2]} px; pixels of ids without a "
                     "--material render diffuse only)"], err


def test_relight_exposure_is_one_for_every_png(sky_exr, tmp_path, capsys):
    """--exposure: every PNG under one exposure, so that a map twice as bright shows twice
    as bright (each PNG was exposed for its own median, so the two looked alike: issue 23
    item 11); recorded in the manifest."""
    g = _gbuffer_pt(tmp_path / "g.pt")
    bright = tmp_path / "bright.exr"
    write_exr(bright, 2 * read_exr(sky_exr).pixels, envmap="latlong")

    def pngs(argv, out):
        code, _, err = _run(["relight", g, "--envmap", sky_exr, bright, "--out", out,
                             "--quiet"] + argv, capsys)
        assert code == 0, err
        return [cv2.imread(str(out / m / "g.png")).astype(float).mean() for m in
                ("sky", "bright")], json.loads((out / "manifest.json").read_text())

    (dim, lit), manifest = pngs(["--exposure", "0.5"], tmp_path / "f")
    assert lit > 1.2 * dim and manifest["parameters"]["exposure"] == 0.5
    (dim, lit), manifest = pngs([], tmp_path / "a")
    assert abs(lit - dim) < 0.02 * dim and manifest["parameters"]["exposure"] is None
    code, _, err = _run(["relight", g, "--envmap", sky_exr, "--exposure", "0", "--out",
                         tmp_path / "z"], capsys)
    assert code == 2 and "--exposure" in err and "must be a finite number > 0" in err
    from torch_sh.jobs import relight_dataset

    for bad in (0, -1.0, float("nan"), "1", True):
        with pytest.raises(ValueError, match="exposure must be a finite number > 0 or None"):
            relight_dataset([g], [sky_exr], tmp_path / "y", exposure=bad)
    assert not (tmp_path / "y").exists()


def test_repeated_list_options_add_up():
    """``--envmap a --envmap b`` renders under both maps (the second replaced the first,
    silently: a relight of two maps wrote one); the same for estimate's --gbuffer and
    bench's --only."""
    from torch_sh.cli import build_parser

    p = build_parser()
    args = p.parse_args(["relight", "g.exr", "--envmap", "a.hdr", "--envmap", "b.hdr", "c.hdr",
                         "--out", "o/"])
    assert args.envmap == ["a.hdr", "b.hdr", "c.hdr"]
    args = p.parse_args(["estimate", "i.exr", "j.exr", "--gbuffer", "g.exr", "--gbuffer",
                         "h.exr", "--out", "o/"])
    assert args.gbuffer == ["g.exr", "h.exr"]
    assert p.parse_args(["bench", "--only", "basis", "--only", "rotation"]).only == [
        "basis", "rotation"]
    assert p.parse_args(["relight", "g.exr", "--out", "o/"]).envmap is None
