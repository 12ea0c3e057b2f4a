"""The live track filter on white noise: where its error comes from, the causal floor (issue 15).

bench_rescue's ``track`` section finds the causal filter (``Tracker("far")`` defaults, what
``vinejax live`` shows) at 0.704x the per-frame error on its white-noise orbit (exact array,
against the arrival direction), just above the requirement's 0.7x, while speech is at
0.06-0.14x. This script measures why, on the same scene (``moving_scene``: white noise,
13 dB, 1 m/s on a 2 m circle from 30 deg, 60 s, seed 9000, RT60 0.3, bench_rescue's
impairments, the exact array) and on other seeds / start angles (``--scenes``):

1. the per-frame errors (signed azimuth error against the direction the frame's sound
   arrives from, ``bench_rescue.arrival_directions``): sd, autocorrelation over lags, and
   the part that repeats at the same source position on every lap (the position bias:
   4-degree bins of the orbit, each lap predicted from the other laps' bin means);
2. the filter's error split into the birth transient (the first 30 detected frames) and the
   steady state, and into the position bias and the rest (a CV Kalman filter with the
   tracker's q and R is linear: its output on each part separately);
3. floors of causal linear estimators on this error sequence: the steady-state CV Kalman
   filter over q (the bandwidth; a DIAGNOSTIC, not a default), and the best causal FIR
   filter of L taps that passes a constant-rate orbit exactly (sum h = 1, sum k h_k = 0),
   fitted on the first half of the frames and applied to the second;
4. one-change ablations of the real tracker (each alone): initial speed, a per-detection
   measurement noise from the map's peak curvature (the frame's own SRP map), the
   score-noise option, a smaller measurement noise, a lower process noise;
5. where the position bias comes from: 25 s of the same scene anechoic (image-source
   order 0) and without the directional noise source, their errors' correlation with
   the 60 s scene's position bias (``--no-attribution`` skips it);
6. the walk-and-stand check that rules a narrow bandwidth out: the scene's own position
   bias and residuals on a walker who walks 3 s at 0.5 rad/s and stands 2 s, filtered by
   the CV filter (q, R) and by a two-model IMM (interacting multiple models: a slow and a
   fast CV model; the textbook filter for a target that manoeuvres now and then).

    python benchmarks/bench_track_floor.py                    # bench_rescue's scene, ~5 min
    python benchmarks/bench_track_floor.py --scenes 9000:30,9100:120,9200:250

``--cache DIR`` keeps each rendered scene's per-frame evidence (``.npz``) for reruns.
Writes ``benchmarks/results/track_floor.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
import bench_rescue as br  # noqa: E402 - the engines, detector, impairments, arrival truth

DT = 2048 / 44100.0  # s between frames
R_DEFAULT_DEG = 8.0  # the far-field measurement noise default
Q_DEFAULT = 0.1  # the far-field process noise default, rad^2/s^3
BIN_DEG = 4.0


def _az(v):
    return np.arctan2(v[..., 1], v[..., 0])


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def scene_evidence(ctx, seed: int, az0: float, sigma: float, cache: Path | None) -> dict:
    """The white scene's per-frame evidence (``.npz`` in ``cache`` when given)."""
    from vinejax.rescue import scenes

    f = None if cache is None else cache / f"white_{seed}_{az0:g}_{sigma:g}.npz"
    if f is not None and f.exists():
        return dict(np.load(f))
    sc = scenes.moving_scene(radius=2.0, speed=1.0, seconds=60.0, azimuth0_deg=az0,
                             kind="white", snr_db=13.0, seed=seed,
                             mics=ctx.true_mics(seed, sigma), **ctx.scene_kw())  # fmt: skip
    ev = ctx.evidence(sc.signals, "far")
    tc = ev.times + ev.frame_s / 2
    d = {
        "times": ev.times,
        "frame_s": ev.frame_s,
        "estimates": ev.estimates,
        "scores": ev.scores,
        "detected": ev.detected,
        "valid": ev.valid,
        "arrival": br.arrival_directions(sc, tc),
        "maps": ev.frame_maps(np.arange(ev.times.size)).astype(np.float32),
        "grid": ctx.grid["far"],
    }
    if f is not None:
        cache.mkdir(parents=True, exist_ok=True)
        np.savez(f, **d)
    return d


def cv_filter(z, q: float, r_deg: float, v0: float = 1.0) -> np.ndarray:
    """Causal CV Kalman filter on azimuths ``z`` (rad), q rad^2/s^3, R sd in deg."""
    r = math.radians(r_deg) ** 2
    f = np.array([[1.0, DT], [0.0, 1.0]])
    qq = q * np.array([[DT**3 / 3, DT**2 / 2], [DT**2 / 2, DT]])
    x, p = np.array([z[0], 0.0]), np.diag([r, v0 * v0])
    out = np.empty_like(z)
    for k in range(z.size):
        if k:
            x, p = f @ x, f @ p @ f.T + qq
        g = p[:, 0] / (p[0, 0] + r)
        x, p = x + g * (z[k] - x[0]), p - np.outer(g, p[0])
        out[k] = x[0]
    return out


def imm_filter(z, qs, stay: float, r_deg: float, v0: float = 1.0) -> np.ndarray:
    """Two-or-more-model IMM of CV filters (process noises ``qs``), Markov ``stay``."""
    r = math.radians(r_deg) ** 2
    m = len(qs)
    f = np.array([[1.0, DT], [0.0, 1.0]])
    qqs = [q * np.array([[DT**3 / 3, DT**2 / 2], [DT**2 / 2, DT]]) for q in qs]
    trans = np.full((m, m), (1 - stay) / (m - 1))
    np.fill_diagonal(trans, stay)
    xs = [np.array([z[0], 0.0]) for _ in qs]
    ps = [np.diag([r, v0 * v0]) for _ in qs]
    mu = np.full(m, 1.0 / m)
    out = np.empty_like(z)
    for k in range(z.size):
        if k:
            c = trans.T @ mu
            w = trans * mu[:, None] / c[None, :]
            xm = [sum(w[i, j] * xs[i] for i in range(m)) for j in range(m)]
            pm = [
                sum(w[i, j] * (ps[i] + np.outer(xs[i] - xm[j], xs[i] - xm[j])) for i in range(m))
                for j in range(m)
            ]
            xs = [f @ xm[j] for j in range(m)]
            ps = [f @ pm[j] @ f.T + qqs[j] for j in range(m)]
            mu = c
        lik = np.empty(m)
        for j in range(m):
            s = ps[j][0, 0] + r
            y = z[k] - xs[j][0]
            g = ps[j][:, 0] / s
            xs[j], ps[j] = xs[j] + g * y, ps[j] - np.outer(g, ps[j][0])
            lik[j] = math.exp(-0.5 * y * y / s) / math.sqrt(s)
        mu = mu * lik
        mu /= mu.sum()
        out[k] = sum(mu[j] * xs[j][0] for j in range(m))
    return out


def fir_floor(e, taps: int) -> float:
    """Mean |output| / mean |input| of the least-squares causal FIR of ``taps`` taps that
    passes a constant-rate orbit exactly, fitted on the first half, applied to the second."""
    x = np.stack([e[taps - 1 - k : e.size - k] for k in range(taps)], 1)  # x[n, k] = e[n-k]
    half = x.shape[0] // 2
    c = np.stack([np.ones(taps), np.arange(taps)], 1)
    ai = np.linalg.solve(x[:half].T @ x[:half], c)
    h = ai @ np.linalg.solve(c.T @ ai, np.array([1.0, 0.0]))
    return float(np.abs(x[half:] @ h).mean() / np.abs(e[taps - 1 + half :]).mean())


def tracker_ratio(d, cov_fn=None, skip: int = 0, **kw) -> float:
    """The real ``Tracker("far")``'s primary track over the detected frames: mean angular
    error against the arrival direction over the per-frame error, same frames (frames
    after the first ``skip`` detected ones, the track within 20 deg)."""
    from vinejax.rescue import Tracker

    est, arr = d["estimates"], d["arrival"]
    use = d["detected"] & d["valid"]
    tc = d["times"] + float(d["frame_s"]) / 2
    tracker = Tracker("far", dim=2, **kw)
    fe, pe, n = [], [], 0
    for i in range(tc.size):
        det = bool(use[i])
        cov = cov_fn(i) if det and cov_fn is not None else None
        tracker.update(
            float(tc[i]),
            est[i][None] if det else None,
            cov,
            d["scores"][i : i + 1] if det else None,
        )
        if not det:
            continue
        n += 1
        p = tracker.primary()
        if p is None or n <= skip:
            continue
        err = abs(math.degrees(_wrap(_az(p.position) - _az(arr[i]))))
        if err <= 20.0:
            fe.append(err)
            pe.append(abs(math.degrees(_wrap(_az(est[i]) - _az(arr[i])))))
    return float(np.mean(fe) / np.mean(pe))


def walker_tracker(z, truth, scores, thr, **kw) -> tuple[float, int]:
    """The real ``Tracker("far", score_noise=thr, **kw)`` on measured azimuths ``z`` (rad,
    one frame each, with their map ``scores``): the primary track's mean |error| against
    ``truth`` over the frames' after the first 30, and its id changes."""
    from vinejax.rescue import Tracker

    tracker = Tracker("far", dim=2, score_noise=thr, **kw)
    fe, pe, ids = [], [], []
    for k in range(z.size):
        u = np.array([[math.cos(z[k]), math.sin(z[k])]])
        tracker.update(k * DT, u, None, scores[k : k + 1])
        p = tracker.primary()
        if k >= 30 and p is not None:
            ids.append(p.id)
            fe.append(abs(_wrap(_az(p.position) - truth[k])))
            pe.append(abs(_wrap(z[k] - truth[k])))
    return float(np.mean(fe) / np.mean(pe)), int(np.sum(np.diff(ids) != 0))


def walk_and_stand(n: int, walk: float = 3.0, stand: float = 2.0, rate: float = 0.5):
    """Azimuths (rad) of a walker at ``rate`` rad/s for ``walk`` s, still for ``stand`` s."""
    t = np.arange(n) * DT
    return np.cumsum(np.where(t % (walk + stand) < walk, rate, 0.0)) * DT


def analyse(d) -> dict:
    use = d["detected"] & d["valid"]
    e = _wrap(_az(d["estimates"]) - _az(d["arrival"]))[use]  # rad, signed
    ed = np.degrees(e)
    a = np.unwrap(_az(d["arrival"]))[use]
    a = a - a[0]
    out: dict = {
        "detected_frames": int(use.sum()),
        "per_frame_mean_abs_deg": float(np.abs(ed).mean()),
    }
    x = ed - ed.mean()
    out["sd_deg"] = float(ed.std())
    out["mean_deg"] = float(ed.mean())
    out["autocorrelation"] = [float(np.mean(x[:-k] * x[k:]) / np.var(x)) for k in range(1, 31)]
    # the position bias: 4-deg bins of the orbit, each lap from the other laps
    deg = np.degrees(a)
    lap, pos = (deg // 360).astype(int), np.floor((deg % 360) / BIN_DEG).astype(int)
    nb = int(360 / BIN_DEG)
    table = np.full((lap.max() + 1, nb), np.nan)
    for t in range(lap.max() + 1):
        for b in range(nb):
            m = (lap == t) & (pos == b)
            if m.any():
                table[t, b] = ed[m].mean()
    full = [t for t in range(table.shape[0]) if np.isfinite(table[t]).all()]
    out["lap_correlations"] = [
        float(np.corrcoef(table[i], table[j])[0, 1]) for i in full for j in full if i < j
    ]
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            bias = np.array(
                [np.nanmean(np.delete(table, lap[k], 0)[:, pos[k]]) for k in range(ed.size)]
            )
    ok = np.isfinite(bias)
    res = ed - bias
    out["position_bias_mean_abs_deg"] = float(np.abs(bias[ok]).mean())
    out["residual_mean_abs_deg"] = float(np.abs(res[ok]).mean())
    out["residual_sd_deg"] = float(res[ok].std())
    rr = res[ok] - res[ok].mean()
    out["residual_autocorrelation"] = [
        float(np.mean(rr[:-k] * rr[k:]) / np.var(rr)) for k in range(1, 6)
    ]
    # the filter: transient / steady, position bias / the rest (the linear CV filter)
    out["tracker_defaults"] = tracker_ratio(d)
    out["tracker_without_first_30"] = tracker_ratio(d, skip=30)
    fb = cv_filter(np.radians(bias[ok]), Q_DEFAULT, R_DEFAULT_DEG)
    fr = cv_filter(np.radians(res[ok]), Q_DEFAULT, R_DEFAULT_DEG)
    out["filtered_bias_rms_deg"] = float(np.degrees(np.sqrt(np.mean(fb**2))))
    out["filtered_residual_rms_deg"] = float(np.degrees(np.sqrt(np.mean(fr**2))))
    out["bias_rms_deg"] = float(np.sqrt(np.mean(bias[ok] ** 2)))
    out["residual_rms_deg"] = float(np.sqrt(np.mean(res[ok] ** 2)))
    rng = np.random.default_rng(0)
    w = rng.standard_normal(e.size) * e.std()
    out["white_errors_same_sd"] = float(
        np.abs(cv_filter(w, Q_DEFAULT, R_DEFAULT_DEG)).mean() / np.abs(w).mean()
    )
    # floors
    mean_abs = np.abs(e).mean()
    out["cv_q_sweep"] = {
        f"{q:g}": float(np.abs(cv_filter(e, q, R_DEFAULT_DEG)).mean() / mean_abs)
        for q in (0.003, 0.01, 0.03, 0.1, 0.3, 1.0)
    }
    out["fir_floor"] = {f"{taps}": fir_floor(e, taps) for taps in (10, 20, 40, 80)}
    # one-change ablations of the real tracker
    maps = d["maps"].astype(np.float64)
    order = np.argsort(_az(d["grid"]))
    maps = maps[:, order]
    k = maps.argmax(1)
    g = maps.shape[1]
    i = np.arange(k.size)
    curv = 2 * maps[i, k] - maps[i, (k - 1) % g] - maps[i, (k + 1) % g]
    ref = float(np.median(curv[use]))

    def curvature_noise(power):
        def cov(j):
            sd = math.radians(R_DEFAULT_DEG) * (ref / max(curv[j], 1e-9)) ** power
            return np.array([sd * sd])

        return cov

    thr = float(d["threshold"]) if "threshold" in d else None
    ab = {
        "initial_speed 0.5 rad/s": tracker_ratio(d, initial_speed=0.5),
        "initial_speed 2 rad/s": tracker_ratio(d, initial_speed=2.0),
        "per-detection sd 8 deg x (median curvature / curvature)^0.5": tracker_ratio(
            d, curvature_noise(0.5)
        ),
        "per-detection sd 8 deg x (median curvature / curvature)^1": tracker_ratio(
            d, curvature_noise(1.0)
        ),
        "measurement_noise 4 deg": tracker_ratio(d, measurement_noise=math.radians(4.0)),
        "process_noise 0.03 (diagnostic)": tracker_ratio(d, process_noise=0.03),
    }
    if thr is not None:
        ab["score_noise = detector threshold"] = tracker_ratio(d, score_noise=thr)
    out["ablations"] = ab
    # walk-and-stand: the scene's position bias (bin means over all laps) and residuals
    tab_all = np.array([np.nanmean(table[:, b]) for b in range(nb)])
    traj = walk_and_stand(int(ok.sum()))
    z = traj + np.radians(tab_all[np.floor((np.degrees(traj) % 360) / BIN_DEG).astype(int)])
    z = z + np.radians(res[ok])
    orbit = a[ok]
    zo = orbit + e[ok]

    def ratio(fun, truth, meas):
        return float(
            np.abs(_wrap(fun(meas) - truth))[30:].mean() / np.abs(_wrap(meas - truth))[30:].mean()
        )

    filters = {
        "CV q 0.1, R 8 deg (defaults)": lambda m: cv_filter(m, 0.1, 8.0),
        "CV q 0.03, R 8 deg": lambda m: cv_filter(m, 0.03, 8.0),
        "CV q 0.01, R 8 deg": lambda m: cv_filter(m, 0.01, 8.0),
        "CV q 0.3, R 8 deg": lambda m: cv_filter(m, 0.3, 8.0),
        "IMM q 0.003 / 0.1, stay 0.99, R 8 deg": lambda m: imm_filter(m, (0.003, 0.1), 0.99, 8.0),
        "IMM q 0.003 / 1, stay 0.95, R 8 deg": lambda m: imm_filter(m, (0.003, 1.0), 0.95, 8.0),
        "CV q 0.1, R 0.5 deg": lambda m: cv_filter(m, 0.1, 0.5),
        "IMM q 1e-4 / 1, stay 0.99, R 0.5 deg": lambda m: imm_filter(m, (1e-4, 1.0), 0.99, 0.5),
    }
    out["walk_and_stand"] = {
        name: {"orbit": ratio(fun, orbit, zo), "walk_and_stand": ratio(fun, traj, z)}
        for name, fun in filters.items()
    }
    if thr is not None:  # the real tracker: score_noise, and ADAPTIVE_FAR with each piece off
        from vinejax.rescue.track import ADAPTIVE_FAR

        sc = d["scores"][use][ok].astype(np.float64)
        settings = {
            "score_noise (the defaults with the threshold)": {},
            "ADAPTIVE_FAR": ADAPTIVE_FAR,
        }
        for k in ADAPTIVE_FAR:
            settings[f"ADAPTIVE_FAR without {k}"] = {
                q: v for q, v in ADAPTIVE_FAR.items() if q != k
            }
        out["tracker_settings"] = {}
        for name, kw in settings.items():
            o = tracker_ratio(d, score_noise=thr, **kw)
            w, sw = walker_tracker(z, traj, sc, thr, **kw)
            out["tracker_settings"][name] = {"orbit": o, "walk_and_stand": w, "walk_switches": sw}
    return out


def attribution(ctx, seed: int, az0: float, sigma: float, d60) -> dict:
    """25 s of the scene anechoic and without its directional noise source: mean |error|
    and the correlation of the errors with the 60 s scene's position bias (bin means)."""
    from vinejax.rescue import scenes

    use = d60["detected"] & d60["valid"]
    e60 = np.degrees(_wrap(_az(d60["estimates"]) - _az(d60["arrival"])))[use]
    p60 = np.floor((np.degrees(_az(d60["arrival"]))[use] % 360) / BIN_DEG).astype(int)
    table = np.array([e60[p60 == b].mean() for b in range(int(360 / BIN_DEG))])
    out = {}
    variants = {
        "anechoic (image-source order 0)": {"max_order": 0},
        "no directional noise source": {"noise_sources": 0},
    }
    for name, extra in variants.items():
        kw = ctx.scene_kw()
        if "noise_sources" in extra:
            kw.pop("noise_source_fraction")
        sc = scenes.moving_scene(radius=2.0, speed=1.0, seconds=25.0, azimuth0_deg=az0,
                                 kind="white", snr_db=13.0, seed=seed,
                                 mics=ctx.true_mics(seed, sigma), **kw, **extra)  # fmt: skip
        ev = ctx.evidence(sc.signals, "far")
        arr = br.arrival_directions(sc, ev.times + ev.frame_s / 2)
        u = ev.detected & ev.valid
        e = np.degrees(_wrap(_az(ev.estimates) - _az(arr)))[u]
        pb = table[np.floor((np.degrees(_az(arr))[u] % 360) / BIN_DEG).astype(int)]
        out[name] = {
            "mean_abs_deg": float(np.abs(e).mean()),
            "corr_with_position_bias": float(np.corrcoef(e, pb)[0, 1]),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--scenes",
        default="9000:30",
        help="seed:start-azimuth pairs, comma list (default 9000:30, bench_rescue's scene)",
    )
    ap.add_argument("--mic-sigma", type=float, default=0.0, help="microphone error (m)")
    ap.add_argument("--cache", type=Path, default=None, help="folder for the scenes' evidence")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    ap.add_argument("--tag", default="track_floor")
    ap.add_argument("--no-attribution", action="store_true", help="skip the 25 s variants")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    load0 = os.getloadavg()
    ctx = br.Context(SimpleNamespace(calibration_s=90.0, mic_sigma=args.mic_sigma))
    thr = float(ctx.detector["far"].threshold)
    rows = []
    for item in args.scenes.split(","):
        seed, az0 = item.split(":")
        d = scene_evidence(ctx, int(seed), float(az0), args.mic_sigma, args.cache)
        d["threshold"] = thr
        row = {"seed": int(seed), "azimuth0_deg": float(az0), "mic_sigma_m": args.mic_sigma}
        row.update(analyse(d))
        if not args.no_attribution:
            row["attribution"] = attribution(ctx, int(seed), float(az0), args.mic_sigma, d)
        rows.append(row)
        print(f"seed {seed} az0 {az0}: filter {row['tracker_defaults']:.3f}x", flush=True)
    res = {
        "command": "python benchmarks/bench_track_floor.py " + " ".join(argv or sys.argv[1:]),
        "rows": rows,
        "machine": br.run_machine(load0),
        "total_s": time.perf_counter() - t0,
    }
    br.write_results(args.out, args.tag, res, markdown)
    print(markdown(res))
    return 0


def markdown(res: dict) -> str:
    m = res["machine"]
    lines = [
        "# The live track filter on white noise: where its error comes from, and floors",
        "",
        f"Command: `{res['command']}`. {m['cpu_count']} cores, load"
        f" {m['loadavg_start'][0]:.1f} -> {m['loadavg_end'][0]:.1f}, HEAD {m['git_head']},"
        f" {res['total_s'] / 60:.1f} min. White noise 13 dB, 1 m/s on a 2 m circle, 60 s,"
        " RT60 0.3, bench_rescue's impairments and detector; errors against the arrival"
        " direction; ratios = mean |track error| / mean |per-frame error| on the same frames.",
        "",
    ]
    for r in res["rows"]:
        ac = r["autocorrelation"]
        lines += [
            f"## seed {r['seed']}, start {r['azimuth0_deg']:g} deg,"
            f" {br.mic_label(r['mic_sigma_m'])}",
            "",
            f"- Per-frame error: mean |e| {r['per_frame_mean_abs_deg']:.3f} deg, sd"
            f" {r['sd_deg']:.3f}, mean {r['mean_deg']:+.4f} deg over {r['detected_frames']}"
            " detected frames. Autocorrelation at lags 1-30 frames (46 ms each): "
            + " ".join(f"{v:.2f}" for v in ac)
            + ".",
            f"- Position bias (the error at the same orbit position on the other laps, {BIN_DEG:g}"
            f" deg bins): mean |bias| {r['position_bias_mean_abs_deg']:.3f} deg; the rest"
            f" {r['residual_mean_abs_deg']:.3f} deg (sd {r['residual_sd_deg']:.3f}, autocorrelation"
            " lags 1-5: "
            + " ".join(f"{v:.2f}" for v in r["residual_autocorrelation"])
            + "); lap-to-lap correlation of the bin means: "
            + " ".join(f"{v:.2f}" for v in r["lap_correlations"])
            + ".",
            f"- Tracker defaults: **{r['tracker_defaults']:.3f}x**; without the first 30"
            f" detected frames (birth transient) {r['tracker_without_first_30']:.3f}x. The CV"
            f" filter (q {Q_DEFAULT:g}, R {R_DEFAULT_DEG:g} deg) passes the position bias from rms"
            f" {r['bias_rms_deg']:.3f} to {r['filtered_bias_rms_deg']:.3f} deg and the rest from"
            f" {r['residual_rms_deg']:.3f} to {r['filtered_residual_rms_deg']:.3f} deg; white"
            f" errors of the same sd would give {r['white_errors_same_sd']:.3f}x.",
            "- CV Kalman filter over q (rad^2/s^3, R 8 deg; diagnostic): "
            + ", ".join(f"{k}: {v:.3f}x" for k, v in r["cv_q_sweep"].items())
            + ". Causal FIR that passes a constant-rate orbit, fitted on the first half,"
            " applied to the second (taps: ratio; 46 ms per tap): "
            + ", ".join(f"{k}: {v:.3f}x" for k, v in r["fir_floor"].items())
            + ".",
            "- One change each (the real tracker): "
            + "; ".join(f"{k}: {v:.3f}x" for k, v in r["ablations"].items())
            + ".",
        ]
        if r.get("attribution"):
            lines.append(
                "- Where the position bias comes from (25 s of the same scene; the 60 s"
                f" scene's errors have mean |e| {r['per_frame_mean_abs_deg']:.3f} deg): "
                + "; ".join(
                    f"{k}: mean |e| {v['mean_abs_deg']:.3f} deg, correlation with the position"
                    f" bias {v['corr_with_position_bias']:.2f}"
                    for k, v in r["attribution"].items()
                )
                + "."
            )
        lines += [
            "",
            "| filter | orbit (this scene) | walk 3 s / stand 2 s (this scene's bias and rest) |",
            "|---|---|---|",
        ]
        for name, v in r["walk_and_stand"].items():
            lines.append(f"| {name} | {v['orbit']:.3f}x | {v['walk_and_stand']:.3f}x |")
        lines.append("")
        if r.get("tracker_settings"):
            lines += [
                'The real `Tracker("far", score_noise=threshold, ...)` (primary track; the'
                " walker with the scene's scores in order, errors after the first 30 frames):",
                "",
                "| tracker | orbit (this scene) | walk 3 s / stand 2 s | walker switches |",
                "|---|---|---|---|",
            ]
            for name, v in r["tracker_settings"].items():
                lines.append(
                    f"| {name} | {v['orbit']:.3f}x | {v['walk_and_stand']:.3f}x |"
                    f" {v['walk_switches']} |"
                )
            lines.append("")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
