#!/usr/bin/env python
"""What holding shards to their manifest's sha256 costs (docs/shards.md, "Integrity").

Writes a prepared-schema dataset (synthetic 256×512 frames, uncompressed and zstd), then, in
fresh processes (the registry of verified files is per process), alternating rounds:

* ``hash``: the verification pass alone, every shard through ``mde._native.check_shard``;
* ``epoch``: open a ``ShardLoader`` (augment="student", 2 threads) and run its first epoch, with
  ``MDE_VERIFY=0`` and with the default (each shard hashed once, on the worker thread that first
  reads it), and the second epoch in the same process (nothing left to hash).

Files stay in the page cache (each is read once before timing). The LAST line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CHILD = r"""
import json, os, sys, time
from pathlib import Path
d, what = Path(sys.argv[1]), sys.argv[2]
if what == "hash":
    from mde import _native
    from mde.format import Manifest
    m = Manifest.read(d)
    t0 = time.perf_counter()
    for e in m.shards:
        _native.check_shard(str(d / e.file), bytes=e.bytes, sha256=e.sha256)
    print(json.dumps({"hash_s": time.perf_counter() - t0, "hashes": _native.shard_hashes_computed()}))
else:
    from mde import _native
    from mde.data import ShardLoader
    t0 = time.perf_counter()
    ld = ShardLoader(d, 8, augment="student", threads=2, seed=0)
    t_open = time.perf_counter() - t0
    n = sum(len(b["keys"]) for b in ld)
    t1 = time.perf_counter() - t0 - t_open
    ld.set_epoch(1)
    t2 = time.perf_counter()
    sum(len(b["keys"]) for b in ld)
    t2 = time.perf_counter() - t2
    print(json.dumps({"open_s": t_open, "epoch1_s": t1, "epoch2_s": t2, "samples": n,
                      "hashes": _native.shard_hashes_computed()}))
"""


def child(d: Path, what: str, verify: bool) -> dict:
    env = dict(os.environ)
    env.pop("MDE_VERIFY", None)
    if not verify:
        env["MDE_VERIFY"] = "0"
    out = subprocess.run([sys.executable, "-c", CHILD, str(d), what], env=env, check=True, capture_output=True,
                         text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=256)
    ap.add_argument("--shard-rows", type=int, default=32)
    ap.add_argument("--size", default="256x512")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--dir", type=Path, default=None, help="where to write the data (default: a temp dir)")
    a = ap.parse_args()
    h, w = (int(x) for x in a.size.split("x"))
    from mde.data.synth import write_split

    root = Path(a.dir or tempfile.mkdtemp(prefix="mde-bench-verify-"))
    result: dict = {"rows": a.rows, "size": a.size, "shard_rows": a.shard_rows}
    for comp in (None, "zstd"):
        d = root / str(comp)
        if not (d / "manifest.json").exists():
            write_split(d, a.rows, h, w, shard_rows=a.shard_rows, batch_rows=16, compression=comp)
        mb = sum(p.stat().st_size for p in d.glob("*.arrow")) / 2**20
        for p in d.glob("*.arrow"):
            p.read_bytes()  # into the page cache
        runs: dict[str, list[dict]] = {"hash": [], "off": [], "on": []}
        for _ in range(a.rounds):
            runs["hash"].append(child(d, "hash", True))
            runs["off"].append(child(d, "epoch", False))
            runs["on"].append(child(d, "epoch", True))
        med = lambda k, key: statistics.median(r[key] for r in runs[k])  # noqa: E731
        name = str(comp or "none")
        r = {
            "mib": round(mb, 1),
            "hash_s": round(med("hash", "hash_s"), 3),
            "hash_mib_per_s": round(mb / med("hash", "hash_s")),
            "open_s_off": round(med("off", "open_s"), 3), "open_s_on": round(med("on", "open_s"), 3),
            "epoch1_s_off": round(med("off", "epoch1_s"), 3), "epoch1_s_on": round(med("on", "epoch1_s"), 3),
            "epoch2_s_on": round(med("on", "epoch2_s"), 3),
            "hashes_on": runs["on"][0]["hashes"], "hashes_off": runs["off"][0]["hashes"],
        }
        r["first_epoch_overhead_pct"] = round(100 * (r["epoch1_s_on"] / r["epoch1_s_off"] - 1), 1)
        r["hash_vs_epoch_pct"] = round(100 * r["hash_s"] / r["epoch1_s_off"], 1)
        # Over a run of 20 epochs (the pass is once per process).
        r["overhead_20_epochs_pct"] = round(
            100 * (r["epoch1_s_on"] - r["epoch1_s_off"]) / (r["epoch1_s_off"] + 19 * r["epoch2_s_on"]), 1)
        result[name] = r
        print(f"{name}: {mb:.0f} MiB in {len(list(d.glob('*.arrow')))} shards; hash all {r['hash_s']:.3f} s "
              f"({r['hash_mib_per_s']} MiB/s); open {r['open_s_off']:.3f} / {r['open_s_on']:.3f} s; "
              f"epoch 1 {r['epoch1_s_off']:.2f} s with MDE_VERIFY=0, {r['epoch1_s_on']:.2f} s verified "
              f"({r['first_epoch_overhead_pct']:+.1f} %), epoch 2 {r['epoch2_s_on']:.2f} s", flush=True)
    print(json.dumps(result))


if __name__ == "__main__":
    t = time.time()
    main()
    print(f"# {time.time() - t:.0f} s", file=sys.stderr)
