"""Scenario distributions for array design and batch evaluation.

A *scenario* is one simulated frame: a source (near-field position or far-field
direction), an SNR, a random key for the source / noise realisation and a draw
of the microphone position error. Scenarios are drawn once from a
:class:`ScenarioSpec` and then held fixed (common random numbers): every
optimizer step sees the same frames, so the loss is a deterministic function of
the path and its gradient has low variance. Held-out evaluation draws a second
set with another seed.

Frame of reference: positions are relative to the centroid of the *full*
(nominal) microphone array, which every design and evaluation routine moves to
the origin; +x is the growth direction of the vine (the paper's presets grow
along +x). So ``near_azimuth_deg = (-45, 45)`` is a sector ahead of the robot,
and sources stay put while the vine everts (partial arrays are not re-centred).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["NOISE_KINDS", "ScenarioSpec", "ScenarioSet", "draw_scenarios"]

NOISE_KINDS = ("diffuse", "white", "none")


def _is_int(v: Any) -> bool:
    """An integer (numpy integers too), not a bool and not a float."""
    return isinstance(v, int | np.integer) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    """A real number (int or float, numpy scalars too), not a bool."""
    return isinstance(v, int | float | np.integer | np.floating) and not isinstance(v, bool)


def _pair(name: str, value: Any, *, lo: float | None = None) -> tuple[float, float]:
    try:
        a, b = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a pair (low, high); got {value!r}") from None
    if not (math.isfinite(a) and math.isfinite(b)) or b < a:
        raise ValueError(f"{name} must be finite with low <= high; got {value!r}")
    if lo is not None and a < lo:
        raise ValueError(f"{name} must be >= {lo}; got {value!r}")
    return a, b


@dataclasses.dataclass(frozen=True)
class ScenarioSpec:
    """Distribution of localization scenarios (all ranges are sampled uniformly).

    Attributes:
      n_near: number of near-field scenarios (frames).
      near_distance: ``(rmin, rmax)`` source distance from the array centroid (m).
      near_azimuth_deg: ``(amin, amax)`` source azimuth (degrees from +x, the growth
        direction). ``(-180, 180)`` is all around; ``(-45, 45)`` a sector ahead.
      n_far: number of far-field scenarios (plane waves).
      far_azimuth_deg: ``(amin, amax)`` far-field direction azimuths (degrees).
      snr_db: ``(lo, hi)`` SNR at the array centroid (dB), per scenario.
      noise: ambient field, ``"diffuse"`` (isotropic, realistic), ``"white"`` or ``"none"``.
      diffuse_dim: 3 (spherically isotropic, ``sin x / x``) or 2 (cylindrical, ``J0``).
      noise_sources: ``((x, y), ...)`` positions of directional noise sources (m,
        e.g. ventilation ducts), relative to the centroid; empty for none.
      noise_source_fraction: share of the ambient power carried by ``noise_sources``.
      mic_sigma: microphone position error (m, per coordinate): the simulated (true)
        array is the nominal one plus ``N(0, mic_sigma^2)``; the localizer assumes
        the nominal one.
      sensor_noise_db: white self-noise this many dB below the source power, or None.
    """

    n_near: int = 64
    near_distance: tuple[float, float] = (0.5, 1.0)
    near_azimuth_deg: tuple[float, float] = (-180.0, 180.0)
    n_far: int = 0
    far_azimuth_deg: tuple[float, float] = (-180.0, 180.0)
    snr_db: tuple[float, float] = (13.0, 13.0)
    noise: str = "diffuse"
    diffuse_dim: int = 3
    noise_sources: tuple[tuple[float, float], ...] = ()
    noise_source_fraction: float = 0.5
    mic_sigma: float = 0.0
    sensor_noise_db: float | None = None

    def __post_init__(self) -> None:
        for name in ("n_near", "n_far"):
            v = getattr(self, name)
            if not _is_number(v) or not math.isfinite(v) or int(v) != v or v < 0:
                raise ValueError(f"{name} must be an integer >= 0; got {v!r}")
            object.__setattr__(self, name, int(v))
        for name in ("noise_source_fraction", "mic_sigma"):
            if not _is_number(getattr(self, name)):
                raise ValueError(f"{name} must be a number; got {getattr(self, name)!r}")
        if self.sensor_noise_db is not None and not (
            _is_number(self.sensor_noise_db) and math.isfinite(self.sensor_noise_db)
        ):
            raise ValueError(
                f"sensor_noise_db must be a finite number of dB or None; got "
                f"{self.sensor_noise_db!r}"
            )
        if self.n_near + self.n_far == 0:
            raise ValueError(
                "the scenario set is empty (n_near = n_far = 0): ask for at least one "
                "near-field or far-field scenario"
            )
        d = _pair("near_distance", self.near_distance, lo=0.0)
        if self.n_near and d[0] <= 0:
            raise ValueError(f"near_distance must be > 0 m (sources at the centroid); got {d}")
        object.__setattr__(self, "near_distance", d)
        object.__setattr__(
            self, "near_azimuth_deg", _pair("near_azimuth_deg", self.near_azimuth_deg)
        )
        object.__setattr__(self, "far_azimuth_deg", _pair("far_azimuth_deg", self.far_azimuth_deg))
        object.__setattr__(self, "snr_db", _pair("snr_db", self.snr_db))
        if self.noise not in NOISE_KINDS:
            raise ValueError(f"noise must be one of {NOISE_KINDS}; got {self.noise!r}")
        if not _is_int(self.diffuse_dim) or self.diffuse_dim not in (2, 3):
            raise ValueError(f"diffuse_dim must be 2 or 3; got {self.diffuse_dim!r}")
        try:
            ns = (
                np.asarray(self.noise_sources, dtype=np.float64).reshape(-1, 2)
                if len(self.noise_sources)
                else np.zeros((0, 2))
            )
        except (TypeError, ValueError):
            raise ValueError(
                f"noise_sources must be (x, y) pairs (m); got {self.noise_sources!r}"
            ) from None
        if not np.all(np.isfinite(ns)):
            raise ValueError(
                f"noise_sources must be finite (x, y) pairs; got {self.noise_sources!r}"
            )
        object.__setattr__(self, "noise_sources", tuple(map(tuple, ns.tolist())))
        f = float(self.noise_source_fraction)
        if not 0.0 <= f <= 1.0:
            raise ValueError(f"noise_source_fraction must be in [0, 1]; got {f!r}")
        if not (math.isfinite(self.mic_sigma) and self.mic_sigma >= 0):
            raise ValueError(f"mic_sigma must be a finite length >= 0 m; got {self.mic_sigma!r}")
        if self.noise == "none" and not ns.size and self.sensor_noise_db is None:
            pass  # noiseless frames are allowed (useful in tests), the SNR is then unused

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ScenarioSpec:
        """Build from a TOML/JSON table; unknown keys raise ValueError naming them."""
        if not isinstance(d, dict):
            raise ValueError(f"the scenarios must be a table of key = value; got {d!r}")
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - fields)
        if unknown:
            raise ValueError(f"unknown scenario keys {unknown}; allowed: {sorted(fields)}")
        kw = dict(d)
        for k in ("near_distance", "near_azimuth_deg", "far_azimuth_deg", "snr_db"):
            if k in kw:
                if not isinstance(kw[k], list | tuple):
                    raise ValueError(f"{k} must be a pair [low, high]; got {kw[k]!r}")
                kw[k] = tuple(kw[k])
        if "noise_sources" in kw:
            ns = kw["noise_sources"]
            if not isinstance(ns, list | tuple) or not all(isinstance(p, list | tuple) for p in ns):
                raise ValueError(f"noise_sources must be a list of [x, y] pairs (m); got {ns!r}")
            kw["noise_sources"] = tuple(tuple(p) for p in ns)
        return cls(**kw)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (inverse of :meth:`from_dict`)."""
        d = dataclasses.asdict(self)
        for k, v in d.items():
            if isinstance(v, tuple):
                d[k] = [list(x) if isinstance(x, tuple) else x for x in v]
        return d


class ScenarioSet(NamedTuple):
    """A fixed draw of scenarios (a pytree of arrays; see :func:`draw_scenarios`).

    Attributes:
      near_source: ``(Sn, 2)`` source positions (m, relative to the array centroid).
      near_snr: ``(Sn,)`` SNR (dB).
      near_keys: ``(Sn, 2)`` uint32 raw PRNG keys (one frame each).
      near_mic_err: ``(Sn, M, 2)`` standard-normal position-error draws (scaled by
        ``mic_sigma`` at use).
      far_direction: ``(Sf, 2)`` unit vectors towards the far-field sources.
      far_snr, far_keys, far_mic_err: as for the near field.
      noise_sources: ``(K, 2)`` directional noise source positions (m), K may be 0.
    """

    near_source: jax.Array
    near_snr: jax.Array
    near_keys: jax.Array
    near_mic_err: jax.Array
    far_direction: jax.Array
    far_snr: jax.Array
    far_keys: jax.Array
    far_mic_err: jax.Array
    noise_sources: jax.Array

    @property
    def n_near(self) -> int:
        return int(self.near_source.shape[0])

    @property
    def n_far(self) -> int:
        return int(self.far_direction.shape[0])

    @property
    def n_mics(self) -> int:
        return int(self.near_mic_err.shape[1])

    def subset(self, near: Sequence[int] | slice, far: Sequence[int] | slice) -> ScenarioSet:
        """The scenarios ``near`` / ``far`` (index arrays or slices)."""
        return ScenarioSet(
            self.near_source[near],
            self.near_snr[near],
            self.near_keys[near],
            self.near_mic_err[near],
            self.far_direction[far],
            self.far_snr[far],
            self.far_keys[far],
            self.far_mic_err[far],
            self.noise_sources,
        )


def draw_scenarios(
    spec: ScenarioSpec, n_mics: int, seed: int = 0, epoch: int | None = None
) -> ScenarioSet:
    """Draw a fixed scenario set (common random numbers for a whole design run).

    Args:
      spec: the distribution.
      n_mics: microphones of the (full) arrays the set will be used with (sets the
        shape of the position-error draws).
      seed: integer seed; a different seed gives an independent (held-out) set.
      epoch: optional epoch index: ``(seed, epoch)`` gives another independent draw
        of the same shapes (training scenarios resampled per epoch); None is the
        plain ``seed`` draw. Draws with an epoch never coincide with plain draws.

    Returns:
      :class:`ScenarioSet`.
    """
    if not isinstance(spec, ScenarioSpec):
        raise ValueError(f"spec must be a ScenarioSpec; got {type(spec).__name__}")
    if isinstance(n_mics, bool) or int(n_mics) != n_mics or n_mics < 2:
        raise ValueError(f"n_mics must be an integer >= 2; got {n_mics!r}")
    n_mics = int(n_mics)
    entropy = [int(seed), 0x5EED]
    if epoch is not None:
        if isinstance(epoch, bool) or int(epoch) != epoch or epoch < 0:
            raise ValueError(f"epoch must be an integer >= 0 or None; got {epoch!r}")
        entropy += [0xE90C, int(epoch)]
    rng = np.random.default_rng(np.random.SeedSequence(entropy))
    sn, sf = spec.n_near, spec.n_far
    r = rng.uniform(*spec.near_distance, size=sn)
    az = np.deg2rad(rng.uniform(*spec.near_azimuth_deg, size=sn))
    near = np.stack([r * np.cos(az), r * np.sin(az)], -1)
    near_snr = rng.uniform(*spec.snr_db, size=sn)
    near_err = rng.standard_normal((sn, n_mics, 2))
    faz = np.deg2rad(rng.uniform(*spec.far_azimuth_deg, size=sf))
    far = np.stack([np.cos(faz), np.sin(faz)], -1)
    far_snr = rng.uniform(*spec.snr_db, size=sf)
    far_err = rng.standard_normal((sf, n_mics, 2))
    keys = rng.integers(0, 2**32, size=(sn + sf, 2), dtype=np.uint32)
    ns = np.asarray(spec.noise_sources, dtype=np.float64).reshape(-1, 2)
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    return ScenarioSet(
        near_source=f32(near.reshape(sn, 2)),
        near_snr=f32(near_snr),
        near_keys=jnp.asarray(keys[:sn]),
        near_mic_err=f32(near_err),
        far_direction=f32(far.reshape(sf, 2)),
        far_snr=f32(far_snr),
        far_keys=jnp.asarray(keys[sn:]),
        far_mic_err=f32(far_err),
        noise_sources=f32(ns),
    )
