"""Explicit conversions between torch_sh's SH convention and others.

torch_sh: real, orthonormal, no Condon–Shortley (CS) phase, polar axis +z (see
:mod:`torch_sh.basis`).

* **Condon–Shortley phase.** The real SH built from complex ``Y_l^m`` *with* the CS phase
  (``√2 Re Y_l^m`` for m > 0, ``√2 Im Y_l^|m|`` for m < 0, as from scipy's ``sph_harm_y``)
  are ``Y^CS_lm = (−1)^m Y_lm``. Coefficients convert with the same sign, which is its own
  inverse.
* **e3nn** (``e3nn.o3.spherical_harmonics``) uses the same real functions and the same
  m-order, but its polar axis is its ``y``: e3nn's ``(x, y, z)`` is torch_sh's ``(y, z, x)``,
  and its normalisations are ``"integral"`` (ours), ``"component"`` (``√(4π)·ours``,
  Σ_m Y² = 2l+1) and ``"norm"`` (``√(4π/(2l+1))·ours``, Σ_m Y² = 1).
* **3D Gaussian splatting** (graphdeco's reference rasteriser and gsplat): the same real SH,
  flat order and ``+z`` axis, *with* the CS phase (its constants read ``−C1·y·sh[1] + C1·z·sh[2]
  − C1·x·sh[3]``, ``+C2·xy·sh[4] − C2·yz·sh[5] …``), plus ``0.5`` added to the colour; see
  :func:`from_3dgs`.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ._checks import (
    check_choice,
    check_coeffs,
    check_dirs,
    check_float_tensor,
    check_same_dtype,
    l_max_of,
)
from .basis import band_index

__all__ = ["condon_shortley_sign", "to_condon_shortley", "from_condon_shortley",
           "E3NN_FROM_TORCH_SH", "dirs_to_e3nn", "dirs_from_e3nn", "rotation_to_e3nn",
           "rotation_from_e3nn", "to_e3nn", "from_e3nn", "GS_SH_C0", "GS_DC_OFFSET",
           "from_3dgs", "to_3dgs", "from_gsplat", "to_gsplat", "gs_degree"]

_E3NN_NORMALIZATIONS = ("integral", "component", "norm")

#: Rotation taking torch_sh frame vectors to e3nn frame vectors: ``v_e3nn = P @ v``.
E3NN_FROM_TORCH_SH = torch.tensor([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]],
                                  dtype=torch.float64)


def _band_m(l_max: int) -> tuple[list[int], list[int]]:
    ls = band_index(l_max).tolist()
    return ls, [i - l * l - l for i, l in enumerate(ls)]


def condon_shortley_sign(l_max: int, dtype=torch.float64, device=None) -> Tensor:
    """``(K,)`` signs ``(−1)^m`` with ``Y^CS = sign · Y`` (and ``c^CS = sign · c``).

    Example (flat order (0,0), (1,-1), (1,0), (1,1), (2,-2), …: odd m flip):
        >>> condon_shortley_sign(2).tolist()
        [1.0, -1.0, 1.0, -1.0, 1.0, -1.0, 1.0, -1.0, 1.0]
    """
    _, ms = _band_m(l_max)
    return torch.tensor([(-1.0) ** abs(m) for m in ms], dtype=dtype, device=device)


def to_condon_shortley(coeffs: Tensor) -> Tensor:
    """Coefficients ``(*, K)`` in torch_sh's basis → coefficients in the CS-phase real basis.

    Example: the coefficients of odd m change sign (``x = √(4π/3) Y_11 = −√(4π/3) Y^CS_11``):
        >>> to_condon_shortley(torch.tensor([1.0, 2.0, 3.0, 4.0]))  # (l, m) = (0,0) … (1,1)
        tensor([ 1., -2.,  3., -4.])
    """
    L = check_coeffs(coeffs)
    return coeffs * condon_shortley_sign(L, coeffs.dtype, coeffs.device)


def from_condon_shortley(coeffs: Tensor) -> Tensor:
    """Inverse of :func:`to_condon_shortley` (the same sign flip).

    Example:
        >>> c = torch.randn(3, 16, dtype=torch.float64)
        >>> bool(torch.equal(from_condon_shortley(to_condon_shortley(c)), c))
        True
    """
    return to_condon_shortley(coeffs)


def dirs_to_e3nn(dirs: Tensor) -> Tensor:
    """torch_sh ``(x, y, z)`` → e3nn ``(y, z, x)``: ``(*, 3) → (*, 3)``.

    Example: our polar axis +z is e3nn's +y:
        >>> dirs_to_e3nn(torch.tensor([0.0, 0.0, 1.0]))
        tensor([0., 1., 0.])
    """
    check_dirs(dirs)
    return dirs[..., [1, 2, 0]]


def dirs_from_e3nn(dirs: Tensor) -> Tensor:
    """e3nn ``(x', y', z')`` → torch_sh ``(z', x', y')``.

    Example:
        >>> d = torch.tensor([1.0, 2.0, 3.0])
        >>> dirs_to_e3nn(d), dirs_from_e3nn(dirs_to_e3nn(d))
        (tensor([2., 3., 1.]), tensor([1., 2., 3.]))
    """
    check_dirs(dirs)
    return dirs[..., [2, 0, 1]]


def rotation_to_e3nn(R: Tensor) -> Tensor:
    """A rotation ``(*, 3, 3)`` acting on torch_sh vectors → the same rotation in e3nn's frame.

    Example: turning then converting equals converting then turning:
        >>> R = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # 90° about z
        >>> v = torch.tensor([1.0, 2.0, 3.0])
        >>> bool(torch.equal(rotation_to_e3nn(R) @ dirs_to_e3nn(v), dirs_to_e3nn(R @ v)))
        True
    """
    P = E3NN_FROM_TORCH_SH.to(R.dtype).to(R.device)
    return P @ R @ P.T


def rotation_from_e3nn(R: Tensor) -> Tensor:
    """Inverse of :func:`rotation_to_e3nn`.

    Example:
        >>> R = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
        >>> bool(torch.equal(rotation_from_e3nn(rotation_to_e3nn(R)), R))
        True
    """
    P = E3NN_FROM_TORCH_SH.to(R.dtype).to(R.device)
    return P.T @ R @ P


def _e3nn_scale(l_max: int, normalization: str, dtype, device) -> Tensor:
    """``(K,)`` factor ``s`` with ``Y_e3nn = s · Y_torch_sh`` (after the axis change)."""
    check_choice(normalization, _E3NN_NORMALIZATIONS, "normalization")
    ls, _ = _band_m(l_max)
    if normalization == "integral":
        s = [1.0 for _ in ls]
    elif normalization == "component":
        s = [math.sqrt(4 * math.pi) for _ in ls]
    else:
        s = [math.sqrt(4 * math.pi / (2 * l + 1)) for l in ls]
    return torch.tensor(s, dtype=dtype, device=device)


def to_e3nn(coeffs: Tensor, normalization: str = "integral") -> Tensor:
    """Coefficients ``(*, K)`` of f in torch_sh's basis → e3nn coefficients of the same f.

    ``f(d) = Σ c_i Y_i(d) = Σ c'_i Y^e3nn_i(dirs_to_e3nn(d))`` with ``c' = c / s``.

    Example: the constant 1 is ``c_00 = √(4π)`` here and 1 in e3nn's ``"component"``
    normalisation (its ``Y_00 = 1``):

        >>> c = torch.tensor([math.sqrt(4 * math.pi), 0.0, 0.0, 0.0], dtype=torch.float64)
        >>> to_e3nn(c, "component")
        tensor([1., 0., 0., 0.], dtype=torch.float64)
    """
    L = check_coeffs(coeffs)
    return coeffs / _e3nn_scale(L, normalization, coeffs.dtype, coeffs.device)


def from_e3nn(coeffs: Tensor, normalization: str = "integral") -> Tensor:
    """Inverse of :func:`to_e3nn`.

    Example:
        >>> c = torch.randn(3, 9, dtype=torch.float64)
        >>> bool(torch.allclose(from_e3nn(to_e3nn(c, "norm"), "norm"), c))
        True
    """
    L = check_coeffs(coeffs)
    return coeffs * _e3nn_scale(L, normalization, coeffs.dtype, coeffs.device)


# ----------------------------------------------------------------------------- 3D Gaussian splats
#: The rasteriser's DC constant ``SH_C0`` (= ``Y_00 = 1/(2√π)`` to double precision).
GS_SH_C0 = 0.28209479177387814
#: What the rasteriser (graphdeco and gsplat) adds to the SH colour before clamping at 0.
GS_DC_OFFSET = 0.5


def gs_degree(num_rest: int, name: str = "features_rest") -> int:
    """SH degree ``d`` of ``num_rest = 3·((d+1)² − 1)`` PLY ``f_rest_*`` columns (0, 9, 24, 45,
    72, …), or a ValueError.

    Example:
        >>> gs_degree(0), gs_degree(9), gs_degree(45)
        (0, 1, 3)
        >>> gs_degree(10)
        Traceback (most recent call last):
            ...
        ValueError: features_rest must hold 3·((d+1)² − 1) coefficients ... got 10
    """
    K = num_rest // 3 + 1
    d = int(round(K ** 0.5)) - 1
    if num_rest < 0 or num_rest % 3 or (d + 1) ** 2 != K:
        raise ValueError(f"{name} must hold 3·((d+1)² − 1) coefficients (0, 9, 24, 45, 72, … "
                         f"for degree d = 0, 1, 2, 3, 4), got {num_rest}")
    return d


def _gs_sign_offset(K: int, dtype, device) -> tuple[Tensor, float]:
    return condon_shortley_sign(l_max_of(K), dtype, device), GS_DC_OFFSET / GS_SH_C0


def from_gsplat(sh: Tensor) -> Tensor:
    """gsplat SH ``(*, K, 3)`` (k-major, RGB last; ``cat([sh0, shN], -2)``) → torch_sh
    coefficients ``(*, 3, K)`` of the colour the rasteriser computes.

    Convention: gsplat (and graphdeco's rasteriser) evaluates
    ``colour(d) = Σ_k (−1)^m Y_k(d) · sh[k] + 0.5`` at the unit direction ``d`` from the camera
    centre to the Gaussian's mean, in the world frame, then clamps at 0. The result ``c``
    satisfies ``sh_eval(c, d) = colour(d)`` **before the clamp**, at every direction: the
    Condon–Shortley sign ``(−1)^m`` is applied to every coefficient and the ``+0.5`` is folded
    into the DC term, ``c_00 = sh[0] + 0.5 / SH_C0``. Inverse: :func:`to_gsplat`.
    Differentiable; degrees 0–4 and above alike.

    Example: degree 1 against the rasteriser's own formula (``C1 = √(3/(4π))``):
        >>> from torch_sh import sh_eval
        >>> sh = torch.randn(4, 3, dtype=torch.float64)  # one Gaussian: (K = 4, RGB)
        >>> x, y, z = d = torch.tensor([0.6, 0.0, 0.8], dtype=torch.float64)
        >>> C1 = math.sqrt(3 / (4 * math.pi))
        >>> colour = GS_SH_C0 * sh[0] - C1 * y * sh[1] + C1 * z * sh[2] - C1 * x * sh[3] + 0.5
        >>> from_gsplat(sh).shape, bool(torch.allclose(sh_eval(from_gsplat(sh), d), colour))
        (torch.Size([3, 4]), True)
    """
    check_float_tensor(sh, "sh")
    if sh.ndim < 2 or sh.shape[-1] != 3:
        raise ValueError(f"sh must have shape (*, K, 3) (RGB last), got {tuple(sh.shape)}")
    sign, off = _gs_sign_offset(sh.shape[-2], sh.dtype, sh.device)
    c = sh.transpose(-1, -2) * sign
    return torch.cat([c[..., :1] + off, c[..., 1:]], -1)


def to_gsplat(coeffs: Tensor) -> Tensor:
    """Inverse of :func:`from_gsplat`: ``(*, 3, K) → (*, K, 3)`` (``sh[0] = c_00 − 0.5/SH_C0``).

    Example: a round trip (5 Gaussians of degree 3), and a constant colour 0.5 is ``sh = 0``:
        >>> sh = torch.randn(5, 16, 3, dtype=torch.float64)
        >>> bool(torch.allclose(to_gsplat(from_gsplat(sh)), sh))
        True
        >>> grey = torch.zeros(3, 1, dtype=torch.float64) + 0.5 / GS_SH_C0  # (RGB, K = 1)
        >>> to_gsplat(grey)  # (K = 1, RGB)
        tensor([[0., 0., 0.]], dtype=torch.float64)
    """
    check_coeffs(coeffs)
    if coeffs.ndim < 2 or coeffs.shape[-2] != 3:
        raise ValueError(f"coeffs must have shape (*, 3, K), got {tuple(coeffs.shape)}")
    sign, off = _gs_sign_offset(coeffs.shape[-1], coeffs.dtype, coeffs.device)
    sh = torch.cat([coeffs[..., :1] - off, coeffs[..., 1:]], -1) * sign
    return sh.transpose(-1, -2)


def from_3dgs(features_dc: Tensor, features_rest: Tensor, channels_last: bool = False) -> Tensor:
    """3DGS SH features → torch_sh coefficients ``(*, 3, K)`` of the rendered colour.

    Layouts:
        * ``channels_last=False`` (the PLY file): ``features_dc`` ``(*, 3)`` = ``f_dc_0..2`` and
          ``features_rest`` ``(*, 3·(K−1))`` = ``f_rest_0…``, channel-major: the ``K−1``
          higher coefficients of R, then those of G, then B.
        * ``channels_last=True`` (graphdeco's ``GaussianModel._features_dc`` ``(*, 1, 3)`` and
          ``_features_rest`` ``(*, K−1, 3)``; gsplat's ``sh0``/``shN``): k-major, RGB last.

    Convention: as :func:`from_gsplat` (the same rasteriser formula): the CS sign ``(−1)^m``
    per coefficient and ``c_00 = f_dc + 0.5/SH_C0``, so ``sh_eval(c, d)`` equals the
    rasteriser's colour before its clamp at 0, for every unit ``d`` in the scene's world frame.
    Inverse: :func:`to_3dgs`. Differentiable.

    Example: two Gaussians of degree 1 from the PLY columns, and the same from the
    channels-last layout:
        >>> dc = torch.randn(2, 3, dtype=torch.float64)    # f_dc_0..2
        >>> rest = torch.randn(2, 9, dtype=torch.float64)  # f_rest_0..8: R's 3, G's 3, B's 3
        >>> c = from_3dgs(dc, rest)
        >>> c.shape  # (N, RGB, K = (1+1)²)
        torch.Size([2, 3, 4])
        >>> dc_last, rest_last = dc[:, None], rest.unflatten(1, (3, 3)).mT  # (2, 1, 3), (2, 3, 3)
        >>> bool(torch.equal(c, from_3dgs(dc_last, rest_last, channels_last=True)))
        True
    """
    check_float_tensor(features_dc, "features_dc")
    check_float_tensor(features_rest, "features_rest")
    check_same_dtype(("features_dc", features_dc), ("features_rest", features_rest))
    if channels_last:
        if features_dc.ndim < 2 or features_dc.shape[-2:] != (1, 3):
            raise ValueError(f"features_dc must have shape (*, 1, 3) with channels_last, got "
                             f"{tuple(features_dc.shape)}")
        if features_rest.ndim < 2 or features_rest.shape[-1] != 3:
            raise ValueError(f"features_rest must have shape (*, K-1, 3) with channels_last, got "
                             f"{tuple(features_rest.shape)}")
        gs_degree(3 * features_rest.shape[-2])
        if features_rest.shape[:-2] != features_dc.shape[:-2]:
            raise ValueError(f"features_dc {tuple(features_dc.shape)} and features_rest "
                             f"{tuple(features_rest.shape)} must share their batch shape")
        return from_gsplat(torch.cat([features_dc, features_rest], -2))
    if features_dc.ndim < 1 or features_dc.shape[-1] != 3:
        raise ValueError(f"features_dc must have shape (*, 3) (f_dc_0..2), got "
                         f"{tuple(features_dc.shape)}")
    if features_rest.ndim < 1:
        raise ValueError("features_rest must have shape (*, 3·(K−1)), got a scalar")
    n = gs_degree(features_rest.shape[-1])
    if features_rest.shape[:-1] != features_dc.shape[:-1]:
        raise ValueError(f"features_dc {tuple(features_dc.shape)} and features_rest "
                         f"{tuple(features_rest.shape)} must share their batch shape")
    rest = features_rest.unflatten(-1, (3, (n + 1) ** 2 - 1))
    return from_gsplat(torch.cat([features_dc[..., None], rest], -1).transpose(-1, -2))


def to_3dgs(coeffs: Tensor, channels_last: bool = False) -> tuple[Tensor, Tensor]:
    """Inverse of :func:`from_3dgs`: ``(*, 3, K)`` → ``(features_dc, features_rest)``, shaped
    ``(*, 3)`` and ``(*, 3·(K−1))`` (PLY order), or ``(*, 1, 3)`` and ``(*, K−1, 3)`` with
    ``channels_last``.

    Example: ``from_3dgs`` then ``to_3dgs`` gives the PLY columns back:
        >>> dc = torch.randn(2, 3, dtype=torch.float64)
        >>> rest = torch.randn(2, 24, dtype=torch.float64)  # degree 2: 24 = 3·(9 − 1) columns
        >>> dc2, rest2 = to_3dgs(from_3dgs(dc, rest))
        >>> bool(torch.allclose(dc2, dc)), bool(torch.allclose(rest2, rest))
        (True, True)
        >>> [tuple(t.shape) for t in to_3dgs(from_3dgs(dc, rest), channels_last=True)]
        [(2, 1, 3), (2, 8, 3)]
    """
    sh = to_gsplat(coeffs)                                   # (*, K, 3)
    if channels_last:
        return sh[..., :1, :], sh[..., 1:, :]
    return sh[..., 0, :], sh[..., 1:, :].transpose(-1, -2).flatten(-2)
