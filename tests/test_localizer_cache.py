"""The on-disk cache of compiled localizers (issue 14): bitwise the traced localizer,
invalidated by any change of its key, corrupt/stale entries rebuilt with a warning,
unwritable or full folders fall back to compiling, two processes share a folder."""

import errno
import json
import os
import subprocess
import sys
import textwrap
import warnings

import jax
import numpy as np
import pytest

from vinejax import grids, localizer_cache, pipeline, srp
from vinejax.localizer_cache import LocalizerCacheWarning, cached_compile, localizer_key

FS = 16000.0
FRAME = 256
BATCH = 4


def _mics():
    a = np.arange(4) * np.pi / 2
    return np.stack([0.2 * np.cos(a), 0.2 * np.sin(a)], -1).astype(np.float32)


MICS = _mics()
GRID = grids.near_grid_2d(0.8, 0.04).astype(np.float32)
CONFIG = srp.LocalizerConfig()


def _frames(seed=0):
    return np.random.default_rng(seed).standard_normal((BATCH, 4, FRAME)).astype(np.float32)


def _key(**changes):
    kw = dict(frame_len=FRAME, batching="scan", batch_shape=(BATCH, 4, FRAME))
    args = dict(mics=MICS, grid=GRID, fs=FS, config=CONFIG)
    for k, v in changes.items():
        (args if k in args else kw)[k] = v
    return localizer_key(args["mics"], args["grid"], args["fs"], args["config"], **kw)


@pytest.fixture(autouse=True)
def _fresh_warnings(monkeypatch):
    localizer_cache.reset_warnings()
    monkeypatch.delenv("VINEJAX_COMPILATION_CACHE", raising=False)
    monkeypatch.delenv("VINEJAX_LOCALIZER_CACHE", raising=False)


def test_loaded_localizer_is_bitwise_the_traced_one(tmp_path, monkeypatch):
    monkeypatch.setenv("VINEJAX_CACHE_DIR", str(tmp_path))
    x = _frames()
    traced = srp.make_localizer(MICS, GRID, FS, CONFIG, frame_len=FRAME, batching="scan")(x)
    kw = dict(frame_len=FRAME, batching="scan", batch=BATCH, cache=True)
    first = pipeline.compiled_localizer(MICS, GRID, FS, CONFIG, **kw)(x)  # built, stored
    (entry,) = os.listdir(tmp_path / "localizers")
    assert entry.endswith(".vjloc")
    pipeline.clear_compiled()  # as a new process: from the disk, not from memory
    with warnings.catch_warnings():
        warnings.simplefilter("error", LocalizerCacheWarning)
        loaded = pipeline.compiled_localizer(MICS, GRID, FS, CONFIG, **kw)  # from disk
    second = loaded(x)
    for name in ("estimate", "index", "power", "valid", "status"):
        a, b, c = (np.asarray(getattr(r, name)) for r in (traced, first, second))
        assert a.dtype == b.dtype == c.dtype and a.shape == (BATCH,) + a.shape[1:]
        np.testing.assert_array_equal(a, b, err_msg=name)
        np.testing.assert_array_equal(a, c, err_msg=name)
    assert second.map is None
    # the entry really is what was used: make it unreadable and the next call rebuilds
    path = tmp_path / "localizers" / entry
    path.write_bytes(path.read_bytes()[:-100])
    pipeline.clear_compiled()
    with pytest.warns(LocalizerCacheWarning, match="checksum does not match"):
        again = pipeline.compiled_localizer(MICS, GRID, FS, CONFIG, **kw)(x)
    np.testing.assert_array_equal(np.asarray(again.estimate), np.asarray(traced.estimate))


def test_key_changes_with_every_input_and_version(monkeypatch):
    import importlib.metadata

    import vinejax

    base = json.dumps(_key(), sort_keys=True)
    other_mics = MICS.copy()
    other_mics[0, 0] += 1e-6
    variants = {
        "mics": _key(mics=other_mics),
        "grid": _key(grid=GRID[:-1]),
        "fs": _key(fs=FS * 2),
        "frame": _key(frame_len=FRAME * 2, batch_shape=(BATCH, 4, FRAME * 2)),
        "band": _key(config=srp.LocalizerConfig(band=(100.0, 2000.0))),
        "method": _key(config=srp.LocalizerConfig(method="exact")),
        "batching": _key(batching="vmap"),
        "batch": _key(batch_shape=(BATCH * 2, 4, FRAME)),
        "dtype": _key(dtype="float64"),
    }
    for attr, mod in (("__version__", vinejax), ("__version__", jax)):
        monkeypatch.setattr(mod, attr, mod.__version__ + ".post9")
        variants[f"{mod.__name__} version"] = _key()
        monkeypatch.undo()
    real_version = importlib.metadata.version
    monkeypatch.setattr(
        importlib.metadata,
        "version",
        lambda name: real_version(name) + (".post9" if name == "jaxlib" else ""),
    )
    variants["jaxlib version"] = _key()
    monkeypatch.undo()
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false --dummy")
    variants["XLA_FLAGS"] = _key()
    monkeypatch.undo()
    assert json.dumps(_key(), sort_keys=True) == base  # deterministic
    monkeypatch.setattr(localizer_cache, "_SOURCE_DIGEST", "edited")
    variants["source"] = _key()
    texts = {name: json.dumps(k, sort_keys=True) for name, k in variants.items()}
    for name, text in texts.items():
        assert text != base, name
    assert len(set(texts.values())) == len(texts)


def _tiny():
    return lambda x: (x * 2.0 + 1.0, x.sum(-1))


TINY = jax.ShapeDtypeStruct((3, 5), np.float32)


def test_corrupt_and_stale_entries_are_rebuilt_with_a_warning(tmp_path):
    key = {"what": "tiny", "n": 1}
    x = np.arange(15, dtype=np.float32).reshape(3, 5)
    f, how = cached_compile(_tiny, key, TINY, folder=str(tmp_path))
    assert how == "stored"
    want = [np.asarray(v) for v in f(x)]
    (entry,) = tmp_path.iterdir()
    good = entry.read_bytes()
    _, how = cached_compile(_tiny, key, TINY, folder=str(tmp_path))
    assert how == "loaded"
    flipped = bytearray(good)
    flipped[len(good) // 2] ^= 0xFF
    # a stale entry: a valid file whose key is another configuration's
    stale_folder = tmp_path / "other"
    cached_compile(_tiny, {"what": "tiny", "n": 2}, TINY, folder=str(stale_folder))
    (stale,) = stale_folder.iterdir()
    cases = {
        "checksum does not match": bytes(flipped),
        "not a vinejax localizer entry": b"garbage" * 10,
        "not a vinejax localizer entry ": good[:10],
        "stale": stale.read_bytes(),
        "does not unpickle": localizer_cache.MAGIC
        + __import__("hashlib").sha256(b"junk").digest()
        + b"junk",
    }
    for why, blob in cases.items():
        localizer_cache.reset_warnings()
        entry.write_bytes(blob)
        with pytest.warns(LocalizerCacheWarning, match=why.strip()):
            f, how = cached_compile(_tiny, key, TINY, folder=str(tmp_path))
        assert how == "stored", why  # rebuilt and replaced
        for a, b in zip(f(x), want, strict=True):
            np.testing.assert_array_equal(np.asarray(a), b)
        assert entry.read_bytes() != blob
        _, how = cached_compile(_tiny, key, TINY, folder=str(tmp_path))
        assert how == "loaded", why


@pytest.mark.parametrize(
    "err", [errno.EROFS, errno.ENOSPC, errno.EACCES], ids=["read-only", "full", "denied"]
)
def test_unwritable_folder_falls_back_to_compiling_and_warns_once(tmp_path, monkeypatch, err):
    def fail(*a, **k):
        raise OSError(err, os.strerror(err))

    if err == errno.ENOSPC:  # the disk fills while the entry is written
        monkeypatch.setattr(localizer_cache.os, "fsync", fail)
    else:
        monkeypatch.setattr(localizer_cache.tempfile, "mkstemp", fail)
    x = np.ones((3, 5), np.float32)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        for n in (1, 2, 3):
            f, how = cached_compile(_tiny, {"n": n}, TINY, folder=str(tmp_path))
            assert how == "compiled"
            np.testing.assert_array_equal(np.asarray(f(x)[0]), 3 * x)
    msgs = [str(w.message) for w in seen if w.category is LocalizerCacheWarning]
    assert len(msgs) == 1 and os.strerror(err) in msgs[0] and "VINEJAX_CACHE_DIR" in msgs[0]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp-")]  # no debris


def test_disabled_cache_writes_nothing(tmp_path, monkeypatch):
    monkeypatch.setenv("VINEJAX_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("VINEJAX_LOCALIZER_CACHE", "0")
    assert localizer_cache.localizer_dir() is None
    monkeypatch.delenv("VINEJAX_LOCALIZER_CACHE")
    assert localizer_cache.localizer_dir() == str(tmp_path / "localizers")
    monkeypatch.setenv("VINEJAX_COMPILATION_CACHE", "0")
    assert localizer_cache.cache_root() is None and localizer_cache.localizer_dir() is None
    monkeypatch.delenv("VINEJAX_CACHE_DIR")
    monkeypatch.delenv("VINEJAX_COMPILATION_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert localizer_cache.cache_root() == str(tmp_path / "xdg" / "vinejax")
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/ignored")  # the XDG spec: absolute only
    assert localizer_cache.cache_root() == os.path.join(
        os.path.expanduser("~"), ".cache", "vinejax"
    )
    assert not any(tmp_path.iterdir())


_WORKER = textwrap.dedent(
    """
    import sys, warnings, numpy as np
    warnings.simplefilter("error")  # any cache warning fails the worker
    from vinejax import grids, localizer_cache, pipeline, srp
    import jax.numpy as jnp
    jnp.zeros(3).block_until_ready()  # another program first, as most callers have run
    a = np.arange(4) * np.pi / 2
    mics = np.stack([0.2 * np.cos(a), 0.2 * np.sin(a)], -1).astype(np.float32)
    grid = grids.near_grid_2d(0.8, 0.04).astype(np.float32)
    seen = []
    real = localizer_cache.cached_compile
    def spy(*a, **k):
        f, how = real(*a, **k)
        seen.append(how)
        return f, how
    localizer_cache.cached_compile = spy
    x = np.random.default_rng(0).standard_normal((4, 4, 256)).astype(np.float32)
    for i in (0, 1):  # a writer (or reader) first, then a reader while the other may write
        loc = pipeline.compiled_localizer(mics, grid, 16000.0, srp.LocalizerConfig(),
            frame_len=256, batching="scan", batch=4, cache=True)
        np.save(sys.argv[1] + str(i), np.asarray(loc(x).estimate))
        pipeline.clear_compiled()
    print(*seen)
    """
)


def test_two_processes_share_one_folder(tmp_path):
    env = {**os.environ, "VINEJAX_CACHE_DIR": str(tmp_path / "cache")}
    env.pop("VINEJAX_COMPILATION_CACHE", None)
    env.pop("VINEJAX_LOCALIZER_CACHE", None)
    procs = [  # both miss at once and write the same entry, then read it back
        subprocess.Popen(
            [sys.executable, "-c", _WORKER, str(tmp_path / f"p{i}")],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]
    outs = [p.communicate(timeout=300) for p in procs]
    for p, (_, err) in zip(procs, outs, strict=True):
        assert p.returncode == 0, err[-2000:]
    for out, _ in outs:
        first, second = out.split()
        assert first in ("stored", "loaded") and second == "loaded", out
    folder = tmp_path / "cache" / "localizers"
    names = sorted(p.name for p in folder.iterdir())
    assert len(names) == 1 and not names[0].startswith(".tmp-"), names
    ref = np.load(tmp_path / "p00.npy")
    for tag in ("p01", "p10", "p11"):
        np.testing.assert_array_equal(np.load(tmp_path / f"{tag}.npy"), ref)


def test_an_entry_stored_after_a_jax_cache_hit_runs_in_the_next_process(tmp_path):
    """The warm-run crash: with JAX's persistent cache on, a localizer compiled from a
    JAX-cache hit was serialized without its kernels' object code, and the next process
    failed on its first call (NOT_FOUND: Function compare_convert_fusion not found)."""
    env = {**os.environ, "VINEJAX_CACHE_DIR": str(tmp_path / "cache")}
    env.pop("VINEJAX_COMPILATION_CACHE", None)
    env.pop("VINEJAX_LOCALIZER_CACHE", None)
    env["JAX_COMPILATION_CACHE_DIR"] = str(tmp_path / "jax")
    env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    env["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"

    def run(tag, **extra):
        p = subprocess.run(
            [sys.executable, "-c", _WORKER, str(tmp_path / tag)],
            env={**env, **extra},
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert p.returncode == 0, p.stderr[-2000:]
        return p.stdout.split()

    # JAX's cache gets the localizer's XLA program (as from a run without this cache);
    # each worker builds the localizer twice (the second time from a cleared process cache)
    assert run("a", VINEJAX_LOCALIZER_CACHE="0") == ["compiled", "compiled"]
    assert any((tmp_path / "jax").iterdir())
    assert run("b") == ["stored", "loaded"]  # a JAX-cache hit would store no object code
    assert run("c") == ["loaded", "loaded"]  # the entry runs in a new process
    # the entry goes stale (as after any edit of vinejax) while JAX's cache keeps what the
    # fresh compile of "b" wrote there: compile_fresh once read that back (JAX decides once
    # per process whether its cache is used; the option switched off alone did nothing),
    # stored it without object code, and every later run rebuilt it with a warning
    for entry in (tmp_path / "cache" / "localizers").iterdir():
        entry.unlink()
    assert run("d") == ["stored", "loaded"]
    assert run("e") == ["loaded", "loaded"]
    ref = np.load(tmp_path / "a0.npy")
    for tag in ("a1", "b0", "b1", "c0", "c1", "d0", "d1", "e0", "e1"):
        np.testing.assert_array_equal(np.load(tmp_path / f"{tag}.npy"), ref)


def _break_loading(monkeypatch):
    """Entries load from now on as executables that fail their first call, as one
    stored without its kernels' object code did (NOT_FOUND ... fusion)."""
    from jax.experimental import serialize_executable

    def broken(*args, **kwargs):
        def call(x):
            raise RuntimeError("NOT_FOUND: Function fusion not found")

        return call

    monkeypatch.setattr(serialize_executable, "deserialize_and_load", broken)
    localizer_cache.reset_warnings()


def test_an_entry_that_loads_but_does_not_run_is_rebuilt(tmp_path, monkeypatch):

    key = {"what": "tiny", "n": 3}
    cached_compile(_tiny, key, TINY, folder=str(tmp_path))

    _break_loading(monkeypatch)
    with pytest.warns(LocalizerCacheWarning, match="does not run .*NOT_FOUND"):
        f, how = cached_compile(_tiny, key, TINY, folder=str(tmp_path))
    assert how == "stored"  # rebuilt and replaced, and the rebuilt one works
    x = np.ones((3, 5), np.float32)
    np.testing.assert_array_equal(np.asarray(f(x)[0]), 3 * x)


def test_an_input_of_several_arrays_is_checked_and_loaded(tmp_path):
    example = (jax.ShapeDtypeStruct((3,), np.float32), jax.ShapeDtypeStruct((2, 2), np.float32))

    def build():
        return lambda t: (t[0].sum() + t[1].sum(),)

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a loaded entry that fails its check would warn
        _, how = cached_compile(build, {"what": "pair"}, example, folder=str(tmp_path))
        assert how == "stored"
        f, how = cached_compile(build, {"what": "pair"}, example, folder=str(tmp_path))
    assert how == "loaded"
    (out,) = f((np.ones(3, np.float32), np.full((2, 2), 2.0, np.float32)))
    assert float(out) == 11.0


def test_first_call_check_runs_no_zeros_and_rebuilds_a_broken_entry(tmp_path, monkeypatch):
    """check="first call": a loaded entry is not run on zeros; its first call is the check,
    and an entry that fails it is rebuilt inside that call (one warning), for every thread
    that calls at once."""
    import threading

    from jax.experimental import serialize_executable

    key = {"what": "tiny", "n": 4}
    cached_compile(_tiny, key, TINY, folder=str(tmp_path))
    real = serialize_executable.deserialize_and_load
    calls = []

    def counting(*args, **kwargs):
        f = real(*args, **kwargs)

        def call(x):
            calls.append(np.asarray(x).copy())
            return f(x)

        return call

    monkeypatch.setattr(serialize_executable, "deserialize_and_load", counting)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        f, how = cached_compile(_tiny, key, TINY, folder=str(tmp_path), check="first call")
        assert how == "loaded" and calls == []  # nothing ran yet
        x = np.arange(15, dtype=np.float32).reshape(3, 5)
        np.testing.assert_array_equal(np.asarray(f(x)[0]), 2 * x + 1)
        np.testing.assert_array_equal(np.asarray(f(x + 1)[1]), (x + 1).sum(-1))
    assert len(calls) == 2  # the caller's two calls, no run on zeros before them
    np.testing.assert_array_equal(calls[0], x)

    _break_loading(monkeypatch)
    f, how = cached_compile(_tiny, key, TINY, folder=str(tmp_path), check="first call")
    assert how == "loaded"
    got = [None] * 4
    with pytest.warns(LocalizerCacheWarning, match="does not run .*NOT_FOUND") as seen:

        def one(i):
            got[i] = np.asarray(f(np.full((3, 5), float(i), np.float32))[0])

        threads = [threading.Thread(target=one, args=(i,)) for i in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    assert len([w for w in seen if issubclass(w.category, LocalizerCacheWarning)]) == 1
    for i, g in enumerate(got):
        np.testing.assert_array_equal(g, np.full((3, 5), 2.0 * i + 1))
    monkeypatch.setattr(serialize_executable, "deserialize_and_load", real)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the rebuilt entry replaced the broken one
        f, how = cached_compile(_tiny, key, TINY, folder=str(tmp_path), check="first call")
        assert how == "loaded" and float(np.asarray(f(np.ones((3, 5), np.float32))[1])[0]) == 5
    with pytest.raises(ValueError, match="check must be 'load' or 'first call'"):
        cached_compile(_tiny, key, TINY, folder=str(tmp_path), check="never")
