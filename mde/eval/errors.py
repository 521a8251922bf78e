"""The one exception type of ``mde.eval``.

Anything wrong with what the user handed in (a missing or malformed shard, checkpoint, prediction
file or calibration) raises :class:`EvalInputError`, whose message names the offending file. The CLI
maps it to exit code 2; it subclasses :class:`ValueError` so callers that already catch bad-argument
errors keep working.
"""

from __future__ import annotations

__all__ = ["EvalInputError", "EvalDependencyError"]


class EvalInputError(ValueError):
    """Bad evaluation input: the message names the file (or key) that is at fault."""


class EvalDependencyError(RuntimeError):
    """An optional part needed for this request is missing (torch, matplotlib, ``mde.model``).

    The CLI maps it to exit code 3."""
