"""Dataset-scale jobs: relight G-buffer sets under map sets, estimate lighting from images.

The public module of the jobs behind ``torch-sh relight`` and ``torch-sh estimate`` (not
deprecated: import them from here). Their code lives with the command line, in
``torch_sh.cli.jobs`` (job list and sharding, journal and manifest, relighting,
estimation); this module re-exports its public names.

* :func:`relight_dataset` renders every ``(G-buffer, map)`` job of a set (all pairs, or a
  job list from :func:`read_job_list`) to ``OUT/MAP/NAME.exr`` (and ``.png``): sharded,
  resumable, with a manifest.
* :func:`estimate_lighting` fits diffuse SH lighting to linear images rendered from known
  G-buffers, per image or shared by all of them (:func:`normal_equations`,
  :func:`solve_lighting`); :func:`estimate_environment` fits environment maps to glossy
  images through the shader.
* :func:`expand_inputs` (folders, globs, files) and :func:`unique_names` build the inputs
  and the output names.

Distribution. Under ``torchrun`` (``WORLD_SIZE > 1`` in the environment) the process group
is initialised here — gloo, or nccl when ``device`` is CUDA — unless the caller already did;
nothing is initialised otherwise. Relighting shards its sorted list of *units* (one G-buffer
under one pass of at most ``maps_per_pass`` maps) into contiguous blocks balanced by output
count, so every output is rendered by exactly one rank, each G-buffer is read once per pass
and each rank builds the Environments of only the maps it meets. Estimation shards pairs by
``index % world_size``; a shared fit all-reduces the normal equations ``AᵀA``, ``Aᵀb``
(float64 sums: the same solution as one process up to summation order).

Determinism. A render depends on its inputs and parameters only, never on the rank, the
batch it was shaded in or the order of the run: G-buffers of one size are shaded as a batch
(bitwise the same as one by one), and the shader's per-material methods — the costly part
of :meth:`~torch_sh.shading.DeferredShader.plan` (1–5 s per material and map), and the only
part of a plan that is valid for another G-buffer (its tiles and pixel groups are not) —
are planned once per ``(map, material)`` on the first of the first ``plan_sample`` inputs
(in input order) that holds the material, on every rank alike; a material found in none of
them is planned on each G-buffer that holds it.

Safety. A run holds an exclusive lock on ``OUT`` (``OUT/.torch_sh.lock``, naming its
holder; a second run into it is refused). Output names are input stems (:func:`output_stems`:
``..``, ``.``, empty and OUT's own bookkeeping names become ``map-N`` / ``gbuffer-N``), and
every output folder is checked to resolve inside ``OUT`` before anything is written.

Resumability. Outputs are written atomically: into the run's staging folder
(``OUT/.torch_sh/tmp-RUN-R``), then renamed into place. Each rank appends a record per
output (paths, sizes, mtimes, sha256 of the EXR, parameters) to
``OUT/.torch_sh/rank-R.jsonl``, and rank 0 merges them into ``OUT/manifest.json`` once every
rank is done. A killed run's staging folder (named in its journal) is emptied by the next
run; nothing else is removed but files and empty folders a run made itself. A restarted
run skips every output whose record matches its job, parameters, inputs and file (sizes
and mtimes) and renders the rest. An existing file is replaced when these parameters
wrote it and it is as its record left it (stale: its inputs changed), when no record
names it but a run with these parameters wrote into ``OUT`` before (killed between the
write and the record), or with ``overwrite``; otherwise (other parameters, changed since
written, not ours) it is refused. Inputs that cannot be read or shaded are failures of
their jobs: recorded with the file's name, reported, the rest completed (exit status 1).
A run-level error (disk full) keeps the renders journalled so far. Set
``TORCH_SH_FAIL_AFTER=k`` to stop a process after ``k`` outputs as if it had been killed
(tests).
"""

from .cli import jobs as _jobs
from .cli.jobs import (  # noqa: F401 (public constants and helpers outside __all__ too)
    GBUFFER_SUFFIXES,
    KERNELS,
    LAYOUTS,
    MAP_SUFFIXES,
    MAX_MAPS_PER_PASS,
    PLAN_OVER_READ,
    EstimateSummary,
    RelightSummary,
    SimulatedKill,
    check_device,
    check_stem,
    choose_maps_per_pass,
    coverage_warning,
    diffuse_design,
    estimate_environment,
    estimate_lighting,
    estimate_names,
    expand_images,
    expand_inputs,
    max_workers,
    normal_equations,
    output_stems,
    pair_gbuffers,
    prepare_gbuffer,
    read_job_list,
    relight_dataset,
    solve_lighting,
    unique_names,
)
from .cli.jobs import journal as _journal

# documented here, the public module (their values are the journal's)
#: Environment variable of the test hook: stop after this many outputs, as if killed.
FAIL_AFTER_ENV = _journal.FAIL_AFTER_ENV
#: The merged manifest, in the output folder; per-rank journals live in ``.torch_sh/``.
MANIFEST = _journal.MANIFEST
#: The lock file of a relight run in its output folder.
LOCK = _journal.LOCK

__all__ = list(_jobs.__all__)  # the same public names as the implementation's package
