"""Which storage for the prefiltered chain: lat-long rows, a cube map or an octahedral map?

A chain read maps a direction to texel coordinates and blends four texels per level (two
levels per read: trilinear). The lat-long mapping costs two ``atan2`` (the kernel's
float32 polynomial, ``torch_sh/csrc/prefiltered.cpp``'s ``fast_atan2``); a cube map a
face selection and a division; an octahedral map an L1 normalisation and a fold. This
times, in one C++ loop per storage (float32, one thread's CPU time, ``-O3``, 2^20 random
directions, median of 9), the direction → coordinates step alone and the whole bilinear read of one
3-channel level of equal texel count (128×256 lat-long, 6 × 74² cube, 181² octahedral),
next to the same gather from precomputed coordinates (the floor). Cube and octahedral
reads here clamp at face and fold edges; a seamless read (what the chain needs, as the
lat-long read wraps in φ) costs more than timed.

    python benchmarks/chain_storage.py [--quick] [--json out.json]

Writes ``chain_storage.json`` (``--json``, else ``$TORCH_SH_BENCH_JSON``).
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import torch
from _timing import json_path, markdown_table, run_info, table, write_json

SOURCE = r"""
#include <torch/extension.h>
#include <algorithm>
#include <cmath>
#include <ctime>
#include <vector>

static inline double thread_ns() {  // this thread's CPU time: a busy machine's load is not in it
  timespec t;
  clock_gettime(CLOCK_THREAD_CPUTIME_ID, &t);
  return t.tv_sec * 1e9 + t.tv_nsec;
}

FAST_ATAN2_SOURCE  // torch_sh/csrc/prefiltered.cpp's, read from it (fast_atan2 below)

struct UV { int face; float u, v; };

static inline UV latlong(float x, float y, float z, int H, int W) {
  const float rho = std::sqrt(x * x + y * y);
  const float th = fast_atan2(rho, z);
  float ph = fast_atan2(y, x);
  if (ph < 0.0f) ph += 6.28318530718f;
  return {0, ph * (W / 6.28318530718f) - 0.5f, th * (H / 3.14159265359f) - 0.5f};
}

static inline UV cube(float x, float y, float z, int R) {
  const float ax = std::abs(x), ay = std::abs(y), az = std::abs(z);
  int f; float s, t, m;
  if (ax >= ay && ax >= az) { f = x > 0 ? 0 : 1; m = ax; s = x > 0 ? -z : z; t = -y; }
  else if (ay >= az) { f = y > 0 ? 2 : 3; m = ay; s = x; t = y > 0 ? z : -z; }
  else { f = z > 0 ? 4 : 5; m = az; s = z > 0 ? x : -x; t = -y; }
  const float inv = 0.5f / m;
  return {f, (s * inv + 0.5f) * R - 0.5f, (t * inv + 0.5f) * R - 0.5f};
}

static inline UV octa(float x, float y, float z, int S) {
  const float inv = 1.0f / (std::abs(x) + std::abs(y) + std::abs(z));
  float px = x * inv, py = y * inv;
  if (z < 0.0f) {
    const float qx = (1.0f - std::abs(py)) * (px >= 0.0f ? 1.0f : -1.0f);
    const float qy = (1.0f - std::abs(px)) * (py >= 0.0f ? 1.0f : -1.0f);
    px = qx; py = qy;
  }
  return {0, (px * 0.5f + 0.5f) * S - 0.5f, (py * 0.5f + 0.5f) * S - 0.5f};
}

// bilinear read of a (faces, rows, cols, 3) texel-major level; wrap columns (lat-long) or
// clamp (cube, octahedral)
static inline float bilinear(const float* lv, int rows, int cols, UV c, bool wrap) {
  const float fu = std::floor(c.u), fv = std::floor(c.v);
  const float du = c.u - fu, dv = c.v - fv;
  int u0 = int(fu), v0 = int(fv), u1 = u0 + 1, v1 = v0 + 1;
  if (wrap) { u0 = (u0 % cols + cols) % cols; u1 = (u1 % cols + cols) % cols; }
  else { u0 = std::clamp(u0, 0, cols - 1); u1 = std::clamp(u1, 0, cols - 1); }
  v0 = std::clamp(v0, 0, rows - 1); v1 = std::clamp(v1, 0, rows - 1);
  const float* f = lv + int64_t(c.face) * rows * cols * 3;
  float acc = 0.0f;
  for (int k = 0; k < 3; ++k) {
    const float a = f[(v0 * cols + u0) * 3 + k], b = f[(v0 * cols + u1) * 3 + k];
    const float p = f[(v1 * cols + u0) * 3 + k], q = f[(v1 * cols + u1) * 3 + k];
    acc += (1 - dv) * ((1 - du) * a + du * b) + dv * ((1 - du) * p + du * q);
  }
  return acc;
}

// ns per direction: [map only, map + read, read of precomputed coordinates] for one storage
std::vector<double> time_storage(torch::Tensor dirs, torch::Tensor level, int64_t kind,
                                 int64_t rows, int64_t cols, int64_t repeats) {
  const float* d = dirs.data_ptr<float>();
  const float* lv = level.data_ptr<float>();
  const int64_t n = dirs.size(0);
  std::vector<UV> pre(n);
  auto map = [&](int64_t i) {
    const float x = d[3 * i], y = d[3 * i + 1], z = d[3 * i + 2];
    return kind == 0 ? latlong(x, y, z, rows, cols) : kind == 1 ? cube(x, y, z, rows)
                                                               : octa(x, y, z, rows);
  };
  for (int64_t i = 0; i < n; ++i) pre[i] = map(i);
  std::vector<double> t_map, t_read, t_pre;
  volatile float sink = 0.0f;
  for (int64_t r = 0; r < repeats; ++r) {
    const double t0 = thread_ns();
    float acc = 0.0f;
    for (int64_t i = 0; i < n; ++i) { UV c = map(i); acc += c.u + c.v + c.face; }
    const double t1 = thread_ns();
    for (int64_t i = 0; i < n; ++i) acc += bilinear(lv, rows, cols, map(i), kind == 0);
    const double t2 = thread_ns();
    for (int64_t i = 0; i < n; ++i) acc += bilinear(lv, rows, cols, pre[i], kind == 0);
    const double t3 = thread_ns();
    sink = sink + acc;
    t_map.push_back((t1 - t0) / n);
    t_read.push_back((t2 - t1) / n);
    t_pre.push_back((t3 - t2) / n);
  }
  auto med = [](std::vector<double> v) { std::sort(v.begin(), v.end()); return v[v.size() / 2]; };
  return {med(t_map), med(t_read), med(t_pre)};
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) { m.def("time_storage", &time_storage); }
"""

def fast_atan2() -> str:
    """The float32 ``fast_atan2`` of the prefiltered kernel's source, as it is there."""
    src = (Path(__file__).resolve().parents[1] / "torch_sh" / "csrc" /
           "prefiltered.cpp").read_text()
    m = re.search(r"TSH_INLINE float fast_atan2\(float y, float x\) \{.*?\n\}\n", src, re.S)
    if m is None:
        raise RuntimeError("fast_atan2 not found in torch_sh/csrc/prefiltered.cpp")
    return m.group(0).replace("TSH_INLINE", "static inline")


STORAGES = [("lat-long 128×256", 0, 128, 256, 1), ("cube 6×74²", 1, 74, 74, 6),
            ("octahedral 181²", 2, 181, 181, 1)]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", default=None, help="the JSON to write")
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--quick", action="store_true", help="2^18 directions, 3 repeats")
    args = ap.parse_args()
    if args.quick:
        args.repeats = 3
    from torch.utils.cpp_extension import load_inline

    source = SOURCE.replace("FAST_ATAN2_SOURCE", fast_atan2())
    ext = load_inline("torch_sh_chain_storage_bench", source,
                      extra_cflags=["-O3", "-fno-math-errno"])
    g = torch.Generator().manual_seed(0)
    dirs = torch.nn.functional.normalize(torch.randn(1 << (18 if args.quick else 20), 3,
                                                      generator=g), dim=-1)
    rows = []
    for name, kind, r, c, faces in STORAGES:
        level = torch.rand(faces, r, c, 3, generator=g).contiguous()
        t_map, t_read, t_pre = ext.time_storage(dirs.contiguous(), level, kind, r, c,
                                                args.repeats)
        rows.append([name, faces * r * c, t_map, t_read, t_pre])
        print(f"{name:18s} map {t_map:5.2f} ns  map+read {t_read:5.2f} ns  "
              f"read of stored coordinates {t_pre:5.2f} ns", flush=True)
    cols = ["storage", "texels", "map ns", "map + bilinear read ns",
            "read of precomputed coordinates ns"]
    tab = table("Direction → texel, per direction (float32, 1 thread, median of "
                f"{args.repeats})", cols, rows)
    print(markdown_table(cols, rows))
    path = json_path(__file__, args.json)
    if path:
        write_json(path, {"name": "chain_storage", "title": __doc__.splitlines()[0],
                          "run": run_info(args.quick), "notes": [], "tables": [tab]})
        print(f"json: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
