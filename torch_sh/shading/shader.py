"""The deferred shader: :class:`DeferredShader` (G-buffer + SH lighting → image).

It plans (:mod:`torch_sh.shading.plan`), then executes the plan: the diffuse term of
:mod:`torch_sh.shading.diffuse` and the glossy term of :mod:`torch_sh.shading.sh_specular`.
"""

from __future__ import annotations

from dataclasses import replace

import torch
from torch import Tensor, nn

from .._checks import check_choice, check_float_tensor, check_l_max
from ..convolution import irradiance
from .diffuse import BACKENDS, _bcast, _shade
from .gbuffer import GBuffer, _view_dirs
from .plan import ShadingPlan, _make_plan, _make_specular_plan

__all__ = ["DeferredShader"]


class DeferredShader(nn.Module):
    """G-buffer + SH lighting → image ``(max(B, B_light), C, H, W)`` (linear radiance).

    ``shader.plan(gbuffer)`` returns the :class:`ShadingPlan` (which terms, which pixels,
    which SH order per material); ``shader(gbuffer, lighting, plan=None)`` executes exactly
    it (planning first when ``plan`` is None). A plan can be reused for many lightings.

    Terms (each only where the scene calls for it):
        * diffuse — where ``albedo`` is given: :func:`shade_diffuse` with the same
          ``l_max``, ``clamp``, ``window`` and ``backend``;
        * specular — where ``brdf`` is given and the G-buffer has ``specular`` (non-zero),
          ``normal`` and ``view`` (or ``position`` + ``camera_origin``): the BRDF SH texture
          path of :mod:`torch_sh.shading.sh_specular` (Kautz, Sloan & Snyder 2002).
          ``specular`` is the colour multiplying the lobe (Phong, Blinn–Phong) or F0
          (GGX); per-pixel ``roughness`` is read when the texture has a roughness axis.

    Args:
        brdf: ``None`` (diffuse only); a BRDF or :class:`~torch_sh.brdf.BRDFTexture` for
            every glossy pixel; or a dict ``{material_id: BRDF or BRDFTexture}`` (pixels of
            other ids get no specular term). BRDFs are tabulated on first use at
            ``texture_l_max`` and ``texture_resolution``.
        l_max: cap of the SH order (diffuse: bands used; specular: per-material cap).
        tolerance: the specular order of a material is the texture's band limit at this
            energy fraction (:meth:`~torch_sh.brdf.BRDFTexture.band_limit`): sharper lobes
            get higher orders.
        camera_origin: ``(3,)`` or ``(B, 3)`` eye position, for G-buffers with positions.
        diffuse_l_max: bands of the diffuse term (default ``l_max``, else every band of the
            lighting); 2 is R&H's 9-coefficient irradiance, whatever the specular order.

    ``stats`` counts the work of the last forward (pixels per term, texture lookups,
    rotated pixels), so that tests can assert on work rather than time.
    """

    def __init__(self, brdf=None, l_max: int | None = None, clamp: bool = False, window=None,
                 backend: str = "eager", tolerance: float = 1e-3, texture_l_max: int = 8,
                 texture_resolution: int = 32, camera_origin=None,
                 diffuse_l_max: int | None = None):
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
        self.texture_resolution = int(texture_resolution)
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

    @staticmethod
    def _brdf_table(brdf) -> dict:
        from ..brdf import BRDF, BRDFTexture

        if brdf is None:
            return {}
        table = brdf if isinstance(brdf, dict) else {None: brdf}
        for key, b in table.items():
            if key is not None and (isinstance(key, bool) or not isinstance(key, int)):
                raise TypeError(f"brdf dict keys must be int material ids, got {key!r}")
            if not isinstance(b, (BRDF, BRDFTexture)):
                raise TypeError(f"brdf must be a torch_sh.brdf BRDF or BRDFTexture, "
                                f"got {type(b).__name__}")
        return table

    def texture(self, key) -> nn.Module:
        """The BRDF texture of a material id (``None``: the single BRDF), built on first use."""
        from ..brdf import BRDFTexture

        name = "all" if key is None else str(key)
        if name not in self.textures:
            b = self._brdfs[key]
            self.textures[name] = b if isinstance(b, BRDFTexture) else BRDFTexture(
                b, self.texture_l_max, resolution=self.texture_resolution)
        return self.textures[name]

    def plan(self, gbuffer: GBuffer) -> ShadingPlan:
        if not isinstance(gbuffer, GBuffer):
            raise TypeError(f"gbuffer must be a GBuffer, got {type(gbuffer).__name__}")
        B, (H, W) = gbuffer.batch, gbuffer.size
        plan = _make_plan(gbuffer.normal, gbuffer.albedo, gbuffer.mask, B, H, W)
        has_glossy = (self._brdfs and gbuffer.specular is not None
                      and bool((gbuffer.specular.detach() != 0).any()))
        if not has_glossy:  # nothing glossy: no texture is built, no frame, no rotation
            return plan
        textures = {k: self.texture(k) for k in self._brdfs}
        spec = _make_specular_plan(gbuffer, textures, self.tolerance, self.l_max,
                                   self.camera_origin)
        if spec is None:
            return plan
        return replace(plan, terms=plan.terms + ("specular",), specular=spec)

    def forward(self, gbuffer: GBuffer, lighting: Tensor, plan: ShadingPlan | None = None
                ) -> Tensor:
        if plan is None:
            plan = self.plan(gbuffer)
        elif (plan.batch, (plan.height, plan.width)) != (gbuffer.batch, gbuffer.size):
            raise ValueError(f"plan is for batch {plan.batch}, size ({plan.height}, {plan.width}); "
                             f"gbuffer has batch {gbuffer.batch}, size {gbuffer.size}")
        check_float_tensor(lighting, "lighting")
        if lighting.ndim != 3:
            raise ValueError(f"lighting must have shape (B or 1, C, K), "
                             f"got {tuple(lighting.shape)}")
        self.stats = {"diffuse_pixels": 0, "specular_pixels": 0, "texture_lookups": 0,
                      "rotated_pixels": 0}
        if "diffuse" in plan.terms:
            out = _shade(plan, gbuffer.normal, gbuffer.albedo, lighting, l_max=self.diffuse_l_max,
                         clamp=self.clamp, window=self.window, backend=self.backend)
            self.stats["diffuse_pixels"] = plan.pixels_shaded
        else:
            Bout = _bcast(plan.batch, lighting.shape[0])
            out = lighting.new_zeros(Bout, lighting.shape[1], plan.height, plan.width)
        if plan.specular is not None:
            out = self._add_specular(out, plan, gbuffer, lighting)
        return out

    def _add_specular(self, out: Tensor, plan: ShadingPlan, gb: GBuffer, lighting: Tensor
                      ) -> Tensor:
        from .sh_specular import shade_specular

        Bout, C, H, W = out.shape
        B, Bl = plan.batch, lighting.shape[0]
        if gb.specular.shape[1] not in (1, C):
            raise ValueError(f"GBuffer.specular must have 1 or {C} channels (the lighting's), "
                             f"got {gb.specular.shape[1]}")
        view = _view_dirs(gb, self.camera_origin)
        rows = list(out.reshape(Bout, C, H * W).unbind(0))
        nf, vf = gb.normal.reshape(B, 3, -1), view.reshape(view.shape[0], 3, -1)
        sf = gb.specular.reshape(B, gb.specular.shape[1], -1)
        rf = None if gb.roughness is None else gb.roughness.reshape(B, -1)
        tf = None if gb.tangent is None else gb.tangent[:, :3].reshape(B, 3, -1)
        for g in plan.specular.groups:
            b, idx = g.batch_index, g.index
            tex = plan.specular.textures[g.material]
            if tex.roughness_values is not None and rf is None:
                raise ValueError("the BRDF texture has a roughness axis: GBuffer.roughness "
                                 "is required")
            rough = rf[b][idx] if tex.roughness_values is not None else None
            vb = vf[b if vf.shape[0] > 1 else 0]
            L = lighting if B == 1 else lighting[b:b + 1] if Bl > 1 else lighting
            contrib = shade_specular(tex, tex.brdf, nf[b][:, idx].T, vb[:, idx].T,
                                     sf[b][:, idx].T.expand(-1, C), L, rough,
                                     None if tf is None else tf[b][:, idx].T,
                                     l_max=g.l_max)                     # (Bl', N, C)
            for j, r in enumerate(range(Bout) if B == 1 else (b,)):
                rows[r] = rows[r].index_add(1, idx, contrib[j if contrib.shape[0] > 1 else 0].T)
            for key in ("specular_pixels", "texture_lookups", "rotated_pixels"):
                self.stats[key] += idx.numel()
        return torch.stack(rows).reshape(Bout, C, H, W)

    def extra_repr(self) -> str:
        w = "tensor" if isinstance(self.window, Tensor) else self.window
        return (f"brdf={self.brdf}, l_max={self.l_max}, clamp={self.clamp}, window={w}, "
                f"backend={self.backend!r}")
