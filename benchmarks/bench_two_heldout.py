"""Two sources on held-out scenes: the known-interferer change checked on seeds, start
angles and rooms that ``bench_rescue.py --sections two`` never uses, and the relative stop
rule's constant calibrated on single-source scenes that are not the benchmark's.

Usage::

    python benchmarks/bench_two_heldout.py                    # held-out check + calibration
    python benchmarks/bench_two_heldout.py --scenes 2 --kinds white --snrs 13   # quick

Scenes as ``bench_rescue.py``'s two-sources section (far field, paper circle, 2 m, one
directional machine at 0.3 of the noise, self-noise 16 dB below, microphone error 1.5 cm,
6 s, 1 s windows, find_sources k_max=4) but with seeds from ``--base-seed`` (default
9000; the benchmark's are 5000-5399 and +50000) and, per scene, a room drawn from
``ROOMS`` (other sizes and RT60 0.3-0.45 s). Each scene's detector is calibrated on a 30 s
noise-only recording of its own site (another noise realisation), with and without the
known interferers (``calibrate_detector(interferers=)``). Per reading: both talkers within
5 deg, the spurious-second share of the one-talker scenes, and for every one-talker window
the ratio of the second found source's accumulated score to the first's (the statistic of
``find_sources(relative_stop=)``), whose high quantiles set that rule's constant. The
search runs with the relative stop off and each ``--relative`` value is applied after it
(the search stops at the first further source below it): the ``None`` row is the search
without the rule (before the sixth session it ran with the default rule, so its ``None``
rows equalled the 0.35 ones). ``--one-only``: the one-talker scenes alone (the rule's
calibration); ``--calibrate``: more :func:`~vinejax.rescue.calibrate_detector` options.

Writes ``benchmarks/results/rescue/two_heldout.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import bench_rescue as B  # noqa: E402

#: held-out rooms (m, RT60 s): none is the benchmark's 8 x 7 x 3 m at 0.3 s
ROOMS = (((7.0, 6.0, 3.0), 0.3), ((9.0, 8.0, 3.2), 0.45), ((8.5, 6.5, 2.8), 0.35))


def _az(u) -> float:
    return float(math.degrees(math.atan2(u[1], u[0])) % 360.0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=6, help="scenes per kind and SNR")
    ap.add_argument("--base-seed", type=int, default=9000)
    ap.add_argument("--kinds", default="white,speech")
    ap.add_argument("--snrs", default="13,0")
    ap.add_argument("--interferers", default="0,2", help="comma list of interferers= values")
    ap.add_argument("--relative", default="0.2,0.3,0.4", help="relative_stop values to apply")
    ap.add_argument("--tag", default="two_heldout")
    ap.add_argument("--calibrate", default="{}", help="more calibrate_detector options (JSON)")
    ap.add_argument(
        "--one-only",
        action="store_true",
        help="only the one-talker scenes (the relative stop's calibration: its ratios)",
    )
    args = ap.parse_args(argv)
    from vinejax import grids
    from vinejax.rescue import calibrate_detector, find_sources, frame_evidence, scenes
    from vinejax.rescue.engine import make_engine
    from vinejax.rescue.evidence import window_indices
    from vinejax.srp.core import LocalizerConfig

    mics0 = scenes.paper_circle()
    grid = np.asarray(grids.default_grid(mics0, "far"))
    config = LocalizerConfig(field="far")
    eng = make_engine(mics0, grid, B.FS, config, frame=B.FRAME)
    kw = {"grid": grid, "config": config, "frame": B.FRAME, "engine": eng}
    ints = [int(v) for v in args.interferers.split(",")]
    rels = [None] + [float(v) for v in args.relative.split(",") if v]
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    rows, ratios = [], {n: [] for n in ints}
    for kind in args.kinds.split(","):
        for snr in (float(v) for v in args.snrs.split(",")):
            c: dict = {}
            for i in range(args.scenes):
                seed = args.base_seed + 100 * (kind == "speech") + 10 * int(snr + 10) + i
                rng = np.random.default_rng([seed, 6])
                a = rng.uniform(0.0, 360.0)
                dims, rt60 = ROOMS[i % len(ROOMS)]
                sk = {"rt60": rt60, "room_dim": dims, "sensor_below_noise_db": 16.0}
                sk.update(noise_source_fraction=0.3, fs=B.FS, frame=B.FRAME)
                mics = mics0 + 0.015 * np.random.default_rng([seed, 77]).standard_normal(
                    mics0.shape
                )
                src = np.array([scenes.ring_point(2.0, a), scenes.ring_point(2.0, a + 60.0)])
                scenes_of = ((seed, src, "two"), (seed + 50_000, src[:1], "one"))
                for s_, srcs, tag in scenes_of[1:] if args.one_only else scenes_of:
                    sc = scenes.static_scene(
                        srcs, kinds=kind, seconds=6.0, snr_db=snr, seed=s_, mics=mics, **sk
                    )
                    noise = scenes.static_scene(
                        srcs, kinds=kind, seconds=30.0, snr_db=snr, seed=s_, mics=mics,
                        keep_components=True, noise_seed=s_ + 500_000, **sk,
                    ).components["noise"]  # fmt: skip
                    truth = sc.directions[:, 0]
                    ev = None
                    for n_int in ints:
                        det = calibrate_detector(
                            mics0, B.FS, grid=grid, engine=eng, noise=noise, interferers=n_int,
                            **json.loads(args.calibrate),
                        )  # fmt: skip
                        if ev is None:
                            ev = frame_evidence(sc.signals, mics0, B.FS, detector=det, **kw)
                        e = ev._replace(detector=det)  # same per-frame detection
                        for _, _, idx in window_indices(e, 1.0):
                            win = (e.times[idx[0]], e.times[idx[-1]] + e.frame_s)
                            # the relative stop off: each value is applied below (the
                            # search stops at the first further source below it)
                            f = find_sources(
                                e, win, k_max=4, seed=s_, bootstrap=0, relative_stop=None
                            )
                            acc = [x.accumulated_score for x in f]
                            for rel in rels:
                                g = f
                                if rel is not None and len(f) > 1:
                                    keep = [0] + [
                                        j for j in range(1, len(f)) if acc[j] >= rel * acc[0]
                                    ]
                                    # the search stops at the first that fails
                                    stop = next(
                                        (j for j in range(1, len(f)) if j not in keep), len(f)
                                    )
                                    g = f[:stop]
                                key = (n_int, rel)
                                d = c.setdefault(key, [0, 0, 0, 0])
                                if tag == "two":
                                    d[0] += B._both_within([x.estimate for x in g], truth, 5.0)
                                    d[1] += 1
                                else:
                                    d[2] += len(g) >= 2
                                    d[3] += 1
                            if tag == "one" and len(f) > 1:
                                ratios[n_int].append(
                                    {"kind": kind, "snr_db": snr, "seed": s_,
                                     "ratio": acc[1] / acc[0], "second_az": _az(f[1].estimate),
                                     "truth_az": _az(truth[0])}
                                )  # fmt: skip
                            elif tag == "one":
                                ratios[n_int].append(
                                    {"kind": kind, "snr_db": snr, "seed": s_, "ratio": 0.0}
                                )
                print(f"  {kind} {snr:+.0f} dB scene {i} (seed {seed}) done", flush=True)
            for (n_int, rel), (b, w, sp, w1) in sorted(c.items(), key=lambda kv: str(kv[0])):
                rows.append(
                    {"kind": kind, "snr_db": snr, "interferers": n_int, "relative_stop": rel,
                     "windows": w, "both_within_5deg": b / max(w, 1), "one_windows": w1,
                     "spurious_second": sp / max(w1, 1)}
                )  # fmt: skip
                print(
                    f"{kind} {snr:+.0f} dB interferers={n_int} relative={rel}: both"
                    f" {b}/{w} = {b / max(w, 1):.0%}; spurious {sp}/{w1}",
                    flush=True,
                )
    quant = {}
    for n_int, rs in ratios.items():
        r = np.array([x["ratio"] for x in rs]) if rs else np.zeros(1)
        quant[str(n_int)] = {q: float(np.quantile(r, q)) for q in (0.9, 0.95, 0.99, 1.0)} | {
            "windows": int(r.size),
            "with_second": int(np.sum(r > 0)),
        }
    res = {
        "command": "python benchmarks/bench_two_heldout.py " + " ".join(argv or sys.argv[1:]),
        "machine": B.run_machine(load0),
        "args": vars(args),
        "rooms": [list(d) + [t] for d, t in ROOMS],
        "rows": rows,
        "one_source_second_over_first": quant,
        "one_source_ratios": {str(k): v for k, v in ratios.items()},
        "seconds": time.perf_counter() - t0,
    }  # fmt: skip
    B.write_json(args.tag, res)
    lines = [
        "# bench_two_heldout", "", f"Command: `{res['command']}`. Load"
        f" {load0[0]:.1f} -> {os.getloadavg()[0]:.1f}, {os.cpu_count()} cores,"
        f" {res['seconds']:.0f} s. Held-out seeds from {args.base_seed}, rooms {ROOMS}.", "",
        "| kind | SNR | interferers | relative_stop | both within 5 deg | one source:"
        " spurious second |", "|---|---|---|---|---|---|",
    ]  # fmt: skip
    for r in rows:
        lines.append(
            f"| {r['kind']} | {r['snr_db']:g} dB | {r['interferers']} | {r['relative_stop']} |"
            f" {r['both_within_5deg']:.0%} of {r['windows']} | {r['spurious_second']:.1%} of"
            f" {r['one_windows']} |"
        )
    lines += ["", "One-source windows, second found source's accumulated score over the"
              " first's (0 when none was found), quantiles:", ""]  # fmt: skip
    for k, q in quant.items():
        lines.append(f"- interferers={k}: {q}")
    (B.RESULTS / f"{args.tag}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
