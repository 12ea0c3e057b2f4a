"""Throughput of sharded batch evaluation: 1 vs 2 forced CPU devices (and GPUs if present).

Each configuration runs in its own subprocess (XLA's device count is fixed at
JAX start-up) with ``XLA_FLAGS=--xla_force_host_platform_device_count=D``; the
work is :func:`vinejax.design.evaluate` with ``mesh=`` a ``(D, 1)`` mesh
(:func:`vinejax.design.sharded.evaluate_arrays` underneath): ``B`` perturbed paper
geometries x ``S`` near-field scenarios (one 2048-sample frame each, simulated
with diffuse noise and position error, then localized on the 3 m x 3 m grid at
5 cm, full array), timed after a warm-up call (compilation excluded).
Throughput is frames simulated and localized per second; the 1-device child
also times the plain call without a mesh. Results are compared bit for bit
(SHA-256 of the error array).

On a 2-core machine two forced CPU devices share the same cores that one
device's thread pool already uses, so the ratio shows the overhead / benefit
of the sharded path rather than a hardware speed-up. On a GPU machine
(``jax[cuda]`` installed) pass ``--platform gpu``: the child uses the visible
GPUs (``--devices`` of them) and the device kind is recorded.

Usage::

    python benchmarks/bench_distributed.py                 # CPU: 1 and 2 devices
    python benchmarks/bench_distributed.py --platform gpu --devices 1 2

Writes ``benchmarks/results/distributed.json`` and prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CHILD = r"""
import hashlib, json, os, sys, time
import jax, numpy as np
from vinejax import distributed as D, geometry
from vinejax.design import EvalConfig, ScenarioSpec, draw_scenarios, evaluate
B, S, REPS, NDEV = (int(a) for a in sys.argv[1:5])
devs = jax.devices()[:NDEV]
spec = ScenarioSpec(n_near=S, n_far=0, near_distance=(0.5, 1.5), snr_db=(0.0, 13.0),
                    mic_sigma=0.01)
scen = draw_scenarios(spec, 5, seed=1)
rng = np.random.default_rng(0)
base = [geometry.preset(n, n_mics=5).positions() for n in ("linear", "circle", "sinusoid")]
geos = {f"g{i}": base[i % 3] + rng.normal(0, 0.02, base[0].shape) for i in range(B)}
cfg = EvalConfig(chunk=16)
mesh = D.make_mesh(len(devs), 1, devices=devs)
load0 = os.getloadavg()[0]


def timed(**kw):
    t0 = time.perf_counter()
    res = evaluate(geos, scen, spec, cfg, **kw)
    first = time.perf_counter() - t0
    ts = []
    for _ in range(REPS):
        t0 = time.perf_counter()
        res = evaluate(geos, scen, spec, cfg, **kw)
        ts.append(time.perf_counter() - t0)
    return res, first, float(np.median(ts)), float(np.min(ts))


res, t_first, med, best = timed(mesh=mesh)
row = {
    "devices": len(devs), "device_kind": devs[0].device_kind, "platform": devs[0].platform,
    "geometries": B, "scenarios": S, "frames": B * S, "first_call_s": t_first,
    "median_s": med, "min_s": best, "frames_per_s": B * S / med,
    "errors_sha256": hashlib.sha256(np.ascontiguousarray(res.near_error).tobytes()).hexdigest(),
}
if NDEV == 1:  # the plain single-device call (no mesh) in the same process
    plain, _, med1, _ = timed()
    row["no_mesh_frames_per_s"] = B * S / med1
    row["no_mesh_identical"] = bool(np.array_equal(plain.near_error, res.near_error))
row["load_average_1min"] = [load0, os.getloadavg()[0]]
print("RESULT " + json.dumps(row))
"""


def run_child(n_dev: int, platform: str, b: int, s: int, reps: int) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    if platform == "cpu":
        env["JAX_PLATFORMS"] = "cpu"
        flags = env.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={n_dev}"
        env["XLA_FLAGS"] = flags.strip()
    proc = subprocess.run(
        [sys.executable, "-c", CHILD, str(b), str(s), str(reps), str(n_dev)],
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
    )
    if proc.returncode != 0:
        raise RuntimeError(f"child with {n_dev} device(s) failed:\n{proc.stderr[-3000:]}")
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT ") :])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--devices", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--platform", choices=("cpu", "gpu"), default="cpu")
    ap.add_argument("--geometries", type=int, default=8)
    ap.add_argument("--scenarios", type=int, default=64)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "distributed.json"))
    args = ap.parse_args(argv)
    rows = []
    for n in args.devices:
        r = run_child(n, args.platform, args.geometries, args.scenarios, args.reps)
        rows.append(r)
        print(
            f"  {n} device(s): {r['frames_per_s']:.1f} frames/s "
            f"(load {r['load_average_1min'][0]:.1f} -> {r['load_average_1min'][1]:.1f})",
            flush=True,
        )
    base = rows[0]["frames_per_s"]
    for r in rows:
        r["ratio_vs_first"] = r["frames_per_s"] / base
    same = len({r["errors_sha256"] for r in rows}) == 1
    result = {
        "rows": rows,
        "identical_results": same,
        "cpu_count": os.cpu_count(),
        "load_average_1min_at_end": os.getloadavg()[0],
        "command": "python benchmarks/bench_distributed.py " + " ".join(argv or sys.argv[1:]),
        "note": "forced host devices share the machine's cores; see module docstring",
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print()
    print(
        f"{args.geometries} geometries x {args.scenarios} scenarios, {args.platform}, "
        f"{os.cpu_count()} cores, load {result['load_average_1min_at_end']:.1f}"
    )
    print(f"{'devices':>7s} {'kind':>12s} {'frames/s':>9s} {'median s':>9s} {'ratio':>6s}")
    for r in rows:
        print(
            f"{r['devices']:7d} {r['device_kind'][:12]:>12s} {r['frames_per_s']:9.1f} "
            f"{r['median_s']:9.2f} {r['ratio_vs_first']:6.2f}"
        )
    if "no_mesh_frames_per_s" in rows[0]:
        r0 = rows[0]
        print(
            f"plain call without a mesh: {r0['no_mesh_frames_per_s']:.1f} frames/s, "
            f"identical: {r0['no_mesh_identical']}"
        )
    print(f"identical results across device counts: {same}")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
