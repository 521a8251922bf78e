"""What tools/chaos.py compares: every artefact's sha256, some normalised first and some left out
(by design they hold wall times or pids)."""

from __future__ import annotations

import csv
import hashlib
import io
import json
from pathlib import Path

EXCLUDED = {
    ".mde.lock": "the advisory run lock (holder pid, start time)",
    "train.json": "run facts by design: device, epoch wall times, steps resumed from",
    "tb/": "TensorBoard event files carry wall-clock times",
    "*.log": "logs",
}
NORMALISED = {
    "prepare.json": "without its 'created' timestamp",
    "run.json": "without 'created' and each step's 'seconds' and 'resumed_from'",
    "scalars.csv": "without the elapsed_s column",
}


def _excluded(rel: str) -> bool:
    name = rel.rsplit("/", 1)[-1]
    return name in (".mde.lock", "train.json") or rel.startswith("tb/") or "/tb/" in rel or name.endswith(".log")


def _normalised(rel: str, data: bytes) -> bytes:
    name = rel.rsplit("/", 1)[-1]
    if name == "prepare.json":
        d = json.loads(data)
        d.pop("created", None)
        return json.dumps(d, sort_keys=True).encode()
    if name == "run.json":
        d = json.loads(data)
        d.pop("created", None)
        for s in d.get("steps", {}).values():
            s.pop("seconds", None)
            s.pop("resumed_from", None)
        return json.dumps(d, sort_keys=True).encode()
    if name == "scalars.csv":
        rows = list(csv.reader(io.StringIO(data.decode())))
        if rows and "elapsed_s" in rows[0]:
            i = rows[0].index("elapsed_s")
            rows = [r[:i] + r[i + 1:] for r in rows]
        return "\n".join(",".join(r) for r in rows).encode()
    return data


def digests(out: Path) -> dict[str, str]:
    """sha256 of every compared file under ``out`` (relative posix path → hex)."""
    res: dict[str, str] = {}
    if not out.is_dir():
        return res
    for p in sorted(out.rglob("*")):
        if not p.is_file():
            continue
        rel = p.relative_to(out).as_posix()
        if _excluded(rel):
            continue
        try:
            data = _normalised(rel, p.read_bytes())
        except (OSError, ValueError):  # vanished, or a half-written file where a temp name was not used
            data = b"\0unreadable"
        res[rel] = hashlib.sha256(data).hexdigest()
    return res


def compare(ref: dict[str, str], got: dict[str, str]) -> tuple[list[str], list[str]]:
    """(reference files missing or different, files the reference lacks)."""
    differing = sorted(k for k in ref if got.get(k) != ref[k])
    stray = sorted(k for k in got if k not in ref)
    return differing, stray
