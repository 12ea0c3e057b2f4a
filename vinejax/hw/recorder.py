"""Lossless recording of a TMAP stream: multichannel WAV + JSON sidecar.

Layout of a recording directory::

    DIR/audio.wav        RIFF/WAVE, PCM int16 (S16 stream) or int32 (S24/S32 stream,
                         24-bit data left-justified, low byte 0) or IEEE float32 (F32)
    DIR/recording.json   sidecar: sample rate, channel map, geometry, start time,
                         contiguous segments, gaps, eversion events, link statistics

Both are written incrementally. The WAV's RIFF and data sizes are rewritten
after every flush (data first, then sizes), so a process killed at any moment
leaves a valid file holding everything up to the last flush; the sidecar is
rewritten atomically (temporary file + ``os.replace``) after the WAV.

Gaps are not zero-filled: the WAV holds exactly the samples received, and
``segments`` maps WAV positions to device sample indices (a gap is where two
segments meet). What is missing at the end is not a gap between segments; it is
stated in ``end_loss`` (the device vanished and did not come back, or stopped
sending) and, for a recording asked to last ``duration_s``, ``requested_samples``
versus ``covered_samples`` (device samples spanned: WAV frames plus gaps).

Float values read back (:func:`read_recording`) equal the protocol's
conversion exactly: int16 / 2**15, int32 / 2**31.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import struct
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vinejax.hw import protocol as P
from vinejax.wavio import FLOAT as _FLOAT
from vinejax.wavio import PCM as _PCM
from vinejax.wavio import read_wav, wav_to_float  # noqa: F401  (public here too)

WAV_NAME = "audio.wav"
SIDECAR_NAME = "recording.json"
SIDECAR_FORMAT = "vinejax-recording"
SIDECAR_VERSION = 1


def wav_encoding(sample_format: int) -> tuple[int, int]:
    """(WAV format tag, bits per sample) used to store a TMAP sample format."""
    fmt = P.check_format(sample_format)
    if fmt == P.SampleFormat.S16:
        return _PCM, 16
    if fmt == P.SampleFormat.F32:
        return _FLOAT, 32
    return _PCM, 32


def raw_to_wav(raw: np.ndarray, sample_format: int) -> np.ndarray:
    """Protocol codes (n, M) -> the WAV sample values stored for them."""
    fmt = P.check_format(sample_format)
    if fmt == P.SampleFormat.S16:
        return np.asarray(raw, dtype="<i2")
    if fmt == P.SampleFormat.S32:
        return ((np.asarray(raw, dtype=np.int32) >> 8) << 8).astype("<i4")
    if fmt == P.SampleFormat.S24:
        return (np.asarray(raw, dtype=np.int32) << 8).astype("<i4")
    return np.asarray(raw, dtype="<f4")


class WavWriter:
    """Append-only RIFF/WAVE writer whose header is kept valid at every flush.

    Args:
        path: output file (created or truncated).
        n_channels: channels per frame.
        sample_rate: Hz.
        format_tag: 1 (PCM int) or 3 (IEEE float).
        bits: 16 or 32.
    """

    def __init__(
        self, path: str | os.PathLike, n_channels: int, sample_rate: int, format_tag: int, bits: int
    ) -> None:
        if format_tag not in (_PCM, _FLOAT) or bits not in (16, 32):
            raise ValueError(
                f"format_tag/bits must be PCM 16/32 or float 32, got {format_tag}/{bits}"
            )
        if format_tag == _FLOAT and bits != 32:
            raise ValueError("float WAV must be 32-bit")
        if not 1 <= n_channels <= 65535:
            raise ValueError(f"n_channels must be in 1..65535, got {n_channels}")
        self.path = Path(path)
        self.n_channels = int(n_channels)
        self.sample_rate = int(sample_rate)
        self.format_tag = format_tag
        self.bits = bits
        self.block_align = n_channels * bits // 8
        self.frames_written = 0  # appended (maybe not yet flushed)
        self.frames_flushed = 0  # covered by the header on disk
        self._f = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        self._f.write(self._header(0))
        self._f.flush()

    def _header(self, frames: int) -> bytes:
        data = frames * self.block_align
        return (
            b"RIFF"
            + struct.pack("<I", 36 + data)
            + b"WAVEfmt "
            + struct.pack(
                "<IHHIIHH",
                16,
                self.format_tag,
                self.n_channels,
                self.sample_rate,
                self.sample_rate * self.block_align,
                self.block_align,
                self.bits,
            )
            + b"data"
            + struct.pack("<I", data)
        )

    def write(self, samples: np.ndarray) -> None:
        """Append (n_frames, n_channels) samples already in the WAV dtype."""
        if samples.ndim != 2 or samples.shape[1] != self.n_channels:
            raise ValueError(
                f"samples must be (n_frames, {self.n_channels}), got shape {samples.shape}"
            )
        if samples.dtype.itemsize * 8 != self.bits:
            raise ValueError(f"samples must be {self.bits}-bit, got dtype {samples.dtype}")
        self._f.write(np.ascontiguousarray(samples).tobytes())
        self.frames_written += samples.shape[0]

    def flush(self, fsync: bool = False) -> None:
        """Push the data to the OS, then rewrite the sizes to cover it."""
        f = self._f
        f.flush()
        if fsync:
            os.fsync(f.fileno())
        if self.frames_flushed != self.frames_written:
            if 36 + self.frames_written * self.block_align >= 2**32:
                raise OverflowError("WAV data exceeds 4 GiB; start a new recording")
            end = f.tell()
            f.seek(0)
            f.write(self._header(self.frames_written))
            f.seek(end)
            f.flush()
            if fsync:
                os.fsync(f.fileno())
            self.frames_flushed = self.frames_written

    def close(self) -> None:
        if not self._f.closed:
            self.flush()
            self._f.close()


def _atomic_write_json(path: Path, obj: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1)
        f.flush()
    os.replace(tmp, path)


class Recorder:
    """Write AUDIO packets to ``out_dir`` as WAV + sidecar (see module docstring).

    Args:
        out_dir: directory (created; an existing recording there is refused).
        mics: (M, D) microphone positions in metres to store, or None.
        channel_map: label of each channel (default "mic0".."mic{M-1}").
        flush_interval: seconds between flushes (bounds what a crash can lose).
        metadata: extra JSON-able fields for the sidecar.
        fsync: also fsync at each flush (survives power loss, costs latency).
        overwrite: replace a recording already in ``out_dir``.
        duration_s: record exactly ``round(duration_s * fs)`` device samples from the
            first AUDIO packet (the last packet is cut to fit); :attr:`full` turns True
            then and later packets are ignored. Gaps count towards the duration (they are
            device time), so WAV frames + missing samples = the requested samples.

    The stream format (rate, channels, sample format) is taken from the first
    AUDIO packet; a later change raises ``ValueError``.
    """

    def __init__(
        self,
        out_dir: str | os.PathLike,
        *,
        mics: np.ndarray | list | None = None,
        channel_map: list[str] | None = None,
        flush_interval: float = 0.25,
        metadata: dict | None = None,
        fsync: bool = False,
        overwrite: bool = False,
        duration_s: float | None = None,
    ) -> None:
        if not flush_interval > 0:
            raise ValueError(f"flush_interval must be > 0 seconds, got {flush_interval}")
        if duration_s is not None and not (np.isfinite(duration_s) and duration_s > 0):
            raise ValueError(f"duration_s must be a finite number > 0 seconds, got {duration_s}")
        self.dir = Path(out_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        if (self.dir / SIDECAR_NAME).exists() and not overwrite:
            raise FileExistsError(
                f"{self.dir} already holds a recording ({SIDECAR_NAME}); choose another "
                "directory or pass overwrite=True (`vinejax record --overwrite`)"
            )
        if overwrite:  # an old WAV would outlive a new recording that gets no audio
            (self.dir / WAV_NAME).unlink(missing_ok=True)
        self.duration_s = None if duration_s is None else float(duration_s)
        self.target: int | None = None  # samples, known from the first AUDIO packet
        self._gap_samples = 0
        self._lost: dict | None = None  # link lost and no audio since
        self.flush_interval = float(flush_interval)
        self.fsync = fsync
        self.wav: WavWriter | None = None
        self._key: tuple[int, int, int] | None = None
        self._next_index: int | None = None
        self._last_host_time: float | None = None
        self._pending_reason: str | None = None
        self._last_flush = time.monotonic()
        self._t0_mono = time.monotonic()
        self._closed = False
        t0 = time.time()
        mics_list = None if mics is None else np.asarray(mics, dtype=float).tolist()
        self.meta: dict = {
            "format": SIDECAR_FORMAT,
            "version": SIDECAR_VERSION,
            "complete": False,
            "wav": WAV_NAME,
            "sample_rate": None,
            "n_channels": None,
            "sample_format": None,
            "wav_format_tag": None,
            "wav_bits": None,
            "channel_map": channel_map,
            "mics": mics_list,
            "start_time_unix": t0,
            "start_time_iso": _dt.datetime.fromtimestamp(t0, _dt.UTC).isoformat(),
            "frames": 0,
            "segments": [],
            "gaps": [],
            "eversion_events": [],
            "link_events": [],
            "end_loss": None,
            "requested_duration_s": self.duration_s,
            "requested_samples": None,
            "covered_samples": 0,
            "device_info": {},
            "parser_stats": {},
            "reader_stats": {},
            **(metadata or {}),
        }
        self._write_sidecar()

    # -- input ----------------------------------------------------------------
    @property
    def frames(self) -> int:
        """Samples per channel written so far."""
        return 0 if self.wav is None else self.wav.frames_written

    @property
    def covered(self) -> int:
        """Device samples spanned since the first AUDIO packet: frames plus gap samples."""
        return self.frames + self._gap_samples

    @property
    def full(self) -> bool:
        """Whether the requested ``duration_s`` is complete (always False without one)."""
        return self.target is not None and (
            self.covered >= self.target or self.meta["end_loss"] is not None
        )

    def elapsed(self) -> float:
        """Host seconds since the recorder was created."""
        return time.monotonic() - self._t0_mono

    def write_packet(self, pkt: P.Packet) -> None:
        """Append one packet (INFO packets update ``device_info``; LOG packets are ignored)."""
        if pkt.msg_type == P.MsgType.INFO:
            info = pkt.info()
            if info:
                self.meta["device_info"] = info
            return
        if not pkt.is_audio or self.full:
            return
        key = (pkt.sample_rate, pkt.n_channels, pkt.sample_format)
        if self.wav is None:
            self._begin(key)
        elif key != self._key:
            raise ValueError(
                f"stream format changed from (fs, channels, format)={self._key} to {key}; "
                "record each configuration into its own directory"
            )
        host_t = (pkt.host_time or time.monotonic()) - self._t0_mono
        self._lost = None
        n = pkt.n_samples
        if self._next_index is None or pkt.sample_index != self._next_index:
            if self._new_segment(pkt, host_t):
                self.flush()
                return  # the gap ran past the requested duration
        assert self.wav is not None
        if self.target is not None:
            n = min(n, self.target - self.covered)
        raw = pkt.raw()
        self.wav.write(raw_to_wav(raw if n == pkt.n_samples else raw[:n], pkt.sample_format))
        self.meta["segments"][-1]["n"] += n
        self.meta["covered_samples"] = self.covered
        self._next_index = pkt.end_index
        self._last_host_time = host_t
        if time.monotonic() - self._last_flush >= self.flush_interval:
            self.flush()

    def note_link_event(self, kind: str, detail: str = "") -> None:
        """Record a link event (e.g. a reader's disconnect/reconnect)."""
        self.meta["link_events"].append(
            {
                "kind": kind,
                "time_s": round(self.elapsed(), 6),
                "wav_sample": self.frames,
                "detail": detail,
            }
        )
        if kind in ("disconnected", "reconnected"):
            self._pending_reason = "disconnect"
        if kind == "disconnected" and self._lost is None:
            self._lost = {"reason": "disconnect", "time_s": round(self.elapsed(), 6)}

    def note_end_loss(self, reason: str, detail: str = "") -> None:
        """State that the stream ended early: ``reason`` e.g. "stalled" (no audio arrives).

        :meth:`close` writes it to ``end_loss`` with what is missing; a disconnect the
        device never came back from is noted by :meth:`note_link_event` already.
        """
        if self._lost is None:
            self._lost = {"reason": reason, "time_s": round(self.elapsed(), 6)}
        if detail:
            self._lost["detail"] = detail

    def mark_eversion(self, mic: int, time_s: float | None = None) -> dict:
        """Microphone ``mic`` (channel index) cleared the tail now (or at ``time_s``).

        ``time_s`` is host seconds since the recording started; the event is
        placed at the current WAV position (or the one matching ``time_s``).
        """
        n_ch = self.meta["n_channels"]
        if mic < 0 or (n_ch is not None and mic >= n_ch):
            raise ValueError(f"mic must be a channel index in [0, {n_ch}), got {mic}")
        t = self.elapsed() if time_s is None else float(time_s)
        ev = {"mic": int(mic), "time_s": round(t, 6)}
        ev["wav_sample"] = self.frames if time_s is None else time_to_wav_sample(self.meta, t)
        self.meta["eversion_events"].append(ev)
        return ev

    def update_stats(
        self, parser_stats: dict | None = None, reader_stats: dict | None = None
    ) -> None:
        """Store the latest parser/reader counters in the sidecar (written at the next flush)."""
        if parser_stats is not None:
            self.meta["parser_stats"] = parser_stats
        if reader_stats is not None:
            self.meta["reader_stats"] = reader_stats

    def flush(self) -> None:
        """Flush WAV data, rewrite its header, then rewrite the sidecar atomically."""
        if self.wav is not None:
            self.wav.flush(self.fsync)
            self.meta["frames"] = self.wav.frames_flushed
        self._write_sidecar()
        self._last_flush = time.monotonic()

    def close(self, *, interrupted: bool = False) -> None:
        """Final flush; marks the sidecar ``complete``.

        What did not arrive by the end is stated in ``end_loss``: a disconnect with no
        audio after it, a stall noted by :meth:`note_end_loss`, or (``interrupted``, e.g.
        Ctrl-C) the part of the requested duration not recorded. Its ``missing_samples``
        is exact against a requested duration and estimated from the host clock otherwise.
        """
        if self._closed:
            return
        self._closed = True
        if self.wav is not None:
            self.wav.close()
            self.meta["frames"] = self.wav.frames_flushed
        elapsed = self.elapsed()
        short = None if self.target is None else self.target - self.covered
        lost = self._lost
        if lost is None and short is not None and short > 0:
            lost = {"reason": "interrupted" if interrupted else "ended", "time_s": elapsed}
        if lost is not None and self.meta["end_loss"] is None and (short is None or short > 0):
            fs = self.meta["sample_rate"]
            if short is not None:
                missing, estimated = int(short), False
            elif fs:
                missing, estimated = max(0, int(round((elapsed - lost["time_s"]) * fs))), True
            else:
                missing, estimated = None, True
            self.meta["end_loss"] = {
                **lost,
                "time_s": round(float(lost["time_s"]), 6),
                "wav_sample": self.frames,
                "missing_samples": missing,
                "duration_s": None if missing is None or not fs else round(missing / fs, 6),
                "estimated": estimated,
            }
        self.meta["covered_samples"] = self.covered
        self.meta["complete"] = True
        self.meta["duration_s"] = round(elapsed, 6)
        self._write_sidecar()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- internals ------------------------------------------------------------
    def _begin(self, key: tuple[int, int, int]) -> None:
        fs, nch, fmt = key
        tag, bits = wav_encoding(fmt)
        self.wav = WavWriter(self.dir / WAV_NAME, nch, fs, tag, bits)
        self._key = key
        m = self.meta
        m.update(
            sample_rate=fs,
            n_channels=nch,
            sample_format=P.SampleFormat(fmt).name,
            wav_format_tag=tag,
            wav_bits=bits,
        )
        if self.duration_s is not None:
            target = max(1, int(round(self.duration_s * fs)))
            block = self.wav.block_align
            size = 36 + target * block
            if size >= 2**32:
                self.wav.close()
                self.wav = None
                raise ValueError(
                    f"a {self.duration_s:g} s recording of {nch} channels at {fs} Hz needs "
                    f"{size / 2**30:.1f} GiB, over the WAV format's 4 GiB; record at most "
                    f"{(2**32 - 37) // block / fs:.0f} s per directory"
                )
            self.target = target
            m["requested_samples"] = self.target
        if m["channel_map"] is None:
            m["channel_map"] = [f"mic{i}" for i in range(nch)]
        if m["mics"] is not None and len(m["mics"]) != nch:
            raise ValueError(
                f"mics has {len(m['mics'])} positions but the stream has {nch} channels; "
                "pass one position per channel"
            )

    def _new_segment(self, pkt: P.Packet, host_t: float) -> bool:
        """Start a segment at ``pkt`` (recording the gap before it); True: past the target."""
        segs = self.meta["segments"]
        if segs:
            fs = self.meta["sample_rate"]
            before = self._next_index
            assert before is not None and self._last_host_time is not None
            missing: int | None = pkt.sample_index - before
            estimated = False
            if missing is None or missing < 0:  # device restarted: estimate from host clock
                missing = max(0, int(round((host_t - self._last_host_time) * fs)) - pkt.n_samples)
                estimated = True
            if self._pending_reason:
                reason = self._pending_reason
            elif pkt.flags & P.Flag.STREAM_START:
                reason = "stream_restart"
            elif pkt.flags & P.Flag.DISCONT:
                reason = "device_drop"
            else:
                reason = "link_loss"
            if self.target is not None and self.covered + missing >= self.target:
                self.meta["end_loss"] = {
                    "reason": reason,
                    "time_s": round(host_t, 6),
                    "wav_sample": self.frames,
                    "missing_samples": int(self.target - self.covered),
                    "duration_s": round((self.target - self.covered) / fs, 6),
                    "estimated": estimated,
                }
                self._gap_samples += self.target - self.covered
                return True
            self._gap_samples += int(missing)
            self.meta["gaps"].append(
                {
                    "wav_sample": self.frames,
                    "sample_index_before": before,
                    "sample_index_after": pkt.sample_index,
                    "missing_samples": int(missing),
                    "duration_s": round(missing / fs, 6),
                    "estimated": estimated,
                    "reason": reason,
                    "time_s": round(host_t, 6),
                }
            )
        self._pending_reason = None
        segs.append(
            {
                "wav_start": self.frames,
                "sample_index": pkt.sample_index,
                "n": 0,
                "time_s": round(max(0.0, host_t - pkt.n_samples / pkt.sample_rate), 6),
            }
        )
        return False

    def _write_sidecar(self) -> None:
        _atomic_write_json(self.dir / SIDECAR_NAME, self.meta)


def time_to_wav_sample(meta: dict, time_s: float) -> int:
    """Map host seconds since the recording start to a WAV sample position.

    Inside a segment the position advances at the sample rate; inside a gap it
    is the start of the next segment.
    """
    fs = meta["sample_rate"] or 1
    pos = 0
    for seg in meta["segments"]:
        if time_s < seg["time_s"]:
            return seg["wav_start"]
        pos = seg["wav_start"] + min(seg["n"], int(round((time_s - seg["time_s"]) * fs)))
    return int(pos)


@dataclass
class Recording:
    """A recording read back: ``signals`` (M, T) float32, ``fs`` Hz, sidecar ``meta``."""

    path: Path
    signals: np.ndarray
    fs: int
    meta: dict

    @property
    def n_channels(self) -> int:
        return self.signals.shape[0]


def read_recording(path: str | os.PathLike) -> Recording:
    """Read a recording directory (also one whose recorder was killed mid-way).

    Returns samples up to the last flush: the smaller of the WAV's size and the
    sidecar's ``frames``.
    """
    d = Path(path)
    side = d / SIDECAR_NAME
    if not side.exists():
        raise FileNotFoundError(f"{d} has no {SIDECAR_NAME}; is it a `vinejax record` directory?")
    try:
        meta = json.loads(side.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{side} is not valid JSON ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != SIDECAR_FORMAT:
        raise ValueError(f"{side} is not a {SIDECAR_FORMAT} sidecar (a JSON object)")
    wav_name = meta.get("wav", WAV_NAME)
    if not isinstance(wav_name, str) or not wav_name or Path(wav_name).name != wav_name:
        raise ValueError(f"{side}: 'wav' must name a file in {d}, got {wav_name!r}")
    n = meta.get("n_channels")
    if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 0):
        raise ValueError(f"{side}: 'n_channels' must be a non-negative integer, got {n!r}")
    frames = meta.get("frames")
    if frames is not None and (
        isinstance(frames, bool)
        or not isinstance(frames, int | float)
        or not frames >= 0
        or frames != int(frames)
    ):
        raise ValueError(f"{side}: 'frames' must be a non-negative integer, got {frames!r}")
    wav = d / wav_name
    if not wav.exists() or n is None:
        fs0 = meta.get("sample_rate")
        fs0 = fs0 if isinstance(fs0, int | float) and not isinstance(fs0, bool) else 0
        return Recording(d, np.zeros((n or 0, 0), np.float32), fs0, meta)
    x, fs, _, _ = read_wav(wav)
    x = wav_to_float(x).T
    if not meta.get("complete") and frames is not None:
        x = x[:, : int(frames)]
    return Recording(d, np.ascontiguousarray(x), fs, meta)


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def read_eversion_file(path: str | os.PathLike) -> list[tuple[int, int, float]]:
    """Eversion timestamps with their line numbers: ``(lineno, mic, time_s)`` per event.

    The format is :func:`parse_eversion_file`'s. Raises ``ValueError`` naming the file and
    line for anything else: a line that is not two numbers (only the first line may be a
    non-numeric header), a non-integer or negative channel, a time that is negative, NaN
    or infinite, a file that is not text, or one that holds no event.
    """
    try:
        text = Path(path).read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text file; expected 'mic,time_s' lines") from None
    out: list[tuple[int, int, float]] = []
    first = True
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.replace(",", " ").replace(";", " ").split()
        is_header = first and not all(_is_number(t) for t in parts)
        first = False
        if is_header:
            continue
        try:
            if len(parts) != 2:
                raise ValueError
            mic, t = int(parts[0]), float(parts[1])
        except ValueError:
            raise ValueError(
                f"{path}:{lineno}: expected 'mic,time_s' (channel index, seconds), got {line!r}"
            ) from None
        if mic < 0:
            raise ValueError(f"{path}:{lineno}: mic must be a channel index >= 0, got {mic}")
        if not (np.isfinite(t) and t >= 0):
            raise ValueError(
                f"{path}:{lineno}: time_s must be seconds >= 0 since the recording started, "
                f"got {parts[1]}"
            )
        out.append((lineno, mic, t))
    if not out:
        raise ValueError(f"{path}: no eversion events; expected 'mic,time_s' lines")
    return out


def parse_eversion_file(path: str | os.PathLike) -> list[tuple[int, float]]:
    """Read eversion timestamps: one ``mic,time_s`` (or ``mic time_s``) per line.

    ``mic`` is the channel index (0-based) that cleared the tail, ``time_s`` the
    host seconds since the recording started (>= 0). Blank lines, ``#`` comments and a
    header line (the first line, non-numeric) are skipped; anything else that is not an
    event is a ``ValueError`` naming the line (see :func:`read_eversion_file`).
    """
    return [(mic, t) for _, mic, t in read_eversion_file(path)]


def recording_end_s(meta: dict) -> float:
    """Host seconds from the recording's start to its last sample (the sidecar's clock)."""
    fs = meta.get("sample_rate") or 0
    end = float(meta.get("duration_s") or 0.0)
    for seg in meta.get("segments") or []:
        if fs:
            end = max(end, float(seg["time_s"]) + seg["n"] / fs)
    return end


def add_eversion_events(
    path: str | os.PathLike,
    events: list[tuple[int, float]],
    *,
    replace: bool = False,
    lines: list[int] | None = None,
) -> dict:
    """Add (mic, time_s) eversion events to a recording's sidecar (atomically); returns it.

    Every event is checked before anything is written: ``mic`` a channel of the
    recording, ``time_s`` finite, >= 0 and not past the recording's end
    (:func:`recording_end_s`), and each microphone at most once (a microphone clears the
    tail once) counting the events already in the sidecar, unless ``replace`` (those
    are dropped first). ``lines`` (one per event) names the file lines in errors.
    """
    d = Path(path)
    side = d / SIDECAR_NAME
    if not side.exists():
        raise FileNotFoundError(f"{d} holds no recording ({SIDECAR_NAME} is missing)")
    try:
        meta = json.loads(side.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{side} is not valid JSON ({exc}); is it a recording?") from None
    if not isinstance(meta, dict) or meta.get("format") != SIDECAR_FORMAT:
        raise ValueError(f"{side} is not a {SIDECAR_FORMAT} sidecar")
    n_ch = meta.get("n_channels")
    end = recording_end_s(meta)
    old = [] if replace else list(meta.get("eversion_events") or [])
    seen = {int(e["mic"]): f"already in the recording at {e['time_s']} s" for e in old}
    new = []
    for k, (mic, t) in enumerate(events):
        where = f"line {lines[k]}" if lines is not None else f"event {k + 1}"
        if mic < 0 or (n_ch is not None and mic >= n_ch):
            raise ValueError(f"{where}: eversion event mic must be in [0, {n_ch}), got {mic}")
        if not (np.isfinite(t) and t >= 0):
            raise ValueError(f"{where}: time_s must be seconds >= 0, got {t}")
        if t > end + 1e-6:
            raise ValueError(
                f"{where}: time {t:g} s is past the recording's end ({end:.3f} s); times are "
                "host seconds since the recording started"
            )
        if mic in seen:
            raise ValueError(
                f"{where}: mic {mic} has two eversion events ({seen[mic]}); a microphone "
                "clears the tail once (replace the recording's events with --overwrite)"
            )
        seen[mic] = f"{where} at {t:g} s"
        new.append({"mic": int(mic), "time_s": float(t), "wav_sample": time_to_wav_sample(meta, t)})
    meta["eversion_events"] = sorted(old + new, key=lambda e: e["wav_sample"])
    _atomic_write_json(side, meta)
    return meta


def record_from_reader(
    reader,
    recorder: Recorder,
    *,
    seconds: float | None = None,
    stop=None,
    on_packet=None,
    on_event=None,
    lock=None,
    stall: float = 2.0,
) -> str:
    """Move packets from a started :class:`~vinejax.hw.serial_reader.SerialReader` into
    ``recorder`` until one of:

    * ``stop`` (a ``threading.Event``) is set: returns ``"stopped"``;
    * the recorder is :attr:`~Recorder.full` (its ``duration_s`` of device samples is
      complete, sample-exact): ``"complete"``;
    * with a recorder ``duration_s``: that much host time has passed and no audio came
      for ``stall`` seconds, or twice that plus 10 s passed (a stream far slower than
      real time): the shortfall is noted (:meth:`Recorder.note_end_loss`), ``"stalled"``;
    * without one, ``seconds`` of host time have passed: ``"time"``.

    Link events and parser/reader statistics go to the sidecar. ``on_packet(pkt)`` is
    called for each packet written (e.g. a progress display), ``on_event(event)`` for
    each link event; ``lock`` (e.g. a ``threading.Lock``) is held while the recorder is
    touched, for a thread that marks eversions. The recorder is flushed but not closed.
    """
    import contextlib

    from vinejax.hw.serial_reader import ReaderEvent

    guard = lock if lock is not None else contextlib.nullcontext()
    t0 = time.monotonic()
    limit = recorder.duration_s
    t_end = None if (seconds is None or limit is not None) else t0 + seconds
    t_cap = None if limit is None else t0 + 2 * limit + 10.0
    last_audio = t0
    last_stats = 0.0
    why = "stopped"

    def handle(item) -> None:
        nonlocal last_audio
        with guard:
            if isinstance(item, ReaderEvent):
                recorder.note_link_event(item.kind, item.detail)
            else:
                recorder.write_packet(item)
                if item.is_audio:
                    last_audio = time.monotonic()
        if isinstance(item, ReaderEvent):
            if on_event is not None:
                on_event(item)
        elif on_packet is not None:
            on_packet(item)

    while True:
        now = time.monotonic()
        if stop is not None and stop.is_set():
            why = "stopped"
            break
        if recorder.full:
            why = "complete"
            break
        if t_end is not None and now >= t_end:
            why = "time"
            break
        late = t_cap is not None and now >= t_cap
        if limit is not None and ((now - t0 >= limit and now - last_audio >= stall) or late):
            gone = now - last_audio
            with guard:
                recorder.note_end_loss(
                    "stalled", f"no audio for {gone:.1f} s at {now - t0:.1f} s of {limit:g} s"
                )
            why = "stalled"
            break
        wait = 0.1 if t_end is None else max(0.0, min(0.1, t_end - now))
        item = reader.get(timeout=wait)
        if item is None:
            continue
        handle(item)
        if now - last_stats >= recorder.flush_interval:
            with guard:
                recorder.update_stats(reader.parser.stats.as_dict(), reader.stats.as_dict())
            last_stats = now
    # drain what already arrived (a full recorder ignores the audio)
    while True:
        try:
            item = reader.queue.get_nowait()
        except Exception:
            break
        handle(item)
    with guard:
        recorder.update_stats(reader.parser.stats.as_dict(), reader.stats.as_dict())
        recorder.flush()
    return why
