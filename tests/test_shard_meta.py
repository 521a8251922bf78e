"""Typed shard metadata (mde.format.shard_meta): every writer's ``b"mde"`` JSON is the text it
was before it was typed (the oracles below are the literal dicts the writers built by hand), the
typed reader refuses a key of the wrong type naming the file and the key, and every key a reader
looks up is a field some kind writes."""

from __future__ import annotations

import ast
import dataclasses
import json
import re
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from folder_world import make_world
from test_prepare import cfg_for
from test_prepare_folder import cfg as folder_cfg
from test_train import _pseudo, _train, tiny_cfg

from mde import __version__
from mde.errors import InputError, ShardError
from mde.format import manifest_path
from mde.format.provenance import shard_format_version
from mde.format.shard_meta import KIND_KEYS, MAX_METADATA_BYTES, ShardMeta

ROOT = Path(__file__).resolve().parents[1]
V = shard_format_version()
CONFIDENCE = "clip(1 - 4*|d - flip(f(flip(x)))| / d, 0, 1)"


def _text(meta: ShardMeta) -> str:
    md = meta.to_metadata()
    assert list(md) == ["mde"]
    return md["mde"]


def _schema_text(path: Path) -> str:
    return pa.ipc.open_file(str(path)).schema.metadata[b"mde"].decode()


# --- byte identity, kind by kind: the old literal dict against the class ----------------------------


def _old_prepared(split: str, depth: str, compression: str, i: int) -> str:
    """splitwriter.write_splits's dict as it was."""
    return json.dumps({"format_version": V, "split": split, "depth_source": depth, "depth_scale": 256,
                       "compression": compression, "shard_index": i, "mde_version": __version__}, sort_keys=True)


def _old_pseudo(part: int, confidence: str | None, **v) -> str:
    """pseudo/label.py's ``meta_base`` plus ``part`` as it was."""
    meta_base = {
        "format_version": V, "kind": "pseudo-labels", "split": "pseudo", "source_split": v["source_split"],
        "depth_source": "pseudo", "compression": v["compression"],
        "generation": v["generation"], "model": v["model"], "teacher_generation": v["teacher_generation"],
        "checkpoint_sha256": v["checkpoint_sha256"], "config_hash": v["config_hash"],
        "fingerprint": v["fingerprint"], "time": v["time"], "rank": v["rank"], "world_size": v["world_size"],
        "depth_scale": 256, "height": v["height"], "width": v["width"],
        "mde_version": __version__, "confidence": confidence,
    }
    return json.dumps(dict(meta_base, part=part), sort_keys=True)


@pytest.mark.parametrize("split,depth,compression,i", [
    ("labeled", "camera_z", "zstd", 0), ("unlabeled", "none", "lz4", 3), ("test", "velodyne_velo_x", "none", 12),
    ("test-annotated", "annotated", "zstd", 1)])
def test_prepared_shard_text_is_unchanged(split, depth, compression, i):
    new = ShardMeta.prepared(split=split, depth_source=depth, compression=compression, shard_index=i)
    assert _text(new) == _old_prepared(split, depth, compression, i)


@pytest.mark.parametrize("confidence", [None, CONFIDENCE])
def test_pseudo_shard_text_is_unchanged(confidence):
    v = dict(source_split="unlabeled", compression="zstd", generation=2, model="effnet-b0 (checkpoint.safetensors)",
             teacher_generation=1, checkpoint_sha256="b" * 64, config_hash="c" * 64, fingerprint="f" * 64,
             time=1700000000, rank=1, world_size=2, height=32, width=64)
    base = ShardMeta.pseudo(**v, confidence=confidence, part=0)  # type: ignore[arg-type]
    for part in (0, 1, 7):
        assert _text(base.for_part(part)) == _old_pseudo(part, confidence, **v)


def test_synthetic_shard_texts_are_unchanged():
    # the fixtures never sorted their keys: "split" stays first
    assert _text(ShardMeta.synthetic()) == json.dumps({"split": "synthetic", "format_version": V})
    assert _text(ShardMeta.synthetic()).startswith('{"split": ')
    assert _text(ShardMeta.synthetic_pseudo(height=4, width=8)) == json.dumps(
        {"format_version": V, "generation": 1, "height": 4, "width": 8})


# --- byte identity through the writers themselves ---------------------------------------------------


def test_synthetic_writers_write_the_old_text(tmp_path):
    from mde.data.synth import write_pseudo_split, write_split

    write_split(tmp_path / "s", 5, 4, 8, shard_rows=4)
    for f in sorted((tmp_path / "s").glob("part-*.arrow")):
        assert _schema_text(f) == json.dumps({"split": "synthetic", "format_version": V})
    zs = tmp_path / "z"
    write_split(zs, 2, 4, 8, cell_zstd=True)
    md = pa.ipc.open_file(str(zs / "part-00000.arrow")).schema.metadata
    assert md[b"mde"].decode() == json.dumps({"split": "synthetic", "format_version": V})
    assert md[b"image_encoding"] == b"zstd" and md[b"depth_encoding"] == b"raw_zstd"
    paths = write_pseudo_split(tmp_path / "p", ["a", "b", "c"], np.ones((3, 4, 8), np.float32), shard_rows=2)
    for f in paths:
        assert _schema_text(f) == json.dumps({"format_version": V, "generation": 1, "height": 4, "width": 8})


def _prepared_shards_with_the_old_text(out, compression: str) -> int:
    """Every shard of the prepared dataset ``out`` against the writers' old literal metadata."""
    seen = 0
    for d in sorted(p.parent for p in out.glob("*/manifest.json")):
        man = json.loads(manifest_path(d).read_text())
        for e in man["shards"]:
            assert _schema_text(d / e["file"]) == _old_prepared(d.name, man["depth_source"], compression, e["index"])
            seen += 1
    return seen


def test_prepare_kitti_shards_write_the_old_text(synthetic_world, tmp_path):
    from mde.kitti.prepare import prepare

    out = tmp_path / "out"
    prepare(cfg_for(synthetic_world, out, workers=1, compression="lz4"))
    assert _prepared_shards_with_the_old_text(out, "lz4") >= 4


def test_prepare_folder_shards_write_the_old_text(tmp_path):
    from mde.folder.prepare import prepare_folder

    root = make_world(tmp_path / "root")
    out = tmp_path / "out"
    prepare_folder(folder_cfg(root, out, test_sequences=["seq_c"], labeled_ratio="1:1"))
    assert _prepared_shards_with_the_old_text(out, "zstd") >= 3


@pytest.fixture(scope="module")
def teacher(tiny_data, tmp_path_factory) -> Path:
    """test_train's tiny teacher (the same config), trained once for this module."""
    return _train(tiny_cfg(), tiny_data, tmp_path_factory.mktemp("teacher"), name="Teacher").checkpoint


def test_pseudo_label_shards_write_the_old_text(teacher, tiny_data, tmp_path, monkeypatch):
    """mde pseudo-label end to end (world 1, two shards, flip confidence): each shard's text is the
    old dict's, built from the job's inputs."""
    from mde.format import sha256_file
    from mde.predictor import load_checkpoint
    from mde.pseudo.confidence import CONFIDENCE_FORMULA

    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")
    out = tmp_path / "gen1"
    _pseudo(teacher, tiny_data, out, confidence=True, shard_rows=16)
    man = json.loads(manifest_path(out).read_text())
    assert len(man["shards"]) == 2
    for e in man["shards"]:
        text = _schema_text(out / e["file"])
        model = json.loads(text)["model"]  # the teacher's architecture name, then its file
        assert model.endswith(f" ({teacher.name})")
        want = _old_pseudo(e["part"], CONFIDENCE_FORMULA, source_split="unlabeled", compression="zstd",
                           generation=1, model=model, teacher_generation=0, checkpoint_sha256=sha256_file(teacher),
                           config_hash=str(load_checkpoint(teacher).get("config_hash", "")),
                           fingerprint=man["fingerprint"], time=1700000000, rank=0, world_size=1, height=32, width=64)
        assert text == want, e["file"]


# --- the typed reader -------------------------------------------------------------------------------


@pytest.mark.parametrize("meta", [
    ShardMeta.prepared(split="val", depth_source="camera_z", compression="zstd", shard_index=2),
    ShardMeta.pseudo(source_split="unlabeled", compression="lz4", generation=1, model="m", teacher_generation=0,
                     checkpoint_sha256="s", config_hash="", fingerprint="f", time=0, rank=0, world_size=1,
                     height=2, width=3, confidence=None, part=4),
    ShardMeta.synthetic(), ShardMeta.synthetic_pseudo(height=4, width=8)])
def test_parse_reads_back_every_kind_and_writes_the_same_text(meta):
    text = _text(meta)
    back = ShardMeta.parse(text.encode(), "x.arrow")
    assert back == meta and _text(back) == text
    assert ShardMeta.from_schema({b"mde": text.encode(), b"depth_encoding": b"raw"}, "x.arrow") == meta
    assert ShardMeta.from_schema({b"other": b"1"}, "x.arrow") is None and ShardMeta.from_schema(None, "x") is None


def test_parse_keeps_unknown_keys_and_nulls():
    text = json.dumps({"format_version": 1, "later": {"a": [1]}, "split": None, "depth_source": "annotated"})
    meta = ShardMeta.parse(text, "x.arrow")
    assert meta.extra == {"later": {"a": [1]}} and meta.split is None and meta.format_version == 1
    assert list(meta.to_dict()) == ["format_version", "later", "split", "depth_source"] and _text(meta) == text


@pytest.mark.parametrize("bad,key", [
    ({"format_version": "1"}, "format_version"), ({"format_version": True}, "format_version"),
    ({"format_version": 1.0}, "format_version"), ({"shard_index": [0]}, "shard_index"),
    ({"split": 5}, "split"), ({"depth_source": {"a": 1}}, "depth_source"), ({"height": "4"}, "height"),
    ({"compression": 7}, "compression"), ({"model": ["x" * 100_000]}, "model")])
def test_a_wrong_type_names_the_file_and_the_key(bad, key):
    with pytest.raises(ShardError) as e:
        ShardMeta.parse(json.dumps(bad), "/d/part-00000.arrow")
    msg = str(e.value)
    assert msg.startswith("/d/part-00000.arrow: ") and repr(key) in msg and len(msg) < 200


@pytest.mark.parametrize("raw,what", [
    (b"{not json", "not JSON"), (b"\xff\xfe", "not JSON"), (b"[1, 2]", "not a JSON object"), (b"7", "not a JSON object"),
    (b"[" * 100_000 + b"]" * 100_000, "not JSON"),
    (json.dumps({"x": "y" * MAX_METADATA_BYTES}).encode(), "bytes")])
def test_hostile_text_is_a_short_shard_error(raw, what):
    with pytest.raises(ShardError, match=what) as e:
        ShardMeta.parse(raw, "f.arrow")
    assert str(e.value).startswith("f.arrow: ") and len(str(e.value)) < 300


def _shard(path: Path, meta_text: str) -> Path:
    meta = {"format_version": 1, "split": "test", "depth_source": "annotated"}
    schema = pa.schema([("key", pa.utf8()), ("height", pa.int32()), ("width", pa.int32()), ("image", pa.binary()),
                        ("depth", pa.binary())], metadata={b"mde": (meta_text or json.dumps(meta)).encode()})
    path.parent.mkdir(parents=True, exist_ok=True)
    cols = {"key": ["2011_09_26/2011_09_26_drive_0001_sync 0000000000 l"], "height": [2], "width": [2],
            "image": [bytes(12)], "depth": [bytes(8)]}
    with pa.OSFile(str(path), "wb") as sink, pa.ipc.new_file(sink, schema) as w:
        w.write_table(pa.table(cols, schema=schema))
    return path


def test_readers_refuse_a_wrong_type(tmp_path):
    from mde.format.inspect import describe_shard
    from mde.format.pseudo import read_shard_metadata

    good = _shard(tmp_path / "good.arrow", "")
    assert read_shard_metadata(good) == {"format_version": 1, "split": "test", "depth_source": "annotated"}
    lines = describe_shard(good)
    assert "compression: unknown, split: test, depth: annotated, format v1" in lines[1]
    bad = _shard(tmp_path / "bad.arrow", json.dumps({"format_version": 1, "split": "test", "depth_source": 3}))
    with pytest.raises(ShardError, match=r"bad\.arrow.*'depth_source'"):
        read_shard_metadata(bad)
    # inspect still describes the file, and says why its metadata was not used
    lines = describe_shard(bad)
    assert "split: ?" in lines[1] and "metadata not read" in lines[2] and "'depth_source'" in lines[2]


def test_evaluation_refuses_a_wrong_type(tmp_path):
    from mde.format import Manifest, ShardEntry, sha256_file
    from mde.scoring.testset import read_test_info

    split = tmp_path / "data" / "test"
    f = _shard(split / "part-00000.arrow", json.dumps({"format_version": "1", "split": "test",
                                                       "depth_source": "annotated"}))
    Manifest(shards=[ShardEntry(index=0, file=f.name, rows=1, bytes=f.stat().st_size, sha256=sha256_file(f))],
             rows=1, complete=True).write_atomic(split)
    with pytest.raises(ShardError, match=r"part-00000\.arrow.*'format_version'") as e:
        read_test_info(tmp_path / "data")
    assert isinstance(e.value, InputError) and e.value.exit_code == 2


# --- readers and writer cannot drift ------------------------------------------------------------------

_SOURCES = {"shard_metadata", "read_shard_metadata", "from_schema", "parse", "from_dict", "ShardMeta"}
_METHODS = {n for n, v in vars(ShardMeta).items() if callable(v) or isinstance(v, (classmethod, staticmethod))}
_FIELDS = {f.name for f in dataclasses.fields(ShardMeta)}


def reader_lookups(source: str) -> set[str]:
    """Every key a module looks up on shard metadata: ``m.attr``, ``m.get("k")`` and ``m["k"]`` on
    each name bound to what a shard-metadata reader returns (a call of :data:`_SOURCES`, or of a
    function of the module annotated to return ShardMeta)."""
    tree = ast.parse(source)
    sources = set(_SOURCES) | {f.name for f in ast.walk(tree) if isinstance(f, ast.FunctionDef)
                               and f.returns is not None and "ShardMeta" in ast.unparse(f.returns)}

    def called(node: ast.AST) -> bool:
        for c in ast.walk(node):
            if isinstance(c, ast.Call):
                fn = c.func
                if (isinstance(fn, ast.Name) and fn.id in sources) or (isinstance(fn, ast.Attribute)
                                                                       and fn.attr in sources):
                    return True
        return False

    names = {t.id for a in ast.walk(tree) if isinstance(a, ast.Assign) and called(a.value)
             for target in a.targets for t in ast.walk(target) if isinstance(t, ast.Name)}
    keys: set[str] = set()
    gets = set()  # m.get("k") on a dict of read_shard_metadata: the key is "k", not "get"
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "get" \
                and isinstance(node.func.value, ast.Name) and node.func.value.id in names and node.args \
                and isinstance(node.args[0], ast.Constant):
            keys.add(str(node.args[0].value))
            gets.add(id(node.func))
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in names \
                and id(node) not in gets:
            keys.add(node.attr)
        if isinstance(node, ast.Subscript) and isinstance(node.value, ast.Name) and node.value.id in names \
                and isinstance(node.slice, ast.Constant):
            keys.add(str(node.slice.value))
    return keys - _METHODS


def _reader_modules() -> list[Path]:
    """Every module of mde/ and tools/ that reads shard metadata (found, not listed: a new reader is
    covered without touching this test)."""
    pat = re.compile(r"\b(shard_metadata|read_shard_metadata)\(|ShardMeta\.(from_schema|parse|from_dict)\(")
    found = [p for d in ("mde", "tools") for p in sorted((ROOT / d).rglob("*.py"))
             if p.name != "shard_meta.py" and pat.search(p.read_text())]
    return found


def test_every_key_a_reader_looks_up_is_a_field_a_writer_writes():
    mods = _reader_modules()
    rel = {str(p.relative_to(ROOT)) for p in mods}
    assert {"mde/format/inspect.py", "mde/scoring/testset.py", "mde/format/rows.py", "mde/format/pseudo.py"} <= rel
    written = set().union(*KIND_KEYS.values())
    looked_up: dict[str, set[str]] = {str(p.relative_to(ROOT)): reader_lookups(p.read_text()) for p in mods}
    every = set().union(*looked_up.values())
    assert {"format_version", "depth_source", "split", "compression"} <= every  # the scan sees the lookups
    for mod, keys in looked_up.items():
        assert keys <= _FIELDS - {"extra", "order", "sort_keys"}, (mod, keys - _FIELDS)
        assert keys <= written, (mod, keys - written)  # and some kind writes each one


def test_the_lookup_scan_sees_a_key_no_writer_writes():
    src = ("def f(reader, path):\n    meta = shard_metadata(reader, path)\n"
           "    return meta.depth_sourc, meta.get('shard_idx'), meta['rankk'], meta.to_dict()\n")
    assert reader_lookups(src) == {"depth_sourc", "shard_idx", "rankk"}
    src2 = "def _m(r) -> ShardMeta:\n    ...\ndef g(r):\n    m = _m(r)\n    return m.width\n"
    assert reader_lookups(src2) == {"width"}


def test_kind_keys_are_fields_and_the_docs_name_them():
    fields = _FIELDS - {"extra", "order", "sort_keys"}
    for kind, keys in KIND_KEYS.items():
        assert set(keys) <= fields and len(set(keys)) == len(keys), kind
    shards = (ROOT / "docs" / "shards.md").read_text()
    para = shards[shards.index("Schema metadata key `mde`"):].split("\n\n")[0]
    assert set(KIND_KEYS["prepared"]) <= set(re.findall(r"`(\w+)`", para)) and "ShardMeta" in para
    training = (ROOT / "docs" / "training.md").read_text()
    para = training[training.index('**Schema metadata** `"mde"`'):].split("\n- ")[0]
    assert set(KIND_KEYS["pseudo"]) <= set(re.findall(r"`(\w+)`", para)) and "ShardMeta" in para


def test_only_shard_meta_builds_the_json():
    """No writer in mde/ or tools/ builds a ``{"mde": json.dumps(...)}`` mapping by hand any more."""
    pat = re.compile(r"[\"']mde[\"']\s*:\s*json\.dumps")
    hand = [str(p.relative_to(ROOT)) for d in ("mde", "tools") for p in (ROOT / d).rglob("*.py")
            if pat.search(p.read_text())]
    assert hand == []
