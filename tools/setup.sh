#!/usr/bin/env bash
# Create .venv (if needed) and install mde editable with its training and test extras, plus the
# export and video extras that tests/test_export.py needs (under CI=true a skipped test fails).
# The editable install builds the Rust extension in the dev profile (dependencies optimised).
#
# From nothing, two jobs of about equal length make up the time: downloading the third-party
# wheels (torch's alone is several GB) and compiling the extension. They do not depend on each
# other, so they run side by side: pip installs the requirements named in pyproject.toml while a
# second pip builds mde itself without dependencies. `pip check` then confirms the result is
# the consistent set one `pip install -e '.[extras]'` would give.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
EXTRAS=train,test,export,video
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
VPY=.venv/bin/python
$VPY -m pip install -q --upgrade pip
# pyproject's requirements, base and extras (tomllib: Python >= 3.11; older ones install in one go).
if reqs=$($VPY - "$EXTRAS" <<'EOF' 2>/dev/null
import sys, tomllib
project = tomllib.load(open("pyproject.toml", "rb"))["project"]
reqs = list(project["dependencies"])
for extra in sys.argv[1].split(","):
    reqs += project["optional-dependencies"][extra]
print("\n".join(reqs))
EOF
); then
  mapfile -t req_list <<<"$reqs"
  $VPY -m pip install -q "${req_list[@]}" &
  deps_pid=$!
  if ! $VPY -m pip install -q --no-deps -e .; then
    wait "$deps_pid" || true
    exit 1
  fi
  wait "$deps_pid"
  $VPY -m pip check
else
  $VPY -m pip install -q -e ".[$EXTRAS]"
fi
