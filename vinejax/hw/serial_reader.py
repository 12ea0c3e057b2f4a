"""Background TMAP reader on pyserial, with reconnect after unplug.

The port is opened with :func:`serial.serial_for_url`, so a device path
(``/dev/ttyACM0``, ``COM3``), a pseudo-terminal (the emulator's link path),
``socket://host:port`` and the other pyserial URL handlers all work. When no
port is given, the Teensy is found by USB VID/PID (:func:`find_teensy_port`).

A dedicated thread waits for data with ``select`` on the port's file
descriptor and then reads everything available without blocking (so latency
is not bounded by a read timeout, and ``socket://``'s 0/1 ``in_waiting`` does
not matter), feeds a :class:`~vinejax.hw.protocol.PacketParser` and puts the
packets into a bounded queue. A full queue drops the newest packet and counts
it (``ReaderStats.queue_overflows``): the reader never blocks on a slow
consumer, so the USB link keeps draining. On ``SerialException``/``OSError``
the port is closed and reopened with exponential backoff; each disconnect and
reconnect is recorded as a :class:`ReaderEvent`.
"""

from __future__ import annotations

import contextlib
import queue
import select
import threading
import time
from dataclasses import asdict, dataclass, field

import serial
import serial.tools.list_ports

from vinejax.hw.protocol import Packet, PacketParser

#: PJRC's USB vendor id and the Teensyduino product ids with a CDC serial port.
TEENSY_VID = 0x16C0
TEENSY_PIDS = {0x0483: "Serial", 0x048B: "Dual Serial", 0x048C: "Triple Serial"}


class PortNotFoundError(RuntimeError):
    """No port was given and no Teensy is plugged in."""


def find_teensy_ports(serial_number: str | None = None) -> list[str]:
    """Device names of the plugged-in Teensy serial ports (VID 0x16C0), sorted.

    For "Dual/Triple Serial" builds the first interface (lowest location) is
    listed first; the firmware streams on the first one (``Serial``).
    """
    ports = []
    for p in serial.tools.list_ports.comports():
        if p.vid != TEENSY_VID or p.pid not in TEENSY_PIDS:
            continue
        if serial_number is not None and p.serial_number != serial_number:
            continue
        ports.append((p.location or "", p.device))
    return [dev for _, dev in sorted(ports)]


def find_teensy_port(serial_number: str | None = None) -> str:
    """The first Teensy serial port, or :class:`PortNotFoundError` saying what to do."""
    ports = find_teensy_ports(serial_number)
    if not ports:
        which = f" with serial number {serial_number}" if serial_number else ""
        raise PortNotFoundError(
            f"no Teensy (USB VID 0x16C0, PID 0483/048B/048C){which} found; plug it in, "
            "check the udev rule (hw/README.md), or pass --port (a device path, a pty "
            "path or a socket:// URL; `vinejax emulate` prints one)"
        )
    return ports[0]


@dataclass(frozen=True)
class ReaderEvent:
    """Something that happened to the link (not a packet)."""

    kind: str  # "connected" | "disconnected" | "reconnected" | "stopped"
    time: float  # host time.monotonic()
    wall_time: float  # host time.time()
    port: str
    detail: str = ""


@dataclass
class ReaderStats:
    """Link-level counters of a :class:`SerialReader` (the parser keeps its own)."""

    reads: int = 0
    bytes: int = 0
    connects: int = 0
    disconnects: int = 0
    reconnects: int = 0
    open_failures: int = 0
    queue_overflows: int = 0
    last_error: str = ""
    events: list[ReaderEvent] = field(default_factory=list)

    def as_dict(self) -> dict:
        d = asdict(self)
        d["events"] = [asdict(e) for e in self.events]
        return d


class SerialReader:
    """Read TMAP packets from a port in a background thread.

    Args:
        port: device path, pty path or pyserial URL (``socket://...``); ``None``
            finds a Teensy by USB VID/PID at every (re)connect.
        timeout: seconds the thread waits for data before checking for stop.
        chunk: largest read, bytes.
        queue_size: packets held for the consumer before new ones are dropped.
        exclusive: lock the port (POSIX ``flock``) so no second reader steals bytes.
        reconnect: reopen after a disconnect (else the thread ends).
        backoff: (first, max) seconds between reopen attempts (doubling).
        serial_number: with ``port=None``, only this Teensy.

    Use as a context manager or call :meth:`start` / :meth:`stop`; take items
    with :meth:`get` (a :class:`Packet` or a :class:`ReaderEvent`).
    """

    def __init__(
        self,
        port: str | None = None,
        *,
        timeout: float = 0.05,
        chunk: int = 65536,
        queue_size: int = 8192,
        exclusive: bool = True,
        reconnect: bool = True,
        backoff: tuple[float, float] = (0.05, 1.0),
        serial_number: str | None = None,
    ) -> None:
        if timeout <= 0:
            raise ValueError(f"timeout must be > 0 seconds, got {timeout}")
        if chunk < 1:
            raise ValueError(f"chunk must be >= 1 byte, got {chunk}")
        if queue_size < 1:
            raise ValueError(f"queue_size must be >= 1, got {queue_size}")
        if not 0 < backoff[0] <= backoff[1]:
            raise ValueError(f"backoff must be (first, max) with 0 < first <= max, got {backoff}")
        self.port = port
        self.timeout = float(timeout)
        self.chunk = int(chunk)
        self.exclusive = exclusive
        self.reconnect = reconnect
        self.backoff = (float(backoff[0]), float(backoff[1]))
        self.serial_number = serial_number
        self.parser = PacketParser()
        self.stats = ReaderStats()
        self.queue: queue.Queue[Packet | ReaderEvent] = queue.Queue(maxsize=queue_size)
        self.port_name = port or ""
        self._ser: serial.SerialBase | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()

    # -- public -------------------------------------------------------------
    @property
    def connected(self) -> bool:
        return self._ser is not None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> SerialReader:
        """Open the port (errors raise here, e.g. busy or not found) and start the thread."""
        if self._thread is not None:
            raise RuntimeError("SerialReader.start() called twice")
        self._open()
        self._event("connected")
        self._thread = threading.Thread(target=self._run, name="vinejax-serial", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> None:
        """Stop the thread and close the port (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
        self._close()

    def get(self, timeout: float | None = None) -> Packet | ReaderEvent | None:
        """Next packet or event, or None after ``timeout`` seconds."""
        try:
            return self.queue.get(timeout=timeout)
        except queue.Empty:
            return None

    def __enter__(self) -> SerialReader:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- internals ------------------------------------------------------------
    def _event(self, kind: str, detail: str = "") -> None:
        ev = ReaderEvent(kind, time.monotonic(), time.time(), self.port_name, detail)
        with self._lock:
            self.stats.events.append(ev)
        self._put(ev)

    def _put(self, item: Packet | ReaderEvent) -> None:
        try:
            self.queue.put_nowait(item)
        except queue.Full:
            self.stats.queue_overflows += 1

    def _open(self) -> None:
        url = self.port if self.port else find_teensy_port(self.serial_number)
        self.port_name = url
        ser = serial.serial_for_url(
            url, baudrate=115200, timeout=0, exclusive=self.exclusive, do_not_open=True
        )
        ser.open()
        with contextlib.suppress(Exception):  # harmless where not supported (socket://)
            ser.dtr = True  # Teensy firmware streams while DTR is asserted
        self._ser = ser
        self.stats.connects += 1

    def _close(self) -> None:
        ser, self._ser = self._ser, None
        if ser is not None:
            with contextlib.suppress(Exception):
                ser.close()

    def _wait_readable(self, ser: serial.SerialBase) -> None:
        try:
            fd = ser.fileno()
        except (AttributeError, NotImplementedError, OSError, serial.SerialException):
            fd = None
        if fd is None:  # e.g. loop://: fall back to a short blocking read
            time.sleep(min(self.timeout, 0.005))
            return
        select.select([fd], [], [], self.timeout)

    def _run(self) -> None:
        delay = self.backoff[0]
        while not self._stop.is_set():
            ser = self._ser
            if ser is None:
                if not self.reconnect:
                    break
                try:
                    self._open()
                except (serial.SerialException, OSError, PortNotFoundError, ValueError) as exc:
                    self.stats.open_failures += 1
                    self.stats.last_error = str(exc)
                    self._stop.wait(delay)
                    delay = min(2 * delay, self.backoff[1])
                    continue
                delay = self.backoff[0]
                self.parser.reset()
                self.stats.reconnects += 1
                self._event("reconnected")
                continue
            try:
                self._wait_readable(ser)
                data = ser.read(self.chunk)
            except (serial.SerialException, OSError, TypeError, AttributeError) as exc:
                # TypeError/AttributeError: pyserial internals after the fd vanished
                self.stats.disconnects += 1
                self.stats.last_error = str(exc)
                self._close()
                self._event("disconnected", str(exc))
                continue
            if not data:
                continue
            now = time.monotonic()
            self.stats.reads += 1
            self.stats.bytes += len(data)
            for pkt in self.parser.feed(data, host_time=now):
                self._put(pkt)
        self._close()
        self._event("stopped")
