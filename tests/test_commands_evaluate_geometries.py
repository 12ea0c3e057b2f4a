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
    rc, out, err = _run(capsys, [*argv, *SMALL])
    assert rc == 2 and msg in err and "Traceback" not in err and len(err.splitlines()) == 1
