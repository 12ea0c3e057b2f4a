"""Compiled localizers kept on disk, so a repeated configuration starts without tracing.

``vinejax localize`` of a short clip spent most of its time after ``import jax`` on
tracing and lowering the localizer (~0.65 s) and on compiling it (JAX's persistent
compilation cache only saves the XLA part). Here the compiled localizer itself is
serialized (``jax.experimental.serialize_executable``) under a key that names
everything it was built from, and loaded back in ~0.05 s.

Why not ``jax.export``: calling a deserialized ``jax.export.Exported`` on CPU
initializes LAPACK, which imports ``scipy.linalg`` (0.6 s here, the localize path must
not import SciPy) and lowers and compiles again (cached by the persistent cache, still
~0.1-0.2 s for the 1.4 MB module); the serialized executable needs none of it.

The key (:func:`localizer_key`) holds the microphones, the grid (their bytes), the
sample rate, the frame length, the :class:`vinejax.srp.LocalizerConfig` (method,
band, ...), the batching, the batch shape and dtype, vinejax's version and a digest
of its source, jax's and jaxlib's versions, the backend and device, the CPU (an
executable holds machine code for it), ``XLA_FLAGS`` and JAX's x64 mode. An entry is
a file named by the key's SHA-256 holding the key again, a checksum and the
executable: a file that does not read back, fails its checksum or holds another key
is rebuilt with a :class:`LocalizerCacheWarning`, never used; so is one whose executable
does not run, found on a batch of zeros at load or on the caller's first call
(``check`` of :func:`cached_compile`).

Where: :func:`cache_root`, ``$VINEJAX_CACHE_DIR`` or ``$XDG_CACHE_HOME/vinejax`` or
``~/.cache/vinejax``; entries in its ``localizers/`` folder (JAX's persistent
compilation cache in ``jax/``). ``VINEJAX_COMPILATION_CACHE=0`` turns off both,
``VINEJAX_LOCALIZER_CACHE=0`` only this one. Writes are atomic (a temporary file in
the same folder, then ``os.replace``), so processes may share the folder. A folder
that cannot be written (read-only, full) costs a compilation per run and one warning.
The folder keeps at most :data:`MAX_ENTRIES` entries (~1.5 MB each for the paper's
array and grid); storing one more removes the least recently used.
The entries are pickles (as JAX's own executable serialization is): keep the cache
folder private (it is created with mode 0700; entries owned by another user are not
read).

This module imports nothing heavy at import (the CLI asks it for the folder before
JAX loads).
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import platform
import sys
import tempfile
import threading
import warnings
from collections.abc import Callable
from typing import Any

__all__ = [
    "LocalizerCacheWarning",
    "MAX_ENTRIES",
    "cache_root",
    "localizer_dir",
    "localizer_key",
    "module_tag",
    "cached_compile",
    "reset_warnings",
]

#: entries kept in the folder; storing one more removes the least recently used
MAX_ENTRIES = 64
#: first bytes of every entry (the format's version: bump to invalidate all entries)
MAGIC = b"VINEJAX-LOCALIZER-1\n"
_SUFFIX = ".vjloc"


class LocalizerCacheWarning(UserWarning):
    """The compiled-localizer cache could not be used (this run compiles instead)."""


def cache_root() -> str | None:
    """vinejax's cache folder, or None when ``VINEJAX_COMPILATION_CACHE=0``.

    ``$VINEJAX_CACHE_DIR``, else ``$XDG_CACHE_HOME/vinejax``, else ``~/.cache/vinejax``.
    """
    if os.environ.get("VINEJAX_COMPILATION_CACHE", "1") == "0":
        return None
    root = os.environ.get("VINEJAX_CACHE_DIR")
    if not root:
        xdg = os.environ.get("XDG_CACHE_HOME")
        base = (
            xdg if xdg and os.path.isabs(xdg) else os.path.join(os.path.expanduser("~"), ".cache")
        )
        root = os.path.join(base, "vinejax")
    return root


def localizer_dir() -> str | None:
    """Folder of the compiled-localizer entries, or None when the cache is off."""
    if os.environ.get("VINEJAX_LOCALIZER_CACHE", "1") == "0":
        return None
    root = cache_root()
    return None if root is None else os.path.join(root, "localizers")


_SOURCE_DIGEST: str | None = None


#: what a compiled localizer is built from: the srp package and these modules (their
#: source is part of the key, so an edited checkout invalidates without a version bump)
SOURCE_MODULES = ("srp", "peaks.py", "arraycheck.py", "constants.py", "grids.py", "pipeline.py")


def _source_digest() -> str:
    """SHA-256 of the source of :data:`SOURCE_MODULES` and this module (~2 ms)."""
    global _SOURCE_DIGEST
    if _SOURCE_DIGEST is None:
        h = hashlib.sha256()
        pkg = os.path.dirname(os.path.abspath(__file__))
        files = [os.path.abspath(__file__)]
        for name in SOURCE_MODULES:
            path = os.path.join(pkg, name)
            if os.path.isdir(path):
                files += [os.path.join(path, f) for f in os.listdir(path) if f.endswith(".py")]
            else:
                files.append(path)
        for path in sorted(files):
            h.update(os.path.relpath(path, pkg).encode())
            try:
                with open(path, "rb") as fh:
                    h.update(hashlib.sha256(fh.read()).digest())
            except OSError:
                h.update(b"missing")
        _SOURCE_DIGEST = h.hexdigest()
    return _SOURCE_DIGEST


_MODULE_TAGS: dict[str, str] = {}


def module_tag(path: str) -> str:
    """SHA-256 (16 hex digits) of one source file, for the key of an executable built from
    a module outside :data:`SOURCE_MODULES` (e.g. ``module_tag(__file__)`` in
    :mod:`vinejax.rescue`), so that an edited module does not load the executables of the
    one before. Read once per process and path."""
    tag = _MODULE_TAGS.get(path)
    if tag is None:
        with open(path, "rb") as fh:
            tag = _MODULE_TAGS[path] = hashlib.sha256(fh.read()).hexdigest()[:16]
    return tag


def _cpu() -> str:
    """What an executable's machine code depends on: architecture, model and flags."""
    parts = [platform.machine()]
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as fh:
            seen = set()
            for line in fh:
                k = line.split(":", 1)[0].strip()
                if k in ("model name", "flags", "Features", "CPU part") and k not in seen:
                    seen.add(k)
                    parts.append(line.strip())
    except OSError:
        parts.append(platform.processor())
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()


def _array_digest(a) -> dict:
    import numpy as np

    a = np.ascontiguousarray(a)
    return {
        "shape": list(a.shape),
        "dtype": str(a.dtype),
        "sha256": hashlib.sha256(a.tobytes()).hexdigest(),
    }


def localizer_key(
    mics,
    grid,
    fs: float,
    config: Any,
    *,
    frame_len: int,
    batching: str,
    batch_shape: tuple[int, ...],
    dtype: str = "float32",
) -> dict:
    """The key of a compiled localizer: every input it was built from, and the software
    and machine that built it.

    Args:
      mics: ``(M, D)`` microphone positions as the localizer takes them (float32).
      grid: ``(G, D)`` candidates (float32).
      fs: sample rate (Hz).
      config: the :class:`vinejax.srp.LocalizerConfig` (its ``repr`` names every field).
      frame_len: samples per frame ``N``.
      batching: ``"scan"`` or ``"vmap"``.
      batch_shape: the input shape the executable takes, ``(B, M, N)``.
      dtype: the input dtype.

    Returns:
      A JSON-serializable dict.
    """
    from importlib.metadata import version

    import jax

    from vinejax import __version__

    dev = jax.devices()[0]
    return {
        "mics": _array_digest(mics),
        "grid": _array_digest(grid),
        "fs": float(fs),
        "frame_len": int(frame_len),
        "config": repr(config),
        "batching": str(batching),
        "batch_shape": [int(v) for v in batch_shape],
        "dtype": str(dtype),
        "vinejax": __version__,
        "source": _source_digest(),
        "jax": jax.__version__,
        "jaxlib": version("jaxlib"),  # jax's dependency: read, not imported
        "platform": dev.platform,
        "device": str(getattr(dev, "device_kind", "")),
        "platform_version": str(getattr(dev.client, "platform_version", "")),
        "cpu": _cpu(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "x64": bool(jax.config.jax_enable_x64),
        "python": sys.version_info[:2],
    }


_WARNED: set[str] = set()
_LOCK = threading.Lock()


def _warn_once(tag: str, message: str) -> None:
    with _LOCK:
        if tag in _WARNED:
            return
        _WARNED.add(tag)
    warnings.warn(message, LocalizerCacheWarning, stacklevel=3)


def reset_warnings() -> None:
    """Let every :class:`LocalizerCacheWarning` be issued once more (each is issued once
    per process and folder or entry; e.g. after fixing the folder in a long session)."""
    with _LOCK:
        _WARNED.clear()


def _entry_path(folder: str, key: dict) -> tuple[str, bytes]:
    text = json.dumps(key, sort_keys=True).encode()
    return os.path.join(folder, hashlib.sha256(text).hexdigest() + _SUFFIX), text


def _load(path: str, key_text: bytes, example=None):
    """``(callable or None, why it was refused or None)``; None, None: no entry.

    With ``example`` (a ``jax.ShapeDtypeStruct``, or a pytree of them for an input that
    is several arrays) the loaded executable is run once on zeros of those shapes before
    it is trusted: an executable that XLA loads can still
    fail when called (``NOT_FOUND: Function ... not found`` for one serialized without
    its object code), and that must cost a rebuild, not the run.
    """
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return None, None
    except OSError as exc:
        return None, f"cannot read it ({exc.strerror or exc})"
    if hasattr(os, "getuid") and st.st_uid != os.getuid():
        return None, "it belongs to another user"
    try:
        with open(path, "rb") as fh:
            data = fh.read()
    except OSError as exc:
        return None, f"cannot read it ({exc.strerror or exc})"
    head = len(MAGIC)
    if data[:head] != MAGIC or len(data) < head + 32:
        return None, "it is not a vinejax localizer entry (corrupt or another format)"
    digest, body = data[head : head + 32], data[head + 32 :]
    if hashlib.sha256(body).digest() != digest:
        return None, "its checksum does not match (corrupt or cut short)"
    try:
        stored_key, payload, in_tree, out_tree = pickle.loads(body)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure means corrupt
        return None, f"it does not unpickle ({type(exc).__name__})"
    if stored_key != key_text:
        return None, "it was built for another configuration or software version (stale)"
    from jax.experimental import serialize_executable

    try:
        compiled = serialize_executable.deserialize_and_load(payload, in_tree, out_tree)
    except Exception as exc:  # noqa: BLE001 - XLA refuses executables in many ways
        return None, f"XLA cannot load it ({type(exc).__name__}: {exc})"
    if example is not None:
        import jax
        import numpy as np

        try:
            zeros = jax.tree.map(lambda a: np.zeros(a.shape, a.dtype), example)
            jax.block_until_ready(compiled(zeros))
        except Exception as exc:  # noqa: BLE001 - a loaded executable that does not run
            return None, f"it does not run ({type(exc).__name__}: {exc})"
    return compiled, None


def compile_fresh(lowered):
    """``lowered.compile()`` with JAX's persistent compilation cache off for this one call.

    An executable that JAX read back from its persistent cache serializes without the
    object code of its fused kernels: a process that deserializes it fails at the first
    call (``NOT_FOUND: Function compare_convert_fusion not found``). One compiled here
    serializes whole.

    JAX decides once per process whether its cache is in use and keeps that answer: in a
    process that has compiled anything already, switching the option off alone changes
    nothing (this call then got a cache hit and stored an entry that never runs, rebuilt
    with a warning on every run). The cache's state is therefore reset after switching
    the option off and again after restoring it, so the next compile sees the restored
    option.
    """
    import jax
    from jax.experimental.compilation_cache import compilation_cache

    before = jax.config.jax_enable_compilation_cache
    jax.config.update("jax_enable_compilation_cache", False)
    compilation_cache.reset_cache()
    try:
        return lowered.compile()
    finally:
        jax.config.update("jax_enable_compilation_cache", before)
        compilation_cache.reset_cache()


def _store(folder: str, path: str, key_text: bytes, compiled) -> None:
    """Write the entry atomically; raises OSError when the folder cannot take it."""
    from jax.experimental import serialize_executable

    payload, in_tree, out_tree = serialize_executable.serialize(compiled)
    body = pickle.dumps((key_text, payload, in_tree, out_tree), protocol=pickle.HIGHEST_PROTOCOL)
    os.makedirs(folder, mode=0o700, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=_SUFFIX, dir=folder)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(MAGIC)
            fh.write(hashlib.sha256(body).digest())
            fh.write(body)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    _prune(folder, keep=path)


def _prune(folder: str, keep: str) -> None:
    """Remove the least recently used entries beyond :data:`MAX_ENTRIES` (best effort)."""
    try:
        names = [n for n in os.listdir(folder) if n.endswith(_SUFFIX) and not n.startswith(".")]
        if len(names) <= MAX_ENTRIES:
            return
        paths = [os.path.join(folder, n) for n in names]
        paths.sort(key=lambda p: os.stat(p).st_mtime)
        for p in paths[: len(paths) - MAX_ENTRIES]:
            if p != keep:
                os.unlink(p)
    except OSError:
        pass


class _FirstCallChecked:
    """A loaded executable whose first call is its run-once check (``check="first
    call"`` of :func:`cached_compile`): that call runs under a lock and waits for its
    results; if it raises, the entry is rebuilt (one warning) and the call is answered
    by the rebuilt executable. Later calls go straight to the executable."""

    def __init__(self, compiled: Callable, rebuild: Callable[[], Callable], path: str):
        self._f, self._rebuild, self._path = compiled, rebuild, path
        self._lock = threading.Lock()
        self._checked = False

    def __call__(self, *args):
        if not self._checked:
            with self._lock:
                if not self._checked:
                    import jax

                    try:
                        out = jax.block_until_ready(self._f(*args))
                    except Exception as exc:  # noqa: BLE001 - a loaded entry that does not run
                        _warn_bad(self._path, f"it does not run ({type(exc).__name__}: {exc})")
                        self._f = self._rebuild()
                        out = self._f(*args)
                    self._checked = True
                    return out
        return self._f(*args)


def cached_compile(
    build: Callable[[], Callable],
    key: dict,
    example,
    *,
    folder: str | None = None,
    use_cache: bool = True,
    check: str = "load",
) -> tuple[Callable, str]:
    """A compiled localizer for ``key``: loaded from the cache, or built and stored.

    Args:
      build: makes the jitted function to compile (e.g. ``make_localizer(...).jitted``
        wrapped to return a tuple); called only on a miss.
      key: :func:`localizer_key`.
      example: a ``jax.ShapeDtypeStruct`` of the input (``key``'s batch shape), or a
        pytree of them for one input made of several arrays.
      folder: entry folder (default :func:`localizer_dir`).
      use_cache: False compiles without looking (the same executable as a miss).
      check: when a loaded entry is run once before it is trusted: ``"load"`` (here, on
        zeros of ``example``) or ``"first call"`` (the caller's first call is the check,
        which saves running a batch of zeros: ~30 ms for the paper's 256-frame batch;
        an entry that fails it is rebuilt, with the warning, inside that call).

    Returns:
      ``(compiled, how)``: ``compiled(frames)`` returns what the jitted function does;
      ``how`` is ``"loaded"``, ``"stored"`` or ``"compiled"`` (no cache, or one that
      could not be used: a :class:`LocalizerCacheWarning` said so, once per process).
    """
    if check not in ("load", "first call"):
        raise ValueError(f"check must be 'load' or 'first call', got {check!r}")
    folder = localizer_dir() if folder is None else folder
    path = key_text = None
    if use_cache and folder is not None:
        path, key_text = _entry_path(folder, key)
        compiled, why = _load(path, key_text, example if check == "load" else None)
        if compiled is not None:
            try:
                os.utime(path)  # least recently used pruning
            except OSError:
                pass
            if check == "first call":
                p, k = path, key_text

                def rebuild():
                    return _build(build, example, folder, p, k)[0]

                compiled = _FirstCallChecked(compiled, rebuild, path)
            return compiled, "loaded"
        if why is not None:
            _warn_bad(path, why)
    return _build(build, example, folder, path, key_text)


def _warn_bad(path: str, why: str) -> None:
    """Say once that the entry at ``path`` is not used (``why``) and is being replaced."""
    _warn_once(
        "bad:" + path, f"ignored the cached localizer {path}: {why}; compiling and replacing it"
    )


def _build(build, example, folder, path, key_text) -> tuple[Callable, str]:
    """Trace, compile and (with ``path``) store: the miss of :func:`cached_compile`."""
    import jax

    lowered = jax.jit(build()).lower(example)
    if path is None:
        return lowered.compile(), "compiled"
    compiled = compile_fresh(lowered)  # one that serializes whole (see compile_fresh)
    try:
        _store(folder, path, key_text, compiled)
    except OSError as exc:
        reason = exc.strerror or str(exc)
        _warn_once(
            "write:" + folder,
            f"cannot write the localizer cache in {folder} ({reason}): compiling every run;"
            " set VINEJAX_CACHE_DIR to a writable folder or VINEJAX_COMPILATION_CACHE=0",
        )
        return compiled, "compiled"
    except Exception as exc:  # noqa: BLE001 - serialization refused (e.g. a host callback)
        _warn_once(
            "serialize:" + folder,
            f"cannot serialize this localizer ({type(exc).__name__}: {exc}): compiling every run",
        )
        return compiled, "compiled"
    return compiled, "stored"
