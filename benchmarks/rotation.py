"""How fast are SH rotations, and what does accuracy cost?

1. Time to build the band blocks (``rotation_matrices``) and to rotate shared coefficients
   (``rotate``, C = 3, the shader's case) for batches of 1, 10³ and 10⁶ rotations at
   l_max ∈ {2, 4, 8, 16, 32}, float32 input, next to e3nn's ``Irreps.D_from_matrix``
   (build) and its dense product (apply) measured in the same run; with the memory floor
   (allocating and writing an output of the same size). Cells whose output would not fit
   (10⁶ blocks at l_max = 16 are 26 GB) are skipped; e3nn at 10⁶ is timed on 10⁴
   rotations and scaled linearly (its dense K × K output at 10⁶ does not fit either).
2. Orthogonality error max|D Dᵀ − I| per l in float32 (default float64 recursion, and
   ``compute_dtype=float32``) and float64, next to e3nn, with the time each costs.

3. ``--targets``: issue 13's two rows as ratios from one run, interleaved, medians of ≥ 9,
   at each ``--threads`` setting: blocks of 10³ rotations vs e3nn at every l_max (target
   ≥ 20×), and blocks and ``rotate`` of 10⁶ rotations at l_max 4 vs writing the output (a
   fresh allocation + fill of the same size; target ≤ 2×); with the torch op count per call
   (profiler events, fused and ``TORCH_SH_NO_EXT=1``) and the kernel's build time.
   ``--contended`` adds each library's slowdown with 1 and 2 competing busy processes.

    python benchmarks/rotation.py [--threads 1] [--repeats 5] [--quick]
    python benchmarks/rotation.py --targets [--contended] --threads 2 1
"""

from __future__ import annotations

import argparse
import gc

import torch
from _timing import (
    build_time,
    contended,
    eager_path,
    interleaved,
    json_path,
    markdown_table,
    measure,
    op_count,
    run_info,
    table,
    verdict,
    write_json,
)

from torch_sh import _fused
from torch_sh.conventions import rotation_to_e3nn
from torch_sh.rotation import rotate, rotation_from_quaternion, rotation_matrices

MEMORY_BUDGET = 4e9        # bytes of output per cell
E3NN_MAX_N = 10_000        # larger e3nn batches are timed on this many and scaled


def rotations(n: int, dtype=torch.float32, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return rotation_from_quaternion(torch.randn(n, 4, generator=g, dtype=torch.float64)).to(dtype)


def e3nn_build(L: int):
    try:
        from e3nn import o3
    except ImportError:  # pragma: no cover - bench extra
        return None
    irreps = o3.Irreps.spherical_harmonics(L)
    return lambda R: irreps.D_from_matrix(rotation_to_e3nn(R))


def n_blocks(L: int) -> int:
    return sum((2 * l + 1) ** 2 for l in range(L + 1))


def time_cell(N: int, L: int, reps: int, build_e3nn) -> dict:
    """Median ms of each contender for N rotations at l_max = L (float32 input)."""
    K, E = (L + 1) ** 2, n_blocks(L)
    R = rotations(N)
    c = torch.randn(1, 3, K)
    res = {}
    with torch.no_grad():
        if N * E * 4 <= MEMORY_BUDGET:
            res["blocks"] = measure(lambda: rotation_matrices(R, L), reps)[0]
            res["blocks f32c"] = measure(
                lambda: rotation_matrices(R, L, compute_dtype=torch.float32), reps)[0]
            res["floor blocks"] = measure(lambda: torch.empty(N, E).fill_(1.0), reps)[0]
        res["rotate"] = measure(lambda: rotate(c, R), reps)[0]
        res["rotate f32c"] = measure(lambda: rotate(c, R, compute_dtype=torch.float32), reps)[0]
        res["floor coeffs"] = measure(lambda: torch.empty(N, 3, K).fill_(1.0), reps)[0]
        if build_e3nn is not None:
            n_e = min(N, E3NN_MAX_N)
            Re, ce, scale = R[:n_e], c.expand(n_e, 3, K), N / n_e
            r = max(1, reps - 2)
            res["e3nn build"] = measure(lambda: build_e3nn(Re), r)[0] * scale
            res["e3nn build+apply"] = measure(lambda: ce @ build_e3nn(Re).mT, r)[0] * scale
    return res


def speed_table(ns, lmaxes, reps):
    rows, notes = [], []
    nan = float("nan")
    for L in lmaxes:
        K, E = (L + 1) ** 2, n_blocks(L)
        build_e3nn = e3nn_build(L)
        for N in ns:
            if N * E * 4 > MEMORY_BUDGET and N * 3 * K * 4 > MEMORY_BUDGET:
                notes.append(f"l_max={L}, N={N}: skipped (outputs over {MEMORY_BUDGET:.0e} B)")
                continue
            if N >= 10**6 and L > 8:
                notes.append(f"l_max={L}, N={N}: skipped (minutes per repeat on 2 cores)")
                continue
            res = time_cell(N, L, max(1, reps if N < 10**6 else min(reps, 3)), build_e3nn)
            gc.collect()
            get = res.get
            rows.append([L, N, get("blocks", nan), get("blocks f32c", nan), get("rotate", nan),
                         get("rotate f32c", nan), get("e3nn build", nan),
                         get("e3nn build+apply", nan),
                         get("e3nn build", nan) / get("blocks", nan),
                         get("e3nn build+apply", nan) / get("rotate", nan),
                         get("blocks", nan) / get("floor blocks", nan),
                         get("rotate", nan) / get("floor coeffs", nan),
                         get("rotate f32c", nan) / get("floor coeffs", nan)])
            print(f"l_max={L:2d} N={N:>7d}: " + ", ".join(f"{k} {v:.3g} ms"
                                                          for k, v in res.items()), flush=True)
    header = ["l_max", "N", "blocks ms", "blocks f32c ms", "rotate ms", "rotate f32c ms",
              "e3nn build ms", "e3nn build+apply ms", "e3nn/ours build", "e3nn/ours apply",
              "blocks/floor", "rotate/floor", "rotate f32c/floor"]
    return header, rows, notes


def accuracy_table(lmaxes, reps, n=1000):
    L = max(lmaxes)
    R64 = rotations(n, torch.float64, seed=1)
    R32 = R64.float()

    def orth(blocks):
        out = []
        for l in lmaxes:
            D = blocks[l].double()
            out.append((D @ D.mT - torch.eye(2 * l + 1, dtype=torch.float64)).abs().max().item())
        return out

    variants = {
        "torch_sh f32 (f64 recursion)": (lambda: rotation_matrices(R32, L)),
        "torch_sh f32 (compute_dtype=f32)":
            (lambda: rotation_matrices(R32, L, compute_dtype=torch.float32)),
        "torch_sh f64": (lambda: rotation_matrices(R64, L)),
    }
    build = e3nn_build(L)
    if build is not None:
        def e3nn_blocks(R):
            D = build(R)
            return [D[..., l * l:(l + 1) ** 2, l * l:(l + 1) ** 2] for l in range(L + 1)]
        variants["e3nn f32"] = lambda: e3nn_blocks(R32)
        variants["e3nn f64"] = lambda: e3nn_blocks(R64)
    rows = []
    for name, fn in variants.items():
        with torch.no_grad():
            errs = orth(fn())
            t, _ = measure(fn, max(1, reps - 2))
        rows.append([name, *errs, t])
        print(name, ", ".join(f"{e:.2g}" for e in errs), f"{t:.3g} ms", flush=True)
    return ["variant", *[f"l={l}" for l in lmaxes], f"ms (N={n}, l_max={L})"], rows


# ----------------------------------------------------------------------------- targets
TARGET_E3NN = 20.0         # blocks of 10³ rotations: e3nn time / ours ≥ this at every l_max
TARGET_FLOOR = 2.0         # 10⁶ rotations at l_max 4: ours / writing the output ≤ this
E3NN_TARGET_N = {16: 100, 32: 100}   # e3nn's seconds per call there: timed on this many, scaled


def build_info() -> str:
    """Whether the kernel is in use, and its measured first build (seconds)."""
    if not _fused.available("rotation"):
        return "fused kernel unavailable (eager path)"
    i = _fused.info("rotation")
    return (f"fused kernel {build_time(i)}"
            + (", this run" if i.get("built") else "")
            + (f", loaded in {1e3 * i['load_seconds']:.0f} ms" if "load_seconds" in i else ""))


def op_counts(lmaxes) -> list[list]:
    """Profiler events per call (fused / eager) for the two target workloads."""
    R3, R5 = rotations(1000), rotations(100_000)
    c = torch.randn(1, 3, 25)
    rows = []
    calls = [(f"rotation_matrices, 10³, l_max {L}", lambda L=L: rotation_matrices(R3, L))
             for L in lmaxes]
    calls += [("rotation_matrices, 10⁵, l_max 4", lambda: rotation_matrices(R5, 4)),
              ("rotate (C = 3), 10⁵, l_max 4", lambda: rotate(c, R5))]
    for name, fn in calls:
        fn()                                   # warm: tables cached, kernel loaded
        fused = op_count(fn) if _fused.available("rotation") else float("nan")
        with eager_path():
            fn()
            eager = op_count(fn)
        rows.append([name, fused, eager])
    return rows


def target_rows(lmaxes, reps: int, threads: int, build_e3nn) -> list[list]:
    """Issue 13's rows at ``threads``: [what, l_max, N, ours ms, reference ms, ratio, target,
    met]."""
    torch.set_num_threads(threads)
    rows = []
    with torch.no_grad():
        R = rotations(1000)
        for L in lmaxes:
            e3, n_e = build_e3nn(L), E3NN_TARGET_N.get(L, 1000)
            t = interleaved({"ours": lambda L=L: rotation_matrices(R, L),
                             "e3nn": lambda e3=e3, n_e=n_e: e3(R[:n_e])}, reps)
            t["e3nn"] *= 1000 / n_e
            ratio = t["e3nn"] / t["ours"]
            what = "blocks vs e3nn D_from_matrix" + (f" (e3nn on {n_e}, scaled)"
                                                      if n_e < 1000 else "")
            rows.append([threads, what, L, 1000, 1e3 * t["ours"],
                         1e3 * t["e3nn"], ratio, f">= {TARGET_E3NN:g}",
                         verdict(ratio, TARGET_E3NN, at_most=False)])
            print(rows[-1], flush=True)
        N, L = 1_000_000, 4
        R, c = rotations(N), torch.randn(1, 3, (L + 1) ** 2)
        E, K = n_blocks(L), (L + 1) ** 2
        t = interleaved({"blocks": lambda: rotation_matrices(R, L),
                         "floor blocks": lambda: torch.empty(N, E).fill_(1.0),
                         "rotate": lambda: rotate(c, R),
                         "floor rotate": lambda: torch.empty(N, 3, K).fill_(1.0),
                         "rotate f32c": lambda: rotate(c, R, compute_dtype=torch.float32)},
                        reps)
        t["floor rotate f32c"] = t["floor rotate"]
        for what in ("blocks", "rotate", "rotate f32c"):
            ratio = t[what] / t[f"floor {what}"]
            name = ("rotate, compute_dtype=float32," if what == "rotate f32c" else what)
            rows.append([threads, f"{name} vs writing its output", L, N, 1e3 * t[what],
                         1e3 * t[f"floor {what}"], ratio, f"<= {TARGET_FLOOR:g}",
                         verdict(ratio, TARGET_FLOOR)])
            print(rows[-1], flush=True)
    return rows


def contention_rows(reps: int, threads: int, build_e3nn) -> list[list]:
    """Slowdown of each contender with 1 and 2 busy processes vs its own quiet time."""
    torch.set_num_threads(threads)
    R3, R6 = rotations(1000), rotations(200_000)
    c = torch.randn(1, 3, 25)
    e3 = build_e3nn(4)
    fns = {"torch_sh blocks 10³, l_max 4": lambda: rotation_matrices(R3, 4),
           "e3nn D_from_matrix 10³, l_max 4": lambda: e3(R3),
           "torch_sh blocks 2·10⁵, l_max 4": lambda: rotation_matrices(R6, 4),
           "torch_sh rotate 2·10⁵, l_max 4": lambda: rotate(c, R6),
           "floor (write 2·10⁵ × 75)": lambda: torch.empty(200_000, 3, 25).fill_(1.0)}
    with torch.no_grad():
        t = contended(fns, reps, (0, 1, 2))
    return [[threads, name, 1e3 * t[0, name], t[1, name] / t[0, name], t[2, name] / t[0, name]]
            for name in fns]


def run_targets(args, reps: int) -> dict:
    lmaxes = [2, 4, 8] if args.quick else [2, 4, 8, 16, 32]
    build_e3nn = e3nn_build_checked
    print(build_info())
    ops = op_counts([2, 4])
    print(markdown_table(["call", "ops fused", "ops eager"], ops))
    rows = []
    for th in args.threads:
        rows += target_rows(lmaxes, reps, th, build_e3nn)
    head = ["threads", "what", "l_max", "N", "torch_sh ms", "reference ms", "ratio", "target",
            "met"]
    print("\n" + markdown_table(head, rows))
    tables = [table("Issue 13 rotation targets (float32 input, interleaved medians)", head, rows,
                    note=build_info(), readme=True),
              table("Torch ops per call (profiler events)", ["call", "ops fused", "ops eager"],
                    ops)]
    if args.contended:
        c_head = ["threads", "call", "quiet ms", "slowdown, 1 busy", "slowdown, 2 busy"]
        c_rows = []
        for th in args.threads:
            c_rows += contention_rows(reps, th, build_e3nn)
        print("\n" + markdown_table(c_head, c_rows))
        tables.append(table("Slowdown beside CPU-bound processes (2 cores)", c_head, c_rows))
    return {"name": "rotation", "title": __doc__.splitlines()[0], "run": run_info(args.quick),
            "notes": [f"float32 input, times in ms (interleaved, median of {reps})",
                      build_info()], "tables": tables}


def e3nn_build_checked(L: int):
    fn = e3nn_build(L)
    if fn is None:
        raise SystemExit("--targets needs e3nn (the bench extra)")
    return fn


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, nargs="+", default=[0],
                    help="torch threads (0: default); --targets runs each setting given")
    ap.add_argument("--targets", action="store_true", help="issue 13's rotation targets only")
    ap.add_argument("--contended", action="store_true",
                    help="with --targets: slowdowns with 1 and 2 competing busy processes")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="N ≤ 1e5, l_max ≤ 16, 3 repeats")
    ap.add_argument("--json", default=None, help="write the tables as JSON (default: "
                    "$TORCH_SH_BENCH_JSON/rotation.json when that is set)")
    args = ap.parse_args()
    if args.targets:
        args.threads = [t or torch.get_num_threads() for t in args.threads]
        result = run_targets(args, max(9, args.repeats))
        path = json_path(__file__, args.json)
        if path:
            write_json(path, result)
            print(f"json: {path}")
        return
    if args.threads[0]:
        torch.set_num_threads(args.threads[0])
    ns, lmaxes, reps = [1, 1_000, 1_000_000], [2, 4, 8, 16, 32], args.repeats
    if args.quick:
        ns, lmaxes, reps = [1, 1_000, 100_000], [2, 4, 8, 16], 3
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, float32 input, "
          f"times in ms (median of {reps})")
    s_head, s_rows, notes = speed_table(ns, lmaxes, reps)
    a_head, a_rows = accuracy_table(lmaxes, reps)
    print("\n" + markdown_table(s_head, s_rows))
    for note in notes:
        print("-", note)
    acc_title = "Orthogonality error max|D Dᵀ − I| per band (1000 random rotations) and build time"
    print(f"\n{acc_title}\n")
    print(markdown_table(a_head, a_rows))
    path = json_path(__file__, args.json)
    if path:
        write_json(path, json_result(args.quick, reps, s_head, s_rows, notes, acc_title, a_head,
                                     a_rows, lmaxes))
        print(f"json: {path}")


def json_result(quick, reps, s_head, s_rows, notes, acc_title, a_head, a_rows, lmaxes) -> dict:
    """The run as a result JSON (``_timing.write_json``): both tables and two plots."""
    col = {h: i for i, h in enumerate(s_head)}
    ns = sorted({r[1] for r in s_rows})
    N = 1000 if 1000 in ns else ns[len(ns) // 2] if ns else 0
    rs = [r for r in s_rows if r[1] == N]
    speed_series = [{"label": label, "style": style, "x": [r[0] for r in rs],
                     "y": [r[col[key]] for r in rs]}
                    for key, label, style in (("blocks ms", "torch_sh blocks", "o-"),
                                              ("e3nn build ms", "e3nn D_from_matrix", "s--"),
                                              ("rotate ms", "torch_sh rotate (C = 3)", "o-"),
                                              ("e3nn build+apply ms", "e3nn build+apply", "s--"))]
    orth = [{"label": r[0], "style": "o-", "x": list(lmaxes),
             "y": [max(e, 1e-17) for e in r[1:1 + len(lmaxes)]]} for r in a_rows]
    return {"name": "rotation", "title": __doc__.splitlines()[0], "run": run_info(quick),
            "notes": [f"float32 input, times in ms (median of {reps})", *notes],
            "tables": [table("Build and apply times (ms) against e3nn and the memory floor",
                             s_head, s_rows), table(acc_title, a_head, a_rows)],
            "plots": [{"title": f"build / rotate time, N = {N} rotations", "x_label": "l_max",
                       "y_label": "ms", "y_log": True, "series": speed_series},
                      {"title": "orthogonality error per band", "x_label": "l",
                       "y_label": "max |D Dᵀ − I|", "y_log": True, "series": orth}]}


if __name__ == "__main__":
    main()
