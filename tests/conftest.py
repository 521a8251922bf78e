"""Shared fixtures. The real KITTI sample lives in ../shared/data (never committed: CC BY-NC-SA);
tests that need it skip when it is absent, except under CI=true, where absence is a failure."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("MDE_SHARED_DATA", ROOT.parent / "shared" / "data"))
IN_CI = os.environ.get("CI", "").lower() == "true"


def _need(p: Path) -> Path:
    if not p.exists():
        if IN_CI:
            pytest.fail(f"CI=true but the KITTI sample data is missing: {p}")
        pytest.skip(f"KITTI sample data not available: {p}")
    return p


@pytest.fixture(scope="session")
def kitti_raw() -> Path:
    return _need(SHARED / "kitti_raw_sample")


@pytest.fixture(scope="session")
def kitti_annotated() -> Path:
    return _need(SHARED / "kitti_depth_annotated_sample")


@pytest.fixture(scope="session")
def shared_splits() -> Path:
    return _need(SHARED / "splits")


@pytest.fixture(scope="session")
def synthetic_world(tmp_path_factory) -> Path:
    """A small synthetic KITTI-format world shared by the data tests (3 drives × 3 frames)."""
    from mde.synthetic import make_synthetic

    root = tmp_path_factory.mktemp("synthetic")
    make_synthetic(root, drives=4, frames=3, seed=3, annotated=True, progress=False)
    return root
