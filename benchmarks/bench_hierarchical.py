"""Coarse-to-fine vs exhaustive SRP-PHAT on a 3 m cube at 2 cm (3.375 M candidates).

Setup: 8 microphones on a 3D vine helix (radius 0.3 m, 1.25 turns, 0.9 m tall),
44.1 kHz, 2048-sample frames, fine band "auto" (0-8.6 kHz, the 2 cm grid's
aliasing-free band, the same for both searches). Scenes: one source per frame,
uniform in the cube (+-1.4 m, so some lie within a few cm of a microphone),
diffuse noise at 0 and 13 dB (:func:`vinejax.simulate.simulate_frames`); the
agreement frames use seeds (``--seed`` + SNR) that were not used to tune the
search.

Measured (the script pins itself to ``--core``, default 1, before importing
JAX, like ``taskset -c 1``; the load average is recorded at start and end):

* per-frame latency of :func:`vinejax.srp.hierarchical.make_hierarchical_localizer`,
  single-frame calls of the jitted function: per frame the median (and the
  minimum) of ``--reps`` calls, then the median / p90 over ``--latency-frames``
  frames (the hill climbs make the cost depend on the frame);
* the exhaustive search over all 3.375 M points, one frame, measured twice:
  (a) the generic SRP path (``lagwindow.gcc`` + ``previous_fast.lag_table`` +
  ``previous_fast.lookup`` in a jitted chunked scan, lag tables on the fly: a precomputed
  table would need 3.375 M x 28 x 12 B = 1.1 GB), (b) the same scan with the coarse-to-fine
  search's own per-candidate evaluator (lag-window GCC, one value + slope read
  per pair), the fairest like-for-like baseline; plus (c) the lookup-only cost
  of a precomputed table (``srp.make_localizer``), measured on a 216 000-point
  subset and extrapolated linearly to 3.375 M points (labelled as such);
* agreement with the exhaustive argmax at 0 and 13 dB over ``--frames`` frames
  each: share of frames whose coarse-to-fine grid point is within one fine cell
  (Chebyshev distance <= 1 in lattice indices) of the exhaustive one, and share
  with the identical index. The reference argmax is (b); on the first
  ``--crosscheck`` frames per SNR it is checked against (a) (identical index
  expected). Every disagreement is listed with its cell distance and the
  relative power gap of the two maxima (near-ties on the range ridge show up
  as gaps of a few 1e-3);
* far field: a 20 000-direction sphere grid, coarse-to-fine vs
  ``srp.make_localizer`` latency and agreement (same index or a refine-table
  neighbour) on ``--far-frames`` plane-wave frames at 13 dB.

Usage::

    python benchmarks/bench_hierarchical.py           # ~8 min on one quiet core
    python benchmarks/bench_hierarchical.py --frames 50 --reps 100   # quick look

GPU: run with ``--core -1`` (no pinning) on a machine with ``jax[cuda]``; the
code is unchanged, the device is recorded in the JSON.

Writes ``benchmarks/results/hierarchical.json`` and prints a table.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

FS = 44100.0
N = 2048
EXTENT, RES = 3.0, 0.02


def helix(m: int = 8, radius: float = 0.3, turns: float = 1.25, height: float = 0.9):
    import numpy as np

    t = np.linspace(0.0, 1.0, m)
    a = 2 * np.pi * turns * t
    return np.stack([radius * np.cos(a), radius * np.sin(a), height * (t - 0.5)], 1).astype(
        np.float32
    )


def timeit(fn, x, reps: int):
    import jax
    import numpy as np

    jax.block_until_ready(fn(x))
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(x))
        ts.append(time.perf_counter() - t0)
    ts = np.asarray(ts) * 1e3
    return {
        "median_ms": float(np.median(ts)),
        "p10_ms": float(np.percentile(ts, 10)),
        "p90_ms": float(np.percentile(ts, 90)),
        "min_ms": float(np.min(ts)),
        "reps": reps,
    }


def make_exhaustive(mics, lat, band, *, evaluator: bool, chunk: int = 1 << 15):
    """Jitted exhaustive argmax over every lattice point, ``frames (B, M, N) -> (index, power)``.

    ``evaluator=False``: the generic SRP path (full irfft GCC, ``previous_fast.lag_table`` and
    ``previous_fast.lookup``, two flat gathers per pair); ``True``: the coarse-to-fine search's
    own fine-level evaluator (lag-window GCC, one value + slope read per pair).
    """
    import jax
    import jax.numpy as jnp
    import numpy as np
    import previous_fast

    from vinejax import srp
    from vinejax.srp import hierarchical as H
    from vinejax.srp import lagwindow

    level = H.make_level(mics, srp.SPEED_OF_SOUND, FS, N, band, 1, "fast", 0)
    ev = H.Evaluator(mics, "near", srp.SPEED_OF_SOUND, "fast", N, FS, [level])
    pairs = srp.pair_indices(mics.shape[0])
    pmat = np.zeros((mics.shape[0], len(pairs)), np.float32)
    pmat[pairs[:, 0], np.arange(len(pairs))] = 1.0
    pmat[pairs[:, 1], np.arange(len(pairs))] = -1.0
    bins = srp.band_bins(N, FS, band)
    counts = np.asarray(lat.counts)
    g = lat.size
    nchunks = math.ceil(g / chunk)
    origin = jnp.asarray(lat.origin, jnp.float32)
    strides = [int(np.prod(counts[d + 1 :])) for d in range(3)]

    def one(spec):
        if evaluator:
            gcc = ev.gccs(spec, skip_first=False)[0]
        else:
            gcc = lagwindow.gcc(spec, pairs, bins, N, 1)  # (P, N)

        def body(carry, c):
            best_v, best_i = carry
            idx = c * chunk + jnp.arange(chunk, dtype=jnp.int32)
            ijk = jnp.stack([(idx // strides[d]) % counts[d] for d in range(3)], axis=-1)
            pts = origin + jnp.float32(lat.resolution) * ijk.astype(jnp.float32)
            if evaluator:
                m = ev.evaluate(spec, gcc, pts, 0)
            else:
                tau = jnp.stack(ev.delays(pts), axis=-1)  # (chunk, M)
                tdoa = jnp.dot(tau, pmat, precision="highest")
                m = previous_fast.lookup(gcc, *previous_fast.lag_table(tdoa, FS, 1, N))
            m = jnp.where(idx < g, m, -jnp.inf)
            j = jnp.argmax(m)
            upd = m[j] > best_v
            return (jnp.where(upd, m[j], best_v), jnp.where(upd, idx[j], best_i)), None

        init = (jnp.float32(-jnp.inf), jnp.int32(0))
        (v, i), _ = jax.lax.scan(body, init, jnp.arange(nchunks))
        return i, v

    @jax.jit
    def run(frames):
        spec = srp.spectra(frames.astype(jnp.float32))
        return jax.lax.map(one, spec)

    return run


def frames_at(mics, snr: float, count: int, seed: int, field: str = "near"):
    """``count`` simulated frames, one random source (or direction) each: (sources, frames)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from vinejax import simulate

    r = np.random.default_rng(seed)
    if field == "near":
        src = r.uniform(-1.4, 1.4, (count, 3)).astype(np.float32)
    else:
        src = r.standard_normal((count, 3))
        src = (src / np.linalg.norm(src, axis=1, keepdims=True)).astype(np.float32)
    fr = jnp.concatenate(
        [
            simulate.simulate_frames(
                jax.random.PRNGKey(seed * 10000 + i), mics, s, FS, 1, N, snr_db=snr, field=field
            )
            for i, s in enumerate(src)
        ]
    )
    return src, fr


def latency(loc, frames, reps: int) -> dict:
    """Single-frame latency over several frames: median/p90 over frames of per-frame medians."""
    import numpy as np

    ts = [timeit(loc.jitted, f, reps) for f in frames]
    med = np.asarray([t["median_ms"] for t in ts])
    return {
        "median_ms": float(np.median(med)),
        "mean_ms": float(np.mean(med)),
        "p90_ms": float(np.percentile(med, 90)),
        "max_ms": float(np.max(med)),
        "best_of_reps_median_ms": float(np.median([t["min_ms"] for t in ts])),
        "frames": len(frames),
        "reps_per_frame": reps,
    }


def far_field(mics, args) -> dict:
    """Sphere grid: coarse-to-fine vs exhaustive latency and agreement (13 dB plane waves)."""
    import numpy as np

    from vinejax import grids, peaks, srp
    from vinejax.srp import hierarchical as H

    grid = grids.sphere_grid(20000)
    ex = srp.make_localizer(mics, grid, FS, frame_len=N, field="far")
    hl = H.make_hierarchical_localizer(mics, grid, FS, frame_len=N, field="far")
    src, fr = frames_at(mics, 13.0, args.far_frames, args.seed + 50, field="far")
    e, h = ex(fr), hl(fr)
    nb = np.asarray(peaks.refine_table(grid, directions=True).neighbors)
    ie, ih = np.asarray(e.index), np.asarray(h.index)
    ok = np.asarray([b in nb[a] for a, b in zip(ie, ih, strict=True)])
    ang = np.degrees(np.arccos(np.clip(np.sum(np.asarray(h.estimate) * src, axis=1), -1, 1)))
    reps = max(3, args.reps // args.latency_frames)
    return {
        "grid_points": int(grid.shape[0]),
        "levels": list(hl.levels),
        "candidates_min": hl.candidates,
        "frames": int(len(fr)),
        "agreement_same_or_neighbour": float(np.mean(ok)),
        "same_index": float(np.mean(ie == ih)),
        "median_error_deg": float(np.median(ang)),
        "latency": latency(hl, fr[: args.latency_frames], reps),
        "exhaustive_latency": latency(ex, fr[:5], reps),
    }


VARIANTS = {
    "default": {},
    "range_search=0": {"range_search": 0},
    "keep=2": {"keep": 2},
}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--core", type=int, default=1, help="CPU core to pin to; -1: no pinning")
    ap.add_argument("--frames", type=int, default=200, help="frames per SNR for agreement")
    ap.add_argument("--crosscheck", type=int, default=20, help="frames per SNR checked vs (a)")
    ap.add_argument("--latency-frames", type=int, default=20, help="frames timed per SNR")
    ap.add_argument("--reps", type=int, default=400, help="timed single-frame calls per SNR")
    ap.add_argument("--far-frames", type=int, default=100, help="far-field agreement frames")
    ap.add_argument("--seed", type=int, default=500, help="agreement seeds: seed + SNR")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "hierarchical.json"))
    args = ap.parse_args(argv)
    if args.core >= 0:
        os.sched_setaffinity(0, {args.core})
    t_start = time.time()
    load_start = os.getloadavg()

    import jax
    import jax.numpy as jnp
    import numpy as np

    from vinejax import srp
    from vinejax.srp import hierarchical as H

    mics = helix()
    lat = H.lattice(EXTENT, RES, (0.0, 0.0, 0.0), 3)
    patch = np.array([[0, 0, 0], [RES, 0, 0], [0, RES, 0]], np.float32)
    band = srp.auto_band(patch, mics, "near", FS)
    print(
        f"device: {jax.devices()[0]}  cores: {sorted(os.sched_getaffinity(0))}  "
        f"grid: {lat.counts} = {lat.size} points  band: {band}  load: {load_start[0]:.2f}",
        flush=True,
    )
    locs = {
        k: H.make_hierarchical_localizer(mics, lat, FS, frame_len=N, **kw)
        for k, kw in VARIANTS.items()
    }

    # latency, single-frame calls, several frames per SNR (seeds 1 + SNR)
    lat_frames = {
        snr: frames_at(mics, snr, args.latency_frames, 1 + int(snr))[1] for snr in (0, 13)
    }
    reps = max(3, args.reps // args.latency_frames)
    results = {"variants": {}}
    for name, loc in locs.items():
        per_snr = {f"{snr:.1f}": latency(loc, frs, reps) for snr, frs in lat_frames.items()}
        thr = timeit(loc.jitted, jnp.concatenate([lat_frames[13]] * 2)[:32], 5)
        results["variants"][name] = {
            "options": VARIANTS[name],
            "levels": list(loc.levels),
            "bands_hz": [list(map(float, b)) for b in loc.bands],
            "candidates_min": loc.candidates,
            "latency": per_snr,
            "batch32_per_frame_ms": thr["median_ms"] / 32,
        }
        print(
            f"  {name:16s} latency median 13 dB {per_snr['13.0']['median_ms']:.2f} ms, "
            f"0 dB {per_snr['0.0']['median_ms']:.2f} ms",
            flush=True,
        )

    # exhaustive: (a) generic SRP path, (b) the search's own evaluator, (c) table, extrapolated
    frame = lat_frames[13][0]
    ex_generic = make_exhaustive(mics, lat, band, evaluator=False)
    ex_eval = make_exhaustive(mics, lat, band, evaluator=True)
    t_generic = timeit(ex_generic, frame[None], 3)
    t_eval = timeit(ex_eval, frame[None], 3)
    print(
        f"  exhaustive: generic {t_generic['median_ms']:.0f} ms, "
        f"own evaluator {t_eval['median_ms']:.0f} ms",
        flush=True,
    )
    sub = H.lattice(EXTENT * 60 / 150, RES, (0.0, 0.0, 0.0), 3)  # 60^3 = 216000 points
    loc_sub = srp.make_localizer(mics, sub.points(), FS, frame_len=N, band=band, refine=False)
    sub_t = timeit(loc_sub.jitted, frame, 10)
    extrap = sub_t["median_ms"] * lat.size / sub.size
    print(
        f"  exhaustive (precomputed table) {sub_t['median_ms']:.1f} ms on {sub.size} points "
        f"-> {extrap:.0f} ms extrapolated to {lat.size}",
        flush=True,
    )
    results["exhaustive"] = {
        "generic_chunked_measured": t_generic,
        "own_evaluator_chunked_measured": t_eval,
        "precomputed_subset_points": sub.size,
        "precomputed_subset": sub_t,
        "precomputed_extrapolated_ms": extrap,
    }

    # agreement at 0 and 13 dB
    counts = lat.counts
    agreement = {}
    for snr in (0.0, 13.0):
        src, fr = frames_at(mics, snr, args.frames, args.seed + int(snr))
        t0 = time.perf_counter()
        ref = [ex_eval(fr[s : s + 8]) for s in range(0, len(fr), 8)]
        ie = np.concatenate([np.asarray(r[0]) for r in ref])
        ve = np.concatenate([np.asarray(r[1]) for r in ref])
        t_ex = time.perf_counter() - t0
        cc = min(args.crosscheck, len(fr))
        ig = np.concatenate(
            [np.asarray(ex_generic(fr[s : min(s + 8, cc)])[0]) for s in range(0, cc, 8)]
        )
        ce = np.array(np.unravel_index(ie, counts)).T
        err_ex = np.linalg.norm(np.asarray(lat.origin) + RES * ce - src, axis=1)
        entry = {
            "frames": int(len(fr)),
            "seed": args.seed + int(snr),
            "exhaustive_s": t_ex,
            "exhaustive_median_error_m": float(np.median(err_ex)),
            "crosscheck_frames": int(cc),
            "crosscheck_same_index": float(np.mean(ig == ie[:cc])),
        }
        for name, loc in locs.items():
            h = loc(fr)
            ih, vh = np.asarray(h.index), np.asarray(h.power)
            ch = np.array(np.unravel_index(ih, counts)).T
            dist = np.max(np.abs(ce - ch), axis=1)
            err = np.linalg.norm(np.asarray(h.estimate) - src, axis=1)
            dmic = np.min(np.linalg.norm(src[:, None] - mics[None], axis=-1), axis=1)
            entry[name] = {
                "within_one_cell": float(np.mean(dist <= 1)),
                "same_index": float(np.mean(ih == ie)),
                "median_error_m": float(np.median(err)),
                "misses": [
                    {
                        "frame": int(i),
                        "cells": int(dist[i]),
                        "relative_power_gap": float((ve[i] - vh[i]) / abs(ve[i])),
                        "source_to_nearest_mic_m": float(dmic[i]),
                    }
                    for i in np.nonzero(dist > 1)[0]
                ],
            }
        agreement[f"{snr:.1f}"] = entry
        print(
            f"  {snr:4.0f} dB: crosscheck {entry['crosscheck_same_index']:.2f}, "
            + ", ".join(f"{k} {entry[k]['within_one_cell']:.3f}" for k in locs),
            flush=True,
        )
    results["agreement"] = agreement
    results["far_field"] = far_field(mics, args)
    ff = results["far_field"]
    print(
        f"  far field ({ff['grid_points']} directions): agreement "
        f"{ff['agreement_same_or_neighbour']:.3f}, {ff['latency']['median_ms']:.2f} ms vs "
        f"exhaustive {ff['exhaustive_latency']['median_ms']:.2f} ms",
        flush=True,
    )

    d13 = results["variants"]["default"]["latency"]["13.0"]["median_ms"]
    results["setup"] = {
        "mics": mics.tolist(),
        "fs": FS,
        "frame_len": N,
        "extent_m": EXTENT,
        "resolution_m": RES,
        "grid_points": lat.size,
        "band_hz": list(band),
        "device": str(jax.devices()[0]),
        "pinned_cores": sorted(os.sched_getaffinity(0)),
        "cores": len(os.sched_getaffinity(0)),
        "machine_cpus": os.cpu_count(),
        "platform": platform.processor() or platform.machine(),
        "jax": jax.__version__,
        "python": sys.version.split()[0],
        "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
        "load_average_at_start": list(load_start),
        "load_average_at_end": list(os.getloadavg()),
        "runtime_s": time.time() - t_start,
    }
    results["speedup"] = {
        "vs_generic_chunked_measured": t_generic["median_ms"] / d13,
        "vs_own_evaluator_chunked_measured": t_eval["median_ms"] / d13,
        "vs_precomputed_extrapolated": extrap / d13,
        "latency_used": "default variant, median over the 13 dB frames",
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2))

    su = results["setup"]
    print()
    print(
        f"3 m cube at 2 cm ({lat.size:,} points), 8 mics, N={N}, fs={FS:.0f} Hz, "
        f"{su['device']}, core(s) {su['pinned_cores']}, load {su['load_average_at_start'][0]:.1f}"
        f" -> {su['load_average_at_end'][0]:.1f}, {su['runtime_s']:.0f} s"
    )
    hdr = f"{'search':16s} {'levels':11s} {'cand.':>6s} {'ms 13dB':>8s} {'ms 0dB':>7s}"
    hdr += f" {'p90 0dB':>7s} {'agree 0dB':>9s} {'agree 13dB':>10s} {'same 13dB':>9s}"
    print(hdr)
    for name, v in results["variants"].items():
        a0, a13 = agreement["0.0"][name], agreement["13.0"][name]
        la = v["latency"]
        print(
            f"{name:16s} {str(tuple(v['levels'])):11s} {v['candidates_min']:6d} "
            f"{la['13.0']['median_ms']:8.2f} {la['0.0']['median_ms']:7.2f} "
            f"{la['0.0']['p90_ms']:7.2f} {a0['within_one_cell']:9.3f} "
            f"{a13['within_one_cell']:10.3f} {a13['same_index']:9.3f}"
        )
    print(f"{'exh. (generic)':16s} {'-':11s} {lat.size:7d} {t_generic['median_ms']:7.0f}")
    print(f"{'exh. (own eval.)':16s} {'-':11s} {lat.size:7d} {t_eval['median_ms']:7.0f}")
    print(
        f"{'exh. (table)':16s} {'-':11s} {lat.size:7d} {extrap:7.0f}   "
        f"(extrapolated from {sub.size} points)"
    )
    sp = results["speedup"]
    print(
        f"speed-up of default at 13 dB: {sp['vs_generic_chunked_measured']:.0f}x vs generic, "
        f"{sp['vs_own_evaluator_chunked_measured']:.0f}x vs own-evaluator exhaustive (measured), "
        f"{sp['vs_precomputed_extrapolated']:.0f}x vs precomputed table (extrapolated)"
    )
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
