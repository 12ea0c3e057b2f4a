"""Benchmarks of vinejax.design: design-run time of study 1 and batch-evaluation throughput.

Usage::

    python benchmarks/bench_design.py                 # both (the design run takes minutes)
    python benchmarks/bench_design.py --skip-design   # throughput only

Throughput is measured for the issue's configuration: 5 microphones, the paper's
3600-point near-field grid (3 m x 3 m at 5 cm), 2048-sample frames at 44.1 kHz,
hard argmax with the core's fast GCC path (:func:`vinejax.design.make_frame_localizer`,
identical to :func:`vinejax.srp.make_localizer`). Three figures:

* ``localize``: frames already simulated, one jitted call per chunk of frames;
* ``localize_2threads``: the same, two Python threads each feeding half the chunks
  (XLA releases the GIL), to use both cores;
* ``evaluate``: :func:`vinejax.design.evaluate` end to end (simulation included).

Prints a table and writes ``benchmarks/results/design.json``. Timings depend on the
machine's load; the machine description and load average are recorded.
"""

from __future__ import annotations

import argparse
import json
import os
import threading
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np


def _timeit(fn, *args, repeat=3):
    jax.block_until_ready(fn(*args))  # compile
    best = np.inf
    for _ in range(repeat):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t)
    return best


def bench_throughput(n_frames: int = 512) -> dict:
    from vinejax import geometry, grids, simulate, srp
    from vinejax.design import (
        EvalConfig,
        ScenarioSpec,
        draw_scenarios,
        evaluate,
        make_frame_localizer,
    )
    from vinejax.design.batch import band_mask

    mics = jnp.asarray(geometry.preset("circle", n_mics=5).centered().positions())
    grid = jnp.asarray(grids.near_grid_2d(3.0, 0.05))
    key = jax.random.PRNGKey(0)
    frames = simulate.simulate_frames(
        key, mics, jnp.asarray([0.5, 0.3]), 44100.0, n_frames, 2048, snr_db=13.0
    )
    mask = jnp.asarray(
        band_mask(
            np.asarray(mics),
            np.asarray(grid),
            "near",
            fs=44100.0,
            frame_len=2048,
            band="auto",
            c=343.0,
        )
    )
    out = {"n_frames": n_frames, "n_mics": 5, "grid_points": int(grid.shape[0])}
    rows = []
    for chunk in (8, 32, 128):
        loc = make_frame_localizer(
            mics,
            grid,
            jnp.ones((1, 10)),
            mask,
            fs=44100.0,
            frame_len=2048,
            field="near",
            interp=1,
            c=343.0,
            refine=None,
        )
        f = jax.jit(lambda fr, loc=loc: loc(fr)[1])
        parts = [frames[i : i + chunk] for i in range(0, n_frames, chunk)]

        def run_all(parts=parts, f=f):
            return [f(p) for p in parts]

        t = _timeit(run_all)
        rows.append(
            {
                "method": "localize",
                "chunk": chunk,
                "frames_per_s": n_frames / t,
                "load_average_1min": os.getloadavg()[0],
            }
        )

        def run_threads(parts=parts, f=f):
            res = [None, None]

            def work(k):
                res[k] = [jax.block_until_ready(f(p)) for p in parts[k::2]]

            th = [threading.Thread(target=work, args=(k,)) for k in range(2)]
            for x in th:
                x.start()
            for x in th:
                x.join()
            return res

        t = _timeit(run_threads)
        rows.append(
            {
                "method": "localize_2threads",
                "chunk": chunk,
                "frames_per_s": n_frames / t,
                "load_average_1min": os.getloadavg()[0],
            }
        )
    core = srp.make_localizer(mics, grid, 44100.0, frame_len=2048, refine=False)
    t = _timeit(core.jitted, frames[:32])
    rows.append({"method": "core make_localizer (reference)", "chunk": 32, "frames_per_s": 32 / t})
    # end to end: simulation + localization of 3 geometries
    spec = ScenarioSpec(n_near=128, near_distance=(0.5, 1.0), snr_db=(13.0, 13.0), mic_sigma=0.02)
    scen = draw_scenarios(spec, 5, 0)
    geos = {n: geometry.preset(n, n_mics=5) for n in ("circle", "sinusoid", "linear")}
    cfg = EvalConfig(refine=False, chunk=32)
    evaluate(geos, scen, spec, cfg)  # compile
    t = time.perf_counter()
    evaluate(geos, scen, spec, cfg)
    t = time.perf_counter() - t
    rows.append(
        {"method": "evaluate (simulate + localize)", "chunk": 32, "frames_per_s": 3 * 128 / t}
    )
    out["rows"] = rows
    out["best_localize_frames_per_s"] = max(
        r["frames_per_s"] for r in rows if r["method"].startswith("localize")
    )
    core_fps = next(r["frames_per_s"] for r in rows if r["method"].startswith("core"))
    out["best_vs_core_same_run"] = out["best_localize_frames_per_s"] / core_fps
    out["target_frames_per_s"] = 10000
    return out


def bench_design(config: str) -> dict:
    from vinejax.design import load_study, run_study

    study = load_study(config)
    t = time.perf_counter()
    summary = run_study(study, None, progress=False, log=lambda *a: None)
    total = time.perf_counter() - t
    return {
        "study": study.name,
        "total_s": total,
        "optimization_s": summary["optimization_s"],
        "evaluation_s": summary["evaluation_s"],
        "steps_run": summary["steps_run"],
        "target_s": 300,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--skip-design", action="store_true")
    ap.add_argument("--config", default="design/study1_5mic_near_13db.toml")
    ap.add_argument("--frames", type=int, default=512)
    ap.add_argument("--out", default="benchmarks/results/design.json")
    args = ap.parse_args()
    res = {
        "machine": {
            "cpus": os.cpu_count(),
            "devices": [str(d) for d in jax.devices()],
            "loadavg_start": os.getloadavg(),
        },
    }
    res["throughput"] = bench_throughput(args.frames)
    print(f"{'method':40s} {'chunk':>6s} {'frames/s':>10s}")
    for r in res["throughput"]["rows"]:
        print(f"{r['method']:40s} {r['chunk']:6d} {r['frames_per_s']:10.0f}")
    best = res["throughput"]["best_localize_frames_per_s"]
    ratio = res["throughput"]["best_vs_core_same_run"]
    print(
        f"target >= 10000 frame-localizations/s; best {best:.0f} ({ratio:.2f}x the core "
        f"localizer in the same run), load {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores"
    )
    if not args.skip_design:
        res["design"] = bench_design(args.config)
        d = res["design"]
        print(
            f"design run {d['study']}: {d['total_s']:.1f} s (optimisation "
            f"{d['optimization_s']:.1f} s, held-out evaluation {d['evaluation_s']:.1f} s, "
            f"{d['steps_run']} steps; target <= 300 s)"
        )
    else:  # report the committed CLI run of the study instead of rerunning it
        summ = Path("design/results/study1_5mic_near_13db/summary.json")
        if summ.is_file():
            d = json.loads(summ.read_text())
            res["design_from_committed_run"] = {
                "study": d["study"],
                "total_s": d["total_s"],
                "optimization_s": d["optimization_s"],
                "evaluation_s": d["evaluation_s"],
                "steps_run": d["steps_run"],
                "target_s": 300,
            }
    res["machine"]["loadavg_end"] = os.getloadavg()
    out = Path(args.out)
    if args.skip_design and out.is_file():  # keep a design run recorded by a full run
        old = json.loads(out.read_text())
        if "design" in old:
            res["design"] = old["design"]
            res["design"]["machine"] = old.get("machine")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
