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
# pytest's exit 5 ("no tests collected") is non-zero and fails this script, as it should.
.venv/bin/python -m pytest "$@"
