"""``vinejax emulate``: run the Teensy device emulator and print its port.

The first line on stdout is the port (a pseudo-terminal path or a
``socket://`` URL) that ``--port`` of ``record`` and ``live`` accepts; the
emulator then streams simulated array signals in TMAP v1 until Ctrl-C or
``--seconds``. A summary of what was sent (and every injected fault) goes to
stderr at the end.

Every option is checked when the command line is parsed (argparse ``type=``) or,
for what needs several options together (the microphones and the source),
before the loop is simulated, so a bad value never costs the simulation.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from vinejax.commands.argtypes import finite_float, float_range, int_range, port, positive_float
from vinejax.commands.geometry import PRESET_NAMES  # a bad --preset refused without JAX

#: The paper's demonstration distance: 0.5 m from the array centre, at 60 degrees.
DEFAULT_NEAR_SOURCE = (0.25, 0.4330127)
#: The paper's far-field placement experiment: azimuth 290 degrees.
DEFAULT_FAR_AZIMUTH = 290.0
#: The emulated device's sample rate, Hz (the Teensy Audio library's).
SAMPLE_RATE = 44100
#: Most channels a TMAP v1 packet carries (its header has one byte for the count).
MAX_CHANNELS = 255
#: Longest simulated loop, s: the loop is simulated in memory before streaming starts
#: (about 0.15 s of compute and 0.9 MB per second of 5 channels); longer streams repeat it.
MAX_LOOP_SECONDS = 60.0
#: Fastest real-time factor: the device loop paces 128-sample blocks; faster than this a
#: host only overflows the device ring.
MAX_SPEED = 100.0


FAULTS_HELP = (
    "faults to inject, comma-separated KEY=VALUE: drop=P (a packet is lost on the link), "
    "corrupt=P (one bit of a packet flipped, caught by the CRC), truncate=P (a packet cut "
    "short), garbage=P (random bytes before a packet), devdrop=P (alias device_drop: the "
    "device loses a block, next packet flagged DISCONT), disconnect=T[:D] (unplug at device "
    "time T s for D s, default 1; repeatable), reboot (an unplug also restarts the device "
    "clock), seed=N (the fault generator's seed). P is a probability in [0, 1] per packet "
    "(per block for devdrop); e.g. drop=0.01,corrupt=0.001,disconnect=5:1"
)


def _faults(text: str):
    """argparse type for --faults: a parsed :class:`FaultSpec` (checked at parse time)."""
    from vinejax.hw.emulator import FaultSpec

    try:
        return FaultSpec.parse(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("faults: ")) from None


def add_geometry_arguments(p: argparse.ArgumentParser) -> None:
    """--preset / --mics options shared by emulate, record and live."""
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--preset",
        default=None,
        choices=PRESET_NAMES,
        metavar="NAME",
        help="array preset of vinejax.geometry: " + ", ".join(PRESET_NAMES) + " (default: "
        "circle, the paper's r = 0.33 m loop; `vinejax geometry list` describes them)",
    )
    g.add_argument(
        "--mics",
        default=None,
        metavar="FILE",
        help="microphone positions JSON: [[x, y], ...] or {'mics': [...]} (metres), e.g. "
        "from `vinejax geometry --out`; all at one point or two at the same position is refused",
    )


def mics_from_args(args: argparse.Namespace, *, default: str | None = "circle"):
    """(M, D) float64 mic positions from --mics / --preset (None: neither and no default).

    The positions pass :func:`vinejax.arraycheck.check_mics` (no zero aperture, no
    coincident microphones), so every command that loads them refuses a degenerate array
    before any work.
    """
    import numpy as np

    from vinejax.arraycheck import check_mics
    from vinejax.cli import CommandError

    if getattr(args, "mics", None):
        from vinejax.geometry import load_mics

        try:
            return check_mics(load_mics(args.mics), name=f"--mics {args.mics}")
        except ValueError as exc:
            msg = str(exc)
            if not msg.startswith("--mics"):
                msg = f"--mics {args.mics}: {msg}"
            raise CommandError(msg) from None
        except OSError as exc:
            raise CommandError(f"--mics {args.mics}: {exc.strerror or exc}") from None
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
    src = getattr(args, "source", None)
    if src is not None and not 2 <= len(src) <= d:
        want = "2" if d == 2 else "2 or 3"
        what = "direction X Y [Z]" if field == "far" else "position X Y [Z] in metres"
        raise CommandError(
            f"--source needs {want} coordinates for a {d}-D array (a {what}), got {len(src)}"
        )
    if field == "far":
        if src is not None:
            if args.azimuth is not None:
                raise CommandError("give --source (a direction) or --azimuth, not both")
            u = np.zeros(d)
            u[: len(src)] = src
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
    if src is not None:
        s[: len(src)] = src
        if np.min(np.linalg.norm(mics - s, axis=1)) < 1e-3:
            raise CommandError(
                f"--source {' '.join(map(str, src))} is on a microphone (within 1 mm); "
                "move the source"
            )
        return s
    return s + mics.mean(axis=0)


def add_field_argument(p: argparse.ArgumentParser) -> None:
    """--field, with its help (emulate and record; live declares its own)."""
    p.add_argument(
        "--field",
        choices=["near", "far"],
        default="near",
        help="near: a point source at --source (m) with spherical wavefronts; far: a plane "
        "wave from --azimuth (degrees) or the direction --source (default: near)",
    )


def add_emulator_arguments(p: argparse.ArgumentParser) -> None:
    """Signal and link options of the emulator (shared with ``record`` and ``live``)."""
    p.add_argument(
        "--source",
        type=finite_float,
        nargs="+",
        metavar="X",
        help="near field: source position X Y [Z], m (default: 0.5 m from the array centre "
        "at 60 deg); far field: a direction X Y [Z] (normalised)",
    )
    p.add_argument(
        "--azimuth",
        type=finite_float,
        default=None,
        help=f"far-field source azimuth, degrees from +x (default {DEFAULT_FAR_AZIMUTH:g})",
    )
    p.add_argument(
        "--snr",
        type=float_range(-60.0, 120.0),
        default=13.0,
        help="SNR at the array centre, dB, in [-60, 120] (13)",
    )
    p.add_argument(
        "--noise",
        choices=["diffuse", "white"],
        default="diffuse",
        help="noise field: diffuse (spatially coherent, like a room) or white (independent "
        "per microphone); default diffuse",
    )
    p.add_argument("--faults", type=_faults, default=None, metavar="SPEC", help=FAULTS_HELP)
    p.add_argument(
        "--format",
        choices=["s16", "s32"],
        default="s16",
        help="wire sample format: s16 (16-bit, like the stock Audio library) or s32 (s16)",
    )
    p.add_argument(
        "--seed", type=int_range(0, 2**32 - 1), default=0, help="simulation seed, >= 0 (0)"
    )
    p.add_argument(
        "--loop-seconds",
        type=float_range(0.01, MAX_LOOP_SECONDS),
        default=4.0,
        help="length of the simulated signal loop, s, in [0.01, "
        f"{MAX_LOOP_SECONDS:g}] (it is simulated before streaming and repeats); default 4",
    )


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_geometry_arguments(p)
    add_emulator_arguments(p)
    add_field_argument(p)
    p.add_argument(
        "--tcp",
        type=port,
        nargs="?",
        const=0,
        default=None,
        metavar="PORT",
        help="serve TCP on 127.0.0.1:PORT (0-65535; 0 or no value: any free port) instead of "
        "a pseudo-terminal",
    )
    p.add_argument(
        "--seconds",
        type=positive_float,
        default=None,
        help="stop after S seconds (> 0; default: run until Ctrl-C)",
    )
    p.add_argument(
        "--speed",
        type=float_range(0.0, MAX_SPEED, lo_open=True),
        default=1.0,
        help=f"real-time factor, in (0, {MAX_SPEED:g}] (1)",
    )
    p.add_argument("--json", action="store_true", help="print the summary as JSON (on stderr)")


def build_emulator(
    args: argparse.Namespace,
    *,
    transport: str = "pty",
    tcp_port: int = 0,
    command: str | None = None,
):
    """A :class:`DeviceEmulator` for the parsed emulator arguments (started by the caller).

    The microphones, the source and the faults are checked before the loop is simulated;
    errors raise :class:`vinejax.cli.CommandError`. With ``command``, one stderr line
    (``vinejax COMMAND: simulating ...``) says what the next seconds are spent on.
    """
    from vinejax.cli import CommandError
    from vinejax.hw.emulator import DeviceEmulator, FaultSpec, simulated_source
    from vinejax.hw.protocol import SampleFormat

    field = getattr(args, "field", "near")
    mics = mics_from_args(args)
    if mics.shape[0] > MAX_CHANNELS:
        raise CommandError(
            f"the array has {mics.shape[0]} microphones; the TMAP link carries at most "
            f"{MAX_CHANNELS} channels"
        )
    src = source_from_args(args, mics, field)
    faults = args.faults if isinstance(args.faults, FaultSpec) else _parse_faults(args.faults)
    if command:
        announce(args, command)
    try:
        sig = simulated_source(
            mics,
            src,
            SAMPLE_RATE,
            snr_db=args.snr,
            field=field,
            seconds=args.loop_seconds,
            seed=args.seed,
            noise=args.noise,
        )
        emu = DeviceEmulator(
            sig,
            fs=SAMPLE_RATE,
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
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    return emu, mics, src


def _parse_faults(text):
    """A FaultSpec from a --faults string (or None) given programmatically."""
    from vinejax.cli import CommandError
    from vinejax.hw.emulator import FaultSpec

    try:
        return FaultSpec.parse(text or "")
    except ValueError as exc:
        raise CommandError(f"--faults: {exc}") from None


def start_emulator(emu) -> str:
    """Start ``emu`` and return its URL; a link that cannot open is a CommandError."""
    from vinejax.cli import CommandError

    try:
        return emu.start()
    except OSError as exc:
        where = f"TCP port {emu._tcp_port}" if emu.transport == "tcp" else "a pseudo-terminal"
        hint = "; choose another --tcp PORT or 0 for any free one" if emu.transport == "tcp" else ""
        raise CommandError(f"cannot open {where}: {exc.strerror or exc}{hint}") from None


def announce(args: argparse.Namespace, command: str) -> None:
    """One stderr line before the loop is simulated (a few seconds of JAX work)."""
    print(
        f"vinejax {command}: simulating a {args.loop_seconds:g} s signal loop "
        f"({getattr(args, 'field', 'near')} field, {args.noise} noise) ...",
        file=sys.stderr,
        flush=True,
    )


def run(args: argparse.Namespace) -> int:
    emu, mics, src = build_emulator(
        args,
        command="emulate",
        transport="tcp" if args.tcp is not None else "pty",
        tcp_port=args.tcp or 0,
    )
    url = start_emulator(emu)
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
