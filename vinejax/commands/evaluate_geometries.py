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

from vinejax.commands.argtypes import (
    finite_float,
    int_range,
    nonnegative_float,
    positive_float,
)

#: the most microphones of a preset (the cost grows with the M (M - 1) / 2 pairs)
MAX_MICS = 64
#: the most scenarios per field (frames are simulated and kept in memory)
MAX_SCENARIOS = 100_000


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the command's arguments."""
    parser.add_argument(
        "--mics",
        nargs="+",
        action="extend",
        default=[],
        metavar="FILE.json",
        help="array JSON files (object with key 'mics' or a bare list; default none)",
    )
    parser.add_argument(
        "--preset",
        nargs="+",
        action="extend",
        default=[],
        metavar="NAME",
        help="geometry presets to include, e.g. linear circle sinusoid (default none; give "
        "at least one --mics or --preset)",
    )
    parser.add_argument(
        "--n-mics",
        type=int_range(2, MAX_MICS),
        default=None,
        help=f"microphones of the presets, 2-{MAX_MICS} (default: that of the first --mics "
        "file, else 5)",
    )
    parser.add_argument(
        "--placement",
        default="wall",
        help="preset placement: centerline, wall, body or tail (default wall)",
    )
    parser.add_argument(
        "--n-near",
        type=int_range(0, MAX_SCENARIOS),
        default=200,
        help="near-field scenarios (default 200)",
    )
    parser.add_argument(
        "--n-far",
        type=int_range(0, MAX_SCENARIOS),
        default=0,
        help="far-field scenarios (default 0)",
    )
    parser.add_argument(
        "--distance",
        nargs=2,
        type=positive_float,
        default=(0.5, 1.0),
        metavar=("MIN", "MAX"),
        help="near-field source distance range, m, MIN <= MAX (default 0.5 1.0)",
    )
    parser.add_argument(
        "--azimuth",
        nargs=2,
        type=finite_float,
        default=(-180.0, 180.0),
        metavar=("MIN", "MAX"),
        help="source azimuth range, degrees, MIN <= MAX (default -180 180)",
    )
    parser.add_argument(
        "--snr",
        nargs=2,
        type=finite_float,
        default=(13.0, 13.0),
        metavar=("MIN", "MAX"),
        help="SNR range at the array centre, dB, MIN <= MAX (default 13 13)",
    )
    parser.add_argument(
        "--noise",
        default="diffuse",
        choices=("diffuse", "white", "none"),
        help="ambient noise field (default diffuse)",
    )
    parser.add_argument(
        "--mic-sigma",
        type=nonnegative_float,
        default=0.0,
        help="microphone position error, m per coordinate (default 0)",
    )
    parser.add_argument(
        "--stages",
        nargs="+",
        type=int_range(2, MAX_MICS),
        default=None,
        help="eversion stages (microphone counts, each 2..the array's count) to evaluate "
        "(default: the full array only)",
    )
    parser.add_argument(
        "--grid-extent",
        type=positive_float,
        default=3.0,
        help="near-field grid side, m (default 3)",
    )
    parser.add_argument(
        "--grid-resolution",
        type=positive_float,
        default=0.05,
        help="near-field grid step, m (default 0.05)",
    )
    parser.add_argument(
        "--seed", type=int_range(0, 2**31 - 1), default=0, help="scenario seed (default 0)"
    )
    parser.add_argument(
        "--devices",
        type=int,
        help="shard the geometries over N local devices (GPUs, or N CPU host devices);"
        " same table as the single-device run (default: one device)",
    )
    parser.add_argument(
        "--json", action="store_true", help="print the table as JSON (default: a text table)"
    )


def _check_args(args: argparse.Namespace) -> None:
    """Checks that need several values, before any JAX work."""
    from vinejax.cli import CommandError

    if not args.mics and not args.preset:
        raise CommandError("give at least one geometry (--mics FILE or --preset NAME)")
    if args.n_near + args.n_far == 0:
        raise CommandError("--n-near and --n-far are both 0: ask for at least one scenario")
    for flag, (lo, hi) in (
        ("--distance", args.distance),
        ("--azimuth", args.azimuth),
        ("--snr", args.snr),
    ):
        if lo > hi:
            raise CommandError(f"{flag} MIN MAX: MIN {lo:g} is above MAX {hi:g}")
    if args.placement not in _PLACEMENTS:
        raise CommandError(f"--placement {args.placement!r}: choose from {', '.join(_PLACEMENTS)}")
    _check_grid(args, args.n_mics or 5)


def _check_grid(args: argparse.Namespace, n_mics: int) -> None:
    """Refuse a near-field grid the evaluation cannot search (no allocation, no JAX)."""
    from vinejax import grids
    from vinejax.cli import CommandError

    if not args.n_near:
        return
    n_points = grids.cartesian_count(args.grid_extent, args.grid_resolution, 2)
    try:
        grids.check_grid_size(n_points, n_mics, search="exhaustive")
    except ValueError as exc:
        why = str(exc).split("; use")[0]
        raise CommandError(
            f"--grid-extent {args.grid_extent:g} --grid-resolution {args.grid_resolution:g}: "
            f"{why}; use a coarser --grid-resolution or a smaller --grid-extent"
        ) from None


_PLACEMENTS = ("centerline", "wall", "body", "tail")


def run(args: argparse.Namespace) -> int:
    """Evaluate and print the table."""
    from vinejax.cli import CommandError

    _check_args(args)
    import numpy as np

    from vinejax import distributed, geometry
    from vinejax.arraycheck import check_mics

    try:  # first, while JAX can still create CPU host devices
        mesh = distributed.mesh_for_devices(args.devices)
    except ValueError as exc:
        raise CommandError(f"--devices: {exc}") from None
    geos = {}
    try:
        for path in args.mics:
            mics = geometry.load_mics(path)
            check_mics(mics, name=f"--mics {path}")
            if mics.shape[1] == 3 and not np.allclose(mics[:, 2], mics[0, 2]):
                raise CommandError(
                    f"--mics {path}: the microphones are not in one horizontal plane (z "
                    "differs); evaluate-geometries scores planar arrays (x, y)"
                )
            check_mics(mics[:, :2], name=f"--mics {path}")
            geos[path] = mics[:, :2]
        counts = {p: g.shape[0] for p, g in geos.items()}
        if len(set(counts.values())) > 1:
            raise CommandError(
                "all geometries must have the same microphone count; --mics files have "
                + ", ".join(f"{p}: {n}" for p, n in counts.items())
            )
        n_file = next(iter(counts.values()), None)
        if args.n_mics is not None and n_file is not None and args.n_mics != n_file:
            raise CommandError(
                f"--n-mics {args.n_mics} differs from the {n_file} microphones of the --mics "
                "files (all geometries need the same count): drop --n-mics or change it"
            )
        n_mics = args.n_mics or n_file or 5
        bad = [s for s in args.stages or () if s > n_mics]
        if bad:
            raise CommandError(f"--stages {bad[0]}: the arrays have only {n_mics} microphones")
        _check_grid(args, n_mics)
        for name in args.preset:
            geos[name] = geometry.preset(name, n_mics=n_mics, placement=args.placement)
            check_mics(np.asarray(geos[name].positions())[:, :2], name=f"--preset {name}")
        from vinejax.design import EvalConfig, ScenarioSpec, draw_scenarios, evaluate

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
