"""BRDF SH textures: :class:`BRDFTexture`, :func:`sample_brdf_texture`, parabolic maps.

A texture holds, per outgoing direction ``wo`` (local frame, z = normal) and part ``p``,
``b[p, k](wo) = ∫ f_p(wi, wo) max(cos θi, 0) Y_k(wi) dωi`` (Kautz, Sloan & Snyder 2002;
conventions of :mod:`torch_sh.brdf`). Layouts:

    * full: a parabolic map of the upper hemisphere (Heidrich & Seidel 1998),
      ``(u, v) = (x, y) / (1 + z)`` in the unit disk, texel centres
      ``u_j = (2j + 1)/R − 1`` (columns, x) and ``v_i = (2i + 1)/R − 1`` (rows, y), stored
      ``(P, K, R, R)`` (``(P, K, n_r, R, R)`` over roughness) and read by one bilinear
      ``grid_sample`` with ``align_corners=False``, ``padding_mode="border"``: the grid
      coordinate is ``(u, v)`` itself. Texels outside the disk hold the value of the rim
      direction at their azimuth; the rim is evaluated at ``cos θo = 1e-6`` (the limit from
      above: BRDFs are 0 at ``cos θo = 0``).
    * reduced (isotropic BRDFs): wo rotated into the xz-plane, ``wo = (sin θo, 0, cos θo)``;
      a 1-D table over the parabolic radius ``u = tan(θo/2) = sin θo/(1 + cos θo)`` at nodes
      ``u_j = j/(R − 1)`` (``u = 0`` is normal incidence, ``u = 1`` grazing), stored
      ``(P, K, R)`` (``(P, K, n_r, R)``), read by one ``grid_sample`` as well: linear in
      ``u`` between nodes, except in the first cell ``[0, u_1]``, where the entries follow
      their exact behaviour at normal view (``b_{l,m} ∝ sin^{|m|} θo``, ``b_{l,0}`` even;
      :func:`reduced_factors`), so that a sample turned by the view's azimuth is a smooth
      function of ``wo`` through ``wo = n`` (values and gradients).

Over roughness, each sample is an explicit linear blend of reads at the two bracketing
roughness nodes (one ``grid_sample`` over both), the end segments at the range's ends, so
that ``d/d roughness`` is the end segment's slope there (a ``grid_sample`` coordinate is
clamped at the border, with a zero gradient, at its end nodes).
"""

from __future__ import annotations

import math
import numbers

import torch
from torch import Tensor, nn

from .._checks import (
    check_choice,
    check_dirs,
    check_float_tensor,
    check_l_max,
    check_real,
    flatten_batch,
)
from ..projection import _check_budget
from ..rotation import rotate_about_z
from .models import as_brdf
from .quadrature import _check_quadrature, project_brdf

__all__ = ["GRAZING_COS", "ROUGHNESS_SLACK", "dir_to_parabolic", "parabolic_to_dir",
           "sample_brdf_texture", "reduced_factors", "BRDFTexture"]

#: cos θo at which the rim (grazing) texels are evaluated: the limit z → 0⁺.
GRAZING_COS = 1e-6


# ----------------------------------------------------------------------------- maps
def dir_to_parabolic(d: Tensor) -> Tensor:
    """Parabolic map of the upper hemisphere (Heidrich & Seidel 1998): ``(*, 3) → (*, 2)``.

    ``(u, v) = (x, y) / (1 + z)`` for unit ``d`` with ``z ≥ 0`` (the unit disk; ``z = 0`` is
    the rim). Directions below the horizon map to the rim point of their azimuth
    (``(x, y)/|(x, y)|``): the denominator is ``max(1 + z, |(x, y)|)``, which equals
    ``1 + z`` exactly when ``z ≥ 0``.

    Example: the normal is the centre, ``(0.6, 0, 0.8)`` is at ``u = 0.6/1.8``, the
    horizon and anything below it on the rim:

        >>> d = torch.tensor([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8], [0.0, 0.6, -0.8]],
        ...                  dtype=torch.float64)
        >>> dir_to_parabolic(d)
        tensor([[0.0000, 0.0000],
                [0.3333, 0.0000],
                [0.0000, 1.0000]], dtype=torch.float64)
    """
    check_dirs(d, "d")
    xy = d[..., :2]
    rho = (xy * xy).sum(-1, keepdim=True)
    rho = torch.where(rho > 0, rho, 1).sqrt()
    den = torch.maximum(1 + d[..., 2:], rho).clamp(min=torch.finfo(d.dtype).tiny)
    return xy / den


def parabolic_to_dir(uv: Tensor, min_cos: float = 0.0) -> Tensor:
    """Inverse of :func:`dir_to_parabolic`: ``(*, 2) → (*, 3)`` unit directions.

    ``z = (1 − r²)/(1 + r²)``, ``(x, y) = 2 (u, v)/(1 + r²)``; points outside the disk
    (``r > 1``) are clamped to the rim ``(u, v)/r``; ``z`` is raised to ``min_cos`` (with
    ``(x, y)`` rescaled to keep unit length).

    Example: back from the map, and a point outside the disk to the rim:
        >>> parabolic_to_dir(torch.tensor([[1 / 3, 0.0], [2.0, 0.0]], dtype=torch.float64))
        tensor([[0.6000, 0.0000, 0.8000],
                [1.0000, 0.0000, 0.0000]], dtype=torch.float64)
    """
    check_float_tensor(uv, "uv")
    if uv.ndim == 0 or uv.shape[-1] != 2:
        raise ValueError(f"uv must have shape (*, 2), got {tuple(uv.shape)}")
    r2 = (uv * uv).sum(-1, keepdim=True)
    uv = torch.where(r2 > 1, uv / r2.clamp(min=1).sqrt(), uv)
    r2 = r2.clamp(max=1)
    z = ((1 - r2) / (1 + r2)).clamp(min=min_cos)
    xy = 2 * uv / (1 + r2)
    n = (xy * xy).sum(-1, keepdim=True)
    xy = xy * torch.where(n > 0, (1 - z * z) / torch.where(n > 0, n, 1), 0).sqrt()
    return torch.cat([xy, z], -1)


def _reduced_nodes(R: int, dtype=torch.float64) -> Tensor:
    """``(R, 3)`` directions ``(sin θ, 0, cos θ)`` at ``u_j = tan(θ_j/2) = j/(R − 1)``."""
    u = torch.linspace(0, 1, R, dtype=dtype)
    uv = torch.stack([u, torch.zeros_like(u)], -1)
    return parabolic_to_dir(uv, GRAZING_COS)


def _full_nodes(R: int, dtype=torch.float64) -> Tensor:
    """``(R, R, 3)`` texel-centre directions, ``[i, j]`` ↔ ``(u_j, v_i)``."""
    c = (2 * torch.arange(R, dtype=dtype) + 1) / R - 1
    v, u = torch.meshgrid(c, c, indexing="ij")
    return parabolic_to_dir(torch.stack([u, v], -1), GRAZING_COS)


# ----------------------------------------------------------------------------- sampling
#: Roughness may leave the texture's range by this much (rounding, the steps of a finite
#: difference at an end node): the end segment is extrapolated linearly there.
ROUGHNESS_SLACK = 1e-5


def _check_roughness(roughness: Tensor, values: Tensor) -> None:
    lo, hi = float(values[0]), float(values[-1])
    if roughness.numel():
        rmin, rmax = float(roughness.detach().min()), float(roughness.detach().max())
        if not (lo - ROUGHNESS_SLACK <= rmin and rmax <= hi + ROUGHNESS_SLACK):
            raise ValueError(f"roughness must lie in the texture's range [{lo:g}, {hi:g}], "
                             f"got values in [{rmin:g}, {rmax:g}]")


def _roughness_bracket(roughness: Tensor, values: Tensor) -> tuple[Tensor, Tensor]:
    """Bracketing node ``i`` ``(N,)`` (long) and weight ``t`` ``(N,)`` of ``roughness``
    between the increasing node ``values`` ``(n_r,)``: ``r = (1 − t) r_i + t r_{i+1}``
    with ``0 ≤ i ≤ n_r − 2``, so that at the ends (``t = 0`` at ``r_0``, ``t = 1`` at
    ``r_{n_r−1}``) the end segment is used and ``d/dr`` is its slope. ``t`` is
    differentiable w.r.t. ``roughness``; ``i`` is not."""
    i = torch.searchsorted(values, roughness.detach().contiguous(), right=True) - 1
    i = i.clamp(0, values.shape[0] - 2)
    r0, r1 = values[i], values[i + 1]
    return i, (roughness - r0) / (r1 - r0)


def _blend_roughness(tab: Tensor, grid: Tensor, roughness: Tensor, values: Tensor
                     ) -> Tensor:
    """``grid_sample`` of ``tab`` ``(1, P·K, n_r, *S)`` (S: the 1 or 2 spatial dims of the
    texture) at the spatial ``grid`` ``(N, len(S))`` in ``(x[, y])`` order, linearly
    interpolated over roughness *explicitly*: the two bracketing roughness nodes are read
    at their exact centres (a constant, detached coordinate) and blended with
    :func:`_roughness_bracket`'s weight ``t``, so ``d/d roughness`` is the bracketing
    segment's slope, the end segments' at the end nodes (a ``grid_sample`` coordinate is
    clamped there by the border padding, whose gradient is 0). ``(P·K, N)``."""
    N, n = grid.shape[0], values.shape[0]
    i, t = _roughness_bracket(roughness, values)
    j = torch.cat([i, i + 1]).to(grid.dtype)[:, None]              # (2N, 1) node indices
    pts = torch.cat([grid.repeat(2, 1), (2 * j + 1) / n - 1], -1)  # roughness coord last
    # reduced (1, P·K, n_r, R): (x, y) = (u, roughness); full: (x, y, z) = (u, v, roughness)
    pts = pts.reshape(1, 1, 2 * N, 2) if tab.ndim == 4 else pts.reshape(1, 1, 1, 2 * N, 3)
    out = nn.functional.grid_sample(tab, pts, mode="bilinear", padding_mode="border",
                                    align_corners=False).reshape(tab.shape[1], 2 * N)
    lo, hi = out[:, :N], out[:, N:]
    return lo + (hi - lo) * t


def _check_table(table: Tensor, reduced: bool, has_r: bool, roughness, roughness_values,
                 batch: tuple) -> None:
    check_float_tensor(table, "table")
    expect = (3 if reduced else 4) + has_r
    if table.ndim != expect:
        form = "reduced" if reduced else "full"
        shape = ("(P, K" + (", n_r" if has_r else "") + (", R)" if reduced else ", R, R)"))
        raise ValueError(f"a {form} table {'with' if has_r else 'without'} roughness must "
                         f"have shape {shape}, got {tuple(table.shape)}")
    if has_r != (roughness is not None):
        raise ValueError("roughness must be given exactly when the texture has a roughness "
                         f"axis (roughness_values={'set' if has_r else None}, "
                         f"roughness={'set' if roughness is not None else None})")
    if has_r:
        check_float_tensor(roughness, "roughness")
        if tuple(roughness.shape) != tuple(batch):
            raise ValueError(f"roughness must have shape {tuple(batch)} (that of wo_local "
                             f"without its last dim), got {tuple(roughness.shape)}")
        if table.shape[2] != roughness_values.shape[0]:
            raise ValueError(f"table has {table.shape[2]} roughness nodes, roughness_values "
                             f"{tuple(roughness_values.shape)}")
        _check_roughness(roughness, roughness_values)


def _read_reduced(table: Tensor, g_u: Tensor, roughness: Tensor | None,
                  values: Tensor | None) -> Tensor:
    """``(P, K, N)``: the reduced table linearly interpolated at the grid coordinates
    ``g_u`` ``(N,)`` (align_corners=False) and, with a roughness axis, at ``roughness``."""
    P, K = table.shape[:2]
    N = g_u.shape[0]
    tab = table.reshape(1, P * K, *table.shape[2:])
    if values is not None:
        return _blend_roughness(tab, g_u[:, None], roughness, values).reshape(P, K, N)
    grid = torch.stack([g_u, torch.zeros_like(g_u)], -1).reshape(1, 1, N, 2)
    out = nn.functional.grid_sample(tab[:, :, None], grid, mode="bilinear",  # a one-row image
                                    padding_mode="border", align_corners=False)
    return out.reshape(P, K, N)


def _node_rows(table: Tensor, rows: Tensor, j: int, roughness: Tensor | None,
               values: Tensor | None) -> Tensor:
    """Entries ``rows`` at the reduced node ``u_j``: ``(P, len(rows))``, or ``(P, len(rows),
    N)`` linearly interpolated over roughness."""
    col = table.index_select(1, rows)[..., j]  # (P, n) or (P, n, n_r)
    if values is None:
        return col
    i, t = _roughness_bracket(roughness, values)
    return col.index_select(2, i) * (1 - t) + col.index_select(2, i + 1) * t


def reduced_factors(table: Tensor, cos_theta: Tensor, wx: Tensor, wy: Tensor,
                    roughness: Tensor | None = None, roughness_values: Tensor | None = None
                    ) -> tuple[Tensor, Tensor, Tensor]:
    """A reduced texture at ``wo = (wx, wy, cos θo)`` in factored form ``(A, cw, sw)``:
    ``(N,), (N,), (N,) → (N, P, K), (N,), (N,)``, with the sample
    ``b(wo) = rotate_about_z(A, cw, sw)`` (:func:`torch_sh.rotation.rotate_about_z`, which
    uses ``(cw, sw)`` unnormalised: row ``m`` picks up ``|(cw, sw)|^{|m|}``).

    ``cos θo ∈ [0, 1]``, ``wx² + wy² = 1 − cos² θo`` (above the horizon; the caller clamps).
    ``u = ρ/(1 + cos θo)`` with ``ρ = |(wx, wy)| = sin θo`` (no square root of ``1 − c``).
    Between the nodes ``u_1 … u_{R−1}`` the entries are linear in ``u`` (``(cw, sw)`` is
    the unit azimuth). In the first cell ``[0, u_1]`` they follow their exact behaviour at
    normal view, ``b_{l,m} ∝ sin^{|m|} θo`` and ``b_{l,0}`` even in ``θo`` (an isotropic
    lobe turned by ``φ`` about z is a smooth function of ``wo``):
    ``b_{l,m}(u) = b_{l,m}(u_1) (u/u_1)^{|m|}`` (``(cw, sw) = (wx, wy)/(u_1 (1 + c))``), and
    ``b_{l,0}(u) = b_{l,0}(0) + (b_{l,0}(u_1) − b_{l,0}(0)) (u/u_1)²``, so that the sample
    is a smooth function of ``(wx, wy)`` at ``wo ∥ n`` (a piecewise-linear cell would put a
    cone there). Differentiable, with finite gradients at ``wo = n``. NaN in any input
    gives NaN entries for that direction.

    Example: turned by ``(cw, sw)`` the factors give :meth:`BRDFTexture.sample_any`; a view
    along +y has the unit azimuth ``(0, 1)``:

        >>> from torch_sh.brdf import BRDFTexture, Phong
        >>> from torch_sh.rotation import rotate_about_z
        >>> tex = BRDFTexture(Phong(20.0), 4, resolution=8, dtype=torch.float64)
        >>> wo = torch.tensor([[0.0, 0.6, 0.8]], dtype=torch.float64)
        >>> A, cw, sw = reduced_factors(tex.table, wo[:, 2], wo[:, 0], wo[:, 1])
        >>> (cw, sw), bool(torch.allclose(rotate_about_z(A, cw, sw), tex.sample_any(wo)))
        ((tensor([0.], dtype=torch.float64), tensor([1.], dtype=torch.float64)), True)
    """
    R = table.shape[-1]
    dt = cos_theta.dtype
    u1 = 1.0 / (R - 1)
    w2 = wx * wx + wy * wy
    ok = w2 > 0
    rho = torch.where(ok, torch.where(ok, w2, 1).sqrt(), 0)
    edge = u1 * (1 + cos_theta)                      # ρ at u = u_1
    first = rho < edge
    s = torch.where(first, edge, rho)                # (1 + c) max(u, u_1) > 0
    g_u = (2 * (s / (1 + cos_theta)) * (R - 1) + 1) / R - 1
    tab = table.to(dt)
    vals = None if roughness_values is None else roughness_values.to(dt)
    r = None if roughness is None else roughness.to(dt)
    A = _read_reduced(tab, g_u, r, vals)             # (P, K, N) at max(u, u_1)
    L = math.isqrt(table.shape[1]) - 1
    zonal = torch.tensor([l * (l + 1) for l in range(L + 1)], device=table.device)
    d0 = _node_rows(tab, zonal, 0, r, vals) - _node_rows(tab, zonal, 1, r, vals)
    if d0.ndim == 2:
        d0 = d0[..., None]
    lift = torch.where(first, 1 - w2 / (s * s), 0)  # 1 − (u/u_1)² in the first cell
    A = A.index_add(1, zonal, d0 * lift)
    # NaN in, NaN out: the border padding clamps a NaN coordinate to a finite texel
    A = A + 0 * (cos_theta + w2)
    return A.permute(2, 0, 1), wx / s, wy / s


def sample_brdf_texture(table: Tensor, wo: Tensor, *, reduced: bool,
                        roughness: Tensor | None = None,
                        roughness_values: Tensor | None = None,
                        rotate: bool = False) -> Tensor:
    """Read a BRDF SH texture at outgoing directions: ``(*, 3) → (*, P, K)``.

    ``table``: full ``(P, K, R, R)`` / ``(P, K, n_r, R, R)`` or reduced ``(P, K, R)`` /
    ``(P, K, n_r, R)`` (layouts in :mod:`torch_sh.brdf.texture`), read by ``grid_sample``
    (``align_corners=False``, ``padding_mode="border"``) over ``P·K`` channels.

    Full form: bilinear over the parabolic map; any ``wo`` of the upper hemisphere (``wo``
    is normalised; below the horizon → the rim).

    Reduced form (:func:`reduced_factors`: linear in ``u`` between nodes, the exact
    parity ``b_{l,m} ∝ sin^{|m|} θo`` in the first cell): without ``rotate`` only
    ``c = cos θo = wo[..., 2]`` is used, the caller having rotated ``wo`` into the xz-plane
    (``wo = (sin θo, 0, cos θo)``); ``sin θo = √((1 − c)(1 + c))`` with the product clamped
    at 1e-30, so the gradient w.r.t. ``c`` is finite (it is genuinely unbounded at
    ``c = 1`` in that parametrisation, where ``b_{l,1} ∝ sin θo``). With ``rotate`` any
    ``wo`` may be passed: the coefficients are turned by its azimuth φo about z
    (:func:`torch_sh.rotation.rotate_about_z`), smoothly through ``wo ∥ n``; below the
    horizon ``wo`` is moved to the horizon at its azimuth. ``wo`` is not normalised (pass
    unit vectors).

    ``roughness`` ``(*,)`` is interpolated linearly between the two bracketing nodes of
    ``roughness_values`` ``(n_r,)`` (increasing), an explicit blend of two reads, so that
    ``d/d roughness`` is the segment's slope, the end segment's at the end nodes (and up to
    :data:`ROUGHNESS_SLACK` beyond them, where the end segment is extrapolated); further
    outside the range → ValueError. Differentiable w.r.t. ``table``, ``wo`` and
    ``roughness``. A NaN in ``wo`` gives NaN coefficients for that direction (the border
    padding alone would read a finite texel). The result may be a non-contiguous view.

    Example (what :meth:`BRDFTexture.sample` does with the module's own table):
        >>> from torch_sh.brdf import BRDFTexture, Phong
        >>> tex = BRDFTexture(Phong(20.0), 4, resolution=8, dtype=torch.float64)
        >>> wo = torch.tensor([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]], dtype=torch.float64)
        >>> b = sample_brdf_texture(tex.table, wo, reduced=True)  # (N, P, K)
        >>> b.shape, bool(torch.equal(b, tex.sample(wo)))
        (torch.Size([2, 1, 25]), True)
    """
    check_dirs(wo, "wo_local")
    has_r = roughness_values is not None
    _check_table(table, reduced, has_r, roughness, roughness_values, wo.shape[:-1])
    flat, restore = flatten_batch(wo, 1)
    r = None if roughness is None else roughness.reshape(-1).to(flat.dtype)
    if reduced:
        x, y, z = flat.unbind(-1)
        c = z.clamp(0, 1)
        if rotate:  # below the horizon: the horizon direction at the same azimuth
            w2 = x * x + y * y
            ok = w2 > 0
            rho = torch.where(ok, w2, 1).sqrt()
            below = z < 0
            x = torch.where(below, torch.where(ok, x / rho, 1), x)
            y = torch.where(below, torch.where(ok, y / rho, 0), y)
        else:
            x = ((1 - c) * (1 + c)).clamp(min=1e-30).sqrt()
            y = torch.zeros_like(x)
        A, cw, sw = reduced_factors(table, c, x, y, r, roughness_values)
        guard = 0 * flat.sum(-1)  # NaN in any component (x, y unread without rotate)
        return restore(rotate_about_z(A, cw, sw) + guard[:, None, None])
    P, K = table.shape[:2]
    N = flat.shape[0]
    tab = table.to(flat.dtype).reshape(1, P * K, *table.shape[2:])
    uv = dir_to_parabolic(nn.functional.normalize(flat, dim=-1))
    if has_r:
        out = _blend_roughness(tab, uv, r, roughness_values.to(flat.dtype))
    else:
        out = nn.functional.grid_sample(tab, uv.reshape(1, 1, N, 2), mode="bilinear",
                                        padding_mode="border", align_corners=False)
    out = out.reshape(P, K, N) + 0 * flat.sum(-1)  # NaN in, NaN out (as reduced_factors)
    return restore(out.permute(2, 0, 1))


# ----------------------------------------------------------------------------- module
class BRDFTexture(nn.Module):
    """SH coefficients of ``f(·, wo) max(cos θi, 0)`` tabulated over outgoing directions.

    ``BRDFTexture(brdf, l_max, resolution=32, roughness=None, reduced=None,
    quadrature=None, dtype=torch.float32, build=True)``.

    Convention: :mod:`torch_sh.brdf` (local frame z = normal; SH of :mod:`torch_sh.basis`;
    ``b[p, k](wo) = ∫ f_p(wi, wo) max(cos θi, 0) Y_k(wi) dωi``; outgoing radiance
    ``Σ_p w_p Σ_k b[p, k] L_k`` with ``L`` in the local frame). Kautz, Sloan & Snyder 2002.

    Args:
        brdf: a :class:`BRDF` or a callable ``f(wi, wo)`` (wrapped as :class:`CustomBRDF`).
        l_max: highest band stored.
        resolution: R, texels per side of the parabolic map (full) or nodes of θo (reduced).
        roughness: None, or an increasing sequence (≥ 2) of roughness values in (0, 1]
            for BRDFs that have one (GGX): an extra axis, linearly interpolated by
            :meth:`sample`. The BRDF's own roughness is then ignored.
        reduced: the 1-D isotropic table (True), the parabolic map (False), or None: reduced
            exactly when ``brdf.isotropic``.
        quadrature: see :func:`project_brdf`.
        dtype: storage dtype (built in float64).
        build: False allocates zeros of the right shape (for :meth:`load_state_dict`).

    The table is a persistent buffer ``table`` (it *is* the state: ``state_dict`` and
    ``torch.save(texture)`` both round-trip; ``torch.load(..., weights_only=False)`` for the
    whole object). The configuration travels in the state dict as extra state and is
    checked on load.

    Example: an isotropic lobe gets the reduced 1-D table ``(P, K, R)``; at its nodes it
    holds :func:`project_brdf` (to rounding), and its band limit says how many bands the
    lobe needs for < 1 % of its energy above them (all 4 here: raise ``l_max``):

        >>> from torch_sh.brdf import Phong, project_brdf
        >>> tex = BRDFTexture(Phong(20.0), 4, resolution=8, dtype=torch.float64)
        >>> tex.table.shape, tex.band_limit(0.01)
        (torch.Size([1, 25, 8]), 4)
        >>> wo = tex.texel_dirs()[:-1]  # the nodes but the grazing rim
        >>> bool(torch.allclose(tex(wo), project_brdf(Phong(20.0), wo, 4), atol=1e-12))
        True
    """

    def __init__(self, brdf, l_max: int, resolution: int = 32, roughness=None,
                 reduced: bool | None = None, quadrature=None, dtype: torch.dtype = torch.float32,
                 build: bool = True):
        """Tabulate ``brdf`` (arguments: the class docstring); ``build=False`` only
        allocates the table."""
        super().__init__()
        self.brdf = as_brdf(brdf)
        self.l_max = check_l_max(l_max)
        if isinstance(resolution, bool) or not isinstance(resolution, numbers.Integral) \
                or resolution < 2:
            raise ValueError(f"resolution must be an int >= 2, got {resolution!r}")
        self.resolution = int(resolution)
        if reduced is None:
            reduced = self.brdf.isotropic
        elif reduced and not self.brdf.isotropic:
            raise ValueError("the reduced (1-D) texture needs an isotropic BRDF, "
                             f"got {self.brdf!r}")
        self.reduced = bool(reduced)
        self.quadrature = _check_quadrature(quadrature, self.l_max)
        if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
            raise TypeError(f"dtype must be a floating torch.dtype, got {dtype!r}")
        values = None
        if roughness is not None:
            vals = [check_real(r, "roughness", 0.0, 1.0, low_open=True)
                    for r in (roughness.tolist() if isinstance(roughness, Tensor) else roughness)]
            if len(vals) < 2 or any(b <= a for a, b in zip(vals, vals[1:])):
                raise ValueError(f"roughness must be a strictly increasing sequence of >= 2 "
                                 f"values in (0, 1], got {vals}")
            self.brdf.with_roughness(vals[0])  # raises for BRDFs without roughness
            values = torch.tensor(vals, dtype=torch.float64)
        self.register_buffer("roughness_values", values)
        shape = (self.parts, (self.l_max + 1) ** 2,
                 *(() if values is None else (len(values),)),
                 *((self.resolution,) if self.reduced else (self.resolution,) * 2))
        item = torch.finfo(dtype).bits // 8   # the table, and built: its float64 values too
        _check_budget(math.prod(shape) * (item + 8 * build), f"a BRDF texture of l_max = "
                      f"{self.l_max} at resolution {self.resolution}", "lower l_max (the "
                      "shader's texture_l_max) or the resolution")
        table = torch.zeros(shape, dtype=dtype)
        if build:
            table = self._build().to(dtype)
        self.register_buffer("table", table)

    # -- build
    def texel_dirs(self) -> Tensor:
        """float64 directions of the stored samples: ``(R, 3)`` (reduced) or ``(R, R, 3)``
        (full, ``[i, j]`` ↔ ``(u_j, v_i)``)."""
        R = self.resolution
        return _reduced_nodes(R) if self.reduced else _full_nodes(R)

    def _build(self) -> Tensor:
        dirs = self.texel_dirs()
        flat = dirs.reshape(-1, 3)
        brdfs = ([self.brdf] if self.roughness_values is None else
                 [self.brdf.with_roughness(float(r)) for r in self.roughness_values])
        tabs = []
        for b in brdfs:
            coef = project_brdf(b, flat, self.l_max, self.quadrature)  # (T, P, K)
            tabs.append(coef.permute(1, 2, 0).reshape(self.parts, -1, *dirs.shape[:-1]))
        if self.roughness_values is None:
            return tabs[0]
        return torch.stack(tabs, 2)

    # -- properties
    @property
    def parts(self) -> int:
        return self.brdf.parts

    @property
    def num_coeffs(self) -> int:
        return (self.l_max + 1) ** 2

    # -- sampling
    def sample(self, wo_local: Tensor, roughness: Tensor | None = None) -> Tensor:
        """``(*, 3), (*,) → (*, P, K)``: :func:`sample_brdf_texture` on this table.

        Reduced form: only ``cos θo = wo_local[..., 2]`` is read; the caller must have
        rotated ``wo`` into the xz-plane (frames whose x axis is the tangential part of the
        view direction). Use :meth:`sample_any` for arbitrary azimuths.
        """
        return sample_brdf_texture(self.table, wo_local, reduced=self.reduced,
                                   roughness=roughness, roughness_values=self.roughness_values)

    def sample_any(self, wo_local: Tensor, roughness: Tensor | None = None) -> Tensor:
        """Like :meth:`sample` for any azimuth ``φo``: the reduced form samples at θo and
        rotates the coefficients by ``φo`` about z (:func:`torch_sh.rotation.rotate_about_z`),
        smoothly through ``wo ∥ n`` (where the vector is zonal). The full form is
        :meth:`sample`."""
        return sample_brdf_texture(self.table, wo_local, reduced=self.reduced,
                                   roughness=roughness, roughness_values=self.roughness_values,
                                   rotate=self.reduced)

    def sample_factors(self, cos_theta: Tensor, wx: Tensor, wy: Tensor,
                       roughness: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """Reduced form only: :func:`reduced_factors` on this table, ``(N,) ×3 → (A (N, P,
        K), cw (N,), sw (N,))`` with :meth:`sample_any` ``= rotate_about_z(A, cw, sw)``; lets
        a caller fold the azimuthal turn into its own rotation (the glossy shader does)."""
        if not self.reduced:
            raise ValueError("sample_factors needs a reduced (isotropic) texture, got the "
                             "full parabolic form")
        if (roughness is None) != (self.roughness_values is None):
            raise ValueError("roughness must be given exactly when the texture has a "
                             f"roughness axis (roughness_values="
                             f"{'set' if self.roughness_values is not None else None})")
        if roughness is not None:
            _check_roughness(roughness, self.roughness_values)
        return reduced_factors(self.table, cos_theta, wx, wy, roughness, self.roughness_values)

    def forward(self, wo_local: Tensor, roughness: Tensor | None = None) -> Tensor:
        """:meth:`sample`: local outgoing directions ``(*, 3)`` (and roughness ``(*,)``
        for a texture with a roughness axis) → BRDF SH vectors ``(*, P, K)``."""
        return self.sample(wo_local, roughness)

    # -- orders
    def truncate(self, l_max: int) -> BRDFTexture:
        """A texture holding bands ``0 … l_max`` of this one (shares no memory)."""
        l_max = check_l_max(l_max)
        if l_max > self.l_max:
            raise ValueError(f"texture holds l_max={self.l_max}, {l_max} requested")
        new = BRDFTexture(self.brdf, l_max, self.resolution,
                          None if self.roughness_values is None else self.roughness_values,
                          self.reduced, self.quadrature, self.table.dtype, build=False)
        new.table = self.table[:, :(l_max + 1) ** 2].clone()
        return new.to(self.table.device)

    def band_energy(self) -> Tensor:
        """``(P, L+1, *grid)``: ``Σ_m b_lm²`` per part, band and stored direction."""
        b2 = self.table.to(torch.float64) ** 2
        return torch.stack([b2[:, l * l:(l + 1) ** 2].sum(1) for l in range(self.l_max + 1)], 1)

    def band_limit(self, tol: float, reduce: str = "max") -> int:
        """Smallest ``l`` such that the bands above ``l`` hold less than a fraction ``tol``
        of the energy ``Σ_k b_k²``. ``reduce="max"``: for every part, stored direction and
        roughness (entries with a negligible total, < 1e-12 of the part's largest, are
        skipped); grazing directions, whose lobes the horizon cuts sharply, usually decide
        it. ``reduce="mean"``: of the energy summed over stored directions and roughness
        (per part, max over parts). Returns at most ``l_max``: the texture cannot certify
        more."""
        tol = check_real(tol, "tol", 0.0, 1.0)
        check_choice(reduce, ("max", "mean"), "reduce")
        e = self.band_energy().flatten(2)  # (P, L+1, T)
        if reduce == "mean":
            e = e.sum(2, keepdim=True)
        total = e.sum(1)  # (P, T)
        keep = total > 1e-12 * total.amax(1, keepdim=True)
        tail = e.flip(1).cumsum(1).flip(1)  # tail[:, l] = Σ_{l' ≥ l}
        for l in range(self.l_max):
            frac = torch.where(keep, tail[:, l + 1] / torch.where(keep, total, 1), 0)
            if float(frac.max()) < tol:
                return l
        return self.l_max

    # -- state
    def _config(self) -> dict:
        return {"l_max": self.l_max, "resolution": self.resolution, "reduced": self.reduced,
                "parts": self.parts, "brdf": repr(self.brdf)}

    def get_extra_state(self) -> dict:
        return self._config()

    def set_extra_state(self, state: dict) -> None:
        mine = self._config()
        if state != mine:
            raise ValueError(f"state dict is for a texture {state}, this one is {mine}")

    def extra_repr(self) -> str:
        r = None if self.roughness_values is None else [round(float(v), 4)
                                                          for v in self.roughness_values]
        return (f"brdf={self.brdf!r}, l_max={self.l_max}, resolution={self.resolution}, "
                f"reduced={self.reduced}, roughness={r}, quadrature={self.quadrature}, "
                f"table={tuple(self.table.shape)} {self.table.dtype}")
