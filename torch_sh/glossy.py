"""Deprecated alias of :mod:`torch_sh.shading.sh_specular` (the glossy SH path).

Importing it warns (:class:`DeprecationWarning`); it still re-exports the same objects.
Import them from :mod:`torch_sh.shading.sh_specular` instead, e.g.
``from torch_sh.shading.sh_specular import shade_specular``.
"""

import warnings

from .shading.sh_specular import *  # noqa: F403
from .shading.sh_specular import __all__  # noqa: F401

warnings.warn("torch_sh.glossy is deprecated: import from torch_sh.shading.sh_specular "
              "(the same objects)", DeprecationWarning, stacklevel=2)
