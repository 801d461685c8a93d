"""Build the fused CPU kernels into the package at install (metadata: pyproject.toml).

Every family of ``torch_sh._fused.EXTENSIONS`` becomes a library ``torch_sh/_kernels/<family>``
compiled by ``torch.utils.cpp_extension`` against the torch installed here, with the flags of
the JIT build; ``torch_sh/_kernels/built.json`` records the torch version and each family's
extension name (a hash of its sources, headers and flags), and ``torch_sh._fused`` loads a
library only where both match. The wheel is then platform-tagged.

Build against the installed torch (a build-isolated environment would fetch a fresh one)::

    pip install torch==2.13.0 && pip install --no-build-isolation .

Without torch in the build environment, or without a compiler, the install still succeeds,
with a warning: the kernels then compile at first use (``python -m torch_sh.build``).

Each family's library is also kept in ``kernels/`` of torch_sh's cache folder
(``$TORCH_SH_CACHE_DIR``, default ``~/.cache/torch_sh``; ``off`` turns it off), under its
extension name (a hash of sources, headers, flags and torch version): a reinstall, or a CI
job that keeps that folder, copies it instead of compiling (about 150 CPU seconds for the
five families). Compilers are not cached otherwise (no ccache here).
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

from setuptools import setup
from setuptools.command.build_ext import build_ext

ROOT = Path(__file__).resolve().parent


def _warn(msg: str) -> None:
    print(f"WARNING torch_sh setup: {msg}", file=sys.stderr, flush=True)


def _store() -> Path | None:
    """``kernels/`` of torch_sh's cache folder (torch_sh._diskcache.folder's rule: this file
    cannot import the package), or None where ``TORCH_SH_CACHE_DIR`` is off."""
    env = os.environ.get("TORCH_SH_CACHE_DIR", "")
    if env.lower() in ("off", "0", "none"):
        return None
    base = Path(env) if env else Path(os.environ.get("XDG_CACHE_HOME")
                                      or Path.home() / ".cache") / "torch_sh"
    return base / "kernels"


def _keep(built: Path, kept: Path) -> None:
    """Copy ``built`` to ``kept`` atomically (a reader never sees half a library); a failure
    only warns."""
    tmp = None
    try:
        kept.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=kept.parent, suffix=".tmp")
        os.close(fd)
        shutil.copyfile(built, tmp)
        os.replace(tmp, kept)
    except OSError as e:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)
        _warn(f"could not keep a copy of {built.name} in {kept.parent} ({e})")


def _fused():
    """torch_sh/_fused.py on its own (the package's other imports need not be installed),
    or the package's own where this process imported it already (the tests): a second copy
    would register its torch.library ops over the package's, and the package's compiled
    calls would then run that copy (whose relative imports fail)."""
    loaded = sys.modules.get("torch_sh._fused")
    if loaded is not None and Path(loaded.__file__).resolve() == ROOT / "torch_sh" / "_fused.py":
        return loaded
    spec = importlib.util.spec_from_file_location("_torch_sh_fused_setup",
                                                  ROOT / "torch_sh" / "_fused.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _kernels():
    """(extensions, build command class), or ([], plain build_ext) without torch."""
    if os.environ.get("TORCH_SH_NO_EXT", "") not in ("", "0"):
        _warn("TORCH_SH_NO_EXT is set: no kernels built into the package")
        return [], build_ext
    try:
        from torch.utils.cpp_extension import BuildExtension, CppExtension
    except ImportError as e:
        _warn(f"torch is not importable in the build environment ({e}): no kernels built "
              "into the package; they compile at first use. Install torch first and use "
              "`pip install --no-build-isolation`.")
        return [], build_ext
    fused = _fused()
    cflags, ldflags = fused._flags()
    exts = [CppExtension(f"torch_sh._kernels.{ext}",
                         [f"torch_sh/csrc/{src}" for src in sources],
                         extra_compile_args=[*cflags, "-g0"] if os.name != "nt" else cflags,
                         extra_link_args=ldflags, optional=True)
            for ext, sources in fused.EXTENSIONS.items()]

    class BuildKernels(BuildExtension):
        """Each family on its own: a failure warns and leaves that family to the JIT path.
        Families build one after another (torch writes each one's build.ninja into the same
        build_temp, so ``--parallel`` would mix them); ninja compiles a family's sources in
        parallel."""

        def run(self):
            self.failed: dict[str, str] = {}
            try:
                super().run()
            except Exception as e:  # e.g. no compiler at all: the install still succeeds
                self.failed.update({ext.name: repr(e) for ext in self.extensions
                                    if ext.name not in self.failed})
                _warn(f"could not build the fused kernels ({e}); they compile at first use")
            self._record()

        def build_extension(self, ext):
            family = ext.name.rsplit(".", 1)[1]
            target = Path(self.get_ext_fullpath(ext.name))
            store = _store()
            kept = store / fused._name(family) / target.name if store else None
            if kept is not None and kept.is_file():
                target.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(kept, target)
                print(f"torch_sh setup: {family}: copied from {kept}", file=sys.stderr)
                return
            t0 = time.perf_counter()
            try:
                super().build_extension(ext)
            except Exception as e:
                self.failed[ext.name] = repr(e)
                _warn(f"could not build {ext.name} ({str(e)[:300]}); it compiles at first "
                      "use, or run `python -m torch_sh.build`")
                return
            print(f"torch_sh setup: {family}: compiled in {time.perf_counter() - t0:.0f} s",
                  file=sys.stderr)
            if kept is not None and target.is_file():
                _keep(target, kept)


        def copy_extensions_to_source(self):
            keep = self.extensions
            self.extensions = [e for e in keep if e.name not in self.failed]
            # a fresh clone has no torch_sh/_kernels/ (git ignores it) and setuptools' copy
            # does not make the folder: every family of `pip install -e .` failed there
            build_py = self.get_finalized_command("build_py")
            for ext in self.extensions:
                package = ext.name.rsplit(".", 1)[0]
                Path(build_py.get_package_dir(package)).mkdir(parents=True, exist_ok=True)
            try:
                super().copy_extensions_to_source()
            finally:
                self.extensions = keep

        def _record(self):
            import torch

            families = {}
            for ext in self.extensions:
                family = ext.name.rsplit(".", 1)[1]
                path = Path(self.build_lib) / self.get_ext_filename(ext.name)
                if ext.name not in self.failed and path.is_file():
                    families[family] = {"name": fused._name(family), "file": path.name}
            record = json.dumps({"torch": torch.__version__, "families": families}, indent=1)
            dirs = [Path(self.build_lib) / "torch_sh" / "_kernels"]
            if self.inplace:
                dirs.append(ROOT / "torch_sh" / "_kernels")
            for d in dirs:
                d.mkdir(parents=True, exist_ok=True)
                (d / "built.json").write_text(record + "\n")
            print(f"torch_sh setup: built {sorted(families) or 'no'} kernel families for "
                  f"torch {torch.__version__}", file=sys.stderr)

    return exts, BuildKernels


if __name__ == "__main__":  # as setuptools runs it (tests import _kernels)
    extensions, command = _kernels()
    setup(ext_modules=extensions, cmdclass={"build_ext": command})
