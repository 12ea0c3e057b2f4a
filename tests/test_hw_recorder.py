"""Recorder: incremental WAV + sidecar, readable by standard tools, survives SIGKILL,
eversion events, and the end-to-end emulator -> reader -> recorder path."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
import wave
from pathlib import Path

import numpy as np
import pytest
import scipy.io.wavfile

from vinejax.hw import protocol as P
from vinejax.hw.emulator import DeviceEmulator, FaultSpec
from vinejax.hw.recorder import (
    Recorder,
    WavWriter,
    add_eversion_events,
    parse_eversion_file,
    read_recording,
    read_wav,
    record_from_reader,
)
from vinejax.hw.serial_reader import SerialReader

FS = 44100
ROOT = Path(__file__).resolve().parents[1]


def _signals(m=5, t=FS, seed=0):
    return np.random.default_rng(seed).uniform(-0.8, 0.8, (m, t)).astype(np.float32)


def _expected_from_segments(meta, emu_or_fn, n_frames):
    """Expected (M, n) floats for the WAV, from the sidecar's segments."""
    parts = []
    for seg in meta["segments"]:
        n = min(seg["n"], n_frames - seg["wav_start"])
        if n > 0:
            parts.append(emu_or_fn(seg["sample_index"], n))
    return np.concatenate(parts, axis=1)


def _packets(sig, fmt, start=0, n=8, seq0=0):
    return [
        P.Packet(
            P.MsgType.AUDIO, 0, seq0 + k, start + 128 * k, 0, FS, 128, sig.shape[0], fmt,
            P.encode_raw(P.float_to_raw(sig[:, 128 * k : 128 * (k + 1)].T, fmt), fmt),
        )
        for k in range(n)
    ]  # fmt: skip


@pytest.mark.parametrize("fmt", list(P.SampleFormat))
def test_wav_is_exact_and_standard(tmp_path, fmt):
    sig = _signals(m=6, t=128 * 8, seed=int(fmt))
    with Recorder(tmp_path / "r", mics=np.zeros((6, 2))) as rec:
        for p in _packets(sig, fmt):
            rec.write_packet(p)
    r = read_recording(tmp_path / "r")
    want = P.raw_to_float(P.float_to_raw(sig.T.astype(np.float64), fmt), fmt).T
    np.testing.assert_array_equal(r.signals, want)
    assert r.fs == FS and r.meta["complete"] and r.meta["frames"] == 1024
    # standard tools agree
    fs, x = scipy.io.wavfile.read(tmp_path / "r" / "audio.wav")
    assert fs == FS and x.shape == (1024, 6)
    if fmt != P.SampleFormat.F32:
        with wave.open(str(tmp_path / "r" / "audio.wav")) as w:
            assert (w.getnchannels(), w.getframerate(), w.getnframes()) == (6, FS, 1024)
            assert w.getsampwidth() == (2 if fmt == P.SampleFormat.S16 else 4)


def test_gaps_segments_and_format_change(tmp_path):
    sig = _signals(m=2, t=128 * 8)
    pk = _packets(sig, P.SampleFormat.S16)
    rec = Recorder(tmp_path / "g")
    for p in pk[:3] + pk[5:]:  # two blocks lost on the link
        rec.write_packet(p)
    d = P.Packet(P.MsgType.AUDIO, P.Flag.DISCONT, 9, 128 * 20, 0, FS, 128, 2, 1, pk[0].payload)
    rec.write_packet(d)  # device drop
    with pytest.raises(ValueError, match="format changed"):
        rec.write_packet(_packets(_signals(m=3, t=128), P.SampleFormat.S16, n=1)[0])
    rec.close()
    m = json.loads((tmp_path / "g" / "recording.json").read_text())
    assert [(g["reason"], g["missing_samples"]) for g in m["gaps"]] == [
        ("link_loss", 256),
        ("device_drop", 128 * 20 - 128 * 8),
    ]
    assert [(s["wav_start"], s["sample_index"], s["n"]) for s in m["segments"]] == [
        (0, 0, 384),
        (384, 640, 384),
        (768, 2560, 128),
    ]
    with pytest.raises(FileExistsError):
        Recorder(tmp_path / "g")


def test_eversion_events(tmp_path):
    sig = _signals(m=3, t=128 * 4)
    rec = Recorder(tmp_path / "e", flush_interval=10)
    for p in _packets(sig, P.SampleFormat.S16, n=4):
        rec.write_packet(p)
    ev = rec.mark_eversion(1)
    assert ev["wav_sample"] == 512 and ev["mic"] == 1
    with pytest.raises(ValueError, match="channel index"):
        rec.mark_eversion(7)
    rec.close()
    f = tmp_path / "t.csv"
    f.write_text("mic,time_s\n2, 0.001  # comment\n\n0 0\n")
    assert parse_eversion_file(f) == [(2, 0.001), (0, 0.0)]
    meta = add_eversion_events(tmp_path / "e", parse_eversion_file(f))
    assert [e["mic"] for e in meta["eversion_events"]] == [0, 2, 1]
    f.write_text("1 2 3\n0 1\n")
    with pytest.raises(ValueError, match="mic,time_s"):
        parse_eversion_file(f)


def test_wav_writer_header_valid_before_close(tmp_path):
    w = WavWriter(tmp_path / "a.wav", 2, FS, 1, 16)
    w.write(np.arange(20, dtype="<i2").reshape(10, 2))
    w.flush()
    x, fs, tag, bits = read_wav(tmp_path / "a.wav")
    assert x.shape == (10, 2) and (fs, tag, bits) == (FS, 1, 16)
    w.write(np.zeros((5, 2), "<i2"))  # appended but not flushed: header still says 10
    w._f.flush()
    with wave.open(str(tmp_path / "a.wav")) as wf:
        assert wf.getnframes() == 10
    w.close()
    with pytest.raises(ValueError, match="samples must be"):
        WavWriter(tmp_path / "b.wav", 2, FS, 1, 16).write(np.zeros((3, 3), "<i2"))


CHILD = textwrap.dedent(
    """
    import sys, time, numpy as np
    sys.path.insert(0, {root!r})
    from vinejax.hw.emulator import DeviceEmulator
    from vinejax.hw.serial_reader import SerialReader
    from vinejax.hw.recorder import Recorder, record_from_reader
    sig = np.random.default_rng(3).uniform(-0.8, 0.8, (5, 44100)).astype(np.float32)
    emu = DeviceEmulator(sig)
    emu.start()
    reader = SerialReader(emu.url).start()
    rec = Recorder({out!r}, flush_interval=0.05)
    print("started", flush=True)
    record_from_reader(reader, rec, seconds=60)
    """
)


def test_sigkill_keeps_everything_up_to_last_flush(tmp_path):
    out = tmp_path / "killed"
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD.format(root=str(ROOT), out=str(out))],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout.readline().strip() == "started"
        t_end = time.monotonic() + 15
        frames = 0
        while time.monotonic() < t_end and frames < 30000:
            time.sleep(0.05)
            try:
                frames = json.loads((out / "recording.json").read_text())["frames"]
            except (FileNotFoundError, json.JSONDecodeError, KeyError):
                pass
        time.sleep(0.13)  # kill at an arbitrary point between flushes
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(5)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    r = read_recording(out)
    assert not r.meta["complete"]
    assert r.signals.shape[1] == r.meta["frames"] >= 30000
    with wave.open(str(out / "audio.wav")) as w:  # standard reader, header as left on disk
        assert w.getnframes() >= r.meta["frames"] and w.getnchannels() == 5
    sig = np.random.default_rng(3).uniform(-0.8, 0.8, (5, 44100)).astype(np.float32)

    def expected(start, n):
        x = sig[:, (start + np.arange(n)) % sig.shape[1]].T.astype(np.float64)
        return P.raw_to_float(P.float_to_raw(x, 1), 1).T

    np.testing.assert_array_equal(
        r.signals, _expected_from_segments(r.meta, expected, r.signals.shape[1])
    )


def test_end_to_end_emulator_reader_recorder(tmp_path):
    emu = DeviceEmulator(_signals(seed=4), sample_format=P.SampleFormat.S32, realtime=False)
    with emu, SerialReader(emu.url) as reader:
        rec = Recorder(tmp_path / "e2e", mics=np.eye(5, 2))
        record_from_reader(reader, rec, seconds=0.6)
        rec.close()
    r = read_recording(tmp_path / "e2e")
    assert r.signals.shape[1] >= 20000 and r.meta["gaps"] == []
    assert len(r.meta["segments"]) == 1
    want = emu.expected(r.meta["segments"][0]["sample_index"], r.signals.shape[1])
    np.testing.assert_array_equal(r.signals, want)
    assert r.meta["device_info"]["n_channels"] == 5
    assert r.meta["parser_stats"]["packets_lost"] == 0


def test_unplug_mid_recording_gap_recorded_nothing_else_lost(tmp_path):
    emu = DeviceEmulator(_signals(seed=5), faults=FaultSpec(disconnect=[(0.4, 0.3)]))
    with emu, SerialReader(emu.url, backoff=(0.02, 0.1)) as reader:
        rec = Recorder(tmp_path / "unplug")
        record_from_reader(reader, rec, seconds=1.3)
        rec.close()
    r = read_recording(tmp_path / "unplug")
    gaps = r.meta["gaps"]
    assert len(gaps) == 1 and gaps[0]["reason"] == "disconnect" and not gaps[0]["estimated"]
    assert 0.25 * FS < gaps[0]["missing_samples"] < 0.6 * FS
    kinds = [e["kind"] for e in r.meta["link_events"]]
    assert "disconnected" in kinds and "reconnected" in kinds
    np.testing.assert_array_equal(
        r.signals, _expected_from_segments(r.meta, emu.expected, r.signals.shape[1])
    )


@pytest.mark.parametrize(
    "sidecar, match",
    [
        ("[1, 2]", "JSON object"),
        ("3", "JSON object"),
        ("{not json", "not valid JSON"),
        ('{"format": "%s", "wav": 5}', "'wav' must name a file"),
        ('{"format": "%s", "wav": "../x.wav"}', "'wav' must name a file"),
        ('{"format": "%s", "n_channels": -1}', "'n_channels'"),
        ('{"format": "%s", "n_channels": 2, "frames": [1]}', "'frames'"),
        ('{"format": "%s", "n_channels": 2, "frames": NaN}', "'frames'"),
    ],
)
def test_read_recording_refuses_malformed_sidecars(tmp_path, sidecar, match):
    from vinejax.hw.recorder import SIDECAR_FORMAT, SIDECAR_NAME

    text = sidecar % SIDECAR_FORMAT if "%s" in sidecar else sidecar
    (tmp_path / SIDECAR_NAME).write_text(text)
    with pytest.raises(ValueError, match=match):
        read_recording(tmp_path)
