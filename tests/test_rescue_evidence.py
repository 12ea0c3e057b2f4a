"""Evidence over time (vinejax.rescue.evidence): accumulation, sub-grid refinement, regions.

Everything runs on one small geometry (the paper's circle, 16 kHz, 512-sample frames,
a 10 cm near-field grid), so each jitted part compiles once for the module.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vinejax import geometry, grids, pipeline, simulate
from vinejax.rescue import evidence as E
from vinejax.rescue.detect import DEFAULT_NOISE_SOURCES
from vinejax.rescue.engine import make_engine

FS = 16000.0
N = 512
MICS = np.asarray(geometry.preset("circle").positions(), np.float32)
GRID = grids.near_grid_2d(3.2, 0.1)
NOISE = np.asarray(DEFAULT_NOISE_SOURCES, np.float32)


@pytest.fixture(scope="module")
def engine():
    return make_engine(MICS, GRID, FS, frame=N)


F = 8  # frames per window (scene)
#: scenes of the module: 240 with 1.5 cm mic error at -5/0/13 dB (regions), then 36
#: without at 0/13 dB (accuracy); one vectorised simulation, compiled once
N_COVER, N_ACC = 240, 36


@pytest.fixture(scope="module")
def scenes():
    """Frames ``(W, F, M, N)`` of static scenes (random source at 0.5-1.5 m), each heard by
    its own perturbed array (the localizer assumes MICS), with the project's impairments:
    diffuse + directional + sensor noise. Returns ``(frames, sources (W, 2), snr (W,))``."""
    rng = np.random.default_rng(11)
    w = N_COVER + N_ACC
    az = rng.uniform(-np.pi, np.pi, w)
    r = rng.uniform(0.5, 1.5, w)
    src = np.stack([r * np.cos(az), r * np.sin(az)], -1).astype(np.float32)
    snr = np.concatenate([np.resize([-5.0, 0.0, 13.0], N_COVER), np.resize([0.0, 13.0], N_ACC)])
    sigma = np.concatenate([np.full(N_COVER, 0.015), np.zeros(N_ACC)])
    keys = jax.random.split(jax.random.PRNGKey(11), w)

    def one(key, s, db, sd):
        true = MICS + sd * jax.random.normal(jax.random.fold_in(key, 1), MICS.shape)
        x = simulate.simulate_frames(
            key, true, s, FS, F, N, snr_db=db, noise="diffuse",
            noise_sources=NOISE, noise_source_fraction=0.3,
        )  # fmt: skip
        z = jax.random.normal(jax.random.fold_in(key, 2), x.shape)
        return x + 10.0 ** (-(db + 16.0) / 20.0) * z

    x = jax.jit(jax.vmap(one))(
        keys, jnp.asarray(src), jnp.asarray(snr, jnp.float32), jnp.asarray(sigma, jnp.float32)
    )
    return np.asarray(x), src, snr


def test_accumulated_map_is_the_lookup_of_the_summed_gcc(engine, scenes):
    x = scenes[0][N_COVER]
    ev = E.evidence_from_frames(x, MICS, FS, grid=GRID, engine=engine, keep_maps=True)
    summed = engine.maps(ev.gccs.sum(axis=0)[None])[0]
    np.testing.assert_allclose(summed, ev.maps.sum(axis=0), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(ev.frame_maps([1, 2]), ev.maps[[1, 2]], atol=1e-5)
    # the per-frame estimates are make_localizer's (no second localize pass needed)
    from vinejax import srp

    est = srp.make_localizer(MICS, GRID, FS, frame_len=N)(x)
    np.testing.assert_allclose(ev.estimates, np.asarray(est.estimate), atol=1e-6)
    np.testing.assert_array_equal(ev.valid, np.asarray(est.valid))


def _integrate(engine, frames, **kw):
    x = frames.reshape(-1, MICS.shape[0], N)
    ev = E.evidence_from_frames(x, MICS, FS, grid=GRID, engine=engine)
    wins = E.integrate(ev, window_s=F * N / FS, **kw)
    assert len(wins) == frames.shape[0] and all(w.n_frames == F for w in wins)
    return ev, wins


def test_accumulated_estimate_beats_per_frame_mean_and_plain_sum(engine, scenes):
    """No microphone error: at 0 and 13 dB the refined accumulated estimate is no worse
    than the per-frame mean error on the same frames, and better than a plain sum's grid
    argmax at 13 dB, where the per-frame error is at the grid's resolution (the gain is
    the sub-grid refinement of the accumulated map)."""
    frames, src, snr = (a[N_COVER:] for a in scenes)
    ev, wins = _integrate(engine, frames)
    acc, per_frame, plain = [], [], []
    for w, s in zip(wins, src, strict=True):
        acc.append(np.linalg.norm(w.estimate - s))
        per_frame.append(np.mean(np.linalg.norm(ev.estimates[w.frames] - s, axis=-1)))
        plain.append(np.linalg.norm(GRID[np.argmax(ev.frame_maps(w.frames).sum(0))] - s))
    acc, per_frame, plain = map(np.asarray, (acc, per_frame, plain))
    for db in (0.0, 13.0):
        k = snr == db
        assert acc[k].mean() <= per_frame[k].mean(), (db, acc[k].mean(), per_frame[k].mean())
    # 13 dB: the per-frame error is at the grid's resolution; the refinement beats the sum
    k = snr == 13.0
    assert acc[k].mean() <= 0.8 * plain[k].mean(), (acc[k].mean(), plain[k].mean())
    # 0 dB, 8 frames: the error is the noise's (~13 cm, > the 10 cm spacing) and a local
    # refinement can only move the sum's maximum by noise-level amounts: equal within 5 %
    # over 18 windows (benchmarks/bench_evidence.py measures the 2 s windows)
    k = snr == 0.0
    assert acc[k].mean() <= 1.05 * plain[k].mean(), (acc[k].mean(), plain[k].mean())


def test_nominal_90_percent_region_is_calibrated(engine, scenes):
    """1.5 cm microphone error, diffuse + directional + sensor noise, -5/0/13 dB: the
    nominal 90 % ellipse holds the truth in 85-95 % of 240 windows of 8 frames."""
    frames, src, snr = (a[:N_COVER] for a in scenes)
    _, wins = _integrate(engine, frames, level=0.9)
    assert all(w.region.kind == "ellipse" for w in wins)
    hits = np.array([w.region.contains(s) for w, s in zip(wins, src, strict=True)])
    for db in (-5.0, 0.0, 13.0):
        print(db, hits[snr == db].mean())
    cover = float(np.mean(hits))
    assert 0.85 <= cover <= 0.95, cover


def test_invalid_frames_never_enter_an_accumulated_map(engine, scenes):
    x = scenes[0][N_COVER + 1]
    bad = x.copy()
    bad[4, 2, 10] = np.nan  # NaN sample
    bad[5] = 0.0  # silent frame
    bad[6] = 0.0
    bad[6, 0] = 1.0  # one live channel: silent for the SRP
    bad[7, 1, :] = np.inf
    ev = E.evidence_from_frames(bad, MICS, FS, grid=GRID, engine=engine)
    assert ev.valid.tolist() == [True] * 4 + [False] * 4
    assert not ev.detected[4:].any() and np.all(ev.scores[4:] == -np.inf)
    (w,) = E.integrate(ev, window_s=F * N / FS, bootstrap=100, seed=3)
    assert w.n_frames == 8 and w.n_detected == 4
    est, reg, amap = E.estimate_window(
        engine, ev.gccs[:4], bootstrap=100, rng=np.random.default_rng(3), n_max=8
    )
    np.testing.assert_allclose(w.estimate, est, atol=1e-6)
    np.testing.assert_allclose(w.region.covariance, reg.covariance, rtol=1e-6)
    assert np.isfinite(w.estimate).all() and np.isfinite(w.region.covariance).all()


def test_skip_detected_leaves_the_other_windows_unchanged(engine, scenes):
    """``skip_detected`` (``localize --sources``: find_sources estimates those windows):
    windows judged detected get no estimate nor region, the others exactly the estimate
    and region they get without it (the random draws are made for every window)."""
    from vinejax.rescue.detect import Detector

    x = scenes[0][N_COVER : N_COVER + 4].reshape(-1, MICS.shape[0], N)
    ev = E.evidence_from_frames(x, MICS, FS, grid=GRID, engine=engine)
    det = np.zeros(32, bool)
    det[0:8] = True  # 8 of 8: detected at a 5 % per-frame rate
    det[9] = True  # 1 of 8: not detected (P(>= 1) = 0.34), but accumulated
    det[16:24] = True
    det[26:28] = True  # 2 of 8: not detected (P(>= 2) = 0.06)
    ev = ev._replace(detected=det, detector=Detector(0.0, 0.05, "peak", "test", 100))
    kw = dict(window_s=F * N / FS, bootstrap=30, seed=4)
    full, skip = E.integrate(ev, **kw), E.integrate(ev, skip_detected=True, **kw)
    assert [w.detected for w in full] == [True, False, True, False]
    assert [w.n_detected for w in skip] == [8, 1, 8, 2]
    for a, b in zip(full, skip, strict=True):
        same = ("t0", "t1", "score", "detected", "n_frames")
        assert [getattr(a, k) for k in same] == [getattr(b, k) for k in same]
        if a.detected:
            assert b.estimate is None and b.region is None
        else:
            np.testing.assert_array_equal(b.estimate, a.estimate)
            np.testing.assert_array_equal(b.region.covariance, a.region.covariance)


def test_integrate_batches_windows_with_the_one_window_numbers(engine, scenes):
    """``integrate`` maps every window's summed GCC in one call and dispatches their
    bootstraps together (:meth:`weighted_peaks_batch`): estimates, regions and maps
    equal one :func:`estimate_window` per window with the same draws, in order (the loop
    it replaces), with windows of unequal frame counts (frames left out, one empty)."""
    n_win = 7
    x = scenes[0][N_COVER : N_COVER + n_win].reshape(-1, MICS.shape[0], N)
    ev = E.evidence_from_frames(x, MICS, FS, grid=GRID, engine=engine)
    det = np.random.default_rng(2).random(x.shape[0]) < 0.8
    det[F : 2 * F] = False  # a window with nothing to accumulate
    ev = ev._replace(detected=det)
    wins = E.integrate(ev, window_s=F * N / FS, bootstrap=20, seed=7, return_map=True)
    rng = np.random.default_rng(7)
    n_max = max(w.n_frames for w in wins)
    for w in wins:
        used = w.frames[det[w.frames]]
        if used.size == 0:
            assert w.estimate is None and w.region is None and w.map is None
            continue
        est, reg, amap = E.estimate_window(engine, ev.gccs[used], bootstrap=20, rng=rng,
                                           n_max=n_max)  # fmt: skip
        np.testing.assert_array_equal(w.estimate, est)
        np.testing.assert_array_equal(w.region.covariance, reg.covariance)
        np.testing.assert_array_equal(w.map, amap)


def test_window_with_nothing_detected_has_no_estimate(engine):
    x = np.zeros((6, MICS.shape[0], N), np.float32)
    ev = E.evidence_from_frames(x, MICS, FS, grid=GRID, engine=engine)
    (w,) = E.integrate(ev, window_s=1.0)
    assert w.estimate is None and w.region is None and not w.detected and w.n_detected == 0


def test_frame_evidence_frames_a_recording_and_counts_gaps(engine, scenes):
    x = scenes[0][N_COVER + 1, :6]
    signals = x.transpose(1, 0, 2).reshape(MICS.shape[0], -1)
    ev = E.frame_evidence(signals, MICS, FS, grid=GRID, frame=N, engine=engine)
    assert ev.gccs.shape[0] == 6
    np.testing.assert_allclose(ev.times, np.arange(6) * N / FS)
    gap = E.frame_evidence(signals, MICS, FS, grid=GRID, frame=N, engine=engine, gaps=[(700, 5)])
    assert gap.valid.tolist() == [True, False, True, True, True, True]
    assert gap.status[1] == 3
    np.testing.assert_allclose(gap.times[2:], np.arange(2, 6) * N / FS + 5 / FS)
    # the frames are cut as a view, a batch copied at a time: the numbers of the copied
    # frames, on any number of threads (workers reaches the pass)
    kw = dict(grid=GRID, engine=engine, batch=4)
    ref = E.evidence_from_frames(pipeline.frame_signal(signals, N, N), MICS, FS, **kw)
    one = E.frame_evidence(signals, MICS, FS, frame=N, workers=1, **kw)
    for name in ("estimates", "scores", "gccs"):
        np.testing.assert_array_equal(getattr(one, name), getattr(ref, name), err_msg=name)
    with pytest.raises(ValueError, match="workers must be a positive number of threads"):
        E.frame_evidence(signals, MICS, FS, frame=N, workers=0, **kw)


def test_batches_on_threads_give_the_same_evidence(engine, scenes):
    """``workers``: batches run on threads; every array equals the one-thread pass (5
    batches of 4 frames, the last one padded), bit for bit."""
    x = scenes[0][N_COVER + 2 : N_COVER + 5].reshape(-1, *scenes[0].shape[2:])[:18]
    one = E.evidence_from_frames(x, MICS, FS, grid=GRID, engine=engine, batch=4, workers=1)
    two = E.evidence_from_frames(x, MICS, FS, grid=GRID, engine=engine, batch=4, workers=2)
    for name in ("estimates", "power", "valid", "status", "scores", "detected", "gccs"):
        np.testing.assert_array_equal(getattr(two, name), getattr(one, name), err_msg=name)
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match="workers must be a positive number of threads"):
            E.evidence_from_frames(x, MICS, FS, grid=GRID, engine=engine, workers=bad)


def test_fine_map_is_the_catmull_rom_read_of_the_gcc(engine):
    """:meth:`fine_map` against a plain numpy transcription: each pair's GCC read at the
    point's lag by Catmull-Rom cubic interpolation (taps clipped to the window), summed
    over the pairs; lags outside the window (clipped taps) included."""
    from vinejax.rescue.engine import padded_size
    from vinejax.srp.core import tdoa

    rng = np.random.default_rng(3)
    gsum = rng.standard_normal((engine.num_pairs, engine.lags.size)).astype(np.float32)
    pts = rng.uniform(-2.5, 2.5, (40, 2)).astype(np.float32)  # some beyond the grid
    mics = 1.4 * MICS  # a larger array than the window's: some lags beyond it
    got = np.asarray(jax.jit(engine.fine_map)(gsum, pts, jnp.asarray(mics)))
    t = tdoa(mics.astype(np.float64), pts.astype(np.float64), "near", engine.config.c,
             engine.pairs)  # fmt: skip
    pos = t * FS * engine.config.interp - engine.lags[0]
    want = np.zeros(len(pts))
    n_lag = engine.lags.size
    for k in range(len(pts)):
        for p in range(engine.num_pairs):
            i, f = int(np.floor(pos[k, p])), pos[k, p] - np.floor(pos[k, p])
            v = [gsum[p, min(max(i + d, 0), n_lag - 1)] for d in (-1, 0, 1, 2)]
            w = [-f + 2 * f**2 - f**3, 2 - 5 * f**2 + 3 * f**3, f + 4 * f**2 - 3 * f**3,
                 f**3 - f**2]  # fmt: skip
            want[k] += 0.5 * np.dot(w, v)
    assert np.any(pos < 0) or np.any(pos > n_lag - 1)  # clipped taps are exercised
    np.testing.assert_allclose(got, want, rtol=2e-5, atol=2e-4)
    sizes = [padded_size(n) for n in (1, 2, 3, 5, 7, 9, 13, 25, 43, 48, 49, 65)]
    assert sizes == [1, 2, 3, 6, 8, 12, 16, 32, 48, 48, 64, 96]


def test_regions_far_field_interval_and_cone():
    mics3 = np.concatenate([MICS, np.zeros((MICS.shape[0], 1), np.float32)], 1)
    mics3[0, 2] = 0.2  # not planar
    sph = grids.sphere_grid(400)
    eng = make_engine(mics3, sph, FS, frame=N, field="far")
    u = np.array([0.6, 0.0, 0.8], np.float32)
    x = simulate.simulate_frames(jax.random.PRNGKey(0), mics3, u, FS, 6, N, field="far")
    ev = E.evidence_from_frames(np.asarray(x), mics3, FS, grid=sph, engine=eng)
    (w,) = E.integrate(ev, window_s=1.0, bootstrap=20)
    assert w.region.kind == "cone" and w.region.contains(w.estimate)
    assert math.degrees(math.acos(np.clip(w.estimate @ u, -1, 1))) < 5
    assert w.region.to_dict()["half_angle_deg"] > 0
    with pytest.raises(ValueError, match="region='interval' does not fit a far-field 3-D"):
        E.integrate(ev, window_s=1.0, region="interval")
    reg = E.Region("interval", 0.9, np.array([1.0, 0.0]), np.eye(1), -0.1, 0.1, 0.1)
    assert reg.contains([math.cos(0.09), math.sin(0.09)])
    assert not reg.contains([math.cos(0.11), math.sin(0.11)])
    wrap = E.Region("interval", 0.9, np.array([-1.0, 0.0]), np.eye(1), 3.0, 3.3, 0.15)
    assert wrap.contains([math.cos(-3.1), math.sin(-3.1)])  # across +-pi


def test_chi2_quantiles():
    assert E.chi2_quantile(0.9, 1) == pytest.approx(1.6448536**2, rel=1e-6)
    assert E.chi2_quantile(0.9, 2) == pytest.approx(4.6051702, rel=1e-6)
    assert E.chi2_quantile(0.9, 3) == pytest.approx(6.2513886, rel=1e-6)


def test_bad_input_is_named(engine, scenes):
    x = scenes[0][N_COVER + 1, :4]
    ev = E.evidence_from_frames(x, MICS, FS, grid=GRID, engine=engine)
    with pytest.raises(ValueError, match="window_s=0.01 is shorter than one frame"):
        E.integrate(ev, window_s=0.01)
    with pytest.raises(ValueError, match="window_s must be a positive"):
        E.integrate(ev, window_s=-1)
    with pytest.raises(ValueError, match="hop_s must be a positive"):
        E.integrate(ev, window_s=1.0, hop_s=0)
    with pytest.raises(ValueError, match="level must be a coverage"):
        E.integrate(ev, window_s=1.0, level=1.5)
    with pytest.raises(ValueError, match="bootstrap must be an integer"):
        E.integrate(ev, window_s=1.0, bootstrap=-1)
    with pytest.raises(ValueError, match="mic_sigma must be a length"):
        E.integrate(ev, window_s=1.0, mic_sigma=-0.1)
    with pytest.raises(ValueError, match="mic_model must be one of"):
        E.integrate(ev, window_s=1.0, mic_model="exact")
    with pytest.raises(ValueError, match="inflation must be > 0"):
        E.integrate(ev, window_s=1.0, inflation=0.0)
    with pytest.raises(ValueError, match="batching must be 'vmap' or 'scan'"):
        make_engine(MICS, GRID, FS, frame=N, batching="loop")
    with pytest.raises(ValueError, match="region must be one of"):
        E.integrate(ev, window_s=1.0, region="box")
    with pytest.raises(ValueError, match="region='interval' does not fit a near-field"):
        E.integrate(ev, window_s=1.0, region="interval")
    with pytest.raises(ValueError, match="evidence must be a FrameEvidence"):
        E.integrate(x, window_s=1.0)
    with pytest.raises(ValueError, match="frames have 3 channels"):
        E.evidence_from_frames(x[:, :3], MICS, FS, grid=GRID, engine=engine)
    with pytest.raises(ValueError, match="signals must have shape"):
        E.frame_evidence(x, MICS, FS, grid=GRID, frame=N, engine=engine)
    with pytest.raises(ValueError, match="fewer than one frame"):
        E.frame_evidence(x[0][:, :100], MICS, FS, grid=GRID, frame=N, engine=engine)
    with pytest.raises(ValueError, match="method must be 'fast'"):
        make_engine(MICS, GRID, FS, frame=N, method="exact")
    with pytest.raises(ValueError, match="frame 16 is too short"):
        make_engine(MICS, GRID, FS, frame=16)
    with pytest.raises(ValueError, match="detector must be a Detector"):
        E.evidence_from_frames(x, MICS, FS, grid=GRID, engine=engine, detector=0.5)
