"""Does ``torch.compile(fullgraph=True)`` keep the fused kernels' speed? (issue 20)

For each kernel family's public op (basis with and without its backward, diffuse, glossy,
rotation blocks and rotate with its backward, the splats affine map, the prefiltered chain
lookup and FIS kernel), the compiled call (``fullgraph=True``, compiled once) and the eager
fused call are timed side by side, interleaved round-robin (medians of ``--repeats`` ≥ 9),
with the floor: a copy of a tensor of the op's output size, timed in the same run. The table
gives the compiled / eager ratio (target ≤ 1.3), both over the floor, and whether the
compiled call ran the family's C++ kernel (profiler events ``torch_sh*::``).

The clock is the CPU time of the calling thread, with one torch thread (``--threads 1``,
the default): on a machine shared with other work a wall-clock median mostly measures the
scheduler (a 1 MB copy took 24 ms at load 10 on 2 cores), and an OpenMP team of an
Inductor kernel waits for a descheduled thread. ``--clock wall --threads N`` times wall
seconds with N threads (a quiet machine).

The prefiltered ops are compiled as C++ ops (``torch.ops.torch_sh_prefiltered``, their fake
kernels registered at load) with the arguments ``shade_prefiltered`` passes them: its own
Python reads the chain's α ladder as floats, which a graph cannot.

    python benchmarks/compile_speed.py [--repeats 15] [--quick] [--json PATH]
    python benchmarks/compile_speed.py --clock wall --threads 4
"""

from __future__ import annotations

import argparse
import math
import time
import warnings

import torch
from _timing import interleaved, json_path, markdown_table, run_info, table, write_json

from torch_sh import Environment, _fused, rotation, sh_basis, shade_diffuse
from torch_sh.brdf import GGX, BRDFTexture
from torch_sh.shading.prefiltered import shade_prefiltered
from torch_sh.shading.sh_specular import shade_specular

TARGET = 1.3


def _dirs(n: int, dtype, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=torch.float64),
                                         dim=-1).to(dtype)


def _kernel_ran(fn, prefix: str) -> bool:
    with torch.profiler.profile() as prof:
        fn()
    return any(e.name.startswith(prefix) for e in prof.events())


def _captured_fis_args(env, brdf, n, v, spec):
    """The arguments ``shade_prefiltered`` passes the FIS kernel (recorded from one call)."""
    seen = {}
    real = _fused.ops

    class Spy:
        def __init__(self, ns):
            self._ns = ns

        def __getattr__(self, name):
            op = getattr(self._ns, name)
            if name != "fis_forward":
                return op

            def record(*a):
                seen["args"] = a
                return op(*a)
            return record

    _fused.ops = lambda ext="sh": Spy(real(ext)) if ext == "prefiltered" else real(ext)
    try:
        shade_prefiltered(env, brdf, n, v, spec, samples=16)
    finally:
        _fused.ops = real
    return seen["args"]


def cases(n: int) -> dict:
    """name → (forward fn, its args, the C++ kernel it must run, None or the output's
    gradient: then the forward and the backward w.r.t. the first argument are timed)."""
    g = torch.Generator().manual_seed(0)
    f32, f64 = torch.float32, torch.float64
    out = {}

    x = _dirs(n, f32, 1)
    out["sh_basis l=8 f32"] = (lambda x: sh_basis(x, 8), (x,), "torch_sh::sh_forward", None)
    xg = _dirs(n // 4, f64, 2).requires_grad_()
    gb = torch.randn(n // 4, 81, dtype=f64, generator=g)
    out["sh_basis l=8 f64 + backward"] = (lambda x: sh_basis(x, 8), (xg,),
                                           "torch_sh::sh_backward", gb)

    side = int(math.sqrt(n))
    nrm = torch.randn(1, 3, side, side, generator=g)
    alb = torch.rand(1, 3, side, side, generator=g)
    L = torch.randn(2, 3, 9, generator=g)
    out["shade_diffuse 2 lightings f32"] = (shade_diffuse, (nrm, alb, L),
                                            "torch_sh::diffuse_quad", None)

    brdf = GGX(0.3, 1.0)
    tex = BRDFTexture(brdf, 4, resolution=16)
    m = n // 4
    nn_, vv = _dirs(m, f32, 5), _dirs(m, f32, 6)
    vv = torch.where((nn_ * vv).sum(-1, keepdim=True) < 0, -vv, vv)
    spec = torch.rand(m, 3, generator=g)
    light = torch.randn(2, 3, 25, generator=g)
    out["shade_specular GGX l=4 f32"] = (
        lambda n, v, s, Lg: shade_specular(tex, brdf, n, v, s, Lg), (nn_, vv, spec, light),
        "torch_sh_glossy::glossy_forward", None)

    R = rotation.rotation_from_axis_angle(torch.randn(n // 10, 3, dtype=f64, generator=g))
    out["rotation_matrices l=8 f64"] = (lambda R: rotation.rotation_matrices(R, 8), (R,),
                                        "torch_sh_rotation::rotation_blocks", None)
    c = torch.randn(n // 10, 3, 81, dtype=f64, generator=g).requires_grad_()
    gc = torch.randn(n // 10, 3, 81, dtype=f64, generator=g)
    out["rotate l=8 f64 + backward"] = (rotation.rotate, (c, R),
                                         "torch_sh_rotation::rotation_rotate", gc)

    # 4n Gaussians (a small scene): a compiled call adds a fixed ~0.1-0.3 ms (the Python
    # custom op's dispatch and the compiled region's wrapper), a third of a 65536-row call
    xs = torch.randn(4 * n, 12, dtype=f32, generator=g)
    M = torch.randn(3, 3, dtype=f64, generator=g)  # the kernel's matrices are float64
    shift = torch.randn(3, dtype=f64, generator=g)

    def affine(x):  # (the first non-finite row, returned as int or tensor, is left out)
        y = torch.empty_like(x)
        _fused.splats_affine(x, M, shift, [3], 4, y)
        return y

    out["splats affine 4x3 f32, 4n rows"] = (affine, (xs,), "torch_sh_splats::affine", None)

    env = Environment(torch.rand(1, 3, 64, 128, generator=g) * 4)
    chain = env.chain()
    d, a = _dirs(n, f32, 7), torch.rand(n, generator=g)
    levels, a1, top, B = chain.fused_args(d, a)
    cs = torch.ops.torch_sh_prefiltered.chain_sample
    out["prefiltered chain_sample f32"] = (lambda d, a: cs(d, a, levels, a1, top, B), (d, a),
                                           "torch_sh_prefiltered::chain_sample", None)
    k = n // 16
    fis_args = _captured_fis_args(env, GGX(0.3, 1.0), _dirs(k, f32, 8),
                                  _dirs(k, f32, 9).abs(), torch.rand(k, 3, generator=g))
    fis = torch.ops.torch_sh_prefiltered.fis_forward
    out["prefiltered fis_forward 16 samples f32"] = (
        lambda *t: fis(*t, *fis_args[7:]), fis_args[:7], "torch_sh_prefiltered::fis_forward",
        None)
    return out


def _with_backward(fn, grad):
    """``fn``, or where ``grad`` is given its forward and backward w.r.t. the first argument."""
    if grad is None:
        return fn
    return lambda x, *rest: torch.autograd.grad(fn(x, *rest), x, grad)[0]


def run(n: int, repeats: int, clock=time.thread_time) -> list[list]:
    """Table rows: op, eager / compiled / floor ms, compiled / eager, eager / floor, ran."""
    torch._dynamo.config.cache_size_limit = 64
    rows = []
    for name, (fn, args, kernel, grad) in cases(n).items():
        eager = _with_backward(fn, grad)
        compiled = _with_backward(torch.compile(fn, fullgraph=True), grad)
        with torch.no_grad() if grad is None else torch.enable_grad():
            ref = eager(*args)
            floor_src = ref[0] if isinstance(ref, (tuple, list)) else ref
            torch.testing.assert_close(compiled(*args), ref, rtol=0, atol=0)  # compiles
            ran = _kernel_ran(lambda: compiled(*args), kernel)
            med = interleaved({"eager": lambda: eager(*args),
                               "compiled": lambda: compiled(*args),
                               "floor": lambda: floor_src.clone()}, repeats, clock)
        rows.append([name, med["eager"] * 1e3, med["compiled"] * 1e3, med["floor"] * 1e3,
                     med["compiled"] / med["eager"], med["eager"] / med["floor"],
                     "yes" if ran else "NO"])
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=15, help="timed calls each (>= 9)")
    ap.add_argument("--n", type=int, default=1 << 16, help="points / pixels per call")
    ap.add_argument("--quick", action="store_true", help="n = 4096, 9 repeats")
    ap.add_argument("--json", default=None, help="result JSON path")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    ap.add_argument("--clock", choices=("cpu", "wall"), default="cpu",
                    help="cpu: this thread's CPU time (default; needs --threads 1), wall")
    args = ap.parse_args(argv)
    if args.clock == "cpu" and args.threads != 1:
        ap.error("--clock cpu times the calling thread only: use it with --threads 1")
    torch.set_num_threads(args.threads)
    clock = time.thread_time if args.clock == "cpu" else time.perf_counter
    n, repeats = (4096, 9) if args.quick else (args.n, args.repeats)
    if repeats < 9:
        ap.error(f"--repeats must be >= 9 (medians of >= 9), got {repeats}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        missing = [e for e, s in _fused.kernels().items() if not s["fused"]]
    if missing:
        print(f"fused kernels missing: {missing} (the eager path would be timed)")
        return 1
    rows = run(n, repeats, clock)
    cols = ["op", "eager fused ms", "compiled ms", "floor (copy) ms", "compiled / eager",
            "eager / floor", "compiled ran the kernel"]
    print(f"n = {n}, medians of {repeats}, interleaved, {args.clock} time, torch "
          f"{torch.__version__}, {torch.get_num_threads()} threads")
    print(markdown_table(cols, rows))
    worst = max(r[4] for r in rows)
    print(f"worst compiled / eager: {worst:.2f} (target <= {TARGET})")
    path = json_path(__file__, args.json)
    if path:
        write_json(path, {"name": "compile_speed", "title": "torch.compile vs eager fused",
                          "run": run_info(args.quick),
                          "tables": [table("torch.compile(fullgraph=True) / eager fused",
                                           cols, rows, f"target <= {TARGET}")]})
    return 0 if worst <= TARGET and all(r[6] == "yes" for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
