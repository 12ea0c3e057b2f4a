"""Tests for vinejax.simulate: exact delays, gains, SNR, noise fields, gradients."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.special

from vinejax import simulate as sim

FS = 44100.0
C = 343.0
N_LONG = 1 << 15  # 0.74 s: SNR estimates to ~0.03 dB

# A small 2-D array (metres) and a near-field source ~1 m away.
MICS2 = np.array([[0.0, 0.0], [0.3, 0.0], [0.3, 0.3], [0.0, 0.3], [0.15, 0.55]])
SRC2 = np.array([1.1, 0.45])
MICS3 = np.array([[0.0, 0.0, 0.0], [0.3, 0.0, 0.05], [0.0, 0.3, -0.05], [0.2, 0.2, 0.2]])
SRC3 = np.array([0.9, -0.6, 0.4])


def _key(i: int = 0):
    return jax.random.key(i)


def _delays_samples(mics, source, field, reference=None):
    """Analytic relative delays (samples) and gains, float64."""
    mics = np.asarray(mics, float)
    ref = mics.mean(axis=0) if reference is None else np.asarray(reference, float)
    if field == "near":
        r = np.linalg.norm(source - mics, axis=-1)
        r0 = np.linalg.norm(source - ref)
        return (r - r0) / C * FS, r0 / r
    u = source / np.linalg.norm(source)
    return -((mics - ref) @ u) / C * FS, np.ones(len(mics))


def _tdoa(x1, x2, band=0.8):
    """Delay of x1 relative to x2 in samples (x1(n) = x2(n - d)) from the cross-spectrum.

    Integer lag by circular cross-correlation, then the weighted least-squares
    phase slope of the residual cross-spectrum over the lower ``band`` of bins.
    Works on (..., N) segments (averaged over leading axes).
    """
    x1 = np.asarray(x1, np.float64).reshape(-1, np.shape(x1)[-1])
    x2 = np.asarray(x2, np.float64).reshape(-1, np.shape(x2)[-1])
    n = x1.shape[-1]
    cs = np.mean(np.fft.rfft(x1) * np.conj(np.fft.rfft(x2)), axis=0)
    xc = np.fft.irfft(cs, n=n)
    k0 = int(np.argmax(xc))
    k0 = k0 - n if k0 > n // 2 else k0
    w = 2 * np.pi * np.arange(cs.size) / n
    res = cs * np.exp(1j * w * k0)
    sel = slice(1, int(band * cs.size))
    ph, ww, wt = np.angle(res[sel]), w[sel], np.abs(res[sel])
    return k0 - np.sum(wt * ww * ph) / np.sum(wt * ww * ww)


def _pulse(t, sigma=20.0, w0=0.3 * np.pi):
    """Gaussian-windowed tone: effectively band-limited far below Nyquist."""
    return np.exp(-0.5 * (t / sigma) ** 2) * np.cos(w0 * t)


def _coherence(x, i, j):
    """Real part of the Welch coherence between channels i and j of (L, M, N) frames."""
    X = np.fft.rfft(np.asarray(x, np.float64), axis=-1)
    sij = np.mean(X[:, i] * np.conj(X[:, j]), axis=0)
    sii = np.mean(np.abs(X[:, i]) ** 2, axis=0)
    sjj = np.mean(np.abs(X[:, j]) ** 2, axis=0)
    return np.real(sij) / np.sqrt(sii * sjj)


# ---------------------------------------------------------------- delays, gains


@pytest.mark.parametrize(
    "mics,source,field",
    [
        (MICS2, SRC2, "near"),
        (MICS3, SRC3, "near"),
        (MICS2, np.array([np.cos(2.0), np.sin(2.0)]), "far"),
    ],
)
def test_signals_fractional_delays_and_gains_exact(mics, source, field):
    """A band-limited pulse arrives at every mic exactly delayed by d_m and scaled by g_m."""
    n = 1024
    t0 = 400.0
    sig = _pulse(np.arange(n) - t0)
    y = np.asarray(
        sim.simulate_signals(_key(), mics, source, FS, n, field=field, signal=sig, noise="none")
    )
    d, g = _delays_samples(mics, source, field)
    assert np.all(np.abs(d - np.round(d)) > 0.01) or field == "far"  # genuinely fractional
    want = g[:, None] * _pulse(np.arange(n)[None] - t0 - d[:, None])
    assert np.max(np.abs(y - want)) < 3e-5


def test_frames_circular_delays_exact():
    """simulate_frames: exact circular fractional delays of a periodic band-limited frame."""
    n = 512
    sig = _pulse(np.arange(n) - 256.0)
    y = np.asarray(sim.simulate_frames(_key(), MICS2, SRC2, FS, 1, n, signal=sig, noise="none"))
    d, g = _delays_samples(MICS2, SRC2, "near")
    tt = np.arange(n)[None] - 256.0 - d[:, None]
    want = g[:, None] * _pulse(tt)
    assert np.max(np.abs(y[0] - want)) < 3e-5
    # A delay that pushes the pulse across the frame edge wraps around (circular).
    ref = np.array([0.15, 0.2])
    mics = np.array([[0.15, 0.2], [-1.5, 0.2]])  # 1.65 m further: ~212 samples later
    sig = _pulse(np.arange(n) - 400.0)
    y = np.asarray(
        sim.simulate_frames(
            _key(), mics, np.array([2.0, 0.2]), FS, 1, n, signal=sig, noise="none", reference=ref
        )
    )
    d, g = _delays_samples(mics, np.array([2.0, 0.2]), "near", reference=ref)
    tt = np.mod(np.arange(n) - 400.0 - d[1] + n / 2, n) - n / 2
    assert np.max(np.abs(y[0, 1] - g[1] * _pulse(tt))) < 3e-5


def test_white_noise_tdoa_phase_slope_within_005_samples():
    """High-SNR white source: cross-spectrum TDOA between mic pairs = analytic within 0.05."""
    y = np.asarray(sim.simulate_signals(_key(1), MICS2, SRC2, FS, 1 << 14, noise="none"))
    d, _ = _delays_samples(MICS2, SRC2, "near")
    for i, j in [(0, 1), (1, 4), (2, 3)]:
        assert abs(_tdoa(y[i], y[j]) - (d[i] - d[j])) < 0.05


def test_gains_follow_inverse_distance_and_unit_power_at_reference():
    ref = MICS2[0]
    y = np.asarray(
        sim.simulate_signals(_key(2), MICS2, SRC2, FS, N_LONG, noise="none", reference=ref)
    )
    r = np.linalg.norm(SRC2 - MICS2, axis=-1)
    assert r.max() / r.min() > 1.4  # gains differ clearly (~3 dB)
    p = np.mean(y.astype(np.float64) ** 2, axis=1)
    assert abs(p[0] - 1.0) < 0.03  # unit power at the reference (a mic sits there)
    np.testing.assert_allclose(np.sqrt(p / p[0]), r[0] / r, rtol=2e-3)  # exact realisation


# ---------------------------------------------------------------- SNR and noise


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(noise="diffuse"),
        dict(noise="white"),
        dict(noise="none", noise_sources=np.array([[3.0, 4.0], [-4.0, 1.0]])),
        dict(noise="diffuse", noise_sources=np.array([[3.0, -4.0]]), noise_source_fraction=0.3),
    ],
)
def test_measured_snr_at_centre_matches_target(kwargs):
    """Noise = noisy - clean (common random numbers); SNR measured at a mic at the reference."""
    ref = MICS2[0]
    snr = 7.0
    clean = sim.simulate_signals(_key(3), MICS2, SRC2, FS, N_LONG, noise="none", reference=ref)
    noisy = sim.simulate_signals(
        _key(3), MICS2, SRC2, FS, N_LONG, snr_db=snr, reference=ref, **kwargs
    )
    s = np.asarray(clean, np.float64)[0]
    v = np.asarray(noisy, np.float64)[0] - s
    measured = 10 * np.log10(np.mean(s**2) / np.mean(v**2))
    assert abs(measured - snr) < 0.3


def test_sensor_noise_level_and_not_in_snr():
    ref = MICS2[0]
    clean = sim.simulate_signals(_key(4), MICS2, SRC2, FS, N_LONG, noise="none", reference=ref)
    noisy = sim.simulate_signals(
        _key(4), MICS2, SRC2, FS, N_LONG, noise="none", reference=ref, sensor_noise_db=30.0
    )
    v = np.asarray(noisy, np.float64) - np.asarray(clean, np.float64)
    level = 10 * np.log10(np.mean(v**2, axis=1))
    np.testing.assert_allclose(level, -30.0, atol=0.1)
    c = np.corrcoef(v)  # spatially white
    assert np.max(np.abs(c - np.eye(len(c)))) < 0.03


# Noise-only frames: at -60 dB SNR the source carries 1e-6 of the power, so it
# does not bias the coherence (noise amplitude 1e3; divide to get unit power).
NOISE_ONLY_DB = -60.0


@pytest.fixture(scope="module")
def diffuse_frames():
    """Noise-only frames for a 3-D (sinc) and a 2-D (J0) diffuse field."""
    out = {}
    for dim, mics, src in [(3, MICS3, SRC3), (2, MICS2, SRC2)]:
        v = sim.simulate_frames(_key(5), mics, src, FS, 400, 256, snr_db=NOISE_ONLY_DB)
        out[dim] = (mics, np.asarray(v, np.float64) * 1e-3)
    return out


@pytest.mark.parametrize("dim", [3, 2])
def test_diffuse_noise_coherence_matches_theory(diffuse_frames, dim):
    mics, v = diffuse_frames[dim]
    f = np.arange(129) * FS / 256
    np.testing.assert_allclose(np.mean(v**2, axis=(0, 2)), 1.0, rtol=0.03)  # equal power
    for i, j in [(0, 1), (1, 3), (0, 2)]:
        d = np.linalg.norm(mics[i] - mics[j])
        x = 2 * np.pi * f * d / C
        theory = np.sinc(x / np.pi) if dim == 3 else scipy.special.j0(x)
        emp = _coherence(v, i, j)
        err = emp[1:-1] - theory[1:-1]
        assert np.sqrt(np.mean(err**2)) < 0.04
        assert np.max(np.abs(err)) < 0.17
        assert np.max(np.abs(theory)) > 0.5  # the test has teeth: strong coherence somewhere


def test_diffuse_dim_override_gives_sinc_in_2d():
    """diffuse_dim=3 on a planar array gives sinc, not J0 (the two differ clearly)."""
    mics = np.array([[0.0, 0.0], [0.12, 0.0]])
    src = np.array([1.0, 1.0])
    v = sim.simulate_frames(_key(6), mics, src, FS, 400, 256, snr_db=NOISE_ONLY_DB, diffuse_dim=3)
    x = 2 * np.pi * np.arange(129) * FS / 256 * 0.12 / C
    emp = _coherence(v, 0, 1)[1:-1]
    assert np.sqrt(np.mean((emp - np.sinc(x / np.pi)[1:-1]) ** 2)) < 0.04
    assert np.sqrt(np.mean((emp - scipy.special.j0(x)[1:-1]) ** 2)) > 0.08


def test_signals_diffuse_coherence():
    """The long-signal path synthesises the same coherence (checked on 256-sample frames)."""
    mics = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]])
    src = np.array([1.0, 1.0, 0.0])
    a = sim.simulate_signals(_key(7), mics, src, FS, 400 * 256, snr_db=NOISE_ONLY_DB)
    v = np.asarray(a, np.float64).reshape(2, 400, 256)
    v = v.transpose(1, 0, 2) * np.hanning(256)
    x = 2 * np.pi * np.arange(129) * FS / 256 * 0.1 / C
    err = _coherence(v, 0, 1)[2:-2] - np.sinc(x / np.pi)[2:-2]
    assert np.sqrt(np.mean(err**2)) < 0.05


def test_directional_noise_arrives_with_right_tdoa_and_power():
    duct = np.array([-3.0, 4.0])
    y = sim.simulate_signals(
        _key(8),
        MICS2,
        SRC2,
        FS,
        N_LONG,
        noise="none",
        snr_db=NOISE_ONLY_DB,
        noise_sources=duct[None],
    )
    v = np.asarray(y, np.float64) * 1e-3
    d, g = _delays_samples(MICS2, duct, "near")
    for i, j in [(0, 1), (0, 4), (2, 3)]:
        assert abs(_tdoa(v[i], v[j]) - (d[i] - d[j])) < 0.05
    np.testing.assert_allclose(np.mean(v**2, axis=1), g**2, rtol=0.03)


def test_frames_match_signals_statistically():
    """Same model: per-mic power, TDOAs and SNR agree between the two synthesis paths."""
    kw = dict(snr_db=10.0, noise="diffuse", sensor_noise_db=25.0)
    n = 256
    y = np.asarray(sim.simulate_signals(_key(9), MICS2, SRC2, FS, 200 * n, **kw), np.float64)
    f = np.asarray(sim.simulate_frames(_key(9), MICS2, SRC2, FS, 200, n, **kw), np.float64)
    p_sig = np.mean(y**2, axis=1)
    p_frm = np.mean(f**2, axis=(0, 2))
    np.testing.assert_allclose(p_frm, p_sig, rtol=0.04)
    _, g = _delays_samples(MICS2, SRC2, "near")
    np.testing.assert_allclose(p_frm, g**2 + 10 ** (-1.0) + 10 ** (-2.5), rtol=0.04)
    yf = y.reshape(len(MICS2), 200, n).transpose(1, 0, 2)
    for i, j in [(0, 1), (2, 4)]:
        assert abs(_tdoa(f[:, i], f[:, j]) - _tdoa(yf[:, i], yf[:, j])) < 0.1


def test_spectra_equal_rfft_of_frames():
    kw = dict(snr_db=5.0, noise_sources=np.array([[3.0, 3.0]]), sensor_noise_db=30.0)
    x = np.asarray(sim.simulate_spectra(_key(10), MICS2, SRC2, FS, 3, 256, **kw))
    f = np.asarray(sim.simulate_frames(_key(10), MICS2, SRC2, FS, 3, 256, **kw))
    assert x.shape == (3, 5, 129) and np.iscomplexobj(x)
    np.testing.assert_allclose(np.fft.rfft(f.astype(np.float64), axis=-1), x, atol=2e-3)


# ---------------------------------------------------------------- transfer hook


def test_transfer_hook_applies_to_source_only():
    n = 512
    sig = _pulse(np.arange(n) - 256.0)
    f = np.arange(n // 2 + 1) * FS / n
    extra = 3.3  # samples of extra delay on mic 2, and half amplitude on mic 0
    h = np.ones((len(MICS2), f.size), complex)
    h[2] = np.exp(-2j * np.pi * f * extra / FS)
    h[0] = 0.5
    y = np.asarray(
        sim.simulate_frames(_key(), MICS2, SRC2, FS, 1, n, signal=sig, noise="none", transfer=h)
    )[0]
    d, g = _delays_samples(MICS2, SRC2, "near")
    d[2] += extra
    g[0] *= 0.5
    want = g[:, None] * _pulse(np.arange(n)[None] - 256.0 - d[:, None])
    assert np.max(np.abs(y - want)) < 3e-5
    # A callable gives the same; the ambient noise is not filtered by it.
    fn = lambda fr, m, s: jnp.asarray(h)  # noqa: E731
    y2 = np.asarray(
        sim.simulate_frames(_key(), MICS2, SRC2, FS, 1, n, signal=sig, noise="none", transfer=fn)
    )[0]
    np.testing.assert_allclose(y2, y, atol=1e-6)
    zero = lambda fr, m, s: jnp.zeros((m.shape[0], fr.shape[0]), jnp.complex64)  # noqa: E731
    v = sim.simulate_frames(_key(1), MICS2, SRC2, FS, 8, n, snr_db=0.0, transfer=zero)
    np.testing.assert_allclose(np.mean(np.asarray(v) ** 2), 1.0, rtol=0.03)


def test_transfer_hook_in_signals():
    n = 1024
    sig = _pulse(np.arange(n) - 500.0)
    fn = lambda fr, m, s: jnp.exp(-2j * jnp.pi * fr * 2.5 / FS) * jnp.ones((m.shape[0], 1))  # noqa: E731
    y = np.asarray(
        sim.simulate_signals(_key(), MICS2, SRC2, FS, n, signal=sig, noise="none", transfer=fn)
    )
    d, g = _delays_samples(MICS2, SRC2, "near")
    want = g[:, None] * _pulse(np.arange(n)[None] - 500.0 - d[:, None] - 2.5)
    assert np.max(np.abs(y - want)) < 3e-5


# ---------------------------------------------------------------- jit / vmap / grad


def test_grad_wrt_mics_and_source_matches_finite_differences():
    n = 256
    rng = np.random.default_rng(11)
    w = rng.standard_normal((2, len(MICS2), n))
    sig = rng.standard_normal((2, n))  # white source frames (no RNG compile needed)

    for field, src in [("near", SRC2), ("far", np.array([0.6, 0.8]))]:

        @jax.jit
        def loss(m, s, field=field):
            x = sim.simulate_frames(_key(12), m, s, FS, 2, n, field=field, noise="none", signal=sig)
            return jnp.sum(x * w)

        m0 = jnp.asarray(MICS2, jnp.float32)
        s0 = jnp.asarray(src, jnp.float32)
        gm, gs = jax.jit(jax.grad(loss, argnums=(0, 1)))(m0, s0)
        dm = np.zeros((3,) + m0.shape, np.float32)
        for r, idx in enumerate([(0, 0), (1, 1), (4, 0)]):
            dm[(r,) + idx] = 1e-3
        assert np.all(np.isfinite(gm)) and np.all(np.isfinite(gs))
        gm, gs = np.asarray(gm), np.asarray(gs)
        for r, idx in enumerate([(0, 0), (1, 1), (4, 0)]):
            fd = (float(loss(m0 + dm[r], s0)) - float(loss(m0 - dm[r], s0))) / 2e-3
            assert abs(fd - gm[idx]) < 0.02 * np.max(np.abs(gm))
        if field == "near":
            ds = np.array([0.0, 1e-3], np.float32)
            fd = (float(loss(m0, s0 + ds)) - float(loss(m0, s0 - ds))) / 2e-3
            assert abs(fd - gs[1]) < 0.02 * np.max(np.abs(gs))


def test_grad_finite_with_all_noise_components_under_jit():
    """Diffuse coherence is stop-gradient'ed: no NaN from its factor, even for coincident mics."""
    mics = jnp.asarray(np.vstack([MICS2, MICS2[:1]]), jnp.float32)  # duplicate mic

    @jax.jit
    def loss(m):
        x = sim.simulate_frames(
            _key(13),
            m,
            jnp.asarray(SRC2),
            FS,
            2,
            128,
            snr_db=3.0,
            noise_sources=jnp.array([[3.0, 4.0]]),
        )
        return jnp.mean(x[:, 0] * x[:, 1])

    g = jax.grad(loss)(mics)
    assert np.all(np.isfinite(np.asarray(g))) and float(jnp.max(jnp.abs(g))) > 0


def test_vmap_over_snr_and_common_random_numbers():
    snrs = jnp.array([0.0, 10.0, 20.0, 30.0])
    f = jax.jit(
        jax.vmap(
            lambda s: sim.simulate_frames(
                _key(14), MICS2, SRC2, FS, 4, 256, snr_db=s, noise="white"
            )
        )
    )(snrs)
    for i, s in enumerate([0.0, 10.0, 20.0, 30.0]):
        ref = sim.simulate_frames(_key(14), MICS2, SRC2, FS, 4, 256, snr_db=s, noise="white")
        np.testing.assert_allclose(np.asarray(f[i]), np.asarray(ref), atol=1e-5)
    # same key: same source and noise realisations, noise scaled (common random numbers)
    f = np.asarray(f, np.float64)
    a = 10 ** (-np.array([0.0, 10.0, 20.0, 30.0]) / 20)
    z = (f[0] - f[1]) / (a[0] - a[1])
    clean = f[0] - a[0] * z
    np.testing.assert_allclose(f[2], clean + a[2] * z, atol=1e-4)
    np.testing.assert_allclose(f[3], clean + a[3] * z, atol=1e-4)
    np.testing.assert_allclose(np.mean(z**2), 1.0, rtol=0.05)
    # per-frame SNR array
    per = sim.simulate_frames(_key(14), MICS2, SRC2, FS, 4, 256, snr_db=snrs, noise="white")
    p = np.mean((np.asarray(per) - np.asarray(clean)) ** 2, axis=(1, 2))
    np.testing.assert_allclose(p / p[0], [1.0, 0.1, 0.01, 0.001], rtol=0.25)


def test_reproducible_and_key_dependent():
    a = sim.simulate_signals(_key(15), MICS2, SRC2, FS, 1 << 14, noise="none")
    b = sim.simulate_signals(_key(15), MICS2, SRC2, FS, 1 << 14, noise="none")
    c = sim.simulate_signals(_key(16), MICS2, SRC2, FS, 1 << 14, noise="none")
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert np.max(np.abs(np.asarray(a) - np.asarray(c))) > 0.5
    fa = sim.simulate_frames(_key(15), MICS2, SRC2, FS, 4, 256, noise="white")
    fb = sim.simulate_frames(_key(15), MICS2, SRC2, FS, 4, 256, noise="white")
    fc = sim.simulate_frames(_key(16), MICS2, SRC2, FS, 4, 256, noise="white")
    np.testing.assert_array_equal(np.asarray(fa), np.asarray(fb))
    assert np.max(np.abs(np.asarray(fa) - np.asarray(fc))) > 0.5
    assert a.dtype == jnp.float32 and fa.dtype == jnp.float32


# ---------------------------------------------------------------- helpers


def test_j0_matches_scipy():
    x = np.linspace(0.0, 3000.0, 60001)
    got = np.asarray(sim.j0(jnp.asarray(x, jnp.float32)), np.float64)
    assert np.max(np.abs(got - scipy.special.j0(x.astype(np.float32)))) < 2e-6


def test_diffuse_coherence_matrix():
    g = np.asarray(sim.diffuse_coherence(MICS3, np.array([0.0, 500.0, 4000.0]), dim=3))
    assert g.shape == (3, 4, 4)
    np.testing.assert_allclose(g[0], 1.0, atol=1e-6)  # DC fully coherent
    np.testing.assert_allclose(np.diagonal(g, axis1=1, axis2=2), 1.0, atol=1e-6)
    d = np.linalg.norm(MICS3[0] - MICS3[1])
    np.testing.assert_allclose(g[2, 0, 1], np.sinc(2 * 4000.0 * d / C), atol=1e-5)


def test_diffuse_mixing_factors_the_coherence():
    # A A^T = Gamma (+ the loading), unit rows, lower triangular; also for a pair of
    # nearly coincident microphones (a rank-deficient coherence) and at DC (all ones)
    rng = np.random.default_rng(0)
    mics = rng.normal(0.0, 0.3, (6, 2))
    mics[1] = mics[0] + 1e-3
    freqs = np.array([0.0, 100.0, 1000.0, 8000.0])
    for dim in (2, 3):
        a = np.asarray(sim.diffuse_mixing(mics, freqs, dim=dim), np.float64)
        g = np.asarray(sim.diffuse_coherence(mics, freqs, dim=dim), np.float64)
        assert np.all(np.isfinite(a))
        np.testing.assert_allclose(a @ np.swapaxes(a, 1, 2), g, atol=3e-6)
        np.testing.assert_allclose(np.linalg.norm(a, axis=-1), 1.0, atol=1e-6)
        assert np.all(np.triu(a, 1) == 0.0)
    loose = np.asarray(sim.diffuse_mixing(mics, freqs, loading=1e-2))
    assert np.abs(loose @ np.swapaxes(loose, 1, 2) - g).max() > 1e-3  # the loading counts
    with pytest.raises(ValueError, match="loading"):
        sim.diffuse_mixing(mics, freqs, loading=0.0)


def test_perturb_mics():
    m = np.zeros((2000, 3))
    p = np.asarray(sim.perturb_mics(_key(17), m, np.array([0.01, 0.02, 0.0])))
    np.testing.assert_allclose(p.std(axis=0), [0.01, 0.02, 0.0], rtol=0.06, atol=1e-12)
    np.testing.assert_array_equal(
        np.asarray(sim.perturb_mics(_key(17), MICS2, 0.0)), MICS2.astype(np.float32)
    )
    with pytest.raises(ValueError, match="sigma"):
        sim.perturb_mics(_key(), MICS2, -0.1)
    with pytest.raises(ValueError, match="sigma"):
        sim.perturb_mics(_key(), MICS2, np.ones(3))


def test_direction_reexported():
    np.testing.assert_allclose(sim.direction(np.pi / 2), [0.0, 1.0], atol=1e-12)


# ---------------------------------------------------------------- bad inputs


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(mics=np.zeros((0, 2))), "mics"),
        (dict(mics=np.zeros((3, 4))), "mics"),
        (dict(mics=np.zeros(3)), "mics"),
        (dict(source=np.zeros(3)), "source"),
        (dict(mics=np.array([[0.0, np.nan], [1.0, 0.0]])), "mics"),
        (dict(source=np.array([np.inf, 0.0])), "source"),
        (dict(source=MICS2[1]), "source"),
        (dict(source=MICS2.mean(axis=0)), "reference"),
        (dict(fs=0.0), "fs"),
        (dict(fs=-1.0), "fs"),
        (dict(n=0), "n_samples"),
        (dict(n=10.5), "n_samples"),
        (dict(snr_db=np.nan), "snr_db"),
        (dict(snr_db=np.inf), "snr_db"),
        (dict(noise="pink"), "noise"),
        (dict(field="mid"), "field"),
        (dict(field="far", source=np.array([2.0, 0.0])), "unit vector"),
        (dict(diffuse_dim=4), "diffuse_dim"),
        (dict(sensor_noise_db=np.nan), "sensor_noise_db"),
        (dict(noise_sources=np.zeros(2)), "noise_sources"),
        (dict(noise_sources=MICS2[:1]), "noise_sources"),
        (
            dict(noise_sources=np.array([[3.0, 3.0]]), noise_source_fraction=1.5),
            "noise_source_fraction",
        ),
        (
            dict(noise_sources=np.array([[3.0, 3.0]]), noise_source_weights=np.ones(2)),
            "noise_source_weights",
        ),
        (dict(noise_source_weights=np.ones(1)), "noise_source_weights"),
        (dict(signal=np.zeros(100)), "signal"),
        (dict(signal=np.ones((2, 100))), "signal"),
        (dict(c=0.0), "c"),
        (dict(reference=np.zeros(3)), "reference"),
        (dict(transfer=np.ones((2, 7))), "transfer"),
    ],
)
def test_bad_inputs_raise_value_error_naming_argument(kwargs, match):
    kw = dict(mics=MICS2, source=SRC2, fs=FS, n=256)
    kw.update(kwargs)
    mics, source, fs, n = kw.pop("mics"), kw.pop("source"), kw.pop("fs"), kw.pop("n")
    with pytest.raises(ValueError, match=match):
        sim.simulate_signals(_key(), mics, source, fs, n, **kw)
    if "signal" in kw or match == "n_samples":
        return
    with pytest.raises(ValueError, match=match):
        sim.simulate_frames(
            _key(), mics, source, fs, 2, 256 if kwargs.get("transfer") is None else 64, **kw
        )


def test_bad_frame_arguments():
    with pytest.raises(ValueError, match="n_frames"):
        sim.simulate_frames(_key(), MICS2, SRC2, FS, 0, 256)
    with pytest.raises(ValueError, match="frame_len"):
        sim.simulate_frames(_key(), MICS2, SRC2, FS, 2, 1)
    with pytest.raises(ValueError, match="snr_db"):
        sim.simulate_frames(_key(), MICS2, SRC2, FS, 2, 256, snr_db=np.zeros(3))
    with pytest.raises(ValueError, match="signal"):
        sim.simulate_frames(_key(), MICS2, SRC2, FS, 2, 256, signal=np.ones(100))


# ---------------------------------------------------------------- independent reference


def test_tdoa_and_gain_ratio_match_pyroomacoustics_anechoic():
    """pyroomacoustics' anechoic room (windowed-sinc fractional delays) as a reference.

    Its RIRs carry a global delay of frac_delay_length // 2 = 40 samples and a
    1/(4 pi r) gain, so only the relative delay and the gain ratio are compared.
    """
    pra = pytest.importorskip("pyroomacoustics")
    mics = np.array([[0.0, 0.0, 0.0], [0.3, 0.1, 0.0], [0.05, 0.4, 0.1]])
    src = np.array([0.8, 0.5, 0.2])
    n = 1 << 14
    sig = np.random.default_rng(0).standard_normal(n)
    room = pra.AnechoicRoom(dim=3, fs=int(FS))
    room.add_source(src, signal=sig)
    room.add_microphone_array(mics.T)
    room.simulate()
    ref_sig = room.mic_array.signals[:, 500 : 500 + 8192]
    ours = np.asarray(sim.simulate_signals(_key(), mics, src, FS, n, signal=sig, noise="none"))
    ours = ours[:, 500 : 500 + 8192]
    d, g = _delays_samples(mics, src, "near")
    for i, j in [(0, 1), (1, 2), (0, 2)]:
        want = d[i] - d[j]
        assert abs(want - np.round(want)) > 0.1  # fractional
        t_pra = _tdoa(ref_sig[i], ref_sig[j], band=0.6)
        t_ours = _tdoa(ours[i], ours[j], band=0.6)
        assert abs(t_pra - want) < 0.05
        assert abs(t_ours - t_pra) < 0.05
        ratio_pra = np.std(ref_sig[i]) / np.std(ref_sig[j])
        ratio_ours = np.std(ours[i]) / np.std(ours[j])
        np.testing.assert_allclose(ratio_ours, ratio_pra, rtol=0.01)
        np.testing.assert_allclose(ratio_ours, g[i] / g[j], rtol=0.01)
