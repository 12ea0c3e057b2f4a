"""Issue 15's "accumulated 2 s estimate at least as good as a plain sum of the frames' maps",
paired window by window, with and without the project's 1.5 cm microphone error.

``bench_rescue.py --sections evidence`` reports the two means side by side: with the exact
array the accumulated estimate is 0.55-0.77x the plain sum's error; with the microphones
off by N(0, 1.5 cm) per coordinate it reads 1.00-1.04x. This script asks whether that
1.00-1.04x is a difference at all: on the same scenes (bench_rescue's evidence scenes,
its seeds: a static source 0.5-1.5 m from the paper circle, RT60 0.3 s, the impairments,
one 2 s window each) it takes each window's plain sum (the grid maximum of the summed
maps of its detected valid frames) and accumulated estimate
(:func:`vinejax.rescue.integrate`'s, the summed map refined below the grid spacing), and
reports the paired difference of their errors with its standard error, how far apart the
two estimates are, and the share of windows where the accumulated one is closer.

Run: ``python benchmarks/bench_accumulation_paired.py`` (``--scenes N`` per condition,
default 30 as bench_rescue; ``--no-write`` prints only). Writes
``benchmarks/results/rescue/accumulation_paired.{json,md}``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import types
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_rescue  # noqa: E402  (the evidence scenes, engines and detectors)

OUT = Path(__file__).resolve().parent / "results" / "rescue"
CONDITIONS = [(s, k, snr) for s in (0.015, 0.0) for k in ("speech", "white") for snr in (0.0, 13.0)]


def window_errors(ctx, sigma: float, kind: str, snr: float, n_scenes: int) -> np.ndarray:
    """``(W, 3)`` per window: plain-sum error, accumulated error, their distance (m)."""
    from vinejax.rescue import integrate, scenes

    grid = ctx.grid["near"]
    rows = []
    for i in range(n_scenes):
        seed = 1000 * (kind == "speech") + 100 * int(snr + 10) + i  # bench_rescue's seeds
        rng = np.random.default_rng([seed, 5])
        src = scenes.ring_point(rng.uniform(0.5, 1.5), rng.uniform(0.0, 360.0))
        sc = scenes.static_scene(
            src, kinds=kind, seconds=2.0, snr_db=snr, seed=seed,
            mics=ctx.true_mics(seed, sigma), **ctx.scene_kw(),
        )  # fmt: skip
        ev = ctx.evidence(sc.signals, "near")
        win = integrate(ev, window_s=2.0, level=0.9, seed=seed)[0]
        used = win.frames[ev.detected[win.frames] & ev.valid[win.frames]]
        if not used.size:
            continue
        plain = grid[int(np.argmax(ev.frame_maps(used).sum(axis=0)))]
        acc = np.asarray(win.estimate)
        rows.append(
            (np.linalg.norm(plain - src), np.linalg.norm(acc - src), np.linalg.norm(acc - plain))
        )
    return np.asarray(rows, np.float64).reshape(-1, 3)


def summary(r: np.ndarray) -> dict:
    """Means, the paired difference accumulated - plain (m) and its standard error."""
    d = r[:, 1] - r[:, 0]
    n = d.size
    return {
        "windows": int(n),
        "plain_m": float(r[:, 0].mean()),
        "accumulated_m": float(r[:, 1].mean()),
        "ratio": float(r[:, 1].mean() / r[:, 0].mean()),
        "diff_m": float(d.mean()),
        "diff_se_m": float(d.std(ddof=1) / np.sqrt(n)) if n > 1 else float("nan"),
        "apart_m": float(r[:, 2].mean()),
        "share_acc_closer": float(np.mean(d < 0)),
    }


def pooled(per: list[np.ndarray]) -> dict:
    return summary(np.concatenate(per)) if per else {}


def markdown(res: dict) -> str:
    lines = [
        "# Accumulated 2 s estimate against the plain map sum, paired per window",
        "",
        bench_rescue.run_line(res),
        "",
        "bench_rescue's evidence scenes (its seeds), one 2 s window each. Difference: the",
        "accumulated estimate's error minus the plain sum's, per window, mean +- standard",
        "error (negative: the accumulated one is better).",
        "",
        "| mic error | source | SNR | windows | plain sum (m) | accumulated (m) | ratio |"
        " difference (mm) | apart (mm) | accumulated closer |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in res["rows"]:
        s = row["summary"]
        lines.append(
            f"| {row['sigma'] * 100:g} cm | {row['kind']} | {row['snr_db']:g} dB | {s['windows']} |"
            f" {s['plain_m']:.3f} | {s['accumulated_m']:.3f} | {s['ratio']:.3f} |"
            f" {s['diff_m'] * 1e3:+.1f} +- {s['diff_se_m'] * 1e3:.1f} | {s['apart_m'] * 1e3:.1f} |"
            f" {s['share_acc_closer']:.0%} |"
        )
    lines += ["", "Pooled:", ""]
    for key, s in res["pooled"].items():
        lines.append(
            f"- {key}: {s['windows']} windows, difference {s['diff_m'] * 1e3:+.1f} +-"
            f" {s['diff_se_m'] * 1e3:.1f} mm ({s['diff_m'] / s['diff_se_m']:+.1f} standard"
            f" errors), ratio {s['ratio']:.3f}"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", type=int, default=30, help="scenes per condition (default 30)")
    ap.add_argument("--no-write", action="store_true", help="print only")
    args = ap.parse_args(argv)
    if args.scenes < 2:
        ap.error("--scenes must be at least 2 (a standard error needs two windows)")
    load0, t0 = os.getloadavg(), time.perf_counter()
    ctx = bench_rescue.Context(types.SimpleNamespace(calibration_s=30.0, mic_sigma=0.015))
    rows, by = [], {}
    for sigma, kind, snr in CONDITIONS:
        r = window_errors(ctx, sigma, kind, snr, args.scenes)
        s = summary(r)
        rows.append({"sigma": sigma, "kind": kind, "snr_db": snr, "summary": s, "windows": r})
        by.setdefault((sigma, kind), []).append(r)
        by.setdefault((sigma, "all"), []).append(r)
        print(f"{sigma:g} m {kind} {snr:g} dB: {s}", flush=True)
    res = {
        "command": "python benchmarks/bench_accumulation_paired.py"
        + ("" if args.scenes == 30 else f" --scenes {args.scenes}"),
        "machine": bench_rescue.run_machine(load0),
        "total_s": time.perf_counter() - t0,
        "rows": rows,
        "pooled": {
            f"{s * 100:g} cm, {k}": pooled(v) for (s, k), v in sorted(by.items(), reverse=True)
        },
    }
    text = markdown(res)
    print(text)
    if not args.no_write:
        bench_rescue.write_results(OUT, "accumulation_paired", res, markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
