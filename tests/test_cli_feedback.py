"""The command line's feedback as a newcomer meets it: Ctrl-C, status lines, the project
preview, output file modes and the smaller messages (issue 23 items 5-8, 10). Every test
runs the real command (in-process through ``main``, or as a subprocess where a signal or a
fresh process is the point)."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from tests.conftest import run_cli
from torch_sh.io import write_exr
from torch_sh.scenes import procedural_sky, sphere_scene

ROOT = Path(__file__).resolve().parents[1]


def _sky(path, H=16):
    path.parent.mkdir(parents=True, exist_ok=True)
    write_exr(path, procedural_sky(H, 2 * H), envmap="latlong")
    return path


def _gbuffers(folder, n, h=12, w=20):
    folder.mkdir(parents=True, exist_ok=True)
    s = sphere_scene(h, w)
    for i in range(n):
        torch.save({"normal": s["normal"], "albedo": s["albedo"]}, folder / f"g{i:04d}.pt")
    return folder


def _start(argv, tmp_path):
    """``python -m torch_sh ARGV`` in its own process group (as a shell runs a job: Ctrl-C
    reaches every process of it, DataLoader workers included)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen([sys.executable, "-m", "torch_sh", *map(str, argv)], cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            start_new_session=True, preexec_fn=_sigint_default)


def _sigint_default():
    """SIGINT as a terminal's job has it: a suite run in the background (``make test &``
    from a script, some CI runners) ignores SIGINT, the children inherit that, Python then
    installs no KeyboardInterrupt handler, and every Ctrl-C test read exit 0."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _wait_for(cond, proc, timeout=120.0):
    t0 = time.monotonic()
    while not cond():
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"the command ended (code {proc.returncode}) before it could be "
                        f"interrupted:\n{out}\n{err}")
        if time.monotonic() - t0 > timeout:
            proc.kill()
            pytest.fail("the command never reached the point to interrupt")
        time.sleep(0.05)


def _ctrl_c(proc):
    os.killpg(proc.pid, signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    return proc.returncode, out, err


# ----------------------------------------------------------------------------- item 5
@pytest.mark.parametrize("workers", [0, 1])
def test_ctrl_c_in_relight_is_one_line_with_the_renders_kept_and_the_rerun_resumes(
        workers, tmp_path):
    """Before: a 38-59-line KeyboardInterrupt traceback and exit 1."""
    sky, gb, out = _sky(tmp_path / "sky.exr"), _gbuffers(tmp_path / "gb", 300), tmp_path / "out"
    argv = ["relight", gb, "--envmap", sky, "--out", out, "--no-png", "--batch-size", "1",
            "--workers", workers]
    proc = _start(argv, tmp_path)
    journal = out / ".torch_sh"

    def written():
        return sum(j.read_text().count('"written"') for j in journal.glob("rank-*.jsonl")) >= 3

    _wait_for(written, proc)
    code, _, err = _ctrl_c(proc)
    lines = err.strip().splitlines()
    assert code == 130, err
    assert len(lines) == 1 and "Traceback" not in err, err
    kept = len(list((out / "sky").glob("*.exr")))
    assert lines[0] == f"torch-sh relight: interrupted; {kept} render(s) kept, rerun to resume"
    assert 3 <= kept < 300
    r = subprocess.run([sys.executable, "-m", "torch_sh", *map(str, argv)], cwd=tmp_path,
                       capture_output=True, text=True,
                       env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert r.returncode == 0, r.stderr
    assert f"{kept} already complete" in r.stdout, r.stdout
    assert len(list((out / "sky").glob("*.exr"))) == 300


# ----------------------------------------------------------------------------- item 8
@pytest.fixture
def umask_027():
    old = os.umask(0o027)
    yield 0o640
    os.umask(old)


def _modes(root):
    return {str(p.relative_to(root)): p.stat().st_mode & 0o777 for p in root.rglob("*")
            if p.is_file()}


def test_every_output_gets_0666_less_the_umask(umask_027, tmp_path, capsys):
    """Outputs get the mode a plain write makes, 0o666 less the umask, also over an existing
    file of another mode. Before, splat-transform wrote 0o600 (tempfile.mkstemp), even over
    a 0o644 file. (The demo writes through the same write_exr and write_png.)"""
    from torch_sh.splats import Splats, write_ply

    sky = _sky(tmp_path / "in" / "sky.exr")
    gb = _gbuffers(tmp_path / "in" / "gb", 2)
    ply = tmp_path / "in" / "s.ply"
    write_ply(ply, Splats(means=torch.zeros(2, 3), features_dc=torch.zeros(2, 3),
                          features_rest=torch.zeros(2, 0), opacities=torch.zeros(2),
                          log_scales=torch.zeros(2, 3),
                          quats=torch.tensor([[1.0, 0, 0, 0]]).repeat(2, 1)))
    bench = tmp_path / "in" / "benchmarks"
    bench.mkdir()
    (bench / "one.py").write_text("print('| a | 1 |')\n")
    out = tmp_path / "out"
    runs = [["project", sky, "--l-max", "3", "--out", f"{out}/p/", "--quiet"],
            ["irradiance", sky, "--height", "8", "--out", f"{out}/i/"],
            ["relight", gb, "--envmap", sky, "--out", out / "r", "--quiet"],
            ["bench", "--dir", bench, "--out", out / "b", "--quiet"]]
    for argv in runs:
        code, _, err = run_cli(argv, capsys)
        assert code == 0, (argv, err)
    (out / "s.ply").write_bytes(b"")
    (out / "s.ply").chmod(0o644)
    for target in ("s.ply", "t.ply"):
        code, _, err = run_cli(["splat-transform", ply, "--scale", "2", "--out", out / target,
                                "--overwrite", "--quiet"], capsys)
        assert code == 0, err
    modes = _modes(out)
    assert {"p/sky.sh.pt", "p/sky.sh.png", "i/sky.irradiance.exr", "r/sky/g0000.exr",
            "r/manifest.json", "b/REPORT.md", "b/results/one.txt", "b/results/times.json",
            "s.ply", "t.ply"} <= set(modes)
    assert {k: v for k, v in modes.items() if v != umask_027} == {}


# ----------------------------------------------------------------------------- item 7
def _preview_run(tmp_path, capsys, L, H=32, name="sun"):
    import re

    src = tmp_path / "sun.exr"
    if not src.exists():
        write_exr(src, procedural_sky(H, 2 * H, sun_intensity=3e3, sun_sharpness=60.0),
                  envmap="latlong")
    code, out, err = run_cli(["project", src, "--l-max", L, "--out", tmp_path / f"{name}{L}",
                              "--frame", "torch_sh"], capsys)
    assert code == 0, err
    caption = out.splitlines()[-1]
    lam = float(re.search(r"heat kernel lambda ([0-9.e-]+)", caption).group(1))
    r = float(re.search(r"blue -([0-9.e+-]+) \.\. red \+", caption).group(1))
    return tmp_path / f"{name}{L}.sh.png", caption, lam, r, err


def test_project_preview_one_exposure_signed_error_with_a_colour_bar(tmp_path, capsys):
    """Before: the exposure put the original's median at mid grey, so the reconstruction
    (the sun's light spread by the truncation) was white on half its pixels; the error panel was
    tone-mapped too (ringing troughs as saturated hot spots) with no scale."""
    import cv2
    import numpy as np

    png, caption, lam, r, err = _preview_run(tmp_path, capsys, 6)
    assert "both at exposure" in caption and "99th percentile of |error|" in caption
    assert "torch-sh: projecting" in err and "searching the preview's window" in err
    img = cv2.imread(str(png))[..., ::-1].astype(np.float64) / 255  # RGB
    h, pw = 32, 64
    assert img.shape[0] == h and img.shape[1] > 3 * pw + 4   # three panels and the bar
    orig, recon, error, bar = (img[:, :pw], img[:, pw:2 * pw], img[:, 2 * pw:3 * pw],
                               img[:, 3 * pw:])
    white = (recon.min(-1) > 0.9).mean()                    # 0.49 at the median's exposure
    assert white < 0.1 and (orig.min(-1) > 0.9).mean() < 0.1, white
    assert error[..., 1].max() == 0                          # red and blue only
    assert (error[..., 0] > 0.99).mean() < 0.05              # clipped at its 99th percentile
    assert bar[0, 1, 0] > 0.9 > bar[0, 1, 2] and bar[-1, 1, 2] > 0.9 > bar[-1, 1, 0]
    assert r > 0


def test_project_auto_window_weakens_as_the_order_grows(tmp_path, capsys):
    """The auto window was the Laplacian's, whose own kernel rings: under a sun its λ is the
    same at every order (0.175 for Grace Cathedral at l = 8 and l = 100). The heat kernel's
    falls as l_max grows, and still leaves no pixel negative."""
    _, c4, lam4, _, _ = _preview_run(tmp_path, capsys, 4)
    _, c12, lam12, _, _ = _preview_run(tmp_path, capsys, 12)
    assert lam12 < 0.5 * lam4, (lam4, lam12)
    assert "): 0 of 2048 pixels negative" in c4 and "): 0 of 2048 pixels negative" in c12


# ----------------------------------------------------------------------------- item 10
def _one_line(code, err, needle):
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and "Traceback" not in err, (code, err)
    assert needle in lines[0], lines[0]
    return lines[0]


def test_splat_transform_on_a_folder_says_folder(tmp_path, capsys):
    """Before: '<folder>: no such file'."""
    code, _, err = run_cli(["splat-transform", tmp_path, "--scale", "2", "--out",
                            tmp_path / "o.ply"], capsys)
    _one_line(code, err, "a folder; splat-transform reads one PLY file")


def _exr_gbuffer(path, channels):
    s = sphere_scene(8, 12)
    n, a = s["normal"][0], s["albedo"][0]
    planes = {"N.x": n[0], "N.y": n[1], "N.z": n[2], "albedo.R": a[0], "albedo.G": a[1],
              "albedo.B": a[2], "Z": torch.full((8, 12), 5.0)}
    write_exr(path, torch.stack([planes[c] for c in channels]), channel_names=channels)
    return path


@pytest.mark.parametrize("channels, needle", [
    # before: "missing normal channels ['N.x', 'N.y', 'N.z']" though two are there
    (["N.x", "N.y", "albedo.R", "albedo.G", "albedo.B"],
     "normal channel(s) ['N.z'] missing (['N.x', 'N.y'] found)"),
    # before: "Without normals, give depth ['Z'] and a camera" though Z is there
    (["Z", "albedo.R", "albedo.G", "albedo.B"],
     "no normal channels ['N.x', 'N.y', 'N.z'], and its depth ['Z'] needs a camera to "
     "derive them (camera=, or --camera JSON)"),
])
def test_relight_names_what_a_gbuffer_lacks(channels, needle, tmp_path, capsys):
    g = _exr_gbuffer(tmp_path / "g.exr", channels)
    code, _, err = run_cli(["relight", g, "--envmap", _sky(tmp_path / "sky.exr"), "--out",
                            tmp_path / "o", "--quiet"], capsys)
    _one_line(code, err, needle)


def test_out_naming_an_output_file_is_its_stem(tmp_path, capsys):
    """Before: --out x.pt wrote x.pt.sh.pt (and x.pt.sh.json, x.pt.sh.png)."""
    sky = _sky(tmp_path / "sky.exr")
    for out, made in [("x.pt", "x.sh.pt"), ("y.sh.json", "y.sh.pt"), ("z.exr", None)]:
        code, _, err = run_cli(["project", sky, "--l-max", "2", "--out", tmp_path / out,
                                "--window", "none", "--quiet"], capsys)
        assert code == 0, err
        if made:
            assert (tmp_path / made).is_file()
    assert (tmp_path / "z.sh.pt").is_file() and not list(tmp_path.glob("*.pt.sh.*"))
    code, _, err = run_cli(["irradiance", sky, "--height", "8", "--out",
                            tmp_path / "e.irradiance.exr"], capsys)
    assert code == 0, err
    assert (tmp_path / "e.irradiance.exr").is_file() and (tmp_path / "e.irradiance.png").is_file()


class _TTY:
    """A terminal stderr (tqdm draws its bar) recording what is written."""

    def __init__(self):
        self.text = ""

    def write(self, s):
        self.text += s
        return len(s)

    def flush(self):
        pass

    def isatty(self):
        return True


def test_warnings_and_notes_do_not_overwrite_the_progress_bar(tmp_path, monkeypatch):
    """A warning during the run (NaN normals of a G-buffer, read under the bar) is a line
    of its own: the bar is cleared, the line written, the bar redrawn (tqdm.write).
    Before, print() wrote it after the bar's text, on the bar's line."""
    from torch_sh.cli import main

    s = sphere_scene(12, 20)
    n = s["normal"].clone()
    n[..., 5, 5] = float("nan")
    gb = tmp_path / "gb"
    gb.mkdir()
    for i in range(2):
        torch.save({"normal": n if i else s["normal"], "albedo": s["albedo"]},
                   gb / f"g{i}.pt")
    tty = _TTY()
    monkeypatch.setattr(sys, "stderr", tty)
    assert main(["relight", str(gb), "--envmap", str(_sky(tmp_path / "sky.exr")), "--out",
                 str(tmp_path / "o"), "--no-png"]) == 0
    text = tty.text
    assert "relight:" in text and "warning:" in text, text
    at = text.index("torch-sh: warning:")
    line_start = max(text.rfind("\r", 0, at), text.rfind("\n", 0, at)) + 1
    assert text[line_start:at] == "", repr(text[max(0, at - 80):at + 40])


def test_tolerance_warning_names_each_map(tmp_path, capsys):
    """Before: 'material all: tolerance 1e-06 cannot be met ...' once for the whole run,
    naming no map (the shader warns once per instance)."""
    s = sphere_scene(12, 20)
    g = tmp_path / "g.pt"
    torch.save({k: s[k] for k in ("normal", "albedo", "specular", "view")}, g)
    a, b = _sky(tmp_path / "a.exr"), _sky(tmp_path / "b.exr", 32)
    code, _, err = run_cli(["relight", g, "--envmap", a, b, "--brdf", "phong:40",
                            "--tolerance", "1e-6", "--out", tmp_path / "o", "--quiet",
                            "--no-png"], capsys)
    assert code == 0, err
    lines = [ln for ln in err.splitlines() if "cannot be met" in ln]
    assert len(lines) == 2 and str(a) in lines[0] and str(b) in lines[1], err


# ----------------------------------------------------------------------------- item 6
def test_bench_writes_the_report_as_it_goes_and_estimates_the_next_run(tmp_path):
    """Before: REPORT.md and index.html were written once every script had run (a run
    stopped after an hour kept nothing but the scripts' texts), Ctrl-C was a traceback, and
    no run said how long it would take."""
    d = tmp_path / "benchmarks"
    d.mkdir()
    (d / "a_fast.py").write_text("print('| fast | 1 |')\n")
    (d / "b_slow.py").write_text("import time\nprint('started', flush=True)\ntime.sleep(600)\n")
    argv = ["bench", "--dir", d, "--quick", "--report", "--out", tmp_path / "r", "--quiet"]
    proc = _start(argv, tmp_path)
    report = tmp_path / "r" / "REPORT.md"
    _wait_for(lambda: report.exists() and "## a_fast" in report.read_text()
              and (tmp_path / "r" / "index.html").exists(), proc)
    code, out, err = _ctrl_c(proc)
    assert code == 130 and "Traceback" not in err, err
    assert err.strip().splitlines()[-1] == (f"torch-sh bench: interrupted; 1 of 2 script(s) "
                                            f"finished, kept in {report} and "
                                            f"{tmp_path / 'r' / 'results'}/")
    assert "none timed before in this mode" in out.splitlines()[0]
    assert "| fast | 1 |" in report.read_text() and "1 of 2 scripts so far" in report.read_text()
    assert "fast" in (tmp_path / "r" / "index.html").read_text()
    times = json.loads((tmp_path / "r" / "results" / "times.json").read_text())
    assert list(times["quick"]) == ["a_fast"] and times["full"] == {}
    (d / "b_slow.py").unlink()
    r = subprocess.run([sys.executable, "-m", "torch_sh", *map(str, argv), "--overwrite"],
                       cwd=tmp_path, capture_output=True, text=True,
                       env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert r.returncode == 0, r.stderr
    first = r.stdout.splitlines()[0]
    assert first.startswith("bench: 1 script(s), --quick; about 0 min (") and \
        "by their last timed runs" in first, first


def test_targets_of_an_absent_peer_are_not_measured():
    """Before: a peer library's absent timings were NaN, printed 'nan', and their
    targets 'missed'."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import _timing
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))
    nan = float("nan")
    assert _timing.verdict(nan, 1.0) == "not measured"
    assert _timing.verdict(None, 1.0) == "not measured"
    assert _timing.verdict(0.5, 1.0) == "met" and _timing.verdict(2.0, 1.0) == "missed"
    assert _timing.verdict(2.0, 1.0, at_most=False) == "met"
    assert _timing.verdict({"l_max 2": 0.5, "l_max 4": 3.0, "l_max 8": nan}, 1.0) == \
        "missed at l_max 4, not measured at l_max 8"
    assert _timing.verdict({"quiet": nan, "1 busy": nan}, 1.0) == "not measured"
    assert "| 2 | not measured |" in _timing.markdown_table(["l_max", "ms"], [[2, nan]])
    # a prebuilt kernel's first build was printed as "nan s"
    assert _timing.build_time({"how": "prebuilt", "build_seconds": nan}) == \
        "prebuilt at install (no build here)"
    assert _timing.build_time({"how": "jit", "build_seconds": 41.6}).startswith("built in 42 s")


def test_relight_shows_its_phases_beside_the_bar(tmp_path, monkeypatch):
    """Before: reading a map and planning its materials (9-34 s on real maps) left the
    bar at 0 % without a word."""
    from torch_sh.cli import main

    s = sphere_scene(12, 20)
    g = tmp_path / "g.pt"
    torch.save({k: s[k] for k in ("normal", "albedo", "specular", "view")}, g)
    tty = _TTY()
    monkeypatch.setattr(sys, "stderr", tty)
    assert main(["relight", str(g), "--envmap", str(_sky(tmp_path / "m.exr")), "--brdf",
                 "phong:40", "--out", str(tmp_path / "o"), "--no-png"]) == 0
    for phase in ("reading m.exr", "planning m.exr", "rendering under m.exr"):
        assert phase in tty.text, tty.text


def test_a_terminated_benchmark_keeps_what_it_measured(tmp_path):
    """A script inside _timing.recorded that is killed (SIGTERM) still writes its JSON with
    the tables so far and a note; before, only an exception did (SIGTERM ended the
    process without the finally)."""
    script = tmp_path / "slow.py"
    script.write_text(
        "import sys, time\n"
        f"sys.path.insert(0, {str(ROOT / 'benchmarks')!r})\n"
        "from _timing import recorded, table\n"
        "result = {'name': 'slow', 'tables': []}\n"
        "with recorded(__file__, None, result):\n"
        "    result['tables'].append(table('first', ['x'], [[1]]))\n"
        "    print('measured', flush=True)\n"
        "    time.sleep(600)\n")
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True,
                            env={**os.environ, "TORCH_SH_BENCH_JSON": str(tmp_path / "res")})
    assert proc.stdout.readline().strip() == "measured"
    proc.terminate()
    proc.communicate(timeout=60)
    assert proc.returncode == 143
    data = json.loads((tmp_path / "res" / "slow.json").read_text())
    assert data["tables"][0]["title"] == "first"
    assert data["notes"] == ["the run stopped early: SystemExit: 143"]


@pytest.mark.parametrize("command", ["project", "demo"])
def test_ctrl_c_in_a_long_phase_is_one_line(command, tmp_path):
    """Ctrl-C during project's window search and the demo's planning (each announced by
    its status line): one line, exit 130, nothing written. Before: a traceback."""
    if command == "project":
        sky = tmp_path / "sun.exr"
        write_exr(sky, procedural_sky(128, 256, sun_intensity=3e3, sun_sharpness=400.0),
                  envmap="latlong")
        argv, phase = (["project", sky, "--l-max", "60", "--out", tmp_path / "o" / ""],
                       "searching the preview's window")
    else:
        argv, phase = ["demo", "--out", tmp_path / "o"], "planning the deferred shading"
    proc = _start(argv, tmp_path)
    seen = []
    while not any(phase in line for line in seen):
        line = proc.stderr.readline()
        assert line or proc.poll() is None, seen
        seen.append(line)
    time.sleep(0.5)
    assert proc.poll() is None, "the phase ended before it could be interrupted"
    code, _, err = _ctrl_c(proc)
    assert code == 130 and "Traceback" not in err, err
    assert err.strip().splitlines() == [f"torch-sh {command}: interrupted"], err
    assert not [p for p in (tmp_path / "o").rglob("*") if p.is_file()]
