"""Coarse-to-fine vs exhaustive SRP-PHAT on a 3 m cube at 2 cm (3.375 M candidates).

Setup: 8 microphones on a 3D vine helix (radius 0.3 m, 1.25 turns, 0.9 m tall),
44.1 kHz, 2048-sample frames, fine band "auto" (0-8.6 kHz, the 2 cm grid's
aliasing-free band, the same for both searches).

Measured:

* per-frame latency of :func:`vinejax.hierarchical.make_hierarchical_localizer`
  on one core (the script pins itself to ``--core`` before importing JAX, like
  ``taskset -c 0``), single-frame calls, median / p10 / p90 over ``--reps``;
* the exhaustive search over all 3.375 M points, by a jitted chunked scan with
  lag tables computed on the fly (a precomputed table would need
  3.375 M x 28 x 12 B = 1.1 GB): one frame, measured; plus the lookup-only cost
  of a precomputed table, measured on a 216 000-point subset and extrapolated
  linearly to 3.375 M points (labelled as extrapolated);
* agreement with the exhaustive argmax at 0 and 13 dB (diffuse noise,
  :func:`vinejax.simulate.simulate_frames`, one frame per random source in the
  cube): share of frames whose coarse-to-fine grid point is within one fine
  cell (Chebyshev distance <= 1 in lattice indices) of the exhaustive one, and
  share with the identical index.

Usage::

    python benchmarks/bench_hierarchical.py            # ~15 min on one loaded core
    python benchmarks/bench_hierarchical.py --frames 30 --reps 50   # quick look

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


def make_exhaustive(mics, lat, band, chunk: int = 1 << 15):
    """Jitted exhaustive argmax over every lattice point, ``frames (B, M, N) -> (index, power)``."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from vinejax import hierarchical as H
    from vinejax import srp

    ev = H._Evaluator(mics, "near", srp.SPEED_OF_SOUND, "fast", N, [], FS)
    pairs = srp.pair_indices(mics.shape[0])
    bins = srp.band_bins(N, FS, band)
    counts = np.asarray(lat.counts)
    g = lat.size
    nchunks = math.ceil(g / chunk)
    origin = jnp.asarray(lat.origin, jnp.float32)
    strides = [int(np.prod(counts[d + 1 :])) for d in range(3)]

    @jax.jit
    def run(frames):
        spec = srp.spectra(frames.astype(jnp.float32))
        gcc = srp._gcc(spec, pairs, bins, N, 1)  # (B, P, N)

        def body(carry, c):
            best_v, best_i = carry
            idx = c * chunk + jnp.arange(chunk, dtype=jnp.int32)
            ijk = jnp.stack([(idx // strides[d]) % counts[d] for d in range(3)], axis=-1)
            pts = origin + jnp.float32(lat.resolution) * ijk.astype(jnp.float32)
            tab = srp._lag_table(ev.tdoa(pts), FS, 1, N)
            m = srp._lookup(gcc, *tab)  # (B, chunk)
            m = jnp.where(idx < g, m, -jnp.inf)
            j = jnp.argmax(m, axis=-1)
            v = jnp.max(m, axis=-1)
            upd = v > best_v
            return (jnp.where(upd, v, best_v), jnp.where(upd, idx[j], best_i)), None

        b = frames.shape[0]
        init = (jnp.full((b,), -jnp.inf), jnp.zeros((b,), jnp.int32))
        (v, i), _ = jax.lax.scan(body, init, jnp.arange(nchunks))
        return i, v

    return run


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--core", type=int, default=0, help="CPU core to pin to; -1: no pinning")
    ap.add_argument("--frames", type=int, default=100, help="frames per SNR for agreement")
    ap.add_argument("--latency-frames", type=int, default=20, help="frames timed per SNR")
    ap.add_argument("--reps", type=int, default=400, help="timed single-frame calls per SNR")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "hierarchical.json"))
    args = ap.parse_args(argv)
    if args.core >= 0:
        os.sched_setaffinity(0, {args.core})

    import jax
    import jax.numpy as jnp
    import numpy as np

    from vinejax import hierarchical as H
    from vinejax import simulate, srp

    mics = helix()
    lat = H.lattice(EXTENT, RES, (0.0, 0.0, 0.0), 3)
    patch = np.array([[0, 0, 0], [RES, 0, 0], [0, RES, 0]], np.float32)
    band = srp.auto_band(patch, mics, "near", FS)
    print(
        f"device: {jax.devices()[0]}  cores: {len(os.sched_getaffinity(0))}  "
        f"grid: {lat.counts} = {lat.size} points  band: {band}",
        flush=True,
    )

    variants = {
        "default": {},
        "keep=2,climb_radius=2": {"keep": 2, "climb_radius": 2, "climb": 6},
        "keep=2,climb=1": {"keep": 2, "climb": 1},
    }
    locs = {
        k: H.make_hierarchical_localizer(mics, lat, FS, frame_len=N, **kw)
        for k, kw in variants.items()
    }

    def frames_at(snr, count, seed):
        r = np.random.default_rng(seed)
        src = r.uniform(-1.4, 1.4, (count, 3)).astype(np.float32)
        fr = jnp.concatenate(
            [
                simulate.simulate_frames(
                    jax.random.PRNGKey(seed * 10000 + i), mics, s, FS, 1, N, snr_db=snr
                )
                for i, s in enumerate(src)
            ]
        )
        return src, fr

    # latency: the hill climb makes the cost depend on the frame, so several
    # frames (random sources) are timed at each SNR, single-frame calls
    lat_frames = {snr: frames_at(snr, args.latency_frames, 1 + int(snr))[1] for snr in (0, 13)}
    reps = max(3, args.reps // args.latency_frames)
    results = {"variants": {}}
    for name, loc in locs.items():
        per_snr = {}
        for snr, frs in lat_frames.items():
            ts = [timeit(loc.jitted, f, reps) for f in frs]
            med = [t["median_ms"] for t in ts]
            per_snr[f"{snr:.1f}"] = {
                "median_ms": float(np.median(med)),
                "mean_ms": float(np.mean(med)),
                "p90_ms": float(np.percentile(med, 90)),
                "best_of_reps_median_ms": float(np.median([t["min_ms"] for t in ts])),
                "frames": len(frs),
                "reps_per_frame": reps,
            }
        thr = timeit(loc.jitted, jnp.concatenate([lat_frames[13]] * 2)[:32], 5)
        results["variants"][name] = {
            "options": variants[name],
            "levels": list(loc.levels),
            "bands_hz": [list(map(float, b)) for b in loc.bands],
            "candidates_min": loc.candidates,
            "latency": per_snr,
            "batch32_per_frame_ms": thr["median_ms"] / 32,
        }
        print(
            f"  {name:24s} latency median 13 dB {per_snr['13.0']['median_ms']:.2f} ms, "
            f"0 dB {per_snr['0.0']['median_ms']:.2f} ms",
            flush=True,
        )

    # exhaustive: chunked, measured on one frame
    frame = lat_frames[13][0]
    exhaustive = make_exhaustive(mics, lat, band)
    ex_t = timeit(exhaustive, frame[None], 3)
    print(f"  exhaustive (chunked, on-the-fly tables) {ex_t['median_ms']:.0f} ms", flush=True)
    # exhaustive with a precomputed table: measured on a subset, extrapolated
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
        "chunked_measured": ex_t,
        "precomputed_subset_points": sub.size,
        "precomputed_subset": sub_t,
        "precomputed_extrapolated_ms": extrap,
    }

    # agreement at 0 and 13 dB
    counts = lat.counts
    agreement = {}
    for snr in (0.0, 13.0):
        src, fr = frames_at(snr, args.frames, 100 + int(snr))
        t0 = time.perf_counter()
        ie = np.concatenate(
            [np.asarray(exhaustive(fr[s : s + 8])[0]) for s in range(0, len(fr), 8)]
        )
        t_ex = time.perf_counter() - t0
        ce = np.array(np.unravel_index(ie, counts)).T
        err_ex = np.linalg.norm(np.asarray(lat.origin) + RES * ce - src, axis=1)
        agreement[str(snr)] = {
            "frames": int(len(fr)),
            "exhaustive_s": t_ex,
            "exhaustive_median_error_m": float(np.median(err_ex)),
        }
        for name, loc in locs.items():
            h = loc(fr)
            ih = np.asarray(h.index)
            ch = np.array(np.unravel_index(ih, counts)).T
            dist = np.max(np.abs(ce - ch), axis=1)
            err = np.linalg.norm(np.asarray(h.estimate) - src, axis=1)
            agreement[str(snr)][name] = {
                "within_one_cell": float(np.mean(dist <= 1)),
                "same_index": float(np.mean(ih == ie)),
                "median_error_m": float(np.median(err)),
            }
        print(
            f"  {snr:4.0f} dB: "
            + ", ".join(f"{k} {agreement[str(snr)][k]['within_one_cell']:.3f}" for k in locs),
            flush=True,
        )
    results["agreement"] = agreement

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
        "cores": len(os.sched_getaffinity(0)),
        "platform": platform.processor() or platform.machine(),
        "jax": jax.__version__,
        "python": sys.version.split()[0],
        "load_average_1min_at_end": os.getloadavg()[0],
    }
    results["speedup"] = {
        "vs_chunked_measured": ex_t["median_ms"] / d13,
        "vs_precomputed_extrapolated": extrap / d13,
        "latency_used": "default variant, median over the 13 dB frames",
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2))

    print()
    print(
        f"3 m cube at 2 cm ({lat.size:,} points), 8 mics, N={N}, fs={FS:.0f} Hz, "
        f"{results['setup']['device']}, {results['setup']['cores']} core(s), "
        f"load {results['setup']['load_average_1min_at_end']:.1f}"
    )
    hdr = f"{'search':24s} {'levels':11s} {'cand.':>7s} {'ms 13dB':>8s} {'ms 0dB':>7s}"
    hdr += f" {'p90 0dB':>7s} {'agree 0dB':>9s} {'agree 13dB':>10s} {'same 13dB':>9s}"
    print(hdr)
    for name, v in results["variants"].items():
        a0, a13 = agreement["0.0"][name], agreement["13.0"][name]
        la = v["latency"]
        print(
            f"{name:24s} {str(tuple(v['levels'])):11s} {v['candidates_min']:7d} "
            f"{la['13.0']['median_ms']:8.2f} {la['0.0']['median_ms']:7.2f} "
            f"{la['0.0']['p90_ms']:7.2f} {a0['within_one_cell']:9.3f} "
            f"{a13['within_one_cell']:10.3f} {a13['same_index']:9.3f}"
        )
    print(f"{'exhaustive (chunked)':24s} {'-':11s} {lat.size:7d} {ex_t['median_ms']:8.0f}")
    print(
        f"{'exhaustive (table, ext.)':24s} {'-':11s} {lat.size:7d} {extrap:8.0f}   "
        f"(extrapolated from {sub.size} points)"
    )
    sp = results["speedup"]
    print(
        f"speed-up of default at 13 dB: {sp['vs_chunked_measured']:.0f}x vs measured chunked "
        f"exhaustive, {sp['vs_precomputed_extrapolated']:.0f}x vs extrapolated "
        "precomputed-table exhaustive"
    )
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
