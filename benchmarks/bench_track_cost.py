"""CPU per ``Tracker.update`` call on what ``vinejax localize --track`` feeds it (issue 15).

The cost budget (``bench_rescue_cost.py``: all rescue options together add at most 30 % to
``vinejax localize`` on a 60 s file) counts the tracker's Python: one ``update`` per frame,
1291 frames a minute. This script records the exact updates the command makes: it writes
bench_rescue_cost's recording (60 s, the paper's 5-microphone circle, espeak-ng speech at 1
m, 0 dB), runs ``vinejax localize REC --mics M --json --track`` in this process (``--field
near``, the command's default, and ``--field far``) with ``Tracker.update`` wrapped to keep
each call's arguments and the tracker's settings, and then replays each recorded stream,
alternating, ``--repeat`` times through:

- ``general``: ``Tracker(..., fast_path=False)``: every update through the cost matrix and
  the assignment solver (the code before the fast path, kept as the reference);
- ``fast``: ``Tracker(...)`` with its default ``fast_path=True`` (one detection per update:
  no assignment solver; on the circle the filter in scalars);
- ``baseline`` (with ``--baseline REV``): ``vinejax/rescue/track.py`` of git revision REV,
  loaded as a module of its own: the same replay on the committed code of that revision.

Per stream and variant: the median CPU time per update (``time.process_time`` over the
whole replay; medians over the repeats), the ratio to ``general`` (and to ``baseline``),
and the largest difference of the fast path's returned tracks (positions, velocities,
covariances) and last ids from the general path's over the whole stream: the outputs must
be the same.

    python benchmarks/bench_track_cost.py --baseline a061db8      # ~2 min on 2 cores
    python benchmarks/bench_track_cost.py --quick                  # 20 s recording, 3 repeats

Writes ``benchmarks/results/rescue/track_cost.json`` and ``.md`` (``--out DIR``).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import io
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))


def record(wav: Path, mics: Path, field: str) -> tuple[dict, list[tuple]]:
    """The tracker's settings and every ``update(t, z, cov, scores)`` of one
    ``vinejax localize WAV --mics M --json --track --field FIELD`` run, in this process."""
    from vinejax.cli import main as cli
    from vinejax.rescue import track

    calls, made = [], []
    init, update = track.Tracker.__init__, track.Tracker.update

    def spy_init(self, *a, **kw):
        made.append((a, kw))
        init(self, *a, **kw)

    def spy_update(self, t, detections=None, covariances=None, scores=None):
        copy = None if detections is None else np.array(detections)
        calls.append((t, copy, covariances, None if scores is None else np.array(scores)))
        return update(self, t, detections, covariances, scores)

    track.Tracker.__init__, track.Tracker.update = spy_init, spy_update
    try:
        argv = ["localize", str(wav), "--mics", str(mics), "--json", "--track", "--field", field]
        with contextlib.redirect_stdout(io.StringIO()):
            rc = cli(argv)
    finally:
        track.Tracker.__init__, track.Tracker.update = init, update
    if rc not in (0, None) or len(made) != 1:
        raise RuntimeError(f"vinejax {' '.join(argv)}: rc {rc}, {len(made)} trackers")
    (args, kw) = made[0]
    return {"args": list(args), "kwargs": kw}, calls


def replay(cls, settings: dict, calls: list[tuple], **extra) -> tuple[float, list]:
    """CPU seconds of one replay through ``cls(*args, **kwargs, **extra)`` and its outputs
    (each update's tracks and last ids)."""
    tr = cls(*settings["args"], **settings["kwargs"], **extra)
    out = []
    t0 = time.process_time()
    for t, z, cov, sc in calls:
        out.append(tr.update(t, z, cov, sc))
        out.append(tr.last_ids)
    return time.process_time() - t0, out


def largest_difference(a: list, b: list) -> float:
    """The largest |a - b| over the tracks' positions, velocities and covariances (inf
    when ids, hit counts or last ids differ)."""
    worst = 0.0
    for x, y in zip(a, b, strict=True):
        if isinstance(x, np.ndarray):  # last ids
            if not np.array_equal(x, y):
                return float("inf")
            continue
        if [(u.id, u.hits) for u in x] != [(v.id, v.hits) for v in y]:
            return float("inf")
        for u, v in zip(x, y, strict=True):
            for f in ("position", "velocity", "covariance", "position_covariance"):
                worst = max(worst, float(np.abs(getattr(u, f) - getattr(v, f)).max()))
    return worst


def baseline_tracker(rev: str):
    """``Tracker`` of ``vinejax/rescue/track.py`` at git revision ``rev`` (own module)."""
    src = subprocess.run(
        ["git", "-C", str(ROOT), "show", f"{rev}:vinejax/rescue/track.py"],
        check=True, capture_output=True, text=True,
    ).stdout  # fmt: skip
    folder = Path(tempfile.mkdtemp(prefix="track_baseline_"))
    path = folder / "track_baseline.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("track_baseline", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.Tracker


def markdown(res: dict) -> str:
    import bench_rescue as br

    lines = [
        f"# bench_track_cost ({res['machine']['date_utc']})",
        "",
        br.run_line(res),
        "",
        "CPU time per `Tracker.update` on the frame stream `vinejax localize --track` feeds"
        f" it ({res['seconds']:g} s recording, bench_rescue_cost's; median of"
        f" {res['repeat']} alternated replays in one process). `general`: `fast_path=False`;"
        " `fast`: the default; `baseline`: track.py of the named revision. Largest"
        " difference: the fast path's tracks against the general path's over the stream"
        " (positions, velocities, covariances; inf if ids or hits differ).",
        "",
        "| field | updates | with one detection | tracker | variant | us / update |"
        " / general | / baseline | largest difference |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for s in res["streams"]:
        for name, v in s["variants"].items():
            rb, dif = v.get("ratio_baseline"), v.get("largest_difference")
            lines.append(
                f"| {s['field']} | {s['updates']} | {s['one_detection']} | {s['settings']}"
                f" | {name} | {v['us_per_update']:.1f} | {v['ratio_general']:.3f} |"
                f" {'' if rb is None else format(rb, '.3f')} |"
                f" {'' if dif is None else format(dif, '.1e')} |"
            )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a 20 s recording, 3 repeats")
    ap.add_argument("--repeat", type=int, default=None, help="replays per variant (default 9)")
    ap.add_argument("--baseline", default=None, help="git revision of track.py to time too")
    ap.add_argument("--fields", default="near,far", help="comma-separated (default near,far)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "rescue")
    ap.add_argument("--no-write", action="store_true", help="print only")
    args = ap.parse_args(argv)
    seconds = 20.0 if args.quick else 60.0
    repeat = args.repeat or (3 if args.quick else 9)
    tmp = Path(tempfile.mkdtemp(prefix="track_cost_"))
    # private caches, as bench_rescue_cost: the run neither uses nor changes the user's
    os.environ.setdefault("VINEJAX_CACHE_DIR", str(tmp / "cache"))
    os.environ.setdefault("VINEJAX_DETECTOR_CACHE", str(tmp / "detector"))
    import bench_rescue as br
    import bench_rescue_cost as brc

    from vinejax.rescue.track import Tracker

    t_start = time.perf_counter()
    res = {
        "command": "python benchmarks/bench_track_cost.py " + " ".join(argv or sys.argv[1:]),
        "machine": br._machine(),
        "seconds": seconds,
        "repeat": repeat,
        "baseline": args.baseline,
        "streams": [],
    }
    base = baseline_tracker(args.baseline) if args.baseline else None
    wav, mics = brc.write_recording(tmp, seconds=seconds)
    for field in args.fields.split(","):
        settings, calls = record(wav, mics, field)
        variants = {"general": (Tracker, {"fast_path": False}), "fast": (Tracker, {})}
        if base is not None:
            variants["baseline"] = (base, {})
        times = {k: [] for k in variants}
        outs = {}
        for _ in range(repeat):
            for name, (cls, extra) in variants.items():
                dt, out = replay(cls, settings, calls, **extra)
                times[name].append(dt)
                outs[name] = out
        med = {k: statistics.median(v) for k, v in times.items()}
        n = len(calls)
        entry = {
            "field": field,
            "updates": n,
            "one_detection": sum(z is not None and len(z) == 1 for _, z, _, _ in calls),
            "settings": ", ".join(f"{k}={v}" for k, v in settings["kwargs"].items()),
            "variants": {},
        }
        for name in variants:
            entry["variants"][name] = {
                "us_per_update": med[name] / n * 1e6,
                "cpu_s": times[name],
                "ratio_general": med[name] / med["general"],
                "ratio_baseline": None if base is None else med[name] / med["baseline"],
                "largest_difference": (
                    None if name == "general" else largest_difference(outs[name], outs["general"])
                ),
            }
        res["streams"].append(entry)
        print(field, {k: f"{v['us_per_update']:.1f} us" for k, v in entry["variants"].items()})
    res["machine"]["loadavg_end"] = list(os.getloadavg())
    res["total_s"] = time.perf_counter() - t_start
    text = markdown(res)
    print(text)
    if not args.no_write:
        br.write_results(args.out, "track_cost", res, markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
