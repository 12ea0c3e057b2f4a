"""``python -m vinejax`` is the ``vinejax`` command."""

from vinejax.cli import entry

entry()
