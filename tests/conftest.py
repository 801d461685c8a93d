"""Shared fixtures: dtypes, devices, the tolerance table and the real-data folder."""

import os
import tempfile
import warnings
from pathlib import Path

import pytest
import torch

#: One table of tolerances: absolute errors of values of O(1) (docs/conventions.md, dtypes).
TOL = {torch.float64: 1e-12, torch.float32: 1e-5}

#: The real environment maps of the ``realdata`` tests: ``$TORCH_SH_ENVMAPS``, else the
#: checkout's ``data/envmaps/`` (not committed; the tests skip where it is absent).
ENVMAPS = Path(os.environ.get("TORCH_SH_ENVMAPS",
                              Path(__file__).resolve().parents[1] / "data" / "envmaps"))


# The on-disk cache of chains and DFG tables (torch_sh._diskcache) of this test session: a
# fresh folder, so that no test reads what another run (or older code) wrote.
os.environ.setdefault("TORCH_SH_CACHE_DIR", tempfile.mkdtemp(prefix="torch_sh_cache_"))


def _devices():
    devs = ["cpu"]
    if torch.cuda.is_available():
        devs.append("cuda")
    return devs


@pytest.fixture(params=[torch.float32, torch.float64], ids=["f32", "f64"])
def dtype(request):
    return request.param


@pytest.fixture(params=_devices())
def device(request):
    return torch.device(request.param)


@pytest.fixture
def envmaps():
    if not ENVMAPS.is_dir():
        pytest.skip(f"real environment maps not found at {ENVMAPS}")
    return ENVMAPS


def random_dirs(n, dtype=torch.float64, seed=0, device="cpu"):
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(n, 3, generator=g, dtype=torch.float64)
    return torch.nn.functional.normalize(d, dim=-1).to(dtype=dtype, device=device)


@pytest.fixture(scope="session")
def fused():
    """torch_sh._fused with its extension built (skips where it cannot be, or where
    TORCH_SH_NO_EXT is set)."""
    from torch_sh import _fused

    if os.environ.get("TORCH_SH_NO_EXT", "") not in ("", "0"):
        pytest.skip("TORCH_SH_NO_EXT is set")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        if not _fused.load_extension():
            pytest.skip(f"fused kernel not built here: {_fused.info().get('error')}")
    return _fused


def require_family(fused, ext: str):
    """``fused`` (the fixture) with the kernel family ``ext`` built; skips where it cannot be
    (the reason: the loader's error)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        if not fused.load_extension(ext):
            pytest.skip(f"{ext} kernel not built here: {fused.info(ext).get('error')}")
    return fused


def run_cli(argv, capsys):
    """(exit code, stdout, stderr) of ``torch_sh.cli.main(argv)``, argparse's exits included."""
    from torch_sh.cli import main

    capsys.readouterr()
    try:
        code = main([str(a) for a in argv])
    except SystemExit as e:
        code = e.code
    out, err = capsys.readouterr()
    return code, out, err
