#!/usr/bin/env bash
# One session of the node graph, each node its own process, recorded; prints its summary.
#
#   scripts/session.sh [--controller classic|adaptive|shtessel] [--scenario NAME]
#                      [--subject NAME] [--duration S] [--seed N] [--initial-gains good|bad|K..]
#                      [--realtime] [--out DIR] [--no-record] [--bridge virtual]
#                      [--set section.key=value ...] [--quiet]
#
# Starts plant_sim (or hardware_bridge --virtual-drives with --bridge virtual, real time),
# reference_generator, st_smc_controller, pso_gain_server (adaptive only) and
# session_recorder; waits until the plant ends the session after --duration; stops every
# child by PID (SIGINT, then SIGTERM after a grace period, SIGKILL last); writes
# DIR/summary.json (from the recording, by ulel-analyze) and prints it. Exits non-zero
# naming the node that failed. Ctrl-C stops everything. Logs: DIR/logs/<node>.log; the PID
# of each node in DIR/pids.
set -uo pipefail
source "$(dirname "$0")/env.sh"
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
ulel_venv || exit 1

CONTROLLER=adaptive SCENARIO=paper SUBJECT=none DURATION="" SEED="" GAINS="" REALTIME=0
OUT="" RECORD=1 BRIDGE="" QUIET=0 SETS=()
while [ $# -gt 0 ]; do
  case "$1" in
    --controller) CONTROLLER="$2"; shift 2;;
    --scenario) SCENARIO="$2"; shift 2;;
    --subject) SUBJECT="$2"; shift 2;;
    --duration) DURATION="$2"; shift 2;;
    --seed) SEED="$2"; shift 2;;
    --initial-gains) GAINS="$2"; shift 2;;
    --realtime) REALTIME=1; shift;;
    --out) OUT="$2"; shift 2;;
    --no-record) RECORD=0; shift;;
    --bridge) BRIDGE="$2"; shift 2;;
    --set) SETS+=(--set "$2"); shift 2;;
    --quiet) QUIET=1; shift;;
    -h|--help) sed -n '2,16p' "$0"; exit 0;;
    *) echo "session.sh: error: unknown argument '$1' (see --help)" >&2; exit 2;;
  esac
done
if [ -n "$BRIDGE" ] && [ "$BRIDGE" != virtual ]; then
  echo "session.sh: error: --bridge: only 'virtual' is supported here, got '$BRIDGE'" >&2; exit 2
fi
[ -n "$BRIDGE" ] && REALTIME=1
OUT="${OUT:-$ULEL_ROOT/out/session_$(date +%Y%m%d_%H%M%S)_$$}"
mkdir -p "$OUT/logs" || { echo "session.sh: error: --out: cannot create $OUT" >&2; exit 2; }
OUT="$(cd "$OUT" && pwd)"

# check every setting first, exactly as ulel-batch does; nothing starts on a bad one
PREP_ARGS=(--controller "$CONTROLLER" --scenario "$SCENARIO" --subject "$SUBJECT" "${SETS[@]}")
[ -n "$DURATION" ] && PREP_ARGS+=(--duration "$DURATION")
[ -n "$SEED" ] && PREP_ARGS+=(--seed "$SEED")
[ -n "$GAINS" ] && PREP_ARGS+=(--initial-gains "$GAINS")
[ "$REALTIME" = 1 ] && PREP_ARGS+=(--realtime)
PREP="$("$ULEL_PY" -m ulel_session.session_prep "${PREP_ARGS[@]}")" || exit 2
FILES=() OVERRIDES=() INFO="" part=0
while IFS= read -r line; do
  if [ "$line" = "--" ]; then part=$((part + 1)); continue; fi
  case $part in
    0) FILES+=(--params-file "$line");;
    1) OVERRIDES+=(-p "$line");;
    2) INFO="$line";;
  esac
done <<< "$PREP"
STEPS_TOTAL=$("$ULEL_PY" -c "import json,sys; i=json.loads(sys.argv[1]); print(int(round(i['duration']/i['dt'])))" "$INFO")

# compile/load the numba kernels once, before several processes want them at the same time
"$ULEL_PY" -m ulel_session.warmup > "$OUT/logs/warmup.log" 2>&1 || {
  echo "session.sh: error: warm-up failed, see $OUT/logs/warmup.log" >&2; exit 1; }

COMMON=("${FILES[@]}" "${OVERRIDES[@]}")
: > "$OUT/pids"
[ "$RECORD" = 1 ] && COMMON+=(-p expect_recorder:=true)

declare -A PIDS=()
NAMES=()
start_node() {   # name exe [ros args...]
  local name="$1" exe="$2"; shift 2
  "$ULEL_ROOT/.venv/bin/$exe" --ros-args "$@" > "$OUT/logs/$name.log" 2>&1 &
  PIDS[$name]=$!
  NAMES+=("$name")
  echo "$name ${PIDS[$name]}" >> "$OUT/pids"
}

signal_all() {   # SIG: send it to every child still alive
  local name pid
  for name in "${NAMES[@]}"; do
    pid=${PIDS[$name]}; kill -0 "$pid" 2>/dev/null && kill "-$1" "$pid" 2>/dev/null
  done
}
wait_all() {     # TENTHS: wait up to that many tenths of a second for every child to end
  local t name alive
  for t in $(seq 1 "$1"); do
    alive=0
    for name in "${NAMES[@]}"; do kill -0 "${PIDS[$name]}" 2>/dev/null && alive=1; done
    [ $alive = 0 ] && return 0
    sleep 0.1
  done
  return 1
}
stop_all() {     # SIGINT, grace, SIGTERM, grace, SIGKILL: only our own children, by PID
  local name pid
  signal_all INT
  wait_all 50 && return 0
  signal_all TERM
  wait_all 30 && return 0
  for name in "${NAMES[@]}"; do
    pid=${PIDS[$name]}
    if kill -0 "$pid" 2>/dev/null; then
      echo "session.sh: $name (pid $pid) ignored SIGINT and SIGTERM; killing it" >&2
      kill -KILL "$pid" 2>/dev/null
    fi
  done
  wait 2>/dev/null
}
INTERRUPTED=0
on_signal() { INTERRUPTED=1; echo "session.sh: interrupted, stopping the nodes" >&2; stop_all; exit 130; }
trap on_signal INT TERM
trap stop_all EXIT

if [ "$RECORD" = 1 ]; then
  start_node session_recorder session_recorder "${COMMON[@]}" -p "output_dir:=$OUT/bag" \
    -p bag_name:=session -p "session_info:='$INFO'"
fi
start_node reference_generator reference_generator "${COMMON[@]}"
start_node st_smc_controller st_smc_controller "${COMMON[@]}"
if [ "$CONTROLLER" = adaptive ]; then
  start_node pso_gain_server pso_gain_server "${COMMON[@]}"
fi
if [ -n "$BRIDGE" ]; then
  start_node hardware_bridge hardware_bridge "${COMMON[@]}" -p virtual_drives:=true
  PLANT=hardware_bridge
else
  start_node plant_sim plant_sim "${COMMON[@]}"
  PLANT=plant_sim
fi
[ "$QUIET" = 1 ] || echo "session.sh: $CONTROLLER on $SCENARIO ($SUBJECT), $([ $REALTIME = 1 ] && echo real time || echo lockstep), domain $ROS_DOMAIN_ID, out $OUT" >&2

# wait for the plant to end the session; any other node dying first is a failure
FAILED=()
DONE_OK=()
DEGRADED=()
T0=$(date +%s)
LAST=0
while kill -0 "${PIDS[$PLANT]}" 2>/dev/null; do
  for name in "${NAMES[@]}"; do
    [ "$name" = "$PLANT" ] && continue
    case " ${DONE_OK[*]} " in *" $name "*) continue;; esac
    if ! kill -0 "${PIDS[$name]}" 2>/dev/null; then
      wait "${PIDS[$name]}"; rc=$?
      # the recorder may finish by itself once it has drained the session
      if [ "$name" = session_recorder ] && [ $rc -eq 0 ]; then DONE_OK+=("$name"); continue; fi
      # real time: losing the gain server degrades the controller to its last valid gains;
      # the session goes on, and fails at the end naming it
      if [ "$name" = pso_gain_server ] && [ "$REALTIME" = 1 ]; then
        echo "session.sh: warning: pso_gain_server exited with code $rc; the controller holds its last gains, the session goes on" >&2
        DEGRADED+=("$name"); DONE_OK+=("$name"); continue
      fi
      echo "session.sh: error: $name exited with code $rc before the session ended (log: $OUT/logs/$name.log)" >&2
      tail -n 5 "$OUT/logs/$name.log" >&2
      FAILED+=("$name")
    fi
  done
  [ ${#FAILED[@]} -gt 0 ] && break
  NOW=$(date +%s)
  if [ "$QUIET" = 0 ] && [ $((NOW - LAST)) -ge 2 ]; then
    LAST=$NOW
    K=$(grep -o 'step [0-9]*' "$OUT/logs/$PLANT.log" 2>/dev/null | tail -n 1 | grep -o '[0-9]*')
    if [ -n "$K" ] && [ "$K" -gt 0 ]; then
      EL=$((NOW - T0)); LEFT=$(( EL * (STEPS_TOTAL - K) / K ))
      printf '\rsession.sh: %s step %d/%d (%d%%), %ds elapsed, ~%ds left   ' "$CONTROLLER" "$K" "$STEPS_TOTAL" $((100 * K / STEPS_TOTAL)) "$EL" "$LEFT" >&2
    fi
  fi
  sleep 0.2
done
[ "$QUIET" = 0 ] && printf '\n' >&2
if [ ${#FAILED[@]} -eq 0 ]; then
  wait "${PIDS[$PLANT]}"; rc=$?
  if [ $rc -ne 0 ]; then
    echo "session.sh: error: $PLANT exited with code $rc (log: $OUT/logs/$PLANT.log)" >&2
    tail -n 5 "$OUT/logs/$PLANT.log" >&2
    FAILED+=("$PLANT")
  fi
fi
# the recorder drains and exits by itself after /session/done; give it time, then stop all
if [ "$RECORD" = 1 ] && [ ${#FAILED[@]} -eq 0 ]; then
  for t in $(seq 1 300); do kill -0 "${PIDS[session_recorder]}" 2>/dev/null || break; sleep 0.1; done
  if kill -0 "${PIDS[session_recorder]}" 2>/dev/null; then
    echo "session.sh: session_recorder still draining after 30 s; stopping it" >&2
  fi
fi
stop_all
trap - EXIT
for name in "${NAMES[@]}"; do
  [ "$name" = "$PLANT" ] && continue
  case " ${FAILED[*]} ${DONE_OK[*]} " in *" $name "*) continue;; esac
  wait "${PIDS[$name]}" 2>/dev/null; rc=$?
  # 0 = clean; 130/143 = stopped by our SIGINT/SIGTERM after the session: fine
  if [ $rc -ne 0 ] && [ $rc -ne 130 ] && [ $rc -ne 143 ] && [ $rc -ne 127 ]; then
    echo "session.sh: error: $name exited with code $rc (log: $OUT/logs/$name.log)" >&2
    FAILED+=("$name")
  fi
done
if [ ${#FAILED[@]} -gt 0 ]; then
  echo "session.sh: session failed: ${FAILED[*]}" >&2
  exit 1
fi
if [ ${#DEGRADED[@]} -gt 0 ]; then
  FAILED+=("${DEGRADED[@]}")      # reported after the summary below
fi
if [ "$RECORD" = 1 ]; then
  "$ULEL_ROOT/.venv/bin/ulel-analyze" "$OUT/bag" --json "$OUT/summary.json" > /dev/null || {
    echo "session.sh: error: ulel-analyze could not read $OUT/bag" >&2; exit 1; }
  cat "$OUT/summary.json"
fi
if [ ${#FAILED[@]} -gt 0 ]; then
  echo "session.sh: session ran to its end degraded; failed: ${FAILED[*]}" >&2
  exit 1
fi
[ "$QUIET" = 1 ] || echo "session.sh: done; recording in $OUT/bag, summary in $OUT/summary.json" >&2
exit 0
