"""vinejax.commands.argtypes: the argparse types and early output checks every command uses."""

import argparse
import os

import pytest

from vinejax.cli import CommandError
from vinejax.commands import argtypes as A


@pytest.mark.parametrize(
    "parse, text, value",
    [
        (A.positive_int, "3", 3),
        (A.nonnegative_int, "0", 0),
        (A.int_range(2, 5), "5", 5),
        (A.positive_float, "1e-9", 1e-9),
        (A.nonnegative_float, "0", 0.0),
        (A.finite_float, "-2.5", -2.5),
        (A.float_range(0.0, 1.0), "1", 1.0),
        (A.port, "0", 0),
        (A.port, "65535", 65535),
    ],
)
def test_accepts(parse, text, value):
    assert parse(text) == value


@pytest.mark.parametrize(
    "parse, text, match",
    [
        (A.positive_int, "0", ">= 1"),
        (A.positive_int, "-1", ">= 1"),
        (A.positive_int, "1.5", "expected an integer"),
        (A.positive_int, "abc", "expected an integer"),
        (A.nonnegative_int, "-1", ">= 0"),
        (A.int_range(2, 5), "6", r"\[2, 5\]"),
        (A.int_range(None, 5), "6", "<= 5"),
        (A.positive_float, "0", r"\(0, inf\]"),
        (A.positive_float, "nan", "finite"),
        (A.positive_float, "inf", "finite"),
        (A.finite_float, "-inf", "finite"),
        (A.finite_float, "", "expected a number"),
        (A.float_range(0.0, 1.0), "1.01", r"\[0, 1\]"),
        (A.port, "99999", r"\[0, 65535\]"),
        (A.port, "-1", r"\[0, 65535\]"),
    ],
)
def test_refuses_with_the_range(parse, text, match):
    with pytest.raises(argparse.ArgumentTypeError, match=match):
        parse(text)


def test_argparse_turns_it_into_one_line_and_exit_2(capsys):
    p = argparse.ArgumentParser(prog="vinejax x")
    p.add_argument("--frame", type=A.positive_int)
    with pytest.raises(SystemExit) as exc:
        p.parse_args(["--frame", "0"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err == "vinejax x: error: argument --frame: must be an integer >= 1, got 0"


def test_check_writable(tmp_path):
    f = tmp_path / "a.txt"
    f.write_text("x")
    A.check_writable(str(tmp_path / "new" / "deeper"), "--out", directory=True)
    A.check_writable(str(tmp_path), "--out", directory=True)  # an existing folder is fine
    A.check_writable(str(tmp_path / "b.json"), "--out")
    assert sorted(os.listdir(tmp_path)) == ["a.txt"]  # the probe leaves nothing behind
    cases = [
        (str(f), True, "exists and is a file"),
        (str(tmp_path), False, "is a folder"),
        (str(f / "under"), True, "is a file, not a folder"),
        ("/proc/vinejax/out", True, "cannot write under /proc"),
        ("/tmp/a\x00b", True, "NUL byte"),
    ]
    for path, directory, match in cases:
        with pytest.raises(CommandError, match=match):
            A.check_writable(path, "--out", directory=directory)
