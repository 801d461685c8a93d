"""Build the fused CPU kernels on demand: ``python -m torch_sh.build`` (``torch-sh build``).

For each family of :data:`torch_sh._fused.EXTENSIONS` (or those named): nothing to do where
the package's prebuilt library matches this torch (``pip install`` compiled it), or an
earlier JIT build is cached; else clear any recorded build failure and compile it now into
torch's extension cache, where every later process loads it. ``--force`` compiles again even
where a JIT build is cached. Prints one line per family (what it did, how long it took) and
exits 1 if any build failed.

Also the CLI's shared options: ``--version`` and ``-v`` / ``--log-level`` (build and plan
messages of the ``torch_sh`` logger on stderr).
"""

from __future__ import annotations

import argparse
import logging
import sys
import time

from . import _fused

__all__ = ["main", "build_kernels", "add_logging_options", "add_build_command"]

LEVELS = ("debug", "info", "warning", "error")


def build_kernels(families=None, force: bool = False, out=sys.stdout) -> int:
    """Build (or check) each family; one line each on ``out``. Returns the number that failed.

    ``families``: names of :data:`torch_sh._fused.EXTENSIONS` (None: all). A family that
    cannot be built is a line saying so (its eager path runs), not an exception:

        >>> import io
        >>> out = io.StringIO()
        >>> build_kernels(["no-such-family"], out=out)
        1
        >>> print(out.getvalue().strip())  # doctest: +ELLIPSIS
        no-such-family: FAILED after 0 s (...); the eager path runs
    """
    failed = 0
    for ext in families or list(_fused.EXTENSIONS):
        t0 = time.perf_counter()
        try:
            state = _fused.build(ext, force=force)
        except Exception as e:
            failed += 1
            print(f"{ext}: FAILED after {time.perf_counter() - t0:.0f} s "
                  f"({type(e).__name__}: {' '.join(str(e).split())[:300]}); the eager path runs",
                  file=out)
            continue
        what = {"prebuilt": "nothing to do, prebuilt in the package",
                "cached": "nothing to do, built earlier",
                "built": f"compiled in {state.get('build_seconds', 0.0):.0f} s"}[state["how"]]
        print(f"{ext}: {what} ({state['path']})", file=out)
    return failed


def _level(text: str) -> int:
    if text.lower() not in LEVELS:
        raise argparse.ArgumentTypeError(f"expected one of {', '.join(LEVELS)}, got {text!r}")
    return getattr(logging, text.upper())


class _LogLevel(argparse.Action):
    """Show the ``torch_sh`` logger's messages from this level on (set at parse time)."""

    def __call__(self, parser, namespace, values, option_string=None):
        level = values if isinstance(values, int) else logging.INFO   # -v: no value
        setattr(namespace, self.dest, level)
        log = logging.getLogger("torch_sh")
        if not any(getattr(h, "_torch_sh", False) for h in log.handlers):
            handler = logging.StreamHandler(sys.stderr)
            handler.setFormatter(logging.Formatter("%(levelname)s %(message)s"))
            handler._torch_sh = True
            log.addHandler(handler)
        log.setLevel(level)


def add_logging_options(parser: argparse.ArgumentParser) -> None:
    """``--version``, ``-v`` (= ``--log-level info``) and ``--log-level LEVEL``.

    The level is set on the ``torch_sh`` logger as the option is parsed; without either
    option it stays as it was (warnings only):

        >>> import argparse
        >>> ap = argparse.ArgumentParser(prog="mytool")
        >>> add_logging_options(ap)
        >>> ap.parse_args([]).log_level is None
        True
        >>> "--log-level LEVEL" in ap.format_help()
        True
    """
    from . import __version__

    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    parser.add_argument("-v", "--verbose", dest="log_level", action=_LogLevel, nargs=0,
                        help="show torch_sh's build and plan messages (--log-level info)")
    parser.add_argument("--log-level", dest="log_level", action=_LogLevel, type=_level,
                        metavar="LEVEL", help=f"torch_sh's log messages from LEVEL on "
                        f"({', '.join(LEVELS)}; default: warnings only)")


def add_build_command(command) -> None:
    """The CLI's ``build`` subcommand (``command(name, help, fn)`` makes a subparser).

        >>> import argparse
        >>> ap = argparse.ArgumentParser(prog="mytool")
        >>> sub = ap.add_subparsers(dest="command")
        >>> def command(name, help, fn):
        ...     p = sub.add_parser(name, help=help)
        ...     p.set_defaults(fn=fn)
        ...     return p
        >>> add_build_command(command)
        >>> args = ap.parse_args(["build", "sh", "--force"])
        >>> args.family, args.force  # args.fn(args) would build them: 0, or 1 if one failed
        (['sh'], True)
    """
    p = command("build", "build the fused CPU kernels now (where the install did not)",
                lambda args: 1 if build_kernels(args.family, args.force) else 0)
    _options(p)


def _family(text: str) -> str:
    if text not in _fused.EXTENSIONS:
        raise argparse.ArgumentTypeError(f"expected a kernel family "
                                         f"({', '.join(_fused.EXTENSIONS)}), got {text!r}")
    return text


def _options(p: argparse.ArgumentParser) -> None:
    p.add_argument("family", nargs="*", type=_family, default=None,
                   help=f"kernel families (default: all: {', '.join(_fused.EXTENSIONS)})")
    p.add_argument("--force", action="store_true",
                   help="compile again even where an earlier build is cached")


def main(argv=None) -> int:
    """``python -m torch_sh.build [FAMILY ...] [--force] [-v]``: :func:`build_kernels` of
    the families named (all by default); returns the exit code, 1 if any build failed.
    A family that is no kernel family is a usage error (argparse's exit code 2):

        >>> main(["no-such-family"])  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        SystemExit: 2
    """
    ap = argparse.ArgumentParser(prog="python -m torch_sh.build",
                                 description=__doc__.split("\n\n")[0])
    _options(ap)
    add_logging_options(ap)
    args = ap.parse_args(argv)
    return 1 if build_kernels(args.family or None, args.force) else 0


if __name__ == "__main__":
    sys.exit(main())
