"""Streaming localizer: ring buffer/hop semantics, gap handling, tracking, and the
end-to-end emulator -> serial reader -> live localizer path over a pty."""

from __future__ import annotations

import sys
import time

import numpy as np
import pytest

FS = 44100
SRC = np.array([0.35, 0.35])


@pytest.fixture(scope="module")
def scene():
    import jax

    from vinejax.simulate import simulate_signals

    az = np.deg2rad(72.0 * np.arange(5))  # the paper's circle, r = 0.33 m
    mics = 0.33 * np.stack([np.cos(az), np.sin(az)], axis=1)
    x = np.asarray(
        simulate_signals(jax.random.PRNGKey(0), mics, SRC, FS, 8 * 2048, snr_db=13.0, noise="white")
    )
    return mics, (x / np.abs(x).max() * 0.5).astype(np.float32)


@pytest.fixture(scope="module")
def stream(scene):
    from vinejax.stream import StreamingLocalizer

    mics, _ = scene
    s = StreamingLocalizer(mics, FS, hop=1024, return_map=True)
    s.warmup()
    return s


def test_frames_hop_and_match_offline(scene, stream):
    from vinejax.srp import localize_frames

    mics, x = scene
    stream.reset()
    out = []
    rng = np.random.default_rng(0)
    pos = 0
    while pos < x.shape[1]:  # arbitrary block sizes
        n = int(rng.integers(1, 3000))
        out += stream.push(x[:, pos : pos + n], 10_000 + pos, arrival=time.monotonic())
        pos += n
    starts = [o.start_index for o in out]
    assert starts == [10_000 + 1024 * k for k in range(len(starts))]
    assert len(out) == (x.shape[1] - 2048) // 1024 + 1
    frames = np.stack([x[:, s - 10_000 : s - 10_000 + 2048] for s in starts])
    ref = localize_frames(frames, mics, stream.grid, FS, field="near", method="fast")
    np.testing.assert_allclose(np.stack([o.estimate for o in out]), ref.estimate, atol=1e-4)
    for o in out:
        assert o.valid and np.linalg.norm(o.estimate - SRC) < 0.1
        assert o.latency_s >= o.compute_s > 0


def test_gap_breaks_frames(scene, stream):
    _, x = scene
    stream.reset()
    a = stream.push(x[:, :1500], 0)
    b = stream.push(x[:, 1500:4000], 1600)  # 100 samples lost: ring restarts at 1600
    assert a == [] and [o.start_index for o in b] == [1600]
    assert np.isnan(b[0].latency_s)


def test_tracker_confirms_the_source_and_invalid_frames_never_update_it(scene, stream):
    mics, x = scene
    stream.reset()
    stream.tracker.reset()
    out = stream.push(x, 0)
    assert [o.track_id for o in out[:2]] == [-1, -1]  # tentative until birth_n = 3 hits
    tid = out[2].track_id
    assert tid > 0 and all(o.track_id == tid for o in out[2:])
    for o in out[2:]:
        assert len(o.tracks) == 1 and o.tracks[0].id == tid and not o.outlier
        assert np.linalg.norm(o.smoothed - SRC) < 0.1  # like the raw estimates
        np.testing.assert_array_equal(o.smoothed, o.tracks[0].position)
    np.testing.assert_array_equal(out[0].smoothed, out[0].estimate)  # no track yet
    # silent then NaN samples: invalid frames; the track only coasts (same hits, no id)
    t_next = x.shape[1]
    silent = stream.push(np.zeros((len(mics), 4096), np.float32), t_next)
    bad = stream.push(np.full((len(mics), 2048), np.nan, np.float32), t_next + 4096)
    late = [o for o in silent + bad if o.start_index >= t_next]  # no source sample
    assert len(late) >= 4
    hits = [o for o in out + silent if o.start_index < t_next][-1].tracks[0].hits
    for o in late:
        assert not o.valid and o.track_id == -1 and not o.outlier
        assert o.tracks[0].hits == hits and o.tracks[0].id == tid
    assert stream.tracker.tracks()[0].hits == hits


def test_detector_keeps_noise_out_of_the_tracks(scene, stream):
    from vinejax.rescue.detect import Detector, activity_score
    from vinejax.stream import StreamingLocalizer

    mics, x = scene
    noise = 0.05 * np.random.default_rng(1).standard_normal((len(mics), 6 * 2048))
    sig = np.concatenate([noise.astype(np.float32), x], axis=1)
    det = Detector(0.5, 0.01, "peak", "a threshold between these noise and source frames", 0)
    stream.reset()
    stream.tracker.reset()
    stream.detector, undetected = det, stream.undetected  # the fixture keeps maps
    try:
        out = stream.push(sig, 0)
    finally:
        stream.detector = None
    p = len(mics) * (len(mics) - 1) // 2
    for o in out:
        assert o.score == pytest.approx(float(activity_score(o.map[None], p, "peak")[0]))
    quiet = [o for o in out if o.start_index + 2048 <= noise.shape[1]]
    loud = [o for o in out if o.start_index >= noise.shape[1]]
    assert len(quiet) == 11 and len(loud) == 15
    assert all(o.valid and not o.detected and o.track_id == -1 for o in quiet)
    assert all(o.tracks == () for o in quiet) and stream.undetected - undetected >= 11
    assert all(o.detected for o in loud) and loud[-1].track_id > 0
    assert loud[-1].tracks[0].hits == sum(o.detected for o in out)  # only detected frames
    with pytest.raises(ValueError, match="detector must be"):
        StreamingLocalizer(mics, FS, detector=0.5)


def test_tracker_beats_the_former_smoothing_on_a_moving_source():
    """The measurement behind dropping exponential smoothing: a source moving at 1 m/s around
    the array at 2 m (free field, white noise, far-field localizer); the tracked estimate of
    the stream against the former smoother (with and without its jump gate)."""
    import jax

    from vinejax.grids import azimuth_of
    from vinejax.metrics import azimuth_error
    from vinejax.simulate import simulate_frames
    from vinejax.stream import StreamingLocalizer

    az = np.deg2rad(72.0 * np.arange(5))
    mics = 0.33 * np.stack([np.cos(az), np.sin(az)], axis=1)
    n = 200  # 9.3 s
    t = np.arange(n) * 2048 / FS
    src = 2.0 * np.stack([np.cos(0.5 * t), np.sin(0.5 * t)], 1)
    keys = jax.random.split(jax.random.PRNGKey(7), n)
    one = lambda k, s: simulate_frames(k, mics, s, FS, 1, 2048, snr_db=-10.0, noise="white")[0]  # noqa: E731
    sim = jax.vmap(one)
    frames = np.asarray(jax.jit(sim)(keys, src))
    x = np.concatenate(list(frames), axis=1)  # hop = frame: the stream sees these frames
    stream = StreamingLocalizer(mics, FS, field="far")
    out = stream.push(x, 0)
    assert len(out) == n and all(o.valid for o in out)

    def err(est):
        return np.degrees(azimuth_error(azimuth_of(np.array(est)), 0.5 * t)).mean()

    raw = err([o.estimate for o in out])
    tracked = err([o.smoothed for o in out])
    assert raw > 5.0 and tracked < 0.3 * raw  # outliers in the frames, none in the track
    with pytest.warns(DeprecationWarning, match="smoothing"):
        old = StreamingLocalizer(mics, FS, field="far", smoothing=0.5, tracker=False)
    for a in (0.3, 0.5, 0.8):
        for gate in (None, np.radians(20.0)):
            old.smoothing, old.gate, old._track = a, gate, None  # reuse the compiled one
            smoothed = []
            for o in out:
                old._update_track(o.estimate)
                smoothed.append(old._track.copy())
            assert tracked < err(smoothed), (a, gate)


def test_former_smoothing_still_works_and_bad_input(scene):
    from vinejax.rescue.track import Tracker
    from vinejax.stream import StreamingLocalizer

    mics, x = scene
    with pytest.warns(DeprecationWarning, match="smoothing"):
        s = StreamingLocalizer(mics, FS, smoothing=0.5, gate=0.3, max_outliers=1)
    assert s.tracker is None
    track = [np.array([0.0, 0.0])]
    s._track = track[0].copy()
    assert not s._update_track(np.array([0.2, 0.0]))
    np.testing.assert_allclose(s._track, [0.1, 0.0])
    assert s._update_track(np.array([2.0, 0.0]))  # jump > gate: outlier
    np.testing.assert_allclose(s._track, [0.1, 0.0])
    assert not s._update_track(np.array([2.0, 0.0]))  # persists: re-initialize
    np.testing.assert_allclose(s._track, [2.0, 0.0])
    with pytest.raises(ValueError, match="smoothing"):
        StreamingLocalizer(mics, FS, smoothing=1.0)
    with pytest.raises(ValueError, match="samples must be"):
        s.push(np.zeros((3, 10)), 0)
    for kw, match in [
        (dict(tracker="kalman"), "tracker must be"),
        (dict(tracker=Tracker("far")), "field"),
        (dict(tracker=Tracker("near"), gate=0.3), "max_distance"),
        (dict(tracker=Tracker("near"), smoothing=0.5), "not both"),
        (dict(gate=-1.0), "gate"),
    ]:
        with pytest.raises(ValueError, match=match):
            StreamingLocalizer(mics, FS, **kw)
    s = StreamingLocalizer(mics, FS, gate=0.3)  # gate: the tracker's hard max_distance
    assert s.tracker.max_distance == 0.3


def test_live_loop_survives_a_device_restart_and_nan_samples(scene, stream):
    """Device time going backwards (the Teensy restarted: sample index back to 0) and NaN
    samples never raise out of push(): the ring and the tracker start afresh (the tracker
    refuses times going back), NaN frames are invalid and never reach the tracker."""
    mics, x = scene
    stream.reset()
    stream.tracker.reset()
    a = stream.push(x, 50_000)
    tid = a[-1].track_id
    assert tid > 0
    bad = x.copy()
    bad[2, 100:200] = np.nan
    b = stream.push(bad[:, :4096], 0)  # index back to 0, and a NaN burst in one channel
    assert [o.start_index for o in b] == [0, 1024, 2048]
    assert [o.valid for o in b] == [False, True, True]  # the frame holding NaN samples
    assert all(o.track_id == -1 for o in b) and stream.tracker.t == b[-1].time_s  # tentative
    c = stream.push(x[:, 4096:], 4096)
    assert all(o.valid for o in c) and c[-1].track_id > tid  # a new track after the restart


@pytest.mark.skipif(sys.platform == "win32", reason="pty")
def test_emulator_to_live_localizer_finds_source(scene, stream):
    from vinejax.hw.emulator import ArraySource, DeviceEmulator
    from vinejax.hw.protocol import Packet
    from vinejax.hw.serial_reader import SerialReader

    mics, x = scene
    stream.reset()
    est = []
    emu = DeviceEmulator(ArraySource(x), realtime=False, max_blocks=8 * 16)
    with emu, SerialReader(emu.url) as reader:
        t_end = time.monotonic() + 10
        while time.monotonic() < t_end and len(est) < 8:
            it = reader.get(0.05)
            if isinstance(it, Packet):
                est += stream.push_packet(it)
    assert len(est) >= 8
    err = [np.linalg.norm(e.estimate - SRC) for e in est if e.valid]
    assert len(err) == len(est) and np.median(err) < 0.1
    assert all(e.latency_s < 1.0 for e in est)


def test_a_level_rise_detects_live_as_in_the_offline_pass(scene, stream):
    """A detector with a level-rise term: the stream applies the rule of
    ``rescue.detect.detect`` frame by frame (causal floor, invalid frames holding their
    place), so live detections equal the offline evidence pass's on the same frames.
    The score's threshold is out of reach here: every detection is the rise's."""
    from vinejax.rescue.detect import Detector, detect
    from vinejax.rescue.engine import make_engine

    mics, _ = scene
    rng = np.random.default_rng(3)
    m = len(mics)
    parts = [0.01 * rng.standard_normal((m, 6 * 2048)), 0.04 * rng.standard_normal((m, 3 * 2048))]
    parts += [0.01 * rng.standard_normal((m, 5 * 2048)), np.zeros((m, 3 * 2048))]
    parts += [0.04 * rng.standard_normal((m, 2 * 2048)), 0.01 * rng.standard_normal((m, 4 * 2048))]
    sig = np.concatenate(parts, axis=1).astype(np.float32)
    det = Detector(1.0, 0.01, "peak", "test: the rise alone", 0, rise_db=6.0, floor_frames=8)
    stream.reset()
    stream.detector = det
    try:
        out = stream.push(sig, 0)
    finally:
        stream.detector = None
    frames = np.stack([sig[:, o.start_index : o.start_index + 2048] for o in out])
    ev = make_engine(mics, stream.grid, FS, frame=2048).run(frames, with_map=False)
    want = detect(ev["score"], det, ev["level"])
    got = np.array([o.detected for o in out])
    np.testing.assert_array_equal(got, want)
    assert np.array_equal(ev["valid"], [o.valid for o in out]) and not ev["valid"].all()
    assert 8 <= got.sum() < len(got) - 10  # the two loud stretches, not the quiet ones
    assert not any(o.detected and not o.valid for o in out)


def test_a_detector_weighs_weak_score_detections_down_in_the_tracker(scene):
    """With a detector, the stream's own tracker gets ``score_noise`` = its threshold and
    every fed frame's score: frames detected by the level's rise with a score below the
    threshold count with the sd scaled by threshold / score, exactly as a
    ``Tracker("near", score_noise=threshold)`` fed the same frames (and not as the plain
    tracker); a given Tracker, and no detector, keep the default noise."""
    from vinejax.rescue.detect import Detector
    from vinejax.rescue.track import Tracker
    from vinejax.stream import StreamingLocalizer

    mics, x = scene
    quiet = 0.02 * np.random.default_rng(5).standard_normal((len(mics), 8 * 2048))
    sig = np.concatenate([quiet.astype(np.float32), x], axis=1)
    det = Detector(1.0, 0.01, "peak", "test: the rise, scores below 1", 0, rise_db=6.0,
                   floor_frames=40)  # fmt: skip
    stream = StreamingLocalizer(mics, FS, hop=1024, detector=det)
    assert stream.tracker.score_noise == 1.0
    out = stream.push(sig, 0)
    fed = [o for o in out if o.detected]
    assert len(fed) >= 8 and all(0 < o.score < 1.0 for o in fed)  # the rise's detections
    same, plain = Tracker("near", score_noise=1.0), Tracker("near")
    for o in out:
        z = o.estimate[None] if o.detected else None
        sc = [o.score] if o.detected else None
        same.update(o.time_s, z, None, sc)
        plain.update(o.time_s, z, None, sc)
    got, want, other = stream.tracker.tracks(), same.tracks(), plain.tracks()
    assert got and len(got) == len(want)
    for a, b in zip(got, want, strict=True):
        np.testing.assert_allclose(a.covariance, b.covariance, rtol=1e-9)
        assert a.score == b.score == fed[-1].score
    assert not np.allclose(got[0].covariance, other[0].covariance, rtol=1e-3)
    before = [t.hits for t in stream.tracker.tracks()]
    stream._kalman(out[-1].time_s + 1024 / FS, out[-1].estimate, True, 0.0)  # score <= 0: coast
    assert [t.hits for t in stream.tracker.tracks()] == before  # not fed, and no error
    given = StreamingLocalizer(mics, FS, hop=1024, detector=det, tracker=Tracker("near"))
    assert given.tracker.score_noise is None
    assert StreamingLocalizer(mics, FS, hop=1024).tracker.score_noise is None
