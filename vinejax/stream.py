"""Real-time localization over a stream of samples.

:class:`StreamingLocalizer` keeps a ring buffer of the last ``frame_len``
samples of every channel, localizes a frame every ``hop`` samples with the
jitted ``vinejax.srp.make_localizer`` (lag table built once), and tracks the
estimate over time with a constant-velocity Kalman tracker
(:class:`vinejax.rescue.track.Tracker`: gating, birth, death, assignment; in far
field on the circle or sphere). Invalid frames (silent, non-finite), and with a
calibrated ``detector`` the frames it rejects, never update a track: the tracks only
coast through them (in far field for up to 3 s, longer than a talker's pauses: the
tracker's defaults); a frame the detector passes by the level's rise with a map peak score
below its threshold counts with a larger measurement noise (``Tracker(score_noise=)``, the
map says how sure the frame is). The tracked estimate is the primary track's
(:meth:`~vinejax.rescue.track.Tracker.primary`). A discontinuity in the device sample
index (lost packets) empties the ring so that no frame ever spans a gap.

It consumes float blocks ``(M, n)`` with their device sample index, or TMAP
packets directly (:meth:`StreamingLocalizer.push_packet`), and reports for each
frame the compute time and the latency from the arrival of the frame's last
sample (``arrival`` host time) to the estimate.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

if TYPE_CHECKING:  # vinejax.srp (JAX) is imported when a localizer is built
    from vinejax.rescue.track import Tracker
    from vinejax.srp import LocalizerConfig


class StreamEstimate(NamedTuple):
    """One frame's result.

    Attributes:
        start_index: device sample index of the frame's first sample.
        time_s: ``start_index / fs``, seconds of device time.
        estimate: (D,) raw estimate (position in m, or unit direction); 0 if invalid.
        smoothed: (D,) tracked estimate: the position of the primary track
            (:meth:`~vinejax.rescue.track.Tracker.primary`: the highest recent detection
            rate) filtered up to this frame (a live stream can only filter; offline,
            ``Tracker.smoothed`` also uses later frames); ``estimate`` itself while no
            track is confirmed or without a tracker.
        power: SRP peak value (pair units, in [-P, P]).
        valid: False for silent / non-finite frames.
        outlier: a valid estimate that no confirmed track took while one exists (outside
            every gate).
        compute_s: seconds spent localizing (and tracking) this frame.
        latency_s: seconds from ``arrival`` of the frame's last sample to the estimate
            (NaN when no arrival time was given).
        map: (G,) SRP map, or None unless ``return_map``.
        track_id: id of the confirmed track this frame's estimate went to; -1 for none.
        tracks: the confirmed tracks after this frame (``vinejax.rescue.track.Track``).
        score: the frame's activity score (``vinejax.rescue.detect``), NaN without a
            detector.
        detected: the detector found a source in this frame (True without a detector;
            False for invalid frames). Only detected frames feed the tracker.
        lagged: with ``track_lag``: (D,) the primary track's fixed-lag smoothed position
            ``track_lag`` s back (``Tracker.lagged``: smoothed with the detections up to
            this frame), else None (also while the track is younger than the lag).
        lagged_time_s: the time (s) of ``lagged`` (NaN when None).
    """

    start_index: int
    time_s: float
    estimate: np.ndarray
    smoothed: np.ndarray
    power: float
    valid: bool
    outlier: bool
    compute_s: float
    latency_s: float
    map: np.ndarray | None
    track_id: int = -1
    tracks: tuple = ()
    score: float = float("nan")
    detected: bool = True
    lagged: np.ndarray | None = None
    lagged_time_s: float = float("nan")


class StreamingLocalizer:
    """Ring buffer + hop + jitted SRP-PHAT + optional tracking.

    Args:
        mics: (M, D) microphone positions, metres.
        fs: sample rate, Hz.
        grid: (G, D) candidates; default ``vinejax.grids.default_grid`` (3 m x 3 m at
            5 cm around the array centre = 3600 points in 2-D near field; 1-degree azimuths
            in far field).
        config: ``vinejax.srp.LocalizerConfig`` passed to ``vinejax.srp.make_localizer``
            (default: near field, fast method, ``band="auto"`` so the grid does not
            alias the map, like ``vinejax.localize``); any of its fields may also be
            given as a keyword (``field="far"``).
        frame_len: samples per frame N (paper: 2048).
        hop: samples between frame starts (default ``frame_len``).
        tracker: the Kalman tracker fed with every valid frame's estimate: True (default)
            builds ``vinejax.rescue.track.Tracker(field)`` with its documented defaults
            (``gate`` below becomes its ``max_distance``), and with a ``detector`` given
            here ``score_noise=detector.threshold``: a frame detected with a map peak
            score ``s`` below the threshold (by the level's rise) counts with the
            measurement sd scaled by ``threshold / s`` (``Tracker(score_noise=)``; over
            nine 60 s moving speech scenes, far field, live switches 9 -> 3,
            ``python benchmarks/bench_track_seeds.py``; near field not worse, 161 -> 151
            over nine, ``python benchmarks/bench_track_near.py``; frames
            detected with a score <= 0 only let the tracks coast); a ``Tracker`` is used
            as given (its ``field`` must match; ``tracker=Tracker(field)`` keeps every
            detection's default noise; ``Tracker("far", score_noise=detector.threshold,
            **vinejax.rescue.track.ADAPTIVE_FAR)`` is the named clean-frame / manoeuvre
            model, see there); False or None: no tracking (``smoothed`` is the raw
            estimate).
        smoothing: DEPRECATED (kept for ``vinejax live --smoothing``): a weight in [0, 1)
            of the previous estimate; > 0 replaces the Kalman tracker by the former
            exponential smoother (with ``gate`` / ``max_outliers`` below). The tracker
            gave lower errors on a moving source (see tests/test_stream.py).
        gate: tracked estimates jump at most this far (m, or radians in far field):
            the tracker's hard ``max_distance`` gate (with ``smoothing``: farther
            estimates are outliers, unless ``max_outliers`` follow in a row).
        max_outliers: with ``smoothing`` only: consecutive outliers after which the
            smoother re-initializes.
        return_map: keep each frame's SRP map (for the live view).
        detector: optional ``vinejax.rescue.detect.Detector`` calibrated for this array,
            grid and band (``calibrate_detector``): frames it does not detect (the rule
            of ``vinejax.rescue.detect.detect``, applied causally by its
            ``OnlineDetector``: the score's threshold, or the in-band level's rise above
            its running floor) do not feed the tracker (they only let the tracks coast),
            so silence and machinery noise do not start tracks. Default None: every
            valid frame feeds it, as before.
        track_lag: optional delay (s, >= 0) of a fixed-lag reading: each estimate also
            carries the primary track's position ``track_lag`` s back, smoothed with the
            frames since (``lagged``; ``vinejax.rescue.track.Tracker.lagged``): a display
            that late but closer to the source (bench_rescue's white-noise orbit: 0.58x
            the per-frame error at 0.1 s, the filter 0.70x). With ``tracker=True`` the
            tracker keeps ``track_lag + 1`` s of history; a given ``Tracker`` needs
            ``keep_history=True``. Default None: no lagged reading.
    """

    def __init__(
        self,
        mics: np.ndarray,
        fs: float,
        config: LocalizerConfig | None = None,
        *,
        grid: np.ndarray | None = None,
        frame_len: int = 2048,
        hop: int | None = None,
        tracker: Tracker | bool | None = True,
        smoothing: float = 0.0,
        gate: float | None = None,
        max_outliers: int = 3,
        return_map: bool = False,
        detector: Any = None,
        track_lag: float | None = None,
        **overrides: Any,
    ) -> None:
        from vinejax.grids import default_grid
        from vinejax.srp import localizer_config, make_localizer

        cfg = localizer_config(config, overrides)
        field = cfg.field

        mics = np.asarray(mics, dtype=np.float32)
        if mics.ndim != 2 or mics.shape[1] not in (2, 3) or mics.shape[0] < 2:
            raise ValueError(f"mics must be (M, 2) or (M, 3) with M >= 2, got shape {mics.shape}")
        hop = frame_len if hop is None else hop
        if not 1 <= hop <= frame_len:
            raise ValueError(f"hop must be in [1, frame_len={frame_len}], got {hop}")
        if not 0.0 <= smoothing < 1.0:
            raise ValueError(f"smoothing must be in [0, 1), got {smoothing}")
        if gate is not None and gate <= 0:
            raise ValueError(f"gate must be > 0 (m or rad) or None, got {gate}")
        if smoothing > 0 and tracker is not True and tracker not in (False, None):
            raise ValueError("give either tracker (Kalman) or smoothing (deprecated), not both")
        if smoothing > 0:
            import warnings

            warnings.warn(
                "StreamingLocalizer(smoothing=...) is deprecated: the Kalman tracker "
                "(tracker=True, the default) replaces the exponential smoother",
                DeprecationWarning,
                stacklevel=2,
            )
        self.mics = mics
        self.fs = float(fs)
        self.field = field
        self.grid = np.asarray(default_grid(mics, field) if grid is None else grid, np.float32)
        self.frame_len = int(frame_len)
        self.hop = int(hop)
        self.smoothing = float(smoothing)
        self.gate = gate
        self.max_outliers = int(max_outliers)
        if track_lag is not None:
            ok = isinstance(track_lag, (int, float)) and not isinstance(track_lag, bool)
            if not (ok and 0 <= track_lag < float("inf")):
                raise ValueError(f"track_lag must be a delay in seconds >= 0, got {track_lag!r}")
            if smoothing > 0 or tracker in (False, None):
                raise ValueError("track_lag needs the Kalman tracker (tracker=True or a Tracker)")
        self.track_lag = None if track_lag is None else float(track_lag)
        score_noise = None
        if detector is not None:
            from vinejax.rescue.detect import Detector

            if not isinstance(detector, Detector):
                raise ValueError(
                    "detector must be a vinejax.rescue.detect.Detector (calibrate_detector), "
                    f"got {type(detector).__name__}"
                )
            from vinejax.rescue.track import score_reference

            score_noise = score_reference(detector.threshold)
        self.tracker = (
            self._make_tracker(tracker, field, gate, self.track_lag, score_noise)
            if smoothing == 0
            else None
        )
        self.return_map = return_map
        self.detector = detector
        self._online = None  # the detector's rule frame by frame (built at first use)
        self.undetected = 0
        self.config = cfg
        self._loc = make_localizer(
            mics,
            self.grid,
            self.fs,
            cfg,
            frame_len=self.frame_len,
            return_map=return_map or detector is not None,  # the score is the map's
        )
        M = mics.shape[0]
        self.n_channels = M
        self._buf = np.zeros((M, self.frame_len + 8192), dtype=np.float32)
        self._count = 0  # valid samples in _buf
        self._buf_start: int | None = None  # device index of _buf[:, 0]
        self._next: int | None = None  # expected index of the next sample
        self._track: np.ndarray | None = None
        self._outliers = 0
        self.frames = 0
        self.invalid = 0
        self.breaks = 0
        self.outliers = 0

    @staticmethod
    def _make_tracker(
        tracker, field: str, gate: float | None, lag: float | None = None, score_noise=None
    ):
        from vinejax.rescue.track import Tracker

        if tracker is None or tracker is False:
            return None
        if tracker is True:
            kw = {"max_distance": gate, "score_noise": score_noise}
            if lag is not None:  # the lag's updates, bounded: a live stream runs for hours
                kw |= {"keep_history": True, "history_s": lag + 1.0}
            return Tracker(field, **kw)
        if not isinstance(tracker, Tracker):
            raise ValueError(
                f"tracker must be True, False/None or a vinejax.rescue.track.Tracker, "
                f"got {type(tracker).__name__}"
            )
        if gate is not None:
            raise ValueError("gate is for tracker=True; set max_distance on the given Tracker")
        if tracker.field != field:
            raise ValueError(
                f"tracker.field is {tracker.field!r} but the localizer's field is {field!r}"
            )
        if lag is not None and not tracker.keep_history:
            raise ValueError(
                "track_lag needs a Tracker(..., keep_history=True) (history_s bounds it)"
            )
        return tracker

    # -- public -------------------------------------------------------------
    def warmup(self) -> float:
        """Compile the jitted localizer (one dummy frame); returns seconds taken."""
        t = time.perf_counter()
        x = np.random.default_rng(0).standard_normal((self.n_channels, self.frame_len))
        est = self._loc(x.astype(np.float32))
        np.asarray(est.estimate)
        return time.perf_counter() - t

    def reset(self) -> None:
        """Empty the ring (the tracker keeps its state)."""
        if self._count:
            self.breaks += 1
        self._count, self._buf_start, self._next = 0, None, None

    def push(
        self,
        samples: np.ndarray,
        start_index: int | None = None,
        arrival: float | None = None,
    ) -> list[StreamEstimate]:
        """Add (M, n) float samples starting at device index ``start_index``.

        ``start_index`` None means "right after the previous block". ``arrival``
        is the host ``time.monotonic()`` at which the block's last sample arrived.
        Returns the estimates of every frame completed by this block.
        """
        x = np.asarray(samples, dtype=np.float32)
        if x.ndim != 2 or x.shape[0] != self.n_channels:
            raise ValueError(
                f"samples must be ({self.n_channels}, n) for the {self.n_channels} mics, "
                f"got shape {x.shape}"
            )
        if start_index is None:
            start_index = self._next if self._next is not None else 0
        if self._next is not None and start_index != self._next:
            self.reset()
        out: list[StreamEstimate] = []
        pos = 0
        n = x.shape[1]
        while pos < n:
            if self._buf_start is None:
                self._buf_start = start_index + pos
            room = self._buf.shape[1] - self._count
            take = min(room, n - pos)
            self._buf[:, self._count : self._count + take] = x[:, pos : pos + take]
            self._count += take
            pos += take
            while self._count >= self.frame_len:  # its last sample came with this block
                out.append(self._localize(self._buf[:, : self.frame_len], arrival))
                keep = self._count - self.hop
                self._buf[:, :keep] = self._buf[:, self.hop : self._count]
                self._count = keep
                self._buf_start += self.hop
        self._next = start_index + n
        return out

    def push_packet(self, pkt) -> list[StreamEstimate]:
        """Add one TMAP AUDIO packet (``vinejax.hw.protocol.Packet``); others are ignored."""
        if not pkt.is_audio:
            return []
        return self.push(pkt.samples().T, pkt.sample_index, pkt.host_time or None)

    # -- internals ------------------------------------------------------------
    def _localize(self, frame: np.ndarray, arrival: float | None) -> StreamEstimate:
        t0 = time.perf_counter()
        est = self._loc(frame)
        e = np.asarray(est.estimate, dtype=np.float64)
        valid = bool(est.valid)
        power = float(est.power)
        full = np.asarray(est.map) if est.map is not None else None
        m = full if self.return_map else None
        self.frames += 1
        start = int(self._buf_start or 0)
        outlier, track_id, tracks = False, -1, ()
        score, detected = float("nan"), valid
        if not valid:
            self.invalid += 1
            if self.detector is not None:  # an invalid frame holds its place in the floor
                self._online_detector().push(score, None, False)
        elif self.detector is not None:
            from vinejax.rescue.detect import activity_score

            p = self.n_channels * (self.n_channels - 1) // 2
            score = float(activity_score(full[None], p, self.detector.statistic)[0])
            detected = self._online_detector().push(score, frame, True)
            if not detected:
                self.undetected += 1
        if self.tracker is not None:  # an invalid / undetected frame only lets tracks coast
            smoothed, outlier, track_id, tracks = self._kalman(start / self.fs, e, detected, score)
            lagged, lagged_t = self._lagged()
        else:
            lagged, lagged_t = None, float("nan")
            if detected:
                outlier = self._update_track(e)
            smoothed = e.copy() if self._track is None else self._track.copy()
        compute = time.perf_counter() - t0  # localizing and tracking: the estimate is ready
        done = time.monotonic()
        return StreamEstimate(
            start_index=start,
            time_s=start / self.fs,
            estimate=e,
            smoothed=smoothed,
            power=power,
            valid=valid,
            outlier=outlier,
            compute_s=compute,
            latency_s=(done - arrival) if arrival else float("nan"),
            map=m,
            track_id=track_id,
            tracks=tracks,
            score=score,
            detected=bool(detected),
            lagged=lagged,
            lagged_time_s=lagged_t,
        )

    def _online_detector(self):
        """The :class:`vinejax.rescue.detect.OnlineDetector` of ``self.detector`` (rebuilt
        when the detector is replaced), on the band's bins of this localizer."""
        if self._online is None or self._online.detector is not self.detector:
            from vinejax.rescue.detect import OnlineDetector
            from vinejax.srp.core import band_bins, resolve_band

            c = self.config
            band = resolve_band(c.band, self.grid, self.mics, c.field, self.fs, c.c)
            bins = band_bins(self.frame_len, self.fs, band)
            self._online = OnlineDetector(self.detector, bins)
        return self._online

    def _lagged(self) -> tuple[np.ndarray | None, float]:
        """The primary track's fixed-lag state ``track_lag`` s back (None, NaN: none)."""
        primary = self.tracker.primary() if self.track_lag is not None else None
        if primary is None:
            return None, float("nan")
        path = self.tracker.lagged(primary.id, self.track_lag)
        if not path.times.size:
            return None, float("nan")
        return path.positions[0], float(path.times[0])

    def _kalman(self, t: float, e: np.ndarray, use: bool, score: float = float("nan")):
        tr = self.tracker
        if tr.t is not None and t < tr.t:  # the device index restarted: start afresh
            tr.reset()
        if use and tr.score_noise is not None and not score > 0:
            use = False  # no map peak at all: the score's noise limit (infinite sd) is no update
        tracks = tuple(tr.update(t, e[None] if use else None, None, [score] if use else None))
        track_id = int(tr.last_ids[0]) if use else -1
        outlier = use and track_id < 0 and bool(tracks)
        if outlier:
            self.outliers += 1
        primary = tr.primary()  # the highest recent detection rate
        smoothed = e.copy() if primary is None else primary.position
        return np.asarray(smoothed, dtype=np.float64), outlier, track_id, tracks

    def _distance(self, a: np.ndarray, b: np.ndarray) -> float:
        if self.field == "far":
            return float(np.arccos(np.clip(np.dot(a, b), -1.0, 1.0)))
        return float(np.linalg.norm(a - b))

    def _update_track(self, e: np.ndarray) -> bool:
        if self._track is None:
            self._track = e.copy()
            return False
        if self.gate is not None and self._distance(e, self._track) > self.gate:
            self._outliers += 1
            self.outliers += 1
            if self._outliers <= self.max_outliers:
                return True
            self._track = e.copy()  # the source moved: re-initialize
            self._outliers = 0
            return False
        self._outliers = 0
        a = self.smoothing
        t = a * self._track + (1.0 - a) * e
        if self.field == "far":
            t /= max(np.linalg.norm(t), 1e-12)
        self._track = t
        return False
