"""End-to-end live latency over the emulator: last byte of a frame arriving -> its estimate.

Setup (the issue's target: <= 5 ms at 44.1 kHz, 5 channels, 3600-point grid, zero
frames dropped over 10 minutes): ``vinejax emulate`` runs in its own process (like a
Teensy, it does not share the GIL with the host) streaming the paper's circle in
real time over a pseudo-terminal; this process reads it with ``SerialReader`` and
localizes every 2048-sample frame with ``StreamingLocalizer`` (near field, 3 m x 3 m
at 5 cm = 3600 points, fast method).

Latency = time.monotonic() when the estimate is ready minus the host time at which
the read holding the frame's last packet returned. Dropped frames = frames the
device's sample span should have given minus frames localized.

    python benchmarks/bench_live_latency.py               # 60 s
    python benchmarks/bench_live_latency.py --minutes 10  # the issue's full run

Prints a table and writes JSON (default benchmarks/results/live_latency.json).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="stream length (60)")
    ap.add_argument("--minutes", type=float, default=None, help="stream length in minutes")
    ap.add_argument("--hop", type=int, default=2048)
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/live_latency.json"))
    args = ap.parse_args()
    seconds = args.minutes * 60 if args.minutes else args.seconds

    import numpy as np

    from vinejax.commands.live import live_loop
    from vinejax.geometry import preset
    from vinejax.hw.serial_reader import SerialReader
    from vinejax.stream import StreamingLocalizer

    mics = np.asarray(preset("circle").positions(), dtype=np.float64)
    stream = StreamingLocalizer(mics, 44100, hop=args.hop)
    compile_s = stream.warmup()
    emu = subprocess.Popen(
        [sys.executable, "-m", "vinejax.cli", "emulate", "--preset", "circle"]
        + ["--seconds", str(seconds + 60), "--loop-seconds", "4"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        port = emu.stdout.readline().strip()
        if not port:
            print(emu.stderr.read(), file=sys.stderr)
            return 1
        with SerialReader(port) as reader:
            t0 = time.monotonic()
            stats = live_loop(reader, stream, seconds=seconds)
            wall = time.monotonic() - t0
            pst, rst = reader.parser.stats, reader.stats
    finally:
        emu.terminate()
        emu.wait(10)
    s = stats.summary(2048, args.hop)
    res = {
        "benchmark": "live_latency",
        "seconds": seconds,
        "wall_s": wall,
        "grid_points": int(stream.grid.shape[0]),
        "channels": int(mics.shape[0]),
        "fs": 44100,
        "frame": 2048,
        "hop": args.hop,
        "compile_s": compile_s,
        **s,
        "packets_lost": pst.packets_lost,
        "device_drops": pst.device_drops,
        "bad_crc": pst.bad_crc,
        "queue_overflows": rst.queue_overflows,
        "target_latency_ms": 5.0,
        "meets_latency_p99": s["latency_ms_p99"] <= 5.0,
        "zero_dropped": s["dropped_frames"] == 0 and pst.packets_lost == 0,
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs",
        "python": platform.python_version(),
        "load_average_1min_end": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
    }
    rows = [
        ("stream (s)", f"{seconds:.0f}"),
        ("frames localized / expected", f"{s['frames']} / {s['expected_frames']}"),
        ("frames dropped", str(s["dropped_frames"])),
        ("packets lost / device drops / bad CRC", f"{pst.packets_lost} / {pst.device_drops} / "
         f"{pst.bad_crc}"),
        ("queue overflows", str(rst.queue_overflows)),
        ("latency p50 / p90 / p99 / max (ms)", f"{s['latency_ms_p50']:.2f} / "
         f"{s['latency_ms_p90']:.2f} / {s['latency_ms_p99']:.2f} / {s['latency_ms_max']:.2f}"),
        ("compute p50 / max (ms)", f"{s['compute_ms_p50']:.2f} / {s['compute_ms_max']:.2f}"),
    ]  # fmt: skip
    w = max(len(r[0]) for r in rows)
    print(f"live latency: 5 ch, 44.1 kHz, {stream.grid.shape[0]}-point grid, hop {args.hop}")
    for k, v in rows:
        print(f"  {k:<{w}}  {v}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
