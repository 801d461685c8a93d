"""torch_sh: real spherical harmonics for graphics and learning, in PyTorch (fused C++
CPU kernels for the hot paths, :mod:`torch_sh._fused`, with the plain PyTorch code as fallback).

Convention everywhere: real orthonormal SH, no Condon–Shortley phase, z up, flat index
``i = l(l+1) + m``; coefficients ``(*, C, K)``; images ``(B, C, H, W)``; linear radiance.

Dtypes: (a) the floating tensors of one call share one dtype, else TypeError naming both
(cast one with ``.to(other.dtype)``); (b) float16 and bfloat16 are accepted wherever
float32 is, computed in float32 (or float64 where the float32 path accumulates in
float64) and returned in the input dtype; (c) integer, bool and complex tensors, and
integer ``dtype=`` arguments, raise TypeError listing float16, bfloat16, float32, float64.
Scalars (Python numbers) and ``dtype=`` arguments set no dtype of their own.
"""

from importlib import metadata as _metadata

from . import brdf, conventions, io, maps, rotation, scenes, splats  # glossy: deprecated
from ._fused import kernels
from .basis import (
    SphericalHarmonics,
    index_lm,
    lm_index,
    normalize_dirs,
    num_coeffs,
    sh_basis,
    sh_eval,
)
from .brdf import GGX, BlinnPhong, BRDFTexture, CustomBRDF, Lambert, Phong
from .convolution import (
    clamped_cosine,
    irradiance,
    irradiance_matrix,
    phong_lobe,
    vmf_lobe,
    zonal_convolve,
)
from .environment import Environment
from .projection import (
    Projector,
    project_angular,
    project_cubemap,
    project_envmap,
    project_function,
    project_latlong,
    project_samples,
    render_angular,
    render_cubemap,
    render_latlong,
)
from .rotation import (
    SHRotation,
    rotate,
    rotate_about_z,
    rotate_z,
    rotate_zonal,
    rotation_from_axis_angle,
    rotation_from_euler,
    rotation_from_quaternion,
    rotation_matrices,
)
from .shading import DeferredShader, GBuffer, ShadingPlan, normals_from_depth, shade_diffuse
from .window import dering_lambda, window, window_factors

__all__ = [
    # submodules
    "brdf", "conventions", "io", "maps", "rotation", "scenes",
    "splats",
    # basis
    "SphericalHarmonics", "index_lm", "lm_index", "normalize_dirs", "num_coeffs", "sh_basis",
    "sh_eval",
    # projection and windows
    "Projector", "project_angular", "project_cubemap", "project_envmap", "project_function",
    "project_latlong", "project_samples", "render_angular", "render_cubemap", "render_latlong",
    "window", "window_factors", "dering_lambda", "Environment",
    # rotation
    "SHRotation", "rotate", "rotate_about_z", "rotate_z", "rotate_zonal",
    "rotation_from_axis_angle", "rotation_from_euler", "rotation_from_quaternion",
    "rotation_matrices",
    # convolution
    "clamped_cosine", "irradiance", "irradiance_matrix", "phong_lobe", "vmf_lobe",
    "zonal_convolve",
    # shading and BRDFs
    "DeferredShader", "GBuffer", "ShadingPlan", "normals_from_depth", "shade_diffuse",
    "BRDFTexture", "Lambert", "Phong", "BlinnPhong", "GGX", "CustomBRDF",
    # which fused kernels run
    "kernels",
]
try:  # one source: the installed distribution's metadata (pyproject's version)
    __version__ = _metadata.version("torch_sh")
except _metadata.PackageNotFoundError:  # a checkout on sys.path, not installed
    __version__ = "0+unknown"
