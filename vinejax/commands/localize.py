"""``vinejax localize RECORDING.wav --mics MICS.json``: localize every frame of a WAV file.

Every argument is checked before any JAX work, in this order: the microphone file
(shape, zero aperture, coincident microphones), the recording (readable, long
enough, a sample rate that carries sound, its ``recording.json`` sidecar if
``vinejax record`` wrote one), the band (below Nyquist, at least one FFT bin) and
the grid's size (counted, never built, until it is known to fit). Only then are the
grid built, the array checked against it (mirror ambiguity, aperture below the
grid's resolution: one warning each) and the localizer compiled.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import warnings

from vinejax.commands import localize_rescue
from vinejax.commands.argtypes import int_range, nonnegative_float, positive_int

#: longest frame taken (samples): 2**20 is ~24 s at 44.1 kHz, far beyond any SRP frame
MAX_FRAME = 1 << 20
#: grids above this many candidates get a line on stderr saying what is happening
LARGE_GRID = 100_000
#: expected runs above this many seconds get that line too
LONG_RUN_S = 10.0
#: vinejax.hw.recorder's SIDECAR_NAME / SIDECAR_FORMAT (a test keeps them equal), copied
#: so that looking for a sidecar does not import the hardware modules at start-up
SIDECAR_NAME = "recording.json"
SIDECAR_FORMAT = "vinejax-recording"
#: vinejax.pipeline.SCAN_FRAMES (a test keeps them equal), copied so that deciding how
#: XLA compiles (before JAX loads) does not import the pipeline: longer recordings keep
#: XLA's fusion emitters (running the localizer dominates, not compiling it)
LONG_FRAMES = 8192


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "recording",
        help="multichannel WAV file (channel k is microphone k), or a `vinejax record`"
        " folder; with a recording.json sidecar next to the WAV, times are device time"
        " (gaps counted) and frames spanning a gap are marked not localized",
    )
    p.add_argument(
        "--mics",
        help='JSON: [[x, y], ...] or {"mics": [...]} in metres (default: the positions in'
        " the recording's sidecar; required without one)",
    )
    p.add_argument(
        "--field",
        choices=("near", "far"),
        default="near",
        help="near: source positions on a Cartesian grid (m); far: source directions"
        " (plane waves) (default: near)",
    )
    p.add_argument(
        "--grid",
        help="near field: EXTENT,RESOLUTION in metres (default 3,0.05 in 2D, 3,0.1 in 3D,"
        " centred on the array); far field: azimuth STEP in degrees (2D, default 1) or"
        " number of directions (3D, default 2000); or a .json/.npy file holding a (G, D)"
        " array of candidates. Grids over 1,000,000 points need --search coarse-to-fine"
        " (up to 20,000,000)",
    )
    p.add_argument(
        "--frame",
        type=int_range(4, MAX_FRAME),
        default=2048,
        help=f"frame length in samples, 4 to {MAX_FRAME} (default 2048)",
    )
    p.add_argument(
        "--hop", type=positive_int, default=2048, help="hop between frames, samples (default 2048)"
    )
    p.add_argument(
        "--band",
        type=nonnegative_float,
        nargs=2,
        metavar=("FMIN", "FMAX"),
        help="frequency band in Hz, FMIN < FMAX <= the Nyquist frequency (default: the band"
        " the grid resolves without aliasing)",
    )
    p.add_argument(
        "--method",
        choices=("fast", "exact", "cell", "cell-mean"),
        default="fast",
        help="fast: GCC lag-window lookup; exact: frequency-domain steering of every"
        " candidate (slower, the reference); cell: each pair's GCC maximised over the lags"
        " of the candidate's grid cell (modified SRP-PHAT, Cobos et al. 2011: a coarse grid"
        " keeps the full band; the default band is then the full band; exhaustive search"
        " only); cell-mean: the same, the GCC averaged over the cell's lags (default: fast)",
    )
    p.add_argument(
        "--search",
        choices=("exhaustive", "coarse-to-fine"),
        default="exhaustive",
        help="exhaustive: every grid point (up to 1,000,000); coarse-to-fine: hierarchical"
        " search for large 3D / sphere grids (up to 20,000,000) (default: exhaustive)",
    )
    p.add_argument(
        "--json", action="store_true", help="one JSON object per frame (default: a table)"
    )
    localize_rescue.add_arguments(p)  # --integrate, --sources, --track, --listen, ... (issue 15)


# --------------------------------------------------------------------------- inputs


def _locate(path: str):
    """``(wav path, sidecar dict or None, sidecar path or None)`` for a WAV or a record folder."""
    from vinejax.cli import CommandError

    if os.path.isdir(path):
        side = os.path.join(path, SIDECAR_NAME)
        if not os.path.isfile(side):
            raise CommandError(
                f"cannot read {path} as a WAV file: it is a directory (and holds no {SIDECAR_NAME};"
                " give a WAV file or a `vinejax record` folder)"
            )
        meta = _read_sidecar(side, required=True)
        return os.path.join(path, str(meta.get("wav") or "audio.wav")), meta, side
    side = os.path.join(os.path.dirname(os.path.abspath(path)), SIDECAR_NAME)
    if os.path.isfile(path) and os.path.isfile(side):
        meta = _read_sidecar(side, required=False)
        if meta is not None and meta.get("wav", "audio.wav") == os.path.basename(path):
            return path, meta, side
    return path, None, None


def _read_sidecar(side: str, *, required: bool):
    from vinejax.cli import CommandError

    try:
        with open(side, encoding="utf-8") as fh:
            meta = json.load(fh)
    except (OSError, ValueError) as exc:
        raise CommandError(
            f"cannot read the recording sidecar {side}: {exc}; fix it or move it away"
        ) from None
    if not isinstance(meta, dict) or meta.get("format") != SIDECAR_FORMAT:
        if required:
            raise CommandError(f"{side} is not a {SIDECAR_FORMAT} sidecar (`vinejax record`)")
        return None  # someone else's recording.json next to this WAV
    return meta


def _sidecar_gaps(meta: dict, side: str, n_samples: int) -> list[tuple[int, int]]:
    from vinejax.cli import CommandError

    gaps = meta.get("gaps") or []
    out = []
    try:
        if not isinstance(gaps, list):
            raise TypeError("not a list")
        for g in gaps:
            w, m = g["wav_sample"], g["missing_samples"]
            if isinstance(w, bool) or isinstance(m, bool) or int(w) != w or int(m) != m:
                raise TypeError("not integers")
            if not 0 <= int(w) <= n_samples or int(m) < 0:
                raise ValueError(f"wav_sample {w} / missing_samples {m} out of range")
            out.append((int(w), int(m)))
    except (TypeError, ValueError, KeyError) as exc:
        raise CommandError(
            f"{side}: 'gaps' must list {{'wav_sample': int in [0, {n_samples}],"
            f" 'missing_samples': int >= 0}} objects ({exc}); fix the sidecar or move it away"
        ) from None
    return out


def _load_mics(args, meta, side):
    import numpy as np

    from vinejax.arraycheck import check_mics
    from vinejax.cli import CommandError
    from vinejax.geometry import load_mics

    if args.mics is None:
        if meta is None or meta.get("mics") is None:
            where = f"the sidecar {side} lists none" if meta is not None else "no sidecar"
            raise CommandError(f"give --mics MICS.json (microphone positions; {where})")
        source, name = meta["mics"], f"the microphone positions in {side}"
    else:
        source, name = args.mics, args.mics
    try:
        mics = np.asarray(load_mics(source), dtype=np.float64)
    except (OSError, ValueError, TypeError, KeyError) as exc:
        raise CommandError(f"cannot read microphone positions from {name}: {exc}") from None
    if mics.ndim != 2 or mics.shape[1] not in (2, 3) or mics.shape[0] < 2:
        raise CommandError(f"{name} must list at least 2 positions [x, y] or [x, y, z]")
    try:  # zero aperture, coincident microphones: refused before the WAV is read
        check_mics(mics, name=name)
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    return mics


def _read_wav(path: str):
    """``(fs, signals (M, T), frames missing from a truncated file)``: ``signals`` is a
    :class:`vinejax.wavio.WavStream` (header read, samples read a batch at a time by the
    localizer, so a recording of hours fits in memory) or, for encodings the numpy
    reader does not decode, SciPy's float32 array (SciPy's import alone costs ~0.3 s
    of the command's start-up)."""
    import numpy as np

    from vinejax.cli import CommandError
    from vinejax.wavio import open_wav, wav_to_float

    try:
        stream = open_wav(path)
    except FileNotFoundError:
        raise CommandError(f"no such file: {path}") from None
    except IsADirectoryError:
        raise CommandError(f"cannot read {path} as a WAV file: it is a directory") from None
    except (ValueError, OSError, EOFError):
        data, fs = _read_wav_scipy(path)
        if data.ndim == 1:
            data = data[:, None]
        if data.shape[0] == 0:
            raise CommandError(f"{path} holds no samples") from None
        return float(fs), np.ascontiguousarray(wav_to_float(data).T), 0
    if stream.frames == 0:
        raise CommandError(f"{path} holds no samples")
    return float(stream.fs), stream, int(stream.missing_frames)


def long_recording(path: str, frame: int, hop: int) -> bool:
    """Whether the recording holds more than :data:`LONG_FRAMES` frames (its WAV header
    only, no JAX; False when it cannot tell). Such a run is dominated by running the
    localizer, not compiling it (and a warm cache skips the compiling): XLA's fusion
    emitters stay on (``prefer_fast_compilation`` would cost ~20 % of the CPU time of a
    10 minute file with a warm cache)."""
    from vinejax.wavio import open_wav

    wav = path
    if os.path.isdir(path):
        try:
            with open(os.path.join(path, SIDECAR_NAME), encoding="utf-8") as fh:
                wav = os.path.join(path, str(json.load(fh).get("wav") or "audio.wav"))
        except (OSError, ValueError, AttributeError):
            return False
    try:
        with open_wav(wav) as w:
            n = w.frames
    except (OSError, ValueError):
        return False
    return n >= frame and 1 + (n - frame) // max(hop, 1) > LONG_FRAMES


def _head(signals, frames: int):
    """The first ``frames`` samples of every channel of an array or a WavStream."""
    return signals.head(frames) if hasattr(signals, "head") else signals[:, :frames]


def _read_wav_scipy(path: str):
    import struct

    from scipy.io import wavfile

    from vinejax.cli import CommandError

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", wavfile.WavFileWarning)
            fs, data = wavfile.read(path)
    except (ValueError, OSError, EOFError, struct.error) as exc:  # struct: a cut header
        raise CommandError(f"cannot read {path} as a WAV file: {exc}") from None
    return data, fs


# --------------------------------------------------------------------------- grid


class GridPlan:
    """A grid counted but not yet built: ``count`` candidates, ``build()`` makes them."""

    def __init__(self, count: int, build, what: str):
        self.count, self.build, self.what = count, build, what


def _plan_grid(spec: str | None, field: str, mics, search: str) -> GridPlan:
    """Parse ``--grid`` and count its candidates without allocating them."""

    from vinejax import grids
    from vinejax.cli import CommandError

    dim = mics.shape[1]
    if spec is None:
        spec = ",".join(f"{v:g}" for v in grids.default_grid_spec(field, dim))
    if spec.endswith((".json", ".npy")):
        return _plan_grid_file(spec, field, dim)
    try:
        parts = [float(v) for v in spec.split(",")]
    except ValueError:
        parts = []
    if field == "near":
        if len(parts) != 2:
            raise CommandError(
                f"bad --grid {spec!r}: the near field takes EXTENT,RESOLUTION in metres"
                " (e.g. 3,0.05) or a .json/.npy file of candidates"
            )
        extent, res = parts
        try:
            count = grids.cartesian_count(extent, res, dim)
        except ValueError as exc:
            raise CommandError(f"bad --grid {spec!r}: {exc}") from None
        if res > extent / 2:
            raise CommandError(
                f"bad --grid {spec!r}: a resolution of {res:g} m leaves fewer than 2 cells"
                f" across {extent:g} m; use a resolution below {extent / 2:g} m"
            )
        center = mics.mean(axis=0)

        def build():
            if search == "coarse-to-fine":  # an implicit lattice: never materialized
                from vinejax.srp import lattice

                return lattice(extent, res, center, dim)
            make = grids.near_grid_2d if dim == 2 else grids.near_grid_3d
            return make(extent, res, center)

        return GridPlan(
            count, build, f"a {extent:g} m {'square' if dim == 2 else 'cube'} at {res:g} m"
        )
    if len(parts) != 1 or not math.isfinite(parts[0]):
        what = (
            "azimuth STEP in degrees (e.g. 1)" if dim == 2 else "number of directions (e.g. 2000)"
        )
        raise CommandError(f"bad --grid {spec!r}: the far field takes one {what} or a grid file")
    (value,) = parts
    if dim == 2:
        if not 0 < value <= 180:
            raise CommandError(f"bad --grid {spec!r}: the azimuth step must be in (0, 180] degrees")
        count = int(round(360.0 / value))
        return GridPlan(count, lambda: grids.azimuth_grid(value), f"azimuth every {value:g} deg")
    if value != int(value) or value < 2:
        raise CommandError(f"bad --grid {spec!r}: the number of directions must be an integer >= 2")
    count = int(min(value, 2**62))
    return GridPlan(count, lambda: grids.sphere_grid(count), f"{count:,} directions")


def _plan_grid_file(spec: str, field: str, dim: int) -> GridPlan:
    import numpy as np

    from vinejax.cli import CommandError

    try:
        if spec.endswith(".npy"):
            g = np.load(spec, mmap_mode="r")  # the shape first: a huge file is not read yet
        else:
            with open(spec, encoding="utf-8") as fh:
                obj = json.load(fh)
            if isinstance(obj, dict) and "grid" in obj:
                obj = obj["grid"]
            g = np.asarray(obj, dtype=np.float64)
    except (OSError, ValueError, TypeError) as exc:
        raise CommandError(f"cannot read grid file {spec}: {exc}") from None
    if g.ndim != 2 or g.shape[1] != dim or g.dtype.kind not in "fiu":
        raise CommandError(
            f"grid file {spec} must hold a (G, {dim}) array of numbers, got shape {g.shape}"
            f" of {g.dtype}"
        )
    if g.shape[0] < 2:
        raise CommandError(f"grid file {spec} holds {g.shape[0]} candidate(s); give at least 2")

    def build():
        a = np.asarray(g, dtype=np.float32)
        if not np.all(np.isfinite(a)):
            raise CommandError(f"grid file {spec} contains NaN or inf")
        if field == "far" and np.max(np.abs(np.linalg.norm(a, axis=1) - 1)) > 1e-3:
            raise CommandError(
                f"grid file {spec}: far-field candidates must be unit vectors (directions);"
                " normalise them, or use --field near for positions"
            )
        return a

    return GridPlan(int(g.shape[0]), build, f"the {g.shape[0]:,} candidates of {spec}")


# --------------------------------------------------------------------------- run


def run(args: argparse.Namespace) -> int:
    opened: list = []  # the WAV stream, closed however the command ends
    try:
        return _run(args, opened)
    finally:
        for stream in opened:
            stream.close()


def _run(args: argparse.Namespace, opened: list) -> int:
    from vinejax.cli import CommandError, prefer_fast_compilation

    if not long_recording(args.recording, args.frame, args.hop):
        prefer_fast_compilation()  # a short job: compile time dominates (before JAX loads)
    import numpy as np

    localize_rescue.check_early(args, [args.recording, args.mics, args.grid])
    wav_path, meta, side = _locate(args.recording)
    # the rescue layer holds the whole recording: read it while JAX is imported
    prefetched = localize_rescue.Prefetch(wav_path) if localize_rescue.wanted(args) else None
    mics = _load_mics(args, meta, side)
    fs, signals, missing = _read_wav(wav_path)
    if hasattr(signals, "close"):
        opened.append(signals)
    from vinejax import grids, pipeline
    from vinejax.arraycheck import check_array, check_frame
    from vinejax.wavio import TruncatedWavWarning

    gaps: list[tuple[int, int]] = []
    notes: list[tuple[str, type]] = []
    if meta is not None:
        rate = meta.get("sample_rate")
        if rate is not None and rate != fs:
            raise CommandError(
                f"{side} says {rate} Hz but {wav_path} is sampled at {fs:g} Hz: the sidecar"
                " belongs to another recording; move it away"
            )
        frames = meta.get("frames")
        if not meta.get("complete", True) and isinstance(frames, int) and frames < signals.shape[1]:
            signals = _head(signals, max(frames, 0))
            notes.append(
                (
                    f"{side} says the recording was not closed (complete: false); localizing"
                    f" the {frames} samples it flushed",
                    pipeline.RecordingWarning,
                )
            )
        if signals.shape[1] == 0:
            raise CommandError(f"{wav_path} holds no samples (per {side})")
        gaps = _sidecar_gaps(meta, side, signals.shape[1])
    if signals.shape[0] != mics.shape[0]:
        raise CommandError(
            f"{wav_path} has {signals.shape[0]} channels but {args.mics or side} lists"
            f" {mics.shape[0]} microphones (channel k must be microphone k)"
        )
    if fs < pipeline.MIN_SAMPLE_RATE:
        raise CommandError(
            f"{wav_path} is sampled at {fs:g} Hz, too low to localize sound (at least"
            f" {pipeline.MIN_SAMPLE_RATE:g} Hz; microphones are recorded at 16-48 kHz)"
        )
    n_samples = signals.shape[1]
    if n_samples < args.frame:
        raise CommandError(
            f"{wav_path} holds {n_samples} samples ({n_samples / fs:.3g} s), fewer than one"
            f" --frame of {args.frame}: give a shorter --frame or a longer recording"
        )
    try:  # a frame shorter than the array's delays both ways wraps its GCC lags
        check_frame(mics, args.frame, fs, flag="--frame")
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    localize_rescue.check_window(args, fs, n_samples)  # --integrate vs --frame
    if args.band is not None:
        try:
            pipeline.check_band(args.band, fs, args.frame, name="--band")
        except ValueError as exc:
            raise CommandError(str(exc)) from None
    plan = _plan_grid(args.grid, args.field, mics, args.search)
    try:
        grids.check_grid_size(plan.count, mics.shape[0], search=args.search)
        grid = plan.build()
        band = "auto" if args.band is None else tuple(args.band)
        pipeline.resolve_band(band, grid, mics, args.field, fs, args.frame, name="--band")
        mics32 = mics.astype(np.float32)  # as the localizer sees them: one warning, not two
        if hasattr(grid, "corners"):  # implicit lattice, checked by its hull like the search
            check_array(
                mics32,
                grid.corners(),
                args.field,
                name=args.mics or side,
                resolution=grid.resolution,
            )
        else:
            check_array(mics32, grid, args.field, name=args.mics or side)
    except ValueError as exc:
        raise CommandError(f"--grid: {exc}" if "points (limit" in str(exc) else str(exc)) from None
    # warnings only now, so a refused command prints one line
    if missing:
        notes.append(
            (
                f"{wav_path} is truncated: its header promises {missing + n_samples} samples"
                f" per channel but the file holds {n_samples}; the last {missing}"
                f" ({missing / fs:.3g} s) are missing",
                TruncatedWavWarning,
            )
        )
    n_frames = 1 + (n_samples - args.frame) // args.hop
    if gaps:
        lost = sum(m for _, m in gaps)
        notes.append(
            (
                f"{side} lists {len(gaps)} gap(s) in the recording ({lost} samples,"
                f" {lost / fs:.3g} s missing): times are device time, frames spanning a gap"
                " are not localized",
                pipeline.RecordingWarning,
            )
        )
    for note, category in notes:
        warnings.warn(note, category, stacklevel=2)
    announce(plan, args, mics.shape[0], n_frames)
    if localize_rescue.wanted(args):  # issue 15: one evidence pass gives the frames too
        return localize_rescue.run(
            args, signals, mics, fs, grid, band, gaps, print_frames, prefetched
        )
    try:
        res = pipeline.localize(
            signals,
            mics,
            fs,
            field=args.field,
            grid=grid,
            frame=args.frame,
            hop=args.hop,
            method=args.method,
            band=band,
            search=args.search,
            gaps=gaps or None,
            cache=True,  # the compiled localizer on disk: a repeated configuration loads it
        )
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    print_frames(res, args, mics.shape[1])
    return 0


def announce(plan: GridPlan, args, n_mics: int, n_frames: int) -> None:
    """One line on stderr before a search long enough to wonder about."""
    from vinejax.grids import SECONDS_PER_POINT_PAIR

    pairs = n_mics * (n_mics - 1) // 2
    if args.search == "exhaustive":
        slower = 4 if args.method == "exact" else 1
        est = n_frames * plan.count * pairs * SECONDS_PER_POINT_PAIR * slower
        if plan.count > LARGE_GRID or est > LONG_RUN_S:
            print(
                f"vinejax localize: exhaustive search of {plan.what} ({plan.count:,} points x"
                f" {pairs} pairs) over {n_frames:,} frames: about {max(est, 0.1):.2g} s on one"
                " core after compiling",
                file=sys.stderr,
            )
    elif plan.count > LARGE_GRID:
        print(
            f"vinejax localize: coarse-to-fine search of {plan.what} ({plan.count:,} points)"
            f" over {n_frames:,} frames: building its levels and compiling takes seconds to"
            " a minute",
            file=sys.stderr,
        )


def print_frames(res, args, dim: int, scores=None, detected=None) -> None:
    """Per-frame rows (table or JSON); with ``scores``/``detected`` ``(L,)`` (the
    ``--false-alarm`` detector's), each row gains ``"score"`` and ``"detected"``."""
    out = sys.stdout
    far = args.field == "far"
    scored = scores is not None
    if args.json:  # the bytes of json.dumps(frame_record(...)) per row, ~10x faster
        lines = json_rows(res, far, dim, scores, detected)
        for a in range(0, len(lines), JSON_WRITE_ROWS):
            out.write("".join(lines[a : a + JSON_WRITE_ROWS]))
        return
    cols = (
        "azimuth_deg" + (" elevation_deg" if dim == 3 else "")
        if far
        else ("x_m      y_m" + ("      z_m" if dim == 3 else ""))
    )
    extra = f" {'score':>7} {'det':>3}" if scored else ""
    print(f"{'frame':>6} {'t_s':>8} {'power':>7}{extra}  {cols}", file=out)
    for i in range(len(res.times)):
        rec = frame_record(res, i, far, dim, scores, detected)
        if not rec["valid"]:
            print(f"{i:6d} {rec['t']:8.3f}  not localized: {rec['reason']}", file=out)
        else:
            vals = (
                [rec["azimuth_deg"]] + ([rec["elevation_deg"]] if "elevation_deg" in rec else [])
                if far
                else rec["position"]
            )
            det = ""
            if scored:
                score = "-" if rec["score"] is None else f"{rec['score']:7.3f}"
                det = f" {score:>7} {'yes' if rec['detected'] else 'no':>3}"
            print(
                f"{i:6d} {rec['t']:8.3f} {rec['power']:7.3f}{det}  "
                + " ".join(f"{v:8.3f}" for v in vals),
                file=out,
            )


def frame_record(res, i: int, far: bool, dim: int, scores=None, detected=None) -> dict:
    """Frame ``i``'s row as a dict (the table's values; ``--json`` prints
    ``json.dumps`` of it, built faster by :func:`json_rows`)."""
    from vinejax import grids

    est = res.estimates[i]
    gap = res.gap_samples
    rec = {"frame": i, "t": round(float(res.times[i]), 6)}
    if gap is not None and gap[i]:
        rec["gap_samples"] = int(gap[i])
    if not res.valid[i]:
        rec.update(valid=False, reason=res.reasons[i])
    else:
        rec.update(valid=True, power=round(float(res.power[i]), 4))
        if far:
            rec["azimuth_deg"] = round(math.degrees(float(grids.azimuth_of(est))), 3)
            if dim == 3:
                rec["elevation_deg"] = round(math.degrees(float(grids.elevation_of(est))), 3)
        else:
            rec["position"] = [round(float(v), 4) for v in est]
    if scores is not None:  # an invalid frame has no score and is never detected
        ok = bool(res.valid[i]) and math.isfinite(float(scores[i]))
        rec.update(score=round(float(scores[i]), 4) if ok else None)
        rec.update(detected=ok and bool(detected[i]))
    return rec


#: rows of --json output written to stdout at once
JSON_WRITE_ROWS = 4096


def _json_float(v: float) -> str:
    """``json.dumps(v)`` of a Python float (``NaN``, ``Infinity``, ``-Infinity`` as json)."""
    return repr(v) if math.isfinite(v) else json.dumps(v)


#: fraction digits of a value rounded to 4 decimals, trailing zeros stripped, by
#: ``N % 10**4``: ``_FRAC4[1200] == "12"``, ``_FRAC4[0] == "0"`` (filled on first use)
_FRAC: dict[int, list[str]] = {}


def json_numbers(values, digits: int) -> list[str]:
    """``json.dumps(round(float(v), digits))`` for each value of ``values`` (any shape,
    flattened in C order), as strings.

    float32 values take an exact shortcut: ``float64(v) * 10**digits`` is exact (a 24-bit
    mantissa times ``5**digits``, at most 38 bits for ``digits <= 6``), so its round half
    to even is the integer ``N`` that Python's correctly rounded ``round`` picks, and the
    shortest repr of ``N / 10**digits`` (the float ``round`` returns) is that decimal
    itself from 1e-4 to 1e11 (another decimal of at most ``digits`` places is
    10**-digits away, more than its spacing; repr writes an exponent below 1e-4).
    Other dtypes, non-finite values and those outside that range go through ``round``
    and ``repr`` one by one."""
    import numpy as np

    a = np.asarray(values)
    flat = a.reshape(-1)
    if a.dtype != np.float32 or not 0 <= digits <= 6:
        return [_json_float(round(float(v), digits)) for v in flat.tolist()]
    x = flat.astype(np.float64)
    scale = 10**digits
    n = np.rint(x * scale)  # exact product, half to even: Python's round
    odd = ~(np.abs(x) < 1e11)  # also NaN / inf
    if digits > 4:  # below 1e-4 repr writes an exponent (5e-05)
        odd |= (n != 0) & (np.abs(n) < 10 ** (digits - 4))
    q, r = np.divmod(np.abs(np.where(odd, 0.0, n)).astype(np.int64), scale)
    frac = _FRAC.get(digits)
    if frac is None:
        frac = _FRAC[digits] = [
            (f"{k:0{digits}d}".rstrip("0") or "0") if digits else "0" for k in range(scale)
        ]
    sign = np.signbit(x).tolist()
    out = [
        f"{'-' if s else ''}{qi}.{frac[ri]}"
        for s, qi, ri in zip(sign, q.tolist(), r.tolist(), strict=True)
    ]
    for i in np.flatnonzero(odd).tolist():
        out[i] = _json_float(round(float(x[i]), digits))
    return out


def json_rows(res, far: bool, dim: int, scores=None, detected=None) -> list[str]:
    """The ``--json`` rows of :func:`print_frames`: ``json.dumps(frame_record(res, i, ...))
    + "\\n"`` for every frame ``i``, the same bytes, built from strings
    (:func:`json_numbers`) instead of a dict and a ``json.dumps`` per frame (~20 us a
    row, a quarter second of a 10 minute recording).

    Keys in the order of the table's rows: ``frame``, ``t``, ``gap_samples`` (frames
    spanning a gap), ``valid`` and ``reason`` or ``power`` and ``position`` (near field)
    / ``azimuth_deg`` (and ``elevation_deg`` in 3D, far field), ``score`` and
    ``detected`` (with ``scores``).
    """
    import numpy as np

    from vinejax import grids

    n = len(res.times)
    times = [_json_float(round(t, 6)) for t in np.asarray(res.times, np.float64).tolist()]
    valid = np.asarray(res.valid).astype(bool).tolist()
    power = json_numbers(res.power, 4)
    gap = None if res.gap_samples is None else np.asarray(res.gap_samples).tolist()
    head = [f'{{"frame": {i}, "t": {times[i]}' for i in range(n)]
    if far:
        body = []
        for i in range(n):
            if not valid[i]:
                body.append(None)
                continue
            est = res.estimates[i]
            az = round(math.degrees(float(grids.azimuth_of(est))), 3)
            part = f', "azimuth_deg": {_json_float(az)}'
            if dim == 3:
                el = round(math.degrees(float(grids.elevation_of(est))), 3)
                part += f', "elevation_deg": {_json_float(el)}'
            body.append(part)
    else:
        d = np.shape(res.estimates)[-1] if n else dim
        pos = json_numbers(res.estimates, 4)
        body = [f', "position": [{", ".join(pos[i * d : (i + 1) * d])}]' for i in range(n)]
    if scores is not None:
        sc = np.asarray(scores, np.float64).tolist()
        det = np.asarray(detected).astype(bool).tolist()
    rows = []
    for i in range(n):
        row = head[i]
        if gap is not None and gap[i]:
            row += f', "gap_samples": {int(gap[i])}'
        if valid[i]:
            row += f', "valid": true, "power": {power[i]}{body[i]}'
        else:
            row += f', "valid": false, "reason": {json.dumps(res.reasons[i])}'
        if scores is not None:  # an invalid frame has no score and is never detected
            ok = valid[i] and math.isfinite(sc[i])
            score = _json_float(round(sc[i], 4)) if ok else "null"
            row += f', "score": {score}, "detected": {"true" if ok and det[i] else "false"}'
        rows.append(row + "}\n")
    return rows
