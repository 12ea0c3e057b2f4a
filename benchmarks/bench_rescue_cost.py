"""Issue 15's cost budget: the rescue options add at most 30 % to `vinejax localize`.

A 60 s recording of the paper's 5-microphone circle (44.1 kHz; an espeak-ng speech source
at 1 m, azimuth 120 degrees, 0 dB SNR in diffuse noise: :func:`vinejax.simulate.
simulate_signals` with :func:`vinejax.rescue.scenes.speech_signal`) is localized by whole
`vinejax localize` commands (subprocesses, wall time), alternating:

* ``plain``: ``vinejax localize REC60.wav --mics M.json --json``;
* each option alone: ``detect`` (``--false-alarm 0.01``), ``integrate`` (``--integrate
  2``), ``sources`` (``--integrate 2 --sources 2``), ``track`` (``--track``), ``listen``
  (``--listen OUT.wav``: aimed at the whole recording's accumulated estimate);
* ``all``: ``--integrate 2 --sources 2 --track --listen OUT.wav`` (the beamformer aimed
  at the windows' estimates: a moving target, block by block);
* ``all_figure``: ``all`` with ``--figure OUT.png`` as well (matplotlib; the budget is
  about the options' computation, the figure is reported beside it).

Python's bytecode: the machine this runs on sets ``PYTHONDONTWRITEBYTECODE=1``, so every
command would compile every vinejax module from source (~5 ms per 1000 lines, more for
the rescue options, which import more modules); an installed package runs from cached
bytecode. The commands run with it (a private ``PYTHONPYCACHEPREFIX`` folder, filled by
the warm-up runs); ``--no-bytecode`` keeps the environment's setting.

Caches are warm, as a user's second run finds them (this is what the budget is about):
one untimed run of each variant first fills the compiled-localizer cache (compiled
executables of ``vinejax localize``'s localizer and the rescue engine's passes, and
JAX's persistent compilation cache) and the detector-calibration cache (the detector's
first calibration for a geometry simulates 90 s of noise: ~10-20 s once per geometry,
then read from disk). Both caches live in a private temporary folder
(``VINEJAX_CACHE_DIR``, ``VINEJAX_DETECTOR_CACHE``), so the run neither uses nor
changes the user's. The figure is the median of ``--repeat`` runs of each variant
(default 3), and the ratio is median(variant) / median(plain); each run's CPU time
(user + system of the command, all its threads) is recorded too, with its median ratio:
on a machine that others load the wall time of a run varies ~2x, its CPU time ~10 %.

Run: ``python benchmarks/bench_rescue_cost.py`` (writes
``benchmarks/results/rescue/cost.md`` and ``cost.json``; ``--no-write`` only prints;
``--only all,plain`` runs some variants; the load average is recorded before and after
every run).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
import wave
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "benchmarks" / "results" / "rescue"
FS = 44100
BUDGET = 1.3


def write_recording(folder: Path, seconds: float = 60.0, seed: int = 4242) -> tuple[Path, Path]:
    """``rec60.wav`` (16-bit, 5 channels) and ``mics.json`` in ``folder``."""
    import jax

    from vinejax import simulate
    from vinejax.rescue import scenes

    n = int(round(seconds * FS))
    mics = scenes.paper_circle()
    src = np.asarray(scenes.ring_point(1.0, 120.0))
    sig, _ = scenes.speech_signal(n, FS, np.random.default_rng(seed))
    x = simulate.simulate_signals(jax.random.key(seed), mics, src, FS, n, snr_db=0.0, signal=sig)
    x = np.asarray(x, np.float64)
    q = np.round(x.T / (1.1 * np.max(np.abs(x))) * 32767).astype("<i2")
    wav = folder / "rec60.wav"
    with wave.open(str(wav), "wb") as w:
        w.setnchannels(mics.shape[0])
        w.setsampwidth(2)
        w.setframerate(FS)
        w.writeframes(q.tobytes())
    mf = folder / "mics.json"
    mf.write_text(json.dumps(mics.tolist()))
    return wav, mf


def _env(env: dict[str, str]) -> dict[str, str]:
    """The environment of a command: ours plus ``env`` (a value None removes a name)."""
    out = {**os.environ, **{k: v for k, v in env.items() if v is not None}}
    for k, v in env.items():
        if v is None:
            out.pop(k, None)
    return out


def run_cli(argv: list[str], env: dict[str, str], cwd: Path = ROOT) -> tuple[float, float]:
    """``(wall s, CPU s)`` of ``python -m vinejax localize ARGV`` run in the source tree
    ``cwd`` (``python -m`` imports the package from there); raises on a failed run. The
    CPU time (user + system, every thread of the command) is the steadier figure on a
    machine that others load: it grows much less than the wall time does."""
    import resource

    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    p = subprocess.run(
        [sys.executable, "-m", "vinejax", "localize", *argv],
        capture_output=True,
        text=True,
        cwd=cwd,
        env=_env(env),
    )
    dt = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    if p.returncode != 0:
        raise RuntimeError(
            f"vinejax localize {' '.join(argv)}: exit {p.returncode}: {p.stderr[-600:]}"
        )
    return dt, cpu


#: the stages of a run (function name in vinejax -> label), for the breakdown
STAGES = {
    ("cli.py", "main"): "whole command (in the process)",
    ("localize.py", "_load_mics"): "reading the microphones (imports JAX)",
    ("pipeline.py", "localize"): "per-frame localize (plain only)",
    ("localize_rescue.py", "run"): "rescue layer, all of it",
    ("localize_rescue.py", "cached_detector"): "  detector (calibration read from disk)",
    ("engine.py", "make_engine"): "  evidence engine (lag table, checks)",
    ("evidence.py", "frame_evidence"): "  evidence pass (replaces localize)",
    ("evidence.py", "integrate"): "  --integrate windows (estimate + bootstrap region)",
    # the windows' sources run on worker threads, which cProfile does not see: the
    # stage is timed from the main thread, which waits for them
    ("localize_rescue.py", "_windows"): "  --integrate / --sources windows, all (every core)",
    ("track.py", "update"): "  --track updates",
    ("localize_rescue.py", "_listen"): "  --listen (delay-and-sum + WAV)",
    ("listen.py", "delay_and_sum"): "    of which delay-and-sum",
    ("localize_rescue.py", "_figure"): "  --figure",
}


def breakdown(argv: list[str], env: dict[str, str], folder: Path) -> dict[str, float]:
    """Cumulative seconds per stage of one (warm) run under cProfile (inflated by the
    profiler, ~10 %: a guide to where the time goes, not a timing)."""
    import pstats

    prof = folder / "run.prof"
    p = subprocess.run(
        [sys.executable, "-m", "cProfile", "-o", str(prof), "-m", "vinejax", "localize", *argv],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=_env(env),
    )
    if p.returncode != 0:
        raise RuntimeError(f"profiled run failed: {p.stderr[-600:]}")
    st = pstats.Stats(str(prof)).stats  # {(file, line, name): (cc, nc, tt, ct, callers)}
    out: dict[str, float] = {}
    for (fname, _, func), (_, _, _, ct, _) in st.items():
        for (tail, name), label in STAGES.items():
            if func == name and fname.endswith("/" + tail):
                out[label] = out.get(label, 0.0) + ct
    return {label: round(out[label], 3) for label in STAGES.values() if label in out}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="timed runs per variant (default 3)")
    ap.add_argument("--seconds", type=float, default=60.0, help="recording length (s)")
    ap.add_argument("--no-figure", action="store_true", help="skip the --figure variant")
    ap.add_argument("--only", default=None, help="comma-separated variants (plain is always run)")
    ap.add_argument(
        "--no-bytecode",
        action="store_true",
        help="keep the environment's PYTHONDONTWRITEBYTECODE (every run compiles the source)",
    )
    ap.add_argument(
        "--baseline",
        type=Path,
        default=None,
        help="a source tree of the code before (e.g. `git archive REV | tar -x -C DIR`): every"
        " variant is run in it too, alternating with this tree's runs (own caches)",
    )
    ap.add_argument("--no-write", action="store_true", help="print only")
    args = ap.parse_args(argv)
    if str(ROOT) not in sys.path:  # this tree's vinejax, not an installed copy
        sys.path.insert(0, str(ROOT))

    load_start = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        wav, mics = write_recording(folder, args.seconds)
        env: dict = {
            "VINEJAX_CACHE_DIR": str(folder / "cache"),
            "VINEJAX_DETECTOR_CACHE": str(folder / "detectors"),
        }
        if not args.no_bytecode:  # as an installed package runs: from cached bytecode
            env.update(PYTHONDONTWRITEBYTECODE=None, PYTHONPYCACHEPREFIX=str(folder / "pyc"))
        base = [str(wav), "--mics", str(mics), "--json"]
        rescue = ["--integrate", "2", "--sources", "2", "--track"]
        variants = {
            "plain": base,
            "detect": [*base, "--false-alarm", "0.01"],
            "integrate": [*base, "--integrate", "2"],
            "sources": [*base, "--integrate", "2", "--sources", "2"],
            "track": [*base, "--track"],
            "listen": [*base, "--listen", str(folder / "alone.wav")],
            "all": [*base, *rescue, "--listen", str(folder / "out.wav")],
        }
        if not args.no_figure:
            variants["all_figure"] = [
                *variants["all"], "--figure", str(folder / "out.png")
            ]  # fmt: skip
        if args.only:
            keep = {"plain", *args.only.split(",")}
            variants = {k: v for k, v in variants.items() if k in keep}
        trees = {"": (ROOT, env)}
        if args.baseline is not None:  # the code before, with caches of its own
            benv = {
                **env,
                "VINEJAX_CACHE_DIR": str(folder / "base_cache"),
                "VINEJAX_DETECTOR_CACHE": str(folder / "base_detectors"),
            }
            trees["base "] = (args.baseline.resolve(), benv)
        runs = {p + k: (v, e, d) for k, v in variants.items() for p, (d, e) in trees.items()}
        warm = {k: run_cli(*r)[0] for k, r in runs.items()}  # fills the caches
        print("warm-up (cold caches):", {k: round(v, 2) for k, v in warm.items()}, flush=True)
        times: dict[str, list[float]] = {k: [] for k in runs}
        cpus: dict[str, list[float]] = {k: [] for k in runs}
        loads: list[float] = []
        for _ in range(args.repeat):  # alternating: a load drift hits every variant alike
            for k, r in runs.items():
                loads.append(os.getloadavg()[0])
                wall, cpu = run_cli(*r)
                times[k].append(wall)
                cpus[k].append(cpu)
                print(f"  {k}: {wall:.2f} s (CPU {cpu:.2f} s)", flush=True)
        loads.append(os.getloadavg()[0])
        parts = {k: breakdown(variants[k], env, folder) for k in ("plain", "all") if k in variants}
    load_end = os.getloadavg()
    med = {k: statistics.median(v) for k, v in times.items()}
    ratio = {k: med[k] / med[("base plain" if k.startswith("base ") else "plain")] for k in med}
    # the fastest run: the least disturbed by a loaded machine's other work
    best = {k: min(v) for k, v in times.items()}
    ratio_min = {
        k: best[k] / best[("base plain" if k.startswith("base ") else "plain")] for k in best
    }
    cpu_med = {k: statistics.median(v) for k, v in cpus.items()}
    ratio_cpu = {
        k: cpu_med[k] / cpu_med[("base plain" if k.startswith("base ") else "plain")]
        for k in cpu_med
    }
    head = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=ROOT
    ).stdout.strip()
    dirty = subprocess.run(
        ["git", "status", "--short", "--", "vinejax"], capture_output=True, text=True, cwd=ROOT
    ).stdout.split("\n")
    res = {
        "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "git_head": head,
        "git_dirty_vinejax": [d for d in dirty if d],
        "cpu_count": os.cpu_count(),
        "loadavg_start": [round(v, 2) for v in load_start],
        "loadavg_end": [round(v, 2) for v in load_end],
        "loadavg_1min_per_run": [round(v, 2) for v in loads],
        "bytecode": not args.no_bytecode,
        "seconds_of_audio": args.seconds,
        "repeat": args.repeat,
        "commands": {k: "vinejax localize " + " ".join(v) for k, v in variants.items()},
        "baseline_tree": None if args.baseline is None else str(args.baseline),
        "warmup_s": warm,
        "runs_s": times,
        "median_s": med,
        "ratio_to_plain": ratio,
        "min_s": best,
        "ratio_of_min_to_plain": ratio_min,
        "cpu_s": cpus,
        "cpu_median_s": cpu_med,
        "cpu_ratio_to_plain": ratio_cpu,
        "budget": BUDGET,
        "breakdown_s": parts,
    }
    lines = [
        "# Cost of the rescue options (issue 15: at most 1.3x plain `vinejax localize`)",
        "",
        f"`python benchmarks/bench_rescue_cost.py` at {res['date_utc']}, HEAD {head}"
        + (f" + uncommitted {res['git_dirty_vinejax']}" if res["git_dirty_vinejax"] else "")
        + f"; {os.cpu_count()} CPUs, load average (1, 5, 15 min) {res['loadavg_start']} at"
        f" the start and {res['loadavg_end']} at the end (a shared machine: absolute times"
        " are inflated; the variants alternate, so the ratios are fairer).",
        "",
        f"{args.seconds:g} s recording, paper circle (5 mics), speech at 1 m, 0 dB diffuse noise,"
        " 44.1 kHz; caches warm (compiled executables, JAX compilation cache, detector"
        " calibration: the first run of a geometry calibrates for ~10-20 s once, not counted);"
        + (
            " Python from cached bytecode (a private PYTHONPYCACHEPREFIX)."
            if res["bytecode"]
            else " PYTHONDONTWRITEBYTECODE as set (every run compiles the source)."
        )
        + f" 1-min load before each run: {min(loads):.1f}-{max(loads):.1f}.",
        "",
        "| variant | command | runs (s) | median (s) | ratio to plain | min (s) | ratio of min"
        " | CPU median (s) | CPU ratio |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name in times:
        k = name.removeprefix("base ")
        cmd = res["commands"][k].replace(str(ROOT) + "/", "").replace(tmp, "TMP")
        cell = ", ".join(f"{t:.2f}" for t in times[name])
        lines.append(
            f"| {name} | `{cmd}` | {cell} | {med[name]:.2f} | {ratio[name]:.2f}x"
            f" | {best[name]:.2f} | {ratio_min[name]:.2f}x | {cpu_med[name]:.2f}"
            f" | {ratio_cpu[name]:.2f}x |"
        )
    options = {k: r for k, r in ratio.items() if k != "all_figure" and not k.startswith("base ")}
    ok = all(r <= BUDGET for r in options.values())
    options_min = {k: ratio_min[k] for k in options}
    options_cpu = {k: ratio_cpu[k] for k in options}
    lines += [
        "",
        f"Budget {BUDGET}x for the options (every variant but all_figure), by the medians:"
        f" {'met' if ok else 'NOT met'} (worst {max(options.values()):.2f}x); by the fastest"
        f" runs: worst {max(options_min.values()):.2f}x ({max(options_min, key=options_min.get)});"
        f" by the CPU medians: worst {max(options_cpu.values()):.2f}x"
        f" ({max(options_cpu, key=options_cpu.get)})."
        + (
            f" With --figure (matplotlib) {ratio['all_figure']:.2f}x."
            if "all_figure" in ratio
            else ""
        ),
        "Warm-up runs (cold caches, not counted): "
        + ", ".join(f"{k} {v:.1f} s" for k, v in warm.items()),
        "",
    ]
    lines += [
        "Where the time goes (one warm run of each under cProfile, cumulative seconds;"
        " the profiler inflates them ~10 %):",
        "",
        "| stage | plain (s) | all (s) |",
        "|---|---|---|",
    ]
    for label in STAGES.values():
        a, b = parts.get("plain", {}).get(label), parts.get("all", {}).get(label)
        if a is None and b is None:
            continue
        fa = "" if a is None else f"{a:.2f}"
        fb = "" if b is None else f"{b:.2f}"
        lines.append(f"| {label.strip()} | {fa} | {fb} |")
    lines.append("")
    text = "\n".join(lines)
    print(text)
    if not args.no_write:
        OUT.mkdir(parents=True, exist_ok=True)
        (OUT / "cost.md").write_text(text)
        (OUT / "cost.json").write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
