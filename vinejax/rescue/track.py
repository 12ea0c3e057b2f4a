"""Tracks of moving sources: constant-velocity Kalman filters, gating, birth, death, assignment.

A :class:`Tracker` takes, at each time ``t``, the detections of one frame or window
(``(K, D)``: positions in metres in near field, unit direction vectors in far field) and
returns the confirmed :class:`Track` s. Each track is a constant-velocity Kalman filter
(white-acceleration process noise, spectral density ``process_noise``):

- near field: Cartesian state ``[p (D), v (D)]`` in m and m/s, ``D`` in (2, 3);
- far field on the circle (``D = 2`` unit vectors): state ``[azimuth, angular velocity]``
  (rad, rad/s) with the azimuth innovation wrapped to ``(-pi, pi]``;
- far field on the sphere (``D = 3`` unit vectors): a tangent-plane (error-state) filter.
  The track keeps its direction ``u`` and an orthonormal basis ``(e1, e2)`` of the tangent
  plane at ``u``; the state is ``[a1, a2, w1, w2]`` (tangent offset, rad, always folded
  back into ``u``; angular velocity in rad/s). Prediction moves ``u`` along the great
  circle of ``w`` and parallel-transports the basis (so velocity coordinates are kept);
  the innovation of a direction ``z`` is the logarithmic map of ``z`` at ``u`` in the basis.

Assignment: a detection ``j`` may feed track ``i`` only inside the chi-square gate
``y^T S^-1 y <= chi2_quantile(gate, dof)`` (Mahalanobis distance of the innovation ``y``
with covariance ``S``; ``dof`` = measurement dimension: 1 on the circle, 2 on the sphere,
``D`` in near field), and optionally within ``max_distance`` (m or rad). Among gated pairs
the cost is ``d^2 + log det S`` (the negative log-likelihood up to a constant) and the
assignment is the optimal one (:func:`assign`, the Hungarian algorithm; no SciPy needed)
or greedy nearest-neighbour (``assignment="nearest"``). Confirmed tracks are served first,
then tentative ones with the detections left (so a clutter-born track never steals a
confirmed track's detection).

Birth and death: a detection that no track takes and that lies outside every confirmed
track's gate starts a tentative track; it is confirmed (gets an id, ``active``) after
``birth_n`` hits, and dropped when silent for more than ``tentative_s``. A confirmed track
coasts (prediction only) through silence (a talker's pauses) and dies when silent for
more than ``death_s``, or earlier when its position standard deviation passes
``max_sigma``. While it coasts its gate grows with the predicted covariance, capped at
``gate_sigma`` (far field), so it takes its source back, with the same id, after a pause
without catching detections far away.

Merging: two confirmed tracks that follow one source (a second track started by a run of
reflections beside the source, which then shares its detections) are merged when the
track-to-track test cannot tell their states apart: ``d^T (P_i + P_j)^-1 d <=
chi2_quantile(merge_gate, n)`` with ``d`` the difference of the full states (position and
velocity; ``n`` their dimension), each covariance capped like the gate (``gate_sigma``) so
that a coasting track is not merged into another source only because it grew uncertain.
The track with more hits keeps its id and takes the fused state; ``merge_gate=False``
never merges.

Offline, :meth:`Tracker.smoothed` runs the Rauch-Tung-Striebel smoother over a track's
whole history (``keep_history=True``): every state then uses the detections after it too.
With ``lag=L`` it is the fixed-lag smoother: each state uses the detections up to ``L`` s
after it, what a live display ``L`` s late shows (:meth:`Tracker.lagged` gives the latest
such state; ``history_s`` bounds the memory a live stream keeps for it).

Measured (``python benchmarks/bench_rescue.py --sections track --tag rescue_b``: a source
at 1 m/s on a 2 m circle for 60 s, RT60 0.3, 13 dB, errors against the direction the
frame's sound arrives from, in brackets against the source at the frame centre, which the
sound left 5.8 ms later): on white noise with the exact array the filter's error is 0.704x
(0.747x) the per-frame error, a 0.1 s lag 0.578x (0.649x), 0.5 s 0.269x (0.472x), the
whole-track smoother 0.225x (0.453x); with 1.5 cm microphone error every reading stays
above 0.89x (the microphone error's azimuth bias alone is 0.85x); on speech the filter is
0.06x (exact array) and 0.14x (1.5 cm error). Where the filter's white-noise figure comes
from (``python benchmarks/bench_track_floor.py``): the white frames' errors are not white.
0.26 deg of their 0.35 deg mean is a position bias that comes back at the same point of
the orbit on every lap (lap-to-lap correlation of 4-degree bin means 0.72-0.79), made by
the room's reflections (the same scene anechoic: 0.10 deg, and no longer correlated with
it; without the directional noise source: unchanged). At 1 m/s it changes within about a
second, which the filter cannot tell from motion: it keeps 86 % of the bias's rms (0.318
-> 0.273 deg) while it removes 61 % of the rest's (0.334 -> 0.129 deg; white errors of the
same sd would give 0.40x). Neither a lag (signed mean error -0.001 deg) nor the birth
transient (without the first 30 frames: 0.694x) explains it. Each change alone: initial
speed 0.5 / 2 rad/s 0.716x / 0.702x; a per-detection measurement noise from the frame's
map (8 deg x (median peak curvature / the frame's) ** 0.5 / 1): 0.697x / 0.703x;
``score_noise`` 0.704x; measurement noise 4 deg 0.863x (2 / 1 deg: 0.94x; a smaller noise
smooths less). Only a narrower bandwidth helps: process noise 0.03 / 0.01 gives 0.56x /
0.45x, a causal filter that passes a constant-rate orbit reaches 0.31x with 1.9 s of
memory; but on a walker who walks 3 s and stands 2 s with this scene's own errors the
filter is then 5.5x / 9.5x the per-frame error (the defaults 3.2x), which is what
:data:`DEFAULT_PROCESS_NOISE` rules out. On another seed and start (9100, 120 deg) the
filter is 0.748x with the same picture (position bias 0.27 of 0.36 deg; process noise
0.03: 0.614x). Over nine 60 s speech scenes (``python benchmarks/bench_track_seeds.py``)
the live tracks switch at most once on 6/9, the 0.1 s fixed-lag paths on 6/9, the 0.5 s
ones on 8/9, the whole-track smoothed ones on 9/9. ``Tracker(score_noise=detector
threshold)`` weighs the frames detected with a weak map peak down (see
:data:`DEFAULT_SCORE_POWER`): on bench_rescue's speech scenes the filter goes 0.061x ->
0.048x (exact array) and 0.144x -> 0.129x (1.5 cm), the white rows are unchanged; over
bench_track_seeds' nine scenes the live switches go 9 -> 3 (at most one on 6/9 -> 8/9;
9601 keeps 2), the filter's error ratio drops on every scene. In the near field (``python
benchmarks/bench_track_near.py``: the same nine scenes' speech on a 1 m circle at 1 m/s)
it is not worse: 161 -> 151 switches (exact array 3 -> 0; with 1.5 cm microphone error
fewer on 4 of 8 scenes, more on 3, 158 -> 151 over them), but there the tracks fail either
way: with 1.5 cm error at a third to a half of the detected frames no track is within 0.35
m of the source, 13-30 switches per minute. Why (``python
benchmarks/bench_track_near_diag.py``, two such scenes and the exact one): with 1.5 cm
error the per-frame range is unresolved, 39-40 cm mean absolute error without a bias,
against a 1.5-2.3 deg median azimuth error; 96 % of the frames off the 0.35 m gate are off
in range. The tracks hand over as often when matched by azimuth (12 and 25 switches), and
no one change of the defaults helps on both scenes without breaking the exact one
(measurement noise 0.3 m: 15 / 12 switches, exact 0 -> 14; a covariance of 0.4 m along
the range and 3.5 cm across: 15 / 19, exact 0 -> 19; process noise 0.3 or gate 0.95:
more).

The clean-frame / manoeuvre model (:data:`ADAPTIVE_FAR`, a named option, off by default):
the 8-degree default is 18x the spread of a white-noise frame (0.44 deg sd), so its
innovations can never show a manoeuvre and the only way below 0.7x is a narrower bandwidth
that a walker who stops cannot follow. ``Tracker("far", score_noise=threshold,
**ADAPTIVE_FAR)`` gives a detection scoring at or above the threshold its own precision
(``clean_noise`` 0.5 deg), keeps 8 deg as the floor of the association gate
(``gate_noise``), and runs a nearly-constant-velocity model (process noise 1e-4) that
switches to 1 rad^2/s^3 while the track's fading normalized innovation squared is above 2
(``manoeuvre_noise``). On bench_rescue's scenes (``python benchmarks/bench_rescue.py
--sections track --tag rescue_t6``) the white exact row's filter reads 0.599x (against the
scene's truth 0.672x; the defaults 0.704x / 0.747x), and on bench_track_floor's walker who
walks 3 s and stands 2 s with that scene's errors (``python benchmarks/bench_track_floor.py
--scenes 9000:30,9100:120 --no-attribution``) the real tracker is 0.970x / 0.979x the
per-frame error on the two scenes' errors, where the defaults lag 3.15x / 3.10x (each piece
alone off: without clean_noise 18.9x, without gate_noise 7.5x and 26-28 switches, without
the low process noise the orbit 0.92x, without manoeuvre_noise 6.0x). It is not the
default because speech frames that score just above the threshold are not all clean: a
reflection there gets 0.5 deg and pulls the track off (the birth transient of bench_rescue's
speech scene, a 12.8 deg reflection at 46.5 s); the speech rows switch 1 and 2 times
(defaults 0 and 0), and over bench_track_seeds' nine scenes (``python
benchmarks/bench_track_seeds.py``) the live tracks switch 14 times (at most once on 6/9)
against score_noise's 3 (8/9).

Speed: an update with at most one detection and no covariances (what ``vinejax live`` and
``vinejax localize --track`` give it) takes the fast path (``fast_path``): the same
numbers, without the assignment solver, the circle's filter in scalars. On the 1291
updates of ``localize --track`` over bench_rescue_cost's 60 s recording (``python
benchmarks/bench_track_cost.py --baseline a061db8``, load 6 on 2 cores) the CPU per update
is 237 -> 57 us far field, 177 -> 86 us near field (where 568 updates only coast).

:meth:`Tracker.primary` names the track with the highest recent detection rate (each
detection weighs ``exp(-age / primary_s)``): the one to report when one answer is wanted.

None of this is in the paper (it localizes frame by frame); every choice above is a named
option of :class:`Tracker` with the documented default.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

__all__ = ["Track", "TrackPath", "Tracker", "assign", "chi2_quantile", "score_reference"]
__all__ += ["wrap_angle", "ADAPTIVE_FAR"]

#: default process-noise spectral density (white acceleration): near m^2/s^3, far rad^2/s^3.
#: Far: a walker at 1 m/s, 2 m away, whose angular rate may change by ~0.3 rad/s per
#: sqrt(s); in the free-field run of benchmarks/bench_track.py 0.1 beat 0.5 at every SNR
#: (lower error, no switches) without the lag 0.02 risks on a turning source. With the
#: error model of bench_rescue's 60 s white scene (its azimuth bias + residuals) on a
#: walker who walks 3 s and stands 2 s, the filter's error is 1.72x / 1.36x / 1.14x /
#: 1.05x the per-frame error for q = 0.01 / 0.03 / 0.1 / 0.3, on the constant-rate orbit
#: 1.0x for all; 0.3 gave a switch on the speech scene that 0.1 does not.
DEFAULT_PROCESS_NOISE = {"near": 1.0, "far": 0.1}
#: default measurement standard deviation when a detection has no covariance: m / rad.
#: Far: 8 degrees, the white-noise equivalent of a per-frame SRP peak's error in a room:
#: the errors of consecutive frames are correlated (a reflection holds its place for
#: several frames), so a filter that averages them sees sd * sqrt(1 + 2 sum_k rho_k), not
#: the frame's sd. On the in-gate (< 20 deg) per-frame errors of six 60 s moving speech
#: scenes (benchmarks/bench_track_seeds.py: bench_rescue's scene over seeds and start
#: angles, 13 dB, RT60 0.3; five with 1.5 cm microphone error, one exact) that is
#: 4.4-11.3 deg, median 8.1 deg (sd 3.8-6.2 deg, tau 1.3-3.3 frames). The former 5
#: degrees made the velocity swing with such runs, the track lag or overshoot its source,
#: and a second track take it: 2, 0, 1, 6, 2, 4 switches on those scenes; 8 degrees (with
#: the track merging below): 0, 0, 0, 3, 0, 0 (7 deg: 1, 0, 0, 4, 2, 0; 9 deg: 0, 0, 2, 3,
#: 0, 0). On three scenes rendered afterwards (held out; white-noise equivalent 8.7-10.7
#: deg): 3, 4, 2 -> 0, 4, 2 switches, and 0, 0, 0 on the smoothed paths. The white-noise
#: scenes' filter error moves 0.97x -> 1.01x (1.5 cm error) and 0.83x -> 0.75x (exact
#: array) of the per-frame error.
DEFAULT_MEASUREMENT_NOISE = {"near": 0.15, "far": math.radians(8.0)}
#: default position standard deviation at which a track dies: m / rad. Far: 60 degrees
#: (the 99 % interval is then half the circle: the direction is lost); with the former
#: 20 degrees a talker's track died within 1.2 s of silence and was reborn: 5 switches in
#: the 60 s speech scene of benchmarks/bench_rescue.py (30 degrees: 3; 45 or more: 0).
DEFAULT_MAX_SIGMA = {"near": 0.5, "far": math.radians(60.0)}
#: default cap on the prediction's standard deviation inside the association gate: m / rad
#: (None: the gate grows with the covariance until the track dies). Far: 20 degrees, the
#: widest gate the former defaults ever used, so a track coasting through a pause does not
#: take another source's detections 60 degrees away (tests/test_rescue_track.py).
DEFAULT_GATE_SIGMA = {"near": None, "far": math.radians(20.0)}
#: default silence (s) after which a confirmed track dies. Far: 3 s, longer than the
#: longest gap between detected frames (2.2 s) of the 60 s speech scene of bench_rescue.
DEFAULT_DEATH_S = {"near": 2.0, "far": 3.0}
#: default chi-square gate probability. Far: 0.95; on four 60 s moving speech scenes whose
#: detections hold 30-36 % outliers (reflections, the directional noise source), 0.99 gave
#: 4, 2, 2 and 11 track switches, 0.95 gave 2, 2, 2 and 4 (no change on cleaner scenes).
DEFAULT_GATE = {"near": 0.99, "far": 0.95}
#: default standard deviation of a new track's velocity: m/s / rad/s
DEFAULT_INITIAL_SPEED = {"near": 1.0, "far": 1.0}
#: default chi-square probability of the track-to-track test that merges two confirmed
#: tracks that follow one source (see Tracker(merge_gate=)). In the 60 s speech scene of
#: benchmarks/bench_rescue.py a run of three reflections 20 deg behind the talker (36.5 s)
#: starts a second confirmed track; it coasts beside the talker's, its gate widening, takes
#: the detections the talker's track rejects while it overshoots, and the two share the
#: talker until the first drifts away (a switch at 39.4 s). With merging the younger one
#: is absorbed at 37.4 s. Over the six scenes named above (8 deg measurement noise)
#: merging takes the switches from 1, 0, 0, 4, 0, 0 to 0, 0, 0, 3, 0, 0 (merge_gate 0.99:
#: the same; 0.9: one switch more in one scene). Not with 5 deg: there a lagging track was
#: replaced and then merged back (two switches for one), 15 -> 17 in all.
DEFAULT_MERGE_GATE = {"near": 0.95, "far": 0.95}
#: default exponent of Tracker(score_noise=): a detection whose map peak score s is below the
#: reference (the detector's threshold) has the measurement standard deviation scaled by
#: (reference / s) ** this. On four 60 s moving speech scenes of bench_track_seeds (seeds
#: 9001, 9201, 9601, 9701; 13 dB, 1.5 cm microphone error) the detected frames in the
#: lowest fifth of scores (0.04-0.11, the 1 % false-alarm threshold being 0.21: they
#: are detected by the level's rise) are 66-74 % outliers (> 20 deg, median error 55-64
#: deg), those above 0.15-0.17 have a median error of 1-2 deg. Live track switches on
#: eleven such scenes (the nine of bench_track_seeds less 9501, plus 9801, 9901, 9021):
#: 13 without score_noise, 7 / 3 / 1 / 0 with exponent 0.5 / 1 / 1.5 / 2 (scenes <= 1
#: switch: 7 -> 8 / 10 / 11 / 11). 1 is the simplest model (the standard deviation in
#: proportion to the shortfall), not the best of the sweep; the white-noise scenes' frames
#: score above the threshold and are unchanged.
DEFAULT_SCORE_POWER = 1.0
#: the far-field settings of the clean-frame / manoeuvre model (with ``score_noise`` = the
#: detector's threshold): ``Tracker("far", score_noise=thr, **ADAPTIVE_FAR)``. A detection
#: scoring at or above the threshold is a clean frame: sd 0.5 deg (clean_noise; on the
#: white-noise frames of bench_track_floor's scenes the per-frame sd is 0.44 deg, on
#: bench_rescue's speech scene, exact array, frames above the threshold have a median error
#: of 0.48 deg); the association gate keeps the 8-degree white-noise equivalent as its
#: floor (gate_noise: a manoeuvring source and a microphone bias stay inside it); a
#: nearly-constant-velocity model (process_noise 1e-4 rad^2/s^3) that switches to 1
#: rad^2/s^3 (manoeuvre_noise) while the track's innovations are too large for it (their
#: fading normalized square above DEFAULT_MANOEUVRE_NIS). See the module docstring.
ADAPTIVE_FAR = {
    "clean_noise": math.radians(0.5),
    "gate_noise": math.radians(8.0),
    "process_noise": 1e-4,
    "manoeuvre_noise": 1.0,
}
#: default Tracker(manoeuvre_nis=): the fading average of a track's normalized innovation
#: squared (per measurement axis; 1 when the model and its noises are right) above which
#: its prediction uses manoeuvre_noise
DEFAULT_MANOEUVRE_NIS = 2.0
#: the weight of the previous average in that fading average (each correction adds
#: 1 - MANOEUVRE_MEMORY of its own: a memory of about five updates)
MANOEUVRE_MEMORY = 0.8


def score_reference(threshold) -> float | None:
    """``Tracker(score_noise=)`` for a detector's ``threshold``: the threshold itself when
    it is finite and > 0, else None (every detection the default measurement noise)."""
    thr = float(threshold)
    return thr if math.isfinite(thr) and thr > 0 else None


_UNIT_TOL = 1e-3


def wrap_angle(a):
    """Angle(s) wrapped to ``(-pi, pi]`` (radians)."""
    if isinstance(a, float):  # the filter's scalar path, without numpy's overhead
        w = math.fmod(a + math.pi, 2 * math.pi)
        w = (w + 2 * math.pi if w < 0 else w) - math.pi
        return math.pi if w == -math.pi else w
    a = np.asarray(a, dtype=np.float64)
    w = np.mod(a + np.pi, 2 * np.pi) - np.pi
    return np.where(w == -np.pi, np.pi, w) if w.ndim else (np.pi if w == -np.pi else float(w))


def _chi2_cdf(x: float, dof: int) -> float:
    if x <= 0:
        return 0.0
    if dof == 1:
        return math.erf(math.sqrt(x / 2))
    if dof == 2:
        return 1.0 - math.exp(-x / 2)
    if dof == 3:
        return math.erf(math.sqrt(x / 2)) - math.sqrt(2 * x / math.pi) * math.exp(-x / 2)
    if dof in (4, 6):  # even dof: 1 - exp(-x/2) sum_{k < dof/2} (x/2)^k / k!
        h = x / 2
        return 1.0 - math.exp(-h) * sum(h**k / math.factorial(k) for k in range(dof // 2))
    raise ValueError(f"dof must be 1, 2, 3, 4 or 6, got {dof!r}")


def chi2_quantile(prob: float, dof: int) -> float:
    """Quantile of the chi-square distribution with ``dof`` in (1, 2, 3, 4, 6) degrees of freedom.

    Closed-form CDFs inverted by bisection (no SciPy): ``chi2_quantile(0.99, 2) = 9.21``.
    """
    if not 0.0 < prob < 1.0:
        raise ValueError(f"prob must be in (0, 1), got {prob!r}")
    if dof == 2:
        return -2.0 * math.log1p(-prob)
    lo, hi = 0.0, 1.0
    while _chi2_cdf(hi, dof) < prob:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if _chi2_cdf(mid, dof) < prob:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-12 * hi:
            break
    return 0.5 * (lo + hi)


# ----------------------------------------------------------------------------
# assignment
# ----------------------------------------------------------------------------


def _hungarian(a: np.ndarray) -> np.ndarray:
    """Optimal assignment of the rows of a finite (n, m) cost matrix, n <= m.

    Shortest augmenting paths with potentials (Kuhn-Munkres, O(n^2 m)). Returns
    ``col (n,)``: the column given to each row.
    """
    n, m = a.shape
    u = np.zeros(n + 1)
    v = np.zeros(m + 1)
    p = np.zeros(m + 1, dtype=np.int64)  # p[j]: row (1-based) holding column j, 0 = free
    way = np.zeros(m + 1, dtype=np.int64)
    for i in range(1, n + 1):
        p[0] = i
        j0 = 0
        minv = np.full(m + 1, np.inf)
        used = np.zeros(m + 1, dtype=bool)
        while True:
            used[j0] = True
            i0 = p[j0]
            cur = a[i0 - 1] - u[i0] - v[1:]
            free = ~used[1:]
            better = free & (cur < minv[1:])
            minv[1:][better] = cur[better]
            way[1:][better] = j0
            cand = np.where(free, minv[1:], np.inf)
            j1 = int(np.argmin(cand)) + 1
            delta = cand[j1 - 1]
            u[p[used]] += delta
            v[used] -= delta
            minv[~used] -= delta
            j0 = j1
            if p[j0] == 0:
                break
        while j0:
            j1 = way[j0]
            p[j0] = p[j1]
            j0 = j1
    col = np.zeros(n, dtype=np.int64)
    for j in range(1, m + 1):
        if p[j]:
            col[p[j] - 1] = j - 1
    return col


def assign(cost, method: str = "hungarian") -> list[tuple[int, int]]:
    """Assign rows (tracks) to columns (detections) of a cost matrix.

    Args:
        cost: ``(T, K)`` costs; ``inf`` (or NaN) marks a pair outside the gate.
        method: ``"hungarian"``: the assignment with the most pairs, and among those
            the least total cost; ``"nearest"``: greedy, cheapest pair first.

    Returns:
        ``[(row, col), ...]`` sorted by row; every pair has a finite cost.
    """
    c = np.asarray(cost, dtype=np.float64)
    if c.ndim != 2:
        raise ValueError(f"cost must be a (T, K) matrix, got shape {c.shape}")
    if method not in ("hungarian", "nearest"):
        raise ValueError(f"method must be 'hungarian' or 'nearest', got {method!r}")
    ok = np.isfinite(c)
    if not ok.any():
        return []
    if method == "nearest":
        pairs = []
        rows, cols = np.nonzero(ok)
        order = np.argsort(c[rows, cols], kind="stable")
        taken_r, taken_c = set(), set()
        for k in order:
            r, q = int(rows[k]), int(cols[k])
            if r not in taken_r and q not in taken_c:
                pairs.append((r, q))
                taken_r.add(r)
                taken_c.add(q)
        return sorted(pairs)
    if c.shape[0] == 1 or c.shape[1] == 1:  # one track or one detection: the cheapest pair
        flat = int(np.argmin(np.where(ok, c, np.inf)))
        return [divmod(flat, c.shape[1])]
    # a forbidden pair costs more than any set of allowed ones: the optimum first has the
    # most allowed pairs, then the least cost among them (forbidden pairs are dropped)
    fin = c[ok]
    big = (np.abs(fin).sum() + 1.0) * 2.0
    a = np.where(ok, c - fin.min(), big)
    transpose = a.shape[0] > a.shape[1]
    col = _hungarian(a.T if transpose else a)
    pairs = [(j, i) if transpose else (i, j) for i, j in enumerate(col.tolist())]
    return sorted((r, q) for r, q in pairs if ok[r, q])


# ----------------------------------------------------------------------------
# filters
# ----------------------------------------------------------------------------


def _cv_matrices(dt: float, d: int, q: float) -> tuple[np.ndarray, np.ndarray]:
    """Constant-velocity transition F and white-acceleration noise Q for d axes."""
    eye = np.eye(d)
    f = np.eye(2 * d)
    f[:d, d:] = dt * eye
    qq = np.empty((2 * d, 2 * d))
    qq[:d, :d] = (q * dt**3 / 3) * eye
    qq[:d, d:] = qq[d:, :d] = (q * dt**2 / 2) * eye
    qq[d:, d:] = (q * dt) * eye
    return f, qq


def _inv_logdet(s: np.ndarray) -> tuple[np.ndarray, float]:
    """Inverse and log-determinant of a small SPD matrix (closed form up to 2 x 2)."""
    n = s.shape[0]
    if n == 1:
        return np.array([[1.0 / s[0, 0]]]), math.log(s[0, 0])
    if n == 2:
        a, b, c, d = s[0, 0], s[0, 1], s[1, 0], s[1, 1]
        det = a * d - b * c
        return np.array([[d, -b], [-c, a]]) / det, math.log(det)
    return np.linalg.inv(s), math.log(np.linalg.det(s))


def _tangent_basis(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.eye(3)[int(np.argmin(np.abs(u)))]
    e1 = a - np.dot(a, u) * u
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(u, e1)


def _move_on_sphere(u, e1, e2, step):
    """Move u along the tangent vector ``step`` (rad); parallel-transport (e1, e2)."""
    th = float(np.linalg.norm(step))
    if th < 1e-15:
        return u, e1, e2
    d = step / th
    c, s = math.cos(th), math.sin(th)
    u2 = c * u + s * d
    shift = -s * u + (c - 1.0) * d
    e1 = e1 + np.dot(e1, d) * shift
    e2 = e2 + np.dot(e2, d) * shift
    u2 /= np.linalg.norm(u2)
    e1 -= np.dot(e1, u2) * u2  # Gram-Schmidt against rounding drift
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u2, e1)
    return u2, e1, e2


def _sphere_log(base: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The tangent vector at unit vector ``base`` pointing to unit vector ``target``, of
    length their angle (rad): the logarithmic map of the sphere (zero when they coincide
    or are opposite)."""
    c = float(np.clip(np.dot(target, base), -1.0, 1.0))
    r = target - c * base
    nr = float(np.linalg.norm(r))
    return np.zeros(3) if nr < 1e-15 else math.acos(c) * r / nr


class _Step(NamedTuple):
    """One update of a track, kept with ``keep_history`` (the smoother's input)."""

    t: float
    position: np.ndarray
    x: np.ndarray  # filtered state (after this update's correction, if any)
    p: np.ndarray
    frame: tuple | None  # sphere: (u, e1, e2) of the filtered state; else None
    x_pred: np.ndarray  # state predicted to t from the previous step (before correction)
    p_pred: np.ndarray
    frame_pred: tuple | None


class TrackPath(NamedTuple):
    """A track's states over time (:meth:`Tracker.smoothed`).

    Attributes:
        times: (L,) update times (s), from the track's first detection.
        positions: (L, D) positions (m, or unit directions in far field).
        velocities: (L, D) velocities (m/s, or rad/s tangent to the circle / sphere).
        position_covariances: (L, D, D) covariances of ``positions`` (m^2; far field
            rad^2 in the tangent plane, embedded in D dimensions), as
            :attr:`Track.position_covariance`.
    """

    times: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray
    position_covariances: np.ndarray


class _State:
    """One track's filter (mutable; the public view is :class:`Track`)."""

    __slots__ = (
        "x", "p", "t", "u", "e1", "e2", "born", "last_seen", "hits", "id", "score", "hist",
        "rate", "rate_t", "pred", "nis",
    )  # fmt: skip

    def __init__(self, x, p, t, score, u=None, e1=None, e2=None):
        self.x, self.p, self.t = x, p, t
        self.u, self.e1, self.e2 = u, e1, e2
        self.born = self.last_seen = t
        self.hits = 1
        self.id = -1  # given at confirmation
        self.score = score
        self.hist: list | None = None  # [_Step, ...] with keep_history
        self.pred = None  # (x, p, frame) predicted to the last update time (keep_history)
        self.rate, self.rate_t = 1.0, t  # detections, decayed with time constant primary_s
        self.nis = 1.0  # fading average of the normalized innovation squared (manoeuvre_noise)


class Track(NamedTuple):
    """A track at the time of the last :meth:`Tracker.update`.

    Attributes:
        id: track number (1, 2, ... in order of confirmation; -1 while tentative).
        position: (D,) position in m (near field) or unit direction (far field), predicted
            to the update time.
        velocity: (D,) m/s (near field) or ``du/dt`` in rad/s, tangent to the circle or
            sphere (far field).
        covariance: the filter's state covariance in its own coordinates: near ``(2D, 2D)``
            over ``[p, v]``; circle ``(2, 2)`` over ``[azimuth, rate]``; sphere ``(4, 4)``
            over ``[a1, a2, w1, w2]`` in the tangent basis ``basis``.
        age: seconds since the track's first detection.
        hits: detections assigned to it.
        last_seen: time (s) of its last detection.
        active: confirmed (``birth_n`` hits) and alive.
        score: score of its last detection (NaN when none was given).
        position_covariance: (D, D) covariance of ``position`` in Cartesian coordinates
            (m^2; far field: rad^2 in the tangent plane, embedded in D dimensions).
        basis: sphere only: (2, 3) tangent basis ``(e1, e2)`` at ``position``; else None.
    """

    id: int
    position: np.ndarray
    velocity: np.ndarray
    covariance: np.ndarray
    age: float
    hits: int
    last_seen: float
    active: bool
    score: float
    position_covariance: np.ndarray
    basis: np.ndarray | None = None


def _positive(name: str, value, unit: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number > 0 ({unit}), got {value!r}") from None
    if not math.isfinite(v) or v <= 0:
        raise ValueError(f"{name} must be a finite number > 0 ({unit}), got {value!r}")
    return v


class Tracker:
    """Multi-target constant-velocity Kalman tracker (see the module docstring).

    Args:
        field: ``"near"`` (detections are positions, m) or ``"far"`` (unit directions:
            ``D = 2`` on the circle, ``D = 3`` on the sphere).
        dim: D (2 or 3); default: taken from the first non-empty detections.
        gate: chi-square gate probability in (0, 1): a detection is a candidate for a
            track when its Mahalanobis distance is inside this quantile (default 0.99
            near, 0.95 far: see :data:`DEFAULT_GATE`).
        birth_n: hits after which a tentative track is confirmed (default 3).
        death_s: a confirmed track silent for longer than this dies (s; default 2 near,
            3 far: longer than a talker's pauses, see :data:`DEFAULT_DEATH_S`).
        max_sigma: a track whose position standard deviation (the square root of the
            largest eigenvalue of its position covariance) grows past this dies, whatever
            ``death_s`` says (m near, rad far; default 0.5 m, 60 degrees).
        gate_sigma: cap on the prediction's position standard deviation inside the
            association gate and cost (m near, rad far; default none near, 20 degrees
            far; ``math.inf``: no cap): a coasting track's gate grows with its covariance
            up to this and no further, so it can take its source back after a pause
            without catching detections far away (another source, clutter). The Kalman
            update itself always uses the full covariance.
        tentative_s: a tentative track silent for longer than this is dropped
            (s, default 0.5).
        process_noise: white-acceleration spectral density q (near m^2/s^3, far
            rad^2/s^3; default 1.0 near, 0.1 far).
        measurement_noise: standard deviation of a detection without a covariance
            (m near, rad far; default 0.15 m, 8 degrees: see
            :data:`DEFAULT_MEASUREMENT_NOISE`).
        initial_speed: standard deviation of a new track's velocity (m/s or rad/s,
            default 1.0).
        assignment: ``"hungarian"`` (optimal, default) or ``"nearest"`` (greedy).
        max_distance: optional hard gate: a detection farther than this from a track's
            predicted position (m, or great-circle rad) never feeds it (default: none).
        primary_s: time constant (s) of the detection rate that picks :meth:`primary`
            (default 1).
        merge_gate: chi-square probability of the track-to-track test under which two
            confirmed tracks are one source followed twice and are merged (the one with
            more hits keeps its id and takes the fused state; see the module docstring):
            default
            0.95 (:data:`DEFAULT_MERGE_GATE`); ``False``: never merge.
        keep_history: record every track's position at every update (from its first
            detection), for :meth:`history` (e.g. to aim a beamformer along a track),
            :meth:`smoothed` and :meth:`lagged`; off by default so that a long live stream
            does not grow memory.
        score_noise: optional reference score (the detector's threshold, e.g.
            ``Detector.threshold``): a detection without a covariance whose score ``s``
            (``update(..., scores=)``) is below it gets the measurement standard deviation
            ``measurement_noise * (score_noise / s) ** score_power``; at or above it,
            ``measurement_noise`` (default None: every detection ``measurement_noise``).
            The map says how sure a frame is: on moving speech scenes the frames detected
            with a peak score below the threshold (by the level rise) hold most outliers
            (see :data:`DEFAULT_SCORE_POWER`).
        score_power: the exponent of ``score_noise`` (default 1: the standard deviation
            in proportion to how far the score falls short).
        history_s: with ``keep_history``, keep only each track's updates of the last
            ``history_s`` seconds (s; default None: all): enough for a live
            :meth:`lagged` reading of a lag up to ``history_s`` at a bounded memory;
            :meth:`history` and :meth:`smoothed` then cover those seconds only.
        clean_noise: with ``score_noise``: the measurement standard deviation of a
            detection whose score is at or above ``score_noise`` (a clean frame; m near,
            rad far; default None: ``measurement_noise``). Below it the detection keeps
            ``measurement_noise * (score_noise / s) ** score_power``. The default's 8
            degrees is the white-noise equivalent of a speech frame's correlated errors;
            a white-noise frame above the threshold errs by 0.44 deg (sd), 18x less, so its
            filter weighs it as if it were a speech frame (see :data:`ADAPTIVE_FAR`).
        gate_noise: a floor on the measurement standard deviation inside the association
            gate and cost (m near, rad far; default None: the detection's own): with a
            small ``clean_noise`` the gate would shrink to a degree and a source that turns
            or stops, or a microphone bias, would leave it. The Kalman update always uses
            the detection's own noise.
        manoeuvre_noise: optional second process noise (q, as ``process_noise``): a track
            whose fading average of its corrections' normalized innovation squared (per
            measurement axis, memory :data:`MANOEUVRE_MEMORY`) is above ``manoeuvre_nis``
            is predicted with it instead of ``process_noise`` (a manoeuvre: the model's
            innovations are larger than its noises allow). Default None: one process noise.
            With a small ``process_noise`` this is the two-level noise adjustment of a
            nearly-constant-velocity filter (Bar-Shalom, Li and Kirubarajan, Estimation with
            Applications to Tracking and Navigation, 11.2): it averages over seconds while
            the source moves steadily and follows it when it turns or stops. The smoother
            uses the prediction covariances the filter used.
        manoeuvre_nis: the threshold of ``manoeuvre_noise`` (default 2:
            :data:`DEFAULT_MANOEUVRE_NIS`; 1 is the average of a right model).
        fast_path: an update with at most one detection and no covariances given (what
            a frame stream feeds: ``vinejax live``, ``vinejax localize --track``) skips
            the cost matrix and the assignment solver (the detection goes to the cheapest
            gated track, confirmed ones first: what :func:`assign` picks for one column),
            and on the circle runs the filter in scalar arithmetic (closed-form 1 x 1
            innovation inverse, the constant-velocity prediction written out). The same
            tracks, histories and smoothed paths to rounding (tests/test_rescue_track.py:
            ~1e-16 over multi- and one-track sequences, near and far); ``False``: every
            update takes the general path (for such checks). Default True.
    """

    def __init__(
        self,
        field: str = "near",
        *,
        dim: int | None = None,
        gate: float | None = None,
        birth_n: int = 3,
        death_s: float | None = None,
        max_sigma: float | None = None,
        tentative_s: float = 0.5,
        process_noise: float | None = None,
        measurement_noise: float | None = None,
        initial_speed: float | None = None,
        assignment: str = "hungarian",
        max_distance: float | None = None,
        keep_history: bool = False,
        primary_s: float = 1.0,
        gate_sigma: float | None = None,
        merge_gate: float | None = None,
        history_s: float | None = None,
        score_noise: float | None = None,
        score_power: float | None = None,
        fast_path: bool = True,
        clean_noise: float | None = None,
        gate_noise: float | None = None,
        manoeuvre_noise: float | None = None,
        manoeuvre_nis: float | None = None,
    ) -> None:
        if field not in ("near", "far"):
            raise ValueError(f"field must be 'near' or 'far', got {field!r}")
        if dim is not None and dim not in (2, 3):
            raise ValueError(f"dim must be 2, 3 or None (from the detections), got {dim!r}")
        try:
            g = float(DEFAULT_GATE.get(field, 0.99) if gate is None else gate)
        except (TypeError, ValueError):
            g = float("nan")
        if not 0.0 < g < 1.0:
            raise ValueError(
                f"gate must be a chi-square probability in (0, 1), e.g. 0.99, got {gate!r}"
            )
        if int(birth_n) != birth_n or birth_n < 1:
            raise ValueError(f"birth_n must be an integer >= 1 (hits to confirm), got {birth_n!r}")
        if assignment not in ("hungarian", "nearest"):
            raise ValueError(f"assignment must be 'hungarian' or 'nearest', got {assignment!r}")
        unit = "m" if field == "near" else "rad"
        self.field = field
        self.dim = dim
        self.gate = g
        self.birth_n = int(birth_n)
        self.death_s = _positive(
            "death_s", DEFAULT_DEATH_S[field] if death_s is None else death_s, "s"
        )
        self.max_sigma = _positive(
            "max_sigma", DEFAULT_MAX_SIGMA[field] if max_sigma is None else max_sigma, unit
        )
        self.primary_s = _positive("primary_s", primary_s, "s")
        self.tentative_s = _positive("tentative_s", tentative_s, "s")
        self.process_noise = _positive(
            "process_noise",
            DEFAULT_PROCESS_NOISE[field] if process_noise is None else process_noise,
            f"{unit}^2/s^3",
        )
        self.measurement_noise = _positive(
            "measurement_noise",
            DEFAULT_MEASUREMENT_NOISE[field] if measurement_noise is None else measurement_noise,
            unit,
        )
        self.initial_speed = _positive(
            "initial_speed",
            DEFAULT_INITIAL_SPEED[field] if initial_speed is None else initial_speed,
            f"{unit}/s",
        )
        self.assignment = assignment
        self.max_distance = (
            None if max_distance is None else _positive("max_distance", max_distance, unit)
        )
        if gate_sigma is None:
            gate_sigma = DEFAULT_GATE_SIGMA[field]
        if gate_sigma is not None and gate_sigma == math.inf:
            gate_sigma = None
        self.gate_sigma = None if gate_sigma is None else _positive("gate_sigma", gate_sigma, unit)
        mg = DEFAULT_MERGE_GATE[field] if merge_gate is None else merge_gate
        if mg is not False:
            try:
                mg = float(mg) if not isinstance(mg, bool) else float("nan")
            except (TypeError, ValueError):
                mg = float("nan")
            if not 0.0 < mg < 1.0:
                raise ValueError(
                    "merge_gate must be a chi-square probability in (0, 1), e.g. 0.95, or "
                    f"False (never merge), got {merge_gate!r}"
                )
        self.merge_gate = None if mg is False else mg
        self._merge_d2: float | None = None
        self._states: list[_State] = []
        self._next_id = 1
        self.t: float | None = None
        #: (K,) ids of the tracks the last update's detections went to (-1: none/tentative)
        self.last_ids = np.zeros(0, dtype=np.int64)
        self._gate_d2: float | None = None
        self._fq: dict = {}  # (dt, axes) -> (F, Q): a stream has one dt
        self.keep_history = bool(keep_history)
        self.history_s = None if history_s is None else _positive("history_s", history_s, "s")
        if self.history_s is not None and not self.keep_history:
            raise ValueError("history_s needs keep_history=True (it bounds the kept history)")
        self._dead_history: dict[int, list] = {}
        self.score_noise = (
            None if score_noise is None else _positive("score_noise", score_noise, "score")
        )
        self.score_power = _positive(
            "score_power", DEFAULT_SCORE_POWER if score_power is None else score_power, "1"
        )
        self.clean_noise = (
            None if clean_noise is None else _positive("clean_noise", clean_noise, unit)
        )
        if self.clean_noise is not None and self.score_noise is None:
            raise ValueError(
                "clean_noise needs score_noise (the score at or above which a detection is clean)"
            )
        self.gate_noise = None if gate_noise is None else _positive("gate_noise", gate_noise, unit)
        self.manoeuvre_noise = (
            None
            if manoeuvre_noise is None
            else _positive("manoeuvre_noise", manoeuvre_noise, f"{unit}^2/s^3")
        )
        self.manoeuvre_nis = _positive(
            "manoeuvre_nis",
            DEFAULT_MANOEUVRE_NIS if manoeuvre_nis is None else manoeuvre_nis,
            "normalized innovation squared per measurement axis",
        )
        if not isinstance(fast_path, (bool, np.bool_)):
            raise ValueError(f"fast_path must be True or False, got {fast_path!r}")
        #: whether one-detection updates take the fast path (see the class docstring)
        self.fast_path = bool(fast_path)

    # -- geometry of the state space ------------------------------------------------
    @property
    def space(self) -> str | None:
        """``"cartesian"``, ``"circle"`` or ``"sphere"`` (None until ``dim`` is known)."""
        if self.dim is None:
            return None
        if self.field == "near":
            return "cartesian"
        return "circle" if self.dim == 2 else "sphere"

    def _mdim(self) -> int:
        return {"cartesian": self.dim, "circle": 1, "sphere": 2}[self.space]

    # -- input checks -----------------------------------------------------------------
    def _check(self, detections, covariances, scores):
        if self.fast_path and covariances is None:
            one = self._check_one(detections, scores)
            if one is not None:
                return one
        if detections is None:
            z = np.zeros((0, self.dim or 2))
        else:
            z = np.asarray(detections, dtype=np.float64)
            if z.ndim == 1 and z.size in (2, 3):
                z = z[None]
            if z.ndim != 2 or z.shape[1] not in (2, 3):
                raise ValueError(
                    f"detections must be (K, D) with D 2 or 3, got shape {np.shape(detections)}"
                )
        k = z.shape[0]
        if k and self.dim is not None and z.shape[1] != self.dim:
            raise ValueError(f"detections must be (K, {self.dim}) like before, got {z.shape}")
        if not np.all(np.isfinite(z)):
            raise ValueError("detections must be finite (drop invalid frames before tracking)")
        if k and self.field == "far":
            n = np.linalg.norm(z, axis=1)
            if np.any(np.abs(n - 1.0) > _UNIT_TOL):
                raise ValueError(
                    "far-field tracking needs unit direction vectors (K, D); got norms "
                    f"{np.round(n, 3).tolist()}: pass directions (e.g. a far-field grid's "
                    "estimates) or use field='near' for positions"
                )
            z = z / n[:, None]
        cov = None
        if covariances is not None:
            cov = np.asarray(covariances, dtype=np.float64)
            if cov.shape == (k,):  # one variance per detection: isotropic
                if not np.all(np.isfinite(cov)) or np.any(cov <= 0):
                    raise ValueError("covariances given as (K,) variances must be finite, > 0")
                cov = cov[:, None, None] * np.eye(z.shape[1])
            if cov.shape != (k, z.shape[1], z.shape[1]):
                raise ValueError(
                    f"covariances must be (K, D, D) = ({k}, {z.shape[1]}, {z.shape[1]}) or "
                    f"(K,) variances, got shape {cov.shape}"
                )
            if not np.all(np.isfinite(cov)):
                raise ValueError("covariances must be finite")
            if k and np.any(np.linalg.eigvalsh(0.5 * (cov + np.swapaxes(cov, 1, 2))) < -1e-12):
                raise ValueError("covariances must be positive semi-definite")
        sc = np.full(k, np.nan)
        if scores is not None:
            sc = np.asarray(scores, dtype=np.float64).reshape(-1)
            if sc.shape != (k,):
                raise ValueError(f"scores must be (K,) = ({k},), got shape {np.shape(scores)}")
        if k and self.dim is None:  # only once the input passed every check
            self.dim = int(z.shape[1])
        return z, cov, sc

    def _check_one(self, detections, scores):
        """:meth:`_check` of a frame stream's input in scalar arithmetic (the same
        arrays): no detection and no scores, or one float ``(1, D)`` row of the known
        ``D`` with at most one score. None for anything else (the general checks then run,
        with their errors)."""
        if detections is None:
            if scores is not None:
                return None
            return np.zeros((0, self.dim or 2)), None, np.full(0, np.nan)
        if not (
            isinstance(detections, np.ndarray)
            and detections.dtype.kind == "f"
            and detections.shape == (1, self.dim)
        ):
            return None
        row = detections[0].tolist()
        if not all(math.isfinite(v) for v in row):
            return None
        if self.field == "far":  # np.linalg.norm's sum, in its order
            n2 = row[0] * row[0] + row[1] * row[1]
            n = math.sqrt(n2 + row[2] * row[2] if len(row) == 3 else n2)
            if abs(n - 1.0) > _UNIT_TOL:
                return None
            row = [v / n for v in row]
        if scores is None:
            sc = np.full(1, np.nan)
        else:
            sc = np.asarray(scores, dtype=np.float64).reshape(-1)
            if sc.shape != (1,):
                return None
        return np.array([row], dtype=np.float64), None, sc

    def _score_var(self, score: float) -> float:
        """The measurement variance of one detection with ``score_noise`` (what
        :meth:`_score_covariances` puts on the diagonal), in scalar arithmetic."""
        if not math.isfinite(score):
            return self.measurement_noise * self.measurement_noise
        if score <= 0:
            self._score_covariances(np.array([score]), 2)  # raises its error
        ratio = self.score_noise / score
        if self.clean_noise is not None and ratio <= 1.0:
            return self.clean_noise * self.clean_noise
        sd = self.measurement_noise * max(ratio, 1.0) ** self.score_power
        return sd * sd

    def _score_covariances(self, sc: np.ndarray, d: int) -> np.ndarray:
        """(K, D, D) isotropic detection covariances from the scores (``score_noise``)."""
        if np.any(sc[np.isfinite(sc)] <= 0):
            raise ValueError(
                "scores must be > 0 with score_noise (a detection's map peak score), got "
                f"{np.round(sc, 4).tolist()}"
            )
        ratio = np.where(np.isfinite(sc), self.score_noise / np.where(sc > 0, sc, 1.0), 1.0)
        sd = self.measurement_noise * np.maximum(ratio, 1.0) ** self.score_power
        if self.clean_noise is not None:  # at or above the reference: a clean frame
            sd = np.where(np.isfinite(sc) & (ratio <= 1.0), self.clean_noise, sd)
        return (sd * sd)[:, None, None] * np.eye(d)

    # -- per-space filter pieces ---------------------------------------------------------
    def _meas_cov(self, st: _State | None, z: np.ndarray, cov: np.ndarray | None) -> np.ndarray:
        """Detection covariance in the filter's measurement coordinates."""
        space = self.space
        if cov is None:
            return self.measurement_noise**2 * np.eye(self._mdim())
        if space == "cartesian":
            return cov
        if space == "circle":
            t = np.array([-z[1], z[0]])
            return np.array([[max(t @ cov @ t, 1e-12)]])
        e = np.stack([st.e1, st.e2], axis=1) if st is not None else np.stack(_tangent_basis(z), 1)
        return e.T @ cov @ e + 1e-12 * np.eye(2)

    def _new_state(self, t: float, z: np.ndarray, cov, score: float) -> _State:
        space, s2 = self.space, self.initial_speed**2
        if space == "cartesian":
            d = self.dim
            p = np.zeros((2 * d, 2 * d))
            p[:d, :d] = self._meas_cov(None, z, cov)
            p[d:, d:] = s2 * np.eye(d)
            return _State(np.concatenate([z, np.zeros(d)]), p, t, score)
        if space == "circle":
            p = np.diag([self._meas_cov(None, z, cov)[0, 0], s2])
            return _State(np.array([math.atan2(z[1], z[0]), 0.0]), p, t, score)
        e1, e2 = _tangent_basis(z)
        st = _State(np.zeros(4), np.zeros((4, 4)), t, score, u=z.copy(), e1=e1, e2=e2)
        st.p[:2, :2] = self._meas_cov(st, z, cov)
        st.p[2:, 2:] = s2 * np.eye(2)
        return st

    def _predict(self, st: _State, t: float) -> None:
        dt = t - st.t
        if dt <= 0:
            return
        q_eff = self.process_noise  # manoeuvre_noise while the track's innovations say so
        if self.manoeuvre_noise is not None and st.nis > self.manoeuvre_nis:
            q_eff = self.manoeuvre_noise
        key = (dt, self._mdim(), q_eff)
        fq = self._fq.get(key)
        if fq is None:
            if len(self._fq) > 64:
                self._fq.clear()
            fq = self._fq[key] = _cv_matrices(dt, key[1], q_eff)
        f, q = fq
        if self.fast_path and key[1] == 1 and self.field == "far":  # the circle, written out
            (p00, p01), (p10, p11) = st.p.tolist()
            qa, qb, qc = q[0, 0], q[0, 1], q[1, 1]
            m00, m01 = p00 + dt * p10, p01 + dt * p11  # F P, then (F P) F^T + Q
            st.p = np.array([[m00 + m01 * dt + qa, m01 + qb], [p10 + p11 * dt + qb, p11 + qc]])
            x0, x1 = st.x.tolist()
            st.x = np.array([wrap_angle(x0 + dt * x1), x1])
            st.t = t
            return
        st.p = f @ st.p @ f.T + q
        if self.space == "cartesian":
            st.x = f @ st.x
        elif self.space == "circle":
            st.x = np.array([wrap_angle(st.x[0] + dt * st.x[1]), st.x[1]])
        else:
            w = st.x[2] * st.e1 + st.x[3] * st.e2
            st.u, st.e1, st.e2 = _move_on_sphere(st.u, st.e1, st.e2, dt * w)
        st.t = t

    def _innovation(self, st: _State, z: np.ndarray) -> np.ndarray:
        if self.space == "cartesian":
            return z - st.x[: self.dim]
        if self.space == "circle":
            return np.array([wrap_angle(math.atan2(z[1], z[0]) - st.x[0])])
        y = _sphere_log(st.u, z)
        return np.array([np.dot(y, st.e1), np.dot(y, st.e2)])

    def _sigma2(self, st: _State) -> float:
        """Largest variance of the track's position (m^2 or rad^2)."""
        md = self._mdim()
        if md == 1:
            return float(st.p[0, 0])
        pc = st.p[:md, :md]
        if md == 2:
            a, b, d = pc[0, 0], pc[0, 1], pc[1, 1]
            return float(0.5 * (a + d) + math.sqrt(0.25 * (a - d) ** 2 + b * b))
        return float(np.linalg.eigvalsh(pc)[-1])

    def _correct(self, st: _State, dx: np.ndarray, p_new: np.ndarray) -> None:
        st.p = 0.5 * (p_new + p_new.T)
        if self.space == "cartesian":
            st.x = st.x + dx
        elif self.space == "circle":
            x = st.x + dx
            st.x = np.array([wrap_angle(x[0]), x[1]])
        else:
            st.u, st.e1, st.e2 = _move_on_sphere(st.u, st.e1, st.e2, dx[0] * st.e1 + dx[1] * st.e2)
            st.x = np.array([0.0, 0.0, st.x[2] + dx[2], st.x[3] + dx[3]])

    def _merge(self, ids: np.ndarray) -> None:
        """Merge confirmed tracks that the track-to-track test cannot tell apart.

        For two confirmed tracks ``i, j`` with states ``x_i, x_j`` (the full state: position
        and velocity, in ``j``'s coordinates) and covariances ``P_i, P_j``, the difference
        ``d = x_i - x_j`` is tested with ``d^T (P_i + P_j)^-1 d <= chi2_quantile(merge_gate,
        n)`` (``n`` = state dimension; the cross-covariance of the two estimates is
        neglected, as in the usual track-to-track association test; each ``P`` scaled down
        so that its position standard deviation is at most ``gate_sigma``, as the
        association gate is, so that a track that coasts through a pause is not merged into
        another source because it grew uncertain). A pair that passes is
        one source followed twice: the track with more hits (ties: the older) keeps its id
        and takes the fused state ``x_j + P_j (P_i + P_j)^-1 d``, covariance ``P_j - P_j
        (P_i + P_j)^-1 P_j``; the other ends (its history stays). Most similar pairs first.
        """
        if self._merge_d2 is None:
            self._merge_d2 = chi2_quantile(self.merge_gate, 2 * self._mdim())
        cap2 = math.inf if self.gate_sigma is None else self.gate_sigma**2
        while True:
            conf = [s for s in self._states if s.id > 0]
            if len(conf) < 2:
                return
            pos = [self._position(s) for s in conf]
            var = [min(self._sigma2(s), cap2) for s in conf]
            best = None
            for a in range(len(conf)):
                for b in range(a + 1, len(conf)):
                    # exact shortcut: d^T S^-1 d >= |d_pos|^2 / (var_a + var_b), the
                    # position part's distance over the largest variances (capped)
                    if self.field == "far":
                        gap = math.acos(min(1.0, max(-1.0, float(pos[a] @ pos[b]))))
                    else:
                        gap = float(np.linalg.norm(pos[a] - pos[b]))
                    if gap * gap > self._merge_d2 * (var[a] + var[b]):
                        continue
                    keep, drop = conf[a], conf[b]
                    if (drop.hits, -drop.born) > (keep.hits, -keep.born):
                        keep, drop = drop, keep
                    d, p_drop = self._relative(drop, keep)
                    s_sum = self._capped(keep, keep.p) + self._capped(drop, p_drop)
                    d2 = float(d @ np.linalg.solve(s_sum, d))
                    if d2 <= self._merge_d2 and (best is None or d2 < best[0]):
                        best = (d2, keep, drop, d, s_sum)
            if best is None:
                return
            _, keep, drop, d, _ = best
            s_sum = keep.p + self._relative(drop, keep)[1]  # the fusion: full covariances
            gain = np.linalg.solve(s_sum, keep.p).T  # P_keep (P_keep + P_drop)^-1
            self._correct(keep, gain @ d, keep.p - gain @ keep.p)
            keep.hits += drop.hits
            if drop.last_seen > keep.last_seen:
                keep.last_seen, keep.score = drop.last_seen, drop.score
            keep.rate += drop.rate * math.exp((drop.rate_t - keep.rate_t) / self.primary_s)
            ids[ids == drop.id] = keep.id
            if drop.hist is not None:
                self._dead_history[drop.id] = drop.hist
            self._states.remove(drop)

    def _capped(self, st: _State, p: np.ndarray) -> np.ndarray:
        """``p`` scaled so that the position standard deviation is at most ``gate_sigma``."""
        if self.gate_sigma is None:
            return p
        big = self._sigma2(st)
        cap2 = self.gate_sigma**2
        return p * (cap2 / big) if big > cap2 else p

    def _relative(self, st: _State, ref: _State) -> tuple[np.ndarray, np.ndarray]:
        """State difference ``st - ref`` and ``st``'s covariance, in ``ref``'s coordinates."""
        if self.space != "sphere":
            return self._state_diff(st.x, None, ref.x, None), st.p
        d = self._state_diff(st.x, self._frame(st), ref.x, self._frame(ref))
        # st's tangent basis carried to ref's direction, then rotated onto ref's basis
        step = _sphere_log(st.u, ref.u)
        _, t1, t2 = _move_on_sphere(st.u, st.e1, st.e2, step)
        rot = np.array([[ref.e1 @ t1, ref.e1 @ t2], [ref.e2 @ t1, ref.e2 @ t2]])
        big = np.zeros((4, 4))
        big[:2, :2] = big[2:, 2:] = rot
        return d, big @ st.p @ big.T

    def _view(self, st: _State, t: float) -> Track:
        space = self.space
        if space == "circle" and self.fast_path:  # the numbers below, in scalar arithmetic
            a, w = st.x.tolist()
            sn, cs = math.sin(a), math.cos(a)
            p00 = st.p[0, 0]
            cross = p00 * -(sn * cs)  # tan = (-sin a, cos a): tan tan^T, times P[0, 0]
            return Track(
                st.id,
                np.array([cs, sn]),
                np.array([w * -sn, w * cs]),
                st.p.copy(),
                t - st.born,
                st.hits,
                st.last_seen,
                st.id > 0,
                st.score,
                np.array([[p00 * (sn * sn), cross], [cross, p00 * (cs * cs)]]),
                None,
            )
        if space == "cartesian":
            d = self.dim
            pos, vel, pcov, basis = st.x[:d].copy(), st.x[d:].copy(), st.p[:d, :d].copy(), None
        elif space == "circle":
            a, w = st.x
            tan = np.array([-math.sin(a), math.cos(a)])
            pos, vel = np.array([math.cos(a), math.sin(a)]), w * tan
            pcov, basis = st.p[0, 0] * (tan[:, None] * tan[None, :]), None
        else:
            e = np.stack([st.e1, st.e2])
            pos, vel = st.u.copy(), st.x[2] * st.e1 + st.x[3] * st.e2
            pcov, basis = e.T @ st.p[:2, :2] @ e, e
        return Track(
            id=st.id,
            position=pos,
            velocity=vel,
            covariance=st.p.copy(),
            age=t - st.born,
            hits=st.hits,
            last_seen=st.last_seen,
            active=st.id > 0,
            score=st.score,
            position_covariance=pcov,
            basis=basis,
        )

    # -- public ---------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget every track (ids keep counting; kept histories stay)."""
        for st in self._states:
            if st.id > 0 and st.hist is not None:
                self._dead_history[st.id] = st.hist
        self._states = []
        self.t = None
        self.last_ids = np.zeros(0, dtype=np.int64)

    def tracks(self, include_tentative: bool = False) -> list[Track]:
        """The tracks after the last update (confirmed ones, plus tentative if asked)."""
        t = self.t if self.t is not None else 0.0
        return [self._view(s, t) for s in self._states if include_tentative or s.id > 0]

    def update(
        self,
        t: float,
        detections=None,
        covariances=None,
        scores=None,
    ) -> list[Track]:
        """Advance every track to time ``t`` and feed it this time's detections.

        Args:
            t: time in s, not earlier than the previous update's.
            detections: ``(K, D)`` positions (m, near field) or unit directions (far
                field); ``None`` or ``K = 0`` when nothing was detected (tracks coast and
                may die). Invalid frames must not be passed as detections.
            covariances: ``(K, D, D)`` per-detection covariances (m^2; for directions rad^2,
                of which the part in the tangent plane is used), or ``(K,)`` isotropic
                variances (m^2 or rad^2: e.g. ``(half_width / 1.645)**2`` for a 90 %
                azimuth interval), or None for ``measurement_noise``.
            scores: ``(K,)`` detection scores, kept on the tracks (``Track.score``).

        Returns:
            The confirmed tracks, sorted by id. ``last_ids`` gives, per detection, the id
            of the confirmed track it went to (-1: none or a tentative track).
        """
        try:
            t = float(t)
        except (TypeError, ValueError):
            raise ValueError(f"t must be a time in seconds, got {t!r}") from None
        if not math.isfinite(t):
            raise ValueError(f"t must be finite (s), got {t!r}")
        if t < 0:
            raise ValueError(f"t must be >= 0 s (time since the stream's start), got {t!r}")
        if self.t is not None and t < self.t:
            raise ValueError(f"t must not go back in time: {t} s after {self.t} s")
        z, cov, sc = self._check(detections, covariances, scores)
        # one detection, no covariances given: the fast path (see fast_path)
        one = (
            self.fast_path
            and covariances is None
            and z.shape[0] == 1
            and self.space in ("circle", "cartesian")
        )
        var = None  # with score_noise on the fast path: the detection's variance
        if self.score_noise is not None and cov is None and z.shape[0]:
            if one:
                var = self._score_var(float(sc[0]))
            else:
                cov = self._score_covariances(sc, z.shape[1])
        self.t = t
        for st in self._states:
            self._predict(st, t)
        alive = []
        for s in self._states:
            silent_ok = t - s.last_seen <= (self.death_s if s.id > 0 else self.tentative_s)
            if silent_ok and self._sigma2(s) <= self.max_sigma**2:
                alive.append(s)
            elif s.id > 0 and s.hist is not None:
                self._dead_history[s.id] = s.hist
        self._states = alive
        if self.keep_history:  # the predicted moments, for the smoother
            for s in alive:
                s.pred = (s.x.copy(), s.p.copy(), self._frame(s))
        k = z.shape[0]
        ids = np.full(k, -1, dtype=np.int64)
        if k:
            if self._gate_d2 is None:
                self._gate_d2 = chi2_quantile(self.gate, self._mdim())
                self._r_default = self.measurement_noise**2 * np.eye(self._mdim())
            if one:
                self._assign_one(t, z[0], var, float(sc[0]), ids)
            else:
                self._assign_all(t, z, cov, sc, ids)
        if self.merge_gate is not None and k:
            self._merge(ids)
        self.last_ids = ids
        if self.keep_history:
            for st in self._states:
                if st.hist is None:
                    st.hist = []
                frame = self._frame(st)
                pred = st.pred if st.pred is not None else (st.x.copy(), st.p.copy(), frame)
                st.hist.append(_Step(t, self._position(st), st.x.copy(), st.p.copy(), frame, *pred))
                st.pred = None
                if self.history_s is not None and st.hist[0].t < t - self.history_s:
                    k = next(i for i, h in enumerate(st.hist) if h.t >= t - self.history_s)
                    del st.hist[:k]
        return sorted(self.tracks(), key=lambda tr: tr.id)

    def _assign_all(self, t: float, z: np.ndarray, cov, sc: np.ndarray, ids: np.ndarray) -> None:
        """The general update of the detections ``z`` ``(K, D)``: the gated costs of every
        track, the assignment (confirmed tracks first), the Kalman corrections and the
        births; ``ids`` ``(K,)`` receives the confirmed ids."""
        k = z.shape[0]
        free = np.ones(k, dtype=bool)
        in_confirmed_gate = np.zeros(k, dtype=bool)
        for confirmed in (True, False):
            group = [s for s in self._states if (s.id > 0) == confirmed]
            if not group or not free.any():
                continue
            cost, cache = self._costs(group, z, cov, free)
            if confirmed:
                in_confirmed_gate |= np.isfinite(cost).any(axis=0)
            for i, j in assign(cost, self.assignment):
                st = group[i]
                y, s_inv = cache[i, j]
                self._nis(st, y, s_inv)
                md = s_inv.shape[0]  # H = [I 0]: P H^T = P[:, :md], H P = P[:md]
                k_gain = st.p[:, :md] @ s_inv
                p_new = st.p - k_gain @ st.p[:md]
                self._correct(st, k_gain @ y, p_new)
                self._hit(st, t, float(sc[j]))
                ids[j] = st.id
                free[j] = False
        for j in np.nonzero(free & ~in_confirmed_gate)[0]:
            self._birth(t, z[j], None if cov is None else cov[j], float(sc[j]), ids, j)

    def _hit(self, st: _State, t: float, score: float) -> None:
        """A detection at ``t`` went to ``st``: its counts, rate, score; confirmation."""
        st.hits += 1
        st.last_seen = t
        st.rate = st.rate * math.exp((st.rate_t - t) / self.primary_s) + 1.0
        st.rate_t = t
        st.score = score
        if st.id < 0 and st.hits >= self.birth_n:
            st.id = self._next_id
            self._next_id += 1

    def _birth(self, t: float, z: np.ndarray, cov, score: float, ids: np.ndarray, j: int):
        """A tentative track (confirmed at once when ``birth_n`` is 1) from detection ``j``."""
        st = self._new_state(t, z, cov, score)
        if self.birth_n <= 1:
            st.id = self._next_id
            self._next_id += 1
            ids[j] = st.id
        self._states.append(st)

    def _assign_one(self, t: float, z: np.ndarray, var: float | None, score: float, ids):
        """The fast path's update of one detection ``z`` ``(D,)`` (circle or near field,
        no covariance given; ``var``: its variance from ``score_noise``, None for
        ``measurement_noise``): the same as :meth:`_assign_all` for one column. The
        cheapest gated confirmed track takes it (the first of equal costs, as
        :func:`assign` picks in one column), else the cheapest gated tentative one; a
        detection no track takes and outside every confirmed gate starts a track."""
        circle = self.space == "circle"
        if circle:  # the measurement variance (1 x 1) and the detection's azimuth
            z0, z1 = z.tolist()
            if var is None:
                r = self.measurement_noise**2
            else:  # t^T (var I) t of _meas_cov, t = (-z1, z0), in its order
                r = max(((-z1) * var) * (-z1) + (z0 * var) * z0, 1e-12)
            az = math.atan2(z1, z0)
        else:
            r = self._r_default if var is None else var * np.eye(self.dim)
            az = None
        best = None  # (cost, state, innovation, S^-1)
        for confirmed in (True, False):
            for st in self._states:
                if (st.id > 0) == confirmed:
                    c = self._cost_one(st, z, az, r)
                    if c is not None and (best is None or c[0] < best[0]):
                        best = (c[0], st, c[1], c[2])
            if best is not None:
                break
        if best is None:  # no track took it, and it is outside every confirmed gate
            self._birth(t, z, None if var is None else var * np.eye(self.dim), score, ids, 0)
            return
        _, st, y, s_inv = best
        self._nis(st, y, s_inv)
        if circle:  # K = P[:, 0] / S, P - K P[0], symmetrized; x + K y
            (p00, p01), (p10, p11) = st.p.tolist()
            k0, k1 = p00 * s_inv, p10 * s_inv
            a, b, c, d = p00 - k0 * p00, p01 - k0 * p01, p10 - k1 * p00, p11 - k1 * p01
            st.p = np.array([[0.5 * (a + a), 0.5 * (b + c)], [0.5 * (c + b), 0.5 * (d + d)]])
            x0, x1 = st.x.tolist()
            st.x = np.array([wrap_angle(x0 + k0 * y), x1 + k1 * y])
        else:
            md = s_inv.shape[0]
            k_gain = st.p[:, :md] @ s_inv
            self._correct(st, k_gain @ y, st.p - k_gain @ st.p[:md])
        self._hit(st, t, score)
        ids[0] = st.id

    def _cost_one(self, st: _State, z: np.ndarray, az: float | None, r):
        """``(cost, innovation, S^-1)`` of detection ``z`` for track ``st`` as
        :meth:`_costs` computes them (``az``: the detection's azimuth on the circle, where
        it is all scalars; ``r``: the measurement variance, or covariance in near field),
        or None outside the gate."""
        if az is not None:
            p00 = float(st.p[0, 0])
            y = wrap_angle(az - float(st.x[0]))
            if self.max_distance is not None and math.sqrt(y * y) > self.max_distance:
                return None
            s = p00 + r
            s_inv = 1.0 / s
            s_gate, rg = p00, r  # as _capped and _gate_r
            if self.gate_sigma is not None:
                cap2 = self.gate_sigma**2
                if p00 > cap2:
                    s_gate = p00 * (cap2 / p00)
            if self.gate_noise is not None:
                rg = max(r, self.gate_noise * self.gate_noise)
            if s_gate == p00 and rg == r:
                g_inv, g_logdet = s_inv, math.log(s)
            else:
                g = s_gate + rg
                g_inv, g_logdet = 1.0 / g, math.log(g)
            d2 = y * g_inv * y
            return (d2 + g_logdet, y, s_inv) if d2 <= self._gate_d2 else None
        md = self.dim
        s_base = st.p[:md, :md]
        s_gate = self._capped(st, s_base)
        y = z - st.x[:md]
        if self.max_distance is not None and np.linalg.norm(y) > self.max_distance:
            return None
        s_inv, logdet = _inv_logdet(s_base + r)
        rg = self._gate_r(r)
        g_inv, g_logdet = (
            (s_inv, logdet) if s_gate is s_base and rg is r else _inv_logdet(s_gate + rg)
        )
        d2 = float(y @ g_inv @ y)
        return (d2 + g_logdet, y, s_inv) if d2 <= self._gate_d2 else None

    def primary(self) -> Track | None:
        """The confirmed track with the highest recent detection rate, or None.

        Each detection counts ``exp(-age / primary_s)`` (age in s): a track that stopped
        receiving detections hands over to the one that took them (ties: the oldest).
        """
        confirmed = [s for s in self._states if s.id > 0]
        if not confirmed:
            return None
        t = self.t if self.t is not None else 0.0
        best = max(
            confirmed, key=lambda s: (s.rate * math.exp((s.rate_t - t) / self.primary_s), -s.born)
        )
        return self._view(best, self.t if self.t is not None else 0.0)

    def history(self, track_id: int) -> tuple[np.ndarray, np.ndarray]:
        """Times ``(L,)`` (s) and positions ``(L, D)`` of a confirmed track, alive or dead.

        Needs ``keep_history=True``. The positions are the filter's after each update
        (coasting ones included, from the track's first detection), at the times given to
        :meth:`update`: with those times in seconds from a recording's first sample,
        ``vinejax.rescue.listen.delay_and_sum(x, mics, fs, tracker.history(i), ...)``
        listens along the track.
        """
        hist = self._hist(track_id, "history")
        return np.array([h.t for h in hist]), np.stack([h.position for h in hist])

    def smoothed(self, track_id: int, lag: float | None = None) -> TrackPath:
        """A confirmed track's path smoothed over its updates (Rauch-Tung-Striebel).

        ``lag=None``: the fixed-interval smoother of the track's constant-velocity filter:
        each state uses every detection the track took, before and after it (offline
        only). Run backwards over the kept filtered and predicted moments, ``G_k = P_k
        F_k^T P_{k+1|k}^-1``, ``x^s_k = x_k + G_k (x^s_{k+1} - x_{k+1|k})``, ``P^s_k = P_k +
        G_k (P^s_{k+1} - P_{k+1|k}) G_k^T``; on the circle the azimuth difference is
        wrapped, on the sphere the differences are taken in the predicted state's tangent
        basis (logarithmic map) and added back with the filtered state's (exponential
        map), as the filter does.

        ``lag`` (s, >= 0): the fixed-lag smoother: the state at update ``k`` uses the
        detections up to ``t_k + lag`` only (the same backward pass, started from the
        filtered state of the last update at or before ``t_k + lag``): what a live display
        that shows each state ``lag`` seconds late gives (:meth:`lagged` is its latest
        state). ``lag=0`` gives the filtered states; a lag longer than the track gives
        the fixed-interval path. On bench_rescue's 60 s white-noise orbit (exact array,
        truth at the arrival time) the error is 0.704x the per-frame error with the
        filter, 0.578x with a 0.1 s lag, 0.269x with 0.5 s (see the module docstring).

        Needs ``keep_history=True``. The last state is the filter's; states after the
        track's last detection (coasting to its death) are predictions smoothed back. Cost:
        one backward step per update and per update within ``lag`` after it.

        Returns:
            :class:`TrackPath` at the times of :meth:`history`.
        """
        hist = self._hist(track_id, "smoothed")
        n = len(hist)
        if lag is None:
            states = self._rts(hist, 0, n - 1)
        else:
            lag = self._lag(lag)
            times = np.array([h.t for h in hist])
            ends = np.searchsorted(times, times + lag, side="right") - 1
            states = []  # the updates sharing a last detection share one backward pass
            for m in np.unique(ends):
                ks = np.flatnonzero(ends == m)
                states += self._rts(hist, int(ks[0]), int(m))[: ks.size]
        return self._path(hist, states)

    def lagged(self, track_id: int, lag: float) -> TrackPath:
        """The fixed-lag smoothed state of a track ``lag`` seconds before the last update.

        The state at the latest kept update ``k`` with ``t_k <= t - lag`` (``t``: the last
        update's time), smoothed with every detection up to ``t`` (the backward pass of
        :meth:`smoothed` over the updates since ``t_k`` only, so a live stream pays for
        the lag's updates, not the whole track). With ``lag=0`` the filtered state.
        Needs ``keep_history=True`` (live: ``history_s`` a little over ``lag`` bounds the
        memory; ``vinejax.stream.StreamingLocalizer(..., track_lag=0.1)`` builds such a
        tracker and reports this state for the primary track with every frame).
        Cost on bench_rescue's white orbit (circle, one frame per 46 ms, load ~5 on 2
        cores): 0.40 ms of CPU per call for a 0.1 s lag, 0.99 ms for 0.5 s, beside the
        update's 0.32 ms then (before the fast path, which takes an update to about a
        quarter: ``python benchmarks/bench_track_cost.py``).

        Returns:
            :class:`TrackPath` of one state (``times[0]`` = ``t_k``), or of none when the
            track is younger than ``lag``.
        """
        hist = self._hist(track_id, "lagged")
        lag = self._lag(lag)
        t_now = hist[-1].t
        k = len(hist) - 1
        while k >= 0 and hist[k].t > t_now - lag:
            k -= 1
        if k < 0:
            return self._path([], [])
        return self._path(hist[k : k + 1], self._rts(hist, k, len(hist) - 1)[:1])

    @staticmethod
    def _lag(lag) -> float:
        try:
            v = float(lag)
        except (TypeError, ValueError):
            v = float("nan")
        if not (v >= 0 and not math.isnan(v)):
            raise ValueError(f"lag must be a delay in seconds >= 0 (0: the filter), got {lag!r}")
        return v

    def _rts(self, hist: list, lo: int, hi: int) -> list[tuple]:
        """``(x, P, frame)`` of updates ``lo..hi`` smoothed backwards from the filtered
        state of update ``hi`` (Rauch-Tung-Striebel; see :meth:`smoothed`)."""
        md = self._mdim()
        eye = np.eye(2 * md)
        x, p, fr = hist[hi].x, hist[hi].p, hist[hi].frame
        out = [(x, p, fr)]
        for k in range(hi - 1, lo - 1, -1):
            h, nxt = hist[k], hist[k + 1]
            dt = nxt.t - h.t
            f = _cv_matrices(dt, md, self.process_noise)[0] if dt > 0 else eye
            g = np.linalg.solve(nxt.p_pred, f @ h.p).T  # P_k F^T P_pred^-1 (symmetric P)
            delta = self._state_diff(x, fr, nxt.x_pred, nxt.frame_pred)
            x_new, fr = self._state_add(h.x, h.frame, g @ delta)
            pk = h.p + g @ (p - nxt.p_pred) @ g.T
            x, p = x_new, 0.5 * (pk + pk.T)
            out.append((x, p, fr))
        return out[::-1]

    def _path(self, hist: list, states: list[tuple]) -> TrackPath:
        d = self.dim or 2
        if not states:
            return TrackPath(np.zeros(0), np.zeros((0, d)), np.zeros((0, d)), np.zeros((0, d, d)))
        pos, vel, pcov = zip(*(self._moments(x, p, fr) for x, p, fr in states), strict=True)
        return TrackPath(
            np.array([h.t for h in hist]), np.stack(pos), np.stack(vel), np.stack(pcov)
        )

    def _hist(self, track_id: int, what: str) -> list:
        if not self.keep_history:
            raise ValueError(f"{what} needs Tracker(..., keep_history=True)")
        hist = self._dead_history.get(track_id)
        if hist is None:
            hist = next((s.hist for s in self._states if s.id == track_id), None)
        if not hist:
            raise ValueError(f"no confirmed track with id {track_id!r}")
        return hist

    def _frame(self, st: _State) -> tuple | None:
        return (st.u.copy(), st.e1.copy(), st.e2.copy()) if self.space == "sphere" else None

    def _state_diff(self, x, frame, x_ref, frame_ref) -> np.ndarray:
        """``x - x_ref`` in the reference state's coordinates (tangent basis on the sphere)."""
        if self.space == "cartesian":
            return x - x_ref
        if self.space == "circle":
            return np.array([wrap_angle(float(x[0] - x_ref[0])), x[1] - x_ref[1]])
        u, e1, e2 = frame
        ur, r1, r2 = frame_ref
        y = _sphere_log(ur, u)
        w = x[2] * e1 + x[3] * e2  # velocity at u, in the reference basis transported to u
        _, t1, t2 = _move_on_sphere(ur, r1, r2, y)
        return np.array([y @ r1, y @ r2, w @ t1 - x_ref[2], w @ t2 - x_ref[3]])

    def _state_add(self, x, frame, dx) -> tuple[np.ndarray, tuple | None]:
        if self.space == "cartesian":
            return x + dx, None
        if self.space == "circle":
            return np.array([wrap_angle(float(x[0] + dx[0])), x[1] + dx[1]]), None
        u, e1, e2 = frame
        u, e1, e2 = _move_on_sphere(u, e1, e2, dx[0] * e1 + dx[1] * e2)
        return np.array([0.0, 0.0, x[2] + dx[2], x[3] + dx[3]]), (u, e1, e2)

    def _moments(self, x, p, frame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(position, velocity, position covariance) in Cartesian coordinates."""
        if self.space == "cartesian":
            d = self.dim
            return x[:d].copy(), x[d:].copy(), p[:d, :d].copy()
        if self.space == "circle":
            a, w = float(x[0]), float(x[1])
            tan = np.array([-math.sin(a), math.cos(a)])
            return np.array([math.cos(a), math.sin(a)]), w * tan, p[0, 0] * np.outer(tan, tan)
        u, e1, e2 = frame
        e = np.stack([e1, e2])
        return u.copy(), x[2] * e1 + x[3] * e2, e.T @ p[:2, :2] @ e

    def _position(self, st: _State) -> np.ndarray:
        if self.space == "cartesian":
            return st.x[: self.dim].copy()
        if self.space == "circle":
            return np.array([math.cos(st.x[0]), math.sin(st.x[0])])
        return st.u.copy()

    def _costs(self, group, z, cov, free):
        md = self._mdim()
        cost = np.full((len(group), z.shape[0]), np.inf)
        cache = {}
        for i, st in enumerate(group):
            s_base = st.p[:md, :md]  # H P H^T with H = [I 0]
            s_gate = self._capped(st, s_base)  # the prediction's part, capped at gate_sigma
            shared = None  # without per-detection covariances S is the same for all
            if cov is None:
                shared = _inv_logdet(s_base + self._r_default)
                rg = self._gate_r(self._r_default)
                shared_gate = (
                    shared
                    if s_gate is s_base and rg is self._r_default
                    else _inv_logdet(s_gate + rg)
                )
            for j in np.nonzero(free)[0]:
                y = self._innovation(st, z[j])
                if self.max_distance is not None and np.linalg.norm(y) > self.max_distance:
                    continue
                if shared is None:
                    r = self._meas_cov(st, z[j], cov[j])
                    s_inv, logdet = _inv_logdet(s_base + r)
                    rg = self._gate_r(r)
                    g_inv, g_logdet = (
                        (s_inv, logdet)
                        if s_gate is s_base and rg is r
                        else _inv_logdet(s_gate + rg)
                    )
                else:
                    (s_inv, logdet), (g_inv, g_logdet) = shared, shared_gate
                d2 = float(y @ g_inv @ y)
                if d2 <= self._gate_d2:
                    cost[i, j] = d2 + g_logdet
                    cache[i, j] = (y, s_inv)  # the update uses the full innovation covariance
        return cost, cache

    def _gate_r(self, r: np.ndarray) -> np.ndarray:
        """The measurement covariance inside the association gate: ``r`` itself, or with
        ``gate_noise`` raised so that its smallest variance is at least ``gate_noise**2``
        (the same object when it already is)."""
        if self.gate_noise is None:
            return r
        g2 = self.gate_noise * self.gate_noise
        if r.shape[0] == 1:
            return r if r[0, 0] >= g2 else np.array([[g2]])
        low = float(np.linalg.eigvalsh(r)[0])
        return r if low >= g2 else r + (g2 - low) * np.eye(r.shape[0])

    def _nis(self, st: _State, y, s_inv) -> None:
        """``manoeuvre_noise``: fold a correction's normalized innovation squared (per
        measurement axis) into the track's fading average."""
        if self.manoeuvre_noise is None:
            return
        if isinstance(s_inv, float):  # the circle's fast path: (y s^-1) y, as below
            v = (y * s_inv) * y
        else:
            v = float(y @ s_inv @ y) / s_inv.shape[0]
        st.nis = MANOEUVRE_MEMORY * st.nis + (1.0 - MANOEUVRE_MEMORY) * v
