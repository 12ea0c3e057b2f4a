"""Figures of SRP maps and estimates (matplotlib, Agg-safe; imported lazily)."""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["plot_near_map", "plot_far_map"]


def _grid_image(grid: np.ndarray, values: np.ndarray):
    """Reshape a regular 2D grid's values into an image (x-major grids from vinejax.grids)."""
    xs = np.unique(np.round(grid[:, 0], 9))
    ys = np.unique(np.round(grid[:, 1], 9))
    if xs.size * ys.size != grid.shape[0]:
        return None
    return xs, ys, values.reshape(xs.size, ys.size).T


def plot_near_map(
    ax: Any,
    map_: np.ndarray,
    grid: np.ndarray,
    mics: np.ndarray,
    *,
    truth: np.ndarray | None = None,
    estimates: np.ndarray | None = None,
    title: str | None = None,
) -> Any:
    """Near-field SRP map (``map_ (G,)`` over a regular 2D ``grid (G, 2)``) with the
    array ``mics (M, 2)``, the true source and the estimate(s) ``(L, 2)``."""
    grid = np.asarray(grid)
    img = _grid_image(grid, np.asarray(map_))
    if img is not None:
        xs, ys, z = img
        dx, dy = (xs[1] - xs[0]) / 2, (ys[1] - ys[0]) / 2
        im = ax.imshow(
            z,
            origin="lower",
            extent=(xs[0] - dx, xs[-1] + dx, ys[0] - dy, ys[-1] + dy),
            cmap="magma",
            aspect="equal",
        )
    else:
        im = ax.scatter(grid[:, 0], grid[:, 1], c=map_, s=4, cmap="magma")
    ax.figure.colorbar(im, ax=ax, fraction=0.046, pad=0.04, label="SRP-PHAT (pair units)")
    ax.plot(mics[:, 0], mics[:, 1], "o", color="cyan", mec="k", ms=7, label="microphones")
    for k, (x, y) in enumerate(mics[:, :2]):
        ax.annotate(str(k + 1), (x, y), xytext=(4, 4), textcoords="offset points", color="cyan")
    if estimates is not None:
        est = np.atleast_2d(estimates)
        ax.plot(est[:, 0], est[:, 1], "+", color="lime", ms=8, label="estimates")
    if truth is not None:
        ax.plot(truth[0], truth[1], "x", color="white", ms=12, mew=2.5, label="true source")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    if title:
        ax.set_title(title)
    ax.legend(loc="lower left", fontsize=7, framealpha=0.6)
    return ax


def plot_far_map(
    ax: Any,
    map_: np.ndarray,
    grid: np.ndarray,
    *,
    truth_deg: float | None = None,
    estimate_deg: float | None = None,
    title: str | None = None,
) -> Any:
    """Far-field SRP map over an azimuth circle on a polar axis."""
    az = np.arctan2(grid[:, 1], grid[:, 0])
    order = np.argsort(az)
    m = np.asarray(map_)[order]
    ax.plot(np.append(az[order], az[order][0]), np.append(m, m[0]), color="C0")
    top = float(np.max(m))
    if truth_deg is not None:
        ax.plot([np.radians(truth_deg)] * 2, [0, top], color="k", lw=2, label="true")
    if estimate_deg is not None:
        ax.plot([np.radians(estimate_deg)] * 2, [0, top], "--", color="C3", lw=2, label="estimate")
    if title:
        ax.set_title(title, fontsize=9)
    ax.legend(loc="lower left", fontsize=7)
    return ax
