"""Tests of the simulated rescue scenes (vinejax.rescue.scenes).

The references are independent of vinejax.srp: plain-numpy GCC-PHAT and SRP on the
rendered signals, the distances of the stated geometry, Welch coherence estimates.
"""

import math
from pathlib import Path

import numpy as np
import pytest

from vinejax.rescue import scenes

pytest.importorskip("pyroomacoustics")

C = 343.0
FS = 44100.0
DATA = Path(scenes.SPEECH_DIR)


def _gcc_lag(x, y, fs, up=16):
    """Delay of ``y`` relative to ``x`` (s) by upsampled GCC-PHAT over the whole signal."""
    n = 1 << (x.size + y.size).bit_length()
    cross = np.fft.rfft(y, n) * np.conj(np.fft.rfft(x, n))
    cross /= np.maximum(np.abs(cross), 1e-20)
    r = np.fft.irfft(cross, n * up)
    lag = int(np.argmax(r))
    if lag > n * up // 2:
        lag -= n * up
    return lag / (fs * up)


def _near_srp_azimuth(frames, mics, radius, fs, az_grid):
    """Plain-numpy near-field SRP-PHAT over points on a circle: best azimuth per frame."""
    pts = radius * np.stack([np.cos(az_grid), np.sin(az_grid)], axis=-1)
    tau = np.linalg.norm(pts[:, None, :] - mics[None], axis=-1) / C  # (G, M)
    spec = np.fft.rfft(frames, axis=-1)  # (L, M, F)
    f = np.fft.rfftfreq(frames.shape[-1], 1 / fs)
    steer = np.exp(2j * np.pi * f[None, None, :] * tau[:, :, None])  # (G, M, F)
    p = spec / np.maximum(np.abs(spec), 1e-20)
    power = [np.sum(np.abs(np.einsum("mf,gmf->gf", q, steer)) ** 2, axis=-1) for q in p]
    return az_grid[np.argmax(np.asarray(power), axis=-1)]


def test_speech_clips_are_the_committed_data():
    clips = scenes.speech_clips()
    assert len(clips) == 6
    total = sum(p.stat().st_size for p in DATA.glob("*.wav"))
    assert total < 600_000  # the budget for committed test data
    for c in clips:
        assert 0.3 < c.size / scenes.SPEECH_FS < 2.0
        assert abs(20 * np.log10(np.max(np.abs(c))) + 1.0) < 0.01  # -1 dBFS peak
    readme = (DATA / "README.md").read_text()
    assert "espeak-ng" in readme and "resample_poly" in readme
    with pytest.raises(FileNotFoundError, match="make_speech.py"):
        scenes.speech_clips(DATA / "no-such-folder")


def test_source_signals_gates_power_and_seeds():
    n = int(4 * FS)
    for kind in scenes.SOURCE_KINDS:
        x, on = scenes.source_signal(kind, n, FS, np.random.default_rng(3))
        x2, on2 = scenes.source_signal(kind, n, FS, np.random.default_rng(3))
        x3, _ = scenes.source_signal(kind, n, FS, np.random.default_rng(4))
        assert x.shape == on.shape == (n,) and np.array_equal(x, x2) and np.array_equal(on, on2)
        assert not np.array_equal(x, x3)
        if kind == "white":  # a unit-variance process, not rescaled
            assert on.all() and abs(np.mean(x**2) - 1.0) < 0.02
            continue
        assert abs(np.mean(x[on] ** 2) - 1.0) < 1e-9
        assert 0.1 < on.mean() < 0.9, kind  # intermittent: silences between calls
        off_energy = np.sum(x[~on] ** 2) / np.sum(x**2)
        assert off_energy < 0.01, kind  # silence is silent (knock tails: < 1 %)
    # speech is the clips, whole, at their level
    x, on = scenes.speech_signal(n, FS, np.random.default_rng(0))
    edges = np.flatnonzero(np.diff(on.astype(int)) == 1) + 1
    lengths = {c.size for c in scenes.speech_clips()}
    ends = np.flatnonzero(np.diff(on.astype(int)) == -1) + 1
    assert any(e - s in lengths for s, e in zip(edges, ends, strict=False))


def test_static_scene_direct_path_tdoa_matches_geometry():
    src = scenes.ring_point(1.2, 40.0)
    sc = scenes.static_scene(
        src, kinds="white", seconds=0.5, snr_db=20.0, seed=5, max_order=6, keep_components=True
    )
    mics = sc.mics
    d = np.linalg.norm(mics - src, axis=1)
    for i, j in [(0, 1), (0, 2), (1, 3), (2, 4), (3, 4)]:
        model = (d[j] - d[i]) / C
        seen = _gcc_lag(sc.components["sources"][0][i], sc.components["sources"][0][j], FS)
        assert abs(seen - model) * FS < 0.15, (i, j, seen * FS, model * FS)
        noisy = _gcc_lag(sc.signals[i].astype(np.float64), sc.signals[j], FS)
        assert abs(noisy - model) * FS < 0.5
    # the truth says the same geometry
    np.testing.assert_allclose(sc.positions[0], np.broadcast_to(src, (sc.n_frames, 2)))
    u = (src - mics.mean(0)) / np.linalg.norm(src - mics.mean(0))
    np.testing.assert_allclose(sc.truth("far")[0], np.broadcast_to(u, (sc.n_frames, 2)))
    np.testing.assert_allclose(sc.azimuths[0], math.radians(40.0), atol=1e-6)
    assert sc.times[1] == sc.hop / FS and sc.n_frames == 1 + (sc.signals.shape[1] - 2048) // 2048
    # the microphones and the source sit where the room pose says, inside the room
    assert np.all(sc.room.contains(np.vstack([mics, src]), scenes.MARGIN))


def test_snr_noise_mix_and_diffuse_coherence_as_stated():
    for snr, kind in ((-5.0, "speech"), (13.0, "knock")):
        sc = scenes.static_scene(
            scenes.ring_point(2.0, -100.0),
            kinds=kind,
            seconds=2.0,
            snr_db=snr,
            seed=7,
            max_order=4,
            keep_components=True,
        )
        c, on = sc.components, sc.on[0]
        ref = 10 * np.log10(
            np.mean(c["reference_sources"][0][on] ** 2) / np.mean(c["reference_noise"] ** 2)
        )
        assert abs(ref - snr) < 0.01
        mic = 10 * np.log10(np.mean(c["sources"][0][:, on] ** 2) / np.mean(c["noise"] ** 2))
        # 2 m away the mics see about the centre's level (room interference: ~1 dB)
        assert abs(mic - snr) < 2.0
        share = np.mean(c["reference_directional"] ** 2) / np.mean(c["reference_noise"] ** 2)
        assert abs(share - 0.5) < 0.01  # 0.5 exactly, up to the two parts' sample correlation
        np.testing.assert_allclose(
            sc.signals, c["sources"][0] + c["noise"], atol=1e-5 * np.max(np.abs(sc.signals))
        )
        # frame activity follows the gate; louder frames where the source is on
        assert sc.active[0].any() and not sc.active[0].all()
        assert np.median(sc.frame_snr_db[0][sc.active[0]]) > np.max(
            sc.frame_snr_db[0][~sc.active[0]], initial=-120.0
        )
    # the diffuse part has the spherically isotropic coherence sin(kd)/(kd)
    from scipy.signal import csd, welch

    dif = c["diffuse"].astype(np.float64)
    for i, j in [(0, 1), (0, 2)]:
        f, pxy = csd(dif[i], dif[j], FS, nperseg=1024)
        _, pxx = welch(dif[i], FS, nperseg=1024)
        _, pyy = welch(dif[j], FS, nperseg=1024)
        dist = np.linalg.norm(sc.mics[i] - sc.mics[j])
        band = (f > 100) & (f < 4000)
        model = np.sinc(2 * f * dist / C)  # np.sinc(x) = sin(pi x) / (pi x)
        coh = np.real(pxy) / np.sqrt(pxx * pyy)
        assert np.mean(np.abs(coh[band] - model[band])) < 0.08


def test_moving_source_moves_at_the_stated_speed():
    sc = scenes.moving_scene(
        radius=2.0,
        speed=1.0,
        seconds=1.5,
        azimuth0_deg=60.0,
        kind="white",
        snr_db=30.0,
        seed=11,
        step_m=0.05,
        max_order=3,
        keep_components=True,
    )
    # truth: on the circle, 1 m/s
    t = np.linspace(0, 1.5, 301)
    p = sc.positions_at(t)[0]
    np.testing.assert_allclose(np.linalg.norm(p - sc.mics.mean(0), axis=1), 2.0, atol=1e-9)
    v = np.linalg.norm(np.diff(p, axis=0), axis=1) / np.diff(t)
    np.testing.assert_allclose(v, 1.0, rtol=1e-3)
    # the signals: a plain-numpy SRP on the 2 m circle sees it move at 0.5 rad/s
    frames = np.stack(
        [sc.components["sources"][0][:, s : s + 2048] for s in range(0, 63000, 2048)]
    ).astype(np.float64)
    centres = (np.arange(frames.shape[0]) * 2048 + 1024) / FS
    az_true = np.unwrap(sc.azimuths[0][: frames.shape[0]])
    grid = np.radians(np.arange(30.0, 150.0, 0.25))
    est = _near_srp_azimuth(frames, sc.mics - sc.mics.mean(0), 2.0, FS, grid)
    err = np.degrees(np.abs(np.angle(np.exp(1j * (est - az_true)))))
    assert np.mean(err) < 1.5 and np.max(err) < 4.0
    slope = np.polyfit(centres, np.unwrap(est), 1)[0]
    assert abs(slope - 0.5) < 0.025  # 1 m/s on a 2 m circle, within 5 %
    assert sc.speed == 1.0 and sc.orbit[0] == 2.0


def test_scenes_are_deterministic_in_the_seed():
    kw = dict(kinds="bursts", seconds=2.0, snr_db=0.0, max_order=2)
    a = scenes.static_scene(scenes.ring_point(1.0, 10.0), seed=3, **kw)
    b = scenes.static_scene(scenes.ring_point(1.0, 10.0), seed=3, **kw)
    d = scenes.static_scene(scenes.ring_point(1.0, 10.0), seed=4, **kw)
    assert np.array_equal(a.signals, b.signals) and np.array_equal(a.on, b.on)
    assert a.room == b.room and not np.array_equal(a.signals, d.signals)
    e = scenes.static_scene(
        scenes.ring_point(1.0, 10.0),
        seed=3,
        sensor_below_noise_db=16.0,
        keep_components=True,
        **kw,
    )
    c = e.components
    self_noise = c["noise"] - c["diffuse"] - c["directional"]
    assert np.array_equal(e.on, a.on) and not np.array_equal(e.signals, a.signals)
    ratio = np.mean(self_noise**2) / np.mean(c["reference_noise"] ** 2)
    assert abs(10 * np.log10(ratio) + 16.0) < 0.1  # 16 dB below the noise at the centre
    two = scenes.static_scene(
        [scenes.ring_point(2.0, 0.0), scenes.ring_point(2.0, 60.0)],
        kinds=("speech", "white"),
        levels_db=[0.0, -3.0],
        seed=3,
        **{k: v for k, v in kw.items() if k != "kinds"},
    )
    assert two.n_sources == 2 and two.positions.shape == (2, two.n_frames, 2)
    np.testing.assert_allclose(np.degrees(two.azimuths[:, 0]), [0.0, 60.0], atol=1e-6)


def test_bad_input_is_named():
    ok = scenes.ring_point(1.0, 0.0)
    cases = [
        (dict(sources=[[1.0, 0.0, 0.0]]), "sources must be a finite"),
        (dict(sources=[0.0, 0.0]), "array centre"),
        (dict(sources=ok, kinds="song"), "kinds must be one of"),
        (dict(sources=[ok, ok], kinds=("white",)), "kinds must be one of"),
        (dict(sources=ok, seconds=0.01), "seconds must lie between"),
        (dict(sources=ok, snr_db=float("nan")), "snr_db must be a finite"),
        (dict(sources=ok, noise_source_fraction=1.5), "noise_source_fraction"),
        (dict(sources=ok, noise_sources=-1), "noise_sources must be"),
        (dict(sources=ok, rt60=0.05), "too short"),
        (dict(sources=ok, seed=-1), "seed must be"),
        (dict(sources=ok, levels_db=[0.0, 1.0]), "levels_db"),
        (dict(sources=ok, mics=np.zeros((1, 2))), "mics must be"),
        (dict(sources=[9.0, 0.0]), "do not fit"),
    ]
    for kw, msg in cases:
        with pytest.raises(ValueError, match=msg):
            scenes.static_scene(**kw)
    for kw, msg in [
        (dict(radius=-1.0), "radius must be"),
        (dict(speed=0.0), "speed must be"),
        (dict(sense=0), "sense must be"),
        (dict(step_m=0.0), "step_m must lie"),
        (dict(kind="song"), "kind must be one of"),
        (dict(radius=5.0), "do not fit"),
    ]:
        with pytest.raises(ValueError, match=msg):
            scenes.moving_scene(seconds=0.2, **kw)
    with pytest.raises(ValueError, match="field must be"):
        scenes.static_scene(ok, kinds="white", seconds=0.1, max_order=0).truth("sideways")
    with pytest.raises(ValueError, match="pause_s"):
        scenes.speech_signal(100, FS, np.random.default_rng(0), pause_s=(1.0, 0.5))
    with pytest.raises(ValueError, match="n_samples"):
        scenes.knock_signal(0, FS, np.random.default_rng(0))
    with pytest.raises(ValueError, match="resonance_hz"):
        scenes.knock_signal(100, 2000.0, np.random.default_rng(0))
