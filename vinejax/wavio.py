"""Multichannel WAV reading without SciPy's import cost (numpy only).

``scipy.io.wavfile`` pulls in ``scipy.sparse`` (~0.3 s at start-up), which is a
tenth of what ``vinejax localize`` may spend on a whole recording. This reader
handles the encodings recorders write — PCM 8/16/24/32-bit and IEEE float
32/64-bit, plain or WAVE_FORMAT_EXTENSIBLE — and tolerates a truncated file
(a recorder killed mid-write): the data size is the smaller of the header's and
what the file holds, rounded down to whole frames, and :func:`read_wav_info`
says how many frames the header promised, so a caller can report what is
missing. Anything else raises :class:`UnsupportedWav` so callers can fall back
to SciPy.

:func:`open_wav` reads only the header and then blocks of samples on request
(:class:`WavStream`), so a recording of hours is localized in bounded memory.
"""

from __future__ import annotations

import os
import struct
from typing import NamedTuple

import numpy as np

__all__ = [
    "PCM",
    "FLOAT",
    "UnsupportedWav",
    "TruncatedWavWarning",
    "WavData",
    "WavStream",
    "open_wav",
    "read_wav",
    "read_wav_info",
    "wav_to_float",
]

#: WAV format tags
PCM, FLOAT = 1, 3
_EXTENSIBLE = 0xFFFE
#: data-chunk sizes that streaming writers leave when they never learn the size
_UNKNOWN_SIZES = (0, 0xFFFFFFFF)

_DTYPES = {
    (PCM, 8): "u1",
    (PCM, 16): "<i2",
    (PCM, 32): "<i4",
    (FLOAT, 32): "<f4",
    (FLOAT, 64): "<f8",
}


class UnsupportedWav(ValueError):
    """A RIFF/WAVE file whose encoding this reader does not decode (SciPy may)."""


class TruncatedWavWarning(UserWarning):
    """A WAV file holds fewer samples than its header says (e.g. a copy cut short)."""


class WavData(NamedTuple):
    """What :func:`read_wav_info` read.

    Attributes:
      samples: ``(T, M)`` in the file's type (see :func:`read_wav`).
      fs: sample rate (Hz).
      format_tag: :data:`PCM` or :data:`FLOAT` (the sub-format of an extensible file).
      bits: bits per sample.
      declared_frames: frames the data chunk's header promises, or None when the
        size field is a streaming placeholder (0 or 0xFFFFFFFF).
      missing_frames: ``declared_frames - T`` when the file is shorter than its
        header (a trailing partial frame counts as missing), else 0.
    """

    samples: np.ndarray
    fs: int
    format_tag: int
    bits: int
    declared_frames: int | None
    missing_frames: int


def read_wav(path: str | os.PathLike) -> tuple[np.ndarray, int, int, int]:
    """Read a WAV file (:func:`read_wav_info` also says whether it is truncated).

    Args:
      path: file path.

    Returns:
      ``(samples (T, M), sample rate (Hz), format tag, bits per sample)``. Samples
      keep the file's type: uint8 (8-bit PCM, offset binary), int16, int32 (32-bit
      PCM, and 24-bit PCM left-justified in int32 like SciPy), float32 or float64.

    Raises:
      FileNotFoundError: no such file.
      UnsupportedWav: a WAVE file in an encoding not listed above.
      ValueError: not a RIFF/WAVE file, or no fmt/data chunk.
    """
    return read_wav_info(path)[:4]


def read_wav_info(path: str | os.PathLike) -> WavData:
    """Read a WAV file and how many frames its header promised (see :class:`WavData`).

    Raises the same errors as :func:`read_wav`.
    """
    with open_wav(path) as w:
        samples = w.read_raw(0, w.frames)
        return WavData(samples, w.fs, w.format_tag, w.bits, w.declared_frames, w.missing_frames)


def open_wav(path: str | os.PathLike) -> WavStream:
    """Open a WAV file for reading blocks of samples (the header only is read now).

    Raises the same errors as :func:`read_wav`; a directory raises IsADirectoryError.
    """
    return WavStream(path)


class WavStream:
    """A WAV file read block by block: memory holds one block, never the recording.

    ``read_block`` uses ``os.pread`` (no shared file position), so several threads may
    read one stream at once. A context manager; :meth:`close` releases the file.

    Attributes:
      path: the file.
      fs: sample rate (Hz).
      channels: ``M``.
      frames: sample frames ``T`` the file holds (whole frames of a truncated file; at
        most ``limit`` of :meth:`head`).
      format_tag, bits, declared_frames, missing_frames: as in :class:`WavData`.
      shape: ``(M, T)``, the shape of the recording channels-first (as
        :func:`vinejax.localize` takes it).
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = os.fspath(path)
        self._fh = open(self.path, "rb")  # noqa: SIM115 - closed by close() / __exit__
        try:
            self._parse()
        except BaseException:
            self._fh.close()
            raise

    def _parse(self) -> None:
        path, fh = self.path, self._fh
        length = os.fstat(fh.fileno()).st_size
        head = fh.read(12)
        if len(head) < 12 or head[:4] != b"RIFF" or head[8:12] != b"WAVE":
            raise ValueError(f"{path} is not a RIFF/WAVE file")
        pos, fmt = 12, None
        while pos + 8 <= length:
            fh.seek(pos)
            cid, size = fh.read(4), struct.unpack("<I", fh.read(4))[0]
            body = pos + 8
            if cid == b"fmt ":
                raw = fh.read(min(size, 40))
                if size < 16 or len(raw) < 16:
                    raise ValueError(f"{path}: truncated fmt chunk")
                tag, nch, fs, _, align, bits = struct.unpack_from("<HHIIHH", raw, 0)
                if tag == _EXTENSIBLE and size >= 40 and len(raw) >= 26:
                    tag = struct.unpack_from("<H", raw, 24)[0]  # sub-format GUID's first field
                fmt = (tag, nch, fs, align, bits)
            elif cid == b"data":
                if fmt is None:
                    raise ValueError(f"{path}: data chunk before fmt chunk")
                tag, nch, fs, align, bits = fmt
                dtype = _DTYPES.get((tag, bits))
                if dtype is None and (tag, bits) != (PCM, 24):
                    raise UnsupportedWav(f"{path}: unsupported WAV encoding tag={tag} bits={bits}")
                if nch < 1 or fs < 1 or align != nch * ((bits + 7) // 8):
                    raise UnsupportedWav(
                        f"{path}: unusual WAV layout (channels={nch}, align={align})"
                    )
                self.fs, self.channels, self.format_tag, self.bits = fs, nch, tag, bits
                self._dtype, self._align, self._offset = dtype, align, body
                self.frames = min(size, length - body) // align
                self.declared_frames = None if size in _UNKNOWN_SIZES else size // align
                self.missing_frames = (
                    0
                    if self.declared_frames is None
                    else max(0, self.declared_frames - self.frames)
                )
                return
            pos = body + size + (size & 1)
        raise ValueError(f"{path}: no data chunk")

    @property
    def shape(self) -> tuple[int, int]:
        return (self.channels, self.frames)

    def head(self, frames: int) -> WavStream:
        """This stream limited to its first ``frames`` sample frames (the same file)."""
        out = object.__new__(WavStream)
        out.__dict__.update(self.__dict__)
        out.frames = max(0, min(int(frames), self.frames))
        return out

    def read_raw(self, start: int, stop: int) -> np.ndarray:
        """Samples ``start:stop`` as ``(stop - start, M)`` in the file's type (see
        :func:`read_wav`); the range is clipped to the file."""
        start = max(0, min(int(start), self.frames))
        n = max(0, min(int(stop), self.frames) - start)
        raw = os.pread(self._fh.fileno(), n * self._align, self._offset + start * self._align)
        n = len(raw) // self._align  # the file shrank under us: whole frames only
        if self._dtype is None:  # 24-bit PCM
            b = np.frombuffer(raw, dtype=np.uint8, count=n * self._align).reshape(-1, 3)
            x = np.zeros((b.shape[0], 4), np.uint8)
            x[:, 1:] = b  # little-endian: low byte 0, the 24 bits on top
            return x.view("<i4").reshape(n, self.channels)
        return np.frombuffer(raw, dtype=self._dtype, count=n * self.channels).reshape(
            n, self.channels
        )

    def read_frames(self, starts, frame: int, out: np.ndarray | None = None, channels=None):
        """Frames of ``frame`` samples starting at ``starts``, ``(L, M', frame)`` float32
        (:func:`wav_to_float`'s values), cut straight from the file's samples.

        One read covers all the frames (``starts`` sorted and no further apart than a
        frame each, e.g. a batch of consecutive frames); the samples are converted
        once, into ``out`` when given (``(L, M', frame)`` float32).

        Args:
          starts: ``(L,)`` first sample of each frame, each in ``[0, T - frame]``.
          frame: samples per frame.
          out: where to write (default a new array).
          channels: the channels to take (default all ``M``).

        Raises:
          ValueError: a frame outside the file.
        """
        s = np.asarray(starts, dtype=np.int64)
        frame = int(frame)
        cols = slice(None) if channels is None else np.asarray(channels)
        m = self.channels if channels is None else cols.size
        if out is None:
            out = np.empty((s.size, m, frame), np.float32)
        if s.size == 0:
            return out
        lo, hi = int(s.min()), int(s.max()) + frame
        if lo < 0 or hi > self.frames:
            raise ValueError(
                f"frames {lo}:{hi} lie outside the {self.frames} samples of {self.path}"
            )
        raw = self.read_raw(lo, hi)
        if raw.shape[0] < hi - lo:
            raise ValueError(
                f"{self.path} holds fewer samples than its size said (read {raw.shape[0]})"
            )
        if np.all(s[1:] - s[:-1] == frame) and s[0] == lo:  # back-to-back frames: a reshape
            view = raw.reshape(s.size, frame, self.channels).transpose(0, 2, 1)
        else:
            view = np.lib.stride_tricks.sliding_window_view(raw, frame, axis=0)[s - lo]
        return _float_into(view[:, cols], out)

    def read_block(self, start: int, stop: int) -> np.ndarray:
        """Samples ``start:stop`` channels-first, ``(M, stop - start)`` float32 at full
        scale +-1 (:func:`wav_to_float`); the range is clipped to the file."""
        return wav_to_float(self.read_raw(start, stop)).T

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        """The whole recording, ``(M, T)`` float32 (for callers that want an array): the
        samples converted channels-first in one pass, in blocks of :data:`_BLOCK`
        samples that stay in the cache (a minute of 5 channels at 44.1 kHz: ~22 ms,
        against ~53 ms converting then transposing)."""
        raw = self.read_raw(0, self.frames)
        x = np.empty((self.channels, raw.shape[0]), np.float32)
        for a in range(0, raw.shape[0], _BLOCK):
            _float_into(raw[a : a + _BLOCK].T, x[:, a : a + _BLOCK])
        return x if dtype is None else x.astype(dtype, copy=False)

    def close(self) -> None:
        """Close the file (shared with the streams :meth:`head` made from this one)."""
        self._fh.close()

    def __enter__(self) -> WavStream:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


#: samples per block of :meth:`WavStream.__array__`'s conversion
_BLOCK = 65536


def _float_into(view: np.ndarray, out: np.ndarray) -> np.ndarray:
    """:func:`wav_to_float` of ``view`` written into ``out`` (float32, ``view``'s shape)
    in one pass; returns ``out``."""
    if view.dtype.kind == "i":  # float32(x) * 2**-(bits - 1), as wav_to_float
        scale = np.float32(2.0 ** -(8 * view.dtype.itemsize - 1))
        return np.multiply(view, scale, out=out, dtype=np.float32, casting="unsafe")
    out[...] = view  # exact for 8-bit (and float)
    if view.dtype.kind == "u":
        out -= np.float32(128.0)
        out *= np.float32(1 / 128)
    return out


def wav_to_float(x: np.ndarray) -> np.ndarray:
    """WAV samples -> float32 at full scale +-1.

    uint8 ``(x - 128) / 128``, int16 ``/ 2**15``, int32 ``/ 2**31``, float as is.
    """
    if x.dtype.kind == "f":
        return x.astype(np.float32)
    if x.dtype.kind == "u":
        return (x.astype(np.float32) - 128.0) * np.float32(1 / 128)
    scale = np.float32(2.0 ** -(8 * x.dtype.itemsize - 1))
    return x.astype(np.float32) * scale
