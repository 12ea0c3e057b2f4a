"""Batch evaluation (vinejax.design.evaluate) against the core localizer."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from vinejax import geometry, simulate, srp
from vinejax.design import EvalConfig, ScenarioSpec, as_mics_batch, draw_scenarios, evaluate

SPEC = ScenarioSpec(
    n_near=5,
    n_far=3,
    near_distance=(0.5, 1.0),
    snr_db=(0.0, 13.0),
    mic_sigma=0.02,
    noise_sources=((2.0, 1.5),),
)


@pytest.fixture(scope="module")
def result():
    scen = draw_scenarios(SPEC, 4, seed=5)
    geos = {n: geometry.preset(n, n_mics=4) for n in ("circle", "sinusoid")}
    cfg = EvalConfig(stages=(3, 4), chunk=4, near_extent=2.0, near_resolution=0.1, far_step_deg=4.0)
    return scen, geos, cfg, evaluate(geos, scen, SPEC, cfg)


def _frames(scen, mics, field):
    src = scen.near_source if field == "near" else scen.far_direction
    keys = scen.near_keys if field == "near" else scen.far_keys
    snr = scen.near_snr if field == "near" else scen.far_snr
    err = scen.near_mic_err if field == "near" else scen.far_mic_err
    out = []
    for i in range(src.shape[0]):
        x = simulate.simulate_frames(
            keys[i],
            jnp.asarray(mics) + SPEC.mic_sigma * err[i],
            src[i],
            44100.0,
            1,
            2048,
            snr_db=snr[i],
            field=field,
            diffuse_dim=SPEC.diffuse_dim,
            noise_sources=scen.noise_sources,
            reference=jnp.zeros(2),
        )
        out.append(x[0])
    return jnp.stack(out)


@pytest.mark.parametrize("field", ["near", "far"])
def test_evaluate_matches_core_localizer(result, field):
    scen, geos, cfg, res = result
    batch, names = as_mics_batch(geos)
    grid = cfg.near_grid() if field == "near" else cfg.far_grid()
    for b in range(1):  # the first geometry; the batch axis is a lax.map
        frames = _frames(scen, batch[b], field)
        for t, n_st in enumerate(res.stages):
            loc = srp.make_localizer(batch[b][:n_st], grid, 44100.0, frame_len=2048, field=field)
            est = np.asarray(loc(frames[:, :n_st]).estimate)
            mine = res.near_estimate if field == "near" else res.far_estimate
            np.testing.assert_allclose(mine[b, t], est, atol=1e-4)


def test_table_and_errors(result):
    scen, geos, cfg, res = result
    assert res.near_error.shape == (2, 2, 5) and res.far_error.shape == (2, 2, 3)
    row = res.table[1]
    assert row["geometry"] == "circle" and row["n_mics"] == 4
    assert res.table[2]["geometry"] == "sinusoid"
    np.testing.assert_allclose(row["near_mean"], res.near_error[0, 1].mean(), rtol=1e-6)
    assert 0 <= row["near_outlier_rate"] <= 1
    for k in ("near_median", "near_rmse", "far_mean", "far_outlier_rate"):
        assert k in row


def test_bad_input():
    spec = ScenarioSpec(n_near=2)
    scen = draw_scenarios(spec, 4)
    with pytest.raises(ValueError, match="empty"):
        evaluate([], scen, spec)
    with pytest.raises(ValueError, match="drawn for 4"):
        evaluate(geometry.preset("circle", n_mics=5), scen, spec)
    with pytest.raises(ValueError, match="same"):
        as_mics_batch([np.zeros((4, 2)), np.zeros((5, 2))])
    with pytest.raises(ValueError, match="n_mics"):
        draw_scenarios(spec, 1)
