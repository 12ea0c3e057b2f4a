"""Peak finding on SRP maps: hard argmax, sub-grid refinement and soft-argmax.

Maps are ``(..., G)`` over a grid ``(G, D)``. With ``directions=True`` the grid
holds unit vectors and estimates are averaged as unit vectors and re-normalised,
so there is no wrap-around bias at +-180 degrees.

The soft versions are differentiable in the map (and so in everything the map
depends on: microphone positions, source, frames) and are the building block of
the array-design objective.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

__all__ = [
    "argmax",
    "soft_argmax",
    "local_soft_argmax",
    "normalize_map",
    "RefineTable",
    "refine_table",
    "quadratic_refine",
]


def _unit(v, axis=-1):
    n = jnp.sqrt(jnp.sum(v * v, axis=axis, keepdims=True) + 1e-20)
    return v / n


def argmax(map_: jax.Array, grid: jax.Array, *, directions: bool = False):
    """Hard argmax.

    Args:
      map_: ``(..., G)`` SRP map.
      grid: ``(G, D)`` candidates.
      directions: unused for the hard argmax (kept for a uniform signature).

    Returns:
      ``(estimate (..., D), index (...,) int32)``.
    """
    del directions
    idx = jnp.argmax(map_, axis=-1).astype(jnp.int32)
    return jnp.take(jnp.asarray(grid), idx, axis=0), idx


def normalize_map(map_: jax.Array, mode: str = "minmax") -> jax.Array:
    """Scale-free map for soft-argmax temperatures.

    ``"minmax"`` maps each frame's map to [0, 1]; ``"median"`` uses
    ``(m - median) / (max - median)`` (theory.md 2.1). Gradients flow through the
    statistics too, so ``jax.grad`` of anything built on it is the true derivative.
    """
    if mode == "minmax":
        lo = jnp.min(map_, axis=-1, keepdims=True)
    elif mode == "median":
        lo = jnp.median(map_, axis=-1, keepdims=True)
    else:
        raise ValueError(f"mode must be 'minmax' or 'median', got {mode!r}")
    hi = jnp.max(map_, axis=-1, keepdims=True)
    return (map_ - lo) / (hi - lo + 1e-12)


def soft_argmax(
    map_: jax.Array,
    grid: jax.Array,
    beta: float | jax.Array,
    *,
    directions: bool = False,
    normalize: str | None = "minmax",
):
    """Global soft-argmax: Gibbs weights ``q = softmax(beta * m)`` over the grid.

    Args:
      map_: ``(..., G)`` map.
      grid: ``(G, D)`` positions or unit vectors.
      beta: inverse temperature (scale-free when ``normalize`` is set).
      directions: average as unit vectors and re-normalise.
      normalize: ``"minmax"``, ``"median"`` or None (raw map units).

    Returns:
      ``(mean (..., D), weights (..., G), spread (...,))`` where ``spread`` is
      ``E_q ||x - mean||^2`` (squared metres, or squared chord length for
      directions). ``||mean - x*||^2 + spread = E_q ||x - x*||^2`` is the
      recommended design loss: it does not reward a bimodal map.
    """
    m = map_ if normalize is None else normalize_map(map_, normalize)
    q = jax.nn.softmax(beta * m, axis=-1)
    grid = jnp.asarray(grid, dtype=q.dtype)
    mean = q @ grid
    second = q @ jnp.sum(grid * grid, axis=-1)
    spread = jnp.maximum(second - jnp.sum(mean * mean, axis=-1), 0.0)
    if directions:
        mean = _unit(mean)
    return mean, q, spread


def local_soft_argmax(
    map_: jax.Array,
    grid: jax.Array,
    beta: float | jax.Array = 20.0,
    radius: float = 0.075,
    *,
    directions: bool = False,
    index: jax.Array | None = None,
):
    """Sub-grid refinement: soft-argmax restricted to a ball around the argmax.

    The argmax index is piecewise constant (no gradient); inside the ball of ``radius``
    (metres, or chord length between unit vectors) the map is rescaled to [0, 1]
    by its local min and max and weighted by ``softmax(beta * m_local)``. For a
    symmetric peak this is unbiased, and it gives sub-cell resolution on any grid
    (regular or not).

    Args:
      map_: ``(..., G)``; grid: ``(G, D)``.
      beta: inverse temperature on the locally normalised map.
      radius: neighbourhood radius (default 1.5 cells of a 5 cm grid).
      directions: re-normalise the result to a unit vector.
      index: optional precomputed argmax indices ``(...,)``.

    Returns:
      ``(..., D)`` refined estimate.
    """
    grid = jnp.asarray(grid, dtype=map_.dtype)
    if index is None:
        index = jnp.argmax(map_, axis=-1)
    index = jax.lax.stop_gradient(index)
    center = jnp.take(grid, index, axis=0)  # (..., D)
    d2 = jnp.sum((grid - center[..., None, :]) ** 2, axis=-1)  # (..., G)
    inside = d2 <= radius * radius
    big = jnp.finfo(map_.dtype).max
    lo = jnp.min(jnp.where(inside, map_, big), axis=-1, keepdims=True)
    hi = jnp.max(jnp.where(inside, map_, -big), axis=-1, keepdims=True)
    m = (map_ - lo) / (hi - lo + 1e-12)
    logits = jnp.where(inside, beta * m, -jnp.inf)
    q = jax.nn.softmax(logits, axis=-1)
    est = q @ grid
    return _unit(est) if directions else est


class RefineTable(NamedTuple):
    """Precomputed least-squares quadratic fits around every grid point.

    Attributes:
      neighbors: ``(G, K)`` int32 indices (column 0 is the point itself).
      pinv: ``(G, p, K)`` pseudo-inverse of the quadratic design matrix in the
        point's local coordinates scaled by ``scale``.
      basis: ``(G, d, D)`` local coordinate axes (identity for Cartesian grids,
        tangent-plane axes for unit vectors).
      scale: coordinate scale (the grid spacing), metres or radians.
    """

    neighbors: jax.Array
    pinv: jax.Array
    basis: jax.Array
    scale: float


def _np_quad_features(t):
    import numpy as np

    d = t.shape[-1]
    cols = [np.ones(t.shape[:-1])] + [t[..., i] for i in range(d)]
    cols += [t[..., i] * t[..., j] for i in range(d) for j in range(i, d)]
    return np.stack(cols, axis=-1)


def refine_table(grid, *, directions: bool = False, k: int | None = None) -> RefineTable | None:
    """Build the :func:`quadratic_refine` tables for a grid (numpy, once per grid).

    Args:
      grid: ``(G, D)`` positions or unit vectors.
      directions: fit in the tangent plane of the unit sphere / circle.
      k: neighbours per point including itself; default ``max(3 ** d, p + 2)``
        (``d`` the local dimension: D, or D - 1 for directions; ``p`` the number
        of quadratic coefficients).

    Returns:
      A :class:`RefineTable`, or None when the grid is too small for a fit.
    """
    import numpy as np
    from scipy.spatial import cKDTree

    g = np.asarray(grid, dtype=np.float64)
    dim = g.shape[1]
    d = dim - (1 if directions else 0)
    n_par = 1 + d + d * (d + 1) // 2
    k = min(g.shape[0], k or max(3**d, n_par + 2))
    if k < n_par + 1:
        return None
    dist, nb = cKDTree(g).query(g, k=k)
    nb = np.asarray(nb).reshape(g.shape[0], k)
    scale = float(np.median(np.asarray(dist).reshape(g.shape[0], k)[:, 1]))
    if directions:
        if dim == 2:
            basis = np.stack([-g[:, 1], g[:, 0]], axis=-1)[:, None, :]
        else:
            ref = np.where(np.abs(g[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
            e1 = np.cross(g, ref)
            e1 /= np.linalg.norm(e1, axis=-1, keepdims=True)
            basis = np.stack([e1, np.cross(g, e1)], axis=1)
    else:
        basis = np.broadcast_to(np.eye(dim), (g.shape[0], dim, dim))
    off = g[nb] - g[:, None, :]  # (G, K, D)
    t = np.einsum("gkd,gjd->gkj", off, basis) / scale
    pinv = np.linalg.pinv(_np_quad_features(t))  # (G, p, K)
    return RefineTable(
        jnp.asarray(nb, jnp.int32),
        jnp.asarray(pinv, jnp.float32),
        jnp.asarray(basis, jnp.float32),
        scale,
    )


def _solve_small(h, b):
    """Stationary point ``-H^{-1} b`` and a negative-definiteness flag, d <= 3,
    in closed form (Sylvester's criterion, adjugate inverse)."""
    d = h.shape[-1]
    if d == 1:
        a = h[..., 0, 0]
        return (-b[..., 0] / jnp.where(a == 0, -1.0, a))[..., None], a < 0
    if d == 2:
        a, c, e = h[..., 0, 0], h[..., 0, 1], h[..., 1, 1]
        det = a * e - c * c
        safe = jnp.where(det == 0, 1.0, det)
        x = -(e * b[..., 0] - c * b[..., 1]) / safe
        y = -(a * b[..., 1] - c * b[..., 0]) / safe
        return jnp.stack([x, y], axis=-1), (a < 0) & (det > 0)
    cof = jnp.stack(
        [
            jnp.cross(h[..., 1, :], h[..., 2, :]),
            jnp.cross(h[..., 2, :], h[..., 0, :]),
            jnp.cross(h[..., 0, :], h[..., 1, :]),
        ],
        axis=-2,
    )  # rows of the cofactor matrix (transposed adjugate)
    det = jnp.sum(h[..., 0, :] * cof[..., 0, :], axis=-1)
    safe = jnp.where(det == 0, 1.0, det)
    x = -jnp.einsum("...ji,...j->...i", cof, b) / safe[..., None]
    m2 = h[..., 0, 0] * h[..., 1, 1] - h[..., 0, 1] ** 2
    return x, (h[..., 0, 0] < 0) & (m2 > 0) & (det < 0)


def quadratic_refine(
    map_: jax.Array,
    grid: jax.Array,
    index: jax.Array,
    table: RefineTable,
    *,
    directions: bool = False,
):
    """Sub-grid peak by a least-squares quadratic fit around the argmax.

    The map values at the argmax and its neighbours are fitted with ``a + b.t +
    t'Ht`` in local coordinates ``t`` (Cartesian offsets, or tangent-plane
    offsets for unit vectors) and the stationary point is taken when the fit is
    a maximum and lies within one grid spacing; otherwise the grid point is
    kept. This is parabolic interpolation generalised to any grid; the fits'
    pseudo-inverses are precomputed by :func:`refine_table`.

    Args:
      map_: ``(..., G)``; grid: ``(G, D)``; index: ``(...,)`` argmax indices;
      table: from :func:`refine_table`.

    Returns:
      ``(..., D)`` refined estimates (unit vectors if ``directions``).
    """
    grid = jnp.asarray(grid, dtype=map_.dtype)
    nb = jnp.take(table.neighbors, index, axis=0)  # (..., K)
    vals = jnp.take_along_axis(map_, nb, axis=-1)
    vmin = jnp.min(vals, axis=-1, keepdims=True)
    vmax = jnp.max(vals, axis=-1, keepdims=True)
    y = (vals - vmin) / (vmax - vmin + 1e-12)
    coef = jnp.einsum("...pk,...k->...p", jnp.take(table.pinv, index, axis=0), y)
    basis = jnp.take(table.basis, index, axis=0)  # (..., d, D)
    d = basis.shape[-2]
    b = coef[..., 1 : 1 + d]
    rows = [[None] * d for _ in range(d)]
    pos = 1 + d
    for i in range(d):
        for j in range(i, d):
            v = coef[..., pos] * (2.0 if i == j else 1.0)
            rows[i][j] = rows[j][i] = v
            pos += 1
    h = jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)
    step, is_max = _solve_small(h, b)
    ok = is_max & (jnp.sum(step * step, axis=-1) <= 1.0)
    step = jnp.where(ok[..., None], step, 0.0) * table.scale
    center = jnp.take(grid, index, axis=0)
    est = center + jnp.einsum("...j,...jd->...d", step, basis)
    return _unit(est) if directions else est
