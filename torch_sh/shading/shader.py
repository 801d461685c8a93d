"""The deferred shader: :class:`DeferredShader` (G-buffer + SH lighting → image).

It plans (:mod:`torch_sh.shading.plan`), then executes the plan: the diffuse term of
:mod:`torch_sh.shading.diffuse` and the glossy term of :mod:`torch_sh.shading.sh_specular`.
"""

from __future__ import annotations

import math
import numbers
import threading
import warnings
import weakref
from dataclasses import replace

import torch
from torch import Tensor, nn

from .._cache import tensor_version
from .._checks import (
    check_choice,
    check_float_tensor,
    check_l_max,
    check_same_dtype,
    compute_dtype,
    l_max_of,
)
from ..basis import normalize_dirs
from ..brdf import BRDF, GGX, BRDFTexture
from ..convolution import irradiance
from ..environment import Environment
from . import plan as _plan
from .diffuse import BACKENDS, _bcast, _shade
from .gbuffer import GBuffer, _check_origin, _view_dirs
from .methods import Pixels
from .methods import shade as shade_method
from .methods.sh import lighting_order as l_max_of_lighting
from .plan import ShadingPlan, _check_mask, _make_plan, _make_specular_plan

#: Roughness nodes of the SH texture of a GGX material with a per-pixel roughness map.
TEXTURE_ROUGHNESS = (0.05, 0.1, 0.15, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.85, 1.0)

__all__ = ["DeferredShader", "TEXTURE_ROUGHNESS"]

_FLOAT_FIELDS = ("normal", "albedo", "specular", "roughness", "view", "position", "tangent")
_ENVIRONMENTS_F32: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
_ENVIRONMENTS_LOCK = threading.Lock()


def _in_compute_dtype(gbuffer: GBuffer, lighting):
    """Dtype policy of a shader call: the G-buffer's float fields and the lighting (SH
    coefficients or an Environment's map) share one dtype, else TypeError naming both.
    Returns ``(gbuffer, lighting, dtype)``, with float32 copies for float16/bfloat16 (a
    half Environment's float32 twin is kept while the Environment lives, rebuilt when its
    map changes: another tensor, or the same one changed in place)."""

    env = isinstance(lighting, Environment)
    light = lighting.image if env else lighting if isinstance(lighting, Tensor) else None
    dt = check_same_dtype(*((f"GBuffer.{k}", getattr(gbuffer, k)) for k in _FLOAT_FIELDS),
                          ("lighting", light))
    if dt is None or compute_dtype(dt) == dt:
        return gbuffer, lighting, dt
    cdt = compute_dtype(dt)
    gbuffer = replace(gbuffer, **{k: getattr(gbuffer, k).to(cdt) for k in _FLOAT_FIELDS
                                  if getattr(gbuffer, k) is not None})
    if env:  # the twin is kept by the map it copies and its version counter, as the
        image = lighting.image  # Environment's own caches; with a graph, one per call
        live = image.requires_grad and torch.is_grad_enabled()
        with _ENVIRONMENTS_LOCK:
            held = None if live else _ENVIRONMENTS_F32.get(lighting)
            if held is None or held[0] is not image or held[1] != tensor_version(image):
                held = (image, tensor_version(image), lighting.to(cdt))
                if not live:
                    _ENVIRONMENTS_F32[lighting] = held
        lighting = held[2]
    elif light is not None:
        lighting = lighting.to(cdt)
    return gbuffer, lighting, dt


def _check_pairing(gb: GBuffer, lighting, glossy: bool) -> None:
    """A lighting that can shade ``gb``: SH coefficients ``(B_l, C, K)`` (K a square) or an
    Environment, whose batch broadcasts with the G-buffer's and whose C channels are the
    albedo's and (``glossy``) 1 or C of the specular's; else one ValueError line."""
    if isinstance(lighting, Environment):
        (Bl, C), what = (lighting.batch, lighting.channels), "the Environment"
    else:
        if lighting.ndim != 3:
            raise ValueError(f"lighting must be a torch_sh.Environment or SH coefficients "
                             f"(B or 1, C, K), got shape {tuple(lighting.shape)}")
        l_max_of(lighting.shape[-1], "lighting")
        (Bl, C), what = lighting.shape[:2], "the lighting"
    B = gb.batch
    if Bl != B and 1 not in (Bl, B):
        raise ValueError(f"{what} has batch {Bl}, the G-buffer {B}: they must be equal, or "
                         "one of them 1")
    if gb.albedo is not None and gb.albedo.shape[1] != C:
        raise ValueError(f"GBuffer.albedo has {gb.albedo.shape[1]} channels, {what} {C}: "
                         "they must be equal")
    if glossy and gb.specular is not None and gb.specular.shape[1] not in (1, C):
        raise ValueError(f"GBuffer.specular must have 1 or {C} channels ({what}'s), got "
                         f"{gb.specular.shape[1]}")


def _check_methods(methods: dict, lighting) -> None:
    """ValueError unless ``lighting`` can run every planned method: the prefiltered ones
    need an Environment, SH at order L coefficients holding L."""
    if isinstance(lighting, Environment):
        return
    top = l_max_of_lighting(lighting)
    for mp in methods.values():
        m = "all" if mp.material is None else mp.material
        if mp.method != "sh":
            raise ValueError(f"the plan shades material {m} by {mp.label}, which needs a "
                             "torch_sh.Environment, not SH coefficients: plan with them "
                             "(shader.plan(gbuffer, coeffs)) or pass plan=None")
        if mp.l_max > top:
            raise ValueError(f"the plan shades material {m} by SH to l = {mp.l_max}; the "
                             f"lighting coefficients hold l = {top}: plan with them "
                             "(shader.plan(gbuffer, coeffs)) or pass plan=None")


class DeferredShader(nn.Module):
    """G-buffer + SH lighting → image ``(max(B, B_light), C, H, W)`` (linear radiance).

    ``shader.plan(gbuffer)`` returns the :class:`ShadingPlan` (which terms, which pixels,
    which SH order per material); ``shader(gbuffer, lighting, plan=None)`` executes exactly
    it (planning first when ``plan`` is None). A plan can be reused for many lightings of
    that G-buffer (which: :meth:`forward`).

    Terms (each only where the scene calls for it):
        * diffuse — where ``albedo`` is given: :func:`shade_diffuse` with the same
          ``l_max``, ``clamp``, ``window`` and ``backend``;
        * specular — where ``brdf`` is given and the G-buffer has ``specular`` (non-zero),
          ``normal`` and ``view`` (or ``position`` + ``camera_origin``), per material the
          method the planner picks: the BRDF SH texture path of
          :mod:`torch_sh.shading.sh_specular` (Kautz, Sloan & Snyder 2002), or the
          prefiltered environment of :mod:`torch_sh.shading.prefiltered` (split-sum,
          Karis 2013; filtered importance sampling, Křivánek & Colbert 2008).
          ``specular`` is the colour multiplying the lobe (Phong, Blinn–Phong) or F0
          (GGX); per-pixel ``roughness`` drives GGX (its texture gets a roughness axis).

    Never negative at defaults for non-negative light: the diffuse term of an
    Environment reads its irradiance map (the exact clamped-cosine kernel to band 32,
    clamped at 0; R&H's 9 terms were 4–48 % off under real HDR maps),
    prefiltered terms are non-negative by construction, and the SH glossy term is clamped
    at 0 (the planner only picks SH where its measured error is within the tolerance).

    Example: the demo's spheres, diffuse plus a GGX lobe, under the procedural sky; the
    plan shades the 128 covered pixels' diffuse term and the 35 glossy ones' specular term,
    and the image ``(B, C, H, W)`` is never negative:

        >>> import torch, torch_sh
        >>> s = torch_sh.scenes.sphere_scene(12, 16, dtype=torch.float64)
        >>> g = torch_sh.GBuffer(**{k: s[k] for k in ("normal", "albedo", "mask", "view",
        ...                                           "specular")})
        >>> env = torch_sh.Environment(torch_sh.scenes.procedural_sky(32, 64, dtype=torch.float64))
        >>> shader = torch_sh.DeferredShader(brdf=torch_sh.GGX(0.5, 1.0), tolerance=0.2)
        >>> plan = shader.plan(g, env)
        >>> plan.terms, plan.pixels_shaded, plan.specular.pixels
        (('diffuse', 'specular'), 128, 35)
        >>> img = shader(g, env, plan=plan)
        >>> tuple(img.shape), bool(img.min() >= 0)
        ((1, 3, 12, 16), True)

    Args:
        brdf: ``None`` (diffuse only); a BRDF or :class:`~torch_sh.brdf.BRDFTexture` for
            every glossy pixel; or a dict ``{material_id: BRDF or BRDFTexture}`` (pixels of
            other ids get no specular term). BRDFs are tabulated on first use at
            ``texture_l_max`` and ``texture_resolution``.
        l_max: cap of the SH order (diffuse: bands used; specular: per-material cap).
        clamp, window, backend: of the diffuse term, as in :func:`shade_diffuse` (``clamp``
            negative irradiance to 0; a band ``window`` of the irradiance kernel, default
            ``"nonnegative"`` for an Environment; ``backend`` ``"eager"`` or ``"compile"``).
        tolerance: the predicted mean relative error allowed per material (default 2 %).
            With an :class:`~torch_sh.environment.Environment` the planner picks, per
            material, the fastest (by measured time, :func:`~torch_sh.shading.plan.measure_ms`)
            of SH at an order (plain or Hann-windowed), split-sum,
            and split-sum refined by k importance samples (of the map, or of the map less
            its brightest texels, which are then summed as point lights) whose error on
            probe pixels against a converged reference (FIS with 4096 samples, lights
            apart where the light grid resolves the lobe) meets it; with SH
            coefficients, the cheapest SH order against the coefficients' full order. Where
            nothing meets it, ``forward`` warns once with the best predicted error.
        texture_l_max: order of the BRDF textures built from BRDFs, the cap of the SH
            orders the planner may pick (:data:`~torch_sh.shading.plan.SH_ORDER_CAP`).
        texture_resolution: texels per side of the BRDF textures built from BRDFs (≥ 2).
        camera_origin: ``(3,)`` or ``(B, 3)`` eye position, for G-buffers with positions.
        diffuse_l_max: bands of the diffuse term (default ``l_max``, else every band of the
            lighting); 2 is R&H's 9-coefficient irradiance, whatever the specular order.

    ``stats`` counts the work of the last forward (pixels per term, texture lookups,
    rotated pixels), so that tests can assert on work rather than time.
    """

    def __init__(self, brdf=None, l_max: int | None = None, clamp: bool = False, window=None,
                 backend: str = "eager", tolerance: float = 0.02,
                 texture_l_max: int = _plan.SH_ORDER_CAP,
                 texture_resolution: int = 32, camera_origin=None,
                 diffuse_l_max: int | None = None):
        """Validate and store the configuration (arguments: the class docstring); BRDF
        textures are built on first use, not here."""
        super().__init__()
        self.brdf = brdf
        self.l_max = None if l_max is None else check_l_max(l_max)
        self.diffuse_l_max = (self.l_max if diffuse_l_max is None
                              else check_l_max(diffuse_l_max, "diffuse_l_max"))
        self.clamp = bool(clamp)
        self.backend = check_choice(backend, BACKENDS, "backend")
        if not (isinstance(tolerance, (int, float)) and 0 < tolerance < 1):
            raise ValueError(f"tolerance must be a float in (0, 1), got {tolerance!r}")
        self.tolerance = float(tolerance)
        self.texture_l_max = check_l_max(texture_l_max, "texture_l_max")
        if isinstance(texture_resolution, bool) or not isinstance(texture_resolution,
                                                                   numbers.Integral):
            raise TypeError(f"texture_resolution must be an int >= 2, got "
                            f"{type(texture_resolution).__name__} {texture_resolution!r}")
        if texture_resolution < 2:
            raise ValueError(f"texture_resolution must be an int >= 2, got {texture_resolution}")
        self.texture_resolution = int(texture_resolution)
        _check_origin(camera_origin)
        self.camera_origin = camera_origin
        self.stats: dict = {}
        if isinstance(window, Tensor):
            self.register_buffer("window", window.detach().to(torch.float64), persistent=False)
        else:
            if window is not None:
                irradiance(torch.zeros(1, 9, dtype=torch.float64), 2, window)  # validates
            self.window = window
        self.textures = nn.ModuleDict()
        self._brdfs = self._brdf_table(brdf)
        self._warned: set = set()

    @staticmethod
    def _brdf_table(brdf) -> dict:

        if brdf is None:
            return {}
        table = brdf if isinstance(brdf, dict) else {None: brdf}
        if None in table and len(table) > 1:
            raise ValueError(f"brdf dict keys must be int material ids; None (every pixel) "
                             f"cannot be mixed with ids, got keys {list(table)}")
        for key, b in table.items():
            if key is not None and (isinstance(key, bool) or not isinstance(key, int)):
                raise TypeError(f"brdf dict keys must be int material ids, got {key!r}")
            if not isinstance(b, (BRDF, BRDFTexture)):
                raise TypeError(f"brdf must be a torch_sh.brdf BRDF or BRDFTexture, "
                                f"got {type(b).__name__}")
        return table

    def texture(self, key, roughness_axis: bool = False) -> nn.Module:
        """The BRDF texture of a material id (``None``: the single BRDF), built on first use
        at ``texture_l_max``; a GGX material shaded with a roughness map gets a roughness
        axis (:data:`TEXTURE_ROUGHNESS`)."""

        b = self._brdfs[key]
        if isinstance(b, BRDFTexture):
            return b
        axis = roughness_axis and isinstance(b, GGX)
        name = ("all" if key is None else str(key)) + ("_rough" if axis else "")
        if name not in self.textures:
            self.textures[name] = BRDFTexture(
                b, self.texture_l_max, resolution=self.texture_resolution,
                roughness=TEXTURE_ROUGHNESS if axis else None)
        return self.textures[name]

    def plan(self, gbuffer: GBuffer, lighting=None) -> ShadingPlan:
        """The :class:`ShadingPlan` of a G-buffer. With ``lighting`` (an
        :class:`~torch_sh.environment.Environment` or SH coefficients) each glossy material
        also gets its :class:`~torch_sh.shading.plan.MaterialPlan`: method, order or sample
        count, predicted error and cost (``forward`` plans this way when not given one)."""
        if not isinstance(gbuffer, GBuffer):
            raise TypeError(f"gbuffer must be a GBuffer, got {type(gbuffer).__name__}")
        if lighting is not None and not isinstance(lighting, Environment):
            check_float_tensor(lighting, "lighting")
        gbuffer, lighting, _ = _in_compute_dtype(gbuffer, lighting)
        if lighting is not None:
            _check_pairing(gbuffer, lighting, bool(self._brdfs))
        B, (H, W) = gbuffer.batch, gbuffer.size
        plan = _make_plan(gbuffer.normal, gbuffer.albedo, gbuffer.mask, B, H, W)
        has_glossy = (self._brdfs and gbuffer.specular is not None
                      and bool((gbuffer.specular.detach() != 0).any()))
        if not has_glossy:  # nothing glossy: no texture is built, no frame, no rotation
            return plan
        axis = gbuffer.roughness is not None
        textures = {k: self.texture(k, axis) for k in self._brdfs}
        spec = _make_specular_plan(gbuffer, textures, self.tolerance ** 2, self.l_max,
                                   self.camera_origin)
        if spec is None:
            return plan
        if lighting is not None:
            spec = replace(spec, methods=self._plan_methods(gbuffer, spec, lighting))
        return replace(plan, terms=plan.terms + ("specular",), specular=spec)

    # -- the accuracy planner (plan.plan_material chooses; the shader gathers the probes)
    def _plan_methods(self, gb: GBuffer, spec, lighting) -> dict:

        env = lighting if isinstance(lighting, Environment) else None
        view = _view_dirs(gb, self.camera_origin)
        methods = {}
        for key, tex in spec.textures.items():
            groups = [g for g in spec.groups if g.material == key]
            if not groups:
                continue
            cap = tex.l_max if self.l_max is None else min(tex.l_max, self.l_max)
            if env is not None:  # no SH order the map cannot resolve (it would alias)
                cap = min(cap, env.resolved_l_max)
            px = self._probes(gb, view, groups, lighting, tex, cap, key)
            methods[key], beyond = _plan.plan_material(px, self.tolerance)
            if beyond:
                top = min(cap, l_max_of_lighting(lighting))
                self._warn(("coeffs", key), f"material {key}: its lobe needs SH beyond "
                           f"l = {top}, which the lighting coefficients hold; pass a "
                           "torch_sh.Environment for the prefiltered path")
        return methods

    def _probes(self, gb: GBuffer, view: Tensor, groups, lighting, tex, cap: int, key
                ) -> Pixels:
        """Up to ``PROBES`` glossy pixels of a material, evenly spread over its groups."""
        per = max(1, _plan.PROBES // len(groups))
        cols = []
        for g in groups:
            idx = g.index[torch.linspace(0, g.index.numel() - 1, min(per, g.index.numel()),
                                         device=g.index.device).round().long()]
            b = g.batch_index
            vb = view[b if view.shape[0] > 1 else 0].reshape(3, -1)
            sb = gb.specular[b].reshape(gb.specular.shape[1], -1)
            rb = None if gb.roughness is None else gb.roughness[b].reshape(-1)
            cols.append((gb.normal[b].reshape(3, -1)[:, idx].T, vb[:, idx].T, sb[:, idx].T,
                         None if rb is None else rb[idx]))
        n = torch.cat([c[0] for c in cols]).detach()
        v = torch.cat([c[1] for c in cols]).detach()
        C = lighting.channels if hasattr(lighting, "channels") else lighting.shape[1]
        sp = torch.cat([c[2] for c in cols]).detach().expand(-1, C)
        r = None if cols[0][3] is None else torch.cat([c[3] for c in cols]).detach()
        return Pixels(n, v, sp, r, tex, lighting, cap, key)

    def _warn(self, key, message: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            warnings.warn(message, stacklevel=3)

    # -- execution
    def forward(self, gbuffer: GBuffer, lighting, plan: ShadingPlan | None = None) -> Tensor:
        """``gbuffer`` shaded under ``lighting``: an
        :class:`~torch_sh.environment.Environment` (every method) or radiance SH
        ``(B or 1, C, K)`` (SH methods only) → ``(max(B, B_light), C, H, W)``. The
        G-buffer's float fields and the lighting share one dtype (else TypeError);
        float16/bfloat16 are shaded in float32 and returned in their dtype.

        ``plan``: a :class:`ShadingPlan` from :meth:`plan` of this G-buffer; None plans
        first, against ``lighting``. A plan serves every lighting that can run its glossy
        methods: any Environment (of the G-buffer's channels and a batch that broadcasts),
        and SH coefficients where each material's method is SH at an order they hold (a
        plan made without a lighting plans its methods per call, so serves every lighting);
        else ValueError. Its predicted errors are those under the lighting it was planned
        against. It holds the G-buffer's pixels as planned: a G-buffer whose mask differs
        from the plan's (changed in place) is refused on every path (ValueError: plan again);
        glossy pixels and materials are the plan's (:class:`ShadingPlan`)."""

        if not isinstance(gbuffer, GBuffer):
            raise TypeError(f"gbuffer must be a GBuffer, got {type(gbuffer).__name__}")
        if not isinstance(lighting, Environment):
            check_float_tensor(lighting, "lighting")
        gbuffer, lighting, dt = _in_compute_dtype(gbuffer, lighting)
        _check_pairing(gbuffer, lighting, bool(self._brdfs))
        if plan is None:
            plan = self.plan(gbuffer, lighting)
        elif not isinstance(plan, ShadingPlan):
            raise TypeError(f"plan must be a ShadingPlan (from shader.plan(gbuffer, lighting)) "
                            f"or None, got {type(plan).__name__}")
        elif (plan.batch, (plan.height, plan.width)) != (gbuffer.batch, gbuffer.size):
            raise ValueError(f"plan is for batch {plan.batch}, size ({plan.height}, {plan.width}); "
                             f"gbuffer has batch {gbuffer.batch}, size {gbuffer.size}")
        else:
            _check_mask(plan, gbuffer.mask)
            if plan.specular is not None and plan.specular.methods is not None:
                _check_methods(plan.specular.methods, lighting)
        env = lighting if isinstance(lighting, Environment) else None
        self.stats = {"diffuse_pixels": 0, "specular_pixels": 0, "texture_lookups": 0,
                      "rotated_pixels": 0, "prefiltered_pixels": 0, "fis_samples": 0}
        if "diffuse" in plan.terms and env is not None and self.diffuse_l_max is None \
                and self.window is None:
            out = self._environment_diffuse(gbuffer, env)
            self.stats["diffuse_pixels"] = plan.pixels_shaded
        elif "diffuse" in plan.terms:
            window = self.window
            if env is not None:  # the caller's order from the map's SH; non-negative kernel
                coeffs = env.sh(self.diffuse_l_max or 2).to(gbuffer.albedo.dtype)
                window = "nonnegative" if window is None else window
            else:
                coeffs = lighting
            out = _shade(plan, gbuffer.normal, gbuffer.albedo, coeffs, l_max=self.diffuse_l_max,
                         clamp=self.clamp, window=window, backend=self.backend)
            self.stats["diffuse_pixels"] = plan.pixels_shaded
        else:
            Bl = env.batch if env is not None else lighting.shape[0]
            C = env.channels if env is not None else lighting.shape[1]
            dt = env.dtype if env is not None else lighting.dtype
            ref = env.image if env is not None else lighting
            out = ref.new_zeros(_bcast(plan.batch, Bl), C, plan.height, plan.width, dtype=dt)
        if plan.specular is not None:
            sp = plan.specular
            if sp.methods is None:  # planned without a lighting: plan the methods now
                sp = replace(sp, methods=self._plan_methods(gbuffer, sp, lighting))
            for mp in sp.methods.values():
                if not mp.meets_tolerance:
                    self._warn(("tol", mp.material),
                               f"material {'all' if mp.material is None else mp.material}: "
                               f"tolerance {self.tolerance:g} cannot be met; best predicted "
                               f"error {100 * mp.predicted_error:.2f}% ({mp.method})")
            out = self._add_specular(out, plan, sp, gbuffer, lighting)
        return out if dt is None else out.to(dt)

    @staticmethod
    def _environment_diffuse(gb: GBuffer, env: Environment) -> Tensor:
        """``albedo/π · E(n)`` from the Environment's irradiance map (exact clamped-cosine
        kernel to band 32, :meth:`~torch_sh.environment.Environment.irradiance`), 0 where
        the mask is False or the normal is zero: ``(B_out, C, H, W)``."""
        B, C, H, W = gb.albedo.shape
        n = normalize_dirs(gb.normal.movedim(1, -1)).reshape(B, H * W, 3)
        valid = (gb.normal != 0).any(1, keepdim=True)
        if gb.mask is not None:
            valid = valid & gb.mask
        Be = env.batch
        per = []
        for b in range(B):
            E = env.irradiance(n[b]).to(gb.albedo.dtype)               # (B_e, HW, C)
            per.append(E[b:b + 1] if Be == B and B > 1 else E)
        E = torch.cat(per, 0) if per else gb.albedo.new_zeros(_bcast(B, Be), H * W, C)
        E = E.transpose(1, 2).reshape(E.shape[0], C, H, W)
        return gb.albedo / math.pi * E * valid

    def _add_specular(self, out: Tensor, plan: ShadingPlan, sp, gb: GBuffer, lighting
                      ) -> Tensor:

        Bout, C, H, W = out.shape
        B = plan.batch
        Bl = lighting.batch if hasattr(lighting, "batch") and not isinstance(
            lighting, Tensor) else lighting.shape[0]
        view = _view_dirs(gb, self.camera_origin)
        rows = list(out.reshape(Bout, C, H * W).unbind(0))
        nf, vf = gb.normal.reshape(B, 3, -1), view.reshape(view.shape[0], 3, -1)
        sf = gb.specular.reshape(B, gb.specular.shape[1], -1)
        rf = None if gb.roughness is None else gb.roughness.reshape(B, -1)
        for g in sp.groups:
            b, idx = g.batch_index, g.index
            tex = sp.textures[g.material]
            mp = sp.methods[g.material]
            n, v = nf[b][:, idx].T, vf[b if vf.shape[0] > 1 else 0][:, idx].T
            s = sf[b][:, idx].T.expand(-1, C)
            r = None if rf is None else rf[b][idx]
            L = lighting if B == 1 or Bl == 1 or not isinstance(lighting, Tensor) \
                else lighting[b:b + 1]
            contrib = shade_method(mp, Pixels(n, v, s, r, tex, L, mp.l_max or 0, g.material))
            if B > 1 and Bl > 1 and not isinstance(lighting, Tensor):
                contrib = contrib[b:b + 1]
            self.stats["specular_pixels"] += idx.numel()
            if mp.method == "sh":
                for key in ("texture_lookups", "rotated_pixels"):
                    self.stats[key] += idx.numel()
            else:
                self.stats["prefiltered_pixels"] += idx.numel()
                self.stats["fis_samples"] += idx.numel() * mp.samples
            for j, row in enumerate(range(Bout) if B == 1 else (b,)):
                rows[row] = rows[row].index_add(1, idx, contrib[j if contrib.shape[0] > 1 else 0].T
                                                .to(rows[row].dtype))
        return torch.stack(rows).reshape(Bout, C, H, W)

    def extra_repr(self) -> str:
        w = "tensor" if isinstance(self.window, Tensor) else self.window
        return (f"brdf={self.brdf}, l_max={self.l_max}, clamp={self.clamp}, window={w}, "
                f"backend={self.backend!r}")
