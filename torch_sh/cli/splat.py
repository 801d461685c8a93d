"""``torch-sh splat-transform``: a Gaussian-splat PLY moved by a rotation, translation and
scale (:func:`torch_sh.splats.transform_file`)."""

from __future__ import annotations

import time
from pathlib import Path

import torch

from ._common import (
    UserError,
    _first_line,
    _plan_outputs,
)


def cmd_splat_transform(args) -> int:
    """Move a Gaussian-splat PLY by ``x ↦ scale·R·x + t`` (:func:`torch_sh.splats.transform_file`:
    means, quaternions, log-scales, normals and SH bands; every other field bit for bit)."""
    try:
        import plyfile
    except ImportError:
        raise UserError("needs plyfile: pip install 'torch_sh[splats]'") from None
    from ..rotation import rotation_from_axis_angle, rotation_from_quaternion
    from ..splats import transform_file

    src, out = Path(args.ply), Path(args.out)
    if src.is_dir():
        raise UserError(f"{src}: a folder; splat-transform reads one PLY file (give its path)")
    if not src.is_file():
        raise UserError(f"{src}: no such file")
    R = None
    if args.rotate_axis_angle is not None:
        R = rotation_from_axis_angle(torch.tensor(args.rotate_axis_angle, dtype=torch.float64))
    elif args.rotate_quaternion is not None:
        q = torch.tensor(args.rotate_quaternion, dtype=torch.float64)
        if not (torch.isfinite(q).all() and q.norm() > 1e-12):
            raise UserError(f"--rotate-quaternion must be a finite non-zero (w, x, y, z), got "
                            f"{args.rotate_quaternion}")
        R = rotation_from_quaternion(q)
    t = None if args.translate is None else torch.tensor(args.translate, dtype=torch.float64)
    if t is not None and not torch.isfinite(t).all():
        raise UserError(f"--translate must be finite, got {args.translate}")
    if R is None and t is None and args.scale is None:
        raise UserError("nothing to do: give --rotate-axis-angle, --rotate-quaternion, "
                        "--translate or --scale")
    plan = _plan_outputs([out], args.overwrite)
    t0 = time.perf_counter()
    with plan:
        try:
            transform_file(src, out, R, t, args.scale, overwrite=True,
                           progress=False if args.quiet else None)
        except plyfile.PlyParseError as e:
            raise UserError(f"{src}: not a readable PLY file ({_first_line(e)})") from None
    n = plyfile.PlyData.read(str(out), mmap="r")["vertex"].count
    if not args.quiet:
        print(f"{src}: {n} Gaussians moved -> {out} ({time.perf_counter() - t0:.1f} s)")
    return 0
