"""Split-sum (Karis 2013): the prefiltered chain read once at the mirror direction, times
the exact directional albedo (DFG); optionally of the map less its brightest texels, which
are then summed as point lights (exactly, or through a light cut where there are many)
(:func:`torch_sh.shading.prefiltered.shade_prefiltered` with ``samples = 0``)."""

from __future__ import annotations

from torch import Tensor

from ...environment import Environment
from ..prefiltered import shade_prefiltered, supports

__all__ = ["candidates", "shade"]


def candidates(px) -> list:
    """Split-sum of the map, and of its residual plus point lights where the light grid
    resolves the lobe (under an Environment, for GGX and the Phong family).

    Example (a sky map: lights are resolved for a GGX 0.3 lobe):
        >>> import torch, torch_sh
        >>> from torch_sh.shading.methods import Pixels
        >>> sky = torch_sh.Environment(torch_sh.scenes.procedural_sky(32, 64))
        >>> n = torch.tensor([[0.0, 0.0, 1.0]])
        >>> tex = torch_sh.BRDFTexture(torch_sh.GGX(0.3), 2, resolution=4)
        >>> [c.label for c in candidates(Pixels(n, n, torch.ones(1, 3), None, tex, sky, 2))]
        ['split-sum', 'split-sum + lights']
    """
    from ..plan import MaterialPlan

    if not (isinstance(px.lighting, Environment) and supports(px.brdf)):
        return []
    out = [MaterialPlan(px.material, "split_sum")]
    if px.lights_ok:
        out.append(MaterialPlan(px.material, "split_sum", lights=True))
    return out


def shade(mp, px) -> Tensor:
    """The split-sum glossy term ``(B_e, N, C)`` of ``px`` (``mp.lights``: of the residual
    map, plus the lights).

    Example (the white furnace: a uniform map gives the directional albedo, 1 for a white
    Phong lobe seen along the normal):
        >>> import torch, torch_sh
        >>> from torch_sh.shading.methods import Pixels
        >>> from torch_sh.shading.plan import MaterialPlan
        >>> env = torch_sh.Environment(torch.ones(3, 16, 32, dtype=torch.float64))
        >>> n = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
        >>> tex = torch_sh.BRDFTexture(torch_sh.Phong(20.0), 2, resolution=4)
        >>> px = Pixels(n, n, torch.ones(1, 3, dtype=torch.float64), None, tex, env, 2)
        >>> shade(MaterialPlan(None, "split_sum"), px)
        tensor([[[1.0000, 1.0000, 1.0000]]], dtype=torch.float64)
    """
    return shade_prefiltered(px.lighting, px.brdf, px.normal, px.view, px.specular,
                             px.roughness, 0, lights=mp.lights)
