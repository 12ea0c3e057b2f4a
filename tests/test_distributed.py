"""Sharded evaluation (vinejax.design.sharded on vinejax.distributed's mesh utilities) on
forced CPU devices == single-device run.

XLA's device count is fixed when JAX starts, and this pytest process has JAX
imported already, so the sharded runs happen in one subprocess started with
``XLA_FLAGS=--xla_force_host_platform_device_count=4``; it evaluates on meshes
of 1, 2 and 4 of those devices (geometry axis, scenario axis, both) and
compares each result with the plain single-device call, bit for bit.

History: with jax 0.10.2 this program used to deadlock on a 2-core machine
with 2 or more forced devices. jaxlib's CPU ``eigh`` kernel (then used by the
diffuse-noise synthesis) splits large batches into tasks on XLA's intra-op
thread pool (2 threads here) and blocks its own pool thread until they finish;
two devices running it at once left no thread to run the tasks.
``vinejax.simulate`` now factors the coherence with a Cholesky written in jnp
ops (no LAPACK call), and these tests run by default.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from vinejax import distributed as D
from vinejax.design import sharded as S

ROOT = Path(__file__).resolve().parents[1]
NDEV = 4

CHILD = textwrap.dedent(
    """
    import faulthandler, json, sys
    faulthandler.dump_traceback_later(240, exit=True)  # a hang fails loudly, with stacks
    import jax, jax.numpy as jnp, numpy as np, optax
    from vinejax import distributed as D, geometry
    from vinejax.design import (EvalConfig, ScenarioSpec, as_mics_batch, draw_scenarios,
                                evaluate, evaluate_arrays)
    from vinejax.design.batch import field_inputs
    from vinejax.design.sharded import evaluate_arrays as sharded_evaluate_arrays

    # XLA's default compile options, as in production: with the fast-compile options the
    # other tests use (LLVM optimisation off), a device holding a single geometry (1-trip
    # loop) can round a refined estimate 1 ulp differently
    OPTS = None
    out = {"devices": len(jax.devices())}
    spec = ScenarioSpec(n_near=5, n_far=3, near_distance=(0.5, 1.0), snr_db=(0.0, 13.0),
                        mic_sigma=0.02, noise_sources=((2.0, 1.5),), noise_source_fraction=0.3)
    scen = draw_scenarios(spec, 4, seed=3)
    rng = np.random.default_rng(0)
    geos = [geometry.preset(n, n_mics=4).positions() for n in ("linear", "circle")]
    geos += [g + rng.normal(0, 0.03, g.shape) for g in geos] + [geos[0][::-1].copy()]
    batch, _ = as_mics_batch(geos)  # B = 5: not a multiple of the devices
    cfg = EvalConfig(chunk=2, frame_len=1024, near_extent=1.2, near_resolution=0.1,
                     far_step_deg=6.0, stages=(3, 4))
    masks = np.asarray([[1, 1, 1, 0], [1, 1, 1, 1]], np.float32)
    devs = jax.devices()
    single = evaluate_arrays  # the single-device call
    # layouts: devices on the geometry axis, on the scenario axis (and both, below)
    layouts = {"near": {"1x1": (1, 1)}, "far": {"1x2": (1, 2)}}
    for field in ("near", "far"):
        inputs, static = field_inputs(batch, masks, scen, spec, cfg, field)
        out[f"{field}_window"] = [static["window"], list(static["bins"])]
        ref = [np.asarray(a) for a in single(*inputs, **static)]
        for name, (g, s) in layouts[field].items():
            mesh = D.make_mesh(g, s, devices=devs[: g * s])
            est, err = sharded_evaluate_arrays(mesh, *inputs, compiler_options=OPTS, **static)
            out[f"{field}_{name}"] = [bool(np.array_equal(est, ref[0])),
                                      bool(np.array_equal(err, ref[1])),
                                      list(est.shape)]
    # the high-level call: the same EvalResult on one device and on a 2 x 2 mesh in
    # blocks of 2 geometries (the last block padded), both fields
    geo_dict = {f"g{i}": g for i, g in enumerate(geos)}
    one = evaluate(geo_dict, scen, spec, cfg, compiler_options=OPTS)
    many = evaluate(geo_dict, scen, spec, cfg, compiler_options=OPTS,
                    mesh=D.make_mesh(2, 2), block=2)
    for field in ("near", "far"):
        a, b = getattr(one, f"{field}_estimate"), getattr(many, f"{field}_estimate")
        ea, eb = getattr(one, f"{field}_error"), getattr(many, f"{field}_error")
        out[f"{field}_2x2"] = [bool(np.array_equal(a, b)), bool(np.array_equal(ea, eb)),
                               list(b.shape)]
    out["tables_equal"] = one.table == many.table

    # design restarts: a vmapped optax step on restarts sharded over the mesh
    mesh = D.make_mesh()
    def loss(p):
        return jnp.sum(jnp.sin(3.0 * p) ** 2) + 0.1 * jnp.sum(p ** 2)
    tx = optax.adam(0.05)
    @jax.jit
    def step(p, st):
        val, g = jax.vmap(jax.value_and_grad(loss))(p)
        upd, st = jax.vmap(tx.update)(g, st, p)
        return optax.apply_updates(p, upd), st, val
    def run(p):
        st = jax.vmap(tx.init)(p)
        for _ in range(20):
            p, st, val = step(p, st)
        return p, val
    p0 = jax.random.normal(jax.random.PRNGKey(0), (6, 3, 2))
    p_ref, v_ref = run(p0)
    ps, n = D.shard_leading(p0, mesh)
    p_sh, v_sh = run(ps)
    out["restarts"] = [bool(np.array_equal(D.gather(p_sh)[:n], np.asarray(p_ref))),
                       bool(np.array_equal(D.gather(v_sh)[:n], np.asarray(v_ref))),
                       len(p_sh.sharding.device_set), n]
    # the design call itself: optimize(mesh=) == optimize() (restarts split over devices)
    from vinejax.design import (DesignParams, ObjectiveConfig, OptimizerConfig, PathSpec,
                                make_objective, optimize)
    dspec = ScenarioSpec(n_near=2, near_distance=(0.5, 0.9), snr_db=(10.0, 10.0),
                         noise="white", mic_sigma=0.01)
    obj = make_objective(draw_scenarios(dspec, 3, seed=5), dspec,
                         ObjectiveConfig(band=(400.0, 2000.0), bin_step=8, near_extent=1.0,
                                         near_resolution=0.25), chunk=1)
    ps = PathSpec(n_mics=3, lead=0.0, seg_length=0.15, kappa_max=8.0)
    starts = [DesignParams(jnp.full((ps.n_segments,), v, jnp.float32), jnp.float32(h))
              for v, h in ((0.05, 0.0), (0.4, 0.3), (-0.3, 1.0), (0.2, -0.5))]
    ocfg = OptimizerConfig(steps=3, lr=0.1, anneal_frac=0.0, patience=100, beta_start=10.0)
    plain = optimize(obj, ps, starts, list("abcd"), ocfg, progress=False)
    spread = optimize(obj, ps, starts, list("abcd"), ocfg, progress=False,
                      mesh=D.make_mesh(2, 1, devices=devs[:2]))
    out["optimize"] = [np.asarray(plain.final.v).tolist(), np.asarray(spread.final.v).tolist(),
                       plain.history["loss"], spread.history["loss"], plain.labels == spread.labels]
    # shard_restarts: no padding, the largest mesh axes that divide R
    p8 = D.shard_restarts(jnp.zeros((8, 3)), mesh)
    p6 = D.shard_restarts(jnp.zeros((6, 3)), D.make_mesh(2, 2))
    out["shard_restarts"] = [p8.addressable_shards[0].data.shape[0], list(p6.shape),
                             p6.addressable_shards[0].data.shape[0]]
    print("RESULT " + json.dumps(out))
    """
)


@pytest.fixture(scope="module")
def sharded():
    env = dict(os.environ)
    # XLA's default options in the child (see OPTS there): without the fast-compile ones
    # tests/conftest.py gives this process, which a 1-trip loop can round 1 ulp apart
    fast = ("--xla_cpu_use_fusion_emitters", "--xla_backend_optimization_level")
    flags = [f for f in env.get("XLA_FLAGS", "").split() if not f.startswith(fast)]
    env["XLA_FLAGS"] = " ".join([*flags, f"--xla_force_host_platform_device_count={NDEV}"])
    env["JAX_PLATFORMS"] = "cpu"
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.run(
        [sys.executable, "-c", CHILD],
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT ") :])


def test_subprocess_sees_forced_devices(sharded):
    assert sharded["devices"] == NDEV


@pytest.mark.parametrize("case", ["near_1x1", "far_1x2", "near_2x2", "far_2x2"])
def test_sharded_evaluation_equals_single_device(sharded, case):
    # meshes of 1, 2 and 4 devices: 1 x 1, scenarios over 2, both axes 2 x 2 in blocks
    est_equal, err_equal, shape = sharded[case]
    assert shape == [5, 2, 5 if case.startswith("near") else 3, 2]
    assert est_equal and err_equal


def test_sharded_run_uses_the_lag_window(sharded):
    # the static window of the whole batch (not the traced fallback 0 = full irfft)
    for field in ("near", "far"):
        window, (k0, k1) = sharded[f"{field}_window"]
        assert 1 <= window < 2048 // 2 and 0 <= k0 < k1 <= 1025


def test_evaluate_with_mesh_same_table(sharded):
    assert sharded["tables_equal"]


def test_sharded_restarts_equal(sharded):
    p_equal, v_equal, n_devices, n = sharded["restarts"]
    assert p_equal and v_equal
    assert n_devices == NDEV and n == 6


def test_design_optimize_on_a_mesh_equals_one_device(sharded):
    """Restarts split over 2 devices give the single-device optimization to float32
    rounding: XLA vectorizes a per-device batch of 2 restarts differently from 4, so
    the last bit can differ (measured: <= 3e-8 after 3 steps), unlike evaluate(),
    whose sharded blocks are bitwise equal."""
    v_one, v_mesh, h_one, h_mesh, same_labels = sharded["optimize"]
    assert np.shape(v_one) == np.shape(v_mesh) and len(v_one) == 4 and same_labels
    np.testing.assert_allclose(v_mesh, v_one, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(h_mesh, h_one, rtol=1e-5)
    assert not np.allclose(h_one[0], h_one[-1])  # the steps did move the restarts


def test_shard_restarts_without_padding(sharded):
    rows8, shape6, rows6 = sharded["shard_restarts"]
    assert rows8 == 2  # 8 restarts over all 4 devices: 2 per device
    assert shape6 == [6, 3] and rows6 == 3  # 6 restarts: over the 2-device axis that divides 6


def test_pad_and_mesh_helpers():
    x, n = D.pad_leading(np.arange(5), 4)
    assert n == 5 and x.tolist() == [0, 1, 2, 3, 4, 4, 4, 4]
    mesh = D.make_mesh()
    assert mesh.axis_names == (D.GEOMETRY_AXIS, D.SCENARIO_AXIS)
    tree, n = D.shard_leading({"a": np.ones((3, 2)), "b": np.zeros(3)}, mesh)
    assert n == 3 and D.gather(tree["a"]).shape[0] % mesh.size == 0
    with pytest.raises(ValueError, match="device"):
        D.make_mesh(2, 3)
    with pytest.raises(ValueError, match="empty"):
        D.pad_leading(np.zeros((0, 2)), 2)
    with pytest.raises(ValueError, match="leading"):
        D.shard_leading({"a": np.ones(3), "b": np.ones(4)}, mesh)
    with pytest.raises(ValueError, match="mesh"):
        S.evaluate_arrays("cpu", np.zeros((1, 2, 2)), np.zeros((1, 3)), *([None] * 8))
    assert D.mesh_for_devices(None) is None
    assert D.mesh_for_devices(1).size == 1
    with pytest.raises(ValueError, match="XLA_FLAGS"):
        D.mesh_for_devices(4096)  # this process' JAX started with fewer devices
    with pytest.raises(ValueError, match="positive"):
        D.mesh_for_devices(0)
    with pytest.raises(ValueError, match="num_processes"):
        D.initialize("localhost:1234", num_processes=0, process_id=0)
