"""Listening: a beamformer aimed at an estimate or a track, and its WAV output.

:func:`delay_and_sum` aligns every microphone on a target and averages them, block-wise
(overlap-add), so that a moving target (a track: times and positions) is followed block
by block. Delays are fractional and applied in the frequency domain: each windowed block
sits in the middle of a zero-padded FFT buffer long enough for the largest delay, so the
shift is linear (no circular wrap) and the blocks add back exactly. The window is flat
with cosine-squared edges of ``taper`` samples (:func:`taper_window`), at hop ``block -
taper``: a rising edge and the falling edge it overlaps sum to one. ``taper = block / 2``
is the periodic Hann window at 50 % overlap (what delay-and-sum used before, and MVDR
still uses); the default :data:`DEFAULT_TAPER` (512 samples, 12 ms at 44.1 kHz) needs
1.7x fewer transforms for the paper's circle (hop 3406 instead of 1959 samples) at the
same accuracy: against the exact whole-channel fractional shift, white noise band-limited
to 8 kHz is within 1.5e-9 of its rms (Hann 1.3e-10), full-band white noise (the buffer's
periodic interpolation near Nyquist) 1.5 % (Hann 1.2 %). A fixed target is the same block
loop with the same delays in every block (before, it was one fractional shift of each
whole channel on a single FFT of the recording's length: five 2.6 M-point transforms for
a minute, ~2x the Hann block loop's time).

Delays (seconds, relative to the microphones' centroid ``r``), target ``s``:

- near field (a position, m): ``tau_m = (|s - m| - |s - r|) / c``;
- far field (a unit vector towards the source): ``tau_m = -(m - r) . u / c``.

``method="das"`` (default) weighs every microphone equally; ``method="mvdr"`` (a named
option the paper does not use) takes per-bin weights ``w = R^-1 d / (d^H R^-1 d)`` with
``d`` the steering vector and ``R`` the noise covariance estimated from ``noise`` (a
noise-only recording) or, without it, from the signals themselves (minimum power
distortionless response), loaded by ``loading * trace(R) / M`` on the diagonal.

:func:`write_listen` writes the result as a 16-bit PCM mono WAV (stdlib ``wave``; it
reads back with :func:`vinejax.wavio.read_wav`).
"""

from __future__ import annotations

import functools
import math
import os
import wave
from pathlib import Path
from typing import NamedTuple

import numpy as np

from vinejax.constants import SPEED_OF_SOUND

__all__ = [
    "DEFAULT_TAPER",
    "auto_block",
    "beam_delays",
    "delay_and_sum",
    "taper_window",
    "target_at",
    "write_listen",
]

_UNIT_TOL = 1e-3


def _positive_number(name: str, value, what: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        v = float("nan")
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be {what} > 0, got {value!r}")
    return v


def _whole(value) -> bool:
    """Whether ``value`` is a whole number (not a bool)."""
    try:
        return not isinstance(value, bool) and float(value) == int(value)
    except (TypeError, ValueError, OverflowError):
        return False


def _check_target(target, times, dim: int, field: str):
    """-> (times (L,) or None, positions (L, D))."""
    if isinstance(target, tuple) and len(target) == 2 and times is None:
        times, target = target
    pos = np.asarray(target, dtype=np.float64)
    if pos.ndim == 1:
        pos = pos[None]
        if times is not None:
            raise ValueError("times is only for a (L, D) target (a track); got a (D,) target")
    if pos.ndim != 2 or pos.shape[1] != dim or pos.shape[0] < 1:
        raise ValueError(
            f"target must be ({dim},) or (L, {dim}) like the mics, got shape {np.shape(target)}"
        )
    if not np.all(np.isfinite(pos)):
        raise ValueError("target must be finite")
    if field == "far":
        n = np.linalg.norm(pos, axis=1)
        if np.any(np.abs(n - 1.0) > _UNIT_TOL):
            raise ValueError(
                "far-field target must be unit direction vectors; got norms "
                f"{np.round(n[:5], 3).tolist()} (use field='near' for positions)"
            )
        pos = pos / n[:, None]
    if pos.shape[0] > 1:
        if times is None:
            raise ValueError("a (L, D) target (a track) needs times (L,) in seconds")
        tt = np.asarray(times, dtype=np.float64).reshape(-1)
        if tt.shape[0] != pos.shape[0]:
            raise ValueError(f"times must be ({pos.shape[0]},) like target, got {tt.shape}")
        if not np.all(np.isfinite(tt)) or np.any(np.diff(tt) < 0):
            raise ValueError("times must be finite and non-decreasing (s)")
        return tt, pos
    return None, pos


def target_at(t, times, positions, field: str = "near") -> np.ndarray:
    """Track position(s) at time(s) ``t``: linear interpolation, held before/after the track.

    Args:
        t: ``(...)`` seconds.
        times: ``(L,)`` non-decreasing seconds; None for a fixed target.
        positions: ``(L, D)`` positions (m) or unit directions (far field: renormalized).

    Returns:
        ``(..., D)``.
    """
    t = np.asarray(t, dtype=np.float64)
    positions = np.asarray(positions, dtype=np.float64)
    if times is None or positions.shape[0] == 1:
        return np.broadcast_to(positions[0], t.shape + positions.shape[1:]).copy()
    out = np.stack([np.interp(t, times, positions[:, d]) for d in range(positions.shape[1])], -1)
    if field == "far":
        n = np.linalg.norm(out, axis=-1, keepdims=True)
        out = out / np.maximum(n, 1e-12)
    return out


def beam_delays(mics, target, field: str = "near", c: float = SPEED_OF_SOUND) -> np.ndarray:
    """Arrival delays (s) of a target at each microphone relative to the mics' centroid.

    Args:
        mics: ``(M, D)`` m.
        target: ``(..., D)`` positions (m) or unit directions (far field).

    Returns:
        ``(..., M)`` seconds (positive: later than at the centroid).
    """
    mics = np.asarray(mics, dtype=np.float64)
    s = np.asarray(target, dtype=np.float64)[..., None, :]
    ref = mics.mean(axis=0)
    if field == "near":
        return (np.linalg.norm(s - mics, axis=-1) - np.linalg.norm(s - ref, axis=-1)) / c
    if field == "far":
        return -np.sum((mics - ref) * s, axis=-1) / c
    raise ValueError(f"field must be 'near' or 'far', got {field!r}")


#: the block whose FFT buffer :func:`auto_block` fills (the paper's frame length)
BASE_BLOCK = 2048
#: samples of each cosine-squared edge of delay-and-sum's blocks (:func:`taper_window`; at
#: most half the block): the blocks overlap by this much (see the module docstring)
DEFAULT_TAPER = 512


def taper_window(block: int, taper: int) -> np.ndarray:
    """``(block,)`` float64 window: ``sin^2(pi i / (2 taper))`` over its first ``taper``
    samples, one in between, ``cos^2(pi i / (2 taper))`` over its last ``taper``; at hop
    ``block - taper`` the overlapping edges sum to one. ``taper = block / 2``: the periodic
    Hann window ``0.5 - 0.5 cos(2 pi i / block)``."""
    i = np.arange(int(taper), dtype=np.float64)
    win = np.ones(int(block))
    win[: i.size] = np.sin(np.pi * i / (2 * taper)) ** 2
    win[win.size - i.size :] = np.cos(np.pi * i / (2 * taper)) ** 2
    return win


def _delay_pad(mics: np.ndarray, fs: float, c: float) -> int:
    """Zero samples each side of a block: the largest delay any target can give (the
    array's aperture / c) plus 8."""
    m = np.asarray(mics, np.float64)
    span = np.max(np.linalg.norm(m[:, None] - m[None], axis=-1)) if m.shape[0] > 1 else 0.0
    return int(math.ceil(span / c * fs)) + 8


def _buffer_size(block: int, pad_each: int) -> int:
    """FFT points of a block: the power of two holding it and ``pad_each`` on each side."""
    return 1 << (int(block) + 2 * int(pad_each) - 1).bit_length()


def auto_block(pad_each: int) -> int:
    """The default block: the longest even block that :data:`BASE_BLOCK`'s FFT buffer
    holds beside ``pad_each`` zero samples each side. The buffer, not the block, sets
    the cost of a transform, so this block needs about half the transforms of
    :data:`BASE_BLOCK` for the same output (a block longer than 2048 samples follows a
    moving target at hop ``block - taper``: 77 ms for the paper's circle at 44.1 kHz)."""
    n = _buffer_size(BASE_BLOCK, pad_each)
    return (n - 2 * int(pad_each)) // 2 * 2


def delay_and_sum(
    signals,
    mics,
    fs: float,
    target,
    *,
    field: str = "near",
    c: float = SPEED_OF_SOUND,
    times=None,
    block: int | None = None,
    taper: int | None = None,
    method: str = "das",
    noise=None,
    loading: float = 1e-2,
    cache: bool = False,
) -> np.ndarray:
    """Beamformer output aimed at a fixed target or a track.

    Args:
        signals: ``(M, T)`` samples of the M microphones.
        mics: ``(M, D)`` microphone positions, m.
        fs: sample rate, Hz.
        target: ``(D,)`` position (m, near field) or unit direction (far field); or
            ``(L, D)`` positions of a track with ``times``; or a ``(times, positions)``
            tuple. A track is followed block by block (its position at each block's centre,
            interpolated; held before its first and after its last time).
        field: ``"near"`` or ``"far"``.
        c: speed of sound, m/s.
        times: ``(L,)`` seconds from the first sample, for a ``(L, D)`` target.
        block: samples per block (even, >= 16; hop = block - taper); None (default): the
            longest even block that the FFT buffer of a 2048-sample block holds beside
            twice the largest delay (:func:`auto_block`: 3918 samples for the paper's
            circle at 44.1 kHz in a 4096-point buffer), half the transforms of 2048;
            MVDR's default stays 2048 (its covariance needs the blocks: with the longer
            block its gain fell 0.4 dB in the tests' diffuse scene).
        taper: samples of each block's cosine-squared edges, 1 .. block / 2 (hop = block -
            taper; see the module docstring); None (default): :data:`DEFAULT_TAPER`, or
            half the block if that is shorter. MVDR always uses ``block / 2`` (Hann).
        method: ``"das"`` (delay-and-sum) or ``"mvdr"`` (see the module docstring).
        noise: ``(M, Tn)`` noise-only samples for MVDR's covariance (default: the signals).
        loading: MVDR diagonal loading, a fraction of the mean noise power per bin.
        cache: keep the compiled block kernel of delay-and-sum on disk
            (:mod:`vinejax.localizer_cache`), so that a repeated command compiles nothing.

    Returns:
        ``(T,)`` float64 output, in the units of ``signals`` (a source at the target keeps
        its amplitude at the centroid, up to the near-field spreading).
    """
    x = np.asarray(signals, dtype=np.float32)  # float32 is all the blocks use
    mics = np.asarray(mics, dtype=np.float64)
    if mics.ndim != 2 or mics.shape[1] not in (2, 3) or mics.shape[0] < 1:
        raise ValueError(f"mics must be (M, 2) or (M, 3), got shape {mics.shape}")
    m_count, dim = mics.shape
    if x.ndim != 2 or x.shape[0] != m_count:
        raise ValueError(f"signals must be ({m_count}, T) for the {m_count} mics, got {x.shape}")
    if x.size and not (math.isfinite(np.min(x)) and math.isfinite(np.max(x))):  # NaN spreads
        raise ValueError("signals must be finite (no NaN/inf samples)")
    fs = _positive_number("fs", fs, "a sample rate (Hz)")
    c = _positive_number("c", c, "a speed of sound (m/s)")
    if field not in ("near", "far"):
        raise ValueError(f"field must be 'near' or 'far', got {field!r}")
    if block is not None and (int(block) != block or block < 16 or block % 2):
        raise ValueError(f"block must be an even number of samples >= 16, got {block!r}")
    if method not in ("das", "mvdr"):
        raise ValueError(f"method must be 'das' or 'mvdr', got {method!r}")
    if not (isinstance(loading, (int, float)) and math.isfinite(loading) and loading >= 0):
        raise ValueError(f"loading must be a number >= 0, got {loading!r}")
    tt, pos = _check_target(target, times, dim, field)
    pad_each = _delay_pad(mics, fs, c)
    if block is None:  # MVDR keeps 2048: twice the snapshots for its covariance
        block = auto_block(pad_each) if method == "das" else BASE_BLOCK
    block = int(block)
    if method == "mvdr":
        if taper is not None and taper != block // 2:
            raise ValueError(f"taper is block / 2 = {block // 2} for method='mvdr', got {taper!r}")
        taper = block // 2
    elif taper is None:
        taper = min(DEFAULT_TAPER, block // 2)
    elif not _whole(taper) or not 1 <= taper <= block // 2:
        raise ValueError(
            f"taper must be a whole number of samples in 1 .. block / 2 = {block // 2},"
            f" got {taper!r}"
        )
    taper = int(taper)
    hop = block - taper
    n_t = x.shape[1]
    if n_t == 0:
        return np.zeros(0)

    nfft = _buffer_size(block, pad_each)
    starts = np.arange(0, n_t + block, hop)
    centres = (starts + block / 2 - block) / fs  # seconds in the unpadded signal
    aim = target_at(centres, tt, pos, field)  # (nb, D)
    tau = beam_delays(mics, aim, field, c)  # (nb, M)
    if method == "das":  # a track or a fixed target (the same delays in every block)
        return _das_blocks(x, tau, fs, block, taper, nfft, bool(cache))
    off = (nfft - block) // 2
    freqs = np.fft.rfftfreq(nfft, 1.0 / fs)
    win = 0.5 - 0.5 * np.cos(2 * np.pi * np.arange(block) / block)  # periodic Hann
    xp = np.pad(x, ((0, 0), (block, block + block)))

    blocks = np.lib.stride_tricks.sliding_window_view(xp, block, axis=1)[:, ::hop]
    win32 = win.astype(np.float32)

    def spectra(idx):  # float32 / complex64: audio needs no more, and it halves the traffic
        # each block as if at ``off`` in a zero buffer of nfft, up to the phase ``at_off``
        # (common to every microphone, applied to the output below)
        return np.fft.rfft(np.swapaxes(blocks[:, idx], 0, 1) * win32, n=nfft, axis=-1)

    at_off = np.exp((-2j * np.pi * off / nfft) * np.arange(freqs.size)).astype(np.complex64)

    chunks = [np.arange(i, min(i + _CHUNK, len(starts))) for i in range(0, len(starts), _CHUNK)]
    # MVDR: the noise covariance per bin
    r = np.zeros((freqs.size, m_count, m_count), dtype=np.complex128)
    count = 0
    if noise is not None:
        nz = np.asarray(noise, dtype=np.float64)
        if nz.ndim != 2 or nz.shape[0] != m_count or nz.shape[1] < block:
            raise ValueError(
                f"noise must be ({m_count}, Tn) with Tn >= block = {block}, got {nz.shape}"
            )
        for s in range(0, nz.shape[1] - block + 1, hop):
            buf = np.zeros((m_count, nfft))
            buf[:, off : off + block] = nz[:, s : s + block] * win
            z = np.fft.rfft(buf, axis=-1).T  # (F, M)
            r += z[:, :, None] * z[:, None, :].conj()
            count += 1
    else:
        for idx in chunks:
            z = np.transpose(spectra(idx), (2, 0, 1))  # (F, b, M)
            r += np.einsum("fbm,fbn->fmn", z, z.conj())
            count += len(idx)
    r /= max(count, 1)
    load = loading * np.real(np.trace(r, axis1=1, axis2=2)) / m_count
    r += (load + 1e-20)[:, None, None] * np.eye(m_count)
    r_inv = np.linalg.inv(r)  # (F, M, M)

    # a fixed target: one steering matrix for every block
    fixed = None
    if tt is None:
        fixed = np.exp((-2j * np.pi) * (tau[:1, :, None] * freqs)).astype(np.complex64)
    # overlap-add in hop-long pieces: block k's piece j lands on row k + j of ``rows``
    # (so sample i of block k's buffer at k * hop + i, i.e. at k * hop - off + i of the
    # padded signal, which starts ``block`` before the first sample)
    n_piece = -(-nfft // hop)
    rows = np.zeros((len(starts) + n_piece, hop))
    for idx in chunks:
        z = spectra(idx)  # (b, M, F)
        # steering d_m = exp(-j w tau_m): the target as received at mic m
        if fixed is not None:
            d = fixed
        else:
            ph = ((-2 * np.pi) * tau[idx][:, :, None] * freqs).astype(np.float32)
            d = np.empty(ph.shape, np.complex64)  # exp(j ph): float32 cos/sin are ~8x faster
            d.real = np.cos(ph)
            d.imag = np.sin(ph)
        dd = np.transpose(np.broadcast_to(d, z.shape), (2, 0, 1))  # (F, b, M)
        rd = np.einsum("fmn,fbn->fbm", r_inv, dd)
        w = rd / np.sum(dd.conj() * rd, axis=-1, keepdims=True)
        y = np.sum(np.transpose(w, (1, 2, 0)).conj() * z, axis=1)  # y = w^H x
        yt = np.fft.irfft(y * at_off, n=nfft, axis=-1)  # (b, nfft)
        yt = np.pad(yt, ((0, 0), (0, n_piece * hop - nfft))).reshape(len(idx), n_piece, hop)
        for j in range(n_piece):
            rows[idx + j] += yt[:, j]
    return rows.reshape(-1)[off + block : off + block + n_t]


#: samples per piece of :func:`write_listen`'s quantization (float64: 512 kB, in cache)
_QUANT_STEP = 1 << 16

#: blocks per FFT call of :func:`delay_and_sum`'s MVDR path
_CHUNK = 64

#: blocks per call of the delay-and-sum block kernel (:func:`_block_kernel`: one compiled
#: shape for every recording; the last call is padded with silent blocks)
KERNEL_BLOCKS = 128

#: steering factor split of :func:`_das_blocks`: bin ``f = _SPLIT a + b``
_SPLIT = 64


def _das_blocks(
    x: np.ndarray, tau: np.ndarray, fs: float, block: int, taper: int, nfft: int, cache: bool
) -> np.ndarray:
    """Delay-and-sum of every block aimed at its own delays: ``(T,)`` float64.

    Block ``k`` (``x``'s samples ``k hop - block .. k hop``, zeros outside the signal) is
    windowed (:func:`taper_window`), Fourier transformed on ``nfft`` points, steered by
    ``exp(2j pi f
    cycles[k, m])`` per bin ``f`` (``cycles = tau fs / nfft - off / nfft``: the delay
    ``tau (K, M)`` s and the buffer offset ``off = (nfft - block) / 2``, in cycles per
    bin), averaged over the microphones, transformed back and overlap-added at hop
    ``block - taper``: sample ``i`` of block ``k``'s buffer lands at ``k hop - off + i`` of
    the signal padded by ``block`` in front.

    In :data:`KERNEL_BLOCKS` blocks per call of :func:`_block_kernel` (XLA's FFT; the
    blocks are cut from the call's samples and overlap-added inside it), the calls on
    every core (:func:`vinejax.pipeline.default_workers` threads), their outputs added
    in call order (the result does not depend on the threads). The steering is the
    product of two small tables, ``exp(2j pi cycles (_SPLIT a))`` and ``exp(2j pi cycles
    b)``: one complex product per bin instead of a cosine and a sine; their phases are
    reduced modulo one cycle in float64, then float32 cosines and sines
    (:func:`_unit_phasors`: ~1e-7 rad at every bin).
    """
    m_count, n_t = x.shape
    hop = block - taper
    off = (nfft - block) // 2
    n_blocks = tau.shape[0]
    kernel = _block_kernel(m_count, block, taper, nfft, bool(cache))
    size = KERNEL_BLOCKS
    n_calls = -(-n_blocks // size)
    n_piece = kernel.n_piece
    import threading

    from vinejax.pipeline import aligned_zeros, default_workers

    width = (size + 1) * hop
    cycles = np.zeros((n_calls * size, m_count))
    cycles[:n_blocks] = tau * (fs / nfft) - off / nfft
    coarse = np.arange(kernel.n_coarse, dtype=np.float64) * kernel.split
    fine = np.arange(kernel.split, dtype=np.float64)
    win = taper_window(block, taper).astype(np.float32)
    local = threading.local()  # one input buffer per thread, aligned: XLA reads it in place

    def call(c: int) -> np.ndarray:
        i = c * size
        seg = getattr(local, "seg", None)
        if seg is None:
            seg = local.seg = aligned_zeros((m_count, width), np.float32)
        # block k covers samples k hop - block .. k hop of x (zeros outside the signal)
        a = i * hop - block
        lo, hi = max(a, 0), min(a + width, n_t)
        if lo > a or hi < a + width:
            seg[:] = 0.0
        if hi > lo:
            seg[:, lo - a : hi - a] = x[:, lo:hi]
        cyc = cycles[i : i + size, :, None]
        args = (seg, win, _unit_phasors(cyc * coarse), _unit_phasors(cyc * fine))
        return np.asarray(kernel(args))  # waits: the buffer is free for the next call

    rows = np.zeros((n_calls * size + n_piece, hop))
    workers = min(default_workers(), n_calls)
    if workers > 1:  # calls on every core (XLA's FFT runs on one; it releases the GIL)
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(workers) as pool:
            outs = pool.map(call, range(n_calls))
            for c, out in enumerate(outs):  # added in call order: the same sums
                rows[c * size : c * size + size + n_piece - 1] += out
    else:
        for c in range(n_calls):
            rows[c * size : c * size + size + n_piece - 1] += call(c)
    return rows.reshape(-1)[off + block : off + block + n_t]


def _unit_phasors(cycles: np.ndarray) -> np.ndarray:
    """``exp(2j pi cycles)`` as complex64: the phase reduced modulo one cycle in float64,
    then float32 cosines and sines (exact to ~1e-7 rad; ~8x faster than complex exp)."""
    ph = (2 * np.pi * np.mod(cycles, 1.0)).astype(np.float32)
    out = np.empty(ph.shape, np.complex64)
    out.real = np.cos(ph)
    out.imag = np.sin(ph)
    return out


class _Kernel(NamedTuple):
    """A compiled :func:`_block_kernel` and its sizes."""

    fn: object
    nfft: int
    split: int
    n_coarse: int
    n_piece: int

    def __call__(self, args):
        return self.fn(args)


@functools.lru_cache(maxsize=8)
def _block_kernel(m_count: int, block: int, taper: int, nfft: int, cache: bool = False) -> _Kernel:
    """Compiled delay-and-sum of :data:`KERNEL_BLOCKS` blocks (:func:`_das_blocks`).

    Input: one tuple ``(seg (M, (K + 1) hop), win (block,), ph_hi (K, M, A), ph_lo (K, M,
    _SPLIT))`` (float32: the samples of the ``K`` blocks, block ``k`` being ``seg[:, k hop
    : k hop + block]``; the window; the steering tables' phases in cycles). Output ``(K +
    n_piece - 1, hop)`` float32: the blocks' ``nfft``-sample outputs overlap-added in
    hop-long rows (block ``k``'s sample ``j hop + i`` on row ``k + j``, column ``i``).
    With ``cache`` the executable is kept on disk (:mod:`vinejax.localizer_cache`, keyed
    by this module's source too)."""
    import jax
    import jax.numpy as jnp

    from vinejax import localizer_cache

    k_blocks, hop = KERNEL_BLOCKS, block - taper
    split = min(_SPLIT, nfft // 2)  # nfft is a power of two: split divides nfft / 2
    n_coarse = nfft // 2 // split + 1
    n_piece = -(-nfft // hop)

    def run(args):
        seg, win, hi, lo = args
        pieces = seg.reshape(m_count, k_blocks + 1, hop)
        # block k: piece k and the first ``taper`` samples of piece k + 1 (taper <= hop)
        blocks = jnp.concatenate([pieces[:, :-1], pieces[:, 1:, :taper]], axis=-1)  # (M,K,B)
        z = jnp.fft.rfft(jnp.swapaxes(blocks, 0, 1) * win, n=nfft, axis=-1)  # (K, M, F)
        # bins 0 .. nfft / 2 - 1 are hi[a] lo[b] at f = _SPLIT a + b; the last bin (nfft / 2,
        # a multiple of _SPLIT) is hi[-1] (a slice of the full product costs ~3x more)
        h = nfft // 2
        steer = (hi[..., : h // split, None] * lo[..., None, :]).reshape(k_blocks, m_count, h)
        y = jnp.concatenate(
            [jnp.mean(z[..., :h] * steer, axis=1), jnp.mean(z[..., h:] * hi[..., -1:], axis=1)],
            axis=-1,
        )
        y = jnp.fft.irfft(y, n=nfft, axis=-1)
        # overlap-add: piece j of block k (samples j hop .. (j + 1) hop) on row k + j, the
        # pieces cut from y as they are (padding y to n_piece hop first cost ~10 % more)
        cuts = [(j * hop, min((j + 1) * hop, nfft)) for j in range(n_piece)]
        return sum(
            jnp.pad(y[:, a:b], ((j, n_piece - 1 - j), (0, hop - (b - a))))
            for j, (a, b) in enumerate(cuts)
        )

    example = (
        jax.ShapeDtypeStruct((m_count, (k_blocks + 1) * hop), np.float32),
        jax.ShapeDtypeStruct((block,), np.float32),
        jax.ShapeDtypeStruct((k_blocks, m_count, n_coarse), np.complex64),
        jax.ShapeDtypeStruct((k_blocks, m_count, split), np.complex64),
    )
    tag = localizer_cache.module_tag(__file__)
    key = localizer_cache.localizer_key(
        np.zeros((m_count, 2), np.float32), np.zeros((1, 2), np.float32), 1.0,
        f"rescue.listen block kernel nfft={nfft} split={split} taper={taper} listen {tag}",
        frame_len=block, batching="listen", batch_shape=(k_blocks, m_count, block),
    )  # fmt: skip
    fn, _ = localizer_cache.cached_compile(
        lambda: run, key, example, use_cache=cache, check="first call"
    )
    return _Kernel(fn, nfft, split, n_coarse, n_piece)


def write_listen(path: str | os.PathLike, signal, fs: float, *, normalize: bool = True) -> float:
    """Write a beamformer output as a 16-bit PCM mono WAV.

    Args:
        path: output file; its folder must exist.
        signal: ``(T,)`` samples.
        fs: sample rate, Hz (an integer number of Hz is written).
        normalize: scale the peak to 0.9 of full scale (default); otherwise samples are
            taken at full scale +-1 and clipped.

    Returns:
        The gain applied to ``signal`` before quantization.
    """
    p = Path(path)
    y = np.asarray(signal, dtype=np.float64)
    if y.ndim != 1:
        raise ValueError(f"signal must be (T,) mono samples, got shape {y.shape}")
    # the largest |sample| from the extremes (no |y| copy); NaN or inf if any sample is
    peak = max(float(np.max(y)), -float(np.min(y))) if y.size else 0.0
    if not math.isfinite(peak):
        raise ValueError("signal must be finite (no NaN/inf samples)")
    try:
        whole = math.isfinite(float(fs)) and float(fs) >= 1 and float(fs).is_integer()
    except (TypeError, ValueError):
        whole = False
    if not whole:
        raise ValueError(f"fs must be a whole positive number of Hz for a WAV, got {fs!r}")
    if p.is_dir():
        raise ValueError(f"listen path {p} is a folder; give a file name such as {p / 'out.wav'}")
    if not p.parent.is_dir():
        raise ValueError(f"listen path {p}: folder {p.parent} does not exist")
    if not os.access(p.parent, os.W_OK) or (p.exists() and not os.access(p, os.W_OK)):
        raise ValueError(f"listen path {p} cannot be written (permission denied)")
    gain = 0.9 / peak if normalize and peak > 0 else 1.0
    # full scale +-1 <-> +-32768 as vinejax.wavio.wav_to_float reads it (+1 clips to 32767);
    # in cache-sized pieces, in place (a minute at 44.1 kHz: ~10 ms, not ~35 ms for whole-
    # length temporaries), each step the same float64 operation as on the whole signal
    data = bytearray(2 * y.size)
    q = np.frombuffer(data, "<i2")
    t = np.empty(min(_QUANT_STEP, y.size))
    for i in range(0, y.size, _QUANT_STEP):
        piece = t[: min(_QUANT_STEP, y.size - i)]
        np.multiply(y[i : i + piece.size], gain, out=piece)
        piece *= 32768.0
        np.round(piece, out=piece)
        q[i : i + piece.size] = np.clip(piece, -32768, 32767, out=piece)
    try:
        with wave.open(str(p), "wb") as w:
            w.setnchannels(1)
            w.setsampwidth(2)
            w.setframerate(int(fs))
            w.writeframes(data)
    except OSError as exc:
        raise ValueError(f"listen path {p} cannot be written: {exc.strerror or exc}") from None
    return gain
