"""``torch-sh bench``: the scripts of ``benchmarks/`` run one by one into a report, with
the estimate of their time from their last timed runs."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

from .._atomic import write_text
from ._common import (
    UserError,
    _plan_outputs,
    _progress,
)

_BENCH_TIMES = "times.json"  # results/times.json: each script's last wall seconds per mode


#: scripts of benchmarks/ that are tools, not benchmarks: the report page's builder and the
#: wheel check (it needs --build or --wheel, and builds a wheel in a fresh venv)
_BENCH_TOOLS = ("report", "wheel_check")


def _bench_times(*files: Path) -> dict:
    """``{"quick": {stem: s}, "full": {stem: s}}`` merged from ``files`` (later ones win;
    unreadable ones skipped)."""
    times: dict = {"quick": {}, "full": {}}
    for f in files:
        try:
            data = json.loads(f.read_text())
            for mode in times:
                times[mode].update({k: float(v) for k, v in data.get(mode, {}).items()
                                    if isinstance(v, (int, float))})
        except (OSError, ValueError, AttributeError, TypeError):
            continue
    return times


def _bench_estimate(stems: list, times: dict, quick: bool) -> str:
    """The line announcing a run: how long its scripts took when last timed (``times``:
    :func:`_bench_times`)."""
    known = times["quick" if quick else "full"]
    timed = [s for s in stems if s in known]
    total = sum(known[s] for s in timed)
    head = f"bench: {len(stems)} script(s), {'--quick' if quick else 'full'}"
    if not timed:
        q = sum(times["quick"].get(s, 0) for s in stems)
        return f"{head}; none timed before in this mode, so no estimate" + (
            f" (--quick took about {q / 60:.0f} min; a full run is longer)"
            if not quick and q else "")
    rest = [s for s in stems if s not in known]
    return (f"{head}; about {total / 60:.0f} min ({total:.0f} s) by their last timed runs"
            + (f", plus {len(rest)} never timed ({', '.join(rest)})" if rest else ""))


def cmd_bench(args) -> int:
    """Run the benchmark scripts: ``OUT/REPORT.md`` (what they printed), ``OUT/results/``
    (each script's printed text ``STEM.txt`` and, written by the script itself through
    ``$TORCH_SH_BENCH_JSON``, its JSON ``STEM.json`` and the files it refers to) and,
    with ``--report``, the page ``OUT/index.html`` built from them (``benchmarks/report.py``).
    REPORT.md and the page are rewritten as each script ends (a stopped run keeps what
    finished); each script's wall time goes to ``OUT/results/times.json``, and the next
    run's estimate reads it (else the checkout's ``benchmarks/results/times.json``)."""
    root = Path(args.dir) if args.dir else Path(__file__).resolve().parents[2] / "benchmarks"
    if not root.is_dir():
        raise UserError(f"benchmarks folder not found at {root} (run from a source checkout)")
    scripts = sorted(p for p in root.glob("*.py") if not p.name.startswith("_")
                     and p.stem not in _BENCH_TOOLS)
    if args.only:
        scripts = [p for p in scripts if p.stem in args.only]
    if not scripts:
        raise UserError(f"no benchmark scripts to run in {root} (--only {args.only})")
    out = Path(args.out)
    report, results, page = out / "REPORT.md", out / "results", out / "index.html"
    per_script = [(results / f"{p.stem}.txt", results / f"{p.stem}.json") for p in scripts]
    outputs = _plan_outputs([report, *(f for pair in per_script for f in pair)]
                            + ([page] if args.report else []), args.overwrite)
    mode = "quick" if args.quick else "full"
    times = _bench_times(root / "results" / _BENCH_TIMES, results / _BENCH_TIMES)
    print(_bench_estimate([p.stem for p in scripts], times, args.quick), flush=True)
    builder = None
    if args.report:  # the page's builder is a tool of the checkout: benchmarks/report.py
        import importlib.util

        spec = importlib.util.spec_from_file_location("_torch_sh_report", Path(
            __file__).resolve().parents[2] / "benchmarks" / "report.py")
        builder = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(builder)
    env = {**os.environ, "TORCH_SH_BENCH_JSON": str(results.resolve())}
    sections, failed, t0 = [], [], time.perf_counter()
    with outputs:
        results.mkdir(exist_ok=True)
        with _progress(list(zip(scripts, per_script)), "bench", args.quiet) as bar:
            for i, (p, (text, js)) in enumerate(bar):
                args.interrupted = (f"interrupted; {i} of {len(scripts)} script(s) finished, "
                                    f"kept in {report} and {results}/")
                js.unlink(missing_ok=True)  # a stale JSON would pass for this run's
                cmd = [sys.executable, str(p)] + (["--quick"] if args.quick else [])
                bar.write(f"== {p.name}", file=sys.stdout)
                t1 = time.perf_counter()
                r = subprocess.run(cmd, cwd=root, capture_output=True, text=True, env=env)
                bar.write(r.stdout[-4000:], file=sys.stdout)
                if r.returncode != 0:
                    failed.append(p.name)
                    bar.write(r.stderr[-2000:], file=sys.stderr)
                text.write_text(r.stdout + ("" if r.returncode == 0 else
                                            f"\n[exit code {r.returncode}]\n{r.stderr[-2000:]}"))
                sections.append(f"## {p.stem}\n\n```\n{r.stdout.strip()}\n```\n")
                saved = _bench_times(results / _BENCH_TIMES)  # the next run's estimate
                saved[mode][p.stem] = round(time.perf_counter() - t1, 1)
                write_text(results / _BENCH_TIMES, json.dumps(saved, indent=1))
                done = "" if i + 1 == len(scripts) else \
                    f"\n_{i + 1} of {len(scripts)} scripts so far._\n"
                write_text(report, "# torch_sh accuracy/time report\n\n" + "\n".join(sections)
                           + done)
                if builder is not None:
                    builder.build_report(results, page)
    dt = time.perf_counter() - t0
    wrote = f"{report}" + (f" and {page}" if args.report else "")
    if failed:
        raise UserError(f"benchmark(s) failed: {', '.join(failed)} (report written to {wrote})")
    print(f"bench: ran {len(scripts)} script(s) in {dt:.1f} s ({dt / len(scripts):.1f} s per "
          f"script); wrote {wrote}")
    return 0
