"""TMAP protocol: encoder/decoder round trips, exact float conversion, the C header
(compiled with gcc) against the Python parser byte for byte, loss accounting, frames."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from vinejax.hw import protocol as P

ROOT = Path(__file__).resolve().parents[1]


def _packets(n, *, nch=5, fmt=P.SampleFormat.S16, ns=128, seed=0, start_seq=0):
    rng = np.random.default_rng(seed)
    out, sig = [], []
    for k in range(n):
        x = rng.uniform(-1, 1, size=(ns, nch))
        raw = P.float_to_raw(x, fmt)
        sig.append(raw)
        out.append(
            P.encode_packet(
                P.encode_raw(raw, fmt),
                seq=start_seq + k,
                sample_index=k * ns,
                n_samples=ns,
                n_channels=nch,
                sample_format=fmt,
                flags=P.Flag.STREAM_START if k == 0 else 0,
            )
        )
    return out, sig


def test_crc_check_values():
    assert P.crc16_ccitt_false(b"123456789") == 0x29B1
    assert P.crc32(b"123456789") == 0xCBF43926


@pytest.mark.parametrize("fmt", list(P.SampleFormat))
def test_roundtrip_every_format(fmt):
    pkts, raws = _packets(4, fmt=fmt, nch=7, ns=64, seed=int(fmt))
    parser = P.PacketParser()
    got = parser.feed(b"".join(pkts))
    assert [p.seq for p in got] == [0, 1, 2, 3]
    for p, raw in zip(got, raws, strict=True):
        assert p.n_channels == 7 and p.n_samples == 64 and p.sample_format == fmt
        np.testing.assert_array_equal(p.raw(), raw)
    assert parser.stats.bytes_skipped == 0 and parser.stats.packets_lost == 0
    assert parser.stats.bytes_packets == sum(map(len, pkts))


def test_float_conversion_is_exact_and_documented():
    # S16: every code maps to v / 2**15 exactly and back
    codes = np.arange(-(2**15), 2**15, dtype=np.int16).reshape(-1, 1)
    f = P.raw_to_float(codes, P.SampleFormat.S16)
    assert f.dtype == np.float32
    np.testing.assert_array_equal(f.astype(np.float64), codes / 2.0**15)
    np.testing.assert_array_equal(P.float_to_raw(f, P.SampleFormat.S16), codes)
    # S32: 24-bit data left-justified; the low 8 (floating) bits never matter
    rng = np.random.default_rng(1)
    d24 = rng.integers(-(2**23), 2**23, size=(4096, 1), dtype=np.int64)
    word = ((d24 << 8) | rng.integers(0, 256, size=d24.shape)).astype(np.int32)
    f = P.raw_to_float(word, P.SampleFormat.S32)
    np.testing.assert_array_equal(f.astype(np.float64), d24 / 2.0**23)
    np.testing.assert_array_equal(P.float_to_raw(f, P.SampleFormat.S32) >> 8, d24)
    # S24 packed: sign extension of the 3-byte code
    b = P.encode_raw(d24.astype(np.int32), P.SampleFormat.S24)
    np.testing.assert_array_equal(P.decode_raw(b, P.SampleFormat.S24, 1), d24)
    # extreme codes
    ext = np.array([[-(2**23)], [2**23 - 1], [0], [-1]], dtype=np.int32)
    np.testing.assert_array_equal(
        P.decode_raw(P.encode_raw(ext, P.SampleFormat.S24), P.SampleFormat.S24, 1), ext
    )
    # clipping on the way in
    q = P.float_to_raw(np.array([[1.5, -1.5]]), P.SampleFormat.S16)
    assert q.tolist() == [[32767, -32768]]


def test_bad_arguments_raise_valueerror():
    with pytest.raises(ValueError, match="sample_format"):
        P.raw_to_float(np.zeros((1, 1)), 9)
    with pytest.raises(ValueError, match="AUDIO payload"):
        P.encode_packet(b"\0" * 10, n_samples=2, n_channels=5, sample_format=P.SampleFormat.S16)
    with pytest.raises(ValueError, match="whole number"):
        P.decode_raw(b"\0" * 7, P.SampleFormat.S16, 2)


def test_parser_counts_losses_and_resyncs():
    pkts, raws = _packets(12, seed=3)
    stream = bytearray()
    stream += b"\x00garbage TMAP nonsense"  # fake magic inside garbage
    for k, p in enumerate(pkts):
        if k == 3:
            continue  # link loss
        if k == 5:
            stream += p[:300]  # truncated (Teensy 120 ms write timeout)
            continue
        if k == 7:
            q = bytearray(p)
            q[100] ^= 0x10  # bit flip in the payload
            stream += q
            continue
        stream += p
    parser = P.PacketParser()
    got = []
    for i in range(0, len(stream), 97):  # arbitrary chunking
        got += parser.feed(stream[i : i + 97])
    got += parser.close()
    assert [p.seq for p in got] == [0, 1, 2, 4, 6, 8, 9, 10, 11]
    st = parser.stats
    assert st.seq_gaps == 3 and st.packets_lost == 3
    assert st.samples_lost == 3 * 128 and st.device_samples_lost == 0
    assert st.bad_crc >= 2 and st.bytes_skipped > 0
    assert st.bytes_in == st.bytes_packets + st.bytes_skipped
    for p in got:
        np.testing.assert_array_equal(p.raw(), raws[p.seq])


def test_parser_device_drop_duplicate_reorder_restart():
    enc = P.encode_audio
    blk = np.zeros((128, 5))
    s = [
        enc(blk, seq=0, sample_index=0, flags=P.Flag.STREAM_START),
        enc(blk, seq=1, sample_index=128),
        enc(blk, seq=2, sample_index=640, flags=P.Flag.DISCONT),  # device dropped 3 blocks
        enc(blk, seq=2, sample_index=640),  # duplicate
        enc(blk, seq=4, sample_index=896),  # seq 3 late ...
        enc(blk, seq=3, sample_index=768),  # ... arrives after 4: stale
        P.encode_info({"fs": 44100}, seq=5),
        enc(blk, seq=6, sample_index=1024),
        enc(blk, seq=0, sample_index=0, flags=P.Flag.STREAM_START),  # host reopen / reboot
        enc(blk, seq=1, sample_index=128),
    ]
    parser = P.PacketParser()
    got = parser.feed(b"".join(s))
    st = parser.stats
    assert [p.seq for p in got] == [0, 1, 2, 4, 5, 6, 0, 1]
    assert st.device_drops == 1 and st.device_samples_lost == 3 * 128
    assert st.duplicates == 1 and st.stale == 1
    assert st.seq_gaps == 1 and st.packets_lost == 1
    assert st.samples_lost == 3 * 128 + 128
    assert st.stream_starts == 2 and st.info_packets == 1
    assert parser.last_info == {"fs": 44100}


def test_seq_wraps_around():
    blk = np.zeros((8, 2))
    s = [P.encode_audio(blk, seq=(2**32 - 2 + k), sample_index=8 * k) for k in range(4)]
    parser = P.PacketParser()
    got = parser.feed(b"".join(s))
    assert len(got) == 4 and parser.stats.packets_lost == 0 and parser.stats.restarts == 0


def test_frame_assembler_hops_and_breaks_on_gaps():
    fa = P.FrameAssembler(frame_len=256, hop=128)
    x = np.arange(128 * 6 * 3, dtype=np.float32).reshape(-1, 3)
    frames = []
    for k in range(4):
        frames += fa.push(128 * k, x[128 * k : 128 * (k + 1)])
    assert [f.start_index for f in frames] == [0, 128, 256]
    np.testing.assert_array_equal(frames[1].data, x[128:384].T)
    assert frames[0].data.shape == (3, 256)
    # a gap: the partial frame is dropped, assembly restarts at the new index
    frames = fa.push(1000, x[:128]) + fa.push(1128, x[128:256])
    assert [f.start_index for f in frames] == [1000]
    assert fa.frames_broken == 1


# --------------------------------------------------------------------- C header


@pytest.fixture(scope="module")
def tmap_cli(tmp_path_factory):
    cc = shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        pytest.skip("no C compiler")
    exe = tmp_path_factory.mktemp("c") / "tmap_pack_cli"
    subprocess.run(
        [cc, "-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O2"]
        + ["-I", str(ROOT / "hw/include"), str(ROOT / "hw/test/tmap_pack_cli.c"), "-o", str(exe)],
        check=True,
    )
    return exe


def test_c_crc_check_values(tmap_cli):
    out = subprocess.run([tmap_cli, "check"], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["crc16", "29B1", "crc32", "CBF43926", "crc32_chained", "CBF43926"]


def test_c_packets_match_python_byte_for_byte(tmap_cli):
    rng = np.random.default_rng(7)
    lines, expected, raws = [], [], []
    for k in range(40):
        mt = [P.MsgType.AUDIO] * 5 + [P.MsgType.INFO, P.MsgType.LOG]
        msg_type = int(mt[k % len(mt)])
        fmt = int(rng.integers(1, 5))
        nch = int(rng.integers(1, 9))
        ns = int(rng.choice([0, 1, 17, 128, 255]))
        seq = int(rng.integers(0, 2**32))
        sidx = int(rng.integers(0, 2**63)) * 2 + int(rng.integers(0, 2))
        t_us = int(rng.integers(0, 2**32))
        fs = int(rng.choice([44100, 48000, 2**32 - 1]))
        flags = int(rng.integers(0, 256))
        if msg_type == P.MsgType.AUDIO:
            payload = rng.integers(0, 256, ns * nch * P.BYTES_PER_SAMPLE[fmt], dtype=np.uint8)
        else:
            payload = rng.integers(0, 256, int(rng.integers(0, 300)), dtype=np.uint8)
            ns, nch, fmt = 0, 0, 0
        payload = payload.tobytes()
        hexp = payload.hex() or "-"
        lines.append(f"{msg_type} {flags} {seq} {sidx} {t_us} {fs} {ns} {nch} {fmt} {hexp}")
        expected.append(
            P.encode_packet(
                payload,
                msg_type=msg_type,
                flags=flags,
                seq=seq,
                sample_index=sidx,
                t_us=t_us,
                sample_rate=fs,
                n_samples=ns,
                n_channels=nch,
                sample_format=fmt,
            )
        )
        raws.append((payload, msg_type, flags, seq, sidx, t_us, fs, ns, nch, fmt))
    res = subprocess.run(
        [tmap_cli], input=("\n".join(lines) + "\n").encode(), capture_output=True, check=True
    )
    assert res.stdout == b"".join(expected)
    # and the parser decodes every field of the C packets
    got = []
    for i, blob in enumerate(expected):
        parser = P.PacketParser()  # one parser each: fields are random, not a continuous stream
        pk = parser.feed(res.stdout[sum(map(len, expected[:i])) :][: len(blob)])
        assert len(pk) == 1, parser.stats
        got.append(pk[0])
    for p, (payload, mt, fl, seq, sidx, tus, fs, ns, nch, fmt) in zip(got, raws, strict=True):
        assert (p.msg_type, p.flags, p.seq, p.sample_index, p.t_us, p.sample_rate) == (
            mt,
            fl,
            seq,
            sidx,
            tus,
            fs,
        )
        assert (p.n_samples, p.n_channels, p.sample_format, p.payload) == (ns, nch, fmt, payload)


def test_c_rejects_inconsistent_audio_header(tmap_cli):
    res = subprocess.run(
        [tmap_cli], input=b"1 0 0 0 0 44100 128 5 1 0011\n", capture_output=True, check=False
    )
    assert res.returncode == 3 and res.stdout == b""
