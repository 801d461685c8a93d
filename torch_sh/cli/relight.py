"""``torch-sh relight``: G-buffers under environment maps, through
:func:`torch_sh.jobs.relight_dataset` (the options, the BRDFs, the validation of each
G-buffer, the summary)."""

from __future__ import annotations

import sys
import warnings

import torch

from ._common import (
    UserError,
    _channel_names,
    _first_line,
    _gbuffer_reading,
    _load_map,
    _parse_brdf,
    _parse_materials,
    _progress,
    _rank0,
)


def _relight_inputs(args) -> tuple[list, list, list | None]:
    """(G-buffer paths, map texts, jobs or None: every G-buffer under every map) from the
    positional G-buffers and ``--envmap`` (files, folders, globs) or a ``--manifest``."""
    from .jobs import GBUFFER_SUFFIXES, MAP_SUFFIXES, expand_inputs, read_job_list

    try:
        gbuffers = expand_inputs(args.gbuffer, GBUFFER_SUFFIXES, "G-buffer")
        if args.manifest is not None:
            if args.envmap:
                raise UserError("give either --envmap (every G-buffer under every map) or "
                                "--manifest (a job list), not both")
            return read_job_list(args.manifest, gbuffers)
        if not args.envmap:
            raise UserError("give the maps (--envmap MAP...) or a --manifest job list")
        if not gbuffers:
            raise UserError("give the G-buffers (files, folders or quoted globs) or a "
                            "--manifest job list")
        return gbuffers, expand_inputs(args.envmap, MAP_SUFFIXES, "map"), None
    except (ValueError, OSError) as e:
        raise UserError(_first_line(e)) from None


def cmd_relight(args) -> int:
    """Relight through :func:`torch_sh.jobs.relight_dataset` (sharded under ``torchrun``,
    resumable, ``OUT/manifest.json``). Exit 0, or 1 where some jobs failed (listed on
    stderr and in the manifest); 2 for a user mistake or when every job failed."""
    from .jobs import relight_dataset

    brdf = _parse_brdf(args.brdf)
    materials = _parse_materials(args.material)
    if materials and brdf is not None:
        raise UserError("give either --brdf (one BRDF for every glossy pixel) or --material "
                        "ID=BRDF (per material id), not both")
    channels, camera = _gbuffer_reading(args)
    brdf = materials or brdf
    flag = "--material" if materials else "--brdf"
    # ggx:R fixes the roughness (a G-buffer's roughness channel is ignored for it); ggx
    # alone reads the channel per pixel
    specs = {int(t.partition("=")[0]): t.partition("=")[2] for t in args.material or []} \
        if materials else {None: args.brdf or ""}
    fixed = [k for k, t in specs.items() if t.startswith("ggx:")]
    per_pixel = [k for k, t in specs.items() if t == "ggx"]

    warned: set = set()

    def validate(path, gb):
        if brdf is not None and (gb.specular is None or gb.view is None):
            spec, view = (_channel_names(channels, f) for f in ("specular", "view"))
            raise ValueError(f"{path}: {flag} needs specular ({spec}) and view ({view}, or "
                             f"depth and --camera) channels")
        if materials and gb.material is None:
            raise ValueError(f"{path}: --material needs a material id channel "
                             f"({_channel_names(channels, 'material')})")
        if materials:  # an id no pixel has: its BRDF renders nothing, say so
            ids, counts = torch.unique(gb.material if gb.mask is None else
                                       gb.material[gb.mask], return_counts=True)
            there = dict(zip(ids.tolist(), counts.tolist()))
            absent = [k for k in materials if k not in there]
            if absent and path not in warned:  # once per file (it is validated twice)
                warned.add(path)
                warnings.warn(f"{path}: --material {', '.join(map(str, absent))} matches no "
                              f"pixel (ids there: " + (", ".join(
                                  f"{k}: {n} px" for k, n in there.items()) or "none")
                              + "; pixels of ids without a --material render diffuse only)",
                              stacklevel=1)
        if per_pixel and gb.roughness is None:
            raise ValueError(f"{path}: {flag} ggx (no roughness given) reads the roughness "
                             f"channel ({_channel_names(channels, 'roughness')}), which it "
                             f"lacks; give ggx:ROUGHNESS")

    gbuffers, maps, jobs = _relight_inputs(args)
    params = {"brdf": args.brdf, "material": sorted(args.material or []),
              "tolerance": args.tolerance, "l_max": args.l_max, "channels": channels,
              "layout": args.layout, "frame": args.frame, "exposure": args.exposure,
              "camera": None if camera is None else
              [camera.K.tolist(), camera.cam_to_world.tolist(), camera.depth]}
    s = relight_dataset(
        gbuffers, maps, args.out, brdf=brdf, l_max=args.l_max, tolerance=args.tolerance,
        jobs=jobs, load_map=lambda text: _load_map(text, args.layout, args.frame),
        validate=validate,
        channels=channels, camera=camera, parameters=params, workers=args.workers,
        batch_size=args.batch_size, maps_per_pass=args.maps_per_pass,
        overwrite=args.overwrite, png=not args.no_png, device=args.device,
        progress=lambda total: _progress(None, "relight", args.quiet, total=total),
        fixed_roughness=fixed, exposure=args.exposure)
    if not _rank0():
        return s.exit_code
    for f in s.failed:
        where = "" if f["map"] is None else f" under {f['map']}"
        print(f"torch-sh relight: failed{where}: {f['error']}", file=sys.stderr)
    folders = s.maps[0] if len(s.maps) == 1 else "{" + ",".join(s.maps) + "}"
    kinds = "EXR" if args.no_png else "EXR + PNG"
    procs = f" on {s.world_size} processes" if s.world_size > 1 else ""
    more = (f"; {s.skipped} already complete" if s.skipped else "") + (
        f"; {len(s.failed)} job(s) failed (see {s.manifest})" if s.failed else "")
    print(f"relight: wrote {s.written} render(s) ({kinds}) of {s.items} G-buffer item(s) x "
          f"{len(s.maps)} map(s) to {s.out}/{folders}/ in {s.seconds:.2f} s{procs} "
          f"({1e3 * s.seconds / max(s.written, 1):.0f} ms per render){more}")
    return s.exit_code
