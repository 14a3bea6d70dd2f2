"""The error every user-facing check raises: one line meant for the person who wrote the input."""

from __future__ import annotations


class ConfigError(ValueError):
    """A configuration problem, with a message meant for the person who wrote the file."""


class CodeRefused(ConfigError):
    """A file names code and the caller did not consent to running it (consent.py); its
    message names the file."""
