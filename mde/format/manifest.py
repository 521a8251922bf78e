"""``manifest.json``: what a split or pseudo-label directory holds, and the check that it still does.

Three writers share the file: ``mde prepare-kitti`` / ``prepare-folder`` (prepared splits),
``mde pseudo-label`` (generations) and :mod:`mde.data.synth` (test data). They agree on
``shards`` (one entry per Arrow file: ``file``, ``rows``, ``bytes``, ``sha256``, …), ``rows`` and
``complete``; each builds its provenance (options, plan, fingerprint, …) as a typed
:class:`~mde.format.provenance.ManifestMeta`, kept here as JSON in :attr:`Manifest.meta`
(:attr:`Manifest.provenance` types it again), and all write through :meth:`Manifest.write_atomic`.

The bytes of a manifest are hashed downstream (``source_manifest_sha256``, iterate's done
records), so writing is deterministic: ``json.dumps(indent=2)`` with keys in the order the
writer gave them, or, for a manifest read from disk, in the order they were read.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mde.errors import MissingInputError, ShardError
from mde.format.atomic import sha256_file, write_json_atomic
from mde.format.naming import MANIFEST
from mde.format.paths import check_entry_names, leads_out, resolve_entry
from mde.format.provenance import CORE_KEYS, ManifestMeta

__all__ = ["Manifest", "ShardEntry", "ShardCheck", "manifest_path"]


def manifest_path(directory: str | Path) -> Path:
    return Path(directory) / MANIFEST


def _ordered(values: dict[str, Any], order: tuple[str, ...]) -> dict[str, Any]:
    """``values`` with the keys of ``order`` first (as read from disk), then the rest as given."""
    out = {k: values[k] for k in order if k in values}
    out.update((k, v) for k, v in values.items() if k not in out)
    return out


@dataclass(kw_only=True)
class ShardEntry:
    """One ``shards`` entry. Fields are in the order every writer emits them; ``None`` = absent."""

    index: int | None = None  # prepared splits and synthetic data: the shard's number
    file: str
    rank: int | None = None  # pseudo-labels: the rank that wrote it, and its part number there
    part: int | None = None
    rows: int | None = None
    bytes: int | None = None
    sha256: str | None = None
    keys_sha256: str | None = None
    first_key: str | None = None
    null_depth_keys: list[str] | None = None
    extra: dict[str, Any] = field(default_factory=dict)  # keys this version does not know
    key_order: tuple[str, ...] = field(default=(), repr=False, compare=False)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ShardEntry:
        names = {f.name for f in dataclasses.fields(cls)} - {"extra", "key_order"}
        known = {k: v for k, v in d.items() if k in names}
        return cls(**known, extra={k: v for k, v in d.items() if k not in names}, key_order=tuple(d))

    def to_dict(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name not in ("extra", "key_order")}
        d = {k: v for k, v in d.items() if v is not None}
        return _ordered({**d, **self.extra}, self.key_order)

    def check(self, directory: str | Path, *, deep: bool = True) -> ShardCheck:
        """Is the file on disk the one recorded here? (size, and with ``deep`` its sha256).
        A name or symlink leading out of ``directory`` is refused (ShardError, see
        :mod:`mde.format.paths`), never checked."""
        p = resolve_entry(directory, self.file)
        if not p.is_file():
            return ShardCheck(self.file, False, "missing")
        size = p.stat().st_size
        if size != self.bytes:
            return ShardCheck(self.file, False, f"size {size} != manifest {self.bytes}")
        if deep and sha256_file(p) != self.sha256:
            return ShardCheck(self.file, False, "sha256 differs from manifest")
        return ShardCheck(self.file, True)


@dataclass
class ShardCheck:
    file: str
    ok: bool
    problem: str = ""



@dataclass
class Manifest:
    """A ``manifest.json``. ``rows`` / ``complete`` / ``null_depth_keys`` are ``None`` when the
    file does not have them (hand-written or older manifests); every other key is in ``meta``."""

    shards: list[ShardEntry] = field(default_factory=list)
    rows: int | None = None
    complete: bool | None = None
    null_depth_keys: list[str] | None = None
    meta: dict[str, Any] = field(default_factory=dict)
    key_order: tuple[str, ...] = field(default=(), repr=False, compare=False)

    # -- reading and writing ----------------------------------------------------------------------
    @classmethod
    def read(cls, directory: str | Path) -> Manifest:
        """The manifest of a split or generation directory: :class:`MissingInputError` when there
        is none, :class:`ShardError` when it cannot be parsed or an entry breaks the path rule
        (:mod:`mde.format.paths`: plain file names inside the directory, each listed once)."""
        p = manifest_path(directory)
        if leads_out(p.parent, p):
            raise ShardError(f"{p}: a symlink that leads out of {p.parent}; a dataset's files must lie inside "
                             "its directory")
        try:
            text = p.read_bytes().decode("utf-8")
        except FileNotFoundError:
            raise MissingInputError(f"{p}: no manifest (not a prepared split directory?)") from None
        except UnicodeDecodeError as e:
            raise ShardError(f"{p}: corrupt manifest: not UTF-8 text ({e.reason} at byte {e.start})") from None
        try:
            return cls.from_dict(json.loads(text), where=p)
        except (ValueError, RecursionError) as e:  # JSONDecodeError, UnicodeDecodeError, nesting
            raise ShardError(f"{p}: corrupt manifest: {type(e).__name__}: {str(e)[:200]}") from None

    @classmethod
    def from_dict(cls, d: Any, *, where: str | Path = MANIFEST) -> Manifest:
        if not isinstance(d, dict):
            raise ShardError(f"{where}: corrupt manifest: not a JSON object")
        shards = d.get("shards")
        if not isinstance(shards, list) or not all(isinstance(e, dict) and isinstance(e.get("file"), str)
                                                   for e in shards):
            raise ShardError(f"{where}: corrupt manifest: 'shards' is not a list of entries with a 'file'")
        check_entry_names((e["file"] for e in shards), where)  # the path rule (mde.format.paths)
        return cls(
            shards=[ShardEntry.from_dict(e) for e in shards],
            rows=d.get("rows"),
            complete=d.get("complete"),
            null_depth_keys=d.get("null_depth_keys"),
            meta={k: v for k, v in d.items() if k not in CORE_KEYS},
            key_order=tuple(d),
        )

    def to_dict(self) -> dict[str, Any]:
        core: dict[str, Any] = {"rows": self.rows, "complete": self.complete,
                                "shards": [e.to_dict() for e in self.shards],
                                "null_depth_keys": self.null_depth_keys}
        # A new manifest lists its provenance first and the shard bookkeeping last.
        values = {**self.meta, **{k: v for k, v in core.items() if v is not None or k == "shards"}}
        return _ordered(values, self.key_order)

    def write_atomic(self, directory: str | Path) -> Path:
        p = manifest_path(directory)
        write_json_atomic(p, self.to_dict())
        return p

    # -- what it says -------------------------------------------------------------------------------
    def require_complete(self, directory: str | Path) -> Manifest:
        """Refuse a directory whose writer has not finished (a manifest without ``complete`` is an
        older or hand-written one and counts as finished)."""
        if self.complete is False:
            raise ShardError(f"{directory}: incomplete (manifest says complete=false); rerun the command that writes it")
        return self

    def verify(self, directory: str | Path, *, deep: bool = True) -> list[ShardCheck]:
        """One check per shard: present, of the recorded size and (``deep``) sha256."""
        return [e.check(directory, deep=deep) for e in self.shards]

    def total_rows(self) -> int:
        """Rows of the listed shards (what ``rows`` says once the writer finished)."""
        return sum(e.rows or 0 for e in self.shards)

    @property
    def provenance(self) -> ManifestMeta:
        """:attr:`meta` typed (ShardError when its ``plan`` is not one)."""
        return ManifestMeta.from_dict(self.meta)

    @property
    def split(self) -> str | None:
        return self.meta.get("split")

    @property
    def depth_source(self) -> str | None:
        return self.meta.get("depth_source")

    @property
    def stored_size(self) -> tuple[int, int] | None:
        """(H, W) every row is stored at; None when sizes are native (vary by date) or unknown."""
        s = self.meta.get("stored_size")
        return (int(s[0]), int(s[1])) if s else None

    @property
    def fingerprint(self) -> str | None:
        return self.meta.get("fingerprint")

    @property
    def plan(self) -> dict[str, Any] | None:
        return self.meta.get("plan")

    @property
    def options(self) -> dict[str, Any]:
        return self.meta.get("options") or {}
