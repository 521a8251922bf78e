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

One lock per run tree: a run directory and the directories inside it are one writer's, so taking
OUT is refused while another process holds the lock of a directory above OUT (up to the file
system's root) or of one up to two levels below it (``OUT/gen0``, ``OUT/runs/x``): ``mde iterate
--out P`` and ``mde train --out P/gen0`` never run at once. A lock this process holds itself is
nesting, not a conflict. The check runs after OUT's own lock is taken, so of two runs starting at
the same instant at least one sees the other.

The lock file is opened with ``O_NOFOLLOW | O_NONBLOCK`` and must be a regular file: a symlink
planted at ``OUT/.mde.lock`` is refused (its target is never opened, let alone written), and so
are a FIFO (which would otherwise block the open forever) and a directory.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import logging
import os
import socket
import stat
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
_BUSY_TRIES = 3  # a lock found taken is tried again after a few ms: another process's probe of
_BUSY_WAIT_S = 0.005  # the tree (a shared lock held for microseconds) is not a holder
_DESCENDANT_DEPTH = 2
_OPEN_FLAGS = os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC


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


def _open_lock(path: Path, flags: int) -> int:
    """An fd on the lock file at ``path``: never through a symlink, never blocking, a regular
    file only (InputError naming it otherwise; FileNotFoundError passes through)."""
    try:
        fd = os.open(path, flags | _OPEN_FLAGS, 0o644)
    except OSError as e:
        if e.errno == errno.ELOOP:
            raise InputError(f"{path} is a symlink; mde does not follow a lock file's symlink (it would write "
                             "through it): remove it") from None
        if e.errno == errno.EISDIR:
            raise InputError(f"{path} is a directory, not mde's lock file: remove it") from None
        if e.errno == errno.ENOTDIR:
            raise InputError(f"{path.parent} is not a directory") from None
        raise
    try:
        mode = os.fstat(fd).st_mode
    except BaseException:
        os.close(fd)
        raise
    if not stat.S_ISREG(mode):
        os.close(fd)
        raise InputError(f"{path} is not a regular file (mde's lock file is; found "
                         f"{'a FIFO' if stat.S_ISFIFO(mode) else 'a special file'}): remove it")
    return fd


def _read_fd(fd: int) -> dict[str, Any] | None:
    try:
        text = os.pread(fd, 1 << 16, 0)
        h = json.loads(text) if text.strip() else None
    except (OSError, ValueError, RecursionError):
        return None
    return h if isinstance(h, dict) else None


def read_holder(directory: str | Path) -> dict[str, Any] | None:
    """What ``OUT/.mde.lock`` says about its holder (None: no file, not a regular file, or
    nothing readable in it)."""
    try:
        fd = _open_lock(Path(directory) / LOCK_NAME, os.O_RDONLY)
    except (OSError, InputError):
        return None
    try:
        return _read_fd(fd)
    finally:
        os.close(fd)


def _live_holder(directory: Path) -> dict[str, Any] | None:
    """The holder of ``directory``'s lock when a live process holds it (``{}`` when it has not
    written its name yet); None when there is no lock file or its lock is free (stale). Probes
    with a shared lock dropped at once, so it never takes a lock over."""
    try:
        fd = _open_lock(directory / LOCK_NAME, os.O_RDONLY)
    except (OSError, InputError):
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return _read_fd(fd) or {}
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


def _held_here(directory: Path) -> bool:
    return _key(directory) in _HELD


def _descendants(d: Path, depth: int) -> Iterator[Path]:
    """Directories up to ``depth`` levels below ``d`` (symlinks not followed)."""
    if depth <= 0:
        return
    try:
        with os.scandir(d) as it:
            subs = [Path(e.path) for e in it if e.is_dir(follow_symlinks=False)]
    except OSError:
        return
    for s in sorted(subs):
        yield s
        yield from _descendants(s, depth - 1)


def _tree_conflict(d: Path) -> str | None:
    """A live lock of another process above ``d`` or up to two levels below it, described."""
    real = Path(os.path.realpath(d))
    for a in real.parents:  # the nearest first, up to the root
        if not a.exists():
            continue  # holds no lock
        if _held_here(a):
            continue  # this process's own run tree (iterate driving train, demo driving prepare)
        h = _live_holder(a)
        if h is not None:
            return f"{a} above it is in use by {_who(h)}"
    for sub in _descendants(real, _DESCENDANT_DEPTH):
        if _held_here(sub):
            continue
        h = _live_holder(sub)
        if h is not None:
            return f"{sub} inside it is in use by {_who(h)}"
    return None


def _who(h: dict[str, Any]) -> str:
    return _describe(h) if h else "another process (it has not written its name yet)"


def _is_rank0() -> bool:
    from mde.rank import env_world  # os-only module: no torch import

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

    RunLockedError (exit 2) names the holder when a live process has it, or has the lock of a
    directory above ``directory`` or up to two levels below it (one writer per run tree);
    InputError (exit 2) when the lock file is a symlink, FIFO, directory or other non-regular
    file, or ``directory`` cannot be a directory (a file is in the way)."""
    if not _is_rank0():
        return None
    d = Path(directory)
    held = _HELD.get(_key(d))
    if held is not None:
        held.depth += 1
        return held
    lock = _take(d, command)
    try:
        conflict = _tree_conflict(d)
    except BaseException:
        lock.release()
        raise
    if conflict is not None:
        lock.release()
        raise RunLockedError(f"{d}: {conflict}; one run tree has one writer: wait for it to finish, stop it, or "
                             "use an output directory outside its tree")
    return lock


def _flock_ex(fd: int) -> bool:
    for i in range(_BUSY_TRIES):
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return True
        except BlockingIOError:
            if i + 1 < _BUSY_TRIES:
                time.sleep(_BUSY_WAIT_S)
    return False


def _take(d: Path, command: str) -> RunLock:
    if d.exists() and not d.is_dir():
        raise InputError(f"{d}: exists and is not a directory (an output directory is needed)")
    try:
        created = _mkdirs(d)
    except (FileExistsError, NotADirectoryError):
        raise InputError(f"{d}: cannot be created as a directory (a file is in the way)") from None
    path = d / LOCK_NAME
    for _ in range(_RETRIES):
        fd = _open_lock(path, os.O_RDWR | os.O_CREAT)
        try:
            got = _flock_ex(fd)
        except BaseException:
            os.close(fd)
            raise
        if not got:
            holder = _read_fd(fd)
            os.close(fd)
            raise RunLockedError(f"{d} is in use by {_who(holder or {})}; wait for it to finish, stop it, or use "
                                 f"another output directory (lock file {path})") from None
        try:
            same = os.fstat(fd).st_ino == os.lstat(path).st_ino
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
