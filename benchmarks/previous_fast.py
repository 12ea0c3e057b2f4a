"""The fast method as vinejax computed it before the lag-window rewrite: the reference
of ``bench_srp.py``'s "previous path" row and ``bench_hierarchical.py``'s generic path.

Full-length irfft GCC (:func:`vinejax.srp.lagwindow.gcc`) read by two flat gathers
per pair and a reduction. Kept here, not in the library: the library has one lag
lookup (:func:`vinejax.srp.lagwindow.pair_lookup`).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from vinejax.srp import core


def lag_table(tdoas, fs, interp, n_out):
    """Flat gather indices and weights for linear lag interpolation: ``(G, P)`` each."""
    pos = tdoas * (fs * interp)
    i0 = jnp.floor(pos)
    frac = pos - i0
    i0 = i0.astype(jnp.int32)
    p = tdoas.shape[-1]
    base = (jnp.arange(p, dtype=jnp.int32) * n_out)[None, :]
    idx0 = base + jnp.mod(i0, n_out)
    idx1 = base + jnp.mod(i0 + 1, n_out)
    return idx0, idx1, frac.astype(jnp.float32)


def lag_table_np(mics, grid, field, c, pairs, fs, interp, nfft):
    """:func:`lag_table` of the geometry's TDOAs, computed once in float64 numpy
    (no per-op compilation when a localizer is built)."""
    t = core.tdoa(np.asarray(mics, np.float64), np.asarray(grid, np.float64), field, c, pairs)
    n_out = interp * nfft
    pos = t * (fs * interp)
    i0 = np.floor(pos)
    frac = (pos - i0).astype(np.float32)
    i0 = i0.astype(np.int64)
    base = (np.arange(pairs.shape[0]) * n_out)[None, :]
    idx0 = (base + np.mod(i0, n_out)).astype(np.int32)
    idx1 = (base + np.mod(i0 + 1, n_out)).astype(np.int32)
    return jnp.asarray(idx0), jnp.asarray(idx1), jnp.asarray(frac)


def lookup(gccs, idx0, idx1, frac):
    """Generic lag lookup: pair sum of ``gccs (..., P, L)`` interpolated at :func:`lag_table`
    indices, ``(..., G)`` (two flat gathers; any traced geometry)."""
    flat = gccs.reshape(*gccs.shape[:-2], -1)
    r0 = jnp.take(flat, idx0, axis=-1)
    r1 = jnp.take(flat, idx1, axis=-1)
    return jnp.sum(r0 + frac * (r1 - r0), axis=-1)
