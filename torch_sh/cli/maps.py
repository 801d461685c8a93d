"""``torch-sh project`` (a map's SH coefficients and their preview) and ``torch-sh
irradiance`` (a map's irradiance, accurate or truncated SH)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import torch

from .. import _extras
from .._atomic import atomic_open, write_text
from ._common import (
    UserError,
    _auto_exposure,
    _check_memory,
    _check_order,
    _check_sh_memory,
    _first_line,
    _load_map,
    _note,
    _out_stem,
    _plan_outputs,
    _status,
)

_PREVIEW_ROWS = 256      # preview panels are at most this tall (cube faces: half)


def _strip(faces):
    """Cube faces ``(6, C, S, S)`` side by side: ``(C, S, 6S)``."""
    return torch.cat(list(faces.unbind(0)), -1)


def _preview(pixels, layout: str, coeffs, kind: str):
    """``original | reconstruction | signed error + colour bar`` of a projection, in the
    map's own layout at most :data:`_PREVIEW_ROWS` tall. The reconstruction is windowed by
    ``kind`` (``"auto"``: the weakest heat-kernel window that does not ring negative,
    :func:`torch_sh.window.dering_lambda` with ``family="gaussian"``; the Laplacian family
    keeps bands 0-2 only under a point-like light, whatever the order). Both pictures share
    one exposure (:func:`_robust_exposure` of the two); the error (reconstruction minus
    original, mean of the channels) is red where positive, blue where negative, full at
    ±its 99th percentile of magnitude (the bar's labels). Returns the sRGB display image
    ``(3, h, 3w + bar)`` in [0, 1] and a caption."""
    from ..io import tonemap
    from ..projection import angular_directions, render_angular, render_cubemap, render_latlong
    from ..window import dering_lambda, window, window_factors

    name = f"{kind} window"
    if kind == "none":
        cw, name = coeffs, "no window"
    elif kind == "auto":
        try:
            lam = float(dering_lambda(coeffs, target="radiance", family="gaussian"))
            L = math.isqrt(coeffs.shape[-1]) - 1
            kept = int((window_factors("gaussian", L, lam=lam) >= 0.5).sum()) - 1
            cw = window(coeffs, "gaussian", lam=lam)
            name = f"auto window: heat kernel lambda {lam:.3g}, bands <= {kept} kept >= 1/2"
        except ValueError as e:  # e.g. negative radiance: no window makes it non-negative
            cw, name = coeffs, f"no window ({_first_line(e)})"
    else:
        cw = window(coeffs, kind)
    pool = torch.nn.functional.adaptive_avg_pool2d
    S = pixels.shape[-2]
    inside = None
    if layout == "latlong":
        h = min(S, _PREVIEW_ROWS)
        orig = pixels if h == S else pool(pixels[None], (h, 2 * h))[0]

        def render(c):
            return render_latlong(c, h, 2 * h)
    elif layout == "angular":
        h = min(S, _PREVIEW_ROWS)
        orig = pixels if h == S else pool(pixels[None], (h, h))[0]
        inside = angular_directions(h)[1]

        def render(c):
            return render_angular(c, h)
    else:
        h = min(S, _PREVIEW_ROWS // 2)
        orig = _strip(pixels if h == S else pool(pixels, (h, h)))

        def render(c):
            return _strip(render_cubemap(c, h))
    if inside is None:
        inside = torch.ones(orig.shape[-2:], dtype=torch.bool)
    recon, plain = render(cw), render(coeffs)
    neg, neg_plain = (int(((r < 0).any(0) & inside).sum()) for r in (recon, plain))
    exposure = _robust_exposure(torch.cat([orig, recon], -1), torch.cat([inside, inside], -1))
    err = (recon - orig).mean(0)
    mag = err[inside].abs().double()
    r = float(mag.quantile(0.99)) if mag.numel() else 0.0
    r = r if r > 0 else max(float(mag.max()) if mag.numel() else 0.0, 1e-30)
    t = (err / r).clamp(-1, 1)
    signed = torch.stack([t.clamp(min=0), torch.zeros_like(t), (-t).clamp(min=0)])
    grey = torch.full((3, 1, 1), 0.25)       # the error panel outside a probe's disk
    panels = [tonemap(x.float(), exposure) for x in (orig, recon)] + [
        torch.where(inside, signed.float(), grey)]
    lo, hi = float(err[inside].min()), float(err[inside].max())
    caption = (f"original | reconstruction ({name}): {neg} of {int(inside.sum())} pixels "
               f"negative ({neg_plain} unwindowed); both at exposure {exposure:.3g} "
               f"(Reinhard) | signed error reconstruction - original, blue -{r:.3g} .. "
               f"red +{r:.3g} (99th percentile of |error|; range {lo:.3g} .. {hi:.3g})")
    return torch.cat(panels + [_colour_bar(h, r)], -1), caption


def _robust_exposure(img, inside) -> float:
    """Exposure putting the 90th percentile of the luminance (mean of the channels, where
    ``inside``) at 1, which Reinhard shows as mid-bright (0.74 sRGB): a few highlights (a
    sun) cannot darken it, nor a dark majority blow it out (the median's failing)."""
    lum = img.mean(0)[inside].double()
    lit = lum[lum > 0]
    p = float(lit.quantile(0.9)) if lit.numel() else 1.0
    return 1.0 / max(p, 1e-30)


def _colour_bar(h: int, r: float):
    """The error panel's key ``(3, h, w)``, sRGB: a ramp from red (+r, top) through black
    to blue (-r, bottom) and its labels (OpenCV's Hershey font; no plotting library in the
    CLI's dependencies)."""
    import numpy as np

    cv2 = _extras.require("cv2", "io", "write PNG files")
    scale = max(h / 640, 0.25)
    labels = [f"+{r:.3g}", "0", f"-{r:.3g}"]
    text_w = max(cv2.getTextSize(s, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0] for s in labels)
    ramp_w = max(h // 24, 2)
    w = ramp_w + 2 * max(h // 64, 1) + text_w + 2
    t = torch.linspace(1, -1, h)[:, None].expand(h, ramp_w)
    img = np.zeros((h, w, 3), np.uint8)                      # putText draws on 8 bits
    ramp = torch.stack([t.clamp(min=0), torch.zeros_like(t), (-t).clamp(min=0)], -1)
    img[:, :ramp_w] = (ramp * 255 + 0.5).to(torch.uint8).numpy()
    x0 = ramp_w + max(h // 64, 1)
    for s, y in zip(labels, (0.0, 0.5, 1.0)):
        th = cv2.getTextSize(s, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][1]
        yy = int(min(max(y * h + th / 2, th + 1), h - 2))
        cv2.putText(img, s, (x0, yy), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1,
                    cv2.LINE_AA)
    return torch.from_numpy(img).permute(2, 0, 1).float() / 255


def _srgb_to_linear(x):
    """sRGB display values [0, 1] → linear (the inverse of :func:`torch_sh.io.tonemap`'s
    transfer curve), so that ``write_png(..., method="clip")`` writes them unchanged."""
    return torch.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def cmd_project(args) -> int:
    from ..io import write_png
    from ..projection import project_envmap

    pixels, layout, path = _load_map(args.map, args.layout, args.frame)
    _check_order(args.l_max, layout, pixels.shape, path)
    if layout == "latlong":  # the projection's tables and the preview's
        rows = pixels.shape[-2] + min(pixels.shape[-2], _PREVIEW_ROWS)
        _check_sh_memory(args.l_max, rows, f"--l-max {args.l_max} on {path}")
    stem = _out_stem(args.out, path, "sh")
    files = [Path(f"{stem}.sh.{ext}") for ext in ("pt", "json", "png")]
    outputs = _plan_outputs(files, args.overwrite)
    pixels = pixels.double()
    _status(f"projecting {path} to l_max={args.l_max}", args.quiet)
    coeffs = project_envmap(pixels, layout, args.l_max)
    if args.window == "auto":
        _status("searching the preview's window (the weakest that does not ring negative)",
                args.quiet)
    preview, caption = _preview(pixels, layout, coeffs, args.window)
    with outputs:
        with atomic_open(files[0]) as f:
            torch.save({"coeffs": coeffs.float(), "l_max": args.l_max, "layout": layout,
                        "source": str(path)}, f)
        write_text(files[1], json.dumps(
            {"l_max": args.l_max, "source": str(path), "layout": layout,
             "convention": "real orthonormal SH, no Condon-Shortley phase, z up, "
                           "i = l(l+1)+m",
             "coeffs": [[round(v, 7) for v in ch] for ch in coeffs.tolist()]}, indent=1))
        write_png(files[2], _srgb_to_linear(preview), method="clip")
    print(f"{path}: {layout}, l_max={args.l_max}, L00 = "
          + ", ".join(f"{v:.4g}" for v in coeffs[:, 0].tolist())
          + f" -> {files[0]}, {files[1]}, {files[2]}")
    print(f"preview {files[2]}: {caption}")
    return 0


def _accurate_irradiance(pixels, layout: str, H: int):
    """The accurate irradiance ``(C, H, 2H)`` of a map on a lat-long grid:
    :meth:`torch_sh.Environment.irradiance` (exact clamped cosine to band 32, within 1 % of
    brute force on real maps)."""
    from ..environment import Environment
    from ..projection import latlong_directions

    d = latlong_directions(H, 2 * H, dtype=pixels.dtype).reshape(-1, 3)
    return Environment(pixels, layout).irradiance(d)[0].T.reshape(-1, H, 2 * H)


def _relative_error(E, ref) -> tuple[float, float]:
    """Solid-angle weighted mean and max of ``|E − ref| / ref`` over lat-long maps
    ``(C, H, 2H)`` (``ref`` floored at 1e-6 of its peak, where a map is black)."""
    from ..projection import latlong_solid_angles

    rel = (E - ref).abs() / ref.clamp_min(1e-6 * float(ref.max()))
    w = latlong_solid_angles(*ref.shape[-2:], dtype=ref.dtype)
    return float((rel * w).sum() / (w.sum() * rel.shape[0])), float(rel.max())


def cmd_irradiance(args) -> int:
    from ..convolution import irradiance
    from ..io import write_exr, write_png
    from ..projection import project_envmap, render_latlong

    if args.window is not None and args.l_max is None:
        raise UserError(f"--window {args.window} shapes the truncated SH of --l-max; the "
                        "default accurate map has no window (give --l-max 2 for R&H's 9 "
                        "terms)")
    pixels, layout, path = _load_map(args.map, args.layout, args.frame)
    if args.l_max is not None:
        _check_order(args.l_max, layout, pixels.shape, path)
    H = args.height
    _check_memory(4 * 8 * 3 * H * 2 * H, f"a {2 * H}x{H} irradiance map",
                  "use a smaller --height")
    stem = _out_stem(args.out, path, "irradiance")
    files = [Path(f"{stem}.irradiance.{ext}") for ext in ("exr", "png")]
    outputs = _plan_outputs(files, args.overwrite)
    accurate = _accurate_irradiance(pixels.double(), layout, H)
    if args.l_max is None:
        E, what = accurate, "accurate (exact clamped cosine to band 32)"
    else:  # R&H's truncated SH (l_max 2: their 9 terms), against the accurate map
        window = args.window or "nonnegative"
        coeffs = project_envmap(pixels.double(), layout, args.l_max)
        E = render_latlong(irradiance(coeffs, args.l_max, window=None if window == "exact"
                                      else window), H, 2 * H)
        mean, peak = _relative_error(E, accurate)
        what = (f"l_max {args.l_max} SH, {window} kernel: {100 * mean:.1f}% mean, "
                f"{100 * peak:.0f}% max off the accurate map")
        if window == "exact" and float(E.min()) < 0:
            frac = float((E < 0).any(0).double().mean())
            _note(f"the exact clamped-cosine irradiance goes negative: min "
                  f"{float(E.min()):.3g}, {100 * frac:.1f}% of the pixels (--window "
                  "nonnegative does not)")
    with outputs:
        write_exr(files[0], E.float(), envmap="latlong")
        write_png(files[1], (E / math.pi).float(), exposure=_auto_exposure(E))
    print(f"{path}: irradiance {2 * H}x{H}, {what} -> {files[0]}, {files[1]}")
    return 0
