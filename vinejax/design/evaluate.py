"""Batch evaluation of many array geometries with the real (hard-argmax) localizer.

``evaluate(geometries, scenarios, spec)`` simulates every scenario for every
geometry with the shared simulator (:func:`vinejax.simulate.simulate_spectra`,
true microphones = nominal + position error, diffuse / directional noise), turns
the spectra into frames and localizes them with exactly the core's fast path
(:func:`vinejax.srp.make_localizer`'s real-time path: GCC-PHAT evaluated only at
the lags of the TDOA window by a band-DFT matmul, per-geometry value + slope lag
table built from the traced positions, linear lag interpolation, grid argmax,
optional quadratic refinement), for every eversion stage (a stage keeps the
pairs of its deployed microphones). The lag window is padded to the largest of
the batch (:func:`lag_window`), so one compiled function serves every geometry.

The arrays work is :mod:`vinejax.design.batch` (one pure jitted function of
arrays, :func:`vinejax.design.batch.evaluate_arrays`), sharded over a mesh by
:mod:`vinejax.design.sharded`; this module adds the tables and statistics.

Frames of reference: each geometry is translated so its microphone centroid is
at the origin (the scenarios' frame, see :mod:`vinejax.design.scenarios`); the
near-field grid is fixed there (default: the paper's 3 m x 3 m at 5 cm, 3600
points), also for partial arrays during eversion.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

from .batch import (
    EvalConfig,
    FieldInputs,
    as_mics_batch,
    band_range,
    evaluate_arrays,
    evaluate_arrays_with,
    field_inputs,
    lag_window,
    make_frame_localizer,
    simulate_scenario_frames,
)
from .objective import stage_setup
from .scenarios import ScenarioSet, ScenarioSpec

__all__ = [
    "EvalConfig",
    "EvalResult",
    "as_mics_batch",
    "evaluate",
    "evaluate_arrays",
    "field_inputs",
    "FieldInputs",
    "lag_window",
    "band_range",
    "summarize_errors",
    "paired_difference",
    "simulate_scenario_frames",
    "make_frame_localizer",
]


class EvalResult(NamedTuple):
    """Errors of :func:`evaluate` (numpy).

    Attributes:
      names: B geometry labels.
      stages: T microphone counts.
      near_error: ``(B, T, Sn)`` position errors (m).
      far_error: ``(B, T, Sf)`` azimuth errors (degrees).
      near_estimate: ``(B, T, Sn, 2)`` estimates (m). far_estimate: ``(B, T, Sf, 2)`` unit vectors.
      table: list of dict rows (one per geometry and stage) with summary statistics.
    """

    names: list[str]
    stages: list[int]
    near_error: np.ndarray
    far_error: np.ndarray
    near_estimate: np.ndarray
    far_estimate: np.ndarray
    table: list[dict[str, Any]]


def summarize_errors(errors: np.ndarray, outlier: float) -> dict[str, float]:
    """mean, median, RMSE, p90 and outlier rate of a 1-D error array."""
    e = np.asarray(errors, dtype=np.float64).ravel()
    if e.size == 0:
        return {
            "n": 0,
            "mean": math.nan,
            "median": math.nan,
            "rmse": math.nan,
            "p90": math.nan,
            "outlier_rate": math.nan,
        }
    return {
        "n": int(e.size),
        "mean": float(e.mean()),
        "median": float(np.median(e)),
        "rmse": float(np.sqrt(np.mean(e * e))),
        "p90": float(np.quantile(e, 0.9)),
        "outlier_rate": float(np.mean(e > outlier)),
    }


def paired_difference(
    reference: np.ndarray, candidate: np.ndarray, *, n_boot: int = 2000, seed: int = 0
) -> dict[str, float]:
    """How much lower ``candidate``'s errors are than ``reference``'s on the same scenarios.

    Both arrays hold one error per scenario (``(S,)``, same order: the paired design
    of a held-out comparison, which cancels the scenario-to-scenario spread).

    Args:
      reference, candidate: ``(S,)`` errors (any unit) on the same scenarios.
      n_boot: bootstrap resamples of the scenarios for ``p_no_gain``.
      seed: bootstrap seed (the result is deterministic).

    Returns:
      ``n``; ``mean``: mean of ``reference - candidate`` (> 0: the candidate is better);
      ``se``: its standard error (sample std / sqrt(n)); ``p_no_gain``: the bootstrap
      fraction of resampled means <= 0 (one-sided; small = a reliable gain).
    """
    a = np.asarray(reference, dtype=np.float64).ravel()
    b = np.asarray(candidate, dtype=np.float64).ravel()
    if a.shape != b.shape:
        raise ValueError(
            f"reference and candidate need one error per shared scenario; got {a.size} and {b.size}"
        )
    if a.size < 2:
        raise ValueError(f"a paired difference needs at least 2 scenarios; got {a.size}")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise ValueError("errors contain NaN/inf: evaluate valid scenarios only")
    if int(n_boot) != n_boot or n_boot < 1:
        raise ValueError(f"n_boot must be a positive integer; got {n_boot!r}")
    d = a - b
    rng = np.random.default_rng(seed)
    boot = d[rng.integers(0, d.size, size=(int(n_boot), d.size))].mean(axis=1)
    return {
        "n": int(d.size),
        "mean": float(d.mean()),
        "se": float(d.std(ddof=1) / math.sqrt(d.size)),
        "p_no_gain": float(np.mean(boot <= 0.0)),
    }


def evaluate(
    geometries: Any,
    scenarios: ScenarioSet,
    spec: ScenarioSpec,
    config: EvalConfig | None = None,
    *,
    stage_order: Sequence[int] | None = None,
    compiler_options: dict[str, Any] | None = None,
    mesh: Any = None,
    block: int | None = None,
) -> EvalResult:
    """Hard-argmax localization errors of many geometries on one scenario set.

    The same call runs on one device, on N local devices or on the devices of
    several hosts (``mesh``), with identical results.

    Args:
      geometries: see :func:`as_mics_batch` (``(B, M, 2)``, VineArrays, dict of them).
      scenarios: a :class:`ScenarioSet` drawn for M microphones.
      spec: the :class:`ScenarioSpec` it was drawn from (noise model, mic error).
      config: :class:`EvalConfig` (default: core localizer, paper grid, full array).
      stage_order: deployment order of the microphones (default ``0..M-1``).
      compiler_options: XLA options for compiling the evaluation (``jax.jit``'s
        ``compiler_options``), e.g. ``{"xla_backend_optimization_level": 0}``
        compiles ~2x faster, which pays off for tiny problems (tests, smoke runs)
        where compilation dominates; None (default) = :func:`evaluate_arrays` as is.
      mesh: a :class:`jax.sharding.Mesh` from :func:`vinejax.distributed.make_mesh`:
        geometries are split over its ``"geometries"`` axis and scenarios over
        its ``"scenarios"`` axis (:func:`vinejax.design.sharded.evaluate_arrays`);
        None (default): one device.
      block: with ``mesh``, geometries per sharded call (device memory bound;
        default all).

    Returns:
      :class:`EvalResult` with per-scenario errors and a summary table
      (near errors in m, far errors in degrees).
    """
    config = EvalConfig() if config is None else config
    if not isinstance(scenarios, ScenarioSet):
        raise ValueError(f"scenarios must be a ScenarioSet; got {type(scenarios).__name__}")
    if scenarios.n_near + scenarios.n_far == 0:
        raise ValueError("scenarios is empty: draw at least one near- or far-field scenario")
    if block is not None and mesh is None:
        raise ValueError("block (geometries per sharded call) needs a mesh; pass mesh= too")
    batch, names = as_mics_batch(geometries)
    n_mics = batch.shape[1]
    if scenarios.n_mics != n_mics:
        raise ValueError(
            f"scenarios were drawn for {scenarios.n_mics} microphones but the geometries have "
            f"{n_mics}: draw_scenarios(spec, n_mics={n_mics}, ...)"
        )
    masks, _ = stage_setup(n_mics, config.stages, None, stage_order)
    stages = [int(s) for s in masks.sum(axis=1)]
    options = None if compiler_options is None else tuple(sorted(compiler_options.items()))
    out = {}
    for field in ("near", "far"):
        prepared = field_inputs(batch, masks, scenarios, spec, config, field)
        if prepared is None:
            out[field] = (
                np.zeros((len(names), len(stages), 0, 2)),
                np.zeros((len(names), len(stages), 0)),
            )
            continue
        inputs, static = prepared
        if mesh is not None:
            from .sharded import evaluate_arrays as sharded_evaluate_arrays

            est, e = sharded_evaluate_arrays(
                mesh, *inputs, block=block, compiler_options=compiler_options, **static
            )
        else:
            run = evaluate_arrays if options is None else evaluate_arrays_with(options)
            est, e = run(*(jnp.asarray(a) for a in inputs[:4]), *inputs[4:], **static)
        out[field] = (np.asarray(est), np.asarray(e))
    near_est, near_err = out["near"]
    far_est, far_err = out["far"]
    far_deg = np.rad2deg(far_err)
    table = []
    for b, name in enumerate(names):
        for t, st in enumerate(stages):
            row: dict[str, Any] = {"geometry": name, "n_mics": st}
            if scenarios.n_near:
                for k, v in summarize_errors(near_err[b, t], config.near_outlier).items():
                    row[f"near_{k}"] = v
            if scenarios.n_far:
                for k, v in summarize_errors(far_deg[b, t], config.far_outlier_deg).items():
                    row[f"far_{k}"] = v
            table.append(row)
    return EvalResult(names, stages, near_err, far_deg, near_est, far_est, table)
