"""Tests of the differentiable design objective (vinejax.design.objective).

Cost model: at these tiny shapes the run time is XLA compilation, not arithmetic.
So every test jits one function (built once per module where tests share it),
PRNG draws over many keys go through ``lax.map`` (a batched threefry compiles
~3x slower than an unbatched one), and test-owned jits use cheap XLA compile
options (``FAST_COMPILE``).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vinejax import geometry, peaks, srp
from vinejax.design import (
    DesignParams,
    ObjectiveConfig,
    PathSpec,
    ScenarioSpec,
    draw_scenarios,
    far_auto_weights,
    make_objective,
    pair_maps,
    params_to_mics,
    room_images,
    room_transfer,
    soft_errors,
    stage_setup,
    synthesize_band,
)
from vinejax.grids import azimuth_grid
from vinejax.simulate import propagation, simulate_spectra

# XLA compile options for test-owned jits: LLVM backend optimisation off and the
# classic (not MLIR) CPU fusion emitters. The function computed is the same (results
# agree to float32 rounding); compiling is 3-4x faster, and at these tiny shapes
# compiling is what the tests spend their time on.
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_cpu_use_fusion_emitters": False}
fast_jit = functools.partial(jax.jit, compiler_options=FAST_COMPILE)

TINY = dict(
    band=(500.0, 1500.0),
    bin_step=4,
    near_extent=1.6,
    near_resolution=0.1,
    far_step_deg=6.0,
    stages=(2, 3),
    stage_weights=(0.3, 0.7),
)


@pytest.fixture(scope="module")
def tiny():
    # white noise: this test is about the gradient, not the noise field. 3 near
    # scenarios in chunks of 2 keep the padded last chunk in the graph.
    spec = ScenarioSpec(
        n_near=3,
        n_far=2,
        near_distance=(0.4, 0.7),
        snr_db=(10.0, 10.0),
        noise="white",
        mic_sigma=0.01,
    )
    scen = draw_scenarios(spec, 3, seed=3)
    cfg = ObjectiveConfig(**TINY)
    obj = make_objective(scen, spec, cfg, chunk=2)
    ps = PathSpec(n_mics=3, lead=0.0, tail=0.05, seg_length=0.15, kappa_max=6.0)

    def f(v, h, beta):
        return obj.fn(params_to_mics(DesignParams(v, h), ps), beta)[0]

    vg = fast_jit(jax.value_and_grad(f, argnums=(0, 1)))
    return spec, scen, cfg, obj, ps, vg


def test_gradient_finite_and_matches_finite_differences(tiny):
    _, _, _, _, ps, vg = tiny
    # a generic curved, non-symmetric path (curvature 2.2-3.0 1/m, inside kappa_max),
    # away from the kinks where the argmax cell of a map switches
    v0 = jnp.asarray(0.45 + 0.08 * np.sin(np.arange(ps.n_segments) + 1.0), jnp.float32)
    h0 = jnp.float32(-0.5)
    val, (gv, gh) = vg(v0, h0, 15.0)
    assert np.isfinite(float(val))
    assert np.all(np.isfinite(np.asarray(gv))) and np.isfinite(float(gh))
    assert float(jnp.linalg.norm(gv)) > 0
    rng = np.random.default_rng(0)
    d = jnp.asarray(rng.standard_normal(v0.shape), jnp.float32)
    d = d / jnp.linalg.norm(d)
    eps = 2e-3  # small: the min-max normalisation has kinks where the argmax cell switches
    fp = float(vg(v0 + eps * d, h0, 15.0)[0])
    fm = float(vg(v0 - eps * d, h0, 15.0)[0])
    fd = (fp - fm) / (2 * eps)
    an = float(jnp.dot(gv, d))
    assert abs(fd - an) <= 0.15 * abs(an) + 2e-3, (fd, an)
    hp = float(vg(v0, h0 + eps, 15.0)[0])
    hm = float(vg(v0, h0 - eps, 15.0)[0])
    assert abs((hp - hm) / (2 * eps) - float(gh)) <= 0.15 * abs(float(gh)) + 2e-3


@functools.partial(fast_jit, static_argnames=("form", "directions"))
def _soft(maps, grid, truth, beta, *, form, directions):
    return soft_errors(maps, grid, truth, beta, form=form, directions=directions)


def test_soft_error_tends_to_hard_argmax_error():
    rng = np.random.default_rng(1)
    grid = jnp.asarray(
        np.stack(np.meshgrid(np.linspace(-1, 1, 21), np.linspace(-1, 1, 21)), -1).reshape(-1, 2),
        jnp.float32,
    )
    maps = jnp.asarray(rng.standard_normal((8, grid.shape[0])), jnp.float32)
    truth = jnp.asarray(rng.uniform(-1, 1, (8, 2)), jnp.float32)
    hard_est, _ = peaks.argmax(maps, grid)
    hard = np.linalg.norm(np.asarray(hard_est - truth), axis=-1)
    gaps = []
    for beta in (5.0, 50.0, 500.0, 5000.0):
        for form in ("gibbs", "expected_distance", "mean"):
            soft = np.asarray(_soft(maps, grid, truth, beta, form=form, directions=False))
            if form == "gibbs":
                gaps.append(np.max(np.abs(soft - hard)))
            if beta == 5000.0:
                np.testing.assert_allclose(soft, hard, atol=2e-3)
    assert gaps[0] > gaps[-1] and gaps[-1] < 2e-3
    # far field: angles
    fgrid = jnp.asarray(
        np.stack([np.cos(np.arange(60) * np.pi / 30), np.sin(np.arange(60) * np.pi / 30)], -1),
        jnp.float32,
    )
    fmaps = jnp.asarray(rng.standard_normal((5, 60)), jnp.float32)
    u = jnp.asarray([[1.0, 0.0]] * 5, jnp.float32)
    est, _ = peaks.argmax(fmaps, fgrid)
    hard = np.arccos(np.clip(np.asarray(est) @ np.array([1.0, 0.0]), -1, 1))
    soft = np.asarray(_soft(fmaps, fgrid, u, 5000.0, form="gibbs", directions=True))
    np.testing.assert_allclose(soft, hard, atol=2e-3)


def test_gibbs_form_penalizes_bimodal_map():
    grid = jnp.asarray([[-1.0, 0.0], [0.0, 0.0], [1.0, 0.0]], jnp.float32)
    truth = jnp.asarray([0.0, 0.0], jnp.float32)
    bimodal = jnp.asarray([1.0, 0.0, 1.0], jnp.float32)  # mirror peaks, mean at the truth
    mean_err = float(_soft(bimodal, grid, truth, 50.0, form="mean", directions=False))
    gibbs = float(_soft(bimodal, grid, truth, 50.0, form="gibbs", directions=False))
    assert mean_err < 1e-3 and gibbs > 0.9


def _band(key, mics, src, freqs, noise):
    return synthesize_band(
        key,
        mics,
        src,
        jnp.float32(0.0),
        freqs,
        nfft=2048,
        field="near",
        noise=noise,
        mixing=None,
        noise_sources=jnp.zeros((0, 2)),
        noise_source_fraction=0.5,
        sensor_noise_db=None,
        c=343.0,
    )


@functools.partial(fast_jit, static_argnames=("bins",))
def _band_vs_simulator(key, mics, src, *, bins):
    """Noise-free band synthesis, the simulator's spectra, and 400 white-noise frames."""
    b = np.asarray(bins)
    freqs = jnp.asarray(b * 44100.0 / 2048, jnp.float32)
    mine = _band(key, mics, src, freqs, "none")
    ref = simulate_spectra(key, mics, src, 44100.0, 1, 2048, noise="none", reference=jnp.zeros(2))
    # lax.map, not vmap: same frames, one unbatched PRNG draw to compile
    x = jax.lax.map(lambda k: _band(k, mics, src, freqs, "white"), jax.random.split(key, 400))
    _, gain = propagation(mics, src, field="near", reference=jnp.zeros(2))
    return mine, ref[0][:, b], x, gain


def test_band_synthesis_matches_simulator_phases():
    mics = jnp.asarray(geometry.preset("circle", n_mics=4).positions())
    src = jnp.asarray([0.6, 0.3], jnp.float32)
    mine, ref, x, gain = _band_vs_simulator(
        jax.random.PRNGKey(0), mics, src, bins=tuple(range(30, 140, 7))
    )
    # source-only frames: the PHAT cross-spectra do not depend on the source draw
    a = srp.phat(mine)
    b = srp.phat(ref)
    np.testing.assert_allclose(
        np.asarray(a[1:] * jnp.conj(a[:1])), np.asarray(b[1:] * jnp.conj(b[:1])), atol=2e-4
    )
    # power: E|X_m|^2 = N (g_m^2 + noise) like an rfft of unit-variance white noise
    power = np.asarray(jnp.mean(jnp.abs(x) ** 2, axis=(0, 2))) / 2048
    np.testing.assert_allclose(power, np.asarray(gain) ** 2 + 1.0, rtol=0.1)


def test_pair_maps_equal_core_exact_map():
    rng = np.random.default_rng(2)
    mics = jnp.asarray(rng.uniform(-0.4, 0.4, (4, 2)), jnp.float32)
    grid = jnp.asarray(rng.uniform(-1, 1, (50, 2)), jnp.float32)
    spec = jnp.asarray(
        rng.standard_normal((3, 4, 1025)) + 1j * rng.standard_normal((3, 4, 1025)), jnp.complex64
    )
    band = (300.0, 3000.0)
    bins = srp.band_bins(2048, 44100.0, band)
    omega = jnp.asarray(2 * np.pi * bins * 44100.0 / 2048, jnp.float32)

    @fast_jit
    def both(spec, mics, grid):
        mine = pair_maps(spec[..., bins], mics, grid, omega, field="near", c=343.0).sum(1)
        ref = srp.srp_map_from_spectra(spec, mics, grid, 44100.0, 2048, field="near", band=band)
        return mine, ref

    mine, ref = both(spec, mics, grid)
    np.testing.assert_allclose(np.asarray(mine), np.asarray(ref), atol=2e-3)


def test_stage_setup_and_bad_input():
    masks, w = stage_setup(5, (2, 5), (1.0, 3.0))
    np.testing.assert_array_equal(masks, [[1, 1, 0, 0, 0], [1, 1, 1, 1, 1]])
    np.testing.assert_allclose(w, [0.25, 0.75])
    with pytest.raises(ValueError, match="stage_weights"):
        stage_setup(5, (2, 5), (0.0, 0.0))
    with pytest.raises(ValueError, match="stages"):
        stage_setup(5, (1, 5), None)
    with pytest.raises(ValueError, match="weights are zero"):
        ObjectiveConfig(near_weight=0.0, far_weight=0.0)
    with pytest.raises(ValueError, match="stage_weights"):
        ObjectiveConfig(stages=(3, 4), stage_weights=(0.0, 0.0))
    with pytest.raises(ValueError, match="empty"):
        ScenarioSpec(n_near=0, n_far=0)
    with pytest.raises(ValueError, match="form"):
        ObjectiveConfig(form="median")
    spec = ScenarioSpec(n_near=0, n_far=3)
    scen = draw_scenarios(spec, 3)
    with pytest.raises(ValueError, match="near-field"):
        make_objective(scen, spec, ObjectiveConfig(near_weight=1.0, far_weight=0.0))
    with pytest.raises(ValueError, match="far_reference"):  # constraint without a reference
        make_objective(scen, spec, ObjectiveConfig(far_limit_weight=1.0))
    with pytest.raises(ValueError, match="shape"):
        make_objective(scen, spec, ObjectiveConfig(far_limit_weight=1.0), far_reference=np.zeros(3))
    with pytest.raises(ValueError, match="far_limit_margin"):
        ObjectiveConfig(far_limit_margin=0.0)


def test_objective_takes_a_fresh_draw_and_reverberation(tiny):
    # one compile: a reverberant near-field-only tiny objective, the draw as an argument
    _, _, _, _, ps, _ = tiny
    spec = ScenarioSpec(
        n_near=2, near_distance=(0.4, 0.7), snr_db=(10.0, 10.0), noise="white", mic_sigma=0.01
    )
    scen = draw_scenarios(spec, 3, seed=3)
    rcfg = ObjectiveConfig(**{**TINY, "far_weight": 0.0}, rt60=0.4, reverb_order=1)
    robj = make_objective(scen, spec, rcfg, chunk=2)

    def f(mics, sc):
        return robj.fn(mics, 15.0, sc)[0]

    rvg = fast_jit(jax.value_and_grad(f))
    v0 = jnp.asarray(0.45 + 0.08 * np.sin(np.arange(ps.n_segments) + 1.0), jnp.float32)
    h0 = jnp.float32(-0.5)
    mics = params_to_mics(DesignParams(v0, h0), ps)
    other = draw_scenarios(spec, 3, seed=3, epoch=1)
    val_a, g = rvg(mics, scen)
    val_b, _ = rvg(mics, other)
    assert np.isfinite(float(val_a)) and np.isfinite(float(val_b))
    assert np.all(np.isfinite(np.asarray(g))) and float(jnp.linalg.norm(g)) > 0
    assert float(val_a) != float(val_b)  # the fresh draw is used
    # same-shape check and bad input
    with pytest.raises(ValueError, match="shapes"):
        robj.fn(jnp.zeros((3, 2)), 15.0, draw_scenarios(spec, 4, seed=3))
    far_src = ScenarioSpec(n_near=2, near_distance=(4.0, 4.5), noise="white")
    with pytest.raises(ValueError, match="outside"):
        make_objective(draw_scenarios(far_src, 3), far_src, rcfg)
    with pytest.raises(ValueError, match="rt60"):
        ObjectiveConfig(rt60=-0.1)
    with pytest.raises(ValueError, match="room_height"):
        ObjectiveConfig(rt60=0.3, room_height=5.0)
    with pytest.raises(ValueError, match="epoch"):
        draw_scenarios(spec, 3, seed=3, epoch=-1)


def test_room_transfer_matches_pyroomacoustics():
    pytest.importorskip("pyroomacoustics")
    import pyroomacoustics as pra

    from vinejax.room import RoomScene, room_impulse_responses

    fs, nfft = 16000.0, 8192
    mics = np.array([[0.0, 0.3], [0.2, -0.1], [-0.3, 0.05]])
    src = np.array([1.2, 0.4])
    images = room_images((6.0, 5.0, 3.0), 0.3, height=1.0, max_order=2)
    assert images.amp.size == 25 and images.amp[0] == 1.0  # order <= 2: 1 + 6 + 18
    scene = RoomScene((6.0, 5.0, 3.0), 0.3, 1.0, 0.0, (3.0, 2.5))
    rirs = room_impulse_responses(np.vstack([mics, [[0.0, 0.0]]]), src, fs, scene, max_order=2)
    h = np.zeros((len(rirs), nfft))
    for i, r in enumerate(rirs):
        h[i, : len(r)] = r
    k = np.arange(160, 1500, 97)  # 310 Hz - 2.9 kHz (pyroomacoustics high-passes below)
    om = 2 * np.pi * k * fs / nfft
    m32, s32 = jnp.asarray(mics, jnp.float32), jnp.asarray(src, jnp.float32)
    mine, ref_pow = room_transfer(m32, s32, images, jnp.asarray(om), 343.0)
    r0 = float(np.linalg.norm(src))
    bulk = pra.constants.get("frac_delay_length") // 2 / fs  # the RIRs' common delay
    ref = np.fft.rfft(h, axis=-1)[:, k] * r0 * np.exp(1j * om * (r0 / 343.0 + bulk))
    err = np.abs(np.asarray(mine) - ref[:3]) / np.mean(np.abs(ref[:3]))
    assert err.max() < 0.08, err.max()
    # order 0 (direct path only) is the anechoic model of the simulator
    direct, _ = room_transfer(
        m32, s32, room_images((6.0, 5.0, 3.0), 0.3, height=1.0, max_order=0), jnp.asarray(om), 343.0
    )
    tau, gain = propagation(m32, s32, field="near", reference=jnp.zeros(2))
    anech = np.asarray(gain)[:, None] * np.exp(-1j * om[None] * np.asarray(tau)[:, None])
    np.testing.assert_allclose(np.asarray(direct), anech, atol=2e-3)
    assert np.abs(np.asarray(mine) - anech).max() > 0.1  # reflections change the response
    np.testing.assert_allclose(float(ref_pow), np.mean(np.abs(ref[3]) ** 2), rtol=0.08)


def test_far_auto_weights_follow_the_core_auto_band():
    mics = jnp.asarray([[0.0, 0.0], [0.3, 0.0], [0.55, 0.2], [0.1, 0.62]], jnp.float32)
    masks, _ = stage_setup(4, (3, 4), None)
    pairs = srp.pair_indices(4)
    pw = jnp.asarray(masks[:, pairs[:, 0]] * masks[:, pairs[:, 1]])
    freqs = jnp.arange(1, 400) * (44100.0 / 2048)
    w = np.asarray(
        far_auto_weights(
            mics, pw, freqs, step_deg=1.0, far_range=2.0, c=343.0, bin_width=44100.0 / 2048
        )
    )
    grid = azimuth_grid(1.0)
    for t, n in enumerate((3, 4)):
        fmax = srp.auto_band(grid, np.asarray(mics[:n]), "far", 44100.0, 343.0)[1]
        cross = float(np.asarray(freqs)[np.argmin(np.abs(w[t] - 0.5))])
        assert abs(cross - fmax) < 0.03 * fmax + 44100.0 / 2048, (t, cross, fmax)
    assert w[1].sum() < w[0].sum()  # the wider 4-mic stage gets fewer bins
    # plane waves (far_range = inf): only the grid rule c / (d step) is left
    w_inf = np.asarray(
        far_auto_weights(
            mics, pw, freqs, step_deg=1.0, far_range=math.inf, c=343.0, bin_width=44100.0 / 2048
        )
    )
    assert np.all(w_inf >= w - 1e-6) and np.all(np.isfinite(w_inf))
    assert w_inf[1].sum() > w[1].sum()
    with pytest.raises(ValueError, match="far_band"):
        ObjectiveConfig(far_band="wide")
    with pytest.raises(ValueError, match="far_range"):
        ObjectiveConfig(far_range=0.0)
    assert ObjectiveConfig(far_range=math.inf).far_range == math.inf
