"""The cases of the hostile-input campaign (tools/hostile.py runs them).

A case is one invocation of the real CLI on one bad input: ``build(case_dir, fx)`` writes what it
needs under its own directory (hard links or fresh files, never an edit of the shared fixture)
and returns the argv; ``codes`` are the exit codes the README's table documents for it. The
fixture ``fx`` holds a small prepared dataset, an untrained checkpoint, a synthetic KITTI world
and a canary tree outside every directory a case hands mde: hostile paths and links point there.
"""

from __future__ import annotations

import json
import os
import shutil
import struct
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

OK, BAD, MISSING, VERIFY, IO, INTR = 0, 2, 3, 4, 5, 130


@dataclass
class Fixture:
    root: Path
    data: Path  # a prepared dataset (labeled, unlabeled, val, test)
    world: Path  # the synthetic KITTI world it came from (raw + annotated + splits)
    splits: Path  # train.txt used to prepare it
    test_split: Path
    checkpoint: Path  # an untrained effnet-b0-wasp at the data's size
    canary: Path  # the outside tree: nothing in it may be opened or changed
    image: Path  # a valid PNG frame


@dataclass
class Case:
    klass: str
    name: str
    build: Callable[[Path, Fixture], list[str]]
    codes: tuple[int, ...]
    env: dict[str, str] = field(default_factory=dict)
    timeout: float = 120.0
    # signal cases: (signal number, a path under the case dir, seconds): the signal is sent that
    # long after the path appears (the run is past its start-up and inside its loop)
    signal: tuple[int, str, float] | None = None
    needs_tmpfs: bool = False


# --- helpers that write hostile files ----------------------------------------------------------


def png(width: int, height: int, *, bit_depth: int = 8, colour: int = 2, body: bytes | None = None,
        bad_crc: bool = False) -> bytes:
    """A PNG whose IHDR declares ``width × height``; the image data is tiny (or ``body``)."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        crc = zlib.crc32(kind + data) ^ (0xFFFFFFFF if bad_crc and kind == b"IHDR" else 0)
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", crc & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, colour, 0, 0, 0)
    idat = zlib.compress(body if body is not None else b"\x00" * 64)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


def jpeg_declaring(width: int, height: int) -> bytes:
    from io import BytesIO

    from PIL import Image

    buf = BytesIO()
    Image.new("RGB", (16, 16)).save(buf, "JPEG")
    b = bytearray(buf.getvalue())
    i = b.find(b"\xff\xc0")
    b[i + 5:i + 9] = struct.pack(">HH", height, width)
    return bytes(b)


def safetensors_with(src: Path, meta_edit: Callable[[dict[str, Any]], Any] | None = None,
                     raw_header: bytes | None = None, length: int | None = None) -> bytes:
    """``src`` (an mde checkpoint) with its mde metadata edited, its header replaced, or its
    declared header length changed."""
    b = src.read_bytes()
    (n,) = struct.unpack("<Q", b[:8])
    header = json.loads(b[8:8 + n])
    body = b[8 + n:]
    if meta_edit is not None:
        meta = json.loads(header["__metadata__"]["mde"])
        out = meta_edit(meta)
        header["__metadata__"]["mde"] = out if isinstance(out, str) else json.dumps(meta if out is None else out)
    text = raw_header if raw_header is not None else json.dumps(header).encode()
    text += b" " * (-len(text) % 8)
    return struct.pack("<Q", len(text) if length is None else length) + text + body


def tensor_edit(src: Path, fill: float | None = None, dtype: str | None = None, drop: bool = False) -> bytes:
    """The checkpoint with its first float tensor filled, retyped or removed (header edit)."""
    b = bytearray(src.read_bytes())
    (n,) = struct.unpack("<Q", b[:8])
    header = json.loads(b[8:8 + n])
    name = next(k for k, v in header.items() if k != "__metadata__" and v["dtype"] == "F32")
    lo, hi = header[name]["data_offsets"]
    if fill is not None:
        count = (hi - lo) // 4
        b[8 + n + lo:8 + n + hi] = np.full(count, fill, "<f4").tobytes()
        return bytes(b)
    if dtype is not None:
        header[name]["dtype"] = dtype
    if drop:
        del header[name]
    text = json.dumps(header).encode()
    text += b" " * (-len(text) % 8)
    return struct.pack("<Q", len(text)) + text + bytes(b[8 + n:])


def link_tree(src: Path, dst: Path) -> Path:
    """A copy of ``src`` whose files are hard links (cheap); edit a file only by replacing it."""
    shutil.copytree(src, dst, copy_function=os.link, symlinks=True)
    return dst


def replace(path: Path, data: bytes | str) -> None:
    """Write ``path`` as a new file (it may be a hard link into the shared fixture)."""
    if path.exists() or path.is_symlink():
        path.unlink()
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data.encode() if isinstance(data, str) else data)


def nested_json(depth: int) -> str:
    return "[" * depth + "]" * depth


# --- case families -----------------------------------------------------------------------------

SUBCOMMANDS = ("demo", "make-synthetic", "prepare-kitti", "inspect", "models", "train", "pseudo-label", "iterate",
               "study", "evaluate", "predict", "plot", "convert-checkpoint")


def help_cases() -> list[Case]:
    cases = [Case("help", "bare mde", lambda d, f: [], (OK, BAD)),
             Case("help", "--help", lambda d, f: ["--help"], (OK,)),
             Case("help", "--version", lambda d, f: ["--version"], (OK,)),
             Case("help", "unknown command", lambda d, f: ["frobnicate"], (BAD,)),
             Case("help", "unknown option", lambda d, f: ["train", "--frobnicate"], (BAD,))]
    cases += [Case("help", f"{c} --help", lambda d, f, c=c: [c, "--help"], (OK,)) for c in SUBCOMMANDS]
    return cases


def _ckpt(d: Path, data: bytes, name: str = "model.safetensors") -> Path:
    p = d / name
    replace(p, data)
    return p


def checkpoint_cases() -> list[Case]:
    """Each hostile checkpoint under evaluate, predict and pseudo-label."""
    import pickle

    kinds: dict[str, Callable[[Path, Fixture], Path]] = {
        "pickle named .safetensors": lambda d, f: _ckpt(d, pickle.dumps({"model": {}})),
        "pickle .pt": lambda d, f: _ckpt(d, pickle.dumps({"model": {}}), "model.pt"),
        "empty file": lambda d, f: _ckpt(d, b""),
        "random bytes": lambda d, f: _ckpt(d, os.urandom(4096)),
        "truncated": lambda d, f: _ckpt(d, f.checkpoint.read_bytes()[:100_000]),
        "header length 2^60": lambda d, f: _ckpt(d, safetensors_with(f.checkpoint, length=1 << 60)),
        "header not JSON": lambda d, f: _ckpt(d, safetensors_with(f.checkpoint, raw_header=b"{not json")),
        "header nested 100k deep": lambda d, f: _ckpt(d, safetensors_with(
            f.checkpoint, raw_header=nested_json(100_000).encode())),
        "metadata nested 100k deep": lambda d, f: _ckpt(d, safetensors_with(f.checkpoint,
                                                                            lambda m: nested_json(100_000))),
        "metadata not JSON": lambda d, f: _ckpt(d, safetensors_with(f.checkpoint, lambda m: "{oops")),
        "metadata a list": lambda d, f: _ckpt(d, safetensors_with(f.checkpoint, lambda m: "[1, 2]")),
        "input_size strings": lambda d, f: _ckpt(d, safetensors_with(f.checkpoint, lambda m: {**m, "input_size": ["a", "b"]})),
        "input_size null": lambda d, f: _ckpt(d, safetensors_with(f.checkpoint, lambda m: {**m, "input_size": None})),
        "input_size [1, 1]": lambda d, f: _ckpt(d, safetensors_with(f.checkpoint, lambda m: {**m, "input_size": [1, 1]})),
        "input_size 100000^2": lambda d, f: _ckpt(d, safetensors_with(
            f.checkpoint, lambda m: {**m, "input_size": [100_000, 100_000]})),
        "input_size fractional": lambda d, f: _ckpt(d, safetensors_with(
            f.checkpoint, lambda m: {**m, "input_size": [64.7, 128.2]})),
        "generation 'x'": lambda d, f: _ckpt(d, safetensors_with(f.checkpoint, lambda m: {**m, "generation": "x"})),
        "model_config a string": lambda d, f: _ckpt(d, safetensors_with(f.checkpoint, lambda m: {**m, "model_config": "b7"})),
        "model_config unknown model": lambda d, f: _ckpt(d, safetensors_with(
            f.checkpoint, lambda m: {**m, "model_config": {**m["model_config"], "name": "effnet-b9-wasp"}})),
        "model_config of another size": lambda d, f: _ckpt(d, safetensors_with(
            f.checkpoint, lambda m: {**m, "model_config": {**m["model_config"], "name": "effnet-b1-wasp"}})),
        "format of another program": lambda d, f: _ckpt(d, safetensors_with(f.checkpoint, lambda m: {**m, "format": "x"})),
        "version from the future": lambda d, f: _ckpt(d, safetensors_with(f.checkpoint, lambda m: {**m, "version": 99})),
        "NaN weights": lambda d, f: _ckpt(d, tensor_edit(f.checkpoint, fill=float("nan"))),
        "Inf weights": lambda d, f: _ckpt(d, tensor_edit(f.checkpoint, fill=float("inf"))),
        "a tensor retyped I64": lambda d, f: _ckpt(d, tensor_edit(f.checkpoint, dtype="I64")),
        "a tensor missing": lambda d, f: _ckpt(d, tensor_edit(f.checkpoint, drop=True)),
        "a directory": lambda d, f: _mkdir(d / "ck.safetensors"),
        "missing": lambda d, f: d / "absent.safetensors",
    }
    codes = {"missing": (MISSING,)}
    out: list[Case] = []
    for kind, make in kinds.items():
        c = codes.get(kind, (BAD,))
        out.append(Case("checkpoint", f"evaluate: {kind}", lambda d, f, m=make: [
            "evaluate", "--checkpoint", str(m(d, f)), "--data", str(f.data), "--limit", "2"], c))
        out.append(Case("checkpoint", f"predict: {kind}", lambda d, f, m=make: [
            "predict", "--checkpoint", str(m(d, f)), "--out", str(d / "pred"), str(f.image)], c))
        out.append(Case("checkpoint", f"pseudo-label: {kind}", lambda d, f, m=make: [
            "pseudo-label", "--teacher", str(m(d, f)), "--data", str(f.data), "--out", str(d / "gen1"),
            "--no-progress"], c))
    # convert-checkpoint on hostile inputs (a pickle is converted only from a file it can read)
    out += [Case("checkpoint", "convert: safetensors given as the old file", lambda d, f: [
                "convert-checkpoint", str(f.checkpoint), str(d / "new.safetensors")], (BAD,)),
            Case("checkpoint", "convert: missing old file", lambda d, f: [
                "convert-checkpoint", str(d / "old.pt"), str(d / "new.safetensors")], (MISSING,)),
            Case("checkpoint", "convert: random bytes", lambda d, f: [
                "convert-checkpoint", str(_ckpt(d, os.urandom(512), "old.pt")), str(d / "new.safetensors")], (BAD,))]
    return out


def _symlink(link: Path, target: Path) -> Path:
    link.parent.mkdir(parents=True, exist_ok=True)
    if link.is_symlink() or link.exists():
        link.unlink()
    link.symlink_to(target)
    return link


CONFIG_FILES: dict[str, tuple[str, bytes]] = {
    "billion laughs": ("c.yaml", ("a: &a [x, x, x, x, x, x, x, x, x]\n" + "".join(
        f"{chr(98 + i)}: &{chr(98 + i)} [*{chr(97 + i)}, *{chr(97 + i)}, *{chr(97 + i)}, *{chr(97 + i)}, "
        f"*{chr(97 + i)}, *{chr(97 + i)}, *{chr(97 + i)}, *{chr(97 + i)}, *{chr(97 + i)}]\n" for i in range(8))
        + "train:\n  epochs: *i\n").encode()),
    "python tag": ("c.yaml", b"train: !!python/object/apply:os.system ['echo pwned']\n"),
    "non-UTF-8": ("c.yaml", b"train:\n  name: \xff\xfe\n"),
    "10 MB": ("c.yaml", b"# " + b"x" * 10_000_000 + b"\n"),
    "nested 10k deep": ("c.json", nested_json(10_000).encode()),
    "top level a list": ("c.yaml", b"- 1\n- 2\n"),
    "empty": ("c.yaml", b""),
    "JSON syntax error": ("c.json", b"{\"train\": "),
    "TOML syntax error": ("c.toml", b"[train\nepochs = 1\n"),
    "unknown extension": ("c.ini", b"[train]\n"),
    "unknown section": ("c.yaml", b"trian:\n  epochs: 1\n"),
    "unknown key": ("c.yaml", b"train:\n  epoch: 1\n"),
    "wrong type": ("c.yaml", b"train:\n  epochs: many\n"),
    "float for an int": ("c.yaml", b"train:\n  epochs: 3.0\n"),
    "bool for an int": ("c.yaml", b"train:\n  batch_size: true\n"),
    "negative epochs": ("c.yaml", b"train:\n  epochs: -1\n"),
    "zero batch": ("c.yaml", b"train:\n  batch_size: 0\n"),
    "NaN lr": ("c.yaml", b"optim:\n  lr: .nan\n"),
    "huge int": ("c.yaml", b"train:\n  seed: 100000000000000000000000\n"),
    "odd input size": ("c.yaml", b"data:\n  input_size: [33, 65]\n"),
    "giant input size": ("c.yaml", b"data:\n  input_size: [100000, 100000]\n"),
    "threads -1": ("c.yaml", b"data:\n  threads: -1\n"),
    "threads 100000": ("c.yaml", b"data:\n  threads: 100000\n"),
    "device path": ("c.yaml", b"train:\n  device: ../../x\n"),
    "unknown preset base": ("c.yaml", b"base: nosuchpreset\n"),
    "unknown val split": ("c.yaml", b"data:\n  val_split: vall\n"),
    "a directory": ("", b""),
    "missing": ("absent.yaml", b""),
}


def config_cases() -> list[Case]:
    out: list[Case] = []
    for kind, (name, body) in CONFIG_FILES.items():
        def build(d: Path, f: Fixture, kind: str = kind, name: str = name, body: bytes = body) -> list[str]:
            if kind == "a directory":
                p = d / "conf.yaml"
                p.mkdir()
            elif kind == "missing":
                p = d / name
            else:
                p = d / name
                replace(p, body)
            # --print-config validates everything a run would before its first step; the val
            # split is checked against the data, so that case runs the command itself
            tail = [] if kind == "unknown val split" else ["--print-config"]
            return ["train", "--data", str(f.data), "--out", str(d / "run"), "--config", str(p), "--no-progress", *tail]
        codes = {"missing": (MISSING,), "empty": (OK,)}.get(kind, (BAD,))  # empty: every default
        out.append(Case("config", f"train --config: {kind}", build, codes))
    sets = {"no '='": "train.epochs", "no section": "epochs=1", "unknown section": "nope.x=1",
            "overflowing float": "optim.lr=1e400", "NUL-free junk value": "train.epochs=[[[",
            "negative prefetch": "data.prefetch=-3", "seed 1e23": "train.seed=1e23", "huge threads": "train.threads=0",
            "device garbage": "train.device=../../x"}
    for kind, kv in sets.items():
        out.append(Case("config", f"train --set {kind}", lambda d, f, kv=kv: [
            "train", "--data", str(f.data), "--out", str(d / "run"), "--set", kv, "--no-progress"], (BAD,)))
    out.append(Case("config", "study: variant with a bad overlay", lambda d, f: [
        "study", "--config", str(_write(d / "s.json", json.dumps(
            {"base": "tiny", "data": {"path": str(f.data)}, "variants": {"a": {"set": {"train": {"epoch": 1}}}}}))),
        "--out", str(d / "study")], (BAD,)))
    out.append(Case("config", "study: --variants unknown", lambda d, f: [
        "study", "--config", "cpu-hybrid", "--variants", "lidar,nope", "--out", str(d / "study")], (BAD,)))
    out.append(Case("config", "study: --seeds junk", lambda d, f: [
        "study", "--config", "cpu-study", "--seeds", "a,b", "--out", str(d / "study")], (BAD,)))
    return out


def _write(p: Path, text: str) -> Path:
    replace(p, text)
    return p


def _manifest(split: Path) -> dict[str, Any]:
    return json.loads((split / "manifest.json").read_text())


def _set_manifest(split: Path, m: Any, raw: bytes | None = None) -> None:
    replace(split / "manifest.json", raw if raw is not None else json.dumps(m))


def _hostile_data(d: Path, f: Fixture, kind: str) -> Path:
    """A hard-linked copy of the dataset whose test split's manifest (or shard) is hostile."""
    data = link_tree(f.data, d / "data")
    split = data / "test"
    m = _manifest(split)
    first = m["shards"][0]
    shard = split / first["file"]
    canary_shard = f.canary / "test-shard.arrow"
    if kind == "absolute entry":
        first["file"] = str(canary_shard)
    elif kind == "dotdot entry":
        first["file"] = "../../../canary/test-shard.arrow"
    elif kind == "symlink entry out":
        _symlink(shard, canary_shard)
    elif kind == "NUL in entry":
        first["file"] = first["file"] + "\x00.txt"
    elif kind == "duplicate entry":
        m["shards"].append(dict(first))
        m["rows"] += first["rows"]
    elif kind == "wrong row count":
        first["rows"] += 1
        m["rows"] += 1
    elif kind == "negative rows":
        first["rows"] = -1
    elif kind == "rows 10^15":
        first["rows"] = 10 ** 15
        m["rows"] = 10 ** 15
    elif kind == "size mismatch":
        first["bytes"] += 1
    elif kind == "sha mismatch":
        first["sha256"] = "0" * 64
    elif kind == "entry is a directory":
        shard.unlink()
        shard.mkdir()
    elif kind == "entry is a FIFO":
        shard.unlink()
        os.mkfifo(shard)
    elif kind == "missing shard":
        shard.unlink()
    elif kind == "manifest not JSON":
        _set_manifest(split, None, b"{nope")
        return data
    elif kind == "manifest non-UTF-8":
        _set_manifest(split, None, b'{"shards": "\xff"}')
        return data
    elif kind == "manifest a list":
        _set_manifest(split, [1, 2])
        return data
    elif kind == "manifest nested 100k deep":
        _set_manifest(split, None, nested_json(100_000).encode())
        return data
    elif kind == "manifest 200 MB":
        _set_manifest(split, None, b" " * 200_000_000 + b"{}")
        return data
    elif kind == "shards not a list":
        m["shards"] = "part-00000.arrow"
    elif kind == "entry without file":
        del first["file"]
    elif kind == "manifest missing":
        (split / "manifest.json").unlink()
        return data
    elif kind == "manifest is a symlink out":
        (split / "manifest.json").unlink()
        _symlink(split / "manifest.json", f.canary / "manifest.json")
        return data
    elif kind.startswith("shard "):
        replace(shard, _corrupt_shard(shard.read_bytes() if not shard.is_symlink() else b"", kind))
        first["bytes"] = (split / first["file"]).stat().st_size
        from mde.format import sha256_file

        first["sha256"] = sha256_file(split / first["file"])
    else:
        raise AssertionError(kind)
    _set_manifest(split, m)
    return data


def _corrupt_shard(b: bytes, kind: str) -> bytes:
    if kind == "shard truncated":
        return b[: len(b) // 2]
    if kind == "shard empty":
        return b""
    if kind == "shard bit flips":
        a = bytearray(b)
        rng = np.random.default_rng(0)
        for i in rng.integers(64, len(a) - 64, 32):
            a[i] ^= 0xFF
        return bytes(a)
    if kind == "shard footer zeroed":
        return b[:-64] + b"\x00" * 64
    if kind == "shard not arrow":
        return b"PAR1" + os.urandom(2048)
    raise AssertionError(kind)


# A split directory that is itself a link is followed (datasets spread over disks): the rule is
# about what a split holds and its manifest names, so that is no case here (docs/hostile.md).
MANIFEST_KINDS = ("absolute entry", "dotdot entry", "symlink entry out", "NUL in entry",
                  "duplicate entry", "wrong row count", "negative rows", "rows 10^15", "size mismatch", "sha mismatch",
                  "entry is a directory", "entry is a FIFO", "missing shard", "manifest not JSON",
                  "manifest non-UTF-8", "manifest a list", "manifest nested 100k deep", "shards not a list",
                  "entry without file", "manifest missing", "manifest is a symlink out")
SHARD_KINDS = ("shard truncated", "shard empty", "shard bit flips", "shard footer zeroed", "shard not arrow")
# codes: the path rule and malformed manifests are bad input (2); a shard that differs from its
# manifest is 4; a missing shard or manifest is 3 (or 4: inspect reports a listed file as missing)
# a row count that differs from the shard's is "data differs from its manifest" (4) or a bad
# manifest (2); a split without a manifest is read as its *.arrow files (hand-made shards)
_MANIFEST_CODES = {"shard bit flips": (OK, BAD, VERIFY), "size mismatch": (VERIFY,),
                   "negative rows": (BAD, VERIFY), "rows 10^15": (BAD, VERIFY), "sha mismatch": (VERIFY,), "wrong row count": (BAD, VERIFY),
                   "missing shard": (MISSING, VERIFY), "manifest missing": (OK, MISSING, BAD),
                   "entry is a directory": (BAD, VERIFY), "entry is a FIFO": (BAD, VERIFY)}


def manifest_cases() -> list[Case]:
    out: list[Case] = []
    for kind in MANIFEST_KINDS + SHARD_KINDS:
        codes = _MANIFEST_CODES.get(kind, (BAD, VERIFY) if kind.startswith("shard ") else (BAD,))
        klass = "shard" if kind.startswith("shard ") else "manifest"
        out.append(Case(klass, f"inspect: {kind}", lambda d, f, k=kind: ["inspect", str(_hostile_data(d, f, k) / "test")],
                        codes))
        out.append(Case(klass, f"evaluate: {kind}", lambda d, f, k=kind: [
            "evaluate", "--checkpoint", str(f.checkpoint), "--data", str(_hostile_data(d, f, k)), "--limit", "2"],
            codes))
    # the training loader (Rust) reads the labeled split under the same rule
    for kind in ("absolute entry", "dotdot entry", "symlink entry out", "NUL in entry", "duplicate entry",
                 "sha mismatch", "shard truncated"):
        codes = _MANIFEST_CODES.get(kind, (BAD, VERIFY) if kind.startswith("shard ") else (BAD,))
        out.append(Case("manifest" if not kind.startswith("shard ") else "shard", f"train (labeled): {kind}",
                        lambda d, f, k=kind: _train_on_hostile_labeled(d, f, k), codes))
    return out


def _train_on_hostile_labeled(d: Path, f: Fixture, kind: str) -> list[str]:
    data = _hostile_data(d, f, kind)
    # move the hostile test split into the labeled role: the loader reads labeled/ first
    lab = data / "labeled"
    shutil.rmtree(lab)
    test = data / "test"
    m = _manifest(test) if (test / "manifest.json").is_file() else None
    test.rename(lab)
    if m is not None:
        m["split"] = "labeled"
        _set_manifest(lab, m)
    return ["train", "--data", str(data), "--out", str(d / "run"), "--config", "tiny", "--set", "train.epochs=1",
            "--set", "data.val_split=''", "--no-progress"]


def image_cases() -> list[Case]:
    files: dict[str, tuple[str, Callable[[], bytes]]] = {
        "PNG declaring 100000^2": ("a.png", lambda: png(100_000, 100_000)),
        "PNG declaring 2^31 wide": ("a.png", lambda: png(2 ** 31 - 1, 1)),
        "PNG 0x0": ("a.png", lambda: png(0, 0)),
        "PNG 1x1": ("a.png", lambda: png(1, 1, body=b"\x00\x00\x00\x00")),
        "PNG bad IHDR CRC": ("a.png", lambda: png(64, 32, bad_crc=True)),
        "PNG truncated": ("a.png", lambda: png(64, 32)[:40]),
        "PNG 16-bit RGB": ("a.png", lambda: png(8, 8, bit_depth=16, body=b"\x00" * (8 * (1 + 8 * 6)))),
        "PNG palette without PLTE": ("a.png", lambda: png(8, 8, colour=3, body=b"\x00" * 72)),
        "PNG grey": ("a.png", lambda: png(8, 8, colour=0, body=b"\x00" * 72)),
        "PNG short IDAT": ("a.png", lambda: png(640, 480, body=b"\x00" * 10)),
        "JPEG declaring 60000^2": ("a.jpg", lambda: jpeg_declaring(60_000, 60_000)),
        "JPEG truncated": ("a.jpg", lambda: jpeg_declaring(16, 16)[:100]),
        "text named .png": ("a.png", lambda: b"hello, not an image\n"),
        "empty .png": ("a.png", lambda: b""),
        "empty .jpg": ("a.jpg", lambda: b""),
        "GIF": ("a.gif", lambda: b"GIF89a" + struct.pack("<HH", 60000, 60000) + b"\x00" * 20),
        "BMP declaring 60000^2": ("a.bmp", lambda: b"BM" + b"\x00" * 12 + struct.pack("<IiiHH", 40, 60000, 60000, 1, 24)
                                  + b"\x00" * 24),
    }
    out: list[Case] = []
    for kind, (name, make) in files.items():
        def build(d: Path, f: Fixture, name: str = name, make: Callable[[], bytes] = make) -> list[str]:
            p = d / name
            replace(p, make())
            return ["predict", "--checkpoint", str(f.checkpoint), "--out", str(d / "pred"), str(p)]
        codes = (OK, BAD) if kind in ("PNG grey", "PNG 1x1") else (BAD,)
        out.append(Case("image", f"predict: {kind}", build, codes))
    out += [Case("image", "predict: a directory as the image", lambda d, f: [
                "predict", "--checkpoint", str(f.checkpoint), "--out", str(d / "pred"), str(_mkdir(d / "x.png"))],
                (BAD,)),
            Case("image", "predict: missing image", lambda d, f: [
                "predict", "--checkpoint", str(f.checkpoint), "--out", str(d / "pred"), str(d / "absent.png")],
                (MISSING,)),
            Case("image", "predict: GT PNG declaring 100000^2", lambda d, f: [
                "predict", "--checkpoint", str(f.checkpoint), "--out", str(d / "pred"),
                "--gt", str(_write_bytes(d / "gt.png", png(100_000, 100_000, bit_depth=16, colour=0))), str(f.image)],
                (BAD,)),
            Case("image", "predict: GT PNG 8-bit RGB", lambda d, f: [
                "predict", "--checkpoint", str(f.checkpoint), "--out", str(d / "pred"),
                "--gt", str(f.image), str(f.image)], (BAD,))]
    return out


def _mkdir(p: Path) -> Path:
    p.mkdir(parents=True, exist_ok=True)
    return p


def _write_bytes(p: Path, b: bytes) -> Path:
    replace(p, b)
    return p


def _hostile_world(d: Path, f: Fixture, kind: str) -> list[str]:
    """prepare-kitti on a hard-linked copy of the synthetic KITTI world with one bad file."""
    world = link_tree(f.world, d / "world")
    # a test frame with annotated GT: prepare reads its image, its velodyne scan (raw GT) and it
    def gt_of(w: Path, rel: str, idx: str) -> Path:
        return (w / "data_depth_annotated" / "train" / Path(rel).name / "proj_depth" / "groundtruth" / "image_02"
                / f"{idx}.png")

    rel, idx = next((r, i) for r, i, _ in (line.split() for line in f.test_split.read_text().splitlines())
                    if gt_of(f.world, r, i).is_file())
    drive = world / rel
    date = drive.parent
    frame = drive / "image_02" / "data" / f"{idx}.png"
    scan = drive / "velodyne_points" / "data" / f"{idx}.bin"
    annotated = gt_of(world, rel, idx)
    calib = date / "calib_cam_to_cam.txt"
    if kind == "frame PNG declaring 100000^2":
        replace(frame, png(100_000, 100_000))
    elif kind == "frame PNG truncated":
        replace(frame, frame.read_bytes()[:200])
    elif kind == "frame PNG 16-bit":
        replace(frame, png(1242, 375, bit_depth=16, colour=2, body=b"\x00" * 100))
    elif kind == "frame text":
        replace(frame, b"not a png")
    elif kind == "velodyne odd size":
        replace(scan, scan.read_bytes()[:-3])
    elif kind == "velodyne empty":
        replace(scan, b"")
    elif kind == "velodyne NaN":
        pts = np.frombuffer(scan.read_bytes(), "<f4").copy()
        pts[::7] = np.nan
        replace(scan, pts.tobytes())
    elif kind == "calib missing P_rect_02":
        replace(calib, "".join(ln for ln in calib.read_text().splitlines(True) if not ln.startswith("P_rect_02")))
    elif kind == "calib not numbers":
        replace(calib, calib.read_text().replace("P_rect_02: ", "P_rect_02: x y z "))
    elif kind == "calib non-UTF-8":
        replace(calib, calib.read_bytes() + b"\xff\xfe\n")
    elif kind == "calib missing":
        calib.unlink()
    elif kind == "velo calib missing":
        (date / "calib_velo_to_cam.txt").unlink()
    elif kind == "split list with ../":
        split = _write(d / "train.txt", "../../canary/x 0000000000 l\n")
        return _prepare_argv(d, f, world, split)
    elif kind == "split list non-UTF-8":
        split = _write_bytes(d / "train.txt", b"\xff\xfe 0000000000 l\n")
        return _prepare_argv(d, f, world, split)
    elif kind == "split list empty":
        split = _write(d / "train.txt", "")
        return _prepare_argv(d, f, world, split)
    elif kind == "annotated PNG 8-bit":
        replace(annotated, png(1242, 375, bit_depth=8, colour=0, body=b"\x00" * 64))
    elif kind == "annotated PNG declaring 100000^2":
        replace(annotated, png(100_000, 100_000, bit_depth=16, colour=0))
    else:
        raise AssertionError(kind)
    return _prepare_argv(d, f, world, f.splits)


def _prepare_argv(d: Path, f: Fixture, world: Path, split: Path) -> list[str]:
    return ["prepare-kitti", "--raw", str(world), "--annotated", str(world / "data_depth_annotated"),
            "--out", str(d / "prepared"), "--train-split", str(split), "--test-split", str(f.test_split),
            "--image-size", "32x64", "--test-gt", "both", "--skip-missing", "--no-progress"]


# A raw KITTI tree is the user's own (often linked across disks): links in it are followed, so
# there is no "symlink out" case here; split lists may come from elsewhere, so ../ in them is one.
WORLD_KINDS = ("frame PNG declaring 100000^2", "frame PNG truncated", "frame PNG 16-bit", "frame text",
               "velodyne odd size", "velodyne empty", "velodyne NaN", "calib missing P_rect_02",
               "calib not numbers", "calib non-UTF-8", "calib missing", "velo calib missing", "split list with ../",
               "split list non-UTF-8", "split list empty", "annotated PNG 8-bit",
               "annotated PNG declaring 100000^2")
# A scan with a NaN coordinate is refused naming the point; an empty scan is a frame without
# lidar returns (its raw GT is empty), which prepares.
_WORLD_CODES = {"velodyne NaN": (BAD,), "velodyne empty": (OK,), "calib missing": (MISSING, BAD), "velo calib missing": (MISSING, BAD)}


def kitti_cases() -> list[Case]:
    return [Case("kitti", f"prepare-kitti: {k}", lambda d, f, k=k: _hostile_world(d, f, k),
                 _WORLD_CODES.get(k, (BAD,)), timeout=300) for k in WORLD_KINDS]


def lock_cases() -> list[Case]:
    def with_lock(kind: str) -> Callable[[Path, Fixture], list[str]]:
        def build(d: Path, f: Fixture) -> list[str]:
            out = d / "run"
            out.mkdir()
            lock = out / ".mde.lock"
            if kind == "symlink to the canary":
                _symlink(lock, f.canary / "secret.txt")
            elif kind == "dangling symlink":
                _symlink(lock, f.canary / "nonexistent-lock")
            elif kind == "FIFO":
                os.mkfifo(lock)
            elif kind == "directory":
                lock.mkdir()
            elif kind == "garbage":
                replace(lock, os.urandom(256))
            elif kind == "non-UTF-8 JSON":
                replace(lock, b'{"pid": "\xff"}')
            elif kind == "live holder":
                replace(lock, json.dumps({"pid": 1, "host": os.uname().nodename, "command": "x", "start": 0}))
            elif kind == "stale holder":
                replace(lock, json.dumps({"pid": 2 ** 22 + 17, "host": os.uname().nodename, "command": "x",
                                          "start": 0}))
            elif kind == "10 MB lock":
                replace(lock, b"{" + b" " * 10_000_000 + b"}")
            elif kind == "unix socket":
                import socket

                s = socket.socket(socket.AF_UNIX)
                s.bind(str(lock))
                s.close()
            return ["train", "--data", str(f.data), "--out", str(out), "--config", "tiny", "--set", "train.epochs=1",
                    "--no-progress"]
        return build

    kinds = {"symlink to the canary": (BAD,), "dangling symlink": (BAD,), "FIFO": (BAD,), "directory": (BAD,),
             "garbage": (OK, BAD), "non-UTF-8 JSON": (OK, BAD), "stale holder": (OK,), "10 MB lock": (OK, BAD),
             "unix socket": (BAD,)}
    # pid 1 is alive but holds no flock: the advisory lock is the flock, so the run takes it over
    kinds["live holder"] = (OK, BAD)
    return [Case("lock", f"train with OUT/.mde.lock: {k}", with_lock(k), c, timeout=300) for k, c in kinds.items()]


def output_cases() -> list[Case]:
    def train_out(make: Callable[[Path, Fixture], Path]) -> Callable[[Path, Fixture], list[str]]:
        return lambda d, f: ["train", "--data", str(f.data), "--out", str(make(d, f)), "--config", "tiny",
                             "--set", "train.epochs=1", "--no-progress"]
    outs: dict[str, tuple[Callable[[Path, Fixture], Path], tuple[int, ...]]] = {
        "a file": (lambda d, f: _write(d / "file", "x"), (BAD,)),
        "under a file": (lambda d, f: _write(d / "file", "x") / "run", (BAD,)),
        # a directory that cannot be made there: "no such file or directory" (3) or the file
        # system's refusal (5), whichever the kernel answers
        "under /proc": (lambda d, f: Path("/proc/mde-hostile/run"), (MISSING, IO)),
        "under /sys": (lambda d, f: Path("/sys/mde-hostile/run"), (MISSING, IO)),
        "name too long": (lambda d, f: d / ("x" * 300), (BAD, IO)),
        "path too long": (lambda d, f: d / "/".join(["y" * 200] * 30), (BAD, IO)),
        "/dev/null": (lambda d, f: Path("/dev/null"), (BAD,)),
    }
    out = [Case("output", f"train --out {k}", train_out(m), c, timeout=300) for k, (m, c) in outs.items()]
    out += [
        Case("output", "evaluate --json a directory", lambda d, f: [
            "evaluate", "--checkpoint", str(f.checkpoint), "--data", str(f.data), "--limit", "2",
            "--json", str(_mkdir(d / "j"))], (BAD,)),
        Case("output", "evaluate --json under a file", lambda d, f: [
            "evaluate", "--checkpoint", str(f.checkpoint), "--data", str(f.data), "--limit", "2",
            "--json", str(_write(d / "file", "x") / "m.json")], (BAD,)),
        Case("output", "predict --out a file", lambda d, f: [
            "predict", "--checkpoint", str(f.checkpoint), "--out", str(_write(d / "file", "x")), str(f.image)], (BAD,)),
        Case("output", "predict --out /proc", lambda d, f: [
            "predict", "--checkpoint", str(f.checkpoint), "--out", "/proc/mde-hostile", str(f.image)], (MISSING, IO)),
        Case("output", "pseudo-label --out its own source split", lambda d, f: [
            "pseudo-label", "--teacher", str(f.checkpoint), "--data", str(link_tree(f.data, d / "data")),
            "--out", str(d / "data" / "unlabeled"), "--overwrite", "--no-progress"], (BAD,)),
        Case("output", "pseudo-label --out the dataset root", lambda d, f: [
            "pseudo-label", "--teacher", str(f.checkpoint), "--data", str(link_tree(f.data, d / "data")),
            "--out", str(d / "data"), "--overwrite", "--no-progress"], (BAD,)),
        Case("output", "prepare-kitti --out inside the raw tree", lambda d, f: _prepare_into_raw(d, f), (BAD, OK)),
        Case("output", "make-synthetic --out a file", lambda d, f: [
            "make-synthetic", "--out", str(_write(d / "file", "x")), "--drives", "1", "--frames", "1",
            "--no-progress"], (BAD,)),
        Case("output", "plot --out under /proc", lambda d, f: [
            "plot", "--metrics", str(_write(d / "m.json", "{}")), "--out", "/proc/mde-hostile/p.png"], (BAD, MISSING, IO)),
        Case("output", "plot --metrics a list", lambda d, f: [
            "plot", "--metrics", str(_write(d / "m.json", "[1]")), "--out", str(d / "p.png")], (BAD,)),
    ]
    return out


def _prepare_into_raw(d: Path, f: Fixture) -> list[str]:
    world = link_tree(f.world, d / "world")
    argv = _prepare_argv(d, f, world, f.splits)
    argv[argv.index("--out") + 1] = str(world / "prepared")
    return argv


def signal_cases() -> list[Case]:
    import signal as sig

    def long_train(d: Path, f: Fixture) -> list[str]:
        return ["train", "--data", str(f.data), "--out", str(d / "run"), "--config", "tiny", "--set", "train.epochs=400",
                "--no-progress"]

    def long_prepare(d: Path, f: Fixture) -> list[str]:
        argv = _prepare_argv(d, f, f.world, f.splits)
        argv[argv.index("--image-size") + 1] = "128x256"
        return argv

    # prepare-kitti of this small world may finish before the signal lands: 0 is then its answer
    return [Case("signal", "train SIGTERM", long_train, (INTR,), signal=(sig.SIGTERM, "run/config.json", 3.0), timeout=300),
            Case("signal", "train SIGINT", long_train, (INTR,), signal=(sig.SIGINT, "run/config.json", 3.0), timeout=300),
            Case("signal", "prepare-kitti SIGTERM", long_prepare, (INTR, OK), signal=(sig.SIGTERM, "prepared", 0.3),
                 timeout=300)]


def disk_full_cases() -> list[Case]:
    """Output on a 1-MB tmpfs (mounted by the runner at ``case_dir/full``)."""
    return [
        Case("disk-full", "prepare-kitti onto a full disk",
             lambda d, f: _retarget(_prepare_argv(d, f, f.world, f.splits), d / "full" / "prep"),
             (IO,), needs_tmpfs=True, timeout=300),
        Case("disk-full", "pseudo-label onto a full disk", lambda d, f: [
            "pseudo-label", "--teacher", str(f.checkpoint), "--data", str(f.data), "--out", str(d / "full" / "gen1"),
            "--no-progress"], (IO,), needs_tmpfs=True, timeout=300),
        Case("disk-full", "train onto a full disk", lambda d, f: [
            "train", "--data", str(f.data), "--out", str(d / "full" / "run"), "--config", "tiny",
            "--set", "train.epochs=1", "--no-progress"], (IO,), needs_tmpfs=True, timeout=300),
        Case("disk-full", "predict onto a full disk", lambda d, f: [
            "predict", "--checkpoint", str(f.checkpoint), "--out", str(d / "full" / "pred"),
            *[str(f.image)] * 40], (IO, OK), needs_tmpfs=True, timeout=300),
        Case("disk-full", "make-synthetic onto a full disk", lambda d, f: [
            "make-synthetic", "--out", str(d / "full" / "w"), "--drives", "2", "--frames", "3", "--no-progress"],
            (IO,), needs_tmpfs=True, timeout=300),
    ]


def _retarget(argv: list[str], out: Path) -> list[str]:
    argv = list(argv)
    argv[argv.index("--out") + 1] = str(out)
    return argv


# --- the deployment and own-data commands: prepare-folder, export, predict --folder / video / onnx --------------

FOLDER_H, FOLDER_W = 12, 20


def folder_world(root: Path, sequences: tuple[str, ...] = ("seq_a", "seq_b", "seq_c"), frames: int = 3) -> Path:
    """A tiny dataset in mde's folder layout (docs/datasets.md): each sequence a calib.json, three
    12x20 frames in image/ with depth/ PNGs (uint16, m x 256) and lidar scans. Cheap to write, so
    every case makes its own."""
    from mde import _native

    rng = np.random.default_rng(0)
    t = [[0.0, -1.0, 0.0, 0.05], [0.0, 0.0, -1.0, -0.1], [1.0, 0.0, 0.0, -0.2], [0.0, 0.0, 0.0, 1.0]]
    for s in sequences:
        d = root / s
        for sub in ("image", "depth", "lidar"):
            (d / sub).mkdir(parents=True, exist_ok=True)
        (d / "calib.json").write_text(json.dumps({"K": [[10.0, 0.0, 9.5], [0.0, 10.0, 5.5], [0.0, 0.0, 1.0]],
                                                  "size": [FOLDER_H, FOLDER_W], "T_cam_lidar": t}))
        for f in range(frames):
            stem = f"{f:04d}"
            _native.write_png(d / "image" / f"{stem}.png",
                              rng.integers(0, 256, (FOLDER_H, FOLDER_W, 3), dtype=np.uint8))
            depth = np.where(rng.random((FOLDER_H, FOLDER_W)) < 0.3, rng.integers(256, 20000, (FOLDER_H, FOLDER_W)), 0)
            _native.write_png(d / "depth" / f"{stem}.png", depth.astype(np.uint16))
            pts = np.column_stack([rng.uniform(2, 30, 200), rng.uniform(-6, 6, 200), rng.uniform(-2, 1, 200),
                                   rng.uniform(0, 1, 200)]).astype("<f4")
            (d / "lidar" / f"{stem}.bin").write_bytes(pts.tobytes())
    return root


def _folder_argv(root: Path, out: Path) -> list[str]:
    return ["prepare-folder", "--root", str(root), "--out", str(out), "--image-size", "8x16", "--no-progress",
            "--test-sequences", "seq_c", "--labeled-sequences", "seq_a,seq_b"]


def _calib(meta: dict[str, Any] | None = None, **over: Any) -> str:
    doc: dict[str, Any] = {"K": [[10.0, 0.0, 9.5], [0.0, 10.0, 5.5], [0.0, 0.0, 1.0]], "size": [FOLDER_H, FOLDER_W]}
    doc.update(over)
    return json.dumps({k: v for k, v in doc.items() if v is not None} if meta is None else meta)


def _mp4(path: Path, frames: int = 4, w: int = 64, h: int = 32, fmt: str = "mp4", codec: str = "mpeg4") -> Path:
    """A short real video (PyAV), for the cases that damage one."""
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w", format=fmt) as c:
        s = c.add_stream(codec, rate=10)
        s.width, s.height, s.pix_fmt = w, h, "yuvj420p" if codec == "mjpeg" else "yuv420p"
        rng = np.random.default_rng(1)
        for _ in range(frames):
            frame = av.VideoFrame.from_ndarray(rng.integers(0, 256, (h, w, 3), dtype=np.uint8), format="rgb24")
            for pkt in s.encode(frame):
                c.mux(pkt)
        for pkt in s.encode():
            c.mux(pkt)
    return path


def flipped(b: bytes) -> bytes:
    """``b`` with every 37th byte of its last two thirds flipped (an mp4's moov header too)."""
    a = bytearray(b)
    for i in range(len(a) // 3, len(a) - 8, 37):
        a[i] ^= 0x5A
    return bytes(a)


def _avi_declaring(path: Path, w: int, h: int) -> Path:
    """An MJPEG AVI whose headers (avih, strh, strf) and JPEG frames declare ``w × h``."""
    _mp4(path, frames=2, fmt="avi", codec="mjpeg")
    b = bytearray(path.read_bytes())
    i = b.find(b"avih")
    b[i + 8 + 32:i + 8 + 40] = struct.pack("<II", w, h)  # dwWidth, dwHeight
    i = b.find(b"strf")
    b[i + 8 + 4:i + 8 + 12] = struct.pack("<ii", w, h)  # BITMAPINFOHEADER biWidth, biHeight
    j = 0
    while (j := b.find(b"\xff\xc0", j + 1)) > 0:  # every frame's SOF0
        b[j + 5:j + 9] = struct.pack(">HH", h, w)
    path.write_bytes(bytes(b))
    return path


def tiny_onnx(path: Path, meta: dict[str, str] | None = None, *, size: tuple[int, int] = (32, 64),
              out_channels: int = 1, external: Path | None = None) -> Path:
    """A small valid ONNX graph in mde's export contract (depth = the mean of the input's
    channels, ReduceMean), with mde's metadata (``meta`` replaces it), built with onnx.helper:
    no tracing. ``external`` makes its one initializer external data at that location."""
    from onnx import TensorProto, helper

    from mde.deploy.metadata import build_metadata

    h, w = size
    nodes = [helper.make_node("ReduceMean", ["image", "axes"], ["m"], keepdims=1),
             helper.make_node("Add", ["m", "bias"], ["mb"]),
             helper.make_node("Tile", ["mb", "reps"], ["depth"])]
    axes = helper.make_tensor("axes", TensorProto.INT64, [1], [1])
    reps = helper.make_tensor("reps", TensorProto.INT64, [4], [1, out_channels, 1, 1])
    bias = helper.make_tensor("bias", TensorProto.FLOAT, [1], [1.0])
    if external is not None:  # the bias's 4 bytes from a file beside (or not beside) the model
        bias.ClearField("float_data")
        bias.data_location = TensorProto.EXTERNAL
        for k, v in {"location": str(external), "offset": "0", "length": "4"}.items():
            e = bias.external_data.add()
            e.key, e.value = k, v
    graph = helper.make_graph(nodes, "tiny", [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, h, w])],
                              [helper.make_tensor_value_info("depth", TensorProto.FLOAT, [1, out_channels, h, w])],
                              initializer=[axes, reps, bias])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 8
    if meta is None:
        meta = build_metadata(kind="depth", input_size=size, mean=(0.485, 0.456, 0.406), std=(0.229, 0.224, 0.225),
                              dynamic_batch=False, model="tiny", name="tiny", checkpoint_sha256="0" * 64,
                              version="0", max_depth=80.0)
    helper.set_model_props(model, meta)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(model.SerializeToString())
    return path


def _onnx_meta(**over: str | None) -> dict[str, str]:
    from mde.deploy.metadata import build_metadata

    meta = build_metadata(kind="depth", input_size=(32, 64), mean=(0.485, 0.456, 0.406), std=(0.229, 0.224, 0.225),
                          dynamic_batch=False, model="tiny", name="tiny", checkpoint_sha256="0" * 64, version="0",
                          max_depth=80.0)
    for k, v in over.items():  # mde_input_size="..." sets mde.input_size; None removes it
        key = "mde." + k.removeprefix("mde_")
        if v is None:
            meta.pop(key, None)
        else:
            meta[key] = v
    return meta


def _hostile_folder(d: Path, f: Fixture, kind: str) -> list[str]:
    """prepare-folder on a fresh tiny folder world with one bad file (or bad paths)."""
    root = folder_world(d / "root")
    seq = root / "seq_b"
    frame = seq / "image" / "0001.png"
    out = d / "out"
    calibs = {
        "calib not JSON": "{K: 1",
        "calib nested 100k deep": nested_json(100_000),
        "calib a list": "[1, 2]",
        "calib NaN in K": _calib().replace("10.0", "NaN", 1),
        "calib Infinity in K": _calib().replace("10.0", "Infinity", 1),
        "calib 1e999 in K": _calib().replace("10.0", "1e999", 1),
        "calib a 5000-digit number": _calib().replace("10.0", "9" * 5000, 1),
        "calib size 100000^2": _calib(size=[100_000, 100_000]),
        "calib size of strings": _calib(size=["12", "20"]),
        "calib K 2x2": _calib(K=[[1.0, 0.0], [0.0, 1.0]]),
        "calib K of strings": _calib(K=[["a"] * 3] * 3),
        "calib missing K": _calib(K=None),
        "calib unknown key": _calib(k=[1]),
        "calib baseline NaN": _calib().replace("}", ', "baseline": NaN}'),
    }
    if kind in calibs:
        replace(seq / "calib.json", calibs[kind])
    elif kind == "calib non-UTF-8":
        replace(seq / "calib.json", b'{"K": "\xff\xfe"}')
    elif kind == "calib 10 MB of spaces":
        replace(seq / "calib.json", b" " * 10_000_000 + _calib().encode())
    elif kind == "calib a symlink into the canary":
        (seq / "calib.json").unlink()
        _symlink(seq / "calib.json", f.canary / "manifest.json")
    elif kind == "calib a directory":
        (seq / "calib.json").unlink()
        (seq / "calib.json").mkdir()
    elif kind == "calib missing":
        (seq / "calib.json").unlink()
    elif kind == "frame PNG declaring 100000^2":
        replace(frame, png(100_000, 100_000))
    elif kind == "frame JPEG declaring 60000^2":
        frame.unlink()
        replace(frame.with_suffix(".jpg"), jpeg_declaring(60_000, 60_000))
    elif kind == "frame PNG truncated":
        replace(frame, frame.read_bytes()[:60])
    elif kind == "frame text named .png":
        replace(frame, b"hello, not an image\n")
    elif kind == "frame empty":
        replace(frame, b"")
    elif kind == "frame a FIFO":
        frame.unlink()
        os.mkfifo(frame)
    elif kind == "frame a symlink into the canary":
        frame.unlink()
        _symlink(frame, f.canary / "frame.png")
    elif kind == "image/ a symlink into the canary":
        shutil.rmtree(seq / "image")
        _symlink(seq / "image", f.canary / "drive_sync")
    elif kind == "sequence a symlink into the canary":
        shutil.rmtree(seq)
        _symlink(seq, f.canary / "drive_sync")
    elif kind == "non-UTF-8 frame name":
        os.rename(frame, os.fsencode(seq / "image") + b"/\xff\xfe.png")
    elif kind == "non-UTF-8 sequence name":
        os.rename(seq, os.fsencode(root) + b"/seq_\xff")
    elif kind == "depth 8-bit RGB":
        replace(seq / "depth" / "0001.png", png(FOLDER_W, FOLDER_H, body=b"\x00" * (FOLDER_H * (1 + FOLDER_W * 3))))
    elif kind == "depth declaring 100000^2":
        replace(seq / "depth" / "0001.png", png(100_000, 100_000, bit_depth=16, colour=0))
    elif kind == "depth of another size":
        replace(seq / "depth" / "0001.png", png(FOLDER_W * 2, FOLDER_H, bit_depth=16, colour=0,
                                                body=b"\x00" * (FOLDER_H * (1 + FOLDER_W * 4))))
    elif kind == "lidar odd size":  # --gt lidar: a frame's depth PNG would take precedence over its scan
        replace(seq / "lidar" / "0001.bin", (seq / "lidar" / "0001.bin").read_bytes()[:-5])
        return [*_folder_argv(root, out), "--gt", "lidar"]
    elif kind == "lidar NaN":
        pts = np.frombuffer((seq / "lidar" / "0001.bin").read_bytes(), "<f4").copy()
        pts[::5] = np.nan
        replace(seq / "lidar" / "0001.bin", pts.tobytes())
        return [*_folder_argv(root, out), "--gt", "lidar"]
    elif kind == "root missing":
        return _folder_argv(d / "absent", out)
    elif kind == "root a file":
        return _folder_argv(_write(d / "file", "x"), out)
    elif kind == "root empty":
        return _folder_argv(_mkdir(d / "empty"), out)
    elif kind == "--out a file":
        out = _write(d / "file", "x")
    elif kind == "--out under a file":
        out = _write(d / "file", "x") / "out"
    elif kind == "--out under /proc":
        out = Path("/proc/mde-hostile/out")
    elif kind == "--out inside the root":
        out = root / "seq_a" / "prepared"
    elif kind.startswith("--test-sequences "):  # the user's own @FILE is read: its entries are the case
        body = {"--test-sequences @FILE non-UTF-8": b"seq_\xff\n", "--test-sequences @FILE with ../":
                b"../canary/split\n", "--test-sequences @FILE of 100000 entries": b"seq_c/x\n" * 100_000}[kind]
        argv = _folder_argv(root, out)
        argv[argv.index("--test-sequences") + 1] = f"@{_write_bytes(d / 'list.txt', body)}"
        return argv
    else:
        raise AssertionError(kind)
    return _folder_argv(root, out)


# calibration and file errors are bad input (2); what does not exist is 3; an --out the kernel
# cannot make is 3 or 5; the user's own @FILE is theirs to name (read, then its entries refused)
FOLDER_KINDS = {
    "calib not JSON": (BAD,), "calib nested 100k deep": (BAD,), "calib a list": (BAD,), "calib NaN in K": (BAD,),
    "calib Infinity in K": (BAD,), "calib 1e999 in K": (BAD,), "calib a 5000-digit number": (BAD,),
    "calib size 100000^2": (BAD,), "calib size of strings": (BAD,), "calib K 2x2": (BAD,),
    "calib K of strings": (BAD,), "calib missing K": (BAD,), "calib unknown key": (BAD,),
    "calib baseline NaN": (BAD,), "calib non-UTF-8": (BAD,), "calib 10 MB of spaces": (OK, BAD),
    "calib a symlink into the canary": (BAD,), "calib a directory": (BAD,), "calib missing": (MISSING,),
    "frame PNG declaring 100000^2": (BAD,), "frame JPEG declaring 60000^2": (BAD,), "frame PNG truncated": (BAD,),
    "frame text named .png": (BAD,), "frame empty": (BAD,), "frame a FIFO": (BAD,),
    "frame a symlink into the canary": (BAD,), "image/ a symlink into the canary": (BAD,),
    "sequence a symlink into the canary": (BAD,), "non-UTF-8 frame name": (BAD,),
    "non-UTF-8 sequence name": (BAD,), "depth 8-bit RGB": (BAD,), "depth declaring 100000^2": (BAD,),
    "depth of another size": (BAD,), "lidar odd size": (BAD,), "lidar NaN": (BAD,), "root missing": (MISSING,),
    "root a file": (BAD,), "root empty": (BAD,), "--out a file": (BAD,), "--out under a file": (BAD,),
    "--out under /proc": (MISSING, IO), "--out inside the root": (OK, BAD),
    "--test-sequences @FILE non-UTF-8": (BAD,), "--test-sequences @FILE with ../": (BAD,),
    "--test-sequences @FILE of 100000 entries": (BAD,),
}


def folder_cases() -> list[Case]:
    return [Case("folder", f"prepare-folder: {k}", lambda d, f, k=k: _hostile_folder(d, f, k), c, timeout=300)
            for k, c in FOLDER_KINDS.items()]


def _export_argv(d: Path, ckpt: Path, *extra: str, onnx: Path | None = None) -> list[str]:
    return ["export", str(ckpt), "--onnx", str(onnx or d / "m.onnx"), "--check-samples", "1", *extra]


def export_cases() -> list[Case]:
    """``mde export`` with bad sizes, hostile checkpoints and outputs it cannot write."""
    sizes = {"junk": "big", "100000x100000": "100000x100000", "33x65": "33x65", "0x0": "0x0", "-32x64": "-32x64",
             "4096x8192": "4096x8192", "a 5000-digit side": "9" * 5000 + "x64", "64x64x64": "64x64x64"}
    out = [Case("export", f"export --size {k}", lambda d, f, v=v: _export_argv(d, f.checkpoint, "--size", v), (BAD,))
           for k, v in sizes.items()]
    ckpts: dict[str, tuple[Callable[[Path, Fixture], Path], tuple[int, ...]]] = {
        "random bytes": (lambda d, f: _ckpt(d, os.urandom(4096)), (BAD,)),
        "a pickle": (lambda d, f: _ckpt(d, __import__("pickle").dumps({"model": {}})), (BAD,)),
        "input_size 100000^2": (lambda d, f: _ckpt(d, safetensors_with(
            f.checkpoint, lambda m: {**m, "input_size": [100_000, 100_000]})), (BAD,)),
        "metadata nested 100k deep": (lambda d, f: _ckpt(d, safetensors_with(
            f.checkpoint, lambda m: nested_json(100_000))), (BAD,)),
        "NaN weights": (lambda d, f: _ckpt(d, tensor_edit(f.checkpoint, fill=float("nan"))), (BAD,)),
        "model_config of another size": (lambda d, f: _ckpt(d, safetensors_with(
            f.checkpoint, lambda m: {**m, "model_config": {**m["model_config"], "name": "effnet-b1-wasp"}})), (BAD,)),
        "missing": (lambda d, f: d / "absent.safetensors", (MISSING,)),
        "a directory": (lambda d, f: _mkdir(d / "ck.safetensors"), (BAD,)),
    }
    out += [Case("export", f"export a checkpoint: {k}", lambda d, f, m=m: _export_argv(d, m(d, f)), c)
            for k, (m, c) in ckpts.items()]
    outs: dict[str, tuple[Callable[[Path, Fixture], Path], tuple[int, ...]]] = {
        "a directory": (lambda d, f: _mkdir(d / "m.onnx"), (BAD,)),
        "not named .onnx": (lambda d, f: d / "m.safetensors", (BAD,)),
        "under a file": (lambda d, f: _write(d / "file", "x") / "m.onnx", (BAD,)),
        "under /proc": (lambda d, f: Path("/proc/mde-hostile/m.onnx"), (MISSING, IO)),
        "the checkpoint itself renamed .onnx": (lambda d, f: Path(str(shutil.copy(f.checkpoint, d / "ck.onnx"))),
                                                (OK, BAD)),
    }
    out += [Case("export", f"export --onnx {k}", lambda d, f, m=m: _export_argv(d, f.checkpoint, onnx=m(d, f)), c,
                 timeout=300) for k, (m, c) in outs.items()]
    out.append(Case("export", "export --check-samples 0", lambda d, f: [
        "export", str(f.checkpoint), "--onnx", str(d / "m.onnx"), "--check-samples", "0"], (BAD,)))
    return out


def _predict(d: Path, f: Fixture, *inputs: str, model: Path | None = None, out: Path | None = None) -> list[str]:
    return ["predict", "--checkpoint", str(model or f.checkpoint), "--out", str(out or d / "pred"), "--no-progress",
            *inputs]


def predict_folder_cases() -> list[Case]:
    """``mde predict --folder DIR`` on hostile folders."""
    def folder(d: Path, kind: str, f: Fixture) -> Path:
        from mde import _native

        p = _mkdir(d / "frames")
        if kind == "an empty folder":
            return p
        if kind == "a missing folder":
            return d / "absent"
        if kind == "a file":
            return _write(d / "file.png", "x")
        _native.write_png(p / "a.png", np.zeros((32, 64, 3), np.uint8))
        if kind == "a link out into the canary":
            _symlink(p / "b.png", f.canary / "frame.png")
        elif kind == "a link to a directory out":
            _symlink(p / "c.png", f.canary / "outdir")
        elif kind == "a folder of junk":
            (p / "a.png").unlink()
            for i, data in enumerate((b"", b"junk", os.urandom(100), png(64, 32)[:50])):
                replace(p / f"j{i}.png", data)
        elif kind == "a FIFO named .png":
            os.mkfifo(p / "b.png")
        elif kind == "a folder named .png":
            _mkdir(p / "b.png")
        elif kind == "a PNG declaring 100000^2":
            replace(p / "b.png", png(100_000, 100_000))
        elif kind == "a JPEG declaring 60000^2":
            replace(p / "b.jpg", jpeg_declaring(60_000, 60_000))
        elif kind == "a non-UTF-8 file name":
            _native.write_png(Path(os.fsdecode(os.fsencode(p) + b"/\xff\xfe.png")), np.zeros((32, 64, 3), np.uint8))
        elif kind == "a dangling link":
            _symlink(p / "b.png", d / "nowhere.png")
        elif kind == "one image":
            pass
        elif kind == "only hidden files":
            (p / "a.png").rename(p / ".a.png")
        else:
            raise AssertionError(kind)
        return p

    kinds = {"an empty folder": (BAD,), "a link out into the canary": (BAD,), "a missing folder": (MISSING,),
             "a file": (BAD,), "a link to a directory out": (BAD,), "a folder of junk": (BAD,),
             "a FIFO named .png": (OK, BAD), "a folder named .png": (OK,), "a PNG declaring 100000^2": (BAD,),
             "a JPEG declaring 60000^2": (BAD,), "a non-UTF-8 file name": (OK, BAD), "a dangling link": (OK, BAD),
             "only hidden files": (BAD,)}
    out = [Case("predict-folder", f"predict --folder {k}",
                lambda d, f, k=k: _predict(d, f, "--folder", str(folder(d, k, f))), c) for k, c in kinds.items()]
    out += [Case("predict-folder", "predict --folder, --out a file", lambda d, f: _predict(
                d, f, "--folder", str(folder(d, "one image", f)), out=_write(d / "o", "x")), (BAD,)),
            Case("predict-folder", "predict --folder, --out under /proc", lambda d, f: _predict(
                d, f, "--folder", str(folder(d, "one image", f)), out=Path("/proc/mde-hostile")), (MISSING, IO)),
            Case("predict-folder", "predict --folder, --out inside it", lambda d, f: _predict(
                d, f, "--folder", str(folder(d, "one image", f)), out=d / "frames" / "pred"), (OK, BAD))]
    return out


def video_cases() -> list[Case]:
    """``mde predict`` on hostile video files (PyAV)."""
    def video(d: Path, kind: str) -> Path:
        if kind == "garbage bytes named .mp4":
            return _write_bytes(d / "v.mp4", os.urandom(8192))
        if kind == "a text file named .mp4":
            return _write(d / "v.mp4", "hello, not a video\n")
        if kind == "an empty .mp4":
            return _write_bytes(d / "v.mp4", b"")
        if kind == "missing":
            return d / "absent.mkv"
        if kind == "a directory named .mp4":
            return _mkdir(d / "v.mp4")
        if kind == "a FIFO named .mp4":
            os.mkfifo(d / "v.mp4")
            return d / "v.mp4"
        v = _mp4(d / "full.mp4", frames=6)
        if kind == "truncated":
            return _write_bytes(d / "v.mp4", v.read_bytes()[: v.stat().st_size // 2])
        if kind == "header only":
            return _write_bytes(d / "v.mp4", v.read_bytes()[:64])
        if kind == "bytes flipped":
            return _write_bytes(d / "v.mp4", flipped(v.read_bytes()))
        if kind == "an mp4 named .png":
            return Path(shutil.copy(v, d / "v.png"))
        if kind == "an MJPEG AVI declaring 60000^2":
            return _avi_declaring(d / "v.avi", 60_000, 60_000)
        raise AssertionError(kind)

    kinds = {"garbage bytes named .mp4": (BAD,), "a text file named .mp4": (BAD,), "an empty .mp4": (BAD,),
             "missing": (MISSING,), "a directory named .mp4": (BAD,), "a FIFO named .mp4": (BAD,),
             "truncated": (OK, BAD), "header only": (BAD,), "bytes flipped": (OK, BAD), "an mp4 named .png": (BAD,),
             "an MJPEG AVI declaring 60000^2": (BAD,)}
    out = [Case("video", f"predict a video: {k}", lambda d, f, k=k: _predict(d, f, str(video(d, k))), c)
           for k, c in kinds.items()]
    out.append(Case("video", "predict a video: --every 0", lambda d, f: _predict(
        d, f, "--every", "0", str(_mp4(d / "v.mp4"))), (BAD,)))
    out.append(Case("video", "predict a video: --grid", lambda d, f: _predict(
        d, f, "--grid", str(_mp4(d / "v.mp4"))), (BAD,)))
    return out


def onnx_cases() -> list[Case]:
    """``mde predict`` with hostile ``.onnx`` models (small graphs made with onnx.helper)."""
    bad_meta = {
        "input_size 100000x100000": _onnx_meta(mde_input_size="100000x100000"),
        "input_size junk": _onnx_meta(mde_input_size="x" * 10_000),
        "input_size 0x0": _onnx_meta(mde_input_size="0x0"),
        "input_size a 5000-digit side": _onnx_meta(mde_input_size="9" * 5000 + "x64"),
        "mean of two numbers": _onnx_meta(mde_mean="[0.5, 0.5]"),
        "mean NaN": _onnx_meta(mde_mean="[NaN, 0, 0]"),
        "std zero": _onnx_meta(mde_std="[0, 1, 1]"),
        "std nested 100k deep": _onnx_meta(mde_std=nested_json(100_000)),
        "kind unknown": _onnx_meta(mde_kind="normals"),
        "format version from the future": _onnx_meta(mde_format_version="99"),
        "input name another": _onnx_meta(mde_input_name="pixels"),
        "output name another": _onnx_meta(mde_output_name="nope"),
        "dynamic_batch junk": _onnx_meta(mde_dynamic_batch="maybe"),
        "no mde.input_size": _onnx_meta(mde_input_size=None),
    }
    models: dict[str, tuple[Callable[[Path, Fixture], Path], tuple[int, ...]]] = {
        "random bytes named .onnx": (lambda d, f: _write_bytes(d / "m.onnx", os.urandom(4096)), (BAD,)),
        "an empty .onnx": (lambda d, f: _write_bytes(d / "m.onnx", b""), (BAD,)),
        "a text file named .onnx": (lambda d, f: _write(d / "m.onnx", "ir_version: 8\n"), (BAD,)),
        "a valid tiny export": (lambda d, f: tiny_onnx(d / "m.onnx"), (OK,)),
        "an onnx without mde metadata": (lambda d, f: tiny_onnx(d / "m.onnx", meta={}), (BAD,)),
        "another program's metadata": (lambda d, f: tiny_onnx(d / "m.onnx", meta={"format": "x"}), (BAD,)),
        "truncated": (lambda d, f: _write_bytes(d / "m.onnx", tiny_onnx(d / "full.onnx").read_bytes()[:200]), (BAD,)),
        "graph input of another size": (lambda d, f: tiny_onnx(d / "m.onnx", _onnx_meta(), size=(64, 64)), (BAD,)),
        "graph output of 3 channels": (lambda d, f: tiny_onnx(d / "m.onnx", out_channels=3), (BAD,)),
        "external data in the canary": (lambda d, f: tiny_onnx(d / "m.onnx", external=f.canary / "secret.txt"),
                                        (BAD,)),
        "external data ../ out": (lambda d, f: tiny_onnx(d / "m.onnx", external=Path("../../canary/secret.txt")),
                                  (BAD,)),
        "external data beside it": (lambda d, f: tiny_onnx(d / "m.onnx", external=Path(
            _write_bytes(d / "bias.bin", struct.pack("<f", 1.0)).name)), (OK,)),
        "external data a link beside it into the canary": (lambda d, f: tiny_onnx(d / "m.onnx", external=Path(
            _symlink(d / "bias.bin", f.canary / "secret.txt").name)), (BAD,)),
        "a sparse 3 GB file": (lambda d, f: _sparse(d / "m.onnx", 3 << 30), (BAD,)),
        "a directory named .onnx": (lambda d, f: _mkdir(d / "m.onnx"), (BAD,)),
        "missing": (lambda d, f: d / "absent.onnx", (MISSING,)),
        "a FIFO named .onnx": (lambda d, f: _fifo(d / "m.onnx"), (BAD,)),
    }
    for k, meta in bad_meta.items():
        models[f"metadata {k}"] = (lambda d, f, meta=meta: tiny_onnx(d / "m.onnx", meta), (BAD,))
    out = [Case("onnx", f"predict --checkpoint x.onnx: {k}", lambda d, f, m=m: _predict(d, f, str(f.image),
                                                                                        model=m(d, f)), c)
           for k, (m, c) in models.items()]
    out.append(Case("onnx", "predict --checkpoint x.onnx: --flip on a depth model", lambda d, f: _predict(
        d, f, "--flip", str(f.image), model=tiny_onnx(d / "m.onnx")), (OK, BAD)))
    out.append(Case("onnx", "predict --checkpoint x.onnx: a video", lambda d, f: _predict(
        d, f, str(_mp4(d / "v.mp4")), model=tiny_onnx(d / "m.onnx")), (OK,)))
    return out


def _sparse(p: Path, size: int) -> Path:
    with open(p, "wb") as fh:
        fh.truncate(size)
    return p


def _fifo(p: Path) -> Path:
    os.mkfifo(p)
    return p


DEPLOY_CLASSES = ("folder", "export", "predict-folder", "video", "onnx")


def all_cases() -> list[Case]:
    return (help_cases() + checkpoint_cases() + config_cases() + manifest_cases() + image_cases() + kitti_cases()
            + lock_cases() + output_cases() + signal_cases() + disk_full_cases() + deploy_cases())


def deploy_cases() -> list[Case]:
    """The classes of the commands added after the first campaign (DEPLOY_CLASSES)."""
    return folder_cases() + export_cases() + predict_folder_cases() + video_cases() + onnx_cases()
