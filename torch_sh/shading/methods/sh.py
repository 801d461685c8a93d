"""The BRDF SH texture method (Kautz, Sloan & Snyder 2002): the lighting's SH, optionally
Hann-windowed, against the BRDF's SH vector turned into each pixel's frame
(:func:`torch_sh.shading.sh_specular.shade_specular`, fused on the CPU)."""

from __future__ import annotations

from torch import Tensor

from ...environment import Environment
from ...window import window as apply_window
from ..sh_specular import shade_specular

__all__ = ["ORDERS", "candidates", "shade", "lighting_order"]

#: SH orders offered to the planner (up to the texture's order and the map's resolution).
ORDERS = (2, 4, 6, 8, 12, 16)


def lighting_order(coeffs: Tensor) -> int:
    """SH order of radiance coefficients ``(B, C, K)``."""
    import math

    return math.isqrt(coeffs.shape[-1]) - 1


def candidates(px) -> list:
    from ..plan import MaterialPlan

    top = px.cap
    if not isinstance(px.lighting, Environment):
        top = min(top, lighting_order(px.lighting))
    return [MaterialPlan(px.material, "sh", L, w) for L in ORDERS if L <= top
            for w in (None, "hann")]


def term(px, L: int, window) -> Tensor:
    """The SH glossy term ``(B_l, N, C)`` at order ``L``, lighting windowed, ≥ 0."""
    lighting, tex = px.lighting, px.texture
    if isinstance(lighting, Environment):
        coeffs = lighting.sh(L, window)
    else:
        coeffs = lighting[..., :(L + 1) ** 2]
        if window is not None:
            coeffs = apply_window(coeffs, window)
    rough = None
    if tex.roughness_values is not None:
        if px.roughness is None:
            raise ValueError("the BRDF texture has a roughness axis: GBuffer.roughness "
                             "is required")
        lo, hi = float(tex.roughness_values[0]), float(tex.roughness_values[-1])
        rough = px.roughness.clamp(lo, hi)
    n = px.normal
    out = shade_specular(tex, tex.brdf, n, px.view, px.specular, coeffs.to(n.dtype), rough,
                         None, l_max=L)
    # truncated SH lobes ring; the planner only picks SH where its error is within the
    # tolerance, and the clamp keeps the picture non-negative where it rings anyway
    return out.clamp_min(0)


def shade(mp, px) -> Tensor:
    return term(px, mp.l_max, mp.window)
