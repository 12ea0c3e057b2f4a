"""Moved to :mod:`vinejax.srp.hierarchical` (temporary alias while callers move)."""

from vinejax.srp.hierarchical import *  # noqa: F403
from vinejax.srp.hierarchical import Lattice, detect_lattice, lattice  # noqa: F401
