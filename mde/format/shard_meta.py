"""A shard's own metadata, typed: the JSON object under the Arrow schema key ``b"mde"`` of every
shard mde writes (docs/shards.md, *Columns*; docs/training.md, *Pseudo-label shards*).

:class:`ShardMeta` is one frozen dataclass with one constructor per kind of shard, as
:class:`~mde.format.provenance.ManifestMeta` is for manifests:

* a prepared split's shard (``mde prepare-kitti``, ``mde prepare-folder``): :meth:`ShardMeta.prepared`;
* a pseudo-label shard (``mde pseudo-label``): :meth:`ShardMeta.pseudo`;
* the test fixtures of :mod:`mde.data.synth`: :meth:`ShardMeta.synthetic` (a prepared-schema
  shard) and :meth:`ShardMeta.synthetic_pseudo` (a pseudo-label shard).

One class rather than one per kind because the readers do not know the kind before they read
the file (``mde inspect`` describes any shard; evaluation reads the test splits of prepare-kitti,
prepare-folder and the fixtures alike), the kinds share most keys (``format_version``,
``split``, ``depth_source``, ``compression`` ...), and each constructor's keyword-only signature
already makes a writer give every key of its kind. Unlike a manifest, the shard metadata has no
Rust struct to mirror: the Rust writers take the JSON as an opaque string
(``mde_core::shard::schema::MDE_METADATA_KEY``), so this class is its only definition.

:meth:`ShardMeta.to_metadata` is the one place the JSON is built. Shards are hashed downstream
(manifests record each shard's sha256; pseudo-label fingerprints chain over them), so its text
is exact: the keys of :attr:`ShardMeta.order`, each written even when None, with
``sort_keys=True`` for the kinds that always sorted (prepared, pseudo) and in the order given
for the fixtures, which never did. :meth:`ShardMeta.from_schema` is the typed reader: a key of
the wrong type is a :class:`~mde.errors.ShardError` naming the file and the key; keys it does
not know (a newer writer's) are kept in ``extra``, unchecked.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, get_args, get_type_hints

from mde import __version__
from mde.errors import ShardError
from mde.format.provenance import DEPTH_SCALE, PSEUDO_LABELS_KIND, shard_format_version

__all__ = ["ShardMeta", "METADATA_KEY", "MAX_METADATA_BYTES", "KIND_KEYS"]

METADATA_KEY = "mde"  # = mde_core::shard::schema::MDE_METADATA_KEY
# mde's own metadata is under 1 KiB; a hostile file's megabytes are refused before json.loads.
MAX_METADATA_BYTES = 1 << 20

# The keys each kind writes. Prepared and pseudo shards are written with sort_keys=True, so
# these orders only say what is written; the fixtures' orders are their bytes on disk.
_PREPARED = ("format_version", "split", "depth_source", "depth_scale", "compression", "shard_index", "mde_version")
_PSEUDO = ("format_version", "kind", "split", "source_split", "depth_source", "compression", "generation", "model",
           "teacher_generation", "checkpoint_sha256", "config_hash", "fingerprint", "time", "rank", "world_size",
           "depth_scale", "height", "width", "mde_version", "confidence", "part")
_SYNTHETIC = ("split", "format_version")
_SYNTHETIC_PSEUDO = ("format_version", "generation", "height", "width")
KIND_KEYS: dict[str, tuple[str, ...]] = {"prepared": _PREPARED, "pseudo": _PSEUDO, "synthetic": _SYNTHETIC,
                                         "synthetic_pseudo": _SYNTHETIC_PSEUDO}


@dataclass(frozen=True, kw_only=True)
class ShardMeta:
    """The ``b"mde"`` metadata of one shard: every key any kind writes (None: not written, or
    written as null where the kind's order names it); ``extra`` holds keys read that no kind
    writes. ``order`` and ``sort_keys`` say how :meth:`to_metadata` lays the JSON out."""

    format_version: int | None = None
    split: str | None = None
    kind: str | None = None  # "pseudo-labels" in pseudo-label shards (as their manifest's kind)
    source_split: str | None = None
    depth_source: str | None = None
    depth_scale: int | None = None
    compression: str | None = None
    shard_index: int | None = None  # prepared: the shard's index in its split
    part: int | None = None  # pseudo: the shard's index among its rank's shards
    generation: int | None = None
    model: str | None = None
    teacher_generation: int | None = None
    checkpoint_sha256: str | None = None
    config_hash: str | None = None
    fingerprint: str | None = None
    time: int | None = None
    rank: int | None = None
    world_size: int | None = None
    height: int | None = None
    width: int | None = None
    confidence: str | None = None
    mde_version: str | None = None
    extra: Mapping[str, Any] = field(default_factory=dict)
    order: tuple[str, ...] = field(default=(), repr=False, compare=False)
    sort_keys: bool = field(default=False, repr=False, compare=False)

    # -- the kinds ----------------------------------------------------------------------------------
    @classmethod
    def prepared(cls, *, split: str, depth_source: str, compression: str, shard_index: int) -> ShardMeta:
        """Shard ``shard_index`` of a prepared split (``depth_source`` ``none``: no depth column)."""
        return cls(format_version=shard_format_version(), split=split, depth_source=depth_source,
                   depth_scale=DEPTH_SCALE, compression=compression, shard_index=shard_index,
                   mde_version=__version__, order=_PREPARED, sort_keys=True)

    @classmethod
    def pseudo(cls, *, source_split: str, compression: str, generation: int, model: str, teacher_generation: int,
               checkpoint_sha256: str, config_hash: str, fingerprint: str, time: int, rank: int, world_size: int,
               height: int, width: int, confidence: str | None, part: int) -> ShardMeta:
        """Shard ``part`` of rank ``rank`` of a pseudo-label generation: which teacher labelled
        it, when, at which stored size, with which confidence formula (None: no such column)."""
        return cls(format_version=shard_format_version(), kind=PSEUDO_LABELS_KIND, split="pseudo",
                   source_split=source_split, depth_source="pseudo", compression=compression,
                   generation=generation, model=model, teacher_generation=teacher_generation,
                   checkpoint_sha256=checkpoint_sha256, config_hash=config_hash, fingerprint=fingerprint, time=time,
                   rank=rank, world_size=world_size, depth_scale=DEPTH_SCALE, height=height, width=width,
                   mde_version=__version__, confidence=confidence, part=part, order=_PSEUDO, sort_keys=True)

    def for_part(self, part: int) -> ShardMeta:
        """The same pseudo-label metadata for another of the rank's shards."""
        return dataclasses.replace(self, part=part)

    @classmethod
    def synthetic(cls) -> ShardMeta:
        """A shard of :func:`mde.data.synth.write_split`: the split's name and the layout version."""
        return cls(split="synthetic", format_version=shard_format_version(), order=_SYNTHETIC)

    @classmethod
    def synthetic_pseudo(cls, *, height: int, width: int) -> ShardMeta:
        """A shard of :func:`mde.data.synth.write_pseudo_split`: generation 1 at ``height`` × ``width``."""
        return cls(format_version=shard_format_version(), generation=1, height=height, width=width,
                   order=_SYNTHETIC_PSEUDO)

    # -- writing ------------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """The JSON object: the keys of ``order`` (None as null), then fields set outside it (in
        field order), then the ``extra`` keys not yet written."""
        out: dict[str, Any] = {}
        for k in self.order:
            if k in _TYPES:
                out[k] = getattr(self, k)
            elif k in self.extra:
                out[k] = self.extra[k]
        for k in _TYPES:
            if k not in out and getattr(self, k) is not None:
                out[k] = getattr(self, k)
        out.update((k, v) for k, v in self.extra.items() if k not in out)
        return out

    def to_metadata(self) -> dict[str, str]:
        """The schema-metadata mapping a Rust writer takes: ``{"mde": <JSON>}``."""
        return {METADATA_KEY: json.dumps(self.to_dict(), sort_keys=self.sort_keys)}

    # -- reading ------------------------------------------------------------------------------------
    @classmethod
    def from_schema(cls, metadata: Mapping[bytes, bytes] | None, path: str | Path) -> ShardMeta | None:
        """The metadata of the shard at ``path`` from its Arrow schema metadata, or None when it
        has no ``b"mde"`` key."""
        raw = (metadata or {}).get(METADATA_KEY.encode())
        return None if raw is None else cls.parse(raw, path)

    @classmethod
    def parse(cls, raw: str | bytes, path: str | Path) -> ShardMeta:
        """The JSON text of a ``b"mde"`` entry. The result writes the same text back
        (``order`` is the file's key order)."""
        if len(raw) > MAX_METADATA_BYTES:
            raise ShardError(f"{path}: b'mde' schema metadata is {len(raw)} bytes (mde writes under 1 KiB)")
        try:
            d = json.loads(raw)
        except (ValueError, RecursionError) as exc:  # UnicodeDecodeError is a ValueError
            raise ShardError(f"{path}: b'mde' schema metadata is not JSON ({_short(exc, 120)})") from None
        if not isinstance(d, dict):
            raise ShardError(f"{path}: b'mde' schema metadata is not a JSON object")
        return cls.from_dict(d, path)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], path: str | Path) -> ShardMeta:
        """A decoded ``b"mde"`` object, each known key checked against its field's type."""
        known: dict[str, Any] = {}
        for k, v in d.items():
            want = _TYPES.get(k)
            if want is None:
                continue
            # bool is an int subclass, but a JSON true is no version, index or size
            if v is not None and (not isinstance(v, want) or isinstance(v, bool)):
                noun = "an integer" if want is int else "a string"
                raise ShardError(f"{path}: b'mde' schema metadata key {k!r} is {_short(v, 40)}, not {noun}")
            known[k] = v
        return cls(**known, extra={k: v for k, v in d.items() if k not in _TYPES}, order=tuple(d))


def _short(v: Any, n: int) -> str:
    """``repr(v)`` cut to ``n`` characters: a hostile value stays a short message."""
    r = repr(v) if not isinstance(v, BaseException) else str(v)
    return r if len(r) <= n else r[: n - 3] + "..."


def _field_types() -> dict[str, type]:
    """Each data field's type (``int | None`` → int), in field order."""
    hints = get_type_hints(ShardMeta)
    out: dict[str, type] = {}
    for f in dataclasses.fields(ShardMeta):
        if f.name in ("extra", "order", "sort_keys"):
            continue
        (t,) = [a for a in get_args(hints[f.name]) if a is not type(None)]
        out[f.name] = t
    return out


_TYPES = _field_types()
