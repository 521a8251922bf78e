#!/usr/bin/env bash
# The main job on the built-in default: synthetic KITTI-format world → prepare-kitti →
# iterate (teacher + 2 noisy students) → table and plots. Minutes on a 2-core CPU.
set -euo pipefail
cd "$(dirname "$0")/.."
bash tools/setup.sh
.venv/bin/mde demo "$@"
