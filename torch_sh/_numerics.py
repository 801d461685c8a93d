"""Numerical building blocks with one home each, shared by the modules.

* :data:`CHUNK_ELEMENTS`: the element budget of one block of chunked work (a
  ``(n, K)`` basis block, an ``(M, N, K)`` BRDF-build block, a batch of rotation
  blocks); modules scale it where measurement asked for another block size, and say why.
* :func:`gauss_legendre`: Gauss–Legendre nodes and weights (NumPy's ``leggauss``, cached).

Direction normalisation lives with the basis (:func:`torch_sh.basis.normalize_dirs`), and
so does the band index of the flat coefficient order (:func:`torch_sh.basis.band_index`).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

__all__ = ["CHUNK_ELEMENTS", "gauss_legendre"]

#: Elements per block of chunked work: 2²¹ (16 MiB in float64), large enough that a
#: block's ops amortise their dispatch, small enough to stay in cache-friendly memory.
CHUNK_ELEMENTS = 1 << 21


@lru_cache(maxsize=64)
def gauss_legendre(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss–Legendre nodes and weights on ``[−1, 1]``, float64 ``(n,)`` each, read-only;
    exact for polynomials of degree ≤ 2n − 1.

    Example:
        >>> x, w = gauss_legendre(3)
        >>> round(float(w.sum()), 12), round(float((w * x ** 4).sum()), 12)  # ∫x⁴ = 2/5
        (2.0, 0.4)
    """
    x, w = np.polynomial.legendre.leggauss(int(n))
    x.flags.writeable = w.flags.writeable = False
    return x, w
