"""Fuzz every subcommand's command line: bad input never gets a traceback or a hang.

For each subcommand the option names come from the real parser (``build_parser``). Each
example draws a few options with values from a mix of negative, zero and huge numbers, nan,
inf, garbage and empty strings, missing paths, a directory, an existing file and degenerate
microphone files, and always adds one value that is invalid for its option (a garbage
number, a choice that does not exist, a missing input file, an unwritable output). So every
example must be refused quickly, before any work, with exit status 2 and a one-line
``vinejax CMD: error: ...``; an exception escaping ``main`` (a traceback), another status,
or a run past the per-example budget (a validation that comes after the work) fails.

Bounded: examples are derandomized (the same ones every run), few per command, and each
runs under a SIGALRM budget that interrupts a command that starts working instead of
refusing.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import re
import signal
import sys
import time
import traceback
import warnings
import wave

import numpy as np
import pytest

pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, Phase, example, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from vinejax.cli import build_parser, main  # noqa: E402
from vinejax.hw import protocol as P  # noqa: E402
from vinejax.hw.recorder import Recorder  # noqa: E402

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="SIGALRM budget is POSIX only")

#: seconds an example may take before it counts as a hang (it should be refused in well
#: under a second; a JAX import on a loaded machine takes a few)
BUDGET_S = 15.0
#: a refusal slower than this is reported as a warning (timing alone is no failure here)
SLOW_S = 5.0
#: a longer hunt: VINEJAX_FUZZ_EXAMPLES=500 VINEJAX_FUZZ_RANDOM=1 pytest tests/test_cli_fuzz.py
EXAMPLES_PER_COMMAND = int(os.environ.get("VINEJAX_FUZZ_EXAMPLES", "30"))
RANDOM = os.environ.get("VINEJAX_FUZZ_RANDOM", "") not in ("", "0")
VERBOSE = os.environ.get("VINEJAX_FUZZ_VERBOSE", "") not in ("", "0")

NUMBERS = [
    "0", "-1", "-5", "1", "2", "3", "0.5", "1e-9", "99999", "100000", "1e30",
    "nan", "inf", "-inf", "abc", "", "1,2", "0x10",
]  # fmt: skip
GARBAGE_NUMBERS = ["abc", "", "1,2", "one", "0x1z", "nan%"]
PLAUSIBLE_NUMBERS = ["1", "2", "3", "0.5", "0.3", "10", "20"]
EXPERIMENTS = ["demo", "distance", "config-ff"]  # real names of `vinejax reproduce`


class Paths:
    """Files the examples point at, in one folder made for the module."""

    def __init__(self, base):
        self.base = base
        self.missing = str(base / "missing" / "nothing.json")
        self.adir = str(base / "adir")
        self.afile = str(base / "afile.txt")
        self.coincident = str(base / "coincident.json")
        self.one_point = str(base / "one_point.json")
        self.bad_wav = str(base / "bad.wav")
        self.unwritable = "/proc/vinejax-fuzz/out"  # /proc refuses new entries, even to root
        os.makedirs(self.adir)
        (base / "afile.txt").write_text("not json, not toml, not csv\x00\xff")
        (base / "coincident.json").write_text(json.dumps([[0, 0], [0.3, 0], [0.3, 0]]))
        (base / "one_point.json").write_text(json.dumps({"mics": [[0, 0]] * 5}))
        (base / "bad.wav").write_bytes(b"RIFF\x24\x00\x00\x00WAVEfmt garbage")
        # valid inputs, so that an example gets past the first checks to the later ones
        az = np.deg2rad(72.0 * np.arange(5))
        mics = 0.33 * np.stack([np.cos(az), np.sin(az)], axis=1)  # the paper's circle
        self.good_mics = str(base / "mics.json")
        (base / "mics.json").write_text(json.dumps({"mics": mics.tolist()}))
        noise = np.random.default_rng(0).uniform(-0.3, 0.3, (4 * 2048, 5))
        self.good_wav = str(base / "good.wav")
        with wave.open(self.good_wav, "wb") as w:
            w.setnchannels(5)
            w.setsampwidth(2)
            w.setframerate(44100)
            w.writeframes((noise * 32767).astype("<i2").tobytes())
        self.recording = str(base / "rec")
        rec = Recorder(self.recording)
        for k in range(len(noise) // 128):
            blk = noise[128 * k : 128 * (k + 1)]
            pkt = P.encode_audio(blk, seq=k, sample_index=128 * k)
            rec.write_packet(P.PacketParser().feed(pkt)[0])
        rec.close()

    def any(self):
        return [self.missing, self.adir, self.afile, self.coincident, self.one_point,
                self.bad_wav, self.unwritable, "", "abc", "x.txt"]  # fmt: skip


@pytest.fixture(scope="module")
def paths(tmp_path_factory):
    return Paths(tmp_path_factory.mktemp("fuzz"))


#: options whose value must name an existing input file: a missing one is always an error
INPUT_FILES = {
    "--mics", "--config", "--notes", "--report-only", "--events", "--mocap", "--add-events",
}  # fmt: skip
#: options (per command) with values that are always invalid, checked by the command itself
#: or by its argparse type: mostly the cases of issue 16 (a value is one argument, a tuple
#: the arguments of a multi-value option)
SEMANTIC_BAD = {
    ("geometry", "--param"): ["garbage", "radius=abc", "=", "nosuchkey=1", "wavelength=0"],
    ("geometry", "--plot"): ["x.txt", "/proc/vinejax-fuzz/x.png"],
    ("geometry", "--n-mics"): ["0", "1", "100000"],
    ("localize", "--grid"): ["abc", "3,0", "-1,0.05", "3,0.05,1", ""],
    ("localize", "--frame"): ["0", "1", "-5"],
    ("localize", "--hop"): ["0", "-1"],
    ("evaluate", "--initial-mics"): ["x,y", "-1", "9", "99"],
    ("evaluate", "--source"): [("1",), ("nan", "0"), ("1", "2", "3", "4")],
    ("evaluate", "--frame"): ["0", "1", "-5"],
    ("evaluate", "--hop"): ["0", "-1"],
    ("evaluate", "--min-mics"): ["0", "1", "-1"],
    ("evaluate", "--extent"): ["0", "-1"],
    ("evaluate", "--resolution"): ["0", "-1"],
    ("emulate", "--loop-seconds"): ["0", "-1"],
    ("emulate", "--speed"): ["0", "-1"],
    ("emulate", "--tcp"): ["99999", "-1"],
    ("emulate", "--seconds"): ["-1"],
    ("emulate", "--source"): [("1",), ("nan", "0"), ("1", "2", "3", "4")],
    ("record", "--seconds"): ["0", "-1"],
    ("record", "--loop-seconds"): ["0", "-1"],
    ("record", "--source"): [("1",), ("nan", "0"), ("1", "2", "3", "4")],
    ("live", "--every"): ["0", "-1"],
    ("live", "--seconds"): ["-1"],
    ("live", "--frame"): ["0", "1"],
    ("live", "--loop-seconds"): ["0", "-1"],
    ("live", "--source"): [("1",), ("nan", "0"), ("1", "2", "3", "4")],
    ("reproduce", "--room"): [("6", "5", "-3"), ("0", "5", "3"), ("nan", "5", "3")],
    ("reproduce", "--frames"): ["0", "-1"],
    ("evaluate-geometries", "--n-mics"): ["0", "1"],
    ("design", "--steps"): ["0", "-1"],
    ("demo", "--frames"): ["0", "-1"],
}
#: options whose value must be an existing thing of the right kind (Paths attribute names)
FIXED_BAD = {
    "--port": ["missing"],  # no such device
    "recording": ["missing", "adir", "afile", "bad_wav"],  # localize: a readable WAV
    "dir": ["missing", "afile", "adir"],  # evaluate: a recording folder
}
#: options and positionals drawn mostly valid (Paths attribute names)
GOOD = {"--mics": "good_mics", "recording": "good_wav", "dir": "recording"}
#: options with their own argparse type: values it refuses
PARSED_BAD = {
    "--faults": ["zz=abc", "drop=2", "drop=-1", "garbage"],
    "--smoothing": ["1", "-0.5", "nan", "abc"],
}


def subcommands() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(sub.choices)


SUBPARSERS = subcommands()


def _is_flag(action) -> bool:
    return action.nargs == 0


def _is_numeric(action) -> bool:
    t = action.type
    return (
        t in (int, float)
        or getattr(t, "__name__", "") in ("integer", "number")
        or (t is not None and getattr(t, "__module__", "").endswith("argtypes"))
    )


def _n_values(action, draw) -> int:
    if isinstance(action.nargs, int):
        return action.nargs
    if action.nargs == "+":
        return draw(st.integers(1, 3))
    if action.nargs == "*":
        return draw(st.integers(0, 2))
    if action.nargs == "?":
        return draw(st.integers(0, 1))
    return 1


def _values(command: str, action, paths: Paths, draw) -> list[str]:
    """Any values for one option or positional: plausible ones more often than hostile ones,
    so that the command gets past argparse to its own checks."""
    n = _n_values(action, draw)
    if action.choices is not None:
        pool = [str(c) for c in action.choices] * 3 + ["bogus"]
    elif _is_numeric(action):
        pool = PLAUSIBLE_NUMBERS * 2 + NUMBERS
    elif _name(action) == "--out":
        pool = [f"out-{draw(st.integers(0, 3))}"] * 4 + paths.any()
    elif _name(action) in GOOD:
        pool = [getattr(paths, GOOD[_name(action)])] * 6 + paths.any()
    else:
        pool = paths.any() + ["3,0.05", "90", "radius=0.3", "drop=0.5", "0,1"]
    return [draw(st.sampled_from(pool)) for _ in range(n)]


def _name(action) -> str:
    return action.option_strings[0] if action.option_strings else action.dest


def _semantic(command: str, action) -> bool:
    """Whether the command itself (not argparse) must refuse this option's invalid value."""
    name = _name(action)
    return (command, name) in SEMANTIC_BAD or name in INPUT_FILES | FIXED_BAD.keys() | {"--out"}


def _invalid_kind(command: str, action) -> bool:
    """Whether the option has a value that is certainly invalid."""
    return _semantic(command, action) or (
        not _is_flag(action)
        and (action.choices is not None or _is_numeric(action) or _name(action) in PARSED_BAD)
    )


def _invalid(command: str, action, paths: Paths, draw) -> list[str]:
    """Values that are certainly invalid for this option (see _invalid_kind)."""
    name = _name(action)
    n = max(_n_values(action, draw), 1)
    if (command, name) in SEMANTIC_BAD:
        bad = draw(st.sampled_from(SEMANTIC_BAD[(command, name)]))
        return list(bad) if isinstance(bad, tuple) else [bad] * n
    if name in INPUT_FILES:
        bad = [paths.missing, paths.adir]
        if name != "--notes":  # notes are any text: the others must parse
            bad.append(paths.afile)
        if name == "--mics":  # degenerate arrays: refused by every command that reads them
            bad += [paths.coincident, paths.one_point]
        return [draw(st.sampled_from(bad))] * n
    if name == "--out":
        return [paths.unwritable]
    if name in FIXED_BAD:
        return [draw(st.sampled_from([getattr(paths, p) for p in FIXED_BAD[name]]))]
    if name == "experiments":
        return ["bogus-experiment"]
    if action.choices is not None:
        return ["bogus-choice"] * n
    if name in PARSED_BAD:
        return [draw(st.sampled_from(PARSED_BAD[name]))]
    vals = [draw(st.sampled_from(NUMBERS)) for _ in range(n)]
    vals[draw(st.integers(0, n - 1))] = draw(st.sampled_from(GARBAGE_NUMBERS))
    return vals


@st.composite
def command_lines(draw, command: str, paths: Paths):
    parser = SUBPARSERS[command]
    actions = [a for a in parser._actions if not isinstance(a, argparse._HelpAction)]
    positionals = [a for a in actions if not a.option_strings]
    options = [a for a in actions if a.option_strings]
    candidates = [a for a in actions if _invalid_kind(command, a)]
    assert candidates, f"{command}: no option with a certainly-invalid value"
    # the command's own checks are the interesting ones: those anchors three times as often
    weighted = [a for a in candidates for _ in range(3 if _semantic(command, a) else 1)]
    anchor = draw(st.sampled_from(weighted))
    bad = _invalid(command, anchor, paths, draw)

    argv = [command]
    for a in positionals:
        if a is anchor:
            argv += bad
        elif a.choices is not None:  # the geometry preset: a real one ('list' takes no options)
            argv.append(str(draw(st.sampled_from([c for c in a.choices if c != "list"]))))
        elif a.dest == "experiments":  # reproduce: real experiment names
            argv += draw(st.lists(st.sampled_from(EXPERIMENTS), max_size=2, unique=True))
        else:
            argv += _values(command, a, paths, draw)
    extra = draw(st.lists(st.sampled_from(options), max_size=4, unique_by=id))
    chosen = [a for a in extra if a is not anchor] + ([anchor] if anchor.option_strings else [])
    # required options (record --out) are given, so that the example reaches the command
    chosen += [a for a in options if a.required and a not in chosen]
    for a in draw(st.permutations(chosen)):
        argv.append(a.option_strings[0])
        if not _is_flag(a):
            argv += bad if a is anchor else _values(command, a, paths, draw)
    return argv


class _Hang(BaseException):
    """Raised by the SIGALRM budget (a BaseException so no `except Exception` eats it)."""


def _alarm(signum, frame):
    raise _Hang


def run_main(argv: list[str], cwd) -> tuple[object, str, float]:
    """main(argv) under the budget: (return code or SystemExit code, stderr, seconds)."""
    out, err = io.StringIO(), io.StringIO()
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGALRM)}
    old_cwd = os.getcwd()
    t0 = time.perf_counter()
    try:
        os.chdir(cwd)
        signal.signal(signal.SIGALRM, _alarm)
        signal.setitimer(signal.ITIMER_REAL, BUDGET_S)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                rc = main(argv)
            except SystemExit as exc:
                rc = ("SystemExit", exc.code)
            except Exception as exc:  # a traceback: report it with the command line
                tb = traceback.format_exception(exc)
                rc = ("exception", "".join(tb[-6:]))
    except _Hang:
        rc = "hang"
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        for s, h in saved.items():
            signal.signal(s, h)
        os.chdir(old_cwd)
    return rc, err.getvalue(), time.perf_counter() - t0


#: `vinejax CMD: error: ...`, or `vinejax: error: ...` when argparse gives the arguments it
#: could not place (e.g. `--tcp -inf`: `-inf` is not taken for a value)
_ERROR_LINE = re.compile(r"^vinejax( \S+)?: error: \S", re.MULTILINE)


#: command lines that longer hunts found (VINEJAX_FUZZ_RANDOM=1), run first every time;
#: {name} is a Paths attribute
FOUND = [
    "localize {bad_wav} --mics {good_mics}",  # scipy's struct.error on a cut fmt chunk
    "emulate --seconds 3 --tcp -inf --mics {coincident}",  # `-inf` is no value for --tcp
]

#: commands with a known bad case this test finds, until their owner fixes it
KNOWN: dict[str, str] = {}


@pytest.mark.parametrize(
    "command",
    [
        pytest.param(c, marks=pytest.mark.xfail(reason=KNOWN[c], strict=False)) if c in KNOWN else c
        for c in sorted(SUBPARSERS)
    ],
)
def test_bad_command_lines_are_refused_in_one_line(command, paths):
    slowest = [0.0, ""]

    @settings(
        # a known late refusal runs the work each time: a few examples show it
        max_examples=3 if command in KNOWN else EXAMPLES_PER_COMMAND,
        derandomize=not RANDOM,  # the same examples every run, in CI
        database=None,
        deadline=None,  # the SIGALRM budget bounds each example instead
        phases=(Phase.explicit, Phase.generate),  # no shrinking: it would rerun hangs
        suppress_health_check=list(HealthCheck),
    )
    @given(argv=command_lines(command, paths))
    def check(argv):
        rc, err, took = run_main(argv, paths.base)
        shown = " ".join(repr(a) if not a or " " in a else a for a in argv)
        if VERBOSE:  # VINEJAX_FUZZ_VERBOSE=1 pytest -s: every example and its last line
            last = err.strip().splitlines()[-1:] or [""]
            print(f"{took:5.2f} s  rc={rc!r:<20.20} vinejax {shown}\n        {last[0][:160]}")
        assert rc != "hang", f"`vinejax {shown}` ran past {BUDGET_S} s instead of refusing"
        assert "Traceback" not in err, f"`vinejax {shown}` printed a traceback:\n{err}"
        assert rc in (2, ("SystemExit", 2)), (
            f"`vinejax {shown}` (an invalid value) gave {rc!r} in {took:.1f} s, not exit 2:\n{err}"
        )
        assert _ERROR_LINE.search(err), f"`vinejax {shown}`: no one-line error:\n{err}"
        if took > slowest[0]:
            slowest[:] = [took, shown]

    for line in FOUND:
        if line.split()[0] == command:
            argv = [w.format(**vars(paths)) for w in line.split()]
            check = example(argv=argv)(check)
    check()
    if slowest[0] > SLOW_S:  # a refusal after this long did work first (or the machine is busy)
        warnings.warn(f"`vinejax {slowest[1]}` took {slowest[0]:.1f} s to refuse", stacklevel=1)
