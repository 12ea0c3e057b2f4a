"""Coarse-to-fine SRP-PHAT search for large near-field (2D/3D) and far-field grids.

An exhaustive SRP-PHAT search costs one GCC lookup per candidate and pair. A
3 m cube at 2 cm holds 150^3 = 3.4 million candidates, far too many for real
time. This module localizes on the same fine grid with a handful of thousand
lookups per frame (theory.md 1.3-1.4, ODAS SRP-PHAT-HSDA):

1. **Coarse level.** The whole search space is scanned on a coarse grid of
   spacing ``h_0``. To keep that grid from *spatially aliasing* (a peak falling
   between grid points and being missed), the GCC is band-limited to
   ``f_max(h) = alias_factor * c / (4 h)`` (near field, from
   ``||grad tau_kl|| <= 2 / c`` and the aliasing-free condition
   ``||grad tau|| h < 1 / (2 f_max)``) or ``alias_factor * c / (2 h d_max)``
   (far field, ``h`` in radians, ``d_max`` the array aperture). A
   band-limited GCC is smooth, so it is computed by a *shorter* inverse FFT
   (sampled at ``~coarse_oversample * f_max``) and its lookups touch a small
   table. ``max_filter`` optionally adds the ODAS max filter (each GCC sample
   replaced by the maximum over ``+-delta`` lags) on the coarse levels.
2. **Beams.** The ``keep`` best *local maxima* of the coarse map are kept, so
   ``keep`` distinct basins survive in a multimodal map.
3. **Finer levels.** Around each beam a small local grid of the next spacing
   (covering ``+-margin`` cells of the previous level) is evaluated with a
   wider band; each beam moves to its best point. On the last level the band
   is the user's ``band``, the lookup is the fine grid's, and the best point
   over all beams is the answer: a point *of the fine grid*, with its flat
   index, so results compare one to one with an exhaustive search.
4. **Sub-grid refinement.** The ``3^d`` fine neighbourhood of the answer is
   evaluated and fitted with :func:`vinejax.peaks.quadratic_refine`, exactly
   the refinement the exhaustive localizer applies.

Two kinds of fine grid are supported:

* **Implicit Cartesian lattices** (near field, 2D or 3D), given as
  ``(extent, resolution, center)`` with the conventions of
  :func:`vinejax.grids.near_grid_3d` (or detected when such a grid array is
  passed). The fine lattice is never materialised: the coarse lattice is a
  sub-lattice of stride ``levels[0]`` fine cells and every finer level is
  generated inside ``jit`` with static shapes as integer fine-lattice
  coordinates around the beams.
* **Explicit grids** (any ``(G, D)`` array: far-field sphere or circle grids
  such as :func:`vinejax.grids.sphere_grid`, or irregular near-field grids).
  Coarse levels are voxel subsets of the fine grid; every coarse point is
  linked to the next level's points within ``margin`` coarse spacings (ODAS
  "linking maps"), padded to a static count.

The returned callable has the contract of :func:`vinejax.srp.make_localizer`
and returns the same :class:`vinejax.srp.Estimate`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vinejax import peaks as _peaks
from vinejax import srp as _srp
from vinejax.srp import (
    Estimate,
    _check_fs,
    _gcc,
    _lag_table,
    _lookup,
    _sanitize,
    _tdoa,
    band_bins,
    frame_status,
    pair_indices,
    spectra,
)

__all__ = [
    "Lattice",
    "lattice",
    "detect_lattice",
    "default_levels",
    "level_band",
    "make_hierarchical_localizer",
]

_TARGET_COARSE = 3000  # default size of the coarse level (candidates)


# --------------------------------------------------------------------------- lattices


class Lattice(NamedTuple):
    """An implicit regular Cartesian grid (cell centres), like :func:`grids.near_grid_3d`.

    Attributes:
      counts: ``(D,)`` number of cells per axis.
      resolution: cell size in metres.
      origin: ``(D,)`` position of cell ``(0, ..., 0)`` in metres.

    Cell ``i = (i_0, ..., i_{D-1})`` lies at ``origin + resolution * i`` and has
    the flat (x-major, C order) index ``ravel_multi_index(i, counts)``, the
    order of :func:`vinejax.grids.near_grid_3d`.
    """

    counts: tuple[int, ...]
    resolution: float
    origin: tuple[float, ...]

    @property
    def dim(self) -> int:
        return len(self.counts)

    @property
    def size(self) -> int:
        return int(np.prod(self.counts))

    def points(self) -> np.ndarray:
        """Materialise the lattice: ``(G, D)`` float32 (only sensible for small lattices)."""
        axes = [
            self.origin[d] + self.resolution * np.arange(self.counts[d]) for d in range(self.dim)
        ]
        mesh = np.meshgrid(*axes, indexing="ij")
        return np.stack([m.ravel() for m in mesh], axis=-1).astype(np.float32)


def lattice(
    extent: float | Sequence[float], resolution: float, center: Sequence[float] | None, dim: int
) -> Lattice:
    """The lattice of ``grids.near_grid_2d/3d(extent, resolution, center)`` without its points.

    Args:
      extent: side length(s) in metres, scalar or ``(D,)``.
      resolution: cell size in metres.
      center: ``(D,)`` centre in metres, or None for the origin.
      dim: 2 or 3.

    Returns:
      :class:`Lattice` with ``counts = max(1, round(extent / resolution))``.
    """
    if dim not in (2, 3):
        raise ValueError(f"a near-field lattice must be 2D or 3D, got dim={dim}")
    ext = np.broadcast_to(np.asarray(extent, dtype=np.float64), (dim,)).copy()
    if not np.all(np.isfinite(ext)) or np.any(ext <= 0):
        raise ValueError(f"extent must be positive and finite (metres), got {extent!r}")
    if not np.isscalar(resolution) or not np.isfinite(resolution) or resolution <= 0:
        raise ValueError(f"resolution must be a positive number of metres, got {resolution!r}")
    ctr = np.zeros(dim) if center is None else np.asarray(center, dtype=np.float64)
    if ctr.shape != (dim,) or not np.all(np.isfinite(ctr)):
        raise ValueError(f"center must be {dim} finite coordinates (metres), got {center!r}")
    counts = np.maximum(1, np.round(ext / resolution).astype(int))
    origin = ctr - (counts - 1) / 2.0 * resolution
    return Lattice(
        tuple(int(n) for n in counts), float(resolution), tuple(float(o) for o in origin)
    )


def detect_lattice(grid, *, rtol: float = 1e-4) -> Lattice | None:
    """Recognise a grid array produced by ``near_grid_2d/3d`` (regular, x-major order).

    Args:
      grid: ``(G, D)`` positions.
      rtol: tolerance relative to the spacing.

    Returns:
      The :class:`Lattice` that reproduces ``grid`` point for point, or None.
    """
    g = np.asarray(grid, dtype=np.float64)
    if g.ndim != 2 or g.shape[1] not in (2, 3) or g.shape[0] < 2:
        return None
    dim = g.shape[1]
    axes = []
    for d in range(dim):
        u = np.unique(np.round(g[:, d], 6))
        axes.append(u)
    counts = tuple(len(a) for a in axes)
    if int(np.prod(counts)) != g.shape[0]:
        return None
    steps = np.concatenate([np.diff(a) for a in axes if len(a) > 1])
    if steps.size == 0:
        return None
    res = float(np.median(steps))
    if res <= 0 or np.max(np.abs(steps - res)) > 1e-3 * res + 1e-6:
        return None
    lat = Lattice(counts, res, tuple(float(a[0]) for a in axes))
    # exact point-for-point check on the flat order
    idx = np.rint((g - np.asarray(lat.origin)) / res).astype(np.int64)
    if np.any(idx < 0) or np.any(idx >= np.asarray(counts)):
        return None
    if np.max(np.abs(g - (np.asarray(lat.origin) + res * idx))) > max(rtol * res, 1e-6):
        return None
    if not np.array_equal(np.ravel_multi_index(idx.T, counts), np.arange(g.shape[0])):
        return None
    return lat


def default_levels(counts: Sequence[int], target: int = _TARGET_COARSE, ratio: int = 3) -> tuple:
    """Default strides (fine cells per cell, coarse to fine) for a lattice.

    The coarse stride is the smallest one whose sub-lattice has at most
    ``target`` points; the following strides divide it by about ``ratio``
    until the fine lattice (stride 1). Example: a 150^3 lattice gives
    ``(11, 4, 1)`` (14^3 = 2744 coarse points).
    """
    counts = np.asarray(counts)
    s = 1
    while int(np.prod((counts - 1) // s + 1)) > target:
        s += 1
    out = [s]
    while out[-1] > 1:
        out.append(max(1, int(round(out[-1] / ratio))))
    return tuple(out)


def _sub_lattice(counts: np.ndarray, stride: int) -> np.ndarray:
    """Integer coordinates ``(G0, D)`` of the centred stride sub-lattice (x-major)."""
    axes = []
    for n in counts:
        c0 = (n - 1) // stride + 1
        off = ((n - 1) - stride * (c0 - 1)) // 2
        axes.append(off + stride * np.arange(c0))
    mesh = np.meshgrid(*axes, indexing="ij")
    return np.stack([m.ravel() for m in mesh], axis=-1).astype(np.int32)


# --------------------------------------------------------------------------- bands


def _aperture(mics: np.ndarray) -> float:
    d = mics[:, None, :] - mics[None, :, :]
    return float(np.sqrt(np.max(np.sum(d * d, axis=-1))))


def level_band(
    spacing: float,
    field: str,
    *,
    band: tuple[float, float] | None,
    fs: float,
    aperture: float,
    alias_factor: float,
    c: float = _srp.SPEED_OF_SOUND,
) -> tuple[float, float]:
    """Band ``(fmin, fmax)`` (Hz) that keeps a grid of ``spacing`` from aliasing.

    Near field: ``fmax = alias_factor * c / (4 spacing)`` (``spacing`` in m).
    Far field: ``fmax = alias_factor * c / (2 spacing aperture)`` (``spacing``
    in radians, ``aperture`` the largest microphone distance in m). The result
    is clipped to the user ``band`` (``fmin`` is kept) and to Nyquist.

    Raises:
      ValueError: when the limit falls below the user's ``fmin``.
    """
    fmin, fmax_user = (0.0, fs / 2.0) if band is None else (float(band[0]), float(band[1]))
    if field == "near":
        limit = alias_factor * c / (4.0 * spacing)
    else:
        limit = alias_factor * c / (2.0 * spacing * max(aperture, 1e-9))
    fmax = min(fmax_user, limit, fs / 2.0)
    if fmax <= fmin:
        raise ValueError(
            f"the coarse level (spacing {spacing:.4g}) may only use frequencies below"
            f" {limit:.4g} Hz to avoid spatial aliasing, but band starts at fmin={fmin:.4g} Hz:"
            " use finer levels, a larger alias_factor, or a lower fmin"
        )
    return (fmin, fmax)


class _Level(NamedTuple):
    """Static description of one search level's GCC."""

    nfft: int  # irfft length of this level's GCC
    fs: float  # sampling rate of this level's GCC lags (Hz)
    interp: int
    bins: np.ndarray  # bins of this level's band for an FFT of length ``nfft``
    bins_full: np.ndarray  # the same band for the full frame FFT (exact method)
    band: tuple[float, float] | None
    max_filter: int


def _make_level(n, fs, band, interp, oversample, max_filter, final) -> _Level:
    full = band_bins(n, fs, band)
    if final:
        return _Level(n, fs, interp, full, full, band, 0)
    fmax = band[1]
    nl = n
    while nl % 2 == 0 and nl // 2 >= 16 and (fs * (nl // 2) / n) >= oversample * fmax:
        nl //= 2
    fsl = fs * nl / n
    bins = band_bins(nl, fsl, band)
    return _Level(nl, fsl, 1, bins, full, band, int(max_filter))


# --------------------------------------------------------------------------- evaluation


def _pair_matrix(num_mics: int, pairs: np.ndarray) -> np.ndarray:
    a = np.zeros((num_mics, pairs.shape[0]), np.float32)
    a[pairs[:, 0], np.arange(pairs.shape[0])] = 1.0
    a[pairs[:, 1], np.arange(pairs.shape[0])] = -1.0
    return a


def _max_filter(gcc, delta: int):
    """ODAS max filter: each lag replaced by the max over ``+-delta`` lags (circular)."""
    if delta <= 0:
        return gcc
    out = gcc
    for s in range(1, delta + 1):
        out = jnp.maximum(out, jnp.maximum(jnp.roll(gcc, s, axis=-1), jnp.roll(gcc, -s, axis=-1)))
    return out


class _Evaluator:
    """Builds per-level GCCs and evaluates candidate maps (fast or exact method)."""

    def __init__(self, mics, field, c, method, n, levels: list[_Level], fs):
        self.mics_np = np.asarray(mics, np.float32)
        self.mics = jnp.asarray(self.mics_np)
        self.field = field
        self.c = float(c)
        self.method = method
        self.n = n
        self.fs = fs
        self.levels = levels
        self.pairs = pair_indices(self.mics_np.shape[0])
        self.pmat = jnp.asarray(_pair_matrix(self.mics_np.shape[0], self.pairs))
        # far field: tdoa_kl = -u . (r_k - r_l) / c
        self.baselines = jnp.asarray(
            -(self.mics_np.T @ _pair_matrix(len(self.mics_np), self.pairs))
        )

    def gccs(self, spec):
        """Per-level GCC tables ``(P, nfft_l * interp_l)`` from one frame's spectra (M, F)."""
        if self.method == "exact":
            return [None] * len(self.levels)
        out = []
        for lv in self.levels:
            s = spec[..., : lv.nfft // 2 + 1]
            g = _gcc(s, self.pairs, lv.bins, lv.nfft, lv.interp)
            out.append(_max_filter(g, lv.max_filter))
        return out

    def tdoa(self, pts):
        """Pair TDOAs ``(G, P)`` in seconds for candidates ``pts (G, D)``.

        Same values as :func:`vinejax.srp._tdoa`; the distances are summed one
        coordinate at a time, which XLA:CPU runs ~10x faster than a reduction
        over a trailing axis of length 3.
        """
        if self.field == "far":
            return jnp.dot(pts, self.baselines, precision="highest") / self.c
        d2 = 0.0
        for k in range(pts.shape[-1]):
            d2 = d2 + (pts[:, k : k + 1] - self.mics[None, :, k]) ** 2
        tau = jnp.sqrt(d2 + 1e-12) / self.c
        return jnp.dot(tau, self.pmat, precision="highest")

    def static_table(self, pts, level: int):
        """Lag table of a fixed candidate set (built once, outside the hot path)."""
        lv = self.levels[level]
        tdoa = _tdoa(self.mics, jnp.asarray(pts), self.field, self.c, self.pairs)
        return jax.jit(_lag_table, static_argnums=(1, 2, 3))(
            tdoa, lv.fs, lv.interp, lv.interp * lv.nfft
        )

    def table(self, pts, level: int):
        lv = self.levels[level]
        return _lag_table(self.tdoa(pts), lv.fs, lv.interp, lv.interp * lv.nfft)

    def evaluate(self, spec, gcc, pts, level: int, table=None):
        """Map ``(G,)`` of one frame at ``pts (G, D)`` with level ``level``'s band."""
        lv = self.levels[level]
        if self.method == "exact":
            return _srp._exact_map(
                spec, self.mics, pts, self.fs, self.n, lv.bins_full, self.field, self.c, 2048
            )
        if table is None:
            table = self.table(pts, level)
        return _lookup(gcc, *table)


def _climb(patch_best, centers, values, done, steps: int):
    """Hill-climb every beam until it sits on the maximum of its own patch.

    ``patch_best(centers) -> (argmax of each beam's patch, its value)``; a beam is
    done when the argmax of the patch around it is itself (a local maximum over
    the whole patch). At most ``steps`` patch evaluations per beam in total
    (counting the one that produced ``centers``).
    """
    if steps <= 1:
        return centers, values

    def same(a, b):
        return jnp.all(a == b, axis=-1) if a.ndim > 1 else a == b

    def cond(state):
        i, _, _, d = state
        return (i < steps) & ~jnp.all(d)

    def body(state):
        i, ctr, val, d = state
        new, nval = patch_best(ctr)
        keep = d[:, None] if ctr.ndim > 1 else d
        return (
            i + 1,
            jnp.where(keep, ctr, new),
            jnp.where(d, val, jnp.maximum(val, nval)),
            d | same(new, ctr),
        )

    _, centers, values, _ = jax.lax.while_loop(cond, body, (1, centers, values, done))
    return centers, values


def _select_peaks(cand, m, patch_shape, k: int):
    """The ``k`` best distinct local maxima of ``K`` lattice patches.

    Args:
      cand: ``(K, A, D)`` integer lattice coordinates of the patch points.
      m: ``(K, A)`` map values.
      patch_shape: the ``D``-dimensional shape of one patch (``prod = A``).
      k: number of maxima to return.

    Returns:
      ``(centers (k, D), values (k,))``; a point is a local maximum when it is
      >= its ``3^D`` neighbours inside its patch; duplicates (overlapping
      patches) are skipped.
    """
    kk = m.shape[0]
    mm = m.reshape(kk, *patch_shape)
    window = (1,) + (3,) * len(patch_shape)
    pooled = jax.lax.reduce_window(
        mm, -jnp.inf, jax.lax.max, window, (1,) * len(window), "SAME"
    ).reshape(kk, -1)
    score = jnp.where(m >= pooled, m, -jnp.inf).reshape(-1)
    flat = cand.reshape(-1, cand.shape[-1])
    n_top = min(3 * k, score.shape[0])
    vals, idx = jax.lax.top_k(score, n_top)
    pts = flat[idx]  # (n_top, D)
    same = jnp.all(pts[:, None, :] == pts[None, :, :], axis=-1)
    earlier = jnp.tril(same, k=-1).any(axis=1)  # a better copy exists
    vals = jnp.where(earlier, -jnp.inf, vals)
    v, j = jax.lax.top_k(vals, k)
    # if fewer than k distinct maxima exist, fall back to the best one
    ok = jnp.isfinite(v)
    j = jnp.where(ok, j, 0)
    return pts[j], jnp.where(ok, v, vals[0])


def _local_peaks_lattice(m, shape):
    """Mask of points that are >= all their ``3^D`` neighbours on a lattice map."""
    mm = m.reshape(shape)
    window = (3,) * len(shape)
    pooled = jax.lax.reduce_window(
        mm, -jnp.inf, jax.lax.max, window, (1,) * len(shape), "SAME"
    ).reshape(-1)
    return m >= pooled


def _refine(values, pts, pinv, basis, scale, field):
    """Quadratic sub-grid fit of one frame with :func:`vinejax.peaks.quadratic_refine`.

    ``values (K,)`` are the map at ``pts (K, D)`` (the argmax first, then its
    neighbours in the order of its :func:`peaks.refine_table` row), ``pinv (p,
    K)`` and ``basis (d, D)`` that row's fit tables.
    """
    k = pts.shape[0]
    table = _peaks.RefineTable(jnp.arange(k, dtype=jnp.int32)[None], pinv[None], basis[None], scale)
    return _peaks.quadratic_refine(values, pts, jnp.int32(0), table, directions=(field == "far"))


# --------------------------------------------------------------------------- explicit grids


def _voxel_subset(points: np.ndarray, target: int) -> np.ndarray:
    """Indices of about ``target`` points, one per voxel (the one nearest the voxel centre)."""
    g = points.astype(np.float64)
    lo, hi = g.min(axis=0), g.max(axis=0)
    span = float(np.max(hi - lo)) or 1.0
    a, b = span / 1e4, span  # voxel size bracket: many points .. one point

    def subset(h):
        key = np.floor((g - lo) / h).astype(np.int64)
        ctr = lo + (key + 0.5) * h
        dist = np.sum((g - ctr) ** 2, axis=1)
        _, inv = np.unique(key, axis=0, return_inverse=True)
        inv = inv.ravel()
        order = np.lexsort((dist, inv))
        first = np.ones(order.size, bool)
        first[1:] = inv[order][1:] != inv[order][:-1]
        return np.sort(order[first])

    best = subset(b)
    for _ in range(40):
        h = math.sqrt(a * b)
        s = subset(h)
        if s.size > target:
            a = h
        else:
            b, best = h, s
        if b / a < 1.02:
            break
    return best


def _spacing(points: np.ndarray) -> float:
    from vinejax.grids import grid_resolution

    return grid_resolution(points) if points.shape[0] >= 2 else 1.0


def _links(parent: np.ndarray, child: np.ndarray, radius: float) -> np.ndarray:
    """``(Gp, C)`` child indices within ``radius`` of each parent (padded by repetition)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(child)
    lists = tree.query_ball_point(parent, r=radius)
    _, nearest = tree.query(parent, k=1)
    width = max(1, max(len(x) for x in lists))
    out = np.empty((parent.shape[0], width), np.int32)
    for i, lst in enumerate(lists):
        lst = list(lst) or [int(nearest[i])]
        out[i, : len(lst)] = lst
        out[i, len(lst) :] = lst[0]
    return out


# --------------------------------------------------------------------------- public API


def _check_int_seq(name, value, *, decreasing: bool):
    try:
        vals = tuple(int(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a sequence of integers, got {value!r}") from None
    if any(int(v) != v for v in value) or not vals or min(vals) < 1:
        raise ValueError(f"{name} must be positive integers, got {value!r}")
    diffs = np.diff(vals)
    if (decreasing and np.any(diffs >= 0)) or (not decreasing and np.any(diffs <= 0)):
        order = "decreasing" if decreasing else "increasing"
        raise ValueError(f"{name} must be strictly {order} (coarse to fine), got {value!r}")
    return vals


def make_hierarchical_localizer(
    mics,
    grid,
    fs: float,
    *,
    frame_len: int = 2048,
    field: str = "near",
    method: str = "fast",
    band: tuple[float, float] | str | None = "auto",
    c: float = _srp.SPEED_OF_SOUND,
    interp: int = 1,
    refine: bool = True,
    return_map: bool = False,
    levels: Sequence[int] | None = None,
    keep: int = 4,
    margin: float = 1.0,
    alias_factor: float = 2.0,
    coarse_oversample: float = 8.0,
    max_filter: int = 0,
    climb: int = 4,
    climb_radius: int | None = None,
) -> Callable[[jax.Array], Estimate]:
    """Build a jitted coarse-to-fine localizer (same contract as :func:`srp.make_localizer`).

    Args:
      mics: ``(M, D)`` microphone positions in metres, ``D`` in {2, 3}.
      grid: the fine grid. Near field: a :class:`Lattice`, a tuple
        ``(extent, resolution, center)`` as for :func:`vinejax.grids.near_grid_3d`
        (never materialised), or a ``(G, D)`` array (a regular lattice array is
        recognised and treated implicitly; any other array is searched as an
        explicit grid). Far field: ``(G, D)`` unit vectors (e.g.
        :func:`vinejax.grids.sphere_grid` or ``azimuth_grid``).
      fs: sample rate in Hz.
      frame_len: samples per frame ``N`` the localizer will be called with.
      field: ``"near"`` or ``"far"``.
      method: ``"fast"`` (GCC lookup) or ``"exact"`` (frequency-domain steering
        on every level).
      band: ``(fmin, fmax)`` in Hz, None (all bins) or ``"auto"`` (the fine
        grid's aliasing-free band, :func:`vinejax.srp.auto_band`) for the *fine*
        level, exactly as in the exhaustive search; coarse levels use ``fmin``
        and their own aliasing limit (:func:`level_band`).
      c: speed of sound in m/s.
      interp: lag oversampling of the fine level's GCC (fast method).
      refine: quadratic sub-grid refinement around the fine maximum.
      return_map: not available (the fine map is never computed); must be False.
      levels: lattice: strides in fine cells, strictly decreasing, ending in 1,
        e.g. ``(11, 4, 1)``; explicit grid: numbers of points per level,
        strictly increasing, ending in ``G``, e.g. ``(300, 2000)``. Default:
        :func:`default_levels` (coarse level of about 3000 points, ratio 3).
      keep: number of coarse local maxima followed to the fine level (beams).
      margin: half-width of each finer level's local grid, in cells of the
        previous level.
      alias_factor: multiplies the aliasing-free band limit of the coarse
        levels (1 = the sufficient condition of theory.md 1.4; the default 2
        is looser: the condition assumes the worst-case TDOA gradient for every
        pair at once).
      coarse_oversample: coarse GCCs are computed by a shortened inverse FFT at
        a rate of at least this many times their band limit.
      max_filter: ODAS max filter half-width (lags of the level's GCC) applied
        on the coarse levels; 0 disables it.
      climb: on every finer level, a beam whose patch maximum is not the patch
        centre is re-centred there and its patch evaluated again, up to
        ``climb`` patches per beam and level (1 disables the hill climb). This
        follows peaks that the coarser, band-limited level placed a few cells
        off (elongated near-field peaks of small arrays).
      climb_radius: half-width, in steps of the level's spacing, of the patches
        evaluated while climbing; None: the same patch as the first one.

    Returns:
      ``f(frames (..., M, N)) -> Estimate`` with ``estimate (..., D)`` (a fine
      grid point, refined), ``index (...,)`` the flat fine-grid index (x-major
      for lattices, as :func:`grids.near_grid_3d`), ``power`` the fine-level
      map value there, ``valid`` / ``status`` as in :func:`srp.make_localizer`,
      ``map=None``. ``f.jitted`` is the raw jitted function, ``f.levels`` the
      strides or sizes used, ``f.bands`` the band of every level and
      ``f.candidates`` the number of map evaluations per frame.
    """
    mics_np = np.asarray(mics, dtype=np.float32)
    if mics_np.ndim != 2 or mics_np.shape[1] not in (2, 3) or mics_np.shape[0] < 2:
        raise ValueError(
            f"mics must have shape (M, 2) or (M, 3) with M >= 2 (metres), got {mics_np.shape}"
        )
    if not np.all(np.isfinite(mics_np)):
        raise ValueError("mics contains NaN or inf")
    dim = mics_np.shape[1]
    _check_fs(fs)
    fs = float(fs)
    if field not in _srp.FIELDS:
        raise ValueError(f"field must be 'near' or 'far', got {field!r}")
    if method not in _srp.METHODS:
        raise ValueError(f"method must be 'fast' or 'exact', got {method!r}")
    if int(frame_len) != frame_len or frame_len < 4:
        raise ValueError(f"frame_len must be an integer >= 4, got {frame_len!r}")
    if int(interp) != interp or interp < 1:
        raise ValueError(f"interp must be a positive integer, got {interp!r}")
    if return_map:
        raise ValueError(
            "return_map=True is not available with the coarse-to-fine search (the fine map is"
            " never computed): use the exhaustive make_localizer on an explicit grid"
        )
    if int(keep) != keep or keep < 1:
        raise ValueError(f"keep must be a positive integer (beams), got {keep!r}")
    for name, v in (("margin", margin), ("alias_factor", alias_factor)):
        if not np.isscalar(v) or not np.isfinite(v) or v <= 0:
            raise ValueError(f"{name} must be a positive number, got {v!r}")
    if not np.isscalar(coarse_oversample) or not coarse_oversample >= 2:
        raise ValueError(f"coarse_oversample must be a number >= 2, got {coarse_oversample!r}")
    if int(climb) != climb or climb < 1:
        raise ValueError(f"climb must be an integer >= 1 (patches per level), got {climb!r}")
    if climb_radius is not None and (int(climb_radius) != climb_radius or climb_radius < 1):
        raise ValueError(f"climb_radius must be None or an integer >= 1, got {climb_radius!r}")
    if int(max_filter) != max_filter or max_filter < 0:
        raise ValueError(f"max_filter must be a non-negative integer (lags), got {max_filter!r}")
    n = int(frame_len)
    keep = int(keep)
    c = float(c)
    if isinstance(band, str) and band != "auto":
        raise ValueError(f"band must be None, 'auto' or (fmin, fmax) in Hz, got {band!r}")
    if band is not None and not isinstance(band, str):
        band = tuple(float(b) for b in band)
        band_bins(n, fs, band)  # validates the band

    lat = None
    pts = None
    if isinstance(grid, Lattice):
        lat = grid
    elif isinstance(grid, tuple) and len(grid) == 3 and np.ndim(grid[1]) == 0:
        lat = lattice(grid[0], grid[1], grid[2], dim)
    else:
        pts = np.asarray(grid, dtype=np.float32)
        if pts.ndim != 2 or pts.shape[1] != dim:
            raise ValueError(
                f"grid must be a (G, {dim}) array, a Lattice or (extent, resolution, center),"
                f" got shape {pts.shape}"
            )
        if pts.shape[0] == 0:
            raise ValueError("grid is empty (G = 0): give at least one candidate")
        if not np.all(np.isfinite(pts)):
            raise ValueError("grid contains NaN or inf")
        if field == "near":
            lat = detect_lattice(pts)
    if lat is not None:
        if field != "near":
            raise ValueError("a Cartesian lattice grid needs field='near' (positions in metres)")
        if lat.dim != dim:
            raise ValueError(
                f"grid lattice is {lat.dim}D but mics are {dim}D: give a {dim}D lattice"
            )
        if lat.size >= 2**31:
            raise ValueError(f"grid has {lat.size} cells, more than int32 indices allow")
        return _lattice_localizer(
            mics_np,
            lat,
            fs,
            n,
            field,
            method,
            band,
            c,
            interp,
            refine,
            levels,
            keep,
            margin,
            alias_factor,
            coarse_oversample,
            max_filter,
            int(climb),
            climb_radius,
        )
    if field == "far":
        norms = np.linalg.norm(pts, axis=1)
        if np.max(np.abs(norms - 1)) > 1e-3:
            raise ValueError("far-field grid must hold unit vectors (normalise the directions)")
    return _explicit_localizer(
        mics_np,
        pts,
        fs,
        n,
        field,
        method,
        band,
        c,
        interp,
        refine,
        levels,
        keep,
        margin,
        alias_factor,
        coarse_oversample,
        max_filter,
        int(climb),
        climb_radius,
    )


def _level_descs(
    spacings, field, n, fs, band, interp, aperture, alias_factor, oversample, max_filter, c
):
    out, bands = [], []
    for i, h in enumerate(spacings):
        final = i == len(spacings) - 1
        b = (
            band
            if final
            else level_band(
                h, field, band=band, fs=fs, aperture=aperture, alias_factor=alias_factor, c=c
            )
        )
        out.append(_make_level(n, fs, b, interp, oversample, max_filter, final))
        bands.append(b)
    return out, bands


def _wrap(one, m_count: int, n: int, info: dict) -> Callable[[jax.Array], Estimate]:
    """Batch a per-frame search ``one(spec (M, F)) -> (index, estimate, power)``."""

    @jax.jit
    def run(frames):
        status = frame_status(frames)
        spec = spectra(_sanitize(frames).astype(jnp.float32))
        batch = spec.shape[:-2]
        flat = spec.reshape(-1, *spec.shape[-2:])
        idx, est, power = jax.vmap(one)(flat)
        idx = idx.reshape(batch)
        est = est.reshape(*batch, est.shape[-1])
        power = power.reshape(batch)
        valid = status == 0
        return Estimate(
            jnp.where(valid[..., None], est, 0.0),
            idx,
            jnp.where(valid, power, 0.0),
            valid,
            status,
            None,
        )

    def localizer(frames) -> Estimate:
        frames = jnp.asarray(frames)
        _srp._check_frames(frames)
        if frames.shape[-2] != m_count:
            raise ValueError(
                f"frames have {frames.shape[-2]} channels but the localizer was built for"
                f" {m_count} microphones"
            )
        if frames.shape[-1] != n:
            raise ValueError(
                f"frames have {frames.shape[-1]} samples but the localizer was built for"
                f" frame_len={n}"
            )
        return run(frames)

    localizer.jitted = run
    for k, v in info.items():
        setattr(localizer, k, v)
    return localizer


def _lattice_localizer(
    mics,
    lat,
    fs,
    n,
    field,
    method,
    band,
    c,
    interp,
    refine,
    levels,
    keep,
    margin,
    alias_factor,
    oversample,
    max_filter,
    climb,
    climb_radius,
):
    counts = np.asarray(lat.counts)
    dim = lat.dim
    if levels is None:
        strides = default_levels(counts)
    else:
        strides = _check_int_seq("levels", levels, decreasing=True)
        if strides[-1] != 1:
            raise ValueError(
                f"levels (strides in fine cells) must end with 1, the fine grid, got {levels!r}"
            )
    res = lat.resolution
    # the 3^D neighbourhood of a fine cell, used for "auto" band and the refinement
    ref = np.stack([m.ravel() for m in np.meshgrid(*([np.arange(-1, 2)] * dim), indexing="ij")], -1)
    band = _srp._resolve_band(band, ref * res, mics, field, fs, c)
    band_bins(n, fs, band)
    descs, bands = _level_descs(
        [s * res for s in strides],
        field,
        n,
        fs,
        band,
        interp,
        _aperture(mics),
        alias_factor,
        oversample,
        max_filter,
        c,
    )
    ev = _Evaluator(mics, field, c, method, n, descs, fs)
    origin = jnp.asarray(lat.origin, jnp.float32)
    hi = jnp.asarray(counts - 1, jnp.int32)
    coarse_int = _sub_lattice(counts, strides[0])
    coarse_shape = tuple(int(x) for x in (counts - 1) // strides[0] + 1)
    coarse_pts = jnp.asarray(lat.origin, jnp.float32) + jnp.float32(res) * coarse_int
    table0 = None if method == "exact" else ev.static_table(coarse_pts, 0)
    coarse_int = jnp.asarray(coarse_int)
    k0 = min(keep, coarse_int.shape[0])

    def cube(r, step):
        ax = step * np.arange(-r, r + 1)
        mesh = np.meshgrid(*([ax] * dim), indexing="ij")
        return jnp.asarray(np.stack([m.ravel() for m in mesh], -1), jnp.int32)

    offsets, climb_offsets, patch_shapes = [], [], []
    for l in range(1, len(strides)):
        r = int(math.ceil(margin * strides[l - 1] / strides[l] - 1e-9))
        offsets.append(cube(r, strides[l]))
        patch_shapes.append((2 * r + 1,) * dim)
        climb_offsets.append(cube(r if climb_radius is None else climb_radius, strides[l]))
    rtable = _peaks.refine_table(ref * res) if refine else None
    do_refine = rtable is not None and lat.size >= rtable.neighbors.shape[1]
    if do_refine:
        centre = int(np.nonzero(np.all(ref == 0, axis=1))[0][0])
        ref_nb = np.asarray(rtable.neighbors[centre])
        ref = jnp.asarray(ref[ref_nb], jnp.int32)  # centre first, in the fit's order
        ref_pinv, ref_basis = rtable.pinv[centre], rtable.basis[centre]
        lo_pos = jnp.asarray(lat.origin, jnp.float32)
        hi_pos = lo_pos + jnp.float32(res) * jnp.asarray(counts - 1, jnp.float32)
    flat_strides = jnp.asarray([int(np.prod(counts[d + 1 :])) for d in range(dim)], jnp.int32)
    last = len(strides) - 1

    def position(ints):
        return origin + jnp.float32(res) * ints.astype(jnp.float32)

    def one(spec):
        gccs = ev.gccs(spec)
        m0 = ev.evaluate(spec, gccs[0], coarse_pts, 0, table0)
        if last == 0:
            j = jnp.argmax(m0)
            best, power = coarse_int[j], m0[j]
        else:
            peaks = _local_peaks_lattice(m0, coarse_shape)
            _, sel = jax.lax.top_k(jnp.where(peaks, m0, -jnp.inf), k0)
            centers = coarse_int[sel]  # (K, D)
            for l in range(1, last + 1):

                def patch_eval(ctr, offs, l=l):
                    cand = jnp.clip(ctr[:, None, :] + offs[None], 0, hi)  # (K, A, D)
                    m = ev.evaluate(spec, gccs[l], position(cand.reshape(-1, dim)), l)
                    return cand, m.reshape(cand.shape[:2])

                def patch_best(ctr, offs, pe=patch_eval):
                    cand, m = pe(ctr, offs)
                    j = jnp.argmax(m, axis=1)
                    new = jnp.take_along_axis(cand, j[:, None, None], axis=1)[:, 0]
                    return new, jnp.max(m, axis=1)

                # the K best local maxima over all first patches become the beams
                cand, m = patch_eval(centers, offsets[l - 1])
                centers, val = _select_peaks(cand, m, patch_shapes[l - 1], k0)
                done = jnp.zeros(centers.shape[:1], bool)
                centers, val = _climb(
                    lambda c, o=climb_offsets[l - 1], pb=patch_best: pb(c, o),
                    centers,
                    val,
                    done,
                    climb,
                )
            j = jnp.argmax(val)
            best, power = centers[j], val[j]
        index = jnp.sum(best * flat_strides).astype(jnp.int32)
        if do_refine:
            # the neighbourhood may reach one cell outside the box (the map exists
            # there); the refined estimate is clamped back into the box
            nb = position(best[None, :] + ref)
            vals = ev.evaluate(spec, gccs[last], nb, last)
            est = _refine(vals, nb, ref_pinv, ref_basis, rtable.scale, field)
            est = jnp.clip(est, lo_pos, hi_pos)
        else:
            est = position(best)
        return index, est, power

    cand = coarse_int.shape[0] + sum(k0 * o.shape[0] for o in offsets)
    info = dict(
        levels=tuple(strides),
        bands=tuple(bands),
        candidates=int(cand + (ref.shape[0] if do_refine else 0)),
        grid_size=lat.size,
        lattice=lat,
        coarse_grid=np.asarray(coarse_pts),
    )
    return _wrap(one, mics.shape[0], n, info)


def _explicit_localizer(
    mics,
    pts,
    fs,
    n,
    field,
    method,
    band,
    c,
    interp,
    refine,
    levels,
    keep,
    margin,
    alias_factor,
    oversample,
    max_filter,
    climb,
    climb_radius,
):
    g = pts.shape[0]
    d_local = pts.shape[1] - (1 if field == "far" else 0)
    if levels is None:
        sizes = [g]
        while len(sizes) == 1 or sizes[0] > _TARGET_COARSE:
            nxt = int(math.ceil(sizes[0] / 3**d_local))
            if nxt < 8:
                break
            sizes.insert(0, nxt)
        sizes = tuple(sizes)
    else:
        sizes = _check_int_seq("levels", levels, decreasing=False)
        if sizes[-1] != g:
            raise ValueError(
                f"levels (points per level) must end with the fine grid size G={g}, got {levels!r}"
            )
    band = _srp._resolve_band(band, pts, mics, field, fs, c)
    band_bins(n, fs, band)
    subsets = [_voxel_subset(pts, s) for s in sizes[:-1]] + [np.arange(g)]
    level_pts = [pts[s] for s in subsets]
    spacings = [_spacing(p) for p in level_pts]
    descs, bands = _level_descs(
        spacings,
        field,
        n,
        fs,
        band,
        interp,
        _aperture(mics),
        alias_factor,
        oversample,
        max_filter,
        c,
    )
    ev = _Evaluator(mics, field, c, method, n, descs, fs)
    scale = margin * math.sqrt(d_local)
    links = [
        jnp.asarray(_links(level_pts[l - 1], level_pts[l], scale * spacings[l - 1]))
        for l in range(1, len(sizes))
    ]
    self_links = [
        jnp.asarray(
            _links(
                level_pts[l],
                level_pts[l],
                scale * spacings[l - 1]
                if climb_radius is None
                else (climb_radius + 0.5) * spacings[l],
            )
        )
        for l in range(1, len(sizes))
    ]
    jpts = [jnp.asarray(p) for p in level_pts]
    coarse = jpts[0]
    table0 = None if method == "exact" else ev.static_table(coarse, 0)
    k0 = min(keep, coarse.shape[0])
    rtable = _peaks.refine_table(pts, directions=(field == "far")) if refine else None
    do_refine = rtable is not None
    if len(sizes) > 1 and coarse.shape[0] > 1:
        from scipy.spatial import cKDTree

        k_nb = min(3**d_local, coarse.shape[0])
        _, nb0 = cKDTree(level_pts[0]).query(level_pts[0], k=k_nb)
        nbr0 = jnp.asarray(np.asarray(nb0, np.int32).reshape(-1, k_nb)[:, 1:])
    else:
        nbr0 = None
    # level l's subset indices map beams back to fine-grid indices at the end
    last = len(sizes) - 1

    def one(spec):
        gccs = ev.gccs(spec)
        m0 = ev.evaluate(spec, gccs[0], coarse, 0, table0)
        if last == 0:
            best = jnp.argmax(m0).astype(jnp.int32)
            power = m0[best]
        else:
            if nbr0 is not None:
                peaks = m0 >= jnp.max(m0[nbr0], axis=1)
                m0 = jnp.where(peaks, m0, -jnp.inf)
            _, beams = jax.lax.top_k(m0, k0)  # indices into level 0
            for l in range(1, last + 1):

                def patch_best(cand, l=l):
                    m = ev.evaluate(spec, gccs[l], jpts[l][cand.reshape(-1)], l)
                    m = m.reshape(cand.shape)
                    j = jnp.argmax(m, axis=1)
                    return jnp.take_along_axis(cand, j[:, None], 1)[:, 0], jnp.max(m, axis=1)

                beams, val = patch_best(links[l - 1][beams])  # (K,) indices into level l
                done = jnp.zeros(beams.shape, bool)
                beams, val = _climb(
                    lambda b, l=l, pb=patch_best: pb(self_links[l - 1][b]), beams, val, done, climb
                )
            j = jnp.argmax(val)
            best, power = beams[j].astype(jnp.int32), val[j]
        fine = jpts[last]
        if do_refine:
            nb = fine[rtable.neighbors[best]]
            vals = ev.evaluate(spec, gccs[last], nb, last)
            est = _refine(vals, nb, rtable.pinv[best], rtable.basis[best], rtable.scale, field)
        else:
            est = fine[best]
        return best, est, power

    cand = sizes[0] + sum(k0 * lk.shape[1] for lk in links)
    info = dict(
        levels=tuple(sizes),
        bands=tuple(bands),
        candidates=int(cand + (rtable.neighbors.shape[1] if do_refine else 0)),
        grid_size=g,
        lattice=None,
        coarse_grid=np.asarray(coarse),
    )
    return _wrap(one, mics.shape[0], n, info)
