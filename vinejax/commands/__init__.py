"""Subcommands of the ``vinejax`` CLI (one module per command)."""
