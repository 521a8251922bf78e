"""The on-disk format, Python side: manifests, file names, atomic writes, reading shard rows.

The Arrow files themselves are written by the Rust core (``mde._native``); everything Python
writes or reads about them (``manifest.json``, checksums, names, row decoding) lives here.
Modules: :mod:`~mde.format.atomic` (atomic writes, sha256), :mod:`~mde.format.naming` (file
names, split lookup), :mod:`~mde.format.manifest` (``manifest.json``), :mod:`~mde.format.provenance`
(a manifest's typed provenance, one constructor per kind), :mod:`~mde.format.shard_meta` (a
shard's typed ``b"mde"`` schema metadata, likewise), :mod:`~mde.format.rows`
(decoding and iterating rows), :mod:`~mde.format.schema` (the prepared-shard schema, from Rust),
:mod:`~mde.format.pseudo` (reading pseudo-label generations),
:mod:`~mde.format.inspect` (``mde inspect``), :mod:`~mde.format.checkpoint` (checkpoint files:
safetensors + JSON) and :mod:`~mde.format.ledger` (an iterate run's ``run.json`` and done
markers), each imported on its own, not re-exported here.
"""

from mde.format.atomic import (
                               json_text,
                               read_json_or_empty,
                               remove_stale_temps,
                               sha256_file,
                               write_bytes_atomic,
                               write_json_atomic,
                               write_lines_atomic,
                               write_text_atomic,
)
from mde.format.manifest import Manifest, ShardCheck, ShardEntry, manifest_path
from mde.format.naming import (
                               MANIFEST,
                               PREPARE_STATE,
                               find_split_dir,
                               part_name,
                               pseudo_name,
                               pseudo_prefix,
                               pseudo_world_tag,
)
from mde.format.rows import SplitRows, decode_row, iter_rows

__all__ = [
    "sha256_file", "write_bytes_atomic", "write_text_atomic", "write_json_atomic", "write_lines_atomic", "json_text", "read_json_or_empty",
    "remove_stale_temps",
    "Manifest", "ShardEntry", "ShardCheck", "manifest_path",
    "MANIFEST", "PREPARE_STATE", "part_name", "pseudo_name", "pseudo_prefix", "pseudo_world_tag", "find_split_dir",
    "SplitRows", "decode_row", "iter_rows",
]
