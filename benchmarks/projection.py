"""What accuracy costs in time: SH projection of the real environment maps.

For each map in ``$TORCH_SH_ENVMAPS`` (default ``data/envmaps/``): coefficient error
(relative L2, ``|c − c_ref| / |c_ref|`` over bands ≤ l_max) against a float64 projection at
full resolution, and the median time, for l_max ∈ {2, 4, 8, 16}, input resolutions from
full down to 32 × 64 (downsampled with kornia's area interpolation, i.e. exact box
averaging in image space), float32 and float64; then quadrature vs least squares on
random samples (10³ … 10⁶, values read from the nearest full-resolution pixel); then
torch-harmonics' ``RealSHT`` against ``project_latlong`` side by side.

Last, the peak memory of ``project_latlong`` on a 2048 × 4096 map at l_max 16 (the RSS
growth of a child process; 1024 × 2048 with ``--quick``).

Run ``python benchmarks/projection.py`` (≈ 3 minutes on 2 cores) or with ``--quick``.
Prints markdown tables and writes them, the error-vs-time plots (one curve per l_max and
dtype over the resolutions of each layout's first map) and the measured points as JSON
(``--json``, else ``$TORCH_SH_BENCH_JSON/projection.json``, else
``benchmarks/out/projection.json``); ``benchmarks/out/projection.png`` is drawn from that
JSON by ``python benchmarks/report.py FOLDER --figure projection PNG``, as
``docs/projection.png`` is.
Timings: medians (and IQR) over repeats; ratios measured side by side.
"""

from __future__ import annotations

import argparse
import math
import os
import subprocess
import sys
import time
import types
import warnings
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import (  # noqa: E402
    ENVMAPS,
    json_path,
    markdown_table,
    measure,
    run_info,
    table,
    write_json,
)

from torch_sh.io import load_envmap  # noqa: E402
from torch_sh.projection import (  # noqa: E402
    Projector,
    project_angular,
    project_latlong,
    project_samples,
    render_latlong,
)

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "benchmarks" / "out"
L_ALL = (2, 4, 8, 16)


# ----------------------------------------------------------------------------- torch-harmonics
def import_torch_harmonics():
    """Import torch-harmonics' RealSHT, or return (None, reason).

    torch-harmonics 0.9.1's compiled extensions (attention/_C, disco/_C) were built for
    another torch and fail to load against torch 2.13 (undefined symbol), which breaks
    ``import torch_harmonics`` as a whole. RealSHT itself is pure torch (rfft + einsum),
    so, only inside this benchmark, the two subpackages that need the extensions are
    replaced by empty stand-ins in ``sys.modules`` before the import. Nothing else of
    torch-harmonics is used here.
    """
    try:
        import torch_harmonics
        return torch_harmonics.RealSHT, None
    except Exception as e:  # noqa: BLE001 - any import failure means "try the stub"
        first = f"{type(e).__name__}: {str(e)[:120]}"
    for name in [m for m in sys.modules if m.startswith("torch_harmonics")]:
        del sys.modules[name]
    stubs = {"torch_harmonics.attention": ("AttentionS2", "NeighborhoodAttentionS2"),
             "torch_harmonics.disco": ("DiscreteContinuousConvS2",
                                       "DiscreteContinuousConvTransposeS2")}
    for name, attrs in stubs.items():
        mod = types.ModuleType(name)
        for a in attrs:
            setattr(mod, a, None)
        sys.modules[name] = mod
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            import torch_harmonics
        return torch_harmonics.RealSHT, None
    except Exception as e:  # noqa: BLE001
        return None, f"{first}; with stubs: {type(e).__name__}: {str(e)[:120]}"


def th_to_torch_sh(a: torch.Tensor, W: int) -> torch.Tensor:
    """RealSHT output ``(*, L+1, M+1)`` complex → torch_sh real coefficients ``(*, K)``.

    RealSHT(norm="ortho", csphase=True) gives ``a_lm = ∫ f conj(Y_l^m)`` for m ≥ 0 with
    orthonormal complex ``Y_l^m = (−1)^m N_lm P_l^m(cos θ) e^{imφ}``. With torch_sh's real
    basis (no CS phase): ``c_l0 = Re a_l0``, ``c_lm = √2 (−1)^m Re a_lm``,
    ``c_l,−m = −√2 (−1)^m Im a_lm`` (m > 0). RealSHT's longitudes are ``φ'_j = 2πj/W``
    while the library's pixel j sits at ``2π(j+½)/W``: its coefficients are those of f
    turned by ``δ = π/W``, so ``a_lm`` is first multiplied by ``e^{−imδ}``. Its rows are
    Clenshaw–Curtis nodes ``θ_i = πi/(H−1)`` (poles included), not pixel centres: that
    part cannot be undone and is an O(1/H) difference on pixel maps.
    """
    L = a.shape[-2] - 1
    m = torch.arange(a.shape[-1], dtype=torch.float64)
    a = a.to(torch.complex128) * torch.exp(-1j * m * math.pi / W)
    out = torch.zeros(*a.shape[:-2], (L + 1) ** 2, dtype=torch.float64)
    for l in range(L + 1):
        out[..., l * l + l] = a[..., l, 0].real
        for mm in range(1, l + 1):
            s = math.sqrt(2) * (-1) ** mm
            out[..., l * l + l + mm] = s * a[..., l, mm].real
            out[..., l * l + l - mm] = -s * a[..., l, mm].imag
    return out


# ----------------------------------------------------------------------------- helpers
def rel_err(c, ref):
    K = c.shape[-1]
    r = ref[..., :K]
    return float((c.double() - r).norm() / r.norm())


def resize(img, size):
    from kornia.geometry.transform import resize as kresize
    return kresize(img, size, interpolation="area")


def load_maps(quick):
    files = sorted(p for p in ENVMAPS.glob("*") if p.suffix in (".hdr", ".exr"))
    if quick:
        files = [f for f in files if f.name in ("grace_latlong.exr", "grace_probe.hdr")]
    maps = []
    for f in files:
        env, layout = load_envmap(f, layout="angular" if "probe" in f.name else None)
        maps.append((f.name, layout, env))
    return maps


def project(env, layout, L):
    return project_latlong(env, L) if layout == "latlong" else project_angular(env, L)


def sizes_for(layout, env, quick):
    H = env.shape[-2]
    if layout == "latlong":
        hs = [H] + [h for h in (256, 128, 64, 32) if h < H]
        hs = [hs[0], 128, 32] if quick else hs
        return [(h, 2 * h) for h in hs]
    ss = [H] + [s for s in (256, 64, 32) if s < H]
    ss = [ss[0], 128, 32] if quick else ss
    return [(s, s) for s in ss]


# ----------------------------------------------------------------------------- sections
def resolution_sweep(maps, quick, rows, points):
    Ls = (2, 8) if quick else L_ALL
    refs = {}
    for name, layout, env in maps:
        ref = project(env.double(), layout, 16)
        refs[name] = ref
        for hw in sizes_for(layout, env, quick):
            img = env if hw == tuple(env.shape[-2:]) else resize(env[None], hw)[0]
            for dtype in (torch.float32, torch.float64):
                x = img.to(dtype).contiguous()
                for L in Ls:
                    if layout == "latlong":
                        mod = Projector("latlong", L, hw)
                    else:
                        mod = Projector("angular", L, hw[0])
                    def fn(m=mod, x=x):
                        return m(x)

                    t0 = time.perf_counter()
                    c = fn()
                    once = (time.perf_counter() - t0) * 1e3
                    if once > 300:  # slow (blocked path): the single run is the timing
                        med, iqr = once, 0.0
                    else:
                        med, iqr = measure(fn, repeats=3 if once > 30 else 9, warmup=1)
                    e = rel_err(c, ref)
                    rows.append([name, layout, f"{hw[0]}x{hw[1]}", str(dtype)[6:], L, e,
                                 med, iqr])
                    points.append((name, layout, hw[0], dtype, L, e, med))
    return refs


def samples_sweep(maps, refs, quick, rows):
    name, layout, env = next(m for m in maps if m[1] == "latlong")
    ref = refs[name]
    H, W = env.shape[-2:]
    Ns = (1000, 10_000) if quick else (1000, 10_000, 100_000, 1_000_000)
    Ls = (2, 8) if quick else L_ALL
    g = torch.Generator().manual_seed(0)
    with warnings.catch_warnings():  # one-time LAPACK/threads start-up outside the timings
        warnings.simplefilter("ignore")
        project_samples(torch.randn(400, 3), torch.rand(400, 1), 16, method="lstsq")
    for N in Ns:
        d = torch.nn.functional.normalize(torch.randn(N, 3, generator=g), dim=-1)
        theta = torch.acos(d[:, 2].clamp(-1, 1))
        phi = torch.remainder(torch.atan2(d[:, 1], d[:, 0]), 2 * math.pi)
        i = (theta / math.pi * H).long().clamp(max=H - 1)
        j = (phi / (2 * math.pi) * W).long().clamp(max=W - 1)
        v = env[:, i, j].T.contiguous()                              # (N, 3)
        for L in Ls:
            for method in ("quadrature", "lstsq"):
                K = (L + 1) ** 2
                if N * K * (K if method == "lstsq" else 30) > 1e9:
                    why = "N·K²" if method == "lstsq" else "N·K"
                    rows.append([name, N, L, method, f"skipped (cost {why})", "", ""])
                    continue
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    try:
                        def fn(d=d, v=v, L=L, me=method):
                            return project_samples(d, v, L, method=me)

                        t0 = time.perf_counter()
                        c = fn()
                        once = (time.perf_counter() - t0) * 1e3
                        med, iqr = ((once, 0.0) if once > 300 else
                                    measure(fn, repeats=3, warmup=0))
                        rows.append([name, N, L, method, rel_err(c, ref), med, iqr])
                    except ValueError as e:
                        rows.append([name, N, L, method, f"error: {str(e)[:60]}", "", ""])


def torch_harmonics_section(maps, refs, quick, rows, th_points):
    """Rows of RealSHT against ``project_latlong`` on grace_latlong.exr (appended to
    ``rows``, ``th_points``); returns ``"NAME HxW"``, or None without torch-harmonics."""
    RealSHT, reason = import_torch_harmonics()
    if RealSHT is None:
        print(f"torch-harmonics unavailable: {reason}")
        return None
    name, _, env = next(m for m in maps if m[0] == "grace_latlong.exr")
    H, W = env.shape[-2:]
    x = env.float().contiguous()
    # conversion check: a band-limited function sampled on RealSHT's own grid is exact
    g = torch.Generator().manual_seed(1)
    c_true = torch.randn(1, 25, generator=g, dtype=torch.float64)
    sht = RealSHT(H, W, lmax=5, mmax=5, grid="equiangular", norm="ortho", csphase=True)
    theta = math.pi * torch.arange(H, dtype=torch.float64) / (H - 1)
    phi = 2 * math.pi * torch.arange(W, dtype=torch.float64) / W + math.pi / W
    st = torch.sin(theta)[:, None]
    d = torch.stack(torch.broadcast_tensors(st * torch.cos(phi), st * torch.sin(phi),
                                            torch.cos(theta)[:, None]), -1)
    from torch_sh.basis import sh_basis
    f = (sh_basis(d, 4) @ c_true[0])[None]
    conv_err = float((th_to_torch_sh(sht(f), W)[:, :25] - c_true).abs().max())
    ours_bl = float((project_latlong(render_latlong(c_true, H, W), 4) - c_true).abs().max())
    print(f"\nRealSHT conversion check (band-4 function on its own grid): max |Δc| = "
          f"{conv_err:.2e}; project_latlong on pixel centres at {H}x{W}: {ours_bl:.2e}")
    reps = 9 if quick else 25
    for L in ((2, 8) if quick else L_ALL):
        sht = RealSHT(H, W, lmax=L + 1, mmax=L + 1, grid="equiangular", norm="ortho")
        mod = Projector("latlong", L, (H, W))
        for _ in range(3):
            sht(x), mod(x)
        t_th, t_us = [], []
        for _ in range(3):  # interleave the two, medians of medians
            t_th.append(measure(lambda s=sht: s(x), repeats=reps, warmup=1)[0])
            t_us.append(measure(lambda m=mod: m(x), repeats=reps, warmup=1)[0])
        t_th, t_us = sorted(t_th)[1], sorted(t_us)[1]
        c_th = th_to_torch_sh(sht(x), W).float()
        c_us = mod(x)
        ref = refs[name]
        agree = rel_err(c_th, c_us.double())
        rows.append([L, t_th, t_us, t_us / t_th, rel_err(c_th, ref), rel_err(c_us, ref), agree])
        th_points.append((L, rel_err(c_th, ref), t_th))
    return f"{name} {H}x{W}"


def peak_memory(quick: bool, L: int = 16) -> list:
    """``[H x W, l_max, peak RSS growth MiB, what an (H·W × K) float32 table would take
    MiB]`` of ``project_latlong`` on a random ``(3, H, W)`` float32 map in a child process:
    its peak resident size during the call (``VmHWM``, reset just before it; the
    ``ru_maxrss`` of a child keeps its parent's size at ``exec``) less the resident size
    before it (a map of half the rows projected first, so that start-up and extension
    loading are not counted; Linux)."""
    H = 1024 if quick else 2048
    code = ("import torch\n"
            "from torch_sh.projection import project_latlong\n"
            "def kib(key):\n"
            "    return next(int(x.split()[1]) for x in open('/proc/self/status')\n"
            "                if x.startswith(key))\n"
            f"env = torch.rand(3, {H}, {2 * H})\n"
            f"project_latlong(env[:, :{H // 2}, :{H}].contiguous(), {L})\n"
            "with open('/proc/self/clear_refs', 'w') as f:\n"
            "    f.write('5')\n"  # the peak (VmHWM) starts again from the RSS now
            "now = kib('VmRSS:')\n"
            f"c = project_latlong(env, {L})\n"
            "assert torch.isfinite(c).all()\n"
            "print(max(0, kib('VmHWM:') - now) / 1024)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    return [[f"{H}x{2 * H}", L, round(float(out.stdout.strip())),
             round(4 * H * 2 * H * (L + 1) ** 2 / 2**20)]]


def angular_vs_latlong(quick: bool, repeats: int = 9) -> list:
    """Issue 13: ``project_angular`` of an S×S probe vs ``project_latlong`` of a lat-long
    map of about the same pixel count (H = S/√2, W = 2H), float32, 3 channels; and the
    angular projection without its D4-folded cache (the blocked path it took before),
    interleaved in each repeat. Rows: S, l_max, H×W, ms (folded, blocked, lat-long),
    folded / lat-long, blocked / lat-long, max |folded − blocked| / max |c|."""
    from torch_sh import projection as P

    rows = []
    S = 500 if quick else 1000
    H = round(S / math.sqrt(2))
    g = torch.Generator().manual_seed(0)
    ang, ll = torch.rand(3, S, S, generator=g), torch.rand(3, H, 2 * H, generator=g)
    for L in (2, 8):
        def blocked(L=L, x=ang):  # the per-call blocks of ω Y rows (the path before)
            out = P._pixels_apply(x.reshape(-1, S * S), "angular", S, L, None)
            return out.to(x.dtype).reshape(*x.shape[:-2], -1)
        fns = {"folded": lambda L=L: project_angular(ang, L), "blocked": blocked,
               "latlong": lambda L=L: project_latlong(ll, L)}
        for f in fns.values():
            f()
        ts = {k: [] for k in fns}
        for _ in range(repeats):
            for k, f in fns.items():
                t = time.perf_counter()
                f()
                ts[k].append((time.perf_counter() - t) * 1e3)
        med = {k: sorted(v)[len(v) // 2] for k, v in ts.items()}
        a64 = ang.double()
        ref, blocked_ref = project_angular(a64, L), blocked(L, a64)
        err = float((ref - blocked_ref).abs().max() / blocked_ref.abs().max())
        rows.append([S, L, f"{H}x{2 * H}", med["folded"], med["blocked"], med["latlong"],
                     med["folded"] / med["latlong"], med["blocked"] / med["latlong"], err])
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer maps, sizes and l_max")
    ap.add_argument("--ratio-only", action="store_true",
                    help="only the angular vs lat-long ratio table")
    ap.add_argument("--json", default=None, help="the JSON to write (default: "
                    "$TORCH_SH_BENCH_JSON/projection.json when that is set, else "
                    "benchmarks/out/projection.json)")
    args = ap.parse_args(argv)
    jpath = json_path(__file__, args.json) or OUT / "projection.json"
    result = {"name": "projection", "title": __doc__.splitlines()[0],
              "run": run_info(args.quick), "notes": [], "tables": [], "plots": []}
    ratio_cols = ["S", "l_max", "lat-long H x W", "angular ms", "angular blocked ms",
                  "lat-long ms", "angular / lat-long", "blocked / lat-long",
                  "max |folded − blocked| / max |c| (float64)"]
    ratio_title = (f"project_angular (S x S, D4-folded cached table; blocked: without it) vs "
                   f"project_latlong of equal pixel count, float32, 3 channels, "
                   f"{torch.get_num_threads()} threads, medians of 9, interleaved; load "
                   f"average {os.getloadavg()[0]:.2f}")
    ratio_rows = angular_vs_latlong(args.quick)
    print(f"\n## {ratio_title}\n")
    print(markdown_table(ratio_cols, ratio_rows))
    result["tables"].append(table(ratio_title, ratio_cols, ratio_rows))
    if args.ratio_only:
        write_json(jpath, result)
        return
    if not ENVMAPS.is_dir():
        print(f"no environment maps at {ENVMAPS}; set TORCH_SH_ENVMAPS")
        result["notes"].append(f"no environment maps at {ENVMAPS}: nothing measured")
        write_json(jpath, result)
        return
    torch.manual_seed(0)
    t0 = time.perf_counter()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, maps: {ENVMAPS}")
    maps = load_maps(args.quick)
    rows, points = [], []
    refs = resolution_sweep(maps, args.quick, rows, points)
    print("\n## Resolution sweep (error vs float64 full resolution; Projector tables built "
          "outside the timing)\n")
    print(markdown_table(["map", "layout", "H x W", "dtype", "l_max", "rel. error",
                          "median ms", "IQR ms"], rows))
    srows = []
    samples_sweep(maps, refs, args.quick, srows)
    print("\n## Random samples (uniform directions, nearest-pixel values): quadrature "
          "(weights 4π/N) vs least squares\n")
    print(markdown_table(["map", "N", "l_max", "method", "rel. error", "median ms", "IQR ms"],
                         srows))
    trows, th_points = [], []
    th_map = torch_harmonics_section(maps, refs, args.quick, trows, th_points)
    th_title = (f"torch-harmonics RealSHT (equiangular, float32) vs project_latlong "
                f"(float32), {th_map}, {torch.get_num_threads()} thread(s), same run, "
                "interleaved; rel. err: coefficient error against the float64 projection")
    th_cols = ["l_max", "RealSHT ms", "ours ms", "ours / RealSHT", "RealSHT rel. err",
               "ours rel. err", "rel. difference between them"]
    if trows:
        print(f"\n## {th_title}\n")
        print(markdown_table(th_cols, trows))
    mem_cols = ["H x W", "l_max", "peak RSS above the map MiB",
                "an (H·W × K) float32 table would take MiB"]
    mem_title = ("Peak memory of project_latlong on a random 3-channel float32 map (RSS growth "
                 "of a child process)")
    mem_rows = peak_memory(args.quick)
    print(f"\n## {mem_title}\n")
    print(markdown_table(mem_cols, mem_rows))
    print(f"total {time.perf_counter() - t0:.0f} s")
    # the maps by count and variable, not by path: a run record names no file outside
    result["notes"] += [f"maps: {len(maps)} from $TORCH_SH_ENVMAPS",
                        f"total {time.perf_counter() - t0:.0f} s"]
    result["tables"] += [
        table("Resolution sweep (error vs float64 full resolution; Projector tables built "
              "outside the timing)", ["map", "layout", "H x W", "dtype", "l_max",
                                      "rel. error", "median ms", "IQR ms"], rows),
        table("Random samples (uniform directions, nearest-pixel values): quadrature "
              "(weights 4π/N) vs least squares", ["map", "N", "l_max", "method",
                                                  "rel. error", "median ms", "IQR ms"],
              srows)]
    if trows:
        result["tables"].append(table(th_title, th_cols, trows, readme=True))
    result["tables"].append(table(mem_title, mem_cols, mem_rows, readme=True))
    result["plots"] = plot_specs(points, th_points)
    result["data"] = {"points": [{"map": m, "layout": lay, "rows": h, "dtype": str(dt)[6:],
                                  "l_max": L, "error": e, "ms": t}
                                 for m, lay, h, dt, L, e, t in points],
                      "torch_harmonics": [{"l_max": L, "error": e, "ms": t}
                                          for L, e, t in th_points]}
    write_json(jpath, result)
    print(f"json: {jpath}")
    from report import figure

    print(f"plot: {figure(jpath.parent, 'projection', OUT / 'projection.png')}")


def plot_specs(points, th_points) -> list:
    """The error-vs-time plots as JSON specs (``_timing.write_json``): per layout, one
    curve per l_max (a colour each) and dtype (float32 solid, float64 dotted) over the
    resolutions of its first map."""
    specs = []
    for layout in ("latlong", "angular"):
        names = sorted({p[0] for p in points if p[1] == layout})
        if not names:
            continue
        series = []
        for L, color in zip(L_ALL, ("C0", "C1", "C2", "C3")):
            for dtype, style in ((torch.float32, "o-"), (torch.float64, "o:")):
                q = sorted((p for p in points if p[0] == names[0] and p[4] == L
                            and p[3] == dtype), key=lambda p: p[2])
                if q:
                    series.append({"label": f"l_max={L} {str(dtype)[6:]}", "style": style,
                                   "color": color,
                                   "x": [p[6] for p in q], "y": [max(p[5], 1e-17) for p in q],
                                   "point_labels": [str(p[2]) for p in q]})
        if layout == "latlong" and th_points:
            series.append({"label": "torch-harmonics RealSHT (full res)", "style": "k*",
                           "x": [t for _, _, t in th_points],
                           "y": [e for _, e, _ in th_points]})
        specs.append({"title": f"{names[0]}: resolution sweep (labels: rows)",
                      "x_label": "time per map [ms] (median)",
                      "y_label": "relative coefficient error", "x_log": True, "y_log": True,
                      "series": series})
    return specs


if __name__ == "__main__":
    main()
