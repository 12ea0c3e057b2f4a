"""GCC-PHAT and SRP-PHAT maps, vectorized and jit-compiled.

The SRP-PHAT functional of the paper (eqs. 1-3) for a frame ``n`` and a candidate
``x`` is the sum over the ``P = M (M - 1) / 2`` microphone pairs of the PHAT-weighted
generalized cross-correlation evaluated at the pair's theoretical TDOA::

    P'(x) = sum_{k<l} R_kl(tau_kl(x)),
    R_kl(tau) = (1/K) sum_{f in band} Re{ Psi_kl(f) exp(j 2 pi f tau) },
    Psi_kl(f) = X_k(f) X_l*(f) / |X_k(f) X_l(f)|,

with ``tau_kl(x) = tau_k(x) - tau_l(x)`` from eq. (2) (near field, ``tau_m =
||x - r_m|| / c``) or eq. (5) (far field, ``tau_m = -r_m . u / c``). ``K`` is the
number of rfft bins in the band, so an ideal pair contributes 1 and maps lie in
``[-P, P]``. The DC and Nyquist bins are never used (they carry no delay
information); ``band=(fmin, fmax)`` restricts the bins further.

Two evaluation methods compute the same functional:

* ``"fast"``: GCC-PHAT by zero-padded inverse FFT (``interp`` times oversampled)
  and linear interpolation of each pair's GCC at the candidate lag. The lag
  table can be precomputed for a fixed geometry (:func:`make_localizer`): this is
  the real-time path.
* ``"exact"``: frequency-domain steering, evaluated through the beamformer
  identity ``sum_f |sum_m Xt_m(f) e^{j w tau_m}|^2 = diag + 2 P'(x)`` in
  ``O(G M K)`` instead of ``O(G P K)``. It is smooth in the microphone positions,
  so use it for gradients (array design).

Shapes: ``frames (..., M, N)`` real samples, ``mics (M, D)`` metres, ``grid (G,
D)`` positions (near field) or unit vectors towards the source (far field).
Leading axes of ``frames`` are batch axes; every function is pure in its array
arguments, so ``jax.vmap`` over geometries works.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vinejax import arraycheck as _arraycheck
from vinejax import peaks as _peaks

__all__ = [
    "SPEED_OF_SOUND",
    "STATUS_MESSAGES",
    "Estimate",
    "pair_indices",
    "band_bins",
    "near_delays",
    "far_delays",
    "spectra",
    "phat",
    "gcc_phat",
    "srp_map",
    "srp_map_from_spectra",
    "localize_frames",
    "make_localizer",
    "frame_status",
    "auto_band",
]

SPEED_OF_SOUND = 343.0
FIELDS = ("near", "far")
METHODS = ("fast", "exact")
SEARCHES = ("exhaustive", "coarse-to-fine")

#: Meaning of ``Estimate.status`` codes.
STATUS_MESSAGES = {
    0: "ok",
    1: "non-finite samples (NaN or inf) in the frame",
    2: "silent frame: fewer than two microphones carry signal",
}


class Estimate(NamedTuple):
    """Per-frame localization result (all leading axes are the frames' batch axes).

    Attributes:
      estimate: ``(..., D)`` position in metres (near field) or unit direction
        vector (far field); refined below the grid spacing when requested.
        Zero where ``valid`` is False.
      index: ``(...,)`` int32 grid index of the map maximum.
      power: ``(...,)`` map value at the maximum, in pair units (``[-P, P]``).
      valid: ``(...,)`` bool, False when the frame could not be localized.
      status: ``(...,)`` int32 code, see :data:`STATUS_MESSAGES`.
      map: ``(..., G)`` SRP map, or None when not requested.
    """

    estimate: jax.Array
    index: jax.Array
    power: jax.Array
    valid: jax.Array
    status: jax.Array
    map: jax.Array | None = None


# --------------------------------------------------------------------------- helpers


def pair_indices(num_mics: int) -> np.ndarray:
    """All microphone pairs ``(k, l)`` with ``k < l``: ``(P, 2)`` int array."""
    if int(num_mics) != num_mics or num_mics < 2:
        raise ValueError(f"need at least 2 microphones to form a pair, got M={num_mics!r}")
    k, l = np.triu_indices(int(num_mics), 1)
    return np.stack([k, l], axis=-1)


def band_bins(nfft: int, fs: float, band: tuple[float, float] | None = None) -> np.ndarray:
    """Indices of the rfft bins used by the SRP (DC and Nyquist always excluded).

    Args:
      nfft: FFT length in samples.
      fs: sample rate in Hz.
      band: optional ``(fmin, fmax)`` in Hz; bins with ``fmin <= f <= fmax`` are kept.

    Returns:
      ``(K,)`` int array of bin indices, ``K >= 1``.
    """
    _check_fs(fs)
    freqs = np.arange(nfft // 2 + 1) * (fs / nfft)
    keep = (freqs > 0) & (np.arange(nfft // 2 + 1) < nfft / 2)
    if band is not None:
        try:
            fmin, fmax = (float(b) for b in band)
        except (TypeError, ValueError):
            raise ValueError(f"band must be a pair (fmin, fmax) in Hz, got {band!r}") from None
        if not (np.isfinite(fmin) and np.isfinite(fmax)) or fmin < 0 or fmax <= fmin:
            raise ValueError(f"band must satisfy 0 <= fmin < fmax (Hz), got {band!r}")
        keep &= (freqs >= fmin) & (freqs <= fmax)
    bins = np.nonzero(keep)[0]
    if bins.size == 0:
        raise ValueError(
            f"band {band!r} contains no rfft bin between DC and Nyquist for nfft={nfft}, fs={fs}:"
            " widen the band"
        )
    return bins


def auto_band(
    grid,
    mics,
    field: str,
    fs: float,
    c: float = SPEED_OF_SOUND,
    *,
    far_range: float = 2.0,
) -> tuple[float, float]:
    """Band that keeps a grid (and the far-field model) from aliasing the map.

    A broadband PHAT peak is about ``c / f_max`` wide; a grid coarser than that
    samples it between its points and the argmax jumps to a sidelobe (theory
    notes 1.4: sufficient condition ``dx < c / (4 f_max)``). We use the looser
    ``f_max = c / (2 dx)`` for near-field grids of spacing ``dx`` (a 5 cm grid
    uses up to 3.43 kHz). For direction grids of angular spacing ``dphi`` and
    array aperture ``d_max`` the grid rule is ``f_max = c / (d_max dphi)``, and
    the plane-wave model itself must hold: a source at ``far_range`` (default
    2 m, the paper's far-field distance) bends the wavefront by about
    ``(d_max / 2)^2 / (2 far_range)`` across the array, which must stay below a
    quarter wavelength, ``f_max <= c / (4 * that)``. Without that limit a 2 m
    source seen by the 0.33 m circle is biased by ~6 degrees at full band.
    ``far_range=math.inf`` (true plane waves, e.g. simulated far-field
    scenarios) keeps only the grid rule.

    Returns:
      ``(0.0, f_max)`` in Hz, capped at Nyquist.
    """
    from vinejax.grids import grid_resolution

    g = np.asarray(grid, dtype=np.float64)
    if g.shape[0] < 2:
        return (0.0, fs / 2)
    res = grid_resolution(g)
    if field == "near":
        fmax = c / (2 * res)
    else:
        m = np.asarray(mics, dtype=np.float64)
        d_max = max(float(np.max(np.linalg.norm(m[:, None] - m[None], axis=-1))), 1e-6)
        if not far_range > 0:
            raise ValueError(f"far_range must be > 0 m (math.inf: plane waves); got {far_range!r}")
        fmax = c / (d_max * res)
        if math.isfinite(far_range):
            bend = (d_max / 2) ** 2 / (2 * far_range)
            fmax = min(fmax, c / (4 * bend))
    return (0.0, float(min(fmax, fs / 2)))


def _resolve_band(band, grid, mics, field, fs, c):
    if isinstance(band, str):
        if band != "auto":
            raise ValueError(f"band must be None, 'auto' or (fmin, fmax) in Hz, got {band!r}")
        return auto_band(grid, mics, field, fs, c)
    return None if band is None else tuple(float(b) for b in band)


def _check_fs(fs) -> None:
    if isinstance(fs, jax.core.Tracer):
        raise ValueError("fs must be a concrete Python number (it fixes the frequency axis)")
    if not np.isscalar(fs) or not np.isfinite(fs) or fs <= 0:
        raise ValueError(f"fs must be a positive sample rate in Hz, got {fs!r}")


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _check_geometry(mics, grid, field: str, *, num_channels: int | None = None) -> None:
    if field not in FIELDS:
        raise ValueError(f"field must be 'near' or 'far', got {field!r}")
    if mics.ndim != 2 or mics.shape[1] not in (2, 3):
        raise ValueError(f"mics must have shape (M, 2) or (M, 3) in metres, got {mics.shape}")
    if mics.shape[0] < 2:
        raise ValueError(f"mics must hold at least 2 microphones, got M={mics.shape[0]}")
    if grid.ndim != 2 or grid.shape[1] != mics.shape[1]:
        raise ValueError(
            f"grid must have shape (G, {mics.shape[1]}) to match mics (M, {mics.shape[1]}),"
            f" got {grid.shape}"
        )
    if grid.shape[0] == 0:
        raise ValueError("grid is empty (G = 0): give at least one candidate point or direction")
    if num_channels is not None and num_channels != mics.shape[0]:
        raise ValueError(
            f"frames have {num_channels} channels but mics lists {mics.shape[0]} microphones:"
            " channel k must be microphone k"
        )
    for name, arr in (("mics", mics), ("grid", grid)):
        if _is_concrete(arr) and not bool(np.all(np.isfinite(np.asarray(arr)))):
            raise ValueError(f"{name} contains NaN or inf")
    if _is_concrete(mics):
        _arraycheck.check_mics(np.asarray(mics))  # zero aperture, coincident microphones


def _check_frames(frames) -> None:
    if frames.ndim < 2:
        raise ValueError(f"frames must have shape (..., M, N), got {frames.shape}")
    if frames.shape[-1] < 4:
        raise ValueError(
            f"frames must hold at least 4 samples per channel, got N={frames.shape[-1]}"
        )
    if jnp.iscomplexobj(frames):
        raise ValueError("frames must be real samples; pass spectra to srp_map_from_spectra")


def near_delays(mics: jax.Array, points: jax.Array, c: float = SPEED_OF_SOUND) -> jax.Array:
    """Propagation delays from candidate points to microphones, eq. (2) terms.

    Args:
      mics: ``(M, D)`` microphone positions (m).
      points: ``(G, D)`` candidate source positions (m).
      c: speed of sound (m/s).

    Returns:
      ``(G, M)`` delays ``||x_g - r_m|| / c`` in seconds (differentiable, also
      where a candidate coincides with a microphone).
    """
    # one coordinate at a time: XLA:CPU runs this 10-30x faster than a (G, M, D)
    # difference reduced over its short last axis (same values, same gradients)
    sq = None
    for d in range(points.shape[-1]):
        t = points[:, d, None] - mics[None, :, d]
        sq = t * t if sq is None else sq + t * t
    return jnp.sqrt(sq + 1e-12) / c


def far_delays(mics: jax.Array, directions: jax.Array, c: float = SPEED_OF_SOUND) -> jax.Array:
    """Plane-wave delays, eq. (5) terms: ``(G, M)`` seconds ``-r_m . u_g / c``.

    ``directions`` are ``(G, D)`` unit vectors pointing from the array to the
    source, so a microphone further along ``u`` hears the wave earlier.
    """
    return -(directions @ mics.T) / c


def _delays(mics, grid, field: str, c: float):
    return near_delays(mics, grid, c) if field == "near" else far_delays(mics, grid, c)


def spectra(frames: jax.Array, nfft: int | None = None) -> jax.Array:
    """rfft of each channel: ``(..., M, N) -> (..., M, nfft // 2 + 1)`` complex64."""
    return jnp.fft.rfft(frames, n=nfft, axis=-1)


def phat(spec: jax.Array) -> jax.Array:
    """PHAT whitening ``X / |X|``, safe at zero magnitude (no NaN, finite gradients).

    Uses ``X * rsqrt(|X|^2 + eps^2)`` with ``eps`` tied (without gradient) to the
    channel's mean power, so a silent bin maps to 0 instead of NaN.
    """
    p = spec.real**2 + spec.imag**2
    scale = jax.lax.stop_gradient(jnp.mean(p, axis=-1, keepdims=True))
    eps2 = 1e-12 * scale + 1e-20  # floor keeps d rsqrt finite in float32
    return spec * jax.lax.rsqrt(p + eps2)


def frame_status(frames: jax.Array) -> jax.Array:
    """Status code per frame (``(..., M, N) -> (...,)`` int32): 0 ok, 1 non-finite, 2 silent."""
    finite = jnp.all(jnp.isfinite(frames), axis=(-1, -2))
    clean = jnp.where(jnp.isfinite(frames), frames, 0.0)
    energy = jnp.sum(clean * clean, axis=-1)
    active = jnp.sum(energy > 1e-30 * frames.shape[-1], axis=-1)
    return jnp.where(~finite, 1, jnp.where(active < 2, 2, 0)).astype(jnp.int32)


def _sanitize(frames):
    return jnp.where(jnp.isfinite(frames), frames, 0.0)


# --------------------------------------------------------------------------- exact method


def _exact_map(spec, mics, grid, fs, nfft, bins, field, c, chunk):
    """Exact steering map from spectra ``(..., M, F)``: ``(..., G)``."""
    xt = phat(spec)[..., jnp.asarray(bins)]  # (..., M, K)
    k = bins.size
    omega = jnp.asarray(2 * np.pi * bins * fs / nfft, dtype=jnp.float32)  # (K,)
    diag = jnp.sum(xt.real**2 + xt.imag**2, axis=(-1, -2)) / k  # (...)

    def block(g):
        tau = _delays(mics, g, field, c)  # (g, M)
        ph = tau[:, :, None] * omega  # (g, M, K)
        steer = jax.lax.complex(jnp.cos(ph), jnp.sin(ph))
        b = jnp.einsum("...mk,gmk->...gk", xt, steer)
        return jnp.sum(b.real**2 + b.imag**2, axis=-1)  # (..., g)

    num = grid.shape[0]
    if chunk is None or chunk >= num:
        power = block(grid)
    else:
        pad = (-num) % chunk
        g = jnp.concatenate([grid, jnp.broadcast_to(grid[:1], (pad, grid.shape[1]))], axis=0)
        blocks = jax.lax.map(block, g.reshape(-1, chunk, grid.shape[1]))  # (nb, ..., chunk)
        power = jnp.moveaxis(blocks, 0, -2).reshape(*blocks.shape[1:-1], -1)[..., :num]
    return 0.5 * (power / k - diag[..., None])


# --------------------------------------------------------------------------- fast method


def gcc_phat(
    frames: jax.Array,
    fs: float,
    *,
    band: tuple[float, float] | None = None,
    interp: int = 1,
) -> jax.Array:
    """GCC-PHAT of every microphone pair, eq. (1), oversampled ``interp`` times.

    Args:
      frames: ``(..., M, N)`` samples.
      fs: sample rate (Hz).
      band: optional ``(fmin, fmax)`` (Hz).
      interp: lag oversampling factor; lag ``i`` is ``i / (interp fs)`` seconds,
        negative lags wrap around to the end.

    Returns:
      ``(..., P, interp * N)`` float32, normalised so an ideal pair peaks at 1.
    """
    _check_frames(frames)
    n = frames.shape[-1]
    bins = band_bins(n, fs, band)
    return _gcc(spectra(frames), pair_indices(frames.shape[-2]), bins, n, int(interp))


def _gcc(spec, pairs, bins, nfft, interp):
    xt = phat(spec)
    mask = np.zeros(nfft // 2 + 1, np.float32)
    mask[bins] = 1.0
    cross = xt[..., pairs[:, 0], :] * jnp.conj(xt[..., pairs[:, 1], :]) * mask
    n_out = interp * nfft
    # irfft(Y, n) = (1/n) sum_k w_k Re{Y_k e^{...}}, w_k = 2 inside the band: rescale to 1/K.
    return jnp.fft.irfft(cross, n=n_out, axis=-1) * (n_out / (2.0 * bins.size))


def _lag_table(tdoa, fs, interp, n_out):
    """Flat gather indices and weights for linear lag interpolation: ``(G, P)`` each."""
    pos = tdoa * (fs * interp)
    i0 = jnp.floor(pos)
    frac = pos - i0
    i0 = i0.astype(jnp.int32)
    p = tdoa.shape[-1]
    base = (jnp.arange(p, dtype=jnp.int32) * n_out)[None, :]
    idx0 = base + jnp.mod(i0, n_out)
    idx1 = base + jnp.mod(i0 + 1, n_out)
    return idx0, idx1, frac.astype(jnp.float32)


def _np_lag_table(mics, grid, field, c, pairs, fs, interp, nfft):
    """:func:`_lag_table` of the geometry's TDOAs, computed once in float64 numpy
    (no per-op compilation when a localizer is built)."""
    m = mics.astype(np.float64)
    g = grid.astype(np.float64)
    if field == "near":
        tau = np.sqrt(np.sum((g[:, None, :] - m[None]) ** 2, axis=-1) + 1e-12) / c
    else:
        tau = -(g @ m.T) / c
    tdoa = tau[:, pairs[:, 0]] - tau[:, pairs[:, 1]]
    n_out = interp * nfft
    pos = tdoa * (fs * interp)
    i0 = np.floor(pos)
    frac = (pos - i0).astype(np.float32)
    i0 = i0.astype(np.int64)
    base = (np.arange(pairs.shape[0]) * n_out)[None, :]
    idx0 = (base + np.mod(i0, n_out)).astype(np.int32)
    idx1 = (base + np.mod(i0 + 1, n_out)).astype(np.int32)
    return jnp.asarray(idx0), jnp.asarray(idx1), jnp.asarray(frac)


def _lookup(gcc, idx0, idx1, frac):
    flat = gcc.reshape(*gcc.shape[:-2], -1)
    r0 = jnp.take(flat, idx0, axis=-1)
    r1 = jnp.take(flat, idx1, axis=-1)
    return jnp.sum(r0 + frac * (r1 - r0), axis=-1)


def _tdoa(mics, grid, field, c, pairs):
    tau = _delays(mics, grid, field, c)
    return tau[:, pairs[:, 0]] - tau[:, pairs[:, 1]]


def _fast_map(spec, mics, grid, fs, nfft, bins, field, c, interp):
    pairs = pair_indices(mics.shape[0])
    gcc = _gcc(spec, pairs, bins, nfft, interp)
    idx0, idx1, frac = _lag_table(_tdoa(mics, grid, field, c, pairs), fs, interp, interp * nfft)
    return _lookup(gcc, idx0, idx1, frac)


# ------------------------------------------------ fast method, real-time path (fixed geometry)
#
# Same functional as _gcc + _lookup (linear interpolation of the interp-times
# oversampled GCC at each pair's TDOA), restructured for XLA:CPU, where small
# ops are dominated by per-op overhead (measured on one core, see
# benchmarks/bench_srp.py):
#
# * Only the lags inside the geometry's TDOA window are ever read (about
#   +-d_max fs interp / c), so the GCC is evaluated only there: for narrow
#   bands a (P, 2K) x (2K, L) matmul with a precomputed DFT basis of the band
#   bins (cheaper than P zero-padded irffts, whose plan set-up alone costs
#   ~20 us per call on XLA:CPU); for wide bands the irfft as before, then the
#   window columns. The DFT is periodic in the lag, so wrap-around is the same.
# * Linear interpolation reads a value table and a slope table at one index
#   (g[i] + frac * (g[i+1] - g[i])), one 1-D gather per pair, unrolled over the
#   pairs: ~3x faster than two flat (G, P) gathers and a reduction over P.
# * argmax as max + first index of the max (two vectorized reductions instead
#   of a variadic one), frame status with one finiteness reduction.
# * Batches run per frame (vmap) in chunks of _CHUNK frames (lax.map), so the
#   per-chunk working set stays in cache.

#: Frames per chunk of the batched real-time path (cache-sized working set).
_CHUNK = 16

#: how make_localizer runs a batch of frames (see its ``batching`` argument)
BATCHINGS = ("vmap", "scan")


class _WindowTable(NamedTuple):
    """Lag-window operands of the real-time fast path for one geometry.

    ``lags`` are the lag indices (units of ``1 / (interp fs)``) the window
    covers (``-W..W``, ``L = 2 W + 1``), ``idx`` flat indices into the ``(P, L)``
    window GCC and ``frac`` the interpolation weights, both ``(P, G)``. ``basis``
    is ``(2, K, W + 1)``: cosines and sines of the band bins ``k0..k1-1`` at lags
    ``0..W`` (scaled by ``1/K``, bins outside the band zeroed), or None when the
    irfft is cheaper.
    """

    k0: int
    k1: int
    lags: np.ndarray
    basis: jax.Array | None
    idx: jax.Array
    frac: jax.Array


def _np_window_table(mics, grid, field, c, pairs, fs, interp, nfft, bins) -> _WindowTable:
    """:class:`_WindowTable` of a fixed geometry (float64 numpy, once per localizer).

    The integer lags and weights are those of :func:`_np_lag_table`; only the
    indexing differs (window-relative instead of wrapped into ``interp * nfft``).
    """
    m = np.asarray(mics, np.float64)
    g = np.asarray(grid, np.float64)
    if field == "near":
        tau = np.sqrt(np.sum((g[:, None, :] - m[None]) ** 2, axis=-1) + 1e-12) / c
    else:
        tau = -(g @ m.T) / c
    tdoa = tau[:, pairs[:, 0]] - tau[:, pairs[:, 1]]  # (G, P)
    pos = tdoa * (fs * interp)
    i0 = np.floor(pos)
    frac = (pos - i0).astype(np.float32)
    i0 = i0.astype(np.int64)
    # symmetric window -W..W: the GCC's cosine part is even in the lag and its
    # sine part odd, so the DFT needs only lags 0..W (half the matmul)
    w = max(-int(i0.min()), int(i0.max()) + 1)
    lags = np.arange(-w, w + 1)
    idx = (np.arange(pairs.shape[0])[:, None] * lags.size + (i0 + w).T).astype(np.int32)
    k0, k1 = int(bins[0]), int(bins[-1]) + 1
    n_out = interp * nfft
    # cost model (XLA:CPU, one core): matmul ~15 GMAC/s for these skinny shapes;
    # irfft ~20 us set-up + ~1.7 ns per output sample and log2 level
    p = pairs.shape[0]
    dft_us = p * 2 * (k1 - k0) * (w + 1) / 15e3
    fft_us = 20.0 + p * n_out * np.log2(n_out) * 1.7e-3
    basis = None
    if dft_us <= fft_us:
        kk = np.arange(k0, k1)
        keep = np.isin(kk, bins).astype(np.float64)[:, None] / bins.size
        ph = 2 * np.pi * np.outer(kk, np.arange(w + 1)) / n_out
        basis = jax.device_put(np.stack([np.cos(ph) * keep, np.sin(ph) * keep]).astype(np.float32))
    # device_put, not jnp.asarray: the latter compiles a tiny program per new shape
    return _WindowTable(k0, k1, lags, basis, jax.device_put(idx), jax.device_put(frac.T.copy()))


def _gcc_window(spec, pairs, bins, nfft, interp, table: _WindowTable):
    """GCC-PHAT of every pair at the window lags: ``(..., M, F) -> (..., P, L)``.

    Equals ``_gcc(spec, pairs, bins, nfft, interp)[..., table.lags % (interp * nfft)]``.
    """
    if table.basis is None:
        gcc = _gcc(spec, pairs, bins, nfft, interp)
        return jnp.take(gcc, jnp.asarray(table.lags % (interp * nfft)), axis=-1)
    # phat() on the band slice, with the eps of the full spectrum's mean power
    p = spec.real**2 + spec.imag**2
    eps2 = 1e-12 * jnp.mean(p, axis=-1, keepdims=True) + 1e-20
    s = spec[..., table.k0 : table.k1]
    xt = s * jax.lax.rsqrt(p[..., table.k0 : table.k1] + eps2)
    a, b = xt[..., pairs[:, 0], :], xt[..., pairs[:, 1], :]
    # a conj(b) = re + j im;  g(l) = sum_k re cos(w_k l) - im sin(w_k l) = E(l) - O(l)
    re = a.real * b.real + a.imag * b.imag
    im = a.imag * b.real - a.real * b.imag
    even, odd = re @ table.basis[0], im @ table.basis[1]  # lags 0..W
    w = even.shape[-1] - 1
    return jnp.concatenate([jnp.flip(even + odd, axis=-1)[..., :w], even - odd], axis=-1)


def _gather1(flat, idx):
    """``flat[idx]`` for a 1-D operand, in-bounds promised (indices are precomputed)."""
    dn = jax.lax.GatherDimensionNumbers(
        offset_dims=(), collapsed_slice_dims=(0,), start_index_map=(0,)
    )
    return jax.lax.gather(
        flat, idx[..., None], dn, (1,), mode=jax.lax.GatherScatterMode.PROMISE_IN_BOUNDS
    )


def _lookup_window(gw, idx, frac):
    """Linearly interpolated pair sum of one frame's window GCC ``(P, L)``: ``(G,)``.

    Same arithmetic as :func:`_lookup` (``r0 + frac * (r1 - r0)`` summed over
    the pairs).
    """
    slope = jnp.concatenate([gw[:, 1:] - gw[:, :-1], jnp.zeros_like(gw[:, :1])], axis=-1)
    val, slope = gw.reshape(-1), slope.reshape(-1)
    acc = None
    for p in range(idx.shape[0]):
        r = _gather1(val, idx[p]) + frac[p] * _gather1(slope, idx[p])
        acc = r if acc is None else acc + r
    return acc


def _first_argmax(m):
    """``jnp.argmax(m, -1)`` (first maximum; first NaN if any) as two vectorized reductions."""
    mx = jnp.max(m, axis=-1, keepdims=True)
    iota = jax.lax.broadcasted_iota(jnp.int32, m.shape, m.ndim - 1)
    hit = (m == mx) | jnp.isnan(m)
    return jnp.min(jnp.where(hit, iota, m.shape[-1]), axis=-1).astype(jnp.int32)


def _fast_status(frames):
    """:func:`frame_status` with one finiteness reduction (``x - x`` is NaN only for inf/NaN)."""
    bad = jnp.isnan(jnp.sum(frames - frames, axis=(-1, -2)))
    energy = jnp.sum(frames * frames, axis=-1)  # finite frames: equals the sanitized energy
    active = jnp.sum(energy > 1e-30 * frames.shape[-1], axis=-1)
    return jnp.where(bad, 1, jnp.where(active < 2, 2, 0)).astype(jnp.int32)


def _finish_fast(m, grid, status, field, rtable, with_map, batched):
    """:func:`_finish` (identical results); batched (vmapped) maps use :func:`_first_argmax`,
    ~2x faster than XLA:CPU's variadic argmax over ``(B, G)``, single maps ``jnp.argmax``."""
    idx = _first_argmax(m) if batched else jnp.argmax(m, axis=-1).astype(jnp.int32)
    return _estimate_at(m, grid, idx, status, field, rtable, with_map)


def _fast_localize_one(
    frame, grid, pairs, bins, n, interp, table, field, rtable, with_map, batched
):
    """Real-time fast path for one frame ``(M, N)``: :class:`Estimate` with scalar fields."""
    status = _fast_status(frame)
    spec = spectra(_sanitize(frame).astype(jnp.float32))
    gw = _gcc_window(spec, pairs, bins, n, interp, table)
    m = _lookup_window(gw, table.idx, table.frac)
    return _finish_fast(m, grid, status, field, rtable, with_map, batched)


def _fast_localize(
    frames, grid, pairs, bins, n, interp, table, field, rtable, with_map, batching="vmap"
):
    """Real-time fast path for ``(..., M, N)`` frames: vmap in chunks of :data:`_CHUNK`,
    or (``batching="scan"``) one frame after the other in a loop."""

    def one(f, batched=True):
        return _fast_localize_one(
            f, grid, pairs, bins, n, interp, table, field, rtable, with_map, batched
        )

    if frames.ndim == 2:
        return one(frames, batched=False)
    lead = frames.shape[:-2]
    flat = frames.reshape(-1, *frames.shape[-2:])
    if batching == "scan":
        out = jax.lax.map(lambda f: one(f, batched=False), flat)
    elif flat.shape[0] <= _CHUNK:
        out = jax.vmap(one)(flat)
    else:
        out = jax.lax.map(one, flat, batch_size=_CHUNK)
    return jax.tree_util.tree_map(lambda a: a.reshape(*lead, *a.shape[1:]), out)


# --------------------------------------------------------------------------- public maps


@functools.partial(
    jax.jit, static_argnames=("fs", "field", "method", "band", "c", "interp", "chunk")
)
def _srp_map_jit(frames, mics, grid, *, fs, field, method, band, c, interp, chunk):
    n = frames.shape[-1]
    bins = band_bins(n, fs, band)
    spec = spectra(_sanitize(frames).astype(jnp.float32))
    if method == "exact":
        return _exact_map(spec, mics, grid, fs, n, bins, field, c, chunk)
    return _fast_map(spec, mics, grid, fs, n, bins, field, c, interp)


def _prep(frames, mics, grid, fs, field, method, band, interp, c):
    frames = jnp.asarray(frames)
    mics = jnp.asarray(mics, dtype=jnp.float32)
    grid = jnp.asarray(grid, dtype=jnp.float32)
    _check_frames(frames)
    _check_fs(fs)
    _check_geometry(mics, grid, field, num_channels=frames.shape[-2])
    if method not in METHODS:
        raise ValueError(f"method must be 'fast' or 'exact', got {method!r}")
    if int(interp) != interp or interp < 1:
        raise ValueError(f"interp must be a positive integer, got {interp!r}")
    band = _resolve_band(band, grid, mics, field, fs, c)
    band_bins(frames.shape[-1], fs, band)  # validates the band early
    return frames, mics, grid, float(fs), band, int(interp)


def srp_map(
    frames: jax.Array,
    mics: jax.Array,
    grid: jax.Array,
    fs: float,
    *,
    field: str = "near",
    method: str = "fast",
    band: tuple[float, float] | str | None = None,
    c: float = SPEED_OF_SOUND,
    interp: int = 1,
    chunk: int | None = 1024,
) -> jax.Array:
    """SRP-PHAT map of each frame, eq. (3).

    Args:
      frames: ``(..., M, N)`` real samples (any scale); channel k is microphone k.
      mics: ``(M, D)`` microphone positions in metres, ``D`` in {2, 3}.
      grid: ``(G, D)`` candidate positions (near field, metres) or unit direction
        vectors (far field).
      fs: sample rate in Hz (static).
      field: ``"near"`` (eq. 2 delays) or ``"far"`` (eq. 5 delays).
      method: ``"fast"`` (GCC lookup) or ``"exact"`` (frequency-domain steering).
      band: None (every bin between DC and Nyquist: the paper's functional),
        ``(fmin, fmax)`` in Hz, or ``"auto"`` (:func:`auto_band`: the band the
        grid can sample without aliasing).
      c: speed of sound in m/s.
      interp: lag oversampling of the fast method.
      chunk: grid points per block of the exact method (bounds memory).

    Returns:
      ``(..., G)`` float32 map in pair units (``[-P, P]``). Non-finite samples are
      treated as zeros here; use :func:`localize_frames` to get them flagged.
    """
    frames, mics, grid, fs, band, interp = _prep(
        frames, mics, grid, fs, field, method, band, interp, c
    )
    return _srp_map_jit(
        frames,
        mics,
        grid,
        fs=fs,
        field=field,
        method=method,
        band=band,
        c=float(c),
        interp=interp,
        chunk=chunk,
    )


def srp_map_from_spectra(
    spec: jax.Array,
    mics: jax.Array,
    grid: jax.Array,
    fs: float,
    nfft: int,
    *,
    field: str = "near",
    band: tuple[float, float] | None = None,
    c: float = SPEED_OF_SOUND,
    chunk: int | None = None,
    mic_weights: jax.Array | None = None,
) -> jax.Array:
    """Exact-method SRP-PHAT map from rfft spectra (differentiable in everything).

    Args:
      spec: ``(..., M, nfft // 2 + 1)`` complex rfft spectra.
      mics, grid, fs, field, band, c, chunk: as in :func:`srp_map`.
      nfft: FFT length the spectra came from.
      mic_weights: optional ``(M,)`` weights in [0, 1] multiplying each channel
        (a 0/1 deployment mask drops microphones without recompiling).

    Returns:
      ``(..., G)`` map; with a 0/1 mask it equals the map of the kept microphones.

    Not jitted itself: call it inside your own ``jax.jit`` (``fs``, ``nfft``,
    ``field``, ``band`` must be static there).
    """
    if spec.shape[-1] != nfft // 2 + 1:
        raise ValueError(f"spec has {spec.shape[-1]} bins but nfft={nfft} implies {nfft // 2 + 1}")
    _check_geometry(mics, grid, field, num_channels=spec.shape[-2])
    bins = band_bins(nfft, fs, band)
    if mic_weights is not None:
        spec = spec * jnp.asarray(mic_weights)[:, None]
    return _exact_map(spec, mics, grid, fs, nfft, bins, field, c, chunk)


# --------------------------------------------------------------------------- localization


def _finish(m, grid, status, field, table, with_map):
    return _estimate_at(m, grid, _peaks.argmax(m, grid)[1], status, field, table, with_map)


def _estimate_at(m, grid, idx, status, field, table, with_map):
    """:class:`Estimate` for maxima ``idx``: refined position, power, validity mask."""
    est = jnp.take(grid, idx, axis=0)
    if table is not None:
        est = _peaks.quadratic_refine(m, grid, idx, table, directions=(field == "far"))
    power = jnp.take_along_axis(m, idx[..., None], axis=-1)[..., 0]
    valid = status == 0
    est = jnp.where(valid[..., None], est, 0.0)
    return Estimate(est, idx, jnp.where(valid, power, 0.0), valid, status, m if with_map else None)


def localize_frames(
    frames: jax.Array,
    mics: jax.Array,
    grid: jax.Array,
    fs: float,
    *,
    field: str = "near",
    method: str = "fast",
    band: tuple[float, float] | str | None = "auto",
    c: float = SPEED_OF_SOUND,
    interp: int = 1,
    refine: bool = True,
    return_map: bool = False,
) -> Estimate:
    """SRP map + peak for every frame (eq. 4), with invalid frames flagged.

    Args: as :func:`srp_map` (but ``band`` defaults to ``"auto"``, so a coarse
    grid does not alias), plus ``refine`` (quadratic fit around the grid
    maximum, shift of at most one grid spacing) and ``return_map``.

    Returns:
      :class:`Estimate` with leading axes equal to the frames' batch axes.
    """
    mics_np = np.asarray(mics, dtype=np.float32)
    grid_np = np.asarray(grid, dtype=np.float32)
    band_key = band if band is None or isinstance(band, str) else tuple(float(b) for b in band)
    key = (
        mics_np.shape,
        mics_np.tobytes(),
        grid_np.shape,
        hash(grid_np.tobytes()),
        float(fs),
        int(jnp.shape(frames)[-1]),
        field,
        method,
        band_key,
        float(c),
        interp,
        bool(refine),
        bool(return_map),
    )
    loc = _LOCALIZER_CACHE.get(key)
    if loc is None:
        loc = make_localizer(
            mics_np,
            grid_np,
            fs,
            field=field,
            method=method,
            band=band,
            c=c,
            interp=interp,
            refine=refine,
            return_map=return_map,
            frame_len=jnp.shape(frames)[-1],
        )
        if len(_LOCALIZER_CACHE) >= 8:
            _LOCALIZER_CACHE.pop(next(iter(_LOCALIZER_CACHE)))
        _LOCALIZER_CACHE[key] = loc
    return loc(frames)


#: localize_frames() reuses compiled localizers for repeated geometries (FIFO, 8 entries).
_LOCALIZER_CACHE: dict = {}


def make_localizer(
    mics,
    grid,
    fs: float,
    *,
    frame_len: int = 2048,
    field: str = "near",
    method: str = "fast",
    band: tuple[float, float] | str | None = "auto",
    c: float = SPEED_OF_SOUND,
    interp: int = 1,
    refine: bool = True,
    return_map: bool = False,
    search: str = "exhaustive",
    search_options: dict | None = None,
    batching: str = "vmap",
) -> Callable[[jax.Array], Estimate]:
    """Build a jitted localizer for a fixed geometry (the real-time path).

    The lag table (fast method) is computed once here, so each call does only
    the FFTs, the cross-spectra, one gather and the peak search.

    ``search="coarse-to-fine"`` hands the same arguments to
    :func:`vinejax.hierarchical.make_hierarchical_localizer` (band-limited coarse
    level, finer levels around the best cells, sub-grid refinement) for large
    3D grids and sphere grids; ``grid`` may then also be a
    :class:`vinejax.hierarchical.Lattice` (an implicit Cartesian grid that is
    never materialized) and ``search_options`` holds its extra keywords
    (``levels``, ``keep``, ...).

    Args:
      mics: ``(M, D)`` microphone positions (m).
      grid: ``(G, D)`` candidates.
      fs: sample rate (Hz).
      frame_len: samples per frame ``N`` the localizer will be called with.
      field, method, band, c, interp, refine, return_map: see :func:`localize_frames`.
      batching: how a batch of frames runs (fast method): ``"vmap"`` vectorizes
        over frames in chunks (highest throughput: ~85 us/frame on one core for
        the paper's 5 mics and 3600 points) or ``"scan"`` loops over single frames
        (~1.5x slower per frame but ~0.4 s faster to compile: the better choice
        when compilation dominates, e.g. a recording of a few minutes).

    Returns:
      ``f(frames (..., M, N)) -> Estimate``. Frames with NaN/inf samples or
      fewer than two active channels come back with ``valid=False``.
    """
    if search not in SEARCHES:
        raise ValueError(f"search must be 'exhaustive' or 'coarse-to-fine', got {search!r}")
    if batching not in BATCHINGS:
        raise ValueError(f"batching must be 'vmap' or 'scan', got {batching!r}")
    if search == "coarse-to-fine":
        from vinejax.hierarchical import make_hierarchical_localizer

        return make_hierarchical_localizer(
            mics,
            grid,
            fs,
            frame_len=frame_len,
            field=field,
            method=method,
            band=band,
            c=c,
            interp=interp,
            refine=refine,
            return_map=return_map,
            **(search_options or {}),
        )
    if search_options:
        raise ValueError("search_options only apply to search='coarse-to-fine'")
    mics = jnp.asarray(mics, dtype=jnp.float32)
    grid = jnp.asarray(grid, dtype=jnp.float32)
    _check_fs(fs)
    _check_geometry(mics, grid, field)
    _arraycheck.check_array(np.asarray(mics), np.asarray(grid), field)  # warns once if limited
    if method not in METHODS:
        raise ValueError(f"method must be 'fast' or 'exact', got {method!r}")
    if int(frame_len) != frame_len or frame_len < 4:
        raise ValueError(f"frame_len must be an integer >= 4, got {frame_len!r}")
    if int(interp) != interp or interp < 1:
        raise ValueError(f"interp must be a positive integer, got {interp!r}")
    n = int(frame_len)
    fs = float(fs)
    c = float(c)
    interp = int(interp)
    band = _resolve_band(band, grid, mics, field, fs, c)
    bins = band_bins(n, fs, band)
    pairs = pair_indices(mics.shape[0])
    rtable = _peaks.refine_table(np.asarray(grid), directions=(field == "far")) if refine else None
    m_count = mics.shape[0]
    if method == "fast":
        table = _np_window_table(
            np.asarray(mics), np.asarray(grid), field, c, pairs, fs, interp, n, bins
        )

    @jax.jit
    def run(frames):
        if method == "fast":
            return _fast_localize(
                frames, grid, pairs, bins, n, interp, table, field, rtable, return_map, batching
            )
        status = frame_status(frames)
        spec = spectra(_sanitize(frames).astype(jnp.float32))
        m = _exact_map(spec, mics, grid, fs, n, bins, field, c, 1024)
        return _finish(m, grid, status, field, rtable, return_map)

    def localizer(frames) -> Estimate:
        # numpy input goes straight to the jitted call: jnp.asarray first costs ~75 us
        # per frame on one core, jit's own transfer ~15 us
        if not isinstance(frames, jax.Array):
            frames = np.asarray(frames)
        _check_frames(frames)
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

    localizer.jitted = run  # the raw jitted function, for benchmarks
    return localizer
