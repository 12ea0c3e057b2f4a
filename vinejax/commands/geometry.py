"""``vinejax geometry PRESET``: print (and plot / save as JSON) the microphones of a preset.

Examples::

    vinejax geometry circle
    vinejax geometry semicircle --placement wall --json --out semicircle.json
    vinejax geometry sinusoid --param wavelength=0.9 --plot sinusoid.png
    vinejax geometry paper-shapes --plot fig3.png
    vinejax geometry list

The JSON written by ``--json`` / ``--out`` is an object with key ``"mics"`` (M x D
positions, m), which other commands accept as ``--mics FILE`` (for ``paper-shapes`` it is
``{"arrays": {name: object}}``, one object per shape).
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

#: Names accepted besides the presets.
SPECIAL = ("list", "paper-shapes")
_PRESET_NAMES = (
    "linear",
    "double-linear",
    "double-linear-hairpin",
    "circle",
    "circle-arc",
    "sinusoid",
    "semicircle",
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the command's arguments."""
    parser.add_argument(
        "preset",
        metavar="PRESET",
        choices=_PRESET_NAMES + SPECIAL,
        help="array preset (" + ", ".join(_PRESET_NAMES) + "), 'paper-shapes' for the four "
        "shapes of the paper's Fig. 3, or 'list'",
    )
    parser.add_argument("--plot", metavar="FILE.png", help="write a figure of the array")
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    parser.add_argument("--out", metavar="FILE.json", help="write the JSON to FILE")
    parser.add_argument(
        "--placement",
        default="wall",
        choices=("wall", "body", "tail", "centerline"),
        help="microphone mounting placement (default: wall)",
    )
    parser.add_argument(
        "--mount",
        default="side",
        choices=("side", "top"),
        help="offset in the plane on the outer side (side) or along +z (top); default side",
    )
    parser.add_argument("--n-mics", type=int, default=5, help="number of microphones (5)")
    parser.add_argument(
        "--spacing", type=float, default=0.30, help="arc spacing between mics, m (0.30)"
    )
    parser.add_argument("--dim", type=int, default=2, choices=(2, 3), help="2D or 3D (2)")
    parser.add_argument(
        "--no-center",
        action="store_true",
        help="keep the path base at the origin (default: mic centroid at the origin)",
    )
    parser.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="preset parameter, e.g. radius=0.3, wavelength=0.9, ring=mics (repeatable)",
    )
    parser.add_argument(
        "--stages",
        action="store_true",
        help="also print the eversion stages (and plot them if --plot is given)",
    )
    parser.add_argument(
        "--clearance", type=float, default=0.0, help="deployment clearance past the tip, m (0)"
    )
    parser.add_argument(
        "--speed", type=float, default=None, help="growth speed, m/s: adds deployment times"
    )


def _parse_params(items: list[str]) -> dict[str, Any]:
    from vinejax.cli import CommandError

    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise CommandError(f"--param must look like KEY=VALUE; got {item!r}")
        key, value = item.split("=", 1)
        key = key.strip().replace("-", "_")
        low = value.strip().lower()
        if low in ("true", "false"):
            out[key] = low == "true"
            continue
        try:
            num = float(value)
            out[key] = int(num) if num.is_integer() and "." not in value else num
        except ValueError:
            out[key] = value.strip()
    return out


def _build(name: str, args: argparse.Namespace, params: dict[str, Any]):
    from vinejax import geometry as geo

    return geo.preset(
        name,
        n_mics=args.n_mics,
        spacing=args.spacing,
        placement=args.placement,
        dim=args.dim,
        centered=not args.no_center,
        mount=args.mount,
        **params,
    )


def _table(array, times=None) -> str:
    import numpy as np

    pos = np.round(np.asarray(array.positions(), dtype=np.float64), 4) + 0.0  # no "-0.0000"
    rank = np.empty(array.n_mics, dtype=int)
    rank[array.deploy_order()] = np.arange(array.n_mics)
    axes = "xyz"[: array.dim]
    head = "mic " + " ".join(f"{a + ' (m)':>9}" for a in axes) + "   path   s (m)  deploy"
    if times is not None:
        head += "  t (s)"
    lines = [f"# {array.name}: {array.n_mics} mics, {array.placement} placement", head]
    for i in range(array.n_mics):
        row = f"{i + 1:>3} " + " ".join(f"{v:9.4f}" for v in pos[i])
        row += f"   {array.mic_path[i] + 1:>4} {float(array.mic_s[i]):7.3f}  {rank[i] + 1:>6}"
        if times is not None:
            row += f"  {times[i]:5.2f}"
        lines.append(row)
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Run the command; returns the exit status."""
    from vinejax.cli import CommandError

    if args.preset == "list":
        from vinejax import geometry as geo

        for name, doc in geo.list_presets().items():
            print(f"{name:24s} {doc}")
        print(f"{'paper-shapes':24s} the four shapes of the paper's Fig. 3 (use with --plot)")
        return 0
    params = _parse_params(args.param)
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
    from vinejax import eversion as ev
    from vinejax import geometry as geo

    try:
        if args.preset == "paper-shapes":
            arrays = [_build(n, args, params) for n in geo.PAPER_SHAPES]
        else:
            arrays = [_build(args.preset, args, params)]
        times = None
        if args.speed is not None:
            times = [
                ev.deployment_times(a, speed=args.speed, clearance=args.clearance) for a in arrays
            ]
        stages = [ev.stage_arrays(a, clearance=args.clearance) for a in arrays]
    except ValueError as exc:
        raise CommandError(str(exc)) from None

    docs = []
    for k, a in enumerate(arrays):
        extra: dict[str, Any] = {"centered": not args.no_center, "mount": args.mount}
        if params:
            extra["params"] = params
        if times is not None:
            extra["deploy_times"] = [round(float(t), 6) for t in times[k]]
            extra["speed"] = args.speed
        if args.stages:
            extra["stages"] = [
                {
                    "n_mics": s.n_mics,
                    "indices": s.indices.tolist(),
                    "everted_length": s.everted_length,
                }
                for s in stages[k]
            ]
        docs.append(geo.array_to_dict(a, **extra))
    doc: Any = docs[0] if len(docs) == 1 else {"arrays": {d["preset"]: d for d in docs}}
    text = json.dumps(doc, indent=2)
    if args.json:
        print(text)
    else:
        for k, a in enumerate(arrays):
            print(_table(a, None if times is None else times[k]))
            if args.stages:
                for s in stages[k]:
                    idx = ", ".join(str(i + 1) for i in s.indices)
                    print(f"  stage {s.n_mics} mics [{idx}] from L = {s.everted_length:.3f} m")
    if args.out:
        try:
            with open(args.out, "w", encoding="utf-8") as fh:
                fh.write(text + "\n")
        except OSError as exc:
            raise CommandError(f"cannot write --out {args.out}: {exc}") from None
        print(f"wrote {args.out}", file=sys.stderr)
    if args.plot:
        from vinejax import plot_geometry as pg

        if args.preset == "paper-shapes":
            fig = pg.plot_paper_shapes(
                placement=args.placement,
                n_mics=args.n_mics,
                spacing=args.spacing,
                mount=args.mount,
            )
        elif args.stages:
            fig = pg.plot_stages(arrays[0], clearance=args.clearance)
        else:
            import matplotlib.pyplot as plt

            fig, ax = plt.subplots(figsize=(5.5, 5.5))
            pg.plot_array(arrays[0], ax, azimuth_rays=True)
        try:
            pg.save_figure(fig, args.plot)
        except OSError as exc:
            raise CommandError(f"cannot write --plot {args.plot}: {exc}") from None
        print(f"wrote {args.plot}", file=sys.stderr)
    return 0
