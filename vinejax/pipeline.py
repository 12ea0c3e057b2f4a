"""End-to-end localization of a multichannel signal: framing, SRP-PHAT, peaks.

``vinejax.localize(signals, mics, fs)`` is the one-call entry point; the CLI's
``vinejax localize`` is a thin layer over it.
"""

from __future__ import annotations

import math
import os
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
    "frame_view",
    "frame_times",
    "check_band",
    "resolve_band",
    "default_grid",
    "localize",
    "run_localizer",
    "aligned_zeros",
    "default_workers",
    "thread_map",
    "compiled_localizer",
    "clear_compiled",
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
    return np.ascontiguousarray(frame_view(signals, frame, hop))


def frame_view(signals, frame: int = 2048, hop: int = 2048) -> np.ndarray:
    """:func:`frame_signal`'s frames ``(L, M, frame)`` as a strided view of ``signals``
    (no copy: a caller that takes the frames a batch at a time copies only the batch)."""
    x = np.asarray(signals)
    if x.ndim != 2:
        raise ValueError(f"signals must have shape (M, T) (channel, sample), got {x.shape}")
    return _frame_view(x, frame, hop).transpose(1, 0, 2)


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


def default_workers() -> int:
    """Threads :func:`localize` runs batches on by default: the cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def _sample_source(signals):
    """``(channels M, samples T, read(start, stop) -> (M, stop - start) float32)``."""
    if hasattr(signals, "read_block") and hasattr(signals, "shape"):
        m, t = (int(v) for v in signals.shape)
        return m, t, signals.read_block
    x = np.asarray(signals)
    if x.ndim != 2:
        raise ValueError(f"signals must have shape (M, T), got {x.shape}")
    return x.shape[0], x.shape[1], lambda a, b: x[:, a:b].astype(np.float32, copy=False)


def run_localizer(
    loc,
    signals,
    starts,
    frame: int,
    *,
    channels=None,
    batch: int = 256,
    on_batch=None,
    workers: int = 1,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Run a jitted localizer over the frames of a recording that start at ``starts``.

    The one batched-localize loop of the package (``vinejax.localize`` and ``vinejax
    evaluate`` use it). Frames are cut batch by batch from blocks of samples (memory
    holds a block per worker, never the framed recording, nor the recording itself
    when ``signals`` is a :class:`vinejax.wavio.WavStream`); every batch has the same
    shape (the last one padded with silent frames, whose results are dropped), so one
    compilation serves all of them, and numpy goes straight to the jitted call.
    Batches are the same whatever ``workers`` is, and each frame's results land at
    its index, so the results are identical to a one-worker run.

    Args:
      loc: ``f(frames (B, M', N)) -> (estimate, index, power, valid, status, ...)``
        (a :func:`vinejax.srp.make_localizer` localizer, or its compiled form).
      signals: ``(M, T)`` samples (float32 is used as is, other types converted a
        block at a time), or a sample stream with ``shape`` ``(M, T)`` and
        ``read_block(start, stop) -> (M, stop - start)`` float32
        (:func:`vinejax.wavio.open_wav`).
      starts: ``(L,)`` first sample of each frame (each ``<= T - frame``).
      frame: samples per frame ``N``.
      channels: the rows of ``signals`` the localizer takes (default all), e.g. the
        microphones deployed at an eversion stage.
      batch: frames per call.
      on_batch: called with the number of frames done after each call (progress; from
        the worker threads when ``workers > 1``, in completion order).
      workers: threads running batches at once (XLA releases the GIL while a batch
        runs): 1 runs them one after the other in this thread.

    Returns:
      ``(estimates (L, D), power (L,), valid (L,), status (L,))`` numpy arrays.
    """
    m_all, t_all, read = _sample_source(signals)
    frames_of = getattr(signals, "read_frames", None)  # a WavStream cuts frames itself
    starts = np.asarray(starts, dtype=np.int64)
    if starts.size == 0:
        raise ValueError("starts is empty: no frame to localize")
    frame = int(frame)
    if starts.min() < 0 or starts.max() > t_all - frame:
        raise ValueError(
            f"starts must lie in [0, {t_all - frame}] (T - frame) for {t_all} samples,"
            f" got {int(starts.min())} to {int(starts.max())}"
        )
    rows = None if channels is None else np.asarray(channels)
    m = m_all if rows is None else rows.size
    batch = max(1, int(batch))
    n_batches = -(-starts.size // batch)
    out: list = [None] * n_batches
    import threading

    local = threading.local()  # one input buffer per worker thread, reused batch by batch

    def one(i: int) -> None:
        s = starts[i * batch : (i + 1) * batch]
        chunk = getattr(local, "chunk", None)
        if chunk is None:  # one compiled shape; aligned: XLA reads it in place, no copy
            chunk = local.chunk = aligned_zeros((batch, m, frame), np.float32)
        elif s.size < batch:
            chunk[s.size :] = 0.0  # the padding of the last batch: silent frames
        lo, hi = int(s[0]), int(s[-1]) + frame
        ordered = bool(np.all(np.diff(s) >= 0))
        if frames_of is not None and ordered and hi - lo <= 2 * s.size * frame:
            frames_of(s, frame, out=chunk[: s.size], channels=rows)  # one pass from the file
        elif ordered and hi - lo <= 2 * s.size * frame:
            block = read(lo, hi)  # (M, span): one read covers the batch
            if rows is not None:
                block = block[rows]
            view = np.lib.stride_tricks.sliding_window_view(block, frame, axis=1)
            chunk[: s.size] = view[:, s - lo].transpose(1, 0, 2)
        else:  # frames far apart or out of order: one read each
            for j, a in enumerate(s):
                block = read(int(a), int(a) + frame)
                chunk[j] = block if rows is None else block[rows]
        est = loc(chunk)  # numpy straight to the jitted call (no jnp.asarray program)
        # copied out before the buffer takes the next batch (the call has finished then)
        out[i] = tuple(np.array(est[k])[: s.size] for k in (0, 2, 3, 4))
        if on_batch is not None:
            on_batch(int(s.size))

    workers = max(1, min(int(workers), n_batches))
    if workers == 1:
        for i in range(n_batches):
            one(i)
    else:
        _run_threads(one, n_batches, workers)
    return tuple(np.concatenate(p) for p in zip(*out, strict=True))


#: alignment (bytes) of the input buffers of :func:`run_localizer`: XLA:CPU takes a numpy
#: input aligned to 64 bytes in place, one less aligned is copied at every call (a 10 MB
#: batch: 1-3 ms, ~0.1 s of CPU over a 10 minute recording); a page to be safe
INPUT_ALIGN = 4096


def aligned_zeros(shape, dtype=np.float32, align: int = INPUT_ALIGN) -> np.ndarray:
    """Zeros of ``shape`` and ``dtype`` whose data starts at a multiple of ``align`` bytes.

    numpy aligns its allocations to 16 bytes only; XLA:CPU reads a host array passed to
    a compiled call in place only when it is aligned to 64 (otherwise it copies it).
    """
    dtype = np.dtype(dtype)
    n = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    raw = np.zeros(n + align, np.uint8)
    off = (-raw.ctypes.data) % align
    return raw[off : off + n].view(dtype).reshape(shape)


def thread_map(fn, n: int, *, workers: int | None = None, first_alone: bool = True) -> list:
    """``[fn(i) for i in range(n)]``, the calls on ``workers`` threads (default
    :func:`default_workers`), the results in order: for calls of compiled XLA programs,
    which release the GIL (a call keeps its own fusions on few cores: several calls at
    once fill the rest). With ``first_alone`` the first call
    runs before the others start (it loads or compiles the program once). The first
    error is raised once every thread has stopped."""
    out: list = [None] * int(n)

    def task(i: int) -> None:
        out[i] = fn(i)

    first = 1 if first_alone and n > 0 else 0
    for i in range(first):
        task(i)
    rest = int(n) - first
    w = max(1, min(default_workers() if workers is None else int(workers), rest))
    if w == 1:
        for i in range(first, int(n)):
            task(i)
    elif rest > 0:
        _run_threads(lambda i: task(first + i), rest, w)
    return out


def _run_threads(task, n_tasks: int, workers: int) -> None:
    """``task(i)`` for ``i < n_tasks`` on ``workers`` threads; the first error is raised
    here once every thread has stopped (the others take no new task after it)."""
    import threading

    nxt = iter(range(n_tasks))
    lock = threading.Lock()
    errors: list[BaseException] = []

    def work() -> None:
        while True:
            with lock:
                if errors:
                    return
                i = next(nxt, None)
            if i is None:
                return
            try:
                task(i)
            except BaseException as exc:  # noqa: BLE001 - re-raised in the caller
                with lock:
                    errors.append(exc)
                return

    threads = [threading.Thread(target=work, daemon=True) for _ in range(workers)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if errors:
        raise errors[0]


#: compiled localizers of this process by key (FIFO, 8 entries): a second
#: :func:`localize` of the same configuration compiles nothing
_COMPILED: dict = {}


def clear_compiled() -> None:
    """Forget the compiled localizers this process keeps (the on-disk cache stays)."""
    _COMPILED.clear()


def compiled_localizer(
    mics,
    grid,
    fs: float,
    config: _srp.LocalizerConfig,
    *,
    frame_len: int,
    batching: str,
    batch: int,
    cache: bool = False,
):
    """The exhaustive-search localizer compiled for ``(batch, M, frame_len)`` float32
    input, loaded from the on-disk cache when ``cache`` and an entry exists.

    The process keeps the last 8 (a repeated call compiles nothing). On a hit of
    either cache nothing is traced or compiled: the array check
    (:func:`vinejax.arraycheck.check_array`, its refusals and warnings) still runs, the
    other checks of :func:`vinejax.srp.make_localizer` passed when the entry was built
    from the same inputs.

    Returns:
      ``f(frames (batch, M, frame_len) float32) -> vinejax.srp.Estimate`` (``map`` None).
    """
    import jax

    from vinejax import localizer_cache

    mics = np.asarray(mics, dtype=np.float32)
    grid = np.asarray(grid, dtype=np.float32)
    shape = (int(batch), mics.shape[0], int(frame_len))
    key = localizer_cache.localizer_key(
        mics, grid, fs, config, frame_len=frame_len, batching=batching, batch_shape=shape
    )
    memo = repr(sorted(key.items()))
    compiled = _COMPILED.get(memo)
    if compiled is not None:
        _arraycheck.check_array(mics, grid, config.field)  # refusals and warnings, as a build
    else:
        use_disk = bool(cache) and localizer_cache.localizer_dir() is not None
        if use_disk:
            _arraycheck.check_array(mics, grid, config.field)

        def build():
            run = _srp.make_localizer(
                mics, grid, fs, config, frame_len=frame_len, batching=batching
            ).jitted
            return lambda frames: tuple(run(frames))[:5]  # a plain tuple serializes

        compiled, _ = localizer_cache.cached_compile(
            build,
            key,
            jax.ShapeDtypeStruct(shape, np.float32),
            use_cache=use_disk,
            check="first call",  # the first batch checks a loaded entry (no batch of zeros)
        )
        if len(_COMPILED) >= 8:
            _COMPILED.pop(next(iter(_COMPILED)))
        _COMPILED[memo] = compiled

    def localizer(frames):
        return _srp.Estimate(*compiled(frames))

    return localizer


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
    workers: int | None = None,
    cache: bool = False,
    **overrides: Any,
) -> LocalizationResult:
    """Localize every frame of a multichannel recording.

    Every argument is checked before any compilation, once: the microphones by the
    localizer (:func:`vinejax.srp.make_localizer` runs
    :func:`vinejax.arraycheck.check_array`), the frame against the array's delays
    (:func:`vinejax.arraycheck.check_frame`), the band by :func:`resolve_band`, the
    grid's size by :func:`vinejax.grids.check_grid_size`.

    Args:
      signals: ``(M, T)`` samples, channel k is microphone k, or a stream of them
        (:func:`vinejax.wavio.open_wav`: read a batch of frames at a time, so a
        recording of hours needs memory for a few batches only).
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
      workers: threads running batches of frames at once (default
        :func:`default_workers`, every core this process may use); the results are
        identical whatever the number.
      cache: keep the compiled localizer on disk and load it next time
        (:mod:`vinejax.localizer_cache`: a repeated configuration starts without
        tracing or compiling); ``vinejax localize`` turns it on. Either way the
        exhaustive search runs the same ahead-of-time compiled executable.

    Returns:
      :class:`LocalizationResult`.
    """
    o = _srp.localizer_config(config, overrides)
    field, band, c, search = o.field, o.band, o.c, o.search
    mics = np.asarray(mics, dtype=np.float32)
    if mics.ndim != 2 or mics.shape[1] not in (2, 3):
        raise ValueError(f"mics must have shape (M, 2) or (M, 3), got {mics.shape}")
    m_count, n_samples, _ = _sample_source(signals)
    if m_count != mics.shape[0]:
        raise ValueError(
            f"signals have {m_count} channels but mics lists {mics.shape[0]} microphones"
        )
    if not np.isscalar(fs) or not np.isfinite(fs) or fs <= 0:
        raise ValueError(f"fs must be a positive sample rate in Hz, got {fs!r}")
    if fs < MIN_SAMPLE_RATE:
        raise ValueError(
            f"fs {float(fs):g} Hz is too low to localize sound (at least {MIN_SAMPLE_RATE:g} Hz;"
            " microphones are sampled at 16-48 kHz): check the recording's sample rate"
        )
    n = _frame_count(n_samples, frame, hop)
    _arraycheck.check_frame(mics, int(frame), fs, c=c)  # delays must fit the frame both ways
    times, gap_samples = frame_times(n, frame, hop, fs, _check_gaps(gaps, n_samples))
    if grid is None:
        grid = _grids.default_grid(mics, field)
    points = _grid_points(grid)
    if points is not None:
        _grids.check_grid_size(points, mics.shape[0], search=search)
    resolve_band(band, grid, mics, field, fs, frame, c)
    batching = "scan" if n <= SCAN_FRAMES else "vmap"
    batch = max(1, min(int(batch), n, MAX_BATCH_SAMPLES // (mics.shape[0] * int(frame))))
    if search_options and search != "coarse-to-fine":
        raise ValueError("search_options only apply to search='coarse-to-fine'")
    if search == "coarse-to-fine":  # a jitted function of several levels: traced each run
        loc = _srp.make_localizer(
            mics, grid, fs, o, frame_len=frame, search_options=search_options,
            batching=batching,
        )  # fmt: skip
    else:
        loc = compiled_localizer(
            mics, grid, fs, o, frame_len=frame, batching=batching, batch=batch, cache=cache
        )
    workers = default_workers() if workers is None else int(workers)
    if workers < 1:
        raise ValueError(f"workers must be a positive number of threads, got {workers!r}")
    estimates, power, valid, status = run_localizer(
        loc, signals, np.arange(n) * int(hop), frame, batch=batch, workers=workers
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
