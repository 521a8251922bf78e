#!/usr/bin/env python
"""Are two output trees of mde the same? For a refactor's "behaviour byte-identical" claim: run
the same command on the commit before and after (e.g. ``mde demo --out A`` and ``--out B``), then

    PYTHONPATH=. .venv/bin/python tools/compare_runs.py A B

Every file is compared by its bytes. Where the bytes differ, the content is compared as its kind
allows, so a difference can be told apart from a clock reading:

- ``.json``: the parsed values, key by key; keys that hold wall-clock readings or host facts
  (``--volatile``, default: times, seconds, dates, hosts, pids, mde's version) are left out and
  listed;
- ``.safetensors``: every tensor's dtype, shape and bytes, and the JSON metadata as above;
- ``.arrow``: the columns' values and the schema metadata as above;
- ``.md``/``.txt``/``.yaml``: the lines, with numbers followed by ``s`` (durations) masked; ``.csv``/``.tsv``
  the same without the columns whose header names a clock reading (``elapsed_s``);
- anything else (plots): bytes only (a PNG embeds no clock, but matplotlib's text may vary).

Prints one line per file that is not byte-identical and a summary; the last line is JSON with the
counts (``identical``, ``same_content`` (bytes differ only in volatile fields), ``different``,
``only_a``, ``only_b``) and the differing paths. Exit 0 when nothing is ``different`` or missing.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import re
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

# Keys that hold clock readings or host facts: these names, or ending in _s / _seconds / _time.
VOLATILE = re.compile(r"^(time|seconds|created|updated|timestamp|started|finished|date|host|hostname|pid|"
                      r"version|mde_version|torch_version|elapsed|duration|eta|seconds_before|epoch_seconds)$"
                      r"|_(s|seconds|time|sec)$", re.I)
DURATION = re.compile(r"\b\d+(\.\d+)?\s?(s|min|ms)\b")


def _sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def _json_diff(a: Any, b: Any, where: str, out: list[str], skipped: set[str], volatile: re.Pattern[str]) -> None:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b), key=str):
            sub = f"{where}.{k}" if where else str(k)
            if volatile.search(str(k)):
                skipped.add(str(k))
                continue
            if k not in a or k not in b:
                out.append(f"{sub}: only in {'b' if k not in a else 'a'}")
                continue
            _json_diff(a[k], b[k], sub, out, skipped, volatile)
    elif isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            out.append(f"{where}: {len(a)} items vs {len(b)}")
            return
        for i, (x, y) in enumerate(zip(a, b)):
            _json_diff(x, y, f"{where}[{i}]", out, skipped, volatile)
    elif a != b:
        out.append(f"{where}: {str(a)[:60]!r} vs {str(b)[:60]!r}")


def _metadata_diff(ma: Mapping[Any, Any], mb: Mapping[Any, Any], out: list[str], skipped: set[str],
                   volatile: re.Pattern[str]) -> None:
    """A file's key → text metadata (safetensors' header: str; an Arrow schema's: bytes): each
    value compared as JSON where it is JSON, else as it is."""
    for k in sorted(set(ma) | set(mb)):
        va, vb = ma.get(k), mb.get(k)
        name = k.decode() if isinstance(k, bytes) else k
        try:
            _json_diff(json.loads(va) if va else va, json.loads(vb) if vb else vb, f"metadata.{name}", out, skipped,
                       volatile)
        except ValueError:
            if va != vb:
                out.append(f"metadata.{name} differs")


def _safetensors(a: Path, b: Path, volatile: re.Pattern[str]) -> tuple[list[str], set[str]]:
    from safetensors import safe_open

    out: list[str] = []
    skipped: set[str] = set()
    with safe_open(str(a), "numpy") as fa, safe_open(str(b), "numpy") as fb:
        ka, kb = set(fa.keys()), set(fb.keys())
        out += [f"tensor {k}: only in {'a' if k in ka else 'b'}" for k in sorted(ka ^ kb)]
        for k in sorted(ka & kb):
            x, y = fa.get_tensor(k), fb.get_tensor(k)
            if x.dtype != y.dtype or x.shape != y.shape or x.tobytes() != y.tobytes():
                out.append(f"tensor {k} differs")
        ma, mb = fa.metadata() or {}, fb.metadata() or {}
    _metadata_diff(ma, mb, out, skipped, volatile)
    return out, skipped


def _arrow(a: Path, b: Path, volatile: re.Pattern[str]) -> tuple[list[str], set[str]]:
    import pyarrow as pa

    def read(p: Path) -> Any:
        with pa.memory_map(str(p)) as src:
            return pa.ipc.open_file(src).read_all()

    ta, tb = read(a), read(b)
    out: list[str] = []
    skipped: set[str] = set()
    if not ta.schema.remove_metadata().equals(tb.schema.remove_metadata()):
        out.append("schema differs")
    elif not ta.equals(tb):
        out += [f"column {n} differs" for n in ta.column_names if not ta.column(n).equals(tb.column(n))]
    _metadata_diff(ta.schema.metadata or {}, tb.schema.metadata or {}, out, skipped, volatile)
    return out, skipped


def _table(lines: list[str], sep: str, volatile: re.Pattern[str]) -> tuple[list[str], set[str]]:
    """A CSV/TSV's lines without the columns whose header names a clock reading."""
    if not lines:
        return lines, set()
    head = lines[0].split(sep)
    keep = [i for i, h in enumerate(head) if not volatile.search(h.strip())]
    dropped = {h.strip() for i, h in enumerate(head) if i not in keep}
    return [sep.join(c for i, c in enumerate(x.split(sep)) if i in keep) for x in lines], dropped


def _text(a: Path, b: Path, volatile: re.Pattern[str]) -> tuple[list[str], set[str]]:
    la = [DURATION.sub("<t>", x) for x in a.read_text(errors="replace").splitlines()]
    lb = [DURATION.sub("<t>", x) for x in b.read_text(errors="replace").splitlines()]
    skipped = {"durations"}
    if a.suffix.lower() in (".csv", ".tsv"):
        sep = "," if a.suffix.lower() == ".csv" else "\t"
        (la, da), (lb, db) = _table(la, sep, volatile), _table(lb, sep, volatile)
        skipped |= da | db
    if len(la) != len(lb):
        return [f"{len(la)} lines vs {len(lb)}"], set()
    return [f"line {i + 1}: {x[:70]!r} vs {y[:70]!r}" for i, (x, y) in enumerate(zip(la, lb)) if x != y], skipped


def compare(a: Path, b: Path, volatile: re.Pattern[str]) -> tuple[str, list[str], set[str]]:
    """("identical" | "same_content" | "different", what differs, volatile keys left out)."""
    if a.stat().st_size == b.stat().st_size and _sha(a) == _sha(b):
        return "identical", [], set()
    suffix = a.suffix.lower()
    try:
        if suffix == ".json":
            out: list[str] = []
            skipped: set[str] = set()
            _json_diff(json.loads(a.read_text()), json.loads(b.read_text()), "", out, skipped, volatile)
        elif suffix == ".safetensors":
            out, skipped = _safetensors(a, b, volatile)
        elif suffix == ".arrow":
            out, skipped = _arrow(a, b, volatile)
        elif suffix in (".md", ".txt", ".tsv", ".yaml", ".yml", ".csv", ".log"):
            out, skipped = _text(a, b, volatile)
        else:
            return "different", ["bytes differ"], set()
    except Exception as e:  # a file one side cannot parse is a difference, named
        return "different", [f"unreadable: {type(e).__name__}: {e}"], set()
    return ("different" if out else "same_content"), out, skipped


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("a", type=Path)
    p.add_argument("b", type=Path)
    p.add_argument("--volatile", default=VOLATILE.pattern,
                   help="regex of JSON/metadata keys that hold clock readings or host facts (left out)")
    p.add_argument("--ignore", action="append", default=[], metavar="GLOB",
                   help="relative paths to leave out (repeatable), e.g. 'world/**'")
    args = p.parse_args()
    volatile = re.compile(args.volatile, re.I)

    def files(root: Path) -> set[str]:
        rel = {str(f.relative_to(root)) for f in root.rglob("*") if f.is_file()}
        return {r for r in rel if not any(Path(r).match(g) for g in args.ignore)}

    fa, fb = files(args.a), files(args.b)
    counts = {"identical": 0, "same_content": 0, "different": 0, "only_a": len(fa - fb), "only_b": len(fb - fa)}
    differing: list[str] = []
    left_out: set[str] = set()
    for r in sorted(fa - fb):
        print(f"only in a: {r}")
    for r in sorted(fb - fa):
        print(f"only in b: {r}")
    for r in sorted(fa & fb):
        kind, what, skipped = compare(args.a / r, args.b / r, volatile)
        counts[kind] += 1
        left_out |= skipped
        if kind != "identical":
            print(f"{kind:<12} {r}" + (f": {'; '.join(what[:4])}" + (" …" if len(what) > 4 else "") if what else ""))
        if kind == "different":
            differing.append(r)
    print(f"\n{len(fa & fb)} files in both: {counts['identical']} byte-identical, {counts['same_content']} the same "
          f"but for volatile fields ({', '.join(sorted(left_out)) or '-'}), {counts['different']} different; "
          f"{counts['only_a']} only in a, {counts['only_b']} only in b")
    print(json.dumps({**counts, "differing": differing, "volatile_left_out": sorted(left_out)}))
    return 0 if not (counts["different"] or counts["only_a"] or counts["only_b"]) else 1


if __name__ == "__main__":
    sys.exit(main())
