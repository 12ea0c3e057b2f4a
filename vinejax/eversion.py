"""Eversion: which microphones of a :class:`~vinejax.geometry.VineArray` are deployed, and where.

Model (tip growth): the everted body stays fixed in the world and new material appears at
the tip, so after an everted length ``L`` the body occupies arc ``[0, L]`` of its final
path (steering is taken as pre-formed or done at the tip, so the deployed shape is the
final shape). A microphone at material arc position ``s`` (measured along the final body
from its base) leaves the tip when ``L = s`` and counts as *deployed* once it has also
cleared the tip region: ``L >= s + clearance``. For an array of several paths, path ``k``
starts growing when the global everted length reaches ``path_start[k]`` (see
:func:`vinejax.geometry.vine_array`), so the deployment threshold is
``array.deploy_s + clearance``.

Before deployment a microphone rides inside the inner tail, which runs back from the tip
along the centreline: with ``d = s - L`` of material still to evert it sits at body arc
``L - d = 2 L - s`` (tail material moves at twice the growth speed), or at the base while
``2 L - s < 0`` (still in the base station). :func:`mic_locations` reports this.

Partial arrays for the SRP engine: :func:`deployed_mask` and :func:`stage_masks` give
fixed-shape ``(M,)`` masks (one compilation for every stage), :func:`pair_weights` turns a
mask into per-pair weights, and :func:`stage_arrays` gives the sub-arrays themselves (one
shape per microphone count) in deployment order, like the paper's demonstration.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vinejax.geometry import VineArray, frame_at, path_length

__all__ = [
    "Stage",
    "deploy_lengths",
    "deployed_mask",
    "deployed_count",
    "deployed_positions",
    "stage_masks",
    "stage_arrays",
    "mic_locations",
    "everted_length_at",
    "deployment_times",
    "deployed_at_times",
    "frame_stages",
    "pair_weights",
]


def _check_clearance(clearance: float) -> float:
    if not (isinstance(clearance, int | float) and math.isfinite(clearance) and clearance >= 0):
        raise ValueError(f"clearance must be a finite length >= 0 m; got {clearance!r}")
    return float(clearance)


def _check_array(array: Any) -> VineArray:
    if not isinstance(array, VineArray):
        raise ValueError(
            f"array must be a vinejax.geometry.VineArray (e.g. geometry.preset('semicircle')); "
            f"got {type(array).__name__}"
        )
    return array


def deploy_lengths(array: VineArray, clearance: float = 0.0) -> jax.Array:
    """(M,) everted length (m) at which each microphone counts as deployed (index order)."""
    _check_array(array)
    return array.deploy_s + _check_clearance(clearance)


def deployed_mask(array: VineArray, everted_length: Any, clearance: float = 0.0) -> jax.Array:
    """Which microphones are deployed after ``everted_length`` of growth (jit-able).

    Args:
      array: the final array.
      everted_length: (...,) everted length(s) (m).
      clearance: extra length past a microphone before it counts as deployed (m).

    Returns:
      (..., M) bool mask in microphone index order.
    """
    need = deploy_lengths(array, clearance)
    length = jnp.asarray(everted_length, dtype=need.dtype)
    return length[..., None] >= need


def deployed_count(array: VineArray, everted_length: Any, clearance: float = 0.0) -> jax.Array:
    """(...,) number of deployed microphones after ``everted_length`` (m)."""
    return jnp.sum(deployed_mask(array, everted_length, clearance), axis=-1)


def _counts(array: VineArray, counts: Sequence[int] | None) -> list[int]:
    m = array.n_mics
    if counts is None:
        return list(range(min(2, m), m + 1))
    out = [int(c) for c in counts]
    bad = [c for c in out if not 1 <= c <= m]
    if bad or any(int(c) != c for c in counts):
        raise ValueError(f"counts must be integers in [1, {m}] (the array has {m} mics); got {bad}")
    return out


class Stage(NamedTuple):
    """One deployment stage: the first ``n_mics`` microphones in deployment order.

    Attributes:
      n_mics: number of deployed microphones.
      indices: (n_mics,) microphone indices in deployment order.
      mask: (M,) bool, True for the deployed microphones (index order).
      everted_length: everted length (m) at which this stage begins (clearance included).
      array: the sub-array (microphones ``indices``); ``array.positions()`` is (n_mics, D).
    """

    n_mics: int
    indices: np.ndarray
    mask: np.ndarray
    everted_length: float
    array: VineArray

    def positions(self) -> jax.Array:
        """(n_mics, D) positions of the deployed microphones, in deployment order."""
        return self.array.positions()


def stage_arrays(
    array: VineArray, counts: Sequence[int] | None = None, clearance: float = 0.0
) -> list[Stage]:
    """The sequence of partial arrays as the vine grows (the paper's 2, 3, ..., M stages).

    Args:
      array: the final array.
      counts: microphone counts to return; default ``2, 3, ..., M``.
      clearance: see :func:`deployed_mask`.

    Returns:
      One :class:`Stage` per count, in the given order.
    """
    _check_array(array)
    need = np.asarray(deploy_lengths(array, clearance), dtype=np.float64)
    order = array.deploy_order()
    stages = []
    for c in _counts(array, counts):
        idx = order[:c]
        mask = np.zeros(array.n_mics, dtype=bool)
        mask[idx] = True
        stages.append(Stage(c, idx, mask, float(need[idx].max()), array.subset(idx)))
    return stages


def stage_masks(
    array: VineArray, counts: Sequence[int] | None = None, clearance: float = 0.0
) -> np.ndarray:
    """(len(counts), M) bool masks of the stages (fixed shape: one SRP compilation for all)."""
    return np.stack([st.mask for st in stage_arrays(array, counts, clearance)])


def mic_locations(
    array: VineArray, everted_length: Any, clearance: float = 0.0
) -> tuple[jax.Array, jax.Array]:
    """Where every microphone is after ``everted_length`` of growth (jit-able).

    Deployed microphones (and those that left the tip but are within ``clearance``) are at
    their final positions; the others ride in the inner tail on the centreline at body arc
    ``clip(2 L - s, 0, s)`` (``L`` = the path's own everted length), i.e. at the base while
    still in the base station.

    Args:
      array: the final array.
      everted_length: scalar everted length (m); vmap for several.
      clearance: see :func:`deployed_mask`.

    Returns:
      ``(positions (M, D), deployed (M,) bool)``.
    """
    _check_array(array)
    length = jnp.asarray(everted_length, dtype=jnp.asarray(array.mic_s).dtype)
    if length.ndim != 0:
        raise ValueError(
            f"everted_length must be a scalar (use jax.vmap for several); got {length.shape}"
        )
    final = array.positions()
    mp = np.asarray(array.mic_path, dtype=int)
    out = final
    for k, path in enumerate(array.paths):
        idx = np.nonzero(mp == k)[0]
        if idx.size == 0:
            continue
        lk = jnp.clip(length - array.path_start[k], 0.0, path_length(path))
        s = array.mic_s[idx]
        arc = jnp.clip(2 * lk - s, 0.0, s)
        tail = frame_at(path, arc)[0]
        out_k = jnp.where((lk >= s)[:, None], final[idx], tail)
        out = out.at[idx].set(out_k)
    return out, deployed_mask(array, length, clearance)


def _check_schedule(schedule: Any) -> tuple[np.ndarray, np.ndarray]:
    try:
        times, lengths = schedule
    except (TypeError, ValueError):
        raise ValueError(
            "schedule must be a pair (times (T,), everted lengths (T,)); "
            f"got {type(schedule).__name__}"
        ) from None
    t = np.asarray(times, dtype=np.float64).reshape(-1)
    length = np.asarray(lengths, dtype=np.float64).reshape(-1)
    if t.shape != length.shape or t.size < 1:
        raise ValueError(
            f"schedule times and lengths must have the same non-empty shape; got {t.shape} "
            f"and {length.shape}"
        )
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(length))):
        raise ValueError("schedule times and lengths must be finite; got NaN/inf")
    if np.any(np.diff(t) <= 0):
        raise ValueError("schedule times must be strictly increasing (s)")
    if np.any(np.diff(length) < 0):
        raise ValueError(
            "schedule lengths must be non-decreasing (tip growth only; retraction is not modelled)"
        )
    return t, length


def _check_growth(speed: float | None, schedule: Any) -> None:
    if (speed is None) == (schedule is None):
        raise ValueError("give exactly one of speed (m/s) or schedule (times, lengths)")
    if speed is not None and not (math.isfinite(speed) and speed > 0):
        raise ValueError(f"speed must be a finite growth speed > 0 m/s; got {speed!r}")


def everted_length_at(
    times: Any,
    *,
    speed: float | None = None,
    schedule: Any = None,
    t0: float = 0.0,
    start_length: float = 0.0,
) -> np.ndarray:
    """Everted length (m) at ``times`` (s) for a constant speed or a piecewise-linear schedule.

    With ``speed``: ``start_length + speed * max(t - t0, 0)``. With ``schedule = (times_k,
    lengths_k)``: linear interpolation, held constant before the first and after the last
    knot.
    """
    _check_growth(speed, schedule)
    t = np.asarray(times, dtype=np.float64)
    if speed is not None:
        return start_length + speed * np.maximum(t - t0, 0.0)
    tk, lk = _check_schedule(schedule)
    return np.interp(t, tk, lk)


def deployment_times(
    array: VineArray,
    *,
    speed: float | None = None,
    schedule: Any = None,
    clearance: float = 0.0,
    t0: float = 0.0,
    start_length: float = 0.0,
) -> np.ndarray:
    """(M,) time (s) at which each microphone deploys (index order); +inf if never reached.

    Args:
      array: the final array.
      speed: constant growth speed (m/s), growth starting at ``t0`` from ``start_length``.
      schedule: ``(times (T,), everted lengths (T,))``, piecewise linear, non-decreasing;
        the first time the schedule reaches a microphone's threshold is returned.
      clearance: see :func:`deployed_mask`.
    """
    _check_growth(speed, schedule)
    need = np.asarray(deploy_lengths(array, clearance), dtype=np.float64)
    if speed is not None:
        return t0 + np.maximum(need - start_length, 0.0) / speed
    tk, lk = _check_schedule(schedule)
    j = np.searchsorted(lk, need, side="left")
    out = np.full(need.shape, np.inf)
    first = j == 0
    out[first] = tk[0]
    mid = (j > 0) & (j < tk.size)
    jm = j[mid]
    frac = (need[mid] - lk[jm - 1]) / (lk[jm] - lk[jm - 1])
    out[mid] = tk[jm - 1] + frac * (tk[jm] - tk[jm - 1])
    return out


def deployed_at_times(
    array: VineArray,
    times: Any,
    *,
    speed: float | None = None,
    schedule: Any = None,
    clearance: float = 0.0,
    t0: float = 0.0,
    start_length: float = 0.0,
) -> np.ndarray:
    """(T, M) bool: which microphones are deployed at each of ``times`` (s)."""
    length = everted_length_at(
        np.asarray(times, dtype=np.float64).reshape(-1),
        speed=speed,
        schedule=schedule,
        t0=t0,
        start_length=start_length,
    )
    need = np.asarray(deploy_lengths(array, clearance), dtype=np.float64)
    return length[:, None] >= need[None, :]


def frame_stages(frame_times: Any, deploy_times: Any) -> np.ndarray:
    """(L,) number of microphones deployed at each frame time (s).

    This is how the paper segments its continuous recording: frames are grouped by the
    count of microphones that had cleared the tail when the frame started.
    """
    t = np.asarray(frame_times, dtype=np.float64).reshape(-1)
    d = np.sort(np.asarray(deploy_times, dtype=np.float64).reshape(-1))
    if np.any(np.isnan(t)) or np.any(np.isnan(d)):
        raise ValueError("frame_times and deploy_times must not contain NaN")
    return np.searchsorted(d, t, side="right")


def pair_weights(mask: Any, pairs: Any = None) -> jax.Array:
    """Per-pair weights (..., P) = mask[k] * mask[l] for a microphone mask (..., M).

    Args:
      mask: (..., M) bool or float weights.
      pairs: (P, 2) microphone index pairs; default ``np.triu_indices(M, 1)`` order
        (k < l, lexicographic). Pass ``vinejax.srp.pair_indices(M)`` to match the SRP engine.
    """
    w = jnp.asarray(mask, dtype=float)
    m = w.shape[-1]
    if pairs is None:
        k, l_ = np.triu_indices(m, 1)
    else:
        pr = np.asarray(pairs, dtype=int)
        if pr.ndim != 2 or pr.shape[1] != 2 or (pr.size and (pr.min() < 0 or pr.max() >= m)):
            raise ValueError(f"pairs must be a (P, 2) array of indices in [0, {m}); got {pr.shape}")
        k, l_ = pr[:, 0], pr[:, 1]
    return w[..., k] * w[..., l_]


def deployed_positions(
    array: VineArray, everted_length: float, clearance: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Deployed microphones after ``everted_length`` (m), in deployment order (eager).

    Returns:
      ``(positions (k, D) float64, indices (k,) int)``; k may be 0.
    """
    _check_array(array)
    need = np.asarray(deploy_lengths(array, clearance), dtype=np.float64)
    order = array.deploy_order()
    idx = order[need[order] <= float(everted_length)]
    return np.asarray(array.positions(), dtype=np.float64)[idx], idx
