"""Rewind-IL: online failure detection and state respawning for action-chunked policies."""

__version__ = "0.1.0"
