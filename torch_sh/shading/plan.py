"""Shading plans: what :class:`~torch_sh.shading.DeferredShader` evaluates, inspectable first.

:class:`ShadingPlan` (covered pixels by tiles, the diffuse term) and, for glossy pixels,
:class:`SpecularPlan` of :class:`SpecularGroup` (pixels grouped by G-buffer element and
material, each with the SH order chosen from the BRDF texture's band limit) and, once a
lighting is known, a :class:`MaterialPlan` per material: the cheapest method (SH at an
order, split-sum, or split-sum refined by k importance samples) whose error, measured on
probe pixels of the material against a converged reference, meets the tolerance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import torch
from torch import Tensor

from .gbuffer import GBuffer, _view_dirs

__all__ = ["ShadingPlan", "SpecularPlan", "SpecularGroup", "MaterialPlan", "method_cost",
           "mean_relative_error", "choose_method", "plan_material", "measure_ms", "SH_ORDERS",
           "SH_ORDER_CAP", "FIS_SAMPLES"]


@dataclass(frozen=True, repr=False, eq=False)
class ShadingPlan:
    """What :class:`DeferredShader` will evaluate for a G-buffer (inspect before running).

    The flat pixels (``H·W``) of each G-buffer element ``b`` are cut into tiles of
    ``_TILE`` pixels. ``runs[b]`` lists the ``(start, stop)`` spans of fully covered tiles
    (merged; shaded in place, no copies); ``index[b]`` holds the flat indices ``(N_b,)`` of
    the covered pixels of partly covered tiles (gathered, shaded, scattered), or ``None``.
    Pixels of empty tiles, and masked pixels of partly covered ones, are never evaluated:
    ``pixels_shaded`` (= the number of True mask pixels) is exactly the work done per
    paired lighting. ``terms`` lists the effects present (``("diffuse",)`` or ``()``).

    A plan is made for one G-buffer's pixels and serves many lightings (see
    :meth:`~torch_sh.shading.DeferredShader.forward` for which). ``mask`` is a copy of the
    mask it was made from (None: none); the shader refuses the plan for a G-buffer whose
    mask differs (changed in place, or another G-buffer's), so that no path shades a stale
    mask. The glossy pixels and their materials (:class:`SpecularPlan`) are fixed when the
    plan is made: after changing ``specular``, ``normal`` or ``material``, plan again.

    Example: a 4×4 G-buffer whose mask covers its top half: 8 of 16 pixels are shaded,
    gathered from the one partly covered tile:

        >>> import torch_sh
        >>> n = torch.zeros(1, 3, 4, 4, dtype=torch.float64)
        >>> mask = torch.zeros(1, 1, 4, 4, dtype=torch.bool)
        >>> mask[..., :2, :] = True
        >>> g = torch_sh.GBuffer(normal=n + torch.tensor([0.0, 0, 1])[:, None, None],
        ...                      albedo=torch.ones_like(n), mask=mask)
        >>> torch_sh.DeferredShader().plan(g)
        ShadingPlan(batch=1, size=(4, 4), terms=('diffuse',), pixels_shaded=8/16, gathered=8,
                    dense=False)
    """

    batch: int
    height: int
    width: int
    terms: tuple
    runs: tuple
    index: tuple
    pixels_total: int
    pixels_shaded: int
    specular: SpecularPlan | None = None
    mask: Tensor | None = None  # (B, 1, H, W) copy of the mask planned for

    @property
    def dense(self) -> bool:
        """Every pixel shaded, in place."""
        full = ((0, self.height * self.width),)
        return all(r == full for r in self.runs) and all(i is None for i in self.index)

    def __repr__(self) -> str:
        gathered = sum(0 if i is None else i.numel() for i in self.index)
        text = (f"ShadingPlan(batch={self.batch}, size=({self.height}, {self.width}), "
                f"terms={self.terms}, pixels_shaded={self.pixels_shaded}/{self.pixels_total}, "
                f"gathered={gathered}, dense={self.dense})")
        return text if self.specular is None else f"{text}\n  {self.specular!r}"

    @property
    def cost(self) -> dict:
        """Estimated work: pixels per term and multiply–adds of the specular term."""
        out = {"diffuse_pixels": self.pixels_shaded if "diffuse" in self.terms else 0}
        if self.specular is not None:
            out.update(self.specular.cost)
        return out


_TILE = 2048  # pixels per tile of the plan


def _make_plan(normal: Tensor | None, albedo: Tensor | None, mask: Tensor | None,
               B: int, H: int, W: int) -> ShadingPlan:
    terms = ("diffuse",) if albedo is not None else ()
    if terms and normal is None:
        raise ValueError("the diffuse term needs GBuffer.normal")
    HW = H * W
    total = B * HW
    kept = None if mask is None else mask.detach().clone()
    if not terms:
        return ShadingPlan(B, H, W, (), ((),) * B, (None,) * B, total, 0, mask=kept)
    if mask is None or total == 0:  # no mask, or nothing to cover (B, H or W is 0)
        return ShadingPlan(B, H, W, terms, (((0, HW),),) * B, (None,) * B, total, total,
                           mask=kept)
    T = _TILE
    nt = -(-HW // T)
    flat = mask.reshape(B, HW)
    if nt * T != HW:
        flat = torch.cat([flat, flat.new_zeros(B, nt * T - HW)], 1)
    tiles = flat.view(B, nt, T)
    per_tile = tiles.sum(-1)                                          # (B, nt)
    size = torch.full((nt,), T, device=mask.device)
    size[-1] = HW - (nt - 1) * T
    full, empty = per_tile == size, per_tile == 0
    counts = per_tile.sum(1).tolist()
    runs, index = [], []
    for b in range(B):
        if counts[b] == HW:
            runs.append(((0, HW),))
            index.append(None)
            continue
        spans, start = [], None
        for t, f in enumerate(full[b].tolist() + [False]):
            if f and start is None:
                start = t
            elif not f and start is not None:
                spans.append((start * T, min(t * T, HW)))
                start = None
        runs.append(tuple(spans))
        mixed = (~full[b] & ~empty[b]).nonzero().squeeze(1)
        if mixed.numel():
            row, col = tiles[b, mixed].nonzero().unbind(1)
            index.append(mixed[row] * T + col)
        else:
            index.append(None)
    return ShadingPlan(B, H, W, terms, tuple(runs), tuple(index), total, int(sum(counts)),
                       mask=kept)


def _check_mask(plan: ShadingPlan, mask: Tensor | None) -> None:
    """ValueError unless ``mask`` (a G-buffer's, or None) covers the pixels ``plan`` was made
    for (None and an all-True mask cover the same)."""
    a, b = plan.mask, mask
    if a is None and b is None:
        return
    if a is None or b is None:
        m = a if b is None else b
        differ = int((~m).sum())
    else:
        differ = int((a != b).sum())
    if differ:
        raise ValueError(f"plan was made for another mask ({differ} pixels differ; changed in "
                         "place?): plan again with shader.plan(gbuffer, lighting)")


@dataclass(frozen=True, eq=False)
class SpecularGroup:
    """Glossy pixels of one G-buffer element sharing a BRDF texture and an SH order.

    Example (a group as a :class:`SpecularPlan` lists it; index: flat pixel indices):
        >>> SpecularGroup(batch_index=0, material=2, l_max=6, index=torch.arange(16))
        (b=0, material=2, l_max=6, pixels=16)
    """

    batch_index: int
    material: int | None
    l_max: int
    index: Tensor  # flat pixel indices (N,)

    def __repr__(self) -> str:
        m = "all" if self.material is None else self.material
        return (f"(b={self.batch_index}, material={m}, l_max={self.l_max}, "
                f"pixels={self.index.numel()})")


@dataclass(frozen=True, repr=False, eq=False)
class SpecularPlan:
    """The specular term of a :class:`ShadingPlan`: which pixels, which BRDF, which order.

    ``groups`` are the glossy pixels (covered, non-zero specular weight, with a BRDF)
    grouped by G-buffer element and material; ``orders`` maps material → SH order chosen
    from the BRDF texture's band limit at the shader's ``tolerance`` (capped by the
    shader's ``l_max``); ``grazing`` counts views below the surface (clamped to the
    horizon); ``textures`` maps material → the :class:`torch_sh.brdf.BRDFTexture` used;
    ``saturated`` lists the materials whose band limit reached the texture's own ``l_max``
    (the lobe may need more bands than it holds: raise ``texture_l_max``).

    Example: the demo scene's plastic sphere (material 2) with a Phong lobe under order-6
    SH lighting. Its 16 glossy pixels are grouped at the order of the texture's band limit
    (6; ``saturated``: that is the texture's own ``l_max``), and the planner then picks
    order 4, the fastest whose predicted error (0.39 %) is within the 2 % tolerance (its
    measured time, ms per megapixel, follows):

        >>> import torch_sh
        >>> s = torch_sh.scenes.sphere_scene(12, 16, dtype=torch.float64)
        >>> g = torch_sh.GBuffer(**{k: s[k] for k in ("normal", "view", "specular", "material")})
        >>> shader = torch_sh.DeferredShader(brdf={2: torch_sh.Phong(4.0)}, texture_l_max=6,
        ...                                  texture_resolution=8)
        >>> shader.plan(g, torch_sh.scenes.random_bandlimited(6)[None]).specular
        SpecularPlan(pixels=16, orders={2: 6}, grazing=0,
                     groups=[(b=0, material=2, l_max=6, pixels=16)], saturated=[2])
            (material=2: sh(l_max=4, window=None), predicted error 0.39%, ... ms/Mpixel)
    """

    groups: tuple
    orders: dict
    textures: dict
    pixels: int
    grazing: int
    saturated: tuple = ()
    methods: dict | None = None  # material → MaterialPlan (planned against a lighting)

    @property
    def cost(self) -> dict:
        """Estimated multiply–adds: per pixel and BRDF part, two quarter-turn GEMMs
        (``2 Σ(2l+1)²``) and three turns about z (``6K``) bring the BRDF vector into the
        world (:func:`torch_sh.shading.sh_specular.rotate_to_world`); then ``K`` per colour
        channel."""
        rot = dot = 0
        for g in self.groups:
            K = (g.l_max + 1) ** 2
            P = self.textures[g.material].parts
            rot += g.index.numel() * P * (2 * sum((2 * l + 1) ** 2 for l in range(g.l_max + 1))
                                          + 6 * K)
            dot += g.index.numel() * P * K
        return {"specular_pixels": self.pixels, "texture_lookups": self.pixels,
                "rotation_madds": rot, "dot_madds_per_channel": dot}

    def __repr__(self) -> str:
        text = (f"SpecularPlan(pixels={self.pixels}, orders={self.orders}, "
                f"grazing={self.grazing}, groups={list(self.groups)}"
                + (f", saturated={list(self.saturated)}" if self.saturated else "") + ")")
        if self.methods:
            text += "".join(f"\n    {m!r}" for m in self.methods.values())
        return text


def _material_ids(material: Tensor, glossy: Tensor) -> Tensor:
    """Integer ids ``(B, H, W)`` of a material field; at glossy pixels a float id must be an
    integer to 1e-3 (as :mod:`torch_sh.data` reads them), else ValueError (NaN matched no
    material, 2.4 material 2, 1e30 an overflowed int)."""
    if not material.is_floating_point():
        return material.long()
    r = material.round()
    bad = glossy & ~((material - r).abs() <= 1e-3) | glossy & (r.abs() > 2.0 ** 53)
    if bool(bad.any()):
        raise ValueError(f"GBuffer.material must hold integer ids, got {int(bad.sum())} glossy "
                         f"pixels with others, such as {material[bad][:3].tolist()}")
    return torch.where(glossy, r, -1).long()


def _make_specular_plan(gbuffer: GBuffer, textures: dict, tolerance: float,
                        l_cap: int | None, camera_origin) -> SpecularPlan | None:
    """Group the glossy pixels; ``textures`` maps material id (or None: every pixel) →
    texture. Returns None when the scene has no glossy pixel (no texture, no rotation)."""
    view = _view_dirs(gbuffer, camera_origin)
    if not textures or gbuffer.specular is None or gbuffer.normal is None:
        return None
    if view is None:
        raise ValueError("the specular term needs GBuffer.view, or GBuffer.position and the "
                         "shader's camera_origin")
    B, (H, W) = gbuffer.batch, gbuffer.size
    glossy = (gbuffer.specular.detach() != 0).any(1)                         # (B, H, W)
    if gbuffer.mask is not None:
        glossy &= gbuffer.mask[:, 0]
    glossy &= (gbuffer.normal.detach() != 0).any(1)
    if None not in textures:
        if gbuffer.material is None:
            raise ValueError("the shader's BRDFs are given per material id: GBuffer.material "
                             "is required")
        mat = _material_ids(gbuffer.material.detach()[:, 0], glossy)
    orders, saturated = {}, []
    for key, tex in textures.items():
        order = tex.band_limit(tolerance)
        if order >= tex.l_max:
            saturated.append(key)
        orders[key] = order if l_cap is None else min(order, l_cap)
    groups, count = [], 0
    flat = glossy.reshape(B, H * W)
    for b in range(B):
        for key in textures:
            sel = flat[b] if key is None else flat[b] & (mat[b].reshape(-1) == key)
            idx = sel.nonzero().squeeze(1)
            if idx.numel():
                groups.append(SpecularGroup(b, key, orders[key], idx))
                count += idx.numel()
    if not groups:
        return None
    n, v = gbuffer.normal.detach(), view.detach()
    nv = (n * v).sum(1).reshape(B, -1)  # v broadcasts over B when one view serves all
    grazing = int(sum(((nv[g.batch_index, g.index]) < 0).sum() for g in groups))
    return SpecularPlan(tuple(groups), orders, dict(textures), count, grazing, tuple(saturated))


# ----------------------------------------------------------------------------- methods
#: Candidate SH orders of the planner (the texture's order grows to what the tolerance
#: needs, up to :data:`SH_ORDER_CAP`), and FIS sample counts.
SH_ORDERS = (2, 4, 6, 8, 12, 16)
SH_ORDER_CAP = 16
FIS_SAMPLES = (4, 16, 64, 256)
#: Samples of the planner's reference (FIS, converged to ~1 % on real HDR maps) and probes.
REFERENCE_SAMPLES = 4096
PROBES = 64


@dataclass(frozen=True)
class MaterialPlan:
    """How one material's glossy pixels are shaded, and what that is predicted to cost.

    ``method``: ``"sh"`` (BRDF SH texture at order ``l_max``, lighting windowed by
    ``window``), ``"split_sum"`` or ``"fis"`` (prefiltered environment, ``samples``
    importance samples). ``predicted_error``: mean relative error of this method on probe
    pixels of the material against the planner's reference (None where there is no
    reference: SH coefficients as lighting, see :func:`choose_method`).
    ``cost``: estimated multiply–adds per pixel (:func:`method_cost`).
    ``candidates``: every ``(name, predicted error, cost)`` the planner scored.

    Example (as ``print(plan)`` shows it: split-sum, 1 % mean error, 84 multiply–adds;
    :attr:`label` is the short name the benchmarks and the report print):
        >>> MaterialPlan(2, "split_sum", predicted_error=0.01, cost=method_cost("split_sum"))
        (material=2: split_sum, predicted error 1.00%, ~84 madds/pixel)
        >>> MaterialPlan(1, "fis", samples=256, lights=True).label
        'FIS k=256 + lights'
    """

    material: int | None
    method: str
    l_max: int | None = None
    window: str | None = None
    samples: int = 0
    predicted_error: float | None = None
    cost: float = 0.0
    meets_tolerance: bool = True
    candidates: tuple = ()
    lights: bool = False  # the residual map plus its brightest texels as point lights
    time_ms: float | None = None  # measured ms per megapixel (:func:`measure_ms`)

    @property
    def label(self) -> str:
        """Short name: ``"SH l=8"`` (``" Hann"`` when windowed), ``"split-sum"``,
        ``"FIS k=256"`` (``" + lights"`` with point lights)."""
        if self.method == "sh":
            return f"SH l={self.l_max}" + (" Hann" if self.window else "")
        lights = " + lights" if self.lights else ""
        if self.method == "split_sum":
            return "split-sum" + lights
        return f"FIS k={self.samples}" + lights

    def __repr__(self) -> str:
        m = "all" if self.material is None else self.material
        detail = {"sh": f"l_max={self.l_max}, window={self.window}",
                  "split_sum": "lights" if self.lights else "",
                  "fis": f"samples={self.samples}" + (", lights" if self.lights else "")
                  }[self.method]
        err = "?" if self.predicted_error is None else f"{100 * self.predicted_error:.2f}%"
        speed = (f"~{self.cost:.0f} madds/pixel" if self.time_ms is None
                 else f"{self.time_ms:.3g} ms/Mpixel")
        return (f"(material={m}: {self.method}{'(' + detail + ')' if detail else ''}, "
                f"predicted error {err}, {speed}"
                + ("" if self.meets_tolerance else ", TOLERANCE NOT MET") + ")")


def method_cost(method: str, *, l_max: int = 0, samples: int = 0, parts: int = 1,
                channels: int = 3, lights: int = 0) -> float:
    """Estimated multiply–adds per pixel. SH: two quarter-turn GEMMs and three z-turns per
    part (``2 Σ(2l+1)² + 6K``), ``K`` per part and channel, a texture read (``4 P K``).
    Split-sum: a trilinear chain read (``8 C``), the DFG read and frame (~60). FIS: per
    sample, lobe sampling and weights (~80) and a trilinear read (``8 C``); with
    ``lights`` point lights, per light a frame change and BRDF evaluation (~40 + P C).

    Example: split-sum ``60 + 8·3``; SH at order 2 ``2·(1+9+25) + 6·9 + 9·3 + 4·9``;
    16 importance samples ``60 + 16·(80 + 8·3)``:

        >>> method_cost("split_sum"), method_cost("sh", l_max=2), method_cost("fis", samples=16)
        (84.0, 187.0, 1724.0)
    """
    if method == "sh":
        K = (l_max + 1) ** 2
        rot = 2 * sum((2 * l + 1) ** 2 for l in range(l_max + 1)) + 6 * K
        return float(parts * (rot + K * channels + 4 * K))
    if method == "split_sum":
        return float(60 + 8 * channels + lights * (40 + parts * channels))
    return float(60 + samples * (80 + 8 * channels) + lights * (40 + parts * channels))


def mean_relative_error(pred: Tensor, ref: Tensor) -> float:
    """Mean over pixels of ``|Σ_c pred − Σ_c ref| / Σ_c ref`` (``(…, N, C)`` tensors; pixels
    whose reference is non-finite (a NaN input) or below 1e-9 of the largest are skipped;
    a non-finite prediction where the reference is finite counts as an infinite error).

    Example: 10 % too bright everywhere:
        >>> ref = torch.ones(4, 3, dtype=torch.float64)
        >>> round(mean_relative_error(1.1 * ref, ref), 12)
        0.1
    """
    p, r = pred.detach().sum(-1).reshape(-1), ref.detach().sum(-1).reshape(-1)
    finite = torch.isfinite(r)
    top = torch.where(finite, r.abs(), 0).max() if r.numel() else r.new_zeros(())
    keep = finite & (r > 1e-9 * top.clamp_min(1e-300))
    if not bool(keep.any()):
        return 0.0
    err = torch.where(torch.isfinite(p), (p - r).abs(), math.inf)[keep] / r[keep]
    return float(err.mean())


def choose_method(candidates: list, tolerance: float, material) -> MaterialPlan:
    """The fastest candidate whose predicted error meets ``tolerance`` (by measured
    ``time_ms`` where every such candidate has one, else by estimated ``cost``); else the
    most accurate (flagged ``meets_tolerance=False``). ``candidates``: ``(MaterialPlan, …)``
    with errors (and costs or times) filled.

    Example: SH at order 4 (5 %) misses a 2 % tolerance, split-sum (1 %) meets it; at
    0.1 % nothing does and the most accurate is flagged:

        >>> c = [MaterialPlan(2, "sh", l_max=4, predicted_error=0.05, cost=655.0),
        ...      MaterialPlan(2, "split_sum", predicted_error=0.01, cost=84.0)]
        >>> choose_method(c, 0.02, 2)
        (material=2: split_sum, predicted error 1.00%, ~84 madds/pixel)
        >>> choose_method(c, 0.001, 2).meets_tolerance
        False
    """
    ok = [c for c in candidates if c.predicted_error is not None
          and c.predicted_error <= tolerance]
    table = tuple((_name(c), c.predicted_error, c.cost, c.time_ms) for c in candidates)
    if ok:
        timed = all(c.time_ms is not None for c in ok)
        best = min(ok, key=lambda c: (c.time_ms if timed else c.cost, c.predicted_error))
        met = True
    else:
        scored = [c for c in candidates if c.predicted_error is not None]
        best = min(scored or candidates, key=lambda c: (
            c.predicted_error if c.predicted_error is not None else 0, c.cost))
        met = best.predicted_error is None
    return MaterialPlan(material, best.method, best.l_max, best.window, best.samples,
                        best.predicted_error, best.cost, met, table, best.lights, best.time_ms)


def _name(c) -> str:
    if c.method == "sh":
        return f"sh(l={c.l_max}{', ' + c.window if c.window else ''})"
    if c.method == "split_sum":
        return "split_sum" + ("(lights)" if c.lights else "")
    return f"fis({c.samples}{', lights' if c.lights else ''})"


# ----------------------------------------------------------------------------- planner
#: Pixels each candidate is timed on (the probes, replicated), and runs (the fastest
#: counts: the least disturbed by other work on the machine).
TIMING_PIXELS, TIMING_RUNS = 1024, 2
_TIMES: dict = {}  # candidate's cost key → ms per megapixel, once per process


def _light_count(px) -> int:
    """Point lights the map's light grid holds for these pixels' sharpest lobe."""
    from .prefiltered import equivalent_alpha, light_rows

    a = equivalent_alpha(px.brdf, px.roughness)
    a = a if isinstance(a, Tensor) else torch.full((1,), a)
    return px.lighting.lights(light_rows(px.brdf, a))[0].shape[1]


def _timing_key(mp: MaterialPlan, px) -> tuple:
    tex, env = px.texture, px.lighting
    lights = _light_count(px) if mp.lights else 0
    batch = env.batch if hasattr(env, "batch") and not isinstance(env, Tensor) else env.shape[0]
    return (mp.method, mp.l_max, mp.window, mp.samples, lights, type(px.brdf).__name__,
            tex.parts, tex.roughness_values is not None, px.specular.shape[1], batch,
            px.normal.dtype, px.normal.device.type, torch.get_num_threads())


def _machine() -> str:
    """What a measured time also depends on: the CPU, torch, and whether the fused
    kernels run."""
    import platform

    from .. import _fused

    cpu = platform.processor()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            cpu = next((line for line in fh if line.startswith("model name")), cpu)
    except OSError:
        pass
    fused = [_fused.available(f) for f in ("prefiltered", "glossy")]
    return f"|{cpu.strip()}|{platform.machine()}|{torch.__version__}|{fused}"


def _measure(mp: MaterialPlan, px) -> float:
    import time

    from .methods import shade

    N = px.normal.shape[0]
    big = px.take(torch.arange(TIMING_PIXELS, device=px.normal.device) % max(N, 1))
    with torch.no_grad():
        shade(mp, big)
        best = math.inf
        for _ in range(TIMING_RUNS):
            t0 = time.perf_counter()
            shade(mp, big)
            best = min(best, time.perf_counter() - t0)
    return best * 1e3 * 1e6 / TIMING_PIXELS


#: The code a measured time depends on (its disk-cache entries are keyed by their source).
_TIMED_SOURCES = [Path(__file__).parent / f for f in (
    "plan.py", "prefiltered.py", "sh_specular.py", "methods/sh.py", "methods/split_sum.py",
    "methods/fis.py")] + [Path(__file__).parents[1] / "csrc" / f
                          for f in ("prefiltered.cpp", "glossy.cpp")]


def measure_ms(mp: MaterialPlan, px) -> float:
    """Measured time of a candidate, ms per megapixel: its method shading ``px`` (a
    :class:`~torch_sh.shading.methods.Pixels`) replicated to :data:`TIMING_PIXELS`, the
    fastest of :data:`TIMING_RUNS` runs after a warm-up (which builds what the method
    reads: chains, SH, textures). Cached by what the time depends on (method, order,
    samples, light count, BRDF family, channels, batch, dtype, threads; the CPU, torch and
    the code), not by the map or the pixels: per process and in the disk cache
    (:mod:`torch_sh._diskcache`), so that every process on a machine — the ranks of a
    relight job, a resumed run — gets the same times and picks the same methods.

    Example: split-sum is timed once; a second material of the same kind reuses it:
        >>> import torch, torch_sh
        >>> from torch_sh.shading.methods import Pixels
        >>> env = torch_sh.Environment(torch.ones(3, 16, 32))
        >>> n = torch.tensor([[0.0, 0.0, 1.0]])
        >>> px = Pixels(n, n, torch.ones(1, 3), None,
        ...             torch_sh.BRDFTexture(torch_sh.GGX(0.3), 2, resolution=4), env, 2)
        >>> mp = MaterialPlan(None, "split_sum")
        >>> t = measure_ms(mp, px)
        >>> t > 0, measure_ms(mp, px) == t
        (True, True)
    """
    key = _timing_key(mp, px)
    if key not in _TIMES:
        from .. import _diskcache

        if len(_TIMES) > 4096:
            _TIMES.clear()
        _TIMES[key] = float(_diskcache.cached(
            "plan-ms", repr(key) + _machine(), _TIMED_SOURCES,
            lambda: torch.tensor(_measure(mp, px), dtype=torch.float64), lock=True))
    return _TIMES[key]


def plan_material(px, tolerance: float) -> tuple[MaterialPlan, bool]:
    """The :class:`MaterialPlan` of one material from its probe pixels ``px``
    (:class:`~torch_sh.shading.methods.Pixels`): every method's candidates
    (:func:`torch_sh.shading.methods.candidates`) scored by :func:`mean_relative_error`
    against a converged reference — FIS with :data:`REFERENCE_SAMPLES` samples (lights
    apart, every one summed exactly, where the light grid resolves the lobe: a candidate's
    light-cut error counts) under an Environment, else SH at the
    full order — then those within ``tolerance`` timed (:func:`measure_ms`), and the
    fastest chosen (:func:`choose_method`). Returns the plan and whether the lobe needs
    more SH bands than SH-coefficient lighting holds.

    Example: a GGX 0.3 lobe under a sky map, 2 % tolerance:
        >>> import torch, torch_sh
        >>> from torch_sh.shading.methods import Pixels
        >>> sky = torch_sh.Environment(torch_sh.scenes.procedural_sky(32, 64))
        >>> n = torch.nn.functional.normalize(torch.randn(16, 3), dim=-1)
        >>> tex = torch_sh.BRDFTexture(torch_sh.GGX(0.3), 8, resolution=8)
        >>> mp, _ = plan_material(Pixels(n, n, torch.ones(16, 3), None, tex, sky, 8), 0.02)
        >>> mp.meets_tolerance, mp.time_ms > 0
        (True, True)
    """
    from .methods import candidates, shade
    from .prefiltered import shade_prefiltered, supports

    env_like = not isinstance(px.lighting, Tensor)
    beyond = False
    with torch.no_grad():
        if env_like and supports(px.brdf):
            ref = shade_prefiltered(px.lighting, px.brdf, px.normal, px.view, px.specular,
                                    px.roughness, REFERENCE_SAMPLES, lights=px.lights_ok,
                                    light_tolerance=0.0)[:1]
        else:
            from .methods import sh

            top = px.cap if env_like else min(px.cap, sh.lighting_order(px.lighting))
            ref = sh.shade(MaterialPlan(px.material, "sh", top), px)[:1]
            beyond = not env_like and px.texture.band_limit(tolerance ** 2) > top
        scored = []
        for c in candidates(px):
            err = mean_relative_error(shade(c, px)[:1], ref)
            P, C = px.texture.parts, px.specular.shape[1]
            cost = method_cost(c.method, l_max=c.l_max or 0, samples=c.samples, parts=P,
                               channels=C, lights=_light_count(px) if c.lights else 0)
            scored.append(replace(c, predicted_error=err, cost=cost))
        scored = [replace(c, time_ms=measure_ms(c, px)) if c.predicted_error <= tolerance
                  else c for c in scored]
    return choose_method(scored, tolerance, px.material), beyond
