"""The rescue layer's SRP engine: one jitted pass over frames that keeps the evidence.

:class:`EvidenceEngine` holds one geometry (microphones, grid, sample rate, frame
length, :class:`vinejax.srp.LocalizerConfig`) and the jitted functions the rescue
layer builds on, all made of the :mod:`vinejax.srp` building blocks (the same lag
table, :func:`~vinejax.srp.lagwindow.gcc_window`, lag lookup and refinement as
:func:`vinejax.srp.make_localizer`'s fast path):

* :meth:`EvidenceEngine.run`: a fixed-shape batch of frames ``(B, M, N)`` -> per
  frame the localizer's :class:`~vinejax.srp.Estimate` fields (the same numbers as
  ``make_localizer``), the window GCC of every pair ``(B, P, L)``, the SRP map
  ``(B, G)``, the activity score ``(B,)`` and the in-band level ``(B,)`` (dB,
  :func:`band_level`: the detector's level-rise term; one mean over the band's spectra
  already computed, ~1 % of the pass, ``benchmarks/bench_evidence.py --only cost``);
* :meth:`EvidenceEngine.maps`: maps of (summed, reweighted or suppressed) window GCCs;
* :meth:`EvidenceEngine.peaks`: refined maxima of maps (always sub-grid refined).

The SRP map is linear in the pair GCCs (the lag lookup is linear interpolation),
so the map of a sum of frames' GCCs is the sum of their maps: accumulating over
frames, bootstrap reweighting and per-pair suppression all work on these arrays.

Activity statistics (:data:`STATISTICS`), per map ``m (G,)`` of ``P`` pairs:

* ``"contrast"``: ``(max m - mean m) / std m``, the SRP peak against the map's own
  spread (scale free: insensitive to how coherent the background is overall);
* ``"peak"``: ``max m / P``, the mean pair coherence at the SRP peak.

The detector uses ``"peak"`` by default, chosen by measurement (circle array, 5 cm
near-field grid and 1 degree far-field grid, threshold for 1 % false alarms on diffuse +
directional noise, white source at -5 dB SNR: ``"peak"`` detects 85 % of the frames near
field and 48 % far field, ``"contrast"`` 40 % and 44 %; both detect every frame at 0 dB;
``benchmarks/bench_evidence.py`` reruns it).
"""

from __future__ import annotations

import dataclasses
import functools
import threading

import jax
import jax.numpy as jnp
import numpy as np

from vinejax import arraycheck as _arraycheck
from vinejax import peaks as _peaks
from vinejax.grids import grid_resolution
from vinejax.srp.core import (
    LocalizerConfig,
    band_bins,
    check_fs,
    check_geometry,
    localizer_config,
    pair_indices,
    resolve_band,
    sanitize,
    spectra,
    tdoa,
)
from vinejax.srp.lagwindow import (
    fast_status,
    finish_fast,
    lookup_window,
    table_gcc,
    window_table,
)

#: held while an engine builds or loads an executable (calls on several threads)
_COMPILE_LOCK = threading.RLock()

#: activity statistics of a map (see the module docstring)
STATISTICS = ("contrast", "peak")

#: the statistic the detector uses by default (chosen by measurement, see detect.py)
DEFAULT_STATISTIC = "peak"

#: frames per jitted call of the evidence pass (one compiled shape per file)
BATCH = 64


def padded_size(n: int) -> int:
    """The batch size ``n`` items are padded to: the smallest ``2^k`` or ``3 2^k >= n`` (a
    few compiled shapes, at most a third of the batch padding; a power of two alone pads
    43 frames to 64, 49 % more work than 48)."""
    n = max(int(n), 1)
    p = 1 << (n - 1).bit_length()
    return 3 * p // 4 if p >= 4 and 3 * p // 4 >= n else p


def activity_score(maps, num_pairs: int, statistic: str = DEFAULT_STATISTIC):
    """Activity score of SRP maps ``(..., G) -> (...,)`` (see :data:`STATISTICS`).

    Args:
      maps: ``(..., G)`` SRP maps in pair units (``[-P, P]``), numpy or JAX.
      num_pairs: ``P``, the number of microphone pairs summed in each map.
      statistic: ``"peak"`` (peak over ``P``, the default) or ``"contrast"`` (peak minus
        mean over the map's standard deviation).
    """
    if statistic not in STATISTICS:
        raise ValueError(f"statistic must be one of {STATISTICS}, got {statistic!r}")
    xp = np if isinstance(maps, np.ndarray) else jnp
    mx = xp.max(maps, axis=-1)
    if statistic == "peak":
        return mx / num_pairs
    mean = xp.mean(maps, axis=-1)
    std = xp.std(maps, axis=-1)
    return (mx - mean) / xp.maximum(std, 1e-12 * num_pairs + 1e-30)


def band_level(spec):
    """In-band level (dB) of a frame's spectra ``(..., M, K)`` (the band's rfft bins):
    ``10 log10(mean |X|^2)`` over the channels and bins, ``(...)``; a silent frame gives
    -300 dB, not -inf. The detector's level-rise term tracks its floor over time
    (:func:`vinejax.rescue.detect.level_rise`). Traceable; numpy or JAX."""
    xp = np if isinstance(spec, np.ndarray) else jnp
    power = xp.mean(xp.real(spec) ** 2 + xp.imag(spec) ** 2, axis=(-1, -2))
    return 10.0 * xp.log10(power + 1e-30)


def source_tag() -> str:
    """SHA-256 (16 hex digits) of this module's source, part of the keys of the engine's
    executables on disk: :mod:`vinejax.localizer_cache`'s own source digest covers
    :mod:`vinejax.srp` and the modules it names, not :mod:`vinejax.rescue`, so without
    it an edited engine would load the executables of the one before."""
    from vinejax.localizer_cache import module_tag

    return module_tag(__file__)


@dataclasses.dataclass(frozen=True, eq=False)
class EvidenceEngine:
    """One geometry's jitted evidence functions (build with :func:`make_engine`).

    Attributes:
      mics: ``(M, D)`` float32 microphone positions (m).
      grid: ``(G, D)`` float32 candidates (positions in m, or unit vectors).
      fs: sample rate (Hz); frame: samples per frame ``N``.
      config: the :class:`vinejax.srp.LocalizerConfig`, band resolved to Hz.
      statistic: the activity statistic of :meth:`run`'s scores.
      pairs: ``(P, 2)`` microphone pairs.
      lags: ``(L,)`` lag indices of the window GCC, in units of ``1 / (fs interp)`` s.
      resolution: grid spacing (m, or rad for directions).
      fmax: upper band edge (Hz).
    """

    mics: np.ndarray
    grid: np.ndarray
    fs: float
    frame: int
    config: LocalizerConfig
    statistic: str
    batching: str
    pairs: np.ndarray
    lags: np.ndarray
    resolution: float
    fmax: float
    _bins: np.ndarray = dataclasses.field(repr=False)
    _table: object = dataclasses.field(repr=False)
    #: keep the compiled frame pass on disk (:mod:`vinejax.localizer_cache`)
    cache: bool = False
    _compiled: dict = dataclasses.field(default_factory=dict, repr=False)

    @property
    def field(self) -> str:
        return self.config.field

    @property
    def num_pairs(self) -> int:
        return int(self.pairs.shape[0])

    @property
    def lag_seconds(self) -> float:
        """Seconds per lag step of the window GCC."""
        return 1.0 / (self.fs * self.config.interp)

    def pair_tdoas(self, points) -> np.ndarray:
        """Pair TDOAs ``(K, P)`` seconds of points / directions ``(K, D)`` (float64)."""
        pts = np.asarray(points, np.float64).reshape(-1, self.mics.shape[1])
        return tdoa(self.mics.astype(np.float64), pts, self.field, self.config.c, self.pairs)

    @functools.cached_property
    def _rtable(self):
        """The sub-grid refinement tables (:func:`vinejax.peaks.refine_table`), built when
        a jitted part is first built: a run whose executables all come from disk
        (``cache``) never needs them (~20 ms of numpy for a 3600-point grid)."""
        return _peaks.refine_table(self.grid, directions=self.field == "far")

    @property
    def _frame_rtable(self):
        """The per-frame refinement of :meth:`run` (None with ``config.refine`` off)."""
        return self._rtable if self.config.refine else None

    # ---------------------------------------------------------------- jitted parts

    @functools.cached_property
    def _run(self):
        return self._build_run(True)

    @functools.cached_property
    def _run_nomap(self):
        return self._build_run(False)

    def _build_run(self, with_map: bool):
        scan = self.batching == "scan"
        grid = jnp.asarray(self.grid)
        pairs, bins, n = self.pairs, self._bins, self.frame
        interp, table, field = self.config.interp, self._table, self.field
        rtable, stat, p = self._frame_rtable, self.statistic, self.num_pairs

        k0, k1 = int(bins[0]), int(bins[-1]) + 1  # the band (bins are contiguous)

        def one(frame):
            status = fast_status(frame)
            spec = spectra(sanitize(frame).astype(jnp.float32))
            gw = table_gcc(spec, pairs, bins, n, interp, table)
            m = lookup_window(gw, table.idx, table.frac)
            est = finish_fast(m, grid, status, field, rtable, False, not scan)
            score = activity_score(m, p, stat)
            score = jnp.where(est.valid, score, -jnp.inf)
            level = band_level(spec[..., k0:k1])
            level = jnp.where(est.valid, level, jnp.nan)
            out = (est.estimate, est.index, est.power, est.valid, est.status, score, gw, level)
            return (*out, m) if with_map else out

        if scan:  # one frame after the other: compiles faster (make_localizer's "scan")
            return jax.jit(lambda frames: jax.lax.map(one, frames))
        return jax.jit(lambda frames: jax.lax.map(one, frames, batch_size=16))

    @functools.cached_property
    def _maps(self):
        table = self._table
        return jax.jit(jax.vmap(lambda gw: lookup_window(gw, table.idx, table.frac)))

    @functools.cached_property
    def _peaks(self):
        grid = jnp.asarray(self.grid)
        rtable, far = self._rtable, self.field == "far"

        def fn(m):
            idx = jnp.argmax(m, axis=-1).astype(jnp.int32)
            if rtable is None:
                est = jnp.take(grid, idx, axis=0)
            else:
                est = _peaks.quadratic_refine(m, grid, idx, rtable, directions=far)
            return est, idx, jnp.take_along_axis(m, idx[:, None], axis=-1)[:, 0]

        return jax.jit(fn)

    @functools.cached_property
    def _zoom_stages(self) -> tuple[np.ndarray, ...]:
        """Offsets (grid units) of the fine grids of :meth:`zoom_fn`, one ``(K, d)`` array
        per stage: each stage spans a few steps of the last around its best point."""
        d = self.mics.shape[1] - (1 if self.field == "far" else 0)
        stages = {  # (half-span, step): each stage's span covers the last stage's step
            1: ((1.0, 1.0), (1 / 2, 1 / 8), (1 / 8, 1 / 32)),
            2: ((1.0, 1.0), (1 / 2, 1 / 4), (1 / 8, 1 / 16)),
            3: ((1.0, 1.0), (1 / 2, 1 / 4), (1 / 8, 1 / 16)),
        }[d]
        out = []
        for span, step in stages:
            ax = np.arange(-round(span / step), round(span / step) + 1) * step
            out.append(np.stack(np.meshgrid(*[ax] * d, indexing="ij"), -1).reshape(-1, d))
        return tuple(out)

    def fine_map(self, gsum, pts, mics=None):
        """Map of a window GCC ``gsum (P, L)`` at points / directions ``pts (K, D)`` with
        the GCC read by cubic (Catmull-Rom) interpolation between its lags (the grid
        search reads it linearly): ``(K,)``. ``mics`` (default the engine's) may be a
        traced ``(M, D)`` geometry. Traceable (inside jit)."""
        mics = jnp.asarray(self.mics) if mics is None else mics
        t = tdoa(mics, pts, self.field, self.config.c, self.pairs)  # (K, P)
        pos = t * (self.fs * self.config.interp) - float(self.lags[0])
        n_lag = gsum.shape[-1]
        i1 = jnp.floor(pos)
        f = (pos - i1)[..., None]  # (K, P, 1)
        # the four taps of lag i (clipped to the window) for every i in [-2, L + 1] (a tap
        # index below -2 or above L + 1 reads the same clipped taps): one gather of rows
        # of four, ~25 % faster than four gathers of one, the same values
        lag = np.arange(-2, n_lag + 2)
        taps = np.clip(lag[:, None] + np.arange(-1, 3), 0, n_lag - 1)  # (L + 4, 4)
        table = gsum[:, taps].reshape(-1, 4)  # (P (L + 4), 4)
        base = np.arange(self.num_pairs, dtype=np.int32) * (n_lag + 4) + 2
        row = jnp.clip(i1.astype(jnp.int32), -2, n_lag + 1) + base  # (K, P)
        v = jnp.take(table, row, axis=0, mode="clip")  # (K, P, 4)
        # Catmull-Rom weights of the four taps at fraction f
        f2, f3 = f * f, f * f * f
        wts = 0.5 * jnp.concatenate(
            [-f + 2 * f2 - f3, 2 - 5 * f2 + 3 * f3, f + 4 * f2 - 3 * f3, f3 - f2], axis=-1
        )
        return jnp.sum(v * wts, axis=(-1, -2))

    def zoom_fn(self, gsum, start, mics=None):
        """Sub-grid maximum of the map of a window GCC ``gsum (P, L)`` near ``start (D,)``
        (a grid point): the best point of a local fine grid, three stages (the grid point
        and its neighbours, then +-1/2 spacing at 1/4, then +-1/8 at 1/16; so a local
        refinement that never leaves the grid maximum's cell by more than 1.6 spacings), the map
        evaluated by :meth:`fine_map`; near-field points stay inside the grid's bounding
        box. Traceable; returns ``(D,)``."""
        stages = self._zoom_stages
        size = max(o.shape[0] for o in stages)
        # one scan over the stages (offsets padded with copies of the centre offset), so
        # the map is compiled once, not once per stage
        off_all = np.stack(
            [np.concatenate([o, np.repeat(o[:1] * 0, size - o.shape[0], 0)]) for o in stages]
        )
        off_all = jnp.asarray(off_all * self.resolution, jnp.float32)  # (S, K, d)
        lo, hi = jnp.asarray(self.grid.min(axis=0)), jnp.asarray(self.grid.max(axis=0))

        def stage(c, off):
            if self.field == "near":  # kept inside the grid's box (the search region)
                pts = jnp.clip(c[None, :] + off, lo, hi)
            else:
                u = c / jnp.linalg.norm(c)
                if u.shape[0] == 2:
                    basis = jnp.stack([-u[1], u[0]])[None, :]
                else:
                    z, x = jnp.array([0.0, 0.0, 1.0]), jnp.array([1.0, 0.0, 0.0])
                    e1 = jnp.cross(u, jnp.where(jnp.abs(u[2]) < 0.9, z, x))
                    e1 = e1 / jnp.linalg.norm(e1)
                    basis = jnp.stack([e1, jnp.cross(u, e1)])
                pts = u[None, :] + off @ basis
                pts = pts / jnp.linalg.norm(pts, axis=-1, keepdims=True)
            return pts[jnp.argmax(self.fine_map(gsum, pts, mics))], None

        return jax.lax.scan(stage, start, off_all)[0]

    @functools.cached_property
    def _neighbourhood_size(self) -> tuple[int, int]:
        """``(nearest, kept)`` grid points of a bootstrap resampling's search around a
        window's maximum: the 21 x 21 (x 21) block near field (+-10 spacings), +-30
        spacings of an azimuth grid, the 200 nearest directions of a sphere grid (at most
        the whole grid); of them every other one along each axis is searched (11 x 11,
        31; all on a sphere), and the refinement (:meth:`zoom_fn`, which starts with the
        found point's neighbours) closes the gaps."""
        d = self.mics.shape[1]
        g = self.grid.shape[0]
        if self.field == "near":
            return int(min(21**d, g)), int(min(11**d, g))
        if d == 2:
            return int(min(61, g)), int(min(31, g))
        return int(min(200, g)), int(min(200, g))

    def neighbourhood(self, index: int) -> np.ndarray:
        """Indices ``(K,)`` of the grid points a bootstrap resampling searches near grid
        point ``index`` (itself first; see :attr:`_neighbourhood_size`; a fixed ``K``,
        padded with ``index`` near the grid's edges)."""
        d = np.sum((self.grid - self.grid[int(index)]) ** 2, axis=-1)
        near, kept = self._neighbourhood_size
        sel = np.argpartition(d, near - 1)[:near] if near < d.size else np.arange(d.size)
        sel = sel[np.argsort(d[sel], kind="stable")]
        if kept < near and self.field == "near":  # every other lattice point
            off = np.rint((self.grid[sel] - self.grid[int(index)]) / max(self.resolution, 1e-12))
            sel = sel[np.all(off.astype(np.int64) % 2 == 0, axis=-1)]
        elif kept < near:  # an azimuth grid by distance: 0, +-1, +-2, ...: keep even steps
            rank = np.arange(sel.size)
            sel = sel[((rank + 1) // 2) % 2 == 0]
        sel = sel[:kept]
        return np.concatenate([sel, np.full(kept - sel.size, int(index), sel.dtype)])

    @functools.cached_property
    def _weighted(self):
        mics = jnp.asarray(self.mics)

        def one(gs, dm, search, pts):
            m = mics + dm
            coarse = pts[jnp.argmax(self.fine_map(gs, pts, m))]
            start = jnp.where(search, coarse, pts[0])
            return self.zoom_fn(gs, start, m)

        def fn(w, gccs, dmics, search, pts):
            gs = jnp.einsum("rn,npl->rpl", w, gccs)  # accumulated GCCs (the map is linear)
            return jax.vmap(one, in_axes=(0, 0, 0, None))(gs, dmics, search, pts)

        return jax.jit(fn)

    def weighted_peaks(self, weights, gccs, index: int, dmics=None) -> np.ndarray:
        """Sub-grid maxima ``(R, D)`` of the accumulated GCCs ``weights (R, n) @ gccs (n, P,
        L)``, in one jitted call (fixed shapes): a window's estimate and its bootstrap.

        Row 0 refines grid point ``index`` (the window's grid maximum) with
        :meth:`zoom_fn`; every other row first takes its maximum over the grid points
        near it (:meth:`neighbourhood`), then refines that. ``dmics (R, M, D)`` (m)
        perturbs the assumed microphone positions per row (a draw of the position error;
        default none): each row is then searched with its own geometry.
        """
        w = np.asarray(weights, np.float32)
        if dmics is None:
            dmics = np.zeros((w.shape[0], *self.mics.shape), np.float32)
        g, d = np.asarray(gccs, np.float32), np.asarray(dmics, np.float32)
        return self.weighted_peaks_batch(w[None], g[None], [index], d[None])[0]

    def weighted_peaks_batch(self, weights, gccs, indices, dmics) -> np.ndarray:
        """:meth:`weighted_peaks` of several windows: ``weights (W, R, n)``, ``gccs (W, n,
        P, L)``, grid maxima ``indices (W,)``, ``dmics (W, R, M, D)`` -> ``(W, R, D)``, the
        numbers of one :meth:`weighted_peaks` per window (the same compiled call), the
        calls on every core (:func:`vinejax.pipeline.thread_map`: 30 windows of the paper's
        circle, 0.2 -> 0.16 s; one call already spreads its larger fusions over the
        cores). One call of many windows (``vmap``) ran 2.7x slower on XLA:CPU than as
        many calls of one (16 windows: 291 vs 108 ms)."""
        w = np.asarray(weights, np.float32)
        g = np.asarray(gccs, np.float32)
        d = np.asarray(dmics, np.float32)
        n_win, r, n = w.shape
        size = padded_size(n)
        if size > n:  # zero-weight frames: a few compiled shapes
            w = np.concatenate([w, np.zeros((n_win, r, size - n), np.float32)], axis=2)
            g = np.concatenate([g, np.zeros((n_win, size - n, *g.shape[2:]), np.float32)], 1)
        search = np.arange(r) > 0

        def one(j: int) -> np.ndarray:
            pts = self.grid[self.neighbourhood(int(indices[j]))]
            args = (w[j], g[j], d[j], search, pts)
            return np.asarray(self._call("weighted_peaks", lambda: self._weighted, args))

        from vinejax.pipeline import thread_map

        return np.stack(thread_map(one, n_win)).astype(np.float64)

    def _call(self, name: str, jitted, args: tuple):
        """``jitted()(*args)``; with :attr:`cache`, the executable compiled for the
        inputs' shapes is kept in :mod:`vinejax.localizer_cache` (a repeated run traces
        and compiles nothing) and in the engine; several inputs go to it as one tuple (a
        pytree: the cache checks an entry it reads by running it on zeros of each)."""
        if not self.cache:
            return jitted()(*args)
        shapes = tuple((tuple(int(v) for v in np.shape(a)), str(np.asarray(a).dtype)) for a in args)

        def build():
            f = jitted()  # built outside the trace (its constants are concrete arrays)
            return lambda a: f(*a)

        fn = self._disk_compiled(
            (name, shapes),
            f"rescue.EvidenceEngine.{name}{shapes} as one tuple",
            shapes[0][0],
            build,
            tuple(jax.ShapeDtypeStruct(s, np.dtype(d)) for s, d in shapes),
        )
        return fn(tuple(args))

    def _disk_compiled(self, memo, what: str, batch_shape, build, example):
        """The executable of ``build()`` for ``example``, kept in the engine under ``memo``
        and on disk by :mod:`vinejax.localizer_cache` under a key naming ``what``, this
        engine's statistic, geometry and configuration, and :func:`source_tag`."""
        fn = self._compiled.get(memo)
        if fn is not None:
            return fn
        with _COMPILE_LOCK:  # calls on several threads (thread_map) build it once
            return self._disk_compiled_locked(memo, what, batch_shape, build, example)

    def _disk_compiled_locked(self, memo, what: str, batch_shape, build, example):
        fn = self._compiled.get(memo)
        if fn is None:
            from vinejax import localizer_cache

            what = f"{what}, statistic={self.statistic!r}, engine {source_tag()}"
            key = localizer_cache.localizer_key(
                self.mics, self.grid, self.fs, f"{what} {self.config!r}", frame_len=self.frame,
                batching=self.batching, batch_shape=batch_shape,
            )  # fmt: skip
            # the first call checks a loaded executable (no extra run on zeros at load:
            # ~30 ms over the five executables of `vinejax localize`'s rescue options)
            fn, _ = localizer_cache.cached_compile(build, key, example, check="first call")
            self._compiled[memo] = fn
        return fn

    def run(self, frames, *, with_map: bool = True) -> dict[str, np.ndarray]:
        """Evidence of a batch of frames ``(B, M, N)`` (numpy float32).

        Returns:
          dict of numpy arrays: ``estimate (B, D)``, ``index (B,)``, ``power (B,)``,
          ``valid (B,)``, ``status (B,)`` (as :func:`vinejax.srp.make_localizer`),
          ``score (B,)`` (``-inf`` where not valid), ``gcc (B, P, L)``, ``level (B,)``
          (in-band level, dB, :func:`band_level`; NaN where not valid) and, with
          ``with_map``, ``map (B, G)``.
        """
        if self.cache:
            out = self._cached_run(with_map, np.shape(frames))(frames)
        else:
            out = (self._run if with_map else self._run_nomap)(frames)
        keys = ("estimate", "index", "power", "valid", "status", "score", "gcc", "level", "map")
        return {k: np.asarray(v) for k, v in zip(keys, out, strict=False)}

    def _cached_run(self, with_map: bool, shape: tuple[int, ...]):
        """The frame pass compiled for float32 ``shape`` frames, loaded from (or stored in)
        :mod:`vinejax.localizer_cache` so that a repeated run traces and compiles nothing
        (as ``vinejax localize``'s own localizer); kept per engine."""
        memo = (bool(with_map), tuple(int(v) for v in shape))
        return self._disk_compiled(
            memo,
            f"rescue.EvidenceEngine.run(with_map={with_map})",
            memo[1],
            lambda: self._build_run(with_map),
            jax.ShapeDtypeStruct(memo[1], jnp.float32),
        )

    def maps(self, gccs) -> np.ndarray:
        """SRP maps ``(B, G)`` of window GCCs ``(B, P, L)`` (linear in them).

        The batch is padded with zeros to :func:`padded_size`, so that windows holding
        different numbers of frames share a few compiled shapes."""
        g = np.asarray(gccs, np.float32)
        b = g.shape[0]
        size = padded_size(b)
        if size > b:
            g = np.concatenate([g, np.zeros((size - b, *g.shape[1:]), np.float32)])
        return np.asarray(self._call("maps", lambda: self._maps, (g,)))[:b]

    def peaks(self, maps) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sub-grid refined maxima of maps ``(B, G)``: ``(estimates (B, D), index, value)``."""
        est, idx, val = self._peaks(jnp.asarray(maps, jnp.float32))
        return np.asarray(est, np.float64), np.asarray(idx), np.asarray(val)

    def suppression_mask(self, points, width_s: float) -> np.ndarray:
        """``(P, L)`` float32, 0 at the window lags within ``width_s`` seconds of each
        point's pair TDOA (points ``(K, D)``), 1 elsewhere: ODAS-style GCC suppression."""
        return self.suppression_masks(self.pair_tdoas(points)[None], width_s)[0]

    def suppression_masks(self, tdoas, width_s: float) -> np.ndarray:
        """:meth:`suppression_mask` of many point sets at once, from their pair TDOAs
        ``tdoas (B, K, P)`` seconds (:meth:`pair_tdoas`): ``(B, P, L)`` float32."""
        lag_t = self.lags * self.lag_seconds  # (L,)
        near = np.abs(lag_t[None, None, None, :] - tdoas[:, :, :, None]) <= width_s
        return (~np.any(near, axis=1)).astype(np.float32)  # (B, P, L)


def make_engine(
    mics,
    grid,
    fs: float,
    config: LocalizerConfig | None = None,
    *,
    frame: int = 2048,
    statistic: str = DEFAULT_STATISTIC,
    batching: str = "vmap",
    cache: bool = False,
    **overrides,
) -> EvidenceEngine:
    """Check a geometry and build its :class:`EvidenceEngine`.

    Args:
      mics: ``(M, D)`` microphone positions (m), ``D`` in {2, 3}.
      grid: ``(G, D)`` candidates: positions (near field, m) or unit vectors (far).
      fs: sample rate (Hz).
      config: :class:`vinejax.srp.LocalizerConfig` (default ``LocalizerConfig()``);
        the evidence pass needs ``method="fast"`` and ``search="exhaustive"``.
      frame: samples per frame.
      statistic: activity statistic (:data:`STATISTICS`).
      batching: ``"vmap"`` (frames vectorised in chunks of 16: the higher throughput) or
        ``"scan"`` (one frame after the other: compiles faster, the better choice for a
        recording of a few minutes), as :func:`vinejax.srp.make_localizer`'s.
      cache: keep the compiled frame pass of :meth:`EvidenceEngine.run` on disk
        (:mod:`vinejax.localizer_cache`, ``VINEJAX_COMPILATION_CACHE=0`` turns it off), so
        a repeated run of a command with the same geometry compiles nothing.
      **overrides: any LocalizerConfig field.

    Raises:
      ValueError: naming the argument (method, search, statistic, frame, mics, grid).
    """
    o = localizer_config(config, overrides)
    if o.method != "fast":
        raise ValueError(
            f"config.method must be 'fast' for the evidence pass (it keeps each pair's lag-window"
            f" GCC), got {o.method!r}"
        )
    if o.search != "exhaustive":
        raise ValueError(
            "config.search must be 'exhaustive' for the evidence pass (accumulated maps need"
            f" the whole grid), got {o.search!r}: use a coarser grid"
        )
    if statistic not in STATISTICS:
        raise ValueError(f"statistic must be one of {STATISTICS}, got {statistic!r}")
    if batching not in ("vmap", "scan"):
        raise ValueError(f"batching must be 'vmap' or 'scan', got {batching!r}")
    check_fs(fs)
    if isinstance(frame, bool) or int(frame) != frame or frame < 4:
        raise ValueError(f"frame must be an integer >= 4 samples, got {frame!r}")
    mics = np.asarray(mics, np.float32)
    grid = np.asarray(grid, np.float32)
    if mics.ndim != 2 or mics.shape[1] not in (2, 3):
        raise ValueError(f"mics must have shape (M, 2) or (M, 3), got {mics.shape}")
    check_geometry(mics, grid, o.field, array=False)
    _arraycheck.check_array(mics, grid, o.field)
    _arraycheck.check_frame(mics, int(frame), fs, c=o.c)
    fs, n = float(fs), int(frame)
    band = resolve_band(o.band, grid, mics, o.field, fs, o.c)
    bins = band_bins(n, fs, band)
    pairs = pair_indices(mics.shape[0])
    table = window_table(mics, grid, o.field, o.c, pairs, fs, o.interp, n, bins)
    fmax = float(bins[-1] * fs / n)
    return EvidenceEngine(
        mics=mics,
        grid=grid,
        fs=fs,
        frame=n,
        config=dataclasses.replace(o, band=band),
        statistic=statistic,
        batching=batching,
        pairs=pairs,
        lags=np.asarray(table.lags),
        resolution=float(grid_resolution(grid)) if grid.shape[0] > 1 else 0.0,
        fmax=fmax,
        _bins=bins,
        _table=table,
        cache=bool(cache),
    )
