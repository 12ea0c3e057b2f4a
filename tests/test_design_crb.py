"""Closed-form Fisher information vs autodiff Slepian-Bangs (vinejax.design.crb)."""

from __future__ import annotations

import numpy as np
import pytest

from vinejax.design import crb_far, crb_near, fim_autodiff, fim_far, fim_near

BINS = np.array([15, 40, 65, 90])
KW = dict(fs=44100.0, nfft=2048)


@pytest.mark.parametrize("snr,mask", [(-5.0, None), (13.0, (1.0, 1.0, 1.0, 0.0))])
def test_near_closed_form_matches_autodiff(snr, mask):
    rng = np.random.default_rng(int(snr) + 7)
    mics = rng.uniform(-0.4, 0.4, (4, 2)).astype(np.float32)
    src = np.array([0.5, -0.7], np.float32)
    a = np.asarray(fim_near(mics, src, snr, BINS, mask=mask, **KW), np.float64)
    b = np.asarray(fim_autodiff(mics, src, snr, BINS, mask=mask, **KW), np.float64)
    np.testing.assert_allclose(a, b, rtol=2e-3, atol=1e-6 * np.abs(b).max())


@pytest.mark.parametrize("phi", [0.3, -2.0])
def test_far_closed_form_matches_autodiff(phi):
    mics = np.array([[0.0, 0.0], [0.3, 0.05], [0.55, -0.2]], np.float32)
    u = np.array([np.cos(phi), np.sin(phi)], np.float32)
    a = float(fim_far(mics, u, 5.0, BINS, **KW))
    b = float(fim_autodiff(mics, phi, 5.0, BINS, field="far", **KW)[0, 0])
    assert a == pytest.approx(b, rel=2e-3)


def test_crb_geometry_effects():
    line = np.stack([np.arange(5) * 0.3 - 0.6, np.zeros(5)], -1).astype(np.float32)
    # endfire: a straight array is blind to the azimuth along its axis
    j_end = float(fim_far(line, np.array([1.0, 0.0], np.float32), 10.0, BINS, **KW))
    j_broad = float(fim_far(line, np.array([0.0, 1.0], np.float32), 10.0, BINS, **KW))
    assert j_end < 1e-6 * j_broad
    assert float(crb_far(np.float32(j_broad))) < float(crb_far(np.float32(j_end)))
    # more SNR, lower bound; the bound is finite for a non-degenerate near-field geometry
    lo = float(crb_near(fim_near(line, np.array([0.2, 0.6], np.float32), 0.0, BINS, **KW)))
    hi = float(crb_near(fim_near(line, np.array([0.2, 0.6], np.float32), 20.0, BINS, **KW)))
    assert np.isfinite(lo) and hi < lo


def test_bad_mics():
    with pytest.raises(ValueError, match="mics"):
        fim_near(np.zeros((1, 2)), np.ones(2), 0.0, BINS, **KW)
