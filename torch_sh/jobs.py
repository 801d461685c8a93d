"""Dataset-scale jobs: relight G-buffer sets under map sets, estimate lighting from images.

* :func:`relight_dataset` renders every ``(G-buffer, map)`` job of a set (all pairs, or a
  job list from :func:`read_job_list`) to ``OUT/MAP/NAME.exr`` (and ``.png``): sharded,
  resumable, with a manifest.
* :func:`estimate_lighting` fits diffuse SH lighting to linear images rendered from known
  G-buffers, per image or shared by all of them (:func:`normal_equations`,
  :func:`solve_lighting`).
* :func:`expand_inputs` (folders, globs, files) and :func:`unique_names` build the inputs
  and the output names.

Distribution. Under ``torchrun`` (``WORLD_SIZE > 1`` in the environment) the process group
is initialised here — gloo, or nccl when ``device`` is CUDA — unless the caller already did;
nothing is initialised otherwise. Relighting shards its sorted list of *units* (one G-buffer
under one pass of at most ``maps_per_pass`` maps) into contiguous blocks balanced by output
count, so every output is rendered by exactly one rank, each G-buffer is read once per pass
and each rank builds the Environments of only the maps it meets. Estimation shards pairs by
``index % world_size``; a shared fit all-reduces the normal equations ``AᵀA``, ``Aᵀb``
(float64 sums: the same solution as one process up to summation order).

Determinism. A render depends on its inputs and parameters only, never on the rank, the
batch it was shaded in or the order of the run: G-buffers of one size are shaded as a batch
(bitwise the same as one by one), and the shader's per-material methods — the costly part
of :meth:`~torch_sh.shading.DeferredShader.plan` (1–5 s per material and map), and the only
part of a plan that is valid for another G-buffer (its tiles and pixel groups are not) —
are planned once per ``(map, material)`` on the first of the first ``plan_sample`` inputs
(in input order) that holds the material, on every rank alike; a material found in none of
them is planned on each G-buffer that holds it.

Safety. A run holds an exclusive lock on ``OUT`` (``OUT/.torch_sh.lock``, naming its
holder; a second run into it is refused). Output names are input stems (:func:`output_stems`:
``..``, ``.``, empty and OUT's own bookkeeping names become ``map-N`` / ``gbuffer-N``), and
every output folder is checked to resolve inside ``OUT`` before anything is written.

Resumability. Outputs are written atomically: into the run's staging folder
(``OUT/.torch_sh/tmp-RUN-R``), then renamed into place. Each rank appends a record per
output (paths, sizes, mtimes, sha256 of the EXR, parameters) to
``OUT/.torch_sh/rank-R.jsonl``, and rank 0 merges them into ``OUT/manifest.json`` once every
rank is done. A killed run's staging folder (named in its journal) is emptied by the next
run; nothing else is removed but files and empty folders a run made itself. A restarted
run skips every output whose record matches its job, parameters, inputs and file (sizes
and mtimes) and renders the rest. An existing file is replaced when these parameters
wrote it and it is as its record left it (stale: its inputs changed), when no record
names it but a run with these parameters wrote into ``OUT`` before (killed between the
write and the record), or with ``overwrite``; otherwise (other parameters, changed since
written, not ours) it is refused. Inputs that cannot be read or shaded are failures of
their jobs: recorded with the file's name, reported, the rest completed (exit status 1).
A run-level error (disk full) keeps the renders journalled so far. Set
``TORCH_SH_FAIL_AFTER=k`` to stop a process after ``k`` outputs as if it had been killed
(tests).
"""

from __future__ import annotations

import atexit
import fcntl
import glob as _glob
import hashlib
import json
import math
import os
import resource
import secrets
import socket
import stat
import sys
import time
import warnings
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field, fields, replace
from datetime import timedelta
from pathlib import Path

import torch
from torch import Tensor

from ._atomic import atomic_open, open_journal, write_text
from ._checks import check_choice, check_l_max
from .estimate import (  # noqa: F401 (re-exported: the fit moved there)
    KERNELS,
    coverage_warning,
    diffuse_design,
    normal_equations,
    solve_lighting,
)

__all__ = ["expand_inputs", "unique_names", "output_stems", "check_stem", "check_device",
           "read_job_list", "relight_dataset", "RelightSummary", "estimate_lighting", "max_workers",
           "EstimateSummary", "estimate_environment", "expand_images", "pair_gbuffers",
           "estimate_names",
           "diffuse_design", "normal_equations", "solve_lighting", "choose_maps_per_pass",
           "SimulatedKill", "FAIL_AFTER_ENV", "MANIFEST", "LOCK", "KERNELS"]

LAYOUTS = ("latlong", "angular", "cube")
GBUFFER_SUFFIXES = (".exr", ".pt")
MAP_SUFFIXES = (".exr", ".hdr")
#: Environment variable of the test hook: stop after this many outputs, as if killed.
FAIL_AFTER_ENV = "TORCH_SH_FAIL_AFTER"
#: The merged manifest, in the output folder; per-rank journals live in ``.torch_sh/``.
MANIFEST = "manifest.json"
_STATE = ".torch_sh"
#: The lock file of a relight run in its output folder (:class:`_Lock`).
LOCK = ".torch_sh.lock"
#: Names no map folder may take: the output folder's own bookkeeping.
_RESERVED = frozenset(n.casefold() for n in (MANIFEST, _STATE, LOCK))


class SimulatedKill(BaseException):
    """Raised by the ``TORCH_SH_FAIL_AFTER`` hook: like a kill, it is no ``Exception``, so
    nothing written is cleaned up."""


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


# ----------------------------------------------------------------------------- inputs
def _split_layout(text: str) -> tuple[str, str | None]:
    """``PATH:LAYOUT`` → (PATH, LAYOUT) where LAYOUT is a layout name and the whole text is
    not an existing file (``C:\\maps\\a.hdr`` stays a path)."""
    head, sep, tail = text.rpartition(":")
    if sep and tail in LAYOUTS and not Path(text).is_file():
        return head, tail
    return text, None


def expand_inputs(items, suffixes=GBUFFER_SUFFIXES, what: str = "input") -> list[str]:
    """Paths of ``items``, in order: an existing file as given; a folder → its files whose
    suffix is in ``suffixes`` (sorted); a text with ``*``, ``?`` or ``[`` → its sorted glob
    matches; anything else as given (a missing file is its jobs' failure, not the run's).
    A ``:LAYOUT`` suffix (maps) is kept on every path it expands to. Raises ValueError for
    a folder or pattern that yields no file."""
    paths = []
    for item in items:
        text = str(item)
        head, layout = _split_layout(text)
        tail = f":{layout}" if layout else ""
        p = Path(head)
        if p.is_file():
            found = [head]
        elif p.is_dir():
            found = sorted(str(q) for q in p.iterdir()
                           if q.is_file() and q.suffix.lower() in suffixes)
            if not found:
                raise ValueError(f"{what} folder {head} holds no {'/'.join(suffixes)} files")
        elif any(c in head for c in "*?["):
            found = sorted(q for q in _glob.glob(head) if Path(q).is_file())
            if not found:
                raise ValueError(f"{what} pattern {head!r} matches no file")
        else:
            found = [head]
        paths += [q + tail for q in found]
    return paths


def unique_names(names: list[str]) -> list[str]:
    """Names made distinct (case folded): every name shared by several entries gets
    ``-N``, N its 1-based position, repeated until none is shared."""
    names = list(names)
    for _ in range(len(names) + 1):
        keys = [n.casefold() for n in names]
        counts: dict = {}
        for k in keys:
            counts[k] = counts.get(k, 0) + 1
        if all(c == 1 for c in counts.values()):
            return names
        names = [f"{n}-{i + 1}" if counts[k] > 1 else n for i, (n, k) in enumerate(zip(names,
                                                                                      keys))]
    return [str(i + 1) for i in range(len(names))]  # unreachable in practice


def output_stems(paths, kind: str, reserved=frozenset()) -> list[str]:
    """Output names of input files: each path's stem, except that a stem no file name can
    safely carry — empty, ``.`` or ``..`` (the files ``..exr``, ``...exr``), or one of
    ``reserved`` (case folded) — becomes ``{kind}-{i}``, ``i`` its 1-based position. Not
    yet distinct: :func:`unique_names` does that."""
    stems = [Path(_split_layout(str(p))[0]).stem for p in paths]
    return [f"{kind}-{i}" if s in ("", ".", "..") or s.casefold() in reserved else s
            for i, s in enumerate(stems, 1)]


def check_device(device) -> torch.device:
    """``device`` as a :class:`torch.device` the jobs can shade on: ``cpu``, or ``cuda`` /
    ``cuda:N`` where this torch has CUDA and that device. Raises ValueError otherwise."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError):
        dev = None
    if dev is None or dev.type not in ("cpu", "cuda"):
        raise ValueError(f"device must be cpu, cuda or cuda:N, got {str(device)!r}")
    if dev.type == "cuda":
        n = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if n == 0:
            built = "with" if torch.backends.cuda.is_built() else "without"
            raise ValueError(f"device {str(device)!r}: no CUDA device here (this torch "
                             f"{torch.__version__} is built {built} CUDA); use cpu")
        if dev.index is not None and dev.index >= n:
            raise ValueError(f"device {str(device)!r}: this machine has {n} CUDA "
                             f"device(s), cuda:0 to cuda:{n - 1}")
    return dev


def check_stem(name, what: str = "name") -> str:
    """``name`` if it can be a file stem inside an output folder: a non-empty str, not
    ``.`` or ``..``, without a path separator or NUL. Raises ValueError otherwise."""
    seps = {"/", "\0", os.sep} | ({os.altsep} if os.altsep else set())
    if not isinstance(name, str) or name in ("", ".", "..") or any(c in name for c in seps):
        raise ValueError(f"{what} must be a file stem (a name, not a path; not '', '.' or "
                         f"'..'), got {name!r}")
    return name


def read_job_list(csv_path, gbuffers=()) -> tuple[list[str], list[str], list[tuple]]:
    """A job list CSV (:func:`torch_sh.data.read_manifest`: rows ``gbuffer,map,rotation``)
    → ``(gbuffers, maps, jobs)``: the G-buffer paths (``gbuffers`` first, then the CSV's
    paths in order of appearance), the distinct maps in order of appearance, and
    ``(g, m, rotation or None, row)`` per job (indices into those lists; ``row`` its
    1-based position). Integer G-buffer entries index ``gbuffers``. Raises ValueError for
    an index out of range or a job listed twice."""
    from .data import read_manifest

    gbs, maps = [str(g) for g in gbuffers], []
    g_of = {g: i for i, g in reversed(list(enumerate(gbs)))}
    m_of: dict = {}
    jobs, seen = [], {}
    for row, (g, m, rot) in enumerate(read_manifest(csv_path), 1):
        if isinstance(g, int):
            if g >= len(gbuffers):
                raise ValueError(f"{csv_path}: job {row} names G-buffer {g}, but "
                                 f"{len(gbuffers)} G-buffer(s) are given")
        else:
            if g not in g_of:
                g_of[g] = len(gbs)
                gbs.append(g)
            g = g_of[g]
        if m not in m_of:
            m_of[m] = len(maps)
            maps.append(m)
        key = (g, m_of[m], None if rot is None else tuple(rot.tolist()))
        if key in seen:
            raise ValueError(f"{csv_path}: jobs {seen[key]} and {row} are the same "
                             f"(G-buffer, map, rotation)")
        seen[key] = row
        jobs.append((g, m_of[m], rot, row))
    return gbs, maps, jobs


# ----------------------------------------------------------------------------- reading
def prepare_gbuffer(fields_: dict, default_albedo: float | None,
                    roughness: dict | None = None) -> dict:
    """G-buffer fields as shaded: half types → float32; no albedo → ``default_albedo``
    grey (None: left absent); ``roughness`` ``{material id: r}`` (``{None: r}``: every
    pixel) replaces the file's roughness channel at those pixels by ``r``."""
    out = {}
    for k, v in fields_.items():
        if v.is_floating_point() and v.dtype not in (torch.float32, torch.float64):
            v = v.float()
        out[k] = v
    if out.get("albedo") is None and default_albedo is not None and "normal" in out:
        out["albedo"] = torch.full_like(out["normal"], default_albedo)
    if roughness and "roughness" in out:
        r = out["roughness"]
        if None in roughness:
            r = torch.full_like(r, roughness[None])
        elif "material" in out:
            for key, value in roughness.items():
                r = torch.where(out["material"] == key, torch.full_like(r, value), r)
        out["roughness"] = r
    return out


def _read_fields(path: str, channels, camera, default_albedo, roughness=None) -> dict:
    from .data import read_gbuffer

    gb = read_gbuffer(path, channels, camera(path) if callable(camera) else camera)
    return prepare_gbuffer({f.name: getattr(gb, f.name) for f in fields(gb)
                            if getattr(gb, f.name) is not None}, default_albedo, roughness)


class _Reader(torch.utils.data.Dataset):
    """``(index, path)`` entries → ``{"index", "path", "gbuffer"}`` or ``{"index", "path",
    "error"}``: a file that cannot be read is an item, not an exception, so that a
    DataLoader worker never stops the run."""

    def __init__(self, entries, channels, camera, default_albedo=0.8, images=None,
                 roughness=None):
        self.entries, self.channels, self.camera = list(entries), channels, camera
        self.default_albedo, self.images, self.roughness = default_albedo, images, roughness

    def __len__(self) -> int:
        return len(self.entries)

    def __getitem__(self, i: int) -> dict:
        index, path = self.entries[i]
        item = {"index": index, "path": path}
        try:
            item["gbuffer"] = _read_fields(path, self.channels, self.camera,
                                           self.default_albedo, self.roughness)
            if self.images is not None:
                item["image"], item["alpha"] = _read_image(self.images[index])
        except Exception as e:  # an unreadable input is its job's failure
            item["error"] = _first_line(e)
        return item


def max_workers() -> int:
    """The most DataLoader workers a job starts: ``max(32, 4 × CPUs)`` (decoding may wait
    on I/O; beyond that, processes only cost memory)."""
    return max(32, 4 * (os.cpu_count() or 1))


def _check_workers(workers) -> None:
    if isinstance(workers, bool) or not isinstance(workers, int) or \
            not 0 <= workers <= max_workers():
        raise ValueError(f"workers must be an int in [0, {max_workers()}] (4 per CPU, at "
                         f"least 32), got {workers!r}")


def _identity(x):
    return x


def _loader(dataset, workers: int):
    return torch.utils.data.DataLoader(dataset, batch_size=None, num_workers=workers,
                                       collate_fn=_identity)


def _batch_size(path: str) -> int:
    """Items in a G-buffer file (a ``.pt`` may hold a batch; EXR holds one), read from the
    ``.pt``'s tensor metadata only (memory-mapped); 1 where unreadable (the read fails
    later, as the job's failure)."""
    if Path(path).suffix != ".pt" or not Path(path).is_file():
        return 1
    for mmap in (True, False):
        try:
            data = torch.load(path, map_location="cpu", weights_only=True, mmap=mmap)
        except Exception:
            continue
        if isinstance(data, dict):
            t = data.get("normal", next((v for v in data.values() if isinstance(v, Tensor)),
                                        None))
            if isinstance(t, Tensor):
                return int(t.shape[0]) if t.ndim == 4 else 1
        return 1
    return 1


# ----------------------------------------------------------------------------- distribution
class _Group:
    """This process's place in a ``torchrun`` job: rank, world size and the few
    collectives the jobs need (on Python objects; gloo, or nccl for CUDA devices)."""

    def __init__(self, device="cpu"):
        import torch.distributed as dist

        self.dist = dist
        world = int(os.environ.get("WORLD_SIZE", "1"))
        active = dist.is_available() and dist.is_initialized()
        if not active and world > 1:
            cuda = torch.device(device).type == "cuda"
            if cuda:
                torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
            # ranks finish their shards hours apart: the barriers wait that long. The group
            # lives as long as the process (a second init on torchrun's store races with
            # ranks still leaving the first group), destroyed at exit.
            dist.init_process_group("nccl" if cuda else "gloo", timeout=timedelta(days=7))
            atexit.register(dist.destroy_process_group)
            active = True
        self.active = active
        self.rank = dist.get_rank() if active else 0
        self.world = dist.get_world_size() if active else 1

    def gather(self, obj) -> list:
        if not self.active:
            return [obj]
        out = [None] * self.world
        self.dist.all_gather_object(out, obj)
        return out

    def barrier(self) -> None:
        if self.active:
            self.gather(None)  # an all-gather: gloo and nccl alike, no device needed

    def sum(self, t: Tensor) -> Tensor:
        """Element-wise sum over ranks of a float64 CPU tensor (exact in order per rank)."""
        if not self.active:
            return t
        parts = self.gather(t.cpu())
        total = parts[0].clone()
        for p in parts[1:]:
            total += p
        return total


def _fail_after() -> int | None:
    v = os.environ.get(FAIL_AFTER_ENV)
    return int(v) if v else None


# ----------------------------------------------------------------------------- outputs
def _check_target(f: Path, replaceable) -> str | None:
    """Why ``f`` cannot be written (None: it can). ``replaceable(f)``: may an existing file
    be replaced."""
    try:
        st = os.stat(f)
    except FileNotFoundError:
        return None
    except NotADirectoryError:
        return f"{f.parent}: not a folder, so {f} cannot be written"
    if stat.S_ISDIR(st.st_mode):
        return f"{f}: a folder is in the way of this output file; remove it or choose " \
               f"another --out"
    return None if replaceable(f) else f"{f} exists; pass --overwrite to replace it"


def _check_folder(d: Path, example: Path) -> str | None:
    """Why files cannot be written in ``d`` or the folders to be made above it."""
    while not d.exists() and not d.is_symlink() and d != d.parent:
        d = d.parent
    if not d.is_dir():
        return f"{d}: not a folder, so {example} cannot be written"
    if not os.access(d, os.W_OK | os.X_OK):
        return f"{d}: not writable, so {example} cannot be written"
    return None


def _makedirs(d: Path, made: list) -> None:
    """``mkdir -p d``, appending each folder it creates to ``made`` (parents first)."""
    missing = []
    while not d.exists() and d != d.parent:
        missing.append(d)
        d = d.parent
    for m in reversed(missing):
        try:
            m.mkdir()
            made.append(m)
        except FileExistsError:
            pass


def _remove(files, folders) -> None:
    for f in files:
        try:
            os.unlink(f)
        except OSError:
            pass
    for d in reversed(folders):
        try:
            os.rmdir(d)
        except OSError:
            pass


def _outside(out: Path, d: Path) -> str | None:
    """Why folder ``d`` (inside ``out`` by name) cannot hold outputs: it resolves (through
    a symbolic link) outside ``out``. None where it stays inside."""
    root, real = os.path.realpath(out), os.path.realpath(d)
    if os.path.commonpath([root, real]) == root:
        return None
    return (f"{d} resolves to {real}, outside --out {out} (a symbolic link?); every "
            f"output must lie inside --out: remove the link or choose another --out")


class _Lock:
    """An exclusive lock on an output folder: ``flock`` on ``FOLDER/.torch_sh.lock``, which
    names its holder (pid, host, start). The kernel drops the lock when the holder's
    process ends, however it ends, so the file a killed run leaves never blocks the next
    one. Raises ValueError naming the holder while another process holds it."""

    def __init__(self, folder: Path):
        self.path = folder / LOCK
        for _ in range(100):
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as e:
                holder = _lock_holder(fd)
                os.close(fd)
                if isinstance(e, BlockingIOError):
                    raise ValueError(
                        f"{folder} is in use by another torch-sh run ({holder}); wait for it "
                        f"to end or choose another --out (the lock goes with its process; "
                        f"if that process is gone, delete {self.path})") from None
                raise ValueError(f"{self.path}: cannot lock the output folder "
                                 f"({e.strerror}); choose an --out on a file system with "
                                 f"file locks") from None
            try:  # the holder may have removed the file between our open and our lock
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        else:
            raise ValueError(f"{self.path}: could not take the lock (it keeps changing)")
        self.fd = fd
        os.ftruncate(fd, 0)
        os.write(fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                                 "since": time.strftime("%Y-%m-%dT%H:%M:%S%z")}).encode())

    def release(self, remove: bool = True) -> None:
        """Unlock; ``remove``: delete the lock file first (while still holding it)."""
        if self.fd is None:
            return
        if remove:
            try:
                os.unlink(self.path)
            except OSError:
                pass
        os.close(self.fd)
        self.fd = None


def _lock_holder(fd: int) -> str:
    """``pid N on HOST since T`` from a lock file's text (only its fields, never raw bytes)."""
    try:
        info = json.loads(os.pread(fd, 4096, 0).decode())
        pid, host, since = int(info["pid"]), str(info["host"]), str(info["since"])
    except (ValueError, KeyError, TypeError, OSError):
        return "holder unknown"
    clean = "".join(c for c in f"{host} since {since}" if c.isprintable())[:120]
    return f"pid {pid} on {clean}"


def _is_record(rec) -> bool:
    """A journal or manifest record of one output (as :meth:`_Relight._write` makes)."""
    return isinstance(rec, dict) and isinstance(rec.get("stem"), str) and all(
        isinstance(rec.get(k), (str, type(None))) for k in ("exr", "png")) and isinstance(
        rec.get("exr_mtime_ns", 0), int)


def _keep_newer(records: dict, rec) -> None:
    """Put ``rec`` in ``records`` (by stem) unless one there names a newer EXR: journals
    of ranks of several runs may each hold a record of one output."""
    if _is_record(rec):
        old = records.get(rec["stem"])
        if old is None or old.get("exr_mtime_ns", 0) <= rec.get("exr_mtime_ns", 0):
            records[rec["stem"]] = rec


def _read_manifest(man: Path) -> tuple[list, dict]:
    """``(runs, records by stem)`` of a relight manifest (none there: empty). Raises
    ValueError for a file that is not one."""
    if not man.is_file():
        return [], {}
    try:
        data = json.loads(man.read_text())
        runs, written = data["runs"], data["written"]
        ok = isinstance(runs, list) and isinstance(written, list) and all(
            isinstance(r, dict) and isinstance(r.get("id"), str) for r in runs) and all(
            map(_is_record, written))
    except (ValueError, KeyError, TypeError, RecursionError):
        ok = False
    if not ok:
        raise ValueError(f"{man} is not a torch_sh relight manifest; remove it or choose "
                         f"another --out")
    records: dict = {}
    for rec in written:
        _keep_newer(records, rec)
    return runs, records


def _journal_entries(state: Path):
    """The entries (dicts) of the journals ``state/rank-*.jsonl``; lines a kill cut, or
    that are no entry, are skipped."""
    for j in sorted(state.glob("rank-*.jsonl")) if state.is_dir() else []:
        for line in j.read_text(errors="replace").splitlines():
            try:
                entry = json.loads(line)
            except (ValueError, RecursionError):
                continue
            if isinstance(entry, dict):
                yield entry


def _clear_stage(d: Path | None) -> None:
    """Remove a relight staging folder and the files in it: every one of them is this
    package's (a render before its rename into place, a writer's temporary file)."""
    if d is None or d.is_symlink() or not d.is_dir():
        return
    try:
        for q in os.scandir(d):
            if not q.is_dir(follow_symlinks=False):
                os.unlink(q.path)
        os.rmdir(d)
    except OSError:
        pass


def _auto_exposure(img: Tensor) -> float:
    """Exposure putting the median of the lit pixels at about 0.18 (mid grey)."""
    lum = img.mean(0)
    lit = lum[lum > 0]
    return 0.18 / max(float(lit.median()) if lit.numel() else 1.0, 1e-8)


def _sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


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


def _params_hash(params: dict) -> str:
    return hashlib.sha256(json.dumps(params, sort_keys=True).encode()).hexdigest()[:16]


# ----------------------------------------------------------------------------- relight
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
    from .shading import DeferredShader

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
        from .shading import GBuffer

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
        from .environment import Environment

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
                    except ValueError as e:
                        msg = _first_line(e)
                        if "chain_height" in msg:  # the prefiltered chain needs >= 8 rows
                            msg = (f"a {px.shape[-1]}x{px.shape[-2]} {layout} map is too small"
                                   f" to relight (lat-long needs H >= 8, angular S >= 16, "
                                   f"cube faces S >= 4)")
                        raise ValueError(f"{path}: {msg}") from None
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
        from .shading import GBuffer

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
        from .data import collate_gbuffers
        from .rotation import rotation_from_axis_angle
        from .shading import GBuffer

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
        from .shading import GBuffer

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
        from . import io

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
            for e in exts:
                os.replace(staged[e], self.out / f"{stems[k]}.{e}")
            g, m = self.gbuffers[u.g], self.maps[mi]
            rec = {"stem": stems[k], "exr": f"{stems[k]}.exr", "gbuffer": g,
                   "gbuffer_stamp": self._stamp(g), "item": k, "map": m,
                   "map_stamp": self._stamp(m),
                   "rotation": None if rot is None else rot.tolist(), "sha256": sha,
                   "params": self.phash, "rank": self.g.rank, "run": self.run_id}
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
    from .io import load_envmap

    path, layout = _split_layout(text)
    env = load_envmap(path, layout)
    return env.pixels, env.layout, path


# ----------------------------------------------------------------------------- estimation
# The least-squares fit and its kernels live in torch_sh.estimate (imported above and
# re-exported); this part reads and writes the files of torch-sh estimate.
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


def _read_image(path: str) -> tuple[Tensor, Tensor | None]:
    from .io import read_exr

    img = read_exr(path, allow_nonfinite=True)
    idx = {c: i for i, c in enumerate(img.channels)}
    if not all(c in idx for c in "RGB"):
        raise ValueError(f"{path}: expected an image with R, G, B channels, got "
                         f"{img.channels}")
    rgb = img.pixels[[idx["R"], idx["G"], idx["B"]]]
    return rgb, (img.pixels[idx["A"]][None] if "A" in idx else None)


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
    images, gbuffers = [str(p) for p in images], [str(p) for p in gbuffers]
    if not images:
        raise ValueError("no images to fit")
    pair_gb = pair_gbuffers(images, gbuffers)
    out = Path(out)
    if shared:
        check_stem(name)
    names = estimate_names(images)
    files = [out / f"{n}.residual.exr" for n in names]
    if shared:
        files += [out / f"{name}.sh.pt", out / f"{name}.sh.json"]
    else:
        files += [out / f"{n}.sh.{e}" for n in names for e in ("pt", "json")]
    inputs = {os.path.realpath(p) for p in images + gbuffers}
    error = _check_folder(out, files[0]) or next(
        (f"{f} is one of the inputs; choose another --out" for f in files
         if os.path.realpath(f) in inputs), None) or next(
        (e for e in (_check_target(f, lambda f: overwrite) for f in files) if e), None)
    if error:
        raise ValueError(error)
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
    from . import io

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
    from . import io
    from .estimate import fit_environment, resolved_rows
    from .shading import DeferredShader

    L = check_l_max(l_max)
    H, W = size
    images, gbuffers = [str(p) for p in images], [str(p) for p in gbuffers]
    if not images:
        raise ValueError("no images to fit")
    pair_gb = pair_gbuffers(images, gbuffers)
    out = Path(out)
    if shared:
        check_stem(name)
    names = [name] if shared else estimate_names(images)
    files = [out / f"{n}.{e}" for n in names for e in ("env.exr", "sh.pt", "sh.json")]
    inputs = {os.path.realpath(p) for p in images + gbuffers}
    error = _check_folder(out, files[0]) or next(
        (f"{f} is one of the inputs; choose another --out" for f in files
         if os.path.realpath(f) in inputs), None) or next(
        (e for e in (_check_target(f, lambda f: overwrite) for f in files) if e), None)
    if error:
        raise ValueError(error)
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
    from .shading import GBuffer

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
