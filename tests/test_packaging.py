"""Packaging: what git keeps out, the dependencies a job's resource checks use (psutil for
available memory, ``ru_maxrss`` in each platform's unit), and the wheel check script."""

import importlib.util
import resource
import subprocess
import sys
import types
from pathlib import Path

import pytest

from torch_sh import _extras
from torch_sh.cli import _common
from torch_sh.cli.jobs import relight as jobs_relight

ROOT = Path(__file__).resolve().parents[1]


def test_built_kernels_are_ignored_by_git():
    """``pip install -e .`` writes torch_sh/_kernels/ (libraries and built.json) into the
    checkout: git must not offer them for a commit."""
    files = ["torch_sh/_kernels/built.json", "torch_sh/_kernels/sh.cpython-311-x86_64-linux-gnu.so"]
    r = subprocess.run(["git", "check-ignore", *files], cwd=ROOT, capture_output=True, text=True)
    if r.returncode == 128:
        pytest.skip(f"not a git checkout ({r.stderr.strip()})")
    assert r.stdout.split() == files


def test_available_memory_is_psutils(monkeypatch):
    """psutil's figure (Linux MemAvailable, and macOS and Windows, where the /proc/meminfo
    parser it replaced returned None and the check was skipped)."""
    psutil = pytest.importorskip("psutil")
    fake = types.SimpleNamespace(virtual_memory=lambda: types.SimpleNamespace(available=12345))
    monkeypatch.setitem(sys.modules, "psutil", fake)
    assert _common._available_memory() == 12345
    monkeypatch.setitem(sys.modules, "psutil", psutil)
    real = _common._available_memory()
    assert abs(real - psutil.virtual_memory().available) < 0.05 * real


def test_available_memory_without_psutil_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "psutil", None)        # import psutil raises
    with pytest.raises(_extras.MissingExtra, match=r"install torch_sh\[cli\]"):
        _common._available_memory()


@pytest.mark.parametrize("platform, maxrss", [("linux", 3 << 20), ("darwin", 3 << 30)])
def test_peak_rss_in_each_platforms_unit(monkeypatch, platform, maxrss):
    """``ru_maxrss`` is KiB on Linux, bytes on macOS: 3 GiB either way (before, macOS read
    1024 times too large)."""
    monkeypatch.setattr(sys, "platform", platform)
    monkeypatch.setattr(resource, "getrusage",
                        lambda who: types.SimpleNamespace(ru_maxrss=maxrss))
    assert jobs_relight._peak_rss_mib() == 3 * 1024


def test_wheel_check_reads_the_tag_and_contents(tmp_path):
    """benchmarks/wheel_check.py refuses a pure-Python wheel or one without libraries."""
    spec = importlib.util.spec_from_file_location("wheel_check",
                                                  ROOT / "benchmarks" / "wheel_check.py")
    wc = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(wc)
    import json
    import zipfile

    def wheel(name, files):
        p = tmp_path / name
        with zipfile.ZipFile(p, "w") as z:
            for f, data in files.items():
                z.writestr(f, data)
        return p

    record = json.dumps({"torch": "2.13.0", "families": {"sh": {"name": "x", "file": "sh.so"}}})
    ok = wheel("torch_sh-0.1.0-cp311-cp311-linux_x86_64.whl",
               {"torch_sh/_kernels/built.json": record, "torch_sh/_kernels/sh.so": b"\0"})
    assert wc.check_wheel(ok) == []
    pure = wheel("torch_sh-0.1.0-py3-none-any.whl", {"torch_sh/__init__.py": ""})
    problems = wc.check_wheel(pure)
    assert any("pure Python" in p for p in problems) and any("missing" in p for p in problems)
    lost = wheel("torch_sh-0.1.0-cp311-cp311-linux_x86_64.whl",
                 {"torch_sh/_kernels/built.json": record})
    assert wc.check_wheel(lost) == ["libraries missing from the wheel: ['sh']"]


def _setup_module():
    spec = importlib.util.spec_from_file_location("torch_sh_setup", ROOT / "setup.py")
    setup = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(setup)                    # not __main__: setup() is not run
    return setup


def test_setup_keeps_and_reuses_built_libraries(tmp_path, monkeypatch):
    """A family's library is kept in the cache folder under its extension name after it
    compiles, and copied from there (no compiler run) by the next install; off with
    TORCH_SH_CACHE_DIR=off."""
    from setuptools import Distribution
    from torch.utils.cpp_extension import BuildExtension

    from torch_sh import _fused

    setup = _setup_module()
    exts, command = setup._kernels()
    monkeypatch.setenv("TORCH_SH_CACHE_DIR", str(tmp_path / "cache"))
    compiled = []

    def fake_compile(self, ext):
        compiled.append(ext.name)
        target = Path(self.get_ext_fullpath(ext.name))
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(b"library of " + ext.name.encode())

    monkeypatch.setattr(BuildExtension, "build_extension", fake_compile)

    def build(lib):
        cmd = command(Distribution({"ext_modules": exts}))
        cmd.initialize_options()
        cmd.build_lib, cmd.build_temp = str(tmp_path / lib), str(tmp_path / "tmp")
        cmd.finalize_options()
        cmd.failed = {}
        cmd.build_extension(exts[0])                  # the "sh" family
        return Path(cmd.get_ext_fullpath(exts[0].name))

    first = build("one")
    kept = tmp_path / "cache" / "kernels" / _fused._name("sh") / first.name
    assert compiled == ["torch_sh._kernels.sh"] and kept.read_bytes() == first.read_bytes()
    second = build("two")
    assert compiled == ["torch_sh._kernels.sh"]       # copied, not compiled again
    assert second.read_bytes() == first.read_bytes()
    monkeypatch.setenv("TORCH_SH_CACHE_DIR", "off")
    build("three")
    assert len(compiled) == 2
