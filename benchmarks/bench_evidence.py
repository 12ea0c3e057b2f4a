"""Rescue evidence pass (issue 15): cost against localize, detector statistic, regions, accuracy.

Setup: the paper's 5-microphone circle (``geometry.preset("circle")``), 44.1 kHz,
2048-sample frames, the default near-field grid (3 m x 3 m at 5 cm, 3600 points) or a
1 degree azimuth grid, band ``"auto"``.

Sections (all in one process, ratios against a baseline run in the same process):

* ``cost``: a simulated 60 s recording (white source at 13 dB, diffuse noise).
  ``vinejax.localize`` (pipeline: make_localizer + batched loop, compile included) vs
  ``vinejax.rescue.frame_evidence`` (the evidence pass: the same per-frame estimates
  plus score, GCCs) + ``integrate(window_s=2)``; steady-state frames/s of the
  localizer's jitted call vs the evidence engine's on the same 64-frame batches; and
  the one-time detector calibration (90 s of simulated noise).
  Both wall clock and process CPU time (the machine is shared: CPU time is the
  robust figure).
* ``detector``: per-frame detection rate at the 1 % false-alarm threshold of each
  statistic (``peak``, ``contrast``, and ``peak+rise``: the default detector, the score
  or the level's rise above its floor) for a continuous white source at -5 and 0 dB
  (diffuse + directional + sensor noise; free field: benchmarks/bench_rescue.py has the
  room and speech), near field and far field, and the false-alarm rate on fresh noise.
  ``cost`` also times the level-rise term's share of the evidence pass.
* ``regions``: coverage of the nominal 90 % region over windows of 16 frames, each
  a new static scene (source at 0.5-1.5 m / any azimuth) heard by its own perturbed
  array (1.5 cm per coordinate; the localizer assumes the nominal one), diffuse +
  directional + sensor noise, at -5, 0 and 13 dB; near and far field. Seeds differ
  from the unit tests'.
* ``accuracy``: the same scenes without microphone error, 2 s windows (43 frames):
  mean error of the accumulated estimate / per-frame mean error / plain sum's grid
  argmax, at -5, 0 and 13 dB (free field: benchmarks/bench_rescue.py has the room).

Usage::

    python benchmarks/bench_evidence.py            # all sections
    python benchmarks/bench_evidence.py --only cost

Writes ``benchmarks/results/rescue/evidence.json`` (and prints it).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import platform
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

FS = 44100.0
N = 2048


def _timed(fn):
    w, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w, time.process_time() - c


def cost(mics, grid) -> dict:
    import jax

    from vinejax import pipeline, simulate, srp
    from vinejax.rescue import detect as D
    from vinejax.rescue import evidence as E
    from vinejax.rescue.engine import make_engine

    n = int(60 * FS)
    sig = np.asarray(
        simulate.simulate_signals(jax.random.PRNGKey(0), mics, np.array([1.0, 0.6]), FS, n)
    )
    frames = pipeline.frame_signal(sig, N, N)
    out: dict = {"frames": int(frames.shape[0])}
    res, w, c = _timed(lambda: pipeline.localize(sig, mics, FS, grid=grid))
    out["localize_s"] = {"wall": w, "cpu": c}
    eng = make_engine(mics, grid, FS)
    det, w, c = _timed(lambda: D.calibrate_detector(mics, FS, grid=grid, engine=eng))
    out["calibrate_detector_90s_s"] = {"wall": w, "cpu": c}
    ev, w, c = _timed(lambda: E.frame_evidence(sig, mics, FS, grid=grid, detector=det))
    out["frame_evidence_s"] = {"wall": w, "cpu": c}
    out["per_frame_estimates_equal_localize"] = bool(
        np.allclose(ev.estimates, res.estimates, atol=1e-6)
    )
    wins, w, c = _timed(lambda: E.integrate(ev, window_s=2.0))
    out["integrate_2s_s"] = {"wall": w, "cpu": c, "windows": len(wins)}
    wins, w, c = _timed(lambda: E.integrate(ev, window_s=2.0))
    out["integrate_2s_warm_s"] = {"wall": w, "cpu": c}
    for key in ("wall", "cpu"):
        base = out["localize_s"][key]
        out[f"ratio_evidence_plus_integrate_over_localize_{key}"] = (
            out["frame_evidence_s"][key] + out["integrate_2s_s"][key]
        ) / base
        # a caller that ran localize AND the evidence pass (instead of reading the
        # per-frame rows from the evidence) would pay this
        out[f"ratio_localize_plus_evidence_over_localize_{key}"] = (
            base + out["frame_evidence_s"][key] + out["integrate_2s_s"][key]
        ) / base
    # steady state, same 64-frame batches
    loc = srp.make_localizer(mics, grid, FS, frame_len=N)
    batch = np.ascontiguousarray(frames[:64], np.float32)
    jax.block_until_ready(loc.jitted(batch))
    eng.run(batch)
    reps = 20

    def loop_loc():
        for _ in range(reps):
            jax.block_until_ready(loc.jitted(batch))

    def loop_ev():
        for _ in range(reps):
            eng.run(batch)

    # the detector's level-rise term in the pass: one mean over the band's spectra
    # (the pass computes the spectra anyway); timed alone on the same batch
    from vinejax.rescue.engine import band_level
    from vinejax.srp.core import spectra

    k0, k1 = int(eng._bins[0]), int(eng._bins[-1]) + 1
    spec = jax.block_until_ready(jax.jit(spectra)(batch))
    lvl = jax.jit(lambda x: band_level(x[..., k0:k1]))
    jax.block_until_ready(lvl(spec))

    def loop_level():
        for _ in range(reps):
            jax.block_until_ready(lvl(spec))

    _, wl, cl = _timed(loop_loc)
    _, we, ce = _timed(loop_ev)
    _, wlv, clv = _timed(loop_level)
    out["level_term_share_of_evidence_pass"] = {"cpu": clv / ce, "wall": wlv / we}
    f = reps * 64
    out["steady_frames_per_s"] = {
        "localizer_wall": f / wl,
        "evidence_wall": f / we,
        "localizer_cpu": f / cl,
        "evidence_cpu": f / ce,
        "evidence_over_localizer_time_cpu": ce / cl,
        "evidence_over_localizer_time_wall": we / wl,
    }
    return out


def _noise_kw():
    from vinejax.rescue.detect import DEFAULT_NOISE_SOURCES

    return {
        "noise": "diffuse",
        "noise_sources": np.asarray(DEFAULT_NOISE_SOURCES, np.float32),
        "noise_source_fraction": 0.3,
    }


def detector(mics) -> dict:
    import jax

    from vinejax import grids, simulate
    from vinejax.rescue import detect as D
    from vinejax.rescue.engine import make_engine

    out: dict = {}
    fresh = D.noise_frames(mics, FS, 1000, N, seed=77)
    for field, grid in (("near", grids.near_grid_2d(3.0, 0.05)), ("far", grids.azimuth_grid(1.0))):
        src = np.array([1.0, 0.5], np.float32) if field == "near" else simulate.direction(0.7)
        for stat, floor in (("peak", None), ("contrast", None), ("peak", D.DEFAULT_FLOOR_S)):
            eng = make_engine(mics, grid, FS, field=field, statistic=stat)
            det = D.calibrate_detector(
                mics, FS, grid=grid, engine=eng, statistic=stat, floor_s=floor, next_sources=0
            )  # fmt: skip
            row = {"threshold": det.threshold, "rise_db": det.rise_db}
            s, lv = D.score_levels(eng, fresh)
            row["false_alarm_fresh"] = float(np.mean(D.detect(s, det, lv)))
            for db in (-5.0, 0.0):
                x = simulate.simulate_frames(
                    jax.random.PRNGKey(3), mics, src, FS, 256, N, snr_db=db, field=field,
                    sensor_noise_db=db + 16.0, **_noise_kw(),
                )  # fmt: skip
                s, lv = D.score_levels(eng, np.asarray(x))  # a continuous source
                row[f"detected_{db:g}dB"] = float(np.mean(D.detect(s, det, lv)))
            # the key names the rule: "peak" (score alone), "peak+rise" (default detector)
            out[f"{field}/{stat}{'+rise' if floor else ''}"] = row
    return out


def _scenes(mics, field, n_windows, n_frames, snrs, sigma, seed):
    import jax
    import jax.numpy as jnp

    from vinejax import simulate

    rng = np.random.default_rng(seed)
    az = rng.uniform(-np.pi, np.pi, n_windows)
    r = rng.uniform(0.5, 1.5, n_windows) if field == "near" else np.ones(n_windows)
    src = np.stack([r * np.cos(az), r * np.sin(az)], -1).astype(np.float32)
    snr = np.resize(np.asarray(snrs, np.float32), n_windows)
    keys = jax.random.split(jax.random.PRNGKey(seed), n_windows)
    kw = _noise_kw()

    def one(key, s, db):
        true = mics + sigma * jax.random.normal(jax.random.fold_in(key, 1), mics.shape)
        x = simulate.simulate_frames(key, true, s, FS, n_frames, N, snr_db=db, field=field, **kw)
        z = jax.random.normal(jax.random.fold_in(key, 2), x.shape)
        return x + 10.0 ** (-(db + 16.0) / 20.0) * z

    sim = jax.jit(jax.vmap(one))
    parts = []
    for i in range(0, n_windows, 16):  # memory: 16 scenes per call
        j = slice(i, i + 16)
        parts.append(np.asarray(sim(keys[j], jnp.asarray(src[j]), jnp.asarray(snr[j]))))
    x = np.concatenate(parts)
    return x.reshape(-1, mics.shape[0], N), src, snr


def _err(field, a, b):
    if field == "near":
        return np.linalg.norm(np.asarray(a) - b, axis=-1)
    aa = np.arctan2(np.asarray(a)[..., 1], np.asarray(a)[..., 0])
    bb = np.arctan2(b[..., 1], b[..., 0])
    return np.degrees(np.abs((aa - bb + np.pi) % (2 * np.pi) - np.pi))


def regions(mics, n_windows: int = 240) -> dict:
    from vinejax import grids
    from vinejax.rescue import evidence as E
    from vinejax.rescue.engine import make_engine

    out: dict = {}
    nf = 16
    for field, grid in (("near", grids.near_grid_2d(3.2, 0.05)), ("far", grids.azimuth_grid(1.0))):
        eng = make_engine(mics, grid, FS, field=field)
        x, src, snr = _scenes(mics, field, n_windows, nf, [-5.0, 0.0, 13.0], 0.015, 1000)
        ev = E.evidence_from_frames(x, mics, FS, grid=grid, engine=eng)
        wins = E.integrate(ev, window_s=nf * N / FS, level=0.9)
        hits = np.array([w.region.contains(s) for w, s in zip(wins, src, strict=True)])
        row = {
            "windows": len(wins),
            "inflation": E.DEFAULT_INFLATION[field],
            "mic_model": E.DEFAULT_MIC_MODEL[field],
            "coverage_all": float(hits.mean()),
        }
        for db in (-5.0, 0.0, 13.0):
            row[f"coverage_{db:g}dB"] = float(hits[snr == db].mean())
        # coverage had the covariance been scaled by k more (how the default was set)
        d2 = []
        for w, s in zip(wins, src, strict=True):
            if field == "near":
                e = s - w.estimate
            else:
                e = np.array([math.atan2(s[1], s[0]) - math.atan2(w.estimate[1], w.estimate[0])])
                e = (e + np.pi) % (2 * np.pi) - np.pi
            d2.append(float(e @ np.linalg.solve(w.region.covariance, e)))
        q = E.chi2_quantile(0.9, 2 if field == "near" else 1)
        row["coverage_if_scaled_by"] = {
            f"{k:g}": float(np.mean(np.asarray(d2) <= k * q)) for k in (0.8, 1.0, 1.25, 1.5, 2.0)
        }
        out[field] = row
    return out


def accuracy(mics, n_windows: int = 45) -> dict:
    from vinejax import grids
    from vinejax.rescue import evidence as E
    from vinejax.rescue.engine import make_engine

    out: dict = {}
    nf = 43  # 2 s
    grid = grids.near_grid_2d(3.2, 0.05)
    eng = make_engine(mics, grid, FS)
    x, src, snr = _scenes(mics, "near", n_windows, nf, [-5.0, 0.0, 13.0], 0.0, 2000)
    ev = E.evidence_from_frames(x, mics, FS, grid=grid, engine=eng)
    wins = E.integrate(ev, window_s=nf * N / FS, bootstrap=0)
    acc = np.array([_err("near", w.estimate, s) for w, s in zip(wins, src, strict=True)])
    pf = np.array(
        [np.mean(_err("near", ev.estimates[w.frames], s)) for w, s in zip(wins, src, strict=True)]
    )
    plain = np.array(
        [
            _err("near", grid[np.argmax(ev.frame_maps(w.frames).sum(0))], s)
            for w, s in zip(wins, src, strict=True)
        ]
    )
    for db in (-5.0, 0.0, 13.0):
        k = snr == db
        out[f"{db:g}dB"] = {
            "windows": int(k.sum()),
            "accumulated_m": float(acc[k].mean()),
            "per_frame_mean_m": float(pf[k].mean()),
            "plain_sum_m": float(plain[k].mean()),
            "ratio_accumulated_over_per_frame": float(acc[k].mean() / pf[k].mean()),
            "ratio_plain_sum_over_per_frame": float(plain[k].mean() / pf[k].mean()),
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--only", choices=("cost", "detector", "regions", "accuracy"))
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/rescue/evidence.json"))
    args = ap.parse_args()
    import jax

    from vinejax import geometry, grids

    mics = np.asarray(geometry.preset("circle").positions(), np.float32)
    result: dict = {
        "command": "python benchmarks/bench_evidence.py"
        + (f" --only {args.only}" if args.only else ""),
        "machine": {
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "load_average_at_start": os.getloadavg(),
            "jax": jax.__version__,
        },
    }
    sections = {
        "cost": lambda: cost(mics, grids.default_grid(mics, "near")),
        "detector": lambda: detector(mics),
        "regions": lambda: regions(mics),
        "accuracy": lambda: accuracy(mics),
    }
    for name, fn in sections.items():
        if args.only and name != args.only:
            continue
        t = time.perf_counter()
        result[name] = fn()
        result[name]["section_wall_s"] = time.perf_counter() - t
        print(name, json.dumps(result[name], indent=1), flush=True)
    result["machine"]["load_average_at_end"] = os.getloadavg()
    path = pathlib.Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.exists() and args.only:
        old = json.loads(path.read_text())
        old.update({k: v for k, v in result.items() if k != "command"})
        old.setdefault("commands", []).append(result["command"])
        result = old
    path.write_text(json.dumps(result, indent=1) + "\n")
    print("wrote", path)


if __name__ == "__main__":
    main()
