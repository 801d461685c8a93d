"""Input validation and batch-shape helpers shared by every module.

Errors say what was expected and what came (:ref:`conventions-errors`). Batch dimensions are
flattened and restored in one place (``flatten_batch``) rather than in every function.

Dtype policy (the "Dtypes" paragraph of :mod:`torch_sh`): (a) the floating tensors of one
call share one dtype (:func:`check_same_dtype`, else TypeError naming both); (b) float16
and bfloat16 are accepted wherever float32 is, computed in float32
(:func:`compute_dtype`) and returned in the input dtype; (c) integer, bool and complex
tensors raise TypeError listing the accepted dtypes (:func:`check_float_tensor`,
:func:`check_float_dtype` for ``dtype=`` arguments).
"""

from __future__ import annotations

import math
import numbers

import torch
from torch import Tensor

__all__ = ["check_l_max", "check_float_tensor", "check_dirs", "check_coeffs", "l_max_of",
           "flatten_batch", "check_choice", "check_real", "check_float_dtype",
           "check_same_dtype", "compute_dtype", "check_finite", "FLOAT_DTYPES"]

#: The accepted floating dtypes, named in every dtype error.
FLOAT_DTYPES = "float16, bfloat16, float32 or float64"
_HALF = (torch.float16, torch.bfloat16)


def check_l_max(l_max, name: str = "l_max") -> int:
    """Return ``l_max`` as an ``int`` after checking it is a non-negative integer."""
    if isinstance(l_max, bool) or not isinstance(l_max, numbers.Integral):
        raise TypeError(f"{name} must be a non-negative int, got {type(l_max).__name__} {l_max!r}")
    if l_max < 0:
        raise ValueError(f"{name} must be >= 0, got {l_max}")
    return int(l_max)


def check_float_tensor(t, name: str) -> Tensor:
    if not isinstance(t, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if not t.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor ({FLOAT_DTYPES}), "
                        f"got {t.dtype}")
    return t


def check_float_dtype(dtype, name: str = "dtype") -> torch.dtype:
    """Check that a ``dtype=`` argument is a floating torch dtype; return it."""
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise TypeError(f"{name} must be a floating torch dtype ({FLOAT_DTYPES}), got {dtype!r}")
    return dtype


def check_same_dtype(*named) -> torch.dtype | None:
    """``check_same_dtype(("coeffs", c), ("kernel", k), ...)``: the tensors (``None``
    entries skipped) must share one dtype, else TypeError naming both; returns it."""
    first = None
    for name, t in named:
        if t is None:
            continue
        if first is None:
            first = (name, t.dtype)
        elif t.dtype != first[1]:
            raise TypeError(f"{first[0]} and {name} must share one dtype, got {first[1]} and "
                            f"{t.dtype}; cast one with .to({first[0]}.dtype)")
    return None if first is None else first[1]


def compute_dtype(dtype: torch.dtype) -> torch.dtype:
    """The dtype to compute in: float32 for float16/bfloat16, else ``dtype`` itself."""
    return torch.float32 if dtype in _HALF else dtype


def check_finite(t: Tensor, name: str) -> Tensor:
    """ValueError when ``t`` holds NaN or ±inf (one reduction; syncs a GPU)."""
    if not bool(torch.isfinite(t.detach()).all()):
        n_nan = int(torch.isnan(t.detach()).sum())
        n_inf = int(torch.isinf(t.detach()).sum())
        raise ValueError(f"{name} must be finite, got {n_nan} NaN and {n_inf} inf "
                         f"value(s) in a tensor of shape {tuple(t.shape)}")
    return t


def check_dirs(dirs, name: str = "dirs") -> Tensor:
    """Check a ``(*, 3)`` floating tensor of directions."""
    check_float_tensor(dirs, name)
    if dirs.ndim == 0 or dirs.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (*, 3), got {tuple(dirs.shape)}")
    return dirs


def l_max_of(num_coeffs: int, name: str = "coeffs") -> int:
    """``L`` such that ``(L + 1)**2 == num_coeffs``, or a ValueError."""
    L = int(round(num_coeffs**0.5)) - 1
    if L < 0 or (L + 1) ** 2 != num_coeffs:
        raise ValueError(
            f"{name} must have K = (l_max + 1)**2 coefficients in its last dimension "
            f"(1, 4, 9, 16, ...), got K = {num_coeffs}"
        )
    return L


def check_coeffs(coeffs, name: str = "coeffs") -> int:
    """Check a ``(*, K)`` floating coefficient tensor; return its ``l_max``."""
    check_float_tensor(coeffs, name)
    if coeffs.ndim == 0:
        raise ValueError(f"{name} must have shape (*, K), got a scalar")
    return l_max_of(coeffs.shape[-1], name)


def check_broadcast(what: str, *shapes) -> torch.Size:
    """``torch.broadcast_shapes(*shapes)``, with our ValueError naming ``what`` and the
    batch shapes that came instead of torch's RuntimeError."""
    try:
        return torch.broadcast_shapes(*shapes)
    except RuntimeError:
        got = " and ".join(str(tuple(s)) for s in shapes)
        raise ValueError(f"the batch dimensions of {what} do not broadcast, got {got}"
                         ) from None


def flatten_batch(t: Tensor, n_trailing: int):
    """Flatten all but the last ``n_trailing`` dims; return ``(flat, restore)``.

    ``restore(y)`` reshapes a ``(N, *rest)`` result back to ``(*batch, *rest)``.
    """
    batch = t.shape[: t.ndim - n_trailing]
    flat = t.reshape(-1, *t.shape[t.ndim - n_trailing:])

    def restore(y: Tensor) -> Tensor:
        return y.reshape(*batch, *y.shape[1:])

    return flat, restore


def check_choice(value, options, name: str):
    if value not in options:
        raise ValueError(f"{name} must be one of {list(options)}, got {value!r}")
    return value


def check_real(value, name: str, low: float = 0.0, high: float = math.inf,
               low_open: bool = False) -> float:
    """A finite real number (or one-element tensor) in ``[low, high]`` (``(low, high]`` with
    ``low_open``), returned as a float."""
    if isinstance(value, Tensor):
        if value.numel() != 1:
            raise ValueError(f"{name} must be a scalar, got a tensor of shape {tuple(value.shape)}")
        value = value.item()
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a real number, got {type(value).__name__} {value!r}")
    value = float(value)
    if not math.isfinite(value) or value > high or (value <= low if low_open else value < low):
        lo = "(" if low_open else "["
        hi = "]" if math.isfinite(high) else ")"
        raise ValueError(f"{name} must be a finite number in {lo}{low}, {high}{hi}, got {value}")
    return value
