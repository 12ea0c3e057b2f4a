"""Candidate grids for SRP-PHAT: near-field Cartesian points and far-field directions.

Every grid is a plain ``(G, D)`` float32 array so it can be passed to the SRP
functions, traced, vmapped or sliced. Near-field grids hold positions in metres;
far-field grids hold unit vectors pointing from the array towards the source.
Azimuth is measured from +x counter-clockwise (the paper's convention), elevation
from the xy-plane towards +z.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = [
    "near_grid_2d",
    "near_grid_3d",
    "azimuth_grid",
    "sphere_grid",
    "direction",
    "azimuth_of",
    "elevation_of",
    "grid_resolution",
    "lattice_axes",
    "MAX_GRID_POINTS",
    "MAX_EXHAUSTIVE_POINTS",
    "cartesian_count",
    "check_grid_size",
    "DEFAULT_NEAR",
    "DEFAULT_AZIMUTH_STEP_DEG",
    "DEFAULT_SPHERE_POINTS",
    "default_grid_spec",
    "default_grid",
]

#: the paper's candidate grids, the one definition every entry point uses: near field
#: ``(extent, resolution)`` in metres by dimension (3 m x 3 m at 5 cm, a 3 m cube at 10 cm),
#: far field a 1-degree azimuth circle (2D) or 2000 sphere directions (3D)
DEFAULT_NEAR = {2: (3.0, 0.05), 3: (3.0, 0.10)}
DEFAULT_AZIMUTH_STEP_DEG = 1.0
DEFAULT_SPHERE_POINTS = 2000

#: largest grid any constructor here materializes (20 M points = 240 MB in 3D float32);
#: beyond it the candidates alone outgrow a laptop, and no search finishes in minutes.
MAX_GRID_POINTS = 20_000_000

#: largest grid an exhaustive search takes (a command refuses more): 1 M points x 10
#: pairs is ~1.1 GB of lag tables and maps and ~25 ms a frame on one core; the
#: coarse-to-fine search visits a few thousand of them instead.
MAX_EXHAUSTIVE_POINTS = 1_000_000

#: measured cost of the fast exhaustive search on one core (``benchmarks/bench_srp.py``:
#: 85 us a frame for 3600 points and 10 pairs), seconds per point and pair
SECONDS_PER_POINT_PAIR = 85e-6 / (3600 * 10)
#: frames mapped per batch by :func:`vinejax.localize` (its ``batch=256``)
_BATCH = 256


def _as_extent(extent: float | Sequence[float], dim: int, name: str = "extent") -> np.ndarray:
    ext = np.broadcast_to(np.asarray(extent, dtype=np.float64), (dim,)).copy()
    if not np.all(np.isfinite(ext)) or np.any(ext <= 0):
        raise ValueError(f"{name} must be positive and finite (metres), got {extent!r}")
    return ext


def _cartesian(extent, resolution: float, center, dim: int) -> np.ndarray:
    ext = _as_extent(extent, dim)
    if not np.isfinite(resolution) or resolution <= 0:
        raise ValueError(f"resolution must be a positive number of metres, got {resolution!r}")
    ctr = np.zeros(dim) if center is None else np.asarray(center, dtype=np.float64)
    if ctr.shape != (dim,) or not np.all(np.isfinite(ctr)):
        raise ValueError(f"center must be {dim} finite coordinates, got {center!r}")
    n_points = cartesian_count(ext, resolution, dim)
    if n_points > MAX_GRID_POINTS:
        raise ValueError(
            f"a {' x '.join(f'{e:g}' for e in ext)} m grid at {resolution:g} m has"
            f" {n_points:,} points, more than the {MAX_GRID_POINTS:,} that fit in memory and"
            " time: use a coarser resolution or a smaller extent"
        )
    counts = np.maximum(1, np.round(ext / resolution).astype(int))
    axes = [
        ctr[d] + (np.arange(counts[d]) - (counts[d] - 1) / 2.0) * resolution for d in range(dim)
    ]
    mesh = np.meshgrid(*axes, indexing="ij")
    return np.stack([m.ravel() for m in mesh], axis=-1).astype(np.float32)


def near_grid_2d(
    extent: float | Sequence[float] = 3.0,
    resolution: float = 0.05,
    center: Sequence[float] | None = None,
) -> np.ndarray:
    """Cell centres of a planar Cartesian grid.

    The paper's default (3 m x 3 m at 5 cm, centred on the array) gives 60 x 60 =
    3600 points.

    Args:
      extent: side length in metres, a scalar or ``(wx, wy)``.
      resolution: cell size in metres.
      center: ``(2,)`` centre of the grid in metres (default origin).

    Returns:
      ``(G, 2)`` float32 positions, x-major order (``G = nx * ny``).
    """
    return _cartesian(extent, resolution, center, 2)


def near_grid_3d(
    extent: float | Sequence[float] = 3.0,
    resolution: float = 0.05,
    center: Sequence[float] | None = None,
) -> np.ndarray:
    """Cell centres of a volumetric Cartesian grid, ``(G, 3)`` float32 (x-major order)."""
    return _cartesian(extent, resolution, center, 3)


def direction(azimuth, elevation=None) -> np.ndarray:
    """Unit vector(s) for azimuth (and elevation), radians.

    Args:
      azimuth: ``(...)`` radians from +x, counter-clockwise.
      elevation: ``(...)`` radians above the xy-plane, or None for 2D vectors.

    Returns:
      ``(..., 2)`` if ``elevation`` is None, else ``(..., 3)``.
    """
    az = np.asarray(azimuth, dtype=np.float64)
    if elevation is None:
        return np.stack([np.cos(az), np.sin(az)], axis=-1)
    el = np.asarray(elevation, dtype=np.float64)
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)


def azimuth_grid(step_deg: float = 1.0) -> np.ndarray:
    """Far-field azimuth circle: ``(G, 2)`` float32 unit vectors at 0, step, ... < 360 degrees."""
    if not np.isfinite(step_deg) or step_deg <= 0 or step_deg > 180:
        raise ValueError(f"step_deg must be in (0, 180] degrees, got {step_deg!r}")
    n = int(round(360.0 / step_deg))
    az = np.arange(n) * (2 * np.pi / n)
    return direction(az).astype(np.float32)


def sphere_grid(n: int = 2000, *, hemisphere: bool = False) -> np.ndarray:
    """Quasi-uniform directions on the unit sphere (Fibonacci lattice).

    Args:
      n: number of directions (on the whole sphere; half of them if ``hemisphere``).
      hemisphere: keep only directions with elevation >= 0.

    Returns:
      ``(G, 3)`` float32 unit vectors. Mean nearest-neighbour spacing is about
      ``sqrt(4 pi / n)`` radians.
    """
    if int(n) != n or n < 2:
        raise ValueError(f"n must be an integer >= 2, got {n!r}")
    if n > MAX_GRID_POINTS:
        raise ValueError(f"n must be at most {MAX_GRID_POINTS:,} directions, got {n:,}")
    n = int(n)
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    golden = np.pi * (3.0 - np.sqrt(5.0))
    phi = golden * i
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
    u = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)
    if hemisphere:
        u = u[u[:, 2] >= 0]
    return u.astype(np.float32)


def azimuth_of(u) -> np.ndarray:
    """Azimuth in radians, in (-pi, pi], of vectors ``(..., 2|3)``."""
    u = np.asarray(u)
    return np.arctan2(u[..., 1], u[..., 0])


def elevation_of(u) -> np.ndarray:
    """Elevation in radians of 3D vectors ``(..., 3)``."""
    u = np.asarray(u, dtype=np.float64)
    return np.arctan2(u[..., 2], np.hypot(u[..., 0], u[..., 1]))


def lattice_axes(grid, *, rtol: float = 1e-4) -> list[np.ndarray] | None:
    """The axes of a regular Cartesian grid, or None if ``grid`` is not one.

    A grid is regular when it is the full product of evenly spaced axes in
    x-major (``meshgrid(..., indexing="ij")``) order, as :func:`near_grid_2d` and
    :func:`near_grid_3d` build it, point for point within ``rtol`` of the spacing.
    Regular grids get exact neighbour structure by index arithmetic (no k-d
    tree); :func:`vinejax.srp.hierarchical.detect_lattice` builds on this.

    Args:
      grid: ``(G, D)`` positions.
      rtol: position tolerance relative to the smallest spacing.

    Returns:
      ``D`` sorted 1-D coordinate arrays (float64, metres, rounded to 1e-6 m), or None.
    """
    g = np.asarray(grid, dtype=np.float64)
    if g.ndim != 2 or g.shape[0] < 2:
        return None
    axes = [np.unique(np.round(g[:, d], 6)) for d in range(g.shape[1])]
    counts = tuple(a.size for a in axes)
    if int(np.prod(counts)) != g.shape[0]:
        return None
    step = np.ones(len(axes))
    for d, a in enumerate(axes):
        if a.size > 1:
            s = np.diff(a)
            step[d] = float(np.median(s))
            if step[d] <= 0 or np.max(np.abs(s - step[d])) > 1e-3 * step[d] + 1e-6:
                return None
    # point for point in x-major order: the cell index of every position is its row
    origin = np.array([a[0] for a in axes])
    idx = np.rint((g - origin) / step).astype(np.int64)
    if np.any(idx < 0) or np.any(idx >= np.asarray(counts)):
        return None
    tol = max(rtol * float(min(step[d] for d in range(len(axes)) if counts[d] > 1)), 1e-6)
    if np.max(np.abs(g - (origin + step * idx))) > tol:
        return None
    if not np.array_equal(np.ravel_multi_index(idx.T, counts), np.arange(g.shape[0])):
        return None
    return axes


def grid_resolution(grid) -> float:
    """Median nearest-neighbour spacing of a grid (metres, or radians for unit vectors).

    Used for defaults such as the local soft-argmax radius and the anti-aliasing
    band. Regular Cartesian grids (:func:`lattice_axes`) are read off their axes;
    other grids use a k-d tree, ``O(G log G)``.
    """
    g = np.asarray(grid, dtype=np.float64)
    if g.ndim != 2 or g.shape[0] < 2:
        raise ValueError(f"grid must be (G, D) with G >= 2, got shape {g.shape}")
    axes = lattice_axes(grid)
    if axes is not None:
        return float(min(a[1] - a[0] for a in axes if a.size > 1))
    from scipy.spatial import cKDTree

    d, _ = cKDTree(g).query(g, k=2)
    return float(np.median(d[:, 1]))


def cartesian_count(extent: float | Sequence[float], resolution: float, dim: int) -> int:
    """Number of cells :func:`near_grid_2d` / :func:`near_grid_3d` would build (no allocation).

    Args:
      extent: side length(s) in metres, scalar or ``(dim,)``.
      resolution: cell size in metres.
      dim: 2 or 3.
    """
    ext = _as_extent(extent, dim)
    if not np.isfinite(resolution) or resolution <= 0:
        raise ValueError(f"resolution must be a positive number of metres, got {resolution!r}")
    counts = np.maximum(1.0, np.round(ext / float(resolution)))
    return int(min(np.prod(counts), 2**62))


def check_grid_size(n_points: int, n_mics: int, *, search: str = "exhaustive") -> None:
    """Refuse a grid that an exhaustive search (or any search) cannot finish, with the fix.

    Args:
      n_points: number of candidates ``G``.
      n_mics: number of microphones ``M`` (the cost scales with ``M (M - 1) / 2`` pairs).
      search: "exhaustive" (limit :data:`MAX_EXHAUSTIVE_POINTS`) or "coarse-to-fine"
        (limit :data:`MAX_GRID_POINTS`).

    Raises:
      ValueError: naming the size, the estimated memory and time per frame, and what
        to change.
    """
    limit = MAX_EXHAUSTIVE_POINTS if search == "exhaustive" else MAX_GRID_POINTS
    if n_points <= limit:
        return
    pairs = max(1, n_mics * (n_mics - 1) // 2)
    gb = n_points * (8 * pairs + 4 * _BATCH) / 1e9
    ms = n_points * pairs * SECONDS_PER_POINT_PAIR * 1e3
    fix = "use a coarser resolution or a smaller extent"
    if search == "exhaustive":
        fix += ", or the coarse-to-fine search (--search coarse-to-fine)"
    raise ValueError(
        f"the grid has {n_points:,} points (limit {limit:,} for the {search} search): about"
        f" {gb:.3g} GB and {ms:.3g} ms a frame on one core; {fix}"
    )


def default_grid_spec(field: str, dim: int) -> tuple[float, ...]:
    """The default grid's parameters without building it (for counting and messages).

    Returns:
      ``(extent, resolution)`` in metres (near field), ``(step_deg,)`` (far field, 2D)
      or ``(n_directions,)`` (far field, 3D).
    """
    if dim not in (2, 3):
        raise ValueError(f"dim must be 2 or 3, got {dim!r}")
    if field == "near":
        return DEFAULT_NEAR[dim]
    if field == "far":
        return (DEFAULT_AZIMUTH_STEP_DEG,) if dim == 2 else (DEFAULT_SPHERE_POINTS,)
    raise ValueError(f"field must be 'near' or 'far', got {field!r}")


def default_grid(mics, field: str = "near") -> np.ndarray:
    """The paper's default candidates for an array (:func:`default_grid_spec`).

    Near field: the Cartesian grid of :data:`DEFAULT_NEAR` centred on the array's
    centroid; far field: :func:`azimuth_grid` (2D) or :func:`sphere_grid` (3D).

    Args:
      mics: ``(M, D)`` microphone positions (m).
      field: "near" or "far".

    Returns:
      ``(G, D)`` float32 grid.
    """
    mics = np.asarray(mics, dtype=np.float64)
    dim = mics.shape[1]
    spec = default_grid_spec(field, dim)
    if field == "near":
        return _cartesian(spec[0], spec[1], mics.mean(axis=0), dim)
    return azimuth_grid(spec[0]) if dim == 2 else sphere_grid(int(spec[0]))
