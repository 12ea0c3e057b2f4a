"""Ground truth from motion-capture CSV exports (e.g. PhaseSpace).

Two layouts are read:

* **long**: one row per (frame, marker), with a marker-id column and x, y, z
  columns (names configurable), optionally a confidence column;
* **wide**: one row per frame, columns ``<id>_x, <id>_y, <id>_z`` (also
  ``<id>.x`` or ``<id> x``).

Rows where a marker was not tracked (NaN, all-zero position as PhaseSpace
writes for lost LEDs, or confidence <= ``min_cond``) are ignored; the
remaining rows of each marker are averaged (static markers; one that moved more
than :data:`MOVING_TOLERANCE` gets a :class:`MocapWarning`). Units are converted
to metres and axes permuted/flipped with a spec such as ``"x,-z,y"`` (output
x, y, z taken from input x, -z, y: Y-up -> Z-up).
"""

from __future__ import annotations

import csv
import os
import re
import warnings
from pathlib import Path

import numpy as np

UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001, "in": 0.0254}

#: a marker whose tracked rows spread further than this (m, 95th percentile of the distance
#: from its median position) moved during the capture: its mean is not a static position
MOVING_TOLERANCE = 0.01


class MocapWarning(UserWarning):
    """The motion-capture data were read, but a marker is not what the import assumes."""


def parse_axes(spec: str) -> tuple[np.ndarray, np.ndarray]:
    """``"x,-z,y"`` -> (input index per output axis (3,), sign per output axis (3,))."""
    parts = [p.strip().lower() for p in spec.replace(" ", "").split(",")]
    idx, sign = [], []
    for p in parts:
        s = -1.0 if p.startswith("-") else 1.0
        a = p.lstrip("+-")
        if a not in ("x", "y", "z"):
            idx = []
            break
        idx.append("xyz".index(a))
        sign.append(s)
    if len(idx) != 3 or sorted(idx) != [0, 1, 2]:
        raise ValueError(
            f"axes must be a permutation of x,y,z with optional signs, e.g. 'x,y,z' or "
            f"'x,-z,y', got {spec!r}"
        )
    return np.array(idx), np.array(sign)


def _num(v: str) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return float("nan")


def load_mocap_csv(
    path: str | os.PathLike,
    *,
    id_column: str = "marker",
    xyz_columns: tuple[str, str, str] = ("x", "y", "z"),
    cond_column: str | None = None,
    min_cond: float = 0.0,
    units: str = "mm",
    axes: str = "x,y,z",
) -> dict[str, np.ndarray]:
    """Marker id -> mean position (3,) in metres, in the output axes.

    Args:
        path: CSV file (delimiter sniffed: comma, semicolon, tab).
        id_column: marker-id column of the long layout (case-insensitive);
            if absent, the wide layout is assumed.
        xyz_columns: position column names (long) or suffixes (wide).
        cond_column: optional confidence column (long); rows with cond <= min_cond drop.
        units: "m", "cm", "mm" or "in".
        axes: output axes from input axes, e.g. "x,-z,y".
    """
    if units not in UNITS:
        raise ValueError(f"units must be one of {sorted(UNITS)}, got {units!r}")
    ax_idx, ax_sign = parse_axes(axes)
    try:
        text = Path(path).read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text (CSV) file") from None
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise ValueError(f"{path}: empty motion-capture file")
    try:
        dialect = csv.Sniffer().sniff(lines[0], delimiters=",;\t")
    except csv.Error:
        dialect = csv.excel
    rows = list(csv.reader(lines, dialect))
    header = [h.strip() for h in rows[0]]
    low = [h.lower() for h in header]
    samples: dict[str, list[np.ndarray]] = {}

    if id_column.lower() in low:
        try:
            ci = [low.index(c.lower()) for c in xyz_columns]
        except ValueError:
            raise ValueError(
                f"{path}: the long layout (a {id_column!r} column) needs the position columns"
                f" {list(xyz_columns)}, not all found in header {header}"
            ) from None
        ii = low.index(id_column.lower())
        qi = None
        if cond_column is not None:
            if cond_column.lower() not in low:
                raise ValueError(
                    f"{path}: the confidence column {cond_column!r} is not in header {header}"
                )
            qi = low.index(cond_column.lower())
        for r in rows[1:]:
            if len(r) <= max(ci + [ii] + ([qi] if qi is not None else [])):
                continue
            if qi is not None and not _num(r[qi]) > min_cond:
                continue
            samples.setdefault(r[ii].strip(), []).append(np.array([_num(r[c]) for c in ci]))
    else:
        pat = re.compile(
            r"^(?P<id>.+?)[\s._:-]+(?P<ax>" + "|".join(map(re.escape, xyz_columns)) + r")$",
            re.IGNORECASE,
        )
        cols: dict[str, dict[int, int]] = {}
        for j, h in enumerate(header):
            m = pat.match(h)
            if m:
                ax = [c.lower() for c in xyz_columns].index(m["ax"].lower())
                cols.setdefault(m["id"].strip(), {})[ax] = j
        cols = {k: v for k, v in cols.items() if len(v) == 3}
        if not cols:
            raise ValueError(
                f"{path}: neither a {id_column!r} column (long layout) nor <id>_x/_y/_z "
                f"columns (wide layout) in header {header}"
            )
        for r in rows[1:]:
            for mid, js in cols.items():
                if max(js.values()) < len(r):
                    samples.setdefault(mid, []).append(np.array([_num(r[js[a]]) for a in range(3)]))

    out: dict[str, np.ndarray] = {}
    for mid, pts in samples.items():
        a = np.asarray(pts, dtype=np.float64)
        good = np.all(np.isfinite(a), axis=1) & np.any(a != 0.0, axis=1)
        if good.any():
            pts_m = a[good] * UNITS[units]
            spread = np.percentile(np.linalg.norm(pts_m - np.median(pts_m, axis=0), axis=1), 95)
            if spread > MOVING_TOLERANCE:
                warnings.warn(
                    f"{path}: marker {mid!r} moved during the capture (its {len(pts_m)}"
                    f" tracked rows lie up to {spread * 100:.3g} cm from their median, 95th"
                    f" percentile; tolerance {MOVING_TOLERANCE * 100:g} cm): its position is"
                    " their mean, as for a static marker; trim the capture to the static part",
                    MocapWarning,
                    stacklevel=2,
                )
            p = pts_m.mean(axis=0)
            out[mid] = p[ax_idx] * ax_sign
    if not out:
        raise ValueError(f"{path}: no marker has a valid (tracked) position")
    return out


def ground_truth(
    markers: dict[str, np.ndarray],
    mic_markers: list[str],
    source_marker: str,
    *,
    dims: int = 2,
) -> tuple[np.ndarray, np.ndarray]:
    """Pick microphone and source positions from ``markers``.

    Args:
        markers: marker id -> (3,) position (m), from :func:`load_mocap_csv`.
        mic_markers: marker id of each channel, in channel order.
        source_marker: marker id of the source (speaker).
        dims: 2 (x, y: the paper's planar experiments) or 3.

    Returns:
        mics (M, dims), source (dims,) in metres.
    """
    if dims not in (2, 3):
        raise ValueError(f"dims must be 2 or 3, got {dims}")
    missing = [m for m in [*mic_markers, source_marker] if m not in markers]
    if missing:
        raise ValueError(
            f"markers {missing} not in the motion-capture data; available: {sorted(markers)}"
        )
    mics = np.stack([markers[m][:dims] for m in mic_markers])
    return mics, np.asarray(markers[source_marker][:dims])
