"""A least-recently-used cache bounded by the bytes of the tensors it holds.

``functools.lru_cache(maxsize=n)`` bounds the number of entries, not their size: sixteen
lat-long tables at ``l_max = 64`` hold hundreds of MB. :func:`byte_lru_cache` bounds the
sum of the tensor storage held by its entries instead::

    @byte_lru_cache(64 << 20)                 # at most 64 MiB of tensors
    def _tables(H: int, l_max: int) -> tuple[Tensor, Tensor]: ...

* Size of an entry: the bytes of the distinct storages of every tensor found in the
  returned value (a tensor, or tuples / lists / dicts of them, nested; other objects
  count 0, so a cache of plain tuples of floats should keep a count-bounded
  ``lru_cache``). Views and expanded tensors count their storage once.
* Eviction: least recently used entries first, until the new entry fits. A value larger
  than the whole bound is returned but not stored (every such call recomputes it).
* The cached value itself is returned (no copy): callers must not modify it in place.
  Public functions hand out copies of cached tensors.
* Keys are the positional and keyword arguments (hashable, as for ``lru_cache``).
  Thread-safe: a lock guards the table (the function itself runs outside it).
* While ``torch.compile`` traces, a call whose arguments are constants (no tensor) is
  looked up (or computed) once, at trace time, and its value becomes a constant of the
  graph (``torch.compiler.assume_constant_result``); Dynamo specialises the graph on its
  int and float arguments. Tracing the function instead, as Dynamo treats ``functools.lru_cache``,
  would rebuild the table at every compiled call (the 9-entry band index of
  ``shade_diffuse`` cost 13 ms a call through Inductor's ``repeat_interleave``). A call
  with a tensor argument is traced (no lock, no cache).
* The wrapper has ``cache_clear()``, ``cache_info()`` (``hits, misses, entries, nbytes,
  max_bytes``), ``nbytes()`` and a writable ``max_bytes`` attribute (read at each
  insertion; lowering it evicts at the next insertion or at ``cache_clear()``).
"""

from __future__ import annotations

import functools
import threading
from collections import OrderedDict, namedtuple

import torch

__all__ = ["byte_lru_cache", "tensor_nbytes", "tensor_version", "CacheInfo"]

CacheInfo = namedtuple("CacheInfo", "hits misses entries nbytes max_bytes")
_KWARGS = object()          # separates positional from keyword arguments in a key


def tensor_version(t) -> int | None:
    """The version counter of ``t`` (bumped by every in-place change), the key of the
    caches built from a tensor the caller may change; None for an inference-mode tensor,
    which has no counter (its caches then follow the tensor object, not its changes).

    Example:
        >>> t = torch.zeros(2)
        >>> v = tensor_version(t)
        >>> _ = t.add_(1)
        >>> tensor_version(t) == v + 1
        True
        >>> with torch.inference_mode():
        ...     tensor_version(torch.zeros(2)) is None
        True
    """
    return None if t.is_inference() else t._version


def tensor_nbytes(value) -> int:
    """Bytes of the distinct tensor storages in ``value`` (nested tuples/lists/dicts)."""
    seen: dict = {}

    def walk(v):
        if isinstance(v, torch.Tensor):
            s = v.untyped_storage()
            seen[(s.data_ptr(), v.device)] = max(seen.get((s.data_ptr(), v.device), 0),
                                                 s.nbytes())
        elif isinstance(v, (tuple, list)):
            for x in v:
                walk(x)
        elif isinstance(v, dict):
            for x in v.values():
                walk(x)

    walk(value)
    return sum(seen.values())


def _static(v):
    """``v``, an int or float made a constant of the graph being traced, where Dynamo may
    have made it symbolic: ``len(range(n))`` and ``float.hex`` need its value, so Dynamo
    guards on it and hands back a constant (there is no traceable test for symbolic)."""
    if type(v) is int:
        return len(range(v)) if v >= 0 else -len(range(-v))
    if type(v) is float:
        return float.fromhex(v.hex())                  # exact, inf and nan included
    return v


def byte_lru_cache(max_bytes: int):
    """Decorator: memoise a function in an LRU cache holding at most ``max_bytes`` bytes of
    tensors (module docstring)."""
    if isinstance(max_bytes, bool) or not isinstance(max_bytes, int) or max_bytes < 0:
        raise ValueError(f"max_bytes must be an int >= 0, got {max_bytes!r}")

    def decorate(fn):
        table: OrderedDict = OrderedDict()           # key -> (value, nbytes)
        lock = threading.Lock()
        stats = {"hits": 0, "misses": 0, "nbytes": 0}

        def evict(limit: int) -> None:
            while table and stats["nbytes"] > limit:
                _, (_, nb) = table.popitem(last=False)
                stats["nbytes"] -= nb

        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            if torch.compiler.is_compiling():
                if any(isinstance(v, torch.Tensor) for v in (*args, *kwargs.values())):
                    return fn(*args, **kwargs)      # traced into the graph
                return lookup(*map(_static, args),
                                **{k: _static(v) for k, v in kwargs.items()})
            return lookup(*args, **kwargs)

        @torch.compiler.assume_constant_result  # compiling: run at trace time, value in the graph
        def lookup(*args, **kwargs):
            key = args + (_KWARGS, *sorted(kwargs.items())) if kwargs else args
            with lock:
                hit = table.get(key)
                if hit is not None:
                    table.move_to_end(key)
                    stats["hits"] += 1
                    return hit[0]
                stats["misses"] += 1
            value = fn(*args, **kwargs)
            nb = tensor_nbytes(value)
            with lock:
                limit = wrapper.max_bytes
                if nb <= limit and key not in table:
                    evict(limit - nb)
                    table[key] = (value, nb)
                    stats["nbytes"] += nb
            return value

        def cache_clear() -> None:
            with lock:
                table.clear()
                stats.update(hits=0, misses=0, nbytes=0)

        def cache_info() -> CacheInfo:
            with lock:
                return CacheInfo(stats["hits"], stats["misses"], len(table), stats["nbytes"],
                                 wrapper.max_bytes)

        wrapper.max_bytes = max_bytes
        wrapper.cache_clear = cache_clear
        wrapper.cache_info = cache_info
        wrapper.nbytes = lambda: stats["nbytes"]
        return wrapper

    return decorate
