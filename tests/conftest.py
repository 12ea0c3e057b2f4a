"""Suite-wide setup: XLA:CPU compiles this process' programs with its fast-compile options.

The suite's shapes are tiny, so compiling, not running, is what it spends its time on
(the six-experiment reproduction fixture: 52 CPU s cold, 3.7 s when run again in the same
process). Before JAX loads, this adds the options the design tests already pass to their
own jits (``FAST_COMPILE`` there) to ``XLA_FLAGS``:

- ``--xla_cpu_use_fusion_emitters=false``: what ``vinejax localize`` and the other batch
  commands set in production (:func:`vinejax.cli.prefer_fast_compilation`, which adds it
  here, only for the jaxlib releases it was measured on);
- ``--xla_backend_optimization_level=0``: LLVM optimisation off.

The functions computed are the same (results agree to float32 rounding; bitwise
comparisons inside the suite compare programs compiled with the same options). Measured
on the whole suite (2 cores, shared, load 6-9): 815 -> 425 CPU s. Programs that must be
checked with XLA's default options say so and drop the two options for their subprocess
(tests/test_distributed.py); .ci/smoke runs every command with its production options.

``VINEJAX_TEST_XLA_DEFAULTS=1`` runs the suite with XLA's default options instead (e.g.
before a release, or to tell an optimisation-dependent failure from a real one).
"""

from __future__ import annotations

import os
import sys

#: XLA_FLAGS entries this file may add (tests that need XLA's defaults remove them)
FAST_XLA_FLAGS = ("--xla_cpu_use_fusion_emitters=false", "--xla_backend_optimization_level=0")


def _prefer_fast_xla_compilation() -> None:
    if os.environ.get("VINEJAX_TEST_XLA_DEFAULTS", "0") == "1" or "jax" in sys.modules:
        return
    from vinejax.cli import prefer_fast_compilation

    prefer_fast_compilation()  # the fusion-emitter option, where this jaxlib knows it
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_backend_optimization_level" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {FAST_XLA_FLAGS[1]}".strip()


_prefer_fast_xla_compilation()
