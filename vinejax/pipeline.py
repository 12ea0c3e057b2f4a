"""End-to-end localization of a multichannel signal: framing, SRP-PHAT, peaks.

``vinejax.localize(signals, mics, fs)`` is the one-call entry point; the CLI's
``vinejax localize`` is a thin layer over it.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from vinejax import grids as _grids
from vinejax import srp as _srp

#: recordings of up to this many frames run frame by frame inside the jitted call
#: (cheaper to compile); longer ones vectorized. On one core the loop costs ~50 us a
#: frame more and compiles ~0.4 s faster, so the break-even is ~8000 frames
#: (~6 minutes of 44.1 kHz audio at a 2048-sample hop).
SCAN_FRAMES = 8192

__all__ = ["LocalizationResult", "frame_signal", "default_grid", "localize"]


class LocalizationResult(NamedTuple):
    """Per-frame estimates of :func:`localize` (numpy arrays, ``L`` frames).

    Attributes:
      estimates: ``(L, D)`` positions (m, near field) or unit vectors (far field).
      times: ``(L,)`` start time of each frame in seconds.
      power: ``(L,)`` SRP value at the peak (pair units).
      valid: ``(L,)`` bool.
      reasons: list of ``L`` strings, "ok" or why the frame was not localized.
      field: "near" or "far".
      grid: ``(G, D)`` the candidate grid used.
    """

    estimates: np.ndarray
    times: np.ndarray
    power: np.ndarray
    valid: np.ndarray
    reasons: list[str]
    field: str
    grid: np.ndarray

    @property
    def azimuth(self) -> np.ndarray:
        """``(L,)`` azimuth in radians of each estimate (relative to the origin for near field)."""
        return _grids.azimuth_of(self.estimates)


def frame_signal(signals, frame: int = 2048, hop: int = 2048) -> np.ndarray:
    """Cut ``(M, T)`` into ``(L, M, frame)`` frames every ``hop`` samples (no padding)."""
    x = np.asarray(signals)
    if x.ndim != 2:
        raise ValueError(f"signals must have shape (M, T) (channel, sample), got {x.shape}")
    if int(frame) != frame or frame < 4:
        raise ValueError(f"frame must be an integer >= 4 samples, got {frame!r}")
    if int(hop) != hop or hop < 1:
        raise ValueError(f"hop must be a positive integer number of samples, got {hop!r}")
    if x.shape[1] < frame:
        raise ValueError(
            f"signals hold {x.shape[1]} samples, fewer than one frame of {frame}: "
            "record longer or pass a smaller frame"
        )
    n = 1 + (x.shape[1] - frame) // hop
    view = np.lib.stride_tricks.sliding_window_view(x, frame, axis=1)[:, ::hop]  # (M, L, N)
    return np.ascontiguousarray(view[:, :n].transpose(1, 0, 2))


def default_grid(mics, field: str = "near") -> np.ndarray:
    """The paper's default candidates: 3 m x 3 m at 5 cm centred on the array (near
    field, 2D), a 3 m cube at 10 cm (near field, 3D), a 1-degree azimuth circle
    (far field, 2D) or a 2000-direction sphere (far field, 3D)."""
    mics = np.asarray(mics, dtype=np.float64)
    dim = mics.shape[1]
    if field == "near":
        center = mics.mean(axis=0)
        if dim == 2:
            return _grids.near_grid_2d(3.0, 0.05, center)
        return _grids.near_grid_3d(3.0, 0.10, center)
    if field == "far":
        return _grids.azimuth_grid(1.0) if dim == 2 else _grids.sphere_grid(2000)
    raise ValueError(f"field must be 'near' or 'far', got {field!r}")


def localize(
    signals,
    mics,
    fs: float,
    *,
    field: str = "near",
    grid=None,
    frame: int = 2048,
    hop: int = 2048,
    method: str = "fast",
    band: tuple[float, float] | str | None = "auto",
    c: float = _srp.SPEED_OF_SOUND,
    refine: bool = True,
    batch: int = 256,
    search: str = "exhaustive",
    search_options: dict | None = None,
) -> LocalizationResult:
    """Localize every frame of a multichannel recording.

    Args:
      signals: ``(M, T)`` samples, channel k is microphone k.
      mics: ``(M, D)`` microphone positions in metres.
      fs: sample rate (Hz).
      field: "near" (positions) or "far" (directions).
      grid: ``(G, D)`` candidates; default :func:`default_grid`.
      frame, hop: frame length and hop in samples (paper: 2048 and 2048).
      method, band, c, refine: see :func:`vinejax.srp.localize_frames`.
      batch: frames per jitted call (one compilation serves all batches). Up to
        :data:`SCAN_FRAMES` frames in all run one after the other inside the call
        (``batching="scan"`` of :func:`vinejax.srp.make_localizer`: compiles ~0.4 s
        faster), longer recordings vectorized (~1.5x the throughput).
      search, search_options: ``"coarse-to-fine"`` for large 3D / sphere grids,
        see :func:`vinejax.srp.make_localizer`.

    Returns:
      :class:`LocalizationResult`.
    """
    mics = np.asarray(mics, dtype=np.float32)
    if mics.ndim != 2 or mics.shape[1] not in (2, 3):
        raise ValueError(f"mics must have shape (M, 2) or (M, 3), got {mics.shape}")
    x = np.asarray(signals)
    if x.ndim != 2:
        raise ValueError(f"signals must have shape (M, T), got {x.shape}")
    if x.shape[0] != mics.shape[0]:
        raise ValueError(
            f"signals have {x.shape[0]} channels but mics lists {mics.shape[0]} microphones"
        )
    if grid is None:
        grid = default_grid(mics, field)
    frames = frame_signal(x.astype(np.float32, copy=False), frame, hop)
    n = frames.shape[0]
    loc = _srp.make_localizer(
        mics,
        grid,
        fs,
        frame_len=frame,
        field=field,
        method=method,
        band=band,
        c=c,
        refine=refine,
        search=search,
        search_options=search_options,
        batching="scan" if n <= SCAN_FRAMES else "vmap",
    )
    batch = max(1, min(int(batch), n))
    parts = []
    for start in range(0, n, batch):
        chunk = frames[start : start + batch]
        pad = batch - chunk.shape[0]
        if pad:  # keep one compiled shape: pad with silent frames, drop them after
            chunk = np.concatenate([chunk, np.zeros((pad, *chunk.shape[1:]), chunk.dtype)])
        est = loc(chunk)  # numpy straight to the jitted call (no jnp.asarray program)
        parts.append(tuple(np.asarray(a)[: batch - pad] for a in est[:5]))
    estimates, _, power, valid, status = (np.concatenate(p) for p in zip(*parts, strict=True))
    reasons = [_srp.STATUS_MESSAGES[int(s)] for s in status]
    return LocalizationResult(
        estimates=estimates,
        times=np.arange(n) * (hop / float(fs)),
        power=power,
        valid=valid,
        reasons=reasons,
        field=field,
        grid=grid if search == "coarse-to-fine" else np.asarray(grid),
    )
