"""What every ``torch-sh`` subcommand shares: :class:`UserError` (one line, exit code 2),
notes, status lines, warnings and progress bars on stderr, argparse types, the memory and
SH-order checks, map loading (``PATH[:LAYOUT]``, frames), output planning
(:func:`_plan_outputs`, :func:`_out_stem`), and the BRDF and G-buffer options of the
commands that read G-buffers (relight, estimate)."""

from __future__ import annotations

import argparse
import math
import os
import re
import sys
import time
from pathlib import Path

from .. import _extras
from ..frames import MAP_FRAMES

LAYOUTS = ("latlong", "angular", "cube")


FRAME_CHOICES = ("auto",) + MAP_FRAMES


class UserError(Exception):
    """A mistake in the command's input: reported as one line, exit code 2."""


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


def _number(text: str) -> float:
    """``text`` as a float, else the argparse error that says a number was expected."""
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None


def _fraction(text: str) -> float:
    """argparse ``type`` for a float in (0, 1)."""
    value = _number(text)
    if not 0 < value < 1:
        raise argparse.ArgumentTypeError(f"must be in (0, 1), got {value:g}")
    return value


def _positive(text: str) -> float:
    """argparse ``type`` for a finite float > 0."""
    value = _number(text)
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {value:g}")
    return value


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


def _rank0() -> bool:
    return int(os.environ.get("RANK", "0")) == 0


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
