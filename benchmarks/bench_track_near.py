"""Near-field tracks of moving speech scenes, with and without ``Tracker(score_noise=)`` (issue 15).

bench_track_seeds measures the far field (directions, a 2 m circle). ``vinejax localize
--track`` and ``vinejax live`` also track positions (``--field near``: the 3 m x 3 m grid
at 5 cm), where ``score_noise`` had not been measured. This script renders
bench_track_seeds' seeds and start angles (``vinejax.rescue.scenes.moving_scene``: speech
at 13 dB, RT60 0.3, the project's impairments, 1.5 cm microphone error unless a row says
exact) on a circle of ``--radius`` (default 1 m, inside the near-field grid) at 1 m/s for
60 s, localizes every frame on bench_rescue's near-field grid with its 1 % false-alarm
detector and feeds the detected frames (with their scores) to ``Tracker("near")``:

- ``defaults``: the tracker's defaults;
- ``score_noise``: the defaults with ``score_noise`` = the near-field detector's threshold
  (a detection whose map peak score ``s`` is below it gets the measurement sd 0.15 m x
  threshold / s).

Per scene and setting: switches of the track matched to the source (bench_rescue's
CLEAR-MOT association, its 20 deg gate as an arc at the radius: 0.35 m at 1 m), the same
on every track's RTS-smoothed path (``vinejax localize --track --smooth``), and the mean
position error of the filter (live) and of the smoother over the per-frame error on the
same frames, against the source where the frame's sound left it (``r / c`` before the
frame centre). The switches also with twice the gate (the near-field range error is
large: a third of a metre per frame at 1 m with the 0.33 m ring).

    python benchmarks/bench_track_near.py --scenes 4 # 4 scenes, ~30 min on 2 loaded cores
    python benchmarks/bench_track_near.py            # all 9
    python benchmarks/bench_track_near.py --quick    # 2 scenes of 20 s

Writes ``benchmarks/results/track_near.json`` and ``.md`` (after every scene).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
import bench_rescue as br  # noqa: E402 - the engines, detectors and impairments
import bench_track_seeds as bts  # noqa: E402 - the same seeds and start angles

SETTING_TEXT = {
    "defaults": "the Tracker's defaults",
    "score_noise": "the defaults with score_noise = the near-field detector's threshold",
}


def arrival_positions(sc, t) -> np.ndarray:
    """``(L, D)`` the source where the sound reaching the centroid at ``t`` (s) left it."""
    from vinejax.constants import SPEED_OF_SOUND

    return sc.positions_at(np.asarray(t, np.float64) - sc.orbit[0] / SPEED_OF_SOUND)[0]


def matched_ids(frames, position, truth, gate_m: float) -> list[int]:
    """bench_rescue's CLEAR-MOT association in metres: the previous frame's match is kept
    while within ``gate_m`` of the truth, else the nearest track within it, else -1."""
    return br.matched_ids(frames, position, truth, gate_m, distance=_metres)


def _metres(a, b) -> float:
    return float(np.linalg.norm(a - b))


def follow_near(ev, truth, gate_m: float, **kw) -> dict:
    """One ``Tracker("near", **kw)`` over the detected frames (scores passed); the
    association at ``gate_m`` and, as ``wide``, at twice it."""
    _, frames, filt, _, smooth, _ = br.tracked_frames(ev, "near", **kw)

    wide_ids = matched_ids(frames, lambda k, i: filt[k, i], truth, 2 * gate_m)
    ids = matched_ids(frames, lambda k, i: filt[k, i], truth, gate_m)
    on = [(i, k) for (i, _), k in zip(frames, ids, strict=True) if k > 0]
    idx = np.array([i for i, _ in on], np.int64)
    per_frame = np.linalg.norm(ev.estimates[idx] - truth[idx], axis=1).mean() if on else None
    f_err = np.mean([np.linalg.norm(filt[k, i] - truth[i]) for i, k in on]) if on else None
    s_err = np.mean([np.linalg.norm(smooth(k, i) - truth[i]) for i, k in on]) if on else None
    return {
        "switches": bts._switches(ids),
        "switches_smoothed_paths": bts._switches(matched_ids(frames, smooth, truth, gate_m)),
        "switches_wide_gate": bts._switches(wide_ids),
        "switches_smoothed_paths_wide_gate": bts._switches(
            matched_ids(frames, smooth, truth, 2 * gate_m)
        ),
        "frames_on_source_wide_gate": sum(k > 0 for k in wide_ids),
        "frames_on_source": len(on),
        "detected_frames": len(frames),
        "per_frame_error_m": per_frame,
        "filter_error_m": f_err,
        "smoothed_error_m": s_err,
        "filter_ratio": None if not on else float(f_err / per_frame),
        "smoothed_ratio": None if not on else float(s_err / per_frame),
    }


def main(argv: list[str] | None = None) -> int:
    from vinejax.rescue import scenes

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="two scenes of 20 s")
    ap.add_argument("--radius", type=float, default=1.0, help="orbit radius (m), default 1")
    ap.add_argument("--scenes", type=int, default=None, help="first N of the seeds' scenes")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    args = ap.parse_args(argv)
    seconds = 20.0 if args.quick else 60.0
    todo = bts.SCENES[: args.scenes or (2 if args.quick else len(bts.SCENES))]
    gate_m = args.radius * math.radians(20.0)
    t0 = time.perf_counter()
    load0 = os.getloadavg()
    ctx = br.Context(SimpleNamespace(calibration_s=30.0 if args.quick else 90.0, mic_sigma=0.015))
    thr = float(ctx.detector["near"].threshold)
    res = {
        "command": "python benchmarks/bench_track_near.py " + " ".join(argv or sys.argv[1:]),
        "seconds_per_scene": seconds,
        "radius_m": args.radius,
        "gate_m": gate_m,
        "score_noise_reference": thr,
        "settings": SETTING_TEXT,
        "rows": [],
    }
    stem = "track_near_quick" if args.quick else "track_near"
    for seed, az0, sigma, _ in todo:
        t = time.perf_counter()
        sc = scenes.moving_scene(radius=args.radius, speed=1.0, seconds=seconds,
                                 azimuth0_deg=az0, kind="speech", snr_db=13.0, seed=seed,
                                 mics=ctx.true_mics(seed, sigma), **ctx.scene_kw())  # fmt: skip
        ev = ctx.evidence(sc.signals, "near")
        truth = arrival_positions(sc, ev.times + ev.frame_s / 2)
        row = {"seed": seed, "azimuth0_deg": az0, "mic_sigma_m": sigma}
        row["settings"] = {
            "defaults": follow_near(ev, truth, gate_m),
            "score_noise": follow_near(ev, truth, gate_m, score_noise=thr),
        }
        row["seconds"] = time.perf_counter() - t
        res["rows"].append(row)
        print(
            f"seed {seed} az0 {az0:g} mic {sigma:g} m: "
            + ", ".join(
                f"{n} {r['switches']} switches ({r['switches_smoothed_paths']} smoothed),"
                f" filter {r['filter_ratio']:.2f}x"
                for n, r in row["settings"].items()
            ),
            flush=True,
        )
        res["machine"] = br.run_machine(load0)
        res["total_s"] = time.perf_counter() - t0
        br.write_results(args.out, stem, res, markdown)
    print(markdown(res))
    return 0


def markdown(res: dict) -> str:
    names = list(res["settings"])
    lines = [
        "# Near-field tracks of moving speech scenes: score_noise",
        "",
        br.run_line(res) + " Speech 13 dB,"
        f" 1 m/s on a {res['radius_m']:g} m"
        f" circle, {res['seconds_per_scene']:g} s, RT60 0.3, bench_rescue's impairments,"
        " near-field grid and detector (score_noise reference"
        f" {res['score_noise_reference']:.3f}). Requirement (issue 15, stated for the far"
        " field): <= 1 switch in 60 s, track error <= 0.7x the per-frame error.",
        "",
        "Switches: the track matched to the source (bench_rescue's CLEAR-MOT association,"
        f" gate {res['gate_m']:.2f} m), in brackets the same on every track's RTS-smoothed"
        " path. Errors: mean distance to the source where the frame's sound left it, over"
        " the per-frame error on the same frames. Settings: "
        + "; ".join(f"{k}: {v}" for k, v in res["settings"].items())
        + ".",
        "",
        "| seed | start | microphones | per-frame error | "
        + " | ".join(
            f"{n}: frames on source | {n}: switches | {n}: switches, gate"
            f" {2 * res['gate_m']:.2f} m | {n}: filter / smoother"
            for n in names
        )
        + " |",
        "|---|---|---|---|" + "---|---|---|---|" * len(names),
    ]
    for r in res["rows"]:
        cells = []
        for n in names:
            s = r["settings"][n]
            ratios = (
                f"{s['filter_ratio']:.2f}x / {s['smoothed_ratio']:.2f}x"
                if s["filter_ratio"] is not None
                else "-"
            )
            cells += [
                f"{s['frames_on_source']}/{s['detected_frames']}",
                f"{s['switches']} ({s['switches_smoothed_paths']})",
                f"{s['switches_wide_gate']} ({s['switches_smoothed_paths_wide_gate']})",
                ratios,
            ]
        pf = r["settings"][names[0]]["per_frame_error_m"]
        lines.append(
            f"| {r['seed']} | {r['azimuth0_deg']:g} deg | {br.mic_label(r['mic_sigma_m'])} |"
            f" {'-' if pf is None else f'{100 * pf:.1f} cm'} | " + " | ".join(cells) + " |"
        )
    n = len(res["rows"])
    lines.append("")
    for key, what in (("switches", "gate"), ("switches_wide_gate", "wide gate")):
        tot = {k: sum(r["settings"][k][key] for r in res["rows"]) for k in names}
        ok = {k: sum(r["settings"][k][key] <= 1 for r in res["rows"]) for k in names}
        lines.append(
            f"Totals ({what}): "
            + "; ".join(f"{k} {tot[k]} switches, {ok[k]}/{n} scenes <= 1" for k in names)
            + "."
        )
    lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
