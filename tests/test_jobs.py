"""Dataset-scale jobs (torch_sh.jobs, ``torch-sh relight`` at scale, ``torch-sh estimate``).

Tiny inputs (G-buffers 8 x 12, maps 8 x 16): two-process gloo runs under torchrun match one
process bit for bit, killed runs resume without duplicates, bad inputs are reported and
skipped, and estimation recovers known lighting.
"""

import json
import os
import socket
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from tests.conftest import run_cli
from torch_sh import jobs
from torch_sh.cli import main
from torch_sh.cli.jobs import joblist as jobs_list
from torch_sh.cli.jobs import journal as jobs_journal
from torch_sh.cli.jobs import relight as jobs_relight
from torch_sh.environment import Environment
from torch_sh.io import read_exr, write_exr
from torch_sh.projection import project_envmap
from torch_sh.rotation import rotate, rotation_from_axis_angle
from torch_sh.scenes import procedural_sky, random_bandlimited, sphere_scene
from torch_sh.shading import DeferredShader, shade_diffuse

ROOT = Path(__file__).resolve().parents[1]
NAMES = ["N.x", "N.y", "N.z", "albedo.R", "albedo.G", "albedo.B", "specular.R", "specular.G",
         "specular.B", "V.x", "V.y", "V.z", "material"]


def _gbuffer_exr(path, i, H=8, W=12):
    """A sphere-scene G-buffer (material 2 glossy) turned by ``1.3 i`` about z, albedo and
    specular varied by ``i``: the shader's planner picks other methods for some ``i``
    (Phong 20: 64 importance samples for 0 and 4, 256 for 1, 2, 3)."""
    s = sphere_scene(H, W)
    R = rotation_from_axis_angle(torch.tensor([0.0, 0.0, 1.3 * i]))
    ch = torch.cat([R @ s["normal"][0].flatten(1), s["albedo"][0].flatten(1) * (1 + 0.25 * i),
                    s["specular"][0].flatten(1) * (1 - 0.1 * i) + 0.04,
                    R @ s["view"][0].flatten(1), s["material"][0].flatten(1).float()]
                   ).reshape(-1, H, W)
    write_exr(path, ch, NAMES)


def _dataset(root, n=5, corrupt=(3,), maps=2):
    """``root/g/g{i}.exr`` (those in ``corrupt`` are garbage) and ``root/m/m{j}.exr``."""
    (root / "g").mkdir(parents=True)
    (root / "m").mkdir()
    for i in range(n):
        if i in corrupt:
            (root / "g" / f"g{i}.exr").write_bytes(b"not an EXR" * 20)
        else:
            _gbuffer_exr(root / "g" / f"g{i}.exr", i)
    for j in range(maps):
        write_exr(root / "m" / f"m{j}.exr", procedural_sky(8, 16) * (1 + j), envmap="latlong")
    return root


def _files(out):
    """Every file under ``out`` but the manifest: relative path → bytes."""
    return {p.relative_to(out).as_posix(): p.read_bytes() for p in out.rglob("*")
            if p.is_file() and p.name != jobs.MANIFEST}


def _manifest(out):
    return json.loads((out / jobs.MANIFEST).read_text())


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


_run = run_cli


#: Run by torchrun in each of two ranks: a relight killed after 2 outputs per rank, its
#: resume, and both estimations; exit codes to OUT/codes-RANK.json.
_SCRIPT = """
import json, os, sys
from torch_sh import jobs
from torch_sh.cli import main
relight, estimate, shared, out = (json.loads(a) for a in sys.argv[1:])
codes = {}
os.environ[jobs.FAIL_AFTER_ENV] = "2"
try:
    main(relight)
except jobs.SimulatedKill:
    codes["killed"] = True
del os.environ[jobs.FAIL_AFTER_ENV]
codes["relight"] = main(relight)
codes["estimate"] = main(estimate)
codes["shared"] = main(shared)
with open(os.path.join(out, "codes-%s.json" % os.environ["RANK"]), "w") as f:
    json.dump(codes, f)
"""


def _torchrun(tmp_path, *argvs):
    script = tmp_path / "ranks.py"
    script.write_text(_SCRIPT)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2",
           f"--master_port={_free_port()}", str(script)] + [json.dumps(a) for a in argvs]
    r = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    return [json.loads((tmp_path / f"codes-{k}.json").read_text()) for k in range(2)], r


def _estimation_set(root, n=4, H=16, W=24):
    """Pairs rendered by shade_diffuse: G-buffer i (the sphere scene turned by a rotation i,
    albedo varied) under lighting i (``root/per``) and under one shared lighting
    (``root/shared``). Returns (per-image lightings, shared lighting) ``(3, 9)``."""
    for d in ("gb", "per", "shared"):
        (root / d).mkdir(parents=True)
    s = sphere_scene(H, W)
    shared = random_bandlimited(2, seed=99).float()
    per = []
    for i in range(n):
        R = rotation_from_axis_angle(torch.tensor([0.7 * i, -0.4 * i, 0.3], dtype=torch.float64))
        normal = torch.einsum("ij,bjhw->bihw", R.float(), s["normal"])
        albedo = s["albedo"] * torch.tensor([1.0, 0.8 + 0.1 * i, 0.6])[None, :, None, None]
        write_exr(root / "gb" / f"p{i}.exr", torch.cat([normal[0], albedo[0]]), NAMES[:6])
        L = random_bandlimited(2, seed=i).float()
        per.append(L)
        for d, light in (("per", L), ("shared", shared)):
            img = shade_diffuse(normal, albedo, light[None], s["mask"])
            write_exr(root / d / f"p{i}.exr", img[0])
    return per, shared


def _coeffs(path):
    return torch.load(path, weights_only=True)["coeffs"]


def _close(c, truth):
    return float((c - truth).abs().max() / truth.abs().max()) <= 1e-3


# ----------------------------------------------------------------------------- two ranks
def test_two_ranks_killed_and_resumed_match_one_process_bitwise(tmp_path, capsys):
    """Under torchrun (2 gloo ranks): a run killed after 2 outputs per rank and restarted
    writes exactly the files of a one-process run, byte for byte, each once; the corrupt
    input of the set is reported by both and stops neither rank. The same launch
    estimates per image and shared lighting."""
    data = _dataset(tmp_path / "data")
    per, shared = _estimation_set(tmp_path / "est")

    def relight(out, *more):
        return ["relight", str(data / "g"), "--envmap", str(data / "m" / "*.exr"),
                "--material", "2=phong:20", "--out", str(out), "--quiet", *more]

    est = tmp_path / "est"

    def estimate(out):
        return ["estimate", str(est / "per"), "--gbuffer", str(est / "gb"), "--out", str(out),
                "--quiet"]

    code, _, err = _run(relight(tmp_path / "one", "--workers", "2"), capsys)
    assert code == 1 and "g3.exr" in err
    shared_argv = ["estimate", str(est / "shared"), "--gbuffer", str(est / "gb"), "--shared",
                   "--out", str(tmp_path / "s2"), "--quiet"]
    codes, _ = _torchrun(tmp_path, relight(tmp_path / "two"), estimate(tmp_path / "e2"),
                         shared_argv, str(tmp_path))
    assert codes == [{"killed": True, "relight": 1, "estimate": 0, "shared": 0}] * 2
    one, two = _files(tmp_path / "one"), _files(tmp_path / "two")
    assert len(one) == 2 * 4 * 2 and one.keys() == two.keys() and one == two
    m1, m2 = _manifest(tmp_path / "one"), _manifest(tmp_path / "two")
    stems = [rec["stem"] for rec in m2["written"]]
    assert len(stems) == len(set(stems)) == 8  # each render recorded once
    assert {(r["stem"], r["sha256"]) for r in m1["written"]} == \
        {(r["stem"], r["sha256"]) for r in m2["written"]}
    # 2 renders per rank in the killed run, kept; the other 4 by the restart
    assert m2["runs"][-1]["skipped"] == 4
    assert len({r["run"] for r in m2["written"]}) == 2 and m2["runs"][-1]["world_size"] == 2
    for m in (m1, m2):
        assert [f["gbuffer"] for f in m["failed"]] == [str(data / "g" / "g3.exr")] * 2
        assert not m["complete"]
    assert not any(".tmp" in p for p in two) and not (tmp_path / "two" / ".torch_sh").exists()
    # estimation with two ranks: per image and shared
    for i, L in enumerate(per):
        assert _close(_coeffs(tmp_path / "e2" / f"p{i}.sh.pt"), L), i
        assert (tmp_path / "e2" / f"p{i}.residual.exr").is_file()
    assert _close(_coeffs(tmp_path / "s2" / "shared.sh.pt"), shared)
    assert sorted(p.name for p in (tmp_path / "s2").iterdir()) == sorted(
        [f"p{i}.residual.exr" for i in range(4)] + ["shared.sh.json", "shared.sh.pt"])


# ----------------------------------------------------------------------------- resume
def test_killed_run_restarted_finishes_the_rest_without_rewriting(tmp_path, capsys,
                                                                   monkeypatch):
    data = _dataset(tmp_path / "data", n=4, corrupt=())
    out = tmp_path / "o"
    argv = ["relight", data / "g", "--envmap", data / "m", "--out", out, "--quiet"]
    monkeypatch.setenv(jobs.FAIL_AFTER_ENV, "3")
    with pytest.raises(jobs.SimulatedKill):
        main([str(a) for a in argv])
    monkeypatch.delenv(jobs.FAIL_AFTER_ENV)
    first = {p: p.stat().st_mtime_ns for p in out.rglob("*.exr")}
    assert len(first) == 3 and not (out / jobs.MANIFEST).exists()
    journal = out / ".torch_sh" / "rank-0.jsonl"
    lines = journal.read_text().splitlines()
    # the third render was replaced but its record lost (killed in between), and a
    # temporary file of a write in flight was left behind in the run's staging folder
    journal.write_text("\n".join(lines[:-1]) + "\n")
    unrecorded = out / json.loads(lines[-1])["written"]["exr"]
    (stage,) = (out / ".torch_sh").glob("tmp-*")
    stale = stage / ".4.exr.0123456789ab.tmp"
    stale.write_bytes(b"half")
    # a file that merely looks like a temporary file is not the run's: it stays
    lookalike = unrecorded.parent / ".g9.exr.0123456789ab.tmp"
    lookalike.write_bytes(b"mine")
    code, stdout, err = _run(argv, capsys)
    assert code == 0, err
    assert "2 already complete" in stdout and "wrote 6 render(s)" in stdout
    m = _manifest(out)
    assert m["complete"] and len(m["written"]) == 8 == len({r["stem"] for r in m["written"]})
    for p, t in first.items():  # kept, not rendered twice; the unrecorded one re-rendered
        assert (p.stat().st_mtime_ns == t) == (p != unrecorded)
    assert not stale.exists() and not (out / ".torch_sh").exists()
    assert lookalike.read_bytes() == b"mine"
    lookalike.unlink()
    for rec in m["written"]:
        assert rec["sha256"] == jobs_journal._sha256(out / rec["exr"])
    # a third run has nothing to do; a changed input is rendered again (its old renders,
    # untouched since written, are ours to replace); a changed parameter is refused
    code, stdout, _ = _run(argv, capsys)
    assert code == 0 and "wrote 0 render(s)" in stdout and "8 already complete" in stdout
    write_exr(data / "m" / "m1.exr", procedural_sky(8, 16) * 3, envmap="latlong")
    code, stdout, _ = _run(argv, capsys)
    assert code == 0 and "wrote 4 render(s)" in stdout and "4 already complete" in stdout
    assert {r["stem"].split("/")[0] for r in _manifest(out)["written"]
            if r["run"] == _manifest(out)["runs"][-1]["id"]} == {"m1"}
    code, _, err = _run(argv + ["--tolerance", "0.05"], capsys)
    assert code == 2 and "--overwrite" in err and len(err.strip().splitlines()) == 1


# ----------------------------------------------------------------------------- bad inputs
def test_corrupt_and_missing_inputs_are_reported_and_the_rest_completed(tmp_path, capsys):
    data = _dataset(tmp_path / "data", n=4, corrupt=(1,), maps=2)
    (data / "m" / "m1.exr").write_bytes(b"\x76\x2f\x31\x01garbage")
    jobs_csv = tmp_path / "jobs.csv"
    jobs_csv.write_text("gbuffer,map,rotation\n"
                        "0,data/m/m0.exr,\n1,data/m/m0.exr,\n2,data/m/m1.exr,\n"
                        "data/g/missing.exr,data/m/m0.exr,\n3,data/m/m0.exr,0 0 1.5\n")
    out = tmp_path / "o"
    argv = ["relight", *sorted((data / "g").glob("g*.exr")), "--manifest", jobs_csv,
            "--out", out, "--quiet"]
    code, stdout, err = _run(argv, capsys)
    assert code == 1
    failed = [line for line in err.splitlines() if "failed" in line]
    assert len(failed) == 3
    for needle in ("g1.exr", "missing.exr", "m1.exr"):
        assert sum(needle in line for line in failed) == 1, (needle, failed)
    assert sorted(p.relative_to(out).as_posix() for p in out.rglob("*.exr")) == \
        ["m0/g0.exr", "m0/g3_r5.exr"]
    m = _manifest(out)
    assert len(m["failed"]) == 3 and not m["complete"] and "3 job(s) failed" in stdout
    assert not [p for p in out.rglob("*") if ".tmp" in p.name]
    # fixed inputs: the rerun renders only what failed
    _gbuffer_exr(data / "g" / "g1.exr", 1)
    write_exr(data / "m" / "m1.exr", procedural_sky(8, 16), envmap="latlong")
    code, stdout, err = _run(argv, capsys)
    assert code == 1 and "2 already complete" in stdout and "wrote 2 render(s)" in stdout
    assert [Path(f["gbuffer"]).name for f in _manifest(out)["failed"]] == ["missing.exr"]


def test_every_job_failing_is_one_line_and_leaves_nothing(tmp_path, capsys):
    data = _dataset(tmp_path / "data", n=2, corrupt=(0, 1), maps=1)
    before = sorted(p for p in tmp_path.rglob("*"))
    code, _, err = _run(["relight", data / "g", "--envmap", data / "m", "--out",
                         tmp_path / "o" / "deep"], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "g0.exr" in err
    assert sorted(p for p in tmp_path.rglob("*")) == before


# ----------------------------------------------------------------------------- planning
def test_methods_planned_once_per_map_and_material(tmp_path, monkeypatch):
    """One Environment and one method plan per (map, material): 4 G-buffers x 2 maps plan
    twice, not 8 times; each render is the shader's output with its own G-buffer's tiles
    and the planning G-buffer's (g0's) methods. Without a planning sample every G-buffer
    is planned on its own, as a fresh ``shader(gb, env)``."""
    data = _dataset(tmp_path / "data", n=4, corrupt=())
    calls, envs = [], []
    real_plan, real_init = DeferredShader._plan_methods, Environment.__init__
    monkeypatch.setattr(DeferredShader, "_plan_methods",
                        lambda self, *a: calls.append(1) or real_plan(self, *a))
    monkeypatch.setattr(Environment, "__init__",
                        lambda self, *a, **k: envs.append(1) or real_init(self, *a, **k))
    from torch_sh.brdf import Phong
    from torch_sh.data import read_gbuffer

    brdf = {2: Phong(20.0)}
    gbs = sorted(str(p) for p in (data / "g").iterdir())
    maps = sorted(str(p) for p in (data / "m").iterdir())
    s = jobs.relight_dataset(gbs, maps, tmp_path / "o", brdf=brdf, png=False, batch_size=3)
    assert s.written == 8 and len(calls) == 2 and len(envs) == 2
    shader = DeferredShader(brdf=brdf)
    env = Environment(read_exr(maps[1]).pixels)
    g0, g2 = read_gbuffer(gbs[0]), read_gbuffer(gbs[2])
    methods = shader.plan(g0, env).specular.methods
    plan = shader.plan(g2)
    want = shader(g2, env, plan=replace(plan, specular=replace(plan.specular, methods=methods)))
    assert torch.equal(read_exr(tmp_path / "o" / "m1" / "g2.exr").pixels, want[0])
    calls.clear()
    jobs.relight_dataset(gbs, maps[1:], tmp_path / "p", brdf=brdf, png=False, plan_sample=0)
    assert len(calls) == 4
    for g in gbs:
        want = shader(read_gbuffer(g), env)
        assert torch.equal(read_exr(tmp_path / "p" / "m1" / f"{Path(g).stem}.exr").pixels,
                           want[0])


def _smooth_sky(H=32):
    """A sky whose SH above l = 8 carry ~nothing: diffuse renders are its l <= 8 SH's."""
    return procedural_sky(H, 2 * H, sun_intensity=20.0, sun_sharpness=20.0)


def test_rotation_jobs_turn_the_map(tmp_path):
    """A job's rotation R renders the map turned by R (``rotate``'s ``f(Rᵀ x)``): the
    diffuse render is shade_diffuse under the rotated SH of the map."""
    _gbuffer_exr(tmp_path / "g0.exr", 0)
    write_exr(tmp_path / "sky.exr", _smooth_sky(), envmap="latlong")
    csv = tmp_path / "jobs.csv"
    csv.write_text("0,sky.exr,0.3 -1.1 0.5\n0,sky.exr,\n")
    gbs, maps, job_list = jobs.read_job_list(csv, [str(tmp_path / "g0.exr")])
    s = jobs.relight_dataset(gbs, maps, tmp_path / "o", jobs=job_list, png=False)
    assert s.written == 2
    from torch_sh.data import read_gbuffer

    g = read_gbuffer(gbs[0])
    R = rotation_from_axis_angle(torch.tensor([0.3, -1.1, 0.5], dtype=torch.float64))
    L = project_envmap(_smooth_sky().double(), "latlong", 8)
    n, a = g.normal.double(), g.albedo.double()
    for name, light in (("g0_r1", rotate(L, R)), ("g0", L)):
        got = read_exr(tmp_path / "o" / "sky" / f"{name}.exr").pixels.double()
        want = shade_diffuse(n, a, light[None], g.mask)[0]
        assert (got - want).abs().max() < 1e-2 * want.max(), name  # irradiance map: < 0.8 %
    wrong = shade_diffuse(n, a, rotate(L, R.T)[None], g.mask)[0]  # the other direction
    turned = read_exr(tmp_path / "o" / "sky" / "g0_r1.exr").pixels.double()
    assert (turned - wrong).abs().max() > 0.05 * wrong.max()


# ----------------------------------------------------------------------------- estimation
def test_estimate_recovers_known_lighting_per_image_and_shared(tmp_path, capsys):
    per, shared = _estimation_set(tmp_path)
    code, out, err = _run(["estimate", tmp_path / "per", "--gbuffer", tmp_path / "gb",
                           "--out", tmp_path / "e", "--quiet"], capsys)
    assert code == 0, err
    for i, L in enumerate(per):
        d = torch.load(tmp_path / "e" / f"p{i}.sh.pt", weights_only=True)
        assert d["coeffs"].shape == (3, 9) and _close(d["coeffs"], L), i
        assert d["relative_residual"] < 1e-5 and d["rank"] == [9, 9, 9]
        j = json.loads((tmp_path / "e" / f"p{i}.sh.json").read_text())
        assert torch.allclose(torch.tensor(j["coeffs"]), d["coeffs"], atol=1e-6)
        res = read_exr(tmp_path / "e" / f"p{i}.residual.exr").pixels
        assert res.abs().max() < 1e-4 * read_exr(tmp_path / "per" / f"p{i}.exr").pixels.max()
    code, out, err = _run(["estimate", tmp_path / "shared" / "p*.exr", "--gbuffer",
                           tmp_path / "gb", "--shared", "--out", tmp_path / "s", "--quiet"],
                          capsys)
    assert code == 0, err
    assert _close(_coeffs(tmp_path / "s" / "shared.sh.pt"), shared)
    assert "one shared lighting" in out and "4 image(s)" in out
    # a shared fit of images lit differently cannot explain them all: a large residual
    _run(["estimate", tmp_path / "per", "--gbuffer", tmp_path / "gb", "--shared", "--out",
          tmp_path / "x", "--quiet"], capsys)
    assert json.loads((tmp_path / "x" / "shared.sh.json").read_text())["relative_residual"] > 0.01


def test_estimate_of_relight_renders_gives_back_the_map(tmp_path, capsys):
    """``relight`` (diffuse: the map's irradiance, every band) of normals covering the
    sphere, then ``estimate --l-max 8``: the map's own order-2 SH within 1e-3. (Order 2
    alone leaves the bands 4+ of the image to alias into it: 4 % here.)"""
    from torch_sh.projection import latlong_directions

    n = latlong_directions(32, 64).permute(2, 0, 1).float()  # every direction
    write_exr(tmp_path / "g.exr", torch.cat([n, torch.full_like(n, 0.5)]), NAMES[:6])
    write_exr(tmp_path / "sky.exr", _smooth_sky(), envmap="latlong")
    assert _run(["relight", tmp_path / "g.exr", "--envmap", tmp_path / "sky.exr", "--out",
                 tmp_path / "r", "--no-png", "--quiet"], capsys)[0] == 0
    code, _, err = _run(["estimate", tmp_path / "r" / "sky" / "g.exr", "--gbuffer",
                         tmp_path / "g.exr", "--l-max", "8", "--out", tmp_path / "e",
                         "--quiet"], capsys)
    assert code == 0, err
    c = _coeffs(tmp_path / "e" / "g.sh.pt")
    assert c.shape == (3, 81)
    assert _close(c[:, :9], project_envmap(_smooth_sky().double(), "latlong", 2))


def test_estimate_errors(tmp_path, capsys):
    per, _ = _estimation_set(tmp_path, n=2)
    code, _, err = _run(["estimate", tmp_path / "per", "--gbuffer", tmp_path / "gb" / "p0.exr",
                         tmp_path / "gb" / "p1.exr", tmp_path / "gb" / "p1.exr", "--out",
                         tmp_path / "e"], capsys)
    assert code == 2 and "one G-buffer per image" in err and not (tmp_path / "e").exists()
    # an image of another size is that pair's failure; the other pair is fitted
    write_exr(tmp_path / "per" / "p1.exr", torch.ones(3, 4, 4))
    code, _, err = _run(["estimate", tmp_path / "per", "--gbuffer", tmp_path / "gb",
                         "--out", tmp_path / "e", "--quiet"], capsys)
    assert code == 1 and "p1.exr" in err and (tmp_path / "e" / "p0.sh.pt").is_file()
    assert not (tmp_path / "e" / "p1.sh.pt").exists()
    code, _, err = _run(["estimate", tmp_path / "per", "--gbuffer", tmp_path / "gb",
                         "--out", tmp_path / "e"], capsys)
    assert code == 2 and "--overwrite" in err
    before = sorted(tmp_path.rglob("*"))
    code, _, err = _run(["estimate", tmp_path / "per" / "p1.exr", "--gbuffer",
                         tmp_path / "gb" / "p1.exr", "--out", tmp_path / "f"], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert sorted(tmp_path.rglob("*")) == before


def test_diffuse_design_matches_the_shader():
    """estimate ∘ shade is the identity because the design matrix is the shader's model:
    at l_max 2 (exact and non-negative kernels) and 4 (odd bands invisible: A_3 = 0)."""
    s = sphere_scene(16, 24, torch.float64)
    m = s["mask"][0, 0]
    n, a = s["normal"][0][:, m].T, s["albedo"][0][:, m].T
    for L, kernel, window in ((2, "exact", None), (2, "nonnegative", "nonnegative"),
                              (4, "exact", None)):
        c = random_bandlimited(L)
        img = shade_diffuse(s["normal"], s["albedo"], c[None], s["mask"], window=window)
        model = a * (jobs.diffuse_design(n, L, kernel) @ c.T)
        assert torch.allclose(model, img[0][:, m].T, atol=1e-12)
    G, h, _ = jobs.normal_equations(n, a, model, 4, "exact")
    fit, rank = jobs.solve_lighting(G, h)
    odd3 = torch.arange(9, 16)
    assert rank == [18] * 3 and fit[:, odd3].abs().max() < 1e-10 * fit.abs().max()


# ----------------------------------------------------------------------------- inputs
def test_expand_inputs_and_job_lists(tmp_path):
    for name in ("b.exr", "a.pt", "c.txt", "d.hdr"):
        (tmp_path / name).write_bytes(b"x")
    assert jobs.expand_inputs([tmp_path]) == [str(tmp_path / "a.pt"), str(tmp_path / "b.exr")]
    assert jobs.expand_inputs([f"{tmp_path}/*.hdr:angular", tmp_path / "missing.exr"],
                              jobs.MAP_SUFFIXES) == [f"{tmp_path / 'd.hdr'}:angular",
                                                    str(tmp_path / "missing.exr")]
    with pytest.raises(ValueError, match="matches no file"):
        jobs.expand_inputs([f"{tmp_path}/*.png"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="holds no"):
        jobs.expand_inputs([tmp_path / "empty"])
    assert jobs.unique_names(["a", "A", "b", "a-1"]) == ["a-1-1", "A-2", "b", "a-1-4"]
    csv = tmp_path / "jobs.csv"
    csv.write_text("1,sky.hdr:angular,\nx/g.pt,sky.hdr:angular,0 0 1\n0,s2.exr,\n")
    gbs, maps, job_list = jobs.read_job_list(csv, ["g0.pt", "g1.pt"])
    assert gbs == ["g0.pt", "g1.pt", str(tmp_path / "x" / "g.pt")]
    assert maps == [f"{tmp_path / 'sky.hdr'}:angular", str(tmp_path / "s2.exr")]
    assert [(g, m, r) for g, m, _, r in job_list] == [(1, 0, 1), (2, 0, 2), (0, 1, 3)]
    with pytest.raises(ValueError, match="names G-buffer 1"):
        jobs.read_job_list(csv, ["g0.pt"])
    csv.write_text("0,sky.hdr,\n0,sky.hdr,\n")
    with pytest.raises(ValueError, match="jobs 1 and 2 are the same"):
        jobs.read_job_list(csv, ["g0.pt"])


def test_example_estimates_a_dataset(tmp_path):
    import importlib.util

    spec = importlib.util.spec_from_file_location("estimate_lighting",
                                                  ROOT / "examples" / "estimate_lighting.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    r = mod.main(["--steps", "1", "--size", "24", "--dataset", "3", "--out", str(tmp_path)])
    assert r["dataset_error_per_image"] < 1e-3 and r["dataset_error_shared"] < 1e-3
    assert len(list((tmp_path / "fit_own").glob("*.sh.pt"))) == 3


def test_maps_per_pass_balances_rereads_against_duplicated_map_setup():
    assert jobs.choose_maps_per_pass(64, 8, 1) == jobs.MAX_MAPS_PER_PASS  # one process
    assert jobs.choose_maps_per_pass(64, 8, 2) == 4  # sqrt(64 * 8 / 32): half the maps each
    assert jobs.choose_maps_per_pass(10 ** 5, 1000, 1280) == jobs.MAX_MAPS_PER_PASS
    assert jobs.choose_maps_per_pass(2, 2, 8) == 1


def test_mixed_sizes_batch_by_size_and_match_one_by_one(tmp_path, monkeypatch):
    """G-buffers of 12 sizes (a .pt batch of 2 among them), batch_size 2: batches of one
    size; with no size reaching the batch size, at most 4 batches' worth wait (the largest
    group is shaded before all are read); each render bitwise the shader's output for that
    G-buffer alone."""
    from torch_sh.data import read_gbuffer

    paths = []
    for i in range(12):
        s = sphere_scene(8, 10 + i)
        B = 2 if i == 4 else 1
        p = tmp_path / f"g{i}.pt"
        torch.save({"normal": s["normal"].repeat(B, 1, 1, 1),
                    "albedo": s["albedo"].repeat(B, 1, 1, 1) * (1 + 0.1 * i)}, p)
        paths.append(str(p))
    write_exr(tmp_path / "sky.exr", _smooth_sky(8), envmap="latlong")
    events, shade, read = [], jobs_relight._Relight._shade_batch, jobs_list._Reader.__getitem__
    monkeypatch.setattr(jobs_relight._Relight, "_shade_batch",
                        lambda self, b: events.append(("shade", len(b))) or shade(self, b))
    monkeypatch.setattr(jobs_list._Reader, "__getitem__",
                        lambda self, i: events.append(("read", i)) or read(self, i))
    s = jobs.relight_dataset(paths, [str(tmp_path / "sky.exr")], tmp_path / "o", png=False,
                             batch_size=2)
    assert s.written == 13
    shades = [e for e in events if e[0] == "shade"]
    assert len(shades) == 12 and max(n for _, n in shades) == 1
    first_reads = [e[0] for e in events[:events.index(("read", 11))]]
    assert first_reads.count("shade") >= 2  # g4 (2 items) and the oldest waiting size
    env, shader = Environment(_smooth_sky(8)), DeferredShader()
    for i, p in enumerate(paths):
        gb = read_gbuffer(p)
        names = [f"g{i}"] if gb.batch == 1 else [f"g{i}_b0", f"g{i}_b1"]
        for k, name in enumerate(names):
            got = read_exr(tmp_path / "o" / "sky" / f"{name}.exr").pixels
            assert torch.equal(got, shader(gb, env)[k]), name


# ----------------------------------------------------------------------------- data safety
def _good_pts(folder, n=6):
    """``n`` sphere G-buffers ``folder/g{i}.pt`` (1, C, 8, 12)."""
    folder.mkdir(parents=True, exist_ok=True)
    s = sphere_scene(8, 12)
    for i in range(n):
        torch.save({"normal": s["normal"], "albedo": s["albedo"] * (1 + 0.1 * i)},
                   folder / f"g{i}.pt")
    return s


def test_outputs_never_escape_out_and_cleanup_spares_other_files(tmp_path, capsys):
    """Maps named ``...exr`` (stem ``..``), ``manifest.json.exr`` and ``.torch_sh.exr`` and a
    G-buffer ``..pt`` (stem ``.``) get the names ``map-N`` / ``gbuffer-N``: every render
    lies inside OUT, and files beside OUT (one named like a temporary file) are untouched."""
    _good_pts(tmp_path / "g", n=1)
    (tmp_path / "g" / "g0.pt").rename(tmp_path / "g" / "..pt")
    _good_pts(tmp_path / "g", n=1)
    (tmp_path / "m").mkdir()
    for name in ("...exr", "manifest.json.exr", ".torch_sh.exr"):
        write_exr(tmp_path / "m" / name, procedural_sky(8, 16), envmap="latlong")
    work = tmp_path / "work"
    work.mkdir()
    (work / ".g0.exr.0123456789ab.tmp").write_bytes(b"not a torch_sh file")
    (work / "notes.txt").write_text("keep")
    before = _files(work)
    out = work / "o"
    code, _, err = _run(["relight", tmp_path / "g", "--envmap", tmp_path / "m", "--out", out,
                         "--quiet"], capsys)
    assert code == 0, err
    assert {k: v for k, v in _files(work).items() if not k.startswith("o/")} == before
    renders = sorted(p.relative_to(out).as_posix() for p in out.rglob("*.exr"))
    assert renders == [f"{m}/{g}.exr" for m in ("map-1", "map-2", "map-3")
                       for g in ("g0", "gbuffer-1")]
    assert sorted(p.name for p in out.iterdir()) == [jobs.MANIFEST, "map-1", "map-2", "map-3"]
    assert jobs.output_stems(["a/..", "b/.x.pt", "c/.pt", "m/manifest.json.hdr:angular"],
                             "map", jobs_journal._RESERVED) == ["map-1", ".x", ".pt", "map-4"]


def test_a_symlinked_folder_in_out_pointing_outside_is_refused(tmp_path, capsys):
    _good_pts(tmp_path / "g", n=1)
    write_exr(tmp_path / "m0.exr", procedural_sky(8, 16), envmap="latlong")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "g0.exr").write_bytes(b"someone else's")
    out = tmp_path / "o"
    out.mkdir()
    (out / "m0").symlink_to(elsewhere, target_is_directory=True)
    before = _files(tmp_path)
    code, _, err = _run(["relight", tmp_path / "g", "--envmap", tmp_path / "m0.exr", "--out",
                         out, "--overwrite"], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert "outside --out" in err and "m0" in err
    assert _files(tmp_path) == before and sorted(os.listdir(out)) == ["m0"]


@pytest.mark.parametrize("bad", ["albedo_2_channels", "height_0", "empty_batch"])
def test_one_gbuffer_that_cannot_be_shaded_fails_only_its_job(bad, tmp_path, capsys):
    """Six good ``.pt`` G-buffers and one bad: the six are rendered, the bad one's job is
    recorded as failed (with its file name) in the manifest, exit 1."""
    s = _good_pts(tmp_path / "g")
    n, a = s["normal"], s["albedo"]
    data = {"albedo_2_channels": {"normal": n, "albedo": a[:, :2]},
            "height_0": {"normal": n[:, :, :0], "albedo": a[:, :, :0]},
            "empty_batch": {"normal": n[:0], "albedo": a[:0]}}[bad]
    torch.save(data, tmp_path / "g" / "bad.pt")
    write_exr(tmp_path / "sky.exr", procedural_sky(8, 16), envmap="latlong")
    out = tmp_path / "o"
    code, stdout, err = _run(["relight", tmp_path / "g", "--envmap", tmp_path / "sky.exr",
                              "--out", out, "--quiet"], capsys)
    assert code == 1, err
    assert "Traceback" not in err and "wrote 6 render(s)" in stdout
    assert sorted(p.name for p in (out / "sky").glob("*.exr")) == [f"g{i}.exr"
                                                                  for i in range(6)]
    (f,) = _manifest(out)["failed"]
    assert f["gbuffer"] == str(tmp_path / "g" / "bad.pt") and "bad.pt" in f["error"]
    assert f["outputs"] == ["sky/bad.exr"]
    assert [line for line in err.splitlines() if "failed" in line] == \
        [f"torch-sh relight: failed under {tmp_path / 'sky.exr'}: {f['error']}"]


def _hold_lock(out):
    """A process holding the lock of ``out`` (``flock`` on ``OUT/.torch_sh.lock``, naming
    itself) until its stdin closes."""
    code = ("import fcntl, json, os, socket, sys\n"
            "fd = os.open(os.path.join(sys.argv[1], '.torch_sh.lock'), os.O_RDWR | os.O_CREAT)\n"
            "fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)\n"
            "os.write(fd, json.dumps({'pid': os.getpid(), 'host': socket.gethostname(),\n"
            "                         'since': 'now'}).encode())\n"
            "print('locked', flush=True)\n"
            "sys.stdin.read()\n")
    p = subprocess.Popen([sys.executable, "-c", code, str(out)], stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, text=True, cwd=ROOT)
    assert p.stdout.readline().strip() == "locked"
    return p


def test_a_second_run_into_a_locked_out_is_refused(tmp_path, capsys):
    """While another process holds OUT's lock, relight says who holds it (one line, exit
    2) and touches nothing; once that process has ended, the lock file it left is
    stale and the next run proceeds (and removes it)."""
    _good_pts(tmp_path / "g", n=2)
    write_exr(tmp_path / "sky.exr", procedural_sky(8, 16), envmap="latlong")
    out = tmp_path / "o"
    out.mkdir()
    holder = _hold_lock(out)
    argv = ["relight", tmp_path / "g", "--envmap", tmp_path / "sky.exr", "--out", out,
            "--quiet"]
    try:
        before = _files(out)
        code, _, err = _run(argv, capsys)
        assert code == 2 and len(err.strip().splitlines()) == 1, err
        assert f"pid {holder.pid}" in err and jobs.LOCK in err and "in use" in err
        assert _files(out) == before
    finally:
        holder.stdin.close()
        holder.wait(timeout=60)
    assert (out / jobs.LOCK).is_file()  # left by the holder, which no longer runs
    code, stdout, err = _run(argv, capsys)
    assert code == 0 and "wrote 2 render(s)" in stdout, err
    assert not (out / jobs.LOCK).exists()


@pytest.mark.parametrize("name", ["../../escape", "/abs/escape", "a/b", "..", ""])
def test_estimate_name_is_a_file_stem_not_a_path(name, tmp_path, capsys):
    _estimation_set(tmp_path, n=1)
    before = sorted(tmp_path.rglob("*"))
    code, _, err = _run(["estimate", tmp_path / "shared", "--gbuffer", tmp_path / "gb",
                         "--shared", "--name", name, "--out", tmp_path / "e" / "f"], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "--name" in err, err
    assert sorted(tmp_path.rglob("*")) == before


def test_failures_name_the_expected_format_not_the_files_bytes(tmp_path, capsys):
    """A job list naming a file that is no image (a password file, say): its job fails
    with the format expected; nothing of the file's content reaches stderr or
    manifest.json (``magic bytes b'root'`` did)."""
    _good_pts(tmp_path / "g", n=1)
    write_exr(tmp_path / "sky.exr", procedural_sky(8, 16), envmap="latlong")
    (tmp_path / "passwd").write_bytes(b"SECRET:x:0:0:admin\n")
    (tmp_path / "jobs.csv").write_text("gbuffer,map,rotation\n0,sky.exr,\n0,passwd,\n"
                                       "passwd,sky.exr,\n")
    out = tmp_path / "o"
    code, _, err = _run(["relight", tmp_path / "g" / "g0.pt", "--manifest",
                         tmp_path / "jobs.csv", "--out", out, "--quiet"], capsys)
    assert code == 1, err
    failed = _manifest(out)["failed"]
    assert len(failed) == 2 and "76 2f 31 01" in failed[0]["error"] + failed[1]["error"]
    assert "SECR" not in err and "SECR" not in (out / jobs.MANIFEST).read_text()


def test_records_of_one_output_in_several_journals_keep_the_newest(tmp_path, capsys,
                                                                   monkeypatch):
    """A render recorded by rank 1 of a killed run and rendered again (stale) by rank 0
    of the next: the merged manifest keeps the record of the file on disk, so the run
    after that has nothing to do (the older record won: 'exists; pass --overwrite')."""
    data = _dataset(tmp_path / "data", n=1, corrupt=(), maps=1)
    out = tmp_path / "o"
    argv = [str(a) for a in ("relight", data / "g", "--envmap", data / "m", "--out", out,
                             "--quiet", "--no-png")]
    monkeypatch.setenv(jobs.FAIL_AFTER_ENV, "1")
    with pytest.raises(jobs.SimulatedKill):
        main(argv)
    monkeypatch.delenv(jobs.FAIL_AFTER_ENV)
    state = out / ".torch_sh"
    (state / "rank-0.jsonl").rename(state / "rank-1.jsonl")  # as if rank 1 wrote it
    write_exr(data / "m" / "m0.exr", procedural_sky(8, 16) * 2, envmap="latlong")
    code, stdout, err = _run(argv, capsys)
    assert code == 0 and "wrote 1 render(s)" in stdout, err
    (rec,) = _manifest(out)["written"]
    assert rec["sha256"] == jobs_journal._sha256(out / rec["exr"])
    code, stdout, err = _run(argv, capsys)
    assert code == 0 and "1 already complete" in stdout, err


@pytest.mark.parametrize("text", ['{"runs": [], "written": [1]}',
                                  '{"runs": [{"params": "x"}], "written": []}',
                                  '{"runs": [], "written": [{"stem": ["a"]}]}', "[" * 10 ** 5])
def test_a_manifest_that_is_not_ours_is_refused_before_rendering(text, tmp_path, capsys):
    """Malformed manifests gave a TypeError before, or a KeyError after, rendering."""
    _good_pts(tmp_path / "g", n=1)
    write_exr(tmp_path / "sky.exr", procedural_sky(8, 16), envmap="latlong")
    out = tmp_path / "o"
    out.mkdir()
    (out / jobs.MANIFEST).write_text(text)
    code, _, err = _run(["relight", tmp_path / "g", "--envmap", tmp_path / "sky.exr", "--out",
                         out], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert "not a torch_sh relight manifest" in err and os.listdir(out) == [jobs.MANIFEST]


def test_an_output_that_is_an_input_is_refused_even_with_overwrite(tmp_path, capsys):
    """relight OUT/sky/g0.exr --envmap sky.exr --out OUT --overwrite replaced its own
    input G-buffer by its render; estimate alike with a G-buffer named like a residual."""
    s = sphere_scene(8, 12)
    g = tmp_path / "o" / "sky" / "g0.exr"
    g.parent.mkdir(parents=True)
    write_exr(g, torch.cat([s["normal"][0], s["albedo"][0]]), NAMES[:6])
    write_exr(tmp_path / "sky.exr", procedural_sky(8, 16), envmap="latlong")
    before = _files(tmp_path)
    code, _, err = _run(["relight", g, "--envmap", tmp_path / "sky.exr", "--out",
                         tmp_path / "o", "--overwrite"], capsys)
    assert code == 2 and "is one of the inputs" in err and len(err.strip().splitlines()) == 1
    assert _files(tmp_path) == before
    write_exr(tmp_path / "img.exr", torch.ones(3, 8, 12))
    g2 = tmp_path / "img.residual.exr"
    g.rename(g2)
    before = _files(tmp_path)
    code, _, err = _run(["estimate", tmp_path / "img.exr", "--gbuffer", g2, "--out", tmp_path,
                         "--overwrite"], capsys)
    assert code == 2 and "is one of the inputs" in err and len(err.strip().splitlines()) == 1
    assert _files(tmp_path) == before
