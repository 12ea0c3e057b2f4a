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
    s = StreamingLocalizer(mics, FS, hop=1024)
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


def test_tracking_smooths_and_gates(scene):
    from vinejax.stream import StreamingLocalizer

    mics, x = scene
    s = StreamingLocalizer(mics, FS, smoothing=0.5, gate=0.3, max_outliers=1)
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
