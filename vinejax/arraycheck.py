"""Is this microphone array usable? One check for every entry point.

An array whose microphones all sit at one point has no aperture: every candidate
gets the same SRP value and the argmax lands on the grid's first cell, which
looks like a valid answer. Two microphones at the same position add a pair with
zero delay everywhere (a constant, not information). Both are refused here.

Two weaker conditions are worth a warning, not an error:

- **mirror ambiguity**: microphones on one line (2D) or one plane (3D) cannot
  tell a source from its mirror image across that line or plane; when the grid
  holds candidates on both sides, the answer may be the mirror of the truth;
- **aperture below the grid's resolution**: an array smaller than one grid cell
  barely changes its map from cell to cell.

Each warning is issued once per process for a given geometry, so a live loop
that rebuilds its localizer does not repeat it. numpy only (the hardware
modules use this without JAX).
"""

from __future__ import annotations

import math
import warnings
from typing import NamedTuple

import numpy as np

from vinejax.constants import SPEED_OF_SOUND

__all__ = [
    "COINCIDENT_TOLERANCE",
    "ArrayGeometryWarning",
    "ArrayReport",
    "check_mics",
    "check_array",
    "aperture",
    "min_frame",
    "check_frame",
]

#: microphones closer than this (metres) count as one position: a MEMS package is
#: ~3 mm across and positions are measured to about a millimetre.
COINCIDENT_TOLERANCE = 1e-3

#: relative size of the smallest principal axis below which the array is flat
#: (collinear in 2D, coplanar in 3D).
_FLAT_RTOL = 1e-3

_warned: set[tuple] = set()


class ArrayGeometryWarning(UserWarning):
    """The array works but its geometry limits what it can tell (see the message)."""


class ArrayReport(NamedTuple):
    """What :func:`check_array` found.

    Attributes:
      aperture: largest distance between two microphones (m).
      rank: number of independent directions the array spans (1 collinear, 2
        planar, 3 volumetric; never more than ``D``).
      ambiguity: a sentence describing a mirror ambiguity on this grid, or None.
      undersized: a sentence if the aperture is below the grid's resolution, or None.
    """

    aperture: float
    rank: int
    ambiguity: str | None
    undersized: str | None


def check_mics(mics, *, name: str = "mics", tol: float = COINCIDENT_TOLERANCE) -> np.ndarray:
    """Validate microphone positions and return them as ``(M, D)`` float64.

    Args:
      mics: ``(M, D)`` positions in metres, ``D`` 2 or 3, ``M >= 2``.
      name: what to call the argument in error messages (a flag, a file name).
      tol: microphones closer than this (m) are refused as coincident.

    Raises:
      ValueError: wrong shape, NaN/inf, fewer than 2 microphones, all microphones
        at one point (zero aperture) or two microphones at the same position
        (naming the pair, 1-based as in every table of this package).
    """
    try:
        m = np.asarray(mics, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be an (M, 2) or (M, 3) array of positions: {exc}") from None
    if m.ndim != 2 or m.shape[1] not in (2, 3):
        raise ValueError(
            f"{name} must have shape (M, 2) or (M, 3) (positions in metres), got {m.shape}"
        )
    if m.shape[0] < 2:
        raise ValueError(f"{name} must hold at least 2 microphones, got {m.shape[0]}")
    if not np.all(np.isfinite(m)):
        raise ValueError(f"{name} contains NaN or inf: give finite positions in metres")
    dist = _distances(m)
    span = float(dist.max())
    if span <= tol:
        raise ValueError(
            f"{name}: all {m.shape[0]} microphones are at one point (aperture"
            f" {span * 1e3:.3g} mm, at most the {tol * 1e3:g} mm tolerance): an array"
            " needs microphones at different positions to localize anything"
        )
    iu = np.triu_indices(m.shape[0], k=1)
    close = np.flatnonzero(dist[iu] <= tol)
    if close.size:
        i, j = int(iu[0][close[0]]), int(iu[1][close[0]])
        more = f" (and {close.size - 1} more pair(s))" if close.size > 1 else ""
        raise ValueError(
            f"{name}: microphones {i + 1} and {j + 1} coincide ({dist[i, j] * 1e3:.3g} mm"
            f" apart, tolerance {tol * 1e3:g} mm){more}: remove the duplicate or correct"
            " its position"
        )
    return m


def _distances(m: np.ndarray) -> np.ndarray:
    """``(M, M)`` distances between the microphones (m)."""
    return np.linalg.norm(m[:, None, :] - m[None, :, :], axis=-1)


def aperture(mics) -> float:
    """Largest distance between two microphones of ``mics (M, D)``, in metres."""
    return float(_distances(np.asarray(mics, dtype=np.float64)).max())


def _rank_and_normal(m: np.ndarray) -> tuple[int, np.ndarray]:
    """Rank of the centred positions and their last principal axis."""
    centred = m - m.mean(axis=0)
    _, sv, vt = np.linalg.svd(centred, full_matrices=True)
    sv = np.pad(sv, (0, m.shape[1] - sv.size))
    rank = int(np.sum(sv > _FLAT_RTOL * sv[0]))
    return rank, vt[-1]


def _grid_spacing(grid: np.ndarray) -> float | None:
    """Nearest-neighbour spacing of a near-field grid, without scipy (None if unknown)."""
    from vinejax.grids import lattice_axes

    axes = lattice_axes(grid)
    if axes is not None:
        steps = [a[1] - a[0] for a in axes if a.size > 1]
        return float(min(steps)) if steps else None
    if grid.shape[0] < 2:
        return None
    rng = np.random.default_rng(0)
    probe = grid[rng.choice(grid.shape[0], size=min(256, grid.shape[0]), replace=False)]
    d = np.linalg.norm(probe[:, None, :] - grid[None, :, :], axis=-1)
    d[d == 0] = np.inf
    nearest = d.min(axis=1)
    nearest = nearest[np.isfinite(nearest)]
    return float(np.median(nearest)) if nearest.size else None


def _warn_once(key: tuple, message: str, stacklevel: int) -> None:
    if key in _warned:
        return
    _warned.add(key)
    warnings.warn(message, ArrayGeometryWarning, stacklevel=stacklevel + 1)


def check_array(
    mics,
    grid=None,
    field: str = "near",
    *,
    name: str = "mics",
    tol: float = COINCIDENT_TOLERANCE,
    warn: bool = True,
    resolution: float | None = None,
) -> ArrayReport:
    """Validate an array for localizing on ``grid``; warn once about what limits it.

    Args:
      mics: ``(M, D)`` microphone positions (m).
      grid: ``(G, D)`` candidates (positions in m for ``field="near"``, unit vectors
        for ``"far"``), or None to check the array alone.
      field: "near" or "far".
      name: what to call the microphones in messages.
      tol: coincidence tolerance (m), see :func:`check_mics`.
      warn: issue :class:`ArrayGeometryWarning` for an ambiguity or an undersized
        aperture (once per process per geometry and grid size).
      resolution: the near-field grid's cell size (m) when ``grid`` holds only its
        hull (an implicit lattice); default: measured on ``grid``.

    Returns:
      :class:`ArrayReport`.

    Raises:
      ValueError: see :func:`check_mics`.
    """
    m = check_mics(mics, name=name, tol=tol)
    dim = m.shape[1]
    d_max = aperture(m)
    rank, normal = _rank_and_normal(m)
    ambiguity = undersized = None
    g = None
    if grid is not None:
        g = np.asarray(grid, dtype=np.float64)
        if g.ndim != 2 or g.shape[1] != dim or g.shape[0] == 0 or not np.all(np.isfinite(g)):
            g = None  # the localizer's own checks name what is wrong with the grid
    if rank < dim and g is not None:
        shape = "on one line" if rank == 1 else "in one plane"
        origin = m.mean(axis=0) if field == "near" else np.zeros(dim)
        side = (g - origin) @ normal
        scale = max(d_max, 1e-9) if field == "near" else 1.0
        both = bool(np.any(side > 1e-6 * scale) and np.any(side < -1e-6 * scale))
        if rank == 1 and dim == 3 or both:
            what = "source positions" if field == "near" else "directions"
            ambiguity = (
                f"{name}: the microphones lie {shape}, so {what} mirrored across it give"
                f" the same delays ({field} field); an estimate may be the mirror image of"
                " the source. Restrict the grid to one side or use a non-"
                + ("collinear" if rank == 1 else "planar")
                + " array"
            )
    if field == "near" and g is not None:
        spacing = _grid_spacing(g) if resolution is None else float(resolution)
        if spacing is not None and d_max < spacing:
            undersized = (
                f"{name}: the array's aperture ({d_max * 100:.3g} cm) is smaller than the"
                f" grid's resolution ({spacing * 100:.3g} cm): the map hardly changes from cell"
                " to cell; use a finer grid or a larger array"
            )
    if warn:
        key = (m.round(6).tobytes(), field, None if g is None else g.shape)
        for kind, msg in (("ambiguity", ambiguity), ("undersized", undersized)):
            if msg is not None:
                _warn_once((kind, *key), msg, stacklevel=2)
    return ArrayReport(aperture=d_max, rank=rank, ambiguity=ambiguity, undersized=undersized)


def min_frame(mics, fs: float, c: float = SPEED_OF_SOUND) -> int:
    """Shortest frame (samples) whose circular GCC holds every delay of the array both ways.

    A pair ``d`` metres apart delays sound by up to ``ceil(d fs / c)`` samples either
    way; the GCC of an ``N``-sample frame holds lags ``-N/2..N/2``, so ``N`` must be at
    least ``2 ceil(d_max fs / c) + 1`` or the longest delays wrap onto short ones.
    """
    return 2 * math.ceil(aperture(mics) * float(fs) / c) + 1


def check_frame(
    mics, frame: int, fs: float, *, flag: str = "frame", c: float = SPEED_OF_SOUND
) -> None:
    """Refuse a frame too short for the array (:func:`min_frame`), naming the fix.

    Raises:
      ValueError: ``"{flag} {frame} is too short for this array ..."`` with the
        aperture, the longest delay and a frame length (a power of two) that works.
    """
    need = min_frame(mics, fs, c)
    if frame < need:
        raise ValueError(
            f"{flag} {frame} is too short for this array: its {aperture(mics):.3g} m aperture"
            f" delays sound by up to {(need - 1) // 2} samples at {float(fs):g} Hz either way,"
            f" so a frame needs at least {need} samples; give {flag}"
            f" {max(1 << (need - 1).bit_length(), 16)} or more"
        )
