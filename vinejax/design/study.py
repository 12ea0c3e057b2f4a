"""Design studies: a TOML file describing one optimisation, and the code that runs it.

A study file (see ``design/*.toml``) has the tables ``[path]`` (:class:`PathSpec`),
``[scenarios]`` (:class:`ScenarioSpec`, the training distribution and its size per
step), ``[objective]`` (:class:`ObjectiveConfig`), ``[optimizer]``
(:class:`OptimizerConfig`) and ``[evaluation]`` (held-out evaluation:
``n_near``, ``n_far``, ``seed``, ``n_val_near``, ``n_val_far``, ``presets`` and
any :class:`EvalConfig` key), plus top-level ``name``, ``description`` and ``seed``.

:func:`run_study` optimises, picks the restart with the lowest hard-argmax error
on a *validation* draw (seed + 1), then evaluates it against the paper presets on
a *held-out* draw (the evaluation seed), and writes into the output folder:

* ``best_path.json`` -- the optimised array (:func:`vinejax.geometry.array_to_dict`;
  key ``mics`` is what ``--mics``-taking commands read);
* ``history.json`` -- per-step loss, objective terms, penalties, beta, lr;
* ``evaluation.json`` / ``evaluation.md`` -- the held-out table vs the presets;
* ``design.png`` -- the path, its SRP maps for two held-out sources, the loss curves;
* ``summary.json`` -- timings, targets reached, settings.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
import tomllib
import types
import typing
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from vinejax import geometry as _geo

from .evaluate import EvalConfig, evaluate, paired_difference
from .objective import ObjectiveConfig, make_objective
from .optimize import (
    DesignParams,
    OptimizerConfig,
    PathSpec,
    init_from_preset,
    optimize,
    params_to_array,
    params_to_mics,
    params_to_path,
    perturbed_inits,
    random_inits,
)
from .scenarios import ScenarioSpec, draw_scenarios

__all__ = [
    "Study",
    "load_study",
    "find_study",
    "builtin_studies",
    "study_from_dict",
    "run_study",
    "reevaluate_study",
    "PAPER_PRESETS",
    "EXTRA_PRESETS",
]

#: The paper's four shapes (geometry presets), always in the comparison.
PAPER_PRESETS = ("linear", "double-linear", "circle", "sinusoid")
#: Extra reference shapes at the design spacing.
EXTRA_PRESETS = ("circle-arc", "semicircle")
#: The paper shape at the design (0.30 m) arc spacing, where the preset differs.
SAME_SPACING = {"circle": "circle-arc"}


@dataclasses.dataclass(frozen=True)
class Study:
    """A parsed study file."""

    name: str
    description: str
    seed: int
    path: PathSpec
    scenarios: ScenarioSpec
    objective: ObjectiveConfig
    optimizer: OptimizerConfig
    evaluation: EvalConfig
    n_eval_near: int
    n_eval_far: int
    eval_seed: int
    n_val_near: int
    n_val_far: int
    presets: tuple[str, ...]
    raw: dict
    select_far_reference: str | None = None


#: The keys of ``[evaluation]`` that are not :class:`EvalConfig` fields, with their types.
_EVAL_EXTRA = {
    "n_near": int,
    "n_far": int,
    "seed": int,
    "n_val_near": int,
    "n_val_far": int,
    "presets": tuple[str, ...],
    "select_far_reference": str,
}
_TOP = {"name": str, "description": str, "seed": int}


def _type_name(hint: Any) -> str:
    """A reader's name for a type annotation (TOML words: integer, number, string, list)."""
    origin = typing.get_origin(hint)
    if origin in (types.UnionType, typing.Union):
        names = [_type_name(a) for a in typing.get_args(hint) if a is not type(None)]
        return " or ".join(names)
    if origin is tuple:
        args = typing.get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_type_name(args[0]).removeprefix('a ').removeprefix('an ')}s"
        inner = ", ".join(_type_name(a).removeprefix("a ").removeprefix("an ") for a in args)
        return f"a list of {len(args)} ({inner})"
    return {int: "an integer", float: "a number", str: "a string", bool: "true or false"}.get(
        hint, getattr(hint, "__name__", str(hint))
    )


def _matches(value: Any, hint: Any) -> bool:
    """Whether a TOML value has the type of a field annotation (ints pass as floats)."""
    if hint is Any:
        return True
    if hint is type(None):
        return value is None
    origin = typing.get_origin(hint)
    if origin in (types.UnionType, typing.Union):
        return any(_matches(value, a) for a in typing.get_args(hint))
    if origin is tuple:
        if not isinstance(value, list | tuple):
            return False
        args = typing.get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis:
            return all(_matches(v, args[0]) for v in value)
        return len(value) == len(args) and all(
            _matches(v, a) for v, a in zip(value, args, strict=True)
        )
    if hint is bool:
        return isinstance(value, bool)
    if isinstance(value, bool):
        return False
    if hint is int:
        return isinstance(value, int)
    if hint is float:
        return isinstance(value, int | float)
    if hint is str:
        return isinstance(value, str)
    return True


def _check_types(table: str, d: Any, hints: dict[str, Any]) -> dict[str, Any]:
    """Check that ``d`` is a table whose known keys have the annotated types.

    Unknown keys are left to the section's ``from_dict`` (which lists the allowed ones).

    Raises:
      ValueError: naming the table, the key, the expected type and the value given.
    """
    where = f"[{table}]" if table else "top level"
    if not isinstance(d, dict):
        raise ValueError(f"{where} must be a table ([{table}] with key = value lines); got {d!r}")
    for key, value in d.items():
        if key in hints and not _matches(value, hints[key]):
            raise ValueError(
                f"{where} {key} must be {_type_name(hints[key])}; got {value!r}"
                + (f" ({type(value).__name__})" if not isinstance(value, str) else "")
            )
    return d


def study_from_dict(d: dict[str, Any]) -> Study:
    """Parse a study table (as loaded from TOML); bad keys or values raise ValueError.

    Every value of a known key is type-checked first (the error names the table and the
    key, e.g. ``[path] n_mics must be an integer; got 'five'``).
    """
    _check_types("", d, _TOP)
    sections = {
        "path": PathSpec,
        "scenarios": ScenarioSpec,
        "objective": ObjectiveConfig,
        "optimizer": OptimizerConfig,
    }
    for table, cls in sections.items():
        if table in d:
            _check_types(table, d[table], typing.get_type_hints(cls))
    if "evaluation" in d:
        _check_types(
            "evaluation", d["evaluation"], {**typing.get_type_hints(EvalConfig), **_EVAL_EXTRA}
        )
    allowed = {
        "name",
        "description",
        "seed",
        "path",
        "scenarios",
        "objective",
        "optimizer",
        "evaluation",
    }
    unknown = sorted(set(d) - allowed)
    if unknown:
        raise ValueError(f"unknown study keys {unknown}; allowed: {sorted(allowed)}")
    if "name" not in d:
        raise ValueError("the study needs a top-level 'name'")
    seed = int(d.get("seed", 0))
    path = PathSpec.from_dict(d.get("path", {}))
    scen = ScenarioSpec.from_dict(d.get("scenarios", {}))
    obj = ObjectiveConfig.from_dict(d.get("objective", {}))
    opt = OptimizerConfig.from_dict(d.get("optimizer", {}))
    ev = dict(d.get("evaluation", {}))
    n_eval_near = int(ev.pop("n_near", 400 if scen.n_near else 0))
    n_eval_far = int(ev.pop("n_far", 200 if scen.n_far else 0))
    eval_seed = int(ev.pop("seed", seed + 1000))
    n_val_near = int(ev.pop("n_val_near", min(n_eval_near, 128)))
    n_val_far = int(ev.pop("n_val_far", min(n_eval_far, 64)))
    presets = tuple(ev.pop("presets", PAPER_PRESETS + EXTRA_PRESETS))
    far_ref = ev.pop("select_far_reference", None)
    if far_ref is not None:
        if far_ref not in _geo.PRESETS:
            raise ValueError(
                f"evaluation.select_far_reference must be a preset name "
                f"({sorted(_geo.PRESETS)}); got {far_ref!r}"
            )
        if not scen.n_far:
            raise ValueError(
                "evaluation.select_far_reference needs far-field scenarios (scenarios.n_far > 0)"
            )
    missing = [p for p in PAPER_PRESETS if p not in presets]
    if missing:
        raise ValueError(f"evaluation.presets must include the paper presets; missing {missing}")
    if eval_seed == seed or eval_seed == seed + 1:
        raise ValueError(
            f"evaluation.seed ({eval_seed}) must differ from the training seed ({seed}) and the "
            f"validation seed ({seed + 1}): the evaluation must be held out"
        )
    if obj.far_limit_weight > 0 and far_ref is None:
        raise ValueError(
            "objective.far_limit_weight > 0 needs evaluation.select_far_reference (the preset "
            "whose far-field error the design must not exceed, e.g. 'circle')"
        )
    if "stages" not in ev and obj.stages is not None:
        ev["stages"] = list(obj.stages)
    evaluation = EvalConfig.from_dict(
        {k: (tuple(v) if isinstance(v, list) else v) for k, v in ev.items()}
    )
    if n_eval_near + n_eval_far == 0:
        raise ValueError("the held-out evaluation set is empty: set evaluation.n_near or n_far")
    if scen.n_near:  # grids that cannot fit are refused now, not after the optimisation
        from vinejax import grids as _grids

        for table, cfg in (("objective", obj), ("evaluation", evaluation)):
            n_points = _grids.cartesian_count(cfg.near_extent, cfg.near_resolution, 2)
            try:
                _grids.check_grid_size(n_points, path.n_mics, search="exhaustive")
            except ValueError as exc:
                raise ValueError(
                    f"[{table}] near_extent = {cfg.near_extent!r}, near_resolution = "
                    f"{cfg.near_resolution!r}: {str(exc).split('; use')[0]}; use a coarser "
                    "near_resolution or a smaller near_extent"
                ) from None
    return Study(
        name=str(d["name"]),
        description=str(d.get("description", "")),
        seed=seed,
        path=path,
        scenarios=scen,
        objective=obj,
        optimizer=opt,
        evaluation=evaluation,
        n_eval_near=n_eval_near,
        n_eval_far=n_eval_far,
        eval_seed=eval_seed,
        n_val_near=n_val_near,
        n_val_far=n_val_far,
        presets=presets,
        raw=d,
        select_far_reference=far_ref,
    )


def load_study(path: str | Path) -> Study:
    """Read and parse a study TOML file.

    Raises:
      ValueError: the file is missing or unreadable, not TOML, or a key or value is bad;
        the message starts with the file name.
    """
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"study file {str(p)!r} does not exist")
    try:
        with p.open("rb") as fh:
            d = tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"study file {str(p)!r} is not valid TOML: {exc}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"cannot read study file {str(p)!r}: {exc}") from None
    try:
        return study_from_dict(d)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"study file {str(p)!r}: {exc}") from None


#: Built-in study files (copies of the repository's ``design/*.toml``, shipped with the
#: package so ``vinejax design`` works after a plain install, from any folder), and
#: ``smoke``, a tiny study for a quick end-to-end check (``--config smoke --steps 2``).
def builtin_studies() -> dict[str, Any]:
    """Name -> path (an ``importlib.resources`` Traversable) of the packaged study files."""
    from importlib.resources import files

    folder = files("vinejax.design") / "studies"
    return {
        f.name.removesuffix(".toml"): f
        for f in sorted(folder.iterdir(), key=lambda f: f.name)
        if f.name.endswith(".toml")
    }


def find_study(config: str | Path) -> Path:
    """The study file a ``--config`` names: an existing file, else a built-in study.

    ``config`` may be a path (``my.toml``), a built-in name (``study1_5mic_near_13db``,
    ``smoke``) or the repository path of a built-in (``design/study1_....toml``), which
    then works outside the checkout too.

    Raises:
      ValueError: no such file and no built-in study of that name (listing them).
    """
    p = Path(config)
    if p.is_file():
        return p
    studies = builtin_studies()
    name = p.name.removesuffix(".toml")
    if name in studies and (p.parent in (Path("."), Path("design")) or str(p) == name):
        with_path = studies[name]
        return Path(str(with_path))
    raise ValueError(
        f"study file {str(config)!r} does not exist; give a TOML file or a built-in study: "
        + ", ".join(studies)
    )


def _feasible(p: DesignParams, ps: PathSpec) -> bool:
    """Whether a parameter set passes the geometry module's constraint checks."""
    p = DesignParams(jnp.asarray(p.v), jnp.asarray(p.heading))
    try:
        base = _geo.vine_array(
            params_to_path(p, ps), ps.mic_s, placement=ps.placement, side=ps.side
        )
        if ps.clearance > 0:
            _geo.check_clearance(base, ps.clearance)
        if ps.bounds is not None:
            _geo.check_workspace(base, ps.bounds[0], ps.bounds[1], margin=0.5 * ps.diameter)
    except ValueError:
        return False
    return True


def _weighted_metric(res, weights: np.ndarray, obj: ObjectiveConfig) -> np.ndarray:
    """``(B,)`` stage-weighted hard-argmax metric: near (m) and far (rad) mean errors."""
    total = np.zeros(len(res.names))
    if res.near_error.shape[-1]:
        total += obj.near_weight * np.einsum("t,bt->b", weights, res.near_error.mean(-1))
    if res.far_error.shape[-1]:
        total += obj.far_weight * np.einsum("t,bt->b", weights, np.deg2rad(res.far_error).mean(-1))
    return total


def _stage_weights(study: Study, stages: list[int]) -> np.ndarray:
    obj_st = list(study.objective.stages or (study.path.n_mics,))
    w_obj = np.asarray(study.objective.stage_weights or [1.0] * len(obj_st), np.float64)
    w = np.array([w_obj[obj_st.index(s)] if s in obj_st else 0.0 for s in stages])
    if w.sum() <= 0:
        w = np.array([1.0 if s == study.path.n_mics else 0.0 for s in stages])
    return w / w.sum()


def _ordered(arr: _geo.VineArray) -> np.ndarray:
    """Centred positions in deployment order (what evaluate's stage masks assume)."""
    pos = np.asarray(arr.positions(), np.float64)[arr.deploy_order()]
    return pos - pos.mean(axis=0)


def preset_positions(name: str, ps: PathSpec) -> np.ndarray:
    """:func:`_ordered` of preset ``name`` at the design's microphone count, spacing and
    placement (raises ValueError if the preset cannot be built that way)."""
    return _ordered(_geo.preset(name, n_mics=ps.n_mics, spacing=ps.spacing, placement=ps.placement))


def _saved_positions(d: dict[str, Any]) -> np.ndarray:
    """:func:`_ordered` of an array as ``best_path.json`` stores it (positions to 1 um).

    The held-out table is computed from these numbers, not from the in-memory array,
    so that ``--reevaluate`` (and anyone who evaluates the committed file) gets the
    same table: a micrometre can flip a scenario whose map has two near-equal peaks.
    """
    pos = np.asarray(d["mics"], np.float64)[np.asarray(d["deploy_order"], int)]
    return pos - pos.mean(axis=0)


def run_study(
    study: Study,
    out_dir: str | Path | None,
    *,
    progress: bool = True,
    steps: int | None = None,
    log=print,
) -> dict[str, Any]:
    """Run a study end to end (see the module docstring); returns the summary dict."""
    t_start = time.perf_counter()
    ps, spec = study.path, study.scenarios
    opt_cfg = (
        study.optimizer if steps is None else dataclasses.replace(study.optimizer, steps=steps)
    )
    m = ps.n_mics
    # --- the held-out comparison's paper presets must exist for this design space: a
    # preset that cannot be built would otherwise fail after the whole optimisation
    for name in study.presets:
        if name not in PAPER_PRESETS:
            continue  # extra presets that do not fit are skipped (and said) at the end
        try:
            preset_positions(name, ps)
        except ValueError as exc:
            raise ValueError(
                f"evaluation preset {name!r} cannot be built with {ps.n_mics} mics at "
                f"{ps.spacing} m ({exc}); the held-out comparison needs every paper preset"
            ) from None
    # --- starts (infeasible presets raise here, before any heavy work)
    inits, labels = [], []
    presets0 = {}
    for name in opt_cfg.init:
        presets0[name] = init_from_preset(name, ps)
        inits.append(presets0[name])
        labels.append(name)
    pkey = jax.random.PRNGKey(opt_cfg.seed + 7919)
    for j, name in enumerate(opt_cfg.init):
        inits += perturbed_inits(
            jax.random.fold_in(pkey, j),
            presets0[name],
            ps,
            opt_cfg.n_perturbed,
            opt_cfg.perturb_scale,
        )
        labels += [f"{name}~{i}" for i in range(opt_cfg.n_perturbed)]
    inits += random_inits(jax.random.PRNGKey(opt_cfg.seed), ps, opt_cfg.n_random)
    labels += [f"random{i}" for i in range(opt_cfg.n_random)]
    # --- objective on the training draw (common random numbers, optionally per epoch)
    train = draw_scenarios(spec, m, study.seed)
    far_ref_mics = None
    if study.objective.far_limit_weight > 0:
        far_ref_mics = preset_positions(study.select_far_reference, ps)
    obj = make_objective(train, spec, study.objective, far_reference=far_ref_mics)
    log(
        f"[{study.name}] optimising {len(inits)} starts x {opt_cfg.steps} steps, "
        f"{spec.n_near} near + {spec.n_far} far scenarios/step"
        + (f" (fresh every {opt_cfg.resample_every} steps)" if opt_cfg.resample_every else "")
        + f", {obj.config.bins().size} bins, stages {[int(x) for x in obj.masks.sum(1)]}"
        + " (the first step compiles)"
    )
    every = max(1, opt_cfg.steps // 10)

    def _lines(i: int, rec: dict) -> None:  # without a progress bar: a line every 10 %
        if (i + 1) % every == 0 or i + 1 == opt_cfg.steps:
            log(
                f"[{study.name}] step {i + 1}/{opt_cfg.steps}, best loss "
                f"{min(rec['loss']):.4f}, {rec['time_s']:.0f} s"
            )

    res = optimize(
        obj,
        ps,
        inits,
        labels,
        opt_cfg,
        progress=progress,
        callback=None if progress else _lines,
        scenario_fn=lambda e: draw_scenarios(spec, m, study.seed, epoch=e),
    )
    t_opt = time.perf_counter() - t_start
    # --- select the restart by hard-argmax error on a validation draw
    val_spec = dataclasses.replace(
        spec,
        n_near=study.n_val_near if spec.n_near else 0,
        n_far=study.n_val_far if spec.n_far else 0,
    )
    val = draw_scenarios(val_spec, m, study.seed + 1)
    # candidates: the unmodified preset starts and every restart's best / last iterate
    cand = {f"{name}/start": p for name, p in presets0.items() if _feasible(p, ps)}
    for r, lab in enumerate(labels):
        for kind, params in (("best", res.best), ("final", res.final)):
            p = DesignParams(params.v[r], params.heading[r])
            if kind == "best" and np.array_equal(res.best.v[r], res.final.v[r]):
                continue  # same iterate as "final" (e.g. resampled scenarios)
            if not _feasible(p, ps):
                continue  # infeasible iterate (self-intersection or workspace)
            cand[f"{lab}/{kind}"] = p
    if not cand:
        raise ValueError(
            "no restart satisfies the constraints (self-intersection or workspace) at the end: "
            "raise clearance_weight/workspace_weight, loosen the constraints or add starts"
        )
    names = list(cand)
    log(
        f"[{study.name}] optimisation done ({t_opt:.0f} s, {res.steps_run} steps); validating "
        f"{len(names)} candidates on {val_spec.n_near} near + {val_spec.n_far} far scenarios"
    )
    val_geos = {n: np.asarray(params_to_mics(cand[n], ps)) for n in names}
    far_ref = study.select_far_reference
    if far_ref is not None:
        val_geos[f"ref:{far_ref}"] = preset_positions(far_ref, ps)
    val_res = evaluate(val_geos, val, val_spec, study.evaluation)
    w_val = _stage_weights(study, val_res.stages)
    metric = _weighted_metric(val_res, w_val, study.objective)[: len(names)]
    ok = np.ones(len(names), bool)
    far_limit = None
    fallback = False
    if far_ref is not None:  # multi-objective: the far field must be no worse than the reference
        far_full = val_res.far_error[:, -1].mean(-1)
        far_limit = float(far_full[-1])
        ok = far_full[: len(names)] <= far_limit
    allowed = ok
    if not np.any(ok):
        fallback = True
        excess = far_full[: len(names)] / far_limit - 1.0
        # none reaches the reference: keep the candidates within 5 % of the smallest excess
        allowed = excess <= excess.min() + 0.05
        log(
            f"[{study.name}] no candidate's validation far-field error is within "
            f"{far_ref}'s ({far_limit:.3f} deg); choosing among those closest to it "
            f"(excess <= {100 * (excess.min() + 0.05):.1f} %)"
        )
    masked = np.where(allowed, metric, np.inf)
    pick = names[int(np.argmin(masked))]
    selection = {
        "validation_seed": study.seed + 1,
        "n_near": val_spec.n_near,
        "n_far": val_spec.n_far,
        "far_reference": far_ref,
        "far_limit_deg": far_limit,
        "far_fallback": fallback,
        "candidates": {
            n: {
                "metric": float(metric[i]),
                "feasible_far": bool(ok[i]),
                **(
                    {"far_full_deg": float(val_res.far_error[i, -1].mean())}
                    if val_res.far_error.shape[-1]
                    else {}
                ),
                **(
                    {"near_full": float(val_res.near_error[i, -1].mean())}
                    if val_res.near_error.shape[-1]
                    else {}
                ),
            }
            for i, n in enumerate(names)
        },
    }
    best = cand[pick]
    array = params_to_array(best, ps, name=f"optimized-{study.name}")
    checks = _geo.check_constraints(
        array,
        kappa_max=ps.kappa_max * (1 + 1e-5),
        clearance=ps.clearance if ps.clearance > 0 else None,
        bounds=None,
    )
    if ps.bounds is not None:  # the workspace is in the base frame (not centred)
        base = _geo.vine_array(
            params_to_path(DesignParams(jnp.asarray(best.v), jnp.asarray(best.heading)), ps),
            ps.mic_s,
            placement=ps.placement,
            side=ps.side,
        )
        _geo.check_workspace(base, ps.bounds[0], ps.bounds[1], margin=0.5 * ps.diameter)
    log(
        f"[{study.name}] picked {pick} (validation metric {masked.min():.4f}); "
        f"optimisation {t_opt:.1f} s, {res.steps_run} steps"
    )
    if out_dir is not None:  # the optimised path is kept even if the evaluation fails
        _write_path(Path(out_dir), study, array, res, pick)
        log(f"[{study.name}] wrote {Path(out_dir) / 'best_path.json'} and history.json")
    # --- held-out evaluation against the presets
    log(
        f"[{study.name}] held-out evaluation: optimized + {len(study.presets)} presets on "
        f"{study.n_eval_near} near + {study.n_eval_far} far scenarios"
    )
    saved = _saved_positions(_geo.array_to_dict(array))
    ev, held, ev_spec, skipped, t_eval = _held_out(study, saved, log)
    w_ev = _stage_weights(study, ev.stages)
    summary = _summarize(
        study, ev, w_ev, res, pick, checks, t_opt, t_eval, time.perf_counter() - t_start
    )
    summary["skipped_presets"] = skipped
    summary["selection"] = selection
    if out_dir is not None:
        _write_outputs(Path(out_dir), study, array, res, ev, summary, held, ev_spec)
        summary["total_s_with_outputs"] = time.perf_counter() - t_start
        (Path(out_dir) / "summary.json").write_text(json.dumps(_jsonable(summary), indent=2))
    return summary


def reevaluate_study(study: Study, out_dir: str | Path, *, log=print) -> dict[str, Any]:
    """Redo only the held-out evaluation of a study's committed result.

    Reads ``out_dir/best_path.json`` (written by :func:`run_study`), evaluates it and
    the presets on the held-out draw with the current code, and rewrites
    ``evaluation.json`` / ``evaluation.md``; in ``summary.json`` the held-out keys
    (``stage_weights``, ``per_geometry``, ``targets``, ``paired``, ``held_out``,
    ``evaluation_s``, ``skipped_presets``) are replaced, ``reevaluated`` is set and the optimisation
    record is kept. Use it after a change to the evaluator, or to add statistics to
    an existing result without re-running the optimisation.

    Raises:
      ValueError: if the folder lacks ``best_path.json`` / ``summary.json`` or they
        belong to another study.
    """
    out = Path(out_dir)
    files = {n: out / f"{n}.json" for n in ("best_path", "summary")}
    for f in files.values():
        if not f.is_file():
            raise ValueError(
                f"{f} not found: --reevaluate needs the results of a previous "
                f"'vinejax design' run of {study.name!r} in {out}"
            )
    saved = json.loads(files["best_path"].read_text())
    old = json.loads(files["summary"].read_text())
    for label, name in (("best_path.json", saved.get("study")), ("summary.json", old.get("study"))):
        if name != study.name:
            raise ValueError(f"{out / label} belongs to study {name!r}, not {study.name!r}")
    n_saved = len(saved.get("mics", []))
    if n_saved != study.path.n_mics or "deploy_order" not in saved:
        raise ValueError(
            f"{files['best_path']} holds {n_saved} microphones (and needs 'deploy_order'); "
            f"the study has {study.path.n_mics}"
        )
    ev, _, _, skipped, t_eval = _held_out(study, _saved_positions(saved), log)
    w = _stage_weights(study, ev.stages)
    summary = dict(old)
    summary.update(_evaluation_summary(study, ev, w))
    summary["evaluation_s"] = t_eval
    summary["skipped_presets"] = skipped
    summary["reevaluated"] = True  # the held-out keys are newer than the optimisation record
    _write_evaluation(out, study, ev, summary)
    (out / "summary.json").write_text(json.dumps(_jsonable(summary), indent=2))
    log(f"[{study.name}] re-evaluated {out} ({t_eval:.1f} s)")
    return summary


def _held_out(study: Study, optimized: np.ndarray, log):
    """Hard-argmax evaluation of ``optimized`` ``(M, D)`` and the presets on the held-out draw."""
    ps = study.path
    m = ps.n_mics
    ev_spec = dataclasses.replace(study.scenarios, n_near=study.n_eval_near, n_far=study.n_eval_far)
    held = draw_scenarios(ev_spec, m, study.eval_seed)
    geos = {"optimized": np.asarray(optimized)}
    skipped = {}
    for name in study.presets:
        try:
            geos[name] = preset_positions(name, ps)
        except ValueError as exc:  # e.g. 7 mics at 0.30 m do not fit on the 0.33 m circle
            if name in PAPER_PRESETS:
                raise
            skipped[name] = str(exc)
            log(f"[{study.name}] preset {name!r} skipped: {exc}")
    t0 = time.perf_counter()
    ev = evaluate(geos, held, ev_spec, study.evaluation)
    return ev, held, ev_spec, skipped, time.perf_counter() - t0


def _summarize(study, ev, w, res, pick, checks, t_opt, t_eval, t_total) -> dict[str, Any]:
    return {
        "study": study.name,
        "description": study.description,
        "picked_start": pick,
        "steps_run": res.steps_run,
        "stopped_early": res.stopped_early,
        "optimization_s": t_opt,
        "evaluation_s": t_eval,
        "total_s": t_total,
        "constraints": checks,
        **_evaluation_summary(study, ev, w),
        "machine": {"devices": [str(d) for d in jax.devices()]},
    }


def _paired(study, ev, w) -> dict[str, dict[str, dict[str, float]]]:
    """Paired held-out differences ``preset - optimized`` per scenario (> 0: optimized better)."""
    full = study.path.n_mics
    series = {}
    for field, err in (("near", ev.near_error), ("far", ev.far_error)):
        if not err.shape[-1]:
            continue
        unit = "" if field == "near" else "_deg"
        if full in ev.stages:
            series[f"{field}_full{unit}"] = err[:, ev.stages.index(full)]
        series[f"{field}_weighted{unit}"] = np.tensordot(w, err, axes=([0], [1]))
    opt = ev.names.index("optimized")
    return {
        g: {k: paired_difference(v[b], v[opt]) for k, v in series.items()}
        for b, g in enumerate(ev.names)
        if b != opt
    }


def _evaluation_summary(study, ev, w) -> dict[str, Any]:
    """The held-out part of the summary: per-geometry errors, targets, paired differences."""
    full = study.path.n_mics
    rows = {(r["geometry"], r["n_mics"]): r for r in ev.table}
    geos = ev.names

    def weighted(g, key):
        vals = [rows[(g, s)].get(key, math.nan) for s in ev.stages]
        return float(np.dot(w, vals))

    per = {}
    for g in geos:
        d = {}
        if ev.near_error.shape[-1]:
            d["near_mean_full"] = rows[(g, full)]["near_mean"] if (g, full) in rows else math.nan
            d["near_mean_weighted"] = weighted(g, "near_mean")
        if ev.far_error.shape[-1]:
            d["far_mean_full_deg"] = rows[(g, full)]["far_mean"] if (g, full) in rows else math.nan
            d["far_mean_weighted_deg"] = weighted(g, "far_mean")
        # the study's own criterion: objective-weighted hard errors (m + rad)
        d["metric_weighted"] = study.objective.near_weight * d.get(
            "near_mean_weighted", 0.0
        ) + study.objective.far_weight * math.radians(d.get("far_mean_weighted_deg", 0.0))
        per[g] = d
    targets: dict[str, Any] = {}
    presets = [g for g in geos if g != "optimized"]
    # "same microphone count and spacing": the paper's circle at the design spacing is
    # 'circle-arc'; the 'circle' preset spreads the mics uniformly (larger aperture) and
    # is reported separately.
    same = [SAME_SPACING.get(g, g) if SAME_SPACING.get(g, g) in geos else g for g in PAPER_PRESETS]
    same = [g for g in same if g in geos]
    groups = {
        "paper_presets_same_spacing": same,
        "paper_presets": [g for g in PAPER_PRESETS if g in geos],
        "all_presets": presets,
    }
    for key in (
        "metric_weighted",
        "near_mean_weighted",
        "near_mean_full",
        "far_mean_weighted_deg",
        "far_mean_full_deg",
    ):
        if key not in per["optimized"]:
            continue
        o = per["optimized"][key]
        for gname, members in groups.items():
            best_p = min(members, key=lambda g: per[g][key])
            targets[f"{key}:beats_all_{gname}"] = bool(all(o < per[g][key] for g in members))
            targets[f"{key}:reduction_vs_best_of_{gname}"] = float(1 - o / per[best_p][key])
            targets[f"{key}:best_of_{gname}"] = best_p
    for circ in ("circle", "circle-arc"):
        if "far_mean_full_deg" in per["optimized"] and circ in per:
            targets[f"far_mean_full_deg:no_worse_than_{circ}"] = bool(
                per["optimized"]["far_mean_full_deg"] <= per[circ]["far_mean_full_deg"]
            )
    return {
        "stage_weights": dict(zip([int(s) for s in ev.stages], w.tolist(), strict=True)),
        "per_geometry": per,
        "targets": targets,
        "paired": _paired(study, ev, w),
        "held_out": {
            "seed": study.eval_seed,
            "n_near": study.n_eval_near,
            "n_far": study.n_eval_far,
        },
    }


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def evaluation_markdown(ev, summary: dict[str, Any]) -> str:
    """The held-out evaluation table as Markdown."""
    has_near = ev.near_error.shape[-1] > 0
    has_far = ev.far_error.shape[-1] > 0
    head = ["geometry", "mics"]
    if has_near:
        head += ["near mean (m)", "near median (m)", "near RMSE (m)", "near outliers"]
    if has_far:
        head += ["far mean (deg)", "far median (deg)", "far RMSE (deg)", "far outliers"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in ev.table:
        cells = [r["geometry"], str(r["n_mics"])]
        if has_near:
            cells += [
                f"{r['near_mean']:.3f}",
                f"{r['near_median']:.3f}",
                f"{r['near_rmse']:.3f}",
                f"{100 * r['near_outlier_rate']:.1f}%",
            ]
        if has_far:
            cells += [
                f"{r['far_mean']:.2f}",
                f"{r['far_median']:.2f}",
                f"{r['far_rmse']:.2f}",
                f"{100 * r['far_outlier_rate']:.1f}%",
            ]
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("Stage-weighted (weights " + json.dumps(summary["stage_weights"]) + "):")
    lines.append("")
    lines.append("| geometry | " + " | ".join(next(iter(summary["per_geometry"].values()))) + " |")
    lines.append("|---|" + "---|" * len(next(iter(summary["per_geometry"].values()))))
    for g, d in summary["per_geometry"].items():
        lines.append(f"| {g} | " + " | ".join(f"{v:.4g}" for v in d.values()) + " |")
    paired = summary.get("paired") or {}
    if paired:
        keys = list(next(iter(paired.values())))
        lines.append("")
        lines.append(
            "Paired held-out differences, preset minus optimized on the same scenarios "
            "(> 0: the optimized path is better): mean +- standard error "
            "[bootstrap P(no gain)]:"
        )
        lines.append("")
        lines.append("| preset | " + " | ".join(keys) + " |")
        lines.append("|---|" + "---|" * len(keys))
        for g, d in paired.items():
            cells = [
                f"{d[k]['mean']:+.4g} +- {d[k]['se']:.2g} [{d[k]['p_no_gain']:.3f}]" for k in keys
            ]
            lines.append(f"| {g} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("Targets: " + json.dumps(_jsonable(summary["targets"])))
    return "\n".join(lines) + "\n"


def _write_path(out: Path, study, array, res, pick: str) -> None:
    """``best_path.json`` and ``history.json`` (the optimisation's result)."""
    out.mkdir(parents=True, exist_ok=True)
    d = _geo.array_to_dict(
        array,
        study=study.name,
        kappa_max=study.path.kappa_max,
        picked_start=pick,
        note="microphone centroid at the origin, +x = growth direction of the paper presets",
    )
    (out / "best_path.json").write_text(json.dumps(d, indent=2))
    hist = dict(res.history)
    hist["labels"] = res.labels
    (out / "history.json").write_text(json.dumps(_jsonable(hist)))


def _write_outputs(out, study, array, res, ev, summary, held, ev_spec) -> None:
    _write_path(out, study, array, res, summary["picked_start"])
    _write_evaluation(out, study, ev, summary)
    try:
        _figure(out / "design.png", study, array, res, held, ev_spec)
    except Exception as exc:  # a plotting failure must not lose the results
        (out / "design_png_error.txt").write_text(f"{type(exc).__name__}: {exc}\n")


def _write_evaluation(out: Path, study, ev, summary) -> None:
    (out / "evaluation.json").write_text(
        json.dumps(_jsonable({"table": ev.table, "summary": summary}), indent=2)
    )
    (out / "evaluation.md").write_text(
        f"# {study.name}: held-out evaluation (seed {study.eval_seed})\n\n{study.description}\n\n"
        + evaluation_markdown(ev, summary)
    )


def _figure(path, study, array, res, held, ev_spec) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from vinejax import simulate, srp

    cfg = study.evaluation
    mics = np.asarray(array.positions(), np.float64)
    fig, axes = plt.subplots(1, 4, figsize=(18, 4.5))
    ax = axes[0]
    _, line = _geo.centerline(array.paths[0], 200)
    line = np.asarray(line)
    ax.plot(line[:, 0], line[:, 1], "-", color="0.6", lw=6, alpha=0.5, label="vine body")
    ax.plot(mics[:, 0], mics[:, 1], "o", color="C3", label="microphones")
    for i, p in enumerate(mics):
        ax.annotate(str(i + 1), p, textcoords="offset points", xytext=(4, 4))
    ax.set_aspect("equal")
    ax.set_title("optimised path (base at the tail end)")
    ax.legend(loc="best", fontsize=8)
    maps_done = 0
    panels = [("near", mics.shape[0]), ("far", mics.shape[0]), ("near", 3)]
    for field, n_use in panels:
        n = held.n_near if field == "near" else held.n_far
        if n == 0 or maps_done >= 2:
            continue
        i = 0
        src = held.near_source[i] if field == "near" else held.far_direction[i]
        key = held.near_keys[i] if field == "near" else held.far_keys[i]
        snr = held.near_snr[i] if field == "near" else held.far_snr[i]
        frames = simulate.simulate_frames(
            key,
            jnp.asarray(mics, jnp.float32),
            src,
            cfg.fs,
            1,
            cfg.frame_len,
            snr_db=snr,
            field=field,
            noise=ev_spec.noise,
            diffuse_dim=ev_spec.diffuse_dim,
            noise_sources=held.noise_sources if held.noise_sources.shape[0] else None,
            reference=jnp.zeros(2),
        )
        grid = cfg.near_grid() if field == "near" else cfg.far_grid()
        band = "auto" if cfg.band == "auto" else cfg.band
        loc = srp.make_localizer(
            mics[:n_use],
            grid,
            cfg.fs,
            frame_len=cfg.frame_len,
            field=field,
            band=band,
            return_map=True,
        )
        est = loc(frames[:, :n_use])
        m = np.asarray(est.map[0])
        ax = axes[1 + maps_done]
        if field == "near":
            nx = len(np.unique(grid[:, 0]))
            ny = len(np.unique(grid[:, 1]))
            img = m.reshape(nx, ny).T
            ax.imshow(
                img,
                origin="lower",
                extent=[grid[:, 0].min(), grid[:, 0].max(), grid[:, 1].min(), grid[:, 1].max()],
            )
            ax.plot(mics[:n_use, 0], mics[:n_use, 1], "wo", ms=4)
            s = np.asarray(src)
            e = np.asarray(est.estimate[0])
            ax.plot(*s, "r+", ms=14, mew=2, label="source")
            ax.plot(*e, "wx", ms=10, mew=2, label="estimate")
            ax.set_title(f"near-field SRP map, {n_use} mics, {float(snr):.1f} dB")
        else:
            az = np.rad2deg(np.arctan2(grid[:, 1], grid[:, 0]))
            o = np.argsort(az)
            ax.plot(az[o], m[o])
            ax.axvline(np.rad2deg(np.arctan2(src[1], src[0])), color="r", label="source")
            ax.set_xlabel("azimuth (deg)")
            ax.set_title(f"far-field SRP map, {float(snr):.1f} dB")
        ax.legend(loc="best", fontsize=8)
        maps_done += 1
    ax = axes[3]
    loss = np.asarray(res.history["objective"])
    for r, lab in enumerate(res.labels):
        ax.plot(loss[:, r], label=lab)
    ax.set_xlabel("step")
    ax.set_ylabel("soft objective")
    ax.set_yscale("log")
    ax.set_title("loss history (beta annealed)")
    ax.legend(fontsize=7)
    fig.suptitle(f"{study.name}: {study.description}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
