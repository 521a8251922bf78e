"""The provenance of a ``manifest.json``, typed: :class:`ManifestMeta` mirrors the Rust reader's
``Manifest`` (``rust/mde-core/src/shard/manifest.rs``) field for field, less the shard
bookkeeping (``rows``, ``complete``, ``shards``, ``null_depth_keys``) that
:class:`~mde.format.manifest.Manifest` keeps; a test holds the two field lists equal.

One constructor per kind of manifest says what that kind records, and in which order:

* a prepared split (``mde prepare-kitti``, ``mde prepare-folder``): the writer's source
  (:meth:`ManifestMeta.kitti_source`, :meth:`ManifestMeta.folder_source`), completed per split by
  :meth:`ManifestMeta.prepared_split`;
* a pseudo-label generation (``mde pseudo-label``): :meth:`ManifestMeta.pseudo_generation`;
* synthetic test data (:mod:`mde.data.synth`): :meth:`ManifestMeta.synthetic`.

Manifests are hashed downstream (``source_manifest_sha256``, iterate's done records), so
:meth:`ManifestMeta.to_dict` is exact: the keys of :attr:`ManifestMeta.order` in that order,
each written even when None (a JSON null says "known to be absent", e.g. ``annotated_root``),
an ``extra`` key of the order only when present; anything set outside the order follows it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from mde import __version__
from mde.errors import ShardError

__all__ = ["ManifestMeta", "Plan", "CORE_KEYS", "PSEUDO_LABELS_KIND", "DEPTH_SCALE", "shard_format_version"]

PSEUDO_LABELS_KIND = "pseudo-labels"  # = mde_core::shard::manifest::PSEUDO_LABELS_KIND
DEPTH_SCALE = 256  # depth units per metre in every shard (docs/shards.md)
# The shard bookkeeping that Manifest keeps itself; every other key of a manifest is provenance.
CORE_KEYS = ("rows", "complete", "shards", "null_depth_keys")


def shard_format_version() -> int:
    """The shards' layout version, the Rust core's (``schema_version`` of a manifest,
    ``format_version`` of a shard's metadata): one definition, never a literal here."""
    from mde import _native

    return int(_native.shard_format_version)


@dataclass(kw_only=True)
class Plan:
    """What a complete directory holds, fixed before its first shard (Rust ``Plan``)."""

    rows: int
    n_shards: int
    keys_sha256: str | None = None
    # Python only: a hash of what else the rows depend on (a folder dataset's calibrations);
    # Rust keeps it among the plan's unknown keys.
    inputs_sha256: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_dict(cls, d: Any) -> Plan:
        if not isinstance(d, dict) or not isinstance(d.get("rows"), int) or not isinstance(d.get("n_shards"), int):
            raise ShardError(f"corrupt manifest: plan {str(d)[:80]} has no integer rows and n_shards")
        names = _names(cls)
        return cls(**{k: v for k, v in d.items() if k in names},
                   extra={k: v for k, v in d.items() if k not in names})

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"rows": self.rows, "n_shards": self.n_shards}
        d.update((k, v) for k, v in (("keys_sha256", self.keys_sha256), ("inputs_sha256", self.inputs_sha256))
                 if v is not None)  # None = absent: every mde writer sets keys_sha256
        return {**d, **self.extra}


# Key orders on disk, per kind. A prepared split is HEAD + the writer's source + TAIL.
_PREPARED_HEAD = ("schema_version", "mde_version", "split")
_PREPARED_TAIL = ("depth_source", "gt_kind", "missing_gt_keys", "stored_size", "plan")
_KITTI_SOURCE = ("source_root", "annotated_root", "split_lists", "options")
_FOLDER_SOURCE = ("source_root", "layout", "options", "sequences", "baselines", "calibration", "depth_rows",
                  "depth_precedence")
_PSEUDO = ("schema_version", "mde_version", "split", "kind", "generation", "source_split", "source_dir",
           "source_manifest_sha256", "teacher", "checkpoint_sha256", "teacher_generation", "config_hash",
           "fingerprint", "labeling", "depth_source", "depth_scale", "stored_size", "options", "confidence", "plan")
_SYNTHETIC = ("split",)


@dataclass(kw_only=True)
class ManifestMeta:
    """A manifest's provenance: the Rust ``Manifest``'s fields, in its order, without the shard
    bookkeeping; ``extra`` holds the keys Rust keeps as JSON (split lists, labelling config...)."""

    schema_version: int | None = None
    mde_version: str | None = None
    split: str | None = None
    kind: str | None = None
    depth_source: str | None = None
    depth_scale: int | None = None
    stored_size: list[int] | None = None
    plan: Plan | None = None
    generation: int | None = None
    source_split: str | None = None
    source_dir: str | None = None
    source_manifest_sha256: str | None = None
    teacher: str | None = None
    checkpoint_sha256: str | None = None
    teacher_generation: int | None = None
    config_hash: str | None = None
    fingerprint: str | None = None
    confidence: str | None = None
    source_root: str | None = None
    annotated_root: str | None = None
    options: dict[str, Any] | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    order: tuple[str, ...] = field(default=(), repr=False, compare=False)

    # -- the kinds ----------------------------------------------------------------------------------
    @classmethod
    def kitti_source(cls, *, source_root: str, annotated_root: str | None, split_lists: dict[str, Any],
                     options: dict[str, Any]) -> ManifestMeta:
        """What ``mde prepare-kitti`` records of its input, the same for every split."""
        return cls(source_root=source_root, annotated_root=annotated_root, options=options,
                   extra={"split_lists": split_lists}, order=_KITTI_SOURCE)

    @classmethod
    def folder_source(cls, *, source_root: str, layout: str, options: dict[str, Any], sequences: list[str],
                      baselines: dict[str, float], calibration: dict[str, Any], depth_rows: dict[str, Any],
                      depth_precedence: str) -> ManifestMeta:
        """What ``mde prepare-folder`` records of the sequences one split uses (``baselines``:
        where the stereo and hybrid objectives read a folder dataset's baseline from)."""
        return cls(source_root=source_root, options=options, order=_FOLDER_SOURCE,
                   extra={"layout": layout, "sequences": sequences, "baselines": baselines,
                          "calibration": calibration, "depth_rows": depth_rows, "depth_precedence": depth_precedence})

    def prepared_split(self, *, split: str, depth_source: str, stored_size: tuple[int, int] | None, plan: Plan,
                       gt_kind: str | None = None, missing_gt_keys: list[str] | None = None) -> ManifestMeta:
        """This source's manifest of one prepared split; ``gt_kind`` (test splits: which GT they
        hold) is recorded with ``missing_gt_keys`` (the frames left out for want of it)."""
        extra = dict(self.extra)
        if gt_kind:
            extra.update(gt_kind=gt_kind, missing_gt_keys=list(missing_gt_keys or []))
        return dataclasses.replace(
            self, schema_version=shard_format_version(), mde_version=__version__, split=split,
            depth_source=depth_source, stored_size=list(stored_size) if stored_size else None, plan=plan,
            extra=extra, order=_PREPARED_HEAD + self.order + _PREPARED_TAIL)

    @classmethod
    def pseudo_generation(cls, *, generation: int, source_split: str, source_dir: str, source_manifest_sha256: str,
                          teacher: str, checkpoint_sha256: str, teacher_generation: int | None, config_hash: str,
                          fingerprint: str, labeling: dict[str, Any], stored_size: tuple[int, int],
                          options: dict[str, Any], confidence: str | None, plan: Plan) -> ManifestMeta:
        """A pseudo-label generation: which one, of which split and teacher, labelled how."""
        return cls(
            schema_version=shard_format_version(), mde_version=__version__, split="pseudo", kind=PSEUDO_LABELS_KIND,
            generation=generation, source_split=source_split, source_dir=source_dir,
            source_manifest_sha256=source_manifest_sha256, teacher=teacher, checkpoint_sha256=checkpoint_sha256,
            teacher_generation=teacher_generation, config_hash=config_hash, fingerprint=fingerprint,
            depth_source="pseudo", depth_scale=DEPTH_SCALE, stored_size=list(stored_size), options=options,
            confidence=confidence, plan=plan, extra={"labeling": labeling}, order=_PSEUDO)

    @classmethod
    def synthetic(cls) -> ManifestMeta:
        """Test data of :mod:`mde.data.synth`: only the split's name."""
        return cls(split="synthetic", order=_SYNTHETIC)

    # -- to and from JSON ---------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        names = _names(type(self))
        out: dict[str, Any] = {}
        for k in self.order:
            if k in names:
                out[k] = self._json(k)
            elif k in self.extra:
                out[k] = self.extra[k]
        for k in names:  # set outside the order: after it, in the Rust struct's order
            if k not in out and getattr(self, k) is not None:
                out[k] = self._json(k)
        out.update((k, v) for k, v in self.extra.items() if k not in out)
        return out

    def _json(self, name: str) -> Any:
        v = getattr(self, name)
        return v.to_dict() if isinstance(v, Plan) else v

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ManifestMeta:
        """The provenance keys of a manifest read from disk (the core keys are skipped), in their
        order there. Values are taken as they are, except a plan, which must be one."""
        names = _names(cls)
        known: dict[str, Any] = {k: v for k, v in d.items() if k in names}
        if known.get("plan") is not None:
            known["plan"] = Plan.from_dict(known["plan"])
        return cls(**known, extra={k: v for k, v in d.items() if k not in names and k not in CORE_KEYS},
                   order=tuple(k for k in d if k not in CORE_KEYS))


def _names(cls: type) -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(cls) if f.name not in ("extra", "order"))
