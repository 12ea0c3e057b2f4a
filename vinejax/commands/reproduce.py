"""``vinejax reproduce [EXPERIMENT...]``: rerun the paper's experiments in simulation.

Examples::

    vinejax reproduce --quick                      # all six, 20 frames per condition
    vinejax reproduce placement-ff config-ff --out out/repro
    vinejax reproduce --room 6 5 3 --rt60 0.3      # add a reverberant run (2nd column)
    vinejax reproduce --room-only --room 6 5 3     # only the reverberant run

Writes ``REPORT.md`` (one table per experiment: paper value | vinejax value), the
figures ``fig5_placement_ff.png`` ... ``fig10_demo.png`` and ``results.json`` to
``--out`` (default ``reproduce_out``). ``results.json`` and ``REPORT.md`` are rewritten
after every experiment (marked partial until the run ends), so an interrupted or failed
run keeps what is done. Everything is checked before the first experiment starts (the
arguments, ``--out``, ``--notes``, the room and pyroomacoustics for ``--room``).

Smallest real run (about a minute on 2 CPU cores, mostly compilation)::

    vinejax reproduce demo --frames 2 --no-figures
"""

from __future__ import annotations

import argparse
import sys

from vinejax.commands.argtypes import (
    check_writable,
    int_range,
    nonnegative_float,
    positive_float,
)

_EXPERIMENTS = ("placement-ff", "placement-nf", "config-ff", "config-nf", "distance", "demo")
#: the largest --frames: a condition's spectra are (frames, M, 1025) complex64 in memory
MAX_FRAMES = 5000
DEFAULT_RT60 = 0.3


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the command's arguments."""
    parser.add_argument(
        "experiments",
        nargs="*",
        metavar="EXPERIMENT",
        help="experiments to run (default all): " + ", ".join(_EXPERIMENTS),
    )
    parser.add_argument(
        "--quick", action="store_true", help="20 frames per condition (default 300)"
    )
    parser.add_argument(
        "--out",
        default="reproduce_out",
        metavar="DIR",
        help="output folder, new or existing (default reproduce_out)",
    )
    parser.add_argument(
        "--frames",
        type=int_range(1, MAX_FRAMES),
        help=f"frames per condition, 1-{MAX_FRAMES} (default 300, 20 with --quick; the demo "
        "keeps at least 8 per stage); `demo --frames 2` is the smallest real run",
    )
    parser.add_argument(
        "--room",
        nargs=3,
        type=positive_float,
        metavar=("LX", "LY", "LZ"),
        help="also run in a reverberant shoebox room of this size (m, each > 0, LZ > 1 m), "
        'e.g. 6 5 3; needs pyroomacoustics: pip install "vinejax[room]"',
    )
    parser.add_argument(
        "--rt60",
        type=positive_float,
        default=None,
        help=f"reverberation time of the --room run in s (default {DEFAULT_RT60}); only with "
        "--room; must be reachable in that room (checked before the run)",
    )
    parser.add_argument(
        "--room-only", action="store_true", help="skip the anechoic run (needs --room)"
    )
    parser.add_argument(
        "--mic-sigma",
        type=nonnegative_float,
        default=0.015,
        help="assumed-position error per coordinate in m (default 0.015; 0 for exact positions)",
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
    parser.add_argument(
        "--seed", type=int_range(0, 2**31 - 1), default=0, help="random seed (default 0)"
    )
    parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    parser.add_argument(
        "--no-progress",
        action="store_true",
        help="no progress bar (one line per finished experiment is still printed on stderr)",
    )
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

    # --- every check before any work (nothing imports JAX until the runs start)
    bad = [e for e in args.experiments if e not in _EXPERIMENTS]
    if bad:
        raise CommandError(f"unknown experiment {bad[0]!r}: choose from {', '.join(_EXPERIMENTS)}")
    if args.room_only and args.room is None:
        raise CommandError("--room-only needs --room LX LY LZ")
    if args.rt60 is not None and args.room is None:
        raise CommandError(
            "--rt60 sets the reverberation of the --room run: give --room LX LY LZ too "
            "(without --room the run is anechoic)"
        )
    if args.report_only and (args.room is not None or args.experiments):
        raise CommandError(
            "--report-only rewrites an earlier run's report: it takes no experiments or --room"
        )
    check_writable(args.out, "--out", directory=True)
    notes = _notes(args)
    if args.report_only:
        return _report_only(args, notes)

    from vinejax.reproduce import Settings, quick_settings, unfit_conditions

    overrides = {
        "mic_sigma": args.mic_sigma,
        "placement_physics": not args.no_placement_physics,
        "far_source": "plane" if args.plane_wave else "point",
        "seed": args.seed,
        "rt60": DEFAULT_RT60 if args.rt60 is None else args.rt60,
    }
    if args.frames is not None:
        overrides["n_frames"] = args.frames
        overrides["batch"] = min(100, args.frames)
    names = list(args.experiments) or None
    try:
        base = quick_settings(**overrides) if args.quick else Settings(**overrides).validate()
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    room_settings = None
    if args.room is not None:
        import dataclasses

        from vinejax.room import INSTALL_HINT, pyroomacoustics_available

        room_txt = "--room " + " ".join(f"{v:g}" for v in args.room)
        try:
            room_settings = dataclasses.replace(base, room=tuple(args.room)).validate()
        except ValueError as exc:
            raise CommandError(f"{room_txt} --rt60 {base.rt60:g}: {exc}") from None
        if not pyroomacoustics_available():
            raise CommandError(
                f"{room_txt} renders the room with pyroomacoustics, which is not installed: "
                f"{INSTALL_HINT} (or run without --room)"
            )
        skipped, total = unfit_conditions(names, room_settings)
        if skipped == total:
            raise CommandError(
                f"{room_txt}: no condition fits (every source with its array needs 0.3 m "
                "from the walls): give a larger room"
            )
        if skipped:
            _say(
                f"vinejax reproduce: note: {skipped} of {total} room conditions do not fit in "
                f"the {' x '.join(f'{v:g}' for v in args.room)} m room (0.3 m from the walls) "
                "and are skipped (shown as '-' in the room column)",
                False,
            )
    return _run(args, base, room_settings, names, notes)


def _run(args, base, room_settings, names, notes) -> int:
    import time

    from vinejax.cli import CommandError
    from vinejax.reproduce import EXPERIMENTS, build_conditions, run_experiments, write_report

    progress = not args.no_progress
    todo = list(names or EXPERIMENTS)
    runs = ([] if args.room_only else [("anechoic", base)]) + (
        [("room", room_settings)] if room_settings is not None else []
    )
    n_cond = sum(len(build_conditions(nm, base)) for nm in todo)
    _say(
        f"vinejax reproduce: {len(todo)} experiment(s) ({', '.join(todo)}), {n_cond} conditions, "
        f"{base.n_frames} frames per condition, {' + '.join(r for r, _ in runs)} run; results "
        f"in {args.out} after each experiment",
        progress,
    )
    done: dict[str, dict] = {}
    n_total = len(todo) * len(runs)
    t0 = time.perf_counter()

    def write(status=None, figures=False):
        anechoic, room = done.get("anechoic"), done.get("room")
        if anechoic is None:
            anechoic, room = room, None
        return write_report(
            anechoic,
            args.out,
            room_results=room,
            figures=figures,
            notes=notes,
            status=status,
        )

    def finished(kind):
        def cb(name, res):
            done[kind] = res
            n_done = sum(len(r["experiments"]) for r in done.values())
            exp = res["experiments"][name]
            write(
                status=f"Partial results: {n_done} of {n_total} experiment runs done "
                "(the run is in progress, or was interrupted)"
            )
            _say(
                f"vinejax reproduce: experiment {name} ({kind}) done ({exp['runtime_s']:.0f} s), "
                f"{n_done} of {n_total}; {time.perf_counter() - t0:.0f} s so far",
                progress,
            )

        return cb

    try:
        for kind, settings in runs:
            done[kind] = run_experiments(
                names, settings, progress=progress, on_experiment=finished(kind)
            )
    except (ValueError, ImportError) as exc:
        kept = f" (the finished experiments are in {args.out})" if done else ""
        raise CommandError(f"{exc}{kept}") from None
    path = write(figures=not args.no_figures)
    main = done.get("anechoic") or done["room"]
    n_ok = sum(f["holds"] for f in main["findings"])
    print(f"{path}: {n_ok}/{len(main['findings'])} paper findings reproduced")
    return 0


def _report_only(args: argparse.Namespace, notes: str | None) -> int:
    import json

    from vinejax.cli import CommandError
    from vinejax.reproduce import check_findings, write_report

    try:
        with open(args.report_only) as fh:
            data = json.load(fh)
        anechoic, room = data["anechoic"], data.get("room")
        for res in (anechoic, room):
            if res is not None:
                res["findings"] = check_findings(res)
        path = write_report(
            anechoic,
            args.out,
            room_results=room,
            figures=not args.no_figures,
            notes=notes,
            status=data.get("status"),
        )
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise CommandError(f"cannot read results from {args.report_only}: {exc!r}") from None
    print(path)
    return 0


def _say(msg: str, bar: bool) -> None:
    """One line on stderr (above the progress bar when one is shown)."""
    if bar:
        from tqdm import tqdm

        tqdm.write(msg, file=sys.stderr)
    else:
        print(msg, file=sys.stderr, flush=True)


def _notes(args: argparse.Namespace) -> str | None:
    from vinejax.cli import CommandError

    if not args.notes:
        return None
    try:
        with open(args.notes) as fh:
            return fh.read()
    except (OSError, UnicodeDecodeError) as exc:
        raise CommandError(f"cannot read --notes {args.notes}: {exc}") from None
