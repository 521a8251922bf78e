"""Corruption never passes silently (docs/shards.md, "Integrity").

A seeded campaign on real shards (the KITTI sample frames prepared with ``prepare``, and
pseudo-label generations written by the Rust ``PseudoWriter``), for every compression: bit flips,
zeroed runs, truncation and shards swapped in from another split (or a sibling of the same size),
each read by the loader end to end, ``read_pseudo`` (native and Python), the evaluation reader and
``mde inspect``. Every corrupted file must give a ``VerifyError`` naming it (exit 4 for inspect),
every batch or row handed out before the error must be the pristine one, and nothing may crash or
hang. With the sha256 pass off (``MDE_VERIFY=0``), the Rust readers are fuzzed on the same
corruptions: any outcome but a crash, a hang or an error of another kind than mde's is a failure.

The campaign runs in a child process (a crash or a hang there is reported with the trial it was
in, instead of taking pytest down), one per compression. ``MDE_CORRUPTION_TRIALS`` (default 1)
is the number of trials per reader, corruption kind and compression.
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
DATE = "2011_09_26"
D9 = f"{DATE}/{DATE}_drive_0009_sync"
D1 = f"{DATE}/{DATE}_drive_0001_sync"
KINDS = ("bitflip", "zeros", "truncate", "swap")
READERS = ("loader", "read_pseudo", "read_pseudo_py", "eval", "inspect")
FUZZ_READERS = ("loader", "read_pseudo")  # the Rust readers, with MDE_VERIFY=0
COMPRESSIONS = ("none", "lz4", "zstd")
TRIALS = int(os.environ.get("MDE_CORRUPTION_TRIALS", "1"))


# --- the data: real frames, prepared; pseudo-label generations -----------------------------------

def make_world(raw: Path, out: Path, compression: str) -> Path:
    """A prepared dataset of the sample frames (labeled 4, unlabeled 6 rows at 48×160; test 4 rows
    at native size), two rows a shard, one a record batch; ``gen_l`` / ``gen_u``: pseudo-labels for
    the labeled / unlabeled keys (the labeled split's real depth maps)."""
    from mde.data.synth import write_pseudo_split
    from mde.format import iter_rows
    from mde.kitti.prepare import PrepareConfig, prepare

    out.mkdir(parents=True)
    (out / "train.txt").write_text("".join(f"{D9} {f:010d} l\n" for f in (0, 1, 2, 3, 4, 16, 17)))
    (out / "test.txt").write_text(f"{D1} 0000000005 l\n{D1} 0000000005 r\n{D9} 0000000015 l\n{D9} 0000000015 r\n")
    prep = out / "prep"
    prepare(PrepareConfig(raw=raw, out=prep, train_split=str(out / "train.txt"), test_split=str(out / "test.txt"),
                          image_size=(48, 160), labeled_ratio="1:1", val=False, compression=compression,
                          shard_rows=2, batch_rows=1, workers=2, progress=False, train_gt="raw", test_gt="raw",
                          allow_overlap=True))
    rows = list(iter_rows(prep / "labeled"))
    depth = np.stack([r["depth"] for r in rows]).astype(np.float32)
    write_pseudo_split(out / "gen_l", [r["key"] for r in rows], depth, shard_rows=2, batch_rows=1,
                       compression=compression)
    ukeys = [r["key"] for r in iter_rows(prep / "unlabeled", ["key", "height", "width"])]
    write_pseudo_split(out / "gen_u", ukeys, np.resize(depth, (len(ukeys), *depth.shape[1:])), shard_rows=2,
                       batch_rows=1, compression=compression)
    return out


@pytest.fixture(scope="module")
def worlds(kitti_raw, tmp_path_factory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("corruption")
    return {c: make_world(kitti_raw, base / c, c) for c in COMPRESSIONS}


# --- the campaign (runs in the child process) ------------------------------------------------------

def digest(*arrays) -> str:
    h = hashlib.sha1()
    for a in arrays:
        h.update(b"-" if a is None else np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def read_loader(w: Path):
    from mde.data import ShardLoader, Source

    loader = ShardLoader([Source(w / "prep" / "labeled", depth_from=w / "gen_l"), Source(w / "prep" / "unlabeled")],
                         3, shuffle=True, drop_last=False, seed=7, threads=2, normalize="none", augment="default")
    for b in loader:
        yield digest(b["image"], b["depth"]) + " ".join(b["keys"])


def read_pseudo_native(w: Path):
    from mde import _native

    for p in sorted((w / "gen_l").glob("*.arrow")):
        yield digest(*[a for _, a in _native.read_pseudo(p)]) + p.name


def read_pseudo_py(w: Path):
    from mde.format.pseudo import read_pseudo

    out = read_pseudo(w / "gen_l")
    yield digest(*[out[k] for k in sorted(out)])


def read_eval(w: Path):
    from mde.scoring.testset import iter_test_rows

    for r in iter_test_rows(w / "prep"):
        yield digest(r["image"], r["depth"]) + r["key"]


READ = {"loader": read_loader, "read_pseudo": read_pseudo_native, "read_pseudo_py": read_pseudo_py,
        "eval": read_eval}
TARGETS = {  # which files each reader depends on
    "loader": ("prep/labeled", "prep/unlabeled", "gen_l"),
    "read_pseudo": ("gen_l",), "read_pseudo_py": ("gen_l",),
    "eval": ("prep/test",),
    "inspect": ("prep/labeled", "prep/unlabeled", "prep/test", "gen_l", "gen_u"),
}
DONORS = {"prep/labeled": "prep/unlabeled", "prep/unlabeled": "prep/labeled", "prep/test": "prep/labeled",
          "gen_l": "gen_u", "gen_u": "gen_l"}


def corrupt(rng: random.Random, kind: str, w: Path, target: Path) -> tuple[bytes, str]:
    """The corrupted bytes for ``target`` (never equal to the original) and what was done."""
    b = target.read_bytes()
    n = len(b)
    if kind == "bitflip":
        k = rng.randint(1, 8)
        out = bytearray(b)
        for i in rng.sample(range(n), k):
            out[i] ^= 1 << rng.randrange(8)
        return bytes(out), f"{k} bit(s) flipped"
    if kind == "zeros":
        for _ in range(1000):
            ln = min(n, rng.choice([1, 2, 8, 64, 512, 4096]))
            at = rng.randrange(n - ln + 1)
            if any(b[at:at + ln]):
                return b[:at] + bytes(ln) + b[at + ln:], f"{ln} bytes zeroed at {at}"
        raise AssertionError("no non-zero run found")
    if kind == "truncate":
        cut = rng.randrange(n)
        return b[:cut], f"truncated to {cut} of {n} bytes"
    # swap: a shard of another split, or (half the time) a sibling of the same split
    split = target.parent.relative_to(w).as_posix()
    siblings = [p for p in sorted(target.parent.glob("*.arrow")) if p != target]
    pool = siblings if siblings and rng.random() < 0.5 else sorted((w / DONORS[split]).glob("*.arrow"))
    donor = rng.choice(pool)
    d = donor.read_bytes()
    assert d != b
    same = " (same size)" if len(d) == n else ""
    return d, f"replaced by {donor.relative_to(w)}{same}"


def replace(path: Path, data: bytes) -> None:
    """A new file under the old name (a new inode: never the identity of the file it replaces)."""
    tmp = path.with_name(path.name + ".swap")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def run_reader(reader: str, w: Path, where: Path | None = None) -> dict:
    """What ``reader`` makes of the files under ``w``: the digests of the batches or rows it
    handed out, and its error. ``inspect`` inspects ``where`` (a shard or a split)."""
    from mde.errors import MdeError

    if reader == "inspect":
        from mde.format.inspect import inspect_path

        assert where is not None
        try:
            lines, ok = inspect_path(where)
            return {"units": [], "error": None if ok else "VerifyError", "code": 0 if ok else 4, "msg": "\n".join(lines)}
        except MdeError as e:
            return {"units": [], "error": type(e).__name__, "code": e.exit_code, "msg": str(e)}
    units = []
    try:
        for u in READ[reader](w):
            units.append(u)
        return {"units": units, "error": None, "msg": ""}
    except MdeError as e:
        return {"units": units, "error": type(e).__name__, "code": e.exit_code, "msg": str(e)}
    except Exception as e:  # noqa: BLE001 - reported as a failure, with its type
        return {"units": units, "error": "FOREIGN " + type(e).__name__, "msg": str(e)}


def campaign(w: Path, seed: int, trials: int, emit) -> None:
    rng = random.Random(seed)
    pristine = {r: run_reader(r, w) for r in READ}
    for r, res in pristine.items():
        assert res["error"] is None and res["units"], (r, res)
    plan = [(r, k, True) for r in READERS for k in KINDS for _ in range(trials)]
    plan += [(r, k, False) for r in FUZZ_READERS for k in KINDS if k != "swap" for _ in range(2 * trials)]
    for i, (reader, kind, verify) in enumerate(plan):
        files = [p for d in TARGETS[reader] for p in sorted((w / d).glob("*.arrow"))]
        target = rng.choice(files)
        data, how = corrupt(rng, kind, w, target)
        where = target if rng.random() < 0.5 else target.parent  # for inspect
        emit({"start": i, "reader": reader, "kind": kind, "verify": verify, "target": str(target.relative_to(w)),
              "how": how, **({"inspect": str(where.relative_to(w))} if reader == "inspect" else {})})
        original = target.read_bytes()
        replace(target, data)
        if verify:
            os.environ.pop("MDE_VERIFY", None)
        else:
            os.environ["MDE_VERIFY"] = "0"
        t0 = time.monotonic()
        try:
            res = run_reader(reader, w, where)
        finally:
            os.environ.pop("MDE_VERIFY", None)
            replace(target, original)
        ref = pristine.get(reader, {"units": []})["units"]
        res["wrong"] = sum(u != ref[j] if j < len(ref) else True for j, u in enumerate(res["units"]))
        res["silent"] = res["error"] is None
        res.pop("units")
        res["s"] = round(time.monotonic() - t0, 4)
        emit({"done": i, **res})


def worker(world: str, seed: str, trials: str) -> None:
    def emit(d: dict) -> None:
        sys.stdout.write(json.dumps(d) + "\n")
        sys.stdout.flush()

    campaign(Path(world), int(seed), int(trials), emit)
    emit({"finished": True})


# --- the tests -------------------------------------------------------------------------------------

def run_campaign(world: Path, seed: int, trials: int, timeout: float) -> tuple[list[dict], str]:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    env.pop("MDE_VERIFY", None)
    p = subprocess.Popen([sys.executable, __file__, "worker", str(world), str(seed), str(trials)], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)
    try:
        out, err = p.communicate(timeout=timeout)
        hung = False
    except subprocess.TimeoutExpired:
        p.kill()
        out, err = p.communicate()
        hung = True
    events = [json.loads(line) for line in out.splitlines() if line.startswith("{")]
    if hung or p.returncode != 0 or not events or not events[-1].get("finished"):
        last = next((e for e in reversed(events) if "start" in e), None)
        what = "hung" if hung else f"died with exit status {p.returncode}"
        pytest.fail(f"the campaign {what} in trial {last}\n{err[-3000:]}")
    return events, err


def summarise(events: list[dict]) -> dict[tuple[str, bool], dict[str, int]]:
    starts = {e["start"]: e for e in events if "start" in e}
    out: dict[tuple[str, bool], dict[str, int]] = {}
    for e in events:
        if "done" in e:
            s = starts[e["done"]]
            c = out.setdefault((s["reader"], s["verify"]), {"tried": 0, "detected": 0, "silent": 0, "wrong": 0})
            c["tried"] += 1
            c["detected"] += not e["silent"]
            c["silent"] += e["silent"]
            c["wrong"] += e["wrong"] > 0
    return out


@pytest.mark.parametrize("compression", COMPRESSIONS)
def test_corruption_campaign(worlds, compression):
    w = worlds[compression]
    events, _ = run_campaign(w, seed=1000 + COMPRESSIONS.index(compression), trials=TRIALS, timeout=300)
    starts = {e["start"]: e for e in events if "start" in e}
    failures = []
    for e in events:
        if "done" not in e:
            continue
        s = starts[e["done"]]
        name = Path(s["target"]).name
        if s["verify"]:
            ok = e["error"] == "VerifyError" and e["code"] == 4 and e["wrong"] == 0
            # The loader and the Rust readers name the path they were given; inspect a split's
            # shard by its file name under the split's.
            named = (str(w / s["target"]) in e["msg"]) if s["reader"] != "inspect" else (
                name in e["msg"] and Path(s["target"]).parent.name in e["msg"])
        else:
            ok = e["error"] is None or not e["error"].startswith("FOREIGN")
            named = e["error"] is None or name in e["msg"] or Path(s["target"]).parent.name in e["msg"]
        if not (ok and named):
            failures.append({**s, **e})
    counts = summarise(events)
    print(f"\n{compression}: " + "; ".join(f"{r}{'' if v else ' (MDE_VERIFY=0)'}: {c['detected']}/{c['tried']} detected"
                                         f"{', %d wrong' % c['wrong'] if c['wrong'] else ''}" for (r, v), c in counts.items()))
    assert not failures, json.dumps(failures[:5], indent=1)
    assert all(counts[(r, True)]["tried"] == len(KINDS) * TRIALS for r in READERS)


def test_verified_once_per_process_and_again_after_a_change(tmp_path, monkeypatch):
    from mde import _native
    from mde.data import ShardLoader
    from mde.data.synth import write_split
    from mde.format import Manifest, iter_rows
    from mde.format.integrity import hashes_computed

    monkeypatch.delenv("MDE_VERIFY", raising=False)
    d = tmp_path / "s"
    write_split(d, 12, 16, 32, shard_rows=4)
    n = len(Manifest.read(d).shards)
    h0 = hashes_computed()
    assert len(list(ShardLoader(d, 4))) == 3
    assert hashes_computed() - h0 == n  # each shard hashed once, before its first row
    list(ShardLoader(d, 4, seed=1))  # a second loader, and the Python readers: no new pass
    assert len(list(iter_rows(d))) == 12
    _native.read_shard(d / "part-00000.arrow")
    assert hashes_computed() - h0 == n
    # A file rewritten (same bytes: a new inode and times) is hashed again, once.
    p = d / "part-00001.arrow"
    replace(p, p.read_bytes())
    list(ShardLoader(d, 4))
    list(ShardLoader(d, 4))
    assert hashes_computed() - h0 == n + 1


def test_escape_hatch_skips_only_the_sha256(tmp_path, monkeypatch):
    from mde.data import ShardLoader
    from mde.data.synth import write_split
    from mde.errors import VerifyError
    from mde.format import iter_rows
    from mde.format.integrity import hashes_computed, sha256_enabled

    d = tmp_path / "s"
    write_split(d, 8, 16, 32, shard_rows=4)
    p = d / "part-00001.arrow"
    b = bytearray(p.read_bytes())
    b[len(b) // 2] ^= 0x10  # inside the image column: structurally fine, silently wrong
    replace(p, bytes(b))
    monkeypatch.setenv("MDE_VERIFY", "0")
    assert not sha256_enabled()
    h0 = hashes_computed()
    assert len(list(ShardLoader(d, 4))) == 2 and len(list(iter_rows(d))) == 8
    assert hashes_computed() == h0
    # Sizes are still checked with the hatch open.
    replace(p, bytes(b[:-1]))
    with pytest.raises(VerifyError, match="part-00001.arrow.*bytes but the manifest says"):
        ShardLoader(d, 4)
    replace(p, bytes(b))
    monkeypatch.delenv("MDE_VERIFY")
    with pytest.raises(VerifyError, match=r"part-00001.arrow: sha256 \w+ differs from the manifest"):
        list(ShardLoader(d, 4))
    with pytest.raises(VerifyError, match="part-00001.arrow"):
        list(iter_rows(d))


def test_inspect_names_the_differing_shard(tmp_path, capsys):
    from mde.cli import main
    from mde.data.synth import write_split

    d = tmp_path / "s"
    write_split(d, 8, 16, 32, shard_rows=4)
    assert main(["inspect", str(d / "part-00001.arrow")]) == 0
    p = d / "part-00001.arrow"
    shutil.copyfile(d / "part-00000.arrow", p)  # a sibling of the same size
    capsys.readouterr()
    assert main(["inspect", str(p)]) == 4
    assert "part-00001.arrow: differs from" in capsys.readouterr().out
    assert main(["inspect", str(d)]) == 4
    assert "part-00001.arrow: sha256 differs" in capsys.readouterr().out
    assert main(["inspect", "--quick", str(p)]) == 0  # sizes only


if __name__ == "__main__" and len(sys.argv) == 5 and sys.argv[1] == "worker":
    worker(*sys.argv[2:])
