"""CLI: ``emulate`` prints a port that ``record --port`` reads; ``live --emulate --text``
localizes; ``evaluate`` segments by eversion events and scores against mocap ground truth."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vinejax.cli import main
from vinejax.hw import protocol as P
from vinejax.hw.recorder import Recorder, read_recording

FS = 44100
ROOT = Path(__file__).resolve().parents[1]
AZ = np.deg2rad(72.0 * np.arange(5))
MICS = 0.33 * np.stack([np.cos(AZ), np.sin(AZ)], axis=1)  # the paper's circle
SRC = np.array([0.25, 0.433])

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="pty/POSIX only")


@pytest.fixture(scope="module")
def mics_file(tmp_path_factory):
    f = tmp_path_factory.mktemp("geo") / "mics.json"
    f.write_text(json.dumps({"mics": MICS.tolist()}))
    return f


def test_emulate_prints_port_that_record_reads(tmp_path, mics_file):
    proc = subprocess.Popen(
        [sys.executable, "-m", "vinejax.cli", "emulate", "--mics", str(mics_file)]
        + ["--loop-seconds", "0.5", "--seconds", "30", "--format", "s32", "--noise", "white"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        port = proc.stdout.readline().strip()
        assert port.endswith("ttyVINEJAX0"), proc.stderr.read()
        out = tmp_path / "rec"
        assert main(["record", "--port", port, "--seconds", "1.0", "--out", str(out)]) == 0
    finally:
        proc.terminate()
        proc.wait(10)
    r = read_recording(out)
    assert r.meta["complete"] and r.meta["sample_format"] == "S32" and r.n_channels == 5
    assert 0.8 * FS < r.signals.shape[1] <= 1.1 * FS and r.meta["gaps"] == []
    assert r.meta["device_info"]["mics"] == MICS.tolist()
    assert main(["record", "--port", port, "--out", str(out)]) == 2  # existing recording


def test_live_emulate_text(capsys, mics_file):
    rc = main(
        ["live", "--emulate", "--text", "--mics", str(mics_file), "--seconds", "1.5"]
        + ["--source", *map(str, SRC), "--loop-seconds", "0.5", "--snr", "20", "--noise", "white"]
    )
    assert rc == 0
    cap = capsys.readouterr()
    lines = [ln for ln in cap.out.splitlines() if ln.startswith("t=")]
    assert len(lines) >= 10
    est = np.array([[float(v) for v in ln.split("(")[1].split(")")[0].split(",")] for ln in lines])
    assert np.median(np.linalg.norm(est - SRC, axis=1)) < 0.1
    assert "0 dropped" in cap.err


def test_evaluate_stages_against_mocap(tmp_path):
    import jax

    from vinejax.simulate import simulate_signals

    n = 4 * 4 * 2048  # four stages of four frames
    x = np.asarray(
        simulate_signals(jax.random.PRNGKey(1), MICS, SRC, FS, n, snr_db=20.0, noise="white")
    )
    x = x / np.abs(x).max() * 0.5
    rec = Recorder(tmp_path / "demo")
    for k in range(n // 128):
        blk = x[:, 128 * k : 128 * (k + 1)].T
        rec.write_packet(P.PacketParser().feed(P.encode_audio(blk, seq=k, sample_index=128 * k))[0])
    rec.close()
    # eversion: mics 0 and 1 out at the start, then 2, 3, 4 every 4 frames
    ev = tmp_path / "events.csv"
    ev.write_text("mic,time_s\n" + "\n".join(f"{m},{t}" for m, t in [(1, 0), (2, 8192 / FS),
                  (3, 2 * 8192 / FS), (4, 3 * 8192 / FS)]))  # fmt: skip
    # the recorder's host clock is not the sample clock: place events by WAV sample
    meta = json.loads((tmp_path / "demo" / "recording.json").read_text())
    meta["segments"][0]["time_s"] = 0.0
    (tmp_path / "demo" / "recording.json").write_text(json.dumps(meta))
    cap = tmp_path / "mocap.csv"
    rows = ["frame,marker,x,y,z"] + [
        f"{f},{name},{1000 * p[0]:.3f},{1000 * p[1]:.3f},100"
        for f in range(3)
        for name, p in [*((f"mic{i}", m) for i, m in enumerate(MICS)), ("spk", SRC)]
    ]
    cap.write_text("\n".join(rows) + "\n")
    rc = main(
        ["evaluate", str(tmp_path / "demo"), "--events", str(ev), "--initial-mics", "0"]
        + ["--mocap", str(cap), "--mic-markers", ",".join(f"mic{i}" for i in range(5))]
        + ["--source-marker", "spk", "--units", "mm", "--resolution", "0.1"]
    )
    assert rc == 0
    res = json.loads((tmp_path / "demo" / "evaluation.json").read_text())
    assert res["ground_truth"] == "mocap" and res["grid_points"] == 900
    st = res["stages"]
    assert [s["mics"] for s in st] == [[0, 1], [0, 1, 2], [0, 1, 2, 3], [0, 1, 2, 3, 4]]
    assert [s["n"] for s in st] == [4, 4, 4, 4]
    assert st[-1]["mean"] < 0.1 and st[-1]["unit"] == "m"
    assert (tmp_path / "demo" / "evaluation.png").stat().st_size > 10_000
    # missing ground truth is a one-line user error
    assert main(["evaluate", str(tmp_path / "demo"), "--no-plot"]) == 2
