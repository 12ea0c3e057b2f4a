"""The ``vinejax`` command: a thin layer over the library.

Each subcommand lives in ``vinejax.commands.<name>`` and exposes
``add_arguments(parser)`` and ``run(args) -> int``. Those modules import the
heavy parts of the library (JAX, matplotlib) inside ``run`` so that ``vinejax
--help`` stays fast and a broken optional dependency only affects its command.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import warnings

#: subcommand name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": (
        "vinejax.commands.demo",
        "simulate the paper's circular array, localize (no files)",
    ),
    "localize": ("vinejax.commands.localize", "localize every frame of a multichannel WAV file"),
    "geometry": (
        "vinejax.commands.geometry",
        "print or plot the mic positions of a preset",
    ),
    "reproduce": ("vinejax.commands.reproduce", "rerun the paper's experiments in simulation"),
    "design": ("vinejax.commands.design", "optimize a vine path for expected localization error"),
    "evaluate-geometries": (
        "vinejax.commands.evaluate_geometries",
        "batch-evaluate many array geometries on a scenario set",
    ),
    "emulate": ("vinejax.commands.emulate", "run the Teensy device emulator and print its port"),
    "record": ("vinejax.commands.record", "record a Teensy stream to WAV + JSON sidecar"),
    "evaluate": ("vinejax.commands.evaluate", "evaluate a recording against ground truth"),
    "live": ("vinejax.commands.live", "real-time localization from a Teensy or the emulator"),
}


class CommandError(Exception):
    """A user-facing error: printed as one line, exit status 2, no traceback."""


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The ``vinejax`` parser; with ``only``, just that subcommand's options are built.

    Every subcommand is listed either way (``vinejax --help`` needs only the names and
    one-line helps of :data:`COMMANDS`); ``only`` spares a command's start-up the imports
    of the other nine modules (``vinejax localize`` does not load the mocap reader).
    """
    parser = argparse.ArgumentParser(
        prog="vinejax",
        description="Acoustic localization with vine-robot microphone arrays.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (modname, help_text) in COMMANDS.items():
        if only is not None and name != only:
            sub.add_parser(name, help=help_text, description=help_text, add_help=False)
            continue
        try:
            mod = importlib.import_module(modname)
        except ModuleNotFoundError as exc:
            if exc.name == modname:
                continue  # command not built in this installation
            raise
        p = sub.add_parser(name, help=help_text, description=help_text)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def _persistent_compilation_cache() -> None:
    """Let JAX reuse compiled programs across CLI runs (the ``jax/`` folder of
    :func:`vinejax.localizer_cache.cache_root`; its ``localizers/`` folder holds the
    compiled localizers that ``vinejax localize`` loads instead of tracing).

    Set through JAX's environment options so nothing imports JAX here;
    ``VINEJAX_COMPILATION_CACHE=0`` turns both off, ``VINEJAX_CACHE_DIR`` moves them
    (default ``$XDG_CACHE_HOME/vinejax``, else ``~/.cache/vinejax``). A folder that
    cannot be written is left out (JAX would warn on every program); the localizer
    cache says so once when it would have stored an entry.
    """
    from vinejax.localizer_cache import cache_root

    root = cache_root()
    if root is None or "JAX_COMPILATION_CACHE_DIR" in os.environ:
        return
    base = os.path.join(root, "jax")
    try:
        os.makedirs(base, mode=0o700, exist_ok=True)
    except OSError:
        return
    if not os.access(base, os.W_OK | os.X_OK):
        return
    os.environ["JAX_COMPILATION_CACHE_DIR"] = base
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")


#: XLA:CPU option for one-shot batch commands, where compiling the localizer costs more
#: than running it: without the fusion emitters XLA compiles the 5-mic / 3600-point
#: localizer in ~0.8 s instead of ~1.3 s (CPU time) and runs it ~30 % slower, a net
#: ~0.45 s off `vinejax localize` of a 60 s recording. Only set for the jaxlib
#: releases it was measured on (XLA aborts on flags it does not know).
_FAST_COMPILE_FLAG = "--xla_cpu_use_fusion_emitters=false"
_FAST_COMPILE_JAXLIB = ("0.10.",)


def prefer_fast_compilation() -> bool:
    """Ask XLA:CPU to compile faster (and run a little slower) if JAX is not loaded yet.

    ``VINEJAX_FAST_COMPILE=0`` turns it off; a user's own ``XLA_FLAGS`` setting of the
    same option wins. Returns whether the flag was added.
    """
    if "jax" in sys.modules or os.environ.get("VINEJAX_FAST_COMPILE", "1") == "0":
        return False
    from importlib.metadata import PackageNotFoundError, version

    try:
        jaxlib = version("jaxlib")
    except PackageNotFoundError:
        return False
    flags = os.environ.get("XLA_FLAGS", "")
    if not jaxlib.startswith(_FAST_COMPILE_JAXLIB) or "xla_cpu_use_fusion_emitters" in flags:
        return False
    os.environ["XLA_FLAGS"] = f"{flags} {_FAST_COMPILE_FLAG}".strip()
    return True


def _one_line_warnings(command: str) -> None:
    """Show the library's own warnings as ``vinejax CMD: warning: ...`` (no source line)."""
    default = getattr(warnings.showwarning, "_vinejax_default", warnings.showwarning)

    def show(message, category, filename, lineno, file=None, line=None):
        if category.__module__.startswith("vinejax"):
            print(f"vinejax {command}: warning: {message}", file=file or sys.stderr)
        else:
            default(message, category, filename, lineno, file, line)

    show._vinejax_default = default  # a second main() in one process does not stack
    warnings.showwarning = show


def main(argv: list[str] | None = None) -> int:
    _persistent_compilation_cache()
    words = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(words[0] if words and words[0] in COMMANDS else None)
    args = parser.parse_args(words)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    _one_line_warnings(args.command)
    # a cache folder that fills up: the localizer cache says so once, JAX per program
    warnings.filterwarnings("ignore", message="Error writing persistent compilation cache")
    try:
        return int(args._run(args) or 0)
    except CommandError as exc:
        print(f"vinejax {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # e.g. `vinejax localize ... | head`
        sys.stderr.close()
        return 0
    except KeyboardInterrupt:
        print(f"vinejax {args.command}: interrupted", file=sys.stderr)
        return 130


def entry() -> None:
    """The ``vinejax`` program (console script, ``python -m vinejax``): :func:`main`, then exit.

    Before exiting, ``gc.freeze()`` moves every live object to the collector's permanent
    generation, so the interpreter's teardown does not traverse the ~10^5 objects a
    command that loaded JAX leaves behind: 0.15-0.3 s of CPU per run on the 2-core
    benchmark machine (``benchmarks/bench_long.py``, contender "gc.freeze exit").
    Objects are still finalized and atexit handlers still run; only the final
    collection's traversal is skipped. :func:`main` itself (tests, embedding) is unchanged.
    """
    import gc

    rc = main()
    gc.freeze()
    sys.exit(rc)


if __name__ == "__main__":  # pragma: no cover
    # `python -m vinejax.cli`: run the importable module's entry, so CommandError raised by
    # commands (which import vinejax.cli) is the class caught there.
    from vinejax.cli import entry as _entry

    _entry()
