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
"""

from __future__ import annotations

import os
import struct
from pathlib import Path
from typing import NamedTuple

import numpy as np

__all__ = [
    "PCM",
    "FLOAT",
    "UnsupportedWav",
    "TruncatedWavWarning",
    "WavData",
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
    data = Path(path).read_bytes()
    if len(data) < 12 or data[:4] != b"RIFF" or data[8:12] != b"WAVE":
        raise ValueError(f"{path} is not a RIFF/WAVE file")
    pos, fmt = 12, None
    while pos + 8 <= len(data):
        cid, size = data[pos : pos + 4], struct.unpack_from("<I", data, pos + 4)[0]
        body = pos + 8
        if cid == b"fmt ":
            if size < 16 or body + 16 > len(data):
                raise ValueError(f"{path}: truncated fmt chunk")
            tag, nch, fs, _, align, bits = struct.unpack_from("<HHIIHH", data, body)
            if tag == _EXTENSIBLE and size >= 40:  # sub-format GUID starts with the tag
                tag = struct.unpack_from("<H", data, body + 24)[0]
            fmt = (tag, nch, fs, align, bits)
        elif cid == b"data":
            if fmt is None:
                raise ValueError(f"{path}: data chunk before fmt chunk")
            samples, fs = _decode(path, data, body, size, *fmt)
            align = fmt[3]
            declared = None if size in _UNKNOWN_SIZES else size // align
            missing = 0 if declared is None else max(0, declared - samples.shape[0])
            return WavData(samples, fs, fmt[0], fmt[4], declared, missing)
        pos = body + size + (size & 1)
    raise ValueError(f"{path}: no data chunk")


def _decode(path, data: bytes, body: int, size: int, tag, nch, fs, align, bits):
    dtype = _DTYPES.get((tag, bits))
    if dtype is None and (tag, bits) != (PCM, 24):
        raise UnsupportedWav(f"{path}: unsupported WAV encoding tag={tag} bits={bits}")
    if nch < 1 or fs < 1 or align != nch * ((bits + 7) // 8):
        raise UnsupportedWav(f"{path}: unusual WAV layout (channels={nch}, align={align})")
    n = min(size, len(data) - body) // align
    if dtype is None:  # 24-bit PCM
        raw = np.frombuffer(data, dtype=np.uint8, count=n * align, offset=body).reshape(-1, 3)
        x = np.zeros((raw.shape[0], 4), np.uint8)
        x[:, 1:] = raw  # little-endian: low byte 0, the 24 bits on top
        return x.view("<i4").reshape(n, nch), fs
    return np.frombuffer(data, dtype=dtype, count=n * nch, offset=body).reshape(n, nch), fs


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
