#!/usr/bin/env python
"""Rewrite the docs' key tables from the config schemas (mde.config.keys), or check them.

Each table sits between marker comments in its doc (``<!-- keys:NAME ... -->`` …
``<!-- /keys:NAME -->``); the defaults and notes come from the config classes, so a change there
is a change here. tests/test_key_tables.py fails when a doc and its schema disagree.

    PYTHONPATH=. .venv/bin/python tools/key_tables.py          # rewrite the docs
    PYTHONPATH=. .venv/bin/python tools/key_tables.py --check  # exit 1 naming each stale table
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Mapping
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _train() -> Mapping[str, type]:
    from mde.train.config import SECTIONS

    return SECTIONS


def _prepare() -> Mapping[str, type]:
    from mde.kitti.config import SECTION, PrepareConfig

    return {SECTION: PrepareConfig}


def _prepare_folder() -> Mapping[str, type]:
    from mde.folder.config import SECTION, FolderPrepareConfig

    return {SECTION: FolderPrepareConfig}


def _evaluate() -> Mapping[str, type]:
    from mde.eval.config import SECTION, EvaluateConfig

    return {SECTION: EvaluateConfig}


def _study() -> Mapping[str, type]:
    from mde.study.spec import ComparisonEntry, DataEntry, StudyFile, VariantEntry, WorldSpec

    return {"(top level)": StudyFile, "variants.NAME": VariantEntry, "data": DataEntry, "data.world": WorldSpec,
            "comparisons[i]": ComparisonEntry}


# (doc, block name, the sections it lists: imported when rendered, so --help needs no torch,
# one row per key?)
TABLES: list[tuple[str, str, Callable[[], Mapping[str, type]], bool]] = [
    ("docs/training.md", "train", _train, False),
    ("docs/datasets.md", "prepare", _prepare, True),
    ("docs/datasets.md", "prepare_folder", _prepare_folder, True),
    ("docs/evaluation.md", "evaluate", _evaluate, True),
    ("docs/study.md", "study", _study, False),
]


def rendered(doc: str) -> str:
    """``doc``'s text with every one of its tables as the schema renders it."""
    from mde.config.keys import key_table, replace_block

    text = (ROOT / doc).read_text(encoding="utf-8")
    for path, name, sections, per_key in TABLES:
        if path == doc:
            text = replace_block(text, name, key_table(sections(), per_key=per_key))
    return text


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="change nothing; exit 1 if a doc's table is stale")
    a = ap.parse_args(argv)
    stale = []
    for doc in dict.fromkeys(table[0] for table in TABLES):
        text = rendered(doc)
        if text != (ROOT / doc).read_text(encoding="utf-8"):
            stale.append(doc)
            if not a.check:
                (ROOT / doc).write_text(text, encoding="utf-8")
    verb = "stale" if a.check else "rewritten"
    for doc in stale:
        print(f"{doc}: key table {verb}")
    return 1 if a.check and stale else 0


if __name__ == "__main__":
    sys.exit(main())
