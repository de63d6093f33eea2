#!/usr/bin/env bash
# The main job: the paper's scenario, classic vs adaptive vs Shtessel, with its report.
set -euo pipefail
source "$(dirname "$0")/env.sh"
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
ulel_venv
cd "$ULEL_ROOT"
OUT="${1:-out/demo}"
mkdir -p "$OUT"
"$ULEL_PY" -c "import ulel_session.warmup as w; w.warm()" >/dev/null
for run in "classic good" "adaptive good" "adaptive bad" "shtessel good"; do
  set -- $run
  echo "== ulel-batch --scenario paper --controller $1 --initial-gains $2 (100 s simulated)" >&2
  ulel-batch --scenario paper --controller "$1" --initial-gains "$2" --json "$OUT/$1_$2.json" >/dev/null
done
"$ULEL_PY" -m ulel_session.compare "$OUT"/classic_good.json "$OUT"/adaptive_good.json "$OUT"/adaptive_bad.json "$OUT"/shtessel_good.json
echo "summaries in $OUT/" >&2
