"""Is anyone there? A per-frame activity score and a threshold for a stated false-alarm rate.

The score of a frame is a statistic of its SRP map (:func:`activity_score`; default
``"peak"``: the mean pair coherence at the SRP peak). A :class:`Detector` detects a frame
when its score is above a threshold OR (by default, ``floor_s``) when the frame's in-band
level rose above its floor by more than ``rise_db`` (:func:`level_rise`: the level
against its running minimum over the last second, as speech-presence detectors track a
noise floor; the level is computed in the same jitted pass,
:func:`vinejax.rescue.engine.band_level`). The two thresholds are calibrated together
by :func:`calibrate_detector` so that their union flags ``false_alarm`` of the frames of
noise-only input:

* a noise-only recording of the site (``noise=``: the robot holds still, nobody calls),
  when there is one: the detector then knows the site's machinery and reverberation;
* else (the default) ``seconds`` of simulated noise only
  (:func:`vinejax.simulate.simulate_frames` with the source term switched off): a diffuse
  field (sin x / x coherence) plus directional noise sources (default
  :data:`DEFAULT_NOISE_SOURCES`, the lab's two ducts of :class:`vinejax.reproduce.Settings`,
  carrying :data:`DEFAULT_NOISE_FRACTION` of the ambient power) and microphone
  self-noise 16 dB below the ambient.

Every frame is scored with the same jitted pass that scores a recording
(:class:`vinejax.rescue.engine.EvidenceEngine` for the same microphones, grid, band and
frame length) and the levels' rise is run over the noise in order, as it is in use. The
detector also keeps the per-frame thresholds of a further source once ``k`` found sources
are suppressed (:attr:`Detector.next_thresholds`, the stop rule of
:func:`vinejax.rescue.find_sources`), and the thresholds of its accumulated-window test
(:func:`accumulated_score`, the peak of a window's mean map) per window length and ``k``
(:attr:`Detector.accumulated_thresholds`, calibrated on random windows of the same noise:
:func:`accumulated_nulls`). The noise's directional sources are static, so they
accumulate like a source: the simulated default's far-field threshold (paper circle,
44.1 kHz, 2048-sample frames) falls only from 0.210 (one frame) to 0.164 (16 frames,
what a 1 s window of 21 uses) and 0.156 (64), towards the two free-field ducts' own
coherence (``benchmarks/bench_rescue.py --sections two``).

KNOWN INTERFERERS (a noise-only recording, ``calibrate_detector(interferers=)``): a
site's machinery is static and always on, so the recording's accumulated map peaks at
it; :func:`learn_interferers` keeps the peaks whose accumulated score stays above what
diffuse noise alone accumulates to (at most :data:`DEFAULT_INTERFERERS`). Their TDOAs are
then suppressed in the calibration noise of the further-source, window and accumulated
thresholds (which fall to the level the diffuse field leaves: 0.09-0.13 -> 0.05-0.06 at
16 frames in the benchmark's rooms) and in every window
:func:`vinejax.rescue.find_sources` searches (the machinery is never reported). The
cost: a victim within the suppression width of a machine's direction is suppressed too
(far field, paper circle, ``1 / f_max`` at 3.47 kHz: within ~10 degrees it loses >= 86 %
of the pairs' lags at its TDOAs, at ~17 degrees half of them). The simulated default has
no site machinery to learn (its ducts are assumed, not known): it learns none.

Why the rise term (measured, ``benchmarks/bench_rescue.py --sections evidence``): in a
reverberant room (RT60 0.3 s) PHAT map statistics of a 0 dB voice and of the room's own
noise overlap (the reverberant voice spreads its coherence), so the score's threshold
alone detected 49-60 % of the active frames; a voice raises the in-band level over the
floor of the pauses between calls whatever the reverberation. The rise cannot see a
source that never pauses (continuous for longer than the floor window): the score's
threshold finds those.

The threshold belongs to the geometry it was calibrated on (the map statistic depends on
the array, grid and band); :func:`detect` applies it. A window of ``n`` frames of which
``k`` are detected is detected when ``k`` false alarms are unlikely by themselves
(:func:`window_detected`: binomial tail at the per-frame rate below ``window_false_alarm``).

Choice of statistic (measured, ``benchmarks/bench_evidence.py --detector``): see
:data:`vinejax.rescue.engine.STATISTICS`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from vinejax.rescue.engine import (
    DEFAULT_STATISTIC,
    STATISTICS,
    EvidenceEngine,
    activity_score,
    band_level,
    make_engine,
)
from vinejax.srp.core import LocalizerConfig

__all__ = [
    "DEFAULT_NOISE_SOURCES",
    "DEFAULT_NOISE_FRACTION",
    "STATISTICS",
    "Detector",
    "activity_score",
    "calibrate_detector",
    "detect",
    "window_detected",
]

#: directional noise sources of the calibration (array frame, m): the lab's two ducts
DEFAULT_NOISE_SOURCES = ((-2.0, 2.5), (3.0, -1.0))
#: share of the ambient power the directional sources carry (reproduce.Settings)
DEFAULT_NOISE_FRACTION = 0.3
#: microphone self-noise below the ambient (dB), as reproduce.Settings
SENSOR_BELOW_AMBIENT_DB = 16.0
#: window (s) of the level floor of the detector's level-rise term (minimum statistics
#: over the last second; measured in benchmarks/bench_evidence.py --only detector)
DEFAULT_FLOOR_S = 1.0
#: further-source thresholds a calibration computes (Detector.next_thresholds)
DEFAULT_NEXT_SOURCES = 3
#: the looser per-frame rate of the window test (window_test; bench_rescue --sections two)
DEFAULT_WINDOW_RATE = 0.2
#: window lengths (frames) at which the accumulated-window thresholds are calibrated
#: (Detector.accumulated_thresholds): powers of two; a window of n frames uses the
#: longest calibrated length <= n (the null's quantile falls with n: conservative). At the
#: paper's 2048-sample hop and 44.1 kHz a 1 s window (21 frames) uses 16, a 2 s one (43)
#: 32, as with lengths sqrt(2) apart, for 7/12 of their calibration time (the maps of
#: 2000 draws x 5 suppressions per length are most of a first run's calibration)
DEFAULT_WINDOW_FRAMES = (1, 2, 4, 8, 16, 32, 64)
#: random noise windows drawn per calibrated length for the accumulated null
DEFAULT_WINDOW_DRAWS = 2000
#: most KNOWN INTERFERERS learned from a noise-only recording (calibrate_detector's
#: interferers; learn_interferers), chosen by measurement: on the benchmark's sites (one
#: machine each, benchmarks/bench_rescue.py --sections two) the second candidate never
#: passes the learning test, so 1 and 2 read the same there (white 13 dB, 10 sites: both
#: learn exactly the one machine), while a site with two machines
#: (tests/test_rescue_detect.py's planted recording) needs 2; 0 turns learning off
DEFAULT_INTERFERERS = 2
#: frames per window of the interferer learning test, its rate per candidate and draws
INTERFERER_FRAMES = 64
INTERFERER_RATE = 0.005
INTERFERER_DRAWS = 400
#: simulated diffuse-only frames of the learning test's null
INTERFERER_DIFFUSE_FRAMES = 256
#: rate per window and interferer at which a noise-only window is taken to hold a victim
#: in a machine's direction (Detector.occupied): then that machine is not suppressed there
OCCUPIED_RATE = 0.001
#: the accumulated-window test's rate per window and source (find_sources gives the
#: per-frame window tests the rest of its window_false_alarm, 1 %: Bonferroni)
DEFAULT_ACCUMULATED_RATE = 0.005
#: the accumulated-window statistic's PAIR NORMALIZATION (calibrate_detector's
#: accumulated_min_pairs, :func:`accumulated_map`): each direction's accumulated map is
#: divided by the number of pairs the KNOWN INTERFERERS' suppression leaves it (the map of
#: their mask), at least this many, so a source whose lobes a machine's suppression cuts
#: in some pairs is scored by the mean coherence of the pairs that still see it instead of
#: being diluted by the cut ones; directions left fewer pairs are divided by this floor
#: (their mean over few pairs is too noisy to trust). The nulls are calibrated with the
#: same normalization; without known interferers it changes nothing. The found sources'
#: suppression is not counted (counting it amplified the first source's residue: spurious
#: seconds 1.7 -> 18 %). None: the plain map (as before). Measured in
#: ``benchmarks/bench_two_speech.py`` (see :mod:`vinejax.rescue.sources`)
DEFAULT_ACCUMULATED_MIN_PAIRS = 3.0


class Detector(NamedTuple):
    """A threshold on the activity score (and on the level's rise), calibrated for a
    per-frame false-alarm rate.

    Attributes:
      threshold: frames with ``score > threshold`` are detected.
      false_alarm: the per-frame false-alarm rate it was calibrated for (on noise only).
      statistic: the activity statistic (:data:`STATISTICS`).
      calibration: what it was calibrated on (one line, for reports): starts with
        ``"recording:"`` (a noise-only recording) or ``"simulated:"``.
      n_frames: calibration frames.
      rise_db: with a level-rise term, frames whose in-band level is more than
        ``rise_db`` above its floor (:func:`level_rise`) are detected too (the union
        of the two tests has the rate ``false_alarm`` on the calibration noise); None:
        the score's threshold alone.
      floor_frames: frames of the level's running minimum (0 without a rise term).
      next_thresholds: per-frame score thresholds for a further source once ``k = 1,
        2, ...`` found sources are suppressed (:func:`vinejax.rescue.find_sources`): the
        ``1 - false_alarm`` quantile of the score of the calibration noise with the GCC
        suppressed around ``k`` random directions (``suppress_s`` wide), i.e. the null
        "only the found sources and the noise" (the found sources' bands removed, the
        noise's own peaks kept); empty: ``threshold`` for every source.
      suppress_s: the suppression half-width (s) the next thresholds were calibrated with.
      window_rate: a looser per-frame rate of the window test (:func:`window_test`;
        None: none), and window_thresholds: the score's thresholds at that rate once
        ``k = 0, 1, 2, ...`` sources are suppressed (the same nulls).
      accumulated_rate: the rate per window of the accumulated-window test
        (:func:`accumulated_score`; None: no such test), accumulated_frames: the window
        lengths (frames, increasing) it was calibrated at, and accumulated_thresholds:
        per length, the thresholds once ``k = 0, 1, 2, ...`` sources are suppressed: the
        ``1 - accumulated_rate`` quantile of :func:`accumulated_score` over random
        windows of that many calibration frames, each with the GCC suppressed around
        ``k`` random directions (:func:`accumulated_nulls`).
      interferers: ``(K, D)`` KNOWN INTERFERERS (positions, m, or unit vectors) learned
        from a noise-only recording (:func:`learn_interferers`: the site's machinery,
        persistent directional peaks above the diffuse field's accumulated level); empty:
        none (always for simulated noise, whose ducts are the simulation's, not a site's).
        :func:`vinejax.rescue.find_sources` suppresses their TDOAs (``suppress_s`` wide)
        in every window before searching, and the further-source, window and accumulated
        thresholds above were calibrated with them suppressed too (so they fall to the
        level the diffuse noise leaves). The cost: a victim within the suppression width
        of an interferer's direction is suppressed with it. ``threshold`` and ``rise_db``
        (the per-frame detection) never suppress them. interferer_scores: each one's
        learning statistic (median accumulated score, :func:`learn_interferers`).
        occupied_rate, occupied_thresholds: per accumulated length, per interferer, the
        ``1 - occupied_rate`` quantile of :func:`occupancy_scores` (the coherence in the
        machine's own directions) over random noise-only windows (:func:`occupancy_nulls`):
        a window above it holds more than the machine there (a victim in its direction,
        :meth:`occupied`), and find_sources does not suppress that machine in it (so
        such a victim is found at the machine's direction, as the louder peak, instead of
        being suppressed with it; a noise-only window unmasks a machine at this rate).
      accumulated_min_pairs: the PAIR NORMALIZATION the accumulated thresholds were
        calibrated with (:func:`accumulated_map`, :data:`DEFAULT_ACCUMULATED_MIN_PAIRS`):
        :func:`vinejax.rescue.find_sources` scores a window's accumulated map the same
        way; None: the plain map (a detector saved before the normalization loads so).
    """

    threshold: float
    false_alarm: float
    statistic: str
    calibration: str
    n_frames: int
    rise_db: float | None = None
    floor_frames: int = 0
    next_thresholds: tuple[float, ...] = ()
    suppress_s: float | None = None
    window_rate: float | None = None
    window_thresholds: tuple[float, ...] = ()
    accumulated_rate: float | None = None
    accumulated_frames: tuple[int, ...] = ()
    accumulated_thresholds: tuple[tuple[float, ...], ...] = ()
    interferers: tuple[tuple[float, ...], ...] = ()
    interferer_scores: tuple[float, ...] = ()
    occupied_rate: float | None = None
    occupied_thresholds: tuple[tuple[float, ...], ...] = ()
    accumulated_min_pairs: float | None = None

    def interferer_mask(self, engine: EvidenceEngine, keep=None) -> np.ndarray | None:
        """``(P, W)`` float32 GCC mask suppressing the :attr:`interferers` (``suppress_s``
        wide, :meth:`EvidenceEngine.suppression_mask`; ``keep (K,)`` bool: only those),
        None without interferers (or none kept)."""
        if not self.interferers:
            return None
        pts = np.asarray(self.interferers, np.float64)
        if pts.shape[1] != engine.mics.shape[1] or self.suppress_s is None:
            raise ValueError(
                f"detector's interferers {pts.shape} do not fit the engine's {engine.field}"
                f" field grid (D = {engine.mics.shape[1]}) or lack suppress_s: recalibrate"
            )
        if keep is not None:
            pts = pts[np.asarray(keep, bool)]
            if not pts.shape[0]:
                return None
        return engine.suppression_mask(pts, float(self.suppress_s))

    def occupied(self, engine: EvidenceEngine, gccs) -> np.ndarray:
        """``(K,)`` bool: which :attr:`interferers`' directions hold more than their
        machine in a window of valid frames' GCCs ``gccs (n, P, W)`` (a victim there):
        :func:`occupancy_scores` of the window's mean GCC above
        :attr:`occupied_thresholds` at the longest calibrated length ``<= n`` (the
        ``1 - occupied_rate`` quantile of the same statistic over random noise-only
        windows as long). All False without such thresholds or for a shorter window."""
        k = len(self.interferers)
        if not k or self.occupied_rate is None or not self.occupied_thresholds:
            return np.zeros(k, bool)
        g = np.asarray(gccs, np.float32)
        j = self._length_index(g.shape[0])
        if j < 0:
            return np.zeros(k, bool)
        regions = interferer_regions(engine, self.interferers, float(self.suppress_s))
        got = occupancy_scores(engine, g.mean(axis=0)[None], regions)[0]
        return got > np.asarray(self.occupied_thresholds[j])

    def _length_index(self, n_frames: int) -> int:
        """Index of the longest calibrated accumulated length <= ``n_frames`` (-1: none)."""
        return int(np.searchsorted(np.asarray(self.accumulated_frames), int(n_frames), "right")) - 1

    def accumulated_threshold(self, n_frames: int, k: int) -> float | None:
        """Threshold of :func:`accumulated_score` for a window of ``n_frames`` valid frames
        after ``k >= 0`` suppressions: calibrated at the longest length <= ``n_frames``
        (the null's quantile falls as frames accumulate, so a shorter length's is the
        conservative one) and the last calibrated ``k`` beyond them; None without an
        accumulated test (or for a window shorter than the shortest length)."""
        if self.accumulated_rate is None or not self.accumulated_frames:
            return None
        j = self._length_index(n_frames)
        if j < 0:
            return None
        row = self.accumulated_thresholds[j]
        return float(row[min(int(k), len(row) - 1)])

    def window_threshold(self, k: int) -> float | None:
        """Per-frame threshold at :attr:`window_rate` after ``k >= 0`` suppressions (the
        last calibrated one beyond them), None without a window rate."""
        if self.window_rate is None or not self.window_thresholds:
            return None
        return float(self.window_thresholds[min(int(k), len(self.window_thresholds) - 1)])

    def next_threshold(self, k: int) -> float:
        """Per-frame score threshold for a further source after ``k >= 1`` suppressions
        (the last calibrated one beyond them; :attr:`threshold` when none were)."""
        if not self.next_thresholds:
            return float(self.threshold)
        return float(self.next_thresholds[min(int(k), len(self.next_thresholds)) - 1])

    def to_dict(self) -> dict:
        """JSON-able copy."""
        return {
            "threshold": float(self.threshold),
            "false_alarm": float(self.false_alarm),
            "statistic": self.statistic,
            "calibration": self.calibration,
            "n_frames": int(self.n_frames),
            "rise_db": None if self.rise_db is None else float(self.rise_db),
            "floor_frames": int(self.floor_frames),
            "next_thresholds": [float(v) for v in self.next_thresholds],
            "suppress_s": None if self.suppress_s is None else float(self.suppress_s),
            "window_rate": None if self.window_rate is None else float(self.window_rate),
            "window_thresholds": [float(v) for v in self.window_thresholds],
            "accumulated_rate": (
                None if self.accumulated_rate is None else float(self.accumulated_rate)
            ),
            "accumulated_frames": [int(v) for v in self.accumulated_frames],
            "accumulated_thresholds": [[float(v) for v in r] for r in self.accumulated_thresholds],
            "interferers": [[float(v) for v in r] for r in self.interferers],
            "interferer_scores": [float(v) for v in self.interferer_scores],
            "occupied_rate": None if self.occupied_rate is None else float(self.occupied_rate),
            "occupied_thresholds": [[float(v) for v in r] for r in self.occupied_thresholds],
            "accumulated_min_pairs": (
                None if self.accumulated_min_pairs is None else float(self.accumulated_min_pairs)
            ),
        }

    @classmethod
    def from_dict(cls, d: dict) -> Detector:
        """The detector of a :meth:`to_dict` copy (e.g. cached per geometry by a command, so
        the calibration runs once). Raises ValueError naming a missing or bad field."""
        try:
            rise = d.get("rise_db")
            det = cls(
                float(d["threshold"]),
                float(d["false_alarm"]),
                str(d["statistic"]),
                str(d.get("calibration", "")),
                int(d.get("n_frames", 0)),
                None if rise is None else float(rise),
                int(d.get("floor_frames", 0)),
                tuple(float(v) for v in d.get("next_thresholds", ())),
                None if d.get("suppress_s") is None else float(d["suppress_s"]),
                None if d.get("window_rate") is None else float(d["window_rate"]),
                tuple(float(v) for v in d.get("window_thresholds", ())),
                None if d.get("accumulated_rate") is None else float(d["accumulated_rate"]),
                tuple(int(v) for v in d.get("accumulated_frames", ())),
                tuple(tuple(float(v) for v in r) for r in d.get("accumulated_thresholds", ())),
                tuple(tuple(float(v) for v in r) for r in d.get("interferers", ())),
                tuple(float(v) for v in d.get("interferer_scores", ())),
                None if d.get("occupied_rate") is None else float(d["occupied_rate"]),
                tuple(tuple(float(v) for v in r) for r in d.get("occupied_thresholds", ())),
                _min_pairs(d.get("accumulated_min_pairs")),
            )
        except KeyError as e:
            raise ValueError(f"detector dict lacks {e.args[0]!r}") from None
        except (TypeError, ValueError):
            raise ValueError(f"detector dict has a bad value: {d!r}") from None
        if det.statistic not in STATISTICS:
            raise ValueError(
                f"detector statistic must be one of {STATISTICS}, got {det.statistic!r}"
            )
        _check_rate("false_alarm", det.false_alarm)
        if det.rise_db is not None and det.floor_frames < 1:
            raise ValueError(f"detector dict has rise_db but floor_frames < 1: {d!r}")
        if len(det.accumulated_thresholds) != len(det.accumulated_frames) or any(
            not r for r in det.accumulated_thresholds
        ):
            raise ValueError(
                "detector dict's accumulated_thresholds must hold one non-empty row per"
                f" accumulated_frames length: {d!r}"
            )
        if len(det.interferer_scores) != len(det.interferers) or (
            det.interferers
            and (det.suppress_s is None or len({len(r) for r in det.interferers}) != 1)
        ):
            raise ValueError(
                "detector dict's interferers must be rows of one length, one score each, with"
                f" suppress_s: {d!r}"
            )
        if det.occupied_thresholds and (
            len(det.occupied_thresholds) != len(det.accumulated_frames)
            or any(len(r) != len(det.interferers) for r in det.occupied_thresholds)
        ):
            raise ValueError(
                "detector dict's occupied_thresholds must hold one row per accumulated_frames"
                f" length, one value per interferer: {d!r}"
            )
        return det


def level_rise(levels, floor_frames: int) -> np.ndarray:
    """Rise (dB) of each frame's in-band level above its floor: ``(L,) -> (L,)``.

    The floor of frame ``i`` is the minimum of the levels of frames
    ``i - floor_frames + 1 .. i`` (causal minimum statistics, as speech-presence
    detectors track a noise floor: the quiet frames between calls set it); frames that
    are not valid (NaN level) are left out of it. A NaN level gives ``-inf``.
    """
    x = np.asarray(levels, np.float64).reshape(-1)
    w = int(floor_frames)
    if w < 1:
        raise ValueError(f"floor_frames must be an integer >= 1, got {floor_frames!r}")
    finite = np.isfinite(x)
    padded = np.concatenate([np.full(w - 1, np.inf), np.where(finite, x, np.inf)])
    floor = np.lib.stride_tricks.sliding_window_view(padded, w).min(axis=-1)
    return np.where(finite, x - floor, -np.inf)


def detect(scores, detector: Detector, levels=None) -> np.ndarray:
    """``(L,)`` bool: frames whose score is above the detector's threshold (NaN: False),
    or, for a detector with a level-rise term, whose in-band level ``levels (L,)`` (dB,
    consecutive frames; :func:`vinejax.rescue.engine.band_level`) rose above its floor by
    more than ``rise_db`` (:func:`level_rise`)."""
    if not isinstance(detector, Detector):
        raise ValueError(f"detector must be a Detector, got {type(detector).__name__}")
    s = np.asarray(scores, np.float64)
    out = np.isfinite(s) & (s > detector.threshold)
    if detector.rise_db is None:
        return out
    if levels is None:
        raise ValueError(
            "detector has a level-rise term (rise_db): pass the frames' levels (dB, the"
            " evidence pass's 'level')"
        )
    lv = np.asarray(levels, np.float64)
    if lv.shape != s.shape:
        raise ValueError(f"levels must have the scores' shape {s.shape}, got {lv.shape}")
    return out | (level_rise(lv, detector.floor_frames) > detector.rise_db)


class OnlineDetector:
    """:func:`detect` one frame at a time, for a live stream (causal, numpy only).

    The same rule as :func:`detect` on the frames pushed so far: a frame is detected when
    its score is above the threshold or, with a level-rise term, its in-band level is
    more than ``rise_db`` above the minimum of the last ``floor_frames`` frames' levels
    (frames that were not valid occupy their place in that window, as in
    :func:`level_rise`). The level of a frame ``(M, N)`` is :func:`frame_level` over the
    band's rfft bins ``bins`` (those of the geometry the detector was calibrated on:
    :func:`vinejax.srp.core.band_bins` of its resolved band).

    Args:
      detector: the :class:`Detector`.
      bins: ``(K,)`` contiguous rfft bin indices of the band (ignored without a rise term).
    """

    def __init__(self, detector: Detector, bins) -> None:
        from collections import deque

        if not isinstance(detector, Detector):
            raise ValueError(f"detector must be a Detector, got {type(detector).__name__}")
        b = np.asarray(bins, np.int64).reshape(-1)
        if detector.rise_db is not None and (b.size == 0 or np.any(np.diff(b) != 1)):
            raise ValueError("bins must be the band's contiguous rfft bin indices")
        self.detector = detector
        self.k0, self.k1 = (int(b[0]), int(b[-1]) + 1) if b.size else (0, 0)
        self._levels: deque = deque(maxlen=max(1, int(detector.floor_frames)))

    def push(self, score: float, frame=None, valid: bool = True) -> bool:
        """One frame: its activity ``score`` and samples ``frame (M, N)`` (needed with a
        rise term); ``valid`` False (silent, NaN) is never detected. Returns detected."""
        det = self.detector
        ok = bool(valid) and math.isfinite(float(score))
        hit = ok and float(score) > det.threshold
        if det.rise_db is None:
            return hit
        if frame is None and ok:
            raise ValueError("a detector with a level-rise term needs each frame's samples")
        level = frame_level(frame, self.k0, self.k1) if ok else math.nan
        self._levels.append(level if math.isfinite(level) else math.inf)
        if not math.isfinite(level):
            return False
        return hit or (level - min(self._levels) > det.rise_db)


def frame_level(frame, k0: int, k1: int) -> float:
    """In-band level (dB) of one frame ``(M, N)``: :func:`vinejax.rescue.engine.band_level`
    of its rfft bins ``k0:k1`` (numpy, float32 like the evidence pass)."""
    spec = np.fft.rfft(np.asarray(frame, np.float32), axis=-1)[..., k0:k1]
    return float(band_level(spec))


def window_detected(n_detected: int, n_frames: int, false_alarm: float, alpha: float) -> bool:
    """Whether ``n_detected`` of ``n_frames`` detections are unlikely from false alarms alone.

    True when ``P(Binomial(n_frames, false_alarm) >= n_detected) < alpha`` (so a
    noise-only window is detected with probability below ``alpha``), and
    ``n_detected >= 1``.
    """
    k, n = int(n_detected), int(n_frames)
    if k < 1:
        return False
    p = float(false_alarm)
    if p <= 0:
        return True
    tail = sum(math.comb(n, j) * p**j * (1 - p) ** (n - j) for j in range(k, n + 1))
    return tail < alpha


def window_test(detections, n_frames: int, alpha: float) -> int | None:
    """Whether a window holds a source, from per-frame detections at several rates.

    ``detections``: ``[(detected (n,) bool, per-frame rate), ...]`` (e.g. the detector's
    own decision at ``false_alarm`` and the score above :meth:`Detector.window_threshold`
    at :attr:`Detector.window_rate`). The window passes when any one of them passes
    :func:`window_detected` at ``alpha / len(detections)`` (Bonferroni: a noise-only
    window passes with probability below ``alpha`` when frames are independent). A few
    strong frames (a call) pass the strict rate, many weak ones (a steady source whose
    coherence two sources or reverberation share) the loose one. Returns the index of the
    first test that passes, or None.
    """
    tests = list(detections)
    a = float(alpha) / max(len(tests), 1)
    for j, (det, rate) in enumerate(tests):
        if window_detected(int(np.sum(det)), int(n_frames), float(rate), a):
            return j
    return None


def calibration_key(engine: EvidenceEngine) -> str:
    """A hex digest of what a detector's threshold depends on (microphones, grid, sample
    rate, frame, localizer settings, statistic): a command may cache a
    :meth:`Detector.to_dict` under it and skip the calibration next time."""
    import hashlib

    h = hashlib.sha256()
    h.update(np.ascontiguousarray(engine.mics, np.float32).tobytes())
    h.update(np.ascontiguousarray(engine.grid, np.float32).tobytes())
    h.update(repr((engine.fs, engine.frame, engine.config, engine.statistic)).encode())
    return h.hexdigest()[:32]


def _min_pairs(value) -> float | None:
    """``value`` as the pair normalization's floor (a finite number >= 1) or None; else a
    ValueError naming ``accumulated_min_pairs``."""
    if value is None:
        return None
    try:
        v = float(value)
    except (TypeError, ValueError):
        v = math.nan
    if isinstance(value, bool) or not (math.isfinite(v) and v >= 1.0):
        raise ValueError(
            f"accumulated_min_pairs must be a number of pairs >= 1 or None, got {value!r}"
        )
    return v


def _check_rate(name: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        v = math.nan
    if not 0 < v < 1:
        raise ValueError(f"{name} must be a rate in (0, 1), got {value!r}")
    return v


def check_duration(name: str, value, alternative: str = "") -> float:
    """``value`` as a positive finite duration (s); else a ValueError naming ``name`` (and
    ``alternative``, e.g. ``" or None"``). Shared by the rescue modules' arguments."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        v = math.nan
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be a positive duration (s){alternative}, got {value!r}")
    return v


def noise_frames(
    mics,
    fs: float,
    n_frames: int,
    frame: int,
    *,
    seed: int = 0,
    noise_sources=DEFAULT_NOISE_SOURCES,
    noise_source_fraction: float = DEFAULT_NOISE_FRACTION,
    sensor_below_db: float | None = SENSOR_BELOW_AMBIENT_DB,
    batch: int = 256,
) -> np.ndarray:
    """``(n_frames, M, frame)`` float32 frames of noise only (no source), as calibrated on.

    Diffuse field (``diffuse_dim`` = D) plus ``noise_sources`` (``(K, 2)`` or ``(K, D)``
    positions, m; a 2-D position is lifted to ``z = 0`` for 3-D arrays) carrying
    ``noise_source_fraction`` of the ambient power, plus white sensor noise
    ``sensor_below_db`` below the ambient (None: none).
    """
    import jax
    import jax.numpy as jnp

    from vinejax.simulate import simulate_frames

    m = np.asarray(mics, np.float32)
    dim = m.shape[1]
    kw: dict = {"noise": "diffuse", "diffuse_dim": dim}
    ns = np.asarray(noise_sources if noise_sources is not None else (), np.float32)
    if ns.size:
        ns = ns.reshape(ns.shape[0], -1)
        if ns.shape[1] == 2 and dim == 3:
            ns = np.concatenate([ns, np.zeros((ns.shape[0], 1), np.float32)], axis=1)
        if ns.shape[1] != dim:
            raise ValueError(
                f"noise_sources must be (K, 2) or (K, {dim}) positions, got {ns.shape}"
            )
        kw.update(noise_sources=ns, noise_source_fraction=float(noise_source_fraction))
    # source term switched off (zero transfer): only the ambient field and the sensors
    zeros = jnp.zeros((m.shape[0], frame // 2 + 1), jnp.complex64)
    dummy = np.zeros(dim, np.float32)
    dummy[0] = 1.0
    key = jax.random.PRNGKey(int(seed))
    out = []
    b = max(1, min(int(batch), int(n_frames)))
    for i in range(-(-int(n_frames) // b)):
        k = jax.random.fold_in(key, i)
        x = simulate_frames(k, m, dummy, fs, b, frame, snr_db=0.0, transfer=zeros, **kw)
        if sensor_below_db is not None:
            z = jax.random.normal(jax.random.fold_in(k, 99), x.shape, jnp.float32)
            x = x + 10.0 ** (-float(sensor_below_db) / 20.0) * z
        out.append(np.asarray(x, np.float32))
    return np.concatenate(out)[: int(n_frames)]


def score_levels(engine: EvidenceEngine, frames, batch: int = 64, *, gcc: bool = False):
    """Activity scores ``(L,)`` and in-band levels ``(L,)`` (dB; NaN where not valid) of
    frames ``(L, M, N)`` by the engine's pass (fixed batches); with ``gcc``, also the
    frames' window GCCs ``(L, P, W)``."""
    frames = np.asarray(frames, np.float32)
    keys = ("score", "level", "gcc") if gcc else ("score", "level")
    parts: dict[str, list] = {k: [] for k in keys}
    for i in range(0, frames.shape[0], batch):
        chunk = frames[i : i + batch]
        pad = batch - chunk.shape[0]
        if pad:
            chunk = np.concatenate([chunk, np.zeros((pad, *chunk.shape[1:]), np.float32)])
        out = engine.run(chunk, with_map=False)
        for k in keys:
            parts[k].append(out[k][: batch - pad])
    return tuple(np.concatenate(parts[k]) for k in keys)


def score_frames(engine: EvidenceEngine, frames, batch: int = 64) -> np.ndarray:
    """Activity scores ``(L,)`` of frames ``(L, M, N)`` by the engine's pass (fixed batches)."""
    return score_levels(engine, frames, batch)[0]


def suppressed_scores(
    engine: EvidenceEngine, gccs, k: int, width_s: float, rng, statistic: str
) -> np.ndarray:
    """Scores ``(L,)`` of frames' GCCs ``(L, P, W)`` with each frame's GCC suppressed
    around ``k`` distinct random grid directions / points (``width_s`` half-width,
    :meth:`EvidenceEngine.suppression_mask`): the null of a further source's score."""
    g = np.asarray(gccs, np.float32)
    out = []
    for i in range(0, g.shape[0], 256):  # masks and maps in chunks (G values per frame)
        chunk = g[i : i + 256]
        maps = engine.maps(chunk * random_masks(engine, chunk.shape[0], k, width_s, rng))
        out.append(np.asarray(activity_score(maps, engine.num_pairs, statistic)))
    return np.concatenate(out)


def random_windows(rng, count: int, n_all: int, n: int) -> np.ndarray:
    """``(count, n)`` indices: ``count`` random windows of ``n`` distinct frames of
    ``n_all`` (the draws of the accumulated nulls and of the interferer learning)."""
    return np.argpartition(rng.random((int(count), int(n_all))), int(n) - 1, axis=1)[:, : int(n)]


def random_masks(engine: EvidenceEngine, count: int, k: int, width_s: float, rng) -> np.ndarray:
    """``(count, P, W)`` float32 suppression masks, each around ``k`` distinct random grid
    directions / points (:meth:`EvidenceEngine.suppression_mask` of each draw; all ones
    for ``k = 0``)."""
    p, w = engine.num_pairs, engine.lags.size
    k = min(int(k), engine.grid.shape[0])
    if k == 0:
        return np.ones((int(count), p, w), np.float32)
    pick = np.stack([rng.choice(engine.grid.shape[0], size=k, replace=False) for _ in range(count)])
    tau = engine.pair_tdoas(engine.grid[pick.reshape(-1)]).reshape(int(count), k, -1)
    return engine.suppression_masks(tau, width_s)


def normalized_maps(maps, coverage, num_pairs: int, min_pairs: float | None):
    """Maps ``(B, G)`` (pair units) divided direction by direction by the pairs their
    masks leave them, ``coverage (B, G)`` (the maps of the masks themselves: the lookup is
    linear, so the map of a 0/1 mask counts the unmasked pairs at each direction), at
    least ``min_pairs``, and scaled back to ``num_pairs`` pairs (:func:`accumulated_map`);
    ``min_pairs`` None: the maps unchanged."""
    if min_pairs is None:
        return maps
    return maps * (float(num_pairs) / np.maximum(coverage, float(min_pairs)))


def accumulated_map(
    engine: EvidenceEngine, gccs, mask=None, min_pairs: float | None = None, coverage=None
) -> np.ndarray:
    """A window's ACCUMULATED map ``(G,)`` (pair units): the lookup of the mean GCC of its
    frames ``gccs (n, P, W)``, each times ``mask (P, W)`` (e.g. the found sources
    suppressed), with the PAIR NORMALIZATION ``min_pairs`` (:func:`normalized_maps`,
    :data:`DEFAULT_ACCUMULATED_MIN_PAIRS`; None: the plain map): each direction's value is
    divided by the pairs left to it, ``coverage (G,)`` (default the map of ``mask``
    itself; :func:`vinejax.rescue.find_sources` gives the known interferers' mask's), at
    least ``min_pairs``, times ``P``: the mean coherence of the pairs that still see a
    source there, so a source whose TDOAs a suppression covers in some pairs is not
    diluted by them."""
    g = np.asarray(gccs, np.float32)
    if g.ndim != 3 or g.shape[0] < 1 or g.shape[1:] != (engine.num_pairs, engine.lags.size):
        raise ValueError(
            f"gccs must be (n >= 1, {engine.num_pairs}, {engine.lags.size}) window GCCs, got"
            f" {g.shape}"
        )
    mp = _min_pairs(min_pairs)
    mean = g.mean(axis=0) if mask is None else g.mean(axis=0) * np.asarray(mask, np.float32)
    if mp is None or (coverage is None and (mask is None or np.all(np.asarray(mask) == 1))):
        return engine.maps(mean[None])[0]  # no normalization, or nothing masked
    if coverage is None:
        m, cover = engine.maps(np.stack([mean, np.asarray(mask, np.float32)]))
    else:
        m, cover = engine.maps(mean[None])[0], np.asarray(coverage, np.float64)
        if cover.shape != m.shape:
            raise ValueError(f"coverage must be ({m.size},) pairs per direction, got {cover.shape}")
    return normalized_maps(m, cover, engine.num_pairs, mp)


def accumulated_score(
    engine: EvidenceEngine,
    gccs,
    statistic: str = DEFAULT_STATISTIC,
    mask=None,
    min_pairs: float | None = None,
) -> float:
    """Activity score of a window's ACCUMULATED map: ``statistic`` (:func:`activity_score`)
    of :func:`accumulated_map` (the lookup of the mean GCC of the window's frames ``gccs
    (n, P, W)``, each times ``mask (P, W)``; ``min_pairs``: its pair normalization).

    A static source's coherence adds up over the frames while the diffuse noise's
    fluctuation averages out, so the statistic's null (noise only) shrinks with ``n``
    towards the coherence of the noise's own static directional sources: its thresholds
    are calibrated per window length (:func:`accumulated_nulls`)."""
    m = accumulated_map(engine, gccs, mask, min_pairs)
    return float(activity_score(m[None], engine.num_pairs, statistic)[0])


def accumulated_nulls(
    engine: EvidenceEngine,
    gccs,
    lengths,
    k_max: int,
    draws: int,
    width_s: float,
    rng,
    statistic: str = DEFAULT_STATISTIC,
    chunk: int = 128,
    *,
    base_mask=None,
    min_pairs: float | None = None,
) -> np.ndarray:
    """Null samples ``(len(lengths), k_max + 1, draws)`` of :func:`accumulated_score` on
    noise-only frames' GCCs ``gccs (L, P, W)``: per window length ``n``, ``draws`` random
    windows of ``n`` distinct calibration frames (``n <= L``), each with the GCC suppressed
    around ``k = 0 .. k_max`` random directions (:func:`random_masks`, the same for all
    the window's frames, as a found source's suppression is) and by ``base_mask (P, W)``
    (e.g. the known interferers' suppression; default none), scored with the pair
    normalization ``min_pairs`` by the pairs ``base_mask`` leaves each direction (None:
    none), as :func:`vinejax.rescue.find_sources` scores a window.

    Random subsets of frames, not consecutive runs: the frames of simulated noise are
    independent, and subsets give many more nearly independent windows than a recording
    holds runs; what is static in the noise (its directional sources, the site's
    machinery) is in every frame, so it accumulates in every draw as in use."""
    g = np.asarray(gccs, np.float32)
    n_all = g.shape[0]
    mp = _min_pairs(min_pairs)
    base = None if base_mask is None else np.asarray(base_mask, np.float32)
    out = np.empty((len(lengths), int(k_max) + 1, int(draws)), np.float64)
    cover0 = None
    if mp is not None and base is not None:  # the pairs the base mask leaves each direction
        cover0 = engine.maps(base[None])[0][None]
    for a, n in enumerate(lengths):
        n = int(n)
        if not 1 <= n <= n_all:
            raise ValueError(f"window length {n} needs 1..{n_all} calibration frames")
        for i in range(0, int(draws), chunk):
            b = min(chunk, int(draws) - i)
            mean = g[random_windows(rng, b, n_all, n)].mean(axis=1)  # (b, P, W)
            for k in range(int(k_max) + 1):
                masks = random_masks(engine, b, k, width_s, rng)
                if base is not None:
                    masks = masks * base
                m = engine.maps(mean * masks)
                if cover0 is not None:
                    m = normalized_maps(m, cover0, engine.num_pairs, mp)
                out[a, k, i : i + b] = activity_score(m, engine.num_pairs, statistic)
    return out


def interferer_regions(engine: EvidenceEngine, points, width_s: float) -> list[np.ndarray]:
    """Per interferer ``points (K, D)``: the grid indices whose pair TDOAs all lie within
    ``width_s`` of its own (the directions its suppression removes whole), the nearest
    grid point always among them."""
    pts = np.asarray(points, np.float64).reshape(-1, engine.mics.shape[1])
    tau_g = engine.pair_tdoas(engine.grid)  # (G, P)
    out = []
    for tau in engine.pair_tdoas(pts):
        d = np.abs(tau_g - tau[None])
        idx = np.flatnonzero(np.all(d <= width_s, axis=1))
        near = int(np.argmin(np.max(d, axis=1)))
        out.append(np.union1d(idx, [near]).astype(np.int64))
    return out


def occupancy_scores(engine: EvidenceEngine, mean_gccs, regions) -> np.ndarray:
    """``(B, K)``: the peak over each interferer's region (:func:`interferer_regions`) of
    the map of mean GCCs ``(B, P, W)`` (nothing suppressed), over the pair count: how much
    coherence a window holds in a machine's direction."""
    m = engine.maps(mean_gccs)
    return np.stack([m[:, r].max(axis=1) for r in regions], axis=1) / engine.num_pairs


def occupancy_nulls(
    engine: EvidenceEngine, gccs, points, lengths, draws: int, width_s: float, rng, chunk=128
) -> np.ndarray:
    """Null samples ``(len(lengths), K, draws)`` of :func:`occupancy_scores` on random
    windows of ``n`` distinct noise-only frames ``gccs (L, P, W)`` per length: the
    machines alone in their directions."""
    g = np.asarray(gccs, np.float32)
    regions = interferer_regions(engine, points, width_s)
    out = np.empty((len(lengths), len(regions), int(draws)))
    for a, n in enumerate(lengths):
        for i in range(0, int(draws), chunk):
            b = min(chunk, int(draws) - i)
            idx = random_windows(rng, b, g.shape[0], int(n))
            out[a, :, i : i + b] = occupancy_scores(engine, g[idx].mean(axis=1), regions).T
    return out


def learn_interferers(
    engine: EvidenceEngine,
    gccs,
    diffuse_gccs,
    max_count: int,
    width_s: float,
    rng,
    *,
    frames: int = INTERFERER_FRAMES,
    rate: float = INTERFERER_RATE,
    draws: int = INTERFERER_DRAWS,
    statistic: str = DEFAULT_STATISTIC,
) -> tuple[np.ndarray, np.ndarray]:
    """KNOWN INTERFERERS of a noise-only recording: its persistent directional peaks.

    A site's machinery is static and always on, so the accumulated map of a noise-only
    recording's frames ``gccs (L, P, W)`` peaks at it. Candidate ``j = 0, 1, ...`` is the
    (sub-grid refined) peak of the whole recording's accumulated map with candidates
    ``0 .. j - 1`` suppressed (``width_s`` half-width); it is learned when the median of
    :func:`accumulated_score` over ``draws`` random windows of ``n = min(frames, L)``
    recording frames (the same suppressions) is above the ``1 - rate`` quantile of the
    same statistic on DIFFUSE noise alone (``diffuse_gccs (L_d, P, W)``: windows of ``n``
    of its frames with ``j`` random directions suppressed, :func:`accumulated_nulls`):
    persistent excess coherence, not the diffuse field's fluctuation. The search stops
    at the first candidate that fails, or after ``max_count``.

    Returns:
      ``(points (K, D), scores (K,))``: the interferers (positions, m, or unit vectors)
      and their medians, ``K <= max_count`` (``(0, D)`` when none).
    """
    g = np.asarray(gccs, np.float32)
    gd = np.asarray(diffuse_gccs, np.float32)
    dim = engine.mics.shape[1]
    count = int(max_count)
    if count < 1:
        return np.zeros((0, dim)), np.zeros(0)
    n = min(int(frames), g.shape[0], gd.shape[0])
    if n < 1:
        raise ValueError("learn_interferers needs at least one frame of each noise")
    null = accumulated_nulls(engine, gd, (n,), count - 1, int(draws), width_s, rng, statistic)
    limits = np.quantile(null[0], 1.0 - float(rate), axis=-1, method="higher")  # (count,)
    idx = random_windows(rng, int(draws), g.shape[0], n)
    means = np.stack([g[i].mean(axis=0) for i in idx])  # (draws, P, W)
    mean_all = g.mean(axis=0)
    mask = np.ones(g.shape[1:], np.float32)
    points, scores = [], []
    for j in range(count):
        est = engine.peaks(engine.maps((mean_all * mask)[None]))[0][0]
        stat = float(
            np.median(activity_score(engine.maps(means * mask), engine.num_pairs, statistic))
        )
        if not stat > limits[j]:
            break
        points.append(est)
        scores.append(stat)
        mask = mask * engine.suppression_mask(est[None], width_s)
    return np.asarray(points, np.float64).reshape(-1, dim), np.asarray(scores, np.float64)


def union_thresholds(scores, rises, false_alarm: float) -> tuple[float, float, float]:
    """Thresholds ``(t_score, t_rise, q)`` on two statistics of the same noise-only frames
    such that ``score > t_score or rise > t_rise`` holds in at most a ``false_alarm`` share
    of them: each is the empirical ``1 - q`` quantile of its statistic, with the largest
    ``q`` in ``[p / 2, p]`` (bisection) whose union rate is at most ``p``."""
    s = np.asarray(scores, np.float64)
    r = np.asarray(rises, np.float64)
    p = float(false_alarm)

    def at(q):
        ts = float(np.quantile(s, 1.0 - q, method="higher"))
        tr = float(np.quantile(r, 1.0 - q, method="higher"))
        return ts, tr, float(np.mean((s > ts) | (r > tr)))

    lo, hi = p / 2.0, p
    ts, tr, rate = at(hi)
    if rate <= p:
        return ts, tr, hi
    best = (*at(lo)[:2], lo)
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        ts, tr, rate = at(mid)
        if rate <= p:
            lo, best = mid, (ts, tr, mid)
        else:
            hi = mid
    return best


def _noise_recording(noise, engine: EvidenceEngine) -> np.ndarray:
    """Frames ``(L, M, N)`` float32 of a noise-only recording: ``(M, T)`` samples (framed
    without overlap) or ``(L, M, N)`` consecutive frames. Raises ValueError naming the
    problem (shape, channels, NaN/inf samples)."""
    from vinejax.pipeline import frame_signal

    x = np.asarray(noise)
    m, n = engine.mics.shape[0], engine.frame
    if x.ndim not in (2, 3) or not np.issubdtype(x.dtype, np.number):
        raise ValueError(
            f"noise must be (M, T) samples or (L, M, N) frames of a noise-only recording, got"
            f" shape {x.shape}"
        )
    if x.shape[-2 if x.ndim == 3 else 0] != m:
        got = x.shape[-2 if x.ndim == 3 else 0]
        raise ValueError(
            f"noise has {got} channels but mics lists {m} microphones: record the noise with"
            " the same array (channel k is microphone k)"
        )
    if x.ndim == 3 and x.shape[-1] != n:
        raise ValueError(f"noise frames have {x.shape[-1]} samples, the engine takes {n}")
    if x.ndim == 2:
        if x.shape[1] < n:
            raise ValueError(f"noise has {x.shape[1]} samples, shorter than one {n}-sample frame")
        x = frame_signal(x, n, n)
    bad = ~np.all(np.isfinite(x), axis=(1, 2))
    if np.any(bad):
        raise ValueError(
            f"noise has NaN or inf samples in {int(bad.sum())} of {x.shape[0]} frames (first"
            f" frame {int(np.flatnonzero(bad)[0])}): cut them out of the recording"
        )
    return np.asarray(x, np.float32)


def calibrate_detector(
    mics,
    fs: float,
    *,
    grid,
    config: LocalizerConfig | None = None,
    false_alarm: float = 0.01,
    seconds: float = 90.0,
    seed: int = 0,
    frame: int = 2048,
    statistic: str = DEFAULT_STATISTIC,
    noise_sources=DEFAULT_NOISE_SOURCES,
    noise_source_fraction: float = DEFAULT_NOISE_FRACTION,
    engine: EvidenceEngine | None = None,
    noise=None,
    floor_s: float | None = DEFAULT_FLOOR_S,
    next_sources: int = DEFAULT_NEXT_SOURCES,
    suppress_s: float | None = None,
    window_rate: float | None = DEFAULT_WINDOW_RATE,
    accumulated_rate: float | None = DEFAULT_ACCUMULATED_RATE,
    window_frames=DEFAULT_WINDOW_FRAMES,
    window_draws: int = DEFAULT_WINDOW_DRAWS,
    interferers: int | None = None,
    accumulated_min_pairs: float | None = DEFAULT_ACCUMULATED_MIN_PAIRS,
) -> Detector:
    """Threshold for a per-frame false-alarm rate on noise-only input: a recording of the
    site with nobody calling (``noise``) or, by default, simulated noise.

    Args:
      mics: ``(M, D)`` microphone positions (m); grid: ``(G, D)`` candidates.
      fs: sample rate (Hz).
      config: :class:`vinejax.srp.LocalizerConfig` of the evidence pass.
      false_alarm: per-frame false-alarm rate in (0, 1) (default 1 %).
      seconds: noise simulated (the quantile's precision: ``sqrt(p (1 - p) / L)``;
        90 s = 1938 frames of 2048 at 44.1 kHz gives 1 % +- 0.23 %); not used with
        ``noise``.
      seed: random seed of the simulation.
      frame: samples per frame.
      statistic: activity statistic (:data:`STATISTICS`).
      noise_sources, noise_source_fraction: the directional noise (see :func:`noise_frames`).
      engine: an already built engine for this geometry (skips building one; its
        microphones, grid, sample rate and frame are the ones calibrated).
      noise: a noise-only recording made with this array where it is used (the robot
        holding still, nobody calling): ``(M, T)`` samples at ``fs`` or ``(L, M, N)``
        consecutive frames; calibrates on it instead of the simulation. It needs at least
        ``1 / false_alarm`` frames (10x that for a precise quantile) and no NaN/inf.
      floor_s: window (s) of the level's running-minimum floor of the level-rise term
        (:func:`level_rise`, :data:`DEFAULT_FLOOR_S`); None: the score's threshold
        alone (no rise term).
      next_sources: how many further-source thresholds to calibrate
        (:attr:`Detector.next_thresholds`, for :func:`vinejax.rescue.find_sources`;
        0: none, every source then uses ``threshold``).
      suppress_s: GCC suppression half-width (s) of those thresholds (default
        ``1 / f_max``, :func:`vinejax.rescue.sources.default_suppression`).
      window_rate: the looser per-frame rate of the window test (:func:`window_test`,
        :data:`DEFAULT_WINDOW_RATE`; must be above ``false_alarm``), or None.
      accumulated_rate: rate per window of the accumulated-window test of
        :func:`vinejax.rescue.find_sources` (:func:`accumulated_score` against the
        ``1 - accumulated_rate`` quantile of its null, :data:`DEFAULT_ACCUMULATED_RATE`),
        or None (no such test: the per-frame window tests alone, as before).
      window_frames: window lengths (frames) to calibrate it at
        (:data:`DEFAULT_WINDOW_FRAMES`; lengths beyond the valid calibration frames are
        left out); window_draws: random noise windows per length (at least
        ``1 / accumulated_rate``; the quantile's precision: :data:`DEFAULT_WINDOW_DRAWS`).
        Directional noise in the calibration (the simulated ducts, or the site's
        machinery in a recording) is static, so it accumulates like a source: the
        threshold of a long window tends to that noise's own coherence at its direction,
        and a victim is detected only where its accumulated coherence exceeds the
        machinery's (a recording of the site knows the real machinery; the simulated
        free-field ducts are more coherent than a machine heard through a room's
        reverberation, so there the threshold is conservative).
      interferers: with a noise recording, the most KNOWN INTERFERERS to learn from it
        (:func:`learn_interferers`; default None: :data:`DEFAULT_INTERFERERS`, chosen by
        measurement; 0: none, the thresholds as before). The site's machinery is
        persistent and directional: learned, its TDOAs are suppressed in the noise the
        further-source, window and accumulated thresholds are calibrated on (so they fall
        to what the diffuse field leaves, instead of the machinery's own accumulated
        coherence) and in every window :func:`vinejax.rescue.find_sources` searches (so
        the machinery is never reported as a source). The cost: a victim within the
        suppression width (``suppress_s``) of a machine's direction is suppressed too
        and not found. The diffuse null of the learning test is simulated
        (:data:`INTERFERER_DIFFUSE_FRAMES` frames of diffuse + sensor noise, as
        :func:`noise_frames` without directional sources). Simulated calibration noise
        has no site machinery to learn (its ducts are the simulation's assumption):
        None means 0 there and a positive value is an error.
      accumulated_min_pairs: the accumulated test's PAIR NORMALIZATION
        (:func:`accumulated_map`, :data:`DEFAULT_ACCUMULATED_MIN_PAIRS`): its nulls are
        scored so, and :func:`vinejax.rescue.find_sources` scores windows so; None: the
        plain map (as before).

    Returns:
      :class:`Detector`. Without a rise term its threshold is the ``1 - false_alarm``
      empirical quantile of the scores; with one, the score's and the rise's thresholds
      are their ``1 - q`` quantiles for the ``q`` at which their union flags at most
      ``false_alarm`` of the calibration frames (:func:`union_thresholds`).

    Raises:
      ValueError: a rate outside (0, 1), too few noise frames for the rate, a bad
        noise recording (channels, NaN), a bad geometry (named).
    """
    p = _check_rate("false_alarm", false_alarm)
    if noise is None:
        secs = check_duration("seconds", seconds)
    if floor_s is not None:
        check_duration("floor_s", floor_s, " or None")
    if engine is None:
        engine = make_engine(mics, grid, fs, config, frame=frame, statistic=statistic)
    elif engine.statistic != statistic:
        raise ValueError(f"statistic {statistic!r} differs from the engine's {engine.statistic!r}")
    if isinstance(next_sources, bool) or int(next_sources) != next_sources or next_sources < 0:
        raise ValueError(f"next_sources must be an integer >= 0, got {next_sources!r}")
    if interferers is None:
        n_int = DEFAULT_INTERFERERS if noise is not None else 0
    elif (
        isinstance(interferers, bool)
        or not isinstance(interferers, int | np.integer)
        or (interferers < 0)
    ):
        raise ValueError(f"interferers must be an integer >= 0 or None, got {interferers!r}")
    elif interferers > 0 and noise is None:
        raise ValueError(
            f"interferers={interferers!r} needs a noise-only recording (noise=): simulated"
            " noise has no site machinery to learn; give noise= or interferers=0"
        )
    else:
        n_int = int(interferers)
    width = 1.0 / engine.fmax if suppress_s is None else suppress_s
    if not (np.isscalar(width) and math.isfinite(width) and width > 0):
        raise ValueError(f"suppress_s must be a positive duration (s), got {suppress_s!r}")
    min_pairs = _min_pairs(accumulated_min_pairs)
    if window_rate is not None:
        wr = _check_rate("window_rate", window_rate)
        if wr <= p:
            raise ValueError(f"window_rate must be above false_alarm ({p:g}), got {window_rate!r}")
    lengths = ()
    if accumulated_rate is not None:
        ar = _check_rate("accumulated_rate", accumulated_rate)
        lengths = _check_lengths(window_frames)
        if (
            isinstance(window_draws, bool)
            or not isinstance(window_draws, int | np.integer)
            or (window_draws * ar < 1.0)
        ):
            raise ValueError(
                f"window_draws must be an integer >= 1 / accumulated_rate ({math.ceil(1 / ar)}),"
                f" got {window_draws!r}"
            )
    if noise is not None:
        frames = _noise_recording(noise, engine)
        n = frames.shape[0]
    else:
        n = int(secs * engine.fs // engine.frame)
    if n * p < 1.0:
        need = math.ceil(engine.frame / (p * engine.fs) * 10) / 10
        what = "noise recording" if noise is not None else f"seconds={seconds!r}"
        raise ValueError(
            f"{what} gives {n} noise frames, too few for a {p:g} false-alarm"
            f" quantile: give at least {need:g} s (10x that for a precise one)"
        )
    if noise is None:
        frames = noise_frames(
            engine.mics,
            engine.fs,
            n,
            engine.frame,
            seed=seed,
            noise_sources=noise_sources,
            noise_source_fraction=noise_source_fraction,
        )
    scores, levels, gccs = score_levels(engine, frames, gcc=True)
    ok = np.isfinite(scores)
    if ok.sum() * p < 1.0:
        raise ValueError(
            f"noise has {int(ok.sum())} valid (not silent) frames of {n}, too few for a {p:g}"
            " false-alarm quantile: give a longer recording"
        )
    secs_used = n * engine.frame / engine.fs
    if noise is not None:
        what = f"recording: {n} frames ({secs_used:.1f} s) of a noise-only recording"
    else:
        k = 0 if noise_sources is None else len(noise_sources)
        what = (
            f"simulated: {n} frames ({secs_used:.1f} s) of simulated noise only: diffuse"
            f" field + {k} directional sources ({noise_source_fraction:g} of the power) +"
            f" sensor noise {SENSOR_BELOW_AMBIENT_DB:g} dB below, seed {seed}"
        )
    what += f"; statistic {statistic}"
    gcal = gccs[ok]
    known: tuple = ((), ())
    if n_int:
        diffuse = noise_frames(
            engine.mics, engine.fs, INTERFERER_DIFFUSE_FRAMES, engine.frame,
            seed=int(seed) + 7919, noise_sources=None,
        )  # fmt: skip
        d_scores, _, d_gccs = score_levels(engine, diffuse, gcc=True)
        pts, isc = learn_interferers(
            engine, gcal, d_gccs[np.isfinite(d_scores)], n_int, float(width),
            np.random.default_rng([int(seed), 59]), statistic=statistic,
        )  # fmt: skip
        if pts.shape[0]:
            known = (tuple(tuple(float(v) for v in r) for r in pts), tuple(float(v) for v in isc))
            gcal = gcal * engine.suppression_mask(pts, float(width))
        what += f"; {pts.shape[0]} known interferer(s) learned (at most {n_int})"
    rng = np.random.default_rng([int(seed), 31])
    null0 = scores[ok] if not known[0] else _chunked_scores(engine, gcal, statistic)
    nulls = [null0] + [
        suppressed_scores(engine, gcal, k, width, rng, statistic)
        for k in range(1, int(next_sources) + 1)
    ]  # the score with 0, 1, 2, ... random directions (and the interferers) suppressed

    def quantile(x, rate):
        return float(np.quantile(x, 1.0 - rate, method="higher"))

    nxt = tuple(quantile(x, p) for x in nulls[1:])
    # the suppression width, kept when any threshold or the interferers were made with it
    sup = float(width) if nxt or accumulated_rate is not None or known[0] else None
    loose = () if window_rate is None else tuple(quantile(x, float(window_rate)) for x in nulls)
    wrate = None if window_rate is None else float(window_rate)
    acc: tuple = (None, (), ())
    occ: tuple = (None, ())
    if accumulated_rate is not None:
        use = tuple(v for v in lengths if v <= int(ok.sum()))
        base = engine.suppression_mask(np.asarray(known[0]), float(width)) if known[0] else None
        samples = accumulated_nulls(
            engine, gcal, use, int(next_sources), int(window_draws), float(width),
            np.random.default_rng([int(seed), 47]), statistic, base_mask=base,
            min_pairs=min_pairs,
        )  # fmt: skip
        rows = tuple(
            tuple(quantile(x, float(accumulated_rate)) for x in per_k) for per_k in samples
        )
        acc = (float(accumulated_rate), use, rows)
        if known[0]:
            occ_null = occupancy_nulls(
                engine, gccs[ok], known[0], use, int(window_draws), float(width),
                np.random.default_rng([int(seed), 61]),
            )  # fmt: skip
            occ = (
                OCCUPIED_RATE,
                tuple(tuple(quantile(x, OCCUPIED_RATE) for x in per_j) for per_j in occ_null),
            )
    mp_kept = min_pairs if accumulated_rate is not None else None
    if floor_s is None:
        threshold = quantile(scores[ok], p)
        return Detector(
            threshold, p, statistic, what, n, None, 0, nxt, sup, wrate, loose, *acc, *known, *occ,
            accumulated_min_pairs=mp_kept,
        )  # fmt: skip
    w = max(1, round(float(floor_s) * engine.fs / engine.frame))
    rises = level_rise(levels, w)
    threshold, rise_db, q = union_thresholds(scores[ok], rises[ok], p)
    what += f" or level rise over a {w}-frame floor (each at {q:.3g})"
    return Detector(
        threshold, p, statistic, what, n, rise_db, w, nxt, sup, wrate, loose, *acc, *known, *occ,
        accumulated_min_pairs=mp_kept,
    )  # fmt: skip


def _chunked_scores(engine: EvidenceEngine, gccs, statistic: str, chunk: int = 256) -> np.ndarray:
    """Scores ``(L,)`` of the maps of GCCs ``(L, P, W)``, ``chunk`` frames per map call."""
    g = np.asarray(gccs, np.float32)
    out = [
        np.asarray(activity_score(engine.maps(g[i : i + chunk]), engine.num_pairs, statistic))
        for i in range(0, g.shape[0], chunk)
    ]
    return np.concatenate(out) if out else np.zeros(0)


def _check_lengths(window_frames) -> tuple[int, ...]:
    """``window_frames`` as increasing distinct integers >= 1, else a named ValueError."""
    try:
        vals = [v for v in window_frames]
    except TypeError:
        vals = None
    if (
        not vals
        or any(isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1 for v in vals)
        or any(b <= a for a, b in zip(vals, vals[1:], strict=False))
    ):
        raise ValueError(
            "window_frames must be increasing integers >= 1 (window lengths in frames), got"
            f" {window_frames!r}"
        )
    return tuple(int(v) for v in vals)


__all__ += ["noise_frames", "score_frames", "score_levels", "calibration_key"]
__all__ += ["level_rise", "union_thresholds", "suppressed_scores", "window_test"]
__all__ += ["DEFAULT_FLOOR_S", "DEFAULT_NEXT_SOURCES", "DEFAULT_WINDOW_RATE"]
__all__ += ["accumulated_score", "accumulated_nulls", "random_masks", "random_windows"]
__all__ += ["DEFAULT_WINDOW_FRAMES", "DEFAULT_WINDOW_DRAWS", "DEFAULT_ACCUMULATED_RATE"]
__all__ += ["learn_interferers", "DEFAULT_INTERFERERS", "INTERFERER_FRAMES", "INTERFERER_RATE"]
__all__ += ["INTERFERER_DRAWS", "INTERFERER_DIFFUSE_FRAMES", "OCCUPIED_RATE"]
__all__ += ["interferer_regions", "occupancy_scores", "occupancy_nulls"]
__all__ += ["accumulated_map", "normalized_maps", "DEFAULT_ACCUMULATED_MIN_PAIRS"]
