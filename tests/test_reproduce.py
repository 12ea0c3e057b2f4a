"""Tests of the paper-experiment reproduction (vinejax.reproduce, `vinejax reproduce`)."""

import dataclasses
import json

import jax
import numpy as np
import pytest

from vinejax import reproduce
from vinejax.cli import main
from vinejax.simulate import simulate_spectra

SMALL = dict(
    n_frames=16,
    batch=4,  # a new assumed-position draw every 4 frames: 4 draws per condition
    snrs=(-10.0, 10.0),
    azimuths=(-120.0, -60.0, 60.0, 120.0),  # off the linear array's axis
    distances=(0.5, 0.9, 1.4),
    demo_sweep=(),
)


@pytest.fixture(scope="module")
def results():
    return reproduce.run_experiments(None, reproduce.quick_settings(**SMALL), progress=False)


def _group_mean(res, exp, group):
    return res["experiments"][exp]["groups"][group]["all"]["mean"]


def test_all_experiments_run(results):
    assert list(results["experiments"]) == list(reproduce.EXPERIMENTS)
    for name, exp in results["experiments"].items():
        assert exp["conditions"], name
        for c in exp["conditions"]:
            assert c["n"] == c["n_frames"] and np.isfinite(c["mean"]), (name, c)


def test_circle_beats_linear_far_field_by_wide_margin(results):
    lin = _group_mean(results, "config-ff", "linear")
    circ = _group_mean(results, "config-ff", "circle")
    assert lin > 5.0 * circ and circ < 5.0


def test_near_field_error_grows_with_distance(results):
    means = {c["x"]: c["mean"] for c in results["experiments"]["distance"]["conditions"]}
    assert means[0.5] < means[0.9] < means[1.4]


def test_two_mics_much_worse_than_three_in_near_field(results):
    st = {c["group"]: c["mean"] for c in results["experiments"]["demo"]["conditions"]}
    assert st["2"] > 3.0 * st["3"]


def test_report_tables_figures_and_json(results, tmp_path):
    path = reproduce.write_report(results, str(tmp_path))
    text = open(path).read()
    for title, fig, _ in reproduce.EXPERIMENTS.values():
        assert title in text and fig in text
    assert "45.90 (52.20)" in text and "only in figure" in text  # paper values tabulated
    assert "matches" in text
    for f in reproduce.FIG_FILES.values():
        assert (tmp_path / f).stat().st_size > 10_000
    data = json.loads((tmp_path / "results.json").read_text())
    assert data["anechoic"]["settings"]["n_frames"] == 16
    assert {f["finding"] for f in data["anechoic"]["findings"]} == {
        f["finding"] for f in results["findings"]
    }
    # the report can be rewritten from the JSON alone
    out2 = tmp_path / "again"
    args = ["reproduce", "--report-only", str(tmp_path / "results.json"), "--out", str(out2)]
    assert main([*args, "--no-figures"]) == 0
    assert (out2 / "REPORT.md").read_text().count("| group |") == text.count("| group |")


def test_default_conditions_follow_the_paper():
    s = reproduce.Settings()
    assert s.n_frames == 300 and s.fs == 44100.0 and s.frame_len == 2048
    ff = reproduce.build_conditions("config-ff", s)
    assert len(ff) == 4 * 13 and {c.x for c in ff} == set(range(-180, 181, 30))
    assert all(c.snr_db == 13.0 and c.field == "far" for c in ff)
    pl = reproduce.build_conditions("placement-nf", s)
    assert {c.group for c in pl} == {"wall", "body", "tail"}
    assert all(np.hypot(*c.source) == pytest.approx(0.75) for c in pl)
    assert np.degrees(np.arctan2(pl[0].source[1], pl[0].source[0])) % 360 == pytest.approx(290)
    demo = [c for c in reproduce.build_conditions("demo", s) if c.variant == "main"]
    assert [c.n_frames for c in demo] == [408, 408, 343, 278]
    dist = reproduce.build_conditions("distance", s)
    assert [c.x for c in dist] == [0.5, 0.9, 1.4, 1.8, 2.8, 3.8, 5.8]


def test_noise_decomposition_used_by_the_runner():
    """Source-only + noise-only spectra equal the full simulation (common random numbers)."""
    mics = np.array([[0.0, 0.0], [0.3, 0.0], [0.0, 0.3]])
    src = np.array([1.0, 0.5])
    key = jax.random.PRNGKey(1)
    h = (0.5 + 0.2j) * np.ones((3, 65), np.complex64)
    kw = dict(snr_db=5.0, noise="diffuse", noise_sources=np.array([[2.0, -1.0]]))
    full = simulate_spectra(key, mics, src, 8000.0, 3, 128, transfer=h, **kw)
    s_only = simulate_spectra(key, mics, src, 8000.0, 3, 128, noise="none", transfer=h)
    n_only = simulate_spectra(key, mics, src, 8000.0, 3, 128, transfer=np.zeros_like(h), **kw)
    np.testing.assert_allclose(np.asarray(s_only + n_only), np.asarray(full), atol=1e-3)


def test_room_run_end_to_end():
    pytest.importorskip("pyroomacoustics")
    s = reproduce.quick_settings(
        **{**SMALL, "n_frames": 6, "batch": 6, "distances": (0.5, 5.8)},
        distance_resolution=0.1,
        room=(6.0, 5.0, 3.0),
        room_max_order=3,
    )
    res = reproduce.run_experiments(["distance"], s, progress=False)
    conds = res["experiments"]["distance"]["conditions"]
    assert all(np.isfinite(c["mean"]) for c in conds)
    assert any(c.get("room_pose_deg") not in (None, 0.0) for c in conds)  # 5.8 m needs a turn


def test_settings_validation_and_cli_errors(capsys):
    with pytest.raises(ValueError, match="far_source"):
        reproduce.Settings(far_source="sphere").validate()
    with pytest.raises(ValueError, match="n_frames"):
        dataclasses.replace(reproduce.Settings(), n_frames=0).validate()
    with pytest.raises(ValueError, match="experiment"):
        reproduce.build_conditions("nope", reproduce.Settings())
    with pytest.raises(ValueError, match="unknown experiment"):
        reproduce.run_experiments(["nope"], reproduce.quick_settings(), progress=False)
    assert main(["reproduce", "--room-only"]) == 2
    assert "--room-only needs --room" in capsys.readouterr().err
    assert main(["reproduce", "bogus-experiment"]) == 2
    assert "unknown experiment 'bogus-experiment'" in capsys.readouterr().err
