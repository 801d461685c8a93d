"""The ``torch-sh`` command line (also ``python -m torch_sh``), one module per command.

Subcommands, one module each: ``demo`` (module ``demo``: built-in sky and scene, no
files needed), ``project MAP`` and ``irradiance MAP`` (``maps``), ``relight GBUFFER...
--envmap MAP...`` (``relight``; dataset scale: folders, globs, ``--manifest`` job lists,
``--workers``, resumable, ``torchrun``), ``estimate IMAGE... --gbuffer G...``
(``estimate``), ``bench`` (``bench``), ``splat-transform PLY`` (``splat``; Gaussian-splat
scenes, :mod:`torch_sh.splats`) and ``build`` (:mod:`torch_sh.build`). Module ``parser``
holds every option (``build_parser``) and :func:`main`; ``_common`` what the commands
share; the package ``jobs`` the dataset jobs that relight and estimate run (public as
:mod:`torch_sh.jobs`).

Contract (tested in ``tests/test_cli.py``):

* A user mistake (bad option value, missing or unreadable file, an order the map cannot
  hold or memory cannot fit, an unsafe output) ends with one line on stderr and exit
  code 2, never a traceback; unexpected exceptions keep theirs.
* A map is ``PATH`` or ``PATH:LAYOUT`` (LAYOUT one of latlong, angular, cube; any other
  ``:`` is part of the path); ``--layout`` is the default for maps without a suffix. A
  square map without a layout is read as an angular light probe, with a note.
* Outputs: every input and output is checked before the first folder or byte is written
  (``_common._plan_outputs``). ``--out`` ending in ``/`` or naming an existing folder
  is a folder; missing parents are created; existing files are kept unless
  ``--overwrite``. A run that fails anyway removes the files and folders it created.

A new subcommand is a module with its ``cmd_NAME(args)``, its options in
``build_parser``, and the helpers of ``_common``: ``_load_map``, ``_out_stem``,
``_plan_outputs`` (then ``with plan:`` around the writes), ``_int_arg``,
``_check_order``, ``_check_memory``, ``_progress`` and ``UserError``.
"""

from .parser import build_parser, main  # noqa: F401 (build_parser: importable here)

__all__ = ["main"]
