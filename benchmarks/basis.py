"""How fast is the SH basis, and what does float32 cost in accuracy?

ns per point for N random directions at l_max ∈ {2, 4, 8, 16, 32}, float32, forward and
forward+backward, torch_sh next to sphericart-torch and e3nn (l ≤ 12) measured in the same
run, with the memory floor (allocating and writing an output of the same size) and the
max float32 error of each library against torch_sh's float64 values (checked against the
NumPy oracle in the tests). torch_sh runs its fused C++ kernel where it is built
(torch_sh/_fused.py) and its eager path as "torch_sh eager" (TORCH_SH_NO_EXT=1); the
profiler's op count per call is printed for both.

``--contended`` asks issue 13's question: how much slower does each library get while one,
then two, CPU-bound processes compete for the cores? Each is timed against its own quiet
time (medians of --repeats interleaved runs, wall clock), and torch_sh against sphericart:
forward with a fresh output, with ``out=``, and forward+backward (``y.sum().backward()``).
The busy processes are bounded (they exit by themselves after --busy-timeout seconds)
and killed when a condition ends.

    python benchmarks/basis.py [--n 1000000] [--repeats 5] [--quick] [--threads T]
    python benchmarks/basis.py --contended [--repeats 9] [--threads 2]
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import math
import os
import time

import torch
from _timing import interleaved, markdown_table, measure, op_count, start_busy

from torch_sh import _fused, sh_basis
from torch_sh.conventions import dirs_to_e3nn

LMAXES = [2, 4, 8, 16, 32]


@contextlib.contextmanager
def eager_path():
    """torch_sh's eager path for the duration (the fused kernel switched off)."""
    old = os.environ.get("TORCH_SH_NO_EXT")
    os.environ["TORCH_SH_NO_EXT"] = "1"
    try:
        yield
    finally:
        if old is None:
            del os.environ["TORCH_SH_NO_EXT"]
        else:
            os.environ["TORCH_SH_NO_EXT"] = old


def print_op_counts(lmaxes, n: int):
    rows = []
    d = torch.nn.functional.normalize(torch.randn(n, 3), dim=-1)
    for L in lmaxes:
        fused = op_count(lambda: sh_basis(d, L)) if _fused.available() else float("nan")
        with eager_path():
            eager = op_count(lambda: sh_basis(d, L))
        rows.append([L, n, eager, fused])
    print(markdown_table(["l_max", "N", "ops per call, eager", "ops per call, fused"], rows))


def peers(L: int):
    """Callables ``dirs (N, 3) → (N, K)`` in torch_sh's convention, per available peer."""
    out = {}
    try:
        import sphericart.torch as sct

        sc = sct.SphericalHarmonics(L)  # orthonormal real SH, same (l, m) order; xyz as given
        # Its real SH may differ from ours by a sign per (l, m); max_error aligns signs.
        out["sphericart"] = sc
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


def max_error(fn, d32: torch.Tensor, ref: torch.Tensor) -> float:
    """Max |f32 − f64| over a subset, up to a per-column sign (peers may use CS phase)."""
    with torch.no_grad():
        y = fn(d32).double()
    sign = torch.sign((y * ref).sum(0))
    sign[sign == 0] = 1
    return (y * sign - ref).abs().max().item()


def workloads(L: int, n: int) -> dict:
    """name → (callable, points per call): forward (fresh output, and out= for torch_sh)
    and forward+backward, per library; smaller N where a library is slow (per point)."""
    K = (L + 1) ** 2
    nf, nfb = min(n, 50_000_000 // K), min(250_000, 25_000_000 // K)
    ne = max(2_000, nf // 50)  # eager torch_sh and e3nn: thousands of ops per call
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

    def eager(x):
        with eager_path():
            return sh_basis(x, L)

    ts = (lambda x: sh_basis(x, L)) if _fused.available() else eager
    out = {"torch_sh fwd": (fwd(ts, d), nf),
           "torch_sh fwd out=": (fwd(lambda x: sh_basis(x, L, out=buf), d), nf),
           "torch_sh fwd+bwd": (fwd_bwd(ts, dfb), nfb),
           "torch_sh eager fwd": (fwd(eager, de), ne),
           "torch_sh eager fwd+bwd": (fwd_bwd(eager, de), ne)}
    for name, fn in peers(L).items():
        x, xfb = (d, dfb) if name == "sphericart" else (de, de)
        out[f"{name} fwd"] = (fwd(fn, x), x.shape[0])
        out[f"{name} fwd+bwd"] = (fwd_bwd(fn, xfb), xfb.shape[0])
    return out


def contended(args):
    conditions = [0, 1, 2]
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads "
          f"(OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}), float32, "
          f"{os.cpu_count()} CPUs, medians of {args.repeats} interleaved runs (wall clock); "
          f"load average at start {os.getloadavg()}")
    print(f"fused kernel: {_fused.info() if _fused.available() else 'unavailable (eager)'}")
    lmaxes = args.lmax or LMAXES
    print_op_counts(lmaxes, 100_000)
    print()
    per_pt = {}  # (L, k, name) → ns per point
    for L in lmaxes:
        fns = workloads(L, args.n)
        for k in conditions:
            procs = start_busy(k, args.busy_timeout)
            try:
                time.sleep(0.5 if k else 0.0)
                med = interleaved({name: f for name, (f, _) in fns.items()}, args.repeats)
            finally:
                for p in procs:
                    p.kill()
                for p in procs:
                    p.wait()
            for name, (_, m) in fns.items():
                per_pt[L, k, name] = med[name] * 1e9 / m
            print(f"l_max={L:2d}, {k} busy: " + ", ".join(
                f"{name} {per_pt[L, k, name]:.1f}" for name in fns) + " ns/pt", flush=True)
        gc.collect()
    names = list(dict.fromkeys(key[2] for key in per_pt))  # in workload order
    print()
    print("ns per point (quiet | 1 busy | 2 busy)")
    rows = [[L, name] + [per_pt[L, k, name] for k in conditions]
            for L in lmaxes for name in names if (L, 0, name) in per_pt]
    print(markdown_table(["l_max", "workload", "quiet", "1 busy", "2 busy"], rows))
    print()
    print("slowdown vs the library's own quiet time")
    rows = [[L, name] + [per_pt[L, k, name] / per_pt[L, 0, name] for k in conditions[1:]]
            for L in lmaxes for name in names if (L, 0, name) in per_pt]
    print(markdown_table(["l_max", "workload", "1 busy", "2 busy"], rows))
    if any(key[2] == "sphericart fwd" for key in per_pt):
        print()
        print("torch_sh / sphericart (same N, same condition)")
        rows = []
        for L in lmaxes:
            for ours, theirs in (("torch_sh fwd", "sphericart fwd"),
                                 ("torch_sh fwd out=", "sphericart fwd"),
                                 ("torch_sh fwd+bwd", "sphericart fwd+bwd")):
                rows.append([L, ours] + [per_pt[L, k, ours] / per_pt[L, k, theirs]
                                         for k in conditions])
        print(markdown_table(["l_max", "torch_sh workload", "quiet", "1 busy", "2 busy"], rows))
    print(f"\nload average at end {os.getloadavg()}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--repeats", type=int, default=None, help="default 5 (--contended: 9)")
    ap.add_argument("--quick", action="store_true", help="N = 1e5, l_max ≤ 16, 3 repeats")
    ap.add_argument("--threads", type=int, default=None, help="torch and OpenMP threads")
    ap.add_argument("--contended", action="store_true",
                    help="time each library quiet, then with 1 and 2 busy processes")
    ap.add_argument("--busy-timeout", type=float, default=600.0,
                    help="seconds after which a busy process exits by itself")
    ap.add_argument("--lmax", type=int, nargs="*", help=f"l_max values (default {LMAXES})")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
        os.environ["OMP_NUM_THREADS"] = str(args.threads)  # sphericart's own OpenMP runtime
    if args.contended:
        args.repeats = args.repeats or 9
        return contended(args)
    n, reps, lmaxes = args.n, args.repeats or 5, args.lmax or LMAXES
    if args.quick:
        n, reps, lmaxes = 100_000, 3, [2, 4, 8, 16]
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, float32, N = {n}, "
          f"fused kernel {'on' if _fused.available() else 'unavailable'}")
    print_op_counts(lmaxes, min(n, 100_000))
    rows = []
    for L in lmaxes:
        K = (L + 1) ** 2
        # Fewer points where outputs get big (L = 32: 4.4 GB at 1e6); results are per point.
        N = min(n, max(10_000, int(1.2e9 / (K * 4 * 4))))
        d = torch.nn.functional.normalize(torch.randn(N, 3), dim=-1)
        sub = d[:20_000]
        ref = sh_basis(sub.double(), L)
        buf = torch.empty(N, K)
        t_alloc, _ = measure(lambda: torch.empty(N, K).fill_(1.0), reps)
        t_fill, _ = measure(lambda: buf.fill_(1.0), reps)

        def eager(x):
            with eager_path():
                return sh_basis(x, L)

        libs = {"torch_sh": lambda x: sh_basis(x, L), "torch_sh eager": eager, **peers(L)}
        res = {}
        for name, fn in libs.items():
            with torch.no_grad():
                t_fwd, iqr = measure(lambda: fn(d), reps)

            def fwd_bwd():
                x = d.clone().requires_grad_()
                y = fn(x)
                y.backward(torch.ones_like(y))

            t_fb, _ = measure(fwd_bwd, max(1, reps - 2))
            res[name] = (t_fwd, t_fb)
            gc.collect()
            ns = 1e6 / N
            row = [L, name, t_fwd * ns, iqr * ns, t_fb * ns, t_fwd / t_alloc,
                   max_error(fn, sub, ref) / math.sqrt((2 * L + 1) / (4 * math.pi))]
            rows.append(row)
        with torch.no_grad():
            t_out, _ = measure(lambda: sh_basis(d, L, out=buf), reps)
        rows.append([L, "torch_sh out=", t_out * 1e6 / N, 0.0, float("nan"), t_out / t_alloc,
                     float("nan")])
        rows.append([L, "floor: alloc+fill", t_alloc * 1e6 / N, 0.0, float("nan"), 1.0,
                     float("nan")])
        rows.append([L, "floor: fill prealloc", t_fill * 1e6 / N, 0.0, float("nan"),
                     t_fill / t_alloc, float("nan")])
        if "sphericart" in res:
            a, b = res["torch_sh"], res["sphericart"]
            print(f"l_max={L:2d}: torch_sh/sphericart forward {a[0] / b[0]:.2f}x, "
                  f"fwd+bwd {a[1] / b[1]:.2f}x" + (f"; torch_sh/e3nn forward "
                                                   f"{a[0] / res['e3nn'][0]:.2f}x"
                                                   if "e3nn" in res else ""))
        gc.collect()
    print()
    print(markdown_table(["l_max", "library", "fwd ns/pt", "IQR", "fwd+bwd ns/pt",
                          "fwd / floor", "f32 err (rel. band)"], rows))


if __name__ == "__main__":
    main()
