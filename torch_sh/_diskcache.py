"""An on-disk cache of tensors that are costly to build and depend only on their inputs:
the prefiltered chains of a map (keyed by the map's content hash) and the DFG tables of a
BRDF, so that a second process planning the same map skips seconds of work; and the
planner's measured times, so that every process on a machine (ranks of a job, a resumed
run) ranks the candidates alike and picks the same methods.

* Folder: ``$TORCH_SH_CACHE_DIR``, else ``$XDG_CACHE_HOME/torch_sh``, else
  ``~/.cache/torch_sh``. Clear it with ``rm -r ~/.cache/torch_sh`` (or
  :func:`clear`); ``TORCH_SH_CACHE_DIR=off`` turns the cache off.
* Keys hash the caller's key with the source of the module that builds the value, so a
  change of the code invalidates its entries.
* Size: at most ``$TORCH_SH_CACHE_MB`` MiB (default 2048); the least recently used files
  go first. Writes are atomic (a temporary file renamed); an unreadable or partial file is
  rebuilt; a read-only or full disk only costs the cache, never the call.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
from pathlib import Path

import torch

from ._atomic import atomic_open

__all__ = ["folder", "cached", "clear", "content_hash"]


def folder() -> Path | None:
    """The cache folder, or None where the cache is off."""
    env = os.environ.get("TORCH_SH_CACHE_DIR", "")
    if env.lower() in ("off", "0", "none"):
        return None
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "torch_sh"


def content_hash(*tensors: torch.Tensor) -> str:
    """SHA-256 of tensors' dtypes, shapes and bytes (hex)."""
    h = hashlib.sha256()
    for t in tensors:
        t = t.detach().cpu().contiguous()
        h.update(f"{t.dtype}{tuple(t.shape)}".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def _limit_bytes() -> int:
    try:
        return int(float(os.environ.get("TORCH_SH_CACHE_MB", "2048")) * 2**20)
    except ValueError:
        return 2048 * 2**20


def _evict(root: Path, keep: Path) -> None:
    files = sorted(root.glob("*.pt"), key=lambda p: p.stat().st_mtime)
    total = sum(p.stat().st_size for p in files)
    for p in files:
        if total <= _limit_bytes():
            break
        if p != keep:
            total -= p.stat().st_size
            with contextlib.suppress(OSError):
                p.unlink()


def _read(path: Path):
    if path.is_file():
        try:
            value = torch.load(path, weights_only=True)
            os.utime(path)
            return value
        except Exception:  # partial or foreign file: rebuild it
            pass
    return None


@contextlib.contextmanager
def _exclusive(path: Path):
    """An exclusive ``flock`` on ``path`` + ``.lock`` (POSIX; elsewhere, or where the
    folder cannot hold it, no lock)."""
    try:
        import fcntl

        path.parent.mkdir(parents=True, exist_ok=True)
        fh = open(path.with_suffix(".lock"), "a")
    except (ImportError, OSError):
        yield
        return
    with fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        yield


def cached(name: str, key: str, module_files, build, lock: bool = False):
    """``build()`` (a tensor or a list/tuple/dict of tensors), stored under ``name`` and
    the hash of ``key`` with the sources of ``module_files`` (the code that builds it);
    read back on later calls. ``lock``: processes asking for the same entry at once wait
    for the first one's value instead of building their own (for values that differ
    between builds, e.g. measured times)."""
    root = folder()
    if root is None:
        return build()
    h = hashlib.sha256(key.encode())
    for f in ([module_files] if isinstance(module_files, (str, Path)) else module_files):
        h.update(Path(f).read_bytes())
    digest = h.hexdigest()[:24]
    path = root / f"{name}-{digest}.pt"
    value = _read(path)
    if value is not None:
        return value
    with _exclusive(path) if lock else contextlib.nullcontext():
        value = _read(path) if lock else None
        if value is not None:
            return value
        value = build()
        with contextlib.suppress(OSError):
            root.mkdir(parents=True, exist_ok=True)
            with atomic_open(path) as f:
                torch.save(value, f)
            _evict(root, path)
    return value


def clear() -> int:
    """Remove every cached file; returns how many."""
    root = folder()
    if root is None or not root.is_dir():
        return 0
    n = 0
    for p in root.glob("*.pt"):
        with contextlib.suppress(OSError):
            p.unlink()
            n += 1
    for p in root.glob("*.lock"):
        with contextlib.suppress(OSError):
            p.unlink()
    return n
