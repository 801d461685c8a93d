"""Fused CPU kernels: loader, ``torch.library`` custom ops, and the wrappers the library calls.

One extension per kernel family (:data:`EXTENSIONS`), so that each loads and falls back on
its own: ``"sh"`` — the basis (``csrc/sh_basis.cpp``) and the 9-term forward of
:func:`torch_sh.shade_diffuse` (``csrc/diffuse.cpp``), C++ ops ``torch.ops.torch_sh``; the
others register ``torch.ops.torch_sh_<family>`` (:func:`ops`).

**How a family's library arrives** (first use in a process, :func:`load_extension`):

1. *prebuilt*: ``pip install`` / ``pip wheel`` compile every family into the package
   (``torch_sh/_kernels/``, recorded in ``built.json`` by ``setup.py``); it is loaded when
   its record matches this torch version, these sources and flags (:func:`_name`).
2. *cached*: an earlier JIT build in torch's extension cache (``$TORCH_EXTENSIONS_DIR`` or
   ``~/.cache/torch_extensions``).
3. *JIT*: compiled now with ``torch.utils.cpp_extension.load`` (about a minute, logged).

Where all fail (no compiler, a build error) torch_sh warns once and keeps the eager path;
the failure is recorded in the cache (``build_failed.txt`` in the family's folder, keyed by
sources, flags and torch version), so later processes (every torchrun rank) do not retry:
they warn once and run eager. ``python -m torch_sh.build`` (``torch-sh build``) clears the
record and builds again. ``TORCH_SH_NO_EXT=1`` forces the eager path,
``TORCH_SH_NO_PREBUILT=1`` skips step 1. :func:`kernels` says which path each family takes,
and why.

**torch.compile**: every kernel is also a ``torch.library`` custom op (namespace
``torch.ops.torch_sh_fused``) with a fake (meta-shape) kernel and, where it has one, its
autograd formula, so a compiled graph (``fullgraph=True``) calls the fused kernel. Eager
calls go to the C++ ops directly (a Python custom op costs ~40 µs of dispatch per call);
while compiling the wrappers below call the custom ops. The path a graph takes is fixed
when it is compiled.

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
import json
import logging
import math
import os
import sys
import threading
import time
import warnings
from pathlib import Path
from typing import Optional

import torch
from torch import Tensor

__all__ = ["EXTENSIONS", "available", "load_extension", "info", "usable", "ops", "kernels",
           "build", "FusedSH", "fill", "diffuse", "glossy", "rotation_blocks",
           "rotation_rotate", "splats_affine"]

#: Kernel family → its C++ sources in ``torch_sh/csrc``.
EXTENSIONS = {"sh": ("sh_basis.cpp", "diffuse.cpp"), "splats": ("splats.cpp",),
              "rotation": ("rotation.cpp",), "glossy": ("glossy.cpp",),
              "prefiltered": ("prefiltered.cpp",)}
#: Folder of the libraries ``setup.py`` builds into the package, and their record.
PREBUILT_DIR = Path(__file__).with_name("_kernels")
PREBUILT_RECORD = PREBUILT_DIR / "built.json"
#: Name of the file recording a failed build, in the family's extension-cache folder.
FAILED = "build_failed.txt"
_log = logging.getLogger("torch_sh")
_lock = threading.RLock()
#: family → loader record, set once: "ok", "how" (prebuilt, cached, built, eager), "why",
#: "path", "built", "build_seconds", "load_seconds"; "error" where not ok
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
    version (one cache folder each; a prebuilt library records the name it was built as)."""
    cflags, ldflags = _flags()
    headers = sorted(Path(__file__).with_name("csrc").glob("*.h"))  # shared by the families
    h = hashlib.sha256(b"".join(f.read_bytes() for f in [*_sources(ext), *headers]))
    h.update(repr((cflags, ldflags, torch.__version__)).encode())
    return f"torch_sh_{'sh_basis' if ext == 'sh' else ext}_{h.hexdigest()[:12]}"


# ----------------------------------------------------------------------------- loading
def _prebuilt(ext: str) -> tuple[Path | None, str]:
    """The package's prebuilt library of ``ext`` if it matches this torch and these sources
    (else None), and why. ``TORCH_SH_NO_PREBUILT=1`` ignores it (the JIT path)."""
    if os.environ.get("TORCH_SH_NO_PREBUILT", "") not in ("", "0"):
        return None, "TORCH_SH_NO_PREBUILT is set"
    try:
        record = json.loads(PREBUILT_RECORD.read_text())
    except (OSError, ValueError):
        return None, "no prebuilt library in the package"
    entry = record.get("families", {}).get(ext)
    if not isinstance(entry, dict):
        return None, "not prebuilt at install"
    if record.get("torch") != torch.__version__:
        return None, (f"the prebuilt library is for torch {record.get('torch')}, "
                      f"this is torch {torch.__version__}")
    path = PREBUILT_DIR / str(entry.get("file"))
    if entry.get("name") != _name(ext) or not path.is_file():
        return None, "the prebuilt library is stale (sources or flags changed)"
    return path, f"prebuilt at install for torch {torch.__version__}"


def _build_dir(ext: str) -> Path:
    from torch.utils import cpp_extension

    return Path(cpp_extension._get_build_directory(_name(ext), verbose=False))


class _Recorded(RuntimeError):
    """A failed build recorded in the cache by an earlier process."""


def _load(ext: str) -> dict:
    t0 = time.perf_counter()
    lib, why = _prebuilt(ext)
    if lib is not None:
        torch.ops.load_library(str(lib))
        return {"ok": True, "how": "prebuilt", "why": why, "path": str(lib), "built": False,
                "build_seconds": float("nan"), "load_seconds": time.perf_counter() - t0}
    name, build_dir = _name(ext), _build_dir(ext)
    cached, timing, failed = build_dir / f"{name}.so", build_dir / "build_seconds.txt", \
        build_dir / FAILED
    if cached.is_file():  # an earlier JIT build: skip ninja
        try:
            torch.ops.load_library(str(cached))
            seconds = float(timing.read_text()) if timing.is_file() else float("nan")
            return {"ok": True, "how": "cached", "why": f"{why}; JIT-built earlier",
                    "path": str(cached), "built": False, "build_seconds": seconds,
                    "load_seconds": time.perf_counter() - t0}
        except (OSError, RuntimeError, ValueError):
            pass  # partial or stale file: let load() rebuild it under its lock
    if failed.is_file():
        first = (failed.read_text(errors="replace").strip().splitlines() or ["?"])[0]
        raise _Recorded(f"its build failed earlier on this machine ({first[:300]}; record "
                        f"{failed}); run `python -m torch_sh.build` to try again")
    return _compile(ext, why)


def _compile(ext: str, why: str) -> dict:
    """JIT-compile ``ext`` into the extension cache and load it; a failure is recorded."""
    from torch.utils import cpp_extension

    name, build_dir = _name(ext), _build_dir(ext)
    cflags, ldflags = _flags()
    _log.warning("torch_sh: compiling the fused CPU kernel %r into %s (%s; about a minute, "
                 "once per machine)", ext, build_dir, why)
    t0 = time.perf_counter()
    try:
        path = cpp_extension.load(name, [str(f) for f in _sources(ext)], extra_cflags=cflags,
                                  extra_ldflags=ldflags, build_directory=str(build_dir),
                                  is_python_module=False, verbose=False)
    except Exception as e:
        with contextlib.suppress(OSError):  # a record only: never a reason to fail
            (build_dir / FAILED).write_text(f"{type(e).__name__}: {' '.join(str(e).split())}\n"
                                            f"torch {torch.__version__}, {time.ctime()}\n")
        raise
    seconds = time.perf_counter() - t0
    with contextlib.suppress(OSError):
        (build_dir / "build_seconds.txt").write_text(f"{seconds:.3f}\n")
    return {"ok": True, "how": "built", "why": f"{why}; JIT-compiled in {seconds:.0f} s",
            "path": path, "built": True, "build_seconds": seconds, "load_seconds": seconds}


def _prefiltered_fakes() -> None:
    """Fake kernels of the ``prefiltered`` C++ ops (functional, called directly: a compiled
    graph calls them too): ``(B, N, C)`` with ``levels`` ``(H_j, W_j + 2, B·C)``."""
    def out(rows: Tensor, levels: list[Tensor], batch: int) -> Tensor:
        return rows.new_empty(batch, rows.shape[0], levels[0].shape[2] // max(batch, 1))

    torch.library.register_fake("torch_sh_prefiltered::chain_sample")(
        lambda dirs, alpha, levels, a1, top, batch: out(dirs, levels, batch))
    torch.library.register_fake("torch_sh_prefiltered::fis_forward")(
        lambda frames, sin_o, cos_o, alpha, weights, dfg, u, levels, a1, top, batch, *rest:
        out(frames, levels, batch))


#: family → registration of fake kernels on its C++ ops, run once the library is loaded
_FAKES = {"prefiltered": _prefiltered_fakes}


def _loaded(ext: str, state: dict) -> dict:
    """Record a loaded family (registering its C++ ops' fake kernels, if any)."""
    if ext in _FAKES:
        _FAKES[ext]()
    _log.info("torch_sh: fused kernel %r: %s (%s)", ext, state["how"], state["path"])
    return state


def load_extension(ext: str = "sh") -> bool:
    """Load (or build, see the module docstring) the family's library once per process;
    False if impossible.

    Never raises: a failure warns once (RuntimeWarning) and the eager path is used.
    """
    state = _states.get(ext)
    if state:
        return state["ok"]
    with _lock:
        if ext not in _states:
            try:
                _states[ext] = _loaded(ext, _load(ext))
            except Exception as e:  # no compiler, no ninja, build or load error
                msg = f"{type(e).__name__}: {' '.join(str(e).split())[:500]}"
                warnings.warn(f"torch_sh: fused CPU kernel {ext!r} unavailable, using the eager "
                              f"path ({msg})", RuntimeWarning, stacklevel=2)
                _states[ext] = {"ok": False, "how": "eager", "why": msg, "error": repr(e)}
    return _states[ext]["ok"]


def _disabled() -> bool:
    return os.environ.get("TORCH_SH_NO_EXT", "") not in ("", "0")


def available(ext: str = "sh") -> bool:
    """Whether the family's fused kernel is usable (loads it on first call); honours
    TORCH_SH_NO_EXT."""
    return not _disabled() and load_extension(ext)


@torch.compiler.assume_constant_result
def _available_constant(ext: str) -> bool:
    """:func:`available` as a constant of a compiled graph (Dynamo does not trace the lock)."""
    return available(ext)


@torch.compiler.assume_constant_result
def threads() -> int:
    """``torch.get_num_threads()``, also while compiling (a constant of the graph: Dynamo
    does not trace a torch function returning an int); the kernels' task count."""
    return torch.get_num_threads()


def info(ext: str = "sh") -> dict:
    """Loader record: ``ok``, ``how`` (prebuilt, cached, built, eager), ``why``, ``path``,
    ``built`` (this process compiled it), ``build_seconds`` (measured at the JIT build, kept
    next to the library), ``load_seconds``."""
    return dict(_states.get(ext, {}))


def usable(t: Tensor, ext: str = "sh") -> bool:
    """The fused kernel serves CPU float32/float64 tensors (also while compiling: the graph
    then calls the family's custom op)."""
    return (t.device.type == "cpu" and t.dtype in (torch.float32, torch.float64)
            and (_available_constant(ext) if torch.compiler.is_compiling() else available(ext)))


def kernels() -> dict[str, dict]:
    """Each family's path, loading it if needed: ``{family: {"fused": bool, "how": prebuilt
    | cached | built | eager, "why": str, "path": str | None}}``.

    Example::

        >>> torch_sh.kernels()["sh"]["how"]  # doctest: +SKIP
        'prebuilt'
    """
    out = {}
    for ext in EXTENSIONS:
        if _disabled():
            out[ext] = {"fused": False, "how": "eager", "path": None,
                        "why": "TORCH_SH_NO_EXT is set"}
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # the reason is returned instead
            ok = load_extension(ext)
        s = _states[ext]
        out[ext] = {"fused": ok, "how": s["how"], "why": s["why"], "path": s.get("path")}
    return out


def build(ext: str, force: bool = False) -> dict:
    """Make ``ext``'s library available to later processes (``python -m torch_sh.build``):
    nothing where a matching prebuilt library (or, unless ``force``, a cached JIT build) is
    there; else clear any failure record and JIT-compile it now. Raises on a build error.
    Returns the loader record of this process. Call it before the family is loaded."""
    lib, why = _prebuilt(ext)
    if lib is not None:
        return {"ok": True, "how": "prebuilt", "why": why, "path": str(lib), "built": False}
    build_dir = _build_dir(ext)
    (build_dir / FAILED).unlink(missing_ok=True)
    if force:
        (build_dir / f"{_name(ext)}.so").unlink(missing_ok=True)
    with _lock:
        if ext in _states:
            raise RuntimeError(f"fused kernel {ext!r} is already loaded in this process")
        _states[ext] = _loaded(ext, _load(ext))
        return dict(_states[ext])


def ops(ext: str = "sh"):
    """The family's C++ op namespace, ``torch.ops.torch_sh`` (``"sh"``) or
    ``torch.ops.torch_sh_<ext>``; RuntimeError where the extension is unavailable."""
    if not load_extension(ext):
        raise RuntimeError(f"torch_sh fused kernel {ext!r} unavailable: "
                           f"{_states[ext].get('error')}")
    return torch.ops.torch_sh if ext == "sh" else getattr(torch.ops, f"torch_sh_{ext}")


# ----------------------------------------------------------------------------- custom ops
# One ``torch.ops.torch_sh_fused`` op per kernel: functional where the C++ op fills ``out``
# and returns a margin or an index (the checks run inside the op, so a graph never breaks
# on them), with a fake kernel for shapes and, where differentiable, its backward.
_NS = "torch_sh_fused"


def _n_coeffs(l_max: int) -> int:
    return (l_max + 1) ** 2


@torch.library.custom_op(f"{_NS}::sh_basis", mutates_args=())
def _sh_basis_op(xyz: Tensor, l_max: int, normalize: bool) -> Tensor:
    """``(N, 3) → (N, (l_max+1)²)``, the fused forward of :func:`torch_sh.sh_basis`."""
    out = xyz.new_empty(xyz.shape[0], _n_coeffs(l_max))
    ops("sh").sh_forward(xyz, l_max, normalize, out)
    return out


@_sh_basis_op.register_fake
def _(xyz, l_max, normalize):
    return xyz.new_empty(xyz.shape[0], _n_coeffs(l_max))


@torch.library.custom_op(f"{_NS}::sh_basis_backward", mutates_args=())
def _sh_basis_backward_op(xyz: Tensor, l_max: int, normalize: bool, grad: Tensor) -> Tensor:
    """``∂/∂xyz`` ``(N, 3)`` of ``Σ grad · sh_basis(xyz)`` (``grad`` ``(N, K)``)."""
    return ops("sh").sh_backward(xyz, l_max, normalize, grad)


@_sh_basis_backward_op.register_fake
def _(xyz, l_max, normalize, grad):
    return torch.empty_like(xyz, memory_format=torch.contiguous_format)


def _sh_basis_setup(ctx, inputs, output):
    xyz, ctx.l_max, ctx.normalize = inputs
    ctx.save_for_backward(xyz)


def _sh_basis_grad(ctx, grad: Tensor):
    (xyz,) = ctx.saved_tensors
    if torch.is_grad_enabled():  # create_graph=True: keep the computation traced
        from .basis import _traced_backward  # basis imports this module

        return _traced_backward(xyz, ctx.l_max, ctx.normalize, grad), None, None
    return _sh_basis_backward_op(xyz, ctx.l_max, ctx.normalize, grad), None, None


_sh_basis_op.register_autograd(_sh_basis_grad, setup_context=_sh_basis_setup)


@torch.library.custom_op(f"{_NS}::sh_basis_out", mutates_args=("out",))
def _sh_basis_out_op(xyz: Tensor, l_max: int, normalize: bool, out: Tensor) -> None:
    ops("sh").sh_forward(xyz, l_max, normalize, out)


@_sh_basis_out_op.register_fake
def _(xyz, l_max, normalize, out):
    return None


@torch.library.custom_op(f"{_NS}::diffuse", mutates_args=("out",))
def _diffuse_op(n: Tensor, alb: Tensor, w: Tensor, clamp: bool, out: Tensor) -> None:
    ops("sh").diffuse_quad(n, alb, w, clamp, out)


@_diffuse_op.register_fake
def _(n, alb, w, clamp, out):
    return None


@torch.library.custom_op(f"{_NS}::glossy", mutates_args=())
def _glossy_op(normal: Tensor, view: Tensor, roughness: Tensor, weights: Tensor,
               table: Tensor, rvalues: Tensor, light: Tensor, blocks: Tensor) -> Tensor:
    return ops("glossy").glossy_forward(normal, view, roughness, weights, table, rvalues,
                                        light, blocks)


@_glossy_op.register_fake
def _(normal, view, roughness, weights, table, rvalues, light, blocks):
    return normal.new_empty(light.shape[0], normal.shape[0], light.shape[1])


def _check_margin(margin: float, R: Tensor, atol: float) -> None:
    if not margin > 0:  # the kernel's quick test failed: the full check names the culprit
        from .rotation import check_rotation  # rotation imports this module

        check_rotation(R, atol)


def _blocks_like(R: Tensor, l_max: int) -> list[Tensor]:
    return [R.new_empty(R.shape[0], 2 * l + 1, 2 * l + 1) for l in range(l_max + 1)]


@torch.library.custom_op(f"{_NS}::rotation_blocks", mutates_args=())
def _rotation_blocks_op(R: Tensor, l_max: int, atol: float,
                        compute_dtype: torch.dtype) -> list[Tensor]:
    out = _blocks_like(R, l_max)
    _check_margin(ops("rotation").rotation_blocks(R, l_max, False, atol, compute_dtype, out),
                  R, atol)
    return out


@_rotation_blocks_op.register_fake
def _(R, l_max, atol, compute_dtype):
    return _blocks_like(R, l_max)


@torch.library.custom_op(f"{_NS}::rotation_rotate", mutates_args=())
def _rotation_rotate_op(coeffs: Tensor, R: Tensor, atol: float,
                        compute_dtype: torch.dtype) -> Tensor:
    out = coeffs.new_empty(R.shape[0], *coeffs.shape[1:])
    _check_margin(ops("rotation").rotation_rotate(coeffs, R, atol, compute_dtype, out), R, atol)
    return out


@_rotation_rotate_op.register_fake
def _(coeffs, R, atol, compute_dtype):
    return coeffs.new_empty(R.shape[0], *coeffs.shape[1:])


def _rotate_setup(ctx, inputs, output):
    coeffs, R, _, ctx.cdt = inputs
    ctx.shared = coeffs.shape[0] == 1 and R.shape[0] != 1
    ctx.save_for_backward(R)


def _rotate_grad(ctx, grad: Tensor):
    """``D(R)ᵀ = D(Rᵀ)``: the coefficient gradient is the rotation by ``Rᵀ`` (no check)."""
    if ctx.needs_input_grad[1]:
        raise RuntimeError("torch_sh_fused::rotation_rotate: no gradient w.r.t. R "
                           "(torch_sh.rotate builds the blocks where R requires grad)")
    (R,) = ctx.saved_tensors
    g = _rotation_rotate_op(grad.contiguous(), R.mT.contiguous(), math.inf, ctx.cdt)
    return (g.sum(0, keepdim=True) if ctx.shared else g), None, None, None


_rotation_rotate_op.register_autograd(_rotate_grad, setup_context=_rotate_setup)


@torch.library.custom_op(f"{_NS}::splats_affine", mutates_args=("out",))
def _splats_affine_op(x: Tensor, M: Tensor, shift: Optional[Tensor], sizes: list[int],
                      groups: int, out: Tensor) -> Tensor:
    return torch.tensor(ops("splats").affine(x, M, shift, sizes, groups, out))


@_splats_affine_op.register_fake
def _(x, M, shift, sizes, groups, out):
    return torch.empty((), dtype=torch.int64)


# ----------------------------------------------------------------------------- wrappers
# Eager: the C++ op (no Python dispatch); while compiling: the custom op above.
_compiling = torch.compiler.is_compiling


def fill(xyz: Tensor, l_max: int, out: Tensor, normalize: bool = False) -> Tensor:
    """Write the SH of ``xyz`` ``(N, 3)`` into contiguous ``out`` ``(N, K)`` (no autograd);
    the arguments of ``basis._solid_fast``, whose drop-in it is."""
    (_sh_basis_out_op if _compiling() else ops("sh").sh_forward)(xyz, l_max, normalize, out)
    return out


def diffuse(n: Tensor, alb: Tensor, w: Tensor, clamp: bool, out: Tensor) -> Tensor:
    """Write the 9-term diffuse shading into ``out (max(G, B_l), C, N)`` (no autograd):
    ``n (G, 3, N)``, ``alb (G, C, N)``, Horner weights ``w (B_l, C, 10)``, unit pixel
    strides; the contract of ``shading.diffuse._quad_reference`` (``csrc/diffuse.cpp``)."""
    (_diffuse_op if _compiling() else ops("sh").diffuse_quad)(n, alb, w, clamp, out)
    return out


def glossy(normal: Tensor, view: Tensor, roughness: Tensor, weights: Tensor, table: Tensor,
           rvalues: Tensor, light: Tensor, blocks: Tensor) -> Tensor:
    """The glossy shading ``(B_l, N, C)`` (no autograd); arguments and checks as
    ``csrc/glossy.cpp``'s ``glossy_forward``."""
    op = _glossy_op if _compiling() else ops("glossy").glossy_forward
    return op(normal, view, roughness, weights, table, rvalues, light, blocks)


def rotation_blocks(R: Tensor, l_max: int, atol: float, cdt: torch.dtype) -> list[Tensor]:
    """Wigner-D blocks ``(N, 2l+1, 2l+1)``, ``l = 0 … l_max``, of contiguous rotations ``R``
    ``(N, 3, 3)`` computed in ``cdt`` (no autograd); ValueError (:func:`check_rotation`) for
    a matrix off by more than ``atol``."""
    if _compiling():
        return _rotation_blocks_op(R, l_max, atol, cdt)
    out = _blocks_like(R, l_max)
    _check_margin(ops("rotation").rotation_blocks(R, l_max, False, atol, cdt, out), R, atol)
    return out


def rotation_rotate(coeffs: Tensor, R: Tensor, atol: float, cdt: torch.dtype) -> Tensor:
    """``coeffs`` ``(N or 1, C, K)`` rotated by contiguous ``R`` ``(N, 3, 3)`` in ``cdt``:
    ``(N, C, K)``; differentiable w.r.t. ``coeffs`` only while compiling (eager callers wrap
    it in their autograd Function); ValueError as :func:`rotation_blocks`."""
    if _compiling():
        return _rotation_rotate_op(coeffs, R, atol, cdt)
    out = coeffs.new_empty(R.shape[0], *coeffs.shape[1:])
    _check_margin(ops("rotation").rotation_rotate(coeffs, R, atol, cdt, out), R, atol)
    return out


def splats_affine(x: Tensor, M: Tensor, shift: Tensor | None, sizes: list[int], groups: int,
                  out: Tensor):
    """``out[:] = `` the block-diagonal affine map of ``x`` ``(N, groups·k)`` (``csrc/
    splats.cpp``; ``out`` may be ``x``): the first row with a non-finite result, or −1 (a
    0-dim int64 tensor while compiling)."""
    if _compiling():
        return _splats_affine_op(x, M, shift, sizes, groups, out)
    return ops("splats").affine(x, M, shift, sizes, groups, out)


class FusedSH(torch.autograd.Function):
    """Fused forward and analytic backward; a double backward (``create_graph=True``)
    goes through the eager out-of-place reference, as :class:`basis._SolidHarmonics`.
    While compiling, :meth:`apply` is the custom op ``torch_sh_fused::sh_basis`` (same
    kernels and backward)."""

    @classmethod
    def apply(cls, xyz: Tensor, l_max: int, normalize: bool) -> Tensor:
        if _compiling():
            return _sh_basis_op(xyz, l_max, normalize)
        return super().apply(xyz, l_max, normalize)

    @staticmethod
    def forward(ctx, xyz: Tensor, l_max: int, normalize: bool) -> Tensor:
        out = xyz.new_empty(xyz.shape[0], _n_coeffs(l_max))
        ops("sh").sh_forward(xyz, l_max, normalize, out)
        ctx.save_for_backward(xyz)
        ctx.l_max, ctx.normalize = l_max, normalize
        return out

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        return _sh_basis_grad(ctx, grad_out)
