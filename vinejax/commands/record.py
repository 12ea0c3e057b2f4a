"""``vinejax record``: record a Teensy (or emulator) stream to WAV + JSON sidecar.

Writes ``DIR/audio.wav`` (sample-exact multichannel PCM) and
``DIR/recording.json`` incrementally; stops after ``--seconds`` or cleanly on
Ctrl-C / SIGTERM. A recording killed outright keeps everything up to the last
flush (``--flush`` seconds).

Eversion events ("microphone k cleared the tail"): while recording from a
terminal, press Enter to mark the next microphone (0, 1, 2, ... in order) or
type a channel number and Enter. Afterwards: ``vinejax record --out DIR
--add-events times.csv`` with lines ``mic,time_s`` (seconds since the
recording started).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time

from vinejax.commands.emulate import add_emulator_arguments, add_geometry_arguments


def add_arguments(p: argparse.ArgumentParser) -> None:
    src = p.add_mutually_exclusive_group()
    src.add_argument("--port", default=None, help="device path, pty path or socket:// URL")
    src.add_argument("--emulate", action="store_true", help="record from a built-in emulator")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--seconds", type=float, default=None, help="stop after S seconds")
    p.add_argument("--flush", type=float, default=0.25, help="seconds between flushes (0.25)")
    p.add_argument("--fsync", action="store_true", help="fsync at each flush")
    p.add_argument(
        "--add-events",
        default=None,
        metavar="FILE",
        help="add eversion events (mic,time_s lines) to the recording in --out and exit",
    )
    p.add_argument(
        "--no-mark", action="store_true", help="do not read eversion marks from the terminal"
    )
    p.add_argument("--overwrite", action="store_true", help="replace a recording in --out")
    add_geometry_arguments(p)
    p.add_argument("--field", choices=["near", "far"], default="near", help=argparse.SUPPRESS)
    add_emulator_arguments(p)


def _mark_thread(rec, n_mics: int, stop: threading.Event, lock: threading.Lock) -> None:
    nxt = 0
    for line in sys.stdin:
        if stop.is_set():
            break
        text = line.strip()
        try:
            mic = int(text) if text else nxt
        except ValueError:
            print(f"  (type a channel number 0..{n_mics - 1} or just Enter)", file=sys.stderr)
            continue
        try:
            with lock:
                ev = rec.mark_eversion(mic)
        except ValueError as exc:
            print(f"  {exc}", file=sys.stderr)
            continue
        nxt = mic + 1
        print(f"  eversion: mic {mic} at {ev['time_s']:.2f} s", file=sys.stderr)


def run(args: argparse.Namespace) -> int:
    from vinejax.cli import CommandError
    from vinejax.hw.recorder import Recorder, add_eversion_events, parse_eversion_file

    if args.add_events:
        try:
            meta = add_eversion_events(args.out, parse_eversion_file(args.add_events))
        except (OSError, ValueError) as exc:
            raise CommandError(str(exc)) from None
        print(f"{args.out}: {len(meta['eversion_events'])} eversion events")
        return 0

    from vinejax.hw.serial_reader import PortNotFoundError, ReaderEvent, SerialReader

    mics = None
    emu = None
    if args.emulate:
        from vinejax.commands.emulate import build_emulator

        emu, mics, _ = build_emulator(args)
        port = emu.start()
    else:
        port = args.port
        if args.mics or args.preset:
            from vinejax.commands.emulate import mics_from_args

            mics = mics_from_args(args)
    try:
        reader = SerialReader(port).start()
    except (PortNotFoundError, OSError, ValueError) as exc:
        if emu:
            emu.stop()
        raise CommandError(str(exc)) from None
    except Exception as exc:  # serial.SerialException (busy, missing)
        if emu:
            emu.stop()
        raise CommandError(f"cannot open {port or 'Teensy'}: {exc}") from None
    try:
        rec = Recorder(
            args.out,
            mics=mics,
            flush_interval=args.flush,
            fsync=args.fsync,
            overwrite=args.overwrite,
            metadata={"port": reader.port_name, "emulated": bool(args.emulate)},
        )
    except (FileExistsError, ValueError) as exc:
        reader.stop()
        if emu:
            emu.stop()
        raise CommandError(str(exc)) from None

    stop = threading.Event()
    lock = threading.Lock()
    # Ctrl-C / SIGTERM end the loop between packets, so the files close cleanly
    old_handlers = {
        sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)
    }
    if sys.stdin.isatty() and not args.no_mark:
        threading.Thread(
            target=_mark_thread, args=(rec, mics.shape[0] if mics is not None else 99, stop, lock),
            daemon=True,
        ).start()  # fmt: skip
        print("recording; Enter marks the next everted microphone, Ctrl-C stops", file=sys.stderr)
    t0 = time.monotonic()
    t_end = None if args.seconds is None else t0 + args.seconds
    last_print = 0.0
    error = None
    try:
        while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
            item = reader.get(0.1)
            if item is None:
                continue
            with lock:
                if isinstance(item, ReaderEvent):
                    rec.note_link_event(item.kind, item.detail)
                    print(f"  link {item.kind} {item.detail}", file=sys.stderr)
                    continue
                try:
                    rec.write_packet(item)
                except ValueError as exc:
                    error = str(exc)
                    break
                now = time.monotonic()
                if now - last_print >= 1.0:
                    rec.update_stats(reader.parser.stats.as_dict(), reader.stats.as_dict())
                    st = reader.parser.stats
                    fs = rec.meta["sample_rate"] or 1
                    print(
                        f"\r{now - t0:7.1f} s  {rec.frames / fs:7.1f} s audio  "
                        f"gaps {len(rec.meta['gaps'])}  lost pkts {st.packets_lost}  "
                        f"dev drops {st.device_drops}  bad crc {st.bad_crc}",
                        end="",
                        file=sys.stderr,
                        flush=True,
                    )
                    last_print = now
    except KeyboardInterrupt:
        pass
    finally:
        stop.set()
        reader.stop()
        if emu:
            emu.stop()
        with lock:
            rec.update_stats(reader.parser.stats.as_dict(), reader.stats.as_dict())
            rec.close()
        for sig, h in old_handlers.items():
            signal.signal(sig, h)
    fs = rec.meta["sample_rate"] or 1
    print(
        f"\n{args.out}: {rec.frames} frames ({rec.frames / fs:.2f} s) x "
        f"{rec.meta['n_channels']} ch, {len(rec.meta['gaps'])} gaps, "
        f"{len(rec.meta['eversion_events'])} eversion events",
        file=sys.stderr,
    )
    if error:
        raise CommandError(error)
    return 0
