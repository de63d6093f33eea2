#!/usr/bin/env bash
# All tests. Creates/reuses .venv; extra arguments go to pytest (e.g. -k lockstep); test files
# or folders given among them replace the default `test` folder (scripts/test.sh test/test_bag.py).
set -euo pipefail
source "$(dirname "$0")/env.sh"
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST   # (env.sh sets it too; stated here for readers)
ulel_venv
ulel_gdb
cd "$ULEL_ROOT"
# compile the numba kernels once before the tests fork node processes
"$ULEL_PY" -c "import ulel_session.warmup as w; w.warm()" >/dev/null
where=(test)
for a in "$@"; do
  case "$a" in -*) ;; *) [ -e "${a%%::*}" ] && where=() ;; esac
done
exec "$ULEL_PY" -m pytest "${where[@]}" -q -p no:cacheprovider "$@"
