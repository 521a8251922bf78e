"""Typed manifest provenance (mde.format.provenance): the Python dataclasses mirror the Rust
reader's structs, and every kind of manifest is written byte for byte as before it was typed
(the references below are the hand-written dicts the writers used to build)."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import pytest
from folder_world import make_world
from test_prepare import cfg_for
from test_prepare_folder import cfg as folder_cfg

from mde import __version__, _native
from mde.errors import ShardError
from mde.format import Manifest, ShardEntry, json_text, manifest_path
from mde.format.provenance import CORE_KEYS, ManifestMeta, Plan, shard_format_version
from mde.format.splitwriter import keys_hash

RUST = Path(__file__).resolve().parents[1] / "rust" / "mde-core" / "src" / "shard" / "manifest.rs"


def rust_fields(struct: str) -> list[str]:
    """The field names of ``pub struct <struct> { ... }`` in the Rust reader, in order."""
    m = re.search(rf"pub struct {struct} \{{(.*?)\n\}}", RUST.read_text(), re.S)
    assert m, f"no pub struct {struct} in {RUST}"
    return re.findall(r"^\s*pub (\w+):", m.group(1), re.M)


def py_fields(cls: type, *, skip: tuple[str, ...] = ()) -> list[str]:
    return [f.name for f in dataclasses.fields(cls) if f.name not in skip]


def test_manifest_meta_mirrors_the_rust_struct():
    rust = rust_fields("Manifest")
    assert "schema_version" in rust and "extra" in rust and len(rust) >= 25  # the parse found the struct
    py = py_fields(ManifestMeta, skip=("order",))
    assert sorted(py + list(CORE_KEYS)) == sorted(rust), "a field added to one side only"
    # and in the same order (the core keys are Manifest's, not ManifestMeta's)
    assert py == [f for f in rust if f not in CORE_KEYS]


def test_plan_and_shard_entry_mirror_the_rust_structs():
    # inputs_sha256 is Python's (prepare-folder); Rust keeps it among a plan's unknown keys
    assert sorted(py_fields(Plan, skip=("inputs_sha256", "extra"))) == sorted(rust_fields("Plan"))
    assert sorted(py_fields(ShardEntry, skip=("key_order",))) == sorted(rust_fields("ShardEntry"))


def test_rust_field_parse_sees_a_field_added_to_one_side(tmp_path):
    text = RUST.read_text().replace("    pub annotated_root: Option<String>,\n",
                                    "    pub annotated_root: Option<String>,\n    pub new_field: Option<u32>,\n")
    m = re.search(r"pub struct Manifest \{(.*?)\n\}", text, re.S)
    assert m and "new_field" in re.findall(r"^\s*pub (\w+):", m.group(1), re.M)


def test_no_literal_format_version():
    """The shards' layout version comes from the Rust core in every manifest and shard writer."""
    assert shard_format_version() == _native.shard_format_version
    repo = Path(__file__).resolve().parents[1]
    for rel in ("mde/kitti/prepare.py", "mde/folder/prepare.py", "mde/pseudo/label.py", "mde/data/synth.py",
                "mde/format/splitwriter.py", "mde/format/provenance.py", "mde/format/shard_meta.py",
                "tools/bench_prepare_scale.py"):
        assert not re.search(r"[\"'](format|schema)_version[\"']\s*:\s*\d", (repo / rel).read_text()), rel


def test_round_trip_keeps_order_values_and_extras():
    d = {"schema_version": 1, "split": "x", "zeta": [1], "plan": {"rows": 3, "n_shards": 1, "keys_sha256": "k",
                                                                  "later": True},
         "annotated_root": None, "rows": 3, "shards": []}
    meta = ManifestMeta.from_dict(d)
    assert meta.plan == Plan(rows=3, n_shards=1, keys_sha256="k", extra={"later": True})
    assert meta.extra == {"zeta": [1]} and meta.annotated_root is None
    assert list(meta.to_dict().items()) == [(k, v) for k, v in d.items() if k not in CORE_KEYS]
    # a field set outside the order follows it; a None outside the order is absent
    meta.kind = "k"
    assert list(meta.to_dict())[-1] == "kind" and "teacher" not in meta.to_dict()
    with pytest.raises(ShardError, match="plan"):
        ManifestMeta.from_dict({"plan": [1, 2]})


# --- byte identity: the writers' output equals the dicts they built by hand before -----------------


def _old_prepared(man: dict, source: dict, *, split: str, depth: str, size, keys: list[str], n_shards: int,
                  gt_kind=None, missing=(), inputs_sha256=None) -> dict:
    """splitwriter.new_manifest as it was (the manifest's provenance), plus its shard bookkeeping."""
    meta = {
        "schema_version": 1, "mde_version": __version__, "split": split, **source, "depth_source": depth,
        **({"gt_kind": gt_kind, "missing_gt_keys": list(missing)} if gt_kind else {}),
        "stored_size": list(size) if size else None,
        "plan": {"rows": len(keys), "n_shards": n_shards, "keys_sha256": keys_hash(keys),
                 **({"inputs_sha256": inputs_sha256} if inputs_sha256 else {})},
    }
    return {**meta, **{k: man[k] for k in CORE_KEYS if k in man}}


def _lines(d: Path, split: str) -> list[str]:
    return (d / "lists" / f"{split}.txt").read_text().splitlines()


def test_prepare_kitti_manifests_are_unchanged(synthetic_world, tmp_path):
    from mde.kitti.prepare import prepare

    out = tmp_path / "out"
    cfg = cfg_for(synthetic_world, out)
    prepare(cfg)
    state = json.loads((out / "prepare.json").read_text())
    source = {"source_root": str(synthetic_world), "annotated_root": str(synthetic_world / "data_depth_annotated"),
              "split_lists": {"train": state["train_split"], "test": state["test_split"]},
              "options": cfg.fingerprint_options()}
    seen = 0
    for d in sorted(p.parent for p in out.glob("*/manifest.json")):
        text = manifest_path(d).read_text()
        man = json.loads(text)
        keys = _lines(out, d.name)
        want = _old_prepared(man, source, split=d.name, depth=man["depth_source"], size=man["stored_size"], keys=keys,
                             n_shards=len(man["shards"]), gt_kind=man.get("gt_kind"),
                             missing=man.get("missing_gt_keys", ()))
        assert text == json_text(want), d.name
        assert Manifest.read(d).provenance.to_dict() == {k: v for k, v in want.items() if k not in CORE_KEYS}
        seen += 1
    assert seen >= 3
    assert list(json.loads(manifest_path(out / "test").read_text()))[:8] == [
        "schema_version", "mde_version", "split", "source_root", "annotated_root", "split_lists", "options",
        "depth_source"]


def test_prepare_folder_manifests_are_unchanged(tmp_path):
    from mde.folder.layout import scan_root
    from mde.folder.prepare import LAYOUT, prepare_folder

    root = make_world(tmp_path / "root")
    out = tmp_path / "out"
    c = folder_cfg(root, out, test_sequences=["seq_c"], labeled_ratio="1:1")
    prepare_folder(c)
    seqs = {s.name: s for s in scan_root(root)}
    for d in sorted(p.parent for p in out.glob("*/manifest.json")):
        text = manifest_path(d).read_text()
        man = json.loads(text)
        used = man["sequences"]
        source = {
            "source_root": str(root), "layout": LAYOUT, "options": c.fingerprint_options(), "sequences": used,
            "baselines": {n: seqs[n].calib.baseline for n in used if seqs[n].calib.baseline is not None},
            "calibration": {n: seqs[n].calib.as_json() for n in used},
            "depth_rows": man["depth_rows"], "depth_precedence": "depth/ over lidar/ where both exist",
        }
        want = _old_prepared(man, source, split=d.name, depth=man["depth_source"], size=man["stored_size"],
                             keys=_lines(out, d.name), n_shards=len(man["shards"]), gt_kind=man.get("gt_kind"),
                             missing=man.get("missing_gt_keys", ()), inputs_sha256=man["plan"]["inputs_sha256"])
        assert text == json_text(want), d.name


def test_pseudo_generation_provenance_is_unchanged():
    """pseudo/label.py's provenance dict as it was, against the typed constructor."""
    v = dict(generation=2, source_split="unlabeled", source_dir="/d/unlabeled", source_manifest_sha256="a" * 64,
             teacher="/r/gen1/checkpoint.safetensors", checkpoint_sha256="b" * 64, teacher_generation=1,
             config_hash="c" * 64, fingerprint="f" * 64,
             labeling={"split_keys_sha256": "k", "input_size": [32, 64], "confidence": False, "depth_scale": 256},
             stored_size=(32, 64), options={"compression": "zstd", "shard_rows": 8, "world_size": 1})
    for confidence in (None, "clip(1 - 4*|d - flip(f(flip(x)))| / d, 0, 1)"):
        old = {
            "schema_version": 1, "mde_version": __version__, "split": "pseudo", "kind": "pseudo-labels",
            "generation": 2, "source_split": "unlabeled", "source_dir": "/d/unlabeled",
            "source_manifest_sha256": "a" * 64, "teacher": "/r/gen1/checkpoint.safetensors",
            "checkpoint_sha256": "b" * 64, "teacher_generation": 1, "config_hash": "c" * 64, "fingerprint": "f" * 64,
            "labeling": v["labeling"], "depth_source": "pseudo", "depth_scale": 256, "stored_size": [32, 64],
            "options": v["options"], "confidence": confidence,
            "plan": {"rows": 24, "n_shards": 3, "keys_sha256": "k"},
        }
        new = ManifestMeta.pseudo_generation(**v, confidence=confidence,  # type: ignore[arg-type]
                                             plan=Plan(rows=24, n_shards=3, keys_sha256="k"))
        assert json_text(new.to_dict()) == json_text(old)
        entries = [ShardEntry(file="pseudo-00000-of-00001-00000.arrow", rank=0, part=0, rows=24, bytes=10,
                              sha256="s", keys_sha256="k", first_key="x")]
        a = Manifest(shards=entries, rows=24, complete=True, null_depth_keys=[], meta=new.to_dict()).to_dict()
        b = Manifest(shards=entries, rows=24, complete=True, null_depth_keys=[], meta=old).to_dict()
        assert json_text(a) == json_text(b)


def test_synthetic_manifest_is_unchanged(tmp_path):
    from mde.data.synth import write_split
    from mde.format import sha256_file

    write_split(tmp_path, 5, 4, 8, shard_rows=4)
    shards = [{"index": i, "file": f"part-{i:05d}.arrow", "rows": r, "bytes": (tmp_path / f"part-{i:05d}.arrow")
               .stat().st_size, "sha256": sha256_file(tmp_path / f"part-{i:05d}.arrow")} for i, r in ((0, 4), (1, 1))]
    assert manifest_path(tmp_path).read_text() == json_text({"split": "synthetic", "rows": 5, "complete": True,
                                                             "shards": shards})
