#!/bin/bash
# tools/bench_all.sh TREE LABEL [OUT]: mde's benchmarks (quick settings) run on the mde of TREE,
# a checkout with its native module built, each one's output into OUT/LABEL-NAME.log (default
# OUT: ./bench-runs) and its wall time printed. TOOLS_TREE=DIR takes the benchmark scripts from
# DIR instead of TREE, so two checkouts are measured by the same scripts (an older commit's tools
# run on today's mde: the old import paths are re-exported). tools/bench_all_summary.py OUT
# tabulates alternating rounds. Used for issue 23's before/after (docs/results/layers-refactor.md).
set -u
tree=$(cd "$1" && pwd); label=$2
out=$(mkdir -p "${3:-bench-runs}" && cd "${3:-bench-runs}" && pwd)
py=$(cd "$(dirname "$0")/.." && pwd)/.venv/bin/python
cd "${TOOLS_TREE:-$tree}"
run() {
  name=$1; shift
  t0=$(date +%s%N)
  PYTHONPATH="$tree" OMP_NUM_THREADS=2 "$py" "tools/$name.py" "$@" > "$out/$label-$name.log" 2>&1
  rc=$?
  t1=$(date +%s%N)
  echo "$label $name rc=$rc $(( (t1 - t0) / 1000000 )) ms"
}
run bench_iterate --quick
run bench_prepare --quick
run bench_loader --quick
run bench_verify
run bench_model --quick
