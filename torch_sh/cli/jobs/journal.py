"""The safety and resumability of a relight run's output folder: its lock
(``OUT/.torch_sh.lock``), the per-rank journals (``OUT/.torch_sh/rank-R.jsonl``), the
merged manifest (``OUT/manifest.json``), the checks that every output may be written
inside ``OUT``, and the ``TORCH_SH_FAIL_AFTER`` kill hook of the tests. The rules are
:mod:`torch_sh.jobs`'s (Safety, Resumability)."""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import socket
import stat
import time
from pathlib import Path

__all__ = ["SimulatedKill", "FAIL_AFTER_ENV", "MANIFEST", "LOCK"]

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


def _fail_after() -> int | None:
    v = os.environ.get(FAIL_AFTER_ENV)
    return int(v) if v else None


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


def _sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _params_hash(params: dict) -> str:
    return hashlib.sha256(json.dumps(params, sort_keys=True).encode()).hexdigest()[:16]
