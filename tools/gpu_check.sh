#!/usr/bin/env bash
# GPU check of mde's CUDA code paths (tools/gpu_check.py): B7 training samples/s at 256x512 fed
# by the loader vs in-memory batches (bf16 + channels_last, with and without torch.compile),
# pseudo-labelling frames/s, and a 2-generation `mde iterate` smoke run on the GPU. At most
# ~8 minutes on one H100; the last output line is one JSON object.
#
#   bash tools/gpu_check.sh                  # on the GPU machine
#   bash tools/gpu_check.sh --cpu-dry-run    # anywhere: the same sections on CPU at toy sizes
#   bash tools/gpu_check.sh --prepare-carry  # HERE, before sending the tree to a GPU machine
#
# The GPU machine is a bare copy of the working tree without network: PyPI is unreachable there,
# so nothing can be installed from the internet. What it needs:
#   * a Python with torch: $PYTHON if set, else .venv/bin/python if a .venv was carried (rarely possible: carried paths
#     are limited to 64 MiB in all, a torch venv is GBs), else python3 if it imports torch (the
#     lent machines' image has torch, timm, numpy, pyarrow, safetensors, pyyaml, matplotlib, tqdm,
#     pillow, but not pydantic), else `bash tools/setup.sh` is tried (fails without PyPI);
#   * mde's Python dependencies missing there (pydantic, pydantic-core, annotated-types,
#     typing-inspection; typing-extensions and timm at the versions mde is tested with) as wheels
#     in .gpu-carry/wheels/ (~5 MB), installed with --no-index into /tmp/mde-site;
#   * the native module: mde/_native*.so if present, else .gpu-carry/_native.abi3.so (a stripped
#     copy: the dev build is ~200 MB, stripped ~11 MB), else `cargo build --offline` when a Rust
#     toolchain and the crates are there.
# `--prepare-carry` fills .gpu-carry/ here (stripped native module; the wheels with `pip download`
# for CPython 3.12 manylinux x86_64, the versions of this .venv) and git-excludes it; then name
# .gpu-carry in the run's carry list.
set -uo pipefail
cd "$(dirname "$0")/.."
CARRY=.gpu-carry

if [ "${1:-}" = "--prepare-carry" ]; then
  set -e
  mkdir -p "$CARRY/wheels"
  exclude=$(git rev-parse --git-path info/exclude)
  mkdir -p "$(dirname "$exclude")"
  grep -qx "/$CARRY/" "$exclude" 2>/dev/null || echo "/$CARRY/" >>"$exclude"
  so=$(ls mde/_native*.so | head -1)
  strip -o "$CARRY/_native.abi3.so" "$so"
  PY=${PYTHON:-.venv/bin/python}
  pins=$("$PY" - <<'EOF'
from importlib.metadata import version
names = ("pydantic", "pydantic-core", "annotated-types", "typing-inspection", "typing-extensions", "timm")
print(" ".join(f"{n}=={version(n)}" for n in names))
EOF
)
  "$PY" -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
    -d "$CARRY/wheels" $pins
  du -sh "$CARRY"
  echo "carry: [\"$CARRY\"]; then run: bash tools/gpu_check.sh"
  exit 0
fi

# --- a Python with torch ---------------------------------------------------------------------
PY=""
if [ -n "${PYTHON:-}" ]; then
  PY=$PYTHON  # the caller's choice (e.g. a venv elsewhere); no fallback
elif [ -x .venv/bin/python ] && .venv/bin/python -c "import torch" 2>/dev/null; then
  PY=.venv/bin/python
elif command -v python3 >/dev/null && python3 -c "import torch" 2>/dev/null; then
  PY=python3
else
  echo "[gpu_check.sh] no Python with torch; trying tools/setup.sh (needs PyPI, unreachable on the GPU machine)" >&2
  bash tools/setup.sh && PY=.venv/bin/python
fi
if [ -z "$PY" ]; then
  echo '{"check": "mde gpu_check", "errors": {"setup": "no Python with torch (carry .venv or use an image with torch)"}}'
  exit 1
fi

# --- mde's Python dependencies ---------------------------------------------------------------
if ls "$CARRY"/wheels/*.whl >/dev/null 2>&1; then
  "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/mde-site \
    "$CARRY"/wheels/*.whl && export PYTHONPATH=/tmp/mde-site${PYTHONPATH:+:$PYTHONPATH}
fi

# --- the native module -----------------------------------------------------------------------
if ! ls mde/_native*.so >/dev/null 2>&1; then
  if [ -f "$CARRY/_native.abi3.so" ]; then
    cp "$CARRY/_native.abi3.so" mde/_native.abi3.so
  elif command -v cargo >/dev/null; then
    echo "[gpu_check.sh] building mde._native with cargo --offline" >&2
    cargo build -q --release --offline -p mde-py && cp target/release/lib_native.so mde/_native.abi3.so
  fi
fi

export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH}
export PYTHONUNBUFFERED=1
missing=$("$PY" - <<'EOF'
import importlib
names = ["torch", "timm", "numpy", "pyarrow", "safetensors", "yaml", "pydantic", "tqdm", "PIL", "matplotlib", "mde._native"]
bad = []
for n in names:
    try:
        importlib.import_module(n)
    except Exception as e:  # noqa: BLE001
        bad.append(f"{n} ({type(e).__name__}: {e})")
print("; ".join(bad))
EOF
)
if [ -n "$missing" ]; then
  echo "[gpu_check.sh] not importable: $missing" >&2
  echo "[gpu_check.sh] (carry them: bash tools/gpu_check.sh --prepare-carry here, then carry $CARRY)" >&2
fi
echo "[gpu_check.sh] python: $PY ($("$PY" -c 'import sys; print(sys.version.split()[0])'))" >&2
exec "$PY" tools/gpu_check.py "$@"
