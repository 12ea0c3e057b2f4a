"""Rerun the paper's experiments (sections IV and V) in simulation, next to its numbers.

Six experiments, with the paper's parameters (44.1 kHz, 2048-sample frames, 300 frames
per condition, white Gaussian source, SNR at the array centre):

==============  ============================================================  ========
name            what                                                          figure
==============  ============================================================  ========
placement-ff    circle, source 290 deg at 2 m, SNR sweep, wall/body/tail      Fig. 5
placement-nf    same at 0.75 m, 3 m x 3 m / 5 cm grid                         Fig. 6
config-ff       linear, double linear, circle, sinusoid; azimuth -180..180    Fig. 7
                (30 deg steps); 2 m; 13 dB
config-nf       double linear, circle, sinusoid; 0.5 m; 13 dB                 Fig. 8
distance        circle, 60 deg, 0.5 ... 5.8 m; mean error and RMSE            Fig. 9
demo            semicircle + straight end deployed 2, 3, 4, 5 mics; source    Fig. 10
                0.5 m from the array centre; 408/408/343/278 frames
==============  ============================================================  ========

Scene model (every choice is a parameter of :class:`Settings`, defaults reasoned, none
tuned to the paper's numbers):

* the source is a point source at the stated distance also in the "far-field"
  experiments (the paper's speaker was 2 m away; the far-field localizer then carries
  the plane-wave model error, as on the hardware); ``far_source="plane"`` gives ideal
  plane waves;
* placement acoustics from :mod:`vinejax.placement` (configuration, distance and demo
  experiments use the wall mount: the paper does not state the configuration
  experiments' mounting, and its demo used wall mounts); the ambient noise passes the
  same mounting (its diffuse-field gain);
* ambient noise: a 3-D diffuse field (a room's noise) plus two directional noise sources
  (ventilation duct, equipment) carrying ``noise_source_fraction`` of the ambient power,
  at the SNR of the paper (source : ambient power at the array centre; with a white
  source and white ambient noise the A-weighted ratio the paper measured equals the
  broadband ratio); microphone self-noise 16 dB below the ambient (ICS-43434: 29 dB(A)
  equivalent input noise vs the lab's 45 dB(A));
* microphone position error: the localizer assumes positions perturbed by
  ``mic_sigma`` (1.5 cm per coordinate), a new draw for every block of ``batch`` (100)
  frames, i.e. a Monte Carlo over the unknown mounting offsets (deployment stages share
  the draw of the full array);
* optional reverberant room (:mod:`vinejax.room`, image-source method): the source is
  rendered with the room impulse responses; the ambient stays the diffuse + directional
  model (a room's noise field is already diffuse).

Grids: far field a 1-degree azimuth circle (360 directions); near field the paper's
3 m x 3 m / 5 cm grid centred on the array centre (3600 points); the distance experiment
needs a grid containing the 5.8 m source: 12 m x 12 m at 5 cm, centred on the array
(57 600 points, about 4x the cost of a 10 cm grid; a 10 cm grid misses the sharp peak of
sources within 0.2 m of a microphone). Every grid uses the quadratic sub-grid refinement,
and the SRP band is vinejax's anti-aliasing band for the grid (``band="auto"``,
:func:`vinejax.srp.auto_band`; the paper does not state its band; ``band=None`` gives
the full band, which on these grids aliases for sources near the array).

Use :func:`run_experiments` and :func:`write_report`, or ``vinejax reproduce``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

__all__ = [
    "EXPERIMENTS",
    "PAPER",
    "Settings",
    "Condition",
    "quick_settings",
    "build_conditions",
    "run_experiments",
    "unfit_conditions",
    "write_report",
    "check_findings",
]

#: Experiment name -> (title, paper figure, paper section).
EXPERIMENTS: dict[str, tuple[str, str, str]] = {
    "placement-ff": ("Microphone placement, far field", "Fig. 5", "IV-B.1"),
    "placement-nf": ("Microphone placement, near field", "Fig. 6", "IV-B.2"),
    "config-ff": ("Robot configuration, far field", "Fig. 7", "IV-C.1"),
    "config-nf": ("Robot configuration, near field", "Fig. 8", "IV-C.2"),
    "distance": ("Sound source distance", "Fig. 9", "IV-D"),
    "demo": ("Eversion demonstration", "Fig. 10", "V"),
}

#: The paper's numbers (all from the text; per-curve values exist only in the figures).
#: Each entry: group -> {statistic: value}. Units: degrees (far field), metres (near).
PAPER: dict[str, dict[str, dict[str, float]]] = {
    "placement-ff": {
        "tail": {"mean_all": 10.4, "std_all": 4.6},
        "wall": {"mean_above0": 1.49},
        "body": {"mean_above0": 0.51},
    },
    "placement-nf": {
        "wall": {"mean_all": 0.17, "std_all": 0.13},
        "body": {"mean_all": 1.012, "std_all": 0.788},
        "tail": {"mean_all": 2.3},
    },
    "config-ff": {
        "linear": {"mean_all": 45.9, "std_all": 52.2},
        "double-linear": {"mean_all": 5.6, "std_all": 27.0},
        "sinusoid": {"mean_all": 2.9, "std_all": 16.7},
        "circle": {"mean_all": 1.1, "std_all": 3.9},
    },
    "config-nf": {
        "circle": {"mean_all": 0.034, "std_all": 0.042},
        "double-linear": {"mean_all": 0.083, "std_all": 0.087},
        "sinusoid": {"mean_all": 0.079, "std_all": 0.094},
    },
    "distance": {
        "0.5": {"mean": 0.03, "rmse": 0.056},
        "0.9": {"mean": 0.198, "rmse": 0.364},
        "1.4": {"mean": 0.279, "rmse": 0.423},
        "2.8": {"rmse_min": 0.92},
        "3.8": {"rmse_min": 0.92},
        "5.8": {"rmse_min": 0.92},
    },
    "demo": {
        "2": {"mean": 2.4, "n": 408},
        "3": {"mean": 0.216, "n": 408},
        "4": {"mean": 0.299, "n": 343},
        "5": {"mean": 0.281, "n": 278},
    },
}

PLACEMENTS = ("wall", "body", "tail")
FF_SHAPES = ("linear", "double-linear", "circle", "sinusoid")
NF_SHAPES = ("double-linear", "circle", "sinusoid")
DISTANCES = (0.5, 0.9, 1.4, 1.8, 2.8, 3.8, 5.8)
DEMO_FRAMES = (408, 408, 343, 278)
AZIMUTHS = tuple(range(-180, 181, 30))


@dataclasses.dataclass(frozen=True)
class Settings:
    """Parameters of a reproduction run (defaults: the paper's, plus reasoned impairments).

    Attributes:
      fs: sample rate (Hz).
      frame_len: samples per frame.
      n_frames: frames per condition (the demo scales its 408/408/343/278 by n_frames/300).
      snrs: SNR sweep of the placement experiments (dB).
      config_snr: SNR of the configuration, distance and demo experiments (dB).
      azimuths: azimuth sweep of the configuration experiments (degrees).
      distances: source distances of the distance experiment (m).
      noise: background ambient field of the simulator ("diffuse", "white", "none").
      diffuse_dim: 3 (spherically isotropic room noise) or 2.
      noise_sources: directional noise source positions in the array frame (m).
      noise_source_fraction: share of the ambient power carried by the noise sources.
      sensor_below_ambient_db: microphone self-noise level below the ambient (dB), or
        None for no self-noise.
      mic_sigma: std of the assumed-position error per coordinate (m).
      far_source: "point" (speaker at the stated distance) or "plane" for the far-field
        experiments.
      placement_physics: apply the :mod:`vinejax.placement` models (False: all free).
      room: None (anechoic) or ``(Lx, Ly, Lz)`` metres for a reverberant run.
      rt60: reverberation time of the room (s).
      room_max_order: image-source order override (None: Sabine's).
      demo_azimuth: direction of the demo source from the array centre (degrees).
      demo_sweep: extra demo source directions (beyond the paper; () to skip).
      nf_extent, nf_resolution: near-field grid (m).
      distance_extent, distance_resolution: grid of the distance experiment (m).
      ff_step_deg: far-field azimuth grid step (degrees).
      band: SRP band: ``"auto"`` (default: vinejax's anti-aliasing band for the grid,
        :func:`vinejax.srp.auto_band`, up to 3.4 kHz on a 5 cm grid), None (full band:
        a 5 cm grid then misses the sharp peak of sources near the array) or
        ``(fmin, fmax)`` Hz.
      batch: frames per localizer call (fixed shape: one compilation per geometry).
      seed: base random seed.
    """

    fs: float = 44100.0
    frame_len: int = 2048
    n_frames: int = 300
    snrs: tuple[float, ...] = (-10.0, -5.0, 0.0, 5.0, 10.0, 15.0, 20.0)
    config_snr: float = 13.0
    azimuths: tuple[float, ...] = tuple(float(a) for a in AZIMUTHS)
    distances: tuple[float, ...] = DISTANCES
    noise: str = "diffuse"
    diffuse_dim: int = 3
    noise_sources: tuple[tuple[float, float], ...] = ((-2.0, 2.5), (3.0, -1.0))
    noise_source_fraction: float = 0.3
    sensor_below_ambient_db: float | None = 16.0
    mic_sigma: float = 0.015
    far_source: str = "point"
    placement_physics: bool = True
    room: tuple[float, float, float] | None = None
    rt60: float = 0.3
    room_max_order: int | None = None
    demo_azimuth: float = 180.0
    demo_sweep: tuple[float, ...] = (0.0, 45.0, 90.0, 135.0, 180.0, 225.0, 270.0, 315.0)
    nf_extent: float = 3.0
    nf_resolution: float = 0.05
    distance_extent: float = 12.0
    distance_resolution: float = 0.05
    ff_step_deg: float = 1.0
    band: Any = "auto"
    batch: int = 100
    seed: int = 0

    def validate(self) -> Settings:
        """Check the settings; return self. Raises ValueError naming the bad field."""
        if not (math.isfinite(self.fs) and self.fs > 0):
            raise ValueError(f"fs must be a positive sample rate (Hz); got {self.fs!r}")
        for name in ("frame_len", "n_frames", "batch"):
            v = getattr(self, name)
            if int(v) != v or v < 1:
                raise ValueError(f"{name} must be a positive integer; got {v!r}")
        if self.frame_len < 64:
            raise ValueError(f"frame_len must be >= 64 samples; got {self.frame_len}")
        if self.noise not in ("diffuse", "white", "none"):
            raise ValueError(f"noise must be 'diffuse', 'white' or 'none'; got {self.noise!r}")
        if self.far_source not in ("point", "plane"):
            raise ValueError(f"far_source must be 'point' or 'plane'; got {self.far_source!r}")
        if not (math.isfinite(self.mic_sigma) and self.mic_sigma >= 0):
            raise ValueError(f"mic_sigma must be a length >= 0 (m); got {self.mic_sigma!r}")
        if not 0 <= self.noise_source_fraction <= 1:
            raise ValueError(
                f"noise_source_fraction must be in [0, 1]; got {self.noise_source_fraction!r}"
            )
        if not self.snrs or not self.azimuths or not self.distances:
            raise ValueError("snrs, azimuths and distances must be non-empty sweeps")
        if any(d <= 0 for d in self.distances):
            raise ValueError(f"distances must be > 0 m; got {self.distances!r}")
        if self.room is not None:
            from vinejax.room import DEFAULT_HEIGHT, check_room

            try:
                lz = float(tuple(self.room)[2])
            except (TypeError, ValueError, IndexError):
                lz = math.nan
            if math.isfinite(lz) and 0 < lz <= DEFAULT_HEIGHT:
                raise ValueError(
                    f"room height {lz:g} m: the array plane sits {DEFAULT_HEIGHT:g} m above the "
                    f"floor, so the room must be higher than {DEFAULT_HEIGHT:g} m"
                )
            check_room(self.room, self.rt60, height=DEFAULT_HEIGHT, max_order=self.room_max_order)
        return self

    def to_dict(self) -> dict[str, Any]:
        """JSON-able copy."""
        return dataclasses.asdict(self)


def quick_settings(**overrides: Any) -> Settings:
    """Settings of ``--quick``: 20 frames per condition (the demo's counts scaled)."""
    base = {"n_frames": 20, "batch": 20}
    base.update(overrides)
    return Settings(**base).validate()


@dataclasses.dataclass(frozen=True)
class Condition:
    """One experimental condition (a point of a curve).

    Attributes:
      experiment: experiment name.
      group: curve label (placement or shape, or "2".."5" mics for the demo).
      x: abscissa (SNR dB, azimuth deg, distance m, or mic count).
      array_key: ``(preset, placement, n_mics)`` of the array build.
      source: ``(2,)`` source position in the array frame (m).
      field: localizer field ("far" or "near").
      grid: grid key ("ff", "nf" or "distance").
      snr_db: SNR at the array centre (dB).
      n_frames: frames.
      variant: "main" or a beyond-the-paper variant label.
    """

    experiment: str
    group: str
    x: float
    array_key: tuple[str, str, int]
    source: tuple[float, float]
    field: str
    grid: str
    snr_db: float
    n_frames: int
    variant: str = "main"


def _polar(az_deg: float, dist: float) -> tuple[float, float]:
    a = math.radians(az_deg)
    return (dist * math.cos(a), dist * math.sin(a))


def _demo_counts(settings: Settings) -> list[int]:
    scale = settings.n_frames / 300.0
    return [max(8, int(round(n * scale))) for n in DEMO_FRAMES]


def build_conditions(name: str, settings: Settings) -> list[Condition]:
    """The conditions of one experiment, in plotting order.

    Raises:
      ValueError: unknown experiment name.
    """
    if name not in EXPERIMENTS:
        raise ValueError(f"experiment must be one of {list(EXPERIMENTS)}; got {name!r}")
    s = settings
    out: list[Condition] = []
    if name in ("placement-ff", "placement-nf"):
        far = name == "placement-ff"
        dist = 2.0 if far else 0.75
        for p in PLACEMENTS:
            for snr in s.snrs:
                out.append(
                    Condition(
                        name,
                        p,
                        float(snr),
                        ("circle", p, 5),
                        _polar(290.0, dist),
                        "far" if far else "near",
                        "ff" if far else "nf",
                        float(snr),
                        s.n_frames,
                    )
                )
    elif name in ("config-ff", "config-nf"):
        far = name == "config-ff"
        for shape in FF_SHAPES if far else NF_SHAPES:
            for az in s.azimuths:
                out.append(
                    Condition(
                        name,
                        shape,
                        float(az),
                        (shape, "wall", 5),
                        _polar(az, 2.0 if far else 0.5),
                        "far" if far else "near",
                        "ff" if far else "nf",
                        s.config_snr,
                        s.n_frames,
                    )
                )
    elif name == "distance":
        for d in s.distances:
            out.append(
                Condition(
                    name,
                    "circle",
                    float(d),
                    ("circle", "wall", 5),
                    _polar(60.0, d),
                    "near",
                    "distance",
                    s.config_snr,
                    s.n_frames,
                )
            )
    else:  # demo
        counts = _demo_counts(s)
        for n_mics, n in zip((2, 3, 4, 5), counts, strict=True):
            out.append(
                Condition(
                    name,
                    str(n_mics),
                    float(n_mics),
                    ("semicircle", "wall", n_mics),
                    _demo_source(s.demo_azimuth),
                    "near",
                    "nf",
                    s.config_snr,
                    n,
                )
            )
        # beyond the paper: the same stages with the source at several directions
        per = max(4, int(math.ceil(min(counts) / max(1, len(s.demo_sweep)))))
        for n_mics in (2, 3, 4, 5):
            for az in s.demo_sweep:
                out.append(
                    Condition(
                        name,
                        str(n_mics),
                        float(n_mics),
                        ("semicircle", "wall", n_mics),
                        _demo_source(float(az)),
                        "near",
                        "nf",
                        s.config_snr,
                        per,
                        variant=f"az{az:g}",
                    )
                )
    return out


# ----------------------------------------------------------------------------- arrays


def _final_array(preset: str, placement: str):
    from vinejax import geometry

    return geometry.preset(preset, placement=placement)


def _demo_centre() -> np.ndarray:
    return np.mean(np.asarray(_final_array("semicircle", "wall").positions(), np.float64), 0)


def _demo_source(az_deg: float) -> tuple[float, float]:
    c = _demo_centre()
    p = np.asarray(_polar(az_deg, 0.5)) + c
    return (float(p[0]), float(p[1]))


def _array_for(key: tuple[str, str, int]):
    """VineArray of a build key; demo stages are the first n mics in deployment order."""
    from vinejax import eversion

    preset, placement, n_mics = key
    full = _final_array(preset, placement)
    if n_mics == full.n_mics:
        return full
    stages = eversion.stage_arrays(full, counts=[n_mics])
    return stages[0].array


class _Context:
    """Caches shared by the conditions of a run: arrays, models, grids, localizers."""

    def __init__(self, settings: Settings):
        import jax

        self.s = settings
        self.key = jax.random.PRNGKey(settings.seed)
        self.arrays: dict = {}
        self.localizers: dict = {}
        self.grids: dict = {}
        self.models: dict = {}

    def array(self, key):
        """(VineArray, true mics (M, 2), None) of a build (demo stages: first n deployed)."""
        if key not in self.arrays:
            arr = _array_for(key)
            self.arrays[key] = (arr, np.asarray(arr.positions(), np.float64), None)
        return self.arrays[key]

    def grid(self, name: str, centre: np.ndarray):
        from vinejax import grids

        gkey = (name, tuple(np.round(centre, 6)))
        if gkey not in self.grids:
            s = self.s
            if name == "ff":
                g = grids.azimuth_grid(s.ff_step_deg)
            elif name == "nf":
                g = grids.near_grid_2d(s.nf_extent, s.nf_resolution, center=centre)
            else:
                g = grids.near_grid_2d(s.distance_extent, s.distance_resolution, center=centre)
            self.grids[gkey] = np.asarray(g, np.float32)
        return self.grids[gkey]

    def locator(self, key, field: str, grid_name: str):
        """Jitted ``f(frames (B, M, N), assumed_mics (M, 2)) -> estimates (B, 2)``.

        The SRP map (``vinejax.srp.srp_map``, fast method) takes the microphone positions
        as a traced argument, so every position-error draw reuses one compilation per
        (grid, field, M); the peak is refined like ``make_localizer`` does
        (``vinejax.peaks.quadratic_refine``).
        """
        import jax
        import jax.numpy as jnp

        from vinejax import peaks, srp

        centre = _demo_centre() if key[0] == "semicircle" else np.zeros(2)
        lkey = (grid_name, field, tuple(np.round(centre, 6)))
        if lkey not in self.localizers:
            g_np = self.grid(grid_name, centre)
            table = peaks.refine_table(g_np, directions=(field == "far"))
            g = jnp.asarray(g_np)
            fs = self.s.fs
            band = self.s.band
            if band == "auto":
                band = srp.auto_band(g_np, self.array(key)[1], field, fs)

            @jax.jit
            def run(frames, mics):
                m = srp.srp_map(frames, mics, g, fs, field=field, method="fast", band=band)
                _, idx = peaks.argmax(m, g)
                if table is None:
                    return jnp.take(g, idx, axis=0)
                return peaks.quadratic_refine(m, g, idx, table, directions=(field == "far"))

            self.localizers[lkey] = run
        return self.localizers[lkey]

    def assumed(self, key, draw_key) -> np.ndarray:
        """Assumed positions ``(M, 2)``: true positions plus one position-error draw.

        Deployment stages take the draw of the full array (the same microphones).
        """
        from vinejax.simulate import perturb_mics

        full_key = (key[0], key[1], _final_array(key[0], key[1]).n_mics)
        _, true, _ = self.array(full_key)
        pert = np.asarray(perturb_mics(draw_key, true, self.s.mic_sigma), np.float64)
        if key == full_key:
            return pert
        from vinejax import eversion

        idx = eversion.stage_arrays(_final_array(key[0], key[1]), counts=[key[2]])[0].indices
        return pert[idx]

    def model(self, key, field: str):
        from vinejax.placement import placement_model

        mkey = (key, field)
        if mkey not in self.models:
            arr, _, _ = self.array(key)
            kind = key[1] if self.s.placement_physics else "free"
            self.models[mkey] = placement_model(arr, kind, field=field)
        return self.models[mkey]


# ----------------------------------------------------------------------------- simulation


def _scene_spectra(
    cond: Condition, ctx: _Context, key, scene=None
) -> tuple[np.ndarray, dict[str, Any]]:
    """Spectra ``(L, M, F)`` of one condition: source (through mounting [and room]) +
    ambient (through the mounting's diffuse gain) + self-noise."""
    import jax
    import jax.numpy as jnp

    from vinejax.simulate import simulate_spectra

    s = ctx.s
    _, true, _ = ctx.array(cond.array_key)
    m, n, b = true.shape[0], s.frame_len, s.batch
    n_bins = n // 2 + 1
    freqs = np.fft.rfftfreq(n, 1.0 / s.fs)
    src = np.asarray(cond.source, np.float64)
    plane = cond.field == "far" and s.far_source == "plane"
    sim_field = "far" if plane else "near"
    sim_src = src / np.linalg.norm(src) if plane else src
    model = ctx.model(cond.array_key, sim_field)
    h = model.response(freqs, true, sim_src).astype(np.complex64)
    amb = np.sqrt(model.ambient_gain(freqs)).astype(np.float32)
    noise_src = np.asarray(s.noise_sources, np.float32).reshape(-1, 2)
    noise_kw: dict[str, Any] = {"noise": s.noise, "diffuse_dim": s.diffuse_dim}
    if noise_src.size and s.noise_source_fraction > 0:
        noise_kw.update(noise_sources=noise_src, noise_source_fraction=s.noise_source_fraction)
    elif s.noise == "none":
        raise ValueError("noise='none' needs noise_sources with a fraction > 0")
    n_blocks = -(-cond.n_frames // b)
    info: dict[str, Any] = {}
    ref_power = 1.0
    if scene is not None:
        from vinejax.room import render_source

        rng = np.random.default_rng(int(jax.random.randint(key, (), 0, 2**31 - 1)))
        y, ref_power = render_source(
            rng, true, src, s.fs, n_blocks * b * n, scene, max_order=s.room_max_order
        )
        info["room_pose_deg"] = math.degrees(scene.rotation)
        frames = y.reshape(m, n_blocks * b, n).transpose(1, 0, 2)
        src_spec_all = np.fft.rfft(frames, axis=-1) * h[None]
    blocks = []
    zeros = jnp.zeros((m, n_bins), jnp.complex64)
    for i in range(n_blocks):
        k = jax.random.fold_in(key, i)
        if scene is None:
            xs = simulate_spectra(
                k, true, sim_src, s.fs, b, n, field=sim_field, noise="none", transfer=h
            )
        else:
            xs = jnp.asarray(src_spec_all[i * b : (i + 1) * b], jnp.complex64)
        xn = simulate_spectra(
            k,
            true,
            sim_src,
            s.fs,
            b,
            n,
            snr_db=cond.snr_db,
            field=sim_field,
            transfer=zeros,
            **noise_kw,
        )
        x = xs + math.sqrt(ref_power) * amb[None] * xn
        if s.sensor_below_ambient_db is not None:
            sensor_pow = ref_power * 10.0 ** (-(cond.snr_db + s.sensor_below_ambient_db) / 10.0)
            z = jax.random.normal(jax.random.fold_in(k, 99), (b, m, n), jnp.float32)
            x = x + math.sqrt(sensor_pow) * jnp.fft.rfft(z, axis=-1)
        blocks.append(x)
    spec = jnp.concatenate(blocks, axis=0)[: cond.n_frames]
    return spec, info


def _localize(cond: Condition, ctx: _Context, spec, key) -> tuple[np.ndarray, np.ndarray]:
    """Estimates ``(L, 2)`` and validity ``(L,)``; each block of ``batch`` frames is
    localized with its own draw of the assumed-position error (Monte Carlo over the
    unknown mounting offsets)."""
    import jax
    import jax.numpy as jnp

    s = ctx.s
    run = ctx.locator(cond.array_key, cond.field, cond.grid)
    frames = jnp.fft.irfft(spec, n=s.frame_len, axis=-1).astype(jnp.float32)
    ests = []
    # the 57 600-point distance grid: smaller calls keep the (B, G, P) gather in memory
    b = min(s.batch, 25) if cond.grid == "distance" else s.batch
    n_total = frames.shape[0]
    for i in range(0, n_total, b):
        chunk = frames[i : i + b]
        pad = b - chunk.shape[0]
        if pad:
            chunk = jnp.concatenate([chunk, jnp.zeros((pad,) + chunk.shape[1:], chunk.dtype)])
        mics = ctx.assumed(cond.array_key, jax.random.fold_in(key, 50_000 + i // s.batch))
        ests.append(np.asarray(run(chunk, jnp.asarray(mics, jnp.float32)))[: b - pad])
    est = np.concatenate(ests)
    return est, np.all(np.isfinite(est), axis=-1)


def _errors(cond: Condition, est: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """Errors (deg or m) and, far field, the error to the array-axis mirror image."""
    from vinejax.metrics import azimuth_error, position_error

    src = np.asarray(cond.source, np.float64)
    if cond.field == "far":
        az = np.arctan2(est[:, 1], est[:, 0])
        az_true = math.atan2(src[1], src[0])
        return np.degrees(azimuth_error(az, az_true)), az
    return position_error(est.astype(np.float64), src[None, :]), None


def _mirror_fraction(az_est: np.ndarray, az_true: float, axis_angle: float) -> float | None:
    """Share of frames closer to the mirror image of the source about the array axis."""
    from vinejax.metrics import azimuth_error

    mirror = 2.0 * axis_angle - az_true
    if float(azimuth_error(mirror, az_true)) < math.radians(20.0):
        return None  # source (nearly) on the axis: mirror = source
    closer = azimuth_error(az_est, mirror) < azimuth_error(az_est, az_true)
    return float(np.mean(closer))


def _principal_axis(mics: np.ndarray) -> float:
    c = mics - mics.mean(0)
    _, _, vt = np.linalg.svd(c, full_matrices=False)
    return math.atan2(vt[0, 1], vt[0, 0])


def _scene_for(name: str, conds: list[Condition], ctx: _Context):
    """Room pose shared by an experiment's conditions (None if anechoic)."""
    if ctx.s.room is None:
        return None, {}
    from vinejax.room import fit_scene

    pts = [np.asarray(c.source)[None] for c in conds]
    pts += [ctx.array(c.array_key)[1] for c in conds]
    scene = fit_scene(np.vstack(pts), ctx.s.room, ctx.s.rt60)
    return scene, {}


# ----------------------------------------------------------------------------- runner


def unfit_conditions(names: Sequence[str] | None, settings: Settings) -> tuple[int, int]:
    """``(skipped, total)``: conditions whose source and array cannot fit in the room.

    The runner skips such a condition (``"skipped"`` in its entry); this counts them
    before any simulation (a few milliseconds of geometry, no JAX compilation), so a
    caller can refuse a room that is too small for anything, or say how many are lost.
    ``(0, total)`` for an anechoic run.
    """
    from vinejax.room import fit_scene

    s = settings.validate()
    names = list(EXPERIMENTS) if names is None else list(names)
    conds = [c for nm in names for c in build_conditions(nm, s)]
    if s.room is None:
        return 0, len(conds)
    arrays: dict = {}
    fits: dict = {}
    skipped = 0
    for c in conds:
        k = (c.array_key, c.source)
        if k not in fits:
            if c.array_key not in arrays:
                arrays[c.array_key] = np.asarray(_array_for(c.array_key).positions(), np.float64)
            pts = np.vstack([np.asarray(c.source, np.float64)[None], arrays[c.array_key]])
            fits[k] = fit_scene(pts, s.room, s.rt60) is not None
        skipped += not fits[k]
    return skipped, len(conds)


def run_experiments(
    names: Sequence[str] | None = None,
    settings: Settings | None = None,
    *,
    progress: bool | Callable[[int, int, str], None] = True,
    on_experiment: Callable[[str, dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Run experiments and return JSON-able results.

    Args:
      names: experiment names (default all, in :data:`EXPERIMENTS` order).
      settings: run parameters (default :class:`Settings`).
      progress: True for a tqdm progress bar, False for none, or a callback
        ``(done, total, label)``.
      on_experiment: called as ``on_experiment(name, results_so_far)`` when each
        experiment finishes; ``results_so_far`` has the shape of the return value
        (with ``runtime_s`` and ``findings`` of the experiments done), so a caller can
        write it out and an interrupted or failed run keeps what is done.

    Returns:
      ``{"settings": ..., "experiments": {name: {"conditions": [...], "groups": {...},
      ...}}, "runtime_s": ...}``; per-condition entries carry the summary statistics of
      :func:`vinejax.metrics.summarize` (degrees or metres).
    """
    import jax

    from vinejax.metrics import summarize

    s = (settings or Settings()).validate()
    names = list(EXPERIMENTS) if names is None else list(names)
    for nm in names:
        if nm not in EXPERIMENTS:
            raise ValueError(f"unknown experiment {nm!r}: choose from {list(EXPERIMENTS)}")
    ctx = _Context(s)
    plan = [(nm, build_conditions(nm, s)) for nm in names]
    total = sum(len(c) for _, c in plan)
    bar = None
    if progress is True:
        from tqdm import tqdm

        bar = tqdm(total=total, unit="cond", desc="reproduce")
    t0 = time.perf_counter()
    done = 0
    results: dict[str, Any] = {
        "settings": s.to_dict(),
        "experiments": {},
        "paper": PAPER,
    }
    for e_idx, (nm, conds) in enumerate(plan):
        t_exp = time.perf_counter()
        scene, _ = _scene_for(nm, conds, ctx)
        cond_out = []
        pooled: dict[tuple[str, str], list[np.ndarray]] = {}
        for c_idx, cond in enumerate(conds):
            key = jax.random.fold_in(jax.random.fold_in(ctx.key, 1000 + e_idx), c_idx)
            entry: dict[str, Any] = {
                "group": cond.group,
                "x": cond.x,
                "variant": cond.variant,
                "snr_db": cond.snr_db,
                "source": list(cond.source),
                "n_frames": cond.n_frames,
            }
            c_scene = scene
            if s.room is not None and (
                c_scene is None
                or not np.all(
                    c_scene.contains(
                        np.vstack([np.asarray(cond.source)[None], ctx.array(cond.array_key)[1]])
                    )
                )
            ):
                from vinejax.room import fit_scene

                c_scene = fit_scene(
                    np.vstack([np.asarray(cond.source)[None], ctx.array(cond.array_key)[1]]),
                    s.room,
                    s.rt60,
                )
                if c_scene is None:
                    entry["skipped"] = "source and array do not fit in the room"
                    cond_out.append(entry)
                    done += 1
                    _tick(bar, progress, done, total, nm)
                    continue
            spec, info = _scene_spectra(cond, ctx, key, c_scene)
            entry.update(info)
            est, valid = _localize(cond, ctx, spec, key)
            err, az = _errors(cond, est)
            summ = summarize(err, valid=valid)
            entry.update(summ)
            if az is not None:
                axis = _principal_axis(ctx.array(cond.array_key)[1])
                entry["mirror_fraction"] = _mirror_fraction(
                    az[valid], math.atan2(cond.source[1], cond.source[0]), axis
                )
            if nm == "demo" and cond.variant == "main":
                entry["estimates"] = np.round(est[valid], 4).tolist()
            cond_out.append(entry)
            pooled.setdefault((cond.group, cond.variant), []).append(
                (cond.x, err[valid & np.isfinite(err)])
            )
            done += 1
            _tick(bar, progress, done, total, nm)
        results["experiments"][nm] = {
            "title": EXPERIMENTS[nm][0],
            "figure": EXPERIMENTS[nm][1],
            "unit": "deg" if nm.endswith("-ff") else "m",
            "conditions": cond_out,
            "groups": _aggregate(nm, pooled),
            "room_pose_deg": None if scene is None else math.degrees(scene.rotation),
            "runtime_s": time.perf_counter() - t_exp,
        }
        if on_experiment is not None:
            results["runtime_s"] = time.perf_counter() - t0
            results["findings"] = check_findings(results)
            on_experiment(nm, results)
    if bar is not None:
        bar.close()
    results["runtime_s"] = time.perf_counter() - t0
    results["findings"] = check_findings(results)
    return results


def _tick(bar, progress, done, total, label):
    if bar is not None:
        bar.update(1)
        bar.set_postfix_str(label)
    elif callable(progress):
        progress(done, total, label)


def _stats(x: np.ndarray) -> dict[str, float]:
    if x.size == 0:
        return {"n": 0, "mean": float("nan"), "std": float("nan"), "rmse": float("nan")}
    return {
        "n": int(x.size),
        "mean": float(np.mean(x)),
        "std": float(np.std(x)),
        "rmse": float(np.sqrt(np.mean(x * x))),
    }


def _aggregate(name: str, pooled) -> dict[str, Any]:
    """Pooled statistics per group (all frames of the group's conditions)."""
    out: dict[str, Any] = {}
    for (group, variant), items in pooled.items():
        label = group if variant == "main" else f"{group}/sweep"
        if variant != "main" and label in out:
            prev = out[label]["_all"]
            allv = np.concatenate([prev] + [e for _, e in items])
        else:
            allv = np.concatenate([e for _, e in items]) if items else np.zeros(0)
        g = {"all": _stats(allv), "_all": allv}
        if name.startswith("placement"):
            above = [e for x, e in items if x > 0]
            g["above0"] = _stats(np.concatenate(above) if above else np.zeros(0))
        out[label] = g
    for g in out.values():
        g.pop("_all", None)
    return out


# ----------------------------------------------------------------------------- findings


def _cond_means(exp: dict, group: str, variant: str = "main") -> dict[float, float]:
    return {
        c["x"]: _num(c["mean"])
        for c in exp["conditions"]
        if c["group"] == group and c.get("variant") == variant and "mean" in c
    }


def _num(v: Any) -> float:
    """float, with None (a NaN read back from JSON) as NaN."""
    return float("nan") if v is None else float(v)


def check_findings(results: dict[str, Any]) -> list[dict[str, Any]]:
    """The paper's qualitative findings, checked against simulated numbers.

    Returns:
      A list of ``{"experiment", "finding", "holds" (bool), "evidence" (str),
      "if_not" (likely reason when it does not hold)}``.
    """
    ex = results["experiments"]
    out: list[dict[str, Any]] = []

    def add(exp, finding, holds, evidence, if_not):
        out.append(
            {
                "experiment": exp,
                "finding": finding,
                "holds": bool(holds),
                "evidence": evidence,
                "if_not": if_not,
            }
        )

    def g(exp, group, stat="all"):
        return _num(ex[exp]["groups"].get(group, {}).get(stat, {}).get("mean"))

    if "placement-ff" in ex:
        w, b, t = (g("placement-ff", p) for p in PLACEMENTS)
        wa, ba = g("placement-ff", "wall", "above0"), g("placement-ff", "body", "above0")
        add(
            "placement-ff",
            "tail is the worst placement in the far field",
            t > max(w, b),
            f"all-SNR mean: tail {t:.2f} deg, wall {w:.2f}, body {b:.2f}",
            "the two-path tail model does not distort the TDOAs enough",
        )
        add(
            "placement-ff",
            "pressurized body beats wall above 0 dB (paper 0.51 vs 1.49 deg)",
            ba < wa,
            f"SNR > 0 dB mean: body {ba:.2f} deg, wall {wa:.2f} deg",
            "a limp LDPE tube is not a uniform barrier: its interior field is resonant "
            "(lossless membrane model), which distorts phases about as much as the tube's "
            "shadow does for wall capsules, so body and wall come out alike",
        )
        for p in ("wall", "body"):
            cm = _cond_means(ex["placement-ff"], p)
            if cm:
                lo, hi = cm[min(cm)], np.mean([v for x, v in cm.items() if x > 0] or [np.nan])
                add(
                    "placement-ff",
                    f"{p}: error grows as the SNR drops below 0 dB",
                    lo > 2 * hi,
                    f"{p}: {lo:.2f} deg at {min(cm):g} dB vs {hi:.2f} deg mean above 0 dB",
                    "the directional noise sources / diffuse field are not strong enough at "
                    "low SNR to capture the SRP peak",
                )
    if "placement-nf" in ex:
        w, b, t = (g("placement-nf", p) for p in PLACEMENTS)
        add(
            "placement-nf",
            "wall is the best placement in the near field",
            w < min(b, t),
            f"all-SNR mean: wall {w:.3f} m, body {b:.3f} m, tail {t:.3f} m",
            "in the models body and wall capsules see similar phase distortion (the body's "
            "interior field is resonant, the wall's shadowed side diffracted), so they "
            "perform alike; the paper's large near-field body penalty is not reproduced",
        )
        add(
            "placement-nf",
            "body is much worse than wall in the near field (paper: 1.012 vs 0.17 m)",
            b > 2 * w,
            f"body / wall = {b / w:.2f}" if w > 0 else "n/a",
            "the paper's near-field body degradation is not explained by wall transmission "
            "physics (a uniform, nearly phase-neutral attenuation cannot remove curvature "
            "information); it likely came from the build (e.g. sealed-in boards or the "
            "motion-capture markers read through the LDPE) rather than acoustics",
        )
        add(
            "placement-nf",
            "tail fails in the near field (paper: errors saturate at 2.3 m)",
            t > 0.5,
            f"tail mean {t:.3f} m",
            "the tip-gap path in the model is weaker or more consistent than on the robot",
        )
    if "config-ff" in ex:
        vals = {sh: g("config-ff", sh) for sh in FF_SHAPES}
        best = min(vals, key=vals.get)
        add(
            "config-ff",
            "circle is the best configuration in the far field",
            best == "circle",
            ", ".join(f"{k} {v:.2f} deg" for k, v in vals.items()),
            "with free-field physics the aperture of the other shapes is nearly as good",
        )
        add(
            "config-ff",
            "circle beats linear by a wide margin (paper 1.1 vs 45.9 deg)",
            vals["linear"] > 5 * vals["circle"],
            f"linear / circle = {vals['linear'] / max(vals['circle'], 1e-9):.1f}",
            "-",
        )
        mf = [
            c["mirror_fraction"]
            for c in ex["config-ff"]["conditions"]
            if c["group"] == "linear" and c.get("mirror_fraction") is not None
        ]
        frac = float(np.mean(mf)) if mf else float("nan")
        add(
            "config-ff",
            "linear array: front-back (mirror) ambiguity about its axis",
            0.25 <= frac <= 0.75,
            f"share of off-axis frames closer to the mirror image: {frac:.2f}",
            "the wall mounting breaks the mirror symmetry of the linear array (all mics "
            "on one side of the tube) more than on the robot",
        )
    if "config-nf" in ex:
        vals = {sh: g("config-nf", sh) for sh in NF_SHAPES}
        add(
            "config-nf",
            "circle is the best configuration in the near field",
            min(vals, key=vals.get) == "circle",
            ", ".join(f"{k} {v:.3f} m" for k, v in vals.items()),
            "the wall-mounted circle's capsules sit 6.5 cm outside the 0.33 m loop (radius "
            "0.395 m), so the 0.5 m source passes within about 0.1 m of a capsule, where the "
            "1.5 cm position error, the tube's shadowing of the capsules facing away and the "
            "grid's anti-aliasing band (3.4 kHz on 5 cm) weigh most; the sinusoid spreads its "
            "capsules over 0.96 m and is hurt less",
        )
        d, si = vals["double-linear"], vals["sinusoid"]
        add(
            "config-nf",
            "double linear and sinusoid perform comparably (paper: within 5 %)",
            max(d, si) < 2 * min(d, si),
            f"double {d:.3f} m, sinusoid {si:.3f} m",
            "the double-linear preset puts its capsules on the outer sides of two fibers "
            "0.27 m apart (wall mounts), a short 0.6 m x 0.27 m aperture with collinear "
            "rows; the robot's exact interleaving is not given in the paper",
        )
    if "distance" in ex:
        cm = _cond_means(ex["distance"], "circle")
        rm = {
            c["x"]: _num(c["rmse"])
            for c in ex["distance"]["conditions"]
            if "rmse" in c and c.get("variant") == "main"
        }
        near = [cm[x] for x in sorted(cm) if x <= 1.4 + 1e-9]
        add(
            "distance",
            "near-field error grows with distance within 0.5-1.4 m",
            len(near) >= 2 and all(a < b for a, b in zip(near, near[1:], strict=False)),
            ", ".join(f"{x:g} m: {cm[x]:.3f}" for x in sorted(cm) if x <= 1.4 + 1e-9),
            "-",
        )
        far = [rm[x] for x in rm if x >= 2.8 - 1e-9]
        add(
            "distance",
            "RMSE above 0.92 m for every distance >= 2.8 m",
            bool(far) and min(far) > 0.92,
            ", ".join(f"{x:g} m: {rm[x]:.2f}" for x in sorted(rm) if x >= 2.8 - 1e-9),
            "the simulated range estimate stays better than the robot's at long range",
        )
        rng_ok = [x for x in sorted(cm) if cm[x] < 0.4]
        add(
            "distance",
            "near-field operating range about 0.5-1 m (mean error < 0.4 m)",
            bool(rng_ok) and min(rng_ok) <= 0.5 + 1e-9 and 0.9 <= max(rng_ok) <= 1.8 + 1e-9,
            "mean < 0.4 m at " + ", ".join(f"{x:g}" for x in rng_ok) + " m",
            "without the robot's impairments range estimation stays usable further out",
        )
    if "demo" in ex:
        st = {n: _cond_means(ex["demo"], str(n)).get(float(n), float("nan")) for n in (2, 3, 4, 5)}
        add(
            "demo",
            "two microphones fail in the near field (much larger error than three)",
            st[2] > 3 * st[3],
            f"2 mics {st[2]:.3f} m vs 3 mics {st[3]:.3f} m",
            "-",
        )
        add(
            "demo",
            "three or more microphones localize the 0.5 m source well (< 0.4 m)",
            max(st[3], st[4], st[5]) < 0.4,
            f"3/4/5 mics: {st[3]:.3f} / {st[4]:.3f} / {st[5]:.3f} m",
            "-",
        )
        add(
            "demo",
            "a fourth microphone does not help (paper: 0.216 -> 0.299 m)",
            st[4] >= 0.8 * st[3],
            f"3 -> 4 mics: {st[3]:.3f} -> {st[4]:.3f} m",
            "for this source direction the fourth microphone adds aperture without a "
            "competing ambiguity in the model",
        )
        add(
            "demo",
            "the fifth microphone (straight end) does not help either (paper: 0.299 -> 0.281 m)",
            st[5] >= 0.8 * st[4],
            f"4 -> 5 mics: {st[4]:.3f} -> {st[5]:.3f} m",
            "in simulation the fifth microphone closes the aperture and keeps helping; the "
            "paper's plateau is not explained by geometry alone (its later stages had fewer "
            "frames, and hardware effects such as the microphones' real positions during "
            "eversion are not modelled)",
        )
    return out


# ----------------------------------------------------------------------------- report


def _fmt(v: Any, unit: str) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:.2f}" if unit == "deg" else f"{v:.3f}"


def _ms(d: dict | None, unit: str) -> str:
    if not d or not d.get("n"):
        return "-"
    return f"{_fmt(d['mean'], unit)} ({_fmt(d['std'], unit)})"


def _table_rows(name: str, exp: dict, room: dict | None) -> list[str]:
    unit = exp["unit"]
    paper = PAPER[name]
    head = "| group | statistic | paper | vinejax anechoic mean (std) |"
    sep = "|---|---|---|---|"
    if room is not None:
        head += " vinejax room mean (std) |"
        sep += "---|"
    rows = [head, sep]

    def line(group, label, pval, stat_a, stat_r):
        r = f"| {group} | {label} | {pval} | {_ms(stat_a, unit)} |"
        if room is not None:
            r += f" {_ms(stat_r, unit)} |"
        rows.append(r)

    def pstr(p: dict, mean_key: str, std_key: str | None) -> str:
        if mean_key not in p:
            return "only in figure"
        s = _fmt(p[mean_key], unit)
        if std_key and std_key in p:
            s += f" ({_fmt(p[std_key], unit)})"
        return s

    groups = exp["groups"]
    rgroups = room["groups"] if room else {}
    if name.startswith("placement"):
        for grp in PLACEMENTS:
            p = paper.get(grp, {})
            line(
                grp,
                "all SNRs",
                pstr(p, "mean_all", "std_all"),
                groups.get(grp, {}).get("all"),
                rgroups.get(grp, {}).get("all"),
            )
            line(
                grp,
                "SNR > 0 dB",
                pstr(p, "mean_above0", None),
                groups.get(grp, {}).get("above0"),
                rgroups.get(grp, {}).get("above0"),
            )
    elif name.startswith("config"):
        for grp in FF_SHAPES if name == "config-ff" else NF_SHAPES:
            p = paper.get(grp, {})
            line(
                grp,
                "all azimuths",
                pstr(p, "mean_all", "std_all"),
                groups.get(grp, {}).get("all"),
                rgroups.get(grp, {}).get("all"),
            )
    elif name == "distance":
        rows[0] = rows[0].replace("| statistic | paper |", "| statistic | paper |")
        rconds = {c["x"]: c for c in (room or {}).get("conditions", []) if "mean" in c}
        for c in exp["conditions"]:
            key = f"{c['x']:g}"
            p = paper.get(key, {})
            pm = _fmt(p["mean"], unit) if "mean" in p else "only in figure"
            pr = (
                _fmt(p["rmse"], unit)
                if "rmse" in p
                else (f"> {p['rmse_min']:.2f}" if "rmse_min" in p else "only in figure")
            )
            rc = rconds.get(c["x"])
            line(f"{key} m", "mean (std)", pm, c, rc)
            r = f"| {key} m | RMSE | {pr} | {_fmt(c.get('rmse'), unit)} |"
            if room is not None:
                r += f" {_fmt(rc.get('rmse') if rc else None, unit)} |"
            rows.append(r)
    else:  # demo
        rconds = {
            c["group"]: c for c in (room or {}).get("conditions", []) if c["variant"] == "main"
        }
        for c in exp["conditions"]:
            if c["variant"] != "main":
                continue
            p = paper.get(c["group"], {})
            lab = f"{c['group']} mics"
            line(
                lab,
                f"n = {c['n_frames']} (paper {p.get('n', '-')})",
                _fmt(p.get("mean"), unit) + " (std only in figure)",
                c,
                rconds.get(c["group"]),
            )
        for n_mics in ("2", "3", "4", "5"):
            if f"{n_mics}/sweep" not in groups:
                continue
            line(
                f"{n_mics} mics",
                "all sweep directions (beyond paper)",
                "-",
                groups.get(f"{n_mics}/sweep", {}).get("all"),
                rgroups.get(f"{n_mics}/sweep", {}).get("all"),
            )
    return rows


def _describe_settings(s: dict) -> str:
    room = "anechoic" if s["room"] is None else f"room {s['room']} m, RT60 {s['rt60']} s"
    return (
        f"fs = {s['fs']:g} Hz, {s['frame_len']}-sample frames, {s['n_frames']} frames per "
        f"condition, SNR sweep {list(s['snrs'])} dB, configuration SNR {s['config_snr']} dB, "
        f"ambient = {s['noise']} (dim {s['diffuse_dim']}) + {len(s['noise_sources'])} "
        f"directional sources ({100 * s['noise_source_fraction']:.0f} % of the ambient "
        f"power), self-noise "
        + (
            "off"
            if s["sensor_below_ambient_db"] is None
            else f"{s['sensor_below_ambient_db']:g} dB below the ambient"
        )
        + f", assumed-position error {100 * s['mic_sigma']:.1f} cm per coordinate, far-field "
        f"source = {s['far_source']}, placement physics "
        + ("on" if s["placement_physics"] else "off")
        + f", SRP band {s.get('band') or 'full'}, near-field grid {s['nf_extent']:g} m / "
        f"{100 * s['nf_resolution']:g} cm, distance grid {s['distance_extent']:g} m / "
        f"{100 * s['distance_resolution']:g} cm, far-field grid {s['ff_step_deg']:g} deg"
        + f", {room}, seed {s['seed']}."
    )


def write_report(
    results: dict[str, Any],
    out_dir: str,
    *,
    room_results: dict[str, Any] | None = None,
    figures: bool = True,
    notes: str | None = None,
    status: str | None = None,
) -> str:
    """Write ``REPORT.md``, ``results.json`` and (optionally) the figures into ``out_dir``.

    Args:
      results: from :func:`run_experiments` (anechoic or any single run).
      out_dir: output directory (created).
      room_results: optional second run (reverberant) shown in an extra column.
      figures: write ``fig5_placement_ff.png`` ... ``fig10_demo.png``.
      notes: optional markdown appended at the end (e.g. a discussion).
      status: optional line shown under the title (e.g. that the run is partial); it is
        also stored as ``status`` in ``results.json``.

    Returns:
      Path of the report.
    """
    import os

    os.makedirs(out_dir, exist_ok=True)
    payload: dict[str, Any] = {"anechoic": results}
    if room_results is not None:
        payload["room"] = room_results
    if status:
        payload["status"] = status
    with open(os.path.join(out_dir, "results.json"), "w") as fh:
        json.dump(_jsonable(payload), fh, indent=1)
    figs = {}
    if figures:
        figs = _write_figures(results, room_results, out_dir)
    lines = [
        "# vinejax reproduction of the paper's experiments (simulation)",
        "",
        "Generated by `vinejax reproduce` (`vinejax/reproduce.py`). Paper values are the "
        "numbers stated in the text of sections IV and V; per-curve values appear only in "
        "the paper's figures and are marked 'only in figure'. Errors: mean absolute "
        "azimuth error (degrees) in the far field, mean Euclidean position error (m) in the "
        "near field, with the standard deviation over all frames of the group in brackets.",
        "",
    ]
    if status:
        lines += [f"**{status}**", ""]
    lines += [
        "**Settings (anechoic run).** " + _describe_settings(results["settings"]),
        "",
    ]
    if room_results is not None:
        lines += ["**Settings (room run).** " + _describe_settings(room_results["settings"]), ""]
    lines += [
        f"Runtime: anechoic {results['runtime_s']:.0f} s"
        + (f", room {room_results['runtime_s']:.0f} s" if room_results else "")
        + ".",
        "",
    ]
    findings = results.get("findings", [])
    rfind = {f["finding"]: f for f in (room_results or {}).get("findings", [])}
    for name, exp in results["experiments"].items():
        title, fig, sec = EXPERIMENTS[name]
        lines += [f"## {title} (paper {fig}, section {sec})", ""]
        room = (room_results or {}).get("experiments", {}).get(name)
        lines += _table_rows(name, exp, room)
        lines.append("")
        if name in figs:
            lines += [f"![{fig}]({os.path.basename(figs[name])})", ""]
        for f in findings:
            if f["experiment"] != name:
                continue
            mark = "matches" if f["holds"] else "does NOT match"
            line = f"- **{f['finding']}**: {mark} ({f['evidence']})"
            if room_results is not None and f["finding"] in rfind:
                rf_ = rfind[f["finding"]]
                line += f"; room: {'matches' if rf_['holds'] else 'does not'} ({rf_['evidence']})"
            if not f["holds"] and f["if_not"] != "-":
                line += f". Likely reason: {f['if_not']}."
            lines.append(line)
        lines.append("")
    if notes:
        lines += [notes.rstrip(), ""]
    path = os.path.join(out_dir, "REPORT.md")
    with open(path, "w") as fh:
        fh.write("\n".join(lines))
    return path


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.floating | float):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


# ----------------------------------------------------------------------------- figures

_COLORS = {
    "wall": "tab:blue",
    "body": "tab:green",
    "tail": "tab:red",
    "linear": "tab:red",
    "double-linear": "tab:orange",
    "circle": "tab:blue",
    "sinusoid": "tab:green",
}
FIG_FILES = {
    "placement-ff": "fig5_placement_ff.png",
    "placement-nf": "fig6_placement_nf.png",
    "config-ff": "fig7_config_ff.png",
    "config-nf": "fig8_config_nf.png",
    "distance": "fig9_distance.png",
    "demo": "fig10_demo.png",
}


def _curves(exp: dict, variant: str = "main") -> dict[str, tuple[np.ndarray, ...]]:
    out: dict[str, list] = {}
    for c in exp["conditions"]:
        if c.get("variant") != variant or "mean" not in c:
            continue
        out.setdefault(c["group"], []).append((c["x"], c["mean"], c["std"], c["rmse"]))
    return {k: tuple(np.asarray(v, float).T) for k, v in out.items()}


def _sweep_figure(name, exp, room, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    unit = exp["unit"]
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    paper = PAPER[name]
    for grp, (x, m, sd, _) in _curves(exp).items():
        col = _COLORS.get(grp)
        floor = 0.01 if unit == "deg" else 0.002
        ax.plot(x, np.maximum(m, floor), marker="o", ms=4, color=col, label=f"{grp} (band: +-std)")
        ax.fill_between(x, np.maximum(m - sd, floor), m + sd, color=col, alpha=0.15)
        if room is not None and grp in _curves(room):
            xr, mr, _, _ = _curves(room)[grp]
            ax.plot(
                xr, np.maximum(mr, floor), ls="--", marker="x", color=col, label=f"{grp} (room)"
            )
        p = paper.get(grp, {})
        if "mean_all" in p:
            ax.hlines(p["mean_all"], x.min(), x.max(), colors=col, linestyles=":", lw=2)
        if "mean_above0" in p and np.any(x > 0):
            ax.hlines(p["mean_above0"], x[x > 0].min(), x.max(), colors=col, linestyles=":", lw=2)
    ax.plot([], [], "k:", lw=2, label="paper (text aggregate)")
    if name.startswith("placement"):
        ax.set_xlabel("SNR (dB)")
    else:
        ax.set_xlabel("source azimuth (deg)")
        ax.set_xticks(np.arange(-180, 181, 60))
    ax.set_ylabel("mean abs. azimuth error (deg)" if unit == "deg" else "mean position error (m)")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.set_title(f"{EXPERIMENTS[name][0]} (cf. paper {EXPERIMENTS[name][1]})", fontsize=10)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _distance_figure(exp, room, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for _grp, (x, m, sd, rm) in _curves(exp).items():
        ax.errorbar(x, m, yerr=sd, marker="o", capsize=3, color="tab:blue", label="mean (std)")
        ax.plot(x, rm, "s--", color="tab:blue", alpha=0.6, label="RMSE")
    if room is not None:
        for _grp, (x, m, _sd, rm) in _curves(room).items():
            ax.plot(x, m, "x--", color="tab:purple", label="mean (room)")
            ax.plot(x, rm, "+:", color="tab:purple", label="RMSE (room)")
    px = [float(k) for k, v in PAPER["distance"].items() if "mean" in v]
    ax.plot(px, [PAPER["distance"][f"{v:g}"]["mean"] for v in px], "k*", ms=10, label="paper mean")
    ax.plot(px, [PAPER["distance"][f"{v:g}"]["rmse"] for v in px], "kP", ms=8, label="paper RMSE")
    ax.axhline(0.92, color="k", ls=":", lw=1)
    ax.text(2.9, 0.95, "paper: RMSE > 0.92 m beyond 2.8 m", fontsize=7)
    ax.set_xlabel("source distance from array centre (m)")
    ax.set_ylabel("position error (m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title("Sound source distance, circle, 60 deg (cf. paper Fig. 9)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _demo_figure(exp, room, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    full = _final_array("semicircle", "wall")
    mics = np.asarray(full.positions(), float)
    main = [c for c in exp["conditions"] if c["variant"] == "main" and "mean" in c]
    cols = ["tab:red", "tab:orange", "tab:green", "tab:blue"]
    fig, axes = plt.subplots(1, 3, figsize=(12, 4))
    ax = axes[0]
    from vinejax import geometry

    for path_ in full.paths:
        _, pts = geometry.centerline(path_, 100)
        ax.plot(*np.asarray(pts).T, color="0.6", lw=6, alpha=0.5)
    for i, (x, y) in enumerate(mics):
        ax.plot(x, y, "o", color=cols[max(0, i - 1)] if i else cols[0], ms=8)
        ax.annotate(f"m{i + 1}", (x, y), textcoords="offset points", xytext=(4, 4), fontsize=8)
    src = main[0]["source"] if main else _demo_source(180.0)
    ax.plot(*src, "k*", ms=12, label="source")
    ax.set_aspect("equal")
    ax.set_title("(a) array and source (deployment order)", fontsize=9)
    ax.legend(fontsize=7)
    ax = axes[1]
    for i, c in enumerate(main):
        est = np.asarray(c.get("estimates", []), float).reshape(-1, 2)
        ax.scatter(est[:, 0], est[:, 1], s=6, alpha=0.4, color=cols[i], label=f"{c['group']} mics")
    ax.plot(*src, "k*", ms=12)
    ax.plot(*mics.T, "ko", mfc="none")
    ax.set_aspect("equal")
    c0 = _demo_centre()
    h = 0.5 * 3.0
    ax.set_xlim(c0[0] - h, c0[0] + h)
    ax.set_ylim(c0[1] - h, c0[1] + h)
    ax.set_title("(b) per-frame estimates", fontsize=9)
    ax.legend(fontsize=7, markerscale=2)
    ax = axes[2]
    xs = np.arange(len(main))
    ax.bar(
        xs,
        [c["mean"] for c in main],
        yerr=[c["std"] for c in main],
        color=cols[: len(main)],
        capsize=4,
        alpha=0.8,
        label="vinejax",
    )
    pm = [PAPER["demo"].get(c["group"], {}).get("mean", np.nan) for c in main]
    ax.plot(xs, pm, "k*", ms=12, label="paper mean")
    if room is not None:
        rmain = [c for c in room["conditions"] if c["variant"] == "main" and "mean" in c]
        ax.plot(
            xs[: len(rmain)],
            [c["mean"] for c in rmain],
            "x",
            color="tab:purple",
            ms=10,
            label="room",
        )
    for i, c in enumerate(main):
        ax.text(i, 0.02, f"n={c['n']}", ha="center", fontsize=7)
    ax.set_xticks(xs)
    ax.set_xticklabels([f"{c['group']} mics" for c in main])
    ax.set_ylabel("mean position error (m)")
    ax.set_title("(c) error per deployment stage", fontsize=9)
    ax.legend(fontsize=7)
    fig.suptitle("Eversion demonstration (cf. paper Fig. 10)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _write_figures(results, room_results, out_dir) -> dict[str, str]:
    """PNG figures laid out like the paper's Figs. 5-10; returns name -> path."""
    import os

    out = {}
    for name, exp in results["experiments"].items():
        room = (room_results or {}).get("experiments", {}).get(name)
        path = os.path.join(out_dir, FIG_FILES[name])
        if name == "distance":
            _distance_figure(exp, room, path)
        elif name == "demo":
            _demo_figure(exp, room, path)
        else:
            _sweep_figure(name, exp, room, path)
        out[name] = path
    return out
