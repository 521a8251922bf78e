#!/usr/bin/env bash
# The whole test suite: Rust core (no Python involved), Python lint and types, native stubs, then pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
bash tools/setup.sh
# Cargo reruns PyO3's build scripts, and rebuilds pyo3, numpy, mde-core and mde-py, when their
# PYO3_* environment differs from the one maturin built the extension with: give clippy and
# cargo test the same (maturin's interpreter config and extension-module mode; nothing here links
# or runs Python).
export PYO3_PYTHON=${PYO3_PYTHON:-$PWD/.venv/bin/python}
pyo3_config=$(ls target/maturin/pyo3-config-*.txt 2>/dev/null | head -n 1 || true)
if [ -n "$pyo3_config" ]; then
  export PYO3_CONFIG_FILE=${PYO3_CONFIG_FILE:-$PWD/$pyo3_config}
  export PYO3_BUILD_EXTENSION_MODULE=${PYO3_BUILD_EXTENSION_MODULE:-1}
fi
echo "== cargo fmt / clippy"
cargo fmt --all --check
cargo clippy --locked --workspace --all-targets -q -- -D warnings
echo "== cargo test (mde-core)"
# --workspace, not -p mde-core: cargo unifies dependency features over the selected packages, and
# only the workspace's set matches the extension setup.sh just built, so the dependencies are
# reused instead of rebuilt (-p mde-core rebuilt num-traits, syn, libc and all above them: ~8 min
# of CPU). mde-py has no tests (test = false). --lib --tests: the examples are not built here
# (clippy --all-targets has checked they compile; linking 7 example binaries cost ~7 min of CPU).
cargo test --locked --workspace --lib --tests
echo "== ruff / mypy (mde/ and tools/; settings in pyproject.toml)"
.venv/bin/python -m ruff check mde tools
.venv/bin/python -m mypy
echo "== stubtest mde._native"
.venv/bin/python -m mypy.stubtest mde._native
echo "== pytest"
# Test files run in parallel, one file per worker (module fixtures are built once), one worker
# per core and one more, up to 4: a worker spends about a third of its time waiting on the
# subprocesses its tests start (commands, SIGKILLs, DDP ranks), so cores + 1 keeps them busy
# (2 cores: pytest 508 s with 3 workers against 648 s with 2). Each worker's torch keeps to one
# thread. MDE_TEST_WORKERS=0 runs everything in this process (a debugger, -s, -x).
# MDE_FULL_TESTS=1 runs the long campaigns at full size (tests/conftest.py, README).
# pytest's exit 5 ("no tests collected") is non-zero and fails this script, as it should.
workers=${MDE_TEST_WORKERS:-$(.venv/bin/python -c 'import os; print(min(len(os.sched_getaffinity(0)) + 1, 4))')}
if [ "$workers" -gt 1 ]; then
  OMP_NUM_THREADS=${OMP_NUM_THREADS:-1} .venv/bin/python -m pytest -n "$workers" --dist loadfile "$@"
else
  .venv/bin/python -m pytest "$@"
fi
