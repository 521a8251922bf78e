"""mde's exceptions and the exit codes the CLI maps them to."""

from __future__ import annotations

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_BAD_INPUT = 2
EXIT_MISSING_INPUT = 3
EXIT_VERIFY_FAILED = 4
EXIT_INTERRUPTED = 130


class MdeUserError(Exception):
    """A problem the user can fix (bad option, bad input file). Printed without a traceback."""

    exit_code = EXIT_BAD_INPUT


class MissingInputError(MdeUserError):
    exit_code = EXIT_MISSING_INPUT


def native_errors() -> tuple[type[BaseException], ...]:
    """The native module's exception classes (imported lazily: `mde` stays cheap to import)."""
    from mde import _native

    return (_native.MdeError,)
