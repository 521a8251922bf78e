"""Worker process pools that stop when mde is stopped.

``concurrent.futures.ProcessPoolExecutor`` leaves its ``with`` block only once every submitted
task has finished, so Ctrl-C or SIGTERM in the parent cancelled nothing that was running: a study
kept training its seeds for many minutes, the world renderer kept rendering drives. Here the
pool's running workers get SIGTERM instead (a training run saves at its step and stops; a drive
renderer dies, and its temp files are removed when the job resumes), nothing queued starts, and
the parent's exception goes on. A worker that dies on its own (killed, out of memory) is a
:class:`~mde.errors.RunInterrupted` naming the job, not ``BrokenProcessPool``'s traceback.
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Iterable, Iterator
from concurrent.futures import FIRST_EXCEPTION, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from typing import TypeVar

from mde.errors import RunInterrupted

__all__ = ["process_pool", "results"]

T = TypeVar("T")

# How often a parent waiting on its workers wakes up (seconds): see results().
_POLL_S = 0.5


@contextmanager
def process_pool(workers: int, what: str) -> Iterator[ProcessPoolExecutor]:
    """A spawn-context pool of ``workers`` processes (spawned, not forked: the caller may hold
    torch's and the native module's thread pools, which a forked child must not touch)."""
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"))
    try:
        yield pool
    except BrokenProcessPool:
        _stop(pool)
        raise RunInterrupted(f"{what}: a worker process ended abruptly (killed, or out of memory?); what it "
                             "finished is kept: rerun the same command to resume") from None
    except BaseException:
        _stop(pool)
        raise
    pool.shutdown(wait=True)


def results(futures: Iterable[Future[T]]) -> list[T]:
    """The futures' results in their order, the first failure raised as soon as it happens.

    Waits in short slices rather than in ``Future.result()``: Python runs a signal handler in the
    main thread only, and a SIGTERM the kernel hands to one of the pool's own threads leaves a
    main thread blocked in ``result()`` asleep until that task ends (a study's seed: many
    minutes). Waking every half second lets mde's handler raise, so process_pool stops the workers."""
    futs = list(futures)
    pending = set(futs)
    while pending:
        done, pending = wait(pending, timeout=_POLL_S, return_when=FIRST_EXCEPTION)
        for f in done:
            if f.exception() is not None:
                f.result()  # raises it
    return [f.result() for f in futs]


def _stop(pool: ProcessPoolExecutor) -> None:
    # The executor has no public handle on its processes, and shutdown forgets them: take them first.
    procs = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        if p.is_alive():
            p.terminate()
    for p in procs:
        p.join(timeout=120)  # a training run finishes its step and saves
