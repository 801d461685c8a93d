"""How fast does a Gaussian-splat scene turn, and what memory does it take?

``torch_sh.splats.transform`` (rotation + translation + uniform scale: means, log-scales,
quaternions, normals and degree-3 SH, float32, batch-last tensors as ``read_ply`` gives them)
in Gaussians per second at N = 1e5 and 1e6 (1e7 with ``--big``), next to

* the floor: writing the same outputs once (a fresh tensor per changed field, copied);
* the eager path (``TORCH_SH_NO_EXT=1``: BLAS on float64 chunks) and its float32-compute
  option (``compute_dtype=torch.float32``, eager);
* e3nn: ``Irreps.D_from_matrix`` for the SH (through ``conventions.rotation_to_e3nn``) plus
  einsums for everything, in float32, the way one would write it by hand,

all timed interleaved in the same run (median of ≥ 9 rounds, 1 thread), plus the one-time
set-up of a new ``R`` (Wigner-D blocks, quaternion matrix; reused for a repeated ``R``).
Peak memory is measured in a fresh subprocess per size (after a warm-up): its peak RSS
during the transform less its resident memory with the inputs built. Results go to
``benchmarks/results/splats.md`` and ``splats.json`` (``--json``).

    python benchmarks/splats.py [--big] [--quick] [--repeats 9] [--no-file] [--json PATH]

``--quick``: N = 1e5 only, 3 repeats. Under ``torch-sh bench`` (``$TORCH_SH_BENCH_JSON``)
the JSON and Markdown go to that folder, not to ``benchmarks/results/``.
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
from _timing import (
    build_time,
    interleaved,
    json_path,
    markdown_table,
    run_info,
    table,
    write_json,
)

from torch_sh import _fused, splats
from torch_sh.conventions import condon_shortley_sign, rotation_to_e3nn
from torch_sh.rotation import rotation_from_quaternion
from torch_sh.splats import CHUNK, Splats, transform, transform_file

DEGREE = 3
ROLES = ("means", "log_scales", "quats", "normals", "features_rest")
RESULTS = Path(__file__).resolve().parent / "results" / "splats.md"
JSON = RESULTS.with_suffix(".json")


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


def eager(fn):
    """``fn`` on the eager path (``TORCH_SH_NO_EXT=1`` while it runs)."""
    def run():
        os.environ["TORCH_SH_NO_EXT"] = "1"
        try:
            return fn()
        finally:
            del os.environ["TORCH_SH_NO_EXT"]
    return run


def setup_ms(repeats: int) -> float:
    """Median ms of a transform of 10 Gaussians with a new R each time (no reuse)."""
    s, (R, t, scale) = scene(10), similarity()
    ts = []
    for _ in range(repeats):
        splats._RECENT.clear()
        t0 = time.perf_counter()
        transform(s, R, t, scale)
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts) * 1e3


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


def file_rows(sizes, R, t, scale, repeats: int) -> list:
    """``transform_file`` against plyfile's read + write of the same file and a file copy."""
    from plyfile import PlyData, PlyElement

    out = []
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
            med = interleaved({
                "transform_file": lambda: transform_file(src, dst, R, t, scale,
                                                         overwrite=True, progress=False),
                "plyfile": lambda: PlyData.read(str(src)).write(str(dst)),
                "copy": lambda: shutil.copyfile(src, dst)}, max(3, repeats // 3))
            med = {k: v * 1e3 for k, v in med.items()}
            out.append([f"{N:.0e}", med["transform_file"], N / med["transform_file"] / 1e3,
                        med["plyfile"], med["transform_file"] / med["plyfile"], med["copy"],
                        os.path.getsize(src) / 2**20])
            print(f"file N={N:.0e}: " + ", ".join(f"{k} {v:.4g} ms" for k, v in med.items()),
                  flush=True)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--big", action="store_true", help="also N = 1e7 (≈ 5 GB, minutes)")
    ap.add_argument("--quick", action="store_true", help="N = 1e5 only, 3 repeats")
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--no-file", action="store_true", help="skip the PLY file rows")
    ap.add_argument("--results", default=None, help=f"the Markdown (default: beside the "
                    f"JSON; {RESULTS})")
    ap.add_argument("--json", default=None, help=f"the results as JSON (tables) (default: "
                    f"$TORCH_SH_BENCH_JSON/splats.json under torch-sh bench, else {JSON})")
    args = ap.parse_args()
    args.json = str(json_path(__file__, args.json) or JSON)
    args.results = args.results or str(Path(args.json).with_suffix(".md"))
    if args.quick:
        args.repeats = min(args.repeats, 3)
    torch.set_num_threads(1)
    t_start = time.perf_counter()
    sizes = [100_000] if args.quick else [100_000, 1_000_000] + (
        [10_000_000] if args.big else [])
    R, t, scale = similarity()
    ref = e3nn_transform()
    rows, notes = [], []
    fused = _fused.available("splats")
    notes.append(f"fused kernel (`csrc/splats.cpp`): {'used' if fused else 'UNAVAILABLE'}; "
                 f"{build_time(_fused.info('splats'))}")
    setup = setup_ms(args.repeats)
    notes.append(f"set-up of a new R (Wigner-D blocks, quaternion matrix, kernel tables), "
                 f"reused for a repeated R: {setup:.2g} ms, once per R (median of "
                 f"{args.repeats}; included in no row below, where R repeats)")
    mem = {N: peak_memory(N) for N in sizes}          # before this process holds big tensors
    mem_rows = [[f"{N:.0e}", m["inputs"], m["peak"], m["peak"] - m["inputs"],
                 N * 58 * 4 / 2**20, m["how"]] for N, m in mem.items()]
    for N in sizes:
        s = scene(N)
        fns = {"transform": lambda: transform(s, R, t, scale),
               "eager": eager(lambda: transform(s, R, t, scale)),
               "eager f32c": lambda: transform(s, R, t, scale, compute_dtype=torch.float32),
               "floor": lambda: floor(s)}
        if ref is not None:
            fns["e3nn"] = lambda: ref(s, R, t, scale)
        with torch.no_grad():
            if ref is not None and N == sizes[0]:
                a, b = transform(s, R, t, scale), ref(s, R, t, scale)
                err = max((getattr(a, r) - x).abs().max().item() for r, x in zip(ROLES, b))
                notes.append(f"e3nn agrees with transform to {err:.2g} (max abs, float32, "
                             f"N = {N:.0e})")
            med = {k: v * 1e3 for k, v in interleaved(fns, args.repeats).items()}
        out_mb = sum(getattr(s, r).numel() for r in ROLES) * 4 / 2**20
        fl, tr, e3 = med["floor"], med["transform"], med.get("e3nn", float("nan"))
        rows.append([f"{N:.0e}", tr, N / tr / 1e3, fl, tr / fl, med["eager"],
                     med["eager"] / fl, med["eager f32c"] / fl, e3, e3 / tr, out_mb])
        print(f"N={N:.0e}: " + ", ".join(f"{k} {v:.4g} ms" for k, v in med.items()), flush=True)
        s = fns = None  # free the inputs before the next size
    files = [] if args.no_file else file_rows(sizes, R, t, scale, args.repeats)
    if ref is None:
        notes.append("e3nn is not installed: its columns are NaN")
    load = os.getloadavg()
    head = (f"torch {torch.__version__}, 1 thread, {os.cpu_count()} CPUs "
            f"({platform.processor() or platform.machine()}), load average "
            f"{load[0]:.1f} / {load[1]:.1f} at the end; degree {DEGREE}, float32; median of "
            f"{args.repeats} interleaved rounds; total {time.perf_counter() - t_start:.0f} s")
    cols = ["N", "transform ms", "M Gaussians/s", "floor ms", "transform/floor", "eager ms",
            "eager/floor", "eager f32 compute/floor", "e3nn ms", "e3nn/transform", "output MB"]
    mem_cols = ["N", "RSS with inputs MB", "peak RSS MB", "peak − inputs MB", "outputs MB",
                "peak from"]
    file_cols = ["N", "transform_file ms", "M Gaussians/s", "plyfile read+write ms", "ratio",
                 "file copy ms", "file MB"]
    about = ("`transform(splats, R, t, scale)` changes means, log-scales, quaternions, normals "
             "and the 45 f_rest coefficients (58 floats per Gaussian); the floor writes those "
             "58 floats once (fresh tensors, copied). transform: the fused kernel (float64 "
             "arithmetic, one rounding); eager: `TORCH_SH_NO_EXT=1` (BLAS on float64 chunks of "
             f"{CHUNK} values); eager f32 compute: `compute_dtype=torch.float32`. e3nn: "
             "`Irreps.D_from_matrix` + `einsum`, float32.")
    mem_note = ("Fresh process per size; peak RSS from VmHWM reset after the inputs. The "
                "transform's own memory is its outputs (the fused kernel has no scratch beyond a "
                "few KB per thread; the eager path one chunk of float64 scratch, "
                f"2 × {CHUNK} values × 8 B = {2 * CHUNK * 8 / 2**20:.1f} MB), whatever N.")
    file_note = ("`transform_file` (mmap read, chunked, validated, in place, atomic write) "
                 "against reading and writing the same file with plyfile (no change), and "
                 "against a plain file copy.")
    text = [f"# Gaussian-splat transform benchmark (`benchmarks/splats.py`)\n\n{head}\n",
            about + "\n", markdown_table(cols, rows), "\n## Peak memory\n", mem_note + "\n",
            markdown_table(mem_cols, mem_rows)]
    if files:
        text += ["\n## Files\n", file_note + "\n", markdown_table(file_cols, files)]
    text += ["\n" + "\n".join(f"- {n}" for n in notes)]
    out = "\n".join(text) + "\n"
    print("\n" + out)
    Path(args.results).parent.mkdir(parents=True, exist_ok=True)
    Path(args.results).write_text(out)
    readme = [[r[0], f"{r[1]:.3g}", f"{r[3]:.3g}", f"{r[4]:.2f}", f"{r[6]:.2f}", f"{r[9]:.2f}"]
              for r in rows]
    tables = [table("Gaussian-splat transform, degree 3, float32, 1 thread",
                    ["N", "transform ms", "floor ms (write once)", "transform / floor",
                     "eager / floor", "e3nn / transform"], readme,
                    note=f"{head}. {about}", readme=True),
              table("transform against the floor, eager and e3nn", cols, rows, note=about),
              table("peak memory", mem_cols, mem_rows, note=mem_note)]
    if files:
        tables.append(table("files", file_cols, files, note=file_note))
    if args.json:
        write_json(args.json, {"name": "splats", "title": __doc__.splitlines()[0],
                               "run": run_info(args.quick), "notes": notes, "tables": tables})
        print(f"json: {args.json}")


if __name__ == "__main__":
    main()
