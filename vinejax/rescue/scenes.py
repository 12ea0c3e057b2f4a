"""Simulated rescue scenes: rooms, speech, knocks, bursts, noise, static and moving sources.

Test and benchmark data for issue 15 that nobody here tuned: a reverberant room from
pyroomacoustics (image-source method, RT60 0.3-0.6 s, through :mod:`vinejax.room`),
diffuse plus directional noise at a stated SNR, and sources that sound like a rescue:

* ``"speech"``: the committed espeak-ng calls of ``vinejax/rescue/speech/`` (see its
  README), concatenated in a seeded order with seeded pauses;
* ``"knock"``: groups of knocks, each a short click plus two damped resonances
  (impulse trains with a short resonant decay);
* ``"bursts"``: white-noise bursts with silence between them;
* ``"white"``: continuous unit-variance white Gaussian noise (the paper's loudspeaker).

A :class:`Scene` carries the microphone signals, the sample rate, the microphones and
the truth: per frame (frame starts as :func:`vinejax.pipeline.frame_times`, truth at the
frame centres) each source's position, direction and activity; per sample each source's
on/off gate. Everything is deterministic in ``seed``.

Conventions and modelling choices (the paper has no scenes like these; each is named):

* Microphones and sources are in the *array frame* (metres); the default array is the
  paper's circle, 5 microphones on a 0.33 m ring (``preset("circle", ring="mics")``),
  centred on the origin. The frame is placed in the room with a seeded rotation and
  offset that keep every point :data:`MARGIN` from the walls.
* Room: :data:`RESCUE_ROOM` (8 x 7 x 3 m, so a source 2 m from the array stays 1 m
  or more from most walls), uniform absorption from Sabine's formula.
* SNR (``snr_db``) as in the paper, at the array centre (the microphones' centroid):
  each source's received power there (direct + reverberant), averaged over the samples
  in which it is on, over the total noise power there. Every source is scaled to the same
  power (``levels_db`` offsets it), so the SNR holds for each.
* Noise: a spherically isotropic diffuse field (:func:`vinejax.simulate.diffuse_mixing`,
  ``sin(kd)/(kd)`` coherence) plus ``noise_sources`` directional white-noise point
  sources rendered in the same room (machinery), seeded 1.5-2.5 m from the array, which
  carry ``noise_source_fraction`` of the noise power at the centre (simulate's default
  0.5).
* A moving source follows a circle about the array centre at constant speed. It is
  rendered block-wise: anchor positions every ``step_m`` of arc (one global angular
  grid, so laps reuse the impulse responses), the emitted signal split by triangular
  crossfade weights that sum to one, each piece convolved with its anchor's room
  response. Truth is the exact circular path at the frame centre (emission time; the
  propagation delay, ~6 ms at 2 m, moves a walking source by ~6 mm).
* A static source's emission starts one room-response length before the output, so
  the recording is in the reverberant steady state from its first sample; the gate is
  delayed by the direct path to the centre.

pyroomacoustics and scipy are test/bench dependencies, imported inside the functions.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from vinejax.constants import SPEED_OF_SOUND
from vinejax.room import DEFAULT_HEIGHT, RoomScene, check_room, fit_scene, room_impulse_responses

__all__ = [
    "SOURCE_KINDS",
    "RESCUE_ROOM",
    "SPEECH_FS",
    "SPEECH_DIR",
    "MARGIN",
    "Scene",
    "paper_circle",
    "ring_point",
    "speech_clips",
    "speech_signal",
    "knock_signal",
    "burst_signal",
    "white_signal",
    "source_signal",
    "static_scene",
    "moving_scene",
]

#: Source kinds understood by :func:`source_signal`.
SOURCE_KINDS = ("white", "speech", "knock", "bursts")
#: The rescue room (m): 8 x 7 x 3 (a floor of a collapsed hall; the project's lab room
#: ``vinejax.room.DEFAULT_ROOM`` is 6 x 5 x 3).
RESCUE_ROOM = (8.0, 7.0, 3.0)
#: Sample rate of the committed speech clips (Hz).
SPEECH_FS = 44100
#: Where the speech clips live: package data (``vinejax/rescue/speech/``), so they come with
#: a plain install.
SPEECH_DIR = Path(__file__).resolve().parent / "speech"
#: Smallest distance (m) of a microphone or source to a wall when placing a scene.
MARGIN = 0.5
#: Sensible limits for the builders' arguments.
_MAX_SECONDS = 600.0


# ----------------------------------------------------------------------------- the scene


@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
    """A rendered scene and its truth.

    Attributes:
      signals: ``(M, T)`` float32 microphone signals (source power 1 at the array
        centre, so not scaled for a WAV file).
      fs: sample rate (Hz).
      mics: ``(M, D)`` microphone positions, array frame (m).
      frame, hop: the framing the per-frame truth refers to (samples).
      times: ``(L,)`` frame start times (s), ``l * hop / fs``.
      positions: ``(S, L, D)`` each source's position at each frame's centre (m).
      directions: ``(S, L, D)`` unit vectors from the microphones' centroid to it.
      active: ``(S, L)`` bool: the source is on in at least one sample of the frame.
      frame_snr_db: ``(S, L)`` the source's frame power (mean over microphones) over
        the noise power per microphone, dB (-120 where silent).
      on: ``(S, T)`` bool per-sample gate of each source at the microphones.
      kinds: each source's kind (:data:`SOURCE_KINDS`).
      snr_db: the stated SNR (see the module docstring).
      rt60: reverberation time (s).
      room: the room and the array frame's pose in it.
      seed: the seed it was built from.
      speed: source speed (m/s), 0 for static sources.
      orbit: for a moving source ``(radius m, speed m/s, azimuth0 rad, sense +-1)``,
        else None.
      noise_positions: ``(K, D)`` directional noise sources, array frame (m).
      components: with ``keep_components=True``: ``"sources"`` (S, M, T), ``"noise"``
        (everything but the sources, sensor self-noise included),
        ``"diffuse"``, ``"directional"`` (M, T), and the same at the array centre
        ``"reference_sources"`` (S, T), ``"reference_noise"``, ``"reference_diffuse"``,
        ``"reference_directional"`` (T,); else None.
    """

    signals: np.ndarray
    fs: float
    mics: np.ndarray
    frame: int
    hop: int
    times: np.ndarray
    positions: np.ndarray
    directions: np.ndarray
    active: np.ndarray
    frame_snr_db: np.ndarray
    on: np.ndarray
    kinds: tuple[str, ...]
    snr_db: float
    rt60: float
    room: RoomScene
    seed: int
    speed: float = 0.0
    orbit: tuple[float, float, float, float] | None = None
    noise_positions: np.ndarray | None = None
    components: dict | None = None

    @property
    def n_sources(self) -> int:
        """S."""
        return int(self.positions.shape[0])

    @property
    def n_frames(self) -> int:
        """L."""
        return int(self.times.shape[0])

    @property
    def duration(self) -> float:
        """Length of the recording (s)."""
        return self.signals.shape[1] / self.fs

    @property
    def azimuths(self) -> np.ndarray:
        """``(S, L)`` azimuth of each source seen from the centroid (rad, from +x, CCW)."""
        return np.arctan2(self.directions[..., 1], self.directions[..., 0])

    def truth(self, field: str = "near") -> np.ndarray:
        """``(S, L, D)`` positions (``"near"``) or unit directions (``"far"``)."""
        if field == "near":
            return self.positions
        if field == "far":
            return self.directions
        raise ValueError(f"field must be 'near' or 'far'; got {field!r}")

    def positions_at(self, t) -> np.ndarray:
        """``(S, len(t), D)`` source positions at times ``t`` (s), array frame."""
        t = np.atleast_1d(np.asarray(t, np.float64))
        if self.orbit is None:
            return np.repeat(self.positions[:, :1], t.size, axis=1)
        radius, speed, az0, sense = self.orbit
        return _orbit(t, radius, speed, az0, sense, self.mics)[None]


# ----------------------------------------------------------------------------- arrays


def paper_circle() -> np.ndarray:
    """The paper's circular array: ``(5, 2)`` float64, microphones on a 0.33 m ring."""
    from vinejax.geometry import preset

    return np.asarray(preset("circle", ring="mics").positions(), np.float64)


def ring_point(distance: float, azimuth_deg: float, centre=(0.0, 0.0)) -> np.ndarray:
    """``(2,)`` point ``distance`` m from ``centre`` at ``azimuth_deg`` (from +x, CCW)."""
    a = math.radians(float(azimuth_deg))
    c = np.asarray(centre, np.float64)
    return c + float(distance) * np.array([math.cos(a), math.sin(a)])


# ----------------------------------------------------------------------------- sources


def _check_n_fs(n_samples, fs) -> tuple[int, float]:
    if isinstance(n_samples, bool) or int(n_samples) != n_samples or n_samples < 1:
        raise ValueError(f"n_samples must be a positive integer; got {n_samples!r}")
    fs = float(fs)
    if not (math.isfinite(fs) and fs > 0):
        raise ValueError(f"fs must be a positive sample rate (Hz); got {fs!r}")
    return int(n_samples), fs


def _check_range(name: str, value, *, low: float = 0.0) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a (min, max) pair of seconds; got {value!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and low <= lo <= hi):
        raise ValueError(f"{name} must be finite with {low:g} <= min <= max; got {value!r}")
    return lo, hi


def speech_clips(folder: str | os.PathLike | None = None) -> list[np.ndarray]:
    """The committed espeak-ng calls as float64 arrays at :data:`SPEECH_FS`.

    Args:
      folder: where the WAVs are (default :data:`SPEECH_DIR`).

    Returns:
      The clips, sorted by file name, full scale +-1.

    Raises:
      FileNotFoundError: the folder holds no WAV (run from a source checkout or pass
        ``folder``; ``tests/data/rescue/make_speech.py`` regenerates them).
    """
    from vinejax.wavio import read_wav, wav_to_float

    d = Path(SPEECH_DIR if folder is None else folder)
    paths = sorted(d.glob("*.wav"))
    if not paths:
        raise FileNotFoundError(
            f"no speech clips (*.wav) in {d}: run from a source checkout, pass folder=, or "
            "regenerate them with tests/data/rescue/make_speech.py"
        )
    clips = []
    for p in paths:
        x, fs, _, _ = read_wav(p)
        if fs != SPEECH_FS or x.shape[1] != 1:
            raise ValueError(f"{p}: expected {SPEECH_FS} Hz mono; got {fs} Hz, {x.shape[1]} ch")
        clips.append(wav_to_float(x)[:, 0].astype(np.float64))
    return clips


def _resample(x: np.ndarray, fs_from: int, fs_to: float) -> np.ndarray:
    if float(fs_to) == float(fs_from):
        return x
    from fractions import Fraction

    from scipy.signal import resample_poly

    r = Fraction(float(fs_to) / fs_from).limit_denominator(1000)
    return resample_poly(x, r.numerator, r.denominator)


def _unit_power(x: np.ndarray, on: np.ndarray) -> np.ndarray:
    p = float(np.mean(x[on] ** 2)) if np.any(on) else 0.0
    return x / math.sqrt(p) if p > 0 else x


def speech_signal(
    n_samples: int,
    fs: float,
    rng: np.random.Generator,
    *,
    pause_s: tuple[float, float] = (0.15, 0.6),
    folder: str | os.PathLike | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Speech: the clips in a seeded random order, a seeded pause before each.

    Args:
      n_samples: output length T.
      fs: sample rate (Hz); the clips are resampled from 44.1 kHz if it differs.
      rng: numpy Generator (order and pauses).
      pause_s: (min, max) silence before each clip (s), uniform.
      folder: clip folder (see :func:`speech_clips`).

    Returns:
      ``(signal (T,) float64, on (T,) bool)``: unit mean power over the samples inside
      clips (``on``; the clips' own short pauses count as on).
    """
    n, fs = _check_n_fs(n_samples, fs)
    lo, hi = _check_range("pause_s", pause_s)
    clips = [_resample(c, SPEECH_FS, fs) for c in speech_clips(folder)]
    x = np.zeros(n)
    on = np.zeros(n, bool)
    pos = 0
    while pos < n:
        pos += int(round(rng.uniform(lo, hi) * fs))
        c = clips[int(rng.integers(len(clips)))]
        k = min(c.size, max(n - pos, 0))
        x[pos : pos + k] = c[:k]
        on[pos : pos + k] = True
        pos += c.size
    return _unit_power(x, on), on


def knock_signal(
    n_samples: int,
    fs: float,
    rng: np.random.Generator,
    *,
    knocks: tuple[int, int] = (3, 6),
    interval_s: tuple[float, float] = (0.15, 0.3),
    pause_s: tuple[float, float] = (0.4, 1.2),
    resonance_hz: tuple[float, float] = (250.0, 1500.0),
    decay_s: tuple[float, float] = (0.01, 0.03),
) -> tuple[np.ndarray, np.ndarray]:
    """Knocking: groups of knocks (impulse trains) with a short resonant decay.

    Each knock is a 1 ms exponentially decaying click of white noise (the impact) plus
    two damped sinusoids (the struck material's resonances, frequencies uniform in
    ``resonance_hz``, an octave-ish apart, decay constant uniform in ``decay_s``), with
    amplitude jitter 0.6-1. Groups of ``knocks`` knocks ``interval_s`` apart are
    separated by ``pause_s`` of silence.

    Returns:
      ``(signal (T,), on (T,))``: on within four decay constants of each knock (the
      resonance is 35 dB down there); unit mean power over the on samples.
    """
    n, fs = _check_n_fs(n_samples, fs)
    kn = (int(knocks[0]), int(knocks[1]))
    if not 1 <= kn[0] <= kn[1]:
        raise ValueError(f"knocks must be a (min, max) count with 1 <= min <= max; got {knocks!r}")
    ilo, ihi = _check_range("interval_s", interval_s, low=1e-3)
    plo, phi = _check_range("pause_s", pause_s)
    flo, fhi = _check_range("resonance_hz", resonance_hz, low=1.0)
    dlo, dhi = _check_range("decay_s", decay_s, low=1e-4)
    if fhi >= fs / 2:
        raise ValueError(f"resonance_hz must lie below fs/2 = {fs / 2:g} Hz; got {resonance_hz!r}")
    x = np.zeros(n)
    on = np.zeros(n, bool)
    pos = int(round(rng.uniform(0.0, phi) * fs))
    while pos < n:
        for _ in range(int(rng.integers(kn[0], kn[1] + 1))):
            tau = rng.uniform(dlo, dhi)
            length = int(math.ceil(6 * tau * fs))
            t = np.arange(length) / fs
            f1 = rng.uniform(flo, fhi)
            f2 = min(f1 * rng.uniform(1.6, 2.4), 0.45 * fs)
            k = (
                np.sin(2 * np.pi * f1 * t + rng.uniform(0, 2 * np.pi)) * np.exp(-t / tau)
                + 0.5 * np.sin(2 * np.pi * f2 * t) * np.exp(-t / (0.6 * tau))
                + 2.0 * rng.standard_normal(length) * np.exp(-t / 1e-3)
            ) * rng.uniform(0.6, 1.0)
            m = min(length, max(n - pos, 0))
            x[pos : pos + m] += k[:m]
            on[pos : pos + min(int(4 * tau * fs), m)] = True
            pos += int(round(rng.uniform(ilo, ihi) * fs))
        pos += int(round(rng.uniform(plo, phi) * fs))
    return _unit_power(x, on), on


def burst_signal(
    n_samples: int,
    fs: float,
    rng: np.random.Generator,
    *,
    burst_s: tuple[float, float] = (0.2, 0.8),
    pause_s: tuple[float, float] = (0.3, 1.2),
    ramp_s: float = 0.005,
) -> tuple[np.ndarray, np.ndarray]:
    """Intermittent white-noise bursts with silence between them.

    Burst and pause lengths are uniform in ``burst_s`` / ``pause_s``; each burst has
    raised-cosine ramps of ``ramp_s``.

    Returns:
      ``(signal (T,), on (T,))``, unit mean power over the burst samples.
    """
    n, fs = _check_n_fs(n_samples, fs)
    blo, bhi = _check_range("burst_s", burst_s, low=1e-3)
    plo, phi = _check_range("pause_s", pause_s)
    x = np.zeros(n)
    on = np.zeros(n, bool)
    r = max(int(round(ramp_s * fs)), 1)
    pos = int(round(rng.uniform(0.0, phi) * fs))
    while pos < n:
        length = max(int(round(rng.uniform(blo, bhi) * fs)), 2 * r + 1)
        env = np.ones(length)
        ramp = 0.5 - 0.5 * np.cos(np.pi * (np.arange(r) + 0.5) / r)
        env[:r], env[-r:] = ramp, ramp[::-1]
        b = rng.standard_normal(length) * env
        m = min(length, max(n - pos, 0))
        x[pos : pos + m] = b[:m]
        on[pos : pos + m] = True
        pos += length + int(round(rng.uniform(plo, phi) * fs))
    return _unit_power(x, on), on


def white_signal(
    n_samples: int, fs: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Continuous unit-variance white Gaussian noise (the paper's source); always on."""
    n, _ = _check_n_fs(n_samples, fs)
    return rng.standard_normal(n), np.ones(n, bool)


def source_signal(
    kind: str, n_samples: int, fs: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """A source of ``kind`` (:data:`SOURCE_KINDS`) with default parameters.

    Returns:
      ``(signal (T,), on (T,))`` as the per-kind functions.
    """
    makers = {
        "white": white_signal,
        "speech": speech_signal,
        "knock": knock_signal,
        "bursts": burst_signal,
    }
    if kind not in makers:
        raise ValueError(f"kind must be one of {SOURCE_KINDS}; got {kind!r}")
    return makers[kind](n_samples, fs, rng)


# ----------------------------------------------------------------------------- rendering


def _orbit(t, radius, speed, az0, sense, mics) -> np.ndarray:
    centre = np.mean(np.asarray(mics, np.float64), axis=0)
    a = az0 + sense * speed / radius * np.asarray(t, np.float64)
    p = np.zeros((a.size, centre.size))
    p[:, 0] = centre[0] + radius * np.cos(a)
    p[:, 1] = centre[1] + radius * np.sin(a)
    if centre.size == 3:
        p[:, 2] = centre[2]
    return p


def _place(points: np.ndarray, room_dim, rt60, height, rng, margin) -> RoomScene:
    """A seeded pose of the array frame that keeps ``points`` ``margin`` from the walls."""
    dims = tuple(float(v) for v in room_dim)
    for _ in range(400):
        rot = rng.uniform(-math.pi, math.pi)
        off = (rng.uniform(0, dims[0]), rng.uniform(0, dims[1]))
        scene = RoomScene(dims, float(rt60), float(height), rot, off)
        if np.all(scene.contains(points, margin)):
            return scene
    scene = fit_scene(points, dims, rt60, height=height, margin=margin)
    if scene is None:
        raise ValueError(
            f"the microphones and sources do not fit in the {dims} m room with {margin} m "
            "from the walls: bring the sources closer or pass a larger room_dim"
        )
    return scene


def _noise_positions(k: int, mics, room: RoomScene, rng, margin) -> np.ndarray:
    centre = np.mean(mics, axis=0)
    out = []
    for _ in range(2000):
        if len(out) == k:
            break
        p = centre.copy()
        p[:2] = ring_point(rng.uniform(1.5, 2.5), rng.uniform(0, 360), centre[:2])
        if room.contains(p[None], margin)[0]:
            out.append(p)
    if len(out) < k:
        raise ValueError(
            f"cannot place {k} noise sources 1.5-2.5 m from the array inside the room: "
            "pass noise_sources=0 or a larger room_dim"
        )
    return np.asarray(out).reshape(k, centre.size)


def _rirs(points, source, fs, room, max_order) -> np.ndarray:
    """``(P, L_h)`` room responses from ``source`` to ``points`` (zero-padded)."""
    hs = room_impulse_responses(points, source, fs, room, max_order=max_order)
    h = np.zeros((len(hs), max(len(v) for v in hs)))
    for i, v in enumerate(hs):
        h[i, : len(v)] = v
    return h


def _lead(rt60: float, fs: float) -> int:
    """Samples emitted before the output starts: 1.1 RT60 (the tail is 33 dB down)."""
    return int(math.ceil(1.1 * float(rt60) * fs)) + 1024


def _shift_gate(on: np.ndarray, lead: int, delay: int, n: int) -> np.ndarray:
    """Emission gate of ``lead + n`` samples -> the received gate of ``n`` samples."""
    out = np.zeros(n, bool)
    start = lead - delay  # emission index received at output sample 0
    src = on[max(start, 0) : start + n]
    out[max(-start, 0) : max(-start, 0) + src.size] = src
    return out


def _render_static(sig, on, points, source, fs, room, max_order, n):
    from scipy.signal import fftconvolve

    h = _rirs(points, source, fs, room, max_order)
    lead = sig.size - n
    y = fftconvolve(sig[None, :], h, axes=-1)[:, lead : lead + n]
    delay = int(np.argmax(np.abs(h[-1])))  # direct path to the centre (last point)
    return y, _shift_gate(on, lead, delay, n)


def _render_moving(sig, on, points, fs, room, max_order, n, lead, orbit, step_m, mics):
    from scipy.signal import fftconvolve

    radius, speed, az0, sense = orbit
    k_total = max(int(round(2 * math.pi * radius / step_m)), 8)
    dth = 2 * math.pi / k_total  # anchors on one global angular grid: laps reuse them
    omega = sense * speed / radius
    dt = dth / abs(omega)  # time between anchors (s)
    t0, t1 = -lead / fs, n / fs
    # anchor k sits at angle k * dth, reached at time (k * dth - az0) / omega
    ks = np.arange(
        math.floor(min((az0 + omega * t0) / dth, (az0 + omega * t1) / dth)) - 1,
        math.ceil(max((az0 + omega * t0) / dth, (az0 + omega * t1) / dth)) + 2,
    )
    centre = np.mean(mics, axis=0)
    cache: dict[int, np.ndarray] = {}
    y = np.zeros((points.shape[0], sig.size))
    ts = np.arange(sig.size) / fs + t0
    delay = None
    for k in ks:
        tk = (k * dth - az0) / omega
        i0 = max(int(math.floor((tk - dt - t0) * fs)), 0)
        i1 = min(int(math.ceil((tk + dt - t0) * fs)) + 1, sig.size)
        if i1 <= i0:
            continue
        w = np.clip(1.0 - np.abs(ts[i0:i1] - tk) / dt, 0.0, None)
        seg = sig[i0:i1] * w
        if not np.any(seg):
            continue
        j = int(k % k_total)
        if j not in cache:
            p = centre.copy()
            p[:2] = ring_point(radius, math.degrees(j * dth), centre[:2])
            cache[j] = _rirs(points, p, fs, room, max_order)
        h = cache[j]
        if delay is None:
            delay = int(np.argmax(np.abs(h[-1])))
        part = fftconvolve(seg[None, :], h, axes=-1)
        e = min(i0 + part.shape[1], sig.size)
        y[:, i0:e] += part[:, : e - i0]
    y = y[:, lead : lead + n]
    return y, _shift_gate(on, lead, 0 if delay is None else delay, n)


@functools.lru_cache(maxsize=1)
def _diffuse_mixing_jit():
    """:func:`vinejax.simulate.diffuse_mixing` jitted (one compilation, not one per op)."""
    import jax

    from vinejax.simulate import diffuse_mixing

    return jax.jit(diffuse_mixing, static_argnames=("dim", "c"))


def _diffuse(rng, points, fs, n, c) -> np.ndarray:
    """``(P, n)`` unit-power spherically isotropic noise at ``points`` (periodic in n)."""
    z = np.fft.rfft(rng.standard_normal((points.shape[0], n)), axis=-1)
    freqs = np.fft.rfftfreq(n, 1.0 / fs)
    chunk = 1 << 15
    out = np.empty_like(z)
    for s in range(0, freqs.size, chunk):
        f = freqs[s : s + chunk]
        fpad = np.pad(f, (0, chunk - f.size))  # one shape: one compilation per scene size
        a = np.asarray(_diffuse_mixing_jit()(points, fpad, dim=3, c=c), np.float64)[: f.size]
        out[:, s : s + chunk] = np.einsum("fmj,jf->mf", a, z[:, s : s + chunk])
    return np.fft.irfft(out, n=n, axis=-1)


def _check_common(mics, fs, frame, hop, seconds, snr_db, rt60, noise_source_fraction, room_dim):
    m = paper_circle() if mics is None else np.asarray(mics, np.float64)
    if m.ndim != 2 or m.shape[0] < 2 or m.shape[1] not in (2, 3) or not np.all(np.isfinite(m)):
        raise ValueError(f"mics must be a finite (M, 2|3) array with M >= 2; got {m.shape}")
    fs = float(fs)
    if not (math.isfinite(fs) and fs > 0):
        raise ValueError(f"fs must be a positive sample rate (Hz); got {fs!r}")
    for name, v in (("frame", frame), ("hop", hop)):
        if isinstance(v, bool) or int(v) != v or v < 1:
            raise ValueError(f"{name} must be a positive integer number of samples; got {v!r}")
    seconds = float(seconds)
    if not (math.isfinite(seconds) and frame / fs <= seconds <= _MAX_SECONDS):
        raise ValueError(
            f"seconds must lie between one frame ({frame / fs:.3g} s) and {_MAX_SECONDS:g} s; "
            f"got {seconds!r}"
        )
    snr = float(snr_db)
    if not math.isfinite(snr):
        raise ValueError(f"snr_db must be a finite number (dB); got {snr_db!r}")
    f = float(noise_source_fraction)
    if not 0.0 <= f <= 1.0:
        raise ValueError(f"noise_source_fraction must lie in [0, 1]; got {noise_source_fraction!r}")
    check_room(room_dim, rt60)
    return m, fs, int(frame), int(hop), seconds, snr, f


def _assemble(
    *,
    received,
    ref_received,
    gates,
    points,
    mics,
    fs,
    n,
    frame,
    hop,
    snr,
    frac,
    levels,
    noise_k,
    sensor_db,
    room,
    max_order,
    seed,
    c,
    kinds,
    positions_fn,
    speed,
    orbit,
    keep,
    noise_seed=None,
):
    """Scale sources and noise to the stated SNR and build the :class:`Scene`."""
    m_count = mics.shape[0]
    n_src = len(received)
    # every source to power 10^(level/10) at the centre over its on samples
    for s in range(n_src):
        g = gates[s]
        p = float(np.mean(ref_received[s][g] ** 2)) if np.any(g) else 0.0
        if p <= 0:
            raise ValueError(
                f"source {s} ({kinds[s]}) is silent in the {n / fs:.3g} s scene: pass more seconds"
            )
        scale = math.sqrt(10 ** (levels[s] / 10) / p)
        received[s] *= scale
        ref_received[s] *= scale
    p_noise = 10 ** (-snr / 10)
    rng_dir = np.random.default_rng([seed, 2])
    noise_pos = _noise_positions(noise_k, mics, room, rng_dir, MARGIN) if noise_k else None
    nseed = seed if noise_seed is None else noise_seed
    if noise_seed is not None:  # the same site (room, poses), another noise realisation
        rng_dir = np.random.default_rng([nseed, 2, 1])
    directional = np.zeros((m_count + 1, n))
    if noise_k and frac > 0:
        for k in range(noise_k):
            sig = rng_dir.standard_normal(n + _lead(room.rt60, fs))
            y, _ = _render_static(
                sig, np.ones(sig.size, bool), points, noise_pos[k], fs, room, max_order, n
            )
            directional += y / math.sqrt(np.mean(y[-1] ** 2))
        directional *= math.sqrt(frac * p_noise / np.mean(directional[-1] ** 2))
        dfrac = 1.0 - frac
    else:
        dfrac = 1.0
    diffuse = _diffuse(np.random.default_rng([nseed, 3]), points, fs, n, c)
    diffuse *= math.sqrt(dfrac * p_noise / np.mean(diffuse**2))
    noise = diffuse + directional
    if sensor_db is not None:  # self-noise of each microphone (none at the centre)
        sensor = np.random.default_rng([nseed, 4]).standard_normal((m_count, n))
        noise[:m_count] += math.sqrt(p_noise * 10 ** (-sensor_db / 10)) * sensor
    total = noise[:m_count] + sum(r for r in received)

    n_frames = 1 + (n - frame) // hop
    starts = np.arange(n_frames) * hop
    centres = (starts + frame / 2) / fs
    pos = positions_fn(centres)  # (S, L, D)
    centre = np.mean(mics, axis=0)
    rel = pos - centre
    dirs = rel / np.linalg.norm(rel, axis=-1, keepdims=True)
    noise_p = float(np.mean(noise[:m_count] ** 2))
    idx = starts[:, None] + np.arange(frame)[None, :]
    active = np.stack([g[idx].any(axis=1) for g in gates])
    fpow = np.stack([np.mean(r[:, idx] ** 2, axis=(0, 2)) for r in received])
    snr_frames = 10 * np.log10(np.maximum(fpow / noise_p, 1e-12))
    comps = None
    if keep:
        comps = {
            "sources": np.stack(received).astype(np.float32),
            "noise": noise[:m_count].astype(np.float32),
            "diffuse": diffuse[:m_count].astype(np.float32),
            "directional": directional[:m_count].astype(np.float32),
            "reference_sources": np.stack(ref_received).astype(np.float32),
            "reference_noise": noise[-1].astype(np.float32),
            "reference_diffuse": diffuse[-1].astype(np.float32),
            "reference_directional": directional[-1].astype(np.float32),
        }
    return Scene(
        signals=total.astype(np.float32),
        fs=fs,
        mics=mics,
        frame=frame,
        hop=hop,
        times=starts / fs,
        positions=pos,
        directions=dirs,
        active=active,
        frame_snr_db=snr_frames,
        on=np.stack(gates),
        kinds=tuple(kinds),
        snr_db=snr,
        rt60=room.rt60,
        room=room,
        seed=int(seed),
        speed=float(speed),
        orbit=orbit,
        noise_positions=noise_pos,
        components=comps,
    )


def _kinds(kinds, n_src) -> tuple[str, ...]:
    ks = (kinds,) * n_src if isinstance(kinds, str) else tuple(kinds)
    if len(ks) != n_src or any(k not in SOURCE_KINDS for k in ks):
        raise ValueError(
            f"kinds must be one of {SOURCE_KINDS} or one per source ({n_src}); got {kinds!r}"
        )
    return ks


def _levels(levels_db, n_src) -> list[float]:
    lv = [0.0] * n_src if levels_db is None else [float(v) for v in np.atleast_1d(levels_db)]
    if len(lv) != n_src or not all(math.isfinite(v) for v in lv):
        raise ValueError(f"levels_db must be {n_src} finite values (dB); got {levels_db!r}")
    return lv


def _check_sensor(db) -> float | None:
    if db is None:
        return None
    v = float(db)
    if not math.isfinite(v):
        raise ValueError(f"sensor_below_noise_db must be a finite dB value or None; got {db!r}")
    return v


def _check_seed(seed) -> int:
    if isinstance(seed, bool) or int(seed) != seed or seed < 0:
        raise ValueError(f"seed must be an integer >= 0; got {seed!r}")
    return int(seed)


def static_scene(
    sources,
    *,
    kinds: str | Sequence[str] = "speech",
    seconds: float = 2.0,
    snr_db: float = 0.0,
    rt60: float = 0.3,
    room_dim: Sequence[float] = RESCUE_ROOM,
    height: float = DEFAULT_HEIGHT,
    mics=None,
    fs: float = 44100.0,
    frame: int = 2048,
    hop: int = 2048,
    seed: int = 0,
    noise_sources: int = 1,
    noise_source_fraction: float = 0.5,
    levels_db=None,
    sensor_below_noise_db: float | None = None,
    max_order: int | None = None,
    c: float = SPEED_OF_SOUND,
    keep_components: bool = False,
    noise_seed: int | None = None,
) -> Scene:
    """One or more static sources in a reverberant room with diffuse + directional noise.

    Args:
      sources: ``(S, D)`` (or ``(D,)``) source positions in the array frame (m).
      kinds: one kind for all (:data:`SOURCE_KINDS`) or one per source.
      seconds: recording length (s).
      snr_db: SNR of each source at the array centre (see the module docstring).
      rt60: reverberation time (s); the issue asks for 0.3-0.6.
      room_dim: ``(Lx, Ly, Lz)`` m.
      height: height of the array plane above the floor (m).
      mics: ``(M, D)`` microphones (default :func:`paper_circle`).
      fs: sample rate (Hz).
      frame, hop: framing of the per-frame truth (samples).
      seed: everything random (pose, signals, noise) follows from it.
      noise_sources: number of directional noise sources (0: diffuse only).
      noise_source_fraction: their share of the noise power at the centre.
      levels_db: ``(S,)`` level of each source relative to the stated SNR (default 0).
      sensor_below_noise_db: white microphone self-noise this many dB below the noise
        power at the centre (not part of the SNR, like :mod:`vinejax.simulate`'s
        ``sensor_noise_db``; the project's impairment is 16), or None for none.
      max_order: image-source order (default Sabine's; a low order makes tests fast).
      c: speed of sound (m/s) of the diffuse coherence (pyroomacoustics uses 343).
      keep_components: keep the separate components (see :class:`Scene`).
      noise_seed: None (the noise follows ``seed``) or the seed of the noise signals
        alone (diffuse, directional, sensor): the same site (room, poses, noise source
        positions, source) heard at another time, e.g. a noise-only calibration
        recording of the site (``components["noise"]``) made apart from the scene.

    Returns:
      The :class:`Scene`.

    Raises:
      ValueError: naming the bad argument (shapes, ranges, a scene that does not fit).
    """
    if noise_seed is not None:
        noise_seed = _check_seed(noise_seed)
    m, fs, frame, hop, seconds, snr, frac = _check_common(
        mics, fs, frame, hop, seconds, snr_db, rt60, noise_source_fraction, room_dim
    )
    seed = _check_seed(seed)
    src = np.atleast_2d(np.asarray(sources, np.float64))
    if src.ndim != 2 or src.shape[1] != m.shape[1] or not np.all(np.isfinite(src)):
        raise ValueError(
            f"sources must be a finite (S, {m.shape[1]}) array like mics; got shape {src.shape}"
        )
    centre = np.mean(m, axis=0)
    if np.any(np.linalg.norm(src - centre, axis=-1) < 1e-3):
        raise ValueError("a source sits at the array centre: its direction is undefined")
    n_src = src.shape[0]
    ks = _kinds(kinds, n_src)
    levels = _levels(levels_db, n_src)
    nk = int(noise_sources)
    if nk != noise_sources or nk < 0:
        raise ValueError(f"noise_sources must be an integer >= 0; got {noise_sources!r}")
    n = int(round(seconds * fs))
    if n < frame:
        raise ValueError(f"seconds = {seconds} gives fewer samples than one frame ({frame})")
    room = _place(
        np.vstack([m, src]), room_dim, rt60, height, np.random.default_rng([seed, 0]), MARGIN
    )
    points = np.vstack([m, centre[None]])
    lead = _lead(rt60, fs)
    received, ref_received, gates = [], [], []
    for s in range(n_src):
        sig, on = source_signal(ks[s], lead + n, fs, np.random.default_rng([seed, 1, s]))
        y, g = _render_static(sig, on, points, src[s], fs, room, max_order, n)
        received.append(y[:-1])
        ref_received.append(y[-1])
        gates.append(g)
    return _assemble(
        received=received,
        ref_received=ref_received,
        gates=gates,
        points=points,
        mics=m,
        fs=fs,
        n=n,
        frame=frame,
        hop=hop,
        snr=snr,
        frac=frac,
        levels=levels,
        noise_k=nk,
        sensor_db=_check_sensor(sensor_below_noise_db),
        room=room,
        max_order=max_order,
        seed=seed,
        c=c,
        kinds=ks,
        positions_fn=lambda t: np.repeat(src[:, None, :], t.size, axis=1),
        speed=0.0,
        orbit=None,
        keep=keep_components,
        noise_seed=noise_seed,
    )


def moving_scene(
    *,
    radius: float = 2.0,
    speed: float = 1.0,
    seconds: float = 60.0,
    azimuth0_deg: float = 0.0,
    sense: int = 1,
    kind: str = "speech",
    step_m: float | None = None,
    snr_db: float = 0.0,
    rt60: float = 0.3,
    room_dim: Sequence[float] = RESCUE_ROOM,
    height: float = DEFAULT_HEIGHT,
    mics=None,
    fs: float = 44100.0,
    frame: int = 2048,
    hop: int = 2048,
    seed: int = 0,
    noise_sources: int = 1,
    noise_source_fraction: float = 0.5,
    sensor_below_noise_db: float | None = None,
    max_order: int | None = None,
    c: float = SPEED_OF_SOUND,
    keep_components: bool = False,
) -> Scene:
    """A source walking around the array on a circle at constant speed.

    Rendered block-wise (see the module docstring): anchors every ``step_m`` of arc, the
    emitted signal crossfaded between neighbouring anchors with triangular weights. The
    room responses of one lap are computed once (~0.17 s each at RT60 0.3 in
    :data:`RESCUE_ROOM`; a 2 m circle at the default step is 360 of them).

    Args:
      radius: circle radius about the microphones' centroid (m).
      speed: speed along the circle (m/s); the issue's walking pace is 1.
      seconds: length (s).
      azimuth0_deg: azimuth at t = 0 (degrees from +x, CCW).
      sense: +1 counter-clockwise, -1 clockwise.
      kind: source kind (:data:`SOURCE_KINDS`).
      step_m: arc between anchors (m); default one degree of the circle.
      Other arguments: as :func:`static_scene`.

    Returns:
      The :class:`Scene` (``orbit`` set, truth on the exact circle).
    """
    m, fs, frame, hop, seconds, snr, frac = _check_common(
        mics, fs, frame, hop, seconds, snr_db, rt60, noise_source_fraction, room_dim
    )
    seed = _check_seed(seed)
    radius, speed = float(radius), float(speed)
    if not (math.isfinite(radius) and radius > 0):
        raise ValueError(f"radius must be a positive distance (m); got {radius!r}")
    if not (math.isfinite(speed) and speed > 0):
        raise ValueError(f"speed must be a positive speed (m/s); got {speed!r}")
    if sense not in (1, -1):
        raise ValueError(f"sense must be +1 (counter-clockwise) or -1; got {sense!r}")
    if kind not in SOURCE_KINDS:
        raise ValueError(f"kind must be one of {SOURCE_KINDS}; got {kind!r}")
    step = radius * math.radians(1.0) if step_m is None else float(step_m)
    if not (math.isfinite(step) and 0 < step <= radius):
        raise ValueError(f"step_m must lie in (0, radius = {radius:g}] m; got {step_m!r}")
    nk = int(noise_sources)
    if nk != noise_sources or nk < 0:
        raise ValueError(f"noise_sources must be an integer >= 0; got {noise_sources!r}")
    n = int(round(seconds * fs))
    az0 = math.radians(float(azimuth0_deg))
    orbit = (radius, speed, az0, float(sense))
    ring = _orbit(np.linspace(0, 2 * math.pi * radius / speed, 73), radius, speed, az0, 1, m)
    room = _place(
        np.vstack([m, ring]), room_dim, rt60, height, np.random.default_rng([seed, 0]), MARGIN
    )
    centre = np.mean(m, axis=0)
    points = np.vstack([m, centre[None]])
    lead = _lead(rt60, fs)
    sig, on = source_signal(kind, lead + n, fs, np.random.default_rng([seed, 1, 0]))
    y, g = _render_moving(sig, on, points, fs, room, max_order, n, lead, orbit, step, m)
    return _assemble(
        received=[y[:-1]],
        ref_received=[y[-1]],
        gates=[g],
        points=points,
        mics=m,
        fs=fs,
        n=n,
        frame=frame,
        hop=hop,
        snr=snr,
        frac=frac,
        levels=[0.0],
        noise_k=nk,
        sensor_db=_check_sensor(sensor_below_noise_db),
        room=room,
        max_order=max_order,
        seed=seed,
        c=c,
        kinds=(kind,),
        positions_fn=lambda t: _orbit(t, radius, speed, az0, sense, m)[None],
        speed=speed,
        orbit=orbit,
        keep=keep_components,
    )
