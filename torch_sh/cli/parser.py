"""The ``torch-sh`` parser (:func:`build_parser`: every subcommand's options and help,
``(default: X)`` shown) and :func:`main`, which runs a subcommand under the error contract
of :mod:`torch_sh.cli` (a user mistake: one line, exit code 2; Ctrl-C: 130)."""

from __future__ import annotations

import argparse
import pickle
import re
import sys
import warnings
from pathlib import Path

from .. import build as _build
from . import bench, demo, estimate, maps, relight, splat
from ._common import (
    FRAME_CHOICES,
    LAYOUTS,
    UserError,
    _device,
    _first_line,
    _flush_notes,
    _fraction,
    _int_arg,
    _notes,
    _positive,
    _rank0,
    _show_warning,
)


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

    p = command("demo", "run the built-in demo (procedural sky and scene)", demo.cmd_demo)
    p.add_argument("--out", default="out/demo", help="output folder")
    p.add_argument("--l-max", type=_int_arg(2), default=12, help="SH order of the lighting")
    p.add_argument("--width", type=_int_arg(1), default=320, help="scene width in pixels")
    p.add_argument("--height", type=_int_arg(1), default=192, help="scene height in pixels")
    p.add_argument("--env-height", type=_int_arg(8), default=256,
                   help="sky map height (W = 2H)")
    overwrite(p)

    p = command("project", "project an environment map onto SH coefficients", maps.cmd_project)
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

    p = command("irradiance", "irradiance map of an environment map", maps.cmd_irradiance)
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
                "file to a dataset (resumable; shards itself under torchrun)", relight.cmd_relight)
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
    p.add_argument("--envmap", nargs="+", action="extend", default=None,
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
                "shader (glossy images show it), per image or shared", estimate.cmd_estimate)
    p.add_argument("image", nargs="+", help="linear EXR images (R, G, B; A > 0 where the "
                   "surface is), files, folders or quoted globs; relight's output folder "
                   "(OUT/MAP/NAME.exr) is read through its map folders")
    p.add_argument("--gbuffer", nargs="+", action="extend", required=True,
                   help="the G-buffer of each image: "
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
                   "(pixels of other ids: diffuse only); fits an environment map (default: "
                   "--brdf for every glossy pixel; neither: diffuse least squares of SH)")
    p.add_argument("--envmap-size", default="32x64", metavar="HxW",
                   help="size of the fitted lat-long map (W = 2H), refused where far beyond "
                   "what the glossy pixels and the sharpest lobe resolve")
    p.add_argument("--steps", type=_int_arg(1), default=400,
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

    p = command("bench", "run benchmarks/ and write the accuracy/time report", bench.cmd_bench)
    p.add_argument("--quick", action="store_true", help="pass --quick to every script "
                   "(smaller sizes, fewer repeats; the run first prints its estimate from "
                   "the scripts' last timed runs: 43 min for all at load 15 on 2 cores)")
    p.add_argument("--only", nargs="*", action="extend",
                   help="benchmark names, e.g. basis rotation (default: all)")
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


def _add_splat_parser(command, overwrite) -> None:
    p = command("splat-transform", "rotate, translate and scale a Gaussian-splat PLY (3DGS / "
                "gsplat), turning its SH colours with it", splat.cmd_splat_transform)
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


def _is_out_of_memory(e: BaseException) -> bool:
    return isinstance(e, MemoryError) or (
        isinstance(e, RuntimeError) and re.search(r"out of memory|can't allocate memory|"
                                                  r"not enough memory", str(e)) is not None)


def main(argv=None) -> int:
    """Run ``torch-sh ARGV`` (``sys.argv[1:]`` by default); returns its exit code: 0, 1
    (some jobs of a relight or estimate failed), 2 (a user mistake, one line on stderr) or
    130 (Ctrl-C). Usage errors and ``--help`` exit through argparse's SystemExit."""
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
        from .jobs.journal import _STATE, _journal_entries

        n = sum(1 for e in _journal_entries(Path(args.out) / _STATE) if e.get("written"))
        return f"interrupted; {n} render(s) kept, rerun to resume"
    return getattr(args, "interrupted", "interrupted")
