"""vinejax.localize (framing + SRP + peaks) and the README example."""

import re
from pathlib import Path

import numpy as np
import pytest
from _refsim import anechoic_frames

import vinejax
from vinejax import grids, pipeline

FS = 16000.0


def _circle(m=4, r=0.3):
    a = np.arange(m) * 2 * np.pi / m
    return np.stack([r * np.cos(a), r * np.sin(a)], -1)


def test_frame_signal_shapes_and_hop():
    x = np.arange(2 * 1000).reshape(2, 1000)
    f = pipeline.frame_signal(x, 256, 128)
    assert f.shape == (1 + (1000 - 256) // 128, 2, 256)
    np.testing.assert_array_equal(f[1, 0], x[0, 128:384])
    v = pipeline.frame_view(x, 256, 128)  # the same frames, a view of x
    assert np.shares_memory(v, x) and not np.shares_memory(f, x)
    np.testing.assert_array_equal(v, f)
    with pytest.raises(ValueError, match="fewer than one frame"):
        pipeline.frame_signal(x[:, :100], 256, 256)
    with pytest.raises(ValueError, match="fewer than one frame"):
        pipeline.frame_view(x[:, :100], 256, 256)
    with pytest.raises(ValueError, match="hop must be"):
        pipeline.frame_signal(x, 256, 0)


def test_localize_signal_near_and_far_with_invalid_frames():
    rng = np.random.default_rng(0)
    mics = _circle()
    src = np.array([0.35, 0.25])
    frames = anechoic_frames(rng, mics, src, FS, 6, 512, snr_db=30)
    x = np.concatenate(list(frames), axis=-1)  # (M, 6 * 512)
    x[:, 2 * 512 : 3 * 512] = 0.0  # a silent frame
    x[1, 4 * 512 + 7] = np.inf  # a corrupted sample
    grid = grids.near_grid_2d(1.6, 0.02)
    res = vinejax.localize(x, mics, FS, grid=grid, frame=512, hop=512, batch=4)
    assert res.estimates.shape == (6, 2)
    assert res.valid.tolist() == [True, True, False, True, False, True]
    assert "silent" in res.reasons[2] and "non-finite" in res.reasons[4]
    err = np.linalg.norm(res.estimates[res.valid] - src, axis=1)
    assert np.all(err < 0.05), err
    np.testing.assert_allclose(res.times, np.arange(6) * 512 / FS)
    far = vinejax.localize(x, mics, FS, field="far", frame=512, hop=512)
    az = np.degrees(far.azimuth[far.valid])
    assert np.all(np.abs(az - np.degrees(np.arctan2(0.25, 0.35))) < 8), az


def test_localize_3d_coarse_to_fine_matches_exhaustive():
    rng = np.random.default_rng(2)
    mics = rng.uniform(-0.3, 0.3, (6, 3))
    src = np.array([0.3, -0.15, 0.1])
    x = np.concatenate(list(anechoic_frames(rng, mics, src, FS, 4, 512, snr_db=30)), axis=-1)
    grid = grids.near_grid_3d(0.8, 0.04, mics.mean(0))  # 20^3 cells
    kw = dict(grid=grid, frame=512, hop=512)
    ex = vinejax.localize(x, mics, FS, **kw)
    c2f = vinejax.localize(x, mics, FS, search="coarse-to-fine", **kw)
    assert c2f.estimates.shape == ex.estimates.shape == (4, 3) and c2f.valid.all()
    assert np.all(np.abs(c2f.estimates - ex.estimates).max(axis=1) <= 0.04 + 1e-6)
    assert np.all(np.linalg.norm(c2f.estimates - src, axis=1) < 0.06)
    with pytest.raises(ValueError, match="batching must be"):
        vinejax.srp.make_localizer(mics, grid, FS, batching="threads")


def test_localize_bad_input():
    mics = _circle()
    with pytest.raises(ValueError, match="4 microphones"):
        vinejax.localize(np.zeros((3, 4096)), mics, FS)
    with pytest.raises(ValueError, match=r"signals must have shape \(M, T\)"):
        vinejax.localize(np.zeros(4096), mics, FS)
    with pytest.raises(ValueError, match="fs must be a positive"):
        vinejax.localize(np.ones((4, 4096)), mics, 0.0)


def test_readme_example_runs_as_written():
    text = (Path(__file__).parents[1] / "README.md").read_text()
    block = re.search(r"## The API in a few lines\s+```python\n(.*?)```", text, re.S).group(1)
    namespace: dict = {}
    exec(compile(block, "README.md", "exec"), namespace)
    res = namespace["res"]
    assert res.valid.all()
    src = namespace["source"]
    assert np.median(np.linalg.norm(res.estimates - src, axis=1)) < 0.1
    assert namespace["m"].shape == (4, 3600)


# ------------------------------------------------------- issue 14: streams, workers


def _recording(tmp_path, n_frames=11, frame=256):
    """A 4-mic int16 WAV of a source at (0.35, 0.25) m, and its float32 samples."""
    import wave

    rng = np.random.default_rng(5)
    mics = _circle()
    x = np.concatenate(
        list(anechoic_frames(rng, mics, np.array([0.35, 0.25]), FS, n_frames, frame)), axis=-1
    )
    x[:, 3 * frame + 5 : 3 * frame + 9] = 0.0
    pcm = np.round(x / np.abs(x).max() * 0.9 * 32767).astype("<i2")
    path = tmp_path / "rec.wav"
    with wave.open(str(path), "wb") as w:
        w.setnchannels(4)
        w.setsampwidth(2)
        w.setframerate(int(FS))
        w.writeframes(pcm.T.tobytes())
    return path, mics, pcm.astype(np.float32) / 32768


@pytest.fixture(scope="module")
def loc16():
    """One compiled localizer (batch 3 of 4 x 256) for the tests below."""
    grid = grids.near_grid_2d(1.0, 0.05).astype(np.float32)
    cfg = vinejax.srp.LocalizerConfig()
    return pipeline.compiled_localizer(
        _circle(), grid, FS, cfg, frame_len=256, batching="scan", batch=3
    ), grid


def test_workers_and_streams_give_the_one_worker_results_bitwise(tmp_path, loc16):
    from vinejax.wavio import open_wav

    loc, grid = loc16
    path, mics, x = _recording(tmp_path)
    starts = np.arange(0, x.shape[1] - 256 + 1, 200)  # overlapping frames, last batch padded
    ref = pipeline.run_localizer(loc, x, starts, 256, batch=3, workers=1)
    with open_wav(path) as w:
        assert w.shape == x.shape
        reads = []
        real = w.read_raw

        def spy(a, b):
            reads.append(b - a)
            return real(a, b)

        w.read_raw = spy  # what read_frames reads from the file
        for workers in (1, 2, 3):
            got = pipeline.run_localizer(loc, w, starts, 256, batch=3, workers=workers)
            for a, b in zip(ref, got, strict=True):
                np.testing.assert_array_equal(a, b)
        got = pipeline.run_localizer(loc, w, starts[::-1], 256, batch=3, workers=2)
        for a, b in zip(ref, got, strict=True):  # any order of starts: results in its order
            np.testing.assert_array_equal(a[::-1], b)
    # memory holds one batch of samples per worker, never the recording
    assert max(reads) <= 2 * 200 + 256 < x.shape[1] // 4
    # the traced localizer gives the same frames (the compiled one is not another answer)
    traced = vinejax.srp.make_localizer(mics, grid, FS, frame_len=256, batching="scan")
    frames = np.stack([x[:, s : s + 256] for s in starts[:3]])
    est = traced(frames)
    np.testing.assert_array_equal(np.asarray(est.estimate), ref[0][:3])
    np.testing.assert_array_equal(np.asarray(est.power), ref[1][:3])
    # vinejax.localize of the stream equals the in-memory array, whatever the workers
    with open_wav(path) as w:
        a = vinejax.localize(w, mics, FS, grid=grid, frame=256, hop=256, workers=2)
    b = vinejax.localize(x, mics, FS, grid=grid, frame=256, hop=256, workers=1)
    np.testing.assert_array_equal(a.estimates, b.estimates)
    np.testing.assert_array_equal(a.power, b.power)
    assert a.valid.tolist() == b.valid.tolist() and a.valid.sum() >= 10


def test_run_localizer_bad_input_and_worker_errors(loc16):
    loc, _ = loc16
    x = np.zeros((4, 2000), np.float32)
    with pytest.raises(ValueError, match="starts is empty"):
        pipeline.run_localizer(loc, x, [], 256)
    with pytest.raises(ValueError, match=r"starts must lie in \[0, 1744\]"):
        pipeline.run_localizer(loc, x, [0, 1745], 256)
    with pytest.raises(ValueError, match="workers must be a positive"):
        vinejax.localize(x, _circle(), FS, frame=256, workers=0)
    calls = []

    def broken(frames):
        calls.append(1)
        raise RuntimeError("batch failed")

    with pytest.raises(RuntimeError, match="batch failed"):  # raised here, not lost in a thread
        pipeline.run_localizer(broken, x, np.arange(6) * 256, 256, batch=1, workers=2)
    assert len(calls) <= 3  # the other worker takes no new batch after the error


def test_search_options_are_refused_for_the_exhaustive_search():
    x = np.zeros((4, 1024), np.float32)
    with pytest.raises(ValueError, match="search_options only apply"):
        vinejax.localize(x, _circle(), FS, frame=256, search_options={"levels": 2})


def test_aligned_zeros_are_aligned_zeros_of_any_shape():
    for shape, dtype, align in (
        ((3, 4, 256), np.float32, 4096),
        ((7,), np.int16, 64),
        ((5, 2), np.float64, 128),
    ):
        a = pipeline.aligned_zeros(shape, dtype, align)
        assert a.shape == shape and a.dtype == dtype and a.flags.c_contiguous
        assert a.ctypes.data % align == 0 and not a.any()
        a[...] = 1  # writable, its own memory
        assert a.sum() == a.size


def test_thread_map_keeps_order_runs_the_first_alone_and_raises_the_first_error():
    import threading
    import time

    started, first_done = [], threading.Event()

    def fn(i):
        started.append((i, first_done.is_set()))
        if i == 0:
            time.sleep(0.05)  # the others must wait for it (first_alone)
            first_done.set()
        return i * i

    assert pipeline.thread_map(fn, 9, workers=3) == [i * i for i in range(9)]
    assert all(done for i, done in started if i > 0)
    assert pipeline.thread_map(fn, 0, workers=2) == []
    assert pipeline.thread_map(lambda i: -i, 4, workers=1, first_alone=False) == [0, -1, -2, -3]

    def bad(i):
        if i == 3:
            raise ValueError("frame 3 is bad")
        return i

    with pytest.raises(ValueError, match="frame 3 is bad"):
        pipeline.thread_map(bad, 8, workers=2)
