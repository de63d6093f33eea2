#!/usr/bin/env bash
# All tests. Creates/reuses .venv; extra arguments go to pytest (e.g. -k lockstep).
set -euo pipefail
source "$(dirname "$0")/env.sh"
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST   # (env.sh sets it too; stated here for readers)
ulel_venv
cd "$ULEL_ROOT"
# compile the numba kernels once before the tests fork node processes
"$ULEL_PY" -c "import ulel_session.warmup as w; w.warm()" >/dev/null
exec "$ULEL_PY" -m pytest test -q -p no:cacheprovider "$@"
