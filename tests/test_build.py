"""Installing and running like a released library: how the fused kernels arrive (prebuilt,
cached, JIT, a recorded failure), ``python -m torch_sh.build``, ``torch_sh.kernels()``, the
version and log options, the extras' import errors, ``.to(device, dtype)``."""

import importlib.metadata
import importlib.util
import json
import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch

import torch_sh
from tests.conftest import random_dirs
from torch_sh import Environment, GBuffer, _fused
from torch_sh.splats import Splats

ROOT = Path(__file__).resolve().parents[1]


def run(code: str, tmp_path: Path, **env) -> subprocess.CompletedProcess:
    """``code`` in a fresh interpreter with an extension cache of its own (``tmp_path/ext``),
    no compiler, no prebuilt library, one thread."""
    base = dict(os.environ, TORCH_EXTENSIONS_DIR=str(tmp_path / "ext"),
                CXX=str(tmp_path / "no-cxx"), TORCH_SH_NO_PREBUILT="1", OMP_NUM_THREADS="1")
    base.pop("TORCH_SH_NO_EXT", None)
    return subprocess.run([sys.executable, *(["-c", code] if isinstance(code, str) else code)],
                          env={**base, **env}, capture_output=True, text=True, timeout=300,
                          cwd=ROOT)


def cached_lib(fused, ext: str = "sh") -> Path:
    assert fused.load_extension(ext)
    return Path(fused.info(ext)["path"])


FIRST = ("import warnings, torch\n"
         "from torch_sh import sh_basis, _fused\n"
         "with warnings.catch_warnings(record=True) as w:\n"
         "    warnings.simplefilter('always')\n"
         "    y = sh_basis(torch.tensor([[0.0, 0.0, 2.0]]), 1)\n"
         "    sh_basis(torch.tensor([[1.0, 0.0, 0.0]]), 1)\n"
         "msgs = [str(x.message) for x in w if 'fused CPU kernel' in str(x.message)]\n"
         "assert not _fused.available() and len(msgs) == 1, msgs\n"
         "assert abs(y[0, 2].item() - (3 / (4 * 3.141592653589793)) ** 0.5) < 1e-6\n"
         "print(msgs[0])\n")


def test_failed_build_is_recorded_once_and_not_retried(tmp_path):
    """No compiler: the first process fails to build and records it; the next one does not
    compile (``_compile`` would raise), warns once naming the record, and runs eager."""
    r = run(FIRST, tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    records = list((tmp_path / "ext").glob(f"*/{_fused.FAILED}"))
    assert len(records) == 1 and records[0].parent.name == _fused._name("sh"), records
    assert "failed earlier" not in r.stdout
    no_retry = ("from torch_sh import _fused\n"
                "_fused._compile = lambda *a: (_ for _ in ()).throw(AssertionError('retried'))\n"
                + FIRST)
    r = run(no_retry, tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "failed earlier on this machine" in r.stdout and "torch_sh.build" in r.stdout
    assert "retried" not in r.stdout + r.stderr


def test_build_command_retries_and_reports(tmp_path, fused):
    """``python -m torch_sh.build``: nothing to do where a build is cached; after a recorded
    failure it clears the record, tries again (no compiler: fails, exit 1) and says so."""
    lib = cached_lib(fused)
    r = run(FIRST, tmp_path)                          # records the failure
    assert r.returncode == 0, r.stderr[-2000:]
    r = run(["-m", "torch_sh.build", "sh"], tmp_path)
    assert r.returncode == 1 and r.stdout.startswith("sh: FAILED"), (r.stdout, r.stderr[-500:])
    d = tmp_path / "ext" / _fused._name("sh")
    assert (d / _fused.FAILED).is_file()              # recorded again by this try
    shutil.copy(lib, d / f"{_fused._name('sh')}.so")  # as if the compiler had worked
    r = run(["-m", "torch_sh.build", "sh"], tmp_path)
    assert r.returncode == 0 and "sh: nothing to do, built earlier" in r.stdout, r.stdout
    r = run(["-m", "torch_sh.build", "nope"], tmp_path)
    assert r.returncode == 2 and "expected a kernel family" in r.stderr


def _prebuilt_dir(tmp_path: Path, lib: Path, **record) -> Path:
    d = tmp_path / "kernels"
    d.mkdir()
    shutil.copy(lib, d / "sh.so")
    rec = {"torch": torch.__version__, "families": {"sh": {"name": _fused._name("sh"),
                                                           "file": "sh.so"}}}
    (d / "built.json").write_text(json.dumps({**rec, **record}))
    return d


def test_prebuilt_library_matches_torch_and_sources(tmp_path, fused, monkeypatch):
    d = _prebuilt_dir(tmp_path, cached_lib(fused))
    monkeypatch.setattr(_fused, "PREBUILT_DIR", d)
    monkeypatch.setattr(_fused, "PREBUILT_RECORD", d / "built.json")
    path, why = _fused._prebuilt("sh")
    assert path == d / "sh.so" and "prebuilt" in why
    assert _fused._prebuilt("glossy") == (None, "not prebuilt at install")
    monkeypatch.setenv("TORCH_SH_NO_PREBUILT", "1")
    assert _fused._prebuilt("sh")[0] is None
    monkeypatch.delenv("TORCH_SH_NO_PREBUILT")
    record = json.loads((d / "built.json").read_text())
    (d / "built.json").write_text(json.dumps({**record, "torch": "2.0.0"}))
    path, why = _fused._prebuilt("sh")
    assert path is None and "for torch 2.0.0" in why
    record["families"]["sh"]["name"] = "torch_sh_sh_basis_000000000000"
    (d / "built.json").write_text(json.dumps(record))
    assert _fused._prebuilt("sh") == (None, "the prebuilt library is stale (sources or flags "
                                            "changed)")


def test_prebuilt_library_runs_fused_at_the_first_call(tmp_path, fused):
    """An empty extension cache and no compiler: the package's library serves the first
    call (one kernel call, at most 50 profiler events, within 2 s), and info() says so."""
    d = _prebuilt_dir(tmp_path, cached_lib(fused))
    code = ("import time, torch\n"
            "from pathlib import Path\n"
            "from torch_sh import _fused, sh_basis\n"
            f"_fused.PREBUILT_DIR = Path({str(d)!r})\n"
            "_fused.PREBUILT_RECORD = _fused.PREBUILT_DIR / 'built.json'\n"
            "x = torch.nn.functional.normalize(torch.randn(1000, 3), dim=-1)\n"
            "t0 = time.perf_counter()\n"
            "with torch.profiler.profile() as prof:\n"
            "    sh_basis(x, 8)\n"
            "print(time.perf_counter() - t0, len(prof.events()))\n"
            "names = [e.name for e in prof.events()]\n"
            "assert names.count('torch_sh::sh_forward') == 1, names\n"
            "print(_fused.info('sh')['how'])\n")
    r = run(code, tmp_path, TORCH_SH_NO_PREBUILT="0")
    assert r.returncode == 0, r.stderr[-2000:]
    seconds, n_events, how = r.stdout.split()
    assert how == "prebuilt" and int(n_events) <= 50 and float(seconds) <= 2.0, r.stdout
    assert not (tmp_path / "ext").exists()                 # nothing compiled, nothing cached


def test_kernels_names_every_family_and_why(monkeypatch):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        k = torch_sh.kernels()
    assert list(k) == list(_fused.EXTENSIONS)
    for ext, v in k.items():
        assert v["fused"] == _fused.available(ext) and v["how"] in (
            "prebuilt", "cached", "built", "eager") and v["why"], (ext, v)
    monkeypatch.setenv("TORCH_SH_NO_EXT", "1")
    assert all(not v["fused"] and "TORCH_SH_NO_EXT" in v["why"]
               for v in torch_sh.kernels().values())


def test_setup_builds_every_family():
    """setup.py takes its extensions from EXTENSIONS (a family added there is built too),
    with the JIT build's flags."""
    spec = importlib.util.spec_from_file_location("torch_sh_setup", ROOT / "setup.py")
    setup = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(setup)                    # not __main__: setup() is not run
    exts, command = setup._kernels()
    assert [e.name for e in exts] == [f"torch_sh._kernels.{x}" for x in _fused.EXTENSIONS]
    for e in exts:
        family = e.name.rsplit(".", 1)[1]
        assert e.sources == [f"torch_sh/csrc/{s}" for s in _fused.EXTENSIONS[family]]
        assert all(f in e.extra_compile_args for f in _fused._flags()[0]) and e.optional
    assert command.__name__ == "BuildKernels"


# ----------------------------------------------------------------------------- conventions
def test_version_has_one_source():
    assert torch_sh.__version__ == importlib.metadata.version("torch_sh")
    assert f'"{torch_sh.__version__}"' not in (ROOT / "torch_sh" / "__init__.py").read_text()
    r = subprocess.run([sys.executable, "-m", "torch_sh", "--version"], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == f"torch-sh {torch_sh.__version__}", r


def test_log_level_shows_the_loader_messages(tmp_path, fused):
    lib = cached_lib(fused)                 # prebuilt (sh.cpython-…so) or a JIT build
    d = tmp_path / "ext" / _fused._name("sh")
    d.mkdir(parents=True)
    shutil.copy(lib, d / f"{_fused._name('sh')}.so")   # where the loader looks for a JIT build
    quiet = run(["-m", "torch_sh", "build", "sh"], tmp_path)
    loud = run(["-m", "torch_sh", "-v", "build", "sh"], tmp_path)
    debug = run(["-m", "torch_sh", "--log-level", "debug", "build", "sh"], tmp_path)
    assert quiet.returncode == loud.returncode == debug.returncode == 0, loud.stderr[-1000:]
    assert "INFO torch_sh: fused kernel 'sh': cached" in loud.stderr
    assert "INFO" not in quiet.stderr and "INFO torch_sh" in debug.stderr
    bad = run(["-m", "torch_sh", "--log-level", "loud", "build"], tmp_path)
    assert bad.returncode == 2 and "expected one of debug, info" in bad.stderr


def test_missing_extra_is_one_clear_line(monkeypatch, tmp_path):
    from torch_sh import io, splats

    monkeypatch.setitem(sys.modules, "OpenEXR", None)    # import OpenEXR → ImportError
    monkeypatch.setitem(sys.modules, "plyfile", None)
    with pytest.raises(ImportError, match=r"^install torch_sh\[io\] to read and write EXR "
                                          r"files \(pip install 'torch_sh\[io\]'"):
        io.write_exr(tmp_path / "a.exr", torch.zeros(3, 2, 2))
    (tmp_path / "a.ply").write_bytes(b"ply\n")
    with pytest.raises(ImportError, match=r"install torch_sh\[splats\] to read PLY files"):
        splats.read_ply(tmp_path / "a.ply")


# ----------------------------------------------------------------------------- .to
def test_gbuffer_to_moves_floating_fields_only():
    g = GBuffer(normal=torch.ones(1, 3, 2, 2), mask=torch.ones(1, 1, 2, 2, dtype=torch.bool),
                material=torch.zeros(1, 1, 2, 2, dtype=torch.int64))
    h = g.to(torch.float64)
    assert h.normal.dtype == torch.float64 and torch.equal(h.normal, g.normal.double())
    assert h.mask.dtype == torch.bool and h.material.dtype == torch.int64
    assert g.normal.dtype == torch.float32                      # g itself is unchanged
    assert g.to("cpu") is g and g.to("cpu", torch.float32) is g
    assert g.to(dtype=torch.float16).normal.dtype == torch.float16
    assert g.to("meta", torch.float64).normal.device.type == "meta"


def test_environment_to():
    env = Environment(torch.rand(3, 8, 16))
    e64 = env.to(torch.float64)
    assert e64.dtype == torch.float64 and e64.layout == env.layout
    assert e64.chain_height == env.chain_height and env.dtype == torch.float32
    torch.testing.assert_close(e64.sh(2), env.sh(2).double(), rtol=1e-6, atol=1e-6)
    assert env.to("cpu") is env and env.to(device="cpu", dtype=torch.float32) is env


def test_splats_to():
    s = Splats(means=torch.zeros(2, 3), features_dc=torch.zeros(2, 3),
               features_rest=torch.zeros(2, 9), opacities=torch.zeros(2))
    d = s.to(torch.float64)
    assert all(getattr(d, r).dtype == torch.float64
               for r in ("means", "features_dc", "features_rest", "opacities"))
    assert d.log_scales is None and d.ply is s.ply and s.means.dtype == torch.float32
    assert s.to("cpu") is s and len(s.to("cpu", torch.float64)) == 2


def test_sh_basis_first_call_in_this_process_is_fused(fused):
    """The loader path the suite runs with (prebuilt in an installed checkout, else cached)
    gives the fused kernel: one C++ call."""
    with torch.profiler.profile() as prof:
        sh_out = torch_sh.sh_basis(random_dirs(100), 4)
    assert sh_out.shape == (100, 25)
    assert [e.name for e in prof.events()].count("torch_sh::sh_forward") == 1
