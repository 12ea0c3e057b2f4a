"""Motion-capture CSV import: long and wide layouts, units, axes, untracked rows."""

from __future__ import annotations

import numpy as np
import pytest

from vinejax.hw.mocap import ground_truth, load_mocap_csv, parse_axes


def test_long_layout_mean_units_axes_and_dropouts(tmp_path):
    f = tmp_path / "cap.csv"
    f.write_text(
        "frame,marker,x,y,z,cond\n"
        "0,0,1000,0,500,1\n"
        "1,0,1002,0,502,1\n"
        "2,0,0,0,0,1\n"  # lost LED: PhaseSpace writes zeros
        "0,1,0,2000,0,1\n"
        "1,1,9999,9999,9999,-1\n"  # low confidence
        "0,src,300,400,nan,1\n"  # NaN row dropped
        "1,src,300,400,100,1\n"
    )
    m = load_mocap_csv(f, cond_column="cond")
    np.testing.assert_allclose(m["0"], [1.001, 0.0, 0.501])
    np.testing.assert_allclose(m["1"], [0.0, 2.0, 0.0])
    np.testing.assert_allclose(m["src"], [0.3, 0.4, 0.1])
    # Y-up capture -> Z-up robot frame
    m2 = load_mocap_csv(f, cond_column="cond", axes="x,-z,y", units="mm")
    np.testing.assert_allclose(m2["0"], [1.001, -0.501, 0.0])
    mics, src = ground_truth(m, ["0", "1"], "src")
    np.testing.assert_allclose(mics, [[1.001, 0.0], [0.0, 2.0]])
    np.testing.assert_allclose(src, [0.3, 0.4])
    with pytest.raises(ValueError, match=r"\['7'\] not in"):
        ground_truth(m, ["0", "7"], "src")


def test_wide_layout_semicolon(tmp_path):
    f = tmp_path / "wide.csv"
    f.write_text("time;m0_x;m0_y;m0_z;spk.X;spk.Y;spk.Z\n0;1;2;3;10;20;30\n1;1;2;3;10;20;32\n")
    m = load_mocap_csv(f, units="m")
    np.testing.assert_allclose(m["m0"], [1, 2, 3])
    np.testing.assert_allclose(m["spk"], [10, 20, 31])


def test_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="permutation"):
        parse_axes("x,x,y")
    f = tmp_path / "c.csv"
    f.write_text("a,b\n1,2\n")
    with pytest.raises(ValueError, match="wide layout"):
        load_mocap_csv(f)
    with pytest.raises(ValueError, match="units"):
        load_mocap_csv(f, units="furlong")
