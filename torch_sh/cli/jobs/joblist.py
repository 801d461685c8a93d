"""The inputs of the dataset jobs and their distribution: the expansion of folders and
globs (:func:`expand_inputs`), output names (:func:`unique_names`, :func:`output_stems`),
job list CSVs (:func:`read_job_list`), the G-buffer reader (a DataLoader dataset whose
unreadable files are items, not exceptions) and the ``torchrun`` process group.
Public through :mod:`torch_sh.jobs`."""

from __future__ import annotations

import atexit
import glob as _glob
import os
from dataclasses import fields
from datetime import timedelta
from pathlib import Path

import torch
from torch import Tensor

__all__ = ["expand_inputs", "unique_names", "output_stems", "check_stem", "check_device",
           "read_job_list", "prepare_gbuffer", "max_workers", "GBUFFER_SUFFIXES",
           "MAP_SUFFIXES"]

LAYOUTS = ("latlong", "angular", "cube")
GBUFFER_SUFFIXES = (".exr", ".pt")
MAP_SUFFIXES = (".exr", ".hdr")


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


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
    from ...data import read_manifest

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
    from ...data import read_gbuffer

    gb = read_gbuffer(path, channels, camera(path) if callable(camera) else camera)
    return prepare_gbuffer({f.name: getattr(gb, f.name) for f in fields(gb)
                            if getattr(gb, f.name) is not None}, default_albedo, roughness)


def _read_image(path: str) -> tuple[Tensor, Tensor | None]:
    from ...io import read_exr

    img = read_exr(path, allow_nonfinite=True)
    idx = {c: i for i, c in enumerate(img.channels)}
    if not all(c in idx for c in "RGB"):
        raise ValueError(f"{path}: expected an image with R, G, B channels, got "
                         f"{img.channels}")
    rgb = img.pixels[[idx["R"], idx["G"], idx["B"]]]
    return rgb, (img.pixels[idx["A"]][None] if "A" in idx else None)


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
