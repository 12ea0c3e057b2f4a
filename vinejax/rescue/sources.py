"""Several sources per window: find a peak, suppress it in every pair's GCC, search again.

As ODAS does: once a source is found at ``x``, each pair's GCC is set to zero within
``suppress_s`` seconds of the pair's TDOA ``tau_p(x)`` (:meth:`vinejax.rescue.engine.
EvidenceEngine.suppression_mask`), in every frame of the window, and the maps are
recomputed from the suppressed GCCs (the map is linear in them). The next source is
reported when the window passes either of two tests (Bonferroni within
``window_false_alarm``), so the search stops at the first peak that is not detected
(or at ``k_max``):

* the accumulated-window test (a detector calibrated with ``accumulated_rate``, the
  default): :func:`~vinejax.rescue.detect.accumulated_score` of the window's valid
  frames (the peak of their mean map, the found sources suppressed) above
  :meth:`~vinejax.rescue.detect.Detector.accumulated_threshold` for the window's length,
  at the rate ``accumulated_rate``: a static source's coherence adds up over the
  frames, the diffuse noise's averages out;
* the per-frame window tests at the rest of the rate: each frame scored and detected
  again with the window's :class:`~vinejax.rescue.detect.Detector`, the counts through
  :func:`~vinejax.rescue.detect.window_test` (binomial tests at the detector's rate and
  at its looser ``window_rate``): a few strong frames (a call) pass them.

Each source is accumulated over the frames that carry it (``accumulate``) and gets its
own score and calibrated region (:func:`vinejax.rescue.evidence.estimate_window`).

Measured (``benchmarks/bench_rescue.py --sections two``): in the rooms, the stop rule's
noise-only nulls are set by the noise's static directional sources (the calibration's
free-field ducts, or the site's machinery in a recording), which accumulate like a
source; a second talker's residue after the first is suppressed is often below them.
With a noise-only recording of the site the detector learns that machinery as KNOWN
INTERFERERS (:attr:`~vinejax.rescue.detect.Detector.interferers`): they are suppressed in
every window before the search (never reported; a victim within ~10 degrees of one is
suppressed with it, unless the window holds more than the machine there:
:meth:`~vinejax.rescue.detect.Detector.occupied`) and in the noise the further-source
thresholds are calibrated on, which then fall to the diffuse field's level. At that
level reflections and the rest of the first source's peak can pass too: the RELATIVE
stop rule (``relative_stop``, :data:`DEFAULT_RELATIVE_STOP`) stops at a further source
weaker than that share of the first's accumulated score.

Once the search has found two or more sources, each is estimated again (``reestimate``,
:func:`reestimate_mask`) with the others suppressed, from the pairs in which their TDOAs
are far from its own: the search's estimates are biased by the sources around them.
Measured (``benchmarks/bench_two_speech.py``: bench_rescue's speech scenes, site
recording): both talkers are active in every 1 s window (at least 3 of its 21 frames each
above the talker's clip median), so silence explains no miss; at 13 dB 11 of the 29
missed talkers were found but more than 5 degrees off (5 after the re-estimate), the
other misses lie within 25 degrees of the site's machine: its known-interferer
suppression cuts their lobes, and :meth:`~vinejax.rescue.detect.Detector.occupied` fires
in only 9 of 24 windows with a talker within 6 degrees of the machine: its null is
noise-only windows, and PHAT shares each bin's coherence among the sources, so a talker
elsewhere lowers the machine direction's statistic (one-talker windows: 0.04-0.10 against
thresholds of 0.10-0.13 at 16 frames) and a talker at the machine with another talker
present often stays below the threshold. A statistic that does not depend on the other
sources' share (calibrated anew) is the next step there (measured, sixth session: per
frame, the count of frames above the machine's 99 % noise-only quantile does not separate
them either: 2-10 of 21 frames with a talker 2 degrees from the machine, 0-5 with one
talker 32 degrees away, whose lobe leaks into the machine's region).

PAIR NORMALIZATION of the accumulated test (:data:`~vinejax.rescue.detect.
DEFAULT_ACCUMULATED_MIN_PAIRS`): a talker 10-25 degrees from a known machine keeps only
4-6 of the paper circle's 10 pairs outside the machine's suppression, so its plain
accumulated score is diluted by the cut pairs. With a detector calibrated so, the test
scores each direction by the mean coherence of the pairs the known interferers'
suppression leaves it (at least 3; the nulls calibrated the same way), and a source found
so is estimated from the pairs that still see it (:func:`seen_pairs`); the relative stop
keeps comparing the plain scores its constant was calibrated on. Measured
(``benchmarks/bench_two_speech.py --recalibrate '{}'`` on bench_rescue's scenes,
site recordings, 60 windows each, plain -> normalized): both within 5 deg white 13 dB
83 -> 90 %, white 0 dB 95 -> 88 %, speech 13 dB 63 -> 70 %, speech 0 dB 47 -> 47 %; one
source spurious second 1.7 / 5.0 / 1.7 / 0 -> 1.7 / 0 / 1.7 / 1.7 % (the normalized
nulls are higher: fewer weak seconds, true or not); held-out seeds 9000+ (24 windows each)
96 / 54 / 71 / 8 -> 96 / 58 / 79 / 8 %, spurious 0 / 4.2 / 0 / 0 -> 0 %; held-out
one-source seeds 20000+ (white 13 dB, 126 windows) 0 -> 2.4 % (results
``two_*_s6*.md``). A relative stop of 0.40 instead reads speech 13 dB 67 %, white 13 dB
85 %. Normalizing the relative stop's ratio as well reads speech 13 dB 75 % (70 % without
:func:`seen_pairs`; floors of 3 and 5 pairs read the same, 2 raises the spurious rate to
5 %), but its held-out one-source seconds (seeds 20000+) rise from 0 to 11 % (white
13 dB) and 6 % (speech 13 dB): the cut pairs' ambiguity (each pair's TDOA is shared by
its mirror direction) amplifies reflections far from the machine as well. At speech 0 dB
the 1 s map is the limit, not the search: an oracle taking each talker's local map
maximum within 15 degrees of its truth gets both within 5 degrees in 72 % of windows (83 %
at 2 s; ``benchmarks/bench_two_ceiling.py``), the forced two peaks 47 %.

The stop rule's null for the ``k``-th further source is "the ``k`` found sources and
the noise": its per-frame threshold is :meth:`~vinejax.rescue.detect.Detector.
next_threshold` (calibrated on the detector's noise with the GCC suppressed around
``k`` random directions: the found sources' TDOA bands removed, the noise's own peaks,
machinery included, kept; the accumulated test's the same on accumulated noise windows);
the first source uses the evidence pass's decision (score or level rise) or the
accumulated test.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from vinejax.rescue.detect import (
    Detector,
    accumulated_map,
    activity_score,
    detect,
    normalized_maps,
    window_test,
)
from vinejax.rescue.evidence import (
    DEFAULT_BOOTSTRAP,
    DEFAULT_MIC_SIGMA,
    FrameEvidence,
    Region,
    WindowEstimate,
    check_region_args,
    estimate_window,
)

__all__ = ["SourceEstimate", "find_sources", "default_suppression", "DEFAULT_RELATIVE_STOP"]
__all__ += ["reestimate_mask", "REESTIMATE_SEPARATION", "REESTIMATE_MIN_PAIRS", "seen_pairs"]

#: find_sources' relative stop rule: a further source's accumulated score must be at least
#: this share of the first source's. Calibrated on held-out single-source scenes, none of
#: the benchmark's (``python benchmarks/bench_two_heldout.py --scenes 4 --interferers 0,2
#: --relative 0.3,0.35,0.4,0.45,0.5``: seeds 9000+, rooms 7 x 6 x 3 m / 9 x 8 x 3.2 m /
#: 8.5 x 6.5 x 2.8 m at RT60 0.3 / 0.45 / 0.35 s, white and speech at 13 and 0 dB, site
#: recordings with the known interferers learned): the second found source's score over
#: the first's in 96 one-source windows is at most 0.348 (6 windows have a second; 99th
#: percentile 0.32), so 0.35, the smallest 0.05 step above all of them; two-talker
#: windows there keep their seconds (ratios ~0.6-0.8 at 13 dB; speech 13 dB both-found
#: 67 % with the rule and without it). That run predates Detector.occupied; rerun after
#: it (``--relative 0.35,0.5 --tag two_heldout_final``) one one-source window of 96 has a
#: second (ratio 0.43, not stopped), and 0.35 changes no held-out figure (0.5 costs white
#: 0 dB both-found 54 -> 42 %); the benchmark's reading without it is
#: ``bench_rescue.py --sections two``'s "no relative stop" row. Sixth session, 252 more
#: held-out one-talker windows (``bench_two_heldout.py --one-only --base-seed 20000
#: --scenes 21``, white and speech 13 dB): white 0 of 126 above 0.35 (largest 0.348), but
#: speech 8 of 126 (6.3 %; 99th percentile 0.70, largest 0.76, in 6 of 21 scenes), which
#: no constant can stop without stopping two-talker seconds (ratios ~0.6-0.8): kept
DEFAULT_RELATIVE_STOP = 0.35


class SourceEstimate(NamedTuple):
    """One source of a window.

    Attributes:
      estimate: ``(D,)`` position (m) or unit vector (accumulated, sub-grid refined).
      region: :class:`~vinejax.rescue.evidence.Region`.
      score: mean activity score of the window's valid frames once the sources found
        before this one are suppressed.
      detected: True (a source that is not detected ends the search and is not listed).
      n_frames: frames in the window; n_detected: frames in which this source was
        detected (the ones accumulated).
      accumulated_score: :func:`~vinejax.rescue.detect.accumulated_score` of the window's
        valid frames once the sources found before this one are suppressed (None when
        the detector has no accumulated-window test).
    """

    estimate: np.ndarray
    region: Region
    score: float
    detected: bool
    n_frames: int
    n_detected: int
    accumulated_score: float | None = None


def default_suppression(evidence: FrameEvidence) -> float:
    """Default half-width (s) of the GCC suppression: ``1 / f_max``, twice the main lobe's
    half-width ``1 / (2 f_max)`` of a PHAT GCC whose band ends at ``f_max``."""
    return 1.0 / evidence.engine.fmax


def _window_frames(evidence: FrameEvidence, window) -> np.ndarray:
    if isinstance(window, WindowEstimate):
        return np.asarray(window.frames, np.int64)
    try:
        t0, t1 = (float(t) for t in window)
    except (TypeError, ValueError):
        raise ValueError(
            f"window must be a WindowEstimate or (t0, t1) seconds, got {window!r}"
        ) from None
    if not t1 > t0:
        raise ValueError(f"window (t0, t1) must have t1 > t0, got {window!r}")
    eps = 1e-9 * max(1.0, abs(t1))
    idx = np.flatnonzero(
        (evidence.times >= t0 - eps) & (evidence.times + evidence.frame_s <= t1 + eps)
    )
    if idx.size == 0:
        raise ValueError(
            f"window {window!r} holds no whole frame ({evidence.frame_s:.4g} s each): widen it"
        )
    return idx


def find_sources(
    evidence: FrameEvidence,
    window,
    *,
    k_max: int = 4,
    detector: Detector | None = None,
    level: float = 0.9,
    region: str = "auto",
    bootstrap: int = DEFAULT_BOOTSTRAP,
    mic_sigma: float = DEFAULT_MIC_SIGMA,
    inflation: float | None = None,
    mic_model: str | None = None,
    suppress_s: float | None = None,
    window_false_alarm: float = 0.01,
    seed: int = 0,
    accumulate: str = "detected",
    relative_stop: float | None = DEFAULT_RELATIVE_STOP,
    reestimate: bool = True,
) -> list[SourceEstimate]:
    """Up to ``k_max`` sources in a window, strongest first.

    Args:
      evidence: :class:`~vinejax.rescue.evidence.FrameEvidence` of the recording.
      window: a :class:`~vinejax.rescue.evidence.WindowEstimate` (its frames) or
        ``(t0, t1)`` seconds (the frames lying inside).
      k_max: most sources to report, >= 1.
      detector: the per-frame detector (default: the evidence's); needed to decide
        when to stop.
      level, region, bootstrap, mic_sigma, inflation, mic_model: the regions, as
        :func:`vinejax.rescue.evidence.integrate`.
      suppress_s: half-width (s) of the suppression around each found TDOA
        (default :func:`default_suppression`).
      window_false_alarm: the window test's false-alarm rate per source
        (:func:`~vinejax.rescue.detect.window_test`): the stated rate at which a window
        with ``k`` sources reports a ``k + 1``-th.
      seed: bootstrap seed.
      accumulate: the frames a source that passes the accumulated-window test is
        estimated from: ``"valid"`` (every valid frame of the window, the map the test
        scored) or ``"detected"`` (the frames that carry it: for the first source the
        evidence's detections, for a further one the frames whose suppressed score
        passes the detector's loose :meth:`~vinejax.rescue.detect.Detector.
        window_threshold`; every valid frame when none does). A source found by the
        per-frame tests alone is estimated from their detections either way.
      relative_stop: a RELATIVE stop rule (None: off): a further source (``k >= 1``) is
        reported only when its accumulated score is at least ``relative_stop`` times the
        first source's (as ODAS weighs its sources by energy), so a reflection or the
        rest of the first source's peak, which its absolute tests may pass once the
        thresholds are at the diffuse level, stops the search. It applies where the
        accumulated scores exist (a detector with an accumulated-window test, a window
        at least its shortest calibrated length), else no source is stopped by it.
        Default :data:`DEFAULT_RELATIVE_STOP` (measured, see there).
      reestimate: once the search has found two or more sources, estimate each one again
        (estimate and region, from the same frames) with every OTHER found source
        suppressed and, of the pairs, only those in which no other source's TDOA lies
        within :data:`REESTIMATE_SEPARATION` suppression widths of its own
        (:func:`reestimate_mask`): the search's estimates are biased by the sources
        found around them (the first's map still holds the others' lobes; a further
        one's lobe is cut by the found ones' suppression in the pairs where their TDOAs
        are close). A re-estimate that leaves the source's own suppression band (some
        pair's TDOA more than ``suppress_s`` from the search's estimate's) is not taken.
        The search and its stop decisions are unchanged (and so is every one-source
        window). False: the search's estimates. Measured:
        ``benchmarks/bench_two_speech.py`` (see :data:`REESTIMATE_SEPARATION`).

    Returns:
      list of :class:`SourceEstimate` (empty when not even the first peak is detected).
    """
    if not isinstance(evidence, FrameEvidence):
        raise ValueError(f"evidence must be a FrameEvidence, got {type(evidence).__name__}")
    if isinstance(k_max, bool) or not isinstance(k_max, int | np.integer) or k_max < 1:
        raise ValueError(f"k_max must be an integer >= 1 (sources per window), got {k_max!r}")
    detector = evidence.detector if detector is None else detector
    if detector is None:
        raise ValueError(
            "detector is None and the evidence has none: find_sources needs a Detector"
            " (vinejax.rescue.calibrate_detector) to decide when the next peak is not a source"
        )
    if not isinstance(detector, Detector):
        raise ValueError(f"detector must be a Detector, got {type(detector).__name__}")
    check_region_args(level, bootstrap, mic_sigma, inflation)
    if not 0 < float(window_false_alarm) < 1:
        raise ValueError(f"window_false_alarm must be in (0, 1), got {window_false_alarm!r}")
    acc_rate = 0.0 if detector.accumulated_rate is None else float(detector.accumulated_rate)
    if acc_rate and float(window_false_alarm) <= acc_rate:
        raise ValueError(
            f"window_false_alarm ({window_false_alarm!r}) must be above the detector's"
            f" accumulated_rate ({acc_rate:g}): the per-frame window tests get the rest"
        )
    if not isinstance(reestimate, bool | np.bool_):
        raise ValueError(f"reestimate must be True or False, got {reestimate!r}")
    if accumulate not in ("valid", "detected"):
        raise ValueError(f"accumulate must be 'valid' or 'detected', got {accumulate!r}")
    if relative_stop is not None:
        try:
            rel = float(relative_stop)
        except (TypeError, ValueError):
            rel = math.nan
        if isinstance(relative_stop, bool) or not 0 < rel < 1:
            raise ValueError(f"relative_stop must be in (0, 1) or None, got {relative_stop!r}")
    width = default_suppression(evidence) if suppress_s is None else suppress_s
    if not (np.isscalar(width) and math.isfinite(width) and width > 0):
        raise ValueError(f"suppress_s must be a positive duration (s), got {suppress_s!r}")
    eng = evidence.engine
    idx = _window_frames(evidence, window)
    valid = idx[evidence.valid[idx]]
    if valid.size == 0:
        return []
    gccs = evidence.gccs[valid]
    # the site's machinery, suppressed from the start, except where a window holds more
    # than the machine in its direction (a victim there: Detector.occupied)
    known = (
        None
        if not detector.interferers
        else detector.interferer_mask(eng, keep=~detector.occupied(eng, gccs))
    )
    mask = np.ones(gccs.shape[1:], np.float32) if known is None else known
    # the pair normalization of the accumulated test: by the pairs the known interferers'
    # suppression leaves each direction (its nulls were calibrated so), none without them
    min_pairs = None if known is None else detector.accumulated_min_pairs
    cover = None if min_pairs is None else eng.maps(known[None])[0]
    region_kw = {
        "level": level, "region": region, "bootstrap": bootstrap, "mic_sigma": mic_sigma,
        "inflation": inflation, "mic_model": mic_model, "n_max": idx.size,
    }  # fmt: skip
    rng = np.random.default_rng(seed)
    out: list[SourceEstimate] = []
    carried: list[np.ndarray] = []  # per found source: the frames it was accumulated over
    for k in range(int(k_max)):
        acc_t = detector.accumulated_threshold(valid.size, k)
        acc = acc_map = acc_test = None
        if acc_t is not None:
            # the relative stop compares the plain scores (its constant was calibrated on
            # them), the accumulated test the pair-normalized one (its nulls were)
            acc_map = accumulated_map(eng, gccs, mask)
            acc = float(activity_score(acc_map[None], eng.num_pairs, detector.statistic)[0])
            acc_test = acc
            if min_pairs is not None:
                acc_map = normalized_maps(acc_map, cover, eng.num_pairs, min_pairs)
                acc_test = float(
                    activity_score(acc_map[None], eng.num_pairs, detector.statistic)[0]
                )
        first_acc = out[0].accumulated_score if out else None
        if relative_stop is not None and k and acc is not None and first_acc is not None:
            if acc < float(relative_stop) * first_acc:
                # weaker than the first by more than the rule allows: no per-frame test
                # can keep it, so its frames' maps are not computed
                break
        if k == 0 and detector.statistic == eng.statistic and known is None:
            scores = evidence.scores[valid]  # the evidence pass scored these very maps
        else:
            maps = evidence.frame_maps(valid) if k == 0 and known is None else eng.maps(gccs * mask)
            scores = activity_score(maps, eng.num_pairs, detector.statistic)
        if k == 0 and detector == evidence.detector:
            det = evidence.detected[valid]  # score or level rise, as the evidence decided
        elif k == 0:
            if detector.rise_db is not None:
                raise ValueError(
                    "detector has a level-rise term but is not the evidence's: pass it to"
                    " frame_evidence (which keeps the levels) or leave detector=None"
                )
            det = detect(scores, detector)
        else:  # the null of a further source: the found ones suppressed, noise kept
            det = np.isfinite(scores) & (scores > detector.next_threshold(k))
        tests = [(det, detector.false_alarm)]
        loose = detector.window_threshold(k)
        if loose is not None:  # many weak frames (window_test)
            tests.append((np.isfinite(scores) & (scores > loose), detector.window_rate))
        frame_alpha = float(window_false_alarm) - (0.0 if acc_t is None else acc_rate)
        passed = window_test(tests, idx.size, frame_alpha)
        acc_pass = acc_test is not None and acc_test > acc_t
        if not acc_pass and passed is None:
            break
        if not acc_pass:
            det = tests[passed][0]
        elif accumulate == "valid":
            det = np.ones(valid.size, bool)  # the accumulated test: the window's frames
        else:  # the frames that carry this source: per-frame detections (loosest further)
            det = tests[0][0] if k == 0 else tests[-1][0]
            det = det if det.any() else np.ones(valid.size, bool)
        n_det = int(det.sum())
        use = mask
        if acc_pass and min_pairs is not None:
            # the pair-normalized map's peak: estimated from the pairs that still see it
            use = mask * seen_pairs(eng, mask, eng.grid[int(np.argmax(acc_map))])[:, None]
        est, reg, _ = estimate_window(eng, (gccs * use)[det], rng=rng, **region_kw)
        out.append(
            SourceEstimate(est, reg, float(np.mean(scores)), True, int(idx.size), n_det, acc)
        )
        carried.append(det)
        mask = mask * eng.suppression_mask(est[None], width)
    if reestimate and len(out) > 1:
        base = np.ones(gccs.shape[1:], np.float32) if known is None else known
        points = np.stack([s.estimate for s in out])
        for j, (s, det) in enumerate(zip(out, carried, strict=True)):
            m_j = base * reestimate_mask(eng, points, j, width)
            est, reg, _ = estimate_window(eng, (gccs * m_j)[det], rng=rng, **region_kw)
            tau = eng.pair_tdoas(np.stack([est, s.estimate]))
            if np.all(np.abs(tau[0] - tau[1]) <= width):  # still within its own band
                out[j] = s._replace(estimate=est, region=reg)
    return out


#: :func:`reestimate_mask`'s pair rule: a source is re-estimated from the pairs in which
#: every other found source's TDOA lies at least this many suppression half-widths
#: (``suppress_s``) from its own. A suppression band reaches ``suppress_s`` = ``1 /
#: f_max`` from the other's TDOA and the source's PHAT main lobe ``1 / (2 f_max)`` on
#: either side of its own, so below 1.5 the band cuts the lobe; 2 keeps a margin for the
#: first side lobe's slope. On the paper circle two sources 60 degrees apart have 2-3 of
#: the 10 pairs below 2 (0.2-1.5 widths), the other 7-8 pairs keep 1.9-6.3
REESTIMATE_SEPARATION = 2.0
#: :func:`reestimate_mask` keeps at least this many pairs (the most separated ones)
REESTIMATE_MIN_PAIRS = 3


def reestimate_mask(engine, points, j: int, width_s: float) -> np.ndarray:
    """``(P, W)`` float32 GCC mask of source ``j`` of found sources ``points (K, D)``:
    every other source suppressed (``width_s`` half-width,
    :meth:`~vinejax.rescue.engine.EvidenceEngine.suppression_mask`) and whole pairs
    zeroed where another source's TDOA lies within ``REESTIMATE_SEPARATION * width_s`` of
    source ``j``'s (at least :data:`REESTIMATE_MIN_PAIRS` pairs kept: the most separated).
    The map of the masked GCC is then source ``j``'s alone in the pairs that resolve it
    from the others (:func:`find_sources`' ``reestimate``)."""
    pts = np.asarray(points, np.float64)
    k = pts.shape[0]
    if not 0 <= int(j) < k:
        raise ValueError(f"j must index one of the {k} points, got {j!r}")
    others = np.delete(pts, int(j), axis=0)
    if others.shape[0] == 0:
        return np.ones((engine.num_pairs, engine.lags.size), np.float32)
    tau = engine.pair_tdoas(pts)  # (K, P)
    sep = np.min(np.abs(np.delete(tau, int(j), axis=0) - tau[int(j)][None]), axis=0)  # (P,)
    keep = sep >= REESTIMATE_SEPARATION * float(width_s)
    if keep.sum() < REESTIMATE_MIN_PAIRS:
        keep = np.zeros_like(keep)
        keep[np.argsort(-sep, kind="stable")[:REESTIMATE_MIN_PAIRS]] = True
    return engine.suppression_mask(others, float(width_s)) * keep[:, None].astype(np.float32)


def seen_pairs(engine, mask, point) -> np.ndarray:
    """``(P,)`` float32: 1 for the pairs in which GCC mask ``mask (P, W)`` keeps the lag
    nearest to ``point (D,)``'s TDOA, 0 for those whose suppression covers it: the pairs
    that still see a source there (:func:`find_sources` estimates a source found by the
    pair-normalized accumulated map from them, so that the plain map it refines peaks
    where the normalized one did)."""
    tau = engine.pair_tdoas(np.asarray(point, np.float64)[None])[0]  # (P,)
    lag_t = engine.lags * engine.lag_seconds
    near = np.argmin(np.abs(lag_t[None, :] - tau[:, None]), axis=1)
    seen = np.asarray(mask, np.float32)[np.arange(engine.num_pairs), near] > 0.5
    if not seen.any():  # a direction with no pair left: every pair (the plain map)
        seen[:] = True
    return seen.astype(np.float32)
