"""Fisher information / Cramer-Rao bounds for a source seen by an array (theory.md 3.1).

Model per rfft bin ``k`` and frame: ``x_k = a_k s_k + n_k`` with
``a_{k,m} = g_m exp(-j w_k tau_m)``, ``s_k ~ CN(0, S)``, ``n_k ~ CN(0, sigma^2 I)``
and per-bin SNR ``s = S / sigma^2`` (the SNR at the reference point, the array
centroid, for white source and noise). With ``w_m = g_m^2`` and ``W = sum w_m``,
``beta_k = s^2 W / (1 + s W)``:

* near field, position ``p`` (``u_m = (p - r_m) / ||p - r_m||``,
  ``ubar = sum w_m u_m / W``)::

      J_p = (2 / c^2) sum_k w_k^2 beta_k  sum_m w_m (u_m - ubar)(u_m - ubar)^T

* far field, 2D azimuth ``phi`` (``u_perp = (-sin phi, cos phi)``, weighted
  centroid ``rbar``)::

      J_phi = (2 / c^2) sum_k w_k^2 beta_k  sum_m w_m ((r_m - rbar) . u_perp)^2

Gains ``g_m`` are treated as known (``r_ref / r_m`` in the near field, 1 in the
far field), so the level-difference information is ignored. A deployment mask
multiplies ``w_m``. :func:`fim_autodiff` evaluates the Slepian-Bangs formula
``J_ij = sum_k tr(R^-1 dR/di R^-1 dR/dj)`` with ``R_k = S a a^H + sigma^2 I``
by automatic differentiation; it agrees with the closed forms (tests) and can
take any other model.

The CRB is a local, high-SNR bound: it ignores mirror and sidelobe outliers,
which dominate the SRP error of poor geometries. It is therefore offered as an
alternative design objective and as a regularizer, not as the main objective.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from vinejax.srp import SPEED_OF_SOUND

__all__ = [
    "omega_sq_sum",
    "fim_near",
    "fim_far",
    "fim_autodiff",
    "crb_near",
    "crb_far",
    "make_crb_objective",
]


def omega_sq_sum(bins: np.ndarray, fs: float, nfft: int, snr_db: Any, n_mics_w: Any) -> jax.Array:
    """``sum_k w_k^2 beta_k`` over the bins for per-bin SNR ``snr_db`` and total weight ``W``."""
    omega = jnp.asarray(2 * np.pi * np.asarray(bins) * fs / nfft, jnp.float32)
    s = 10.0 ** (jnp.asarray(snr_db, jnp.float32) / 10.0)
    beta = s * s * n_mics_w / (1.0 + s * n_mics_w)
    return jnp.sum(omega * omega) * beta


def _check_mics(mics: Any) -> jax.Array:
    m = jnp.asarray(mics, jnp.float32)
    if m.ndim != 2 or m.shape[1] != 2 or m.shape[0] < 2:
        raise ValueError(f"mics must have shape (M, 2) with M >= 2 (metres); got {m.shape}")
    return m


def fim_near(
    mics: Any,
    source: Any,
    snr_db: Any,
    bins: np.ndarray,
    *,
    fs: float,
    nfft: int,
    mask: Any = None,
    n_frames: int = 1,
    c: float = SPEED_OF_SOUND,
) -> jax.Array:
    """Closed-form near-field FIM ``(2, 2)`` (1/m^2) of the source position.

    Args:
      mics: ``(M, 2)`` positions (m); the reference point is the origin.
      source: ``(2,)`` position (m).
      snr_db: per-bin SNR at the origin (dB).
      bins: rfft bin indices used. fs, nfft: sample rate (Hz), frame length.
      mask: ``(M,)`` deployment weights (default all ones).
      n_frames: independent frames.
      c: speed of sound (m/s).
    """
    mics = _check_mics(mics)
    p = jnp.asarray(source, jnp.float32)
    mask = jnp.ones(mics.shape[0]) if mask is None else jnp.asarray(mask, jnp.float32)
    d = p - mics
    r = jnp.sqrt(jnp.sum(d * d, axis=-1) + 1e-12)
    u = d / r[:, None]
    g = jnp.sqrt(jnp.sum(p * p) + 1e-12) / r
    w = mask * g * g
    big_w = jnp.sum(w)
    ubar = jnp.sum(w[:, None] * u, axis=0) / big_w
    du = u - ubar
    geo = jnp.einsum("m,mi,mj->ij", w, du, du)
    return (2.0 / c**2) * n_frames * omega_sq_sum(bins, fs, nfft, snr_db, big_w) * geo


def fim_far(
    mics: Any,
    direction: Any,
    snr_db: Any,
    bins: np.ndarray,
    *,
    fs: float,
    nfft: int,
    mask: Any = None,
    n_frames: int = 1,
    c: float = SPEED_OF_SOUND,
) -> jax.Array:
    """Closed-form 2D far-field FIM ``()`` (1/rad^2) of the azimuth of ``direction (2,)``."""
    mics = _check_mics(mics)
    u = jnp.asarray(direction, jnp.float32)
    mask = jnp.ones(mics.shape[0]) if mask is None else jnp.asarray(mask, jnp.float32)
    w = mask
    big_w = jnp.sum(w)
    rbar = jnp.sum(w[:, None] * mics, axis=0) / big_w
    uperp = jnp.stack([-u[1], u[0]])
    proj = (mics - rbar) @ uperp
    geo = jnp.sum(w * proj * proj)
    return (2.0 / c**2) * n_frames * omega_sq_sum(bins, fs, nfft, snr_db, big_w) * geo


def fim_autodiff(
    mics: Any,
    theta: Any,
    snr_db: float,
    bins: np.ndarray,
    *,
    fs: float,
    nfft: int,
    field: str = "near",
    mask: Any = None,
    n_frames: int = 1,
    c: float = SPEED_OF_SOUND,
) -> jax.Array:
    """Slepian-Bangs FIM by autodiff of ``R_k(theta)`` (any M; small cases).

    ``theta`` is the position ``(2,)`` (near) or the azimuth ``(1,)`` in radians (far).
    Gains are held at their value at ``theta`` (known gains), as in the closed forms.
    Returns ``(2, 2)`` or ``(1, 1)``.
    """
    mics = _check_mics(mics)
    theta = jnp.atleast_1d(jnp.asarray(theta, jnp.float32))
    mask = jnp.ones(mics.shape[0]) if mask is None else jnp.asarray(mask, jnp.float32)
    omega = jnp.asarray(2 * np.pi * np.asarray(bins) * fs / nfft, jnp.float32)
    s = 10.0 ** (snr_db / 10.0)
    if field == "near":
        r0 = jnp.sqrt(jnp.sum((theta - mics) ** 2, axis=-1))
        g = jnp.sqrt(jnp.sum(theta * theta)) / r0
    else:
        g = jnp.ones(mics.shape[0])
    g = jax.lax.stop_gradient(g) * jnp.sqrt(mask)

    def tau_of(th):
        if field == "near":
            return jnp.sqrt(jnp.sum((th - mics) ** 2, axis=-1)) / c
        u = jnp.stack([jnp.cos(th[0]), jnp.sin(th[0])])
        return -(mics @ u) / c

    def cov(th):
        a = g[None, :] * jnp.exp(-1j * omega[:, None] * tau_of(th)[None, :])  # (K, M)
        eye = jnp.eye(mics.shape[0], dtype=jnp.complex64)
        return s * a[:, :, None] * jnp.conj(a[:, None, :]) + eye  # (K, M, M)

    r = cov(theta)
    dr = jax.jacfwd(cov)(theta)  # (K, M, M, n)
    rinv = jnp.linalg.inv(r)
    a = jnp.einsum("kab,kbcn->kacn", rinv, dr)
    j = jnp.einsum("kabi,kbaj->ij", a, a).real
    return n_frames * j


def crb_near(fim: jax.Array, eps: float = 1e-9) -> jax.Array:
    """RMS position bound ``sqrt(tr J^-1)`` (m) from a ``(..., 2, 2)`` FIM (regularised)."""
    a, b, d = fim[..., 0, 0], fim[..., 0, 1], fim[..., 1, 1]
    scale = jax.lax.stop_gradient(a + d) * eps + 1e-30
    a, d = a + scale, d + scale
    det = a * d - b * b
    return jnp.sqrt((a + d) / det)


def crb_far(fim: jax.Array, eps: float = 1e-9) -> jax.Array:
    """RMS azimuth bound ``sqrt(1 / J)`` (rad), regularised for a blind direction."""
    return jnp.sqrt(1.0 / (fim + eps * jax.lax.stop_gradient(jnp.max(fim)) + 1e-30))


def make_crb_objective(scenarios, spec, config, masks, weights):
    """Stage- and scenario-averaged CRB term ``f(mics) -> ()`` for the design loss.

    ``near_weight * mean_s sqrt(tr CRB_p) + far_weight * mean_s sqrt(CRB_phi)``, each
    a stage-weighted mean (m and rad). The bound is taken over one frame with the
    objective's bins; it is averaged over the same scenarios as the SRP term
    (``fn(mics, scenarios=None)``: the built-in draw, or a draw of the same shapes).
    """
    bins = config.bins()
    masks = jnp.asarray(masks)
    wt = jnp.asarray(weights)
    kw = dict(fs=float(config.fs), nfft=int(config.frame_len), c=float(config.c))

    def fn(mics, scen=None):
        scen = scenarios if scen is None else scen
        total = 0.0
        if scenarios.n_near and config.near_weight > 0:
            f = jax.vmap(
                lambda m: jax.vmap(lambda p, r: fim_near(mics, p, r, bins, mask=m, **kw))(
                    scen.near_source, scen.near_snr
                )
            )(masks)  # (T, S, 2, 2)
            total = total + config.near_weight * jnp.sum(wt * jnp.mean(crb_near(f), axis=1))
        if scenarios.n_far and config.far_weight > 0:
            f = jax.vmap(
                lambda m: jax.vmap(lambda u, r: fim_far(mics, u, r, bins, mask=m, **kw))(
                    scen.far_direction, scen.far_snr
                )
            )(masks)
            total = total + config.far_weight * jnp.sum(wt * jnp.mean(crb_far(f), axis=1))
        return jnp.asarray(total)

    return fn
