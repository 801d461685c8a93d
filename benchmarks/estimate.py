"""Lighting estimation (issue 24): an environment map from a glossy and a matte sphere.

For each real map (64×128 lat-long, mean 1), the library's exact reference
(``tests/oracle/envmap_numpy.shade_exact``: ``∫ L f cos`` of the map's bilinear
interpolant, ~1e-4 accurate) renders

* the **inputs**: a GGX 0.25 sphere (F0 = 1) and a matte sphere (Lambert, albedo 0.8),
  orthographic, head-on from +x, ``IN_SIZE``² pixels;
* **novel materials and views** not in the input: spheres seen from −y (90° away) of GGX
  0.5 and GGX 0.15 (F0 = 1) and of a plastic (Lambert 0.5 + GGX 0.35, F0 0.04), and the
  Blender-style G-buffer of :func:`torch_sh.scenes.sphere_scene` (perspective camera,
  floor, matte, plastic and gold spheres; ``SCENE_SIZE``).

:func:`torch_sh.estimate.fit_environment` recovers a 64×128 map from the two inputs; the
novel renders are then shaded by ``DeferredShader`` at its defaults (tolerance 2 %) under
the estimated map, under the true map, and under today's estimate (l ≤ 2 diffuse least
squares from the matte sphere, shaded as SH coefficients), each against the reference:
mean relative error ``|Σ_c pred − Σ_c ref| / Σ_c ref`` over the covered pixels. Target:
estimated ≤ max(1.5 × true, true + 3 %).

Fit time: two 256×256 inputs (glossy and matte) rendered by the shader from the true map
(the exact reference would take ~10 min per image here), 32×64 (the issue's size) and
64×128 maps, 2 threads; median of ``--repeats`` fits, wall and CPU seconds. Target
≤ 60 s.

References are cached in ``benchmarks/out/estimate_cache`` (keyed by map, pixels and
BRDF); the first run computes them in ``--jobs`` processes.

    python benchmarks/estimate.py [--quick] [--jobs 2] [--json out.json] [--figure out.png]
"""

from __future__ import annotations

import argparse
import concurrent.futures
import hashlib
import multiprocessing
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch
from _timing import ENVMAPS, json_path, markdown_table, real_map, recorded, run_info, table

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import torch_sh  # noqa: E402
from tests.oracle import envmap_numpy as oracle_env  # noqa: E402
from tests.oracle import sh_numpy as oracle  # noqa: E402
from torch_sh.brdf import GGX  # noqa: E402
from torch_sh.estimate import diffuse_lighting, fit_environment, image_residual  # noqa: E402
from torch_sh.maps import latlong_directions, latlong_solid_angles  # noqa: E402
from torch_sh.scenes import MATERIALS, sphere_scene  # noqa: E402
from torch_sh.shading.plan import mean_relative_error  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CACHE = ROOT / "benchmarks" / "out" / "estimate_cache"
MAPS = ["grace_latlong.exr", "venice_sunset_1k.hdr", "studio_small_03_1k.hdr",
        "grace_probe.hdr", "rnl_probe.hdr", "campus_probe.hdr"]
MAP_ROWS = 64
#: the estimated map: the true map's own size (32×64 cannot hold studio's softboxes: the
#: true map pooled to 32×64 is 27 % off on the glossy input itself)
SIZE = (64, 128)
#: map sizes of the fit-time table (the issue's 32×64, and SIZE)
TIME_SIZES = ((32, 64), SIZE)
IN_VIEW, NOVEL_VIEW = (1.0, 0.0, 0.0), (0.0, -1.0, 0.0)
IN_SIZE, NOVEL_SIZE, SCENE_SIZE, TIME_SIZE = 128, 24, (30, 48), 256
GLOSSY, MATTE = 0.25, 0.8
REL_TOL = 2e-3
#: novel materials: name → (albedo, GGX roughness or None, F0), spheres seen from NOVEL_VIEW
NOVEL = {"GGX 0.5": (None, 0.5, 1.0), "GGX 0.15": (None, 0.15, 1.0),
         "plastic": (0.5, 0.35, 0.04)}
#: blurs of the true map (vMF σ, degrees) tried for what the inputs cannot tell apart
BLURS = (0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 2.0, 2.5, 3.0, 4.0)


# ----------------------------------------------------------------------------- geometry
def sphere(n: int, view):
    """Normals, views ``(N, 3)`` float64 of the orthographic sphere and its ``(n, n)`` mask."""
    nrm, v = oracle_env.sphere_scene_headon(n, view)
    c = (np.arange(n) + 0.5) * (2.0 / n)
    u, w = np.broadcast_arrays((c - 1.0)[None, :], (1.0 - c)[:, None])
    return nrm, v, torch.from_numpy(u * u + w * w < 1.0)


def _image(values, mask) -> torch.Tensor:
    """``(N, 3)`` values at the mask's pixels → ``(1, 3, H, W)`` float32."""
    out = torch.zeros(3, *mask.shape)
    out[:, mask] = torch.as_tensor(np.asarray(values), dtype=torch.float32).reshape(-1, 3).T
    return out[None]


def sphere_gbuffer(n: int, view, albedo=None, f0=None) -> torch_sh.GBuffer:
    nrm, v, m = sphere(n, view)
    k = int(m.sum())
    return torch_sh.GBuffer(
        normal=_image(nrm, m), view=_image(v, m), mask=m[None, None],
        albedo=None if albedo is None else _image(np.full((k, 3), albedo), m),
        specular=None if f0 is None else _image(np.full((k, 3), f0), m))


def scene_gbuffer() -> dict:
    """The Blender-style G-buffer (float32 fields of :func:`sphere_scene`)."""
    return sphere_scene(*SCENE_SIZE, dtype=torch.float32)


# ----------------------------------------------------------------------------- reference
def _parts(kind: str):
    """Oracle BRDF of a linear part: ``"lambert"`` (albedo 1) or ``"ggx:R:F0R,F0G,F0B"``."""
    if kind == "lambert":
        return oracle.lambert(1.0)
    _, r, f0 = kind.split(":")
    return oracle.ggx(float(r), np.asarray([float(x) for x in f0.split(",")]))


def _reference_job(env: np.ndarray, nrm: np.ndarray, v: np.ndarray, kind: str):
    out = oracle_env.shade_exact(env, nrm, v, _parts(kind), rel_tol=REL_TOL)
    return np.broadcast_to(out, (nrm.shape[0], 3)).copy()


def references(jobs: list, workers: int) -> dict:
    """Exact shading ``(N, 3)`` per job ``(key, env, normals, views, part)``, cached on disk."""
    CACHE.mkdir(parents=True, exist_ok=True)
    out, todo = {}, []
    for key, env, nrm, v, kind in jobs:
        h = hashlib.sha1(env.tobytes() + nrm.tobytes() + v.tobytes() + kind.encode()
                         + repr(REL_TOL).encode()).hexdigest()[:20]
        path = CACHE / f"{h}.npy"
        if path.is_file():
            out[key] = np.load(path)
        else:
            todo.append((key, path, (env, nrm, v, kind)))
    if not todo:
        return out
    t0 = time.perf_counter()
    print(f"computing {len(todo)} references ({workers} processes) ...", file=sys.stderr)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = "1"
    ctx = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(max(1, workers), mp_context=ctx) as ex:
        futs = {ex.submit(_reference_job, *args): (key, path) for key, path, args in todo}
        for f in concurrent.futures.as_completed(futs):
            key, path = futs[f]
            out[key] = f.result()
            np.save(path, out[key])
    print(f"references done in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return out


def _f0(x) -> str:
    x = (x,) * 3 if np.isscalar(x) else x
    return ",".join(f"{float(c):g}" for c in x)


def scene_jobs(name: str, env: np.ndarray) -> list:
    """Reference jobs of one map: inputs, novel spheres, the scene's material parts."""
    jobs = []
    nrm, v, _ = sphere(IN_SIZE, IN_VIEW)
    jobs += [((name, "in", "lambert"), env, nrm, v, "lambert"),
             ((name, "in", "glossy"), env, nrm, v, f"ggx:{GLOSSY}:1,1,1")]
    nrm, v, _ = sphere(NOVEL_SIZE, NOVEL_VIEW)
    jobs.append(((name, "novel", "lambert"), env, nrm, v, "lambert"))
    for mat, (_, r, f0) in NOVEL.items():
        jobs.append(((name, "novel", mat), env, nrm, v, f"ggx:{r}:{_f0(f0)}"))
    s = scene_gbuffer()
    m = s["mask"][0, 0]
    sn = s["normal"][0].double().permute(1, 2, 0)[m].numpy()
    sv = s["view"][0].double().permute(1, 2, 0)[m].numpy()
    jobs.append(((name, "scene", "lambert"), env, sn, sv, "lambert"))
    mat = s["material"][0, 0][m].numpy()
    for mid, (_, _, spec, rough) in MATERIALS.items():
        sel = mat == mid
        if max(spec) > 0 and sel.any():
            jobs.append(((name, "scene", mid), env, sn[sel], sv[sel], f"ggx:{rough}:{_f0(spec)}"))
    return jobs


def reference_images(name: str, refs: dict) -> dict:
    """The exact renders ``(1, 3, H, W)`` float32: inputs, novel spheres, the scene."""
    _, _, m_in = sphere(IN_SIZE, IN_VIEW)
    _, _, m_nv = sphere(NOVEL_SIZE, NOVEL_VIEW)
    out = {"glossy": _image(refs[(name, "in", "glossy")], m_in),
           "matte": MATTE * _image(refs[(name, "in", "lambert")], m_in)}
    lam = _image(refs[(name, "novel", "lambert")], m_nv)
    for mat, (alb, _, _) in NOVEL.items():
        spec = _image(refs[(name, "novel", mat)], m_nv)
        out[mat] = spec if alb is None else spec + alb * lam
    s = scene_gbuffer()
    m = s["mask"][0, 0]
    img = _image(refs[(name, "scene", "lambert")], m) * s["albedo"]
    mat = s["material"][0, 0]
    for mid in MATERIALS:
        if (name, "scene", mid) in refs:
            sel = m & (mat == mid)
            part = torch.zeros(3, *m.shape)
            part[:, sel] = torch.from_numpy(refs[(name, "scene", mid)]).float().T
            img = img + part[None]
    out["scene"] = img
    return out


# ----------------------------------------------------------------------------- shading
def novel_targets() -> dict:
    """name → (G-buffer, shader brdf) of the novel renders."""
    out = {}
    for mat, (alb, r, f0) in NOVEL.items():
        out[mat] = (sphere_gbuffer(NOVEL_SIZE, NOVEL_VIEW, alb, f0), GGX(r))
    s = scene_gbuffer()
    brdf = {mid: GGX(rough) for mid, (_, _, spec, rough) in MATERIALS.items() if max(spec) > 0}
    out["scene"] = (torch_sh.GBuffer(**{k: s[k] for k in (
        "normal", "albedo", "specular", "material", "view", "mask")}), brdf)
    return out


def shade(gb, brdf, lighting) -> torch.Tensor:
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "tolerance cannot be met": measured below anyway
        return torch_sh.DeferredShader(brdf=brdf)(gb, lighting).detach()


def error(pred, ref, mask) -> float:
    m = mask.reshape(-1)
    return mean_relative_error(pred.reshape(3, -1).T[m], ref.reshape(3, -1).T[m])


def l2_fit(gb, image) -> torch.Tensor:
    """Today's estimate: l ≤ 2 diffuse least squares of the matte image → ``(1, 3, 9)``."""
    m = gb.mask[0, 0]
    return diffuse_lighting(gb.normal[0].permute(1, 2, 0)[m], gb.albedo[0].permute(1, 2, 0)[m],
                            image[0].permute(1, 2, 0)[m])[None].float()


def blurred(env: torch.Tensor, degrees: float) -> torch.Tensor:
    """The lat-long map ``(C, H, W)`` convolved with a von Mises–Fisher kernel of angular
    width σ = ``degrees`` (``exp((cos γ − 1)/σ²)``, normalised per texel): a brute-force
    sum over texel pairs (``(HW)²``, fine at 64×128)."""
    C, H, W = env.shape
    d = latlong_directions(H, W, dtype=torch.float64).reshape(-1, 3)
    om = latlong_solid_angles(H, W, dtype=torch.float64).reshape(-1)
    s = np.radians(degrees)
    K = torch.exp((d @ d.T - 1) / (s * s)) * om
    K = K / K.sum(1, keepdim=True)
    return (env.double().reshape(C, -1) @ K.T).reshape(C, H, W).to(env.dtype)


def indistinguishable(env, g_in, eps: float, targets: dict, ims: dict):
    """What the glossy input cannot tell apart: the widest blur of the true map
    (:data:`BLURS`) whose GGX input render moves by no more than ``eps`` (the fit's own
    input residual), and each novel render's error under that blurred map. An estimate
    that reproduces the inputs to ``eps`` may be that map."""
    base = shade(g_in, GGX(GLOSSY), torch_sh.Environment(env.float()))
    best = None
    for deg in BLURS:
        env_b = torch_sh.Environment(blurred(env.float(), deg))
        if error(shade(g_in, GGX(GLOSSY), env_b), base, g_in.mask[0, 0]) > eps:
            break
        best = (deg, env_b)
    if best is None:
        return None, {}
    return best[0], {t: error(shade(gb, brdf, best[1]), ims[t], gb.mask[0, 0])
                     for t, (gb, brdf) in targets.items()}


# ----------------------------------------------------------------------------- runs
def accuracy(maps: list, workers: int, emit) -> tuple[list, list, dict]:
    refs = {}
    for name, env in maps:  # map by map: each map's references are on disk when done
        refs.update(references(scene_jobs(name, env.numpy()), workers))
    rows, blur_rows, pictures = [], [], {}
    targets = novel_targets()
    g_in = sphere_gbuffer(IN_SIZE, IN_VIEW, f0=1.0)
    m_in = sphere_gbuffer(IN_SIZE, IN_VIEW, albedo=MATTE)
    for name, env in maps:
        ims = reference_images(name, refs)
        true = torch_sh.Environment(env.float())
        t0, c0 = time.perf_counter(), time.process_time()
        fit = fit_environment([ims["glossy"], ims["matte"]], [g_in, m_in], GGX(GLOSSY), SIZE)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        l2 = l2_fit(m_in, ims["matte"])
        e_fit_true = image_residual(true, [ims["glossy"], ims["matte"]], [g_in, m_in],
                                    GGX(GLOSSY))[1]
        deg, under = indistinguishable(env, g_in, fit.relative_error, targets, ims)
        goals = {}
        for tname, (gb, brdf) in targets.items():
            ref = ims[tname]
            mask = gb.mask[0, 0]
            e_true = error(shade(gb, brdf, true), ref, mask)
            img_est = shade(gb, brdf, fit)
            e_est = error(img_est, ref, mask)
            e_l2 = error(shade(gb, brdf, l2), ref, mask)
            goal = goals[tname] = max(1.5 * e_true, e_true + 0.03)
            rows.append([name, tname, 100 * e_est, 100 * e_true, 100 * e_l2, 100 * goal,
                         "yes" if e_est <= goal else "no", wall, cpu, fit.directions,
                         100 * fit.relative_error])
            emit(f"{name:22s} {tname:9s} est {100 * e_est:6.2f}%  true {100 * e_true:6.2f}%  "
                 f"l<=2 {100 * e_l2:7.2f}%  target {100 * goal:5.2f}%  fit {wall:5.1f} s")
            if tname == "GGX 0.5":
                pictures[name] = (env, fit.image[0].double(), ims[tname], shade(gb, brdf, true),
                                  img_est)
        blur_rows.append([name, 100 * fit.relative_error, 100 * e_fit_true,
                          deg if deg is not None else "-"]
                         + [f"{100 * under[t]:.3g} ({'≤' if under[t] <= goals[t] else '>'} "
                            f"{100 * goals[t]:.3g})" if t in under else "-" for t in targets])
        emit(f"{name:22s} the input cannot tell the true map from its {deg}° blur: "
             + ", ".join(f"{t} {100 * e:.2f}%" for t, e in under.items()))
    return rows, blur_rows, pictures


def fit_time(maps: list, repeats: int, emit) -> list:
    """Median wall and CPU seconds of fits to two TIME_SIZE² shader renders, 2 threads, at
    each of TIME_SIZES."""
    torch.set_num_threads(2)
    g = sphere_gbuffer(TIME_SIZE, IN_VIEW, f0=1.0)
    m = sphere_gbuffer(TIME_SIZE, IN_VIEW, albedo=MATTE)
    rows = []
    for name, env in maps:
        true = torch_sh.Environment(env.float())
        ims = [shade(g, GGX(GLOSSY), true), shade(m, None, true)]
        for size in TIME_SIZES:
            walls, cpus, fit = [], [], None
            for _ in range(repeats):
                t0, c0 = time.perf_counter(), time.process_time()
                fit = fit_environment(ims, [g, m], GGX(GLOSSY), size)
                walls.append(time.perf_counter() - t0)
                cpus.append(time.process_time() - c0)
            w, c = statistics.median(walls), statistics.median(cpus)
            rows.append([name, f"{size[0]}×{size[1]}", int(fit.pixels), w, c,
                         "yes" if w <= 60 else "no", 100 * fit.relative_error])
            emit(f"{name:22s} {size[0]}x{size[1]} fit of 2 x {TIME_SIZE}^2 ({fit.pixels} px): "
                 f"{w:.1f} s wall, {c:.1f} s CPU")
    return rows


def figure(pictures: dict, path: Path) -> None:
    """Per map: true map, estimated map, the GGX 0.5 sphere (novel view) relit with each,
    and the reference; tonemapped x/(1+x) at one exposure per row."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(pictures)
    fig, axes = plt.subplots(len(names), 5, figsize=(13, 2.1 * len(names)), squeeze=False,
                             gridspec_kw={"width_ratios": [2, 2, 1, 1, 1]})
    cols = ["true map", f"estimated {SIZE[0]}×{SIZE[1]}", "GGX 0.5, true map", "GGX 0.5, estimated",
            "reference"]

    def tone(x, k):
        x = (x * k).clamp_min(0)
        return (x / (1 + x)).pow(1 / 2.2).permute(1, 2, 0).numpy()

    for r, name in enumerate(names):
        env, est, ref, img_true, img_est = pictures[name]
        k_map = 1.0 / float(env.mean())
        k_img = 1.0 / max(float(ref[ref > 0].mean()), 1e-12)
        for c, (x, k) in enumerate([(env, k_map), (est, k_map), (img_true[0], k_img),
                                    (img_est[0], k_img), (ref[0], k_img)]):
            ax = axes[r, c]
            ax.imshow(tone(x.float(), k), interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(cols[c], fontsize=9)
        axes[r, 0].set_ylabel(name, fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    plt.close(fig)


RESULTS = ROOT / "benchmarks" / "results" / "estimate.md"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="one map, one timing repeat")
    ap.add_argument("--jobs", type=int, default=2, help="processes for the references")
    ap.add_argument("--repeats", type=int, default=3, help="timed fits per map")
    ap.add_argument("--timing-maps", type=int, default=2, help="maps the fit is timed on")
    ap.add_argument("--references-only", action="store_true",
                    help="compute the cached references and stop")
    ap.add_argument("--json", help="result JSON (default $TORCH_SH_BENCH_JSON/estimate.json)")
    ap.add_argument("--results", default=str(RESULTS), help="the Markdown summary")
    ap.add_argument("--figure", default=str(ROOT / "docs" / "estimation.png"))
    args = ap.parse_args(argv)
    maps = [(Path(f).stem, real_map(ENVMAPS / f, MAP_ROWS)) for f in MAPS
            if (ENVMAPS / f).is_file()]
    if not maps:
        print(f"real maps not found in {ENVMAPS} (set $TORCH_SH_ENVMAPS)", file=sys.stderr)
        return 1
    maps = maps[:1] if args.quick else maps
    if args.references_only:
        for name, env in maps:
            references(scene_jobs(name, env.numpy()), args.jobs)
        return 0
    torch.set_num_threads(2)
    lines: list = []

    def emit(text):
        print(text, flush=True)
        lines.append(text)

    out = json_path(__file__, args.json)
    result = {"name": "estimate", "title": "Lighting estimation: a map from a glossy and a "
              "matte sphere", "run": run_info(args.quick), "notes": [], "tables": []}
    cols = ["map", "novel render", "estimated %", "true map %", "l<=2 fit %", "target %",
            "met", "fit s (wall)", "fit s (CPU)", "constrained texels", "input residual %"]
    about = ("Mean relative error of the pixel sums over the covered pixels, against the "
             "library's exact reference (`tests/oracle`). Estimated: `fit_environment` "
             f"({SIZE[0]}×{SIZE[1]}) from a GGX {GLOSSY} (F0 = 1) and a matte (albedo "
             f"{MATTE}) sphere, "
             f"{IN_SIZE}² exact renders seen from +x; novel renders: spheres seen from −y "
             "(GGX 0.5, GGX 0.15, plastic: Lambert 0.5 + GGX 0.35 F0 0.04) and the "
             "Blender-style scene of `sphere_scene` (perspective, floor, plastic and gold "
             f"spheres, {SCENE_SIZE[1]}×{SCENE_SIZE[0]}). True map: the "
             f"{MAP_ROWS}×{2 * MAP_ROWS} map itself; l<=2: diffuse least squares of the matte "
             "sphere, shaded as SH. Every render by `DeferredShader` at its defaults. "
             "Target: estimated ≤ max(1.5 × true, true + 3 %).")
    bcols = (["map", "input residual %", "true map's input residual %", "blur °"]
             + [f"{t} under the blur % (target)" for t in NOVEL] + ["scene % (target)"])
    bout = ("Input residual: the fit's mean relative error on its two inputs "
            "(`FittedEnvironment.relative_error`); the true map's: the same figure of the "
            "true map (`image_residual`). Where the estimate's is the smaller, the fit "
            "explains its inputs as well as the true map does, and what still differs between "
            "the two maps is what the inputs do not determine. Blur: the widest von "
            "Mises–Fisher blur of the true map (σ, of "
            f"{', '.join(f'{b:g}' for b in BLURS)}°) whose GGX {GLOSSY} input render moves by "
            "no more than the fit's own input residual, and the novel renders' errors under "
            "that blurred map (against the exact reference; the target in brackets): a map "
            "the inputs cannot tell from the true one, and one fit among many.")
    tcols = ["map", "map size", "pixels", "wall s", "CPU s", "<= 60 s", "input residual %"]
    tabout = (f"Two {TIME_SIZE}×{TIME_SIZE} sphere images (glossy, matte; shader renders), "
              "32×64 (the issue's size) and 64×128 maps, `torch.set_num_threads(2)`; median "
              "of the repeats; CPU: `time.process_time` of the process (all threads). Other "
              "jobs share the machine: the CPU time is the figure to compare.")
    def write(rows, blur_rows, trows):
        """The figure and the Markdown summary of what is measured so far."""
        load = os.getloadavg()
        head = (f"torch {torch.__version__}, 2 threads, {os.cpu_count()} CPUs, load average "
                f"{load[0]:.1f} / {load[1]:.1f} at the end" + ("; --quick" if args.quick else ""))
        met = sum(r[6] == "yes" for r in rows)
        text = ["# Lighting estimation benchmark (`benchmarks/estimate.py`)\n", head + "\n",
                about + "\n", markdown_table(cols, rows),
                f"\nTargets met: {met} of {len(rows)} novel renders.\n",
                "\n## What the glossy input cannot tell apart\n", bout + "\n",
                markdown_table(bcols, blur_rows),
                "\n## Fit time\n", tabout + "\n",
                markdown_table(tcols, trows) if trows else "(not measured in this run)"]
        Path(args.results).parent.mkdir(parents=True, exist_ok=True)
        Path(args.results).write_text("\n".join(text) + "\n")
        print("\n".join(text), flush=True)

    with recorded(__file__, args.json, result):
        rows, blur_rows, pictures = accuracy(maps, args.jobs, emit)
        result["tables"].append(table("Novel materials and views relit with the estimated "
                                      "map, vs the exact reference", cols, rows, about))
        result["tables"].append(table("What the glossy input cannot tell apart", bcols,
                                      blur_rows, bout))
        fig = Path(args.figure)
        figure(pictures, fig)
        if out is not None:
            rel = os.path.relpath(fig, out.parent)
            result["figures"] = [{"title": "Estimated maps", "file": rel, "caption":
                                  "true map, estimated map, and a GGX 0.5 sphere seen from "
                                  "a novel view relit with each, next to the reference"}]
        write(rows, blur_rows, [])
        n_time = 0 if args.timing_maps <= 0 else 1 if args.quick else args.timing_maps
        trows = fit_time(maps[:n_time], 1 if args.quick else args.repeats, emit)
        if trows:
            result["tables"].append(table(
                f"Fit time, two {TIME_SIZE}×{TIME_SIZE} images, 2 threads", tcols,
                trows, tabout))
        load = os.getloadavg()
        result["notes"] += [f"load average {load[0]:.1f} / {load[1]:.1f} at the end"]
        write(rows, blur_rows, trows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
