"""Filtered importance sampling (Křivánek & Colbert 2008): k fixed low-discrepancy samples
of the lobe, each read from the chain at its footprint, normalised by the exact DFG;
optionally of the map less its brightest texels, summed exactly as point lights
(:func:`torch_sh.shading.prefiltered.shade_prefiltered`)."""

from __future__ import annotations

from torch import Tensor

from ...environment import Environment
from ..prefiltered import shade_prefiltered, supports

__all__ = ["SAMPLES", "candidates", "shade"]

#: Sample counts offered to the planner.
SAMPLES = (4, 16, 64, 256)


def candidates(px) -> list:
    from ..plan import MaterialPlan

    if not (isinstance(px.lighting, Environment) and supports(px.brdf)):
        return []
    return [MaterialPlan(px.material, "fis", samples=k, lights=li)
            for li in ((False, True) if px.lights_ok else (False,)) for k in SAMPLES]


def shade(mp, px) -> Tensor:
    return shade_prefiltered(px.lighting, px.brdf, px.normal, px.view, px.specular,
                             px.roughness, mp.samples, lights=mp.lights)
