"""Alias of :mod:`torch_sh.shading.sh_specular` (the glossy SH path), kept for imports
such as ``from torch_sh.glossy import shade_specular``."""

from .shading.sh_specular import *  # noqa: F403
from .shading.sh_specular import __all__  # noqa: F401
