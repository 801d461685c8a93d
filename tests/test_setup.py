"""setup.py's build of the fused kernels into the package (install and editable install)."""

import json
from pathlib import Path

import pytest

from tests.test_packaging import _setup_module


def test_an_inplace_build_on_a_fresh_clone_installs_every_family(tmp_path, monkeypatch):
    """``pip install -e .`` on a fresh clone (no torch_sh/_kernels/: git ignores it) puts
    every family's library into the source tree and lists it in built.json: setuptools'
    copy into the missing folder failed, and every family fell back to compiling at first
    use."""
    from setuptools import Distribution
    from torch.utils.cpp_extension import BuildExtension

    setup = _setup_module()
    exts, command = setup._kernels()
    monkeypatch.setattr(setup, "ROOT", tmp_path)      # built.json of the in-place build
    monkeypatch.chdir(tmp_path)                       # setuptools copies relative to it
    monkeypatch.setenv("TORCH_SH_CACHE_DIR", "off")
    (tmp_path / "torch_sh").mkdir()

    def fake_compile(self, ext):
        target = Path(self.get_ext_fullpath(ext.name))
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(b"library of " + ext.name.encode())

    monkeypatch.setattr(BuildExtension, "build_extensions",
                        lambda self: [self.build_extension(e) for e in self.extensions])
    monkeypatch.setattr(BuildExtension, "build_extension", fake_compile)
    cmd = command(Distribution({"ext_modules": exts}))
    cmd.initialize_options()
    cmd.inplace = True
    cmd.build_lib, cmd.build_temp = str(tmp_path / "build"), str(tmp_path / "tmp")
    cmd.finalize_options()
    cmd.run()
    record = json.loads((tmp_path / "torch_sh" / "_kernels" / "built.json").read_text())
    families = [e.name.rsplit(".", 1)[1] for e in exts]
    assert sorted(record["families"]) == sorted(families)
    for family, entry in record["families"].items():
        library = tmp_path / "torch_sh" / "_kernels" / entry["file"]
        assert library.read_bytes() == b"library of torch_sh._kernels." + family.encode()


def test_reading_the_build_config_leaves_the_packages_ops_alone(fused):
    """setup.py reads torch_sh/_fused.py for the extension list; in a process that imported
    torch_sh (the tests), a second copy of the module re-registered every torch.library op
    over the package's, and a compiled rotate of a non-rotation then failed inside that
    copy ('attempted relative import with no known parent package') instead of refusing
    it. Found when the full suite ran test_build before test_compile."""
    import torch

    from tests.conftest import require_family
    from torch_sh import rotation

    require_family(fused, "rotation")
    _setup_module()._kernels()
    f = torch.compile(rotation.rotate, fullgraph=True)
    c = torch.randn(2, 1, 9, dtype=torch.float64)
    R = torch.eye(3, dtype=torch.float64).repeat(2, 1, 1)
    f(c, R)
    R[1, 2, 2] = -1.0
    with pytest.raises(ValueError, match="rotation"):
        f(c, R)
