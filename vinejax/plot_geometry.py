"""Figures of vine arrays: path, body outline, microphones, deployment order; the Fig. 3 panel.

matplotlib and vinejax.geometry (JAX) are imported inside the functions, so importing
this module is cheap (a command checks its --plot name with :func:`check_figure_path`
first). 3D arrays are drawn as their xy projection.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # JAX is imported by the functions that draw, not by this module
    from vinejax import geometry as geo

__all__ = [
    "LABEL_LIMIT",
    "MAX_STAGE_PANELS",
    "check_figure_path",
    "plot_array",
    "plot_paper_shapes",
    "plot_stages",
    "save_figure",
]

#: plot_array labels every microphone of arrays up to this size by default
LABEL_LIMIT = 40
#: plot_stages draws one 3.2-inch panel per stage; more than this is refused (the figure
#: would be wider than a screen, and past ~130 panels wider than matplotlib can render)
MAX_STAGE_PANELS = 12


def _outline(xy: np.ndarray, half_width: float) -> tuple[np.ndarray, np.ndarray]:
    """Left and right body edges (n, 2) of a centreline polyline (n, 2)."""
    tan = np.gradient(xy, axis=0)
    norm = np.linalg.norm(tan, axis=1, keepdims=True)
    tan = tan / np.where(norm > 0, norm, 1.0)
    nrm = np.stack([-tan[:, 1], tan[:, 0]], axis=1)
    return xy + half_width * nrm, xy - half_width * nrm


def plot_array(
    array: geo.VineArray,
    ax: Any = None,
    *,
    body: bool = True,
    labels: bool | None = None,
    everted_length: float | None = None,
    clearance: float = 0.0,
    azimuth_rays: bool = False,
    title: str | None = None,
    n: int = 400,
) -> Any:
    """Draw an array: centreline, body outline, microphones (index labels, deployment order).

    Args:
      array: the array to draw (2D, or 3D drawn in the xy plane).
      ax: matplotlib Axes; a new figure is made if None.
      body: draw the inflated body outline (width ``array.diameter``).
      labels: label microphones ``1..M`` (index + 1); when the deployment order differs
        from the index order the rank is added as ``i (d#k)``. Default (None): label up to
        :data:`LABEL_LIMIT` microphones (more labels overlap into a blot and take seconds
        each hundred to draw).
      everted_length: if given (m), draw the body only up to that everted length, deployed
        microphones filled and the others hollow.
      clearance: deployment clearance (m) used with ``everted_length``.
      azimuth_rays: draw reference azimuth rays every 30 deg from the origin.
      title: axes title (default: the array name and placement).
      n: centreline samples per path.

    Returns:
      The Axes.
    """
    import matplotlib.pyplot as plt

    from vinejax import geometry as geo

    if not isinstance(array, geo.VineArray):
        raise ValueError(f"array must be a VineArray; got {type(array).__name__}")
    if ax is None:
        _, ax = plt.subplots(figsize=(5, 5))
    cmap = plt.get_cmap("viridis")
    half = 0.5 * array.diameter
    pos = np.asarray(array.positions(), dtype=np.float64)[:, :2]
    order = array.deploy_order()
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    m = array.n_mics
    if azimuth_rays:
        r = 1.15 * max(0.5, float(np.max(np.linalg.norm(pos, axis=1))) + half)
        for deg in range(0, 360, 30):
            a = math.radians(deg)
            ax.plot([0, r * math.cos(a)], [0, r * math.sin(a)], color="0.85", lw=0.6, zorder=0)
            lab = deg if deg <= 180 else deg - 360
            ax.text(
                1.06 * r * math.cos(a),
                1.06 * r * math.sin(a),
                f"{lab}\N{DEGREE SIGN}",
                ha="center",
                va="center",
                fontsize=6,
                color="0.5",
            )
    for k, path in enumerate(array.paths):
        length = float(geo.path_length(path))
        s = np.linspace(0.0, length, n)
        xy = np.asarray(geo.point_at(path, s), dtype=np.float64)[:, :2]
        grown = np.ones(n, dtype=bool)
        if everted_length is not None:
            lk = float(everted_length) - float(array.path_start[k])
            grown = s <= lk
        if body:
            left, right = _outline(xy, half)
            poly = np.concatenate([left[grown], right[grown][::-1]])
            if poly.shape[0] > 2:
                ax.fill(poly[:, 0], poly[:, 1], color="tan", alpha=0.35, lw=0, zorder=1)
                ax.plot(left[grown, 0], left[grown, 1], color="peru", lw=0.8, zorder=2)
                ax.plot(right[grown, 0], right[grown, 1], color="peru", lw=0.8, zorder=2)
        ax.plot(xy[grown, 0], xy[grown, 1], color="k", lw=1.0, ls="-", zorder=3)
        if not np.all(grown):
            ax.plot(xy[~grown, 0], xy[~grown, 1], color="0.6", lw=0.8, ls=":", zorder=3)
        ax.plot(xy[0, 0], xy[0, 1], marker="s", color="k", ms=5, zorder=4)
        ax.annotate(
            f"base {k + 1}" if len(array.paths) > 1 else "base",
            xy[0],
            fontsize=7,
            xytext=(-6, -3),
            textcoords="offset points",
            ha="right",
            va="top",
            color="0.3",
        )
    deployed = np.ones(m, dtype=bool)
    if everted_length is not None:
        need = np.asarray(array.deploy_s, dtype=np.float64) + clearance
        deployed = need <= float(everted_length)
    colors = cmap(rank / max(m - 1, 1))
    ax.scatter(
        pos[deployed, 0], pos[deployed, 1], c=colors[deployed], s=60, edgecolors="k", zorder=5
    )
    if np.any(~deployed):
        ax.scatter(
            pos[~deployed, 0],
            pos[~deployed, 1],
            facecolors="none",
            edgecolors=colors[~deployed],
            s=60,
            zorder=5,
        )
    if labels is None:
        labels = m <= LABEL_LIMIT
    if labels:
        in_order = np.array_equal(order, np.arange(m))
        for i in range(m):
            txt = str(i + 1) if in_order else f"{i + 1} (d#{rank[i] + 1})"
            ax.annotate(
                txt, pos[i], xytext=(6, 6), textcoords="offset points", fontsize=8, zorder=6
            )
    if azimuth_rays:
        ax.set_xlim(-1.15 * r, 1.15 * r)
        ax.set_ylim(-1.15 * r, 1.15 * r)
    ax.set_aspect("equal")
    ax.grid(True, lw=0.3, alpha=0.5)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    if title is None:
        title = f"{array.name} ({array.placement})"
        if everted_length is not None:
            title += f", L = {float(everted_length):.2f} m"
    ax.set_title(title, fontsize=9)
    return ax


def plot_paper_shapes(
    *, placement: str = "wall", fig: Any = None, azimuth_rays: bool = True, **preset_kw: Any
) -> Any:
    """A 2 x 2 panel of the paper's four configurations (like its Fig. 3).

    Args:
      placement: mounting placement for all four presets.
      fig: matplotlib Figure to draw into (a new one if None).
      azimuth_rays: draw the 30 deg reference azimuths used in the experiments.
      **preset_kw: passed to :func:`vinejax.geometry.preset` (e.g. ``spacing``).

    Returns:
      The Figure.
    """
    import matplotlib.pyplot as plt

    from vinejax import geometry as geo

    if fig is None:
        fig = plt.figure(figsize=(8, 8))
    axes = fig.subplots(2, 2, sharex=True, sharey=True)
    titles = {
        "linear": "linear (single fiber)",
        "double-linear": "double linear (2 fibers, 14 cm)",
        "circle": "circular (r = 0.33 m)",
        "sinusoid": "sinusoidal (80% contraction)",
    }
    for ax, name in zip(axes.ravel(), geo.PAPER_SHAPES, strict=True):
        arr = geo.preset(name, placement=placement, **preset_kw)
        plot_array(arr, ax, azimuth_rays=azimuth_rays, title=titles[name])
    lim = 0.95
    axes[0, 0].set_xlim(-lim, lim)
    axes[0, 0].set_ylim(-lim, lim)
    fig.suptitle(f"Paper configurations, 5 microphones, {placement} placement", fontsize=10)
    fig.tight_layout()
    return fig


def plot_stages(
    array: geo.VineArray,
    counts: Sequence[int] | None = None,
    clearance: float = 0.0,
    *,
    fig: Any = None,
) -> Any:
    """One panel per deployment stage (the body grown just far enough for each stage)."""
    import matplotlib.pyplot as plt

    from vinejax.eversion import stage_arrays

    stages = stage_arrays(array, counts, clearance)
    if len(stages) > MAX_STAGE_PANELS:
        raise ValueError(
            f"plot_stages draws one panel per stage; {len(stages)} stages is more than "
            f"{MAX_STAGE_PANELS}: pass counts= (a few stage sizes) or plot the array alone"
        )
    if fig is None:
        fig = plt.figure(figsize=(3.2 * len(stages), 3.4))
    axes = np.atleast_1d(fig.subplots(1, len(stages), sharex=True, sharey=True))
    for ax, st in zip(axes, stages, strict=True):
        plot_array(
            array,
            ax,
            everted_length=st.everted_length,
            clearance=clearance,
            title=f"{st.n_mics} mics, L = {st.everted_length:.2f} m",
        )
    fig.tight_layout()
    return fig


def check_figure_path(path: str) -> str:
    """The format matplotlib will save ``path`` in, from its extension; ValueError if none.

    Call it before drawing, so an unsupported name fails at once (naming the formats)
    instead of after the figure is made.
    """
    import os

    from matplotlib.figure import Figure

    supported = sorted(Figure().canvas.get_supported_filetypes())
    ext = os.path.splitext(str(path))[1].lower().lstrip(".")
    if not ext:
        raise ValueError(
            f"{path!r} has no extension; name the format, e.g. {path}.png (supported: "
            + ", ".join(supported)
            + ")"
        )
    if ext == "pgf":  # the pgf backend measures text with a TeX engine
        import shutil

        import matplotlib

        tex = matplotlib.rcParams["pgf.texsystem"]
        if shutil.which(tex) is None:
            raise ValueError(f"{path!r}: saving .pgf needs {tex}, which is not installed")
    if ext not in supported:
        raise ValueError(
            f"{path!r}: matplotlib cannot save .{ext} figures; use one of " + ", ".join(supported)
        )
    return ext


def save_figure(fig: Any, path: str, dpi: int = 150) -> None:
    """Save a figure to ``path`` (format from the extension) and close it."""
    import matplotlib.pyplot as plt

    fig.savefig(path, dpi=dpi, bbox_inches="tight")
    plt.close(fig)
