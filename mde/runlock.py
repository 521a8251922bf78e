"""One output directory, one writer: an advisory lock file ``OUT/.mde.lock``.

Two runs writing the same directory would interleave shards, manifests and checkpoints, and
neither would notice. A command that writes OUT takes an exclusive ``flock`` on ``OUT/.mde.lock``
(without waiting) and keeps the file open while it runs; the file holds its holder (pid, host,
command, start time) so the second run can say who is in the way.

The kernel drops a ``flock`` when its process dies, however it dies, so a lock file whose lock
can be taken is stale by definition (a killed run): it is taken over, with a message naming the
old holder. No pid probing: that cannot tell a live process on another host from a dead one.

A clean release unlinks the file before closing it. A process that opened the old file just
before the unlink could then win the lock on an inode no longer at that path, so a taker checks
after locking that the path still names its inode, and retries if not.

Same-process nesting (``iterate`` driving its own pseudo-label and train steps, ``demo``
driving prepare) must not deadlock: a path this process already holds is a no-op re-entry. Under
torchrun only rank 0 takes the lock (the other ranks write nothing to OUT themselves).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import os
import socket
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mde.errors import InputError

__all__ = ["LOCK_NAME", "RunLockedError", "RunLock", "acquire", "hold", "read_holder"]

log = logging.getLogger(__name__)

LOCK_NAME = ".mde.lock"
_RETRIES = 20  # lost races with a releasing holder (see the module doc); each is microseconds


class RunLockedError(InputError):
    """Another live process holds the output directory's lock."""


@dataclass
class RunLock:
    path: Path
    fd: int
    created: list[Path] = field(default_factory=list)  # directories the lock had to create, outermost last
    depth: int = 1

    def release(self) -> None:
        """Drop one hold; the last one unlinks the file, unlocks, and removes the directories the
        lock itself created if nothing else was written to them."""
        self.depth -= 1
        if self.depth > 0:
            return
        _HELD.pop(_key(self.path.parent), None)
        with contextlib.suppress(OSError):
            self.path.unlink()
        os.close(self.fd)
        for d in self.created:
            try:
                d.rmdir()
            except OSError:
                break  # not empty: the run wrote there


_HELD: dict[str, RunLock] = {}


def _key(directory: Path) -> str:
    return os.path.realpath(directory)


def _describe(h: dict[str, Any]) -> str:
    since = h.get("started")
    when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(since)) if isinstance(since, (int, float)) else "?"
    return f"pid {h.get('pid', '?')} on {h.get('host', '?')} ({h.get('command', '?')}, since {when})"


def read_holder(directory: str | Path) -> dict[str, Any] | None:
    """What ``OUT/.mde.lock`` says about its holder (None: no file, or nothing readable in it)."""
    try:
        text = (Path(directory) / LOCK_NAME).read_text()
        h = json.loads(text) if text.strip() else None
    except (OSError, ValueError):
        return None
    return h if isinstance(h, dict) else None


def _is_rank0() -> bool:
    from mde.train.ddp import env_world  # os-only module: no torch import

    return env_world().main


def _mkdirs(d: Path) -> list[Path]:
    missing = []
    p = d
    while not p.exists():
        missing.append(p)
        if p.parent == p:
            break
        p = p.parent
    d.mkdir(parents=True, exist_ok=True)
    return missing


def acquire(directory: str | Path, command: str) -> RunLock | None:
    """Lock ``directory`` (created if absent) for this process; None on torchrun ranks other than 0.

    RunLockedError (exit 2) names the holder when a live process has it."""
    if not _is_rank0():
        return None
    d = Path(directory)
    held = _HELD.get(_key(d))
    if held is not None:
        held.depth += 1
        return held
    created = _mkdirs(d)
    path = d / LOCK_NAME
    for _ in range(_RETRIES):
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            holder = read_holder(d)
            who = _describe(holder) if holder else "another process (it has not written its name yet)"
            raise RunLockedError(f"{d} is in use by {who}; wait for it to finish, stop it, or use another "
                                 f"output directory (lock file {path})") from None
        except BaseException:
            os.close(fd)
            raise
        try:
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if not same:  # won the lock on a file its holder unlinked while releasing it
            os.close(fd)
            continue
        try:
            _claim(fd, d, path, command)
        except BaseException:
            os.close(fd)
            raise
        lock = RunLock(path, fd, created)
        _HELD[_key(d)] = lock
        return lock
    raise RunLockedError(f"{d}: could not take {path}; other processes keep taking and releasing it")


def _claim(fd: int, d: Path, path: Path, command: str) -> None:
    old = os.read(fd, 1 << 16)
    if old.strip():
        try:
            prev = json.loads(old)
        except ValueError:
            prev = None
        who = _describe(prev) if isinstance(prev, dict) else "an unreadable lock file"
        log.warning(f"{d}: taking over the stale lock of {who}: that process has ended (its lock was released)")
    me = {"pid": os.getpid(), "host": socket.gethostname(), "command": command, "started": time.time()}
    os.lseek(fd, 0, os.SEEK_SET)
    os.ftruncate(fd, 0)
    os.write(fd, (json.dumps(me) + "\n").encode())


@contextlib.contextmanager
def hold(directory: str | Path, command: str) -> Iterator[RunLock | None]:
    """``with hold(OUT, "mde train"):`` the run writes OUT, no other process can."""
    lock = acquire(directory, command)
    try:
        yield lock
    finally:
        if lock is not None:
            lock.release()
