"""Deferred shading of G-buffers with SH lighting: diffuse and glossy (BRDF SH textures).

Convention:
    * G-buffers are channels-first ``(B, C, H, W)``; normals ``(B, 3, H, W)`` are in the
      lighting's frame (torch_sh's z-up frame unless the coefficients were rotated), need
      not be unit (they are normalised), and a zero normal is background (output 0).
    * Lighting is a :class:`torch_sh.environment.Environment` (the map: every method) or
      radiance SH ``(B_light, C, K)``, K = (l_max+1)², flat order (l, m) = (0,0), (1,-1),
      (1,0), (1,1), (2,-2), … (SH methods only); linear radiance units.
    * Output is linear outgoing radiance: diffuse ``albedo/π · E(n)``, ``E`` the
      irradiance (Ramamoorthi & Hanrahan 2001), plus the glossy term where planned.
    * **Batch broadcasting**: the batch dims of lighting (``B_light``) and G-buffer
      (``B``) broadcast by torch's rule: equal, or one of them 1; the output batch is
      ``max(B_light, B)``. One lighting relights many G-buffers (``B_light = 1``), many
      lightings relight one G-buffer (``B = 1``; its normals are read once for all of
      them). For every pair (``B_light × B``) repeat one side, e.g.
      ``lighting.repeat_interleave(B, 0)`` against ``gbuffer`` repeated ``B_light`` times.

Modules:
    * :mod:`~torch_sh.shading.gbuffer`: :class:`GBuffer`, :func:`normals_from_depth`;
    * :mod:`~torch_sh.shading.plan`: :class:`ShadingPlan`, :class:`SpecularPlan`,
      :class:`SpecularGroup`;
    * :mod:`~torch_sh.shading.diffuse`: :func:`shade_diffuse` and its kernels;
    * :mod:`~torch_sh.shading.sh_specular`: the glossy SH path (per-pixel frames,
      :func:`shade_specular`; Kautz, Sloan & Snyder 2002), also importable as
      :mod:`torch_sh.glossy`;
    * :mod:`~torch_sh.shading.prefiltered`: the prefiltered-environment glossy path
      (split-sum, filtered importance sampling, point lights) for lobes SH cannot hold;
    * :mod:`~torch_sh.shading.shader`: :class:`DeferredShader` and its accuracy planner.
"""

from .diffuse import BACKENDS, shade_diffuse
from .gbuffer import GBuffer, normals_from_depth
from .plan import ShadingPlan, SpecularGroup, SpecularPlan
from .shader import DeferredShader

__all__ = ["GBuffer", "ShadingPlan", "SpecularPlan", "SpecularGroup", "DeferredShader",
           "shade_diffuse", "normals_from_depth", "BACKENDS"]
