"""Detection (vinejax.rescue.detect): thresholds calibrated on noise only (simulated or a
recording), their power, the level-rise term.

One small geometry (the paper's circle, 16 kHz, 512-sample frames, 10 cm near grid):
the engine compiles once for the module.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest

from vinejax import geometry, grids, simulate
from vinejax.rescue import detect as D
from vinejax.rescue.engine import activity_score, make_engine

FS = 16000.0
N = 512
MICS = np.asarray(geometry.preset("circle").positions(), np.float32)
GRID = grids.near_grid_2d(3.2, 0.1)
NOISE = np.asarray(D.DEFAULT_NOISE_SOURCES, np.float32)


@pytest.fixture(scope="module")
def engine():
    return make_engine(MICS, GRID, FS, frame=N)


@pytest.fixture(scope="module")
def detector(engine):
    # 2000 frames: the level-rise floor is shared by 31 frames, so the rate's quantile
    # needs more frames than a per-frame statistic (held-out rates over 6 seeds of 1000
    # calibration frames: 0.4-3.2 %; of 2000: 0.95-1.9 %)
    kw = {"seconds": 64.0, "seed": 0, "next_sources": 0}  # next sources: test_rescue_sources
    # the accumulated-window test at two lengths, at 5 % so that 125 fresh windows can
    # measure its rate (test_accumulated_threshold_holds_its_rate_on_fresh_noise_windows)
    kw.update(accumulated_rate=0.05, window_frames=(4, 16), window_draws=1000)
    return D.calibrate_detector(MICS, FS, grid=GRID, engine=engine, **kw)


@pytest.fixture(scope="module")
def fresh(engine):
    """Scores, levels and GCCs of 2000 fresh noise frames (another seed)."""
    return D.score_levels(engine, D.noise_frames(MICS, FS, 2000, N, seed=123), gcc=True)


def test_calibrated_false_alarm_rate_holds_on_fresh_noise(engine, detector, fresh):
    assert detector.false_alarm == 0.01 and detector.statistic == "peak"
    assert detector.n_frames == 2000 and "directional" in detector.calibration
    assert detector.calibration.startswith("simulated:") and detector.floor_frames == 31
    fresh, levels, _ = fresh
    rate = float(np.mean(D.detect(fresh, detector, levels)))
    assert 0.003 <= rate <= 0.025, rate  # 1 % +- 3 sd (calibration and test)
    # the union of the two tests: each alone flags fewer
    alone = np.mean(D.detect(fresh, detector._replace(rise_db=None)))
    assert alone < rate


#: machinery the simulated calibration does not know: two sources elsewhere, 0.6 of the
#: noise power (two, as the default: simulate_frames compiled once)
MACHINE = {"noise_sources": ((1.2, -0.6), (0.3, 1.0)), "noise_source_fraction": 0.6}


def test_calibration_on_a_noise_recording_holds_its_rate_on_held_out_noise(engine, detector):
    """A noise-only recording of the site (another realisation than the held-out noise)
    sets the rate there; the simulated calibration does not know this machinery."""
    rec = D.noise_frames(MICS, FS, 600, N, seed=1, **MACHINE)  # 19 s recorded
    held, levels = D.score_levels(engine, D.noise_frames(MICS, FS, 600, N, seed=2, **MACHINE))
    signals = rec.transpose(1, 0, 2).reshape(MICS.shape[0], -1)  # (M, T) as recorded
    kw = {"next_sources": 0, "accumulated_rate": None}  # the per-frame rate is tested here
    det = D.calibrate_detector(MICS, FS, grid=GRID, engine=engine, noise=signals, **kw)
    assert det.calibration.startswith("recording: 600 frames") and det.n_frames == 600
    rate = float(np.mean(D.detect(held, det, levels)))
    assert 0.001 <= rate <= 0.025, rate
    assert np.mean(D.detect(held, detector, levels)) > 0.5  # the simulated one: wrong here
    assert D.Detector.from_dict(det.to_dict()) == det


def test_level_rise_is_a_running_minimum():
    rng = np.random.default_rng(3)
    x = rng.normal(0.0, 1.0, 40)
    x[[5, 6, 20]] = np.nan  # frames that are not valid: out of the floor, never risen
    w = 7
    want = np.full(x.size, -np.inf)
    for i in range(x.size):
        past = [v for v in x[max(0, i - w + 1) : i + 1] if np.isfinite(v)]
        if np.isfinite(x[i]):
            want[i] = x[i] - min(past)
    np.testing.assert_allclose(D.level_rise(x, w), want)
    s = rng.normal(size=500)
    r = rng.normal(size=500)
    ts, tr, q = D.union_thresholds(s, r, 0.02)
    union = np.mean((s > ts) | (r > tr))
    assert 0.01 <= q <= 0.02 and 0.015 <= union <= 0.02, (q, union)


def _source_frames(signal, db, key):
    x = simulate.simulate_frames(
        key, MICS, np.array([1.1, -0.4], np.float32), FS, 200, N, snr_db=db,
        noise="diffuse", noise_sources=NOISE, noise_source_fraction=0.3,
        sensor_noise_db=db + 16.0, signal=signal,
    )  # fmt: skip
    return np.asarray(x)


def test_a_0_db_source_is_detected_in_at_least_90_percent_of_frames(engine, detector):
    """White and band-limited (300-3400 Hz) sources at 0 dB, with diffuse + directional +
    sensor noise: >= 90 % of frames detected at the 1 % false-alarm threshold."""
    key = jax.random.PRNGKey(5)
    rng = np.random.default_rng(0)
    white = rng.standard_normal((200, N)).astype(np.float32)
    spec = np.fft.rfft(white, axis=-1)
    f = np.fft.rfftfreq(N, 1 / FS)
    spec[:, (f < 300) | (f > 3400)] = 0
    band = np.fft.irfft(spec, n=N, axis=-1).astype(np.float32)
    white = D.score_levels(engine, _source_frames(white, 0.0, key))  # one compiled shape
    limited = D.score_levels(engine, _source_frames(band, 0.0, key))
    for scores, levels in (white, limited):  # continuous: the score's threshold finds it
        assert np.mean(D.detect(scores, detector, levels)) >= 0.9


def test_scores_match_the_statistic_of_the_maps(engine):
    sig = np.random.default_rng(1).standard_normal((200, N)).astype(np.float32)
    x = _source_frames(sig, 5.0, jax.random.PRNGKey(1))[:8]
    out = engine.run(np.concatenate([x, np.zeros((56, *x.shape[1:]), np.float32)]), with_map=False)
    m = engine.maps(out["gcc"][:8])  # the map is the lookup of the GCCs
    want = np.max(m, axis=-1) / engine.num_pairs
    np.testing.assert_allclose(out["score"][:8], want, rtol=1e-5)
    assert np.all(out["score"][8:] == -np.inf)  # silent padding: not valid, never detected
    # the in-band level: 10 log10 of the mean |rfft|^2 over channels and band bins
    spec = np.fft.rfft(x.astype(np.float64), axis=-1)[..., engine._bins]
    level = 10 * np.log10(np.mean(np.abs(spec) ** 2, axis=(1, 2)))
    np.testing.assert_allclose(out["level"][:8], level, atol=1e-3)
    assert np.all(np.isnan(out["level"][8:]))
    c = activity_score(m, engine.num_pairs, "contrast")
    np.testing.assert_allclose(c, (m.max(-1) - m.mean(-1)) / m.std(-1), rtol=1e-5)


def test_calibration_key_names_the_geometry(engine):
    key = D.calibration_key(engine)
    assert key == D.calibration_key(engine) and len(key) == 32
    other = make_engine(MICS * 1.01, GRID, FS, frame=N)  # not compiled: no run
    assert D.calibration_key(other) != key


def test_window_detection_is_a_binomial_test():
    # 43 frames at 1 %: P(>= 2) = 0.069, P(>= 3) = 0.0092
    assert not D.window_detected(2, 43, 0.01, 0.01)
    assert D.window_detected(3, 43, 0.01, 0.01)
    assert not D.window_detected(0, 43, 0.01, 0.5)
    # several rates, Bonferroni: 3 of 43 at 1 % passes 0.01 but not 0.005 (P = 0.0092);
    # 20 of 43 at a loose 20 % passes (P(>= 20) = 8e-5), 14 does not (P = 0.036)
    strict, loose = np.arange(43) < 3, np.arange(43) < 20
    assert D.window_test([(strict, 0.01)], 43, 0.01) == 0
    assert D.window_test([(strict, 0.01), (loose, 0.2)], 43, 0.01) == 1
    assert D.window_test([(strict, 0.01), (np.arange(43) < 14, 0.2)], 43, 0.01) is None
    det = D.Detector(0.5, 0.01, "peak", "test", 100)
    assert D.Detector.from_dict(det.to_dict()) == det
    np.testing.assert_array_equal(
        D.detect([0.4, 0.6, np.nan, -np.inf, 0.5], det), [False, True, False, False, False]
    )


def test_bad_input_is_named(engine):
    with pytest.raises(ValueError, match="false_alarm must be a rate in"):
        D.calibrate_detector(MICS, FS, grid=GRID, engine=engine, false_alarm=0.0)
    with pytest.raises(ValueError, match="false_alarm must be a rate in"):
        D.calibrate_detector(MICS, FS, grid=GRID, engine=engine, false_alarm=1.5)
    with pytest.raises(ValueError, match="too few for a 0.01 false-alarm quantile"):
        D.calibrate_detector(MICS, FS, grid=GRID, engine=engine, seconds=0.1)
    with pytest.raises(ValueError, match="seconds must be a positive duration"):
        D.calibrate_detector(MICS, FS, grid=GRID, engine=engine, seconds=-3)
    with pytest.raises(ValueError, match="statistic must be one of"):
        D.calibrate_detector(MICS, FS, grid=GRID, statistic="loud")
    with pytest.raises(ValueError, match="statistic 'contrast' differs"):
        D.calibrate_detector(MICS, FS, grid=GRID, engine=engine, statistic="contrast")
    with pytest.raises(ValueError, match="detector must be a Detector"):
        D.detect([1.0], 0.5)
    with pytest.raises(ValueError, match="detector dict lacks 'threshold'"):
        D.Detector.from_dict({"false_alarm": 0.01, "statistic": "peak"})
    with pytest.raises(ValueError, match="detector statistic must be one of"):
        D.Detector.from_dict({"threshold": 1, "false_alarm": 0.01, "statistic": "x"})
    with pytest.raises(ValueError, match="noise_sources must be"):
        D.noise_frames(MICS, FS, 4, N, noise_sources=[[1.0, 2.0, 3.0, 4.0]])
    rec = np.random.default_rng(0).standard_normal((MICS.shape[0], 60 * N)).astype(np.float32)
    kw = {"grid": GRID, "engine": engine}
    with pytest.raises(ValueError, match="noise recording gives 60 noise frames, too few"):
        D.calibrate_detector(MICS, FS, noise=rec, **kw)
    with pytest.raises(ValueError, match="noise has 4 channels but mics lists 5"):
        D.calibrate_detector(MICS, FS, noise=rec[:4], **kw)
    frames = rec.reshape(MICS.shape[0], 60, N).transpose(1, 0, 2)  # (L, M, N) frames
    with pytest.raises(ValueError, match="noise has 4 channels but mics lists 5"):
        D.calibrate_detector(MICS, FS, noise=frames[:, :4], **kw)
    with pytest.raises(ValueError, match="noise recording gives 60 noise frames, too few"):
        D.calibrate_detector(MICS, FS, noise=frames, **kw)
    with pytest.raises(ValueError, match="noise frames have 256 samples, the engine takes 512"):
        D.calibrate_detector(MICS, FS, noise=frames[..., :256], **kw)
    bad = np.tile(rec, (1, 3))
    bad[2, 7 * N + 3] = np.nan
    with pytest.raises(ValueError, match="noise has NaN or inf samples in 1 of 180 frames"):
        D.calibrate_detector(MICS, FS, noise=bad, **kw)
    with pytest.raises(ValueError, match="shorter than one 512-sample frame"):
        D.calibrate_detector(MICS, FS, noise=rec[:, :100], **kw)
    with pytest.raises(ValueError, match=r"noise must be \(M, T\) samples or"):
        D.calibrate_detector(MICS, FS, noise=rec[0], **kw)
    with pytest.raises(ValueError, match="false_alarm must be a rate in"):
        D.calibrate_detector(MICS, FS, noise=rec, false_alarm=1.0, **kw)
    with pytest.raises(ValueError, match="floor_s must be a positive duration"):
        D.calibrate_detector(MICS, FS, floor_s=0.0, **kw)
    with pytest.raises(ValueError, match="next_sources must be an integer >= 0"):
        D.calibrate_detector(MICS, FS, next_sources=-1, **kw)
    with pytest.raises(ValueError, match="suppress_s must be a positive duration"):
        D.calibrate_detector(MICS, FS, suppress_s=-1e-3, **kw)
    with pytest.raises(ValueError, match=r"window_rate must be above false_alarm \(0.01\)"):
        D.calibrate_detector(MICS, FS, window_rate=0.005, **kw)
    with pytest.raises(ValueError, match="window_rate must be a rate in"):
        D.calibrate_detector(MICS, FS, window_rate=1.0, **kw)
    rise = D.Detector(0.5, 0.01, "peak", "test", 100, 1.0, 5)
    with pytest.raises(ValueError, match="pass the frames' levels"):
        D.detect([1.0], rise)
    with pytest.raises(ValueError, match="levels must have the scores' shape"):
        D.detect([1.0, 2.0], rise, [1.0])
    with pytest.raises(ValueError, match="rise_db but floor_frames < 1"):
        D.Detector.from_dict({**rise.to_dict(), "floor_frames": 0})
    with pytest.raises(ValueError, match="floor_frames must be an integer >= 1"):
        D.level_rise([1.0], 0)


def test_online_detector_bad_input():
    """The live path's detector: a Detector, contiguous band bins with a rise term, and the
    frame's samples whenever a valid frame needs its level."""
    from vinejax.rescue.detect import Detector, OnlineDetector

    det = Detector(1.0, 0.01, "peak", "test", 0, rise_db=6.0, floor_frames=4)
    with pytest.raises(ValueError, match="detector must be a Detector"):
        OnlineDetector(0.5, np.arange(3, 9))
    with pytest.raises(ValueError, match="contiguous"):
        OnlineDetector(det, [3, 5, 6])
    online = OnlineDetector(det, np.arange(3, 9))
    with pytest.raises(ValueError, match="needs each frame's samples"):
        online.push(0.2, None, True)
    assert online.push(float("nan"), None, False) is False  # an invalid frame: never
    plain = OnlineDetector(det._replace(rise_db=None), [])  # the threshold alone
    assert plain.push(1.5) and not plain.push(0.5) and not plain.push(float("nan"))


def _plain_map(engine, gcc):
    """Plain numpy SRP map of one window GCC ``(P, W)``: each pair's GCC read by linear
    interpolation at the pair's TDOA of every grid point, summed over the pairs."""
    tau = engine.pair_tdoas(engine.grid)  # (G, P)
    lag_t = engine.lags * engine.lag_seconds
    return sum(np.interp(tau[:, p], lag_t, gcc[p]) for p in range(gcc.shape[0]))


def test_accumulated_score_is_the_peak_of_the_mean_map(engine):
    """accumulated_score against a plain-numpy transcription (mean GCC, mask, the map by
    np.interp at the TDOAs, peak over pairs), and the nulls' draws replayed by hand."""
    rng = np.random.default_rng(8)
    g = rng.standard_normal((6, engine.num_pairs, engine.lags.size)).astype(np.float32) * 0.1
    mask = (rng.random(g.shape[1:]) > 0.3).astype(np.float32)
    want = _plain_map(engine, g.astype(np.float64).mean(0) * mask).max() / engine.num_pairs
    got = D.accumulated_score(engine, g, "peak", mask)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-6)
    c = _plain_map(engine, g.astype(np.float64).mean(0))
    np.testing.assert_allclose(
        D.accumulated_score(engine, g, "contrast"), (c.max() - c.mean()) / c.std(), rtol=1e-3
    )
    # the null: random subsets of frames, k random directions suppressed per draw
    pool = rng.standard_normal((20, *g.shape[1:])).astype(np.float32) * 0.1
    width = 1.0 / engine.fmax
    got = D.accumulated_nulls(engine, pool, (3, 5), 1, 4, width, np.random.default_rng(3))
    r = np.random.default_rng(3)
    for a, n in enumerate((3, 5)):
        idx = np.argpartition(r.random((4, 20)), n - 1, axis=1)[:, :n]
        for k in range(2):
            masks = D.random_masks(engine, 4, k, width, r)
            for j in range(4):
                ref = _plain_map(engine, pool[idx[j]].astype(np.float64).mean(0) * masks[j])
                np.testing.assert_allclose(got[a, k, j], ref.max() / engine.num_pairs, rtol=1e-4)
    pick = np.random.default_rng(4).choice(GRID.shape[0], 2, replace=False)
    np.testing.assert_array_equal(
        D.random_masks(engine, 1, 2, width, np.random.default_rng(4))[0],
        engine.suppression_mask(GRID[pick], width),
    )


def test_pair_normalized_map_matches_a_plain_numpy_transcription(engine):
    """accumulated_map's pair normalization against plain numpy: the map of the masked
    mean GCC divided, direction by direction, by the map of the mask (the pairs it leaves,
    at least min_pairs), times P; a given coverage replaces the mask's; an unmasked
    window is the plain map; and the nulls with a base mask, replayed by hand (its
    coverage normalizes every draw)."""
    rng = np.random.default_rng(18)
    p = engine.num_pairs
    g = rng.standard_normal((5, p, engine.lags.size)).astype(np.float32) * 0.1
    width = 1.0 / engine.fmax
    base = engine.suppression_mask(GRID[[7, 400]], width)  # two "machines"
    mask = base * engine.suppression_mask(GRID[[150]], width)
    mean = g.astype(np.float64).mean(0)
    cover = _plain_map(engine, mask.astype(np.float64))
    assert cover.min() < 3.0 < 5.5 < cover.max()  # directions cut to below each floor
    for mp in (1.0, 3.0, 5.5):
        want = _plain_map(engine, mean * mask) * p / np.maximum(cover, mp)
        np.testing.assert_allclose(D.accumulated_map(engine, g, mask, mp), want, rtol=1e-4,
                                   atol=1e-5)  # fmt: skip
        got = D.accumulated_score(engine, g, "peak", mask, mp)
        np.testing.assert_allclose(got, want.max() / p, rtol=1e-4, atol=1e-6)
    cb = _plain_map(engine, base.astype(np.float64))
    want = _plain_map(engine, mean * mask) * p / np.maximum(cb, 3.0)
    got = D.accumulated_map(engine, g, mask, 3.0, coverage=cb)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(  # nothing masked, or no normalization: the plain map
        D.accumulated_map(engine, g, None, 3.0), _plain_map(engine, mean), rtol=1e-4, atol=1e-5
    )
    np.testing.assert_allclose(
        D.accumulated_map(engine, g, mask, None), _plain_map(engine, mean * mask), rtol=1e-4,
        atol=1e-5,
    )  # fmt: skip
    pool = rng.standard_normal((20, *g.shape[1:])).astype(np.float32) * 0.1
    got = D.accumulated_nulls(engine, pool * base, (3,), 1, 4, width, np.random.default_rng(3),
                              base_mask=base, min_pairs=3.0)  # fmt: skip
    r = np.random.default_rng(3)
    idx = np.argpartition(r.random((4, 20)), 2, axis=1)[:, :3]
    for k in range(2):
        masks = D.random_masks(engine, 4, k, width, r) * base
        for j in range(4):
            m = _plain_map(engine, (pool * base)[idx[j]].astype(np.float64).mean(0) * masks[j])
            want = (m * p / np.maximum(cb, 3.0)).max() / p
            np.testing.assert_allclose(got[0, k, j], want, rtol=1e-4)


def test_pair_normalization_is_saved_and_an_old_detector_loads_without_it(engine):
    """Detector.accumulated_min_pairs survives to_dict / from_dict; a dict saved before it
    existed loads with None (the plain map its thresholds were calibrated on); bad values
    are named."""
    det = D.Detector(0.5, 0.01, "peak", "t", 100, accumulated_min_pairs=3.0)
    assert D.Detector.from_dict(det.to_dict()) == det
    old = det.to_dict()
    del old["accumulated_min_pairs"]
    assert D.Detector.from_dict(old).accumulated_min_pairs is None
    for bad in (0.5, "x", True, float("nan")):
        with pytest.raises(ValueError, match="bad value"):
            D.Detector.from_dict(det.to_dict() | {"accumulated_min_pairs": bad})
        with pytest.raises(ValueError, match="accumulated_min_pairs must be a number of pairs"):
            D.calibrate_detector(MICS, FS, grid=GRID, engine=engine, accumulated_min_pairs=bad)
    g = np.zeros((2, engine.num_pairs, engine.lags.size), np.float32)
    with pytest.raises(ValueError, match="accumulated_min_pairs must be a number of pairs"):
        D.accumulated_map(engine, g, g[0], 0.0)
    with pytest.raises(ValueError, match="coverage must be"):
        D.accumulated_map(engine, g, g[0], 3.0, coverage=np.ones(3))


def test_accumulated_threshold_holds_its_rate_on_fresh_noise_windows(engine, detector, fresh):
    """Windows of 16 fresh noise frames pass the accumulated test at about its calibrated
    rate (5 % here, so that 125 windows measure it), and a weak static source that the
    per-frame threshold mostly misses passes it in every window."""
    det = detector
    assert (
        det.accumulated_rate == 0.05
        and det.accumulated_frames == (4, 16)
        and len(det.accumulated_thresholds[0]) == 1
    )
    t16 = det.accumulated_threshold(16, 0)
    assert det.accumulated_threshold(20, 3) == t16 and det.accumulated_threshold(3, 0) is None
    assert det.accumulated_threshold(8, 0) == det.accumulated_thresholds[0][0] > t16
    g = fresh[2]
    fa = [D.accumulated_score(engine, g[i : i + 16]) > t16 for i in range(0, 2000, 16)]
    assert 1 <= sum(fa) <= 14, sum(fa)  # 125 windows at 5 %: mean 6.25, sd 2.4
    sig = np.random.default_rng(1).standard_normal((200, N)).astype(np.float32)
    x = _source_frames(sig, -9.0, jax.random.PRNGKey(3))
    scores, _, gs = D.score_levels(engine, x, gcc=True)
    assert np.mean(scores > det.threshold) < 0.5  # the per-frame threshold: mostly missed
    assert all(D.accumulated_score(engine, gs[i : i + 16]) > t16 for i in range(0, 192, 16))
    assert D.Detector.from_dict(det.to_dict()) == det


def test_accumulated_test_bad_input_is_named(engine):
    kw = {"grid": GRID, "engine": engine}
    with pytest.raises(ValueError, match="accumulated_rate must be a rate in"):
        D.calibrate_detector(MICS, FS, accumulated_rate=0.0, **kw)
    for bad in ((), (4, 2), (0, 3), (2.5,), 7):
        with pytest.raises(ValueError, match="window_frames must be increasing integers"):
            D.calibrate_detector(MICS, FS, window_frames=bad, **kw)
    with pytest.raises(ValueError, match=r"window_draws must be an integer >= 1 / accumulated"):
        D.calibrate_detector(MICS, FS, window_draws=100, **kw)
    g = np.zeros((3, engine.num_pairs, engine.lags.size), np.float32)
    with pytest.raises(ValueError, match="gccs must be"):
        D.accumulated_score(engine, g[:0])
    with pytest.raises(ValueError, match="gccs must be"):
        D.accumulated_score(engine, g[0])
    det = D.Detector(0.5, 0.01, "peak", "test", 100, None, 0, (), None, None, (), 0.005, (4,))
    with pytest.raises(ValueError, match="one non-empty row per accumulated_frames"):
        D.Detector.from_dict(det.to_dict())
    with pytest.raises(ValueError, match="window length 9 needs 1..4"):
        D.accumulated_nulls(engine, g.repeat(2, 0)[:4], (9,), 0, 10, 1e-3, np.random.default_rng())


def _plain_learning(engine, g, gd, count, width, rng, n, rate, draws):
    """Plain-numpy transcription of learn_interferers' test (the same random draws): the
    diffuse null's quantiles, the recording's random n-frame windows, per candidate the
    median of their masked mean maps' peaks (np.interp lookup) and the candidate at the
    grid argmax of the whole recording's masked mean map."""
    null = D.accumulated_nulls(engine, gd, (n,), count - 1, draws, width, rng)[0]
    limits = np.quantile(null, 1.0 - rate, axis=-1, method="higher")
    idx = np.argpartition(rng.random((draws, g.shape[0])), n - 1, axis=1)[:, :n]
    g64 = g.astype(np.float64)
    mask = np.ones(g.shape[1:])
    cells, stats = [], []
    for j in range(count):
        cell = int(np.argmax(_plain_map(engine, g64.mean(0) * mask)))
        peaks = [_plain_map(engine, g64[i].mean(0) * mask).max() for i in idx]
        stat = float(np.median(peaks)) / engine.num_pairs
        if not stat > limits[j]:
            break
        cells.append(cell)
        stats.append(stat)
        mask = mask * engine.suppression_mask(engine.grid[cell][None], width)
    return cells, stats


def test_learn_interferers_matches_a_plain_numpy_transcription(engine):
    """The learning statistic (median accumulated peak of random recording windows, the
    found interferers suppressed) and its diffuse null, transcribed with np.interp maps:
    the same scores, the learned points in the cells of the plain map's argmax."""
    width = 1.0 / engine.fmax
    rec = D.noise_frames(MICS, FS, 256, N, seed=21, **MACHINE)[:40]
    dif = D.noise_frames(MICS, FS, 256, N, seed=22, noise_sources=None)[:40]
    g = D.score_levels(engine, rec, gcc=True)[2]
    gd = D.score_levels(engine, dif, gcc=True)[2]
    kw = {"frames": 8, "rate": 0.05, "draws": 20}
    pts, scores = D.learn_interferers(engine, g, gd, 3, width, np.random.default_rng(6), **kw)
    cells, stats = _plain_learning(engine, g, gd, 3, width, np.random.default_rng(6), 8, 0.05, 20)
    assert len(cells) >= 1 and pts.shape == (len(cells), 2)
    np.testing.assert_allclose(scores, stats, rtol=1e-4)
    for p, cell in zip(pts, cells, strict=True):  # refined within the argmax's cell
        assert np.linalg.norm(p - engine.grid[cell]) <= 1.5 * engine.resolution
    none = D.learn_interferers(engine, g, gd, 0, width, np.random.default_rng(6), **kw)
    assert none[0].shape == (0, 2) and none[1].shape == (0,)


def _bearing(p) -> float:
    return float(np.degrees(np.arctan2(p[1], p[0])))


def test_interferers_are_learned_from_a_planted_machine_and_not_from_diffuse_noise(engine):
    """A noise-only recording with two machines (known positions) teaches both: their
    bearings within 5 degrees; diffuse + sensor noise alone teaches none; the thresholds
    fall once the machines are suppressed; the dict round trip keeps them and an old
    cache entry without them loads as a detector without interferers."""
    kw = {"grid": GRID, "engine": engine, "next_sources": 1, "window_rate": None}
    kw.update(window_frames=(16,), window_draws=400)
    rec = D.noise_frames(MICS, FS, 600, N, seed=31, **MACHINE)
    sig = rec.transpose(1, 0, 2).reshape(MICS.shape[0], -1)
    before = D.calibrate_detector(MICS, FS, noise=sig, interferers=0, **kw)
    det = D.calibrate_detector(MICS, FS, noise=sig, interferers=3, **kw)
    want = sorted(_bearing(p) for p in MACHINE["noise_sources"])
    got = sorted(_bearing(p) for p in det.interferers)
    assert len(got) == 2 and np.allclose(got, want, atol=5.0), (got, want)
    assert before.interferers == () and "2 known interferer(s)" in det.calibration
    assert det.threshold == before.threshold  # the per-frame detection never suppresses
    assert det.accumulated_threshold(16, 0) < 0.7 * before.accumulated_threshold(16, 0)
    assert det.next_threshold(1) < before.next_threshold(1)
    assert D.Detector.from_dict(det.to_dict()) == det
    new = ("interferer", "occupied")  # the fields an older cached calibration lacks
    old = {k: v for k, v in det.to_dict().items() if not k.startswith(new)}
    assert D.Detector.from_dict(old).interferers == ()
    dif = D.noise_frames(MICS, FS, 600, N, seed=32, noise_sources=None)
    sig = dif.transpose(1, 0, 2).reshape(MICS.shape[0], -1)
    assert D.calibrate_detector(MICS, FS, noise=sig, interferers=3, **kw).interferers == ()
    mask = det.interferer_mask(engine)
    np.testing.assert_array_equal(mask, engine.suppression_mask(det.interferers, det.suppress_s))
    assert before.interferer_mask(engine) is None


def test_interferer_bad_input_is_named(engine):
    kw = {"grid": GRID, "engine": engine}
    for bad in (-1, 1.5, True, "2"):
        with pytest.raises(ValueError, match="interferers must be an integer >= 0 or None"):
            D.calibrate_detector(MICS, FS, interferers=bad, **kw)
    with pytest.raises(ValueError, match="needs a noise-only recording"):
        D.calibrate_detector(MICS, FS, interferers=1, **kw)
    det = D.Detector(0.5, 0.01, "peak", "t", 100, suppress_s=1e-4, interferers=((1.0, 0.0),))
    with pytest.raises(ValueError, match="interferers must be rows of one length, one score"):
        D.Detector.from_dict(det.to_dict())  # no score
    bad = det._replace(interferer_scores=(0.2,), interferers=((1.0, 0.0, 0.0),))
    with pytest.raises(ValueError, match="do not fit the engine"):
        bad.interferer_mask(engine)
    with pytest.raises(ValueError, match="bad value"):
        D.Detector.from_dict({**det.to_dict(), "interferers": [["x", 1.0]]})
    two = det._replace(interferer_scores=(0.2,), accumulated_rate=0.005, accumulated_frames=(4,))
    two = two._replace(accumulated_thresholds=((0.1,),), occupied_thresholds=((0.1, 0.2),))
    with pytest.raises(ValueError, match="occupied_thresholds must hold one row per"):
        D.Detector.from_dict(two.to_dict())


@pytest.mark.parametrize(
    "extra,needle",
    [
        (["--interferers", "2", "--integrate", "1"], "give --noise NOISE.wav too"),
        (["--interferers", "-1", "--noise", "n.wav"], "--interferers"),
        (["--interferers", "1.5", "--noise", "n.wav"], "--interferers"),
    ],
)
def test_cli_interferers_bad_input_is_one_line(tmp_path, capsys, extra, needle):
    """`vinejax localize --interferers N` needs --noise and an integer 0..8: one line."""
    from scipy.io import wavfile

    from vinejax.cli import main

    (tmp_path / "mics.json").write_text("[[0.3, 0], [0, 0.3], [-0.3, 0], [0, -0.3]]")
    wavfile.write(tmp_path / "a.wav", 16000, np.zeros((4096, 4), np.int16))
    argv = ["localize", str(tmp_path / "a.wav"), "--mics", str(tmp_path / "mics.json")]
    try:
        rc = main([*argv, *extra])
    except SystemExit as exc:
        rc = exc.code
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and "Traceback" not in "\n".join(err)
    assert err[-1].startswith("vinejax localize: error:") and needle in err[-1], err
