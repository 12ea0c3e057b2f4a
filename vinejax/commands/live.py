"""``vinejax live``: real-time localization from a Teensy or the emulator.

Reads TMAP packets (``--port`` or a Teensy found by USB id; ``--emulate`` runs
a built-in emulator), localizes every ``--hop`` samples with the streaming
localizer (``vinejax.stream``) and shows the SRP map with the estimate in a
live matplotlib window, or prints one line per frame with ``--text`` (also
the fallback without a display). Counters: frames localized, frames dropped
(device samples that never made a frame because of losses), packets lost,
device drops, queue overflows, and the latency from the arrival of a frame's
last byte to its estimate.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from vinejax.commands.emulate import add_emulator_arguments, add_geometry_arguments


def add_arguments(p: argparse.ArgumentParser) -> None:
    src = p.add_mutually_exclusive_group()
    src.add_argument("--port", default=None, help="device path, pty path or socket:// URL")
    src.add_argument("--emulate", action="store_true", help="use a built-in device emulator")
    add_geometry_arguments(p)
    p.add_argument("--field", choices=["near", "far"], default="near")
    p.add_argument("--frame", type=int, default=2048, help="samples per frame (2048)")
    p.add_argument("--hop", type=int, default=None, help="samples between frames (frame)")
    p.add_argument("--smoothing", type=float, default=0.0, help="tracker smoothing in [0, 1)")
    p.add_argument("--gate", type=float, default=None, help="tracker gate (m or rad)")
    p.add_argument("--text", action="store_true", help="text output (no window)")
    p.add_argument("--seconds", type=float, default=None, help="stop after S seconds")
    p.add_argument("--every", type=int, default=1, help="text mode: print every k-th frame")
    add_emulator_arguments(p)


@dataclass
class LiveStats:
    """Counters of a live session."""

    frames: int = 0
    invalid: int = 0
    first_index: int | None = None
    last_end: int = 0
    latencies: list[float] = field(default_factory=list)
    computes: list[float] = field(default_factory=list)

    def expected_frames(self, frame: int, hop: int) -> int:
        """Frames the device samples seen so far would give without any loss."""
        if self.first_index is None:
            return 0
        span = self.last_end - self.first_index
        return 0 if span < frame else (span - frame) // hop + 1

    def summary(self, frame: int, hop: int) -> dict:
        lat = np.asarray([x for x in self.latencies if np.isfinite(x)]) * 1e3
        comp = np.asarray(self.computes) * 1e3

        def q(a, p):
            return float(np.percentile(a, p)) if a.size else float("nan")

        return {
            "frames": self.frames,
            "invalid": self.invalid,
            "expected_frames": self.expected_frames(frame, hop),
            "dropped_frames": max(0, self.expected_frames(frame, hop) - self.frames),
            "latency_ms_p50": q(lat, 50),
            "latency_ms_p90": q(lat, 90),
            "latency_ms_p99": q(lat, 99),
            "latency_ms_max": float(lat.max()) if lat.size else float("nan"),
            "compute_ms_p50": q(comp, 50),
            "compute_ms_max": float(comp.max()) if comp.size else float("nan"),
        }


def live_loop(reader, stream, *, seconds=None, on_estimate=None, stop=None) -> LiveStats:
    """Feed packets from a started reader to a StreamingLocalizer until ``seconds``.

    ``on_estimate(est, stats)`` is called for every frame. Returns the counters.
    """
    from vinejax.hw.protocol import Packet

    stats = LiveStats()
    t_end = None if seconds is None else time.monotonic() + seconds
    while (t_end is None or time.monotonic() < t_end) and not (stop and stop()):
        item = reader.get(timeout=0.05)
        if not isinstance(item, Packet) or not item.is_audio:
            continue
        if item.n_channels != stream.n_channels:
            raise ValueError(
                f"the stream has {item.n_channels} channels but the geometry "
                f"{stream.n_channels} microphones; pass a matching --mics/--preset"
            )
        if stats.first_index is None or item.sample_index < stats.last_end - item.n_samples:
            stats.first_index = item.sample_index  # (re)start, e.g. a device reboot
        stats.last_end = item.end_index
        for est in stream.push_packet(item):
            stats.frames += 1
            stats.invalid += not est.valid
            stats.latencies.append(est.latency_s)
            stats.computes.append(est.compute_s)
            if on_estimate is not None:
                on_estimate(est, stats)
    return stats


def _fmt_est(e, field):
    if field == "far":
        return f"az {np.degrees(np.arctan2(e[1], e[0])) % 360:6.1f} deg"
    return "(" + ", ".join(f"{v:+.3f}" for v in e) + ") m"


def _has_display() -> bool:
    if sys.platform.startswith("linux"):
        return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    return True


class _View:
    """A live matplotlib view: SRP map, microphones, raw and tracked estimates."""

    def __init__(self, mics, grid, field):
        import matplotlib.pyplot as plt

        self.plt = plt
        self.field = field
        plt.ion()
        self.fig, self.ax = plt.subplots(figsize=(6.5, 6))
        if field == "near":
            self.sc = self.ax.scatter(
                grid[:, 0], grid[:, 1], c=np.zeros(len(grid)), marker="s", s=12, cmap="magma"
            )
            self.ax.set_aspect("equal")
            self.ax.set_xlabel("x (m)")
            self.ax.set_ylabel("y (m)")
            (self.pt,) = self.ax.plot([], [], "c+", ms=16, mew=2, label="estimate")
            (self.tr,) = self.ax.plot([], [], "go", mfc="none", ms=14, label="tracked")
        else:
            self.az = np.arctan2(grid[:, 1], grid[:, 0])
            order = np.argsort(self.az)
            self.order = order
            (self.line,) = self.ax.plot(np.degrees(self.az[order]), np.zeros(len(grid)), "k-")
            self.vl = self.ax.axvline(0, color="c")
            self.ax.set_xlabel("azimuth (deg)")
            self.ax.set_ylabel("SRP")
        if field == "near":
            self.ax.plot(mics[:, 0], mics[:, 1], "ws", mec="k", label="mics")
            self.ax.legend(loc="upper right", fontsize=8)
        self.last = 0.0

    def update(self, est, text):
        now = time.monotonic()
        if now - self.last < 0.1:  # ~10 fps; every frame is still localized
            return
        self.last = now
        m = est.map
        if self.field == "near":
            if m is not None:
                self.sc.set_array(m)
                self.sc.set_clim(float(m.min()), float(m.max()))
            self.pt.set_data([est.estimate[0]], [est.estimate[1]])
            self.tr.set_data([est.smoothed[0]], [est.smoothed[1]])
        else:
            if m is not None:
                self.line.set_ydata(m[self.order])
                self.ax.set_ylim(float(m.min()), float(m.max()) + 1e-6)
            self.vl.set_xdata([np.degrees(np.arctan2(est.estimate[1], est.estimate[0]))] * 2)
        self.ax.set_title(text, fontsize=8)
        self.fig.canvas.draw_idle()
        self.plt.pause(0.001)


def run(args: argparse.Namespace) -> int:
    from vinejax.cli import CommandError
    from vinejax.commands.emulate import mics_from_args
    from vinejax.hw.serial_reader import PortNotFoundError, SerialReader
    from vinejax.stream import StreamingLocalizer

    emu = None
    if args.emulate:
        from vinejax.commands.emulate import build_emulator

        emu, mics, src = build_emulator(args)
        port = emu.start()
        print(f"emulator on {port}, source {src.round(3).tolist()}", file=sys.stderr)
    else:
        mics = mics_from_args(args)
        port = args.port
    text = args.text or not _has_display()
    if not args.text and text:
        print("no display: text mode (use --text to silence this)", file=sys.stderr)
    try:
        stream = StreamingLocalizer(
            mics,
            44100,
            field=args.field,
            frame_len=args.frame,
            hop=args.hop,
            smoothing=args.smoothing,
            gate=args.gate,
            return_map=not text,
        )
    except ValueError as exc:
        if emu:
            emu.stop()
        raise CommandError(str(exc)) from None
    print(f"compiling ({stream.grid.shape[0]} grid points) ...", file=sys.stderr)
    stream.warmup()
    try:
        reader = SerialReader(port).start()
    except PortNotFoundError as exc:
        if emu:
            emu.stop()
        raise CommandError(str(exc)) from None
    except Exception as exc:  # serial.SerialException
        if emu:
            emu.stop()
        raise CommandError(f"cannot open {port}: {exc}") from None

    hop = stream.hop
    view = None if text else _View(mics, stream.grid, args.field)

    def status(stats):
        st = reader.parser.stats
        lat = [x for x in stats.latencies[-50:] if np.isfinite(x)]
        dropped = max(0, stats.expected_frames(args.frame, hop) - stats.frames)
        med = 1e3 * np.median(lat) if lat else 0.0
        return (
            f"frames {stats.frames} dropped {dropped}"
            f" | pkts lost {st.packets_lost} dev drops {st.device_drops} crc {st.bad_crc}"
            f" ovf {reader.stats.queue_overflows} | latency {med:.1f} ms"
        )

    def on_estimate(est, stats):
        line = (
            f"t={est.time_s:9.3f} s  {_fmt_est(est.estimate, args.field)}  "
            f"tracked {_fmt_est(est.smoothed, args.field)}  P={est.power:5.2f}"
            + ("" if est.valid else "  (invalid)")
        )
        if view is not None:
            view.update(est, line + "\n" + status(stats))
        elif stats.frames % max(1, args.every) == 0:
            print(line + "  | " + status(stats), flush=True)

    stats = None
    try:
        stats = live_loop(reader, stream, seconds=args.seconds, on_estimate=on_estimate)
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    except KeyboardInterrupt:
        pass
    finally:
        reader.stop()
        if emu:
            emu.stop()
    if stats is not None:
        s = stats.summary(args.frame, hop)
        print(
            f"{s['frames']} frames ({s['invalid']} invalid), {s['dropped_frames']} dropped; "
            f"latency p50 {s['latency_ms_p50']:.2f} ms, p99 {s['latency_ms_p99']:.2f} ms; "
            f"compute p50 {s['compute_ms_p50']:.2f} ms",
            file=sys.stderr,
        )
    return 0
