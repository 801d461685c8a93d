"""Lighting estimation: an environment map from images of known G-buffers and BRDFs.

:func:`fit_environment` fits a lat-long map ``(C, H, W)`` to linear images of G-buffers
whose materials are known: it differentiates the :class:`~torch_sh.shading.DeferredShader`
(diffuse and glossy terms) with respect to the map and descends on

    mean_p Σ_c ψ_δ(w_p (I_p − Î_p(L))) / C  +  λ_s E_smooth(log L)  +  λ_p E_prior(log L)

* **parametrisation**: ``L = exp(θ)``, θ a lat-long image at the stage's size
  (:func:`radiance_from_params`; non-negative, and steps are relative, which suits HDR maps
  whose sun is 10⁴× the sky);
* **data term**: relative residuals, ``w_p = 1/(Ī_p + 0.01 Ī)`` (``Ī_p`` the pixel's mean
  over channels, ``Ī`` the mean over the fitted pixels), through the Charbonnier penalty
  ``ψ_δ(r) = √(r² + δ²) − δ``, ``δ = ROBUST`` (``r²/2δ`` well below 1 %, ``|r|`` well
  above: the few pixels the model renders worse, e.g. at grazing views, do not bend the
  whole map, and large residuals count as in a mean relative error); fitted pixels are
  those of the G-buffer's mask with a non-zero normal, a finite value in every channel
  and something to shade (albedo or specular);
* **smoothness** ``E_smooth = (1/4π) ∫ |∇θ|² dΩ`` per channel (:func:`smoothness`: the
  Dirichlet energy of the log map, the same at every resolution);
* **prior** ``E_prior = (1/4π) Σ_t Ω_t u_t (θ_t − θ⁰_t)²`` (:func:`prior_energy`) toward
  the diffuse l ≤ 2 least-squares solution θ⁰ (:func:`diffuse_lighting`, from the purely
  diffuse pixels; a constant map where there are none), with ``u_t = 1`` on the texels no
  glossy pixel constrains and 0 on the others (:func:`_constrained_texels`);
* **coarse to fine**: the l ≤ 2 solution rendered at 8 rows, then each stage doubles the
  rows up to ``size`` (the log map bilinearly upsampled), with fewer pixels at the coarse
  stages (a regular subsample: about 16 per texel);
* **glossy term**: differentiated per material as split-sum (the prefiltered chain,
  linear in the map and cheap to differentiate; SH at the texture's order for BRDFs the
  prefiltered path does not know), times a per-pixel correction ``ρ = Î_shader / Î_split``
  (``method="corrected"``): the shader's most accurate render (:func:`_reference_plan`:
  FIS with ``CORRECTION_SAMPLES``, the brightest texels as point lights; no gradient)
  over the split-sum one, both under the current map, renewed ``CORRECTIONS`` times in
  the last stage. At the fixed point the shader itself reproduces the images; split-sum
  alone is 5–10 % off at grazing views, which the map would absorb.
  ``method="split_sum"``: no correction;
* optionally a GGX roughness per material (``fit_roughness``), where the G-buffer has no
  roughness map.

Convention: the library's: lat-long ``(i, j)`` ↔ ``θ = π(i + ½)/H``, ``φ = 2π(j + ½)/W``,
z up; images ``(B, C, H, W)`` linear radiance, in the G-buffer's (lighting's) frame.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import torch
from torch import Tensor
from torch.nn import functional as F

from ._checks import check_choice, check_float_tensor, check_l_max, check_real
from .brdf import GGX, BRDFTexture
from .environment import Environment, to_latlong
from .projection import latlong_solid_angles, render_latlong
from .shading import DeferredShader, GBuffer
from .shading.gbuffer import _view_dirs
from .shading.plan import FIS_SAMPLES, MaterialPlan
from .shading.prefiltered import equivalent_alpha, lights_resolve, supports

__all__ = ["fit_environment", "FittedEnvironment", "image_residual", "radiance_from_params",
           "params_from_radiance", "smoothness", "prior_energy",
           "diffuse_lighting", "resolved_rows", "diffuse_design", "normal_equations",
           "solve_lighting", "band_leakage", "normal_coverage", "coverage_warning", "KERNELS",
           "METHODS", "MIN_ROWS", "STEPS"]

#: Irradiance kernels of the diffuse least-squares fit (:func:`diffuse_design`).
KERNELS = ("exact", "nonnegative")

METHODS = ("corrected", "split_sum")
#: Rows of the first (coarsest) stage; Environment needs at least 8.
MIN_ROWS = 8
#: Pixels per texel kept at each stage (a regular subsample of the fitted pixels).
PIXELS_PER_TEXEL = 16
#: Relative floor of the data weights: ``w_p = 1/(Ī_p + WEIGHT_FLOOR · Ī)``.
WEIGHT_FLOOR = 0.01
#: A texel is constrained where the glossy pixels' lobe mass per steradian is at least this
#: fraction of its mean over the sphere, and at least this much per mean texel; pixels
#: seen at ``n·v < GRAZING`` (beyond 75.5°) are left out.
COVERAGE_FRACTION, COVERAGE_PIXELS, GRAZING = 0.1, 0.5, 0.25
#: Corrections of the split-sum model by the shader's own render in the last stage.
CORRECTIONS = 12
#: ... but no fewer steps (L-BFGS iterations) than this between two corrections.
MIN_SEGMENT = 10
#: FIS samples of the corrections and the report: 4× the planner's most (FIS_SAMPLES[-1]);
#: on the benchmark's GGX 0.25 input under Grace 1.1 % off the exact integral, 256: 3.4 %.
CORRECTION_SAMPLES = 4 * FIS_SAMPLES[-1]
#: δ of the data term's Charbonnier penalty (relative residual where it turns linear).
ROBUST = 0.01
#: Optimiser steps per stage by default.
STEPS = 400
_ROUGH_LO = 0.02
#: Bound of θ = log L in units of the images' mean radiance (e^20 ≈ 5e8: beyond any sun
#: at these sizes, and no float32 overflow in the shader).
MAX_LOG = 20.0


# ----------------------------------------------------------------------------- pieces
def radiance_from_params(theta: Tensor) -> Tensor:
    """The map ``L = exp(θ)`` of the parameters ``θ`` ``(C, H, W)`` (non-negative;
    :func:`params_from_radiance` inverts it), θ clamped to ``±MAX_LOG`` (so that no step
    of a line search overflows; the fit works in units of the images' mean radiance).
    Differentiable (the gradient is 0 beyond the clamp).

    Example: θ = 0 is the uniform map of radiance 1:
        >>> radiance_from_params(torch.zeros(3, 8, 16)).unique()
        tensor([1.])
    """
    return torch.exp(theta.clamp(-MAX_LOG, MAX_LOG))


def params_from_radiance(radiance: Tensor, floor: float = 1e-6) -> Tensor:
    """``θ = log max(L, floor · mean L)`` of a map ``(C, H, W)`` (zero and negative
    texels raised to the floor). Not differentiated.

    Example: the inverse of :func:`radiance_from_params` on a positive map:
        >>> L = torch.rand(3, 8, 16, generator=torch.Generator().manual_seed(0)) + 0.1
        >>> torch.allclose(radiance_from_params(params_from_radiance(L)), L)
        True
    """
    m = float(radiance.detach().clamp_min(0).mean())
    return torch.log(radiance.detach().clamp_min(max(floor * m, 1e-30)))


def _edge_weights(H: int, W: int, dtype, device) -> tuple[Tensor, Tensor]:
    """Weights of the Dirichlet energy's differences on a lat-long grid: between rows
    ``(H − 1, 1)`` (edge length / distance ``sin θ_e Δφ / Δθ``) and along φ, periodic,
    ``(H, 1)`` (``Δθ / (sin θ_i Δφ)``)."""
    dth, dph = math.pi / H, 2 * math.pi / W
    th_edge = dth * torch.arange(1, H, dtype=dtype, device=device)
    th_row = dth * (torch.arange(H, dtype=dtype, device=device) + 0.5)
    return (torch.sin(th_edge) * dph / dth)[:, None], (dth / (torch.sin(th_row) * dph))[:, None]


def smoothness(theta: Tensor) -> Tensor:
    """``(1/4π) ∫ |∇θ|² dΩ`` summed over channels, of lat-long parameters ``(C, H, W)``:
    the Dirichlet energy by finite differences between neighbouring texels (periodic in
    φ), each weighted by its edge's length over its length across; about the same value
    for a smooth θ at every resolution. A scalar, differentiable.

    Example: θ = cos ϑ (ϑ the polar angle) has ``∫|∇θ|² = ∫ sin²ϑ dΩ = 8π/3``, so 2/3:
        >>> H = 64
        >>> t = torch.cos(math.pi * (torch.arange(H, dtype=torch.float64) + 0.5) / H)
        >>> round(float(smoothness(t[None, :, None].expand(1, H, 2 * H))), 3)
        0.667
    """
    C, H, W = theta.shape
    wv, wh = _edge_weights(H, W, theta.dtype, theta.device)
    dv = theta[:, 1:] - theta[:, :-1]
    dh = torch.roll(theta, -1, -1) - theta
    return ((dv * dv * wv).sum() + (dh * dh * wh).sum()) / (4 * math.pi)


def prior_energy(theta: Tensor, target: Tensor, weight: Tensor) -> Tensor:
    """``(1/4π) Σ_t Ω_t u_t (θ_t − θ⁰_t)²`` summed over channels: parameters and target
    ``(C, H, W)``, per-texel weights ``u`` ``(H, W)`` in ``[0, 1]``. A scalar.

    Example: θ one above the target on every texel of 3 channels (the solid angles sum
    to 4π):
        >>> round(float(prior_energy(torch.ones(3, 8, 16), torch.zeros(3, 8, 16),
        ...                          torch.ones(8, 16))), 4)
        3.0
    """
    C, H, W = theta.shape
    om = latlong_solid_angles(H, W, dtype=theta.dtype, device=theta.device)
    return ((theta - target) ** 2 * (om * weight)).sum() / (4 * math.pi)


def diffuse_lighting(normal: Tensor, albedo: Tensor, radiance: Tensor) -> Tensor:
    """The l ≤ 2 least-squares radiance SH ``(C, 9)`` of diffuse pixels — normals
    ``(N, 3)``, albedo and radiance ``(N, C)`` — with the exact clamped-cosine kernel
    (:func:`normal_equations`, :func:`solve_lighting`).

    Example: albedo 0.5 showing 0.5 everywhere is a uniform radiance 1, ``c₀₀ = √(4π)``:
        >>> n = F.normalize(torch.randn(500, 3, generator=torch.Generator().manual_seed(0),
        ...                             dtype=torch.float64), dim=-1)
        >>> half = torch.full((500, 1), 0.5, dtype=torch.float64)
        >>> c = diffuse_lighting(n, half, half)
        >>> round(float(c[0, 0]), 4), bool(c[0, 1:].abs().max() < 1e-9)
        (3.5449, True)
    """
    AtA, Atb, _ = normal_equations(normal, albedo, radiance, 2, "exact")
    return solve_lighting(AtA, Atb)[0]


# ---------------------------------------------------------------- diffuse least squares
def diffuse_design(normal: Tensor, l_max: int = 2, kernel: str = "exact") -> Tensor:
    """The diffuse image model's design matrix ``(N, 3) → (N, K)`` float64:
    ``D[p, k] = k_l Y_k(n̂_p) / π``, so that a pixel of albedo ``a`` under radiance SH
    ``c`` ``(C, K)`` shows ``a_c · D[p] @ c_c`` — exactly what
    :func:`~torch_sh.shading.shade_diffuse` (``kernel="exact"``: ``k_l = A_l`` of the
    clamped cosine, R&H 2001) and the shader's diffuse term under an Environment
    (``"nonnegative"``: :func:`~torch_sh.convolution.irradiance`'s non-negative kernel)
    compute. Normals are normalised; odd ``l >= 3`` have ``A_l = 0`` (invisible to a
    diffuse image). The shader's default diffuse term under an Environment (the map's
    irradiance, every band) is the exact kernel to all orders: a fit at ``l_max`` 4–8 on
    normals that cover the sphere recovers the map's low bands.

    Example: the constant term is ``A₀ Y₀₀ / π = Y₀₀``:
        >>> D = diffuse_design(torch.tensor([[0.0, 0.0, 1.0]]))
        >>> tuple(D.shape), D.dtype, round(float(D[0, 0]), 4)
        ((1, 9), torch.float64, 0.2821)
    """
    from .basis import sh_basis
    from .convolution import irradiance

    check_choice(kernel, KERNELS, "kernel")
    L = check_l_max(l_max)
    K = (L + 1) ** 2
    n = torch.nn.functional.normalize(normal.double(), dim=-1)
    factors = irradiance(torch.ones(K, dtype=torch.float64, device=n.device), L,
                         None if kernel == "exact" else "nonnegative")
    return sh_basis(n, L) * factors / math.pi


def normal_equations(normal: Tensor, albedo: Tensor, radiance: Tensor, l_max: int = 2,
                     kernel: str = "exact") -> tuple[Tensor, Tensor, Tensor]:
    """Normal equations of the per-channel least-squares fit of ``radiance ≈ albedo ·
    D @ c`` over ``N`` pixels: ``normal`` ``(N, 3)``, ``albedo``, ``radiance`` ``(N, C)``
    → ``AᵀA`` ``(C, K, K)``, ``Aᵀb`` ``(C, K)`` and ``bᵀb`` ``(C,)``, float64, with
    ``A_c = diag(albedo_c) D`` (:func:`diffuse_design`). Sums over images (and ranks) of
    these are the normal equations of a fit shared by all of them.

    Example: 500 pixels of one channel at l ≤ 2:
        >>> n = torch.randn(500, 3, generator=torch.Generator().manual_seed(0))
        >>> AtA, Atb, btb = normal_equations(n, torch.ones(500, 1), torch.ones(500, 1))
        >>> tuple(AtA.shape), tuple(Atb.shape), tuple(btb.shape), AtA.dtype
        ((1, 9, 9), (1, 9), (1,), torch.float64)
    """
    D = diffuse_design(normal, l_max, kernel)
    a, b = albedo.double(), radiance.double()
    if a.shape != b.shape or a.ndim != 2 or a.shape[0] != D.shape[0]:
        raise ValueError(f"albedo and radiance must be (N, C) with N = {D.shape[0]} normals, "
                         f"got {tuple(a.shape)} and {tuple(b.shape)}")
    AtA = torch.stack([(D * (a[:, c:c + 1] ** 2)).T @ D for c in range(a.shape[1])])
    Atb = torch.stack([D.T @ (a[:, c] * b[:, c]) for c in range(a.shape[1])])
    return AtA, Atb, (b * b).sum(0)


def solve_lighting(AtA: Tensor, Atb: Tensor) -> tuple[Tensor, list]:
    """Radiance SH ``(C, K)`` from normal equations (:func:`normal_equations`), and the
    rank of each channel's system: ``torch.linalg.lstsq`` (SVD driver ``gelsd``), so that
    coefficients no pixel constrains (odd ``l >= 3``, normals seen from one side only)
    come out at the minimum norm instead of blowing up.

    Example: normals all around the sphere constrain all 9 coefficients:
        >>> n = torch.randn(500, 3, generator=torch.Generator().manual_seed(0))
        >>> c, rank = solve_lighting(*normal_equations(n, torch.ones(500, 1),
        ...                                            torch.ones(500, 1))[:2])
        >>> tuple(c.shape), rank
        ((1, 9), [9])
    """
    sol = torch.linalg.lstsq(AtA.cpu(), Atb.cpu()[..., None], driver="gelsd")
    return sol.solution[..., 0], [int(r) for r in sol.rank.reshape(-1).tolist()]


#: Amplitude spectrum assumed of the bands a diffuse fit leaves out, per coefficient:
#: ``(l + 1)^-½`` (flat enough for maps with a sun, whose coefficients barely decay).
LEAK_SPECTRUM = 0.5
#: A band is unconstrained where what leaks into it exceeds this fraction of its value.
LEAK_LIMIT = 0.1


def band_leakage(normal: Tensor, l_max: int = 2, kernel: str = "exact") -> Tensor:
    """Per band ``l ≤ l_max`` ``(l_max + 1,)``: the RMS error that the bands the fit leaves
    out (``l_max + 1 … l_max + 6``, amplitudes ``(l + 1)^-LEAK_SPECTRUM`` per coefficient)
    put into the least-squares coefficients of band ``l``, over that band's assumed
    amplitude. Normals all around the sphere keep the bands apart (about 0.01); normals
    from one side (one camera view) do not: the unseen side's light is extrapolated, and
    higher bands alias into the fitted ones (about 0.1–0.2 for l ≤ 2 on a hemisphere).
    Bands the kernel cannot see at all (odd ``l >= 3`` with ``"exact"``) are ``inf``.

    Example: normals over the sphere, and over the half facing +x:
        >>> g = torch.Generator().manual_seed(0)
        >>> d = F.normalize(torch.randn(2000, 3, generator=g, dtype=torch.float64), dim=-1)
        >>> bool((band_leakage(d) < LEAK_LIMIT).all())
        True
        >>> [round(x, 2) for x in band_leakage(d[d[:, 0] > 0]).tolist()]
        [0.11, 0.16, 0.2]
    """
    L = check_l_max(l_max)
    n = normal.detach().reshape(-1, 3).double()
    if n.shape[0] > 20000:  # a regular subsample: the leakage is a property of the spread
        n = n[torch.linspace(0, n.shape[0] - 1, 20000).long()]
    K, Lh = (L + 1) ** 2, L + 6
    D = diffuse_design(n, Lh, kernel)
    band = torch.cat([torch.full((2 * l + 1,), float(l)) for l in range(Lh + 1)]).double()
    sig = (band + 1) ** -LEAK_SPECTRUM
    M = torch.linalg.lstsq(D[:, :K], D[:, K:] * sig[K:], driver="gelsd").solution
    visible = D[:, :K].abs().amax(0) > 0
    out = torch.empty(L + 1, dtype=torch.float64)
    for l in range(L + 1):
        sl = slice(l * l, (l + 1) ** 2)
        out[l] = (float((M[sl] ** 2).sum(1).mean().sqrt() / sig[l * l])
                  if bool(visible[sl].any()) else math.inf)
    return out


def normal_coverage(normal: Tensor, degrees: float = 15.0) -> float:
    """Fraction of the sphere's directions within ``degrees`` of some normal ``(N, 3)`` (a
    Fibonacci set of 2000 directions): about 0.5–0.6 for one camera view.

    Example: normals all around, and over the half facing +x:
        >>> d = F.normalize(torch.randn(2000, 3, generator=torch.Generator().manual_seed(0),
        ...                             dtype=torch.float64), dim=-1)
        >>> round(normal_coverage(d), 2), round(normal_coverage(d[d[:, 0] > 0]), 2)
        (1.0, 0.62)
    """
    n = F.normalize(normal.detach().reshape(-1, 3).double(), dim=-1)
    if n.shape[0] > 20000:
        n = n[torch.linspace(0, n.shape[0] - 1, 20000).long()]
    k = torch.arange(2000, dtype=torch.float64) + 0.5
    z = 1 - 2 * k / 2000
    ph = math.pi * (1 + 5 ** 0.5) * k
    r = (1 - z * z).sqrt()
    d = torch.stack([r * torch.cos(ph), r * torch.sin(ph), z], -1)
    best = torch.cat([(d @ c.T).amax(1, keepdim=True) for c in n.split(4096)], 1).amax(1)
    return float((best >= math.cos(math.radians(degrees))).double().mean())


def coverage_warning(normal: Tensor, l_max: int = 2, kernel: str = "exact") -> str | None:
    """One line where the normals ``(N, 3)`` leave bands of an order-``l_max`` diffuse fit
    unconstrained (:func:`band_leakage` above :data:`LEAK_LIMIT`), naming them; None where
    every visible band is constrained. Bands the kernel cannot see are named apart.

    Example: normals all around need no warning; one side's do:
        >>> d = F.normalize(torch.randn(2000, 3, generator=torch.Generator().manual_seed(0),
        ...                             dtype=torch.float64), dim=-1)
        >>> coverage_warning(d) is None
        True
        >>> coverage_warning(d[d[:, 0] > 0])[:65]
        'the normals cover 62% of the sphere, too little for l_max=2: band'
    """
    leak = band_leakage(normal, l_max, kernel)
    weak = [l for l, x in enumerate(leak.tolist()) if LEAK_LIMIT < x < math.inf]
    if not weak:
        return None
    blind = [l for l, x in enumerate(leak.tolist()) if x == math.inf]
    worst = max(leak[weak].tolist())
    return (f"the normals cover {100 * normal_coverage(normal):.0f}% of the sphere, too little "
            f"for l_max={l_max}: band(s) {_bands(weak)} are unconstrained (other bands alias "
            f"into them, up to {100 * worst:.0f}% of their value; the residual does not show "
            f"it)" + (f"; band(s) {_bands(blind)} are invisible to a diffuse image" if blind
                      else "") + "; add views from other sides, or fit a glossy image with "
            "--brdf")


def _bands(ls: list) -> str:
    """``[0, 1, 2, 4]`` → ``"0-2, 4"``."""
    runs, out = [], []
    for l in ls:
        if runs and l == runs[-1][-1] + 1:
            runs[-1].append(l)
        else:
            runs.append([l])
    for r in runs:
        out.append(str(r[0]) if len(r) == 1 else f"{r[0]}-{r[-1]}")
    return ", ".join(out)


def resolved_rows(pixels: int, brdfs) -> int:
    """Rows of the finest lat-long map ``(H, 2H)`` that ``pixels`` glossy pixels of the
    given BRDFs resolve: texels no smaller than a quarter of the sharpest lobe's
    half-maximum width (≈ 2.57 α, GGX α), and at least one pixel per texel
    (``2H² ≤ pixels``). 0 where nothing is glossy (diffuse images resolve l ≤ 2 only).

    Example: a GGX 0.25 lobe resolves 79 rows where pixels are plenty; 200 pixels, 10:
        >>> resolved_rows(20000, [GGX(0.25, 1.0)]), resolved_rows(200, [GGX(0.25, 1.0)])
        (79, 10)
    """
    alphas = [float(equivalent_alpha(b.brdf if isinstance(b, BRDFTexture) else b))
              for b in brdfs if supports(b.brdf if isinstance(b, BRDFTexture) else b)]
    if pixels <= 0 or not brdfs:
        return 0
    lobe = min(alphas) if alphas else 0.5
    by_lobe = math.ceil(math.pi / (2.57 * lobe / 4))
    by_pixels = int(math.sqrt(pixels / 2))
    return max(MIN_ROWS, min(by_lobe, by_pixels))


@dataclass
class _Pair:
    """One image and its G-buffer as the fit uses them (the G-buffer's mask is the fit's)."""

    gbuffer: GBuffer          # mask: fitted pixels only
    image: Tensor             # (B, C, H, W), 0 where not fitted
    weight: Tensor            # (B, 1, H, W), 0 where not fitted
    glossy: Tensor            # (B, 1, H, W) bool
    diffuse_only: Tensor      # (B, 1, H, W) bool


class FittedEnvironment(Environment):
    """An :class:`~torch_sh.environment.Environment` (the fitted lat-long map) with the
    fit's report:

    * ``residual``: relative RMS of image − model over the fitted pixels, ``‖r‖/‖I‖``;
    * ``relative_error``: mean over fitted pixels of ``|Σ_c r| / Σ_c I``;
    * ``constrained``: ``(H, W)`` bool, the texels the glossy pixels constrain
      (:func:`_constrained_texels`); ``directions``: their number (the others come from the
      prior and the diffuse pixels);
    * ``pixels`` fitted, ``roughness`` (material → fitted GGX roughness), ``history``
      (objective per step), ``stages`` (map sizes), ``seconds``.

    Example: a fit is an Environment the shader takes as it is:
        >>> import torch_sh
        >>> s = torch_sh.scenes.sphere_scene(24, 40)
        >>> g = torch_sh.GBuffer(**{k: s[k] for k in ("normal", "albedo", "mask", "view")})
        >>> sky = torch_sh.Environment(torch_sh.scenes.procedural_sky(16, 32))
        >>> fit = fit_environment(torch_sh.DeferredShader()(g, sky), g, size=(8, 16), steps=5)
        >>> isinstance(fit, torch_sh.Environment), tuple(fit.image.shape)
        (True, (1, 3, 8, 16))
    """

    residual: float
    relative_error: float
    constrained: Tensor
    directions: int
    pixels: int
    roughness: dict
    history: list
    stages: list
    seconds: float

    def __repr__(self) -> str:
        H, W = self.image.shape[-2:]
        return (f"FittedEnvironment({H}x{W}, residual={self.residual:.4f}, relative_error="
                f"{self.relative_error:.4f}, directions={self.directions}/{H * W}, "
                f"pixels={self.pixels}, roughness={self.roughness}, "
                f"seconds={self.seconds:.2f})")


# ----------------------------------------------------------------------------- inputs
def _pairs(images, gbuffers) -> tuple[list[_Pair], float]:
    """The fit's pairs, images divided by the fitted pixels' mean radiance (returned)."""
    imgs = [images] if isinstance(images, Tensor) else list(images)
    gbs = [gbuffers] if isinstance(gbuffers, GBuffer) else list(gbuffers)
    if not imgs:
        raise ValueError("no images to fit")
    if len(gbs) == 1:
        gbs = gbs * len(imgs)
    if len(gbs) != len(imgs):
        raise ValueError(f"give one G-buffer per image, or one for all: {len(imgs)} image(s), "
                         f"{len(gbs)} G-buffer(s)")
    pairs, C = [], None
    for i, (img, gb) in enumerate(zip(imgs, gbs)):
        check_float_tensor(img, f"images[{i}]")
        if not isinstance(gb, GBuffer):
            raise TypeError(f"gbuffers[{i}] must be a GBuffer, got {type(gb).__name__}")
        if img.ndim == 3:
            img = img[None]
        if img.ndim != 4:
            raise ValueError(f"images[{i}] must have shape (B, C, H, W) or (C, H, W), "
                             f"got {tuple(img.shape)}")
        if gb.normal is None:
            raise ValueError(f"gbuffers[{i}] has no normal; the shader needs it")
        B, (H, W) = gb.batch, gb.size
        if (img.shape[0], *img.shape[2:]) != (B, H, W):
            raise ValueError(f"images[{i}] is {tuple(img.shape)}; its G-buffer has "
                             f"(B, H, W) = {(B, H, W)}")
        if C is None:
            C = img.shape[1]
        elif img.shape[1] != C:
            raise ValueError(f"images[{i}] has {img.shape[1]} channels, images[0] {C}")
        img = img.detach()
        ok = torch.isfinite(img).all(1, keepdim=True) & (gb.normal.detach() != 0).any(1, True)
        if gb.mask is not None:
            ok &= gb.mask
        alb = gb.albedo is not None
        diff = (gb.albedo.detach() != 0).any(1, True) if alb else torch.zeros_like(ok)
        gl = (gb.specular.detach() != 0).any(1, True) if gb.specular is not None \
            else torch.zeros_like(ok)
        ok &= diff | gl
        pairs.append(_Pair(replace(gb, mask=ok), torch.where(ok, img, 0).to(img.dtype),
                           ok.to(img.dtype), gl & ok, diff & ~gl & ok))
    if not any(bool(p.weight.any()) for p in pairs):
        raise ValueError("no pixel to fit: every pixel is masked, background, non-finite "
                         "or has neither albedo nor specular")
    total = sum(float((p.image.mean(1, keepdim=True) * p.weight).sum()) for p in pairs)
    count = sum(float(p.weight.sum()) for p in pairs)
    mean = total / count
    if not mean > 0:
        raise ValueError(f"the fitted pixels' mean radiance is {mean:g}; nothing to fit")
    for p in pairs:  # in units of the mean: weights 1/(Ī_p + floor)
        p.image = p.image / mean
        p.weight = p.weight / (p.image.mean(1, keepdim=True).clamp_min(0) + WEIGHT_FLOOR)
    return pairs, mean


def _subsample(p: _Pair, stride: int) -> _Pair:
    """Every ``stride``-th pixel in both axes (all fields, exactly)."""
    if stride == 1:
        return p
    s = (slice(None), slice(None), slice(None, None, stride), slice(None, None, stride))
    gb = replace(p.gbuffer, **{k: getattr(p.gbuffer, k)[s] for k in (
        "normal", "albedo", "mask", "specular", "roughness", "view", "position", "tangent",
        "material") if getattr(p.gbuffer, k) is not None})
    return _Pair(gb, p.image[s], p.weight[s], p.glossy[s], p.diffuse_only[s])


# ----------------------------------------------------------------------------- shading
def _forced_plan(shader: DeferredShader, gb: GBuffer):
    """The shader's plan of ``gb`` with every material's glossy method forced to split-sum
    (SH at the texture's order for BRDFs the prefiltered path does not know): linear in the
    map, cheap to differentiate."""
    plan = shader.plan(gb)
    if plan.specular is None:
        return plan
    methods = {}
    for key, tex in plan.specular.textures.items():
        methods[key] = (MaterialPlan(key, "split_sum") if supports(tex.brdf)
                        else MaterialPlan(key, "sh", l_max=tex.l_max))
    return replace(plan, specular=replace(plan.specular, methods=methods))


def _reference_plan(shader: DeferredShader, gb: GBuffer, env: Environment):
    """The plan of ``gb`` with every glossy material shaded by the shader's most accurate
    method: FIS with :data:`CORRECTION_SAMPLES` samples (the map's brightest texels as
    point lights where its light grid resolves the lobe), SH at the texture's order for
    BRDFs the prefiltered path does not know. Fixed, unlike the
    planner's choice (the fastest within tolerance, by measured time: it varies from run to
    run, and so would the fit)."""
    plan = shader.plan(gb)
    if plan.specular is None:
        return plan
    rows = env.latlong().shape[-2]
    methods = {}
    for key, tex in plan.specular.textures.items():
        if supports(tex.brdf):
            a = torch.as_tensor(equivalent_alpha(tex.brdf), dtype=torch.float64).reshape(1)
            methods[key] = MaterialPlan(key, "fis", samples=CORRECTION_SAMPLES,
                                        lights=lights_resolve(a, rows))
        else:
            methods[key] = MaterialPlan(key, "sh", l_max=tex.l_max)
    return replace(plan, specular=replace(plan.specular, methods=methods))


def _correction(shader: DeferredShader, gb: GBuffer, plan, env: Environment):
    """Per-pixel ratio ``(B, C, H, W)`` of the shader's accurate render
    (:func:`_reference_plan`) to the forced split-sum one (``plan``) under ``env``, in
    ``[1/8, 8]``, 1 where either is 0; None where nothing is glossy."""
    if plan.specular is None:
        return None
    with torch.no_grad():
        ref = shader(gb, env, plan=_reference_plan(shader, gb, env))
        fast = shader(gb, env, plan=plan)
    ok = (fast > 0) & (ref > 0)
    return torch.where(ok, ref / torch.where(ok, fast, 1), 1).clamp(0.125, 8.0)


def _roughness_map(gb: GBuffer, table: dict, values: dict) -> Tensor | None:
    """Per-pixel GGX roughness ``(B, 1, H, W)`` from material → roughness (fitted values
    as tensors, the others the BRDF's own); None when nothing is fitted."""
    if not values:
        return None
    ref = next(iter(values.values()))
    B, (H, W) = gb.batch, gb.size
    out = torch.ones(B, 1, H, W, dtype=gb.normal.dtype, device=gb.normal.device)
    for key, b in table.items():
        b = b.brdf if isinstance(b, BRDFTexture) else b
        if not isinstance(b, GGX):
            continue
        r = values[key].to(out.dtype) if key in values else ref.new_tensor(b.roughness)
        if key is None:
            out = out * 0 + r
        else:
            sel = gb.material.round().long() == key
            out = torch.where(sel, r.to(out.dtype), out)
    return out


def _constrained_texels(pairs, shader: DeferredShader, size: tuple) -> Tensor:
    """``(H, W)`` bool: the lat-long texels the glossy pixels constrain. Under a uniform
    map, the gradient of ``Σ_p I_p^spec / I_p^spec(uniform)`` (split-sum) is the
    density of lobe mass each texel receives, each glossy pixel putting 1 on the map, over
    the pixels seen less obliquely than ``n·v = GRAZING`` (at grazing views the lobe is cut
    and stretched: they say little about one direction); a texel counts where that mass
    per steradian is at least
    ``COVERAGE_FRACTION`` of its mean over the sphere (``Σ m / 4π``) and at least
    ``COVERAGE_PIXELS`` per texel of mean size. A sphere seen from one side constrains all
    but a cap of ~30° behind it. Diffuse pixels are left out: they constrain l ≤ 2 only."""
    H, W = size
    dt = pairs[0].image.dtype
    flat = torch.zeros(1, H, W, dtype=dt, requires_grad=True)
    total = 0.0
    g = torch.zeros(H, W, dtype=dt)
    for p in pairs:
        if not bool(p.glossy.any()):
            continue
        gb = replace(p.gbuffer, albedo=None, mask=p.glossy)
        plan = _forced_plan(shader, gb)
        env = Environment(torch.exp(flat).expand(p.image.shape[1], H, W))
        with torch.no_grad():
            base = shader(gb, Environment(torch.ones(p.image.shape[1], H, W, dtype=dt)),
                          plan=plan).sum(1, keepdim=True)
        img = shader(gb, env, plan=plan).sum(1, keepdim=True)
        ok = p.glossy & (base > 0)
        nv = (F.normalize(gb.normal.detach(), dim=1) * F.normalize(
            _view_dirs(gb, shader.camera_origin).detach(), dim=1)).sum(1, keepdim=True)
        mass = (ok & (nv >= GRAZING)).to(img.dtype)
        s = (img * mass / torch.where(ok, base, 1)).sum()
        g = g + torch.autograd.grad(s, flat)[0][0]
        total += float(mass.sum())
    if total == 0:
        return torch.zeros(H, W, dtype=torch.bool)
    om = latlong_solid_angles(H, W, dtype=dt)
    density = g / om
    return (density >= COVERAGE_FRACTION * total / (4 * math.pi)) & (
        density >= COVERAGE_PIXELS * H * W / (4 * math.pi))


# ----------------------------------------------------------------------------- the fit
def fit_environment(images, gbuffers, brdf=None, size=(32, 64), *, smoothness_weight=1e-6,
                    prior_weight=1e-3, steps: int = STEPS, optimizer: str = "adam",
                    lr: float = 0.1, method: str = "corrected", fit_roughness=False,
                    tolerance: float = 0.02, camera_origin=None,
                    progress: bool = False) -> FittedEnvironment:
    """Fit a lat-long environment map to linear images of known G-buffers (module
    docstring for the objective and the stages).

    Args:
        images: a tensor ``(B, C, H, W)`` / ``(C, H, W)`` or a list of them, linear
            radiance; NaN/inf pixels are left out.
        gbuffers: a :class:`~torch_sh.shading.GBuffer` per image (or one for all), in the
            frame of the map to recover; its ``mask`` is honoured.
        brdf: the glossy materials, as :class:`~torch_sh.shading.DeferredShader` takes
            them (None: diffuse only; a BRDF; or ``{material_id: BRDF}``).
        size: ``(H, W)`` of the map, ``W = 2H``, ``H >= 8``.
        smoothness_weight, prior_weight: λ_s, λ_p (>= 0).
        steps: optimiser steps per stage (Adam) or iterations (L-BFGS); :data:`STEPS`.
        optimizer: ``"adam"`` (lr ``lr`` on θ = log L, cosine-decayed per stage) or
            ``"lbfgs"`` (strong-Wolfe line search).
        method: ``"corrected"`` or ``"split_sum"`` (module docstring).
        fit_roughness: False, True (every GGX material) or material ids (None for a
            single BRDF): their roughness is fitted too, in [0.02, 1]; the G-buffer must
            not carry a roughness map.
        tolerance: of the shader's planner (the correction and the report).
        camera_origin: the eye, for G-buffers with positions instead of views (as
            :class:`~torch_sh.shading.DeferredShader` takes it).
        progress: a tqdm bar over the steps (stderr).

    Returns a :class:`FittedEnvironment` ``(1, C, H, W)`` (float64 maps for float64
    images, else float32), with its report.

    Example: the map of a procedural sky from one render of the demo's spheres, glossy
    and matte (under a second):
        >>> import torch_sh
        >>> s = torch_sh.scenes.sphere_scene(24, 40)
        >>> g = torch_sh.GBuffer(**{k: s[k] for k in ("normal", "albedo", "mask", "view",
        ...                                           "specular")})
        >>> sky = torch_sh.Environment(torch_sh.scenes.procedural_sky(16, 32))
        >>> shader = torch_sh.DeferredShader(brdf=torch_sh.GGX(0.3, 1.0))
        >>> fit = fit_environment(shader(g, sky).detach(), g, torch_sh.GGX(0.3, 1.0),
        ...                       size=(8, 16), steps=30)
        >>> tuple(fit.image.shape), fit.relative_error < 0.05, fit.stages
        ((1, 3, 8, 16), True, [(8, 16)])
    """
    t0 = time.perf_counter()
    check_choice(optimizer, ("adam", "lbfgs"), "optimizer")
    check_choice(method, METHODS, "method")
    lam_s = check_real(smoothness_weight, "smoothness_weight")
    lam_p = check_real(prior_weight, "prior_weight")
    lr = check_real(lr, "lr", low_open=True)
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ValueError(f"steps must be an int >= 1, got {steps!r}")
    try:
        H, W = (int(s) for s in size)
    except (TypeError, ValueError):
        raise TypeError(f"size must be (H, W), got {size!r}") from None
    if W != 2 * H or H < MIN_ROWS:
        raise ValueError(f"size must be (H, 2H) with H >= {MIN_ROWS}, got {tuple(size)}")
    pairs, scale = _pairs(images, gbuffers)
    table = DeferredShader._brdf_table(brdf)
    free = _free_materials(fit_roughness, table, pairs)
    dt = pairs[0].image.dtype
    if dt not in (torch.float32, torch.float64):
        raise TypeError(f"images must be float32 or float64, got {dt}")
    C = pairs[0].image.shape[1]
    shader = _fit_shader(brdf, table, tolerance, camera_origin)

    # the diffuse l ≤ 2 solution: the prior's target and the first stage's start
    coeffs = _diffuse_solution(pairs, C)
    sizes = [H]
    while sizes[0] // 2 >= MIN_ROWS:
        sizes.insert(0, sizes[0] // 2)
    sizes = sizes[-3:]
    rough = {k: torch.logit(torch.tensor((_raw(table[k]).roughness - _ROUGH_LO) / (1 - _ROUGH_LO),
                                         dtype=dt).clamp(1e-4, 1 - 1e-4)).requires_grad_(True)
             for k in free}
    theta = None
    history: list = []
    total_pixels = sum(int(p.weight.gt(0).sum()) for p in pairs)
    bar = _bar(progress, steps * len(sizes))
    try:
        for i, h in enumerate(sizes):
            w = 2 * h
            target = _target(coeffs, pairs, shader, C, h, dt)
            theta = (target.clone() if theta is None
                     else to_latlong(theta.detach()[None], "latlong", h)[0]).requires_grad_(True)
            stride = max(1, round(math.sqrt(total_pixels / (PIXELS_PER_TEXEL * h * w))))
            stage = [_subsample(p, stride) for p in pairs]
            u = (~_constrained_texels(stage, shader, (h, w))).to(dt)
            plans = [_forced_plan(shader, p.gbuffer) for p in stage]
            count = sum(float(p.weight.gt(0).sum()) for p in stage) * C
            params = [theta, *rough.values()]
            last = i == len(sizes) - 1
            run = _optimizer(params, optimizer, lr, steps)
            k = min(CORRECTIONS, steps // MIN_SEGMENT) if last and method == "corrected" else 1
            for n in _segments(steps, k):
                gbs = [_with_rough(p.gbuffer, table, rough) if free else p.gbuffer
                       for p in stage]
                now = Environment(radiance_from_params(theta.detach()))
                ratio = [None] * len(stage)
                if last and method == "corrected":
                    for j, (gb, plan) in enumerate(zip(gbs, plans)):
                        ratio[j] = _correction(shader, gb, plan, now)

                objective = _objective(theta, stage, plans, ratio, shader, table, rough,
                                       count, lam_s, lam_p, target, u)
                run(objective, n, history, bar)
    finally:
        if bar is not None:
            bar.close()
    L = radiance_from_params(theta.detach())
    fitted = {k: float(_ROUGH_LO + (1 - _ROUGH_LO) * torch.sigmoid(v.detach()))
              for k, v in rough.items()}
    with torch.no_grad():
        res, rel = _report(pairs, shader, Environment(L), table, rough)
    out = FittedEnvironment(L * scale)
    out.roughness = fitted
    out.constrained = _constrained_texels(pairs, shader, (H, W))
    out.directions = int(out.constrained.sum())
    out.residual, out.relative_error = res, rel
    out.pixels = total_pixels
    out.history, out.stages = history, [(h, 2 * h) for h in sizes]
    out.seconds = time.perf_counter() - t0
    return out


def _fit_shader(brdf, table: dict, tolerance: float, camera_origin) -> DeferredShader:
    """The fit's shader: BRDF textures at l ≤ 2 where every BRDF has a prefiltered path
    (the texture is then only the planner's), else at l ≤ 8."""
    return DeferredShader(brdf=brdf, tolerance=tolerance, camera_origin=camera_origin,
                          texture_l_max=2 if all(supports(_raw(b)) for b in table.values())
                          else 8, texture_resolution=8)


def image_residual(env: Environment, images, gbuffers, brdf=None, *, tolerance: float = 0.02,
                   camera_origin=None) -> tuple[float, float]:
    """How well a map explains images: ``(residual, relative_error)`` of ``env`` against
    ``images`` of ``gbuffers`` (arguments as :func:`fit_environment` takes them), the
    figures a :class:`FittedEnvironment` reports of itself: the relative RMS ``‖r‖/‖I‖``
    and the mean over fitted pixels of ``|Σ_c r| / Σ_c I``, the images shaded by the fit's
    most accurate methods. Compare a fit with another map (e.g. the true one, where it is
    known): a map that explains the images no worse is as good a fit.

    Example: a fit's own figures (to float32 rounding), and the map that rendered the
    image, which explains it exactly:
        >>> import torch_sh
        >>> s = torch_sh.scenes.sphere_scene(24, 40)
        >>> g = torch_sh.GBuffer(**{k: s[k] for k in ("normal", "albedo", "mask", "view")})
        >>> sky = torch_sh.Environment(torch_sh.scenes.procedural_sky(16, 32))
        >>> img = torch_sh.DeferredShader()(g, sky)
        >>> fit = fit_environment(img, g, size=(8, 16), steps=5)
        >>> res, rel = image_residual(fit, img, g)
        >>> round(res, 5) == round(fit.residual, 5), round(rel, 5) == round(fit.relative_error, 5)
        (True, True)
        >>> image_residual(sky, img, g)[1] < 1e-6
        True
    """
    if not isinstance(env, Environment):
        raise TypeError(f"env must be an Environment, got {type(env).__name__}")
    pairs, scale = _pairs(images, gbuffers)
    table = DeferredShader._brdf_table(brdf)
    shader = _fit_shader(brdf, table, tolerance, camera_origin)
    for p in pairs:  # back in the images' units: the env's (the figures are relative)
        p.image = p.image * scale
    with torch.no_grad():
        return _report(pairs, shader, env, table, {})


def _objective(theta, stage, plans, ratio, shader, table, rough, count, lam_s, lam_p,
               target, u):
    """The stage's objective (module docstring) as a closure of its fixed parts."""
    def objective():
        env = Environment(radiance_from_params(theta))
        data = 0.0
        for p, plan, rho in zip(stage, plans, ratio):
            gb = _with_rough(p.gbuffer, table, rough) if rough else p.gbuffer
            pred = shader(gb, env, plan=plan)
            r = ((pred if rho is None else pred * rho) - p.image) * p.weight
            data = data + ((r * r + ROBUST ** 2).sqrt() - ROBUST).sum()
        return (data / count + lam_s * smoothness(theta)
                + lam_p * prior_energy(theta, target, u))
    return objective


def _raw(b):
    return b.brdf if isinstance(b, BRDFTexture) else b


def _free_materials(fit_roughness, table: dict, pairs) -> list:
    if fit_roughness is False or fit_roughness is None:
        return []
    ggx = [k for k, b in table.items() if isinstance(_raw(b), GGX)]
    keys = ggx if fit_roughness is True else list(fit_roughness)
    for k in keys:
        if k not in table or not isinstance(_raw(table[k]), GGX):
            raise ValueError(f"fit_roughness: material {k!r} is not a GGX material of brdf "
                             f"(GGX materials: {ggx})")
    if keys and any(p.gbuffer.roughness is not None for p in pairs):
        raise ValueError("fit_roughness: the G-buffer has a roughness map, which fixes the "
                         "roughness; drop GBuffer.roughness to fit it per material")
    return keys


def _with_rough(gb: GBuffer, table: dict, rough: dict) -> GBuffer:
    vals = {k: _ROUGH_LO + (1 - _ROUGH_LO) * torch.sigmoid(v) for k, v in rough.items()}
    return replace(gb, roughness=_roughness_map(gb, table, vals))


def _diffuse_solution(pairs, C: int) -> Tensor | None:
    """l ≤ 2 radiance SH ``(C, 9)`` of the purely diffuse pixels, None where there are
    none."""
    n, a, b = [], [], []
    for p in pairs:
        sel = p.diffuse_only[:, 0]
        if not bool(sel.any()):
            continue
        g = p.gbuffer
        n.append(g.normal.detach().movedim(1, -1)[sel])
        a.append(g.albedo.detach().movedim(1, -1)[sel].expand(-1, C))
        b.append(p.image.movedim(1, -1)[sel])
    if not n or sum(x.shape[0] for x in n) < 9:
        return None
    return diffuse_lighting(torch.cat(n), torch.cat(a), torch.cat(b))


def _target(coeffs, pairs, shader, C: int, h: int, dt) -> Tensor:
    """θ⁰ ``(C, h, 2h)``: the log of the l ≤ 2 solution rendered (floored), or of the
    uniform map that fits the images best in the data term's weights."""
    if coeffs is not None:
        L = render_latlong(coeffs.to(dt), h, 2 * h)
        if float(L.clamp_min(0).mean()) > 0:
            return params_from_radiance(L, 1e-3)
    one = Environment(torch.ones(C, h, 2 * h, dtype=dt))
    num = den = 0.0
    with torch.no_grad():
        for p in pairs:
            pred = shader(p.gbuffer, one, plan=_forced_plan(shader, p.gbuffer))
            num += float((pred * p.image * p.weight ** 2).sum())
            den += float((pred * pred * p.weight ** 2).sum())
    s = num / den if den > 0 and num > 0 else 1.0
    return torch.full((C, h, 2 * h), math.log(s), dtype=dt)


def _segments(steps: int, k: int) -> list:
    """``steps`` cut into ``k`` near-equal runs (each >= 1)."""
    k = max(1, min(k, steps))
    return [steps // k + (j < steps % k) for j in range(k)]


def _optimizer(params, optimizer: str, lr: float, steps: int):
    """``run(objective, n, history, bar)``: ``n`` more steps of one stage's optimiser (Adam
    over the stage's ``steps`` with a cosine-decayed rate; L-BFGS restarted per run, as
    its objective changes with each correction)."""
    if optimizer == "adam":
        adam = torch.optim.Adam(params, lr=lr)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(adam, steps, eta_min=0.05 * lr)

    def run(objective, n: int, history: list, bar):
        opt = adam if optimizer == "adam" else torch.optim.LBFGS(
            params, lr=1.0, max_iter=n, history_size=20, line_search_fn="strong_wolfe",
            tolerance_change=1e-12, tolerance_grad=1e-10)

        def closure():
            opt.zero_grad()
            loss = objective()
            loss.backward()
            history.append(float(loss.detach()))
            if bar is not None:
                bar.update(1)
            return loss
        if optimizer == "lbfgs":
            opt.step(closure)
            return
        for _ in range(n):
            closure()
            opt.step()
            sched.step()
    return run


def _bar(progress: bool, total: int):
    if not progress:
        return None
    import sys

    from tqdm import tqdm
    return tqdm(total=total, desc="fit_environment", unit="step", file=sys.stderr)


def _report(pairs, shader, env, table, rough) -> tuple[float, float]:
    """Relative RMS residual and mean relative error of the fitted pixels, the images
    shaded by the shader's accurate methods (:func:`_reference_plan`)."""
    rr = ii = 0.0
    err, count = 0.0, 0
    for p in pairs:
        gb = _with_rough(p.gbuffer, table, rough) if rough else p.gbuffer
        pred = shader(gb, env, plan=_reference_plan(shader, gb, env))
        ok = p.weight > 0
        r = (pred - p.image) * ok
        rr += float((r * r).sum())
        ii += float((p.image * p.image).sum())
        s_ref = p.image.sum(1, keepdim=True)
        good = ok & (s_ref > 0)
        err += float((r.sum(1, keepdim=True).abs()[good] / s_ref[good]).sum())
        count += int(good.sum())
    return math.sqrt(rr / max(ii, 1e-300)), err / max(count, 1)
