"""``vinejax live``: bad input is refused in one line before any work, degenerate arrays
are refused and limited ones warned once, a window that cannot open falls back to text
with a note, a loop that falls behind counts what it discards, and SIGINT/SIGTERM end
the session with its summary (exit 130/143), never a traceback."""

from __future__ import annotations

import argparse
import itertools
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from vinejax.cli import main
from vinejax.commands import live

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="pty/POSIX signals only")


def _mics(tmp_path, positions, name="mics.json"):
    f = tmp_path / name
    f.write_text(json.dumps({"mics": positions}))
    return str(f)


def _one_line_error(err: str, start: str) -> None:
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert lines, "nothing on stderr"
    assert lines[-1].startswith(start), lines[-1]
    assert sum("error:" in ln for ln in lines) == 1


# -- argparse refuses each bad value (exit 2, one line naming the option) ------------------
BAD_VALUES = [
    ("--every", "0"),
    ("--every", "-1"),
    ("--every", "x"),
    ("--seconds", "-1"),
    ("--seconds", "0"),
    ("--seconds", "nan"),
    ("--frame", "0"),
    ("--frame", "-5"),
    ("--frame", "1.5"),
    ("--hop", "0"),
    ("--hop", "-1"),
    ("--smoothing", "1"),
    ("--smoothing", "-0.1"),
    ("--smoothing", "nan"),
    ("--gate", "0"),
    ("--gate", "-1"),
    ("--gate", "inf"),
    ("--max-lag", "0"),
    ("--integrate", "0"),
    ("--track-lag", "-0.1"),
    ("--track-lag", "x"),
    ("--track-lag", "nan"),
    ("--track-lag", "inf"),
    ("--integrate", "-1"),
    ("--false-alarm", "0"),
    ("--false-alarm", "0.9"),
    ("--fs", "0"),
    ("--fs", "-44100"),
    # shared with `emulate` (validated there)
    ("--loop-seconds", "0"),
    ("--loop-seconds", "-1"),
    ("--source", "nan"),
    ("--preset", "nosuch"),
]


@pytest.mark.parametrize("flag,value", BAD_VALUES)
def test_bad_value_is_one_line_error(capsys, flag, value):
    with pytest.raises(SystemExit) as exc:
        main(["live", "--emulate", "--text", flag, value])
    assert exc.value.code == 2
    _one_line_error(capsys.readouterr().err, f"vinejax live: error: argument {flag}")


def test_frame_is_checked_on_its_own():
    """--frame 0 names --frame (it used to complain about the hop)."""
    p = argparse.ArgumentParser()
    live.add_arguments(p)
    with pytest.raises(SystemExit):
        p.parse_args(["--frame", "0"])
    assert p.parse_args(["--frame", "512"]).hop is None


# -- checks that need more than one value, before any simulation or compile ----------------
def _refused(capsys, argv, start):
    t = time.monotonic()
    rc = main(["live", *argv])
    err = capsys.readouterr().err
    assert rc == 2
    _one_line_error(err, start)
    assert "compiling" not in err and "simulating" not in err  # refused before any work
    assert time.monotonic() - t < 30


CROSS = [
    (["--emulate", "--frame", "512", "--hop", "1024"], "vinejax live: error: --hop must be in"),
    (["--emulate", "--frame", "64"], "vinejax live: error: --frame 64 is too short"),
    (["--port", "/nonexistent/ttyACM9"], "vinejax live: error: --port /nonexistent/ttyACM9"),
]


@pytest.mark.parametrize("argv,start", CROSS, ids=["hop>frame", "frame<delays", "port"])
def test_inconsistent_arguments_refused_early(capsys, argv, start):
    _refused(capsys, argv + ["--text"], start)


def test_track_lag_without_the_kalman_tracker_refused(capsys):
    """--smoothing replaces the Kalman tracker, whose history the lagged reading needs."""
    _refused(
        capsys,
        ["--emulate", "--text", "--smoothing", "0.5", "--track-lag", "0.1"],
        "vinejax live: error: --track-lag 0.1 reads the Kalman tracker",
    )


def test_emulator_options_without_emulate_refused(capsys):
    _refused(capsys, ["--text", "--snr", "20"], "vinejax live: error: --snr only applies")
    _refused(
        capsys,
        ["--text", "--source", "1", "2", "--seed", "3"],
        "vinejax live: error: --source, --seed",
    )


def test_unreadable_port_refused_early(capsys, monkeypatch, tmp_path):
    dev = tmp_path / "ttyACM0"
    dev.write_text("")
    monkeypatch.setattr(live.os, "access", lambda path, mode: False)
    start = f"vinejax live: error: --port {dev}: permission denied"
    _refused(capsys, ["--port", str(dev), "--text"], start)


def test_no_teensy_and_no_port_refused_early(capsys, monkeypatch):
    from vinejax.hw import serial_reader

    monkeypatch.setattr(serial_reader, "find_teensy_ports", lambda serial_number=None: [])
    _refused(capsys, ["--text"], "vinejax live: error: no Teensy")


DEGENERATE = {
    "one point": ([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0]], "at one point"),
    "duplicate": ([[0.0, 0.0], [0.1, 0.0], [0.1, 0.0002], [0.0, 0.2]], "microphones 2 and 3"),
    "one mic": ([[0.0, 0.0]], "vinejax live: error: --mics"),
    "nan": ([[0.0, 0.0], [float("nan"), 0.1]], "vinejax live: error: --mics"),
}


@pytest.mark.parametrize("case", DEGENERATE, ids=list(DEGENERATE))
def test_degenerate_array_refused_before_any_work(capsys, tmp_path, case):
    positions, what = DEGENERATE[case]
    f = _mics(tmp_path, positions)
    rc = main(["live", "--emulate", "--text", "--mics", f])
    err = capsys.readouterr().err
    assert rc == 2
    _one_line_error(err, "vinejax live: error: --mics")
    assert what in err
    assert "compiling" not in err and "simulating" not in err


# -- the window ---------------------------------------------------------------------------
def test_non_interactive_backend_means_text(monkeypatch):
    import matplotlib

    monkeypatch.setattr(live.sys, "platform", "linux")
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.delenv("DISPLAY", raising=False)
    assert "no display" in live.window_problem()
    monkeypatch.setenv("DISPLAY", ":99")
    monkeypatch.setattr(matplotlib, "get_backend", lambda *a, **k: "agg")
    assert "cannot open a window" in live.window_problem()
    monkeypatch.setattr(matplotlib, "get_backend", lambda *a, **k: "TkAgg")
    assert live.window_problem() is None


def test_display_with_agg_falls_back_to_text_and_collinear_warns_once(
    capsys, tmp_path, monkeypatch
):
    """DISPLAY set, MPLBACKEND=Agg: a note and text lines (it used to print nothing); a
    collinear array in near field gets one mirror-ambiguity warning, not one per frame."""
    import warnings

    monkeypatch.setenv("DISPLAY", ":99")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    f = _mics(tmp_path, [[0.0, 0.0], [0.11, 0.0], [0.23, 0.0], [0.37, 0.0]], "line.json")
    with warnings.catch_warnings():  # main() shows vinejax warnings as one stderr line
        warnings.simplefilter("always")  # so a repeat would show: only arraycheck dedupes
        rc = main(
            ["live", "--emulate", "--mics", f, "--seconds", "0.6"]
            + ["--loop-seconds", "0.5", "--noise", "white", "--source", "0.2", "0.4"]
        )
    cap = capsys.readouterr()
    assert rc == 0
    assert "Traceback" not in cap.err
    notes = [ln for ln in cap.err.splitlines() if "note:" in ln]
    assert len(notes) == 1 and "cannot open a window" in notes[0] and "text" in notes[0]
    assert sum(ln.startswith("t=") for ln in cap.out.splitlines()) >= 3
    warned = [ln for ln in cap.err.splitlines() if ln.startswith("vinejax live: warning:")]
    assert len(warned) == 1 and "lie on one line" in warned[0] and "mirror" in warned[0]
    assert "compiling the localizer" in cap.err  # says what it is doing at start-up
    summary = cap.err.strip().splitlines()[-1]
    assert summary.startswith("vinejax live: ") and " frames (" in summary and "dropped" in summary


@pytest.mark.parametrize("field", ["near", "far"])
def test_view_refuses_agg_and_draws_with_an_interactive_canvas(monkeypatch, field):
    """The window code itself, without a display: Agg is refused; with the canvas
    claiming a GUI framework, the view builds, updates and reports being closed."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from vinejax.grids import default_grid
    from vinejax.stream import StreamEstimate

    mics = 0.33 * np.stack([np.cos(np.arange(5) * 1.2566), np.sin(np.arange(5) * 1.2566)], 1)
    grid = np.asarray(default_grid(mics, field), np.float32)
    with pytest.raises(live.NoWindow, match="cannot open a"):
        live.View(mics, grid, field)
    monkeypatch.setattr(FigureCanvasAgg, "required_interactive_framework", "tk", raising=False)
    monkeypatch.setattr(live.time, "monotonic", lambda: 1e6)  # past the 10 fps throttle
    view = live.View(mics, grid, field)
    e = np.array([0.2, 0.4]) if field == "near" else np.array([0.6, 0.8])
    est = StreamEstimate(0, 0.0, e, e, 3.0, True, False, 1e-3, 2e-3, np.arange(len(grid)) * 1.0)
    view.update(est, "t=0")
    assert view.ax.get_title() == "t=0" and not view.closed
    view.close()
    assert view.closed


# -- falling behind is counted --------------------------------------------------------------
class _FakeReader:
    def __init__(self, packets):
        self.packets = list(packets)

    def get(self, timeout=None):
        return self.packets.pop(0) if self.packets else None


class _FakeStream:
    """One frame per packet (frame = hop = packet length)."""

    n_channels = 2
    fs = 44100.0

    def __init__(self):
        self.pushed = []

    def push_packet(self, pkt):
        from vinejax.stream import StreamEstimate

        self.pushed.append(pkt.sample_index)
        z = np.zeros(2)
        return [StreamEstimate(pkt.sample_index, 0.0, z, z, 1.0, True, False, 1e-4, 1e-3, None)]


def _packets(n, *, lag_of, sample_rate=44100):
    from vinejax.hw import protocol as P

    now = time.monotonic()
    out = []
    for k in range(n):
        raw = P.encode_audio(
            np.zeros((128, 2), np.float32), seq=k, sample_index=128 * k, sample_rate=sample_rate
        )
        out += P.PacketParser().feed(raw, host_time=now - lag_of(k))
    return out


def test_loop_that_falls_behind_discards_and_counts():
    pk = _packets(20, lag_of=lambda k: 5.0 if 5 <= k < 12 else 0.0)  # 7 packets 5 s late
    reader, stream = _FakeReader(pk), _FakeStream()
    seen = []
    stop = lambda: not reader.packets  # noqa: E731
    stats = live.live_loop(
        reader, stream, stop=stop, max_lag=1.0, on_discard=lambda lag, st: seen.append(lag)
    )
    assert stats.discarded_packets == 7 and stats.discarded_samples == 7 * 128
    assert len(seen) == 7 and min(seen) > 4.0
    assert stats.frames == 13
    assert stats.dropped_frames(128, 128) == 7  # not "0 dropped"
    assert stats.summary(128, 128)["max_lag_s"] > 4.0
    assert 5 * 128 not in stream.pushed


def test_catching_up_goes_below_a_quarter_of_max_lag():
    lags = [0.0, 0.0, 3.0, 1.5, 1.0, 0.2, 0.0, 1.5]  # the last one is below max_lag again
    pk = _packets(len(lags), lag_of=lambda k: lags[k])
    reader = _FakeReader(pk)
    stats = live.live_loop(reader, _FakeStream(), stop=lambda: not reader.packets, max_lag=2.0)
    assert stats.discarded_packets == 3  # 3.0 starts it; 1.5 and 1.0 are still > 2 / 4
    assert stats.frames == 5


def test_loop_without_max_lag_keeps_everything_but_reports_the_lag():
    pk = _packets(6, lag_of=lambda k: 3.0)
    reader = _FakeReader(pk)
    stats = live.live_loop(reader, _FakeStream(), stop=lambda: not reader.packets)
    assert stats.frames == 6 and stats.discarded_packets == 0
    assert stats.max_lag_s > 2.5


def test_device_sample_rate_mismatch_names_the_fix():
    pk = _packets(2, lag_of=lambda k: 0.0, sample_rate=48000)
    with pytest.raises(ValueError, match="--fs 48000"):
        live.live_loop(_FakeReader(pk), _FakeStream(), stop=lambda: False, seconds=2)


# -- signals ---------------------------------------------------------------------------------
def test_signal_handler_records_and_restores():
    before = signal.getsignal(signal.SIGTERM)
    with live.Signals() as s:
        assert not s()
        os.kill(os.getpid(), signal.SIGTERM)
        for _ in range(100):
            if s():
                break
            time.sleep(0.01)
        assert s.received == signal.SIGTERM
        assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL  # a second one kills
    assert signal.getsignal(signal.SIGTERM) == before


def test_sigterm_during_start_up_prints_summary(capsys, monkeypatch):
    """A signal while the emulator is simulated stops before the compile, with a summary."""
    from vinejax.commands import emulate

    real = emulate.build_emulator

    def build_and_signal(args, **kw):
        assert signal.getsignal(signal.SIGTERM) not in (signal.SIG_DFL, None)  # live's handler
        os.kill(os.getpid(), signal.SIGTERM)
        return real(args, **kw)

    monkeypatch.setattr(emulate, "build_emulator", build_and_signal)
    rc = main(["live", "--emulate", "--text", "--loop-seconds", "0.1", "--noise", "white"])
    err = capsys.readouterr().err
    assert rc == 143
    assert "Traceback" not in err and "compiling" not in err
    assert "stopped by SIGTERM: before streaming started: 0 frames" in err.splitlines()[-1]


@pytest.mark.parametrize("sig,code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_signal_ends_loop_with_summary(sig, code):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env.pop("DISPLAY", None)
    env.pop("WAYLAND_DISPLAY", None)
    proc = subprocess.Popen(
        [sys.executable, "-m", "vinejax.cli", "live", "--emulate", "--text"]
        + ["--loop-seconds", "0.5", "--noise", "white"],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    watchdog = threading.Timer(90, proc.kill)
    watchdog.start()
    try:
        frames = 0
        for line in proc.stdout:  # wait for the loop to run
            frames += line.startswith("t=")
            if frames >= 3:
                break
        assert frames >= 3, proc.stderr.read()
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=60)
    finally:
        watchdog.cancel()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == code, err
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert last.startswith(f"vinejax live: stopped by {signal.Signals(sig).name}: ")
    assert " frames (" in last and "dropped" in last and "latency p50" in last


# -- help ------------------------------------------------------------------------------------
LIVE_OPTIONS = [
    "--port",
    "--emulate",
    "--field",
    "--fs",
    "--frame",
    "--hop",
    "--smoothing",
    "--gate",
    "--text",
    "--seconds",
    "--every",
    "--max-lag",
    "--integrate",
    "--false-alarm",
    "--track-lag",
]


def test_every_option_has_help_and_default():
    p = argparse.ArgumentParser()
    live.add_arguments(p)
    by_flag = {s: a for a in p._actions for s in a.option_strings}
    for flag in LIVE_OPTIONS:
        assert "default" in (by_flag[flag].help or ""), flag
    for a in p._actions:
        assert a.help, a.option_strings
    assert "130" in p.epilog and "143" in p.epilog
    text = p.format_help()
    assert "--field" in text and "far:" in text


# -- fuzz: random values for every live option never give a traceback ------------------------
def test_fuzz_live_arguments(monkeypatch):
    """Random values (numbers, garbage, extremes) for random subsets of live's options:
    every run ends in argparse's exit 2 or a one-line CommandError (no device is plugged
    in, so a fully valid command line stops at the port check), never another exception."""
    hypothesis = pytest.importorskip("hypothesis")
    st = hypothesis.strategies
    from vinejax.hw import serial_reader

    monkeypatch.setattr(serial_reader, "find_teensy_ports", lambda serial_number=None: [])
    value = st.one_of(
        st.integers(-(2**40), 2**40).map(str),
        st.floats(allow_nan=True, allow_infinity=True).map(repr),
        st.sampled_from(["", "x", "1e309", "-0", "0x10", "nan", "inf", "1,2", "--text"]),
    )
    flags = LIVE_OPTIONS[2:] + ["--loop-seconds", "--snr", "--seed", "--azimuth"]
    flags = [f for f in flags if f not in ("--text", "--emulate")]

    @hypothesis.settings(max_examples=60, deadline=None, database=None)
    @hypothesis.given(st.dictionaries(st.sampled_from(flags), value, max_size=4))
    def check(opts):
        argv = ["live", "--text"]
        for flag, v in opts.items():
            argv += [f"{flag}={v}"]
        try:
            rc = main(argv)
        except SystemExit as exc:
            rc = exc.code
        assert rc == 2, argv

    check()


# -- accumulated map and tracks (issue 15) -----------------------------------------------------
@pytest.mark.parametrize(
    "argv,start",
    [
        (["--false-alarm", "0.01"], "vinejax live: error: --false-alarm 0.01 sets the detector"),
        (["--integrate", "0.01"], "vinejax live: error: --integrate 0.01 s is shorter than"),
    ],
    ids=["fa-alone", "short-window"],
)
def test_integrate_options_refused_before_any_work(capsys, argv, start):
    rc = main(["live", "--emulate", "--text", *argv])
    assert rc == 2
    _one_line_error(capsys.readouterr().err, start)


class _Det:
    threshold = 2.5
    statistic = "contrast"


def _spike(k, value=1.0, n=10):
    m = np.zeros(n)
    m[k] = value
    return m  # contrast (max - mean) / std = (1 - 0.1) / 0.3 = 3 for any value > 0


def test_accumulator_sums_the_detected_maps_of_the_window():
    grid = np.stack([np.arange(10.0), np.zeros(10)], -1)
    acc = live.Accumulator(grid, 3, _Det(), seconds=1.0)
    broad = _spike(2) + _spike(3)  # contrast (1 - 0.2) / 0.4 = 2: below the threshold
    assert acc.push(0.0, np.ones(10), True) == (False, 0.0) and acc.estimate is None
    det, score = acc.push(0.1, broad, True)
    assert not det and score == pytest.approx(2.0)
    det, score = acc.push(0.3, _spike(2, 5.0), True)
    assert det and score == pytest.approx(3.0) and acc.n == 1
    assert acc.estimate.tolist() == [2.0, 0.0]
    assert acc.push(0.4, _spike(2), False) == (False, pytest.approx(float("nan"), nan_ok=True))
    assert acc.push(0.5, _spike(7, 20.0), True)[0] and acc.n == 2  # invalid frames never count
    np.testing.assert_allclose(acc.total, _spike(2, 5.0) + _spike(7, 20.0))
    assert acc.estimate.tolist() == [7.0, 0.0]  # the peak of the sum
    acc.push(1.35, np.ones(10), True)  # the frame of 0.3 s has left the last second
    assert acc.n == 1 and np.allclose(acc.total, _spike(7, 20.0))
    acc.push(5.0, np.ones(10), True)
    assert acc.n == 0 and acc.estimate is None and not acc.total.any()
    # the stream's verdict (its detector's whole rule, level rise included) decides
    assert acc.push(5.1, broad, True, True, 2.0) == (True, 2.0) and acc.n == 1
    assert acc.push(5.2, _spike(4, 9.0), True, False, 3.0) == (False, 3.0) and acc.n == 1
    assert acc.push(5.3, broad, False, True, 2.0)[0] is False  # an invalid frame: never


def test_live_text_shows_tracks_and_the_accumulated_estimate(capsys, monkeypatch, tmp_path):
    """The emulator's static source: a confirmed track, the accumulated map's peak and
    the --track-lag reading near it; the lagged reading is the state 0.1 s (at most one
    frame more) before the frame, and absent while the track is younger than that. The
    detector's calibration (a simulation compiled per array, run by
    tests/test_commands_rescue.py) is replaced by one passing every valid frame."""
    import re

    from vinejax.commands import localize_rescue
    from vinejax.rescue.detect import Detector

    def calibrate(engine, false_alarm):
        return Detector(-np.inf, false_alarm, engine.statistic, "test: every frame", 1)

    monkeypatch.setenv("VINEJAX_DETECTOR_CACHE", "0")
    monkeypatch.setattr(localize_rescue, "calibrate", calibrate)
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    rc = main(
        ["live", "--emulate", "--text", "--seconds", "2.5", "--loop-seconds", "0.5"]
        + ["--noise", "white", "--integrate", "0.5", "--track-lag", "0.1"]
    )
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert "calibrating the detector" in err
    src = json.loads(re.search(r"emulator on .*, source (\[.*\])", err).group(1))
    lines = [ln for ln in out.splitlines() if ln.startswith("t=")]
    assert len(lines) >= 10, out
    last = lines[-1]
    assert "tracks #1 (" in last and "detected, accumulated (" in last
    acc = last.split("accumulated (")[1].split(")")[0]
    est = np.array([float(v) for v in acc.split(",")])
    assert np.linalg.norm(est - np.asarray(src[: est.size])) < 0.2, (last, src)
    assert "lagged 0.1 s: none (no track" in lines[0], lines[0]  # no track yet
    pat = re.compile(r"^t=\s*([\d.]+) s.*lagged 0\.1 s \(([^)]*)\) m at t=\s*([\d.]+) s")
    shown = [m for m in map(pat.match, lines) if m]
    assert len(shown) >= len(lines) // 2, out
    frame_s = 2048 / 44100
    for m in shown:
        t, t_lag = float(m.group(1)), float(m.group(3))
        assert t - 0.1 - frame_s - 1e-3 <= t_lag <= t - 0.1 + 1e-3, m.group(0)
    lag_pos = np.array([float(v) for v in shown[-1].group(2).split(",")])
    assert np.linalg.norm(lag_pos - np.asarray(src[: lag_pos.size])) < 0.2, (shown[-1], src)


@pytest.mark.parametrize("field", ["near", "far"])
def test_view_draws_tracks_and_the_accumulated_map(monkeypatch, field):
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from vinejax.grids import default_grid
    from vinejax.rescue.track import Track
    from vinejax.stream import StreamEstimate

    mics = 0.33 * np.stack([np.cos(np.arange(5) * 1.2566), np.sin(np.arange(5) * 1.2566)], 1)
    grid = np.asarray(default_grid(mics, field), np.float32)
    import matplotlib.pyplot as plt

    plt.close(plt.figure())  # pyplot settles on Agg before the canvas claims a GUI toolkit
    monkeypatch.setattr(FigureCanvasAgg, "required_interactive_framework", "tk", raising=False)
    clock = itertools.count(1e6)  # a second per call: the ~10 fps throttle never skips
    monkeypatch.setattr(live.time, "monotonic", lambda: float(next(clock)))
    view = live.View(mics, grid, field)
    e = np.array([0.2, 0.4]) if field == "near" else np.array([0.6, 0.8])
    z = np.zeros((4, 4))
    tr = Track(1, e, np.zeros(2), z, 1.0, 5, 0.0, True, 1.0, z[:2, :2])
    m = np.zeros(len(grid))
    m[7] = 1.0
    acc = live.Accumulator(grid, 10, _Det(), 1.0)
    assert acc.push(0.0, m, True)[0]
    lag = np.array([0.8, 0.6])  # the --track-lag reading
    est = StreamEstimate(0, 0.0, e, e, 3.0, True, False, 1e-3, 2e-3, m * 0, 1, (tr,))
    view.update(est._replace(lagged=lag, lagged_time_s=0.0), "t=0", acc)
    if field == "near":
        assert view.tk.get_xdata() == [e[0]] and list(view.ac.get_xdata()) == [grid[7, 0]]
        assert np.asarray(view.sc.get_array())[7] == 1.0  # the accumulated map is drawn
        assert list(view.lg.get_xdata()) == [0.8] and list(view.lg.get_ydata()) == [0.6]
    else:
        az = np.degrees(np.arctan2(e[1], e[0]))
        assert view.tk.get_xdata() == [az] and view.va.get_visible()
        assert view.lg.get_visible()
        assert view.lg.get_xdata()[0] == pytest.approx(np.degrees(np.arctan2(0.6, 0.8)))
    view.update(est._replace(time_s=1.0), "t=1", acc)  # no lagged reading: nothing drawn
    if field == "near":
        assert list(view.lg.get_xdata()) == []
    else:
        assert not view.lg.get_visible()
    view.close()
