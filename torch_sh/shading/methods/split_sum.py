"""Split-sum (Karis 2013): the prefiltered chain read once at the mirror direction, times
the exact directional albedo (DFG); optionally of the map less its brightest texels, which
are then summed exactly as point lights
(:func:`torch_sh.shading.prefiltered.shade_prefiltered` with ``samples = 0``)."""

from __future__ import annotations

from torch import Tensor

from ...environment import Environment
from ..prefiltered import shade_prefiltered, supports

__all__ = ["candidates", "shade"]


def candidates(px) -> list:
    from ..plan import MaterialPlan

    if not (isinstance(px.lighting, Environment) and supports(px.brdf)):
        return []
    out = [MaterialPlan(px.material, "split_sum")]
    if px.lights_ok:
        out.append(MaterialPlan(px.material, "split_sum", lights=True))
    return out


def shade(mp, px) -> Tensor:
    return shade_prefiltered(px.lighting, px.brdf, px.normal, px.view, px.specular,
                             px.roughness, 0, lights=mp.lights)
