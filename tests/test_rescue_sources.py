"""Several sources per window (vinejax.rescue.sources): GCC suppression, stop when not detected.

Free field, far field (plane waves), the paper's circle at 16 kHz with 512-sample
frames and a 2 degree azimuth grid: the mechanism; benchmarks/bench_rescue.py measures
the 80 %-of-windows figure in a room.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vinejax import geometry, grids, simulate
from vinejax.rescue import detect as D
from vinejax.rescue import evidence as E
from vinejax.rescue import sources as S
from vinejax.rescue.engine import make_engine

FS = 16000.0
N = 512
F = 16  # frames per window
W = 12  # windows
MICS = np.asarray(geometry.preset("circle").positions(), np.float32)
GRID = grids.azimuth_grid(2.0)


def _talkers(**noise):
    """Jitted ``sim(keys (W,), az1 (W,), az2 (W,), gain2) -> (W, F, M, N)``: windows of a
    far-field talker at ``az1`` in diffuse + sensor noise (``noise``: more of
    simulate_frames' noise options, e.g. a machine) plus ``gain2`` times a second talker
    at ``az2``."""

    def one(key, a1, a2, gain2):
        u1 = jnp.stack([jnp.cos(a1), jnp.sin(a1)])
        u2 = jnp.stack([jnp.cos(a2), jnp.sin(a2)])
        x1 = simulate.simulate_frames(
            key, MICS, u1, FS, F, N, snr_db=0.0, field="far", noise="diffuse",
            sensor_noise_db=16.0, **noise,
        )  # fmt: skip
        x2 = simulate.simulate_frames(
            jax.random.fold_in(key, 7), MICS, u2, FS, F, N, snr_db=80.0,
            field="far", noise="white",
        )  # fmt: skip
        return x1 + gain2 * x2

    return jax.jit(jax.vmap(one, in_axes=(0, 0, 0, None)))


@pytest.fixture(scope="module")
def setup():
    eng = make_engine(MICS, GRID, FS, frame=N, field="far")
    kw = {"seconds": 24.0, "seed": 1, "next_sources": 2}  # k_max 3-4: the last repeats
    kw.update(window_frames=(8, F), window_draws=1000)  # the accumulated test at F frames
    det = D.calibrate_detector(MICS, FS, grid=GRID, engine=eng, **kw)
    rng = np.random.default_rng(2)
    az1 = rng.uniform(-math.pi, math.pi, W)
    az2 = az1 + math.radians(60.0)
    keys = jax.random.split(jax.random.PRNGKey(2), W)
    sim = _talkers()
    two = np.asarray(sim(keys, jnp.asarray(az1), jnp.asarray(az2), 1.0))
    one_src = np.asarray(sim(keys, jnp.asarray(az1), jnp.asarray(az2), 0.0))
    return eng, det, az1, az2, two, one_src


def _evidence(setup, frames):
    eng, det = setup[0], setup[1]
    x = frames.reshape(-1, MICS.shape[0], N)
    return E.evidence_from_frames(x, MICS, FS, grid=GRID, engine=eng, detector=det)


def _az_err(u, az):
    d = math.atan2(u[1], u[0]) - az
    return abs(math.degrees((d + math.pi) % (2 * math.pi) - math.pi))


def test_two_sources_60_degrees_apart_are_both_found_within_5_degrees(setup):
    _, _, az1, az2, two, _ = setup
    ev = _evidence(setup, two)
    wins = E.integrate(ev, window_s=F * N / FS, bootstrap=50)
    assert len(wins) == W
    both = stopped = 0
    for w, a1, a2 in zip(wins, az1, az2, strict=True):
        found = S.find_sources(ev, w, k_max=4, bootstrap=50)
        assert all(s.detected and s.region.kind == "interval" for s in found)
        e1 = min((_az_err(s.estimate, a1) for s in found), default=180.0)
        e2 = min((_az_err(s.estimate, a2) for s in found), default=180.0)
        both += e1 <= 5.0 and e2 <= 5.0
        stopped += len(found) == 2
        # each source's region is its own, around its estimate
        for s in found:
            assert s.region.contains(s.estimate) and s.n_detected <= s.n_frames == F
    assert both >= W - 1, both
    assert stopped >= W - 1, stopped


def test_one_source_stops_after_one_and_noise_gives_none(setup):
    _, _, az1, _, _, one_src = setup
    ev = _evidence(setup, one_src)
    counts = []
    for k in range(W):
        found = S.find_sources(ev, (k * F * N / FS, (k + 1) * F * N / FS), k_max=3, bootstrap=50)
        counts.append(len(found))
        assert found and _az_err(found[0].estimate, az1[k]) <= 5.0
    # the stop rule's stated rate: a spurious second source in window_false_alarm = 1 %
    # of windows; 2 or more of 12 would have probability 0.6 % at that rate
    assert sum(c >= 2 for c in counts) <= 1 and sum(c == 1 for c in counts) >= W - 1, counts
    noise = D.noise_frames(MICS, FS, 256, N, seed=9)[:F]  # the calibration's compiled shape
    evn = E.evidence_from_frames(noise, MICS, FS, grid=GRID, engine=setup[0], detector=setup[1])
    assert S.find_sources(evn, (0.0, 1.0), k_max=4) == []


def _accumulated_only(setup, frames):
    """Evidence whose per-frame tests can never pass (no frame detected, infinite
    per-frame thresholds): only the accumulated-window test can report a source."""
    det = setup[1]
    inf = float("inf")
    only = det._replace(
        threshold=inf,
        next_thresholds=(inf,) * len(det.next_thresholds),
        window_thresholds=(inf,) * len(det.window_thresholds),
    )
    ev = _evidence(setup, frames)
    return ev._replace(detector=only, detected=np.zeros_like(ev.detected)), only


def test_the_accumulated_test_alone_finds_two_sources_and_stops(setup):
    """Two free-field sources 60 degrees apart, the per-frame tests switched off: the
    accumulated-window test finds both within 5 degrees and stops at two; one source
    alone gives a spurious second in at most 1 of 12 windows (stated 0.5 %: P(>= 2) is
    0.2 %), and every found source's accumulated score is above its threshold."""
    _, det, az1, az2, two, one_src = setup
    assert det.accumulated_frames == (8, F) and det.accumulated_rate == 0.005
    ev, only = _accumulated_only(setup, two)
    both = stopped = 0
    for k, (a1, a2) in enumerate(zip(az1, az2, strict=True)):
        win = (k * F * N / FS, (k + 1) * F * N / FS)
        found = S.find_sources(ev, win, k_max=4, bootstrap=0)
        e1 = min((_az_err(s.estimate, a1) for s in found), default=180.0)
        e2 = min((_az_err(s.estimate, a2) for s in found), default=180.0)
        both += e1 <= 5.0 and e2 <= 5.0
        stopped += len(found) == 2
        for j, s in enumerate(found):
            assert s.accumulated_score > only.accumulated_threshold(F, j)
            assert s.n_detected == F  # no per-frame detection: the window's valid frames
    assert both >= W - 1 and stopped >= W - 1, (both, stopped)
    ev1, _ = _accumulated_only(setup, one_src)
    counts = [
        len(S.find_sources(ev1, (k * F * N / FS, (k + 1) * F * N / FS), k_max=3, bootstrap=0))
        for k in range(W)
    ]
    assert sum(c >= 2 for c in counts) <= 1 and sum(c == 1 for c in counts) >= W - 1, counts
    # without the accumulated test nothing passes
    plain = ev._replace(detector=only._replace(accumulated_rate=None))
    assert S.find_sources(plain, (0.0, F * N / FS), k_max=2, bootstrap=0) == []


def test_suppression_mask_zeroes_the_lags_around_each_tdoa(setup):
    eng = setup[0]
    u = simulate.direction(math.radians(30.0))[None]
    width = S.default_suppression(_evidence(setup, setup[4][:1]))
    mask = eng.suppression_mask(u, width)
    tau = eng.pair_tdoas(u)[0]
    lag_t = eng.lags * eng.lag_seconds
    for p in range(eng.num_pairs):
        np.testing.assert_array_equal(mask[p] == 0, np.abs(lag_t - tau[p]) <= width)
    assert width == pytest.approx(1.0 / eng.fmax)


def test_further_source_null_is_the_noise_with_random_directions_suppressed(setup):
    """suppressed_scores against the per-frame mask of suppression_mask (the same random
    draws), and the detector's further-source thresholds are its quantiles."""
    eng, det = setup[0], setup[1]
    noise = D.noise_frames(MICS, FS, 256, N, seed=4)[:64]
    _, _, g = D.score_levels(eng, noise, gcc=True)
    got = D.suppressed_scores(eng, g, 2, det.suppress_s, np.random.default_rng(5), "peak")
    rng = np.random.default_rng(5)
    pick = [rng.choice(GRID.shape[0], size=2, replace=False) for _ in range(g.shape[0])]
    masked = np.stack(
        [g[i] * eng.suppression_mask(GRID[j], det.suppress_s) for i, j in enumerate(pick)]
    )
    want = np.max(eng.maps(masked), axis=-1) / eng.num_pairs
    np.testing.assert_allclose(got, want, rtol=1e-6)
    assert len(det.next_thresholds) == 2 and len(det.window_thresholds) == 3
    assert det.window_rate == 0.2 and det.suppress_s == pytest.approx(1.0 / eng.fmax)
    assert (
        det.next_threshold(1) == det.next_thresholds[0] and det.window_threshold(0) < det.threshold
    )
    assert det.next_threshold(5) == det.next_thresholds[-1]
    assert all(w < t for w, t in zip(det.window_thresholds[1:], det.next_thresholds, strict=True))


def test_bad_input_is_named(setup):
    ev = _evidence(setup, setup[4][:1])
    with pytest.raises(ValueError, match="k_max must be an integer >= 1"):
        S.find_sources(ev, (0.0, 1.0), k_max=0)
    with pytest.raises(ValueError, match="k_max must be an integer >= 1"):
        S.find_sources(ev, (0.0, 1.0), k_max=1.5)
    with pytest.raises(ValueError, match="window must be a WindowEstimate or"):
        S.find_sources(ev, "all")
    with pytest.raises(ValueError, match="must have t1 > t0"):
        S.find_sources(ev, (1.0, 0.0))
    with pytest.raises(ValueError, match="holds no whole frame"):
        S.find_sources(ev, (0.0, 0.001))
    with pytest.raises(ValueError, match="suppress_s must be a positive"):
        S.find_sources(ev, (0.0, 1.0), suppress_s=0.0)
    with pytest.raises(ValueError, match="needs a Detector"):
        S.find_sources(ev._replace(detector=None), (0.0, 1.0))
    with pytest.raises(ValueError, match=r"must be above the detector's accumulated_rate"):
        S.find_sources(ev, (0.0, 1.0), window_false_alarm=0.005)
    with pytest.raises(ValueError, match="accumulate must be 'valid' or 'detected'"):
        S.find_sources(ev, (0.0, 1.0), accumulate="all")
    for bad in (0.0, 1.0, -0.2, True, "x"):
        with pytest.raises(ValueError, match=r"relative_stop must be in \(0, 1\) or None"):
            S.find_sources(ev, (0.0, 1.0), relative_stop=bad)


#: a machine 3 m away at 200 degrees (free field), half the noise power; the talkers
#: stay 80 degrees or more from it (a victim within the suppression width of a known
#: interferer is suppressed with it: the documented cost)
MACHINE_AZ = 200.0
MACHINE = 3.0 * np.array([[math.cos(math.radians(MACHINE_AZ)), math.sin(math.radians(MACHINE_AZ))]])


@pytest.fixture(scope="module")
def machine_setup(setup):
    """The site's noise-only recording (24 s) teaches the machine; windows of two talkers
    60 degrees apart (first at -60..60 degrees) and of one talker, over diffuse noise
    plus the machine."""
    eng = setup[0]
    kw = {"noise_sources": MACHINE, "noise_source_fraction": 0.5}
    rec = D.noise_frames(MICS, FS, 750, N, seed=41, **kw)
    det = D.calibrate_detector(
        MICS, FS, grid=GRID, engine=eng, noise=rec.transpose(1, 0, 2).reshape(5, -1),
        next_sources=2, window_frames=(8, F), window_draws=1000, interferers=2,
    )  # fmt: skip
    rng = np.random.default_rng(42)
    az1 = rng.uniform(-math.pi / 3, math.pi / 3, W)
    az2 = az1 + math.radians(60.0)
    keys = jax.random.split(jax.random.PRNGKey(43), W)
    sim = _talkers(**kw)
    two = np.asarray(sim(keys, jnp.asarray(az1), jnp.asarray(az2), 1.0))
    one_src = np.asarray(sim(keys, jnp.asarray(az1), jnp.asarray(az2), 0.0))
    at = jnp.full(W, math.radians(MACHINE_AZ))  # one talker in the machine's direction
    at_machine = np.asarray(sim(keys, at, at, 0.0))
    return eng, det, az1, az2, two, one_src, at_machine, rec


def test_a_victim_in_the_machines_direction_unmasks_it(machine_setup):
    """A talker exactly in a known machine's direction: the window holds more than the
    machine there (Detector.occupied), so the machine is not suppressed in it and the
    talker is found (the louder peak) instead of being suppressed with the machine; in
    windows of talkers elsewhere the machine stays suppressed."""
    eng, det = machine_setup[0], machine_setup[1]
    assert det.occupied_rate == D.OCCUPIED_RATE and len(det.occupied_thresholds) == 2
    ev = _evidence(machine_setup, machine_setup[6])
    found, occupied = 0, 0
    for k in range(W):
        idx = np.arange(k * F, (k + 1) * F)
        occupied += bool(det.occupied(eng, ev.gccs[idx])[0])
        f = S.find_sources(ev, (k * F * N / FS, (k + 1) * F * N / FS), k_max=2, bootstrap=0)
        found += bool(f) and _az_err(f[0].estimate, math.radians(MACHINE_AZ)) <= 5.0
    assert occupied >= W - 1 and found >= W - 1, (occupied, found)
    ev2 = _evidence(machine_setup, machine_setup[4])
    assert not any(det.occupied(eng, ev2.gccs[k * F : (k + 1) * F])[0] for k in range(W))


def test_a_known_interferer_is_never_reported_and_both_talkers_are_found(machine_setup):
    """Two free-field talkers + a machine learned from the site's noise recording: both
    talkers within 5 degrees in >= 11 of 12 windows, the machine never reported; one
    talker alone: a spurious second in at most 1 of 12 windows (stated 1 %: P(>= 2) is
    0.6 %). Without the learned machine (same recording, interferers=0) it is reported."""
    eng, det, az1, az2, two, one_src = machine_setup[:6]
    assert len(det.interferers) >= 1
    assert abs(_az_err(det.interferers[0], math.radians(MACHINE_AZ))) <= 5.0
    both, machine = 0, 0
    ev = _evidence(machine_setup, two)
    for k, (a1, a2) in enumerate(zip(az1, az2, strict=True)):
        found = S.find_sources(ev, (k * F * N / FS, (k + 1) * F * N / FS), k_max=4, bootstrap=0)
        e1 = min((_az_err(s.estimate, a1) for s in found), default=180.0)
        e2 = min((_az_err(s.estimate, a2) for s in found), default=180.0)
        both += e1 <= 5.0 and e2 <= 5.0
        machine += any(_az_err(s.estimate, math.radians(MACHINE_AZ)) <= 10.0 for s in found)
    assert both >= W - 1 and machine == 0, (both, machine)
    ev1 = _evidence(machine_setup, one_src)
    counts = [
        len(S.find_sources(ev1, (k * F * N / FS, (k + 1) * F * N / FS), k_max=3, bootstrap=0))
        for k in range(W)
    ]
    assert sum(c >= 2 for c in counts) <= 1 and sum(c >= 1 for c in counts) >= W - 1, counts
    # the same detector without its interferers (thresholds as calibrated with them
    # suppressed): the machine comes back as a source
    plain = ev1._replace(detector=det._replace(interferers=(), interferer_scores=()))
    hits = sum(
        any(
            _az_err(s.estimate, math.radians(MACHINE_AZ)) <= 10.0
            for s in S.find_sources(plain, (k * F * N / FS, (k + 1) * F * N / FS), bootstrap=0)
        )
        for k in range(W)
    )
    assert hits >= W - 1, hits


def test_a_talker_whose_lobes_the_machines_suppression_cuts_is_found(machine_setup):
    """Two talkers 60 degrees apart, the first 12 degrees from the known machine (its
    suppression covers the first talker's TDOA in about half of the pairs), the relative
    stop off (the accumulated test alone decides, with the per-frame tests): the
    accumulated test's pair normalization (the map divided by the pairs the machine's
    suppression leaves each direction, its nulls calibrated so: the default) finds both
    within 5 degrees in >= 11 of 12 windows and one talker alone gives no spurious second
    in more than 1; the same recording calibrated without it (accumulated_min_pairs=None,
    the plain map as before) finds that talker in at most 8 (measured 12 against 7)."""
    eng, det, rec = machine_setup[0], machine_setup[1], machine_setup[7]
    assert det.accumulated_min_pairs == D.DEFAULT_ACCUMULATED_MIN_PAIRS
    plain = D.calibrate_detector(
        MICS, FS, grid=GRID, engine=eng, noise=rec.transpose(1, 0, 2).reshape(5, -1),
        next_sources=2, window_frames=(8, F), window_draws=1000, interferers=2,
        accumulated_min_pairs=None,
    )  # fmt: skip
    assert plain.accumulated_min_pairs is None and plain.interferers == det.interferers
    az1 = math.radians(MACHINE_AZ + 12.0) + np.random.default_rng(5).uniform(-0.05, 0.05, W)
    az2 = az1 + math.radians(60.0)
    keys = jax.random.split(jax.random.PRNGKey(44), W)
    sim = _talkers(noise_sources=MACHINE, noise_source_fraction=0.5)
    two = np.asarray(sim(keys, jnp.asarray(az1), jnp.asarray(az2), 1.0))
    one_src = np.asarray(sim(keys, jnp.asarray(az1), jnp.asarray(az2), 0.0))
    # the per-frame detection is the same for both detectors (never suppressed)
    ev = _evidence(machine_setup, two)
    ev1 = _evidence(machine_setup, one_src)
    counts = {"normalized": [0, 0], "plain": [0, 0]}
    rule = {"relative_stop": None}
    for k in range(W):
        win = (k * F * N / FS, (k + 1) * F * N / FS)
        for name, d in (("normalized", det), ("plain", plain)):
            f = S.find_sources(ev._replace(detector=d), win, k_max=4, bootstrap=0, **rule)
            e1 = min((_az_err(s.estimate, az1[k]) for s in f), default=180.0)
            e2 = min((_az_err(s.estimate, az2[k]) for s in f), default=180.0)
            counts[name][0] += e1 <= 5.0 and e2 <= 5.0
        counts["normalized"][1] += len(S.find_sources(ev1, win, k_max=4, bootstrap=0, **rule)) >= 2
    assert counts["normalized"][0] >= W - 1 and counts["normalized"][1] <= 1, counts
    assert counts["plain"][0] <= 8, counts


def test_seen_pairs_are_the_pairs_whose_mask_keeps_the_points_lag(setup):
    """seen_pairs against a plain transcription: per pair, the mask at the window lag
    nearest to the point's TDOA; a point every pair masks gets every pair."""
    eng = setup[0]
    width = 1.0 / eng.fmax
    machine = GRID[40]
    mask = eng.suppression_mask(machine[None], width)
    lag_t = eng.lags * eng.lag_seconds
    for g in (GRID[40], GRID[47], GRID[55], GRID[130]):
        tau = eng.pair_tdoas(g[None])[0]
        want = [mask[p, int(np.argmin(np.abs(lag_t - tau[p])))] for p in range(eng.num_pairs)]
        want = np.asarray(want, np.float32) if any(want) else np.ones(eng.num_pairs, np.float32)
        np.testing.assert_array_equal(S.seen_pairs(eng, mask, g), want)
    assert S.seen_pairs(eng, mask, GRID[40]).sum() == eng.num_pairs  # all masked: all pairs
    assert 0 < S.seen_pairs(eng, mask, GRID[47]).sum() < eng.num_pairs


def test_relative_stop_keeps_further_sources_near_the_first_ones_score(machine_setup):
    """relative_stop: every further source reported has an accumulated score of at least
    relative_stop times the first's; a rule stricter than the second talker's ratio stops
    at one; with the rule off the search is the absolute tests' alone (no fewer)."""
    ev = _evidence(machine_setup, machine_setup[4])
    for k in range(4):
        win = (k * F * N / FS, (k + 1) * F * N / FS)
        off = S.find_sources(ev, win, k_max=4, bootstrap=0, relative_stop=None)
        on = S.find_sources(ev, win, k_max=4, bootstrap=0, relative_stop=0.3)
        assert len(on) <= len(off) and len(off) >= 2
        first = on[0].accumulated_score
        assert all(s.accumulated_score >= 0.3 * first for s in on[1:])
        for a, b in zip(on, off, strict=False):  # the same search up to where it stops
            np.testing.assert_array_equal(a.estimate, b.estimate)
        ratio = off[1].accumulated_score / off[0].accumulated_score
        strict = S.find_sources(
            ev, win, k_max=4, bootstrap=0, relative_stop=min(ratio * 1.01, 0.999)
        )
        assert len(strict) == 1


def test_reestimate_mask_is_the_others_suppressed_in_the_pairs_that_resolve_them(setup):
    """reestimate_mask against a plain-numpy transcription: the other sources' lags within
    the width zeroed, and whole pairs where another source's TDOA is within
    REESTIMATE_SEPARATION widths of the source's own (at least REESTIMATE_MIN_PAIRS kept)."""
    eng = setup[0]
    width = 1.0 / eng.fmax
    lag_t = eng.lags * eng.lag_seconds
    for az in ((10.0, 70.0), (10.0, 70.0, 200.0), (0.0, 4.0)):
        pts = np.stack([simulate.direction(math.radians(a)) for a in az])
        tau = eng.pair_tdoas(pts)
        for j in range(len(az)):
            got = S.reestimate_mask(eng, pts, j, width)
            sep = np.min(np.abs(np.delete(tau, j, axis=0) - tau[j]), axis=0)
            keep = sep >= S.REESTIMATE_SEPARATION * width
            if keep.sum() < S.REESTIMATE_MIN_PAIRS:
                keep = np.isin(np.arange(sep.size), np.argsort(-sep)[: S.REESTIMATE_MIN_PAIRS])
            want = np.ones_like(got)
            for k in set(range(len(az))) - {j}:
                want *= np.abs(lag_t[None] - tau[k][:, None]) > width
            want *= keep[:, None]
            np.testing.assert_array_equal(got, want)
            assert int(np.any(got > 0, axis=1).sum()) >= S.REESTIMATE_MIN_PAIRS
    one = S.reestimate_mask(eng, pts[:1], 0, width)
    assert np.all(one == 1.0)
    with pytest.raises(ValueError, match="j must index one of the 2 points"):
        S.reestimate_mask(eng, pts, 2, width)


def test_reestimate_removes_the_searchs_bias_between_two_sources(setup):
    """Two free-field talkers 60 degrees apart (known answer): the search's estimates are
    biased by the other source (the first's map holds the second's lobes, the second's
    lobe is cut by the first's suppression in the pairs where their TDOAs are close);
    re-estimated with the other suppressed in the pairs that resolve them, the mean
    error falls (measured 0.18 -> 0.08 deg here). The stop decisions are the same, and a
    one-source window keeps its estimate exactly."""
    _, _, az1, az2, two, one_src = setup
    ev = _evidence(setup, two)
    err = {False: [], True: []}
    for k, (a1, a2) in enumerate(zip(az1, az2, strict=True)):
        win = (k * F * N / FS, (k + 1) * F * N / FS)
        for re, e in err.items():
            found = S.find_sources(ev, win, k_max=4, bootstrap=0, reestimate=re)
            assert len(found) == 2
            e.append(min(_az_err(s.estimate, a1) for s in found))
            e.append(min(_az_err(s.estimate, a2) for s in found))
    assert max(err[True]) <= 1.0, err[True]
    assert np.mean(err[True]) < 0.7 * np.mean(err[False]), (err[False], err[True])
    ev1 = _evidence(setup, one_src)
    a = S.find_sources(ev1, (0.0, F * N / FS), bootstrap=0, reestimate=True)
    b = S.find_sources(ev1, (0.0, F * N / FS), bootstrap=0, reestimate=False)
    assert len(a) == len(b) == 1
    np.testing.assert_array_equal(a[0].estimate, b[0].estimate)
    with pytest.raises(ValueError, match="reestimate must be True or False"):
        S.find_sources(ev1, (0.0, 1.0), reestimate="yes")
