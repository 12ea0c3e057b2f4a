"""Mesh utilities: devices and hosts, sharded arrays in and out (nothing design-specific).

Nothing here is a scheduler: the work is split with JAX's own machinery.

* :func:`make_mesh` builds a :class:`jax.sharding.Mesh` with the axes
  ``("geometries", "scenarios")`` over every device JAX sees -- the local
  devices of one process (N GPUs, or N CPU "devices" with
  ``XLA_FLAGS=--xla_force_host_platform_device_count=N``), or all devices of a
  cluster after :func:`initialize` (``jax.distributed.initialize``) ran in every
  process.
* :func:`put`, :func:`pad_leading` and :func:`gather` move arrays onto a mesh
  (padded to a multiple of a mesh axis by repeating the last row) and back
  (all hosts receive the full result); :mod:`vinejax.design.sharded` builds the
  sharded batch evaluation on them.
* :func:`shard_restarts` (no padding) and :func:`shard_leading` /
  :func:`gather` (padding) put any batched pytree (e.g. the stacked design
  restarts) on the mesh and back; a jitted, vmapped function called with such
  inputs runs sharded (GSPMD) with identical results.
* :func:`mesh_for_devices` turns a command's ``--devices N`` into a mesh.

Every function works unchanged on one CPU (a 1x1 mesh), on N local devices and
on several hosts (see ``docs/scaling.md``). ``vinejax.design.evaluate(...,
mesh=...)`` runs through :func:`vinejax.design.sharded.evaluate_arrays`.

On XLA:CPU with forced host devices, jaxlib 0.10's batched LAPACK kernels
(the ``eigh`` the diffuse-noise synthesis used) deadlocked the sharded program:
each blocks an intra-op pool thread waiting for sub-tasks queued on the same
pool. :mod:`vinejax.simulate` now factors the noise coherence with jnp ops and
calls no LAPACK kernel (``docs/scaling.md``, "Known limits").
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

__all__ = [
    "GEOMETRY_AXIS",
    "SCENARIO_AXIS",
    "initialize",
    "make_mesh",
    "mesh_for_devices",
    "pad_leading",
    "put",
    "gather",
    "shard_leading",
    "shard_restarts",
    "check_mesh",
]

GEOMETRY_AXIS = "geometries"
SCENARIO_AXIS = "scenarios"


# --------------------------------------------------------------------------- set-up


def initialize(
    coordinator_address: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    **kwargs: Any,
) -> bool:
    """Join a multi-host JAX cluster (``jax.distributed.initialize``), once per process.

    Call it in every process before any other JAX call. With no arguments JAX
    auto-detects SLURM / Open MPI / TPU / Kubernetes environments; otherwise
    give the coordinator ``"host:port"``, the number of processes and this
    process' rank (or set ``VINEJAX_COORDINATOR``, ``VINEJAX_NUM_PROCESSES``,
    ``VINEJAX_PROCESS_ID``).

    Outside a cluster (no arguments, none of those variables, no SLURM or
    Open MPI job) it does nothing, so one script serves a laptop, a multi-GPU
    machine and a cluster.

    Returns:
      True if this call initialized the cluster, False if it already was or
      there is no cluster to join (a single process).
    """
    if jax.distributed.is_initialized():
        return False
    env = os.environ
    ours = ("VINEJAX_COORDINATOR", "VINEJAX_NUM_PROCESSES", "VINEJAX_PROCESS_ID")
    cluster_env = ("SLURM_JOB_ID", "OMPI_COMM_WORLD_SIZE", "PMI_SIZE")
    if (
        coordinator_address is None
        and num_processes is None
        and process_id is None
        and not kwargs
        and not any(k in env for k in ours + cluster_env)
    ):
        return False
    coordinator_address = coordinator_address or env.get("VINEJAX_COORDINATOR")
    if num_processes is None and "VINEJAX_NUM_PROCESSES" in env:
        num_processes = int(env["VINEJAX_NUM_PROCESSES"])
    if process_id is None and "VINEJAX_PROCESS_ID" in env:
        process_id = int(env["VINEJAX_PROCESS_ID"])
    if num_processes is not None and (int(num_processes) != num_processes or num_processes < 1):
        raise ValueError(f"num_processes must be a positive integer, got {num_processes!r}")
    if process_id is not None and num_processes is not None and not 0 <= process_id < num_processes:
        raise ValueError(
            f"process_id must be in [0, num_processes={num_processes}), got {process_id!r}"
        )
    jax.distributed.initialize(
        coordinator_address=coordinator_address,
        num_processes=num_processes,
        process_id=process_id,
        **kwargs,
    )
    return True


def make_mesh(
    geometries: int | None = None,
    scenarios: int = 1,
    *,
    devices: Sequence[jax.Device] | None = None,
) -> Mesh:
    """A 2-D device mesh ``(geometries, scenarios)``.

    Args:
      geometries: devices along the geometry (batch) axis; default: all devices
        divided by ``scenarios``.
      scenarios: devices along the scenario axis (default 1: scenarios replicated).
      devices: devices to use (default ``jax.devices()``: every device of every
        process after :func:`initialize`).

    Returns:
      :class:`jax.sharding.Mesh` with axis names ``("geometries", "scenarios")``.
    """
    devs = list(jax.devices() if devices is None else devices)
    if not devs:
        raise ValueError("devices is empty: give at least one device")
    if int(scenarios) != scenarios or scenarios < 1:
        raise ValueError(f"scenarios must be a positive integer (devices), got {scenarios!r}")
    if geometries is None:
        if len(devs) % scenarios:
            raise ValueError(
                f"{len(devs)} devices cannot be split into a scenarios axis of {scenarios}:"
                " choose a divisor of the device count"
            )
        geometries = len(devs) // scenarios
    if int(geometries) != geometries or geometries < 1:
        raise ValueError(f"geometries must be a positive integer (devices), got {geometries!r}")
    if geometries * scenarios != len(devs):
        raise ValueError(
            f"mesh {geometries} x {scenarios} needs {geometries * scenarios} devices but"
            f" {len(devs)} are given: make the product equal the device count"
        )
    grid = np.asarray(devs, dtype=object).reshape(int(geometries), int(scenarios))
    return Mesh(grid, (GEOMETRY_AXIS, SCENARIO_AXIS))


def mesh_for_devices(n: int | None) -> Mesh | None:
    """The mesh of a command's ``--devices N`` option (geometries over N local devices).

    ``None`` -> ``None`` (the plain single-device call). On CPU, N host devices
    are created when JAX has not started yet (``jax_num_cpu_devices``, the same
    as ``XLA_FLAGS=--xla_force_host_platform_device_count=N``); on GPU the first
    N visible GPUs are used.

    Raises:
      ValueError: N is not a positive integer, or fewer than N devices are
        visible (JAX already started with fewer).
    """
    if n is None:
        return None
    if int(n) != n or n < 1:
        raise ValueError(f"devices must be a positive integer, got {n!r}")
    n = int(n)
    try:
        jax.config.update("jax_num_cpu_devices", n)
    except RuntimeError:  # a backend is already initialized: use what is there
        pass
    devs = jax.devices()
    if len(devs) < n:
        raise ValueError(
            f"{n} devices requested but JAX sees {len(devs)}: JAX had started already; on CPU "
            f"set XLA_FLAGS=--xla_force_host_platform_device_count={n} before running"
        )
    return make_mesh(n, 1, devices=devs[:n])


# --------------------------------------------------------------------------- arrays


def pad_leading(x, multiple: int):
    """Pad the leading axis of ``x`` to a multiple of ``multiple`` by repeating the last row.

    Returns:
      ``(padded (ceil(n / multiple) * multiple, ...), n)`` (numpy).
    """
    x = np.asarray(x)
    if x.ndim == 0:
        raise ValueError("cannot pad a scalar: the array needs a leading (batch) axis")
    n = x.shape[0]
    if n == 0:
        raise ValueError("cannot shard an empty batch (leading axis of length 0)")
    pad = (-n) % int(multiple)
    if pad:
        x = np.concatenate([x, np.repeat(x[-1:], pad, axis=0)], axis=0)
    return x, n


def put(x, mesh: Mesh, spec: P) -> jax.Array:
    """Place a host array (the same full value in every process) on the mesh.

    Uses :func:`jax.make_array_from_callback`, so in a multi-host run each
    process only transfers the shards its own devices hold.
    """
    x = np.asarray(x)
    sharding = NamedSharding(mesh, spec)
    return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])


def gather(x) -> np.ndarray:
    """Fetch a (possibly multi-host) sharded array as one numpy array on every process."""
    if jax.process_count() == 1:
        return np.asarray(x)
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(x, tiled=True))


def shard_leading(tree, mesh: Mesh, axes: str | tuple[str, ...] = (GEOMETRY_AXIS, SCENARIO_AXIS)):
    """Shard every leaf of a batched pytree along its leading axis over ``axes``.

    For design restarts: ``params = shard_leading(stack_params(inits), mesh)``
    then the jitted, vmapped optimizer step runs each restart on the device
    holding it. The leading axis is padded (last restart repeated) to a
    multiple of the devices on ``axes``.

    Returns:
      ``(sharded tree, n)`` with ``n`` the original leading size; cut results
      with ``gather(x)[:n]``.
    """
    axes = (axes,) if isinstance(axes, str) else tuple(axes)
    size = math.prod(mesh.shape[a] for a in axes)
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    if not leaves:
        raise ValueError("tree has no array leaves to shard")
    ns = {np.shape(leaf)[0] if np.ndim(leaf) else None for leaf in leaves}
    if len(ns) != 1 or None in ns:
        raise ValueError(f"all leaves need the same leading (batch) axis; got sizes {sorted(ns)}")
    out, n = [], None
    for leaf in leaves:
        padded, n = pad_leading(leaf, size)
        out.append(put(padded, mesh, P(axes)))
    return jax.tree_util.tree_unflatten(treedef, out), n


def shard_restarts(tree, mesh: Mesh):
    """Place a batched pytree (e.g. stacked design restarts) on the mesh, without padding.

    The hook for :func:`vinejax.design.optimize`: ``params = shard_restarts(params, mesh)``
    after stacking the R restarts; ``jax.vmap(tx.init)`` and the jitted, vmapped
    step then run each restart on the device that holds it, with results
    identical to the unsharded run (the step has no cross-restart reduction).
    The leading axis R is split over the mesh axes ``("geometries", "scenarios")``
    if their device count divides R, else over the larger single axis that
    does, else replicated (every device computes every restart).

    Args:
      tree: pytree whose leaves all have the leading (restart) axis R.
      mesh: from :func:`make_mesh`.

    Returns:
      The same pytree of :class:`jax.Array` sharded on ``mesh``.
    """
    leaves = jax.tree_util.tree_leaves(tree)
    if not leaves:
        raise ValueError("tree has no array leaves to shard")
    ns = {np.shape(leaf)[0] if np.ndim(leaf) else None for leaf in leaves}
    if len(ns) != 1 or None in ns:
        raise ValueError(f"all leaves need the same leading (batch) axis; got sizes {sorted(ns)}")
    (r,) = ns
    candidates = [(GEOMETRY_AXIS, SCENARIO_AXIS), (GEOMETRY_AXIS,), (SCENARIO_AXIS,)]
    candidates.sort(key=lambda axes: -math.prod(mesh.shape[a] for a in axes))
    spec = P()
    for axes in candidates:
        if r % math.prod(mesh.shape[a] for a in axes) == 0:
            spec = P(axes)
            break
    sharding = NamedSharding(mesh, spec)
    return jax.tree_util.tree_map(lambda x: jax.device_put(x, sharding), tree)


def check_mesh(mesh: Mesh) -> None:
    """Refuse anything but a mesh of :func:`make_mesh` (axes ``geometries`` x ``scenarios``)."""
    if not isinstance(mesh, Mesh) or set(mesh.axis_names) != {GEOMETRY_AXIS, SCENARIO_AXIS}:
        raise ValueError(
            "mesh must be a jax.sharding.Mesh with axes ('geometries', 'scenarios'):"
            " build it with vinejax.distributed.make_mesh()"
        )
