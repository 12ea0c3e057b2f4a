"""``vinejax live``: real-time localization from a Teensy or the emulator.

Reads TMAP packets (``--port`` or a Teensy found by USB id; ``--emulate`` runs
a built-in emulator), localizes every ``--hop`` samples with the streaming
localizer (``vinejax.stream``) and shows the SRP map with the estimate in a
live matplotlib window, or prints one line per frame with ``--text``. Without a
display, or when matplotlib's backend cannot open a window (``MPLBACKEND=Agg``,
an unreachable X server), it says so on stderr and falls back to text.

Each estimate feeds the Kalman tracker (``vinejax.rescue.track.Tracker``): the
``tracked`` reading is the primary track's filtered position, what a live stream can
know at that frame. ``--track-lag SECONDS`` adds the fixed-lag reading beside it:
the primary track's position SECONDS back, smoothed with the frames since
(``Tracker.lagged``; ``lagged 0.1 s az ... at t=...`` in text mode, a blue marker in
the window), closer to the source for that delay (on bench_rescue's 60 s white-noise
orbit 0.58x the per-frame error at 0.1 s against the filter's 0.70x:
``python benchmarks/bench_rescue.py --sections track``). With ``--integrate`` the
stream has the calibrated detector, and the tracker weighs frames detected with a weak
map peak down (``Tracker(score_noise=)``: see ``vinejax.stream``).

Every argument, the microphone array (``vinejax.arraycheck``) and the port are
checked before anything is simulated, compiled or opened.

Counters: frames localized, frames dropped (device samples that never made a
frame: packets lost on the link, device drops, queue overflows, and packets
discarded to catch up), packets lost, device drops, queue overflows, and the
latency from the arrival of a frame's last byte to its estimate. When the loop
falls behind the device (a slow window, a loaded machine), packets that waited
longer than ``--max-lag`` seconds are discarded rather than localized late, and
counted as dropped.

Stopping: ``--seconds``, closing the window, Ctrl-C (SIGINT) or SIGTERM all end
the loop cleanly and print the summary on stderr. Exit status: 0 after
``--seconds`` or a closed window, 130 after SIGINT, 143 after SIGTERM (the
shell's 128 + signal number), 2 for bad input. A second signal of the same kind
acts at once (SIGINT: ``vinejax live: interrupted``; SIGTERM: the default kill).
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from vinejax.commands.argtypes import (
    finite_float,
    float_range,
    nonnegative_float,
    positive_float,
    positive_int,
)
from vinejax.commands.emulate import add_emulator_arguments, add_geometry_arguments

_EPILOG = (
    "Exit status: 0 done (--seconds or window closed), 2 bad input, 130 after Ctrl-C"
    " (SIGINT), 143 after SIGTERM; the summary is printed in every case. Anything else,"
    " or a Python traceback, is a bug to report."
)


def _smoothing(text: str) -> float:
    """argparse type: a number in [0, 1)."""
    value = finite_float(text)
    if not 0.0 <= value < 1.0:
        raise argparse.ArgumentTypeError(
            "must be a number in [0, 1) (0: no smoothing; 1 would never update the"
            f" estimate), got {text}"
        )
    return value


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.epilog = _EPILOG
    src = p.add_mutually_exclusive_group()
    src.add_argument(
        "--port",
        default=None,
        help="device path, pty path or socket:// URL (default: the first Teensy found by USB id)",
    )
    src.add_argument(
        "--emulate",
        action="store_true",
        help="stream from a built-in device emulator instead of a device (default: off)",
    )
    add_geometry_arguments(p)
    p.add_argument(
        "--field",
        choices=["near", "far"],
        default="near",
        help="near: locate the source's position on a 3 m x 3 m grid at 5 cm (2-D arrays; a 3 m"
        " cube at 10 cm in 3-D) centred on the array; far: its direction (1-degree azimuths;"
        " 2000 directions in 3-D) (default: near)",
    )
    p.add_argument(
        "--method",
        choices=["fast", "cell", "cell-mean"],
        default="fast",
        help="fast: GCC lag-window lookup; cell: each pair's GCC maximised over the lags of"
        " the candidate's grid cell, full band (modified SRP-PHAT); cell-mean: averaged over"
        " them (default: fast)",
    )
    p.add_argument(
        "--fs",
        type=positive_float,
        default=44100.0,
        help="sample rate the localizer is built for, Hz; must match the device's (default: 44100)",
    )
    p.add_argument(
        "--frame",
        type=positive_int,
        default=2048,
        help="samples per frame, at least twice the array's largest delay (default: 2048)",
    )
    p.add_argument(
        "--hop",
        type=positive_int,
        default=None,
        help="samples between frame starts, in [1, --frame] (default: --frame)",
    )
    p.add_argument(
        "--smoothing",
        type=_smoothing,
        default=0.0,
        help="tracker: weight of the previous estimate, in [0, 1) (default: 0, no smoothing)",
    )
    p.add_argument(
        "--gate",
        type=positive_float,
        default=None,
        help="tracker: largest jump of the tracked estimate, m (near field) or rad (far field);"
        " farther estimates are outliers (default: no gate)",
    )
    p.add_argument(
        "--track-lag",
        type=nonnegative_float,
        default=None,
        metavar="SECONDS",
        help="also show the primary track's fixed-lag reading: its position SECONDS back,"
        " smoothed with the frames since (closer to the source than the live filter, that"
        " late: e.g. 0.1); needs the Kalman tracker, so not with --smoothing (default: off,"
        " the live filter only)",
    )
    p.add_argument(
        "--integrate",
        type=positive_float,
        default=None,
        metavar="SECONDS",
        help="also show the SRP map accumulated over the detected frames of the last SECONDS"
        " and its peak (the window view draws it instead of each frame's map) (default: off)",
    )
    p.add_argument(
        "--false-alarm",
        type=float_range(0.0, 0.5, lo_open=True),
        default=None,
        metavar="P",
        help="with --integrate: per-frame false-alarm rate of the detector that picks the"
        " frames accumulated, calibrated on simulated noise for the array (cached) (default"
        " 0.01)",
    )
    p.add_argument(
        "--text",
        action="store_true",
        help="print one line per frame instead of the live window (default: the window when a"
        " display and an interactive matplotlib backend exist, else text with a note)",
    )
    p.add_argument(
        "--seconds",
        type=positive_float,
        default=None,
        help="stop after S seconds of streaming (default: until Ctrl-C or SIGTERM)",
    )
    p.add_argument(
        "--every",
        type=positive_int,
        default=1,
        help="text mode: print every k-th frame (default: 1, every frame)",
    )
    p.add_argument(
        "--max-lag",
        type=positive_float,
        default=2.0,
        metavar="S",
        help="when the loop falls behind, discard packets that waited longer than S seconds to"
        " catch up; they count as dropped (default: 2)",
    )
    first = len(p._actions)
    add_emulator_arguments(p)
    # the emulator's options do nothing with --port: remember them to refuse them there
    p.set_defaults(
        _emulator_options={a.dest: (a.option_strings[0], a.default) for a in p._actions[first:]}
    )


@dataclass
class LiveStats:
    """Counters of a live session.

    ``discarded_packets`` / ``discarded_samples``: audio packets the loop skipped to catch
    up with the device (they waited longer than ``max_lag``); their samples count in
    ``expected_frames``, so the frames they would have made count as dropped.
    ``max_lag_s``: the longest a packet waited between its arrival and its processing.
    """

    frames: int = 0
    invalid: int = 0
    first_index: int | None = None
    last_end: int = 0
    latencies: list[float] = field(default_factory=list)
    computes: list[float] = field(default_factory=list)
    discarded_packets: int = 0
    discarded_samples: int = 0
    max_lag_s: float = 0.0

    def expected_frames(self, frame: int, hop: int) -> int:
        """Frames the device samples seen so far would give without any loss."""
        if self.first_index is None:
            return 0
        span = self.last_end - self.first_index
        return 0 if span < frame else (span - frame) // hop + 1

    def dropped_frames(self, frame: int, hop: int) -> int:
        """Frames lost to link losses, device drops, overflows and catch-up discards."""
        return max(0, self.expected_frames(frame, hop) - self.frames)

    def summary(self, frame: int, hop: int) -> dict:
        lat = np.asarray([x for x in self.latencies if np.isfinite(x)]) * 1e3
        comp = np.asarray(self.computes) * 1e3

        def q(a, p):
            return float(np.percentile(a, p)) if a.size else float("nan")

        return {
            "frames": self.frames,
            "invalid": self.invalid,
            "expected_frames": self.expected_frames(frame, hop),
            "dropped_frames": self.dropped_frames(frame, hop),
            "discarded_packets": self.discarded_packets,
            "discarded_samples": self.discarded_samples,
            "max_lag_s": self.max_lag_s,
            "latency_ms_p50": q(lat, 50),
            "latency_ms_p90": q(lat, 90),
            "latency_ms_p99": q(lat, 99),
            "latency_ms_max": float(lat.max()) if lat.size else float("nan"),
            "compute_ms_p50": q(comp, 50),
            "compute_ms_max": float(comp.max()) if comp.size else float("nan"),
        }


def live_loop(
    reader,
    stream,
    *,
    seconds=None,
    on_estimate=None,
    stop=None,
    max_lag=None,
    on_discard=None,
    stats: LiveStats | None = None,
) -> LiveStats:
    """Feed packets from a started reader to a StreamingLocalizer until ``seconds``.

    Args:
      reader: a started ``SerialReader`` (anything with ``get(timeout)``).
      stream: a ``StreamingLocalizer`` (``n_channels``, ``fs``, ``push_packet``).
      seconds: stop after this long (None: until ``stop()``).
      on_estimate: ``on_estimate(est, stats)`` is called for every frame.
      stop: ``stop() -> bool`` is polled between packets; True ends the loop.
      max_lag: once a packet arrived more than this many seconds ago, packets are
        discarded (counted in ``stats``) instead of localized late, until one is less than
        ``max_lag / 4`` old or the reader has nothing queued; None keeps every packet.
      on_discard: ``on_discard(lag_s, stats)`` is called for every discarded packet.
      stats: counters to fill (a new :class:`LiveStats` if None), so a caller keeps
        them when the loop ends with an exception.

    Returns:
      The counters.

    Raises:
      ValueError: the device's channel count or sample rate does not match the stream.
    """
    from vinejax.hw.protocol import Packet

    stats = LiveStats() if stats is None else stats
    fs = getattr(stream, "fs", None)
    t_end = None if seconds is None else time.monotonic() + seconds
    catching_up = False
    while (t_end is None or time.monotonic() < t_end) and not (stop and stop()):
        item = reader.get(timeout=0.05)
        if item is None:
            catching_up = False  # nothing queued: the loop is level with the device
        if not isinstance(item, Packet) or not item.is_audio:
            continue
        if item.n_channels != stream.n_channels:
            raise ValueError(
                f"the stream has {item.n_channels} channels but the geometry "
                f"{stream.n_channels} microphones; pass a matching --mics/--preset"
            )
        if fs and item.sample_rate and abs(item.sample_rate - fs) > 0.5:
            raise ValueError(
                f"the device streams at {item.sample_rate} Hz but the localizer was built for"
                f" {fs:g} Hz; pass --fs {item.sample_rate}"
            )
        if stats.first_index is None or item.sample_index < stats.last_end - item.n_samples:
            stats.first_index = item.sample_index  # (re)start, e.g. a device reboot
        stats.last_end = item.end_index
        if item.host_time:
            lag = time.monotonic() - item.host_time
            stats.max_lag_s = max(stats.max_lag_s, lag)
            if max_lag is not None and (lag > max_lag or catching_up and lag > max_lag / 4):
                catching_up = True
                stats.discarded_packets += 1
                stats.discarded_samples += item.n_samples
                if on_discard is not None:
                    on_discard(lag, stats)
                continue  # the stream sees the jump in sample index and starts afresh
            catching_up = False
        for est in stream.push_packet(item):
            stats.frames += 1
            stats.invalid += not est.valid
            stats.latencies.append(est.latency_s)
            stats.computes.append(est.compute_s)
            if on_estimate is not None:
                on_estimate(est, stats)
    return stats


class Accumulator:
    """The SRP maps of the detected frames of the last ``seconds``, summed.

    The map is linear in the frames' pair GCCs, so the sum of the frames' maps is the map
    of their accumulated evidence (as :func:`vinejax.rescue.integrate` accumulates a
    window). A frame counts when valid and detected: by the stream's own detector when
    :meth:`push` is given its verdict (``vinejax live --integrate`` hands the detector to
    the :class:`vinejax.stream.StreamingLocalizer`, which applies the whole rule, level
    rise included), else when its activity score
    (:func:`vinejax.rescue.engine.activity_score` of its map) is above the detector's
    threshold; it leaves ``seconds`` after its start.

    Args:
      grid: ``(G, D)`` candidates; num_pairs: microphone pairs of the maps.
      detector: a :class:`vinejax.rescue.detect.Detector` calibrated for this geometry.
      seconds: the window (s).
      refine: ``refine(maps (1, G)) -> (estimates (1, D), ...)``, the sub-grid refined
        peak (:meth:`vinejax.rescue.engine.EvidenceEngine.peaks`); None: the grid point.
    """

    def __init__(self, grid, num_pairs: int, detector, seconds: float, refine=None) -> None:
        from collections import deque

        self.refine = refine
        self.grid = np.asarray(grid)
        self.num_pairs = int(num_pairs)
        self.detector = detector
        self.seconds = float(seconds)
        self.frames: deque = deque()
        self.total = np.zeros(self.grid.shape[0], np.float64)

    def push(
        self, t: float, map_, valid: bool, detected: bool | None = None, score=None
    ) -> tuple[bool, float]:
        """Add one frame (start time ``t`` s, map ``(G,)``); ``(detected, score)``.

        ``detected`` / ``score``: the stream's verdict on this frame (its detector's full
        rule); None: the score's threshold on the map here."""
        from vinejax.rescue.engine import activity_score

        while self.frames and self.frames[0][0] <= t - self.seconds:
            self.total -= self.frames.popleft()[1]
        if not valid or map_ is None:
            return False, float("nan")
        m = np.asarray(map_, np.float64)
        if detected is None:
            score = float(activity_score(m, self.num_pairs, self.detector.statistic))
            detected = bool(np.isfinite(score) and score > self.detector.threshold)
        else:
            detected, score = bool(detected), float(score)
        if detected:
            self.frames.append((t, m))
            self.total += m
        if not self.frames:
            self.total[:] = 0.0  # no drift from the subtractions
        return detected, score

    @property
    def n(self) -> int:
        """Frames in the accumulated map."""
        return len(self.frames)

    @property
    def estimate(self) -> np.ndarray | None:
        """The accumulated map's peak (sub-grid refined with ``refine``), None while empty."""
        if not self.frames:
            return None
        if self.refine is not None:
            return np.asarray(self.refine(self.total[None].astype(np.float32))[0][0])
        return self.grid[int(np.argmax(self.total))]


def _fmt_tracks(tracks, field) -> str:
    """``#id position speed`` of each confirmed track."""
    if not tracks:
        return "no track"
    parts = []
    for tr in tracks:
        v = float(np.linalg.norm(tr.velocity))
        unit = "m/s" if field == "near" else "deg/s"
        speed = v if field == "near" else float(np.degrees(v))
        parts.append(f"#{tr.id} {_fmt_est(tr.position, field)} {speed:.2f} {unit}")
    return "tracks " + "; ".join(parts)


def _fmt_lagged(est, lag: float, field) -> str:
    """``lagged LAG s ESTIMATE at t=T s``: the primary track's fixed-lag reading."""
    if est.lagged is None:
        return f"lagged {lag:g} s: none (no track, or younger than {lag:g} s)"
    return f"lagged {lag:g} s {_fmt_est(est.lagged, field)} at t={est.lagged_time_s:9.3f} s"


def _fmt_est(e, field):
    if field == "far":
        return f"az {np.degrees(np.arctan2(e[1], e[0])) % 360:6.1f} deg"
    return "(" + ", ".join(f"{v:+.3f}" for v in e) + ") m"


def _has_display() -> bool:
    if sys.platform.startswith("linux"):
        return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    return True


def _non_interactive_backends() -> set[str]:
    try:  # matplotlib >= 3.9
        from matplotlib.backends import BackendFilter, backend_registry

        return set(backend_registry.list_builtin(BackendFilter.NON_INTERACTIVE))
    except ImportError:  # pragma: no cover - matplotlib 3.8
        from matplotlib import rcsetup

        return {b.lower() for b in rcsetup.non_interactive_bk}


def window_problem() -> str | None:
    """Why no live window can be shown (None if one can be tried)."""
    if not _has_display():
        return "no display (DISPLAY and WAYLAND_DISPLAY are unset)"
    try:
        import matplotlib

        backend = matplotlib.get_backend()
    except Exception as exc:  # ImportError, or a backend named in MPLBACKEND that fails
        return f"matplotlib cannot select a backend ({type(exc).__name__}: {exc})"
    if backend.lower() in _non_interactive_backends():
        return (
            f"matplotlib's backend {backend!r} cannot open a window (chosen by MPLBACKEND or"
            " matplotlibrc, or no GUI toolkit works here); set an interactive one, e.g."
            " MPLBACKEND=TkAgg, for the live view"
        )
    return None


class NoWindow(Exception):
    """The view could not open a window (the message says why)."""


class View:
    """A live matplotlib view: SRP map, microphones, raw and tracked estimates."""

    def __init__(self, mics, grid, field):
        import matplotlib.pyplot as plt

        self.plt = plt
        self.field = field
        plt.ion()
        self.fig, self.ax = plt.subplots(figsize=(6.5, 6))
        if getattr(self.fig.canvas, "required_interactive_framework", None) is None:
            plt.close(self.fig)
            shown = os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY") or "?"
            raise NoWindow(
                f"matplotlib fell back to its {plt.get_backend()!r} backend, which cannot open a"
                f" window (is the display {shown} reachable, is a GUI toolkit such as Tk"
                " installed?)"
            )
        if field == "near":
            self.sc = self.ax.scatter(
                grid[:, 0], grid[:, 1], c=np.zeros(len(grid)), marker="s", s=12, cmap="magma"
            )
            self.ax.set_aspect("equal")
            self.ax.set_xlabel("x (m)")
            self.ax.set_ylabel("y (m)")
            (self.pt,) = self.ax.plot([], [], "c+", ms=16, mew=2, label="estimate")
            (self.tr,) = self.ax.plot([], [], "go", mfc="none", ms=14, label="tracked")
            (self.tk,) = self.ax.plot([], [], "g^", ms=9, label="tracks")
            (self.ac,) = self.ax.plot([], [], "wx", ms=14, mew=2.5, label="accumulated")
            (self.lg,) = self.ax.plot([], [], "bD", mfc="none", ms=11, label="lagged")
        else:
            self.az = np.arctan2(grid[:, 1], grid[:, 0])
            order = np.argsort(self.az)
            self.order = order
            (self.line,) = self.ax.plot(np.degrees(self.az[order]), np.zeros(len(grid)), "k-")
            self.vl = self.ax.axvline(0, color="c")
            self.va = self.ax.axvline(0, color="k", ls="--", visible=False)
            self.lg = self.ax.axvline(0, color="b", ls=":", visible=False)  # --track-lag
            (self.tk,) = self.ax.plot([], [], "g^", ms=9, label="tracks")
            self.ax.set_xlabel("azimuth (deg)")
            self.ax.set_ylabel("SRP")
        if field == "near":
            self.ax.plot(mics[:, 0], mics[:, 1], "ws", mec="k", label="mics")
            self.ax.legend(loc="upper right", fontsize=8)
        self.ax.set_title("compiling the localizer ...", fontsize=8)
        self.plt.pause(0.001)
        self.last = 0.0

    @property
    def closed(self) -> bool:
        """The user closed the window."""
        return not self.plt.fignum_exists(self.fig.number)

    def close(self) -> None:
        self.plt.close(self.fig)

    def update(self, est, text, acc: Accumulator | None = None):
        """Draw a frame: its map (the accumulated one with ``acc`` once it holds a
        frame), its estimate, the tracked estimate, every confirmed track and the
        primary track's fixed-lag reading (``est.lagged``, ``--track-lag``) when there
        is one."""
        now = time.monotonic()
        if now - self.last < 0.1:  # ~10 fps; every frame is still localized
            return
        self.last = now
        m = est.map
        peak = None
        if acc is not None and acc.n:
            m, peak = acc.total, acc.estimate
        tracks = [np.asarray(tr.position) for tr in getattr(est, "tracks", ())]
        if self.field == "near":
            if m is not None:
                self.sc.set_array(m)
                self.sc.set_clim(float(m.min()), float(m.max()))
            self.pt.set_data([est.estimate[0]], [est.estimate[1]])
            self.tr.set_data([est.smoothed[0]], [est.smoothed[1]])
            self.tk.set_data([p[0] for p in tracks], [p[1] for p in tracks])
            self.ac.set_data(*(([peak[0]], [peak[1]]) if peak is not None else ([], [])))
            lag = est.lagged
            self.lg.set_data(*(([lag[0]], [lag[1]]) if lag is not None else ([], [])))
        else:
            top = 0.0
            if m is not None:
                self.line.set_ydata(m[self.order])
                self.ax.set_ylim(float(m.min()), float(m.max()) + 1e-6)
                top = float(m.max())
            self.vl.set_xdata([np.degrees(np.arctan2(est.estimate[1], est.estimate[0]))] * 2)
            self.tk.set_data(
                [np.degrees(np.arctan2(p[1], p[0])) for p in tracks], [top] * len(tracks)
            )
            self.va.set_visible(peak is not None)
            if peak is not None:
                self.va.set_xdata([np.degrees(np.arctan2(peak[1], peak[0]))] * 2)
            self.lg.set_visible(est.lagged is not None)
            if est.lagged is not None:
                self.lg.set_xdata([np.degrees(np.arctan2(est.lagged[1], est.lagged[0]))] * 2)
        self.ax.set_title(text, fontsize=8)
        self.fig.canvas.draw_idle()
        self.plt.pause(0.001)


def _check_port(port: str | None) -> None:
    """Fail before any work if the device is plainly not there."""
    from vinejax.cli import CommandError
    from vinejax.hw.serial_reader import PortNotFoundError, find_teensy_port

    if port is None:
        try:
            find_teensy_port()
        except PortNotFoundError as exc:
            raise CommandError(f"{exc}; or use --emulate") from None
    elif "://" not in port:
        if not os.path.exists(port):
            raise CommandError(
                f"--port {port}: no such device or pty; plug the device in, or give the path"
                " or socket:// URL that `vinejax emulate` prints (or use --emulate)"
            )
        if not os.access(port, os.R_OK | os.W_OK):
            raise CommandError(
                f"--port {port}: permission denied; add yourself to the group that owns it"
                " (e.g. dialout) or install the udev rule of hw/README.md"
            )


class Signals:
    """SIGINT / SIGTERM end the loop (first one) instead of killing it mid-frame."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.received: int | None = None
        self._old: dict[int, object] = {}

    def _handle(self, signum, _frame) -> None:
        if self.received is None:
            self.received = signum
        # a second signal acts at once: SIGINT raises KeyboardInterrupt, SIGTERM kills
        default = signal.default_int_handler if signum == signal.SIGINT else signal.SIG_DFL
        signal.signal(signum, default)

    def __enter__(self) -> Signals:
        if threading.current_thread() is threading.main_thread():
            for s in self.SIGNALS:
                self._old[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        for s, old in self._old.items():
            signal.signal(s, old)

    def __call__(self) -> bool:
        return self.received is not None


def run(args: argparse.Namespace) -> int:
    # SIGINT/SIGTERM end the session cleanly from here on (checked between the start-up
    # stages and between packets); the summary is printed whenever one arrives
    with Signals() as signals:
        session = _prepare(args)
        try:
            return session.run(signals)
        finally:
            session.close()


def _prepare(args: argparse.Namespace) -> _Session:
    """Check every argument, the array and the port before any work."""
    from vinejax.arraycheck import check_frame, check_mics
    from vinejax.cli import CommandError
    from vinejax.commands.emulate import mics_from_args

    # -- every argument before any work ------------------------------------------------
    frame = args.frame
    hop = frame if args.hop is None else args.hop
    if hop > frame:
        raise CommandError(
            f"--hop must be in [1, --frame={frame}] (a hop longer than the frame leaves"
            f" samples out), got {hop}"
        )
    if args.track_lag is not None and args.smoothing > 0:
        raise CommandError(
            f"--track-lag {args.track_lag:g} reads the Kalman tracker, which --smoothing"
            f" {args.smoothing:g} (the deprecated exponential smoother) replaces: drop"
            " --smoothing, or drop --track-lag"
        )
    if args.false_alarm is not None and args.integrate is None:
        raise CommandError(
            f"--false-alarm {args.false_alarm:g} sets the detector of --integrate: give"
            " --integrate SECONDS too, or drop --false-alarm"
        )
    if args.integrate is not None and args.integrate * args.fs < frame:
        frame_s = frame / args.fs
        raise CommandError(
            f"--integrate {args.integrate:g} s is shorter than one --frame ({frame} samples,"
            f" {frame_s:.3g} s at {args.fs:g} Hz): give --integrate"
            f" {math.ceil(frame_s * 1000) / 1000:g} or more (e.g. 2)"
        )
    mics = mics_from_args(args)
    name = f"--mics {args.mics}" if args.mics else f"--preset {args.preset or 'circle'}"
    try:
        mics = check_mics(mics, name=name)
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    try:
        check_frame(mics, frame, args.fs, flag="--frame")
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    if not args.emulate:
        given = [
            flag
            for dest, (flag, default) in getattr(args, "_emulator_options", {}).items()
            if getattr(args, dest, default) != default
        ]
        if given:
            raise CommandError(
                f"{', '.join(given)} only appl{'ies' if len(given) == 1 else 'y'} to the"
                f" emulator: add --emulate, or drop {'it' if len(given) == 1 else 'them'} to"
                " read a device"
            )
        _check_port(args.port)
    note = None if args.text else window_problem()
    if note is not None:
        print(f"vinejax live: note: {note}: printing text (--text silences this)", file=sys.stderr)
    return _Session(args, mics, name, hop, want_window=note is None and not args.text)


class _Session:
    """One live session: grid, window, emulator, localizer, reader, loop, summary."""

    def __init__(self, args, mics, name, hop, *, want_window):
        self.args = args
        self.mics = mics
        self.name = name
        self.hop = hop
        self.want_window = want_window
        self.view = None
        self.emu = None
        self.reader = None
        self.stats = LiveStats()

    def stop_device(self) -> None:
        """Stop the reader and the emulator (idempotent)."""
        if self.reader is not None:
            self.reader.stop()
        if self.emu is not None:
            self.emu.stop()
            self.emu = None

    def close(self) -> None:
        self.stop_device()
        if self.view is not None:
            self.view.close()
            self.view = None

    def run(self, signals: Signals) -> int:
        from vinejax.arraycheck import check_array
        from vinejax.cli import CommandError
        from vinejax.grids import default_grid
        from vinejax.hw.serial_reader import PortNotFoundError, SerialReader
        from vinejax.stream import StreamingLocalizer

        args, mics = self.args, self.mics
        if signals():
            return self.finish(signals)
        try:
            grid = np.asarray(default_grid(mics, args.field), dtype=np.float32)
            # the same key as make_localizer's own check, so each warning is given once
            check_array(mics.astype(np.float32), grid, args.field, name=self.name)
        except ValueError as exc:
            raise CommandError(str(exc)) from None
        if self.want_window:
            self.view = self._open_window(grid)
        if signals():
            return self.finish(signals)
        src = None
        if args.emulate:
            from vinejax.commands.emulate import build_emulator

            _say(f"simulating the emulator's {args.loop_seconds:g} s source loop ...")
            try:
                self.emu, _, src = build_emulator(args)
            except ValueError as exc:
                raise CommandError(f"emulator: {exc}") from None
            if signals():
                return self.finish(signals)
        acc = None
        if args.integrate is not None:
            acc = self._accumulator(grid)
            if signals():
                return self.finish(signals)
        try:
            stream = StreamingLocalizer(
                mics,
                args.fs,
                grid=grid,
                field=args.field,
                method=getattr(args, "method", "fast"),
                frame_len=args.frame,
                hop=self.hop,
                smoothing=args.smoothing,
                gate=args.gate,
                return_map=self.view is not None or acc is not None,
                detector=None if acc is None else acc.detector,  # its whole rule, per frame
                track_lag=args.track_lag,
            )
        except ValueError as exc:
            raise CommandError(str(exc)) from None
        _say(
            f"compiling the localizer ({grid.shape[0]} grid points, {mics.shape[0]} mics,"
            f" {args.frame}-sample frames) ..."
        )
        _say(f"compiled in {stream.warmup():.1f} s")
        if signals():
            return self.finish(signals)

        port = args.port
        if self.emu is not None:
            port = self.emu.start()
            _say(f"emulator on {port}, source {src.round(3).tolist()}")
        try:
            self.reader = reader = SerialReader(port).start()
        except PortNotFoundError as exc:
            raise CommandError(str(exc)) from None
        except Exception as exc:  # serial.SerialException, OSError
            raise CommandError(f"cannot open {port or 'the Teensy'}: {exc}") from None
        view, frame, hop = self.view, args.frame, self.hop

        def status(stats):
            st = reader.parser.stats
            lat = [x for x in stats.latencies[-50:] if np.isfinite(x)]
            med = 1e3 * np.median(lat) if lat else 0.0
            return (
                f"frames {stats.frames} dropped {stats.dropped_frames(frame, hop)}"
                f" | pkts lost {st.packets_lost} dev drops {st.device_drops} crc {st.bad_crc}"
                f" ovf {reader.stats.queue_overflows} | latency {med:.1f} ms"
            )

        def on_estimate(est, stats):
            line = (
                f"t={est.time_s:9.3f} s  {_fmt_est(est.estimate, args.field)}  "
                f"tracked {_fmt_est(est.smoothed, args.field)}  P={est.power:5.2f}"
                + ("" if est.valid else "  (invalid)")
            )
            if stream.track_lag is not None:
                line += "  " + _fmt_lagged(est, stream.track_lag, args.field)
            tracks = getattr(est, "tracks", ())
            line += f"  | {_fmt_tracks(tracks, args.field)}"
            if acc is not None:
                detected, _ = acc.push(est.time_s, est.map, est.valid, est.detected, est.score)
                peak = acc.estimate
                line += f"  | {'detected' if detected else 'not detected'}, accumulated" + (
                    f" {_fmt_est(peak, args.field)} over {acc.n} frames"
                    if peak is not None
                    else f": no detected frame in {args.integrate:g} s"
                )
            if view is not None:
                view.update(est, line + "\n" + status(stats), acc)
            elif stats.frames % args.every == 0:
                print(line + "  | " + status(stats), flush=True)

        def on_discard(lag, stats):
            if stats.discarded_packets == 1:
                _say(
                    f"warning: {lag:.2f} s behind the device: discarding packets that waited"
                    f" more than --max-lag {args.max_lag:g} s to catch up (counted as dropped)"
                )

        _say(
            f"localizing {args.fs / hop:.1f} frames/s from {port or reader.port_name}"
            + (" in the window" if view is not None else "")
            + "; Ctrl-C or SIGTERM stops and prints the summary"
        )
        try:
            live_loop(
                reader,
                stream,
                seconds=args.seconds,
                on_estimate=on_estimate,
                stop=lambda: signals() or (view is not None and view.closed),
                max_lag=args.max_lag,
                on_discard=on_discard,
                stats=self.stats,
            )
        except ValueError as exc:
            raise CommandError(str(exc)) from None
        except KeyboardInterrupt:  # a second Ctrl-C
            return self.finish(signals, interrupted=True)
        return self.finish(signals)

    def _accumulator(self, grid) -> Accumulator:
        """The ``--integrate`` accumulator with its detector (calibrated once per array)."""
        from vinejax.cli import CommandError
        from vinejax.commands.localize_rescue import (
            CALIBRATION_SECONDS,
            DEFAULT_FALSE_ALARM,
            cached_detector,
            calibrate,
        )
        from vinejax.rescue.engine import make_engine

        args = self.args
        p_fa = DEFAULT_FALSE_ALARM if args.false_alarm is None else args.false_alarm
        try:
            engine = make_engine(self.mics, grid, args.fs, field=args.field, frame=args.frame)
            det = cached_detector(engine, p_fa)
            if det is None:
                _say(
                    f"calibrating the detector for {p_fa:g} false alarms per frame on"
                    f" {CALIBRATION_SECONDS:g} s of simulated noise (once for this array:"
                    " cached) ..."
                )
                det = calibrate(engine, p_fa)
        except ValueError as exc:
            raise CommandError(str(exc)) from None
        engine.peaks(np.zeros((1, grid.shape[0]), np.float32))  # compiled before streaming
        return Accumulator(grid, engine.num_pairs, det, args.integrate, refine=engine.peaks)

    def _open_window(self, grid):
        note = None
        try:
            return View(self.mics, grid, self.args.field)
        except NoWindow as exc:
            note = str(exc)
        except Exception as exc:  # a GUI toolkit that cannot reach the display (TclError, ...)
            note = f"cannot open a window ({type(exc).__name__}: {exc})"
        _say(f"note: {note}: printing text (--text silences this)")
        return None

    def finish(self, signals: Signals, *, interrupted: bool = False) -> int:
        """Stop the device side, print the summary; the exit status."""
        self.stop_device()
        code, why = 0, ""
        if signals.received is not None:
            code = 128 + int(signals.received)
            why = f"stopped by {signal.Signals(signals.received).name}: "
            if self.reader is None:
                why += "before streaming started: "
        elif interrupted:
            code, why = 130, "interrupted: "
        s = self.stats.summary(self.args.frame, self.hop)
        catch_up = (
            f" ({s['discarded_packets']} packets discarded to catch up, up to"
            f" {s['max_lag_s']:.2f} s behind)"
            if s["discarded_packets"]
            else ""
        )
        timing = (
            f"; latency p50 {s['latency_ms_p50']:.2f} ms, p99 {s['latency_ms_p99']:.2f} ms,"
            f" max {s['latency_ms_max']:.2f} ms; compute p50 {s['compute_ms_p50']:.2f} ms"
            if s["frames"]
            else ""
        )
        _say(
            f"{why}{s['frames']} frames ({s['invalid']} invalid), {s['dropped_frames']}"
            f" dropped{catch_up}{timing}"
        )
        return code


def _say(text: str) -> None:
    print(f"vinejax live: {text}", file=sys.stderr, flush=True)
