"""Peak finding on SRP maps: hard argmax, sub-grid refinement and soft-argmax.

Maps are ``(..., G)`` over a grid ``(G, D)``. With ``directions=True`` the grid
holds unit vectors and estimates are averaged as unit vectors and re-normalised,
so there is no wrap-around bias at +-180 degrees.

The soft versions are differentiable in the map (and so in everything the map
depends on: microphone positions, source, frames) and are the building block of
the array-design objective.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["argmax", "soft_argmax", "local_soft_argmax", "normalize_map"]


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
    ``(m - median) / (max - median)`` (theory.md 2.1). The statistics are taken
    under ``stop_gradient`` so the normalisation itself is not a descent direction.
    """
    if mode == "minmax":
        lo = jax.lax.stop_gradient(jnp.min(map_, axis=-1, keepdims=True))
    elif mode == "median":
        lo = jax.lax.stop_gradient(jnp.median(map_, axis=-1, keepdims=True))
    else:
        raise ValueError(f"mode must be 'minmax' or 'median', got {mode!r}")
    hi = jax.lax.stop_gradient(jnp.max(map_, axis=-1, keepdims=True))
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

    The argmax is taken under ``stop_gradient``; inside the ball of ``radius``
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
    lo = jax.lax.stop_gradient(jnp.min(jnp.where(inside, map_, big), axis=-1, keepdims=True))
    hi = jax.lax.stop_gradient(jnp.max(jnp.where(inside, map_, -big), axis=-1, keepdims=True))
    m = (map_ - lo) / (hi - lo + 1e-12)
    logits = jnp.where(inside, beta * m, -jnp.inf)
    q = jax.nn.softmax(logits, axis=-1)
    est = q @ grid
    return _unit(est) if directions else est


def neighbor_table(grid, *, directions: bool = False, k: int | None = None):
    """Nearest neighbours of every grid point, for :func:`quadratic_refine`.

    Args:
      grid: ``(G, D)`` numpy array.
      directions: grid holds unit vectors (the fit is done in the tangent plane).
      k: neighbours per point including itself; default ``3 ** d`` with ``d`` the
        local dimension (D, or D - 1 for directions), capped at G.

    Returns:
      ``(G, k)`` int32 numpy array, column 0 being the point itself.
    """
    import numpy as np
    from scipy.spatial import cKDTree

    g = np.asarray(grid, dtype=np.float64)
    d = g.shape[1] - (1 if directions else 0)
    k = min(g.shape[0], k or 3**d)
    _, idx = cKDTree(g).query(g, k=k)
    return np.asarray(idx, dtype=np.int32).reshape(g.shape[0], k)


def _quad_features(t):
    """Quadratic monomials of local coordinates ``t (..., K, d)`` -> ``(..., K, p)``."""
    d = t.shape[-1]
    cols = [jnp.ones(t.shape[:-1], t.dtype)] + [t[..., i] for i in range(d)]
    for i in range(d):
        for j in range(i, d):
            cols.append(t[..., i] * t[..., j])
    return jnp.stack(cols, axis=-1)


def quadratic_refine(
    map_: jax.Array,
    grid: jax.Array,
    index: jax.Array,
    neighbors: jax.Array,
    radius: float,
    *,
    directions: bool = False,
):
    """Sub-grid peak by a least-squares quadratic fit around the argmax.

    The map values at the argmax and its neighbours (``neighbors[index]``) are
    fitted with ``a + b.t + t'Ht`` in local coordinates ``t`` (Cartesian offsets,
    or tangent-plane offsets for unit vectors) and the stationary point is taken
    when the fit is a maximum and lies within ``radius``; otherwise the grid
    point is kept. This is the parabolic interpolation of regular grids,
    generalised to any grid.

    Args:
      map_: ``(..., G)``; grid: ``(G, D)``; index: ``(...,)`` argmax indices;
      neighbors: ``(G, K)`` from :func:`neighbor_table`; radius: max shift.

    Returns:
      ``(..., D)`` refined estimates (unit vectors if ``directions``).
    """
    grid = jnp.asarray(grid, dtype=map_.dtype)
    nb = jnp.take(jnp.asarray(neighbors), index, axis=0)  # (..., K)
    center = jnp.take(grid, index, axis=0)  # (..., D)
    pts = jnp.take(grid, nb, axis=0)  # (..., K, D)
    vals = jnp.take_along_axis(map_, nb, axis=-1)  # (..., K)
    off = pts - center[..., None, :]
    if directions:
        dim = grid.shape[-1]
        if dim == 2:
            basis = jnp.stack([-center[..., 1], center[..., 0]], axis=-1)[..., None, :]
        else:
            ref = jnp.where(
                jnp.abs(center[..., 2:3]) < 0.9,
                jnp.array([0.0, 0.0, 1.0], map_.dtype),
                jnp.array([1.0, 0.0, 0.0], map_.dtype),
            )
            e1 = _unit(jnp.cross(center, ref))
            e2 = jnp.cross(center, e1)
            basis = jnp.stack([e1, e2], axis=-2)  # (..., 2, 3)
        t = jnp.einsum("...kd,...jd->...kj", off, basis)
    else:
        basis = None
        t = off
    d = t.shape[-1]
    scale = radius
    feats = _quad_features(t / scale)  # (..., K, p)
    vmin = jnp.min(vals, axis=-1, keepdims=True)
    vmax = jnp.max(vals, axis=-1, keepdims=True)
    y = (vals - vmin) / (vmax - vmin + 1e-12)
    ata = jnp.einsum("...kp,...kq->...pq", feats, feats)
    aty = jnp.einsum("...kp,...k->...p", feats, y)
    p = feats.shape[-1]
    coef = jnp.linalg.solve(ata + 1e-6 * jnp.eye(p, dtype=map_.dtype), aty[..., None])[..., 0]
    b = coef[..., 1 : 1 + d]
    h = jnp.zeros((*coef.shape[:-1], d, d), map_.dtype)
    pos = 1 + d
    for i in range(d):
        for j in range(i, d):
            if i == j:
                h = h.at[..., i, i].set(2 * coef[..., pos])
            else:
                h = h.at[..., i, j].set(coef[..., pos])
                h = h.at[..., j, i].set(coef[..., pos])
            pos += 1
    # maximum iff -H is positive definite
    eig = jnp.linalg.eigvalsh(-h)
    step = -jnp.linalg.solve(h - 1e-9 * jnp.eye(d, dtype=map_.dtype), b[..., None])[..., 0]
    step = step * scale
    ok = (jnp.min(eig, axis=-1) > 0) & (jnp.sqrt(jnp.sum(step * step, axis=-1)) <= radius)
    step = jnp.where(ok[..., None], step, 0.0)
    if directions:
        est = _unit(center + jnp.einsum("...j,...jd->...d", step, basis))
    else:
        est = center + step
    return est
