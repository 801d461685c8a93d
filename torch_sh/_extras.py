"""Optional dependencies (pyproject's extras): imported on first use, one clear line if absent.

``io``: OpenEXR and OpenCV (``cv2``, EXR and Radiance ``.hdr`` files); ``cli``: tqdm (progress
bars); ``splats``: plyfile (3DGS PLY files). ``pip install 'torch_sh[all]'`` installs them all.
"""

from __future__ import annotations

import importlib

__all__ = ["require", "MissingExtra"]


class MissingExtra(ModuleNotFoundError):
    """An optional dependency is not installed; the message names the extra."""


def require(module: str, extra: str, purpose: str):
    """``import module``, else :class:`MissingExtra`: ``install torch_sh[extra] to purpose``.

    Example:
        >>> try:
        ...     require("no_such_module", "io", "read EXR files")
        ... except ImportError as e:
        ...     print(e)
        install torch_sh[io] to read EXR files (pip install 'torch_sh[io]'; no module named ...)
    """
    try:
        return importlib.import_module(module)
    except ImportError:
        raise MissingExtra(f"install torch_sh[{extra}] to {purpose} (pip install "
                           f"'torch_sh[{extra}]'; no module named {module!r})",
                           name=module) from None
