"""Atomic writes and checksums: every file mde writes for another step to read goes through here.

A reader, or a run killed mid-write, must see the old file or the new one, never a mix: data goes
to a temp name in the target's directory (same filesystem, so the rename is atomic), is fsynced,
then renamed over the target.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any

__all__ = ["sha256_file", "write_bytes_atomic", "write_text_atomic", "write_json_atomic", "write_lines_atomic",
           "json_text"]


def sha256_file(path: str | Path, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while b := f.read(chunk):
            h.update(b)
    return h.hexdigest()


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    """Temp file in the same directory, fsync, rename: readers see the old or the new file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_text_atomic(path: str | Path, text: str) -> None:
    write_bytes_atomic(path, text.encode())


def json_text(obj: Any) -> str:
    """The one JSON layout of mde's files (manifests, run records): hashes of them depend on it."""
    return json.dumps(obj, indent=2) + "\n"


def write_json_atomic(path: str | Path, obj: Any) -> None:
    write_text_atomic(path, json_text(obj))


def write_lines_atomic(path: str | Path, lines: list[str]) -> None:
    write_text_atomic(path, "".join(line + "\n" for line in lines))
