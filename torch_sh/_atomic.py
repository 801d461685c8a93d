"""Atomic file writes: every file the library writes (EXR, PNG, PLY, JSON manifests, the
jobs' coefficient files, the disk cache) goes through :func:`atomic_path`; the jobs'
append-only journals through :func:`open_journal`.

The data goes to a new temporary file ``.{name}.{12 hex}.tmp`` in the destination's folder
(the same file system, so the rename is atomic), is flushed to disk (``fsync``) and then
renamed over the destination with ``os.replace``; the folder is synced after the rename
where the platform allows it. A failure at any step removes the temporary file and leaves
the destination as it was: no reader ever sees a partial file. The file's mode is
``0o666`` less the process umask, as for any new file (the kernel applies the umask when
the temporary file is created; the umask is never read or changed, so threads are safe;
``tempfile.mkstemp`` would make it ``0o600``).

Hand-written: the standard library has no atomic replace-write (``tempfile`` gives the
temporary file, not the sync, rename and clean-up), and the one package that does
(``atomicwrites``) is unmaintained.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import signal
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import IO

__all__ = ["atomic_path", "atomic_open", "write_bytes", "write_text", "open_journal"]


def _new_temp(path: Path) -> Path:
    """Create an empty, new ``.{name}.{random}.tmp`` beside ``path`` with mode ``0o666``
    (less the umask) and return its path."""
    for _ in range(100):
        tmp = path.parent / f".{path.name}.{secrets.token_hex(6)}.tmp"
        try:
            os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
            return tmp
        except FileExistsError:
            continue
    raise FileExistsError(f"{path}: could not create a new temporary file next to it")


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_folder(folder: Path) -> None:
    """Make the rename durable; folders cannot be opened for syncing on every platform
    (Windows) or file system, and the rename itself is done by then, so errors pass."""
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


@contextlib.contextmanager
def atomic_path(path) -> Iterator[Path]:
    """Yield the path of a new, empty temporary file beside ``path``; when the block ends
    without an exception it is synced and renamed over ``path``, else removed. For writers
    that take a file name (OpenEXR).

    Example:
        >>> with atomic_path("a.txt") as tmp:
        ...     _ = tmp.write_text("complete")
        >>> Path("a.txt").read_text(), sorted(p.name for p in Path(".").glob(".a.txt.*"))
        ('complete', [])
    """
    path = Path(path)
    tmp = _new_temp(path)
    try:
        yield tmp
        _fsync_file(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    _fsync_folder(path.parent)


@contextlib.contextmanager
def atomic_open(path, mode: str = "wb", **kwargs) -> Iterator[IO]:
    """:func:`atomic_path` with the temporary file opened (``mode`` ``"wb"`` or ``"w"``,
    ``kwargs`` to :func:`open`). For writers that take a file object (torch.save, PLY)."""
    if mode not in ("wb", "w"):
        raise ValueError(f"mode must be 'wb' or 'w', got {mode!r}")
    with atomic_path(path) as tmp, open(tmp, mode, **kwargs) as f:
        yield f


def write_bytes(path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_open(path, "wb") as f:
        f.write(data)


def write_text(path, text: str, encoding: str = "utf-8") -> None:
    """Write ``text`` to ``path`` atomically (``encoding``, default UTF-8)."""
    with atomic_open(path, "w", encoding=encoding) as f:
        f.write(text)


@contextlib.contextmanager
def uninterrupted() -> Iterator[None]:
    """Hold a Ctrl-C (SIGINT) back until the block is done, then raise its
    KeyboardInterrupt: a render renamed into place and its journal record are one step, so
    that an interrupted run's count of kept renders is the files it left. Elsewhere than in
    the main thread, or where SIGINT is not Python's default handler, the block runs as it
    is (only the main thread can set a handler).

    Example: the interrupt comes after the block's last line:
        >>> done = []
        >>> try:
        ...     with uninterrupted():
        ...         os.kill(os.getpid(), signal.SIGINT)
        ...         done.append("rest of the block")
        ... except KeyboardInterrupt:
        ...     done.append("interrupted")
        >>> done
        ['rest of the block', 'interrupted']
    """
    if (threading.current_thread() is not threading.main_thread()
            or signal.getsignal(signal.SIGINT) is not signal.default_int_handler):
        yield
        return
    caught: list = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: caught.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        if caught:
            raise KeyboardInterrupt


def open_journal(path) -> IO:
    r"""Open the JSON-lines journal ``path`` for appending records (text, UTF-8), created
    with mode ``0o666`` less the umask. A journal is never rewritten, so it is not replaced
    atomically: each record is one line, and a reader skips a line that a kill cut. A
    cut last line is ended here first, so that the next record starts a line of its own
    (appended to the cut one, it was unreadable too). Records need no ``fsync``: each
    names a file already synced and renamed into place, and a record lost in a crash only
    makes the next run redo that file.

    Example:
        >>> _ = Path("j.jsonl").write_text('{"a": 1}\n{"b": ')   # a kill cut the last line
        >>> with open_journal("j.jsonl") as f:
        ...     _ = f.write('{"c": 3}\n')
        >>> Path("j.jsonl").read_text().splitlines()
        ['{"a": 1}', '{"b": ', '{"c": 3}']
    """
    f = open(path, "a+", encoding="utf-8")  # a+: readable, for the last byte
    try:
        end = f.seek(0, os.SEEK_END)
        if end and os.pread(f.fileno(), 1, end - 1) != b"\n":
            f.write("\n")
            f.flush()
    except BaseException:
        f.close()
        raise
    return f
