"""End-to-end localization of a multichannel signal: framing, SRP-PHAT, peaks.

``vinejax.localize(signals, mics, fs)`` is the one-call entry point; the CLI's
``vinejax localize`` is a thin layer over it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np

from vinejax import arraycheck as _arraycheck
from vinejax import grids as _grids
from vinejax import srp as _srp
from vinejax.grids import default_grid  # re-exported: vinejax.pipeline.default_grid

#: recordings of up to this many frames run frame by frame inside the jitted call
#: (cheaper to compile); longer ones vectorized. On one core the loop costs ~50 us a
#: frame more and compiles ~0.4 s faster, so the break-even is ~8000 frames
#: (~6 minutes of 44.1 kHz audio at a 2048-sample hop).
SCAN_FRAMES = 8192

#: samples (frames x channels x frame length) one jitted call takes at most: 2**24 float32
#: samples are 64 MB of input (a few hundred MB with its spectra); the paper's 256 frames
#: of 5 x 2048 are 2.6 M. Longer frames get smaller batches instead of an out-of-memory.
MAX_BATCH_SAMPLES = 1 << 24

#: lowest sample rate :func:`localize` takes: below it no band carries delays an array of
#: centimetres to a metre can resolve (recorders run at 16-48 kHz)
MIN_SAMPLE_RATE = 1000.0

__all__ = [
    "MIN_SAMPLE_RATE",
    "RecordingWarning",
    "LocalizationResult",
    "frame_signal",
    "frame_times",
    "check_band",
    "resolve_band",
    "default_grid",
    "localize",
    "run_localizer",
]


class RecordingWarning(UserWarning):
    """A recording was localized, but part of it is missing (gaps, an unclosed file)."""


class LocalizationResult(NamedTuple):
    """Per-frame estimates of :func:`localize` (numpy arrays, ``L`` frames).

    Attributes:
      estimates: ``(L, D)`` positions (m, near field) or unit vectors (far field).
      times: ``(L,)`` start time of each frame in seconds.
      power: ``(L,)`` SRP value at the peak (pair units).
      valid: ``(L,)`` bool.
      reasons: list of ``L`` strings, "ok" or why the frame was not localized.
      field: "near" or "far".
      grid: ``(G, D)`` the candidate grid used (a ``hierarchical.Lattice`` if one
        was given to the coarse-to-fine search).
      gap_samples: ``(L,)`` int, samples missing from the recording inside each
        frame (``gaps`` of :func:`localize`); such frames are not valid.
    """

    estimates: np.ndarray
    times: np.ndarray
    power: np.ndarray
    valid: np.ndarray
    reasons: list[str]
    field: str
    grid: np.ndarray
    gap_samples: np.ndarray | None = None

    @property
    def azimuth(self) -> np.ndarray:
        """``(L,)`` azimuth in radians of each estimate (relative to the origin for near field)."""
        return _grids.azimuth_of(self.estimates)


def _frame_count(n_samples: int, frame, hop) -> int:
    if isinstance(frame, bool) or int(frame) != frame or frame < 4:
        raise ValueError(f"frame must be an integer >= 4 samples, got {frame!r}")
    if isinstance(hop, bool) or int(hop) != hop or hop < 1:
        raise ValueError(f"hop must be a positive integer number of samples, got {hop!r}")
    if n_samples < frame:
        raise ValueError(
            f"signals hold {n_samples} samples, fewer than one frame of {frame}: "
            "record longer or pass a smaller frame"
        )
    return 1 + (n_samples - int(frame)) // int(hop)


def _frame_view(x: np.ndarray, frame: int, hop: int) -> np.ndarray:
    """``(M, L, frame)`` strided view of ``(M, T)`` (no copy)."""
    n = _frame_count(x.shape[1], frame, hop)
    return np.lib.stride_tricks.sliding_window_view(x, int(frame), axis=1)[:, :: int(hop)][:, :n]


def frame_signal(signals, frame: int = 2048, hop: int = 2048) -> np.ndarray:
    """Cut ``(M, T)`` into ``(L, M, frame)`` frames every ``hop`` samples (no padding)."""
    x = np.asarray(signals)
    if x.ndim != 2:
        raise ValueError(f"signals must have shape (M, T) (channel, sample), got {x.shape}")
    return np.ascontiguousarray(_frame_view(x, frame, hop).transpose(1, 0, 2))


def _check_gaps(gaps, n_samples: int | None = None) -> np.ndarray:
    """``gaps`` as a sorted ``(K, 2)`` int64 array of ``(wav_sample, missing_samples)``."""
    if gaps is None:
        return np.zeros((0, 2), np.int64)
    try:
        g = np.asarray([(int(w), int(m)) for w, m in gaps], dtype=np.int64).reshape(-1, 2)
        exact = all(float(w) == int(w) and float(m) == int(m) for w, m in gaps)
    except (TypeError, ValueError, OverflowError):
        raise ValueError(
            f"gaps must be (wav_sample, missing_samples) pairs of integers, got {gaps!r}"
        ) from None
    past = n_samples is not None and bool(np.any(g[:, 0] > n_samples))
    if not exact or past or np.any(g[:, 0] < 0) or np.any(g[:, 1] < 0):
        limit = "" if n_samples is None else f" <= {n_samples} (the signal's length)"
        raise ValueError(
            "gaps must be (wav_sample, missing_samples) integer pairs with 0 <= wav_sample"
            f"{limit} and missing_samples >= 0, got {gaps!r}"
        )
    return g[np.argsort(g[:, 0], kind="stable")]


def frame_times(
    n_frames: int, frame: int, hop: int, fs: float, gaps: Sequence | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Start time of each frame, counting samples missing from the recording.

    A recording with gaps (``vinejax record``'s sidecar lists them) holds only the
    samples received: WAV sample ``w`` was taken at device sample ``w + (samples
    missing before w)``.

    Args:
      n_frames: ``L``.
      frame, hop: frame length and hop (samples of the recording).
      fs: sample rate (Hz).
      gaps: ``(wav_sample, missing_samples)`` pairs: ``missing_samples`` device
        samples are absent just before WAV sample ``wav_sample``; None: no gaps.

    Returns:
      ``(times (L,) seconds of device time, gap_samples (L,) int)``: the samples
      missing inside each frame (a gap strictly after its first sample and before
      its end), 0 for a frame of contiguous samples.
    """
    start = np.arange(int(n_frames), dtype=np.int64) * int(hop)
    g = _check_gaps(gaps)
    if g.shape[0] == 0:
        return start / float(fs), np.zeros(int(n_frames), np.int64)
    cum = np.concatenate([[0], np.cumsum(g[:, 1])])
    before = cum[np.searchsorted(g[:, 0], start, side="right")]  # gaps at or before start
    inside = cum[np.searchsorted(g[:, 0], start + int(frame), side="left")] - before
    return (start + before) / float(fs), inside.astype(np.int64)


def check_band(band, fs: float, frame: int, *, name: str = "band") -> tuple[float, float]:
    """Validate an explicit ``(fmin, fmax)`` band for ``frame``-sample frames at ``fs``.

    Refuses what the SRP would otherwise clip or ignore in silence: NaN/inf, a negative
    or empty band, a band above the Nyquist frequency ``fs / 2``, and a band that holds
    no FFT bin of the frame.

    Args:
      band: ``(fmin, fmax)`` in Hz.
      fs: sample rate (Hz).
      frame: frame length (samples), the FFT length.
      name: what to call the band in messages (e.g. ``"--band"``).

    Returns:
      ``(fmin, fmax)`` as floats.

    Raises:
      ValueError: naming the band, the limit and the fix.
    """
    try:
        fmin, fmax = (float(b) for b in band)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a pair (fmin, fmax) in Hz, got {band!r}") from None
    nyq = float(fs) / 2
    if not (math.isfinite(fmin) and math.isfinite(fmax)) or fmin < 0:
        raise ValueError(f"{name} must be two finite frequencies >= 0 Hz, got {fmin:g} {fmax:g}")
    if fmin >= fmax:
        raise ValueError(f"{name} must have FMIN < FMAX, got {fmin:g} {fmax:g} (Hz)")
    if fmax > nyq:
        raise ValueError(
            f"{name} {fmin:g} {fmax:g}: FMAX is above the Nyquist frequency {nyq:g} Hz of a"
            f" {float(fs):g} Hz recording (nothing up there was sampled): give FMAX <= {nyq:g}"
        )
    step = float(fs) / int(frame)
    k = np.arange(int(frame) // 2 + 1)
    f = k * step
    if not np.any((f > 0) & (k < int(frame) / 2) & (f >= fmin) & (f <= fmax)):
        raise ValueError(
            f"{name} {fmin:g} {fmax:g} holds no frequency bin of a {int(frame)}-sample frame at"
            f" {float(fs):g} Hz (bins every {step:.4g} Hz, DC and Nyquist excluded): widen the"
            " band or use a longer frame"
        )
    return fmin, fmax


def _band_grid(grid, dim: int):
    """What :func:`srp.auto_band` measures for ``grid``: the grid itself, or for an implicit
    lattice (a ``hierarchical.Lattice`` or ``(extent, resolution, center)``) the 3^D
    neighbourhood of one cell, as the coarse-to-fine search does."""
    if hasattr(grid, "resolution") and hasattr(grid, "counts"):
        res = float(grid.resolution)
    elif isinstance(grid, tuple) and len(grid) == 3 and np.ndim(grid[1]) == 0:
        res = float(grid[1])
    else:
        return np.asarray(grid)
    ax = [-res, 0.0, res]
    return np.stack(np.meshgrid(*[ax] * dim, indexing="ij"), -1).reshape(-1, dim)


def resolve_band(
    band,
    grid,
    mics,
    field: str,
    fs: float,
    frame: int,
    c: float = _srp.SPEED_OF_SOUND,
    *,
    name: str = "band",
) -> tuple[float, float] | None:
    """The band :func:`localize` will use, checked before any work.

    Args:
      band: ``"auto"``, None (every bin) or ``(fmin, fmax)`` Hz (:func:`check_band`).
      grid: ``(G, D)`` candidates or a ``hierarchical.Lattice``.
      mics, field, fs, frame, c: as for :func:`localize`.
      name: what to call the band in messages.

    Returns:
      ``(fmin, fmax)`` in Hz, or None for every bin.

    Raises:
      ValueError: the band is malformed or holds no FFT bin; for ``"auto"``, the
        grid's aliasing-free band (:func:`vinejax.srp.auto_band`) is empty at this
        frame length and sample rate.
    """
    if band is None:
        return None
    if isinstance(band, str):
        if band != "auto":
            raise ValueError(f"{name} must be None, 'auto' or (fmin, fmax) in Hz, got {band!r}")
        auto = _srp.auto_band(_band_grid(grid, np.shape(mics)[1]), mics, field, fs, c)
        try:
            return check_band(auto, fs, frame, name="the automatic band")
        except ValueError:
            step = float(fs) / int(frame)
            raise ValueError(
                f"the grid's aliasing-free band (0 to {auto[1]:.4g} Hz) holds no frequency bin"
                f" of a {int(frame)}-sample frame at {float(fs):g} Hz (bins every {step:.4g}"
                f" Hz): use a finer grid, a longer frame or an explicit {name}"
            ) from None
    return check_band(band, fs, frame, name=name)


def _grid_points(grid) -> int | None:
    """Number of candidates of an array, a ``hierarchical.Lattice`` or a lattice tuple."""
    if hasattr(grid, "size") and hasattr(grid, "counts"):
        return int(grid.size)
    if isinstance(grid, tuple) and len(grid) == 3 and np.ndim(grid[1]) == 0:
        return None  # (extent, resolution, center): counted by the hierarchy itself
    return int(np.shape(grid)[0]) if np.ndim(grid) == 2 else None


def run_localizer(
    loc,
    signals: np.ndarray,
    starts,
    frame: int,
    *,
    channels=None,
    batch: int = 256,
    on_batch=None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Run a jitted localizer over the frames of a recording that start at ``starts``.

    The one batched-localize loop of the package (``vinejax.localize`` and ``vinejax
    evaluate`` use it): frames are cut from a strided view batch by batch (memory holds
    one batch, never the framed recording), every batch has the same shape (the last one
    padded with silent frames, whose results are dropped), so one compilation serves
    all of them, and numpy goes straight to the jitted call.

    Args:
      loc: ``f(frames (B, M', N)) -> vinejax.srp.Estimate`` (:func:`vinejax.srp.make_localizer`).
      signals: ``(M, T)`` float32 samples.
      starts: ``(L,)`` first sample of each frame (each ``<= T - frame``).
      frame: samples per frame ``N``.
      channels: the rows of ``signals`` the localizer takes (default all), e.g. the
        microphones deployed at an eversion stage.
      batch: frames per call.
      on_batch: called with the number of frames done after each call (progress).

    Returns:
      ``(estimates (L, D), power (L,), valid (L,), status (L,))`` numpy arrays.
    """
    starts = np.asarray(starts, dtype=np.int64)
    view = np.lib.stride_tricks.sliding_window_view(signals, int(frame), axis=1)  # (M, T', N)
    rows = np.arange(signals.shape[0]) if channels is None else np.asarray(channels)
    batch = max(1, int(batch))
    parts = []
    for i in range(0, starts.size, batch):
        s = starts[i : i + batch]
        chunk = np.zeros((batch, rows.size, int(frame)), np.float32)  # one compiled shape
        chunk[: s.size] = view[rows[:, None], s[None, :]].transpose(1, 0, 2)
        est = loc(chunk)  # numpy straight to the jitted call (no jnp.asarray program)
        parts.append(tuple(np.asarray(est[k])[: s.size] for k in (0, 2, 3, 4)))
        if on_batch is not None:
            on_batch(int(s.size))
    if not parts:
        raise ValueError("starts is empty: no frame to localize")
    return tuple(np.concatenate(p) for p in zip(*parts, strict=True))


def localize(
    signals,
    mics,
    fs: float,
    config: _srp.LocalizerConfig | None = None,
    *,
    grid=None,
    frame: int = 2048,
    hop: int = 2048,
    batch: int = 256,
    search_options: dict | None = None,
    gaps: Sequence | None = None,
    **overrides: Any,
) -> LocalizationResult:
    """Localize every frame of a multichannel recording.

    Every argument is checked before any compilation, once: the microphones by the
    localizer (:func:`vinejax.srp.make_localizer` runs
    :func:`vinejax.arraycheck.check_array`), the frame against the array's delays
    (:func:`vinejax.arraycheck.check_frame`), the band by :func:`resolve_band`, the
    grid's size by :func:`vinejax.grids.check_grid_size`.

    Args:
      signals: ``(M, T)`` samples, channel k is microphone k.
      mics: ``(M, D)`` microphone positions in metres.
      fs: sample rate (Hz), at least :data:`MIN_SAMPLE_RATE`.
      config: :class:`vinejax.srp.LocalizerConfig` (``field``, ``method``, ``band``,
        ``c``, ``interp``, ``refine``, ``search``), passed to the localizer as it is;
        an explicit band must lie below the Nyquist frequency (:func:`check_band`).
      **overrides: any :class:`vinejax.srp.LocalizerConfig` field, e.g.
        ``field="far"``, replacing ``config``'s.
      grid: ``(G, D)`` candidates; default :func:`vinejax.grids.default_grid`.
      frame, hop: frame length and hop in samples (paper: 2048 and 2048).
      batch: frames per jitted call (one compilation serves all batches; fewer if
        they would hold more than :data:`MAX_BATCH_SAMPLES` samples). Up to
        :data:`SCAN_FRAMES` frames in all run one after the other inside the call
        (``batching="scan"`` of :func:`vinejax.srp.make_localizer`: compiles ~0.4 s
        faster), longer recordings vectorized (~1.5x the throughput).
      search_options: extra keywords of the coarse-to-fine search (``search=
        "coarse-to-fine"``, for large 3D / sphere grids), see
        :func:`vinejax.srp.make_localizer`.
      gaps: ``(wav_sample, missing_samples)`` pairs for a recording with samples
        missing (the ``gaps`` of a ``vinejax record`` sidecar): times count them
        (:func:`frame_times`) and a frame spanning a gap is not valid.

    Returns:
      :class:`LocalizationResult`.
    """
    o = _srp.localizer_config(config, overrides)
    field, band, c, search = o.field, o.band, o.c, o.search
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
    if not np.isscalar(fs) or not np.isfinite(fs) or fs <= 0:
        raise ValueError(f"fs must be a positive sample rate in Hz, got {fs!r}")
    if fs < MIN_SAMPLE_RATE:
        raise ValueError(
            f"fs {float(fs):g} Hz is too low to localize sound (at least {MIN_SAMPLE_RATE:g} Hz;"
            " microphones are sampled at 16-48 kHz): check the recording's sample rate"
        )
    n = _frame_count(x.shape[1], frame, hop)
    _arraycheck.check_frame(mics, int(frame), fs, c=c)  # delays must fit the frame both ways
    times, gap_samples = frame_times(n, frame, hop, fs, _check_gaps(gaps, x.shape[1]))
    if grid is None:
        grid = _grids.default_grid(mics, field)
    points = _grid_points(grid)
    if points is not None:
        _grids.check_grid_size(points, mics.shape[0], search=search)
    resolve_band(band, grid, mics, field, fs, frame, c)
    x32 = x.astype(np.float32, copy=False)
    loc = _srp.make_localizer(
        mics,
        grid,
        fs,
        o,
        frame_len=frame,
        search_options=search_options,
        batching="scan" if n <= SCAN_FRAMES else "vmap",
    )
    batch = max(1, min(int(batch), n, MAX_BATCH_SAMPLES // (mics.shape[0] * int(frame))))
    estimates, power, valid, status = run_localizer(
        loc, x32, np.arange(n) * int(hop), frame, batch=batch
    )
    reasons = [_srp.STATUS_MESSAGES[int(s)] for s in status]
    if np.any(gap_samples):
        valid = valid & (gap_samples == 0)
        for i in np.flatnonzero(gap_samples):
            reasons[i] = (
                f"the frame spans a gap in the recording ({int(gap_samples[i])} samples"
                " missing): its channels are not contiguous in time"
            )
    return LocalizationResult(
        estimates=estimates,
        times=times,
        power=power,
        valid=valid,
        reasons=reasons,
        field=field,
        grid=grid if search == "coarse-to-fine" else np.asarray(grid),
        gap_samples=gap_samples,
    )
