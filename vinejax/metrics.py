"""Localization error metrics and summary statistics.

Element-wise metrics (:func:`azimuth_error`, :func:`angle_between`,
:func:`position_error`) accept numpy or jax arrays and broadcast over leading
axes. With numpy inputs they compute in numpy (float64); with jax inputs they
stay in jax, so they can be jitted and differentiated (e.g. in a design loss).
:func:`summarize` reduces a set of errors to the numbers a report shows
(paper: mean absolute error and its standard deviation over 300 frames, plus
RMSE), skipping invalid entries and counting them.

Units: radians and metres in, the same units out (``summarize(scale=...)``
converts, e.g. ``scale=180 / pi`` for degrees).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["azimuth_error", "angle_between", "position_error", "summarize"]


def _xp(*arrays):
    """jax.numpy if any input is a jax array (or tracer), else numpy."""
    return jnp if any(isinstance(a, jax.Array) for a in arrays) else np


def _as_float(xp, a):
    if xp is np:
        return np.asarray(a, dtype=np.float64)
    a = jnp.asarray(a)
    return a if jnp.issubdtype(a.dtype, jnp.floating) else a.astype(jnp.float32)


def _check_vectors(name_a: str, a, name_b: str, b, dims: tuple[int, ...] | None = None):
    sa, sb = np.shape(a), np.shape(b)
    if len(sa) < 1 or len(sb) < 1:
        raise ValueError(
            f"{name_a} and {name_b} must be arrays of vectors (..., D); got shapes {sa} and {sb}"
        )
    if sa[-1] != sb[-1]:
        raise ValueError(
            f"{name_a} and {name_b} must have the same last dimension D; got {sa} and {sb}"
        )
    if dims is not None and sa[-1] not in dims:
        raise ValueError(f"{name_a} and {name_b} must have D in {dims}; got D = {sa[-1]}")
    try:
        np.broadcast_shapes(sa[:-1], sb[:-1])
    except ValueError:
        raise ValueError(
            f"{name_a} {sa} and {name_b} {sb} do not broadcast over the leading axes"
        ) from None


def azimuth_error(est, true):
    """Absolute azimuth error wrapped to ``[0, pi]``.

    ``|wrap(est - true)|``, so 179 deg vs -179 deg is 2 deg, not 358 deg.

    Args:
      est: ``(...)`` estimated azimuths, radians.
      true: ``(...)`` true azimuths, radians (broadcasts with ``est``).

    Returns:
      ``(...)`` errors in radians, in ``[0, pi]``; NaN where an input is NaN.
    """
    xp = _xp(est, true)
    try:
        np.broadcast_shapes(np.shape(est), np.shape(true))
    except ValueError:
        raise ValueError(
            f"est {np.shape(est)} and true {np.shape(true)} must broadcast (azimuths, radians)"
        ) from None
    d = _as_float(xp, est) - _as_float(xp, true)
    d = xp.remainder(d, 2.0 * math.pi)  # [0, 2 pi)
    return xp.minimum(d, 2.0 * math.pi - d)


def _safe_norm(xp, x, axis=-1):
    ss = xp.sum(x * x, axis=axis)
    pos = ss > 0
    return xp.where(pos, xp.sqrt(xp.where(pos, ss, 1.0)), 0.0)


def angle_between(u, v):
    """Angle between vectors, radians in ``[0, pi]``.

    ``atan2(||u x v||, u . v)``: accurate for nearly parallel and nearly
    opposite vectors (unlike ``arccos`` of the dot product). The vectors need
    not be unit length. Gradients are finite, also for parallel vectors.

    Args:
      u: ``(..., D)`` vectors, ``D`` in (2, 3).
      v: ``(..., D)`` vectors (broadcast with ``u``).

    Returns:
      ``(...)`` angles in radians; NaN where either vector is zero or non-finite.
    """
    _check_vectors("u", u, "v", v, dims=(2, 3))
    xp = _xp(u, v)
    u = _as_float(xp, u)
    v = _as_float(xp, v)
    if u.shape[-1] == 2:
        cross = xp.abs(u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0])
    else:
        cross = _safe_norm(xp, xp.cross(u, v))
    dot = xp.sum(u * v, axis=-1)
    ang = xp.arctan2(cross, dot)
    zero = (_safe_norm(xp, u) == 0) | (_safe_norm(xp, v) == 0)
    return xp.where(zero, xp.nan, ang)


def position_error(est, true):
    """Euclidean position error.

    Args:
      est: ``(..., D)`` estimated positions, metres.
      true: ``(..., D)`` true positions, metres (broadcast with ``est``).

    Returns:
      ``(...)`` distances, metres; NaN where an input is NaN.
    """
    _check_vectors("est", est, "true", true)
    xp = _xp(est, true)
    d = _as_float(xp, est) - _as_float(xp, true)
    if xp is np:
        return np.sqrt(np.sum(d * d, axis=-1))
    return _safe_norm(xp, d)


def summarize(errors, *, scale: float = 1.0, valid=None) -> dict[str, float]:
    """Summary statistics of a set of errors.

    Non-finite errors, and entries where ``valid`` is False (e.g.
    ``Estimate.valid`` for frames that could not be localized), are excluded
    and counted in ``n_invalid``. Statistics of an empty set are NaN.

    Args:
      errors: ``(...)`` errors (numpy or jax), e.g. from :func:`azimuth_error`
        or :func:`position_error`; flattened.
      scale: factor applied to the errors first (``180 / pi`` for degrees).
      valid: optional boolean mask of the same shape as ``errors``.

    Returns:
      dict with ``n`` (valid count), ``n_invalid``, ``mean``, ``std``
      (population, ddof 0), ``median``, ``rmse`` (``sqrt(mean(e^2))``),
      ``p90`` (90th percentile) and ``max``, as Python numbers.
    """
    e = np.asarray(errors, dtype=np.float64)
    try:
        scale = float(scale)
    except (TypeError, ValueError):
        raise ValueError(f"scale must be a finite number; got {scale!r}") from None
    if not math.isfinite(scale):
        raise ValueError(f"scale must be a finite number; got {scale!r}")
    ok = np.isfinite(e)
    if valid is not None:
        mask = np.asarray(valid)
        if mask.shape != e.shape:
            raise ValueError(
                f"valid must have the same shape as errors {e.shape}; got {mask.shape}"
            )
        if mask.dtype != np.bool_:
            raise ValueError(f"valid must be a boolean mask; got dtype {mask.dtype}")
        ok &= mask
    x = e[ok] * scale
    n = int(x.size)
    out: dict[str, float] = {"n": n, "n_invalid": int(e.size - n)}
    if n == 0:
        nan = float("nan")
        out.update(mean=nan, std=nan, median=nan, rmse=nan, p90=nan, max=nan)
        return out
    out.update(
        mean=float(np.mean(x)),
        std=float(np.std(x)),
        median=float(np.median(x)),
        rmse=float(np.sqrt(np.mean(x * x))),
        p90=float(np.percentile(x, 90)),
        max=float(np.max(x)),
    )
    return out
