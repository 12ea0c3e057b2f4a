"""A Teensy capture-device emulator speaking TMAP v1 over a pseudo-terminal or TCP.

It behaves like the firmware in ``hw/firmware/vinejax_teensy``:

* a device sample clock that runs from :meth:`DeviceEmulator.start` (like boot),
  producing one block of ``block`` samples of all channels at a time;
* it streams only while a host holds the port open (pty: the slave side is
  open; TCP: a client is connected), starting with an INFO packet and a
  ``STREAM_START`` packet, then an INFO heartbeat every ``info_interval`` s;
* a ring of ``ring_blocks`` blocks absorbs a slow host; when it is full, blocks
  are dropped and the next packet carries ``DISCONT`` (``sample_index`` jumps);
  writes never block.

Signals come from any ``source(start, n) -> (M, n)`` float callable (full
scale +-1), e.g. :class:`ArraySource` over a numpy array or
:func:`simulated_source` (``vinejax.simulate``, imported lazily). Faults can be
injected (:class:`FaultSpec`): link drops, bit flips, truncations, garbage,
device-side drops and unplugs, each logged in :class:`EmulatorLog`.

The pty link is published as a stable symlink (like ``/dev/serial/by-id``)
that survives unplug/replug, so a reader can reopen the same path.
"""

from __future__ import annotations

import contextlib
import errno
import os
import select
import socket
import tempfile
import threading
import time
import tty
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np

from vinejax.hw import protocol as P

Source = Callable[[int, int], np.ndarray]

FIRMWARE_VERSION = "vinejax-emulator-1"


class ArraySource:
    """Blocks from a fixed (M, T) float array, looping (or zeros past the end).

    Args:
        signals: (M, T) float samples, full scale +-1.
        loop: wrap around at T (else return zeros after the end).
    """

    def __init__(self, signals: np.ndarray, *, loop: bool = True) -> None:
        x = np.asarray(signals, dtype=np.float32)
        if x.ndim != 2 or x.shape[1] < 1:
            raise ValueError(f"signals must be a (M, T) array with T >= 1, got shape {x.shape}")
        self.signals = x
        self.loop = loop

    @property
    def n_channels(self) -> int:
        return self.signals.shape[0]

    def __call__(self, start: int, n: int) -> np.ndarray:
        T = self.signals.shape[1]
        if self.loop:
            idx = (start + np.arange(n)) % T
            return self.signals[:, idx]
        out = np.zeros((self.n_channels, n), dtype=np.float32)
        lo, hi = min(start, T), min(start + n, T)
        out[:, : hi - lo] = self.signals[:, lo:hi]
        return out


def simulated_source(
    mics: np.ndarray,
    source: np.ndarray,
    fs: float = 44100.0,
    *,
    snr_db: float = 13.0,
    field: str = "near",
    seconds: float = 4.0,
    seed: int = 0,
    peak: float = 0.5,
    noise: str = "diffuse",
) -> ArraySource:
    """A looping :class:`ArraySource` of ``vinejax.simulate.simulate_signals`` output.

    Args:
        mics: (M, D) microphone positions, metres.
        source: (D,) source position (near field, m) or unit direction (far field).
        fs: sample rate, Hz.
        snr_db: source-to-noise ratio at the array centre, dB.
        field: "near" or "far".
        seconds: length of the simulated loop, s.
        seed: seed of the jax.random key.
        noise: noise field of ``simulate_signals`` ("diffuse", "white", "none").
        peak: the signals are scaled so their largest |sample| is ``peak`` (full scale 1).
    """
    import jax

    from vinejax.simulate import simulate_signals

    mics = np.asarray(mics, dtype=np.float32)
    n = int(round(seconds * fs))
    if n < 1:
        raise ValueError(f"seconds must give at least one sample, got {seconds}")
    x = np.asarray(
        simulate_signals(
            jax.random.PRNGKey(seed),
            mics,
            np.asarray(source, dtype=np.float32),
            fs,
            n,
            snr_db=snr_db,
            field=field,
            noise=noise,
        ),
        dtype=np.float32,
    )
    m = float(np.max(np.abs(x))) or 1.0
    return ArraySource(x * (peak / m))


@dataclass
class FaultSpec:
    """Faults to inject. Probabilities are per packet (per block for ``device_drop``).

    ``disconnect`` is a list of (t, duration) in seconds of device time: the
    link is unplugged at t and plugged back after duration. With
    ``reboot=True`` an unplug also restarts the device clock and ``seq`` (power
    loss); otherwise the clock keeps running (externally powered board).
    """

    drop: float = 0.0
    corrupt: float = 0.0
    truncate: float = 0.0
    garbage: float = 0.0
    device_drop: float = 0.0
    disconnect: list[tuple[float, float]] = field(default_factory=list)
    reboot: bool = False
    seed: int = 0

    _KEYS = {
        "drop": "drop",
        "corrupt": "corrupt",
        "truncate": "truncate",
        "garbage": "garbage",
        "devdrop": "device_drop",
        "device_drop": "device_drop",
    }

    #: every key :meth:`parse` accepts, with its meaning (the ``--faults`` help lists them)
    KEYS_HELP = {
        "drop": "P: a packet is lost on the link",
        "corrupt": "P: one bit of a packet is flipped (the CRC catches it)",
        "truncate": "P: a packet is cut short",
        "garbage": "P: random bytes are sent before a packet",
        "devdrop": "P (alias device_drop): the device loses a block; the next packet is DISCONT",
        "disconnect": "T[:D]: unplug at device time T s for D s (default 1); repeatable",
        "reboot": "an unplug also restarts the device clock and seq (power loss)",
        "seed": "N: seed of the fault generator (an integer >= 0)",
    }

    @classmethod
    def parse(cls, text: str) -> FaultSpec:
        """Parse ``"drop=0.01,corrupt=0.001,devdrop=0.001,disconnect=5:1,reboot,seed=3"``.

        Keys (see :attr:`KEYS_HELP`): drop, corrupt, truncate, garbage, devdrop
        (probabilities in [0, 1]), disconnect=T[:D] (repeatable; T >= 0, D > 0 seconds,
        D defaults to 1 s), reboot (no value), seed=N (N >= 0). A key given twice (other
        than disconnect) is refused rather than letting the last one win.
        """
        import math

        spec = cls()
        seen: set[str] = set()
        keys = ", ".join(cls.KEYS_HELP)
        for item in filter(None, (s.strip() for s in text.split(","))):
            key, eq, val = item.partition("=")
            key = key.strip().lower()
            val = val.strip()
            if key not in cls._KEYS and key not in ("disconnect", "reboot", "seed"):
                raise ValueError(f"faults: unknown key {key!r} in {text!r}; use {keys}")
            canon = cls._KEYS.get(key, key)
            if canon in seen and canon != "disconnect":
                raise ValueError(f"faults: {key!r} is given twice in {text!r}; give it once")
            seen.add(canon)
            if key in cls._KEYS:
                try:
                    p = float(val)
                except ValueError:
                    p = math.nan
                if not 0.0 <= p <= 1.0:
                    raise ValueError(
                        f"faults: {key} takes a probability in [0, 1] (probabilities are per "
                        "packet), "
                        f"got {val!r} in {item!r}"
                    )
                setattr(spec, canon, p)
            elif key == "disconnect":
                t_txt, _, d_txt = val.partition(":")
                try:
                    t = float(t_txt)
                    d = float(d_txt) if d_txt else 1.0
                except ValueError:
                    t = d = math.nan
                if not (math.isfinite(t) and t >= 0 and math.isfinite(d) and d > 0):
                    raise ValueError(
                        f"faults: disconnect is T[:D] with T >= 0 and D > 0 seconds (e.g. "
                        f"disconnect=5:1), got {item!r}"
                    )
                spec.disconnect.append((t, d))
            elif key == "reboot":
                if eq:
                    raise ValueError(f"faults: reboot takes no value, got {item!r}")
                spec.reboot = True
            else:  # seed
                try:
                    seed = int(val)
                except ValueError:
                    seed = -1
                if seed < 0:
                    raise ValueError(f"faults: seed must be an integer >= 0, got {item!r}")
                spec.seed = seed
        return spec


@dataclass
class EmulatorLog:
    """What the emulator did (for tests and the ``emulate`` command's summary)."""

    blocks_generated: int = 0
    blocks_streamed: int = 0  # queued for the host
    packets_sent: int = 0  # written completely and intact
    bytes_sent: int = 0
    link_dropped: list[int] = field(default_factory=list)  # seq of packets not sent
    corrupted: list[int] = field(default_factory=list)  # seq
    truncated: list[int] = field(default_factory=list)  # seq
    garbage_bytes: int = 0
    device_dropped: list[int] = field(default_factory=list)  # sample_index of dropped blocks
    overflow_blocks: int = 0  # dropped because the host did not keep up (ring full)
    host_opens: int = 0
    host_closes: int = 0
    unplugs: list[tuple[float, float]] = field(default_factory=list)  # (device time, duration)

    def as_dict(self) -> dict:
        return asdict(self)


class _PtyLink:
    """Pseudo-terminal: the host opens the slave through a stable symlink."""

    def __init__(self, link_dir: str) -> None:
        self.dir = link_dir
        self.path = os.path.join(link_dir, "ttyVINEJAX0")
        self.master: int | None = None
        self.plug()

    @property
    def url(self) -> str:
        return self.path

    def plug(self) -> None:
        m, s = os.openpty()
        tty.setraw(s)  # no echo / line editing even before the host configures it
        name = os.ttyname(s)
        os.close(s)
        os.set_blocking(m, False)
        tmp = self.path + ".tmp"
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        os.symlink(name, tmp)
        os.replace(tmp, self.path)
        self.master = m

    def unplug(self) -> None:
        if self.master is not None:
            os.close(self.master)
            self.master = None
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path)

    def host_open(self) -> bool:
        if self.master is None:
            return False
        ev = select.poll()
        ev.register(self.master, select.POLLIN | select.POLLHUP)
        hup = False
        for _, mask in ev.poll(0):
            if mask & select.POLLHUP:
                hup = True
            elif mask & select.POLLIN:
                with contextlib.suppress(OSError):
                    os.read(self.master, 4096)  # bytes from the host (ignored)
        return not hup

    def write(self, data: bytes | memoryview) -> int:
        if self.master is None:
            return 0
        try:
            return os.write(self.master, data)
        except BlockingIOError:
            return 0
        except OSError as exc:
            if exc.errno in (errno.EIO, errno.EAGAIN):
                return 0
            raise

    def wait_writable(self, timeout: float) -> None:
        if self.master is not None:
            select.select([], [self.master], [], timeout)
        else:
            time.sleep(timeout)

    def close(self) -> None:
        self.unplug()


class _TcpLink:
    """TCP server: one client at a time (later ones are refused, like an exclusive open)."""

    def __init__(self, host: str, port: int) -> None:
        self.host = host
        self.port = port
        self.server: socket.socket | None = None
        self.client: socket.socket | None = None
        self.plug()

    @property
    def url(self) -> str:
        return f"socket://{self.host}:{self.port}"

    def plug(self) -> None:
        srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        srv.bind((self.host, self.port))
        srv.listen(4)
        srv.setblocking(False)
        self.port = srv.getsockname()[1]
        self.server = srv

    def unplug(self) -> None:
        for s in (self.client, self.server):
            if s is not None:
                with contextlib.suppress(OSError):
                    s.close()
        self.client = self.server = None

    def host_open(self) -> bool:
        if self.server is None:
            return False
        while True:  # accept pending connections
            try:
                c, _ = self.server.accept()
            except (BlockingIOError, OSError):
                break
            if self.client is None:
                c.setblocking(False)
                c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                self.client = c
            else:
                c.close()  # busy
        if self.client is not None:
            try:
                data = self.client.recv(4096)
                if data == b"":
                    self.client.close()
                    self.client = None
            except BlockingIOError:
                pass
            except OSError:
                self.client.close()
                self.client = None
        return self.client is not None

    def write(self, data: bytes | memoryview) -> int:
        if self.client is None:
            return 0
        try:
            return self.client.send(data)
        except BlockingIOError:
            return 0
        except OSError:
            self.client.close()
            self.client = None
            return 0

    def wait_writable(self, timeout: float) -> None:
        if self.client is not None:
            select.select([], [self.client], [], timeout)
        else:
            time.sleep(timeout)

    def close(self) -> None:
        self.unplug()


class DeviceEmulator:
    """Stream a source in TMAP v1 like the Teensy firmware, over a pty or TCP.

    Args:
        source: ``source(start, n) -> (M, n)`` float samples (full scale +-1),
            or an (M, T) array (looped).
        fs: sample rate, Hz (sent in every header; also the real-time pace).
        block: samples per channel per packet (128 like the Audio library).
        sample_format: wire format (S16 like the stock Audio library, or S32).
        transport: "pty" or "tcp".
        host, tcp_port: TCP address (port 0 picks a free one).
        realtime: pace the device clock at ``fs * speed``; with False, blocks are
            produced only as fast as the host reads (no overflow ever, for tests).
        speed: real-time factor.
        ring_blocks: device ring capacity in blocks (128 blocks = 371 ms).
        max_blocks: stop producing after this many blocks (None: forever).
        faults: faults to inject.
        info_interval: seconds between INFO heartbeats.
        settle: seconds to wait after the host opens before streaming (the
            Teensy's USB serial reports "open" 15 ms after DTR rises).
    """

    def __init__(
        self,
        source: Source | np.ndarray,
        *,
        fs: int = 44100,
        block: int = P.BLOCK_SAMPLES,
        sample_format: int = P.SampleFormat.S16,
        transport: str = "pty",
        host: str = "127.0.0.1",
        tcp_port: int = 0,
        realtime: bool = True,
        speed: float = 1.0,
        ring_blocks: int = 128,
        max_blocks: int | None = None,
        faults: FaultSpec | None = None,
        info_interval: float = 1.0,
        settle: float = 0.02,
        info: dict | None = None,
    ) -> None:
        if not callable(source):
            source = ArraySource(np.asarray(source))
        if transport not in ("pty", "tcp"):
            raise ValueError(f"transport must be 'pty' or 'tcp', got {transport!r}")
        if not (fs > 0 and block >= 1 and ring_blocks >= 1 and 0 < speed < float("inf")):
            raise ValueError(
                f"fs, block, ring_blocks and speed must be positive (speed finite), got fs={fs}, "
                f"block={block}, ring_blocks={ring_blocks}, speed={speed}"
            )
        P.check_format(sample_format)
        probe = np.asarray(source(0, block))
        if probe.ndim != 2 or probe.shape[1] != block:
            raise ValueError(
                f"source(start, n) must return an (M, n) array, got shape {probe.shape} "
                f"for n={block}"
            )
        self.source = source
        self.n_channels = probe.shape[0]
        if not 1 <= self.n_channels <= 255:
            raise ValueError(f"source must give 1..255 channels, got {self.n_channels}")
        self.fs = int(fs)
        self.block = int(block)
        self.sample_format = int(sample_format)
        self.transport = transport
        self.realtime = realtime
        self.speed = float(speed)
        self.ring_blocks = int(ring_blocks)
        self.max_blocks = max_blocks
        self.faults = faults or FaultSpec()
        self.info_interval = float(info_interval)
        self.settle = float(settle)
        self.extra_info = dict(info or {})
        self.log = EmulatorLog()
        self._rng = np.random.default_rng(self.faults.seed)
        self._host, self._tcp_port = host, tcp_port
        self._link: _PtyLink | _TcpLink | None = None
        self._tmpdir: tempfile.TemporaryDirectory | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.done = threading.Event()  # set when max_blocks were produced and sent
        self.error: BaseException | None = None
        self._discont = False

    # -- public -------------------------------------------------------------
    @property
    def url(self) -> str:
        """What to pass as ``--port`` / ``SerialReader(port=...)``."""
        if self._link is None:
            raise RuntimeError("DeviceEmulator.url is known after start()")
        return self._link.url

    def start(self) -> str:
        """Create the link, start the device thread, return :attr:`url`."""
        if self._thread is not None:
            raise RuntimeError("DeviceEmulator.start() called twice")
        if self.transport == "pty":
            self._tmpdir = tempfile.TemporaryDirectory(prefix="vinejax-emu-")
            self._link = _PtyLink(self._tmpdir.name)
        else:
            self._link = _TcpLink(self._host, self._tcp_port)
        self._thread = threading.Thread(target=self._run_safe, name="vinejax-emu", daemon=True)
        self._thread.start()
        return self.url

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
        if self._link is not None:
            self._link.close()
        if self._tmpdir is not None:
            self._tmpdir.cleanup()
            self._tmpdir = None

    def __enter__(self) -> DeviceEmulator:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def expected(self, start_index: int, n: int) -> np.ndarray:
        """The float samples the host must decode for device samples [start, start+n): (M, n)."""
        x = np.asarray(self.source(start_index, n), dtype=np.float64).T
        return P.raw_to_float(P.float_to_raw(x, self.sample_format), self.sample_format).T

    # -- device loop ------------------------------------------------------------
    def _info(self) -> dict:
        return {
            "firmware": FIRMWARE_VERSION,
            "emulated": True,
            "sample_rate": self.fs,
            "block_samples": self.block,
            "n_channels": self.n_channels,
            "sample_format": P.SampleFormat(self.sample_format).name,
            "ring_blocks": self.ring_blocks,
            "lost_blocks": self.log.overflow_blocks + len(self.log.device_dropped),
            **self.extra_info,
        }

    def _run_safe(self) -> None:
        try:
            self._run()
        except BaseException as exc:  # surfaced through .error for tests/commands
            self.error = exc
            raise
        finally:
            self.done.set()

    def _run(self) -> None:
        link = self._link
        assert link is not None
        rng, faults = self._rng, self.faults
        dt = self.block / self.fs / self.speed
        t0 = time.monotonic()
        k = 0  # device block counter (sample clock = k * block)
        seq = 0
        ring: deque[tuple[int, np.ndarray, int]] = deque()  # (sample_index, raw, flags)
        out = b""
        outpos = 0
        streaming = False
        open_since: float | None = None
        pending_flags = 0
        next_info = 0.0
        unplugs = sorted(faults.disconnect)
        plugged_at: float | None = None  # device time to plug back in
        clock_origin = t0

        def dev_time() -> float:
            return (time.monotonic() - clock_origin) * self.speed

        while not self._stop.is_set():
            now = time.monotonic()
            td = dev_time()
            # --- scheduled unplug / replug
            if plugged_at is None and unplugs and td >= unplugs[0][0]:
                t_un, dur = unplugs.pop(0)
                link.unplug()
                self.log.unplugs.append((t_un, dur))
                plugged_at = td + dur
                streaming, open_since, ring, out, outpos = False, None, deque(), b"", 0
            if plugged_at is not None:
                if td < plugged_at:  # the clock keeps running (blocks are discarded later)
                    self._stop.wait(0.002)
                    continue
                plugged_at = None
                if faults.reboot:
                    clock_origin = time.monotonic()
                    unplugs = [(t - td, d) for t, d in unplugs]
                    k, seq = 0, 0
                    td = 0.0
                link.plug()
            # --- host presence (DTR)
            is_open = link.host_open()
            if is_open and not streaming:
                if open_since is None:
                    open_since = now
                    self.log.host_opens += 1
                if now - open_since >= self.settle:
                    streaming = True
                    pending_flags = P.Flag.STREAM_START | P.Flag.DISCONT
                    next_info = 0.0
            elif not is_open:
                if streaming:
                    self.log.host_closes += 1
                streaming, open_since = False, None
                ring.clear()
                out, outpos = b"", 0
            # --- produce blocks
            if self.realtime:
                due = int((now - clock_origin) / dt) + 1
                while k < due and (self.max_blocks is None or k < self.max_blocks):
                    self._produce(k, streaming, ring, rng)
                    k += 1
            else:
                while (
                    streaming
                    and len(ring) < self.ring_blocks
                    and (self.max_blocks is None or k < self.max_blocks)
                ):
                    self._produce(k, streaming, ring, rng)
                    k += 1
            # --- transmit (never blocks)
            while streaming:
                if outpos < len(out):
                    n = link.write(memoryview(out)[outpos:])
                    outpos += n
                    self.log.bytes_sent += n
                    if outpos < len(out):
                        break
                    continue
                if td >= next_info:
                    next_info = td + self.info_interval
                    out = P.encode_info(
                        self._info(),
                        seq=seq,
                        sample_index=k * self.block,
                        flags=pending_flags & P.Flag.STREAM_START,
                    )
                    pending_flags &= ~P.Flag.STREAM_START
                    outpos, seq = 0, (seq + 1) % (1 << 32)
                    self.log.packets_sent += 1
                    continue
                if not ring:
                    break
                sidx, raw, fl = ring.popleft()
                pkt = P.encode_packet(
                    P.encode_raw(raw, self.sample_format),
                    flags=fl | pending_flags,
                    seq=seq,
                    sample_index=sidx,
                    t_us=int(((sidx + self.block) / self.fs) * 1e6),
                    sample_rate=self.fs,
                    n_samples=self.block,
                    n_channels=self.n_channels,
                    sample_format=self.sample_format,
                )
                pending_flags = 0
                out, outpos = self._inject(pkt, seq, rng), 0
                seq = (seq + 1) % (1 << 32)
            if (
                self.max_blocks is not None
                and k >= self.max_blocks
                and streaming
                and not ring
                and outpos >= len(out)
            ):
                self.done.set()
            # --- pace
            if self.realtime:
                wake = clock_origin + k * dt
                wait = max(0.0, min(wake - time.monotonic(), 0.002))
                if outpos < len(out):
                    link.wait_writable(wait)
                else:
                    self._stop.wait(wait)
            elif outpos < len(out):
                link.wait_writable(0.005)
            elif not streaming or (self.max_blocks is not None and k >= self.max_blocks):
                self._stop.wait(0.002)

    def _produce(self, k: int, streaming: bool, ring: deque, rng: np.random.Generator) -> None:
        self.log.blocks_generated += 1
        sidx = k * self.block
        if not streaming:
            return  # nobody listening: the firmware flushes its ring
        if self.faults.device_drop and rng.random() < self.faults.device_drop:
            self.log.device_dropped.append(sidx)
            self._discont = True
            return
        if len(ring) >= self.ring_blocks:
            self.log.overflow_blocks += 1
            self._discont = True
            return
        x = np.asarray(self.source(sidx, self.block), dtype=np.float64).T
        raw = P.float_to_raw(x, self.sample_format)
        flags = P.Flag.DISCONT if self._discont else 0
        if self.sample_format != P.SampleFormat.F32 and np.any(np.abs(x) >= 1.0):
            flags |= P.Flag.CLIP
        self._discont = False
        ring.append((sidx, raw, int(flags)))
        self.log.blocks_streamed += 1

    def _inject(self, pkt: bytes, seq: int, rng: np.random.Generator) -> bytes:
        f = self.faults
        prefix = b""
        if f.garbage and rng.random() < f.garbage:
            g = rng.integers(0, 256, int(rng.integers(1, 200)), dtype=np.uint8).tobytes()
            self.log.garbage_bytes += len(g)
            prefix = g
        if f.drop and rng.random() < f.drop:
            self.log.link_dropped.append(seq)
            return prefix
        if f.corrupt and rng.random() < f.corrupt:
            b = bytearray(pkt)
            bit = int(rng.integers(0, 8 * len(b)))
            b[bit // 8] ^= 1 << (bit % 8)
            self.log.corrupted.append(seq)
            return prefix + bytes(b)
        if f.truncate and rng.random() < f.truncate:
            self.log.truncated.append(seq)
            return prefix + pkt[: int(rng.integers(1, len(pkt)))]
        self.log.packets_sent += 1
        return prefix + pkt
