"""Tests of the wall / body / tail acoustic models (vinejax.placement)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import hankel1, jv, jvp, yv

from vinejax import geometry, placement
from vinejax.simulate import simulate_frames

FS = 44100.0
N = 2048
FREQS = np.fft.rfftfreq(N, 1.0 / FS)
A = 0.5 * geometry.BODY_DIAMETER


@pytest.fixture(scope="module")
def models():
    out = {}
    for p in ("wall", "body", "tail"):
        arr = geometry.preset("circle", placement=p)
        out[p] = (arr, np.asarray(arr.positions(), np.float64), placement.placement_model(arr))
    return out


def test_bessel_recurrences_match_scipy():
    x = np.array([1e-3, 0.3, 1.0, 4.0, 12.0, 27.0])
    j = placement.bessel_j(40, x)
    y = placement.bessel_y(40, x)
    n = np.arange(41)[:, None]
    np.testing.assert_allclose(j, jv(n, x[None]), atol=1e-13)
    ref = yv(n, x[None])
    ok = np.abs(ref) < 1e100
    np.testing.assert_allclose(y[ok], ref[ok], rtol=1e-10)


def test_transparent_and_rigid_limits():
    x = np.array([0.5, 2.0, 8.0, 25.0])
    np.testing.assert_allclose(placement.cylinder_response(x, -1.0, mu=0.0), 1.0, atol=1e-9)
    lit = np.abs(placement.cylinder_response(x, -1.0, mu=1e8))
    shadow = np.abs(placement.cylinder_response(x, 1.0, mu=1e8))
    assert np.all(np.diff(lit) > 0) and lit[-1] == pytest.approx(2.0, abs=0.02)  # doubling
    assert np.all(np.diff(shadow) < 0) and shadow[-1] < 0.2
    # rigid cylinder reference: p = sum eps_n i^n [J_n - J_n'/H_n' H_n] cos(n phi)
    xx, n = 3.0, np.arange(30)
    c = jv(n, xx) - jvp(n, xx) / (jvp(n, xx) + 1j * (yv(n - 1, xx) - yv(n + 1, xx)) / 2) * (
        hankel1(n, xx)
    )
    ref = np.sum(np.where(n == 0, 1, 2) * 1j**n * c * np.cos(n * np.pi))
    got = placement.cylinder_response(xx, -1.0, mu=1e12) * np.exp(-1j * xx)
    assert got == pytest.approx(ref, rel=1e-6)


def test_flat_wall_mass_law_numbers():
    t = placement.mass_law_transmission(np.array([1000.0, 5000.0, 10000.0]))
    tl = -20 * np.log10(np.abs(t))
    np.testing.assert_allclose(tl, [1.7, 11.2, 17.0], atol=0.1)
    alpha = np.imag(placement.duct_wavenumber(1000.0))
    assert alpha == pytest.approx(0.19, abs=0.02)  # Np/m, 5 mm slit


def test_shadow_side_is_delayed_and_attenuated(models):
    # a plane wave from +x reaches the x>0 wall mic directly and the x<0 mic behind the tube
    _, mics, model = models["wall"]
    h = model.response(FREQS, mics, np.array([1.0, 0.0]), field="far")
    lit, dark = int(np.argmax(mics[:, 0])), int(np.argmin(mics[:, 0]))
    band = (FREQS > 3000) & (FREQS < 12000)
    assert np.mean(np.abs(h[dark, band])) < 0.8 * np.mean(np.abs(h[lit, band]))
    gd = -np.diff(np.unwrap(np.angle(h[dark]))) / np.diff(2 * np.pi * FREQS)
    assert np.median(gd[band[1:]]) > 0  # creeping wave arrives after the free field


def test_tail_tip_path_dominates_high_frequencies(models):
    _, mics, model = models["tail"]
    near = model._tip_path(FREQS, mics, np.array([0.3, -0.7]), "near")
    assert near.shape == (5, FREQS.size)
    # closer to the tip (shorter lumen) -> stronger tip path
    order = np.argsort(model.duct_lengths)
    amp = np.abs(near[:, 500])
    assert np.all(np.diff(amp[order]) < 0)
    h = model.response(FREQS, mics, np.array([0.3, -0.7]))
    assert np.all(np.isfinite(h)) and np.std(np.abs(h[:, FREQS > 5000])) > 0.1


def test_ambient_gain_properties(models):
    g_wall = models["wall"][2].ambient_gain(FREQS)
    g_body = models["body"][2].ambient_gain(FREQS)
    g_tail = models["tail"][2].ambient_gain(FREQS)
    assert g_wall.shape == (5, FREQS.size)
    np.testing.assert_allclose(g_wall[:, 1], 1.0, atol=0.05)  # low frequency: no tube effect
    assert np.all(g_wall[:, FREQS > 8000] > 1.0)  # surface pressure build-up
    assert np.all(np.isfinite(g_body)) and np.all(g_body > 0)
    # tail: the capsule with the longest lumen gets the least high-frequency ambient
    i_long = int(np.argmax(models["tail"][2].duct_lengths))
    assert g_tail[i_long, -10] == pytest.approx(g_tail[:, -10].min())


def test_hook_matches_array_transfer_in_simulator(models):
    _, mics, model = models["wall"]
    src = np.array([0.4, -0.6])
    key = jax.random.PRNGKey(3)
    h = model.response(FREQS, mics, src).astype(np.complex64)
    a = simulate_frames(key, mics, src, FS, 2, N, snr_db=20.0, transfer=h)
    b = simulate_frames(key, mics, src, FS, 2, N, snr_db=20.0, transfer=model)
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=2e-4)
    c = simulate_frames(key, mics, src, FS, 2, N, snr_db=20.0)
    assert float(jnp.max(jnp.abs(a - c))) > 1e-2  # the mounting changes the signals


def test_free_placement_is_identity():
    arr = geometry.preset("linear", placement="centerline")
    model = placement.placement_model(arr)
    assert model.placement == "free"
    mics = np.asarray(arr.positions())
    np.testing.assert_array_equal(model.response(FREQS, mics, np.array([1.0, 2.0])), 1.0)


def test_bad_inputs():
    arr = geometry.preset("circle", placement="wall")
    with pytest.raises(ValueError, match="placement"):
        placement.placement_model(arr, "roof")
    with pytest.raises(ValueError, match="VineArray"):
        placement.placement_model(np.zeros((5, 2)))
    model = placement.placement_model(arr)
    with pytest.raises(ValueError, match="mics"):
        model.response(FREQS, np.zeros((4, 2)), np.ones(2))
    with pytest.raises(ValueError, match="unit vector"):
        model.response(FREQS, np.asarray(arr.positions()), np.array([2.0, 0.0]), field="far")
    with pytest.raises(ValueError, match="gap_height"):
        placement.placement_model(arr, gap_height=0.0)
