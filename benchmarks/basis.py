"""How fast is the SH basis, and what does float32 cost in accuracy?

ns per point for N random directions at l_max ∈ {2, 4, 8, 16, 32}, float32, forward and
forward+backward (``y.sum().backward()``), torch_sh next to sphericart-torch and e3nn
(l ≤ 12), all interleaved round-robin in one run (``_timing.interleaved``, medians of
--repeats), with the memory floor (allocating and writing an output of the same size) and
the max float32 error of each library against torch_sh's float64 values (checked against
the NumPy oracle in the tests). torch_sh runs its fused C++ kernel where it is built
(torch_sh/_fused.py) and its eager path as "eager" (TORCH_SH_NO_EXT=1); the profiler's op
count per call is given for both, and the extension's first-build time.

``--contended`` asks issue 13's question: how much slower does each library get while one,
then two, CPU-bound processes compete for the cores (``_timing.contended``)? Each is timed
against its own quiet time, and torch_sh against sphericart in the same condition. The busy
processes are bounded (they exit by themselves after --busy-timeout seconds) and killed
when a condition ends. Issue 13's targets are printed as ratios from this one run, next to
the target, met, missed or not measured (sphericart not installed; the contention rows
only with --contended).

    python benchmarks/basis.py [--n 1000000] [--repeats 9] [--quick] [--threads T]
                               [--contended] [--json PATH]
"""

from __future__ import annotations

import argparse
import gc
import math
import os

import torch
from _timing import (
    build_time,
    contended,
    eager_path,
    markdown_table,
    op_count,
    recorded,
    run_info,
    table,
)
from _timing import verdict as _verdict

from torch_sh import _fused, sh_basis
from torch_sh.conventions import dirs_to_e3nn

LMAXES = [2, 4, 8, 16, 32]
#: issue 13's targets: (key, what, target ratio); the key names a row of ``ratios``
TARGETS = [("fwd", "fwd, fresh output / sphericart", 1.5),
           ("out", "fwd with out= / sphericart", 1.0),
           ("fb", "fwd+bwd / sphericart", 0.5),
           ("busy1", "fwd, 1 busy process / its quiet time", 1.5),
           ("busy2", "fwd, 2 busy processes / its quiet time", 2.0)]


def eager(x, L):
    with eager_path():
        return sh_basis(x, L)


def peers(L: int) -> dict:
    """Callables ``dirs (N, 3) → (N, K)`` in torch_sh's convention, per available peer."""
    out = {}
    try:
        import sphericart.torch as sct

        # orthonormal real SH, same (l, m) order, xyz as given; signs may differ per (l, m)
        out["sphericart"] = sct.SphericalHarmonics(L)
    except ImportError as e:  # pragma: no cover - bench extra
        print("sphericart-torch unavailable:", e)
    if L <= 12:
        try:
            from e3nn import o3

            ls = list(range(L + 1))
            out["e3nn"] = lambda d: o3.spherical_harmonics(ls, dirs_to_e3nn(d), normalize=True,
                                                           normalization="integral")
        except ImportError as e:  # pragma: no cover
            print("e3nn unavailable:", e)
    return out


def sizes(L: int, n: int) -> tuple[int, int, int]:
    """Points per call: forward (outputs ≤ 400 MB), forward+backward, and the slow
    libraries (eager torch_sh, e3nn: thousands of ops per call)."""
    K = (L + 1) ** 2
    nf, nfb = min(n, 100_000_000 // K), min(n // 4, 25_000_000 // K)
    return nf, nfb, max(2_000, nf // 50)


def workloads(L: int, n: int) -> dict:
    """name → (callable, points per call): the floor (fresh output, allocated and written),
    forward (fresh output; out= for torch_sh) and forward+backward, per library."""
    K = (L + 1) ** 2
    nf, nfb, ne = sizes(L, n)
    d, dfb, de = (torch.nn.functional.normalize(torch.randn(m, 3), dim=-1) for m in (nf, nfb, ne))
    buf = torch.empty(nf, K)

    def fwd(fn, x):
        def run():
            with torch.no_grad():
                fn(x)
        return run

    def fwd_bwd(fn, x):
        def run():
            xg = x.clone().requires_grad_()
            fn(xg).sum().backward()
        return run

    ts = (lambda x: sh_basis(x, L)) if _fused.available() else (lambda x: eager(x, L))
    out = {"floor": (lambda: torch.empty(nf, K).fill_(1.0), nf),
           "torch_sh fwd": (fwd(ts, d), nf),
           "torch_sh fwd out=": (fwd(lambda x: sh_basis(x, L, out=buf), d), nf),
           "eager fwd": (fwd(lambda x: eager(x, L), de), ne),
           "torch_sh fwd+bwd": (fwd_bwd(ts, dfb), nfb),
           "eager fwd+bwd": (fwd_bwd(lambda x: eager(x, L), de), ne)}
    for name, fn in peers(L).items():
        x, xfb = (d, dfb) if name == "sphericart" else (de, de)
        out[f"{name} fwd"] = (fwd(fn, x), x.shape[0])
        out[f"{name} fwd+bwd"] = (fwd_bwd(fn, xfb), xfb.shape[0])
    return out


def max_error(fn, d32: torch.Tensor, ref: torch.Tensor) -> float:
    """Max |f32 − f64| over a subset, up to a per-column sign (peers may use CS phase)."""
    with torch.no_grad():
        y = fn(d32).double()
    sign = torch.sign((y * ref).sum(0))
    sign[sign == 0] = 1
    return (y * sign - ref).abs().max().item()


def errors(L: int) -> dict:
    """float32 max error per library, relative to the band's scale √((2l+1)/4π)."""
    sub = torch.nn.functional.normalize(torch.randn(20_000, 3), dim=-1)
    ref = sh_basis(sub.double(), L)
    libs = {"torch_sh": lambda x: sh_basis(x, L), "eager": lambda x: eager(x, L), **peers(L)}
    scale = math.sqrt((2 * L + 1) / (4 * math.pi))
    return {name: max_error(fn, sub, ref) / scale for name, fn in libs.items()}


def op_counts(lmaxes, n: int) -> list:
    """[l_max, N, eager ops, fused ops] per call of the forward (profiler events)."""
    rows = []
    for L in lmaxes:
        N = sizes(L, n)[0]
        d = torch.nn.functional.normalize(torch.randn(N, 3), dim=-1)
        fused = op_count(lambda: sh_basis(d, L)) if _fused.available() else float("nan")
        rows.append([L, N, op_count(lambda: eager(d, L)), fused])
        gc.collect()
    return rows


def fmt_err(v: float):
    return v if math.isfinite(v) else "NaN"


def verdict(vals: dict, target: float) -> str:
    """"met" if every measured ratio is ≤ the target, else where it is missed; "not
    measured" where a ratio is NaN (sphericart not installed)."""
    return _verdict({f"l_max {L}": v for L, v in vals.items()}, target)


def run(args, result: dict) -> None:
    """The benchmark; its tables and notes are also collected into ``result``."""
    conditions = (0, 1, 2) if args.contended else (0,)
    lmaxes = args.lmax or LMAXES
    load0 = os.getloadavg()
    head = (f"torch {torch.__version__}, {torch.get_num_threads()} threads (OMP_NUM_THREADS="
            f"{os.environ.get('OMP_NUM_THREADS')}), float32, {os.cpu_count()} CPUs, medians of "
            f"{args.repeats} interleaved runs (wall clock); load average at start "
            f"{load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}")
    print(head, flush=True)
    info = _fused.info() if _fused.available() else {}
    build = info.get("build_seconds", float("nan"))
    print(f"fused kernel: {info or 'unavailable (eager)'}")
    result["notes"] += [head, f"fused kernel: {'unavailable' if not info else build_time(info)}"
                        + (f", loaded in {info['load_seconds'] * 1e3:.1f} ms"
                           if "load_seconds" in info else "")]
    result["data"]["build_seconds"] = build

    ops = op_counts(lmaxes, args.n)
    t_ops = table("sh_basis forward: torch ops per call (profiler events)",
                  ["l_max", "N", "eager", "fused"], ops)
    print(markdown_table(t_ops["columns"], ops), flush=True)

    per_pt, errs = {}, {}  # (L, k, name) → ns per point; L → {lib: error}
    for L in lmaxes:
        fns = workloads(L, args.n)
        med = contended({name: f for name, (f, _) in fns.items()}, args.repeats, conditions,
                        args.busy_timeout)
        for (k, name), t in med.items():
            per_pt[L, k, name] = t * 1e9 / fns[name][1]
        for k in conditions:
            print(f"l_max={L:2d}, {k} busy: " + ", ".join(
                f"{name} {per_pt[L, k, name]:.1f}" for name in fns) + " ns/pt", flush=True)
        del fns
        gc.collect()
        errs[L] = errors(L)
    result["data"]["ns_per_point"] = [[L, k, name, v] for (L, k, name), v in per_pt.items()]

    def q(L, name, k=0):
        return per_pt.get((L, k, name), float("nan"))

    cols = ["l_max", "torch_sh fwd", "with out=", "eager fwd", "sphericart fwd", "e3nn fwd",
            "floor", "torch_sh fwd+bwd", "eager fwd+bwd", "sphericart fwd+bwd",
            "e3nn fwd+bwd"]
    rows = [[L] + [q(L, n) for n in ("torch_sh fwd", "torch_sh fwd out=", "eager fwd",
                                     "sphericart fwd", "e3nn fwd", "floor", "torch_sh fwd+bwd",
                                     "eager fwd+bwd", "sphericart fwd+bwd", "e3nn fwd+bwd")]
            for L in lmaxes]
    ns = {L: sizes(L, args.n) for L in lmaxes}
    sz = "; ".join(f"l_max {L}: {a}, {b}, {c}" for L, (a, b, c) in ns.items())
    t_ns = table(f"sh_basis, ns per point, float32, {torch.get_num_threads()} threads (fwd "
                 "under no_grad; fwd+bwd: y.sum().backward(); floor: a fresh output allocated "
                 "and filled; eager: TORCH_SH_NO_EXT=1)", cols, rows,
                 note=f"points per call (fwd, fwd+bwd, eager and e3nn): {sz}", readme=True)
    print("\nns per point\n" + markdown_table(cols, rows))
    ecols = ["l_max", "torch_sh", "eager", "sphericart", "e3nn"]
    erows = [[L] + [fmt_err(errs[L].get(n, float("nan"))) for n in ecols[1:]] for L in lmaxes]
    t_err = table("sh_basis float32 max error vs torch_sh float64, relative to the band's "
                  "scale √((2l+1)/4π) (20,000 random directions)", ecols, erows, readme=True)
    print("\nfloat32 error\n" + markdown_table(ecols, erows))
    result["tables"] += [t_ns, t_err, t_ops]

    ratios = {"fwd": {L: q(L, "torch_sh fwd") / q(L, "sphericart fwd") for L in lmaxes},
              "out": {L: q(L, "torch_sh fwd out=") / q(L, "sphericart fwd") for L in lmaxes},
              "fb": {L: q(L, "torch_sh fwd+bwd") / q(L, "sphericart fwd+bwd") for L in lmaxes}}
    if args.contended:
        crows, srows, rrows = [], [], []
        for L in lmaxes:
            for name in ("torch_sh fwd", "torch_sh fwd out=", "torch_sh fwd+bwd",
                         "sphericart fwd", "sphericart fwd+bwd", "e3nn fwd", "eager fwd"):
                if (L, 0, name) in per_pt:
                    crows.append([L, name] + [q(L, name, k) for k in conditions])
                    srows.append([L, name] + [q(L, name, k) / q(L, name) for k in (1, 2)])
            for ours, theirs in (("torch_sh fwd", "sphericart fwd"),
                                 ("torch_sh fwd out=", "sphericart fwd"),
                                 ("torch_sh fwd+bwd", "sphericart fwd+bwd")):
                rrows.append([L, f"{ours} / {theirs}"]
                             + [q(L, ours, k) / q(L, theirs, k) for k in conditions])
        for k in (1, 2):
            ratios[f"busy{k}"] = {L: q(L, "torch_sh fwd", k) / q(L, "torch_sh fwd")
                                  for L in lmaxes}
            ratios[f"sph busy{k}"] = {L: q(L, "sphericart fwd", k) / q(L, "sphericart fwd")
                                      for L in lmaxes}
        for title, c, r in (
                ("contended: ns per point with 0, 1, 2 busy processes",
                 ["l_max", "workload", "quiet", "1 busy", "2 busy"], crows),
                ("contended: slowdown vs the library's own quiet time",
                 ["l_max", "workload", "1 busy", "2 busy"], srows),
                ("contended: torch_sh / sphericart in the same condition",
                 ["l_max", "ratio", "quiet", "1 busy", "2 busy"], rrows)):
            result["tables"].append(table(title, c, r))
            print(f"\n{title}\n" + markdown_table(c, r))

    tcols = ["issue 13 target"] + [f"l_max {L}" for L in lmaxes] + ["target", "met"]
    trows = []
    for key, what, target in TARGETS:
        if key in ratios:
            trows.append([what] + [ratios[key][L] for L in lmaxes]
                         + [f"≤ {target:g}", verdict(ratios[key], target)])
            if key.startswith("busy"):
                trows.append([what.replace("fwd", "sphericart fwd")]
                             + [ratios["sph " + key][L] for L in lmaxes] + ["—", "—"])
    n8 = ns.get(8, sizes(8, args.n))
    t_tg = table(f"sh_basis, issue 13's targets as ratios of this run (fwd: N = {n8[0]} at "
                 f"l_max 8; fwd+bwd: N = {n8[1]} at l_max 8; fused kernel {build_time(info)})",
                 tcols, trows, readme=True)
    result["tables"].insert(0, t_tg)
    print("\nissue 13's targets\n" + markdown_table(tcols, trows))
    load1 = os.getloadavg()
    end = f"load average at end {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}"
    result["notes"].append(end)
    print(f"\n{end}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--repeats", type=int, default=9, help="medians of this many calls")
    ap.add_argument("--quick", action="store_true", help="N = 1e5, l_max ≤ 8")
    ap.add_argument("--threads", type=int, default=None, help="torch and OpenMP threads")
    ap.add_argument("--contended", action="store_true",
                    help="time each library quiet, then with 1 and 2 busy processes")
    ap.add_argument("--busy-timeout", type=float, default=600.0,
                    help="seconds after which a busy process exits by itself")
    ap.add_argument("--lmax", type=int, nargs="*", help=f"l_max values (default {LMAXES})")
    ap.add_argument("--json", default=None, help="write the tables as JSON (default: "
                    "$TORCH_SH_BENCH_JSON/basis.json when that is set)")
    args = ap.parse_args()
    if args.repeats < 1:
        ap.error(f"--repeats must be ≥ 1, got {args.repeats}")
    if args.threads:
        torch.set_num_threads(args.threads)
        os.environ["OMP_NUM_THREADS"] = str(args.threads)  # sphericart's own OpenMP runtime
    if args.quick:
        args.n, args.lmax = 100_000, args.lmax or [2, 4, 8]
    torch.manual_seed(0)
    result = {"name": "basis", "title": __doc__.splitlines()[0], "run": run_info(args.quick),
              "notes": [], "tables": [], "data": {}}
    with recorded(__file__, args.json, result):
        run(args, result)


if __name__ == "__main__":
    main()
