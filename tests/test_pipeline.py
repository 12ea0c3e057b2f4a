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
    with pytest.raises(ValueError, match="fewer than one frame"):
        pipeline.frame_signal(x[:, :100], 256, 256)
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
