"""Long recordings (issue 14): `vinejax localize` end to end vs a plain-numpy reference,
batches on every core, peak memory of an hour-long file.

    python benchmarks/bench_long.py                 # 60 s + 10 min + 1 h files, ~5 min
    python benchmarks/bench_long.py --no-hour       # without the 1 h file (1.6 GB on disk)
    python benchmarks/bench_long.py --base /tmp/base  # also the tree in /tmp/base

Every contender runs in a fresh process, as a user runs it, and the contenders of one
file are interleaved round by round (``--runs``, default 3; medians reported), so a
machine whose load changes meanwhile affects them alike:

- ``numpy reference``: this script's ``--numpy-ref`` mode, the plain-numpy SRP-PHAT of
  ``benchmarks/numpy_srp.py`` (rfft, PHAT, pair cross-spectra, irfft, lag table,
  gather, argmax) one frame at a time over the same WAV, grid (3 m at 5 cm, 3600
  points), band (0-3.43 kHz) and frames (2048, hop 2048), printing one JSON line a
  frame like the CLI; its start-up (numpy, the lag table) included.
- ``vinejax warm``: ``python -m vinejax localize REC --mics MICS --json`` with the
  localizer cache and JAX's compilation cache filled by an earlier run.
- ``vinejax warm, gc.freeze exit`` / ``vinejax warm, os._exit``: the same command through
  ``vinejax.cli.main``, then ``gc.freeze()`` and the normal exit / ``os._exit`` after
  flushing stdout and stderr (what a CLI entry point that skips the interpreter's
  final garbage collection / its whole teardown would save).
- ``vinejax cold``: the same with ``VINEJAX_COMPILATION_CACHE=0`` (no cache at all).
- ``base warm`` / ``base cold`` (with ``--base``): the tree in that folder (e.g. ``git
  worktree add /tmp/base HEAD`` before the change), with its own cache folder filled
  by an earlier run / without caches; its output is compared with this tree's.

After the rounds, ``--runs`` more warm runs go through a wrapper that timestamps the
command's stages (imports, inputs, localizer load, frames, JSON rows, interpreter
start and teardown), wall and CPU seconds each (``stages (vinejax warm)``).

The 1 h, 5-channel, 44.1 kHz int16 file (1.59 GB) is localized warm once; the peak
resident memory of that process (``ru_maxrss`` of the child) is reported; the file
is deleted afterwards. ``--engine`` adds the in-process throughput of the compiled
localizer over the 10 min file with 1 and 2 worker threads (``scan`` and ``vmap``).
Results: ``benchmarks/results/issue14/long.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
import wave
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FS = 44100
FRAME = 2048
RESULTS = ROOT / "benchmarks" / "results" / "issue14"


def _mics():
    import numpy as np

    a = np.arange(5) * 2 * np.pi / 5  # the paper's 5-microphone circle, radius 0.2 m
    return np.stack([0.2 * np.cos(a), 0.2 * np.sin(a)], -1)


def write_recording(path: Path, seconds: float, *, block_s: float = 60.0) -> None:
    """A 5-channel int16 WAV of white noise from (0.8, 0.5) m plus sensor noise; longer
    files repeat one ``block_s`` block (memory holds one block)."""
    import numpy as np

    mics = _mics()
    rng = np.random.default_rng(1)
    n = int(min(seconds, block_s) * FS)
    src = mics.mean(axis=0) + np.array([0.8, 0.5])
    d = np.linalg.norm(src - mics, axis=1)
    f = np.fft.rfftfreq(n, 1 / FS)
    s = np.fft.rfft(rng.standard_normal(n))
    x = np.fft.irfft(
        s * np.exp(-2j * np.pi * f * (d / 343.0)[:, None]) * (d.mean() / d)[:, None], n
    )
    x += 0.2 * rng.standard_normal(x.shape)
    block = (x.T * (0.9 / np.abs(x).max()) * 32767).astype("<i2").tobytes()
    total = int(seconds * FS)
    with wave.open(str(path), "wb") as w:
        w.setnchannels(5)
        w.setsampwidth(2)
        w.setframerate(FS)
        done = 0
        while done < total:
            k = min(n, total - done)
            w.writeframes(block[: k * 10])
            done += k
    path.with_name("mics.json").write_text(json.dumps(mics.tolist()))


# --------------------------------------------------------------------------- numpy ref


def numpy_reference(wav: str, mics_json: str) -> None:
    """The plain-numpy localizer over every frame, one at a time (``--numpy-ref``)."""
    import numpy as np

    sys.path.insert(0, str(ROOT / "benchmarks"))
    from numpy_srp import NumpySRP

    mics = np.asarray(json.loads(Path(mics_json).read_text()), np.float64)
    res, extent = 0.05, 3.0
    ax = (np.arange(int(round(extent / res))) + 0.5) * res - extent / 2
    gx, gy = np.meshgrid(ax, ax, indexing="ij")
    grid = np.stack([gx.ravel(), gy.ravel()], -1) + mics.mean(axis=0)
    srp = NumpySRP(mics, grid, FS, FRAME, band=(0.0, 343.0 / (2 * res)))
    out = sys.stdout
    with wave.open(wav, "rb") as w:
        m, n = w.getnchannels(), w.getnframes()
        frames = 1 + (n - FRAME) // FRAME
        for i in range(frames):
            raw = np.frombuffer(w.readframes(FRAME), "<i2").reshape(FRAME, m)
            x = raw.T.astype(np.float32) * np.float32(1 / 32768)
            k = int(srp.localize(x))
            p = grid[k]
            out.write(
                json.dumps(
                    {"frame": i, "t": round(i * FRAME / FS, 6), "position": p.round(4).tolist()}
                )
                + "\n"
            )


# --------------------------------------------------------------------------- runs


def run_child(cmd, env, **kw) -> subprocess.CompletedProcess:
    """``subprocess.run`` in the folder of the tree that ``env``'s ``PYTHONPATH`` names: a
    child's ``sys.path[0]`` is its working folder (``-m`` and ``-c``), which comes before
    ``PYTHONPATH``, so a child started in another checkout (e.g. this script's, run from
    its root) imports that checkout's vinejax, not the tree measured."""
    tree = (env.get("PYTHONPATH") or str(ROOT)).split(os.pathsep)[0]
    return subprocess.run(cmd, env=env, cwd=tree, **kw)


def _timed(cmd, env, stdout=subprocess.DEVNULL) -> dict:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = run_child(cmd, env, stdout=stdout, stderr=subprocess.PIPE, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode:
        raise RuntimeError(f"{' '.join(cmd)} failed: {p.stderr[-2000:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {"wall_s": wall, "cpu_s": cpu, "load": os.getloadavg()[0]}


def _peak_rss(cmd, env) -> dict:
    """Wall and peak RSS (MB) of ``cmd`` in a fresh wrapper (ru_maxrss of its child)."""
    code = (
        "import resource, subprocess, sys, time; t = time.perf_counter();"
        " r = subprocess.run(sys.argv[1:], stdout=subprocess.DEVNULL).returncode;"
        " w = time.perf_counter() - t;"
        " print(r, w, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)"
    )
    p = run_child([sys.executable, "-c", code, *cmd], env, capture_output=True, text=True)
    rc, wall, kb = p.stdout.split()
    if int(rc):
        raise RuntimeError(f"{' '.join(cmd)} failed: {p.stderr[-2000:]}")
    return {"wall_s": float(wall), "peak_rss_mb": int(kb) / 1024, "load": os.getloadavg()[0]}


def _env(tree: Path, **extra) -> dict:
    env = dict(os.environ)
    for k in ("XLA_FLAGS", "VINEJAX_FAST_COMPILE", "JAX_COMPILATION_CACHE_DIR"):
        env.pop(k, None)
    env["PYTHONPATH"] = str(tree)
    env.update(extra)
    return env


def _cli(wav: Path) -> list[str]:
    return [
        sys.executable,
        "-m",
        "vinejax",
        "localize",
        str(wav),
        "--mics",
        str(wav.with_name("mics.json")),
        "--json",
    ]


#: the command as ``vinejax.cli.main`` runs it, then ``os._exit`` once stdout and stderr
#: are flushed: what skipping the interpreter's teardown would save (the garbage
#: collection and module teardown of a process that loaded JAX: ~0.2 s of CPU here),
#: for a CLI entry point that did so
_FAST_EXIT = (
    "import os, sys; from vinejax.cli import main; rc = main(sys.argv[1:]);"
    " sys.stdout.flush(); sys.stderr.flush(); os._exit(rc)"
)
#: the gentler variant: ``gc.freeze()`` after ``main`` (the final collection skips every
#: object alive then; atexit handlers and the normal exit still run)
_FREEZE = (
    "import gc, sys; from vinejax.cli import main; rc = main(sys.argv[1:]);"
    " gc.freeze(); sys.exit(rc)"
)


def compare_file(wav: Path, runs: int, cache: Path, base: Path | None) -> dict:
    warm = _env(ROOT, VINEJAX_CACHE_DIR=str(cache))
    cold = _env(ROOT, VINEJAX_COMPILATION_CACHE="0")
    ref = [sys.executable, __file__, "--numpy-ref", str(wav), str(wav.with_name("mics.json"))]
    out = wav.with_suffix(".vinejax.jsonl")
    with open(out, "w") as fh:  # fills the caches, keeps the output
        _timed(_cli(wav), warm, stdout=fh)
    contenders = {
        "numpy reference": (ref, _env(ROOT)),
        "vinejax warm": (_cli(wav), warm),
        "vinejax warm, gc.freeze exit": ([sys.executable, "-c", _FREEZE, *_cli(wav)[3:]], warm),
        "vinejax warm, os._exit": ([sys.executable, "-c", _FAST_EXIT, *_cli(wav)[3:]], warm),
        "vinejax cold": (_cli(wav), cold),
    }
    if base is not None:
        base_warm = _env(base, VINEJAX_CACHE_DIR=str(cache.with_name("cache-base")))
        _timed(_cli(wav), base_warm)  # fills the base tree's own caches
        contenders["base warm"] = (_cli(wav), base_warm)
        contenders["base cold"] = (_cli(wav), _env(base, VINEJAX_COMPILATION_CACHE="0"))
    rows: dict = {k: [] for k in contenders}
    for r in range(runs):
        for name, (cmd, env) in contenders.items():
            rows[name].append(_timed(cmd, env))
            print(
                f"  {wav.name} round {r + 1}: {name:16s} {rows[name][-1]['wall_s']:6.2f} s wall"
                f" {rows[name][-1]['cpu_s']:6.2f} s cpu  load {rows[name][-1]['load']:.1f}"
            )
    summary = {
        name: {
            "median_wall_s": statistics.median(v["wall_s"] for v in rs),
            "median_cpu_s": statistics.median(v["cpu_s"] for v in rs),
            "runs": rs,
        }
        for name, rs in rows.items()
    }
    np_wall = summary["numpy reference"]["median_wall_s"]
    for name in summary:
        summary[name]["x_numpy_wall"] = np_wall / summary[name]["median_wall_s"]
        summary[name]["x_numpy_cpu"] = (
            summary["numpy reference"]["median_cpu_s"] / summary[name]["median_cpu_s"]
        )
    # the same estimates as the numpy reference (same grid cell) and, with --base, as before
    with open(out) as fh:
        ours = [json.loads(line) for line in fh]
    p = run_child(ref, _env(ROOT), capture_output=True, text=True, check=True)
    theirs = [json.loads(line) for line in p.stdout.splitlines()]
    import numpy as np

    a = np.array([r["position"] for r in ours])
    b = np.array([r["position"] for r in theirs])
    summary["frames"] = len(ours)
    summary["max_position_difference_vs_numpy_m"] = float(np.abs(a - b).max())
    summary["frames_within_one_cell_of_numpy"] = int(
        np.sum(np.abs(a - b).max(axis=1) <= 0.05 + 1e-4)
    )
    if base is not None:
        p = run_child(
            _cli(wav),
            _env(base, VINEJAX_COMPILATION_CACHE="0"),
            capture_output=True,
            text=True,
            check=True,
        )
        summary["output_identical_to_base"] = p.stdout == out.read_text()
    out.unlink()
    return summary


_STAGES = """
import json, os, sys, time
t0, c0 = time.perf_counter(), time.process_time()
marks = []

def mark(name):
    marks.append((name, time.perf_counter() - t0, time.process_time() - c0))

import vinejax.cli as cli
from vinejax.commands import localize as L

def timed(mod, name, label):
    f = getattr(mod, name)

    def g(*a, **k):
        r = f(*a, **k)
        mark(label)
        return r

    setattr(mod, name, g)

def starting(mod, name, label):
    f = getattr(mod, name)

    def g(*a, **k):
        mark(label)
        return f(*a, **k)

    setattr(mod, name, g)

read_wav = L._read_wav

def after_read(*a):
    r = read_wav(*a)
    import vinejax.localizer_cache as LC
    import vinejax.pipeline as P  # JAX is loaded by now: no XLA flag changes

    starting(P, "compiled_localizer", "inputs: WAV header, pipeline import, grid, checks")
    timed(P, "compiled_localizer", "localizer: cache key, load, run-once check")
    timed(P, "run_localizer", "frames: read + localize on the worker threads")
    return r

L._read_wav = after_read
timed(L, "_load_mics", "imports: jax, numpy, vinejax (geometry loads JAX)")
starting(L, "print_frames", "results to rows (gaps, reasons)")
timed(L, "print_frames", "JSON rows written")
mark("python start-up, vinejax.cli, argparse")
sys.argv = ["vinejax", *sys.argv[1:]]
rc = cli.main()
sys.stdout.flush()
mark("exit")
print("STAGES " + json.dumps(marks), file=sys.stderr)
sys.exit(rc)
"""


def stages(wav: Path, env: dict, runs: int) -> dict:
    """Where the time of a warm ``vinejax localize`` of ``wav`` goes: wall and CPU seconds
    per stage (the command run through a wrapper that timestamps its steps; the
    interpreter's own start before the wrapper runs is the rest of the child's total);
    the medians of ``runs`` runs per stage."""
    rows: dict = {}
    totals = []
    for _ in range(runs):
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        p = run_child(
            [sys.executable, "-c", _STAGES, *_cli(wav)[3:]],
            env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        wall = time.perf_counter() - t0
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        if p.returncode:
            raise RuntimeError(f"stages run failed: {p.stderr[-2000:]}")
        cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
        line = [x for x in p.stderr.splitlines() if x.startswith("STAGES ")][-1]
        marks = json.loads(line[len("STAGES ") :])
        prev_w = prev_c = 0.0
        for name, w, c in marks:
            rows.setdefault(name, []).append((w - prev_w, c - prev_c))
            prev_w, prev_c = w, c
        rows.setdefault("interpreter start before the wrapper, exit", []).append(
            (wall - prev_w, cpu - prev_c)
        )
        totals.append((wall, cpu, os.getloadavg()[0]))
    out = {
        name: {
            "wall_s": statistics.median(v[0] for v in vs),
            "cpu_s": statistics.median(v[1] for v in vs),
        }
        for name, vs in rows.items()
    }
    out["total"] = {
        "wall_s": statistics.median(t[0] for t in totals),
        "cpu_s": statistics.median(t[1] for t in totals),
        "load": [t[2] for t in totals],
    }
    for name, v in out.items():
        print(f"    {name:55s} {v['wall_s']:6.3f} s wall {v['cpu_s']:6.3f} s cpu")
    return out


def engine(wav: Path) -> dict:
    """Compiled-localizer throughput in this process over ``wav``: 1 vs 2 worker threads."""
    sys.path.insert(0, str(ROOT))
    import numpy as np

    from vinejax import grids, pipeline, srp
    from vinejax.wavio import open_wav

    mics = _mics().astype(np.float32)
    grid = grids.default_grid(mics, "near")
    out = {}
    with open_wav(wav) as w:
        starts = np.arange(1 + (w.frames - FRAME) // FRAME) * FRAME
        x = np.asarray(w.head(FRAME * 2048))  # in memory: reading excluded
        st = starts[starts <= x.shape[1] - FRAME]
        for batching in ("scan", "vmap"):
            loc = pipeline.compiled_localizer(
                mics, grid, FS, srp.LocalizerConfig(), frame_len=FRAME, batching=batching, batch=256
            )
            ref = None
            for workers in (1, 2, 1, 2):
                t0, c0 = time.perf_counter(), time.process_time()
                r = pipeline.run_localizer(loc, x, st, FRAME, batch=256, workers=workers)
                wall, cpu = time.perf_counter() - t0, time.process_time() - c0
                ref = r if ref is None else ref
                same = all(np.array_equal(a, b) for a, b in zip(ref, r, strict=True))
                key = f"{batching}, {workers} worker(s)"
                best = out.get(key, {}).get("frames_per_s", 0)
                out[key] = {
                    "frames_per_s": max(best, st.size / wall),
                    "cpu_us_per_frame": 1e6 * cpu / st.size,
                    "identical_to_1_worker": same,
                }
                print(f"  engine {key}: {st.size / wall:,.0f} frames/s, identical {same}")
    return out


_DEVICES = """
import json, sys, time
import numpy as np
import jax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
sys.path.insert(0, sys.argv[1])
from vinejax import grids, srp
from bench_long import _mics
mics = _mics().astype(np.float32)
grid = grids.default_grid(mics, "near")
run = srp.make_localizer(mics, grid, 44100.0, frame_len=2048, batching="vmap").jitted
mesh = Mesh(np.array(jax.devices()), ("d",))
shard = NamedSharding(mesh, P("d"))
b = 256 * len(jax.devices())
f = jax.jit(lambda x: tuple(run(x))[:5], in_shardings=shard).lower(
    jax.ShapeDtypeStruct((b, 5, 2048), np.float32)).compile()
x = np.random.default_rng(0).standard_normal((b, 5, 2048)).astype(np.float32)
jax.block_until_ready(f(x))
best = 0.0
for _ in range(3):
    t = time.perf_counter()
    for _ in range(8):
        r = [np.asarray(v) for v in f(x)]
    best = max(best, 8 * b / (time.perf_counter() - t))
print(json.dumps({"devices": len(jax.devices()), "frames_per_s": best}))
"""


def devices() -> dict:
    """The alternative to threads: 2 XLA host devices, one sharded call of 2 x 256 frames."""
    env = _env(ROOT, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    env["PYTHONPATH"] = f"{ROOT}{os.pathsep}{ROOT / 'benchmarks'}"
    p = run_child([sys.executable, "-c", _DEVICES, str(ROOT)], env, capture_output=True, text=True)
    if p.returncode:
        return {"error": p.stderr[-1000:]}
    out = json.loads(p.stdout.splitlines()[-1])
    print(f"  engine, 2 host devices (one sharded call): {out['frames_per_s']:,.0f} frames/s")
    return out


def machine() -> dict:
    model = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu_model": model,
        "cores": len(os.sched_getaffinity(0)),
        "python": platform.python_version(),
        "load_average_at_start": list(os.getloadavg()),
        "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--numpy-ref", nargs=2, metavar=("WAV", "MICS"), help=argparse.SUPPRESS)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--no-hour", action="store_true")
    ap.add_argument("--no-ten", action="store_true", help="skip the 10 min file")
    ap.add_argument("--engine", action="store_true")
    ap.add_argument("--base", type=Path, help="tree of the previous version (cold runs)")
    ap.add_argument("--out", type=Path, default=RESULTS / "long.json")
    args = ap.parse_args()
    if args.numpy_ref:
        numpy_reference(*args.numpy_ref)
        return
    res: dict = {"machine": machine(), "runs": args.runs}
    print(json.dumps(res["machine"]))
    with tempfile.TemporaryDirectory() as td:
        d = Path(td)
        cache = d / "cache"
        files = [("60 s", 60.0)] + ([] if args.no_ten else [("10 min", 600.0)])
        for label, seconds in files:
            sub = d / label.replace(" ", "")
            sub.mkdir()
            wav = sub / "rec.wav"
            write_recording(wav, seconds)
            res[label] = compare_file(wav, args.runs, cache, args.base)
            print(f"  {label}: stages of a warm run (median of {args.runs})")
            res[label]["stages (vinejax warm)"] = stages(
                wav, _env(ROOT, VINEJAX_CACHE_DIR=str(cache)), args.runs
            )
            s = res[label]
            print(
                f"{label}: "
                + ", ".join(
                    f"{k} {v['median_wall_s']:.2f} s ({v['x_numpy_wall']:.2f}x numpy)"
                    for k, v in s.items()
                    if isinstance(v, dict) and "x_numpy_wall" in v
                )
            )
            if args.engine and label == "10 min":
                res["engine"] = engine(wav)
                res["engine"]["vmap, 2 host devices"] = devices()
            wav.unlink()
        if not args.no_hour:
            sub = d / "1h"
            sub.mkdir()
            wav = sub / "rec.wav"
            write_recording(wav, 3600.0)
            env = _env(ROOT, VINEJAX_CACHE_DIR=str(cache))
            res["1 h"] = {"file_mb": wav.stat().st_size / 2**20, **_peak_rss(_cli(wav), env)}
            print(f"1 h: {res['1 h']}")
            wav.unlink()
    res["load_average_at_end"] = list(os.getloadavg())
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
