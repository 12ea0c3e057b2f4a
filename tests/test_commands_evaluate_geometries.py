"""`vinejax evaluate-geometries` end to end (in-process: cli.main).

Compilation is the cost: the plain table is computed once (module fixture) and the
text-table run reuses its compiled evaluation (same shapes)."""

import json

import numpy as np
import pytest

from vinejax import geometry
from vinejax.cli import main

SMALL = ["--n-near", "6", "--n-far", "3", "--grid-extent", "2.0", "--grid-resolution", "0.1"]


def _run(capsys, argv):
    rc = main(["evaluate-geometries", *argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    d = tmp_path_factory.mktemp("eg")
    mics = geometry.preset("circle", n_mics=4).positions()
    (d / "mine.json").write_text(json.dumps({"mics": np.asarray(mics).tolist()}))
    # repeated flags add up; both forms (--preset A --preset B, --preset A B) work
    argv = ["--preset", "linear", "--preset", "circle", "--mics", str(d / "mine.json")]
    return d, [*argv, "--n-mics", "4", *SMALL]


@pytest.fixture(scope="module")
def plain(setup):
    _, argv = setup
    rc = main(["evaluate-geometries", *argv, "--json"])
    assert rc == 0
    return argv


def test_presets_and_files_in_one_table(setup, plain, capsys):
    d, argv = setup
    rc, out, _ = _run(capsys, [*argv, "--json"])
    assert rc == 0
    rows = {r["geometry"]: r for r in json.loads(out)}
    assert set(rows) == {"linear", "circle", str(d / "mine.json")}
    for r in rows.values():
        assert r["n_mics"] == 4 and r["near_n"] == 6 and r["far_n"] == 3
        assert np.isfinite(r["near_mean"]) and r["near_mean"] >= 0
    # the same array as a preset and as a file: the same errors (same scenarios, same engine)
    assert rows["circle"]["near_mean"] == pytest.approx(rows[str(d / "mine.json")]["near_mean"])
    assert rows["circle"]["far_mean"] < rows["linear"]["far_mean"]  # no mirror ambiguity
    rc, text, _ = _run(capsys, argv)
    assert rc == 0 and "near_mean" in text and "linear" in text and "circle" in text


def test_devices_one_equals_plain_call(plain, capsys):
    rc0, base, _ = _run(capsys, [*plain, "--json"])
    rc1, sharded, _ = _run(capsys, [*plain, "--json", "--devices", "1"])
    assert rc0 == rc1 == 0 and json.loads(base) == json.loads(sharded)


@pytest.mark.parametrize(
    "argv,msg",
    [
        ([], "give at least one geometry"),
        (["--preset", "circle", "--devices", "0"], "--devices: devices must be a positive"),
        (["--preset", "circle", "--devices", "64"], "JAX sees"),
        (["--mics", "missing.json"], "missing.json"),
        (["--preset", "no-such-shape"], "no-such-shape"),
    ],
)
def test_bad_input_is_one_line(capsys, argv, msg):
    import jax

    jax.devices()  # JAX started (as after any earlier test): 64 devices cannot be created now
    rc, out, err = _run(capsys, [*argv, *SMALL])
    assert rc == 2 and msg in err and "Traceback" not in err and len(err.splitlines()) == 1


# --- issue 16: every numeric option validated before any work, help shows the defaults


@pytest.mark.parametrize(
    "argv,msg",
    [
        (["--preset", "circle", "--n-mics", "0"], "argument --n-mics"),
        (["--preset", "circle", "--n-mics", "1"], "argument --n-mics"),
        (["--preset", "circle", "--n-mics", "five"], "argument --n-mics"),
        (["--preset", "circle", "--n-near", "-1"], "argument --n-near"),
        (["--preset", "circle", "--n-far", "-3"], "argument --n-far"),
        (["--preset", "circle", "--n-near", "10000000"], "argument --n-near"),
        (["--preset", "circle", "--distance", "0", "1"], "argument --distance"),
        (["--preset", "circle", "--distance", "nan", "1"], "argument --distance"),
        (["--preset", "circle", "--azimuth", "inf", "1"], "argument --azimuth"),
        (["--preset", "circle", "--snr", "x", "1"], "argument --snr"),
        (["--preset", "circle", "--mic-sigma", "-0.1"], "argument --mic-sigma"),
        (["--preset", "circle", "--stages", "1"], "argument --stages"),
        (["--preset", "circle", "--grid-extent", "0"], "argument --grid-extent"),
        (["--preset", "circle", "--grid-resolution", "-1"], "argument --grid-resolution"),
        (["--preset", "circle", "--seed", "-1"], "argument --seed"),
        (["--preset", "circle", "--noise", "pink"], "argument --noise"),
    ],
)
def test_bad_numbers_are_argparse_errors(capsys, argv, msg):
    with pytest.raises(SystemExit) as exc:
        main(["evaluate-geometries", *argv])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and msg in err and "Traceback" not in err
    assert err.strip().splitlines()[-1].startswith("vinejax evaluate-geometries: error:")


@pytest.fixture
def bad_files(tmp_path):
    (tmp_path / "same.json").write_text(json.dumps({"mics": [[0, 0], [0, 0], [0, 0]]}))
    (tmp_path / "dup.json").write_text(json.dumps([[0, 0], [0.5, 0], [0.5, 0], [0, 0.4]]))
    (tmp_path / "four.json").write_text(json.dumps([[0, 0], [0.5, 0], [0.2, 0.3], [0, 0.4]]))
    (tmp_path / "three.json").write_text(json.dumps([[0, 0], [0.5, 0], [0.2, 0.3]]))
    (tmp_path / "tilted.json").write_text(json.dumps([[0, 0, 0], [0.5, 0, 0.2], [0, 0.4, 0]]))
    return tmp_path


@pytest.mark.parametrize(
    "argv,msg",
    [
        (["--preset", "circle", "--n-near", "0", "--n-far", "0"], "both 0"),
        (["--preset", "circle", "--distance", "1", "0.5"], "--distance MIN MAX"),
        (["--preset", "circle", "--azimuth", "90", "-90"], "--azimuth MIN MAX"),
        (["--preset", "circle", "--snr", "20", "10"], "--snr MIN MAX"),
        (["--preset", "circle", "--placement", "roof"], "--placement 'roof'"),
        (["--preset", "circle", "--grid-resolution", "0.001"], "coarser --grid-resolution"),
        (["--preset", "circle", "--stages", "9"], "--stages 9"),
        (["--mics", "{d}/same.json"], "same.json"),
        (["--mics", "{d}/dup.json"], "dup.json"),
        (["--mics", "{d}/tilted.json"], "one horizontal plane"),
        (["--mics", "{d}/four.json", "{d}/three.json"], "same microphone count"),
        (["--mics", "{d}/four.json", "--n-mics", "5", "--preset", "circle"], "--n-mics 5"),
    ],
)
def test_bad_combinations_are_one_line(capsys, bad_files, argv, msg):
    argv = [a.format(d=bad_files) for a in argv]
    rc, out, err = _run(capsys, argv)
    assert rc == 2 and msg in err and "Traceback" not in err and len(err.splitlines()) == 1


def test_bad_input_exits_before_jax(capsys):
    import subprocess
    import sys

    code = (
        "import sys\n"
        "from vinejax.cli import main\n"
        "rc = main(['evaluate-geometries', '--preset', 'circle', '--grid-resolution', '0.001'])\n"
        "assert 'jax' not in sys.modules, 'jax imported'\n"
        "sys.exit(rc)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert res.returncode == 2, res.stderr
    assert "coarser --grid-resolution" in res.stderr


def test_help_shows_every_default(capsys):
    with pytest.raises(SystemExit):
        main(["evaluate-geometries", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for opt in ("--n-mics", "--n-near", "--n-far", "--distance", "--azimuth", "--snr", "--noise"):
        assert opt in text
    for default in (
        "(default: that of the first --mics file, else 5)",
        "(default wall)",
        "(default 200)",
        "(default 0)",
        "(default 0.5 1.0)",
        "(default -180 180)",
        "(default 13 13)",
        "(default diffuse)",
        "(default 3)",
        "(default 0.05)",
    ):
        assert default in text, default
