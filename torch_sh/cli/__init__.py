"""The ``torch-sh`` command line (also ``python -m torch_sh``).

Subcommands: ``demo`` (built-in sky and scene, no files needed), ``project MAP``,
``irradiance MAP``, ``relight GBUFFER... --envmap MAP...`` (dataset scale: folders,
globs, ``--manifest`` job lists, ``--workers``, resumable, ``torchrun``; :mod:`torch_sh.jobs`),
``estimate IMAGE... --gbuffer G...``, ``bench``, ``splat-transform PLY`` (Gaussian-splat
scenes, :mod:`torch_sh.splats`).

Contract (tested in ``tests/test_cli.py``):

* A user mistake (bad option value, missing or unreadable file, an order the map cannot
  hold or memory cannot fit, an unsafe output) ends with one line on stderr and exit
  code 2, never a traceback; unexpected exceptions keep theirs.
* A map is ``PATH`` or ``PATH:LAYOUT`` (LAYOUT one of latlong, angular, cube; any other
  ``:`` is part of the path); ``--layout`` is the default for maps without a suffix. A
  square map without a layout is read as an angular light probe, with a note.
* Outputs: every input and output is checked before the first folder or byte is written
  (:func:`_plan_outputs`). ``--out`` ending in ``/`` or naming an existing folder is a
  folder; missing parents are created; existing files are kept unless ``--overwrite``.
  A run that fails anyway removes the files and folders it created.

New subcommands reuse :func:`_load_map`, :func:`_out_stem`, :func:`_plan_outputs` (then
``with plan:`` around the writes), :func:`_int_arg`, :func:`_check_order`,
:func:`_check_memory`, :func:`_progress` and :class:`UserError`.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pickle
import re
import subprocess
import sys
import time
import warnings
from pathlib import Path

import torch

from .. import _extras
from .. import build as _build
from .._atomic import atomic_open, write_text
from ..frames import MAP_FRAMES

__all__ = ["main"]

LAYOUTS = ("latlong", "angular", "cube")
FRAME_CHOICES = ("auto",) + MAP_FRAMES
_PREVIEW_ROWS = 256      # preview panels are at most this tall (cube faces: half)
_PIXEL_BYTES = 1024      # generous per-pixel memory of the demo's shading (~300 B measured)


class UserError(Exception):
    """A mistake in the command's input: reported as one line, exit code 2."""


# ----------------------------------------------------------------------------- messages
def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


_notes: list[str] = []  # notes wait until the inputs are validated: a failure is one line


def _note(message: str) -> None:
    """A one-line note on stderr, shown once the run's checks passed (dropped on failure)."""
    _notes.append(f"torch-sh: note: {message}")


def _flush_notes() -> None:
    for line in _notes:
        _line(line)
    _notes.clear()


def _line(text: str) -> None:
    """One line on stderr through ``tqdm.write`` (above a running progress bar, which is
    redrawn below it, instead of the two overwriting each other); plain print without tqdm."""
    try:
        tqdm = _extras.require("tqdm", "cli", "show progress bars").tqdm
    except ImportError:
        print(text, file=sys.stderr, flush=True)
    else:
        tqdm.write(text, file=sys.stderr)
        sys.stderr.flush()


def _status(message: str, quiet: bool = False) -> None:
    """A status line as a long phase starts (planning, a window search), unless ``quiet``."""
    if not quiet:
        _line(f"torch-sh: {message}")


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """Library warnings as one line on stderr (instead of file:line and source)."""
    _line(f"torch-sh: warning: {_first_line(Warning(message))}")


def _size(nbytes: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if nbytes < 1024 or unit == "TiB":
            return f"{nbytes:.0f} {unit}" if unit == "B" else f"{nbytes:.4g} {unit}" \
                if nbytes >= 1e4 else f"{nbytes:.1f} {unit}"
        nbytes /= 1024
    return ""


def _progress(items, desc: str, quiet: bool, total: int | None = None):
    """A tqdm bar on stderr (off with ``--quiet``, and where stderr is not a terminal)."""
    tqdm = _extras.require("tqdm", "cli", "show progress bars").tqdm

    return tqdm(items, desc=desc, total=total, unit="item", disable=True if quiet else None,
                file=sys.stderr)


# ----------------------------------------------------------------------------- options
def _int_arg(lo: int, hi: int | None = None):
    """argparse ``type`` for an int in ``[lo, hi]``: anything else is a usage error."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < lo or (hi is not None and value > hi):
            bound = f">= {lo}" if hi is None else f"in [{lo}, {hi}]"
            raise argparse.ArgumentTypeError(f"must be an integer {bound}, got {value}")
        return value
    return parse


def _device(text: str) -> str:
    """argparse ``type`` for a device the jobs can shade on (:func:`torch_sh.jobs.check_device`)."""
    from .jobs import check_device

    try:
        check_device(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(_first_line(e)) from None
    return text


def _fraction(text: str) -> float:
    """argparse ``type`` for a float in (0, 1)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0 < value < 1:
        raise argparse.ArgumentTypeError(f"must be in (0, 1), got {value:g}")
    return value


# ----------------------------------------------------------------------------- resources
def _available_memory() -> int:
    """Bytes of memory available now: psutil's ``virtual_memory().available`` (Linux
    MemAvailable; macOS and Windows too, where the /proc/meminfo parser it replaces found
    nothing)."""
    psutil = _extras.require("psutil", "cli", "check a job's memory before it starts")
    return psutil.virtual_memory().available


def _check_memory(nbytes: int, what: str, way_out: str) -> None:
    """Refuse a job whose estimated memory exceeds 80 % of what is available."""
    avail = _available_memory()
    if nbytes > 0.8 * avail:
        raise UserError(f"{what} needs about {_size(nbytes)} of memory, {_size(avail)} is "
                        f"available; {way_out}")


def _check_sh_memory(l_max: int, rows: int, what: str, more: str = "") -> None:
    """Refuse an order whose float64 lat-long SH tables of ``rows`` rows do not fit: the
    basis and Legendre tables ``(rows, (l_max+1)²)`` and temporaries, ``3 × 8 × K × rows``
    bytes (measured: about 2x the two tables). The message names the largest order that fits."""
    avail = _available_memory()
    fit = math.isqrt(int(0.8 * avail) // (24 * rows)) - 1
    way = (f"use a smaller --l-max ({fit} or less fits){more}" if fit >= 0
           else f"not even --l-max 0 fits{more}")
    _check_memory(24 * (l_max + 1) ** 2 * rows, what, way)


def _order_limits(layout: str, shape) -> tuple[int, int]:
    """(resolved, aliased) SH orders of a map: with ``n`` pixels per π of polar angle
    (lat-long H rows; angular S/2; cube 2S), it resolves about ``l < n/2`` and every
    ``l >= n`` is beyond its Nyquist limit."""
    S = int(shape[-2])
    n = {"latlong": S, "angular": S // 2, "cube": 2 * S}[layout]
    return n // 2, n


def _check_order(l_max: int, layout: str, shape, what: str, flag: str = "--l-max",
                 more: str = "a larger map") -> None:
    """Refuse ``l_max`` beyond the map's Nyquist limit; note when beyond what it resolves."""
    res, nyq = _order_limits(layout, shape)
    desc = f"{what} ({shape[-1]}x{shape[-2]} {layout})"
    if l_max >= nyq:
        fix = f"use {flag} {res - 1} or less, or {more}" if res >= 1 else f"use {more}"
        raise UserError(f"{flag} {l_max} is beyond what {desc} can hold: it resolves l < "
                        f"{res} and aliases every l >= {nyq}; {fix}")
    if l_max >= res:
        _note(f"{flag} {l_max}: {desc} resolves about l < {res}; the bands above are "
              f"mostly aliasing")


# ----------------------------------------------------------------------------- maps
def _split_layout(text: str) -> tuple[str, str | None]:
    """``PATH:LAYOUT`` → (PATH, LAYOUT); a text without a layout suffix (or naming an
    existing file) → (text, None). Only the layout names count as suffixes, so
    ``C:\\maps\\a.hdr`` stays a path."""
    head, sep, tail = text.rpartition(":")
    if sep and tail in LAYOUTS and not Path(text).is_file():
        return head, tail
    return text, None


def _rephrase(message: str, where: str | None) -> str:
    """A library message in the CLI's words: ``--layout X`` / ``MAP:X``, not ``layout=``."""
    message = re.sub(r"pass layout=.*$", f"give it as MAP:LAYOUT or with --layout "
                     f"({', '.join(LAYOUTS)})", message)
    message = re.sub(r"pass allow_nonfinite=True to read them anyway$", "a map must be finite "
                     "everywhere: repair or clamp those pixels", message)
    return re.sub(r"layout=('?)(\w+)\1", where if where else r"layout \2", message)


def _load_map(text: str, default_layout: str | None, frame: str = "auto"):
    """Load ``PATH[:LAYOUT]`` → (pixels float32 in the library's frame, layout, path),
    the map taken to be in ``frame`` (:mod:`torch_sh.frames`; ``"auto"``: the file's own,
    else Blender's for lat-long maps, Debevec's for probes, with a note). Square maps
    without a layout are angular probes (with a note); errors are UserErrors in CLI words."""
    from ..frames import FRAME_ATTRIBUTE, file_header, resolve_frame, to_library
    from ..io import load_envmap

    path, layout = _split_layout(text)
    given = layout or default_layout
    where = None if given is None else f"layout {given} (from " + (
        f"{path}:{layout})" if layout else f"--layout {given})")
    try:
        env = load_envmap(path, given)
    except FileNotFoundError as e:
        hint = ""
        if ":" in text and not Path(path).exists() and re.fullmatch(r"\w+", text.rsplit(":", 1)[1]):
            hint = f" (a layout suffix is one of {', '.join(LAYOUTS)})"
        raise UserError(f"{_first_line(e)}{hint}") from None
    except ValueError as e:
        if given is not None:
            raise UserError(_rephrase(_first_line(e), where)) from None
        try:  # a square map is the one case the file cannot tell: an angular probe
            env = load_envmap(path, "angular")
        except (ValueError, OSError):
            raise UserError(_rephrase(_first_line(e), None)) from None
        _note(f"{path}: a square map, read as an angular light probe (write "
              f"{path}:angular or --layout angular to say so)")
    header = file_header(path)
    used = resolve_frame(frame, env.layout, header)
    try:
        pixels = to_library(env.pixels, env.layout, used)
    except ValueError as e:
        raise UserError(f"{path}: --frame {used}: {_first_line(e)}") from None
    named = header is not None and FRAME_ATTRIBUTE in header
    if frame == "auto" and not named and used != "torch_sh":
        line = ("lat-long maps that name no frame are read as Blender shows them (--frame "
                "blender, Poly Haven's maps)" if used == "blender" else
                "angular probes that name no frame are read as Debevec's, y up (--frame "
                "debevec)") + "; --frame torch_sh reads them as stored"
        if f"torch-sh: note: {line}" not in _notes:
            _note(line)
    return pixels, env.layout, path


# ----------------------------------------------------------------------------- outputs
class _Outputs:
    """Output files checked by :func:`_plan_outputs`. ``with plan:`` creates the missing
    folders and, if the block raises an Exception, removes the files and folders this run
    created (files that existed before are never removed; Ctrl-C keeps what was written)."""

    def __init__(self, files: list[Path], folders: list[Path]):
        self.files, self.folders = files, folders
        self._new = [f for f in files if not f.exists()]
        self._made: list[Path] = []

    def __enter__(self) -> _Outputs:
        try:
            for d in self.folders:
                d.mkdir()
                self._made.append(d)
        except BaseException:
            self._undo()
            raise
        return self

    def __exit__(self, kind, exc, tb) -> bool:
        if kind is not None and issubclass(kind, Exception):
            self._undo()
        return False

    def _undo(self) -> None:
        for f in self._new:
            try:
                f.unlink()
            except OSError:
                pass
        for d in reversed(self._made):
            try:
                d.rmdir()
            except OSError:
                pass


def _plan_outputs(paths, overwrite: bool) -> _Outputs:
    """Check every planned output before anything is written: no two on one file (case
    folded, for case-insensitive file systems), none on a folder, none over an existing
    file without ``overwrite``, and each in a folder that exists and is writable or can
    be created (its nearest existing ancestor is a writable folder). Returns the plan;
    nothing is created until ``with plan:``."""
    files = [Path(p) for p in paths]
    seen: dict[str, Path] = {}
    for f in files:
        key = os.path.normcase(os.path.abspath(f)).casefold()
        if key in seen:
            raise UserError(f"two outputs would both be written to {f} ({seen[key]} and {f})")
        seen[key] = f
    folders: list[Path] = []
    checked: set[Path] = set()
    for f in files:
        if f.is_dir():
            raise UserError(f"{f}: a folder is in the way of this output file; remove it or "
                            f"choose another --out")
        if (f.exists() or f.is_symlink()) and not overwrite:
            raise UserError(f"{f} exists; pass --overwrite to replace it")
        d, missing = f.parent, []
        while d not in checked and not d.exists() and d != d.parent:
            missing.append(d)
            d = d.parent
        if d not in checked:
            if not d.is_dir():
                raise UserError(f"{d}: not a folder, so {f} cannot be written")
            if not os.access(d, os.W_OK | os.X_OK):
                raise UserError(f"{d}: not writable, so {f} cannot be written")
            checked.add(d)
        for m in reversed(missing):
            if m not in checked:
                folders.append(m)
                checked.add(m)
    _flush_notes()
    return _Outputs(files, folders)


def _out_stem(out: str | None, source: str, kind: str) -> Path:
    """The stem a one-input command's outputs extend (``STEM.KIND.pt``, ...): beside the
    input by default; inside ``--out`` when it ends in ``/`` or is an existing folder
    (then with the input's stem); else ``--out`` itself, less an output's extension
    (``--out x.pt`` or ``x.sh.pt``: stem ``x``, not ``x.pt.sh.pt``)."""
    src = Path(source)
    if out is None:
        return src.with_suffix("")
    if out.endswith(("/", os.sep)) or Path(out).is_dir():
        return Path(out) / src.stem
    stem = Path(out)
    if stem.suffix.lower() in (".pt", ".json", ".png", ".exr"):
        stem = stem.with_suffix("")
        if stem.suffix == f".{kind}":
            stem = stem.with_suffix("")
    return stem


# ----------------------------------------------------------------------------- helpers
def _timed(fn, repeats: int = 3):
    """(result, median ms) of ``fn()`` over ``repeats`` runs."""
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return out, sorted(times)[len(times) // 2]


def _auto_exposure(img) -> float:
    """Exposure putting the median of the lit pixels at about 0.18 (mid grey)."""
    lum = img.mean(0)
    lit = lum[lum > 0]
    return 0.18 / max(float(lit.median()) if lit.numel() else 1.0, 1e-8)


# ----------------------------------------------------------------------------- demo
_DEMO_FILES = ("sky.exr", "sky.png", "irradiance.exr", "irradiance.png", "relit.exr",
               "relit.png", "gbuffer.exr", "camera.json")
#: The demo G-buffer's passes as Blender names them (--channels blender reads them).
_BLENDER_PASSES = {"normal": "Normal.X Normal.Y Normal.Z", "albedo": "DiffCol.R DiffCol.G "
                   "DiffCol.B", "specular": "GlossCol.R GlossCol.G GlossCol.B",
                   "material": "IndexMA.X", "roughness": "Roughness.X", "depth": "Depth.Z"}


def _write_blender_gbuffer(path, scene: dict, camera: dict) -> None:
    """A scene's G-buffer as a Blender (Cycles) multilayer EXR: view layer ``ViewLayer``,
    the passes of :data:`_BLENDER_PASSES` (z-depth along the camera's axis, 1e10 where
    nothing is hit, as Cycles writes it), so that ``--channels blender --camera`` reads it
    back."""
    from ..io import write_exr

    fwd = torch.tensor(camera["cam_to_world"], dtype=torch.float64)[:3, 2]
    eye = torch.tensor(camera["cam_to_world"], dtype=torch.float64)[:3, 3]
    depth = torch.einsum("bchw,c->bhw", scene["position"].double() - eye[:, None, None], fwd)
    fields = {**scene, "depth": torch.where(scene["mask"][:, 0], depth, 1e10)[:, None]}
    planes, names = [], []
    for field, passes in _BLENDER_PASSES.items():
        planes.append(fields[field][0].float())
        names += [f"ViewLayer.{n}" for n in passes.split()]
    write_exr(path, torch.cat(planes), names)


def cmd_demo(args) -> int:
    from .. import sh_basis
    from ..brdf import GGX, Phong
    from ..convolution import irradiance
    from ..io import write_exr, write_png
    from ..projection import project_latlong, render_latlong
    from ..scenes import procedural_sky, random_bandlimited, sphere_camera, sphere_scene
    from ..shading import DeferredShader, GBuffer

    H = args.env_height
    _check_order(args.l_max, "latlong", (3, H, 2 * H), "the procedural sky",
                 more="a larger --env-height")
    _check_sh_memory(args.l_max, H, f"--l-max {args.l_max} on a {2 * H}x{H} sky",
                     " or a smaller --env-height")
    _check_memory(args.width * args.height * _PIXEL_BYTES,
                  f"a {args.width}x{args.height} scene", "use a smaller --width/--height")
    out = Path(args.out)
    outputs = _plan_outputs([out / n for n in _DEMO_FILES], args.overwrite)
    torch.manual_seed(0)

    print("1. Real SH (no Condon-Shortley phase, z up) at a few directions:")
    dirs = torch.tensor([[0.0, 0, 1], [1, 0, 0], [0, 1, 0], [1, 1, 1]], dtype=torch.float64)
    Y = sh_basis(dirs, 2)
    names = ["Y00", "Y1-1", "Y10", "Y11", "Y2-2", "Y2-1", "Y20", "Y21", "Y22"]
    print("   dir        " + " ".join(f"{n:>7}" for n in names))
    for d, row in zip(dirs.tolist(), Y.tolist()):
        print(f"   {str([round(v) for v in d]):10} " + " ".join(f"{v:7.4f}" for v in row))

    print("\n2. Projection round trip of a band-limited environment (l_max = 8):")
    c = random_bandlimited(8)
    for h in (32, 64, 128):
        back = project_latlong(render_latlong(c, h, 2 * h), 8)
        print(f"   {h:4d}x{2 * h:<4d} lat-long: max |c - P(R(c))| = {(back - c).abs().max():.2e}")

    # a sun ~4° wide at 3e3 × the sky: HDR, yet resolvable by l ≈ 8–12 highlights
    sky = procedural_sky(H, 2 * H, torch.float64, sun_intensity=3e3, sun_sharpness=400.0)
    print(f"\n3. Procedural HDR sky {H}x{2 * H}: sky ~{sky[:, : H // 3].median():.2f}, "
          f"sun peak {sky.max():.0f}")
    coeffs, t_proj = _timed(lambda: project_latlong(sky, args.l_max))
    print(f"   projected to l_max={args.l_max} in {t_proj:.1f} ms")
    E = _accurate_irradiance(sky, "latlong", H)  # what irradiance.exr/.png hold
    E_exact = render_latlong(irradiance(coeffs, 2), H, 2 * H)
    E_9 = render_latlong(irradiance(coeffs, 2, window="nonnegative"), H, 2 * H)
    print(f"   irradiance min/max: accurate {E.min():.3g}/{E.max():.3g}; R&H's 9 terms: "
          f"exact kernel {E_exact.min():.3g}/{E_exact.max():.3g} (the sun's negative ring), "
          f"nonnegative {E_9.min():.3g}/{E_9.max():.3g}, "
          f"{100 * _relative_error(E_9, E)[0]:.0f}% mean off the accurate map")

    scene = sphere_scene(args.height, args.width, torch.float32)
    camera = sphere_camera(args.height, args.width)
    gb = GBuffer(normal=scene["normal"], albedo=scene["albedo"], mask=scene["mask"],
                 specular=scene["specular"], view=scene["view"],
                 material=scene["material"])
    # plastic: a normalised Phong lobe; brushed metal: GGX with F0 = the specular colour.
    # The lighting is the map itself (an Environment): the planner picks per material SH,
    # split-sum or importance samples of a prefiltered chain to meet the tolerance.
    from ..environment import Environment

    env = Environment(sky.float())
    shader = DeferredShader(brdf={2: Phong(30.0), 3: GGX(0.5)})
    _status("planning the deferred shading (BRDF textures, prefiltered chains: seconds)")
    plan, t_plan = _timed(lambda: shader.plan(gb, env), repeats=1)
    print(f"\n4. Deferred shading plan (BRDF textures, prefiltered chains and probes of "
          f"every method in {t_plan:.0f} ms):")
    print("   " + str(plan).replace("\n", "\n   "))
    img, t_shade = _timed(lambda: shader(gb, env, plan=plan))
    diffuse_only = DeferredShader(window="nonnegative")
    gb_d = GBuffer(normal=gb.normal, albedo=gb.albedo, mask=gb.mask)
    light = coeffs[None, :, :9].float()
    _, t_diffuse = _timed(lambda: diffuse_only(gb_d, light))
    print(f"   relight {args.width}x{args.height}: diffuse + specular {t_shade:.1f} ms, "
          f"diffuse only {t_diffuse:.1f} ms; work done: {shader.stats}")
    print(f"   output min {float(img.min()):.3g} (never negative), max {float(img.max()):.3g}")
    with outputs:  # everything computed: only now is anything written
        write_exr(out / "sky.exr", sky.float(), envmap="latlong")
        write_png(out / "sky.png", sky.float(), exposure=0.8)
        write_exr(out / "irradiance.exr", E.float(), envmap="latlong")
        write_png(out / "irradiance.png", (E / math.pi).float(), exposure=0.8)
        write_exr(out / "relit.exr", img[0])
        write_png(out / "relit.png", img[0], exposure=_auto_exposure(img[0]))
        _write_blender_gbuffer(out / "gbuffer.exr", scene, camera)
        write_text(out / "camera.json", json.dumps(camera, indent=1))
    print(f"\nWrote {', '.join(_DEMO_FILES)} to {out}/")
    print(f"Relight its G-buffer (Blender pass names) yourself: torch-sh relight "
          f"{out}/gbuffer.exr --channels blender --camera {out}/camera.json --envmap "
          f"{out}/sky.exr --material 2=phong:30 --material 3=ggx:0.5")
    return 0


# ----------------------------------------------------------------------------- project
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


# ----------------------------------------------------------------------------- irradiance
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


# ----------------------------------------------------------------------------- relight
def _parse_brdf(text: str | None, flag: str = "--brdf"):
    """``phong:EXPONENT``, ``blinn:EXPONENT``, ``ggx:ROUGHNESS`` or ``ggx`` (roughness per
    pixel from the G-buffer's channel) → a BRDF (None: diffuse)."""
    if text is None:
        return None
    from ..brdf import GGX, BlinnPhong, Phong

    kinds = {"phong": Phong, "blinn": BlinnPhong, "ggx": GGX}
    name, _, value = text.partition(":")
    if text == "ggx":
        return GGX(0.5)  # its roughness is the channel's, per pixel (validate: required)
    if name not in kinds or not value:
        raise UserError(f"{flag} must be one of {[k + ':VALUE' for k in kinds] + ['ggx']}, "
                        f"got {text!r}")
    try:
        return kinds[name](float(value))
    except ValueError as e:
        raise UserError(f"{flag} {text}: {_first_line(e)}") from None


def _parse_materials(items: list[str] | None) -> dict:
    """``--material ID=BRDF`` entries → ``{id: BRDF}``."""
    table = {}
    for text in items or []:
        key, sep, spec = text.partition("=")
        try:
            mid = int(key)
        except ValueError:
            mid = None
        if not sep or mid is None or not 0 <= mid < 2 ** 63:  # ids are int64
            raise UserError(f"--material must be ID=BRDF with an integer ID in [0, 2**63 - 1]"
                            f", e.g. 2=ggx:0.3, got {text[:80]!r}")
        if mid in table:
            raise UserError(f"--material {mid} is given twice")
        table[mid] = _parse_brdf(spec, f"--material {mid}")
    return table


def _channel_names(channels: str, field: str) -> str:
    """The EXR channel names ``channels`` (a preset or mapping) reads ``field`` from, e.g.
    ``GlossCol.R/G/B`` (Blender, any view layer) or ``specular.R/G/B``."""
    from ..data import _spec

    def short(alt):  # N.x/N.y/N.z -> N.x/y/z
        head = alt[0].rpartition(".")[0]
        same = head and all(c.rpartition(".")[0] == head for c in alt)
        return "/".join([alt[0]] + [c.rpartition(".")[2] if same else c for c in alt[1:]])

    alts = _spec(channels).fields.get(field)
    return " or ".join(short(a) for a in alts) if alts else "none in these --channels"


def _gbuffer_reading(args) -> tuple[str, object]:
    """``--channels`` (joined; checked now, not in a worker) and ``--camera`` of a command
    that reads G-buffers."""
    from ..data import _spec, read_camera

    channels = " ".join(args.channels or ["torch_sh"])
    try:
        _spec(channels)
    except (ValueError, TypeError) as e:
        raise UserError(f"--channels: {_first_line(e)}") from None
    camera = None
    if args.camera is not None:
        try:
            camera = read_camera(args.camera)
        except (ValueError, TypeError, OSError) as e:
            raise UserError(f"--camera {args.camera}: {_first_line(e)}") from None
    return channels, camera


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


def _rank0() -> bool:
    return int(os.environ.get("RANK", "0")) == 0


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


# ----------------------------------------------------------------------------- estimate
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


# ----------------------------------------------------------------------------- bench
_BENCH_TIMES = "times.json"  # results/times.json: each script's last wall seconds per mode
#: scripts of benchmarks/ that are tools, not benchmarks: the report page's builder and the
#: wheel check (it needs --build or --wheel, and builds a wheel in a fresh venv)
_BENCH_TOOLS = ("report", "wheel_check")


def _bench_times(*files: Path) -> dict:
    """``{"quick": {stem: s}, "full": {stem: s}}`` merged from ``files`` (later ones win;
    unreadable ones skipped)."""
    times: dict = {"quick": {}, "full": {}}
    for f in files:
        try:
            data = json.loads(f.read_text())
            for mode in times:
                times[mode].update({k: float(v) for k, v in data.get(mode, {}).items()
                                    if isinstance(v, (int, float))})
        except (OSError, ValueError, AttributeError, TypeError):
            continue
    return times


def _bench_estimate(stems: list, times: dict, quick: bool) -> str:
    """The line announcing a run: how long its scripts took when last timed (``times``:
    :func:`_bench_times`)."""
    known = times["quick" if quick else "full"]
    timed = [s for s in stems if s in known]
    total = sum(known[s] for s in timed)
    head = f"bench: {len(stems)} script(s), {'--quick' if quick else 'full'}"
    if not timed:
        q = sum(times["quick"].get(s, 0) for s in stems)
        return f"{head}; none timed before in this mode, so no estimate" + (
            f" (--quick took about {q / 60:.0f} min; a full run is longer)"
            if not quick and q else "")
    rest = [s for s in stems if s not in known]
    return (f"{head}; about {total / 60:.0f} min ({total:.0f} s) by their last timed runs"
            + (f", plus {len(rest)} never timed ({', '.join(rest)})" if rest else ""))


def cmd_bench(args) -> int:
    """Run the benchmark scripts: ``OUT/REPORT.md`` (what they printed), ``OUT/results/``
    (each script's printed text ``STEM.txt`` and, written by the script itself through
    ``$TORCH_SH_BENCH_JSON``, its JSON ``STEM.json`` and the files it refers to) and,
    with ``--report``, the page ``OUT/index.html`` built from them (``benchmarks/report.py``).
    REPORT.md and the page are rewritten as each script ends (a stopped run keeps what
    finished); each script's wall time goes to ``OUT/results/times.json``, and the next
    run's estimate reads it (else the checkout's ``benchmarks/results/times.json``)."""
    root = Path(args.dir) if args.dir else Path(__file__).resolve().parents[2] / "benchmarks"
    if not root.is_dir():
        raise UserError(f"benchmarks folder not found at {root} (run from a source checkout)")
    scripts = sorted(p for p in root.glob("*.py") if not p.name.startswith("_")
                     and p.stem not in _BENCH_TOOLS)
    if args.only:
        scripts = [p for p in scripts if p.stem in args.only]
    if not scripts:
        raise UserError(f"no benchmark scripts to run in {root} (--only {args.only})")
    out = Path(args.out)
    report, results, page = out / "REPORT.md", out / "results", out / "index.html"
    per_script = [(results / f"{p.stem}.txt", results / f"{p.stem}.json") for p in scripts]
    outputs = _plan_outputs([report, *(f for pair in per_script for f in pair)]
                            + ([page] if args.report else []), args.overwrite)
    mode = "quick" if args.quick else "full"
    times = _bench_times(root / "results" / _BENCH_TIMES, results / _BENCH_TIMES)
    print(_bench_estimate([p.stem for p in scripts], times, args.quick), flush=True)
    builder = None
    if args.report:  # the page's builder is a tool of the checkout: benchmarks/report.py
        import importlib.util

        spec = importlib.util.spec_from_file_location("_torch_sh_report", Path(
            __file__).resolve().parents[2] / "benchmarks" / "report.py")
        builder = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(builder)
    env = {**os.environ, "TORCH_SH_BENCH_JSON": str(results.resolve())}
    sections, failed, t0 = [], [], time.perf_counter()
    with outputs:
        results.mkdir(exist_ok=True)
        with _progress(list(zip(scripts, per_script)), "bench", args.quiet) as bar:
            for i, (p, (text, js)) in enumerate(bar):
                args.interrupted = (f"interrupted; {i} of {len(scripts)} script(s) finished, "
                                    f"kept in {report} and {results}/")
                js.unlink(missing_ok=True)  # a stale JSON would pass for this run's
                cmd = [sys.executable, str(p)] + (["--quick"] if args.quick else [])
                bar.write(f"== {p.name}", file=sys.stdout)
                t1 = time.perf_counter()
                r = subprocess.run(cmd, cwd=root, capture_output=True, text=True, env=env)
                bar.write(r.stdout[-4000:], file=sys.stdout)
                if r.returncode != 0:
                    failed.append(p.name)
                    bar.write(r.stderr[-2000:], file=sys.stderr)
                text.write_text(r.stdout + ("" if r.returncode == 0 else
                                            f"\n[exit code {r.returncode}]\n{r.stderr[-2000:]}"))
                sections.append(f"## {p.stem}\n\n```\n{r.stdout.strip()}\n```\n")
                saved = _bench_times(results / _BENCH_TIMES)  # the next run's estimate
                saved[mode][p.stem] = round(time.perf_counter() - t1, 1)
                write_text(results / _BENCH_TIMES, json.dumps(saved, indent=1))
                done = "" if i + 1 == len(scripts) else \
                    f"\n_{i + 1} of {len(scripts)} scripts so far._\n"
                write_text(report, "# torch_sh accuracy/time report\n\n" + "\n".join(sections)
                           + done)
                if builder is not None:
                    builder.build_report(results, page)
    dt = time.perf_counter() - t0
    wrote = f"{report}" + (f" and {page}" if args.report else "")
    if failed:
        raise UserError(f"benchmark(s) failed: {', '.join(failed)} (report written to {wrote})")
    print(f"bench: ran {len(scripts)} script(s) in {dt:.1f} s ({dt / len(scripts):.1f} s per "
          f"script); wrote {wrote}")
    return 0


# ----------------------------------------------------------------------------- splat-transform
def _positive(text: str) -> float:
    """argparse ``type`` for a finite float > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {value:g}")
    return value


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


def _add_splat_parser(command, overwrite) -> None:
    p = command("splat-transform", "rotate, translate and scale a Gaussian-splat PLY (3DGS / "
                "gsplat), turning its SH colours with it", cmd_splat_transform)
    p.add_argument("ply", help="input PLY (x y z, f_dc_*, f_rest_*, rot_*, scale_*, ...)")
    rot = p.add_mutually_exclusive_group()
    rot.add_argument("--rotate-axis-angle", type=float, nargs=3, metavar=("AX", "AY", "AZ"),
                     help="rotation as an axis-angle vector (radians, right-hand rule) "
                     "(default: no rotation)")
    rot.add_argument("--rotate-quaternion", type=float, nargs=4, metavar=("W", "X", "Y", "Z"),
                     help="rotation as a quaternion, real part first (normalised) "
                     "(default: no rotation)")
    p.add_argument("--translate", type=float, nargs=3, metavar=("TX", "TY", "TZ"),
                   help="translation, applied after the rotation and scale "
                   "(default: none)")
    p.add_argument("--scale", type=_positive, default=None, help="uniform scale > 0 (default: 1)")
    p.add_argument("--out", required=True, help="output PLY")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    overwrite(p)


# ----------------------------------------------------------------------------- main
class _Parser(argparse.ArgumentParser):
    """Usage errors as one line (and exit code 2), pointing at --help."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


class _Help(argparse.ArgumentDefaultsHelpFormatter):
    """``(default: X)`` after every option whose default is a value; options defaulting to
    None say in their help what happens then."""

    def _get_help_string(self, action):
        if action.default is None or action.default is False:
            return action.help
        return super()._get_help_string(action)


_MAP_HELP = "PATH or PATH:LAYOUT (latlong, angular, cube)"
_LAYOUT_HELP = ("layout of maps without a :LAYOUT suffix (default: the file's EXR envmap "
                "attribute, else 2:1 latlong, 1:6 cube strip, square angular probe)")
_FRAME_HELP = ("how the maps are oriented: torch_sh (the library's), blender (z up, Cycles' "
               "equirectangular u running the other way; Poly Haven maps), mitsuba (y up, "
               "Mitsuba 3 / OpenEXR), threejs (y up, three.js and Unity), debevec (y-up "
               "angular probes); auto: the frame a torch_sh-written EXR names, else blender "
               "for lat-long maps, debevec for angular probes")


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="torch-sh", description="Real spherical harmonics for lighting: "
                 "projection, irradiance, relighting.")
    _build.add_logging_options(ap)                # --version, -v / --log-level
    sub = ap.add_subparsers(dest="command", required=True)

    def command(name, help, fn):
        p = sub.add_parser(name, help=help, description=help, formatter_class=_Help)
        p.set_defaults(fn=fn)
        return p

    def overwrite(p):
        p.add_argument("--overwrite", action="store_true",
                       help="replace existing output files (default: refuse)")

    p = command("demo", "run the built-in demo (procedural sky and scene)", cmd_demo)
    p.add_argument("--out", default="out/demo", help="output folder")
    p.add_argument("--l-max", type=_int_arg(2), default=12, help="SH order of the lighting")
    p.add_argument("--width", type=_int_arg(1), default=320, help="scene width in pixels")
    p.add_argument("--height", type=_int_arg(1), default=192, help="scene height in pixels")
    p.add_argument("--env-height", type=_int_arg(8), default=256,
                   help="sky map height (W = 2H)")
    overwrite(p)

    p = command("project", "project an environment map onto SH coefficients", cmd_project)
    p.add_argument("map", help=_MAP_HELP)
    p.add_argument("--l-max", type=_int_arg(0), default=8, help="SH order")
    p.add_argument("--layout", choices=LAYOUTS, default=None, help=_LAYOUT_HELP)
    p.add_argument("--frame", choices=FRAME_CHOICES, default="auto", help=_FRAME_HELP)
    p.add_argument("--window", choices=["auto", "hann", "lanczos", "sinc4", "none"],
                   default="auto", help="window of the preview's reconstruction (the saved "
                   "coefficients are never windowed); auto: the weakest heat-kernel window "
                   "that does not ring negative")
    p.add_argument("--out", default=None, help="output stem STEM (writes STEM.sh.pt, "
                   ".sh.json, .sh.png) or folder (ends in / or exists) (default: beside "
                   "the map)")
    p.add_argument("--quiet", action="store_true", help="no status lines")
    overwrite(p)

    p = command("irradiance", "irradiance map of an environment map", cmd_irradiance)
    p.add_argument("map", help=_MAP_HELP)
    p.add_argument("--layout", choices=LAYOUTS, default=None, help=_LAYOUT_HELP)
    p.add_argument("--frame", choices=FRAME_CHOICES, default="auto", help=_FRAME_HELP)
    p.add_argument("--height", type=_int_arg(1), default=128,
                   help="height of the irradiance map (W = 2H)")
    p.add_argument("--l-max", type=_int_arg(1), default=None,
                   help="truncated SH of this order instead (2: Ramamoorthi & Hanrahan's 9 "
                   "terms), its error against the accurate map printed (default: the "
                   "accurate map, Environment.irradiance)")
    p.add_argument("--window", choices=["nonnegative", "exact"], default=None,
                   help="kernel of --l-max: nonnegative (never rings below 0) or exact (the "
                        "clamped cosine, which goes negative around bright suns) (default: "
                        "nonnegative)")
    p.add_argument("--out", default=None, help="output stem STEM (writes STEM.irradiance."
                   "exr, .png) or folder (ends in / or exists) (default: beside the map)")
    overwrite(p)

    def gbuffer_options(p):
        p.add_argument("--channels", action="append", default=None,
                       metavar="PRESET|FIELD=CH,..",
                       help="EXR channel names: a preset (torch_sh: N.x N.y N.z, albedo.R/G/B, "
                       "specular.R/G/B, V.x/y/z, roughness, material, Z; blender: Cycles "
                       "passes Normal, DiffCol, GlossCol, IndexMA, Depth, Roughness AOV under "
                       "any view layer, blender:LAYER for one; Blender is z-up like torch_sh), "
                       "or a mapping, one --channels per field, e.g. --channels normal="
                       "Normal.X,Normal.Y,Normal.Z --channels albedo=DiffCol.R,DiffCol.G,"
                       "DiffCol.B (default: torch_sh)")
        p.add_argument("--camera", default=None, metavar="JSON",
                       help="camera JSON (fx fy cx cy, cam_to_world or R t, depth z|distance; "
                       "OpenCV axes) to derive normals and views from a depth channel "
                       "(default: the G-buffer's own normals and views)")
        from .jobs import max_workers

        p.add_argument("--workers", type=_int_arg(0, max_workers()), default=0,
                       help="DataLoader worker processes decoding the inputs (0: the main "
                       "process)")

    p = command("relight", "relight G-buffers (EXR or .pt) under environment maps, from one "
                "file to a dataset (resumable; shards itself under torchrun)", cmd_relight)
    p.add_argument("gbuffer", nargs="*", help="EXR or .pt G-buffers, folders of them or quoted "
                   "globs ('shots/*.exr'); each batch item is rendered to its own file. EXR "
                   "channels by --channels; .pt: a dict of (B, C, H, W) or (C, H, W) tensors "
                   "keyed normal, albedo, specular, view (3 channels, z-up world frame, view "
                   "toward the eye), roughness, mask, material (1 channel), depth, position. "
                   "Without albedo: 0.8 grey")
    gbuffer_options(p)
    p.add_argument("--material", action="append", default=None, metavar="ID=BRDF",
                   help="per material id, e.g. --material 2=ggx:0.3 --material 3=phong:60 "
                   "(pixels of other ids: diffuse only; ggx:R is roughness R on every pixel "
                   "of the id, 2=ggx alone reads the G-buffer's roughness channel per pixel) "
                   "(default: --brdf for every glossy pixel)")
    p.add_argument("--envmap", nargs="+", default=None,
                   help=f"maps, each {_MAP_HELP}, or folders / quoted globs of them (a :LAYOUT "
                   "suffix applies to every file it expands to); every G-buffer is rendered "
                   "under every map (default: the maps of --manifest)")
    p.add_argument("--manifest", default=None, metavar="CSV",
                   help="job list instead of every pair: rows gbuffer,map,rotation (gbuffer a "
                   "path or an index into the positional G-buffers; rotation an axis-angle "
                   "'ax ay az' turning the map, the render named NAME_rROW) (default: every "
                   "G-buffer under every --envmap)")
    p.add_argument("--layout", choices=LAYOUTS, default=None, help=_LAYOUT_HELP)
    p.add_argument("--frame", choices=FRAME_CHOICES, default="auto", help=_FRAME_HELP)
    p.add_argument("--brdf", default=None, help="glossy term where the G-buffer has specular "
                   "and view channels: phong:EXPONENT, blinn:EXPONENT, ggx:ROUGHNESS (that "
                   "roughness everywhere, a roughness channel ignored) or ggx (the G-buffer's "
                   "roughness channel, per pixel) (default: diffuse only)")
    p.add_argument("--tolerance", type=_fraction, default=0.02,
                   help="predicted mean relative error allowed per material; the planner "
                        "picks SH, split-sum or importance samples to meet it")
    p.add_argument("--l-max", type=_int_arg(0), default=None,
                   help="cap of the SH orders the planner may pick (default: 16)")
    p.add_argument("--batch-size", type=_int_arg(1), default=4,
                   help="G-buffer items of one size shaded together")
    p.add_argument("--maps-per-pass", type=_int_arg(1), default=None,
                   help="maps (Environments) held in memory at once; each G-buffer is read "
                   "once per pass (default: 16 on one process; under torchrun fewer where "
                   "every rank would otherwise set up every map: "
                   "torch_sh.jobs.choose_maps_per_pass)")
    p.add_argument("--device", type=_device, default="cpu", help="device to shade on: cpu, "
                   "cuda or cuda:N (cuda: one GPU per torchrun process, LOCAL_RANK)")
    p.add_argument("--no-png", action="store_true", help="write EXR only (default: EXR and "
                   "an auto-exposed PNG preview)")
    p.add_argument("--exposure", type=_positive, default=None,
                   help="one exposure (a factor on the linear render) for every PNG, so that "
                   "renders under different maps compare by eye (default: each render's own, "
                   "its median lit pixel at mid grey)")
    p.add_argument("--out", default="out/relight",
                   help="output folder: OUT/MAP/GBUFFER.exr and .png (GBUFFER_bK for batch "
                        "item K; -N appended where inputs share a name) and OUT/manifest.json; "
                        "a rerun skips what is complete")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    overwrite(p)

    p = command("estimate", "fit lighting to linear images of known G-buffers: SH by diffuse "
                "least squares, or with --brdf/--material an environment map through the "
                "shader (glossy images show it), per image or shared", cmd_estimate)
    p.add_argument("image", nargs="+", help="linear EXR images (R, G, B; A > 0 where the "
                   "surface is), files, folders or quoted globs; relight's output folder "
                   "(OUT/MAP/NAME.exr) is read through its map folders")
    p.add_argument("--gbuffer", nargs="+", required=True, help="the G-buffer of each image: "
                   "G-buffers named as the images (relight's NAME.exr of G-buffer NAME), else "
                   "in the same order, or one for every image; files, folders or quoted "
                   "globs; its albedo, normals and mask define the fit")
    gbuffer_options(p)
    p.add_argument("--brdf", default=None, help="the glossy material the images show: "
                   "phong:EXPONENT, blinn:EXPONENT, ggx:ROUGHNESS (a roughness channel "
                   "ignored) or ggx (the G-buffer's roughness channel); fits an environment "
                   "map, OUT/NAME.env.exr (default: diffuse least squares of SH)")
    p.add_argument("--material", action="append", default=None, metavar="ID=BRDF",
                   help="per material id, as relight takes it, e.g. --material 2=ggx:0.3 "
                   "(pixels of other ids: diffuse only); fits an environment map")
    p.add_argument("--envmap-size", default="32x64", metavar="HxW",
                   help="size of the fitted lat-long map (W = 2H), refused where far beyond "
                   "what the glossy pixels and the sharpest lobe resolve")
    p.add_argument("--steps", type=_int_arg(1), default=200,
                   help="optimiser steps per coarse-to-fine stage of a map fit")
    p.add_argument("--l-max", type=_int_arg(0), default=2,
                   help="SH order of the fitted lighting (a diffuse image shows l <= 2 well; "
                   "odd l >= 3 not at all with --kernel exact; a warning names the bands the "
                   "normals leave unconstrained); of a map fit: of its NAME.sh.pt")
    p.add_argument("--shared", action="store_true",
                   help="one lighting for every image (default: one per image)")
    p.add_argument("--kernel", choices=["exact", "nonnegative"], default="exact",
                   help="irradiance kernel the images were shaded with: exact (shade_diffuse, "
                   "the shader under SH coefficients, and torch-sh relight's diffuse, the "
                   "map's irradiance, to every band: fit it with --l-max 4 to 8) or "
                   "nonnegative (the shader's SH path with window='nonnegative')")
    p.add_argument("--name", default="shared", help="stem of the shared fit's files")
    p.add_argument("--out", default="out/estimate", help="output folder: OUT/NAME.sh.pt, "
                   ".sh.json per image (or OUT/shared.sh.*; NAME the image's stem, MAP_STEM "
                   "for relight's OUT/MAP/STEM.exr), OUT/NAME.residual.exr; with --brdf "
                   "OUT/NAME.env.exr (Environment.load reads it) and OUT/NAME.sh.pt")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    overwrite(p)

    p = command("bench", "run benchmarks/ and write the accuracy/time report", cmd_bench)
    p.add_argument("--quick", action="store_true", help="pass --quick to every script "
                   "(smaller sizes, fewer repeats; the run first prints its estimate from "
                   "the scripts' last timed runs: 43 min for all at load 15 on 2 cores)")
    p.add_argument("--only", nargs="*", help="benchmark names, e.g. basis rotation "
                   "(default: all)")
    p.add_argument("--out", default="out/report", help="folder of REPORT.md, results/ (each "
                   "script's printed text and JSON) and index.html")
    p.add_argument("--report", action="store_true", help="also write OUT/index.html: one "
                   "self-contained page (gallery, tables and plots generated from the "
                   "scripts' JSON in OUT/results; a script's printed text where it wrote none)")
    p.add_argument("--dir", default=None, help="folder of benchmark scripts (default: "
                   "the checkout's benchmarks/)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    overwrite(p)

    _add_splat_parser(command, overwrite)
    _build.add_build_command(command)
    return ap


def _is_out_of_memory(e: BaseException) -> bool:
    return isinstance(e, MemoryError) or (
        isinstance(e, RuntimeError) and re.search(r"out of memory|can't allocate memory|"
                                                  r"not enough memory", str(e)) is not None)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    _notes.clear()
    with warnings.catch_warnings():
        warnings.showwarning = _show_warning
        try:
            code = args.fn(args)
            _flush_notes()
            return code
        except (UserError, ValueError, OSError, pickle.UnpicklingError) as e:
            _notes.clear()
            # OSError covers FileNotFoundError, PermissionError, IsADirectoryError, ...
            print(f"torch-sh {args.command}: {_first_line(e)}", file=sys.stderr)
            return 2
        except (MemoryError, RuntimeError) as e:
            _notes.clear()
            if not _is_out_of_memory(e):
                raise
            print(f"torch-sh {args.command}: out of memory ({_first_line(e)}); try a smaller "
                  "--l-max or image size", file=sys.stderr)
            return 2
        except KeyboardInterrupt:  # Ctrl-C: one line, the shell's code for SIGINT
            _notes.clear()
            if _rank0():
                print(f"torch-sh {args.command}: {_interrupted(args)}", file=sys.stderr)
            return 130


def _interrupted(args) -> str:
    """The line a Ctrl-C ends with: for ``relight``, how many renders its journals keep
    (:mod:`torch_sh.jobs`: a rerun of the same command skips them)."""
    if args.command == "relight":
        from .jobs import _STATE, _journal_entries

        n = sum(1 for e in _journal_entries(Path(args.out) / _STATE) if e.get("written"))
        return f"interrupted; {n} render(s) kept, rerun to resume"
    return getattr(args, "interrupted", "interrupted")


if __name__ == "__main__":
    sys.exit(main())
