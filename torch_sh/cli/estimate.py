"""``torch-sh estimate``: lighting fitted to images of known G-buffers, through
:func:`torch_sh.jobs.estimate_lighting` (diffuse SH) or
:func:`torch_sh.jobs.estimate_environment` (an environment map, with ``--brdf``)."""

from __future__ import annotations

import sys

from ._common import (
    UserError,
    _check_memory,
    _first_line,
    _gbuffer_reading,
    _parse_brdf,
    _parse_materials,
    _progress,
    _rank0,
)


def cmd_estimate(args) -> int:
    """Fit lighting to linear images of known G-buffers: SH by diffuse least squares
    (:func:`torch_sh.jobs.estimate_lighting`) or, with ``--brdf`` / ``--material``, an
    environment map through the shader (:func:`torch_sh.jobs.estimate_environment`)."""
    from .jobs import (
        GBUFFER_SUFFIXES,
        check_stem,
        estimate_environment,
        estimate_lighting,
        expand_images,
        expand_inputs,
        pair_gbuffers,
    )

    try:
        check_stem(args.name, "--name")
    except ValueError as e:
        raise UserError(_first_line(e)) from None
    K = (args.l_max + 1) ** 2  # float64 normal equations (3, K, K): sums, a pair's, lstsq's
    _check_memory(4 * 3 * 8 * K * K, f"--l-max {args.l_max} (normal equations of {K} "
                  f"coefficients per channel)", "use a smaller --l-max (2 to 8 suit diffuse "
                  "images)")
    channels, camera = _gbuffer_reading(args)
    materials = _parse_materials(args.material)
    brdf = materials or _parse_brdf(args.brdf)
    size = _envmap_size(args.envmap_size)
    try:
        images = expand_images(args.image)
        gbuffers = expand_inputs(args.gbuffer, GBUFFER_SUFFIXES, "G-buffer")
        pair_gbuffers(images, gbuffers)
    except ValueError as e:
        raise UserError(_first_line(e)) from None
    out = args.out
    if brdf is None:
        s = estimate_lighting(images, gbuffers, out, l_max=args.l_max, shared=args.shared,
                              kernel=args.kernel, channels=channels, camera=camera,
                              workers=args.workers, overwrite=args.overwrite, name=args.name,
                              progress=lambda total: _progress(None, "estimate", args.quiet,
                                                               total=total))
    else:
        # ggx:R fixes the roughness (a roughness channel is ignored for it), as in relight
        specs = {int(t.partition("=")[0]): t.partition("=")[2] for t in args.material} \
            if materials else {None: args.brdf}
        fixed = [k for k, t in specs.items() if t.startswith("ggx:")]
        try:
            s = estimate_environment(images, gbuffers, out, brdf=brdf, size=size,
                                     shared=args.shared, l_max=args.l_max, channels=channels,
                                     camera=camera, overwrite=args.overwrite, name=args.name,
                                     progress=not args.quiet, fixed_roughness=fixed,
                                     fit_options={"steps": args.steps})
        except ValueError as e:
            raise UserError(_first_line(e)) from None
    if not _rank0():
        return s.exit_code
    for f in s.failed:
        print(f"torch-sh estimate: failed: {f['error']}", file=sys.stderr)
    for w in s.warnings:
        print(f"torch-sh estimate: warning: {w}", file=sys.stderr)
    more = f"; {len(s.failed)} image(s) failed" if s.failed else ""
    if brdf is None:
        what = f"one shared lighting ({args.name}.sh.pt)" if args.shared else \
            f"{len(s.fits)} lighting(s) (NAME.sh.pt)"
        print(f"estimate: fitted {what} at l_max={args.l_max} ({args.kernel} kernel) from "
              f"{s.images - len(s.failed)} image(s) -> {s.out}/ in {s.seconds:.2f} s{more}")
        return s.exit_code
    H, W = size
    for stem, r in s.reports.items():
        print(f"estimate: {stem}.env.exr: {H}x{W} map, {r['directions']}/{H * W} texels "
              f"constrained by the images (the rest from the prior), residual "
              f"{100 * r['residual']:.1f}%, {r['pixels']} pixels, {r['seconds']:.1f} s")
    print(f"estimate: fitted {len(s.fits)} environment map(s) (NAME.env.exr, NAME.sh.pt) "
          f"from {s.images - len(s.failed)} image(s) -> {s.out}/ in {s.seconds:.2f} s{more}")
    return s.exit_code


def _envmap_size(text: str) -> tuple:
    """``--envmap-size HxW`` → ``(H, W)``, ``W = 2H``, ``8 <= H <= 1024``."""
    h, sep, w = str(text).lower().partition("x")
    try:
        H, W = int(h), int(w)
    except ValueError:
        H = W = None
    if not sep or H is None or W != 2 * H or not 8 <= H <= 1024:
        raise UserError(f"--envmap-size must be HxW with W = 2H and 8 <= H <= 1024 (a lat-long "
                        f"map), e.g. 32x64, got {text!r}")
    return H, W
