"""Shared timing helpers: medians and interquartile ranges over repeats, and the JSON
result files that ``benchmarks/report.py`` turns into the report page and the
documentation's Performance page (``docs/performance.md``)."""

from __future__ import annotations

import contextlib
import datetime
import json
import math
import os
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

#: The real environment maps (grace, studio, venice, ...): ``$TORCH_SH_ENVMAPS``, else the
#: checkout's ``data/envmaps/``. Benchmarks fall back to the procedural sky, or skip the
#: real-map part, where the folder is absent.
ENVMAPS = Path(os.environ.get("TORCH_SH_ENVMAPS", Path(__file__).resolve().parents[1] / "data"
                              / "envmaps"))


def clock() -> float:
    """Seconds: wall time, or with ``TORCH_SH_BENCH_CLOCK=cpu`` the process's CPU time
    divided by torch's thread count — what an idle machine's wall time would be, and
    steadier on a shared machine, whose wall times grow with its load."""
    if os.environ.get("TORCH_SH_BENCH_CLOCK", "wall") == "cpu":
        import torch

        return time.process_time() / torch.get_num_threads()
    return time.perf_counter()


def clock_name() -> str:
    """How :func:`clock` measures, for a table's caption."""
    return ("CPU time / threads" if os.environ.get("TORCH_SH_BENCH_CLOCK", "wall") == "cpu"
            else "wall time")


def measure(fn, repeats: int = 5, warmup: int = 1) -> tuple[float, float]:
    """Run ``fn`` ``warmup + repeats`` times; return (median, IQR) in milliseconds of
    :func:`clock`."""
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeats):
        t0 = clock()
        fn()
        ts.append((clock() - t0) * 1e3)
    q = statistics.quantiles(ts, n=4) if len(ts) >= 2 else [ts[0]] * 3
    return statistics.median(ts), q[2] - q[0]


#: A cell or verdict whose value could not be measured (a peer library is not installed:
#: its timings are NaN), instead of "nan" and a "missed" target.
NOT_MEASURED = "not measured"


def measured(v) -> bool:
    """Whether ``v`` is a measured number (not None, NaN or inf)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def verdict(values, target: float, at_most: bool = True) -> str:
    """A target's verdict: ``values`` one number or ``{label: number}``, each met when
    ``<= target`` (``at_most``) or ``>= target``. "met", "missed" (``missed at LABEL, ...``
    for a dict), or :data:`NOT_MEASURED` where no value is (``..., not measured at LABEL``
    for the labels without one)."""
    if not isinstance(values, dict):
        values = {None: values}
    known = {k: v for k, v in values.items() if measured(v)}
    if not known:
        return NOT_MEASURED
    missed = [str(k) for k, v in known.items() if not (v <= target if at_most else v >= target)]
    text = "met" if not missed else "missed" + (f" at {', '.join(missed)}" if None not in
                                                known else "")
    absent = [str(k) for k in values if k not in known]
    return text + (f", {NOT_MEASURED} at {', '.join(absent)}" if absent else "")


def build_time(info: dict) -> str:
    """How a fused kernel family (``torch_sh._fused.info(...)``) came to be: built in
    ``X s`` on first use, or prebuilt at install (no build time to print, not "nan s")."""
    s = info.get("build_seconds")
    if measured(s):
        return f"built in {s:.0f} s on first use (cached by source hash)"
    if info.get("how") == "prebuilt":
        return "prebuilt at install (no build here)"
    return f"build time {NOT_MEASURED}"


def markdown_table(header: list[str], rows: list[list]) -> str:
    def fmt(v):
        if v is None or (isinstance(v, float) and not math.isfinite(v)):
            return NOT_MEASURED
        if isinstance(v, float):
            return f"{v:.3g}"
        return str(v)

    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(fmt(v) for v in r) + " |" for r in rows]
    return "\n".join(lines)


# ----------------------------------------------------------------------------- JSON results
#: Folder where every benchmark writes ``<script stem>.json`` when set (``torch-sh bench``
#: sets it to ``OUT/results``); files a JSON refers to (figures, gallery PNGs) lie beside it.
JSON_ENV = "TORCH_SH_BENCH_JSON"
SCHEMA = "torch_sh.bench/1"


def json_path(script: str, path: str | None = None) -> Path | None:
    """Where ``script`` (its ``__file__``) writes its JSON: ``path`` (a ``--json PATH``
    option) when given, else ``$TORCH_SH_BENCH_JSON/<stem>.json`` when that is set, else
    None (no JSON)."""
    if path:
        return Path(path)
    folder = os.environ.get(JSON_ENV)
    return Path(folder) / f"{Path(script).stem}.json" if folder else None


def run_info(quick: bool = False) -> dict:
    """The run's context for a JSON result: command, time, torch, threads, CPUs, git."""
    root = Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, text=True,
                              capture_output=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "torch_sh"], cwd=root,
                               text=True, capture_output=True, check=True).stdout.strip()
        git = head + (" with uncommitted changes" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        git = "unknown"
    import torch

    return {"command": " ".join(["python", *sys.argv]), "quick": bool(quick),
            "date": datetime.datetime.now().isoformat(timespec="seconds"),
            "torch": torch.__version__, "threads": torch.get_num_threads(),
            "cpus": os.cpu_count(), "git": git}


def table(title: str, columns: list, rows: list, note: str = "", readme: bool = False
          ) -> dict:
    """A table entry of a result JSON: ``{"title", "columns", "rows", "note"}``; ``readme``:
    the documentation's Performance page shows it (``python benchmarks/report.py RESULTS
    --readme`` prints it with a line naming its source; ``tests/test_docs.py`` checks the
    page holds it)."""
    t = {"title": title, "columns": list(columns), "rows": [list(r) for r in rows],
         "note": note}
    if readme:
        t["readme"] = True
    return t


@contextlib.contextmanager
def eager_path():
    """torch_sh's eager path for the block: ``TORCH_SH_NO_EXT=1`` (read on every call)."""
    old = os.environ.get("TORCH_SH_NO_EXT")
    os.environ["TORCH_SH_NO_EXT"] = "1"
    try:
        yield
    finally:
        if old is None:
            del os.environ["TORCH_SH_NO_EXT"]
        else:
            os.environ["TORCH_SH_NO_EXT"] = old


# ----------------------------------------------------------------------------- contention
BUSY = "import time\nend = time.monotonic() + {t}\nwhile time.monotonic() < end:\n    pass\n"


def start_busy(k: int, seconds: float = 600.0) -> list:
    """``k`` CPU-bound processes that exit by themselves after ``seconds``."""
    return [subprocess.Popen([sys.executable, "-c", BUSY.format(t=seconds)]) for _ in range(k)]


@contextlib.contextmanager
def busy(k: int, seconds: float = 600.0):
    """``k`` competing CPU-bound processes for the duration of the block (killed after it;
    bounded by ``seconds`` should this process die first)."""
    procs = start_busy(k, seconds)
    try:
        if k:
            time.sleep(0.5)  # let them reach the scheduler
        yield procs
    finally:
        for p in procs:
            p.kill()
        for p in procs:
            p.wait()


def interleaved(fns: dict, repeats: int, clock=time.perf_counter) -> dict:
    """Median wall seconds per call of each ``fn``, the calls interleaved round-robin so that
    a change of load hits every one alike (one warm-up call each); ``clock``: another timer,
    e.g. ``time.thread_time`` (CPU seconds of this thread: one torch thread on a loaded
    machine)."""
    for f in fns.values():
        f()
    ts = {k: [] for k in fns}
    for _ in range(repeats):
        for k, f in fns.items():
            t0 = clock()
            f()
            ts[k].append(clock() - t0)
    return {k: statistics.median(v) for k, v in ts.items()}


def contended(fns: dict, repeats: int = 9, conditions=(0, 1, 2), seconds: float = 600.0
              ) -> dict:
    """``{(k, name): median seconds}`` of each ``fn`` (interleaved, :func:`interleaved`)
    with ``k`` competing busy processes, for each ``k`` in ``conditions`` (issue 13's
    question: how much slower does each get beside DataLoader workers?)."""
    out = {}
    for k in conditions:
        with busy(k, seconds):
            med = interleaved(fns, repeats)
        out.update({(k, name): t for name, t in med.items()})
    return out


def op_count(fn) -> int:
    """Events the torch profiler records for one call of ``fn`` (every op, nested too)."""
    import torch

    with torch.no_grad(), torch.profiler.profile(
            activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        fn()
    return len(prof.events())


def _plain(x):
    """JSON-safe copy: NaN/inf → None, tuples → lists, numpy/torch values → Python, Path → str."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, Path):
        return str(x)
    if hasattr(x, "tolist") and not isinstance(x, (str, bytes)):  # numpy / torch
        return _plain(x.tolist())
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if x is None or isinstance(x, (str, bool, int, float)):
        return x
    return str(x)


def write_json(path, data: dict) -> Path:
    """Write a result dict as JSON at ``path`` (parents created, written atomically).

    Convention (``schema`` ``torch_sh.bench/1``, read by ``report.py``): ``name``
    (script stem), ``title``, ``run`` (:func:`run_info`), optional ``notes`` (list of
    str), ``tables`` (:func:`table`), ``plots`` (``{"title", "x_label", "y_label",
    "x_log", "y_log", "series": [{"label", "x", "y", "style", "point_labels"}]}``),
    ``figures`` (``{"title", "file", "caption"}``, PNG paths relative to the JSON),
    ``gallery`` (benchmarks/gallery.py) and free-form ``data``. NaN and infinities are
    written as null."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    body = {"schema": SCHEMA, **_plain(data)}
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(body, ensure_ascii=False, allow_nan=False, separators=(",", ":"))
                   + "\n")
    os.replace(tmp, path)
    return path


def _terminated(signum, frame):
    raise SystemExit(128 + signum)


@contextlib.contextmanager
def recorded(script: str, path: str | None, result: dict):
    """Write ``result`` as JSON (:func:`json_path` of ``script`` and a ``--json`` ``path``)
    when the block ends, also when it fails, is interrupted (Ctrl-C) or terminated
    (SIGTERM, e.g. ``kill``): then with what it measured so far and a note saying why it
    stopped."""
    old = signal.signal(signal.SIGTERM, _terminated)
    try:
        yield result
    except BaseException as e:
        result.setdefault("notes", []).append(
            f"the run stopped early: {type(e).__name__}: {e}")
        raise
    finally:
        signal.signal(signal.SIGTERM, old)
        out = json_path(script, path)
        if out:
            write_json(out, result)
            print(f"json: {out}")


def real_map(path: Path, rows: int):
    """A real map as a float64 ``(3, rows, 2·rows)`` lat-long of mean 1: angular probes
    (``*_probe.*``) resampled at 4× the rows first, then area-pooled to ``rows``."""
    import torch

    import torch_sh

    layout = "angular" if "_probe" in path.name else "latlong"
    img = torch_sh.io.load_envmap(path, layout).pixels.double()
    if layout == "angular":
        img = torch_sh.environment.to_latlong(img[None], "angular", 4 * rows)[0]
    img = torch.nn.functional.adaptive_avg_pool2d(img[None], (rows, 2 * rows))[0]
    return img / img.mean()
