"""Hostile and careless input (issue 22, first slice): the real CLI on hand-made bad files.

Each case exits with the README's documented code and no traceback, reads nothing outside the
directories it was given and writes nothing through a planted link: ``mde`` / ``--help``; the
run lock (a symlink, FIFO or directory at ``OUT/.mde.lock``; one writer per run tree); the
manifest path rule (absolute, ``..``, NUL, a symlink out, a duplicate, a wrong row count);
images declaring more pixels than ``MDE_MAX_IMAGE_PIXELS``; NaN/Inf weights; missing inputs.
"""

from __future__ import annotations

import io
import json
import os
import re
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest

from mde import runlock
from mde.cli import build_parser, main
from mde.errors import EXIT_BAD_INPUT, EXIT_MISSING_INPUT, EXIT_OK, EXIT_VERIFY_FAILED, InputError, ShardError

ROOT = Path(__file__).resolve().parents[1]
KEY = "2011_09_26/2011_09_26_drive_0002_sync 0000000000 l"


def _env(**extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    for k in ("RANK", "WORLD_SIZE", "LOCAL_RANK"):
        env.pop(k, None)
    env.update(extra)
    return env


def _mde(*argv: str, timeout: float = 120, **env: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "mde", *argv], env=_env(**env), capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


# --- 1. mde, mde --help, every subcommand's --help ---------------------------------------------


def test_bare_mde_and_help_print_usage_without_a_traceback():
    procs = {a: subprocess.Popen([sys.executable, "-m", "mde", *a], env=_env(), stdout=subprocess.PIPE,
                                 stderr=subprocess.STDOUT, text=True, cwd=ROOT)
             for a in ((), ("--help",))}  # both at once: each imports the whole CLI
    out = {a: (p.communicate(timeout=120)[0], p.returncode) for a, p in procs.items()}
    text, rc = out[()]
    assert rc in (0, 2) and "Traceback" not in text and "usage: mde" in text, text
    text, rc = out[("--help",)]
    assert rc == 0 and "Traceback" not in text and "usage: mde" in text, text
    assert "95 % intervals" in " ".join(text.split())  # the '%' that used to crash it


def test_help_does_not_import_torch():
    """`mde --help` is the first command a newcomer types: it builds every parser without torch
    (8.5 s of imports when the config module pulled mde.model's torch-backed names in)."""
    code = ("import sys; from mde.cli import build_parser; build_parser(); "
            "from mde.train.config import load_config; load_config('cpu-study'); "
            "print(sorted(m for m in sys.modules if m == 'torch' or m.startswith('torch.')))")
    out = subprocess.run([sys.executable, "-c", code], env=_env(), capture_output=True, text=True, cwd=ROOT,
                         timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "[]", out.stdout + out.stderr


def test_every_subcommand_help_exits_0(capsys):
    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    names = list(sub.choices)  # type: ignore[attr-defined]
    assert {"train", "iterate", "study", "evaluate", "predict", "inspect"} <= set(names)
    for name in names:
        with pytest.raises(SystemExit) as e:
            main([name, "--help"])
        out = capsys.readouterr()
        assert e.value.code == 0, name
        assert f"usage: mde {name}" in out.out and "Traceback" not in out.out + out.err, name


# --- 2. the run lock ------------------------------------------------------------------------------

HOLDER = """\
import sys, time
from mde import runlock
runlock.acquire(sys.argv[1], "mde holder-test")
print("held", flush=True)
time.sleep(600)
"""


@pytest.fixture
def hold_in_child():
    """``hold_in_child(path)``: a live process holding ``path``'s lock; returns its Popen."""
    procs: list[subprocess.Popen[str]] = []

    def start(path: Path) -> subprocess.Popen[str]:
        p = subprocess.Popen([sys.executable, "-c", HOLDER, str(path)], env=_env(), stdout=subprocess.PIPE, text=True)
        procs.append(p)
        assert p.stdout is not None and p.stdout.readline().strip() == "held", "holder did not start"
        return p

    yield start
    for p in procs:
        p.kill()
        p.wait()


def _prepare_argv(tmp: Path, out: Path) -> list[str]:
    return ["prepare-kitti", "--raw", str(tmp), "--out", str(out), "--no-progress"]  # the lock refuses first


def test_a_symlink_at_the_lock_is_refused_and_its_target_never_written(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    target = tmp_path / "precious.txt"
    target.write_text("keep me")
    (out / runlock.LOCK_NAME).symlink_to(target)
    with pytest.raises(InputError, match="symlink"):
        runlock.acquire(out, "mde train")
    assert main(_prepare_argv(tmp_path, out)) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "symlink" in err and "Traceback" not in err
    assert target.read_text() == "keep me"
    dangling = tmp_path / "out2"
    dangling.mkdir()
    (dangling / runlock.LOCK_NAME).symlink_to(tmp_path / "created-through-the-link")
    with pytest.raises(InputError, match="symlink"):
        runlock.acquire(dangling, "mde train")
    assert not (tmp_path / "created-through-the-link").exists()


def test_a_fifo_at_the_lock_does_not_hang(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    os.mkfifo(out / runlock.LOCK_NAME)
    # In a child with a timeout: a regression would block open() forever.
    code = ("import sys\nfrom mde import runlock\nfrom mde.errors import InputError\n"
            "try:\n    runlock.acquire(sys.argv[1], 'mde train')\nexcept InputError as e:\n"
            "    print('refused:', e)\n")
    r = subprocess.run([sys.executable, "-c", code, str(out)], env=_env(), capture_output=True, text=True, timeout=30)
    assert r.returncode == 0 and "refused:" in r.stdout and "not a regular file" in r.stdout, r.stdout + r.stderr
    assert runlock.read_holder(out) is None  # and reading the holder does not block either


def test_a_directory_at_the_lock_is_a_clear_error(tmp_path, capsys):
    out = tmp_path / "out"
    (out / runlock.LOCK_NAME).mkdir(parents=True)
    assert main(_prepare_argv(tmp_path, out)) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "is a directory" in err and runlock.LOCK_NAME in err and "Traceback" not in err


def test_an_output_that_is_a_file_is_a_clear_error(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    for out in (f, f / "under"):
        assert main(_prepare_argv(tmp_path, out)) == EXIT_BAD_INPUT
        err = capsys.readouterr().err
        assert str(out) in err and "Traceback" not in err


def test_a_run_inside_a_locked_tree_is_refused_naming_the_holder(tmp_path, hold_in_child):
    p = tmp_path / "run"
    holder = hold_in_child(p)
    with pytest.raises(runlock.RunLockedError,
                       match=f"{re.escape(str(p))} above it is in use by pid {holder.pid} .*mde holder-test"):
        runlock.acquire(p / "gen0", "mde train")
    assert not (p / "gen0").exists()  # the refused lock left nothing behind
    assert runlock.read_holder(p)["pid"] == holder.pid


@pytest.mark.parametrize("below", ["gen0", "runs/x"])
def test_a_run_above_a_locked_directory_is_refused(tmp_path, hold_in_child, below, capsys):
    p = tmp_path / "run"
    holder = hold_in_child(p / below)
    with pytest.raises(runlock.RunLockedError, match=f"{re.escape(str(p / below))} inside it is in use by pid {holder.pid}"):
        runlock.acquire(p, "mde iterate")
    assert main(_prepare_argv(tmp_path, p)) == EXIT_BAD_INPUT
    assert f"in use by pid {holder.pid}" in capsys.readouterr().err
    assert not (p / runlock.LOCK_NAME).exists() and runlock.read_holder(p / below)["pid"] == holder.pid


def test_own_nesting_and_stale_locks_in_the_tree_are_no_conflict(tmp_path):
    p = tmp_path / "run"
    (p / "gen0").mkdir(parents=True)
    (p / "gen0" / runlock.LOCK_NAME).write_text(json.dumps({"pid": 4194304, "host": "gone", "command": "mde train",
                                                            "started": 1.0}))  # a killed run's
    with runlock.hold(p, "mde iterate"):
        with runlock.hold(p / "gen0", "mde train"):  # iterate driving its own step
            assert runlock.read_holder(p / "gen0")["pid"] == os.getpid()
        with runlock.hold(p / "gen1" / "deeper", "mde train"):
            pass
    assert not (p / runlock.LOCK_NAME).exists()


# --- 3. the manifest path rule ------------------------------------------------------------------


def _write_shard(path: Path, rows: int = 1, h: int = 4, w: int = 8) -> dict:
    """A test shard (the evaluation reader's schema) and its manifest entry."""
    import pyarrow as pa

    from mde.format import sha256_file

    meta = {"format_version": 1, "split": "test", "depth_source": "annotated"}
    schema = pa.schema([("key", pa.utf8()), ("height", pa.int32()), ("width", pa.int32()),
                        ("image", pa.binary()), ("depth", pa.binary())], metadata={b"mde": json.dumps(meta).encode()})
    depth = np.full((h, w), 10 * 256, "<u2").tobytes()
    cols = {"key": [KEY.replace("0000000000", f"{i:010d}") for i in range(rows)], "height": [h] * rows,
            "width": [w] * rows, "image": [bytes(h * w * 3)] * rows, "depth": [depth] * rows}
    path.parent.mkdir(parents=True, exist_ok=True)
    with pa.OSFile(str(path), "wb") as sink, pa.ipc.new_file(sink, schema) as wr:
        wr.write_table(pa.table(cols, schema=schema))
    return {"file": path.name, "rows": rows, "bytes": path.stat().st_size, "sha256": sha256_file(path)}


@pytest.fixture
def hostile(tmp_path):
    """``make(case)``: DATA/test whose manifest is hostile in one way. The outside file is a valid
    shard whose entry matches it, so only the path rule can stop a reader from using it."""
    canary = tmp_path / "outside" / "x.arrow"
    good = _write_shard(canary)

    def make(case: str) -> tuple[Path, Path]:
        data = tmp_path / case / "data"
        split = data / "test"
        own = _write_shard(split / "part-00000.arrow")
        out = {**good}
        if case == "absolute":
            out["file"] = str(canary)
            entries = [out]
        elif case == "dotdot":
            (tmp_path / case / "x.arrow").write_bytes(canary.read_bytes())
            out["file"] = "../../x.arrow"
            entries = [out]
        elif case == "symlink":
            (split / "part-00001.arrow").symlink_to(canary)
            out["file"] = "part-00001.arrow"
            entries = [own, out]
        elif case == "nul":
            out["file"] = "part-00000.arrow\x00.txt"
            entries = [out]
        elif case == "duplicate":
            entries = [own, dict(own)]
        else:
            raise AssertionError(case)
        (split / "manifest.json").write_text(json.dumps({"rows": sum(e["rows"] for e in entries), "complete": True,
                                                          "shards": entries}))
        return data, split / "manifest.json"

    return make, canary


CASES = {"absolute": "not a plain file name", "dotdot": "not a plain file name", "symlink": "symlink that leads out",
         "nul": "NUL byte", "duplicate": "listed twice"}


@pytest.mark.parametrize("case", list(CASES))
def test_hostile_manifest_entries_are_refused_by_inspect_and_evaluate(case, hostile, tmp_path, capsys):
    make, canary = hostile
    data, manifest = make(case)
    preds = tmp_path / f"{case}.npz"
    np.savez(preds, **{KEY: np.ones((4, 8))})
    size = str(canary.stat().st_size)
    for argv in (["inspect", str(data / "test")], ["inspect", str(data)],
                 ["evaluate", "--predictions", str(preds), "--data", str(data), "--quiet"]):
        assert main(argv) == EXIT_BAD_INPUT, (case, argv)
        out = capsys.readouterr()
        text = out.out + out.err
        assert CASES[case] in text and str(manifest) in text and "Traceback" not in text, (case, text)
        assert size not in text and "rows in" not in out.out, (case, text)  # nothing of the outside file
    from mde.format import Manifest
    from mde.format.integrity import check_shard

    with pytest.raises(ShardError, match="shard entry"):  # the library readers' one check
        for e in Manifest.read(data / "test").shards:
            check_shard(data / "test", e)


def test_rule_helpers_and_inspect_checks_rows(tmp_path, capsys):
    from mde.format.paths import name_problem, resolve_entry

    for bad in ("", ".", "..", "/etc/passwd", "../x.arrow", "a/b.arrow", "a\\b.arrow", "a\x00", "x.arrow.tmp-1", 3):
        assert name_problem(bad) is not None, bad
    assert name_problem("part-00000.arrow") is None
    d = tmp_path / "d"
    d.mkdir()
    (d / "inside.arrow").write_bytes(b"x")
    (d / "link.arrow").symlink_to(d / "inside.arrow")  # a symlink inside the directory is fine
    assert resolve_entry(d, "link.arrow") == d / "link.arrow"
    (d / "up.arrow").symlink_to(d)  # the directory itself is not a file inside it
    with pytest.raises(ShardError, match="leads out"):
        resolve_entry(d, "up.arrow")

    split = tmp_path / "rows" / "test"
    e = _write_shard(split / "part-00000.arrow", rows=2)
    (split / "manifest.json").write_text(json.dumps({"rows": 3, "complete": True, "shards": [{**e, "rows": 3}]}))
    assert main(["inspect", str(split)]) == EXIT_VERIFY_FAILED
    assert "part-00000.arrow: 2 rows != manifest 3" in capsys.readouterr().out
    assert main(["inspect", str(split / "part-00000.arrow")]) == EXIT_VERIFY_FAILED
    assert "2 rows != manifest 3" in capsys.readouterr().out
    (split / "manifest.json").write_text(json.dumps({"rows": 2, "complete": True, "shards": [e]}))
    assert main(["inspect", str(split)]) == EXIT_OK


def test_a_manifest_linked_out_of_its_split_or_not_utf8_is_refused(hostile, tmp_path, capsys):
    """The manifest itself is a file of the split: a link to a manifest elsewhere is refused
    like a shard entry's; bytes that are not UTF-8 are a corrupt manifest, not a traceback. A
    split directory that is itself a link is followed (datasets spread over disks)."""
    make, canary = hostile
    data, manifest = make("duplicate")
    split = manifest.parent
    good = _write_shard(split / "part-00000.arrow")
    outside = canary.parent / "manifest.json"
    outside.write_text(json.dumps({"rows": 1, "complete": True, "shards": [good]}))
    manifest.unlink()
    manifest.symlink_to(outside)
    assert main(["inspect", str(split)]) == EXIT_BAD_INPUT
    assert "leads out" in capsys.readouterr().err
    manifest.unlink()
    manifest.write_bytes(b'{"shards": "\xff"}')
    assert main(["inspect", str(split)]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "not UTF-8" in err and "Traceback" not in err
    manifest.write_text(json.dumps({"rows": 1, "complete": True, "shards": [good]}))
    linked = tmp_path / "elsewhere-test"
    split.rename(linked)
    split.symlink_to(linked)
    assert main(["inspect", str(split)]) == EXIT_OK


# --- 4. bounded decoding ------------------------------------------------------------------------


def _png(width: int, height: int) -> bytes:
    """A tiny PNG whose IHDR declares width × height 8-bit RGB; one IDAT with a few compressed
    bytes (not enough for that size), valid CRCs."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\x00" * 64)) + chunk(b"IEND", b"")


def _jpeg(width: int, height: int) -> bytes:
    """A small real JPEG whose SOF0 header is patched to declare width × height."""
    from PIL import Image

    buf = io.BytesIO()
    Image.new("RGB", (16, 8)).save(buf, "JPEG")
    b = bytearray(buf.getvalue())
    sof = b.index(b"\xff\xc0")
    b[sof + 5:sof + 9] = struct.pack(">HH", height, width)
    return bytes(b)


@pytest.fixture(scope="module")
def b0_checkpoint(tmp_path_factory) -> Path:
    """A real (untrained) effnet-b0 checkpoint: what `mde predict` loads before reading images."""
    import warnings

    import torch

    from mde.model import ModelConfig, create_from_config
    from mde.format.checkpoint import save_atomic

    path = tmp_path_factory.mktemp("ckpt") / "b0.safetensors"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.manual_seed(0)
        cfg = ModelConfig(name="effnet-b0-wasp").to_dict()
        save_atomic({"model_config": cfg, "model": create_from_config(cfg).state_dict(), "input_size": [32, 64],
                     "generation": 0}, path)
    return path


def test_a_png_declaring_10_gigapixels_is_refused_by_predict_not_aborted(b0_checkpoint, tmp_path):
    bomb = tmp_path / "bomb.png"
    bomb.write_bytes(_png(100_000, 100_000))
    assert len(bomb.read_bytes()) < 100
    r = _mde("predict", "--checkpoint", str(b0_checkpoint), "--out", str(tmp_path / "o"), str(bomb))
    text = r.stdout + r.stderr
    assert r.returncode == EXIT_BAD_INPUT, text  # not 134 (abort on a 30 GB allocation)
    assert str(bomb) in text and "100000x100000" in text and "MDE_MAX_IMAGE_PIXELS" in text
    assert "Traceback" not in text and "memory allocation" not in text


def test_the_pixel_limit_follows_the_environment(tmp_path):
    small = tmp_path / "small.png"
    from mde import _native

    _native.write_png(small, np.zeros((8, 16, 3), np.uint8))
    code = ("import sys\nfrom mde import _native\nfrom mde.errors import InputError\n"
            "try:\n    print(_native.read_rgb_png(sys.argv[1]).shape)\nexcept InputError as e:\n"
            "    print('refused:', type(e).__name__, e)\n")
    run = lambda v: subprocess.run([sys.executable, "-c", code, str(small)], env=_env(MDE_MAX_IMAGE_PIXELS=v),  # noqa: E731
                                   capture_output=True, text=True, timeout=60).stdout
    assert run("128") == "(8, 16, 3)\n"
    assert run("127").startswith("refused: KittiFormatError") and "over the limit of 127" in run("127")
    assert "refused: InputError MDE_MAX_IMAGE_PIXELS=\"lots\"" in run("lots")
    assert _native.max_image_pixels() == int(os.environ.get("MDE_MAX_IMAGE_PIXELS") or 2**26)


def test_pillow_uses_the_same_limit(b0_checkpoint, tmp_path, capsys):
    from mde.eval.predict import load_rgb

    limit = 2**26
    huge = tmp_path / "huge.jpg"  # over twice the limit: Pillow's DecompressionBombError
    huge.write_bytes(_jpeg(60_000, 60_000))
    big = tmp_path / "big.jpg"  # over it, under twice it: Pillow only warns; mde refuses
    big.write_bytes(_jpeg(9_000, 9_000))
    assert 9_000 * 9_000 > limit
    for f in (huge, big):
        with pytest.raises(InputError, match=f"{f}: image too large.*MDE_MAX_IMAGE_PIXELS"):
            load_rgb(f)
    ok = tmp_path / "ok.jpg"
    ok.write_bytes(_jpeg(16, 8))
    assert load_rgb(ok).shape == (8, 16, 3)
    assert main(["predict", "--checkpoint", str(b0_checkpoint), "--out", str(tmp_path / "o"), str(huge)]) == 2
    err = capsys.readouterr().err
    assert "image too large" in err and str(huge) in err


# --- 5. NaN / Inf weights ---------------------------------------------------------------------


def _bad_weights_checkpoint(path: Path, value: float) -> Path:
    import torch

    from mde.format.checkpoint import save_atomic

    w = torch.ones(3, 3)
    w[1, 2] = value
    save_atomic({"model_config": {"name": "effnet-b0-wasp"}, "model": {"a.bias": torch.zeros(3), "b.weight": w,
                                                                       "c.weight": torch.full((2,), value)},
                 "input_size": [32, 64]}, path)
    return path


@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_non_finite_weights_are_refused_by_evaluate_predict_and_the_loader(value, tmp_path, capsys):
    from mde.predictor import load_checkpoint

    ck = _bad_weights_checkpoint(tmp_path / "bad.safetensors", value)
    with pytest.raises(InputError, match=r"bad.safetensors: weight 'b.weight' holds 1 non-finite"):
        load_checkpoint(ck)  # what pseudo-label's teacher is loaded with too
    image = tmp_path / "im.png"
    from mde import _native

    _native.write_png(image, np.zeros((8, 16, 3), np.uint8))
    data = tmp_path / "data"
    entry = _write_shard(data / "test" / "part-00000.arrow")
    (data / "test" / "manifest.json").write_text(json.dumps({"shards": [entry]}))
    for argv in (["evaluate", "--checkpoint", str(ck), "--data", str(data)],
                 ["predict", "--checkpoint", str(ck), "--out", str(tmp_path / "o"), str(image)]):
        assert main(argv) == EXIT_BAD_INPUT, argv
        err = capsys.readouterr().err
        assert str(ck) in err and "'b.weight'" in err and "Traceback" not in err


# --- 6. missing inputs are exit 3 -------------------------------------------------------------


def test_missing_image_and_checkpoint_exit_3(b0_checkpoint, tmp_path, capsys):
    image = tmp_path / "im.png"
    from mde import _native

    _native.write_png(image, np.zeros((8, 16, 3), np.uint8))
    gone = tmp_path / "gone.safetensors"
    data = tmp_path / "data"
    (data / "test" / "manifest.json").parent.mkdir(parents=True)
    (data / "test" / "manifest.json").write_text(json.dumps({"shards": [_write_shard(data / "test" / "part-00000.arrow")]}))
    cases = [
        (["predict", "--checkpoint", str(b0_checkpoint), "--out", str(tmp_path / "o"), str(tmp_path / "no.png")],
         "no.png: image not found"),
        (["predict", "--checkpoint", str(gone), "--out", str(tmp_path / "o"), str(image)], "gone.safetensors: checkpoint not found"),
        (["evaluate", "--checkpoint", str(gone), "--data", str(data)], "gone.safetensors: checkpoint not found"),
        (["evaluate", "--predictions", str(tmp_path / "no.npz"), "--data", str(data)], "no.npz: no such prediction"),
    ]
    for argv, needle in cases:
        assert main(argv) == EXIT_MISSING_INPUT, argv
        err = capsys.readouterr().err
        assert needle in err and "Traceback" not in err, (argv, err)
    # a directory where a file is needed is bad input, not missing
    assert main(["predict", "--checkpoint", str(b0_checkpoint), "--out", str(tmp_path / "o"), str(tmp_path)]) == 2
    assert "is not a file" in capsys.readouterr().err
    assert main(["evaluate", "--checkpoint", str(tmp_path), "--data", str(data)]) == 2
    assert "not a checkpoint file" in capsys.readouterr().err


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-q"]))


# --- 7. configs: missing, not UTF-8, an alias bomb; an unknown val split ---------------------------


def test_hostile_config_files(tmp_path, capsys):
    import time

    base = ["train", "--data", str(tmp_path), "--out", str(tmp_path / "o"), "--print-config"]
    assert main([*base, "--config", str(tmp_path / "missing.yaml")]) == EXIT_MISSING_INPUT
    assert "missing.yaml: no such file" in capsys.readouterr().err
    bad = tmp_path / "latin1.yaml"
    bad.write_bytes("train: {epochs: 3}  # caf\xe9\n".encode("latin-1"))
    assert main([*base, "--config", str(bad)]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "latin1.yaml: not UTF-8" in err and "Traceback" not in err
    # billion laughs under train.epochs: refused from the alias count, before anything expands
    lol = ["a: &a [lol, lol, lol, lol, lol, lol, lol, lol, lol]"]
    for i, (p, q) in enumerate(zip("abcdefgh", "bcdefghi")):
        lol.append(f"{q}: &{q} [{', '.join(['*' + p] * 9)}]")
    bomb = tmp_path / "bomb.yaml"
    bomb.write_text("\n".join(lol) + "\ntrain: {epochs: *i}\n")
    t0 = time.perf_counter()
    assert main([*base, "--config", str(bomb)]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert time.perf_counter() - t0 < 5 and "YAML aliases" in err and len(err) < 2000
    # a huge value that passes YAML gets a bounded message
    big = tmp_path / "big.yaml"
    big.write_text("train: {epochs: [" + ", ".join(["1"] * 50000) + "]}\n")
    assert main([*base, "--config", str(big)]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "train.epochs" in err and len(err) < 2000


def test_an_unknown_val_split_is_an_error_with_did_you_mean(tiny_data, tmp_path, capsys):
    argv = ["train", "--data", str(tiny_data), "--out", str(tmp_path / "o"), "--config", "tiny", "--no-progress",
            "--set", "train.epochs=1", "--set", "train.steps_per_epoch=1", "--set", "data.input_size=null"]
    assert main([*argv, "--set", "data.val_split=vall"]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "data.val_split 'vall'" in err and "did you mean 'val'" in err and "Traceback" not in err


def test_pseudo_label_into_its_own_source_split_is_refused(b0_checkpoint, tiny_data, tmp_path, capsys):
    import shutil

    data = tmp_path / "data"
    shutil.copytree(tiny_data / "unlabeled", data / "unlabeled")
    before = (data / "unlabeled" / "manifest.json").read_bytes()
    for out in (data / "unlabeled", data / "unlabeled" / "gen1", data):
        rc = main(["pseudo-label", "--teacher", str(b0_checkpoint), "--data", str(data), "--out", str(out),
                   "--overwrite"])
        err = capsys.readouterr().err
        assert rc == EXIT_BAD_INPUT and "overlaps the split it labels" in err and "Traceback" not in err, (out, err)
    assert (data / "unlabeled" / "manifest.json").read_bytes() == before


@pytest.mark.parametrize("field,value,says", [
    ("input_size", [100000, 100000], "input_size must be"), ("input_size", ["256", "512"], "input_size must be"),
    ("input_size", [1, 1], "input_size must be"), ("input_size", None, "input_size must be"),
    ("input_size", [64.7, 128.2], "input_size must be"), ("generation", "x", "generation must be"),
    ("generation", -1, "generation must be"), ("model_config", [1, 2], "model_config must be a mapping"),
    ("name", {"a": 1}, "name must be a string")])
def test_checkpoint_metadata_of_the_wrong_type_or_size_is_refused(field, value, says, tmp_path, capsys):
    import time

    import torch

    from mde.format.checkpoint import save_atomic

    ck = tmp_path / "meta.safetensors"
    meta = {"model_config": {"name": "effnet-b0-wasp"}, "model": {"w": torch.zeros(2)}, "input_size": [32, 64],
            field: value}
    save_atomic(meta, ck)
    image = tmp_path / "im.png"
    from mde import _native

    _native.write_png(image, np.zeros((8, 16, 3), np.uint8))
    t0 = time.perf_counter()
    assert main(["predict", "--checkpoint", str(ck), "--out", str(tmp_path / "o"), str(image)]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert says in err and str(ck) in err and "Traceback" not in err and time.perf_counter() - t0 < 30


def test_json_nested_100k_deep_is_refused_not_a_recursion_traceback(tmp_path, capsys):
    """Checkpoint metadata, a manifest and a metrics file whose JSON nests 100k deep (Python's
    parser raises RecursionError, which is no ValueError)."""
    import safetensors.numpy

    deep = "[" * 100_000 + "]" * 100_000
    ck = tmp_path / "deep.safetensors"
    ck.write_bytes(safetensors.numpy.save({"model/w": np.zeros(2, np.float32)}, metadata={"mde": deep}))
    image = tmp_path / "im.png"
    from mde import _native

    _native.write_png(image, np.zeros((8, 16, 3), np.uint8))
    assert main(["predict", "--checkpoint", str(ck), "--out", str(tmp_path / "o"), str(image)]) == EXIT_BAD_INPUT
    split = tmp_path / "data" / "test"
    split.mkdir(parents=True)
    (split / "manifest.json").write_text(deep)
    assert main(["inspect", str(split)]) == EXIT_BAD_INPUT
    (tmp_path / "m.json").write_text(deep)
    assert main(["plot", "--metrics", str(tmp_path / "m.json"), "--out", str(tmp_path / "p.png")]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "Traceback" not in err and "RecursionError" in err and str(ck) in err and "manifest.json" in err


@pytest.mark.parametrize("kv", ["data.threads=-1", "data.threads=100000", "train.threads=0", "data.prefetch=-3",
                                "train.seed=-5", "train.seed=1e23", "train.device=../../x",
                                "data.input_size=[100000,100000]"])
def test_config_values_that_would_crash_later_are_refused_up_front(kv, tmp_path, capsys):
    argv = ["train", "--data", str(tmp_path), "--out", str(tmp_path / "o"), "--config", "tiny", "--print-config"]
    assert main([*argv, "--set", kv]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert kv.split("=")[0] in err and "Traceback" not in err


def test_a_directory_given_as_an_output_file_and_a_json_record_of_the_wrong_shape(b0_checkpoint, tiny_data,
                                                                                  tmp_path, capsys):
    from mde.format import read_json_or_empty

    (tmp_path / "j").mkdir()
    rc = main(["evaluate", "--checkpoint", str(b0_checkpoint), "--data", str(tiny_data), "--json", str(tmp_path / "j")])
    err = capsys.readouterr().err
    assert rc == EXIT_BAD_INPUT and f"{tmp_path / 'j'}: Is a directory" in err and "Traceback" not in err
    # run.json / done.json holding a list (or a number) is no record: read as absent, not crashed on
    for text in ("[1, 2]", "3", '"x"'):
        (tmp_path / "run.json").write_text(text)
        assert read_json_or_empty(tmp_path / "run.json") == {}


def test_outputs_that_cannot_be_made_are_clear_errors(b0_checkpoint, tiny_data, tmp_path, capsys):
    """--out a file (mkdir's EEXIST), under /proc (ENOENT: it cannot be made there), a unix
    socket at the lock (ENXIO): exit codes of the README, no traceback."""
    import socket

    from mde import _native

    image = tmp_path / "im.png"
    _native.write_png(image, np.zeros((8, 16, 3), np.uint8))
    afile = tmp_path / "file"
    afile.write_text("x")
    assert main(["predict", "--checkpoint", str(b0_checkpoint), "--out", str(afile), str(image)]) == EXIT_BAD_INPUT
    assert main(["make-synthetic", "--out", str(afile), "--drives", "1", "--frames", "1", "--no-progress"]) \
        == EXIT_BAD_INPUT
    assert main(["predict", "--checkpoint", str(b0_checkpoint), "--out", "/proc/mde-test-out", str(image)]) \
        == EXIT_MISSING_INPUT
    run = tmp_path / "run"
    run.mkdir()
    s = socket.socket(socket.AF_UNIX)
    s.bind(str(run / ".mde.lock"))
    s.close()
    assert main(["train", "--data", str(tiny_data), "--out", str(run), "--config", "tiny"]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "Traceback" not in err and str(afile) in err and "/proc/mde-test-out" in err and ".mde.lock" in err


def test_a_record_batch_that_does_not_decompress_is_a_shard_error(tmp_path):
    """Flipped bytes inside a zstd body (the manifest's hash rewritten to match): the reader
    names the shard and the batch instead of pyarrow's OSError traceback."""
    import pyarrow as pa

    from mde.format.rows import iter_shard_rows

    path = tmp_path / "z.arrow"
    t = pa.table({"key": ["a"], "image": [np.random.default_rng(0).bytes(20000)]})
    with pa.OSFile(str(path), "wb") as sink, pa.ipc.new_file(
            sink, t.schema, options=pa.ipc.IpcWriteOptions(compression="zstd")) as wr:
        wr.write_table(t)
    b = bytearray(path.read_bytes())
    for i in range(400, 4400, 97):
        b[i] ^= 0xFF
    path.write_bytes(bytes(b))
    with pytest.raises(ShardError, match="z.arrow"):
        list(iter_shard_rows(path))
