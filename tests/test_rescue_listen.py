"""Listening (vinejax.rescue.listen): delay-and-sum gain against physics (10 log10 M for
white noise, close to it for diffuse noise, lower when aimed 90 deg off), exact alignment
of a near-field source, a moving target followed block by block, MVDR, the WAV output and
bad input."""

from __future__ import annotations

import numpy as np
import pytest

from vinejax.grids import direction
from vinejax.rescue.listen import beam_delays, delay_and_sum, target_at, write_listen

FS = 44100
T = 16384
AZ = np.deg2rad(72.0 * np.arange(5))
MICS = 0.33 * np.stack([np.cos(AZ), np.sin(AZ)], axis=1)  # the paper's circle
U = direction(np.deg2rad(30.0))
CORE = slice(1024, -1024)  # away from the ends


@pytest.fixture(scope="module")
def far_scene():
    """Signal-only and diffuse-noise-only recordings of a far-field white source."""
    import jax

    from vinejax.simulate import simulate_signals

    key = jax.random.PRNGKey(1)
    s = np.asarray(simulate_signals(key, MICS, U, FS, T, field="far", noise="none"), np.float64)
    x = simulate_signals(key, MICS, U, FS, T, field="far", noise="diffuse", snr_db=0.0)
    noise = np.asarray(x, np.float64) - s  # the same key: the same source, plus noise
    white = np.random.default_rng(0).standard_normal(s.shape)
    return s, noise, white


def _gain_db(s, n, target, **kw):
    """Output SNR over microphone 0's SNR (the beamformer is linear: one pass per part)."""
    ys = delay_and_sum(s, MICS, FS, target, field="far", **kw)
    yn = delay_and_sum(n, MICS, FS, target, field="far", **kw)
    out = np.mean(ys[CORE] ** 2) / np.mean(yn[CORE] ** 2)
    inp = np.mean(s[0, CORE] ** 2) / np.mean(n[0, CORE] ** 2)
    return 10 * np.log10(out / inp)


def test_gain_is_10log10_m_on_target_and_lower_90_deg_off(far_scene):
    s, diffuse, white = far_scene
    full = 10 * np.log10(len(MICS))
    off = direction(np.deg2rad(120.0))
    assert _gain_db(s, white, U) == pytest.approx(full, abs=0.3)
    assert _gain_db(s, white, off) < full - 4.0  # measured ~0 dB
    # diffuse noise is coherent at low frequencies: a little less than 10 log10 M
    g = _gain_db(s, diffuse, U)
    assert full - 1.0 < g < full + 0.3
    assert _gain_db(s, diffuse, off) < g - 4.0


def test_aligned_output_is_the_source_signal_near_field():
    """A near-field source: x_m = g_m s(t - tau_m); aimed at it, the output is mean(g) s(t)."""
    import jax

    from vinejax.simulate import simulate_signals

    src = np.array([0.9, -0.6])
    sig = np.random.default_rng(2).standard_normal(T)
    x = simulate_signals(jax.random.PRNGKey(0), MICS, src, FS, T, signal=sig, noise="none")
    x = np.asarray(x, np.float64)
    y = delay_and_sum(x, MICS, FS, src, field="near")
    ref = MICS.mean(axis=0)
    g = np.linalg.norm(src - ref) / np.linalg.norm(src - MICS, axis=1)
    rel = np.linalg.norm(y[CORE] - g.mean() * sig[CORE]) / np.linalg.norm(sig[CORE])
    assert rel < 0.03
    # a single microphone at the centroid is returned unchanged (zero delay)
    one = delay_and_sum(x[:1], ref[None], FS, src)
    np.testing.assert_allclose(one, x[0], atol=2e-5)  # float32 arithmetic


def test_beam_delays_match_the_tdoa_model():
    from vinejax.srp.core import near_delays

    src = np.array([[0.9, -0.6], [-1.2, 0.4]])
    tau = beam_delays(MICS, src, "near")
    ref = np.asarray(near_delays(MICS, src), np.float64)  # (G, M) absolute delays
    np.testing.assert_allclose(tau - tau[:, :1], ref - ref[:, :1], atol=1e-6)
    far = beam_delays(MICS, U, "far")
    np.testing.assert_allclose(far, -(MICS - MICS.mean(0)) @ U / 343.0, rtol=1e-2)


@pytest.mark.parametrize("taper,n_seg,margin", [(None, 2, 2048), (1959, 4, 1024)])
def test_follows_a_moving_target(far_scene, taper, n_seg, margin):
    """The source jumps between directions; aimed along its track, every segment gets the
    full gain, aimed at the first direction only the first one does. The default taper
    (512: blocks of 3918 samples at hop 3406, mostly flat) aims each sample with one block
    up to ~1960 samples (44 ms) from a jump: two segments of 186 ms; the Hann window (taper
    1959) crossfades two blocks: four segments of 93 ms."""
    import jax

    from vinejax.simulate import simulate_signals

    seg = T // n_seg
    dirs = direction(np.deg2rad([30.0, 100.0, 170.0, 240.0][:: 4 // n_seg]))
    key = jax.random.PRNGKey(3)
    parts = [  # segment i of a recording of direction i (the fixture's compiled shapes)
        np.asarray(simulate_signals(jax.random.fold_in(key, i), MICS, d, FS, T, field="far",
                                    noise="none"), np.float64)[:, i * seg : (i + 1) * seg]
        for i, d in enumerate(dirs)
    ]  # fmt: skip
    s = np.concatenate(parts, axis=1)
    n = far_scene[2][:, : s.shape[1]]
    # the track: each direction held over its segment (times at the segment edges)
    edges = np.arange(n_seg + 1) * seg / FS
    times = np.repeat(edges, 2)[1:-1] + np.tile([0.0, -1e-6], n_seg)
    pos = np.repeat(dirs, 2, axis=0)
    follow = delay_and_sum(s, MICS, FS, pos, times=times, field="far", taper=taper)
    fixed = delay_and_sum(s, MICS, FS, dirs[0], field="far", taper=taper)
    yn = delay_and_sum(n, MICS, FS, pos, times=times, field="far", taper=taper)
    full = 10 * np.log10(len(MICS))
    for i in range(n_seg):
        core = slice(i * seg + margin, (i + 1) * seg - margin)  # away from the jumps
        inp = np.mean(s[0, core] ** 2) / np.mean(n[0, core] ** 2)
        g_follow = 10 * np.log10(np.mean(follow[core] ** 2) / np.mean(yn[core] ** 2) / inp)
        assert g_follow == pytest.approx(full, abs=0.5)
        if i:
            assert np.mean(fixed[core] ** 2) < 0.5 * np.mean(follow[core] ** 2)
    # the (times, positions) tuple form is the same call
    again = delay_and_sum(s, MICS, FS, (times, pos), field="far", taper=taper)
    np.testing.assert_array_equal(again, follow)


def test_target_at_interpolates_and_holds():
    times = np.array([0.0, 1.0])
    pos = np.array([[0.0, 0.0], [1.0, 2.0]])
    np.testing.assert_allclose(target_at([-1.0, 0.5, 3.0], times, pos), [[0, 0], [0.5, 1], [1, 2]])
    u = target_at(0.5, times, direction(np.deg2rad([0.0, 90.0])), "far")
    np.testing.assert_allclose(u, direction(np.deg2rad(45.0)), atol=1e-12)


def test_mvdr_is_distortionless_and_holds_the_das_gain(far_scene):
    """MVDR with a noise covariance learnt on another stretch of noise: distortionless at
    the target, and its gain within 0.2 dB of delay-and-sum's (measured 6.75 vs 6.87 dB:
    on this small circle diffuse noise leaves MVDR little to win, and 64 training blocks
    cost it a little, Reed-Mallett-Brennan)."""
    import jax

    from vinejax.simulate import simulate_signals

    s, diffuse, _ = far_scene
    train = []  # independent noise, 4x longer than the test (the sample covariance of
    for k in range(4):  # few snapshots costs MVDR ~0.5 dB: Reed-Mallett-Brennan)
        key = jax.random.PRNGKey(10 + k)
        x = simulate_signals(key, MICS, U, FS, T, field="far", noise="diffuse", snr_db=0.0)
        s2 = simulate_signals(key, MICS, U, FS, T, field="far", noise="none")
        train.append(np.asarray(x, np.float64) - np.asarray(s2, np.float64))
    train = np.concatenate(train, axis=1)
    g_das = _gain_db(s, diffuse, U)
    g_mvdr = _gain_db(s, diffuse, U, method="mvdr", noise=train)
    assert g_mvdr > g_das - 0.2
    ys = delay_and_sum(s, MICS, FS, U, field="far", method="mvdr", noise=train)
    yd = delay_and_sum(s, MICS, FS, U, field="far")
    assert np.linalg.norm(ys[CORE] - yd[CORE]) < 0.05 * np.linalg.norm(yd[CORE])
    yself = delay_and_sum(s + diffuse, MICS, FS, U, field="far", method="mvdr")  # MPDR
    assert np.all(np.isfinite(yself)) and yself.shape == (T,)


def test_write_listen_reads_back(tmp_path):
    from vinejax.wavio import read_wav, wav_to_float

    y = 0.3 * np.sin(2 * np.pi * 440 * np.arange(4410) / FS)
    gain = write_listen(tmp_path / "out.wav", y, FS)
    x, fs, tag, bits = read_wav(tmp_path / "out.wav")
    assert (fs, tag, bits, x.shape) == (FS, 1, 16, (4410, 1))
    np.testing.assert_allclose(wav_to_float(x)[:, 0], y * gain, atol=0.5 / 32768 + 1e-9)
    assert np.max(np.abs(wav_to_float(x))) == pytest.approx(0.9, abs=1e-4)
    write_listen(tmp_path / "raw.wav", y, FS, normalize=False)
    np.testing.assert_allclose(wav_to_float(read_wav(tmp_path / "raw.wav")[0])[:, 0], y,
                               atol=0.5 / 32768 + 1e-9)  # fmt: skip


def test_bad_input(tmp_path):
    x = np.zeros((5, 4096))
    cases = [
        (dict(target=np.array([2.0, 0.0]), field="far"), "unit direction"),
        (dict(target=np.zeros((3, 2))), "needs times"),
        (dict(target=np.zeros((3, 2)), times=[0.0, 1.0]), "times must be"),
        (dict(target=np.zeros((3, 2)), times=[0.0, 2.0, 1.0]), "non-decreasing"),
        (dict(target=np.zeros(3)), "target must be"),
        (dict(target=np.array([np.nan, 0.0])), "finite"),
        (dict(target=np.zeros(2), block=1001), "block"),
        (dict(target=np.zeros(2), method="music"), "method"),
        (dict(target=np.zeros(2), field="mid"), "field"),
        (dict(target=np.zeros(2), method="mvdr", noise=np.zeros((4, 5000))), "noise"),
        (dict(target=np.zeros(2), block=2048, taper=1025), "taper must be"),
        (dict(target=np.zeros(2), taper=0), "taper must be"),
        (dict(target=np.zeros(2), taper=12.5), "taper must be"),
        (dict(target=np.zeros(2), taper="wide"), "taper must be"),
        (dict(target=np.zeros(2), taper=True), "taper must be"),
        (dict(target=np.zeros(2), method="mvdr", taper=512), "taper is block / 2"),
    ]
    for kw, match in cases:
        with pytest.raises(ValueError, match=match):
            delay_and_sum(x, MICS, FS, **kw)
    with pytest.raises(ValueError, match="signals must be"):
        delay_and_sum(np.zeros((4, 100)), MICS, FS, np.zeros(2))
    with pytest.raises(ValueError, match="finite"):
        delay_and_sum(np.full((5, 100), np.nan), MICS, FS, np.zeros(2))
    with pytest.raises(ValueError, match="fs"):
        delay_and_sum(x, MICS, -1.0, np.zeros(2))
    with pytest.raises(ValueError, match="c must be"):
        delay_and_sum(x, MICS, FS, np.zeros(2), c=0.0)
    with pytest.raises(ValueError, match="loading"):
        delay_and_sum(x, MICS, FS, np.zeros(2), method="mvdr", loading=-1.0)
    assert delay_and_sum(x, MICS, np.int64(FS), np.zeros(2)).shape == (4096,)
    y = np.zeros(100)
    with pytest.raises(ValueError, match="does not exist"):
        write_listen(tmp_path / "nope" / "out.wav", y, FS)
    with pytest.raises(ValueError, match="is a folder"):
        write_listen(tmp_path, y, FS)
    for bad in (np.array([np.nan]), np.array([0.0, -np.inf, 0.5]), np.array([1.0, np.nan])):
        with pytest.raises(ValueError, match="finite"):
            write_listen(tmp_path / "a.wav", bad, FS)
    with pytest.raises(ValueError, match="mono"):
        write_listen(tmp_path / "a.wav", np.zeros((2, 10)), FS)
    with pytest.raises(ValueError, match="whole positive"):
        write_listen(tmp_path / "a.wav", y, 44100.5)


def _das_blocks_reference(x, mics, fs, times, pos, field, block=None, taper=None, c=343.0):
    """A plain float64 transcription of the documented block delay-and-sum (one block and
    one microphone at a time): the block, windowed by cosine-squared edges of ``taper``
    samples (None: 512, or half the block; half the block is the periodic Hann window),
    at the middle of a zero buffer of ``nfft`` (a power of two holding the block and twice
    the largest delay plus 8 samples), its spectrum times ``exp(j w tau_m)``, the mean
    over microphones back in time, overlap-added at hop ``block - taper``; the target at
    each block's centre. ``block`` None: the longest even block that the buffer of a
    2048-sample block holds beside the padding."""
    import math

    m_count, n_t = x.shape
    span = np.max(np.linalg.norm(mics[:, None] - mics[None], axis=-1))
    pad = int(math.ceil(span / c * fs)) + 8
    if block is None:
        block = ((1 << (2048 + 2 * pad - 1).bit_length()) - 2 * pad) // 2 * 2
    taper = min(512, block // 2) if taper is None else taper
    hop = block - taper
    nfft = 1 << (block + 2 * pad - 1).bit_length()
    off = (nfft - block) // 2
    w = np.fft.rfftfreq(nfft, 1.0 / fs) * 2 * np.pi
    i = np.arange(block)
    win = np.where(i < taper, np.sin(np.pi * i / (2 * taper)) ** 2, 1.0)
    win = np.where(i >= block - taper, np.cos(np.pi * (i - block + taper) / (2 * taper)) ** 2, win)
    xp = np.pad(np.asarray(x, np.float64), ((0, 0), (block, 2 * block)))
    out = np.zeros(xp.shape[1] + 2 * nfft)
    for k, s0 in enumerate(range(0, n_t + block, hop)):
        aim = target_at((s0 + block / 2 - block) / fs, times, pos, field)
        tau = beam_delays(mics, aim, field, c)
        acc = np.zeros(w.size, complex)
        for m in range(m_count):
            buf = np.zeros(nfft)
            buf[off : off + block] = xp[m, s0 : s0 + block] * win
            acc += np.fft.rfft(buf) * np.exp(1j * w * tau[m])
        out[k * hop : k * hop + nfft] += np.fft.irfft(acc / m_count, n=nfft)
    return out[off + block : off + block + n_t]


@pytest.mark.parametrize("block,taper", [(2048, None), (None, None), (None, 1959)])
@pytest.mark.parametrize("field", ["near", "far", "fixed"])
def test_track_output_equals_the_block_by_block_reference(field, block, taper):
    """A track (positions changing every block), or a fixed target ("fixed": a near-field
    point, the same delays in every block), over more blocks than one jitted call takes
    (and a padded last call): the output equals the float64 transcription to float32
    precision (measured 1.7e-7 of the signal's rms, 2.1e-6 at most on the 60 s benchmark
    recording; the float32 phases of the steering before gave 3e-6 and 1.7e-5). The
    default block (None) is the longest the same 4096-point buffer holds (3918 samples
    for this 0.33 m circle at 44.1 kHz); the default taper (None: 512 samples, hop 3406)
    and half the block (1959: the Hann window at 50 % overlap, as before)."""
    import math

    from vinejax.rescue.listen import DEFAULT_TAPER, KERNEL_BLOCKS, auto_block

    rng = np.random.default_rng(5)
    span = np.max(np.linalg.norm(MICS[:, None] - MICS[None], axis=-1))
    pad = int(math.ceil(span / 343.0 * FS)) + 8
    size = auto_block(pad) if block is None else block
    assert block is not None or size == 4096 - 2 * pad  # the 2048 block's buffer, full
    hop = size - (min(DEFAULT_TAPER, size // 2) if taper is None else taper)
    n_t = (KERNEL_BLOCKS + 2) * hop + 300  # two calls, the second padded
    x = rng.standard_normal((len(MICS), n_t)).astype(np.float32)
    times = np.linspace(0.0, n_t / FS, 7)
    ang = np.linspace(0.3, 2.5, 7)
    if field == "near":
        pos = np.stack([1.2 * np.cos(ang), 0.8 * np.sin(ang)], -1)
    elif field == "far":
        pos = direction(ang)
    else:
        field, times, pos = "near", None, np.array([[0.9, -0.6]])
    target = pos if times is not None else pos[0]
    y = delay_and_sum(x, MICS, FS, target, times=times, field=field, block=block, taper=taper)
    ref = _das_blocks_reference(x, MICS, FS, times, pos, field, block=block, taper=taper)
    assert y.shape == (n_t,)
    rms = np.sqrt(np.mean(ref**2))
    assert np.sqrt(np.mean((y - ref) ** 2)) < 1e-6 * rms
    assert np.max(np.abs(y - ref)) < 5e-6 * rms
