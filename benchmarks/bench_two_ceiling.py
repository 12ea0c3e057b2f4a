"""Two talkers: what limits the forced two-peak ceiling (``bench_two_speech.py``'s scenes).

Usage::

    python benchmarks/bench_two_ceiling.py                  # speech 0 and 13 dB, 1 s windows
    python benchmarks/bench_two_ceiling.py --window 2       # 2 s windows

Per window of bench_rescue's two-talker scenes (the cached sites of
``bench_two_speech.py``: scenes, site detectors), three readings of "both talkers within
5 deg":

* ``forced``: find_sources with a detector that detects everything (k_max 2; the
  benchmark's ceiling);
* ``oracle_reestimate``: each talker estimated (estimate_window, global maximum, sub-grid)
  with the OTHER talker suppressed at its TRUE direction from the pairs that resolve them
  (sources.reestimate_mask): source selection helped by the truth;
* ``oracle_local``: each talker's map value maximized only within ``--near`` deg of its
  true direction (the window's accumulated map of every valid frame, grid resolution):
  the best any selection of peaks could do with this map.

When ``oracle_local`` is below 80 % no selection rule can meet the requirement: the
window's map itself (its localization) is the limit.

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
import bench_two_speech as T  # noqa: E402


def run(ctx, kind: str, snr: float, n_scenes: int, cache: Path, window: float, near: float,
        heldout: bool) -> dict:  # fmt: skip
    from vinejax.rescue import Detector, find_sources, frame_evidence
    from vinejax.rescue import sources as S
    from vinejax.rescue.evidence import estimate_window, window_indices

    kw = {"grid": ctx.grid, "config": ctx.config, "frame": B.FRAME, "engine": ctx.engine}
    eng, grid = ctx.engine, ctx.grid
    det_all = Detector(-np.inf, 0.01, "peak", "none (diagnostic)", 0)
    c = {"windows": 0, "forced": 0, "oracle_reestimate": 0, "oracle_local": 0}
    local_err = []
    for i in range(n_scenes):
        s = T.site(ctx, kind, snr, i, 2, cache, 6.0, heldout)
        ev = frame_evidence(s["signals"], ctx.mics, B.FS, detector=s["detector"], **kw)
        width = s["detector"].suppress_s or 1.0 / eng.fmax
        for _, _, idx in window_indices(ev, window):
            win = (ev.times[idx[0]], ev.times[idx[-1]] + ev.frame_s)
            g = ev.gccs[idx[ev.valid[idx]]]
            c["windows"] += 1
            f = find_sources(ev, win, k_max=2, detector=det_all, bootstrap=0)
            c["forced"] += B._both_within([x.estimate for x in f], s["truth"], 5.0)
            m = eng.maps(g.mean(axis=0)[None])[0]
            ok_l, ok_r = [], []
            for j, u in enumerate(s["truth"]):
                ang = np.degrees(np.arccos(np.clip(grid @ u, -1.0, 1.0)))
                sel = np.flatnonzero(ang <= near)
                local_err.append(float(ang[sel[np.argmax(m[sel])]]))
                ok_l.append(local_err[-1] <= 5.0)
                mj = S.reestimate_mask(eng, s["truth"], j, width)
                est, _, _ = estimate_window(eng, g * mj, bootstrap=0)
                ok_r.append(float(B._angle(est, u)) <= 5.0)
            c["oracle_local"] += all(ok_l)
            c["oracle_reestimate"] += all(ok_r)
    n = max(c["windows"], 1)
    e = np.asarray(local_err)
    return {
        "kind": kind, "snr_db": snr, "window_s": window, **c,
        **{f"{k}_share": c[k] / n for k in ("forced", "oracle_reestimate", "oracle_local")},
        "oracle_local_talker_windows_within_5deg": float(np.mean(e <= 5.0)),
        "oracle_local_median_error_deg": float(np.median(e)),
    }  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kinds", default="speech")
    ap.add_argument("--snrs", default="0,13")
    ap.add_argument("--scenes", type=int, default=10)
    ap.add_argument("--window", type=float, default=1.0, help="window (s)")
    ap.add_argument("--near", type=float, default=15.0, help="oracle_local's reach (deg)")
    ap.add_argument("--cache", type=Path, default=Path("/tmp/vinejax_two_speech"))
    ap.add_argument("--heldout", action="store_true")
    ap.add_argument("--tag", default="two_ceiling")
    args = ap.parse_args(argv)
    args.cache.mkdir(parents=True, exist_ok=True)
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    ctx = T._Ctx()
    rows = []
    for kind in args.kinds.split(","):
        for snr in (float(v) for v in args.snrs.split(",")):
            rows.append(run(ctx, kind, snr, args.scenes, args.cache, args.window, args.near,
                            args.heldout))  # fmt: skip
            print(json.dumps(rows[-1]), flush=True)
    res = {
        "command": "python benchmarks/bench_two_ceiling.py " + " ".join(argv or sys.argv[1:]),
        "machine": B.run_machine(load0),
        "rows": rows,
        "seconds": time.perf_counter() - t0,
    }  # fmt: skip
    B.write_json(args.tag, res)
    lines = [
        "# bench_two_ceiling", "", f"Command: `{res['command']}`. Load {load0[0]:.1f} ->"
        f" {os.getloadavg()[0]:.1f}, {os.cpu_count()} cores, {res['seconds']:.0f} s, HEAD"
        f" {res['machine']['git_head']}.", "",
        "| kind | SNR | window | windows | forced 2 peaks | oracle: other talker suppressed at"
        f" its truth | oracle: local maximum within {args.near:g} deg of each talker |"
        " talker-windows within 5 deg (local) |", "|---|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    for r in rows:
        lines.append(
            f"| {r['kind']} | {r['snr_db']:g} dB | {r['window_s']:g} s | {r['windows']} |"
            f" {r['forced_share']:.0%} | {r['oracle_reestimate_share']:.0%} |"
            f" {r['oracle_local_share']:.0%} | {r['oracle_local_talker_windows_within_5deg']:.0%} |"
        )
    (B.RESULTS / f"{args.tag}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
