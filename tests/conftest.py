"""Shared fixtures. The real KITTI sample lives in ../shared/data (never committed: CC BY-NC-SA);
tests that need it skip when it is absent, except under CI=true (which `.ci/run` sets), where
absence is a failure. Under CI=true *every* skip fails, a module-level `importorskip` included:
a test that cannot run in CI is a test that cannot fail."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("MDE_SHARED_DATA", ROOT.parent / "shared" / "data"))
IN_CI = os.environ.get("CI", "").lower() == "true"
# MDE_FULL_TESTS=1: the long campaigns (the SIGKILL study, --jobs, the gpu_check dry run) at
# their full size; by default, and in CI, they run smaller with the same assertions on what
# they still exercise (tools/test.sh).
FULL = os.environ.get("MDE_FULL_TESTS", "") == "1"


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
def full() -> bool:
    """Whether the long campaigns run at full size (``MDE_FULL_TESTS=1``)."""
    return FULL


@pytest.fixture(scope="session")
def tiny_data(tmp_path_factory) -> Path:
    """Synthetic world → prepared dataset at 32x64: 16 labeled, 24 unlabeled, 8 val, 6 test
    images; the training, iterate, study, checkpoint, run-lock and confidence tests' data."""
    from mde.loop.demo import make_dataset

    return make_dataset(tmp_path_factory.getbasetemp() / "mde-train-tiny", drives=6, frames=6,
                        image_size=(32, 64), seed=1)


@pytest.fixture(scope="session")
def synthetic_world(tmp_path_factory) -> Path:
    """A small synthetic KITTI-format world shared by the data tests (3 drives × 3 frames)."""
    from mde.synthetic import make_synthetic

    root = tmp_path_factory.mktemp("synthetic")
    make_synthetic(root, drives=4, frames=3, seed=3, annotated=True, progress=False)
    return root


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    rep = outcome.get_result()
    if IN_CI and rep.skipped and not hasattr(rep, "wasxfail"):
        rep.outcome = "failed"
        rep.longrepr = f"CI=true forbids skipped tests: {rep.longrepr}"


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector):
    outcome = yield
    rep = outcome.get_result()
    if IN_CI and rep.skipped:  # a module-level importorskip / skip(allow_module_level=True)
        rep.outcome = "failed"
        rep.longrepr = f"CI=true forbids skipped test modules: {rep.longrepr}"
