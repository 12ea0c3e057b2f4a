"""Coarse-to-fine search (vinejax.srp.hierarchical) against the exhaustive fine-grid search."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from vinejax import grids, peaks, srp
from vinejax.srp import hierarchical as H

FS = 44100.0
N = 1024
C = srp.SPEED_OF_SOUND


def synth(rng, mics, sources, snr_db, *, field="near", n=N, fs=FS):
    """Frames ``(L, M, n)``: white noise from each source (circular fractional delays,
    1/r spreading for near field) plus spatially white noise at ``snr_db``."""
    mics = np.asarray(mics, np.float64)
    sources = np.asarray(sources, np.float64)
    f = np.fft.rfftfreq(n, 1 / fs)
    out = []
    for p in sources:
        s = np.fft.rfft(rng.standard_normal(n))
        if field == "near":
            r = np.linalg.norm(mics - p, axis=1)
            tau, gain = r / C, np.mean(r) / r
        else:
            tau, gain = -(mics @ p) / C, np.ones(len(mics))
        x = np.fft.irfft(gain[:, None] * s * np.exp(-2j * np.pi * f * tau[:, None]), n=n)
        noise = rng.standard_normal(x.shape) * np.sqrt(np.mean(x**2) * 10 ** (-snr_db / 10))
        out.append(x + noise)
    return np.asarray(out, np.float32)


def cell_distance(i, j, counts):
    a = np.array(np.unravel_index(np.asarray(i), counts)).T
    b = np.array(np.unravel_index(np.asarray(j), counts)).T
    return np.max(np.abs(a - b), axis=-1)


@pytest.fixture(scope="module")
def mics3():
    rng = np.random.default_rng(1)
    return rng.uniform(-0.3, 0.3, (5, 3)).astype(np.float32)


@pytest.fixture(scope="module")
def case3(mics3):
    """A 0.8 m cube at 4 cm (20^3 cells), its exhaustive and coarse-to-fine localizers."""
    spec = (0.8, 0.04, (0.0, 0.0, 0.0))
    grid = grids.near_grid_3d(*spec)
    exhaustive = srp.make_localizer(mics3, grid, FS, frame_len=N)
    # two levels keep the compile short; the 2D tests run three (final_keep, mid range step)
    fast = H.make_hierarchical_localizer(mics3, spec, FS, frame_len=N, levels=(3, 1))
    return spec, grid, exhaustive, fast


@pytest.fixture(scope="module")
def frames3(mics3):
    rng = np.random.default_rng(2)
    src = rng.uniform(-0.38, 0.38, (100, 3))
    return src, synth(rng, mics3, src, 20.0)


def test_3d_agrees_with_exhaustive(case3, frames3):
    spec, grid, exhaustive, fast = case3
    src, fr = frames3
    e, h = exhaustive(fr), fast(fr)
    d = cell_distance(e.index, h.index, (20, 20, 20))
    assert np.mean(d <= 1) >= 0.99
    same = np.asarray(e.index) == np.asarray(h.index)
    assert np.mean(same) >= 0.95
    # same cell -> same power; same refined estimate away from the box faces (there the
    # exhaustive fit uses in-box neighbours, ours the map one cell outside the box)
    np.testing.assert_allclose(np.asarray(h.power)[same], np.asarray(e.power)[same], rtol=1e-4)
    cell = np.array(np.unravel_index(np.asarray(e.index), (20, 20, 20))).T
    inner = same & np.all((cell > 0) & (cell < 19), axis=1)
    assert inner.sum() >= 50
    np.testing.assert_allclose(
        np.asarray(h.estimate)[inner], np.asarray(e.estimate)[inner], atol=1e-4
    )
    assert np.max(np.abs(np.asarray(h.estimate) - np.asarray(e.estimate))[same]) <= 0.04
    # the estimate is a real localization, not just agreement
    assert np.median(np.linalg.norm(np.asarray(h.estimate) - src, axis=1)) < 0.04
    assert fast.candidates < grid.shape[0] / 2


@pytest.fixture(scope="module")
def case2():
    """A 1.5 m square at 3 cm (50^2 cells), 4 mics: 40 frames and their exhaustive search."""
    rng = np.random.default_rng(3)
    mics = rng.uniform(-0.4, 0.4, (4, 2)).astype(np.float32)
    grid = grids.near_grid_2d(1.5, 0.03, (0.1, -0.1))
    src = rng.uniform(-0.6, 0.6, (40, 2)) + np.array([0.1, -0.1])
    fr = synth(rng, mics, src, 20.0)
    return mics, grid, srp.make_localizer(mics, grid, FS, frame_len=N)(fr), fr


def test_2d_grid_array_is_detected_and_agrees(case2):
    """Batch axes (2, 20), invalid frames flagged, agreement with the exhaustive argmax."""
    mics, grid, e, fr = case2
    hl = H.make_hierarchical_localizer(mics, grid, FS, frame_len=N, levels=(6, 2, 1))
    assert hl.lattice is not None and hl.lattice.counts == (50, 50)
    assert H.default_levels((50, 50)) == (1,)  # small enough for one level by default
    assert hl.candidates < 2500 / 2
    bad = np.array(fr).reshape(2, 20, *fr.shape[1:])
    bad[0, 1, 2, 5] = np.nan
    bad[1, 2] = 0.0
    h = hl(bad)
    assert h.estimate.shape == (2, 20, 2) and h.index.shape == (2, 20)
    assert not bool(h.valid[0, 1]) and int(h.status[0, 1]) == 1
    assert not bool(h.valid[1, 2]) and int(h.status[1, 2]) == 2
    np.testing.assert_array_equal(np.asarray(h.estimate[0, 1]), 0.0)
    assert float(h.power[1, 2]) == 0.0 and np.all(np.isfinite(np.asarray(h.estimate)))
    ok = np.asarray(h.valid).reshape(-1)
    assert ok.sum() == 38
    d = cell_distance(np.asarray(e.index)[ok], np.asarray(h.index).reshape(-1)[ok], (50, 50))
    assert np.mean(d <= 1) >= 0.97


def test_single_level_is_exhaustive(case2):
    mics, grid, e, fr = case2
    h = H.make_hierarchical_localizer(mics, grid, FS, frame_len=N, levels=(1,))(fr)
    np.testing.assert_array_equal(np.asarray(h.index), np.asarray(e.index))
    np.testing.assert_allclose(np.asarray(h.power), np.asarray(e.power), rtol=1e-5)
    # same sub-grid refinement off the box faces (on a face the exhaustive fit uses in-box
    # neighbours only and may leave the box; ours reads the map one cell outside and clips)
    cell = np.array(np.unravel_index(np.asarray(e.index), (50, 50))).T
    inner = np.all((cell > 0) & (cell < 49), axis=1)
    assert inner.sum() >= 30
    np.testing.assert_allclose(
        np.asarray(h.estimate)[inner], np.asarray(e.estimate)[inner], atol=1e-5
    )


def test_exact_method_and_max_filter_options(case2):
    """method='exact' and the ODAS max filter still find the exhaustive peak (the exact
    steering map and the interpolated GCC map peak in the same cell but for ties)."""
    mics, grid, e, fr = case2
    ie = np.asarray(e.index)
    hl = H.make_hierarchical_localizer(mics, grid, FS, frame_len=N, method="exact", levels=(4, 1))
    assert np.mean(cell_distance(ie, hl(fr).index, (50, 50)) <= 1) >= 0.9
    mf = H.make_hierarchical_localizer(
        mics, grid, FS, frame_len=N, levels=(4, 1), max_filter=2, alias_factor=1.0
    )
    assert np.mean(cell_distance(ie, mf(fr).index, (50, 50)) <= 1) >= 0.9


def test_range_cells_cover_the_range_line():
    """Every cell within half a cell of a beam's range line is evaluated, within reach."""
    rng = np.random.default_rng(7)
    centers = rng.integers(20, 80, (5, 3)).astype(np.int32)
    toward = rng.uniform(40, 60, 3).astype(np.float32)
    half = 6
    cells = np.asarray(H.range_cells(jnp.asarray(centers), jnp.asarray(toward), half))
    assert cells.shape == (5, (2 * half + 1) * 9, 3)
    for k in range(5):
        u = centers[k] - toward
        u = u / np.linalg.norm(u)
        lo = np.maximum(centers[k] - half - 2, 0)
        box = np.stack(
            np.meshgrid(*[np.arange(lo[d], centers[k][d] + half + 3) for d in range(3)]), -1
        ).reshape(-1, 3)
        rel = box - centers[k]
        t = rel @ u
        across = np.linalg.norm(rel - t[:, None] * u, axis=1)
        # within reach: the line is cut by +-half lattice planes along its dominant axis
        want = box[(across <= 0.5) & (np.abs(t) * np.max(np.abs(u)) <= half - 1)]
        assert len(want) >= half
        got = {tuple(c) for c in cells[k]}
        assert all(tuple(c) in got for c in want)
        # and nothing far from the line
        rel_got = cells[k] - centers[k]
        t_got = rel_got @ u
        assert np.max(np.linalg.norm(rel_got - t_got[:, None] * u, axis=1)) <= 2.5
    # coarser levels: planes every `step` cells along the dominant axis
    cells2 = np.asarray(H.range_cells(jnp.asarray(centers), jnp.asarray(toward), half, 2))
    dom = np.argmax(np.abs(centers - toward), axis=1)
    steps = np.take_along_axis(cells2 - centers[:, None], dom[:, None, None], axis=2)
    np.testing.assert_array_equal(np.unique(steps), 2 * np.arange(-half, half + 1))


def test_far_field_sphere_agrees():
    rng = np.random.default_rng(4)
    mics = rng.uniform(-0.4, 0.4, (5, 3)).astype(np.float32)
    grid = grids.sphere_grid(3000)
    ex = srp.make_localizer(mics, grid, FS, frame_len=N, field="far")
    hl = H.make_hierarchical_localizer(mics, grid, FS, frame_len=N, field="far")
    assert hl.levels[-1] == 3000 and len(hl.levels) >= 2
    u = rng.standard_normal((40, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    fr = synth(rng, mics, u, 20.0, field="far")
    e, h = ex(fr), hl(fr)
    nb = np.asarray(peaks.refine_table(grid, directions=True).neighbors)
    ok = [hi in nb[ei] for ei, hi in zip(np.asarray(e.index), np.asarray(h.index), strict=True)]
    assert np.mean(ok) >= 0.975
    np.testing.assert_allclose(np.linalg.norm(np.asarray(h.estimate), axis=1), 1.0, atol=1e-5)


def test_lattice_helpers():
    g = grids.near_grid_3d((0.5, 0.3, 0.2), 0.05, (1.0, 0.0, -0.5))
    lat = H.detect_lattice(g)
    assert lat == H.lattice((0.5, 0.3, 0.2), 0.05, (1.0, 0.0, -0.5), 3)
    np.testing.assert_allclose(lat.points(), g, atol=1e-6)
    assert H.detect_lattice(g[::-1]) is None
    assert H.detect_lattice(grids.sphere_grid(100)) is None
    assert H.default_levels((150, 150, 150)) == (11, 4, 1)
    assert H.default_levels((4, 4)) == (1,)


def test_level_band_rule():
    b = H.level_band(0.1, "near", band=None, fs=FS, aperture=1.0, alias_factor=1.0)
    assert b == (0.0, pytest.approx(C / 0.4))
    b = H.level_band(0.05, "far", band=(100.0, 8000.0), fs=FS, aperture=2.0, alias_factor=2.0)
    assert b == (100.0, pytest.approx(2 * C / (2 * 0.05 * 2.0)))
    with pytest.raises(ValueError, match="alias_factor"):
        H.level_band(0.5, "near", band=(500.0, 4000.0), fs=FS, aperture=1.0, alias_factor=1.0)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(levels=(4, 2)), "end with 1"),
        (dict(levels=(2, 4, 1)), "strictly decreasing"),
        (dict(levels=(4.5, 1)), "integers"),
        (dict(keep=0), "keep"),
        (dict(return_map=True), "return_map"),
        (dict(margin=-1.0), "margin"),
        (dict(field="far"), "field='near'"),
        (dict(band=(3000.0, 8000.0)), "fmin"),
        (dict(band="wide"), "band"),
        (dict(max_filter=-2), "max_filter"),
        (dict(range_search=-1), "range_search"),
        (dict(final_keep=0), "final_keep"),
        (dict(climb=0), "climb"),
        (dict(climb_radius=0), "climb_radius"),
        (dict(alias_factor=float("nan")), "alias_factor"),
        (dict(frame_len=2), "frame_len"),
    ],
)
def test_bad_arguments(mics3, kwargs, match):
    kw = dict(frame_len=N)
    kw.update(kwargs)
    with pytest.raises(ValueError, match=match):
        H.make_hierarchical_localizer(mics3, (0.8, 0.04, None), FS, **kw)


def test_bad_grid_and_frames(mics3, case3):
    with pytest.raises(ValueError, match="mics"):
        H.make_hierarchical_localizer(np.zeros((1, 3)), (0.8, 0.04, None), FS)
    with pytest.raises(ValueError, match="resolution"):
        H.make_hierarchical_localizer(mics3, (0.8, -0.04, None), FS)
    with pytest.raises(ValueError, match="unit vectors"):
        H.make_hierarchical_localizer(mics3, np.ones((50, 3)), FS, field="far")
    with pytest.raises(ValueError, match="levels"):
        H.make_hierarchical_localizer(
            mics3, grids.sphere_grid(500), FS, field="far", levels=(50, 400)
        )
    fast = case3[3]
    with pytest.raises(ValueError, match="channels"):
        fast(np.zeros((4, N), np.float32))
    with pytest.raises(ValueError, match="frame_len"):
        fast(np.zeros((5, N // 2), np.float32))
