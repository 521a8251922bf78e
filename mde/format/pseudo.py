"""Pseudo-label generations, Python side: reading one back (the files are written by the Rust
``mde._native.PseudoWriter`` and their cells decoded by the Rust reader; the layout is in
docs/shards.md and ``rust/mde-core/src/shard/codec.rs``). An independent numpy decoder is kept as
the tests' oracle only (tests/pseudo_reference.py), so the codec has one implementation in mde.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["read_pseudo", "read_shard_metadata", "DEPTH_SCALE", "CONFIDENCE_SCALE"]

DEPTH_SCALE = np.float32(256.0)  # a depth cell holds metres·256 (0 = invalid)
CONFIDENCE_SCALE = np.float32(255.0)  # a confidence cell holds round(c·255)


def read_shard_metadata(path: str | Path) -> dict[str, Any]:
    """The ``b"mde"`` metadata of one shard as its JSON object (``{}`` when it has none), each
    key held to its type by :class:`~mde.format.shard_meta.ShardMeta`."""
    from mde.format.rows import open_shard, shard_metadata

    meta = shard_metadata(open_shard(path), path)
    return {} if meta is None else meta.to_dict()


def read_pseudo(gen_dir: str | Path, *, confidence: bool = False) -> dict[str, Any]:
    """``{key: depth H×W float32 metres}`` (or ``{key: (depth, confidence)}``, confidence in
    [0, 1], when ``confidence``) of a generation, every shard listed in its manifest (each held to
    its entry first: size, sha256, rows). A shard without confidences gives none under
    ``confidence`` (the key then maps to ``(depth, None)``)."""
    from mde import _native
    from mde.format import Manifest
    from mde.format.integrity import check_rows, check_shard

    gen_dir = Path(gen_dir)
    out: dict[str, Any] = {}
    for e in Manifest.read(gen_dir).shards:
        path = check_shard(gen_dir, e)
        if confidence:
            rows = _native.read_pseudo(path, confidence=True)
            check_rows(path, e, len(rows))
            for k, d, c in rows:
                out[k] = (d.astype(np.float32) / DEPTH_SCALE, None if c is None else c.astype(np.float32) / CONFIDENCE_SCALE)
        else:
            plain = _native.read_pseudo(path)
            check_rows(path, e, len(plain))
            for k, d in plain:
                out[k] = d.astype(np.float32) / DEPTH_SCALE
    return out
