"""Errors the `pblrl` command reports as a one-line message and exit status 2 (no traceback)."""

from __future__ import annotations


class PblrlError(Exception):
    """A user-facing error: bad config, bad run directory, bad checkpoint."""

    exit_code = 2


class ConfigError(PblrlError, ValueError):
    """An invalid YAML config, an invalid --set, or a config that differs from a checkpoint's."""


class RunDirError(PblrlError):
    """A run directory that exists (without --overwrite), is missing, or is not a pblrl run."""


class CheckpointError(PblrlError):
    """A missing, corrupted or mismatched checkpoint."""


class Interrupted(PblrlError):
    """The run stopped on SIGINT/SIGTERM after checkpointing; `pblrl resume` continues it."""

    def __init__(self, message: str, signum: int):
        super().__init__(message)
        self.signum = signum
        self.exit_code = 128 + signum


class Diverged(PblrlError):
    """The loop's state left the finite numbers; the run stopped at its last finite checkpoint."""

    exit_code = 3
