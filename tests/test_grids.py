"""Candidate grids."""

import numpy as np
import pytest

from vinejax import grids


def test_paper_default_near_grid():
    g = grids.near_grid_2d()
    assert g.shape == (3600, 2) and g.dtype == np.float32
    np.testing.assert_allclose(g.min(0), [-1.475, -1.475], atol=1e-6)
    np.testing.assert_allclose(g.max(0), [1.475, 1.475], atol=1e-6)
    assert grids.grid_resolution(g) == pytest.approx(0.05, rel=1e-5)
    c = grids.near_grid_2d(1.0, 0.1, center=(2.0, -1.0))
    np.testing.assert_allclose(c.mean(0), [2.0, -1.0], atol=1e-6)


def test_near_grid_3d_and_extents():
    g = grids.near_grid_3d((1.0, 0.5, 0.2), 0.1)
    assert g.shape == (10 * 5 * 2, 3)


def test_direction_grids_are_unit_and_uniform():
    a = grids.azimuth_grid(1.0)
    assert a.shape == (360, 2)
    np.testing.assert_allclose(np.linalg.norm(a, axis=1), 1, atol=1e-6)
    np.testing.assert_allclose(np.degrees(grids.azimuth_of(a[90])), 90, atol=1e-4)
    s = grids.sphere_grid(500)
    np.testing.assert_allclose(np.linalg.norm(s, axis=1), 1, atol=1e-6)
    np.testing.assert_allclose(s.mean(0), 0, atol=0.01)
    spacing = grids.grid_resolution(s)
    assert 0.5 * np.sqrt(4 * np.pi / 500) < spacing < 1.5 * np.sqrt(4 * np.pi / 500)
    h = grids.sphere_grid(500, hemisphere=True)
    assert np.all(grids.elevation_of(h) >= 0)


def test_direction_roundtrip():
    az, el = np.radians(-135.0), np.radians(20.0)
    u = grids.direction(az, el)
    assert grids.azimuth_of(u) == pytest.approx(az)
    assert grids.elevation_of(u) == pytest.approx(el)


@pytest.mark.parametrize(
    "call,match",
    [
        (lambda: grids.near_grid_2d(-1.0), "extent must be positive"),
        (lambda: grids.near_grid_2d(1.0, 0.0), "resolution must be a positive"),
        (lambda: grids.near_grid_2d(1.0, 0.1, center=(0, 0, 0)), "center must be 2"),
        (lambda: grids.azimuth_grid(0.0), "step_deg"),
        (lambda: grids.sphere_grid(1), "n must be an integer >= 2"),
        (lambda: grids.grid_resolution(np.zeros((1, 2))), "G >= 2"),
    ],
)
def test_bad_grid_arguments(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_lattice_axes_recognise_regular_grids_only():
    g = grids.near_grid_2d((1.0, 0.6), 0.1, (0.3, -0.2))
    axes = grids.lattice_axes(g)
    assert [a.size for a in axes] == [10, 6]
    np.testing.assert_allclose(np.diff(axes[0]), 0.1, atol=1e-6)
    jitter = g + np.random.default_rng(0).normal(0, 1e-8, g.shape)  # float noise only
    assert grids.lattice_axes(jitter) is not None
    aniso = np.stack(np.meshgrid(np.arange(5) * 0.1, np.arange(4) * 0.2, indexing="ij"), -1)
    assert grids.grid_resolution(aniso.reshape(-1, 2)) == pytest.approx(0.1)
    assert grids.lattice_axes(g[::-1]) is None  # not x-major
    assert grids.lattice_axes(np.delete(g, 7, axis=0)) is None  # a missing cell
    bent = g.copy()
    bent[3, 1] += 0.03  # one point off its cell
    assert grids.lattice_axes(bent) is None
    assert grids.lattice_axes(grids.sphere_grid(50)) is None
