"""Start-up of `vinejax localize` (issue 14): a 2-frame file, warm and cold, against
``python -c "import jax"`` (the floor JAX sets) and against a previous tree.

    python benchmarks/bench_startup.py                    # ~2 min on a loaded 2-core machine
    python benchmarks/bench_startup.py --base /tmp/base   # also the tree in /tmp/base
    python benchmarks/bench_startup.py --runs 7

Each contender runs in a fresh process, rounds interleaved (``--runs``, default 5),
medians of wall and CPU (user + system) time reported:

- ``import jax``: ``python -c "import jax"``.
- ``vinejax warm``: ``python -m vinejax localize two.wav --mics mics.json --json`` (a
  5-channel, 44.1 kHz, 4096-sample file: 2 frames of 2048) with a cache folder filled
  by an earlier run (the compiled localizer and JAX's compilation cache).
- ``vinejax cold``: the same with ``VINEJAX_COMPILATION_CACHE=0`` (no cache at all).
- ``JAX cache only``: warm, but ``VINEJAX_LOCALIZER_CACHE=0``: JAX's compilation cache
  serves the compile, the localizer is traced and lowered again (what the cache saves).
- ``base warm`` / ``base cold`` (with ``--base``): the same command with
  ``PYTHONPATH`` set to that tree (e.g. ``git worktree add /tmp/base HEAD`` of the
  commit before), its own cache folder.

It also runs ``python -X importtime -m vinejax localize ...`` once and reports whether
matplotlib, SciPy, optax or pyroomacoustics were imported, and the slowest imports.
Results: ``benchmarks/results/issue14/startup.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_long import ROOT, _env, _timed, machine, run_child, write_recording  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results" / "issue14"
HEAVY = ("matplotlib", "scipy", "optax", "pyroomacoustics")


def _cmd(wav: Path, *pre: str) -> list[str]:
    mics = str(wav.with_name("mics.json"))
    return [sys.executable, *pre, "-m", "vinejax", "localize", str(wav), "--mics", mics, "--json"]


def import_report(wav: Path, env: dict) -> dict:
    p = run_child(_cmd(wav, "-X", "importtime"), env, capture_output=True, text=True, check=True)
    rows = []
    for line in p.stderr.splitlines():
        if line.startswith("import time:") and "|" in line:
            _, cum, name = (s.strip() for s in line.split(":", 1)[1].split("|"))
            if cum.isdigit():
                rows.append((int(cum), name))
    names = {n.strip() for _, n in rows}
    heavy = sorted(h for h in HEAVY if any(n == h or n.startswith(h + ".") for n in names))
    top = sorted(rows, reverse=True)[:12]
    own = sorted((r for r in rows if r[1].strip().startswith("vinejax")), reverse=True)[:8]
    return {
        "heavy_imported": heavy,
        "modules": len(rows),
        "slowest_cumulative_us": [[n.strip(), c] for c, n in top],
        "vinejax_cumulative_us": [[n.strip(), c] for c, n in own],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--base", type=Path, help="tree of the previous version")
    ap.add_argument("--out", type=Path, default=RESULTS / "startup.json")
    args = ap.parse_args()
    res: dict = {"machine": machine(), "runs": args.runs}
    print(json.dumps(res["machine"]))
    with tempfile.TemporaryDirectory() as td:
        d = Path(td)
        wav = d / "two.wav"
        write_recording(wav, 4096 / 44100)
        cmd = _cmd(wav)
        contenders = {
            "import jax": ([sys.executable, "-c", "import jax"], _env(ROOT)),
            "vinejax warm": (cmd, _env(ROOT, VINEJAX_CACHE_DIR=str(d / "cache"))),
            "vinejax cold": (cmd, _env(ROOT, VINEJAX_COMPILATION_CACHE="0")),
            "JAX cache only": (
                cmd,
                _env(ROOT, VINEJAX_CACHE_DIR=str(d / "cache"), VINEJAX_LOCALIZER_CACHE="0"),
            ),
        }
        if args.base is not None:
            contenders["base warm"] = (cmd, _env(args.base, VINEJAX_CACHE_DIR=str(d / "bcache")))
            contenders["base cold"] = (cmd, _env(args.base, VINEJAX_COMPILATION_CACHE="0"))
        outputs = {}
        for name, (c, env) in contenders.items():  # fill the caches, keep the outputs
            if name != "import jax":
                p = run_child(c, env, capture_output=True, text=True, check=True)
                outputs[name] = p.stdout
        rows: dict = {k: [] for k in contenders}
        for r in range(args.runs):
            for name, (c, env) in contenders.items():
                rows[name].append(_timed(c, env))
                x = rows[name][-1]
                print(
                    f"  round {r + 1}: {name:13s} {x['wall_s']:5.2f} s wall {x['cpu_s']:5.2f} s"
                    f" cpu  load {x['load']:.1f}"
                )
        floor = statistics.median(v["wall_s"] for v in rows["import jax"])
        floor_cpu = statistics.median(v["cpu_s"] for v in rows["import jax"])
        for name, rs in rows.items():
            wall = statistics.median(v["wall_s"] for v in rs)
            cpu = statistics.median(v["cpu_s"] for v in rs)
            res[name] = {
                "median_wall_s": wall,
                "median_cpu_s": cpu,
                "x_import_jax_wall": wall / floor,
                "x_import_jax_cpu": cpu / floor_cpu,
                "runs": rs,
            }
            print(
                f"{name:13s} median {wall:.2f} s wall ({wall / floor:.2f}x import jax),"
                f" {cpu:.2f} s cpu ({cpu / floor_cpu:.2f}x)"
            )
        res["outputs_identical"] = len(set(outputs.values())) == 1
        res["imports"] = import_report(wav, _env(ROOT, VINEJAX_CACHE_DIR=str(d / "cache")))
        print(
            "outputs identical:",
            res["outputs_identical"],
            " heavy imports:",
            res["imports"]["heavy_imported"],
        )
    res["load_average_at_end"] = list(os.getloadavg())
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
