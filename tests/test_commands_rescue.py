"""`vinejax localize`'s rescue options (issue 15): detection scores, windows of accumulated
evidence with regions, several sources, tracks, the beamformer output and the figure.

Bad input first (one-line errors, all before any JAX work), then one small scene run
through every option: a 4-microphone circle at 16 kHz, 512-sample frames, a static source
that calls in bursts, a second one, and noise-only stretches."""

import json
import subprocess
import sys

import numpy as np
import pytest
from _refsim import anechoic_frames
from scipy.io import wavfile

from vinejax.cli import main

FS = 16000
N = 512
SRC = np.array([0.45, -0.25])
SMALL = ["--frame", str(N), "--hop", str(N), "--grid", "1.6,0.04"]


def _circle(m=4, r=0.3):
    a = np.arange(m) * 2 * np.pi / m
    return np.stack([r * np.cos(a), r * np.sin(a)], -1)


@pytest.fixture(scope="module")
def rec(tmp_path_factory):
    d = tmp_path_factory.mktemp("rescue")
    rng = np.random.default_rng(0)
    mics = _circle()
    x = np.concatenate(list(anechoic_frames(rng, mics, SRC, FS, 8, N, snr_db=30)), -1)
    x = (0.5 * x / np.abs(x).max() * 32767).astype(np.int16)
    (d / "mics.json").write_text(json.dumps(mics.tolist()))
    wavfile.write(d / "a.wav", FS, x.T)
    (d / "far_positions.json").write_text(json.dumps([[0.5, 0.5], [1.0, 2.0], [3.0, 0.1]]))
    return d


def _run(argv, capsys):
    try:
        rc = main(["localize", *map(str, argv)])
    except SystemExit as exc:
        rc = exc.code
    out, err = capsys.readouterr()
    assert "Traceback" not in err
    return rc, out, err


def _one_line_error(argv, capsys, *needles, argparse_error=False):
    rc, _, err = _run(argv, capsys)
    lines = err.strip().splitlines()
    assert rc == 2, err
    last = lines[-1]
    if argparse_error:  # argparse prints the usage first, then one error line
        assert last.startswith("vinejax localize: error: argument"), err
    else:
        assert len(lines) == 1 and last.startswith("vinejax localize: error:"), err
    for needle in needles:
        assert needle in last, last
    return last


# ------------------------------------------------------------- argument values


@pytest.mark.parametrize(
    "flag,value,needle",
    [
        ("--integrate", "0", "--integrate"),
        ("--integrate", "-1", "--integrate"),
        ("--integrate", "nan", "--integrate"),
        ("--sources", "0", "--sources"),  # K < 1
        ("--sources", "-2", "--sources"),
        ("--sources", "1.5", "--sources"),
        ("--sources", "99", "--sources"),
        ("--false-alarm", "0", "(0, 1)"),
        ("--false-alarm", "1", "(0, 1)"),
        ("--false-alarm", "abc", "--false-alarm"),
        ("--level", "1.2", "(0, 1)"),
        ("--level", "0", "(0, 1)"),
    ],
)
def test_bad_values_are_argparse_errors(rec, capsys, flag, value, needle):
    argv = [rec / "a.wav", "--mics", rec / "mics.json", f"{flag}={value}"]
    _one_line_error(argv, capsys, needle, argparse_error=True)


# ------------------------------------------------------------- conflicts and outputs


def test_window_shorter_than_a_frame_is_refused(rec, capsys):
    argv = [rec / "a.wav", "--mics", rec / "mics.json", *SMALL, "--integrate", "0.01"]
    line = _one_line_error(argv, capsys, "--integrate 0.01 s is shorter than one --frame")
    assert "512 samples, 0.032 s at 16000 Hz" in line and "give --integrate 0.032" in line


@pytest.mark.parametrize(
    "extra,needles",
    [
        (["--sources", "2"], ["--sources 2", "give --integrate SECONDS"]),
        (["--sources", "2", "--track"], ["--sources 2", "--integrate"]),
        (["--level", "0.8"], ["--level 0.8", "--integrate", "--track"]),
        (
            ["--integrate", "1", "--search", "coarse-to-fine"],
            ["--integrate", "--search exhaustive"],
        ),
        (["--listen", "out.txt"], ["out.txt: the beamformer output is a WAV file"]),
        (["--figure", "out.xyz"], ["--figure", "cannot save .xyz"]),
        (["--figure", "out"], ["--figure", "no extension"]),
        (["--listen", "same.wav", "--figure", "same.wav"], ["both name", "two file names"]),
    ],
)
def test_conflicting_options_are_one_line_errors(
    rec, capsys, tmp_path, monkeypatch, extra, needles
):
    monkeypatch.chdir(tmp_path)
    _one_line_error([rec / "a.wav", "--mics", rec / "mics.json", *extra], capsys, *needles)


@pytest.mark.parametrize("flag,name", [("--listen", "x.wav"), ("--figure", "x.png")])
def test_unwritable_outputs_are_refused_before_the_recording_is_read(rec, capsys, flag, name):
    missing = rec / "missing.wav"  # the output error comes first: no work is done
    line = _one_line_error(
        [missing, "--mics", rec / "mics.json", flag, f"/proc/vinejax-no/{name}"], capsys, flag
    )
    assert "cannot write under /proc" in line
    folder = rec / f"folder-{name}"
    folder.mkdir(exist_ok=True)
    _one_line_error([missing, "--mics", rec / "mics.json", flag, folder], capsys, "is a folder")


def test_outputs_never_overwrite_the_inputs(rec, capsys, tmp_path):
    argv = [rec / "a.wav", "--mics", rec / "mics.json", "--listen", rec / "a.wav"]
    _one_line_error(argv, capsys, "is the input", "would destroy it")
    argv = [rec / "a.wav", "--mics", rec / "mics.json", "--figure", rec / "mics.json"]
    _one_line_error(argv, capsys, "is the input")


def test_track_on_a_far_field_grid_of_positions_is_refused(rec, capsys):
    argv = [rec / "a.wav", "--mics", rec / "mics.json", *SMALL[:4], "--field", "far"]
    argv += ["--grid", rec / "far_positions.json", "--track"]
    _one_line_error(argv, capsys, "unit vectors (directions)")


def test_refusals_import_no_jax(rec):
    """The rescue options' checks run before JAX (and the library) is imported."""
    code = (
        "import sys\n"
        "from vinejax.cli import main\n"
        f"rc = main(['localize', {str(rec / 'a.wav')!r}, '--mics', {str(rec / 'mics.json')!r},"
        " '--sources', '2'])\n"
        "assert rc == 2 and 'jax' not in sys.modules, [m for m in sys.modules if 'jax' in m]\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr


# ------------------------------------------------------------- one small scene, every option

SRC_B = np.array([-0.5, 0.45])
U_FAR = np.array([np.cos(np.radians(140)), np.sin(np.radians(140))])


def _i16(x):
    return (0.5 * x / np.abs(x).max() * 32767).astype(np.int16)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """Blocks of 8 frames: source A calling, silence (sensor noise only), A, silence;
    a second file with A and B at once; a third with A walking round the array."""
    d = tmp_path_factory.mktemp("scene")
    rng = np.random.default_rng(1)
    mics = _circle()
    (d / "mics.json").write_text(json.dumps(mics.tolist()))
    call = list(anechoic_frames(rng, mics, SRC, FS, 16, N, snr_db=30))
    quiet = [0.003 * rng.standard_normal((4, N)).astype(np.float32) for _ in range(16)]
    blocks = call[:8] + quiet[:8] + call[8:] + quiet[8:]
    wavfile.write(d / "calls.wav", FS, _i16(np.concatenate(blocks, -1)).T)
    a = anechoic_frames(rng, mics, SRC, FS, 16, N, snr_db=30)
    b = anechoic_frames(rng, mics, SRC_B, FS, 16, N, snr_db=30)
    wavfile.write(d / "two.wav", FS, _i16(np.concatenate(list(a + b), -1)).T)
    # 40 frames (1.28 s) at 1 m/s on a 0.7 m circle round the array
    ang = np.radians(20) + np.arange(40) * (N / FS) / 0.7
    path = 0.7 * np.stack([np.cos(ang), np.sin(ang)], -1)
    walk = [anechoic_frames(rng, mics, p, FS, 1, N, snr_db=30)[0] for p in path]
    wavfile.write(d / "walk.wav", FS, _i16(np.concatenate(walk, -1)).T)
    far = list(anechoic_frames(rng, mics, U_FAR, FS, 8, N, field="far", snr_db=30))
    wavfile.write(d / "far.wav", FS, _i16(np.concatenate(far + quiet[:8], -1)).T)
    return d, path


@pytest.fixture
def cache(tmp_path_factory, monkeypatch):
    """One detector calibration for the module's geometry, shared by its runs."""
    from vinejax.commands import localize_rescue

    folder = tmp_path_factory.getbasetemp() / "detectors"
    monkeypatch.setenv("VINEJAX_DETECTOR_CACHE", str(folder))
    # the plain runs here compare with the evidence pass, not the on-disk localizers (an
    # entry compiled by another process with other XLA flags failed to run in pytest)
    monkeypatch.setenv("VINEJAX_LOCALIZER_CACHE", "0")
    # 10 s of calibration noise (312 frames; the command's 90 s are for the 1 % quantile's
    # precision): enough to put noise-only frames below the threshold here, 9x cheaper
    monkeypatch.setattr(localize_rescue, "CALIBRATION_SECONDS", 10.0)
    return folder


def _rows(argv, capsys):
    rc, out, err = _run([*argv, "--json"], capsys)
    assert rc == 0, err
    return [json.loads(line) for line in out.splitlines()], err


def test_frames_gain_score_and_detected_with_the_same_estimates(scene, capsys, cache):
    d, _ = scene
    base = [d / "calls.wav", "--mics", d / "mics.json", *SMALL]
    plain, _ = _rows(base, capsys)
    rows, err = _rows([*base, "--false-alarm", "0.01"], capsys)
    assert "calibrating the detector for 0.01 false alarms" in err
    assert len(rows) == len(plain) == 32
    for r, p in zip(rows, plain, strict=True):  # one evidence pass: the localizer's numbers
        assert r["valid"] == p["valid"]
        np.testing.assert_allclose(r["position"], p["position"], atol=2e-4)
        assert isinstance(r["score"], float) and isinstance(r["detected"], bool)
    calling = np.r_[0:8, 16:24]
    assert all(rows[i]["detected"] for i in calling)
    assert sum(rows[i]["detected"] for i in np.r_[8:16, 24:32]) <= 1  # noise only
    assert min(rows[i]["score"] for i in calling) > max(rows[i]["score"] for i in range(8, 16))
    (entry,) = cache.glob("*.json")  # the calibration, cached for this geometry:
    from vinejax import grids
    from vinejax.commands import localize_rescue as lr
    from vinejax.rescue.engine import make_engine

    grid = grids.near_grid_2d(1.6, 0.04, _circle().mean(axis=0))
    engine = make_engine(_circle(), grid, FS, field="near", band="auto", frame=N)
    det = lr.cached_detector(engine, 0.01)
    assert det.threshold == json.loads(entry.read_text())["threshold"]
    assert lr.cached_detector(engine, 0.02) is None  # another rate: another calibration
    other = make_engine(_circle(), grid[::2], FS, field="near", band="auto", frame=N)
    assert lr.cached_detector(other, 0.01) is None  # another grid too


def test_windows_accumulate_the_detected_frames(scene, capsys, cache, tmp_path):
    d, _ = scene
    win = 8 * N / FS
    argv = [d / "calls.wav", "--mics", d / "mics.json", *SMALL, "--integrate", win]
    argv += ["--listen", tmp_path / "sub" / "l.wav", "--figure", tmp_path / "f.png"]
    rows, err = _rows(argv, capsys)
    assert [r["window"] for r in rows] == [0, 1, 2, 3]
    assert [r["detected"] for r in rows] == [True, False, True, False]
    for r in (rows[0], rows[2]):
        assert r["n_frames"] == 8 and r["n_detected"] == 8
        assert np.linalg.norm(np.subtract(r["position"], SRC)) < 0.05
        reg = r["region"]
        assert reg["kind"] == "ellipse" and reg["level"] == 0.9
        d2 = np.subtract(SRC, reg["centre"])
        q = -2 * np.log(1 - 0.9)  # chi-square, 2 degrees of freedom
        assert d2 @ np.linalg.solve(reg["covariance"], d2) <= q  # the truth is inside
    np.testing.assert_allclose([r["t0"] for r in rows], np.arange(4) * win, atol=1e-6)
    # the beamformer output: the whole recording, the calls louder than the silences
    fs, y = wavfile.read(tmp_path / "sub" / "l.wav")
    assert fs == FS and y.shape == (32 * N,) and "wrote" in err
    e = (y.astype(float).reshape(4, -1) ** 2).mean(axis=1)
    assert min(e[0], e[2]) > 100 * max(e[1], e[3])
    assert (tmp_path / "f.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_two_sources_in_one_window(scene, capsys, cache):
    d, _ = scene
    argv = [d / "two.wav", "--mics", d / "mics.json", *SMALL, "--integrate", 16 * N / FS]
    rows, _ = _rows([*argv, "--sources", "3"], capsys)
    found = [r for r in rows if r["detected"]]
    assert [r["source"] for r in rows][:2] == [0, 1] and len(found) == 2
    for truth in (SRC, SRC_B):
        err = min(np.linalg.norm(np.subtract(r["position"], truth)) for r in found)
        assert err < 0.1


def test_sources_rows_of_windows_without_a_source_are_the_windows(
    scene, capsys, cache, monkeypatch
):
    """With --sources, integrate leaves the windows judged detected to find_sources (no
    bootstrap of its own there); a window in which not even the strongest peak is a
    source reports the window's own estimate and region, those of --integrate alone: here
    every window, find_sources made to find nothing (integrate runs again unskipped)."""
    from vinejax.rescue import sources

    d, _ = scene
    argv = [d / "calls.wav", "--mics", d / "mics.json", *SMALL, "--integrate", 8 * N / FS]
    alone, _ = _rows(argv, capsys)
    assert [r["detected"] for r in alone] == [True, False, True, False]
    monkeypatch.setattr(sources, "find_sources", lambda *args, **kw: [])
    rows, _ = _rows([*argv, "--sources", "2"], capsys)
    assert rows == [{**a, "source": 0, "detected": False} for a in alone]


def test_a_walking_source_gives_one_track(scene, capsys, cache, tmp_path):
    d, path = scene
    argv = [d / "walk.wav", "--mics", d / "mics.json", *SMALL, "--track"]
    rows, _ = _rows([*argv, "--figure", tmp_path / "t.png"], capsys)
    assert len(rows) == 1, rows
    (tr,) = rows
    assert tr["track"] == 1 and tr["hits"] >= 30 and tr["t_last"] > 1.2
    assert np.linalg.norm(np.subtract(tr["position"], path[-1])) < 0.15
    speed = np.linalg.norm(tr["velocity"])
    assert 0.5 < speed < 1.6  # walking pace, 1 m/s
    est = np.asarray(tr["estimates"])
    idx = np.round(np.asarray(tr["times"]) * FS / N).astype(int)
    assert np.median(np.linalg.norm(est - path[idx], axis=1)) < 0.1
    # --smooth: the same track at the same times, its path smoothed (RTS) over all of it
    (sm,) = _rows([*argv, "--smooth"], capsys)[0]
    assert sm["times"] == tr["times"] and sm["position"] == tr["position"]  # last: the filter's
    est_s = np.asarray(sm["estimates"])
    assert not np.allclose(est_s, est)
    err, err_s = (np.mean(np.linalg.norm(e - path[idx], axis=1)) for e in (est, est_s))
    assert err_s < err
    _one_line_error(argv[:-1] + ["--smooth"], capsys, "--smooth", "give --track too")


def test_far_field_windows_give_azimuth_intervals(scene, capsys, cache):
    d, _ = scene
    argv = [d / "far.wav", "--mics", d / "mics.json", *SMALL[:4], "--field", "far"]
    rows, _ = _rows([*argv, "--integrate", 8 * N / FS, "--level", "0.95"], capsys)
    truth = 140.0
    assert [r["detected"] for r in rows] == [True, False]
    for r in rows[:1]:
        reg = r["region"]
        assert r["detected"] and reg["kind"] == "interval" and reg["level"] == 0.95
        assert reg["azimuth_lo_deg"] <= truth <= reg["azimuth_hi_deg"]
        assert abs(r["azimuth_deg"] - truth) < 5


def test_frames_across_a_gap_are_never_detected_nor_accumulated(scene, capsys, cache, tmp_path):
    """A `vinejax record` folder whose sidecar lists a gap inside frame 2: that frame is
    not valid, has no score, is not detected and is not in its window's accumulation."""
    d, _ = scene
    fs, x = wavfile.read(d / "calls.wav")
    rec = tmp_path / "rec"
    rec.mkdir()
    wavfile.write(rec / "audio.wav", fs, x[: 8 * N])
    side = {
        "format": "vinejax-recording", "complete": True, "wav": "audio.wav",
        "sample_rate": FS, "n_channels": 4, "mics": _circle().tolist(), "frames": 8 * N,
        "gaps": [{"wav_sample": 2 * N + 100, "missing_samples": 64}],
    }  # fmt: skip
    (rec / "recording.json").write_text(json.dumps(side))
    rows, _ = _rows([rec, *SMALL, "--false-alarm", "0.01"], capsys)
    assert [r["valid"] for r in rows] == [True, True, False] + [True] * 5
    assert rows[2]["score"] is None and rows[2]["detected"] is False
    assert all(r["detected"] for i, r in enumerate(rows) if i != 2)
    (win,) = _rows([rec, *SMALL, "--integrate", 1], capsys)[0]  # device time: 8 frames + gap
    assert win["n_frames"] == 8 and win["n_detected"] == 7 and win["detected"]


def test_tables_of_frames_windows_and_tracks(capsys):
    """The table layouts (no JAX: rows as the command builds them)."""
    from argparse import Namespace

    from vinejax.commands import localize, localize_rescue
    from vinejax.pipeline import LocalizationResult

    args = Namespace(json=False, field="near", sources=2)
    res = LocalizationResult(
        np.array([[0.1, 0.2], [0.0, 0.0]]), np.array([0.0, 0.032]), np.array([3.0, 0.0]),
        np.array([True, False]), ["ok", "silent frame"], "near", None, np.zeros(2, int),
    )  # fmt: skip
    localize.print_frames(res, args, 2, np.array([7.5, -np.inf]), np.array([True, False]))
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split()[:6] == ["frame", "t_s", "power", "score", "det", "x_m"]
    assert lines[1].split() == ["0", "0.000", "3.000", "7.500", "yes", "0.100", "0.200"]
    assert "not localized: silent frame" in lines[2]
    ellipse = {"kind": "ellipse", "level": 0.9, "semi_axes_m": [0.01, 0.04]}
    row = {
        "window": 0, "source": 1, "t0": 0.0, "t1": 1.0, "n_frames": 21, "n_detected": 20,
        "detected": True, "score": 9.25, "estimate_ok": True, "position": [0.5, -0.25],
        "region": ellipse,
    }  # fmt: skip
    empty = {**row, "source": 0, "detected": False, "score": None, "estimate_ok": False}
    localize_rescue.print_windows([row, empty], args, 2, sys.stdout)
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split()[:3] == ["window", "src", "t0_s"]
    assert lines[1].split()[:9] == ["0", "1", "0.000", "1.000", "20/21", "9.250", "yes"] + [
        "0.500",
        "-0.250",
    ]
    assert lines[1].endswith("90% ellipse, semi-axes 0.040 x 0.010 m")
    assert "no estimate (no valid frame)" in lines[2] and " no " in lines[2]
    interval = {"kind": "interval", "level": 0.9, "azimuth_lo_deg": 10.0, "azimuth_hi_deg": 14.5}
    track = {
        "track": 3, "t_first": 0.5, "t_last": 2.25, "hits": 40, "azimuth_deg": 12.25,
        "rate_deg_s": -30.0, "region": interval,
    }  # fmt: skip
    localize_rescue.print_tracks([track], Namespace(json=False, field="far"), 2, sys.stdout)
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split()[:5] == ["track", "t_first", "t_last", "hits", "az_deg"]
    assert lines[1].split()[:6] == ["3", "0.500", "2.250", "40", "12.250", "-30.000"]
    assert lines[1].endswith("90% azimuth [10.0, 14.5] deg")
    localize_rescue.print_tracks([], Namespace(json=False, field="near"), 2, sys.stdout)
    assert "no track" in capsys.readouterr().out


def test_figure_ellipses_and_regions(tmp_path):
    """vinejax.plot: the level ellipse of a covariance (chi-square, 2 degrees of freedom),
    and the figure for near and far field (2-D and the sphere) with regions and tracks."""
    import matplotlib

    matplotlib.use("Agg")
    from vinejax import grids, plot
    from vinejax.rescue.evidence import Region

    q = -2 * np.log(1 - 0.9)
    w, h, ang = plot.ellipse_axes(np.diag([4.0, 1.0]), 0.9)
    np.testing.assert_allclose([w, h], [2 * np.sqrt(4 * q), 2 * np.sqrt(q)])
    assert abs(ang) < 1e-9 or abs(abs(ang) - 180) < 1e-9
    rot = np.array([[0.5, 0.0], [0.0, 2.0]])  # the major axis along y
    assert abs(abs(plot.ellipse_axes(rot, 0.9)[2]) - 90) < 1e-9
    with pytest.raises(ValueError, match="level"):
        plot.ellipse_axes(rot, 1.0)
    mics = _circle()
    near = grids.near_grid_2d(1.6, 0.08, mics.mean(0))
    reg = Region("ellipse", 0.9, SRC, np.diag([0.01, 0.002]))
    path = np.stack([np.linspace(-0.5, 0.5, 5), np.zeros(5)], -1)
    plot.evidence_figure(
        tmp_path / "n.png", near[:, 0], near, mics, field="near", windows=[(SRC, reg)],
        tracks=[(1, path)], truth=SRC,
    )  # fmt: skip
    far = grids.azimuth_grid(2.0)
    u = far[10]
    az = np.arctan2(u[1], u[0])
    reg = Region("interval", 0.9, u, np.eye(1) * 0.01, az - 0.1, az + 0.1, 0.1)
    plot.evidence_figure(
        tmp_path / "f.svg", far[:, 0], far, mics, field="far", windows=[(u, reg)],
        tracks=[(2, far[8:12])],
    )  # fmt: skip
    sphere = grids.sphere_grid(200)
    cone = Region("cone", 0.9, sphere[3], np.eye(2) * 0.01, half_angle=0.2, basis=np.eye(3)[:2])
    mics3 = np.c_[mics, np.zeros(4)]
    plot.evidence_figure(
        tmp_path / "s.png", sphere[:, 2], sphere, mics3, field="far", windows=[(sphere[3], cone)]
    )
    for name in ("n.png", "s.png"):
        assert (tmp_path / name).read_bytes()[:4] == b"\x89PNG"
    assert b"<svg" in (tmp_path / "f.svg").read_bytes()[:400]


def test_noise_recording_calibrates_the_detector(scene, capsys, cache, tmp_path):
    """--noise NOISE.wav: the threshold comes from a noise-only recording of the site
    (here sensor noise like the quiet blocks), not from simulated noise; bad recordings
    are one-line errors naming --noise."""
    d, _ = scene
    rng = np.random.default_rng(5)
    noise = 0.003 * rng.standard_normal((4, 200 * N))
    wavfile.write(tmp_path / "noise.wav", FS, _i16(noise).T)
    base = [d / "calls.wav", "--mics", d / "mics.json", *SMALL, "--false-alarm", "0.05"]
    cached = sorted(cache.glob("*.json"))
    rows, err = _rows([*base, "--noise", tmp_path / "noise.wav"], capsys)
    assert f"calibrated for 0.05 false alarms per frame on {tmp_path / 'noise.wav'}" in err
    assert sorted(cache.glob("*.json")) == cached  # a recording's calibration is not cached
    calling, quiet = np.r_[0:8, 16:24], np.r_[8:16, 24:32]
    assert all(rows[i]["detected"] for i in calling)
    assert sum(rows[i]["detected"] for i in quiet) <= 3  # 5 % of 16 is 0.8
    wavfile.write(tmp_path / "three.wav", FS, _i16(noise[:3]).T)
    wavfile.write(tmp_path / "short.wav", FS, _i16(noise[:, : 10 * N]).T)
    wavfile.write(tmp_path / "rate.wav", 2 * FS, _i16(noise).T)
    for name, needle in (
        ("missing.wav", "no such file"),
        ("three.wav", "3 channel(s), the array 4 microphones"),
        ("short.wav", "too few for a 0.05 false-alarm"),
        ("rate.wav", "sampled at 32000 Hz"),
    ):
        _one_line_error([*base, "--noise", tmp_path / name], capsys, "--noise", needle)


def test_prefetch_reads_the_recording_as_the_stream_does(scene, tmp_path):
    """The recording read beside the import of JAX is the stream's float32 samples (cut to
    a shorter head as a sidecar asks); a file it cannot read, a wrong channel count or too
    few samples give None (the command then reads the file itself and says why)."""
    from vinejax.commands.localize_rescue import Prefetch
    from vinejax.wavio import open_wav

    d, _ = scene
    with open_wav(d / "calls.wav") as s:
        ref = np.asarray(s, np.float32)
    m, t = ref.shape
    got = Prefetch(str(d / "calls.wav")).result(m, t)
    assert got.dtype == np.float32
    np.testing.assert_array_equal(got, ref)
    np.testing.assert_array_equal(Prefetch(str(d / "calls.wav")).result(m, 100), ref[:, :100])
    assert Prefetch(str(d / "calls.wav")).result(m + 1, t) is None
    assert Prefetch(str(d / "calls.wav")).result(m, t + 1) is None
    assert Prefetch(str(tmp_path / "missing.wav")).result(m, t) is None
    assert Prefetch(str(tmp_path)).result(m, t) is None  # a folder
    (tmp_path / "junk.wav").write_bytes(b"RIFF" + bytes(40))  # not a WAV it decodes
    assert Prefetch(str(tmp_path / "junk.wav")).result(m, t) is None


def test_prefetched_and_late_reads_give_the_same_rows(scene, capsys, cache, monkeypatch, tmp_path):
    """The command's rows are the same whether the recording was read beside JAX's import
    or after it (a Prefetch that read nothing)."""
    from vinejax.commands import localize_rescue

    d, _ = scene
    argv = [d / "calls.wav", "--mics", d / "mics.json", *SMALL, "--integrate", 8 * N / FS]
    argv += ["--sources", "2", "--listen", tmp_path / "a.wav"]
    early, _ = _rows(argv, capsys)
    calls = []
    real = localize_rescue.Prefetch.result

    def nothing(self, *shape):
        calls.append(shape)
        real(self, *shape)  # the thread is joined, its samples dropped
        return None

    monkeypatch.setattr(localize_rescue.Prefetch, "result", nothing)
    argv[-1] = tmp_path / "b.wav"
    late, _ = _rows(argv, capsys)
    assert calls == [(4, 32 * N)]
    assert early == late
    from vinejax.wavio import read_wav

    np.testing.assert_array_equal(read_wav(tmp_path / "a.wav")[0], read_wav(tmp_path / "b.wav")[0])


def test_frame_tracks_weigh_weak_scores_as_live_does(scene, capsys, cache, monkeypatch):
    """``--track`` over frames builds its tracker with ``score_noise`` = the detector's
    threshold (as ``vinejax live``'s StreamingLocalizer), over ``--integrate`` windows
    without it; a frame detected with a map score <= 0 only lets the tracks coast."""
    import argparse

    from vinejax import grids
    from vinejax.commands import localize_rescue as lr
    from vinejax.rescue import track
    from vinejax.rescue.engine import make_engine

    made = []

    class Spy(track.Tracker):
        def __init__(self, *args, **kw):
            made.append(kw.get("score_noise"))
            super().__init__(*args, **kw)

    monkeypatch.setattr(track, "Tracker", Spy)
    d, _ = scene
    argv = [d / "walk.wav", "--mics", d / "mics.json", *SMALL, "--track"]
    _rows(argv, capsys)
    _rows([*argv, "--integrate", 8 * N / FS], capsys)
    grid = grids.near_grid_2d(1.6, 0.04, _circle().mean(axis=0))
    engine = make_engine(_circle(), grid, FS, field="near", band="auto", frame=N)
    assert made == [lr.cached_detector(engine, 0.01).threshold, None]

    class Ev:  # three detected frames, the second with a map score below zero
        times = np.array([0.0, 0.1, 0.2])
        detected = valid = np.ones(3, bool)
        estimates = np.zeros((3, 2))
        scores = np.array([0.4, -0.1, 0.3])

    args = argparse.Namespace(integrate=None)
    fed = [z is not None for _, _, z, _, _ in lr.track_inputs(Ev, [], [], Ev.times, args, True)]
    assert fed == [True, False, True]
    plain = lr.track_inputs(Ev, [], [], Ev.times, args)
    assert [z is not None for _, _, z, _, _ in plain] == [True, True, True]
