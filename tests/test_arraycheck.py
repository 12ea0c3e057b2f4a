"""vinejax.arraycheck: degenerate arrays refused, limited ones warned once, at every entry point."""

import warnings

import numpy as np
import pytest

from vinejax import arraycheck, grids
from vinejax.arraycheck import ArrayGeometryWarning, check_array, check_mics

GRID = grids.near_grid_2d(1.0, 0.1)  # 100 points, small enough for quick localizers
TRIANGLE = np.array([[0.0, 0.0], [0.3, 0.0], [0.0, 0.3]])


@pytest.fixture(autouse=True)
def _fresh_warning_registry(monkeypatch):
    monkeypatch.setattr(arraycheck, "_warned", set())


@pytest.mark.parametrize(
    "mics, match",
    [
        ([[0, 0], [0, 0], [0, 0]], "all 3 microphones are at one point"),
        ([[1, 2, 3], [1, 2, 3.0005]], "all 2 microphones are at one point"),
        ([[0, 0], [0.3, 0], [0.3, 0.0004]], "microphones 2 and 3 coincide"),
        ([[0, 0], [0.3, 0], [0, 0], [0.3, 0]], r"microphones 1 and 3 coincide.*1 more pair"),
        ([[0, 0]], "at least 2 microphones"),
        ([[0, 0, 0, 0], [1, 1, 1, 1]], r"shape \(M, 2\) or \(M, 3\)"),
        ([[0, 0], [np.nan, 0]], "NaN or inf"),
        ([[0, 0], ["a", 0]], "must be an"),
    ],
)
def test_check_mics_refuses(mics, match):
    with pytest.raises(ValueError, match=match):
        check_mics(mics)


def test_check_mics_names_the_argument_and_keeps_good_arrays():
    with pytest.raises(ValueError, match="^geometry 'x': microphones 1 and 2"):
        check_mics([[0, 0], [0, 0], [1, 0]], name="geometry 'x'")
    out = check_mics(TRIANGLE)
    assert out.dtype == np.float64 and np.array_equal(out, TRIANGLE)
    check_mics([[0, 0], [0.0011, 0]])  # just above the 1 mm tolerance


def test_collinear_near_field_warns_once_with_the_mirror():
    line = np.array([[0.0, 0.0], [0.3, 0.0], [0.6, 0.0]])
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        rep = check_array(line, GRID, "near")
        check_array(line, GRID, "near")  # the same geometry again: no second warning
    assert rep.rank == 1 and rep.ambiguity and "one line" in rep.ambiguity
    assert [x.category for x in w] == [ArrayGeometryWarning]
    assert "mirror" in str(w[0].message)


def test_collinear_array_on_a_one_sided_grid_is_not_ambiguous():
    line = np.array([[0.0, 0.0], [0.3, 0.0], [0.6, 0.0]])
    upper = GRID[GRID[:, 1] > 0.01]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rep = check_array(line, upper, "near")
    assert rep.ambiguity is None


def test_planar_array_in_3d_and_far_field_mirror():
    planar = np.c_[TRIANGLE, np.zeros(3)]
    rep = check_array(planar, grids.near_grid_3d(1.0, 0.25), "near", warn=False)
    assert rep.rank == 2 and "one plane" in rep.ambiguity
    rep = check_array(planar, grids.sphere_grid(50), "far", warn=False)
    assert rep.ambiguity is not None
    rep = check_array(planar, grids.sphere_grid(50, hemisphere=True), "far", warn=False)
    assert rep.ambiguity is None  # upper hemisphere only: no mirror candidate
    rep = check_array(TRIANGLE, grids.azimuth_grid(5.0), "far", warn=False)
    assert rep.rank == 2 and rep.ambiguity is None


def test_aperture_below_grid_resolution_warns():
    tiny = TRIANGLE * 0.02  # 6 mm x 6 mm on a 10 cm grid
    with pytest.warns(ArrayGeometryWarning, match="smaller than the grid's resolution"):
        rep = check_array(tiny, GRID, "near")
    assert rep.undersized is not None and rep.aperture == pytest.approx(0.006 * np.sqrt(2))
    # an irregular grid is measured without scipy
    rep = check_array(tiny, GRID[::-1].copy(), "near", warn=False)
    assert rep.undersized is not None
    assert check_array(TRIANGLE, GRID, "near", warn=False).undersized is None


def test_make_localizer_refuses_degenerate_and_warns_collinear():
    from vinejax import srp

    with pytest.raises(ValueError, match="at one point"):
        srp.make_localizer(np.zeros((4, 2)), GRID, 16000.0, frame_len=256)
    with pytest.raises(ValueError, match="microphones 1 and 2 coincide"):
        srp.srp_map(np.zeros((3, 256)), [[0, 0], [0, 0], [0.3, 0]], GRID, 16000.0)
    with pytest.warns(ArrayGeometryWarning, match="one line"):
        srp.make_localizer([[0, 0], [0.3, 0], [0.6, 0]], GRID, 16000.0, frame_len=256)


def test_design_inputs_refuse_coincident_geometry():
    from vinejax.design.batch import as_mics_batch

    with pytest.raises(ValueError, match="geometry 'bad': microphones 2 and 3 coincide"):
        as_mics_batch({"good": TRIANGLE, "bad": [[0, 0], [0.3, 0], [0.3, 0]]})


def test_coarse_to_fine_refuses_degenerate():
    from vinejax.srp import hierarchical

    lat = hierarchical.Lattice(counts=(8, 8, 8), resolution=0.1, origin=(-0.35, -0.35, -0.35))
    corners = lat.corners()
    assert corners.shape == (8, 3) and np.allclose(corners.min(0), -0.35)
    assert np.allclose(corners.max(0), 0.35)
    with pytest.raises(ValueError, match="at one point"):
        hierarchical.make_hierarchical_localizer(np.zeros((3, 3)), lat, 16000.0, frame_len=256)


def test_frame_must_hold_the_arrays_delays_both_ways():
    from vinejax import pipeline

    line = np.array([[0.0, 0.0], [0.6, 0.0], [0.0, 0.3]])  # aperture 0.671 m
    # ceil(0.6708 * 16000 / 343) = 32 samples either way
    assert arraycheck.min_frame(line, 16000.0) == 65
    arraycheck.check_frame(line, 65, 16000.0)
    with pytest.raises(ValueError, match=r"^--frame 64 is too short .* give --frame 128 or more"):
        arraycheck.check_frame(line, 64, 16000.0, flag="--frame")
    with pytest.raises(ValueError, match="frame 32 is too short"):  # before any JAX work
        pipeline.localize(np.zeros((3, 1000), np.float32), line, 16000.0, frame=32, hop=32)
