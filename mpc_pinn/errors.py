"""Project exceptions: every user-facing error names the bad value."""

from __future__ import annotations


class MpcPinnError(Exception):
    """Base class of every error this package raises on purpose."""


class ConfigError(MpcPinnError, ValueError):
    """A parameter, scenario file or setting is invalid (raised at construction)."""


class InputError(MpcPinnError, ValueError):
    """A runtime input (state, thrust command) has the wrong shape or is not finite."""
