"""SRP-PHAT engine: agreement with a loop transcription of the paper, fast vs
exact, physical sanity, pyroomacoustics side by side, bad input."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _refsim import anechoic_frames, srp_loop

from vinejax import grids, srp

FS = 16000.0
FS44 = 44100.0


def _circle(m=5, r=0.33):
    a = np.arange(m) * 2 * np.pi / m
    return np.stack([r * np.cos(a), r * np.sin(a)], -1)


@pytest.mark.parametrize(
    "field,dim", [("near", 2), ("near", 3), ("far", 2), ("far", 3)], ids=lambda v: str(v)
)
def test_exact_map_equals_loop_transcription(field, dim):
    rng = np.random.default_rng(dim + (field == "far"))
    mics = rng.uniform(-0.4, 0.4, (4, dim))
    if field == "near":
        grid = rng.uniform(-1.0, 1.0, (25, dim))
        source = rng.uniform(-0.8, 0.8, dim)
    else:
        grid = grids.sphere_grid(25) if dim == 3 else grids.azimuth_grid(15.0)
        source = grid[7]
    frame = anechoic_frames(rng, mics, source, FS, 1, 256, field=field, snr_db=10)[0]
    ref = srp_loop(frame, mics, grid, FS, field=field, band=(200, 6000))
    got = srp.srp_map(frame, mics, grid, FS, field=field, method="exact", band=(200, 6000))
    np.testing.assert_allclose(np.asarray(got), ref, atol=2e-4 * 6)
    # the fast method interpolates an oversampled GCC: close to the same functional
    fast = srp.srp_map(frame, mics, grid, FS, field=field, band=(200, 6000), interp=16)
    np.testing.assert_allclose(np.asarray(fast), ref, atol=0.05)


def test_fast_and_exact_agree_on_simulated_frames():
    rng = np.random.default_rng(3)
    mics = _circle()
    grid = grids.near_grid_2d(2.0, 0.05)
    src = np.array([0.4, -0.3])
    frames = anechoic_frames(rng, mics, src, FS, 6, 1024, snr_db=5)
    fast = np.asarray(srp.srp_map(frames, mics, grid, FS))
    exact = np.asarray(srp.srp_map(frames, mics, grid, FS, method="exact"))
    np.testing.assert_array_equal(fast.argmax(-1), exact.argmax(-1))
    for a, b in zip(fast, exact, strict=True):
        na = (a - a.mean()) / a.std()
        nb = (b - b.mean()) / b.std()
        assert np.corrcoef(na, nb)[0, 1] > 0.97
        assert np.max(np.abs(na - nb)) < 0.6 * np.max(np.abs(nb))


def test_map_range_and_ideal_pair():
    rng = np.random.default_rng(0)
    mics = _circle(3)
    frames = anechoic_frames(rng, mics, np.array([0.5, 0.2]), FS, 1, 512, snr_db=200)
    m = srp.srp_map(frames, mics, np.array([[0.5, 0.2]]), FS, method="exact")
    # noise-free source exactly on the grid point: every pair contributes 1
    np.testing.assert_allclose(np.asarray(m), [[3.0]], atol=1e-3)


def test_near_field_high_snr_within_one_cell():
    """Sources inside the near-field range (0.3-0.5 m, paper IV-D) land in the 3x3
    neighbourhood of the true cell. The grid is 2 cm: on the paper's 5 cm grid a
    few per cent of such sources land 2-3 cells out along the range ridge of the
    map (a sampling effect, see the core issue note), so that grid gets the
    looser mean-error check below."""
    rng = np.random.default_rng(1)
    mics = _circle()
    angles = rng.uniform(0, 2 * np.pi, 12)
    radii = rng.uniform(0.3, 0.5, 12)
    sources = np.stack([radii * np.cos(angles), radii * np.sin(angles)], -1)
    frames = np.stack([anechoic_frames(rng, mics, s, 44100.0, 1, 2048)[0] for s in sources])
    fine = grids.near_grid_2d(1.6, 0.02)
    est = srp.localize_frames(frames, mics, fine, 44100.0)
    err = np.linalg.norm(np.asarray(est.estimate) - sources, axis=-1)
    assert np.all(np.asarray(est.valid))
    assert np.all(err <= 0.02 * np.sqrt(2)), err
    coarse = srp.localize_frames(frames, mics, grids.near_grid_2d(3.0, 0.05), 44100.0)
    err5 = np.linalg.norm(np.asarray(coarse.estimate) - sources, axis=-1)
    assert np.mean(err5) <= 0.05 and np.max(err5) <= 0.15, err5


def test_far_field_circle_azimuth_within_one_degree():
    rng = np.random.default_rng(2)
    mics = _circle()
    grid = grids.azimuth_grid(1.0)
    az = np.radians([-170.0, -90.0, 0.0, 45.5, 135.0, 179.5])
    frames = np.stack(
        [
            anechoic_frames(rng, mics, grids.direction(a), 44100.0, 1, 2048, field="far")[0]
            for a in az
        ]
    )
    est = srp.localize_frames(frames, mics, grid, 44100.0, field="far")
    got = grids.azimuth_of(np.asarray(est.estimate))
    err = np.degrees(np.abs(np.angle(np.exp(1j * (got - az)))))
    assert np.all(err <= 1.0), err


def test_collinear_array_has_mirror_ambiguity():
    """A straight array cannot tell +theta from -theta (front-back), as the paper says."""
    rng = np.random.default_rng(4)
    mics = np.stack([np.arange(5) * 0.3 - 0.6, np.zeros(5)], -1)
    grid = grids.azimuth_grid(1.0)
    frames = anechoic_frames(
        rng, mics, grids.direction(np.radians(60)), 44100.0, 4, 2048, field="far"
    )
    m = np.asarray(srp.srp_map(frames, mics, grid, 44100.0, field="far", method="exact"))
    az = np.arange(360)
    mirror = (-az) % 360
    np.testing.assert_allclose(m, m[:, mirror], atol=1e-3 * np.abs(m).max())
    est = srp.localize_frames(frames, mics, grid, 44100.0, field="far")
    got = np.degrees(grids.azimuth_of(np.asarray(est.estimate)))
    assert np.all(np.minimum(np.abs(got - 60), np.abs(got + 60)) <= 2.0), got
    # whereas a circle resolves it
    m_c = np.asarray(
        srp.srp_map(
            frames[:1] * 0
            + anechoic_frames(
                rng, _circle(), grids.direction(np.radians(60)), 44100.0, 1, 2048, field="far"
            ),
            _circle(),
            grid,
            44100.0,
            field="far",
        )
    )
    assert m_c[0, 60] - m_c[0, 300] > 1.0


def test_matches_pyroomacoustics_srp_far_field():
    pra = pytest.importorskip("pyroomacoustics")
    rng = np.random.default_rng(5)
    mics = _circle()
    nfft, fs = 512, 16000.0
    grid = grids.azimuth_grid(1.0)
    az_grid = np.radians(np.arange(360.0))
    for true_az in (20.0, 150.0, 290.0):
        frames = anechoic_frames(
            rng, mics, grids.direction(np.radians(true_az)), fs, 8, nfft, field="far", snr_db=0
        )
        X = np.transpose(np.fft.rfft(frames, axis=-1), (1, 2, 0))  # (M, F, S)
        doa = pra.doa.algorithms["SRP"](mics.T, fs, nfft, c=343.0, num_src=1, azimuth=az_grid)
        doa.locate_sources(X, freq_range=[500.0, 4000.0])
        pra_az = np.degrees(doa.azimuth_recon[0])
        # same frames, same band, summed over frames as pyroomacoustics does
        m = np.asarray(
            srp.srp_map(frames, mics, grid, fs, field="far", band=(500, 4000), method="exact")
        ).sum(0)
        ours = float(np.argmax(m))
        diff = abs((ours - pra_az + 180) % 360 - 180)
        assert diff <= 1.0, (true_az, ours, pra_az)
        assert abs((ours - true_az + 180) % 360 - 180) <= 3.0


def test_gradients_wrt_mics_are_finite_and_match_finite_differences():
    rng = np.random.default_rng(6)
    mics = _circle(4)
    grid = jnp.asarray(grids.near_grid_2d(1.0, 0.25))
    spec = jnp.fft.rfft(jnp.asarray(anechoic_frames(rng, mics, np.array([0.3, 0.1]), FS, 2, 256)))

    @jax.jit
    def loss(m):
        mp = srp.srp_map_from_spectra(spec, m, grid, FS, 256, band=(200, 3000))
        return jnp.sum(jnp.sin(mp))

    g = jax.grad(loss)(jnp.asarray(mics, jnp.float32))
    assert np.all(np.isfinite(np.asarray(g)))
    m64 = np.asarray(mics, np.float64)
    h = 1e-3
    for i, j in [(0, 0), (2, 1)]:
        e = np.zeros_like(m64)
        e[i, j] = h
        fd = (loss(jnp.asarray(m64 + e, jnp.float32)) - loss(jnp.asarray(m64 - e, jnp.float32))) / (
            2 * h
        )
        assert abs(float(fd) - float(g[i, j])) <= 0.05 * abs(float(fd)) + 0.05


def test_phat_is_safe_at_zero():
    z = jnp.zeros((2, 3, 9), jnp.complex64)
    assert np.all(np.asarray(srp.phat(z)) == 0)
    w = jnp.linspace(0.5, 1.5, 9)

    def f(x):
        p = srp.phat(jax.lax.complex(x, 0.5 * x))
        return jnp.sum(w * (p.real + p.imag))

    g = jax.grad(f)(jnp.zeros((2, 9)))
    assert np.all(np.isfinite(np.asarray(g)))
    assert np.all(np.isfinite(np.asarray(jax.grad(f)(jnp.ones((2, 9)) * 1e-30))))


def test_vmap_over_geometries():
    rng = np.random.default_rng(7)
    grid = jnp.asarray(grids.near_grid_2d(1.0, 0.2))
    frames = jnp.asarray(anechoic_frames(rng, _circle(4), np.array([0.2, 0.2]), FS, 2, 256))
    spec = jnp.fft.rfft(frames)
    geoms = jnp.stack([jnp.asarray(_circle(4), jnp.float32) * s for s in (1.0, 0.8, 1.2)])
    f = jax.jit(jax.vmap(lambda m: srp.srp_map_from_spectra(spec, m, grid, FS, 256)))
    batched = np.asarray(f(geoms))
    for i in range(3):
        single = np.asarray(srp.srp_map(frames, geoms[i], grid, FS, method="exact"))
        np.testing.assert_allclose(batched[i], single, atol=1e-3)


def test_mic_weights_mask_equals_subarray():
    rng = np.random.default_rng(8)
    mics = _circle(5)
    grid = jnp.asarray(grids.near_grid_2d(1.0, 0.2))
    frames = anechoic_frames(rng, mics, np.array([0.2, -0.3]), FS, 1, 256)
    spec = jnp.fft.rfft(jnp.asarray(frames))
    mask = jnp.array([1.0, 1.0, 0.0, 1.0, 0.0])
    masked = srp.srp_map_from_spectra(
        spec, jnp.asarray(mics, jnp.float32), grid, FS, 256, mic_weights=mask
    )
    keep = [0, 1, 3]
    sub = srp.srp_map(frames[:, keep], mics[keep], grid, FS, method="exact")
    np.testing.assert_allclose(np.asarray(masked), np.asarray(sub), atol=1e-3)


def test_invalid_frames_are_flagged_not_nan():
    rng = np.random.default_rng(9)
    mics = _circle(4)
    grid = grids.near_grid_2d(1.0, 0.25)
    frames = anechoic_frames(rng, mics, np.array([0.2, 0.1]), FS, 4, 256)
    frames[1, 2, 10] = np.nan
    frames[2] = 0.0
    frames[3, 1:] = 0.0  # only one live microphone
    est = srp.localize_frames(frames, mics, grid, FS)
    assert np.asarray(est.valid).tolist() == [True, False, False, False]
    assert np.asarray(est.status).tolist() == [0, 1, 2, 2]
    assert np.all(np.isfinite(np.asarray(est.estimate)))
    assert np.all(np.isfinite(np.asarray(srp.srp_map(frames, mics, grid, FS))))


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(frames=np.zeros((4, 256))), "frames have 4 channels but mics lists 3"),
        (dict(mics=np.zeros((1, 2)), frames=np.zeros((1, 256))), "at least 2 microphones"),
        (dict(mics=np.zeros((3, 4))), r"mics must have shape \(M, 2\) or \(M, 3\)"),
        (dict(grid=np.zeros((0, 2))), "grid is empty"),
        (dict(grid=np.zeros((5, 3))), r"grid must have shape \(G, 2\)"),
        (dict(fs=0.0), "fs must be a positive sample rate"),
        (dict(fs=-44100.0), "fs must be a positive sample rate"),
        (dict(frames=np.zeros(256)), r"frames must have shape \(\.\.\., M, N\)"),
        (dict(method="magic"), "method must be 'fast' or 'exact'"),
        (dict(field="mid"), "field must be 'near' or 'far'"),
        (dict(band=(5000.0, 100.0)), "band must satisfy"),
        (dict(band=(7990.0, 7995.0)), "contains no rfft bin"),
        (dict(mics=np.array([[0, 0], [np.nan, 1], [1, 1.0]])), "mics contains NaN"),
    ],
)
def test_bad_input_raises_clear_error(kwargs, match):
    args = dict(frames=np.ones((3, 256), np.float32), mics=_circle(3), grid=np.zeros((5, 2)), fs=FS)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        srp.srp_map(args.pop("frames"), args.pop("mics"), args.pop("grid"), args.pop("fs"), **args)


def test_auto_band_far_range():
    mics = _circle(5, 0.33)
    d = 0.66 * np.sin(np.deg2rad(72))  # largest distance of the 5-mic circle (m)
    grid = grids.azimuth_grid(1.0)
    grid_rule = 343.0 / (d * 2 * np.sin(np.deg2rad(0.5)))  # spacing = the chord of 1 degree
    # 2 m (default): the plane-wave model's quarter-wavelength limit binds
    assert srp.auto_band(grid, mics, "far", FS, 343.0)[1] == pytest.approx(
        343.0 / (4 * (d / 2) ** 2 / 4.0), rel=1e-6
    )
    # plane waves: only the direction grid's rule, capped at Nyquist
    far = srp.auto_band(grid, mics, "far", 96000.0, 343.0, far_range=np.inf)[1]
    assert far == pytest.approx(min(grid_rule, 48000.0), rel=1e-6)
    with pytest.raises(ValueError, match="far_range must be > 0"):
        srp.auto_band(grid, mics, "far", FS, 343.0, far_range=0.0)


def test_make_localizer_checks_frame_shape():
    loc = srp.make_localizer(_circle(3), grids.near_grid_2d(1.0, 0.25), FS, frame_len=256)
    with pytest.raises(ValueError, match="frame_len=256"):
        loc(np.zeros((3, 128), np.float32))
    with pytest.raises(ValueError, match="built for 3 microphones"):
        loc(np.zeros((4, 256), np.float32))


def test_scan_and_vmap_batching_agree():
    rng = np.random.default_rng(4)
    mics = _circle(4)
    grid = grids.near_grid_2d(1.0, 0.1)
    frames = anechoic_frames(rng, mics, np.array([0.25, -0.1]), FS, 20, 256)
    frames[3] = 0.0  # an invalid frame in the batch
    out = [
        srp.make_localizer(mics, grid, FS, frame_len=256, batching=b)(frames)
        for b in ("vmap", "scan")
    ]
    for a, b in zip(out[0][:5], out[1][:5], strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    assert np.asarray(out[1].valid).tolist().count(False) == 1
    with pytest.raises(ValueError, match="batching must be 'vmap' or 'scan'"):
        srp.make_localizer(mics, grid, FS, frame_len=256, batching="loop")


def test_localizer_config_is_one_validated_value_every_entry_point_takes():
    from vinejax.srp import LocalizerConfig, localizer_config

    cfg = LocalizerConfig(band=[300, 3000], interp=2)
    assert cfg.band == (300.0, 3000.0) and hash(cfg) == hash(
        LocalizerConfig(band=(300, 3000), interp=2)
    )
    assert localizer_config(cfg, {"field": "far"}) == LocalizerConfig(
        field="far", band=(300.0, 3000.0), interp=2
    )
    assert localizer_config(None, {}) == LocalizerConfig()
    for bad, match in [
        (dict(field="mid"), "field must be"),
        (dict(method="slow"), "method must be"),
        (dict(search="random"), "search must be"),
        (dict(interp=0), "interp must be"),
        (dict(c=-343.0), "c must be"),
        (dict(band="wide"), "band must be"),
        (dict(band=(1.0, 2.0, 3.0)), "band must be a pair"),
        (dict(chunk=0), "chunk must be"),
    ]:
        with pytest.raises(ValueError, match=match):
            LocalizerConfig(**bad)
    with pytest.raises(TypeError, match=r"\['fild'\]"):
        localizer_config(None, {"fild": "near"})
    with pytest.raises(TypeError, match="LocalizerConfig"):
        localizer_config({"field": "near"}, {})
    # a config and the same settings as keywords build the same localizer (same answers)
    rng = np.random.default_rng(3)
    mics = np.array([[0.0, 0.0], [0.3, 0.0], [0.0, 0.3], [0.3, 0.3]])
    grid = grids.near_grid_2d(1.0, 0.1)
    x = rng.standard_normal((2, 4, 256)).astype(np.float32)
    a = srp.make_localizer(mics, grid, 16000.0, LocalizerConfig(band=None), frame_len=256)(x)
    b = srp.make_localizer(mics, grid, 16000.0, frame_len=256, band=None)(x)
    np.testing.assert_array_equal(np.asarray(a.estimate), np.asarray(b.estimate))
    with pytest.raises(TypeError, match="unexpected keyword"):
        srp.make_localizer(mics, grid, 16000.0, frame_len=256, bnad=None)
