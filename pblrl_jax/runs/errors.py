"""Errors the `pblrl` command reports as a one-line message and exit status 2 (no traceback)."""

from __future__ import annotations


class PblrlError(Exception):
    """A user-facing error: bad config, bad run directory, bad checkpoint."""

    exit_code = 2


class ConfigError(PblrlError, ValueError):
    """An invalid YAML config, an invalid --set, or a config that differs from a checkpoint's."""


class RunDirError(PblrlError):
    """A run directory that exists (without --overwrite), is missing, or is not a pblrl run."""


class DamagedMetrics(RunDirError):
    """A metrics chunk that is damaged (its bytes differ from its recorded SHA-256, or cannot
    be read), missing, doubled by an overlapping file, or not written by the run.

    `path` is the file (or the metrics folder, for a gap), `first_task` the first task whose
    metrics cannot be trusted (`pblrl resume --repair` recomputes from a checkpoint at or
    before it), `kind` one of damaged / missing / overlap / stray / index.
    """

    def __init__(self, message: str, path: str, first_task: int, kind: str):
        super().__init__(message)
        self.path, self.first_task, self.kind = path, int(first_task), kind


class DiskFull(RunDirError):
    """A write to the run directory failed for lack of space (ENOSPC); the message names the
    checkpoint really on disk, from which `pblrl resume` continues once space is freed."""


def is_disk_full(e: BaseException) -> bool:
    """Whether `e` (or what it was raised from) is a full disk: an OSError with errno ENOSPC,
    or orbax/tensorstore's RESOURCE_EXHAUSTED / "No space left on device" text."""
    import errno

    while e is not None:
        if getattr(e, "errno", None) == errno.ENOSPC or "No space left on device" in str(e):
            return True
        e = e.__cause__ or e.__context__
    return False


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
