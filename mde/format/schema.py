"""The prepared-shard schema as pyarrow sees it, taken from the Rust core
(``mde_core::shard::sample_schema``, handed over as an Arrow IPC stream of no batches), so a
Python writer of the layout (the synthetic datasets of tests and benchmarks, mde.data.synth)
cannot drift from the shards ``prepare-kitti`` writes."""

from __future__ import annotations

from functools import cache
from typing import Any

__all__ = ["prepared_schema"]


@cache
def _columns(with_depth: bool) -> Any:
    import pyarrow as pa

    from mde import _native

    return pa.ipc.open_stream(_native.prepared_schema_ipc(depth=with_depth)).schema


def prepared_schema(*, with_depth: bool, metadata: dict[str, str] | None = None) -> Any:
    """The ``pyarrow.Schema`` of a prepared split (``with_depth``: a labelled one) with ``metadata``
    as its schema metadata, in the given order."""
    schema = _columns(with_depth)
    return schema.with_metadata({k.encode(): v.encode() for k, v in (metadata or {}).items()})
