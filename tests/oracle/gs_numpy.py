"""Independent NumPy float64 reference for the 3D Gaussian Splatting view-dependent colour.

Written from the published formulas only (it does not read or mirror ``torch_sh``):

* graphdeco-inria/diff-gaussian-rasterization, ``cuda_rasterizer/auxiliary.h`` (``SH_C0``
  .. ``SH_C3``) and ``cuda_rasterizer/forward.cu`` (``computeColorFromSH``), degrees 0-3;
* degree 4 as nerfstudio-project/gsplat evaluates it (``gsplat/cuda/csrc/
  SphericalHarmonicsCUDA.cu``, ``sh_coeffs_to_color_fast``, Sloan's JCGT 2013 recurrence),
  written here in the Cartesian polynomial form with the nine constants of
  graphdeco-inria/gaussian-splatting ``utils/sh_utils.py`` (``C4``); the two forms are the
  same polynomials on the unit sphere (checked in ``test_gs_numpy.py``).

Conventions
-----------
* ``dirs = mean - camera_centre`` ``(N, 3)``, any length; it is normalised first
  (``dir / |dir|``), as the rasteriser does.  Zero-length directions have no colour beyond
  degree 0 (the CUDA code divides 0 by 0) and are rejected.
* Flat index ``k = l (l + 1) + m``, ``K = (degree + 1)^2``.  ``gs_basis(dirs)[:, k]`` is the
  factor the rasteriser multiplies with ``sh[k]``: the real orthonormal SH **with** the
  Condon-Shortley phase, i.e. ``(-1)^m`` times the no-phase basis of docs/conventions.md
  (``basis[:, 1] = -SH_C1 y``, ``basis[:, 2] = SH_C1 z``, ``basis[:, 3] = -SH_C1 x``).
* Per-Gaussian coefficients ``sh (N, K, 3)``: k-major, RGB last (the CUDA code reads
  ``sh[k]`` as a ``glm::vec3``).  Colour ``= sum_k basis[:, k] sh[:, k] + 0.5``; the
  rasteriser then clamps at 0 (``clamp=True``).
* PLY layout (graphdeco ``save_ply``): ``f_dc_0..2`` is ``sh[:, 0, :]``; ``f_rest_j`` is
  channel-major, ``f_rest_{c (K-1) + k - 1} = sh[:, k, c]`` for ``k >= 1``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["SH_C0", "SH_C1", "SH_C2", "SH_C3", "SH_C4", "gs_basis", "gs_color", "ply_to_sh"]

_F = np.float64

#: Constants exactly as printed in the sources named above (float64 here; float32 there).
SH_C0 = _F(0.28209479177387814)
SH_C1 = _F(0.4886025119029199)
SH_C2 = np.array([1.0925484305920792, -1.0925484305920792, 0.31539156525252005,
                  -1.0925484305920792, 0.5462742152960396], dtype=_F)
SH_C3 = np.array([-0.5900435899266435, 2.890611442640554, -0.4570457994644658,
                  0.3731763325901154, -0.4570457994644658, 1.445305721320277,
                  -0.5900435899266435], dtype=_F)
SH_C4 = np.array([2.5033429417967046, -1.7701307697799304, 0.9461746957575601,
                  -0.6690465435572892, 0.10578554691520431, -0.6690465435572892,
                  0.47308734787878004, -1.7701307697799304, 0.6258357354491761], dtype=_F)

_MAX_DEGREE = 4


def _check_degree(degree) -> int:
    if isinstance(degree, bool) or not isinstance(degree, (int, np.integer)):
        raise TypeError(f"degree must be an int in 0..{_MAX_DEGREE}, got {type(degree).__name__}")
    if not 0 <= degree <= _MAX_DEGREE:
        raise ValueError(f"degree must be in 0..{_MAX_DEGREE}, got {degree}")
    return int(degree)


def _check_dirs(dirs, degree: int) -> np.ndarray:
    d = np.asarray(dirs, dtype=_F)
    if d.ndim != 2 or d.shape[1] != 3:
        raise ValueError(f"dirs must have shape (N, 3), got {d.shape}")
    if not np.all(np.isfinite(d)):
        raise ValueError("dirs must be finite")
    n = np.linalg.norm(d, axis=1, keepdims=True)
    if degree > 0 and np.any(n == 0):
        raise ValueError("dirs must be non-zero for degree > 0 (the rasteriser divides by |dir|)")
    return d / np.where(n == 0, 1.0, n)


def gs_basis(dirs, degree: int) -> np.ndarray:
    """Signed basis of ``computeColorFromSH``: ``(N, 3) -> (N, (degree + 1)^2)``.

    ``colour = gs_basis(dirs, degree) @ sh + 0.5`` per channel.  Degrees 0-3 follow graphdeco's
    CUDA code term by term; degree 4 is gsplat's (same polynomials as ``sh_utils.C4``).
    """
    L = _check_degree(degree)
    x, y, z = _check_dirs(dirs, L).T
    cols = [np.full_like(x, SH_C0)]
    if L >= 1:
        cols += [-SH_C1 * y, SH_C1 * z, -SH_C1 * x]
    if L >= 2:
        xx, yy, zz = x * x, y * y, z * z
        cols += [SH_C2[0] * x * y, SH_C2[1] * y * z, SH_C2[2] * (2 * zz - xx - yy),
                 SH_C2[3] * x * z, SH_C2[4] * (xx - yy)]
    if L >= 3:
        cols += [SH_C3[0] * y * (3 * xx - yy), SH_C3[1] * x * y * z,
                 SH_C3[2] * y * (4 * zz - xx - yy), SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy),
                 SH_C3[4] * x * (4 * zz - xx - yy), SH_C3[5] * z * (xx - yy),
                 SH_C3[6] * x * (xx - 3 * yy)]
    if L >= 4:
        cols += [SH_C4[0] * x * y * (xx - yy), SH_C4[1] * y * z * (3 * xx - yy),
                 SH_C4[2] * x * y * (7 * zz - 1), SH_C4[3] * y * z * (7 * zz - 3),
                 SH_C4[4] * (zz * (35 * zz - 30) + 3), SH_C4[5] * x * z * (7 * zz - 3),
                 SH_C4[6] * (xx - yy) * (7 * zz - 1), SH_C4[7] * x * z * (xx - 3 * yy),
                 SH_C4[8] * (xx * (xx - 3 * yy) - yy * (3 * xx - yy))]
    return np.stack(cols, axis=1)


def gs_color(sh, dirs, degree: int, clamp: bool = False) -> np.ndarray:
    """Rasteriser colour ``(N, 3)`` from ``sh (N, K, 3)`` and ``dirs = mean - campos (N, 3)``.

    ``sum_k gs_basis[:, k] sh[:, k, :] + 0.5``, then ``max(., 0)`` if ``clamp``.  As in the
    CUDA code, ``K`` may exceed ``(degree + 1)^2`` (stored ``max_coeffs``); only the first
    ``(degree + 1)^2`` coefficients are used.
    """
    L = _check_degree(degree)
    s = np.asarray(sh, dtype=_F)
    need = (L + 1) ** 2
    if s.ndim != 3 or s.shape[2] != 3 or s.shape[1] < need:
        raise ValueError(f"sh must have shape (N, K >= {need}, 3) for degree {L}, got {s.shape}")
    basis = gs_basis(dirs, L)
    if basis.shape[0] != s.shape[0]:
        raise ValueError(f"sh and dirs must have the same N, got {s.shape[0]} and {basis.shape[0]}")
    out = np.einsum("nk,nkc->nc", basis, s[:, :need, :]) + 0.5
    return np.maximum(out, 0.0) if clamp else out


def ply_to_sh(f_dc, f_rest, degree: int) -> np.ndarray:
    """PLY columns -> ``sh (N, K, 3)``: ``f_dc (N, 3)``, ``f_rest (N, 3 (K - 1))`` channel-major.

    ``sh[:, 0, c] = f_dc[:, c]``; ``sh[:, k, c] = f_rest[:, c (K - 1) + k - 1]`` (graphdeco's
    ``save_ply`` writes ``features_rest.transpose(1, 2).flatten(1)``).
    """
    L = _check_degree(degree)
    K = (L + 1) ** 2
    dc = np.asarray(f_dc, dtype=_F)
    rest = np.asarray(f_rest, dtype=_F)
    if dc.ndim != 2 or dc.shape[1] != 3:
        raise ValueError(f"f_dc must have shape (N, 3), got {dc.shape}")
    if rest.shape != (dc.shape[0], 3 * (K - 1)):
        raise ValueError(f"f_rest must have shape ({dc.shape[0]}, {3 * (K - 1)}) for degree {L}, "
                         f"got {rest.shape}")
    sh = np.empty((dc.shape[0], K, 3), dtype=_F)
    sh[:, 0, :] = dc
    sh[:, 1:, :] = rest.reshape(dc.shape[0], 3, K - 1).transpose(0, 2, 1)
    return sh
