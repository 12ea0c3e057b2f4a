"""Reverberant rendering of a scene with the image-source method (pyroomacoustics).

The paper leaves reverberation to future work; this module renders the *source* of an
experiment in a shoebox room so every experiment of :mod:`vinejax.reproduce` can also run
reverberant. It wraps ``pyroomacoustics.ShoeBox`` (an optional dependency, extras
``test`` / ``bench``; it is imported inside the functions).

Scene convention: microphones and sources are given in the *array frame* of the rest of
vinejax (metres, planar arrays in the z = 0 plane). :class:`RoomScene` maps that frame
into the room by a rotation about z and a translation (:func:`fit_scene` finds one that
keeps all points inside the room with a margin); the array plane sits at ``height``.
Room absorption and the image order come from Sabine's formula
(``pyroomacoustics.inverse_sabine(rt60, room_dim)``), with uniform absorption.

The rendered signals are *linear* convolutions of the source with the room impulse
responses; the RIRs' common bulk delay (pyroomacoustics' fractional-delay filters,
``frac_delay_length // 2`` samples) is the same for every microphone, so TDOAs are
unaffected. A white source is generated longer than the output by the RIR length and the
first part is dropped, so the output is in the reverberant steady state.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

__all__ = [
    "DEFAULT_ROOM",
    "DEFAULT_RT60",
    "DEFAULT_HEIGHT",
    "RoomScene",
    "require_pyroomacoustics",
    "pyroomacoustics_available",
    "check_room",
    "fit_scene",
    "room_parameters",
    "room_impulse_responses",
    "render_source",
]

#: Default room: a 6 m x 5 m x 3 m laboratory.
DEFAULT_ROOM = (6.0, 5.0, 3.0)
#: Default reverberation time (s), a furnished lab.
DEFAULT_RT60 = 0.3
#: Default height of the array plane above the floor (m).
DEFAULT_HEIGHT = 1.0
#: Highest image-source order :func:`check_room` admits. The image count grows as the
#: cube of the order: order 40 (6 x 5 x 3 m, RT60 0.3 s) renders 6 microphones in 0.4 s,
#: order 80 in 3.2 s, order 133 (RT60 1 s) in 12 s, and a reproduction renders once per
#: condition (hundreds), so a long RT60 in a small room would run for hours.
MAX_IMAGE_ORDER = 120
#: Speed of sound of pyroomacoustics' Sabine formula (m/s).
_PRA_C = 343.0
#: What to install for the reverberant room (the ``room`` extra of the package).
INSTALL_HINT = 'pip install "vinejax[room]"'


def pyroomacoustics_available() -> bool:
    """Whether pyroomacoustics can be imported (checked without importing it)."""
    import importlib.util

    return importlib.util.find_spec("pyroomacoustics") is not None


def require_pyroomacoustics():
    """Import pyroomacoustics or raise a clear error.

    Raises:
      ImportError: naming the extra that provides it.
    """
    try:
        import pyroomacoustics as pra
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            f"reverberant rendering needs pyroomacoustics: {INSTALL_HINT} "
            "(or pip install pyroomacoustics)"
        ) from exc
    return pra


def _check_room(room_dim, rt60, height) -> tuple[tuple[float, float, float], float, float]:
    try:
        dims = tuple(float(v) for v in room_dim)
    except (TypeError, ValueError):
        raise ValueError(f"room_dim must be three lengths (m); got {room_dim!r}") from None
    if len(dims) != 3 or not all(math.isfinite(v) and v > 0 for v in dims):
        raise ValueError(f"room_dim must be three positive lengths (m); got {room_dim!r}")
    rt60 = float(rt60)
    if not math.isfinite(rt60) or rt60 <= 0:
        raise ValueError(f"rt60 must be a positive reverberation time (s); got {rt60!r}")
    height = float(height)
    if not 0 < height < dims[2]:
        raise ValueError(f"height must lie inside the room (0, {dims[2]}) m; got {height!r}")
    return dims, rt60, height


def check_room(
    room_dim,
    rt60: float,
    *,
    height: float | None = None,
    max_order: int | None = None,
) -> tuple[float, int]:
    """Check that a room and RT60 can be rendered, without importing pyroomacoustics.

    Sabine's inverse formula (as ``pyroomacoustics.inverse_sabine``) gives the wall
    absorption, which must not exceed 1 (the RT60 is too short for the room), and the
    image-source order, which must not exceed :data:`MAX_IMAGE_ORDER` (the RT60 is too
    long for the room: the rendering would take hours).

    Args:
      room_dim: ``(Lx, Ly, Lz)`` metres, each finite and > 0.
      rt60: reverberation time (s), finite and > 0.
      height: height of the array plane (default half the room height), inside the room.
      max_order: image-source order override (None: Sabine's).

    Returns:
      ``(energy_absorption, max_order)``.

    Raises:
      ValueError: naming the bad value and the range that works.
    """
    dims, rt60, _ = _check_room(
        room_dim, rt60, 0.5 * _first_three(room_dim)[2] if height is None else height
    )
    vol = dims[0] * dims[1] * dims[2]
    surf = 2.0 * (dims[0] * dims[1] + dims[0] * dims[2] + dims[1] * dims[2])
    k = 24.0 * math.log(10.0) * vol / (_PRA_C * surf)  # absorption * rt60
    absorption = k / rt60
    if absorption > 1.0:
        raise ValueError(
            f"rt60 = {rt60:g} s is too short for a {_dims(dims)} m room (Sabine needs wall "
            f"absorption {absorption:.2f} > 1): choose rt60 >= {k:.3g} s or a smaller room"
        )
    pairs = ((dims[0], dims[1]), (dims[0], dims[2]), (dims[1], dims[2]))
    r_min = min(a * b / math.hypot(a, b) for a, b in pairs)
    order = int(math.ceil(_PRA_C * rt60 / r_min - 1.0))
    if max_order is not None:
        if isinstance(max_order, bool) or int(max_order) != max_order or max_order < 0:
            raise ValueError(f"max_order must be an integer >= 0; got {max_order!r}")
        order = int(max_order)
    if order > MAX_IMAGE_ORDER:
        longest = (MAX_IMAGE_ORDER + 1) * r_min / _PRA_C
        secs = 0.4 * (order / 40.0) ** 3
        raise ValueError(
            f"rt60 = {rt60:g} s in a {_dims(dims)} m room needs image-source order {order} "
            f"(about {secs:.0f} s per rendered condition, hundreds of conditions; at most "
            f"{MAX_IMAGE_ORDER} is accepted): choose rt60 <= {longest:.2f} s or a larger room"
        )
    return float(absorption), order


def _first_three(room_dim) -> tuple[float, ...]:
    try:
        vals = tuple(float(v) for v in room_dim)
    except (TypeError, ValueError):
        raise ValueError(f"room_dim must be three lengths (m); got {room_dim!r}") from None
    if len(vals) != 3:
        raise ValueError(f"room_dim must be three positive lengths (m); got {room_dim!r}")
    return vals


def _dims(dims) -> str:
    return " x ".join(f"{v:g}" for v in dims)


@dataclasses.dataclass(frozen=True)
class RoomScene:
    """A shoebox room and the pose of the array frame inside it.

    Attributes:
      room_dim: ``(Lx, Ly, Lz)`` metres.
      rt60: reverberation time (s).
      height: z of the array plane (m).
      rotation: rotation of the array frame about z (rad).
      offset: ``(2,)`` room xy position of the array-frame origin (m).
    """

    room_dim: tuple[float, float, float] = DEFAULT_ROOM
    rt60: float = DEFAULT_RT60
    height: float = DEFAULT_HEIGHT
    rotation: float = 0.0
    offset: tuple[float, float] = (DEFAULT_ROOM[0] / 2, DEFAULT_ROOM[1] / 2)

    def to_room(self, points) -> np.ndarray:
        """Array-frame points ``(K, 2|3)`` -> room coordinates ``(K, 3)`` (m)."""
        p = np.atleast_2d(np.asarray(points, np.float64))
        if p.shape[-1] not in (2, 3):
            raise ValueError(f"points must have shape (K, 2) or (K, 3); got {p.shape}")
        c, s = math.cos(self.rotation), math.sin(self.rotation)
        xy = p[:, :2] @ np.array([[c, s], [-s, c]]) + np.asarray(self.offset)[None, :]
        z = self.height + (p[:, 2] if p.shape[-1] == 3 else 0.0)
        return np.column_stack([xy, np.broadcast_to(z, (p.shape[0],))])

    def contains(self, points, margin: float = 0.0) -> np.ndarray:
        """``(K,)`` bool: points (array frame) inside the room with ``margin`` (m)."""
        q = self.to_room(points)
        lo = margin
        hi = np.asarray(self.room_dim) - margin
        return np.all((q >= lo) & (q <= hi), axis=-1)


def fit_scene(
    points,
    room_dim=DEFAULT_ROOM,
    rt60: float = DEFAULT_RT60,
    *,
    height: float = DEFAULT_HEIGHT,
    margin: float = 0.3,
    step_deg: float = 5.0,
) -> RoomScene | None:
    """Place the array frame in the room so that every point fits with ``margin``.

    Tries rotations 0, +step, -step, ... up to 180 degrees and, for each, centres the
    points' bounding box in the room; returns the first pose that fits (the smallest
    rotation), or None if none does.

    Args:
      points: ``(K, 2|3)`` array-frame points that must be in the room (microphones and
        sources), metres.
      room_dim, rt60, height: the room (see :class:`RoomScene`).
      margin: minimum distance to every wall (m).
      step_deg: rotation search step (degrees).

    Returns:
      A :class:`RoomScene`, or None when the points cannot fit.
    """
    dims, rt60, height = _check_room(room_dim, rt60, height)
    p = np.atleast_2d(np.asarray(points, np.float64))
    if p.ndim != 2 or p.shape[-1] not in (2, 3) or not np.all(np.isfinite(p)):
        raise ValueError(f"points must be a finite (K, 2|3) array; got shape {p.shape}")
    if p.shape[-1] == 3 and not np.all(
        (height + p[:, 2] >= margin) & (height + p[:, 2] <= dims[2] - margin)
    ):
        return None
    n = int(round(180.0 / step_deg))
    for i in range(2 * n + 1):
        k = (i + 1) // 2 * (1 if i % 2 else -1)
        rot = math.radians(k * step_deg)
        scene = RoomScene(dims, rt60, height, rot, (0.0, 0.0))
        q = scene.to_room(p)[:, :2]
        lo, hi = q.min(axis=0), q.max(axis=0)
        if np.all(hi - lo <= np.asarray(dims[:2]) - 2 * margin):
            offset = tuple(float(v) for v in 0.5 * np.asarray(dims[:2]) - 0.5 * (lo + hi))
            return RoomScene(dims, rt60, height, rot, offset)
    return None


def room_parameters(
    room_dim=DEFAULT_ROOM, rt60: float = DEFAULT_RT60, *, max_order: int | None = None
) -> tuple[float, int]:
    """Sabine energy absorption and image-source order for a room and RT60.

    ``max_order`` is the order that will be rendered (None: Sabine's); it is what
    :func:`check_room` limits.

    Returns:
      ``(energy_absorption, max_order)`` from ``pyroomacoustics.inverse_sabine``.

    Raises:
      ValueError: if the RT60 is unreachable for that room (absorption > 1).
    """
    dims, rt60, _ = _check_room(room_dim, rt60, 0.5 * _first_three(room_dim)[2])
    # before pyroomacoustics: a clear message, and no hour-long render
    check_room(dims, rt60, max_order=max_order)
    pra = require_pyroomacoustics()
    try:
        absorption, order = pra.inverse_sabine(rt60, list(dims))
    except ValueError as exc:
        raise ValueError(
            f"rt60 = {rt60} s is too short for a {dims} m room (Sabine needs absorption "
            f"> 1): choose a longer rt60 or a larger room ({exc})"
        ) from None
    return float(absorption), int(order)


def room_impulse_responses(
    mics,
    source,
    fs: float,
    scene: RoomScene,
    *,
    max_order: int | None = None,
) -> list[np.ndarray]:
    """Room impulse responses from one source to every microphone.

    Args:
      mics: ``(M, 2|3)`` array-frame microphone positions (m).
      source: ``(2|3,)`` array-frame source position (m).
      fs: sample rate (Hz).
      scene: the room and the array pose.
      max_order: image-source order (default: Sabine's, see :func:`room_parameters`).

    Returns:
      M impulse responses (1-D float64 arrays, lengths may differ).

    Raises:
      ValueError: if a microphone or the source lies outside the room.
    """
    pra = require_pyroomacoustics()
    if not (math.isfinite(fs) and fs > 0):
        raise ValueError(f"fs must be a positive sample rate (Hz); got {fs!r}")
    m = np.atleast_2d(np.asarray(mics, np.float64))
    s = np.asarray(source, np.float64).reshape(1, -1)
    if s.shape[-1] != m.shape[-1]:
        raise ValueError(f"source must have {m.shape[-1]} coordinates like mics; got {s.shape}")
    pts = np.vstack([m, s])
    inside = scene.contains(pts)
    if not np.all(inside):
        bad = np.nonzero(~inside)[0].tolist()
        raise ValueError(
            f"points {bad} (mics first, then the source) lie outside the {scene.room_dim} m "
            "room for this pose: use fit_scene or a larger room"
        )
    absorption, order = room_parameters(scene.room_dim, scene.rt60, max_order=max_order)
    if max_order is not None:
        order = int(max_order)
    room = pra.ShoeBox(
        list(scene.room_dim),
        fs=int(round(fs)),
        materials=pra.Material(absorption),
        max_order=order,
    )
    q = scene.to_room(pts)
    room.add_source(q[-1].tolist())
    room.add_microphone_array(q[:-1].T)
    room.compute_rir()
    return [np.asarray(room.rir[i][0], np.float64) for i in range(m.shape[0])]


def render_source(
    rng: np.random.Generator,
    mics,
    source,
    fs: float,
    n_samples: int,
    scene: RoomScene,
    *,
    signal=None,
    max_order: int | None = None,
    reference=None,
) -> tuple[np.ndarray, float]:
    """Reverberant source signals at the microphones, and the source power at a reference.

    Args:
      rng: numpy Generator for the white source (used when ``signal`` is None).
      mics: ``(M, D)`` array-frame microphone positions (m).
      source: ``(D,)`` array-frame source position (m).
      fs: sample rate (Hz).
      n_samples: output length T.
      scene: room and pose.
      signal: optional source samples ``(T_s,)`` (default: unit-variance white noise,
        long enough to reach the steady state).
      max_order: image-source order (default Sabine's).
      reference: ``(D,)`` point whose received power is returned (default the mic
        centroid): the paper's SNR is defined there, as a sound level meter would see
        the direct + reverberant field.

    Returns:
      ``(signals (M, T) float64, reference_power)``.
    """
    from scipy.signal import fftconvolve

    if int(n_samples) != n_samples or n_samples < 1:
        raise ValueError(f"n_samples must be a positive integer; got {n_samples!r}")
    m = np.atleast_2d(np.asarray(mics, np.float64))
    ref = np.mean(m, axis=0) if reference is None else np.asarray(reference, np.float64)
    rirs = room_impulse_responses(np.vstack([m, ref[None]]), source, fs, scene, max_order=max_order)
    n_rir = max(len(h) for h in rirs)
    h = np.zeros((len(rirs), n_rir))
    for i, r in enumerate(rirs):
        h[i, : len(r)] = r
    if signal is None:
        sig = rng.standard_normal(int(n_samples) + n_rir)
    else:
        sig = np.asarray(signal, np.float64).reshape(-1)
        if sig.size < 1 or not np.all(np.isfinite(sig)):
            raise ValueError("signal must be a non-empty finite 1-D array")
    y = fftconvolve(sig[None, :], h, axes=-1)
    start = n_rir if signal is None else 0
    y = y[:, start : start + int(n_samples)]
    if y.shape[1] < n_samples:
        y = np.pad(y, ((0, 0), (0, int(n_samples) - y.shape[1])))
    ref_power = float(np.mean(y[-1] ** 2))
    return y[:-1], ref_power
