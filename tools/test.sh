#!/usr/bin/env bash
# The whole test suite: Rust core (no Python involved), Python lint and types, native stubs, then pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
bash tools/setup.sh
echo "== cargo fmt / clippy"
cargo fmt --all --check
cargo clippy --locked --workspace --all-targets -q -- -D warnings
echo "== cargo test (mde-core)"
cargo test --locked -p mde-core
echo "== ruff / mypy (mde/; settings in pyproject.toml)"
.venv/bin/python -m ruff check mde
.venv/bin/python -m mypy
echo "== stubtest mde._native"
.venv/bin/python -m mypy.stubtest mde._native
echo "== pytest"
# Test files run in parallel, one file per worker (module fixtures are built once), one worker
# per core up to 4; each worker's torch keeps to one thread so workers do not oversubscribe
# the cores. MDE_TEST_WORKERS=0 runs everything in this process (a debugger, -s, -x).
# pytest's exit 5 ("no tests collected") is non-zero and fails this script, as it should.
workers=${MDE_TEST_WORKERS:-$(.venv/bin/python -c 'import os; print(max(1, min(len(os.sched_getaffinity(0)), 4)))')}
if [ "$workers" -gt 1 ]; then
  OMP_NUM_THREADS=${OMP_NUM_THREADS:-1} .venv/bin/python -m pytest -n "$workers" --dist loadfile "$@"
else
  .venv/bin/python -m pytest "$@"
fi
