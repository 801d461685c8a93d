"""An environment light that holds its map: SH projections and a GGX-prefiltered chain.

``Environment(image, layout=None)`` keeps the map itself, in any layout, and lazily caches
what shaders need, once per map:

* :meth:`Environment.sh` — SH coefficients at any order, windowed or not
  (:func:`torch_sh.projection.project_envmap`, :func:`torch_sh.window.window`);
* :meth:`Environment.chain` — a :class:`PrefilteredChain`: the map convolved with the GGX
  lobe of Karis 2013 in its ``n = v = r`` form, at a ladder of roughnesses, read by
  :meth:`PrefilteredChain.sample` at any direction and roughness (the split-sum and
  filtered-importance-sampling paths of :mod:`torch_sh.shading.prefiltered`).

Everything is differentiable w.r.t. the map pixels (``image.requires_grad``): the chain is
a linear function of the map. Cached products are keyed by the map's version counter, so
an in-place optimiser step invalidates them; while autograd records through a map that
requires grad nothing is kept between calls (each call builds its own graph).

Convention: the library's (:doc:`/conventions`): z up; lat-long pixel ``(i, j)`` ↔
``θ = π(i + ½)/H``, ``φ = 2π(j + ½)/W``; angular and cube layouts as in
:mod:`torch_sh.maps`. Maps are ``(C, H, W)`` / ``(B, C, H, W)`` (cube:
``(6, C, S, S)`` / ``(B, 6, C, S, S)``); linear radiance.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import math
import numbers

import torch
from torch import Tensor
from torch.nn import functional as F

from . import _diskcache, _fused
from ._cache import byte_lru_cache, tensor_version
from ._checks import check_choice, check_float_tensor, check_l_max
from .convolution import irradiance
from .frames import to_library
from .io import load_envmap
from .projection import (
    _check_budget,
    latlong_directions,
    latlong_solid_angles,
    project_envmap,
    render_latlong,
    resolved_l_max,
)
from .window import window as apply_window

__all__ = ["Environment", "PrefilteredChain", "LAYOUTS", "latlong_coords", "to_latlong",
           "ggx_prefilter_weight"]

LAYOUTS = ("latlong", "angular", "cube")
#: Half the ratio of consecutive roughness levels' α (levels at α_j = α_1 · √2^(j−1)).
_LEVEL_STEP = math.sqrt(2.0)
#: Texels across the half-maximum width of the sharpest level's lobe (its α).
_RESOLVED_TEXELS = 3.0
#: Texels across the half-maximum width of a level's lobe (the level's resolution rule).
_TEXELS_PER_FWHM = 8.0
#: ... and of the source each level is summed over (the weight varies little in a texel).
_SOURCE_TEXELS_PER_FWHM = 32.0
#: The prefilter sum runs over source rows within this many α (l-space) of the output row:
#: GGX's D(h)/D(0) < 4e-6 beyond it (its tails are heavy).
#: Reach of each prefilter kernel in θ, in units of α: beyond it the weight is below
#: 4e-6 of the peak (GGX's heavy tail), resp. 3e-7 (the compact cosˢ lobe: exp(−0.42 k²)).
_TAIL_ALPHAS = {"ggx": 48.0, "phong": 6.0}
#: The irradiance map of :meth:`Environment.irradiance`: SH order of the exact
#: clamped-cosine kernel, and rows of the lat-long grid it is rendered on (8 texels per
#: wavelength of band 32).
IRRADIANCE_L, IRRADIANCE_ROWS = 32, 128
#: Rows of the map the prefiltered levels are computed from (level 0 keeps the base's own).
_FILTER_ROWS = 256
_PREFILTER_ELEMENTS = 1 << 22  # kernel elements per chunk of output rows (64 MB complex)
#: Solid-angle fraction of the sphere, brightest texels first, whose excess over the
#: threshold is taken out of the map as point lights (:meth:`Environment.lights`).
LIGHT_FRACTION = 0.03


# ----------------------------------------------------------------------------- layouts
def _guess_layout(image: Tensor) -> str:
    H, W = image.shape[-2:]
    if image.ndim == 5 or (image.ndim == 4 and image.shape[0] == 6 and H == W):
        return "cube"
    if W == 2 * H:
        return "latlong"
    raise ValueError(f"cannot tell the layout of a {H} x {W} map; pass layout= one of "
                     f"{list(LAYOUTS)} (square maps are 'angular' probes or cube faces)")


def latlong_coords(dirs: Tensor) -> tuple[Tensor, Tensor]:
    """``(*, 3) → θ, φ`` ``(*)`` with ``φ ∈ [0, 2π)``; finite gradients everywhere (at the
    poles, where φ is undefined, its gradient is 0).

    Example: +z is θ = 0, −y is θ = π/2, φ = 3π/2 (angles printed in units of π):
        >>> theta, phi = latlong_coords(torch.tensor([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]))
        >>> theta / math.pi, phi / math.pi
        (tensor([0.0000, 0.5000]), tensor([0.0000, 1.5000]))
    """
    x, y, z = dirs.unbind(-1)
    rho2 = x * x + y * y
    ok = rho2 > 1e-30
    rho = torch.where(ok, rho2, 1).sqrt() * ok
    theta = torch.atan2(rho, z)
    phi = torch.atan2(torch.where(ok, y, 0), torch.where(ok, x, 1))
    return theta, torch.remainder(phi, 2 * math.pi)


def _check_dirs_n(dirs, name: str = "dirs") -> Tensor:
    """``dirs`` must be a floating ``(N, 3)`` tensor (else our error, not torch's)."""
    check_float_tensor(dirs, name)
    if dirs.ndim != 2 or dirs.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {tuple(dirs.shape)}")
    return dirs


def _nan_rows(out: Tensor, dirs: Tensor, alpha: Tensor | None = None) -> Tensor:
    """``out`` ``(B, N, C)`` with NaN in the rows whose direction ``(N, 3)`` (or ``α``
    ``(N,)``) holds a NaN: NaN in, NaN out (the angle maths and ``grid_sample`` would read
    such a direction as a real texel, the zenith for ``(NaN, 0, 0)``)."""
    bad = dirs.isnan().any(-1)
    if alpha is not None:
        bad = bad | alpha.isnan()
    return torch.where(bad[None, :, None], float("nan"), out)


def _pad_phi(img: Tensor) -> Tensor:
    """One wrapped column on each side: ``(..., H, W) → (..., H, W + 2)``."""
    return torch.cat([img[..., -1:], img, img[..., :1]], -1)


def _sample_padded(padded: Tensor, theta: Tensor, phi: Tensor) -> Tensor:
    """Bilinear read of φ-padded lat-long maps ``(B, C, H, W + 2)`` at ``(N,)`` angles →
    ``(B, N, C)``; periodic in φ, clamped to the first/last row centre in θ."""
    B, C, H, Wp = padded.shape
    W = Wp - 2
    gx = (phi * (W / math.pi) + 2) / Wp - 1
    gy = theta * (2 / math.pi) - 1
    grid = torch.stack([gx, gy], -1).to(padded.dtype).reshape(1, 1, -1, 2).expand(B, 1, -1, 2)
    out = F.grid_sample(padded, grid, mode="bilinear", padding_mode="border",
                        align_corners=False)
    return out[:, :, 0].transpose(1, 2)


def _sample_layout(image: Tensor, layout: str, dirs: Tensor) -> Tensor:
    """Bilinear read of ``(B, C, H, W)`` (cube ``(B, 6, C, S, S)``) maps at unit dirs
    ``(N, 3)`` → ``(B, N, C)``; NaN where a direction holds a NaN."""
    return _nan_rows(_sample_layout_finite(image, layout, dirs), dirs)


def _sample_layout_finite(image: Tensor, layout: str, dirs: Tensor) -> Tensor:
    if layout == "latlong":
        theta, phi = latlong_coords(dirs)
        return _sample_padded(_pad_phi(image), theta, phi)
    if layout == "angular":  # u = r cos φ, v = r sin φ, r = θ/π; row ↔ −v
        theta, _ = latlong_coords(dirs)
        rho = dirs[:, :2].norm(dim=-1).clamp_min(1e-30)
        r = theta / math.pi
        grid = torch.stack([r * dirs[:, 0] / rho, -r * dirs[:, 1] / rho], -1)
        grid = grid.to(image.dtype).reshape(1, 1, -1, 2).expand(image.shape[0], 1, -1, 2)
        out = F.grid_sample(image, grid, mode="bilinear", padding_mode="border",
                            align_corners=False)
        return out[:, :, 0].transpose(1, 2)
    # cube: face of the largest axis; face coordinates (a, b) from maps._cube_face
    x, y, z = dirs.unbind(-1)
    ax, ay, az = x.abs(), y.abs(), z.abs()
    face = torch.where((ax >= ay) & (ax >= az), torch.where(x >= 0, 0, 1),
                       torch.where(ay >= az, torch.where(y >= 0, 2, 3),
                                   torch.where(z >= 0, 4, 5)))
    # (a, b) such that _cube_face(f, a, b) ∝ dir: +X (1, a, −b), −X (−1, −a, −b),
    # +Y (−a, 1, −b), −Y (a, −1, −b), +Z (b, a, 1), −Z (−b, a, −1)
    a = torch.stack([y / ax, -y / ax, -x / ay, x / ay, y / az, y / az], -1)
    b = torch.stack([-z / ax, -z / ax, -z / ay, -z / ay, x / az, -x / az], -1)
    a = a.gather(-1, face[:, None])[:, 0]
    b = b.gather(-1, face[:, None])[:, 0]
    B, _, C, S, _ = image.shape
    out = image.new_zeros(B, dirs.shape[0], C)
    for f in range(6):
        sel = (face == f).nonzero().squeeze(1)
        if sel.numel() == 0:
            continue
        grid = torch.stack([a[sel], b[sel]], -1).to(image.dtype).reshape(1, 1, -1, 2)
        vals = F.grid_sample(image[:, f], grid.expand(B, 1, -1, 2), mode="bilinear",
                             padding_mode="border", align_corners=False)[:, :, 0]
        out = out.index_copy(1, sel, vals.transpose(1, 2))
    return out


def to_latlong(image: Tensor, layout: str, H: int) -> Tensor:
    """Resample a map of any layout onto a lat-long grid ``(B, C, H, 2H)`` (bilinear at
    the lat-long texel centres; the identity for a lat-long map of that size).

    Example: a uniform 8×8 angular probe becomes a uniform 4×8 lat-long map:
        >>> probe = torch.ones(1, 3, 8, 8, dtype=torch.float64)  # (B, C, S, S)
        >>> ll = to_latlong(probe, "angular", 4)
        >>> ll.shape, bool(torch.allclose(ll, torch.ones_like(ll)))
        (torch.Size([1, 3, 4, 8]), True)
    """
    if layout == "latlong" and image.shape[-2] == H:
        return image
    d = latlong_directions(H, 2 * H, dtype=image.dtype, device=image.device).reshape(-1, 3)
    vals = _sample_layout(image, layout, d)                      # (B, N, C)
    return vals.transpose(1, 2).reshape(image.shape[0], -1, H, 2 * H)


# ----------------------------------------------------------------------------- prefilter
def ggx_prefilter_weight(cos_rl: Tensor, alpha: float) -> Tensor:
    """Karis's ``n = v = r`` prefilter weight ``D(h) max(r·l, 0)`` as a function of
    ``cos_rl = r·l``: ``r·h = √((1 + r·l)/2)``, ``D = α²/(π ((r·h)²(α² − 1) + 1)²)``.

    Example: the peak at ``l = r`` is ``1/(π α²) = 1.2732`` for ``α = 0.5``; 0 behind:
        >>> ggx_prefilter_weight(torch.tensor([1.0, 0.5, 0.0, -0.5], dtype=torch.float64), 0.5)
        tensor([1.2732, 0.2079, 0.0000, 0.0000], dtype=torch.float64)
    """
    a2 = alpha * alpha
    c2 = (1 + cos_rl) / 2  # (r·h)²
    return a2 / (math.pi * (c2 * (a2 - 1) + 1) ** 2) * cos_rl.clamp_min(0)


def phong_prefilter_weight(cos_rl: Tensor, alpha: float) -> Tensor:
    """A compact lobe of the same half-maximum width as GGX's ``α``:
    ``max(r·l, 0)^s`` with ``s = (0.915/α)²`` (FIS footprints, Phong and Blinn–Phong)."""
    return cos_rl.clamp_min(0) ** ((0.915 / alpha) ** 2)


KERNELS = {"ggx": ggx_prefilter_weight, "phong": phong_prefilter_weight}


def _area_downsample(img: Tensor, H: int) -> Tensor:
    """Solid-angle-weighted 2×2 averaging of lat-long maps ``(B, C, H0, 2H0)`` down to
    ``H`` rows (``H0 / H`` a power of two): exact area means of the merged texels."""
    while img.shape[-2] > H:
        h, w = img.shape[-2:]
        om = latlong_solid_angles(h, w, dtype=img.dtype, device=img.device)[:, :1]  # (h, 1)
        num = F.avg_pool2d(img * om, 2)
        den = F.avg_pool2d(om[None, None].expand(1, 1, h, 2), (2, 2))[0, 0]  # (h/2, 1)
        img = num / den
    return img


@byte_lru_cache(256 << 20)
def _kernel_spectra(kernel: str, alpha: float, H: int, W: int, out_rows: int,
                    dt: torch.dtype, dev: torch.device) -> tuple:
    """The map-independent half of :func:`_prefilter_level`: per chunk of output rows, the
    source rows in reach, the conjugate spectra of their kernel rows (real and imaginary
    parts, ``(F, h, o)`` contiguous) and the normalisation ``(o, 1)``. Cached across maps
    and chains of the same size (a map's plain and residual chains share them, and so do
    the maps of a dataset)."""
    f = H // out_rows
    th_src = math.pi * (torch.arange(H, dtype=dt, device=dev) + 0.5) / H
    th_out = math.pi * (torch.arange(out_rows, dtype=dt, device=dev) + 0.5) / out_rows
    omega = latlong_solid_angles(H, W, dtype=dt, device=dev)[:, 0]              # (H,)
    # output centre j sits at fine position f·j + s, s = (f − 1)/2: the kernel is read at
    # Δφ = 2π(k − s)/W, and out[j] = Σ_k L[f·j + k] K[k] is a circular correlation
    dphi = 2 * math.pi * (torch.arange(W, dtype=dt, device=dev) - (f - 1) / 2) / W
    cos_dphi = torch.cos(dphi)
    reach = _TAIL_ALPHAS[kernel] * alpha + 2 * math.pi / H
    st, ct = torch.sin(th_src), torch.cos(th_src)
    step = max(1, _PREFILTER_ELEMENTS // (H * W))
    chunks = []
    for i0 in range(0, out_rows, step):
        to = th_out[i0:i0 + step]                                               # (o,)
        near = ((th_src[None] - to[:, None]).abs() <= reach).any(0)
        rows = near.nonzero().squeeze(1)                                        # (h,)
        cos_rl = (torch.sin(to)[:, None, None] * st[rows, None] * cos_dphi
                  + torch.cos(to)[:, None, None] * ct[rows, None])              # (o, h, W)
        kern = KERNELS[kernel](cos_rl, alpha) * omega[rows, None]
        k = torch.fft.rfft(kern, dim=-1).conj().permute(2, 1, 0)                # (F, h, o)
        # contiguous operands: bmm copies strided ones matrix by matrix (F copies each)
        chunks.append((i0, rows, k.real.contiguous(), k.imag.contiguous(),
                       kern.sum((1, 2))[:, None]))
    return tuple(chunks)


def _prefilter_level(src: Tensor, alpha: float, out_rows: int, kernel: str = "ggx") -> Tensor:
    """GGX-prefiltered lat-long maps ``(B, C, h, 2h)`` (``h = out_rows``, dividing the
    source's ``H``) from source maps ``(B, C, H, W)``, over every source texel t with its
    exact solid angle: ``Σ_t L_t w(r·ω_t) Ω_t / Σ_t w(r·ω_t) Ω_t`` at the output texel
    centres r (w: :func:`ggx_prefilter_weight`).

    The weight depends on ``φ_t − φ_r`` only through ``cos``, so for each output row the
    sum over a source row is a circular convolution along φ: real FFTs, the output columns
    read off at their centres by a phase shift. Source rows farther than
    ``_TAIL_ALPHAS[kernel] · α`` in θ are skipped (weight < 4e-6 of the peak there).
    Computed in the map's dtype (float64 for float64 maps, else float32).
    """
    B, C, H, W = src.shape
    f = H // out_rows
    dt, dev = (torch.float64 if src.dtype == torch.float64 else torch.float32), src.device
    spec = torch.fft.rfft(src.to(dt), dim=-1)                                  # (B, C, H, F)
    out = torch.empty(B, C, out_rows, W // f, dtype=dt, device=dev)
    for i0, rows, kr, ki, norm in _kernel_spectra(kernel, float(alpha), H, W, out_rows, dt,
                                                  dev):
        # one GEMM per frequency, (F, B·C, h) @ (F, h, o), in real arithmetic (complex
        # bmm has no fast CPU kernel: ~100× slower here)
        a = spec[:, :, rows].permute(3, 0, 1, 2).reshape(spec.shape[-1], B * C, -1)
        ar, ai = a.real.contiguous(), a.imag.contiguous()
        acc = torch.complex(torch.bmm(ar, kr) - torch.bmm(ai, ki),
                            torch.bmm(ar, ki) + torch.bmm(ai, kr))
        acc = acc.reshape(-1, B, C, kr.shape[-1]).permute(1, 2, 3, 0)           # (B, C, o, F)
        out[:, :, i0:i0 + kr.shape[-1]] = torch.fft.irfft(acc, n=W, dim=-1)[..., ::f] / norm
    return out.to(src.dtype)


def _rows_for(H: int, alpha: float, texels: float) -> int:
    """The fewest rows, among ``H`` halved while even and > 32, that put ``texels`` texels
    across the half-maximum width (≈ 2.57 α) of the GGX l-lobe."""
    h = H
    while h % 2 == 0 and h > 32 and texels * math.pi / (2.57 * (h // 2)) <= alpha:
        h //= 2
    return h


@contextlib.contextmanager
def _one_thread():
    """Run a block of many small GEMMs and FFTs on one intra-op thread: with other
    processes on the cores, OpenMP's waiting threads made the chain build 100–200× slower
    here (0.55 s vs 95 s for a 64-row map at load 4 on 2 cores); on one thread it is not."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


class PrefilteredChain:
    """The map prefiltered by GGX lobes at a ladder of roughnesses (Karis 2013, split-sum).

    Level 0 is the lat-long map itself (``α = 0``, a mirror); level ``j ≥ 1`` holds the
    map convolved with Karis's ``n = v = r`` GGX weight ``D(h) max(r·l, 0)`` at
    ``α_j = α_1 √2^(j−1)`` up to ``α = 1``, on the coarsest lat-long grid (halvings of the
    base) whose rows still put ``_TEXELS_PER_FWHM`` texels across the lobe; each level is
    computed from the area-averaged map at its own resolution by :func:`_prefilter_level`
    (exact texel solid angles). ``α_1`` is the sharpest lobe the base resolution resolves.

    :meth:`sample` reads a level bilinearly (periodic in φ) and interpolates between
    levels linearly in ``α`` below ``α_1`` and in ``log α`` above (one-sided at the ends,
    so the gradient w.r.t. roughness is the end segment's slope). ``alphas`` ``(n,)``
    float64; ``levels`` a list of ``(B, C, H_j, W_j + 2)`` φ-padded maps.

    Args:
        latlong: ``(B, C, H, 2H)`` lat-long map, linear radiance.
        kernel: ``"ggx"`` (Karis's lobe) or ``"phong"`` (a compact lobe of equal width).

    Example: a sky of radiance 1 above the horizon, 0 below; the weight is clamped to the
    lobe's hemisphere, so at +z every roughness sees sky only, and at the horizon (+x) half:

        >>> sky = torch.zeros(1, 1, 16, 32, dtype=torch.float64)
        >>> sky[..., :8, :] = 1
        >>> chain = PrefilteredChain(sky)
        >>> d = torch.tensor([[0.0, 0.0, 1.0], [1, 0, 0], [1, 0, 0]], dtype=torch.float64)
        >>> chain.sample(d, torch.tensor([1.0, 0.0, 1.0], dtype=torch.float64))  # (B, N, C)
        tensor([[[1.0000],
                 [0.5000],
                 [0.5000]]], dtype=torch.float64)
    """

    def __init__(self, latlong: Tensor, kernel: str = "ggx"):
        check_float_tensor(latlong, "latlong")
        self.kernel = check_choice(kernel, tuple(KERNELS), "kernel")
        src = latlong
        while src.shape[-2] > _FILTER_ROWS and src.shape[-2] % 2 == 0:
            src = _area_downsample(src, src.shape[-2] // 2)
        H = src.shape[-2]
        alpha1 = _RESOLVED_TEXELS * math.pi / (2.57 * H)  # FWHM of the l-lobe ≈ 2.57 α
        alphas = [0.0]
        a = alpha1
        while a < 1.0:
            alphas.append(a)
            a *= _LEVEL_STEP
        alphas.append(1.0)
        # the levels are independent: where no graph is recorded, one Python thread per
        # intra-op thread the caller allows builds them side by side (each op on one
        # thread, so the same result as one by one, and no OpenMP waiting under load)
        inference = torch.is_inference_mode_enabled()
        workers = 1 if torch.is_grad_enabled() and latlong.requires_grad else max(
            1, min(torch.get_num_threads(), len(alphas) - 1))

        def level(a: float) -> Tensor:
            return _pad_phi(_prefilter_level(
                _area_downsample(src, _rows_for(H, a, _SOURCE_TEXELS_PER_FWHM)), a,
                _rows_for(H, a, _TEXELS_PER_FWHM), kernel))

        def in_thread(a: float) -> Tensor:
            # grad and inference modes are per thread, and so is OpenMP's thread count: a
            # new thread would run each op on every core (other bits, and the waiting)
            torch.set_num_threads(1)
            with torch.inference_mode(inference), torch.no_grad():
                return level(a)

        with _one_thread():
            if workers > 1:
                with concurrent.futures.ThreadPoolExecutor(workers) as pool:
                    higher = list(pool.map(in_thread, alphas[1:]))
            else:
                higher = [level(a) for a in alphas[1:]]
        levels = [_pad_phi(latlong), *higher]
        self.alphas = torch.tensor(alphas, dtype=torch.float64)
        self.levels = levels
        self._texel_major = None

    @classmethod
    def from_levels(cls, levels: list, alphas: Tensor, kernel: str = "ggx") -> PrefilteredChain:
        """A chain from its φ-padded levels and their ``α`` (e.g. read back from disk)."""
        chain = cls.__new__(cls)
        chain.kernel, chain.levels, chain.alphas = kernel, list(levels), alphas
        chain._texel_major = None
        return chain

    @property
    def channels(self) -> int:
        return self.levels[0].shape[1]

    @property
    def num_levels(self) -> int:
        return len(self.levels)

    def level_position(self, alpha: Tensor) -> Tensor:
        """Fractional level index ``(*)`` of GGX ``α`` ``(*)``, clamped to ``[0, n − 1]``:
        ``α/α_1`` below ``α_1``, ``1 + log_√2(α/α_1)`` up to the last ladder step, and
        linear in ``log α`` over that (shorter) last step to ``α = 1``."""
        a1, top = float(self.alphas[1]), float(self.alphas[-2])
        n = self.num_levels
        a = alpha.clamp(0, 1)
        mid = 1 + torch.log(a.clamp_min(a1) / a1) / math.log(_LEVEL_STEP)
        pos = torch.where(a > a1, mid, a / a1)
        last = (n - 2) + torch.log(a.clamp_min(top) / top) / math.log(1.0 / top)
        return torch.where(a > top, last, pos).clamp(0, n - 1)

    def fused_args(self, *inputs: Tensor) -> tuple | None:
        """``(levels, α₁, α_top, B)`` for the fused kernel (``csrc/prefiltered.cpp``):
        the levels texel-major ``(H_j, W_j + 2, B·C)``, built once per chain; None where
        the kernel cannot serve the ``inputs`` (not CPU float32/float64 of the levels'
        dtype, B·C > 64) or a gradient is being recorded (the eager path keeps autograd)."""
        lv0 = self.levels[0]
        if (any(t.dtype != lv0.dtype for t in inputs) or not _fused.usable(lv0, "prefiltered")
                or lv0.shape[0] * lv0.shape[1] > 64
                or (torch.is_grad_enabled() and any(
                    t.requires_grad for t in (*inputs, lv0, self.levels[-1])))):
            return None
        key = [(lv, tensor_version(lv)) for lv in self.levels]  # levels changed in place
        held = self._texel_major                                # or replaced: a new copy
        if held is None or len(held[0]) != len(key) or any(
                a is not b or u != v for (a, u), (b, v) in zip(held[0], key)):
            self._texel_major = held = (key, [lv.detach().permute(2, 3, 0, 1).reshape(
                lv.shape[2], lv.shape[3], -1).contiguous() for lv in self.levels])
        return (held[1], float(self.alphas[1]), float(self.alphas[-2]),
                lv0.shape[0])

    def sample(self, dirs: Tensor, alpha: Tensor) -> Tensor:
        """Prefiltered radiance at unit dirs ``(N, 3)`` and GGX ``α`` ``(N,)`` →
        ``(B, N, C)``; NaN where a direction or ``α`` is NaN. Differentiable w.r.t. the map,
        ``dirs`` and ``alpha`` (the fused kernel serves CPU float32/float64 calls that
        record no gradient)."""
        N = _check_dirs_n(dirs).shape[0]
        check_float_tensor(alpha, "alpha")
        if alpha.shape != (N,):
            raise ValueError(f"alpha must have shape ({N},), one α per direction of dirs "
                             f"{tuple(dirs.shape)}, got {tuple(alpha.shape)}")
        B, C = self.levels[0].shape[:2]
        if N == 0:
            return dirs.new_zeros(B, 0, C)
        fused = self.fused_args(dirs, alpha)
        if fused is not None:
            return _nan_rows(_fused.ops("prefiltered").chain_sample(
                dirs.contiguous(), alpha.contiguous(), *fused), dirs, alpha)
        pos = self.level_position(alpha)
        j0 = pos.detach().floor().long().clamp(0, self.num_levels - 2)
        t = (pos - j0.to(pos.dtype))[None, :, None]
        theta, phi = latlong_coords(dirs)
        order = torch.argsort(j0)
        counts = torch.bincount(j0, minlength=self.num_levels).tolist()
        pieces, start = [], 0
        for j, cnt in enumerate(counts):
            if cnt == 0:
                continue
            sel = order[start:start + cnt]
            start += cnt
            th, ph = theta[sel], phi[sel]
            lo = _sample_padded(self.levels[j], th, ph)
            hi = _sample_padded(self.levels[j + 1], th, ph)
            ts = t[:, sel]
            pieces.append(lo + ts * (hi - lo))
        out = torch.cat(pieces, 1)
        inverse = torch.empty_like(order)
        inverse[order] = torch.arange(N, device=order.device)
        return _nan_rows(out.index_select(1, inverse), dirs, alpha)


# ----------------------------------------------------------------------------- environment
class Environment:
    """An environment light: the map plus lazily cached SH projections and a prefiltered
    chain (module docstring).

    Args:
        image: ``(C, H, W)`` or ``(B, C, H, W)`` (cube: ``(6, C, S, S)`` or
            ``(B, 6, C, S, S)``), linear radiance, finite, in the library's frame.
        layout: ``"latlong"``, ``"angular"``, ``"cube"`` or None (guessed where the shape
            tells: ``W = 2H`` → lat-long, a leading 6 of square faces → cube).
        chain_height: rows of the lat-long base of the prefiltered chain, an int >= 8
            (default: the map's own — lat-long ``H``, angular ``S/2``, cube ``2S`` — at most
            512 and at least 8, a smaller map's base resampled up); rounded down to a
            multiple of 8; a chain above :data:`torch_sh.projection.MEMORY_BUDGET` (about
            8 bases of ``B·C·h·2h`` values) is refused.
        frame: the map's named frame (:mod:`torch_sh.frames`: ``"torch_sh"``, the default,
            ``"blender"``, ``"mitsuba"``, ``"threejs"``, ``"debevec"``), changed into the
            library's on construction (:func:`torch_sh.frames.to_library`).

    Example: a uniform sky of radiance 1 has ``c_00 = √(4π) = 3.5449``, and every
    prefiltered level (a normalised lobe) still reads 1:

        >>> import torch, torch_sh
        >>> env = torch_sh.Environment(torch.ones(3, 16, 32, dtype=torch.float64))
        >>> env.sh(2).shape, round(float(env.sh(2)[0, 0, 0]), 4)  # (B, C, K)
        (torch.Size([1, 3, 9]), 3.5449)
        >>> up = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
        >>> env.chain().sample(up, torch.tensor([0.3], dtype=torch.float64))  # (B, N, C)
        tensor([[[1., 1., 1.]]], dtype=torch.float64)
    """

    def __init__(self, image: Tensor, layout: str | None = None, *,
                 chain_height: int | None = None, frame: str = "torch_sh"):
        check_float_tensor(image, "image")
        if layout is None:
            layout = _guess_layout(image)
        check_choice(layout, LAYOUTS, "layout")
        lead = 4 if layout == "cube" else 3
        if image.ndim == lead:
            image = image[None]
        if image.ndim != lead + 1:
            shape = "(B, 6, C, S, S) or (6, C, S, S)" if layout == "cube" else \
                "(B, C, H, W) or (C, H, W)"
            raise ValueError(f"a {layout} map must have shape {shape}, got {tuple(image.shape)}")
        H, W = image.shape[-2:]
        if layout == "latlong" and W != 2 * H:
            raise ValueError(f"a lat-long map must have W = 2H, got {H} x {W}")
        if layout in ("angular", "cube") and H != W:
            raise ValueError(f"an {layout} map must be square, got {H} x {W}")
        if layout == "cube" and image.shape[1] != 6:
            raise ValueError(f"a cube map must have 6 faces in dim -4, got {tuple(image.shape)}")
        if image.numel() == 0:
            raise ValueError("an environment map needs at least one map, one channel and one "
                             f"pixel, got shape {tuple(image.shape)}")
        if not bool(torch.isfinite(image.detach()).all()):
            raise ValueError("the environment map holds NaN or inf pixels")
        if bool((image.detach() < 0).any()):
            raise ValueError("the environment map holds negative radiance "
                             f"(min {float(image.detach().min()):g}); radiance is >= 0")
        if frame != "torch_sh":
            image = to_library(image, layout, frame)
        self.image, self.layout = image, layout
        native = {"latlong": H, "angular": H // 2, "cube": 2 * H}[layout]
        if chain_height is None:
            h = max(8, min(512, native))
        elif isinstance(chain_height, bool) or not isinstance(chain_height, numbers.Integral):
            raise TypeError(f"chain_height must be an int >= 8, got "
                            f"{type(chain_height).__name__} {chain_height!r}")
        elif chain_height < 8:
            raise ValueError(f"chain_height must be >= 8, got {chain_height}")
        else:
            h = int(chain_height)
            B, C = image.shape[0], image.shape[-3]  # the chain, its base and scratch: ~8 bases
            _check_budget(8 * B * C * 2 * h * h * (8 if image.dtype == torch.float64 else 4),
                          f"a prefiltered chain of chain_height = {h} ({B} map(s), {C} "
                          "channels)", "lower chain_height")
        self.chain_height = h - h % 8
        self._cache: dict = {}

    @classmethod
    def load(cls, path, layout: str | None = None, *, chain_height: int | None = None,
             frame: str | None = "auto", **kwargs) -> Environment:
        """Read an EXR or Radiance ``.hdr`` map (:func:`torch_sh.io.load_envmap`, which
        takes ``kwargs``); ``chain_height`` as in the constructor. ``frame`` names the
        map's orientation (:mod:`torch_sh.frames`); the default ``"auto"`` reads a map
        this library wrote as stored (its EXR names its frame), other lat-long maps as
        Blender shows them (Poly Haven's: a Blender G-buffer and its map agree) and angular
        probes as Debevec's, y up; None: as stored."""

        env = load_envmap(path, layout, frame=frame, **kwargs)
        return cls(env.pixels, env.layout, chain_height=chain_height)

    # -- properties
    @property
    def batch(self) -> int:
        return self.image.shape[0]

    @property
    def channels(self) -> int:
        return self.image.shape[-3]

    @property
    def dtype(self) -> torch.dtype:
        return self.image.dtype

    @property
    def device(self) -> torch.device:
        return self.image.device

    def to(self, device=None, dtype: torch.dtype | None = None, *,
           non_blocking: bool = False) -> Environment:
        """This light with its map on ``device`` in ``dtype``, as :meth:`torch.Tensor.to`
        (``env.to(torch.float32)`` too); its caches are rebuilt there on use. ``self`` where
        nothing changes."""
        if isinstance(device, torch.dtype):
            device, dtype = None, device
        image = self.image.to(device, dtype, non_blocking=non_blocking)
        if image is self.image:
            return self
        return type(self)(image, self.layout, chain_height=self.chain_height)

    def __repr__(self) -> str:
        return (f"Environment(layout={self.layout!r}, shape={tuple(self.image.shape)}, "
                f"dtype={self.dtype}, cached={sorted(map(str, self._cache))})")

    # -- cache
    def _cached(self, key, build):
        live = self.image.requires_grad and torch.is_grad_enabled()
        if live:  # a graph per call: nothing kept that a later backward would share
            return build()
        key = (key, tensor_version(self.image))
        if key not in self._cache:
            self._cache = {k: v for k, v in self._cache.items() if k[1] == key[1]}
            self._cache[key] = build()
        return self._cache[key]

    def clear_cache(self) -> None:
        self._cache = {}

    # -- products
    @property
    def resolved_l_max(self) -> int:
        """The highest SH band the map resolves
        (:func:`torch_sh.projection.resolved_l_max`); the shader's planner stays below it."""
        return resolved_l_max(self.layout, self.image.shape[-2:])

    def irradiance(self, normals: Tensor) -> Tensor:
        """Irradiance ``E(n) = ∫ L(ω) max(n·ω, 0) dω`` at unit normals ``(N, 3)`` →
        ``(B, N, C)``, read bilinearly from a cached irradiance map: the exact clamped-cosine
        kernel (R&H 2001, ``E_lm = A_l L_lm``) to ``l = min(IRRADIANCE_L, resolved_l_max)``,
        rendered on a ``IRRADIANCE_ROWS × 2·IRRADIANCE_ROWS`` lat-long grid and clamped at 0.
        The kernel's tail is small (``A_32/A_0 ≈ 3e-4``): within 0.8 % of brute-force
        integration on the six real maps at 64×128 (studio lights the worst), where order 2
        (R&H's 9 terms) is 4–48 % off and its non-negative kernel 18–186 % (the benchmark
        gallery); the shader's default diffuse term reads this map. NaN where a normal holds
        a NaN. Differentiable in the normals and the map."""
        def build():
            L = max(2, min(IRRADIANCE_L, self.resolved_l_max))
            E = render_latlong(irradiance(self.sh(L), L), IRRADIANCE_ROWS, 2 * IRRADIANCE_ROWS)
            return E.clamp_min(0)
        E = self._cached(("irradiance",), build)
        dirs = _check_dirs_n(normals, "normals").to(self.dtype)
        B, C = E.shape[:2]
        if dirs.shape[0] and B * C <= 64 and _fused.usable(E, "prefiltered") and not (
                torch.is_grad_enabled() and (E.requires_grad or dirs.requires_grad)):
            # the prefiltered kernel's bilinear read (the same grid_sample coordinates on
            # the φ-padded map) of a two-level chain of this one map at α = 0: one pass
            # instead of ~20 eager ones (θ, φ, the grid, grid_sample, the NaN rows)
            held = self._cached(("irradiance, texel-major",), lambda: _pad_phi(E).permute(
                2, 3, 0, 1).reshape(E.shape[2], E.shape[3] + 2, B * C).contiguous())
            zero = dirs.new_zeros(dirs.shape[0])
            return _nan_rows(_fused.ops("prefiltered").chain_sample(
                dirs.contiguous(), zero, [held, held], 0.5, 0.5, B), dirs)
        return _sample_layout(E, "latlong", dirs)

    def sh(self, l_max: int, window: str | None = None) -> Tensor:
        """Radiance SH ``(B, C, K)`` to ``l_max`` (exact texel solid angles of the layout),
        optionally windowed (:func:`torch_sh.window.window` kinds; ``"auto"`` deringing
        targets the radiance). Cached per ``(l_max, window)``."""
        l_max = check_l_max(l_max)

        def build():
            c = project_envmap(self.image, self.layout, l_max)
            if window is None:
                return c

            if window == "auto":
                return apply_window(c, "auto", target="radiance")
            return apply_window(c, window)
        return self._cached(("sh", l_max, window), build)

    def latlong(self) -> Tensor:
        """The lat-long base ``(B, C, h, 2h)`` of the chain (``h = chain_height``)."""
        def build():
            if self.layout == "latlong":
                H = self.image.shape[-2]
                if H == self.chain_height:
                    return self.image
                if H % self.chain_height == 0 and ((H // self.chain_height) & (
                        H // self.chain_height - 1)) == 0:
                    return _area_downsample(self.image, self.chain_height)
            return to_latlong(self.image, self.layout, self.chain_height)
        return self._cached(("latlong",), build)

    def chain(self, kernel: str = "ggx", residual: bool = False) -> PrefilteredChain:
        """The prefiltered chain (:class:`PrefilteredChain`) of a kernel (``"ggx"``:
        Karis's split-sum lobe; ``"phong"``: a compact lobe of equal width, for filtered
        importance sampling and Phong-type BRDFs), of the map or, with ``residual``, of the
        map less its lights (:meth:`lights`); built once per map, kernel and kind, and kept
        on disk by the map's content hash (:mod:`torch_sh._diskcache`: a later process
        reads it back instead of rebuilding; ``rm -r ~/.cache/torch_sh`` clears it)."""
        check_choice(kernel, tuple(KERNELS), "kernel")

        def build():
            base = self.latlong()
            make = (lambda: PrefilteredChain(base - self._excess(), kernel)) if residual else \
                (lambda: PrefilteredChain(base, kernel))
            if (base.requires_grad and torch.is_grad_enabled()) or base.device.type != "cpu":
                return make()
            # the chain depends on the base map only: kept on disk by its content hash (and
            # the code that builds it: this module and the map geometry it integrates on)
            key = f"{kernel}|{residual}|{_diskcache.content_hash(base)}"
            from . import maps, projection

            sources = (__file__, maps.__file__, projection.__file__)
            stored = _diskcache.cached("chain", key, sources,
                                       lambda: self._chain_pair(kernel)[int(residual)])
            return PrefilteredChain.from_levels(stored["levels"], stored["alphas"], kernel)
        return self._cached(("chain", kernel, "residual" if residual else "map"), build)

    def _chain_pair(self, kernel: str) -> tuple[dict, dict]:
        """The map's and the residual's chain of a kernel (``{"alphas", "levels"}`` each),
        built as one batch: every level's map-independent kernel spectra
        (:func:`_kernel_spectra`) then serve both. Built one after the other, the second
        found none of them cached: a 1k map's 14 levels hold ~250 MB of spectra, the LRU
        bound, and the cyclic order evicted each before its reuse (56 misses, 0 hits while
        planning a GGX material: 4 of its 11 CPU s)."""
        def build():
            base = self.latlong()
            both = PrefilteredChain(torch.cat([base, base - self._excess()]), kernel)
            B = base.shape[0]
            return tuple({"alphas": both.alphas, "levels": [lv[part].clone() for lv in
                                                            both.levels]}
                         for part in (slice(0, B), slice(B, None)))
        return self._cached(("chain pair", kernel), build)

    def _excess(self) -> Tensor:
        """Per texel of the lat-long base, the radiance above the light threshold τ
        ``(B, C, h, 2h)``: ``L (1 − τ/|L|)`` where the luminance ``|L| = Σ_c L_c > τ``
        (colour kept), τ chosen per map so that texels brighter than τ cover
        :data:`LIGHT_FRACTION` of the sphere (τ, the luminance of the texel at that
        quantile, carries its gradient; which texels lie above it is piecewise constant)."""
        def build():
            base = self.latlong()
            B, C, h, w = base.shape
            lum = base.sum(1)                                                   # (B, h, w)
            om = latlong_solid_angles(h, w, dtype=base.dtype, device=base.device)
            flat, order = lum.detach().reshape(B, -1).sort(1, descending=True)
            cum = om.reshape(-1)[order].cumsum(1)
            k = (cum < LIGHT_FRACTION * 4 * math.pi).sum(1).clamp(max=flat.shape[1] - 1)
            # τ is the luminance of the texel at the quantile: differentiable like the rest
            tau = lum.reshape(B, -1).gather(1, order.gather(1, k[:, None]))[:, 0]  # (B,)
            over = lum > tau[:, None, None]
            scale = torch.where(over, 1 - tau[:, None, None] / torch.where(over, lum, 1), 0)
            return base * scale[:, None]
        return self._cached(("excess",), build)

    def lights(self, rows: int) -> tuple[Tensor, Tensor]:
        """The map's bright part as point lights on a ``rows × 2 rows`` grid: the excess of
        :meth:`_excess` summed per cell with its solid angle, placed at its energy-weighted
        centroid. Returns directions ``(B, M, 3)`` and ``Φ = Σ E Ω`` ``(B, M, C)`` of the M
        cells lit in any map, so that ``L = residual + Σ_m Φ_m δ(ω − ω_m)``; ``rows`` an
        int >= 1 (at most the base's rows are used)."""
        if isinstance(rows, bool) or not isinstance(rows, numbers.Integral):
            raise TypeError(f"rows must be an int >= 1, got {type(rows).__name__} {rows!r}")
        if rows < 1:
            raise ValueError(f"rows must be an int >= 1, got {rows}")
        rows = int(rows)

        def build():
            ex = self._excess()
            B, C, h, w = ex.shape
            r = min(rows, h)
            while h % r:
                r -= 1
            om = latlong_solid_angles(h, w, dtype=ex.dtype, device=ex.device)
            d = latlong_directions(h, w, dtype=ex.dtype, device=ex.device)       # (h, w, 3)
            f = h // r
            phi = F.avg_pool2d(ex * om, f) * (f * f)                            # (B, C, r, 2r)
            e_lum = (ex.sum(1) * om)                                            # (B, h, w)
            cen = F.avg_pool2d(e_lum[:, None] * d.permute(2, 0, 1)[None], f)    # (B, 3, r, 2r)
            lit = (phi.detach().sum(1) > 0).any(0).reshape(-1)                  # (r·2r,)
            idx = lit.nonzero().squeeze(1)
            cd = cen.reshape(B, 3, -1)[:, :, idx].transpose(1, 2)
            centre = latlong_directions(r, 2 * r, dtype=ex.dtype, device=ex.device)
            centre = centre.reshape(-1, 3)[idx].expand(B, -1, -1)
            norm = cd.norm(dim=-1, keepdim=True)
            dirs = torch.where(norm > 0, cd / norm.clamp_min(1e-300), centre)
            return dirs, phi.reshape(B, C, -1)[:, :, idx].transpose(1, 2)
        return self._cached(("lights", rows), build)

    def radiance(self, dirs: Tensor) -> Tensor:
        """Bilinear radiance of the map at unit dirs ``(N, 3)`` → ``(B, N, C)`` (NaN where a
        direction holds a NaN)."""
        return _sample_layout(self.image, self.layout, _check_dirs_n(dirs).to(self.dtype))
