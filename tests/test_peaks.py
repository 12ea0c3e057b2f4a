"""Peak finding: argmax, quadratic refinement, soft-argmax (grad vs finite differences)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vinejax import grids, peaks


def _bump(grid, center, width):
    d2 = np.sum((np.asarray(grid, np.float64) - center) ** 2, axis=-1)
    return np.exp(-d2 / (2 * width**2)).astype(np.float32)


def test_argmax_and_quadratic_refine_subgrid():
    g = grids.near_grid_2d(1.0, 0.05)
    truth = np.array([0.113, -0.262])
    m = jnp.asarray(_bump(g, truth, 0.08))
    est, idx = peaks.argmax(m, g)
    assert np.linalg.norm(np.asarray(est) - truth) < 0.05
    table = peaks.refine_table(g)
    ref = peaks.quadratic_refine(m, g, idx, table)
    assert np.linalg.norm(np.asarray(ref) - truth) < 0.004


def test_quadratic_refine_3d_and_directions():
    g = grids.near_grid_3d(0.6, 0.1)
    truth = np.array([0.03, -0.07, 0.12])
    m = jnp.asarray(_bump(g, truth, 0.15))
    _, idx = peaks.argmax(m, g)
    ref = peaks.quadratic_refine(m, g, idx, peaks.refine_table(g))
    assert np.linalg.norm(np.asarray(ref) - truth) < 0.01
    a = grids.azimuth_grid(5.0)
    u = grids.direction(np.radians(178.3))
    m = jnp.asarray(_bump(a, u, 0.2))
    _, idx = peaks.argmax(m, a)
    ref = peaks.quadratic_refine(m, a, idx, peaks.refine_table(a, directions=True), directions=True)
    err = np.degrees(np.arccos(np.clip(np.asarray(ref) @ u, -1, 1)))
    assert err < 0.3
    s = grids.sphere_grid(800)
    u3 = grids.direction(np.radians(-40.0), np.radians(25.0))
    m = jnp.asarray(_bump(s, u3, 0.25))
    _, idx = peaks.argmax(m, s)
    ref = peaks.quadratic_refine(m, s, idx, peaks.refine_table(s, directions=True), directions=True)
    err3 = np.degrees(np.arccos(np.clip(np.asarray(ref) @ u3, -1, 1)))
    hard = np.degrees(np.arccos(np.clip(s[int(idx)] @ u3, -1, 1)))
    assert err3 < hard and err3 < 1.5


def test_soft_argmax_directions_no_wraparound_bias():
    a = grids.azimuth_grid(1.0)
    u = grids.direction(np.radians(179.5))
    m = jnp.asarray(_bump(a, u, 0.1))
    mean, q, spread = peaks.soft_argmax(m, a, 50.0, directions=True)
    az = np.degrees(grids.azimuth_of(np.asarray(mean)))
    assert abs(((az - 179.5) + 180) % 360 - 180) < 0.5  # averaging raw angles gives ~0 deg
    np.testing.assert_allclose(float(jnp.sum(q)), 1.0, rtol=1e-5)


def test_soft_argmax_spread_penalizes_bimodal_maps():
    g = grids.near_grid_2d(2.0, 0.05)
    truth = np.array([0.0, 0.5])
    uni = _bump(g, truth, 0.05)
    bi = uni + _bump(g, -truth, 0.05)  # mirror peak
    for m, expect_small in ((uni, True), (bi, False)):
        mean, _, spread = peaks.soft_argmax(jnp.asarray(m), g, 30.0)
        loss = float(np.sum((np.asarray(mean) - truth) ** 2) + spread)
        assert (loss < 0.01) == expect_small


def test_soft_argmax_tends_to_argmax_as_temperature_falls():
    rng = np.random.default_rng(0)
    g = grids.near_grid_2d(1.0, 0.1)
    m = jnp.asarray(rng.standard_normal(len(g)).astype(np.float32))
    hard, _ = peaks.argmax(m, g)
    errs = [
        float(jnp.linalg.norm(peaks.soft_argmax(m, g, b)[0] - hard))
        for b in (1.0, 10.0, 100.0, 1e4)
    ]
    assert errs[-1] < 1e-4 and errs == sorted(errs, reverse=True)


def test_soft_argmax_gradient_matches_finite_differences():
    g = jnp.asarray(grids.near_grid_2d(1.0, 0.1))
    truth = jnp.array([0.2, -0.1])

    def f(c):
        m = jnp.exp(-jnp.sum((g - c) ** 2, -1) / (2 * 0.1**2))
        mean, _, spread = peaks.soft_argmax(m, g, 8.0)
        loc = peaks.local_soft_argmax(m, g, 5.0, radius=0.25)
        return jnp.sum((mean - truth) ** 2) + spread + jnp.sum(loc**2)

    c0 = jnp.array([0.05, 0.12])
    gr = np.asarray(jax.grad(f)(c0))
    h = 1e-3
    for i in range(2):
        e = jnp.zeros(2).at[i].set(h)
        fd = (f(c0 + e) - f(c0 - e)) / (2 * h)
        assert float(fd) == pytest.approx(float(gr[i]), rel=0.05, abs=1e-3)


def test_normalize_map_modes():
    m = jnp.array([[1.0, 2.0, 3.0, 5.0]])
    np.testing.assert_allclose(np.asarray(peaks.normalize_map(m)), [[0, 0.25, 0.5, 1]], atol=1e-6)
    with pytest.raises(ValueError, match="mode must be"):
        peaks.normalize_map(m, "z")


def test_quadratic_refine_crosses_a_ridge():
    """A ridge-shaped peak (flat along one axis, e.g. the range ridge of a near-field
    map) is not a maximum of the 3x3 fit; the refinement must still move across it."""
    g = grids.near_grid_2d(1.0, 0.05)
    x0 = 0.113
    m = np.exp(-((g[:, 0] - x0) ** 2) / (2 * 0.08**2)) * (1 + 0.01 * g[:, 1])
    m = jnp.asarray(m.astype(np.float32))
    est, idx = peaks.argmax(m, g)
    ref = np.asarray(peaks.quadratic_refine(m, g, idx, peaks.refine_table(g)))
    assert abs(float(est[0]) - x0) > 0.01  # the cell is off across the ridge
    assert abs(ref[0] - x0) < 0.003
    assert np.linalg.norm(ref - np.asarray(est)) <= 0.5 * 0.05 + 1e-6
    g3 = grids.near_grid_3d(0.6, 0.05)
    w = np.array([1.0, 2.0, 2.0]) / 3.0  # oblique ridge plane in 3D
    m3 = np.exp(-((g3 @ w - 0.071) ** 2) / (2 * 0.06**2)) * (1 + 0.01 * g3[:, 0])
    m3 = jnp.asarray(m3.astype(np.float32))
    est3, idx3 = peaks.argmax(m3, g3)
    ref3 = np.asarray(peaks.quadratic_refine(m3, g3, idx3, peaks.refine_table(g3)))
    assert abs(ref3 @ w - 0.071) < 0.5 * abs(np.asarray(est3) @ w - 0.071)


def test_saddle_and_flat_maps_stay_finite_and_close():
    g = grids.near_grid_2d(0.5, 0.05)
    x, y = g[:, 0].astype(np.float64), g[:, 1].astype(np.float64)
    table = peaks.refine_table(g)
    for m in (x * x - y * y + 0.3 * x, np.zeros(len(g)), -(x**2) + 1e-3 * y):
        mj = jnp.asarray(m.astype(np.float32))
        est, idx = peaks.argmax(mj, g)
        ref = np.asarray(peaks.quadratic_refine(mj, g, idx, table))
        assert np.all(np.isfinite(ref))
        assert np.linalg.norm(ref - np.asarray(est)) <= 0.05 + 1e-6


def test_closed_form_max_eigenvalue():
    rng = np.random.default_rng(3)
    for d in (1, 2, 3):
        h = rng.standard_normal((50, d, d))
        h = h + np.swapaxes(h, 1, 2)
        got = np.asarray(peaks.max_eig_small(jnp.asarray(h, jnp.float32)))
        np.testing.assert_allclose(got, np.linalg.eigvalsh(h)[:, -1], atol=1e-4)


def test_lattice_neighbours_match_nearest_neighbours_inside():
    from scipy.spatial import cKDTree

    for g in (grids.near_grid_2d((1.0, 0.6), 0.1), grids.near_grid_3d(0.6, 0.1)):
        t = peaks.refine_table(g)
        nb = np.asarray(t.neighbors)
        k = nb.shape[1]
        assert np.array_equal(nb[:, 0], np.arange(len(g)))  # the point itself first
        _, ref = cKDTree(g.astype(np.float64)).query(g.astype(np.float64), k=k)
        lo, hi = g.min(0) + 0.05, g.max(0) - 0.05
        inner = np.all((g > lo) & (g < hi), axis=1)
        assert inner.any()
        for a, b in zip(nb[inner], ref[inner], strict=True):
            assert set(a) == set(b)
        d = np.linalg.norm(g[nb] - g[:, None], axis=-1)  # edge blocks: <= 2 cells per axis
        assert d.max() <= np.sqrt(g.shape[1]) * 0.2 + 1e-5
        assert t.scale == pytest.approx(0.1, rel=1e-5)
