"""Differentiable array design: optimise vine paths for expected localization error.

* :mod:`~vinejax.design.scenarios` -- scenario distributions and fixed draws
  (common random numbers).
* :mod:`~vinejax.design.objective` -- end-to-end soft-argmax expected error
  (band-limited synthesis -> SRP-PHAT pair maps -> Gibbs weights), eversion-stage
  weighted.
* :mod:`~vinejax.design.crb` -- Fisher information / Cramer-Rao bounds (closed
  forms and autodiff Slepian-Bangs).
* :mod:`~vinejax.design.optimize` -- path parameterisation, constraints, vmapped
  multi-start optax optimisation.
* :mod:`~vinejax.design.batch` -- the arrays work of batch evaluation: inputs and
  the per-frame evaluator of many geometries, built on :mod:`vinejax.srp`.
* :mod:`~vinejax.design.sharded` -- the same evaluation sharded over a device mesh.
* :mod:`~vinejax.design.evaluate` -- batch hard-argmax evaluation of many
  geometries with the core localizer: tables, paired statistics.
* :mod:`~vinejax.design.study` -- TOML studies (``vinejax design``).
"""

from .crb import crb_far, crb_near, fim_autodiff, fim_far, fim_near, make_crb_objective
from .evaluate import (
    EvalConfig,
    EvalResult,
    as_mics_batch,
    evaluate,
    evaluate_arrays,
    make_frame_localizer,
    paired_difference,
    simulate_scenario_frames,
    summarize_errors,
)
from .objective import (
    FORMS,
    Objective,
    ObjectiveConfig,
    far_auto_weights,
    make_objective,
    pair_maps,
    room_images,
    room_transfer,
    soft_errors,
    stage_maps,
    stage_setup,
    synthesize_band,
)
from .optimize import (
    DesignParams,
    OptimizerConfig,
    OptResult,
    PathSpec,
    init_from_preset,
    optimize,
    params_to_array,
    params_to_mics,
    params_to_path,
    penalties,
    perturbed_inits,
    random_inits,
    stack_params,
)
from .scenarios import ScenarioSet, ScenarioSpec, draw_scenarios
from .study import Study, load_study, reevaluate_study, run_study, study_from_dict

__all__ = [
    "ScenarioSpec",
    "ScenarioSet",
    "draw_scenarios",
    "FORMS",
    "ObjectiveConfig",
    "Objective",
    "make_objective",
    "pair_maps",
    "stage_maps",
    "far_auto_weights",
    "room_images",
    "room_transfer",
    "soft_errors",
    "stage_setup",
    "synthesize_band",
    "fim_near",
    "fim_far",
    "fim_autodiff",
    "crb_near",
    "crb_far",
    "make_crb_objective",
    "PathSpec",
    "DesignParams",
    "OptimizerConfig",
    "OptResult",
    "params_to_path",
    "params_to_mics",
    "params_to_array",
    "penalties",
    "init_from_preset",
    "random_inits",
    "perturbed_inits",
    "stack_params",
    "optimize",
    "EvalConfig",
    "EvalResult",
    "as_mics_batch",
    "evaluate",
    "evaluate_arrays",
    "make_frame_localizer",
    "simulate_scenario_frames",
    "summarize_errors",
    "paired_difference",
    "Study",
    "load_study",
    "study_from_dict",
    "run_study",
    "reevaluate_study",
]
