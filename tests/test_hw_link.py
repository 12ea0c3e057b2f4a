"""Serial reader <-> device emulator over a pseudo-terminal and TCP: bit-exact
samples, injected faults all counted, exclusive open, unplug -> reconnect."""

from __future__ import annotations

import sys
import time

import numpy as np
import pytest
import serial

from vinejax.hw import protocol as P
from vinejax.hw.emulator import ArraySource, DeviceEmulator, FaultSpec
from vinejax.hw.serial_reader import ReaderEvent, SerialReader, find_teensy_ports

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="pty/POSIX only")

FS = 44100


def _signals(m=5, t=FS, seed=0):
    return np.random.default_rng(seed).uniform(-0.8, 0.8, (m, t)).astype(np.float32)


def _collect(reader, seconds, *, until=None):
    pkts, events = [], []
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        it = reader.get(0.05)
        if isinstance(it, P.Packet):
            pkts.append(it)
            if until is not None and until(pkts):
                break
        elif isinstance(it, ReaderEvent):
            events.append(it)
    return pkts, events


@pytest.mark.parametrize("transport", ["pty", "tcp"])
@pytest.mark.parametrize("fmt", [P.SampleFormat.S16, P.SampleFormat.S32])
def test_stream_is_bit_exact(transport, fmt):
    emu = DeviceEmulator(_signals(), transport=transport, sample_format=fmt, realtime=False)
    with emu, SerialReader(emu.url) as reader:
        pkts, _ = _collect(reader, 5.0, until=lambda p: sum(q.is_audio for q in p) >= 200)
    audio = [p for p in pkts if p.is_audio]
    assert len(audio) >= 200
    assert reader.parser.stats.packets_lost == 0 and reader.parser.stats.bytes_skipped == 0
    assert any(p.msg_type == P.MsgType.INFO for p in pkts)
    assert reader.parser.last_info["n_channels"] == 5
    idx = [p.sample_index for p in audio]
    assert idx == list(range(idx[0], idx[0] + 128 * len(idx), 128))
    got = np.concatenate([p.samples() for p in audio]).T
    np.testing.assert_array_equal(got, emu.expected(idx[0], got.shape[1]))


def test_injected_faults_are_all_counted():
    faults = FaultSpec(drop=0.03, corrupt=0.03, truncate=0.03, garbage=0.03, device_drop=0.03)
    emu = DeviceEmulator(_signals(seed=1), faults=faults, realtime=False, max_blocks=600)
    with emu, SerialReader(emu.url) as reader:
        assert emu.done.wait(10.0)
        time.sleep(0.1)
        pkts, _ = _collect(reader, 0.3)
    log, st = emu.log, reader.parser.stats
    audio = [p for p in pkts if p.is_audio]
    lost_link = len(log.link_dropped) + len(log.corrupted) + len(log.truncated)
    assert lost_link > 0 and log.device_dropped and log.garbage_bytes > 0
    # losses after the last received packet cannot be seen; everything else is counted
    last_seq = max(p.seq for p in pkts)
    seen_link = sum(s <= last_seq for s in log.link_dropped + log.corrupted + log.truncated)
    assert st.packets_lost == seen_link
    # samples: every device drop and every link-lost (audio) packet inside the received span
    lo, hi = audio[0].sample_index, audio[-1].sample_index
    dev = sum(lo < i < hi for i in log.device_dropped)
    first_seq = min(p.seq for p in audio)
    link_in_span = sum(
        first_seq < s < last_seq for s in log.link_dropped + log.corrupted + log.truncated
    )
    assert st.samples_lost == 128 * (dev + link_in_span)
    # device-side drops are told apart unless a link loss hides them in the same gap
    assert 0 < st.device_samples_lost <= 128 * dev
    assert st.bad_crc + st.bad_header >= len(log.corrupted) + len(log.truncated) - 1
    for p in audio:  # what came through is exact
        np.testing.assert_array_equal(p.samples().T, emu.expected(p.sample_index, 128))


def test_exclusive_open_refuses_second_reader():
    emu = DeviceEmulator(_signals(), realtime=False)
    with emu, SerialReader(emu.url):
        with pytest.raises(serial.SerialException):
            SerialReader(emu.url).start()


def test_missing_port_errors():
    with pytest.raises(serial.SerialException):
        SerialReader("/nonexistent/ttyACM9").start()
    assert isinstance(find_teensy_ports(), list)


def test_array_source_and_faultspec_parse():
    src = ArraySource(np.arange(10, dtype=np.float32).reshape(2, 5))
    np.testing.assert_array_equal(src(3, 4), [[3, 4, 0, 1], [8, 9, 5, 6]])
    f = FaultSpec.parse("drop=0.1, devdrop=0.2,disconnect=2:0.5,disconnect=4,reboot,seed=7")
    assert (f.drop, f.device_drop, f.disconnect, f.reboot, f.seed) == (
        0.1,
        0.2,
        [(2.0, 0.5), (4.0, 1.0)],
        True,
        7,
    )
    with pytest.raises(ValueError, match="unknown key"):
        FaultSpec.parse("explode=1")
    with pytest.raises(ValueError, match="probabilities"):
        FaultSpec.parse("drop=2")


@pytest.mark.parametrize("transport", ["pty", "tcp"])
def test_unplug_reconnect_reports_gap(transport):
    faults = FaultSpec(disconnect=[(0.4, 0.3)])
    emu = DeviceEmulator(_signals(seed=2), transport=transport, faults=faults)
    with emu, SerialReader(emu.url, backoff=(0.02, 0.1)) as reader:
        pkts, events = _collect(reader, 1.3)
    kinds = [e.kind for e in events]
    assert "disconnected" in kinds and "reconnected" in kinds
    assert reader.stats.reconnects == 1
    audio = [p for p in pkts if p.is_audio]
    idx = np.array([p.sample_index for p in audio])
    jumps = np.flatnonzero(np.diff(idx) != 128)
    assert len(jumps) == 1  # exactly one gap: the unplug
    gap = idx[jumps[0] + 1] - idx[jumps[0]] - 128
    assert 0.25 * FS < gap < 0.6 * FS
    for p in audio:
        np.testing.assert_array_equal(p.samples().T, emu.expected(p.sample_index, 128))
    assert reader.parser.stats.packets_lost == 0
