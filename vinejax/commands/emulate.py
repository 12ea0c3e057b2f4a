"""``vinejax emulate``: run the Teensy device emulator and print its port.

The first line on stdout is the port (a pseudo-terminal path or a
``socket://`` URL) that ``--port`` of ``record`` and ``live`` accepts; the
emulator then streams simulated array signals in TMAP v1 until Ctrl-C or
``--seconds``. A summary of what was sent (and every injected fault) goes to
stderr at the end.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

#: The paper's demonstration distance: 0.5 m from the array centre, at 60 degrees.
DEFAULT_NEAR_SOURCE = (0.25, 0.4330127)
#: The paper's far-field placement experiment: azimuth 290 degrees.
DEFAULT_FAR_AZIMUTH = 290.0


def add_geometry_arguments(p: argparse.ArgumentParser) -> None:
    """--preset / --mics options shared by emulate, record and live."""
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--preset",
        default=None,
        help="array preset of vinejax.geometry (default: circle, the paper's r = 0.33 m loop)",
    )
    g.add_argument(
        "--mics",
        default=None,
        metavar="FILE",
        help="microphone positions JSON: [[x, y], ...] or {'mics': [...]} (metres)",
    )


def mics_from_args(args: argparse.Namespace, *, default: str | None = "circle"):
    """(M, D) float64 mic positions from --mics / --preset (None: neither and no default)."""
    import numpy as np

    from vinejax.cli import CommandError

    if getattr(args, "mics", None):
        from vinejax.geometry import load_mics

        try:
            return np.asarray(load_mics(args.mics), dtype=np.float64)
        except (OSError, ValueError) as exc:
            raise CommandError(f"--mics {args.mics}: {exc}") from None
    name = getattr(args, "preset", None) or default
    if name is None:
        return None
    from vinejax.geometry import list_presets, preset

    if name not in list_presets():
        raise CommandError(f"--preset must be one of {sorted(list_presets())}, got {name!r}")
    return np.asarray(preset(name).positions(), dtype=np.float64)


def source_from_args(args: argparse.Namespace, mics, field: str):
    """(D,) source position (near) or unit direction (far) from --source / --azimuth."""
    import numpy as np

    from vinejax.cli import CommandError

    d = mics.shape[1]
    if field == "far":
        if args.source is not None:
            u = np.zeros(d)
            u[: len(args.source)] = args.source
            n = np.linalg.norm(u)
            if not n > 0:
                raise CommandError("--source for the far field is a direction; it must be non-zero")
            return u / n
        az = np.deg2rad(DEFAULT_FAR_AZIMUTH if args.azimuth is None else args.azimuth)
        u = np.zeros(d)
        u[:2] = np.cos(az), np.sin(az)
        return u
    if args.azimuth is not None:
        raise CommandError("--azimuth is for --field far; give --source X Y in the near field")
    s = np.zeros(d)
    s[:2] = DEFAULT_NEAR_SOURCE
    if args.source is not None:
        if len(args.source) not in (2, 3) or len(args.source) > d:
            raise CommandError(f"--source needs {d} coordinates (m) for a {d}-D array")
        s[: len(args.source)] = args.source
        return s
    return s + mics.mean(axis=0)


def add_emulator_arguments(p: argparse.ArgumentParser) -> None:
    """Signal and link options of the emulator (shared with ``live --emulate``)."""
    p.add_argument("--source", type=float, nargs="+", metavar="X", help="source X Y [Z] in metres")
    p.add_argument("--azimuth", type=float, default=None, help="far-field source azimuth, degrees")
    p.add_argument("--snr", type=float, default=13.0, help="SNR at the array centre, dB (13)")
    p.add_argument(
        "--noise", choices=["diffuse", "white"], default="diffuse", help="noise field (diffuse)"
    )
    p.add_argument("--faults", default="", help="e.g. drop=0.01,corrupt=0.001,disconnect=5:1")
    p.add_argument("--format", choices=["s16", "s32"], default="s16", help="wire sample format")
    p.add_argument("--seed", type=int, default=0, help="simulation seed")
    p.add_argument(
        "--loop-seconds", type=float, default=4.0, help="length of the simulated loop, s (4)"
    )


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_geometry_arguments(p)
    add_emulator_arguments(p)
    p.add_argument("--field", choices=["near", "far"], default="near")
    p.add_argument(
        "--tcp",
        type=int,
        nargs="?",
        const=0,
        default=None,
        metavar="PORT",
        help="serve TCP on 127.0.0.1:PORT (0/empty: any free port) instead of a pty",
    )
    p.add_argument("--seconds", type=float, default=None, help="stop after S seconds")
    p.add_argument("--speed", type=float, default=1.0, help="real-time factor (1)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")


def build_emulator(args: argparse.Namespace, *, transport: str = "pty", tcp_port: int = 0):
    """A :class:`DeviceEmulator` for the parsed emulator arguments (started by the caller)."""
    from vinejax.cli import CommandError
    from vinejax.hw.emulator import DeviceEmulator, FaultSpec, simulated_source
    from vinejax.hw.protocol import SampleFormat

    field = getattr(args, "field", "near")
    mics = mics_from_args(args)
    src = source_from_args(args, mics, field)
    try:
        faults = FaultSpec.parse(args.faults or "")
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    sig = simulated_source(
        mics,
        src,
        44100,
        snr_db=args.snr,
        field=field,
        seconds=args.loop_seconds,
        seed=args.seed,
        noise=args.noise,
    )
    emu = DeviceEmulator(
        sig,
        sample_format=SampleFormat.S16 if args.format == "s16" else SampleFormat.S32,
        transport=transport,
        tcp_port=tcp_port,
        speed=getattr(args, "speed", 1.0),
        faults=faults,
        info={
            "mics": mics.tolist(),
            "source": src.tolist(),
            "field": field,
            "snr_db": args.snr,
        },
    )
    return emu, mics, src


def run(args: argparse.Namespace) -> int:
    emu, mics, src = build_emulator(
        args,
        transport="tcp" if args.tcp is not None else "pty",
        tcp_port=args.tcp or 0,
    )
    url = emu.start()
    print(url, flush=True)
    print(
        f"vinejax emulate: {mics.shape[0]} mics, source {src.round(3).tolist()} ({args.field} "
        f"field), SNR {args.snr} dB, {args.format}; open {url} (Ctrl-C stops)",
        file=sys.stderr,
        flush=True,
    )
    t_end = None if args.seconds is None else time.monotonic() + args.seconds
    try:
        while t_end is None or time.monotonic() < t_end:
            if emu.error is not None:
                break
            time.sleep(0.05)
    except KeyboardInterrupt:
        pass
    finally:
        emu.stop()
    log = emu.log.as_dict()
    if emu.error is not None:
        print(f"vinejax emulate: device thread failed: {emu.error!r}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(log), file=sys.stderr)
    else:
        print(
            "vinejax emulate: "
            + ", ".join(
                f"{k}={len(v) if isinstance(v, list) else v}"
                for k, v in log.items()
                if v not in (0, [])
            ),
            file=sys.stderr,
        )
    return 0
