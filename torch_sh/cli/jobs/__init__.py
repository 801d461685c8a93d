"""The dataset jobs behind ``torch-sh relight`` and ``torch-sh estimate``, by part:

* :mod:`.joblist`: inputs, output names, job list CSVs, the G-buffer reader, the
  ``torchrun`` process group;
* :mod:`.journal`: the output folder's lock, journals and manifest, the target checks;
* :mod:`.relight`: :func:`relight_dataset`;
* :mod:`.estimation`: :func:`estimate_lighting`, :func:`estimate_environment`.

Their public names are documented, and imported by users, as :mod:`torch_sh.jobs`.
"""

from ...estimate import (  # noqa: F401 (re-exported: the fit lives there)
    KERNELS,
    coverage_warning,
    diffuse_design,
    normal_equations,
    solve_lighting,
)
from .estimation import (
    EstimateSummary,
    estimate_environment,
    estimate_lighting,
    estimate_names,
    expand_images,
    pair_gbuffers,
)
from .joblist import (  # noqa: F401 (the constants and prepare_gbuffer: public, not in __all__)
    GBUFFER_SUFFIXES,
    LAYOUTS,
    MAP_SUFFIXES,
    check_device,
    check_stem,
    expand_inputs,
    max_workers,
    output_stems,
    prepare_gbuffer,
    read_job_list,
    unique_names,
)
from .journal import FAIL_AFTER_ENV, LOCK, MANIFEST, SimulatedKill
from .relight import (  # noqa: F401
    MAX_MAPS_PER_PASS,
    PLAN_OVER_READ,
    RelightSummary,
    choose_maps_per_pass,
    relight_dataset,
)

__all__ = ["expand_inputs", "unique_names", "output_stems", "check_stem", "check_device",
           "read_job_list", "relight_dataset", "RelightSummary", "estimate_lighting", "max_workers",
           "EstimateSummary", "estimate_environment", "expand_images", "pair_gbuffers",
           "estimate_names",
           "diffuse_design", "normal_equations", "solve_lighting", "choose_maps_per_pass",
           "SimulatedKill", "FAIL_AFTER_ENV", "MANIFEST", "LOCK", "KERNELS"]
