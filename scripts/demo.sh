#!/usr/bin/env bash
# The main job: the paper's scenario as recorded multi-process lockstep sessions of the node
# graph (classic; adaptive from the good and the bad start; Shtessel), then the report.
#   scripts/demo.sh [OUT_DIR] [--duration S] [--seed N]
set -uo pipefail
source "$(dirname "$0")/env.sh"
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
ulel_venv || exit 1
cd "$ULEL_ROOT"
OUT="out/demo" DURATION=100 SEED=0
while [ $# -gt 0 ]; do
  case "$1" in
    --duration) DURATION="$2"; shift 2;;
    --seed) SEED="$2"; shift 2;;
    -h|--help) sed -n '2,4p' "$0"; exit 0;;
    -*) echo "demo.sh: error: unknown option '$1'" >&2; exit 2;;
    *) OUT="$1"; shift;;
  esac
done
mkdir -p "$OUT"
RUNS=("classic good" "adaptive good" "adaptive bad" "shtessel good")
i=0
for run in "${RUNS[@]}"; do
  set -- $run
  i=$((i + 1))
  echo "== session $i/${#RUNS[@]}: $1 from the $2 start, paper scenario, ${DURATION} s simulated" >&2
  scripts/session.sh --controller "$1" --initial-gains "$2" --scenario paper --subject none \
    --duration "$DURATION" --seed "$SEED" --out "$OUT/$1_$2" > /dev/null \
    || { echo "demo.sh: session $1/$2 failed (logs in $OUT/$1_$2/logs)" >&2; exit 1; }
done
echo "== report" >&2
ulel-report "$OUT/classic_good" "$OUT/adaptive_good" "$OUT/adaptive_bad" "$OUT/shtessel_good" \
  --label classic --label adaptive/good --label adaptive/bad --label shtessel/good \
  --out "$OUT/report" --csv > /dev/null || { echo "demo.sh: report failed" >&2; exit 1; }
"$ULEL_PY" -m ulel_session.compare "$OUT"/classic_good/summary.json "$OUT"/adaptive_good/summary.json \
  "$OUT"/adaptive_bad/summary.json "$OUT"/shtessel_good/summary.json
echo "report: $OUT/report/index.html (and report.md); recordings: $OUT/*/bag" >&2
