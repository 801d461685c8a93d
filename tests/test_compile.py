"""torch.compile(fullgraph=True) keeps the fused kernels (torch_sh/_fused.py's custom ops).

Each family is compiled once (small shapes: compiling costs seconds, not the kernel), checked
against the eager fused call, and profiled: the compiled call must run the C++ kernel
(``torch_sh*::`` events) and no eager fallback. A backward is compiled where the op has one.
"""

import math

import pytest
import torch

from tests.conftest import random_dirs, require_family
from torch_sh import rotation, sh_basis, shade_diffuse
from torch_sh._cache import byte_lru_cache
from torch_sh.brdf import GGX, BRDFTexture
from torch_sh.shading.sh_specular import shade_specular

F64 = torch.float64


@pytest.fixture(autouse=True)
def _fresh_compile_cache():
    torch._dynamo.reset()
    yield
    torch._dynamo.reset()


def events(fn, *args) -> list[str]:
    with torch.profiler.profile() as prof:
        fn(*args)
    return [e.name for e in prof.events()]


def kernel_calls(names: list[str], kernel: str) -> int:
    return sum(n == kernel for n in names)


def test_sh_basis_compiles_to_the_fused_kernel_with_backward(fused):
    f = torch.compile(lambda x: sh_basis(x, 8), fullgraph=True)
    for dt in (torch.float32, F64):
        x = random_dirs(300, dtype=dt, seed=1)
        assert torch.equal(f(x), sh_basis(x, 8))
        names = events(f, x)
        assert kernel_calls(names, "torch_sh::sh_forward") == 1, names
        assert not any(n.startswith("aten::mul") for n in names), names   # no eager basis
    x = random_dirs(300, seed=2).requires_grad_()
    g = torch.randn(300, 81, dtype=F64, generator=torch.Generator().manual_seed(3))
    (gc,) = torch.autograd.grad(f(x), x, g)
    (ge,) = torch.autograd.grad(sh_basis(x, 8), x, g)
    torch.testing.assert_close(gc, ge, rtol=0, atol=1e-13)
    names = events(lambda: f(x).backward(g))
    assert kernel_calls(names, "torch_sh::sh_backward") == 1, names
    out = torch.empty(300, 81, dtype=F64)
    h = torch.compile(lambda x, o: sh_basis(x, 8, out=o), fullgraph=True)
    with torch.no_grad():
        assert h(x.detach(), out) is out
    torch.testing.assert_close(out, sh_basis(x.detach(), 8), rtol=0, atol=0)


def test_shade_diffuse_compiles_to_the_fused_kernel(fused):
    g = torch.Generator().manual_seed(4)
    n = torch.randn(1, 3, 8, 12, dtype=F64, generator=g)
    alb = torch.rand(1, 3, 8, 12, dtype=F64, generator=g)
    L = torch.randn(2, 3, 9, dtype=F64, generator=g)
    f = torch.compile(shade_diffuse, fullgraph=True)
    with torch.no_grad():
        torch.testing.assert_close(f(n, alb, L), shade_diffuse(n, alb, L), rtol=0, atol=1e-14)
        names = events(f, n, alb, L)
    assert kernel_calls(names, "torch_sh::diffuse_quad") == 1, names
    assert not any("repeat_interleave" in n for n in names), names  # the band index: a constant


def test_shade_specular_compiles_to_the_fused_kernel(fused):
    require_family(fused, "glossy")
    brdf = GGX(0.3, 1.0)
    tex = BRDFTexture(brdf, 4, resolution=8, dtype=F64)
    n, v = random_dirs(50, seed=5), random_dirs(50, seed=6)
    v = torch.where((n * v).sum(-1, keepdim=True) < 0, -v, v)
    spec = torch.rand(50, 3, dtype=F64, generator=torch.Generator().manual_seed(7))
    light = torch.randn(2, 3, 25, dtype=F64, generator=torch.Generator().manual_seed(8))
    f = torch.compile(lambda n, v, s, L: shade_specular(tex, brdf, n, v, s, L), fullgraph=True)
    with torch.no_grad():
        torch.testing.assert_close(f(n, v, spec, light), shade_specular(tex, brdf, n, v, spec,
                                                                        light), rtol=0, atol=0)
        names = events(f, n, v, spec, light)
    assert kernel_calls(names, "torch_sh_glossy::glossy_forward") == 1, names


def test_rotate_compiles_to_the_fused_kernel_with_backward(fused):
    require_family(fused, "rotation")
    R = rotation.rotation_from_axis_angle(torch.randn(6, 3, dtype=F64,
                                                      generator=torch.Generator().manual_seed(9)))
    c = torch.randn(6, 3, 25, dtype=F64, generator=torch.Generator().manual_seed(10))
    f = torch.compile(rotation.rotate, fullgraph=True)
    torch.testing.assert_close(f(c, R), rotation.rotate(c, R), rtol=0, atol=0)
    names = events(f, c, R)
    assert kernel_calls(names, "torch_sh_rotation::rotation_rotate") == 1, names
    blocks = torch.compile(lambda R: rotation.rotation_matrices(R, 4), fullgraph=True)
    for a, b in zip(blocks(R), rotation.rotation_matrices(R, 4)):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert kernel_calls(events(blocks, R), "torch_sh_rotation::rotation_blocks") == 1
    cg = c.clone().requires_grad_()
    g = torch.randn_like(c)
    (gc,) = torch.autograd.grad(f(cg, R), cg, g)
    torch.testing.assert_close(gc, rotation.rotate(g, R.mT), rtol=0, atol=1e-13)
    names = events(lambda: f(cg, R).backward(g))
    assert kernel_calls(names, "torch_sh_rotation::rotation_rotate") == 2, names


def test_compiled_rotate_still_refuses_non_rotations(fused):
    require_family(fused, "rotation")
    f = torch.compile(rotation.rotate, fullgraph=True)
    c = torch.randn(2, 1, 9, dtype=F64)
    R = torch.eye(3, dtype=F64).repeat(2, 1, 1)
    f(c, R)
    R[1, 2, 2] = -1.0
    with pytest.raises(ValueError, match="rotation"):
        f(c, R)


def test_splats_affine_op_compiles(fused):
    from torch_sh import _fused

    require_family(fused, "splats")
    g = torch.Generator().manual_seed(11)
    x = torch.randn(40, 6, dtype=F64, generator=g)
    M = torch.randn(3, 3, dtype=F64, generator=g)
    shift = torch.randn(3, dtype=F64, generator=g)   # each group of 3 mapped alike

    def f(x):
        out = torch.empty_like(x)
        bad = _fused.splats_affine(x, M, shift, [3], 2, out)
        return out, bad

    out, bad = torch.compile(f, fullgraph=True)(x)
    ref = (x.view(40, 2, 3) @ M.T + shift).reshape(40, 6)
    torch.testing.assert_close(out, ref, rtol=0, atol=1e-14)
    assert int(bad) == -1
    x[7, 0] = math.inf
    out, bad = torch.compile(f, fullgraph=True)(x)
    assert int(bad) == 7


def test_prefiltered_chain_sample_op_compiles(fused):
    """The prefiltered C++ ops are called directly, with fake kernels registered at load.
    (PrefilteredChain.sample itself reads its α ladder from a tensor, a data-dependent
    float while compiling.)"""
    from torch_sh import Environment

    require_family(fused, "prefiltered")
    chain = Environment(torch.rand(3, 16, 32, dtype=F64, generator=torch.Generator()
                                   .manual_seed(12))).chain()
    d, a = random_dirs(40, seed=13), torch.rand(40, dtype=F64)
    levels, a1, top, B = chain.fused_args(d, a)
    op = torch.ops.torch_sh_prefiltered.chain_sample
    f = torch.compile(lambda d, a: op(d, a, levels, a1, top, B), fullgraph=True)
    torch.testing.assert_close(f(d, a), chain.sample(d, a), rtol=0, atol=0)
    assert kernel_calls(events(f, d, a), "torch_sh_prefiltered::chain_sample") == 1


def test_prefiltered_fis_op_compiles(fused, monkeypatch):
    """The FIS kernel with the arguments ``shade_prefiltered`` passes it (recorded from a
    call), compiled: the same values, one kernel call."""
    from torch_sh import Environment, _fused
    from torch_sh.shading.prefiltered import shade_prefiltered

    require_family(fused, "prefiltered")
    seen, real = {}, _fused.ops

    class Spy:
        def __init__(self, ns):
            self.ns = ns

        def __getattr__(self, name):
            op = getattr(self.ns, name)
            return (lambda *a: seen.setdefault(name, a) and op(*a)) if name == "fis_forward" \
                else op

    monkeypatch.setattr(_fused, "ops", lambda ext="sh": Spy(real(ext)) if ext == "prefiltered"
                        else real(ext))
    env = Environment(torch.rand(3, 16, 32, dtype=F64, generator=torch.Generator()
                                 .manual_seed(14)) * 4)
    n, v = random_dirs(30, seed=15), random_dirs(30, seed=16)
    spec = torch.rand(30, 3, dtype=F64, generator=torch.Generator().manual_seed(17))
    expected = shade_prefiltered(env, GGX(0.3, 1.0), n, v, spec, samples=8)
    monkeypatch.undo()
    args = seen["fis_forward"]
    op = torch.ops.torch_sh_prefiltered.fis_forward
    f = torch.compile(lambda *t: op(*t, *args[7:]), fullgraph=True)
    torch.testing.assert_close(f(*args[:7]), op(*args), rtol=0, atol=0)
    assert expected.shape == f(*args[:7]).shape
    assert kernel_calls(events(f, *args[:7]), "torch_sh_prefiltered::fis_forward") == 1


def test_cached_tables_are_constants_of_a_compiled_graph():
    """A ``byte_lru_cache`` table read while compiling is looked up once, at trace time, and
    is a constant of the graph (the graph specialises on its int arguments, even where Dynamo
    would make one symbolic). Before, the function was traced into the graph and rebuilt at
    every compiled call: ``shade_diffuse``'s 9-entry band index cost 13 ms of a 0.34 ms call
    (``aten::repeat_interleave``). A tensor argument is traced, as before."""
    calls = []

    @byte_lru_cache(1 << 20)
    def table(n: int, scale: float = 1.0):
        calls.append(n)
        return torch.arange(n, dtype=F64) * scale

    f = torch.compile(lambda x, n: x[:n] + table(n, scale=2.0), fullgraph=True)
    x = torch.randn(8, dtype=F64)
    for n in (3, 3, 5, 6, 5, 7):
        torch.testing.assert_close(f(x, n), x[:n] + 2 * torch.arange(n, dtype=F64))
    assert calls == [3, 5, 6, 7]
    assert not any(n.startswith("aten::arange") for n in events(f, x, 7))
    assert table.cache_info().entries == 4
    h = torch.compile(lambda x, s: x[:3] + table(3, s), fullgraph=True)
    for s in (1.5, 2.5, 4.0, -math.inf):             # a float Dynamo would make symbolic
        torch.testing.assert_close(h(x, s), x[:3] + torch.arange(3, dtype=F64) * s,
                                   equal_nan=True)   # 0 · −inf

    @byte_lru_cache(1 << 20)
    def doubled(t):
        return 2 * t

    g = torch.compile(lambda t: doubled(t) + 1, fullgraph=True)
    torch.testing.assert_close(g(x), 2 * x + 1)
    assert doubled.cache_info().entries == 0
