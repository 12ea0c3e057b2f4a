"""numpy WAV reader vs scipy.io.wavfile on every encoding it handles."""

import struct

import numpy as np
import pytest
from scipy.io import wavfile

from vinejax.wavio import UnsupportedWav, read_wav, wav_to_float

FS = 16000


def _signal(dtype, n=257, m=3):
    rng = np.random.default_rng(1)
    x = rng.uniform(-0.9, 0.9, (n, m))
    if np.dtype(dtype).kind == "f":
        return x.astype(dtype)
    if np.dtype(dtype) == np.uint8:
        return np.round(x * 127 + 128).astype(np.uint8)
    return np.round(x * np.iinfo(dtype).max).astype(dtype)


def _riff(fmt_body: bytes, data: bytes, extra: bytes = b"") -> bytes:
    chunks = b"fmt " + struct.pack("<I", len(fmt_body)) + fmt_body + extra
    chunks += b"data" + struct.pack("<I", len(data)) + data
    return b"RIFF" + struct.pack("<I", 4 + len(chunks)) + b"WAVE" + chunks


@pytest.mark.parametrize("dtype", [np.uint8, np.int16, np.int32, np.float32, np.float64])
def test_matches_scipy(tmp_path, dtype):
    x = _signal(dtype)
    wavfile.write(tmp_path / "a.wav", FS, x)
    got, fs, _, bits = read_wav(tmp_path / "a.wav")
    ref_fs, ref = wavfile.read(tmp_path / "a.wav")
    assert fs == ref_fs == FS and bits == 8 * np.dtype(dtype).itemsize
    assert got.dtype == ref.dtype
    np.testing.assert_array_equal(got, ref)
    f = wav_to_float(got)
    assert f.dtype == np.float32 and np.all(np.abs(f) <= 1.0)
    if np.dtype(dtype).kind != "f":
        np.testing.assert_allclose(
            f,
            x.astype(np.float64) / 128 - 1
            if dtype == np.uint8
            else x / 2.0 ** (8 * np.dtype(dtype).itemsize - 1),
            atol=1e-6,
        )


def test_24_bit_extensible_and_odd_chunks(tmp_path):
    v = np.array([[0, -1], [8388607, -8388608], [12345, -54321]], dtype=np.int64)
    raw = b"".join(int(s).to_bytes(3, "little", signed=True) for s in v.ravel())
    guid = struct.pack("<H", 1) + b"\x00\x00\x00\x00\x10\x00\x80\x00\x00\xaa\x00\x38\x9b\x71"
    body = struct.pack("<HHIIHH", 0xFFFE, 2, FS, FS * 6, 6, 24)
    body += struct.pack("<HHI", 22, 24, 3) + guid
    # an odd-sized unknown chunk before the data (padded to even length)
    extra = b"LIST" + struct.pack("<I", 3) + b"abc\x00"
    (tmp_path / "b.wav").write_bytes(_riff(body, raw, extra))
    got, fs, tag, bits = read_wav(tmp_path / "b.wav")
    assert (fs, tag, bits) == (FS, 1, 24) and got.dtype == np.int32
    np.testing.assert_array_equal(got, v * 256)  # left-justified like scipy
    ref = wavfile.read(tmp_path / "b.wav")[1]
    np.testing.assert_array_equal(got, ref)


def test_truncated_file_keeps_whole_frames(tmp_path):
    x = _signal(np.int16, n=100, m=2)
    wavfile.write(tmp_path / "c.wav", FS, x)
    blob = (tmp_path / "c.wav").read_bytes()
    (tmp_path / "c.wav").write_bytes(blob[: len(blob) - 7])  # header still says 100 frames
    got, _, _, _ = read_wav(tmp_path / "c.wav")
    assert got.shape == (98, 2)
    np.testing.assert_array_equal(got, x[:98])


def test_bad_files(tmp_path):
    (tmp_path / "junk.wav").write_bytes(b"RIFF1234WAVEjunk")
    with pytest.raises(ValueError, match="no data chunk"):
        read_wav(tmp_path / "junk.wav")
    (tmp_path / "txt.wav").write_bytes(b"hello world, not audio")
    with pytest.raises(ValueError, match="not a RIFF/WAVE"):
        read_wav(tmp_path / "txt.wav")
    adpcm = struct.pack("<HHIIHH", 2, 1, FS, FS, 256, 4)  # MS ADPCM
    (tmp_path / "adpcm.wav").write_bytes(_riff(adpcm, b"\x00" * 256))
    with pytest.raises(UnsupportedWav, match="tag=2"):
        read_wav(tmp_path / "adpcm.wav")
    nofmt = b"RIFF" + struct.pack("<I", 12) + b"WAVE" + b"data" + struct.pack("<I", 0)
    (tmp_path / "nofmt.wav").write_bytes(nofmt)
    with pytest.raises(ValueError, match="before fmt"):
        read_wav(tmp_path / "nofmt.wav")
    with pytest.raises(FileNotFoundError):
        read_wav(tmp_path / "missing.wav")


def test_stream_reads_blocks_as_read_wav(tmp_path):
    """open_wav reads the header, then any block on request (issue 14), the same samples
    as read_wav for every encoding, from several threads at once."""
    from concurrent.futures import ThreadPoolExecutor

    from vinejax.wavio import open_wav

    for dtype in (np.uint8, np.int16, np.int32, np.float32, np.float64):
        x = _signal(dtype, n=1001)
        wavfile.write(tmp_path / "s.wav", FS, x)
        full, fs, tag, bits = read_wav(tmp_path / "s.wav")
        with open_wav(tmp_path / "s.wav") as w:
            assert (w.fs, w.format_tag, w.bits, w.shape) == (fs, tag, bits, (3, 1001))
            np.testing.assert_array_equal(w.read_raw(0, 1001), full)
            spans = [(a, a + 97) for a in range(0, 1001, 61)]
            with ThreadPoolExecutor(4) as ex:
                blocks = list(ex.map(lambda s: w.read_block(*s), spans))
            for (a, b), blk in zip(spans, blocks, strict=True):
                assert blk.dtype == np.float32 and blk.shape == (3, min(b, 1001) - a)
                np.testing.assert_array_equal(blk, wav_to_float(full[a:b]).T)
            h = w.head(500)
            assert h.shape == (3, 500) and h.read_block(450, 600).shape == (3, 50)
            np.testing.assert_array_equal(np.asarray(h), wav_to_float(full[:500]).T)
            assert w.read_block(990, 2000).shape == (3, 11)  # clipped to the file
            ref = wav_to_float(full).T  # frames cut from the file = frames of the floats
            for starts, chans in (([0, 50, 100], None), ([7, 9, 400, 401], [2, 0]), ([3], None)):
                got = w.read_frames(starts, 50, channels=chans)
                want = np.stack([ref[:, a : a + 50] for a in starts])
                np.testing.assert_array_equal(got, want if chans is None else want[:, chans])
            with pytest.raises(ValueError, match="outside the 1001 samples"):
                w.read_frames([960], 50)
    v = np.array([[0, -1], [8388607, -8388608], [12345, -54321]], dtype=np.int64)
    raw = b"".join(int(s).to_bytes(3, "little", signed=True) for s in v.ravel())
    (tmp_path / "b.wav").write_bytes(_riff(struct.pack("<HHIIHH", 1, 2, FS, FS * 6, 6, 24), raw))
    with open_wav(tmp_path / "b.wav") as w:
        np.testing.assert_array_equal(w.read_raw(1, 3), v[1:] * 256)


def test_stream_of_a_truncated_file_and_bad_files(tmp_path):
    from vinejax.wavio import open_wav

    x = _signal(np.int16, n=100, m=2)
    wavfile.write(tmp_path / "c.wav", FS, x)
    blob = (tmp_path / "c.wav").read_bytes()
    (tmp_path / "c.wav").write_bytes(blob[: len(blob) - 7])
    with open_wav(tmp_path / "c.wav") as w:
        assert (w.frames, w.declared_frames, w.missing_frames) == (98, 100, 2)
        np.testing.assert_array_equal(w.read_raw(90, 200), x[90:98])
    cut = _riff(struct.pack("<HHIIHH", 1, 1, FS, FS * 2, 2, 16), b"")[:30]  # fmt cut short
    (tmp_path / "cut.wav").write_bytes(cut)
    with pytest.raises(ValueError, match="truncated fmt chunk"):
        open_wav(tmp_path / "cut.wav")
    with pytest.raises(IsADirectoryError):
        open_wav(tmp_path)
    with pytest.raises(FileNotFoundError):
        open_wav(tmp_path / "missing.wav")


def test_stream_as_array_over_several_conversion_blocks(tmp_path):
    """np.asarray(WavStream) converts in blocks of 65536 samples: a recording of a few
    blocks and a ragged end gives read_wav's floats, channels first."""
    from vinejax.wavio import open_wav

    for dtype in (np.uint8, np.int16):
        x = _signal(dtype, n=140_001)
        wavfile.write(tmp_path / "long.wav", FS, x)
        full, _, _, _ = read_wav(tmp_path / "long.wav")
        with open_wav(tmp_path / "long.wav") as w:
            got = np.asarray(w)
        assert got.dtype == np.float32 and got.flags.c_contiguous
        np.testing.assert_array_equal(got, wav_to_float(full).T)
