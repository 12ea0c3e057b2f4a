"""vinejax: acoustic localization with microphone arrays carried by soft everting vine robots.

Submodules (imported on first use, so ``import vinejax.hw`` does not pull in JAX):

- ``vinejax.srp``: GCC-PHAT / SRP-PHAT maps (fast lookup and exact steering).
- ``vinejax.grids``: near-field Cartesian grids, far-field direction grids.
- ``vinejax.peaks``: argmax, sub-grid refinement, soft-argmax.
- ``vinejax.simulate``: source/noise simulation with realistic impairments.
- ``vinejax.metrics``: angular and position errors, summaries.
- ``vinejax.geometry`` / ``vinejax.eversion``: vine paths, presets, deployment.
- ``vinejax.design``: differentiable array design.
- ``vinejax.hw``: Teensy protocol, serial reader, recorder, emulator.

``vinejax.localize(signals, mics, fs, ...)`` localizes every frame of a recording.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_LAZY_FUNCS = {
    "localize": ("vinejax.pipeline", "localize"),
    "LocalizationResult": ("vinejax.pipeline", "LocalizationResult"),
    "srp_map": ("vinejax.srp", "srp_map"),
    "localize_frames": ("vinejax.srp", "localize_frames"),
    "make_localizer": ("vinejax.srp", "make_localizer"),
}
_SUBMODULES = {
    "srp",
    "grids",
    "peaks",
    "simulate",
    "metrics",
    "geometry",
    "eversion",
    "design",
    "hw",
    "stream",
    "pipeline",
    "cli",
    "plot",
    "reproduce",
    "placement",
}


def __getattr__(name: str):
    if name in _LAZY_FUNCS:
        mod, attr = _LAZY_FUNCS[name]
        return getattr(importlib.import_module(mod), attr)
    if name in _SUBMODULES:
        return importlib.import_module(f"vinejax.{name}")
    raise AttributeError(f"module 'vinejax' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + list(_LAZY_FUNCS) + list(_SUBMODULES))
