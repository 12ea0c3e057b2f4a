"""The firmware sketch compiled on the host against minimal Teensy/Audio stand-ins
(hw/test/mock): its packets parse, samples are bit-exact and in channel order, and a
stalled host makes it drop whole blocks (counted, DISCONT) instead of misaligning."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from vinejax.hw import protocol as P

ROOT = Path(__file__).resolve().parents[1]


def _build(tmp_path, channels):
    cxx = shutil.which("g++") or shutil.which("c++")
    if cxx is None:
        pytest.skip("no C++ compiler")
    exe = tmp_path / f"fw{channels}"
    subprocess.run(
        [cxx, "-std=gnu++17", "-Wall", "-Wextra", "-Werror", f"-DVJX_CHANNELS={channels}"]
        + ["-I", str(ROOT / "hw/test/mock"), "-I", str(ROOT / "hw/include")]
        + ["-I", str(ROOT / "hw/firmware/vinejax_teensy")]
        + [str(ROOT / "hw/test/mock/firmware_host.cpp"), "-o", str(exe)],
        check=True,
    )
    return exe


def _value(block, c, i):
    v = (block * 131 + c * 1009 + i * 7) & 0xFFFF
    return np.where(v >= 0x8000, v - 0x10000, v)


@pytest.mark.parametrize("channels", [5, 8])
def test_firmware_packets(tmp_path, channels):
    exe = _build(tmp_path, channels)
    out = subprocess.run([exe, "300", "50", "250"], capture_output=True, check=True).stdout
    parser = P.PacketParser()
    pkts = parser.feed(out)
    st = parser.stats
    assert st.bytes_skipped == 0 and st.bad_crc == 0 and st.packets_lost == 0
    info = [p for p in pkts if p.msg_type == P.MsgType.INFO]
    assert info[0].flags & P.Flag.STREAM_START and info[0].info()["n_channels"] == channels
    audio = [p for p in pkts if p.is_audio]
    assert pkts.index(info[0]) == 0
    # the host stalled for 200 blocks: the 128-block ring absorbed most, the rest dropped
    dropped = 300 - len(audio)
    assert 0 < dropped < 200 and st.device_drops == 1
    assert st.device_samples_lost == st.samples_lost == 128 * dropped
    i = np.arange(128)
    for p in audio:
        b = p.sample_index // 128
        want = np.stack([_value(b, c, i) for c in range(channels)], axis=1)
        np.testing.assert_array_equal(p.raw(), want)
        assert p.sample_rate == 44100 and p.sample_format == P.SampleFormat.S16
    flagged = [p for p in audio if p.flags & P.Flag.DISCONT]
    assert len(flagged) == 2  # the first packet of the stream and the one after the drop
