"""The docstring examples run: one doctest run per public module (issue 12).

Every public module of torch_sh (no leading underscore in its dotted name) is imported and
its docstrings' ``>>>`` examples are run by :func:`doctest.testmod` with
``NORMALIZE_WHITESPACE | ELLIPSIS``, in a fresh temporary working folder (examples that
write files write there). A second test checks that every public function and class
of the documented modules has an example, and every ``nn.Module`` its own ``__init__``
and ``forward`` docstrings (so ``help()`` does not show torch's generic text).
"""

import doctest
import importlib
import inspect
import pkgutil

import pytest
import torch

import torch_sh

FLAGS = doctest.NORMALIZE_WHITESPACE | doctest.ELLIPSIS

MODULES = ["torch_sh"] + sorted(
    m.name for m in pkgutil.walk_packages(torch_sh.__path__, "torch_sh.")
    if not any(part.startswith("_") for part in m.name.split(".")[1:]))

# Names whose examples are still to be written by the helpers who own those files
# (rotation: the lead; splats and the 3DGS conventions: the splats helper; cli, jobs,
# report: rewritten now). Remove an entry once its docstrings have examples. An entry
# holds for the modules of a package too ("torch_sh.cli": the commands and
# torch_sh.cli.jobs, whose public names torch_sh.jobs re-exports).
PENDING = {
    "torch_sh.cli": None, "torch_sh.jobs": None, "torch_sh.report": None,
}


def _pending(name):
    """PENDING's entry of module ``name`` or of the nearest package above it that has one
    (``set()``: none pending)."""
    parts = name.split(".")
    for i in range(len(parts), 0, -1):
        if ".".join(parts[:i]) in PENDING:
            return PENDING[".".join(parts[:i])]
    return set()


def _import(name):
    try:
        return importlib.import_module(name)
    except ImportError as e:  # an optional extra (e.g. plyfile for splats) not installed
        pytest.skip(f"{name} needs an optional dependency: {e}")


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name, tmp_path, monkeypatch):
    mod = _import(name)
    monkeypatch.chdir(tmp_path)
    torch.manual_seed(0)
    result = doctest.testmod(mod, optionflags=FLAGS, report=False)
    assert result.failed == 0, f"{result.failed} of {result.attempted} examples of {name} failed"
    hidden = _from_private_parts(mod)
    if hidden:
        result = _run_examples(mod, hidden, result)
        assert result.failed == 0, f"{result.failed} of {result.attempted} examples of {name} " \
                                   f"(defined in its private submodules) failed"
    if _pending(name) is not None and _own_public(mod, private_parts=False):
        assert result.attempted > 0, f"{name} has public names but no example ran"


def _from_private_parts(mod):
    """(name, object) of the functions and classes of ``mod.__all__`` defined in one of its
    private submodules (``torch_sh.rotation._wigner``): :func:`doctest.testmod` of ``mod``
    does not look at them."""
    objs = [(n, getattr(mod, n)) for n in getattr(mod, "__all__", [])]
    return [(n, obj) for n, obj in objs if (inspect.isfunction(obj) or inspect.isclass(obj))
            and obj.__module__.startswith(f"{mod.__name__}._")]


def _run_examples(mod, named, result):
    """Run the examples of ``named`` objects in their defining module's namespace plus
    ``mod``'s (the examples are written against the package's public names)."""
    import sys

    runner = doctest.DocTestRunner(optionflags=FLAGS)
    for name, obj in named:
        globs = {**vars(sys.modules[obj.__module__]), **vars(mod)}
        for test in doctest.DocTestFinder().find(obj, f"{mod.__name__}.{name}", globs=globs):
            runner.run(test, out=lambda s: None)
    r = runner.summarize(verbose=False)
    return doctest.TestResults(result.failed + r.failed, result.attempted + r.attempted)


def _own_public(mod, private_parts: bool = True):
    """(name, object) of the functions and classes in ``mod.__all__`` defined in ``mod`` (or
    in one of its private submodules)."""
    objs = [(n, getattr(mod, n)) for n in getattr(mod, "__all__", [])]
    return [(n, obj) for n, obj in objs
            if (inspect.isfunction(obj) or inspect.isclass(obj)) and obj.__module__ == mod.__name__
            ] + (_from_private_parts(mod) if private_parts else [])


@pytest.mark.parametrize("name", [m for m in MODULES if _pending(m) is not None])
def test_every_public_name_has_an_example(name):
    mod = _import(name)
    pending = _pending(name)
    missing = [n for n, obj in _own_public(mod)
               if n not in pending and ">>>" not in (inspect.getdoc(obj) or "")]
    assert not missing, f"{name}: no '>>>' example in the docstrings of {missing}"
    undocumented = [f"{n}.{meth}" for n, obj in _own_public(mod)
                    if inspect.isclass(obj) and issubclass(obj, torch.nn.Module)
                    for meth in ("__init__", "forward")
                    if not (vars(obj).get(meth) is not None and vars(obj)[meth].__doc__)]
    assert not undocumented, f"{name}: these methods need their own docstring: {undocumented}"


def test_help_of_the_shader_is_its_own():
    text = inspect.getdoc(torch_sh.DeferredShader.forward) + inspect.getdoc(
        torch_sh.DeferredShader.__init__)
    assert "Should be overridden" not in text and "Initialize internal Module state" not in text
