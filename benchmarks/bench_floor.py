"""The floor under `vinejax localize` on a long file (issue 14): what one frame costs the
compiled localizer, what reading it costs, and whether JAX's import can be avoided.

    python benchmarks/bench_floor.py            # ~1 min; results/issue14/floor.json
    python benchmarks/bench_floor.py --frames 2048

Three measurements, each on one core (``taskset`` is not needed: XLA runs with one Eigen
thread, the localizer's batches are called from one thread):

- ``kernel``: the production exhaustive localizer of ``bench_long`` (paper circle,
  5 mics, 3 m grid at 5 cm = 3600 points, 2048-sample frames at 44.1 kHz, ``vmap`` in
  batches of 256: what ``vinejax localize`` runs on a file of more than 8192 frames),
  compiled once with XLA:CPU's fusion emitters on (as ``vinejax localize`` keeps them
  for such files) and once off (its fast-compile setting for short files); CPU
  microseconds per frame, best of 5 calls, and whether the two give identical results.
- ``read``: :meth:`vinejax.wavio.WavStream.read_frames` of the 10 minute 5-channel
  int16 WAV into an aligned float32 batch (pread + one-pass conversion), CPU
  microseconds per frame.
- ``jaxlib only``: a child process that imports ``jaxlib._jax`` and numpy only,
  deserializes the executable compiled here and runs it. It reports the import time,
  whether the outputs equal this process's, and whether ``jax`` was imported by the
  time the call returned (jaxlib's ``execute_sharded`` imports ``jax.core`` from C++
  on 0.10.x, which puts the whole ``import jax`` back on the path).

From them, the floor of a warm 10-minute run: ``import jax`` + the interpreter's own
start and exit (both from ``long_run9_quiet_vs_045f442.json``'s stages) + frames x
(kernel + read) / 2 cores, against the 5x target of the numpy reference's time.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ["XLA_FLAGS"] = (
    os.environ.get("XLA_FLAGS", "")
    + " --xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
).strip()
sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_long import FRAME, FS, ROOT, _mics, machine, write_recording  # noqa: E402

sys.path.insert(0, str(ROOT))
RESULTS = ROOT / "benchmarks" / "results" / "issue14"

_CHILD = r"""
import json, pickle, sys, time
t0 = time.perf_counter()
import numpy as np
import jaxlib._hlo as hlo
import jaxlib._jax as xj
t1 = time.perf_counter()
d = pickle.load(open(sys.argv[1], "rb"))
client = xj.get_tfrt_cpu_client()
dev = client.local_devices()[0]
exe = client.deserialize_executable(d["exe"], xj.DeviceList((dev,)), None)
REPLICATED = hlo.HloSharding.replicate()

class Sharding(xj.SingleDeviceSharding):  # what jax.sharding adds in Python
    def _to_xla_hlo_sharding(self, n):
        return REPLICATED

    @property
    def _device_assignment(self):
        return (self._device,)

    @property
    def memory_kind(self):
        return None

    @property
    def is_fully_replicated(self):
        return True

class Aval:
    def __init__(self, x):
        self.shape, self.dtype, self.weak_type, self.ndim = x.shape, x.dtype, False, x.ndim

x = d["x"]
arr = xj.batched_device_put(Aval(x), Sharding(dev), [x], [dev], True, False,
                            xj.HostBufferSemantics.ZERO_COPY, False)
before = "jax" in sys.modules
outs = exe.execute_sharded([arr]).disassemble_into_single_device_arrays()
vals = [o[0]._single_device_array_to_np_array_did_copy()[0] for o in outs]
print(json.dumps({
    "import_jaxlib_numpy_s": t1 - t0,
    "jax_imported_before_execute": before,
    "jax_imported_after_execute": "jax" in sys.modules,
    "outputs_equal": all(np.array_equal(a, b) for a, b in zip(vals, d["out"], strict=True)),
}))
"""


def kernel(batch: int = 256) -> tuple[dict, object, object, list]:
    import jax
    import numpy as np

    from vinejax import grids, srp

    mics = _mics().astype(np.float32)
    grid = grids.default_grid(mics, "near")
    loc = srp.make_localizer(mics, grid, float(FS), frame_len=FRAME, batching="vmap")
    example = jax.ShapeDtypeStruct((batch, 5, FRAME), np.float32)
    x = np.random.default_rng(0).standard_normal((batch, 5, FRAME)).astype(np.float32)
    jax.config.update("jax_enable_compilation_cache", False)
    res, outs, exe = {}, {}, None
    for name, on in (("fusion emitters on", True), ("fusion emitters off", False)):
        low = jax.jit(lambda f: tuple(loc.jitted(f))[:5]).lower(example)
        c0 = time.process_time()
        comp = low.compile(compiler_options={"xla_cpu_use_fusion_emitters": on})
        compile_s = time.process_time() - c0
        outs[name] = [np.asarray(a) for a in comp(x)]
        best = min(_cpu(comp, x) for _ in range(5))
        res[name] = {"cpu_us_per_frame": 1e6 * best / batch, "compile_cpu_s": compile_s}
        print(f"  kernel, {name}: {1e6 * best / batch:.1f} us/frame, compile {compile_s:.2f} s")
        if on:
            exe = comp._executable.xla_executable
    a, b = outs.values()
    res["identical"] = all(np.array_equal(u, v) for u, v in zip(a, b, strict=True))
    return res, exe, x, outs["fusion emitters on"]


def _cpu(comp, x) -> float:
    import jax

    c0 = time.process_time()
    jax.block_until_ready(comp(x))
    return time.process_time() - c0


def read_cost(wav: Path, frames: int) -> dict:
    import numpy as np

    from vinejax.pipeline import aligned_zeros
    from vinejax.wavio import open_wav

    best = float("inf")
    with open_wav(wav) as w:
        out = aligned_zeros((256, w.channels, FRAME))
        n = min(frames, (w.frames - FRAME) // FRAME + 1)
        for _ in range(3):
            c0 = time.process_time()
            for b in range(0, n, 256):
                s = np.arange(b, min(n, b + 256)) * FRAME
                w.read_frames(s, FRAME, out=out[: s.size])
            best = min(best, time.process_time() - c0)
    print(f"  read + convert: {1e6 * best / n:.1f} us/frame")
    return {"cpu_us_per_frame": 1e6 * best / n, "frames": int(n)}


def jaxlib_only(exe, x, out, folder: Path) -> dict:
    import pickle

    path = folder / "exe.pkl"
    with open(path, "wb") as fh:
        pickle.dump({"exe": bytes(exe.serialize()), "x": x, "out": out}, fh)
    p = subprocess.run([sys.executable, "-c", _CHILD, str(path)], capture_output=True, text=True)
    if p.returncode:
        print(p.stderr[-2000:])
        return {"error": p.stderr.strip().splitlines()[-1]}
    res = json.loads(p.stdout.strip().splitlines()[-1])
    print(f"  jaxlib only: {res}")
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=12919, help="frames read (10 min: 12919)")
    ap.add_argument("--out", default=str(RESULTS / "floor.json"))
    args = ap.parse_args()
    out: dict = {"machine": machine(), "command": "python benchmarks/bench_floor.py"}
    out["kernel"], exe, x, ref = kernel()
    with tempfile.TemporaryDirectory() as td:
        wav = Path(td) / "rec10.wav"
        write_recording(wav, args.frames * FRAME / FS + 0.1)
        out["read"] = read_cost(wav, args.frames)
        out["jaxlib_only"] = jaxlib_only(exe, x, ref, Path(td))
    stages_file = RESULTS / "long_run9_quiet_vs_045f442.json"
    st = json.loads(stages_file.read_text())["10 min"]
    stages = st["stages (vinejax warm)"]
    imports = stages["imports: jax, numpy, vinejax (geometry loads JAX)"]["wall_s"]
    interp = stages["interpreter start before the wrapper, exit"]["wall_s"]
    per_frame = out["kernel"]["fusion emitters on"]["cpu_us_per_frame"]
    per_frame += out["read"]["cpu_us_per_frame"]
    frames_s = st["frames"] * per_frame * 1e-6 / 2
    floor = imports + interp + frames_s
    target = st["numpy reference"]["median_wall_s"] / 5
    out["floor_10min"] = {
        "from": str(stages_file.relative_to(ROOT)),
        "imports_s": imports,
        "interpreter_start_exit_s": interp,
        "frames_on_2_cores_s": frames_s,
        "floor_s": floor,
        "target_5x_s": target,
        "floor_ratio_to_numpy": st["numpy reference"]["median_wall_s"] / floor,
    }
    print(
        f"  10 min floor: {imports:.2f} s imports + {interp:.2f} s interpreter + "
        f"{frames_s:.2f} s frames = {floor:.2f} s vs the 5x target {target:.2f} s "
        f"({out['floor_10min']['floor_ratio_to_numpy']:.2f}x the numpy reference at best)"
    )
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
