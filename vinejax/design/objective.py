"""Differentiable expected-localization-error objective (theory.md section 2).

For a nominal array ``mics (M, 2)`` (centred at the origin) and a fixed
:class:`~vinejax.design.scenarios.ScenarioSet`, every scenario is simulated,
mapped with SRP-PHAT and scored with a soft-argmax, end to end in JAX:

1. *Band-limited synthesis.* Only the rfft bins the objective uses are
   synthesised (``band``, every ``bin_step``-th bin), with the simulator's model
   (:mod:`vinejax.simulate`): source ``g_m S(k) exp(-j w_k tau_m)`` at the
   *true* microphones (nominal + ``mic_sigma`` times the scenario's error draw)
   with ``tau, g`` from :func:`vinejax.simulate.propagation`, isotropic diffuse
   noise with the ``sin x / x`` (or ``J0``) coherence of the nominal array
   (no gradient through the coherence, as in the simulator), directional noise
   sources with exact delays and ``1/r`` gains, optional white sensor noise.
   The bins are drawn directly as complex Gaussians with the variance an rfft of
   unit-variance white noise has (``E|X|^2 = N``), so the frames have the same
   distribution as :func:`vinejax.simulate.simulate_spectra` restricted to those
   bins (interior bins of an rfft of white noise are independent). Skipping the
   other ~90 % of the bins and all FFTs is what makes a design step cheap.
2. *SRP map, pair form.* ``P'(x) = sum_p w_p sum_k Re{Psi_p(k) e^{j w_k tau_p(x)}}``
   with PHAT cross-spectra ``Psi`` -- the paper's eq. (3) evaluated in the
   frequency domain (the core's "exact" method). The pair form is used (not the
   beamformer identity) because (a) each pair term is a real GEMM over the bins,
   and (b) a deployment stage is just a 0/1 weight ``w_p`` per pair, so all
   eversion stages come from one set of pair maps.
3. *Soft-argmax.* Each map is min-max normalised (with the gradient of the
   min and max, so the objective's gradient is exact) and turned into Gibbs
   weights ``q = softmax(beta m)``
   (:func:`vinejax.peaks.soft_argmax`). The recommended per-scenario error is
   ``sqrt(E_q ||x - x*||^2) = sqrt(||mean - x*||^2 + spread)``: it penalises the
   spread of the weights, so a bimodal map (mirror ambiguity) is not rewarded
   even when its mean lands near the truth. ``"expected_distance"`` uses
   ``E_q ||x - x*||``; ``"mean"`` only ``||mean - x*||`` (not recommended).
   As ``beta -> inf`` all three tend to the hard-argmax error on the same grid.

Candidate grids. The near-field soft objective uses one *global* Cartesian
grid fixed relative to the array centroid (default 3 m x 3 m at 10 cm), not a
window around each source: a local window would hide far-away wrong peaks
(mirror images, range outliers), which are exactly what geometry design must
suppress. The far-field grid is an azimuth circle (default 2 degrees). Both
grids are coarser than the evaluation grids (5 cm, 1 degree); the band is
limited (default 300-3000 Hz, every 2nd bin) to keep the map smooth at that
resolution and the cost low.

Units: near-field errors in metres, far-field errors in radians; the total is
``near_weight * near + far_weight * far`` with each term a stage-weighted mean
over scenarios.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vinejax import grids as _grids
from vinejax import peaks as _peaks
from vinejax import srp as _srp
from vinejax.simulate import diffuse_coherence, propagation

from .scenarios import ScenarioSet, ScenarioSpec

__all__ = [
    "FORMS",
    "ObjectiveConfig",
    "Objective",
    "stage_setup",
    "synthesize_band",
    "pair_maps",
    "soft_errors",
    "make_objective",
]

FORMS = ("gibbs", "expected_distance", "mean")


@dataclasses.dataclass(frozen=True)
class ObjectiveConfig:
    """Settings of the soft (differentiable) objective.

    Attributes:
      fs: sample rate (Hz). frame_len: samples per frame (the paper: 44.1 kHz, 2048).
      band: ``(fmin, fmax)`` Hz of the bins used. bin_step: use every k-th bin of the band.
      near_extent, near_resolution, near_center: the global near-field grid (m),
        relative to the array centroid.
      far_step_deg: azimuth step of the far-field grid (degrees).
      near_weight, far_weight: weights of the near (m) and far (rad) terms.
      stages: microphone counts of the eversion stages (e.g. ``(2, 3, 4, 5)``); None
        means only the full array.
      stage_weights: one weight per stage (normalised to sum 1); None = equal.
      form: ``"gibbs"`` (recommended), ``"expected_distance"`` or ``"mean"``.
      beta_start, beta_end: inverse temperature of the soft-argmax on the
        normalised map, annealed geometrically over the run.
      crb_weight: weight of the Cramer-Rao regularizer (:mod:`vinejax.design.crb`), 0 = off.
      c: speed of sound (m/s).
    """

    fs: float = 44100.0
    frame_len: int = 2048
    band: tuple[float, float] = (300.0, 3000.0)
    bin_step: int = 2
    near_extent: float | tuple[float, float] = 3.0
    near_resolution: float = 0.10
    near_center: tuple[float, float] = (0.0, 0.0)
    far_step_deg: float = 2.0
    near_weight: float = 1.0
    far_weight: float = 1.0
    stages: tuple[int, ...] | None = None
    stage_weights: tuple[float, ...] | None = None
    form: str = "gibbs"
    beta_start: float = 8.0
    beta_end: float = 40.0
    crb_weight: float = 0.0
    c: float = _srp.SPEED_OF_SOUND

    def __post_init__(self) -> None:
        if self.form not in FORMS:
            raise ValueError(f"form must be one of {FORMS}; got {self.form!r}")
        if (
            isinstance(self.bin_step, bool)
            or int(self.bin_step) != self.bin_step
            or self.bin_step < 1
        ):
            raise ValueError(f"bin_step must be an integer >= 1; got {self.bin_step!r}")
        for name in ("near_weight", "far_weight", "crb_weight"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite weight >= 0; got {v!r}")
        if self.near_weight == 0 and self.far_weight == 0 and self.crb_weight == 0:
            raise ValueError(
                "all objective weights are zero (near_weight = far_weight = crb_weight = 0): "
                "give at least one term a positive weight"
            )
        for name in ("beta_start", "beta_end"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite inverse temperature > 0; got {v!r}")
        if not (math.isfinite(self.near_resolution) and self.near_resolution > 0):
            raise ValueError(f"near_resolution must be > 0 m; got {self.near_resolution!r}")
        if not (0 < self.far_step_deg <= 90):
            raise ValueError(f"far_step_deg must be in (0, 90] degrees; got {self.far_step_deg!r}")
        _srp.band_bins(int(self.frame_len), float(self.fs), tuple(self.band))  # validates
        if self.stages is not None:
            st = tuple(int(s) for s in self.stages)
            if not st:
                raise ValueError("stages must list at least one microphone count, or be None")
            object.__setattr__(self, "stages", st)
        if self.stage_weights is not None:
            w = np.asarray(self.stage_weights, dtype=np.float64)
            n = 1 if self.stages is None else len(self.stages)
            if w.shape != (n,):
                raise ValueError(
                    f"stage_weights must hold one weight per stage ({n}); "
                    f"got {self.stage_weights!r}"
                )
            if not np.all(np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
                raise ValueError(
                    f"stage_weights must be finite, >= 0 and not all zero; got {w.tolist()}"
                )
            object.__setattr__(self, "stage_weights", tuple(w.tolist()))

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ObjectiveConfig:
        """Build from a TOML/JSON table; unknown keys raise ValueError naming them."""
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - fields)
        if unknown:
            raise ValueError(f"unknown objective keys {unknown}; allowed: {sorted(fields)}")
        kw = dict(d)
        for k in ("band", "near_center", "stages", "stage_weights"):
            if kw.get(k) is not None:
                kw[k] = tuple(kw[k])
        if isinstance(kw.get("near_extent"), list):
            kw["near_extent"] = tuple(kw["near_extent"])
        return cls(**kw)

    def bins(self) -> np.ndarray:
        """rfft bin indices used: ``(K,)`` int."""
        b = _srp.band_bins(int(self.frame_len), float(self.fs), tuple(self.band))
        return b[:: int(self.bin_step)]

    def near_grid(self) -> np.ndarray:
        """``(G, 2)`` near-field grid of the soft objective (m)."""
        return _grids.near_grid_2d(self.near_extent, self.near_resolution, self.near_center)

    def far_grid(self) -> np.ndarray:
        """``(G, 2)`` far-field azimuth grid (unit vectors)."""
        return _grids.azimuth_grid(self.far_step_deg)


def stage_setup(
    n_mics: int,
    stages: Sequence[int] | None,
    stage_weights: Sequence[float] | None,
    order: Sequence[int] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Masks and weights of the eversion stages.

    Args:
      n_mics: microphones of the full array.
      stages: microphone counts (each in ``[2, n_mics]``), or None for the full array.
      stage_weights: one weight per stage, or None (equal).
      order: deployment order of the microphones (default ``0..M-1``: the
        microphone nearest the base deploys first).

    Returns:
      ``(masks (T, M) float32, weights (T,) float32 summing to 1)``.
    """
    st = (n_mics,) if stages is None else tuple(int(s) for s in stages)
    bad = [s for s in st if not 2 <= s <= n_mics]
    if bad:
        raise ValueError(
            f"stages must be microphone counts in [2, {n_mics}] (a map needs a pair); got {bad}"
        )
    order = np.arange(n_mics) if order is None else np.asarray(order, dtype=int)
    masks = np.zeros((len(st), n_mics), np.float32)
    for t, s in enumerate(st):
        masks[t, order[:s]] = 1.0
    if stage_weights is None:
        w = np.ones(len(st))
    else:
        w = np.asarray(stage_weights, dtype=np.float64)
        if w.shape != (len(st),):
            raise ValueError(f"stage_weights must hold {len(st)} weights; got {w.shape}")
        if not np.all(np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
            raise ValueError(f"stage_weights must be >= 0 and not all zero; got {w.tolist()}")
    return masks, (w / w.sum()).astype(np.float32)


# ----------------------------------------------------------------------------- synthesis


def diffuse_mixing(mics: jax.Array, freqs: jax.Array, *, dim: int = 3, c: float = 343.0):
    """``(K, M, M)`` real factor ``A`` with ``A A^T = Gamma(f_k)`` (unit row norms).

    Same construction as the simulator (diagonal loading 1e-6, clipped
    eigenvalues, rows renormalised). No gradient flows through it.
    """
    mics = jax.lax.stop_gradient(jnp.asarray(mics, jnp.float32))
    gamma = diffuse_coherence(mics, freqs, dim=dim, c=c)
    m = gamma.shape[-1]
    gamma = (gamma + 1e-6 * jnp.eye(m, dtype=gamma.dtype)) / (1.0 + 1e-6)
    lam, vec = jnp.linalg.eigh(gamma)
    a = vec * jnp.sqrt(jnp.clip(lam, 0.0, None))[..., None, :]
    return a / jnp.maximum(jnp.sqrt(jnp.sum(a * a, axis=-1, keepdims=True)), 1e-12)


def _cgauss(key, shape, var):
    re, im = jax.random.normal(key, (2, *shape), jnp.float32)
    return jnp.sqrt(var / 2.0) * jax.lax.complex(re, im)


def synthesize_band(
    key: jax.Array,
    true_mics: jax.Array,
    source: jax.Array,
    snr_db: jax.Array,
    freqs: jax.Array,
    *,
    nfft: int,
    field: str,
    noise: str,
    mixing: jax.Array | None,
    noise_sources: jax.Array,
    noise_source_fraction: float,
    sensor_noise_db: float | None,
    c: float,
) -> jax.Array:
    """Spectra ``(M, K)`` of one frame at the bins ``freqs`` (see the module docstring).

    Args:
      key: PRNG key of the frame. true_mics: ``(M, 2)`` simulated (true) positions.
      source: ``(2,)`` position (near) or unit vector (far). snr_db: ``()`` SNR (dB).
      freqs: ``(K,)`` bin frequencies (Hz). nfft: frame length (sets the bin variance).
      field: "near" or "far". noise: "diffuse", "white" or "none".
      mixing: ``(K, M, M)`` diffuse factor from :func:`diffuse_mixing` (noise="diffuse").
      noise_sources: ``(Q, 2)`` directional noise positions (m), Q may be 0.
      noise_source_fraction: their share of the ambient power.
      sensor_noise_db: white self-noise level below the source, or None.
      c: speed of sound.
    """
    n_mics, n_bins = true_mics.shape[0], freqs.shape[0]
    omega = 2.0 * jnp.pi * freqs
    ref = jnp.zeros((2,), jnp.float32)
    var = float(nfft)
    s = _cgauss(jax.random.fold_in(key, 0), (n_bins,), var)
    tau, gain = propagation(true_mics, source, field=field, reference=ref, c=c)
    x = gain[:, None] * jnp.exp(-1j * omega[None, :] * tau[:, None]) * s[None, :]
    noise_pow = 10.0 ** (-snr_db / 10.0)
    n_q = noise_sources.shape[0]
    frac = float(noise_source_fraction) if n_q else 0.0
    if n_q and noise == "none":
        frac = 1.0
    bg = (1.0 - frac) * noise_pow
    if noise == "diffuse":
        z = _cgauss(jax.random.fold_in(key, 1), (n_mics, n_bins), var)
        x = x + jnp.sqrt(bg) * jnp.einsum("kmj,jk->mk", mixing.astype(jnp.complex64), z)
    elif noise == "white":
        x = x + jnp.sqrt(bg) * _cgauss(jax.random.fold_in(key, 1), (n_mics, n_bins), var)
    if n_q:
        tq, gq = jax.vmap(lambda q: propagation(true_mics, q, field="near", reference=ref, c=c))(
            noise_sources
        )  # (Q, M)
        zq = _cgauss(jax.random.fold_in(key, 2), (n_q, n_bins), var)
        steer = gq[..., None] * jnp.exp(-1j * omega * tq[..., None])  # (Q, M, K)
        x = x + jnp.sqrt(frac * noise_pow / n_q) * jnp.einsum("qmk,qk->mk", steer, zq)
    if sensor_noise_db is not None:
        sen = 10.0 ** (-float(sensor_noise_db) / 10.0)
        x = x + jnp.sqrt(sen) * _cgauss(jax.random.fold_in(key, 3), (n_mics, n_bins), var)
    return x.astype(jnp.complex64)


# ----------------------------------------------------------------------------- maps


def pair_maps(
    spec: jax.Array,
    mics: jax.Array,
    grid: jax.Array,
    omega: jax.Array,
    *,
    field: str,
    c: float,
) -> jax.Array:
    """Per-pair SRP terms ``(S, P, G)`` from band spectra ``(S, M, K)`` (assumed mics).

    ``R_p(x) = (1/K) sum_k Re{Psi_p(k) exp(j w_k tau_p(x))}``: eq. (3)'s pair GCC at
    the pair TDOA, normalised so an ideal pair contributes 1 (as in :mod:`vinejax.srp`).
    """
    pairs = _srp.pair_indices(mics.shape[0])
    xt = _srp.phat(spec)
    cross = xt[:, pairs[:, 0], :] * jnp.conj(xt[:, pairs[:, 1], :])  # (S, P, K)
    tau = _srp.near_delays(mics, grid, c) if field == "near" else _srp.far_delays(mics, grid, c)
    tdoa = tau[:, pairs[:, 0]] - tau[:, pairs[:, 1]]  # (G, P)
    ph = tdoa.T[:, :, None] * omega  # (P, G, K)
    k = omega.shape[0]
    hp = jax.lax.Precision.HIGHEST
    re = jnp.einsum("spk,pgk->spg", cross.real, jnp.cos(ph), precision=hp)
    im = jnp.einsum("spk,pgk->spg", cross.imag, jnp.sin(ph), precision=hp)
    return (re - im) / k


def soft_errors(
    maps: jax.Array,
    grid: jax.Array,
    truth: jax.Array,
    beta: jax.Array,
    *,
    form: str,
    directions: bool,
) -> jax.Array:
    """Soft-argmax error of each map ``(..., G)`` against ``truth (..., D)``.

    Near field: metres. Far field (``directions``): radians, with ``E_q`` of the
    angle to the truth (``"gibbs"`` uses the RMS angle under ``q``).
    """
    # min-max normalisation *with* its gradient (the core's normalize_map stops it),
    # so the returned gradient is the exact gradient of the objective.
    lo = jnp.min(maps, axis=-1, keepdims=True)
    hi = jnp.max(maps, axis=-1, keepdims=True)
    m = (maps - lo) / (hi - lo + 1e-12)
    mean, q, spread = _peaks.soft_argmax(m, grid, beta, directions=False, normalize=None)
    g = jnp.asarray(grid, maps.dtype)
    if directions:
        cosang = jnp.clip(jnp.einsum("gd,...d->...g", g, truth), -1.0, 1.0)
        ang = jnp.arccos(cosang)  # constant w.r.t. the design (grid and truth fixed)
        if form == "gibbs":
            return jnp.sqrt(jnp.sum(q * ang * ang, axis=-1) + 1e-8)
        if form == "expected_distance":
            return jnp.sum(q * ang, axis=-1)
        u = mean / jnp.sqrt(jnp.sum(mean * mean, axis=-1, keepdims=True) + 1e-12)
        c = jnp.clip(jnp.sum(u * truth, axis=-1), -1.0 + 1e-6, 1.0 - 1e-6)
        return jnp.arccos(c)
    bias2 = jnp.sum((mean - truth) ** 2, axis=-1)
    if form == "gibbs":  # sqrt(E_q ||x - x*||^2) = sqrt(bias^2 + spread)
        return jnp.sqrt(bias2 + spread + 1e-8)
    if form == "expected_distance":
        d = jnp.sqrt(jnp.sum((g - truth[..., None, :]) ** 2, axis=-1) + 1e-12)
        return jnp.sum(q * d, axis=-1)
    return jnp.sqrt(bias2 + 1e-8)


# ----------------------------------------------------------------------------- objective


class Objective(NamedTuple):
    """A compiled-ready objective (see :func:`make_objective`).

    ``fn(mics (M, 2), beta) -> (loss (), aux dict)`` is pure and differentiable;
    ``aux`` holds ``near`` (m) and ``far`` (rad) stage-weighted soft errors, the
    per-stage values ``near_stage`` / ``far_stage`` (T,), and ``crb`` when used.
    """

    fn: Any
    config: ObjectiveConfig
    masks: np.ndarray
    weights: np.ndarray


def make_objective(
    scenarios: ScenarioSet,
    spec: ScenarioSpec,
    config: ObjectiveConfig,
    *,
    chunk: int = 16,
) -> Objective:
    """Build the expected-error objective for arrays of ``scenarios.n_mics`` microphones.

    Args:
      scenarios: fixed draw (common random numbers).
      spec: the distribution it came from (noise model, ``mic_sigma``).
      config: objective settings.
      chunk: scenarios per block (bounds memory; each block is rematerialised in
        the backward pass).

    Returns:
      :class:`Objective`; ``jax.jit(obj.fn)`` or ``jax.value_and_grad(obj.fn, has_aux=True)``.
    """
    if not isinstance(scenarios, ScenarioSet):
        raise ValueError(f"scenarios must be a ScenarioSet; got {type(scenarios).__name__}")
    n_mics = scenarios.n_mics
    if scenarios.n_near + scenarios.n_far == 0:
        raise ValueError("scenarios is empty: draw at least one near- or far-field scenario")
    if config.near_weight > 0 and scenarios.n_near == 0 and config.far_weight == 0:
        raise ValueError("near_weight > 0 but the scenario set has no near-field scenarios")
    if config.far_weight > 0 and scenarios.n_far == 0 and config.near_weight == 0:
        raise ValueError("far_weight > 0 but the scenario set has no far-field scenarios")
    masks, weights = stage_setup(n_mics, config.stages, config.stage_weights)
    pairs = _srp.pair_indices(n_mics)
    pw = jnp.asarray(masks[:, pairs[:, 0]] * masks[:, pairs[:, 1]])  # (T, P)
    wt = jnp.asarray(weights)
    bins = config.bins()
    freqs = jnp.asarray(bins * config.fs / config.frame_len, jnp.float32)
    omega = 2.0 * jnp.pi * freqs
    near_grid = jnp.asarray(config.near_grid())
    far_grid = jnp.asarray(config.far_grid())
    sigma = float(spec.mic_sigma)
    c = float(config.c)
    chunk = max(1, int(chunk))

    def term(mics, mixing, beta, src, snr, keys, err, field, grid):
        n = src.shape[0]
        n_chunks = -(-n // chunk)
        pad = n_chunks * chunk - n
        valid = jnp.concatenate([jnp.ones(n), jnp.zeros(pad)]).reshape(n_chunks, chunk)

        def padded(a):
            return jnp.concatenate([a, jnp.repeat(a[:1], pad, axis=0)]).reshape(
                n_chunks, chunk, *a.shape[1:]
            )

        def block(carry, xs):
            s, r, k, e, v = xs

            def one(s1, r1, k1, e1):
                return synthesize_band(
                    k1,
                    mics + sigma * e1,
                    s1,
                    r1,
                    freqs,
                    nfft=int(config.frame_len),
                    field=field,
                    noise=spec.noise,
                    mixing=mixing,
                    noise_sources=scenarios.noise_sources,
                    noise_source_fraction=spec.noise_source_fraction,
                    sensor_noise_db=spec.sensor_noise_db,
                    c=c,
                )

            x = jax.vmap(one)(s, r, k, e)  # (C, M, K)
            rp = pair_maps(x, mics, grid, omega, field=field, c=c)  # (C, P, G)
            maps = jnp.einsum("tp,cpg->tcg", pw, rp)  # (T, C, G)
            err_ = soft_errors(
                maps, grid, s[None], beta, form=config.form, directions=(field == "far")
            )  # (T, C)
            return carry + jnp.sum(err_ * v[None], axis=1), None

        xs = (padded(src), padded(snr), padded(keys), padded(err), valid)
        total, _ = jax.lax.scan(jax.checkpoint(block), jnp.zeros(masks.shape[0]), xs)
        return total / n  # (T,)

    use_near = scenarios.n_near > 0 and config.near_weight > 0
    use_far = scenarios.n_far > 0 and config.far_weight > 0
    crb_fn = None
    if config.crb_weight > 0:
        from .crb import make_crb_objective

        crb_fn = make_crb_objective(scenarios, spec, config, masks, weights)

    def fn(mics, beta):
        mics = jnp.asarray(mics, jnp.float32)
        mixing = (
            diffuse_mixing(mics, freqs, dim=spec.diffuse_dim, c=c)
            if spec.noise == "diffuse"
            else None
        )
        zero = jnp.zeros(masks.shape[0])
        near_t = (
            term(
                mics,
                mixing,
                beta,
                scenarios.near_source,
                scenarios.near_snr,
                scenarios.near_keys,
                scenarios.near_mic_err,
                "near",
                near_grid,
            )
            if use_near
            else zero
        )
        far_t = (
            term(
                mics,
                mixing,
                beta,
                scenarios.far_direction,
                scenarios.far_snr,
                scenarios.far_keys,
                scenarios.far_mic_err,
                "far",
                far_grid,
            )
            if use_far
            else zero
        )
        near = jnp.sum(wt * near_t)
        far = jnp.sum(wt * far_t)
        loss = config.near_weight * near + config.far_weight * far
        aux = {"near": near, "far": far, "near_stage": near_t, "far_stage": far_t}
        if crb_fn is not None:
            crb = crb_fn(mics)
            aux["crb"] = crb
            loss = loss + config.crb_weight * crb
        return loss, aux

    return Objective(fn, config, masks, weights)
