"""Tests for vinejax.metrics."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vinejax import metrics

DEG = math.pi / 180.0


def test_azimuth_error_wraps_at_180_degrees():
    est = np.array([179.0, -179.0, 350.0, 10.0, 90.0, 0.0, 725.0]) * DEG
    true = np.array([-179.0, 179.0, 10.0, 350.0, -90.0, 180.0, 0.0]) * DEG
    got = metrics.azimuth_error(est, true) / DEG
    np.testing.assert_allclose(got, [2.0, 2.0, 20.0, 20.0, 180.0, 180.0, 5.0], atol=1e-9)
    assert np.all((got >= 0) & (got <= 180.0 + 1e-9))


def test_azimuth_error_properties_random():
    rng = np.random.default_rng(0)
    a = rng.uniform(-10, 10, 1000)
    b = rng.uniform(-10, 10, 1000)
    e = metrics.azimuth_error(a, b)
    assert np.all((e >= 0) & (e <= np.pi))
    np.testing.assert_allclose(e, metrics.azimuth_error(b, a), atol=1e-12)  # symmetric
    np.testing.assert_allclose(e, metrics.azimuth_error(a + 2 * np.pi * 3, b), atol=1e-9)
    # same as the angle between the unit vectors
    u = np.stack([np.cos(a), np.sin(a)], -1)
    v = np.stack([np.cos(b), np.sin(b)], -1)
    np.testing.assert_allclose(e, metrics.angle_between(u, v), atol=1e-9)


def test_azimuth_error_broadcast_nan_and_jax():
    e = metrics.azimuth_error(np.array([0.0, np.nan]), 0.5)
    assert e[0] == pytest.approx(0.5) and np.isnan(e[1])
    ej = metrics.azimuth_error(jnp.array([3.0, -3.0]), jnp.array(-3.0))
    assert isinstance(ej, jax.Array)
    np.testing.assert_allclose(np.asarray(ej), [2 * np.pi - 6.0, 0.0], atol=1e-6)
    g = jax.grad(lambda x: metrics.azimuth_error(x, 0.2))(jnp.float32(0.5))
    assert float(g) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="broadcast"):
        metrics.azimuth_error(np.zeros(3), np.zeros(2))


def test_angle_between_precise_for_small_and_opposite_angles():
    t = 1e-7
    u = np.array([1.0, 0.0, 0.0])
    v = np.array([np.cos(t), np.sin(t), 0.0])
    assert metrics.angle_between(u, v) == pytest.approx(t, rel=1e-6)  # arccos would give 0
    w = np.array([-np.cos(t), np.sin(t), 0.0])
    assert metrics.angle_between(u, w) == pytest.approx(np.pi - t, rel=1e-12)
    # not unit length, 2-D, broadcasting
    a = metrics.angle_between(np.array([[2.0, 0.0], [0.0, 3.0]]), np.array([1.0, 1.0]))
    np.testing.assert_allclose(a, [np.pi / 4, np.pi / 4], atol=1e-12)
    assert metrics.angle_between(np.array([0.0, 1.0]), np.array([0.0, -5.0])) == pytest.approx(
        np.pi
    )


def test_angle_between_zero_vector_nan_and_gradients():
    assert np.isnan(metrics.angle_between(np.zeros(3), np.array([1.0, 0.0, 0.0])))
    f = lambda u: metrics.angle_between(u, jnp.array([1.0, 0.0, 0.0]))  # noqa: E731
    g_par = jax.grad(f)(jnp.array([1.0, 0.0, 0.0]))
    assert np.all(np.isfinite(np.asarray(g_par)))
    g = jax.grad(f)(jnp.array([0.0, 1.0, 0.0]))
    np.testing.assert_allclose(np.asarray(g), [-1.0, 0.0, 0.0], atol=1e-6)
    with pytest.raises(ValueError, match="D in"):
        metrics.angle_between(np.ones(4), np.ones(4))
    with pytest.raises(ValueError, match="last dimension"):
        metrics.angle_between(np.ones(2), np.ones(3))


def test_position_error():
    est = np.array([[0.0, 0.0], [3.0, 4.0], [np.nan, 0.0]])
    got = metrics.position_error(est, np.zeros(2))
    np.testing.assert_allclose(got[:2], [0.0, 5.0])
    assert np.isnan(got[2])
    gj = metrics.position_error(jnp.ones((4, 3)), jnp.zeros(3))
    np.testing.assert_allclose(np.asarray(gj), np.sqrt(3.0), rtol=1e-6)
    g = jax.grad(lambda x: metrics.position_error(x, jnp.zeros(3)))(jnp.zeros(3))
    assert np.all(np.isfinite(np.asarray(g)))  # finite at zero error
    with pytest.raises(ValueError, match="last dimension"):
        metrics.position_error(np.zeros((2, 3)), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="broadcast"):
        metrics.position_error(np.zeros((2, 3)), np.zeros((3, 3)))


def test_summarize_values():
    e = np.array([1.0, 2.0, 3.0, 4.0, 10.0])
    s = metrics.summarize(e)
    assert s["n"] == 5 and s["n_invalid"] == 0
    assert s["mean"] == pytest.approx(4.0)
    assert s["std"] == pytest.approx(np.std(e))
    assert s["median"] == pytest.approx(3.0)
    assert s["rmse"] == pytest.approx(np.sqrt(np.mean(e**2)))
    assert s["p90"] == pytest.approx(np.percentile(e, 90))
    assert s["max"] == pytest.approx(10.0)
    d = metrics.summarize(e * DEG, scale=1 / DEG)
    for k in ("mean", "std", "median", "rmse", "p90", "max"):
        assert d[k] == pytest.approx(s[k])


def test_summarize_invalid_handling_and_jax_input():
    e = jnp.array([1.0, jnp.nan, 3.0, jnp.inf, 100.0])
    valid = np.array([True, True, True, True, False])
    s = metrics.summarize(e, valid=valid)
    assert s["n"] == 2 and s["n_invalid"] == 3
    assert s["mean"] == pytest.approx(2.0) and s["max"] == pytest.approx(3.0)
    empty = metrics.summarize(np.array([np.nan]))
    assert empty["n"] == 0 and empty["n_invalid"] == 1 and math.isnan(empty["mean"])
    with pytest.raises(ValueError, match="valid"):
        metrics.summarize(np.ones(3), valid=np.ones(2, bool))
    with pytest.raises(ValueError, match="valid"):
        metrics.summarize(np.ones(3), valid=np.ones(3))
    with pytest.raises(ValueError, match="scale"):
        metrics.summarize(np.ones(3), scale=np.nan)


def test_metrics_jit():
    f = jax.jit(lambda a, b: metrics.angle_between(a, b))
    np.testing.assert_allclose(
        np.asarray(f(jnp.array([1.0, 0.0]), jnp.array([0.0, 2.0]))), np.pi / 2, atol=1e-6
    )
