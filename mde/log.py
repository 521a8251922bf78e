"""The ``mde`` logger's handler, installed by the CLI (a library only logs, it never configures).

Modules log through ``logging.getLogger(__name__)``, children of ``mde``. A command's *result*
(tables, summaries, JSON) is not a log message: it goes to stdout with ``print``, so it can be
piped, and ``-q`` never hides it. Messages go to stderr
as the bare message, so what users read is what ``print`` used to show, and through
``tqdm.write`` so a line logged under a running progress bar does not tear it.
"""

from __future__ import annotations

import logging
import sys

__all__ = ["setup_logging"]

_LEVELS = {-2: logging.ERROR, -1: logging.WARNING, 0: logging.INFO, 1: logging.DEBUG}


class _StderrHandler(logging.Handler):
    """Writes to the *current* ``sys.stderr`` (pytest's capsys and redirections swap it)."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            msg = self.format(record)
            from tqdm import tqdm

            tqdm.write(msg, file=sys.stderr)
            sys.stderr.flush()
        except Exception:
            self.handleError(record)


def setup_logging(verbosity: int = 0) -> logging.Logger:
    """Route the ``mde`` logger to stderr: 0 = info, 1 (``-v``) = debug, -1 (``-q``) = warnings,
    -2 (``-qq``) = errors only. Idempotent: calling it again replaces the handler."""
    logger = logging.getLogger("mde")
    for h in [h for h in logger.handlers if isinstance(h, _StderrHandler)]:
        logger.removeHandler(h)
    handler = _StderrHandler()
    handler.setFormatter(logging.Formatter("%(message)s"))
    logger.addHandler(handler)
    logger.setLevel(_LEVELS[max(-2, min(1, verbosity))])
    logger.propagate = False  # the CLI owns the process: no second copy through a root handler
    return logger
