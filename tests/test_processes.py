"""mde.processes: a pool whose running workers stop with the parent (Ctrl-C, SIGTERM, a failure),
and a worker that dies on its own is a RunInterrupted, not BrokenProcessPool's traceback."""

from __future__ import annotations

import os
import signal
import time

import pytest

from mde.errors import RunInterrupted
from mde.processes import process_pool, results


def _sleep(seconds: float) -> int:
    time.sleep(seconds)
    return os.getpid()


def _fail() -> None:
    raise ValueError("bad seed")


def _die() -> None:
    os.kill(os.getpid(), signal.SIGKILL)


def test_an_interrupt_stops_the_running_workers_instead_of_waiting_for_them():
    t0 = time.perf_counter()
    with pytest.raises(KeyboardInterrupt):
        with process_pool(2, "test") as pool:
            futs = [pool.submit(_sleep, 120.0) for _ in range(4)]
            while not any(f.running() for f in futs):
                time.sleep(0.05)
            raise KeyboardInterrupt  # what mde's SIGTERM handler raises in the parent
    # A plain ProcessPoolExecutor would wait the 2 × 120 s of its tasks here.
    assert time.perf_counter() - t0 < 60
    assert not any(f.done() and not f.cancelled() and f.exception() is None for f in futs)


def test_a_sigterm_that_lands_on_another_thread_still_stops_the_wait():
    """The kernel may hand a process's SIGTERM to any of its threads; Python runs the handler in the
    main thread only, so a parent asleep in Future.result() slept on until its task ended (a
    study ignored SIGTERM for its seed's whole run). results() wakes often enough to raise."""
    import threading

    def stop(signum, frame):
        raise KeyboardInterrupt  # mde.cli's SIGTERM handler

    old = signal.signal(signal.SIGTERM, stop)
    t0 = time.perf_counter()
    try:
        with pytest.raises(KeyboardInterrupt):
            with process_pool(1, "test") as pool:
                futs = [pool.submit(_sleep, 120.0)]
                while not futs[0].running():
                    time.sleep(0.05)
                # a second from now, delivered to another thread (as the kernel may), while the main
                # thread waits; Future.result() here waited out the task (20.6 s for a 15 s one)
                threading.Timer(1.0, lambda: signal.pthread_kill(threading.get_ident(), signal.SIGTERM)).start()
                results(futs)
    finally:
        signal.signal(signal.SIGTERM, old)
    assert time.perf_counter() - t0 < 60  # not the task's 120 s


def test_results_raise_the_first_failure_at_once():
    t0 = time.perf_counter()
    with pytest.raises(ValueError, match="bad seed"):
        with process_pool(2, "test") as pool:
            # in order, the slow one would be awaited before the failure is seen
            results([pool.submit(_sleep, 120.0), pool.submit(_fail)])
    assert time.perf_counter() - t0 < 60


def test_a_worker_that_dies_is_a_run_interrupted_naming_the_job():
    with pytest.raises(RunInterrupted, match="mde study: a worker process ended abruptly"):
        with process_pool(2, "mde study") as pool:
            pool.submit(_die).result()


def test_the_pool_returns_results_as_usual():
    with process_pool(2, "test") as pool:
        assert len({pool.submit(_sleep, 0.0).result() for _ in range(3)}) >= 1


def test_sigterm_stops_make_synthetic_with_its_workers_and_a_rerun_finishes(tmp_path):
    """The renderer's drives run in worker processes: SIGTERM to mde stops them too (exit 130),
    where the pool used to render every drive already begun before mde could exit."""
    import subprocess
    import sys

    out = tmp_path / "w"
    cmd = [sys.executable, "-m", "mde", "make-synthetic", "--out", str(out), "--drives", "6", "--frames", "6",
           "--workers", "2", "--no-progress"]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not list(out.glob("2011_09_26/*_sync/image_02/data/*.png")) and time.time() < deadline:
        time.sleep(0.1)
    t0 = time.perf_counter()
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130, err
    assert "Traceback" not in err
    assert time.perf_counter() - t0 < 30  # not the rest of two drives per worker
    assert subprocess.run(cmd, capture_output=True, text=True, timeout=300).returncode == 0
