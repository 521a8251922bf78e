"""mde's one error hierarchy and the exit codes the CLI maps it to.

Every error mde raises on purpose derives from :class:`MdeError` and carries its ``exit_code``;
the CLI catches these (and Ctrl-C) only, so anything else is a bug and shows its traceback. The
native module raises these same classes. Pure Python and import-free, so it costs nothing.
"""

from __future__ import annotations

__all__ = [
    "EXIT_OK", "EXIT_INTERNAL", "EXIT_BAD_INPUT", "EXIT_MISSING_INPUT", "EXIT_VERIFY_FAILED", "EXIT_IO",
    "EXIT_INTERRUPTED",
    "MdeError", "InputError", "ConfigError", "KittiFormatError", "ShardError", "VerifyError",
    "MissingInputError", "DependencyError", "StorageError", "StoragePermissionError", "RunInterrupted",
]

EXIT_OK = 0
EXIT_INTERNAL = 1  # a bug: an uncaught exception, traceback shown
EXIT_BAD_INPUT = 2
EXIT_MISSING_INPUT = 3  # also a missing optional dependency
EXIT_VERIFY_FAILED = 4  # data differs from what its manifest promises
EXIT_IO = 5  # disk full, permission denied, other OS-level I/O failure
EXIT_INTERRUPTED = 130  # SIGINT/SIGTERM; the run is resumable


class MdeError(Exception):
    """Base of mde's own errors: printed as one line, without a traceback."""

    exit_code = EXIT_INTERNAL


class InputError(MdeError):
    """Bad option or malformed input the user can fix; the message names the file or flag."""

    exit_code = EXIT_BAD_INPUT


class ConfigError(InputError):
    """Bad configuration (unknown key, wrong type, failed cross-field check)."""


class KittiFormatError(InputError):
    """A malformed KITTI file (calibration, velodyne scan, PNG, split list)."""


class ShardError(InputError):
    """A malformed or unreadable shard or manifest."""


class VerifyError(ShardError):
    """Data on disk differs from what its manifest promises (size, sha256, rows)."""

    exit_code = EXIT_VERIFY_FAILED


class MissingInputError(InputError, FileNotFoundError):
    """An input file or directory that does not exist (also a ``FileNotFoundError``)."""

    exit_code = EXIT_MISSING_INPUT


class DependencyError(MdeError):
    """An optional part needed for this request is missing (torch, matplotlib, ``mde.model``)."""

    exit_code = EXIT_MISSING_INPUT


class StorageError(MdeError, OSError):
    """An OS-level I/O failure while reading or writing (disk full, ...); also an ``OSError``."""

    exit_code = EXIT_IO


class StoragePermissionError(StorageError, PermissionError):
    """Permission denied on a file mde must read or write."""


class RunInterrupted(MdeError):
    """SIGTERM/SIGINT stopped a run after its state was saved; rerunning resumes it."""

    exit_code = EXIT_INTERRUPTED
