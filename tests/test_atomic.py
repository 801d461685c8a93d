"""torch_sh._atomic: the one atomic-write helper, and every writer of the library going
through it (EXR, PNG, PLY, the jobs' JSON and coefficient files, the disk cache, the
journals)."""

import json
import os
import stat

import pytest
import torch

from torch_sh import _atomic, _diskcache, io
from torch_sh.cli.jobs import estimation as jobs_estimation
from torch_sh.cli.jobs import journal as jobs_journal


@pytest.fixture
def umask_027():
    old = os.umask(0o027)
    yield 0o640
    os.umask(old)


def test_replaces_with_the_mode_a_new_file_gets(tmp_path, umask_027):
    """Over an existing 0o600 file the result has 0o666 less the umask (a rename, not a
    rewrite, so the old file's mode does not carry over), and no temporary file stays."""
    dst = tmp_path / "a.json"
    dst.write_text("old")
    dst.chmod(0o600)
    _atomic.write_text(dst, '{"new": 1}')
    assert dst.read_text() == '{"new": 1}'
    assert stat.S_IMODE(dst.stat().st_mode) == umask_027
    assert os.listdir(tmp_path) == ["a.json"]


def test_synced_before_the_rename(tmp_path, monkeypatch):
    order = []
    real_fsync, real_replace = os.fsync, os.replace
    monkeypatch.setattr(os, "fsync", lambda fd: order.append("fsync") or real_fsync(fd))
    monkeypatch.setattr(os, "replace", lambda a, b: order.append("replace") or
                        real_replace(a, b))
    _atomic.write_bytes(tmp_path / "b.bin", b"\x00\x01")
    assert order[:2] == ["fsync", "replace"] and order.count("replace") == 1


def test_a_failure_leaves_the_old_file_and_no_temporary(tmp_path):
    dst = tmp_path / "c.txt"
    dst.write_text("old")
    with pytest.raises(RuntimeError, match="boom"):
        with _atomic.atomic_open(dst, "w") as f:
            f.write("half")
            raise RuntimeError("boom")
    assert dst.read_text() == "old" and os.listdir(tmp_path) == ["c.txt"]
    with pytest.raises(ValueError, match=r"mode must be 'wb' or 'w', got 'a'"):
        with _atomic.atomic_open(dst, "a"):
            pass


def _ply(path):
    from torch_sh.splats import Splats, write_ply

    s = Splats(torch.zeros(1, 3), torch.zeros(1, 3), torch.zeros(1, 9),
               opacities=torch.zeros(1), log_scales=torch.zeros(1, 3),
               quats=torch.tensor([[1.0, 0.0, 0.0, 0.0]]))
    write_ply(path, s)


def _coeffs(path):
    jobs_estimation._write_coeffs(path.with_suffix(""), torch.zeros(3, 4), 1, "lambert", [0], {})


def _cache(path, monkeypatch):
    monkeypatch.setenv("TORCH_SH_CACHE_DIR", str(path.parent))
    _diskcache.cached("t", "key", [], lambda: torch.ones(2))


WRITERS = {
    "exr": lambda p, mp: io.write_exr(p, torch.ones(3, 2, 4)),
    "png": lambda p, mp: io.write_png(p, torch.ones(3, 2, 4)),
    "ply": lambda p, mp: _ply(p),
    "sh.pt": lambda p, mp: _coeffs(p),
    "pt": _cache,
}


@pytest.mark.parametrize("ext", sorted(WRITERS))
def test_every_writer_goes_through_the_helper(ext, tmp_path, monkeypatch):
    """Each writer's data is synced under a temporary name and renamed into place: with
    the sync failing, nothing is written and no temporary file stays (the disk cache
    passes the error: it rebuilds what it cannot keep). Before the helper, write_png wrote
    in place (cv2.imwrite) and none of them synced (no OSError raised)."""
    synced = []

    def failing_fsync(path):
        synced.append(os.path.basename(path))
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(_atomic, "_fsync_file", failing_fsync)
    path = tmp_path / f"x.{ext}"
    if ext == "pt":
        WRITERS[ext](path, monkeypatch)
    else:
        with pytest.raises(OSError, match="No space left"):
            WRITERS[ext](path, monkeypatch)
    assert synced and all(n.startswith(".") and n.endswith(".tmp") for n in synced), synced
    assert os.listdir(tmp_path) == []
    monkeypatch.undo()
    WRITERS[ext](path, monkeypatch)                 # and it does write, unpatched
    assert [p for p in os.listdir(tmp_path) if ".tmp" not in p]


def test_a_journal_line_a_kill_cut_does_not_swallow_the_next_record(tmp_path):
    """A run killed mid-record leaves a cut last line; the next run appends to the same
    journal. Before, its first record went on the cut line and was lost to the reader."""
    state = tmp_path / ".torch_sh"
    state.mkdir()
    journal = state / "rank-0.jsonl"
    journal.write_text(json.dumps({"start": {"run": "a"}}) + "\n" + '{"written": {"st')
    with _atomic.open_journal(journal) as f:
        f.write(json.dumps({"start": {"run": "b"}}) + "\n")
    runs = [e["start"]["run"] for e in jobs_journal._journal_entries(state) if "start" in e]
    assert runs == ["a", "b"]
    with _atomic.open_journal(journal) as f:    # a whole last line gets no empty line
        f.write("{}\n")
    assert "\n\n" not in journal.read_text()


def test_the_project_command_writes_through_the_helper(tmp_path, monkeypatch):
    """``torch-sh project``'s three outputs (.sh.pt, .sh.json, .sh.png); before, the first
    two were written in place (torch.save, Path.write_text)."""
    from torch_sh.cli import main

    sky = tmp_path / "sky.exr"
    io.write_exr(sky, torch.rand(3, 8, 16), envmap="latlong")
    synced = []
    real = _atomic._fsync_file
    monkeypatch.setattr(_atomic, "_fsync_file", lambda p: synced.append(p.name) or real(p))
    assert main(["project", str(sky), "--l-max", "2", "--out", str(tmp_path / "o") + "/"]) == 0
    made = sorted(p.name for p in (tmp_path / "o").iterdir())
    assert made == ["sky.sh.json", "sky.sh.png", "sky.sh.pt"]
    assert sorted(n.split(".tmp")[0].rsplit(".", 1)[0][1:] for n in synced) == made


def test_uninterrupted_holds_ctrl_c_to_the_end_of_the_block_and_restores_the_handler():
    import signal

    steps = []
    with pytest.raises(KeyboardInterrupt):
        with _atomic.uninterrupted():
            os.kill(os.getpid(), signal.SIGINT)
            steps.append("renamed")
            steps.append("journalled")
    assert steps == ["renamed", "journalled"]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    with _atomic.uninterrupted():  # no signal: nothing raised
        steps.append("again")
    assert steps[-1] == "again"
