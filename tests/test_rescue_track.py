"""Tracks (vinejax.rescue.track): assignment, chi-square gates, the Kalman filters against a
plain-numpy transcription, wrap at +-180 deg, the sphere, crossings, births and deaths, bad
input, and a source moving at 1 m/s around the array at 2 m in free-field simulation."""

from __future__ import annotations

import functools
import itertools

import numpy as np
import pytest

from vinejax.rescue.track import ADAPTIVE_FAR, Tracker, assign, chi2_quantile, wrap_angle

FS = 44100
N = 2048


# ----------------------------------------------------------------------------
# assignment and gates
# ----------------------------------------------------------------------------


def _brute(c):
    """Most finite pairs, then least total cost, by trying every permutation."""
    t, k = c.shape
    best = (0, 0.0)
    for perm in itertools.permutations(range(max(t, k))):
        pairs = [(i, perm[i]) for i in range(t) if perm[i] < k and np.isfinite(c[i, perm[i]])]
        key = (-len(pairs), sum(c[i, j] for i, j in pairs))
        if key < best:
            best = key
    return best


def test_hungarian_is_optimal_with_forbidden_pairs():
    rng = np.random.default_rng(0)
    for _ in range(150):
        t, k = rng.integers(1, 6, 2)
        c = rng.random((t, k)) * 10 - 2
        c[rng.random((t, k)) < 0.35] = np.inf
        pairs = assign(c)
        assert len({i for i, _ in pairs}) == len(pairs) == len({j for _, j in pairs})
        assert all(np.isfinite(c[i, j]) for i, j in pairs)
        got = (-len(pairs), sum(c[i, j] for i, j in pairs))
        want = _brute(c)
        assert got[0] == want[0] and got[1] == pytest.approx(want[1], abs=1e-9)


def test_nearest_is_greedy_and_can_be_worse():
    c = np.array([[1.0, 2.0], [1.5, 10.0]])
    assert assign(c, "nearest") == [(0, 0), (1, 1)]  # takes the cheapest pair first
    assert assign(c, "hungarian") == [(0, 1), (1, 0)]  # total 3.5 < 11
    assert assign(np.full((2, 3), np.inf)) == []
    with pytest.raises(ValueError, match="method"):
        assign(c, "jpda")


def test_chi2_quantile():
    # scipy.stats.chi2.ppf(0.99, [1, 2, 3]) and ppf(0.9, 3)
    assert chi2_quantile(0.99, 1) == pytest.approx(6.634896601021214, rel=1e-9)
    assert chi2_quantile(0.99, 2) == pytest.approx(9.210340371976184, rel=1e-12)
    assert chi2_quantile(0.99, 3) == pytest.approx(11.344866730144373, rel=1e-9)
    assert chi2_quantile(0.9, 3) == pytest.approx(6.251388631170325, rel=1e-9)
    for bad in (0.0, 1.0, -0.5):
        with pytest.raises(ValueError, match="prob"):
            chi2_quantile(bad, 2)


def test_wrap_angle():
    np.testing.assert_allclose(wrap_angle(np.array([np.pi, -np.pi, 3 * np.pi, 0.1])),
                               [np.pi, np.pi, np.pi, 0.1])  # fmt: skip
    assert wrap_angle(-np.pi) == np.pi and wrap_angle(7.0) == pytest.approx(7.0 - 2 * np.pi)


# ----------------------------------------------------------------------------
# filters against a textbook transcription
# ----------------------------------------------------------------------------


def _numpy_kalman(times, z, q, r, s0):
    """Textbook constant-velocity Kalman filter on one axis group (numpy, no tracker code)."""
    d = z.shape[1]
    x = np.concatenate([z[0], np.zeros(d)])
    p = np.diag([r**2] * d + [s0**2] * d)
    out = [(x.copy(), p.copy())]
    for k in range(1, len(times)):
        dt = times[k] - times[k - 1]
        f = np.eye(2 * d)
        f[:d, d:] = dt * np.eye(d)
        qm = np.zeros((2 * d, 2 * d))
        qm[:d, :d] = q * dt**3 / 3 * np.eye(d)
        qm[:d, d:] = qm[d:, :d] = q * dt**2 / 2 * np.eye(d)
        qm[d:, d:] = q * dt * np.eye(d)
        x = f @ x
        p = f @ p @ f.T + qm
        h = np.hstack([np.eye(d), np.zeros((d, d))])
        s = h @ p @ h.T + r**2 * np.eye(d)
        kg = p @ h.T @ np.linalg.inv(s)
        x = x + kg @ (z[k] - h @ x)
        p = (np.eye(2 * d) - kg @ h) @ p
        out.append((x.copy(), p.copy()))
    return out


@pytest.mark.parametrize("dim", [2, 3])
def test_near_field_matches_numpy_kalman(dim):
    rng = np.random.default_rng(dim)
    times = np.cumsum(rng.uniform(0.02, 0.08, 60))  # uneven steps
    truth = np.array([0.3, -0.2, 0.5][:dim]) + np.outer(times, [0.8, 0.4, -0.3][:dim])
    z = truth + rng.normal(0, 0.05, truth.shape)
    q, r, s0 = 0.05, 0.05, 1.5
    # a wide gate: every detection feeds the one track, as in the transcription
    tr = Tracker("near", birth_n=1, process_noise=q, measurement_noise=r, initial_speed=s0,
                 gate=1 - 1e-9)  # fmt: skip
    ref = _numpy_kalman(times, z, q, r, s0)
    for k, t in enumerate(times):
        (track,) = tr.update(t, z[k : k + 1])
        x, p = ref[k]
        np.testing.assert_allclose(track.position, x[:dim], atol=1e-10)
        np.testing.assert_allclose(track.velocity, x[dim:], atol=1e-9)
        np.testing.assert_allclose(track.covariance, p, atol=1e-12)
        assert track.id == 1 and track.hits == k + 1 and tr.last_ids.tolist() == [1]
    np.testing.assert_allclose(track.velocity, [0.8, 0.4, -0.3][:dim], atol=0.15)


def test_circle_wraps_at_180_and_matches_unwrapped_kalman():
    rng = np.random.default_rng(1)
    times = np.arange(200) * 0.05
    rate = -1.3  # rad/s: crosses +-180 deg about twice (clockwise)
    az = 2.9 + rate * times
    meas = az + rng.normal(0, 0.03, az.shape)
    q, r, s0 = 0.5, 0.03, 1.0
    tr = Tracker("far", birth_n=1, process_noise=q, measurement_noise=r, initial_speed=s0,
                 gate=1 - 1e-9)  # fmt: skip
    ref = _numpy_kalman(times, meas[:, None], q, r, s0)  # on the unwrapped angle
    for k, t in enumerate(times):
        (track,) = tr.update(t, [[np.cos(meas[k]), np.sin(meas[k])]])
        x, p = ref[k]
        assert wrap_angle(np.arctan2(track.position[1], track.position[0]) - x[0]) == (
            pytest.approx(0.0, abs=1e-9)
        )
        np.testing.assert_allclose(track.covariance, p, atol=1e-12)
        tangent = np.array([-track.position[1], track.position[0]])
        assert track.velocity @ tangent == pytest.approx(x[1], abs=1e-9)
    assert track.hits == len(times)  # never lost at the wrap: one track throughout
    assert np.sum(np.abs(np.diff(np.unwrap(az))) > np.pi) == 0 and az[-1] < -np.pi


def test_sphere_tracks_a_great_circle():
    rng = np.random.default_rng(2)
    axis = np.array([0.3, -0.5, 0.8])
    axis /= np.linalg.norm(axis)
    a = np.cross(axis, [1.0, 0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(axis, a)
    times = np.arange(150) * 0.05
    rate = 0.6  # rad/s along the great circle
    truth = np.cos(rate * times)[:, None] * a + np.sin(rate * times)[:, None] * b
    z = truth + rng.normal(0, 0.04, truth.shape)
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    tr = Tracker("far", measurement_noise=0.04, process_noise=0.05)
    raw, trk = [], []
    for k, t in enumerate(times):
        tracks = tr.update(t, z[k : k + 1])
        if k >= 30:
            (track,) = tracks
            assert np.linalg.norm(track.position) == pytest.approx(1.0, abs=1e-12)
            assert track.basis.shape == (2, 3)
            np.testing.assert_allclose(track.basis @ track.position, 0, atol=1e-12)
            raw.append(np.arccos(np.clip(z[k] @ truth[k], -1, 1)))
            trk.append(np.arccos(np.clip(track.position @ truth[k], -1, 1)))
    assert np.mean(trk) < 0.6 * np.mean(raw)
    # velocity: tangent, with the true rate and direction (d truth / dt)
    vt = rate * (-np.sin(rate * times[-1]) * a + np.cos(rate * times[-1]) * b)
    np.testing.assert_allclose(track.velocity, vt, atol=0.15)


def test_sphere_on_the_equator_equals_the_circle_filter():
    """Along a great circle the tangent-plane filter is the circle's filter (embedded)."""
    rng = np.random.default_rng(6)
    times = np.cumsum(rng.uniform(0.03, 0.07, 120))
    az = -2.5 - 0.9 * times + rng.normal(0, 0.02, times.shape)  # crosses -180 deg
    kw = dict(birth_n=1, measurement_noise=0.02, gate=1 - 1e-9)
    circle, sphere = Tracker("far", **kw), Tracker("far", **kw)
    for k, t in enumerate(times):
        u = np.array([np.cos(az[k]), np.sin(az[k])])
        (c,) = circle.update(t, u[None])
        (s,) = sphere.update(t, np.append(u, 0.0)[None])
        np.testing.assert_allclose(s.position, np.append(c.position, 0.0), atol=1e-9)
        np.testing.assert_allclose(s.velocity, np.append(c.velocity, 0.0), atol=1e-9)
        along = np.array([-c.position[1], c.position[0], 0.0])
        assert along @ s.position_covariance @ along == pytest.approx(c.covariance[0, 0])
    assert sphere.space == "sphere" and circle.space == "circle"


def test_constant_velocity_error_shrinks_vs_raw():
    rng = np.random.default_rng(3)
    times = np.arange(300) * 0.046
    truth = np.array([-1.0, 0.5]) + np.outer(times, [0.5, -0.2])
    z = truth + rng.normal(0, 0.15, truth.shape)
    tr = Tracker("near")  # defaults
    err_raw, err_trk = [], []
    for k, t in enumerate(times):
        tracks = tr.update(t, z[k : k + 1])
        if k >= 20:
            err_raw.append(np.linalg.norm(z[k] - truth[k]))
            err_trk.append(np.linalg.norm(tracks[0].position - truth[k]))
    assert len(tracks) == 1 and tracks[0].id == 1
    assert np.mean(err_trk) < 0.7 * np.mean(err_raw)  # 0.51x measured


@pytest.mark.parametrize("assignment", ["hungarian", "nearest"])
def test_crossing_targets_keep_their_ids(assignment):
    """Two targets cross at right angles through the same point at the same time (the hard
    case: for a few frames they are closer than the noise); with a process noise that suits
    constant-velocity targets, each keeps its id past the crossing."""
    times = np.arange(120) * 0.05  # they meet at t = 3 s
    a = np.stack([-1.5 + 0.5 * times, 0 * times], 1)
    b = np.stack([0 * times, -1.5 + 0.5 * times], 1)
    for seed in range(4):
        rng = np.random.default_rng(seed)
        tr = Tracker("near", measurement_noise=0.02, process_noise=0.01, assignment=assignment)
        ids = []
        for t, pa, pb in zip(times, a, b, strict=True):
            order = rng.permutation(2)  # detections come in any order
            dets = np.stack([pa, pb])[order] + rng.normal(0, 0.02, (2, 2))
            tr.update(t, dets)
            ids.append(tr.last_ids[np.argsort(order)])  # (id of a, id of b)
        ids = np.array(ids)
        first, last = ids[10], ids[-1]
        assert first[0] != first[1] and min(first) > 0
        np.testing.assert_array_equal(last, first)  # no persistent swap
        assert np.sum(np.any((ids[10:] != first) & (ids[10:] > 0), axis=1)) <= 3
        assert len(tr.tracks()) == 2


def test_birth_after_n_hits_death_after_silence_and_clutter_dies():
    tr = Tracker("near", birth_n=3, death_s=1.0, tentative_s=0.3, max_sigma=100.0)
    p = np.array([[0.5, 0.5]])
    assert tr.update(0.0, p) == [] and tr.last_ids.tolist() == [-1]
    assert tr.update(0.1, p) == []
    (track,) = tr.update(0.2, p)  # third hit: confirmed
    assert track.id == 1 and track.active and track.hits == 3 and tr.last_ids.tolist() == [1]
    assert len(tr.update(1.2, None)) == 1  # silent 1.0 s: still alive (coasting)
    assert tr.update(1.25, np.zeros((0, 2))) == []  # silent > death_s: dead
    # isolated clutter far apart never confirms and is dropped after tentative_s
    rng = np.random.default_rng(5)
    for k in range(40):
        tr.update(2.0 + 0.1 * k, rng.uniform(-20, 20, (1, 2)))
        assert tr.tracks() == []
    assert len(tr.tracks(include_tentative=True)) <= 4
    # a new target gets the next id
    for k in range(3):
        out = tr.update(10.0 + 0.1 * k, p)
    assert [x.id for x in out] == [2]
    # a coasting track also dies when its position uncertainty passes max_sigma
    tr = Tracker("near", birth_n=1, death_s=100.0, max_sigma=0.5)
    tr.update(0.0, p)
    for t in np.arange(1, 200) * 0.05:
        (track,) = tr.update(t, None) or (None,)
        if track is None:
            break
        sigma = np.sqrt(np.linalg.eigvalsh(track.position_covariance)[-1])
        assert sigma <= 0.5
    assert tr.tracks() == [] and 0.2 < t < 5.0


def test_history_and_primary():
    tr = Tracker("far", keep_history=True, death_s=0.5, max_sigma=3.0)
    seen = []
    for k in range(10):
        t = 0.1 * k
        u = np.array([[np.cos(0.3 * t), np.sin(0.3 * t)]])
        tracks = tr.update(t, np.vstack([u, [[-1.0, 0.0]]]) if k < 3 else u)
        seen += [(t, x.position) for x in tracks if x.id == 1]
    assert tr.primary().id == 1  # the most hits (the other one was short)
    times, pos = tr.history(1)
    assert times[0] == 0.0 and times.shape == (10,) and pos.shape == (10, 2)
    np.testing.assert_allclose(pos[2:], np.stack([p for _, p in seen]), atol=1e-12)
    tr.update(5.0, None)  # both die; histories stay
    assert tr.primary() is None and tr.history(1)[0].shape == (10,)
    assert tr.history(2)[0].shape == (3 + 5,)  # 3 hits, then coasting to t = 0.7 s (death)
    with pytest.raises(ValueError, match="no confirmed track"):
        tr.history(7)
    with pytest.raises(ValueError, match="keep_history"):
        Tracker("near").history(1)


def test_far_field_needs_directions_and_other_bad_input():
    tr = Tracker("far")
    with pytest.raises(ValueError, match="unit direction vectors"):
        tr.update(0.0, [[2.0, 0.0]])  # a position given to a far-field tracker
    for kw, match in [
        (dict(gate=-0.5), "gate"),
        (dict(gate=1.5), "gate"),
        (dict(gate=9.2), "gate"),
        (dict(birth_n=0), "birth_n"),
        (dict(death_s=-1.0), "death_s"),
        (dict(max_sigma=0.0), "max_sigma"),
        (dict(primary_s=-2.0), "primary_s"),
        (dict(tentative_s=0.0), "tentative_s"),
        (dict(process_noise=float("nan")), "process_noise"),
        (dict(measurement_noise=-0.1), "measurement_noise"),
        (dict(max_distance=0.0), "max_distance"),
        (dict(assignment="jpda"), "assignment"),
        (dict(dim=4), "dim"),
    ]:
        with pytest.raises(ValueError, match=match):
            Tracker("near", **kw)
    with pytest.raises(ValueError, match="field"):
        Tracker("mid")
    tr = Tracker("near")
    tr.update(1.0, [[0.0, 0.0]])
    with pytest.raises(ValueError, match="back in time"):
        tr.update(0.5, [[0.0, 0.0]])
    with pytest.raises(ValueError, match="finite"):
        tr.update(2.0, [[np.nan, 0.0]])
    with pytest.raises(ValueError, match=r"\(K, 2\)"):
        tr.update(2.0, [[0.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="covariances"):
        tr.update(2.0, [[0.0, 0.0]], covariances=np.eye(2))
    with pytest.raises(ValueError, match="positive semi-definite"):
        tr.update(2.0, [[0.0, 0.0]], covariances=-np.eye(2)[None])
    with pytest.raises(ValueError, match="scores"):
        tr.update(2.0, [[0.0, 0.0]], scores=[1.0, 2.0])
    with pytest.raises(ValueError, match="t must be finite"):
        tr.update(float("inf"), None)


def test_covariances_weigh_detections():
    """A detection with a large covariance moves the track less than a sharp one."""
    moves = []
    for var in (1e-4, 1.0):
        tr = Tracker("near", birth_n=1, measurement_noise=0.1)
        tr.update(0.0, [[0.0, 0.0]])
        (track,) = tr.update(0.01, [[0.2, 0.0]], covariances=[var * np.eye(2)], scores=[3.0])
        moves.append(track.position[0])
        assert track.score == 3.0
    assert moves[0] > 0.15 > 0.02 > moves[1] > 0
    # (K,) variances are isotropic covariances; on the circle the tangent part is used
    for cov in ([0.01], [0.01 * np.eye(2)]):
        tr = Tracker("far", birth_n=1)
        tr.update(0.0, [[1.0, 0.0]], covariances=cov)
        assert tr.tracks()[0].covariance[0, 0] == pytest.approx(0.01)
    with pytest.raises(ValueError, match="variances"):
        tr.update(1.0, [[1.0, 0.0]], covariances=[-1.0])
    tr = Tracker("far", birth_n=1)  # the sphere: the tangent-plane part of a 3-D covariance
    tr.update(0.0, [[0.0, 0.6, 0.8]], covariances=[np.diag([0.01, 0.02, 0.03])])
    (track,) = tr.tracks()
    e = track.basis
    np.testing.assert_allclose(track.covariance[:2, :2], e @ np.diag([0.01, 0.02, 0.03]) @ e.T)
    np.testing.assert_allclose(track.position_covariance @ track.position, 0, atol=1e-12)


# ----------------------------------------------------------------------------
# the number, free field: 1 m/s around the array at 2 m
# ----------------------------------------------------------------------------


@functools.lru_cache(maxsize=2)
def _moving_source_signals(seconds: float, snr_db: float, seed: int, noise: str = "white"):
    """``(t (n,), phi (n,), mics (5, 2), frames (n, 5, N))``: a point source at 1 m/s on a
    2 m circle around the paper's circle, free field, one simulated frame per hop."""
    import jax

    from vinejax.simulate import simulate_frames

    az = np.deg2rad(72.0 * np.arange(5))  # the paper's circle, r = 0.33 m
    mics = 0.33 * np.stack([np.cos(az), np.sin(az)], axis=1)
    n = int(seconds * FS / N)
    t = np.arange(n) * N / FS
    phi = 0.5 * t  # 1 m/s on a 2 m circle around the array: 0.5 rad/s
    src = 2.0 * np.stack([np.cos(phi), np.sin(phi)], 1)  # a point source (near field)
    one = lambda k, s: simulate_frames(k, mics, s, FS, 1, N, snr_db=snr_db, noise=noise)[0]  # noqa: E731
    sim = jax.jit(jax.vmap(one))
    keys = jax.random.split(jax.random.PRNGKey(seed), n)
    return t, phi, mics, np.asarray(sim(keys, src))


def _moving_source_frames(seconds: float, snr_db: float, seed: int, noise: str = "white"):
    from vinejax.grids import azimuth_grid, azimuth_of
    from vinejax.srp import localize_frames

    t, phi, mics, frames = _moving_source_signals(seconds, snr_db, seed, noise)
    est = localize_frames(frames, mics, azimuth_grid(1.0), FS, field="far", method="fast")
    return t, phi, np.asarray(est.estimate, np.float64), np.asarray(est.valid), azimuth_of


def test_moving_source_track_error_and_switches():
    """1 m/s around the array at 2 m, free field with white noise at -10 dB (per-frame SRP
    errors with ~20 % outliers): the primary track's mean angular error is at most 0.7x the
    per-frame mean error, with at most one switch of the primary track's id (20 s here;
    benchmarks/bench_track.py runs 60 s at several SNRs and noise fields)."""
    from vinejax.metrics import azimuth_error

    t, phi, est, valid, azimuth_of = _moving_source_frames(20.0, -10.0, seed=7)
    per_frame = np.degrees(azimuth_error(azimuth_of(est[valid]), phi[valid])).mean()
    tr = Tracker("far")
    err, ids = [], []
    for k in range(len(t)):
        tracks = tr.update(t[k], est[k : k + 1] if valid[k] else None)
        if tracks:
            primary = max(tracks, key=lambda x: x.hits)
            err.append(np.degrees(azimuth_error(azimuth_of(primary.position), phi[k])))
            ids.append(primary.id)
    switches = int(np.sum(np.diff(ids) != 0))
    assert len(err) >= 0.98 * len(t)
    assert per_frame > 5.0  # the frames do have outliers at this SNR
    assert np.mean(err) <= 0.7 * per_frame, (np.mean(err), per_frame)
    assert switches <= 1


# ----------------------------------------------------------------------------
# the smoother, coasting through pauses, deaths, two sources (issue 15, T3)
# ----------------------------------------------------------------------------


def _numpy_kalman_moments(times, z, q, r, s0):
    """The textbook filter of _numpy_kalman, keeping the predicted and filtered moments."""
    d = z.shape[1]
    x = np.concatenate([z[0], np.zeros(d)])
    p = np.diag([r**2] * d + [s0**2] * d)
    xf, pf, xp, pp, fs = [x.copy()], [p.copy()], [x.copy()], [p.copy()], [np.eye(2 * d)]
    h = np.hstack([np.eye(d), np.zeros((d, d))])
    for k in range(1, len(times)):
        dt = times[k] - times[k - 1]
        f = np.eye(2 * d)
        f[:d, d:] = dt * np.eye(d)
        qm = np.block([[q * dt**3 / 3 * np.eye(d), q * dt**2 / 2 * np.eye(d)],
                       [q * dt**2 / 2 * np.eye(d), q * dt * np.eye(d)]])  # fmt: skip
        x, p = f @ x, f @ p @ f.T + qm
        xp.append(x.copy()), pp.append(p.copy()), fs.append(f)
        if np.all(np.isfinite(z[k])):  # NaN row: no detection, the filter coasts
            kg = p @ h.T @ np.linalg.inv(h @ p @ h.T + r**2 * np.eye(d))
            x, p = x + kg @ (z[k] - h @ x), (np.eye(2 * d) - kg @ h) @ p
        xf.append(x.copy()), pf.append(p.copy())
    return xf, pf, xp, pp, fs


def _numpy_rts(xf, pf, xp, pp, fs, wrap=False):
    """Textbook Rauch-Tung-Striebel backward pass (numpy, no tracker code)."""
    xs, ps = [None] * len(xf), [None] * len(xf)
    xs[-1], ps[-1] = xf[-1], pf[-1]
    for k in range(len(xf) - 2, -1, -1):
        g = pf[k] @ fs[k + 1].T @ np.linalg.inv(pp[k + 1])
        xs[k] = xf[k] + g @ (xs[k + 1] - xp[k + 1])
        ps[k] = pf[k] + g @ (ps[k + 1] - pp[k + 1]) @ g.T
    return xs, ps


def test_smoother_matches_numpy_rts_near_field_with_gaps():
    rng = np.random.default_rng(11)
    times = np.cumsum(rng.uniform(0.02, 0.08, 80))
    truth = np.array([0.3, -0.2]) + np.outer(times, [0.6, -0.3])
    z = truth + rng.normal(0, 0.05, truth.shape)
    z[[20, 21, 22, 50, 60, 79]] = np.nan  # coasting steps, the last one included
    q, r, s0 = 0.2, 0.05, 1.5
    tr = Tracker("near", birth_n=1, process_noise=q, measurement_noise=r, initial_speed=s0,
                 gate=1 - 1e-9, keep_history=True)  # fmt: skip
    for k, t in enumerate(times):
        tr.update(t, None if np.isnan(z[k, 0]) else z[k : k + 1])
    xs, ps = _numpy_rts(*_numpy_kalman_moments(times, z, q, r, s0))
    path = tr.smoothed(1)
    np.testing.assert_allclose(path.times, times)
    np.testing.assert_allclose(path.positions, np.stack(xs)[:, :2], atol=1e-10)
    np.testing.assert_allclose(path.velocities, np.stack(xs)[:, 2:], atol=1e-9)
    np.testing.assert_allclose(path.position_covariances, np.stack(ps)[:, :2, :2], atol=1e-12)
    # the smoother uses the later detections too: closer to the truth than the filter
    _, filtered = tr.history(1)
    ok = ~np.isnan(z[:, 0])
    err_f = np.linalg.norm(filtered - truth, axis=1)[ok].mean()
    err_s = np.linalg.norm(path.positions - truth, axis=1)[ok].mean()
    assert err_s < 0.8 * err_f
    with pytest.raises(ValueError, match="keep_history"):
        Tracker("near").smoothed(1)
    with pytest.raises(ValueError, match="no confirmed track"):
        tr.smoothed(5)


def test_smoother_on_the_circle_and_the_sphere_matches_unwrapped_rts():
    """Across +-180 degrees the circle's smoother is the unwrapped RTS; on the equator the
    sphere's tangent-plane smoother is the circle's."""
    rng = np.random.default_rng(12)
    times = np.arange(120) * 0.05
    az = 2.8 + 0.9 * times + rng.normal(0, 0.02, times.shape)  # crosses +180 degrees
    q, r, s0 = 0.3, 0.02, 1.0
    kw = dict(birth_n=1, process_noise=q, measurement_noise=r, initial_speed=s0,
              gate=1 - 1e-9, keep_history=True)  # fmt: skip
    circle, sphere = Tracker("far", **kw), Tracker("far", **kw)
    for k, t in enumerate(times):
        u = np.array([np.cos(az[k]), np.sin(az[k])])
        circle.update(t, u[None])
        sphere.update(t, np.append(u, 0.0)[None])
    xs, ps = _numpy_rts(*_numpy_kalman_moments(times, az[:, None], q, r, s0))
    c, s = circle.smoothed(1), sphere.smoothed(1)
    got = np.unwrap(np.arctan2(c.positions[:, 1], c.positions[:, 0]))
    want = np.stack(xs)[:, 0]
    np.testing.assert_allclose(got - 2 * np.pi * np.round((got[0] - want[0]) / (2 * np.pi)),
                               want, atol=1e-9)  # fmt: skip
    tangent = np.stack([-c.positions[:, 1], c.positions[:, 0]], 1)
    np.testing.assert_allclose(np.sum(c.velocities * tangent, 1), np.stack(xs)[:, 1], atol=1e-8)
    np.testing.assert_allclose(np.einsum("ki,kij,kj->k", tangent, c.position_covariances,
                                         tangent), np.stack(ps)[:, 0, 0], atol=1e-12)  # fmt: skip
    np.testing.assert_allclose(s.positions[:, :2], c.positions, atol=1e-8)
    np.testing.assert_allclose(s.positions[:, 2], 0.0, atol=1e-12)
    np.testing.assert_allclose(s.velocities[:, :2], c.velocities, atol=1e-7)


def test_fixed_lag_smoother_matches_numpy_and_spans_filter_to_rts():
    """smoothed(id, lag=L): each state is the textbook RTS pass over the moments up to L s
    after it (numpy, gaps included); lag 0 is the filter, a lag past the track's end the
    fixed-interval smoother; lagged() is the latest such state; bad lags are refused."""
    rng = np.random.default_rng(13)
    times = np.cumsum(rng.uniform(0.02, 0.08, 60))
    truth = np.array([0.3, -0.2]) + np.outer(times, [0.6, -0.3])
    z = truth + rng.normal(0, 0.05, truth.shape)
    z[[10, 11, 30, 59]] = np.nan  # coasting steps, the last one included
    q, r, s0 = 0.2, 0.05, 1.5
    tr = Tracker("near", birth_n=1, process_noise=q, measurement_noise=r, initial_speed=s0,
                 gate=1 - 1e-9, keep_history=True)  # fmt: skip
    for k, t in enumerate(times):
        tr.update(t, None if np.isnan(z[k, 0]) else z[k : k + 1])
    moments = _numpy_kalman_moments(times, z, q, r, s0)
    lag = 0.2
    want = []
    for k in range(len(times)):
        m = int(np.searchsorted(times, times[k] + lag, side="right"))  # moments up to t_k + L
        want.append(_numpy_rts(*(a[:m] for a in moments))[0][k])
    path = tr.smoothed(1, lag=lag)
    np.testing.assert_allclose(path.times, times)
    np.testing.assert_allclose(path.positions, np.stack(want)[:, :2], atol=1e-10)
    np.testing.assert_allclose(path.velocities, np.stack(want)[:, 2:], atol=1e-9)
    np.testing.assert_allclose(tr.smoothed(1, lag=0).positions, tr.history(1)[1], atol=1e-12)
    np.testing.assert_allclose(tr.smoothed(1, lag=1e3).positions, tr.smoothed(1).positions)
    # lagged: the last state at least L before the last update, smoothed with every
    # detection since (here the end of the track: the fixed-interval state)
    last = tr.lagged(1, lag)
    k = int(np.searchsorted(times, times[-1] - lag, side="right")) - 1
    assert last.times.tolist() == [times[k]]
    np.testing.assert_allclose(last.positions[0], _numpy_rts(*moments)[0][k][:2], atol=1e-10)
    assert tr.lagged(1, 1e3).times.size == 0  # the track is younger than the lag
    # between the filter and the smoother on the constant-velocity truth
    ok = ~np.isnan(z[:, 0])
    err = {L: np.linalg.norm(tr.smoothed(1, lag=L).positions - truth, axis=1)[ok].mean()
           for L in (0.0, lag, None)}  # fmt: skip
    assert err[None] < err[lag] < 0.9 * err[0.0]
    for bad in (-0.1, float("nan"), "soon", None):
        with pytest.raises(ValueError, match="lag must be a delay in seconds"):
            tr.lagged(1, bad)
    with pytest.raises(ValueError, match="lag must be a delay in seconds"):
        tr.smoothed(1, lag=-1.0)
    with pytest.raises(ValueError, match="keep_history"):
        Tracker("far").lagged(1, 0.1)


def test_bounded_history_gives_the_same_live_lagged_reading():
    """history_s keeps a live stream's memory bounded and lagged() unchanged: at every update
    the lagged state equals the one of a tracker that keeps everything (circle, 200 steps)."""
    rng = np.random.default_rng(14)
    times = np.arange(200) * 0.05
    az = 3.0 + 0.5 * times + rng.normal(0, 0.01, times.shape)  # crosses +180 degrees
    full = Tracker("far", keep_history=True)
    bounded = Tracker("far", keep_history=True, history_s=0.5)
    for k, t in enumerate(times):
        z = np.array([[np.cos(az[k]), np.sin(az[k])]])
        full.update(t, z)
        bounded.update(t, z)
        if k >= 10:
            a, b = full.lagged(1, 0.2), bounded.lagged(1, 0.2)
            np.testing.assert_array_equal(a.times, b.times)
            np.testing.assert_allclose(b.positions, a.positions, atol=1e-12)
            np.testing.assert_allclose(b.position_covariances, a.position_covariances, atol=1e-15)
    kept = bounded.history(1)[0]
    assert kept[0] >= times[-1] - 0.5 - 1e-9 and kept.size <= 11
    assert full.history(1)[0].size == 200
    with pytest.raises(ValueError, match="history_s needs keep_history"):
        Tracker("far", history_s=1.0)
    with pytest.raises(ValueError, match="history_s must be"):
        Tracker("far", keep_history=True, history_s=-1.0)


def test_live_stream_gives_the_fixed_lag_reading():
    """StreamingLocalizer(track_lag=0.1): each estimate carries the primary track's state 3
    frames (0.14 s, the latest at least 0.1 s) back, smoothed with the frames since; on the
    moving source at -10 dB it is closer to the source than the filtered reading at the
    same frames. Bad track_lag input is refused."""
    from vinejax.metrics import azimuth_error
    from vinejax.stream import StreamingLocalizer

    t, phi, mics, frames = _moving_source_signals(20.0, -10.0, 7)
    stream = StreamingLocalizer(mics, FS, field="far", track_lag=0.1)
    out = stream.push(np.concatenate(list(frames), axis=1), 0)
    assert stream.tracker.history_s == 1.1 and len(out) == len(t)
    lag_t = np.array([o.lagged_time_s for o in out])
    ok = np.isfinite(lag_t)
    assert ok.mean() > 0.95 and all(
        (o.lagged is None) == (not k) for o, k in zip(out, ok, strict=True)
    )
    back = np.searchsorted(t, lag_t[ok])  # the frame each lagged state belongs to
    np.testing.assert_allclose(t[np.flatnonzero(ok)] - t[back], 3 * N / FS)
    lagged = np.stack([o.lagged for o in out if o.lagged is not None])
    filtered = np.stack([out[i].smoothed for i in back])

    def err(u):
        return np.degrees(azimuth_error(np.arctan2(u[:, 1], u[:, 0]), phi[back])).mean()

    assert err(lagged) < 0.85 * err(filtered), (err(lagged), err(filtered))
    for bad in (-0.1, float("inf"), "0.1", True):
        with pytest.raises(ValueError, match="track_lag must be a delay"):
            StreamingLocalizer(mics, FS, field="far", track_lag=bad)
    with pytest.raises(ValueError, match="track_lag needs the Kalman tracker"):
        StreamingLocalizer(mics, FS, field="far", track_lag=0.1, tracker=False)
    with pytest.raises(ValueError, match="keep_history=True"):
        StreamingLocalizer(mics, FS, field="far", track_lag=0.1, tracker=Tracker("far"))


def test_score_noise_weighs_weak_frames_down():
    """Tracker(score_noise=threshold): a detection scoring s below the threshold gets the
    measurement sd ``measurement_noise * threshold / s`` (the same filter as passing those
    variances), so runs of weak-score reflections 10-40 deg off (as in rooms: frames
    detected only by the level's rise) no longer make the primary track switch (3 -> 0);
    NaN scores keep the default; bad input."""
    rng = np.random.default_rng(15)
    times = np.arange(600) * 0.05
    truth = 0.5 * times
    off, weak = np.zeros(times.size), np.zeros(times.size, bool)
    for start in rng.choice(times.size - 6, 40, replace=False):  # runs of 4 weak frames
        weak[start : start + 4] = True
        off[start : start + 4] = rng.choice([-1, 1]) * np.radians(rng.uniform(10, 40))
    az = truth + np.where(weak, off, rng.normal(0, np.radians(2.0), times.size))
    z = np.stack([np.cos(az), np.sin(az)], 1)
    score = np.where(weak, rng.uniform(0.05, 0.12, times.size), rng.uniform(0.25, 0.4, times.size))
    thr, r = 0.21, Tracker("far").measurement_noise

    def run(**kw):
        tr = Tracker("far", **kw)
        err, ids = [], []
        for k, t in enumerate(times):
            tr.update(t, z[k : k + 1], None, score[k : k + 1])
            p = tr.primary()
            if p is not None:
                a = np.arctan2(p.position[1], p.position[0])
                err.append(abs(wrap_angle(float(a - truth[k]))))
                ids.append(p.id)
        return np.degrees(np.mean(err)), int(np.sum(np.diff(ids) != 0)), tr

    plain, plain_switches, _ = run()
    weighted, weighted_switches, tr = run(score_noise=thr)
    assert plain_switches >= 2 and weighted_switches == 0, (plain_switches, weighted_switches)
    assert weighted < 0.7 * plain, (weighted, plain)
    # the same filter as explicit (K,) variances (r * max(1, thr / s))**2
    var = (r * np.maximum(1.0, thr / score)) ** 2
    a, b = Tracker("far", score_noise=thr), Tracker("far")
    for k, t in enumerate(times[:200]):
        ta = a.update(t, z[k : k + 1], None, score[k : k + 1])
        tb = b.update(t, z[k : k + 1], var[k : k + 1], score[k : k + 1])
        assert [x.id for x in ta] == [x.id for x in tb]
        for x, y in zip(ta, tb, strict=True):
            np.testing.assert_allclose(x.position, y.position, atol=1e-12)
            np.testing.assert_allclose(x.covariance, y.covariance, atol=1e-15)
    c, d = Tracker("far", score_noise=thr), Tracker("far")  # NaN score: the default noise
    for k, t in enumerate(times[:50]):
        tc, td = c.update(t, z[k : k + 1], None, [np.nan]), d.update(t, z[k : k + 1])
        for x, y in zip(tc, td, strict=True):
            np.testing.assert_allclose(x.position, y.position, atol=1e-12)
    for kw, msg in (
        (dict(score_noise=0.0), "score_noise must be"),
        (dict(score_noise=thr, score_power=-1.0), "score_power must be"),
    ):
        with pytest.raises(ValueError, match=msg):
            Tracker("far", **kw)
    with pytest.raises(ValueError, match="scores must be > 0 with score_noise"):
        tr.update(times[-1] + 1.0, z[:1], None, [0.0])


def _talker(times, az0, rate, talk, rng, sd=0.035):
    """Unit-vector detections of a source at azimuth az0 + rate t (rad, rad/s; noise sd
    rad, 2 degrees), present where ``talk``."""
    a = az0 + rate * times + rng.normal(0, sd, times.shape)
    z = np.stack([np.cos(a), np.sin(a)], 1)
    return [z[k : k + 1] if talk[k] else None for k in range(len(times))]


def _speech_gaps(times, rng, pauses=(0.3, 2.2)):
    """Talk spurts of 0.4-1.2 s separated by silences drawn from ``pauses`` (s)."""
    talk = np.zeros(times.shape, bool)
    t = 0.0
    while t < times[-1]:
        n = rng.uniform(0.4, 1.2)
        talk[(times >= t) & (times < t + n)] = True
        t += n + rng.uniform(*pauses)
    return talk


def test_coasting_through_speech_pauses_keeps_the_id_and_a_stopped_source_dies():
    """A talker walking around the array at 0.5 rad/s with pauses up to 2.2 s (the longest
    gap between detected frames of bench_rescue's 60 s speech scene): one track id with
    the far-field defaults; the former defaults (death by a 20-degree sigma, 2 s) lose it
    in the pauses and give it new ids. When the talker stops for good, the track dies
    within death_s (3 s) of silence: at 2.9 s, when its sigma passes max_sigma (60 deg)."""
    times = np.arange(int(40 / 0.046)) * 0.046
    ids_new, ids_old = set(), set()
    for seed in range(3):
        rng = np.random.default_rng(seed)
        dets = _talker(times, 0.5, 0.5, _speech_gaps(times, rng), rng)
        new, old = Tracker("far"), Tracker("far", max_sigma=np.radians(20), death_s=2.0,
                                            gate_sigma=np.inf)  # fmt: skip
        for t, z in zip(times, dets, strict=True):
            for tr, ids in ((new, ids_new), (old, ids_old)):
                tr.update(t, z)
                ids.update({(seed, i) for i in tr.last_ids if i > 0})
    assert len(ids_new) == 3  # one id per scene
    assert len(ids_old) > 6
    tr = Tracker("far")
    rng = np.random.default_rng(9)
    for t, z in zip(times[:100], _talker(times[:100], 0.5, 0.5, np.ones(100, bool), rng),
                    strict=True):  # fmt: skip
        tr.update(t, z)
    last = times[99]
    assert [x.id for x in tr.update(last + 2.4, None)] == [1]  # coasting past 2.2 s
    assert tr.update(last + 3.0, None) == []  # dead (sigma > max_sigma at 2.9 s)


def test_two_intermittent_sources_keep_two_tracks():
    """Two static talkers 60 degrees apart who speak in turn (one detection per frame, as a
    per-frame SRP peak gives), the second starting while the first one's track coasts
    through a pause: two tracks, each fed only by its own talker. Without the gate cap
    (gate_sigma=inf) the coasting track's widening gate takes the new talker's
    detections."""
    times = np.arange(int(30 / 0.046)) * 0.046
    for gate_sigma, want in ((None, True), (np.inf, False)):
        clean = []
        for seed in range(3):
            rng = np.random.default_rng(seed)
            # A talks, pauses; B starts while A's track coasts (1.9 s); then 1 s each in turn
            turn = np.select([times < 3.0, times < 4.9, times < 5.4], [0, 2, 1],
                             ((times - 5.4) // 1.0) % 2)  # fmt: skip
            a = _talker(times, 0.2, 0.0, turn == 0, rng)
            b = _talker(times, 0.2 + np.pi / 3, 0.0, turn == 1, rng)
            tr = Tracker("far", gate_sigma=gate_sigma)
            took = {}  # track id -> which talker's detections it took
            for t, za, zb in zip(times, a, b, strict=True):
                z = za if za is not None else zb
                tr.update(t, z)
                if z is not None and tr.last_ids[0] > 0:
                    took.setdefault(int(tr.last_ids[0]), set()).add(za is not None)
            clean.append(len(took) == 2 and all(len(v) == 1 for v in took.values()))
        assert all(clean) if want else not all(clean), (gate_sigma, clean)


def _pair_converging(field, seed):
    """Detections of a walker (0.5 rad/s at 2 m; 2 degree noise) and of a second peak 25
    degrees behind it that closes in between 2 s and 4 s and then lies on the walker (a
    reflection that merges with the direct path): two per frame, both confirmed tracks."""
    rng = np.random.default_rng(seed)
    times = np.arange(int(8 / 0.046)) * 0.046
    off = np.radians(25.0) * np.clip((4.0 - times) / 2.0, 0.0, 1.0)
    a = 0.3 + 0.5 * times + rng.normal(0, np.radians(2.0), times.shape)
    b = 0.3 + 0.5 * times - off + rng.normal(0, np.radians(2.0), times.shape)
    r = 1.0 if field == "far" else 2.0
    za, zb = (r * np.stack([np.cos(x), np.sin(x)], 1) for x in (a, b))
    return times, np.stack([za, zb], 1)


@pytest.mark.parametrize("field", ["far", "near"])
def test_two_tracks_on_one_source_are_merged(field):
    """While the two peaks are 25 degrees apart they are two tracks; once they lie on one
    source the track-to-track test merges them: the older track keeps its id and takes
    both peaks' detections (the second now inside its gate starts nothing). Without
    merging (merge_gate=False, the former tracker) two ids share the one source."""
    for seed in range(3):
        times, z = _pair_converging(field, seed)
        merged, split = Tracker(field, keep_history=True), Tracker(field, merge_gate=False)
        n_merged, n_split, late_ids = [], [], set()
        for k, t in enumerate(times):
            n_merged.append(len(merged.update(t, z[k])))
            n_split.append(len(split.update(t, z[k])))
            if t > 6.0:
                late_ids |= set(merged.last_ids.tolist())
        assert min(n_merged[20:40]) == 2  # two tracks while the peaks are apart
        assert n_merged[-1] == 1 and late_ids <= {1, -1}
        (track,) = merged.tracks()
        assert track.id == 1 and track.hits > len(times)  # it took both tracks' hits
        np.testing.assert_allclose(track.position / np.linalg.norm(track.position),
                                   [np.cos(0.3 + 0.5 * times[-1]), np.sin(0.3 + 0.5 * times[-1])],
                                   atol=np.radians(4.0))  # fmt: skip
        assert merged.history(2)[0][-1] < 6.0  # the merged-away track's history stays
        assert min(n_split[-40:]) == 2  # the former tracker: two ids on one source


def test_duplicate_on_the_sphere_is_merged_into_the_source_track():
    """A walker on a great circle tilted 40 degrees out of the array's plane; a run of three
    reflections 20 degrees behind it starts a second track, a run of four detections 14
    degrees ahead makes the walker's track overshoot and lose it for 0.4 s (no detections),
    and the second track, coasting with a widening gate, takes the walker's detections: a
    switch, the benchmark's mechanism. With merging the two tracks (different tangent
    bases, compared in one) merge and the walker's track keeps its id."""
    c, s = np.cos(np.radians(40.0)), np.sin(np.radians(40.0))
    times = np.arange(int(12 / 0.046)) * 0.046
    k0 = int(5.0 / 0.046)
    for seed in range(3):
        rng = np.random.default_rng(seed)
        truth = 0.3 + 0.5 * times
        a = truth + rng.normal(0, np.radians(2.0), times.shape)
        a[k0 : k0 + 3] = truth[k0 : k0 + 3] - np.radians(20.0)
        a[k0 + 3 : k0 + 7] = truth[k0 + 3 : k0 + 7] + np.radians(14.0)
        quiet = np.zeros(times.shape, bool)
        quiet[k0 + 7 : k0 + 7 + int(0.4 / 0.046)] = True
        z = np.stack([np.cos(a), np.sin(a) * c, np.sin(a) * s], 1)
        late = {}
        for merge in (None, False):
            tr = Tracker("far", merge_gate=merge)
            ids = set()
            for k, t in enumerate(times):
                tr.update(t, None if quiet[k] else z[k : k + 1])
                if k > k0 + 20:
                    ids.add(int(tr.last_ids[0]))
            late[merge] = ids
            if merge is None:
                (track,) = tr.tracks()
                u = np.array([np.cos(truth[-1]), np.sin(truth[-1]) * c, np.sin(truth[-1]) * s])
                assert np.degrees(np.arccos(min(1.0, track.position @ u))) < 4.0
        assert late[None] == {1}, late
        assert 2 in late[False], late  # without merging the second track took the walker


def _correlated_walker(seed, seconds=30.0, sd_deg=5.0, rho=0.6, outliers=0.3):
    """A walker at 0.5 rad/s whose per-frame azimuth errors are AR(1) (sd ``sd_deg``,
    lag-1 correlation ``rho``: a reflection holds its place for a few frames; white-noise
    equivalent sd * sqrt((1 + rho) / (1 - rho)) = 10 deg) with ``outliers`` of the frames
    uniform on the circle (30 %, as the benchmark's speech scenes)."""
    rng = np.random.default_rng(seed)
    times = np.arange(int(seconds / 0.046)) * 0.046
    e = np.zeros(times.size)
    for k in range(1, times.size):
        e[k] = rho * e[k - 1] + np.sqrt(1 - rho**2) * rng.normal(0, np.radians(sd_deg))
    a = 0.5 * times + e
    bad = rng.random(times.size) < outliers
    a[bad] = rng.uniform(-np.pi, np.pi, bad.sum())
    return times, 0.5 * times, np.stack([np.cos(a), np.sin(a)], 1)


def _clear_mot_switches(tracker, times, truth, z, gate_deg=20.0):
    """Switches of the track matched to the truth (bench_rescue's reading: the previous
    match is kept while within ``gate_deg``, else the nearest track within it)."""
    prev, switches = None, 0
    for t, phi, zk in zip(times, truth, z, strict=True):
        tracks = tracker.update(t, zk[None])
        if not tracks:
            continue
        err = [abs(wrap_angle(float(np.arctan2(x.position[1], x.position[0]) - phi)))
               for x in tracks]  # fmt: skip
        gate = np.radians(gate_deg)
        j = next((k for k, x in enumerate(tracks) if x.id == prev and err[k] <= gate),
                 int(np.argmin(err)))  # fmt: skip
        if err[j] > gate:
            continue
        switches += prev is not None and tracks[j].id != prev
        prev = tracks[j].id
    return switches


def test_time_correlated_detection_errors_far_field_defaults():
    """Per-frame errors correlated over frames, with 30 % outliers: the far-field defaults
    (8 degree measurement noise, the white-noise equivalent of such errors, and track
    merging) switch 4 times over these six 30 s scenes. Measured with the same scenes:
    the former 5 degrees without merging, which the runs of correlated errors drive into
    lag and overshoot, 14 times; 5 degrees with merging 8 (8 degrees without merging 3:
    the merging tests above hold that part)."""
    switches = 0
    for seed in range(6):
        times, truth, z = _correlated_walker(seed)
        switches += _clear_mot_switches(Tracker("far"), times, truth, z)
    assert switches <= 5, switches


def test_bad_times_and_positions_in_far_field():
    tr = Tracker("far")
    with pytest.raises(ValueError, match="t must be >= 0"):
        tr.update(-0.5, None)
    with pytest.raises(ValueError, match="unit direction vectors"):
        tr.update(0.0, [[2.0, 1.0, 0.5]])  # a 3-D position given to a far-field tracker
    with pytest.raises(ValueError, match="gate_sigma"):
        Tracker("far", gate_sigma=-1.0)
    for bad in (1.5, 0.0, -0.2, "x", True, np.nan):
        with pytest.raises(ValueError, match="merge_gate must be a chi-square probability"):
            Tracker("far", merge_gate=bad)
    assert Tracker("near", merge_gate=False).merge_gate is None
    tr.update(1.0, [[1.0, 0.0]])
    with pytest.raises(ValueError, match="back in time"):
        tr.update(0.9, None)
    with pytest.raises(ValueError, match="finite"):
        tr.update(1.1, [[np.nan, 1.0]])
    assert tr.tracks(include_tentative=True)[0].hits == 1  # the bad calls changed nothing


# ----------------------------------------------------------------------------
# the fast path (one detection per update) against the general path
# ----------------------------------------------------------------------------


def _frame_stream(field, multi, seed, n=300, dim=2):
    """``(times, detections, scores)`` as a frame stream gives them: one detection per
    frame or none (pauses), and with ``multi`` a second source crossing the first, 15 %
    clutter and every 25th frame with both sources' detections at once (the general path).
    Far field: unit vectors at 2-degree noise; near field: positions (m, ``dim`` axes) at
    5 cm. Scores 0.05-0.4 around the threshold 0.21 used with score_noise."""
    rng = np.random.default_rng(seed)
    times = np.arange(n) * (N / FS)
    talk = _speech_gaps(times, rng, pauses=(0.1, 1.5))
    if field == "far":
        a = 3.0 + 0.5 * times  # crosses +-180 degrees
        b = 3.5 - 0.4 * times

        def point(x):
            ang = x + rng.normal(0, np.radians(2.0))
            return np.array([np.cos(ang), np.sin(ang)])

        def clutter():
            ang = rng.uniform(-np.pi, np.pi)
            return np.array([np.cos(ang), np.sin(ang)])
    else:
        w = np.zeros((times.size, dim))
        w[:, 0], w[:, 1] = np.cos(0.5 * times), np.sin(0.5 * times)
        a = 1.5 * w
        b = a[::-1].copy()

        def point(x):
            return x + rng.normal(0, 0.05, dim)

        def clutter():
            return rng.uniform(-2, 2, dim)

    dets, scores = [], []
    for k in range(times.size):
        z = []
        if talk[k]:
            z.append(point(a[k]))
        if multi:
            if k % 25 == 0:
                z.append(point(b[k]))
            elif not talk[k]:
                z.append(point(b[k]) if rng.random() < 0.8 else clutter())
            if rng.random() < 0.15:
                z = [clutter()]
        dets.append(np.array(z) if z else None)
        scores.append(rng.uniform(0.05, 0.4, len(z)) if z else None)
    return times, dets, scores


def _track_numbers(tracks):
    """The discrete fields and the float vector of a list of tracks."""
    keys = [(x.id, x.hits, x.active, x.last_seen, x.score) for x in tracks]
    floats = [np.concatenate([np.ravel(v) for v in (x.position, x.velocity, x.covariance,
                              x.position_covariance, [x.age])]) for x in tracks]  # fmt: skip
    return keys, floats


@pytest.mark.parametrize(
    "field,multi,kw",
    [
        ("far", False, {"no_scores": True}),
        ("far", False, {"score_noise": 0.21}),
        ("far", True, {"score_noise": 0.21}),
        ("far", True, {"assignment": "nearest", "max_distance": 0.5}),
        ("near", False, {"score_noise": 0.21}),
        ("near", True, {"no_scores": True}),
        ("near", True, {"dim": 3, "score_noise": 0.21, "max_distance": 1.0}),
        ("far", True, {"score_noise": 0.21, **ADAPTIVE_FAR}),
        (
            "near",
            True,
            {
                "score_noise": 0.21,
                "clean_noise": 0.02,
                "gate_noise": 0.15,
                "process_noise": 0.01,
                "manoeuvre_noise": 1.0,
            },
        ),  # fmt: skip
    ],
)
def test_fast_path_gives_the_general_paths_tracks(field, multi, kw, monkeypatch):
    """Tracker(fast_path=True), the default: an update with one detection skips the cost
    matrix and the assignment solver (and runs the circle's filter in scalars); its
    tracks, ids, histories, smoothed and fixed-lag paths equal the general path's
    (fast_path=False) to 1e-12, on one-track and multi-track streams (crossing sources,
    clutter, pauses, some frames with two detections), near and far, with score_noise,
    the greedy assignment, a hard gate, float32 and no scores."""
    kw = dict(kw)
    dim = kw.pop("dim", 2)
    times, dets, scores = _frame_stream(field, multi, seed=21 + multi, dim=dim)
    if kw.pop("no_scores", False):
        scores = [None] * len(dets)
    calls = []
    one = Tracker._assign_one
    monkeypatch.setattr(Tracker, "_assign_one", lambda s, *a: calls.append(1) or one(s, *a))
    fast = Tracker(field, keep_history=True, **kw)
    slow = Tracker(field, keep_history=True, fast_path=False, **kw)
    seen = set()  # ids of the confirmed tracks, alive or dead
    diff = 0.0
    for k, t in enumerate(times):
        z = dets[k] if k % 7 else (None if dets[k] is None else dets[k].astype(np.float32))
        a, b = fast.update(t, z, None, scores[k]), slow.update(t, z, None, scores[k])
        np.testing.assert_array_equal(fast.last_ids, slow.last_ids)
        (ka, fa), (kb, fb) = (
            _track_numbers(x.tracks(include_tentative=True)) for x in (fast, slow)
        )
        assert len(a) == len(b) and str(ka) == str(kb)  # (str: NaN scores compare equal)
        diff = max([diff] + [np.abs(u - v).max() for u, v in zip(fa, fb, strict=True)])
        seen.update(x.id for x in a)
        pa, pb = fast.primary(), slow.primary()
        assert (pa is None) == (pb is None) and (pa is None or pa.id == pb.id)
    assert diff <= 1e-12, diff
    n_one = sum(d is not None and len(d) == 1 for d in dets)
    assert len(calls) == n_one > 0.4 * len(times)  # the fast path took every such update
    assert len(seen) >= (3 if multi else 1)
    for i in sorted(seen):
        ha, hb = fast.history(i), slow.history(i)
        np.testing.assert_array_equal(ha[0], hb[0])
        assert np.abs(ha[1] - hb[1]).max() <= 1e-12
        for lag in (None, 0.1) if i <= 2 else (None,):  # fixed lag: the first two tracks
            sa, sb = fast.smoothed(i, lag=lag), slow.smoothed(i, lag=lag)
            np.testing.assert_array_equal(sa.times, sb.times)
            assert max(np.abs(u - v).max() for u, v in zip(sa, sb, strict=True)) <= 1e-12


def test_fast_path_bad_input():
    with pytest.raises(ValueError, match="fast_path must be True or False"):
        Tracker("far", fast_path="yes")
    tr = Tracker("far", dim=2, score_noise=0.2)  # the fast checks refuse what _check does
    with pytest.raises(ValueError, match="unit direction vectors"):
        tr.update(0.0, np.array([[2.0, 0.0]]))
    with pytest.raises(ValueError, match="finite"):
        tr.update(0.0, np.array([[np.nan, 1.0]]))
    with pytest.raises(ValueError, match="scores must be"):
        tr.update(0.0, np.array([[1.0, 0.0]]), None, [0.3, 0.2])
    with pytest.raises(ValueError, match="scores must be > 0 with score_noise"):
        tr.update(0.0, np.array([[1.0, 0.0]]), None, [-0.1])
    assert tr.tracks(include_tentative=True) == [] and tr.t is None


def _biased_walker(kind, seed, seconds=20.0):
    """A source at 0.5 rad/s (``"orbit"``) or one that walks 3 s and stands 2 s
    (``"walk"``), seen through white-noise-like frames: a position bias (reflections: the
    same error at the same azimuth, 0.3 deg scale) plus white errors of 0.33 deg (the
    white frames of bench_track_floor), scores above the 0.21 threshold."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds / (N / FS))) * (N / FS)
    a = 0.5 * t if kind == "orbit" else np.cumsum(np.where(t % 5.0 < 3.0, 0.5, 0.0)) * N / FS
    bias = np.radians(0.3) * (np.sin(7 * a + 1.0) + 0.6 * np.sin(19 * a))
    m = a + bias + rng.normal(0, np.radians(0.33), t.size)
    return t, a, np.stack([np.cos(m), np.sin(m)], 1), rng.uniform(0.25, 0.4, t.size)


def _primary_ratio(kw, kind, seed=1):
    """(mean primary-track error / mean per-frame error after 30 frames, primary switches)."""
    t, a, z, sc = _biased_walker(kind, seed)
    tr = Tracker("far", score_noise=0.21, **kw)
    fe, pe, ids = [], [], []
    for k in range(t.size):
        tr.update(t[k], z[k : k + 1], None, sc[k : k + 1])
        p = tr.primary()
        if k >= 30 and p is not None:
            ids.append(p.id)
            fe.append(abs(wrap_angle(float(np.arctan2(p.position[1], p.position[0]) - a[k]))))
            pe.append(abs(wrap_angle(float(np.arctan2(z[k, 1], z[k, 0]) - a[k]))))
    return float(np.mean(fe) / np.mean(pe)), int(np.sum(np.diff(ids) != 0))


def test_adaptive_far_averages_a_steady_orbit_and_follows_a_walker_who_stops():
    """ADAPTIVE_FAR (clean frames 0.5 deg, gate floor 8 deg, process noise 1e-4 switching
    to 1 on large innovations) on frames as precise as white noise's: the steady orbit
    below the defaults' 0.7x (the defaults keep most of a position bias: ~0.7x, as
    bench_rescue's white row), and a walker who stops followed at ~1x where the defaults'
    8-degree noise lags ~3x behind. Each piece is needed: without the manoeuvre noise the
    walker lags (> 3x the option's error), without the gate floor its detections leave the
    sub-degree gate (track switches), without the clean-frame noise it lags worse still."""
    default_orbit, _ = _primary_ratio({}, "orbit")
    default_walk, _ = _primary_ratio({}, "walk")
    orbit, orbit_sw = _primary_ratio(ADAPTIVE_FAR, "orbit")
    walk, walk_sw = _primary_ratio(ADAPTIVE_FAR, "walk")
    assert default_orbit > 0.68 and default_walk > 2.5, (default_orbit, default_walk)
    assert orbit < 0.65 and orbit_sw == 0, (orbit, orbit_sw)
    assert walk < 1.3 and walk < 0.45 * default_walk and walk_sw == 0, (walk, walk_sw)
    without = {k: {kk: v for kk, v in ADAPTIVE_FAR.items() if kk != k} for k in ADAPTIVE_FAR}
    assert _primary_ratio(without["manoeuvre_noise"], "walk")[0] > 3 * walk
    assert _primary_ratio(without["gate_noise"], "walk")[1] >= 3
    assert _primary_ratio(without["clean_noise"], "walk")[0] > 5 * walk


def test_adaptive_options_bad_input():
    for kw, msg in (
        (dict(clean_noise=0.01), "clean_noise needs score_noise"),
        (dict(score_noise=0.2, clean_noise=-1.0), "clean_noise must be"),
        (dict(gate_noise=0.0), "gate_noise must be"),
        (dict(manoeuvre_noise="x"), "manoeuvre_noise must be"),
        (dict(manoeuvre_noise=1.0, manoeuvre_nis=np.inf), "manoeuvre_nis must be"),
    ):
        with pytest.raises(ValueError, match=msg):
            Tracker("far", **kw)
    # clean_noise: at or above the reference the clean sd, below it the score's; NaN: default
    tr = Tracker("far", score_noise=0.2, clean_noise=0.01)
    a = Tracker("far", score_noise=0.2, clean_noise=0.01, fast_path=False)
    for k, s in enumerate([0.3, 0.2, 0.1, np.nan]):
        z = np.array([[np.cos(0.1 * k), np.sin(0.1 * k)]])
        tr.update(0.05 * k, z, None, [s])
        a.update(0.05 * k, z, None, [s])
        np.testing.assert_allclose(tr.tracks(True)[0].covariance, a.tracks(True)[0].covariance)
    first = Tracker("far", score_noise=0.2, clean_noise=0.01)
    first.update(0.0, np.array([[1.0, 0.0]]), None, [0.3])
    assert first.tracks(True)[0].covariance[0, 0] == pytest.approx(0.01**2)
    weak = Tracker("far", score_noise=0.2, clean_noise=0.01)
    weak.update(0.0, np.array([[1.0, 0.0]]), None, [0.1])
    assert weak.tracks(True)[0].covariance[0, 0] == pytest.approx((np.radians(8.0) * 2) ** 2)
