"""Estimating lighting from images of known G-buffers, the files of ``torch-sh estimate``:
diffuse SH by least squares (:func:`estimate_lighting`) or environment maps through the
shader (:func:`estimate_environment`), and the pairing and naming of their inputs. The fit
itself is :mod:`torch_sh.estimate`'s."""

from __future__ import annotations

import json
import math
import os
import time
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import Tensor

from ..._atomic import atomic_open, write_text
from ..._checks import check_choice, check_l_max
from ...estimate import KERNELS, coverage_warning, diffuse_design, normal_equations, solve_lighting
from .joblist import (
    _check_workers,
    _first_line,
    _Group,
    _loader,
    _Reader,
    _split_layout,
    check_stem,
    expand_inputs,
    output_stems,
    unique_names,
)
from .journal import _check_folder, _check_target, _makedirs, _remove

__all__ = ["estimate_lighting", "estimate_environment", "EstimateSummary", "expand_images",
           "pair_gbuffers", "estimate_names"]


def expand_images(items) -> list[str]:
    """:func:`expand_inputs` of estimate's images (``.exr``), where a folder that holds no
    ``.exr`` but subfolders that do (relight's output: ``OUT/MAP/NAME.exr``) stands for
    those subfolders' images (bookkeeping folders, ``.*``, left out)."""
    out = []
    for item in items:
        p = Path(str(item))
        if p.is_dir() and not any(q.is_file() and q.suffix.lower() == ".exr"
                                  for q in p.iterdir()):
            subs = sorted(str(q) for q in p.iterdir() if q.is_dir()
                          and not q.name.startswith(".")
                          and any(f.suffix.lower() == ".exr" for f in q.iterdir()))
            if subs:
                out += subs
                continue
        out.append(str(item))
    return expand_inputs(out, (".exr",), "image")


def _fit_inputs(images, gbuffers, out, shared: bool, name) -> tuple[list, list, list, Path]:
    """The image and G-buffer paths of a fit, each image's G-buffer (:func:`pair_gbuffers`)
    and ``OUT``; a shared fit's ``name`` checked."""
    images, gbuffers = [str(p) for p in images], [str(p) for p in gbuffers]
    if not images:
        raise ValueError("no images to fit")
    pair_gb = pair_gbuffers(images, gbuffers)
    if shared:
        check_stem(name)
    return images, gbuffers, pair_gb, Path(out)


def _check_outputs(out: Path, files: list, inputs: list, overwrite: bool) -> None:
    """Before anything is written: ``OUT`` can be a folder, no output is one of the
    ``inputs``, and each output may be written (ValueError naming the first that fails)."""
    real = {os.path.realpath(p) for p in inputs}
    error = _check_folder(out, files[0]) or next(
        (f"{f} is one of the inputs; choose another --out" for f in files
         if os.path.realpath(f) in real), None) or next(
        (e for e in (_check_target(f, lambda f: overwrite) for f in files) if e), None)
    if error:
        raise ValueError(error)


def pair_gbuffers(images: list[str], gbuffers: list[str]) -> list[str]:
    """The G-buffer of each image: by name where every image's stem (less relight's
    ``-N``) is exactly one G-buffer's stem (relight's ``OUT/MAP/NAME.exr`` of G-buffer
    ``NAME``), else by order (one per image, or one for all). Raises ValueError where
    neither applies."""
    def stem(p, strip=False):
        s = Path(_split_layout(str(p))[0]).stem
        head, sep, tail = s.rpartition("-")
        return head if strip and sep and tail.isdigit() else s

    by_stem: dict = {}
    for g in gbuffers:
        by_stem.setdefault(stem(g).casefold(), []).append(g)
    found = []
    for im in images:
        hits = by_stem.get(stem(im).casefold()) or by_stem.get(stem(im, True).casefold())
        found.append(hits[0] if hits and len(hits) == 1 else None)
    if len(gbuffers) > 1 and all(found):
        return found
    if len(gbuffers) == 1:
        return gbuffers * len(images)
    if len(gbuffers) == len(images):
        return list(gbuffers)
    missing = next(im for im, f in zip(images, found) if f is None)
    raise ValueError(f"give one G-buffer per image (in the same order), one for all, or "
                     f"G-buffers named as the images: {len(images)} image(s), "
                     f"{len(gbuffers)} G-buffer(s), and no G-buffer is named as {missing}")


def estimate_names(images) -> list[str]:
    """Output names of estimate's images: each stem, with its folder's name in front
    (``MAP_NAME``) where several images share the stem (relight's ``OUT/MAP/NAME.exr``),
    then made distinct (:func:`unique_names`)."""
    stems = output_stems(images, "image")
    keys = [s.casefold() for s in stems]
    parents = [Path(_split_layout(str(p))[0]).resolve().parent.name for p in images]
    return unique_names([f"{d}_{s}" if keys.count(k) > 1 and d else s
                         for s, k, d in zip(stems, keys, parents)])


def _pixels(item: dict, gb_path: str, img_path: str):
    """The fit's pixels of one pair: normals ``(N, 3)``, albedo, radiance ``(N, C)``, and
    their mask ``(H, W)``."""
    g, img, alpha = item["gbuffer"], item["image"], item["alpha"]
    if "albedo" not in g:
        raise ValueError(f"{gb_path}: no albedo; the diffuse model needs it (albedo.R/G/B)")
    if g["normal"].shape[0] != 1:
        raise ValueError(f"{gb_path}: holds {g['normal'].shape[0]} items; pair each image "
                         f"with a single G-buffer")
    H, W = g["normal"].shape[-2:]
    if tuple(img.shape[-2:]) != (H, W) or g["albedo"].shape[1] != img.shape[0]:
        raise ValueError(f"{img_path}: {img.shape[-1]}x{img.shape[-2]} with {img.shape[0]} "
                         f"channels, its G-buffer {gb_path} is {W}x{H} with albedo of "
                         f"{g['albedo'].shape[1]}")
    mask = (g["normal"][0] != 0).any(0) & torch.isfinite(img).all(0)
    if "mask" in g:
        mask &= g["mask"][0, 0]
    if alpha is not None:
        mask &= alpha[0] > 0
    if not bool(mask.any()):
        raise ValueError(f"{img_path}: no pixel to fit (mask, background, alpha)")
    return g["normal"][0][:, mask].T, g["albedo"][0][:, mask].T, img[:, mask].T, mask


@dataclass
class EstimateSummary:
    """What an :func:`estimate_lighting` (or :func:`estimate_environment`) run did, over
    all ranks: per fit the output stem and coefficients ``(C, K)``; ``failed``:
    ``(image, error)``; ``warnings``: one line per fit whose normals leave bands
    unconstrained (:func:`~torch_sh.estimate.coverage_warning`); ``reports``: per
    environment fit its report (residual, constrained directions, ...)."""

    out: Path
    fits: dict
    failed: list
    images: int
    seconds: float
    world_size: int = 1
    warnings: list = field(default_factory=list)
    reports: dict = field(default_factory=dict)

    @property
    def exit_code(self) -> int:
        return 1 if self.failed else 0


def estimate_lighting(images, gbuffers, out, *, l_max: int = 2, shared: bool = False,
                      kernel: str = "exact", channels="torch_sh", camera=None,
                      workers: int = 0, overwrite: bool = False, name: str = "shared",
                      progress=None) -> EstimateSummary:
    """Fit diffuse SH lighting to linear images of known G-buffers.

    ``images[i]`` (linear EXR with R, G, B; as a renderer writes them) shows
    ``gbuffers[i]`` (or ``gbuffers[0]`` for every image); covered pixels (G-buffer mask,
    non-zero normal, alpha > 0 where the image has A, finite) obey ``I = albedo ·
    D(n) @ c`` (:func:`diffuse_design`), linear in the radiance SH ``c`` ``(C, K)``,
    solved by least squares on the normal equations in float64.

    Writes, for each image NAME (its stem, made distinct): ``OUT/NAME.residual.exr`` (image
    − model on the fitted pixels, 0 elsewhere) and, per image, ``OUT/NAME.sh.pt`` (dict:
    ``coeffs`` ``(C, K)`` float32 in the library convention, ``residual`` (RMS),
    ``relative_residual`` (‖r‖/‖I‖), ``pixels``, ``rank``, ``l_max``, ``kernel``) and
    ``OUT/NAME.sh.json``; with ``shared``, one fit of every image: ``OUT/{name}.sh.pt`` and
    ``.sh.json``. ``kernel``: ``"exact"`` inverts :func:`~torch_sh.shading.shade_diffuse`
    and the shader under SH coefficients (and fits :func:`relight_dataset`'s diffuse
    renders, the maps' irradiance, band by band), ``"nonnegative"`` the shader's SH path
    with ``window="nonnegative"``.

    Distributed: pairs sharded by ``index % world_size``; a shared fit sums ``AᵀA``,
    ``Aᵀb`` over ranks (exact, no gradient descent). Raises ValueError (nothing written)
    for unsafe outputs or when every pair failed; failed pairs are reported in the summary.
    """
    check_choice(kernel, KERNELS, "kernel")
    L = check_l_max(l_max)
    _check_workers(workers)
    images, gbuffers, pair_gb, out = _fit_inputs(images, gbuffers, out, shared, name)
    names = estimate_names(images)
    files = [out / f"{n}.residual.exr" for n in names]
    if shared:
        files += [out / f"{name}.sh.pt", out / f"{name}.sh.json"]
    else:
        files += [out / f"{n}.sh.{e}" for n in names for e in ("pt", "json")]
    _check_outputs(out, files, images + gbuffers, overwrite)
    t0 = time.perf_counter()
    group = _Group("cpu")
    made: list = []
    written: list = []
    try:
        if group.rank == 0:
            _makedirs(out, made)
        group.barrier()
        mine = list(range(group.rank, len(images), group.world))
        fits, failed, notes = {}, [], []
        normals: list = []  # of the shared fit, for its coverage warning
        K = (L + 1) ** 2
        AtA, Atb = torch.zeros(3, K, K, dtype=torch.float64), torch.zeros(3, K,
                                                                          dtype=torch.float64)
        sums = torch.zeros(3, dtype=torch.float64)  # Σ r², Σ I², pixels (shared)
        ok = []

        def pairs(indices):
            ds = _Reader([(i, pair_gb[i]) for i in indices], channels, camera, None, images)
            return _loader(ds, workers)

        bar = progress(len(mine)) if progress and group.rank == 0 else nullcontext()
        with bar:
            for item in pairs(mine):
                i = item["index"]
                try:
                    if "error" in item:
                        raise ValueError(item["error"])
                    n, a, b, mask = _pixels(item, pair_gb[i], images[i])
                    G, h, _ = normal_equations(n, a, b, L, kernel)
                except ValueError as e:
                    failed.append({"image": images[i], "gbuffer": pair_gb[i],
                                   "error": _first_line(e), "order": i})
                    continue
                finally:
                    if hasattr(bar, "update"):
                        bar.update(1)
                if shared:
                    if G.shape[0] != 3:
                        failed.append({"image": images[i], "gbuffer": pair_gb[i], "order": i,
                                       "error": f"{images[i]}: a shared fit needs 3 channels"})
                        continue
                    AtA += G
                    Atb += h
                    ok.append(i)
                    normals.append(n[::max(1, n.shape[0] // 4096)])
                    continue
                note = coverage_warning(n, L, kernel)
                if note:
                    notes.append(f"{names[i]}: {note}")
                c, rank = solve_lighting(G, h)
                written += _write_fit(out, names[i], c, L, kernel, n, a, b, mask, rank,
                                      {"image": images[i], "gbuffer": pair_gb[i]})
                fits[names[i]] = c
            if shared:
                AtA, Atb = group.sum(AtA), group.sum(Atb)
                c, rank = solve_lighting(AtA, Atb)
                for item in pairs(ok):
                    i = item["index"]
                    n, a, b, mask = _pixels(item, pair_gb[i], images[i])
                    written += _write_fit(out, names[i], c, L, kernel, n, a, b, mask, rank,
                                          None)
                    r = b.double() - a.double() * (diffuse_design(n, L, kernel) @ c.T)
                    sums += torch.tensor([float((r * r).sum()), float((b.double() ** 2).sum()),
                                          float(n.shape[0])], dtype=torch.float64)
                sums = group.sum(sums)
        if shared and normals:
            normals = [torch.cat(p) for p in group.gather(normals) if p]
            note = coverage_warning(torch.cat(normals), L, kernel) if normals else None
            if note and group.rank == 0:
                notes.append(f"{name}: {note}")
        parts = group.gather({"failed": failed, "notes": notes,
                              "fits": {k: v.tolist() for k, v in fits.items()}})
        notes = [x for p in parts for x in p["notes"]]
        failed = sorted((f for p in parts for f in p["failed"]), key=lambda f: f["order"])
        fits = {k: torch.tensor(v, dtype=torch.float64) for p in parts
                for k, v in p["fits"].items()}
        if len(failed) == len(images):
            raise ValueError(failed[0]["error"])
        if shared:
            fits[name] = c
            if group.rank == 0:
                px = max(float(sums[2]), 1.0)
                info = {"images": [images[i] for i in range(len(images))
                                   if images[i] not in {f["image"] for f in failed}],
                        "gbuffers": sorted(set(pair_gb)),
                        "residual": math.sqrt(float(sums[0]) / (3 * px)),
                        "relative_residual": math.sqrt(float(sums[0]) / max(float(sums[1]),
                                                                             1e-300)),
                        "pixels": int(sums[2])}
                written += _write_coeffs(out / name, c, L, kernel, rank, info)
        group.barrier()
    except Exception:
        _remove(written, made)
        raise
    return EstimateSummary(out, fits, [{k: v for k, v in f.items() if k != "order"}
                                       for f in failed], len(images),
                           time.perf_counter() - t0, group.world, notes)


def _write_coeffs(stem: Path, c: Tensor, L: int, kernel: str, rank: list, info: dict) -> list:
    files = [Path(f"{stem}.sh.pt"), Path(f"{stem}.sh.json")]
    meta = {"l_max": L, "kernel": kernel, "rank": rank, **info}
    with atomic_open(files[0]) as f:
        torch.save({"coeffs": c.float(), **meta}, f)
    write_text(files[1], json.dumps({
        **meta, "convention": "real orthonormal SH, no Condon-Shortley phase, z up, "
                              "i = l(l+1)+m; radiance",
        "coeffs": [[round(v, 9) for v in ch] for ch in c.tolist()]}, indent=1))
    return files


def _write_fit(out: Path, name: str, c: Tensor, L: int, kernel: str, n, a, b, mask, rank,
               info: dict | None) -> list:
    """The residual image of one pair and, with ``info`` (a per-image fit), its
    coefficients."""
    from ... import io

    pred = a.double() * (diffuse_design(n, L, kernel) @ c.T)
    r = b.double() - pred
    img = torch.zeros(b.shape[1], *mask.shape, dtype=torch.float32)
    img[:, mask] = r.T.float()
    files = [out / f"{name}.residual.exr"]
    io.write_exr(files[0], img)
    if info is not None:
        info = {**info, "residual": math.sqrt(float((r * r).mean())),
                "relative_residual": float(r.norm() / b.double().norm().clamp_min(1e-300)),
                "pixels": int(n.shape[0])}
        files += _write_coeffs(out / name, c, L, kernel, rank, info)
    return files


def estimate_environment(images, gbuffers, out, *, brdf, size=(32, 64), shared: bool = False,
                         l_max: int = 2, channels="torch_sh", camera=None,
                         overwrite: bool = False, name: str = "shared", progress: bool = False,
                         fixed_roughness=(), fit_options: dict | None = None) -> EstimateSummary:
    """Fit environment maps to linear images of known glossy G-buffers
    (:func:`torch_sh.estimate.fit_environment`), per image or one ``shared`` by all.

    ``images``, ``gbuffers`` as :func:`estimate_lighting` takes them (paired by
    :func:`pair_gbuffers`); the G-buffers need normals, view (or depth and ``camera``)
    and, for the glossy term, specular; ``brdf`` as the shader takes it (a BRDF or
    ``{material id: BRDF}``). ``size`` ``(H, 2H)`` is refused where it is far beyond what
    the images resolve (twice :func:`torch_sh.estimate.resolved_rows`).
    ``fixed_roughness``: keys of ``brdf`` whose GGX roughness is the BRDF's own even where
    a G-buffer has a roughness channel (relight's rule, :func:`relight_dataset`).

    Writes per fit NAME (an image's name, :func:`estimate_names`, or ``name``):
    ``OUT/NAME.env.exr`` (the lat-long map in the G-buffers' frame, with OpenEXR's
    ``envmap`` attribute: ``Environment.load`` reads it) and ``OUT/NAME.sh.pt`` /
    ``.sh.json`` (the map's radiance SH to ``l_max``, with the fit's report). Single
    process; raises ValueError (nothing written) for unsafe outputs, when every image
    failed, or for a size the images cannot resolve.
    """
    from ... import io
    from ...estimate import fit_environment, resolved_rows
    from ...shading import DeferredShader

    L = check_l_max(l_max)
    H, W = size
    images, gbuffers, pair_gb, out = _fit_inputs(images, gbuffers, out, shared, name)
    names = [name] if shared else estimate_names(images)
    files = [out / f"{n}.{e}" for n in names for e in ("env.exr", "sh.pt", "sh.json")]
    _check_outputs(out, files, images + gbuffers, overwrite)
    table = DeferredShader._brdf_table(brdf)
    roughness = {k: float(table[k].roughness) for k in fixed_roughness
                 if hasattr(table.get(k), "roughness")}
    t0 = time.perf_counter()
    pairs, failed = [], []
    for item in _Reader(list(enumerate(pair_gb)), channels, camera, None, images,
                        roughness):
        i = item["index"]
        try:
            if "error" in item:
                raise ValueError(item["error"])
            pairs.append((i, *_gbuffer_pair(item, pair_gb[i], images[i])))
        except ValueError as e:
            failed.append({"image": images[i], "gbuffer": pair_gb[i],
                           "error": _first_line(e)})
    if not pairs:
        raise ValueError(failed[0]["error"])
    groups = [pairs] if shared else [[p] for p in pairs]
    for g in groups:
        px = sum(int((gb.mask & (gb.specular != 0).any(1, True)).sum())
                 if gb.specular is not None else 0 for _, _, gb in g)
        rows = resolved_rows(px, list(table.values()))
        if H > 2 * max(rows, 1):
            what = name if shared else names[g[0][0]]
            raise ValueError(
                f"--envmap-size {H}x{W} is far beyond what {what}'s images resolve "
                + (f"({px} glossy pixels and the sharpest lobe resolve about {rows}x{2 * rows})"
                   if rows else "(no glossy pixel: a diffuse image shows l <= 2 only)")
                + "; choose a smaller size")
    made, written, fits, reports = [], [], {}, {}
    try:
        _makedirs(out, made)
        for g in groups:
            stem = name if shared else names[g[0][0]]
            fit = fit_environment([im for _, im, _ in g], [gb for _, _, gb in g], brdf,
                                  (H, W), progress=progress, **(fit_options or {}))
            img = fit.image[0].detach()
            f_env = out / f"{stem}.env.exr"
            io.write_exr(f_env, img, envmap="latlong")
            written.append(f_env)
            c = fit.sh(L)[0].double()
            report = {"residual": fit.residual, "relative_residual": fit.residual,
                      "relative_error": fit.relative_error, "directions": fit.directions,
                      "texels": H * W, "pixels": fit.pixels, "roughness": {
                          str(k): v for k, v in fit.roughness.items()},
                      "seconds": fit.seconds}
            info = {"images": [images[i] for i, _, _ in g],
                    "gbuffers": sorted({pair_gb[i] for i, _, _ in g}),
                    "envmap": f_env.name, "envmap_size": [H, W], **report}
            written += _write_coeffs(out / stem, c, L, "projection", [], info)
            fits[stem], reports[stem] = c, report
    except Exception:
        _remove(written, made)
        raise
    return EstimateSummary(out, fits, failed, len(images), time.perf_counter() - t0,
                           reports=reports)


def _gbuffer_pair(item: dict, gb_path: str, img_path: str):
    """The image ``(1, C, H, W)`` and :class:`~torch_sh.shading.GBuffer` of one pair (the
    image's alpha, where it has one, in the mask)."""
    from ...shading import GBuffer

    g, img, alpha = dict(item["gbuffer"]), item["image"], item["alpha"]
    if g["normal"].shape[0] != 1:
        raise ValueError(f"{gb_path}: holds {g['normal'].shape[0]} items; pair each image "
                         f"with a single G-buffer")
    H, W = g["normal"].shape[-2:]
    if tuple(img.shape[-2:]) != (H, W):
        raise ValueError(f"{img_path}: {img.shape[-1]}x{img.shape[-2]}, its G-buffer "
                         f"{gb_path} is {W}x{H}")
    if "view" not in g and "position" not in g:
        raise ValueError(f"{gb_path}: no view (V.x/V.y/V.z, or depth and --camera); a "
                         f"glossy fit needs it")
    if alpha is not None:
        a = alpha[None] > 0
        g["mask"] = a if "mask" not in g else g["mask"] & a
    return img[None].float(), GBuffer(**g)
