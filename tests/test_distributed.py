"""Sharded evaluation (vinejax.distributed) on forced CPU devices == single-device run.

XLA's device count is fixed when JAX starts, and this pytest process has JAX
imported already, so the sharded runs happen in a subprocess started with
``XLA_FLAGS=--xla_force_host_platform_device_count=N``: N = 4 on machines with
at least 4 cores, else 2. (On a 2-core VM, XLA:CPU 0.10 hangs running the
evaluation program on 4 forced devices -- 3 work -- so 4 needs 4 cores.)

The sharded ``evaluate_arrays`` equality tests are opt-in
(``VINEJAX_SHARDED_EVAL=1``): on the 2-core development VM the XLA:CPU runtime
(jax 0.10) intermittently hangs executing that program on several forced host
devices (also with 2), so by default only the design-restart sharding and the
helpers run.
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

ROOT = Path(__file__).resolve().parents[1]
NDEV = 4 if (os.cpu_count() or 1) >= 4 else 2

CHILD = textwrap.dedent(
    """
    import json
    import jax, jax.numpy as jnp, numpy as np, optax
    from vinejax import distributed as D, geometry, peaks
    from vinejax.design import (EvalConfig, ScenarioSpec, as_mics_batch, draw_scenarios,
                                evaluate_arrays)
    from vinejax.design.evaluate import band_mask

    import os
    out = {"devices": len(jax.devices())}
    if os.environ.get("VINEJAX_SHARDED_EVAL") == "1":
        spec = ScenarioSpec(n_near=5, n_far=3, near_distance=(0.5, 1.0), snr_db=(0.0, 13.0),
                            mic_sigma=0.02)
        scen = draw_scenarios(spec, 4, seed=3)
        rng = np.random.default_rng(0)
        geos = [geometry.preset(n, n_mics=4).positions() for n in ("linear", "circle")]
        geos += [g + rng.normal(0, 0.03, g.shape) for g in geos] + [geos[0][::-1].copy()]
        batch, _ = as_mics_batch(geos)  # B = 5: not a multiple of the devices
        cfg = EvalConfig(chunk=4, near_extent=1.6, near_resolution=0.1, far_step_deg=5.0)
        masks = np.ones((1, 4), np.float32)
        static = dict(spec=spec, fs=cfg.fs, frame_len=cfg.frame_len, interp=1, c=cfg.c,
                      chunk=cfg.chunk)
        for field, grid, sc in (
            ("near", cfg.near_grid(),
             (scen.near_source, scen.near_snr, scen.near_keys, scen.near_mic_err)),
            ("far", cfg.far_grid(),
             (scen.far_direction, scen.far_snr, scen.far_keys, scen.far_mic_err)),
        ):
            rt = peaks.refine_table(grid, directions=(field == "far"))
            bm = np.stack([band_mask(m, grid, field, fs=cfg.fs, frame_len=cfg.frame_len,
                                     band=cfg.band, c=cfg.c) for m in batch])
            ref = evaluate_arrays(jnp.asarray(batch), jnp.asarray(bm), jnp.asarray(masks),
                                  jnp.asarray(grid), *sc, None, rt, field=field, **static)
            ref = [np.asarray(a) for a in ref]
            nd = len(jax.devices())
            meshes = [(nd, 1, None), (nd // 2, 2, 2)] if field == "near" else [(1, nd, None)]
            for g, s, block in meshes:
                est, err = D.evaluate_arrays(D.make_mesh(g, s), batch, bm, masks, grid, *sc, None,
                                             rt, block=block, field=field, **static)
                out[f"{field}_{g}x{s}"] = [bool(np.array_equal(est, ref[0])),
                                           bool(np.array_equal(err, ref[1])),
                                           list(est.shape)]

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
    print("RESULT " + json.dumps(out))
    """
)


@pytest.fixture(scope="module")
def sharded():
    env = dict(os.environ)
    env["XLA_FLAGS"] = (
        env.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={NDEV}"
    ).strip()
    env["JAX_PLATFORMS"] = "cpu"
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.run(
        [sys.executable, "-c", CHILD],
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT ") :])


def test_subprocess_sees_forced_devices(sharded):
    assert sharded["devices"] == NDEV


@pytest.mark.skipif(
    os.environ.get("VINEJAX_SHARDED_EVAL") != "1",
    reason="opt-in: XLA:CPU hangs on this VM running evaluate_arrays on forced devices",
)
@pytest.mark.parametrize("case", ["near_all", "near_2d", "far_scenarios"])
def test_sharded_evaluation_equals_single_device(sharded, case):
    key = {
        "near_all": f"near_{NDEV}x1",
        "near_2d": f"near_{NDEV // 2}x2",
        "far_scenarios": f"far_1x{NDEV}",
    }[case]
    est_equal, err_equal, shape = sharded[key]
    assert shape[0] == 5 and shape[2] == (5 if case.startswith("near") else 3)
    assert est_equal and err_equal


def test_sharded_restarts_equal(sharded):
    p_equal, v_equal, n_devices, n = sharded["restarts"]
    assert p_equal and v_equal
    assert n_devices == NDEV and n == 6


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
        D.evaluate_arrays("cpu", np.zeros((1, 2, 2)), np.zeros((1, 3)), *([None] * 8))
    with pytest.raises(ValueError, match="num_processes"):
        D.initialize("localhost:1234", num_processes=0, process_id=0)
