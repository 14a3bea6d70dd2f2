"""The error every user-facing check raises: one line meant for the person who wrote the input."""

from __future__ import annotations


class ConfigError(ValueError):
    """A configuration problem, with a message meant for the person who wrote the file."""
