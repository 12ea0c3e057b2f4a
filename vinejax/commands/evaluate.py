"""``vinejax evaluate DIR``: localize a recording and score it against ground truth.

Like the paper's eversion demonstration (Sec. V, Fig. 10): the continuous
recording is segmented at its eversion events (microphone k cleared the tail);
each stage is localized with the microphones deployed so far, frame by frame
(2048 samples, never across a gap), and its errors against the ground-truth
source are summarized (n, mean, std, median, RMSE). Writes
``evaluation.json`` and ``evaluation.png`` (estimates per stage on the array
plan, and a bar chart of mean +- std error per stage with n).

Ground truth, first found wins: a motion-capture CSV (``--mocap`` with
``--mic-markers`` and ``--source-marker``), ``--mics`` / ``--source`` on the
command line, or the ``mics`` / ``source`` stored in the sidecar (the
emulator stores both).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dir", help="recording directory (vinejax record --out)")
    g = p.add_argument_group("ground truth")
    g.add_argument("--mocap", metavar="CSV", help="motion-capture export (long or wide layout)")
    g.add_argument("--mic-markers", help="marker id of each channel, comma separated")
    g.add_argument("--source-marker", help="marker id of the source")
    g.add_argument("--units", default="mm", help="mocap units: m, cm, mm, in (mm)")
    g.add_argument("--axes", default="x,y,z", help="mocap axes to output axes, e.g. x,-z,y")
    g.add_argument("--id-column", default="marker", help="mocap marker-id column (long layout)")
    g.add_argument("--cond-column", default=None, help="mocap confidence column (optional)")
    g.add_argument("--mics", metavar="FILE", help="microphone positions JSON (metres)")
    g.add_argument("--source", type=float, nargs="+", metavar="X", help="source X Y [Z], m")
    s = p.add_argument_group("segmentation and localization")
    s.add_argument("--events", metavar="FILE", help="eversion events mic,time_s (adds to sidecar)")
    s.add_argument(
        "--initial-mics",
        default="",
        help="channels deployed before the first event, comma separated (default none)",
    )
    s.add_argument("--min-mics", type=int, default=2, help="skip stages with fewer mics (2)")
    s.add_argument("--field", choices=["near", "far"], default="near")
    s.add_argument("--dims", type=int, choices=[2, 3], default=2, help="localize in 2-D or 3-D")
    s.add_argument("--frame", type=int, default=2048, help="samples per frame (2048)")
    s.add_argument("--hop", type=int, default=None, help="samples between frames (frame)")
    s.add_argument("--extent", type=float, default=3.0, help="near grid side, m (3)")
    s.add_argument("--resolution", type=float, default=0.05, help="near grid cell, m (0.05)")
    s.add_argument("--method", choices=["fast", "exact"], default="fast")
    p.add_argument("--out", default=None, help="output directory (default DIR)")
    p.add_argument("--no-plot", action="store_true", help="skip the figure")


def stages_from_events(
    events: list[dict], n_channels: int, n_frames: int, initial: list[int]
) -> list[dict]:
    """Contiguous stages ``{start, end, mics}`` (WAV samples) from eversion events.

    Stage i starts at event i and holds every microphone everted so far (plus
    ``initial``); with no events there is one stage with all channels.
    """
    evs = sorted(events, key=lambda e: e["wav_sample"])
    if not evs:
        return [{"start": 0, "end": n_frames, "mics": list(range(n_channels))}]
    out, cur = [], list(dict.fromkeys(initial))
    if cur:
        out.append({"start": 0, "end": evs[0]["wav_sample"], "mics": list(cur)})
    for i, e in enumerate(evs):
        if e["mic"] not in cur:
            cur.append(int(e["mic"]))
        end = evs[i + 1]["wav_sample"] if i + 1 < len(evs) else n_frames
        out.append({"start": int(e["wav_sample"]), "end": int(end), "mics": list(cur)})
    return [s for s in out if s["end"] > s["start"]]


def frame_starts(segments: list[dict], start: int, end: int, frame: int, hop: int) -> np.ndarray:
    """WAV positions of frames inside [start, end) that do not cross a segment boundary."""
    out = []
    for seg in segments:
        lo = max(start, seg["wav_start"])
        hi = min(end, seg["wav_start"] + seg["n"])
        if hi - lo >= frame:
            out.append(np.arange(lo, hi - frame + 1, hop))
    return np.concatenate(out).astype(np.int64) if out else np.zeros(0, np.int64)


def _ground_truth(args, meta, n_channels):
    from vinejax.cli import CommandError

    if args.mocap:
        from vinejax.hw.mocap import ground_truth, load_mocap_csv

        if not args.mic_markers or not args.source_marker:
            raise CommandError("--mocap needs --mic-markers (one per channel) and --source-marker")
        try:
            markers = load_mocap_csv(
                args.mocap,
                id_column=args.id_column,
                cond_column=args.cond_column,
                units=args.units,
                axes=args.axes,
            )
            ids = [m.strip() for m in args.mic_markers.split(",")]
            mics, src = ground_truth(markers, ids, args.source_marker.strip(), dims=3)
        except (OSError, ValueError) as exc:
            raise CommandError(str(exc)) from None
        origin = "mocap"
    else:
        mics = meta.get("mics")
        if args.mics:
            from vinejax.geometry import load_mics

            try:
                mics = load_mics(args.mics)
            except (OSError, ValueError) as exc:
                raise CommandError(f"--mics: {exc}") from None
        src = args.source if args.source is not None else meta.get("source")
        if src is None:
            src = meta.get("device_info", {}).get("source")
        if mics is None:
            mics = meta.get("device_info", {}).get("mics")
        if mics is None or src is None:
            raise CommandError(
                "no ground truth: give --mocap CSV --mic-markers ... --source-marker S, or "
                "--mics FILE and --source X Y (the sidecar holds neither)"
            )
        mics, src = np.asarray(mics, float), np.asarray(src, float)
        origin = "arguments/sidecar"
    if mics.shape[0] != n_channels:
        raise CommandError(
            f"ground truth has {mics.shape[0]} microphones but the recording {n_channels} channels"
        )
    return mics, src, origin


def evaluate(
    signals: np.ndarray,
    fs: float,
    meta: dict,
    mics: np.ndarray,
    source: np.ndarray,
    *,
    field: str = "near",
    dims: int = 2,
    frame: int = 2048,
    hop: int | None = None,
    initial: list[int] | None = None,
    min_mics: int = 2,
    extent: float = 3.0,
    resolution: float = 0.05,
    method: str = "fast",
    batch: int = 64,
) -> dict:
    """Per-stage localization errors of a recording.

    Args:
        signals: (M, T) float samples; ``meta`` its sidecar (segments, eversion events).
        mics: (M, >=dims) true microphone positions (m); source: (>=dims,) source (m).
        field: "near" (position error, m) or "far" (azimuth error from the stage's
            array centre, degrees).

    Returns:
        ``{"stages": [...], ...}``; each stage has ``mics``, ``start_s``, ``end_s``,
        the ``summarize`` statistics, and ``estimates`` (n, dims).
    """
    from vinejax import grids
    from vinejax.metrics import azimuth_error, position_error, summarize
    from vinejax.srp import make_localizer

    hop = frame if hop is None else hop
    M, T = signals.shape
    mics = np.asarray(mics, float)[:, :dims]
    source = np.asarray(source, float)[:dims]
    segments = meta.get("segments") or [{"wav_start": 0, "sample_index": 0, "n": T}]
    stages = stages_from_events(meta.get("eversion_events", []), M, T, initial or [])
    center = mics.mean(axis=0)
    if field == "near":
        grid = (grids.near_grid_2d if dims == 2 else grids.near_grid_3d)(extent, resolution, center)
    else:
        grid = grids.azimuth_grid(1.0) if dims == 2 else grids.sphere_grid(2000)
    out = []
    for st in stages:
        sub = sorted(st["mics"])
        rec = {
            "mics": sub,
            "n_mics": len(sub),
            "start_s": st["start"] / fs,
            "end_s": st["end"] / fs,
            "frames": 0,
        }
        starts = frame_starts(segments, st["start"], st["end"], frame, hop)
        rec["frames"] = int(starts.size)
        if len(sub) < min_mics or starts.size == 0:
            rec.update(summarize(np.zeros(0)), skipped=True, estimates=[])
            out.append(rec)
            continue
        loc = make_localizer(mics[sub], grid, fs, frame_len=frame, field=field, method=method)
        b = min(batch, 1 << int(np.ceil(np.log2(starts.size))))  # few distinct shapes
        ests, valid = [], []
        for i in range(0, starts.size, b):
            s = starts[i : i + b]
            x = np.zeros((b, len(sub), frame), np.float32)  # fixed shape: one compile
            for j, p in enumerate(s):
                x[j] = signals[sub, p : p + frame]
            e = loc(x)
            ests.append(np.asarray(e.estimate)[: s.size])
            valid.append(np.asarray(e.valid)[: s.size])
        est, ok = np.concatenate(ests), np.concatenate(valid)
        if field == "near":
            err, scale, unit = position_error(est, source[None, :]), 1.0, "m"
        else:
            c = mics[sub].mean(axis=0)
            u = (source - c) / np.linalg.norm(source - c)
            err, scale, unit = azimuth_error(est, u[None, :]), 180.0 / math.pi, "deg"
        rec.update(summarize(np.asarray(err), scale=scale, valid=ok), unit=unit, skipped=False)
        rec["estimates"] = est[ok].tolist()
        out.append(rec)
    return {
        "field": field,
        "dims": dims,
        "frame": frame,
        "hop": hop,
        "fs": fs,
        "grid_points": int(grid.shape[0]),
        "mics": mics.tolist(),
        "source": source.tolist(),
        "stages": out,
    }


def plot(result: dict, path: Path) -> None:
    """Fig. 10-like figure: estimates per stage on the plan, bars of mean +- std with n."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    stages = [s for s in result["stages"] if not s["skipped"]]
    mics, src = np.asarray(result["mics"]), np.asarray(result["source"])
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(11, 4.6))
    colors = plt.cm.viridis(np.linspace(0.1, 0.9, max(len(stages), 1)))
    for s, col in zip(stages, colors, strict=False):
        e = np.asarray(s["estimates"]).reshape(-1, mics.shape[1])
        if result["field"] == "far":
            e = mics.mean(axis=0)[None, :2] + e[:, :2] * np.linalg.norm(src - mics.mean(0))
        ax0.scatter(e[:, 0], e[:, 1], s=6, color=col, alpha=0.5, label=f"{s['n_mics']} mics")
    ax0.scatter(mics[:, 0], mics[:, 1], marker="s", color="k", label="microphones")
    for i, m in enumerate(mics):
        ax0.annotate(str(i), m[:2], xytext=(4, 4), textcoords="offset points")
    if result["field"] == "near":
        ax0.scatter(*src[:2], marker="*", s=200, color="r", label="source")
    ax0.set_aspect("equal")
    ax0.set_xlabel("x (m)")
    ax0.set_ylabel("y (m)")
    ax0.set_title("estimates per deployment stage")
    ax0.legend(fontsize=7, loc="best")
    x = np.arange(len(stages))
    mean = [s["mean"] for s in stages]
    std = [s["std"] for s in stages]
    ax1.bar(x, mean, yerr=std, capsize=4, color=colors[: len(stages)])
    for i, s in enumerate(stages):
        ax1.annotate(
            f"n={s['n']}\n{s['mean']:.3f}", (i, s["mean"]), ha="center", va="bottom", fontsize=8,
            xytext=(0, 3), textcoords="offset points",
        )  # fmt: skip
    ax1.set_xticks(x, [f"{s['n_mics']} mics" for s in stages])
    unit = stages[0]["unit"] if stages else ""
    ax1.set_ylabel(f"mean error ({unit})")
    ax1.set_title("error per stage (mean +- std)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    from vinejax.cli import CommandError
    from vinejax.hw.recorder import parse_eversion_file, read_recording, time_to_wav_sample

    try:
        rec = read_recording(args.dir)
    except (OSError, ValueError) as exc:
        raise CommandError(str(exc)) from None
    if rec.signals.shape[1] < args.frame:
        raise CommandError(f"{args.dir}: recording shorter than one frame ({args.frame} samples)")
    meta = dict(rec.meta)
    if args.events:
        try:
            evs = parse_eversion_file(args.events)
        except (OSError, ValueError) as exc:
            raise CommandError(str(exc)) from None
        meta["eversion_events"] = list(meta.get("eversion_events", [])) + [
            {"mic": m, "time_s": t, "wav_sample": time_to_wav_sample(meta, t)} for m, t in evs
        ]
    try:
        initial = [int(c) for c in args.initial_mics.split(",") if c.strip()]
    except ValueError:
        raise CommandError("--initial-mics must be comma-separated channel numbers") from None
    mics, src, origin = _ground_truth(args, meta, rec.n_channels)
    result = evaluate(
        rec.signals,
        rec.fs,
        meta,
        mics,
        src,
        field=args.field,
        dims=args.dims,
        frame=args.frame,
        hop=args.hop,
        initial=initial,
        min_mics=args.min_mics,
        extent=args.extent,
        resolution=args.resolution,
        method=args.method,
    )
    result["ground_truth"] = origin
    result["recording"] = str(rec.path)
    out = Path(args.out or args.dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "evaluation.json").write_text(json.dumps(result, indent=1))
    unit = "m" if args.field == "near" else "deg"
    print(f"{'stage':>5} {'mics':>12} {'t0 (s)':>8} {'n':>6} {'mean':>8} {'std':>8}  ({unit})")
    for i, s in enumerate(result["stages"]):
        label = ",".join(map(str, s["mics"]))
        if s["skipped"]:
            print(f"{i:>5} {label:>12} {s['start_s']:>8.2f} {'-':>6}  skipped")
        else:
            print(
                f"{i:>5} {label:>12} {s['start_s']:>8.2f} {s['n']:>6} "
                f"{s['mean']:>8.3f} {s['std']:>8.3f}"
            )
    if not args.no_plot:
        plot(result, out / "evaluation.png")
        print(f"wrote {out / 'evaluation.json'} and {out / 'evaluation.png'}")
    else:
        print(f"wrote {out / 'evaluation.json'}")
    return 0
