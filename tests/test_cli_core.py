"""`vinejax localize` and `vinejax demo` end to end (subprocess-free: cli.main)."""

import json

import numpy as np
import pytest
from _refsim import anechoic_frames
from scipy.io import wavfile

from vinejax.cli import main

FS = 16000


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    d = tmp_path_factory.mktemp("rec")
    rng = np.random.default_rng(0)
    a = np.arange(4) * np.pi / 2
    mics = np.stack([0.3 * np.cos(a), 0.3 * np.sin(a)], -1)
    src = np.array([0.4, -0.2])
    x = np.concatenate(list(anechoic_frames(rng, mics, src, FS, 4, 1024, snr_db=30)), -1)
    x = 0.5 * x / np.abs(x).max()
    (d / "mics.json").write_text(json.dumps({"mics": mics.tolist()}))
    (d / "mics_list.json").write_text(json.dumps(mics.tolist()))
    wavfile.write(d / "i16.wav", FS, (x.T * 32767).astype(np.int16))
    wavfile.write(d / "f32.wav", FS, x.T.astype(np.float32))
    wavfile.write(d / "u8.wav", FS, (x.T * 127 + 128).astype(np.uint8))
    wavfile.write(d / "3ch.wav", FS, (x[:3].T * 32767).astype(np.int16))
    (d / "bad.json").write_text("{not json")
    (d / "junk.wav").write_bytes(b"RIFF1234WAVEjunk")
    return d, src


@pytest.mark.parametrize("wav", ["i16.wav", "f32.wav", "u8.wav"])
def test_localize_json_output(recording, wav, capsys):
    d, src = recording
    rc = main(
        [
            "localize",
            str(d / wav),
            "--mics",
            str(d / "mics.json"),
            "--frame",
            "1024",
            "--hop",
            "1024",
            "--grid",
            "1.6,0.02",
            "--json",
        ]
    )
    assert rc == 0
    recs = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [r["frame"] for r in recs] == [0, 1, 2, 3]
    for r in recs:
        assert r["valid"] and set(r) >= {"frame", "t", "power", "position"}
        assert np.linalg.norm(np.array(r["position"]) - src) < 0.05


def test_localize_far_table(recording, capsys):
    d, src = recording
    rc = main(
        [
            "localize",
            str(d / "i16.wav"),
            "--mics",
            str(d / "mics_list.json"),
            "--field",
            "far",
            "--frame",
            "1024",
            "--hop",
            "1024",
        ]
    )
    assert rc == 0
    lines = capsys.readouterr().out.splitlines()
    assert "azimuth_deg" in lines[0] and len(lines) == 5
    az = float(lines[1].split()[-1])
    assert abs(az - np.degrees(np.arctan2(src[1], src[0]))) < 10


@pytest.mark.parametrize(
    "argv,msg",
    [
        (["3ch.wav", "mics.json"], "has 3 channels but"),
        (["i16.wav", "bad.json"], "cannot read microphone positions"),
        (["junk.wav", "mics.json"], "cannot read"),
        (["missing.wav", "mics.json"], "no such file"),
    ],
)
def test_localize_errors_are_one_line(recording, capsys, argv, msg):
    d, _ = recording
    rc = main(["localize", str(d / argv[0]), "--mics", str(d / argv[1])])
    err = capsys.readouterr().err
    assert rc == 2 and msg in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_demo_runs_and_writes_png(tmp_path, capsys):
    out = tmp_path / "demo.png"
    assert main(["demo", "--frames", "2", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "0.5 m" in text and "2.0 m" in text
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_localize_3d_with_coarse_to_fine_search(tmp_path, capsys, monkeypatch):
    from vinejax import pipeline

    seen, real = [], pipeline.localize
    monkeypatch.setattr(
        pipeline, "localize", lambda *a, **k: seen.append(k.get("search")) or real(*a, **k)
    )
    rng = np.random.default_rng(5)
    mics = rng.uniform(-0.3, 0.3, (6, 3))
    src = np.array([0.3, -0.15, 0.1])
    x = np.concatenate(list(anechoic_frames(rng, mics, src, FS, 3, 512, snr_db=30)), -1)
    wavfile.write(tmp_path / "r.wav", FS, (0.5 * x.T / np.abs(x).max() * 32767).astype(np.int16))
    (tmp_path / "m.json").write_text(json.dumps((mics - 0.0).tolist()))
    base = [str(tmp_path / "r.wav"), "--mics", str(tmp_path / "m.json"), "--frame", "512"]
    base += ["--hop", "512", "--grid", "0.8,0.04", "--json"]
    out = {}
    for search in ("exhaustive", "coarse-to-fine"):
        assert main(["localize", *base, "--search", search]) == 0
        out[search] = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert seen == ["exhaustive", "coarse-to-fine"]  # the option reaches the library
    for a, b in zip(out["exhaustive"], out["coarse-to-fine"], strict=True):
        assert a["valid"] and b["valid"] and len(b["position"]) == 3
        assert np.max(np.abs(np.subtract(a["position"], b["position"]))) <= 0.04 + 1e-4
        assert np.linalg.norm(np.subtract(b["position"], src)) < 0.08


def test_localize_in_a_fresh_process_with_fast_compilation(recording, monkeypatch):
    """The CLI sets an XLA:CPU compile option before JAX loads; it must be one XLA
    knows (XLA aborts on unknown flags) and give the same estimates."""
    import os
    import subprocess
    import sys

    from vinejax import cli

    d, _ = recording
    argv = [str(d / "i16.wav"), "--mics", str(d / "mics.json"), "--json"]
    env = {**os.environ, "VINEJAX_COMPILATION_CACHE": "0"}
    env.pop("XLA_FLAGS", None)
    runs = {}
    for fast in ("1", "0"):
        code = (
            "import os, sys; from vinejax import cli; rc = cli.main(sys.argv[1:]);"
            " print('FLAGS', os.environ.get('XLA_FLAGS', ''), file=sys.stderr); sys.exit(rc)"
        )
        p = subprocess.run(
            [sys.executable, "-c", code, "localize", *argv],
            env={**env, "VINEJAX_FAST_COMPILE": fast},
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert p.returncode == 0, p.stderr[-2000:]
        runs[fast] = ([json.loads(line) for line in p.stdout.splitlines()], p.stderr)
    assert runs["1"][0] == runs["0"][0] and len(runs["1"][0]) == 2  # 4096 samples, hop 2048
    assert ("--xla_cpu_use_fusion_emitters=false" in runs["1"][1]) == (
        __import__("importlib.metadata").metadata.version("jaxlib").startswith("0.10.")
    )
    assert "fusion_emitters" not in runs["0"][1]
    # in a process that already imported JAX the option cannot apply any more
    import jax  # noqa: F401

    monkeypatch.delenv("XLA_FLAGS", raising=False)
    assert cli.prefer_fast_compilation() is False


def test_every_option_of_every_command_has_help_with_its_default():
    """`vinejax CMD --help` explains every option and names its default (issue 16)."""
    import argparse

    from vinejax.cli import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    missing = []
    for name, parser in sub.choices.items():
        for a in parser._actions:
            if isinstance(a, argparse._HelpAction):
                continue
            text = a.help % {**vars(a), "prog": name} if a.help and "%(" in a.help else a.help
            if not text:
                missing.append(f"{name} {a.option_strings or a.dest}: no help")
                continue
            d = a.default
            if not a.option_strings or d in (None, False, argparse.SUPPRESS) or d == []:
                continue
            shown = {str(d)}
            if isinstance(d, int | float) and not isinstance(d, bool):
                shown.add(f"{d:g}")
            if isinstance(d, list | tuple):
                shown |= {" ".join(map(str, d)), " ".join(f"{v:g}" for v in d)}
            if not any(s in text for s in shown) and "default" not in text.lower():
                missing.append(f"{name} {a.option_strings}: default {d!r} not shown")
    assert not missing, "\n".join(missing)


_SPY = (
    "import sys; from vinejax import cli, localizer_cache as lc; seen = []; real ="
    " lc.cached_compile\n"
    "def spy(*a, **k):\n    r = real(*a, **k); seen.append(r[1]); return r\n"
    "lc.cached_compile = spy; rc = cli.main(sys.argv[1:])\n"
    "bad = [m for m in ('matplotlib', 'scipy', 'optax', 'pyroomacoustics') if m in sys.modules]\n"
    "print('HOW', *seen, 'BAD', *bad, file=sys.stderr); sys.exit(rc)"
)


def test_localize_warm_start_loads_the_localizer_and_imports_only_what_it_needs(
    recording, tmp_path
):
    """Issue 14: a second run of one configuration loads the compiled localizer (no
    tracing, no compiling) and gives the same output; neither run imports matplotlib,
    SciPy, optax or pyroomacoustics."""
    import os
    import subprocess
    import sys

    d, _ = recording
    argv = ["localize", str(d / "i16.wav"), "--mics", str(d / "mics.json"), "--json"]
    env = {**os.environ, "VINEJAX_CACHE_DIR": str(tmp_path / "cache")}
    for k in ("VINEJAX_COMPILATION_CACHE", "VINEJAX_LOCALIZER_CACHE", "JAX_COMPILATION_CACHE_DIR"):
        env.pop(k, None)
    runs = []
    for _ in range(2):
        p = subprocess.run(
            [sys.executable, "-c", _SPY, *argv],
            env=env,
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert p.returncode == 0, p.stderr[-2000:]
        runs.append((p.stdout, p.stderr.strip().splitlines()[-1]))
    assert runs[0][1] == "HOW stored BAD" and runs[1][1] == "HOW loaded BAD", runs
    assert runs[0][0] == runs[1][0] and len(runs[0][0].splitlines()) == 2
    assert (tmp_path / "cache" / "jax").is_dir()  # JAX's persistent cache beside it


def test_localize_with_an_unwritable_cache_works_and_says_so_once(
    recording, tmp_path, monkeypatch, capsys
):
    import errno
    import os

    from vinejax import localizer_cache, pipeline

    d, _ = recording
    argv = ["localize", str(d / "i16.wav"), "--mics", str(d / "mics.json"), "--json"]
    monkeypatch.setenv("VINEJAX_COMPILATION_CACHE", "0")
    assert main(argv) == 0
    want = capsys.readouterr().out
    monkeypatch.delenv("VINEJAX_COMPILATION_CACHE")
    monkeypatch.setenv("VINEJAX_CACHE_DIR", str(tmp_path))

    def read_only(*a, **k):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS))

    monkeypatch.setattr(localizer_cache.tempfile, "mkstemp", read_only)
    pipeline.clear_compiled()  # compile now, as a new process would
    assert main(argv) == 0  # the command works and names the folder once
    got = capsys.readouterr()
    assert got.out == want
    (line,) = got.err.splitlines()
    assert line.startswith("vinejax localize: warning: cannot write the localizer cache")
    assert "Read-only file system" in line and "VINEJAX_CACHE_DIR" in line
    localizer_cache.reset_warnings()


def test_long_recordings_keep_xla_fusion(tmp_path):
    """Issue 14: the fast-compile XLA option is only for recordings of up to
    pipeline.SCAN_FRAMES frames (compile-dominated), judged from the WAV header."""
    from vinejax import pipeline
    from vinejax.commands import localize

    assert localize.LONG_FRAMES == pipeline.SCAN_FRAMES
    wavfile.write(tmp_path / "a.wav", FS, np.zeros(9000, np.int16))
    assert localize.long_recording(str(tmp_path / "a.wav"), 4, 1)  # 8997 frames
    assert not localize.long_recording(str(tmp_path / "a.wav"), 2048, 2048)
    assert not localize.long_recording(str(tmp_path / "missing.wav"), 4, 1)
    assert not localize.long_recording(str(tmp_path), 4, 1)  # a folder without a sidecar


def test_the_program_exits_with_mains_status_and_output(recording, capsys):
    """`python -m vinejax` runs through ``cli.entry`` (main, then ``gc.freeze()`` and exit):
    the same rows as ``main`` in-process, exit 0; a refusal exits 2 with its one line."""
    import subprocess
    import sys

    d, _ = recording
    argv = ["localize", str(d / "i16.wav"), "--mics", str(d / "mics.json"), "--json"]
    assert main(argv) == 0
    inproc = capsys.readouterr().out
    p = subprocess.run(
        [sys.executable, "-m", "vinejax", *argv], capture_output=True, text=True, timeout=300
    )
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stdout == inproc and len(p.stdout.splitlines()) == 2
    bad = subprocess.run(
        [sys.executable, "-m", "vinejax", "localize", str(d / "i16.wav"), "--mics", "nope.json"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert bad.returncode == 2 and bad.stdout == ""
    assert bad.stderr.startswith("vinejax localize: error:") and bad.stderr.count("\n") == 1
