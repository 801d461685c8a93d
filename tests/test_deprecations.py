"""Deprecated names warn and keep working: ``torch_sh.glossy`` (an alias of
``torch_sh.shading.sh_specular``) and ``rotate_z`` (``rotate_about_z`` with an angle)."""

import importlib
import math
import subprocess
import sys

import pytest
import torch

import torch_sh
from torch_sh.rotation import rotate_about_z, rotate_z


def test_glossy_alias_warns_on_import_and_keeps_the_objects():
    import torch_sh.shading.sh_specular as sh

    sys.modules.pop("torch_sh.glossy", None)
    with pytest.warns(DeprecationWarning, match="torch_sh.shading.sh_specular"):
        glossy = importlib.import_module("torch_sh.glossy")
    assert glossy.__all__ == sh.__all__
    assert all(getattr(glossy, n) is getattr(sh, n) for n in sh.__all__)


def test_importing_torch_sh_does_not_import_the_deprecated_alias():
    code = ("import sys, warnings; warnings.simplefilter('error', DeprecationWarning); "
            "import torch_sh; print('torch_sh.glossy' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert r.stdout.strip() == "False"
    assert "glossy" not in torch_sh.__all__


def test_rotate_z_warns_and_equals_rotate_about_z():
    c = torch.randn(2, 3, 16, dtype=torch.float64)
    a = torch.tensor([0.3, -2.0], dtype=torch.float64)
    with pytest.warns(DeprecationWarning, match="rotate_about_z"):
        out = rotate_z(c, a[:, None])
    torch.testing.assert_close(out, rotate_about_z(c, a.cos()[:, None], a.sin()[:, None]),
                               rtol=0, atol=0)
    assert torch_sh.rotate_z is rotate_z  # still importable from the package
    with pytest.warns(DeprecationWarning):
        q = rotate_z(torch.tensor([[0.0, 0.0, 0.0, 1.0]]), torch.tensor(math.pi / 2))
    torch.testing.assert_close(q, torch.tensor([[0.0, 1.0, 0.0, 0.0]]), rtol=0, atol=1e-6)
