"""Issue 15's numbers: detection, evidence over time, several sources, tracks, regions, cost.

Usage::

    python benchmarks/bench_rescue.py            # full run (tens of minutes on 2 cores)
    python benchmarks/bench_rescue.py --quick    # a few scenes per condition (minutes)
    python benchmarks/bench_rescue.py --sections evidence,two   # some sections only

Every scene is simulated by :mod:`vinejax.rescue.scenes` (pyroomacoustics image-source
rooms, RT60 0.3 s, 8 x 7 x 3 m, diffuse + one directional noise source; speech is the
committed espeak-ng calls of ``vinejax/rescue/speech/``), deterministic in its seed, and
localized with the paper's circle (5 microphones on a 0.33 m ring), 2048-sample frames at
44.1 kHz, the default grids (near field 3 m x 3 m at 5 cm, far field 1 degree).
Impairments (the project's, :class:`vinejax.reproduce.Settings`): the localizer assumes
the nominal circle while the scene's microphones are displaced by N(0, ``--mic-sigma``)
per coordinate (default 1.5 cm; each scene its own draw), and microphone self-noise
16 dB below the noise. ``--mic-sigma 0`` gives the exact-array figures.

Sections (each number beside its requirement from the issue, PASS / FALLS SHORT):

* ``evidence``: static source 0.5-1.5 m, white noise and speech, -5 / 0 / 13 dB, one 2 s
  window per scene: the accumulated estimate (:func:`vinejax.rescue.integrate`) against
  the mean per-frame error on the same (valid, detected) frames and against a plain
  sum of those frames' maps (grid argmax, no refinement). Also the coverage of the
  nominal 90 % region and, on the 0 dB speech scenes, the detection rate of the frames
  whose source energy is above the clip's median at the 1 % false-alarm threshold
  (and the false-alarm rate the threshold actually gives on the scene's own noise).
* ``two``: two static sources 60 degrees apart at 2 m, far field, 1 s windows:
  share of windows in which :func:`vinejax.rescue.find_sources` finds both within 5 deg,
  and the spurious-second rate of one source alone, per detector calibration
  (:data:`READING_NAMES`: simulated, a site recording, each without the accumulated
  test, a second calibration seed, and a diffuse-only diagnostic).
* ``track``: a source walking around the array at 1 m/s on a 2 m circle for 60 s, far
  field: the track error (mean angular error of the track over time) against the
  per-frame error on the same frames, and the number of track switches.
* ``cost``: ``vinejax localize`` on a 60 s recording with every issue-15 option against
  the plain per-frame command, wall time of the whole command (subprocess), best of 3.

Writes ``benchmarks/results/rescue/rescue[_quick].json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
# this checkout's vinejax, also when an older copy is installed in site-packages
sys.path.insert(0, str(ROOT))
RESULTS = ROOT / "benchmarks" / "results" / "rescue"
FS = 44100.0
FRAME = 2048
SECTIONS = ("evidence", "two", "track", "cost")


# ----------------------------------------------------------------------------- helpers


def _angle(u, v) -> np.ndarray:
    """Angle (degrees) between unit vectors ``(..., D)``."""
    u = np.asarray(u, np.float64)
    v = np.asarray(v, np.float64)
    u = u / np.linalg.norm(u, axis=-1, keepdims=True)
    v = v / np.linalg.norm(v, axis=-1, keepdims=True)
    return np.degrees(np.arccos(np.clip(np.sum(u * v, axis=-1), -1.0, 1.0)))


def _verdict(ok: bool) -> str:
    return "PASS" if ok else "FALLS SHORT"


def _machine() -> dict:
    import jax

    return {
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "jax": jax.__version__,
        "cpu_count": os.cpu_count(),
        "loadavg_start": list(os.getloadavg()),
        "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "git_head": _git("rev-parse", "--short", "HEAD"),
        # code measured that was not committed yet (the tree is shared while the issue is
        # built): the files named here differed from HEAD at the start of the run
        "git_dirty": _git("status", "--short", "--", "vinejax").splitlines(),
    }


def _git(*args: str) -> str:
    try:
        p = subprocess.run(["git", *args], capture_output=True, text=True, cwd=ROOT, check=True)
    except (OSError, subprocess.CalledProcessError):
        return ""
    return p.stdout.strip()


class Context:
    """Nominal geometry, grids, evidence engines and detectors, built once."""

    def __init__(self, args):
        from vinejax import grids
        from vinejax.rescue import calibrate_detector, scenes
        from vinejax.rescue.engine import make_engine
        from vinejax.srp.core import LocalizerConfig

        self.args = args
        self.mics = scenes.paper_circle()
        self.grid = {
            "near": np.asarray(grids.default_grid(self.mics, "near")),
            "far": np.asarray(grids.default_grid(self.mics, "far")),
        }
        self.config = {f: LocalizerConfig(field=f) for f in ("near", "far")}
        self.engine, self.detector, self.calibration_s = {}, {}, {}
        for f in ("near", "far"):
            t = time.perf_counter()
            eng = make_engine(self.mics, self.grid[f], FS, self.config[f], frame=FRAME)
            self.engine[f] = eng
            self.detector[f] = calibrate_detector(
                self.mics,
                FS,
                grid=self.grid[f],
                config=self.config[f],
                false_alarm=0.01,
                seconds=args.calibration_s,
                seed=12345,
                engine=eng,
            )
            self.calibration_s[f] = time.perf_counter() - t

    def true_mics(self, seed: int, sigma: float | None = None) -> np.ndarray:
        """The scene's real microphones: nominal + N(0, sigma) (seeded per scene)."""
        sigma = self.args.mic_sigma if sigma is None else sigma
        rng = np.random.default_rng([seed, 77])
        return self.mics + sigma * rng.standard_normal(self.mics.shape)

    def evidence(self, signals, field: str):
        from vinejax.rescue import frame_evidence

        return frame_evidence(
            signals,
            self.mics,
            FS,
            grid=self.grid[field],
            config=self.config[field],
            frame=FRAME,
            detector=self.detector[field],
            engine=self.engine[field],
        )

    def scene_kw(self) -> dict:
        """The project's impairments (reproduce.Settings): self-noise 16 dB below the
        noise, directional noise 0.3 of it; RT60 0.3 s."""
        return {
            "rt60": 0.3,
            "sensor_below_noise_db": 16.0,
            "noise_source_fraction": 0.3,
            "fs": FS,
            "frame": FRAME,
        }


# ----------------------------------------------------------------------------- evidence


def section_evidence(ctx: Context) -> dict:
    """:func:`evidence_pass` for each microphone error of ``--mic-sigmas``."""
    return {f"mic_sigma_{s:g}": evidence_pass(ctx, s) for s in ctx.args.mic_sigma_list}


def evidence_pass(ctx: Context, sigma: float) -> dict:
    """Accumulated 2 s estimate vs per-frame mean vs plain map sum; coverage; detection."""
    from vinejax.rescue import integrate, scenes

    print(f" microphone error {sigma:g} m", flush=True)

    n_scenes = ctx.args.scenes
    grid = ctx.grid["near"]
    rows = []
    detection = {"active": 0, "detected": 0, "noise_frames": 0, "noise_detected": 0}
    t_start = time.perf_counter()
    for kind in ("white", "speech"):
        for snr in (-5.0, 0.0, 13.0):
            per = []
            for i in range(n_scenes):
                seed = 1000 * (kind == "speech") + 100 * int(snr + 10) + i
                rng = np.random.default_rng([seed, 5])
                src = scenes.ring_point(rng.uniform(0.5, 1.5), rng.uniform(0.0, 360.0))
                keep = kind == "speech" and snr == 0.0
                sc = scenes.static_scene(
                    src,
                    kinds=kind,
                    seconds=2.0,
                    snr_db=snr,
                    seed=seed,
                    mics=ctx.true_mics(seed, sigma),
                    keep_components=keep,
                    **ctx.scene_kw(),
                )
                ev = ctx.evidence(sc.signals, "near")
                win = integrate(ev, window_s=2.0, level=0.9, seed=seed)[0]
                idx = win.frames
                used = idx[ev.detected[idx] & ev.valid[idx]]
                truth = src
                r = {"seed": seed, "n_frames": int(idx.size), "n_used": int(used.size)}
                if used.size:
                    pf = np.linalg.norm(ev.estimates[used] - truth, axis=1)
                    gsum = ev.frame_maps(used).sum(axis=0)
                    plain = grid[int(np.argmax(gsum))]
                    r.update(
                        per_frame=float(np.mean(pf)),
                        plain_sum=float(np.linalg.norm(plain - truth)),
                        accumulated=float(np.linalg.norm(win.estimate - truth)),
                        covered=bool(win.region.contains(truth)),
                    )
                if keep:  # detection at 1 % false alarms on 0 dB speech
                    e = sc.frame_snr_db[0]
                    active = e > np.median(e)
                    detection["active"] += int(active.sum())
                    detection["detected"] += int(ev.detected[active].sum())
                    noise = sc.components["noise"]
                    ev_n = ctx.evidence(noise, "near")
                    detection["noise_frames"] += int(ev_n.valid.sum())
                    detection["noise_detected"] += int(ev_n.detected.sum())
                    _detection_readings(ctx, detection, sc, src, seed, sigma, active)
                per.append(r)
            ok = [r for r in per if "accumulated" in r]
            acc = np.array([r["accumulated"] for r in ok])
            pf = np.array([r["per_frame"] for r in ok])
            ps = np.array([r["plain_sum"] for r in ok])
            rows.append(
                {
                    "kind": kind,
                    "snr_db": snr,
                    "windows": len(per),
                    "windows_with_frames": len(ok),
                    "frames_used_mean": float(np.mean([r["n_used"] for r in per])),
                    "per_frame_mean_m": float(np.mean(pf)) if ok else None,
                    "plain_sum_mean_m": float(np.mean(ps)) if ok else None,
                    "accumulated_mean_m": float(np.mean(acc)) if ok else None,
                    "ratio_accumulated_per_frame": float(np.mean(acc) / np.mean(pf))
                    if ok
                    else None,
                    "ratio_plain_sum_per_frame": float(np.mean(ps) / np.mean(pf)) if ok else None,
                    "ratio_accumulated_plain_sum": float(np.mean(acc) / np.mean(ps))
                    if ok
                    else None,
                    "share_windows_acc_not_worse_than_per_frame": float(np.mean(acc <= pf))
                    if ok
                    else None,
                    "share_windows_acc_not_worse_than_plain_sum": float(np.mean(acc <= ps + 1e-9))
                    if ok
                    else None,
                    "coverage_90": float(np.mean([r["covered"] for r in ok])) if ok else None,
                    "scenes": per,
                }
            )
            print(_evidence_line(rows[-1]), flush=True)
    covered = [r["covered"] for row in rows for r in row["scenes"] if "covered" in r]
    det_rate = detection["detected"] / max(detection["active"], 1)
    fa = detection["noise_detected"] / max(detection["noise_frames"], 1)
    for rd in detection.get("readings", {}).values():
        rd["rate"] = rd["detected"] / max(rd["active"], 1)
        rd["false_alarm_on_scene_noise"] = rd["noise_detected"] / max(rd["noise_frames"], 1)
    return {
        "mic_sigma": sigma,
        "rows": rows,
        "coverage_90_all": float(np.mean(covered)),
        "coverage_windows": len(covered),
        "detection": {
            **detection,
            "rate": det_rate,
            "false_alarm_on_scene_noise": fa,
            "detector": ctx.detector["near"].to_dict(),
        },
        "seconds": time.perf_counter() - t_start,
    }


#: seconds of a noise-only calibration recording (the site with nobody calling)
NOISE_RECORDING_S = 30.0


def _noise_recording(ctx: Context, src, seed: int, kind: str, snr: float, mics, site: str):
    """A noise-only recording (``(M, T)``) for the detector's calibration: ``"same"`` site
    as scene ``seed`` (same room, poses and noise-source positions; another noise
    realisation, ``noise_seed``), or ``"other"``: another site (another seed: room
    placement and noise-source position differ). Never the evaluated noise itself."""
    from vinejax.rescue import scenes

    kw = {"noise_seed": seed + 500_000} if site == "same" else {}
    sc = scenes.static_scene(
        src,
        kinds=kind,
        seconds=NOISE_RECORDING_S,
        snr_db=snr,
        seed=seed if site == "same" else seed + 700_000,
        mics=mics,
        keep_components=True,
        **kw,
        **ctx.scene_kw(),
    )
    return sc.components["noise"]


def _detection_readings(ctx: Context, detection: dict, sc, src, seed, sigma, active) -> None:
    """The detection rate and the false alarms on the scene's own noise with other
    detectors than the context's (simulated calibration, score or level rise): the
    score's threshold alone (the detector before the level-rise term), and detectors
    calibrated on a noise-only recording of the same site (another realisation) and of
    another site. Adds to ``detection["readings"]``."""
    from vinejax.rescue import calibrate_detector, frame_evidence

    eng = ctx.engine["near"]
    cal = {"mics": ctx.mics, "fs": FS, "grid": ctx.grid["near"], "engine": eng}
    cache = ctx.__dict__.setdefault("_t2_detectors", {})
    if "peak_only" not in cache:
        cache["peak_only"] = calibrate_detector(
            **cal, seconds=ctx.args.calibration_s, seed=12345, floor_s=None, next_sources=0
        )
    mics = ctx.true_mics(seed, sigma)
    dets = {
        "simulated, score threshold alone (before)": cache["peak_only"],
        "simulated, score or level rise (default)": ctx.detector["near"],
        "recording of the same site": calibrate_detector(
            **cal, noise=_noise_recording(ctx, src, seed, "speech", 0.0, mics, "same"),
            next_sources=0,
        ),
    }  # fmt: skip
    if ("other", sigma) not in cache:  # one recording of another site for every scene
        cache[("other", sigma)] = calibrate_detector(
            **cal, noise=_noise_recording(ctx, src, 424_242, "speech", 0.0, mics, "other"),
            next_sources=0,
        )  # fmt: skip
    dets["recording of another site"] = cache[("other", sigma)]
    out = detection.setdefault("readings", {})
    for name, det in dets.items():
        kw = {"grid": ctx.grid["near"], "config": ctx.config["near"], "frame": FRAME}
        ev = frame_evidence(sc.signals, ctx.mics, FS, detector=det, engine=eng, **kw)
        ev_n = frame_evidence(sc.components["noise"], ctx.mics, FS, detector=det, engine=eng, **kw)
        r = out.setdefault(
            name, {"active": 0, "detected": 0, "noise_frames": 0, "noise_detected": 0}
        )
        r["active"] += int(active.sum())
        r["detected"] += int(ev.detected[active].sum())
        r["noise_frames"] += int(ev_n.valid.sum())
        r["noise_detected"] += int(ev_n.detected.sum())
        r["calibration"] = det.calibration


def _evidence_line(r: dict) -> str:
    if r["per_frame_mean_m"] is None:
        return f"  {r['kind']:6s} {r['snr_db']:+5.0f} dB: no window with detected frames"
    return (
        f"  {r['kind']:6s} {r['snr_db']:+5.0f} dB: per-frame {r['per_frame_mean_m']:.3f} m,"
        f" plain sum {r['plain_sum_mean_m']:.3f} m, accumulated {r['accumulated_mean_m']:.3f} m"
        f" (x{r['ratio_accumulated_per_frame']:.2f} per-frame, "
        f"x{r['ratio_accumulated_plain_sum']:.2f} plain sum), coverage {r['coverage_90']:.2f},"
        f" {r['frames_used_mean']:.1f} frames/window"
    )


# ----------------------------------------------------------------------------- two sources


def section_two(ctx: Context) -> dict:
    """Two static sources 60 deg apart at 2 m: both within 5 deg in >= 80 % of 1 s windows;
    and one source alone (the first of the pair, its own scene): the share of windows with
    a spurious second source. Two calibrations of the detector (and of its further-source
    thresholds, the stop rule's null): the simulated default, and a 30 s noise-only
    recording of the same site (another noise realisation, never the evaluated noise)."""
    from vinejax.rescue import Detector, calibrate_detector, find_sources, frame_evidence, scenes
    from vinejax.rescue.evidence import window_indices

    # diagnostic: a detector that detects everything, so find_sources returns k_max peaks
    # (localization of both sources, separated from the detection that stops the search)
    det_all = Detector(-math.inf, 0.01, ctx.detector["far"].statistic, "none (diagnostic)", 0)
    # diagnostic: two peaks forced, each estimated from the frames that carry it (the
    # default accumulate="detected": the evidence's detections, then the frames whose
    # suppressed score passes the loose threshold): an accumulated test that always passes
    d0 = ctx.detector["far"]
    always = tuple((-math.inf,) * len(r) for r in d0.accumulated_thresholds)
    det_carry = d0._replace(accumulated_thresholds=always)
    eng = ctx.engine["far"]
    kw = {"grid": ctx.grid["far"], "config": ctx.config["far"], "frame": FRAME, "engine": eng}
    out = []
    t_start = time.perf_counter()
    seconds = ctx.args.two_seconds

    def scene(src, kind, snr, seed, mics):
        return scenes.static_scene(
            src, kinds=kind, seconds=seconds, snr_db=snr, seed=seed, mics=mics, **ctx.scene_kw()
        )  # fmt: skip

    def recorded(src, kind, snr, seed, mics):
        """The site's noise-only recording's detectors: with its known interferers learned
        (the default for a recording) and without (interferers=0, as before)."""
        noise = _noise_recording(ctx, src, seed, kind, snr, mics, "same")
        cal = {"grid": ctx.grid["far"], "engine": eng, "noise": noise}
        return (
            calibrate_detector(ctx.mics, FS, **cal),
            calibrate_detector(ctx.mics, FS, interferers=0, **cal),
        )

    learned = []  # per site recording: interferers learned, bearing error to the machine

    # the same detectors without the accumulated-window test (the per-frame window tests
    # alone: find_sources before it), and the simulated calibration on a second noise seed
    def frames_only(e):
        return e._replace(detector=e.detector._replace(accumulated_rate=None))

    sim = {"grid": ctx.grid["far"], "engine": eng, "seconds": ctx.args.calibration_s}
    det_seed2 = calibrate_detector(ctx.mics, FS, seed=54321, **sim)
    # diagnostic: calibrated on diffuse + sensor noise only (no directional noise source),
    # the stop rule's null without the static noise that accumulates like a source
    det_diffuse = calibrate_detector(ctx.mics, FS, seed=12345, noise_sources=None, **sim)
    readings = tuple(READINGS)

    def readings_of(src, kind, snr, seed, mics):
        """The scene and its evidence under every reading (simulated calibration, the
        site recording's, each without the accumulated test, second seed, diffuse only)."""
        sc = scene(src, kind, snr, seed, mics)
        e = ctx.evidence(sc.signals, "far")
        d_rec, d_rec0 = recorded(src, kind, snr, seed, mics)
        e_rec = frame_evidence(sc.signals, ctx.mics, FS, detector=d_rec, **kw)
        # the per-frame detection is the same with or without interferers (never suppressed)
        e_rec0 = e_rec._replace(detector=d_rec0)
        machine = sc.noise_positions - sc.mics.mean(axis=0)
        err = [float(np.min(_angle(np.asarray(p)[None], machine))) for p in d_rec.interferers]
        learned.append({"kind": kind, "snr_db": snr, "seed": seed, "bearing_error_deg": err})
        e2 = frame_evidence(sc.signals, ctx.mics, FS, detector=det_seed2, **kw)
        e3 = frame_evidence(sc.signals, ctx.mics, FS, detector=det_diffuse, **kw)
        evs = (e, e_rec, frames_only(e), frames_only(e_rec), e2, e3, e_rec0, e_rec, e_rec)
        return sc, e, dict(zip(readings, evs, strict=True))

    def windows_1s(e):  # (t0, t1) of each 1 s window of whole frames
        for _, _, idx in window_indices(e, 1.0):
            yield e.times[idx[0]], e.times[idx[-1]] + e.frame_s

    for kind in ("white", "speech"):
        for snr in ctx.args.two_snrs:
            c = {k: 0 for k in ("wins", "forced", "forced_carry", "extra", "one_wins")}
            c.update({f"{k}{t}": 0 for k in ("both", "spurious", "one_first") for t in readings})
            hist = {f"{k}{t}": [] for k in ("two", "one") for t in readings}
            for i in range(ctx.args.two_scenes):
                seed = 5000 + 100 * (kind == "speech") + 10 * int(snr + 10) + i
                rng = np.random.default_rng([seed, 6])
                az = rng.uniform(0.0, 360.0)
                src = np.array([scenes.ring_point(2.0, az), scenes.ring_point(2.0, az + 60.0)])
                mics = ctx.true_mics(seed)
                sc, ev, evs = readings_of(src, kind, snr, seed, mics)
                truth = sc.directions[:, 0]  # (2, 2)
                for win in windows_1s(ev):
                    c["wins"] += 1
                    for tag, e in evs.items():
                        found = find_sources(
                            e, win, k_max=4, seed=seed, bootstrap=0, **READING_FIND.get(tag, {})
                        )  # fmt: skip
                        hist["two" + tag].append(len(found))
                        c["both" + tag] += _both_within([s.estimate for s in found], truth, 5.0)
                        c["extra"] += max(len(found) - 2, 0) if tag == "" else 0
                    forced = find_sources(ev, win, k_max=2, detector=det_all, bootstrap=0)
                    c["forced"] += _both_within([s.estimate for s in forced], truth, 5.0)
                    carry = find_sources(
                        ev._replace(detector=det_carry), win, k_max=2, bootstrap=0
                    )  # fmt: skip
                    c["forced_carry"] += _both_within([s.estimate for s in carry], truth, 5.0)
                # one source alone: its own scene (seed + 50000), the pair's first source
                s1 = seed + 50_000
                sc1, ev1, evs1 = readings_of(src[:1], kind, snr, s1, mics)
                u1 = sc1.directions[0, 0]
                for win in windows_1s(ev1):
                    c["one_wins"] += 1
                    for tag, e in evs1.items():
                        f1 = find_sources(
                            e, win, k_max=4, seed=s1, bootstrap=0, **READING_FIND.get(tag, {})
                        )  # fmt: skip
                        hist["one" + tag].append(len(f1))
                        c["spurious" + tag] += len(f1) >= 2
                        c["one_first" + tag] += bool(f1) and _angle(f1[0].estimate, u1) <= 5.0
            w, w1 = max(c["wins"], 1), max(c["one_wins"], 1)
            row = {
                "kind": kind,
                "snr_db": snr,
                "windows": c["wins"],
                "extra_sources_per_window": c["extra"] / w,
                "both_within_5deg_forced_k2": c["forced"] / w,
                "both_within_5deg_forced_k2_carrying_frames": c["forced_carry"] / w,
                "one_source_windows": c["one_wins"],
                "stated_window_false_alarm": 0.01,
                "verdict": _verdict(c["both"] / w >= 0.8),
                "verdict_recording": _verdict(c["both_rec"] / w >= 0.8),
            }
            for tag, name in READINGS.items():
                row["both_within_5deg" + name] = c["both" + tag] / w
                row["sources_found_hist" + name] = np.bincount(
                    hist["two" + tag], minlength=5
                ).tolist()
                row["one_source_spurious_second" + name] = c["spurious" + tag] / w1
                row["one_source_found_within_5deg" + name] = c["one_first" + tag] / w1
                row["one_source_hist" + name] = np.bincount(hist["one" + tag], minlength=5).tolist()
                row["verdict" + name] = _verdict(c["both" + tag] / w >= 0.8)
            out.append(row)
            print(
                f"  two {kind:6s} {snr:+5.0f} dB: both within 5 deg {row['both_within_5deg']:.0%}"
                f" (recording {row['both_within_5deg_recording']:.0%}) of {c['wins']} 1 s"
                f" windows (k found {row['sources_found_hist']} / recording"
                f" {row['sources_found_hist_recording']}; forced"
                f" {row['both_within_5deg_forced_k2']:.0%}); one source: spurious second"
                f" {row['one_source_spurious_second']:.0%} (recording"
                f" {row['one_source_spurious_second_recording']:.0%}) of {c['one_wins']}",
                flush=True,
            )  # fmt: skip
    return {
        "rows": out,
        "detector": ctx.detector["far"].to_dict(),
        "interferers_learned": learned,
        "seconds": time.perf_counter() - t_start,
    }


#: the two-source section's readings (count tag -> row key suffix): simulated calibration
#: (the default), a noise-only recording of the site, each without the accumulated-window
#: test (per-frame window tests alone, as find_sources was before it), the simulated
#: calibration on a second noise seed
READINGS = {
    "": "",
    "_rec": "_recording",
    "_pf": "_frames_only",
    "_rec_pf": "_recording_frames_only",
    "_seed2": "_seed2",
    "_diffuse": "_diffuse_only",
    "_rec0": "_recording_no_interferers",
    "_rec_abs": "_recording_no_relative_stop",
    "_rec_nore": "_recording_no_reestimate",
}
#: find_sources options of a reading (the rest: its defaults, relative_stop included):
#: the 'before' recording reading has neither known interferers nor the relative stop
#: rule nor the re-estimation, the ablations keep the interferers and drop the rule / the
#: re-estimation of found sources
READING_FIND = {
    "_rec0": {"relative_stop": None, "reestimate": False},
    "_rec_abs": {"relative_stop": None},
    "_rec_nore": {"reestimate": False},
}
#: their names in the tables
READING_NAMES = {
    "": "simulated",
    "_recording": "recording",
    "_frames_only": "simulated, per-frame tests alone (before)",
    "_recording_frames_only": "recording, per-frame tests alone (before)",
    "_seed2": "simulated, 2nd calibration seed",
    "_diffuse_only": "diagnostic: simulated diffuse noise only (no directional source)",
    "_recording_no_interferers": (
        "recording, no known interferers, no relative stop, no re-estimation (before)"
    ),
    "_recording_no_relative_stop": "recording, known interferers, no relative stop (ablation)",
    "_recording_no_reestimate": "recording, the search's estimates, no re-estimation (ablation)",
}


def _both_within(ests, truth, tol_deg: float) -> bool:
    """Whether the first two estimates match the two truths (either pairing) within tol."""
    if len(ests) < 2:
        return False
    a = _angle(np.array(ests[:2])[:, None], truth[None])  # (2 found, 2 truth)
    return bool(max(a[0, 0], a[1, 1]) <= tol_deg or max(a[0, 1], a[1, 0]) <= tol_deg)


# ----------------------------------------------------------------------------- tracks


def matched_ids(frames, position, truth, gate_deg: float = 20.0, distance=None) -> list[int]:
    """CLEAR-MOT association of the source with a track at each detected frame: the
    previous frame's match is kept while within ``gate_deg`` of the truth, else the
    nearest track within it, else -1. ``frames``: ``(frame index, track ids)`` pairs;
    ``position(track id, frame index)`` a track's unit vector there. ``distance(position,
    truth)``: default the angle in degrees (e.g. the distance in metres near field, with
    ``gate_deg`` then in metres)."""
    distance = _angle if distance is None else distance
    out, prev = [], None
    for i, ids in frames:
        e = [float(distance(position(k, i), truth[i])) for k in ids]
        j = next((q for q, k in enumerate(ids) if k == prev and e[q] <= gate_deg),
                 int(np.argmin(e)) if ids else -1)  # fmt: skip
        if j < 0 or e[j] > gate_deg:
            out.append(-1)
            continue
        prev = ids[j]
        out.append(prev)
    return out


#: fixed-lag readings of section_track (s): each state uses the detections up to this late
TRACK_LAGS_S = (0.1, 0.5)


def arrival_directions(sc, t) -> np.ndarray:
    """``(L, D)`` unit vectors from the microphones' centroid to a moving scene's source at
    the time its sound left it to reach the centroid at ``t`` (s): ``t - r / c`` (``r``:
    the orbit's radius, the source's constant distance to the centroid). The scene's
    ``directions`` are the source at ``t`` itself; the frame's samples were emitted
    ``r / c`` (5.8 ms at 2 m) earlier, when a source at 1 m/s on a 2 m circle was 0.17
    deg behind: a lag that no estimator from the array's data can see past (far field:
    no range), the same for every frame."""
    from vinejax.constants import SPEED_OF_SOUND

    radius = sc.orbit[0]
    p = sc.positions_at(np.asarray(t, np.float64) - radius / SPEED_OF_SOUND)[0]
    v = p - np.mean(sc.mics, axis=0)
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def track_ratios(pos, estimates, idx, truth, arrival) -> dict:
    """Mean errors (deg) of ``pos`` ``(n, D)`` at frames ``idx`` and their ratios to the
    per-frame ``estimates``' on the same frames, against ``truth`` and ``arrival``."""
    if not len(idx):
        return {"error_deg": None, "ratio": None, "arrival_error_deg": None, "arrival_ratio": None}
    pos = np.asarray(pos)
    e, ea = _angle(pos, truth[idx]).mean(), _angle(pos, arrival[idx]).mean()
    f, fa = _angle(estimates[idx], truth[idx]).mean(), _angle(estimates[idx], arrival[idx]).mean()
    return {
        "error_deg": float(e),
        "ratio": float(e / f),
        "arrival_error_deg": float(ea),
        "arrival_ratio": float(ea / fa),
    }


def tracked_frames(ev, field: str, **kw):
    """One ``Tracker(field, dim=2, keep_history=True, **kw)`` over a scene's detected
    frames (their scores passed), at the frames' centres: ``(tracker, frames, filt,
    paths, smooth, t_mid)`` with ``frames`` ``[(frame index, [track ids updated])]``,
    ``filt[(id, i)]`` the filtered position, ``paths`` each track's RTS-smoothed path and
    ``smooth(id, i)`` its position at frame ``i``."""
    from vinejax.rescue import Tracker

    t_mid = ev.times + ev.frame_s / 2
    tracker = Tracker(field, dim=2, keep_history=True, **kw)
    frames, filt = [], {}
    for i in range(ev.times.size):
        det = bool(ev.detected[i] and ev.valid[i])
        z, sc = (ev.estimates[i][None], ev.scores[i : i + 1]) if det else (None, None)
        tracks = tracker.update(float(t_mid[i]), z, None, sc)
        if det:
            frames.append((i, [tr.id for tr in tracks]))
            filt.update({(tr.id, i): tr.position for tr in tracks})
    paths = {k: tracker.smoothed(k) for k in {k for _, ids in frames for k in ids}}

    def smooth(k, i):
        return paths[k].positions[np.searchsorted(paths[k].times, t_mid[i])]

    return tracker, frames, filt, paths, smooth, t_mid


def follow_tracker(ev, truth, arrival=None, lags=(), **kw) -> dict:
    """One ``Tracker("far", **kw)`` over a scene's detected frames (their scores passed):
    switches of the track matched to the source (:func:`matched_ids`) and of the
    RTS-smoothed paths, the filter / smoother error ratios to the per-frame error on the
    same frames; with ``arrival`` also against the arrival direction and, per lag of
    ``lags``, the fixed-lag paths' ratios and switches."""
    tracker, frames, filt, paths, smooth, t_mid = tracked_frames(ev, "far", **kw)

    def n_switches(ids):
        ids = [k for k in ids if k > 0]
        return sum(1 for a, b in zip(ids, ids[1:], strict=False) if a != b)

    ids = matched_ids(frames, lambda k, i: filt[k, i], truth)
    on = [(i, k) for (i, _), k in zip(frames, ids, strict=True) if k > 0]
    idx = np.array([i for i, _ in on], np.int64)
    ref = truth if arrival is None else arrival
    f = track_ratios([filt[k, i] for i, k in on], ev.estimates, idx, truth, ref)
    sm = track_ratios([smooth(k, i) for i, k in on], ev.estimates, idx, truth, ref)
    out = {
        "switches": n_switches(ids),
        "switches_smoothed_paths": n_switches(matched_ids(frames, smooth, truth)),
        "frames_on_source": len(on),
        "filter_ratio": f["ratio"],
        "smoothed_ratio": sm["ratio"],
    }
    if arrival is None:
        return out
    out["filter_arrival_ratio"] = f["arrival_ratio"]
    out["smoothed_arrival_ratio"] = sm["arrival_ratio"]
    for lag in lags:
        lp = {k: tracker.smoothed(k, lag=lag) for k in paths}

        def lagged(k, i, lp=lp):
            return lp[k].positions[np.searchsorted(lp[k].times, t_mid[i])]

        r = track_ratios([lagged(k, i) for i, k in on], ev.estimates, idx, truth, arrival)
        out[f"lag_{lag:g}s"] = {
            "ratio": r["ratio"],
            "arrival_ratio": r["arrival_ratio"],
            "switches_paths": n_switches(matched_ids(frames, lagged, truth)),
        }
    return out


def section_track(ctx: Context) -> dict:
    """A source at 1 m/s on a 2 m circle: track error vs per-frame error, switches.

    Per scene: the live reading (the Kalman filter, what ``vinejax live`` and the filtered
    ``--track`` path give), the offline reading (``Tracker.smoothed``: the RTS smoother
    over each track), track switches (CLEAR-MOT association: the track matched to the
    source at the previous detected frame stays matched while within 20 deg, else the
    nearest within 20 deg; the former reading, the nearest track at every frame, beside
    it), and the error budget: the far-field azimuth bias that the microphone position
    error alone gives (noise-free TDOAs of the scene's real microphones fitted with the
    nominal ones), a bias that follows the azimuth and that no tracker following a walker
    can average away, against the per-frame error.

    Every error twice: against the scene's truth (the source at the frame centre) and
    against the direction the frame's sound arrives from (:func:`arrival_directions`, the
    source ``r / c`` earlier), and for the fixed-lag readings too (``Tracker.smoothed(id,
    lag=)`` for each lag of :data:`TRACK_LAGS_S`: a live display that shows each state
    that late).

    Each scene twice, one row per microphone error of ``--mic-sigmas`` (default 0 and
    1.5 cm): the exact array (microphone error 0, the issue's condition, which names no
    microphone error) and the impaired one (the scene's microphones displaced, the harder
    reading): same source, room, noise and seed.
    """
    from vinejax.rescue import Tracker, scenes
    from vinejax.rescue.track import ADAPTIVE_FAR

    def mic_bias_deg(true_mics, az):
        """Azimuth (deg) the nominal array fits to the true array's noise-free TDOAs,
        minus the true azimuth, at azimuths ``az`` (rad): least squares on a 0.01 deg grid."""
        i, j = np.triu_indices(len(ctx.mics), 1)
        cand = np.radians(np.arange(0.0, 360.0, 0.01))
        nom = np.stack([np.cos(cand), np.sin(cand)], 1) @ (ctx.mics[j] - ctx.mics[i]).T
        real = np.stack([np.cos(az), np.sin(az)], 1) @ (true_mics[j] - true_mics[i]).T
        best = np.array([np.argmin(((nom - r) ** 2).sum(1)) for r in real])
        return np.degrees(np.angle(np.exp(1j * (cand[best] - az))))

    def switches(ids):
        ids = [k for k in ids if k > 0]
        return sum(1 for a, b in zip(ids, ids[1:], strict=False) if a != b), len(set(ids))

    out = []
    t_start = time.perf_counter()
    for kind, sigma in (
        (k, s) for k in ctx.args.track_kinds for s in ctx.args.mic_sigma_list
    ):  # fmt: skip
        seed = 9000 + (kind == "speech")
        t0 = time.perf_counter()
        true_mics = ctx.true_mics(seed, sigma)
        sc = scenes.moving_scene(
            radius=2.0,
            speed=1.0,
            seconds=ctx.args.track_seconds,
            azimuth0_deg=30.0,
            kind=kind,
            snr_db=ctx.args.track_snr,
            seed=seed,
            mics=true_mics,
            step_m=ctx.args.track_step,
            **ctx.scene_kw(),
        )
        render_s = time.perf_counter() - t0
        ev = ctx.evidence(sc.signals, "far")
        truth = sc.directions[0]  # (L, 2) at frame centres
        centre_t = ev.times + ev.frame_s / 2
        arrival = arrival_directions(sc, centre_t)
        filt_pos = []
        tracker = Tracker("far", dim=2, keep_history=True)
        track_err, frame_err, assoc_ids, near_ids, matched = [], [], [], [], []
        prim_err, prim_frame_err, prim_ids, prim_all = [], [], [], []
        alive = []  # (detected frame, ids of the confirmed tracks there)
        n_det, prev = 0, None
        cpu = time.process_time()
        for i in range(ev.times.size):
            det = bool(ev.detected[i] and ev.valid[i])
            z = ev.estimates[i][None] if det else None
            tracks = tracker.update(float(centre_t[i]), z, None, None)
            prim = tracker.primary()  # what the CLI reports: no knowledge of the truth
            if prim is not None:
                prim_all.append(float(_angle(prim.position, truth[i])))
            if not det:
                continue
            n_det += 1
            alive.append((i, [tr.id for tr in tracks]))
            if prim is not None:
                prim_ids.append(prim.id)
                prim_err.append(float(_angle(prim.position, truth[i])))
                prim_frame_err.append(float(_angle(ev.estimates[i], truth[i])))
            errs = np.array([_angle(tr.position, truth[i]) for tr in tracks])
            near = int(np.argmin(errs)) if tracks else -1
            near_ids.append(tracks[near].id if tracks and errs[near] <= 20.0 else -1)
            j = next((k for k, tr in enumerate(tracks) if tr.id == prev and errs[k] <= 20.0), near)
            if j < 0 or errs[j] > 20.0:  # no track on the source (20 deg association gate)
                assoc_ids.append(-1)
                continue
            prev = tracks[j].id
            assoc_ids.append(prev)
            matched.append((i, prev))
            filt_pos.append(tracks[j].position)
            track_err.append(float(errs[j]))
            frame_err.append(float(_angle(ev.estimates[i], truth[i])))
        tracker_cpu_s = time.process_time() - cpu
        paths = {tid: tracker.smoothed(tid) for tid in {tid for _, tid in matched}}
        smooth_err = [
            float(_angle(paths[tid].positions[np.searchsorted(paths[tid].times, centre_t[i])],
                         truth[i]))
            for i, tid in matched
        ]  # fmt: skip
        sw, n_ids = switches(assoc_ids)
        sw_near, _ = switches(near_ids)
        # the same association on every track's smoothed path (the offline output,
        # `vinejax localize --track --smooth`): a filter's brief lag or overshoot past
        # 20 deg, after which the same track takes its source back, is not a handover there
        all_paths = {tid: tracker.smoothed(tid) for tid in {k for _, ids in alive for k in ids}}

        def smoothed_at(k, i, paths=all_paths, t=centre_t):
            return paths[k].positions[np.searchsorted(paths[k].times, t[i])]

        sw_smooth, _ = switches(matched_ids(alive, smoothed_at, truth))
        # the same readings against the direction the sound arrives from, and fixed lags
        m_idx = np.array([i for i, _ in matched], np.int64)

        ids_all = {k for _, ids in alive for k in ids}
        readings = {
            "filter": track_ratios(filt_pos, ev.estimates, m_idx, truth, arrival),
            "smoothed": track_ratios(
                [smoothed_at(tid, i) for i, tid in matched], ev.estimates, m_idx, truth, arrival
            ),
        }
        for lag in TRACK_LAGS_S:
            lp = {tid: tracker.smoothed(tid, lag=lag) for tid in ids_all}

            def lag_at(k, i, paths=lp, t=centre_t):
                return paths[k].positions[np.searchsorted(paths[k].times, t[i])]

            pos = [lag_at(tid, i) for i, tid in matched]
            readings[f"lag_{lag:g}s"] = track_ratios(pos, ev.estimates, m_idx, truth, arrival)
            readings[f"lag_{lag:g}s"]["switches_paths"] = switches(
                matched_ids(alive, lag_at, truth)
            )[0]
        arrival_frame = (
            float(np.mean(_angle(ev.estimates[m_idx], arrival[m_idx]))) if m_idx.size else None
        )
        use = ev.detected & ev.valid
        all_frame = _angle(ev.estimates[use], truth[use])
        bias = np.abs(mic_bias_deg(true_mics, np.arctan2(truth[use, 1], truth[use, 0])))
        te = float(np.mean(track_err)) if track_err else None
        se = float(np.mean(smooth_err)) if smooth_err else None
        fe = float(np.mean(frame_err)) if frame_err else None
        ratio = te / fe if te is not None and fe else None
        s_ratio = se / fe if se is not None and fe else None
        p_te = float(np.mean(prim_err)) if prim_err else None
        p_fe = float(np.mean(prim_frame_err)) if prim_frame_err else None
        p_ratio = p_te / p_fe if p_te is not None and p_fe else None
        p_switches = sum(1 for a, b in zip(prim_ids, prim_ids[1:], strict=False) if a != b)
        allowed = max(1, math.floor(ctx.args.track_seconds / 60.0))
        threshold = ctx.detector["far"].threshold
        row = {
            "primary_track_error_deg": p_te,
            "primary_per_frame_error_same_frames_deg": p_fe,
            "primary_ratio": p_ratio,
            "primary_switches": p_switches,
            "primary_frames": len(prim_err),
            "primary_error_all_frames_deg": float(np.mean(prim_all)) if prim_all else None,
            "kind": kind,
            "mic_sigma_m": sigma,
            "snr_db": ctx.args.track_snr,
            "seconds": ctx.args.track_seconds,
            "frames": int(ev.times.size),
            "detected_frames": n_det,
            "frames_with_track_on_source": len(track_err),
            "track_error_deg": te,
            "smoothed_track_error_deg": se,
            "per_frame_error_same_frames_deg": fe,
            "per_frame_error_all_detected_deg": float(np.mean(all_frame)),
            "per_frame_outliers_over_10deg": float(np.mean(all_frame > 10.0)),
            "ratio_track_per_frame": ratio,
            "ratio_smoothed_per_frame": s_ratio,
            "track_switches": sw,
            "track_switches_nearest_reading": sw_near,
            "track_switches_smoothed_paths": sw_smooth,
            "distinct_track_ids_on_source": n_ids,
            "mic_error_bias_deg": float(np.mean(bias)),
            "mic_error_bias_over_per_frame": float(np.mean(bias) / np.mean(all_frame)),
            "tracker_cpu_ms_per_frame": 1e3 * tracker_cpu_s / max(ev.times.size, 1),
            "render_s": render_s,
            "verdict_error": _verdict(ratio is not None and ratio <= 0.7),
            "verdict_error_smoothed": _verdict(s_ratio is not None and s_ratio <= 0.7),
            "verdict_switches": _verdict(sw <= allowed),
            "verdict_switches_smoothed": _verdict(sw_smooth <= allowed),
            "readings": readings,
            "arrival_per_frame_error_same_frames_deg": arrival_frame,
            # the same scene with Tracker(score_noise=the detector's threshold): frames
            # detected with a weak map peak (by the level rise) weigh less
            "score_noise": follow_tracker(ev, truth, arrival, TRACK_LAGS_S, score_noise=threshold)
            | {"reference": float(threshold)},
            # and with rescue.track.ADAPTIVE_FAR beside it: clean frames (score at or above
            # the threshold) 0.5 deg, the gate's floor 8 deg, process noise 1e-4 switching
            # to 1 while the innovations are too large (a named option, off by default)
            "adaptive": follow_tracker(
                ev, truth, arrival, TRACK_LAGS_S, **ADAPTIVE_FAR, score_noise=threshold
            ),
        }
        out.append(row)
        print(
            f"  track {kind:6s} mic error {sigma:g} m: filter {te} deg, smoothed {se} deg"
            f" vs per-frame {fe} deg"
            f" (x{ratio}, x{s_ratio}), {sw} switches ({sw_near} nearest reading,"
            f" {sw_smooth} on the smoothed paths),"
            f" {len(track_err)}/{n_det} frames on a track; mic-error bias"
            f" {row['mic_error_bias_deg']:.2f} deg; primary track {p_te} deg vs {p_fe} deg"
            f" (x{p_ratio}), {p_switches} switches; against the arrival direction: "
            + ", ".join(
                f"{k} x{v['arrival_ratio']:.3f}"
                for k, v in readings.items()
                if v["arrival_ratio"] is not None
            ),
            flush=True,
        )
    return {"rows": out, "seconds": time.perf_counter() - t_start}


# ----------------------------------------------------------------------------- cost


def _write_recording(folder: Path, ctx: Context, seconds: float) -> tuple[Path, Path]:
    from scipy.io import wavfile

    from vinejax.rescue import scenes

    sc = scenes.static_scene(
        scenes.ring_point(1.0, 120.0),
        kinds="speech",
        seconds=seconds,
        snr_db=0.0,
        seed=4242,
        mics=ctx.true_mics(4242),
        **ctx.scene_kw(),
    )
    x = sc.signals / (1.1 * np.max(np.abs(sc.signals)))
    wav = folder / "rescue60.wav"
    wavfile.write(wav, int(FS), np.round(x.T * 32767).astype(np.int16))
    mics = folder / "mics.json"
    mics.write_text(json.dumps(ctx.mics.tolist()))
    return wav, mics


def _run_cli(argv: list[str], env: dict[str, str]) -> tuple[float, int, str]:
    t = time.perf_counter()
    p = subprocess.run(
        [sys.executable, "-m", "vinejax", "localize", *argv],
        capture_output=True,
        text=True,
        cwd=ROOT,  # python -m vinejax: this checkout's package
        env={**os.environ, **env},
    )
    return time.perf_counter() - t, p.returncode, (p.stderr or "")[-400:]


#: environments of the cost runs: as shipped (compiled-localizer cache on disk, detector
#: calibrations cached), and without the compiled-localizer cache (every run compiles)
COST_ENVS = {"default": {}, "no_compile_cache": {"VINEJAX_COMPILATION_CACHE": "0"}}
#: variants run in each environment (the breakdown by option only without the cache)
COST_VARIANTS = {
    "default": ("plain", "integrate", "all"),
    "no_compile_cache": (
        "plain", "detect", "track", "listen", "integrate", "integrate_sources", "all"
    ),
}  # fmt: skip


def section_cost(ctx: Context) -> dict:
    """:func:`cost_pass` in each of :data:`COST_ENVS`."""
    return {name: cost_pass(ctx, env, COST_VARIANTS[name]) for name, env in COST_ENVS.items()}


def cost_pass(ctx: Context, env: dict[str, str], names) -> dict:
    """`vinejax localize` on a 60 s file: all issue-15 options vs none (whole command)."""
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        wav, mics = _write_recording(folder, ctx, ctx.args.cost_seconds)
        base = [str(wav), "--mics", str(mics), "--json"]
        variants = {
            "plain": base,
            "detect": [*base, "--false-alarm", "0.01"],
            "track": [*base, "--track"],
            "listen": [*base, "--listen", str(folder / "listen1.wav")],
            "integrate": [*base, "--integrate", "2"],
            "integrate_sources": [*base, "--integrate", "2", "--sources", "2"],
            "all": [
                *base,
                "--integrate",
                "2",
                "--sources",
                "2",
                "--track",
                "--listen",
                str(folder / "listen.wav"),
            ],
        }
        variants = {k: v for k, v in variants.items() if k in names}
        times: dict[str, list[float]] = {k: [] for k in variants}
        errors: dict[str, list[str]] = {}
        for _ in range(ctx.args.cost_repeat):  # alternating, so load drifts hit all alike
            for name, argv in variants.items():
                dt, rc, err = _run_cli(argv, env)
                if rc != 0:  # a failed run is no timing
                    errors.setdefault(name, []).append(f"exit {rc} after {dt:.1f} s: {err}")
                    continue
                times[name].append(dt)
    best = {k: (min(v) if v else math.nan) for k, v in times.items()}
    ratio = best["all"] / best["plain"]
    row = {
        "env": env,
        "seconds_of_audio": ctx.args.cost_seconds,
        "runs": times,
        "best_s": best,
        "ratio_all_plain": ratio,
        "ratio_integrate_plain": best["integrate"] / best["plain"],
        "ratios": {k: v / best["plain"] for k, v in best.items()},
        "errors": errors,
        "first_run_s": {k: (v[0] if v else None) for k, v in times.items()},
        "verdict": _verdict(bool(ratio <= 1.3) and not errors),
        "commands": {k: "vinejax localize " + " ".join(v) for k, v in variants.items()},
    }
    print(
        f"  cost {env}: plain {best['plain']:.2f} s, --integrate {best['integrate']:.2f} s, all"
        f" {best['all']:.2f} s (x{ratio:.2f}) {errors or ''}",
        flush=True,
    )
    row["seconds"] = time.perf_counter() - t_start
    return row


# ----------------------------------------------------------------------------- report


def ctx_repeat(c: dict) -> int:
    return max(len(v) for v in c["runs"].values())


def table_head(lead, lags, after, last) -> list[str]:
    """A markdown table's header and rule: the columns ``lead``, ``lags`` (one per fixed
    lag), ``after``, then one column of the names ``last`` joined by " / "."""
    cols = [*lead, *lags, *after, " / ".join(last)]
    return ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]


def mic_label(sigma_m) -> str:
    """A table's microphone column: ``exact``, ``N cm error`` or ``-`` (not recorded)."""
    if sigma_m is None:
        return "-"
    return "exact" if sigma_m == 0 else f"{100 * sigma_m:g} cm error"


def reading_cells(g: dict, lags, fmt: str = "{:.3f}", unit: str = "") -> str:
    """Markdown cells of one tracker reading ``g``: the ratio against the arrival
    direction (in brackets against the scene's truth) of the filter, each fixed lag in
    ``lags`` and the smoother, then the switches (filter / each lag's paths / smoothed
    paths)."""

    def pair(a, b) -> str:
        return f"{fmt.format(a)}{unit} ({fmt.format(b)}{unit})"

    cells = [pair(g["filter_arrival_ratio"], g["filter_ratio"])]
    cells += [pair(g[k]["arrival_ratio"], g[k]["ratio"]) for k in lags]
    cells.append(pair(g["smoothed_arrival_ratio"], g["smoothed_ratio"]))
    switches = [g["switches"], *(g[k]["switches_paths"] for k in lags)]
    return (
        " | ".join(cells) + " | " + " / ".join(map(str, [*switches, g["switches_smoothed_paths"]]))
    )


def _fmt(v, unit: str = " deg") -> str:
    return "-" if v is None else f"{v:.2f}{unit}"


def _markdown(res: dict) -> str:
    a = res["args"]
    lines = [
        f"# bench_rescue{' --quick' if a['quick'] else ''} ({res['machine']['date_utc']})",
        "",
        f"Command: `{res['command']}`. Machine: {res['machine']['platform']},"
        f" {res['machine']['cpu_count']} cores, load {res['machine']['loadavg_start'][0]:.1f}"
        f" -> {res['machine']['loadavg_end'][0]:.1f}. RT60 0.3 s, 8 x 7 x 3 m room, paper"
        " circle; self-noise 16 dB below the noise, directional noise 0.3 of it; microphone"
        f" position error {a['mic_sigma']} m except where a table says otherwise. Code:"
        f" HEAD {res['machine']['git_head']}"
        + (
            ", uncommitted changes in "
            + ", ".join(x.split()[-1] for x in res["machine"]["git_dirty"])
            if res["machine"]["git_dirty"]
            else ""
        )
        + ".",
        "",
    ]
    for ev in (res.get("evidence") or {}).values():
        lines += [
            "## Evidence over time (static source 0.5-1.5 m, one 2 s window per scene),"
            f" microphone error {ev['mic_sigma']:g} m",
            "",
            "Requirement: accumulated <= per-frame mean (ratio <= 1) and <= plain map sum.",
            "",
            "| source | SNR | windows | frames used | per-frame (m) | plain sum (m) |"
            " accumulated (m) | acc/per-frame | acc/plain | plain/per-frame | verdict |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in ev["rows"]:
            if r["per_frame_mean_m"] is None:
                lines.append(f"| {r['kind']} | {r['snr_db']:g} dB | {r['windows']} | 0 | - |")
                continue
            ok = r["ratio_accumulated_per_frame"] <= 1 and r["ratio_accumulated_plain_sum"] <= 1
            lines.append(
                f"| {r['kind']} | {r['snr_db']:g} dB | {r['windows_with_frames']}/{r['windows']}"
                f" | {r['frames_used_mean']:.1f} | {r['per_frame_mean_m']:.3f} |"
                f" {r['plain_sum_mean_m']:.3f} | {r['accumulated_mean_m']:.3f} |"
                f" {r['ratio_accumulated_per_frame']:.2f} |"
                f" {r['ratio_accumulated_plain_sum']:.2f} |"
                f" {r['ratio_plain_sum_per_frame']:.2f} | {_verdict(ok)} |"
            )
        cov = ev["coverage_90_all"]
        d = ev["detection"]
        lines += [
            "",
            f"Region coverage (nominal 90 %, requirement 85-95 %): **{cov:.1%}** of"
            f" {ev['coverage_windows']} windows: {_verdict(0.85 <= cov <= 0.95)}. Per"
            " condition: "
            + ", ".join(
                f"{r['kind']} {r['snr_db']:g} dB {r['coverage_90']:.0%}"
                for r in ev["rows"]
                if r["coverage_90"] is not None
            )
            + ".",
            "",
            f"Detection (0 dB speech, frames with source energy above the clip's median,"
            f" threshold for 1 % false alarms on simulated noise; requirement >= 90 %):"
            f" **{d['rate']:.1%}** of {d['active']} frames: {_verdict(d['rate'] >= 0.9)}."
            f" The same threshold on the scenes' own noise (room, no source) flags"
            f" {d['false_alarm_on_scene_noise']:.1%} of {d['noise_frames']} frames.",
            "",
        ]
        if d.get("readings"):
            lines += [
                "Detection by calibration (threshold for 1 % false alarms per frame; false"
                " alarms measured on each scene's own noise, never the calibration noise;"
                f" recordings: {NOISE_RECORDING_S:g} s of noise only, the same site in"
                " another noise realisation, or another site):",
                "",
                "| calibrated on | detected (of active frames) | false alarms on scene noise |"
                " verdict (>= 90 %, false alarms <= 1 % + binomial 2 sd) |",
                "|---|---|---|---|",
            ]
            for name, rd in d["readings"].items():
                tol = 0.01 + 2 * math.sqrt(0.01 * 0.99 / max(rd["noise_frames"], 1))
                ok = rd["rate"] >= 0.9 and rd["false_alarm_on_scene_noise"] <= tol
                lines.append(
                    f"| {name} | {rd['rate']:.1%} of {rd['active']} |"
                    f" {rd['false_alarm_on_scene_noise']:.2%} of {rd['noise_frames']} |"
                    f" {_verdict(ok)} |"
                )
            lines.append("")
    two = res.get("two")
    if two:
        lines += [
            "## Two sources 60 deg apart at 2 m (far field, 1 s windows, find_sources k_max=4)",
            "",
            "Requirement: both within 5 deg in >= 80 % of windows; one source alone (its own"
            " scene) gives a spurious second source in at most the stated 1 % of windows"
            " (window_false_alarm). Detector: simulated calibration (default) or a"
            f" {NOISE_RECORDING_S:g} s noise-only recording of the same site (another"
            " noise realisation); its further-source thresholds are calibrated on the same"
            " noise with the GCC suppressed around random directions. A window's source is"
            " reported when the per-frame window tests pass (binomial, at 1 % - 0.5 %) or the"
            " accumulated-window test does (the peak of the window's mean map against the"
            " 99.5 % quantile of random noise windows as long, as many random directions"
            " suppressed; detect.accumulated_score); 'before': the per-frame tests alone at"
            " 1 %. 'recording': the site's KNOWN INTERFERERS learned from its recording"
            " (calibrate_detector's default interferers for a recording,"
            " detect.learn_interferers): suppressed in every window before the search and in"
            " the noise of the further-source and accumulated thresholds; 'no known"
            " interferers': the same recording with interferers=0. find_sources' relative"
            " stop rule (a further source's accumulated score >= relative_stop = 0.35 of the"
            " first's, calibrated on held-out scenes: bench_two_heldout.py) applies to every"
            " reading with an accumulated test except the two named 'no relative stop'."
            " Once two or more sources are found, each is estimated again with the others"
            " suppressed, from the pairs that resolve it from them (find_sources'"
            " reestimate, the default; the stop decisions are the search's): every reading"
            " but the two named 'no re-estimation' / 'before'."
            + (
                " With known interferers the accumulated test scores each direction by the"
                " pairs their suppression leaves it (calibrate_detector's"
                f" accumulated_min_pairs = {two['detector']['accumulated_min_pairs']:g}:"
                " detect.accumulated_map; the relative stop keeps the plain scores); its"
                " ablation is bench_two_speech.py --recalibrate (results/rescue/two_s6.md)."
                if two.get("detector", {}).get("accumulated_min_pairs") is not None
                else ""
            ),
            "",
            "| sources | SNR | windows | calibration | both within 5 deg | sources found"
            " 0/1/2/3/4 | verdict | one source: found within 5 deg | one source: spurious"
            " second | one source: found 0/1/2/3/4 |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in two["rows"]:
            for tag, name in READING_NAMES.items():
                lines.append(
                    f"| {r['kind']} x2 | {r['snr_db']:g} dB | {r['windows']} | {name} |"
                    f" {r['both_within_5deg' + tag]:.0%} |"
                    f" {'/'.join(map(str, r['sources_found_hist' + tag]))} |"
                    f" {r['verdict' + tag]} | {r['one_source_found_within_5deg' + tag]:.0%} |"
                    f" {r['one_source_spurious_second' + tag]:.1%} of {r['one_source_windows']} |"
                    f" {'/'.join(map(str, r['one_source_hist' + tag]))} |"
                )
        lines += [
            "",
            "Two peaks forced (no detection; diagnostic of the localization alone),"
            " accumulated over every valid frame / over the frames that carry each source"
            " (find_sources' default accumulate='detected'): "
            + ", ".join(
                f"{r['kind']} x2 {r['snr_db']:g} dB {r['both_within_5deg_forced_k2']:.0%}"
                f" / {r.get('both_within_5deg_forced_k2_carrying_frames', math.nan):.0%}"
                for r in two["rows"]
            )
            + ".",
            "",
        ]
        lr = two.get("interferers_learned") or []
        if lr:
            n_int = np.bincount([len(r["bearing_error_deg"]) for r in lr], minlength=3).tolist()
            errs = [e for r in lr for e in r["bearing_error_deg"]]
            lines += [
                f"Known interferers learned from the {len(lr)} site recordings (one machine"
                f" each): 0/1/2 learned in {'/'.join(map(str, n_int))}; bearing error to the"
                f" nearest machine median {np.median(errs) if errs else math.nan:.1f} deg,"
                f" max {max(errs, default=math.nan):.1f} deg.",
                "",
            ]
    tr = res.get("track")
    if tr:
        lines += [
            "## Track of a source at 1 m/s on a 2 m circle (far field, Tracker defaults)",
            "",
            "Requirement: track error <= 0.7x per-frame error; <= 1 track switch in 60 s.",
            "",
            "Rows: each scene twice, the same source, room, noise and seed: microphones"
            " **exact** (microphone error 0: the issue's condition, which names no microphone"
            " error) and **N cm error** (the localizer assumes the nominal circle while the"
            " scene's microphones are displaced by N(0, N cm) per coordinate: the project's"
            " impairment, the harder reading). Each row has its own verdicts.",
            "",
            "Readings: the filter (live: `vinejax live`, the filtered `--track` path) and the"
            " RTS smoother over each whole track (offline, `Tracker.smoothed`), both on the"
            " track matched to the source (CLEAR-MOT: the previous frame's match is kept while"
            " within 20 deg, else the nearest track within 20 deg; switches = changes of its"
            " id; in brackets the former reading, the nearest track at every frame), and the"
            " tracker's `primary()` track (what `vinejax localize --track` reports, no truth"
            " used). Error budget: the azimuth bias that the microphone position error alone"
            " gives (noise-free TDOAs of the scene's microphones fitted with the nominal"
            " array), mean over the same frames: it follows the azimuth, so a tracker that"
            " follows a walker cannot average it away. Switches of the smoothed paths: the"
            " same association on every track's RTS-smoothed path (what `vinejax localize"
            " --track --smooth` reports, offline), where a filter's brief lag or overshoot past"
            " 20 deg after which the same track takes its source back is no handover.",
            "",
            "| source | microphones | SNR | seconds | frames on a track / detected |"
            " per-frame error (same frames) | filter error (ratio) | smoothed error (ratio) |"
            " switches | switches, smoothed paths | mic-error bias (/ per-frame) |"
            " verdicts filter / smoothed / switches / smoothed-path switches |"
            " primary: error / per-frame / ratio / switches |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in tr["rows"]:
            ms = r.get("mic_sigma_m")
            mic = "-" if ms is None else ("exact" if ms == 0 else f"{100 * ms:g} cm error")
            fe = r["per_frame_error_same_frames_deg"]
            ratio, s_ratio = r["ratio_track_per_frame"], r.get("ratio_smoothed_per_frame")
            lines.append(
                f"| {r['kind']} | {mic} | {r['snr_db']:g} dB | {r['seconds']:g} |"
                f" {r['frames_with_track_on_source']}/{r['detected_frames']} |"
                f" {_fmt(fe)} | {_fmt(r['track_error_deg'])} ({_fmt(ratio, '')}) |"
                f" {_fmt(r.get('smoothed_track_error_deg'))} ({_fmt(s_ratio, '')}) |"
                f" {r['track_switches']} ({r.get('track_switches_nearest_reading', '-')}) |"
                f" {r.get('track_switches_smoothed_paths', '-')} |"
                f" {_fmt(r.get('mic_error_bias_deg'))}"
                f" ({_fmt(r.get('mic_error_bias_over_per_frame'), '')}) |"
                f" {r['verdict_error']} / {r.get('verdict_error_smoothed', '-')} /"
                f" {r['verdict_switches']} / {r.get('verdict_switches_smoothed', '-')} |"
                f" {_fmt(r['primary_track_error_deg'])} / "
                f"{_fmt(r['primary_per_frame_error_same_frames_deg'])} /"
                f" {_fmt(r['primary_ratio'], '')} / {r['primary_switches']} |"
            )
        lines.append("")
        rows_r = [r for r in tr["rows"] if r.get("readings")]
        lag_keys = [k for k in (rows_r[0]["readings"] if rows_r else {}) if k.startswith("lag_")]
        if rows_r:
            lines += [
                "Against the direction the sound arrives from: each frame's samples left the"
                " source r / c = 5.8 ms before they reach the array (the scene's truth is the"
                " source at the frame centre itself, 0.17 deg ahead at 1 m/s on the 2 m"
                " circle: a lag no estimator from the array's data can see past, in both the"
                " per-frame and the track errors). Same frames, same association. Fixed lag"
                " L: `Tracker.smoothed(id, lag=L)`, each state smoothed with the detections up"
                " to L s after it (a live display L s late; `Tracker.lagged`). In brackets the"
                " ratio against the scene's truth (the table above).",
                "",
                *table_head(
                    ["source", "microphones", "per-frame error", "filter (ratio)"],
                    [f"fixed lag {k[4:]} (ratio)" for k in lag_keys],
                    ["smoothed (ratio)", "switches, fixed-lag paths"],
                    ["verdicts filter", *(k[4:] for k in lag_keys), "smoothed"],
                ),
            ]
            for r in rows_r:
                mic = mic_label(r.get("mic_sigma_m"))
                rd = r["readings"]
                keys = ["filter", *lag_keys, "smoothed"]
                cells = [
                    f"{_fmt(rd[k]['arrival_error_deg'])} ({rd[k]['arrival_ratio']:.3f};"
                    f" {rd[k]['ratio']:.3f})"
                    if rd[k]["ratio"] is not None
                    else "-"
                    for k in keys
                ]
                verdicts = [
                    _verdict(rd[k]["arrival_ratio"] is not None and rd[k]["arrival_ratio"] <= 0.7)
                    for k in keys
                ]
                lines.append(
                    f"| {r['kind']} | {mic} | {_fmt(r['arrival_per_frame_error_same_frames_deg'])}"
                    f" | {' | '.join(cells)} |"
                    f" {' / '.join(str(rd[k]['switches_paths']) for k in lag_keys)} |"
                    f" {' / '.join(verdicts)} |"
                )
            lines.append("")

        def variant_table(key: str, intro) -> None:
            """The readings of one tracker variant's rows (``row[key]``), after ``intro``."""
            rows_v = [r for r in tr["rows"] if r.get(key)]
            if not rows_v:
                return
            lk = [k for k in rows_v[0][key] if k.startswith("lag_")]
            lines.extend([intro(rows_v[0][key]), ""])
            lines.extend(
                table_head(
                    ["source", "microphones", "filter"],
                    [f"fixed lag {k[4:]}" for k in lk],
                    ["smoothed"],
                    ["switches: filter", *(k[4:] for k in lk), "smoothed"],
                )
            )
            for r in rows_v:
                cells = reading_cells(r[key], lk)
                lines.append(f"| {r['kind']} | {mic_label(r.get('mic_sigma_m'))} | {cells} |")
            lines.append("")

        variant_table(
            "score_noise",
            lambda v: (
                f"With `Tracker(score_noise={v['reference']:.3f})` (the far-field detector's"
                " threshold): a detection whose map peak score s is below it has the measurement sd"
                " 8 deg x threshold / s. Ratios against the arrival direction (in brackets against"
                " the scene's truth); switches of the matched track (filter), of the fixed-lag and"
                " of the smoothed paths."
            ),
        )
        variant_table(
            "adaptive",
            lambda v: (
                "With `Tracker(score_noise=threshold, **rescue.track.ADAPTIVE_FAR)` (a named"
                " option, off by default): a detection scoring at or above the threshold has the sd"
                " 0.5 deg (below it 8 deg x threshold / s), the association gate keeps 8 deg as its"
                " floor, the process noise is 1e-4 rad^2/s^3 and 1 while the track's fading"
                " normalized innovation squared is above 2. Same readings."
            ),
        )
    for c in (res.get("cost") or {}).values():
        b = c["best_s"]
        lines += [
            f"## Cost: `vinejax localize` on a {c['seconds_of_audio']:g} s recording,"
            f" environment {c['env'] or 'as shipped'}",
            "",
            f"Whole command, best of {ctx_repeat(c)} alternating runs (the first of each fills"
            " the compiled-localizer and detector caches): plain"
            f" {b['plain']:.2f} s,"
            f" --integrate 2: {b['integrate']:.2f} s, all options: {b['all']:.2f} s ="
            f" **{c['ratio_all_plain']:.2f}x** (requirement <= 1.3x): {c['verdict']}. Each"
            " option alone, relative to plain: "
            + ", ".join(f"{k} {v:.2f}x" for k, v in c["ratios"].items() if k != "plain")
            + ".",
            "",
            f"All options: `{c['commands']['all']}`."
            + (
                " Failed runs (not timed): "
                + "; ".join(f"{k}: {len(v)}x, {v[0][-160:]!r}" for k, v in c["errors"].items())
                if c["errors"]
                else ""
            ),
            "",
        ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="few scenes per condition")
    ap.add_argument("--sections", default=",".join(SECTIONS), help="comma list of sections")
    ap.add_argument(
        "--mic-sigmas",
        default="0,0.015",
        help="microphone position errors (m), comma list: the evidence and track sections"
        " run each, the two-sources section the last (default 0,0.015: the issue's exact"
        " array, the project's impairment)",
    )
    ap.add_argument("--scenes", type=int, default=None, help="evidence scenes per condition")
    ap.add_argument("--track-seconds", type=float, default=None, help="moving scene length")
    ap.add_argument("--out", type=Path, default=RESULTS, help="results folder")
    ap.add_argument("--tag", default=None, help="file name stem (default rescue[_quick])")
    args = ap.parse_args(argv)
    sections = [s for s in args.sections.split(",") if s]
    bad = sorted(set(sections) - set(SECTIONS))
    if bad:
        ap.error(f"unknown sections {bad}; choose from {SECTIONS}")
    q = args.quick
    args.mic_sigma_list = [float(v) for v in args.mic_sigmas.split(",") if v]
    args.mic_sigma = args.mic_sigma_list[-1]
    args.scenes = args.scenes or (6 if q else 30)
    args.calibration_s = 30.0 if q else 90.0
    args.two_scenes = 3 if q else 10
    args.two_seconds = 4.0 if q else 6.0
    args.two_snrs = (13.0,) if q else (13.0, 0.0)
    args.track_seconds = args.track_seconds or (12.0 if q else 60.0)
    args.track_step = 2.0 * math.radians(2.0) if q else None  # quick: 2 degree anchors
    args.track_snr = 13.0
    args.track_kinds = ("speech",) if q else ("speech", "white")
    args.cost_seconds = 60.0
    args.cost_repeat = 2 if q else 3
    res: dict = {
        "command": "python benchmarks/bench_rescue.py " + " ".join(argv or sys.argv[1:]),
        "machine": _machine(),
        "args": {
            k: (list(v) if isinstance(v, tuple) else (str(v) if isinstance(v, Path) else v))
            for k, v in vars(args).items()
        },
    }
    t = time.perf_counter()
    ctx = Context(args)
    res["calibration_s"] = ctx.calibration_s
    res["detectors"] = {f: d.to_dict() for f, d in ctx.detector.items()}
    print(f"engines + detectors: {time.perf_counter() - t:.1f} s", flush=True)
    fns = {
        "evidence": section_evidence,
        "two": section_two,
        "track": section_track,
        "cost": section_cost,
    }
    for s in sections:
        print(f"[{s}]", flush=True)
        res[s] = fns[s](ctx)
    res["machine"]["loadavg_end"] = list(os.getloadavg())
    res["total_s"] = time.perf_counter() - t
    args.out.mkdir(parents=True, exist_ok=True)
    stem = args.tag or ("rescue_quick" if q else "rescue")
    (args.out / f"{stem}.json").write_text(json.dumps(res, indent=1, default=json_default))
    (args.out / f"{stem}.md").write_text(_markdown(res))
    print(_markdown(res))
    return 0


def run_line(res: dict) -> str:
    """A report's run sentence: command, cores, load before -> after, HEAD, minutes."""
    m = res["machine"]
    return (
        f"Command: `{res['command']}`. {m['cpu_count']} cores, load"
        f" {m['loadavg_start'][0]:.1f} -> {m['loadavg_end'][0]:.1f}, HEAD {m['git_head']},"
        f" {res['total_s'] / 60:.1f} min."
    )


def run_machine(load0) -> dict:
    """A report's ``machine`` record: :func:`_machine` with the 1-min load averages at the
    run's start (``load0``, ``os.getloadavg()`` then) and now (what :func:`run_line` reads)."""
    return _machine() | {"loadavg_start": list(load0), "loadavg_end": list(os.getloadavg())}


def write_json(stem: str, res: dict) -> None:
    """``benchmarks/results/rescue/stem.json`` (``res``; numpy values as plain numbers)."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / f"{stem}.json").write_text(json.dumps(res, indent=1, default=json_default))


def write_results(folder, stem: str, res: dict, markdown) -> None:
    """``folder/stem.json`` (``res``) and ``folder/stem.md`` (``markdown(res)``)."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"{stem}.json").write_text(json.dumps(res, indent=1, default=json_default))
    (folder / f"{stem}.md").write_text(markdown(res))


def json_default(o):
    """``json.dumps``'s ``default`` for numpy scalars and arrays (anything else as str)."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


if __name__ == "__main__":
    sys.exit(main())
