"""``mde pseudo-label`` (mounted by mde.cli): its config from the same flags as ``mde train``.

Heavy imports (torch, timm) happen inside the run function, so ``mde --help`` stays fast.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from mde.errors import EXIT_OK
from mde.runlock import hold
from mde.train.cli import RUN_FLAGS, add_config, build_config, job_callbacks, print_config, teardown

__all__ = ["add_pseudo_arguments", "run_pseudo", "pseudo_job", "PSEUDO_FLAGS"]

PSEUDO_DESCRIPTION = """\
Run a teacher checkpoint (eval mode, no noise, no augmentation) over every frame of
DATA/unlabeled at its stored size and write the depth as a pseudo-label generation:
OUT/pseudo-RRRRR-of-WWWWW-PPPPP.arrow shards (uint16 depth·256, keyed like the source rows)
and OUT/manifest.json. Resumable per shard; under torchrun each rank labels every W-th frame.
"""


PSEUDO_FLAGS = {**RUN_FLAGS, "threads": "train.threads", "batch_size": "pseudo.batch_size",
                "shard_rows": "pseudo.shard_rows", "confidence": "pseudo.confidence",
                "compression": "pseudo.compression", "bf16": "pseudo.bf16"}


def add_pseudo_arguments(p: argparse.ArgumentParser) -> None:
    p.description = PSEUDO_DESCRIPTION
    p.add_argument("--teacher", required=True, type=Path, help="teacher checkpoint (checkpoint.safetensors of mde train)")
    p.add_argument("--data", required=True, type=Path, help="prepared dataset (or the split directory itself)")
    p.add_argument("--out", required=True, type=Path, help="output generation directory")
    p.add_argument("--split", default="unlabeled", help="split to label (default unlabeled)")
    p.add_argument("--generation", type=int, default=None, help="generation number (default teacher's + 1)")
    add_config(p, "thesis")
    p.add_argument("--confidence", nargs="?", const=True, default=None, choices=[True, "flip", "mc_dropout"],
                   metavar="{flip,mc_dropout}",
                   help="also store a per-pixel confidence: flip consistency (the default kind) or the agreement "
                        "of pseudo.mc_passes passes with the teacher's dropout on (= --set pseudo.confidence=KIND)")
    p.add_argument("--batch-size", type=int, default=None, help="= --set pseudo.batch_size=N (default 8)")
    p.add_argument("--shard-rows", type=int, default=None,
                   help="rows per shard file (= --set pseudo.shard_rows=N, default 512)")
    # No argparse choices: the config owns them (importing it here would slow `mde --help`).
    p.add_argument("--compression", default=None, help="zstd (default), lz4 or none (= --set pseudo.compression=...)")
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads (= --set train.threads=N; default: torch's choice)")
    p.add_argument("--bf16", action="store_const", const=True, default=None,
                   help="bf16 autocast on CUDA, coarser than the 1/256 m labels (= --set pseudo.bf16=true)")
    p.add_argument("--overwrite", action="store_true", help="replace a generation of another teacher in --out")


def run_pseudo(a: argparse.Namespace) -> int:
    from mde.pseudo.label import pseudo_label

    cfg = build_config(a, PSEUDO_FLAGS)
    if a.print_config:
        print_config(cfg)
        return EXIT_OK
    job = pseudo_job(a, cfg)
    with hold(a.out, "mde pseudo-label"):
        res = pseudo_label(job)
    from mde.train import ddp

    if ddp.is_main():
        state = "already complete" if res.already_complete else f"labelled {res.labeled_here} frames on rank 0"
        print(f"pseudo-labels generation {res.generation} in {res.out}: {res.rows} rows ({state}); "
              f"fingerprint {res.fingerprint[:12]}")
    teardown()
    return EXIT_OK


def pseudo_job(a: argparse.Namespace, cfg):  # (Namespace, Config) -> PseudoJob
    """The labelling job: its options from the config, its paths from the command line."""
    from mde.pseudo.label import PseudoJob

    p, t = cfg.pseudo, cfg.train
    return PseudoJob(
        teacher=a.teacher, data=a.data, out=a.out, split=a.split, generation=a.generation,
        batch_size=p.batch_size, shard_rows=p.shard_rows, confidence=p.confidence, mc_passes=p.mc_passes,
        compression=p.compression,
        device=t.device, amp=p.bf16, threads=t.threads, progress=t.progress, overwrite=a.overwrite,
        on_shard_written=job_callbacks(a).on_shard_written,
    )
