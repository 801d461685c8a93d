"""How fast does a Gaussian-splat scene turn, and what memory does it take?

``torch_sh.splats.transform`` (rotation + translation + uniform scale: means, log-scales,
quaternions, normals and degree-3 SH, float32, batch-last tensors as ``read_ply`` gives them)
in Gaussians per second at N = 1e5 and 1e6 (1e7 with ``--big``), next to

* the floor: writing the same outputs once (a fresh tensor per changed field, copied), and
* e3nn: ``Irreps.D_from_matrix`` for the SH (through ``conventions.rotation_to_e3nn``) plus
  einsums for everything, in float32, the way one would write it by hand,

all timed interleaved in the same run (median of ≥ 9 rounds, 1 thread). Peak memory is
measured in a fresh subprocess per size (after a warm-up): its peak RSS during the transform
less its resident memory with the inputs built. Results go to
``benchmarks/results/splats.md``.

    python benchmarks/splats.py [--big] [--repeats 9] [--no-file]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from _timing import markdown_table, measure

from torch_sh.conventions import condon_shortley_sign, rotation_to_e3nn
from torch_sh.rotation import rotation_from_quaternion
from torch_sh.splats import CHUNK, Splats, transform, transform_file

DEGREE = 3
ROLES = ("means", "log_scales", "quats", "normals", "features_rest")
RESULTS = Path(__file__).resolve().parent / "results" / "splats.md"


def scene(N: int, seed: int = 0) -> Splats:
    """Random float32 splats stored batch last (as ``read_ply`` returns them)."""
    g = torch.Generator().manual_seed(seed)

    def col(k):
        return torch.randn(k, N, generator=g).T

    return Splats(means=col(3), features_dc=col(3), features_rest=col(3 * 15),
                  opacities=col(1)[:, 0], log_scales=col(3), quats=col(4), normals=col(3))


def similarity():
    R = rotation_from_quaternion(torch.tensor([0.3, 0.5, -0.2, 0.7], dtype=torch.float64))
    return R, torch.tensor([0.5, -1.0, 2.0], dtype=torch.float64), 1.5


def floor(s: Splats):
    """Write the outputs once: a fresh tensor per changed field, filled by a copy."""
    return [torch.empty_like(getattr(s, r)).copy_(getattr(s, r)) for r in ROLES]


def e3nn_transform():
    """The same transform through e3nn's Wigner D and einsums (float32), or None."""
    try:
        from e3nn import o3
    except ImportError:  # pragma: no cover - bench extra
        return None
    from kornia.geometry.conversions import rotation_matrix_to_quaternion
    from kornia.geometry.quaternion import Quaternion

    irreps = o3.Irreps("1x1o+1x2e+1x3o")
    sign = condon_shortley_sign(DEGREE, torch.float32)[1:]

    def run(s: Splats, R, t, scale):
        D = irreps.D_from_matrix(rotation_to_e3nn(R.float())) * sign[:, None] * sign
        q = rotation_matrix_to_quaternion(R.float())
        Rf = R.float()
        rest = torch.einsum("nck,jk->ncj", s.features_rest.reshape(-1, 3, 15), D)
        return (scale * torch.einsum("ni,ji->nj", s.means, Rf) + t.float(),
                s.log_scales + float(torch.log(torch.tensor(scale))),
                (Quaternion(q) * Quaternion(s.quats)).data,
                torch.einsum("ni,ji->nj", s.normals, Rf), rest.reshape(-1, 45))
    return run


def interleaved(fns: dict, reps: int) -> dict:
    """Median ms of each function, the functions timed in turn in each of ``reps`` rounds."""
    times = {k: [] for k in fns}
    for _ in range(reps):
        for k, fn in fns.items():
            times[k].append(measure(fn, repeats=1, warmup=0)[0])
    return {k: statistics.median(v) for k, v in times.items()}


def peak_memory(N: int) -> dict:
    """Run one transform of N Gaussians in a fresh process: its resident memory (MB) once the
    inputs are built, and its peak during the transform: ``VmHWM`` reset after the inputs
    (``/proc/self/clear_refs``; a forked child's ``ru_maxrss`` starts at its parent's RSS),
    else ``ru_maxrss``."""
    code = f"""
import json, resource, sys, torch
sys.path.insert(0, {str(Path(__file__).resolve().parent)!r})
torch.set_num_threads(1)
from splats import scene, similarity
from torch_sh.splats import transform
def rss():
    return int(open("/proc/self/statm").read().split()[1]) * resource.getpagesize() / 2**20
transform(scene(10), *similarity())          # imports and one-time set-up
s = scene({N})
r0 = rss()
try:
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")                         # reset the peak RSS to the current one
    hwm = True
except OSError:
    hwm = False
out = transform(s, *similarity())
if hwm:
    r1 = [int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM")][0]
else:
    r1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({{"inputs": r0, "peak": r1 / 1024, "how": "VmHWM" if hwm else "ru_maxrss"}}))
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(r.stdout)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--big", action="store_true", help="also N = 1e7 (≈ 5 GB, minutes)")
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--no-file", action="store_true", help="skip the PLY file rows")
    ap.add_argument("--results", default=str(RESULTS))
    args = ap.parse_args()
    torch.set_num_threads(1)
    t_start = time.perf_counter()
    sizes = [100_000, 1_000_000] + ([10_000_000] if args.big else [])
    R, t, scale = similarity()
    ref = e3nn_transform()
    rows, notes = [], []
    mem = {N: peak_memory(N) for N in sizes}          # before this process holds big tensors
    mem_rows = [[f"{N:.0e}", m["inputs"], m["peak"], m["peak"] - m["inputs"],
                 N * 58 * 4 / 2**20, m["how"]] for N, m in mem.items()]
    for N in sizes:
        s = scene(N)
        fns = {"transform": lambda: transform(s, R, t, scale),
               "transform f32c": lambda: transform(s, R, t, scale,
                                                   compute_dtype=torch.float32),
               "floor": lambda: floor(s)}
        if ref is not None:
            fns["e3nn"] = lambda: ref(s, R, t, scale)
        with torch.no_grad():
            if ref is not None and N == sizes[0]:
                a, b = transform(s, R, t, scale), ref(s, R, t, scale)
                err = max((getattr(a, r) - x).abs().max().item() for r, x in zip(ROLES, b))
                notes.append(f"e3nn agrees with transform to {err:.2g} (max abs, float32, "
                             f"N = {N:.0e})")
            med = interleaved(fns, args.repeats)
        out_mb = sum(getattr(s, r).numel() for r in ROLES) * 4 / 2**20
        e3 = med.get("e3nn", float("nan"))
        rows.append([f"{N:.0e}", med["transform"], N / med["transform"] / 1e3, med["floor"],
                     med["transform"] / med["floor"], med["transform f32c"],
                     med["transform f32c"] / med["floor"], e3, e3 / med["transform"], out_mb])
        print(f"N={N:.0e}: " + ", ".join(f"{k} {v:.4g} ms" for k, v in med.items()), flush=True)
        s = fns = None  # free the inputs before the next size
    file_rows = []
    if not args.no_file:
        from plyfile import PlyData, PlyElement

        for N in sizes[:2]:
            with tempfile.TemporaryDirectory() as tmp:
                names = (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
                         + [f"f_rest_{i}" for i in range(45)]
                         + ["opacity", "scale_0", "scale_1", "scale_2"]
                         + [f"rot_{i}" for i in range(4)])
                data = np.zeros(N, dtype=[(n, "<f4") for n in names])
                for n in names:
                    data[n] = np.random.default_rng(0).standard_normal(N)
                src, dst = Path(tmp) / "in.ply", Path(tmp) / "out.ply"
                PlyData([PlyElement.describe(data, "vertex")]).write(str(src))
                del data
                reps = max(3, args.repeats // 3)
                med = interleaved({
                    "transform_file": lambda: transform_file(src, dst, R, t, scale,
                                                             overwrite=True, progress=False),
                    "plyfile": lambda: PlyData.read(str(src)).write(str(dst)),
                    "copy": lambda: shutil.copyfile(src, dst)}, reps)
                file_rows.append([f"{N:.0e}", med["transform_file"],
                                  N / med["transform_file"] / 1e3, med["plyfile"],
                                  med["transform_file"] / med["plyfile"], med["copy"],
                                  os.path.getsize(src) / 2**20])
                print(f"file N={N:.0e}: " + ", ".join(f"{k} {v:.4g} ms" for k, v in med.items()),
                      flush=True)
    if ref is None:
        notes.append("e3nn is not installed: its column is NaN")
    load = os.getloadavg()
    head = (f"torch {torch.__version__}, 1 thread, {os.cpu_count()} CPUs "
            f"({platform.processor() or platform.machine()}), load average "
            f"{load[0]:.1f} / {load[1]:.1f} at the end; degree {DEGREE}, float32, chunks of "
            f"{CHUNK} values; median of {args.repeats} interleaved rounds; total "
            f"{time.perf_counter() - t_start:.0f} s")
    table = markdown_table(["N", "transform ms", "M Gaussians/s", "floor ms",
                            "transform/floor", "f32 compute ms", "f32 compute/floor", "e3nn ms",
                            "e3nn/transform", "output MB"], rows)
    mem_table = markdown_table(["N", "RSS with inputs MB", "peak RSS MB", "peak − inputs MB",
                                "outputs MB", "peak from"], mem_rows)
    text = [f"# Gaussian-splat transform benchmark (`benchmarks/splats.py`)\n\n{head}\n",
            "`transform(splats, R, t, scale)` changes means, log-scales, quaternions, normals and "
            "the 45 f_rest coefficients (58 floats per Gaussian); the floor writes those 58 "
            "floats once (fresh tensors, copied). e3nn: `Irreps.D_from_matrix` + `einsum`, "
            "float32.\n", table, "\n## Peak memory (fresh process per size; peak RSS from VmHWM)\n",
            "The transform's own memory is its outputs plus one chunk of float64 scratch "
            f"(2 × {CHUNK} values × 8 B = {2 * CHUNK * 8 / 2**20:.1f} MB), whatever N.\n",
            mem_table]
    if file_rows:
        text += ["\n## Files: `transform_file` (mmap read, chunked, validated, atomic write) "
                 "against reading and writing the same file with plyfile (no change), and "
                 "against a plain file copy\n",
                 markdown_table(["N", "transform_file ms", "M Gaussians/s", "plyfile read+write ms",
                                 "ratio", "file copy ms", "file MB"], file_rows)]
    text += ["\n" + "\n".join(f"- {n}" for n in notes)] if notes else []
    out = "\n".join(text) + "\n"
    print("\n" + out)
    Path(args.results).parent.mkdir(parents=True, exist_ok=True)
    Path(args.results).write_text(out)


if __name__ == "__main__":
    main()
