"""`vinejax emulate` / `record` (and the emulator flags `live` shares) on bad input
(issue 16): one-line errors with exit 2 before any simulation, sample-exact durations,
a device that vanishes for good stated as a loss, strict eversion-event files."""

from __future__ import annotations

import json
import socket
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vinejax.cli import build_parser, main
from vinejax.commands import emulate as emu_cmd
from vinejax.hw import protocol as P
from vinejax.hw.emulator import FaultSpec
from vinejax.hw.recorder import (
    Recorder,
    add_eversion_events,
    parse_eversion_file,
    read_eversion_file,
    read_recording,
)

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="pty/POSIX only")

FS = 44100
TINY = ["--loop-seconds", "0.1", "--noise", "white", "--no-mark"]


def _error(capsys, argv, cmd=None) -> str:
    """Run ``vinejax ARGV``; assert exit 2 and a one-line error; return that line."""
    try:
        rc = main(list(argv))
    except SystemExit as exc:  # argparse: usage lines, then the one error line
        rc = exc.code
    assert rc == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert last.startswith(f"vinejax {cmd or argv[0]}: error: "), err
    return last


def _packets(n, m=3, start=0, seq0=0, flags=0):
    x = np.random.default_rng(start).uniform(-0.5, 0.5, (128 * n, m))
    raw = P.float_to_raw(x, P.SampleFormat.S16)
    return [
        P.Packet(
            P.MsgType.AUDIO, flags if k == 0 else 0, seq0 + k, start + 128 * k, 0, FS, 128, m,
            P.SampleFormat.S16, P.encode_raw(raw[128 * k : 128 * (k + 1)], P.SampleFormat.S16),
        )
        for k in range(n)
    ]  # fmt: skip


@pytest.fixture
def recording(tmp_path):
    """A 3-channel recording of 100 ms (host clock pinned so event times are known)."""
    d = tmp_path / "rec"
    rec = Recorder(d)
    for p in _packets(35):  # 4480 samples
        rec.write_packet(p)
    rec.close()
    meta = json.loads((d / "recording.json").read_text())
    meta["segments"][0]["time_s"] = 0.0
    meta["duration_s"] = 0.1
    (d / "recording.json").write_text(json.dumps(meta))
    return d


# ----------------------------------------------------------------------------- parse-time

SHARED_BAD = [
    (["--loop-seconds", "0"], "argument --loop-seconds"),
    (["--loop-seconds", "-1"], "argument --loop-seconds"),
    (["--loop-seconds", "1e9"], "argument --loop-seconds: must be a number in [0.01, 60]"),
    (["--source", "nan", "0"], "argument --source: expected a finite number"),
    (["--source", "x", "0"], "argument --source"),
    (["--azimuth", "inf"], "argument --azimuth"),
    (["--snr", "nan"], "argument --snr"),
    (["--snr", "1e9"], "argument --snr"),
    (["--seed", "-1"], "argument --seed"),
    (["--preset", "nope"], "argument --preset"),
    (["--faults", "explode=1"], "unknown key 'explode'"),
    (["--faults", "drop=2"], "drop takes a probability in [0, 1]"),
    (["--faults", "drop=x"], "drop takes a probability"),
    (["--faults", "drop=0.1,drop=0.2"], "given twice"),
    (["--faults", "disconnect=-1"], "disconnect is T[:D] with T >= 0 and D > 0"),
    (["--faults", "disconnect=1:0"], "disconnect is T[:D]"),
    (["--faults", "disconnect=nan"], "disconnect is T[:D]"),
    (["--faults", "reboot=1"], "reboot takes no value"),
    (["--faults", "seed=-3"], "seed must be an integer >= 0"),
]


@pytest.mark.parametrize(("argv", "needle"), SHARED_BAD)
@pytest.mark.parametrize("cmd", ["emulate", "record", "live"])
def test_shared_emulator_flags_refused_at_parse_time(capsys, tmp_path, cmd, argv, needle):
    pre = {"emulate": [], "record": ["--emulate", "--out", str(tmp_path / "r")]}
    pre["live"] = ["--emulate", "--text"]
    assert needle in _error(capsys, [cmd, *pre[cmd], *argv])
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["emulate", "--speed", "0"], "argument --speed"),
        (["emulate", "--speed", "-1"], "argument --speed"),
        (["emulate", "--speed", "1e6"], "argument --speed: must be a number in (0, 100]"),
        (["emulate", "--tcp", "99999"], "argument --tcp: must be an integer in [0, 65535]"),
        (["emulate", "--tcp", "-1"], "argument --tcp"),
        (["emulate", "--seconds", "-1"], "argument --seconds"),
        (["emulate", "--seconds", "0"], "argument --seconds"),
        (["emulate", "--field", "mid"], "argument --field"),
        (["record", "--emulate", "--out", "R", "--seconds", "0"], "argument --seconds"),
        (["record", "--emulate", "--out", "R", "--seconds", "-1"], "argument --seconds"),
        (["record", "--emulate", "--out", "R", "--seconds", "nan"], "argument --seconds"),
        (["record", "--emulate", "--out", "R", "--flush", "0"], "argument --flush"),
    ],
)
def test_command_flags_refused_at_parse_time(capsys, tmp_path, monkeypatch, argv, needle):
    monkeypatch.chdir(tmp_path)
    assert needle in _error(capsys, argv)
    assert not list(tmp_path.iterdir())


def test_faults_help_lists_every_key():
    assert len(FaultSpec.KEYS_HELP) == 8
    for key in FaultSpec.KEYS_HELP:
        assert f"{key}=" in emu_cmd.FAULTS_HELP or f"{key} (" in emu_cmd.FAULTS_HELP, key
    for text in ("drop=0.1, devdrop=0.2,disconnect=2:0.5,disconnect=4,reboot,seed=7", ""):
        FaultSpec.parse(text)


@given(st.text(max_size=40))
@settings(max_examples=200, deadline=None)
def test_faults_parse_fuzz_only_value_errors(text):
    try:
        spec = FaultSpec.parse(text)
    except ValueError as exc:
        assert str(exc).startswith("faults: ")
        return
    assert all(0 <= p <= 1 for p in (spec.drop, spec.corrupt, spec.truncate, spec.garbage))
    assert all(t >= 0 and d > 0 for t, d in spec.disconnect) and spec.seed >= 0


@pytest.mark.parametrize("cmd", ["emulate", "record"])
def test_every_option_has_help(cmd):
    sub = build_parser()._subparsers._group_actions[0].choices[cmd]
    for action in sub._actions:
        assert action.help and action.help != "==SUPPRESS==", action.option_strings
    text = sub.format_help()
    assert "plane" in text and "devdrop" in text and "reboot" in text


def test_preset_names_match_the_library():
    from vinejax import geometry as geo

    assert set(emu_cmd.PRESET_NAMES) == set(geo.PRESETS)


# ----------------------------------------------------------------------------- before any work


@pytest.mark.parametrize(
    ("mics", "needle"),
    [
        ([[0, 0], [0, 0], [0, 0], [0, 0]], "all 4 microphones are at one point"),
        ([[0, 0], [0.3, 0], [0.3, 0], [0, 0.3]], "microphones 2 and 3 coincide"),
        ([[0, 0]], "at least 2 microphones"),
        ([[0, 0], [1, "nan"]], "--mics"),
    ],
)
@pytest.mark.parametrize("cmd", ["emulate", "record"])
def test_degenerate_mics_refused(capsys, tmp_path, cmd, mics, needle):
    f = tmp_path / "m.json"
    f.write_text(json.dumps({"mics": mics}).replace('"nan"', "NaN"))
    pre = ["--emulate", "--out", str(tmp_path / "r")] if cmd == "record" else []
    assert needle in _error(capsys, [cmd, *pre, "--mics", str(f)])
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--source", "1"], "--source needs 2 coordinates for a 2-D array"),
        (["--source", "1", "2", "3"], "--source needs 2 coordinates"),
        (["--azimuth", "30"], "--azimuth is for --field far"),
        (["--field", "far", "--source", "1", "0", "--azimuth", "3"], "not both"),
        (["--field", "far", "--source", "0", "0"], "must be non-zero"),
        (["--source", "0.3", "0.0005"], "is on a microphone"),
        (["--mics", "/nonexistent/m.json"], "--mics /nonexistent/m.json: No such file"),
    ],
)
def test_source_and_mics_errors(capsys, tmp_path, argv, needle):
    f = tmp_path / "m.json"
    f.write_text("[[0, 0], [0.3, 0], [0, 0.3]]")
    geo = ["--mics", str(f)] if "--mics" not in argv else []
    assert needle in _error(capsys, ["emulate", *geo, *argv, "--seconds", "0.1", *TINY[:4]])


def test_record_out_unwritable_or_a_file(capsys, tmp_path):
    last = _error(capsys, ["record", "--emulate", "--out", "/proc/vinejax-rec"])
    assert "--out /proc/vinejax-rec: cannot write" in last
    f = tmp_path / "file"
    f.write_text("x")
    assert "exists and is a file" in _error(capsys, ["record", "--emulate", "--out", str(f)])


def test_record_into_a_recording_names_the_flag(capsys, recording):
    last = _error(capsys, ["record", "--emulate", "--out", str(recording)])
    assert "--overwrite" in last and "overwrite=True" not in last
    with pytest.raises(FileExistsError, match="--overwrite"):
        Recorder(recording)  # the library names both


def test_record_refuses_emulator_flags_for_a_device(capsys, tmp_path):
    last = _error(capsys, ["record", "--port", "/dev/null", "--out", str(tmp_path / "r")] + TINY)
    assert "--noise, --loop-seconds configure the emulator; add --emulate" in last


# ----------------------------------------------------------------------------- recorder


def test_duration_is_sample_exact():
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        rec = Recorder(d, duration_s=1000 / FS)
        pk = _packets(12)
        for p in pk:
            rec.write_packet(p)
            if rec.full:
                break
        assert rec.full and rec.frames == 1000 and pk.index(p) == 7  # 8th packet cut to 104
        rec.write_packet(pk[-1])  # ignored once full
        rec.close()
        r = read_recording(d)
        assert r.signals.shape == (3, 1000) and r.meta["requested_samples"] == 1000
        assert r.meta["covered_samples"] == 1000 and r.meta["end_loss"] is None
        want = np.concatenate([p.samples() for p in pk[:8]])[:1000].T
        np.testing.assert_array_equal(r.signals, want)


def test_duration_counts_gaps_and_a_gap_past_the_end():
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        rec = Recorder(d, duration_s=1000 / FS)
        pk = _packets(12)
        for p in pk[:2] + pk[4:]:  # 256 samples lost on the link
            rec.write_packet(p)
        rec.close()
        m = json.loads(open(f"{d}/recording.json").read())
        assert m["frames"] == 1000 - 256 and m["gaps"][0]["missing_samples"] == 256
        assert m["covered_samples"] == 1000 and m["end_loss"] is None
    with tempfile.TemporaryDirectory() as d:
        rec = Recorder(d, duration_s=1000 / FS)
        pk = _packets(12)
        for p in pk[:3] + pk[10:]:  # the link is back only after the requested end
            rec.write_packet(p)
        rec.close()
        m = json.loads(open(f"{d}/recording.json").read())
        assert m["frames"] == 384 and m["gaps"] == []
        assert m["end_loss"]["missing_samples"] == 1000 - 384
        assert m["end_loss"]["reason"] == "link_loss" and not m["end_loss"]["estimated"]


def test_vanished_device_is_an_end_loss(tmp_path):
    rec = Recorder(tmp_path / "v")
    for p in _packets(4):
        rec.write_packet(p)
    rec.note_link_event("disconnected", "gone")
    rec.note_link_event("reconnected")  # the port came back, the audio did not
    rec._t0_mono -= 2.0  # two seconds pass
    rec.close()
    loss = rec.meta["end_loss"]
    assert loss["reason"] == "disconnect" and loss["estimated"] and loss["wav_sample"] == 512
    assert 1.9 * FS < loss["missing_samples"] < 2.2 * FS
    # audio after the reconnect: no loss at the end (the gap is recorded as usual)
    rec = Recorder(tmp_path / "w")
    pk = _packets(8)
    for p in pk[:4]:
        rec.write_packet(p)
    rec.note_link_event("disconnected", "gone")
    for p in pk[6:]:
        rec.write_packet(p)
    rec.close()
    assert rec.meta["end_loss"] is None and rec.meta["gaps"][0]["reason"] == "disconnect"


def test_record_seconds_is_sample_exact_end_to_end(capsys, tmp_path):
    out = tmp_path / "r"
    assert main(["record", "--emulate", "--out", str(out), "--seconds", "0.5", *TINY]) == 0
    r = read_recording(out)
    assert r.signals.shape == (5, 22050) and r.meta["gaps"] == []
    assert r.meta["requested_samples"] == r.meta["covered_samples"] == 22050
    err = capsys.readouterr().err
    assert "22050 frames (0.50 s) x 5 ch, 0 gaps" in err and "warning" not in err


def test_record_device_gone_for_good_is_reported(capsys, tmp_path):
    out = tmp_path / "r"
    argv = ["record", "--emulate", "--out", str(out), "--seconds", "1", *TINY]
    assert main([*argv, "--faults", "disconnect=0.3:100"]) == 0
    meta = read_recording(out).meta
    loss = meta["end_loss"]
    assert loss["reason"] == "disconnect" and not loss["estimated"]
    assert meta["frames"] + loss["missing_samples"] == meta["requested_samples"] == FS
    assert 0.1 * FS < meta["frames"] < 0.6 * FS
    err = capsys.readouterr().err
    assert "lost at the end" in err
    warn = [ln for ln in err.splitlines() if ln.startswith("vinejax record: warning: ")]
    assert len(warn) == 1 and "disconnected at" in warn[0] and "did not come back" in warn[0]


def test_emulate_tcp_port_in_use_and_a_short_run(capsys):
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen(1)
    try:
        port = busy.getsockname()[1]
        last = _error(capsys, ["emulate", "--tcp", str(port), *TINY[:4]])
        assert f"cannot open TCP port {port}" in last and "--tcp" in last
    finally:
        busy.close()
    assert main(["emulate", "--tcp", "--seconds", "0.2", *TINY[:4]]) == 0
    cap = capsys.readouterr()
    assert cap.out.startswith("socket://127.0.0.1:")


# ----------------------------------------------------------------------------- --add-events

ADD_BAD = [
    ("hello world\nthis is not\na csv\n", "events.csv:2: expected 'mic,time_s'"),
    ("mic,time_s\n0,0.01\n1,oops\n", "events.csv:3: expected 'mic,time_s'"),
    ("0,0.01\n1 2 3\n", "events.csv:2: expected"),
    ("mic,time_s\n", "no eversion events"),
    ("", "no eversion events"),
    ("0,-0.5\n", "events.csv:1: time_s must be seconds >= 0"),
    ("0,nan\n", "events.csv:1: time_s must be seconds >= 0"),
    ("0,inf\n", "events.csv:1: time_s must be"),
    ("-1,0.01\n", "events.csv:1: mic must be a channel index >= 0"),
    ("1.5,0.01\n", "events.csv:1: expected"),
    ("7,0.01\n", "must be in [0, 3), got 7"),
    ("0,0.01\n1,999\n", "events.csv:2: time 999 s is past the recording's end (0.102 s)"),
    ("0,0.01\n1,0.02\n0,0.03\n", "events.csv:3: mic 0 has two eversion events"),
]


@pytest.mark.parametrize(("text", "needle"), ADD_BAD)
def test_add_events_refuses_bad_files(capsys, recording, monkeypatch, text, needle):
    monkeypatch.chdir(recording.parent)
    (recording.parent / "events.csv").write_text(text)
    before = (recording / "recording.json").read_text()
    assert needle in _error(capsys, ["record", "--out", "rec", "--add-events", "events.csv"])
    assert (recording / "recording.json").read_text() == before  # nothing written


def test_add_events_other_errors(capsys, recording, tmp_path):
    blob = tmp_path / "blob.csv"
    blob.write_bytes(bytes(range(256)))
    argv = ["record", "--out", str(recording), "--add-events"]
    assert "not a text file" in _error(capsys, [*argv, str(blob)])
    assert "No such file" in _error(capsys, [*argv, str(tmp_path / "none.csv")])
    ok = tmp_path / "ok.csv"
    ok.write_text("0,0.01\n")
    last = _error(capsys, ["record", "--out", str(tmp_path), "--add-events", str(ok)])
    assert "holds no recording" in last
    assert "drop --emulate" in _error(capsys, [*argv, str(ok), "--emulate"])


def test_add_events_duplicates_and_overwrite(capsys, recording, tmp_path):
    f = tmp_path / "ev.csv"
    f.write_text("mic,time_s\n0,0.0\n1,0.05  # comment\n\n")
    argv = ["record", "--out", str(recording), "--add-events", str(f)]
    assert main(argv) == 0
    assert "2 eversion events added; 2 in all" in capsys.readouterr().out
    last = _error(capsys, argv)  # the same file again
    assert "mic 0 has two eversion events (already in the recording at 0.0 s)" in last
    assert "--overwrite" in last
    f.write_text("2,0.08\n1,0.06\n")
    assert main([*argv, "--overwrite"]) == 0
    ev = json.loads((recording / "recording.json").read_text())["eversion_events"]
    assert [(e["mic"], e["time_s"]) for e in ev] == [(1, 0.06), (2, 0.08)]
    assert [e["wav_sample"] for e in ev] == [round(0.06 * FS), round(0.08 * FS)]


def test_eversion_file_readers(tmp_path):
    f = tmp_path / "e.csv"
    f.write_text("# times\nmic;time_s\n2 0.5\n\n0,1\n")
    assert read_eversion_file(f) == [(3, 2, 0.5), (5, 0, 1.0)]
    assert parse_eversion_file(f) == [(2, 0.5), (0, 1.0)]
    with pytest.raises(ValueError, match="past the recording's end"):
        add_eversion_events(
            _recording_dir(tmp_path), [(0, 5.0)]
        )  # no line numbers: named by position
    with pytest.raises(ValueError, match="event 1"):
        add_eversion_events(_recording_dir(tmp_path, "b"), [(0, -1.0)])


def _recording_dir(tmp_path, name="a"):
    rec = Recorder(tmp_path / name)
    for p in _packets(2):
        rec.write_packet(p)
    rec.close()
    return tmp_path / name


_NUMERIC = {
    "--loop-seconds": lambda v: 0.01 <= v <= 60,
    "--speed": lambda v: 0 < v <= 100,
    "--seconds": lambda v: v > 0,
    "--snr": lambda v: -60 <= v <= 120,
    "--azimuth": np.isfinite,
    "--seed": lambda v: 0 <= v < 2**32,
    "--tcp": lambda v: 0 <= v <= 65535,
}
_VALUES = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-(2**40), 2**40).map(str),
    st.sampled_from(["", "x", "1e999", "-0", "0x10", "nan", " 1", "1_000"]),
)


@given(flag=st.sampled_from(sorted(_NUMERIC)), value=_VALUES)
@settings(max_examples=300, deadline=None)
def test_emulate_parser_fuzz(flag, value):
    """Random values for each numeric flag: refused with exit 2, or parsed within range."""
    parser = build_parser()
    try:
        args = parser.parse_args(["emulate", f"{flag}={value}"])
    except SystemExit as exc:
        assert exc.code == 2
        return
    got = getattr(args, flag[2:].replace("-", "_"))
    assert _NUMERIC[flag](got), (flag, value, got)


@pytest.mark.parametrize("port", ["socket://127.0.0.1:1", "/nonexistent/tty", "socket://bad"])
def test_record_port_that_cannot_open(capsys, tmp_path, port):
    last = _error(capsys, ["record", "--port", port, "--out", str(tmp_path / "r"), "--no-mark"])
    assert f"--port {port}: cannot open it" in last
    assert not (tmp_path / "r").exists()


def test_record_from_a_silent_device_says_so(capsys, tmp_path):
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    try:
        port = f"socket://127.0.0.1:{srv.getsockname()[1]}"
        out = tmp_path / "r"
        assert main(["record", "--port", port, "--out", str(out), "--seconds", "0.2"]) == 0
    finally:
        srv.close()
    meta = read_recording(out).meta
    assert meta["frames"] == 0 and meta["end_loss"]["reason"] == "stalled"
    warn = capsys.readouterr().err.strip().splitlines()[-1]
    assert warn.startswith("vinejax record: warning: no audio arrived from the device")


def test_duration_over_the_wav_limit_refused_at_the_first_packet(tmp_path):
    rec = Recorder(tmp_path / "big", duration_s=10 * 3600)  # 10 h of 3 x 16-bit: 8.9 GiB
    with pytest.raises(ValueError, match="8.9 GiB, over the WAV.* at most 16232 s"):
        rec.write_packet(_packets(1)[0])
    rec.close()
