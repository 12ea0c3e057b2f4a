"""Path parameterisation, constraints and the optimizer (vinejax.design.optimize, study)."""

from __future__ import annotations

import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vinejax import geometry
from vinejax.cli import main as cli_main
from vinejax.design import (
    DesignParams,
    ObjectiveConfig,
    OptimizerConfig,
    PathSpec,
    ScenarioSpec,
    draw_scenarios,
    init_from_preset,
    make_objective,
    optimize,
    params_to_array,
    params_to_mics,
    penalties,
    perturbed_inits,
    study_from_dict,
)

# XLA compile options for test-owned jits: LLVM backend optimisation off and the
# classic (not MLIR) CPU fusion emitters. The function computed is the same (results
# agree to float32 rounding); compiling is 3-4x faster, and at these tiny shapes
# compiling is what the tests spend their time on.
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_cpu_use_fusion_emitters": False}
fast_jit = functools.partial(jax.jit, compiler_options=FAST_COMPILE)


@pytest.mark.parametrize("name", ["linear", "circle-arc", "semicircle"])
def test_init_from_preset_reproduces_the_preset(name):
    ps = PathSpec(n_mics=5)
    mics = np.asarray(params_to_mics(init_from_preset(name, ps), ps))
    ref = np.asarray(geometry.preset(name, n_mics=5).positions())
    np.testing.assert_allclose(mics, ref - ref.mean(0), atol=1e-4)


def test_infeasible_and_bad_input():
    with pytest.raises(ValueError, match="kappa_max"):
        init_from_preset("circle-arc", PathSpec(n_mics=5, kappa_max=2.0))
    with pytest.raises(ValueError, match="bodies"):
        init_from_preset("double-linear", PathSpec(n_mics=5))
    with pytest.raises(ValueError, match="circle-arc"):
        init_from_preset("circle", PathSpec(n_mics=5))
    with pytest.raises(ValueError, match="workspace"):
        PathSpec(bounds=((0.5, 0.5), (2.0, 2.0)))
    with pytest.raises(ValueError, match="side"):
        PathSpec(side=0.0)
    with pytest.raises(ValueError, match="no starts"):
        OptimizerConfig(init=(), n_random=0)
    base = {"name": "x", "path": {"n_mics": 5}, "scenarios": {"n_near": 4}}
    with pytest.raises(ValueError, match="unknown"):
        study_from_dict({**base, "bogus": 1})
    with pytest.raises(ValueError, match="held out"):
        study_from_dict({**base, "evaluation": {"seed": 0}})
    with pytest.raises(ValueError, match="select_far_reference"):
        study_from_dict({**base, "objective": {"far_limit_weight": 1.0}})
    with pytest.raises(ValueError, match="select_far_reference"):
        study_from_dict({**base, "evaluation": {"select_far_reference": "circle"}})  # no far
    with pytest.raises(ValueError, match="unknown path keys"):
        study_from_dict({**base, "path": {"n_mic": 5}})
    assert cli_main(["design", "--config", "/nonexistent/study.toml"]) == 2


def test_few_steps_reduce_loss_from_a_straight_line_and_constraints_hold():
    # tiny problem (4 near-field scenarios, white noise, 19 bins, 16 x 16 grid): the
    # cost is compiling the optimizer step; chunks of one scenario compile fastest
    spec = ScenarioSpec(
        n_near=4, near_distance=(0.5, 0.9), snr_db=(10.0, 10.0), noise="white", mic_sigma=0.01
    )
    scen = draw_scenarios(spec, 4, seed=11)
    cfg = ObjectiveConfig(
        band=(400.0, 2000.0),
        bin_step=4,
        near_extent=2.0,
        near_resolution=0.125,
    )
    obj = make_objective(scen, spec, cfg, chunk=1)
    ps = PathSpec(n_mics=4, lead=0.0, seg_length=0.15, kappa_max=8.0)
    # the 'linear' preset is zero curvature along +x; nudged off the symmetric point
    start = DesignParams(jnp.full((ps.n_segments,), 0.05, jnp.float32), jnp.float32(0.0))
    res = optimize(
        obj,
        ps,
        [start],
        ["linear"],
        OptimizerConfig(
            steps=4, lr=0.15, anneal_frac=0.0, patience=100, beta_start=15.0, beta_end=15.0
        ),
        progress=False,
        compiler_options=FAST_COMPILE,  # same step, compiled 3-4x faster
    )
    loss = np.asarray(res.history["objective"])[:, 0]
    assert loss[-1] < 0.9 * loss[0], loss
    final = DesignParams(jnp.asarray(res.final.v[0]), jnp.asarray(res.final.heading[0]))
    arr = params_to_array(final, ps)
    checks = geometry.check_constraints(arr, kappa_max=ps.kappa_max * (1 + 1e-5))
    assert checks["max_curvature"] <= ps.kappa_max * (1 + 1e-5)
    assert float(fast_jit(penalties, static_argnums=1)(final, ps)["clearance"]) < 1e-6
    gaps = np.diff(np.asarray(arr.mic_s))
    np.testing.assert_allclose(gaps, ps.spacing, atol=1e-6)  # fixed arc spacing
    assert len(res.history["beta"]) == res.steps_run
    assert np.all(np.isfinite(np.asarray(res.history["grad_norm"])))


def test_perturbed_starts_and_resampled_scenarios():
    ps = PathSpec(n_mics=3, lead=0.0, seg_length=0.15, kappa_max=8.0)
    base = DesignParams(jnp.full((ps.n_segments,), 0.4, jnp.float32), jnp.float32(0.3))
    starts = perturbed_inits(jax.random.PRNGKey(0), base, ps, 2, scale=0.3)
    assert len(starts) == 2 and perturbed_inits(jax.random.PRNGKey(0), base, ps, 0) == []
    for p in starts:
        assert p.v.shape == base.v.shape and np.all(np.isfinite(np.asarray(p.v)))
        assert not np.allclose(np.asarray(p.v), np.asarray(base.v))
        assert float(p.heading) != float(base.heading)
    with pytest.raises(ValueError, match="scale"):
        perturbed_inits(jax.random.PRNGKey(0), base, ps, 2, scale=-1.0)
    # a fresh draw per epoch: scenario_fn is asked for epochs 0, 1 (one step each)
    spec = ScenarioSpec(
        n_near=1, near_distance=(0.5, 0.9), snr_db=(10.0, 10.0), noise="white", mic_sigma=0.01
    )
    scen = draw_scenarios(spec, 3, seed=5)
    cfg = ObjectiveConfig(band=(400.0, 2000.0), bin_step=8, near_extent=1.0, near_resolution=0.25)
    obj = make_objective(scen, spec, cfg, chunk=1)
    asked = []

    def scenario_fn(epoch):
        asked.append(epoch)
        return draw_scenarios(spec, 3, seed=5, epoch=epoch)

    opt = OptimizerConfig(
        steps=2, lr=0.1, resample_every=1, init=("linear",), n_random=0, beta_start=10.0
    )
    with pytest.raises(ValueError, match="scenario_fn"):
        optimize(obj, ps, starts[:1], ["s"], opt, progress=False)
    res = optimize(
        obj,
        ps,
        starts[:1],
        ["s"],
        opt,
        progress=False,
        compiler_options=FAST_COMPILE,
        scenario_fn=scenario_fn,
    )
    assert asked == [0, 1] and res.steps_run == 2
    assert np.all(np.isfinite(np.asarray(res.history["loss"])))
    np.testing.assert_array_equal(res.best.v, res.final.v)  # resampling: best = last iterate
    with pytest.raises(ValueError, match="resample_every"):
        OptimizerConfig(resample_every=-1)


@pytest.mark.parametrize(
    "path", sorted((Path(__file__).parents[1] / "design").glob("*.toml")), ids=lambda p: p.stem
)
def test_shipped_studies_load_and_have_results(path):
    """Every study in design/ parses, holds out its evaluation and has committed results."""
    from vinejax.design import load_study

    study = load_study(path)
    assert study.name == path.stem
    assert study.eval_seed not in (study.seed, study.seed + 1)
    out = path.parent / "results" / study.name
    for f in ("best_path.json", "evaluation.md", "summary.json", "design.png", "history.json"):
        assert (out / f).is_file(), out / f


def test_paired_difference():
    from vinejax.design import paired_difference

    rng = np.random.default_rng(0)
    cand = rng.uniform(0.1, 1.0, 400)
    ref = cand + 0.05 + 0.01 * rng.standard_normal(400)
    d = paired_difference(ref, cand)
    assert d["n"] == 400 and d["mean"] == pytest.approx(np.mean(ref - cand))
    assert d["se"] == pytest.approx(np.std(ref - cand, ddof=1) / 20.0)
    assert d["p_no_gain"] == 0.0  # a clear gain
    worse = paired_difference(cand, ref)
    assert worse["mean"] < 0 and worse["p_no_gain"] == 1.0
    same = paired_difference(cand, cand[::-1].copy())  # no systematic difference
    assert 0.05 < same["p_no_gain"] < 0.95
    assert paired_difference(ref, cand) == d  # deterministic bootstrap
    with pytest.raises(ValueError, match="one error per shared scenario"):
        paired_difference(ref, cand[:10])
    with pytest.raises(ValueError, match="at least 2"):
        paired_difference(ref[:1], cand[:1])
    with pytest.raises(ValueError, match="NaN"):
        paired_difference(np.r_[ref[:-1], np.nan], cand)


def test_annealing_schedule_is_the_optimizers():
    from vinejax.design import ObjectiveConfig

    assert OptimizerConfig().beta_start == 8.0 and OptimizerConfig().beta_end == 40.0
    with pytest.raises(ValueError, match="beta_end must be a finite inverse temperature"):
        OptimizerConfig(beta_end=0.0)
    with pytest.raises(ValueError, match=r"\['beta_start'\] belong in \[optimizer\]"):
        ObjectiveConfig.from_dict({"beta_start": 8.0})
