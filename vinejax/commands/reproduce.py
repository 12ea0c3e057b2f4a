"""``vinejax reproduce [EXPERIMENT...]``: rerun the paper's experiments in simulation.

Examples::

    vinejax reproduce --quick                      # all six, 20 frames per condition
    vinejax reproduce placement-ff config-ff --out out/repro
    vinejax reproduce --room 6 5 3 --rt60 0.3      # add a reverberant run (2nd column)
    vinejax reproduce --room-only --room 6 5 3     # only the reverberant run

Writes ``REPORT.md`` (one table per experiment: paper value | vinejax value), the
figures ``fig5_placement_ff.png`` ... ``fig10_demo.png`` and ``results.json`` to
``--out`` (default ``reproduce_out``).
"""

from __future__ import annotations

import argparse

_EXPERIMENTS = ("placement-ff", "placement-nf", "config-ff", "config-nf", "distance", "demo")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the command's arguments."""
    parser.add_argument(
        "experiments",
        nargs="*",
        metavar="EXPERIMENT",
        help="experiments to run (default all): " + ", ".join(_EXPERIMENTS),
    )
    parser.add_argument("--quick", action="store_true", help="20 frames per condition")
    parser.add_argument("--out", default="reproduce_out", help="output directory")
    parser.add_argument("--frames", type=int, help="frames per condition (default 300)")
    parser.add_argument(
        "--room",
        nargs=3,
        type=float,
        metavar=("LX", "LY", "LZ"),
        help="also run in a reverberant shoebox room of this size (m), e.g. 6 5 3",
    )
    parser.add_argument("--rt60", type=float, default=0.3, help="room RT60 in s (0.3)")
    parser.add_argument(
        "--room-only", action="store_true", help="skip the anechoic run (needs --room)"
    )
    parser.add_argument(
        "--mic-sigma",
        type=float,
        default=0.015,
        help="assumed-position error per coordinate in m (0.015; 0 for exact positions)",
    )
    parser.add_argument(
        "--no-placement-physics",
        action="store_true",
        help="ignore the wall/body/tail acoustic models (all mics in free field)",
    )
    parser.add_argument(
        "--plane-wave",
        action="store_true",
        help="far-field experiments with ideal plane waves instead of a speaker at 2 m",
    )
    parser.add_argument("--seed", type=int, default=0, help="random seed (0)")
    parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument(
        "--notes", metavar="FILE.md", help="append this markdown (e.g. a discussion) to the report"
    )
    parser.add_argument(
        "--report-only",
        metavar="RESULTS.json",
        help="rewrite the report and figures from a results.json of an earlier run",
    )


def run(args: argparse.Namespace) -> int:
    """Run the reproduction and write the report; prints the report path."""
    from vinejax.cli import CommandError
    from vinejax.reproduce import (
        Settings,
        check_findings,
        quick_settings,
        run_experiments,
        write_report,
    )

    if args.report_only:
        import json

        try:
            with open(args.report_only) as fh:
                data = json.load(fh)
            anechoic, room = data["anechoic"], data.get("room")
        except (OSError, ValueError, KeyError) as exc:
            raise CommandError(f"cannot read results from {args.report_only}: {exc}") from None
        for res in (anechoic, room):
            if res is not None:
                res["findings"] = check_findings(res)
        path = write_report(
            anechoic, args.out, room_results=room, figures=not args.no_figures, notes=_notes(args)
        )
        print(path)
        return 0

    bad = [e for e in args.experiments if e not in _EXPERIMENTS]
    if bad:
        raise CommandError(f"unknown experiment {bad[0]!r}: choose from {', '.join(_EXPERIMENTS)}")
    if args.room_only and args.room is None:
        raise CommandError("--room-only needs --room LX LY LZ")
    overrides = {
        "mic_sigma": args.mic_sigma,
        "placement_physics": not args.no_placement_physics,
        "far_source": "plane" if args.plane_wave else "point",
        "seed": args.seed,
        "rt60": args.rt60,
    }
    if args.frames is not None:
        overrides["n_frames"] = args.frames
        overrides["batch"] = min(100, args.frames)
    try:
        base = quick_settings(**overrides) if args.quick else Settings(**overrides).validate()
        names = list(args.experiments) or None
        progress = not args.no_progress
        anechoic = None if args.room_only else run_experiments(names, base, progress=progress)
        room = None
        if args.room is not None:
            import dataclasses

            rs = dataclasses.replace(base, room=tuple(args.room)).validate()
            room = run_experiments(names, rs, progress=progress)
    except (ValueError, ImportError) as exc:
        raise CommandError(str(exc)) from None
    if anechoic is None:
        anechoic, room = room, None
    path = write_report(
        anechoic, args.out, room_results=room, figures=not args.no_figures, notes=_notes(args)
    )
    n_ok = sum(f["holds"] for f in anechoic["findings"])
    print(f"{path}: {n_ok}/{len(anechoic['findings'])} paper findings reproduced")
    return 0


def _notes(args: argparse.Namespace) -> str | None:
    from vinejax.cli import CommandError

    if not args.notes:
        return None
    try:
        with open(args.notes) as fh:
            return fh.read()
    except OSError as exc:
        raise CommandError(f"cannot read --notes {args.notes}: {exc}") from None
