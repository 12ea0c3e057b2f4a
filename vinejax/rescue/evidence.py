"""Evidence over time: per-frame SRP evidence, accumulated over windows, with calibrated regions.

:func:`frame_evidence` runs one jitted pass over the frames of a recording (fixed-shape
batches, one compilation per file; :class:`vinejax.rescue.engine.EvidenceEngine`) and
keeps, per frame, what :func:`vinejax.srp.make_localizer` reports (estimate, power,
validity: the same numbers, so a caller needs no second localize pass), the activity
score and detection (:mod:`vinejax.rescue.detect`), each pair's lag-window GCC and the
SRP map: a :class:`FrameEvidence`.

:func:`integrate` cuts it into windows and, per window, accumulates the maps of the
frames that are valid AND detected (an invalid frame, silent or NaN, never enters a
map; the map is linear in the pair GCCs, so the accumulated map is the lookup of the
frames' summed GCCs), estimates the source from its maximum refined below the grid
spacing (a local fine grid on which the summed GCCs are read by cubic interpolation:
:meth:`vinejax.rescue.engine.EvidenceEngine.zoom_fn`), and reports an uncertainty
:class:`Region`:

* the spread of the estimate over ``bootstrap`` resamplings, each of which draws both
  the window's frames (with replacement; the resampled accumulated GCC is one weighted
  sum of the frames' GCCs) and the microphones' position error (``mic_sigma`` per
  coordinate, default :data:`DEFAULT_MIC_SIGMA`, the project's assumed-position error of
  :class:`vinejax.reproduce.Settings`: an error that is the same in every frame of a
  window, so no resampling of frames alone sees it), searched over the grid points near
  the window's maximum with its own drawn geometry and refined the same way;
  with ``bootstrap=0``, only the microphone error, propagated through the TDOA model
  linearised at the estimate (:func:`mic_covariance`), which is also the far field's
  default (:data:`DEFAULT_MIC_MODEL`, measured);
* plus a grid floor ``resolution^2 / 12`` per axis (the variance of a uniform error
  within one grid cell);
* scaled by ``inflation`` (default :data:`DEFAULT_INFLATION`, set by measurement, see
  the constant), then turned into a ``level`` region with the chi-square quantile:
  an ellipse ``(x - c)' S^-1 (x - c) <= chi2_D(level)`` near field (``S`` in m^2), an
  azimuth interval ``c +- z sqrt(S)`` far field in 2-D, a cone (tangent-plane ellipse,
  and its bounding half-angle) far field in 3-D.

Calibration (``tests/test_rescue_evidence.py``): in simulation with the project's
impairments (1.5 cm microphone position error, diffuse + directional noise, sensor
noise) the nominal 90 % region holds the truth in 85-95 % of windows.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from vinejax.rescue.detect import Detector, check_duration, detect, window_detected
from vinejax.rescue.engine import BATCH, EvidenceEngine, make_engine
from vinejax.srp.core import LocalizerConfig

__all__ = [
    "DEFAULT_BOOTSTRAP",
    "DEFAULT_MIC_SIGMA",
    "DEFAULT_INFLATION",
    "DEFAULT_MIC_MODEL",
    "MIC_MODELS",
    "REGION_KINDS",
    "FrameEvidence",
    "Region",
    "WindowEstimate",
    "frame_evidence",
    "evidence_from_frames",
    "integrate",
    "estimate_window",
    "chi2_quantile",
]

#: assumed microphone position error per coordinate (m), as reproduce.Settings.mic_sigma
DEFAULT_MIC_SIGMA = 0.015
#: bootstrap resamplings of a window's region (:func:`integrate`, :func:`estimate_window`,
#: :func:`vinejax.rescue.sources.find_sources`). 50, not 100: the region is the draws'
#: covariance, whose relative standard error ~sqrt(2 / R) is 20 % of a variance at 50
#: (14 % at 100), and the resamplings are most of the cost of ``vinejax localize
#: --integrate / --sources`` (issue 15's 30 % budget). Measured with
#: ``benchmarks/bench_evidence.py --only regions`` (the 240 windows that set
#: :data:`DEFAULT_INFLATION`): near-field coverage of the nominal 90 % 89.6 % at 50 (-5 /
#: 0 / 13 dB: 86 / 89 / 94 %) against 90.4 % at 100 (90 / 88 / 94 %); far field 90.4 % at
#: both (its default mic model is linear)
DEFAULT_BOOTSTRAP = 50
#: scale of the region's covariance per field (1: the bootstrap + mic + grid model as it
#: is), set by measurement (``benchmarks/bench_evidence.py --only regions``: 240 windows of
#: 16 frames, 44.1 kHz, 5 cm / 1 degree grids, 1.5 cm mic error, diffuse + directional +
#: sensor noise at -5/0/13 dB; near field x1.25 brings the bootstrap's 87 % to 90 %, far
#: field the model covers 90 % as it is). The unit test checks it on other scenes (16 kHz,
#: 10 cm grid, 8 frames per window, other seeds).
DEFAULT_INFLATION = {"near": 1.25, "far": 1.0}
#: how the microphone error enters a region: "bootstrap" (each resampling draws it and is
#: searched with its own geometry) or "linear" (the TDOA model linearised at the estimate,
#: :func:`mic_covariance`); per field, chosen by the same measurement: near field the range
#: error is far from linear in the position error (linear: 84 % coverage, bootstrap 87 %
#: before the x1.25), far field the linear term is calibrated as it is (90 %) and the
#: bootstrap over-covers (96 %: resamplings that jump to another peak of the azimuth
#: neighbourhood)
DEFAULT_MIC_MODEL = {"near": "bootstrap", "far": "linear"}
MIC_MODELS = ("bootstrap", "linear")
#: region kinds: "auto" picks ellipse (near), interval (far, 2-D) or cone (far, 3-D)
REGION_KINDS = ("auto", "ellipse", "interval", "cone")
#: most per-frame map values keep_maps=True holds (else recompute them from the GCCs)
MAX_KEPT_MAP_VALUES = 50_000_000


# --------------------------------------------------------------------------- evidence


class FrameEvidence(NamedTuple):
    """Per-frame SRP evidence of a recording (``L`` frames).

    Attributes:
      times: ``(L,)`` start time of each frame (s; device time across gaps).
      estimates: ``(L, D)`` per-frame estimate (m, or unit vector), as
        :func:`vinejax.srp.make_localizer` gives it; 0 where not valid.
      power: ``(L,)`` map maximum (pair units).
      valid: ``(L,)`` bool: False for NaN/inf, silent frames and frames across a gap.
      status: ``(L,)`` int32 :data:`vinejax.srp.STATUS_MESSAGES` code (3: spans a gap).
      scores: ``(L,)`` activity score (:func:`vinejax.rescue.detect.activity_score`),
        ``-inf`` where not valid.
      detected: ``(L,)`` bool: valid and above the detector's threshold (every valid
        frame when no detector was given).
      gccs: ``(L, P, W)`` float32 lag-window GCC of every pair (lags ``engine.lags``).
      maps: ``(L, G)`` float32 SRP maps, or None when not kept (large grids: recomputed
        from ``gccs`` on demand, see :meth:`frame_maps`).
      engine: the :class:`~vinejax.rescue.engine.EvidenceEngine` (geometry, jitted parts).
      detector: the :class:`~vinejax.rescue.detect.Detector`, or None.
    """

    times: np.ndarray
    estimates: np.ndarray
    power: np.ndarray
    valid: np.ndarray
    status: np.ndarray
    scores: np.ndarray
    detected: np.ndarray
    gccs: np.ndarray
    maps: np.ndarray | None
    engine: EvidenceEngine
    detector: Detector | None

    @property
    def frame_s(self) -> float:
        """Frame duration (s)."""
        return self.engine.frame / self.engine.fs

    def frame_maps(self, index) -> np.ndarray:
        """Maps ``(n, G)`` of frames ``index`` (kept ones, or from their GCCs)."""
        index = np.asarray(index, np.int64)
        if self.maps is not None:
            return self.maps[index]
        return self.engine.maps(self.gccs[index])


def evidence_from_frames(
    frames,
    mics,
    fs: float,
    *,
    grid,
    config: LocalizerConfig | None = None,
    detector: Detector | None = None,
    times=None,
    engine: EvidenceEngine | None = None,
    batch: int = BATCH,
    keep_maps: bool | None = None,
    workers: int | None = None,
    **overrides,
) -> FrameEvidence:
    """:class:`FrameEvidence` of frames ``(L, M, N)`` (see :func:`frame_evidence`).

    ``times`` default: ``arange(L) * N / fs`` (adjacent frames). ``engine`` reuses a
    built :class:`EvidenceEngine` (same geometry: no new compilation). ``workers``:
    threads running batches at once (default :func:`vinejax.pipeline.default_workers`,
    every core, as ``vinejax localize``'s own pass; the results do not depend on it).
    """
    x = np.asarray(frames)
    if x.ndim != 3:
        raise ValueError(f"frames must have shape (L, M, N), got {x.shape}")
    if x.shape[0] < 1:
        raise ValueError("frames is empty (L = 0): give at least one frame")
    if engine is None:  # batching as vinejax.localize chooses it for this many frames
        from vinejax.pipeline import SCAN_FRAMES

        batching = "scan" if x.shape[0] <= SCAN_FRAMES else "vmap"
        engine = make_engine(
            mics, grid, fs, config, frame=x.shape[-1], batching=batching, **overrides
        )
    if x.shape[1] != engine.mics.shape[0]:
        raise ValueError(
            f"frames have {x.shape[1]} channels but mics lists {engine.mics.shape[0]}"
            " microphones: channel k must be microphone k"
        )
    if x.shape[2] != engine.frame:
        raise ValueError(f"frames have {x.shape[2]} samples, the engine takes {engine.frame}")
    if detector is not None and not isinstance(detector, Detector):
        raise ValueError(f"detector must be a Detector or None, got {type(detector).__name__}")
    n = x.shape[0]
    if times is None:
        times = np.arange(n) * (engine.frame / engine.fs)
    times = np.asarray(times, np.float64)
    if times.shape != (n,):
        raise ValueError(f"times must have shape ({n},) (one per frame), got {times.shape}")
    g = engine.grid.shape[0]
    if keep_maps is None:
        keep_maps = False
    if keep_maps and n * g > MAX_KEPT_MAP_VALUES:
        raise ValueError(
            f"keep_maps: {n} frames x {g} grid points is more than {MAX_KEPT_MAP_VALUES:.0e}"
            " map values; leave keep_maps off (maps are recomputed from the GCCs)"
        )
    batch = max(1, int(batch))
    if workers is None:
        from vinejax.pipeline import default_workers

        workers = default_workers()
    if isinstance(workers, bool) or int(workers) != workers or workers < 1:
        raise ValueError(f"workers must be a positive number of threads, got {workers!r}")

    def one(i: int) -> dict[str, np.ndarray]:
        chunk = np.ascontiguousarray(x[i : i + batch], np.float32)  # x may be a view
        pad = batch - chunk.shape[0]
        if pad:  # one compiled shape: pad with silent frames, dropped below
            chunk = np.concatenate([chunk, np.zeros((pad, *chunk.shape[1:]), np.float32)])
        return {k: v[: batch - pad] for k, v in engine.run(chunk, with_map=keep_maps).items()}

    from vinejax.pipeline import thread_map

    starts = list(range(0, n, batch))
    # batches on threads (XLA releases the GIL); the first one alone loads (or compiles)
    # the pass, once
    outs = thread_map(lambda j: one(starts[j]), len(starts), workers=int(workers))
    cat = {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}
    valid = cat["valid"].astype(bool)
    scores = np.where(valid, cat["score"], -np.inf)
    levels = np.where(valid, cat["level"], np.nan)  # in-band level (dB): the rise term
    det = valid.copy() if detector is None else valid & detect(scores, detector, levels)
    return FrameEvidence(
        times=times,
        estimates=cat["estimate"],
        power=cat["power"],
        valid=valid,
        status=cat["status"],
        scores=scores,
        detected=det,
        gccs=cat["gcc"],
        maps=cat.get("map"),
        engine=engine,
        detector=detector,
    )


def frame_evidence(
    signals,
    mics,
    fs: float,
    *,
    grid,
    config: LocalizerConfig | None = None,
    frame: int = 2048,
    hop: int | None = None,
    detector: Detector | None = None,
    gaps=None,
    engine: EvidenceEngine | None = None,
    batch: int = BATCH,
    keep_maps: bool | None = None,
    workers: int | None = None,
    **overrides,
) -> FrameEvidence:
    """Per-frame evidence of a recording: one jitted pass, fixed-shape batches.

    Args:
      signals: ``(M, T)`` samples, channel k is microphone k.
      mics: ``(M, D)`` microphone positions (m).
      fs: sample rate (Hz).
      grid: ``(G, D)`` candidates (positions, m; or unit vectors for far field).
      config: :class:`vinejax.srp.LocalizerConfig` (``method="fast"``, exhaustive);
        any of its fields may also be given as a keyword.
      frame, hop: frame length and hop in samples (hop default: ``frame``).
      detector: from :func:`vinejax.rescue.detect.calibrate_detector` for this
        geometry, or None (every valid frame counts as detected).
      gaps: ``(wav_sample, missing_samples)`` pairs (a recording's sidecar): times count
        them and a frame spanning a gap is not valid (status 3).
      engine: reuse a built engine (same geometry and frame).
      batch: frames per jitted call.
      keep_maps: keep the ``(L, G)`` per-frame maps (default False: the windows need
        only the GCCs; :meth:`FrameEvidence.frame_maps` recomputes maps from them).
      workers: threads running batches at once (default: every core; the results are
        the same for any number).

    Returns:
      :class:`FrameEvidence`.
    """
    from vinejax.pipeline import frame_times, frame_view

    hop = frame if hop is None else hop
    x = np.asarray(signals)
    if x.ndim != 2:
        raise ValueError(f"signals must have shape (M, T) (channel, sample), got {x.shape}")
    # a view (validates frame, hop and the length): each batch copies its own frames
    frames = frame_view(x, frame, hop)
    times, gap_samples = frame_times(frames.shape[0], frame, hop, fs, gaps)
    ev = evidence_from_frames(
        frames,
        mics,
        fs,
        grid=grid,
        config=config,
        detector=detector,
        times=times,
        engine=engine,
        batch=batch,
        keep_maps=keep_maps,
        workers=workers,
        **overrides,
    )
    if np.any(gap_samples):
        bad = gap_samples > 0
        ev = ev._replace(
            valid=ev.valid & ~bad,
            detected=ev.detected & ~bad,
            scores=np.where(bad, -np.inf, ev.scores),
            status=np.where(bad & (ev.status == 0), 3, ev.status).astype(np.int32),
        )
    return ev


# --------------------------------------------------------------------------- regions


def chi2_quantile(level: float, dof: int) -> float:
    """``level`` quantile of the chi-square distribution with ``dof`` in {1, 2, 3}."""
    if dof == 2:
        return -2.0 * math.log1p(-level)

    def cdf(x):
        r = math.sqrt(x / 2.0)
        if dof == 1:
            return math.erf(r)
        return math.erf(r) - math.sqrt(2.0 * x / math.pi) * math.exp(-x / 2.0)

    lo, hi = 0.0, 100.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if cdf(mid) < level else (lo, mid)
    return 0.5 * (lo + hi)


def _tangent_basis(u: np.ndarray) -> np.ndarray:
    """``(d, D)`` tangent axes at unit vector ``u`` (as vinejax.peaks' refinement)."""
    if u.shape[0] == 2:
        return np.array([[-u[1], u[0]]])
    ref = np.array([0.0, 0.0, 1.0]) if abs(u[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = np.cross(u, ref)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(u, e1)])


def _log_map(u: np.ndarray, p: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """Tangent coordinates (rad) of unit vectors ``p (..., D)`` at ``u``: angle along the
    great circle, in ``basis``."""
    p = p / np.linalg.norm(p, axis=-1, keepdims=True)
    cos = np.clip(p @ u, -1.0, 1.0)
    v = p - cos[..., None] * u
    nv = np.linalg.norm(v, axis=-1, keepdims=True)
    ang = np.arccos(cos)[..., None]
    t = np.where(nv > 1e-12, v / np.maximum(nv, 1e-300), 0.0) * ang
    return t @ basis.T


class Region(NamedTuple):
    """An uncertainty region of an estimate at a nominal coverage ``level``.

    Attributes:
      kind: ``"ellipse"`` (near field: ``(x - centre)' covariance^-1 (x - centre) <=
        chi2_D(level)``), ``"interval"`` (far field, 2-D: azimuth ``lo..hi``) or
        ``"cone"`` (far field, 3-D: tangent-plane ellipse around ``centre``).
      level: nominal coverage (e.g. 0.9).
      centre: ``(D,)`` position (m) or unit vector.
      covariance: ``(D, D)`` m^2 (ellipse), ``(1, 1)`` rad^2 (interval) or ``(2, 2)``
        rad^2 in ``basis`` (cone).
      lo, hi: azimuth bounds (rad, ``lo <= hi``, unwrapped; interval only).
      half_angle: interval half-width or the cone's bounding half-angle (rad).
      basis: ``(2, 3)`` tangent axes of a cone, else None.
    """

    kind: str
    level: float
    centre: np.ndarray
    covariance: np.ndarray
    lo: float | None = None
    hi: float | None = None
    half_angle: float | None = None
    basis: np.ndarray | None = None

    def contains(self, point) -> bool:
        """Whether ``point`` (position, or direction for far field) lies in the region."""
        p = np.asarray(point, np.float64)
        if self.kind == "ellipse":
            d = p - self.centre
            q = chi2_quantile(self.level, d.size)
            return bool(d @ np.linalg.solve(self.covariance, d) <= q)
        if self.kind == "interval":
            az = math.atan2(p[1], p[0])
            mid = 0.5 * (self.lo + self.hi)
            diff = (az - mid + math.pi) % (2 * math.pi) - math.pi
            return bool(abs(diff) <= 0.5 * (self.hi - self.lo))
        t = _log_map(self.centre, p, self.basis)
        return bool(t @ np.linalg.solve(self.covariance, t) <= chi2_quantile(self.level, 2))

    def to_dict(self) -> dict:
        """JSON-able copy (angles in degrees as well as radians)."""
        d: dict = {
            "kind": self.kind,
            "level": float(self.level),
            "centre": [float(v) for v in self.centre],
            "covariance": np.asarray(self.covariance, float).tolist(),
        }
        if self.kind == "ellipse":
            w, v = np.linalg.eigh(self.covariance)
            q = chi2_quantile(self.level, self.centre.size)
            d["semi_axes_m"] = [float(math.sqrt(max(x, 0.0) * q)) for x in w]
            d["axes"] = v.T.tolist()
        if self.lo is not None:
            d.update(
                azimuth_lo_deg=math.degrees(self.lo),
                azimuth_hi_deg=math.degrees(self.hi),
            )
        if self.half_angle is not None:
            d["half_angle_deg"] = math.degrees(self.half_angle)
        return d


def _region_kind(region: str, field: str, dim: int) -> str:
    if region not in REGION_KINDS:
        raise ValueError(f"region must be one of {REGION_KINDS}, got {region!r}")
    if region == "auto":
        return "ellipse" if field == "near" else ("interval" if dim == 2 else "cone")
    want = "ellipse" if field == "near" else ("interval" if dim == 2 else "cone")
    if region != want:
        raise ValueError(
            f"region={region!r} does not fit a {field}-field {dim}-D grid: use region={want!r}"
            " (or 'auto'); an azimuth interval needs a 2-D far-field grid"
        )
    return region


def mic_covariance(engine: EvidenceEngine, estimate: np.ndarray, sigma: float) -> np.ndarray:
    """Covariance of the estimate caused by microphone position error ``sigma`` (m/coord).

    The TDOA model ``tau_p(x; r)`` linearised at the estimate: a position error ``dr``
    moves the pair delays by ``A dr``; the least-squares fit over the pairs moves the
    estimate by ``-(J' J)^+ J' A dr`` (``J = d tau / d x``, tangent coordinates for
    directions). Returns ``(d, d)`` (m^2, or rad^2 in the tangent basis).
    """
    mics = engine.mics.astype(np.float64)
    m, dim = mics.shape
    c = engine.config.c
    pairs = engine.pairs
    x = np.asarray(estimate, np.float64)
    if engine.field == "near":
        diff = x[None, :] - mics
        u = diff / np.maximum(np.linalg.norm(diff, axis=-1, keepdims=True), 1e-9)
        jac = (u[pairs[:, 0]] - u[pairs[:, 1]]) / c  # (P, D)
        dk, dl = -u[pairs[:, 0]] / c, u[pairs[:, 1]] / c  # d tau_p / d r_k, d r_l
    else:
        basis = _tangent_basis(x / np.linalg.norm(x))
        base = mics[pairs[:, 0]] - mics[pairs[:, 1]]
        jac = -(base @ basis.T) / c  # (P, d)
        uu = np.broadcast_to(x / np.linalg.norm(x), (pairs.shape[0], dim))
        dk, dl = -uu / c, uu / c
    a = np.zeros((pairs.shape[0], m * dim))
    for p, (k, l) in enumerate(pairs):
        a[p, k * dim : (k + 1) * dim] = dk[p]
        a[p, l * dim : (l + 1) * dim] = dl[p]
    g = np.linalg.pinv(jac) @ a
    return float(sigma) ** 2 * (g @ g.T)


def _window_draws(
    rng, engine: EvidenceEngine, n_used: int, n_max: int, bootstrap: int, sd: float
) -> tuple[np.ndarray, np.ndarray]:
    """The random draws of one window's region, in :func:`estimate_window`'s order:
    bootstrap weights ``(1 + bootstrap, n_max)`` and microphone position errors
    ``(1 + bootstrap, M, D)`` (m, standard deviation ``sd``; row 0 none)."""
    w = _bootstrap_weights(rng, n_used, n_max, int(bootstrap))
    dmics = sd * rng.standard_normal((w.shape[0], *engine.mics.shape))
    dmics[0] = 0.0
    return w, dmics


def _bootstrap_weights(rng, n_used: int, n_max: int, bootstrap: int) -> np.ndarray:
    """``(1 + bootstrap, n_max)``: row 0 all ones (the window's own sum), then resamplings
    with replacement of the ``n_used`` frames; zero columns pad to ``n_max``."""
    w = np.zeros((1 + bootstrap, n_max), np.float32)
    w[0, :n_used] = 1.0
    if bootstrap:
        w[1:, :n_used] = rng.multinomial(n_used, np.full(n_used, 1.0 / n_used), size=bootstrap)
    return w


def _mic_model(engine: EvidenceEngine, mic_model: str | None) -> str:
    model = DEFAULT_MIC_MODEL[engine.field] if mic_model is None else mic_model
    if model not in MIC_MODELS:
        raise ValueError(f"mic_model must be one of {MIC_MODELS} or None, got {mic_model!r}")
    return model


def estimate_window(
    engine: EvidenceEngine,
    gccs: np.ndarray,
    *,
    level: float = 0.9,
    region: str = "auto",
    bootstrap: int = DEFAULT_BOOTSTRAP,
    mic_sigma: float = DEFAULT_MIC_SIGMA,
    inflation: float | None = None,
    mic_model: str | None = None,
    rng=None,
    n_max: int | None = None,
) -> tuple[np.ndarray, Region, np.ndarray]:
    """Estimate and region from the window GCCs ``(n, P, L)`` of the accumulated frames.

    The accumulated map (the lookup of the summed GCC, equal to the sum of the frames'
    maps) gives the grid maximum; :meth:`~vinejax.rescue.engine.EvidenceEngine.zoom_fn`
    refines it below the grid spacing; the bootstrap resamples the frames (reweighted
    GCC sums, each searched over the grid points near the window's maximum and refined
    the same way: :meth:`~vinejax.rescue.engine.EvidenceEngine.weighted_peaks`).

    Returns ``(estimate (D,), region, accumulated map (G,))``. ``n_max`` pads the frame
    axis (a fixed shape for every window: one compilation).
    """
    gccs = np.asarray(gccs, np.float32)
    n = gccs.shape[0]
    if n < 1:
        raise ValueError("no frame to accumulate")
    summed = engine.maps(gccs.sum(axis=0)[None])[0]
    start = int(np.argmax(summed))
    n_max = max(n, int(n_max or n))
    if n_max > n:
        gccs = np.concatenate([gccs, np.zeros((n_max - n, *gccs.shape[1:]), np.float32)])
    rng = np.random.default_rng(0) if rng is None else rng
    model = _mic_model(engine, mic_model)
    # "bootstrap": each resampling also draws the microphones' position error (row 0: none)
    sd = float(mic_sigma) if model == "bootstrap" else 0.0
    w, dmics = _window_draws(rng, engine, n, n_max, bootstrap, sd)
    est = engine.weighted_peaks(w, gccs, start, dmics.astype(np.float32))
    centre, reg = _region(engine, est, level, region, mic_sigma, inflation, model)
    return centre, reg, summed


def _region(
    engine: EvidenceEngine, est: np.ndarray, level, region, mic_sigma, inflation, model
) -> tuple[np.ndarray, Region]:
    """``(estimate, region)`` of a window from its refined maxima ``est (1 + R, D)``: row
    0 the window's own, rows 1.. its bootstrap resamplings (see :func:`estimate_window`)."""
    centre, boot = est[0], est[1:]
    dim = centre.size
    kind = _region_kind(region, engine.field, dim)
    if engine.field == "far":
        centre = centre / np.linalg.norm(centre)
        basis = _tangent_basis(centre)
        t = _log_map(centre, boot, basis) if boot.size else np.zeros((0, basis.shape[0]))
    else:
        basis = None
        t = boot - centre
    d = t.shape[1]
    cov = t.T @ t / max(t.shape[0], 1)  # spread about the window's own estimate
    if model == "linear" or t.shape[0] == 0:  # the microphone error linearised
        cov = cov + mic_covariance(engine, centre, mic_sigma)
    cov = cov + np.eye(d) * engine.resolution**2 / 12.0
    cov = float(DEFAULT_INFLATION[engine.field] if inflation is None else inflation) * cov
    if kind == "ellipse":
        reg = Region("ellipse", float(level), centre, cov)
    elif kind == "interval":
        az = math.atan2(centre[1], centre[0])
        half = min(math.sqrt(chi2_quantile(level, 1) * cov[0, 0]), math.pi)
        reg = Region("interval", float(level), centre, cov, az - half, az + half, half)
    else:
        half = math.sqrt(chi2_quantile(level, 2) * float(np.linalg.eigvalsh(cov)[-1]))
        reg = Region("cone", float(level), centre, cov, half_angle=min(half, math.pi), basis=basis)
    return centre, reg


# --------------------------------------------------------------------------- windows


class WindowEstimate(NamedTuple):
    """The accumulated estimate of one window.

    Attributes:
      t0, t1: window start and end (s).
      estimate: ``(D,)`` position (m) or unit vector from the accumulated map of the
        window's valid, detected frames (sub-grid refined); None when none was detected
        (and, with ``integrate(skip_detected=True)``, for a window judged detected).
      region: :class:`Region` at the requested level, or None with the estimate.
      score: mean activity score of the window's valid frames (``-inf`` if none).
      detected: whether the window holds a source: its ``n_detected`` detections are
        unlikely from per-frame false alarms alone (:func:`~vinejax.rescue.detect.
        window_detected`); without a detector, ``n_detected >= 1``.
      n_frames: frames in the window; n_detected: of them valid and detected (accumulated).
      frames: ``(n_frames,)`` indices of the window's frames into the evidence.
      map: ``(G,)`` accumulated map, when asked for (``return_map=True``).
    """

    t0: float
    t1: float
    estimate: np.ndarray | None
    region: Region | None
    score: float
    detected: bool
    n_frames: int
    n_detected: int
    frames: np.ndarray
    map: np.ndarray | None = None


def window_indices(evidence: FrameEvidence, window_s: float, hop_s: float | None = None):
    """``[(t0, t1, frame indices)]`` of consecutive windows (a frame belongs to a window
    when it lies inside it entirely). Raises ValueError for a window shorter than a frame."""
    frame_s = evidence.frame_s
    win = check_duration("window_s", window_s)
    if win < frame_s * (1 - 1e-9):
        raise ValueError(
            f"window_s={window_s!r} is shorter than one frame ({frame_s:.4g} s): give"
            f" window_s >= {frame_s:.4g}"
        )
    hop = win if hop_s is None else check_duration("hop_s", hop_s)
    times = evidence.times
    start, end = float(times[0]), float(times[-1]) + frame_s
    eps = 1e-9 * max(1.0, end)
    out = []
    k = 0
    while True:
        t0 = start + k * hop
        if t0 + frame_s > end + eps:
            break
        t1 = min(t0 + win, end)
        idx = np.flatnonzero((times >= t0 - eps) & (times + frame_s <= t0 + win + eps))
        if idx.size:
            out.append((t0, t1, idx))
        k += 1
    return out


def integrate(
    evidence: FrameEvidence,
    *,
    window_s: float,
    hop_s: float | None = None,
    level: float = 0.9,
    region: str = "auto",
    bootstrap: int = DEFAULT_BOOTSTRAP,
    mic_sigma: float = DEFAULT_MIC_SIGMA,
    inflation: float | None = None,
    mic_model: str | None = None,
    window_false_alarm: float = 0.01,
    seed: int = 0,
    return_map: bool = False,
    skip_detected: bool = False,
) -> list[WindowEstimate]:
    """Accumulated estimates over consecutive windows of the evidence.

    Args:
      evidence: :class:`FrameEvidence` of a recording.
      window_s: window length (s), at least one frame.
      hop_s: window step (s), default ``window_s`` (adjacent windows).
      level: nominal coverage of the regions, in (0, 1).
      region: ``"auto"`` (ellipse near field, azimuth interval far field 2-D, cone far
        field 3-D) or one of them explicitly (:data:`REGION_KINDS`).
      bootstrap: resamplings of the window's frames for the region (>= 0; 0: only the
        microphone and grid terms).
      mic_sigma: assumed microphone position error per coordinate (m), >= 0.
      inflation: scale of the region covariance (> 0); None: :data:`DEFAULT_INFLATION`
        of the field.
      mic_model: ``"bootstrap"`` or ``"linear"`` (:data:`MIC_MODELS`); None:
        :data:`DEFAULT_MIC_MODEL` of the field.
      window_false_alarm: false-alarm rate of a window's detection (binomial test).
      seed: bootstrap seed.
      return_map: keep each window's accumulated map.
      skip_detected: leave the windows judged detected unestimated (``estimate``,
        ``region`` and ``map`` None), for a caller that estimates their sources itself
        (:func:`vinejax.rescue.sources.find_sources`, ``vinejax localize --sources``):
        their bootstrap is not computed. The random draws are made for every window
        as without it, so the other windows' regions are the same.

    Returns:
      one :class:`WindowEstimate` per window holding at least one frame.
    """
    if not isinstance(evidence, FrameEvidence):
        raise ValueError(f"evidence must be a FrameEvidence, got {type(evidence).__name__}")
    check_region_args(level, bootstrap, mic_sigma, inflation)
    if mic_model is not None and mic_model not in MIC_MODELS:
        raise ValueError(f"mic_model must be one of {MIC_MODELS} or None, got {mic_model!r}")
    _region_kind(region, evidence.engine.field, evidence.engine.mics.shape[1])
    if not 0 < float(window_false_alarm) < 1:
        raise ValueError(f"window_false_alarm must be in (0, 1), got {window_false_alarm!r}")
    eng = evidence.engine
    model = _mic_model(eng, mic_model)
    sd = float(mic_sigma) if model == "bootstrap" else 0.0
    windows = window_indices(evidence, window_s, hop_s)
    n_max = max(idx.size for _, _, idx in windows)
    rng = np.random.default_rng(seed)
    p = None if evidence.detector is None else evidence.detector.false_alarm
    rows, jobs = [], []  # jobs: (window, frames used, bootstrap weights, mic draws)
    for t0, t1, idx in windows:
        used = idx[evidence.detected[idx] & evidence.valid[idx]]
        valid = idx[evidence.valid[idx]]
        score = float(np.mean(evidence.scores[valid])) if valid.size else -math.inf
        if p is None:
            det = used.size >= 1
        else:
            det = window_detected(used.size, idx.size, p, float(window_false_alarm))
        # the draws of every window with frames, in order (skipped ones too): each
        # window's region is the same with or without skip_detected
        draws = _window_draws(rng, eng, used.size, n_max, bootstrap, sd) if used.size else None
        if used.size and not (det and skip_detected):  # (else the caller estimates it)
            jobs.append((len(rows), used, *draws))
        rows.append([t0, t1, None, None, score, bool(det), int(idx.size), int(used.size), idx])
    maps = [None] * len(rows)
    if jobs:  # every window at once: its summed map, then its maxima and bootstrap
        summed = eng.maps(np.stack([evidence.gccs[used].sum(axis=0) for _, used, _, _ in jobs]))
        gccs = np.zeros((len(jobs), n_max, *evidence.gccs.shape[1:]), np.float32)
        for j, (_, used, _, _) in enumerate(jobs):
            gccs[j, : used.size] = evidence.gccs[used]
        est = eng.weighted_peaks_batch(
            np.stack([w for _, _, w, _ in jobs]), gccs, np.argmax(summed, axis=1),
            np.stack([d for _, _, _, d in jobs]).astype(np.float32),
        )  # fmt: skip
        for j, (k, _, _, _) in enumerate(jobs):
            rows[k][2:4] = _region(eng, est[j], level, region, mic_sigma, inflation, model)
            maps[k] = summed[j] if return_map else None
    return [WindowEstimate(*row, maps[k]) for k, row in enumerate(rows)]


def check_region_args(level, bootstrap, mic_sigma, inflation) -> None:
    """ValueError naming the first bad region argument."""
    try:
        lv = float(level)
    except (TypeError, ValueError):
        lv = math.nan
    if not 0 < lv < 1:
        raise ValueError(f"level must be a coverage in (0, 1), e.g. 0.9; got {level!r}")
    if isinstance(bootstrap, bool) or int(bootstrap) != bootstrap or bootstrap < 0:
        raise ValueError(f"bootstrap must be an integer >= 0, got {bootstrap!r}")
    if not (np.isscalar(mic_sigma) and math.isfinite(mic_sigma) and mic_sigma >= 0):
        raise ValueError(f"mic_sigma must be a length >= 0 (m), got {mic_sigma!r}")
    if inflation is not None and not (
        np.isscalar(inflation) and math.isfinite(inflation) and inflation > 0
    ):
        raise ValueError(f"inflation must be > 0, got {inflation!r}")
