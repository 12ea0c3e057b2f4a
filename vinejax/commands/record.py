"""``vinejax record``: record a Teensy (or emulator) stream to WAV + JSON sidecar.

Writes ``DIR/audio.wav`` (sample-exact multichannel PCM) and
``DIR/recording.json`` incrementally; stops after ``--seconds`` of device samples
(exactly ``round(seconds * fs)``, gaps included) or cleanly on Ctrl-C / SIGTERM. A
recording killed outright keeps everything up to the last flush (``--flush``
seconds). What the device did not deliver is stated: gaps between segments, and at
the end ``end_loss`` (the device vanished for good, or stopped sending) in the
sidecar and the summary.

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

from vinejax.commands.argtypes import positive_float
from vinejax.commands.emulate import (
    add_emulator_arguments,
    add_field_argument,
    add_geometry_arguments,
)

ADD_EVENTS_HELP = (
    "add eversion events to the recording in --out and exit: a text file with one "
    "'mic,time_s' line per event (channel index from 0, host seconds since the recording "
    "started; '#' comments, blank lines and a first header line are skipped). Refused, "
    "with the line number, before anything is written: a line that is not two numbers, a "
    "negative or non-finite time, a time past the recording's end, a channel the recording "
    "does not have, and a microphone with two events (in the file or already in the "
    "recording: add --overwrite to replace the recording's events)"
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    src = p.add_mutually_exclusive_group()
    src.add_argument(
        "--port",
        default=None,
        help="device path, pty path or socket:// URL (default: the Teensy found by USB id)",
    )
    src.add_argument("--emulate", action="store_true", help="record from a built-in emulator")
    p.add_argument(
        "--out",
        required=True,
        metavar="DIR",
        help="output directory (created; one that already holds a recording needs --overwrite)",
    )
    p.add_argument(
        "--seconds",
        type=positive_float,
        default=None,
        help="record exactly round(S * fs) device samples (gaps count as recorded time; a "
        "device that stops short is reported); default: until Ctrl-C",
    )
    p.add_argument(
        "--flush",
        type=positive_float,
        default=0.25,
        help="seconds between flushes to disk, > 0: a killed recorder loses at most this (0.25)",
    )
    p.add_argument("--fsync", action="store_true", help="fsync at each flush (survives power loss)")
    p.add_argument("--add-events", default=None, metavar="FILE", help=ADD_EVENTS_HELP)
    p.add_argument(
        "--no-mark", action="store_true", help="do not read eversion marks from the terminal"
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace a recording already in --out; with --add-events, replace the recording's "
        "eversion events instead of adding to them",
    )
    add_geometry_arguments(p)
    add_field_argument(p)
    add_emulator_arguments(p)


#: emulator options and their defaults: given without --emulate they would be ignored
_EMULATOR_ONLY = {
    "source": None,
    "azimuth": None,
    "faults": None,
    "snr": 13.0,
    "noise": "diffuse",
    "format": "s16",
    "seed": 0,
    "loop_seconds": 4.0,
    "field": "near",
}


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


def _add_events(args: argparse.Namespace) -> int:
    from vinejax.cli import CommandError
    from vinejax.hw.recorder import add_eversion_events, read_eversion_file

    extra = [f for f, on in (("--emulate", args.emulate), ("--port", args.port)) if on]
    if args.seconds is not None:
        extra.append("--seconds")
    if extra:
        raise CommandError(
            "--add-events edits the recording in --out and records nothing; drop "
            + ", ".join(extra)
        )
    try:
        rows = read_eversion_file(args.add_events)
    except OSError as exc:
        raise CommandError(f"--add-events {args.add_events}: {exc.strerror or exc}") from None
    except ValueError as exc:
        raise CommandError(f"--add-events {exc}") from None
    try:
        meta = add_eversion_events(
            args.out,
            [(mic, t) for _, mic, t in rows],
            replace=args.overwrite,
            lines=[f"{args.add_events}:{n}" for n, _, _ in rows],
        )
    except OSError as exc:
        raise CommandError(f"--out {args.out}: {exc.strerror or exc}") from None
    except ValueError as exc:
        raise CommandError(f"--add-events {exc}") from None
    verb = "replaced by" if args.overwrite else "added"
    print(f"{args.out}: {len(rows)} eversion events {verb}; {len(meta['eversion_events'])} in all")
    return 0


def _summary(out: str, rec) -> tuple[str, str | None]:
    """The closing line and a warning about what is missing (or None)."""
    m = rec.meta
    fs = m["sample_rate"] or 1
    gaps = m["gaps"]
    line = (
        f"{out}: {rec.frames} frames ({rec.frames / fs:.2f} s) x {m['n_channels']} ch, "
        f"{len(gaps)} gaps"
    )
    if gaps:
        line += f" ({sum(g['missing_samples'] for g in gaps) / fs:.3f} s missing)"
    line += f", {len(m['eversion_events'])} eversion events"
    loss = m.get("end_loss")
    warn = None
    if loss is not None:
        at = f"{loss['time_s']:.2f} s"
        what = {
            "disconnect": f"the device disconnected at {at} and did not come back",
            "stalled": f"the device stopped sending audio at {at}",
            "interrupted": f"stopped at {at}, before the requested duration",
        }.get(loss["reason"], f"the stream ended at {at} ({loss['reason']})")
        dur = loss.get("duration_s")
        amount = "" if dur is None else f"{'~' if loss['estimated'] else ''}{dur:.3f} s "
        line += f", {amount}lost at the end"
        warn = f"{amount}not recorded at the end: {what}"
        if m.get("requested_samples"):
            warn += (
                f"; {m['covered_samples']} of the {m['requested_samples']} samples asked for "
                f"({m['requested_duration_s']:g} s)"
            )
    if m["n_channels"] is None:
        warn = "no audio arrived from the device" + ("" if warn is None else f"; {warn}")
    return line, warn


def run(args: argparse.Namespace) -> int:
    import os

    from vinejax.cli import CommandError
    from vinejax.commands.argtypes import check_writable

    if args.add_events:
        return _add_events(args)

    from vinejax.hw.recorder import SIDECAR_NAME, Recorder, record_from_reader

    check_writable(args.out, "--out", directory=True)
    if os.path.exists(os.path.join(args.out, SIDECAR_NAME)) and not args.overwrite:
        raise CommandError(
            f"--out {args.out} already holds a recording ({SIDECAR_NAME}); choose another "
            "--out or pass --overwrite to replace it"
        )
    if not args.emulate:
        given = [
            "--" + k.replace("_", "-")
            for k, default in _EMULATOR_ONLY.items()
            if getattr(args, k) != default
        ]
        if given:
            raise CommandError(
                f"{', '.join(given)} configure the emulator; add --emulate, or drop them when "
                "recording a device"
            )

    from vinejax.hw.serial_reader import PortNotFoundError, SerialReader

    mics = None
    emu = None
    if args.emulate:
        from vinejax.commands.emulate import build_emulator, start_emulator

        emu, mics, _ = build_emulator(args, command="record")
        port = start_emulator(emu)
    else:
        port = args.port
        if args.mics or args.preset:
            from vinejax.commands.emulate import mics_from_args

            mics = mics_from_args(args)
    try:
        reader = SerialReader(port).start()
    except PortNotFoundError as exc:
        raise CommandError(str(exc)) from None
    except Exception as exc:  # OSError, ValueError, serial.SerialException (busy, missing)
        if emu:
            emu.stop()
        where = f"--port {port}" if port else "the Teensy found by USB id"
        raise CommandError(
            f"{where}: cannot open it ({exc}); give a device path, a pty path or a "
            "socket://HOST:PORT URL (`vinejax emulate` prints one)"
        ) from None
    try:
        rec = Recorder(
            args.out,
            mics=mics,
            flush_interval=args.flush,
            fsync=args.fsync,
            overwrite=args.overwrite,
            duration_s=args.seconds,
            metadata={"port": reader.port_name, "emulated": bool(args.emulate)},
        )
    except (OSError, ValueError) as exc:
        reader.stop()
        if emu:
            emu.stop()
        raise CommandError(f"--out {args.out}: {exc}") from None

    stop = threading.Event()
    lock = threading.Lock()
    # Ctrl-C / SIGTERM end the loop between packets, so the files close cleanly
    old_handlers = {
        sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)
    }
    if sys.stdin is not None and sys.stdin.isatty() and not args.no_mark:
        threading.Thread(
            target=_mark_thread, args=(rec, mics.shape[0] if mics is not None else 99, stop, lock),
            daemon=True,
        ).start()  # fmt: skip
        print("recording; Enter marks the next everted microphone, Ctrl-C stops", file=sys.stderr)
    t0 = time.monotonic()
    last_print = [0.0]

    def progress(_pkt) -> None:
        now = time.monotonic()
        if now - last_print[0] < 1.0:
            return
        last_print[0] = now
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

    def event(ev) -> None:
        lead = "\n" if last_print[0] else ""  # end the progress line
        print(f"{lead}  link {ev.kind} {ev.detail}".rstrip(), file=sys.stderr)

    error = None
    why = "stopped"
    try:
        why = record_from_reader(
            reader, rec, stop=stop, on_packet=progress, on_event=event, lock=lock
        )
    except (ValueError, OverflowError) as exc:  # stream format change, 4 GiB WAV limit
        error = str(exc)
    except KeyboardInterrupt:
        pass
    finally:
        interrupted = stop.is_set() or why == "stopped"
        stop.set()
        reader.stop()
        if emu:
            emu.stop()
        with lock:
            rec.update_stats(reader.parser.stats.as_dict(), reader.stats.as_dict())
            rec.close(interrupted=interrupted)
        for sig, h in old_handlers.items():
            signal.signal(sig, h)
    line, warn = _summary(args.out, rec)
    print("\n" + line, file=sys.stderr)
    if error:
        raise CommandError(error)
    if warn:
        print(f"vinejax record: warning: {warn}", file=sys.stderr)
    return 0
