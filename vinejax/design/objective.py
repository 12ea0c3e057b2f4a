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
from vinejax import simulate as _sim
from vinejax import srp as _srp
from vinejax.constants import SPEED_OF_SOUND
from vinejax.simulate import propagation

from .scenarios import ScenarioSet, ScenarioSpec

__all__ = [
    "FORMS",
    "ObjectiveConfig",
    "Objective",
    "stage_setup",
    "synthesize_band",
    "RoomImages",
    "room_images",
    "room_transfer",
    "pair_maps",
    "stage_maps",
    "far_auto_weights",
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
      crb_weight: weight of the Cramer-Rao regularizer (:mod:`vinejax.design.crb`), 0 = off.
      far_band: ``"fixed"`` (the far term uses ``band``) or ``"auto"``: each eversion
        stage's far-field map keeps only the bins below the core localizer's
        alias-free limit (:func:`vinejax.srp.auto_band`) for that stage's aperture
        ``d``: ``f_max = min(c / (d * step), c / (4 (d/2)^2 / (2 far_range)))`` with
        ``step = far_auto_step_deg`` (the evaluation grid), as a smooth (sigmoid, one
        bin wide) weight, so the design sees that a wider array is evaluated with
        fewer bins. ``d`` is a smooth maximum of the pair distances (differentiable).
      far_auto_step_deg: far grid step (degrees) the auto band is computed for.
      far_range: far-field distance (m) of the auto band's plane-wave limit.
      far_fmax: highest frequency (Hz) of the far term's bins with ``far_band="auto"``
        (bins from the first rfft bin up to it, every ``bin_step``-th).
      far_limit_weight, far_limit_margin: far-field constraint (needs
        ``far_reference`` mics in :func:`make_objective`): the loss adds
        ``far_limit_weight * relu(far_full / (far_limit_margin * far_ref_full) - 1)``,
        where ``far_full`` / ``far_ref_full`` are the full array's soft far-field errors
        of the design and of the reference (e.g. the circle) on the *same* scenarios,
        so the design is pushed back only where its far field is worse than the
        reference's. 0 = off.
      rt60: reverberation time (s) of a shoebox room for the near-field sources;
        0 (default) = anechoic. The room response is precomputed as an image-source
        lattice (:func:`room_images`: images up to ``reverb_order`` reflections,
        Sabine absorption from :func:`vinejax.room.room_parameters`, needs
        pyroomacoustics); each frame's source term becomes the sum of the images'
        delayed ``1/d`` contributions at the true microphones (differentiable in the
        positions). Only early reflections are modelled (no late tail); far-field
        plane waves stay anechoic. The SNR refers to the direct + reflected power at
        the array centroid, as in :mod:`vinejax.room`.
      room_dim: ``(Lx, Ly, Lz)`` of the room (m). room_height: height of the array
        plane (m). room_origin: room ``(x, y)`` of the array centroid (default the
        room centre); the array frame is not rotated.
      reverb_order: maximum reflection order of the images.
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
    crb_weight: float = 0.0
    far_band: str = "fixed"
    far_auto_step_deg: float = 1.0
    far_range: float = 2.0
    far_fmax: float = 6000.0
    far_limit_weight: float = 0.0
    far_limit_margin: float = 1.0
    rt60: float = 0.0
    room_dim: tuple[float, float, float] = (6.0, 5.0, 3.0)
    room_height: float = 1.0
    room_origin: tuple[float, float] | None = None
    reverb_order: int = 3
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
        for name in ("near_weight", "far_weight", "crb_weight", "far_limit_weight"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite weight >= 0; got {v!r}")
        if self.near_weight == 0 and self.far_weight == 0 and self.crb_weight == 0:
            raise ValueError(
                "all objective weights are zero (near_weight = far_weight = crb_weight = 0): "
                "give at least one term a positive weight"
            )
        if not (math.isfinite(self.near_resolution) and self.near_resolution > 0):
            raise ValueError(f"near_resolution must be > 0 m; got {self.near_resolution!r}")
        if self.far_band not in ("fixed", "auto"):
            raise ValueError(f"far_band must be 'fixed' or 'auto'; got {self.far_band!r}")
        if not (0 < self.far_auto_step_deg <= 90):
            raise ValueError(
                f"far_auto_step_deg must be in (0, 90] degrees; got {self.far_auto_step_deg!r}"
            )
        if not self.far_range > 0:
            raise ValueError(f"far_range must be > 0 m (inf: plane waves); got {self.far_range!r}")
        if not (math.isfinite(self.far_fmax) and 0 < self.far_fmax <= self.fs / 2):
            raise ValueError(
                f"far_fmax must be in (0, fs/2 = {self.fs / 2}] Hz; got {self.far_fmax!r}"
            )
        if not (math.isfinite(self.far_limit_margin) and self.far_limit_margin > 0):
            raise ValueError(f"far_limit_margin must be > 0; got {self.far_limit_margin!r}")
        if not (math.isfinite(self.rt60) and self.rt60 >= 0):
            raise ValueError(f"rt60 must be >= 0 s (0 = anechoic); got {self.rt60!r}")
        dims = tuple(float(v) for v in self.room_dim)
        if len(dims) != 3 or not all(math.isfinite(v) and v > 0 for v in dims):
            raise ValueError(f"room_dim must be three lengths > 0 m; got {self.room_dim!r}")
        object.__setattr__(self, "room_dim", dims)
        if not 0 < self.room_height < dims[2]:
            raise ValueError(
                f"room_height must be inside the room (0, {dims[2]}) m; got {self.room_height!r}"
            )
        if self.room_origin is not None:
            o = tuple(float(v) for v in self.room_origin)
            if len(o) != 2 or not (0 < o[0] < dims[0] and 0 < o[1] < dims[1]):
                raise ValueError(f"room_origin must be an (x, y) inside the room; got {o!r}")
            object.__setattr__(self, "room_origin", o)
        if isinstance(self.reverb_order, bool) or int(self.reverb_order) != self.reverb_order:
            raise ValueError(f"reverb_order must be an integer >= 0; got {self.reverb_order!r}")
        if self.reverb_order < 0:
            raise ValueError(f"reverb_order must be an integer >= 0; got {self.reverb_order!r}")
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
        moved = sorted(set(d) & {"beta_start", "beta_end"})
        if moved:  # the annealing schedule is the optimizer's
            raise ValueError(f"{moved} belong in [optimizer] (OptimizerConfig), not [objective]")
        unknown = sorted(set(d) - fields)
        if unknown:
            raise ValueError(f"unknown objective keys {unknown}; allowed: {sorted(fields)}")
        kw = dict(d)
        for k in ("band", "near_center", "stages", "stage_weights", "room_dim", "room_origin"):
            if kw.get(k) is not None:
                kw[k] = tuple(kw[k])
        if isinstance(kw.get("near_extent"), list):
            kw["near_extent"] = tuple(kw["near_extent"])
        return cls(**kw)

    def bins(self) -> np.ndarray:
        """rfft bin indices used: ``(K,)`` int."""
        b = _srp.band_bins(int(self.frame_len), float(self.fs), tuple(self.band))
        return b[:: int(self.bin_step)]

    def far_bins(self) -> np.ndarray:
        """rfft bin indices of the far term: :meth:`bins`, or with ``far_band="auto"``
        every ``bin_step``-th bin from 1 up to ``far_fmax``."""
        if self.far_band == "fixed":
            return self.bins()
        b = _srp.band_bins(int(self.frame_len), float(self.fs), (0.0, float(self.far_fmax)))
        return b[b >= 1][:: int(self.bin_step)]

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


# ----------------------------------------------------------------------------- room


class RoomImages(NamedTuple):
    """Precomputed image-source lattice of a shoebox room (array frame, metres).

    The image ``i`` of a source at array-frame ``p = (x, y, 0)`` sits at
    ``sign_i * (p + origin) + shift_i - origin`` (``origin``: room position of the
    array-frame origin, ``(ox, oy, height)``) and carries the amplitude ``amp_i``
    (the product of its wall reflection coefficients). Image 0 is the direct path.

    Attributes:
      sign: ``(I, 3)`` +-1. shift: ``(I, 3)`` m. amp: ``(I,)``. origin: ``(3,)`` m.
      room_dim: ``(3,)`` m.
    """

    sign: np.ndarray
    shift: np.ndarray
    amp: np.ndarray
    origin: np.ndarray
    room_dim: np.ndarray

    def positions(self, source: jax.Array) -> jax.Array:
        """``(I, 3)`` array-frame image positions of a planar source ``(2,)`` (traceable)."""
        p = jnp.concatenate([jnp.asarray(source, jnp.float32), jnp.zeros(1, jnp.float32)])
        o = jnp.asarray(self.origin, jnp.float32)
        return jnp.asarray(self.sign, jnp.float32) * (p + o) + jnp.asarray(self.shift) - o


def room_images(
    room_dim: Sequence[float],
    rt60: float,
    *,
    height: float,
    origin: Sequence[float] | None = None,
    max_order: int = 3,
) -> RoomImages:
    """Image sources (Allen & Berkley) of a shoebox room up to ``max_order`` reflections.

    The uniform energy absorption comes from Sabine's formula for ``rt60``
    (:func:`vinejax.room.room_parameters`); each reflection scales the pressure by
    ``sqrt(1 - absorption)`` (pyroomacoustics' convention).

    Args:
      room_dim: ``(Lx, Ly, Lz)`` m. rt60: reverberation time (s, > 0).
      height: z of the array plane (m). origin: room ``(x, y)`` of the array-frame
        origin (default the room centre). max_order: maximum reflection order.
    """
    from vinejax.room import room_parameters

    dims = np.asarray(room_dim, np.float64)
    if dims.shape != (3,) or np.any(dims <= 0):
        raise ValueError(f"room_dim must be three lengths > 0 m; got {room_dim!r}")
    if not rt60 > 0:
        raise ValueError(f"rt60 must be > 0 s for a reverberant room; got {rt60!r}")
    absorption, _ = room_parameters(tuple(dims.tolist()), float(rt60))
    refl = math.sqrt(max(0.0, 1.0 - absorption))
    o2 = dims[:2] / 2 if origin is None else np.asarray(origin, np.float64)
    o = np.array([o2[0], o2[1], float(height)])
    n = int(max_order)
    signs, shifts, amps = [], [], []
    rng = range(-n, n + 1)
    for nx in rng:
        for ny in rng:
            for nz in rng:
                for px in (0, 1):
                    for py in (0, 1):
                        for pz in (0, 1):
                            nn = np.array([nx, ny, nz])
                            pp = np.array([px, py, pz])
                            # walls at 0 hit |n - p| times, walls at L hit |n| times
                            order = int(np.sum(np.abs(nn - pp) + np.abs(nn)))
                            if order > n:
                                continue
                            signs.append(1 - 2 * pp)
                            shifts.append(2 * nn * dims)
                            amps.append(refl**order)
    sign = np.asarray(signs, np.float32)
    shift = np.asarray(shifts, np.float32)
    amp = np.asarray(amps, np.float32)
    first = int(np.flatnonzero((sign == 1).all(1) & (shift == 0).all(1))[0])
    order_idx = np.r_[first, np.delete(np.arange(amp.size), first)]
    return RoomImages(sign[order_idx], shift[order_idx], amp[order_idx], o, dims)


def room_transfer(
    true_mics: jax.Array,
    source: jax.Array,
    images: RoomImages,
    omega: jax.Array,
    c: float,
) -> tuple[jax.Array, jax.Array]:
    """Source-to-microphone and source-to-centroid transfer functions of the room.

    ``H_m(k) = sum_i amp_i (R0 / d_mi) exp(-j w_k (d_mi - R0) / c)`` with ``R0`` the
    direct distance to the array-frame origin (so the direct path alone gives the
    anechoic model of :func:`vinejax.simulate.propagation`).

    Returns:
      ``(H (M, K) complex64, reference power () = mean_k |H_origin(k)|^2)``.
    """
    img = images.positions(source)  # (I, 3)
    mic3 = jnp.concatenate([true_mics, jnp.zeros((true_mics.shape[0], 1), true_mics.dtype)], 1)
    pts = jnp.concatenate([mic3, jnp.zeros((1, 3), mic3.dtype)], 0)  # mics + origin
    d = jnp.sqrt(jnp.sum((pts[:, None, :] - img[None]) ** 2, axis=-1) + 1e-12)  # (M+1, I)
    r0 = d[-1, 0]
    a = jnp.asarray(images.amp) * r0 / d  # (M+1, I)
    ph = -omega[None, None, :] * ((d - r0) / c)[..., None]  # (M+1, I, K)
    h = jnp.sum(a[..., None] * jax.lax.complex(jnp.cos(ph), jnp.sin(ph)), axis=1)  # (M+1, K)
    ref_pow = jnp.mean(jnp.abs(h[-1]) ** 2)
    return h[:-1].astype(jnp.complex64), ref_pow


# ----------------------------------------------------------------------------- synthesis


def diffuse_mixing(mics: jax.Array, freqs: jax.Array, *, dim: int = 3, c: float = SPEED_OF_SOUND):
    """``(K, M, M)`` real factor ``A`` with ``A A^T = Gamma(f_k)`` (unit row norms).

    :func:`vinejax.simulate.diffuse_mixing` -- the simulator's own factor -- with
    diagonal loading ``1e-4`` (the objective's training draws were made with it;
    the simulator uses ``1e-6``), so ``A z`` has the simulator's noise distribution
    up to that loading. No gradient flows through it.
    """
    return _sim.diffuse_mixing(mics, freqs, dim=dim, c=c, loading=1e-4)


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
    images: RoomImages | None = None,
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
      images: optional :class:`RoomImages` (near field only): the source reaches the
        microphones through the room (:func:`room_transfer`) and the SNR refers to
        the direct + reflected power at the array centroid.
    """
    n_mics, n_bins = true_mics.shape[0], freqs.shape[0]
    omega = 2.0 * jnp.pi * freqs
    ref = jnp.zeros((2,), jnp.float32)
    var = float(nfft)
    s = _cgauss(jax.random.fold_in(key, 0), (n_bins,), var)
    noise_pow = 10.0 ** (-snr_db / 10.0)
    if images is not None and field == "near":
        h, ref_pow = room_transfer(true_mics, source, images, omega, c)
        x = h * s[None, :]
        noise_pow = noise_pow * ref_pow
    else:
        tau, gain = propagation(true_mics, source, field=field, reference=ref, c=c)
        x = gain[:, None] * jnp.exp(-1j * omega[None, :] * tau[:, None]) * s[None, :]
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
    cos, sin = _pair_phases(mics, grid, omega, field=field, c=c)
    k = omega.shape[0]
    hp = jax.lax.Precision.HIGHEST
    re = jnp.einsum("spk,pgk->spg", cross.real, cos, precision=hp)
    im = jnp.einsum("spk,pgk->spg", cross.imag, sin, precision=hp)
    return (re - im) / k


def _pair_phases(mics, grid, omega, *, field, c):
    """``cos, sin`` of ``w_k tau_p(x_g)``: ``(P, G, K)`` each."""
    pairs = _srp.pair_indices(mics.shape[0])
    ph = _srp.tdoa(mics, grid, field, c, pairs).T[:, :, None] * omega  # (P, G, K)
    return jnp.cos(ph), jnp.sin(ph)


def stage_maps(
    spec: jax.Array,
    mics: jax.Array,
    grid: jax.Array,
    omega: jax.Array,
    pair_weights: jax.Array,
    bin_weights: jax.Array | None = None,
    *,
    field: str,
    c: float,
) -> jax.Array:
    """SRP maps ``(T, S, G)`` of every eversion stage from band spectra ``(S, M, K)``.

    ``pair_weights (T, P)`` selects each stage's pairs; ``bin_weights (T, K)`` (optional)
    weights each stage's bins (normalised per stage), e.g. the far-field auto band.
    Without ``bin_weights`` this is ``einsum("tp,spg->tsg", pair_weights, pair_maps(...))``.
    """
    if bin_weights is None:
        rp = pair_maps(spec, mics, grid, omega, field=field, c=c)
        return jnp.einsum("tp,spg->tsg", pair_weights, rp)
    pairs = _srp.pair_indices(mics.shape[0])
    xt = _srp.phat(spec)
    cross = xt[:, pairs[:, 0], :] * jnp.conj(xt[:, pairs[:, 1], :])  # (S, P, K)
    cos, sin = _pair_phases(mics, grid, omega, field=field, c=c)
    bw = bin_weights / jnp.sum(bin_weights, axis=-1, keepdims=True)  # (T, K)
    w = pair_weights[:, None, :, None] * bw[:, None, None, :]  # (T, 1, P, K)
    hp = jax.lax.Precision.HIGHEST
    re = jnp.einsum("tspk,pgk->tsg", w * cross.real[None], cos, precision=hp)
    im = jnp.einsum("tspk,pgk->tsg", w * cross.imag[None], sin, precision=hp)
    return re - im


def far_auto_weights(
    mics: jax.Array,
    pair_weights: jax.Array,
    freqs: jax.Array,
    *,
    step_deg: float,
    far_range: float,
    c: float,
    bin_width: float,
    sharpness: float = 100.0,
) -> jax.Array:
    """Smooth ``(T, K)`` bin weights of the core's far-field auto band per stage.

    ``f_max = min(c / (d step), 2 far_range c / d^2)`` (:func:`vinejax.srp.auto_band`)
    with ``d`` the stage's aperture, a softmax-weighted (``sharpness`` 1/m) maximum of
    its pair distances; weight ``sigmoid((f_max - f_k) / bin_width)``.
    """
    pairs = _srp.pair_indices(mics.shape[0])
    dvec = mics[pairs[:, 0]] - mics[pairs[:, 1]]
    dist = jnp.sqrt(jnp.sum(dvec * dvec, axis=-1) + 1e-12)  # (P,)
    logits = jnp.where(pair_weights > 0, sharpness * dist[None, :], -jnp.inf)
    d = jnp.sum(jax.nn.softmax(logits, axis=-1) * dist[None, :], axis=-1)  # (T,)
    d = jnp.maximum(d, 1e-3)
    fmax = jnp.minimum(c / (d * math.radians(step_deg)), 2.0 * far_range * c / (d * d))
    return jax.nn.sigmoid((fmax[:, None] - freqs[None, :]) / bin_width)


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

    ``fn(mics (M, 2), beta, scenarios=None) -> (loss (), aux dict)`` is pure and
    differentiable; ``scenarios`` (a :class:`ScenarioSet` with the shapes of the one
    the objective was built with, e.g. a fresh draw per epoch) replaces the built-in
    draw and may be traced. ``aux`` holds ``near`` (m) and ``far`` (rad)
    stage-weighted soft errors, the per-stage values ``near_stage`` / ``far_stage``
    (T,), and ``crb`` when used.

    With a far-field constraint, ``far_ref_fn(beta, scenarios=None) -> ()`` is the
    reference array's full-array soft far error; ``fn(..., far_ref=value)`` takes it
    precomputed (the optimizer evaluates it once per step, outside its vmap over
    restarts), otherwise ``fn`` computes it inline.
    """

    fn: Any
    config: ObjectiveConfig
    masks: np.ndarray
    weights: np.ndarray
    scenarios: ScenarioSet | None = None
    far_ref_fn: Any = None


def _check_in_room(points: np.ndarray, images: RoomImages) -> None:
    """Raise ValueError if array-frame points ``(K, 2)`` lie outside the room."""
    q = np.asarray(points, np.float64).reshape(-1, 2) + images.origin[:2]
    bad = np.any((q <= 0) | (q >= images.room_dim[:2]), axis=-1)
    if np.any(bad):
        raise ValueError(
            f"{int(bad.sum())} near-field sources lie outside the {images.room_dim.tolist()} m "
            "room (array centroid at room_origin): use a larger room_dim, move room_origin or "
            "shorten near_distance"
        )


def make_objective(
    scenarios: ScenarioSet,
    spec: ScenarioSpec,
    config: ObjectiveConfig,
    *,
    chunk: int = 16,
    far_reference: Any = None,
) -> Objective:
    """Build the expected-error objective for arrays of ``scenarios.n_mics`` microphones.

    Args:
      scenarios: fixed draw (common random numbers); also fixes the shapes of any
        draw passed to ``fn`` later.
      spec: the distribution it came from (noise model, ``mic_sigma``).
      config: objective settings.
      chunk: scenarios per block (bounds memory; each block is rematerialised in
        the backward pass).
      far_reference: ``(M, 2)`` centred reference array (m) of the far-field
        constraint (``config.far_limit_weight > 0``), in deployment order.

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
    df = float(config.fs) / int(config.frame_len)
    freqs = jnp.asarray(config.bins() * df, jnp.float32)
    far_freqs = jnp.asarray(config.far_bins() * df, jnp.float32)
    near_grid = jnp.asarray(config.near_grid())
    far_grid = jnp.asarray(config.far_grid())
    sigma = float(spec.mic_sigma)
    c = float(config.c)
    chunk = max(1, int(chunk))
    shapes = jax.tree_util.tree_map(lambda a: (a.shape, a.dtype), scenarios)
    images = None
    if config.rt60 > 0:
        images = room_images(
            config.room_dim,
            config.rt60,
            height=config.room_height,
            origin=config.room_origin,
            max_order=config.reverb_order,
        )
        _check_in_room(np.asarray(scenarios.near_source), images)

    def term(mics, beta, src, snr, keys, err, noise_sources, field, grid, fr):
        n = src.shape[0]
        n_chunks = -(-n // chunk)
        pad = n_chunks * chunk - n
        valid = jnp.concatenate([jnp.ones(n), jnp.zeros(pad)]).reshape(n_chunks, chunk)
        om = 2.0 * jnp.pi * fr
        mixing = (
            diffuse_mixing(mics, fr, dim=spec.diffuse_dim, c=c) if spec.noise == "diffuse" else None
        )
        bw = None
        if field == "far" and config.far_band == "auto":
            bw = far_auto_weights(
                mics,
                pw,
                fr,
                step_deg=float(config.far_auto_step_deg),
                far_range=float(config.far_range),
                c=c,
                bin_width=df * int(config.bin_step),
            )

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
                    fr,
                    nfft=int(config.frame_len),
                    field=field,
                    noise=spec.noise,
                    mixing=mixing,
                    noise_sources=noise_sources,
                    noise_source_fraction=spec.noise_source_fraction,
                    sensor_noise_db=spec.sensor_noise_db,
                    c=c,
                    images=images if field == "near" else None,
                )

            x = jax.vmap(one)(s, r, k, e)  # (C, M, K)
            maps = stage_maps(x, mics, grid, om, pw, bw, field=field, c=c)  # (T, C, G)
            err_ = soft_errors(
                maps, grid, s[None], beta, form=config.form, directions=(field == "far")
            )  # (T, C)
            return carry + jnp.sum(err_ * v[None], axis=1), None

        xs = (padded(src), padded(snr), padded(keys), padded(err), valid)
        total, _ = jax.lax.scan(jax.checkpoint(block), jnp.zeros(masks.shape[0]), xs)
        return total / n  # (T,)

    use_near = scenarios.n_near > 0 and config.near_weight > 0
    use_far = scenarios.n_far > 0 and (config.far_weight > 0 or config.far_limit_weight > 0)
    ref_mics = None
    if config.far_limit_weight > 0:
        if far_reference is None:
            raise ValueError(
                "far_limit_weight > 0 needs far_reference: the (M, 2) reference array (e.g. "
                "the circle preset) whose far-field error the design must not exceed"
            )
        ref_mics = jnp.asarray(far_reference, jnp.float32)
        if ref_mics.shape != (n_mics, 2):
            raise ValueError(
                f"far_reference must have shape ({n_mics}, 2); got {tuple(ref_mics.shape)}"
            )
        if scenarios.n_far == 0:
            raise ValueError("far_limit_weight > 0 needs far-field scenarios (n_far > 0)")
    full = int(np.argmax(masks.sum(1)))  # the stage with the most microphones
    crb_fn = None
    if config.crb_weight > 0:
        from .crb import make_crb_objective

        crb_fn = make_crb_objective(scenarios, spec, config, masks, weights)

    def far_ref_fn(beta, scen=None):
        scen = scenarios if scen is None else scen
        ref_t = term(
            ref_mics,
            beta,
            scen.far_direction,
            scen.far_snr,
            scen.far_keys,
            scen.far_mic_err,
            scen.noise_sources,
            "far",
            far_grid,
            far_freqs,
        )
        return jax.lax.stop_gradient(ref_t[full])

    def fn(mics, beta, scen=None, far_ref=None):
        if scen is None:
            scen = scenarios
        elif not isinstance(scen, ScenarioSet):
            raise ValueError(f"scenarios must be a ScenarioSet; got {type(scen).__name__}")
        else:
            got = jax.tree_util.tree_map(lambda a: (a.shape, a.dtype), scen)
            if got != shapes:
                raise ValueError(
                    "scenarios passed to the objective must have the shapes of the draw it "
                    f"was built with (same n_near, n_far, n_mics, noise sources); got {got}, "
                    f"expected {shapes}"
                )
        mics = jnp.asarray(mics, jnp.float32)
        zero = jnp.zeros(masks.shape[0])
        ns = scen.noise_sources
        near_t = (
            term(
                mics,
                beta,
                scen.near_source,
                scen.near_snr,
                scen.near_keys,
                scen.near_mic_err,
                ns,
                "near",
                near_grid,
                freqs,
            )
            if use_near
            else zero
        )
        far_t = (
            term(
                mics,
                beta,
                scen.far_direction,
                scen.far_snr,
                scen.far_keys,
                scen.far_mic_err,
                ns,
                "far",
                far_grid,
                far_freqs,
            )
            if use_far
            else zero
        )
        near = jnp.sum(wt * near_t)
        far = jnp.sum(wt * far_t)
        loss = config.near_weight * near + config.far_weight * far
        aux = {"near": near, "far": far, "near_stage": near_t, "far_stage": far_t}
        if ref_mics is not None:
            ref = far_ref_fn(beta, scen) if far_ref is None else jax.lax.stop_gradient(far_ref)
            ratio = far_t[full] / (config.far_limit_margin * ref)
            aux["far_ref_full"] = ref
            aux["far_excess"] = jax.nn.relu(ratio - 1.0)
            loss = loss + config.far_limit_weight * aux["far_excess"]
        if crb_fn is not None:
            crb = crb_fn(mics, scen)
            aux["crb"] = crb
            loss = loss + config.crb_weight * crb
        return loss, aux

    return Objective(
        fn, config, masks, weights, scenarios, far_ref_fn if ref_mics is not None else None
    )
