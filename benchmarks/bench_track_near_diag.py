"""Why near-field tracks switch with 1.5 cm microphone error: range versus azimuth (issue 15).

bench_track_near finds 13-30 switches a minute on moving speech scenes (1 m circle, 1 m/s)
with 1.5 cm microphone error, 0-3 with the exact array. This script renders some of its
scenes (``--scenes``: seed:start:mic-error triples, default two with 1.5 cm error and the
exact control), localizes every frame on bench_rescue's near-field grid with its detector,
and measures:

1. the per-frame error of the detected frames split into range (distance from the
   microphones' centroid, estimate minus source) and azimuth (around the centroid):
   mean |error| of each, and the share of the frames off by more than the 0.35 m
   association gate that are off by range (range error > 0.35 m) rather than azimuth;
2. the tracker (``Tracker("near")`` defaults, ``score_noise`` = the detector's threshold)
   read twice: bench_track_near's association in metres (gate 0.35 m) and the same
   association on the tracks' azimuths around the centroid (20 deg, bench_rescue's far
   gate): switches and frames on the source;
3. one-change ablations of the tracker's near-field defaults, each alone, on the same
   frames: measurement noise 0.3 m, process noise 0.3 m^2/s^3, gate 0.95, and a
   per-detection covariance elongated along the range (sd 0.4 m along the direction from
   the centroid, 0.035 m across it: the range / azimuth split of 1. at 1 m; times
   max(1, threshold / score) as score_noise does), passed as ``update(covariances=)``.

``--cache DIR`` keeps each scene's per-frame evidence (``.npz``) for reruns.

    python benchmarks/bench_track_near_diag.py            # 3 scenes, ~7 min on 2 loaded cores

Writes ``benchmarks/results/track_near_diag.json`` and ``.md``.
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
import bench_rescue as br  # noqa: E402 - the engines, detectors, impairments, association
import bench_track_near as btn  # noqa: E402 - the arrival positions and metre association
import bench_track_seeds as bts  # noqa: E402 - the switch count

ABLATIONS = {
    "defaults": {},
    "measurement_noise 0.3 m": {"measurement_noise": 0.3},
    "process_noise 0.3": {"process_noise": 0.3},
    "gate 0.95": {"gate": 0.95},
}


def radial_covariances(est, centre, radial: float, across: float) -> np.ndarray:
    """``(L, D, D)``: sd ``radial`` (m) along the direction from ``centre`` to each
    estimate, ``across`` (m) perpendicular to it."""
    u = est - centre
    u = u / np.linalg.norm(u, axis=1, keepdims=True)
    eye = np.eye(est.shape[1])
    outer = u[:, :, None] * u[:, None, :]
    return radial**2 * outer + across**2 * (eye - outer)


def split_errors(est, truth, centre) -> dict:
    """Range / azimuth split of per-frame position errors (rows of ``est`` vs ``truth``)."""
    de, dt = est[:, :2] - centre[:2], truth[:, :2] - centre[:2]
    rng = np.linalg.norm(de, axis=1) - np.linalg.norm(dt, axis=1)
    az = np.degrees(np.angle(np.exp(1j * (np.arctan2(de[:, 1], de[:, 0]) -
                                          np.arctan2(dt[:, 1], dt[:, 0])))))  # fmt: skip
    dist = np.linalg.norm(est - truth, axis=1)
    off = dist > 0.35
    return {
        "mean_abs_range_error_m": float(np.abs(rng).mean()),
        "mean_range_error_m": float(rng.mean()),
        "mean_abs_azimuth_error_deg": float(np.abs(az).mean()),
        "median_abs_azimuth_error_deg": float(np.median(np.abs(az))),
        "frames_off_gate": float(off.mean()),
        "off_gate_by_range": float(np.mean(np.abs(rng[off]) > 0.35)) if off.any() else None,
        "off_gate_within_20deg": float(np.mean(np.abs(az[off]) <= 20.0)) if off.any() else None,
    }


def follow(ev, truth, centre, cov=None, **kw) -> dict:
    """Switches and frames on the source, in metres (0.35 m) and by azimuth (20 deg);
    ``cov``: per-frame detection covariances ``(L, D, D)`` (default none)."""
    from vinejax.rescue import Tracker

    tracker = Tracker("near", dim=2, **kw)
    frames, filt = [], {}
    t_mid = ev.times + ev.frame_s / 2
    for i in range(ev.times.size):
        det = bool(ev.detected[i] and ev.valid[i])
        z, sc = (ev.estimates[i][None], ev.scores[i : i + 1]) if det else (None, None)
        c = cov[i : i + 1] if det and cov is not None else None
        tracks = tracker.update(float(t_mid[i]), z, c, sc)
        if det:
            frames.append((i, [tr.id for tr in tracks]))
            filt.update({(tr.id, i): tr.position for tr in tracks})

    def azim(p, q) -> float:
        a, b = p[:2] - centre[:2], q[:2] - centre[:2]
        return abs(math.degrees(math.atan2(a[0] * b[1] - a[1] * b[0], a @ b)))

    metres = btn.matched_ids(frames, lambda k, i: filt[k, i], truth, 0.35)
    degrees = br.matched_ids(frames, lambda k, i: filt[k, i], truth, 20.0, distance=azim)
    return {
        "switches_m": bts._switches(metres),
        "on_source_m": sum(k > 0 for k in metres),
        "switches_azimuth": bts._switches(degrees),
        "on_source_azimuth": sum(k > 0 for k in degrees),
        "detected_frames": len(frames),
    }


def main(argv: list[str] | None = None) -> int:
    from vinejax.rescue import scenes

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="9001:30:0.015,9101:120:0.015,9001:30:0")
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    ap.add_argument("--cache", type=Path, default=None, help="folder for the evidence")
    args = ap.parse_args(argv)
    t0, load0 = time.perf_counter(), os.getloadavg()
    ctx = br.Context(SimpleNamespace(calibration_s=90.0, mic_sigma=0.015))
    thr = float(ctx.detector["near"].threshold)
    centre = np.mean(ctx.mics, axis=0)
    rows = []
    for item in args.scenes.split(","):
        seed, az0, sigma = (float(v) for v in item.split(":"))
        f = None if args.cache is None else args.cache / f"near_{item.replace(':', '_')}.npz"
        if f is not None and f.exists():
            d = dict(np.load(f))
            truth = d.pop("truth")
            ev = SimpleNamespace(**d | {"frame_s": float(d["frame_s"])})
        else:
            sc = scenes.moving_scene(radius=1.0, speed=1.0, seconds=args.seconds,
                                     azimuth0_deg=az0, kind="speech", snr_db=13.0,
                                     seed=int(seed), mics=ctx.true_mics(int(seed), sigma),
                                     **ctx.scene_kw())  # fmt: skip
            ev = ctx.evidence(sc.signals, "near")
            truth = btn.arrival_positions(sc, ev.times + ev.frame_s / 2)
            if f is not None:
                f.parent.mkdir(parents=True, exist_ok=True)
                keep = ("times", "frame_s", "estimates", "scores", "detected", "valid")
                np.savez(f, truth=truth, **{k: getattr(ev, k) for k in keep})
        use = ev.detected & ev.valid
        row = {"seed": int(seed), "azimuth0_deg": az0, "mic_sigma_m": sigma}
        row["per_frame"] = split_errors(ev.estimates[use], truth[use], centre)
        row["trackers"] = {
            name: follow(ev, truth, centre, score_noise=thr, **kw) for name, kw in ABLATIONS.items()
        }
        weak = np.maximum(1.0, thr / np.where(ev.scores > 0, ev.scores, thr)) ** 2
        elongated = radial_covariances(ev.estimates, centre, 0.4, 0.035) * weak[:, None, None]
        row["trackers"]["covariance 0.4 m along the range, 0.035 m across"] = follow(
            ev, truth, centre, cov=elongated
        )
        rows.append(row)
        print(item, row["per_frame"], row["trackers"], flush=True)
        res = {
            "command": "python benchmarks/bench_track_near_diag.py "
            + " ".join(argv or sys.argv[1:]),
            "rows": rows,
            "machine": br.run_machine(load0),
            "total_s": time.perf_counter() - t0,
        }
        br.write_results(args.out, "track_near_diag", res, markdown)
    print(markdown(res))
    return 0


def markdown(res: dict) -> str:
    lines = [
        "# Near-field tracks with microphone error: range versus azimuth",
        "",
        br.run_line(res) + " Speech 13 dB, 1 m/s on a 1 m circle, RT60 0.3, bench_rescue's"
        " impairments, near-field grid and detector; trackers with score_noise = the"
        " detector's threshold.",
        "",
        "| seed | start | microphones | range error mean abs (signed) | azimuth error mean abs"
        " (median) | frames off 0.35 m | of those: range > 0.35 m / azimuth <= 20 deg |"
        " tracker | switches (0.35 m) | on source (0.35 m) | switches (azimuth 20 deg) |"
        " on source (azimuth) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in res["rows"]:
        p = r["per_frame"]
        first = True
        for name, t in r["trackers"].items():
            head = (
                f"| {r['seed']} | {r['azimuth0_deg']:g} deg | {br.mic_label(r['mic_sigma_m'])}"
                f" | {100 * p['mean_abs_range_error_m']:.1f} cm"
                f" ({100 * p['mean_range_error_m']:+.1f})"
                f" | {p['mean_abs_azimuth_error_deg']:.1f} deg"
                f" ({p['median_abs_azimuth_error_deg']:.1f}) | {100 * p['frames_off_gate']:.0f} %"
                f" | {100 * (p['off_gate_by_range'] or 0):.0f} % /"
                f" {100 * (p['off_gate_within_20deg'] or 0):.0f} %"
                if first
                else "| | | | | | |"
            )
            first = False
            lines.append(
                f"{head} | {name} | {t['switches_m']} | {t['on_source_m']}/{t['detected_frames']}"
                f" | {t['switches_azimuth']} | {t['on_source_azimuth']}/{t['detected_frames']} |"
            )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
