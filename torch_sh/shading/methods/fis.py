"""Filtered importance sampling (Křivánek & Colbert 2008): k fixed low-discrepancy samples
of the lobe, each read from the chain at its footprint, normalised by the exact DFG;
optionally of the map less its brightest texels, summed as point lights
(:func:`torch_sh.shading.prefiltered.shade_prefiltered`)."""

from __future__ import annotations

from torch import Tensor

from ...environment import Environment
from ..prefiltered import shade_prefiltered, supports

__all__ = ["SAMPLES", "candidates", "shade"]

#: Sample counts offered to the planner.
SAMPLES = (4, 16, 64, 256)


def candidates(px) -> list:
    """FIS with each of :data:`SAMPLES`, of the map, and of its residual plus point lights
    where the light grid resolves the lobe (under an Environment, GGX and the Phong family).

    Example (SH coefficients as lighting: no map to sample, no candidate):
        >>> import torch, torch_sh
        >>> from torch_sh.shading.methods import Pixels
        >>> n = torch.tensor([[0.0, 0.0, 1.0]])
        >>> tex = torch_sh.BRDFTexture(torch_sh.GGX(0.3), 2, resolution=4)
        >>> candidates(Pixels(n, n, torch.ones(1, 3), None, tex, torch.zeros(1, 3, 9), 2))
        []
    """
    from ..plan import MaterialPlan

    if not (isinstance(px.lighting, Environment) and supports(px.brdf)):
        return []
    return [MaterialPlan(px.material, "fis", samples=k, lights=li)
            for li in ((False, True) if px.lights_ok else (False,)) for k in SAMPLES]


def shade(mp, px) -> Tensor:
    """The FIS glossy term ``(B_e, N, C)`` of ``px`` with ``mp.samples`` samples
    (``mp.lights``: of the residual map, plus the lights).

    Example (the white furnace, 16 samples of a Phong lobe seen along the normal):
        >>> import torch, torch_sh
        >>> from torch_sh.shading.methods import Pixels
        >>> from torch_sh.shading.plan import MaterialPlan
        >>> env = torch_sh.Environment(torch.ones(3, 16, 32, dtype=torch.float64))
        >>> n = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
        >>> tex = torch_sh.BRDFTexture(torch_sh.Phong(20.0), 2, resolution=4)
        >>> px = Pixels(n, n, torch.ones(1, 3, dtype=torch.float64), None, tex, env, 2)
        >>> shade(MaterialPlan(None, "fis", samples=16), px)
        tensor([[[1.0000, 1.0000, 1.0000]]], dtype=torch.float64)
    """
    return shade_prefiltered(px.lighting, px.brdf, px.normal, px.view, px.specular,
                             px.roughness, mp.samples, lights=mp.lights)
