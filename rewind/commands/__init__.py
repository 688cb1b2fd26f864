"""Subcommands of the ``rewind`` CLI, one module each."""
