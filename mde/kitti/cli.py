"""``mde prepare-kitti``: argument wiring (mounted by mde.cli). Every flag is sugar for one key of
the ``prepare`` config (mde.kitti.config): its default is None ("not given"), and the config is
``--config FILE`` ⊕ ``--set prepare.KEY=VALUE`` ⊕ the flags given (a flag wins over a ``--set``
of the same key), so a default is written once, in the config class."""

from __future__ import annotations

import argparse
from pathlib import Path

from mde.argtypes import CAMERAS, image_size_value
from mde.errors import EXIT_OK

__all__ = ["DESCRIPTION", "FLAGS", "add_arguments", "build_config", "run"]

DESCRIPTION = """\
Turn KITTI raw drives into Arrow shards that training, pseudo-labelling and evaluation read.

Writes OUT/labeled/, OUT/unlabeled/, OUT/val/ and OUT/test/, each with part-00000.arrow, ... and
a manifest.json (rows and sha256 per shard, options, split lists), plus OUT/lists/*.txt and
OUT/prepare.json. The train list is partitioned by frame (both cameras of a frame on the same
side) with a seeded RNG into labeled : unlabeled at --labeled-ratio, plus a val share the size
of the labeled one; the defaults reproduce the thesis's 5,790 labeled / 34,736 unlabeled images
(and 5,790 val) from the BTS Eigen train list. Train images are resized to --image-size; test
images and GT stay at native resolution, as evaluation needs. With --annotated the test frames
are kept with both GTs: OUT/test/ (raw lidar, all 697 Eigen frames) and OUT/test-annotated/ (the
improved GT, the 652 that have it); `mde evaluate` and `mde iterate` score both (--test-gt).

Every option is a key of the `prepare` config: --config FILE (YAML/TOML/JSON with a `prepare:`
section), --set prepare.KEY=VALUE, and each flag below sets one key (the flag wins over a --set
of the same key); --print-config prints the resolved config, every key with its value.
The keys and their defaults: docs/datasets.md, "prepare-kitti's config".

Rerunning the same command resumes: finished shards are verified against the manifest (size
and sha256) and kept, missing or corrupt ones are rebuilt.

Exit codes: 0 done, 2 bad input or options, 3 missing input files, 5 disk full or permission
denied, 130 interrupted (rerun to resume). See the README.
"""

# argparse dest → the config key it is sugar for.
FLAGS = {name: f"prepare.{name}" for name in (
    "raw", "annotated", "out", "train_split", "test_split", "image_size", "labeled_ratio", "seed", "subset",
    "train_gt", "test_gt", "val", "labeled_drives", "val_drives", "sides", "compression", "compression_level",
    "shard_rows", "workers", "skip_missing", "allow_overlap", "progress")}


def _lines(path: str) -> list[str]:
    p = Path(path)
    if not p.is_file():
        raise argparse.ArgumentTypeError(f"{path}: no such file")
    return [line.strip() for line in p.read_text().splitlines() if line.strip() and not line.startswith("#")]


def add_arguments(p: argparse.ArgumentParser) -> None:
    from mde.kitti.splits import NAMED_SPLITS

    p.description = DESCRIPTION
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    names = ", ".join(NAMED_SPLITS)
    p.add_argument("--config", default=None, metavar="FILE",
                   help="YAML/TOML/JSON file with a `prepare:` section of keys (flags override it)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="set a config key, e.g. --set prepare.shard_rows=256 (repeatable)")
    p.add_argument("--print-config", action="store_true",
                   help="print the resolved config as YAML, every key with its value (defaults included), and exit")
    p.add_argument("--raw", type=Path, help="KITTI raw root (holds <date>/calib_*.txt and <date>/<drive>/); required")
    p.add_argument("--annotated", type=Path, help="annotated depth root (holds train/ and val/ with <drive>/proj_depth/...)")
    p.add_argument("--out", type=Path, help="output dataset directory; required")
    p.add_argument("--train-split", help=f"bundled name ({names}) or a file of `<date>/<drive> <frame> <l|r>` lines (default eigen-bts)")
    p.add_argument("--test-split", help="bundled name or file (default eigen: the 697 Eigen test frames)")
    p.add_argument("--image-size", type=image_size_value, help="stored train image size HxW (default 256x512, the thesis input), or 'native'")
    p.add_argument("--labeled-ratio", help="labeled : unlabeled frames (default 1:6, the thesis's ratio)")
    p.add_argument("--seed", type=int, help="seed of the labeled/unlabeled/val partition (default 0)")
    p.add_argument("--subset", type=float, metavar="FRACTION",
                   help="prepare a seeded FRACTION of the train list's frames, both cameras of a frame together "
                        "(e.g. 0.333: the thesis's third of Monodepth's split); uses --seed")
    p.add_argument("--train-gt", choices=["auto", "raw", "annotated"],
                   help="labels for labeled/val: annotated PNGs or projected raw lidar (camera z); auto (default) = annotated when --annotated is given")
    p.add_argument("--test-gt", choices=["auto", "both", "raw", "annotated"],
                   help="test GT, each kept as its own split at native resolution: raw = lidar forward distance in test/ "
                        "(every test frame: the Eigen 697 protocol), annotated = improved GT in test-annotated/ (only the "
                        "frames that have it, 652 of the Eigen 697; the others are listed in its manifest and reported by "
                        "evaluation), both; auto (default) = both when --annotated is given, else raw")
    p.add_argument("--no-val", dest="val", action="store_false", default=None, help="do not write the val split")
    p.add_argument("--labeled-drives", type=_lines, metavar="FILE", help="partition by drive: these drives (one per line) are labeled, the other train drives unlabeled")
    p.add_argument("--val-drives", type=_lines, metavar="FILE", help="with --labeled-drives: drives held out as val")
    p.add_argument("--cameras", choices=list(CAMERAS), help="cameras per frame (default both, as the thesis counts)")
    p.add_argument("--compression", choices=["zstd", "lz4", "none"], help="Arrow body compression (default zstd)")
    p.add_argument("--compression-level", type=int, metavar="N",
                   help="zstd level, 1-22 (default 1: camera frames are ~3%% larger than at zstd's usual 3, written ~3x faster)")
    p.add_argument("--shard-rows", type=int, help="rows per shard file (default 512)")
    p.add_argument("--workers", type=int, help="worker threads (default: available cores, at most 8)")
    p.add_argument("--skip-missing", action="store_true", default=None,
                   help="leave out images with missing files (listed in OUT/missing.txt) instead of failing")
    p.add_argument("--allow-overlap", action="store_true", default=None, help="allow train and test splits to share drives")
    p.add_argument("--no-progress", dest="progress", action="store_false", default=None, help="no progress bar")


def build_config(a: argparse.Namespace):  # -> PrepareConfig
    from mde.config.sections import load_cli_section
    from mde.kitti.config import SECTION, PrepareConfig

    values = {**vars(a), "sides": CAMERAS[a.cameras] if a.cameras else None}
    return load_cli_section(PrepareConfig, SECTION, a, FLAGS, values=values, required=("raw", "out"))


def run(a: argparse.Namespace) -> int:
    from mde.config.sections import dump_sections
    from mde.format.splitwriter import summary_line
    from mde.kitti.config import SECTION
    from mde.kitti.prepare import prepare

    cfg = build_config(a)
    if a.print_config:
        print(dump_sections({SECTION: cfg}), end="")
        return EXIT_OK
    s = prepare(cfg)
    print(summary_line(s))
    for k, v in s["missing_gt"].items():
        print(f"  {k}: {v} test frames have no GT of this kind (left out, listed in its manifest; evaluation reports them)")
    for k, v in s["null_depth"].items():
        print(f"  {k}: {v} images have no GT of this kind (stored as null depth; evaluation reports and excludes them)")
    for k, v in s["skipped"].items():
        print(f"  {k}: skipped {v} images with missing files (see {Path(s['out']) / 'missing.txt'})")
    return EXIT_OK
