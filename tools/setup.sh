#!/usr/bin/env bash
# Create .venv (if needed) and install mde editable with its training and test extras, plus the
# export and video extras that tests/test_export.py needs (under CI=true a skipped test fails).
# The editable install builds the Rust extension in the dev profile (dependencies optimised).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e '.[train,test,export,video]'
