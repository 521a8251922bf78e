"""How many worker threads or processes mde starts by default: the cores this process may run on
(its CPU affinity, which containers and `taskset` narrow), at most 8. One owner for the rule, so
prepare, the loader and the world renderer agree on a machine."""

from __future__ import annotations

import os

__all__ = ["available_cores", "default_workers"]

MAX_DEFAULT_WORKERS = 8  # beyond 8 the per-frame work is bound by the disk and the shard writer


def available_cores() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not on Linux
        return os.cpu_count() or 1


def default_workers() -> int:
    return min(available_cores(), MAX_DEFAULT_WORKERS)
