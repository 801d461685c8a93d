"""BRDFs in the local frame and their SH textures (Kautz, Sloan & Snyder 2002).

Convention:
    * Local frame: ``z`` = surface normal; ``wi`` (toward the light) and ``wo`` (toward the
      viewer) are unit ``(*, 3)`` vectors in it. A BRDF returns ``(*, P)`` *parts* (see
      :class:`BRDF`), 0 when either direction is at or below the horizon (``z ≤ 0``).
    * SH as :mod:`torch_sh.basis`: real, orthonormal, no Condon–Shortley phase, z up, flat
      index ``l(l+1) + m``, order (l, m) = (0,0), (1,-1), (1,0), (1,1), (2,-2), …
    * A texture holds, per outgoing direction ``wo`` and part ``p``,
      ``b[p, k](wo) = ∫ f_p(wi, wo) max(cos θi, 0) Y_k(wi) dωi``, so that the outgoing
      radiance is ``Σ_p w_p Σ_k b[p, k] L_k`` for lighting coefficients ``L`` expressed in
      the local frame and the part weights ``w`` of :meth:`BRDF.part_weights`.

Modules:
    * :mod:`~torch_sh.brdf.models`: :class:`BRDF`, :class:`Lambert`, :class:`Phong`,
      :class:`BlinnPhong`, :class:`GGX`, :class:`CustomBRDF`, :func:`as_brdf`;
    * :mod:`~torch_sh.brdf.quadrature`: :func:`project_brdf` (lobe-aligned ring rules) and
      :func:`default_quadrature`;
    * :mod:`~torch_sh.brdf.texture`: :class:`BRDFTexture` (parabolic and reduced 1-D
      layouts), :func:`sample_brdf_texture`, :func:`dir_to_parabolic`,
      :func:`parabolic_to_dir`.

:func:`rotate_about_z` is :func:`torch_sh.rotation.rotate_about_z`, re-exported.
"""

from ..rotation import rotate_about_z
from .models import BRDF, GGX, BlinnPhong, CustomBRDF, Lambert, Phong, as_brdf
from .quadrature import default_quadrature, project_brdf
from .texture import (
    GRAZING_COS,  # noqa: F401  (the rim's cos θo; public constant, not in __all__)
    BRDFTexture,
    dir_to_parabolic,
    parabolic_to_dir,
    sample_brdf_texture,
)

__all__ = ["BRDF", "Lambert", "Phong", "BlinnPhong", "GGX", "CustomBRDF", "as_brdf",
           "project_brdf", "default_quadrature", "dir_to_parabolic", "parabolic_to_dir",
           "rotate_about_z", "sample_brdf_texture", "BRDFTexture"]
