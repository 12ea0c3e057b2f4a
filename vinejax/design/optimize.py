"""Gradient-based search over vine paths (optax), several restarts vmapped in one jit.

Design space (:class:`PathSpec`): one planar vine body with its base at the
origin, initial heading ``heading`` and a piecewise-constant curvature profile
of ``S`` equal segments (default 5 cm). Microphones ride at fixed arc positions
``lead + spacing * m`` (the paper's 0.30 m), offset from the centreline by their
mounting placement. Constraints of the geometry module:

* curvature limit: ``kappa = kappa_max * tanh(v)`` (hard, by reparameterisation);
* fixed arc spacing: by construction (arc positions are not parameters);
* no self-intersection: :func:`vinejax.geometry.clearance_penalty` (penalty,
  normalised to be O(1) for a body-diameter overlap), checked at the result;
* workspace box (optional): :func:`vinejax.geometry.workspace_penalty`, checked
  at the result.

The loss is the expected-error objective (:mod:`vinejax.design.objective`) of
the centred microphone positions plus the penalties. ``R`` restarts (paper
presets and random starts) are optimised together: one jitted step does
``vmap(value_and_grad)`` and a vmapped optax update (gradient clipping per
restart). The inverse temperature is annealed geometrically during the first
``anneal_frac`` of the steps; after that, a restart's best iterate is kept and
the run stops early when no restart improved for ``patience`` steps.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from vinejax import geometry as _geo

from .objective import Objective

__all__ = [
    "PathSpec",
    "DesignParams",
    "OptimizerConfig",
    "OptResult",
    "params_to_path",
    "params_to_mics",
    "params_to_array",
    "penalties",
    "init_from_preset",
    "random_inits",
    "perturbed_inits",
    "stack_params",
    "optimize",
]


@dataclasses.dataclass(frozen=True)
class PathSpec:
    """The design space: one planar vine body.

    Attributes:
      n_mics: microphones M. spacing: arc spacing (m, paper 0.30).
      lead: body arc before the first microphone (m). tail: body arc after the last (m).
      seg_length: target length of a constant-curvature segment (m).
      kappa_max: curvature limit (1/m); minimum bend radius ``1 / kappa_max``.
      placement: mounting placement (:data:`vinejax.geometry.PLACEMENTS`). side: +1 / -1
        (left / right of the body).
      clearance: minimum distance between non-adjacent parts of the centreline (m);
        default the body diameter; 0 disables the self-intersection constraint.
      bounds: optional workspace box ``((xlo, ylo), (xhi, yhi))`` (m, base at origin).
      clearance_weight, workspace_weight, smooth_weight: penalty weights.
    """

    n_mics: int = 5
    spacing: float = _geo.DEFAULT_SPACING
    lead: float = 0.15
    tail: float = 0.05
    seg_length: float = 0.05
    kappa_max: float = 10.0
    placement: str = "wall"
    side: float = -1.0
    clearance: float = _geo.BODY_DIAMETER
    bounds: tuple[tuple[float, float], tuple[float, float]] | None = None
    clearance_weight: float = 10.0
    workspace_weight: float = 10.0
    smooth_weight: float = 0.0

    def __post_init__(self) -> None:
        if isinstance(self.n_mics, bool) or int(self.n_mics) != self.n_mics or self.n_mics < 2:
            raise ValueError(f"n_mics must be an integer >= 2; got {self.n_mics!r}")
        for name in ("spacing", "seg_length", "kappa_max"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0; got {v!r}")
        for name in (
            "lead",
            "tail",
            "clearance",
            "clearance_weight",
            "workspace_weight",
            "smooth_weight",
        ):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0; got {v!r}")
        if self.placement not in _geo.PLACEMENTS:
            raise ValueError(f"placement must be one of {_geo.PLACEMENTS}; got {self.placement!r}")
        if float(self.side) not in (1.0, -1.0):
            raise ValueError(f"side must be +1 or -1; got {self.side!r}")
        if self.bounds is not None:
            lo, hi = (np.asarray(b, np.float64) for b in self.bounds)
            if lo.shape != (2,) or hi.shape != (2,) or np.any(hi <= lo):
                raise ValueError(
                    f"bounds must be ((xlo, ylo), (xhi, yhi)) with hi > lo (m); got {self.bounds!r}"
                )
            margin = 0.5 * self.diameter
            if np.any(lo + margin > 0) or np.any(hi - margin < 0):
                raise ValueError(
                    f"infeasible workspace: the vine base (origin) with its body radius "
                    f"{margin:.3f} m is not inside bounds {self.bounds!r}; move the box"
                )
            object.__setattr__(self, "bounds", (tuple(lo.tolist()), tuple(hi.tolist())))
            reach = float(np.max(np.abs(np.concatenate([lo, hi]))))
            if self.length > 2 * math.pi * reach + 4 * reach and self.length > 0:
                pass  # long bodies can coil; feasibility is checked at the result

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PathSpec:
        """Build from a TOML/JSON table; unknown keys raise ValueError naming them."""
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - fields)
        if unknown:
            raise ValueError(f"unknown path keys {unknown}; allowed: {sorted(fields)}")
        kw = dict(d)
        if kw.get("bounds") is not None:
            kw["bounds"] = tuple(tuple(b) for b in kw["bounds"])
        return cls(**kw)

    @property
    def diameter(self) -> float:
        return _geo.BODY_DIAMETER

    @property
    def length(self) -> float:
        """Body length (m)."""
        return self.lead + (self.n_mics - 1) * self.spacing + self.tail

    @property
    def n_segments(self) -> int:
        return max(1, int(math.ceil(self.length / self.seg_length - 1e-9)))

    @property
    def mic_s(self) -> np.ndarray:
        """``(M,)`` microphone arc positions (m)."""
        return self.lead + self.spacing * np.arange(self.n_mics)

    @property
    def offset(self) -> float:
        return float(self.side) * _geo.mount_offset(self.placement)


class DesignParams(NamedTuple):
    """Optimised parameters: ``v (S,)`` (``kappa = kappa_max tanh v``) and ``heading ()`` (rad)."""

    v: jax.Array
    heading: jax.Array


def params_to_path(params: DesignParams, spec: PathSpec) -> _geo.Path2D:
    """The vine path (base at the origin) of a parameter set (traceable)."""
    n = spec.n_segments
    seg = jnp.full((n,), spec.length / n, jnp.float32)
    kappa = spec.kappa_max * jnp.tanh(params.v)
    return _geo.Path2D(jnp.zeros(2, jnp.float32), jnp.asarray(params.heading), seg, kappa)


def params_to_mics(params: DesignParams, spec: PathSpec, *, center: bool = True) -> jax.Array:
    """``(M, 2)`` microphone positions (m), centred on their centroid by default."""
    path = params_to_path(params, spec)
    mics = _geo.mic_positions(path, jnp.asarray(spec.mic_s, jnp.float32), spec.offset)
    return mics - jnp.mean(mics, axis=0) if center else mics


def params_to_array(
    params: DesignParams, spec: PathSpec, name: str = "optimized"
) -> _geo.VineArray:
    """A :class:`~vinejax.geometry.VineArray` (centred on the microphone centroid), eager."""
    path = params_to_path(DesignParams(jnp.asarray(params.v), jnp.asarray(params.heading)), spec)
    arr = _geo.vine_array(path, spec.mic_s, placement=spec.placement, side=spec.side, name=name)
    return arr.centered()


def penalties(params: DesignParams, spec: PathSpec) -> dict[str, jax.Array]:
    """Normalised constraint penalties (0 when satisfied): clearance, workspace, smooth."""
    path = params_to_path(params, spec)
    out = {}
    if spec.clearance > 0:
        raw = _geo.clearance_penalty(path, spec.clearance, n=96)
        out["clearance"] = raw / (spec.clearance**2 * spec.length**2) * 1e3
    else:
        out["clearance"] = jnp.zeros(())
    if spec.bounds is not None:
        raw = _geo.workspace_penalty(
            path, spec.bounds[0], spec.bounds[1], margin=0.5 * spec.diameter, n=96
        )
        out["workspace"] = raw / 0.01
    else:
        out["workspace"] = jnp.zeros(())
    dk = jnp.diff(path.kappa) / spec.kappa_max
    out["smooth"] = jnp.mean(dk * dk)
    return out


def _penalty_total(pen: dict[str, jax.Array], spec: PathSpec) -> jax.Array:
    return (
        spec.clearance_weight * pen["clearance"]
        + spec.workspace_weight * pen["workspace"]
        + spec.smooth_weight * pen["smooth"]
    )


def init_from_preset(name: str, spec: PathSpec) -> DesignParams:
    """Parameters reproducing a single-body paper preset (same count and spacing).

    The preset's curvature is averaged over each design segment (exact headings at
    segment ends) and aligned so microphone 1 sits at the same body arc.

    Raises:
      ValueError: unknown or multi-body preset, different microphone spacing, or a
        preset whose curvature exceeds ``kappa_max`` (infeasible start).
    """
    if name not in _geo.PRESETS:
        raise ValueError(f"init preset must be one of {sorted(_geo.PRESETS)}; got {name!r}")
    arr = _geo.preset(
        name, n_mics=spec.n_mics, spacing=spec.spacing, placement=spec.placement, centered=False
    )
    if len(arr.paths) != 1:
        raise ValueError(
            f"preset {name!r} has {len(arr.paths)} bodies; only single-body presets can seed "
            "the one-body design space (drop it from init)"
        )
    mic_s = np.asarray(arr.mic_s, np.float64)
    gaps = np.diff(mic_s)
    if gaps.size and not np.allclose(gaps, spec.spacing, atol=1e-6):
        raise ValueError(
            f"preset {name!r} places microphones {np.round(gaps, 4).tolist()} m apart, not at the "
            f"design spacing {spec.spacing} m (use 'circle-arc' instead of 'circle')"
        )
    path = arr.paths[0]
    total = float(_geo.path_length(path))
    n = spec.n_segments
    edges = np.linspace(0.0, spec.length, n + 1)
    s_p = np.clip(edges - spec.lead + mic_s[0], 0.0, total)
    th = np.asarray(_geo.heading_at(path, jnp.asarray(s_p, jnp.float32)), np.float64)
    seg = spec.length / n
    kappa = np.diff(th) / seg
    kmax = float(np.max(np.abs(kappa)))
    if kmax >= spec.kappa_max * 0.999:
        raise ValueError(
            f"infeasible constraints: preset {name!r} needs curvature {kmax:.3g} 1/m (bend radius "
            f"{1 / kmax:.3g} m) but kappa_max = {spec.kappa_max:.3g} 1/m: raise kappa_max or drop "
            f"{name!r} from init"
        )
    v = np.arctanh(kappa / spec.kappa_max)
    return DesignParams(jnp.asarray(v, jnp.float32), jnp.asarray(th[0], jnp.float32))


def random_inits(key: jax.Array, spec: PathSpec, n: int, scale: float = 0.5) -> list[DesignParams]:
    """``n`` random smooth curvature profiles (low-order Fourier series) and headings."""
    out = []
    s = (np.arange(spec.n_segments) + 0.5) / spec.n_segments
    for i in range(n):
        k = jax.random.fold_in(key, i)
        a = np.asarray(jax.random.normal(k, (4,)))
        b = np.asarray(jax.random.normal(jax.random.fold_in(k, 1), (4,)))
        prof = (
            sum(
                a[j] * np.cos(2 * np.pi * (j + 1) * s) + b[j] * np.sin(2 * np.pi * (j + 1) * s)
                for j in range(4)
            )
            / 2.0
        )
        v = np.clip(scale * prof, -2.5, 2.5)
        h = float(jax.random.uniform(jax.random.fold_in(k, 2), (), minval=-np.pi, maxval=np.pi))
        out.append(DesignParams(jnp.asarray(v, jnp.float32), jnp.asarray(h, jnp.float32)))
    return out


def _smooth_profile(key: jax.Array, n_seg: int) -> np.ndarray:
    """A random smooth ``(n_seg,)`` profile: low-order Fourier series, O(1) amplitude."""
    s = (np.arange(n_seg) + 0.5) / n_seg
    a = np.asarray(jax.random.normal(key, (4,)))
    b = np.asarray(jax.random.normal(jax.random.fold_in(key, 1), (4,)))
    return (
        sum(
            a[j] * np.cos(2 * np.pi * (j + 1) * s) + b[j] * np.sin(2 * np.pi * (j + 1) * s)
            for j in range(4)
        )
        / 2.0
    )


def perturbed_inits(
    key: jax.Array,
    base: DesignParams,
    spec: PathSpec,
    n: int,
    scale: float = 0.3,
    heading_deg: float = 10.0,
) -> list[DesignParams]:
    """``n`` copies of ``base`` with a smooth random curvature perturbation.

    ``v + scale * profile`` (``kappa = kappa_max tanh v`` stays within the limit) and
    the heading moved by ``N(0, heading_deg^2)`` degrees.
    """
    if int(n) != n or n < 0:
        raise ValueError(f"n must be an integer >= 0; got {n!r}")
    if not (math.isfinite(scale) and scale >= 0):
        raise ValueError(f"scale must be >= 0; got {scale!r}")
    v0 = np.asarray(base.v, np.float64)
    h0 = float(base.heading)
    out = []
    for i in range(int(n)):
        k = jax.random.fold_in(key, i)
        v = np.clip(v0 + scale * _smooth_profile(k, v0.size), -3.0, 3.0)
        dh = math.radians(heading_deg) * float(jax.random.normal(jax.random.fold_in(k, 7), ()))
        out.append(DesignParams(jnp.asarray(v, jnp.float32), jnp.asarray(h0 + dh, jnp.float32)))
    return out


def stack_params(params: Sequence[DesignParams]) -> DesignParams:
    """Stack R parameter sets into one batched pytree (leading axis R)."""
    if not params:
        raise ValueError("no initial parameter sets: give init presets or random starts")
    return DesignParams(jnp.stack([p.v for p in params]), jnp.stack([p.heading for p in params]))


@dataclasses.dataclass(frozen=True)
class OptimizerConfig:
    """Optimizer settings.

    Attributes:
      steps: maximum number of steps. lr: Adam peak learning rate (cosine decay to
        ``lr * lr_final_frac``). clip: global-norm gradient clipping per restart.
      beta_start, beta_end: inverse temperature of the objective's soft-argmax on the
        normalised map, annealed geometrically from start to end.
      anneal_frac: fraction of the steps over which beta goes from start to end.
      patience: stop when no restart improved (relative ``tol``) for this many steps
        after annealing. init: presets to start from. n_random: extra random starts.
      n_perturbed: extra starts per preset in ``init``: the preset with a smooth
        random curvature perturbation of size ``perturb_scale`` (in ``v``, see
        :func:`perturbed_inits`).
      resample_every: draw fresh training scenarios every this many steps (an
        epoch; common random numbers within an epoch and across restarts); 0 keeps
        one draw for the whole run. With resampling, losses of different epochs are
        not comparable, so ``best`` is the last iterate and patience is off.
      seed: random-start seed.
    """

    steps: int = 150
    lr: float = 0.05
    lr_final_frac: float = 0.1
    clip: float = 1.0
    beta_start: float = 8.0
    beta_end: float = 40.0
    anneal_frac: float = 0.6
    patience: int = 30
    tol: float = 1e-3
    init: tuple[str, ...] = ("linear", "circle-arc", "sinusoid", "semicircle")
    n_random: int = 2
    n_perturbed: int = 0
    perturb_scale: float = 0.3
    resample_every: int = 0
    seed: int = 0

    def __post_init__(self) -> None:
        if int(self.steps) != self.steps or self.steps < 1:
            raise ValueError(f"steps must be a positive integer; got {self.steps!r}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ValueError(f"lr must be > 0; got {self.lr!r}")
        if not (self.clip > 0):
            raise ValueError(f"clip must be > 0; got {self.clip!r}")
        for name in ("beta_start", "beta_end"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite inverse temperature > 0; got {v!r}")
        if not 0 <= self.anneal_frac <= 1:
            raise ValueError(f"anneal_frac must be in [0, 1]; got {self.anneal_frac!r}")
        object.__setattr__(self, "init", tuple(self.init))
        for name in ("n_random", "n_perturbed", "resample_every"):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or v < 0:
                raise ValueError(f"{name} must be an integer >= 0; got {v!r}")
        if not (math.isfinite(self.perturb_scale) and self.perturb_scale >= 0):
            raise ValueError(f"perturb_scale must be >= 0; got {self.perturb_scale!r}")
        if not self.init and self.n_random < 1:
            raise ValueError("no starts: give init presets or n_random >= 1")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> OptimizerConfig:
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - fields)
        if unknown:
            raise ValueError(f"unknown optimizer keys {unknown}; allowed: {sorted(fields)}")
        return cls(**d)


class OptResult(NamedTuple):
    """Outcome of :func:`optimize` (numpy leaves).

    Attributes:
      best: batched :class:`DesignParams` (R restarts), each restart's best iterate
        after annealing (or its last iterate).
      final: batched last iterates.
      best_loss: ``(R,)`` loss of ``best`` at the final temperature.
      labels: R start labels.
      history: dict of per-step lists (``loss``, ``near``, ``far``, ``penalty`` as
        ``(steps, R)``; ``beta``, ``lr``, ``time_s`` per step).
      steps_run: steps actually run. stopped_early: whether patience triggered.
    """

    best: DesignParams
    final: DesignParams
    best_loss: np.ndarray
    labels: list[str]
    history: dict[str, Any]
    steps_run: int
    stopped_early: bool


def optimize(
    objective: Objective,
    spec: PathSpec,
    inits: Sequence[DesignParams],
    labels: Sequence[str],
    config: OptimizerConfig,
    *,
    progress: bool = True,
    callback: Callable[[int, dict], None] | None = None,
    compiler_options: dict[str, Any] | None = None,
    scenario_fn: Callable[[int], Any] | None = None,
    mesh: Any = None,
) -> OptResult:
    """Run the vmapped multi-start optimisation (see the module docstring).

    Args:
      objective: from :func:`vinejax.design.objective.make_objective`.
      spec: the design space.
      inits: R starting parameter sets. labels: R names (for the history).
      config: optimizer settings.
      progress: show a tqdm progress bar.
      callback: called as ``callback(step, record)`` after every step.
      compiler_options: XLA options for compiling the step (``jax.jit``'s
        ``compiler_options``), e.g. on CPU ``{"xla_backend_optimization_level": 0,
        "xla_cpu_use_fusion_emitters": False}`` compiles 3-4x faster (slower code),
        which pays off for tiny problems (tests, smoke runs) where compilation
        dominates; None (default) = XLA's defaults.
      scenario_fn: ``epoch -> ScenarioSet`` with the shapes of the objective's draw;
        required when ``config.resample_every > 0`` (epoch 0 starts the run).
      mesh: a :class:`jax.sharding.Mesh` (:func:`vinejax.distributed.make_mesh`): the
        restarts are split over its devices (:func:`vinejax.distributed.shard_restarts`)
        and each device runs its own; the step has no cross-restart reduction, so the
        result equals the single-device run. None: one device.
    """
    params = stack_params(list(inits))
    if mesh is not None:
        from vinejax import distributed

        params = distributed.shard_restarts(params, mesh)
    n_r = params.v.shape[0]
    if len(labels) != n_r:
        raise ValueError(f"labels must name the {n_r} starts; got {len(labels)}")
    if params.v.shape[1] != spec.n_segments:
        raise ValueError(
            f"init parameters have {params.v.shape[1]} segments, the spec {spec.n_segments}"
        )
    steps = int(config.steps)
    resample = int(config.resample_every)
    if resample and scenario_fn is None:
        raise ValueError(
            "config.resample_every > 0 needs scenario_fn (epoch -> ScenarioSet) to draw "
            "the training scenarios of each epoch"
        )
    scen = objective.scenarios
    ref_fn = None
    if getattr(objective, "far_ref_fn", None) is not None:
        ref_fn = jax.jit(objective.far_ref_fn, compiler_options=compiler_options)
    sched = optax.cosine_decay_schedule(config.lr, steps, alpha=config.lr_final_frac)
    tx = optax.chain(optax.clip_by_global_norm(config.clip), optax.adam(sched))
    state = jax.vmap(tx.init)(params)
    b0, b1 = float(config.beta_start), float(config.beta_end)
    n_anneal = max(1, int(round(config.anneal_frac * steps)))

    def beta_at(i: int) -> float:
        t = min(1.0, i / n_anneal)
        return b0 * (b1 / b0) ** t

    def total(p, beta, sc, ref):
        mics = params_to_mics(p, spec)
        loss, aux = objective.fn(mics, beta, sc, ref)
        pen = penalties(p, spec)
        return loss + _penalty_total(pen, spec), (loss, aux, pen)

    @functools.partial(jax.jit, compiler_options=compiler_options)
    def step(p, st, beta, sc, ref):
        (val, (loss, aux, pen)), g = jax.vmap(
            jax.value_and_grad(total, has_aux=True), in_axes=(0, None, None, None)
        )(p, beta, sc, ref)
        gnorm = jax.vmap(optax.tree.norm)(g)
        upd, st = jax.vmap(tx.update)(g, st, p)
        p = optax.apply_updates(p, upd)
        return p, st, val, loss, aux, pen, gnorm

    hist: dict[str, list] = {
        k: []
        for k in (
            "loss",
            "objective",
            "near",
            "far",
            "penalty",
            "clearance",
            "workspace",
            "grad_norm",
            "beta",
            "lr",
            "time_s",
        )
    }
    best = jax.tree_util.tree_map(np.asarray, params)
    best_loss = np.full(n_r, np.inf)
    last_improve = 0
    stopped = False
    t0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=steps, desc="design", unit="step")
    i = 0
    for i in range(steps):
        beta = beta_at(i)
        if resample and i % resample == 0:
            scen = scenario_fn(i // resample)
        prev = jax.tree_util.tree_map(np.asarray, params)
        # the far-field constraint's reference error: one separate call, outside the vmap
        ref = None if ref_fn is None else ref_fn(jnp.float32(beta), scen).block_until_ready()
        params, state, val, loss, aux, pen, gnorm = step(
            params, state, jnp.float32(beta), scen, ref
        )
        val = np.asarray(val)
        rec = {
            "loss": val.tolist(),
            "objective": np.asarray(loss).tolist(),
            "near": np.asarray(aux["near"]).tolist(),
            "far": np.asarray(aux["far"]).tolist(),
            "penalty": (val - np.asarray(loss)).tolist(),
            "clearance": np.asarray(pen["clearance"]).tolist(),
            "workspace": np.asarray(pen["workspace"]).tolist(),
            "grad_norm": np.asarray(gnorm).tolist(),
            "beta": beta,
            "lr": float(sched(i)),
            "time_s": time.perf_counter() - t0,
        }
        if "far_excess" in aux:
            rec["far_excess"] = np.asarray(aux["far_excess"]).tolist()
        for k, v in rec.items():
            hist.setdefault(k, []).append(v)
        if not np.all(np.isfinite(val)):
            raise FloatingPointError(f"non-finite loss at step {i}: {val.tolist()}")
        if i >= n_anneal and not resample:  # comparable only at the final temperature
            # `val` is the loss of `prev` (the parameters before this update)
            better = val < best_loss * (1 - config.tol)
            if np.any(better):
                last_improve = i
            upd = val < best_loss
            best_loss = np.where(upd, val, best_loss)
            best = jax.tree_util.tree_map(
                lambda b, q, u=upd: np.where(u.reshape(-1, *([1] * (q.ndim - 1))), q, b),
                best,
                prev,
            )
            if i - last_improve >= config.patience:
                stopped = True
        if bar is not None:
            bar.set_postfix(loss=f"{np.min(val):.4f}", beta=f"{beta:.1f}")
            bar.update(1)
        if callback is not None:
            callback(i, rec)
        if stopped:
            break
    if bar is not None:
        bar.close()
    final = jax.tree_util.tree_map(np.asarray, params)
    never = ~np.isfinite(best_loss)
    if np.any(never):  # annealing never finished (or resampling): the last iterate
        best = jax.tree_util.tree_map(
            lambda b, q: np.where(never.reshape(-1, *([1] * (q.ndim - 1))), q, b), best, final
        )
    return OptResult(best, final, best_loss, list(labels), hist, i + 1, stopped)
