#!/usr/bin/env python
"""The headline figures of tools/bench_all.sh's rounds, before against after: median [min, max]
over the rounds ``PREFIXbefore1..N`` and ``PREFIXafter1..N`` (each benchmark's last JSON line),
as a markdown table.

    python tools/bench_all_summary.py OUT [--prefix P] [--rounds N]
"""

from __future__ import annotations

import argparse
import json
import statistics as st
from pathlib import Path
from typing import Any

FIGURES = {
    "bench_iterate": ["pseudo_label.frames_per_s", "pseudo_label.baseline_frames_per_s",
                      "storage_smooth.arrow_zstd.write_ms", "storage_smooth.arrow_zstd.read_ms",
                      "storage_smooth.arrow_zstd.read_py_metres_ms", "storage_smooth.arrow_zstd.bytes"],
    "bench_prepare": ["prepare_mde_images_s", "prepare_baseline_images_s", "projection_rust_ms", "projection_numpy_ms"],
    "bench_loader": ["loader_1t_uncompressed_samples_s", "loader_2t_uncompressed_samples_s",
                     "loader_1t_zstd_cached_samples_s", "dataloader_1w_samples_s"],
    "bench_verify": ["none.hash_mib_per_s", "none.epoch1_s_on", "zstd.epoch1_s_on", "zstd.epoch2_s_on"],
    "bench_model": ["cpu_fwd_bwd_s_per_sample.b0", "train_step.mde_s_per_step", "train_step.baseline_s_per_step"],
}


def last_json(p: Path) -> dict[str, Any]:
    for line in reversed(p.read_text().splitlines()):
        if line.startswith("{"):
            return dict(json.loads(line))
    raise SystemExit(f"{p}: no JSON line (did the benchmark fail?)")


def figure(obj: Any, key: str) -> float | None:
    for part in key.split("."):
        if not isinstance(obj, dict) or part not in obj:
            return None
        obj = obj[part]
    return float(obj)


def fmt(x: float) -> str:
    return f"{x:.4g}"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out", type=Path)
    p.add_argument("--prefix", default="")
    p.add_argument("--rounds", type=int, default=3)
    a = p.parse_args()
    print("| benchmark | figure | before: median [min, max] | after: median [min, max] | after / before |")
    print("|---|---|---|---|---:|")
    for bench, keys in FIGURES.items():
        runs = {side: [last_json(a.out / f"{a.prefix}{side}{i}-{bench}.log") for i in range(1, a.rounds + 1)]
                for side in ("before", "after")}
        for key in keys:
            vals = {side: [figure(r, key) for r in rs] for side, rs in runs.items()}
            if any(v is None for vs in vals.values() for v in vs):
                continue  # a figure one version of the script does not report
            b = [float(v) for v in vals["before"] if v is not None]
            f = [float(v) for v in vals["after"] if v is not None]
            mb, mf = st.median(b), st.median(f)
            print(f"| {bench} | {key} | {fmt(mb)} [{fmt(min(b))}, {fmt(max(b))}] | {fmt(mf)} [{fmt(min(f))}, "
                  f"{fmt(max(f))}] | {mf / mb:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
