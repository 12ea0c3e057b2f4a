"""``vinejax design``: optimise a vine path for expected localization error.

Examples::

    vinejax design                                   # built-in study1_5mic_near_13db
    vinejax design --config design/study2_7mic_mixed_eversion.toml
    vinejax design --config my.toml --out /tmp/my_study --steps 40
    vinejax design --config design/study4_5mic_sector_forward.toml --reevaluate
    vinejax design --config smoke --out /tmp/smoke --steps 2   # smallest real run

``--config`` takes a study TOML file or the name of a built-in study (the repository's
``design/*.toml`` ship with the package, so they work after a plain install from any
folder; ``smoke`` is a tiny study for a quick end-to-end check).

Writes into ``--out`` (default ``design/results/<study name>`` under the current folder):
``best_path.json`` (key ``mics``: what ``--mics`` options read) and ``history.json`` as
soon as the optimisation has picked its result, then ``evaluation.md`` /
``evaluation.json`` (held-out hard-argmax comparison against the paper presets),
``design.png`` and ``summary.json``. What the run is doing is printed on stderr (also
with ``--quiet``, which only drops the progress bar).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vinejax.commands.argtypes import check_writable, int_range

DEFAULT_CONFIG = "study1_5mic_near_13db"
#: the most optimizer steps --steps accepts (the studies use 150-300)
MAX_STEPS = 100_000


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the command's arguments."""
    parser.add_argument(
        "--config",
        metavar="NAME.toml",
        default=DEFAULT_CONFIG,
        help="study TOML file, or a built-in study: study1_5mic_near_13db, "
        "study2_7mic_mixed_eversion, study3_5mic_sector_realistic, "
        f"study4_5mic_sector_forward, smoke (tiny) (default {DEFAULT_CONFIG})",
    )
    parser.add_argument(
        "--out",
        metavar="DIR",
        help="output folder, new or existing (default design/results/<study name>)",
    )
    parser.add_argument(
        "--steps",
        type=int_range(1, MAX_STEPS),
        help="override the optimizer's step count (default: the study's [optimizer] steps)",
    )
    parser.add_argument(
        "--quiet",
        action="store_true",
        help="no progress bar (the phases are still named on stderr)",
    )
    parser.add_argument(
        "--reevaluate",
        action="store_true",
        help="skip the optimisation: redo the held-out evaluation of the best_path.json "
        "already in --out (tables, targets, paired differences) with the current code",
    )


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def run(args: argparse.Namespace) -> int:
    """Run the study and print the held-out table."""
    from vinejax.cli import CommandError

    if args.reevaluate and args.steps is not None:
        raise CommandError("--steps has no effect with --reevaluate (nothing is optimised)")
    from vinejax.design.study import find_study, load_study, reevaluate_study, run_study

    try:
        study = load_study(find_study(args.config))
    except ValueError as exc:
        raise CommandError(f"--config: {exc}") from None
    out = Path(args.out) if args.out else Path("design/results") / study.name
    check_writable(str(out), "--out", directory=True)
    try:
        if args.reevaluate:
            summary = reevaluate_study(study, out, log=_log)
            print((out / "evaluation.md").read_text())
            print(f"held-out evaluation {summary['evaluation_s']:.1f} s; results in {out}")
            return 0
        summary = run_study(study, out, progress=not args.quiet, steps=args.steps, log=_log)
    except (ValueError, FloatingPointError) as exc:
        raise CommandError(str(exc)) from None
    print((out / "evaluation.md").read_text())
    print(
        f"optimisation {summary['optimization_s']:.1f} s, held-out evaluation "
        f"{summary['evaluation_s']:.1f} s, total {summary['total_s']:.1f} s; results in {out}"
    )
    return 0
