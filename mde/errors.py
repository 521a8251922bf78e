"""mde's exceptions and the exit codes the CLI maps them to.

One hierarchy for Python and the native module: `mde._native` raises these same classes.
Nothing heavy is imported here (and never `mde._native`), so every part of mde can use them.
"""

from __future__ import annotations

EXIT_OK = 0
EXIT_INTERNAL = 1  # a bug: uncaught exception, traceback shown
EXIT_BAD_INPUT = 2
EXIT_MISSING_INPUT = 3  # also a missing optional dependency
EXIT_VERIFY_FAILED = 4  # data differs from what its manifest promises
EXIT_IO = 5  # disk full, permission denied, other OS-level I/O failure
EXIT_INTERRUPTED = 130  # SIGINT/SIGTERM; the run is resumable

EXIT_FAILURE = EXIT_INTERNAL  # compatibility alias (old name)


class MdeError(Exception):
    """Base of mde's own errors."""

    exit_code = EXIT_INTERNAL


class InputError(MdeError):
    """A bad option or malformed input; the message names the file."""

    exit_code = EXIT_BAD_INPUT


class ConfigError(InputError):
    """A bad configuration."""


class KittiFormatError(InputError):
    """A malformed KITTI file (calibration, velodyne scan, PNG, split line)."""


class ShardError(InputError):
    """A malformed or unreadable shard or manifest."""


class VerifyError(ShardError):
    """Data that differs from what its manifest promises."""

    exit_code = EXIT_VERIFY_FAILED


class MissingInputError(InputError, FileNotFoundError):
    """An input file or folder that does not exist."""

    exit_code = EXIT_MISSING_INPUT


class DependencyError(MdeError):
    """An optional part of mde that is not installed (torch, matplotlib...)."""

    exit_code = EXIT_MISSING_INPUT


class StorageError(MdeError, OSError):
    """An OS-level I/O failure: disk full, read-only filesystem..."""

    exit_code = EXIT_IO


class StoragePermissionError(StorageError, PermissionError):
    """Permission denied."""


class RunInterrupted(MdeError):
    """SIGINT/SIGTERM stopped the run; rerunning resumes it."""

    exit_code = EXIT_INTERRUPTED


MdeUserError = InputError  # compatibility alias (old name)


def native_errors() -> tuple[type[BaseException], ...]:
    """The classes the native module raises for bad input or data (compatibility helper)."""
    return (MdeError,)
