"""Tests of the reverberant scene rendering (vinejax.room)."""

import math

import numpy as np
import pytest

from vinejax import room

pytest.importorskip("pyroomacoustics")

FS = 16000.0
MICS = np.array([[0.0, -0.3], [0.3, 0.0], [0.0, 0.3], [-0.3, 0.0]])


def test_fit_scene_rotates_to_fit():
    scene = room.fit_scene(np.vstack([MICS, [[0.0, 0.0]]]), (6, 5, 3))
    assert scene.rotation == 0.0 and np.all(scene.contains(MICS, 0.3))
    far = np.array([[0.0, 0.0], [2.9, 5.02]])  # 5.8 m at 60 deg: needs a rotation in 6 x 5
    scene = room.fit_scene(far, (6, 5, 3))
    assert scene is not None and scene.rotation != 0.0 and np.all(scene.contains(far, 0.29))
    assert room.fit_scene(np.array([[0.0, 0.0], [9.0, 0.0]]), (6, 5, 3)) is None


def test_render_source_direct_path_delays_and_reverb():
    scene = room.RoomScene((6.0, 5.0, 3.0), 0.3, 1.0, 0.0, (3.0, 2.5))
    src = np.array([2.0, 0.0])
    rng = np.random.default_rng(0)
    y, p_ref = room.render_source(rng, MICS, src, FS, 8000, scene, max_order=6)
    assert y.shape == (4, 8000) and p_ref > 0
    rirs = room.room_impulse_responses(MICS, src, FS, scene, max_order=6)
    peaks = np.array([np.argmax(np.abs(h)) for h in rirs])
    d = np.linalg.norm(MICS - src, axis=1)
    np.testing.assert_allclose(peaks - peaks.min(), (d - d.min()) * FS / 343.0, atol=1.5)
    tail = [np.sum(h[int(0.02 * FS) :] ** 2) / np.sum(h**2) for h in rirs]
    assert min(tail) > 0.05  # reflections carry energy
    anech = room.room_impulse_responses(MICS, src, FS, scene, max_order=0)
    assert max(np.sum(h[int(0.02 * FS) :] ** 2) for h in anech) < 1e-6


def test_room_parameters_and_errors():
    absorption, order = room.room_parameters((6, 5, 3), 0.3)
    assert 0 < absorption < 1 and order > 5
    with pytest.raises(ValueError, match="rt60"):
        room.room_parameters((6, 5, 3), 0.01)
    with pytest.raises(ValueError, match="room_dim"):
        room.fit_scene(MICS, (6, 5))
    scene = room.RoomScene((6.0, 5.0, 3.0), 0.3, 1.0, math.pi / 4, (0.5, 0.5))
    with pytest.raises(ValueError, match="outside"):
        room.room_impulse_responses(MICS, np.array([-2.0, 0.0]), FS, scene, max_order=1)
