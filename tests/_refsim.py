"""Independent plain-numpy references used by the tests (not part of the library).

``anechoic_frames`` synthesizes frames by a frequency-domain fractional delay of
white noise (a circular delay inside each frame, exact for band-limited periodic
frames), so tests of the SRP engine do not depend on ``vinejax.simulate``.
``srp_loop`` is a loop transcription of the paper's eqs. (1)-(5).
"""

from __future__ import annotations

import numpy as np

C = 343.0


def anechoic_frames(rng, mics, source, fs, n_frames, n, *, field="near", snr_db=40.0):
    """(L, M, N) frames of white noise from ``source`` (position or unit direction)."""
    mics = np.asarray(mics, float)
    f = np.fft.rfftfreq(n, 1 / fs)
    if field == "near":
        d = np.linalg.norm(np.asarray(source, float) - mics, axis=1)
        tau, gain = d / C, d.mean() / d
    else:
        tau, gain = -(mics @ np.asarray(source, float)) / C, np.ones(len(mics))
    s = np.fft.rfft(rng.standard_normal((n_frames, n)), axis=-1)
    x = s[:, None, :] * gain[None, :, None] * np.exp(-2j * np.pi * f * tau[:, None])
    frames = np.fft.irfft(x, n=n, axis=-1)
    noise = rng.standard_normal(frames.shape) * 10 ** (-snr_db / 20)
    return (frames + noise).astype(np.float32)


def srp_loop(frames, mics, grid, fs, *, field="near", band=None):
    """Loop transcription of eqs. (1)-(5) for one frame (M, N): returns (G,).

    R_kl(tau) = (1/K) sum_f Re{ X_k X_l^* / |X_k X_l| e^{j 2 pi f tau} } over the
    rfft bins strictly between DC and Nyquist (and inside ``band``).
    """
    frames = np.asarray(frames, np.float64)
    mics = np.asarray(mics, np.float64)
    grid = np.asarray(grid, np.float64)
    m, n = frames.shape
    spec = np.fft.rfft(frames, axis=-1)
    f = np.fft.rfftfreq(n, 1 / fs)
    use = (f > 0) & (np.arange(f.size) < n / 2)
    if band is not None:
        use &= (f >= band[0]) & (f <= band[1])
    out = np.zeros(len(grid))
    for g, x in enumerate(grid):
        total = 0.0
        for k in range(m):
            for l in range(k + 1, m):
                if field == "near":  # eq. (2)
                    tau = (np.linalg.norm(x - mics[k]) - np.linalg.norm(x - mics[l])) / C
                else:  # eq. (5), u points to the source: tau_kl = -(x_k - x_l).u / c
                    tau = -((mics[k] - mics[l]) @ x) / C
                cross = spec[k, use] * np.conj(spec[l, use])
                psi = cross / np.abs(cross)  # eq. (1) PHAT
                total += np.mean(np.real(psi * np.exp(2j * np.pi * f[use] * tau)))
        out[g] = total  # eq. (3)
    return out
