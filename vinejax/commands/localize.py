"""``vinejax localize RECORDING.wav --mics MICS.json``: localize every frame of a WAV file."""

from __future__ import annotations

import argparse
import json
import math
import sys


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", help="multichannel WAV file; channel k is microphone k")
    p.add_argument("--mics", required=True, help='JSON: [[x, y], ...] or {"mics": [...]} (m)')
    p.add_argument("--field", choices=("near", "far"), default="near")
    p.add_argument(
        "--grid",
        help="near field: EXTENT,RESOLUTION in metres (default 3,0.05 centred on the array);"
        " far field: azimuth STEP in degrees (2D, default 1) or number of directions (3D,"
        " default 2000); or a .json/.npy file holding a (G, D) array of candidates",
    )
    p.add_argument("--frame", type=int, default=2048, help="frame length, samples (2048)")
    p.add_argument("--hop", type=int, default=2048, help="hop, samples (2048)")
    p.add_argument(
        "--band",
        type=float,
        nargs=2,
        metavar=("FMIN", "FMAX"),
        help="frequency band in Hz (default: the band the grid resolves without aliasing)",
    )
    p.add_argument("--method", choices=("fast", "exact"), default="fast")
    p.add_argument(
        "--search",
        choices=("exhaustive", "coarse-to-fine"),
        default="exhaustive",
        help="coarse-to-fine: hierarchical search for large 3D / sphere grids",
    )
    p.add_argument("--json", action="store_true", help="one JSON object per frame")


def _read_wav(path: str):
    """``(fs, signals (M, T) float32)``; numpy reader first (SciPy's import alone costs
    ~0.3 s of the command's start-up), SciPy for encodings it does not decode."""
    import numpy as np

    from vinejax.cli import CommandError
    from vinejax.wavio import read_wav, wav_to_float

    try:
        data, fs, _, _ = read_wav(path)
    except FileNotFoundError:
        raise CommandError(f"no such file: {path}") from None
    except IsADirectoryError:
        raise CommandError(f"cannot read {path} as a WAV file: it is a directory") from None
    except (ValueError, OSError, EOFError):
        data, fs = _read_wav_scipy(path)
    if data.ndim == 1:
        data = data[:, None]
    if data.shape[0] == 0:
        raise CommandError(f"{path} holds no samples")
    return float(fs), np.ascontiguousarray(wav_to_float(data).T)


def _read_wav_scipy(path: str):
    import warnings

    from scipy.io import wavfile

    from vinejax.cli import CommandError

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", wavfile.WavFileWarning)
            fs, data = wavfile.read(path)
    except (ValueError, OSError, EOFError) as exc:
        raise CommandError(f"cannot read {path} as a WAV file: {exc}") from None
    return data, fs


def _grid(spec: str | None, field: str, mics):
    import numpy as np

    from vinejax import grids, pipeline
    from vinejax.cli import CommandError

    if spec is None:
        return pipeline.default_grid(mics, field)
    dim = mics.shape[1]
    if spec.endswith((".json", ".npy")):
        try:
            g = np.load(spec) if spec.endswith(".npy") else np.asarray(json.load(open(spec)))
        except (OSError, ValueError) as exc:
            raise CommandError(f"cannot read grid file {spec}: {exc}") from None
        if g.ndim != 2 or g.shape[1] != dim:
            raise CommandError(f"grid file {spec} must hold a (G, {dim}) array, got {g.shape}")
        return g.astype(np.float32)
    try:
        parts = [float(v) for v in spec.split(",")]
        if field == "near":
            extent, res = parts
            center = mics.mean(axis=0)
            make = grids.near_grid_2d if dim == 2 else grids.near_grid_3d
            return make(extent, res, center)
        (value,) = parts
        return grids.azimuth_grid(value) if dim == 2 else grids.sphere_grid(int(value))
    except ValueError as exc:
        raise CommandError(f"bad --grid {spec!r}: {exc}") from None


def run(args: argparse.Namespace) -> int:
    from vinejax.cli import CommandError, prefer_fast_compilation

    prefer_fast_compilation()  # one-shot batch job: compile time dominates (before JAX loads)
    import numpy as np

    from vinejax import grids, pipeline
    from vinejax.geometry import load_mics

    try:
        mics = np.asarray(load_mics(args.mics), dtype=np.float64)
    except (OSError, ValueError, TypeError, KeyError) as exc:
        raise CommandError(f"cannot read microphone positions from {args.mics}: {exc}") from None
    if mics.ndim != 2 or mics.shape[1] not in (2, 3) or mics.shape[0] < 2:
        raise CommandError(f"{args.mics} must list at least 2 positions [x, y] or [x, y, z]")
    fs, signals = _read_wav(args.recording)
    if signals.shape[0] != mics.shape[0]:
        raise CommandError(
            f"{args.recording} has {signals.shape[0]} channels but {args.mics} lists"
            f" {mics.shape[0]} microphones (channel k must be microphone k)"
        )
    grid = _grid(args.grid, args.field, mics)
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
            band="auto" if args.band is None else tuple(args.band),
            search=args.search,
        )
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    out = sys.stdout
    far = args.field == "far"
    if not args.json:
        cols = (
            "azimuth_deg" + (" elevation_deg" if mics.shape[1] == 3 else "")
            if far
            else ("x_m      y_m" + ("      z_m" if mics.shape[1] == 3 else ""))
        )
        print(f"{'frame':>6} {'t_s':>8} {'power':>7}  {cols}", file=out)
    for i in range(len(res.times)):
        est = res.estimates[i]
        rec = {"frame": i, "t": round(float(res.times[i]), 6)}
        if not res.valid[i]:
            rec.update(valid=False, reason=res.reasons[i])
        else:
            rec.update(valid=True, power=round(float(res.power[i]), 4))
            if far:
                rec["azimuth_deg"] = round(math.degrees(float(grids.azimuth_of(est))), 3)
                if mics.shape[1] == 3:
                    rec["elevation_deg"] = round(math.degrees(float(grids.elevation_of(est))), 3)
            else:
                rec["position"] = [round(float(v), 4) for v in est]
        if args.json:
            print(json.dumps(rec), file=out)
        elif not rec["valid"]:
            print(f"{i:6d} {rec['t']:8.3f}  not localized: {rec['reason']}", file=out)
        else:
            vals = (
                [rec["azimuth_deg"]] + ([rec["elevation_deg"]] if "elevation_deg" in rec else [])
                if far
                else rec["position"]
            )
            print(
                f"{i:6d} {rec['t']:8.3f} {rec['power']:7.3f}  "
                + " ".join(f"{v:8.3f}" for v in vals),
                file=out,
            )
    return 0
