"""Closed-form Fisher information vs autodiff Slepian-Bangs (vinejax.design.crb).

Every case uses 4 microphones so each FIM function compiles once (module-level
jits; eager op-by-op dispatch of ``jacfwd`` was most of the old run time).
"""

from __future__ import annotations

import functools

import jax
import numpy as np
import pytest

from vinejax.design import crb_far, crb_near, fim_autodiff, fim_far, fim_near

BINS = np.array([15, 40, 65, 90])
KW = dict(fs=44100.0, nfft=2048)
# XLA compile options for test-owned jits: LLVM backend optimisation off and the
# classic (not MLIR) CPU fusion emitters. The function computed is the same (results
# agree to float32 rounding); compiling is 3-4x faster, and at these tiny shapes
# compiling is what the tests spend their time on.
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_cpu_use_fusion_emitters": False}
fast_jit = functools.partial(jax.jit, compiler_options=FAST_COMPILE)


@fast_jit
def _near(mics, src, snr, mask=None):
    return fim_near(mics, src, snr, BINS, mask=mask, **KW)


@fast_jit
def _far(mics, u, snr):
    return fim_far(mics, u, snr, BINS, **KW)


@fast_jit
def _ad_near(mics, src, snr, mask=None):
    return fim_autodiff(mics, src, snr, BINS, mask=mask, **KW)


@fast_jit
def _ad_far(mics, phi, snr):
    return fim_autodiff(mics, phi, snr, BINS, field="far", **KW)


@pytest.mark.parametrize("snr,mask", [(-5.0, None), (13.0, (1.0, 1.0, 1.0, 0.0))])
def test_near_closed_form_matches_autodiff(snr, mask):
    rng = np.random.default_rng(int(snr) + 7)
    mics = rng.uniform(-0.4, 0.4, (4, 2)).astype(np.float32)
    src = np.array([0.5, -0.7], np.float32)
    m = None if mask is None else np.asarray(mask, np.float32)
    a = np.asarray(_near(mics, src, snr, m), np.float64)
    b = np.asarray(_ad_near(mics, src, snr, m), np.float64)
    np.testing.assert_allclose(a, b, rtol=2e-3, atol=1e-6 * np.abs(b).max())


@pytest.mark.parametrize("phi", [0.3, -2.0])
def test_far_closed_form_matches_autodiff(phi):
    mics = np.array([[0.0, 0.0], [0.3, 0.05], [0.55, -0.2], [0.7, 0.25]], np.float32)
    u = np.array([np.cos(phi), np.sin(phi)], np.float32)
    a = float(_far(mics, u, 5.0))
    b = float(_ad_far(mics, phi, 5.0)[0, 0])
    assert a == pytest.approx(b, rel=2e-3)


def test_crb_geometry_effects():
    line = np.stack([np.arange(4) * 0.3 - 0.45, np.zeros(4)], -1).astype(np.float32)
    # endfire: a straight array is blind to the azimuth along its axis
    j_end = float(_far(line, np.array([1.0, 0.0], np.float32), 10.0))
    j_broad = float(_far(line, np.array([0.0, 1.0], np.float32), 10.0))
    assert j_end < 1e-6 * j_broad
    assert float(crb_far(np.float32(j_broad))) < float(crb_far(np.float32(j_end)))
    # more SNR, lower bound; the bound is finite for a non-degenerate near-field geometry
    lo = float(crb_near(_near(line, np.array([0.2, 0.6], np.float32), 0.0)))
    hi = float(crb_near(_near(line, np.array([0.2, 0.6], np.float32), 20.0)))
    assert np.isfinite(lo) and hi < lo


def test_bad_mics():
    with pytest.raises(ValueError, match="mics"):
        fim_near(np.zeros((1, 2)), np.ones(2), 0.0, BINS, **KW)
