"""`vinejax localize` on bad input (issue 16): one-line errors before any JAX work,
warnings for what limits a result, device time and flagged frames for recordings
with gaps. Most cases exit before a localizer is compiled; the few that localize
share one small grid and frame length."""

import json
import struct

import numpy as np
import pytest
from _refsim import anechoic_frames
from scipy.io import wavfile

from vinejax import arraycheck, pipeline
from vinejax.cli import build_parser, main

FS = 16000
N = 512  # frame length of the runs that localize
SRC = np.array([0.4, -0.2])
SMALL = ["--frame", str(N), "--hop", str(N), "--grid", "1.6,0.04"]


def _circle(m=4, r=0.3):
    a = np.arange(m) * 2 * np.pi / m
    return np.stack([r * np.cos(a), r * np.sin(a)], -1)


@pytest.fixture(scope="module")
def rec(tmp_path_factory):
    d = tmp_path_factory.mktemp("loc")
    rng = np.random.default_rng(0)
    mics = _circle()
    x = np.concatenate(list(anechoic_frames(rng, mics, SRC, FS, 4, N, snr_db=30)), -1)
    x = (0.5 * x / np.abs(x).max() * 32767).astype(np.int16)  # (4, 2048)
    (d / "mics.json").write_text(json.dumps(mics.tolist()))
    wavfile.write(d / "a.wav", FS, x.T)
    wavfile.write(d / "slow.wav", 1, x.T)
    wavfile.write(d / "short.wav", FS, x[:, :300].T)
    blob = (d / "a.wav").read_bytes()
    (d / "cut.wav").write_bytes(blob[: len(blob) - 8 * 100])  # 100 frames of 4 x int16 gone
    (d / "same.json").write_text(json.dumps([[0.1, 0.2]] * 4))
    (d / "dup.json").write_text(json.dumps([[0, 0], [0.3, 0], [0, 0.0002], [0, 0.3]]))
    line = np.stack([np.linspace(-0.3, 0.3, 4), np.zeros(4)], -1)
    (d / "line.json").write_text(json.dumps(line.tolist()))
    return d, x


def _run(argv, capsys):
    """(rc, stdout, stderr) of `vinejax localize ARGV`; argparse errors give rc 2 too."""
    try:
        rc = main(["localize", *map(str, argv)])
    except SystemExit as exc:
        rc = exc.code
    out, err = capsys.readouterr()
    assert "Traceback" not in err
    return rc, out, err


def _one_line_error(argv, capsys, match):
    rc, out, err = _run(argv, capsys)
    lines = err.strip().splitlines()
    assert rc == 2, err
    assert len(lines) == 1 and lines[0].startswith("vinejax localize: error:"), err
    assert match in lines[0], lines[0]
    return lines[0]


# ------------------------------------------------------------- argument types


@pytest.mark.parametrize(
    "flag,values,match",
    [
        ("--frame", ["0"], "--frame"),
        ("--frame", ["1"], "--frame"),
        ("--frame", ["3"], "--frame"),
        ("--frame", ["-5"], "--frame"),
        ("--frame", ["abc"], "--frame"),
        ("--frame", [str(2**21)], "--frame"),
        ("--hop", ["0"], "--hop"),
        ("--hop", ["-1"], "--hop"),
        ("--hop", ["1.5"], "--hop"),
        ("--band", ["nan", "1000"], "--band"),
        ("--band", ["300", "inf"], "--band"),
        ("--band", ["-1", "1000"], "--band"),
        ("--field", ["mid"], "--field"),
    ],
)
def test_bad_argument_values_are_argparse_errors(rec, capsys, flag, values, match):
    d, _ = rec
    rc, _, err = _run([d / "a.wav", "--mics", d / "mics.json", flag, *values], capsys)
    last = err.strip().splitlines()[-1]
    assert rc == 2 and last.startswith("vinejax localize: error: argument") and match in last


def test_every_option_has_help_with_its_default():
    sub = build_parser()._subparsers._group_actions[0].choices["localize"]
    for action in sub._actions:
        if action.option_strings and action.dest != "help":
            assert action.help and "default" in action.help, action.dest
    text = sub.format_help()
    assert "near: source positions" in text and "exact: frequency-domain" in text


# ------------------------------------------------------------- one-line errors


@pytest.mark.parametrize(
    "extra,match",
    [
        # band: order, Nyquist (8 kHz here), no FFT bin of a 512-sample frame
        (["--band", "300", "300"], "FMIN < FMAX"),
        (["--band", "500", "300"], "FMIN < FMAX"),
        (["--band", "300", "30000"], "Nyquist frequency 8000 Hz"),
        (["--band", "9000", "9500"], "Nyquist frequency 8000 Hz"),
        (["--band", "1001", "1002"], "holds no frequency bin"),
        # grids that do not fit: refused with the estimate and the fix, before building
        (["--grid", "3,0.001"], "--search coarse-to-fine"),
        (["--grid", "100,0.05"], "4,000,000 points"),
        (["--grid", "100,0.001", "--search", "coarse-to-fine"], "coarser resolution"),
        (["--grid", "1e9,1"], "coarser resolution"),
        (["--field", "far", "--grid", "0.0001"], "3,600,000 points"),
        # malformed grids
        (["--grid", "abc"], "EXTENT,RESOLUTION"),
        (["--grid", "3"], "EXTENT,RESOLUTION"),
        (["--grid", "3,0.05,1"], "EXTENT,RESOLUTION"),
        (["--grid", "3,0"], "resolution must be a positive"),
        (["--grid", "3,-1"], "resolution must be a positive"),
        (["--grid=-3,0.1"], "extent must be positive"),
        (["--grid", "nan,0.1"], "extent must be positive"),
        (["--grid", "3,5"], "fewer than 2 cells"),
        (["--field", "far", "--grid", "0"], "(0, 180]"),
        (["--field", "far", "--grid", "400"], "(0, 180]"),
        (["--field", "far", "--grid", "1,2"], "azimuth STEP"),
        # the grid's aliasing-free band below the first FFT bin
        (["--grid", "400,100"], "aliasing-free band"),
        # frames
        (["--frame", "4096"], "fewer than one --frame"),
    ],
)
def test_bad_band_and_grid_are_one_line_errors(rec, capsys, extra, match):
    d, _ = rec
    _one_line_error([d / "a.wav", "--mics", d / "mics.json", "--frame", N, *extra], capsys, match)


def test_degenerate_arrays_are_refused_before_the_wav_is_read(rec, capsys):
    d, _ = rec
    missing = d / "missing.wav"  # the array error comes first
    _one_line_error([missing, "--mics", d / "same.json"], capsys, "at one point")
    line = _one_line_error([d / "a.wav", "--mics", d / "dup.json"], capsys, "coincide")
    assert "microphones 1 and 3" in line
    _one_line_error([d / "a.wav"], capsys, "give --mics")


def test_recordings_that_cannot_be_localized(rec, capsys):
    d, _ = rec
    line = _one_line_error([d / "slow.wav", "--mics", d / "mics.json"], capsys, "1 Hz")
    assert "too low" in line
    _one_line_error([d / "short.wav", "--mics", d / "mics.json"], capsys, "300 samples")
    _one_line_error([d, "--mics", d / "mics.json"], capsys, "is a directory")


@pytest.fixture
def gridfile(tmp_path):
    def write(name, value):
        path = tmp_path / name
        if name.endswith(".npy"):
            np.save(path, value)
        else:
            path.write_text(value if isinstance(value, str) else json.dumps(value))
        return path

    return write


@pytest.mark.parametrize(
    "name,value,field,match",
    [
        ("nan.json", [[0, 0], [float("nan"), 1]], "near", "NaN or inf"),
        ("nan.npy", np.array([[0, 0], [np.inf, 1.0]]), "near", "NaN or inf"),
        ("str.json", [["a", "b"], ["c", "d"]], "near", "cannot read grid file"),
        ("ragged.json", [[0, 0], [1]], "near", "cannot read grid file"),
        ("bad.json", "{not json", "near", "cannot read grid file"),
        ("dim.json", [[0, 0, 0], [1, 1, 1]], "near", "(G, 2)"),
        ("one.json", [[0, 0]], "near", "at least 2"),
        ("obj.npy", np.array([["a", "b"]]), "near", "of numbers"),
        ("nonunit.json", [[1, 0], [0, 2]], "far", "unit vectors"),
    ],
)
def test_bad_grid_files(rec, capsys, gridfile, name, value, field, match):
    d, _ = rec
    path = gridfile(name, value)
    argv = [d / "a.wav", "--mics", d / "mics.json", "--grid", path, "--field", field]
    _one_line_error(argv, capsys, match)


def test_grid_file_too_large_is_refused_unread(rec, capsys, tmp_path):
    d, _ = rec
    path = tmp_path / "big.npy"
    np.lib.format.open_memmap(path, mode="w+", dtype=np.float32, shape=(1_200_000, 2)).flush()
    argv = [d / "a.wav", "--mics", d / "mics.json", "--grid", path]
    _one_line_error(argv, capsys, "1,200,000 points (limit 1,000,000")


def test_large_grid_is_announced(capsys):
    from argparse import Namespace

    from vinejax.commands import localize as cmd

    plan = cmd.GridPlan(400_000, None, "a 20 m square at 0.05 m")
    cmd.announce(plan, Namespace(search="coarse-to-fine", method="fast"), 5, 30)
    assert "coarse-to-fine search of a 20 m square" in capsys.readouterr().err
    cmd.announce(
        cmd.GridPlan(900_000, None, "x"), Namespace(search="exhaustive", method="fast"), 5, 30
    )
    err = capsys.readouterr().err
    assert "900,000 points x 10 pairs" in err and " s on one core" in err
    cmd.announce(
        cmd.GridPlan(3600, None, "x"), Namespace(search="exhaustive", method="fast"), 5, 30
    )
    assert capsys.readouterr().err == ""  # the paper's grid: nothing to say


# ------------------------------------------------------------- sidecars and gaps


def _recording_dir(tmp_path, x, gaps=(), **meta):
    d = tmp_path / "rec"
    d.mkdir()
    wavfile.write(d / "audio.wav", FS, x.T)
    side = {
        "format": "vinejax-recording",
        "complete": True,
        "wav": "audio.wav",
        "sample_rate": FS,
        "n_channels": x.shape[0],
        "mics": _circle().tolist(),
        "frames": x.shape[1],
        "gaps": list(gaps),
        **meta,
    }
    (d / "recording.json").write_text(json.dumps(side))
    return d


@pytest.mark.parametrize(
    "meta,match",
    [
        ({"gaps": [{"wav_sample": "x", "missing_samples": 3}]}, "'gaps' must list"),
        ({"gaps": [{"wav_sample": 100}]}, "'gaps' must list"),
        ({"gaps": [{"wav_sample": 99999, "missing_samples": 3}]}, "'gaps' must list"),
        ({"gaps": [{"wav_sample": 10, "missing_samples": -3}]}, "'gaps' must list"),
        ({"gaps": {"a": 1}}, "'gaps' must list"),
        ({"sample_rate": 48000}, "48000 Hz"),
        ({"mics": None}, "give --mics"),
        ({"mics": [[0, 0], [0, 0], [1, 1], [2, 2]]}, "coincide"),
    ],
)
def test_bad_sidecars_are_one_line_errors(rec, capsys, tmp_path, meta, match):
    _, x = rec
    d = _recording_dir(tmp_path, x, **meta)
    _one_line_error([d, *SMALL], capsys, match)


def test_unreadable_sidecar_next_to_a_wav(rec, capsys, tmp_path):
    _, x = rec
    d = _recording_dir(tmp_path, x, [])
    (d / "recording.json").write_text("{broken")
    _one_line_error([d / "audio.wav", "--mics", rec[0] / "mics.json"], capsys, "fix it or move")


def test_frame_times_count_the_gaps():
    times, gap = pipeline.frame_times(5, 100, 50, 1000.0, [(120, 10), (200, 5), (250, 1)])
    np.testing.assert_allclose(times, [0.0, 0.05, 0.10, 0.16, 0.215])
    assert gap.tolist() == [0, 10, 10, 5, 1]  # a gap at a frame's first sample is before it
    times, gap = pipeline.frame_times(3, 100, 100, 1000.0)
    np.testing.assert_allclose(times, [0.0, 0.1, 0.2]) and not gap.any()
    with pytest.raises(ValueError, match="gaps must be"):
        pipeline.frame_times(3, 100, 100, 1000.0, [(10, -1)])


def test_recording_with_a_gap_gives_device_time_and_flags_the_frame(rec, capsys, tmp_path):
    _, x = rec
    gap = {"wav_sample": 700, "missing_samples": 160, "reason": "link_loss"}
    d = _recording_dir(tmp_path, x, [gap])
    rc, out, err = _run([d, *SMALL, "--json"], capsys)
    assert rc == 0, err
    rows = [json.loads(line) for line in out.splitlines()]
    assert [r["valid"] for r in rows] == [True, False, True, True]
    assert rows[1]["gap_samples"] == 160 and "gap" in rows[1]["reason"]
    np.testing.assert_allclose(
        [r["t"] for r in rows], [0, N / FS, (2 * N + 160) / FS, (3 * N + 160) / FS]
    )
    for r in (rows[0], rows[2], rows[3]):
        assert np.linalg.norm(np.subtract(r["position"], SRC)) < 0.15
    warn = [line for line in err.splitlines() if "warning" in line]
    assert len(warn) == 1 and "1 gap(s)" in warn[0] and "160 samples" in warn[0]
    # the WAV inside the folder finds its sidecar too; the table says why a frame is missing
    rc, out, err = _run([d / "audio.wav", *SMALL], capsys)
    assert rc == 0 and "not localized: the frame spans a gap" in out.splitlines()[2]


# ------------------------------------------------------------- warnings


def test_truncated_wav_is_localized_with_a_warning(rec, capsys):
    d, _ = rec
    rc, out, err = _run([d / "cut.wav", "--mics", d / "mics.json", *SMALL, "--json"], capsys)
    assert rc == 0
    assert len(out.splitlines()) == 3  # 1948 samples left: three 512-sample frames
    (line,) = err.strip().splitlines()
    assert line.startswith("vinejax localize: warning:") and "truncated" in line
    assert "the last 100 (0.00625 s) are missing" in line


def test_collinear_array_warns_once(rec, capsys, monkeypatch):
    d, x = rec
    monkeypatch.setattr(arraycheck, "_warned", set())
    rc, out, err = _run([d / "a.wav", "--mics", d / "line.json", *SMALL, "--json"], capsys)
    assert rc == 0 and len(out.splitlines()) == 4
    (line,) = err.strip().splitlines()  # the CLI and make_localizer check: one line
    assert "warning" in line and "on one line" in line and "mirror" in line


# ------------------------------------------------------------- library


def test_library_localize_refuses_before_compiling():
    mics = _circle()
    x = np.zeros((4, 4096), np.float32)
    with pytest.raises(ValueError, match="coincide"):
        pipeline.localize(x, [[0, 0], [0.3, 0], [0.3, 0], [0, 0.3]], FS)
    with pytest.raises(ValueError, match="at one point"):
        pipeline.localize(x, np.zeros((4, 2)), FS)
    with pytest.raises(ValueError, match="Nyquist frequency 8000 Hz"):
        pipeline.localize(x, mics, FS, band=(300, 30000))
    with pytest.raises(ValueError, match="too low"):
        pipeline.localize(x, mics, 1.0)
    with pytest.raises(ValueError, match="coarse-to-fine"):
        pipeline.localize(x, mics, FS, grid=np.zeros((1_000_001, 2), np.float32))
    with pytest.raises(ValueError, match="gaps must be"):
        pipeline.localize(x, mics, FS, gaps=[(5000, 3)])
    with pytest.raises(ValueError, match="aliasing-free band"):
        pipeline.resolve_band("auto", ((400, 400), 100.0, None), mics, "near", FS, 512)
    assert pipeline.resolve_band((300, 8000), None, mics, "near", FS, 512) == (300.0, 8000.0)


def test_wav_info_reports_the_missing_frames(rec):
    from vinejax.wavio import read_wav_info

    d, _ = rec
    info = read_wav_info(d / "cut.wav")
    assert info.samples.shape == (1948, 4) and info.declared_frames == 2048
    assert info.missing_frames == 100
    assert read_wav_info(d / "a.wav").missing_frames == 0
    # a streaming writer's placeholder size is not a truncation
    blob = bytearray((d / "a.wav").read_bytes())
    pos = blob.index(b"data")
    blob[pos + 4 : pos + 8] = struct.pack("<I", 0xFFFFFFFF)
    (d / "stream.wav").write_bytes(bytes(blob))
    info = read_wav_info(d / "stream.wav")
    assert info.declared_frames is None and info.missing_frames == 0
    assert info.samples.shape == (2048, 4)


def test_unclosed_recording_is_localized_up_to_its_last_flush(rec, capsys, tmp_path):
    _, x = rec
    d = _recording_dir(tmp_path, x, complete=False, frames=3 * N)
    rc, out, err = _run([d, *SMALL, "--json"], capsys)
    assert rc == 0 and len(out.splitlines()) == 3
    (line,) = err.strip().splitlines()
    assert "not closed" in line and f"the {3 * N} samples it flushed" in line


def test_sidecar_of_another_wav_is_not_used(rec, capsys, tmp_path):
    _, x = rec
    d = _recording_dir(tmp_path, x, [{"wav_sample": 700, "missing_samples": 160}])
    wavfile.write(d / "other.wav", FS, x.T)  # recording.json names audio.wav, not this file
    _one_line_error([d / "other.wav", *SMALL], capsys, "give --mics")


class _Reached(Exception):
    """Raised by the stubbed library call: every check before the work passed."""


def test_fuzz_arguments_give_no_traceback(rec, capsys, monkeypatch):
    """Random values for every option: an argparse error, a one-line CommandError or a
    call into the library (stubbed, so nothing compiles), never another exception."""
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    d, _ = rec

    def stop(*a, **k):
        raise _Reached

    monkeypatch.setattr(pipeline, "localize", stop)
    num = st.one_of(
        st.integers(-5, 5000).map(str),
        st.floats(-1e4, 1e6).map(repr),
        st.sampled_from(["", "abc", "1e400", "0x10", "nan", "-inf", "3,", ",", "1,2,3"]),
    )
    grid = st.one_of(num, st.tuples(num, num).map(lambda t: f"{t[0]},{t[1]}"))
    option = st.one_of(
        st.tuples(st.just("--frame"), num).map(list),
        st.tuples(st.just("--hop"), num).map(list),
        st.tuples(st.just("--band"), num, num).map(list),
        st.tuples(st.just("--grid"), grid).map(lambda t: [f"--grid={t[1]}"]),
        st.tuples(st.just("--field"), st.sampled_from(["near", "far", "x"])).map(list),
        st.tuples(st.just("--search"), st.sampled_from(["exhaustive", "coarse-to-fine"])).map(list),
        st.tuples(st.just("--method"), st.sampled_from(["fast", "exact", ""])).map(list),
    )

    @settings(max_examples=80, deadline=None, suppress_health_check=list(HealthCheck))
    @given(st.lists(option, max_size=4))
    def one(options):
        argv = [d / "a.wav", "--mics", d / "mics.json"] + [v for o in options for v in o]
        try:
            rc, _, err = _run(argv, capsys)
        except _Reached:
            capsys.readouterr()
            return
        assert rc == 2 and err.strip().splitlines()[-1].startswith("vinejax localize: error")

    one()


def test_long_frames_get_smaller_batches_with_the_same_estimates(rec, monkeypatch):
    from vinejax import grids

    _, x = rec
    sig = x[:, : 3 * N].astype(np.float32) / 32768
    kw = dict(grid=grids.near_grid_2d(1.6, 0.04, _circle().mean(0)), frame=N, hop=N)
    full = pipeline.localize(sig, _circle(), FS, **kw)
    monkeypatch.setattr(pipeline, "MAX_BATCH_SAMPLES", 2 * 4 * N)  # 2 frames a call, 1 padded
    small = pipeline.localize(sig, _circle(), FS, **kw)
    np.testing.assert_allclose(small.estimates, full.estimates, atol=1e-6)
    assert small.valid.tolist() == full.valid.tolist() == [True] * 3


def test_frame_shorter_than_the_arrays_delays_is_refused(rec, capsys):
    # the 0.6 m circle delays sound by up to 28 samples at 16 kHz either way: a 32-sample
    # frame would wrap the GCC lags (a silent wrong answer before)
    d, _ = rec
    argv = [d / "a.wav", "--mics", d / "mics.json", "--frame", "32", "--hop", "32"]
    line = _one_line_error(argv, capsys, "--frame 32 is too short for this array")
    assert "give --frame 64 or more" in line


def test_sidecar_constants_are_the_recorders():
    from vinejax.commands import localize
    from vinejax.hw import recorder

    assert localize.SIDECAR_NAME == recorder.SIDECAR_NAME
    assert localize.SIDECAR_FORMAT == recorder.SIDECAR_FORMAT


def _edge_floats(rng, n):
    """float32 values that stress rounding: ties at 4 and 6 decimals, signs, zeros,
    tiny and huge magnitudes, non-finite values, plus random ones."""
    ties = np.array([1.03125, -1.03125, 0.00005, -0.00005, 2.5e-5, 0.015625, 1.5, -0.5])
    special = [0.0, -0.0, np.nan, np.inf, -np.inf, 1e-30, -1e-30, 1e-45, 9.99995e10]
    special += [1.2e11, -3e38, 3.4e38, 12345.6789, 0.99995, -0.99995, 0.00004999]
    with np.errstate(invalid="ignore"):  # signalling NaNs among the random bit patterns
        bits = np.frombuffer(rng.bytes(4 * n), np.float32).astype(np.float64)
    rand = np.concatenate(
        [
            rng.standard_normal(n),
            rng.uniform(-2, 2, n),
            rng.uniform(0, 16, n),
            np.round(rng.uniform(-3, 3, n), 4) + rng.choice([-5e-5, 5e-5, 0.0], n),
            bits,  # any float32 bit pattern
            rng.uniform(-2e-4, 2e-4, n),  # exponents in repr at 6 digits
        ]
    )
    return np.concatenate([ties, special, rand]).astype(np.float32)


def test_json_numbers_are_json_dumps_of_round():
    from vinejax.commands.localize import json_numbers

    rng = np.random.default_rng(3)
    x = _edge_floats(rng, 20_000)
    for digits in (0, 3, 4, 6):
        want = [json.dumps(round(float(v), digits)) for v in x]
        assert json_numbers(x, digits) == want, digits
    y = rng.standard_normal(500)  # float64: the one-by-one path
    assert json_numbers(y, 4) == [json.dumps(round(float(v), 4)) for v in y]
    assert json_numbers(x[:12].reshape(3, 4), 4) == json_numbers(x[:12], 4)  # C order


def _fake_result(rng, n, dim, *, far, gaps):
    est = rng.standard_normal((n, dim)).astype(np.float32)
    if far:
        est /= np.linalg.norm(est, axis=1, keepdims=True)
    if not far:
        k = min(n, 20)
        est[:k] = np.resize(_edge_floats(rng, 0), (k, dim))
    valid = rng.random(n) > 0.2
    reasons = ["ok" if v else 'the frame holds NaN or inf "samples" \u00b5' for v in valid]
    gap = rng.integers(0, 3, n) * (rng.random(n) > 0.7) if gaps else None
    times = np.arange(n) * 2048 / 44100.0 + (1e-7 * rng.random() if gaps else 0.0)
    power = np.concatenate([_edge_floats(rng, 0), rng.uniform(0, 10, n)])[:n]
    return pipeline.LocalizationResult(
        estimates=est,
        times=times,
        power=power.astype(np.float32),
        valid=valid,
        reasons=reasons,
        field="far" if far else "near",
        grid=np.zeros((2, dim), np.float32),
        gap_samples=gap,
    )


@pytest.mark.parametrize(
    "dim,far,gaps,scored",
    [
        (2, False, False, False),
        (3, False, True, True),
        (2, True, True, False),
        (3, True, False, True),
    ],
)
def test_json_rows_are_the_bytes_of_json_dumps(dim, far, gaps, scored):
    """--json output byte for byte: the fast rows against json.dumps of each frame's dict."""
    from vinejax.commands.localize import frame_record, json_rows

    rng = np.random.default_rng(dim + 2 * far + 4 * gaps)
    n = 3000
    res = _fake_result(rng, n, dim, far=far, gaps=gaps)
    scores = detected = None
    if scored:
        scores = rng.standard_normal(n).astype(np.float32)
        scores[:5] = [np.nan, np.inf, -np.inf, 0.00005, -0.0]
        detected = rng.random(n) > 0.5
    want = [json.dumps(frame_record(res, i, far, dim, scores, detected)) + "\n" for i in range(n)]
    assert json_rows(res, far, dim, scores, detected) == want


def test_json_output_is_written_in_blocks(monkeypatch, capsys):
    from vinejax.commands import localize

    res = _fake_result(np.random.default_rng(9), 10, 2, far=False, gaps=False)
    monkeypatch.setattr(localize, "JSON_WRITE_ROWS", 3)  # 4 writes, the last one partial
    args = build_parser("localize").parse_args(["localize", "x.wav", "--json"])
    localize.print_frames(res, args, 2)
    out = capsys.readouterr().out
    assert out == "".join(localize.json_rows(res, False, 2))
    assert len(out.splitlines()) == 10


def test_the_wav_file_is_closed_on_success_and_on_error(rec, capsys):
    import gc
    import warnings

    d, _ = rec
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        ok = [d / "a.wav", "--mics", d / "mics.json", *SMALL, "--json"]
        assert _run(ok, capsys)[0] == 0
        bad = [d / "a.wav", "--mics", d / "mics.json", *SMALL, "--band", "9000", "9500"]
        assert _run(bad, capsys)[0] == 2  # refused after the WAV was opened
        gc.collect()
    assert not [w for w in seen if issubclass(w.category, ResourceWarning)]
