"""Host side of the Teensy capture link (no JAX needed to import).

* :mod:`vinejax.hw.protocol` — TMAP v1 packets: encoder, resynchronizing parser, frames.
* :mod:`vinejax.hw.serial_reader` — background pyserial reader with reconnect.
* :mod:`vinejax.hw.emulator` — a device emulator speaking TMAP over a pty or TCP.
* :mod:`vinejax.hw.recorder` — incremental multichannel WAV + JSON sidecar.
* :mod:`vinejax.hw.mocap` — ground truth from motion-capture CSV exports.
"""

from vinejax.hw.protocol import (
    Flag,
    FrameAssembler,
    MsgType,
    Packet,
    PacketParser,
    ParserStats,
    SampleFormat,
    encode_audio,
    encode_packet,
)

__all__ = [
    "Flag",
    "FrameAssembler",
    "MsgType",
    "Packet",
    "PacketParser",
    "ParserStats",
    "SampleFormat",
    "encode_audio",
    "encode_packet",
]
