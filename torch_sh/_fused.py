"""Fused CPU kernels: loader, and the autograd wrapper of :func:`torch_sh.sh_basis`.

One extension per kernel family (:data:`EXTENSIONS`), so that each builds, caches and
falls back on its own: ``"sh"`` — the basis (``csrc/sh_basis.cpp``) and the 9-term forward
of :func:`torch_sh.shade_diffuse` (``csrc/diffuse.cpp``), ops ``torch.ops.torch_sh``; the
others register ``torch.ops.torch_sh_<family>`` (:func:`ops`).

The C++ sources ship in the package (``torch_sh/csrc/*.cpp``) and are compiled on
first use with ``torch.utils.cpp_extension.load`` into torch's extension cache
(``$TORCH_EXTENSIONS_DIR`` or ``~/.cache/torch_extensions``), which persists between runs;
later processes load the cached library directly. Where that fails (no compiler, no
ninja, a build error) torch_sh warns once and keeps its eager path. ``TORCH_SH_NO_EXT=1``
forces the eager path.

Convention and values as the eager path (real orthonormal SH, no Condon–Shortley phase,
flat index ``l(l+1) + m``): the same recurrence and rounding steps, multiply-adds fused
where torch's own kernels fuse them, so that on the same unit vectors float32 values are
bit-identical. The length is the IEEE (correctly rounded) square root, which ``torch.sqrt``
(MKL's vector sqrt) is not always: normalised values then differ from the eager ones by
the rounding of one unit vector, within the float32 bound ``6e-8·(l+1)²`` of a band.
One ``at::parallel_for`` per call (threads share blocks of 16 points): one fork/join per
call, not per op.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import sys
import threading
import time
import warnings
from pathlib import Path

import torch
from torch import Tensor

__all__ = ["EXTENSIONS", "available", "load_extension", "info", "usable", "ops", "FusedSH",
           "fill", "diffuse"]

#: Kernel family → its C++ sources in ``torch_sh/csrc``.
EXTENSIONS = {"sh": ("sh_basis.cpp", "diffuse.cpp"), "splats": ("splats.cpp",),
              "rotation": ("rotation.cpp",), "glossy": ("glossy.cpp",),
              "prefiltered": ("prefiltered.cpp",)}
_lock = threading.Lock()
#: family → loader record, set once: "ok", and "path", "built", "build_seconds", "load_seconds"
_states: dict[str, dict] = {}


def _sources(ext: str) -> list[Path]:
    return [Path(__file__).with_name("csrc") / f for f in EXTENSIONS[ext]]


def _flags() -> tuple[list[str], list[str]]:
    """Compiler and linker flags: optimised, OpenMP where torch's ATen uses it (Linux)."""
    if sys.platform == "win32":
        return ["/O2", "/openmp", "/fp:precise"], []
    # no errno or FP-trap semantics (so sqrt and selects vectorise); no implicit a·b+c
    # contraction: the kernel fuses exactly where torch's own kernels do
    flags = ["-O3", "-fno-math-errno", "-fno-trapping-math", "-ffp-contract=off"]
    if sys.platform.startswith("linux"):
        return flags + ["-fopenmp"], ["-fopenmp"]
    return flags, []  # macOS: serial kernel (no OpenMP flag without libomp)


def _name(ext: str) -> str:
    """Extension name keyed by sources, the shared headers (``csrc/*.h``), flags and torch
    version (one cache folder each)."""
    cflags, ldflags = _flags()
    headers = sorted(Path(__file__).with_name("csrc").glob("*.h"))  # shared by the families
    h = hashlib.sha256(b"".join(f.read_bytes() for f in [*_sources(ext), *headers]))
    h.update(repr((cflags, ldflags, torch.__version__)).encode())
    return f"torch_sh_{'sh_basis' if ext == 'sh' else ext}_{h.hexdigest()[:12]}"


def _load(ext: str) -> dict:
    from torch.utils import cpp_extension

    name = _name(ext)
    build_dir = Path(cpp_extension._get_build_directory(name, verbose=False))
    lib = build_dir / f"{name}.so"
    timing = build_dir / "build_seconds.txt"
    t0 = time.perf_counter()
    if lib.is_file():  # cached: skip ninja
        try:
            torch.ops.load_library(str(lib))
            seconds = float(timing.read_text()) if timing.is_file() else float("nan")
            return {"ok": True, "path": str(lib), "built": False, "build_seconds": seconds,
                    "load_seconds": time.perf_counter() - t0}
        except (OSError, RuntimeError, ValueError):
            pass  # partial or stale file: let load() rebuild it under its lock
    cflags, ldflags = _flags()
    logging.getLogger("torch_sh").info("compiling the fused CPU kernel %r into %s (first use, "
                                       "about a minute)", ext, build_dir)
    path = cpp_extension.load(name, [str(f) for f in _sources(ext)], extra_cflags=cflags,
                              extra_ldflags=ldflags, build_directory=str(build_dir),
                              is_python_module=False, verbose=False)
    seconds = time.perf_counter() - t0
    with contextlib.suppress(OSError):  # a record only: never a reason to fail
        timing.write_text(f"{seconds:.3f}\n")
    return {"ok": True, "path": path, "built": True, "build_seconds": seconds,
            "load_seconds": seconds}


def load_extension(ext: str = "sh") -> bool:
    """Build (first use) or load the family's extension once per process; False if
    impossible.

    Never raises: a failure warns once (RuntimeWarning) and the eager path is used.
    """
    state = _states.get(ext)
    if state:
        return state["ok"]
    with _lock:
        if ext not in _states:
            try:
                _states[ext] = _load(ext)
            except Exception as e:  # no compiler, no ninja, build or load error
                warnings.warn(f"torch_sh: fused CPU kernel {ext!r} unavailable, using the eager "
                              f"path ({type(e).__name__}: {str(e).strip()[:500]})",
                              RuntimeWarning, stacklevel=2)
                _states[ext] = {"ok": False, "error": repr(e)}
    return _states[ext]["ok"]


def available(ext: str = "sh") -> bool:
    """Whether the family's fused kernel is usable (builds it on first call); honours
    TORCH_SH_NO_EXT."""
    return os.environ.get("TORCH_SH_NO_EXT", "") in ("", "0") and load_extension(ext)


def info(ext: str = "sh") -> dict:
    """Loader record: ``ok``, ``path``, ``built`` (this process compiled it),
    ``build_seconds`` (measured first build, kept next to the library), ``load_seconds``."""
    return dict(_states.get(ext, {}))


def usable(t: Tensor, ext: str = "sh") -> bool:
    """The fused kernel serves CPU float32/float64 tensors outside tracing/compilation."""
    return (t.device.type == "cpu" and t.dtype in (torch.float32, torch.float64)
            and not torch.compiler.is_compiling() and available(ext))


def ops(ext: str = "sh"):
    """The family's op namespace, ``torch.ops.torch_sh`` (``"sh"``) or
    ``torch.ops.torch_sh_<ext>``; RuntimeError where the extension is unavailable."""
    if not load_extension(ext):
        raise RuntimeError(f"torch_sh fused kernel {ext!r} unavailable: "
                           f"{_states[ext].get('error')}")
    return torch.ops.torch_sh if ext == "sh" else getattr(torch.ops, f"torch_sh_{ext}")


_ops = ops


def fill(xyz: Tensor, l_max: int, out: Tensor, normalize: bool = False) -> Tensor:
    """Write the SH of ``xyz`` ``(N, 3)`` into contiguous ``out`` ``(N, K)`` (no autograd);
    the arguments of ``basis._solid_fast``, whose drop-in it is."""
    _ops().sh_forward(xyz, l_max, normalize, out)
    return out


def diffuse(n: Tensor, alb: Tensor, w: Tensor, clamp: bool, out: Tensor) -> Tensor:
    """Write the 9-term diffuse shading into ``out (max(G, B_l), C, N)`` (no autograd):
    ``n (G, 3, N)``, ``alb (G, C, N)``, Horner weights ``w (B_l, C, 10)``, unit pixel
    strides; the contract of ``shading.diffuse._quad_reference`` (``csrc/diffuse.cpp``)."""
    _ops().diffuse_quad(n, alb, w, clamp, out)
    return out


class FusedSH(torch.autograd.Function):
    """Fused forward and analytic backward; a double backward (``create_graph=True``)
    goes through the eager out-of-place reference, as :class:`basis._SolidHarmonics`."""

    @staticmethod
    def forward(ctx, xyz: Tensor, l_max: int, normalize: bool) -> Tensor:
        out = xyz.new_empty(xyz.shape[0], (l_max + 1) ** 2)
        _ops().sh_forward(xyz, l_max, normalize, out)
        ctx.save_for_backward(xyz)
        ctx.l_max, ctx.normalize = l_max, normalize
        return out

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        (xyz,) = ctx.saved_tensors
        L, normalize = ctx.l_max, ctx.normalize
        if torch.is_grad_enabled():  # create_graph=True: keep the computation traced
            from .basis import _traced_backward  # basis imports this module

            return _traced_backward(xyz, L, normalize, grad_out), None, None
        return _ops().sh_backward(xyz, L, normalize, grad_out), None, None
