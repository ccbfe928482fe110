"""User-facing errors: the CLI turns these into a one-line message and exit code 2."""

from __future__ import annotations


class UserError(Exception):
    """A mistake in the user's input (unknown name, malformed file, missing artifact)."""


class CorruptArtifact(UserError):
    """A stored artifact failed its integrity check."""
