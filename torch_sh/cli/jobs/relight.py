"""Relighting a G-buffer set under a map set (:func:`relight_dataset`): the run's units
(one G-buffer under one pass of maps), their shards, the per-material plans shared by every
input, shading in batches and writing through the journal (:mod:`.journal`). The rules
(distribution, determinism, resumability) are :mod:`torch_sh.jobs`'s."""

from __future__ import annotations

import json
import math
import os
import resource
import secrets
import sys
import time
import warnings
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import torch
from torch import Tensor

from ..._atomic import open_journal, uninterrupted, write_text
from .joblist import (
    _batch_size,
    _check_workers,
    _first_line,
    _Group,
    _loader,
    _read_fields,
    _Reader,
    _split_layout,
    check_device,
    output_stems,
    unique_names,
)
from .journal import (
    _RESERVED,
    _STATE,
    FAIL_AFTER_ENV,
    LOCK,
    MANIFEST,
    SimulatedKill,
    _check_folder,
    _check_target,
    _clear_stage,
    _fail_after,
    _journal_entries,
    _keep_newer,
    _Lock,
    _makedirs,
    _outside,
    _params_hash,
    _read_manifest,
    _remove,
    _sha256,
)

__all__ = ["relight_dataset", "RelightSummary", "choose_maps_per_pass"]


def _auto_exposure(img: Tensor) -> float:
    """Exposure putting the median of the lit pixels at about 0.18 (mid grey)."""
    lum = img.mean(0)
    lit = lum[lum > 0]
    return 0.18 / max(float(lit.median()) if lit.numel() else 1.0, 1e-8)


class _Timer(dict):
    @contextmanager
    def __call__(self, key: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self[key] = self.get(key, 0.0) + time.perf_counter() - t0


def _peak_rss_mib() -> float:
    """Peak resident size of this process, MiB: ``ru_maxrss``, KiB on Linux and bytes on
    macOS (psutil gives the current size only, a peak on Windows alone)."""
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / (1 << 20 if sys.platform == "darwin" else 1 << 10)


def _cpu_seconds() -> float:
    """CPU time of this process so far (user + system; DataLoader workers not included)."""
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


@dataclass
class RelightSummary:
    """What a :func:`relight_dataset` run did, over all ranks. ``failed``: one dict per
    failed job (``gbuffer``, ``map``, ``outputs``, ``error``); ``per_rank``: timings
    (seconds: ``read``, ``maps``, ``plan``, ``shade``, ``write``; ``wall``), outputs and
    peak memory (``peak_rss_mib``) of each rank."""

    out: Path
    outputs: int
    written: int
    skipped: int
    failed: list
    items: int
    maps: list
    seconds: float
    per_rank: list = field(default_factory=list)
    world_size: int = 1

    @property
    def exit_code(self) -> int:
        return 1 if self.failed else 0

    @property
    def manifest(self) -> Path:
        return self.out / MANIFEST


@dataclass
class _Unit:
    """One G-buffer under the maps of one pass: its jobs ``(m, rotation, row, [stems])``."""

    chunk: int
    g: int
    jobs: list
    pending: list = field(default_factory=list)  # per job: [item k, ...] to render


def relight_dataset(gbuffers, maps, out, *, brdf=None, l_max: int | None = None,
                    tolerance: float = 0.02, jobs=None, load_map=None, validate=None,
                    channels="torch_sh", camera=None, parameters: dict | None = None,
                    workers: int = 0, batch_size: int = 4, maps_per_pass: int | None = None,
                    overwrite: bool = False, png: bool = True, device="cpu",
                    progress=None, plan_sample: int = 8,
                    fixed_roughness=(), exposure: float | None = None) -> RelightSummary:
    """Render every job of a G-buffer set under a map set: ``OUT/MAP/NAME.exr`` (and
    ``.png``), one file per G-buffer batch item, and ``OUT/manifest.json``.

    Args:
        gbuffers: G-buffer paths (:func:`expand_inputs`); read by
            :func:`torch_sh.data.read_gbuffer` with ``channels`` and ``camera`` (a camera,
            or a picklable callable ``path -> camera``); no albedo → 0.8 grey.
        maps: map texts ``PATH[:LAYOUT]``.
        jobs: None (every G-buffer under every map) or ``(g, m, rotation, row)`` tuples
            (:func:`read_job_list`); a rotation (axis-angle ``(3,)``, library frame) turns
            the map, and the render gets ``_rROW`` in its name.
        brdf, l_max, tolerance: the :class:`~torch_sh.shading.DeferredShader`'s
            (``l_max`` caps the specular orders; the diffuse term reads the map's
            irradiance, the shader's default under an Environment).
        fixed_roughness: keys of ``brdf`` (material ids; None for a single BRDF) whose
            GGX roughness is the BRDF's own even where a G-buffer has a roughness
            channel; elsewhere the channel, per pixel, wins (the shader's rule).
        exposure: the PNG previews' exposure, one for every render (so that renders
            compare by eye), > 0; None: each render's own, its median lit pixel at 0.18.
        load_map: ``text -> (pixels, layout, path)`` (default
            :func:`torch_sh.io.load_envmap`); its exceptions are the map's jobs' failures.
        validate: ``(path, GBuffer) -> None``, raising for a G-buffer these jobs cannot
            shade (its jobs fail).
        parameters: what else defines the renders (recorded, compared on resume).
        workers: DataLoader worker processes decoding G-buffers (0: this process).
        batch_size: G-buffer items of one size shaded together.
        maps_per_pass: Environments held at once (each G-buffer is read once per pass);
            None: :func:`choose_maps_per_pass` of the run's size.
        overwrite: replace existing files that no matching record accounts for.
        progress: ``total -> context manager with .update(n)`` (rank 0 only).
        plan_sample: inputs searched for each material's planning G-buffer.

    Names: map folders and output names are the stems made distinct by
    :func:`unique_names` (``NAME_bK`` for item K of a batched ``.pt``). Raises ValueError
    (nothing written) for unsafe outputs or when every job failed; returns the summary
    otherwise (``exit_code`` 1 where some jobs failed).
    """
    from ...shading import DeferredShader

    for name, v, lo in (("workers", workers, 0), ("batch_size", batch_size, 1),
                        ("maps_per_pass", 1 if maps_per_pass is None else maps_per_pass, 1),
                        ("plan_sample", plan_sample, 0)):
        if isinstance(v, bool) or not isinstance(v, int) or v < lo:
            raise ValueError(f"{name} must be an int >= {lo}, got {v!r}")
    _check_workers(workers)
    if not gbuffers or not maps:
        raise ValueError(f"nothing to relight: {len(gbuffers)} G-buffer(s), {len(maps)} map(s)")
    device = check_device(device)
    if exposure is not None and (isinstance(exposure, bool) or not isinstance(
            exposure, (int, float)) or not math.isfinite(exposure) or exposure <= 0):
        raise ValueError(f"exposure must be a finite number > 0 or None, got {exposure!r}")
    table = brdf if isinstance(brdf, dict) else {None: brdf}
    if any(k not in table or table[k] is None for k in fixed_roughness):
        raise ValueError(f"fixed_roughness names keys of brdf, got {list(fixed_roughness)} "
                         f"for brdf keys {list(table)}")
    roughness = {k: float(table[k].roughness) for k in fixed_roughness
                 if hasattr(table[k], "roughness")}
    shader = DeferredShader(brdf=brdf, l_max=l_max, tolerance=tolerance)
    # l_max caps the planner's SH orders only: the diffuse term keeps the shader's default
    # under an Environment, the map's irradiance (exact clamped cosine, clamped at 0)
    shader.diffuse_l_max = None
    group = _Group(device)
    if maps_per_pass is None:
        n_g = len(gbuffers) if jobs is None else len({j[0] for j in jobs})
        maps_per_pass = choose_maps_per_pass(n_g, len(maps), group.world)
    run = _Relight(group, [str(g) for g in gbuffers], [str(m) for m in maps], Path(out),
                   shader, jobs, load_map, validate, channels, camera, parameters or {},
                   workers, batch_size, maps_per_pass, overwrite, png, device,
                   progress, plan_sample, brdf, roughness, exposure)
    return run.run()


#: Time to build a map's Environment and plan its materials, over the time to decode one
#: G-buffer (measured: ~2 s vs ~0.06 s at 512 x 512, benchmarks/results/relight_scale.md).
PLAN_OVER_READ = 32.0


#: Most maps (Environments, prefiltered chains, plans) a pass holds.
MAX_MAPS_PER_PASS = 16


def choose_maps_per_pass(n_gbuffers: int, n_maps: int, world_size: int) -> int:
    """Maps per pass of a run, ``k``: each G-buffer is decoded once per pass (``G·M/k``
    reads) and each rank sets up the maps of the passes its block meets (about ``k`` more
    than its share: ``(P − 1)·k`` duplicated map set-ups). Minimising ``G·M/k · t_read +
    (P − 1)·k · t_plan`` gives ``k = sqrt(G·M / ((P − 1)·PLAN_OVER_READ))``, clamped to
    ``[1, MAX_MAPS_PER_PASS]`` (one process: the cap)."""
    if world_size <= 1:
        return MAX_MAPS_PER_PASS
    k = math.sqrt(n_gbuffers * n_maps / ((world_size - 1) * PLAN_OVER_READ))
    return max(1, min(MAX_MAPS_PER_PASS, round(k)))


class _Relight:
    def __init__(self, group, gbuffers, maps, out, shader, jobs, load_map, validate, channels,
                 camera, parameters, workers, batch_size, maps_per_pass, overwrite, png,
                 device, progress, plan_sample, brdf, roughness, exposure=None):
        self.g, self.gbuffers, self.maps, self.out = group, gbuffers, maps, out
        self.shader = shader.to(device)
        self.load_map = load_map or _default_load_map
        self.validate, self.channels, self.camera = validate, channels, camera
        self.workers, self.batch_size, self.per_pass = workers, batch_size, maps_per_pass
        self.overwrite, self.png, self.device = overwrite, png, device
        self.progress, self.plan_sample, self.roughness = progress, plan_sample, roughness
        self.exposure = exposure
        self.warned: set = set()  # the shader's warnings, once per map
        self.keys = [] if brdf is None else list(brdf) if isinstance(brdf, dict) else [None]
        self.params = {**parameters, "png": png, **({"fixed_roughness": {
            str(k): v for k, v in roughness.items()}} if roughness else {})}
        self.phash = _params_hash(self.params)
        self.jobs = jobs if jobs is not None else [
            (gi, mi, None, None) for gi in range(len(gbuffers)) for mi in range(len(maps))]
        self.timer = _Timer()
        self.written, self.failures, self.staged = 0, [], 0
        self.lock, self.stage, self.old_stages = None, None, []
        self.maps_cache: dict = {}
        self._stamps: dict = {}
        self.fail_after = _fail_after()

    # -- planning the outputs
    def _names(self):
        G, P, r = len(self.gbuffers), self.g.world, self.g.rank
        mine = {i: _batch_size(self.gbuffers[i]) for i in range(r, G, P)}
        self.B = [1] * G
        for part in self.g.gather(mine):
            for i, b in part.items():
                self.B[i] = b
        g_names = unique_names(output_stems(self.gbuffers, "gbuffer"))
        self.m_names = unique_names(output_stems(self.maps, "map", _RESERVED))
        # an empty batch still gets a name: its jobs fail, named, when it is read
        items = [(gi, k) for gi in range(G) for k in range(max(self.B[gi], 1))]
        names = unique_names([g_names[gi] if self.B[gi] <= 1 else f"{g_names[gi]}_b{k}"
                              for gi, k in items])
        self.item_names = {}
        for (gi, _), n in zip(items, names):
            self.item_names.setdefault(gi, []).append(n)

    def _units(self) -> list:
        units: dict = {}
        seen: dict = {}
        for gi, mi, rot, row in self.jobs:
            stems = [f"{self.m_names[mi]}/{n}" + ("" if rot is None else f"_r{row}")
                     for n in self.item_names[gi]]
            for s in stems:
                key = s.casefold()
                if key in seen:
                    raise ValueError(f"two outputs would both be written to "
                                     f"{self.out / s}.exr ({seen[key]} and {s})")
                seen[key] = s
            c = mi // self.per_pass
            units.setdefault((c, gi), _Unit(c, gi, [])).jobs.append((mi, rot, row, stems))
        return [units[k] for k in sorted(units)]

    def _shard(self, units: list) -> list:
        """Contiguous blocks of the sorted units, balanced by output count."""
        w = [sum(len(j[3]) for j in u.jobs) for u in units]
        total, start, mine = max(sum(w), 1), 0, []
        for u, wu in zip(units, w):
            if min(int((start + wu / 2) * self.g.world / total), self.g.world - 1) == self.g.rank:
                mine.append(u)
            start += wu
        return mine

    def _read_state(self) -> tuple[dict, bool]:
        """Records of earlier runs by output stem, and whether a run with these parameters
        wrote into OUT before."""
        runs, records = _read_manifest(self.out / MANIFEST)
        same = any(r.get("params") == self.phash for r in runs)
        for entry in _journal_entries(self.out / _STATE):
            start = entry.get("start")
            if isinstance(start, dict):
                same |= start.get("params") == self.phash
                self.old_stages.append(start.get("stage"))
            else:
                _keep_newer(records, entry.get("written"))
        return records, same

    def _stamp(self, text: str) -> list | None:
        """``[size, mtime_ns]`` of an input file (a map's ``:LAYOUT`` dropped), None where
        missing: a record matches only the inputs it was rendered from."""
        if text not in self._stamps:
            try:
                st = os.stat(_split_layout(text)[0])
                self._stamps[text] = [st.st_size, st.st_mtime_ns]
            except OSError:
                self._stamps[text] = None
        return self._stamps[text]

    @staticmethod
    def _matches(out: Path, rec: dict, key: str) -> bool:
        """The file ``rec[key]`` is as the record left it (size, mtime)."""
        try:
            st = os.stat(out / rec[key])
            return (st.st_size, st.st_mtime_ns) == (rec[f"{key}_bytes"], rec[f"{key}_mtime_ns"])
        except (OSError, KeyError, TypeError):
            return False

    def _done(self, rec, gi: int, k: int, mi: int, rot) -> bool:
        if rec is None or rec.get("params") != self.phash:
            return False
        g, m = self.gbuffers[gi], self.maps[mi]
        want = (g, self._stamp(g), k, m, self._stamp(m), None if rot is None else rot.tolist())
        got = tuple(rec.get(key) for key in ("gbuffer", "gbuffer_stamp", "item", "map",
                                             "map_stamp", "rotation"))
        return got == want and all(self._matches(self.out, rec, key)
                                   for key in (("exr", "png") if self.png else ("exr",)))

    def _plan(self, units: list) -> tuple[int, str | None]:
        """Mark pending items; the first reason this rank's outputs cannot be written."""
        records, resumed = self._read_state()
        self.resumed = resumed
        exts = ("exr", "png") if self.png else ("exr",)
        # which record wrote each file: a file these parameters wrote, as its record left
        # it, is ours to replace (stale: its inputs changed); a file no record names is
        # ours when a run with these parameters wrote here before (killed between the
        # write and the record); other parameters' files, or files changed since, are not
        owner = {rec.get(k): rec for rec in records.values() for k in ("exr", "png")}

        def replaceable(f):
            rel = f.relative_to(self.out).as_posix()
            if self.overwrite:
                return True
            if rel in owner:
                rec = owner[rel]
                return rec.get("params") == self.phash and self._matches(
                    self.out, rec, rel.rsplit(".", 1)[1])
            return resumed

        error = _check_folder(self.out, self.out / MANIFEST) or _outside(self.out,
                                                                         self.out / _STATE)
        folders: dict = {}  # map folder -> why it cannot hold outputs (None: it can)
        reals: dict = {}  # resolved path -> the first map folder there
        real_of: dict = {}  # map folder -> its resolved path
        inputs = {os.path.realpath(_split_layout(x)[0]) for x in self.gbuffers + self.maps}
        skipped = 0
        for u in units:
            u.pending = []
            for mi, rot, _, stems in u.jobs:
                todo = []
                for k, s in enumerate(stems):
                    if self._done(records.get(s), u.g, k, mi, rot):
                        skipped += 1
                        continue
                    todo.append(k)
                    d, name = s.split("/")
                    if d not in folders:
                        folders[d] = _outside(self.out, self.out / d)
                        real_of[d] = real = os.path.realpath(self.out / d)
                        twin = reals.setdefault(real, d)
                        if twin != d and folders[d] is None:
                            folders[d] = (f"{self.out / d} and {self.out / twin} are one "
                                          f"folder ({real}): their outputs would collide")
                    error = error or folders[d]
                    for ext in exts:
                        f = self.out / f"{s}.{ext}"
                        if os.path.join(real_of[d], f"{name}.{ext}") in inputs:
                            error = error or (f"{f} is one of the inputs; choose another "
                                              f"--out")
                        error = error or _check_target(f, replaceable)
                u.pending.append(todo)
        return skipped, error

    # -- the run
    def run(self) -> RelightSummary:
        """Lock OUT (rank 0), plan and check every output, render. An error before the
        first write leaves OUT as it was found; after it, the renders journalled so far are
        kept, so that a restart resumes them. Empty folders this run made are removed."""
        made: list = []
        killed = False
        try:
            return self._run(made)
        except SimulatedKill:
            killed = True  # as if killed: nothing is cleaned up (the kernel drops a lock)
            raise
        finally:
            if self.lock is not None:
                self.lock.release(remove=not killed)
            if self.g.rank == 0 and not killed:
                _remove([], made)

    def _run(self, made: list) -> RelightSummary:
        t0 = time.perf_counter()
        error = None
        if self.g.rank == 0:  # one lock per run, held by rank 0 until every rank is done
            error = _check_folder(self.out, self.out / LOCK)
            if error is None:
                try:
                    _makedirs(self.out, made)
                    self.lock = _Lock(self.out)
                except (ValueError, OSError) as e:
                    error = _first_line(e)
        errors = [e for e in self.g.gather(error) if e]
        if errors:
            raise ValueError(errors[0])
        self._names()
        units = self._units()
        mine = self._shard(units)
        skipped, error = self._plan(mine)
        todo = sum(len(p) for u in mine for p in u.pending)
        folders = sorted({s.split("/")[0] for u in mine for (_, _, _, st), p in
                          zip(u.jobs, u.pending) for s in (st[k] for k in p)})
        info = self.g.gather({"error": error, "folders": folders, "run": secrets.token_hex(4)
                              + time.strftime("-%Y%m%dT%H%M%S")})
        errors = [i["error"] for i in info if i["error"]]
        if errors:
            raise ValueError(errors[0])
        self.run_id = info[0]["run"]
        if self.g.rank == 0:  # one rank makes the folders, the others wait for them
            for name in self.old_stages:  # staging folders of earlier (killed) runs
                if isinstance(name, str) and name.startswith("tmp-") and \
                        Path(name).name == name:
                    _clear_stage(self.out / _STATE / name)
            _makedirs(self.out / _STATE, made)
            for name in sorted({f for i in info for f in i["folders"]}):
                _makedirs(self.out / name, made)
        self.g.barrier()
        journal = self.out / _STATE / f"rank-{self.g.rank}.jsonl"
        new_journal = not journal.exists()
        self.stage = self.out / _STATE / f"tmp-{self.run_id}-{self.g.rank}"
        try:
            with open_journal(journal) as self.log:
                self._log({"start": {"run": self.run_id, "rank": self.g.rank,
                                     "world": self.g.world, "params": self.phash,
                                     "parameters": self.params, "stage": self.stage.name}})
                self.stage.mkdir()
                bar = self.progress(todo) if self.progress and self.g.rank == 0 else \
                    nullcontext()
                with bar as self.bar:
                    for chunk in sorted({u.chunk for u in mine}):
                        self._pass([u for u in mine if u.chunk == chunk
                                    and any(u.pending)])
        except Exception as e:  # a run-level error (disk full, ...): keep what is recorded
            _clear_stage(self.stage)
            if not self.written:
                if new_journal:
                    journal.unlink(missing_ok=True)
            elif isinstance(e, OSError):
                raise OSError(f"{_first_line(e)}; the {self.written} render(s) written are "
                              f"kept and journalled in {self.out / _STATE}: run the same "
                              f"command again to resume") from e
            raise
        _clear_stage(self.stage)
        stats = {"rank": self.g.rank, "outputs": self.written, "wall": time.perf_counter() - t0,
                 "peak_rss_mib": round(_peak_rss_mib(), 1), "cpu": round(_cpu_seconds(), 3),
                 **{k: round(v, 4) for k, v in self.timer.items()}}
        parts = self.g.gather({"written": self.written, "skipped": skipped,
                               "failed": self.failures, "stats": stats,
                               "journal": str(journal) if new_journal else None})
        written = sum(p["written"] for p in parts)
        skipped = sum(p["skipped"] for p in parts)
        failed = sorted((f for p in parts for f in p["failed"]), key=lambda f: f["order"])
        if failed and not written and not skipped:  # nothing could be done: a failed run
            if self.g.rank == 0:  # leaves OUT as it found it (its folders: by run())
                _remove([p["journal"] for p in parts if p["journal"]], [])
            raise ValueError(failed[0]["error"])
        summary = RelightSummary(self.out, written + skipped + sum(len(f["outputs"])
                                                                  for f in failed),
                                 written, skipped, failed, sum(self.B), self.m_names,
                                 time.perf_counter() - t0, [p["stats"] for p in parts],
                                 self.g.world)
        if self.g.rank == 0:
            self._merge(summary)
        self.g.barrier()
        return summary

    def _merge(self, s: RelightSummary) -> None:
        """Rank 0: earlier manifest + every journal → ``OUT/manifest.json``; journals
        removed once merged."""
        man = self.out / MANIFEST
        runs, records = _read_manifest(man)
        journals = sorted((self.out / _STATE).glob("rank-*.jsonl"))
        for entry in _journal_entries(self.out / _STATE):
            _keep_newer(records, entry.get("written"))
        runs = [r for r in runs if r["id"] != self.run_id] + [{
            "id": self.run_id, "params": self.phash, "parameters": self.params,
            "world_size": s.world_size, "written": s.written, "skipped": s.skipped,
            "failed": len(s.failed), "seconds": round(s.seconds, 3), "per_rank": s.per_rank}]
        failed = [{k: v for k, v in f.items() if k != "order"} for f in s.failed]
        data = {"version": 1, "command": "relight", "outputs": s.outputs,
                "complete": not s.failed, "parameters": self.params, "runs": runs,
                "failed": failed, "written": [records[k] for k in sorted(records)]}
        write_text(man, json.dumps(data, indent=1))
        for j in journals:
            j.unlink()
        try:
            (self.out / _STATE).rmdir()
        except OSError:
            pass

    def _log(self, entry: dict) -> None:
        self.log.write(json.dumps(entry) + "\n")
        self.log.flush()

    def _fail(self, u: _Unit, jobs: list, error: str) -> None:
        """Record the failure of ``jobs`` of unit ``u``; the message names the G-buffer
        where it names no input."""
        for mi, rot, row, stems, todo in jobs:
            g, m = self.gbuffers[u.g], None if mi is None else self.maps[mi]
            if not any(x and _split_layout(x)[0] in error for x in (g, m)):
                error = f"{g}: {error}"
            f = {"gbuffer": g, "map": m,
                 "rotation": None if rot is None else rot.tolist(),
                 "outputs": [f"{stems[k]}.exr" for k in todo], "error": error,
                 "order": (u.chunk, u.g, -1 if mi is None else mi, row or 0)}
            self.failures.append(f)
            self._log({"failed": {k: v for k, v in f.items() if k != "order"},
                       "run": self.run_id})
            self.bar.update(len(todo)) if hasattr(self.bar, "update") else None

    # -- one pass: the maps of one chunk
    def _pass(self, units: list) -> None:
        self.envs: dict = {}
        self.methods: dict = {}
        entries = [(i, self.gbuffers[u.g]) for i, u in enumerate(units)]
        buffered: dict = {}
        it = iter(_loader(_Reader(entries, self.channels, self.camera,
                                  roughness=self.roughness), self.workers))
        while True:
            with self.timer("read"):
                item = next(it, None)
            if item is None:
                break
            u = units[item["index"]]
            jobs = [(mi, rot, row, stems, todo) for (mi, rot, row, stems), todo
                    in zip(u.jobs, u.pending) if todo]
            error = item.get("error") or self._check(u, item["gbuffer"])
            if error:
                self._fail(u, jobs, error)
                continue
            sig = tuple((k, tuple(v.shape[1:]), v.dtype) for k, v in
                        sorted(item["gbuffer"].items()))
            buffered.setdefault(sig, []).append((u, jobs, item["gbuffer"]))
            if sum(v["normal"].shape[0] for _, _, v in buffered[sig]) >= self.batch_size:
                self._shade_batch(buffered.pop(sig))
            elif sum(map(len, buffered.values())) > 4 * self.batch_size:  # many sizes:
                self._shade_batch(buffered.pop(max(buffered, key=lambda k: len(buffered[k]))))
        for batch in buffered.values():
            self._shade_batch(batch)

    def _check(self, u: _Unit, data: dict) -> str | None:
        from ...shading import GBuffer

        n = data["normal"]
        if n.shape[0] == 0 or n.shape[-1] == 0 or n.shape[-2] == 0:
            return (f"{self.gbuffers[u.g]}: nothing to render (normal of shape "
                    f"{tuple(n.shape)}: an empty batch or image)")
        b = n.shape[0]
        if b != self.B[u.g]:
            return (f"{self.gbuffers[u.g]}: holds {b} item(s), {self.B[u.g]} when the run "
                    f"was planned (the file changed)")
        if self.validate is not None:
            try:
                self.validate(self.gbuffers[u.g], GBuffer(**data))
            except Exception as e:
                return _first_line(e)
        return None

    def _environment(self, mi: int, dtype):
        """The Environment of map ``mi`` in ``dtype`` (one per map, dtype and pass), or the
        error text of its map."""
        from ...environment import Environment

        key = (mi, dtype)
        if key not in self.envs:
            self._phase(f"reading {Path(self.maps[mi]).name}")
            with self.timer("maps"):
                try:
                    if mi not in self.maps_cache:
                        self.maps_cache.clear()  # one map's pixels held at a time
                        self.maps_cache[mi] = self.load_map(self.maps[mi])
                    px, layout, path = self.maps_cache[mi]
                    try:
                        self.envs[key] = Environment(px.to(self.device, dtype), layout)
                    except ValueError as e:  # (a map of any size relights: below 8 rows
                        # its chain gets an 8-row base) negative or NaN radiance, ...
                        raise ValueError(f"{path}: {_first_line(e)}") from None
                except Exception as e:
                    self.envs[key] = _first_line(e)
            self._phase(f"rendering under {Path(self.maps[mi]).name}")
        return self.envs[key]

    def _phase(self, text: str) -> None:
        """What the run does now, shown beside the progress bar (reading a map and planning
        its materials take seconds each before the first render of the map)."""
        bar = getattr(self, "bar", None)
        if hasattr(bar, "set_postfix_str"):
            bar.set_postfix_str(text)

    # -- per-material methods, planned once per (map, material) on a canonical G-buffer
    def _planner(self, key):
        """The planning G-buffer of material ``key``: the first of the first
        ``plan_sample`` inputs with glossy pixels of it (its other glossy pixels turned
        off), or None."""
        from ...shading import GBuffer

        if not hasattr(self, "_sample"):
            self._sample, self._planners = [], {}
        if key in self._planners:
            return self._planners[key]
        found = None
        for i in range(min(self.plan_sample, len(self.gbuffers))):
            if i >= len(self._sample):
                try:
                    data = _read_fields(self.gbuffers[i], self.channels, self.camera, 0.8,
                                        self.roughness)
                    gb = GBuffer(**data)
                    if self.validate is not None:
                        self.validate(self.gbuffers[i], gb)
                    gb = GBuffer(**{k: v.to(self.device) for k, v in data.items()})
                except Exception:
                    gb = None
                self._sample.append(gb)
            gb = self._sample[i]
            if gb is None or gb.specular is None:
                continue
            sel = (gb.specular != 0).any(1, keepdim=True) & (gb.normal != 0).any(1, keepdim=True)
            if gb.mask is not None:
                sel &= gb.mask
            if key is not None:
                if gb.material is None:
                    continue
                sel &= gb.material == key
            if bool(sel.any()):
                found = replace(gb, specular=torch.where(sel, gb.specular, 0))
                break
        self._planners[key] = found
        return found

    def _method(self, mi: int, key):
        """The cached MaterialPlan of material ``key`` under map ``mi`` (None: no planning
        G-buffer holds the material; plan it per G-buffer)."""
        if (mi, key) not in self.methods:
            pg = self._planner(key)
            if pg is None:
                self.methods[(mi, key)] = None
            else:
                env = self._environment(mi, pg.normal.dtype)
                if isinstance(env, str):
                    raise ValueError(env)
                self._phase(f"planning {Path(self.maps[mi]).name}" + (
                    "" if key is None else f", material {key}"))
                with self.timer("plan"):
                    self.methods[(mi, key)] = self.shader.plan(pg, env).specular.methods[key]
                self._phase(f"rendering under {Path(self.maps[mi]).name}")
        return self.methods[(mi, key)]

    def _with_methods(self, plan, mi: int, gb, env):
        """``plan`` (tiles and groups of ``gb``) with the methods of its materials."""
        if plan.specular is None:
            return plan
        methods = {}
        for key in dict.fromkeys(g.material for g in plan.specular.groups):
            mp = self._method(mi, key)
            if mp is None:  # no canonical planning G-buffer: plan it on this one
                own = gb if key is None else replace(
                    gb, specular=torch.where(gb.material == key, gb.specular, 0))
                with self.timer("plan"):
                    mp = self.shader.plan(own, env).specular.methods[key]
            methods[key] = mp
        return replace(plan, specular=replace(plan.specular, methods=methods))

    # -- shading and writing
    def _shade_batch(self, batch: list) -> None:
        from ...data import collate_gbuffers
        from ...rotation import rotation_from_axis_angle
        from ...shading import GBuffer

        try:
            fields_ = collate_gbuffers([{"gbuffer": d, "path": self.gbuffers[u.g], "name": ""}
                                        for u, _, d in batch])["gbuffer"]
            gb = GBuffer(**{k: v.to(self.device) for k, v in fields_.items()})
            with self.timer("plan"):
                plan = self.shader.plan(gb)
        except Exception as e:  # a G-buffer that cannot be shaded: find which, one by one
            if len(batch) > 1:
                for one in batch:
                    self._shade_batch([one])
            else:
                self._fail(batch[0][0], batch[0][1], _first_line(e))
            return
        groups: dict = {}  # jobs by (map, rotation): the rows each needs
        r0 = 0
        for u, jobs, d in batch:
            for job in jobs:
                key = (job[0], None if job[1] is None else job[2])
                groups.setdefault(key, []).append((u, job, r0))
            r0 += d["normal"].shape[0]
        for (mi, _), members in sorted(groups.items(), key=lambda kv: kv[0][0]):
            env = self._environment(mi, gb.normal.dtype)
            if isinstance(env, str):
                for u, job, _ in members:
                    self._fail(u, [job], env)
                continue
            rot = members[0][1][1]
            R = None if rot is None else rotation_from_axis_angle(rot.double())
            sel = [r0 + k for _, job, r0 in members for k in job[4]]
            try:  # a material without a canonical plan is planned per G-buffer: row by row
                per_row = self._method_missing(plan, mi)
            except Exception as e:
                for u, job, _ in members:
                    self._fail(u, [job], _first_line(e))
                continue
            chunks, done = ([[r] for r in sel] if per_row else [sel]), {}
            while chunks:
                rs = chunks.pop(0)
                try:
                    done.update(zip(rs, self._shade(gb, plan, rs, mi, env, R)))
                except Exception as e:  # a G-buffer that cannot be shaded: its jobs'
                    if len(rs) > 1:  # failure; find which, one row at a time
                        chunks = [[r] for r in rs] + chunks
                        continue
                    for u, job, r0 in members:
                        if r0 <= rs[0] < r0 + self.B[u.g]:
                            self._fail(u, [job[:4] + ([rs[0] - r0],)], _first_line(e))
            for u, job, r0 in members:
                for k in job[4]:
                    if r0 + k in done:
                        self._write(u, job, k, done[r0 + k])

    def _method_missing(self, plan, mi: int) -> bool:
        if plan.specular is None:
            return False
        return any(self._method(mi, g.material) is None for g in plan.specular.groups)

    def _shade(self, gb, plan, rows: list, mi: int, env, R) -> Tensor:
        from ...shading import GBuffer

        if rows != list(range(gb.batch)) or R is not None:
            idx = torch.tensor(rows, device=self.device)
            sub = {f.name: getattr(gb, f.name).index_select(0, idx) for f in fields(gb)
                   if getattr(gb, f.name) is not None}
            if R is not None:  # the map turned by R = the G-buffer turned by Rᵀ
                Rt = R.to(self.device, gb.normal.dtype)
                for k in ("normal", "view", "position", "tangent"):
                    if k in sub:
                        v = sub[k]
                        turned = torch.einsum("ji,bjhw->bihw", Rt, v[:, :3])
                        sub[k] = torch.cat([turned, v[:, 3:]], 1)
            gb = GBuffer(**sub)
            with self.timer("plan"):
                plan = self.shader.plan(gb)
        plan = self._with_methods(plan, mi, gb, env)
        with self.timer("shade"), torch.no_grad(), warnings.catch_warnings(record=True) as seen:
            warnings.simplefilter("always")
            self.shader._warned.clear()  # its once-per-shader warnings: once per map here
            img = self.shader(gb, env, plan=plan).cpu()
        for w in seen:  # the shader's warnings ("tolerance cannot be met") name the map
            text = f"{self.maps[mi]}: {w.message}"
            if text not in self.warned:
                self.warned.add(text)
                warnings.warn(text, w.category, stacklevel=2)
        return img

    def _write(self, u: _Unit, job, k: int, img: Tensor) -> None:
        """Write one render: to this rank's staging folder, then renamed into place (so a
        killed run leaves temporary files only there), then journalled. An image the
        writers refuse is the job's failure; anything else (disk full) is the run's."""
        from ... import io

        mi, rot, row, stems, _ = job
        exts = ("exr", "png") if self.png else ("exr",)
        self.staged += 1
        staged = {e: self.stage / f"{self.staged}.{e}" for e in exts}
        with self.timer("write"):
            try:
                io.write_exr(staged["exr"], img)
                if self.png:
                    io.write_png(staged["png"], img, exposure=_auto_exposure(img)
                                 if self.exposure is None else self.exposure)
            except ValueError as e:
                for f in staged.values():
                    f.unlink(missing_ok=True)
                self._fail(u, [job[:4] + ([k],)], _first_line(e))
                return
            sha = _sha256(staged["exr"])
            g, m = self.gbuffers[u.g], self.maps[mi]
            rec = {"stem": stems[k], "exr": f"{stems[k]}.exr", "gbuffer": g,
                   "gbuffer_stamp": self._stamp(g), "item": k, "map": m,
                   "map_stamp": self._stamp(m),
                   "rotation": None if rot is None else rot.tolist(), "sha256": sha,
                   "params": self.phash, "rank": self.g.rank, "run": self.run_id}
            with uninterrupted():  # a Ctrl-C: after the record, not between rename and it
                for e in exts:
                    os.replace(staged[e], self.out / f"{stems[k]}.{e}")
                for e in exts:
                    st = os.stat(self.out / f"{stems[k]}.{e}")
                    rec[e], rec[f"{e}_bytes"], rec[f"{e}_mtime_ns"] = \
                        f"{stems[k]}.{e}", st.st_size, st.st_mtime_ns
                self._log({"written": rec})
        self.written += 1
        if hasattr(self.bar, "update"):
            self.bar.update(1)
        if self.fail_after is not None and self.written >= self.fail_after:
            raise SimulatedKill(f"{FAIL_AFTER_ENV}={self.fail_after}: stopped after "
                                f"{self.written} output(s)")


def _default_load_map(text: str):
    from ...io import load_envmap

    path, layout = _split_layout(text)
    env = load_envmap(path, layout)
    return env.pixels, env.layout, path
