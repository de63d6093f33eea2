#!/usr/bin/env bash
# One session of the node graph, each node its own process, recorded; prints its summary.
#
#   scripts/session.sh [--controller classic|adaptive|shtessel] [--scenario NAME]
#                      [--subject NAME] [--duration S] [--seed N] [--initial-gains good|bad|K..]
#                      [--realtime] [--out DIR] [--no-record] [--no-compose] [--bridge virtual]
#                      [--set section.key=value ...] [--param NODE:NAME=VALUE ...]
#                      [--quiet] [--subject-id ID]
#                      [--operator NAME] [--notes TEXT] [--live [PORT]] [--max-miss-rate R]
#
# A thin wrapper: creates/reuses .venv, then runs the one launcher, ulel_session/launch.py
# (its docstring has the details and the exit codes: 0 good run, 1 a node failed or was
# lost, 2 bad argument, 3 not a good run (safe state / deadline misses), 130 interrupted).
# It starts plant_sim (or hardware_bridge --virtual-drives with --bridge virtual, real time),
# reference_generator, st_smc_controller, pso_gain_server (adaptive only), session_recorder
# and (--live) live_view (lockstep: controller + PSO and plant + reference generator as two
# ulel_container processes, unless --no-compose); waits until the plant ends the session;
# stops every child by PID (SIGINT, then SIGTERM, then SIGKILL; the recorder last); writes
# DIR/summary.json (from the recording, by ulel-analyze) and prints it. Logs:
# DIR/logs/<node>.log; PIDs: DIR/pids.
set -uo pipefail
case " $* " in *" -h "*|*" --help "*) sed -n '2,20p' "$0"; exit 0;; esac
source "$(dirname "$0")/env.sh"
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
ulel_venv || exit 1
exec "$ULEL_PY" -m ulel_session.launch_cli "$@"
