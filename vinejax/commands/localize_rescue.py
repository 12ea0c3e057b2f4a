"""The rescue options of ``vinejax localize`` (issue 15): a thin layer over :mod:`vinejax.rescue`.

``--false-alarm P`` scores every frame (``"score"``, ``"detected"`` in its row) against a
threshold calibrated for that false-alarm rate on simulated noise with no source, or on a
noise-only recording of the site with ``--noise NOISE.wav``;
``--integrate SECONDS`` accumulates the detected frames of each window into one estimate
with a calibrated uncertainty region (one row per window); ``--sources K`` finds up to K
sources per window; ``--track`` follows moving sources with Kalman tracks (one row per
track; ``--smooth``: each path smoothed over the whole track); ``--listen OUT.wav``
writes a beamformer aimed at what was found; ``--figure OUT.png`` draws the accumulated
map with the regions and the tracks.

Which rows are printed: per-track with ``--track``, else per-window with ``--integrate``,
else per-frame. Everything here is imported by ``vinejax localize`` when its parser is
built, so the module imports only argparse and :mod:`vinejax.commands.argtypes`; the
library (JAX, and scipy / matplotlib for some options) is imported inside the functions
that need it, and only when one of these options is given.
"""

from __future__ import annotations

import argparse
import math
import os

from vinejax.commands.argtypes import check_writable, int_range, positive_float

#: most sources per window ``--sources`` takes (ODAS tracks up to 4; the SRP map of a
#: handful of microphones holds few distinct peaks)
MAX_SOURCES = 8
#: default false-alarm rate per frame of the detector (the issue's 1 %)
DEFAULT_FALSE_ALARM = 0.01
#: default nominal level of the uncertainty regions (the issue's 90 %)
DEFAULT_LEVEL = 0.9

#: the options of this module (argparse dests) -> their flag, for messages
FLAGS = {
    "integrate": "--integrate",
    "sources": "--sources",
    "track": "--track",
    "smooth": "--smooth",
    "listen": "--listen",
    "figure": "--figure",
    "false_alarm": "--false-alarm",
    "noise": "--noise",
    "interferers": "--interferers",
    "level": "--level",
}


def _open_unit(what: str):
    """An argparse type: a number strictly between 0 and 1."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not (math.isfinite(value) and 0.0 < value < 1.0):
            raise argparse.ArgumentTypeError(f"{what} must be a number in (0, 1), got {text}")
        return value

    parse.__name__ = "number"
    return parse


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The rescue options of ``vinejax localize`` (all default to off)."""
    g = p.add_argument_group(
        "detection, evidence over time, sources, tracks (issue 15)",
        "rows printed: one per track with --track, else one per window with --integrate,"
        " else one per frame",
    )
    g.add_argument(
        "--false-alarm",
        type=_open_unit("the false-alarm rate"),
        default=None,
        metavar="P",
        help="score every frame's activity and call it detected above a threshold set for"
        " a false-alarm rate P per frame on simulated noise with no source (diffuse +"
        f" directional); rows gain 'score' and 'detected' (default: off, or"
        f" {DEFAULT_FALSE_ALARM:g} with any option of this group)",
    )
    g.add_argument(
        "--noise",
        metavar="NOISE.wav",
        default=None,
        help="calibrate the detector on this noise-only recording of the site (the same"
        " array, channels and sample rate, nobody calling; the robot holding still) instead"
        " of simulated noise: a recording calibrates the site it was made at only. It needs"
        " enough frames for the false-alarm rate (e.g. 30 s for 1 %%); not cached"
        " (default: simulated noise)",
    )
    g.add_argument(
        "--interferers",
        type=int_range(0, MAX_SOURCES),
        default=None,
        metavar="N",
        help="with --noise: learn at most N known interferers from the recording (the"
        " site's machinery: persistent directional peaks above the diffuse noise), never"
        " reported as sources and suppressed before every search; a victim within ~10"
        " degrees of a machine's direction is suppressed with it; 0: none (default: the"
        " library's rescue.detect.DEFAULT_INTERFERERS)",
    )
    g.add_argument(
        "--integrate",
        type=positive_float,
        default=None,
        metavar="SECONDS",
        help="accumulate the detected frames of each SECONDS-long window (at least one"
        " --frame) into one estimate with an uncertainty region; one row per window"
        " (default: off, one row per frame)",
    )
    g.add_argument(
        "--sources",
        type=int_range(1, MAX_SOURCES),
        default=None,
        metavar="K",
        help=f"with --integrate: up to K sources per window (1 to {MAX_SOURCES}), each found"
        " after suppressing the ones before it, until one is not detected (default: 1)",
    )
    g.add_argument(
        "--track",
        action="store_true",
        help="follow sources with constant-velocity Kalman tracks (birth after repeated"
        " detections, death after silence) fed with the detected frames, or the windows"
        " with --integrate; one row per track (default: off)",
    )
    g.add_argument(
        "--smooth",
        action="store_true",
        help="with --track: report each track's path smoothed over all its detections,"
        " before and after (Rauch-Tung-Striebel, offline only; on the benchmark's walking"
        " source 0.92x the filter's 0.97x of the per-frame error) instead of filtered"
        " (default: off, the filter as `vinejax live` has it)",
    )
    g.add_argument(
        "--level",
        type=_open_unit("the region's level"),
        default=None,
        help=f"with --integrate or --track: nominal probability that a region holds the"
        f" source (default: {DEFAULT_LEVEL:g})",
    )
    g.add_argument(
        "--listen",
        metavar="OUT.wav",
        default=None,
        help="write a delay-and-sum beamformer aimed at the source (the longest track with"
        " --track, each window's estimate with --integrate, else the estimate accumulated"
        " over the whole recording) as a 16-bit WAV (default: off)",
    )
    g.add_argument(
        "--figure",
        metavar="OUT.png",
        default=None,
        help="draw the map accumulated over the detected frames with the windows' regions"
        " and the tracks (any format matplotlib saves) (default: off)",
    )


def wanted(args: argparse.Namespace) -> bool:
    """Whether any option of this module was given."""
    return any(getattr(args, dest, None) not in (None, False) for dest in FLAGS)


def _same_file(a: str, b: str) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.abspath(a) == os.path.abspath(b)


def check_early(args: argparse.Namespace, inputs: list[str]) -> None:
    """Refuse conflicting options and unwritable outputs before any work.

    Args:
      args: the parsed ``vinejax localize`` arguments.
      inputs: the files the command reads (recording, microphone file, grid file): an
        output naming one of them would destroy it.

    Raises:
      vinejax.cli.CommandError: one line naming the option and the fix.
    """
    from vinejax.cli import CommandError

    if not wanted(args):
        return
    given = [FLAGS[d] for d in FLAGS if getattr(args, d, None) not in (None, False)]
    if args.sources is not None and args.integrate is None:
        raise CommandError(
            f"--sources {args.sources} finds sources in windows of accumulated frames: give"
            " --integrate SECONDS too (e.g. --integrate 1)"
        )
    if args.smooth and not args.track:
        raise CommandError("--smooth smooths the paths of --track: give --track too")
    if args.level is not None and args.integrate is None and not args.track:
        raise CommandError(
            f"--level {args.level:g} sets the uncertainty regions of --integrate windows and"
            " --track tracks: give one of them, or drop --level"
        )
    if getattr(args, "search", "exhaustive") != "exhaustive":
        raise CommandError(
            f"{', '.join(given)} accumulate SRP maps over a grid held in memory: they need"
            " --search exhaustive (the default); drop --search coarse-to-fine or use a grid"
            " of at most 1,000,000 points"
        )
    if args.interferers is not None and args.noise is None:
        raise CommandError(
            f"--interferers {args.interferers} learns the site's machinery from a noise-only"
            " recording: give --noise NOISE.wav too, or drop --interferers"
        )
    if args.noise is not None and not os.path.isfile(args.noise):
        raise CommandError(
            f"--noise {args.noise}: no such file; give a WAV recorded at the site with"
            " nobody calling, or drop --noise to calibrate on simulated noise"
        )
    if args.listen is not None and not args.listen.lower().endswith(".wav"):
        raise CommandError(
            f"--listen {args.listen}: the beamformer output is a WAV file; give a name"
            " ending in .wav"
        )
    if getattr(args, "method", "fast") != "fast":
        raise CommandError(
            f"{', '.join(given)} accumulate each pair's lag-window GCC, which only --method"
            f" fast (the default) keeps: drop --method {args.method}"
        )
    outputs = []
    for flag, path in (("--listen", args.listen), ("--figure", args.figure)):
        if path is None:
            continue
        check_writable(path, flag)
        for other in inputs:
            if other and os.path.exists(other) and _same_file(path, other):
                raise CommandError(
                    f"{flag} {path} is the input {other}: writing it would destroy it;"
                    " give another file name"
                )
        outputs.append((flag, path))
    if len(outputs) == 2 and _same_file(args.listen, args.figure):
        raise CommandError(f"--listen and --figure both name {args.listen}: give two file names")
    if args.figure is not None:
        from vinejax.plot_geometry import check_figure_path  # matplotlib: only with --figure

        try:
            check_figure_path(args.figure)
        except ValueError as exc:
            raise CommandError(f"--figure: {exc}") from None


class Prefetch:
    """The recording read as float32 ``(M, T)`` on a daemon thread, started before
    ``vinejax localize`` imports JAX: the read and the conversion release the GIL, so they
    run beside the import (~0.1 s of a 60 s file) instead of after it. A file that cannot
    be read gives None: the command's own reading then reports why, in its order."""

    def __init__(self, path: str) -> None:
        import threading

        self.path = path
        self._data = None
        self._thread = threading.Thread(target=self._read, name="vinejax-prefetch", daemon=True)
        self._thread.start()

    def _read(self) -> None:
        import numpy as np

        from vinejax.wavio import open_wav

        try:
            with open_wav(self.path) as stream:
                self._data = np.asarray(stream, np.float32)
        except Exception:  # noqa: BLE001 - any failure: the command reads the file itself
            self._data = None

    def result(self, channels: int, samples: int):
        """The first ``samples`` of the ``channels`` channels read, or None (not read)."""
        self._thread.join()
        x = self._data
        self._data = None
        if x is None or x.ndim != 2 or x.shape[0] != channels or x.shape[1] < samples:
            return None
        return x if x.shape[1] == samples else x[:, :samples]


def check_window(args: argparse.Namespace, fs: float, n_samples: int) -> None:
    """Refuse an ``--integrate`` window shorter than one ``--frame`` (no frame fits in it).

    Raises:
      vinejax.cli.CommandError: naming the shortest window that holds a frame.
    """
    from vinejax.cli import CommandError

    if args.integrate is None:
        return
    frame_s = args.frame / fs
    if args.integrate * fs < args.frame:
        raise CommandError(
            f"--integrate {args.integrate:g} s is shorter than one --frame ({args.frame}"
            f" samples, {frame_s:.3g} s at {fs:g} Hz): no frame fits in a window; give"
            f" --integrate {math.ceil(frame_s * 1000) / 1000:g} or more (e.g. 2)"
        )


# --------------------------------------------------------------------------- detector cache

#: calibration noise simulated for the detector (s): the 1 - P quantile of ~1900 frames
CALIBRATION_SECONDS = 90.0
#: the library files a cached calibration depends on (a change in any refreshes it)
_CALIBRATION_SOURCES = ("rescue/detect.py", "rescue/engine.py", "simulate.py", "srp/lagwindow.py")


def detector_cache_dir() -> str | None:
    """Folder of cached detector calibrations (None: caching off).

    ``VINEJAX_DETECTOR_CACHE`` names it (``0`` turns caching off); default
    ``~/.cache/vinejax/detectors``. A calibration simulates :data:`CALIBRATION_SECONDS`
    of noise for one geometry (microphones, grid, band, frame, sample rate): longer than
    localizing a minute of audio, and the same answer every time for that geometry.
    """
    env = os.environ.get("VINEJAX_DETECTOR_CACHE")
    if env == "0":
        return None
    return env or os.path.join(os.path.expanduser("~"), ".cache", "vinejax", "detectors")


def _calibration_key(engine, false_alarm: float, seconds: float, seed: int) -> str:
    """A hash of everything a calibration depends on: the geometry, the options, the code."""
    import hashlib
    import json

    import numpy as np

    import vinejax

    h = hashlib.sha256()
    for arr in (engine.mics, engine.grid):
        a = np.ascontiguousarray(arr, dtype=np.float32)
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    cfg = engine.config
    meta = {
        "fs": engine.fs,
        "frame": engine.frame,
        "field": cfg.field,
        "band": [float(b) for b in cfg.band],
        "c": cfg.c,
        "interp": cfg.interp,
        "statistic": engine.statistic,
        "false_alarm": false_alarm,
        "seconds": seconds,
        "seed": seed,
        "version": getattr(vinejax, "__version__", "?"),
    }
    h.update(json.dumps(meta, sort_keys=True).encode())
    root = os.path.dirname(os.path.abspath(vinejax.__file__))
    for rel in _CALIBRATION_SOURCES:
        try:
            with open(os.path.join(root, rel), "rb") as fh:
                h.update(fh.read())
        except OSError:
            h.update(rel.encode())
    return h.hexdigest()[:32]


def _cache_path(engine, false_alarm: float) -> str | None:
    folder = detector_cache_dir()
    if folder is None:
        return None
    key = _calibration_key(engine, false_alarm, CALIBRATION_SECONDS, 0)
    return os.path.join(folder, key + ".json")


def cached_detector(engine, false_alarm: float):
    """The :class:`vinejax.rescue.detect.Detector` calibrated before for ``engine``'s
    geometry (same microphones, grid, band, frame, rate, rate of false alarms and library
    code), from :func:`detector_cache_dir`; None when there is none."""
    import json

    from vinejax.rescue.detect import Detector

    path = _cache_path(engine, false_alarm)
    if path is None:
        return None
    try:
        with open(path, encoding="utf-8") as fh:
            return Detector.from_dict(json.load(fh))
    except (OSError, ValueError, KeyError, TypeError):
        return None  # not calibrated yet, or an unreadable file: calibrate again


def calibrate(engine, false_alarm: float):
    """:func:`vinejax.rescue.detect.calibrate_detector` on :data:`CALIBRATION_SECONDS` of
    simulated noise for ``engine``'s geometry, stored for :func:`cached_detector`."""
    import json

    from vinejax.rescue.detect import calibrate_detector

    det = calibrate_detector(
        engine.mics, engine.fs, grid=engine.grid, config=engine.config,
        false_alarm=false_alarm, seconds=CALIBRATION_SECONDS, seed=0, frame=engine.frame,
        statistic=engine.statistic, engine=engine,
    )  # fmt: skip
    path = _cache_path(engine, false_alarm)
    if path is not None:
        try:
            os.makedirs(os.path.dirname(path), exist_ok=True)
            tmp = f"{path}.{os.getpid()}.tmp"
            with open(tmp, "w", encoding="utf-8") as fh:
                json.dump(det.to_dict(), fh)
            os.replace(tmp, path)
        except OSError:
            pass  # a read-only home: calibrate again next time
    return det


def calibrate_on_recording(engine, false_alarm: float, path: str, interferers: int | None = None):
    """:func:`vinejax.rescue.detect.calibrate_detector` on the noise-only WAV ``path``
    (``interferers``: its known interferers to learn, None: the library's default).

    Raises:
      ValueError: an unreadable WAV, another sample rate or channel count than the
        recording's array, or too few frames for ``false_alarm`` (the message names
        ``--noise``).
    """
    from vinejax.rescue.detect import calibrate_detector
    from vinejax.wavio import read_wav, wav_to_float

    try:
        raw, fs, _, _ = read_wav(path)
    except (OSError, ValueError) as exc:
        raise ValueError(f"--noise {path}: cannot read it as a WAV file ({exc})") from None
    if float(fs) != float(engine.fs):
        raise ValueError(
            f"--noise {path} is sampled at {fs} Hz, the recording at {engine.fs:g} Hz:"
            " record the noise with the same device settings"
        )
    m = engine.mics.shape[0]
    if raw.ndim != 2 or raw.shape[1] != m:
        got = 1 if raw.ndim == 1 else raw.shape[1]
        raise ValueError(
            f"--noise {path} has {got} channel(s), the array {m} microphones: record the"
            " noise with the same array"
        )
    try:
        return calibrate_detector(
            engine.mics, engine.fs, grid=engine.grid, config=engine.config,
            false_alarm=false_alarm, frame=engine.frame, statistic=engine.statistic,
            engine=engine, noise=wav_to_float(raw).T, interferers=interferers,
        )  # fmt: skip
    except ValueError as exc:
        raise ValueError(f"--noise {path}: {exc}") from None


# --------------------------------------------------------------------------- rows


def _r(v, nd: int = 4) -> float | None:
    v = float(v)
    return round(v, nd) if math.isfinite(v) else None


def _where(est, field: str) -> dict:
    """The JSON keys of an estimate: ``position`` (m) or ``azimuth_deg`` [+ elevation]."""
    import numpy as np

    e = np.asarray(est, dtype=np.float64)
    if field == "near":
        return {"position": [_r(v) for v in e]}
    out = {"azimuth_deg": _r(math.degrees(math.atan2(e[1], e[0])), 3)}
    if e.size == 3:
        out["elevation_deg"] = _r(math.degrees(math.asin(max(-1.0, min(1.0, e[2])))), 3)
    return out


def _where_text(est, field: str) -> str:
    w = _where(est, field)
    vals = w["position"] if "position" in w else [w["azimuth_deg"], w.get("elevation_deg")]
    return " ".join(f"{v:8.3f}" for v in vals if v is not None)


def region_row(region) -> dict | None:
    """JSON of a :class:`vinejax.rescue.evidence.Region` (its ``to_dict``, rounded):
    near field an ellipse (centre, covariance in m^2, semi-axes in m, level), far field an
    azimuth interval in degrees (2-D) or a cone with its half-angle (3-D)."""
    if region is None:
        return None

    def rnd(v):
        if isinstance(v, dict):
            return {k: rnd(x) for k, x in v.items()}
        if isinstance(v, list | tuple):
            return [rnd(x) for x in v]
        if isinstance(v, float):
            return _r(v, 6)
        return v

    return rnd(region.to_dict())


def _region_text(row: dict | None) -> str:
    if row is None:
        return "-"
    pct = f"{row['level']:.0%}"
    if row["kind"] == "ellipse":
        axes = " x ".join(f"{v:.3f}" for v in sorted(row["semi_axes_m"], reverse=True))
        return f"{pct} ellipse, semi-axes {axes} m"
    if row["kind"] == "interval":
        return f"{pct} azimuth [{row['azimuth_lo_deg']:.1f}, {row['azimuth_hi_deg']:.1f}] deg"
    return f"{pct} cone, half-angle {row['half_angle_deg']:.1f} deg"


def _cols(field: str, dim: int) -> str:
    if field == "far":
        return f"{'az_deg':>8}" + (f" {'el_deg':>8}" if dim == 3 else "")
    return " ".join(f"{c:>8}" for c in ("x_m", "y_m", "z_m")[:dim])


def print_windows(rows: list[dict], args, dim: int, out) -> None:
    """Per-window (and per-source) rows: JSON lines or a table."""
    import json

    if args.json:
        for row in rows:
            print(json.dumps(row), file=out)
        return
    src = f" {'src':>3}" if args.sources is not None else ""
    print(
        f"{'window':>6}{src} {'t0_s':>8} {'t1_s':>8} {'frames':>9} {'score':>7} {'det':>3}"
        f"  {_cols(args.field, dim)}  region",
        file=out,
    )
    for row in rows:
        s = f" {row['source']:>3}" if args.sources is not None else ""
        frames = f"{row['n_detected']}/{row['n_frames']}"
        score = "-" if row["score"] is None else f"{row['score']:7.3f}"
        where = row.get("position") or [row.get("azimuth_deg"), row.get("elevation_deg")]
        vals = " ".join(f"{v:8.3f}" for v in where if v is not None) if row["estimate_ok"] else (
            "no estimate (no valid frame)"
        )  # fmt: skip
        print(
            f"{row['window']:>6}{s} {row['t0']:8.3f} {row['t1']:8.3f} {frames:>9} {score:>7}"
            f" {'yes' if row['detected'] else 'no':>3}  {vals}  {_region_text(row['region'])}",
            file=out,
        )


def print_tracks(rows: list[dict], args, dim: int, out) -> None:
    """Per-track rows: JSON lines or a table (last estimate, velocity, region)."""
    import json

    if args.json:
        for row in rows:
            print(json.dumps(row), file=out)
        return
    vel = "v_m_s" if args.field == "near" else "rate_deg_s"
    print(
        f"{'track':>5} {'t_first':>8} {'t_last':>8} {'hits':>5}  {_cols(args.field, dim)}"
        f"  {vel:>17}  region",
        file=out,
    )
    if not rows:
        print("(no track: fewer detections than a track's birth needs)", file=out)
    for row in rows:
        where = row.get("position") or [row.get("azimuth_deg"), row.get("elevation_deg")]
        vals = " ".join(f"{v:8.3f}" for v in where if v is not None)
        v = row["velocity"] if args.field == "near" else [row["rate_deg_s"]]
        print(
            f"{row['track']:>5} {row['t_first']:8.3f} {row['t_last']:8.3f} {row['hits']:>5}"
            f"  {vals}  {' '.join(f'{x:+8.3f}' for x in v):>17}  {_region_text(row['region'])}",
            file=out,
        )


# --------------------------------------------------------------------------- run


def _say(text: str) -> None:
    import sys

    print(f"vinejax localize: {text}", file=sys.stderr, flush=True)


def frame_result(ev, gap_samples, field: str, grid):
    """The per-frame :class:`vinejax.pipeline.LocalizationResult` of an evidence pass
    (its estimates are :func:`vinejax.srp.make_localizer`'s: no second localize pass)."""
    from vinejax.pipeline import LocalizationResult
    from vinejax.srp import STATUS_MESSAGES

    reasons = [STATUS_MESSAGES.get(int(s), "not localized") for s in ev.status]
    for i in (gap_samples > 0).nonzero()[0]:
        reasons[i] = (
            f"the frame spans a gap in the recording ({int(gap_samples[i])} samples"
            " missing): its channels are not contiguous in time"
        )
    return LocalizationResult(
        estimates=ev.estimates,
        times=ev.times,
        power=ev.power,
        valid=ev.valid,
        reasons=reasons,
        field=field,
        grid=grid,
        gap_samples=gap_samples,
    )


def _item(estimate, region, score, detected, n_detected=None) -> dict:
    return {
        "estimate": estimate,
        "region": region,
        "score": score,
        "detected": bool(detected),
        "n_detected": n_detected,
    }


def _window_rows(windows, found: list[list[dict]], args) -> list[dict]:
    """One row per window, or per source and window with ``--sources`` (``found[w]``:
    the window's estimates, each ``{estimate, region, score, detected}``)."""
    rows = []
    for w, (win, items) in enumerate(zip(windows, found, strict=True)):
        for k, it in enumerate(items or [_item(None, None, win.score, False)]):
            row = {"window": w}
            if args.sources is not None:
                row["source"] = k
            row.update(
                t0=_r(win.t0, 6),
                t1=_r(win.t1, 6),
                n_frames=int(win.n_frames),
                n_detected=int(win.n_detected if it["n_detected"] is None else it["n_detected"]),
                detected=it["detected"],
                score=_r(it["score"]),
            )
            row["estimate_ok"] = it["estimate"] is not None
            if it["estimate"] is not None:
                row.update(_where(it["estimate"], args.field))
            row["region"] = region_row(it["region"])
            rows.append(row)
    return rows


def _track_region(track, level: float):
    """A track's position uncertainty as a :class:`vinejax.rescue.evidence.Region`."""
    import numpy as np

    from vinejax.rescue.evidence import Region, chi2_quantile

    u = np.asarray(track.position, dtype=np.float64)
    if track.basis is None and track.covariance.shape == (2, 2):  # the circle: [az, rate]
        var = float(track.covariance[0, 0])
        half = min(math.sqrt(chi2_quantile(level, 1) * max(var, 0.0)), math.pi)
        az = math.atan2(u[1], u[0])
        return Region("interval", level, u, np.array([[var]]), az - half, az + half, half)
    if track.basis is not None:  # the sphere: tangent-plane [a1, a2] block
        cov = np.asarray(track.covariance, dtype=np.float64)[:2, :2]
        half = math.sqrt(chi2_quantile(level, 2) * float(np.linalg.eigvalsh(cov)[-1]))
        return Region("cone", level, u, cov, half_angle=min(half, math.pi), basis=track.basis)
    return Region("ellipse", level, u, np.asarray(track.position_covariance, dtype=np.float64))


def _track_rows(history: dict, last: dict, alive: set, args, level: float) -> list[dict]:
    """One row per confirmed track: its last estimate, velocity, region and its path."""
    import numpy as np

    rows = []
    for tid in sorted(history):
        times, pos = zip(*history[tid], strict=True)
        tr = last[tid]
        row = {
            "track": int(tid),
            "t_first": _r(times[0], 6),
            "t_last": _r(tr.last_seen, 6),
            "hits": int(tr.hits),
            "active": tid in alive,
        }
        row.update(_where(tr.position, args.field))
        v = np.asarray(tr.velocity, dtype=np.float64)
        if args.field == "near":
            row["velocity"] = [_r(x) for x in v]
        else:  # signed angular rate about +z (2-D), or the speed on the sphere
            u = np.asarray(tr.position, dtype=np.float64)
            rate = u[0] * v[1] - u[1] * v[0] if u.size == 2 else float(np.linalg.norm(v))
            row["rate_deg_s"] = _r(math.degrees(rate), 3)
        row["region"] = region_row(_track_region(tr, level))
        row["times"] = [_r(t, 6) for t in times]
        if args.field == "near":
            row["estimates"] = [[_r(x) for x in p] for p in pos]
        else:
            row["azimuths_deg"] = [_r(math.degrees(math.atan2(p[1], p[0])), 3) for p in pos]
        rows.append(row)
    return rows


def run(
    args,
    signals,
    mics,
    fs: float,
    grid,
    band,
    gaps,
    print_frames,
    prefetched: Prefetch | None = None,
) -> int:
    """The rescue layer of ``vinejax localize``: one evidence pass over the frames, then
    windows, sources, tracks, the beamformer output and the figure, as asked.

    Args:
      args: the checked ``vinejax localize`` arguments (:func:`check_early`,
        :func:`check_window` passed).
      signals: ``(M, T)`` samples (an array or a :class:`vinejax.wavio.WavStream`);
        mics: ``(M, D)`` m; fs: Hz.
      grid: ``(G, D)`` candidates (built and checked); band: ``"auto"`` or (lo, hi) Hz.
      gaps: the sidecar's ``(wav_sample, missing_samples)`` pairs, or None.
      print_frames: ``print_frames(res, args, dim, scores, detected)`` (localize's rows).
      prefetched: the recording's :class:`Prefetch`, started before JAX was imported (its
        samples replace a reading of ``signals`` here; None: ``signals`` is read here).

    Returns:
      the exit status (0).
    """
    import sys
    from concurrent.futures import ThreadPoolExecutor

    import numpy as np

    from vinejax.cli import CommandError
    from vinejax.pipeline import frame_times
    from vinejax.rescue.engine import make_engine
    from vinejax.rescue.evidence import frame_evidence, integrate

    dim = mics.shape[1]
    level = DEFAULT_LEVEL if args.level is None else args.level
    p_fa = DEFAULT_FALSE_ALARM if args.false_alarm is None else args.false_alarm
    # a WavStream is read once (float32): read beside the import of JAX (prefetched), or
    # else on a thread while the engine and detector are set up (the read and the
    # conversion release the GIL)
    early = None if prefetched is None else prefetched.result(*signals.shape)
    if early is None:
        pool = ThreadPoolExecutor(1)
        reading = pool.submit(np.asarray, signals, np.float32)
        pool.shutdown(wait=False)
    try:
        engine = make_engine(
            mics, grid, fs, field=args.field, band=band, frame=args.frame, cache=True
        )
        detector = None if args.noise is not None else cached_detector(engine, p_fa)
        if args.noise is not None:  # said after it: a bad recording is one error line
            detector = calibrate_on_recording(engine, p_fa, args.noise, args.interferers)
            _say(f"detector calibrated for {p_fa:g} false alarms per frame on {args.noise}")
        elif detector is None:
            _say(
                f"calibrating the detector for {p_fa:g} false alarms per frame on"
                f" {CALIBRATION_SECONDS:g} s of simulated noise (once for this geometry:"
                " cached) ..."
            )
            detector = calibrate(engine, p_fa)
        signals = reading.result() if early is None else early
        ev = frame_evidence(
            signals, mics, fs, grid=grid, frame=args.frame, hop=args.hop, detector=detector,
            gaps=gaps or None, engine=engine,
        )  # fmt: skip
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    n = ev.times.size
    _, gap_samples = frame_times(n, args.frame, args.hop, fs, gaps or None)
    res = frame_result(ev, gap_samples, args.field, grid)
    # WAV time of each frame's centre (the beamformer's clock: gaps are not in the WAV)
    wav_t = (np.arange(n) * args.hop + args.frame / 2) / fs

    windows, found = [], []
    if args.integrate is not None:
        try:
            windows, found = _windows(ev, args, level, integrate)
        except ValueError as exc:
            raise CommandError(str(exc)) from None

    history: dict[int, list] = {}
    wav_history: dict[int, list] = {}
    last: dict[int, object] = {}
    alive: set[int] = set()
    if args.track:
        from vinejax.rescue.track import Tracker, score_reference

        # frames (no --integrate): a frame detected with a map peak score below the
        # detector's threshold (by the level's rise) counts with a larger measurement noise,
        # as `vinejax live` tracks (StreamingLocalizer; measured there); windows carry their
        # own regions (near field) or a mean score that is not the frames' statistic
        score_noise = score_reference(detector.threshold) if args.integrate is None else None
        try:
            tracker = Tracker(
                args.field, dim=dim, keep_history=bool(args.smooth), score_noise=score_noise
            )
            steps = track_inputs(ev, windows, found, wav_t, args, score_noise is not None)
            for t, t_wav, z, cov, sc in steps:
                for tr in tracker.update(t, z, cov, sc):
                    if tr.last_seen != t:  # coasting: the path holds corrected states only
                        continue
                    history.setdefault(tr.id, []).append((t, tr.position))
                    wav_history.setdefault(tr.id, []).append((t_wav, tr.position))
                    last[tr.id] = tr
            alive = {tr.id for tr in tracker.tracks()}
            if args.smooth:  # each corrected state replaced by the smoothed one
                for tid in history:
                    path = tracker.smoothed(tid)
                    at = {float(t): k for k, t in enumerate(path.times)}
                    for i, (t, _) in enumerate(history[tid]):
                        pos = path.positions[at[float(t)]]
                        history[tid][i] = (t, pos)
                        wav_history[tid][i] = (wav_history[tid][i][0], pos)
        except ValueError as exc:
            raise CommandError(f"--track: {exc}") from None

    if args.listen is not None:
        _listen(args, signals, mics, fs, ev, windows, found, wav_t, wav_history, last)
    if args.figure is not None:
        _figure(args, ev, mics, windows, found, history)

    out = sys.stdout
    if args.track:
        print_tracks(_track_rows(history, last, alive, args, level), args, dim, out)
    elif args.integrate is not None:
        print_windows(_window_rows(windows, found, args), args, dim, out)
    else:
        print_frames(res, args, dim, ev.scores, ev.detected)
    return 0


def _windows(ev, args, level: float, integrate) -> tuple[list, list[list[dict]]]:
    """``(windows, found)``: the ``--integrate`` windows and each one's estimates.

    With ``--sources`` the windows judged detected are not estimated by ``integrate``
    (``skip_detected``): :func:`vinejax.rescue.sources.find_sources` estimates their
    sources with regions of its own, and the window's own bootstrap region would not be
    reported. A window in which not even the strongest peak is a source reports the
    window's estimate and region, as ``integrate`` computes them without skipping (the
    same random draws: recomputed only if such a window was skipped)."""
    from vinejax.pipeline import thread_map

    sources = args.sources is not None
    windows = integrate(ev, window_s=args.integrate, level=level, skip_detected=sources)
    full = []
    found = []
    # the windows on threads (each one's random draws are its own: the same numbers)
    each = thread_map(lambda w: _window_sources(ev, windows[w], args, level), len(windows))
    for w, (win, items) in enumerate(zip(windows, each, strict=True)):
        if items is None:  # no source: the window's own estimate, not detected
            if win.estimate is None:  # skipped: the windows as integrate gives them
                full = full or integrate(ev, window_s=args.integrate, level=level)
                win = full[w]
            items = [_item(win.estimate, win.region, win.score, False)]
        found.append(items)
    return windows, found


def _window_sources(ev, win, args, level: float) -> list[dict] | None:
    """The estimates of one window: the accumulated one, or up to ``--sources`` K (None:
    not even the strongest peak is a source)."""
    if win.n_detected == 0:
        return []
    if args.sources is None:
        return [_item(win.estimate, win.region, win.score, win.detected)]
    from vinejax.rescue.sources import find_sources

    found = find_sources(ev, win, k_max=args.sources, level=level)
    if not found:
        return None
    return [_item(s.estimate, s.region, s.score, s.detected, s.n_detected) for s in found]


def track_inputs(ev, windows, found, wav_t, args, scored: bool = False):
    """``(t, wav time, detections (K, D) or None, covariances or None, scores)`` per step:
    every frame (detected ones carry their estimate; invalid ones never do; with
    ``scored``, for a tracker with ``score_noise``, nor do frames detected with a map
    score <= 0: the tracks coast through them, as in ``vinejax live``), or every window
    with ``--integrate`` (its detected sources, with their regions' covariances in the
    near field)."""
    import numpy as np

    if args.integrate is None:
        for i in range(ev.times.size):
            if ev.detected[i] and ev.valid[i] and not (scored and not ev.scores[i] > 0):
                yield ev.times[i], wav_t[i], ev.estimates[i][None], None, ev.scores[i : i + 1]
            else:
                yield ev.times[i], wav_t[i], None, None, None
        return
    for win, items in zip(windows, found, strict=True):
        t, t_wav = 0.5 * (win.t0 + win.t1), float(np.mean(wav_t[win.frames]))
        use = [it for it in items if it["detected"] and it["estimate"] is not None]
        if not use:
            yield t, t_wav, None, None, None
            continue
        z = np.stack([np.asarray(it["estimate"], np.float64) for it in use])
        cov = None
        if args.field == "near":
            cov = np.stack([np.asarray(it["region"].covariance, np.float64) for it in use])
        yield t, t_wav, z, cov, np.array([it["score"] for it in use], np.float64)


def _whole_estimate(ev):
    """``(estimate, accumulated map (G,), what)`` over every detected frame of the
    recording (every valid one if none is detected; ``(None, None, why)`` if none is)."""
    import numpy as np

    use = np.flatnonzero(ev.valid & ev.detected)
    what = "the map accumulated over the detected frames"
    if use.size == 0:
        use = np.flatnonzero(ev.valid)
        what = "the map accumulated over every valid frame (none was detected)"
    if use.size == 0:
        return None, None, "no valid frame"
    from vinejax.rescue.evidence import estimate_window

    # the map of the summed GCCs (= the sum of the frames' maps), refined below the grid
    est, _, amap = estimate_window(ev.engine, ev.gccs[use], bootstrap=0)
    return est, amap, what


def _listen(args, signals, mics, fs, ev, windows, found, wav_t, wav_history, last) -> None:
    """Write ``--listen``: delay-and-sum aimed at the longest track, the windows'
    estimates, or the whole recording's accumulated estimate."""
    import numpy as np

    from vinejax.cli import CommandError
    from vinejax.rescue.listen import delay_and_sum, write_listen

    target, what = None, ""
    if args.track and last:
        tid = max(last, key=lambda k: (last[k].hits, -k))
        times, pos = zip(*wav_history[tid], strict=True)
        target = (np.asarray(times), np.stack(pos))
        what = f"track {tid} ({last[tid].hits} detections)"
    elif args.integrate is not None:
        pts = [
            (float(np.mean(wav_t[w.frames])), items[0]["estimate"])
            for w, items in zip(windows, found, strict=True)
            if items and items[0]["detected"] and items[0]["estimate"] is not None
        ]
        if pts:
            times, pos = zip(*pts, strict=True)
            target = (np.asarray(times), np.stack(pos))
            what = f"the estimates of {len(pts)} detected window(s)"
    if target is None:
        est, _, why = _whole_estimate(ev)
        if est is None:
            raise CommandError(f"--listen: {why} in the recording: nothing to aim at")
        target = est
        what = why if not (args.track or args.integrate) else f"{why} (no track / window found)"
    try:
        y = delay_and_sum(signals, mics, fs, target, field=args.field, cache=True)
        folder = os.path.dirname(os.path.abspath(args.listen))
        os.makedirs(folder, exist_ok=True)
        write_listen(args.listen, y, fs)
    except (ValueError, OSError) as exc:
        raise CommandError(f"--listen: {exc}") from None
    _say(f"wrote {args.listen}: delay-and-sum aimed at {what}")


def _figure(args, ev, mics, windows, found, history) -> None:
    """Write ``--figure``: the accumulated map, the windows' regions, the tracks."""
    import numpy as np

    from vinejax.cli import CommandError
    from vinejax.plot import evidence_figure

    _, amap, what = _whole_estimate(ev)
    if amap is None:
        raise CommandError(f"--figure: {what} in the recording: no map to draw")
    wins = [
        (it["estimate"], it["region"])
        for items in found
        for it in items
        if it["detected"] and it["estimate"] is not None
    ]
    tracks = [(tid, np.stack([p for _, p in history[tid]])) for tid in sorted(history)]
    n_det = int(np.sum(ev.valid & ev.detected))
    title = f"{what}\n{n_det} of {ev.times.size} frames detected"
    if windows:
        title += f", {len(wins)} detected window estimate(s)"
    if args.track:
        title += f", {len(tracks)} track(s)"
    try:
        os.makedirs(os.path.dirname(os.path.abspath(args.figure)), exist_ok=True)
        evidence_figure(
            args.figure, amap, ev.engine.grid, mics, field=args.field, windows=wins,
            tracks=tracks, title=title,
        )  # fmt: skip
    except (ValueError, OSError) as exc:
        raise CommandError(f"--figure: {exc}") from None
    _say(f"wrote {args.figure}")
