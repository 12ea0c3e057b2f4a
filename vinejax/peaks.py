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


def _lattice_neighbors(grid, k: int):
    """Neighbour indices of a regular Cartesian grid by index arithmetic, or None.

    Each point gets the ``w^D = k`` points of the axis-aligned block of width ``w``
    (3 in 2D/3D, 5 in 1D) centred on it, shifted inwards at the edges so it stays
    inside the grid; the point itself comes first, the rest by distance. For
    interior points this is exactly the ``k`` nearest neighbours (the next shell is
    two spacings away), without building a k-d tree.

    Returns:
      ``(neighbors (G, k) int, spacing)`` or None when the grid is not a
      lattice (:func:`vinejax.grids.lattice_axes`) with at least ``w`` points per axis.
    """
    import numpy as np

    from vinejax.grids import lattice_axes

    axes = lattice_axes(grid)
    if axes is None:
        return None
    dim = len(axes)
    w = round(k ** (1.0 / dim))
    shape = np.array([a.size for a in axes])
    if w**dim != k or w % 2 == 0 or np.any(shape < w):
        return None
    step = np.array([a[1] - a[0] for a in axes])
    pos = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1)
    pos = pos.reshape(-1, dim)  # (G, D) integer coordinates, x-major like the grid
    start = np.clip(pos - w // 2, 0, shape - w)  # block start per axis, kept inside
    block = np.stack(np.meshgrid(*[np.arange(w)] * dim, indexing="ij"), -1).reshape(-1, dim)
    coords = start[:, None, :] + block[None]  # (G, k, D)
    off = (coords - pos[:, None, :]) * step
    order = np.argsort(np.sum(off * off, axis=-1), axis=1, kind="stable")
    coords = np.take_along_axis(coords, order[..., None], axis=1)
    flat = np.ravel_multi_index(tuple(np.moveaxis(coords, -1, 0)), tuple(shape))
    return flat, float(step.min())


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

    g = np.asarray(grid, dtype=np.float64)
    dim = g.shape[1]
    d = dim - (1 if directions else 0)
    n_par = 1 + d + d * (d + 1) // 2
    default_k = max(3**d, n_par + 2)
    k = min(g.shape[0], k or default_k)
    if k < n_par + 1:
        return None
    found = None if directions or k != default_k else _lattice_neighbors(grid, k)
    if found is None:
        from scipy.spatial import cKDTree

        dist, nb = cKDTree(g).query(g, k=k)
        nb = np.asarray(nb).reshape(g.shape[0], k)
        scale = float(np.median(np.asarray(dist).reshape(g.shape[0], k)[:, 1]))
    else:
        nb, scale = found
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
    if found is None:
        pinv = np.linalg.pinv(_np_quad_features(t))  # (G, p, K)
    else:  # a lattice has a handful of neighbourhood shapes (interior, faces, edges...)
        shapes, which = np.unique(np.round(t, 6).reshape(len(g), -1), axis=0, return_inverse=True)
        pinv = np.linalg.pinv(_np_quad_features(shapes.reshape(-1, k, d)))[which.ravel()]
    # device_put of numpy arrays, not jnp.asarray(..., dtype): the latter compiles a
    # conversion program per shape (~10-20 ms each at start-up)
    return RefineTable(
        jax.device_put(np.asarray(nb, np.int32)),
        jax.device_put(np.asarray(pinv, np.float32)),
        jax.device_put(np.asarray(basis, np.float32)),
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


def max_eig_small(h):
    """Largest eigenvalue of symmetric ``(..., d, d)``, d <= 3, in closed form."""
    d = h.shape[-1]
    if d == 1:
        return h[..., 0, 0]
    if d == 2:
        a, c, e = h[..., 0, 0], h[..., 0, 1], h[..., 1, 1]
        return 0.5 * (a + e) + jnp.sqrt(0.25 * (a - e) ** 2 + c * c)
    # trigonometric solution of the characteristic cubic (Smith 1961)
    q = jnp.trace(h, axis1=-2, axis2=-1) / 3.0
    off = h[..., 0, 1] ** 2 + h[..., 0, 2] ** 2 + h[..., 1, 2] ** 2
    dev = h - q[..., None, None] * jnp.eye(3, dtype=h.dtype)
    p = jnp.sqrt((jnp.sum(jnp.diagonal(dev, axis1=-2, axis2=-1) ** 2, -1) + 2 * off) / 6.0)
    bm = dev / jnp.where(p == 0, 1.0, p)[..., None, None]
    det = jnp.sum(bm[..., 0, :] * jnp.cross(bm[..., 1, :], bm[..., 2, :]), axis=-1)
    phi = jnp.arccos(jnp.clip(det / 2.0, -1.0, 1.0)) / 3.0
    return q + 2.0 * p * jnp.cos(phi)


def _trust_step(h, b, radius: float, tries: int = 16):
    """Maximizer of ``b.s + s'Hs/2`` over ``||s|| <= radius`` (any symmetric H, d <= 3).

    ``s(lam) = -(H - lam I)^{-1} b`` for ``lam > max(eig(H), 0)`` shrinks
    monotonically as ``lam`` grows; of ``tries`` log-spaced ``lam`` the smallest
    whose step fits is taken (vectorized, no loop: cheap to compile, and at most
    one log step from the exact trust-region ``lam``).
    """
    d = h.shape[-1]
    eye = jnp.eye(d, dtype=h.dtype)
    bnorm = jnp.sqrt(jnp.sum(b * b, axis=-1))
    scale = jnp.max(jnp.abs(h), axis=(-2, -1)) + bnorm + 1e-12
    lo = jnp.maximum(max_eig_small(h), 0.0) + 1e-4 * scale
    # ||s(lo + t)|| <= ||b|| / t, so the last candidate always fits
    hi = lo + bnorm / radius + 1e-12
    t = jnp.linspace(0.0, 1.0, tries, dtype=h.dtype)
    lam = lo[..., None] * (hi / lo)[..., None] ** t  # (..., tries)
    s = _solve_small(h[..., None, :, :] - lam[..., None, None] * eye, b[..., None, :])[0]
    fits = jnp.sum(s * s, axis=-1) <= radius * radius
    first = jnp.argmax(fits | (t == 1.0), axis=-1)
    return jnp.take_along_axis(s, first[..., None, None], axis=-2)[..., 0, :]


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
    a maximum and lies within one grid spacing. Otherwise (a ridge or saddle, or
    a maximum further away) a damped Newton step climbs the fit by at most half
    a spacing, so a ridge-shaped peak is still refined across the ridge. This is
    parabolic interpolation generalised to any grid; the fits' pseudo-inverses
    are precomputed by :func:`refine_table`.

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
    # Not a maximum (a ridge or saddle, e.g. along the range ridge of a near-field
    # map) or too far: trust-region step, the damped Newton step (H - lam I) s = -b
    # with lam above H's largest eigenvalue (so the shifted fit is concave and s
    # climbs it) and ||s|| <= 1/2 spacing, the reach of a parabola's vertex.
    damped = _trust_step(h, b, 0.5)
    step = jnp.where(ok[..., None], step, damped) * table.scale
    center = jnp.take(grid, index, axis=0)
    est = center + jnp.einsum("...j,...jd->...d", step, basis)
    return _unit(est) if directions else est
