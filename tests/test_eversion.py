"""Tests for vinejax.eversion: deployment masks, stages, timing, tail positions."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vinejax import eversion as ev
from vinejax import geometry as geo


@pytest.fixture(scope="module")
def semi():
    return geo.preset("semicircle")


def test_stages_are_monotone_and_deploy_in_order(semi):
    lengths = np.linspace(0.0, 1.5, 151)
    count = np.asarray(ev.deployed_count(semi, lengths, clearance=0.05))
    assert np.all(np.diff(count) >= 0)
    assert count[0] == 0 and count[-1] == 5
    masks = np.asarray(ev.deployed_mask(semi, lengths, clearance=0.05))
    # a mic is never deployed before the one behind it along the body (single path)
    assert np.all(masks[:, 1:] <= masks[:, :-1])
    # once deployed, always deployed
    assert np.all(masks[1:] >= masks[:-1])
    stages = ev.stage_arrays(semi, clearance=0.05)
    assert [st.n_mics for st in stages] == [2, 3, 4, 5]
    for a, b in zip(stages[:-1], stages[1:], strict=True):
        assert b.indices[: a.n_mics].tolist() == a.indices.tolist()  # prefixes
        assert b.everted_length > a.everted_length
    st3 = stages[1]
    assert st3.indices.tolist() == [0, 1, 2]
    assert st3.everted_length == pytest.approx(0.6 + 0.05, abs=1e-6)
    np.testing.assert_allclose(st3.positions(), np.asarray(semi.positions())[:3], atol=1e-7)
    np.testing.assert_array_equal(st3.mask, [True, True, True, False, False])
    np.testing.assert_array_equal(ev.stage_masks(semi, (2, 5))[:, 2], [False, True])


def test_deploy_threshold_includes_clearance(semi):
    need = np.asarray(ev.deploy_lengths(semi, 0.1))
    np.testing.assert_allclose(need, np.arange(5) * 0.3 + 0.1, atol=1e-6)
    m_before = np.asarray(ev.deployed_mask(semi, need[2] - 1e-4, 0.1))
    m_after = np.asarray(ev.deployed_mask(semi, need[2] + 1e-4, 0.1))
    assert m_before.sum() == 2 and m_after.sum() == 3
    pos, idx = ev.deployed_positions(semi, 0.75, clearance=0.1)
    assert idx.tolist() == [0, 1, 2] and pos.shape == (3, 2)


def test_multi_path_arrays_deploy_path_by_path():
    dl = geo.preset("double-linear")  # path 2 grows after path 1 (0.6 m)
    np.testing.assert_allclose(np.asarray(dl.deploy_s), [0.0, 0.3, 0.6, 0.6, 0.9], atol=1e-6)
    assert dl.deploy_order().tolist() == [0, 1, 2, 3, 4]
    assert np.asarray(ev.deployed_mask(dl, 0.61)).tolist() == [True, True, True, True, False]
    # simultaneous growth when path_start says so
    both = geo.vine_array(dl.paths, ([0.0, 0.3, 0.6], [0.0, 0.3]), path_start=(0.0, 0.0))
    assert both.deploy_order().tolist() == [0, 3, 1, 4, 2]
    assert [st.indices.tolist() for st in ev.stage_arrays(both, (2, 4))] == [[0, 3], [0, 3, 1, 4]]


def test_deployment_times_speed_and_schedule(semi):
    t = ev.deployment_times(semi, speed=0.02, clearance=0.05, t0=10.0)
    np.testing.assert_allclose(t, 10.0 + (np.arange(5) * 0.3 + 0.05) / 0.02, rtol=1e-6)
    sched = ([0.0, 10.0, 20.0, 40.0, 50.0], [0.0, 0.1, 0.1, 1.0, 1.5])  # pause 10-20 s
    ts = ev.deployment_times(semi, schedule=sched, clearance=0.05)
    np.testing.assert_allclose(ev.everted_length_at(ts, schedule=sched), np.arange(5) * 0.3 + 0.05)
    assert np.all(np.diff(ts) > 0)
    assert ts[0] == pytest.approx(5.0)
    assert np.isinf(ev.deployment_times(semi, schedule=sched, clearance=0.5)[-1])  # never
    dep = ev.deployed_at_times(semi, [0.0, 30.0, 100.0], schedule=sched, clearance=0.05)
    assert dep.sum(axis=1).tolist() == [0, 2, 5]  # L(30 s) = 0.55 m
    # segmenting a recording like the paper's demonstration
    frames = np.arange(0.0, 50.0, 0.0464)  # mic 5 deploys at 45 s
    stage = ev.frame_stages(frames, ts)
    assert np.all(np.diff(stage) >= 0) and stage[0] == 0 and stage[-1] == 5
    assert np.all(stage[frames >= ts[2]] >= 3) and np.all(stage[frames < ts[2]] < 3)


def test_mic_locations_tail_and_final(semi):
    final = np.asarray(semi.positions())
    base = np.asarray(geo.point_at(semi.paths[0], jnp.array([0.0])))[0]
    loc = jax.jit(ev.mic_locations)
    p, dep = loc(semi, 0.0)
    np.testing.assert_allclose(np.asarray(p)[0], final[0], atol=1e-7)  # mic 1 sits at s = 0
    np.testing.assert_allclose(np.asarray(p)[1:], np.broadcast_to(base, (4, 2)), atol=1e-7)
    p, dep = loc(semi, 0.5)
    # mic 3 (s = 0.6) is 0.1 m of material behind the tip: in the tail at arc 2L - s = 0.4
    want = np.asarray(geo.point_at(semi.paths[0], jnp.array([0.4])))[0]
    np.testing.assert_allclose(np.asarray(p)[2], want, atol=1e-6)
    np.testing.assert_allclose(np.asarray(p)[:2], final[:2], atol=1e-7)
    assert np.asarray(dep).tolist() == [True, True, False, False, False]
    # continuity: at L = s a mic reaches its final centreline point
    p, _ = loc(semi, 0.9)
    np.testing.assert_allclose(np.asarray(p)[3], final[3], atol=1e-6)
    p_all = jax.vmap(lambda L: loc(semi, L)[0])(jnp.linspace(0.0, 1.3, 27))
    assert p_all.shape == (27, 5, 2)


def test_stage_masks_do_not_recompile(semi):
    @jax.jit
    def masked_spread(mics, mask):
        w = mask.astype(mics.dtype)
        mean = jnp.sum(w[:, None] * mics, 0) / jnp.sum(w)
        return jnp.sum(w * jnp.sum((mics - mean) ** 2, -1))

    mics = semi.positions()
    vals = [float(masked_spread(mics, jnp.asarray(m))) for m in ev.stage_masks(semi)]
    assert masked_spread._cache_size() == 1
    assert np.all(np.diff(vals) > 0)  # aperture grows with each stage
    subs = [np.asarray(st.positions()) for st in ev.stage_arrays(semi)]
    ref = [float(np.sum((p - p.mean(0)) ** 2)) for p in subs]
    np.testing.assert_allclose(vals, ref, rtol=1e-5)


def test_pair_weights():
    mask = np.array([True, False, True, True])
    w = np.asarray(ev.pair_weights(mask))
    k, l_ = np.triu_indices(4, 1)
    np.testing.assert_array_equal(w, mask[k] & mask[l_])
    pairs = np.array([[0, 2], [1, 3]])
    np.testing.assert_array_equal(np.asarray(ev.pair_weights(mask, pairs)), [1.0, 0.0])
    assert np.asarray(ev.pair_weights(np.ones((3, 5)))).shape == (3, 10)
    with pytest.raises(ValueError, match="pairs"):
        ev.pair_weights(mask, [[0, 4]])


def test_bad_input(semi):
    with pytest.raises(ValueError, match="clearance"):
        ev.deployed_mask(semi, 1.0, clearance=-0.1)
    with pytest.raises(ValueError, match="counts"):
        ev.stage_arrays(semi, (2, 6))
    with pytest.raises(ValueError, match="exactly one"):
        ev.deployment_times(semi)
    with pytest.raises(ValueError, match="exactly one"):
        ev.deployment_times(semi, speed=0.1, schedule=([0, 1], [0, 1]))
    with pytest.raises(ValueError, match="speed"):
        ev.deployment_times(semi, speed=0.0)
    with pytest.raises(ValueError, match="non-decreasing"):
        ev.deployment_times(semi, schedule=([0, 1, 2], [0, 0.5, 0.4]))
    with pytest.raises(ValueError, match="strictly increasing"):
        ev.everted_length_at([1.0], schedule=([0, 0], [0, 1]))
    with pytest.raises(ValueError, match="VineArray"):
        ev.stage_arrays(np.zeros((5, 2)))
    with pytest.raises(ValueError, match="scalar"):
        ev.mic_locations(semi, jnp.array([0.1, 0.2]))


def test_stage_masks_drive_the_srp_engine_without_recompiling(semi):
    srp = pytest.importorskip("vinejax.srp")
    fs, nfft = 16000.0, 128
    mics = semi.positions()
    grid = jnp.stack(jnp.meshgrid(jnp.linspace(-1, 1, 7), jnp.linspace(-1, 1, 7)), -1).reshape(
        -1, 2
    )
    rng = np.random.default_rng(0)
    spec = jnp.asarray(
        rng.normal(size=(5, nfft // 2 + 1)) + 1j * rng.normal(size=(5, nfft // 2 + 1))
    )

    @jax.jit
    def masked(w):
        return srp.srp_map_from_spectra(spec, mics, grid, fs, nfft, mic_weights=w)

    stages = ev.stage_arrays(semi)
    maps = [masked(jnp.asarray(st.mask, jnp.float32)) for st in stages]
    assert masked._cache_size() == 1
    st = stages[1]  # the 3-mic stage equals the map of the 3-mic sub-array
    sub = jax.jit(srp.srp_map_from_spectra, static_argnums=(3, 4))(
        spec[st.indices], st.positions(), grid, fs, nfft
    )
    np.testing.assert_allclose(np.asarray(maps[1]), np.asarray(sub), rtol=1e-4, atol=1e-4)
    assert not np.allclose(np.asarray(maps[1]), np.asarray(maps[2]), atol=1e-3)
