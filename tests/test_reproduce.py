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
    n_frames=4,
    batch=4,
    draws=2,  # two position-error draws of two frames each, per condition and seed
    seeds=(0, 1),
    snrs=(-10.0, 10.0),
    azimuths=(-120.0, -60.0, 60.0, 120.0),  # off the linear array's axis
    distances=(0.5, 0.9, 1.4, 2.8),
    demo_sweep=(),
)


@pytest.fixture(scope="module")
def results():
    return reproduce.run_experiments(None, reproduce.quick_settings(**SMALL), progress=False)


def _group_mean(res, exp, group):
    return res["experiments"][exp]["groups"][group]["all"]["mean"]


# --- statistics helpers against numpy


def _units(rng, n_units, sizes=(3, 5)):
    errs = [np.abs(rng.normal(1.0, 0.5, size=rng.integers(*sizes))) for _ in range(n_units)]
    n = [e.size for e in errs]
    return errs, n, [e.sum() for e in errs], [(e * e).sum() for e in errs]


def test_draw_sizes_split_frames_evenly_in_order():
    assert reproduce.draw_sizes(300, 20) == [15] * 20
    assert reproduce.draw_sizes(10, 4) == [3, 3, 2, 2]
    assert reproduce.draw_sizes(3, 20) == [1, 1, 1]  # at most one draw per frame
    for bad in ((0, 3), (5, 0), (2.5, 1)):
        with pytest.raises(ValueError, match="positive integers"):
            reproduce.draw_sizes(*bad)


def test_unit_stats_pooled_values_are_numpy_on_all_frames():
    rng = np.random.default_rng(0)
    errs, n, s1, s2 = _units(rng, 12)
    st = reproduce.unit_stats(n, s1, s2)
    x = np.concatenate(errs)
    assert st["n"] == x.size and st["units"] == 12
    np.testing.assert_allclose(
        [st["mean"], st["std"], st["rmse"]], [x.mean(), x.std(), np.sqrt(np.mean(x * x))]
    )
    for k in ("mean", "std", "rmse"):
        lo, hi = st[f"{k}_ci"]
        assert lo <= st[k] <= hi


def test_unit_stats_bootstrap_is_resampling_draws_within_conditions():
    """The vectorised bootstrap equals a plain loop over resampled raw frames."""
    rng = np.random.default_rng(1)
    errs, n, s1, s2 = _units(rng, 9)
    strata = np.array([0, 0, 0, 1, 1, 1, 1, 2, 2])
    n_boot = 300
    st = reproduce.unit_stats(n, s1, s2, strata, n_boot=n_boot, seed=7)
    ref = np.random.default_rng(7)
    picks = [np.flatnonzero(strata == lab) for lab in np.unique(strata)]
    picks = [sel[ref.integers(0, sel.size, size=(n_boot, sel.size))] for sel in picks]
    means, stds, rmses = [], [], []
    for b in range(n_boot):
        x = np.concatenate([errs[i] for p in picks for i in p[b]])
        means.append(x.mean())
        stds.append(x.std())
        rmses.append(np.sqrt(np.mean(x * x)))
    for key, v in (("mean_ci", means), ("std_ci", stds), ("rmse_ci", rmses)):
        np.testing.assert_allclose(st[key], np.percentile(v, [2.5, 97.5]), rtol=1e-10)


def test_unit_stats_interval_covers_the_true_mean():
    rng = np.random.default_rng(2)
    hits = 0
    for _ in range(200):
        e = rng.normal(3.0, 1.0, size=(30, 1))  # 30 draws of one frame each
        st = reproduce.unit_stats(np.ones(30), e[:, 0], e[:, 0] ** 2, n_boot=400, seed=1)
        hits += st["mean_ci"][0] <= 3.0 <= st["mean_ci"][1]
    assert 0.88 <= hits / 200 <= 0.99


def test_unit_stats_edge_cases_and_bad_input():
    st = reproduce.unit_stats([0, 0], [0.0, 0.0], [0.0, 0.0])
    assert st["n"] == 0 and np.isnan(st["mean"]) and st["mean_ci"] is None
    one = reproduce.unit_stats([2], [4.0], [10.0])
    assert one["mean"] == 2.0 and one["mean_ci"] == [2.0, 2.0]
    with pytest.raises(ValueError, match="same length"):
        reproduce.unit_stats([1, 2], [1.0], [1.0, 2.0])
    with pytest.raises(ValueError, match="level"):
        reproduce.unit_stats([1], [1.0], [1.0], level=1.5)
    with pytest.raises(ValueError, match="strata"):
        reproduce.unit_stats([1, 1], [1.0, 1.0], [1.0, 1.0], strata=[0])


# --- the run: draws, seeds, findings


def test_all_experiments_run_with_draws_and_seeds(results):
    assert list(results["experiments"]) == list(reproduce.EXPERIMENTS)
    for name, exp in results["experiments"].items():
        assert exp["conditions"], name
        for c in exp["conditions"]:
            u = c["units"]
            assert c["draws"] == 2 and u["seed"] == [0, 0, 1, 1], (name, c["x"])
            assert c["n"] == 2 * c["n_frames"] == sum(u["n"]) and np.isfinite(c["mean"])
            assert set(c["seeds"]) == {"0", "1"}
            # pooled = all frames of both seeds; each seed's mean from its own draws
            np.testing.assert_allclose(c["mean"], sum(u["s1"]) / sum(u["n"]), rtol=1e-6)
            np.testing.assert_allclose(
                c["seeds"]["1"]["mean"], sum(u["s1"][2:]) / sum(u["n"][2:]), rtol=1e-6
            )
            assert c["mean_ci"][0] <= c["mean"] <= c["mean_ci"][1]


def test_seeds_are_independent_replicates(results):
    conds = results["experiments"]["config-nf"]["conditions"]
    a = [c["seeds"]["0"]["mean"] for c in conds]
    b = [c["seeds"]["1"]["mean"] for c in conds]
    assert not np.allclose(a, b)


def test_findings_hold_only_when_every_seed_holds(results):
    fs = results["findings"]
    assert len(fs) >= 24
    for f in fs:
        assert set(f["per_seed"]) == {"0", "1"}
        assert f["holds"] == all(f["per_seed"].values())
    assert results["findings_per_seed"] == {
        sd: sum(f["per_seed"][sd] for f in fs) for sd in ("0", "1")
    }
    view = reproduce.seed_view(results, 1)
    one = {f["finding"]: f["holds"] for f in reproduce.check_findings(view)}
    assert all(one[f["finding"]] == f["per_seed"]["1"] for f in fs)


def test_position_error_draws_do_not_depend_on_batching():
    """At 60 dB each draw's mean is its bias: the same for any batch size."""
    base = dict(SMALL, distances=(0.5,), seeds=(0,), config_snr=60.0)
    base.update(sensor_below_ambient_db=None, mic_sigma=0.03)
    per_draw = []
    for batch in (1, 4):  # one frame per simulation block and localizer call, or all four
        res = reproduce.run_experiments(
            ["distance"], reproduce.quick_settings(**{**base, "batch": batch}), progress=False
        )
        u = res["experiments"]["distance"]["conditions"][0]["units"]
        per_draw.append(np.array(u["s1"]) / np.array(u["n"]))
    np.testing.assert_allclose(per_draw[0], per_draw[1], atol=0.01)
    assert np.ptp(per_draw[0]) > 0.02  # the draws differ from each other


def test_circle_beats_linear_far_field_by_wide_margin(results):
    lin = _group_mean(results, "config-ff", "linear")
    circ = _group_mean(results, "config-ff", "circle")
    assert lin > 5.0 * circ and circ < 5.0


def test_two_mics_much_worse_than_three_in_near_field(results):
    st = {c["group"]: c["mean"] for c in results["experiments"]["demo"]["conditions"]}
    assert st["2"] > 3.0 * st["3"]


def test_report_tables_figures_json_and_paper_summary(results, tmp_path):
    path = reproduce.write_report(results, str(tmp_path))
    text = open(path).read()
    for title, fig, _ in reproduce.EXPERIMENTS.values():
        assert title in text and fig in text
    assert "45.90 (std 52.20)" in text and "only in figure" in text  # paper values
    assert "per seed" in text and "seed 0:" in text and "seed 1:" in text
    assert "bootstrap" in text and "mic_sigma" in text  # the settings with reasons
    for f in reproduce.FIG_FILES.values():
        assert (tmp_path / f).stat().st_size > 10_000
    data = json.loads((tmp_path / "results.json").read_text())
    assert data["anechoic"]["settings"]["n_frames"] == 4
    assert {f["finding"] for f in data["anechoic"]["findings"]} == {
        f["finding"] for f in results["findings"]
    }
    lines = reproduce.paper_summary(results)
    assert any("circle" in ln and "paper    1.10" in ln for ln in lines)
    # the report can be rewritten from the JSON alone, with the same findings
    out2 = tmp_path / "again"
    args = ["reproduce", "--report-only", str(tmp_path / "results.json"), "--out", str(out2)]
    assert main([*args, "--no-figures"]) == 0
    again = (out2 / "REPORT.md").read_text()
    assert again.count("| group |") == text.count("| group |")
    assert again.count("does NOT match") == text.count("does NOT match")


def test_ablations_table_names_what_moves_a_finding(results, tmp_path):
    base = reproduce.quick_settings(**{**SMALL, "seeds": (0,), "distances": (0.5, 0.9)})
    abl = reproduce.run_ablations(base, ["exact"], experiments=["distance"])
    assert abl["exact"]["settings"]["mic_sigma"] == 0.0
    assert abl["exact"]["label"] == "exact positions (sigma 0)"
    defaults = reproduce.run_experiments(["distance"], base, progress=False, main_only=True)
    ablations = {"defaults": {**defaults, "label": "defaults"}, **abl}
    path = reproduce.write_report(results, str(tmp_path), ablations=ablations, figures=False)
    text = open(path).read()
    assert "## Ablations" in text and "| exact positions (sigma 0) |" in text
    assert "0.5 m, mean" in text
    if any(not f["holds"] for f in results["findings"] if f["experiment"] == "distance"):
        assert "matches for every seed with" in text or "no single ablation" in text


def test_default_conditions_follow_the_paper():
    s = reproduce.Settings()
    assert s.n_frames == 300 and s.fs == 44100.0 and s.frame_len == 2048
    assert s.draws >= 20 and len(s.seeds) >= 3 and s.geometry == "paper"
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


def test_geometry_readings_follow_the_paper_by_default():
    from vinejax import geometry

    paper = reproduce.Settings()
    circ = [c for c in reproduce.build_conditions("config-nf", paper) if c.group == "circle"]
    key = circ[0].array_key
    assert key[3] == "paper"
    mics = np.asarray(geometry.preset("circle", placement="wall").positions())
    np.testing.assert_allclose(np.linalg.norm(mics, axis=1), 0.33, atol=1e-4)
    off = dataclasses.replace(paper, geometry="offset")
    circ_off = [c for c in reproduce.build_conditions("config-nf", off) if c.group == "circle"]
    assert circ_off[0].array_key[3] == "offset"


def test_noise_decomposition_used_by_the_runner():
    """Source-only + noise-only spectra equal the full simulation (common random numbers).

    The calls have the runner's static options and shapes at SMALL (5 mics, blocks of 4
    frames of 2048 samples at 44.1 kHz, near field, diffuse noise plus the two noise
    sources), so after the module's run they reuse its two compiled simulators."""
    s = reproduce.quick_settings(**SMALL)
    mics = np.array([[0.0, 0.0], [0.3, 0.0], [0.0, 0.3], [-0.3, 0.0], [0.1, -0.3]])
    src = np.array([1.0, 0.5])
    key = jax.random.PRNGKey(1)
    h = (0.5 + 0.2j) * np.ones((5, s.frame_len // 2 + 1), np.complex64)
    kw = dict(
        snr_db=5.0,
        noise="diffuse",
        diffuse_dim=s.diffuse_dim,
        noise_sources=np.asarray(s.noise_sources, np.float32),
        noise_source_fraction=s.noise_source_fraction,
    )
    args = (key, mics, src, s.fs, s.batch, s.frame_len)
    full = simulate_spectra(*args, transfer=h, **kw)
    s_only = simulate_spectra(*args, noise="none", transfer=h)
    n_only = simulate_spectra(*args, transfer=np.zeros_like(h), **kw)
    np.testing.assert_allclose(np.asarray(s_only + n_only), np.asarray(full), atol=1e-3)
    assert np.abs(np.asarray(n_only)).mean() > 0.1 * np.abs(np.asarray(s_only)).mean() > 0


def test_room_run_end_to_end():
    pytest.importorskip("pyroomacoustics")
    s = reproduce.quick_settings(
        **{**SMALL, "seeds": (0,), "distances": (0.5, 5.8)},  # SMALL's grid: compiled already
        room=(6.0, 5.0, 3.0),
        room_max_order=3,
    )
    res = reproduce.run_experiments(["distance"], s, progress=False)
    conds = res["experiments"]["distance"]["conditions"]
    assert all(np.isfinite(c["mean"]) for c in conds)
    assert any(c.get("room_pose_deg") not in (None, 0.0) for c in conds)  # 5.8 m needs a turn


def test_continuous_recording_runs_and_differs_from_blocks():
    base = {**SMALL, "seeds": (0,), "distances": (0.5,)}
    out = {}
    for rec in ("blocks", "continuous"):
        res = reproduce.run_experiments(
            ["distance"], reproduce.quick_settings(**base, recording=rec), progress=False
        )
        out[rec] = res["experiments"]["distance"]["conditions"][0]
        assert res["settings"]["recording"] == rec and np.isfinite(out[rec]["mean"])
    assert out["blocks"]["mean"] != out["continuous"]["mean"]


@pytest.mark.parametrize(
    "field,value,msg",
    [
        ("draws", 0, "draws must be a positive integer"),
        ("draws", 2.5, "draws must be a positive integer"),
        ("seeds", (), "seeds must be a non-empty tuple"),
        ("seeds", (1, 1), "distinct"),
        ("seeds", (-1,), "seeds"),
        ("seeds", 3, "seeds must be a non-empty tuple"),
        ("geometry", "bent", "geometry must be one of"),
        ("placement", "free", "placement must be one of"),
        ("mount", "under", "mount must be"),
        ("recording", "stream", "recording must be one of"),
        ("method", "nope", "method must be one of"),
        ("nf_resolution", 0.0, "nf_resolution must be a length > 0"),
        ("placement_options", 5, "placement_options"),
        ("far_source", "sphere", "far_source"),
        ("n_frames", 0, "n_frames"),
    ],
)
def test_settings_validation(field, value, msg):
    with pytest.raises(ValueError, match=msg):
        dataclasses.replace(reproduce.Settings(), **{field: value}).validate()


def test_library_errors_name_the_argument():
    with pytest.raises(ValueError, match="experiment"):
        reproduce.build_conditions("nope", reproduce.Settings())
    with pytest.raises(ValueError, match="unknown experiment"):
        reproduce.run_experiments(["nope"], reproduce.quick_settings(), progress=False)
    with pytest.raises(ValueError, match="ablation must be one of"):
        reproduce.ablation_settings(reproduce.Settings(), "nope")
    assert "exact" in reproduce.available_ablations()
