"""TMAP v1: the wire protocol between the Teensy capture firmware and the host.

The byte layout is specified in ``hw/PROTOCOL.md`` and implemented for the
device in ``hw/include/tmap.h``; this module is the host side. It has no JAX
dependency (only numpy and the standard library).

A packet is a 40-byte little-endian header, a payload and a CRC-32::

    off size field          off size field
      0   4  magic "TMAP"    24   4  sample_rate (Hz)
      4   1  version (1)     28   4  payload_len (bytes)
      5   1  header_len (40) 32   2  n_samples (per channel)
      6   1  msg_type        34   1  n_channels
      7   1  flags           35   1  sample_format
      8   4  seq             36   2  reserved (0)
     12   8  sample_index    38   2  header_crc16 (CRC-16/CCITT-FALSE of bytes 0..37)
     20   4  t_us            40   L  payload, then u32 CRC-32 (zlib) of bytes 0..40+L-1

Float conversion (exact, documented in ``PROTOCOL.md``): S16 ``v / 2**15``;
S32 (24-bit data left-justified in 32 bits) ``(v >> 8) / 2**23`` (the 8 low,
possibly floating, bits are discarded); S24 (3 packed bytes) ``v / 2**23``;
F32 as is. Every integer code of 24 bits or less is exactly representable in
float32 and the divisions are by powers of two, so the conversion is exact and
invertible by :func:`float_to_raw`.

The parser (:class:`PacketParser`) never raises on bad bytes: it resynchronizes
on the magic, checks both CRCs, and counts what it skipped and what was lost in
:class:`ParserStats`.
"""

from __future__ import annotations

import binascii
import enum
import json
import struct
import zlib
from dataclasses import asdict, dataclass, field

import numpy as np

MAGIC = b"TMAP"
VERSION = 1
HEADER_LEN = 40
CRC_LEN = 4
#: Largest payload the parser accepts (bounds how long a false header can stall it).
MAX_PAYLOAD = 1 << 20
#: Samples per channel in one packet as sent by the firmware (one Audio-library block).
BLOCK_SAMPLES = 128

_HEADER = struct.Struct("<4sBBBBIQIIIHBBHH")
assert _HEADER.size == HEADER_LEN
_U32 = struct.Struct("<I")
_U32_MOD = 1 << 32
_U64_MOD = 1 << 64
#: A backward seq jump larger than this (packets) is taken as a device restart, not reordering.
REORDER_WINDOW = 1024


class MsgType(enum.IntEnum):
    """Packet type (header byte 6)."""

    AUDIO = 1
    INFO = 2  # JSON object (device configuration, counters)
    LOG = 3  # UTF-8 text


class Flag(enum.IntFlag):
    """Header flags (byte 7)."""

    DISCONT = 1  # the device lost samples just before this packet
    STREAM_START = 2  # first packet after boot or after the host opened the port
    CLIP = 4  # at least one sample in the payload is at full scale


class SampleFormat(enum.IntEnum):
    """Sample encoding of AUDIO payloads (byte 35)."""

    S16 = 1  # int16 little-endian, full scale 2**15
    S24 = 2  # 24-bit two's complement packed in 3 bytes, full scale 2**23
    S32 = 3  # int32 with 24-bit data left-justified (low 8 bits ignored), full scale 2**23
    F32 = 4  # IEEE float32, full scale 1.0


BYTES_PER_SAMPLE: dict[int, int] = {
    SampleFormat.S16: 2,
    SampleFormat.S24: 3,
    SampleFormat.S32: 4,
    SampleFormat.F32: 4,
}


def crc16_ccitt_false(data: bytes | bytearray | memoryview) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection); check("123456789") = 0x29B1."""
    return binascii.crc_hqx(data, 0xFFFF)


def crc32(data: bytes | bytearray | memoryview) -> int:
    """CRC-32/ISO-HDLC as in zlib; check("123456789") = 0xCBF43926."""
    return zlib.crc32(data) & 0xFFFFFFFF


def packet_length(payload_len: int) -> int:
    """Total bytes on the wire of a packet with ``payload_len`` payload bytes."""
    return HEADER_LEN + payload_len + CRC_LEN


@dataclass(frozen=True)
class Packet:
    """One decoded TMAP packet.

    ``sample_index`` is the device sample clock (samples per channel since
    boot, lost samples included) of the first sample in the payload.
    """

    msg_type: int
    flags: int
    seq: int
    sample_index: int
    t_us: int
    sample_rate: int
    n_samples: int
    n_channels: int
    sample_format: int
    payload: bytes
    #: host ``time.monotonic()`` when the chunk holding the packet's last byte was read
    host_time: float = field(default=0.0, compare=False)

    @property
    def is_audio(self) -> bool:
        return self.msg_type == MsgType.AUDIO

    @property
    def end_index(self) -> int:
        """Device sample index one past the last sample of this packet."""
        return self.sample_index + self.n_samples

    def raw(self) -> np.ndarray:
        """Integer samples as sent, shape (n_samples, n_channels) (float32 for F32)."""
        return decode_raw(self.payload, self.sample_format, self.n_channels)

    def samples(self) -> np.ndarray:
        """Samples as float32 full scale +-1, shape (n_samples, n_channels)."""
        return raw_to_float(self.raw(), self.sample_format)

    def info(self) -> dict:
        """The JSON object of an INFO packet ({} if it does not decode)."""
        try:
            obj = json.loads(self.payload.decode("utf-8"))
        except (UnicodeDecodeError, ValueError):
            return {}
        return obj if isinstance(obj, dict) else {}

    def text(self) -> str:
        """The text of a LOG packet (undecodable bytes replaced)."""
        return self.payload.decode("utf-8", errors="replace")


def check_format(sample_format: int) -> int:
    """The sample format as an int, or ValueError naming the valid ones."""
    if sample_format not in BYTES_PER_SAMPLE:
        raise ValueError(
            f"sample_format must be one of {[int(f) for f in SampleFormat]} "
            f"(S16, S24, S32, F32), got {sample_format!r}"
        )
    return int(sample_format)


def decode_raw(payload: bytes | memoryview, sample_format: int, n_channels: int) -> np.ndarray:
    """Payload bytes -> (n_samples, n_channels) int16/int32 codes (float32 for F32).

    For S32 the value returned is the full 32-bit word; S24 is sign-extended to int32.
    """
    fmt = check_format(sample_format)
    if n_channels < 1:
        raise ValueError(f"n_channels must be >= 1, got {n_channels}")
    b = np.frombuffer(payload, dtype=np.uint8)
    bps = BYTES_PER_SAMPLE[fmt]
    if b.size % (bps * n_channels):
        raise ValueError(
            f"payload of {b.size} bytes is not a whole number of {n_channels}-channel "
            f"{SampleFormat(fmt).name} frames"
        )
    if fmt == SampleFormat.S16:
        v = b.view("<i2").astype(np.int16)
    elif fmt == SampleFormat.S32:
        v = b.view("<i4").astype(np.int32)
    elif fmt == SampleFormat.F32:
        v = b.view("<f4").astype(np.float32)
    else:  # S24 packed little-endian
        t = b.reshape(-1, 3).astype(np.int32)
        u = t[:, 0] | (t[:, 1] << 8) | (t[:, 2] << 16)
        v = ((u ^ 0x800000) - 0x800000).astype(np.int32)
    return v.reshape(-1, n_channels)


def raw_to_float(raw: np.ndarray, sample_format: int) -> np.ndarray:
    """Integer codes -> float32 full scale +-1 (exact, see module docstring)."""
    fmt = check_format(sample_format)
    raw = np.asarray(raw)
    if fmt == SampleFormat.S16:
        return raw.astype(np.float32) * np.float32(2.0**-15)
    if fmt == SampleFormat.S32:
        return (raw.astype(np.int32) >> 8).astype(np.float32) * np.float32(2.0**-23)
    if fmt == SampleFormat.S24:
        return raw.astype(np.float32) * np.float32(2.0**-23)
    return raw.astype(np.float32)


def float_to_raw(x: np.ndarray, sample_format: int) -> np.ndarray:
    """float samples (full scale +-1) -> integer codes, rounding to nearest and clipping.

    S32 codes have their low 8 bits zero (24-bit data left-justified), so
    ``raw_to_float(float_to_raw(x, f), f)`` is ``x`` quantized to the format's grid.
    """
    fmt = check_format(sample_format)
    x = np.asarray(x, dtype=np.float64)
    if fmt == SampleFormat.F32:
        return x.astype(np.float32)
    if fmt == SampleFormat.S16:
        return np.clip(np.rint(x * 2.0**15), -(2**15), 2**15 - 1).astype(np.int16)
    q = np.clip(np.rint(x * 2.0**23), -(2**23), 2**23 - 1).astype(np.int32)
    if fmt == SampleFormat.S32:
        return (q << 8).astype(np.int32)
    return q


def encode_raw(raw: np.ndarray, sample_format: int) -> bytes:
    """(n_samples, n_channels) codes -> sample-major interleaved payload bytes."""
    fmt = check_format(sample_format)
    raw = np.asarray(raw)
    if raw.ndim != 2:
        raise ValueError(f"raw must be (n_samples, n_channels), got shape {raw.shape}")
    if fmt == SampleFormat.S16:
        return raw.astype("<i2").tobytes()
    if fmt == SampleFormat.S32:
        return raw.astype("<i4").tobytes()
    if fmt == SampleFormat.F32:
        return raw.astype("<f4").tobytes()
    v = raw.astype(np.int64).reshape(-1) & 0xFFFFFF
    out = np.empty((v.size, 3), dtype=np.uint8)
    out[:, 0] = v & 0xFF
    out[:, 1] = (v >> 8) & 0xFF
    out[:, 2] = (v >> 16) & 0xFF
    return out.tobytes()


def encode_packet(
    payload: bytes,
    *,
    msg_type: int = MsgType.AUDIO,
    flags: int = 0,
    seq: int = 0,
    sample_index: int = 0,
    t_us: int = 0,
    sample_rate: int = 44100,
    n_samples: int = 0,
    n_channels: int = 0,
    sample_format: int = 0,
) -> bytes:
    """Build one packet (header + payload + CRC-32) exactly as ``tmap.h`` does.

    Integer fields wrap to their width (seq and t_us mod 2**32, sample_index
    mod 2**64). For AUDIO, ``payload_len`` must equal
    ``n_samples * n_channels * bytes_per_sample``.
    """
    payload = bytes(payload)
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"payload must be <= {MAX_PAYLOAD} bytes, got {len(payload)}")
    if msg_type == MsgType.AUDIO:
        fmt = check_format(sample_format)
        need = n_samples * n_channels * BYTES_PER_SAMPLE[fmt]
        if len(payload) != need or n_channels < 1:
            raise ValueError(
                f"AUDIO payload must be n_samples*n_channels*bytes = {need} bytes "
                f"(n_samples={n_samples}, n_channels={n_channels}), got {len(payload)}"
            )
    head = _HEADER.pack(
        MAGIC,
        VERSION,
        HEADER_LEN,
        int(msg_type) & 0xFF,
        int(flags) & 0xFF,
        int(seq) % _U32_MOD,
        int(sample_index) % _U64_MOD,
        int(t_us) % _U32_MOD,
        int(sample_rate) % _U32_MOD,
        len(payload),
        int(n_samples) & 0xFFFF,
        int(n_channels) & 0xFF,
        int(sample_format) & 0xFF,
        0,
        0,
    )
    head = head[:38] + struct.pack("<H", crc16_ccitt_false(head[:38]))
    body = head + payload
    return body + _U32.pack(crc32(body))


def encode_audio(
    samples: np.ndarray,
    *,
    sample_format: int = SampleFormat.S16,
    seq: int = 0,
    sample_index: int = 0,
    sample_rate: int = 44100,
    flags: int = 0,
    t_us: int = 0,
) -> bytes:
    """Float samples (n_samples, n_channels), full scale +-1 -> one AUDIO packet."""
    samples = np.asarray(samples)
    if samples.ndim != 2:
        raise ValueError(f"samples must be (n_samples, n_channels), got shape {samples.shape}")
    raw = float_to_raw(samples, sample_format)
    return encode_packet(
        encode_raw(raw, sample_format),
        msg_type=MsgType.AUDIO,
        flags=flags,
        seq=seq,
        sample_index=sample_index,
        t_us=t_us,
        sample_rate=sample_rate,
        n_samples=samples.shape[0],
        n_channels=samples.shape[1],
        sample_format=sample_format,
    )


def encode_info(info: dict, *, seq: int = 0, sample_index: int = 0, flags: int = 0) -> bytes:
    """One INFO packet carrying ``info`` as compact JSON."""
    data = json.dumps(info, separators=(",", ":"), sort_keys=True).encode()
    return encode_packet(
        data, msg_type=MsgType.INFO, seq=seq, sample_index=sample_index, flags=flags
    )


@dataclass
class ParserStats:
    """Counters kept by :class:`PacketParser` (all cumulative).

    Invariant: ``bytes_in == bytes_packets + bytes_skipped + bytes still buffered``.
    ``samples_lost`` is the sum of forward jumps of ``sample_index`` between
    consecutive emitted AUDIO packets (link and device losses together);
    ``device_samples_lost`` is the part of it that happened while ``seq`` stayed
    contiguous, i.e. on the device.
    """

    bytes_in: int = 0
    bytes_packets: int = 0
    bytes_skipped: int = 0
    packets: int = 0
    audio_packets: int = 0
    info_packets: int = 0
    log_packets: int = 0
    bad_header: int = 0
    bad_crc: int = 0
    seq_gaps: int = 0
    packets_lost: int = 0
    samples_lost: int = 0
    device_drops: int = 0
    device_samples_lost: int = 0
    duplicates: int = 0
    stale: int = 0
    stream_starts: int = 0
    restarts: int = 0
    format_changes: int = 0

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass
class _Continuity:
    seq: int | None = None
    end_index: int | None = None  # one past last emitted audio sample
    audio_key: tuple | None = None  # (fs, n_channels, format)
    lost_since_audio: bool = False  # a seq gap happened after the last emitted audio packet


class PacketParser:
    """Incremental TMAP parser: feed bytes, get intact packets in order.

    * Resynchronizes after garbage by scanning for the magic; a header whose
      CRC-16, version, length fields or AUDIO size rule fails is skipped one byte
      at a time (``bad_header``), a packet whose CRC-32 fails likewise
      (``bad_crc``) — so the packet behind a truncated one is still found.
    * Emitted packets have strictly increasing ``seq`` (mod 2**32) since the last
      stream start; a repeated ``seq`` is dropped as ``duplicates``, an older one
      as ``stale``. A forward gap of g counts ``seq_gaps += 1`` and
      ``packets_lost += g``; AUDIO sample-index jumps count ``samples_lost``.
    * A ``STREAM_START`` packet, or an implausible backward jump (device reboot),
      resets continuity without counting loss.

    ``feed`` never raises on any input bytes.
    """

    def __init__(self, *, max_payload: int = MAX_PAYLOAD) -> None:
        if not 0 < max_payload <= MAX_PAYLOAD:
            raise ValueError(f"max_payload must be in (0, {MAX_PAYLOAD}], got {max_payload}")
        self.max_payload = int(max_payload)
        self.stats = ParserStats()
        self._buf = bytearray()
        self._cont = _Continuity()
        self.last_info: dict = {}

    @property
    def buffered(self) -> int:
        """Bytes held back waiting for the rest of a packet."""
        return len(self._buf)

    def reset(self, *, keep_stats: bool = True) -> None:
        """Forget buffered bytes and continuity (after a reconnect).

        Buffered bytes count as skipped.
        """
        self.stats.bytes_skipped += len(self._buf)
        self._buf.clear()
        self._cont = _Continuity()
        if not keep_stats:
            self.stats = ParserStats()

    def feed(self, data: bytes | bytearray | memoryview, host_time: float = 0.0) -> list[Packet]:
        """Append ``data`` and return every complete, intact, in-order packet.

        ``host_time`` (e.g. ``time.monotonic()`` of the read) is stamped on the
        packets completed by this chunk.
        """
        if data:
            self._buf += data
            self.stats.bytes_in += len(data)
        return self._scan(final=False, host_time=host_time)

    def close(self) -> list[Packet]:
        """End of stream: give up on incomplete candidates, recover what follows them."""
        out = self._scan(final=True)
        self.stats.bytes_skipped += len(self._buf)
        self._buf.clear()
        return out

    # -- internals ---------------------------------------------------------
    def _scan(self, *, final: bool, host_time: float = 0.0) -> list[Packet]:
        buf = self._buf
        out: list[Packet] = []
        pos = 0
        n = len(buf)
        while True:
            i = buf.find(MAGIC, pos)
            if i < 0:
                keep = 0 if final else min(len(MAGIC) - 1, n - pos)
                # a magic may straddle the chunk boundary: keep its possible prefix
                while keep and not MAGIC.startswith(bytes(buf[n - keep : n])):
                    keep -= 1
                self.stats.bytes_skipped += n - keep - pos
                pos = n - keep
                break
            self.stats.bytes_skipped += i - pos
            pos = i
            if n - i < HEADER_LEN:
                if final:
                    self.stats.bad_header += 1
                    self.stats.bytes_skipped += 1
                    pos = i + 1
                    continue
                break
            f = _HEADER.unpack_from(buf, i)
            (_, ver, hlen, mtype, flags, seq, sidx, t_us, fs, plen, ns, nch, fmt, _r, hcrc) = f
            ok = (
                hcrc == binascii.crc_hqx(bytes(buf[i : i + 38]), 0xFFFF)
                and ver == VERSION
                and hlen == HEADER_LEN
                and plen <= self.max_payload
                and mtype in (MsgType.AUDIO, MsgType.INFO, MsgType.LOG)
            )
            if ok and mtype == MsgType.AUDIO:
                bps = BYTES_PER_SAMPLE.get(fmt, 0)
                ok = bps > 0 and nch >= 1 and plen == ns * nch * bps
            if not ok:
                self.stats.bad_header += 1
                self.stats.bytes_skipped += 1
                pos = i + 1
                continue
            total = HEADER_LEN + plen + CRC_LEN
            if n - i < total:
                if final:
                    self.stats.bad_crc += 1
                    self.stats.bytes_skipped += 1
                    pos = i + 1
                    continue
                break
            with memoryview(buf) as mv:
                good = (
                    zlib.crc32(mv[i : i + HEADER_LEN + plen])
                    == _U32.unpack_from(buf, i + HEADER_LEN + plen)[0]
                )
                payload = bytes(mv[i + HEADER_LEN : i + HEADER_LEN + plen]) if good else b""
            if not good:
                self.stats.bad_crc += 1
                self.stats.bytes_skipped += 1
                pos = i + 1
                continue
            pkt = Packet(mtype, flags, seq, sidx, t_us, fs, ns, nch, fmt, payload, host_time)
            self.stats.bytes_packets += total
            pos = i + total
            if self._accept(pkt):
                out.append(pkt)
        del buf[:pos]
        return out

    def _accept(self, pkt: Packet) -> bool:
        st, c = self.stats, self._cont
        if pkt.flags & Flag.STREAM_START:
            st.stream_starts += 1
            self._cont = c = _Continuity()
        elif c.seq is not None:
            d = (pkt.seq - c.seq) % _U32_MOD
            if d == 0:
                st.duplicates += 1
                return False
            if d > _U32_MOD // 2:  # backward
                if _U32_MOD - d <= REORDER_WINDOW:
                    st.stale += 1
                    return False
                st.restarts += 1
                self._cont = c = _Continuity()
            elif d > 1:
                st.seq_gaps += 1
                st.packets_lost += d - 1
                c.lost_since_audio = True
        if pkt.is_audio:
            key = (pkt.sample_rate, pkt.n_channels, pkt.sample_format)
            if c.end_index is not None and c.audio_key is not None and key != c.audio_key:
                st.format_changes += 1
                c.end_index = None
            if c.end_index is not None:
                jump = pkt.sample_index - c.end_index
                if jump < 0:
                    if pkt.end_index <= c.end_index and c.seq is not None:
                        st.stale += 1  # overlaps what was already emitted
                        return False
                    st.restarts += 1
                elif jump > 0:
                    st.samples_lost += jump
                    if not c.lost_since_audio:
                        st.device_drops += 1
                        st.device_samples_lost += jump
            c.end_index = pkt.end_index
            c.audio_key = key
            c.lost_since_audio = False
            st.audio_packets += 1
        elif pkt.msg_type == MsgType.INFO:
            st.info_packets += 1
            info = pkt.info()
            if info:
                self.last_info = info
        else:
            st.log_packets += 1
        c.seq = pkt.seq
        st.packets += 1
        return True


@dataclass(frozen=True)
class Frame:
    """A frame of consecutive samples: ``data`` (n_channels, frame_len) float32."""

    start_index: int  # device sample index of data[:, 0]
    data: np.ndarray


class FrameAssembler:
    """Cut a stream of AUDIO packets into frames of ``frame_len`` samples, ``hop`` apart.

    Frames never span a discontinuity: on any ``sample_index`` jump the partial
    frame is dropped (counted in ``frames_broken``) and assembly restarts at the
    new index. Frames are returned channel-major ``(n_channels, frame_len)`` to
    match ``vinejax.srp`` (``frames (M, N)``).
    """

    def __init__(self, frame_len: int = 2048, hop: int | None = None) -> None:
        hop = frame_len if hop is None else hop
        if frame_len < 1:
            raise ValueError(f"frame_len must be >= 1, got {frame_len}")
        if not 1 <= hop <= frame_len:
            raise ValueError(f"hop must be in [1, frame_len={frame_len}], got {hop}")
        self.frame_len = int(frame_len)
        self.hop = int(hop)
        self.frames_broken = 0
        self._chunks: list[np.ndarray] = []
        self._n = 0
        self._start: int | None = None  # sample index of the first buffered sample
        self._next: int | None = None  # expected index of the next sample

    def reset(self) -> None:
        if self._n:
            self.frames_broken += 1
        self._chunks, self._n, self._start, self._next = [], 0, None, None

    def push(self, start_index: int, samples: np.ndarray) -> list[Frame]:
        """Add (n_samples, n_channels) float samples starting at ``start_index``."""
        samples = np.asarray(samples, dtype=np.float32)
        if samples.ndim != 2:
            raise ValueError(f"samples must be (n_samples, n_channels), got {samples.shape}")
        if self._next is not None and (
            start_index != self._next
            or (self._chunks and self._chunks[0].shape[1] != samples.shape[1])
        ):
            self.reset()
        if self._start is None:
            self._start = start_index
        self._chunks.append(samples)
        self._n += samples.shape[0]
        self._next = start_index + samples.shape[0]
        out: list[Frame] = []
        if self._n < self.frame_len:
            return out
        data = np.concatenate(self._chunks, axis=0)
        k = 0
        while data.shape[0] - k >= self.frame_len:
            out.append(Frame(self._start + k, np.ascontiguousarray(data[k : k + self.frame_len].T)))
            k += self.hop
        rest = data[k:]
        self._chunks = [rest] if rest.shape[0] else []
        self._n = rest.shape[0]
        self._start += k
        return out

    def push_packet(self, pkt: Packet) -> list[Frame]:
        """Add one AUDIO packet (non-audio packets are ignored)."""
        if not pkt.is_audio:
            return []
        return self.push(pkt.sample_index, pkt.samples())
