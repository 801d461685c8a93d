"""The fused prefiltered kernel (csrc/prefiltered.cpp) against the eager prefiltered path:
chain reads (split-sum), FIS with k samples, and the point-light sum."""

import pytest
import torch
from torch.autograd import gradcheck

import torch_sh
from tests.conftest import require_family
from torch_sh.brdf import GGX, BlinnPhong, BRDFTexture, Phong
from torch_sh.environment import PrefilteredChain
from torch_sh.shading import prefiltered
from torch_sh.shading.prefiltered import shade_prefiltered

F64 = torch.float64
F32 = torch.float32
#: float32 agreement, relative to the largest value: the lat-long angles and level
#: positions are float32 (polynomial atan2/log in the kernel, libm's in torch), so a
#: sample lands a rounding away (~1e-7 texel) on maps with texel-to-texel jumps of 1e3
F32_REL = 2e-4


@pytest.fixture(scope="module")
def kernel(fused):
    return require_family(fused, "prefiltered")


def _env(dtype, B=2, C=3, rows=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    img = torch.rand(B, C, rows, 2 * rows, generator=g, dtype=dtype) ** 8 * 100  # lights
    return torch_sh.Environment(img)


def _pixels(dtype, N=400, C=3, seed=1):
    """Random normals and views, plus the hard ones: view along the normal, exactly
    opposite it (below the horizon), grazing, and normals at ±z."""
    g = torch.Generator().manual_seed(seed)
    n = torch.nn.functional.normalize(torch.randn(N, 3, generator=g, dtype=dtype), dim=-1)
    v = torch.nn.functional.normalize(n + 0.8 * torch.randn(N, 3, generator=g, dtype=dtype),
                                      dim=-1)
    n[:4] = torch.tensor([[0, 0, 1.0], [0, 0, -1], [0, 0, 1], [1, 0, 0]], dtype=dtype)
    v[:4] = torch.tensor([[0, 0, 1.0], [0, 0, 1], [1, 0, 1e-3], [-1, 0, 0]], dtype=dtype)
    v[4:8] = n[4:8]
    v[8:12] = -n[8:12]
    spec = torch.rand(N, C, generator=g, dtype=dtype)
    rough = torch.rand(N, generator=g, dtype=dtype)
    return n, v, spec, rough


def _eager(monkeypatch, fn):
    with monkeypatch.context() as m:
        m.setenv("TORCH_SH_NO_EXT", "1")
        return fn()


BRDFS = {"ggx": (GGX(0.3), False), "ggx_map": (GGX(0.3), True), "phong": (Phong(60.0), False),
         "blinn": (BlinnPhong(30.0), False)}


@pytest.mark.parametrize("dtype", [F64, torch.float32])
@pytest.mark.parametrize("name", list(BRDFS))
@pytest.mark.parametrize("samples,lights", [(0, False), (0, True), (1, False), (16, False),
                                            (16, True)])
def test_fused_equals_eager(kernel, monkeypatch, dtype, name, samples, lights):
    brdf, per_pixel = BRDFS[name]
    env = _env(dtype)
    n, v, spec, rough = _pixels(dtype)
    r = rough if per_pixel else None
    fused = shade_prefiltered(env, brdf, n, v, spec, r, samples, lights=lights)
    eager = _eager(monkeypatch, lambda: shade_prefiltered(env, brdf, n, v, spec, r, samples,
                                                          lights=lights))
    assert fused.shape == eager.shape == (2, n.shape[0], 3)
    rel = 1e-11 if dtype == F64 else F32_REL
    torch.testing.assert_close(fused, eager, rtol=0, atol=rel * float(eager.abs().max()))
    assert float(fused.min()) >= 0


def test_chain_sample_equals_eager(kernel, monkeypatch):
    for dtype in (F64, torch.float32):
        chain = PrefilteredChain(_env(dtype).image, "phong")
        g = torch.Generator().manual_seed(3)
        d = torch.nn.functional.normalize(torch.randn(2000, 3, generator=g, dtype=dtype), dim=-1)
        d[:3] = torch.tensor([[0, 0, 1.0], [0, 0, -1], [1e-20, 0, 1]], dtype=dtype)  # poles
        a = torch.rand(2000, generator=g, dtype=dtype) ** 2
        a[:3] = torch.tensor([0.0, 1.0, 0.5])
        fused = chain.sample(d, a)
        eager = _eager(monkeypatch, lambda c=chain, d=d, a=a: c.sample(d, a))
        rel = 1e-12 if dtype == F64 else F32_REL
        torch.testing.assert_close(fused, eager, rtol=0, atol=rel * float(eager.abs().max()))


def test_one_channel_one_map_and_empty(kernel, monkeypatch):
    env = _env(F64, B=1, C=1)
    n, v, spec, _ = _pixels(F64, C=1)
    for k, li in ((0, False), (4, True)):
        fused = shade_prefiltered(env, Phong(20.0), n, v, spec, None, k, lights=li)
        eager = _eager(monkeypatch, lambda k=k, li=li: shade_prefiltered(
            env, Phong(20.0), n, v, spec, None, k, lights=li))
        torch.testing.assert_close(fused, eager, rtol=1e-11, atol=1e-11)
        empty = shade_prefiltered(env, Phong(20.0), n[:0], v[:0], spec[:0], None, k, lights=li)
        assert empty.shape == (1, 0, 1)


def test_nan_normal_gives_nan(kernel, monkeypatch):
    env = _env(F64)
    n, v, spec, _ = _pixels(F64, N=8)
    n[0] = float("nan")
    for k in (0, 8):
        out = shade_prefiltered(env, GGX(0.3), n, v, spec, None, k)
        assert torch.isnan(out[:, 0]).all() and torch.isfinite(out[:, 1:]).all()


def _on_one_and_two_threads(fn):
    """``fn()`` run on one thread, then on two (the thread count restored after)."""
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = fn()
        torch.set_num_threads(2)
        return one, fn()
    finally:
        torch.set_num_threads(threads)


def test_fused_on_two_threads_equals_one(kernel):
    """Chunks of pixels shared by two threads give the one-thread result exactly."""
    env = _env(F64)
    n, v, spec, rough = (t.repeat(20, *([1] * (t.ndim - 1))) for t in _pixels(F64))
    one, two = _on_one_and_two_threads(
        lambda: shade_prefiltered(env, GGX(0.3), n, v, spec, rough, 8, lights=True))
    assert torch.equal(one, two)


CUT_BRDFS = (GGX(0.1), Phong(400.0), BlinnPhong(800.0))


@pytest.fixture(scope="module")
def many_lights():
    """A map whose light grid holds ~1,900 lights (over LIGHT_CUT_MIN: the light cut runs)
    and pixels that see it from every side, grazing included."""
    env = _env(F64, rows=128)
    assert env.lights(256)[0].shape[1] >= prefiltered.LIGHT_CUT_MIN
    return env, _pixels(F64)


@pytest.mark.parametrize("brdf", CUT_BRDFS, ids=repr)
def test_light_cut_within_its_tolerance(kernel, monkeypatch, many_lights, brdf):
    """Lightcuts over ~1,900 lights: at tolerance 0 the kernel equals the eager exact sum;
    above, the error falls with the tolerance, its mean stays below a quarter of it and its
    largest below 5× (each kept cluster errs by at most the tolerance of the pixel; under
    studio_small_03's 2,743 lights the mean is 0.19× and the largest 3.3× at 1e-2)."""
    env, (n, v, spec, _) = many_lights
    eager = _eager(monkeypatch, lambda: shade_prefiltered(env, brdf, n, v, spec, None, 0,
                                                          lights=True))
    exact = shade_prefiltered(env, brdf, n, v, spec, None, 0, lights=True, light_tolerance=0)
    torch.testing.assert_close(exact, eager, rtol=0, atol=1e-11 * float(eager.abs().max()))
    errors = []
    for tol in (1e-4, 1e-3, 1e-2):
        out = shade_prefiltered(env, brdf, n, v, spec, None, 0, lights=True,
                                light_tolerance=tol)
        rel = (out - exact).abs().sum(-1) / exact.abs().sum(-1)
        assert float(rel.mean()) < tol / 4 and float(rel.max()) < 5 * tol, (tol, rel.max())
        assert float(out.min()) >= 0
        errors.append(float(rel.mean()))
    assert errors[0] < errors[1] < errors[2]


def test_light_cut_float32_threads_and_bad_tolerance(kernel, many_lights):
    """The cut in float32 stays within its tolerance of the float64 exact sum, gives the
    same result on one and two threads, and a negative or NaN tolerance is refused."""
    env, (n, v, spec, _) = many_lights
    exact = shade_prefiltered(env, GGX(0.1), n, v, spec, None, 8, lights=True,
                              light_tolerance=0)
    env32 = torch_sh.Environment(env.image.float())
    args = (env32, GGX(0.1), n.float(), v.float(), spec.float(), None, 8)
    one, two = _on_one_and_two_threads(lambda: shade_prefiltered(*args, lights=True))
    assert torch.equal(one, two)
    rel = (one.double() - exact).abs().sum(-1) / exact.abs().sum(-1)
    assert float(rel.mean()) < prefiltered.LIGHT_TOLERANCE / 4
    for bad in (-1e-3, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="light_tolerance"):
            shade_prefiltered(*args, lights=True, light_tolerance=bad)
    for bad in (True, "0.01"):
        with pytest.raises(TypeError, match="light_tolerance"):
            shade_prefiltered(*args, lights=True, light_tolerance=bad)


def test_fused_path_is_taken_without_grad_and_eager_with(kernel, monkeypatch):
    env = _env(F64)
    n, v, spec, _ = _pixels(F64, N=16)
    calls = []
    real = prefiltered._light_sum
    monkeypatch.setattr(prefiltered, "_light_sum", lambda *a: calls.append(1) or real(*a))
    shade_prefiltered(env, GGX(0.3), n, v, spec, None, 4, lights=True)
    assert calls == []  # one fused pass: the eager light sum never ran
    out = shade_prefiltered(env, GGX(0.3), n.requires_grad_(), v, spec, None, 4, lights=True)
    assert calls == [1] and out.grad_fn is not None


def test_gradcheck_through_the_eager_path(kernel):
    """With inputs that require grad the eager path runs; its float64 gradients w.r.t. the
    map, the normal and the roughness are right (FIS with lights: every piece)."""
    img = torch.rand(1, 1, 8, 16, dtype=F64) + 0.1
    n = torch.nn.functional.normalize(torch.randn(3, 3, dtype=F64), dim=-1)
    v = torch.nn.functional.normalize(n + 0.3, dim=-1)
    spec = torch.ones(3, 1, dtype=F64)

    def f(image, normal, rough):
        env = torch_sh.Environment(image)
        return shade_prefiltered(env, GGX(0.5), normal, v, spec, rough, 4, lights=True)

    rough = torch.full((3,), 0.5, dtype=F64)
    assert gradcheck(f, (img.requires_grad_(), n.requires_grad_(), rough.requires_grad_()),
                     eps=1e-6, atol=1e-5)


def test_registered_ops_check_their_inputs(kernel):
    """Bad shapes reach the C++ op only through user code or torch.compile: each is a
    RuntimeError naming what was expected, never a read out of bounds."""
    ops = kernel.ops("prefiltered")
    chain = PrefilteredChain(_env(F64).image, "phong")
    levels, a1, top, B = chain.fused_args(torch.zeros(1, dtype=F64))
    d, a = torch.zeros(4, 3, dtype=F64), torch.zeros(4, dtype=F64)
    with pytest.raises(RuntimeError, match="alpha must be"):
        ops.chain_sample(d, a[:3], levels, a1, top, B)
    with pytest.raises(RuntimeError, match="at least 2 chain levels"):
        ops.chain_sample(d, a, levels[:1], a1, top, B)
    with pytest.raises(RuntimeError, match="levels"):
        ops.chain_sample(d, a, [levels[0], levels[1][:, :, :2]], a1, top, B)
    with pytest.raises(RuntimeError, match="dtype"):
        ops.chain_sample(d.float(), a.float(), levels, a1, top, B)
    with pytest.raises(RuntimeError, match="must divide"):
        ops.chain_sample(d, a, levels, a1, top, 4)
    F = torch.eye(3, dtype=F64).expand(4, 3, 3).contiguous()
    args = (F, a, a + 1, a, torch.ones(4, 3, 2, dtype=F64), torch.ones(4, 2, dtype=F64),
            torch.zeros(2, 2, dtype=F64), levels, a1, top, B, 0, 0.0, 1.0,
            torch.zeros(B, 0, 3, dtype=F64), torch.zeros(B, 0, 3, dtype=F64), 0.0)
    ops.fis_forward(*args)  # the valid call
    bad = list(args)
    bad[11] = 7
    with pytest.raises(RuntimeError, match="lobe"):
        ops.fis_forward(*bad)
    bad = list(args)
    bad[5] = torch.ones(4, 1, dtype=F64)  # GGX has two parts
    with pytest.raises(RuntimeError, match="dfg"):
        ops.fis_forward(*bad)
    bad = list(args)
    bad[15] = torch.zeros(B, 5, 3, dtype=F64)  # 5 light powers for 0 directions
    with pytest.raises(RuntimeError, match="lights"):
        ops.fis_forward(*bad)
    bad = list(args)
    bad[16] = -1.0
    with pytest.raises(RuntimeError, match="light_tol"):
        ops.fis_forward(*bad)


def test_chains_and_dfg_tables_are_kept_on_disk(tmp_path, monkeypatch):
    """A second Environment of the same map reads its chain back from the disk cache
    (no level is recomputed), equal to the first; a damaged file is rebuilt; the cache
    can be turned off."""
    from torch_sh import environment

    monkeypatch.setenv("TORCH_SH_CACHE_DIR", str(tmp_path))
    img = _env(F64, B=1, rows=16).image
    first = torch_sh.Environment(img.clone()).chain("phong", residual=True)
    files = sorted(tmp_path.glob("chain-*.pt"))
    assert len(files) == 1
    calls = []
    real = environment._prefilter_level
    monkeypatch.setattr(environment, "_prefilter_level",
                        lambda *a, **k: calls.append(1) or real(*a, **k))
    second = torch_sh.Environment(img.clone()).chain("phong", residual=True)
    assert calls == [] and all(torch.equal(a, b) for a, b in zip(first.levels, second.levels))
    other = img.clone()
    other[0, 0, 0, 0] += 1  # another map: another key
    torch_sh.Environment(other).chain("phong", residual=True)
    assert calls and len(list(tmp_path.glob("chain-*.pt"))) == 2
    files[0].write_bytes(b"not a tensor file")
    calls.clear()
    third = torch_sh.Environment(img.clone()).chain("phong", residual=True)
    assert calls and all(torch.equal(a, b) for a, b in zip(first.levels, third.levels))
    monkeypatch.setenv("TORCH_SH_CACHE_DIR", "off")
    for f in tmp_path.glob("*.pt"):
        f.unlink()
    torch_sh.Environment(img.clone()).chain("ggx")
    assert not list(tmp_path.glob("*.pt"))


def test_measured_times_are_shared_by_processes_through_the_disk_cache(tmp_path, monkeypatch):
    """The planner's times are measured once per machine: another process (here: the
    per-process table cleared) reads the same time from the disk cache instead of measuring
    again, so ranks and resumed runs rank the candidates alike (measured times of one
    candidate differed up to 15x between processes on a loaded machine, and two ranks of a
    relight job picked different methods). Processes asking at once wait for the first
    one's measurement (a lock file beside the entry)."""
    import multiprocessing

    from torch_sh.shading import plan
    from torch_sh.shading.methods import Pixels

    monkeypatch.setenv("TORCH_SH_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(plan, "_TIMES", {})
    env = _env(F32, B=1, rows=16)
    n = torch.nn.functional.normalize(torch.randn(8, 3), dim=-1)
    px = Pixels(n, n, torch.ones(8, 3), None, BRDFTexture(GGX(0.3), 2, resolution=4), env, 2)
    mp = plan.MaterialPlan(None, "fis", samples=4)
    calls = []
    real = plan._measure
    monkeypatch.setattr(plan, "_measure", lambda *a: calls.append(1) or real(*a))
    t = plan.measure_ms(mp, px)
    assert calls == [1] and len(list(tmp_path.glob("plan-ms-*.pt"))) == 1
    plan._TIMES.clear()                       # as in another process
    assert plan.measure_ms(mp, px) == t and calls == [1]
    plan._TIMES.clear()
    assert plan.measure_ms(plan.MaterialPlan(None, "fis", samples=16), px) > 0
    assert calls == [1, 1]                     # another candidate: measured
    with multiprocessing.get_context("spawn").Pool(2) as pool:  # real processes
        assert pool.map(_cached_time, [(str(tmp_path), t)] * 2) == [True, True]
    monkeypatch.setenv("TORCH_SH_CACHE_DIR", "off")
    plan._TIMES.clear()
    plan.measure_ms(mp, px)
    assert calls == [1, 1, 1]


def _cached_time(args):
    """In a fresh process: the time of ``fis(4)`` is the one cached in ``folder``."""
    import os

    folder, expected = args
    os.environ["TORCH_SH_CACHE_DIR"] = folder
    torch.manual_seed(0)
    from torch_sh.shading import plan
    from torch_sh.shading.methods import Pixels

    env = _env(F32, B=1, rows=16)
    n = torch.nn.functional.normalize(torch.randn(8, 3), dim=-1)
    px = Pixels(n, n, torch.ones(8, 3), None, BRDFTexture(GGX(0.3), 2, resolution=4), env, 2)
    return plan.measure_ms(plan.MaterialPlan(None, "fis", samples=4), px) == expected
