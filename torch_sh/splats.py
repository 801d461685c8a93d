"""Gaussian-splat scenes (3DGS PLY files): read, write, and move them by a similarity.

**File layout** (graphdeco's 3DGS, also written by gsplat and most tools): element ``vertex``
with ``x y z`` (means), ``nx ny nz`` (normals, optional), ``f_dc_0..2`` and ``f_rest_0…``
(SH, channel-major: the ``K−1`` higher coefficients of R, then G, then B), ``opacity``
(pre-sigmoid), ``scale_0..2`` (log of the axis scales) and ``rot_0..3`` (a quaternion in
**(w, x, y, z)** order, *not* normalised: the rasteriser normalises it). Any other property,
element, comment and the format are kept: :func:`write_ply` writes every attribute a
transform did not change back bit for bit (plyfile regenerates the header, so type names get
their canonical spelling, e.g. ``float32`` → ``float``).

**Transform** ``x ↦ s·R·x + t`` (``R`` a rotation, ``s > 0`` uniform): means
``s R x + t``; quaternions ``q_R ⊗ q`` (Hamilton product through kornia, ``q_R`` with
``w ≥ 0``; the norm of ``q`` is kept), so that ``Σ' = R Σ Rᵀ`` for ``Σ = R_q S Sᵀ R_qᵀ``;
log-scales ``+ log s``; normals ``R n``; SH: the rasteriser evaluates the colour at the
world-space direction ``d`` from the camera centre to the mean, which the transform turns
into ``R d``, so every band is rotated by the real Wigner-D block of the same ``R``
(:func:`torch_sh.rotation.rotation_matrices`, sign-conjugated to the 3DGS Condon–Shortley
basis, see :func:`torch_sh.conventions.from_3dgs`): ``colour'(R d) = colour(d)``. The DC
term and opacities do not change. Everything is computed in float64 (by default) and
rounded once to the stored dtype.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import numbers
import re
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from . import _fused
from ._atomic import atomic_open
from ._checks import check_float_tensor, check_real
from ._extras import require
from .conventions import condon_shortley_sign, from_3dgs, gs_degree
from .rotation import nearest_rotation, rotation_matrices
from .rotation._conversions import _rotation_atol

__all__ = ["Splats", "read_ply", "write_ply", "transform", "transform_file", "CHUNK"]

#: Values per chunk of :func:`transform` (one role's rows × width; its float64 scratch is
#: 2 × 8 B per value ≈ 3 MB).
CHUNK = 3 << 16
#: Above this many Gaussians :func:`transform_file` shows a progress bar by default.
PROGRESS_MIN = 1_000_000

_GROUPS = {"means": ("x", "y", "z"), "normals": ("nx", "ny", "nz"),
           "features_dc": ("f_dc_0", "f_dc_1", "f_dc_2"), "opacities": ("opacity",),
           "log_scales": ("scale_0", "scale_1", "scale_2"),
           "quats": ("rot_0", "rot_1", "rot_2", "rot_3")}
_REQUIRED = ("means", "features_dc")
_REST = re.compile(r"f_rest_(\d+)$")
_ROT_ATOL = 1e-5


@dataclasses.dataclass
class Splats:
    """A Gaussian-splat scene: per-Gaussian tensors by role, plus the file they came from.

    ``N`` Gaussians, floating tensors; the names of the PLY fields in brackets.

    Attributes:
        means: ``(N, 3)`` [x y z].
        features_dc: ``(N, 3)`` [f_dc_0..2], 3DGS convention (colour = SH_C0·f_dc + 0.5 + …).
        features_rest: ``(N, 3·(K−1))`` [f_rest_0…], channel-major, ``K = (degree+1)²``;
            ``(N, 0)`` at degree 0. gsplat's ``shN`` ``(N, K−1, 3)`` is
            ``shN.transpose(1, 2).flatten(1)``.
        opacities: ``(N,)`` [opacity] or None.
        log_scales: ``(N, 3)`` [scale_0..2] or None.
        quats: ``(N, 4)`` [rot_0..3], (w, x, y, z), unnormalised, or None.
        normals: ``(N, 3)`` [nx ny nz] or None.
        ply: the ``plyfile.PlyData`` read (every other attribute and element), or None.

    :meth:`coeffs` gives the SH in torch_sh's convention (:func:`~torch_sh.conventions.from_3dgs`).

    Example: two Gaussians of degree 1 (9 = 3·(4 − 1) ``f_rest`` columns); with zero SH the
    colour is the rasteriser's ``0.5``, i.e. ``c_00 = 0.5/SH_C0 ≈ 1.7725``:
        >>> s = Splats(means=torch.zeros(2, 3), features_dc=torch.zeros(2, 3),
        ...            features_rest=torch.zeros(2, 9))
        >>> len(s), s.degree, s.coeffs().shape
        (2, 1, torch.Size([2, 3, 4]))
        >>> s.coeffs()[0, :, 0]
        tensor([1.7725, 1.7725, 1.7725])
    """

    means: Tensor
    features_dc: Tensor
    features_rest: Tensor
    opacities: Tensor | None = None
    log_scales: Tensor | None = None
    quats: Tensor | None = None
    normals: Tensor | None = None
    ply: object | None = dataclasses.field(default=None, repr=False)

    def __post_init__(self):
        N = None
        for role, width in (("means", 3), ("features_dc", 3), ("features_rest", None),
                            ("opacities", 0), ("log_scales", 3), ("quats", 4), ("normals", 3)):
            t = getattr(self, role)
            if t is None:
                if role in _REQUIRED or role == "features_rest":
                    raise TypeError(f"Splats.{role} is required")
                continue
            check_float_tensor(t, f"Splats.{role}")
            ok = t.ndim == 1 if width == 0 else (t.ndim == 2 and width in (None, t.shape[1]))
            if not ok:
                want = "(N,)" if width == 0 else f"(N, {width or '3·(K−1)'})"
                raise ValueError(f"Splats.{role} must have shape {want}, got {tuple(t.shape)}")
            N = t.shape[0] if N is None else N
            if t.shape[0] != N:
                raise ValueError(f"Splats.{role} has {t.shape[0]} rows, Splats.means has {N}")
        gs_degree(self.features_rest.shape[1], "Splats.features_rest")

    def __len__(self) -> int:
        return self.means.shape[0]

    def to(self, device=None, dtype: torch.dtype | None = None, *,
           non_blocking: bool = False) -> Splats:
        """These Gaussians with every tensor on ``device`` in ``dtype``, as
        :meth:`torch.Tensor.to` (``s.to(torch.float64)`` too); ``ply`` is shared. ``self``
        where nothing changes."""
        if isinstance(device, torch.dtype):
            device, dtype = None, device
        moved = {f.name: t.to(device, dtype, non_blocking=non_blocking)
                 for f in dataclasses.fields(self)
                 if isinstance(t := getattr(self, f.name), Tensor)}
        if all(t is getattr(self, k) for k, t in moved.items()):
            return self
        return dataclasses.replace(self, **moved)

    @property
    def degree(self) -> int:
        """SH degree ``d`` (``K = (d+1)²`` coefficients per channel)."""
        return gs_degree(self.features_rest.shape[1])

    def coeffs(self) -> Tensor:
        """``(N, 3, K)`` SH of the rendered colour in torch_sh's convention
        (``sh_eval(coeffs, d)`` = the rasteriser's colour before its clamp), in the wider
        dtype of ``features_dc`` and ``features_rest`` (a file may store them apart)."""
        dt = torch.promote_types(self.features_dc.dtype, self.features_rest.dtype)
        return from_3dgs(self.features_dc.to(dt), self.features_rest.to(dt))


# ----------------------------------------------------------------------------- file layout
def _layout(element) -> dict[str, tuple[str, ...]]:
    """Role → PLY property names of a vertex element; ValueError for a broken SH set."""
    names = [p.name for p in element.properties]
    have = set(names)
    layout = {}
    for role, fields in _GROUPS.items():
        present = [f for f in fields if f in have]
        if role in _REQUIRED and len(present) < len(fields):
            what = "SH fields" if role == "features_dc" else "means"
            raise ValueError(f"not a Gaussian-splat PLY: expected {what} {list(fields)} in element "
                             f"'vertex', missing {[f for f in fields if f not in have]} "
                             f"(properties: {names[:12]}{' …' if len(names) > 12 else ''})")
        if present and len(present) < len(fields):
            raise ValueError(f"incomplete {role} fields: {present} present, "
                             f"{[f for f in fields if f not in have]} missing")
        if present:
            layout[role] = fields
    idx = sorted(int(m.group(1)) for n in names if (m := _REST.match(n)))
    gs_degree(len(idx), "the number of f_rest_* properties")
    if idx != list(range(len(idx))):
        raise ValueError(f"f_rest_* properties must be numbered 0 … {len(idx) - 1}, got {idx}")
    layout["features_rest"] = tuple(f"f_rest_{i}" for i in idx)
    for role, fields in layout.items():
        bad = [f for f in fields if element.data.dtype[f].kind != "f"]
        if bad:
            raise ValueError(f"{role} properties must be floating point, got "
                             f"{[(f, str(element.data.dtype[f])) for f in bad]}")
    return layout


def _vertex(ply):
    try:
        return ply["vertex"]
    except KeyError:
        raise ValueError(f"not a Gaussian-splat PLY: no element 'vertex' (elements: "
                         f"{[e.name for e in ply.elements]})") from None


def _columns(data: np.ndarray, fields: tuple[str, ...]) -> np.ndarray:
    """``(n, k)`` array of the fields of a structured array in native byte order (a view
    where the fields are evenly spaced in ascending order with one dtype and aligned
    strides, else a copy)."""
    from numpy.lib.recfunctions import structured_to_unstructured

    if not fields:
        return np.empty((len(data), 0), np.float32)
    if data.dtype.hasobject:        # a list property in the records: no view of them exists
        cols = np.stack([data[f] for f in fields], 1)
    else:
        cols = structured_to_unstructured(data[list(fields)], copy=False)
    if not cols.dtype.isnative:
        return cols.astype(cols.dtype.newbyteorder("="))
    if any(st < 0 or st % cols.itemsize for st in cols.strides):  # descending order (z y x),
        return cols.copy()          # packed records (a uchar; ascontiguousarray would keep
    return cols                     # a single row's odd stride, which torch refuses)


def _batch_last(data: np.ndarray, fields: tuple[str, ...]) -> Tensor:
    """``(n, k)`` tensor of the fields, stored batch last (a transposed ``(k, n)`` buffer)."""
    dtype = np.result_type(*[data.dtype[f] for f in fields]) if fields else np.dtype(np.float32)
    buf = np.empty((len(fields), len(data)), dtype.newbyteorder("="))
    for j, f in enumerate(fields):
        buf[j] = data[f]
    return torch.from_numpy(buf).T


def _put(out: np.ndarray, fields: tuple[str, ...], values: np.ndarray) -> None:
    """Write ``(n, k)`` values into fields of a structured array (cast to each field's dtype)."""
    for j, f in enumerate(fields):
        out[f] = values[:, j]


def read_ply(path) -> Splats:
    """Read a 3DGS PLY into :class:`Splats` (tensors in the file's float dtype, CPU, stored
    batch last: each ``(N, k)`` tensor is a transposed ``(k, N)`` buffer, the layout
    :func:`transform` reads fastest).

    The file is memory-mapped where plyfile can (binary, no list properties in ``vertex``);
    ``Splats.ply`` keeps it for :func:`write_ply`. ValueError for a file without means or SH
    fields (``f_dc_0..2``), an ``f_rest`` count that is not ``3·((d+1)² − 1)``, or
    non-floating fields.

    Example: a file written by :func:`write_ply` (float32, the graphdeco layout) reads back
    bit for bit:
        >>> s = Splats(torch.randn(3, 3), torch.randn(3, 3), torch.randn(3, 9),
        ...            opacities=torch.zeros(3), log_scales=torch.zeros(3, 3),
        ...            quats=torch.tensor([1.0, 0.0, 0.0, 0.0]).repeat(3, 1))
        >>> _ = write_ply("scene.ply", s)
        >>> r = read_ply("scene.ply")
        >>> len(r), r.degree, r.means.dtype, bool(torch.equal(r.features_rest, s.features_rest))
        (3, 1, torch.float32, True)
    """
    ply = _read_file(Path(path), "r")
    v = _vertex(ply)
    layout = _layout(v)
    tensors = {role: _batch_last(v.data, fields) for role, fields in layout.items()}
    if "opacities" in tensors:
        tensors["opacities"] = tensors["opacities"][:, 0]
    return Splats(**tensors, ply=ply)


def _read_file(path: Path, mmap: str):
    """``plyfile.PlyData.read(path, mmap)``; a file plyfile cannot parse (its PlyParseError:
    a truncated table, no header) or numpy cannot lay out (a negative element count) is a
    ValueError naming the file."""
    plyfile = require("plyfile", "splats", "read PLY files")

    try:
        return plyfile.PlyData.read(str(path), mmap=mmap)
    except plyfile.PlyParseError as e:
        raise ValueError(f"{path}: not a readable PLY file ({str(e).splitlines()[0]})") from None
    except ValueError as e:
        why = str(e)
        with open(path, "rb") as f:
            header = f.read(1 << 16).split(b"end_header")[0]
        for w in (line.split() for line in header.splitlines()):
            if len(w) == 3 and w[0] == b"element" and w[2].startswith(b"-"):
                why = (f"element {w[1][:64].decode(errors='replace')!r} has the negative count "
                       f"{w[2][:24].decode(errors='replace')} in its header")
        raise ValueError(f"{path}: not a readable PLY file ({why})") from None


def _numpy(t: Tensor) -> np.ndarray:
    return t.detach().cpu().numpy()


def _graphdeco_ply(splats: Splats):
    """A fresh graphdeco PLY (binary little endian, float32) of ``splats``."""
    plyfile = require("plyfile", "splats", "write PLY files")
    PlyData, PlyElement = plyfile.PlyData, plyfile.PlyElement

    missing = [r for r in ("opacities", "log_scales", "quats") if getattr(splats, r) is None]
    if missing:
        raise ValueError(f"writing a PLY without a template (Splats.ply is None) needs "
                         f"{missing} (the graphdeco attribute set)")
    nrest = splats.features_rest.shape[1]
    fields = {**{r: _GROUPS[r] for r in ("means", "normals", "features_dc")},
              "features_rest": tuple(f"f_rest_{i}" for i in range(nrest)),
              **{r: _GROUPS[r] for r in ("opacities", "log_scales", "quats")}}
    data = np.zeros(len(splats), dtype=[(f, "<f4") for fs in fields.values() for f in fs])
    return PlyData([PlyElement.describe(data, "vertex")], text=False, byte_order="<")


def write_ply(path, splats: Splats) -> Path:
    """Write :class:`Splats` to a PLY file (atomically, :mod:`torch_sh._atomic`).

    With ``splats.ply`` (from :func:`read_ply`) the file's layout, dtypes, other properties and
    elements, comments and format are kept; each role tensor is written into its fields (a
    field whose tensor was not changed is written back bit for bit) and a role that is None
    keeps the file's values. Without it, the graphdeco layout is written (binary little
    endian, float32; ``nx ny nz`` zero where ``normals`` is None). Returns the path.

    Example: a fresh graphdeco file, then one written from it as a template with new
    opacities: the changed role is written, every other field is the template's:
        >>> s = Splats(torch.randn(2, 3), torch.randn(2, 3), torch.randn(2, 9),
        ...            opacities=torch.zeros(2), log_scales=torch.zeros(2, 3),
        ...            quats=torch.tensor([1.0, 0.0, 0.0, 0.0]).repeat(2, 1))
        >>> str(write_ply("a.ply", s))
        'a.ply'
        >>> r = read_ply("a.ply")
        >>> _ = write_ply("b.ply", dataclasses.replace(r, opacities=torch.ones(2)))
        >>> b = read_ply("b.ply")
        >>> b.opacities, bool(torch.equal(b.means, s.means))
        (tensor([1., 1.]), True)
    """
    PlyData = require("plyfile", "splats", "write PLY files").PlyData

    template = splats.ply if splats.ply is not None else _graphdeco_ply(splats)
    v = _vertex(template)
    layout = _layout(v)
    if len(v.data) != len(splats):
        raise ValueError(f"splats has {len(splats)} Gaussians but its PLY template has "
                         f"{len(v.data)}; set ply=None to write a fresh graphdeco file")
    out = np.empty(len(v.data), dtype=v.data.dtype)
    out[...] = v.data
    for role in ("means", "normals", "features_dc", "features_rest", "opacities", "log_scales",
                 "quats"):
        t = getattr(splats, role)
        if t is None:
            continue
        if role not in layout:
            raise ValueError(f"Splats.{role} is set but the PLY template has no "
                             f"{list(_GROUPS[role])} properties")
        if role == "features_rest" and t.shape[1] != len(layout[role]):
            raise ValueError(f"Splats.features_rest has {t.shape[1]} columns, the PLY template "
                             f"{len(layout[role])} f_rest_* properties")
        _put(out, layout[role], _numpy(t if t.ndim == 2 else t[:, None]))
    el = copy.copy(v)
    el.data = out
    ply = PlyData([el if e is v else e for e in template.elements], text=template.text,
                  byte_order=template.byte_order, comments=template.comments,
                  obj_info=template.obj_info)
    return _atomic_write(Path(path), ply)


def _atomic_write(path: Path, ply) -> Path:
    with atomic_open(path, "wb") as f:  # mode 0o666 less the umask, as any write makes
        ply.write(f)
    return path


# ----------------------------------------------------------------------------- similarity
class _Map:
    """One role's affine map ``x ↦ M x + b`` on rows of ``groups × k`` values (each group of
    ``k`` mapped alike), ``M`` block diagonal (``blocks``: ``(start, (r, r))`` float64 blocks
    covering ``0 … k−1`` in order), ``b`` a ``(k,)`` float64 shift or None. Arithmetic in the
    compute dtype, one rounding to the input's dtype.

    Without autograd, :meth:`apply` takes the fused kernel (``csrc/splats.cpp``: each row read
    once, float64 in registers, one rounding, any strides, in place allowed) for CPU
    float32/float64 data in float64, else :meth:`chunked`, which works batch last, as
    ``(k, groups, n)`` views: each block is one ``(r, r) @ (r, groups·n)`` product, the shape
    BLAS does well on, on a chunk copied (and cast) into contiguous scratch; a one-group map
    already in the compute dtype reads the input and writes the output directly.
    """

    def __init__(self, k: int, blocks, shift: Tensor | None = None, groups: int = 1):
        self.k, self.blocks, self.shift, self.groups = k, blocks, shift, groups
        self._packed = None

    def dense(self, device, dtype=torch.float64) -> Tensor:
        M = torch.zeros(self.k, self.k, dtype=dtype, device=device)
        for i, B in self.blocks:
            M[i:i + B.shape[0], i:i + B.shape[0]] = B
        return M

    def __call__(self, x: Tensor, cdt=torch.float64) -> Tensor:
        """Differentiable whole-tensor form: ``(n, groups·k) → (n, groups·k)``."""
        y = x.to(cdt).reshape(len(x), self.groups, self.k) @ self.dense(x.device, cdt).T
        if self.shift is not None:
            y = y + self.shift.to(x.device, cdt)
        return y.reshape(x.shape).to(x.dtype)

    def apply(self, x: Tensor, out: Tensor, chunk: int, label: str, offset: int = 0,
              cdt=torch.float64) -> None:
        """``out[:] = self(x)`` without autograd (``out`` may be ``x``); ValueError naming the
        first non-finite result (after rounding), counted in its chunk of ``chunk`` rows as
        :meth:`chunked` does. In place, a non-finite result raises :class:`_Overwritten`
        instead (the input is gone: the caller redoes the work eagerly for the message)."""
        bad = self.fused(x, out) if cdt == torch.float64 else None
        if bad is None:
            return self.chunked(x, out, chunk, label, offset, cdt)
        if bad >= 0:
            if out.data_ptr() == x.data_ptr():
                raise _Overwritten(label)
            i0 = bad // chunk * chunk      # the kernel stops early: rows after it are unwritten,
            xc, oc = x[i0:i0 + chunk], out[i0:i0 + chunk]     # so the chunk is redone eagerly
            self.chunked(xc, oc, chunk, label, offset + i0, cdt)   # for the message (raises)
            _report_nonfinite(label, xc, oc, offset + i0)

    def fused(self, x: Tensor, out: Tensor) -> int | None:
        """``out[:] = self(x)`` by the fused kernel: the first row with a non-finite result,
        or −1; None (nothing done) where the kernel does not serve ``x``."""
        if not (x.ndim == 2 and out.dtype == x.dtype and out.device == x.device
                and _fused.usable(x, "splats")):
            return None
        if self._packed is None:
            shift = None if self.shift is None else self.shift.to("cpu", torch.float64)
            self._packed = (self.dense("cpu").contiguous(),
                            None if shift is None else shift.contiguous(),
                            [B.shape[0] for _, B in self.blocks])
        M, shift, sizes = self._packed
        return _fused.splats_affine(x, M, shift, sizes, self.groups, out)

    def chunked(self, x: Tensor, out: Tensor, chunk: int, label: str, offset: int = 0,
                cdt=torch.float64) -> None:
        """``out[:] = self(x)`` chunk by chunk (no autograd; ``out`` may be ``x``); ValueError
        for non-finite results (after rounding to ``out``'s dtype)."""
        g, k, dev = self.groups, self.k, x.device
        blocks = [(i, B.to(dev, cdt)) for i, B in self.blocks]
        shift = None if self.shift is None else self.shift.to(dev, cdt)[:, None]
        direct = (g == 1 and x.dtype == cdt == out.dtype
                  and x.untyped_storage().data_ptr() != out.untyped_storage().data_ptr())
        xs = x.T.view(g, k, len(x)).transpose(0, 1)                 # (k, g, N) views
        os_ = out.T.view(g, k, len(x)).transpose(0, 1)
        for i0 in range(0, len(x), chunk):
            n = min(chunk, len(x) - i0)
            xc, oc = xs[..., i0:i0 + n], os_[..., i0:i0 + n]
            if direct:
                src, dst = xc, oc
            else:
                if i0 == 0 or n != chunk:
                    A = torch.empty(k, g, n, dtype=cdt, device=dev)
                    B = torch.empty_like(A)
                A.copy_(xc)
                src, dst = A, B
            for i, M in blocks:
                r = len(M)
                a, b = src[i:i + r].reshape(r, -1), dst[i:i + r].view(r, -1)
                if shift is None:
                    torch.mm(M, a, out=b)
                else:                                   # M a + b, b broadcast over the chunk
                    torch.addmm(shift[i:i + r], M, a, out=b)
            res = dst if out.dtype == cdt else dst.to(out.dtype)   # what will be stored
            if not bool(torch.isfinite(res.sum())) and not bool(torch.isfinite(res).all()):
                _report_nonfinite(label, x[i0:i0 + n], res.permute(2, 1, 0), offset + i0)
            if not direct:
                oc.copy_(res)


class _Overwritten(Exception):
    """An in-place fused map met a non-finite result (its input is overwritten)."""


class _Similarity:
    """``x ↦ s R x + t`` as one :class:`_Map` per role (``R`` projected onto SO(3))."""

    def __init__(self, R=None, t=None, scale=None):
        self.R = self.q = self.t = self.s = None
        self._sh: dict[int, _Map] = {}
        self._maps: dict[int, dict[str, _Map]] = {}
        if R is not None:
            R = torch.as_tensor(R)
            check_float_tensor(R, "R")
            if R.shape != (3, 3):
                raise ValueError(f"R must be one rotation matrix of shape (3, 3), got "
                                 f"{tuple(R.shape)}")
            tol = _rotation_atol(_ROT_ATOL, R.dtype)   # a float16 R: its rounding, ~8e-4
            R = R.to(torch.float64)
            with torch.no_grad():
                err = (R.T @ R - torch.eye(3, dtype=R.dtype, device=R.device)).abs().max()
                det = torch.linalg.det(R)
            if not (err <= tol and det > 0):
                raise ValueError(f"R must be a rotation matrix (max |RᵀR − I| <= {tol:g}"
                                 f", det R = +1), got max |RᵀR − I| = {err.item():.3g}, det R = "
                                 f"{det.item():.3g}")
            from kornia.geometry.conversions import rotation_matrix_to_quaternion
            from kornia.geometry.quaternion import Quaternion

            self.R = nearest_rotation(R)
            q = rotation_matrix_to_quaternion(self.R)
            q = torch.where(q[:1] < 0, -q, q)
            # q_R ⊗ q is linear in q: its matrix, column i = q_R ⊗ e_i (kornia's product)
            E = torch.eye(4, dtype=q.dtype, device=q.device)
            self.q = (Quaternion(q) * Quaternion(E)).data.T
        if t is not None:
            t = torch.as_tensor(t)
            check_float_tensor(t, "t")
            if t.shape != (3,):
                raise ValueError(f"t must have shape (3,), got {tuple(t.shape)}")
            if not bool(torch.isfinite(t).all()):
                raise ValueError(f"t must be finite, got {t.tolist()}")
            self.t = t.to(torch.float64, copy=True)   # kept: the caller's t may change later
        if scale is not None:
            self.s = check_real(scale, "scale", low=0.0, low_open=True)

    def maps(self, n_rest: int) -> dict[str, _Map]:
        """Role → map, for the roles this transform changes (built once per ``n_rest``)."""
        if n_rest not in self._maps:
            self._maps[n_rest] = self._build_maps(n_rest)
        return self._maps[n_rest]

    def _build_maps(self, n_rest: int) -> dict[str, _Map]:
        out = {}
        eye = torch.eye(3, dtype=torch.float64)
        if self.R is not None or self.t is not None or self.s is not None:
            M = (self.R if self.R is not None else eye) * (self.s or 1.0)
            out["means"] = _Map(3, [(0, M)], self.t)
        if self.s is not None:
            out["log_scales"] = _Map(3, [(0, eye)], torch.full((3,), math.log(self.s),
                                                             dtype=torch.float64))
        if self.R is not None:
            out["quats"] = _Map(4, [(0, self.q)])
            out["normals"] = _Map(3, [(0, self.R)])
            if n_rest:
                out["features_rest"] = self.sh_map(n_rest)
        return out

    def sh_map(self, n_rest: int) -> _Map:
        """The map of ``f_rest`` (``(n, 3·(K−1))``, channel-major): per band the real Wigner-D
        block ``D_l(R)`` conjugated by the CS sign ``(−1)^m`` of the 3DGS basis."""
        L = gs_degree(n_rest)
        if L not in self._sh:
            D = rotation_matrices(self.R, L)
            blocks = []
            for l in range(1, L + 1):
                sign = condon_shortley_sign(l, D[l].dtype, D[l].device)[l * l:]
                blocks.append((l * l - 1, sign[:, None] * D[l] * sign))
            self._sh[L] = _Map((L + 1) ** 2 - 1, blocks, groups=3)
        return self._sh[L]


#: Recent similarities by the exact bits of their arguments (their D blocks, quaternion
#: matrix and packed kernel tables take a few ms to build: once per (R, t, scale), not per
#: call); never for tensors that require grad (their graph must be fresh)
_RECENT: dict = {}


def _similarity(R, t, scale) -> _Similarity:
    """:class:`_Similarity` of the arguments, reused for tensors and numbers seen recently."""
    key = []
    for a in (R, t, scale):
        if isinstance(a, Tensor):
            if a.requires_grad:
                return _Similarity(R, t, scale)
            bits = a.detach().cpu().contiguous().flatten().view(torch.uint8).numpy().tobytes()
            key.append((a.dtype, a.device, tuple(a.shape), bits))
        elif a is None or type(a) in (float, int):
            key.append((type(a), a))
        else:                                 # lists, arrays, …: built afresh
            return _Similarity(R, t, scale)
    key = tuple(key)
    op = _RECENT.get(key)
    if op is None:
        op = _Similarity(R, t, scale)
        if len(_RECENT) >= 8:
            _RECENT.pop(next(iter(_RECENT)))
        _RECENT[key] = op
    return op


def _check_chunk(chunk) -> int:
    """``chunk`` (Gaussians per chunk) as a positive int, else TypeError/ValueError."""
    if isinstance(chunk, bool) or not isinstance(chunk, numbers.Integral):
        raise TypeError(f"chunk must be a positive int (Gaussians per chunk), got "
                        f"{type(chunk).__name__} {chunk!r}")
    if chunk < 1:
        raise ValueError(f"chunk must be a positive int (Gaussians per chunk), got {chunk}")
    return int(chunk)


def _report_nonfinite(label: str, x: Tensor, y: Tensor, offset: int = 0) -> None:
    """Raise a ValueError naming the first non-finite input (or output) of a role."""
    bad_in = ~torch.isfinite(x.reshape(len(x), -1)).all(1)
    bad = bad_in if bool(bad_in.any()) else ~torch.isfinite(y.reshape(len(y), -1)).all(1)
    rows = torch.nonzero(bad)[:, 0]
    what = "NaN/inf values" if bool(bad_in.any()) else "values that overflow when transformed"
    raise ValueError(f"{label} has {what} in {rows.numel()} Gaussian(s) of this batch, "
                     f"first at index {offset + int(rows[0])}: {x[rows[0]].tolist()}; "
                     f"fix or drop them before transforming")


def transform(splats: Splats, R=None, t=None, scale=None, *, chunk: int | None = None,
              compute_dtype: torch.dtype | None = None) -> Splats:
    """Move a splat scene by ``x ↦ scale·R·x + t``: a new :class:`Splats`.

    Args:
        splats: the scene (any float dtype and device; ``ply`` is carried over).
        R: ``(3, 3)`` rotation (checked: ``max|RᵀR − I| ≤ 1e-5``, ``det R > 0``; then projected
            onto SO(3) in float64 and used for means, quaternions, normals and SH alike).
        t: ``(3,)`` translation. scale: uniform scale ``> 0``.

    Changes means (``s R x + t``), log-scales (``+ log s``), quaternions (``q_R ⊗ q``, norm
    kept), normals (``R n``) and every SH band (``colour'(R d) = colour(d)``, see the module
    docstring); a role an argument does not change is the same tensor object, and the DC
    term and opacities never change. Arithmetic in ``compute_dtype`` (default float64),
    rounded once to each tensor's dtype: a round trip ``R`` then ``Rᵀ`` of float32 data
    comes back within 1 ulp of each vector's norm (2 ulp is the test's bound);
    ``torch.float32`` (eager only: slower than the fused kernel) is within ≈ 3 ulp. Without
    autograd, CPU float32/float64 roles in float64 go through the fused kernel
    (``csrc/splats.cpp``: each value read once, float64 in registers, one rounding; float32
    results bit-identical to the eager path's), else the eager path runs in chunks of
    :data:`CHUNK` values per role (``chunk``: Gaussians per chunk instead; on the fused path
    it only sets the batch an error message counts in); either way the memory is the outputs
    plus at most a few MB of scratch. With a tensor that requires grad it is one
    differentiable pass. The set-up of a new ``(R, t, scale)`` (a few ms) is reused when the
    same values come again. ValueError for non-finite results (naming the first Gaussian; a
    float32 overflow included) or a non-rotation ``R``.

    Example: a quarter turn about ``+z`` and a lift by 2 move the mean ``(1, 0, 0)`` to
    ``(0, 1, 2)``; the colour seen along ``R d`` afterwards is the colour along ``d`` before:
        >>> from torch_sh import sh_eval
        >>> R = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
        >>> s = Splats(torch.tensor([[1.0, 0.0, 0.0]]), torch.randn(1, 3), torch.randn(1, 24))
        >>> u = transform(s, R, t=torch.tensor([0.0, 0.0, 2.0]))
        >>> u.means
        tensor([[0., 1., 2.]])
        >>> d = torch.tensor([[0.6, 0.0, 0.8]])
        >>> bool(torch.allclose(sh_eval(u.coeffs(), d @ R.T), sh_eval(s.coeffs(), d), atol=1e-6))
        True
    """
    if not isinstance(splats, Splats):
        raise TypeError(f"splats must be a Splats (see read_ply), got {type(splats).__name__}")
    cdt = torch.float64 if compute_dtype is None else compute_dtype
    if not (isinstance(cdt, torch.dtype) and cdt.is_floating_point):
        raise TypeError(f"compute_dtype must be a floating torch.dtype or None, got "
                        f"{compute_dtype!r}")
    chunk = None if chunk is None else _check_chunk(chunk)
    op = _similarity(R, t, scale)
    changes = {}
    for role, m in op.maps(splats.features_rest.shape[1]).items():
        x = getattr(splats, role)
        if x is None:
            continue
        rows = chunk if chunk is not None else max(1, CHUNK // (m.groups * m.k))
        label = f"Splats.{role}"
        params = [B for _, B in m.blocks] + ([] if m.shift is None else [m.shift])
        if torch.is_grad_enabled() and any(p.requires_grad for p in [x, *params]):
            y = m(x, cdt)
            if not bool(torch.isfinite(y).all()):
                _report_nonfinite(label, x.detach(), y.detach())
        else:
            y = torch.empty_like(x)
            with torch.no_grad():
                m.apply(x, y, rows, label, cdt=cdt)
        changes[role] = y
    return dataclasses.replace(splats, **changes)


def transform_file(src, dst, R=None, t=None, scale=None, overwrite: bool = False,
                   progress: bool | None = None, *, chunk: int = 1 << 13) -> Path:
    """Read the PLY ``src``, :func:`transform` it chunk by chunk, write ``dst``; return ``dst``.

    The vertex table is read once and transformed in place, ``chunk`` Gaussians at a time
    (memory ≈ the file's size plus one chunk's scratch; the fused kernel as in
    :func:`transform`, redone eagerly for the message if a result is not finite). Every
    chunk is validated (means, SH, opacities, scales, quaternions, normals finite before
    and after) before anything is written; then ``dst`` is written atomically (a temporary
    file beside it, then ``os.replace``), so a failure never leaves a partial file. An existing
    ``dst`` is refused (FileExistsError) unless ``overwrite``; ``dst`` may be ``src`` then.
    ``progress``: a tqdm bar on stderr (None: for files of ≥ 10⁶ Gaussians).

    Example: scaling a file by 2 doubles the means and adds ``log 2 ≈ 0.6931`` to the
    log-scales:
        >>> s = Splats(torch.tensor([[1.0, 2.0, 3.0]]), torch.zeros(1, 3), torch.zeros(1, 9),
        ...            opacities=torch.zeros(1), log_scales=torch.zeros(1, 3),
        ...            quats=torch.tensor([[1.0, 0.0, 0.0, 0.0]]))
        >>> _ = write_ply("in.ply", s)
        >>> out = read_ply(transform_file("in.ply", "out.ply", scale=2.0))
        >>> out.means, out.log_scales
        (tensor([[2., 4., 6.]]), tensor([[0.6931, 0.6931, 0.6931]]))
    """
    chunk = _check_chunk(chunk)
    src, dst = Path(src), Path(dst)
    if src.is_dir():
        raise IsADirectoryError(f"{src}: a folder, expected a PLY file")
    if not src.is_file():
        raise FileNotFoundError(f"{src}: no such file")
    if dst.is_dir():
        raise IsADirectoryError(f"{dst}: a folder; transform_file writes one PLY file (give "
                                "its path)")
    if dst.exists() and not overwrite:
        raise FileExistsError(f"{dst} exists; pass overwrite=True to replace it")
    if not dst.parent.is_dir():
        raise FileNotFoundError(f"{dst.parent}: no such folder for the output")
    op = _similarity(R, t, scale)
    try:
        ply = _transform_table(src, op, chunk, progress, fused=True)
    except _Overwritten:         # a non-finite result in place: redo it eagerly, which
        ply = _transform_table(src, op, chunk, progress, fused=False)   # names it
    return _atomic_write(dst, ply)


def _transform_table(src: Path, op: _Similarity, chunk: int, progress, fused: bool):
    """The PlyData of ``src`` with its vertex table transformed in place, chunk by chunk
    (``fused``: the fused kernel where it serves, else the eager :meth:`_Map.chunked`)."""
    tqdm = require("tqdm", "cli", "show progress bars").tqdm

    ply = _read_file(src, "c")                        # private pages: src is never written
    v = _vertex(ply)
    layout = _layout(v)
    N, data = len(v.data), v.data
    if not data.flags.writeable:
        data = v.data = data.copy()
    maps = op.maps(len(layout["features_rest"]))
    show = N >= PROGRESS_MIN if progress is None else bool(progress)
    with tqdm(total=N, unit="Gaussian", unit_scale=True, desc=f"transform {src.name}",
              disable=not show) as bar, torch.no_grad():
        for i0 in range(0, N, chunk):
            block = data[i0:i0 + chunk]
            for role, fields in layout.items():
                if not fields:
                    continue
                cols = _columns(block, fields)
                x = torch.from_numpy(cols)
                label = f"{src.name}: {role} ({fields[0]} … {fields[-1]})"
                if role in maps:
                    if fused:                                       # in place, one chunk
                        maps[role].apply(x, x, len(x), label, i0)
                    else:
                        maps[role].chunked(x, x, len(x), label, i0)
                    if not np.shares_memory(cols, block):
                        _put(block, fields, cols)
                elif not bool(torch.isfinite(x.sum())) and not bool(torch.isfinite(x).all()):
                    _report_nonfinite(label, x, x, i0)
            bar.update(len(block))
    return ply
