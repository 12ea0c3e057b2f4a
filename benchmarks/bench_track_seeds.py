"""Tracks on more moving speech scenes than bench_rescue's one: seeds and start angles (issue 15).

bench_rescue's ``track`` section walks one speech scene (seed 9001, start 30 deg). This
script renders the same kind of scene (``vinejax.rescue.scenes.moving_scene``: 1 m/s on a
2 m circle, 60 s, speech at 13 dB, RT60 0.3, the project's impairments, 1.5 cm microphone
error unless a row says exact) for several seeds and start angles, localizes every frame
with bench_rescue's engine and 1 % false-alarm detector, and feeds the detected frames to
``Tracker("far")`` under four settings:

- ``former``: 5 deg measurement noise, no merging (the tracker before this work);
- ``5deg+merge``: 5 deg, merging on;
- ``8deg``: 8 deg, no merging;
- ``defaults``: the current defaults (8 deg, merging on).

Per scene and setting: switches of the track matched to the source (bench_rescue's
CLEAR-MOT association: the previous match kept while within 20 deg, else the nearest track
within 20 deg), the same on every track's RTS-smoothed path (the offline output), and the
filter / smoother error over the per-frame error. Per scene also the white-noise equivalent
of the per-frame errors inside 20 deg, ``sd * sqrt(1 + 2 sum_k rho_k)`` (the sum up to the
first negative lag), the figure the 8 deg default was read from. Rows marked ``held out``
were rendered only after that default was chosen.

For the defaults also: the error ratios against the direction the sound arrives from
(``bench_rescue.arrival_directions``: the source r / c earlier) and the fixed-lag paths
(``Tracker.smoothed(id, lag=L)`` for bench_rescue's ``TRACK_LAGS_S``, 0.1 and 0.5 s: a live
display L s late, ``StreamingLocalizer(track_lag=L)``) with their switches.

    python benchmarks/bench_track_seeds.py            # 9 scenes, ~15 min on 2 cores
    python benchmarks/bench_track_seeds.py --quick    # 2 scenes of 20 s

Writes ``benchmarks/results/track_seeds.json`` and ``.md``.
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
import bench_rescue as br  # noqa: E402 - the association and helpers of the benchmark

from vinejax.rescue.track import ADAPTIVE_FAR  # noqa: E402

#: (seed, start azimuth deg, microphone error m, held out)
SCENES = (
    (9001, 30.0, 0.015, False),  # bench_rescue's speech scene
    (9001, 30.0, 0.0, False),
    (9101, 120.0, 0.015, False),
    (9201, 250.0, 0.015, False),
    (9301, 75.0, 0.015, False),
    (9401, 300.0, 0.015, False),
    (9501, 180.0, 0.015, True),
    (9601, 10.0, 0.015, True),
    (9701, 215.0, 0.015, True),
)
SETTING_TEXT = {
    "former": "5 deg, no merging (before this work)",
    "5deg+merge": "5 deg, merging",
    "8deg": "8 deg, no merging",
    "defaults": "the defaults: 8 deg, merging",
    "score_noise": "the defaults with score_noise = the detector's threshold",
    "adaptive": "score_noise with rescue.track.ADAPTIVE_FAR (clean frames 0.5 deg, gate floor"
    " 8 deg, process noise 1e-4 switching to 1 on large innovations)",
}
SETTINGS = {
    "former": {"measurement_noise": math.radians(5.0), "merge_gate": False},
    "5deg+merge": {"measurement_noise": math.radians(5.0)},
    "8deg": {"merge_gate": False},
    "defaults": {},
    "score_noise": {"score_noise": "threshold"},  # the far-field detector's, at run time
    "adaptive": {"score_noise": "threshold", **ADAPTIVE_FAR},
}


def _angle(u, v) -> np.ndarray:
    u = np.asarray(u, np.float64)
    v = np.asarray(v, np.float64)
    c = np.sum(u * v, -1) / (np.linalg.norm(u, axis=-1) * np.linalg.norm(v, axis=-1))
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def _switches(ids) -> int:
    ids = [k for k in ids if k > 0]
    return sum(1 for a, b in zip(ids, ids[1:], strict=False) if a != b)


def follow(ev, truth, arrival=None, lags=(), **kw) -> dict:
    """One tracker setting over a scene's evidence (``bench_rescue.follow_tracker``)."""
    return br.follow_tracker(ev, truth, arrival, lags, **kw)


def white_equivalent_deg(ev, truth) -> dict:
    """sd, correlation time and white-noise equivalent sd of the in-gate per-frame errors."""
    az = np.arctan2(ev.estimates[:, 1], ev.estimates[:, 0])
    err = np.degrees(np.angle(np.exp(1j * (az - np.arctan2(truth[:, 1], truth[:, 0])))))
    x = np.where(ev.detected & ev.valid & (np.abs(err) < 20.0), err, np.nan)
    x = x - np.nanmean(x)
    s2 = np.nanvar(x)
    rho = []
    for k in range(1, 40):
        a, b = x[:-k], x[k:]
        m = ~np.isnan(a) & ~np.isnan(b)
        rho.append(float(np.mean(a[m] * b[m]) / s2))
    rho = np.array(rho)
    cut = int(np.argmax(rho < 0)) if np.any(rho < 0) else rho.size
    tau = 1.0 + 2.0 * float(rho[:cut].sum())
    return {"sd_deg": math.sqrt(s2), "tau_frames": tau, "white_equivalent_deg": math.sqrt(s2 * tau)}


def main(argv: list[str] | None = None) -> int:
    from vinejax.rescue import scenes

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="two scenes of 20 s")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    args = ap.parse_args(argv)
    seconds = 20.0 if args.quick else 60.0
    todo = SCENES[:2] if args.quick else SCENES
    t0 = time.perf_counter()
    load0 = os.getloadavg()
    ctx = br.Context(SimpleNamespace(calibration_s=30.0 if args.quick else 90.0, mic_sigma=0.015))
    rows = []
    for seed, az0, sigma, held_out in todo:
        t = time.perf_counter()
        sc = scenes.moving_scene(radius=2.0, speed=1.0, seconds=seconds, azimuth0_deg=az0,
                                 kind="speech", snr_db=13.0, seed=seed,
                                 mics=ctx.true_mics(seed, sigma), **ctx.scene_kw())  # fmt: skip
        ev = ctx.evidence(sc.signals, "far")
        truth = sc.directions[0]
        row = {"seed": seed, "azimuth0_deg": az0, "mic_sigma_m": sigma, "held_out": held_out}
        row.update(white_equivalent_deg(ev, truth))
        arrival = br.arrival_directions(sc, ev.times + ev.frame_s / 2)
        thr = ctx.detector["far"].threshold
        row["settings"] = {
            name: follow(ev, truth, **kw) if name not in ("defaults", "score_noise", "adaptive")
            else
            follow(ev, truth, arrival, br.TRACK_LAGS_S,
                   **{k: thr if v == "threshold" else v for k, v in kw.items()})
            for name, kw in SETTINGS.items()
        }  # fmt: skip
        row["seconds"] = time.perf_counter() - t
        rows.append(row)
        print(
            f"seed {seed} az0 {az0:g} mic {sigma:g} m: white-equivalent"
            f" {row['white_equivalent_deg']:.1f} deg; switches (smoothed paths) "
            + ", ".join(
                f"{n} {r['switches']} ({r['switches_smoothed_paths']})"
                for n, r in row["settings"].items()
            ),
            flush=True,
        )
    res = {
        "command": "python benchmarks/bench_track_seeds.py " + " ".join(argv or sys.argv[1:]),
        "seconds_per_scene": seconds,
        "settings": SETTING_TEXT,
        "rows": rows,
        "machine": br.run_machine(load0),
        "total_s": time.perf_counter() - t0,
    }
    stem = "track_seeds_quick" if args.quick else "track_seeds"
    br.write_results(args.out, stem, res, markdown)
    print(markdown(res))
    return 0


def markdown(res: dict) -> str:
    names = list(res["settings"])
    lines = [
        "# Tracks on moving speech scenes: seeds and start angles",
        "",
        br.run_line(res) + " Speech 13 dB,"
        f" 1 m/s on a 2 m circle,"
        f" {res['seconds_per_scene']:g} s, RT60 0.3, bench_rescue's impairments and detector."
        " Requirement: <= 1 switch in 60 s, track error <= 0.7x the per-frame error.",
        "",
        "Switches: the track matched to the source (bench_rescue's CLEAR-MOT association), in"
        " brackets the same on every track's RTS-smoothed path (offline). Settings: "
        + "; ".join(f"{k}: {v}" for k, v in res["settings"].items())
        + ". White-noise equivalent: the in-gate per-frame errors' sd * sqrt(tau). Held out:"
        " rendered after the 8 deg default was chosen.",
        "",
        "| seed | start | microphones | held out | white-equivalent (sd, tau) | "
        + " | ".join(f"{n}: switches | {n}: filter / smoother" for n in names)
        + " |",
        "|---|---|---|---|---|" + "---|---|" * len(names),
    ]
    for r in res["rows"]:
        cells = []
        for n in names:
            s = r["settings"][n]
            cells += [
                f"{s['switches']} ({s['switches_smoothed_paths']})",
                f"{s['filter_ratio']:.2f}x / {s['smoothed_ratio']:.2f}x",
            ]
        mic = "exact" if r["mic_sigma_m"] == 0 else f"{100 * r['mic_sigma_m']:g} cm error"
        lines.append(
            f"| {r['seed']} | {r['azimuth0_deg']:g} deg | {mic} | {'yes' if r['held_out'] else ''}"
            f" | {r['white_equivalent_deg']:.1f} deg ({r['sd_deg']:.1f}, {r['tau_frames']:.1f}) | "
            + " | ".join(cells)
            + " |"
        )
    tot = {n: sum(r["settings"][n]["switches"] for r in res["rows"]) for n in names}
    tot_s = {
        n: sum(r["settings"][n]["switches_smoothed_paths"] for r in res["rows"]) for n in names
    }
    ok = {n: sum(r["settings"][n]["switches"] <= 1 for r in res["rows"]) for n in names}
    lines += [
        "",
        "Totals: "
        + "; ".join(
            f"{n} {tot[n]} switches ({tot_s[n]} smoothed paths), {ok[n]}/{len(res['rows'])}"
            " scenes <= 1"
            for n in names
        )
        + ".",
        "",
    ]
    for setting in ("defaults", "score_noise", "adaptive"):
        lines += _lag_table(res, setting)
    return "\n".join(lines)


def _lag_table(res: dict, setting: str) -> list[str]:
    lines: list[str] = []
    dflt = [r["settings"].get(setting, {}) for r in res["rows"]]
    lags = [k for k in (dflt[0] if dflt else {}) if k.startswith("lag_")]
    if lags and all("filter_arrival_ratio" in d for d in dflt):
        head, cols = ["seed", "microphones", "filter"], [f"lag {k[4:]}" for k in lags]
        lines += [
            f"Setting {setting} against the direction the sound arrives from (the source r / c ="
            " 5.8 ms earlier: bench_rescue.arrival_directions), with the fixed-lag paths"
            " (`Tracker.smoothed(id, lag=L)`: a live display L s late): error ratios, in"
            " brackets against the scene's truth, and the switches of the fixed-lag paths.",
            "",
            *br.table_head(head, cols, ["smoother"], ["switches: filter", *cols, "smoothed"]),
        ]
        for r, d in zip(res["rows"], dflt, strict=True):
            cells = br.reading_cells(d, lags, "{:.2f}", "x")
            lines.append(f"| {r['seed']} | {br.mic_label(r['mic_sigma_m'])} | {cells} |")
        ok = {k: sum(d[k]["switches_paths"] <= 1 for d in dflt) for k in lags}
        lines += [
            "",
            "Fixed-lag paths with <= 1 switch: "
            + ", ".join(f"lag {k[4:]} {ok[k]}/{len(dflt)}" for k in lags)
            + ".",
            "",
        ]
    return lines


if __name__ == "__main__":
    sys.exit(main())
