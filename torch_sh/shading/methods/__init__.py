"""The glossy shading methods the planner chooses among, one module each.

Every method module has the same small interface:

* ``candidates(probe) -> list[MaterialPlan]``: the configurations it offers for a material
  (without errors or times: the planner measures those);
* ``shade(mp, probe_or_pixels) -> Tensor``: the glossy term ``(B_l, N, C)`` of pixels under
  a :class:`~torch_sh.shading.plan.MaterialPlan` of that method.

:mod:`~.sh` (BRDF SH textures, Kautz, Sloan & Snyder 2002), :mod:`~.split_sum` (Karis 2013,
with the map's brightest texels as point lights optionally) and :mod:`~.fis`
(filtered importance sampling, Křivánek & Colbert 2008, likewise). The planner
(:func:`torch_sh.shading.plan.plan_material`) scores each candidate on probe pixels and
picks the fastest that meets the tolerance; the shader dispatches with :func:`shade`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ...environment import Environment
from ..prefiltered import equivalent_alpha, lights_resolve, supports
from . import fis, sh, split_sum

__all__ = ["Pixels", "METHODS", "shade", "candidates"]


@dataclass(frozen=True, eq=False)
class Pixels:
    """Glossy pixels of one material and what shades them: ``normal``, ``view`` ``(N, 3)``,
    ``specular`` ``(N, C)``, ``roughness`` ``(N,)`` or None, the material's BRDF texture
    ``texture`` (its ``brdf`` drives the prefiltered methods), the ``lighting`` (an
    :class:`~torch_sh.environment.Environment` or SH ``(B_l, C, K)``) and ``cap``, the
    highest SH order the planner may use.

    Example (one pixel facing up, as the planner and the shader pass it to a method):
        >>> import torch, torch_sh
        >>> n = torch.tensor([[0.0, 0.0, 1.0]])
        >>> tex = torch_sh.BRDFTexture(torch_sh.Phong(4.0), 2, resolution=4)
        >>> px = Pixels(n, n, torch.ones(1, 3), None, tex, torch.zeros(1, 3, 9), 2)
        >>> px.brdf, px.take(torch.tensor([0, 0])).normal.shape, px.lights_ok
        (Phong(exponent=4), torch.Size([2, 3]), False)
    """

    normal: Tensor
    view: Tensor
    specular: Tensor
    roughness: Tensor | None
    texture: object
    lighting: object
    cap: int
    material: int | None = None

    @property
    def brdf(self):
        return self.texture.brdf

    @property
    def lights_ok(self) -> bool:
        """Whether the map's light grid resolves these pixels' lobes, so that its
        brightest texels may be summed apart as point lights
        (:func:`~torch_sh.shading.prefiltered.lights_resolve`)."""
        env = self.lighting
        if not (isinstance(env, Environment) and supports(self.brdf)):
            return False
        a = equivalent_alpha(self.brdf, self.roughness)
        a = a if isinstance(a, Tensor) else torch.full((1,), a)
        return lights_resolve(a, env.latlong().shape[-2])

    def take(self, index: Tensor) -> Pixels:
        """The same pixels' rows at ``index`` (e.g. replicated, for timing)."""
        r = None if self.roughness is None else self.roughness[index]
        return Pixels(self.normal[index], self.view[index], self.specular[index], r,
                      self.texture, self.lighting, self.cap, self.material)


METHODS = {"sh": sh, "split_sum": split_sum, "fis": fis}


def candidates(px: Pixels) -> list:
    """Every method's candidate configurations for these pixels' material.

    Example (SH coefficients of order 2 as lighting: SH at order 2, plain and windowed):
        >>> import torch, torch_sh
        >>> n = torch.tensor([[0.0, 0.0, 1.0]])
        >>> tex = torch_sh.BRDFTexture(torch_sh.GGX(0.3), 2, resolution=4)
        >>> [c.label for c in candidates(Pixels(n, n, torch.ones(1, 3), None, tex,
        ...                                     torch.zeros(1, 3, 9), 2))]
        ['SH l=2', 'SH l=2 Hann']
    """
    return [c for m in METHODS.values() for c in m.candidates(px)]


def shade(mp, px: Pixels) -> Tensor:
    """The glossy term ``(B_l, N, C)`` of ``px`` by the method of ``mp``.

    Example (no light, no glossy term):
        >>> import torch, torch_sh
        >>> from torch_sh.shading.plan import MaterialPlan
        >>> n = torch.tensor([[0.0, 0.0, 1.0]])
        >>> tex = torch_sh.BRDFTexture(torch_sh.GGX(0.3), 2, resolution=4)
        >>> px = Pixels(n, n, torch.ones(1, 3), None, tex, torch.zeros(1, 3, 9), 2)
        >>> shade(MaterialPlan(None, "sh", 2), px)
        tensor([[[0., 0., 0.]]])
    """
    return METHODS[mp.method].shade(mp, px)
