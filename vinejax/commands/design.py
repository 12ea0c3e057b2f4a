"""``vinejax design``: optimise a vine path for expected localization error.

Examples::

    vinejax design                                   # design/study1_5mic_near_13db.toml
    vinejax design --config design/study2_7mic_mixed_eversion.toml
    vinejax design --config my.toml --out /tmp/my_study --steps 40
    vinejax design --config design/study4_5mic_sector_forward.toml --reevaluate

Writes into ``--out`` (default ``design/results/<study name>``): ``best_path.json``
(key ``mics``: what ``--mics`` options read), ``history.json``, ``evaluation.md`` /
``evaluation.json`` (held-out hard-argmax comparison against the paper presets),
``design.png`` and ``summary.json``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

DEFAULT_CONFIG = "design/study1_5mic_near_13db.toml"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the command's arguments."""
    parser.add_argument(
        "--config",
        metavar="NAME.toml",
        default=DEFAULT_CONFIG,
        help=f"study file (default {DEFAULT_CONFIG})",
    )
    parser.add_argument(
        "--out", metavar="DIR", help="output folder (default design/results/<study name>)"
    )
    parser.add_argument("--steps", type=int, help="override the optimizer's step count")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument(
        "--reevaluate",
        action="store_true",
        help="skip the optimisation: redo the held-out evaluation of the best_path.json "
        "already in --out (tables, targets, paired differences) with the current code",
    )


def run(args: argparse.Namespace) -> int:
    """Run the study and print the held-out table."""
    from vinejax.cli import CommandError
    from vinejax.design.study import load_study, reevaluate_study, run_study

    if args.steps is not None and args.steps < 1:
        raise CommandError(f"--steps must be >= 1, got {args.steps}")
    try:
        study = load_study(args.config)
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    out = Path(args.out) if args.out else Path("design/results") / study.name
    if args.reevaluate and args.steps is not None:
        raise CommandError("--steps has no effect with --reevaluate (nothing is optimised)")
    try:
        if args.reevaluate:
            summary = reevaluate_study(study, out)
            print((out / "evaluation.md").read_text())
            print(f"held-out evaluation {summary['evaluation_s']:.1f} s; results in {out}")
            return 0
        summary = run_study(study, out, progress=not args.quiet, steps=args.steps)
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    print((out / "evaluation.md").read_text())
    print(
        f"optimisation {summary['optimization_s']:.1f} s, held-out evaluation "
        f"{summary['evaluation_s']:.1f} s, total {summary['total_s']:.1f} s; results in {out}"
    )
    return 0
