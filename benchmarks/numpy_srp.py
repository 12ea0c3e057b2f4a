"""Plain-numpy vectorized SRP-PHAT: the baseline of ``benchmarks/bench_srp.py``.

The same functional as ``vinejax.srp`` (method ``"fast"``, paper eqs. 1-3), written
the straightforward vectorized way, with no Python loop over grid points or pairs:

1. ``rfft`` of every channel;
2. PHAT whitening ``X / |X|`` (with the same tiny ``eps`` as vinejax);
3. cross-spectra of the ``P = M (M - 1) / 2`` pairs, bins outside the band zeroed;
4. ``irfft`` of length ``interp * N`` (the oversampled GCC-PHAT, normalised so an
   ideal pair peaks at 1);
5. a lag table precomputed once for the fixed geometry (float64 TDOAs, two
   neighbouring lag indices and a linear-interpolation weight per grid point and
   pair), then one fancy-indexing gather of both neighbours and a sum over pairs.

``map(frames)`` returns the ``(..., G)`` map and ``localize(frames)`` its argmax
index. Everything is float32 except the lag-table construction.
"""

from __future__ import annotations

import numpy as np

SPEED_OF_SOUND = 343.0


def _bins(nfft: int, fs: float, band: tuple[float, float] | None) -> np.ndarray:
    """rfft bins strictly between DC and Nyquist, inside ``band`` (Hz) if given."""
    freqs = np.arange(nfft // 2 + 1) * (fs / nfft)
    keep = (freqs > 0) & (np.arange(nfft // 2 + 1) < nfft / 2)
    if band is not None:
        keep &= (freqs >= band[0]) & (freqs <= band[1])
    bins = np.nonzero(keep)[0]
    if bins.size == 0:
        raise ValueError(f"band {band!r} holds no rfft bin for nfft={nfft}, fs={fs}: widen it")
    return bins


class NumpySRP:
    """SRP-PHAT maps for a fixed geometry, numpy only.

    Args:
      mics: ``(M, D)`` microphone positions (m).
      grid: ``(G, D)`` candidate positions (near field, m) or unit vectors
        towards the source (far field).
      fs: sample rate (Hz).
      nfft: frame length ``N`` in samples.
      field: ``"near"`` (``tau_m = ||x - r_m|| / c``) or ``"far"`` (``-r_m . u / c``).
      band: optional ``(fmin, fmax)`` in Hz.
      c: speed of sound (m/s).
      interp: GCC oversampling factor (irfft length ``interp * N``).
    """

    def __init__(
        self,
        mics,
        grid,
        fs: float,
        nfft: int,
        *,
        field: str = "near",
        band: tuple[float, float] | None = None,
        c: float = SPEED_OF_SOUND,
        interp: int = 1,
    ) -> None:
        m = np.asarray(mics, np.float64)
        g = np.asarray(grid, np.float64)
        if m.ndim != 2 or g.ndim != 2 or m.shape[1] != g.shape[1]:
            raise ValueError(f"mics (M, D) and grid (G, D) must share D, got {m.shape}, {g.shape}")
        if field not in ("near", "far"):
            raise ValueError(f"field must be 'near' or 'far', got {field!r}")
        if int(interp) != interp or interp < 1:
            raise ValueError(f"interp must be a positive integer, got {interp!r}")
        self.nfft, self.interp, self.n_out = int(nfft), int(interp), int(interp) * int(nfft)
        k, l = np.triu_indices(m.shape[0], 1)
        self.k, self.l = k, l
        self.bins = _bins(self.nfft, float(fs), band)
        self.mask = np.zeros(self.nfft // 2 + 1, np.float32)
        self.mask[self.bins] = 1.0
        self.scale = np.float32(self.n_out / (2.0 * self.bins.size))
        if field == "near":
            tau = np.sqrt(np.sum((g[:, None, :] - m[None]) ** 2, axis=-1) + 1e-12) / c
        else:
            tau = -(g @ m.T) / c
        pos = (tau[:, k] - tau[:, l]) * (fs * interp)  # (G, P) lags in oversampled samples
        i0 = np.floor(pos)
        self.frac = (pos - i0).astype(np.float32)
        i0 = i0.astype(np.int64)
        base = (np.arange(k.size) * self.n_out)[None, :]
        self.idx0 = (base + np.mod(i0, self.n_out)).astype(np.intp)
        self.idx1 = (base + np.mod(i0 + 1, self.n_out)).astype(np.intp)

    def gcc(self, frames) -> np.ndarray:
        """``(..., M, N) -> (..., P, interp N)`` GCC-PHAT of every pair (float32)."""
        x = np.asarray(frames, np.float32)
        spec = np.fft.rfft(x, axis=-1)
        p = spec.real**2 + spec.imag**2
        eps2 = 1e-12 * p.mean(axis=-1, keepdims=True) + 1e-20
        xt = spec / np.sqrt(p + eps2)
        cross = xt[..., self.k, :] * np.conj(xt[..., self.l, :]) * self.mask
        return np.fft.irfft(cross, n=self.n_out, axis=-1).astype(np.float32) * self.scale

    def map(self, frames) -> np.ndarray:
        """``(..., M, N) -> (..., G)`` SRP-PHAT map in pair units."""
        g = self.gcc(frames)
        flat = g.reshape(*g.shape[:-2], -1)
        r0 = flat[..., self.idx0]
        r1 = flat[..., self.idx1]
        return np.sum(r0 + self.frac * (r1 - r0), axis=-1)

    def localize(self, frames) -> np.ndarray:
        """``(..., M, N) -> (...,)`` grid index of the map maximum."""
        return np.argmax(self.map(frames), axis=-1)
