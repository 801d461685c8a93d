"""Does a wheel run like a released library's? (issue 20's first "Done when")

1. ``--build``: clone this checkout's HEAD (``git clone``: committed files only) and build
   its wheel with this interpreter (``pip wheel --no-build-isolation --no-deps``, as the
   README's install does), timing the build (wall and CPU seconds of the compilers);
   else ``--wheel PATH`` checks a wheel built before.
2. The wheel must be platform-tagged (``cp3XX-cp3XX-<platform>``, not ``py3-none-any``) and
   hold every family's library and ``built.json``.
3. A fresh venv (``--venv``, created unless it has a python): ``torch==<this torch>`` first
   (a bare requirement would pull a CUDA build), then the wheel with its dependencies.
4. A probe in that venv, outside the checkout, with no compiler on PATH (PATH is the venv's
   ``bin`` only; the probe checks gcc, g++, c++, cc, clang are not found), an empty
   ``TORCH_EXTENSIONS_DIR`` and a fresh ``TORCH_SH_CACHE_DIR``: the first ``sh_basis`` call
   (1000 directions, l_max 8, under the profiler) must take ≤ 2 s and ≤ 50 profiler events,
   then the first call of each family's public op must run its C++ kernel, every family
   must be ``prebuilt`` in ``torch_sh.kernels()``, and the extension cache must stay empty.

    python benchmarks/wheel_check.py --build [--venv /tmp/wv] [--workdir /tmp/wheelcheck]
    python benchmarks/wheel_check.py --wheel dist/torch_sh-*.whl [--venv /tmp/wv]

Exit status 0 when every check passes; one line per check on stdout.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
COMPILERS = ("gcc", "g++", "c++", "cc", "clang", "clang++")
FIRST_CALL_S, FIRST_CALL_EVENTS = 2.0, 50


def _run(cmd: list, **kw) -> subprocess.CompletedProcess:
    r = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, **kw)
    if r.returncode:
        raise SystemExit(f"FAILED: {' '.join(map(str, cmd))}\n{r.stdout[-3000:]}\n"
                         f"{r.stderr[-3000:]}")
    return r


def _timed_wheel(workdir: Path, out: Path, env: dict) -> tuple[float, float]:
    """(wall, CPU seconds, compilers included) of ``pip wheel`` in ``workdir``."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    r = _run([sys.executable, "-m", "pip", "wheel", "-v", "--no-build-isolation", "--no-deps",
              "--no-cache-dir", "-w", out, "."], cwd=workdir, env=env)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    for line in (r.stdout + r.stderr).splitlines():
        if "torch_sh setup" in line:                # each family: compiled in, copied from
            print("build:", line.strip())
    return (time.perf_counter() - t0,
            (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime))


def build_wheel(workdir: Path) -> Path:
    """Clone HEAD into ``workdir`` and build its wheel there with an empty kernel store
    (``TORCH_SH_CACHE_DIR``, see setup.py), then again with the store it filled (what a
    reinstall or a CI job keeping the folder pays); prints both times."""
    shutil.rmtree(workdir, ignore_errors=True)
    _run(["git", "clone", "-q", ROOT, workdir])
    head = _run(["git", "rev-parse", "--short", "HEAD"], cwd=workdir).stdout.strip()
    env = dict(os.environ, TORCH_SH_CACHE_DIR=str(workdir / "store"))
    wall, cpu = _timed_wheel(workdir, workdir / "dist", env)
    print(f"build: wheel of {head}, kernels compiled: {wall:.0f} s wall, {cpu:.0f} s CPU "
          f"(compilers included), {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}")
    shutil.rmtree(workdir / "build", ignore_errors=True)
    wall, cpu = _timed_wheel(workdir, workdir / "again", env)
    print(f"build: again with the kept libraries: {wall:.0f} s wall, {cpu:.0f} s CPU")
    return next((workdir / "dist").glob("torch_sh-*.whl"))


def check_wheel(wheel: Path) -> list[str]:
    """Failures of the wheel's tag and contents (its families from its own built.json)."""
    problems = []
    tag = wheel.name.removesuffix(".whl").split("-")[-3:]
    if tag[1:] == ["none", "any"]:
        problems.append(f"wheel is pure Python ({'-'.join(tag)})")
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        record = json.loads(z.read("torch_sh/_kernels/built.json")) \
            if "torch_sh/_kernels/built.json" in names else {"families": {}}
    families = record["families"]
    missing = [f for f, e in families.items() if f"torch_sh/_kernels/{e['file']}" not in names]
    print(f"wheel: {wheel.name} (tag {'-'.join(tag)}), {wheel.stat().st_size / 1e6:.1f} MB, "
          f"prebuilt {sorted(families)} for torch {record.get('torch')}")
    if not families or missing:
        problems.append(f"libraries missing from the wheel: {missing or 'all'}")
    return problems


def install(wheel: Path, venv: Path) -> Path:
    """A fresh venv with this torch version, then the wheel and its dependencies."""
    import torch

    python = venv / "bin" / "python"
    if not python.exists():
        _run([sys.executable, "-m", "venv", venv])
    pin = torch.__version__.split("+")[0]
    t0 = time.perf_counter()
    _run([python, "-m", "pip", "install", "-q", f"torch=={pin}"])
    _run([python, "-m", "pip", "install", "-q", "--force-reinstall", "--no-deps", wheel])
    _run([python, "-m", "pip", "install", "-q", wheel])  # its dependencies
    print(f"install: {venv} (torch=={pin}, the wheel, its dependencies) in "
          f"{time.perf_counter() - t0:.0f} s")
    return python


PROBE = r'''
import json, os, shutil, sys, time, warnings
found = {c: shutil.which(c) for c in COMPILERS}
import torch
x = torch.nn.functional.normalize(torch.randn(1000, 3, generator=torch.Generator()
                                              .manual_seed(0)), dim=-1)
t0 = time.perf_counter()
import torch_sh
imported = time.perf_counter() - t0
t0, c0 = time.perf_counter(), time.process_time()
with torch.profiler.profile() as prof:
    y = torch_sh.sh_basis(x, 8)
first = {"seconds": time.perf_counter() - t0, "cpu_seconds": time.process_time() - c0,
         "import_seconds": imported, "events": len(prof.events()),
         "kernel_calls": [e.name for e in prof.events()].count("torch_sh::sh_forward")}
from torch_sh import Environment, rotation, shade_diffuse, splats
from torch_sh.brdf import GGX, BRDFTexture
from torch_sh.shading.sh_specular import shade_specular
g = torch.Generator().manual_seed(1)
n, v = x[:100], x[100:200].abs()
R = rotation.rotation_from_axis_angle(torch.randn(8, 3, generator=g))
s = splats.Splats(means=torch.randn(50, 3, generator=g), features_dc=torch.zeros(50, 3),
                  features_rest=torch.randn(50, 9, generator=g))
brdf = GGX(0.3, 1.0)
tex = BRDFTexture(brdf, 4, resolution=8)
chain = Environment(torch.rand(3, 16, 32, generator=g)).chain()
calls = {
    "sh:diffuse_quad": lambda: shade_diffuse(torch.randn(1, 3, 4, 4, generator=g),
                                             torch.rand(1, 3, 4, 4), torch.randn(1, 3, 9)),
    "glossy:glossy_forward": lambda: shade_specular(tex, brdf, n, v, torch.rand(100, 3),
                                                    torch.randn(1, 3, 25)),
    "rotation:rotation_rotate": lambda: rotation.rotate(torch.randn(8, 3, 25), R),
    "splats:affine": lambda: splats.transform(s, R[0]),
    "prefiltered:chain_sample": lambda: chain.sample(x[:64], torch.rand(64)),
}
ran = {}
with torch.no_grad():
    for key, fn in calls.items():
        family, op = key.split(":")
        ns = "torch_sh" if family == "sh" else f"torch_sh_{family}"
        with torch.profiler.profile() as prof:
            fn()
        ran[key] = [e.name for e in prof.events()].count(f"{ns}::{op}")
with warnings.catch_warnings(record=True) as w:
    warnings.simplefilter("always")
    kernels = torch_sh.kernels()
print(json.dumps({"compilers": found, "first": first, "ran": ran, "kernels": kernels,
                  "warnings": [str(m.message) for m in w], "torch_sh": torch_sh.__file__,
                  "ext_dir": sorted(os.listdir(os.environ["TORCH_EXTENSIONS_DIR"]))}))
'''


def probe(python: Path) -> list[str]:
    """Run the probe in a clean environment; print its figures and return its failures."""
    tmp = Path(tempfile.mkdtemp(prefix="torch_sh_wheelprobe_"))
    (tmp / "ext").mkdir()
    keep = ("HOME", "LANG", "LC_ALL", "TMPDIR")
    env = {k: os.environ[k] for k in keep if k in os.environ}
    env.update(PATH=str(python.parent), TORCH_EXTENSIONS_DIR=str(tmp / "ext"),
               TORCH_SH_CACHE_DIR=str(tmp / "cache"))
    code = f"COMPILERS = {COMPILERS!r}\n" + PROBE
    r = subprocess.run([str(python), "-c", code], cwd=tmp, env=env, capture_output=True,
                       text=True, timeout=600)
    if r.returncode:
        return [f"probe failed:\n{r.stderr[-3000:]}"]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    first, problems = out["first"], []
    print(f"probe: torch_sh from {out['torch_sh']}")
    print(f"probe: compilers on PATH: {[c for c, p in out['compilers'].items() if p] or 'none'}")
    print(f"probe: import torch_sh {first['import_seconds']:.2f} s; first sh_basis call "
          f"(1000 dirs, l_max 8, library load included): "
          f"{first['seconds']:.2f} s wall, {first['cpu_seconds']:.2f} s CPU, "
          f"{first['events']} profiler events, {first['kernel_calls']} kernel call")
    for key, count in out["ran"].items():
        print(f"probe: first {key.split(':')[0]} call: {count} {key.split(':')[1]} call(s)")
    for family, k in out["kernels"].items():
        print(f"probe: kernels()[{family!r}]: {k['how']} ({k['why']})")
    print(f"probe: extension cache after: {out['ext_dir'] or 'empty'}; warnings: "
          f"{out['warnings'] or 'none'}")
    if any(out["compilers"].values()):
        problems.append(f"a compiler was on PATH: {out['compilers']}")
    if not (first["seconds"] <= FIRST_CALL_S and first["events"] <= FIRST_CALL_EVENTS
            and first["kernel_calls"] == 1):
        problems.append(f"first sh_basis call: {first} (need <= {FIRST_CALL_S} s, "
                        f"<= {FIRST_CALL_EVENTS} events, one kernel call)")
    problems += [f"first {k} call ran no kernel" for k, c in out["ran"].items() if c < 1]
    problems += [f"{f} is {k['how']}: {k['why']}" for f, k in out["kernels"].items()
                 if k["how"] != "prebuilt"]
    if out["ext_dir"] or out["warnings"]:
        problems.append(f"compiled or warned: {out['ext_dir']}, {out['warnings']}")
    if str(ROOT) in out["torch_sh"]:
        problems.append("the probe imported the checkout, not the wheel")
    return problems


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--build", action="store_true", help="build the wheel from a clone of HEAD")
    src.add_argument("--wheel", type=Path, help="check this wheel")
    ap.add_argument("--workdir", type=Path, default=Path(tempfile.gettempdir()) / "wheelcheck")
    ap.add_argument("--venv", type=Path, default=Path(tempfile.gettempdir()) / "wv")
    args = ap.parse_args(argv)
    wheel = build_wheel(args.workdir) if args.build else args.wheel.resolve()
    problems = check_wheel(wheel)
    problems += probe(install(wheel, args.venv))
    for p in problems:
        print(f"FAIL: {p}")
    print("wheel check:", "FAILED" if problems else "passed")
    return 1 if problems else 0


if __name__ == "__main__":
    raise SystemExit(main())
