"""Atomic writes and checksums: every file mde writes for another step to read goes through here.

A reader, or a run killed mid-write, must see the old file or the new one, never a mix: data goes
to a temp name in the target's directory (same filesystem, so the rename is atomic), is fsynced,
then renamed over the target. Symlinks are replaced the same way (:func:`replace_symlink_atomic`).
Every temp name is :func:`temp_sibling`'s ``.NAME.<random>.tmp``: hidden, never matching a
reader's glob (``*.arrow``, ``*.png``), and what :func:`remove_stale_temps` clears.

A write that fails for want of space or permission raises :class:`~mde.errors.StorageError`
(exit 5) naming the file, with the temp file removed and the previous file untouched, so a rerun
after freeing space finds the last complete artefact and resumes from it.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import secrets
from collections.abc import Callable
from pathlib import Path
from typing import Any

from mde.errors import StorageError, StoragePermissionError

__all__ = ["sha256_file", "temp_sibling", "write_bytes_atomic", "replace_symlink_atomic", "write_text_atomic",
           "write_json_atomic", "write_lines_atomic", "json_text", "read_json_or_empty", "storage_error",
           "remove_stale_temps", "STORAGE_ERRNOS"]

# errnos that say "the storage refused", not "mde has a bug": no space, over quota, read-only
# file system, file too large; and the two permission ones.
_SPACE = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EFBIG}
_PERMISSION = {errno.EACCES, errno.EPERM}
STORAGE_ERRNOS = frozenset(_SPACE | _PERMISSION)


def storage_error(e: BaseException, path: str | Path | None = None) -> StorageError | None:
    """The :class:`StorageError` (or :class:`StoragePermissionError`) an OSError with a storage
    errno stands for, naming ``path`` (the file being written; else the error's own file name);
    None for anything else."""
    if isinstance(e, StorageError):
        return e
    if not isinstance(e, OSError) or e.errno not in STORAGE_ERRNOS:
        return None
    reason = e.strerror or os.strerror(e.errno)
    # without a path the caller does not know whether it was a read or a write
    head = f"{path}: cannot write" if path is not None else f"{e.filename or 'I/O'}: failed"
    if e.errno in _PERMISSION:
        err: StorageError = StoragePermissionError(f"{head} ({reason})")
    else:
        err = StorageError(f"{head} ({reason}); the previous file, if any, is left as it was; "
                           "free space and rerun the same command to resume")
    # errno only: with strerror or filename set too, OSError.__str__ would replace the message
    err.errno = e.errno
    return err


def sha256_file(path: str | Path, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while b := f.read(chunk):
            h.update(b)
    return h.hexdigest()


def temp_sibling(path: str | Path) -> Path:
    """A fresh temp name beside ``path``: ``.NAME.<8 random hex>.tmp`` (the one temp-name style)."""
    path = Path(path)
    return path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")


def _place(path: Path, make: Callable[[Path], None], *, mkdir: bool = False) -> None:
    """``make(tmp)`` creates a fresh :func:`temp_sibling` of ``path`` (exclusively: a name taken
    already raises FileExistsError and another is drawn), then it is renamed over ``path``. On any
    failure the temp is removed and a storage errno becomes a StorageError naming ``path``."""
    tmp: Path | None = None
    try:
        if mkdir:
            path.parent.mkdir(parents=True, exist_ok=True)
        for _ in range(100):
            tmp = temp_sibling(path)
            try:
                make(tmp)
                break
            except FileExistsError:
                tmp = None  # someone else's file: never ours to remove
        else:
            raise FileExistsError(f"{path}: no free temp name beside it")
        os.replace(tmp, path)
    except BaseException as e:
        if tmp is not None:
            tmp.unlink(missing_ok=True)
        mapped = storage_error(e, path)
        if mapped is not None and mapped is not e:
            raise mapped from e
        raise


def write_bytes_atomic(path: str | Path, data: bytes, *, fsync: bool = True, mode: int = 0o600) -> None:
    """Temp file in the same directory, fsync, rename: readers see the old or the new file.

    ``fsync=False`` for files that are cheap to remake and whose writer clears its temp files on
    a rerun (the synthetic world): a power cut may then leave an empty file under the real name.
    ``mode``: the new file's permissions before the umask (0o600 = private, as ``mkstemp``).
    StorageError (exit 5) on a full disk or a permission failure; the temp file is removed."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)

    def write(tmp: Path) -> None:
        with os.fdopen(os.open(tmp, flags, mode), "wb") as f:
            f.write(data)
            if fsync:
                f.flush()
                os.fsync(f.fileno())

    _place(Path(path), write, mkdir=True)


def replace_symlink_atomic(link: str | Path, target: str) -> None:
    """Point ``link`` at ``target`` (kept as given, e.g. relative): a new link under a temp name,
    renamed over ``link``, so a reader or a kill sees the old link or the new one, never none.
    Replaces a symlink or nothing; a real file or directory at ``link`` is the caller's to refuse
    (``os.replace`` would overwrite a file)."""
    _place(Path(link), lambda tmp: os.symlink(target, tmp))


def remove_stale_temps(directory: str | Path) -> list[Path]:
    """Delete the temp files that writes killed mid-way left in ``directory`` (the
    ``.NAME.<random>.tmp`` files and links of :func:`temp_sibling`; not recursive); returns them.

    A SIGKILL between creating the temp file and the rename leaves one behind (as big as the file:
    a checkpoint), and no later write reuses its random name. Call this only while holding the
    directory's run lock (:mod:`mde.runlock`): then no live writer can be mid-write there."""
    removed: list[Path] = []
    try:
        entries = list(Path(directory).iterdir())
    except (FileNotFoundError, NotADirectoryError):
        return removed
    for f in entries:
        if f.name.startswith(".") and f.name.endswith(".tmp") and (f.is_symlink() or f.is_file()):
            f.unlink(missing_ok=True)
            removed.append(f)
    return removed


def write_text_atomic(path: str | Path, text: str) -> None:
    write_bytes_atomic(path, text.encode())


def json_text(obj: Any) -> str:
    """The one JSON layout of mde's files (manifests, run records): hashes of them depend on it."""
    return json.dumps(obj, indent=2) + "\n"


def read_json_or_empty(path: str | Path) -> dict[str, Any]:
    """A JSON record mde wrote, or ``{}`` when it is absent or unreadable (a step not done yet:
    the callers check the fields they need)."""
    try:
        d = json.loads(Path(path).read_text())
    except (OSError, ValueError, RecursionError):
        return {}
    return d if isinstance(d, dict) else {}  # a list or a number is no record of mde's either


def write_json_atomic(path: str | Path, obj: Any) -> None:
    write_text_atomic(path, json_text(obj))


def write_lines_atomic(path: str | Path, lines: list[str]) -> None:
    write_text_atomic(path, "".join(line + "\n" for line in lines))
