"""`vinejax demo` bad input: one-line errors before the simulation starts (issue 16)."""

import pytest

from vinejax.cli import main


@pytest.mark.parametrize(
    "argv, match",
    [
        (["--out", "/proc/vinejax/demo.png"], "--out /proc/vinejax/demo.png: cannot write"),
        (["--out", "demo.txt"], "matplotlib cannot save .txt"),
        (["--out", "demo"], "has no extension"),
        (["--frames", "0"], "argument --frames"),
        (["--frames", "100000"], "argument --frames"),
        (["--snr", "nan"], "argument --snr"),
        (["--azimuth", "inf"], "argument --azimuth"),
        (["--seed", "-1"], "argument --seed"),
    ],
)
def test_demo_bad_input_is_one_line(argv, match, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    try:
        rc = main(["demo", *argv])
    except SystemExit as exc:
        rc = exc.code
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and match in err[-1] and err[-1].startswith("vinejax demo: error:"), err
    assert "Traceback" not in "\n".join(err) and not list(tmp_path.iterdir())
