"""How fast does ``torch-sh relight`` render a dataset, on one process and on two?

64 G-buffers at 512 x 512 (EXR: normal, albedo, specular, view, material; the sphere scene
turned about z per file) x 8 lat-long maps (procedural skies 128 x 256, the sun moved per
map), diffuse everywhere plus one glossy material (``--material 2=phong:30``, planned per
map at the default 2 % tolerance), EXR + PNG outputs — once as one process and once under
``torchrun --nproc_per_node=2``, 1 thread per process (OMP_NUM_THREADS=1). Reported:

* renders per second (outputs / the command's wall time, interpreter start included) and
  the scaling 2 processes / 1;
* the share of each process's time in I/O (decoding G-buffers; encoding, hashing and
  writing outputs) vs maps (loading, projecting), planning and shading, from the per-rank
  timings the run records in ``OUT/manifest.json``;
* peak memory per process (``resource.getrusage``, ``ru_maxrss``), and CPU seconds per
  process: on a machine other jobs share, renders per CPU-second and the scaling the two
  processes would reach with a core each (CPU time of one process / of the busier rank)
  complete the wall-clock figures;
* that both runs wrote the same files (the manifests' sha256).

``--quick``: 8 G-buffers at 64 x 64 x 2 maps. Results: ``benchmarks/results/relight_scale.md``
(full run only) and, with ``--json`` or ``$TORCH_SH_BENCH_JSON``, a JSON.

    python benchmarks/relight_scale.py [--quick] [--keep]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import torch
from _timing import json_path, markdown_table, run_info, table, write_json

from torch_sh.io import write_exr
from torch_sh.rotation import rotation_from_axis_angle
from torch_sh.scenes import procedural_sky, sphere_scene

ROOT = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).resolve().parent / "results" / "relight_scale.md"
WORK = Path(__file__).resolve().parent / "out" / "relight_scale"
NAMES = ["N.x", "N.y", "N.z", "albedo.R", "albedo.G", "albedo.B", "specular.R", "specular.G",
         "specular.B", "V.x", "V.y", "V.z", "material"]
MATERIAL = "2=phong:30"


def make_data(root: Path, n: int, size: int, maps: int) -> None:
    """``root/g/gNNN.exr`` and ``root/m/mN.exr`` (skipped where already there)."""
    (root / "g").mkdir(parents=True, exist_ok=True)
    (root / "m").mkdir(exist_ok=True)
    s = None
    for i in range(n):
        p = root / "g" / f"g{i:03d}.exr"
        if p.exists():
            continue
        s = s or sphere_scene(size, size)
        R = rotation_from_axis_angle(torch.tensor([0.0, 0.0, 2 * math.pi * i / n]))
        flat = {k: v[0].flatten(1) for k, v in s.items()}
        ch = torch.cat([R @ flat["normal"], flat["albedo"] * (0.7 + 0.6 * i / n),
                        flat["specular"] + 0.04, R @ flat["view"], flat["material"].float()])
        write_exr(p, ch.reshape(-1, size, size), NAMES)
    for j in range(maps):
        p = root / "m" / f"m{j}.exr"
        if not p.exists():
            a = 2 * math.pi * j / maps
            sun = (0.6 * math.cos(a), 0.6 * math.sin(a), 0.8)
            sky = procedural_sky(128, 256, sun_dir=sun, sun_intensity=300.0, sun_sharpness=200.0)
            write_exr(p, sky, envmap="latlong")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run(root: Path, out: Path, procs: int) -> dict:
    """One relight of the set on ``procs`` processes: wall time and the manifest."""
    shutil.rmtree(out, ignore_errors=True)
    cmd = ["-m", "torch_sh", "relight", str(root / "g"), "--envmap", str(root / "m"),
           "--material", MATERIAL, "--out", str(out), "--quiet"]
    if procs > 1:
        cmd = ["-m", "torch.distributed.run", f"--nproc_per_node={procs}",
               f"--master_port={_free_port()}"] + cmd
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, *cmd], env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"relight on {procs} process(es) failed:\n{r.stderr[-3000:]}")
    man = json.loads((out / "manifest.json").read_text())
    return {"procs": procs, "wall": wall, "load": load, "manifest": man,
            "ranks": man["runs"][-1]["per_rank"],
            "bytes": sum(rec["exr_bytes"] + rec.get("png_bytes", 0) for rec in man["written"])}


def summarise(r: dict) -> list:
    ranks = r["ranks"]
    parts = {k: sum(p.get(k, 0.0) for p in ranks) for k in ("read", "write", "maps", "plan",
                                                            "shade")}
    busy = sum(parts.values())
    n = len(r["manifest"]["written"])
    return [r["procs"], n, r["wall"], n / r["wall"], max(p["wall"] for p in ranks),
            100 * (parts["read"] + parts["write"]) / busy, 100 * parts["read"] / busy,
            100 * parts["write"] / busy, 100 * parts["shade"] / busy,
            100 * (parts["plan"] + parts["maps"]) / busy,
            max(p["peak_rss_mib"] for p in ranks), max(p["cpu"] for p in ranks), r["load"]]


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="8 G-buffers 64 x 64 x 2 maps")
    ap.add_argument("--keep", action="store_true", help="keep the rendered outputs")
    ap.add_argument("--json", default=None, help="write the JSON result here")
    args = ap.parse_args(argv)
    n, size, maps = (8, 64, 2) if args.quick else (64, 512, 8)
    root = WORK / f"data_{n}x{size}_{maps}"
    make_data(root, n, size, maps)
    one = run(root, WORK / "out1", 1)
    two = run(root, WORK / "out2", 2)
    same = {(x["stem"], x["sha256"]) for x in one["manifest"]["written"]} == \
        {(x["stem"], x["sha256"]) for x in two["manifest"]["written"]}
    header = ["processes", "renders", "wall s", "renders/s", "slowest rank s", "I/O %",
              "read %", "write %", "shade %", "maps+plan %", "peak RSS MiB/proc",
              "CPU s (busiest proc)", "load avg (1 min) at start"]
    rows = [summarise(one), summarise(two)]
    scaling = rows[1][3] / rows[0][3]
    cpu_scaling = rows[0][-2] / rows[1][-2]
    per_render = sum(p["wall"] for p in one["ranks"]) / rows[0][1]
    mib = one["bytes"] / rows[0][1] / 2 ** 20
    title = (f"{n} G-buffers {size}x{size} x {maps} maps (128x256), diffuse + {MATERIAL}, "
             f"EXR + PNG, 1 thread per process, {os.cpu_count()} CPUs")
    text = "\n".join([
        f"# relight at scale: {title}", "",
        markdown_table(header, rows), "",
        f"Scaling 2 processes / 1: **{scaling:.2f}x** (renders/s, command wall time); "
        f"**{cpu_scaling:.2f}x** with a free core per process (CPU s of one process / of "
        f"the busier of two). "
        f"Both runs wrote the same files (sha256): {same}.",
        f"One process: {per_render:.3f} s per render (of its wall time), "
        f"{mib:.2f} MiB of output per render (EXR + PNG).",
        "I/O % = decoding G-buffers (read) + encoding, hashing and writing outputs (write), "
        "of the time each process spent in read, write, maps (load + Environment), plan "
        "(per map and material, and per batch) and shade; the load average shows what else "
        "ran on the machine.", "",
        f"Command: `{run_info(args.quick)['command']}` at {run_info()['date']}, git "
        f"{run_info()['git']}."])
    print(text)
    if not args.quick:
        RESULTS.parent.mkdir(exist_ok=True)
        RESULTS.write_text(text + "\n")
    path = json_path(__file__, args.json)
    result = {"scaling": scaling, "cpu_scaling": cpu_scaling, "same_files": same,
              "seconds_per_render": per_render, "mib_per_render": mib, "rows": rows}
    if path:
        write_json(path, {"name": "relight_scale", "title": title, "run": run_info(args.quick),
                          "tables": [table("relight throughput", header, rows)],
                          "data": result})
    if not args.keep:
        for d in ("out1", "out2"):
            shutil.rmtree(WORK / d, ignore_errors=True)
    return result


if __name__ == "__main__":
    main()
