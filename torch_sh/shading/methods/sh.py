"""The BRDF SH texture method (Kautz, Sloan & Snyder 2002): the lighting's SH, optionally
Hann-windowed, against the BRDF's SH vector turned into each pixel's frame
(:func:`torch_sh.shading.sh_specular.shade_specular`, fused on the CPU)."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ...environment import Environment
from ...window import window as apply_window
from ..sh_specular import shade_specular

__all__ = ["ORDERS", "candidates", "shade", "term", "lighting_order"]

#: SH orders offered to the planner (up to the texture's order and the map's resolution).
ORDERS = (2, 4, 6, 8, 12, 16)


def lighting_order(coeffs: Tensor) -> int:
    """SH order of radiance coefficients ``(B, C, K)``.

    Example:
        >>> import torch
        >>> lighting_order(torch.zeros(1, 3, 25))
        4
    """
    return math.isqrt(coeffs.shape[-1]) - 1


def candidates(px) -> list:
    """SH at each order of :data:`ORDERS` up to ``px.cap`` (and the lighting's own order
    for SH coefficients; that order itself where it is below 2), plain and Hann-windowed.

    Example (order-4 coefficients: orders 2 and 4, each plain and windowed):
        >>> import torch, torch_sh
        >>> from torch_sh.shading.methods import Pixels
        >>> n = torch.tensor([[0.0, 0.0, 1.0]])
        >>> tex = torch_sh.BRDFTexture(torch_sh.Phong(4.0), 8, resolution=4)
        >>> px = Pixels(n, n, torch.ones(1, 3), None, tex, torch.zeros(1, 3, 25), 8)
        >>> [c.label for c in candidates(px)]
        ['SH l=2', 'SH l=2 Hann', 'SH l=4', 'SH l=4 Hann']
    """
    from ..plan import MaterialPlan

    top = px.cap
    if not isinstance(px.lighting, Environment):
        top = min(top, lighting_order(px.lighting))
    orders = [L for L in ORDERS if L <= top] or [top]  # below ORDERS[0]: the one order held
    return [MaterialPlan(px.material, "sh", L, w) for L in orders for w in (None, "hann")]


def term(px, L: int, window) -> Tensor:
    """The SH glossy term ``(B_l, N, C)`` at order ``L``, lighting windowed, ≥ 0.

    Example (no light, no glossy term):
        >>> import torch, torch_sh
        >>> from torch_sh.shading.methods import Pixels
        >>> n = torch.tensor([[0.0, 0.0, 1.0]])
        >>> tex = torch_sh.BRDFTexture(torch_sh.Phong(4.0), 2, resolution=4)
        >>> term(Pixels(n, n, torch.ones(1, 3), None, tex, torch.zeros(1, 3, 9), 2), 2, None)
        tensor([[[0., 0., 0.]]])
    """
    lighting, tex = px.lighting, px.texture
    if isinstance(lighting, Environment):
        coeffs = lighting.sh(L, window)
    else:
        coeffs = lighting[..., :(L + 1) ** 2]
        if window is not None:
            coeffs = apply_window(coeffs, window)
    rough = nan = None
    if tex.roughness_values is not None:
        if px.roughness is None:
            raise ValueError("the BRDF texture has a roughness axis: GBuffer.roughness "
                             "is required")
        lo, hi = float(tex.roughness_values[0]), float(tex.roughness_values[-1])
        rough = px.roughness.clamp(lo, hi)
        nan = rough.detach().isnan()  # NaN in, NaN out, as on the prefiltered paths
        rough = torch.where(nan, lo, rough)
    n = px.normal
    out = shade_specular(tex, tex.brdf, n, px.view, px.specular, coeffs.to(n.dtype), rough,
                         None, l_max=L)
    # truncated SH lobes ring; the planner only picks SH where its error is within the
    # tolerance, and the clamp keeps the picture non-negative where it rings anyway
    out = out.clamp_min(0)
    return out if nan is None else torch.where(nan[None, :, None], float("nan"), out)


def shade(mp, px) -> Tensor:
    """:func:`term` at the plan's order and window.

    Example (a constant sky: a white Phong lobe seen along the normal reflects it all):
        >>> import math, torch, torch_sh
        >>> from torch_sh.shading.methods import Pixels
        >>> from torch_sh.shading.plan import MaterialPlan
        >>> n = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
        >>> tex = torch_sh.BRDFTexture(torch_sh.Phong(4.0), 2, resolution=8, dtype=torch.float64)
        >>> sky = torch.zeros(1, 1, 9, dtype=torch.float64)
        >>> sky[..., 0] = math.sqrt(4 * math.pi)  # radiance 1 everywhere
        >>> px = Pixels(n, n, torch.ones(1, 1, dtype=torch.float64), None, tex, sky, 2)
        >>> round(float(shade(MaterialPlan(None, "sh", 2), px)), 3)
        1.0
    """
    return term(px, mp.l_max, mp.window)
