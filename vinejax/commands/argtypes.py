"""Argument types and early checks shared by the subcommands.

Every value a command takes is checked when the command line is parsed, before
any work: argparse turns a ``type=`` that raises ``ArgumentTypeError`` into a
one-line ``vinejax CMD: error: argument --flag: ...`` and exit status 2. Checks
that need more than one value (an output folder, a file that must not exist)
raise :class:`vinejax.cli.CommandError` from :func:`check_writable`.

Kept free of JAX and numpy imports so ``vinejax --help`` stays fast.
"""

from __future__ import annotations

import argparse
import math
import os
import tempfile
from collections.abc import Callable

__all__ = [
    "positive_int",
    "nonnegative_int",
    "int_range",
    "positive_float",
    "nonnegative_float",
    "finite_float",
    "float_range",
    "port",
    "check_writable",
]


def _number(text: str, kind: type) -> float:
    try:
        value = kind(text)
    except (TypeError, ValueError):
        what = "an integer" if kind is int else "a number"
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
    if kind is float and not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def int_range(lo: int | None = None, hi: int | None = None) -> Callable[[str], int]:
    """An argparse type: an integer in ``[lo, hi]`` (either bound may be None)."""

    def parse(text: str) -> int:
        value = int(_number(text, int))
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            if hi is None:
                raise argparse.ArgumentTypeError(f"must be an integer >= {lo}, got {value}")
            if lo is None:
                raise argparse.ArgumentTypeError(f"must be an integer <= {hi}, got {value}")
            raise argparse.ArgumentTypeError(f"must be an integer in [{lo}, {hi}], got {value}")
        return value

    parse.__name__ = "integer"  # argparse names the type in some messages
    return parse


def float_range(
    lo: float | None = None,
    hi: float | None = None,
    *,
    lo_open: bool = False,
) -> Callable[[str], float]:
    """An argparse type: a finite number in ``[lo, hi]`` (``(lo, hi]`` if ``lo_open``)."""

    def parse(text: str) -> float:
        value = float(_number(text, float))
        low_bad = lo is not None and (value <= lo if lo_open else value < lo)
        if low_bad or (hi is not None and value > hi):
            left = "(" if lo_open else "["
            low = "-inf" if lo is None else f"{lo:g}"
            high = "inf" if hi is None else f"{hi:g}"
            rng = f"{left}{low}, {high}]"
            raise argparse.ArgumentTypeError(f"must be a number in {rng}, got {text}")
        return value

    parse.__name__ = "number"
    return parse


#: an integer >= 1 (counts, lengths in samples, steps)
positive_int = int_range(1)
#: an integer >= 0
nonnegative_int = int_range(0)
#: a finite number > 0 (durations, speeds, sizes)
positive_float = float_range(0.0, lo_open=True)
#: a finite number >= 0
nonnegative_float = float_range(0.0)
#: any finite number (coordinates)
finite_float = float_range()
#: a TCP port, 0 (let the system choose) to 65535
port = int_range(0, 65535)


def check_writable(path: str, flag: str, *, directory: bool = False) -> None:
    """Fail early if ``path`` cannot be written, before a command does any work.

    Args:
      path: the output file (``directory=False``) or folder (``directory=True``,
        created later by the command; may already exist as a folder).
      flag: the option that named it, for the message (e.g. ``"--out"``).
      directory: whether ``path`` is a folder.

    Raises:
      vinejax.cli.CommandError: ``path`` is a file where a folder is wanted (or the
        reverse), or its nearest existing parent folder is not writable.
    """
    from vinejax.cli import CommandError

    if "\x00" in path:
        raise CommandError(f"{flag} {path!r}: a path cannot contain a NUL byte")
    if directory and os.path.exists(path) and not os.path.isdir(path):
        raise CommandError(f"{flag} {path} exists and is a file; give a folder (new or existing)")
    if not directory and os.path.isdir(path):
        raise CommandError(f"{flag} {path} is a folder; give a file name")
    parent = os.path.abspath(
        path if directory and os.path.isdir(path) else os.path.dirname(os.path.abspath(path))
    )
    while not os.path.exists(parent):
        parent = os.path.dirname(parent)
    if not os.path.isdir(parent):
        raise CommandError(f"{flag} {path}: {parent} is a file, not a folder")
    try:  # a real write: root passes os.access everywhere, /proc refuses files anyway
        fd, probe = tempfile.mkstemp(prefix=".vinejax-write-test-", dir=parent)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise CommandError(f"{flag} {path}: cannot write under {parent} ({exc.strerror})") from None
    except ValueError as exc:  # a path the OS cannot take
        raise CommandError(f"{flag} {path!r}: not a usable path ({exc})") from None
