"""Two talkers: why the speech windows of ``bench_rescue.py --sections two`` fail.

Usage::

    python benchmarks/bench_two_speech.py                       # speech 13 and 0 dB
    python benchmarks/bench_two_speech.py --kinds white --snrs 13 --scenes 3

The very scenes, microphones and site recordings of ``bench_rescue.py``'s two-sources
section (seeds 5000 + 100 speech + 10 (snr + 10) + i, 6 s, far field, paper circle,
1.5 cm microphone error, RT60 0.3 s, one machine at 0.3 of the noise, the detector
calibrated on a 30 s noise-only recording of the same site with its known interferers),
evaluated window by window (1 s) with :func:`vinejax.rescue.find_sources` (k_max 4,
bootstrap 0, as the benchmark). Per window and talker:

* ACTIVE frames: the talker's own received frame power (``Scene.frame_snr_db``, the
  source alone at the microphones) above its clip's median, the detection
  requirement's definition of activity; a talker is active in a window with at least
  ``--min-active`` such frames;
* the outcome of a talker the search missed (and whether it lies within
  :data:`NEAR_MACHINE_DEG` of the machine, whose known-interferer suppression cuts part
  of its lobes) (no found source within 5 deg of it):
  ``silent`` (not active in the window), ``off`` (a found source that is no other
  talker's lies within 15 deg of it: found, estimate off by more than 5 deg),
  ``interferer`` (the source found instead lies within 10 deg of the machine),
  ``reflection`` (found instead elsewhere), ``stopped`` (no further source was
  reported: the stop rule).

Reported: the requirement's reading (both within 5 deg over every window) and the
reading over the windows in which both talkers are active, plus the breakdown.
Scenes and detectors are cached under ``--cache`` (the calibration is most of the time).

Writes ``benchmarks/results/rescue/<tag>.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import bench_rescue as B  # noqa: E402

OUTCOMES = ("ok", "silent", "off", "interferer", "reflection", "stopped")
#: a talker this close (deg) to the site's machine loses part of its lobes to the known
#: interferer's suppression (its TDOA within a suppression width in some pairs)
NEAR_MACHINE_DEG = 25.0


class _Args:
    mic_sigma = 0.015


class _Ctx:
    """What bench_rescue's helpers need of its Context (far field only)."""

    def __init__(self):
        from vinejax import grids
        from vinejax.rescue import scenes
        from vinejax.rescue.engine import make_engine
        from vinejax.srp.core import LocalizerConfig

        self.args = _Args()
        self.mics = scenes.paper_circle()
        self.grid = np.asarray(grids.default_grid(self.mics, "far"))
        self.config = LocalizerConfig(field="far")
        self.engine = make_engine(self.mics, self.grid, B.FS, self.config, frame=B.FRAME)

    true_mics = B.Context.true_mics
    scene_kw = B.Context.scene_kw


def site(
    ctx: _Ctx, kind: str, snr: float, i: int, n_src: int, cache: Path, seconds: float,
    heldout: bool = False, recalibrate: dict | None = None,
):  # fmt: skip
    """The benchmark's scene ``i`` (two talkers, or the pair's first alone) and its site
    detector, from the cache or built; ``heldout``: ``bench_two_heldout.py``'s scene
    instead (seeds 9000+, its rooms). ``recalibrate`` (calibrate_detector options): the
    detector calibrated again by the current code on the site's noise-only recording (kept
    in the cache too), not the cached one (a change to the calibration is measured on the
    same scenes); None: the cached detector."""
    from vinejax.rescue import Detector, calibrate_detector, scenes

    base = 9000 if heldout else 5000
    seed = base + 100 * (kind == "speech") + 10 * int(snr + 10) + i
    rng = np.random.default_rng([seed, 6])
    az = rng.uniform(0.0, 360.0)
    src = np.array([scenes.ring_point(2.0, az), scenes.ring_point(2.0, az + 60.0)])
    mics = ctx.true_mics(seed)
    if n_src == 1:
        src, seed = src[:1], seed + 50_000
    f = cache / f"{kind}_{snr:g}_{seed}.npz"
    f_noise = cache / f"noise_{kind}_{snr:g}_{seed}.npy"
    sk = ctx.scene_kw()
    if heldout:
        from bench_two_heldout import ROOMS

        dims, rt60 = ROOMS[i % len(ROOMS)]
        sk = sk | {"rt60": rt60, "room_dim": dims}

    def noise_recording():
        if f_noise.exists():
            return np.load(f_noise)
        if heldout:
            noise = scenes.static_scene(
                src, kinds=kind, seconds=B.NOISE_RECORDING_S, snr_db=snr, seed=seed, mics=mics,
                keep_components=True, noise_seed=seed + 500_000, **sk,
            ).components["noise"]  # fmt: skip
        else:
            noise = B._noise_recording(ctx, src, seed, kind, snr, mics, "same")
        np.save(f_noise, np.asarray(noise, np.float32))
        return noise

    def calibrated():
        return calibrate_detector(
            ctx.mics, B.FS, grid=ctx.grid, engine=ctx.engine, noise=noise_recording(),
            **(recalibrate or {}),
        )  # fmt: skip

    if f.exists():
        z = np.load(f, allow_pickle=False)
        det = (
            calibrated()
            if recalibrate is not None
            else Detector.from_dict(json.loads(str(z["detector"])))
        )
        return {k: z[k] for k in z.files if k != "detector"} | {"detector": det, "seed": seed}
    sc = scenes.static_scene(
        src, kinds=kind, seconds=seconds, snr_db=snr, seed=seed, mics=mics, **sk
    )  # fmt: skip
    det = calibrated()
    out = {
        "signals": sc.signals,
        "frame_snr_db": sc.frame_snr_db,
        "truth": sc.directions[:, 0],
        "machine": sc.noise_positions - sc.mics.mean(axis=0),
    }
    np.savez(f, detector=json.dumps(det.to_dict()), **out)
    return out | {"detector": det, "seed": seed}


def outcomes(found, truth, machine, active) -> list[str]:
    """Per talker: its outcome (:data:`OUTCOMES`) given the found estimates."""
    ests = np.array([np.asarray(s) for s in found]).reshape(-1, truth.shape[1])
    a = B._angle(ests[:, None], truth[None]) if len(ests) else np.zeros((0, len(truth)))
    out = []
    for t in range(len(truth)):
        if len(ests) and a[:, t].min() <= 5.0:
            out.append("ok")
            continue
        if not active[t]:
            out.append("silent")
            continue
        others = [j for j in range(len(truth)) if j != t]
        # found sources that are no other talker's (within 5 deg of one)
        free = [q for q in range(len(ests)) if not any(a[q, j] <= 5.0 for j in others)]
        if not free:
            out.append("stopped")
        elif min(a[q, t] for q in free) <= 15.0:
            out.append("off")
        elif any(B._angle(ests[q], machine).min() <= 10.0 for q in free):
            out.append("interferer")
        else:
            out.append("reflection")
    return out


def run(
    ctx, kind, snr, n_scenes, cache, seconds, min_active, find_kw, heldout=False,
    recalibrate=None,
) -> dict:  # fmt: skip
    from vinejax.rescue import Detector, find_sources, frame_evidence
    from vinejax.rescue.evidence import window_indices

    kw = {"grid": ctx.grid, "config": ctx.config, "frame": B.FRAME, "engine": ctx.engine}
    det_all = Detector(-np.inf, 0.01, "peak", "none (diagnostic)", 0)
    rows = []
    spur = {"windows": 0, "spurious": 0}
    for i in range(n_scenes):
        s = site(ctx, kind, snr, i, 2, cache, seconds, heldout, recalibrate)
        ev = frame_evidence(s["signals"], ctx.mics, B.FS, detector=s["detector"], **kw)
        e = s["frame_snr_db"]
        act = e > np.median(e, axis=1, keepdims=True)  # (2, L) the requirement's activity
        for _, _, idx in window_indices(ev, 1.0):
            win = (ev.times[idx[0]], ev.times[idx[-1]] + ev.frame_s)
            found = find_sources(ev, win, k_max=4, seed=s["seed"], bootstrap=0, **find_kw)
            forced = find_sources(ev, win, k_max=2, detector=det_all, bootstrap=0, **find_kw)
            n_act = act[:, idx].sum(axis=1)
            ests = [f.estimate for f in found]
            rows.append(
                {
                    "seed": s["seed"],
                    "t0": float(win[0]),
                    "active_frames": n_act.tolist(),
                    "dominant_frames": [
                        int(np.sum(e[0, idx] > e[1, idx] + 6)),
                        int(np.sum(e[1, idx] > e[0, idx] + 6)),
                    ],
                    "both_active": bool(np.all(n_act >= min_active)),
                    "n_found": len(found),
                    "both": B._both_within(ests, s["truth"], 5.0),
                    "forced": B._both_within([f.estimate for f in forced], s["truth"], 5.0),
                    "outcome": outcomes(ests, s["truth"], s["machine"], n_act >= min_active),
                    "errors_deg": [
                        float(B._angle(np.array(ests)[:, None], s["truth"][None])[:, t].min())
                        if ests
                        else None
                        for t in range(2)
                    ],
                    "acc": [f.accumulated_score for f in found],
                    "machine_deg": B._angle(s["truth"], s["machine"][:1]).tolist(),
                }
            )
        s1 = site(ctx, kind, snr, i, 1, cache, seconds, heldout, recalibrate)
        ev1 = frame_evidence(s1["signals"], ctx.mics, B.FS, detector=s1["detector"], **kw)
        for _, _, idx in window_indices(ev1, 1.0):
            win = (ev1.times[idx[0]], ev1.times[idx[-1]] + ev1.frame_s)
            f1 = find_sources(ev1, win, k_max=4, seed=s1["seed"], bootstrap=0, **find_kw)
            spur["windows"] += 1
            spur["spurious"] += len(f1) >= 2
        print(f"  {kind} {snr:+.0f} dB scene {i} done", flush=True)
    return {"rows": rows, "one_source": spur}


def summary(kind, snr, res) -> dict:
    rows = res["rows"]
    n = len(rows)
    both_act = [r for r in rows if r["both_active"]]
    act5 = [r for r in rows if min(r["active_frames"]) >= 5]  # a quarter of the window
    fail = [r for r in rows if not r["both"]]
    tally = {o: 0 for o in OUTCOMES}
    near = 0  # missed talkers within NEAR_MACHINE_DEG of the machine (a known interferer)
    for r in fail:
        for o, d in zip(r["outcome"], r["machine_deg"], strict=True):
            tally[o] += 1
            near += o != "ok" and d < NEAR_MACHINE_DEG
    sp = res["one_source"]
    return {
        "kind": kind,
        "snr_db": snr,
        "windows": n,
        "both_within_5deg": sum(r["both"] for r in rows) / max(n, 1),
        "windows_both_active": len(both_act),
        "both_within_5deg_both_active": sum(r["both"] for r in both_act) / max(len(both_act), 1),
        "forced_k2": sum(r["forced"] for r in rows) / max(n, 1),
        "forced_k2_both_active": sum(r["forced"] for r in both_act) / max(len(both_act), 1),
        "fewest_active_frames_of_a_talker": int(min(min(r["active_frames"]) for r in rows)),
        "windows_both_active_5": len(act5),
        "both_within_5deg_both_active_5": sum(r["both"] for r in act5) / max(len(act5), 1),
        "failing_windows": len(fail),
        "missed_talkers_by_outcome": tally,
        "missed_talkers_near_machine": near,
        "one_source_windows": sp["windows"],
        "one_source_spurious_second": sp["spurious"] / max(sp["windows"], 1),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kinds", default="speech")
    ap.add_argument("--snrs", default="13,0")
    ap.add_argument("--scenes", type=int, default=10)
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--min-active", type=int, default=1, help="active frames of a talker")
    ap.add_argument("--cache", type=Path, default=Path("/tmp/vinejax_two_speech"))
    ap.add_argument("--find", default="{}", help="find_sources options (JSON)")
    ap.add_argument("--tag", default="two_speech")
    ap.add_argument(
        "--heldout", action="store_true", help="bench_two_heldout.py's scenes (seeds 9000+)"
    )
    ap.add_argument(
        "--recalibrate",
        default=None,
        help="calibrate every site's detector again with the current code (not the cached"
        " one), with these calibrate_detector options (JSON, e.g. '{}')",
    )
    args = ap.parse_args(argv)
    args.cache.mkdir(parents=True, exist_ok=True)
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    ctx = _Ctx()
    find_kw = json.loads(args.find)
    out, summ = {}, []
    for kind in args.kinds.split(","):
        for snr in (float(v) for v in args.snrs.split(",")):
            recal = None if args.recalibrate is None else json.loads(args.recalibrate)
            res = run(ctx, kind, snr, args.scenes, args.cache, args.seconds, args.min_active,
                      find_kw, args.heldout, recal)  # fmt: skip
            out[f"{kind}_{snr:g}"] = res
            summ.append(summary(kind, snr, res))
            print(json.dumps(summ[-1]), flush=True)
    res = {
        "command": "python benchmarks/bench_two_speech.py " + " ".join(argv or sys.argv[1:]),
        "machine": B.run_machine(load0),
        "summary": summ,
        "windows": out,
        "seconds": time.perf_counter() - t0,
    }  # fmt: skip
    B.write_json(args.tag, res)
    lines = [
        "# bench_two_speech", "", f"Command: `{res['command']}`. Load {load0[0]:.1f} ->"
        f" {os.getloadavg()[0]:.1f}, {os.cpu_count()} cores, {res['seconds']:.0f} s, HEAD"
        f" {res['machine']['git_head']}. Site-recording detector (known interferers).", "",
        f"| kind | SNR | both within 5 deg (requirement: all windows) | windows with both"
        f" talkers active (>= {args.min_active} frame) | both within 5 deg there | windows"
        " with both active in >= 5 frames: both within 5 deg | fewest active frames of a"
        " talker in a window | forced 2 peaks (all / both active) | missed talkers in"
        f" failing windows (of them within {NEAR_MACHINE_DEG:g} deg of the machine) | one"
        " source: spurious second |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    for s in summ:
        t = ", ".join(f"{k} {v}" for k, v in s["missed_talkers_by_outcome"].items() if k != "ok")
        lines.append(
            f"| {s['kind']} | {s['snr_db']:g} dB | {s['both_within_5deg']:.0%} of {s['windows']}"
            f" | {s['windows_both_active']} | {s['both_within_5deg_both_active']:.0%} |"
            f" {s['both_within_5deg_both_active_5']:.0%} of {s['windows_both_active_5']} |"
            f" {s['fewest_active_frames_of_a_talker']} of 21 |"
            f" {s['forced_k2']:.0%} / {s['forced_k2_both_active']:.0%} | {t}"
            f" ({s['missed_talkers_near_machine']} near the machine) |"
            f" {s['one_source_spurious_second']:.1%} of {s['one_source_windows']} |"
        )
    (B.RESULTS / f"{args.tag}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
