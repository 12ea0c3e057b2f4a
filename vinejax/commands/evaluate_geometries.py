"""``vinejax evaluate-geometries``: hard-argmax errors of many geometries on one scenario set.

Examples::

    vinejax evaluate-geometries --preset linear circle sinusoid
    vinejax evaluate-geometries --mics design/results/study1_5mic_near_13db/best_path.json \\
        --preset circle --n-near 500 --distance 0.5 1.0 --snr 13 13 --mic-sigma 0.02
    vinejax evaluate-geometries --preset circle --n-near 0 --n-far 360 --stages 3 4 5 --json

Geometries are centred on their microphone centroid; sources are drawn relative
to it (+x = growth direction). All geometries must have the same microphone count.
"""

from __future__ import annotations

import argparse
import json


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the command's arguments."""
    parser.add_argument(
        "--mics",
        nargs="+",
        action="extend",
        default=[],
        metavar="FILE.json",
        help="array JSON files (object with key 'mics' or a bare list)",
    )
    parser.add_argument(
        "--preset",
        nargs="+",
        action="extend",
        default=[],
        metavar="NAME",
        help="geometry presets to include (e.g. linear circle sinusoid)",
    )
    parser.add_argument(
        "--n-mics",
        type=int,
        default=None,
        help="microphones of the presets (default: that of --mics, else 5)",
    )
    parser.add_argument("--placement", default="wall", help="preset placement (wall)")
    parser.add_argument("--n-near", type=int, default=200, help="near-field scenarios (200)")
    parser.add_argument("--n-far", type=int, default=0, help="far-field scenarios (0)")
    parser.add_argument(
        "--distance",
        nargs=2,
        type=float,
        default=(0.5, 1.0),
        metavar=("MIN", "MAX"),
        help="near-field source distance range, m (0.5 1.0)",
    )
    parser.add_argument(
        "--azimuth",
        nargs=2,
        type=float,
        default=(-180.0, 180.0),
        metavar=("MIN", "MAX"),
        help="source azimuth range, degrees",
    )
    parser.add_argument(
        "--snr",
        nargs=2,
        type=float,
        default=(13.0, 13.0),
        metavar=("MIN", "MAX"),
        help="SNR range at the array centre, dB (13 13)",
    )
    parser.add_argument("--noise", default="diffuse", choices=("diffuse", "white", "none"))
    parser.add_argument(
        "--mic-sigma",
        type=float,
        default=0.0,
        help="microphone position error, m per coordinate (0)",
    )
    parser.add_argument(
        "--stages",
        nargs="*",
        type=int,
        default=None,
        help="eversion stages (microphone counts) to evaluate (default: full)",
    )
    parser.add_argument("--grid-extent", type=float, default=3.0, help="near grid side, m (3)")
    parser.add_argument("--grid-resolution", type=float, default=0.05, help="near grid step, m")
    parser.add_argument("--seed", type=int, default=0, help="scenario seed (0)")
    parser.add_argument(
        "--devices",
        type=int,
        help="shard the geometries over N local devices (GPUs, or N CPU host devices);"
        " same table as the single-device run",
    )
    parser.add_argument("--json", action="store_true", help="print the table as JSON")


def run(args: argparse.Namespace) -> int:
    """Evaluate and print the table."""
    from vinejax import distributed, geometry
    from vinejax.cli import CommandError
    from vinejax.design import EvalConfig, ScenarioSpec, draw_scenarios, evaluate

    try:  # first, while JAX can still create CPU host devices
        mesh = distributed.mesh_for_devices(args.devices)
    except ValueError as exc:
        raise CommandError(f"--devices: {exc}") from None
    geos = {}
    try:
        for path in args.mics:
            geos[path] = geometry.load_mics(path)[:, :2]
        n_mics = args.n_mics or (next(iter(geos.values())).shape[0] if geos else 5)
        for name in args.preset:
            geos[name] = geometry.preset(name, n_mics=n_mics, placement=args.placement)
        if not geos:
            raise CommandError("give at least one geometry (--mics FILE or --preset NAME)")
        spec = ScenarioSpec(
            n_near=args.n_near,
            n_far=args.n_far,
            near_distance=tuple(args.distance),
            near_azimuth_deg=tuple(args.azimuth),
            far_azimuth_deg=tuple(args.azimuth),
            snr_db=tuple(args.snr),
            noise=args.noise,
            mic_sigma=args.mic_sigma,
        )
        cfg = EvalConfig(
            stages=tuple(args.stages) if args.stages else None,
            near_extent=args.grid_extent,
            near_resolution=args.grid_resolution,
        )
        scen = draw_scenarios(spec, n_mics, args.seed)
        res = evaluate(geos, scen, spec, cfg, mesh=mesh)
    except (ValueError, OSError) as exc:
        raise CommandError(str(exc)) from None
    if args.json:
        print(json.dumps(res.table, indent=2))
        return 0
    keys = [
        k
        for k in (
            "near_mean",
            "near_median",
            "near_rmse",
            "near_outlier_rate",
            "far_mean",
            "far_median",
            "far_rmse",
            "far_outlier_rate",
        )
        if k in res.table[0]
    ]
    print("geometry".ljust(28) + "mics " + " ".join(k.rjust(17) for k in keys))
    for r in res.table:
        print(
            str(r["geometry"])[:27].ljust(28)
            + str(r["n_mics"]).rjust(4)
            + " "
            + " ".join(f"{r[k]:17.4f}" for k in keys)
        )
    print("(near errors in m, far errors in degrees; outlier: > 0.3 m / > 10 deg)")
    return 0
