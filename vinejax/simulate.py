"""Microphone-array signal simulation with realistic impairments.

The model follows the paper's lab experiment (section IV-A): a loudspeaker plays
standard Gaussian white noise, 44.1 kHz, 2048-sample frames, with a constant
ambient noise floor (ventilation ducts, equipment), and the SNR is the ratio of
source to noise power *measured at the centre of the array*.

Signal model (per microphone ``m``, everything relative to a reference point
``r_ref``, by default the centroid of the microphones)::

    x_m(t) = g_m (h_m * s)(t - tau_m) + ambient_m(t) + sensor_m(t)

* near field (``field="near"``, ``source`` is a position in metres): point
  source with spherical spreading, ``tau_m = (||p - r_m|| - ||p - r_ref||) / c``
  and ``g_m = ||p - r_ref|| / ||p - r_m||``;
* far field (``field="far"``, ``source`` is a unit vector pointing towards the
  source): plane wave, ``tau_m = -(r_m - r_ref) . u / c`` and ``g_m = 1``.

So a (virtual) microphone at the reference point receives exactly the source
signal ``s``, whose power ``P_s`` is 1 for the default unit-variance white
Gaussian source (or ``mean(signal**2)`` for a given ``signal``). The ambient
noise has total power ``P_s * 10**(-snr_db / 10)`` at the reference point; this
is the paper's SNR (source and noise are both spectrally white here, so the
broadband ratio equals the paper's A-weighted one; a ``transfer`` response is
applied after, like the vine body acting on a field the sound level meter
measured in free air). Ambient noise is

* ``noise="diffuse"``: a homogeneous isotropic field (same power at every
  microphone) with the spatial coherence of spherically isotropic noise,
  ``sin(w d / c) / (w d / c)`` (``diffuse_dim=3``), or of cylindrically
  isotropic noise, ``J0(w d / c)`` (``diffuse_dim=2``), between microphones a
  distance ``d`` apart;
* ``noise="white"``: spatially white noise, independent per microphone;
* ``noise="none"``: no background field;
* ``noise_sources``: ``K`` directional noise sources (e.g. ventilation ducts),
  point sources of independent white Gaussian noise with the same exact delays
  and ``1/r`` spreading as the source. They take the fraction
  ``noise_source_fraction`` of the ambient power at the reference point (all of
  it when ``noise="none"``); the background field takes the rest.

``sensor_noise_db`` adds spatially white microphone self-noise at
``P_s * 10**(-sensor_noise_db / 10)`` per microphone. It is not part of the
SNR, as a sound level meter at the array centre does not see it.

Two synthesis paths:

* :func:`simulate_signals` -- one long recording ``(M, T)`` with *linear* exact
  fractional delays (frequency-domain phase shift on a zero-padded FFT of the
  whole signal, cropped), for adjacent frames as in the paper.
* :func:`simulate_frames` / :func:`simulate_spectra` -- ``L`` independent
  frames synthesised per frame in the frequency domain, jit-able, ``vmap``-able
  over the SNR and differentiable w.r.t. the microphone and source positions.
  Delays are *circular* within a frame: exact fractional delays of a periodic
  band-limited frame.

Randomness: an explicit ``jax.random`` key. Each component (source, background
field, directional sources, sensor noise) draws from its own sub-key
(``fold_in(key, i)``), so with the same key the realisations do not change with
the SNR or with which other components are on (common random numbers; the
source frames of :func:`simulate_frames` also stay the same across geometries
with the same frame shape). The two synthesis paths draw different
realisations of the same model.

Microphone position error: simulate with the *true* array and localize with
:func:`perturb_mics` of it (or the reverse).

Placement acoustics (wall / body / tail) plug in through ``transfer``: a
per-microphone complex frequency response ``(M, F)`` applied to the source term
only (the ambient field is not filtered), given either as an array or as a
callable ``transfer(freqs (F,) Hz, mics (M, D), source (D,)) -> (M, F)``
complex. A callable can also add extra propagation paths, e.g.
``1 + a * exp(-1j * 2 * pi * freqs * extra_delay)``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from vinejax.constants import SPEED_OF_SOUND
from vinejax.grids import direction

__all__ = [
    "SPEED_OF_SOUND",
    "FIELDS",
    "NOISE_KINDS",
    "direction",
    "propagation",
    "diffuse_coherence",
    "diffuse_mixing",
    "simulate_signals",
    "simulate_frames",
    "simulate_spectra",
    "perturb_mics",
    "PLACEMENT_MODELS",
    "PlacementModel",
    "placement_model",
    "mass_law_transmission",
    "cylinder_response",
]

FIELDS = ("near", "far")
NOISE_KINDS = ("diffuse", "white", "none")

#: ``transfer(freqs (F,) Hz, mics (M, D), source (D,)) -> (M, F)`` complex response.
TransferFn = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]

# Sub-key stream ids (fold_in), one per random component.
_K_SOURCE, _K_AMBIENT, _K_DIRECTIONAL, _K_SENSOR = 0, 1, 2, 3
# Diagonal loading of the coherence matrix before its Cholesky factorisation.
_LOADING = 1e-6
# rfft bins per chunk when mixing diffuse noise for long signals.
_DIFFUSE_CHUNK = 8192
# Extra zero padding (samples) for a given signal, so edge ringing does not wrap.
_PAD_MARGIN = 256


# ----------------------------------------------------------------------------
# validation helpers (value checks only on concrete arrays, so tracing works)
# ----------------------------------------------------------------------------


def _is_tracer(x) -> bool:
    return isinstance(x, jax.core.Tracer)


def _concrete(x) -> np.ndarray | None:
    """float64 numpy copy of ``x`` if it is concrete, else None (traced)."""
    if _is_tracer(x):
        return None
    return np.asarray(x, dtype=np.float64)


def _shape(x) -> tuple[int, ...]:
    return tuple(np.shape(x))


def _check_finite(name: str, x) -> None:
    v = _concrete(x)
    if v is not None and not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must contain only finite values; got {v!r}")


def _check_geometry(mics, source, field: str, reference, c: float):
    if field not in FIELDS:
        raise ValueError(f"field must be one of {FIELDS}; got {field!r}")
    ms = _shape(mics)
    if len(ms) != 2 or ms[0] < 1 or ms[1] not in (2, 3):
        raise ValueError(
            f"mics must have shape (M, D) with M >= 1 and D in (2, 3) (metres); got shape {ms}"
        )
    dim = ms[1]
    if _shape(source) != (dim,):
        raise ValueError(
            f"source must have shape ({dim},) to match mics (M, {dim}); got shape {_shape(source)}"
        )
    _check_finite("mics", mics)
    _check_finite("source", source)
    if reference is not None:
        if _shape(reference) != (dim,):
            raise ValueError(
                f"reference must be None (centroid of mics) or have shape ({dim},); "
                f"got shape {_shape(reference)}"
            )
        _check_finite("reference", reference)
    if not (isinstance(c, int | float) and math.isfinite(c) and c > 0):
        raise ValueError(f"c (speed of sound, m/s) must be a finite number > 0; got {c!r}")
    m, s = _concrete(mics), _concrete(source)
    if m is None or s is None:
        return
    if field == "far":
        nrm = float(np.linalg.norm(s))
        if abs(nrm - 1.0) > 1e-3:
            raise ValueError(
                "source must be a unit vector towards the source for field='far' "
                f"(use direction(az, el)); got norm {nrm:.6g}"
            )
    else:
        if np.min(np.linalg.norm(m - s, axis=-1)) < 1e-6:
            raise ValueError("source coincides with a microphone; move it (near-field 1/r gain)")
        ref = np.mean(m, axis=0) if reference is None else _concrete(reference)
        if ref is not None and np.linalg.norm(s - ref) < 1e-6:
            raise ValueError(
                "source coincides with the reference point (array centre), where the SNR is "
                "defined; move the source or pass another reference"
            )


def _check_positive(name: str, value, *, integer: bool = False, minimum: float = 0.0):
    if integer:
        ok = isinstance(value, int | np.integer) and not isinstance(value, bool)
        if not ok or value < minimum:
            raise ValueError(f"{name} must be an integer >= {int(minimum)}; got {value!r}")
    else:
        if _is_tracer(value):
            raise ValueError(f"{name} must be a concrete number (it sets shapes); got a tracer")
        try:
            v = float(value)
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be a finite number > 0; got {value!r}") from None
        if not (math.isfinite(v) and v > minimum):
            raise ValueError(f"{name} must be a finite number > {minimum}; got {value!r}")


def _check_noise_args(
    noise: str,
    diffuse_dim,
    dim: int,
    snr_db,
    sensor_noise_db,
    noise_sources,
    noise_source_fraction,
    noise_source_weights,
    mics,
    reference,
    snr_shapes: tuple[tuple[int, ...], ...] = ((),),
) -> int:
    if noise not in NOISE_KINDS:
        raise ValueError(f"noise must be one of {NOISE_KINDS}; got {noise!r}")
    if diffuse_dim is None:
        diffuse_dim = dim
    if diffuse_dim not in (2, 3):
        raise ValueError(
            "diffuse_dim must be None (= D), 3 (spherical sin(x)/x coherence) or "
            f"2 (cylindrical J0 coherence); got {diffuse_dim!r}"
        )
    if _shape(snr_db) not in snr_shapes:
        raise ValueError(f"snr_db must have shape in {snr_shapes}; got shape {_shape(snr_db)}")
    _check_finite("snr_db", snr_db)
    if sensor_noise_db is not None:
        if _shape(sensor_noise_db) != ():
            raise ValueError(
                f"sensor_noise_db must be None or a scalar (dB); got {sensor_noise_db}"
            )
        _check_finite("sensor_noise_db", sensor_noise_db)
    f = _concrete(noise_source_fraction)
    if _shape(noise_source_fraction) != () or (f is not None and not (0.0 <= f <= 1.0)):
        raise ValueError(
            f"noise_source_fraction must be a scalar in [0, 1]; got {noise_source_fraction!r}"
        )
    if noise_sources is None:
        if noise_source_weights is not None:
            raise ValueError("noise_source_weights given without noise_sources; pass both")
        return diffuse_dim
    ns = _shape(noise_sources)
    if len(ns) != 2 or ns[0] < 1 or ns[1] != dim:
        raise ValueError(
            f"noise_sources must have shape (K, {dim}) (positions in metres, K >= 1); got {ns}"
        )
    _check_finite("noise_sources", noise_sources)
    if noise_source_weights is not None:
        if _shape(noise_source_weights) != (ns[0],):
            raise ValueError(
                f"noise_source_weights must have shape ({ns[0]},); "
                f"got {_shape(noise_source_weights)}"
            )
        w = _concrete(noise_source_weights)
        if w is not None and (not np.all(np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0):
            raise ValueError(
                f"noise_source_weights must be finite, >= 0, with a positive sum; got {w}"
            )
    q, m = _concrete(noise_sources), _concrete(mics)
    if q is not None and m is not None:
        ref = np.mean(m, axis=0) if reference is None else _concrete(reference)
        pts = m if ref is None else np.vstack([m, ref[None]])
        d = np.linalg.norm(q[:, None, :] - pts[None], axis=-1)
        if np.min(d) < 1e-6:
            raise ValueError(
                "noise_sources must not coincide with a microphone or the reference point"
            )
    return diffuse_dim


def _check_transfer(transfer, n_mics: int, n_bins: int | None):
    """Split ``transfer`` into (static callable, dynamic array); check array shape."""
    if transfer is None:
        return None, None
    if callable(transfer):
        return transfer, None
    shp = _shape(transfer)
    ok = len(shp) in (1, 2) and shp[-1] >= 2 and (len(shp) == 1 or shp[0] in (1, n_mics))
    if n_bins is not None:
        ok = ok and shp[-1] == n_bins
    if not ok:
        want = f"(M, {n_bins}) or ({n_bins},)" if n_bins else "(M, F_t) or (F_t,), F_t >= 2"
        raise ValueError(
            f"transfer must be None, a callable (freqs, mics, source) -> (M, F), or a complex "
            f"array of shape {want} (M = {n_mics}); got shape {shp}"
        )
    if not _is_tracer(transfer) and not np.all(np.isfinite(np.asarray(transfer))):
        raise ValueError("transfer must contain only finite values")
    return None, transfer


# ----------------------------------------------------------------------------
# propagation and noise fields (pure jax)
# ----------------------------------------------------------------------------


def _norm(x, axis=-1):
    """Euclidean norm with a finite gradient at 0."""
    ss = jnp.sum(x * x, axis=axis)
    safe = jnp.where(ss > 0, ss, 1.0)
    return jnp.where(ss > 0, jnp.sqrt(safe), 0.0)


def _reference(mics, reference):
    return jnp.mean(mics, axis=0) if reference is None else jnp.asarray(reference, mics.dtype)


def _point_delays_gains(mics, points, reference, c):
    """Delays (s) and 1/r gains of point emitters, relative to the reference.

    mics (M, D), points (..., D) -> tau (..., M), gain (..., M).
    """
    r = _norm(points[..., None, :] - mics)  # (..., M)
    r_ref = _norm(points - reference)[..., None]  # (..., 1)
    r_safe = jnp.maximum(r, 1e-6)
    return (r - r_ref) / c, r_ref / r_safe


def propagation(
    mics,
    source,
    *,
    field: str = "near",
    reference=None,
    c: float = SPEED_OF_SOUND,
) -> tuple[jax.Array, jax.Array]:
    """Relative delays and gains of the source at each microphone.

    Args:
      mics: ``(M, D)`` true microphone positions, metres.
      source: ``(D,)`` source position (near) or unit vector towards it (far).
      field: ``"near"`` (point source, ``1/r``) or ``"far"`` (plane wave).
      reference: ``(D,)`` point where delay 0 and gain 1 hold (default:
        centroid of ``mics``).
      c: speed of sound, m/s.

    Returns:
      ``(tau (M,) seconds, gain (M,))``: near ``tau_m = (r_m - r_ref) / c``,
      ``g_m = r_ref / r_m``; far ``tau_m = -(r_m - r_ref) . u / c``, ``g_m = 1``.
    """
    mics = jnp.asarray(mics, jnp.float32)
    source = jnp.asarray(source, jnp.float32)
    ref = _reference(mics, reference)
    if field == "near":
        return _point_delays_gains(mics, source, ref, c)
    if field == "far":
        u = source / _norm(source)
        return -((mics - ref) @ u) / c, jnp.ones(mics.shape[0], mics.dtype)
    raise ValueError(f"field must be one of {FIELDS}; got {field!r}")


def j0(x):
    """Bessel J0 for real ``x`` (float32-accurate to ~1e-6).

    Rational approximation for ``|x| < 8`` and Hankel asymptotic form beyond
    (Numerical Recipes ``bessj0``). ``jax.scipy.special.bessel_jn`` returns NaN
    near 0 and diverges for large arguments in jax 0.10, so it is not used.
    """
    ax = jnp.abs(x)
    y = x * x
    p1 = 57568490574.0 + y * (
        -13362590354.0
        + y * (651619640.7 + y * (-11214424.18 + y * (77392.33017 - y * 184.9052456)))
    )
    q1 = 57568490411.0 + y * (
        1029532985.0 + y * (9494680.718 + y * (59272.64853 + y * (267.8532712 + y)))
    )
    small = p1 / q1
    axs = jnp.maximum(ax, 8.0)
    z = 8.0 / axs
    zz = z * z
    xx = axs - 0.785398164
    p2 = 1.0 + zz * (
        -0.1098628627e-2 + zz * (0.2734510407e-4 + zz * (-0.2073370639e-5 + zz * 0.2093887211e-6))
    )
    q2 = -0.1562499995e-1 + zz * (
        0.1430488765e-3 + zz * (-0.6911147651e-5 + zz * (0.7621095161e-6 - zz * 0.934935152e-7))
    )
    large = jnp.sqrt(0.636619772 / axs) * (jnp.cos(xx) * p2 - z * jnp.sin(xx) * q2)
    return jnp.where(ax < 8.0, small, large)


def diffuse_coherence(mics, freqs, *, dim: int = 3, c: float = SPEED_OF_SOUND) -> jax.Array:
    """Spatial coherence matrix of an isotropic diffuse noise field.

    Args:
      mics: ``(M, D)`` microphone positions, metres.
      freqs: ``(F,)`` frequencies, Hz.
      dim: 3 for spherically isotropic noise, ``sin(w d/c) / (w d/c)``; 2 for
        cylindrically isotropic noise, ``J0(w d/c)``.
      c: speed of sound, m/s.

    Returns:
      ``(F, M, M)`` real coherence matrices (ones on the diagonal).
    """
    mics = jnp.asarray(mics, jnp.float32)
    d = _norm(mics[:, None, :] - mics[None, :, :])  # (M, M)
    x = 2.0 * jnp.pi * jnp.asarray(freqs, jnp.float32)[:, None, None] * d[None] / c
    if dim == 3:
        return jnp.sinc(x / jnp.pi)
    if dim == 2:
        return j0(x)
    raise ValueError(f"dim must be 2 or 3; got {dim!r}")


def diffuse_mixing(
    mics: jax.Array,
    freqs: jax.Array,
    *,
    dim: int = 3,
    c: float = SPEED_OF_SOUND,
    loading: float = _LOADING,
) -> jax.Array:
    """``(F, M, M)`` real factor ``A`` with ``A A^T = Gamma(f)``: colours white noise diffuse.

    ``A z`` with ``z`` white (iid circular Gaussian per microphone and bin) has the
    coherence :func:`diffuse_coherence` and unit power at every microphone. ``A`` is
    the lower Cholesky factor of ``Gamma + loading I`` (the loading keeps the
    nearly rank-one coherence of low frequencies or close microphones positive
    definite), rows renormalised to unit norm. It is written out in ``jnp`` ops, one
    column at a time (M is small): about 7x faster than batched LAPACK ``eigh`` for
    the millions of 5 x 5 matrices of a batch evaluation, and free of jaxlib 0.10's
    CPU ``eigh`` thread-pool deadlock when several of them run at once. No gradient
    flows through it (the geometry is ``stop_gradient``-ed).

    Args:
      mics: ``(M, D)`` true microphone positions (m).
      freqs: ``(F,)`` frequencies (Hz).
      dim: 3 (spherically isotropic) or 2 (cylindrically isotropic) noise.
      c: speed of sound (m/s).
      loading: diagonal loading (relative to the unit diagonal), > 0.

    Returns:
      ``(F, M, M)`` float32 lower-triangular factors, unit row norms.
    """
    if not loading > 0:
        raise ValueError(f"loading must be > 0; got {loading!r}")
    mics = jax.lax.stop_gradient(jnp.asarray(mics, jnp.float32))
    gamma = diffuse_coherence(mics, freqs, dim=dim, c=c)
    m = gamma.shape[-1]
    gamma = gamma + loading * jnp.eye(m, dtype=gamma.dtype)
    chol = jnp.zeros_like(gamma)
    for j in range(m):
        row = chol[:, j, :j]
        d = jnp.sqrt(jnp.maximum(gamma[:, j, j] - jnp.sum(row * row, axis=-1), 1e-8))
        chol = chol.at[:, j, j].set(d)
        if j + 1 < m:
            below = gamma[:, j + 1 :, j] - jnp.einsum("kij,kj->ki", chol[:, j + 1 :, :j], row)
            chol = chol.at[:, j + 1 :, j].set(below / d[:, None])
    return chol / jnp.maximum(jnp.sqrt(jnp.sum(chol * chol, axis=-1, keepdims=True)), 1e-12)


def _diffuse_mix(z, mics, freqs, c, dim, chunk: int = _DIFFUSE_CHUNK):
    """Colour independent spectra ``z (..., M, F)`` with the diffuse coherence.

    The geometry enters through ``stop_gradient(mics)`` (:func:`diffuse_mixing`):
    factorisation gradients are unstable at degenerate coherence matrices, so design
    gradients flow through the source (and directional-noise) delays, not the
    coherence.
    """
    n_bins = z.shape[-1]

    def mix(zc, fc):
        a = diffuse_mixing(mics, fc, dim=dim, c=c)  # (C, M, M) real
        return jnp.einsum("fmj,...jf->...mf", a.astype(zc.dtype), zc)

    if n_bins <= chunk:
        return mix(z, freqs)
    n_ch = -(-n_bins // chunk)
    pad = n_ch * chunk - n_bins
    zp = jnp.pad(z, [(0, 0)] * (z.ndim - 1) + [(0, pad)])
    fp = jnp.pad(freqs, (0, pad))
    zc = jnp.moveaxis(zp.reshape(*z.shape[:-1], n_ch, chunk), -2, 0)
    out = jax.lax.map(lambda args: mix(*args), (zc, fp.reshape(n_ch, chunk)))
    return jnp.moveaxis(out, 0, -2).reshape(*z.shape[:-1], n_ch * chunk)[..., :n_bins]


def _transfer_response(transfer_fn, transfer_arr, freqs, mics, source, fs):
    """``(M or 1, F)`` complex response of the source path, or None."""
    if transfer_fn is not None:
        return jnp.asarray(transfer_fn(freqs, mics, source), jnp.complex64)
    if transfer_arr is None:
        return None
    h = jnp.atleast_2d(jnp.asarray(transfer_arr, jnp.complex64))
    if h.shape[-1] == freqs.shape[0]:
        return h
    ft = jnp.linspace(0.0, fs / 2.0, h.shape[-1])
    interp = jax.vmap(lambda row: jnp.interp(freqs, ft, row))
    return (interp(jnp.real(h)) + 1j * interp(jnp.imag(h))).astype(jnp.complex64)


def _hermitian(x, n: int):
    """Make DC (and Nyquist for even ``n``) bins real, as ``rfft`` of a real signal gives."""
    x = x.at[..., 0].set(jnp.real(x[..., 0]).astype(x.dtype))
    if n % 2 == 0:
        x = x.at[..., -1].set(jnp.real(x[..., -1]).astype(x.dtype))
    return x


def _white_spectra(key, shape, n):
    """rfft of unit-variance white Gaussian noise of length ``n``: ``(*shape, n//2+1)``."""
    return jnp.fft.rfft(jax.random.normal(key, (*shape, n), jnp.float32), axis=-1)


def _synthesize(
    key,
    mics,
    source,
    reference,
    snr_db,
    sensor_noise_db,
    noise_sources,
    noise_source_weights,
    noise_source_fraction,
    signal_spec,
    signal_power,
    transfer_arr,
    *,
    fs: float,
    n: int,
    lead: tuple[int, ...],
    field: str,
    noise: str,
    diffuse_dim: int,
    transfer_fn,
    c: float,
    time_domain_white: bool,
):
    """Spectra ``(*lead, M, n//2+1)`` of source + ambient (+ sensor) on an ``n``-point FFT.

    ``signal_spec``: ``(*lead, F)`` spectrum of the source at the reference point
    or None (white Gaussian from the key). When ``time_domain_white`` the white
    background and sensor noise are left out (the caller adds them in time).
    Returns (spectra, white_background_std, sensor_std).
    """
    mics = jnp.asarray(mics, jnp.float32)
    source = jnp.asarray(source, jnp.float32)
    n_mics = mics.shape[0]
    n_bins = n // 2 + 1
    freqs = jnp.arange(n_bins, dtype=jnp.float32) * (fs / n)
    omega = 2.0 * jnp.pi * freqs
    ref = _reference(mics, reference)

    if signal_spec is None:
        s_spec = _white_spectra(jax.random.fold_in(key, _K_SOURCE), lead, n)
        p_s = jnp.float32(1.0)
    else:
        s_spec, p_s = signal_spec, signal_power
    tau, gain = propagation(mics, source, field=field, reference=ref, c=c)
    steer = gain[:, None] * jnp.exp(-1j * omega[None, :] * tau[:, None])  # (M, F)
    h = _transfer_response(transfer_fn, transfer_arr, freqs, mics, source, fs)
    if h is not None:
        steer = steer * h
    x = steer * s_spec[..., None, :]  # (*lead, M, F)

    snr = jnp.asarray(snr_db, jnp.float32)
    noise_pow = p_s * 10.0 ** (-snr / 10.0)  # () or (L,)
    if noise_pow.ndim == 1:
        noise_pow = noise_pow[:, None, None]
    frac = jnp.asarray(noise_source_fraction, jnp.float32)
    if noise_sources is None:
        bg_pow = noise_pow
    elif noise == "none":
        bg_pow, dir_pow = 0.0, noise_pow
    else:
        bg_pow, dir_pow = (1.0 - frac) * noise_pow, frac * noise_pow

    k_amb = jax.random.fold_in(key, _K_AMBIENT)
    white_std = jnp.float32(0.0)
    if noise == "diffuse":
        z = _white_spectra(k_amb, (*lead, n_mics), n)
        x = x + jnp.sqrt(bg_pow) * _diffuse_mix(z, mics, freqs, c, diffuse_dim)
    elif noise == "white":
        if time_domain_white:
            white_std = jnp.sqrt(bg_pow)
        else:
            x = x + jnp.sqrt(bg_pow) * _white_spectra(k_amb, (*lead, n_mics), n)

    if noise_sources is not None:
        q = jnp.asarray(noise_sources, jnp.float32)
        n_src = q.shape[0]
        if noise_source_weights is None:
            w = jnp.full((n_src,), 1.0 / n_src, jnp.float32)
        else:
            w = jnp.asarray(noise_source_weights, jnp.float32)
            w = w / jnp.sum(w)
        tau_k, g_k = _point_delays_gains(mics, q, ref, c)  # (K, M)
        steer_k = g_k[..., None] * jnp.exp(-1j * omega * tau_k[..., None])  # (K, M, F)
        steer_k = steer_k * jnp.sqrt(w)[:, None, None]
        qs = _white_spectra(jax.random.fold_in(key, _K_DIRECTIONAL), (*lead, n_src), n)
        x = x + jnp.sqrt(dir_pow) * jnp.einsum("kmf,...kf->...mf", steer_k, qs)

    sensor_std = jnp.float32(0.0)
    if sensor_noise_db is not None:
        sensor_std = jnp.sqrt(p_s * 10.0 ** (-jnp.asarray(sensor_noise_db, jnp.float32) / 10.0))
        if not time_domain_white:
            k_sen = jax.random.fold_in(key, _K_SENSOR)
            x = x + sensor_std * _white_spectra(k_sen, (*lead, n_mics), n)
    return _hermitian(x.astype(jnp.complex64), n), white_std, sensor_std


# ----------------------------------------------------------------------------
# frames (jit-able, differentiable)
# ----------------------------------------------------------------------------


@partial(
    jax.jit,
    static_argnames=(
        "fs",
        "n_frames",
        "frame_len",
        "field",
        "noise",
        "diffuse_dim",
        "transfer_fn",
        "c",
    ),
)
def _frames_spectra(
    key,
    mics,
    source,
    reference,
    snr_db,
    sensor_noise_db,
    noise_sources,
    noise_source_weights,
    noise_source_fraction,
    signal,
    transfer_arr,
    *,
    fs,
    n_frames,
    frame_len,
    field,
    noise,
    diffuse_dim,
    transfer_fn,
    c,
):
    if signal is None:
        spec, power = None, None
    else:
        sig = jnp.broadcast_to(jnp.asarray(signal, jnp.float32), (n_frames, frame_len))
        spec, power = jnp.fft.rfft(sig, axis=-1), jnp.mean(sig * sig)
    x, _, _ = _synthesize(
        key,
        mics,
        source,
        reference,
        snr_db,
        sensor_noise_db,
        noise_sources,
        noise_source_weights,
        noise_source_fraction,
        spec,
        power,
        transfer_arr,
        fs=fs,
        n=frame_len,
        lead=(n_frames,),
        field=field,
        noise=noise,
        diffuse_dim=diffuse_dim,
        transfer_fn=transfer_fn,
        c=c,
        time_domain_white=False,
    )
    return x


def _frames_impl(
    key: jax.Array,
    mics,
    source,
    fs: float,
    n_frames: int,
    frame_len: int = 2048,
    *,
    snr_db=13.0,
    field: str = "near",
    noise: str = "diffuse",
    diffuse_dim: int | None = None,
    sensor_noise_db=None,
    noise_sources=None,
    noise_source_fraction=0.5,
    noise_source_weights=None,
    signal=None,
    transfer=None,
    reference=None,
    c: float = SPEED_OF_SOUND,
) -> jax.Array:
    _check_positive("fs", fs)
    _check_positive("n_frames", n_frames, integer=True, minimum=1)
    _check_positive("frame_len", frame_len, integer=True, minimum=2)
    _check_geometry(mics, source, field, reference, c)
    dim = _shape(mics)[1]
    diffuse_dim = _check_noise_args(
        noise,
        diffuse_dim,
        dim,
        snr_db,
        sensor_noise_db,
        noise_sources,
        noise_source_fraction,
        noise_source_weights,
        mics,
        reference,
        snr_shapes=((), (n_frames,)),
    )
    if signal is not None:
        if _shape(signal) not in ((frame_len,), (n_frames, frame_len)):
            raise ValueError(
                f"signal must be None (white Gaussian) or have shape ({frame_len},) or "
                f"({n_frames}, {frame_len}) (source samples at the reference point); "
                f"got shape {_shape(signal)}"
            )
        _check_finite("signal", signal)
        sv = _concrete(signal)
        if sv is not None and not np.any(sv):
            raise ValueError("signal is all zeros: the SNR is undefined; pass a non-silent signal")
    transfer_fn, transfer_arr = _check_transfer(transfer, _shape(mics)[0], frame_len // 2 + 1)
    return _frames_spectra(
        key,
        mics,
        source,
        reference,
        snr_db,
        sensor_noise_db,
        noise_sources,
        noise_source_weights,
        noise_source_fraction,
        signal,
        transfer_arr,
        fs=float(fs),
        n_frames=int(n_frames),
        frame_len=int(frame_len),
        field=field,
        noise=noise,
        diffuse_dim=int(diffuse_dim),
        transfer_fn=transfer_fn,
        c=float(c),
    )


def simulate_spectra(
    key: jax.Array,
    mics,
    source,
    fs: float,
    n_frames: int,
    frame_len: int = 2048,
    *,
    snr_db=13.0,
    field: str = "near",
    noise: str = "diffuse",
    diffuse_dim: int | None = None,
    sensor_noise_db=None,
    noise_sources=None,
    noise_source_fraction=0.5,
    noise_source_weights=None,
    signal=None,
    transfer=None,
    reference=None,
    c: float = SPEED_OF_SOUND,
) -> jax.Array:
    """rfft spectra of ``n_frames`` independent simulated frames.

    Same model and arguments as :func:`simulate_frames`; returns what
    ``jnp.fft.rfft(simulate_frames(...), axis=-1)`` would (DC and Nyquist bins
    real), without the inverse FFT, for ``vinejax.srp.srp_map_from_spectra``.

    Returns:
      ``(n_frames, M, frame_len // 2 + 1)`` complex64, unnormalised rfft
      convention (a unit-variance white frame has ``E|X(k)|^2 = frame_len``).
    """
    return _frames_impl(
        key,
        mics,
        source,
        fs,
        n_frames,
        frame_len,
        snr_db=snr_db,
        field=field,
        noise=noise,
        diffuse_dim=diffuse_dim,
        sensor_noise_db=sensor_noise_db,
        noise_sources=noise_sources,
        noise_source_fraction=noise_source_fraction,
        noise_source_weights=noise_source_weights,
        signal=signal,
        transfer=transfer,
        reference=reference,
        c=c,
    )


def simulate_frames(
    key: jax.Array,
    mics,
    source,
    fs: float,
    n_frames: int,
    frame_len: int = 2048,
    *,
    snr_db=13.0,
    field: str = "near",
    noise: str = "diffuse",
    diffuse_dim: int | None = None,
    sensor_noise_db=None,
    noise_sources=None,
    noise_source_fraction=0.5,
    noise_source_weights=None,
    signal=None,
    transfer=None,
    reference=None,
    c: float = SPEED_OF_SOUND,
) -> jax.Array:
    """Simulate ``n_frames`` independent frames by frequency-domain synthesis.

    Per frame ``l`` and rfft bin ``k`` (``w_k = 2 pi k fs / N``)::

        X_m(k) = H_m(k) g_m S(k) exp(-j w_k tau_m) + ambient_m(k) + sensor_m(k)

    with ``S`` the rfft of unit-variance white Gaussian noise (or of
    ``signal``), then ``irfft`` to ``N = frame_len`` samples. This is a
    *circular* delay within the frame: the exact fractional delay of a
    periodic, band-limited frame (the Nyquist bin is kept real, i.e. its
    delayed cosine is sampled at the integer instants). Keep ``frame_len`` much
    longer than the largest TDOA. Use :func:`simulate_signals` for adjacent
    frames of one recording with linear delays.

    Power normalisation (see the module docstring): the source power at the
    reference point is ``P_s`` (1 by default; ``mean(signal**2)`` if given),
    near-field gains are ``g_m = r_ref / r_m``, and the ambient noise power is
    ``P_s * 10**(-snr_db / 10)`` at the reference point (per microphone for
    ``"diffuse"`` / ``"white"``; shared with ``noise_sources``).

    jit / vmap / grad: the function is jit-compiled (static: ``fs``,
    ``n_frames``, ``frame_len``, ``field``, ``noise``, ``diffuse_dim``, a
    callable ``transfer``, ``c``); ``snr_db`` may be traced (``jax.vmap`` over
    SNRs). It is differentiable w.r.t. ``mics`` and ``source`` through the
    source delays and gains (and the directional noise paths); the diffuse
    noise coherence uses ``stop_gradient(mics)``, so no gradient flows through
    its eigendecomposition. Gains use ``max(r, 1e-6 m)``.

    Args:
      key: ``jax.random`` key; same key -> identical output.
      mics: ``(M, D)`` TRUE microphone positions, metres, ``D`` in (2, 3).
      source: ``(D,)`` source position, metres (near), or unit vector towards
        the source (far).
      fs: sampling rate, Hz.
      n_frames: number of frames ``L``.
      frame_len: samples per frame ``N`` (paper: 2048).
      snr_db: ambient SNR at the reference point, dB; scalar or ``(L,)``.
      field: ``"near"`` (point source, 1/r) or ``"far"`` (plane wave).
      noise: background ambient field, ``"diffuse"``, ``"white"`` or ``"none"``.
      diffuse_dim: 3 (sin x / x) or 2 (J0) coherence; default ``D``.
      sensor_noise_db: if given, white sensor noise this many dB below ``P_s``.
      noise_sources: ``(K, D)`` positions of directional noise sources, metres.
      noise_source_fraction: share of the ambient power (at the reference)
        carried by ``noise_sources`` (forced to 1 when ``noise="none"``).
      noise_source_weights: ``(K,)`` relative powers of the noise sources
        (default equal).
      signal: None, or source samples at the reference point, ``(N,)`` (same in
        every frame) or ``(L, N)``.
      transfer: None, ``(M, F)`` / ``(F,)`` complex response with
        ``F = N // 2 + 1``, or a callable ``(freqs, mics, source) -> (M, F)``;
        multiplies the source term only.
      reference: ``(D,)`` SNR / delay reference point; default mic centroid.
      c: speed of sound, m/s.

    Returns:
      ``(L, M, N)`` float32 frames.
    """
    x = _frames_impl(
        key,
        mics,
        source,
        fs,
        n_frames,
        frame_len,
        snr_db=snr_db,
        field=field,
        noise=noise,
        diffuse_dim=diffuse_dim,
        sensor_noise_db=sensor_noise_db,
        noise_sources=noise_sources,
        noise_source_fraction=noise_source_fraction,
        noise_source_weights=noise_source_weights,
        signal=signal,
        transfer=transfer,
        reference=reference,
        c=c,
    )
    return jnp.fft.irfft(x, n=frame_len, axis=-1).astype(jnp.float32)


# ----------------------------------------------------------------------------
# long signals (linear delays)
# ----------------------------------------------------------------------------


@partial(
    jax.jit,
    static_argnames=(
        "fs",
        "n_samples",
        "n_fft",
        "field",
        "noise",
        "diffuse_dim",
        "transfer_fn",
        "c",
    ),
)
def _signals(
    key,
    mics,
    source,
    reference,
    snr_db,
    sensor_noise_db,
    noise_sources,
    noise_source_weights,
    noise_source_fraction,
    signal,
    transfer_arr,
    *,
    fs,
    n_samples,
    n_fft,
    field,
    noise,
    diffuse_dim,
    transfer_fn,
    c,
):
    if signal is None:
        spec, power = None, None
    else:
        sig = jnp.asarray(signal, jnp.float32)
        spec = jnp.fft.rfft(sig, n=n_fft)
        power = jnp.mean(sig * sig)
    x, white_std, sensor_std = _synthesize(
        key,
        mics,
        source,
        reference,
        snr_db,
        sensor_noise_db,
        noise_sources,
        noise_source_weights,
        noise_source_fraction,
        spec,
        power,
        transfer_arr,
        fs=fs,
        n=n_fft,
        lead=(),
        field=field,
        noise=noise,
        diffuse_dim=diffuse_dim,
        transfer_fn=transfer_fn,
        c=c,
        time_domain_white=True,
    )
    y = jnp.fft.irfft(x, n=n_fft, axis=-1)[:, :n_samples]
    n_mics = y.shape[0]
    if noise == "white":
        z = jax.random.normal(jax.random.fold_in(key, _K_AMBIENT), (n_mics, n_samples))
        y = y + white_std * z
    if sensor_noise_db is not None:
        z = jax.random.normal(jax.random.fold_in(key, _K_SENSOR), (n_mics, n_samples))
        y = y + sensor_std * z
    return y.astype(jnp.float32)


def _fft_length(n_samples: int, n_signal: int | None, max_delay: float) -> int:
    """Power-of-two FFT length that keeps every delayed copy from wrapping."""
    d = int(math.ceil(max_delay)) + 2
    need = n_samples + 2 * d  # periodic white emitters: window + delay spread
    if n_signal is not None:
        need = max(need, max(n_signal, n_samples) + d + _PAD_MARGIN)
    return 1 << (need - 1).bit_length()


def simulate_signals(
    key: jax.Array,
    mics,
    source,
    fs: float,
    n_samples: int,
    *,
    snr_db: float = 13.0,
    field: str = "near",
    signal=None,
    noise: str = "diffuse",
    diffuse_dim: int | None = None,
    sensor_noise_db: float | None = None,
    noise_sources=None,
    noise_source_fraction: float = 0.5,
    noise_source_weights=None,
    transfer=None,
    reference=None,
    c: float = SPEED_OF_SOUND,
) -> jax.Array:
    """Simulate one continuous multichannel recording with exact fractional delays.

    Delays are applied as a phase shift on a zero-padded FFT of the whole
    signal, then cropped to ``n_samples``. The FFT length exceeds the window
    plus twice the largest delay, so nothing wraps:

    * default source: white Gaussian noise generated as one period of that FFT
      length, so every microphone sees the exact (band-limited) delayed copy of
      the same aperiodic-looking signal -- exact linear fractional delays;
    * given ``signal``: samples at the reference point, ``signal[n]`` at time
      ``n / fs`` (zero outside its length); each microphone receives the exact
      band-limited delayed copy (a microphone closer to the source than the
      reference receives it earlier).

    Directional noise sources use the same exact delays and ``1/r`` gains;
    the diffuse field is synthesised on the same FFT grid with the coherence
    of the true geometry. Powers: see the module docstring (source power
    ``P_s`` at the reference point; near-field ``g_m = r_ref / r_m``; ambient
    noise ``P_s 10^(-snr_db/10)`` at the reference; sensor noise
    ``P_s 10^(-sensor_noise_db/10)`` per microphone, not part of the SNR).

    The geometry must be concrete (the FFT length depends on the array extent);
    use :func:`simulate_frames` under ``jit`` / ``grad``.

    Args:
      key: ``jax.random`` key; same key -> identical output.
      mics: ``(M, D)`` TRUE microphone positions, metres, ``D`` in (2, 3).
      source: ``(D,)`` position (near) or unit vector towards the source (far).
      fs: sampling rate, Hz (paper: 44100).
      n_samples: output length ``T``.
      snr_db: ambient SNR at the reference point, dB.
      field: ``"near"`` or ``"far"``.
      signal: None (unit-variance white Gaussian) or ``(T_s,)`` samples.
      noise: ``"diffuse"``, ``"white"`` or ``"none"`` background field.
      diffuse_dim: 3 (sin x / x) or 2 (J0) coherence; default ``D``.
      sensor_noise_db: white sensor noise this many dB below ``P_s``, or None.
      noise_sources: ``(K, D)`` directional noise source positions, metres.
      noise_source_fraction: share of the ambient power at the reference that
        the noise sources carry (1 when ``noise="none"``).
      noise_source_weights: ``(K,)`` relative noise source powers.
      transfer: None, callable ``(freqs, mics, source) -> (M, F)`` evaluated on
        the internal FFT grid, or a complex ``(M, F_t)`` / ``(F_t,)`` response
        sampled uniformly on ``[0, fs/2]`` (linearly interpolated); source term
        only, applied circularly (keep its impulse response short).
      reference: ``(D,)`` SNR / delay reference point; default mic centroid.
      c: speed of sound, m/s.

    Returns:
      ``(M, T)`` float32 jax array.
    """
    _check_positive("fs", fs)
    _check_positive("n_samples", n_samples, integer=True, minimum=1)
    _check_geometry(mics, source, field, reference, c)
    dim = _shape(mics)[1]
    diffuse_dim = _check_noise_args(
        noise,
        diffuse_dim,
        dim,
        snr_db,
        sensor_noise_db,
        noise_sources,
        noise_source_fraction,
        noise_source_weights,
        mics,
        reference,
    )
    m = _concrete(mics)
    if m is None or (reference is not None and _concrete(reference) is None):
        raise ValueError(
            "mics (and reference) must be concrete arrays for simulate_signals (the FFT "
            "length depends on the array extent); use simulate_frames under jit/grad"
        )
    n_signal = None
    if signal is not None:
        if len(_shape(signal)) != 1 or _shape(signal)[0] < 1:
            raise ValueError(
                f"signal must be None or a 1-D array (T_s,) of source samples; "
                f"got shape {_shape(signal)}"
            )
        _check_finite("signal", signal)
        sv = _concrete(signal)
        if sv is not None and not np.any(sv):
            raise ValueError("signal is all zeros: the SNR is undefined; pass a non-silent signal")
        n_signal = _shape(signal)[0]
    ref = np.mean(m, axis=0) if reference is None else _concrete(reference)
    # |tau_m| <= ||r_m - r_ref|| / c for every emitter (triangle inequality).
    max_delay = float(np.max(np.linalg.norm(m - ref, axis=-1))) * float(fs) / float(c)
    n_fft = _fft_length(int(n_samples), n_signal, max_delay)
    transfer_fn, transfer_arr = _check_transfer(transfer, _shape(mics)[0], None)
    return _signals(
        key,
        mics,
        source,
        reference,
        snr_db,
        sensor_noise_db,
        noise_sources,
        noise_source_weights,
        noise_source_fraction,
        signal,
        transfer_arr,
        fs=float(fs),
        n_samples=int(n_samples),
        n_fft=n_fft,
        field=field,
        noise=noise,
        diffuse_dim=int(diffuse_dim),
        transfer_fn=transfer_fn,
        c=float(c),
    )


# ----------------------------------------------------------------------------
# microphone position error
# ----------------------------------------------------------------------------


def perturb_mics(key: jax.Array, mics, sigma) -> jax.Array:
    """Microphone positions with Gaussian position error.

    Models the difference between the true array and the one the localizer
    assumes (motion capture, or shape sensing along the vine).

    Args:
      key: ``jax.random`` key.
      mics: ``(M, D)`` positions, metres.
      sigma: standard deviation per coordinate, metres: a scalar, ``(D,)``
        (e.g. ``(0.01, 0.01, 0.0)`` for in-plane error only), ``(M, 1)`` or
        ``(M, D)``; must be >= 0.

    Returns:
      ``(M, D)`` float32 ``mics + sigma * N(0, 1)``.
    """
    ms = _shape(mics)
    if len(ms) != 2 or ms[0] < 1 or ms[1] not in (2, 3):
        raise ValueError(f"mics must have shape (M, D) with D in (2, 3); got shape {ms}")
    _check_finite("mics", mics)
    try:
        np.broadcast_shapes(_shape(sigma), ms)
        ok = np.broadcast_shapes(_shape(sigma), ms) == ms
    except ValueError:
        ok = False
    if not ok:
        raise ValueError(
            f"sigma must be a scalar or broadcast to mics {ms} (e.g. ({ms[1]},)); "
            f"got shape {_shape(sigma)}"
        )
    s = _concrete(sigma)
    if s is not None and (not np.all(np.isfinite(s)) or np.any(s < 0)):
        raise ValueError(f"sigma must be finite and >= 0 (metres); got {s}")
    mics = jnp.asarray(mics, jnp.float32)
    sigma = jnp.asarray(sigma, jnp.float32)
    return mics + sigma * jax.random.normal(key, mics.shape, jnp.float32)


# The paper's mounting models (wall / pressurized body / tail, issue 4) are part of the
# simulator's surface: pass a PlacementModel as ``transfer=``. They live in their own module
# (vinejax.placement, numpy only) to keep the tube acoustics apart from propagation.
from vinejax.placement import (  # noqa: E402
    PLACEMENT_MODELS,
    PlacementModel,
    cylinder_response,
    mass_law_transmission,
    placement_model,
)
